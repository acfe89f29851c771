"""The paper's ablation study (Table 6) behind ``cross-pcr evaluate --ablation``.

Each row of the table is a set of dotted-key overrides applied on top of the caller's config
(defaults unless ``--config`` / ``--set``); the starred rows are the caller's config itself, the
full method. Rows in the paper's order and numbering, one group per component:

==  ====================================  =================================================
1)  KPConv-FPN encoder                    ``features.backend: learned`` + a checkpoint whose
                                          network has ``encoder: kpconv_fpn``
2)  density-robust encoder*               the same with an ``encoder: dre`` checkpoint
3)  w/o loose generation (one-to-one)     ``sparse.top_k: 1``, ``dense.top_k: 1``,
                                          ``sparse.mutual: false``
4)  w/ loose generation*                  the config as given
5)  w/o strict selection                  ``sparse.spectral: false`` (keys by feature
                                          similarity), ``sparse.second_order: off`` (first-order
                                          consistency only), ``dense.second_order`` pinned to
                                          the mode the full method uses, so only the sparse
                                          stage changes
6)  w/ strict selection*                  the config as given
7)  one-stage matching                    ``dense.enabled: false`` (one weighted SVD per refined
                                          sparse group, no dense groups)
8)  two-stage matching*                   the config as given
==  ====================================  =================================================

The encoder rows need learned checkpoints: ``dre`` and ``fpn`` in ``checkpoints`` (the CLI's
``--ablation-checkpoint NAME=PATH``). Without one, the ``dre`` row falls back to the config's own
checkpoint when the config already uses the learned backend, then to the package's default
weights; a row whose checkpoint is missing, unreadable or holds the other encoder is reported as
skipped with the reason. A checkpoint trained at another voxel size or pyramid depth brings its
``pyramid.voxel_size`` / ``pyramid.num_levels`` into the row's overrides (listed in the report).

Rows whose resolved configs are equal share one run (the starred rows always do). Scoring is
:func:`~cross_pcr_ros.evaluation.evaluate.evaluate` and its
:func:`~cross_pcr_ros.evaluation.evaluate.summarize_records`: RR, IR, FMR, mean RE / TE over the
successes, median time per pair. Data: the pairs of a manifest (by default the 3DMatch pairs of
the shared data folder's ``manifest.json``; ``target_voxel`` applies the 3DMatch-DD protocol to
them) and, optionally, synthetic cross-source pairs from the project's generator (a depth-camera
view against a 16-beam LiDAR map or an SfM-like cloud of the same room, the first well-posed view
of each test seed, 1000 and up), written to temporary ``.npy`` files so that they follow the same
path as the real pairs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
import json
import logging
import math
from pathlib import Path
import pickle
import tempfile
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ..core.config import RegistrarConfig
from ..core.errors import CrossPCRError, InputError
from . import metrics
from .bench import choose
from .evaluate import evaluate, load_manifest, MethodReport, Pair, PairRecord

LOG = logging.getLogger(__name__)

#: Row groups in the paper's order (the ``--ablation-rows`` choices).
GROUPS = ('encoder', 'loose', 'strict', 'stage')
#: Data the rows run on (the ``--ablation-data`` choices).
DATASETS = ('manifest', 'synthetic_lidar', 'synthetic_sfm')
#: Checkpoint names of the encoder rows and the ``ModelConfig.encoder`` each must hold.
ENCODERS = {'fpn': 'kpconv_fpn', 'dre': 'dre'}
#: Synthetic seeds used by default, of the test split (1000-1099; the tuning seeds lie below).
DEFAULT_SEEDS = tuple(range(1000, 1005))
#: LiDAR beams of the synthetic maps.
SYNTHETIC_BEAMS = 16
#: Top folder of the default manifest's pairs that are used by default.
DEFAULT_FOLDER = '3dmatch'


@dataclass(frozen=True)
class AblationRow:
    """One row of the table.

    :ivar number: the paper's entry number (1-8).
    :ivar key: short name, e.g. ``one_to_one``.
    :ivar label: row title as printed.
    :ivar group: ``encoder``, ``loose``, ``strict`` or ``stage``.
    :ivar starred: whether the row is the full method of its group (the paper's ``*``).
    :ivar overrides: dotted-key overrides on top of the caller's config.
    :ivar skip_reason: why the row cannot run (``None`` when it can).
    """

    number: int
    key: str
    label: str
    group: str
    starred: bool
    overrides: Mapping[str, Any]
    skip_reason: str | None = None

    def config(self, base: RegistrarConfig) -> RegistrarConfig:
        """The row's config: ``base`` with the overrides."""
        return base.replace(**dict(self.overrides))


@dataclass(frozen=True)
class AblationData:
    """Pairs one table is measured on.

    :ivar key: ``manifest``, ``synthetic_lidar`` or ``synthetic_sfm``.
    :ivar title: heading of the table.
    :ivar pairs: the pairs (synthetic ones point into a temporary folder during the run).
    :ivar target_voxel: 3DMatch-DD target voxel [m] applied to these pairs (``None`` = off).
    :ivar skipped: seeds that produced no pair, with the reason.
    """

    key: str
    title: str
    pairs: tuple[Pair, ...]
    target_voxel: float | None = None
    skipped: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (pair names, not paths)."""
        return {'key': self.key, 'title': self.title, 'pairs': [p.name for p in self.pairs],
                'target_voxel': self.target_voxel, 'skipped': list(self.skipped)}


@dataclass(frozen=True)
class RowResult:
    """Outcome of one row.

    :ivar row: the row.
    :ivar status: ``ran``, ``shared`` (same config as an earlier row, whose run it reuses) or
        ``skipped``.
    :ivar reason: why it was skipped, or which row it shares.
    :ivar config: the resolved config (``None`` when skipped before one could be built).
    :ivar same_as: number of the row whose run a shared row reuses.
    :ivar reports: data key -> the registrar's records and summary on that data.
    """

    row: AblationRow
    status: str
    reason: str = ''
    config: RegistrarConfig | None = None
    same_as: int | None = None
    reports: Mapping[str, MethodReport] = field(default_factory=dict)

    def to_dict(self, base: RegistrarConfig) -> dict[str, Any]:
        """JSON-ready form: the row, its config difference to ``base`` and its results."""
        diff = None
        if self.config is not None:
            before = base.flat()
            diff = {k: v for k, v in self.config.flat().items() if before.get(k) != v}
        return {
            'number': self.row.number, 'key': self.row.key, 'group': self.row.group,
            'label': self.row.label, 'starred': self.row.starred,
            'overrides': dict(self.row.overrides), 'status': self.status,
            'reason': self.reason, 'same_as': self.same_as, 'config_diff': diff,
            'results': {key: report.to_dict() for key, report in self.reports.items()},
        }


@dataclass(frozen=True)
class AblationReport:
    """Result of :func:`run_ablation`."""

    rows: tuple[RowResult, ...]
    datasets: tuple[AblationData, ...]
    base: RegistrarConfig
    settings: dict[str, Any] = field(default_factory=dict)

    def row(self, key: str) -> RowResult:
        """The result of the row named ``key``."""
        for result in self.rows:
            if result.row.key == key:
                return result
        raise KeyError(key)

    def to_dict(self) -> dict[str, Any]:
        """The ``--output`` document: settings, data, rows with their records and summaries."""
        return {**self.settings, 'config': self.base.to_dict(),
                'datasets': [d.to_dict() for d in self.datasets],
                'rows': [r.to_dict(self.base) for r in self.rows]}


# -- rows -----------------------------------------------------------------------------------------
def ablation_rows(base: RegistrarConfig, *, checkpoints: Mapping[str, str | Path] | None = None,
                  groups: Sequence[str] = GROUPS) -> list[AblationRow]:
    """The rows of the chosen groups, with their overrides (see the module docstring).

    :param base: the caller's config (the full method).
    :param checkpoints: ``{'dre': path, 'fpn': path}``, either optional.
    :param groups: row groups from :data:`GROUPS`.
    :raises InputError: on an unknown group or checkpoint name.
    """
    chosen = choose('ablation row group', groups, GROUPS)
    checkpoints = dict(checkpoints or {})
    unknown = sorted(set(checkpoints) - set(ENCODERS))
    if unknown:
        raise InputError(f'unknown ablation checkpoint {unknown[0]!r}; one of '
                         f'{", ".join(ENCODERS)}')
    rows = []
    if 'encoder' in chosen:
        rows.append(_encoder_row(1, 'kpconv_fpn', 'KPConv-FPN encoder', False, 'fpn', base,
                                 checkpoints.get('fpn')))
        rows.append(_encoder_row(2, 'dre', 'density-robust encoder*', True, 'dre', base,
                                 checkpoints.get('dre')))
    if 'loose' in chosen:
        rows.append(AblationRow(3, 'one_to_one', 'w/o loose generation (one-to-one)', 'loose',
                                False, {'sparse.top_k': 1, 'dense.top_k': 1,
                                        'sparse.mutual': False}))
        rows.append(AblationRow(4, 'loose_generation', 'w/ loose generation*', 'loose', True,
                                {}))
    if 'strict' in chosen:
        dense_mode = (base.sparse.second_order if base.dense.second_order == 'sparse'
                      else base.dense.second_order)
        rows.append(AblationRow(5, 'no_strict_selection', 'w/o strict selection', 'strict',
                                False, {'sparse.spectral': False, 'sparse.second_order': 'off',
                                        'dense.second_order': dense_mode}))
        rows.append(AblationRow(6, 'strict_selection', 'w/ strict selection*', 'strict', True,
                                {}))
    if 'stage' in chosen:
        rows.append(AblationRow(7, 'one_stage', 'one-stage matching', 'stage', False,
                                {'dense.enabled': False}))
        rows.append(AblationRow(8, 'two_stage', 'two-stage matching*', 'stage', True, {}))
    return rows


def parse_checkpoints(items: Iterable[str]) -> dict[str, str]:
    """``NAME=PATH`` strings (``--ablation-checkpoint``) to ``{name: path}``.

    :raises InputError: on a malformed item, an unknown or repeated name, or an empty path.
    """
    out: dict[str, str] = {}
    for item in items:
        name, sep, path = str(item).partition('=')
        name, path = name.strip(), path.strip()
        if not sep or not path:
            raise InputError(f'--ablation-checkpoint: expected NAME=PATH, got {item!r}')
        if name not in ENCODERS:
            raise InputError(f'--ablation-checkpoint: unknown name {name!r}; one of '
                             f'{", ".join(ENCODERS)}')
        if name in out:
            raise InputError(f'--ablation-checkpoint: {name} given twice')
        out[name] = path
    return out


def _encoder_row(number: int, key: str, label: str, starred: bool, name: str,
                 base: RegistrarConfig, explicit: str | Path | None) -> AblationRow:
    encoder = ENCODERS[name]
    hint = (f'pass --ablation-checkpoint {name}=PATH (a checkpoint of `cross-pcr train` with '
            f'--model encoder={encoder})')
    if explicit is not None:
        path = Path(explicit)
    elif name == 'dre' and base.features.backend == 'learned' and base.features.checkpoint:
        path = Path(base.features.checkpoint)
    elif name == 'dre':
        try:
            from ..model.extractor import DEFAULT_CHECKPOINT
        except ImportError as exc:
            return AblationRow(number, key, label, 'encoder', starred, {},
                               f'the learned backend needs torch ({exc}): pip install '
                               'torch==2.13.0')
        path = DEFAULT_CHECKPOINT
        hint = f'none is shipped at the default weights path; {hint}'
    else:
        return AblationRow(number, key, label, 'encoder', starred,
                           {'features.backend': 'learned'}, f'no checkpoint: {hint}')
    overrides: dict[str, Any] = {'features.backend': 'learned', 'features.checkpoint': str(path)}
    if not path.is_file():
        return AblationRow(number, key, label, 'encoder', starred, overrides,
                           f'no checkpoint: no file at {_display(path)}; {hint}')
    model, problem = _checkpoint_model_config(path)
    if problem is not None:
        return AblationRow(number, key, label, 'encoder', starred, overrides, problem)
    held = model.get('encoder', 'dre')
    if held != encoder:
        return AblationRow(number, key, label, 'encoder', starred, overrides,
                           f'checkpoint {_display(path)} holds a {held} encoder, this row needs '
                           f'{encoder}; {hint}')
    # The network only runs at the pyramid it was trained on.
    voxel = model.get('voxel_size')
    if isinstance(voxel, (int, float)) and not math.isclose(voxel, base.pyramid.voxel_size,
                                                            rel_tol=1e-6):
        overrides['pyramid.voxel_size'] = float(voxel)
    levels = model.get('num_levels')
    if isinstance(levels, int) and levels != base.pyramid.num_levels:
        overrides['pyramid.num_levels'] = levels
    return AblationRow(number, key, label, 'encoder', starred, overrides)


def _checkpoint_model_config(path: Path) -> tuple[dict[str, Any], str | None]:
    """The network config stored in a checkpoint, or the reason it cannot be read."""
    try:
        import torch

        from ..model.checkpoint import FORMAT
    except ImportError as exc:
        return {}, f'the learned backend needs torch ({exc}): pip install torch==2.13.0'
    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as exc:
        return {}, f'checkpoint {_display(path)} cannot be read: {exc}'
    if not isinstance(payload, dict) or payload.get('format') != FORMAT:
        return {}, f'{_display(path)} is not a {FORMAT} checkpoint'
    model = payload.get('config')
    return (model, None) if isinstance(model, dict) else \
        ({}, f'checkpoint {_display(path)} has no network config')


# -- data -----------------------------------------------------------------------------------------
def manifest_data(manifest: str | Path | None = None, *,
                  target_voxel: float | None = None) -> AblationData:
    """The manifest pairs: all pairs of ``manifest``, or by default the 3DMatch pairs of the
    shared data folder's ``manifest.json``.

    :raises InputError: no manifest found, or the default one has no 3DMatch pair.
    """
    if manifest is not None:
        path = Path(manifest)
        pairs = load_manifest(path)
        title = f'pairs of {path.name}'
    else:
        from .bench import find_data_dir

        data = find_data_dir()
        path = data / 'manifest.json'
        root = (data / DEFAULT_FOLDER).resolve()
        pairs = [p for p in load_manifest(path) if p.source.resolve().is_relative_to(root)]
        if not pairs:
            raise InputError(f'{_display(path)} lists no pair under {DEFAULT_FOLDER}/; pass a '
                             'manifest')
        title = f'3DMatch pairs of {path.name}'
    if target_voxel is not None:
        title = f'{title}, 3DMatch-DD target voxel {target_voxel:g} m'
    return AblationData('manifest', f'{title} ({len(pairs)} pairs)', tuple(pairs), target_voxel)


def synthetic_data(kind: str, seeds: Sequence[int], folder: str | Path, *,
                   make_pair: Callable[[str, int], Any] | None = None) -> AblationData:
    """Synthetic cross-source pairs, one per seed, written as ``.npy`` files into ``folder``.

    :param kind: ``synthetic_lidar`` (camera vs 16-beam LiDAR map) or ``synthetic_sfm``
        (camera vs SfM-like cloud).
    :param seeds: room seeds (use the test seeds, 1000 and up).
    :param make_pair: ``make_pair(sensor, seed)`` returning an object with ``source``,
        ``target``, ``T_target_source`` and ``view``; default: the first well-posed view of the
        seed (:func:`~cross_pcr_ros.data.synthetic.make_well_posed_pair`).
    """
    sensor = {'synthetic_lidar': 'lidar', 'synthetic_sfm': 'sfm'}.get(kind)
    if sensor is None:
        raise InputError(f'unknown synthetic data {kind!r}; synthetic_lidar or synthetic_sfm')
    if make_pair is None:
        from ..data import synthetic

        def make_pair(sensor: str, seed: int) -> Any:
            return synthetic.make_well_posed_pair(seed, target_sensor=sensor,
                                                  beams=SYNTHETIC_BEAMS)
    folder = Path(folder)
    pairs, skipped = [], []
    for seed in seeds:
        try:
            sample = make_pair(sensor, seed)
        except CrossPCRError as exc:
            LOG.warning('%s: seed %d skipped: %s', kind, seed, exc)
            skipped.append(f'seed {seed}: {exc}')
            continue
        name = f'{sensor}-s{seed}-v{int(getattr(sample, "view", 0))}'
        source, target = folder / f'{name}.source.npy', folder / f'{name}.target.npy'
        np.save(source, np.asarray(sample.source, dtype=np.float32))
        np.save(target, np.asarray(sample.target, dtype=np.float32))
        T = np.array(sample.T_target_source, dtype=np.float64)
        T.setflags(write=False)
        pairs.append(Pair(name, source, target, T))
    what = (f'{SYNTHETIC_BEAMS}-beam LiDAR map' if sensor == 'lidar' else 'SfM-like cloud')
    title = (f'synthetic depth camera vs {what}, well-posed views, seeds {_seed_text(seeds)} '
             f'({len(pairs)} pairs)')
    return AblationData(kind, title, tuple(pairs), None, tuple(skipped))


# -- running --------------------------------------------------------------------------------------
def run_ablation(base: RegistrarConfig | None = None, *, manifest: str | Path | None = None,
                 data: Sequence[str] = ('manifest',), seeds: Sequence[int] = DEFAULT_SEEDS,
                 groups: Sequence[str] = GROUPS,
                 checkpoints: Mapping[str, str | Path] | None = None,
                 target_voxel: float | None = None, criterion: str = metrics.CROSS_SOURCE,
                 command: Sequence[str] | None = None,
                 on_record: Callable[[int, int, PairRecord], None] | None = None,
                 make_pair: Callable[[str, int], Any] | None = None,
                 registrar_factory: Callable[[RegistrarConfig], Any] | None = None
                 ) -> AblationReport:
    """Run every row of the chosen groups on the chosen data.

    :param base: the full method's config (default: the defaults).
    :param manifest: manifest of the ``manifest`` data (default: the 3DMatch pairs of the shared
        data folder).
    :param data: names from :data:`DATASETS`, one table each.
    :param seeds: seeds of the synthetic data.
    :param groups: row groups from :data:`GROUPS`.
    :param checkpoints: learned checkpoints of the encoder rows, ``{'dre': ..., 'fpn': ...}``.
    :param target_voxel: 3DMatch-DD protocol on the manifest pairs [m] (``None`` = off).
    :param criterion: success criterion, ``cross_source`` or ``rmse``.
    :param command: the command line, for the report.
    :param on_record: called as ``on_record(done, total, record)`` after each registration;
        ``record.method`` is the row's key.
    :param make_pair: synthetic pair maker (see :func:`synthetic_data`).
    :param registrar_factory: builds the registrar of a config (default
        :class:`~cross_pcr_ros.core.Registrar`).
    :raises InputError: on unknown names, no pairs or a bad criterion.
    """
    base = base or RegistrarConfig()
    chosen = choose('ablation data', data, DATASETS)
    if not chosen:
        raise InputError(f'no ablation data chosen; one of {", ".join(DATASETS)}')
    if criterion not in metrics.SUCCESS_CRITERIA:
        raise InputError(f'unknown success criterion {criterion!r}; one of '
                         f'{", ".join(metrics.SUCCESS_CRITERIA)}')
    rows = ablation_rows(base, checkpoints=checkpoints, groups=groups)
    if registrar_factory is None:
        from ..core import Registrar

        registrar_factory = Registrar
    from .bench import environment

    run_environment = environment(command)
    planned = _plan(rows, base, registrar_factory)
    with tempfile.TemporaryDirectory(prefix='cross_pcr_ablation_') as scratch:
        datasets = []
        for key in chosen:
            if key == 'manifest':
                datasets.append(manifest_data(manifest, target_voxel=target_voxel))
            else:
                datasets.append(synthetic_data(key, seeds, scratch, make_pair=make_pair))
        runs = [p for p in planned if p[0].status == 'ran']
        total = len(runs) * sum(len(d.pairs) for d in datasets)
        done = 0
        reports: dict[int, dict[str, MethodReport]] = {}
        for result, registrar in runs:
            reports[result.row.number] = {}
            for dataset in datasets:
                if not dataset.pairs:
                    continue

                def tick(_done: int, _total: int, record: PairRecord,
                         key: str = result.row.key) -> None:
                    nonlocal done
                    done += 1
                    if on_record is not None:
                        on_record(done, total, replace(record, method=key))

                report = evaluate(dataset.pairs, registrar, target_voxel=dataset.target_voxel,
                                  criterion=criterion, on_record=tick)
                reports[result.row.number][dataset.key] = report.cross_pcr
    results = []
    for result, _ in planned:
        number = result.same_as if result.status == 'shared' else result.row.number
        results.append(replace(result, reports=reports.get(number, {})))
    run_environment['load_average_end'] = environment()['load_average']
    settings = {'criterion': criterion, 'target_voxel': target_voxel,
                'manifest': None if manifest is None else str(manifest),
                'synthetic_seeds': list(seeds) if any(k != 'manifest' for k in chosen) else None,
                'groups': list(choose('ablation row group', groups, GROUPS)),
                'environment': run_environment}
    return AblationReport(tuple(results), tuple(datasets), base, settings)


def _plan(rows: Sequence[AblationRow], base: RegistrarConfig,
          factory: Callable[[RegistrarConfig], Any]) -> list[tuple[RowResult, Any]]:
    """Resolve each row's config, share equal configs, build one registrar per config."""
    planned: list[tuple[RowResult, Any]] = []
    seen: dict[str, int] = {}
    for row in rows:
        if row.skip_reason is not None:
            planned.append((RowResult(row, 'skipped', row.skip_reason), None))
            continue
        try:
            config = row.config(base)
        except CrossPCRError as exc:
            planned.append((RowResult(row, 'skipped', f'bad overrides: {exc}'), None))
            continue
        key = json.dumps(config.flat(), sort_keys=True)
        if key in seen:
            planned.append((RowResult(row, 'shared', f'same run as row {seen[key]}', config,
                                      seen[key]), None))
            continue
        try:
            registrar = factory(config)
        except CrossPCRError as exc:
            planned.append((RowResult(row, 'skipped', str(exc), config), None))
            continue
        seen[key] = row.number
        planned.append((RowResult(row, 'ran', '', config), registrar))
    return planned


# -- reports --------------------------------------------------------------------------------------
_HEAD = ('No.', 'row', 'RR[%]', 'IR[%]', 'FMR[%]', 'RE[deg]', 'TE[m]', 'time[s]')


def format_table(report: AblationReport) -> str:
    """Fixed-width tables, one per data, rows in the paper's order; then each row's overrides.

    RE / TE are means over the successful pairs, time the median per pair.
    """
    width = max([len(_HEAD[1])] + [len(r.row.label) for r in report.rows])
    lines = []
    for dataset in report.datasets:
        head = (f'{_HEAD[0]:<4} {_HEAD[1]:<{width}}  {_HEAD[2]:>6} {_HEAD[3]:>6} {_HEAD[4]:>6} '
                f'{_HEAD[5]:>7} {_HEAD[6]:>6} {_HEAD[7]:>7}  note')
        lines += [f'Ablation (paper Table 6) on {dataset.title}', head, '-' * len(head)]
        group = None
        for result in report.rows:
            if group is not None and result.row.group != group:
                lines.append('')
            group = result.row.group
            start = f'{str(result.row.number) + ")":<4} {result.row.label:<{width}}  '
            if result.status == 'skipped':
                lines.append(f'{start}skipped: {result.reason}')
                continue
            cells = _cells(result, dataset.key)
            note = result.reason if result.status == 'shared' else ''
            lines.append(f'{start}{cells[0]:>6} {cells[1]:>6} {cells[2]:>6} {cells[3]:>7} '
                         f'{cells[4]:>6} {cells[5]:>7}  {note}'.rstrip())
        for skipped in dataset.skipped:
            lines.append(f'(no pair for {skipped})')
        lines.append('')
    lines.append('Rows (overrides on top of the config; * = the full method: the config as '
                 'given, for row 2 with the density-robust checkpoint):')
    for result in report.rows:
        lines.append(f'  {result.row.number}) {result.row.label}: '
                     f'{_overrides_text(result.row.overrides)}')
    return '\n'.join(lines)


def format_markdown(report: AblationReport) -> str:
    """The same tables in Markdown (for docs)."""
    out = []
    for dataset in report.datasets:
        out += [f'**{dataset.title}**', '',
                '| No. | row | RR [%] | IR [%] | FMR [%] | RE [deg] | TE [m] | median time [s] '
                '| note |', '| --- | --- | --- | --- | --- | --- | --- | --- | --- |']
        for result in report.rows:
            if result.status == 'skipped':
                cells = ['-'] * 6
                note = f'skipped: {result.reason}'
            else:
                cells = list(_cells(result, dataset.key))
                note = result.reason if result.status == 'shared' else ''
            out.append(f'| {result.row.number}) | {result.row.label} | ' + ' | '.join(cells)
                       + f' | {note} |')
        out.append('')
    return '\n'.join(out)


def _cells(result: RowResult, key: str) -> tuple[str, ...]:
    report = result.reports.get(key)
    if report is None:
        return ('-',) * 6
    s = report.summary
    return (_pct(s.registration_recall), _pct(s.inlier_ratio), _pct(s.feature_matching_recall),
            _num(s.rotation_error_deg, 2), _num(s.translation_error, 3),
            _num(s.median_time_s, 2))


# -- helpers --------------------------------------------------------------------------------------
def _overrides_text(overrides: Mapping[str, Any]) -> str:
    if not overrides:
        return 'none'
    return ', '.join(f'{k}={json.dumps(_display(Path(v)) if k == "features.checkpoint" else v)}'
                     for k, v in overrides.items())


def _display(path: Path) -> str:
    """The path relative to the working directory when it lies under it (the shipped
    checkpoint, from the repository's root: no machine path in the docs), else as given (not
    ``../../../x.pt`` for a user's ``/x.pt``)."""
    path = Path(path)
    try:
        return str(path.absolute().relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _seed_text(seeds: Sequence[int]) -> str:
    seeds = list(seeds)
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f'{seeds[0]}:{seeds[-1] + 1}'
    return ','.join(str(s) for s in seeds)


def _pct(value: float) -> str:
    return '-' if not math.isfinite(value) else f'{100.0 * value:.1f}'


def _num(value: float, digits: int) -> str:
    return '-' if not math.isfinite(value) else f'{value:.{digits}f}'
