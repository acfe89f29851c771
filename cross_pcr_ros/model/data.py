"""Training data: pairs with ground truth turned into pyramid samples, synthetic and real.

A :class:`TrainingSample` is what one training step sees: the source and target voxel pyramids
(densest first, as :func:`cross_pcr_ros.core.pointcloud.build_pyramid` makes them and the
registrar caps them), the ground truth ``T_target_source`` and a metadata mapping.

Sources of pairs:

- :class:`SyntheticPairDataset`: deterministic in the seed, from
  :mod:`cross_pcr_ros.data.synthetic`. Kinds: ``camera_lidar`` and ``camera_sfm`` (cross-source:
  a depth-camera view against a 16-beam LiDAR map or an SfM-like cloud of the room, the map
  cropped around the view), ``camera_camera`` and ``lidar_lidar`` (same-source: two nearby views
  of the room, or two single LiDAR scans from different spots).
- :class:`RealPairDataset` over :func:`threedmatch_pairs` (3DMatch layout) or
  :func:`threedcsr_pairs` (3DCSR layout); see ``docs/training.md`` for the folder layouts.
- :class:`CachedPairDataset`: samples written as ``.npz`` by :func:`write_samples` (``cross-pcr
  synth``), so that training reads them quickly.

Augmentation (:func:`make_sample`, all drawn from the sample's seed): the target is cropped to
the view (maps only), voxel-downsampled at a size drawn from ``target_voxel_choices`` (the
paper's density-difference setting), both clouds get Gaussian noise, and the source is rotated
about its centroid (full SO(3) about a random axis, yaw-only about gravity, or not at all); the
ground truth follows the rotation.

Splits by seed (:data:`SPLITS`): train 10000-19999, val 20000-20999; test 1000-1099 is the
benchmark's synthetic test set (``cross-pcr bench``), never trained on.

Nothing here imports torch: ``cross-pcr synth`` runs without it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
import json
import logging
import math
import numbers
import os
from pathlib import Path
import re
from typing import Any, Callable, Iterable, Mapping, Sequence
import zipfile

import numpy as np
from scipy.spatial import cKDTree

from ..core.errors import ConfigError, InputError
from ..core.pointcloud import build_pyramid, cap_points, farthest_point_sampling, voxel_downsample

_LOG = logging.getLogger(__name__)

#: Seed ranges of the synthetic splits (end exclusive). ``test`` is the benchmark's set.
SPLITS: Mapping[str, range] = {
    'train': range(10000, 20000),
    'val': range(20000, 21000),
    'test': range(1000, 1100),
}
#: Sample kinds and the ``--kind`` groups of them.
KINDS = ('camera_lidar', 'camera_sfm', 'camera_camera', 'lidar_lidar')
KIND_GROUPS: Mapping[str, tuple[str, ...]] = {
    'lidar': ('camera_lidar',),
    'sfm': ('camera_sfm',),
    'cross': ('camera_lidar', 'camera_sfm'),
    'same': ('camera_camera', 'lidar_lidar'),
    'mixed': KINDS,
    **{k: (k,) for k in KINDS},
}
SAME_SOURCE_KINDS = frozenset({'camera_camera', 'lidar_lidar', '3dmatch'})
#: Version of the ``.npz`` sample layout.
SAMPLE_FORMAT = 1
#: Distance under ground truth within which a source point overlaps the target [m].
OVERLAP_DISTANCE = 0.1

# Random stream tags of this module (the synthetic generator uses 1-5 for its own).
_KIND, _AUG, _SAME_CAMERA, _SAME_LIDAR = 101, 102, 103, 104


@dataclass(frozen=True)
class DataConfig:
    """How pairs become training samples.

    :ivar voxel_size: dense voxel of the pyramid [m]; must equal the model's.
    :ivar num_levels: pyramid levels (voxel ``voxel_size * 2**l``); must equal the model's.
    :ivar max_dense_points: cap on dense points per cloud (random subset, as the registrar).
    :ivar max_sparse_points: cap on superpoints per cloud (farthest point sampling).
    :ivar kind: a key of :data:`KIND_GROUPS` (synthetic pairs only).
    :ivar kind_weights: relative frequency of each of :data:`KINDS` within ``kind``.
    :ivar rotation: source rotation: ``so3`` (random axis), ``yaw`` (about gravity) or ``none``.
    :ivar max_rotation_deg: largest rotation angle [deg] (uniform in [0, max]).
    :ivar target_voxel_choices: the target is voxel-downsampled at one of these sizes [m]
        (uniform choice; 0 = untouched; empty = off).
    :ivar noise_sigma: Gaussian noise added to both clouds [m] (0 = off).
    :ivar target_crop_margin: a map target keeps its points within this margin of the box of
        the view under ground truth [m] (0 = the whole map).
    :ivar source_voxel_size: clouds are first voxelised at this size [m] to bound the cost
        (0 = off); finer than ``voxel_size``.
    :ivar camera_width: simulated depth image width [px].
    :ivar camera_height: simulated depth image height [px].
    :ivar camera_fx: simulated focal length [px].
    :ivar beams: simulated LiDAR beams.
    :ivar same_view_shift: [m, deg] largest translation per horizontal axis (0.3 times it
        vertically) and yaw between the two views of a ``camera_camera`` pair.
    :ivar min_pair_overlap: a ``camera_camera`` pair is redrawn (a few times) below this
        overlap (``lidar_lidar`` pairs are kept as drawn).
    """

    voxel_size: float = 0.05
    num_levels: int = 3
    max_dense_points: int = 5000
    max_sparse_points: int = 256
    kind: str = 'mixed'
    kind_weights: tuple[float, ...] = (0.4, 0.3, 0.15, 0.15)
    rotation: str = 'so3'
    max_rotation_deg: float = 180.0
    target_voxel_choices: tuple[float, ...] = (0.05, 0.1)
    noise_sigma: float = 0.005
    target_crop_margin: float = 1.0
    source_voxel_size: float = 0.025
    camera_width: int = 640
    camera_height: int = 480
    camera_fx: float = 525.0
    beams: int = 16
    same_view_shift: tuple[float, float] = (0.6, 35.0)
    min_pair_overlap: float = 0.3

    def __post_init__(self) -> None:
        if self.kind not in KIND_GROUPS:
            raise ConfigError(f'data.kind: unknown kind {self.kind!r}; one of '
                              f'{", ".join(KIND_GROUPS)}')
        if self.rotation not in ('so3', 'yaw', 'none'):
            raise ConfigError(f'data.rotation: expected so3, yaw or none, got {self.rotation!r}')
        if len(self.kind_weights) != len(KINDS) or min(self.kind_weights) < 0:
            raise ConfigError(f'data.kind_weights: {len(KINDS)} non-negative weights, got '
                              f'{self.kind_weights!r}')
        if not self.voxel_size > 0 or self.num_levels < 2:
            raise ConfigError(f'data: need voxel_size > 0 and num_levels >= 2, got '
                              f'{self.voxel_size}, {self.num_levels}')
        positive = ('max_dense_points', 'max_sparse_points', 'camera_width', 'camera_height',
                    'camera_fx', 'beams')
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f'data.{name} must be > 0, got {getattr(self, name)!r}')
        at_least_zero = ('max_rotation_deg', 'noise_sigma', 'target_crop_margin',
                         'source_voxel_size', 'min_pair_overlap')
        for name in at_least_zero:
            if not getattr(self, name) >= 0:
                raise ConfigError(f'data.{name} must be >= 0, got {getattr(self, name)!r}')
        if min(self.target_voxel_choices, default=0.0) < 0 or len(self.same_view_shift) != 2 \
                or min(self.same_view_shift) < 0:
            raise ConfigError('data: target_voxel_choices and same_view_shift (two values) '
                              'must not be negative, got '
                              f'{self.target_voxel_choices!r}, {self.same_view_shift!r}')

    def replace(self, **changes: Any) -> DataConfig:
        """Copy with some fields changed: unknown names and values of the wrong type (text
        for a number, a real number for an integer) are refused, lists become tuples.

        :raises ConfigError: an unknown name, a wrong type or a value out of range.
        """
        known = {f.name: f for f in fields(self)}
        out = {}
        for key, value in changes.items():
            if key not in known:
                raise ConfigError(f'data: unknown key {key!r}; one of {", ".join(known)}')
            default = getattr(self, key)
            if isinstance(default, tuple):
                items = value if isinstance(value, (list, tuple)) else [value]
                value = tuple(_number(f'data.{key}', v, float) for v in items)
            elif isinstance(default, bool):
                if not isinstance(value, (bool, np.bool_)):
                    raise ConfigError(f'data.{key} must be a bool, got {value!r}')
                value = bool(value)
            elif isinstance(default, (int, float)):
                value = _number(f'data.{key}', value, type(default))
            elif not isinstance(value, str):
                raise ConfigError(f'data.{key} must be a string, got {value!r}')
            out[key] = value
        return replace(self, **out)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def _number(key: str, value: Any, kind: type) -> int | float:
    """``value`` as a finite number of ``kind`` (int or float); an int takes no real number."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real) or (
            kind is int and not isinstance(value, numbers.Integral)):
        raise ConfigError(f'{key} must be {"an int" if kind is int else "a number"}, '
                          f'got {value!r}')
    try:
        finite = math.isfinite(value)
    except OverflowError:   # an int too large for a float
        finite = False
    if not finite:
        raise ConfigError(f'{key} must be finite, got {value!r}')
    return kind(value)


@dataclass(frozen=True, eq=False)
class TrainingSample:
    """One training pair.

    :ivar source_levels: ``num_levels`` (N_l, 3) float32 arrays [m], source frame, densest first;
        the last level holds the superpoints.
    :ivar target_levels: the same for the target, target frame.
    :ivar T_target_source: (4, 4) float64 ground truth: maps source points into the target frame.
    :ivar meta: JSON-ready facts (``name``, ``kind``, ``seed``, ``same_source``, ``voxel_size``,
        ``num_levels``, ``overlap``, ``target_voxel``, ``rotation_deg``, ``up_source`` (gravity
        up in the source frame), ...); treat as read-only.
    """

    source_levels: tuple[np.ndarray, ...]
    target_levels: tuple[np.ndarray, ...]
    T_target_source: np.ndarray
    meta: Mapping[str, Any]

    @property
    def name(self) -> str:
        """Unique name of the sample (also its file stem in a cache)."""
        return str(self.meta.get('name', 'sample'))

    @property
    def same_source(self) -> bool:
        """Whether both clouds come from the same kind of sensor (RMSE success criterion)."""
        return bool(self.meta.get('same_source', False))

    def save(self, path: str | os.PathLike) -> Path:
        """Write the sample as an uncompressed ``.npz`` (levels, ground truth, JSON meta)."""
        path = Path(path)
        arrays = {'T_target_source': np.asarray(self.T_target_source, np.float64),
                  'meta': np.array(json.dumps({**self.meta, 'format': SAMPLE_FORMAT}))}
        for side, levels in (('source', self.source_levels), ('target', self.target_levels)):
            for i, level in enumerate(levels):
                arrays[f'{side}_level_{i}'] = np.asarray(level, np.float32)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + '.part')
        with open(tmp, 'wb') as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> TrainingSample:
        """Read a sample written by :meth:`save`.

        :raises InputError: the file is missing or not a sample.
        """
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z['meta']))
                levels = {side: tuple(z[f'{side}_level_{i}'] for i in range(
                    sum(1 for k in z.files if k.startswith(f'{side}_level_'))))
                    for side in ('source', 'target')}
                T = np.asarray(z['T_target_source'], np.float64)
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise InputError(f'{path}: not a training sample: {err}') from err
        if T.shape != (4, 4) or not levels['source'] or not levels['target']:
            raise InputError(f'{path}: not a training sample (levels or ground truth missing)')
        return cls(levels['source'], levels['target'], T, meta)

    def __repr__(self) -> str:
        sizes = ['/'.join(str(len(p)) for p in lv)
                 for lv in (self.source_levels, self.target_levels)]
        return (f'TrainingSample({self.name!r}, kind={self.meta.get("kind")!r}, '
                f'source={sizes[0]}, target={sizes[1]}, '
                f'overlap={float(self.meta.get("overlap", math.nan)):.2f})')


@dataclass(frozen=True)
class RawPair:
    """A pair before augmentation.

    :ivar source: (N, 3) float32 points [m], source frame.
    :ivar target: (M, 3) float32 points [m], target frame.
    :ivar T_target_source: (4, 4) float64 ground truth.
    :ivar up_source: (3,) unit gravity-up direction in the source frame (yaw rotations).
    :ivar crop_target: whether the target is a map to crop around the view.
    :ivar meta: JSON-ready facts carried into the sample.
    """

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    up_source: np.ndarray
    crop_target: bool
    meta: Mapping[str, Any]


# -- pyramid and augmentation ---------------------------------------------------------------------
def make_levels(points: np.ndarray, *, voxel_size: float, num_levels: int,
                max_dense_points: int, max_sparse_points: int,
                rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Pyramid of one cloud as the registrar prepares it.

    :param points: (N, 3) float32 points [m].
    :returns: ``num_levels`` (N_l, 3) float32 arrays; the dense level capped to a random subset
        of ``max_dense_points``, the sparse level to ``max_sparse_points`` by farthest point
        sampling.
    """
    levels = build_pyramid(np.ascontiguousarray(points, np.float32), voxel_size, num_levels)
    levels[0] = cap_points(levels[0], max_dense_points, rng)
    if len(levels[-1]) > max_sparse_points:
        levels[-1] = levels[-1][farthest_point_sampling(levels[-1], max_sparse_points)]
    return tuple(np.ascontiguousarray(level, np.float32) for level in levels)


def random_rotation(rng: np.random.Generator, mode: str, max_angle_deg: float,
                    up: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """A random rotation: angle uniform in [0, max], axis uniform on the sphere (``so3``) or
    ``up`` (``yaw``); ``none`` gives the identity.

    :returns: (3, 3) float64 rotation and its angle [deg].
    """
    if mode == 'none' or max_angle_deg <= 0:
        return np.eye(3), 0.0
    if mode == 'yaw':
        axis = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, np.float64)
    else:
        axis = rng.normal(size=3)
    axis = axis / max(np.linalg.norm(axis), 1e-12)
    angle = float(rng.uniform(0.0, math.radians(max_angle_deg)))
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    R = np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K
    return R, math.degrees(angle)


def pair_overlap(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray,
                 distance: float = OVERLAP_DISTANCE) -> float:
    """Share of source points within ``distance`` of the target under the ground truth."""
    if len(source) == 0 or len(target) == 0:
        return 0.0
    T = np.asarray(T_target_source, np.float64)
    mapped = np.asarray(source, np.float64) @ T[:3, :3].T + T[:3, 3]
    dist, _ = cKDTree(target).query(mapped, k=1, distance_upper_bound=distance)
    return float(np.mean(np.isfinite(dist)))


def make_sample(pair: RawPair, config: DataConfig, rng: np.random.Generator, *,
                augment: bool = True) -> TrainingSample:
    """Crop, downsample, jitter and rotate a raw pair, then build both pyramids.

    The source rotation ``A`` (about the source centroid ``c``: ``p' = R (p - c) + c``) is folded
    into the ground truth: ``T' = T A^-1``, so ``T' p' = T p`` for every source point.

    :param pair: the pair before augmentation.
    :param config: pyramid and augmentation settings.
    :param rng: the sample's random stream (the only source of randomness).
    :param augment: apply density, noise and rotation augmentation (the crop and the caps
        always apply).
    :raises InputError: a cloud has too few points left for a pyramid.
    """
    T = np.asarray(pair.T_target_source, np.float64).copy()
    source = np.asarray(pair.source, np.float64)
    target = np.asarray(pair.target, np.float64)
    meta = dict(pair.meta)
    if pair.crop_target and config.target_crop_margin > 0 and len(source):
        mapped = source @ T[:3, :3].T + T[:3, 3]
        lo = mapped.min(axis=0) - config.target_crop_margin
        hi = mapped.max(axis=0) + config.target_crop_margin
        target = target[np.all((target >= lo) & (target <= hi), axis=1)]
    target_voxel = 0.0
    if augment and config.target_voxel_choices:
        target_voxel = float(rng.choice(np.asarray(config.target_voxel_choices, np.float64)))
        if target_voxel > 0:
            target = voxel_downsample(target.astype(np.float32), target_voxel).astype(np.float64)
    angle = 0.0
    up = np.asarray(pair.up_source, np.float64)
    if augment:
        if config.noise_sigma > 0:
            source = source + rng.normal(0.0, config.noise_sigma, size=source.shape)
            target = target + rng.normal(0.0, config.noise_sigma, size=target.shape)
        R, angle = random_rotation(rng, config.rotation, config.max_rotation_deg, up)
        up = R @ up
        centroid = source.mean(axis=0) if len(source) else np.zeros(3)
        source = (source - centroid) @ R.T + centroid
        A = np.eye(4)
        A[:3, :3], A[:3, 3] = R, centroid - R @ centroid
        T = T @ np.linalg.inv(A)
    kw = dict(voxel_size=config.voxel_size, num_levels=config.num_levels,
              max_dense_points=config.max_dense_points,
              max_sparse_points=config.max_sparse_points, rng=rng)
    src_levels = make_levels(source.astype(np.float32), **kw)
    tgt_levels = make_levels(target.astype(np.float32), **kw)
    for side, levels in (('source', src_levels), ('target', tgt_levels)):
        if len(levels[0]) < 16 or len(levels[-1]) < 3:
            raise InputError(f'{meta.get("name", "pair")}: {side} has too few points for a '
                             f'pyramid at {config.voxel_size:g} m '
                             f'({"/".join(str(len(p)) for p in levels)})')
    meta.update(voxel_size=config.voxel_size, num_levels=config.num_levels,
                max_dense_points=config.max_dense_points,
                max_sparse_points=config.max_sparse_points,
                target_voxel=target_voxel, rotation_deg=angle, augmented=bool(augment),
                up_source=[float(v) for v in up],
                overlap=pair_overlap(src_levels[0], tgt_levels[0], T),
                same_source=meta.get('kind') in SAME_SOURCE_KINDS)
    return TrainingSample(src_levels, tgt_levels, T, meta)


def rebuild_levels(sample: TrainingSample, *, voxel_size: float, num_levels: int,
                   max_sparse_points: int) -> TrainingSample:
    """The sample with pyramids rebuilt from its dense levels for another model layout.

    Only coarser layouts can be rebuilt (``voxel_size`` at least the sample's).

    :raises InputError: the sample's dense voxel is coarser than ``voxel_size``.
    """
    have = float(sample.meta.get('voxel_size', voxel_size))
    if (math.isclose(have, voxel_size)
            and int(sample.meta.get('num_levels', num_levels)) == num_levels):
        return sample
    if voxel_size < have * (1 - 1e-6):
        raise InputError(f'{sample.name}: cached at voxel {have:g} m, cannot rebuild for the '
                         f'finer {voxel_size:g} m; write the cache again (cross-pcr synth)')
    rng = np.random.default_rng(0)
    kw = dict(voxel_size=voxel_size, num_levels=num_levels, max_dense_points=10 ** 9,
              max_sparse_points=max_sparse_points, rng=rng)
    meta = {**sample.meta, 'voxel_size': voxel_size, 'num_levels': num_levels}
    return TrainingSample(make_levels(sample.source_levels[0], **kw),
                          make_levels(sample.target_levels[0], **kw), sample.T_target_source,
                          meta)


# -- synthetic pairs ------------------------------------------------------------------------------
def _inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


def _prevoxel(points: np.ndarray, size: float) -> np.ndarray:
    points = np.ascontiguousarray(points, np.float32)
    return voxel_downsample(points, size) if size > 0 else points


def _up_in(T_world_frame: np.ndarray) -> np.ndarray:
    return T_world_frame[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def synthetic_kind(seed: int, config: DataConfig) -> str:
    """The kind of the synthetic pair of ``seed`` (deterministic)."""
    kinds = KIND_GROUPS[config.kind]
    if len(kinds) == 1:
        return kinds[0]
    weights = np.array([config.kind_weights[KINDS.index(k)] for k in kinds], np.float64)
    if weights.sum() <= 0:
        weights = np.ones(len(kinds))
    rng = np.random.default_rng([int(seed), _KIND])
    return kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]


def synthetic_raw_pair(seed: int, kind: str, config: DataConfig = DataConfig()) -> RawPair:
    """The raw synthetic pair of ``seed`` (room ``make_room(seed)``, view 0 for cameras).

    :param seed: non-negative room seed.
    :param kind: one of :data:`KINDS`.
    """
    from ..data import synthetic as syn

    seed = int(seed)
    cam = dict(width=config.camera_width, height=config.camera_height, fx=config.camera_fx)
    meta: dict[str, Any] = {'name': f'synth_{seed:06d}', 'kind': kind, 'seed': seed}
    if kind in ('camera_lidar', 'camera_sfm'):
        pair = syn.make_cross_source_pair(
            seed, target_sensor='lidar' if kind == 'camera_lidar' else 'sfm', beams=config.beams,
            source_voxel_size=config.source_voxel_size or None, **cam)
        T = np.asarray(pair.T_target_source, np.float64)
        meta.update(view=pair.view, view_overlap=pair.overlap, difficulty=pair.difficulty,
                    min_normal_eigenvalue=pair.min_normal_eigenvalue)
        return RawPair(np.asarray(pair.source, np.float32),
                       _prevoxel(pair.target, config.source_voxel_size), T, _up_in(T), True,
                       meta)
    room = syn.make_room(seed)
    if kind == 'camera_camera':
        rng = np.random.default_rng([seed, _SAME_CAMERA])
        min_valid = 0.2 * config.camera_width * config.camera_height
        for attempt in range(20):
            T_a = syn.sample_camera_pose(room, rng)
            frame_a = syn.simulate_depth_camera(room, T_a, [seed, _SAME_CAMERA, attempt], **cam)
            if len(frame_a.points) >= min_valid:
                break
        src = _prevoxel(frame_a.points, config.source_voxel_size)
        best = None
        shift, yaw_deg = config.same_view_shift
        for attempt in range(12):
            position = T_a[:3, 3] + rng.uniform(-shift, shift, size=3) * [1.0, 1.0, 0.3]
            if not room.is_free(position[None], margin=0.3)[0]:
                continue
            yaw = math.radians(float(rng.uniform(-yaw_deg, yaw_deg)))
            c, s = math.cos(yaw), math.sin(yaw)
            T_b = np.eye(4)
            T_b[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ T_a[:3, :3]
            T_b[:3, 3] = position
            frame_b = syn.simulate_depth_camera(room, T_b, [seed, _SAME_CAMERA, 100 + attempt],
                                                **cam)
            if len(frame_b.points) < min_valid:
                continue
            tgt = _prevoxel(frame_b.points, config.source_voxel_size)
            T = _inverse(T_b) @ T_a
            ov = pair_overlap(src, tgt, T)
            if best is None or ov > best[0]:
                best = (ov, tgt, T)
            if ov >= config.min_pair_overlap:
                break
        if best is None:  # no free spot nearby: the same pose, a second noisy frame
            frame_b = syn.simulate_depth_camera(room, T_a, [seed, _SAME_CAMERA, 999], **cam)
            best = (1.0, _prevoxel(frame_b.points, config.source_voxel_size), np.eye(4))
        return RawPair(src, best[1], best[2], _up_in(T_a), False, meta)
    if kind == 'lidar_lidar':
        rng = np.random.default_rng([seed, _SAME_LIDAR])
        positions = room.sample_free_positions(rng, 2, height=(0.6, 1.6), margin=0.4)
        scans = [syn.simulate_lidar_map(room, [seed, _SAME_LIDAR, i], beams=config.beams,
                                        scan_positions=1, positions=positions[i:i + 1])
                 for i in range(2)]
        T_a, T_b = (np.asarray(s.scan_poses[0], np.float64) for s in scans)
        src = _prevoxel(_apply(_inverse(T_a), scans[0].points), config.source_voxel_size)
        tgt = _prevoxel(_apply(_inverse(T_b), scans[1].points), config.source_voxel_size)
        return RawPair(src, tgt, _inverse(T_b) @ T_a, _up_in(T_a), False, meta)
    raise ConfigError(f'unknown synthetic kind {kind!r}; one of {", ".join(KINDS)}')


class SyntheticPairDataset:
    """Synthetic training samples, one per seed, deterministic in the seed.

    :param seeds: room seeds (see :data:`SPLITS`).
    :param config: pyramid, kind and augmentation settings.
    :param augment: apply the random augmentation (off for a clean evaluation set).
    """

    def __init__(self, seeds: Iterable[int], config: DataConfig = DataConfig(), *,
                 augment: bool = True) -> None:
        self.seeds = tuple(int(s) for s in seeds)
        if any(s < 0 for s in self.seeds):
            raise InputError('seeds must be non-negative')
        self.config = config
        self.augment = augment

    def __len__(self) -> int:
        return len(self.seeds)

    def __getitem__(self, index: int) -> TrainingSample:
        return self.sample(self.seeds[index])

    def sample(self, seed: int) -> TrainingSample:
        """The sample of ``seed``."""
        kind = synthetic_kind(seed, self.config)
        raw = synthetic_raw_pair(seed, kind, self.config)
        rng = np.random.default_rng([int(seed), _AUG])
        return make_sample(raw, self.config, rng, augment=self.augment)

    def __repr__(self) -> str:
        span = f'{self.seeds[0]}..{self.seeds[-1]}' if self.seeds else 'none'
        return f'SyntheticPairDataset(seeds={span}, n={len(self)}, kind={self.config.kind!r})'


# -- real pairs -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class RealPairSpec:
    """A real pair on disk.

    :ivar name: unique name (``3dmatch_<scene>_<j>_<i>``, ``3dcsr_<...>``).
    :ivar source: path of the source cloud.
    :ivar target: path of the target cloud.
    :ivar T_target_source: (4, 4) float64 ground truth.
    :ivar kind: ``3dmatch``, ``kinect_sfm`` or ``kinect_lidar``.
    """

    name: str
    source: Path
    target: Path
    T_target_source: np.ndarray
    kind: str


def read_gt_log(path: str | os.PathLike) -> list[tuple[int, int, np.ndarray]]:
    """Parse a 3DMatch ``gt.log``: blocks of a ``i j n`` line and four matrix rows.

    :returns: ``(i, j, T)`` per block; ``T`` (4, 4) float64 maps fragment ``j`` into fragment
        ``i`` (so ``j`` is the source and ``i`` the target).
    :raises InputError: a malformed file.
    """
    rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
    if len(rows) % 5:
        raise InputError(f'{path}: expected blocks of 5 lines, got {len(rows)} lines')
    out = []
    try:
        for b in range(0, len(rows), 5):
            i, j = int(rows[b][0]), int(rows[b][1])
            T = np.array([[float(v) for v in r[:4]] for r in rows[b + 1:b + 5]], np.float64)
            if T.shape != (4, 4):
                raise ValueError('matrix rows need 4 numbers')
            out.append((i, j, T))
    except (ValueError, IndexError) as err:
        raise InputError(f'{path}: malformed block: {err}') from err
    return out


def _cloud_file(folder: Path, stem: str) -> Path | None:
    for ext in ('.ply', '.pcd', '.npy'):
        if (folder / (stem + ext)).exists():
            return folder / (stem + ext)
    return None


def threedmatch_pairs(root: str | os.PathLike) -> list[RealPairSpec]:
    """Pairs of a 3DMatch-layout folder: ``<scene>/cloud_bin_<k>.ply`` plus a ``gt.log`` in
    ``<scene>/`` or ``<scene>-evaluation/``.

    Pairs whose fragments are missing are skipped with a log line.
    """
    root = Path(root)
    pairs = []
    for scene in sorted(p for p in root.iterdir() if p.is_dir()):
        if scene.name.endswith('-evaluation'):
            continue
        log = next((p for p in (scene / 'gt.log', root / f'{scene.name}-evaluation' / 'gt.log')
                    if p.exists()), None)
        if log is None:
            continue
        missing = 0
        for i, j, T in read_gt_log(log):
            src, tgt = _cloud_file(scene, f'cloud_bin_{j}'), _cloud_file(scene, f'cloud_bin_{i}')
            if src is None or tgt is None:
                missing += 1
                continue
            pairs.append(RealPairSpec(f'3dmatch_{scene.name}_{j}_{i}', src, tgt, T, '3dmatch'))
        if missing:
            _LOG.info('%s: %d pairs of gt.log skipped (fragments missing)', scene.name, missing)
    return pairs


def threedcsr_pairs(root: str | os.PathLike) -> list[RealPairSpec]:
    """Pairs of a 3DCSR-layout folder.

    ``kinect_sfm/{easy,hard}/<scene>/{kinect,sfm}.ply`` and
    ``kinect_lidar/<scene>/<pair>/{kinect,lidar}.ply``, each with ``T_gt.txt`` mapping the
    sfm / lidar cloud into the kinect frame. The kinect cloud is the source, so
    ``T_target_source = T_gt^-1``.
    """
    from ..data.io import read_transform

    root = Path(root)
    pairs = []
    for subset, other in (('kinect_sfm', 'sfm'), ('kinect_lidar', 'lidar')):
        base = root / subset
        if not base.is_dir():
            continue
        for gt in sorted(base.rglob('T_gt.txt')):
            folder = gt.parent
            src, tgt = _cloud_file(folder, 'kinect'), _cloud_file(folder, other)
            if src is None or tgt is None:
                _LOG.info('%s: kinect or %s cloud missing, skipped', folder, other)
                continue
            rel = folder.relative_to(base).as_posix().replace('/', '_')
            pairs.append(RealPairSpec(f'3dcsr_{subset}_{rel}', src, tgt,
                                      _inverse(read_transform(gt)), subset))
    return pairs


class RealPairDataset:
    """Samples of real pairs (read, voxelised at ``source_voxel_size``, augmented by seed).

    :param pairs: pair specs from :func:`threedmatch_pairs` or :func:`threedcsr_pairs`.
    :param config: pyramid and augmentation settings (``kind`` does not apply).
    :param augment: apply the random augmentation.
    :param seed: base seed of the augmentation; sample ``k`` draws from ``(seed, k)``.
    """

    def __init__(self, pairs: Sequence[RealPairSpec], config: DataConfig = DataConfig(), *,
                 augment: bool = True, seed: int = 0) -> None:
        self.pairs = list(pairs)
        self.config = config
        self.augment = augment
        self.seed = int(seed)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> TrainingSample:
        from ..data.io import read_point_cloud

        spec = self.pairs[index]
        size = self.config.source_voxel_size
        source = _prevoxel(read_point_cloud(spec.source), size)
        target = _prevoxel(read_point_cloud(spec.target), size)
        T = np.asarray(spec.T_target_source, np.float64)
        # Gravity is unknown for real fragments: yaw turns about the target frame's z axis.
        raw = RawPair(source, target, T, T[:3, :3].T @ np.array([0.0, 0.0, 1.0]), False,
                      {'name': spec.name, 'kind': spec.kind, 'seed': self.seed + index,
                       'source_file': spec.source.as_posix(),
                       'target_file': spec.target.as_posix()})
        rng = np.random.default_rng([self.seed, int(index), _AUG])
        return make_sample(raw, self.config, rng, augment=self.augment)


# -- cached samples -------------------------------------------------------------------------------
class CachedPairDataset:
    """Samples written by :func:`write_samples`, in file-name order.

    :param folder: folder of ``*.npz`` samples.
    :raises InputError: the folder is missing or holds no sample.
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(f'data folder not found: {self.folder}')
        self.files = sorted(self.folder.glob('*.npz'))
        if not self.files:
            raise InputError(f'{self.folder}: no .npz samples (write them with cross-pcr synth)')

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> TrainingSample:
        return TrainingSample.load(self.files[index])

    def __repr__(self) -> str:
        return f'CachedPairDataset({self.folder.as_posix()!r}, n={len(self)})'


def open_dataset(path: str | os.PathLike, config: DataConfig = DataConfig(), *,
                 augment: bool = True, seed: int = 0):
    """A dataset from a folder, by its layout: ``.npz`` samples, a 3DCSR root (``kinect_sfm/``
    or ``kinect_lidar/``), or a 3DMatch root (scenes with ``cloud_bin_*`` and ``gt.log``).

    :raises InputError: the folder is missing or matches no layout.
    """
    folder = Path(path)
    if not folder.is_dir():
        raise InputError(f'data folder not found: {folder}')
    if any(folder.glob('*.npz')):
        return CachedPairDataset(folder)
    if (folder / 'kinect_sfm').is_dir() or (folder / 'kinect_lidar').is_dir():
        pairs = threedcsr_pairs(folder)
    else:
        pairs = threedmatch_pairs(folder)
    if not pairs:
        raise InputError(f'{folder}: no .npz samples, 3DCSR pairs or 3DMatch pairs found '
                         f'(layouts in docs/training.md)')
    return RealPairDataset(pairs, config, augment=augment, seed=seed)


def sample_seeds(dataset: Any) -> list[int]:
    """Synthetic room seeds a dataset holds (from file names of a cache, without loading)."""
    if isinstance(dataset, SyntheticPairDataset):
        return list(dataset.seeds)
    if isinstance(dataset, CachedPairDataset):
        found = (re.fullmatch(r'synth_(\d+)', f.stem) for f in dataset.files)
        return [int(m.group(1)) for m in found if m]
    return []


def write_samples(dataset: Any, out: str | os.PathLike, *,
                  on_sample: Callable[[int, int, TrainingSample], None] | None = None,
                  overwrite: bool = False) -> list[Path]:
    """Write every sample of ``dataset`` to ``out/<name>.npz``.

    Existing files are kept (a stopped run resumes) unless ``overwrite``. Samples whose clouds
    are too small are skipped with a log line.

    :param on_sample: called as ``(done, total, sample)`` after each written sample.
    :returns: the paths written or kept.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(len(dataset)):
        name = None
        if isinstance(dataset, SyntheticPairDataset):
            name = f'synth_{dataset.seeds[k]:06d}'
        elif isinstance(dataset, RealPairDataset):
            name = _safe(dataset.pairs[k].name)
        if name is not None and (out / f'{name}.npz').exists() and not overwrite:
            _check_kept(out / f'{name}.npz', dataset.config)
            paths.append(out / f'{name}.npz')
            continue
        try:
            sample = dataset[k]
        except InputError as err:
            _LOG.warning('skipped sample %d: %s', k, err)
            continue
        paths.append(sample.save(out / f'{_safe(sample.name)}.npz'))
        if on_sample is not None:
            on_sample(k + 1, len(dataset), sample)
    return paths


def _check_kept(path: Path, config: DataConfig) -> None:
    """Refuse to keep a sample made with another pyramid than ``config`` asks for (a folder
    would hold samples of two layouts while its log named one)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z['meta']))
    except Exception as err:   # a damaged file: made again only on request
        raise InputError(f'{path}: not a readable sample ({type(err).__name__}); --overwrite '
                         'makes it again') from err
    differ = [f'{key} {meta.get(key)!r} (now {getattr(config, key)!r})'
              for key in ('voxel_size', 'num_levels') if meta.get(key) != getattr(config, key)]
    if differ:
        raise InputError(f'{path} was made with {", ".join(differ)}: --overwrite makes the '
                         'samples again, or write them to another --out')


def _safe(name: str) -> str:
    return re.sub(r'[^A-Za-z0-9_.-]+', '_', name)


def parse_seeds(text: str) -> range | list[int]:
    """Seeds from ``A:B`` (A to B-1), ``a,b,c``, a single seed or a split name
    (``train``, ``val``, ``test``).

    :raises InputError: malformed text or negative seeds.
    """
    text = text.strip()
    if text in SPLITS:
        return SPLITS[text]
    try:
        if ':' in text:
            a, b = (int(v) for v in text.split(':', 1))
            seeds: range | list[int] = range(a, b)
        else:
            seeds = [int(v) for v in text.split(',') if v.strip()]
    except ValueError:
        raise InputError(f'seeds: expected A:B, a,b,c or a split name, got {text!r}') from None
    if len(seeds) == 0 or min(seeds) < 0:
        raise InputError(f'seeds: need at least one non-negative seed, got {text!r}')
    return seeds


def split_overlap(seeds: Iterable[int], split: str = 'test') -> list[int]:
    """The seeds that fall in a split's range (e.g. training seeds that are test seeds)."""
    span = SPLITS[split]
    return [int(s) for s in seeds if int(s) in span]
