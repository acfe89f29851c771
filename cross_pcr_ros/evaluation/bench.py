"""The benchmark suite behind ``cross-pcr bench``: every dataset, every method, one report.

In one run, this project's :class:`~cross_pcr_ros.core.Registrar` and the Open3D baselines of
:mod:`.baselines` register the same pairs of these datasets:

``real``
    the pairs of ``manifest.json`` in the data folder (3DMatch RGB-D fragments, an outdoor
    spinning-LiDAR pair);
``3dmatch_dd``
    the paper's 3DMatch-DD protocol: the manifest pairs under ``3dmatch/`` with only the target
    voxel-downsampled (0.05 and 0.1 m by default);
``synthetic_lidar``
    simulated depth-camera frames against a merged 16-beam LiDAR map of the same room
    (:mod:`cross_pcr_ros.data.synthetic`): view 0 of every seed (all views, reported as a whole
    and per difficulty bin), and the first well-posed view of every seed;
``synthetic_sfm``
    depth-camera frames against an SfM-like reconstruction, view 0 of every seed.

Each dataset has fixed settings (:data:`PROFILES`): dotted-key overrides of the registrar
config, applied on top of the config the caller passes (defaults unless ``--config`` / ``--set``),
and the baselines' voxel, chosen for the sparser cloud of the pair. They are part of the bench
definition, not of the manifest format, and every report states them.

Scoring reuses :func:`~cross_pcr_ros.evaluation.evaluate.evaluate` (synthetic pairs pass through
temporary ``.npy`` files so that they follow the same path as the real ones) and
:func:`~cross_pcr_ros.evaluation.evaluate.summarize_records`; this module adds the 95th
percentile of the time, the subsets and the report. :func:`write_report` writes
``benchmarks.md`` (tables, command, hardware, versions, date) and ``benchmarks.json`` (the same
plus every per-pair record) into one folder.

Everything is deterministic in the seeds except the times and Open3D's multi-threaded RANSAC.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
import datetime
import importlib.metadata
import json
import logging
import math
import os
from pathlib import Path
import platform
import shlex
import subprocess
import tempfile
import time
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ..core.config import RegistrarConfig
from ..core.errors import CrossPCRError, InputError
from . import metrics
from .evaluate import CROSS_PCR, evaluate, load_manifest, Pair, PairRecord, summarize_records

LOG = logging.getLogger(__name__)

#: Dataset groups in run order (the ``--datasets`` choices).
DATASET_GROUPS = ('real', '3dmatch_dd', 'synthetic_lidar', 'synthetic_sfm')
#: Methods in report order (the ``--methods`` choices); ``cross_pcr`` always runs.
METHODS = (CROSS_PCR, 'fpfh_ransac', 'fpfh_ransac_icp', 'fgr')
#: Test seeds of the synthetic datasets (nothing is tuned on them) and the quick-mode subset.
#: 20 seeds keep a full run under about 15 minutes on 2 busy cores (pass 1000:1030 for more).
DEFAULT_SEEDS = tuple(range(1000, 1020))
QUICK_SEEDS = tuple(range(1000, 1002))
#: Quick mode runs the slowest dataset, ``synthetic_sfm``, on fewer seeds.
QUICK_SFM_SEEDS = (1000,)
#: Target voxels of the 3DMatch-DD protocol [m].
DEFAULT_TARGET_VOXELS = (0.05, 0.1)
QUICK_TARGET_VOXELS = (0.1,)
#: LiDAR beams of the synthetic maps.
SYNTHETIC_BEAMS = 16
#: The data folder, relative to the repository root or the working directory.
DEFAULT_DATA = Path('..') / 'shared' / 'data'
#: File names written by :func:`write_report`.
MARKDOWN_NAME = 'benchmarks.md'
JSON_NAME = 'benchmarks.json'
#: Percentile of the time reported next to the median.
TIME_PERCENTILE = 95.0


@dataclass(frozen=True, eq=False)
class Profile:
    """Fixed settings of one kind of data.

    :ivar name: profile name.
    :ivar registrar_overrides: dotted-key overrides of the registrar config.
    :ivar baseline_voxel: voxel of the Open3D baselines [m] (normals ``2x``, FPFH ``5x``).
    :ivar why: the reason for these values, for the report.
    """

    name: str
    registrar_overrides: Mapping[str, Any]
    baseline_voxel: float
    why: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {'name': self.name, 'registrar_overrides': dict(self.registrar_overrides),
                'baseline_voxel': self.baseline_voxel, 'why': self.why}


#: Settings by profile name. A real pair takes the profile of the top folder of its source file
#: in the data folder (:data:`FOLDER_PROFILES`), ``indoor`` otherwise.
PROFILES: dict[str, Profile] = {
    'indoor': Profile(
        'indoor', {}, 0.05,
        'RGB-D fragments at 3DMatch scale: the default config (0.05 m voxel); baselines at '
        "Open3D's usual 0.05 m."),
    'outdoor_lidar': Profile(
        'outdoor_lidar', {'pyramid.voxel_size': 0.25}, 0.25,
        'outdoor spinning LiDAR, tens of metres: a 0.25 m voxel (every [voxels] length scales '
        'with it) for both.'),
    'synthetic_lidar': Profile(
        'synthetic_lidar', {}, 0.15,
        'depth camera vs 16-beam map: rings lie about 0.1-0.2 m apart at room ranges, so the '
        'baselines get 0.3 m normals spanning several rings and a 0.75 m FPFH; 0.05-0.2 m did '
        'no better on tuning seeds 0-7.'),
    'synthetic_sfm': Profile(
        'synthetic_sfm', {}, 0.05,
        'depth camera vs SfM-like cloud (points about 0.02 m apart, holes): 0.05 m for both.'),
}
FOLDER_PROFILES = {'3dmatch': 'indoor', 'lidar': 'outdoor_lidar'}


@dataclass(frozen=True)
class MethodSummary:
    """The paper's metrics of one method on one subset, plus the time percentile.

    :ivar method: method name.
    :ivar summary: RR, IR, FMR, mean RE / TE over successes, median time, acceptance.
    :ivar p95_time_s: 95th percentile of the wall time per pair [s].
    """

    method: str
    summary: metrics.BenchmarkSummary
    p95_time_s: float

    def to_dict(self) -> dict[str, Any]:
        """The summary's JSON form with ``p95_time_s`` added (``nan`` becomes ``None``)."""
        out = self.summary.to_dict()
        out['p95_time_s'] = _finite(self.p95_time_s)
        return out


@dataclass(frozen=True)
class DatasetResult:
    """All records of one dataset and their summaries.

    :ivar key: dataset key, e.g. ``synthetic_lidar_all_views``.
    :ivar title: heading of its section.
    :ivar description: what the pairs are.
    :ivar profiles: the settings its pairs ran with (the real pairs take one per folder).
    :ivar configs: the registrar config of each profile (its overrides applied to the base).
    :ivar records: method -> one record per pair, in pair order.
    :ivar tags: pair name -> metadata: ``profile``; synthetic pairs also seed, view, overlap,
        eigenvalue, difficulty and point counts.
    :ivar subsets: subset name -> method -> summary; ``all`` first.
    :ivar skipped: pairs that could not be made, with the reason.
    :ivar wall_time_s: wall time of the dataset, simulation and loading included [s].
    """

    key: str
    title: str
    description: str
    profiles: tuple[Profile, ...]
    configs: tuple[RegistrarConfig, ...]
    records: dict[str, tuple[PairRecord, ...]]
    tags: dict[str, dict[str, Any]]
    subsets: dict[str, dict[str, MethodSummary]]
    skipped: tuple[str, ...] = ()
    wall_time_s: float = math.nan

    @property
    def num_pairs(self) -> int:
        """Number of registered pairs."""
        return len(self.records[CROSS_PCR])

    def profile_size(self, profile: Profile) -> int:
        """Number of pairs that ran with ``profile``."""
        return sum(t.get('profile') == profile.name for t in self.tags.values())

    def verdicts(self) -> Counter:
        """Count of the registrar's verdicts by kind (``ok``, ``ambiguous``, ...)."""
        return Counter(r.reason.split(':')[0] for r in self.records[CROSS_PCR])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form with every per-pair record."""
        pairs = []
        for index, record in enumerate(self.records[CROSS_PCR]):
            pairs.append({'name': record.name, 'tags': self.tags.get(record.name, {}),
                          'methods': {m: rs[index].to_dict() for m, rs in self.records.items()}})
        return {
            'key': self.key,
            'title': self.title,
            'description': self.description,
            'profiles': [dict(p.to_dict(), config=c.to_dict())
                         for p, c in zip(self.profiles, self.configs)],
            'num_pairs': self.num_pairs,
            'subsets': {name: {'num_pairs': _subset_size(methods),
                               'methods': {m: s.to_dict() for m, s in methods.items()}}
                        for name, methods in self.subsets.items()},
            'cross_pcr_verdicts': dict(self.verdicts()),
            'skipped': list(self.skipped),
            'wall_time_s': _finite(self.wall_time_s),
            'pairs': pairs,
        }


@dataclass(frozen=True)
class BenchReport:
    """Result of :func:`run_bench`.

    :ivar datasets: one result per dataset, in run order.
    :ivar methods: the methods that ran.
    :ivar environment: command, date, hardware and versions (:func:`environment`).
    :ivar settings: the run's options (data folder, seeds, target voxels, quick).
    :ivar wall_time_s: wall time of the whole run [s].
    """

    datasets: tuple[DatasetResult, ...]
    methods: tuple[str, ...]
    environment: dict[str, Any]
    settings: dict[str, Any]
    wall_time_s: float

    def to_dict(self) -> dict[str, Any]:
        """The ``benchmarks.json`` document."""
        return {
            'environment': self.environment,
            'settings': self.settings,
            'criterion': _criterion_dict(),
            'methods': list(self.methods),
            'wall_time_s': _finite(self.wall_time_s),
            'datasets': {d.key: d.to_dict() for d in self.datasets},
        }


# -- running ----------------------------------------------------------------------------------
def run_bench(*, data_dir: str | Path | None = None,
              datasets: Sequence[str] = DATASET_GROUPS, methods: Sequence[str] = METHODS,
              seeds: Sequence[int] = DEFAULT_SEEDS, sfm_seeds: Sequence[int] | None = None,
              target_voxels: Sequence[float] = DEFAULT_TARGET_VOXELS,
              pair_names: Sequence[str] | None = None, config: RegistrarConfig | None = None,
              quick: bool = False, command: Sequence[str] | None = None,
              on_record: Callable[[int, int, PairRecord], None] | None = None) -> BenchReport:
    """Run the benchmark suite.

    :param data_dir: folder holding ``manifest.json`` (``None``: :func:`find_data_dir`); needed
        only by ``real`` and ``3dmatch_dd``.
    :param datasets: groups from :data:`DATASET_GROUPS`.
    :param methods: names from :data:`METHODS`; ``cross_pcr`` runs whether listed or not.
    :param seeds: seeds of the synthetic datasets (one pair per seed and dataset).
    :param sfm_seeds: seeds of ``synthetic_sfm`` (``None``: ``seeds``).
    :param target_voxels: target voxels of the 3DMatch-DD protocol [m].
    :param pair_names: run only these manifest pairs (``None``: all).
    :param config: base registrar config (``None``: defaults); profiles override it.
    :param quick: recorded in the report (the caller picks the smaller sets).
    :param command: the command line, for the report.
    :param on_record: called as ``on_record(done, total, record)`` after each registration.
    :raises InputError: on an unknown dataset, method or pair name, or a missing data folder.
    """
    datasets = _choose('dataset', datasets, DATASET_GROUPS)
    methods = _choose('method', [CROSS_PCR, *methods], METHODS)
    seeds = tuple(int(s) for s in seeds)
    sfm_seeds = seeds if sfm_seeds is None else tuple(int(s) for s in sfm_seeds)
    if any(s < 0 for s in seeds + sfm_seeds):
        raise InputError(f'seeds must be non-negative, got {list(seeds + sfm_seeds)}')
    target_voxels = tuple(float(v) for v in target_voxels)
    if any(not v > 0 for v in target_voxels):
        raise InputError(f'target voxels must be > 0, got {list(target_voxels)}')
    if pair_names is not None and not pair_names:
        raise InputError('the pair selection is empty')
    base = config or RegistrarConfig()
    start = time.perf_counter()
    env = environment(command)

    real: list[tuple[Pair, Profile]] = []
    data = None
    if 'real' in datasets or '3dmatch_dd' in datasets:
        data = find_data_dir(data_dir)
        real = _manifest_pairs(data, pair_names)
    dd_pairs = [(p, prof) for p, prof in real if _top_folder(p, data) == '3dmatch']
    if '3dmatch_dd' in datasets and not dd_pairs:
        LOG.warning('no 3dmatch pair selected: 3dmatch_dd skipped')
        datasets = tuple(d for d in datasets if d != '3dmatch_dd')
    counts = {'real': len(real), '3dmatch_dd': len(dd_pairs) * len(target_voxels),
              'synthetic_lidar': 2 * len(seeds), 'synthetic_sfm': len(sfm_seeds)}
    runner = _Runner(base, methods[1:], sum(counts[d] for d in datasets) * len(methods),
                     on_record)
    results: list[DatasetResult] = []
    with tempfile.TemporaryDirectory(prefix='cross_pcr_bench_') as tmp:
        scratch = Path(tmp)
        for group in datasets:
            if group == 'real':
                results.append(runner.real(real))
            elif group == '3dmatch_dd':
                results.extend(runner.density_difference(dd_pairs, v) for v in target_voxels)
            elif group == 'synthetic_lidar':
                results.extend(runner.synthetic_lidar(seeds, scratch))
            else:
                results.append(runner.synthetic_sfm(sfm_seeds, scratch))
    settings = {
        'quick': bool(quick),
        'data': None if data is None else _display_path(data),
        'datasets': list(datasets),
        'synthetic_seeds': list(seeds),
        'synthetic_sfm_seeds': list(sfm_seeds),
        'synthetic_beams': SYNTHETIC_BEAMS,
        'target_voxels': list(target_voxels),
        'pairs': None if pair_names is None else list(pair_names),
        'base_config_overrides': _config_diff(base),
        'profiles': {name: p.to_dict() for name, p in PROFILES.items()},
    }
    env['load_average'] = _load_average()
    return BenchReport(tuple(results), tuple(methods), env, settings,
                       time.perf_counter() - start)


class _Runner:
    """Runs the datasets, sharing registrars and the progress count."""

    def __init__(self, base: RegistrarConfig, baselines: Sequence[str], total: int,
                 on_record: Callable[[int, int, PairRecord], None] | None) -> None:
        self.base = base
        self.baselines = tuple(baselines)
        self.total = total
        self.done = 0
        self.on_record = on_record
        self._registrars: dict[str, Any] = {}

    # datasets
    def real(self, pairs: Sequence[tuple[Pair, Profile]]) -> DatasetResult:
        start = time.perf_counter()
        records: dict[str, list[PairRecord]] = {}
        order = [p.name for p, _ in pairs]
        profiles = tuple(dict.fromkeys(prof for _, prof in pairs))
        for profile in profiles:
            _extend(records, self._evaluate([p for p, prof in pairs if prof is profile], profile))
        records = {m: sorted(rs, key=lambda r: order.index(r.name)) for m, rs in records.items()}
        return self._result(
            'real', 'Real pairs (manifest)',
            'The pairs of the shared manifest: 3DMatch RGB-D fragments (one of them a 3DLoMatch '
            'low-overlap pair) and an outdoor spinning-LiDAR pair; each pair takes the settings '
            'of its folder (see Settings).',
            profiles, records, {p.name: {'profile': prof.name} for p, prof in pairs}, {}, (),
            start)

    def density_difference(self, pairs: Sequence[tuple[Pair, Profile]],
                           voxel: float) -> DatasetResult:
        start = time.perf_counter()
        indoor = PROFILES['indoor']
        profile = Profile(
            f'3dmatch_dd_{voxel:g}', indoor.registrar_overrides,
            max(indoor.baseline_voxel, voxel),
            f'the default config; baselines at the voxel of the sparser cloud ({voxel:g} m '
            'target) or 0.05 m, whichever is larger.')
        records = self._evaluate([p for p, _ in pairs], profile, target_voxel=voxel)
        return self._result(
            f'3dmatch_dd_{voxel:g}', f'3DMatch-DD, target voxel {voxel:g} m',
            f'The 3DMatch pairs of the manifest with only the target voxel-downsampled to '
            f"{voxel:g} m (the paper's density-difference protocol).",
            (profile,), records, {p.name: {'profile': profile.name} for p, _ in pairs}, {}, (),
            start)

    def synthetic_lidar(self, seeds: Sequence[int], scratch: Path) -> list[DatasetResult]:
        from ..data import synthetic

        profile = PROFILES['synthetic_lidar']
        all_views = self._synthetic(
            'synthetic_lidar_all_views',
            f'Synthetic: depth camera vs {SYNTHETIC_BEAMS}-beam LiDAR map, all views',
            f'A full 640 x 480 depth-camera frame (source) against a merged map of three '
            f'{SYNTHETIC_BEAMS}-beam LiDAR scans of the same procedural room (target); view 0 '
            'of every seed, unfiltered, so degenerate and poorly covered views are included. '
            'Subsets by difficulty: well_posed (overlap >= 0.6 and normal eigenvalue >= 0.03), '
            'degenerate (eigenvalue < 0.03), low_overlap (the rest).',
            profile, seeds, scratch,
            lambda seed: synthetic.make_cross_source_pair(
                seed, target_sensor='lidar', beams=SYNTHETIC_BEAMS), 'lidar', bins=True)
        well_posed = self._synthetic(
            'synthetic_lidar_well_posed',
            f'Synthetic: depth camera vs {SYNTHETIC_BEAMS}-beam LiDAR map, well-posed views',
            'The same rooms and maps; for every seed the first well-posed view (views 0, 1, ... '
            'drawn until overlap >= 0.6 and normal eigenvalue >= 0.03). The acceptance target '
            'of the design is RR >= 80 % here.',
            profile, seeds, scratch,
            lambda seed: synthetic.make_well_posed_pair(
                seed, target_sensor='lidar', beams=SYNTHETIC_BEAMS), 'lidar', bins=False)
        return [all_views, well_posed]

    def synthetic_sfm(self, seeds: Sequence[int], scratch: Path) -> DatasetResult:
        from ..data import synthetic

        return self._synthetic(
            'synthetic_sfm_all_views', 'Synthetic: depth camera vs SfM-like cloud, all views',
            'A full depth-camera frame (source) against an SfM-like reconstruction of the same '
            'room (target: uneven density, texture-dependent holes, noise); view 0 of every '
            'seed, unfiltered, with the same difficulty subsets.',
            PROFILES['synthetic_sfm'], seeds, scratch,
            lambda seed: synthetic.make_cross_source_pair(seed, target_sensor='sfm'), 'sfm',
            bins=True)

    # helpers
    def _synthetic(self, key: str, title: str, description: str, profile: Profile,
                   seeds: Sequence[int], scratch: Path, make: Callable[[int], Any], prefix: str,
                   *, bins: bool) -> DatasetResult:
        start = time.perf_counter()
        records: dict[str, list[PairRecord]] = {}
        tags: dict[str, dict[str, Any]] = {}
        skipped = []
        for seed in seeds:
            try:
                sample = make(seed)
            except CrossPCRError as exc:
                LOG.warning('%s: seed %d skipped: %s', key, seed, exc)
                skipped.append(f'seed {seed}: {exc}')
                self.total -= 1 + len(self.baselines)
                continue
            name = f'{prefix}-s{seed}-v{sample.view}'
            tags[name] = {'profile': profile.name, 'seed': seed, 'view': int(sample.view),
                          'overlap': round(float(sample.overlap), 4),
                          'min_normal_eigenvalue': round(float(sample.min_normal_eigenvalue), 4),
                          'difficulty': sample.difficulty,
                          'source_points': int(len(sample.source)),
                          'target_points': int(len(sample.target))}
            pair = _scratch_pair(scratch, name, sample)
            try:
                _extend(records, self._evaluate([pair], profile))
            finally:
                pair.source.unlink(missing_ok=True)
                pair.target.unlink(missing_ok=True)
        subsets = {}
        if bins:
            for difficulty in ('well_posed', 'degenerate', 'low_overlap'):
                subsets[difficulty] = {n for n, t in tags.items()
                                       if t['difficulty'] == difficulty}
        return self._result(key, title, description, (profile,), records, tags, subsets,
                            tuple(skipped), start)

    def _evaluate(self, pairs: Sequence[Pair], profile: Profile, *,
                  target_voxel: float | None = None) -> dict[str, list[PairRecord]]:
        if not pairs:
            return {}
        report = evaluate(pairs, self._registrar(profile), target_voxel=target_voxel,
                          baselines=self.baselines, baseline_voxel=profile.baseline_voxel,
                          criterion=metrics.CROSS_SOURCE, on_record=self._tick)
        return {m.method: list(m.records) for m in report.methods}

    def _registrar(self, profile: Profile) -> Any:
        from ..core import Registrar

        key = json.dumps(dict(profile.registrar_overrides), sort_keys=True)
        if key not in self._registrars:
            config = self.base.replace(**dict(profile.registrar_overrides))
            self._registrars[key] = Registrar(config)
        return self._registrars[key]

    def _tick(self, done: int, total: int, record: PairRecord) -> None:
        self.done += 1
        LOG.info('[%d/%d] %s %s: %s', self.done, self.total, record.name, record.method,
                 'ok' if record.success else 'fail')
        if self.on_record is not None:
            self.on_record(self.done, self.total, record)

    def _result(self, key: str, title: str, description: str, profiles: tuple[Profile, ...],
                records: dict[str, list[PairRecord]], tags: dict[str, dict[str, Any]],
                subsets: dict[str, set[str]], skipped: tuple[str, ...],
                start: float) -> DatasetResult:
        methods = [CROSS_PCR, *self.baselines]
        frozen = {m: tuple(records.get(m, ())) for m in methods}
        summaries = {'all': {m: summarize_method(m, rs) for m, rs in frozen.items()}}
        for name, members in subsets.items():
            summaries[name] = {m: summarize_method(m, [r for r in rs if r.name in members])
                               for m, rs in frozen.items()}
        configs = tuple(self.base.replace(**dict(p.registrar_overrides)) for p in profiles)
        return DatasetResult(key, title, description, profiles, configs, frozen, tags,
                             summaries, skipped, time.perf_counter() - start)


def summarize_method(method: str, records: Sequence[PairRecord]) -> MethodSummary:
    """:func:`~cross_pcr_ros.evaluation.evaluate.summarize_records` plus the 95th percentile of
    the time.

    :param method: method name.
    :param records: its records on one subset.
    """
    times = np.array([r.time_s for r in records], dtype=float)
    times = times[np.isfinite(times)]
    p95 = float(np.percentile(times, TIME_PERCENTILE)) if times.size else math.nan
    return MethodSummary(method, summarize_records(records), p95)


# -- inputs -----------------------------------------------------------------------------------
def find_data_dir(explicit: str | Path | None = None) -> Path:
    """The folder holding ``manifest.json``.

    :param explicit: a folder given by the user; otherwise :data:`DEFAULT_DATA` is looked up
        against the working directory, then against the repository root of this package.
    :raises InputError: no such folder, or it lacks ``manifest.json``.
    """
    if explicit is not None:
        folder = Path(explicit)
        if not (folder / 'manifest.json').is_file():
            raise InputError(f'data folder {folder} has no manifest.json')
        return folder
    repo = Path(__file__).resolve().parents[2]
    for root in (Path.cwd(), repo):
        folder = root / DEFAULT_DATA
        if (folder / 'manifest.json').is_file():
            return folder
    raise InputError(f'no {DEFAULT_DATA / "manifest.json"} next to the working directory or the '
                     'repository; pass --data DIR, or run only the synthetic datasets '
                     '(--datasets synthetic_lidar,synthetic_sfm)')


def parse_seeds(text: str) -> tuple[int, ...]:
    """Seeds from ``A:B`` (``A`` up to ``B - 1``), ``a,b,c`` or a single ``n``.

    :raises InputError: on a malformed or empty selection.
    """
    text = text.strip()
    try:
        if ':' in text:
            low, _, high = text.partition(':')
            seeds = tuple(range(int(low), int(high)))
        else:
            seeds = tuple(int(s) for s in text.split(',') if s.strip())
    except ValueError:
        raise InputError(f'seeds must be A:B, a,b,c or n, got {text!r}') from None
    if not seeds or any(s < 0 for s in seeds):
        raise InputError(f'seeds must select at least one non-negative seed, got {text!r}')
    return seeds


def parse_list(text: str) -> tuple[str, ...]:
    """Comma-separated names, blanks dropped."""
    return tuple(s.strip() for s in text.split(',') if s.strip())


def parse_voxels(text: str) -> tuple[float, ...]:
    """Comma-separated positive voxel sizes [m].

    :raises InputError: on a value that is not a positive number.
    """
    try:
        voxels = tuple(float(s) for s in parse_list(text))
    except ValueError:
        raise InputError(f'target voxels must be numbers, got {text!r}') from None
    if not voxels or any(not (0 < v < math.inf) for v in voxels):
        raise InputError(f'target voxels must be positive numbers, got {text!r}')
    return voxels


def environment(command: Sequence[str] | None = None) -> dict[str, Any]:
    """Command, date, hardware and library versions of a run."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count()
    return {
        'command': None if command is None else shlex.join(command),
        'date': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
        'hardware': {'cpu': _cpu_model(), 'cores': os.cpu_count(), 'usable_cores': usable,
                     'machine': platform.machine()},
        'platform': platform.platform(terse=True),
        'load_average': _load_average(),
        'source_revision': _source_revision(),
        'versions': {'cross_pcr_ros': _version('cross_pcr_ros'),
                     'python': platform.python_version(), 'numpy': np.__version__,
                     'scipy': _version('scipy'), 'open3d': _version('open3d')},
    }


# -- report -----------------------------------------------------------------------------------
def write_report(report: BenchReport, output_dir: str | Path) -> tuple[Path, Path]:
    """Write ``benchmarks.md`` and ``benchmarks.json`` into ``output_dir`` (created if needed).

    :returns: the paths of the markdown and the JSON file.
    """
    folder = Path(output_dir)
    folder.mkdir(parents=True, exist_ok=True)
    md = folder / MARKDOWN_NAME
    js = folder / JSON_NAME
    md.write_text(format_markdown(report))
    js.write_text(json.dumps(report.to_dict(), indent=1, allow_nan=False) + '\n')
    return md, js


def format_overview(report: BenchReport) -> str:
    """Markdown table of the RR of every method on every dataset and subset."""
    head = ['dataset', 'subset', 'pairs', *report.methods]
    rows = []
    for dataset in report.datasets:
        for subset, methods in dataset.subsets.items():
            if subset not in ('all', 'well_posed') or not _subset_size(methods):
                continue
            cells = [dataset.key, subset, str(_subset_size(methods))]
            cells += [_rr(methods[m].summary) for m in report.methods]
            rows.append(cells)
    return _table(head, rows)


def format_markdown(report: BenchReport) -> str:
    """The ``benchmarks.md`` text."""
    env = report.environment
    hw = env['hardware']
    versions = ', '.join(f'{k} {v}' for k, v in env['versions'].items())
    settings = report.settings
    seeds = settings['synthetic_seeds']
    lines = [
        '# Benchmarks',
        '',
        'Generated by `cross-pcr bench`; do not edit by hand, rerun the command.'
        + (' **Quick mode: a smoke test on small subsets, not reference numbers.**'
           if settings['quick'] else ''),
        '',
        f'- command: `{env["command"] or "run_bench()"}` (`cross-pcr` is '
        '`python -m cross_pcr_ros.cli`)',
        f'- date: {env["date"]}',
        f'- wall time: {_duration(report.wall_time_s)}',
        f'- hardware: {hw["cpu"]}, {hw["cores"]} cores ({hw["usable_cores"]} usable), '
        f'{env["platform"]}' + (f'; load average at the end {env["load_average"][0]:g} / '
                                f'{env["load_average"][1]:g} / {env["load_average"][2]:g} '
                                '(1 / 5 / 15 min)' if env.get('load_average') else ''),
        f'- versions: {versions}; source revision '
        f'`{env.get("source_revision") or "unknown"}`',
        f'- data: `{settings["data"]}`' if settings['data'] else '- data: not used',
        f'- synthetic seeds: {_seed_text(seeds)} ({len(seeds)} seeds, test seeds: nothing is '
        f'tuned on them), {settings["synthetic_beams"]}-beam LiDAR maps'
        + ('' if settings['synthetic_sfm_seeds'] == seeds else
           f'; SfM-like pairs on seeds {_seed_text(settings["synthetic_sfm_seeds"])}'),
        f'- methods: {", ".join(report.methods)}',
        '',
        '## Protocol',
        '',
        f'- Success: RE < {metrics.MAX_ROTATION_ERROR_DEG:g} deg and TE < '
        f"{metrics.MAX_TRANSLATION_ERROR:g} m (the paper's cross-source criterion, used for "
        'every dataset). RR is the share of successful pairs; RE and TE are means over the '
        'successful pairs.',
        f'- IR: share of correspondences within {metrics.INLIER_THRESHOLD:g} m under the ground '
        'truth; `cross_pcr`: its final correspondences; baselines: the putative FPFH '
        f'nearest-neighbour matches. FMR: share of pairs with IR > '
        f'{100 * metrics.FMR_THRESHOLD:g} %.',
        '- Accepted / precision: `cross_pcr` checks its own answer; precision is the share of '
        'accepted results that are successes. The baselines have no self-check (`-`).',
        '- Time: wall time of one registration, arrays in to transform out, on the CPU '
        '(loading and simulation excluded): median and 95th percentile.',
        '- Baselines (Open3D, `evaluation/baselines.py`): both clouds voxel-downsampled with the '
        'baseline voxel v, normals within 2v, FPFH within 5v. `fpfh_ransac`: RANSAC on FPFH '
        'matches, 100k iterations, confidence 0.999, inlier distance 1.5v; `fpfh_ransac_icp`: '
        'then point-to-plane ICP with a v gate; `fgr`: Fast Global Registration, gate 0.5v.',
        '- Seeds: registrar `seed` 0, Open3D seed 0, synthetic scenes from their seeds; only the '
        "times and Open3D's multi-threaded RANSAC may vary between runs.",
    ]
    if settings['base_config_overrides']:
        lines.append('- Base config (from `--config` / `--set`): ' + ', '.join(
            f'`{k}={v}`' for k, v in settings['base_config_overrides'].items()))
    lines += ['', '## Settings per dataset', '',
              _table(['dataset', 'profile', 'pairs', 'cross_pcr overrides',
                      'baseline voxel [m]', 'why'],
                     [[d.key, p.name, str(d.profile_size(p)),
                       _overrides_text(p.registrar_overrides), f'{p.baseline_voxel:g}', p.why]
                      for d in report.datasets for p in d.profiles]),
              '', '## Overview: registration recall', '', format_overview(report)]
    for dataset in report.datasets:
        lines += ['', f'## {dataset.title}', '', dataset.description, '']
        if dataset.skipped:
            lines += ['Skipped: ' + '; '.join(dataset.skipped), '']
        if len(dataset.subsets) > 1:
            lines += ['Pairs per subset: ' + ', '.join(
                f'{name} {_subset_size(m)}' for name, m in dataset.subsets.items()) + '.', '']
        lines.append(_summary_table(dataset, report.methods))
        verdicts = dataset.verdicts()
        if verdicts:
            lines += ['', '`cross_pcr` verdicts: ' + ', '.join(
                f'{k} {n}' for k, n in verdicts.most_common()) + '.']
        if not dataset.tags or all('difficulty' not in t for t in dataset.tags.values()):
            lines += ['', _pair_table(dataset, report.methods)]
        lines.append(f'\nDataset wall time: {_duration(dataset.wall_time_s)}.')
    return '\n'.join(lines) + '\n'


def _summary_table(dataset: DatasetResult, methods: Sequence[str]) -> str:
    head = ['subset', 'method', 'pairs', 'RR', 'RE [deg]', 'TE [m]', 'IR', 'FMR', 'accepted',
            'precision', 'median [s]', 'p95 [s]']
    rows = []
    for subset, summaries in dataset.subsets.items():
        if not _subset_size(summaries):
            continue
        for method in methods:
            ms = summaries[method]
            s = ms.summary
            rows.append([
                subset, method, str(s.num_pairs), _rr(s), _num(s.rotation_error_deg, 2),
                _num(s.translation_error, 3), _pct(s.inlier_ratio),
                _pct(s.feature_matching_recall),
                '-' if s.num_accepted is None else str(s.num_accepted),
                '-' if s.num_accepted is None else _pct(s.acceptance_precision),
                _num(s.median_time_s, 2), _num(ms.p95_time_s, 2)])
    return _table(head, rows)


def _pair_table(dataset: DatasetResult, methods: Sequence[str]) -> str:
    head = ['pair', 'method', 'RE [deg]', 'TE [m]', 'IR', 'accepted', 'success', 'time [s]']
    rows = []
    for index, record in enumerate(dataset.records[CROSS_PCR]):
        for method in methods:
            r = dataset.records[method][index]
            rows.append([record.name, method, _num(r.rotation_error_deg, 2),
                         _num(r.translation_error, 3), _pct(r.inlier_ratio),
                         '-' if r.accepted is None else ('yes' if r.accepted else
                                                         f'no ({r.reason.split(":")[0]})'),
                         'yes' if r.success else 'no', _num(r.time_s, 2)])
    return _table(head, rows)


# -- internals --------------------------------------------------------------------------------
def _choose(kind: str, names: Iterable[str], known: Sequence[str]) -> tuple[str, ...]:
    chosen = set(names)
    unknown = sorted(chosen - set(known))
    if unknown:
        raise InputError(f'unknown {kind} {unknown[0]!r}; one of {", ".join(known)}')
    return tuple(n for n in known if n in chosen)


def _manifest_pairs(data: Path, names: Sequence[str] | None) -> list[tuple[Pair, Profile]]:
    pairs = load_manifest(data / 'manifest.json')
    if names is not None:
        known = [p.name for p in pairs]
        unknown = [n for n in names if n not in known]
        if unknown:
            raise InputError(f'unknown pair {unknown[0]!r}; the manifest has {", ".join(known)}')
        pairs = [p for p in pairs if p.name in names]
    return [(p, PROFILES[FOLDER_PROFILES.get(_top_folder(p, data), 'indoor')]) for p in pairs]


def _top_folder(pair: Pair, data: Path | None) -> str:
    try:
        return pair.source.resolve().relative_to(data.resolve()).parts[0]
    except (ValueError, AttributeError, IndexError):
        return ''


def _scratch_pair(folder: Path, name: str, sample: Any) -> Pair:
    source = folder / f'{name}.source.npy'
    target = folder / f'{name}.target.npy'
    np.save(source, np.asarray(sample.source, dtype=np.float32))
    np.save(target, np.asarray(sample.target, dtype=np.float32))
    T = np.array(sample.T_target_source, dtype=np.float64)
    T.setflags(write=False)
    return Pair(name, source, target, T)


def _extend(records: dict[str, list[PairRecord]], new: Mapping[str, list[PairRecord]]) -> None:
    for method, rs in new.items():
        records.setdefault(method, []).extend(rs)


def _config_diff(config: RegistrarConfig) -> dict[str, Any]:
    defaults = RegistrarConfig().flat()
    return {k: v for k, v in config.flat().items() if defaults.get(k) != v}


def _criterion_dict() -> dict[str, Any]:
    return {'kind': metrics.CROSS_SOURCE,
            'max_rotation_error_deg': metrics.MAX_ROTATION_ERROR_DEG,
            'max_translation_error': metrics.MAX_TRANSLATION_ERROR,
            'inlier_threshold': metrics.INLIER_THRESHOLD, 'fmr_threshold': metrics.FMR_THRESHOLD,
            'time_percentile': TIME_PERCENTILE}


def _subset_size(methods: Mapping[str, MethodSummary]) -> int:
    return next(iter(methods.values())).summary.num_pairs if methods else 0


def _display_path(path: Path) -> str:
    """The path relative to the working directory where possible (reports hold no machine
    paths)."""
    try:
        return os.path.relpath(path)
    except ValueError:
        return str(path)


def _source_revision() -> str | None:
    """``git describe --always --dirty`` of the package's checkout, ``None`` outside one."""
    repo = Path(__file__).resolve().parents[2]
    try:
        done = subprocess.run(['git', 'describe', '--always', '--dirty', '--abbrev=12'],
                              cwd=repo, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return (done.stdout.strip() or None) if done.returncode == 0 else None


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def _cpu_model() -> str:
    try:
        with open('/proc/cpuinfo') as info:
            for line in info:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or 'unknown CPU'


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        if package == 'cross_pcr_ros':
            from .. import __version__
            return __version__
        return 'not installed'


def _finite(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '|'.join(' --- ' for _ in head) + '|']
    lines += ['| ' + ' | '.join(cell.replace('|', '/') for cell in row) + ' |' for row in rows]
    return '\n'.join(lines)


def _rr(summary: metrics.BenchmarkSummary) -> str:
    if not summary.num_pairs:
        return '-'
    return (f'{100 * summary.registration_recall:.1f} % '
            f'({summary.num_successes}/{summary.num_pairs})')


def _pct(value: float) -> str:
    return '-' if value is None or not math.isfinite(value) else f'{100 * value:.1f} %'


def _num(value: float, digits: int) -> str:
    return '-' if value is None or not math.isfinite(value) else f'{value:.{digits}f}'


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return '-'
    minutes, rest = divmod(seconds, 60.0)
    return f'{int(minutes)} min {rest:.0f} s' if minutes else f'{rest:.1f} s'


def _seed_text(seeds: Sequence[int]) -> str:
    if not seeds:
        return 'none'
    if len(seeds) == 1:
        return str(seeds[0])
    if list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
        return f'{seeds[0]}-{seeds[-1]}'
    return ', '.join(str(s) for s in seeds)


def _overrides_text(overrides: Mapping[str, Any]) -> str:
    return ', '.join(f'`{k}={v}`' for k, v in overrides.items()) or 'none (defaults)'
