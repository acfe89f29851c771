"""Point cloud preparation: grid subsampling, farthest point sampling, normals, pyramids."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.spatial import cKDTree

from .parallel import thread_map

#: KD-tree query threads. One: the queries here are a few thousand points, where starting
#: threads costs more than it saves (measured: 0.9 s of 4 s per registration in lock waits).
WORKERS = 1
#: Threads of the few large queries (hundreds of neighbours per point): all cores, where the
#: work per point far outweighs the start-up (measured: 119 -> 62 ms on 2 cores).
LARGE_QUERY_WORKERS = -1

#: Clouds larger than this get their neighbour pairs in row chunks of this size in
#: :func:`estimate_normals` (bounds the pair list's memory).
NORMAL_CHUNK_ROWS = 20000

#: :func:`voxel_downsample` counts voxels on the full grid of the cloud's bounding box (no sort)
#: when the grid has at most this many cells per input point, else it sorts the voxel keys.
DENSE_GRID_CELLS_PER_POINT = 8

#: Covariances per block of :func:`estimate_normals`' eigen-decompositions.
EIGH_BLOCK = 2048

# Upper-triangle entries of a 3 x 3 covariance, in the column order of the moment tables.
_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def open3d_or_none():
    """The ``open3d`` module, or None when it is not installed. The first call imports it (about
    a second on a 2-core machine): :class:`~cross_pcr_ros.core.registrar.Registrar` makes that
    call when it is built, so that no registration pays for the import."""
    try:
        import open3d
    except ImportError:
        return None
    return open3d


def radius_knn(points: np.ndarray, k: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest neighbours within ``radius`` of every point of a cloud, itself included.

    The same table as ``cKDTree(points).query(points, k, distance_upper_bound=radius)``, from
    Open3D's multi-threaded hybrid search when Open3D is installed (1.7 times faster on 2 cores
    for a few thousand points with hundreds of neighbours each), from the KD-tree otherwise.
    Neighbours at equal distance may come in another order.

    :param points: (N, 3) points [m].
    :param k: neighbours per point, >= 1.
    :param radius: search radius [m].
    :returns: (N, k) float64 distances [m] (``inf`` in unused slots, nearest first) and (N, k)
        int64 indices (``N`` in unused slots).
    """
    n = len(points)
    o3d = open3d_or_none()
    if o3d is None or n == 0:
        dist, idx = cKDTree(points).query(points, k=k, distance_upper_bound=radius,
                                          workers=LARGE_QUERY_WORKERS)
        return dist.reshape(n, k), idx.reshape(n, k)
    data = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float64))
    search = o3d.core.nns.NearestNeighborSearch(data)
    search.hybrid_index(float(radius))
    idx, sq_dist, _ = search.hybrid_search(data, float(radius), int(k))
    idx, sq_dist = idx.numpy().astype(np.int64), sq_dist.numpy()
    missing = idx < 0
    idx[missing] = n
    dist = np.sqrt(sq_dist)
    dist[missing] = np.inf
    return dist, idx


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Grid subsampling to voxel barycentres.

    :param points: (N, 3) float32 points [m].
    :param voxel_size: edge of the cubic voxel grid [m], > 0.
    :returns: (M, 3) float32 barycentres of the occupied voxels, M <= N, in a deterministic order
        (sorted by voxel key).
    """
    if len(points) == 0:
        return points.reshape(0, 3).astype(np.float32)
    # Coordinates as three contiguous rows: reductions over the long axis of an (N, 3) array
    # are strided and several times slower.
    columns = np.ascontiguousarray(points.T)
    keys = np.floor(columns / voxel_size).astype(np.int64)
    keys -= keys.min(axis=1, keepdims=True)
    dims = keys.max(axis=1) + 1
    cells = float(np.prod(dims, dtype=np.float64))
    # One flat int64 key per voxel, unless it would wrap (a small voxel and a far stray).
    flat = None if cells >= 2.0 ** 63 else (keys[0] * dims[1] + keys[1]) * dims[2] + keys[2]
    if flat is None:
        # The voxels of the three keys themselves, in the same key order.
        _, inverse, counts = np.unique(keys, axis=1, return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)
    elif cells <= DENSE_GRID_CELLS_PER_POINT * len(points):
        # A depth frame's box holds few cells per point: mark the occupied cells on the grid
        # itself and number them in key order, as the sort below does, in linear time (5 bytes
        # per cell, about what the sort needs per point).
        occupied = np.zeros(int(cells), dtype=bool)
        occupied[flat] = True
        rank = np.cumsum(occupied, dtype=np.int32 if cells < 2**31 else np.int64)
        inverse = rank[flat] - 1
        counts = np.bincount(inverse)
    else:
        _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    # bincount sums per voxel several times faster than np.add.at.
    sums = np.stack([np.bincount(inverse, weights=c, minlength=len(counts)) for c in columns],
                    axis=1)
    return (sums / counts[:, None]).astype(np.float32)


def farthest_point_sampling(points: np.ndarray, count: int, *, start: int = 0) -> np.ndarray:
    """Indices of ``count`` points picked by farthest point sampling (greedy, exact).

    :param points: (N, 3) points.
    :param count: number of samples; all indices are returned when ``count >= N``.
    :param start: index of the first sample.
    :returns: (min(count, N),) int64 indices.
    """
    n = len(points)
    if count >= n:
        return np.arange(n)
    # Squared distances on float64 coordinate columns, updated in place: no temporaries per
    # step (the loop runs ``count`` times over all points).
    x, y, z = np.asarray(points, dtype=np.float64).T.copy()
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = start
    nearest = (x - x[start]) ** 2 + (y - y[start]) ** 2 + (z - z[start]) ** 2
    step, tmp = np.empty_like(nearest), np.empty_like(nearest)
    for i in range(1, count):
        j = int(np.argmax(nearest))
        chosen[i] = j
        np.subtract(x, x[j], out=step)
        np.square(step, out=step)
        for axis in (y, z):
            np.subtract(axis, axis[j], out=tmp)
            np.square(tmp, out=tmp)
            step += tmp
        np.minimum(nearest, step, out=nearest)
    return chosen


def estimate_normals(points: np.ndarray, radius: float, *, max_neighbors: int = 100,
                     viewpoint: np.ndarray | None = None,
                     line_linearity: float | None = None) -> tuple[np.ndarray, ...]:
    """Radius-neighbourhood PCA normals, oriented towards a viewpoint.

    Radius (not k-nearest) neighbourhoods keep the support the same size on a dense camera cloud
    and a sparse, ring-structured LiDAR cloud.

    :param points: (N, 3) float32 points [m].
    :param radius: neighbourhood radius [m].
    :param max_neighbors: cap on neighbours per point (nearest kept).
    :param viewpoint: (3,) point the normals face; ``None`` = the cloud centroid.
    :returns: (N, 3) float32 unit normals and (N,) float32 planarity-free "surface variation"
        lambda_min / sum(lambda) (0 flat, 1/3 isotropic); points with fewer than 3 neighbours
        get a zero normal and variation 1/3.
    :param line_linearity: when given, a third (N, 3) float32 array is returned: the unit
        direction of every point whose neighbourhood is a line, ``1 - lambda_mid / lambda_max``
        at least ``line_linearity`` (one ring of a spinning LiDAR on a floor: its normal is
        any direction across the ring, and PCA picks one by noise), zero rows elsewhere.
    """
    n = len(points)
    if n == 0:
        empty = (np.zeros((0, 3), np.float32), np.zeros(0, np.float32))
        return empty if line_linearity is None else empty + (np.zeros((0, 3), np.float32),)
    tree = cKDTree(points)
    # Raw moments (count, sum x, sum x x^T) of every radius neighbourhood, the point itself
    # included, as one sparse product A @ F of the 0/1 adjacency with per-point moments: no
    # per-pair temporaries. Coordinates are centred on the cloud, so the cancellation in
    # E[x x^T] - E[x] E[x]^T stays near 1e-16 * extent^2 (1e-12 m^2 for a 100 m map), far below
    # the variance of any real surface. Rows over the cap are redone below with their nearest.
    base = points.astype(np.float64) - points.mean(axis=0, dtype=np.float64)
    moments = np.empty((n, 10))
    moments[:, 0] = 1.0
    moments[:, 1:4] = base
    for k, (a, b) in enumerate(_PAIRS):
        moments[:, 4 + k] = base[:, a] * base[:, b]
    if n <= NORMAL_CHUNK_ROWS:
        # Each unordered pair once; the adjacency is its upper triangle plus the transpose.
        # In coordinate form: a CSR conversion would sort the pairs, which costs more than the
        # products.
        pairs = tree.query_pairs(radius, output_type='ndarray')
        upper = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        sums = moments + upper @ moments + upper.T @ moments
    else:
        # Large clouds: the adjacency in row chunks bounds the pair list's memory.
        sums = np.empty_like(moments)
        for lo in range(0, n, NORMAL_CHUNK_ROWS):
            rows = slice(lo, min(n, lo + NORMAL_CHUNK_ROWS))
            pairs = cKDTree(points[rows]).sparse_distance_matrix(tree, radius,
                                                                 output_type='ndarray')
            block = coo_matrix((np.ones(len(pairs)), (pairs['i'], pairs['j'])),
                               shape=(rows.stop - lo, n))
            sums[rows] = block @ moments
    count = np.rint(sums[:, 0]).astype(np.int64)
    s1, s2 = sums[:, 1:4], sums[:, 4:]
    over = np.flatnonzero(count > max_neighbors)
    padded = np.vstack([moments, np.zeros((1, 10))]) if len(over) else None  # missing: zeros
    # Too many neighbours: keep the nearest max_neighbors, as a k-nearest query does, in row
    # chunks of about two million neighbour slots.
    step = max(1, 2_000_000 // int(max_neighbors))
    for lo in range(0, len(over), step):
        rows = over[lo:lo + step]
        dist, idx = tree.query(points[rows], k=int(max_neighbors), distance_upper_bound=radius,
                               workers=WORKERS)
        dist, idx = dist.reshape(len(rows), -1), idx.reshape(len(rows), -1)
        picked = padded[idx]
        count[rows] = np.isfinite(dist).sum(axis=1)
        s1[rows] = picked[..., 1:4].sum(axis=1)
        s2[rows] = picked[..., 4:].sum(axis=1)
    c = np.maximum(count, 1)[:, None]
    mean = s1 / c
    second = s2 / c
    cov = np.empty((n, 3, 3))
    for k, (a, b) in enumerate(_PAIRS):
        cov[:, a, b] = cov[:, b, a] = second[:, k] - mean[:, a] * mean[:, b]
    # Ascending; blocks of matrices on the thread pool (LAPACK releases the GIL).
    parts = thread_map(np.linalg.eigh, [cov[lo:lo + EIGH_BLOCK] for lo in range(0, n, EIGH_BLOCK)])
    evals = np.concatenate([part[0] for part in parts])
    evecs = np.concatenate([part[1] for part in parts])
    evals = np.maximum(evals, 0.0)  # rounding can leave a flat patch's smallest just below 0
    normals = evecs[:, :, 0]
    total = evals.sum(axis=1)
    variation = np.where(total > 0, evals[:, 0] / np.maximum(total, 1e-300), 1.0 / 3.0)
    view = points.mean(axis=0) if viewpoint is None else np.asarray(viewpoint, np.float64)
    flip = np.einsum('nd,nd->n', normals, view - points) < 0
    normals[flip] *= -1.0
    bad = count < 3
    normals[bad] = 0.0
    variation[bad] = 1.0 / 3.0
    out = (normals.astype(np.float32), variation.astype(np.float32))
    if line_linearity is None:
        return out
    spread = evals[:, 2]
    linear = (spread > 0) & ~bad
    linear[linear] = (1.0 - evals[linear, 1] / spread[linear]) >= line_linearity
    lines = np.where(linear[:, None], evecs[:, :, 2], 0.0)
    return out + (lines.astype(np.float32),)


def normal_degeneracy(normals: np.ndarray) -> float:
    """Smallest eigenvalue of mean(n n^T) over unit normals (0: all parallel, 1/3: isotropic).

    A low value means the surfaces seen constrain translation poorly along some direction (a
    single wall, or a floor-wall corner).

    :param normals: (N, 3) normals; zero rows are ignored.
    """
    good = np.linalg.norm(normals, axis=1) > 0.5
    if good.sum() < 3:
        return 0.0
    n = normals[good].astype(np.float64)
    # At least 0: the matrix is positive semi-definite, and eigvalsh's rounding can read a
    # flat view's -1e-17 (said as "-0.000" in a reason).
    return max(float(np.linalg.eigvalsh(n.T @ n / len(n))[0]), 0.0)


#: Normals (an even subset) ``dominant_axes`` counts and draws its candidate axes from.
AXIS_COUNT_NORMALS = 2000
AXIS_CANDIDATES = 300


def dominant_axes(normals: np.ndarray, *, tolerance_deg: float = 10.0) -> np.ndarray:
    """Three orthogonal directions most normals align with (sign-free): a room's floor/ceiling
    and wall directions (a Manhattan frame).

    The first axis is the normal direction with the most normals within ``tolerance_deg`` of
    it (either sign), the second the same among directions perpendicular to the first, the
    third their cross product; each axis is the mean of the normals that voted for it.
    Candidates and counts come from evenly strided subsets of the normals, so the result is
    deterministic and costs O(300 x 2000) dot products.

    :param normals: (N, 3) normals; zero rows are ignored.
    :returns: (3, 3) unit axes as rows, most populated first; the identity when fewer than 3
        normals are usable.
    """
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    length = np.linalg.norm(n, axis=1)
    n = n[length > 0.5] / length[length > 0.5, None]
    if len(n) < 3:
        return np.eye(3)
    counted = n[::-(-len(n) // AXIS_COUNT_NORMALS)]
    cos = np.cos(np.radians(tolerance_deg))

    def best(candidates: np.ndarray) -> np.ndarray:
        votes = np.count_nonzero(np.abs(candidates @ counted.T) > cos, axis=1)
        axis = candidates[int(np.argmax(votes))]
        # The mean of the (sign-aligned) normals that voted for it, not one noisy normal.
        dots = counted @ axis
        voters = np.abs(dots) > cos
        if not voters.any():
            return axis
        mean = (np.sign(dots[voters])[:, None] * counted[voters]).sum(axis=0)
        return mean / np.linalg.norm(mean)

    first = best(n[::-(-len(n) // AXIS_CANDIDATES)])
    # Perpendicular parts of the normals within about 25 deg of perpendicular to the first axis
    # (the others are mostly the first axis's own surfaces, tilted by noise).
    perp = n - np.outer(n @ first, first)
    size = np.linalg.norm(perp, axis=1)
    keep = size > 0.9
    if keep.any():
        cand = perp[keep] / size[keep, None]
        second = best(cand[::-(-len(cand) // AXIS_CANDIDATES)])
        second -= (second @ first) * first
        second /= np.linalg.norm(second)
    else:
        # One plane only: any perpendicular direction.
        helper = np.eye(3)[int(np.argmin(np.abs(first)))]
        second = np.cross(first, helper)
        second /= np.linalg.norm(second)
    third = np.cross(first, second)
    return np.stack([first, second, third / np.linalg.norm(third)])


#: Candidate planes tried per plane found by :func:`largest_planes` (an even subset of points),
#: and the even subset of the remaining points their support is counted on.
PLANE_CANDIDATES = 150
PLANE_COUNT_POINTS = 2000


def largest_planes(points: np.ndarray, normals: np.ndarray, *, count: int, distance: float,
                   min_share: float = 0.1) -> np.ndarray:
    """Which points lie on the ``count`` largest planes of a cloud (a room's floor and walls).

    Greedy and deterministic: each round, the planes through an even subset of the remaining
    points (each point with its own normal) are candidates; the one with the most points of an
    even subset of the remaining ones within ``distance`` wins, is refitted by least squares to
    the remaining points within ``distance`` of it, takes those within ``distance`` of the refit,
    and is removed. A round whose plane holds fewer than ``min_share`` of all points ends the
    search. Cost: O(N) per round plus 150 x 2000 point-plane distances.

    :param points: (N, 3) points [m]; ``normals``: (N, 3) their unit normals (zero rows are
        not used as candidates).
    :param distance: plane thickness [m] (half-width of the band).
    :returns: (N,) bool, True on one of the planes found.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    on = np.zeros(len(P), dtype=bool)
    usable = np.linalg.norm(n, axis=1) > 0.5
    for _ in range(count):
        free = np.flatnonzero(~on)
        seeds = free[usable[free]]
        if len(free) < 3 or len(seeds) == 0:
            break
        seeds = seeds[::-(-len(seeds) // PLANE_CANDIDATES)]
        offsets = np.einsum('ij,ij->i', n[seeds], P[seeds])
        counted = P[free[::-(-len(free) // PLANE_COUNT_POINTS)]]
        support = np.count_nonzero(np.abs(counted @ n[seeds].T - offsets) < distance, axis=0)
        best = int(np.argmax(support))
        members = free[np.abs(P[free] @ n[seeds[best]] - offsets[best]) < distance]
        if len(members) >= 3:
            centre = P[members].mean(axis=0)
            normal = np.linalg.svd(P[members] - centre, full_matrices=False)[2][-1]
            members = free[np.abs((P[free] - centre) @ normal) < distance]
        if len(members) < min_share * len(P):
            break
        on[members] = True
    return on


#: Share of a map's points the lowest band must hold to be taken as its floor (:func:`floor_gaps`).
FLOOR_SHARE = 0.005
#: Share of the floor band's points whose normals must be within 30 deg of up.
FLOOR_NORMAL_SHARE = 0.3

#: Grid cells the footprint of :func:`floor_gaps` may span (the bound of its cost).
MAX_FILL_CELLS = 4_000_000


def floor_gaps(points: np.ndarray, normals: np.ndarray, up: np.ndarray, *, cell: float,
               close: float, thickness: float) -> tuple[np.ndarray, np.ndarray]:
    """Points where the floor of a level map has gaps: what a 16-beam map does not show.

    A spinning LiDAR's lowest beam meets the floor 2-6 m from where it stood, so a room's map
    holds its floor in a few arcs, while a camera at the truth sees much of it. The floor is
    the lowest band (``2 x thickness`` along ``up``) that holds :data:`FLOOR_SHARE` of the
    points, when at least :data:`FLOOR_NORMAL_SHARE` of its points have a normal within 30 deg
    of ``up`` (else there is no floor to fill). The map's footprint is the grid of ``cell``
    across ``up`` under every point above the floor, closed with a disc of radius ``close``
    and with its enclosed holes filled. The new points lie on the floor's median height, at
    the centres of the footprint's cells that no floor point is within a cell of, and where
    no point of the map lies under the floor (within a cell: a floor lower there, or a slope).

    :param points: (N, 3) points [m]; ``normals``: (N, 3) their unit normals.
    :param up: (3,) unit up of the map.
    :param cell: grid cell [m]; ``close``: closing radius [m]; ``thickness``: half-width [m]
        of the floor band.
    :returns: (M, 3) float32 new points [m] and (M, 3) float32 normals (``up``); none for
        fewer than 3 points, no floor, or a footprint of more than :data:`MAX_FILL_CELLS`
        cells (a whole city's map at a fine voxel: crop it).
    """
    from scipy import ndimage
    none = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    if len(P) < 3:
        return none
    h = P @ up
    bins = np.floor((h - h.min()) / (2 * thickness)).astype(np.int64)
    counts = np.bincount(bins)
    full = np.flatnonzero(counts >= FLOOR_SHARE * len(P))
    if not len(full):
        return none
    level = float(np.median(h[bins == full[0]]))
    on_floor = np.abs(h - level) < thickness
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)[on_floor]
    if np.mean(np.abs(n @ up) > np.cos(np.radians(30.0))) < FLOOR_NORMAL_SHARE:
        return none
    basis = plane_basis(up)
    uv = P @ basis
    reach = max(int(np.ceil(close / cell)), 0)
    pad = reach + 2
    low = uv.min(axis=0) - pad * cell
    ij = np.floor((uv - low) / cell).astype(np.int64)
    shape = ij.max(axis=0) + pad + 1
    if np.prod(shape) > MAX_FILL_CELLS:
        return none

    def grid(mask: np.ndarray) -> np.ndarray:
        out = np.zeros(shape, dtype=bool)
        out[ij[mask, 0], ij[mask, 1]] = True
        return out

    yy, xx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
    disc = yy ** 2 + xx ** 2 <= reach ** 2
    footprint = ndimage.binary_fill_holes(
        ndimage.binary_closing(grid(h > level - thickness), structure=disc))
    taken = ndimage.binary_dilation(grid(on_floor) | grid(h <= level - thickness),
                                    structure=np.ones((3, 3), dtype=bool))
    gaps = np.argwhere(footprint & ~taken)
    if not len(gaps):
        return none
    at = (gaps + 0.5) * cell + low
    new = at @ basis.T + level * up
    return new.astype(np.float32), np.repeat(up[None], len(new), axis=0).astype(np.float32)


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal directions perpendicular to the unit ``normal`` (3,)."""
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    first = np.cross(normal, helper)
    first /= np.linalg.norm(first)
    return np.column_stack([first, np.cross(normal, first)])


def build_pyramid(points: np.ndarray, voxel_size: float, num_levels: int) -> list[np.ndarray]:
    """Multi-level voxel pyramid: level l is grid-subsampled at ``voxel_size * 2**l``.

    :param points: (N, 3) float32 points [m].
    :returns: list of ``num_levels`` (N_l, 3) float32 arrays, densest first.
    """
    levels = []
    current = points
    for level in range(num_levels):
        current = voxel_downsample(current, voxel_size * 2 ** level)
        levels.append(current)
    return levels


def cap_points(points: np.ndarray, cap: int, rng: np.random.Generator) -> np.ndarray:
    """Random subset of at most ``cap`` points (order preserved), for bounded cost."""
    if len(points) <= cap:
        return points
    keep = np.sort(rng.choice(len(points), size=cap, replace=False))
    return points[keep]
