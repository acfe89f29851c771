"""Configuration tree of the registration core.

The configuration is a tree of frozen dataclasses, one per concern. Every leaf is a value a ROS
parameter can hold (bool, int, float, str). Each field carries its meaning, unit and range in its
metadata; that text feeds the YAML file, the ROS parameter descriptors and the CLI help.

Lengths marked ``[voxels]`` are multiples of :attr:`PyramidConfig.voxel_size`, so one set of
defaults works for a 5 cm indoor voxel and a 50 cm outdoor voxel alike.

The same tree loads from a plain nested mapping, from dotted keys (``sparse.top_k=1``) and from a
ROS 2 parameter file (``<node>: {ros__parameters: {...}}``), where the ``ros`` section belongs to
the node and is skipped here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import functools
import math
import numbers
import re
import sys
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from .errors import ConfigError

#: Top-level key of a parameter file that holds the node's own settings (not the core's).
ROS_SECTION = 'ros'
#: Core leaves whose default in the node differs from the library's. A node registers a stream
#: of frames, each from its own last answers: tracking refines that prior alone and runs the
#: chain only when the answer fails a check (3.1 and 4.1 against 1.5 frames per second under
#: restrict in back-to-back node benchmarks; the same registration rate on the benchmark's
#: guesses, README Tracking). Without a prior (the first frame, after ~/reset) the chain runs
#: globally either way. A ROS 2 parameter file's values are the node's, measured against
#: these (:func:`is_ros_parameter_file`).
NODE_CORE_DEFAULTS: Mapping[str, Any] = {'prior.mode': 'track'}


def param(default: Any, doc: str, *, unit: str = '', low: float | None = None,
          high: float | None = None, choices: tuple[str, ...] | None = None,
          pattern: str | None = None) -> Any:
    """Declare a config leaf with its documentation, unit and valid range (inclusive); a
    string leaf may give the regular expression its whole value must match (``pattern``)."""
    return field(default=default, metadata={
        'doc': doc, 'unit': unit, 'low': low, 'high': high, 'choices': choices,
        'pattern': pattern})


#: The smallest ``pyramid.voxel_size`` [m].
MIN_VOXEL_SIZE = 1e-4


@dataclass(frozen=True)
class PyramidConfig:
    """Voxel pyramid built from each input cloud (grid subsampling to voxel barycentres)."""

    voxel_size: float = param(
        0.05, 'Voxel size of the dense level; all [voxels] lengths scale with it.', unit='m',
        low=MIN_VOXEL_SIZE, high=100.0)
    num_levels: int = param(
        3, 'Pyramid levels; level l has voxel voxel_size * 2^l, the last one is the sparse '
        'level.', low=2, high=6)
    max_dense_points: int = param(
        8000, 'Cap on dense-level points per cloud (random subset beyond it).', low=100,
        high=1_000_000)
    max_middle_points: int = param(
        20000, 'Cap on the points of each level between the dense and the sparse one (random '
        'subset beyond it); descriptors are computed there, so this bounds their time and '
        'memory on large maps.', low=100, high=1_000_000)
    max_sparse_points: int = param(
        800, 'Cap on sparse-level points per cloud (farthest point sampling beyond it, from a '
        'random pool of 20 times the cap where the level holds more).',
        low=16, high=20_000)
    min_range: float = param(
        0.0, 'Source points closer than this to the source origin are dropped (0 = off).',
        unit='m', low=0.0)
    max_range: float = param(
        0.0, 'Source points farther than this from the source origin are dropped (0 = off).',
        unit='m', low=0.0)


@dataclass(frozen=True)
class FeatureConfig:
    """Local descriptors computed on the dense level and pooled onto the sparse level."""

    backend: str = param(
        'fpfh', 'Feature extractor: fpfh (sign-invariant FPFH on radius normals) or learned '
        '(the Cross-PCR network; needs torch and a checkpoint).', choices=('fpfh', 'learned'))
    checkpoint: str = param(
        '', 'Checkpoint of the learned backend; empty = the one shipped in the package.')
    scale_to_checkpoint: bool = param(
        True, 'Learned backend: where pyramid.voxel_size differs from the voxel the checkpoint '
        'was trained at, the network sees both clouds scaled by the ratio of the two (an '
        'outdoor map at 0.25 m through a checkpoint of 0.05 m rooms: one fifth; every other '
        'stage stays in metres); false = a ConfigError instead.')
    normal_radius: float = param(
        6.0, 'Radius of the normal estimation neighbourhood.', unit='voxels', low=1.0,
        high=100.0)
    line_linearity: float = param(
        0.0, 'Dense points whose normal neighbourhood is a line at least this much '
        '(1 - lambda_mid / lambda_max; one ring of a spinning LiDAR on a floor, whose normal '
        'PCA cannot tell) take the plane of the matched source point, turned across the line, in '
        'the refinement and the re-scoring, where the two normals differ by under 45 deg '
        '(0 = off, the default: every point keeps its own normal; 0.8 is the value measured).',
        low=0.0, high=1.0)
    feature_radius: float = param(
        16.0, 'Radius of the descriptor support.', unit='voxels', low=1.0, high=200.0)
    context_radius: float = param(
        0.0, 'Radius of a second, wider descriptor computed one level coarser and concatenated '
        '(0 = off).', unit='voxels', low=0.0, high=400.0)
    level: int = param(
        1, 'Pyramid level the descriptors are computed on (coarser levels look alike across '
        'sensors of different density); dense and sparse points take the nearest one.',
        low=0, high=5)
    max_neighbors: int = param(
        300, 'Neighbour cap for normals and descriptors.', low=8, high=5000)
    device: str = param(
        'auto', 'Torch device for learned backends: auto, cpu, cuda, cuda:N.',
        pattern=r'auto|cpu(:0)?|cuda(:[0-9]+)?')


@dataclass(frozen=True)
class SparseMatchingConfig:
    """Loose generation (one-to-many) then strict selection on the sparse level."""

    top_k: int = param(
        3, 'Candidates per source sparse point by feature similarity (1 = one-to-one '
        'ablation).', low=1, high=32)
    mutual: bool = param(
        False, 'Also keep the target-to-source top-k candidates (symmetric generation).')
    sigma: float = param(
        2.0, 'Consistency threshold sigma_d on pairwise length differences (TRIM).',
        unit='voxels', low=0.1, high=100.0)
    spectral: bool = param(
        True, 'Pick key correspondences by spectral matching; off = the keys chosen by '
        'feature similarity instead (an ablation; the strict selection around them still '
        'runs, see sparse.second_order).')
    num_keys: int = param(
        200, 'Number of key correspondences kept by spectral matching.', low=1, high=2000)
    nms_radius: float = param(
        2.0, 'Spatial non-maximum suppression radius among key correspondences.',
        unit='voxels', low=0.0, high=100.0)
    power_iterations: int = param(
        15, 'Power-iteration steps for the leading eigenvector.', low=1, high=200)
    second_order: str = param(
        'hadamard', 'Second-order consistency: hadamard (S_s * ((S_k * W_k) S_s)), product '
        '(the paper-literal S_s * (S_k W_k S_s)), off.', choices=('hadamard', 'product', 'off'))
    k_filter: int = param(
        20, 'Refined correspondences kept per key correspondence.', low=1, high=500)
    max_candidates: int = param(
        4000, 'Cap on candidate sparse correspondences (highest similarity kept); the '
        'consistency matrices are its square (the spectral step peaks at 0.25 GB at 4000 and '
        '1.5 GB at 10000, up to twice that given gravity and with candidates over 20 m from '
        "the cloud's centre).", low=16, high=10_000)


@dataclass(frozen=True)
class DenseMatchingConfig:
    """Prior-guided global dense matching (grows one dense group per refined sparse match)."""

    enabled: bool = param(
        True, 'Run the dense stage; off = one-stage (sparse only) ablation.')
    top_k: int = param(
        3, 'Candidates per source dense point by feature similarity.', low=1, high=32)
    group_size: int = param(
        40, 'Dense correspondences kept per refined sparse correspondence.', low=3, high=1000)
    second_order: str = param(
        'sparse', 'Sparse-to-dense consistency that ranks the group members: sparse (the mode '
        'of sparse.second_order), hadamard, product, off. Pinning it lets an ablation switch '
        'the sparse strict selection alone.', choices=('sparse', 'hadamard', 'product', 'off'))
    max_candidates: int = param(
        20000, 'Cap on candidate dense correspondences (highest similarity kept).', low=100,
        high=1_000_000)
    max_groups: int = param(
        400, 'Cap on refined sparse correspondences that seed a group (hypotheses).', low=1,
        high=10_000)
    chunk_size: int = param(
        4096, 'Columns of the sparse-to-dense consistency matrix processed at once (memory '
        'against speed; the groups do not depend on it: their sums are exact, and every block '
        "takes the whole set's precision).", low=64, high=1_000_000)


@dataclass(frozen=True)
class EstimationConfig:
    """Per-group weighted SVD and hypothesis selection."""

    tau: float = param(
        2.0, 'Truncation distance tau_0 of the chamfer-like hypothesis score.', unit='voxels',
        low=0.1, high=100.0)
    rescore_top: int = param(
        10, "Best hypotheses refined and re-scored on the dense level (0 = the paper's sparse "
        'count alone).', low=0, high=100)
    rescore_points: int = param(
        2000, 'Dense source points (an even subset) used while re-scoring; the final '
        'refinement and the acceptance checks use all of them.', low=100, high=1_000_000)
    rescore_metric: str = param(
        'surface', 'Score of the re-scored poses: surface (share of source points on a target '
        'surface: a target point within surface_radius, point-to-plane distance under '
        'surface_distance, normals within surface_angle; minus free_space_weight times the '
        'free-space violation) or points (share of source points within '
        'acceptance.inlier_distance of a target point).', choices=('surface', 'points'))
    surface_radius: float = param(
        6.0, 'Search radius for the target surface point of a source point (spans the rings of '
        'a sparse LiDAR map).', unit='voxels', low=0.5, high=100.0)
    surface_distance: float = param(
        1.0, 'Largest point-to-plane distance that counts as on the surface.', unit='voxels',
        low=0.05, high=100.0)
    surface_angle: float = param(
        30.0, 'Largest angle between the source and target normals that counts as the same '
        'surface (sign-free).', unit='deg', low=1.0, high=90.0)
    free_space_weight: float = param(
        5.0, 'Weight of the free-space violation subtracted from the surface score (0 = off; '
        'the violation needs acceptance.free_space_check, a single-viewpoint source).',
        low=0.0, high=100.0)
    plane_weight: float = param(
        0.3, "Weight in the surface score of the source points on its plane_count largest "
        "planes (a room's floor and walls fit a symmetric room's wrong poses as well as the "
        'truth; what stands off them tells the poses apart). 1 = every point alike.',
        low=0.0, high=1.0)
    plane_count: int = param(
        3, 'Largest planes of the source that plane_weight applies to (each must hold a tenth '
        'of its dense points).', low=0, high=20)
    plane_distance: float = param(
        0.8, 'Thickness (half-width) of those planes.', unit='voxels', low=0.05, high=100.0)
    fill_floor: bool = param(
        True, "Where the source's up is unknown (no gravity given, no restricting prior), the "
        "surface score counts a level map's floor as filled over the map's footprint "
        '(pointcloud.floor_gaps): a 16-beam map holds a floor in a few arcs 2-6 m from its '
        'scan positions, which a camera at the truth sees and a wrong pose with the floor on '
        'a wall does not need. The filled points count for the surface score only (the '
        're-scoring and the ambiguity check), not for the refinement, the free-space test or '
        'the acceptance fitness; a map not level along gravity.target_down (its up further '
        'than 10 deg from its dominant axes) or without a floor band is not filled. Given an '
        'up, every pose keeps its floor on the floor, and the filling would only bring the '
        'scores of the right pose and its rivals closer.')
    fill_close: float = param(
        12.0, "Closing radius of the map's footprint for fill_floor (gaps up to twice it "
        'between its points are closed; holes it encloses are filled whatever their size).',
        unit='voxels', low=0.0, high=1000.0)


@dataclass(frozen=True)
class SearchConfig:
    """Exhaustive search over turns about up and translations (grid correlation, no features).

    Up is the gravity given, else the one the best re-scored hypothesis implies for the source.
    The best distinct poses join the re-scored hypotheses: they find what sparse feature matches
    miss, and they show the ambiguity check the alternatives of a symmetric room.
    """

    enabled: bool = param(
        True, 'Run the search (needs estimation.rescore_top > 0; skipped under prior.mode '
        'restrict, which rules out the far poses it would add).')
    yaw_steps: int = param(
        72, 'Turns about up tried, evenly over 360 degrees.', low=4, high=720)
    cell: float = param(4.0, 'Grid cell.', unit='voxels', low=1.0, high=100.0)
    candidates: int = param(
        10, 'Distinct best poses of the search that are refined and re-scored.', low=1,
        high=100)
    distinct_translation: float = param(
        6.0, 'Poses of the search further apart than this translation (or than '
        'acceptance.distinct_rotation) are distinct candidates.', unit='voxels', low=0.0)
    max_cells: int = param(
        500_000, 'Cap on the cells of the search grid (the target bounding box plus the '
        'source extent); the cell grows beyond it. Each thread of the block pool holds a grid '
        'of its own while the turns run side by side (about 24 bytes per cell).',
        low=10_000, high=200_000_000)
    normal_channels: bool = param(
        False, 'Correlate horizontal surfaces and the two wall directions of the target '
        'separately: a source point scores only near target surfaces of its own orientation '
        '(ranks the truth higher in the search, but did not raise the registered share on the '
        'tuning views; off by default).')
    source_axes: bool = param(
        True, 'Without gravity, also search about each dominant axis of the source normals '
        '(both signs: the floor, ceiling and wall directions of a room), not only about the up '
        'the best hypothesis implies (a wrong hypothesis can imply an up turned by 90 or 180 '
        'degrees).')
    target_up: str = param(
        'auto', 'Without gravity, the target direction the search and turns go about: '
        'gravity (the up of gravity.target_down) or auto (that up when it is within '
        '10 degrees of a dominant axis of the target normals, as in a map with its '
        'floor level; else the most populated dominant axis: a map built in a tilted camera '
        'frame, as 3DMatch fragments are).', choices=('auto', 'gravity'))
    axis_yaw_steps: int = param(
        24, 'Turns about up tried per extra axis of source_axes.', low=4, high=720)
    axis_candidates: int = param(
        3, 'Distinct best poses per extra axis of source_axes that are refined and re-scored.',
        low=1, high=100)
    turns: int = param(
        4, 'Symmetric alternatives of the best pose: it is also turned about the target up by '
        'every multiple of 360 / turns degrees (4: the 90, 180 and 270 degree turns of a '
        'right-angled room), and the best translations at each of those turns are refined and '
        're-scored; 1 or less: off.', low=0, high=36)
    turn_candidates: int = param(
        2, 'Distinct best translations kept per turn of turns.', low=1, high=20)


@dataclass(frozen=True)
class RefinementConfig:
    """Final local refinement, robust to density differences."""

    method: str = param(
        'point_to_plane', "Refinement: point_to_plane (onto the target's planes), gicp "
        '(Open3D; where a pose must stay upright given gravity, point_to_plane about the '
        'vertical refines it instead), none.', choices=('point_to_plane', 'gicp', 'none'))
    max_iterations: int = param(30, 'ICP iterations.', low=1, high=500)
    max_correspondence_distance: float = param(
        3.0, 'ICP correspondence gate.', unit='voxels', low=0.1, high=100.0)


@dataclass(frozen=True)
class AcceptanceConfig:
    """Self-check of the final answer; a rejected result says why."""

    inlier_distance: float = param(
        2.0, 'Distance under which a dense source point counts as an inlier for fitness.',
        unit='voxels', low=0.1, high=100.0)
    min_fitness: float = param(
        0.3, 'Minimum fraction of dense source points within inlier_distance of the target.',
        low=0.0, high=1.0)
    min_inliers: int = param(30, 'Minimum number of inlier dense source points.', low=0)
    min_normal_eigenvalue: float = param(
        0.03, 'Minimum smallest eigenvalue of mean(n n^T) over inlier normals; below it the '
        'view is degenerate (a wall, a floor-wall corner).', low=0.0, high=0.34)
    min_map_normal_eigenvalue: float = param(
        0.002, 'Minimum smallest eigenvalue of mean(n n^T) over the target normals where the '
        'inliers land: below it they lie on surfaces that leave a direction free (a small '
        'cloud on one wall of the map slides along it), and the answer is degenerate. Right '
        'answers on tuning views went down to 0.0038, so this rejects only near-free slides.',
        low=0.0, high=0.34)
    max_ambiguity: float = param(
        0.75, 'Reject when a distinct hypothesis scores at least this fraction of the best '
        '(1 = never reject as ambiguous).', low=0.01, high=1.0)
    max_ambiguity_gravity: float = param(
        0.8, 'max_ambiguity when a gravity_source is given: the rivals are then only turns about '
        'the vertical and translations, and a close second is less often the truth in disguise.',
        low=0.01, high=1.0)
    confirm_search: str = param(
        'tilted', 'Without gravity, when a pose only the correlative search found must have a '
        'chain pose at the same place to be accepted (else it is rejected as unconfirmed): '
        'always; or only where the target is not level along gravity.target_down (tilted), '
        'so that the search turned about an axis guessed from the map. In a level map the '
        'search tries the source up of the best hypothesis and of each dominant source axis, '
        'and its answer must beat all of them as any answer must (max_ambiguity).',
        choices=('always', 'tilted'))
    free_space_check: bool = param(
        True, 'The source is one scan from its frame origin (a depth frame, one LiDAR sweep): '
        'reject poses that put target points on observed rays in front of observed surfaces.')
    max_free_space_violation: float = param(
        0.05, 'Largest accepted fraction of such target points.', low=0.0, high=1.0)
    rival_free_space_violation: float = param(
        0.1, 'Largest free-space violation of a rival that the ambiguity check still counts '
        'as credible: looser than max_free_space_violation, as a rival refined on the '
        're-scoring subset and held to a gravity a degree off can violate more than it would '
        'at its best.', low=0.0, high=1.0)
    free_space_margin: float = param(
        3.0, 'Depth tolerance in front of an observed surface for the free-space check.',
        unit='voxels', low=0.0, high=100.0)
    distinct_rotation: float = param(
        10.0, 'Hypotheses further apart than this rotation are distinct.', unit='deg',
        low=0.01, high=180.0)
    distinct_translation: float = param(
        6.0, 'Hypotheses further apart than this translation are distinct.', unit='voxels',
        low=0.01)


@dataclass(frozen=True)
class PriorConfig:
    """How an initial guess ``init_T_target_source`` is used when one is given."""

    mode: str = param(
        'seed', 'seed: add the guess (refined) as a hypothesis; restrict: also keep only '
        'candidates consistent with the guess and reject answers far from it; track: as '
        'restrict, but first refine the guess alone (no descriptors, no matching) and return '
        'that answer when it passes every acceptance check (no ambiguity check: it has no '
        'rivals), else run the chain as restrict (a robot tracking its pose frame to frame).',
        choices=('seed', 'restrict', 'track'))
    translation_radius: float = param(
        1.0, 'restrict and track: accepted deviation of the answer from the guess.', unit='m',
        low=0.0)
    rotation_radius: float = param(
        30.0, 'restrict and track: accepted rotation of the answer away from the guess.',
        unit='deg', low=0.0, high=180.0)

    @property
    def restricts(self) -> bool:
        """Whether a guess rules out candidates and answers beyond the radii (restrict and
        track)."""
        return self.mode in ('restrict', 'track')


@dataclass(frozen=True)
class GravityConfig:
    """How a gravity direction of the source (``gravity_source``, e.g. from an IMU) is used."""

    target_down: str = param(
        '-z', 'Direction of gravity in the target frame (REP 103 maps: -z).',
        choices=('-z', '+z', '-y', '+y', '-x', '+x'))
    tolerance: float = param(
        5.0, 'Largest accepted angle between the gravity given, mapped by the answer, and the '
        "target's (the IMU's error plus the refinement's freedom); it also bounds how far the "
        "answer refined without gravity turns from the gravity given (info free_tilt_deg): "
        "beyond it, where that answer fits better than the one held upright (a tie is no "
        "evidence), the answer is rejected as gravity.", unit='deg', low=0.1, high=90.0)
    height_tolerance: float = param(
        0.1, 'With a source_height (a camera at a known height on a ground robot): largest '
        "accepted difference between it and the answer's height of the source origin along "
        "the target's up; poses further off are ruled out and the refinement keeps the height "
        'given.', unit='m', low=0.0)
    check_sign: bool = param(
        False, 'A global registration given gravity that passes every check is run again with '
        'the gravity negated; when that answer passes them too and fits the clouds better, the '
        'first is rejected as gravity (the gravity given may point up: an accelerometer reads '
        'up at rest). Costs a second registration per accepted global answer; a guess or a '
        'tracked answer skips it.')


@dataclass(frozen=True)
class RegistrarConfig:
    """Root of the configuration tree."""

    pyramid: PyramidConfig = field(default_factory=PyramidConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    sparse: SparseMatchingConfig = field(default_factory=SparseMatchingConfig)
    dense: DenseMatchingConfig = field(default_factory=DenseMatchingConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    refinement: RefinementConfig = field(default_factory=RefinementConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    gravity: GravityConfig = field(default_factory=GravityConfig)
    seed: int = param(0, 'Seed of every random choice (the subsets of the point caps, drawn '
                      'when a cloud is prepared: a cloud prepared with another seed is '
                      'refused). At most 2^63 - 1, what a ROS integer parameter and a YAML '
                      'file hold.', low=0, high=2 ** 63 - 1)

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> 'RegistrarConfig':
        """Build from a nested mapping; missing keys keep their defaults.

        :raises ConfigError: on an unknown key or a bad value, naming its dotted path.
        """
        config = _build(cls, data or {}, '')
        pyramid = config.pyramid
        if 0 < pyramid.max_range <= pyramid.min_range:
            raise ConfigError(f'pyramid.max_range ({pyramid.max_range:g} m) must exceed '
                              f'pyramid.min_range ({pyramid.min_range:g} m), or be 0 (off): '
                              'no source point would be left')
        features = config.features
        if features.backend == 'fpfh' and features.level > pyramid.num_levels - 1:
            raise ConfigError(f'features.level ({features.level}) must be at most '
                              f'pyramid.num_levels - 1 ({pyramid.num_levels - 1}, the sparse '
                              'level)')
        if features.backend == 'fpfh' and features.context_radius > 0 \
                and features.level >= pyramid.num_levels - 1:
            raise ConfigError(f'features.context_radius needs a level coarser than '
                              f'features.level ({features.level}); the last of the '
                              f'{pyramid.num_levels} pyramid levels is the sparse one: lower '
                              'features.level or add a pyramid level')
        return config

    @classmethod
    def from_flat(cls, flat: Mapping[str, Any]) -> 'RegistrarConfig':
        """Build from dotted keys, e.g. ``{'sparse.top_k': 1}``."""
        return cls.from_dict(_unflatten(flat))

    @classmethod
    def from_yaml(cls, path: str | Path) -> 'RegistrarConfig':
        """Load a plain nested YAML file or a ROS 2 parameter file.

        In a ROS 2 parameter file the ``ros__parameters`` of the node's own section (``node:``
        or ``namespace: node:``) and of the wildcard sections that name it (``/**``,
        ``/**/registrar``; not ``/*/registrar`` for a node without a namespace) are read in
        file order, a later section overriding an earlier one, as a node given the file
        applies them; the ``ros`` section (the node's own settings) is skipped, and a file
        with the sections of two different nodes is refused.
        """
        return cls.from_dict(load_yaml_tree(path))

    def replace(self, **overrides: Any) -> 'RegistrarConfig':
        """Copy with dotted-key overrides, e.g. ``replace(**{'sparse.top_k': 1})``."""
        tree = self.to_dict()
        for key, value in _unflatten(overrides).items():
            _merge(tree, {key: value})
        return RegistrarConfig.from_dict(tree)

    # -- export -------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Nested plain-dict form (round-trips through :meth:`from_dict`)."""
        return dataclasses.asdict(self)

    def flat(self) -> dict[str, Any]:
        """Dotted-key form, e.g. ``{'pyramid.voxel_size': 0.05, ...}``."""
        return dict(_flatten(self.to_dict(), ''))


@dataclass(frozen=True)
class LeafSpec:
    """Description of one config leaf (used for ROS parameter descriptors and CLI help)."""

    key: str
    default: Any
    type: type
    doc: str
    unit: str
    low: float | None
    high: float | None
    choices: tuple[str, ...] | None

    def describe(self) -> str:
        """One-line human description: meaning, unit, range."""
        text = self.doc
        if self.unit:
            text += f' [{self.unit}]'
        if self.choices:
            text += ' One of: ' + ', '.join(self.choices) + '.'
        elif self.low is not None or self.high is not None:
            # an open end is not a value: inf is refused (finite numbers only)
            lo = '(-inf' if self.low is None else f'[{self.low:g}'
            hi = 'inf)' if self.high is None else f'{self.high:g}]'
            text += f' Range {lo}, {hi}.'
        return text


def leaf_specs(cls: type = RegistrarConfig, prefix: str = '') -> Iterator[LeafSpec]:
    """Yield the spec of every leaf of the config tree, depth first, in declaration order."""
    defaults = cls()
    for f in dataclasses.fields(cls):
        key = prefix + f.name
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            yield from leaf_specs(type(value), key + '.')
            continue
        meta = f.metadata
        yield LeafSpec(key, value, type(value), meta.get('doc', ''), meta.get('unit', ''),
                       meta.get('low'), meta.get('high'), meta.get('choices'))


#: The node's default name (``ros2 run cross_pcr_ros registrar``), as a ROS 2 parameter file
#: names it.
NODE_NAME = 'registrar'

#: Parameters rclpy declares on every node, which a ROS 2 parameter file often sets for all
#: nodes (``/**: ros__parameters: {use_sim_time: true}``): left out of the core config.
RCLPY_PARAMETERS = ('use_sim_time', 'start_type_description_service', 'qos_overrides')

#: A YAML 1.2 float without a dot or with an exponent only (``1e-2``), which PyYAML's YAML 1.1
#: reads as a string.
_YAML12_FLOAT = re.compile(r'[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?')


def yaml_load(text: str) -> Any:
    """``yaml.safe_load`` with plain scalars typed as a ROS 2 parameter file types them (rcl's
    parser, checked against a node given the file); quoted ones stay strings.

    A plain scalar is a bool when it is one of rcl's words (``true``, ``yes``, ``on``, ``y``
    and their capitalised and upper-case forms, and the opposites), else an integer when C's
    ``strtoll`` reads all of it within int64 (``010`` octal eight, ``0x1f`` hexadecimal), else
    a float when ``strtod`` reads all of it without a range error (``1e-2``, ``08``, ``inf``,
    ``nan``, ``0x1p3``, and YAML's ``.inf`` and ``.nan``; not ``1e400``), else a string
    (``1:20``, ``1_000``, ``0b101``, ``0o17``, ``~`` and ``null``, which PyYAML's YAML 1.1 reads
    as base 60, a thousand, five, fifteen and None). An empty value is None."""
    return _rcl_loader().load_text(text)


_RCL_TRUE = frozenset({'true', 'True', 'TRUE', 'yes', 'Yes', 'YES', 'on', 'On', 'ON', 'y', 'Y'})
_RCL_FALSE = frozenset({'false', 'False', 'FALSE', 'no', 'No', 'NO', 'off', 'Off', 'OFF',
                        'n', 'N'})
#: What C's strtoll(text, &end, 0) reads whole: a sign, then hexadecimal, octal or decimal.
_STRTOLL = re.compile(r'[-+]?(?:0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)')
#: What C's strtod reads whole: decimal and hexadecimal floats, inf, infinity and nan.
_STRTOD_DECIMAL = re.compile(r'[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?')
_STRTOD_HEX = re.compile(r'[-+]?0[xX](?:[0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)'
                         r'(?:[pP][-+]?[0-9]+)?')
_STRTOD_WORDS = re.compile(r'[-+]?(?:inf|infinity|nan)', re.IGNORECASE)
#: YAML's spellings of infinity and NaN, which rcl reads too.
_YAML_SPECIAL_FLOATS = re.compile(r'[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN)')


def _rcl_scalar(text: str) -> Any:
    """A plain scalar typed as rcl types it (:func:`yaml_load`)."""
    if text == '':
        return None
    if text in _RCL_TRUE:
        return True
    if text in _RCL_FALSE:
        return False
    if _STRTOLL.fullmatch(text):
        sign = -1 if text.startswith('-') else 1
        body = text.lstrip('+-')
        if body[:2].lower() == '0x':
            value = sign * int(body[2:], 16)
        else:
            value = sign * int(body, 8 if len(body) > 1 and body.startswith('0') else 10)
        if -2 ** 63 <= value < 2 ** 63:
            return value
        # Beyond int64 strtoll reports a range error: strtod reads it as a float.
    if _YAML_SPECIAL_FLOATS.fullmatch(text) or _STRTOD_WORDS.fullmatch(text):
        return float(text.replace('.', '', 1)) if '.' in text else float(text)
    hexadecimal = _STRTOD_HEX.fullmatch(text)
    if hexadecimal or _STRTOD_DECIMAL.fullmatch(text):
        sign = -1.0 if text.startswith('-') else 1.0
        value = (sign * float.fromhex(text.lstrip('+-')) if hexadecimal
                 else float(text))
        mantissa = re.split('[pP]' if hexadecimal else '[eE]', text)[0]
        nonzero = any(c not in '0.+-xX' for c in mantissa)
        # strtod's range error (overflow, or a nonzero value under the normal range): rcl
        # then keeps the text.
        if math.isinf(value) or (nonzero and abs(value) < sys.float_info.min):
            return text
        return value
    return text


@functools.lru_cache(maxsize=1)
def _rcl_loader() -> Any:
    import yaml

    tag = 'tag:cross-pcr-ros,2026:rcl-scalar'

    class Loader(yaml.SafeLoader):
        @classmethod
        def load_text(cls, text: str) -> Any:
            loader = cls(text)
            try:
                return loader.get_single_data()
            finally:
                loader.dispose()

    # Every plain scalar goes through rcl's typing (quoted ones are strings as ever); YAML
    # 1.1's other implicit types (timestamps, merge keys) are rcl's strings too.
    Loader.yaml_implicit_resolvers = {}
    Loader.add_implicit_resolver(tag, re.compile(r'.*', re.DOTALL), None)
    Loader.add_constructor(tag, lambda loader, node: _rcl_scalar(loader.construct_scalar(node)))
    return Loader


def yaml12_float(value: Any) -> Any:
    """``value`` as a float when it is a string that YAML 1.2 reads as one ('1e-2': a float
    in ROS parameter files, a string to PyYAML's YAML 1.1), else unchanged."""
    if isinstance(value, str) and _YAML12_FLOAT.fullmatch(value.strip()):
        return float(value)
    return value


def yaml_error(exc: Exception) -> str:
    """A YAML parse error in one line: the problem and where."""
    problem = getattr(exc, 'problem', None)
    mark = getattr(exc, 'problem_mark', None)
    if problem and mark is not None:
        return f'{problem} (line {mark.line + 1}, column {mark.column + 1})'
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def load_yaml_tree(path: str | Path) -> dict[str, Any]:
    """Read a YAML config file into the nested core mapping (see ``from_yaml``)."""
    import yaml

    path = Path(path)
    try:
        data = yaml_load(path.read_text(encoding='utf-8')) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f'cannot read config file {path}: {yaml_error(exc)}') from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f'cannot read config file {path}: {exc}') from None
    if not isinstance(data, dict):
        raise ConfigError(f'config file {path} must hold a mapping, got {type(data).__name__}')
    sections = list(_ros_sections(data, ''))
    if sections:
        data = _merged_ros_parameters(path, sections)
    data = dict(_unflatten(data))
    data.pop(ROS_SECTION, None)
    return data


def is_ros_parameter_file(path: str | Path) -> bool:
    """Whether a config file is a ROS 2 parameter file (``ros__parameters`` sections), whose
    values a node reads against its own defaults (:data:`NODE_CORE_DEFAULTS`)."""
    import yaml

    try:
        data = yaml_load(Path(path).read_text(encoding='utf-8'))
    except (yaml.YAMLError, OSError, UnicodeDecodeError):
        return False
    return isinstance(data, dict) and any(True for _ in _ros_sections(data, ''))


# -- internals ------------------------------------------------------------------------------------
def _ros_sections(tree: Mapping[Any, Any], path: str) -> Iterator[tuple[str, Any]]:
    """``(node path, parameters)`` of every ``ros__parameters`` section of a ROS 2 parameter
    file, at any depth (``node:`` or ``namespace: node:``), in file order."""
    for key, value in tree.items():
        if not isinstance(value, Mapping):
            continue
        name = f'{path}/{key}'.replace('//', '/')
        if 'ros__parameters' in value:
            yield name, value['ros__parameters'] or {}
        else:
            yield from _ros_sections(value, name)


def _ros_name_matches(pattern: str, name: str) -> bool:
    """Whether a parameter file's node name ``pattern`` (``/**``, ``/*/registrar``,
    ``registrar``) names the node ``name`` (``/namespace/node``), as rcl matches them: ``*``
    stands for one namespace or name token, ``**`` for any number of them, none included."""
    def match(p: list[str], n: list[str]) -> bool:
        if not p:
            return not n
        if p[0] == '**':
            return any(match(p[1:], n[i:]) for i in range(len(n) + 1))
        return bool(n) and p[0] in ('*', n[0]) and match(p[1:], n[1:])
    return match([t for t in pattern.split('/') if t], [t for t in name.split('/') if t])


def _merged_ros_parameters(path: Path, sections: list[tuple[str, Any]]) -> dict[str, Any]:
    """One node's parameters from the sections of a ROS 2 parameter file: its own and those
    of the wildcard names that match it, in file order, later ones overriding earlier ones, as
    a node given the file applies them. A file with sections for two different nodes is
    refused: which of them is meant is not known here."""
    named = sorted({name for name, _ in sections if '*' not in name})
    if len(named) > 1:
        raise ConfigError(f'{path} holds the parameters of several nodes ({", ".join(named)}): '
                          'keep only those of the registrar (wildcard sections such as /** '
                          'may stay)')
    if named and named[0].rstrip('/').rsplit('/', 1)[-1] != NODE_NAME:
        # Another node's section (a camera driver's): applied, it would set the registrar's
        # keys from it and drop the registrar's own wildcard sections.
        raise ConfigError(f'{path} holds the parameters of the node {named[0]}, not of the '
                          f'{NODE_NAME}: name its section {NODE_NAME} (or <namespace>/'
                          f'{NODE_NAME}, or /**)')
    # The node is the one section named; a file of wildcards alone, the registrar without a
    # namespace (/**/other_node and /*/registrar are then another node's).
    node = named[0] if named else '/' + NODE_NAME
    merged: dict[str, Any] = {}
    for name, parameters in sections:
        if not _ros_name_matches(name, node):
            continue
        if not isinstance(parameters, Mapping):
            raise ConfigError(f'{path}: the ros__parameters of {name} must be a mapping, '
                              f'got {type(parameters).__name__}')
        _merge(merged, _unflatten(parameters))
    for name in RCLPY_PARAMETERS:   # every node's, not the registrar's
        merged.pop(name, None)
    return merged


def _build(cls: type, data: Mapping[str, Any], prefix: str) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f'{prefix.rstrip(".") or "config"} must be a mapping, got {data!r}')
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields), key=str)
    if unknown:
        raise ConfigError(f'unknown config key {prefix}{unknown[0]} (known under '
                          f'{prefix.rstrip(".") or "the root"}: {", ".join(fields)})')
    kwargs = {}
    defaults = cls()
    for name, f in fields.items():
        if name not in data:
            continue
        key = prefix + name
        default = getattr(defaults, name)
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), data[name], key + '.')
        else:
            kwargs[name] = _coerce(key, data[name], default, f.metadata)
    return cls(**kwargs)


def _coerce(key: str, value: Any, default: Any, meta: Mapping[str, Any]) -> Any:
    kind = type(default)
    if kind is bool:
        if isinstance(value, np.bool_):
            value = bool(value)   # a value from an array, as numpy's integers are taken
        if not isinstance(value, bool):
            raise ConfigError(f'{key} must be a bool, got {value!r}')
    elif kind is int:
        # numbers.Integral takes numpy's integers too (a value from an array); bool is not one.
        # A real number is refused even when it is whole, as a node refuses a double for an
        # integer parameter: a file that works here then works for the node too.
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            hint = (f' (write {int(value)}: a whole number written as a real one is a double '
                    'to a node, which refuses it for an integer parameter)'
                    if isinstance(value, numbers.Real) and not isinstance(value, bool)
                    and math.isfinite(value) and float(value).is_integer() else '')
            raise ConfigError(f'{key} must be an int, got {value!r}{hint}')
        value = int(value)
    elif kind is float:
        value = yaml12_float(value)
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ConfigError(f'{key} must be a number, got {value!r}')
        try:
            value = float(value)
        except OverflowError:   # an int beyond any float (10**400)
            raise ConfigError(f'{key} must be finite, got an integer beyond the float '
                              'range') from None
        if value != value or value in (float('inf'), float('-inf')):
            raise ConfigError(f'{key} must be finite, got {value!r}')
    elif kind is str:
        if not isinstance(value, str):
            hint = (' (a parameter file reads off, no, n and their kin as booleans, as a node '
                    "does: quote the word, 'off')" if isinstance(value, bool) else '')
            raise ConfigError(f'{key} must be a string, got {value!r}{hint}')
    choices = meta.get('choices')
    if choices and value not in choices:
        raise ConfigError(f'{key} must be one of {", ".join(choices)}, got {value!r}')
    pattern = meta.get('pattern')
    if pattern and not re.fullmatch(pattern, value):
        raise ConfigError(f'{key}: {value!r} is not one of its forms ({meta["doc"]})')
    low, high = meta.get('low'), meta.get('high')
    if low is not None and value < low:
        raise ConfigError(f'{key} must be >= {low:g}, got {value!r}')
    if high is not None and value > high:
        raise ConfigError(f'{key} must be <= {high:g}, got {value!r}')
    return value


def _flatten(tree: Mapping[str, Any], prefix: str) -> Iterator[tuple[str, Any]]:
    for key, value in tree.items():
        if isinstance(value, Mapping):
            yield from _flatten(value, f'{prefix}{key}.')
        else:
            yield prefix + key, value


def _unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for key, value in flat.items():
        parts = str(key).split('.')
        node = tree
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f'config key {key} conflicts with a value at {part}')
            node = child
        if isinstance(value, Mapping):
            value = _unflatten(value)
            if isinstance(node.get(parts[-1]), dict):
                _merge(node[parts[-1]], value)
                continue
        node[parts[-1]] = value
    return tree


def _merge(base: dict[str, Any], update: Mapping[str, Any]) -> None:
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value
