"""Each matching stage on synthetic correspondences with known inliers and outliers."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core import estimation, matching
from cross_pcr_ros.core.geometry import relative_motion, transform_points, weighted_kabsch


def make_correspondences(seed, n_in=80, n_out=320, noise=0.01, extent=3.0):
    """Inliers follow a known rigid motion; outliers pair random points."""
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.uniform(-2, 2, 3)
    src_in = rng.uniform(-extent, extent, (n_in, 3))
    tgt_in = transform_points(T, src_in) + rng.normal(scale=noise, size=(n_in, 3))
    src_out = rng.uniform(-extent, extent, (n_out, 3))
    tgt_out = transform_points(T, rng.uniform(-extent, extent, (n_out, 3)))
    src = np.vstack([src_in, src_out]).astype(np.float32)
    tgt = np.vstack([tgt_in, tgt_out]).astype(np.float32)
    perm = rng.permutation(len(src))
    is_inlier = np.r_[np.ones(n_in, bool), np.zeros(n_out, bool)][perm]
    return src[perm], tgt[perm], is_inlier, T


def test_trim_distance_matches_brute_force():
    rng = np.random.default_rng(0)
    a_s, a_t, b_s, b_t = (rng.normal(size=(n, 3)) + 100.0 for n in (7, 7, 9, 9))
    ref = np.array([[abs(np.linalg.norm(a_s[i] - b_s[j]) - np.linalg.norm(a_t[i] - b_t[j]))
                     for j in range(9)] for i in range(7)])
    np.testing.assert_allclose(matching.trim_distance(a_s, a_t, b_s, b_t), ref, atol=2e-3)


@pytest.mark.parametrize('half_width', [5.0, 500.0, 2000.0])
def test_trim_distance_of_exact_matches_spread_over_a_large_map(half_width):
    # 50 exact matches 4 m across, 0.9 of the way to the edge of a map +-half_width wide,
    # among candidates all over it: float32's expanded form made their zero distances up to
    # 0.7 m at 2 km, past the 0.1 m sigma of the consistency tests.
    rng = np.random.default_rng(5)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.7]).as_matrix()
    src = rng.uniform(-2, 2, (200, 3))
    tgt = transform_points(T, src)
    tgt[:50] += 0.9 * half_width
    src[:50] = transform_points(np.linalg.inv(T), tgt[:50] - 0.9 * half_width)
    tgt[50:] = rng.uniform(-half_width, half_width, (150, 3))
    src, tgt = src.astype(np.float32), tgt.astype(np.float32)
    ref = np.abs(np.linalg.norm(src[:50, None].astype(np.float64) - src[None, :50], axis=2)
                 - np.linalg.norm(tgt[:50, None].astype(np.float64) - tgt[None, :50], axis=2))
    got = matching.trim_distance(src, tgt, src, tgt)[:50, :50]
    # float32 within a room, its error at a zero distance about 5e-4 times the reach (the
    # source's, within 4 m of its centre, and a small map's); float64 beyond 20 m.
    reach = 2 * half_width
    tolerance = 5e-4 * 4.0 + (5e-4 * reach if reach <= matching.PAIRWISE_FLOAT32_REACH
                              else 1e-4)
    assert np.abs(got - ref).max() < tolerance


def test_one_to_many_recovers_matches_one_to_one_misses():
    rng = np.random.default_rng(1)
    n = 200
    tgt = rng.normal(size=(n, 16))
    tgt /= np.linalg.norm(tgt, axis=1, keepdims=True)
    # Source features: the true match (same index) is only the 2nd or 3rd most similar for
    # 60 % of points, because a distractor is made more similar.
    src = tgt + rng.normal(scale=0.05, size=tgt.shape)
    distract = rng.random(n) < 0.6
    src[distract] = 0.45 * src[distract] + 0.55 * tgt[(np.arange(n) + 1) % n][distract]
    src /= np.linalg.norm(src, axis=1, keepdims=True)
    truth = lambda pairs: np.count_nonzero(pairs[:, 0] == pairs[:, 1])  # noqa: E731
    one, _ = matching.topk_candidates(src, tgt, 1)
    many, sims = matching.topk_candidates(src, tgt, 3)
    assert len(many) == 3 * n and np.all(np.diff(sims) <= 1e-6)
    assert truth(one) <= 0.5 * n and truth(many) >= 0.75 * n
    capped, _ = matching.topk_candidates(src, tgt, 3, max_candidates=50)
    assert len(capped) == 50
    mutual, _ = matching.topk_candidates(src, tgt, 1, mutual=True)
    assert len(np.unique(mutual, axis=0)) == len(mutual) >= len(one)


def test_topk_chunking_is_exact():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(300, 8)), rng.normal(size=(150, 8))
    p1, s1 = matching.topk_candidates(a, b, 3, chunk=7)
    p2, s2 = matching.topk_candidates(a, b, 3, chunk=4096)
    assert set(map(tuple, p1)) == set(map(tuple, p2))
    np.testing.assert_allclose(np.sort(s1), np.sort(s2), rtol=1e-6)


def _sorted_topk(sim, k):
    """Slow reference: per row, columns by decreasing value, ties by increasing column."""
    return [sorted(range(sim.shape[1]), key=lambda j: (-sim[i, j], j))[:k]
            for i in range(len(sim))]


@pytest.mark.parametrize('k', [1, 3, 12])
def test_topk_with_repeated_descriptors_matches_a_sorted_reference(k):
    # Handcrafted dense descriptors repeat (copies of a coarser level's): the matcher scores
    # distinct rows once and must still return each row's k best, ties by lowest index.
    rng = np.random.default_rng(11)
    a = rng.normal(size=(25, 6)).astype(np.float32)[rng.integers(0, 25, 70)]
    b = rng.normal(size=(9, 6)).astype(np.float32)[rng.integers(0, 9, 40)]
    # Exact ties between different rows too: all-zero descriptors (a point without
    # neighbours) and small-integer rows whose dot products coincide.
    a[::9] = 0.0
    b[5::7] = 0.0
    a[1::4] = rng.integers(-1, 2, (len(a[1::4]), 6))
    b[2::3] = rng.integers(-1, 2, (len(b[2::3]), 6))
    pairs, sims = matching._topk_rows(a, b, k, chunk=8)
    sim = a.astype(np.float64) @ b.T.astype(np.float64)
    expected = [(i, j) for i, row in enumerate(_sorted_topk(sim, k)) for j in row]
    assert [tuple(p) for p in pairs] == expected
    np.testing.assert_allclose(sims, [sim[i, j] for i, j in expected], atol=1e-5)


@pytest.mark.parametrize('k', [3, 20])
def test_topk_positive_breaks_ties_by_column_and_drops_non_positive(k):
    rng = np.random.default_rng(12)
    # Small integer scores: ties everywhere, mostly zero (as consistency scores are).
    scores = (rng.integers(0, 4, (30, 90)) * (rng.random((30, 90)) < 0.15)).astype(np.float32)
    idx, val = matching._topk_positive(scores, k)
    for i, row in enumerate(_sorted_topk(scores, k)):
        keep = [j for j in row if scores[i, j] > 0]
        assert idx[i].tolist() == keep + [-1] * (k - len(keep))
        assert val[i].tolist() == [scores[i, j] for j in keep] + [0.0] * (k - len(keep))


def test_spectral_keys_are_inliers():
    src, tgt, inlier, _ = make_correspondences(3)
    scores = matching.spectral_scores(src, tgt, sigma=0.1)
    assert scores[inlier].mean() > 5 * scores[~inlier].mean()
    keys = matching.select_keys(src, scores, 30, nms_radius=0.0)
    assert inlier[keys].mean() >= 0.95
    spread = matching.select_keys(src, scores, 30, nms_radius=1.0)
    # NMS: no two keys closer than the radius in the source.
    d = np.linalg.norm(src[spread][:, None] - src[spread][None], axis=-1)
    assert d[np.triu_indices(len(spread), 1)].min() >= 1.0


@pytest.mark.parametrize('mode', ['hadamard', 'product', 'off'])
def test_second_order_filtering_raises_precision(mode):
    src, tgt, inlier, T = make_correspondences(4, n_in=60, n_out=540)
    keys = matching.select_keys(src, matching.spectral_scores(src, tgt, 0.1), 20, 0.0)
    groups, weights, refined = matching.refine_sparse(src[keys], tgt[keys], src, tgt, 0.1, 20,
                                                      mode)
    assert groups.shape == (len(keys), 20) and weights.shape == groups.shape
    assert inlier.mean() == pytest.approx(0.1)
    # First-order only ('off') is weaker: random pairs agree with a single key by chance.
    assert inlier[refined].mean() >= (0.9 if mode != 'off' else 0.2)


def test_hadamard_and_literal_product_differ_and_hadamard_counts_common_keys():
    src, tgt, _, _ = make_correspondences(5, n_in=10, n_out=10)
    k_s, k_t = src[:4], tgt[:4]
    had = matching.second_order_scores(k_s, k_t, src, tgt, 0.1, 'hadamard')
    prod = matching.second_order_scores(k_s, k_t, src, tgt, 0.1, 'product')
    # Independent reference for the Hadamard form.
    d_ks = matching.trim_distance(k_s, k_t, src, tgt)
    d_kk = matching.trim_distance(k_s, k_t, k_s, k_t)
    S_s, S_k = d_ks <= 0.1, d_kk <= 0.1
    W_k = np.exp(-d_kk ** 2 / 0.02)
    ref = np.zeros_like(had)
    for i in range(4):
        for j in range(len(src)):
            if S_s[i, j]:
                ref[i, j] = sum(W_k[i, m] for m in range(4) if S_k[i, m] and S_s[m, j])
    np.testing.assert_allclose(had, ref, rtol=1e-5, atol=1e-6)
    # The formula as printed, S_s * (S_k @ W_k @ S_s), written out as sums over keys m, n.
    ref_prod = np.zeros_like(prod)
    for i in range(4):
        for j in range(len(src)):
            if S_s[i, j]:
                ref_prod[i, j] = sum(S_k[i, m] * W_k[m, n] * S_s[n, j]
                                     for m in range(4) for n in range(4))
    np.testing.assert_allclose(prod, ref_prod, rtol=1e-5, atol=1e-6)
    assert not np.allclose(had, prod)
    np.testing.assert_array_equal(matching.second_order_scores(k_s, k_t, src, tgt, 0.1, 'off'),
                                  S_s)


def test_dense_groups_collect_inliers_and_chunking_is_exact():
    src, tgt, inlier, T = make_correspondences(6, n_in=300, n_out=900, noise=0.005)
    seeds = np.flatnonzero(inlier)[:15]
    dense_idx = np.setdiff1d(np.arange(len(src)), seeds)
    d_s, d_t, d_in = src[dense_idx], tgt[dense_idx], inlier[dense_idx]
    groups, weights = matching.dense_groups(src[seeds], tgt[seeds], d_s, d_t, 0.1, 40,
                                            chunk=100)
    assert groups.shape == (15, 40)
    assert d_in[groups[groups >= 0]].mean() >= 0.95
    groups_big, weights_big = matching.dense_groups(src[seeds], tgt[seeds], d_s, d_t, 0.1, 40,
                                                    chunk=100_000)
    # The same groups and weights to the bit (exact_mixer: no sum rounds), ties to the lowest
    # column in both.
    np.testing.assert_array_equal(groups, groups_big)
    np.testing.assert_array_equal(weights, weights_big)
    # One weighted SVD per group recovers the motion.
    safe = np.where(groups >= 0, groups, 0)
    hyps = weighted_kabsch(d_s[safe], d_t[safe], np.where(groups >= 0, weights, 0.0))
    rot, trans = relative_motion(hyps, T[None])
    assert rot.max() < 1.0 and trans.max() < 0.05


def test_dense_groups_of_a_scene_reaching_past_the_float32_reach_do_not_depend_on_chunks():
    """One candidate 30 m out puts the whole set's distances in float64; the blocks without
    it took float32 before (errors of about a centimetre at 20 m), and consistency entries
    near sigma flipped between chunk sizes. Every block now takes the whole set's precision."""
    rng = np.random.default_rng(1)
    R = Rotation.from_rotvec([0.3, -0.5, 0.9]).as_matrix()
    src = rng.uniform(-19.5, 19.5, (8192, 3))
    src[-1] = [30.0, 0.0, 0.0]
    tgt = (src @ R.T + [1.0, 2.0, 0.5] + rng.normal(scale=0.05, size=src.shape)).astype(
        np.float32)
    src = src.astype(np.float32)
    seeds = rng.choice(len(src) - 1, 400, replace=False)
    assert matching.needs_float64(src[seeds], tgt[seeds], src, tgt)
    assert not matching.needs_float64(src[seeds] / 4, tgt[seeds] / 4, src / 4, tgt / 4)
    small, _ = matching.dense_groups(src[seeds], tgt[seeds], src, tgt, 0.1, 40, chunk=4096)
    whole, _ = matching.dense_groups(src[seeds], tgt[seeds], src, tgt, 0.1, 40, chunk=100_000)
    np.testing.assert_array_equal(small, whole)
    # The blocks' distances are the whole set's, to the bit.
    full = matching.trim_distance(src[seeds], tgt[seeds], src, tgt)
    parts = np.hstack([matching.trim_distance(src[seeds], tgt[seeds], src[i:i + 4096],
                                              tgt[i:i + 4096], wide=True)
                       for i in range(0, len(src), 4096)])
    np.testing.assert_array_equal(full, parts)


def test_exact_mixer_makes_every_sum_order_give_the_same_bits():
    """The rounded mixer's products with 0/1 matrices are exact in float32: summed in any
    order, or in float64, the same numbers; and it moves no entry by more than half its grid."""
    rng = np.random.default_rng(11)
    for keys in (7, 200, 400):
        raw = np.exp(-rng.uniform(0, 1, (keys, keys)) ** 2 / 2).astype(np.float32)
        raw *= rng.uniform(size=raw.shape) < 0.6
        mixer = matching.exact_mixer(raw)
        step = 2.0 ** (np.ceil(np.log2(raw.sum(axis=1).max())) - 23)
        assert np.abs(mixer - raw).max() <= step / 2
        S = (rng.uniform(size=(keys, 300)) < 0.3).astype(np.float32)
        exact = mixer.astype(np.float64) @ S.astype(np.float64)
        np.testing.assert_array_equal(mixer @ S, exact)
        reverse = np.zeros(S.shape, np.float32)
        for m in reversed(range(keys)):   # one float32 partial sum at a time, backwards
            reverse += mixer[:, m:m + 1] * S[m]
        np.testing.assert_array_equal(reverse, exact)
    assert not matching.exact_mixer(np.zeros((3, 3))).any()


@pytest.mark.parametrize('mode', ['hadamard', 'product'])
def test_second_order_scores_do_not_depend_on_the_candidates_block(mode):
    """Scored all at once or a few candidates at a time (other matrix shapes, other BLAS
    kernels): the same bits."""
    src, tgt, _, _ = make_correspondences(9, n_in=200, n_out=600, noise=0.005)
    k_s, k_t = src[:150], tgt[:150]
    whole = matching.second_order_scores(k_s, k_t, src, tgt, 0.1, mode)
    parts = np.hstack([matching.second_order_scores(k_s, k_t, src[i:i + 7], tgt[i:i + 7], 0.1,
                                                    mode) for i in range(0, len(src), 7)])
    np.testing.assert_array_equal(whole, parts)


@pytest.mark.parametrize('candidates', [0, 3])
def test_dense_groups_have_group_size_slots_with_few_or_no_candidates(candidates):
    seeds = np.zeros((2, 3), np.float32)
    seeds[1] = 1.0
    dense = np.arange(candidates * 3, dtype=np.float32).reshape(candidates, 3) * 0.01
    idx, val = matching.dense_groups(seeds, seeds, dense, dense, 0.1, group_size=5)
    assert idx.shape == val.shape == (2, 5)
    assert (idx[:, candidates:] == -1).all() and (val[:, candidates:] == 0).all()
    assert set(idx[idx >= 0].tolist()) <= set(range(candidates))


def test_dense_groups_refuse_an_unknown_second_order_mode():
    seeds = np.zeros((2, 3), np.float32)
    with pytest.raises(ValueError, match='unknown second-order mode'):
        matching.dense_groups(seeds, seeds, seeds, seeds, 0.1, 5, 'hadamrd')


def test_dense_groups_are_the_same_whatever_the_blocks_per_merge_and_threads(monkeypatch):
    """Blocks merged one at a time on one thread, or eight at a time on three: the same groups
    and scores to the bit (ties included: the scores of the hadamard mode repeat often)."""
    src, tgt, inlier, _ = make_correspondences(8, n_in=300, n_out=900, noise=0.005)
    seeds = np.flatnonzero(inlier)[:15]
    out = []
    for merge, threads in ((1, '1'), (8, '3'), (3, '2')):
        monkeypatch.setattr(matching, 'DENSE_BLOCKS_PER_MERGE', merge)
        monkeypatch.setenv('CROSS_PCR_THREADS', threads)
        out.append(matching.dense_groups(src[seeds], tgt[seeds], src, tgt, 0.1, 40, chunk=64))
    for groups, weights in out[1:]:
        np.testing.assert_array_equal(groups, out[0][0])
        np.testing.assert_array_equal(weights, out[0][1])


def test_truncated_count_matches_brute_force_and_picks_truth():
    rng = np.random.default_rng(7)
    src = rng.uniform(-2, 2, (300, 3))
    T = np.eye(4)
    T[:3, 3] = [0.5, -0.2, 0.1]
    tgt = transform_points(T, src[:200]) + rng.normal(scale=0.01, size=(200, 3))
    wrong = T.copy()
    wrong[:3, 3] += 0.5
    hyps = np.stack([np.eye(4), T, wrong])
    scores = estimation.truncated_count_scores(hyps, src, cKDTree(tgt), 0.1, chunk=2)
    brute = [np.mean(np.min(np.linalg.norm(transform_points(H, src)[:, None] - tgt[None],
                                           axis=-1), axis=1) < 0.1) for H in hyps]
    np.testing.assert_allclose(scores, brute)
    assert np.argmax(scores) == 1 and scores[1] == pytest.approx(200 / 300, abs=0.01)


def test_distinct_order_merges_near_duplicates():
    T = np.eye(4)
    near = T.copy()
    near[:3, 3] = [0.01, 0, 0]
    far = T.copy()
    far[:3, 3] = [1.0, 0, 0]
    order = estimation.distinct_order(np.stack([T, near, far]), np.array([0.9, 0.8, 0.5]),
                                      rotation_deg=5.0, translation=0.1, limit=5)
    assert order.tolist() == [0, 2]
    # At the same place, a turn of 90 deg is another pose and one of 1 deg the same; both
    # criteria must hold for a duplicate. The limit cuts the list, best first.
    turned, nudged = T.copy(), T.copy()
    turned[:3, :3] = Rotation.from_euler('z', 90, degrees=True).as_matrix()
    nudged[:3, :3] = Rotation.from_euler('z', 1, degrees=True).as_matrix()
    poses = np.stack([T, turned, nudged, far])
    scores = np.array([0.5, 0.7, 0.9, 0.6])
    kwargs = dict(rotation_deg=5.0, translation=0.1)
    assert estimation.distinct_order(poses, scores, limit=5, **kwargs).tolist() == [2, 1, 3]
    assert estimation.distinct_order(poses, scores, limit=2, **kwargs).tolist() == [2, 1]


def box_scene(rng, n=6000):
    """Points on floor, two walls and a box: a well-constrained scene."""
    pts = []
    for axis, offset in ((2, 0.0), (0, -2.0), (1, -2.0)):
        p = rng.uniform(-2, 2, (n // 4, 3))
        p[:, axis] = offset
        pts.append(p)
    box = rng.uniform(-0.3, 0.3, (n // 4, 3))
    face = rng.integers(0, 3, len(box))
    box[np.arange(len(box)), face] = 0.3 * np.sign(rng.normal(size=len(box)))
    pts.append(box + [0.5, 0.5, 0.3])
    return np.vstack(pts)


def test_point_to_plane_icp_converges_from_small_error():
    from cross_pcr_ros.core.pointcloud import estimate_normals

    rng = np.random.default_rng(8)
    tgt = box_scene(rng).astype(np.float32)
    normals, _ = estimate_normals(tgt, 0.15)
    T_true = np.eye(4)
    T_true[:3, :3] = Rotation.from_rotvec([0.02, -0.03, 0.05]).as_matrix()
    T_true[:3, 3] = [0.05, -0.04, 0.03]
    src = transform_points(np.linalg.inv(T_true), box_scene(rng)).astype(np.float32)
    est = estimation.point_to_plane_icp(np.eye(4), src, cKDTree(tgt), tgt, normals,
                                        max_distance=0.3, iterations=40)
    rot, trans = relative_motion(est, T_true)
    assert rot < 0.3 and trans < 0.01


@pytest.mark.parametrize('constraint', ['free', 'axis', 'height'])
def test_point_to_plane_icp_batch_is_separate_calls(constraint):
    # A batch refines every pose on its own, to the last bit as separate calls would:
    # converging ones, one that stops early on its tolerance (the truth itself), and one so far
    # off that it has no match and stays put.
    from cross_pcr_ros.core.pointcloud import estimate_normals

    rng = np.random.default_rng(12)
    tgt = box_scene(rng).astype(np.float32)
    normals, _ = estimate_normals(tgt, 0.15)
    src = box_scene(rng).astype(np.float32)
    starts = [np.eye(4)]
    for _ in range(4):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, 0.04, 3)).as_matrix()
        T[:3, 3] = rng.normal(0.0, 0.05, 3)
        starts.append(T)
    lost = np.eye(4)
    lost[:3, 3] = [50.0, 0.0, 0.0]
    starts = np.stack(starts + [lost])
    options = {'free': {}, 'axis': {'axis': np.array([0.0, 0.0, 1.0])},
               'height': {'axis': np.array([0.0, 0.0, 1.0]), 'height': 0.02}}[constraint]
    tree = cKDTree(tgt)
    for iterations in (3, 25):  # without and with the nearest-neighbour cache
        batch = estimation.point_to_plane_icp(starts, src, tree, tgt, normals, max_distance=0.3,
                                              iterations=iterations, **options)
        single = np.stack([estimation.point_to_plane_icp(T, src, tree, tgt, normals,
                                                         max_distance=0.3,
                                                         iterations=iterations, **options)
                           for T in starts])
        assert batch.shape == starts.shape
        np.testing.assert_array_equal(batch, single)
        # The pose without matches stays where it was (at the height given, if one is).
        expected = lost.copy()
        if 'height' in options:
            expected[2, 3] = options['height']
        np.testing.assert_allclose(batch[-1], expected)
    rot, trans = relative_motion(batch[1], np.eye(4))
    assert trans < 0.03 + (0.02 if 'height' in options else 0.0)
    if constraint == 'free':
        # Unconstrained, every start converges onto the truth (the identity), as the single
        # ICP above does; about an axis the starts' tilts stay, by design.
        for refined in batch[:-1]:
            rot, trans = relative_motion(refined, np.eye(4))
            assert rot < 0.3 and trans < 0.01, (rot, trans)


def test_nearest_cache_answers_exactly_as_the_tree_while_points_drift():
    # The cache an ICP uses between iterations must give the KD-tree's gated answer for every
    # point: small steps (served from the cache), larger jumps (per-point re-queries and
    # rebuilds) and points outside the gate.
    rng = np.random.default_rng(9)
    fixed = rng.uniform(0.0, 2.0, (4000, 3))
    tree = cKDTree(fixed)
    moving = rng.uniform(-0.3, 2.3, (1500, 3))
    cache = estimation.NearestCache(tree, 0.12)
    for step in [0.002] * 10 + [0.03] * 5 + [0.2] + [0.001] * 5:
        moving = moving + rng.normal(0.0, step, 3) + rng.normal(0.0, step / 3, moving.shape)
        dist, idx = cache.query(moving)
        ref_dist, ref_idx = tree.query(moving, k=1, distance_upper_bound=0.12)
        np.testing.assert_array_equal(idx, ref_idx)
        np.testing.assert_allclose(dist, ref_dist, rtol=1e-12)
    assert 1 < cache.rebuilds < 21  # reused on small steps, rebuilt after the jumps


def _violation_reference(source, target, T, margin, tolerance=0.02, silhouette=0.04,
                         min_range=0.1, rays_at_most=12):
    """Brute force of FreeSpaceTest.violation: every ray compared with every target point."""
    r_s = np.linalg.norm(source, axis=1)
    keep = r_s > min_range
    rays, ranges = source[keep] / r_s[keep, None], r_s[keep]
    moved = transform_points(np.linalg.inv(T), target)
    r_m = np.linalg.norm(moved, axis=1)
    on_ray, in_front = 0, 0
    for p, r in zip(moved[r_m > min_range], r_m[r_m > min_range]):
        d = np.linalg.norm(rays - p / r, axis=1)
        near = np.argsort(d, kind='stable')[:rays_at_most]
        near = near[d[near] < silhouette]
        if np.count_nonzero(d[near] < tolerance) >= 2:
            on_ray += 1
            in_front += bool(np.all(ranges[near] > r + margin))
    return (in_front / on_ray if on_ray else 0.0), on_ray


def test_free_space_violation_matches_a_brute_force_reference():
    # A camera-like cone of rays hitting a wall at 3 m; target points in front of the wall on
    # those rays violate free space, points behind it or outside the cone do not count.
    rng = np.random.default_rng(10)
    dirs = np.column_stack([rng.uniform(-0.4, 0.4, (600, 2)), np.ones(600)])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    source = dirs * (3.0 / dirs[:, 2:3])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    T[:3, 3] = [1.0, -2.0, 0.5]
    in_view = np.column_stack([rng.uniform(-0.35, 0.35, (300, 2)), np.ones(300)])
    in_view *= rng.uniform(1.0, 4.0, (300, 1))
    elsewhere = rng.normal(size=(300, 3)) * 4.0
    target = transform_points(T, np.vstack([in_view, elsewhere]))
    test = estimation.FreeSpaceTest(source)
    for margin in (0.05, 0.5):
        got = test.violation(T, target, margin=margin, spare_silhouettes=True)
        expected = _violation_reference(source, target, T, margin)
        assert got[1] == expected[1] > 50
        assert got[0] == pytest.approx(expected[0])
        assert 0.1 < got[0] < 0.9
        strict = test.violation(T, target, margin=margin)
        expected = _violation_reference(source, target, T, margin, silhouette=0.02,
                                        rays_at_most=4)
        assert strict[1] == expected[1] and strict[0] == pytest.approx(expected[0])


def test_free_space_spares_map_points_at_a_silhouette():
    # A camera sees a box at 2 m in front of a wall at 4 m. Map points on the box's edge,
    # pushed a little past it by noise, sit on rays that hit the wall: with the rays of the box
    # beside them they are spared; deep inside the wall's part of the view they violate. The
    # strict count (the acceptance check's) counts the edge points too.
    u = np.linspace(-0.5, 0.5, 51)  # rays 0.02 apart
    dirs = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
    dirs = np.column_stack([dirs, np.ones(len(dirs))])
    on_box = dirs[:, 0] < -0.01
    depth = np.where(on_box, 2.0, 4.0)
    source = dirs * depth[:, None]
    rows = np.linspace(-0.2, 0.2, 21)
    # 0.012 past the last box ray's neighbour: 0.032 from the box rays, 0.008-0.012 from the
    # wall rays next to it.
    edge = np.column_stack([np.full(21, 0.012), rows, np.ones(21)]) * 2.0
    deep = np.column_stack([np.full(21, 0.3), rows, np.ones(21)]) * 2.0
    test = estimation.FreeSpaceTest(source)
    assert test.violation(np.eye(4), edge, margin=0.15, spare_silhouettes=True) == (0.0, 21)
    assert test.violation(np.eye(4), edge, margin=0.15) == (1.0, 21)
    narrow = estimation.FreeSpaceTest(source, silhouette_tolerance=0.0)
    assert narrow.violation(np.eye(4), edge, margin=0.15, spare_silhouettes=True) == (1.0, 21)
    for spare in (True, False):
        assert test.violation(np.eye(4), deep, margin=0.15, spare_silhouettes=spare) == (1.0, 21)


def test_nearest_cache_with_a_single_fixed_point_and_a_bad_bound():
    tree = cKDTree(np.zeros((1, 3)))
    cache = estimation.NearestCache(tree, 0.5)  # k = 1: nearest and k-th are the same point
    moving = np.random.default_rng(13).uniform(-0.6, 0.6, (200, 3))
    for _ in range(6):
        moving = moving + 0.001
        dist, idx = cache.query(moving)
        ref_dist, ref_idx = tree.query(moving, k=1, distance_upper_bound=0.5)
        np.testing.assert_array_equal(idx, ref_idx)
        np.testing.assert_allclose(dist, ref_dist, rtol=1e-12)
    with pytest.raises(ValueError, match='must exceed the gate'):
        estimation.NearestCache(tree, 0.5, bound=0.4)
