"""Open3D reference registrations to compare Cross-PCR against.

- :func:`fpfh_ransac`: FPFH features + RANSAC on feature matches (Open3D's global registration
  pipeline), optionally followed by point-to-plane ICP;
- :func:`fgr`: FPFH features + Fast Global Registration.

Both voxel-downsample the two clouds with ``voxel_size``, estimate normals within
``2 * voxel_size`` and FPFH within ``5 * voxel_size``. The time they report covers all of it
(downsampling, normals, features, matching, refinement), from arrays in to transform out.

Open3D is optional for the package; it is imported when a baseline runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import time
from typing import Any, Callable

import numpy as np

from ..core.errors import InputError, MissingDependencyError

#: Putative matches capped at this many for the inlier-ratio report (random subset beyond it).
MAX_REPORTED_MATCHES = 5000


@dataclass(frozen=True, repr=False)
class BaselineResult:
    """Outcome of one baseline registration.

    :ivar method: baseline name, e.g. ``fpfh_ransac``.
    :ivar T_target_source: (4, 4) float64 transform mapping source points into the target frame.
    :ivar time_s: wall time from input arrays to transform [s].
    :ivar fitness: Open3D fitness of the final alignment on the downsampled clouds, in [0, 1].
    :ivar inlier_rmse: Open3D inlier RMSE of the final alignment [m].
    :ivar correspondences_source: (K, 3) source ends of the putative FPFH matches (nearest
        neighbour in feature space, source to target), source frame [m].
    :ivar correspondences_target: (K, 3) their target ends, target frame [m].
    """

    method: str
    T_target_source: np.ndarray
    time_s: float
    fitness: float = math.nan
    inlier_rmse: float = math.nan
    correspondences_source: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    correspondences_target: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self) -> None:
        for name in ('T_target_source', 'correspondences_source', 'correspondences_target'):
            getattr(self, name).setflags(write=False)

    def __repr__(self) -> str:
        t = self.T_target_source[:3, 3]
        return (f'BaselineResult({self.method}, fitness={self.fitness:.3f}, '
                f'inlier_rmse={self.inlier_rmse:.4f}, t=[{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}], '
                f'time={self.time_s:.2f} s)')


def fpfh_ransac(source: np.ndarray, target: np.ndarray, *, voxel_size: float = 0.05,
                max_iterations: int = 100_000, confidence: float = 0.999,
                edge_length_similarity: float = 0.9, icp: bool = False,
                icp_iterations: int = 30, seed: int | None = 0) -> BaselineResult:
    """FPFH + RANSAC global registration, optionally refined by point-to-plane ICP.

    RANSAC samples 3 feature matches (nearest FPFH neighbour, no mutual filter), estimates a
    rigid transform, prunes hypotheses with the edge-length and distance checkers and keeps the
    one with the best inlier count at ``1.5 * voxel_size``.

    :param source: (N, 3) source points, source frame [m].
    :param target: (M, 3) target points, target frame [m].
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
    method = 'fpfh_ransac'
    if icp:
        result = reg.registration_icp(
            src, tgt, voxel_size, result.transformation,
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=int(icp_iterations)))
        method = 'fpfh_ransac_icp'
    elapsed = time.perf_counter() - start
    return _result(method, result, elapsed, src, tgt, src_fpfh, tgt_fpfh, seed)


def fgr(source: np.ndarray, target: np.ndarray, *, voxel_size: float = 0.05,
        iterations: int = 64, seed: int | None = 0) -> BaselineResult:
    """FPFH + Fast Global Registration (Zhou et al. 2016).

    :param source: (N, 3) source points, source frame [m].
    :param target: (M, 3) target points, target frame [m].
    :param voxel_size: downsampling voxel [m]; the normal radius is 2x, the FPFH radius 5x, the
        FGR correspondence distance 0.5x.
    :param iterations: FGR iterations.
    :param seed: seed of Open3D's random generator (``None`` leaves it alone).
    """
    o3d, start, src, src_fpfh, tgt, tgt_fpfh = _start(source, target, voxel_size, seed)
    reg = o3d.pipelines.registration
    option = reg.FastGlobalRegistrationOption(
        maximum_correspondence_distance=0.5 * voxel_size, iteration_number=int(iterations))
    result = reg.registration_fgr_based_on_feature_matching(src, tgt, src_fpfh, tgt_fpfh, option)
    elapsed = time.perf_counter() - start
    return _result('fgr', result, elapsed, src, tgt, src_fpfh, tgt_fpfh, seed)


def _start(source: np.ndarray, target: np.ndarray, voxel_size: float,
           seed: int | None) -> tuple[Any, float, Any, Any, Any, Any]:
    """Seed Open3D, start the clock, downsample both clouds and compute their FPFH."""
    o3d = _open3d()
    if seed is not None:
        o3d.utility.random.seed(int(seed))
    start = time.perf_counter()
    src, src_fpfh = _prepare(o3d, 'source', source, voxel_size)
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


# -- internals ------------------------------------------------------------------------------------
def _open3d() -> Any:
    try:
        import open3d
    except ImportError as exc:
        raise MissingDependencyError(
            'the Open3D baselines need open3d: pip install open3d') from exc
    return open3d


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
            tgt_fpfh: Any, seed: int | None) -> BaselineResult:
    src_corr, tgt_corr = _feature_matches(src, tgt, src_fpfh, tgt_fpfh, seed)
    return BaselineResult(
        method=method,
        T_target_source=np.array(o3d_result.transformation, dtype=np.float64),
        time_s=float(elapsed),
        fitness=float(o3d_result.fitness),
        inlier_rmse=float(o3d_result.inlier_rmse),
        correspondences_source=src_corr,
        correspondences_target=tgt_corr,
    )


def _feature_matches(src: Any, tgt: Any, src_fpfh: Any, tgt_fpfh: Any,
                     seed: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour FPFH matches source to target, (K, 3) ends each (outside the timing)."""
    from scipy.spatial import cKDTree

    src_points = np.asarray(src.points)
    tgt_points = np.asarray(tgt.points)
    src_desc = np.asarray(src_fpfh.data).T  # (Ns, 33)
    tgt_desc = np.asarray(tgt_fpfh.data).T  # (Nt, 33)
    if len(src_points) == 0 or len(tgt_points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    rows = np.arange(len(src_points))
    if len(rows) > MAX_REPORTED_MATCHES:
        rows = np.random.default_rng(seed).choice(rows, MAX_REPORTED_MATCHES, replace=False)
    _, nearest = cKDTree(tgt_desc).query(src_desc[rows], k=1)
    return src_points[rows], tgt_points[nearest]
