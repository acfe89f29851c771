"""Correspondence generation and consistency filtering ("loose generation, strict selection").

A correspondence ``g = (p, q)`` pairs a source point with a target point. Two correspondences
``a`` and ``b`` are consistent when the rigid motion preserves their lengths:
``TRIM(a, b) = | |p_a - p_b| - |q_a - q_b| |`` (translation and rotation invariant measurement).

All functions are pure numpy on float32 arrays; every matrix is bounded by a cap or processed in
column chunks, so memory does not grow with the square of the input size.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .parallel import thread_map

#: Column blocks of :func:`dense_groups` scored (on the thread pool) between two merges.
DENSE_BLOCKS_PER_MERGE = 8
#: Farthest coordinate [m] from the centre of a pairwise-distance block that float32 computes:
#: the expanded form's error at a zero distance is up to about 7.5e-4 times the reach (measured:
#: 2.8 mm at 5 m, 11 mm at 15 m; about 1.5 cm at 20 m).
#: Blocks reaching further (candidates spread over a large map) are computed in float64.
PAIRWISE_FLOAT32_REACH = 20.0


def trim_distance(src_a: np.ndarray, tgt_a: np.ndarray, src_b: np.ndarray,
                  tgt_b: np.ndarray, *, up: np.ndarray | None = None,
                  wide: bool | None = None) -> np.ndarray:
    """Pairwise TRIM between correspondence sets ``a`` and ``b``.

    With ``up`` (both clouds gravity-aligned, so the unknown rotation is a turn about ``up``)
    the measure is stricter: a turn about ``up`` keeps both the horizontal length and the
    height difference of a pair, so ``TRIM = sqrt(dh^2 + dz^2)`` with ``dh`` the difference of
    the horizontal lengths and ``dz`` that of the height differences.

    :param src_a: (A, 3) source ends of set a; ``tgt_a`` (A, 3) target ends [m].
    :param src_b: (B, 3) source ends of set b; ``tgt_b`` (B, 3) target ends [m].
    :param up: optional (3,) unit vertical axis shared by both clouds.
    :param wide: distances in float64 (True) or float32 (False); None: float64 where the
        points reach beyond :data:`PAIRWISE_FLOAT32_REACH` (:func:`needs_float64` decides the
        same for a whole set that is scored in blocks).
    :returns: (A, B) float32 length differences [m].
    """
    if up is None:
        return np.abs(_pairwise_dist(src_a, src_b, wide) - _pairwise_dist(tgt_a, tgt_b, wide))
    u = np.asarray(up, dtype=np.float32)

    def split(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        flat = _pairwise_dist(_across(a, u), _across(b, u), wide)
        return flat, (a @ u)[:, None] - (b @ u)[None, :]

    flat_s, dz_s = split(src_a, src_b)
    flat_t, dz_t = split(tgt_a, tgt_b)
    return np.sqrt((flat_s - flat_t) ** 2 + (dz_s - dz_t) ** 2)


def topk_candidates(feat_src: np.ndarray, feat_tgt: np.ndarray, k: int, *, mutual: bool = False,
                    max_candidates: int | None = None,
                    chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """One-to-many correspondence generation by cosine feature similarity.

    Every source point keeps its ``k`` most similar target points (``k = 1`` is classic
    one-to-one nearest-neighbour matching). With ``mutual`` the target points' ``k`` most similar
    source points are added too.

    :param feat_src: (N, C) L2-normalised source features.
    :param feat_tgt: (M, C) L2-normalised target features.
    :param k: candidates per point.
    :param max_candidates: keep at most this many candidates, the most similar first.
    :returns: (K, 2) int64 ``(source_index, target_index)`` pairs, unique, sorted by decreasing
        similarity, and their (K,) float32 similarities.
    """
    pairs, sims = _topk_rows(feat_src, feat_tgt, k, chunk)
    if mutual:
        rev_pairs, rev_sims = _topk_rows(feat_tgt, feat_src, k, chunk)
        pairs = np.vstack([pairs, rev_pairs[:, ::-1]])
        sims = np.concatenate([sims, rev_sims])
        key = pairs[:, 0] * (len(feat_tgt) + 1) + pairs[:, 1]
        _, first = np.unique(key, return_index=True)
        pairs, sims = pairs[first], sims[first]
    order = np.argsort(-sims, kind='stable')
    if max_candidates is not None:
        order = order[:max_candidates]
    return pairs[order], sims[order]


def spectral_scores(src: np.ndarray, tgt: np.ndarray, sigma: float, *,
                    iterations: int = 15, up: np.ndarray | None = None) -> np.ndarray:
    """Leading eigenvector of the compatibility matrix, by power iteration.

    ``M_ab = max(0, 1 - TRIM_ab^2 / sigma^2)`` with a zero diagonal (Leordeanu and Hebert's
    spectral matching). Inliers form a dense block of M and get large entries.

    :param src: (K, 3) source ends; ``tgt``: (K, 3) target ends [m].
    :param sigma: consistency scale sigma_d [m].
    :param up: optional vertical axis of gravity-aligned clouds (see :func:`trim_distance`).
    :returns: (K,) float32 non-negative scores with unit L2 norm.
    """
    M = np.clip(1.0 - trim_distance(src, tgt, src, tgt, up=up) ** 2 / sigma ** 2, 0.0, None)
    np.fill_diagonal(M, 0.0)
    v = np.ones(len(src), dtype=np.float32)
    for _ in range(iterations):
        v = M @ v
        norm = np.linalg.norm(v)
        if norm == 0:
            return np.zeros(len(src), dtype=np.float32)
        v /= norm
    return v.astype(np.float32)


def select_keys(src: np.ndarray, scores: np.ndarray, num_keys: int,
                nms_radius: float) -> np.ndarray:
    """Key correspondences: best scores first, with spatial non-maximum suppression.

    A candidate is skipped when an already chosen key has its source end within ``nms_radius``,
    so keys spread over the scene instead of piling up on one good patch.

    :param src: (K, 3) source ends [m]; ``scores``: (K,) scores.
    :returns: indices (<= num_keys,) int64 into the candidates, best first.
    """
    order = np.argsort(-scores, kind='stable')
    if nms_radius <= 0:
        return order[:num_keys]
    tree = cKDTree(src)
    suppressed = np.zeros(len(src), dtype=bool)
    keys = []
    for i in order:
        if suppressed[i]:
            continue
        keys.append(i)
        if len(keys) == num_keys:
            break
        suppressed[tree.query_ball_point(src[i], nms_radius)] = True
    return np.asarray(keys, dtype=np.int64)


def second_order_scores(key_src: np.ndarray, key_tgt: np.ndarray, src: np.ndarray,
                        tgt: np.ndarray, sigma: float, mode: str = 'hadamard', *,
                        up: np.ndarray | None = None) -> np.ndarray:
    """Weighted second-order consistency of every correspondence with every key.

    ``S_s[i, j] = 1[TRIM(key_i, g_j) <= sigma]``, ``S_k`` the same among keys and
    ``W_k = exp(-TRIM^2 / (2 sigma^2))`` among keys. Modes:

    - ``hadamard``: ``S* = S_s * ((S_k * W_k) @ S_s)`` -- entry (i, j) counts (with weights) the
      keys consistent with both key i and g_j, which is how the method describes it;
    - ``product``: ``S* = S_s * (S_k @ W_k @ S_s)``, the formula as printed;
    - ``off``: ``S* = S_s`` (first-order consistency only, an ablation).

    :param key_src: (A, 3), ``key_tgt``: (A, 3) key correspondences [m].
    :param src: (B, 3), ``tgt``: (B, 3) correspondences to score [m].
    :param up: optional vertical axis of gravity-aligned clouds (see :func:`trim_distance`).
    :returns: (A, B) float32 scores.
    """
    S_s = (trim_distance(key_src, key_tgt, src, tgt, up=up) <= sigma).astype(np.float32)
    if mode == 'off':
        return S_s
    d_k = trim_distance(key_src, key_tgt, key_src, key_tgt, up=up)
    S_k = (d_k <= sigma).astype(np.float32)
    W_k = np.exp(-d_k ** 2 / (2.0 * sigma ** 2)).astype(np.float32)
    if mode == 'hadamard':
        return S_s * (exact_mixer(S_k * W_k) @ S_s)
    if mode == 'product':
        return S_s * (exact_mixer(_exact_product(S_k, W_k)) @ S_s)
    raise ValueError(f'unknown second-order mode {mode!r}')


def _exact_product(ones: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``ones @ weights`` for a 0/1 matrix ``ones``, its sums exact: ``weights`` rounded by
    columns as :func:`exact_mixer` rounds rows (the product sums a column's entries)."""
    return ones @ exact_mixer(np.ascontiguousarray(weights.T)).T


def exact_mixer(mixer: np.ndarray) -> np.ndarray:
    """``mixer`` (A, A) non-negative, rounded to a power-of-two grid on which its product
    with any 0/1 matrix is exact in float32.

    Every entry of ``mixer @ S`` (S of zeros and ones) is a sum of entries of one row of
    ``mixer``: on a grid of ``2**(e - 23)``, with ``2**e`` at least the largest row sum (one
    bit spare for the rounding itself), each such sum and every partial sum is a float32
    number, so no order of summation rounds. The
    scores then do not depend on how BLAS splits the product (its thread count, the CPU's
    kernels) or on the column blocks of :func:`dense_groups`, and scores equal in real
    arithmetic (candidates consistent with the same keys, common in these counts) tie
    exactly, so the documented tie rule (the lowest column) decides them. The grid is about
    6e-5 for 400 keys of weight at most 1.

    :returns: (A, A) float32 rounded copy (the input itself when all zero).
    """
    mixer = np.asarray(mixer, dtype=np.float32)
    largest = float(mixer.sum(axis=1, dtype=np.float64).max(initial=0.0))
    if not largest > 0.0:
        return mixer
    step = np.float32(2.0 ** (int(np.ceil(np.log2(largest))) - 23))
    return (np.round(mixer / step) * step).astype(np.float32)


def refine_sparse(key_src: np.ndarray, key_tgt: np.ndarray, src: np.ndarray, tgt: np.ndarray,
                  sigma: float, k_filter: int, mode: str = 'hadamard', *,
                  up: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Strict selection: each key keeps its ``k_filter`` best-scoring correspondences.

    :returns: ``groups`` (A, k) int64 indices into the candidates (-1 where a key has fewer
        consistent ones), their (A, k) float32 scores, and the union ``refined`` (R,) int64 of
        all kept indices (the refined sparse set G'), ordered by decreasing best score.
    """
    scores = second_order_scores(key_src, key_tgt, src, tgt, sigma, mode, up=up)
    groups, weights = _topk_positive(scores, k_filter)
    flat = groups[groups >= 0]
    flat_w = weights[groups >= 0]
    best = np.zeros(len(src), dtype=np.float32)
    np.maximum.at(best, flat, flat_w)
    refined = np.unique(flat)
    refined = refined[np.argsort(-best[refined], kind='stable')]
    return groups, weights, refined


def dense_groups(seed_src: np.ndarray, seed_tgt: np.ndarray, src: np.ndarray, tgt: np.ndarray,
                 sigma: float, group_size: int, mode: str = 'hadamard',
                 chunk: int = 4096, *,
                 up: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Prior-guided global dense matching.

    Every refined sparse correspondence (seed) i collects the ``group_size`` dense
    correspondences with the highest sparse-to-dense second-order score
    ``S*_s2d = S_s2d * ((S'_s * W'_s) @ S_s2d)`` over the whole scene (no spatial patch), so a
    wrong seed cannot corrupt a region. Columns are processed in chunks of ``chunk``; every
    chunk's distances take the precision of the whole set (:func:`needs_float64`) and the
    mixer is rounded by :func:`exact_mixer`, so the groups do not depend on the chunk.

    :param seed_src: (A, 3), ``seed_tgt``: (A, 3) refined sparse correspondences [m].
    :param src: (D, 3), ``tgt``: (D, 3) dense candidate correspondences [m].
    :returns: (A, group_size) int64 indices into the dense candidates (-1 = empty slot) and
        their (A, group_size) float32 scores (0 for empty slots).
    """
    A = len(seed_src)
    d_s = trim_distance(seed_src, seed_tgt, seed_src, seed_tgt, up=up)
    S_s = (d_s <= sigma).astype(np.float32)
    W_s = np.exp(-d_s ** 2 / (2.0 * sigma ** 2)).astype(np.float32)
    if mode == 'hadamard':
        mixer = exact_mixer(S_s * W_s)
    elif mode == 'product':
        mixer = exact_mixer(_exact_product(S_s, W_s))
    elif mode == 'off':
        mixer = None
    else:
        raise ValueError(f'unknown second-order mode {mode!r}')
    # Every block in the precision the whole set takes (its reach decides it).
    wide = needs_float64(seed_src, seed_tgt, src, tgt, up=up)

    def block(start: int) -> tuple[np.ndarray, np.ndarray]:
        # Each column block's own top entries, on the thread pool.
        stop = min(start + chunk, len(src))
        S = (trim_distance(seed_src, seed_tgt, src[start:stop], tgt[start:stop], up=up,
                           wide=wide) <= sigma).astype(np.float32)
        scores = S if mixer is None else S * (mixer @ S)
        idx, val = _topk_positive(scores, group_size)
        return np.where(idx >= 0, idx + start, -1), val

    best_idx = np.full((A, 0), -1, dtype=np.int64)
    best_val = np.zeros((A, 0), dtype=np.float32)
    starts = list(range(0, len(src), chunk))
    for first in range(0, len(starts), DENSE_BLOCKS_PER_MERGE):
        # A few blocks at a time on the thread pool, each merged in column order with a
        # stable sort (ties go to the lowest column, as within a block): the same groups as
        # one block at a time, with the memory of a few.
        blocks = thread_map(block, starts[first:first + DENSE_BLOCKS_PER_MERGE])
        best_idx = np.hstack([best_idx] + [b[0] for b in blocks])
        best_val = np.hstack([best_val] + [b[1] for b in blocks])
        if best_idx.shape[1] > group_size:
            keep = np.argsort(-best_val, axis=1, kind='stable')[:, :group_size]
            best_idx = np.take_along_axis(best_idx, keep, axis=1)
            best_val = np.take_along_axis(best_val, keep, axis=1)
    if best_idx.shape[1] < group_size:
        # Fewer dense candidates than a group holds (or none): empty slots, as promised.
        pad = group_size - best_idx.shape[1]
        best_idx = np.pad(best_idx, ((0, 0), (0, pad)), constant_values=-1)
        best_val = np.pad(best_val, ((0, 0), (0, pad)))
    return best_idx, best_val


# -- internals ------------------------------------------------------------------------------------
def needs_float64(src_a: np.ndarray, tgt_a: np.ndarray, src_b: np.ndarray, tgt_b: np.ndarray,
                  *, up: np.ndarray | None = None) -> bool:
    """Whether :func:`trim_distance` of ``a`` against the whole of ``b`` would compute in
    float64: some point of either side, taken as it does (about the centroid of ``a``'s
    ends, across ``up`` when given), reaches beyond :data:`PAIRWISE_FLOAT32_REACH`. Passed as
    ``wide`` to the calls on blocks of ``b``, so that every block is scored as the whole set
    would be."""
    u = None if up is None else np.asarray(up, dtype=np.float32)
    for a, b in ((src_a, src_b), (tgt_a, tgt_b)):
        if u is not None:
            a, b = _across(a, u), _across(b, u)
        if _reaches_far(*_centred(a, b)):
            return True
    return False


def _across(points: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(N, 3) ``points`` with their component along the unit ``up`` taken out."""
    return points - (points @ up)[:, None] * up


def _centred(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a`` and ``b`` (rows of 3) less the centroid of ``a`` (float64)."""
    centre = a.mean(axis=0, dtype=np.float64) if len(a) else np.zeros(3)
    return a - centre, b - centre


def _reaches_far(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether a coordinate of the centred rows ``a`` or ``b`` exceeds
    :data:`PAIRWISE_FLOAT32_REACH`."""
    return max(np.abs(a).max(initial=0.0), np.abs(b).max(initial=0.0)) > PAIRWISE_FLOAT32_REACH


def _pairwise_dist(a: np.ndarray, b: np.ndarray, wide: bool | None = None) -> np.ndarray:
    """(A, B) float32 distances [m] between the rows of ``a`` (A, 3) and ``b`` (B, 3), computed
    in float64 when ``wide`` (None: when they reach beyond :data:`PAIRWISE_FLOAT32_REACH`)."""
    # Centre first: the expanded form loses precision far from the origin in float32.
    a, b = _centred(a, b)
    if wide is None:
        wide = _reaches_far(a, b)
    if not wide:
        a = a.astype(np.float32)
        b = b.astype(np.float32)
    sq = (np.einsum('ij,ij->i', a, a)[:, None] + np.einsum('ij,ij->i', b, b)[None, :]
          - 2.0 * (a @ b.T))
    return np.sqrt(np.clip(sq, 0.0, None)).astype(np.float32, copy=False)


def _topk_rows(feat_a: np.ndarray, feat_b: np.ndarray, k: int,
               chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """Each row of ``feat_a`` with its ``k`` most similar rows of ``feat_b``.

    Rows of ``feat_a`` in increasing order, each row's matches by decreasing similarity, ties
    by increasing index. Repeated descriptor rows (handcrafted dense descriptors are copies of
    a coarser level's, 2-3 per distinct row) are scored once: the similarity matrix is built
    between distinct rows only and expanded afterwards, with the same output.
    """
    k = min(k, len(feat_b))
    if k == 0 or len(feat_a) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.float32)
    ua, inv_a = _distinct_rows(feat_a)
    ub, inv_b = _distinct_rows(feat_b)
    # Members of each distinct row of b, in increasing index: the first k of each are the only
    # ones that can be among a row's k best (equal similarity, lower index first).
    members = np.argsort(inv_b, kind='stable')
    first = np.searchsorted(inv_b[members], np.arange(len(ub)))
    size = np.diff(np.append(first, len(members)))
    kb = min(k, len(ub))

    def block(start: int) -> tuple[np.ndarray, np.ndarray]:
        sim = ua[start:start + chunk] @ ub.T  # (c, distinct rows of b)
        top, val = _row_topk_destructive(sim, kb)  # (c, kb) distinct rows of b
        slot = np.arange(k)
        cand = first[top][..., None] + slot  # (c, kb, k) member positions
        ok = slot < size[top][..., None]
        idx = np.where(ok, members[np.minimum(cand, len(members) - 1)], len(feat_b))
        v = np.where(ok, val[..., None], -np.inf)
        idx, v = idx.reshape(len(sim), -1), v.reshape(len(sim), -1)
        order = np.lexsort((idx, -v), axis=-1)[:, :k]
        return np.take_along_axis(idx, order, axis=1), np.take_along_axis(v, order, axis=1)

    # Row blocks on the thread pool, joined in order.
    blocks = thread_map(block, range(0, len(ua), chunk))
    cols = np.concatenate([b[0] for b in blocks])[inv_a]
    sims = np.concatenate([b[1] for b in blocks])[inv_a]
    rows = np.repeat(np.arange(len(feat_a)), k)
    pairs = np.stack([rows, cols.reshape(-1)], axis=1).astype(np.int64)
    return pairs, sims.reshape(-1).astype(np.float32)


def _distinct_rows(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows (bitwise) of a (N, C) array and the (N,) index of each row among them.

    Distinct rows are numbered by first occurrence, so a tie between two of them goes, as
    between the original rows, to the one that comes first.
    """
    f = np.ascontiguousarray(features, dtype=np.float32)
    if f.shape[1] == 0 or len(f) == 0:
        return f[:1], np.zeros(len(f), dtype=np.int64)
    keys = f.view(np.dtype((np.void, f.itemsize * f.shape[1]))).ravel()
    _, index, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(index)  # byte order -> first-occurrence order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return f[index[order]], rank[inverse.reshape(-1)]


def _row_topk(values: np.ndarray, k: int) -> np.ndarray:
    """(R, k) column indices of the k largest entries per row (unordered for large k).

    Rows must be free of NaN. Ties at the k-th value go to the lowest column index.
    """
    if k >= values.shape[1]:
        return np.broadcast_to(np.arange(values.shape[1]), values.shape).copy()
    if k > 8:
        # The k-th largest value of each row, then every larger entry and the lowest-index
        # entries equal to it: deterministic on ties (an argpartition's tie choice depends on
        # the CPU's SIMD sort), in increasing column order.
        kth = np.partition(values, values.shape[1] - k, axis=1)[:, values.shape[1] - k]
        above = values > kth[:, None]
        tied = values == kth[:, None]
        need = k - above.sum(axis=1)
        keep = above | (tied & (np.cumsum(tied, axis=1) <= need[:, None]))
        return np.nonzero(keep)[1].reshape(len(values), k)
    # A few argmax passes are far cheaper than a partition for small k.
    return _row_topk_destructive(values.copy(), k)[0]


def _row_topk_destructive(values: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_row_topk` and the values found, overwriting ``values`` (a temporary) for small k.

    :returns: (R, k) column indices and their (R, k) values.
    """
    if k > 8 or k >= values.shape[1]:
        top = _row_topk(values, k)
        return top, np.take_along_axis(values, top, axis=1)
    # Argmax passes, each taking its winner out of the row.
    top = np.empty((len(values), k), dtype=np.int64)
    val = np.empty((len(values), k), dtype=values.dtype)
    rows = np.arange(len(values))
    for j in range(k):
        top[:, j] = np.argmax(values, axis=1)
        val[:, j] = values[rows, top[:, j]]
        values[rows, top[:, j]] = -np.inf
    return top, val


def _topk_positive(scores: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-row top-k of positive entries: (R, k) indices (-1 where none) and values."""
    k_eff = min(k, scores.shape[1])
    if k_eff == 0:
        return (np.full((len(scores), k), -1, dtype=np.int64),
                np.zeros((len(scores), k), dtype=np.float32))
    positive = scores > 0
    per_row = positive.sum(axis=1)
    width = int(per_row.max(initial=0))
    if width < scores.shape[1] // 2:
        # Consistency scores are mostly zero (a tenth positive): pack each row's positive
        # entries to the left, in column order, and rank only those. Ties still go to the
        # lowest column; the zero padding is never positive, so it ends up as -1 below.
        r, c = np.nonzero(positive)
        slot = np.arange(len(r)) - np.repeat(np.cumsum(per_row) - per_row, per_row)
        width = max(width, k_eff)
        packed = np.zeros((len(scores), width), dtype=scores.dtype)
        packed[r, slot] = scores[r, c]
        column = np.full((len(scores), width), -1, dtype=np.int64)
        column[r, slot] = c
        top = _row_topk(packed, k_eff)
        val = np.take_along_axis(packed, top, axis=1)
        top = np.take_along_axis(column, top, axis=1)
    else:
        top = _row_topk(scores, k_eff)
        val = np.take_along_axis(scores, top, axis=1)
    order = np.argsort(-val, axis=1, kind='stable')
    top = np.take_along_axis(top, order, axis=1)
    val = np.take_along_axis(val, order, axis=1)
    top = np.where(val > 0, top, -1)
    val = np.where(val > 0, val, 0.0).astype(np.float32)
    if k_eff < k:
        pad = k - k_eff
        top = np.hstack([top, np.full((len(top), pad), -1, dtype=np.int64)])
        val = np.hstack([val, np.zeros((len(val), pad), dtype=np.float32)])
    return top.astype(np.int64), val
