"""Point cloud preparation: grid subsampling, farthest point sampling, normals, pyramids."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

#: KD-tree query threads. One: the queries here are a few thousand points, where starting
#: threads costs more than it saves (measured: 0.9 s of 4 s per registration in lock waits).
WORKERS = 1


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Grid subsampling to voxel barycentres.

    :param points: (N, 3) float32 points [m].
    :param voxel_size: edge of the cubic voxel grid [m], > 0.
    :returns: (M, 3) float32 barycentres of the occupied voxels, M <= N, in a deterministic order
        (sorted by voxel key).
    """
    if len(points) == 0:
        return points.reshape(0, 3).astype(np.float32)
    keys = np.floor(points / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    # bincount sums per voxel several times faster than np.add.at.
    sums = np.stack([np.bincount(inverse, weights=points[:, d], minlength=len(counts))
                     for d in range(3)], axis=1)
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
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = start
    dist = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, count):
        chosen[i] = int(np.argmax(dist))
        np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1), out=dist)
    return chosen


def estimate_normals(points: np.ndarray, radius: float, *, max_neighbors: int = 100,
                     viewpoint: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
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
    """
    n = len(points)
    tree = cKDTree(points)
    k = int(min(max_neighbors, n))
    dist, idx = tree.query(points, k=k, distance_upper_bound=radius, workers=WORKERS)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    valid = np.isfinite(dist)  # (N, k), sorted by distance; padding index == n
    # Columns past the largest neighbour count are padding only.
    width = int(valid.any(axis=0).sum())
    valid, idx = valid[:, :width], idx[:, :width]
    count = valid.sum(axis=1)
    # Offsets from the query point (padding maps to the point itself, i.e. a zero offset).
    base = points.astype(np.float64)
    padded = np.vstack([base, np.zeros((1, 3))])
    offsets = padded[idx] - base[:, None]
    offsets[~valid] = 0.0
    c = np.maximum(count, 1)[:, None]
    mean = offsets.sum(axis=1) / c
    cov = (np.matmul(offsets.transpose(0, 2, 1), offsets) / c[..., None]
           - mean[:, :, None] * mean[:, None, :])
    evals, evecs = np.linalg.eigh(cov)  # ascending
    normals = evecs[:, :, 0]
    total = evals.sum(axis=1)
    variation = np.where(total > 0, evals[:, 0] / np.maximum(total, 1e-300), 1.0 / 3.0)
    view = points.mean(axis=0) if viewpoint is None else np.asarray(viewpoint, np.float64)
    flip = np.einsum('nd,nd->n', normals, view - points) < 0
    normals[flip] *= -1.0
    bad = count < 3
    normals[bad] = 0.0
    variation[bad] = 1.0 / 3.0
    return normals.astype(np.float32), variation.astype(np.float32)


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
    return float(np.linalg.eigvalsh(n.T @ n / len(n))[0])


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
