"""Benchmark harness: run a manifest of pairs with ground truth and report the paper's metrics.

Manifest format
---------------
A JSON list with one object per pair::

    [
      {
        "name": "3dmatch-demo",                 (optional; default below)
        "source": "3dmatch/demo/src.npy",       (cloud file: .ply .pcd .npy .xyz .txt)
        "target": "3dmatch/demo/ref.npy",
        "gt": [[r00, r01, r02, tx], [r10, r11, r12, ty], [r20, r21, r22, tz], [0, 0, 0, 1]]
      }
    ]

``gt`` is the ground-truth ``T_target_source`` (it maps source points into the target frame),
either a 4x4 nested list (row-major) or the path of a transform file. Relative paths are resolved
against the folder that holds the manifest; absolute paths are allowed. Other keys are ignored.
A pair without a ``name`` is named ``<source stem>-><target stem>``, or, where that name would
be another pair's too (``cloud_bin_0->cloud_bin_1`` in every 3DMatch scene), by its paths as
the manifest writes them: ``7-scenes-redkitchen/cloud_bin_0->cloud_bin_1`` for two files of
one folder.

Per pair and method the harness records (:class:`PairRecord`): the estimated ``T_target_source``,
RE [deg], TE [m], the RMSE of the source cloud under estimate vs ground truth [m], IR at 0.1 m of
the method's correspondences, the method's own verdict (``accepted``, ``reason``), success and
wall time [s]. :class:`MethodReport` adds the summary
(:class:`~cross_pcr_ros.evaluation.metrics.BenchmarkSummary`).

For the Open3D baselines IR is measured on the putative FPFH matches and there is no verdict
(``accepted`` is ``null``). With ``target_voxel`` the paper's 3DMatch-DD protocol is applied:
only the target is voxel-downsampled before registration.

With ``gravity_down`` the registrar also gets the direction of gravity in each source frame,
derived from the ground truth and turned by 1 degree (an IMU's error), as the benchmark's
``cross_pcr_gravity`` does; with ``height`` also the source origin's height, 2 cm off (the
benchmark's ``cross_pcr_planar``). ``cross-pcr evaluate --synthetic lidar|sfm`` writes the first
well-posed view of each synthetic room into a temporary folder and evaluates those pairs.

``results.json`` (:meth:`EvaluationReport.to_dict`) holds ``pairs`` and ``summary`` of the
registrar, the settings of the run (``manifest`` or ``synthetic``, ``criterion``,
``target_voxel``, ``inlier_threshold``, ``gravity``, ``height``, ``config``, ``versions``) and,
when
baselines ran, ``baselines``: ``{name: {"voxel_size", "pairs", "summary"}}``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
import json
import logging
import math
from pathlib import Path
import platform
import time
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from ..core.errors import CrossPCRError, InputError, MissingDependencyError
from ..core.geometry import as_local_points, as_transform, invert
from ..core.pointcloud import voxel_downsample
from ..data.io import read_point_cloud, read_transform
from . import metrics

_LOG = logging.getLogger(__name__)

#: Method name of the registrar in reports.
CROSS_PCR = 'cross_pcr'


class SupportsRegister(Protocol):
    """Anything with the :meth:`Registrar.register` signature."""

    def register(self, source: np.ndarray, target: np.ndarray, *,
                 init_T_target_source: np.ndarray | None = None,
                 gravity_source: np.ndarray | None = None,
                 source_height: float | None = None) -> Any: ...


@dataclass(frozen=True)
class Pair:
    """One manifest entry.

    :ivar name: pair name.
    :ivar source: path of the source cloud.
    :ivar target: path of the target cloud.
    :ivar T_target_source: (4, 4) float64 ground truth, source to target frame.
    :ivar gt_file: the file the ground truth was read from, or ``None`` where the manifest
        holds the matrix itself.
    """

    name: str
    source: Path
    target: Path
    T_target_source: np.ndarray
    gt_file: Path | None = None


@dataclass(frozen=True)
class PairRecord:
    """Outcome of one method on one pair.

    :ivar name: pair name.
    :ivar method: ``cross_pcr`` or a baseline name.
    :ivar T_target_source: (4, 4) estimate, or ``None`` when the method raised an error.
    :ivar rotation_error_deg: RE [deg] (``nan`` without an estimate).
    :ivar translation_error: TE [m].
    :ivar rmse: RMSE of the source cloud under estimate vs ground truth [m].
    :ivar inlier_ratio: IR of the method's correspondences under the ground truth.
    :ivar num_correspondences: number of correspondences the IR is measured on.
    :ivar accepted: the method's own verdict (``None`` for methods without a self-check).
    :ivar reason: why it was rejected (``ok`` when accepted, ``error: ...`` on an error).
    :ivar success: whether the pair meets the success criterion.
    :ivar time_s: wall time of the registration [s] (loading excluded).
    """

    name: str
    method: str
    T_target_source: np.ndarray | None
    rotation_error_deg: float
    translation_error: float
    rmse: float
    inlier_ratio: float
    num_correspondences: int
    accepted: bool | None
    reason: str
    success: bool
    time_s: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form; ``nan`` becomes ``None``."""
        T = None if self.T_target_source is None else [
            [_num(v) for v in row] for row in np.asarray(self.T_target_source, np.float64)]
        return {
            'name': self.name,
            'method': self.method,
            'T_target_source': T,
            'rotation_error_deg': _num(self.rotation_error_deg),
            'translation_error': _num(self.translation_error),
            'rmse': _num(self.rmse),
            'inlier_ratio': _num(self.inlier_ratio),
            'num_correspondences': int(self.num_correspondences),
            'accepted': self.accepted,
            'reason': self.reason,
            'success': bool(self.success),
            'time_s': _num(self.time_s),
        }


@dataclass(frozen=True)
class MethodReport:
    """All records of one method and their summary."""

    method: str
    records: tuple[PairRecord, ...]
    summary: metrics.BenchmarkSummary

    def to_dict(self) -> dict[str, Any]:
        """``{"pairs": [...], "summary": {...}}``."""
        return {'pairs': [r.to_dict() for r in self.records], 'summary': self.summary.to_dict()}


@dataclass(frozen=True)
class EvaluationReport:
    """Result of :func:`evaluate`: the registrar's report, the baselines' and the settings."""

    cross_pcr: MethodReport
    baselines: dict[str, MethodReport] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def methods(self) -> list[MethodReport]:
        """The registrar's report first, then the baselines' in run order."""
        return [self.cross_pcr, *self.baselines.values()]

    def to_dict(self) -> dict[str, Any]:
        """The ``results.json`` document (see the module docstring)."""
        out = dict(self.settings)
        out.update(self.cross_pcr.to_dict())
        if self.baselines:
            voxel = self.settings.get('baseline_voxel')
            out['baselines'] = {name: {'voxel_size': voxel, **report.to_dict()}
                                for name, report in self.baselines.items()}
        return out


def load_manifest(path: str | Path) -> list[Pair]:
    """Read and validate a manifest (format in the module docstring).

    :param path: manifest JSON file.
    :returns: the pairs, with resolved paths and validated ground truth.
    :raises InputError: on an unreadable file, a malformed entry or a missing cloud file; the
        message names the entry.
    """
    path = Path(path)
    try:
        # UTF-8 whatever the locale, a byte-order mark allowed (as the cloud readers allow it).
        entries = json.loads(path.read_bytes().decode('utf-8-sig'))
    except OSError as exc:
        raise InputError(f'cannot read manifest {path}: {exc.strerror or exc}') from exc
    except UnicodeDecodeError as exc:
        raise InputError(f'manifest {path} is not UTF-8 text: {exc}') from exc
    except json.JSONDecodeError as exc:
        raise InputError(f'manifest {path} is not valid JSON: {exc}') from exc
    if not isinstance(entries, list) or not entries:
        raise InputError(f'manifest {path} must be a non-empty JSON list of pairs')
    root = path.parent
    pairs = []
    # Default names that more than one pair would take (or that one has taken explicitly).
    taken = Counter(_short_name(e) if isinstance(e, dict) and not e.get('name')
                    else str(e.get('name')) if isinstance(e, dict) else None for e in entries)
    for index, entry in enumerate(entries):
        # counted from 1, as a reader counts the pairs of the file
        where = f'manifest {path}: pair {index + 1} of {len(entries)}'
        if not isinstance(entry, dict):
            raise InputError(f'{where} must be an object, got {type(entry).__name__}')
        missing = [key for key in ('source', 'target', 'gt') if key not in entry]
        if missing:
            raise InputError(f'{where} lacks {", ".join(missing)}')
        files = {}
        for key in ('source', 'target'):
            if not isinstance(entry[key], str) or not entry[key]:
                raise InputError(f'{where}: {key} must be a file path')
            files[key] = _resolve(root, entry[key])
        name = entry.get('name') or _short_name(entry)
        if not entry.get('name') and taken[name] > 1:
            name = _path_name(entry)
        where = f'manifest {path}: pair {index + 1} of {len(entries)} ({name})'
        for key, file in files.items():
            if not file.is_file():
                raise InputError(f'{where}: {key} file not found: {file}')
        gt = entry['gt']
        gt_file = None
        if isinstance(gt, str):
            gt_file = _resolve(root, gt)
            if not gt_file.is_file():
                raise InputError(f'{where}: gt file not found: {gt_file}')
            try:
                gt = read_transform(gt_file)
            except InputError as exc:
                raise InputError(f'{where}: gt: {exc}') from None
        T_gt = as_transform(gt, f'{where}: gt')
        T_gt.setflags(write=False)
        if any(p.name == str(name) for p in pairs):
            # Records, subsets and paired counts are keyed by name.
            raise InputError(f'{where}: name {str(name)!r} is taken by an earlier entry; give '
                             'each pair its own "name"')
        pairs.append(Pair(str(name), files['source'], files['target'], T_gt, gt_file))
    return pairs


def _short_name(entry: dict) -> str | None:
    """``<source stem>-><target stem>`` of a manifest entry, or None where it has no paths."""
    source, target = entry.get('source'), entry.get('target')
    if not (isinstance(source, str) and isinstance(target, str)):
        return None
    return f'{Path(source).stem}->{Path(target).stem}'


def _path_name(entry: dict) -> str:
    """A pair's name by its paths as written: ``<folder>/<source stem>-><target stem>`` for two
    files of one folder, else the two paths."""
    source, target = Path(entry['source']), Path(entry['target'])
    if source.parent == target.parent and source.parent.name:
        return f'{source.parent.as_posix()}/{source.stem}->{target.stem}'
    return f'{entry["source"]}->{entry["target"]}'


def check_readable(pairs: Sequence[Pair]) -> None:
    """Read every cloud of ``pairs`` once (each file once), before a run: an unreadable one
    found at pair 50 would end the run and lose the 49 pairs done.

    :raises InputError: the first cloud that cannot be read, with its pair's name.
    """
    for file in dict.fromkeys(path for pair in pairs for path in (pair.source, pair.target)):
        try:
            read_point_cloud(file)
        except InputError as exc:
            name = next(p.name for p in pairs if file in (p.source, p.target))
            raise InputError(f'pair {name}: {exc}') from None


def evaluate(pairs: Sequence[Pair], registrar: SupportsRegister, *,
             target_voxel: float | None = None, baselines: Sequence[str] = (),
             baseline_voxel: float = 0.05, criterion: str = metrics.CROSS_SOURCE,
             inlier_threshold: float = metrics.INLIER_THRESHOLD,
             on_record: Callable[[int, int, PairRecord], None] | None = None,
             settings: dict[str, Any] | None = None,
             gravity_down: np.ndarray | None = None,
             height: bool = False) -> EvaluationReport:
    """Register every pair with the registrar (and the baselines) and score the results.

    Each pair's clouds are loaded once and shared by all methods. An error the registrar raises
    on one pair (a :class:`~cross_pcr_ros.core.errors.CrossPCRError`) is recorded as a failure of
    that pair, with the message as reason; the run goes on.

    :param pairs: pairs from :func:`load_manifest`.
    :param registrar: a :class:`~cross_pcr_ros.core.Registrar` (or anything with its
        ``register``).
    :param target_voxel: 3DMatch-DD protocol: voxel-downsample only the target with this voxel
        [m] (``None`` = off).
    :param baselines: names from :data:`~cross_pcr_ros.evaluation.baselines.BASELINES` to run
        as well.
    :param baseline_voxel: the baselines' voxel size [m].
    :param criterion: success criterion, ``cross_source`` or ``rmse``.
    :param inlier_threshold: residual bound of the inlier ratio [m].
    :param on_record: called as ``on_record(done, total, record)`` after each registration.
    :param settings: extra entries for the report's settings (e.g. the manifest path).
    :param gravity_down: (3,) the target's down direction: the registrar then also gets the
        direction of gravity in the source frame, from the ground truth turned by
        :data:`~cross_pcr_ros.evaluation.bench.GRAVITY_ERROR_DEG` about an axis drawn from the
        pair's name (as an IMU would report it; the benchmark's ``cross_pcr_gravity``).
        ``None``: the two clouds only.
    :param height: with ``gravity_down``, also give the registrar ``source_height``: the source
        origin's height along the opposite of ``gravity_down`` from the ground truth, off by
        :data:`~cross_pcr_ros.evaluation.bench.HEIGHT_ERROR` up or down as drawn from the
        pair's name (the benchmark's ``cross_pcr_planar``).
    :raises InputError: ``height`` without ``gravity_down``, an unknown criterion or baseline,
        or a bad target voxel.
    :raises MissingDependencyError: a baseline whose package is not installed.
    """
    if criterion not in metrics.SUCCESS_CRITERIA:
        raise InputError(f'unknown success criterion {criterion!r}; one of '
                         f'{", ".join(metrics.SUCCESS_CRITERIA)}')
    if target_voxel is not None and not target_voxel > 0:
        raise InputError(f'target_voxel must be > 0, got {target_voxel!r}')
    if height and gravity_down is None:
        raise InputError('height needs gravity_down: the height is measured along the up')
    if baselines:
        from . import baselines as baseline_module

        unknown = [b for b in baselines if b not in baseline_module.BASELINES]
        if unknown:
            raise InputError(f'unknown baseline {unknown[0]!r}; one of '
                             f'{", ".join(baseline_module.BASELINES)}')
        # Before any run, and importing the package once (not inside the first timed call):
        # a missing one would otherwise fail on every pair, reported as RR 0.
        for name in baselines:
            why = baseline_module.availability(name)
            if why is not None:
                raise MissingDependencyError(f'baseline {name}: {why}')
    methods = [CROSS_PCR, *baselines]
    records: dict[str, list[PairRecord]] = {m: [] for m in methods}
    total = len(pairs) * len(methods)
    done = 0
    doubts: dict[str, str] = {}
    for pair in pairs:
        source = read_point_cloud(pair.source)
        target = read_point_cloud(pair.target)
        doubt = ground_truth_doubt(source, target, pair.T_target_source, inlier_threshold)
        if doubt is not None:
            _LOG.warning('pair %s: %s', pair.name, doubt)
            doubts[pair.name] = doubt
        if target_voxel is not None:   # about a local origin: a UTM map keeps its millimetres
            local, origin = as_local_points(target, 'target')
            target = voxel_downsample(local, float(target_voxel))
            if origin.any():
                target = target.astype(np.float64) + origin
        for method in methods:
            if method == CROSS_PCR:
                record = _run_registrar(pair, registrar, source, target, criterion,
                                        inlier_threshold, gravity_down, height)
            else:
                record = _run_baseline(pair, method, source, target, baseline_voxel, criterion,
                                       inlier_threshold)
            records[method].append(record)
            done += 1
            if on_record is not None:
                on_record(done, total, record)
    reports = {m: MethodReport(m, tuple(r), summarize_records(r)) for m, r in records.items()}
    run_settings = {
        'criterion': criterion,
        'target_voxel': target_voxel,
        'inlier_threshold': inlier_threshold,
        'baseline_voxel': baseline_voxel if baselines else None,
        'gravity': None if gravity_down is None else np.asarray(gravity_down, float).tolist(),
        'height': bool(height),
        'versions': _versions(),
    }
    if doubts:
        run_settings['ground_truth_doubts'] = doubts
    run_settings.update(settings or {})
    return EvaluationReport(reports.pop(CROSS_PCR), reports, run_settings)


#: :func:`ground_truth_doubt` says the inverse fits better when its overlap exceeds the ground
#: truth's by this much (a share of the source) and by half of it.
INVERSE_MARGIN = 0.1
#: ... and that the ground truth overlaps too little below this share.
MIN_GT_OVERLAP = 0.02


def ground_truth_doubt(source: np.ndarray, target: np.ndarray, T_gt: np.ndarray,
                       threshold: float = metrics.INLIER_THRESHOLD) -> str | None:
    """Why a pair's ground truth looks wrong, or None.

    A manifest's ``gt`` written the other way round (``T_source_target``, as some datasets
    store it) or paired with the wrong files scores every method as failing, with nothing to
    say why. This compares the :func:`~cross_pcr_ros.evaluation.metrics.overlap` of the
    source under ``T_gt`` and under its inverse (within ``threshold`` of the target): the
    inverse fitting better by :data:`INVERSE_MARGIN` and by half, or an overlap under
    :data:`MIN_GT_OVERLAP`, is a doubt. On the real pairs of the shared data the ground truth
    overlaps 28-72 % and its inverse 2-32 % (at 0.1 m).

    :param source: (N, 3) source points [m]. ``target``: (M, 3) target points [m].
    :param T_gt: (4, 4) the ground-truth ``T_target_source``.
    :returns: a one-line reason, or None when the ground truth fits as expected.
    """
    fit, inverse = metrics.overlap(source, target, np.stack([T_gt, invert(T_gt)]), threshold)
    if not math.isfinite(fit):
        return None
    if inverse > fit + INVERSE_MARGIN and inverse > 1.5 * fit:
        return (f'its gt puts {100 * fit:.0f} % of the source within {threshold:g} m of the '
                f'target and the inverse of its gt {100 * inverse:.0f} %: is the gt written '
                'as T_source_target? (it must map source points into the target frame)')
    if fit < MIN_GT_OVERLAP:
        return (f'its gt puts only {100 * fit:.1f} % of the source within {threshold:g} m of '
                'the target: check the files and the gt')
    return None


def summarize_records(records: Sequence[PairRecord]) -> metrics.BenchmarkSummary:
    """:func:`~cross_pcr_ros.evaluation.metrics.summarize` over records of one method. A pair
    whose registration raised counts with its time until it did, as the bench counts it: a
    method whose failures left their times out would look faster over fewer pairs."""
    return metrics.summarize(
        [r.success for r in records], [r.inlier_ratio for r in records],
        [r.rotation_error_deg for r in records], [r.translation_error for r in records],
        [r.time_s for r in records], [r.accepted for r in records])


def format_table(report: EvaluationReport) -> str:
    """Fixed-width table of every record, then one summary line per method."""
    width = max([4] + [len(r.name) for m in report.methods for r in m.records])
    width = min(width, 50)
    mwidth = max(len(m.method) for m in report.methods)
    head = (f'{"pair":<{width}}  {"method":<{mwidth}}  {"RE[deg]":>8}  {"TE[m]":>7}  '
            f'{"IR":>6}  {"acc":>3}  {"ok":>2}  {"time[s]":>7}  reason')
    lines = [head, '-' * len(head)]
    for index in range(len(report.cross_pcr.records)):
        for method in report.methods:
            r = method.records[index]
            acc = '-' if r.accepted is None else ('yes' if r.accepted else 'no')
            lines.append(
                f'{_clip(r.name, width):<{width}}  {r.method:<{mwidth}}  '
                f'{_fmt(r.rotation_error_deg, 8, 2)}  {_fmt(r.translation_error, 7, 3)}  '
                f'{_fmt(100.0 * r.inlier_ratio, 5, 1)}%  {acc:>3}  '
                f'{"y" if r.success else "n":>2}  {_fmt(r.time_s, 7, 2)}  {r.reason or "-"}')
    lines.append('')
    for method in report.methods:
        lines.append(f'{method.method:<{mwidth}}  {method.summary}')
    return '\n'.join(lines)


# -- internals ------------------------------------------------------------------------------------
def _run_registrar(pair: Pair, registrar: SupportsRegister, source: np.ndarray,
                   target: np.ndarray, criterion: str, threshold: float,
                   gravity_down: np.ndarray | None = None, height: bool = False) -> PairRecord:
    extra = {}
    if gravity_down is not None:
        from .bench import noisy_gravity, noisy_height

        extra['gravity_source'] = noisy_gravity(pair.T_target_source, pair.name, gravity_down)
        if height:
            extra['source_height'] = noisy_height(pair.T_target_source, pair.name,
                                                  gravity_down)
    start = time.perf_counter()
    try:
        result = registrar.register(source, target, **extra)
    except CrossPCRError as exc:
        return _failure(pair, CROSS_PCR, f'error: {exc}', time.perf_counter() - start, False)
    except Exception as exc:  # a defect on one pair is a recorded failure, not the run's end
        _LOG.exception('the registrar on %s failed', pair.name)
        return _failure(pair, CROSS_PCR, f'error: {type(exc).__name__}: {exc}',
                        time.perf_counter() - start, False)
    elapsed = time.perf_counter() - start
    try:   # a malformed result (a registrar of one's own) fails this pair, not the run
        ir = metrics.inlier_ratio(result.correspondences_source, result.correspondences_target,
                                  pair.T_target_source, threshold)
        return _score(pair, CROSS_PCR, source, result.T_target_source, ir,
                      result.num_correspondences, bool(result.accepted), str(result.reason),
                      elapsed, criterion)
    except Exception as exc:
        _LOG.exception('scoring the registrar on %s failed', pair.name)
        return _failure(pair, CROSS_PCR, f'error: scoring: {type(exc).__name__}: {exc}',
                        elapsed, False)


def _run_baseline(pair: Pair, method: str, source: np.ndarray, target: np.ndarray,
                  voxel: float, criterion: str, threshold: float) -> PairRecord:
    from .baselines import run_baseline

    start = time.perf_counter()
    try:
        result = run_baseline(method, source, target, voxel_size=voxel)
    except CrossPCRError as exc:
        return _failure(pair, method, f'error: {exc}', time.perf_counter() - start, None)
    except Exception as exc:  # a third-party failure on one pair must not end the run
        _LOG.warning('%s on %s failed: %s', method, pair.name, exc)
        # Its time until it failed counts, as a failed registration's does (and the bench's).
        return _failure(pair, method, f'error: {type(exc).__name__}: {exc}',
                        time.perf_counter() - start, None)
    try:
        ir = metrics.inlier_ratio(result.correspondences_source, result.correspondences_target,
                                  pair.T_target_source, threshold)
        return _score(pair, method, source, result.T_target_source, ir,
                      len(result.correspondences_source), None, '', result.time_s, criterion)
    except Exception as exc:
        _LOG.warning('scoring %s on %s failed: %s', method, pair.name, exc)
        return _failure(pair, method, f'error: scoring: {type(exc).__name__}: {exc}',
                        result.time_s, None)


def _score(pair: Pair, method: str, source: np.ndarray, T_est: np.ndarray, ir: float,
           num_correspondences: int, accepted: bool | None, reason: str, time_s: float,
           criterion: str) -> PairRecord:
    T_est = np.array(T_est, dtype=np.float64)
    re, te = metrics.transform_errors(T_est, pair.T_target_source)
    rmse = metrics.alignment_rmse(source, T_est, pair.T_target_source)
    success = metrics.is_success(re, te, rmse=rmse, criterion=criterion)
    return PairRecord(pair.name, method, T_est, re, te, rmse, ir, int(num_correspondences),
                      accepted, reason, success, float(time_s))


def _failure(pair: Pair, method: str, reason: str, time_s: float,
             accepted: bool | None) -> PairRecord:
    return PairRecord(pair.name, method, None, math.nan, math.nan, math.nan, 0.0, 0, accepted,
                      reason, False, float(time_s))


def _resolve(root: Path, value: str) -> Path:
    path = Path(value).expanduser()
    return path if path.is_absolute() else root / path


def _versions() -> dict[str, str]:
    from .. import __version__

    return {'cross_pcr_ros': __version__, 'numpy': np.__version__,
            'python': platform.python_version()}


def _num(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _fmt(value: float, width: int, digits: int) -> str:
    return f'{"-":>{width}}' if not math.isfinite(value) else f'{value:{width}.{digits}f}'


def _clip(text: str, width: int) -> str:
    """``text`` in ``width`` characters: its start and its end, which tell pairs apart (the
    scene folder, the file numbers), joined by ``~``."""
    if len(text) <= width:
        return text
    head = (width - 1) // 3
    return text[:head] + '~' + text[len(text) - (width - 1 - head):]
