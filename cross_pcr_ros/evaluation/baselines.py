"""Reference registrations to compare Cross-PCR against (Open3D, small_gicp, probreg).

- :func:`fpfh_ransac`: FPFH features + RANSAC on feature matches (Open3D's global registration
  pipeline), optionally followed by point-to-plane ICP;
- :func:`fgr`: FPFH features + Fast Global Registration.

Both voxel-downsample the two clouds with ``voxel_size``, estimate normals within
``2 * voxel_size`` and FPFH within ``5 * voxel_size``. The time they report covers all of it
(downsampling, normals, features, matching, refinement), from arrays in to transform out; a
target prepared once with :func:`prepare_fpfh` (a map registered against many frames) leaves its
own preparation out.

Local refiners start from an initial guess ``init_T_target_source`` (:data:`LOCAL_BASELINES`):

- :func:`o3d_icp`: Open3D point-to-plane ICP (target normals within ``2 * voxel_size``);
- :func:`o3d_gicp`: Open3D generalized ICP;
- :func:`small_gicp_gicp`: GICP of the ``small_gicp`` package;
- :func:`filterreg`: FilterReg (point-to-plane, GMM variance annealed) of the ``probreg``
  package.

They all downsample both clouds with ``voxel_size`` and run the same coarse-to-fine schedule of
correspondence gates (:func:`coarse_to_fine`): from ``max_correspondence_distance`` (default
``4 * voxel_size``, the ratio of small_gicp's own defaults) halving down to ``1.5 * voxel_size``;
FilterReg starts its GMM standard deviation at a quarter of that gate. Gates that cover the
whole displacement of a 10 deg guess (0.4-0.8 m indoors) pull ICP into wrong minima on partial
overlap. Their time covers downsampling, normals or covariances and every stage.

Open3D, small_gicp and probreg are optional for the package; each is imported when a baseline
that needs it runs (:func:`availability` says whether it can).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import importlib
import math
import os
import time
from typing import Any, Callable

import numpy as np

from ..core.errors import InputError, MissingDependencyError

#: Putative matches capped at this many for the inlier-ratio report (random subset beyond it).
MAX_REPORTED_MATCHES = 5000
#: First and finest correspondence gate of the local refiners' schedule [voxels].
COARSE_GATE = 4.0
FINE_GATE = 1.5
#: Iterations per stage of the local refiners' schedule.
STAGE_ITERATIONS = 30
#: Python module each baseline imports, and the pip requirement that provides it.
REQUIREMENTS: dict[str, tuple[str, str]] = {
    'fpfh_ransac': ('open3d', 'open3d==0.20.0'),
    'fpfh_ransac_icp': ('open3d', 'open3d==0.20.0'),
    'fgr': ('open3d', 'open3d==0.20.0'),
    'o3d_icp': ('open3d', 'open3d==0.20.0'),
    'o3d_gicp': ('open3d', 'open3d==0.20.0'),
    'small_gicp': ('small_gicp', 'small-gicp==1.0.1'),
    'filterreg': ('probreg', 'probreg==0.3.8'),
}


@dataclass(frozen=True, repr=False)
class BaselineResult:
    """Outcome of one baseline registration.

    :ivar method: baseline name, e.g. ``fpfh_ransac``.
    :ivar T_target_source: (4, 4) float64 transform mapping source points into the target frame.
    :ivar time_s: wall time from input arrays to transform [s].
    :ivar fitness: Open3D fitness of the final alignment on the downsampled clouds, in [0, 1].
    :ivar inlier_rmse: Open3D inlier RMSE of the final alignment [m].
    :ivar correspondences_source: (K, 3) source ends of the putative FPFH matches (nearest
        neighbour in feature space, source to target), source frame [m]; found when first
        asked for, not during the call (so neither its time nor its memory counts as the
        method's).
    :ivar correspondences_target: (K, 3) their target ends, target frame [m].
    :ivar selected_source: (J, 3) source ends of the correspondences the estimate rests on
        (RANSAC: those of its feature matches, every source point's nearest FPFH neighbour,
        within its inlier distance under the answer of its RANSAC stage; empty for methods
        that select none), source frame [m]; found when first asked for, as the putative
        matches are.
    :ivar selected_target: (J, 3) their target ends, target frame [m].
    """

    method: str
    T_target_source: np.ndarray
    time_s: float
    fitness: float = math.nan
    inlier_rmse: float = math.nan
    #: () -> the (K, 3), (K, 3) putative matches, called once when first asked for.
    matches: Callable[[], tuple[np.ndarray, np.ndarray]] | None = field(
        default=None, compare=False)
    #: () -> the (J, 3), (J, 3) selected correspondences, called once when first asked for.
    selection: Callable[[], tuple[np.ndarray, np.ndarray]] | None = field(
        default=None, compare=False)

    def __post_init__(self) -> None:
        self.T_target_source.setflags(write=False)

    def _pairs(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        cached = self.__dict__.get('_' + name)
        if cached is None:
            find = getattr(self, name)
            cached = ((np.zeros((0, 3)), np.zeros((0, 3))) if find is None
                      else tuple(np.asarray(a, dtype=np.float64).reshape(-1, 3)
                                 for a in find()))
            for array in cached:
                array.setflags(write=False)
            object.__setattr__(self, '_' + name, cached)
        return cached

    @property
    def correspondences_source(self) -> np.ndarray:
        """See the class notes."""
        return self._pairs('matches')[0]

    @property
    def correspondences_target(self) -> np.ndarray:
        """See the class notes."""
        return self._pairs('matches')[1]

    @property
    def selected_source(self) -> np.ndarray:
        """See the class notes."""
        return self._pairs('selection')[0]

    @property
    def selected_target(self) -> np.ndarray:
        """See the class notes."""
        return self._pairs('selection')[1]

    def __repr__(self) -> str:
        t = self.T_target_source[:3, 3]
        return (f'BaselineResult({self.method}, fitness={self.fitness:.3f}, '
                f'inlier_rmse={self.inlier_rmse:.4f}, t=[{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}], '
                f'time={self.time_s:.2f} s)')


@dataclass(frozen=True, repr=False)
class PreparedFPFH:
    """A cloud downsampled, with normals and FPFH as the Open3D baselines prepare it, to register
    many sources against (a map prepared once; :func:`prepare_fpfh`).

    :ivar cloud: the downsampled ``open3d.geometry.PointCloud`` with normals.
    :ivar feature: its ``open3d.pipelines.registration.Feature`` (33 x N FPFH).
    :ivar voxel_size: the voxel it was prepared with [m].
    """

    cloud: Any
    feature: Any
    voxel_size: float

    def __repr__(self) -> str:
        return f'PreparedFPFH({len(self.cloud.points)} points, voxel_size={self.voxel_size:g})'


def prepare_fpfh(points: np.ndarray, voxel_size: float = 0.05) -> PreparedFPFH:
    """Downsample ``points`` (N, 3) [m] with ``voxel_size``, estimate normals (radius 2x) and FPFH
    (radius 5x) once, for :func:`fpfh_ransac` and :func:`fgr` as their ``target``.

    :raises InputError: on an empty or malformed cloud or a non-positive voxel.
    :raises MissingDependencyError: without open3d.
    """
    cloud, feature = _prepare(_open3d(), 'target', points, voxel_size)
    return PreparedFPFH(cloud, feature, float(voxel_size))


def fpfh_ransac(source: np.ndarray, target: np.ndarray | PreparedFPFH, *,
                voxel_size: float = 0.05,
                max_iterations: int = 100_000, confidence: float = 0.999,
                edge_length_similarity: float = 0.9, icp: bool = False,
                icp_iterations: int = 30, seed: int | None = 0) -> BaselineResult:
    """FPFH + RANSAC global registration, optionally refined by point-to-plane ICP.

    RANSAC samples 3 feature matches (nearest FPFH neighbour, no mutual filter), estimates a
    rigid transform, prunes hypotheses with the edge-length and distance checkers and keeps the
    one with the best inlier count at ``1.5 * voxel_size``.

    :param source: (N, 3) source points, source frame [m].
    :param target: (M, 3) target points, target frame [m], or a :class:`PreparedFPFH` of them
        (prepared with the same ``voxel_size``; its preparation is then outside the timing).
    :param voxel_size: downsampling voxel [m]; the normal radius is 2x, the FPFH radius 5x, the
        RANSAC inlier distance 1.5x.
    :param max_iterations: RANSAC iteration cap.
    :param confidence: RANSAC early-stop confidence in (0, 1).
    :param edge_length_similarity: edge-length checker ratio in (0, 1).
    :param icp: refine with point-to-plane ICP (gate ``voxel_size``) on the downsampled clouds.
    :param icp_iterations: ICP iteration cap.
    :param seed: seed of Open3D's random generator (``None`` leaves it alone).
    """
    o3d, start, src, src_fpfh, tgt, tgt_fpfh = _start(source, target, voxel_size, seed)
    reg = o3d.pipelines.registration
    distance = 1.5 * voxel_size
    result = reg.registration_ransac_based_on_feature_matching(
        src, tgt, src_fpfh, tgt_fpfh, False, distance,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(edge_length_similarity),
         reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(int(max_iterations), float(confidence)))
    # Open3D's correspondence_set pairs every source point with its nearest target point in
    # space under the answer, whatever the features matched: not what RANSAC selected. Its
    # inlier matches are found afterwards, outside the timing (_ransac_inliers).
    T_ransac = np.array(result.transformation, dtype=np.float64)
    method = 'fpfh_ransac'
    if icp:
        result = reg.registration_icp(
            src, tgt, voxel_size, result.transformation,
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=int(icp_iterations)))
        method = 'fpfh_ransac_icp'
    elapsed = time.perf_counter() - start
    return _result(method, result, elapsed, src, tgt, src_fpfh, tgt_fpfh, seed,
                   selection=lambda: _ransac_inliers(src, tgt, src_fpfh, tgt_fpfh, T_ransac,
                                                     distance))


def fgr(source: np.ndarray, target: np.ndarray | PreparedFPFH, *, voxel_size: float = 0.05,
        iterations: int = 64, seed: int | None = 0) -> BaselineResult:
    """FPFH + Fast Global Registration (Zhou et al. 2016).

    :param source: (N, 3) source points, source frame [m].
    :param target: (M, 3) target points, target frame [m], or a :class:`PreparedFPFH` of them
        (as in :func:`fpfh_ransac`).
    :param voxel_size: downsampling voxel [m]; the normal radius is 2x, the FPFH radius 5x, the
        FGR correspondence distance 0.5x (in metres, ``use_absolute_scale``), the end of the
        graduated non-convexity of the FGR paper (``decrease_mu``: without it, Open3D's
        default, the scale stays where it starts and the correspondence distance is not used).
    :param iterations: FGR iterations.
    :param seed: seed of Open3D's random generator (``None`` leaves it alone).
    """
    o3d, start, src, src_fpfh, tgt, tgt_fpfh = _start(source, target, voxel_size, seed)
    reg = o3d.pipelines.registration
    option = reg.FastGlobalRegistrationOption(
        maximum_correspondence_distance=0.5 * voxel_size, iteration_number=int(iterations),
        decrease_mu=True, use_absolute_scale=True)
    result = reg.registration_fgr_based_on_feature_matching(src, tgt, src_fpfh, tgt_fpfh, option)
    elapsed = time.perf_counter() - start
    return _result('fgr', result, elapsed, src, tgt, src_fpfh, tgt_fpfh, seed)


def _start(source: np.ndarray, target: np.ndarray | PreparedFPFH, voxel_size: float,
           seed: int | None) -> tuple[Any, float, Any, Any, Any, Any]:
    """Seed Open3D, start the clock, downsample both clouds and compute their FPFH (a prepared
    target is used as it is)."""
    o3d = _open3d()
    if isinstance(target, PreparedFPFH) and abs(target.voxel_size - voxel_size) > 1e-12:
        raise InputError(f'the target was prepared with voxel_size {target.voxel_size:g}, '
                         f'not {voxel_size:g}')
    if seed is not None:
        o3d.utility.random.seed(int(seed))
    start = time.perf_counter()
    src, src_fpfh = _prepare(o3d, 'source', source, voxel_size)
    if isinstance(target, PreparedFPFH):
        tgt, tgt_fpfh = target.cloud, target.feature
    else:
        tgt, tgt_fpfh = _prepare(o3d, 'target', target, voxel_size)
    return o3d, start, src, src_fpfh, tgt, tgt_fpfh


def _fpfh_ransac_icp(source: np.ndarray, target: np.ndarray, **kwargs: Any) -> BaselineResult:
    return fpfh_ransac(source, target, icp=True, **kwargs)


#: Baselines by name (the ``--baseline`` choices of ``cross-pcr evaluate``).
BASELINES: dict[str, Callable[..., BaselineResult]] = {
    'fpfh_ransac': fpfh_ransac,
    'fpfh_ransac_icp': _fpfh_ransac_icp,
    'fgr': fgr,
}


def run_baseline(name: str, source: np.ndarray, target: np.ndarray, *, voxel_size: float = 0.05,
                 seed: int | None = 0) -> BaselineResult:
    """Run the baseline called ``name`` (a key of :data:`BASELINES`).

    :raises InputError: on an unknown name.
    """
    try:
        fn = BASELINES[name]
    except KeyError:
        raise InputError(f'unknown baseline {name!r}; one of {", ".join(BASELINES)}') from None
    return fn(source, target, voxel_size=voxel_size, seed=seed)


# -- local refiners ----------------------------------------------------------------------------
def coarse_to_fine(voxel_size: float,
                   max_correspondence_distance: float | None = None) -> tuple[float, ...]:
    """Gates of the local refiners' stages: halving from the first down to ``1.5 * voxel``.

    :param voxel_size: downsampling voxel [m].
    :param max_correspondence_distance: first (largest) gate [m] (``None``: ``4 * voxel``).
    :returns: decreasing gates [m]; the last is ``FINE_GATE * voxel_size``.
    :raises InputError: on a voxel or gate that is not positive.
    """
    if not voxel_size > 0:
        raise InputError(f'voxel_size must be > 0, got {voxel_size!r}')
    gate = (COARSE_GATE * voxel_size if max_correspondence_distance is None
            else float(max_correspondence_distance))
    if not gate > 0:
        raise InputError(f'max_correspondence_distance must be > 0, got {gate!r}')
    fine = FINE_GATE * voxel_size
    gates = []
    while gate > fine * 1.01 and len(gates) < 12:
        gates.append(gate)
        gate /= 2.0
    return (*gates, fine)


def o3d_icp(source: np.ndarray, target: np.ndarray, init_T_target_source: np.ndarray, *,
            voxel_size: float = 0.05, max_correspondence_distance: float | None = None,
            iterations: int = STAGE_ITERATIONS) -> BaselineResult:
    """Open3D point-to-plane ICP from a guess, coarse to fine (:func:`coarse_to_fine`).

    :param source: (N, 3) source points, source frame [m].
    :param target: (M, 3) target points, target frame [m].
    :param init_T_target_source: (4, 4) initial guess.
    :param voxel_size: downsampling voxel [m]; target normals within ``2 * voxel_size``.
    :param max_correspondence_distance: gate of the first stage [m] (``None``: 4 voxels).
    :param iterations: iteration cap per stage.
    """
    return _o3d_local('o3d_icp', source, target, init_T_target_source, voxel_size,
                      max_correspondence_distance, iterations)


def o3d_gicp(source: np.ndarray, target: np.ndarray, init_T_target_source: np.ndarray, *,
             voxel_size: float = 0.05, max_correspondence_distance: float | None = None,
             iterations: int = STAGE_ITERATIONS) -> BaselineResult:
    """Open3D generalized ICP from a guess, coarse to fine (:func:`coarse_to_fine`).

    Covariances come from Open3D's default (20 nearest neighbours on the downsampled clouds).

    :param source: (N, 3) source points, source frame [m].
    :param target: (M, 3) target points, target frame [m].
    :param init_T_target_source: (4, 4) initial guess.
    :param voxel_size: downsampling voxel [m].
    :param max_correspondence_distance: gate of the first stage [m] (``None``: 4 voxels).
    :param iterations: iteration cap per stage.
    """
    return _o3d_local('o3d_gicp', source, target, init_T_target_source, voxel_size,
                      max_correspondence_distance, iterations)


def _o3d_local(method: str, source: np.ndarray, target: np.ndarray,
               init_T_target_source: np.ndarray, voxel_size: float,
               max_correspondence_distance: float | None, iterations: int) -> BaselineResult:
    """Open3D point-to-plane ICP (``o3d_icp``) or GICP (``o3d_gicp``), coarse to fine."""
    o3d = _open3d()
    init = _init('init_T_target_source', init_T_target_source)
    start = time.perf_counter()
    plane = method == 'o3d_icp'
    src = _downsample(o3d, 'source', source, voxel_size)
    tgt = _downsample(o3d, 'target', target, voxel_size, normals=plane)
    reg = o3d.pipelines.registration
    run = reg.registration_icp if plane else reg.registration_generalized_icp
    estimation = (reg.TransformationEstimationPointToPlane() if plane
                  else reg.TransformationEstimationForGeneralizedICP())
    T, result = init, None
    for gate in coarse_to_fine(voxel_size, max_correspondence_distance):
        result = run(src, tgt, gate, T, estimation,
                     reg.ICPConvergenceCriteria(max_iteration=int(iterations)))
        T = np.array(result.transformation, dtype=np.float64)
    return BaselineResult(method, T, time.perf_counter() - start,
                          fitness=float(result.fitness), inlier_rmse=float(result.inlier_rmse))


def small_gicp_gicp(source: np.ndarray, target: np.ndarray, init_T_target_source: np.ndarray,
                    *, voxel_size: float = 0.05, max_correspondence_distance: float | None = None,
                    iterations: int = STAGE_ITERATIONS, num_neighbors: int = 20,
                    num_threads: int | None = None) -> BaselineResult:
    """GICP of ``small_gicp`` from a guess, coarse to fine (:func:`coarse_to_fine`).

    Both clouds are preprocessed once (``small_gicp.preprocess_points``: voxel grid, covariances
    of ``num_neighbors`` neighbours, KD-tree); every stage reuses them.

    :param source: (N, 3) source points, source frame [m].
    :param target: (M, 3) target points, target frame [m].
    :param init_T_target_source: (4, 4) initial guess.
    :param voxel_size: downsampling voxel [m].
    :param max_correspondence_distance: gate of the first stage [m] (``None``: 4 voxels).
    :param iterations: iteration cap per stage.
    :param num_neighbors: neighbours of the covariance estimate.
    :param num_threads: worker threads (``None``: the usable cores).
    """
    sg = _import('small_gicp')
    init = _init('init_T_target_source', init_T_target_source)
    threads = usable_cores() if num_threads is None else max(1, int(num_threads))
    start = time.perf_counter()
    src_points = _finite_points('source', source, voxel_size)
    tgt_points = _finite_points('target', target, voxel_size)
    src, _ = sg.preprocess_points(src_points, downsampling_resolution=float(voxel_size),
                                  num_neighbors=int(num_neighbors), num_threads=threads)
    tgt, tree = sg.preprocess_points(tgt_points, downsampling_resolution=float(voxel_size),
                                     num_neighbors=int(num_neighbors), num_threads=threads)
    T = init
    result = None
    for gate in coarse_to_fine(voxel_size, max_correspondence_distance):
        result = sg.align(tgt, src, tree, init_T_target_source=T, registration_type='GICP',
                          max_correspondence_distance=float(gate), num_threads=threads,
                          max_iterations=int(iterations))
        T = np.array(result.T_target_source, dtype=np.float64)
    elapsed = time.perf_counter() - start
    fitness = float(result.num_inliers) / max(1, src.size())
    return BaselineResult('small_gicp', T, elapsed, fitness=fitness)


def filterreg(source: np.ndarray, target: np.ndarray, init_T_target_source: np.ndarray, *,
              voxel_size: float = 0.05, max_correspondence_distance: float | None = None,
              iterations: int = 50, outlier_weight: float = 0.1) -> BaselineResult:
    """FilterReg of ``probreg`` from a guess: point-to-plane on the target normals.

    The GMM standard deviation starts at a quarter of the first gate of the ICP schedules
    (``voxel_size`` by default: the Gaussians reach about as far as that gate) and is
    re-estimated every iteration (``update_sigma2``), down to ``voxel_size / 2``.

    :param source: (N, 3) source points, source frame [m].
    :param target: (M, 3) target points, target frame [m].
    :param init_T_target_source: (4, 4) initial guess.
    :param voxel_size: downsampling voxel [m]; target normals within ``2 * voxel_size``.
    :param max_correspondence_distance: first ICP gate it matches [m] (``None``: 4 voxels).
    :param iterations: EM iteration cap.
    :param outlier_weight: weight of the uniform outlier component in [0, 1).
    """
    fr = _import('probreg.filterreg')
    o3d = _open3d()
    init = _init('init_T_target_source', init_T_target_source)
    sigma = coarse_to_fine(voxel_size, max_correspondence_distance)[0] / 4.0
    start = time.perf_counter()
    src = _downsample(o3d, 'source', source, voxel_size)
    tgt = _downsample(o3d, 'target', target, voxel_size, normals=True)
    result = fr.registration_filterreg(
        np.asarray(src.points), np.asarray(tgt.points), np.asarray(tgt.normals),
        sigma2=sigma ** 2, update_sigma2=True,
        w=float(outlier_weight), objective_type='pt2pl', maxiter=int(iterations),
        min_sigma2=(0.5 * float(voxel_size)) ** 2,
        tf_init_params={'rot': init[:3, :3].copy(), 't': init[:3, 3].copy()})
    T = np.eye(4)
    T[:3, :3] = np.asarray(result.transformation.rot, dtype=np.float64)
    T[:3, 3] = np.asarray(result.transformation.t, dtype=np.float64)
    return BaselineResult('filterreg', T, time.perf_counter() - start)


#: Local refiners by name: ``fn(source, target, init_T_target_source, *, voxel_size,
#: max_correspondence_distance)``.
LOCAL_BASELINES: dict[str, Callable[..., BaselineResult]] = {
    'o3d_icp': o3d_icp,
    'o3d_gicp': o3d_gicp,
    'small_gicp': small_gicp_gicp,
    'filterreg': filterreg,
}


def run_local(name: str, source: np.ndarray, target: np.ndarray,
              init_T_target_source: np.ndarray, *, voxel_size: float = 0.05,
              max_correspondence_distance: float | None = None) -> BaselineResult:
    """Run the local refiner called ``name`` (a key of :data:`LOCAL_BASELINES`).

    :raises InputError: on an unknown name.
    :raises MissingDependencyError: when its package is not installed.
    """
    try:
        fn = LOCAL_BASELINES[name]
    except KeyError:
        raise InputError(f'unknown local baseline {name!r}; one of '
                         f'{", ".join(LOCAL_BASELINES)}') from None
    return fn(source, target, init_T_target_source, voxel_size=voxel_size,
              max_correspondence_distance=max_correspondence_distance)


def availability(name: str) -> str | None:
    """``None`` when the baseline ``name`` can run, else why not (``not installed: ...``).

    Imports the baseline's package (once), so a later timed run does not pay for the import.
    """
    module, requirement = REQUIREMENTS[name]
    try:
        _import(module)
    except MissingDependencyError:
        return f'not installed (pip install {requirement})'
    return None


# -- internals ------------------------------------------------------------------------------------
def _open3d() -> Any:
    return _import('open3d')


def _import(module: str) -> Any:
    """Import an optional module, or raise :class:`MissingDependencyError` with the pip command.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split('.')[0]
        requirement = next((r for m, r in REQUIREMENTS.values() if m == top), top)
        raise MissingDependencyError(
            f'this baseline needs {top}: pip install {requirement}') from exc


def usable_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _init(name: str, value: Any) -> np.ndarray:
    T = np.array(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(f'{name} must be a finite (4, 4) matrix, got shape {T.shape}')
    return T


def _finite_points(name: str, points: np.ndarray, voxel_size: float) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3 or len(array) == 0:
        raise InputError(f'{name} must be a non-empty (N, 3) array, got shape {array.shape}')
    if not voxel_size > 0:
        raise InputError(f'voxel_size must be > 0, got {voxel_size!r}')
    return np.ascontiguousarray(array[np.isfinite(array).all(axis=1)])


def _downsample(o3d: Any, name: str, points: np.ndarray, voxel_size: float, *,
                normals: bool = False) -> Any:
    array = _finite_points(name, points, voxel_size)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(array))
    cloud = cloud.voxel_down_sample(voxel_size)
    if normals:
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel_size,
                                                                    max_nn=30))
    return cloud


def _prepare(o3d: Any, name: str, points: np.ndarray, voxel_size: float) -> tuple[Any, Any]:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3 or len(array) == 0:
        raise InputError(f'{name} must be a non-empty (N, 3) array, got shape {array.shape}')
    if not voxel_size > 0:
        raise InputError(f'voxel_size must be > 0, got {voxel_size!r}')
    finite = np.isfinite(array).all(axis=1)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(array[finite]))
    cloud = cloud.voxel_down_sample(voxel_size)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel_size,
                                                                max_nn=30))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel_size, max_nn=100))
    return cloud, feature


def _result(method: str, o3d_result: Any, elapsed: float, src: Any, tgt: Any, src_fpfh: Any,
            tgt_fpfh: Any, seed: int | None, *,
            selection: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None
            ) -> BaselineResult:
    return BaselineResult(
        method=method,
        T_target_source=np.array(o3d_result.transformation, dtype=np.float64),
        time_s=float(elapsed),
        fitness=float(o3d_result.fitness),
        inlier_rmse=float(o3d_result.inlier_rmse),
        matches=lambda: _feature_matches(src, tgt, src_fpfh, tgt_fpfh, seed),
        selection=selection,
    )


def _nearest_features(src_fpfh: Any, tgt_fpfh: Any, rows: np.ndarray) -> np.ndarray:
    """(R,) index of the target point whose FPFH is nearest to that of each source row (the
    matches RANSAC samples from, without a mutual filter)."""
    from scipy.spatial import cKDTree

    src_desc = np.asarray(src_fpfh.data).T  # (Ns, 33)
    tgt_desc = np.asarray(tgt_fpfh.data).T  # (Nt, 33)
    return cKDTree(tgt_desc).query(src_desc[rows], k=1)[1]


def _ransac_inliers(src: Any, tgt: Any, src_fpfh: Any, tgt_fpfh: Any, T: np.ndarray,
                    distance: float) -> tuple[np.ndarray, np.ndarray]:
    """The feature matches (every source point with its nearest FPFH neighbour) within
    ``distance`` [m] under RANSAC's answer ``T`` (4, 4): (J, 3) source and (J, 3) target ends
    (outside the timing)."""
    src_points = np.asarray(src.points)
    tgt_points = np.asarray(tgt.points)
    if len(src_points) == 0 or len(tgt_points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    nearest = _nearest_features(src_fpfh, tgt_fpfh, np.arange(len(src_points)))
    moved = src_points @ T[:3, :3].T + T[:3, 3]
    inside = np.linalg.norm(moved - tgt_points[nearest], axis=1) < distance
    return src_points[inside], tgt_points[nearest[inside]]


def _feature_matches(src: Any, tgt: Any, src_fpfh: Any, tgt_fpfh: Any,
                     seed: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour FPFH matches source to target, (K, 3) ends each (outside the timing)."""
    src_points = np.asarray(src.points)
    tgt_points = np.asarray(tgt.points)
    if len(src_points) == 0 or len(tgt_points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    rows = np.arange(len(src_points))
    if len(rows) > MAX_REPORTED_MATCHES:
        rows = np.random.default_rng(seed).choice(rows, MAX_REPORTED_MATCHES, replace=False)
    return src_points[rows], tgt_points[_nearest_features(src_fpfh, tgt_fpfh, rows)]
