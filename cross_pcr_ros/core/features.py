"""Feature extractors behind one interface.

An extractor turns a prepared pyramid into dense-level and sparse-level descriptors. The first
backend is handcrafted (a sign-invariant FPFH, see :class:`SignInvariantFPFH`); the learned
Cross-PCR network plugs in through the same :class:`FeatureExtractor` interface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from .config import FeatureConfig
from .errors import ConfigError, MissingDependencyError
from .parallel import thread_map
from .pointcloud import WORKERS, radius_knn

NUM_BINS = 11


@dataclass(frozen=True)
class FeatureInput:
    """What an extractor sees of one cloud.

    :ivar levels: pyramid levels, densest first, each (N_l, 3) float32 [m].
    :ivar normals: (N_0, 3) float32 unit normals of the dense level (0 rows where undefined).
    :ivar voxel_size: dense-level voxel [m].
    :ivar up: (3,) gravity-up direction in the cloud's frame (any non-zero length), or
        ``None`` when unknown. Handcrafted descriptors ignore it; gravity-aligned learned
        models level the cloud with it.
    """

    levels: tuple[np.ndarray, ...]
    normals: np.ndarray
    voxel_size: float
    up: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class CloudFeatures:
    """Per-cloud output of :meth:`FeatureExtractor.encode`, cached in a prepared cloud.

    :ivar dense: (N_0, C) float32 L2-normalised descriptors of the dense level.
    :ivar sparse: (N_L, C) float32 L2-normalised descriptors of the sparse level.
    :ivar state: backend-private data the pairwise step needs (e.g. encoder features before
        cross-attention); ``None`` for backends without a pairwise step.
    """

    dense: np.ndarray
    sparse: np.ndarray
    state: Any = None


@dataclass(frozen=True, eq=False)
class PairFeatures:
    """Descriptors of one source/target pair, ready for matching (rows as in the levels)."""

    source_dense: np.ndarray
    source_sparse: np.ndarray
    target_dense: np.ndarray
    target_sparse: np.ndarray


class FeatureExtractor(Protocol):
    """Interface of every feature backend.

    ``encode`` runs once per cloud (a map is encoded once and reused); ``pair`` runs once per
    registration and may let the two clouds see each other (cross-attention in the learned
    backend). Handcrafted backends return the per-cloud descriptors unchanged.
    """

    name: str

    def encode(self, cloud: FeatureInput) -> CloudFeatures:
        """Per-cloud descriptors; dense rows follow ``levels[0]``, sparse ``levels[-1]``."""
        ...

    def pair(self, source: CloudFeatures, target: CloudFeatures) -> PairFeatures:
        """Descriptors for matching this source against this target."""
        ...


def sign_invariant_pair_features(p: np.ndarray, n_p: np.ndarray, q: np.ndarray,
                                 n_q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Darboux-frame angle features of point pairs that do not change when a normal flips.

    With ``u = n_p``, ``d = (q - p) / |q - p|``, ``v = u x d``, ``w = u x v`` the classic PFH
    features are ``alpha = v . n_q``, ``phi = u . d`` and ``theta = atan2(w . n_q, u . n_q)``.
    Flipping ``n_p`` or ``n_q`` changes their signs only, so ``|alpha|``, ``|phi|`` and
    ``atan2(|w . n_q|, |u . n_q|)`` are invariant. That matters across sources: normals of a
    merged LiDAR map point inconsistently.

    :param p: (M, 3) query points; ``n_p`` their (M, 3) unit normals.
    :param q: (M, 3) neighbour points; ``n_q`` their (M, 3) unit normals.
    :returns: three (M,) arrays in [0, 1], [0, 1] and [0, pi/2].
    """
    # Row-wise 3-vectors as (3, M) float32 columns: several times faster than np.cross here.
    return _pair_angles(p.T.astype(np.float32), n_p.T.astype(np.float32),
                        q.T.astype(np.float32), n_q.T.astype(np.float32))


def _pair_angles(P: np.ndarray, U: np.ndarray, Q: np.ndarray,
                 N: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`sign_invariant_pair_features` on float32 vectors stacked along the first axis.

    Each argument is (3, ...) (x, y, z first); the trailing shapes broadcast, so one query point
    (3, R, 1) meets its whole neighbour table (3, R, K) without copies.
    """
    d = Q - P
    d = d / np.maximum(np.sqrt(_dot_columns(d, d)), 1e-12)
    v = _cross_columns(U, d)
    v /= np.maximum(np.sqrt(_dot_columns(v, v)), 1e-12)
    w = _cross_columns(U, v)
    alpha = np.abs(_dot_columns(v, N))
    phi = np.abs(_dot_columns(U, d))
    theta = np.arctan2(np.abs(_dot_columns(w, N)), np.abs(_dot_columns(U, N)))
    return alpha, phi, theta


def _dot_columns(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products of (3, M) column vectors (row adds: twice as fast as a sum over axis 0)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross_columns(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of (3, M) column vectors."""
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


class SignInvariantFPFH:
    """Fast point feature histograms made invariant to normal sign, on a uniform level.

    Descriptors are computed on pyramid level 1 (twice the dense voxel), where a camera cloud and
    a LiDAR map have comparable sampling, with radius neighbourhoods (a large support, about
    ``feature_radius`` x voxel, spans several LiDAR rings). Dense and sparse points take the
    descriptor of their nearest level-1 point, the sparse ones averaged over the points of their
    voxel. 33 dimensions: three 11-bin histograms (|alpha|, |phi|, |theta|).
    """

    name = 'fpfh'

    def __init__(self, config: FeatureConfig) -> None:
        self.config = config

    def pair(self, source: CloudFeatures, target: CloudFeatures) -> PairFeatures:
        """No pairwise step: the per-cloud descriptors are used as they are."""
        return PairFeatures(source.dense, source.sparse, target.dense, target.sparse)

    def encode(self, cloud: FeatureInput) -> CloudFeatures:
        """See :meth:`FeatureExtractor.encode`."""
        cfg = self.config
        dense = cloud.levels[0]
        base_level = min(cfg.level, len(cloud.levels) - 1)
        base = cloud.levels[base_level]
        dense_tree = cKDTree(dense)
        # Normals of the base level: those of the nearest dense point.
        _, nearest_dense = dense_tree.query(base, k=1, workers=WORKERS)
        normals = cloud.normals[nearest_dense].astype(np.float64)
        base_features = _l2_normalise(fpfh(base.astype(np.float64), normals,
                                           radius=cfg.feature_radius * cloud.voxel_size,
                                           max_neighbors=cfg.max_neighbors))
        base_tree = cKDTree(base)
        if cfg.context_radius > 0:
            # A second, wider descriptor one level coarser, concatenated: local shape alone
            # repeats all over a room; the wider context tells the repeats apart.
            ctx_level = min(base_level + 1, len(cloud.levels) - 1)
            ctx = cloud.levels[ctx_level]
            _, near_ctx = dense_tree.query(ctx, k=1, workers=WORKERS)
            ctx_features = _l2_normalise(fpfh(ctx.astype(np.float64),
                                              cloud.normals[near_ctx].astype(np.float64),
                                              radius=cfg.context_radius * cloud.voxel_size,
                                              max_neighbors=cfg.max_neighbors))
            _, near_base = cKDTree(ctx).query(base, k=1, workers=WORKERS)
            base_features = np.hstack([base_features, ctx_features[near_base]])
        _, nearest = base_tree.query(dense, k=1, workers=WORKERS)
        dense_features = base_features[nearest]
        sparse = cloud.levels[-1]
        sparse_voxel = cloud.voxel_size * 2 ** (len(cloud.levels) - 1)
        k = min(8, len(base))
        dist, idx = base_tree.query(sparse, k=k, distance_upper_bound=sparse_voxel,
                                    workers=WORKERS)
        if k == 1:
            dist, idx = dist[:, None], idx[:, None]
        valid = np.isfinite(dist)
        # The nearest base point always counts, even beyond the radius.
        _, first = base_tree.query(sparse, k=1, workers=WORKERS)
        idx = np.where(valid, idx, first[:, None])
        valid[:, 0] = True
        sparse_features = (base_features[idx] * valid[..., None]).sum(1)
        return CloudFeatures(_l2_normalise(dense_features), _l2_normalise(sparse_features))


#: Query points per chunk of :func:`fpfh`'s pair features (chunks run on the thread pool).
FPFH_CHUNK_ROWS = 512


def fpfh(points: np.ndarray, normals: np.ndarray, *, radius: float,
         max_neighbors: int) -> np.ndarray:
    """Sign-invariant FPFH descriptors.

    ``FPFH(p) = SPFH(p) + 1/k sum_i SPFH(q_i) / |p - q_i|`` (distance-weighted as in Rusu et al.),
    each SPFH being three normalised 11-bin histograms of the pair features of
    :func:`sign_invariant_pair_features` over the radius neighbourhood.

    :param points: (N, 3) points [m]; ``normals``: (N, 3) unit normals (zero rows ignored).
    :param radius: support radius [m].
    :param max_neighbors: neighbour cap (nearest kept).
    :returns: (N, 33) float32 descriptors (not normalised).
    """
    n = len(points)
    if n == 0:
        return np.zeros((0, 3 * NUM_BINS), dtype=np.float32)
    dist, idx = radius_knn(points, int(min(max_neighbors + 1, n)), radius)
    has_normal = np.linalg.norm(normals, axis=1) > 0.5
    valid = np.isfinite(dist) & (dist > 0)
    valid &= has_normal[np.minimum(idx, n - 1)] & has_normal[:, None]
    width = 3 * NUM_BINS
    # (3, N + 1) float32 columns; the extra zero column stands in for missing neighbours
    # (index N), whose slots ``valid`` masks out.
    P = np.zeros((3, n + 1), dtype=np.float32)
    U = np.zeros((3, n + 1), dtype=np.float32)
    P[:, :n], U[:, :n] = points.T, normals.T

    def histograms(lo: int) -> np.ndarray:
        # Pair features of rows lo:hi, each query point broadcast over its slots: the
        # temporaries of a whole large cloud would take gigabytes, per chunk they stay near
        # ten megabytes. Same result as all at once.
        hi = min(n, lo + FPFH_CHUNK_ROWS)
        nbr = idx[lo:hi]
        alpha, phi, theta = _pair_angles(P[:, lo:hi, None], U[:, lo:hi, None],
                                         P.take(nbr, axis=1), U.take(nbr, axis=1))
        ok = valid[lo:hi]
        code = np.broadcast_to((np.arange(hi - lo) * width)[:, None], ok.shape)[ok]
        out = np.zeros((hi - lo) * width)
        for j, value in enumerate((alpha, phi, theta / (np.pi / 2))):
            b = np.minimum((value[ok] * NUM_BINS).astype(np.int64), NUM_BINS - 1)
            out += np.bincount(code + j * NUM_BINS + b, minlength=(hi - lo) * width)
        return out

    spfh = np.concatenate(thread_map(histograms, range(0, n, FPFH_CHUNK_ROWS)))
    spfh = spfh.reshape(n, width)
    counts = valid.sum(axis=1)
    spfh /= np.maximum(counts, 1)[:, None] / 100.0

    def pooled(lo: int) -> np.ndarray:
        # Distance-weighted sum of the neighbours' SPFH for rows lo:hi. The neighbour table is
        # row-major already: its CSR arrays come straight from it (no COO sort).
        hi = min(n, lo + FPFH_CHUNK_ROWS)
        ok = valid[lo:hi]
        weights = 1.0 / np.maximum(dist[lo:hi][ok], 1e-6)
        indptr = np.concatenate([[0], np.cumsum(counts[lo:hi])])
        return csr_matrix((weights, idx[lo:hi][ok], indptr), shape=(hi - lo, n)) @ spfh

    out = spfh + (np.vstack(thread_map(pooled, range(0, n, FPFH_CHUNK_ROWS)))
                  / np.maximum(counts, 1)[:, None])
    # Renormalise each histogram to sum 100 so descriptor scale is density independent.
    out = out.reshape(n, 3, NUM_BINS)
    out /= np.maximum(out.sum(axis=2, keepdims=True), 1e-12) / 100.0
    return out.reshape(n, 3 * NUM_BINS).astype(np.float32)


def make_extractor(config: FeatureConfig) -> FeatureExtractor:
    """Build the extractor named by ``config.backend``."""
    if config.backend == 'fpfh':
        return SignInvariantFPFH(config)
    if config.backend == 'learned':
        try:
            from ..model.extractor import LearnedExtractor
        except ImportError as exc:
            raise MissingDependencyError(
                f'features.backend=learned needs torch ({exc}): pip install torch==2.13.0'
            ) from exc
        return LearnedExtractor(config)
    raise ConfigError(f'features.backend: unknown backend {config.backend!r}')


def _l2_normalise(features: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(features, axis=1, keepdims=True)
    return np.ascontiguousarray(features / np.maximum(norm, 1e-12), dtype=np.float32)
