"""The registrar facade: the Cross-PCR chain from raw clouds to a checked transform.

Stages (each switchable from :class:`~cross_pcr_ros.core.config.RegistrarConfig`):

1. voxel pyramid of each cloud (dense level ``voxel_size``, sparse level ``voxel_size * 2^(L-1)``);
2. normals and descriptors (:mod:`~cross_pcr_ros.core.features`);
3. one-to-many sparse candidates by feature similarity;
4. key correspondences by spectral matching with spatial NMS;
5. weighted second-order consistency filtering -> refined sparse set G';
6. prior-guided global dense matching: one dense group per refined sparse correspondence;
7. weighted SVD per group (batched) -> hypotheses;
8. selection by the truncated chamfer-like count (tau_0), optionally re-scored on the dense level
   after a short refinement (share of source points on target surfaces, less the free-space
   violation), together with the best poses of an exhaustive search over turns about up and
   translations (:mod:`~cross_pcr_ros.core.correlative`): it finds poses no feature match
   proposes, such as the alternatives of a symmetric room;
9. final refinement (point-to-plane ICP onto the target's planes, or GICP);
10. acceptance self-check (fitness, inliers, degeneracy, ambiguity, distance to the prior);
    the ambiguity check weighs every re-scored pose, including those of the search: it refines
    the best distinct credible runner-up to convergence and scores it on every dense point, and
    when that beats the winner the runner-up becomes the answer (``info['runner_up_won']``).

An initial guess ``init_T_target_source`` always enters as an extra hypothesis
(``prior.mode = seed``); with ``prior.mode = restrict`` candidates inconsistent with the guess
are dropped before matching and answers further than the prior radii from it are rejected;
``prior.mode = track`` first refines the guess alone, without descriptors or matching, and
returns that answer when it passes the acceptance checks (``info['track']``), else runs the
chain as restrict (``info['track_rejected']`` says why).
"""

from __future__ import annotations

from concurrent import futures
import copy
from dataclasses import dataclass, field, replace
from functools import cached_property
import logging
import math
import time
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from . import correlative, estimation, matching, parallel
from .config import MIN_VOXEL_SIZE, RegistrarConfig
from .errors import ConfigError, CrossPCRError, InputError, RegistrationError
from .features import CloudFeatures, FeatureInput, make_extractor, PairFeatures
from .geometry import (align_vectors, as_local_points, as_transform, axis_angle_matrix,
                       finite_number, holds_bool, MAX_REACH, relative_motion, transform_points,
                       translated, unit_vector, weighted_kabsch)
from .pointcloud import (build_pyramid, cap_points, dominant_axes, estimate_normals,
                         farthest_point_sampling, floor_gaps, largest_planes, normal_degeneracy,
                         open3d_or_none, WORKERS)
from .result import RegistrationResult

LOG = logging.getLogger(__name__)

#: Fewer dense points than this and a cloud cannot be registered meaningfully.
MIN_DENSE_POINTS = 10
#: The sparse level's farthest point sampling draws from at most this many times
#: ``pyramid.max_sparse_points`` points (a random subset of a larger level).
SPARSE_FPS_POOL = 20
#: Runner-ups refined to convergence by the ambiguity check, at most (each is one full ICP).
MAX_AMBIGUITY_REFINEMENTS = 3
#: Raw hypotheses within this multiple of the prior's radii are refined in restrict mode.
PRIOR_SLACK = 1.5
#: Credible rivals the ambiguity check compares, at most (the best of them counts).
CREDIBLE_RIVALS = 3
#: Source ups closer than this [deg] count as one in the correlative search.
DISTINCT_UP_DEG = 20.0
#: A target whose up (``gravity.target_down``) is within this [deg] of a dominant axis of its
#: normals is taken as level by ``search.target_up`` auto.
UPRIGHT_TARGET_DEG = 10.0


class Surface(NamedTuple):
    """The target's surfaces that the surface score and the search count
    (:meth:`PreparedCloud.floor_filled`)."""

    #: (N, 3) float32 points [m], the dense level first
    points: np.ndarray
    #: their KD-tree
    tree: cKDTree
    #: (N, 3) float32 unit normals
    normals: np.ndarray
    #: (N, 3) float32 line directions (:attr:`PreparedCloud.line_directions`), or None
    lines: np.ndarray | None


@dataclass(frozen=True, eq=False)
class PreparedCloud:
    """A cloud after preprocessing, reusable across many :meth:`Registrar.register` calls.

    :ivar levels: pyramid levels, densest first, (N_l, 3) float32 [m].
    :ivar normals: (N_0, 3) float32 unit normals of the dense level.
    :ivar variation: (N_0,) float32 surface variation lambda_min / sum(lambda) of the dense
        level at the normal radius (0 on planes, up to 1/3 at corners and clutter).
    :ivar lines: (N_0, 3) float32 unit directions of the dense points whose normal
        neighbourhood is a line (``features.line_linearity``: one LiDAR ring on a floor, whose
        normal is not defined across the ring), zero rows elsewhere.
    :ivar planar: (N_0,) bool, the dense points on the cloud's ``estimation.plane_count``
        largest planes (:func:`~cross_pcr_ros.core.pointcloud.largest_planes`).
    :ivar features: per-cloud descriptors (:class:`~cross_pcr_ros.core.features.CloudFeatures`);
        None for a cloud prepared with ``descriptors=False`` (:meth:`Registrar.prepare`), whose
        descriptors the first registration that needs them computes, once: the cloud keeps
        them for the next.
    :ivar voxel_size: dense voxel used [m]; :ivar backend: feature backend used.
    :ivar num_input_points: finite points of the raw input that pass the range gate
        (``pyramid.min_range`` / ``max_range``, where it applies).
    :ivar prepare_ms: preparation wall time [ms].
    :ivar origin: (3,) float64 origin [m] of the cloud's own frame that the levels are
        relative to: zeros, unless the input had coordinates beyond
        :data:`~cross_pcr_ros.core.geometry.LARGE_COORDINATE` (a map in UTM), when the points
        are kept about the floor of their median point (whole metres) so that float32 holds
        them to the millimetre. :meth:`Registrar.register` takes and returns transforms in the
        cloud's own frame either way.
    """

    levels: tuple[np.ndarray, ...]
    normals: np.ndarray
    variation: np.ndarray
    lines: np.ndarray
    planar: np.ndarray
    features: CloudFeatures | None  # None: the geometry only (descriptors=False)
    voxel_size: float
    backend: str
    num_input_points: int
    prepare_ms: float
    dense_tree: cKDTree = field(repr=False)
    sparse_tree: cKDTree = field(repr=False)
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    #: the pyramid.* and features.* settings it was prepared with (:func:`_preparation`)
    settings: dict[str, Any] | None = field(default=None, repr=False, compare=False)
    #: a cloud without descriptors: the last ``(up, described copy)`` a registrar made of it
    _memo: list = field(default_factory=list, init=False, repr=False, compare=False)
    #: the surfaces of :meth:`floor_filled`, by its arguments
    _filled: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    #: the up its descriptors were made with (:meth:`Registrar.prepare`'s ``up``, a (3,)
    #: tuple, or None for none), for the backends whose descriptors depend on it
    described_up: tuple[float, ...] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        # A prepared map serves many registrations (and the node's crops): its arrays are
        # read-only, so a caller's in-place edit raises instead of quietly changing every later
        # answer. The flag is set on these arrays themselves, never on a caller's input.
        arrays = [*self.levels, self.normals, self.variation, self.lines, self.planar,
                  self.origin]
        if self.features is not None:
            arrays += [self.features.dense, self.features.sparse]
        for array in arrays:
            if isinstance(array, np.ndarray):
                array.flags.writeable = False

    def __setstate__(self, state: dict) -> None:
        # Unpickled (a worker process's copy of a prepared map): its arrays read-only again.
        self.__dict__.update({'_memo': [], '_filled': {}, 'described_up': None, **state})
        self.__post_init__()

    @cached_property
    def line_directions(self) -> np.ndarray | None:
        """:attr:`lines` when some dense point lies on a line, else None (once per cloud: a
        prepared map serves many registrations)."""
        return self.lines if self.lines.any() else None

    def floor_filled(self, up: np.ndarray | None, close: float, thickness: float) -> 'Surface':
        """The dense level with the gaps of its floor filled
        (:func:`~cross_pcr_ros.core.pointcloud.floor_gaps`, a cell of two voxels), the dense
        points first; the dense level itself with ``up`` None or nothing to fill. Computed
        once per argument set (a prepared map serves many frames).

        :param up: (3,) the map's up; ``close``: closing radius [m]; ``thickness``: the floor
            band's half-width [m].
        """
        key = None if up is None else (*np.round(np.asarray(up, float), 12), close, thickness)
        if key not in self._filled:
            points = np.zeros((0, 3), np.float32)
            if up is not None:
                points, normals = floor_gaps(self.dense, self.normals, up,
                                             cell=2 * self.voxel_size, close=close,
                                             thickness=thickness)
            if not len(points):
                surface = Surface(self.dense, self.dense_tree, self.normals,
                                  self.line_directions)
            else:
                lines = self.line_directions
                every = _read_only(np.concatenate([self.dense, points]))
                surface = Surface(every, cKDTree(every),
                                  _read_only(np.concatenate([self.normals, normals])),
                                  None if lines is None else _read_only(
                                      np.concatenate([lines, np.zeros_like(normals)])))
            self._filled[key] = surface
        return self._filled[key]

    @cached_property
    def axes(self) -> np.ndarray:
        """(3, 3) the dominant axes of the dense normals as rows, most populated first
        (:func:`~cross_pcr_ros.core.pointcloud.dominant_axes`; once per cloud, read-only as
        the cloud's other arrays)."""
        return _read_only(dominant_axes(self.normals))

    @cached_property
    def plane_normals(self) -> np.ndarray:
        """(N_0, 3) the dense normals, zero on lines (there PCA's normal is noise); read-only."""
        if self.line_directions is None:
            return self.normals
        return _read_only(np.where(np.any(self.lines != 0, axis=1)[:, None], np.float32(0),
                                   self.normals))

    @property
    def dense(self) -> np.ndarray:
        """(N_0, 3) dense-level points [m]."""
        return self.levels[0]

    @property
    def sparse(self) -> np.ndarray:
        """(N_L, 3) sparse-level points [m]."""
        return self.levels[-1]


class Registrar:
    """Cross-PCR registration with a fixed configuration.

    :param config: configuration tree; defaults suit indoor scenes at a 5 cm dense voxel.

    The first registrar of a process imports Open3D (its neighbour search serves the
    descriptors; about a second on a 2-core machine), so that the first registration is timed
    like the others.
    """

    def __init__(self, config: RegistrarConfig | None = None) -> None:
        config = RegistrarConfig() if config is None else config
        if not isinstance(config, RegistrarConfig):
            raise ConfigError(f'config must be a RegistrarConfig, got {type(config).__name__}')
        open3d_or_none()
        # A config built from its dataclasses directly has not been checked yet: the same
        # checks as a config file's (a ConfigError naming the key).
        self.config = RegistrarConfig.from_dict(config.to_dict())
        self._extractor = make_extractor(self.config.features)
        check = getattr(self._extractor, 'check_pyramid', None)
        if check is not None:   # a learned checkpoint fits one pyramid: said now, not later
            check(self.config.pyramid.num_levels, self.config.pyramid.voxel_size)
        caps = getattr(self._extractor, 'check_caps', None)
        if caps is not None:    # and was trained on clouds of some size: larger ones said
            caps(self.config.pyramid.max_dense_points, self.config.pyramid.max_sparse_points)

    def replace(self, **overrides: Any) -> 'Registrar':
        """A registrar with dotted-key config overrides, e.g.
        ``replace(**{'prior.mode': 'restrict'})``, that shares this one's feature extractor (a
        learned backend's network is not loaded twice), so either takes the other's prepared
        clouds.

        :raises ConfigError: on a bad key or value, or on a ``features.*``, ``pyramid.*``,
            ``estimation.plane_count``, ``estimation.plane_distance`` or ``seed`` key (those
            change what a prepared cloud holds, but for the range gate and the device, which
            are refused too: make a new :class:`Registrar`).
        """
        held = [k for k in overrides if k.split('.')[0] in ('features', 'pyramid')]
        if held:
            # The range gate and the device too: a prepared cloud does not depend on them, but
            # the shared extractor is built for the device, and the gate is applied before the
            # preparation of each raw cloud this one hands out.
            raise ConfigError(f'Registrar.replace cannot change {", ".join(held)} (the '
                              'feature and pyramid settings, range gate and device included); '
                              'make a new Registrar')
        other = copy.copy(self)
        other.config = self.config.replace(**overrides)
        before = _preparation(self.config)
        changed = sorted(k for k, v in _preparation(other.config).items() if before.get(k) != v)
        if changed:
            raise ConfigError(f'Registrar.replace cannot change {", ".join(changed)}: a prepared '
                              'cloud depends on it; make a new Registrar')
        return other

    def preparation(self) -> dict[str, Any]:
        """The settings a cloud this registrar prepares depends on (``pyramid.*`` but the range
        gate, ``features.*`` but the device, ``estimation.plane_*``, ``seed`` and, for a learned
        backend, ``gravity.target_down`` and the checkpoint's SHA-256): two registrars with
        equal ones prepare a cloud alike, and what one refused to prepare, the other refuses."""
        return dict(self._preparation())

    def _preparation(self) -> dict[str, Any]:
        """What a cloud this registrar prepares depends on: :func:`_preparation` of its config
        and, for a learned backend, the checkpoint's content (a file retrained in place under
        the same path gives other encoder features)."""
        out = _preparation(self.config)
        digest = getattr(self._extractor, 'checkpoint_sha256', None)
        if digest is not None:
            out['features.checkpoint_sha256'] = digest
        return out

    def __repr__(self) -> str:
        return (f'Registrar(voxel_size={self.config.pyramid.voxel_size}, '
                f'features={self.config.features.backend})')

    # -- staged API ---------------------------------------------------------------------------
    def prepare(self, cloud: np.ndarray | PreparedCloud, *,
                viewpoint: np.ndarray | None = None, name: str = 'cloud',
                apply_range_gate: bool = False,
                up: np.ndarray | str | None = 'map',
                descriptors: bool = True) -> PreparedCloud:
        """Build the pyramid, normals and features of a cloud once.

        :param cloud: (N, 3+) points [m] in the cloud's own frame (or an already prepared
            cloud, returned as is).
        :param viewpoint: (3,) point the normals are oriented towards (the sensor origin for a
            single scan); ``None`` = the cloud centroid. Descriptors are sign-invariant, so this
            only matters for visualisation and the learned backends.
        :param name: argument name used in error messages.
        :param apply_range_gate: apply ``pyramid.min_range`` / ``max_range`` around the origin
            (done for the source in :meth:`register`).
        :param up: (3,) gravity-up direction in the cloud's frame for gravity-aligned learned
            features; ``'map'`` (default, for maps and targets) = the opposite of
            ``gravity.target_down``; ``None`` = unknown (a source without gravity).
        :param descriptors: False = the geometry only (pyramid, normals, planes; ``features``
            None): all that a tracked frame (``prior.mode: track``) needs of its map. The first
            registration that runs the feature chain against it computes the descriptors and
            the cloud keeps them for the next (a fraction of the time for a crop that tracking
            alone may use).
        :raises InputError: on malformed input or too few finite points.
        """
        if isinstance(cloud, PreparedCloud):
            self._check_prepared(cloud, name)
            return self._described(cloud, up) if descriptors else cloud
        geometry = self._geometry(cloud, viewpoint=viewpoint, name=name,
                                  apply_range_gate=apply_range_gate)
        return self._described(geometry, up) if descriptors else geometry

    def _geometry(self, cloud: np.ndarray, *, viewpoint: np.ndarray | None, name: str,
                  apply_range_gate: bool) -> PreparedCloud:
        """:meth:`prepare` without the descriptors (``features`` None): all that a refinement
        and the acceptance checks need."""
        start = time.perf_counter()
        cfg = self.config
        points, origin = as_local_points(cloud, name)
        if viewpoint is not None:
            viewpoint = _vector3(viewpoint, 'viewpoint') - origin
        gated = ''
        if apply_range_gate and (cfg.pyramid.min_range > 0 or cfg.pyramid.max_range > 0):
            with np.errstate(over='ignore'):  # a marker at FLT_MAX is out of range: inf
                # from the frame's origin (the sensor), not from a local origin of the points
                rng_ = np.linalg.norm(points + origin if origin.any() else points, axis=1)
            keep = rng_ >= cfg.pyramid.min_range
            if cfg.pyramid.max_range > 0:
                keep &= rng_ <= cfg.pyramid.max_range
            if not keep.all():
                gated = (f' ({len(points) - int(keep.sum())} of {len(points)} outside '
                         f'pyramid.min_range / max_range)')
            points = points[keep]
        # The extremes over all coordinates first (a fraction of a millisecond on a full frame;
        # per point, or per column, takes 10-20 times as long); the count only if they reach.
        far = 0
        if len(points) and max(-float(points.min()), float(points.max())) > MAX_REACH:
            far = int(np.count_nonzero(np.abs(points).max(axis=1) > MAX_REACH))
        if far:
            raise InputError(
                f'{name} has {far} points more than {MAX_REACH:g} m from '
                + ('its local origin' if origin.any() else "its frame's origin")
                + ' (strays, or invalid returns marked by a huge value): remove them first'
                + (', or gate them with pyramid.max_range' if apply_range_gate else ''))
        voxel = cfg.pyramid.voxel_size
        levels = build_pyramid(points, voxel, cfg.pyramid.num_levels)
        rng = np.random.default_rng(cfg.seed)
        levels[0] = cap_points(levels[0], cfg.pyramid.max_dense_points, rng)
        for i in range(1, len(levels) - 1):
            levels[i] = cap_points(levels[i], cfg.pyramid.max_middle_points, rng)
        if len(levels[-1]) > cfg.pyramid.max_sparse_points:
            # Farthest point sampling costs O(level x cap): a level of a large map (150k
            # points of a 1 km map) is first cut to a random pool of SPARSE_FPS_POOL times
            # the cap, which covers it as evenly for the sampling (a room's is smaller).
            pool = cap_points(levels[-1], SPARSE_FPS_POOL * cfg.pyramid.max_sparse_points, rng)
            levels[-1] = pool[farthest_point_sampling(pool, cfg.pyramid.max_sparse_points)]
        if len(levels[0]) < MIN_DENSE_POINTS or len(levels[-1]) < 3:
            raise InputError(f'{name} has too few points after voxel downsampling at '
                             f'{voxel:g} m ({len(points)} finite points{gated} -> '
                             f'{len(levels[0])} dense, {len(levels[-1])} sparse); '
                             + _too_few_advice(points, gated, voxel))
        radius = cfg.features.normal_radius * voxel
        if cfg.features.line_linearity > 0:
            normals, variation, lines = estimate_normals(
                levels[0], radius, max_neighbors=cfg.features.max_neighbors,
                viewpoint=viewpoint, line_linearity=cfg.features.line_linearity)
        else:
            normals, variation = estimate_normals(levels[0], radius,
                                                  max_neighbors=cfg.features.max_neighbors,
                                                  viewpoint=viewpoint)
            lines = np.zeros_like(normals)
        est = cfg.estimation
        planar = largest_planes(levels[0], normals, count=est.plane_count,
                                distance=est.plane_distance * voxel)
        dense_tree = cKDTree(levels[0])
        return PreparedCloud(
            levels=tuple(levels), normals=normals, variation=variation, lines=lines,
            planar=planar, features=None, voxel_size=voxel,
            backend=self._extractor.name, num_input_points=len(points),
            prepare_ms=(time.perf_counter() - start) * 1e3, dense_tree=dense_tree,
            sparse_tree=cKDTree(levels[-1]), origin=origin, settings=self._preparation())

    def _described(self, cloud: PreparedCloud, up: np.ndarray | str | None) -> PreparedCloud:
        """``cloud`` with its descriptors (``up`` as in :meth:`prepare`); as is when it has
        them, and the copy made last time when it was described before with the same up (a
        map prepared with ``descriptors=False`` is described once, not per frame)."""
        uses_up = getattr(self._extractor, 'uses_up', False)
        if cloud.features is not None and not uses_up:
            return cloud
        start = time.perf_counter()
        if isinstance(up, str):
            if up != 'map':
                raise InputError(f"up must be a 3-vector, None or 'map', got {up!r}")
            up = -_AXES[self.config.gravity.target_down]
        elif up is not None:
            up = _vector3(up, 'up')
            if not np.abs(up).max() > 0:
                raise InputError('up must be a non-zero 3-vector')
            # A direction: a raw accelerometer reading and its unit vector are the same up,
            # and so are two unit vectors that normalising again moves by a bit.
            up = unit_vector(up)
        key = None if up is None else tuple(float(x) for x in up)
        if cloud.features is not None and _same_up(cloud.described_up, key):
            return cloud
        # The memo of the cloud given: the copy described last time with this up (for a
        # cloud described with another up, too: a map used for many frames is described
        # again once, not per frame).
        memo = cloud._memo
        made = memo[0] if memo else None   # one read: another thread may replace it
        if made is not None and _same_up(made[0], key):
            return made[1]
        base = cloud
        if cloud.features is not None:
            # Described (levelled) with another up than this registration's gravity says:
            # the network would see the cloud tilted. Described again from its geometry.
            LOG.warning('%s cloud was described with up %s, this registration gives %s (%s): '
                        'described again (prepare it with up=-gravity_source to save this)',
                        self._extractor.name, _up_text(cloud.described_up), _up_text(key),
                        _up_gap(cloud.described_up, key))
            base = replace(cloud, features=None, described_up=None)
        feats = FeatureInput(levels=base.levels, normals=base.normals,
                             voxel_size=base.voxel_size, up=up)
        features = self._extractor.encode(feats)
        _check_features(self._extractor.name, features.dense, features.sparse)
        described = replace(base, features=features, described_up=key,
                            prepare_ms=base.prepare_ms + (time.perf_counter() - start) * 1e3)
        memo[:] = [(key, described)]
        return described

    def register(self, source: np.ndarray | PreparedCloud, target: np.ndarray | PreparedCloud,
                 *, init_T_target_source: np.ndarray | None = None,
                 gravity_source: np.ndarray | None = None,
                 source_height: float | None = None) -> RegistrationResult:
        """Estimate ``T_target_source`` mapping source points into the target frame.

        :param source: (N, 3+) source points [m] in the source frame (e.g. a depth camera), or a
            :class:`PreparedCloud`.
        :param target: (M, 3+) target points [m] in the target frame (e.g. a LiDAR map), or a
            :class:`PreparedCloud` (prepare a map once, register many frames against it).
        :param init_T_target_source: optional (4, 4) initial guess (see :mod:`this module
            <cross_pcr_ros.core.registrar>` for how it is used).
        :param gravity_source: optional (3,) direction of gravity (down) in the source frame,
            e.g. from an IMU (the accelerometer at rest reads the opposite, up). The target's
            down is ``gravity.target_down``. Hypotheses then turn only about the vertical
            (stricter consistency, yaw-only fits), and answers tilted more than
            ``gravity.tolerance`` from it are rejected.
        :param source_height: optional height [m] of the source origin in the target frame: its
            coordinate along the target's up (the opposite of ``gravity.target_down``). For a
            camera fixed on a ground robot, its mount height above the floor plus the floor's
            height in the map. Needs ``gravity_source``. Poses further than
            ``gravity.height_tolerance`` from it are ruled out, the candidates' refinements
            keep it (a turn about the vertical and a horizontal shift), the answer's final
            refinement is held at it only where it would leave it by more than the tolerance,
            and an answer off by more is rejected with reason ``height``.
        :returns: a :class:`RegistrationResult`; ``accepted`` is False with a ``reason`` when the
            self-check fails (the transform is then the best guess, not to be trusted).
        :raises InputError: on malformed inputs, or a ``source_height`` without
            ``gravity_source``.
        """
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        init = None
        if init_T_target_source is not None:
            init = as_transform(init_T_target_source, 'init_T_target_source')
        if source_height is not None and gravity_source is None:
            raise InputError('source_height needs gravity_source: the height is measured along '
                             "the target's up, which only a gravity direction ties to the "
                             'source')
        gravity = (None if gravity_source is None
                   else self._gravity(gravity_source, source_height))
        tick = time.perf_counter()
        if isinstance(source, PreparedCloud):
            self._check_prepared(source, 'source')
            src = source
        else:
            src = self._geometry(source, name='source', apply_range_gate=True,
                                 viewpoint=np.zeros(3))
        timings['prepare_source'] = (time.perf_counter() - tick) * 1e3
        if src.origin.any():
            raise InputError(f'source coordinates are {np.abs(src.origin).max():.6g} m from '
                             'its origin: register a cloud in its sensor frame, or subtract a '
                             'local origin first')
        tick = time.perf_counter()
        tracking = init is not None and self.config.prior.mode == 'track'
        if tracking:
            # A tracked answer needs the target's geometry only: its descriptors wait for the
            # chain (the same computation as prepare's, made only when the chain runs).
            tgt = self.prepare(target, name='target', descriptors=False)
        else:
            tgt = self.prepare(target, name='target')
        timings['prepare_target'] = (time.perf_counter() - tick) * 1e3
        offset = tgt.origin   # the target's points are about it: so are the poses inside
        if offset.any():
            if init is not None:
                init = translated(init, -offset)
            if gravity is not None and gravity.height is not None:
                gravity = replace(gravity, height=gravity.height
                                  + float(offset @ gravity.target_down))
        tracked = guess_wide = None
        if tracking:
            tracked, guess_wide = self._track(src, tgt, init, timings, gravity)
            if tracked['accepted']:
                timings['total'] = (time.perf_counter() - t_start) * 1e3
                return RegistrationResult(timings_ms=timings, **_in_target_frame(tracked,
                                                                                 offset))
            tick = time.perf_counter()
            tgt = self._described(tgt, 'map')
            timings['prepare_target'] += (time.perf_counter() - tick) * 1e3
        wide = None
        if init is not None and guess_wide is None and self.config.estimation.rescore_top > 0:
            # The guess's wide refinement needs no descriptors: it runs beside them (on a
            # second core when the pool has one; the same computation either way).
            wide = parallel.submit(_timed, timings, 'guess_refinement', self._guess_refinement,
                                   src, tgt, init, gravity)
        tick = time.perf_counter()
        try:
            src = self._described(src, None if gravity is None else -gravity.source_down)
            timings['prepare_source'] += (time.perf_counter() - tick) * 1e3
        finally:
            if wide is not None:
                futures.wait([wide])  # no work of this call runs on after it
        if wide is not None:
            guess_wide = wide.result()
        core = self._match_and_estimate(src, tgt, init, timings, gravity, guess_wide=guess_wide)
        if (gravity is not None and init is None and core['accepted']
                and self.config.gravity.check_sign):
            self._check_gravity_sign(src, tgt, gravity, core, timings)
        if tracked is not None:
            core['info']['track_rejected'] = tracked['reason']
        timings['total'] = (time.perf_counter() - t_start) * 1e3
        return RegistrationResult(timings_ms=timings, **_in_target_frame(core, offset))

    def _check_gravity_sign(self, src: PreparedCloud, tgt: PreparedCloud, gravity: '_Gravity',
                            core: dict, timings: dict[str, float]) -> None:
        """``gravity.check_sign``: the registration again under the gravity given negated. When
        that answer passes the checks too and fits the clouds better (``fitness``), the gravity
        given points the wrong way, or the view fits better upside down than upright: ``core``
        (an accepted answer, changed in place) is rejected as ``gravity``. Its time goes to
        ``timings['gravity_sign']``; ``info['negated_fitness']`` and
        ``info['negated_accepted']`` say what the negated gravity gave."""
        tick = time.perf_counter()
        down = -gravity.source_down
        negated = replace(gravity, source_down=down,
                          align=align_vectors(down, gravity.target_down))
        info = core['info']
        try:
            if src.backend != 'fpfh':
                # Descriptors levelled with the gravity (the learned backend): levelled again.
                src = self._described(replace(src, features=None), -down)
            other = self._match_and_estimate(src, tgt, None, {}, negated)
        except CrossPCRError as exc:
            # The answer stands as the checks left it; that this one did not run is said.
            info['negated_error'] = str(exc)
            LOG.warning('gravity.check_sign did not run: %s', exc)
            return
        finally:
            timings['gravity_sign'] = (time.perf_counter() - tick) * 1e3
        info['negated_fitness'] = float(other['fitness'])
        info['negated_accepted'] = bool(other['accepted'])
        if other['accepted'] and other['fitness'] > core['fitness']:
            core['accepted'] = False
            core['reason'] = (f'gravity: with the gravity given negated the clouds fit better '
                              f'(fitness {other["fitness"]:.3f} against {core["fitness"]:.3f}); '
                              'the gravity given may point up (gravity.check_sign)')

    def _track(self, src: PreparedCloud, tgt: PreparedCloud, init: np.ndarray,
               timings: dict[str, float],
               gravity: '_Gravity | None') -> tuple[dict, np.ndarray]:
        """``prior.mode`` track: the guess ``init`` (4, 4) alone, refined with the wide schedule
        a guess gets in the chain and then to convergence, checked like any answer (there are no
        rivals, so no ambiguity). ``src`` needs no descriptors. Its time goes to
        ``timings['track']``; the result's correspondences are the refinement's nearest
        neighbours within ``acceptance.inlier_distance``. Returns the result and the wide
        refinement (4, 4), which the chain takes as its own refinement of the guess."""
        stages: dict[str, float] = {}
        clock = _Clock(stages)
        wide = self._guess_refinement(src, tgt, init, gravity)
        # A guess that is the answer already (the last pose fed back) is pulled off it by the
        # wide gates, which reach surfaces beside the ones it sits on: the guess is refined at
        # the answer's own gate as well, on the same subset, and the one that fits more of it
        # goes on to the final refinement.
        near = self._guess_refinement(src, tgt, init, gravity, schedule=(1.0,))
        subset = src.dense[::self._rescore_stride(src)]
        start = wide
        if (np.isfinite(near).all() and self._fitness(src, tgt, near, points=subset)[0]
                > self._fitness(src, tgt, wide, points=subset)[0]):
            start = near
        T, free_tilt = self._final_refinement(src, tgt, start, gravity, coarse_to_fine=False)
        out = self._finish(src, tgt, T, None, 1, self._sparse_count(src, tgt, T),
                           {'track': True}, clock, init=init, gravity=gravity,
                           free_space=estimation.FreeSpaceTest(src.dense), free_tilt=free_tilt)
        timings['track'] = sum(stages.values())
        return out, wide

    def _sparse_count(self, src: PreparedCloud, tgt: PreparedCloud, T: np.ndarray) -> float:
        """The answer's own score (:attr:`RegistrationResult.score`, whichever stage found it):
        the truncated count of the sparse source at ``T`` (4, 4); 0 for a non-finite ``T``,
        which :meth:`_finish` rejects."""
        if not np.isfinite(T).all():
            return 0.0
        tau = self.config.estimation.tau * self.config.pyramid.voxel_size
        return float(estimation.truncated_count_scores(T[None], src.sparse, tgt.sparse_tree,
                                                       tau)[0])

    def _rescore_stride(self, src: PreparedCloud) -> int:
        """Stride of the evenly strided dense subset (about ``estimation.rescore_points``
        points) that the re-scoring, the search and the guess's wide refinement run on."""
        return -(-len(src.dense) // self.config.estimation.rescore_points)

    def _guess_refinement(self, src: PreparedCloud, tgt: PreparedCloud, init: np.ndarray,
                          gravity: '_Gravity | None', *,
                          schedule: tuple[float, ...] | None = None) -> np.ndarray:
        """The guess ``init`` (4, 4) refined on the re-scoring subset with ``schedule``
        (gates as multiples of the refinement's own), None for the wide one
        (:data:`GUESS_SCHEDULE`): a user's guess can be further off than the re-scoring gates
        reach (tens of centimetres)."""
        stride = self._rescore_stride(src)
        return self._refine(src, tgt, init, iterations=10, points=src.dense[::stride],
                            point_normals=src.plane_normals[::stride],
                            schedule=GUESS_SCHEDULE if schedule is None else schedule,
                            gravity=gravity)

    def _final_refinement(self, src: PreparedCloud, tgt: PreparedCloud, T: np.ndarray,
                          gravity: '_Gravity | None', *,
                          coarse_to_fine: bool) -> tuple[np.ndarray, '_FreeTilt | None']:
        """The answer's refinement of ``T`` (4, 4) on every dense point; with ``gravity``, held
        upright (and at the height given) when the free refinement leaves them. Returns it and,
        with ``gravity``, what the free refinement says of the gravity given: its tilt from it
        [deg] (how far the clouds alone turn the answer) and, when that passes
        ``gravity.tolerance`` and the answer is held upright, the free refinement's fitness,
        which the acceptance check compares with the answer's own (its evidence against the
        gravity given)."""
        iterations = self.config.refinement.max_iterations
        free = self._refine(src, tgt, T, iterations=iterations, coarse_to_fine=coarse_to_fine)
        if gravity is None:
            return free, None
        if not np.isfinite(free).all():
            return free, None
        tilt = _FreeTilt(float(gravity.tilt_deg(free)))
        if not self._ruled_out(free[None], None, gravity)[0]:
            return free, tilt
        # The free refinement tilted the pose away from gravity (or moved it off the height
        # given): keep it upright (and at that height).
        held = self._refine(src, tgt, T, iterations=iterations, gravity=gravity,
                            coarse_to_fine=coarse_to_fine)
        if tilt.deg > self.config.gravity.tolerance and np.isfinite(held).all():
            # A tilt that fits worse than upright is the refinement wandering along what
            # the view leaves loose, not the clouds contradicting the gravity given (a gravity
            # 10 deg off: the tilted pose fits better, by 1-35 % on tuning views).
            tilt = _FreeTilt(tilt.deg, self._fitness(src, tgt, free)[0])
        return held, tilt

    # -- the chain ----------------------------------------------------------------------------
    def _gravity(self, gravity_source: object, source_height: object = None, *,
                 target_down: np.ndarray | None = None) -> '_Gravity':
        g = _vector3(gravity_source, 'gravity_source', 'a finite non-zero 3-vector')
        if not np.any(g):
            # Any other finite vector has a direction (an accelerometer's raw reading in any
            # unit, as prepare's up): unit_vector scales it by its largest component first.
            raise InputError(f'gravity_source must be a finite non-zero 3-vector, got '
                             f'{g.tolist()}')
        height = None if source_height is None else finite_number(source_height, 'source_height')
        if height is not None and abs(height) > 2 * MAX_REACH:
            raise InputError(f'source_height is {height:g} m, more than {2 * MAX_REACH:g} m: no '
                             'camera stands that high (the same bound as a guess translation)')
        down = _AXES[self.config.gravity.target_down] if target_down is None else target_down
        g = unit_vector(g)
        return _Gravity(source_down=g, target_down=down, align=align_vectors(g, down),
                        height=height)

    def _match_and_estimate(self, src: PreparedCloud, tgt: PreparedCloud,
                            init: np.ndarray | None, timings: dict[str, float],
                            gravity: '_Gravity | None' = None, *,
                            guess_wide: np.ndarray | None = None) -> dict:
        """Stages 3-10. ``guess_wide``: the guess's wide refinement when a tracking attempt
        has made it already (the same computation)."""
        cfg = self.config
        voxel = cfg.pyramid.voxel_size
        sigma = cfg.sparse.sigma * voxel
        info: dict = {}
        clock = _Clock(timings)
        # With gravity the consistency and the fits run on the gravity-aligned source (the
        # matching frame); hypotheses are mapped back to the source frame right after the SVD.
        up = None if gravity is None else -gravity.target_down
        # The source's observed rays, for every free-space test of this registration.
        free_space = estimation.FreeSpaceTest(src.dense)

        feats = self._extractor.pair(src.features, tgt.features)
        # Only what the pairwise step made anew: the per-cloud descriptors were checked when
        # the clouds were prepared.
        prepared = (src.features.dense, src.features.sparse, tgt.features.dense,
                    tgt.features.sparse)
        _check_features(self._extractor.name, *(
            a for a, b in zip((feats.source_dense, feats.source_sparse, feats.target_dense,
                               feats.target_sparse), prepared) if a is not b))
        clock.lap('pair_features')
        # 3. Loose generation on the sparse level.
        pairs, sims = matching.topk_candidates(
            feats.source_sparse, feats.target_sparse, cfg.sparse.top_k, mutual=cfg.sparse.mutual,
            max_candidates=cfg.sparse.max_candidates)
        if init is not None and cfg.prior.restricts:
            keep = self._consistent_with_prior(src.sparse[pairs[:, 0]], tgt.sparse[pairs[:, 1]],
                                               init, src.sparse)
            pairs, sims = pairs[keep], sims[keep]
        cs, ct = src.sparse[pairs[:, 0]], tgt.sparse[pairs[:, 1]]
        if gravity is not None:
            cs = gravity.to_matching(cs)
        info['num_sparse_candidates'] = int(len(pairs))
        clock.lap('sparse_candidates')

        hypotheses = np.zeros((0, 4, 4))
        group_pairs = np.zeros((0, 2), dtype=np.int64)
        final = None  # the winner's final refinement when it runs beside the ambiguity check
        alternatives: list[tuple[float, np.ndarray]] = []  # the ambiguity check's rivals
        if len(pairs) >= 3:
            # 4. Key correspondences.
            if cfg.sparse.spectral:
                key_scores = matching.spectral_scores(cs, ct, sigma,
                                                      iterations=cfg.sparse.power_iterations,
                                                      up=up)
            else:
                key_scores = sims
            keys = matching.select_keys(cs, key_scores, cfg.sparse.num_keys,
                                        cfg.sparse.nms_radius * voxel)
            info['num_keys'] = int(len(keys))
            clock.lap('spectral')
            # 5. Strict selection: second-order consistency around every key.
            groups, group_w, refined = matching.refine_sparse(
                cs[keys], ct[keys], cs, ct, sigma, cfg.sparse.k_filter, cfg.sparse.second_order,
                up=up)
            refined = refined[:cfg.dense.max_groups]
            info['num_refined'] = int(len(refined))
            clock.lap('second_order')
            if cfg.dense.enabled and len(refined) > 0:
                hypotheses, group_pairs = self._dense_stage(src, tgt, feats, cs[refined],
                                                            ct[refined], init, info, clock,
                                                            gravity)
            else:
                hypotheses, group_pairs = self._sparse_hypotheses(src, tgt, cs, ct,
                                                                  groups, group_w, gravity)
                clock.lap('svd')
        if init is not None:
            if cfg.prior.restricts and len(hypotheses):
                # Raw hypotheses are loose (refinement moves them): keep a wider region here,
                # the exact radii apply after refinement.
                rot, trans = relative_motion(init[None], hypotheses)
                hypotheses = hypotheses[(rot <= PRIOR_SLACK * cfg.prior.rotation_radius)
                                        & (trans <= PRIOR_SLACK * cfg.prior.translation_radius)]
        # One pose per correspondence group: the votes the answer's support counts.
        num_groups = len(hypotheses)
        if init is not None:
            hypotheses = np.concatenate([hypotheses, init[None]])
        info['num_hypotheses'] = int(len(hypotheses))
        # Given gravity the correlative search needs no feature pose (its up is measured): it
        # runs without one too. Without gravity it takes its up from the best of them.
        search_alone = (gravity is not None and cfg.search.enabled
                        and cfg.estimation.rescore_top > 0)
        if len(hypotheses) == 0 and not search_alone:
            # Reported as the identity of the target's own frame, as a non-finite estimate is
            # (poses here are about the target's local origin).
            T0 = translated(np.eye(4), -tgt.origin)
            return self._finish(src, tgt, T0, group_pairs, 0, 0.0, info, clock,
                                reject='no_hypotheses: no consistent correspondences found',
                                gravity=gravity, free_space=free_space)

        # 8. Hypothesis selection by the truncated chamfer-like count on the sparse level.
        scores = estimation.truncated_count_scores(hypotheses, src.sparse, tgt.sparse_tree,
                                                   cfg.estimation.tau * voxel)
        clock.lap('selection')
        acc = cfg.acceptance
        top = estimation.distinct_order(hypotheses, scores, rotation_deg=acc.distinct_rotation,
                                        translation=acc.distinct_translation * voxel,
                                        limit=max(cfg.estimation.rescore_top, 2))
        if cfg.estimation.rescore_top > 0:
            # Re-score the best distinct hypotheses on the dense level after a short refinement.
            candidates = top[:cfg.estimation.rescore_top]
            if init is not None:
                # The guess (the last hypothesis) gets its own, wider refinement below.
                guess_index = len(hypotheses) - 1
                candidates = candidates[candidates != guess_index]
            # An evenly strided subset of the dense source keeps this stage cheap; the final
            # refinement and every acceptance check use all dense points.
            stride = self._rescore_stride(src)
            subset, subset_planes = src.dense[::stride], src.plane_normals[::stride]
            refined_T = self._refine(src, tgt, hypotheses[candidates], iterations=10,
                                     coarse_to_fine=True, points=subset,
                                     point_normals=subset_planes, gravity=gravity)
            if init is not None:
                wide = (guess_wide if guess_wide is not None
                        else self._guess_refinement(src, tgt, init, gravity))
                refined_T = np.concatenate([refined_T, wide[None]])
            score = self._scorer(src, tgt, free_space, stride,
                                 floor=self._fills_floor(gravity, init))
            dense_fit = self._allowed(refined_T, self._scores(score, refined_T), init, gravity)
            num_chain = len(refined_T)
            clock.lap('rescoring')
            restricted = init is not None and cfg.prior.restricts
            if cfg.search.enabled and not restricted and (
                    gravity is not None or dense_fit.max(initial=-np.inf) > -np.inf):
                # Poses the features missed, and the alternatives of a symmetric room.
                best_chain = refined_T[np.argmax(dense_fit)] if len(dense_fit) else None
                searched = self._search(src, tgt, subset, src.normals[::stride], subset_planes,
                                        best_chain, gravity, info)
                info['num_searched'] = int(len(searched))
                refined_T = np.concatenate([refined_T, searched])
                dense_fit = np.concatenate([dense_fit, self._allowed(
                    searched, self._scores(score, searched), init, gravity)])
                clock.lap('search')
                if cfg.search.turns > 1 and np.isfinite(dense_fit).any():
                    # A right-angled room's alternatives of the best pose, each with its own
                    # best translations: the truth when the best is one, its rivals when not.
                    turned = self._turned(src, tgt, subset, subset_planes,
                                          refined_T[np.argmax(dense_fit)], gravity)
                    info['num_turned'] = int(len(turned))
                    refined_T = np.concatenate([refined_T, turned])
                    dense_fit = np.concatenate([dense_fit, self._allowed(
                        turned, self._scores(score, turned), init, gravity)])
                    clock.lap('turns')
            if not len(refined_T):
                # No feature hypothesis, and the search found nothing either.
                T0 = translated(np.eye(4), -tgt.origin)
                return self._finish(src, tgt, T0, group_pairs, 0, 0.0, info, clock,
                                    reject='no_hypotheses: no consistent correspondences '
                                           'found, and the search found no pose',
                                    gravity=gravity, free_space=free_space)
            order = np.argsort(-dense_fit, kind='stable')
            # Only poses the prior and gravity allow compete (the others score -inf).
            allowed = order[np.isfinite(dense_fit[order])]
            order = allowed if len(allowed) else order[:1]
            best_T = refined_T[order[0]]
            if parallel.spare_threads() > 1:
                # The winner's final refinement does not wait for the check of its rivals: it
                # runs beside it on another thread (and is redone when a rival wins).
                final = parallel.submit(_timed, timings, 'refinement', self._final_refinement,
                                        src, tgt, best_T, gravity, coarse_to_fine=False)
            try:
                info['ambiguity'], better, alternatives = self._ambiguity(
                    src, tgt, refined_T[order], free_space, gravity, stride=stride, init=init)
                chosen = order[0]
                if better is not None:
                    # Refined to convergence and scored on every point, the runner-up beats the
                    # pose the short re-scoring preferred: it is the answer, the other its
                    # rival.
                    chosen, best_T = order[better[0]], better[1]
                    info['runner_up_won'] = True
                    if final is not None:
                        futures.wait([final])  # the refinement of a pose that lost
                        timings.pop('refinement', None)
                        final = None
                if chosen >= num_chain:
                    info['winner'] = 'search'
                    if gravity is None:
                        # Its up came from the chain's best pose, not from a measurement: only
                        # a chain pose at the same place confirms it.
                        rot, trans = relative_motion(best_T[None], refined_T[:num_chain])
                        info['search_confirmed'] = bool(np.any(self._same_pose(rot, trans)))
            except BaseException:
                if final is not None:
                    futures.wait([final])  # no work of this call runs on after it
                raise
            clock.lap('ambiguity')
        else:
            # Without the re-scoring the sparse counts decide, among the hypotheses the prior
            # (restrict mode) and gravity allow, as the re-scored poses do.
            allowed = np.isfinite(self._allowed(hypotheses, scores, init, gravity))
            pick = np.flatnonzero(allowed) if allowed.any() else np.arange(len(hypotheses))
            top = pick[estimation.distinct_order(
                hypotheses[pick], scores[pick], rotation_deg=acc.distinct_rotation,
                translation=acc.distinct_translation * voxel, limit=2)]
            best_T = hypotheses[top[0]]
            info['ambiguity'] = (float(scores[top[1]] / max(scores[top[0]], 1e-12))
                                 if len(top) > 1 else 0.0)
        # 9. Final refinement.
        # A re-scored winner has converged already: a wide gate now would only add bias.
        if final is not None:
            T, free_tilt = final.result()
            clock.last = time.perf_counter()  # its own time is counted, not the wait for it
        else:
            T, free_tilt = self._final_refinement(src, tgt, best_T, gravity,
                                                  coarse_to_fine=cfg.estimation.rescore_top == 0)
        # Support: how many independent groups voted for (about) this pose (not the guess).
        rot, trans = relative_motion(T[None], hypotheses[:num_groups])
        info['support'] = int(np.count_nonzero(self._same_pose(rot, trans)))
        winner_score = self._sparse_count(src, tgt, T)
        clock.lap('refinement')
        out = self._finish(src, tgt, T, group_pairs, len(hypotheses), winner_score, info, clock,
                           init=init, gravity=gravity, free_space=free_space,
                           free_tilt=free_tilt)
        # The final refinement can take the answer onto a rival's pose: that one is no
        # alternative.
        kept = self._distinct(alternatives, answer=out['T_target_source'])
        out['alternatives'] = (np.stack([pose for _, pose in kept]) if kept
                               else np.zeros((0, 4, 4)))
        out['alternative_scores'] = np.array([ratio for ratio, _ in kept], dtype=np.float64)
        return out

    def _search(self, src: PreparedCloud, tgt: PreparedCloud, subset: np.ndarray,
                subset_normals: np.ndarray, subset_planes: np.ndarray,
                best: np.ndarray | None, gravity: '_Gravity | None', info: dict) -> np.ndarray:
        """Refined distinct poses of the correlative search, (S, 4, 4) in the source frame.

        ``subset`` (S, 3) and ``subset_normals`` (S, 3): the source points it searches with;
        ``subset_planes`` (S, 3): their normals as the refinement takes them
        (:attr:`PreparedCloud.plane_normals`).

        Up is the gravity given (``best`` may then be None); without it, the up that ``best``
        (4, 4) implies for the source
        and, with ``search.source_axes``, each signed dominant axis of the source normals that
        differs from it (and from one another) by more than :data:`DISTINCT_UP_DEG`: those get
        ``axis_yaw_steps`` turns and ``axis_candidates`` poses each.
        """
        cfg = self.config.search
        down = self._search_down(tgt, gravity)
        runs = [(gravity, cfg.yaw_steps, cfg.candidates)]
        if gravity is None:
            ups = [best[:3, :3].T @ -down]
            if cfg.source_axes:
                limit = np.cos(np.radians(DISTINCT_UP_DEG))
                for axis in dominant_axes(src.normals):
                    for up in (axis, -axis):
                        if all(up @ other < limit for other in ups):
                            ups.append(up)
            runs = [(self._gravity(-up, target_down=down), cfg.yaw_steps, cfg.candidates)
                    if i == 0 else
                    (self._gravity(-up, target_down=down), cfg.axis_yaw_steps,
                     cfg.axis_candidates)
                    for i, up in enumerate(ups)]
        info['search_ups'] = len(runs)
        found = [np.zeros((0, 4, 4))]
        # The search never runs under a restricting prior.
        surface = self._surface(tgt, floor=self._fills_floor(gravity, None))
        for i, (frame, yaw_steps, count) in enumerate(runs):
            top, score = self._search_about(frame, subset, subset_normals, tgt, yaw_steps, count,
                                            surface.points)
            if i == 0:
                info['search_best_overlap'] = score
            found.append(top)
        return self._refine(src, tgt, np.concatenate(found), iterations=10, coarse_to_fine=True,
                            points=subset, point_normals=subset_planes, gravity=gravity)

    def _fills_floor(self, gravity: '_Gravity | None', init: np.ndarray | None) -> bool:
        """Whether the surface score counts the target's floor filled: only where the source's
        up is unknown (no gravity, no restricting prior). Every pose held upright keeps its
        floor on the map's floor, where the filled points would add to the right pose and its
        upright rivals alike and only bring their scores closer; without an up they tell the
        pose with the view's floor on the floor from those with it on a wall."""
        restricted = init is not None and self.config.prior.restricts
        return gravity is None and not restricted

    def _surface(self, tgt: PreparedCloud, floor: bool) -> Surface:
        """The target's surfaces for the surface score and the search: with ``floor``
        (:meth:`_fills_floor`), its floor filled where ``estimation.fill_floor`` applies."""
        est = self.config.estimation
        voxel = self.config.pyramid.voxel_size
        return tgt.floor_filled(self._floor_up(tgt) if floor else None,
                                est.fill_close * voxel, est.plane_distance * voxel)

    def _floor_up(self, tgt: PreparedCloud) -> np.ndarray | None:
        """The up along which ``estimation.fill_floor`` fills the target's floor: the
        configured one (``gravity.target_down``), where the target is level along it (within
        :data:`UPRIGHT_TARGET_DEG` of a dominant axis of its normals); else None."""
        if not self.config.estimation.fill_floor or not self._level(tgt):
            return None
        return -_AXES[self.config.gravity.target_down]

    def _level(self, tgt: PreparedCloud) -> bool:
        """Whether the target is level along ``gravity.target_down``: within
        :data:`UPRIGHT_TARGET_DEG` of a dominant axis of its normals (every LiDAR map)."""
        down = _AXES[self.config.gravity.target_down]
        return bool(np.abs(tgt.axes @ down).max() >= np.cos(np.radians(UPRIGHT_TARGET_DEG)))

    def _search_down(self, tgt: PreparedCloud, gravity: '_Gravity | None') -> np.ndarray:
        """(3,) the target direction the search and the turns take as down: the gravity's;
        without one ``gravity.target_down``, or with ``search.target_up`` auto and a target
        whose dominant axes are all further than :data:`UPRIGHT_TARGET_DEG` from it, the
        target's most populated axis (either sign does: the source's axes are tried both
        ways and the turns go all round)."""
        down = _AXES[self.config.gravity.target_down]
        if gravity is not None or self.config.search.target_up == 'gravity':
            return down if gravity is None else gravity.target_down
        return down if self._level(tgt) else -tgt.axes[0]

    def _search_about(self, frame: '_Gravity', subset: np.ndarray, subset_normals: np.ndarray,
                      tgt: PreparedCloud, yaw_steps: int, count: int,
                      target: np.ndarray) -> tuple[np.ndarray, float]:
        """The ``count`` best distinct raw poses (C, 4, 4) of the search with the source up of
        ``frame``, in the source frame, and the best search score. ``subset`` (S, 3) and
        ``subset_normals`` (S, 3): the source points searched with, in the source frame;
        ``target`` (T, 3): the map's points searched in (:meth:`_surface`).
        Distinct: further apart than ``search.distinct_translation`` or
        ``acceptance.distinct_rotation``."""
        cfg = self.config.search
        acc = self.config.acceptance
        voxel = self.config.pyramid.voxel_size
        options = {}
        if frame.height is not None:
            options.update(height=frame.height,
                           height_tolerance=self.config.gravity.height_tolerance)
        if cfg.normal_channels:
            options.update(source_normals=frame.to_matching(subset_normals),
                           target_normals=tgt.normals)
        poses, scores = correlative.yaw_translation_search(
            frame.to_matching(subset), target, up=-frame.target_down, cell=cfg.cell * voxel,
            yaw_steps=yaw_steps, max_cells=cfg.max_cells, **options)
        if not len(poses):
            return poses, 0.0
        poses = frame.from_matching(poses)
        top = estimation.distinct_order(poses, scores, rotation_deg=acc.distinct_rotation,
                                        translation=cfg.distinct_translation * voxel,
                                        limit=count)
        return poses[top], float(scores[0])

    def _turned(self, src: PreparedCloud, tgt: PreparedCloud, subset: np.ndarray,
                subset_planes: np.ndarray, best: np.ndarray,
                gravity: '_Gravity | None') -> np.ndarray:
        """Refined poses (P, 4, 4) that turn ``best`` (4, 4) about the target's up by each
        multiple of 360 / ``search.turns`` degrees, with the best distinct translations for each
        turn (``search.turn_candidates``, found by the search's grid correlation at that turn
        alone). ``subset`` (S, 3) and ``subset_planes`` (S, 3): the source points used, in the
        source frame, and their normals as the refinement takes them."""
        cfg = self.config.search
        voxel = self.config.pyramid.voxel_size
        down = self._search_down(tgt, gravity)
        options = {}
        if gravity is not None and gravity.height is not None:
            options.update(height=gravity.height,
                           height_tolerance=self.config.gravity.height_tolerance)
        found = [np.zeros((0, 4, 4))]
        target = self._surface(tgt, floor=self._fills_floor(gravity, None)).points  # as _search
        for k in range(1, cfg.turns):
            R = axis_angle_matrix(-down, 2 * np.pi * k / cfg.turns) @ best[:3, :3]
            # Turned about the source origin, so a height given still holds for the origin.
            poses, scores = correlative.yaw_translation_search(
                subset @ R.T, target, up=-down, cell=cfg.cell * voxel, yaw_steps=1,
                peaks_per_yaw=4 * cfg.turn_candidates, max_cells=cfg.max_cells, **options)
            if not len(poses):
                continue
            top = estimation.distinct_order(
                poses, scores, rotation_deg=self.config.acceptance.distinct_rotation,
                translation=cfg.distinct_translation * voxel, limit=cfg.turn_candidates)
            turned = poses[top]
            turned[:, :3, :3] = turned[:, :3, :3] @ R
            found.append(turned)
        return self._refine(src, tgt, np.concatenate(found), iterations=10, coarse_to_fine=True,
                            points=subset, point_normals=subset_planes, gravity=gravity)

    def _scorer(self, src: PreparedCloud, tgt: PreparedCloud,
                free_space: estimation.FreeSpaceTest, stride: int = 1, *,
                floor: bool = False):
        """The re-scoring score of a pose (``estimation.rescore_metric``) on every ``stride``-th
        dense source point: a function of T (4, 4), higher is better. ``free_space``: the
        source's rays (built once per registration). With ``floor``, the surface score counts
        the target's floor filled (``estimation.fill_floor``, :meth:`_floor_up`)."""
        est = self.config.estimation
        acc = self.config.acceptance
        voxel = self.config.pyramid.voxel_size
        points = src.dense[::stride]
        if est.rescore_metric == 'points':
            return lambda T: self._fitness(src, tgt, T, points=points)[0]
        normals = src.normals[::stride]
        surface = self._surface(tgt, floor)
        penalise = acc.free_space_check and est.free_space_weight > 0
        planar = src.planar[::stride]
        weights = None
        if est.plane_weight < 1 and planar.any():
            # The floor and walls fit a symmetric room's wrong poses too: what stands off them
            # (furniture, doors, the room's own shape) decides.
            weights = np.where(planar, est.plane_weight, 1.0)

        def score(T: np.ndarray) -> float:
            value = estimation.surface_fitness(
                T, points, normals, surface.tree, surface.normals,
                radius=est.surface_radius * voxel, distance=est.surface_distance * voxel,
                max_angle_deg=est.surface_angle, weights=weights, target_lines=surface.lines)
            if penalise:
                violation, _ = free_space.violation(T, tgt.dense,
                                                    margin=acc.free_space_margin * voxel,
                                                    spare_silhouettes=True)
                value -= est.free_space_weight * violation
            return value
        return score

    @staticmethod
    def _scores(score, poses: np.ndarray) -> np.ndarray:
        """(P,) ``score(T)`` of each of the (P, 4, 4) poses, spread over the thread pool."""
        return np.array(parallel.thread_map(score, list(poses)), dtype=np.float64)

    def _allowed(self, poses: np.ndarray, values: np.ndarray, init: np.ndarray | None,
                 gravity: '_Gravity | None') -> np.ndarray:
        """``values`` with -inf where the prior (restrict mode) or gravity rules a pose out."""
        values = np.asarray(values, dtype=np.float64).copy()
        values[self._ruled_out(poses, init, gravity)] = -np.inf
        return values

    def _ruled_out(self, poses: np.ndarray, init: np.ndarray | None,
                   gravity: '_Gravity | None') -> np.ndarray:
        """(P,) mask of the (P, 4, 4) poses the prior (restrict mode) or gravity rules out."""
        cfg = self.config
        out = np.zeros(len(poses), dtype=bool)
        if not len(poses):
            return out
        if init is not None and cfg.prior.restricts:
            rot, trans = relative_motion(init[None], poses)
            out |= (rot > cfg.prior.rotation_radius) | (trans > cfg.prior.translation_radius)
        if gravity is not None:
            out |= gravity.tilt_deg(poses) > cfg.gravity.tolerance
            if gravity.height is not None:
                out |= gravity.height_error(poses) > cfg.gravity.height_tolerance
        return out

    def _dense_stage(self, src: PreparedCloud, tgt: PreparedCloud, feats: PairFeatures,
                     seed_src: np.ndarray, seed_tgt: np.ndarray, init: np.ndarray | None,
                     info: dict, clock: '_Clock',
                     gravity: '_Gravity | None' = None) -> tuple[np.ndarray, np.ndarray]:
        """Dense groups around the seeds (``seed_src`` in the matching frame) and their SVDs."""
        cfg = self.config
        voxel = cfg.pyramid.voxel_size
        sigma = cfg.sparse.sigma * voxel
        dpairs, _ = matching.topk_candidates(feats.source_dense, feats.target_dense,
                                             cfg.dense.top_k,
                                             max_candidates=cfg.dense.max_candidates)
        if init is not None and cfg.prior.restricts:
            keep = self._consistent_with_prior(src.dense[dpairs[:, 0]], tgt.dense[dpairs[:, 1]],
                                               init, src.dense)
            dpairs = dpairs[keep]
        info['num_dense_candidates'] = int(len(dpairs))
        if not len(dpairs):
            # The prior ruled out every dense candidate: no group to grow.
            clock.lap('dense')
            clock.lap('svd')
            return np.zeros((0, 4, 4)), dpairs
        ds, dt = src.dense[dpairs[:, 0]], tgt.dense[dpairs[:, 1]]
        up = None
        if gravity is not None:
            ds, up = gravity.to_matching(ds), -gravity.target_down
        mode = (cfg.sparse.second_order if cfg.dense.second_order == 'sparse'
                else cfg.dense.second_order)
        groups, weights = matching.dense_groups(seed_src, seed_tgt, ds, dt, sigma,
                                                cfg.dense.group_size, mode, cfg.dense.chunk_size,
                                                up=up)
        clock.lap('dense')
        # Each group: its dense members plus the seed itself (weight = the group's best score).
        valid = groups >= 0
        safe = np.where(valid, groups, 0)
        P = np.concatenate([ds[safe], seed_src[:, None]], axis=1)
        Q = np.concatenate([dt[safe], seed_tgt[:, None]], axis=1)
        seed_w = weights.max(axis=1, initial=0.0)[:, None]
        W = np.concatenate([np.where(valid, weights, 0.0), np.maximum(seed_w, 1e-3)], axis=1)
        enough = (valid.sum(axis=1) >= 3)
        hyps = weighted_kabsch(P[enough], Q[enough], W[enough], axis=up) if enough.any() else \
            np.zeros((0, 4, 4))
        if gravity is not None:
            hyps = gravity.from_matching(hyps)
        used = np.unique(groups[valid])
        clock.lap('svd')
        return hyps, dpairs[used]

    def _sparse_hypotheses(self, src, tgt, cs, ct, groups, group_w, gravity=None):
        """One-stage ablation: one hypothesis per key from its refined sparse group.

        ``cs`` is in the matching frame (gravity-aligned when ``gravity`` is given).
        """
        valid = groups >= 0
        enough = valid.sum(axis=1) >= 3
        if not enough.any():
            return np.zeros((0, 4, 4)), np.zeros((0, 2), dtype=np.int64)
        safe = np.where(valid, groups, 0)
        hyps = weighted_kabsch(cs[safe][enough], ct[safe][enough],
                               np.where(valid, group_w, 0.0)[enough],
                               axis=None if gravity is None else -gravity.target_down)
        if gravity is not None:
            hyps = gravity.from_matching(hyps)
            cs = gravity.to_source(cs)
        used = np.unique(groups[valid])
        # Report sparse correspondences at their nearest dense points.
        _, si = src.dense_tree.query(cs[used], k=1)
        _, ti = tgt.dense_tree.query(ct[used], k=1)
        return hyps, np.stack([si, ti], axis=1).astype(np.int64)

    def _same_pose(self, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """Whether relative motions [deg], [m] are below the distinctness thresholds."""
        acc = self.config.acceptance
        voxel = self.config.pyramid.voxel_size
        return (rot < acc.distinct_rotation) & (trans < acc.distinct_translation * voxel)

    def _ambiguity(self, src: PreparedCloud, tgt: PreparedCloud, poses: np.ndarray,
                   free_space: estimation.FreeSpaceTest,
                   gravity: '_Gravity | None' = None, *, stride: int = 0,
                   init: np.ndarray | None = None
                   ) -> tuple[float, tuple[int, np.ndarray] | None,
                              list[tuple[float, np.ndarray]]]:
        """Score of the best credible pose distinct from the winner, as a fraction of the winner's.

        The score is the re-scoring one (``estimation.rescore_metric``) on all dense source
        points. Up to :data:`CREDIBLE_RIVALS` rivals are compared, in the re-scoring order, and
        the best of them counts. Each is refined to convergence first: after the short
        re-scoring refinement a pose can still be on its way to the winner and only look
        distinct.
        Alternatives that violate free space by more than
        ``acceptance.rival_free_space_violation`` (looser than an accepted answer's bound), tilt
        the source against the gravity given or leave the region a restricting prior allows are
        not credible and are passed over.

        :param poses: (R, 4, 4) re-scored poses, best first.
        :param stride: with a stride (that of the re-scoring subset), a rival is refined on every
            ``stride``-th dense point first; one that goes to the winner or out of credibility
            there, or scores under half of the ambiguity threshold (``acceptance.max_ambiguity``,
            or ``max_ambiguity_gravity`` given gravity) of the winner on that
            subset, is settled without the refinement on every point (which costs several
            times more while a pose still slides; a weak rival counts at its subset ratio).
        :param init: the prior; with ``prior.mode`` restrict it rules rivals out.
        :returns: the ratio, ``(index into poses, refined pose)`` of a rival that scores
            higher than the winner (then the ratio is that of the best pose besides it, the
            old winner or another rival, over it) or None, and the credible alternatives of
            the answer (the winner's or the rival's that beat it): ``(ratio, pose)`` each,
            best first, none the same pose as an earlier one.
        """
        # The threshold the verdict will use (given gravity, its own).
        limit = self._ambiguity_limit(gravity)[1]
        if len(poses) < 2:
            return 0.0, None, []
        floor = self._fills_floor(gravity, init)
        score = self._scorer(src, tgt, free_space, floor=floor)
        winner = poses[0]
        best = max(score(winner), 1e-12)
        if stride > 0:
            subset, subset_planes = src.dense[::stride], src.plane_normals[::stride]
            subset_score = self._scorer(src, tgt, free_space, stride, floor=floor)
            quick_best = max(subset_score(winner), 1e-12)
        refined = 0
        examined: list[np.ndarray] = []
        rivals: list[tuple[float, int, np.ndarray]] = []   # every credible one, in order
        for index, pose in enumerate(poses[1:], start=1):
            rot, trans = relative_motion(winner, pose)
            if self._same_pose(rot, trans):
                continue
            if examined:
                # A copy of a rival already examined (the chain and the search often find the
                # same pose) would only repeat its verdict and use up the budget.
                rot, trans = relative_motion(np.stack(examined), pose[None])
                if np.any(self._same_pose(rot, trans)):
                    continue
            if refined == MAX_AMBIGUITY_REFINEMENTS or len(rivals) == CREDIBLE_RIVALS:
                break
            refined += 1
            examined.append(pose)
            iterations = self.config.refinement.max_iterations
            ratio = None
            if stride > 0:
                pose = self._refine(src, tgt, pose, iterations=iterations, points=subset,
                                    point_normals=subset_planes, gravity=gravity)
                if not self._credible_rival(winner, pose, tgt, free_space, gravity, init):
                    continue
                quick = max(subset_score(pose), 0.0) / quick_best
                if quick < 0.5 * limit:
                    ratio = quick  # a weak rival: the full refinement can't save it
            if ratio is None:
                pose = self._refine(src, tgt, pose, iterations=iterations, gravity=gravity)
                if not self._credible_rival(winner, pose, tgt, free_space, gravity, init):
                    continue
                ratio = max(score(pose), 0.0) / best
            rivals.append((float(ratio), index, pose))
        # The best of them (the first of equals).
        top_ratio, top_index, top_pose = max(rivals, key=lambda r: r[0], default=(0.0, 0, None))
        if top_ratio > 1.0:
            # The rival that wins is the answer; its own best rival is the better of the old
            # winner (1 in these units) and the other rivals that did not refine to the same
            # pose as it (two starts can slide to one pose: that is no rival).
            others = [(r, pose) for r, _, pose in rivals if pose is not top_pose
                      and not self._same_pose(*relative_motion(top_pose, pose))]
            ratio = float(max(r for r, _ in [(1.0, winner), *others]) / top_ratio)
            # The pose it beat is an alternative where it is a credible rival of the new answer
            # (as the re-scoring refined it: its own full refinement was not kept).
            beaten = ([(1.0, winner)] if self._credible_rival(top_pose, winner, tgt, free_space,
                                                              gravity, init) else [])
            alternatives = [(r / top_ratio, pose) for r, pose in [*beaten, *others]]
            return ratio, (top_index, top_pose), self._distinct(alternatives)
        return float(top_ratio), None, self._distinct([(r, pose) for r, _, pose in rivals])

    def _distinct(self, alternatives: list[tuple[float, np.ndarray]],
                  answer: np.ndarray | None = None) -> list[tuple[float, np.ndarray]]:
        """``alternatives`` (ratio, (4, 4) pose) best first, without those at the same pose
        (``acceptance.distinct_rotation`` / ``distinct_translation``) as ``answer`` or as a
        better one."""
        kept: list[tuple[float, np.ndarray]] = []
        for ratio, pose in sorted(alternatives, key=lambda a: -a[0]):
            seen = [p for _, p in kept] + ([] if answer is None else [answer])
            if seen and np.any(self._same_pose(*relative_motion(np.stack(seen), pose[None]))):
                continue
            kept.append((float(ratio), pose))
        return kept

    def _ambiguity_limit(self, gravity: '_Gravity | None') -> tuple[str, float]:
        """The ambiguity threshold that applies, by its config name: ``max_ambiguity``, or
        ``max_ambiguity_gravity`` given gravity."""
        name = 'max_ambiguity' if gravity is None else 'max_ambiguity_gravity'
        return name, getattr(self.config.acceptance, name)

    def _credible_rival(self, winner: np.ndarray, pose: np.ndarray, tgt: PreparedCloud,
                        free_space: estimation.FreeSpaceTest, gravity: '_Gravity | None',
                        init: np.ndarray | None) -> bool:
        """Whether a refined rival ``pose`` (4, 4) is a distinct, credible alternative."""
        acc = self.config.acceptance
        rot, trans = relative_motion(winner, pose)
        if self._same_pose(rot, trans):
            return False  # it went to the winner
        if acc.free_space_check:
            violation, _ = free_space.violation(
                pose, tgt.dense, margin=acc.free_space_margin * self.config.pyramid.voxel_size)
            if violation > acc.rival_free_space_violation:
                return False  # it contradicts what the source saw
        # Tilted against the gravity given, or outside what a restricting prior allows.
        return not self._ruled_out(pose[None], init, gravity)[0]

    def _consistent_with_prior(self, p: np.ndarray, q: np.ndarray, init: np.ndarray,
                               cloud: np.ndarray) -> np.ndarray:
        """Mask of correspondences whose target end lies near where the guess puts the source
        end: within the translation radius, plus the rotation radius acting on a lever, plus
        two sparse voxels.

        The lever is the point's distance from the centroid of ``cloud`` (the source level the
        candidates come from), not from the source origin where :meth:`_ruled_out` measures
        the prior's radii: for a camera, whose points lie metres ahead of it, the filter is
        tighter than the radii (a guess turned by
        nearly the full rotation radius keeps only part of its true matches; its own
        refinement and the poses the search finds still reach it). Measured on tuning seeds
        (well-posed LiDAR views from the benchmark's guess), the exact bound, the lever from
        the origin, registered fewer: 48 against 49 of seeds 0-59 from a guess 10 deg and
        0.5 m off, 29 against 31 of seeds 0-39 from 25 deg and 0.8 m; the looser filter lets
        in more wrong candidates than the true ones it adds.
        """
        prior = self.config.prior
        centre = cloud.mean(axis=0)
        lever = np.linalg.norm(p - centre, axis=1)
        slack = (prior.translation_radius + lever * 2 * np.sin(np.radians(prior.rotation_radius)
                                                               / 2)
                 + 2 * self.config.pyramid.voxel_size * 2 ** (self.config.pyramid.num_levels - 1))
        return np.linalg.norm(transform_points(init, p) - q, axis=1) <= slack

    def _refine(self, src: PreparedCloud, tgt: PreparedCloud, T: np.ndarray, *,
                iterations: int, coarse_to_fine: bool = False,
                points: np.ndarray | None = None, point_normals: np.ndarray | None = None,
                schedule: tuple[float, ...] | None = None,
                gravity: '_Gravity | None' = None) -> np.ndarray:
        """Refine one pose ``T`` (4, 4), or a batch (B, 4, 4) each on its own (one call per stage
        for the whole batch saves the per-call cost of many small refinements); ``schedule``:
        gate multipliers run in turn, ``iterations`` each. Returns the shape of ``T``.

        With ``gravity``, a pose that keeps it (tilt within ``gravity.tolerance``) is refined
        about the vertical only, so refinement cannot tilt it away (an unconstrained ICP on a
        camera frame against a sparse map tilts upright hypotheses by 7-50 deg).

        ``points`` (S, 3): the source points refined (default: the dense level), with their
        normals ``point_normals`` (S, 3); without normals, target points on a line (one LiDAR
        ring) keep their own normal instead of taking the source's.
        """
        cfg = self.config.refinement
        voxel = self.config.pyramid.voxel_size
        gate = cfg.max_correspondence_distance * voxel
        if cfg.method == 'none' or (T.ndim == 3 and len(T) == 0):
            return T
        # Coarse to fine: a wider gate first pulls in hypotheses that start tens of centimetres
        # off (an SVD on a few noisy matches, a user's rough initial guess).
        stages = [(2.0 * gate, max(iterations // 3, 1))] if coarse_to_fine else []
        stages.append((gate, iterations))
        if schedule is not None:
            stages = [(factor * gate, iterations) for factor in schedule]
        if cfg.method == 'gicp' and gravity is None:
            # GICP cannot hold a pose upright: given gravity the point-to-plane refinement
            # below does (a turn about the vertical, and the height when one is given). The
            # same points and gates as the point-to-plane refinement.
            moving = src.dense if points is None else points
            poses = []
            for pose in T.reshape(-1, 4, 4):
                for stage_gate, stage_iterations in stages:
                    pose = estimation.gicp(
                        pose, moving, tgt.dense, max_distance=stage_gate,
                        iterations=stage_iterations,
                        neighbor_radius=self.config.features.normal_radius * voxel)
                poses.append(pose)
            return np.stack(poses).reshape(T.shape)
        # Source points against the target's planes. Measured on simulated camera frames against
        # 16-beam maps (0.3 m / 10 deg start): 67 % converge this way, 50 % with the camera's
        # planes, 67 % with both at once, 67 % with GICP.
        moving = src.dense if points is None else points
        moving_normals = src.plane_normals if points is None else point_normals
        lines = tgt.line_directions
        poses = T.astype(np.float64).reshape(-1, 4, 4)
        # (poses, the axis and height their updates keep): upright ones turn about up only.
        groups = [(np.ones(len(poses), dtype=bool), None, None)]
        if gravity is not None:
            upright = gravity.tilt_deg(poses) <= self.config.gravity.tolerance
            groups = [(upright, -gravity.target_down, gravity.height), (~upright, None, None)]
        for group, axis, height in groups:
            if not group.any():
                continue
            refined = poses[group]
            for stage_gate, stage_iterations in stages:
                refined = estimation.point_to_plane_icp(
                    refined, moving, tgt.dense_tree, tgt.dense, tgt.normals,
                    max_distance=stage_gate, iterations=stage_iterations, axis=axis,
                    height=height, moving_normals=moving_normals, fixed_lines=lines)
            poses[group] = refined
        return poses.reshape(T.shape)

    def _fitness(self, src: PreparedCloud, tgt: PreparedCloud, T: np.ndarray, *,
                 points: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
        threshold = self.config.acceptance.inlier_distance * self.config.pyramid.voxel_size
        moving = src.dense if points is None else points
        moved = transform_points(T, moving.astype(np.float64))
        dist, idx = tgt.dense_tree.query(moved, k=1, distance_upper_bound=threshold,
                                         workers=WORKERS)
        inl = np.isfinite(dist)
        return float(inl.mean()), inl, dist, idx

    def _finish(self, src, tgt, T, corr, num_hypotheses, score, info, clock, *, init=None,
                reject: str | None = None, gravity: '_Gravity | None' = None,
                free_space: estimation.FreeSpaceTest, free_tilt: '_FreeTilt | None' = None
                ) -> dict:
        cfg = self.config
        acc = cfg.acceptance
        voxel = cfg.pyramid.voxel_size
        if not np.isfinite(T).all():
            # No check can measure a pose that is not finite: rejected as it is, the identity
            # of the target's own frame reported in its place (this frame is about its origin).
            reject = reject or 'non_finite: the estimate is not finite'
            T = translated(np.eye(4), -tgt.origin)
        fitness, inl, dist, nearest = self._fitness(src, tgt, T)
        if corr is None:
            # No matches of its own (a tracked answer): the dense inliers and their nearest
            # target points.
            corr = np.stack([np.flatnonzero(inl), nearest[inl]], axis=1)
        rmse = float(np.sqrt(np.mean(dist[inl] ** 2))) if inl.any() else float('nan')
        threshold = acc.inlier_distance * voxel
        if len(corr):
            res = np.linalg.norm(transform_points(T, src.dense[corr[:, 0]].astype(np.float64))
                                 - tgt.dense[corr[:, 1]], axis=1)
            inlier_mask = res < threshold
        else:
            inlier_mask = np.zeros(0, dtype=bool)
        eig = normal_degeneracy(src.normals[inl]) if inl.any() else 0.0
        # The same over the map's planes where the inliers land: near 0 only where they all lie
        # on surfaces that leave a direction free (a threshold near the source side's 0.03
        # rejected as many right answers as wrong ones on the tuning seeds; right ones went
        # down to 0.0038, hence acceptance.min_map_normal_eigenvalue's 0.002).
        map_eig = normal_degeneracy(tgt.normals[nearest[inl]]) if inl.any() else 0.0
        violation, on_ray = free_space.violation(T, tgt.dense,
                                                 margin=acc.free_space_margin * voxel)
        info['free_space_violation'] = violation
        info['free_space_samples'] = on_ray
        info['normal_eigenvalue'] = eig
        info['map_normal_eigenvalue'] = map_eig
        info['num_dense_inliers'] = int(inl.sum())
        info['source_points'] = int(src.num_input_points)
        info['target_points'] = int(tgt.num_input_points)
        info['backend'] = src.backend
        tilt = height_error = None
        if gravity is not None and np.isfinite(T).all():
            # The answer is held upright when the clouds alone would tilt it: how far they
            # would (the free refinement's tilt) is what tells a gravity given wrongly.
            tilt = float(gravity.tilt_deg(T))
            info['gravity_tilt_deg'] = tilt
            if free_tilt is not None:
                info['free_tilt_deg'] = free_tilt.deg
                # The clouds turn the answer from the gravity given where the free refinement
                # tilts it and fits better than the answer held upright (or was not compared,
                # within the tolerance). A tie says nothing: at a coarse voxel both fit 1.0
                # while the free refinement drifts.
                if free_tilt.fitness is not None:
                    info['free_fitness'] = free_tilt.fitness
                    info['upright_fitness'] = fitness
                if free_tilt.fitness is None or free_tilt.fitness > fitness:
                    tilt = max(tilt, free_tilt.deg)
            if gravity.height is not None:
                height_error = float(gravity.height_error(T))
                info['height_error'] = height_error
        prior_rot = prior_trans = None
        if init is not None and cfg.prior.restricts and np.isfinite(T).all():
            # How far the answer lies from the guess, whichever check decides (a rejected
            # answer's distance is what tells a user whether the guess or the view failed).
            prior_rot, prior_trans = (float(v) for v in relative_motion(init, T))
            info['prior_rotation_deg'] = prior_rot
            info['prior_translation'] = prior_trans
        ambiguity_name, max_ambiguity = self._ambiguity_limit(gravity)
        reason = 'ok'
        if reject is not None:
            reason = reject
        elif fitness < acc.min_fitness:
            reason = f'low_fitness: {fitness:.3f} < acceptance.min_fitness {acc.min_fitness:g}'
        elif inl.sum() < acc.min_inliers:
            reason = (f'too_few_inliers: {int(inl.sum())} < acceptance.min_inliers '
                      f'{acc.min_inliers}')
        elif eig < acc.min_normal_eigenvalue:
            reason = (f'degenerate: normal eigenvalue {eig:.3f} < '
                      f'acceptance.min_normal_eigenvalue {acc.min_normal_eigenvalue:g} '
                      '(the view constrains some direction poorly)')
        elif map_eig < acc.min_map_normal_eigenvalue:
            reason = (f'degenerate: map normal eigenvalue {map_eig:.4f} < '
                      f'acceptance.min_map_normal_eigenvalue {acc.min_map_normal_eigenvalue:g} '
                      '(the map surfaces under the answer leave a direction free: a slide '
                      'along them fits as well)')
        elif 'ambiguity' in info and max_ambiguity < 1 and info['ambiguity'] >= max_ambiguity:
            reason = (f'ambiguous: a distinct pose scores {info["ambiguity"]:.2f} of the best '
                      f'(acceptance.{ambiguity_name} {max_ambiguity:g})')
        elif info.get('search_confirmed') is False and (acc.confirm_search == 'always'
                                                        or not self._level(tgt)):
            reason = ('unconfirmed: the best pose comes from the correlative search alone, whose '
                      'up direction no gravity_source measured and no feature hypothesis '
                      'supports')
        elif acc.free_space_check and violation > acc.max_free_space_violation:
            reason = (f'free_space_violation: {violation:.3f} of the target points seen by the '
                      'source lie in front of observed surfaces '
                      f'(acceptance.max_free_space_violation {acc.max_free_space_violation:g})')
        elif tilt is not None and tilt > cfg.gravity.tolerance:
            reason = (f'gravity: the clouds tilt the answer {tilt:.1f} deg away from the gravity '
                      f'given (gravity.tolerance {cfg.gravity.tolerance:g}; the gravity given '
                      'may be off)')
        elif height_error is not None and height_error > cfg.gravity.height_tolerance:
            reason = (f'height: the answer puts the source origin {height_error:.2f} m from the '
                      f'source_height given (gravity.height_tolerance '
                      f'{cfg.gravity.height_tolerance:g})')
        elif prior_rot is not None and (prior_trans > cfg.prior.translation_radius
                                        or prior_rot > cfg.prior.rotation_radius):
            prior = cfg.prior
            reason = (f'far_from_prior: {prior_trans:.2f} m / {prior_rot:.1f} deg from the '
                      f'initial guess (prior.translation_radius {prior.translation_radius:g} '
                      f'm / rotation_radius {prior.rotation_radius:g} deg)')
        clock.lap('acceptance')
        if reason != 'ok':
            LOG.debug('registration rejected: %s', reason)
        return dict(T_target_source=T, fitness=fitness, inlier_rmse=rmse,
                    correspondence_set=corr.astype(np.int64), source_points=src.dense,
                    target_points=tgt.dense, inlier_mask=inlier_mask,
                    num_hypotheses=int(num_hypotheses), score=float(score),
                    accepted=reason == 'ok', reason=reason, info=info)

    def can_use(self, cloud: PreparedCloud) -> bool:
        """Whether ``cloud`` was prepared with this registrar's voxel, backend and other
        preparation settings, so that :meth:`register` takes it as it is."""
        if not isinstance(cloud, PreparedCloud):
            return False   # an array (or anything else) is no prepared cloud
        try:
            self._check_prepared(cloud, 'cloud')
        except InputError:
            return False
        return True

    def _check_prepared(self, cloud: PreparedCloud, name: str) -> None:
        if abs(cloud.voxel_size - self.config.pyramid.voxel_size) > 1e-12 or \
                cloud.backend != self._extractor.name:
            raise InputError(f'{name} was prepared with voxel_size {cloud.voxel_size:g} and '
                             f'features {cloud.backend!r}, but this registrar uses '
                             f'{self.config.pyramid.voxel_size:g} and '
                             f'{self._extractor.name!r}; prepare it again')
        if cloud.settings is not None:
            ours = self._preparation()
            differ = [f'{k} {cloud.settings.get(k)!r} (this registrar: {ours[k]!r})'
                      for k in ours if cloud.settings.get(k) != ours[k]]
            if differ:
                raise InputError(f'{name} was prepared with other settings: '
                                 f'{"; ".join(differ)}; prepare it again')


def _read_only(array: np.ndarray) -> np.ndarray:
    """``array`` itself, made read-only (a cached array of a prepared cloud serves every later
    registration: an in-place edit raises instead of changing their answers)."""
    array.flags.writeable = False
    return array


def _vector3(value: object, name: str, kind: str = 'a finite 3-vector') -> np.ndarray:
    """A finite (3,) float64 vector, or :class:`InputError` saying ``name`` must be ``kind``."""
    try:
        v = np.asarray(value)
        # not text, booleans or objects (a list that mixes True with numbers reads as ints)
        numeric = v.dtype.kind in 'iuf' and not holds_bool(value)
        v = v.astype(np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f'{name} must be {kind}, got {value!r}') from exc
    if not numeric:
        raise InputError(f'{name} must be {kind} of numbers, got {value!r}')
    if v.shape != (3,) or not np.isfinite(v).all():
        raise InputError(f'{name} must be {kind}, got {v.tolist()}')
    return v


#: Settings that do not change what a prepared cloud holds: the source's range gate, the device.
_NOT_PREPARATION = frozenset({'pyramid.min_range', 'pyramid.max_range', 'features.device'})


def _preparation(config: RegistrarConfig) -> dict[str, Any]:
    """The ``pyramid.*`` and ``features.*`` settings a prepared cloud depends on, the
    ``estimation.plane_*`` ones of its largest planes, the ``seed`` of its point caps' subsets
    and, with the learned backend, ``gravity.target_down`` (the up a map is levelled with)."""
    out = {}
    for section in ('pyramid', 'features'):
        part = getattr(config, section)
        for name in part.__dataclass_fields__:
            key = f'{section}.{name}'
            if key not in _NOT_PREPARATION:
                out[key] = getattr(part, name)
    for name in ('plane_count', 'plane_distance'):
        out[f'estimation.{name}'] = getattr(config.estimation, name)
    # The seed draws the subsets of the point caps: another seed prepares other points.
    out['seed'] = config.seed
    if config.features.backend == 'learned':
        # A gravity-levelled checkpoint levels a map with the opposite of this direction.
        out['gravity.target_down'] = config.gravity.target_down
    return out


def _in_target_frame(fields: dict, offset: np.ndarray) -> dict:
    """A result's fields from the target's local frame (origin ``offset``, (3,) float64)
    back to its own: the pose translated and the target points, then float64, moved."""
    if not offset.any():
        return fields
    moved = {**fields, 'T_target_source': translated(fields['T_target_source'], offset),
             'target_points': np.asarray(fields['target_points'], dtype=np.float64) + offset}
    if 'alternatives' in fields:
        moved['alternatives'] = np.array([translated(T, offset)
                                          for T in fields['alternatives']]).reshape(-1, 4, 4)
    return moved


def _too_few_advice(points: np.ndarray, gated: str, voxel: float) -> str:
    """What to do about a cloud with too few points for its pyramid: the advice that can help
    (a smaller voxel cannot, for fewer than MIN_DENSE_POINTS points or points that coincide,
    or below the smallest voxel allowed)."""
    if len(points) < MIN_DENSE_POINTS:
        return ('check pyramid.min_range / max_range' if gated else
                f'a registration needs at least {MIN_DENSE_POINTS} points')
    # Over an even subset of a large cloud (a sort of millions of rows for a message).
    distinct = len(np.unique(points[::max(1, len(points) // 100_000)], axis=0))
    if distinct == 1:
        return 'its points all coincide'
    if distinct < MIN_DENSE_POINTS:
        return (f'only {distinct} of its points are distinct; a registration needs at least '
                f'{MIN_DENSE_POINTS}')
    extent = float(np.ptp(points, axis=0).max())
    if voxel / 2 < MIN_VOXEL_SIZE:
        return f'the cloud is only {extent:.3g} m across (scale it up, in metres)'
    return 'a smaller pyramid.voxel_size may help'


#: Two ups of a cloud's descriptors are the same within this angle [rad] (rounding only).
SAME_UP_RAD = 1e-6


def _same_up(a: tuple[float, ...] | None, b: tuple[float, ...] | None) -> bool:
    """Whether two descriptor ups (unit 3-tuples, or None: not levelled) are the same."""
    if a is None or b is None:
        return a is b
    return float(np.dot(a, b)) >= math.cos(SAME_UP_RAD)


def _up_gap(a: tuple[float, ...] | None, b: tuple[float, ...] | None) -> str:
    """How far apart two descriptor ups are, in words."""
    if a is None or b is None:
        return 'one of them not levelled'
    angle = math.degrees(math.acos(min(1.0, max(-1.0, float(np.dot(a, b))))))
    return f'{angle:.3g} deg apart'


def _up_text(up: tuple[float, ...] | None) -> str:
    return 'none' if up is None else '[' + ', '.join(f'{v:.3g}' for v in up) + ']'


def _check_features(backend: str, *arrays: np.ndarray) -> None:
    """Descriptors must be finite: matching ranks similarities, and NaN would rank first."""
    for a in arrays:
        if not np.isfinite(a).all():
            raise RegistrationError(f'the {backend!r} feature backend produced non-finite '
                                    'descriptors; the registration cannot run (a learned '
                                    'checkpoint that diverged, or a cloud outside its range?)')


#: Gate multipliers of the refinement of an initial guess during re-scoring (the last one is the
#: usual gate): a guess 0.5 m off needs the first gate near that.
GUESS_SCHEDULE = (4.0, 2.0, 1.0)

#: Unit vectors of the ``gravity.target_down`` choices.
_AXES = {name: np.eye(3)[i] * (1.0 if sign == '+' else -1.0)
         for i, axis in enumerate('xyz') for sign in '+-' for name in (sign + axis,)}


@dataclass(frozen=True)
class _FreeTilt:
    """What the answer refined without gravity says of the gravity given: its tilt from it
    [deg] and, where the answer was held upright against a tilt past ``gravity.tolerance``,
    the free refinement's fitness (the answer's own is computed with its other checks)."""

    deg: float
    fitness: float | None = None


@dataclass(frozen=True)
class _Gravity:
    """Gravity in both frames and the matching frame: the source turned so that they agree."""

    source_down: np.ndarray
    target_down: np.ndarray
    align: np.ndarray  # (3, 3): source frame -> matching frame
    height: float | None = None  # of the source origin along the target's up [m]

    def to_matching(self, points: np.ndarray) -> np.ndarray:
        return (points @ self.align.T).astype(points.dtype)

    def to_source(self, points: np.ndarray) -> np.ndarray:
        return (points @ self.align).astype(points.dtype)

    def from_matching(self, T: np.ndarray) -> np.ndarray:
        """Transforms of the matching frame (H, 4, 4) as transforms of the source frame."""
        out = T.copy()
        out[..., :3, :3] = T[..., :3, :3] @ self.align
        return out

    def tilt_deg(self, T: np.ndarray) -> np.ndarray:
        """Angle [deg] between the source's gravity mapped by T (..., 4, 4) and the target's."""
        mapped = T[..., :3, :3] @ self.source_down
        return np.degrees(np.arccos(np.clip(mapped @ self.target_down, -1.0, 1.0)))

    def height_error(self, T: np.ndarray) -> np.ndarray:
        """|height of the source origin under T (..., 4, 4) - the height given| [m]."""
        return np.abs(-(T[..., :3, 3] @ self.target_down) - self.height)


def _timed(timings: dict[str, float], stage: str, function, *args, **kwargs):
    """``function(*args, **kwargs)``, its wall time [ms] added to ``timings[stage]``: for a
    stage that runs beside another one (the two then overlap in time)."""
    start = time.perf_counter()
    try:
        return function(*args, **kwargs)
    finally:
        timings[stage] = timings.get(stage, 0.0) + (time.perf_counter() - start) * 1e3


class _Clock:
    """Accumulates stage wall times [ms] into a dict."""

    def __init__(self, timings: dict[str, float]) -> None:
        self.timings = timings
        self.last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + (now - self.last) * 1e3
        self.last = now


def register(source: np.ndarray, target: np.ndarray, *, config: RegistrarConfig | None = None,
             init_T_target_source: np.ndarray | None = None,
             gravity_source: np.ndarray | None = None,
             source_height: float | None = None) -> RegistrationResult:
    """One-call registration: ``Registrar(config).register(source, target, ...)``."""
    return Registrar(config).register(source, target, init_T_target_source=init_T_target_source,
                                      gravity_source=gravity_source, source_height=source_height)
