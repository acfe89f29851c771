"""Hypothesis scoring and local refinement."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .errors import MissingDependencyError
from .geometry import relative_motion
from .parallel import spare_threads, thread_map
from .pointcloud import WORKERS, plane_basis


def truncated_count_scores(hypotheses: np.ndarray, source: np.ndarray, target_tree: cKDTree,
                           tau: float, *, chunk: int = 64) -> np.ndarray:
    """Chamfer-like truncated score of each hypothesis.

    ``score(T) = 1/N sum_n 1[min_m |T p_n - q_m| < tau]``: the fraction of source points that land
    within ``tau`` of the target after applying T (one-sided truncated inlier count).

    :param hypotheses: (H, 4, 4) T_target_source candidates.
    :param source: (N, 3) source points [m] (the sparse level in the paper).
    :param target_tree: KD-tree of the target points [m].
    :param tau: truncation distance tau_0 [m].
    :returns: (H,) float64 scores in [0, 1].
    """
    src = source.astype(np.float64)

    def block(start: int) -> np.ndarray:
        # Blocks of hypotheses on the thread pool (KD-tree queries release the GIL).
        T = hypotheses[start:start + chunk]
        moved = np.einsum('hij,nj->hni', T[:, :3, :3], src) + T[:, None, :3, 3]
        dist, _ = target_tree.query(moved.reshape(-1, 3), k=1, distance_upper_bound=tau,
                                    workers=WORKERS)
        return np.isfinite(dist).reshape(len(T), -1).mean(axis=1)

    parts = thread_map(block, range(0, len(hypotheses), chunk))
    return np.concatenate(parts) if parts else np.empty(0)


def distinct_order(hypotheses: np.ndarray, scores: np.ndarray, *, rotation_deg: float,
                   translation: float, limit: int) -> np.ndarray:
    """Indices of the best-scoring hypotheses that are pairwise distinct, best first.

    Two hypotheses are the same pose when they differ by less than ``rotation_deg`` and less
    than ``translation`` [m].
    """
    chosen: list[int] = []
    for i in np.argsort(-scores, kind='stable'):
        if chosen:
            rot, trans = relative_motion(hypotheses[chosen], hypotheses[i][None])
            if np.any((rot < rotation_deg) & (trans < translation)):
                continue
        chosen.append(int(i))
        if len(chosen) == limit:
            break
    return np.asarray(chosen, dtype=np.int64)


def point_to_plane_icp(T_init: np.ndarray, moving: np.ndarray, fixed_tree: cKDTree,
                       fixed_points: np.ndarray, fixed_normals: np.ndarray, *,
                       max_distance: float, iterations: int = 30,
                       tolerance: float = 1e-6, axis: np.ndarray | None = None,
                       height: float | None = None, moving_normals: np.ndarray | None = None,
                       fixed_lines: np.ndarray | None = None) -> np.ndarray:
    """Point-to-plane ICP with a Cauchy robust kernel (Gauss-Newton on SE(3)), for one pose or
    a batch of poses refined independently.

    Minimises ``sum rho(n_q . (T p - q))`` over nearest neighbours ``q`` of ``T p`` closer than
    ``max_distance``. The planes come from the fixed cloud (the registrar's target: measured
    on camera frames against 16-beam maps, the map's planes converge more often than the
    camera's).

    A batch ``T_init`` (B, 4, 4) gives each pose its own iterations, its own stop (converged,
    or fewer than 6 matches) and its own nearest-neighbour cache, with the same result as B
    separate calls to the last bit; the poses that no cache serves yet share one KD-tree query
    per iteration, which keeps both cores busy where B small queries would not (the
    re-scoring's and the search's candidates).

    With ``axis`` (a (3,) direction in the fixed frame, e.g. gravity up) the updates turn only
    about that axis (4 degrees of freedom: yaw and translation), so the angle between ``axis``
    and any direction mapped by ``T`` stays what it was in ``T_init``. With ``height`` as well
    the translation moves only across ``axis`` (3 degrees of freedom: yaw and a horizontal
    shift), and the moving frame's origin is first put at ``height`` along ``axis``: a camera
    on a ground robot keeps its known height above the floor.

    :param T_init: (4, 4) initial transform mapping moving points into the fixed frame, or
        (B, 4, 4) for a batch.
    :param moving: (N, 3) moving points [m]; ``fixed_points`` (M, 3) [m] with (M, 3) unit
        ``fixed_normals`` (zero rows are ignored) and their KD-tree ``fixed_tree``.
    :param max_distance: correspondence gate [m]; the kernel scale is a third of it.
    :param height: with ``axis``: the coordinate [m] of the moving frame's origin along
        ``axis`` that the result keeps.
    :param moving_normals: (N, 3) unit normals of the moving points, with ``fixed_lines``
        (M, 3): the directions of the fixed points that lie on a line (zero rows elsewhere;
        :func:`~cross_pcr_ros.core.pointcloud.estimate_normals`). At such a point the plane is
        the moving point's, turned across the line (:func:`across_lines`).
    :returns: float64 refined transform(s), the shape of ``T_init``.
    :raises ValueError: ``height`` without ``axis``.
    """
    T_init = np.asarray(T_init)
    T = T_init.astype(np.float64).reshape(-1, 4, 4).copy()
    threads = spare_threads()
    if len(T) >= 2 and threads > 1:
        # Poses are refined independently: contiguous shares of the batch go to the thread
        # pool (inside it, each share runs on its thread as one batch).
        shares = np.array_split(np.arange(len(T)), min(threads, len(T)))
        refined = thread_map(lambda rows: point_to_plane_icp(
            T[rows], moving, fixed_tree, fixed_points, fixed_normals,
            max_distance=max_distance, iterations=iterations, tolerance=tolerance, axis=axis,
            height=height, moving_normals=moving_normals, fixed_lines=fixed_lines), shares)
        return np.concatenate(refined).reshape(T_init.shape)
    src = moving.astype(np.float64)
    has_normal = np.linalg.norm(fixed_normals, axis=1) > 0.5
    scale = max_distance / 3.0
    up = None if axis is None else np.asarray(axis, np.float64) / np.linalg.norm(axis)
    across = None
    if height is not None:
        if up is None:
            raise ValueError('point_to_plane_icp: height needs axis')
        T[:, :3, 3] += (float(height) - T[:, :3, 3] @ up)[:, None] * up
        across = plane_basis(up)  # (3, 2): the horizontal directions
    # A cache per pose (each moves at its own pace); the poses no cache serves yet share one
    # tree query.
    caches = [NearestCache(fixed_tree, max_distance) if iterations > 3 else None
              for _ in range(len(T))]
    active = list(range(len(T)))
    for _ in range(iterations):
        moved = {b: src @ T[b, :3, :3].T + T[b, :3, 3] for b in active}
        found = {b: None if caches[b] is None else caches[b].lookup(moved[b]) for b in active}
        pending = [b for b in active if found[b] is None]
        if pending:
            dist, idx = fixed_tree.query(np.concatenate([moved[b] for b in pending]), k=1,
                                         distance_upper_bound=max_distance, workers=WORKERS)
            for i, b in enumerate(pending):
                rows = slice(i * len(src), (i + 1) * len(src))
                found[b] = dist[rows], idx[rows]
        still = []
        for b in active:
            dist, idx = found[b]
            delta = _plane_step(moved[b], dist, idx, T[b, :3, :3], has_normal, fixed_points,
                                fixed_normals, scale, up, across, moving_normals, fixed_lines)
            if delta is None:
                continue  # too few matches, or a singular system: this pose stops here
            T[b] = _se3_exp(delta) @ T[b]
            if np.linalg.norm(delta) >= tolerance:
                still.append(b)
        active = still
        if not active:
            break
    return T.reshape(T_init.shape)


def _plane_step(moved: np.ndarray, dist: np.ndarray, idx: np.ndarray, rotation: np.ndarray,
                has_normal: np.ndarray, fixed_points: np.ndarray, fixed_normals: np.ndarray,
                scale: float, up: np.ndarray | None, across: np.ndarray | None,
                moving_normals: np.ndarray | None, fixed_lines: np.ndarray | None
                ) -> np.ndarray | None:
    """One Gauss-Newton step of :func:`point_to_plane_icp` for one pose: the (6,) twist
    ``(omega, tau)`` to apply on the left, or None with fewer than 6 matches or a singular
    system. ``moved`` (N, 3): the moving points under the pose (its ``rotation`` (3, 3)), with
    their gated nearest fixed points ``dist``, ``idx`` (N,) as ``cKDTree.query`` gives them."""
    ok = np.isfinite(dist)
    ok[ok] &= has_normal[idx[ok]]
    if ok.sum() < 6:
        return None
    p = moved[ok]
    q = fixed_points[idx[ok]].astype(np.float64)
    n = fixed_normals[idx[ok]].astype(np.float64)
    if fixed_lines is not None and moving_normals is not None:
        n = across_lines(n, fixed_lines[idx[ok]], moving_normals[ok] @ rotation.T)
    r = np.einsum('nd,nd->n', n, p - q)
    # d r / d (omega, tau) = [p x n, n]; the cross product written out (np.cross is slow).
    J = np.column_stack([p[:, 1] * n[:, 2] - p[:, 2] * n[:, 1],
                         p[:, 2] * n[:, 0] - p[:, 0] * n[:, 2],
                         p[:, 0] * n[:, 1] - p[:, 1] * n[:, 0], n])
    if up is not None:
        # d r / d theta for a turn theta about the axis: (p x n) . axis.
        J = np.column_stack([J[:, :3] @ up, J[:, 3:] if across is None else n @ across])
    w = 1.0 / (1.0 + (r / scale) ** 2)
    H = J.T @ (J * w[:, None])
    g = J.T @ (w * r)
    try:
        delta = -np.linalg.solve(H + 1e-9 * np.eye(len(H)), g)
    except np.linalg.LinAlgError:
        return None
    if up is not None:
        # A turn about the axis through the origin and a shift across it keep the height.
        shift = delta[1:] if across is None else across @ delta[1:]
        delta = np.concatenate([delta[0] * up, shift])
    return delta


class NearestCache:
    """Exact gated nearest neighbours of a point set that moves a little between queries.

    An ICP near convergence moves its points by millimetres per iteration, so their nearest
    fixed points rarely change. The cache keeps the ``k`` nearest fixed points of every moving
    point at an anchor position; a later query searches only those. It is exact: a fixed point
    outside the cache was at least ``reach`` from the anchor (the k-th cached distance, or the
    search bound when fewer were found), so after a shift ``s`` it is at least ``reach - s``
    away, and the cached answer stands wherever it is no farther than that (or, for "none
    within the gate", wherever the gate is). Points where it is not are queried again. A
    cache costs about two plain queries to build, so it is built only while the points move
    slowly (median step under ``slow_step``); while they move fast (a pose still sliding),
    queries go to the tree directly.

    :param tree: KD-tree of the (M, 3) fixed points.
    :param max_distance: gate [m]: neighbours beyond it are reported as missing.
    :param k: cached neighbours per point.
    :param bound: search bound of the cache [m], > ``max_distance`` (default 1.5 x the gate).
    :param slow_step: median step between queries [m] under which a cache is built (default
        a tenth of the gate).
    """

    #: Share of points needing a fresh query above which the cache is dropped.
    STALE_SHARE = 0.25

    def __init__(self, tree: cKDTree, max_distance: float, *, k: int = 6,
                 bound: float | None = None, slow_step: float | None = None) -> None:
        self._tree = tree
        self._gate = float(max_distance)
        self._k = int(min(k, tree.n))
        self._bound = 1.5 * self._gate if bound is None else float(bound)
        if not self._bound > self._gate:
            raise ValueError(f'bound {self._bound:g} must exceed the gate {self._gate:g}')
        self._slow = 0.1 * self._gate if slow_step is None else float(slow_step)
        self._anchor: np.ndarray | None = None
        self._last: np.ndarray | None = None
        self.rebuilds = 0

    def _rebuild(self, moved: np.ndarray) -> None:
        dist, idx = self._tree.query(moved, k=self._k, distance_upper_bound=self._bound,
                                     workers=WORKERS)
        dist, idx = dist.reshape(len(moved), -1), idx.reshape(len(moved), -1)
        found = np.isfinite(dist)
        self._anchor = moved.copy()
        self._idx = np.where(found, idx, -1)
        # Candidates as three contiguous (N, k) coordinate tables (faster than (N, k, 3) rows);
        # missing slots sit far away, so they never win.
        picked = self._tree.data[np.minimum(idx, self._tree.n - 1)]
        self._cand = [np.where(found, picked[..., d], 1e30) for d in range(3)]
        self._reach = np.where(found[:, -1], dist[:, -1], self._bound)
        self.rebuilds += 1

    def query(self, moved: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest fixed point of each (N, 3) moving point within the gate.

        :returns: (N,) distances (inf where none within the gate) and (N,) indices (M there),
            as ``cKDTree.query(moved, k=1, distance_upper_bound=max_distance)`` returns them.
        """
        answer = self.lookup(moved)
        if answer is None:
            answer = self._tree.query(moved, k=1, distance_upper_bound=self._gate,
                                      workers=WORKERS)
        return answer

    def lookup(self, moved: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """:meth:`query`'s answer where the cache gives it, None where :meth:`query` would ask
        the tree for all points (they still move fast): the caller then asks the tree itself,
        e.g. in one call for several point sets. Either way the cache learns of ``moved``."""
        if self._last is not None and len(self._last) != len(moved):
            self._anchor = self._last = None
        if self._anchor is not None:
            answer = self._from_cache(moved)
            if answer is not None:
                self._last = moved.copy()
                return answer
            self._anchor = None
        slow = (self._last is not None
                and np.median(np.linalg.norm(moved - self._last, axis=1)) < self._slow)
        self._last = moved.copy()
        if slow:
            self._rebuild(moved)
            answer = self._from_cache(moved)
            if answer is not None:  # always, but for rounding when k-th == nearest
                return answer
            self._anchor = None
        return None

    def _from_cache(self, moved: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        step = moved - self._anchor
        shift = np.sqrt(np.einsum('nd,nd->n', step, step))
        d2 = np.square(self._cand[0] - moved[:, 0:1])
        d2 += np.square(self._cand[1] - moved[:, 1:2])
        d2 += np.square(self._cand[2] - moved[:, 2:3])
        slot = np.argmin(d2, axis=1)
        rows = np.arange(len(moved))
        best = np.sqrt(d2[rows, slot])
        safe = np.minimum(best, self._gate) <= self._reach - shift
        if (~safe).mean() > self.STALE_SHARE:
            return None
        inside = best < self._gate
        dist = np.where(inside, best, np.inf)
        idx = np.where(inside, self._idx[rows, slot], self._tree.n)
        redo = np.flatnonzero(~safe)
        if len(redo):
            dist[redo], idx[redo] = self._tree.query(moved[redo], k=1,
                                                     distance_upper_bound=self._gate,
                                                     workers=WORKERS)
        return dist, idx


def gicp(T_init: np.ndarray, moving: np.ndarray, fixed: np.ndarray, *, max_distance: float,
         iterations: int = 30, neighbor_radius: float) -> np.ndarray:
    """Generalized ICP through Open3D (plane-to-plane), for users who prefer it.

    :returns: (4, 4) refined transform; ``T_init`` itself when Open3D's answer is not finite
        (singular covariances on noise-free planes).
    """
    try:
        import open3d as o3d
    except ImportError as exc:  # pragma: no cover - open3d is a declared dependency
        raise MissingDependencyError('refinement.method=gicp needs open3d: '
                                     'pip install open3d==0.20.0') from exc
    reg = o3d.pipelines.registration

    def cloud(points: np.ndarray) -> 'o3d.geometry.PointCloud':
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        pc.estimate_covariances(o3d.geometry.KDTreeSearchParamHybrid(neighbor_radius, 30))
        return pc

    result = reg.registration_generalized_icp(
        cloud(moving), cloud(fixed), max_distance, T_init,
        reg.TransformationEstimationForGeneralizedICP(),
        reg.ICPConvergenceCriteria(max_iteration=iterations))
    T = np.asarray(result.transformation, dtype=np.float64)
    # On noise-free planes the covariances are singular and Open3D can return NaN: the pose
    # then stays where it was.
    return T if np.isfinite(T).all() else np.asarray(T_init, dtype=np.float64).copy()


def _se3_exp(delta: np.ndarray) -> np.ndarray:
    """Exponential map of a twist ``(omega, tau)`` (rotation vector first)."""
    omega, tau = delta[:3], delta[3:]
    theta = np.linalg.norm(omega)
    K = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    if theta < 1e-12:
        R = np.eye(3) + K
        V = np.eye(3) + 0.5 * K
    else:
        a = np.sin(theta) / theta
        b = (1 - np.cos(theta)) / theta ** 2
        c = (1 - a) / theta ** 2
        R = np.eye(3) + a * K + b * K @ K
        V = np.eye(3) + b * K + c * K @ K
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = V @ tau
    return T


#: Nearest rays the free-space test compares a target point with, at most.
SILHOUETTE_RAYS = 12


class FreeSpaceTest:
    """The observed rays of a single-viewpoint source scan, built once to test many poses.

    The source is taken to be one scan from its frame origin (a depth camera frame, one LiDAR
    sweep): every source point certifies that the ray from the origin to it is empty. A target
    point moved into the source frame that lies on such a ray, more than ``margin`` in front of
    the observed surface, would have been seen: the pose is then wrong. Plane-aligned but wrong
    poses (a 180 degree flip in a box room) collect such violations from furniture and walls,
    even when their overlap looks as good as the truth's.

    A point next to a silhouette is a weak witness: rays just beside a foreground object hit
    the background, so a map point on the object's edge (shifted a little by noise) looks like
    a violation of the truth. ``violation(..., spare_silhouettes=True)`` counts a point only
    when every ray within ``silhouette_tolerance`` passes behind it (one ray on the foreground
    clears it). The re-scoring uses that, so that the truth does not lose to a wrong pose over
    its edges; the acceptance check keeps the strict count (on the tuning and test views the
    spared count let wrong poses of box rooms pass its threshold).

    :param source: (N, 3) source points in the source (sensor) frame [m].
    :param angular_tolerance: chord distance between unit ray directions that counts as the
        same ray (0.02 is about 1.1 degrees); a target point needs two such rays to be tested.
    :param silhouette_tolerance: chord distance of the rays that must all pass behind a tested
        point for it to violate (at least ``angular_tolerance``; up to
        :data:`SILHOUETTE_RAYS` nearest rays are looked at).
    :param min_range: points closer than this to the origin [m] are ignored.
    """

    def __init__(self, source: np.ndarray, *, angular_tolerance: float = 0.02,
                 silhouette_tolerance: float = 0.04, min_range: float = 0.1) -> None:
        src = np.asarray(source, dtype=np.float64).reshape(-1, 3)
        r_s = np.linalg.norm(src, axis=1)
        ok = r_s > min_range
        self._ranges = r_s[ok]
        self._rays = cKDTree(src[ok] / self._ranges[:, None]) if ok.sum() >= 3 else None
        if self._rays is not None:
            # Box around the ray directions, widened by the tolerance: a direction outside it
            # is farther than the tolerance from every ray (a camera sees a small part of the
            # sphere, so most of a map is skipped without a query).
            self._lo = self._rays.mins - angular_tolerance
            self._hi = self._rays.maxes + angular_tolerance
        self._tolerance = angular_tolerance
        self._silhouette = max(silhouette_tolerance, angular_tolerance)
        self._min_range = min_range

    def violation(self, T_target_source: np.ndarray, target: np.ndarray, *,
                  margin: float, spare_silhouettes: bool = False) -> tuple[float, int]:
        """Violation fraction among target points that fall on an observed ray, and that number.

        :param T_target_source: (4, 4) hypothesis.
        :param target: (M, 3) target points in the target frame [m].
        :param margin: depth tolerance in front of the observed surface [m].
        :param spare_silhouettes: a tested point violates only when every ray within
            ``silhouette_tolerance`` passes behind it (else: the up to 4 rays within
            ``angular_tolerance``).
        """
        if self._rays is None:
            return 0.0, 0
        T_inv = np.linalg.inv(T_target_source)
        moved = np.asarray(target, dtype=np.float64) @ T_inv[:3, :3].T + T_inv[:3, 3]
        r_m = np.linalg.norm(moved, axis=1)
        keep = r_m > self._min_range
        moved, r_m = moved[keep], r_m[keep]
        direction = moved / r_m[:, None]
        near = np.all((direction >= self._lo) & (direction <= self._hi), axis=1)
        direction, r_m = direction[near], r_m[near]
        k = min(SILHOUETTE_RAYS if spare_silhouettes else 4, len(self._ranges))
        reach = self._silhouette if spare_silhouettes else self._tolerance
        dist, idx = self._rays.query(direction, k=k, distance_upper_bound=reach,
                                     workers=WORKERS)
        if k == 1:
            dist, idx = dist[:, None], idx[:, None]
        on_ray = np.count_nonzero(dist <= self._tolerance, axis=1) >= 2
        if not on_ray.any():
            return 0.0, 0
        # Every ray around the point must pass well behind it: a single ray next to a silhouette
        # may hit the background while the point sits on the foreground object.
        ranges = np.where(np.isfinite(dist), self._ranges[np.minimum(idx, len(self._ranges) - 1)],
                          np.inf)[on_ray]
        in_front = (ranges > r_m[on_ray, None] + margin).all(axis=1)
        return float(in_front.mean()), int(on_ray.sum())


#: cos of the largest angle between a source normal and the noisy normal of the target line it
#: meets for the source's plane to be taken (45 deg).
LINE_AGREEMENT = float(np.cos(np.radians(45.0)))


def across_lines(normals: np.ndarray, lines: np.ndarray, mapped: np.ndarray) -> np.ndarray:
    """Target normals, with those of target points on a line replaced by the source's.

    A point on a line (one LiDAR ring across a floor) has no normal of its own: any direction
    across the line fits it. The source normal mapped into the target frame, less its component
    along the line, is the plane both share. Where the source normal runs along the line, or
    differs from the line's own (noisy) normal by more than 45 deg, the target's normal stays.

    :param normals: (N, 3) target normals of the matched points; ``lines``: (N, 3) their line
        directions (zero rows: not on a line); ``mapped``: (N, 3) the matched source normals
        in the target frame.
    :returns: (N, 3) float64 normals.
    """
    on = np.flatnonzero(np.any(lines != 0, axis=1))
    if not len(on):
        return normals
    out = np.array(normals, dtype=np.float64)
    d = lines[on].astype(np.float64)
    m = np.asarray(mapped, dtype=np.float64)[on]
    across = m - np.einsum('ij,ij->i', m, d)[:, None] * d
    size = np.linalg.norm(across, axis=1)
    # Across the line (within 60 deg), and of the same family of surface as the line's noisy
    # normal: a ring on a floor also fits a wall point at the corner, whose plane it is not.
    keep = (size > 0.5) & (np.abs(np.einsum('ij,ij->i', m, out[on])) > LINE_AGREEMENT)
    out[on[keep]] = across[keep] / size[keep, None]
    return out


def surface_fitness(T_target_source: np.ndarray, points: np.ndarray, normals: np.ndarray,
                    target_tree: cKDTree, target_normals: np.ndarray, *, radius: float,
                    distance: float, max_angle_deg: float,
                    weights: np.ndarray | None = None,
                    target_lines: np.ndarray | None = None) -> float:
    """Share of source points that land on a target surface (by weight, with ``weights``).

    A moved source point counts when its nearest target point is within ``radius``, its
    distance to that point's tangent plane is under ``distance`` and the two normals differ by
    less than ``max_angle_deg`` (sign-free). Against a sparse LiDAR map the plane distance
    bridges the gaps between rings, which a point-to-point inlier count reads as misses, and
    the normal test refuses points that only cross a surface.

    :param points: (N, 3) source points [m]; ``normals``: (N, 3) their unit normals.
    :param target_tree: KD-tree of the target points; ``target_normals``: their unit normals.
    :param weights: (N,) non-negative weights of the points (default: all 1); the result is the
        weight of the points on a surface over the total weight.
    :param target_lines: (M, 3) line directions of the target points (zero rows: not on a
        line); a point on one takes its plane from the source (:func:`across_lines`).
    """
    R, t = T_target_source[:3, :3], T_target_source[:3, 3]
    moved = np.asarray(points, dtype=np.float64) @ R.T + t
    dist, idx = target_tree.query(moved, k=1, distance_upper_bound=radius, workers=WORKERS)
    found = np.isfinite(dist)
    if not found.any():
        return 0.0
    idx = idx[found]
    n_t = target_normals[idx]
    mapped = np.asarray(normals, np.float64)[found] @ R.T
    if target_lines is not None:
        n_t = across_lines(n_t, target_lines[idx], mapped)
    offset = moved[found] - target_tree.data[idx]
    plane = np.abs(np.einsum('ij,ij->i', offset, n_t))
    agree = np.abs(np.einsum('ij,ij->i', mapped, n_t))
    on = (plane < distance) & (agree > np.cos(np.radians(max_angle_deg)))
    if weights is None:
        return float(on.sum() / len(moved))
    weights = np.asarray(weights, dtype=np.float64)
    total = float(weights.sum())
    return float(weights[found][on].sum() / total) if total > 0 else 0.0

