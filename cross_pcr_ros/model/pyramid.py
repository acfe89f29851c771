"""Neighbour tables of one cloud's voxel pyramid, as torch tensors for the network.

The core builds the pyramid itself (grid subsampling and point caps: see
:func:`cross_pcr_ros.core.pointcloud.build_pyramid`); this module only adds what the KPConv
layers need, built on the CPU with scipy k-d trees (no Python loop over points) and then moved
to the device.

Every radius table is truncated to a neighbour limit (nearest kept) and padded with a *shadow
index* equal to the number of support points; the KPConv layers append a far shadow point with
zero features so padded entries contribute nothing. Columns that are shadow for every query are
cut, so a table is ``(M, K)`` with ``K <= limit``.

One cloud per call (no batch dimension): a registration sees two clouds of very different sizes,
and the attention backbone works on one source and one target at a time.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree
import torch

DEFAULT_NEIGHBOR_LIMITS = (38, 36, 36, 38)


@dataclass(frozen=True, eq=False)
class PyramidTensors:
    """Points and neighbour tables of one cloud, level 0 the densest.

    With ``L`` levels, ``N_l`` points on level ``l`` and radius ``r_l = radius_factor *
    voxel_size * 2**l``:

    :ivar points: ``L`` tensors (N_l, 3) float32 [m].
    :ivar radii: ``L`` KPConv radii r_l [m].
    :ivar neighbors: ``L`` tensors (N_l, K) int64: radius-r_l neighbours of level l in level l;
        shadow index N_l.
    :ivar subsampling: ``L - 1`` tensors, entry l (N_{l+1}, K) int64: radius-r_l neighbours of
        level l+1 points among level l points (strided KPConv l -> l+1); shadow index N_l.
    :ivar upsampling: ``L - 1`` tensors, entry l (N_l,) int64: nearest level l+1 point of each
        level l point (nearest upsampling). Not radius bounded, so always valid even when the
        core has thinned the sparse level.
    :ivar fps_indices: ``L`` tensors (S_l,) int64: farthest point subset of level l (S_l =
        ceil(fps_ratio * N_l)), the sparser branch of a multi-density block.
    :ivar fps_neighbors: ``L`` tensors (N_l, K) int64: neighbours of level l points among the
        subset, radius ``sparse_radius_scale * r_l``; shadow index S_l.
    :ivar interp_indices: ``L - 1`` tensors, entry l (N_l, k) int64, k = min(3, N_{l+1}): the
        nearest level l+1 points of each level l point (3-NN feature propagation l+1 -> l).
    :ivar interp_weights: matching (N_l, k) float32 inverse distance weights, rows summing to 1.
    :ivar voxel_size: dense voxel [m].
    :ivar sparse_radius_scale: radius factor of the sparser branch.
    :ivar inputs: (N_0, C) float32 input features of the dense points, or ``None`` (the model
        then uses ones).
    """

    points: tuple[torch.Tensor, ...]
    radii: tuple[float, ...]
    neighbors: tuple[torch.Tensor, ...]
    subsampling: tuple[torch.Tensor, ...]
    upsampling: tuple[torch.Tensor, ...]
    fps_indices: tuple[torch.Tensor, ...]
    fps_neighbors: tuple[torch.Tensor, ...]
    interp_indices: tuple[torch.Tensor, ...]
    interp_weights: tuple[torch.Tensor, ...]
    voxel_size: float
    sparse_radius_scale: float
    inputs: torch.Tensor | None = None

    @property
    def num_levels(self) -> int:
        """Number of levels ``L``."""
        return len(self.points)

    @property
    def device(self) -> torch.device:
        """Device of the tensors."""
        return self.points[0].device

    def to(self, device: torch.device | str) -> PyramidTensors:
        """Copy of the tables on ``device`` (``self`` when already there)."""
        device = torch.device(device)
        if self.device == device:
            return self
        moved = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple) and value and isinstance(value[0], torch.Tensor):
                value = tuple(t.to(device) for t in value)
            elif isinstance(value, torch.Tensor):
                value = value.to(device)
            moved[f.name] = value
        return PyramidTensors(**moved)

    def __repr__(self) -> str:
        sizes = '/'.join(str(len(p)) for p in self.points)
        return f'PyramidTensors(points={sizes}, voxel_size={self.voxel_size:g}, ' \
               f'device={self.device})'


def radius_neighbors(queries: np.ndarray, supports: np.ndarray, radius: float,
                     limit: int, *, tree: cKDTree | None = None) -> np.ndarray:
    """Padded radius-neighbour table, nearest first.

    :param queries: (M, 3) points [m].
    :param supports: (N, 3) points [m].
    :param radius: search radius [m] (strict: neighbours at distance < radius).
    :param limit: at most this many neighbours per query (the nearest).
    :param tree: optional prebuilt tree of ``supports``.
    :returns: (M, K) int64, K <= limit, padded with the shadow index N; K >= 1.
    """
    n = len(supports)
    if len(queries) == 0 or n == 0:
        return np.full((len(queries), 1), n, dtype=np.int64)
    tree = cKDTree(supports) if tree is None else tree
    # A list of k always gives 2-D results, also for limit 1.
    _, idx = tree.query(queries, k=list(range(1, limit + 1)), distance_upper_bound=radius,
                        workers=_workers())
    idx = idx.astype(np.int64)
    counts = (idx < n).sum(axis=1)
    width = max(int(counts.max()), 1)
    return np.ascontiguousarray(idx[:, :width])


def farthest_point_sampling(points: np.ndarray, count: int) -> np.ndarray:
    """Greedy farthest point sampling from index 0 (exact, float32 squared distances).

    Per-coordinate buffers keep every step at a few in-place passes over N values.

    :param points: (N, 3) points.
    :param count: samples wanted.
    :returns: (min(count, N),) int64 indices.
    """
    n = len(points)
    if count >= n:
        return np.arange(n, dtype=np.int64)
    coords = [np.ascontiguousarray(points[:, axis], dtype=np.float32) for axis in range(3)]
    dist = np.full(n, np.inf, dtype=np.float32)
    sq = np.empty(n, dtype=np.float32)
    tmp = np.empty(n, dtype=np.float32)
    chosen = np.empty(count, dtype=np.int64)
    current = 0
    for i in range(count):
        chosen[i] = current
        sq.fill(0.0)
        for c in coords:
            np.subtract(c, c[current], out=tmp)
            tmp *= tmp
            sq += tmp
        np.minimum(dist, sq, out=dist)
        current = int(dist.argmax())
    return chosen


def knn_interpolation(queries: np.ndarray, supports: np.ndarray, k: int = 3,
                      *, tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Inverse distance weights of the k nearest supports (PointNet++ feature propagation).

    :param queries: (M, 3) points [m]; ``supports``: (N, 3) points [m], N >= 1.
    :returns: (M, k') int64 indices and (M, k') float32 weights summing to 1, k' = min(k, N).
    """
    k = min(k, len(supports))
    tree = cKDTree(supports) if tree is None else tree
    dist, idx = tree.query(queries, k=list(range(1, k + 1)), workers=_workers())
    weights = 1.0 / np.maximum(dist, 1e-8)
    weights /= weights.sum(axis=1, keepdims=True)
    return idx.astype(np.int64), weights.astype(np.float32)


def build_pyramid_tensors(levels: Sequence[np.ndarray], *, voxel_size: float,
                          radius_factor: float = 2.5,
                          neighbor_limits: Sequence[int] = DEFAULT_NEIGHBOR_LIMITS,
                          fps_ratio: float = 0.5, sparse_radius_scale: float = 1.26,
                          device: torch.device | str = 'cpu',
                          inputs: np.ndarray | None = None) -> PyramidTensors:
    """Neighbour tables of one cloud's pyramid.

    :param levels: ``L`` arrays (N_l, 3) [m], densest first, level l sampled at about
        ``voxel_size * 2**l`` (the core's pyramid; levels may be capped or thinned).
    :param voxel_size: dense-level voxel [m].
    :param radius_factor: KPConv radius in voxels of the level.
    :param neighbor_limits: neighbour cap per level (the last one repeats when ``L`` exceeds
        its length).
    :param fps_ratio: share of points kept by the farthest point subset of each level.
    :param sparse_radius_scale: radius factor of the sparser branch (1.26 = 2^(1/3) keeps the
        neighbour count in a volume for ratio 1/2).
    :param device: where the tensors go.
    :param inputs: optional (N_0, C) float32 input features of the dense points, carried along.
    :returns: the tables, on ``device``.
    """
    pts = [np.ascontiguousarray(p, dtype=np.float32).reshape(-1, 3) for p in levels]
    num_levels = len(pts)
    if num_levels < 1 or any(len(p) == 0 for p in pts):
        raise ValueError(f'build_pyramid_tensors: every level needs points, got sizes '
                         f'{[len(p) for p in pts]}')
    limits = list(neighbor_limits) + [neighbor_limits[-1]] * max(0, num_levels
                                                                  - len(neighbor_limits))
    radii = tuple(radius_factor * voxel_size * 2 ** level for level in range(num_levels))
    trees = [cKDTree(p) for p in pts]
    neighbors, subsampling, upsampling = [], [], []
    fps_indices, fps_neighbors, interp_indices, interp_weights = [], [], [], []
    for level in range(num_levels):
        p, r, limit = pts[level], radii[level], int(limits[level])
        neighbors.append(radius_neighbors(p, p, r, limit, tree=trees[level]))
        count = max(1, int(np.ceil(fps_ratio * len(p))))
        subset = farthest_point_sampling(p, count).astype(np.int64)
        fps_indices.append(subset)
        fps_neighbors.append(radius_neighbors(p, p[subset], sparse_radius_scale * r, limit))
        if level + 1 < num_levels:
            coarse = pts[level + 1]
            subsampling.append(radius_neighbors(coarse, p, r, limit, tree=trees[level]))
            idx, w = knn_interpolation(p, coarse, 3, tree=trees[level + 1])
            interp_indices.append(idx)
            interp_weights.append(w)
            upsampling.append(np.ascontiguousarray(idx[:, 0]))

    def tensors(arrays: list[np.ndarray]) -> tuple[torch.Tensor, ...]:
        return tuple(_tensor(a, device) for a in arrays)

    return PyramidTensors(
        points=tensors(pts), radii=radii, neighbors=tensors(neighbors),
        subsampling=tensors(subsampling), upsampling=tensors(upsampling),
        fps_indices=tensors(fps_indices), fps_neighbors=tensors(fps_neighbors),
        interp_indices=tensors(interp_indices), interp_weights=tensors(interp_weights),
        voxel_size=float(voxel_size), sparse_radius_scale=float(sparse_radius_scale),
        inputs=None if inputs is None else _tensor(
            np.ascontiguousarray(inputs, dtype=np.float32), device))


def _tensor(array: np.ndarray, device) -> torch.Tensor:
    """``array`` on ``device``; a read-only one (a prepared cloud's level) is copied first, as
    torch takes only writeable memory without a warning."""
    return torch.from_numpy(array if array.flags.writeable else array.copy()).to(device)


def _workers() -> int:
    """KD-tree query threads: the core's pool size (``CROSS_PCR_THREADS``, ``ros.threads``,
    ``train --threads``), not every core of the machine."""
    from ..core import parallel

    return parallel.max_threads()
