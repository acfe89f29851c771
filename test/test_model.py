"""The learned backend: neighbour tables, KPConv against a slow reference, encoders, attention,
checkpoints, the extractor and the registrar with ``features.backend=learned``.

Everything runs on tiny clouds (a few hundred points) and tiny widths, on the CPU; the CUDA
check runs only where a GPU is present.
"""

import dataclasses
import math

import numpy as np
import pytest

torch = pytest.importorskip('torch')
import torch.nn.functional as F  # noqa: E402

from cross_pcr_ros.core import Registrar, RegistrarConfig  # noqa: E402
from cross_pcr_ros.core.config import FeatureConfig  # noqa: E402
from cross_pcr_ros.core.errors import (ConfigError, InputError,  # noqa: E402
                                       MissingDependencyError)
from cross_pcr_ros.core.features import FeatureInput, SignInvariantFPFH  # noqa: E402
from cross_pcr_ros.core.pointcloud import build_pyramid, estimate_normals  # noqa: E402
from cross_pcr_ros.core.geometry import align_vectors  # noqa: E402
from cross_pcr_ros.model.attention import (  # noqa: E402
    AttentionBackbone, GeometricStructureEmbedding, MultiHeadAttention, farthest_point_indices,
    sinusoidal_embedding)
from cross_pcr_ros.model.checkpoint import load_checkpoint, save_checkpoint, sha256_of  # noqa
from cross_pcr_ros.model.encoder import make_encoder  # noqa: E402
from cross_pcr_ros.model.extractor import LearnedExtractor  # noqa: E402
from cross_pcr_ros.model.inputs import FPFH_DIM, input_features  # noqa: E402
from cross_pcr_ros.model.kpconv import (  # noqa: E402
    KPConv, Neighborhood, ResidualBlock, UnaryBlock, kernel_points)
from cross_pcr_ros.model.network import CrossPCRNet, ModelConfig  # noqa: E402
from cross_pcr_ros.model.pyramid import build_pyramid_tensors, radius_neighbors  # noqa: E402

VOXEL = 0.05
TINY = ModelConfig(voxel_size=VOXEL, widths=(8, 16, 16), dense_dim=8, norm_groups=4,
                   d_model=16, num_heads=2, d_ffn=32, attention_blocks=('self', 'cross'),
                   sparse_dim=16, max_keys=64)


@pytest.fixture(scope='module', autouse=True)
def one_thread():
    """Tiny tensors: threading costs more than it gains (and CI cores are shared)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def corner(seed=0, size=0.5, n=1500):
    """Three orthogonal patches (floor and two walls) with some clutter, (n, 3) float32 [m]."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0.0, size, (n, 3))
    axis = np.where(rng.random(n) < 0.05, 3, rng.integers(0, 3, n))
    for a in range(3):
        p[axis == a, a] = rng.normal(0.0, 0.003, (axis == a).sum())
    return p.astype(np.float32)


def levels_of(points, num_levels=3):
    return build_pyramid(points, VOXEL, num_levels)


@pytest.fixture(scope='module')
def tiny_levels():
    levels = levels_of(corner())
    assert 150 < len(levels[0]) < 600 and len(levels[-1]) >= 8
    return levels


@pytest.fixture(scope='module')
def tiny_pyr(tiny_levels):
    return build_pyramid_tensors(tiny_levels, voxel_size=VOXEL)


def tiny_net(seed=0, **changes):
    torch.manual_seed(seed)
    return CrossPCRNet(TINY.replace(**changes))


# -- neighbour tables -------------------------------------------------------------------------

def brute_force_neighbors(queries, supports, radius, limit):
    d = np.linalg.norm(queries[:, None] - supports[None], axis=2)
    rows = []
    for row in d:
        order = np.argsort(row, kind='stable')
        rows.append([j for j in order if row[j] < radius][:limit])
    width = max(1, max(len(r) for r in rows))
    out = np.full((len(queries), width), len(supports), dtype=np.int64)
    for i, r in enumerate(rows):
        out[i, :len(r)] = r
    return out


def test_radius_neighbors_equal_brute_force():
    rng = np.random.default_rng(1)
    supports = rng.uniform(0, 1, (200, 3))
    queries = rng.uniform(0, 1, (50, 3))
    for radius, limit in [(0.15, 5), (0.3, 40), (0.01, 3), (5.0, 1)]:
        table = radius_neighbors(queries, supports, radius, limit)
        assert np.array_equal(table, brute_force_neighbors(queries, supports, radius, limit))


def test_pyramid_tables_equal_brute_force(tiny_levels, tiny_pyr):
    pyr, lv = tiny_pyr, [lvl.astype(np.float64) for lvl in tiny_levels]
    limits = (38, 36, 36)
    assert pyr.num_levels == 3 and pyr.radii == pytest.approx((0.125, 0.25, 0.5))
    for level in range(3):
        r = pyr.radii[level]
        assert np.array_equal(pyr.neighbors[level].numpy(),
                              brute_force_neighbors(lv[level], lv[level], r, limits[level]))
        subset = pyr.fps_indices[level].numpy()
        assert len(subset) == math.ceil(len(lv[level]) / 2) and len(set(subset)) == len(subset)
        assert np.array_equal(pyr.fps_neighbors[level].numpy(), brute_force_neighbors(
            lv[level], lv[level][subset], 1.26 * r, limits[level]))
    for level in range(2):
        r = pyr.radii[level]
        fine, coarse = lv[level], lv[level + 1]
        assert np.array_equal(pyr.subsampling[level].numpy(),
                              brute_force_neighbors(coarse, fine, r, limits[level]))
        d = np.linalg.norm(fine[:, None] - coarse[None], axis=2)
        assert np.array_equal(pyr.upsampling[level].numpy(), d.argmin(axis=1))
        idx = pyr.interp_indices[level].numpy()
        assert np.array_equal(idx, np.argsort(d, axis=1)[:, :3])
        w = pyr.interp_weights[level].numpy()
        expect = 1.0 / np.maximum(np.take_along_axis(d, idx, axis=1), 1e-8)
        assert np.allclose(w, expect / expect.sum(1, keepdims=True), atol=1e-5)


def test_pyramid_queries_use_the_pool_size_not_every_core(monkeypatch):
    from cross_pcr_ros.core import parallel
    from cross_pcr_ros.model import pyramid

    seen = []

    class Tree:
        def __init__(self, points):
            self.n = len(points)

        def query(self, queries, k, workers, **kwargs):
            seen.append(workers)
            ks = len(k)
            return (np.zeros((len(queries), ks)),
                    np.tile(np.arange(ks), (len(queries), 1)) % self.n)

    monkeypatch.setattr(pyramid, 'cKDTree', Tree)
    points = np.random.default_rng(0).uniform(size=(20, 3))
    try:
        parallel.set_max_threads(1)
        radius_neighbors(points, points, 0.5, 4)
        pyramid.knn_interpolation(points, points, 3)
    finally:
        parallel.set_max_threads(None)
    assert seen == [1, 1]


def test_pyramid_handles_tiny_levels():
    levels = [np.random.default_rng(0).uniform(0, 0.3, (20, 3)).astype(np.float32),
              np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2]], np.float32),
              np.array([[0.15, 0.15, 0.15]], np.float32)]
    pyr = build_pyramid_tensors(levels, voxel_size=VOXEL)
    assert pyr.interp_indices[1].shape == (2, 1) and pyr.fps_indices[2].tolist() == [0]
    assert pyr.neighbors[2].tolist() == [[0]]


# -- KPConv -----------------------------------------------------------------------------------

def reference_kpconv(features, queries, supports, neighbors, kernel, sigma, weights):
    """Literal per-point, per-neighbour, per-kernel-point loops (float64)."""
    n = len(supports)
    out = np.zeros((len(queries), weights.shape[2]))
    for i, q in enumerate(queries):
        count = 0
        for j in neighbors[i]:
            if j >= n:
                continue
            count += 1
            for k, kp in enumerate(kernel):
                h = max(0.0, 1.0 - np.linalg.norm(supports[j] - q - kp) / sigma)
                out[i] += h * features[j] @ weights[k]
        out[i] /= max(count, 1)
    return out


@pytest.mark.parametrize('strided', [False, True])
def test_kpconv_equals_slow_reference(strided):
    rng = np.random.default_rng(2)
    supports = rng.uniform(0, 0.3, (40, 3))
    queries = supports[::3] if strided else supports
    radius = 0.1
    neighbors = radius_neighbors(queries, supports, radius, 12)
    conv = KPConv(5, 4, radius=radius, sigma=0.8 * radius).double()
    feats = rng.normal(size=(40, 5))
    q_t = torch.from_numpy(np.ascontiguousarray(queries))
    s_t = torch.from_numpy(supports)
    nbhd = Neighborhood(q_t if strided else s_t, s_t, torch.from_numpy(neighbors))
    got = conv(torch.from_numpy(feats), nbhd).detach().numpy()
    expect = reference_kpconv(feats, queries, supports, neighbors, conv.kernel.double().numpy(),
                              0.8 * radius, conv.weights.detach().numpy())
    assert np.abs(expect).max() > 1e-3
    np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-12)


def test_kernel_points_fixed_arrangement():
    kp = kernel_points(15)
    assert kp.shape == (15, 3) and torch.all(kp[0] == 0)
    assert torch.allclose(kp[1:].norm(dim=1), torch.ones(14, dtype=torch.float64))
    assert torch.equal(kp, kernel_points(15))
    # Well spread: no two shell points closer than 0.7 (unit sphere).
    d = torch.cdist(kp[1:], kp[1:]) + 10 * torch.eye(14, dtype=torch.float64)
    assert d.min() > 0.7


def test_blocks_shapes_and_gradients(tiny_pyr):
    pts, nbrs = tiny_pyr.points, tiny_pyr.neighbors
    level = Neighborhood(pts[0], pts[0], nbrs[0])
    down = Neighborhood(pts[1], pts[0], tiny_pyr.subsampling[0])
    x = torch.randn(len(pts[0]), 6, requires_grad=True)
    block = ResidualBlock(6, 16, 4, radius=0.125, sigma=0.1)
    strided = ResidualBlock(16, 16, 4, radius=0.125, sigma=0.1, strided=True)
    y = block(x, level)
    z = strided(y, down)
    u = UnaryBlock(16, 8, 4)(z)
    assert y.shape == (len(pts[0]), 16) and z.shape == (len(pts[1]), 16) and u.shape[1] == 8
    u.square().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    with pytest.raises(ValueError, match='strided'):
        block(x, down)


# -- encoders and attention -------------------------------------------------------------------

@pytest.mark.parametrize('kind', ['dre', 'kpconv_fpn'])
def test_encoders_run_and_backpropagate(kind, tiny_pyr):
    torch.manual_seed(0)
    encoder = make_encoder(TINY, kind)
    ones = torch.ones(len(tiny_pyr.points[0]), 1)
    dense, sparse = encoder(tiny_pyr, ones)
    assert dense.shape == (len(tiny_pyr.points[0]), TINY.dense_dim)
    assert sparse.shape == (len(tiny_pyr.points[-1]), TINY.widths[-1])
    (dense.square().mean() + sparse.square().mean()).backward()
    missing = [n for n, p in encoder.named_parameters() if p.grad is None]
    assert not missing


def test_dre_has_three_multi_density_blocks():
    encoder = make_encoder(TINY, 'dre')
    assert len(encoder.blocks) == 3
    assert encoder.blocks[0].denser is None and encoder.blocks[1].denser is not None


def test_embedding_chunked_equals_unchunked_and_keys_are_columns():
    torch.manual_seed(0)
    pts = torch.rand(40, 3)
    emb = GeometricStructureEmbedding(16, sigma_d=0.2, sigma_a=15.0)
    full = emb(pts)
    assert full.shape == (40, 40, 16)
    for rows in (1, 7, 40):
        assert torch.allclose(emb(pts, chunk_rows=rows), full, atol=1e-6)
    keys = farthest_point_indices(pts, 10)
    assert torch.allclose(emb(pts, keys), full[:, keys], atol=1e-6)


def test_farthest_point_indices_match_the_numpy_sampling():
    """The device sampling (its index kept on the device, no host read per step) picks what
    the numpy one of the pyramid picks."""
    from cross_pcr_ros.model.pyramid import farthest_point_sampling

    torch.manual_seed(1)
    pts = torch.rand(300, 3) * 4
    keys = farthest_point_indices(pts, 64)
    assert keys.dtype == torch.int64 and keys.shape == (64,)
    np.testing.assert_array_equal(keys.numpy(), farthest_point_sampling(pts.numpy(), 64))


def test_embedding_table_matches_exact_evaluation():
    torch.manual_seed(0)
    pts = torch.rand(30, 3) * 3
    table = GeometricStructureEmbedding(32, sigma_d=0.2, sigma_a=15.0)
    exact = GeometricStructureEmbedding(32, sigma_d=0.2, sigma_a=15.0, table_step=0.0)
    exact.load_state_dict(table.state_dict())
    assert torch.allclose(table(pts), exact(pts), atol=2e-4)


def test_embedding_memory_does_not_grow_with_the_cloud_extent_or_its_square(monkeypatch):
    """One stray point kilometres out would make a distance table of millions of rows (it
    grows with the largest distance), and the nearest-neighbour search used N x N matrices:
    the table gives way to exact evaluation, the search goes a block of rows at a time."""
    import cross_pcr_ros.model.attention as attention

    torch.manual_seed(0)
    pts = torch.rand(3000, 3) * 3
    pts[0] = torch.tensor([5000.0, 0.0, 0.0])
    keys = farthest_point_indices(pts, 8)
    table = GeometricStructureEmbedding(16, sigma_d=0.2, sigma_a=15.0)
    exact = GeometricStructureEmbedding(16, sigma_d=0.2, sigma_a=15.0, table_step=0.0)
    exact.load_state_dict(table.state_dict())
    rows, cdist = [], torch.cdist

    def embedding(x, dim):
        rows.append(x.numel())
        return sinusoidal_embedding(x, dim)

    def blocked(a, b):
        rows.append(len(a) * len(b))
        return cdist(a, b)

    monkeypatch.setattr(attention, 'sinusoidal_embedding', embedding)
    monkeypatch.setattr(attention.torch, 'cdist', blocked)
    out = table(pts, keys, chunk_rows=500)
    assert max(rows) <= (1 << 22) + 3000   # a table of 5000 / 0.2 * 64 rows: 1.6 million
    monkeypatch.undo()
    assert torch.allclose(out, exact(pts, keys, chunk_rows=500), atol=1e-5)


def test_embedding_of_a_cloud_far_from_the_origin_is_that_of_the_same_cloud_near_it():
    """cdist's matrix-product form loses the distances of float32 points far out (squared
    norms of 1e7 m^2 at 3 km): their nearest neighbours, and the angle term, went wrong."""
    torch.manual_seed(0)
    pts = torch.rand(256, 3) * 8
    emb = GeometricStructureEmbedding(32, sigma_d=0.2, sigma_a=15.0)
    near = emb(pts)
    for shift in (300.0, 3000.0):
        far = (pts.double() + torch.tensor([shift, -shift / 2, 10.0], dtype=torch.float64))
        # What is left is the float32 spacing of the far coordinates (2.4e-4 m at 3 km).
        assert torch.allclose(emb(far.float()), near, atol=2e-3), shift


def test_embedding_matches_definition():
    """Distance and angle terms written out for one (query, key) pair."""
    torch.manual_seed(0)
    pts = torch.rand(8, 3, dtype=torch.float64)
    emb = GeometricStructureEmbedding(8, sigma_d=0.3, sigma_a=15.0, angle_k=3,
                                      table_step=0.0).double()
    out = emb(pts)
    i, j = 2, 5
    d = pts - pts[i]
    knn = torch.argsort(d.norm(dim=1))[1:4]
    angles = []
    for x in knn:
        a, b = d[x], d[j]
        angles.append(torch.atan2(torch.linalg.cross(a, b).norm(), a @ b))
    angle_terms = [emb.proj_a(sinusoidal_embedding(torch.stack([t]) * 12 / math.pi, 8))
                   for t in angles]
    expect = (emb.proj_d(sinusoidal_embedding(torch.stack([d[j].norm()]) / 0.3, 8))
              + torch.stack(angle_terms).amax(dim=0))
    assert torch.allclose(out[i, j], expect[0], atol=1e-10)


def test_geometric_attention_equals_explicit_projection():
    torch.manual_seed(0)
    layer = MultiHeadAttention(16, 4, geometric=True).double()
    x = torch.randn(7, 16, dtype=torch.float64)
    e = torch.randn(7, 7, 16, dtype=torch.float64)
    got = layer(x, x, e)
    # Written out: scores = (q . k + q . W_P e) / sqrt(d_head) per head.
    q = layer.proj_q(x).view(7, 4, 4)
    k = layer.proj_k(x).view(7, 4, 4)
    v = layer.proj_v(x).view(7, 4, 4)
    p = layer.proj_p(e).view(7, 7, 4, 4)
    scores = (torch.einsum('nhc,mhc->hnm', q, k) + torch.einsum('nhc,nmhc->hnm', q, p)) / 2.0
    context = torch.einsum('hnm,mhc->nhc', scores.softmax(-1), v).reshape(7, 16)
    expect = layer.norm(x + layer.proj_out(context))
    assert torch.allclose(got, expect, atol=1e-12)


def test_backbone_is_symmetric_in_source_and_target():
    torch.manual_seed(0)
    backbone = AttentionBackbone(('self', 'cross') * 2, 16, 2, 32)
    emb = GeometricStructureEmbedding(16, sigma_d=0.2, sigma_a=15.0)
    ps, pt = torch.rand(9, 3), torch.rand(6, 3)
    fs, ft = torch.randn(9, 16), torch.randn(6, 16)
    es, et = emb(ps), emb(pt)
    a, b = backbone(fs, ft, source_embedding=es, target_embedding=et)
    b2, a2 = backbone(ft, fs, source_embedding=et, target_embedding=es)
    assert a.shape == (9, 16) and b.shape == (6, 16)
    assert torch.allclose(a, a2, atol=1e-6) and torch.allclose(b, b2, atol=1e-6)


# -- the network ------------------------------------------------------------------------------

def test_network_shapes_and_backward_through_everything(tiny_pyr):
    net = tiny_net()
    src_pyr = tiny_pyr
    tgt_pyr = net.pyramid(levels_of(corner(seed=3)))
    out = net(src_pyr, tgt_pyr)
    n0, nl = len(src_pyr.points[0]), len(src_pyr.points[-1])
    m0, ml = len(tgt_pyr.points[0]), len(tgt_pyr.points[-1])
    assert [tuple(o.shape) for o in out] == [(n0, 8), (nl, 16), (m0, 8), (ml, 16)]
    for o in out:
        assert torch.allclose(o.norm(dim=1), torch.ones(len(o)), atol=1e-5)
    # A loss that couples the clouds reaches every parameter, cross-attention included.
    loss = (out[0][:5] @ out[2][:5].T).sum() + (out[1] @ out[3].T).square().sum()
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None]
    assert not missing
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())


def test_forward_is_pair_of_encodes(tiny_pyr):
    net = tiny_net().eval()
    with torch.no_grad():
        a = net(tiny_pyr, tiny_pyr)
        b = net.pair(net.encode(tiny_pyr), net.encode(tiny_pyr))
    assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_key_cap_keeps_every_superpoint_a_query(tiny_pyr):
    net = tiny_net(max_keys=5).eval()
    with torch.no_grad():
        enc = net.encode(tiny_pyr)
        out = net.pair(enc, enc)
    nl = len(tiny_pyr.points[-1])
    assert enc.keys.shape == (5,) and enc.embedding.shape == (nl, 5, 16)
    assert out[1].shape == (nl, 16) and torch.isfinite(out[1]).all()


def test_cpu_determinism_under_fixed_seed(tiny_pyr):
    a = tiny_net(seed=7).eval()
    b = tiny_net(seed=7).eval()
    with torch.no_grad():
        out_a, out_b = a(tiny_pyr, tiny_pyr), b(tiny_pyr, tiny_pyr)
        again = a(tiny_pyr, tiny_pyr)
    assert all(torch.equal(x, y) for x, y in zip(out_a, out_b))
    assert all(torch.equal(x, y) for x, y in zip(out_a, again))


def test_model_config_round_trip_and_validation():
    cfg = ModelConfig()
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert isinstance(cfg.to_dict()['widths'], list)
    with pytest.raises(ConfigError, match='unknown keys'):
        ModelConfig.from_dict({'widths_typo': [1, 2, 3]})
    with pytest.raises(ConfigError, match='widths'):
        ModelConfig(widths=(8, 16))
    with pytest.raises(ConfigError, match='encoder'):
        ModelConfig(encoder='pointnet')
    # Values a stored config could hold that would fail later, at the first cloud.
    for key, value in (('voxel_size', float('nan')), ('voxel_size', float('inf')),
                       ('radius_factor', float('inf')), ('sigma_d', float('nan')),
                       ('input_dim', 0)):
        with pytest.raises(ConfigError, match=key):
            ModelConfig(**{key: value})


def test_checkpoint_round_trip(tmp_path, tiny_pyr):
    net = tiny_net().eval()
    path = save_checkpoint(tmp_path / 'tiny.pt', net, net.config,
                           {'epoch': 3, 'rr': np.float32(0.5)})
    loaded, cfg, extra = load_checkpoint(path, device='cpu')
    assert cfg == net.config and extra == {'epoch': 3, 'rr': 0.5} and not loaded.training
    with torch.no_grad():
        assert all(torch.equal(x, y) for x, y in zip(net(tiny_pyr, tiny_pyr),
                                                      loaded(tiny_pyr, tiny_pyr)))
    assert len(sha256_of(path)) == 64
    # Strict keys: a checkpoint whose weights do not fit its config is refused.
    payload = torch.load(path, weights_only=True)
    payload['state_dict'].pop('output_proj.weight')
    torch.save(payload, tmp_path / 'broken.pt')
    with pytest.raises(ConfigError, match='do not fit'):
        load_checkpoint(tmp_path / 'broken.pt')


# -- the extractor and the registrar ----------------------------------------------------------

@pytest.fixture(scope='module')
def tiny_checkpoint(tmp_path_factory):
    net = tiny_net()
    return save_checkpoint(tmp_path_factory.mktemp('ckpt') / 'tiny.pt', net, net.config,
                           {'note': 'random init'})


def test_learned_extractor_end_to_end(tiny_checkpoint, tiny_levels):
    extractor = LearnedExtractor(FeatureConfig(backend='learned',
                                               checkpoint=str(tiny_checkpoint), device='cpu'))
    normals = np.zeros_like(tiny_levels[0])
    cloud = FeatureInput(levels=tuple(tiny_levels), normals=normals, voxel_size=VOXEL)
    feats = extractor.encode(cloud)
    assert feats.dense.shape == (len(tiny_levels[0]), 8) and feats.dense.dtype == np.float32
    assert feats.sparse.shape == (len(tiny_levels[-1]), 16)
    other = extractor.encode(FeatureInput(levels=tuple(levels_of(corner(seed=5))),
                                          normals=np.zeros((1, 3), np.float32),
                                          voxel_size=VOXEL))
    pair = extractor.pair(feats, other)
    for x in (feats.dense, feats.sparse, pair.source_dense, pair.source_sparse,
              pair.target_dense, pair.target_sparse):
        assert np.isfinite(x).all()
        np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, atol=1e-5)
    assert pair.source_dense.shape == feats.dense.shape
    assert pair.target_sparse.shape == (len(other.sparse), 16)
    strict = LearnedExtractor(FeatureConfig(backend='learned', checkpoint=str(tiny_checkpoint),
                                            device='cpu', scale_to_checkpoint=False))
    with pytest.raises(ConfigError, match='voxel_size'):
        strict.encode(FeatureInput(levels=tuple(tiny_levels), normals=normals,
                                   voxel_size=0.1))
    for each in (extractor, strict):
        with pytest.raises(ConfigError, match='num_levels'):
            each.encode(FeatureInput(levels=tuple(tiny_levels[:2]), normals=normals,
                                     voxel_size=VOXEL))


@pytest.mark.parametrize('factor', [5.0, 0.5])
def test_learned_extractor_scales_clouds_to_the_checkpoint_voxel(tiny_checkpoint, tiny_levels,
                                                                factor):
    # A cloud `factor` times larger, at a voxel `factor` times larger, has the features of the
    # cloud at the checkpoint's voxel (an outdoor map at 0.25 m through a 0.05 m checkpoint),
    # both alone and paired, since the network sees it scaled back.
    extractor = LearnedExtractor(FeatureConfig(backend='learned',
                                               checkpoint=str(tiny_checkpoint), device='cpu'))
    normals = np.zeros_like(tiny_levels[0])
    other_levels = tuple(levels_of(corner(seed=5)))
    other_normals = np.zeros_like(other_levels[0])

    def features(levels, other, voxel):
        src = extractor.encode(FeatureInput(levels=levels, normals=normals, voxel_size=voxel))
        tgt = extractor.encode(FeatureInput(levels=other, normals=other_normals,
                                            voxel_size=voxel))
        return src, extractor.pair(src, tgt)

    def grown(levels):
        return tuple((lvl * np.float32(factor)).astype(np.float32) for lvl in levels)

    src, pair = features(tuple(tiny_levels), other_levels, VOXEL)
    big_src, big_pair = features(grown(tiny_levels), grown(other_levels), VOXEL * factor)
    np.testing.assert_allclose(big_src.dense, src.dense, atol=2e-4)
    np.testing.assert_allclose(big_src.sparse, src.sparse, atol=2e-4)
    for name in ('source_dense', 'source_sparse', 'target_dense', 'target_sparse'):
        np.testing.assert_allclose(getattr(big_pair, name), getattr(pair, name), atol=2e-4)
    # Unscaled, the network sees other neighbourhoods: other features.
    plain = LearnedExtractor(FeatureConfig(backend='learned', checkpoint=str(tiny_checkpoint),
                                           device='cpu', scale_to_checkpoint=False))
    seen_raw = plain.encode(FeatureInput(levels=grown(tiny_levels), normals=normals,
                                         voxel_size=VOXEL))
    assert np.abs(seen_raw.dense - src.dense).max() > 1e-2


def test_gravity_aligned_extractor_levels_a_tilted_cloud(tmp_path, tiny_levels):
    # A gravity-aligned model sees the cloud levelled by its up direction: a tilted copy that
    # carries its tilted up gives the features of the upright cloud (the tilt is undone up to a
    # translation, and KPConv and the structure embedding are translation invariant).
    net = tiny_net(gravity_aligned=True).eval()
    path = save_checkpoint(tmp_path / 'level.pt', net, net.config, {})
    extractor = LearnedExtractor(FeatureConfig(backend='learned', checkpoint=str(path),
                                               device='cpu'))
    z = np.array([0.0, 0.0, 1.0])
    tilt_up = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = align_vectors(z, tilt_up)
    tilted = tuple((lvl.astype(np.float64) @ R.T).astype(np.float32) for lvl in tiny_levels)
    normals = np.zeros_like(tiny_levels[0])

    def encode(levels, up):
        return extractor.encode(FeatureInput(levels=levels, normals=normals, voxel_size=VOXEL,
                                             up=up))

    upright = encode(tuple(tiny_levels), z)
    levelled = encode(tilted, tilt_up)
    np.testing.assert_allclose(levelled.dense, upright.dense, atol=2e-4)
    np.testing.assert_allclose(levelled.sparse, upright.sparse, atol=2e-4)
    # Without an up direction the tilted cloud is taken as it is: other features.
    raw = encode(tilted, None)
    assert np.abs(raw.dense - upright.dense).max() > 1e-2


def test_fpfh_inputs_are_the_handcrafted_descriptors_and_rotation_invariant(tiny_levels):
    assert input_features(tiny_levels, 'ones', VOXEL) is None
    feats = input_features(tiny_levels, 'fpfh', VOXEL)
    assert feats.shape == (len(tiny_levels[0]), 1 + FPFH_DIM) and feats.dtype == np.float32
    np.testing.assert_array_equal(feats[:, 0], 1.0)
    # The rest is the handcrafted backend's dense descriptor with its default settings.
    normals, _ = estimate_normals(tiny_levels[0], 6 * VOXEL, max_neighbors=300)
    reference = SignInvariantFPFH(FeatureConfig()).encode(
        FeatureInput(levels=tuple(tiny_levels), normals=normals, voxel_size=VOXEL)).dense
    np.testing.assert_allclose(feats[:, 1:], reference, atol=1e-6)
    # Normals handed in (as the registrar's, oriented another way) give the same inputs.
    flipped = normals * np.where(np.arange(len(normals)) % 2, -1.0, 1.0)[:, None]
    np.testing.assert_allclose(input_features(tiny_levels, 'fpfh', VOXEL,
                                              normals=flipped.astype(np.float32)), feats,
                               atol=1e-6)
    # A rigid motion of the cloud leaves them unchanged up to float rounding, which can move
    # a pair feature over a histogram bin edge: nearly every row stays nearly the same.
    R = align_vectors(np.array([0.0, 0.0, 1.0]), np.array([0.6, 0.0, 0.8]))
    moved = [(lvl.astype(np.float64) @ R.T + [2.0, -1.0, 0.5]).astype(np.float32)
             for lvl in tiny_levels]
    cosine = np.einsum('nc,nc->n', input_features(moved, 'fpfh', VOXEL)[:, 1:], feats[:, 1:])
    assert np.median(cosine) > 0.999 and np.mean(cosine > 0.98) > 0.95, np.percentile(cosine, 5)
    # Another cloud's descriptors differ.
    other = input_features(levels_of(corner(seed=5)), 'fpfh', VOXEL)
    assert np.median(other[:len(feats), 1:] @ feats[:, 1:].T) < 0.999
    with pytest.raises(ValueError, match='input features'):
        input_features(tiny_levels, 'normals', VOXEL)


def test_fpfh_input_model_config_and_forward(tiny_levels):
    assert TINY.replace(input_features='fpfh').input_dim == 1 + FPFH_DIM
    with pytest.raises(ConfigError, match='input_dim'):
        TINY.replace(input_features='fpfh', input_dim=5)
    with pytest.raises(ConfigError, match='input_features ones needs input_dim 1'):
        TINY.replace(input_features='ones', input_dim=1 + FPFH_DIM)
    with pytest.raises(ConfigError, match='input_features'):
        TINY.replace(input_features='normals')
    net = tiny_net(input_features='fpfh').eval()
    pyr = net.pyramid(tiny_levels)
    assert pyr.inputs.shape == (len(tiny_levels[0]), 1 + FPFH_DIM)
    with torch.no_grad():
        dense, sparse, _, _ = net(pyr, pyr)
    assert dense.shape == (len(tiny_levels[0]), TINY.dense_dim) and torch.isfinite(dense).all()
    # The inputs change the output: the model reads them.
    blank = dataclasses.replace(pyr, inputs=torch.ones_like(pyr.inputs))
    with torch.no_grad():
        assert not torch.allclose(net(blank, blank)[0], dense, atol=1e-4)
    # A pyramid without inputs is refused, not silently fed ones.
    bare = dataclasses.replace(pyr, inputs=None)
    with pytest.raises(ValueError, match='fpfh inputs'):
        net.encode(bare)


def test_registrar_with_fpfh_input_checkpoint(tmp_path):
    net = tiny_net(input_features='fpfh', gravity_aligned=True)
    path = save_checkpoint(tmp_path / 'fpfh.pt', net, net.config, {})
    registrar = Registrar(RegistrarConfig().replace(**{
        'features.backend': 'learned', 'features.checkpoint': str(path),
        'features.device': 'cpu'}))
    target = corner(seed=11, size=0.8, n=3000)
    calls = []
    extractor = registrar._extractor
    encode, pair = extractor.encode, extractor.pair
    extractor.encode = lambda cloud: calls.append('encode') or encode(cloud)
    extractor.pair = lambda a, b: calls.append('pair') or pair(a, b)
    result = registrar.register(target[::2] + np.float32(0.03), target,
                                gravity_source=np.array([0.0, 0.0, -1.0]))
    assert result.T_target_source.shape == (4, 4) and np.isfinite(result.T_target_source).all()
    # Both clouds went through the FPFH-input network, and its matches made hypotheses.
    assert calls.count('encode') == 2 and calls.count('pair') == 1
    assert result.num_hypotheses > 0 and result.num_correspondences > 0


def test_default_checkpoint_is_checked_against_its_recorded_sha256(tmp_path, monkeypatch):
    from cross_pcr_ros.model import extractor as ex

    net = tiny_net()
    path = save_checkpoint(tmp_path / 'default.pt', net, net.config, {})
    monkeypatch.setattr(ex, 'DEFAULT_CHECKPOINT', path)
    config = FeatureConfig(backend='learned', device='cpu')
    assert LearnedExtractor(config).checkpoint == path  # nothing recorded: loads
    (tmp_path / 'default.pt.sha256').write_text(sha256_of(path) + '  default.pt\n')
    assert LearnedExtractor(config).checkpoint_sha256 == sha256_of(path)
    (tmp_path / 'default.pt.sha256').write_text('0' * 64 + '\n')
    with pytest.raises(ConfigError, match='damaged'):
        LearnedExtractor(config)
    # Named by its path, the shipped file is checked too (it was not).
    with pytest.raises(ConfigError, match='damaged'):
        LearnedExtractor(FeatureConfig(backend='learned', device='cpu', checkpoint=str(path)))
    # ... and through a link of another name (whose own .sha256 does not exist).
    link = tmp_path / 'link.pt'
    link.symlink_to(path)
    with pytest.raises(ConfigError, match='damaged'):
        LearnedExtractor(FeatureConfig(backend='learned', device='cpu', checkpoint=str(link)))


def test_a_state_from_another_device_is_moved_once(tiny_checkpoint, tiny_levels):
    """A map encoded on the CPU and frames registered on a GPU: the map's state (about
    100 MiB at the default caps) was moved for every registration. Here torch's 'meta'
    device stands in for the other one."""
    import gc

    extractor = LearnedExtractor(FeatureConfig(backend='learned', checkpoint=str(tiny_checkpoint),
                                               device='cpu'))
    state = extractor.encode(FeatureInput(levels=tuple(tiny_levels),
                                          normals=np.zeros_like(tiny_levels[0]),
                                          voxel_size=VOXEL)).state
    assert extractor._here(state) is state                 # on its device: as it is
    extractor.device = torch.device('meta')
    first = extractor._here(state)
    assert first is not state and first.dense.device.type == 'meta'
    assert extractor._here(state) is first                 # moved once
    assert len(extractor._moved) == 1
    del state, first
    gc.collect()
    assert len(extractor._moved) == 0                      # gone with the cloud's own state


def test_a_checkpoint_with_integer_weights_is_refused(tmp_path):
    """load_state_dict casts what it copies: weights stored as integers loaded as zeros."""
    net = tiny_net()
    path = save_checkpoint(tmp_path / 'ok.pt', net, net.config, {})
    payload = torch.load(path, weights_only=True)
    name = next(n for n, t in payload['state_dict'].items() if t.is_floating_point())
    payload['state_dict'][name] = payload['state_dict'][name].to(torch.int64)
    torch.save(payload, tmp_path / 'int.pt')
    with pytest.raises(ConfigError, match='not floating point'):
        load_checkpoint(tmp_path / 'int.pt')
    payload['state_dict'][name] = payload['state_dict'][name] > 0   # booleans: 0 and 1
    torch.save(payload, tmp_path / 'bool.pt')
    with pytest.raises(ConfigError, match='not floating point'):
        load_checkpoint(tmp_path / 'bool.pt')
    load_checkpoint(path)   # the saved one loads


def test_shipped_checkpoint_loads_and_matches_its_sha256():
    from cross_pcr_ros.model.extractor import DEFAULT_CHECKPOINT, recorded_sha256

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip('no checkpoint shipped')
    assert recorded_sha256(DEFAULT_CHECKPOINT) == sha256_of(DEFAULT_CHECKPOINT)
    assert DEFAULT_CHECKPOINT.stat().st_size < 30e6
    model, config, extra = load_checkpoint(DEFAULT_CHECKPOINT)
    assert not model.training and extra.get('step', 0) > 0


def test_shipped_checkpoint_registers_camera_views_on_its_own_features():
    # The correlative search uses no features: off, every hypothesis comes from the learned
    # descriptors' matches. Two tuning views given gravity, and a control with the target's
    # descriptors shuffled, which must lose the pose (so the check measures the features).
    from cross_pcr_ros.data.synthetic import make_well_posed_pair
    from cross_pcr_ros.evaluation.metrics import transform_errors
    from cross_pcr_ros.model.extractor import DEFAULT_CHECKPOINT

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip('no checkpoint shipped')
    registrar = Registrar(RegistrarConfig().replace(**{'features.backend': 'learned',
                                                        'search.enabled': False}))
    pairs = [make_well_posed_pair(seed, beams=16) for seed in (1, 2)]

    def register(pair):
        down = pair.T_target_source[:3, :3].T @ np.array([0.0, 0.0, -1.0])
        result = registrar.register(pair.source, pair.target, gravity_source=down)
        return result, transform_errors(result.T_target_source, pair.T_target_source)

    for pair in pairs:
        result, (re, te) = register(pair)
        assert result.accepted and re < 5.0 and te < 0.05, (result.reason, re, te)
    real_pair = registrar._extractor.pair
    rng = np.random.default_rng(0)

    def shuffled(source, target):
        feats = real_pair(source, target)
        return dataclasses.replace(
            feats, target_sparse=feats.target_sparse[rng.permutation(len(feats.target_sparse))],
            target_dense=feats.target_dense[rng.permutation(len(feats.target_dense))])

    registrar._extractor.pair = shuffled
    result, (re, te) = register(pairs[0])
    assert not (result.accepted and re < 5.0 and te < 0.05)


def test_sparse_skip_adds_the_pre_attention_features(tiny_pyr):
    plain = tiny_net(seed=3).eval()
    skip = tiny_net(seed=3, sparse_skip=True).eval()
    skip.load_state_dict(plain.state_dict())  # no extra parameters
    with torch.no_grad():
        src, tgt = plain.encode(tiny_pyr), plain.encode(tiny_pyr)
        a, b = plain.backbone(src.sparse, tgt.sparse, source_embedding=src.embedding,
                              target_embedding=tgt.embedding, source_keys=src.keys,
                              target_keys=tgt.keys)
        expect = F.normalize(skip.output_proj(a + src.sparse), dim=1)
        got = skip.pair(src, tgt)[1]
        torch.testing.assert_close(got, expect)
        assert not torch.allclose(plain.pair(src, tgt)[1], got, atol=1e-3)


def test_init_from_copies_matching_weights(tmp_path):
    from cross_pcr_ros.model.train import init_from

    source = tiny_net(seed=1)
    path = save_checkpoint(tmp_path / 'a.pt', source, source.config, {})
    same = tiny_net(seed=2, sparse_skip=True)
    assert init_from(same, path) == (len(source.state_dict()), 0)
    assert all(torch.equal(x, y) for x, y in zip(same.state_dict().values(),
                                                  source.state_dict().values()))
    wider = tiny_net(seed=2, sparse_dim=8)  # the output projection no longer fits
    copied, fresh = init_from(wider, path)
    assert fresh == 2 and copied == len(wider.state_dict()) - 2
    assert not torch.equal(wider.output_proj.weight[:1], source.output_proj.weight[:1])
    torch.save({'nothing': 1}, tmp_path / 'junk.pt')
    with pytest.raises(ConfigError, match='not a checkpoint'):
        init_from(wider, tmp_path / 'junk.pt')


def test_a_file_that_is_no_checkpoint_is_a_config_error(tmp_path):
    """torch's weights-only unpickler fails in many ways on a damaged file (here KeyError):
    each is one package error, from the library and the CLI alike."""
    from cross_pcr_ros import cli

    bad = tmp_path / 'text.pt'
    bad.write_bytes(b'hello')
    with pytest.raises(ConfigError, match='not a readable checkpoint'):
        load_checkpoint(bad)
    with pytest.raises(ConfigError, match='not a readable checkpoint'):
        LearnedExtractor(FeatureConfig(backend='learned', checkpoint=str(bad)))
    cloud = tmp_path / 'c.npy'
    np.save(cloud, corner(seed=1, size=0.8, n=500))
    assert cli.main(['register', str(cloud), str(cloud), '--set', 'features.backend=learned',
                     '--set', f'features.checkpoint={bad}']) == 2
    with pytest.raises(ConfigError, match='cannot read the checkpoint'):
        sha256_of(tmp_path)   # a folder: open() fails
    # A text file fails in the weights-only unpickler, whose advice to load it with
    # weights_only=False (running any code a pickle holds) is not passed on.
    bad.write_bytes(b'garbage\n')
    with pytest.raises(ConfigError, match='not a readable checkpoint') as caught:
        load_checkpoint(bad)
    assert 'weights_only' not in str(caught.value) and 'arbitrary code' not in str(caught.value)
    # A pickle of another object: its global is named, the advice to allow it is not passed on.
    import argparse
    torch.save({'state_dict': argparse.Namespace(a=1)}, bad)
    with pytest.raises(ConfigError, match='argparse.Namespace') as caught:
        load_checkpoint(bad)
    assert 'trust' not in str(caught.value) and '\x1b' not in str(caught.value)


def test_missing_checkpoint_says_how_to_train(tmp_path):
    with pytest.raises(MissingDependencyError, match='cross-pcr train'):
        LearnedExtractor(FeatureConfig(backend='learned', checkpoint=str(tmp_path / 'no.pt')))


def test_registrar_with_learned_backend_runs_its_network(tiny_checkpoint):
    """The chain runs on the network's features (an untrained one: no accuracy is asked):
    both clouds are encoded and paired by it, and its matches make hypotheses (the
    correlative search, which needs no features, is off)."""
    config = RegistrarConfig().replace(**{'features.backend': 'learned',
                                          'features.checkpoint': str(tiny_checkpoint),
                                          'features.device': 'cpu', 'search.enabled': False})
    registrar = Registrar(config)
    calls = []
    extractor = registrar._extractor
    encode, pair = extractor.encode, extractor.pair
    extractor.encode = lambda cloud: calls.append('encode') or encode(cloud)
    extractor.pair = lambda a, b: calls.append('pair') or pair(a, b)
    target = corner(seed=11, size=0.8, n=3000)
    angle = 0.2
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                    [0, 0, 1]], np.float32)
    source = (target - 0.4) @ rot + np.float32(0.05)
    result = registrar.register(source, target)
    assert calls.count('encode') == 2 and calls.count('pair') == 1
    assert result.num_hypotheses > 0 and result.num_correspondences > 0
    assert np.isfinite(result.T_target_source).all()


def test_a_learned_registrar_refuses_another_map_up(tiny_checkpoint):
    """A learned registrar's prepared maps are levelled with gravity.target_down: replace()
    refuses to change it (the handcrafted one takes it, test_correlative.py)."""
    registrar = Registrar(RegistrarConfig().replace(**{
        'features.backend': 'learned', 'features.checkpoint': str(tiny_checkpoint),
        'features.device': 'cpu'}))
    with pytest.raises(ConfigError, match='gravity.target_down'):
        registrar.replace(**{'gravity.target_down': '+z'})


def test_a_prepared_source_is_levelled_with_the_gravity_of_its_registration(tmp_path, caplog):
    """A gravity-levelled network sees a prepared cloud levelled with the up it was described
    with: a source prepared with another up than the registration's gravity is described
    again (with a warning), and gives the answer of one prepared with the right up; it was
    used as it was, the network seeing it tilted, without a word."""
    net = tiny_net(gravity_aligned=True).eval()
    path = save_checkpoint(tmp_path / 'level.pt', net, net.config, {})
    registrar = Registrar(RegistrarConfig().replace(**{
        'features.backend': 'learned', 'features.checkpoint': str(path),
        'features.device': 'cpu', 'search.enabled': False}))
    target = corner(seed=11, size=0.8, n=3000)
    tilt = align_vectors(np.array([0.0, 0.0, 1.0]), np.array([0.3, -0.5, 0.8]))
    source = ((target - 0.4) @ tilt).astype(np.float32)   # p_source = tilt^T (p - 0.4)
    gravity = tilt.T @ np.array([0.0, 0.0, -1.0])         # down, in the source frame
    wrong = registrar.prepare(source)                     # up='map': +z of the source frame
    right = registrar.prepare(source, up=-gravity)
    assert wrong.described_up != right.described_up
    assert np.abs(wrong.features.dense - right.features.dense).max() > 1e-3
    with caplog.at_level('WARNING', logger='cross_pcr_ros.core.registrar'):
        from_wrong = registrar.register(wrong, target, gravity_source=gravity)
    assert 'described again' in caplog.text
    from_right = registrar.register(right, target, gravity_source=gravity)
    np.testing.assert_array_equal(from_wrong.T_target_source, from_right.T_target_source)
    assert from_wrong.fitness == from_right.fitness
    # Described again once: the next registration of the same cloud takes that copy.
    caplog.clear()
    encoded = []
    encode = registrar._extractor.encode
    registrar._extractor.encode = lambda cloud: encoded.append(1) or encode(cloud)
    with caplog.at_level('WARNING', logger='cross_pcr_ros.core.registrar'):
        again = registrar.register(wrong, target, gravity_source=gravity)
    assert 'described again' not in caplog.text and len(encoded) == 1   # the target alone
    np.testing.assert_array_equal(again.T_target_source, from_right.T_target_source)
    del registrar._extractor.encode
    # The handcrafted descriptors do not depend on the up: nothing is described again.
    fpfh = Registrar(RegistrarConfig().replace(**{'search.enabled': False}))
    prepared = fpfh.prepare(source)
    caplog.clear()
    with caplog.at_level('WARNING', logger='cross_pcr_ros.core.registrar'):
        fpfh.register(prepared, target, gravity_source=gravity)
    assert 'described again' not in caplog.text


def test_a_source_prepared_with_its_gravity_is_not_described_again(tmp_path, caplog):
    """README: a source prepared with up=-gravity_source is levelled as its registration
    needs. The up was compared to the last bit, unnormalised: a raw accelerometer reading
    (9.81 m/s^2), or a unit vector that normalising again moved by a bit (a quarter of random
    unit vectors), was encoded a second time on every frame, with a warning."""
    net = tiny_net(gravity_aligned=True).eval()
    path = save_checkpoint(tmp_path / 'level.pt', net, net.config, {})
    registrar = Registrar(RegistrarConfig().replace(**{
        'features.backend': 'learned', 'features.checkpoint': str(path),
        'features.device': 'cpu', 'search.enabled': False}))
    target = registrar.prepare(corner(seed=11, size=0.8, n=3000))
    rng = np.random.default_rng(2)
    for _ in range(3):
        unit = rng.normal(size=3)
        unit /= np.linalg.norm(unit)
        for gravity in (unit, 9.81 * unit):
            tilt = align_vectors(np.array([0.0, 0.0, -1.0]), gravity)
            source = registrar.prepare(((corner(seed=11, size=0.8, n=3000) - 0.4)
                                        @ tilt).astype(np.float32), up=-gravity)
            encoded = []
            encode = registrar._extractor.encode
            registrar._extractor.encode = lambda cloud: encoded.append(1) or encode(cloud)
            caplog.clear()
            with caplog.at_level('WARNING', logger='cross_pcr_ros.core.registrar'):
                registrar.register(source, target, gravity_source=gravity)
            del registrar._extractor.encode
            assert encoded == [] and 'described again' not in caplog.text
    with pytest.raises(InputError, match='non-zero'):
        registrar.prepare(corner(seed=11, size=0.8, n=3000), up=[0.0, 0.0, 0.0])


def test_the_registrar_says_when_its_caps_exceed_the_checkpoints_training(tmp_path, caplog):
    """A checkpoint records the point caps of its training clouds; a registrar with larger
    ones says so once (the network then attends over more superpoints than it ever saw), one
    within them does not, and a checkpoint without them (an older one) says nothing."""
    from cross_pcr_ros.model.extractor import DEFAULT_CHECKPOINT, SHIPPED_CAPS

    net = tiny_net()
    recorded = save_checkpoint(tmp_path / 'caps.pt', net, net.config,
                               {'caps': {'max_dense_points': 3000, 'max_sparse_points': 64}})
    silent = save_checkpoint(tmp_path / 'old.pt', net, net.config, {})

    def build(path, dense, sparse):
        caplog.clear()
        with caplog.at_level('INFO', logger='cross_pcr_ros.model.extractor'):
            registrar = Registrar(RegistrarConfig().replace(**{
                'features.backend': 'learned', 'features.checkpoint': str(path),
                'features.device': 'cpu', 'pyramid.max_dense_points': dense,
                'pyramid.max_sparse_points': sparse}))
        return registrar, 'trained on clouds of at most 3000 dense and 64 sparse' in caplog.text

    registrar, warned = build(recorded, 8000, 800)
    assert warned and '(3000 and 64 are faster)' in caplog.text
    assert registrar._extractor.training_caps == {'max_dense_points': 3000,
                                                  'max_sparse_points': 64}
    assert not build(recorded, 3000, 64)[1]
    assert build(recorded, 3000, 65)[1]
    registrar, warned = build(silent, 8000, 800)
    assert not warned and 'trained on clouds' not in caplog.text
    assert registrar._extractor.training_caps is None
    # The shipped checkpoint predates the record: its caps are known from its training run.
    if DEFAULT_CHECKPOINT.is_file():
        shipped = LearnedExtractor(FeatureConfig(backend='learned', device='cpu'))
        assert shipped.training_caps == SHIPPED_CAPS == {'max_dense_points': 5000,
                                                         'max_sparse_points': 256}
        # Named through a link (or a relative path), it is the same file with the same caps.
        link = tmp_path / 'shipped.pt'
        link.symlink_to(DEFAULT_CHECKPOINT)
        linked = LearnedExtractor(FeatureConfig(backend='learned', device='cpu',
                                                checkpoint=str(link)))
        assert linked.training_caps == SHIPPED_CAPS
        copy = tmp_path / 'copied.pt'
        copy.write_bytes(DEFAULT_CHECKPOINT.read_bytes())
        copied = LearnedExtractor(FeatureConfig(backend='learned', device='cpu',
                                                checkpoint=str(copy)))
        assert copied.training_caps == SHIPPED_CAPS


def test_the_checkpoint_hash_is_of_the_weights_loaded(tmp_path, monkeypatch):
    """The hash that keys prepared clouds and the weights loaded come from one read of the
    file: replaced between the two (a training run writing last.pt), the extractor still
    holds the weights its hash names."""
    import shutil

    from cross_pcr_ros.model import extractor as extractor_module

    first, second = tiny_net(), tiny_net()
    with torch.no_grad():
        for parameter in second.parameters():
            parameter.add_(0.5)
    path = save_checkpoint(tmp_path / 'last.pt', first, first.config, {})
    other = save_checkpoint(tmp_path / 'other.pt', second, second.config, {})
    expected = sha256_of(path)
    real = extractor_module.read_bytes

    def read_then_replace(where):
        data = real(where)
        shutil.copy(other, path)   # the file changes after it was read
        return data

    monkeypatch.setattr(extractor_module, 'read_bytes', read_then_replace)
    extractor = LearnedExtractor(FeatureConfig(backend='learned', checkpoint=str(path),
                                               device='cpu'))
    assert extractor.checkpoint_sha256 == expected != sha256_of(path)   # the file changed
    loaded = dict(extractor.model.state_dict())
    for name, tensor in first.state_dict().items():
        torch.testing.assert_close(loaded[name], tensor)


def test_a_checkpoint_retrained_in_place_does_not_take_the_old_prepared_clouds(
        tiny_checkpoint, tmp_path):
    """A prepared cloud holds the encoder features of the weights it was prepared with: a
    registrar whose checkpoint path is the same but whose weights are not refuses it."""
    import shutil

    path = tmp_path / 'model.pt'
    shutil.copy(tiny_checkpoint, path)
    config = RegistrarConfig().replace(**{'features.backend': 'learned',
                                          'features.checkpoint': str(path),
                                          'features.device': 'cpu'})
    old = Registrar(config)
    prepared = old.prepare(corner(seed=11, size=0.8, n=3000))
    assert old.can_use(prepared) and Registrar(config).can_use(prepared)
    net = tiny_net()
    with torch.no_grad():
        for parameter in net.parameters():
            parameter.add_(0.01)
    save_checkpoint(path, net, net.config, {'note': 'retrained'})
    retrained = Registrar(config)
    assert not retrained.can_use(prepared)
    with pytest.raises(InputError, match='features.checkpoint_sha256'):
        retrained.register(prepared, prepared)


def test_registrar_runs_the_learned_backend_at_another_voxel(tiny_checkpoint):
    # The checkpoint is trained at 0.05 m; a scene five times larger registered at 0.25 m goes
    # through the network scaled back (features.scale_to_checkpoint), and only with it.
    options = {'features.backend': 'learned', 'features.checkpoint': str(tiny_checkpoint),
               'features.device': 'cpu', 'pyramid.voxel_size': 5 * VOXEL}
    target = corner(seed=11, size=0.8, n=3000) * np.float32(5.0)
    angle = 0.2
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                    [0, 0, 1]], np.float32)
    source = (target - 2.0) @ rot + np.float32(0.25)
    registrar = Registrar(RegistrarConfig().replace(**options))
    result = registrar.register(source, target)
    assert result.T_target_source.shape == (4, 4)
    assert np.isfinite(result.T_target_source).all()
    assert result.num_hypotheses > 0 and result.num_correspondences > 0
    # The network sees the scene at its own scale: the features of the large scene at 0.25 m
    # are those of the scene itself at the checkpoint's 0.05 m, its levels five times larger.
    large = registrar.prepare(target)
    small = Registrar(RegistrarConfig().replace(**{
        k: v for k, v in options.items() if k != 'pyramid.voxel_size'})).prepare(
            target / np.float32(5.0))
    for a, b in zip(large.levels, small.levels):
        np.testing.assert_allclose(a, 5.0 * b, atol=1e-4)
    np.testing.assert_allclose(large.features.dense, small.features.dense, atol=2e-4)
    np.testing.assert_allclose(large.features.sparse, small.features.sparse, atol=2e-4)
    # A registrar whose pyramid the checkpoint cannot take says so when it is built.
    with pytest.raises(ConfigError, match='scale_to_checkpoint'):
        Registrar(RegistrarConfig().replace(**options, **{'features.scale_to_checkpoint': False}))
    with pytest.raises(ConfigError, match='pyramid.num_levels=4 but checkpoint'):
        Registrar(RegistrarConfig().replace(**options, **{'pyramid.num_levels': 4}))


@pytest.mark.skipif(not torch.cuda.is_available(), reason='no CUDA device')
def test_cuda_forward_matches_cpu(tiny_levels):
    net = tiny_net().eval()
    cpu_pyr = net.pyramid(tiny_levels)
    with torch.no_grad():
        expect = net(cpu_pyr, cpu_pyr)
        gpu = net.to('cuda')
        got = gpu(cpu_pyr.to('cuda'), net.pyramid(tiny_levels, 'cuda'))
    for x, y in zip(expect, got):
        assert y.device.type == 'cuda'
        torch.testing.assert_close(y.cpu(), x, atol=1e-4, rtol=1e-4)


def test_farthest_point_sampling_equals_core_reference():
    from cross_pcr_ros.core.pointcloud import farthest_point_sampling as reference
    from cross_pcr_ros.model.pyramid import farthest_point_sampling
    pts = np.random.default_rng(4).uniform(0, 1, (300, 3)).astype(np.float32)
    assert np.array_equal(farthest_point_sampling(pts, 60), reference(pts.astype(np.float64), 60))
    assert np.array_equal(farthest_point_sampling(pts, 400), np.arange(300))


def test_unreadable_checkpoints_are_package_errors(tmp_path, tiny_checkpoint):
    # Truncated, random, empty, or a torch file of another kind: one ConfigError naming the
    # file, never a torch or pickle traceback (the CLI and the node report those as bad input).
    raw = tiny_checkpoint.read_bytes()
    cases = {'truncated.pt': raw[:len(raw) // 2], 'random.pt': bytes(range(256)) * 8,
             'empty.pt': b''}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    torch.save({'format': torch.load(tiny_checkpoint, weights_only=True)['format'],
                'config': 'no'}, tmp_path / 'partial.pt')
    for name in (*cases, 'partial.pt'):
        with pytest.raises(ConfigError, match=name):
            load_checkpoint(tmp_path / name)
    from cross_pcr_ros.model.train import init_from

    with pytest.raises(ConfigError, match='truncated.pt'):
        init_from(tiny_net(), tmp_path / 'truncated.pt')


def test_cpu_with_an_index_and_clouds_prepared_on_another_device(tiny_checkpoint, tiny_levels):
    # 'cpu:0' is the CPU: encoding and pairing agree on it (tensors report 'cpu').
    indexed = LearnedExtractor(FeatureConfig(backend='learned', checkpoint=str(tiny_checkpoint),
                                             device='cpu:0'))
    plain = LearnedExtractor(FeatureConfig(backend='learned', checkpoint=str(tiny_checkpoint),
                                           device='cpu'))
    cloud = FeatureInput(levels=tuple(tiny_levels), normals=np.zeros_like(tiny_levels[0]),
                         voxel_size=VOXEL)
    a, b = indexed.encode(cloud), plain.encode(cloud)
    np.testing.assert_array_equal(indexed.pair(a, a).source_dense, plain.pair(b, b).source_dense)
    # A state on another device is moved to the extractor's, not refused (here the 'meta'
    # device stands in for another one: only its device is looked at before the move).
    from cross_pcr_ros.model.extractor import _on

    assert _on(b.state, torch.device('cpu')) is b.state
    moved = _on(b.state, torch.device('meta'))
    for field in dataclasses.fields(moved):
        before, after = getattr(b.state, field.name), getattr(moved, field.name)
        assert (after is None) == (before is None), field.name
        if after is not None:
            assert after.device.type == 'meta' and after.shape == before.shape, field.name


def test_model_config_values_of_the_wrong_type_are_config_errors():
    for overrides, field in (({'num_levels': 'abc'}, 'num_levels'), ({'widths': 32}, 'widths'),
                             ({'voxel_size': 'abc'}, 'voxel_size'),
                             ({'sparse_skip': 1}, 'sparse_skip'),
                             ({'attention_blocks': ['self', 3]}, 'attention_blocks')):
        with pytest.raises(ConfigError, match=field):
            ModelConfig(**overrides)
    with pytest.raises(ConfigError, match='num_heads must be >= 1'):
        ModelConfig(num_heads=0)
    # A whole number for a real-valued field is that number; lists become tuples.
    config = ModelConfig(voxel_size=1, widths=[8, 16, 32])
    assert config.voxel_size == 1.0 and isinstance(config.voxel_size, float)
    assert config.widths == (8, 16, 32)


def test_an_encoded_cloud_pickles_as_cpu_copies(monkeypatch):
    """A prepared map sent to a worker process carries the network's per-cloud state: its
    tensors go as CPU copies (a CUDA tensor's pickle is restored onto CUDA, which fails where
    there is none or in a forked child)."""
    import pickle

    import torch

    from cross_pcr_ros.model.network import Encoded

    moved = []
    cpu = torch.Tensor.cpu

    def spy(tensor, *args, **kwargs):
        moved.append(tuple(tensor.shape))
        return cpu(tensor, *args, **kwargs)

    state = Encoded(torch.randn(5, 4), torch.randn(3, 8), torch.randn(3, 3),
                    torch.arange(2), None)
    monkeypatch.setattr(torch.Tensor, 'cpu', spy)
    back = pickle.loads(pickle.dumps(state))
    assert moved == [(5, 4), (3, 8), (3, 3), (2,)]
    for a, b in ((state.dense, back.dense), (state.keys, back.keys)):
        assert torch.equal(a, b) and b.device.type == 'cpu'
    assert back.embedding is None
