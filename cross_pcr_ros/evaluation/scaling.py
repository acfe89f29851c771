"""How this project's latency and memory grow with the input: ``cross-pcr scaling``.

Two sweeps and a backend comparison, each on the project's synthetic data
(:mod:`cross_pcr_ros.data.synthetic`), each point repeated and summarised by its median:

source size
    one full 640 x 480 depth frame (about 300k points) randomly subsampled to 5k ... 300k points,
    registered end to end (prepare the frame, match, estimate, check) against a map prepared
    once, from an initial guess 0.2 m / 10 deg off the truth (``prior.mode=restrict``).
feature backends
    the largest source once more with each other feature backend asked for (``--backends``,
    default the learned one), against the map prepared with that backend.
rivals
    the largest source against the same map by what a user would run instead (``--rivals``):
    ``track``, this registrar from the same guess with ``prior.mode=track`` (the guess refined
    alone first, the chain only if that answer fails a check), ``global``, this registrar
    without the guess (the map prepared once, as above), and
    ``fpfh_ransac``, Open3D FPFH + RANSAC (100k iterations) with the benchmark's settings for
    camera-vs-LiDAR pairs (:data:`RIVAL_VOXEL`), the map's FPFH computed once outside the timing
    (:func:`~cross_pcr_ros.evaluation.baselines.prepare_fpfh`), so both sides pay for the frame
    only; ``fpfh_ransac_equal``, the same at this registrar's settings (its dense voxel,
    ``pyramid.voxel_size``, instead of :data:`RIVAL_VOXEL`); and ``decoded``, this registrar
    from the guess as in the source sweep, but with the frame decoded inside the timing from
    the ``sensor_msgs/PointCloud2`` a depth camera sends (640 x 480, organised, x, y, z and a
    packed rgb; pixels without depth NaN), as the node decodes it: the whole path from the
    message to the answer (needs the ROS message packages).
map size
    a map of 100k ... 10M points made of copies of one room's 16-beam LiDAR map laid out on a
    grid (a building of identical rooms: only the guess tells them apart). Two ways:
    ``crop`` builds a :class:`~cross_pcr_ros.core.MapIndex` once (reported separately) and per
    frame crops a sphere of ``crop_radius`` around where the guess puts the frame's median point
    (as the node does), prepares the crop and registers;
    ``crop_track`` does the same with ``prior.mode=track`` (the node's default): a crop is
    prepared without its descriptors (:class:`~cross_pcr_ros.core.LocalMap`), which a tracked
    frame does not need, so a crop change costs less there;
    ``whole`` prepares the whole map per frame, the cost a user pays without cropping (and its
    accuracy: the dense cap then thins the map everywhere).

Memory is the peak resident set size above the level just before the call, measured as in the
benchmark suite (:class:`~cross_pcr_ros.evaluation.bench.PeakMemory`); it includes everything
the call allocates (NumPy, SciPy and Open3D buffers), not only Python objects. The growth
exponent of a curve is the least-squares slope of log(latency) over log(size) through all of
its points (1 = linear).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
import json
import logging
import math
from pathlib import Path
import time
from typing import Any, Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ..core import LocalMap, MapIndex, Registrar, RegistrarConfig
from ..core.errors import CrossPCRError
from ..core.geometry import relative_motion
from . import baselines, metrics
from .bench import environment, PeakMemory, PROFILES
from .figures import pyplot

LOG = logging.getLogger(__name__)

#: Source sizes of the sweep [points]; the last one is a whole frame.
SOURCE_SIZES = (5_000, 10_000, 20_000, 50_000, 100_000, 200_000, 300_000)
#: Map sizes of the sweep [points].
MAP_SIZES = (100_000, 300_000, 1_000_000, 3_000_000, 10_000_000)
#: Largest map prepared whole per frame (beyond it only the cropped variant runs).
DEFAULT_WHOLE_LIMIT = 10_000_000
#: Crop radius [m] about where the guess puts the frame's median point: the frame's extent about
#: it (an indoor depth camera's range) and the guess's error.
DEFAULT_CROP_RADIUS = 6.0
#: Synthetic seed of the frame and the room, of the test split (it times; it tunes nothing).
DEFAULT_SEED = 1000
#: Voxel of the Open3D rival [m]: the benchmark's for camera-vs-LiDAR pairs.
RIVAL_VOXEL = PROFILES['synthetic_lidar'].baseline_voxel
_RIVAL_TITLES = {'decoded': 'this registrar from the guess, decoding the PointCloud2 too',
                 'track': 'this registrar tracking from the guess (`prior.mode=track`)',
                 'global': 'this registrar, no guess',
                 'fpfh_ransac': 'Open3D FPFH + RANSAC, 100k iterations',
                 'fpfh_ransac_equal': "Open3D FPFH + RANSAC, 100k iterations, at this "
                                      "registrar's voxel"}
#: The rivals without a self-check (no accepted count).
_UNCHECKED_RIVALS = ('fpfh_ransac', 'fpfh_ransac_equal')
#: What the ``rival`` sweep can time on the largest source (module doc).
RIVALS = tuple(_RIVAL_TITLES)
MARKDOWN_NAME = 'scaling.md'
JSON_NAME = 'scaling.json'
PLOT_NAME = 'scaling.png'


@dataclass(frozen=True)
class Point:
    """One size of one sweep: medians over the repeats."""

    sweep: str
    size: int
    latency_s: float
    peak_mib: float
    rotation_error_deg: float
    translation_error_m: float
    accepted: int
    repeats: int
    extra: dict[str, float] = field(default_factory=dict)
    #: What the point measured besides its size (the feature backend of a ``backend`` point).
    label: str = ''
    #: Repeats right on their own (RE and TE of the same repeat); None in reports from before
    #: it was counted (their "right" read the medians, which may come from two repeats).
    right: int | None = None


@dataclass
class ScalingReport:
    points: list[Point]
    settings: dict[str, Any]
    environment: dict[str, Any]
    #: Median wall time per registrar stage [ms] of the largest source of the source sweep.
    profile: dict[str, float] = field(default_factory=dict)

    def curve(self, sweep: str) -> list[Point]:
        return [p for p in self.points if p.sweep == sweep]

    def growth(self, sweep: str) -> float:
        """Least-squares slope of log(latency) over log(size) through every point of the
        sweep (1 = linear), not only its two ends (whose ratio one slow or fast end would
        decide)."""
        pts = [p for p in self.curve(sweep) if p.latency_s > 0 and p.size > 0]
        # Sweeps of one size (the backends, the rivals) have no growth.
        if len({p.size for p in pts}) < 2:
            return math.nan
        x = np.log([p.size for p in pts])
        y = np.log([p.latency_s for p in pts])
        return float(np.polyfit(x, y, 1)[0])

    def to_dict(self) -> dict[str, Any]:
        return {'settings': self.settings, 'environment': self.environment,
                'profile_ms': self.profile,
                'growth': {s: _finite(self.growth(s)) for s in self.sweeps()},
                'points': [{k: _finite(v) if isinstance(v, float) else v
                            for k, v in asdict(p).items()} for p in self.points]}

    def sweeps(self) -> list[str]:
        return list(dict.fromkeys(p.sweep for p in self.points))


def run_scaling(*, source_sizes: Sequence[int] = SOURCE_SIZES,
                map_sizes: Sequence[int] = MAP_SIZES, repeats: int = 3,
                crop_radius: float = DEFAULT_CROP_RADIUS,
                whole_limit: int = DEFAULT_WHOLE_LIMIT, seed: int = DEFAULT_SEED,
                config: RegistrarConfig | None = None, command: Sequence[str] | None = None,
                on_point: Callable[[Point], None] | None = None,
                backends: Sequence[str] = (), rivals: Sequence[str] = ()) -> ScalingReport:
    """Run both sweeps and return the report (see the module doc).

    :param backends: other feature backends (``features.backend`` values) registered on the
        largest source as well, each against the map prepared with it (sweep ``backend``, one
        point per backend; a backend that cannot run, e.g. without torch, is listed in the
        report's ``unavailable_backends`` with the reason).
    :param rivals: names of :data:`RIVALS` timed on the largest source (sweep ``rival``, one
        point each; an unknown name or a missing package is listed in ``unavailable_rivals``).
    """
    from ..data.synthetic import make_well_posed_pair

    base = config or RegistrarConfig()
    cfg = base.replace(**{'prior.mode': 'restrict'})
    registrar = Registrar(cfg)
    pair = make_well_posed_pair(seed)
    frame = pair.source
    gt = pair.T_target_source
    guess = _perturbed(gt, rotation_deg=10.0, translation=0.2, seed=seed)
    rng = np.random.default_rng(seed)
    points: list[Point] = []
    stages: list[dict[str, float]] = []

    def emit(point: Point) -> None:
        points.append(point)
        LOG.info('%s %d: %.3f s, %.0f MiB', point.sweep, point.size, point.latency_s,
                 point.peak_mib)
        if on_point is not None:
            on_point(point)

    prepared_map = registrar.prepare(pair.target)
    registrar.register(frame[::10], prepared_map, init_T_target_source=guess)  # warm-up
    largest = min(max(source_sizes, default=0), len(frame))
    for size in source_sizes:
        n = min(int(size), len(frame))
        runs = []
        for _ in range(repeats):
            sub = frame[rng.choice(len(frame), n, replace=False)] if n < len(frame) else frame
            runs.append(_timed(lambda: registrar.register(sub, prepared_map,
                                                          init_T_target_source=guess), gt,
                               stages if n == largest else None))
        emit(_point('source', n, runs))

    # The backends and the rivals all register the same largest source.
    largest_frame = frame if largest >= len(frame) else frame[rng.choice(len(frame), largest,
                                                                         replace=False)]
    unavailable: dict[str, str] = {}
    for backend in dict.fromkeys(b for b in backends if b != cfg.features.backend):
        try:
            other = Registrar(cfg.replace(**{'features.backend': backend}))
            other_map = other.prepare(pair.target)
            other.register(frame[::10], other_map, init_T_target_source=guess)  # warm-up
        except CrossPCRError as exc:
            LOG.warning('backend %s not measured: %s', backend, exc)
            unavailable[backend] = str(exc)
            continue
        runs = [_timed(lambda: other.register(largest_frame, other_map,
                                              init_T_target_source=guess), gt)
                for _ in range(repeats)]
        emit(_point('backend', largest, runs, label=backend))

    unavailable_rivals: dict[str, str] = {}
    for rival in dict.fromkeys(rivals):
        if rival == 'decoded':
            try:
                message = _frame_message(largest_frame)
                from ..ros.pointcloud2 import pointcloud2_to_xyz
            except (ImportError, ValueError) as exc:  # no ROS messages; a larger frame
                LOG.warning('rival %s not measured: %s', rival, exc)
                unavailable_rivals[rival] = str(exc)
                continue
            runs = [_timed(lambda: registrar.register(
                pointcloud2_to_xyz(message, drop_origin=True), prepared_map,
                init_T_target_source=guess), gt) for _ in range(repeats)]
        elif rival == 'track':
            tracker = registrar.replace(**{'prior.mode': 'track'})
            runs = [_timed(lambda: tracker.register(largest_frame, prepared_map,
                                                    init_T_target_source=guess), gt)
                    for _ in range(repeats)]
        elif rival == 'global':
            alone = registrar.replace(**{'prior.mode': base.prior.mode})
            runs = [_timed(lambda: alone.register(largest_frame, prepared_map), gt)
                    for _ in range(repeats)]
        elif rival in _UNCHECKED_RIVALS:
            voxel = RIVAL_VOXEL if rival == 'fpfh_ransac' else cfg.pyramid.voxel_size
            try:
                prepared = baselines.prepare_fpfh(pair.target, voxel)
            except CrossPCRError as exc:
                LOG.warning('rival %s not measured: %s', rival, exc)
                unavailable_rivals[rival] = str(exc)
                continue
            runs = [_timed(lambda: baselines.fpfh_ransac(largest_frame, prepared,
                                                         voxel_size=voxel), gt)
                    for _ in range(repeats)]
        else:
            unavailable_rivals[rival] = f'unknown; one of {", ".join(RIVALS)}'
            continue
        emit(_point('rival', largest, runs, label=rival))

    room = pair.target
    tracker = registrar.replace(**{'prior.mode': 'track'})
    # The crop is centred as the node centres it: where the guess puts the frame's middle.
    middle = guess[:3, :3] @ np.median(frame, axis=0) + guess[:3, 3]
    for size in map_sizes:
        big = _tiled_map(room, int(size))
        start = time.perf_counter()
        with PeakMemory() as mem:
            index = MapIndex(big)
        index_s, index_mib = time.perf_counter() - start, mem.peak_mib
        runs = []
        for _ in range(repeats):
            # A fresh LocalMap per frame: the crop is prepared every time (no cache hit).
            local = LocalMap(index, registrar, radius=crop_radius)
            runs.append(_timed(lambda: registrar.register(
                frame, local.around(middle), init_T_target_source=guess), gt))
        crop_points = float(len(index.crop(middle, crop_radius)))
        emit(_point('map_crop', size, runs, extra={'index_build_s': index_s,
                                                   'index_peak_mib': index_mib,
                                                   'crop_points': crop_points}))
        runs = []
        for _ in range(repeats):
            local = LocalMap(index, tracker, radius=crop_radius)
            runs.append(_timed(lambda: tracker.register(
                frame, local.around(middle), init_T_target_source=guess), gt))
        emit(_point('map_crop_track', size, runs, extra={'crop_points': crop_points}))
        if size <= whole_limit:
            runs = [_timed(lambda: registrar.register(frame, big, init_T_target_source=guess),
                           gt) for _ in range(max(1, repeats if size <= 1_000_000 else 1))]
            emit(_point('map_whole', size, runs))
    settings = {'source_sizes': list(source_sizes), 'map_sizes': list(map_sizes),
                'repeats': repeats, 'crop_radius_m': crop_radius, 'whole_limit': whole_limit,
                'seed': seed, 'frame_points': int(len(frame)), 'room_map_points': int(len(room)),
                'guess_offset': '10 deg about a random axis, 0.2 m',
                'config_overrides': {'prior.mode': 'restrict'},
                'backend': cfg.features.backend, 'other_backends': list(backends),
                'unavailable_backends': unavailable, 'rivals': list(rivals),
                'rival_voxel_m': RIVAL_VOXEL, 'registrar_voxel_m': cfg.pyramid.voxel_size,
                'unavailable_rivals': unavailable_rivals}
    profile = {}
    if stages:
        names = list(dict.fromkeys(k for run in stages for k in run))
        profile = {k: float(np.median([run.get(k, 0.0) for run in stages])) for k in names}
    return ScalingReport(points, settings, environment(command), profile)


def _timed(call: Callable[[], Any], gt: np.ndarray,
           stages: list[dict[str, float]] | None = None) -> tuple:
    with PeakMemory() as mem:
        start = time.perf_counter()
        try:
            result = call()
        except CrossPCRError as exc:
            LOG.warning('failed: %s', exc)
            result = None
        except Exception:  # a rival's (or a defect's) error on one size: that point fails
            LOG.exception('failed')
            result = None
        elapsed = time.perf_counter() - start
    if result is None:
        return elapsed, mem.peak_mib, math.nan, math.nan, False
    if stages is not None:
        stages.append(dict(result.timings_ms))
    rot, trans = relative_motion(result.T_target_source, gt)
    # A baseline has no self-check: it counts as not accepted.
    return (elapsed, mem.peak_mib, float(rot), float(trans),
            bool(getattr(result, 'accepted', False)))


def _point(sweep: str, size: int, runs: list, extra: dict[str, float] | None = None,
           label: str = '') -> Point:
    arr = np.array([r[:4] for r in runs], dtype=np.float64)

    def error(column: np.ndarray) -> float:
        # A repeat that raised (NaN) counts as infinitely wrong: the median stays that of the
        # repeats, so one raising does not fail a point that most repeats got right, and one
        # right repeat does not pass a point that the others missed.
        value = float(np.median(np.where(np.isnan(column), np.inf, column)))
        return value if math.isfinite(value) else math.nan

    return Point(sweep=sweep, size=int(size), latency_s=float(np.median(arr[:, 0])),
                 peak_mib=float(np.median(arr[:, 1])),
                 rotation_error_deg=error(arr[:, 2]),
                 translation_error_m=error(arr[:, 3]),
                 accepted=int(sum(r[4] for r in runs)), repeats=len(runs), extra=extra or {},
                 label=label, right=int(sum(metrics.is_success(r[2], r[3]) for r in runs)))


def _frame_message(points: np.ndarray, *, width: int = 640, height: int = 480) -> Any:
    """The PointCloud2 a 640 x 480 RGB-D camera sends with ``points`` (N, 3) [m] as its
    pixels with depth: organised, x, y, z and a packed rgb (16 bytes a point), the pixels
    left over NaN (no depth), at most ``width`` x ``height`` points.

    :raises ImportError: without the ROS message packages.
    """
    from ..ros.pointcloud2 import xyz_to_pointcloud2
    if len(points) > width * height:
        raise ValueError(f'{len(points)} points do not fit a {width} x {height} frame')
    grid = np.full((height * width, 3), np.nan, dtype=np.float32)
    grid[:len(points)] = points
    rgb = np.zeros((height * width, 3), dtype=np.uint8)
    rgb[:len(points)] = 128
    return xyz_to_pointcloud2(grid.reshape(height, width, 3), frame_id='camera',
                              rgb=rgb.reshape(height, width, 3))


def _perturbed(T: np.ndarray, *, rotation_deg: float, translation: float,
               seed: int) -> np.ndarray:
    rng = np.random.default_rng((seed, 7))
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    out = T.copy()
    turn = Rotation.from_rotvec(axis / np.linalg.norm(axis) * math.radians(rotation_deg))
    out[:3, :3] = turn.as_matrix() @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + translation * direction / np.linalg.norm(direction)
    return out


def _tiled_map(room: np.ndarray, size: int) -> np.ndarray:
    """``size`` points: copies of ``room`` on a square grid of tiles, tile 0 at the origin.

    Copies after the first are jittered by 1 cm so that they are not exact duplicates.
    """
    span = np.ptp(room, axis=0) + 1.0
    tiles = -(-size // len(room))
    side = math.ceil(math.sqrt(tiles))
    out = np.empty((tiles * len(room), 3), dtype=np.float32)
    rng = np.random.default_rng(0)
    for t in range(tiles):
        i, j = divmod(t, side)
        block = room + np.array([i * span[0], j * span[1], 0.0], dtype=np.float32)
        if t:
            block = block + rng.normal(0.0, 0.01, block.shape).astype(np.float32)
        out[t * len(room):(t + 1) * len(room)] = block
    return out[:size]


# -- report -----------------------------------------------------------------------------------
def format_markdown(report: ScalingReport, plot: str | None) -> str:
    env = report.environment
    hw = env.get('hardware', {})
    s = report.settings
    lines = [
        '# Scaling: latency and memory against input size', '',
        'Measured by `cross-pcr scaling` (`cross_pcr_ros/evaluation/scaling.py`; the module '
        'doc says how). Regenerate with `make bench` or:', '',
        f'    {env.get("command") or "cross-pcr scaling --output-dir docs"}', '',
        f'- date {env.get("date")}, revision {env.get("source_revision")}; CPU '
        f'{hw.get("cpu")}, {hw.get("cores")} cores; load average at the start '
        f'{env.get("load_average")}',
        f'- frame: synthetic seed {s["seed"]}, {s["frame_points"]} points (640 x 480); '
        f'guess {s["guess_offset"]} off the truth, `prior.mode=restrict`; '
        f'{s["repeats"]} repeats per size, medians (a whole map beyond 1,000,000 points '
        'once)',
        f'- maps: copies of one room\'s 16-beam LiDAR map ({s["room_map_points"]} points) on a '
        f'grid; crop radius {s["crop_radius_m"]} m about where the guess puts the frame\'s median '
        'point', '',
    ]
    if plot:
        lines += [f'![latency and memory against input size]({plot})', '']
    if report.profile:
        total = report.profile.get('total', math.nan)
        lines += ['## Where the time goes (largest source, map prepared once)', '',
                  'Median wall time per stage of the registrar (`RegistrationResult.timings_ms`) '
                  'over the runs of the largest source of the source sweep. With more than one '
                  'thread in the block pool two stages run beside others and keep their own '
                  'times (`guess_refinement` beside `prepare_source`, `refinement` beside '
                  '`ambiguity`), so the shares add up to more than 100 %:', '',
                  '| stage | time [ms] | share |', '|---|---|---|']
        for name, ms in sorted(report.profile.items(), key=lambda kv: -kv[1]):
            if name != 'total':
                lines.append(f'| {name} | {ms:.0f} | {ms / total:.0%} |')
        lines += [f'| total | {total:.0f} | |', '']
    others = report.curve('backend')
    largest = max(report.curve('source'), key=lambda p: p.size, default=None)
    if others or s.get('unavailable_backends'):
        lines += ['## Feature backends on the largest source (map prepared once)', '',
                  'The same frame, map and guess; the map is prepared with each backend.', '',
                  '| backend | points | latency [s] | peak memory [MiB] | RE [deg] | TE [m] | '
                  'accepted |', '|---|---|---|---|---|---|---|']
        rows = ([(s.get('backend', 'default'), largest)] if largest else []) + \
            [(p.label, p) for p in others]
        for name, p in rows:
            lines.append(f'| {name} | {p.size:,} | {p.latency_s:.3f} | {p.peak_mib:.0f} | '
                         f'{p.rotation_error_deg:.2f} | {p.translation_error_m:.3f} | '
                         f'{p.accepted}/{p.repeats} |')
        for name, why in s.get('unavailable_backends', {}).items():
            lines.append(f'| {name} | - | not measured: {why} | | | | |')
        lines.append('')
    rivals = report.curve('rival')
    if rivals or s.get('unavailable_rivals'):
        lines += ['## Against the alternatives on the largest source', '',
                  'The same frame and map. This registrar from the guess is the largest source '
                  'above; decoding the PointCloud2 too, it takes the frame as a 640 x 480 '
                  'RGB-D camera sends it (organised, x, y, z and rgb, pixels without depth '
                  'NaN) and decodes it inside the timing, as the node does; '
                  'tracking (`prior.mode=track`) it refines the guess alone first and '
                  'runs the chain only when that answer fails a check; without the guess it '
                  'runs its global search (the map prepared once). '
                  'Open3D FPFH + RANSAC runs with the camera-vs-LiDAR settings of the benchmark '
                  f'({s.get("rival_voxel_m", RIVAL_VOXEL):g} m voxel, normals within 2x, FPFH '
                  'within 5x, inlier distance 1.5x, confidence 0.999), the FPFH of the map '
                  "computed once outside the timing; it has no self-check. At this registrar's "
                  f'voxel ({s.get("registrar_voxel_m", math.nan):g} m) it runs with the same '
                  'multiples of that voxel. Success: RE < '
                  f'{metrics.MAX_ROTATION_ERROR_DEG:g} deg and TE < '
                  f'{metrics.MAX_TRANSLATION_ERROR:g} m.', '',
                  '| method | points | latency [s] | peak memory [MiB] | RE [deg] | TE [m] | '
                  'right | accepted |', '|---|---|---|---|---|---|---|---|']
        rows = ([('this registrar from the guess', largest, True)] if largest else []) + \
            [(_RIVAL_TITLES.get(p.label, p.label), p, p.label not in _UNCHECKED_RIVALS)
             for p in rivals]
        for name, p, checks in rows:
            if p.right is not None:
                right = f'{p.right}/{p.repeats}'
            else:
                right = ('yes' if metrics.is_success(p.rotation_error_deg, p.translation_error_m)
                         else 'no')
            lines.append(f'| {name} | {p.size:,} | {p.latency_s:.3f} | {p.peak_mib:.0f} | '
                         f'{p.rotation_error_deg:.2f} | {p.translation_error_m:.3f} | '
                         f'{right} | '
                         f'{f"{p.accepted}/{p.repeats}" if checks else "-"} |')
        for name, why in s.get('unavailable_rivals', {}).items():
            lines.append(f'| {name} | - | not measured: {why} | | | | | |')
        lines.append('')
    for sweep, title in (('source', 'Source size (map prepared once)'),
                         ('map_crop', "Map size, cropped about the frame's middle under the "
                          'guess'),
                         ('map_crop_track', "Map size, cropped about the frame's middle under "
                          'the guess, tracking '
                          '(`prior.mode=track`, the crop without descriptors)'),
                         ('map_whole', 'Map size, whole map prepared per frame')):
        pts = report.curve(sweep)
        if not pts:
            continue
        lines += [f'## {title}', '',
                  f'Growth exponent of the latency (least-squares log-log slope through every '
                  f'size, 1 = linear): {report.growth(sweep):.2f}', '']
        head = ['points', 'latency [s]', 'peak memory [MiB]', 'RE [deg]', 'TE [m]', 'accepted']
        if sweep == 'map_crop':
            head += ['crop points', 'index build [s]', 'index memory [MiB]']
        elif sweep == 'map_crop_track':
            head += ['crop points']
        lines.append('| ' + ' | '.join(head) + ' |')
        lines.append('|' + '---|' * len(head))
        for p in pts:
            row = [f'{p.size:,}', f'{p.latency_s:.3f}', f'{p.peak_mib:.0f}',
                   f'{p.rotation_error_deg:.2f}', f'{p.translation_error_m:.3f}',
                   f'{p.accepted}/{p.repeats}']
            if sweep == 'map_crop':
                row += [f'{p.extra.get("crop_points", math.nan):,.0f}',
                        f'{p.extra.get("index_build_s", math.nan):.2f}',
                        f'{p.extra.get("index_peak_mib", math.nan):.0f}']
            elif sweep == 'map_crop_track':
                row += [f'{p.extra.get("crop_points", math.nan):,.0f}']
            lines.append('| ' + ' | '.join(row) + ' |')
        lines.append('')
    return '\n'.join(lines)


def write_plot(report: ScalingReport, path: Path) -> bool:
    """Latency and memory against size, log-log; False (with a log line) without matplotlib."""
    plt = pyplot(LOG)
    if plt is None:
        return False
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    panels = (('source', 'source points (map prepared once)'),
              ('map', 'map points'))
    for col, (sweep, label) in enumerate(panels):
        names = ['source'] if sweep == 'source' else ['map_crop', 'map_crop_track', 'map_whole']
        for name in names:
            pts = report.curve(name)
            if not pts:
                continue
            x = [p.size for p in pts]
            axes[0, col].plot(x, [p.latency_s for p in pts], 'o-', label=name)
            axes[1, col].plot(x, [max(p.peak_mib, 0.1) for p in pts], 'o-', label=name)
        for row, ylabel in enumerate(('latency [s]', 'peak memory above start [MiB]')):
            ax = axes[row, col]
            ax.set_xscale('log')
            ax.set_yscale('log')
            ax.set_xlabel(label)
            ax.set_ylabel(ylabel)
            ax.grid(True, which='both', alpha=0.3)
            ax.legend()
    fig.suptitle('cross_pcr_ros scaling, ' + str(report.environment.get('hardware', {})
                                                   .get('cpu', '')))
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def write_report(report: ScalingReport, output_dir: str | Path) -> list[Path]:
    """Write ``scaling.md``, ``scaling.json`` and (with matplotlib) ``scaling.png``."""
    folder = Path(output_dir)
    folder.mkdir(parents=True, exist_ok=True)
    png = folder / PLOT_NAME
    plotted = write_plot(report, png)
    md = folder / MARKDOWN_NAME
    md.write_text(format_markdown(report, PLOT_NAME if plotted else None))
    js = folder / JSON_NAME
    js.write_text(json.dumps(report.to_dict(), indent=1, allow_nan=False) + '\n')
    return [md, js] + ([png] if plotted else [])


def _finite(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None
