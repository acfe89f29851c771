"""Training data, losses and the training loop, on tiny clouds and a tiny network.

Samples use a 0.2 m voxel, a 96 x 72 camera and at most 32 superpoints, so each step of the
network takes a fraction of a second on the CPU.
"""

import json
import math
from pathlib import Path
import shutil

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

torch = pytest.importorskip('torch')

from cross_pcr_ros import cli  # noqa: E402
from cross_pcr_ros.core.geometry import relative_motion  # noqa: E402
from cross_pcr_ros.data.io import write_point_cloud  # noqa: E402
from cross_pcr_ros.data.synthetic import make_room  # noqa: E402
from cross_pcr_ros.model import data  # noqa: E402
from cross_pcr_ros.model.checkpoint import load_checkpoint  # noqa: E402
from cross_pcr_ros.model.loss import (build_targets, CrossPCRLoss, dense_circle_loss,  # noqa: E402
                                      overlap_aware_circle_loss, patch_overlap_matrix)
from cross_pcr_ros.model.network import CrossPCRNet, ModelConfig  # noqa: E402
from cross_pcr_ros.model.train import (feature_match_inlier_ratio, level_sample,  # noqa: E402
                                       patch_inlier_ratio, pyramid_tensors)

REPO = Path(__file__).resolve().parents[1]
SHARED_3DMATCH = REPO.parent / 'shared' / 'data' / '3dmatch'

TINY_DATA = {'voxel_size': 0.2, 'max_dense_points': 2000, 'max_sparse_points': 32,
             'camera_width': 96, 'camera_height': 72, 'camera_fx': 78.75,
             'source_voxel_size': 0.1, 'target_crop_margin': 0.2}
TINY_MODEL = {'voxel_size': 0.2, 'widths': [8, 16, 32], 'dense_dim': 16, 'd_model': 16,
              'num_heads': 2, 'd_ffn': 16, 'attention_blocks': ['self', 'cross'],
              'sparse_dim': 16, 'norm_groups': 2, 'kernel_size': 5,
              'neighbor_limits': [12, 12, 12]}


@pytest.fixture(autouse=True, scope='module')
def _one_thread():
    # Tiny tensors: a second intra-op thread only adds synchronisation (10x slower on a busy
    # 2-core machine).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _tiny(kind: str = 'mixed') -> data.DataConfig:
    return data.DataConfig().replace(kind=kind, **TINY_DATA)


def _rigid(euler_deg, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', euler_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def _map(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


# -- data -----------------------------------------------------------------------------------------
def test_splits_never_overlap_the_benchmark_test_seeds():
    spans = [set(r) for r in data.SPLITS.values()]
    assert all(not (a & b) for i, a in enumerate(spans) for b in spans[i + 1:])
    assert data.SPLITS['test'] == range(1000, 1100)
    assert not data.split_overlap(data.SPLITS['train'], 'test')
    assert not data.split_overlap(data.SPLITS['val'], 'test')
    assert data.split_overlap([5, 1000, 1099, 1100], 'test') == [1000, 1099]
    assert data.parse_seeds('10000:10003') == range(10000, 10003)
    assert data.parse_seeds('val') == data.SPLITS['val']


@pytest.mark.parametrize('kind', ['camera_camera', 'lidar_lidar'])
def test_dataset_is_deterministic_by_seed(kind):
    a = data.SyntheticPairDataset([10000, 10001], _tiny(kind))
    b = data.SyntheticPairDataset([10001, 10000], _tiny(kind))
    first, again, other = a[0], b[1], a[1]
    assert first.meta == again.meta
    np.testing.assert_array_equal(first.T_target_source, again.T_target_source)
    for x, y in zip(first.source_levels + first.target_levels,
                    again.source_levels + again.target_levels):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(first.T_target_source, other.T_target_source)


def test_kinds_follow_the_mixture_and_the_seed():
    config = _tiny('mixed')
    kinds = [data.synthetic_kind(s, config) for s in range(10000, 10200)]
    assert kinds == [data.synthetic_kind(s, config) for s in range(10000, 10200)]
    share = {k: kinds.count(k) / len(kinds) for k in data.KINDS}
    assert 0.25 < share['camera_lidar'] < 0.55 and min(share.values()) > 0.05
    assert {data.synthetic_kind(s, _tiny('lidar')) for s in range(10000, 10020)} == {
        'camera_lidar'}


@pytest.mark.parametrize('kind', data.KINDS)
def test_ground_truth_maps_the_source_onto_the_target(kind):
    sample = data.SyntheticPairDataset([10000], _tiny(kind))[0]
    assert sample.meta['kind'] == kind and sample.meta['rotation_deg'] > 1.0
    assert sample.same_source == (kind in ('camera_camera', 'lidar_lidar'))
    assert len(sample.source_levels) == len(sample.target_levels) == 3
    assert len(sample.source_levels[-1]) <= 32
    T = sample.T_target_source
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    mapped = _map(T, sample.source_levels[0])
    dist, _ = cKDTree(sample.target_levels[0]).query(mapped)
    assert np.mean(dist < 0.2) > 0.5, np.median(dist)
    # The rotation augmentation is folded into the ground truth: it differs from the clean
    # sample's by exactly the drawn rotation, and where that rotation is large the clean
    # ground truth no longer fits the rotated source (a few degrees can still fit half of it).
    clean = data.SyntheticPairDataset([10000], _tiny(kind), augment=False)[0]
    rot, _ = relative_motion(sample.T_target_source, clean.T_target_source)
    assert float(rot) == pytest.approx(sample.meta['rotation_deg'], abs=1e-3)
    if sample.meta['rotation_deg'] > 20.0:
        wrong, _ = cKDTree(sample.target_levels[0]).query(_map(clean.T_target_source,
                                                                sample.source_levels[0]))
        assert np.mean(wrong < 0.2) < np.mean(dist < 0.2) - 0.2
    if kind in ('camera_lidar', 'camera_sfm'):
        # The target frame is the world: the mapped view lies on the room's surfaces.
        on_surface = make_room(10000).distance(mapped)
        assert np.median(on_surface) < 0.06


@pytest.mark.parametrize('kind', data.KINDS)
def test_levelled_sample_keeps_the_ground_truth_and_leaves_only_yaw(kind):
    sample = data.SyntheticPairDataset([10000], _tiny(kind))[0]
    flat = level_sample(sample)
    assert flat.meta['levelled'] and flat.meta['up_source'] == [0.0, 0.0, 1.0]
    R = flat.T_target_source[:3, :3]
    # Gravity is +z in both levelled clouds: the ground truth turns about z only.
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    # The levelled source mapped by the levelled ground truth lands where the original did,
    # up to the target's own levelling, which is rigid: distances to the target agree.
    before, _ = cKDTree(sample.target_levels[0]).query(_map(sample.T_target_source,
                                                             sample.source_levels[0]))
    after, _ = cKDTree(flat.target_levels[0]).query(_map(flat.T_target_source,
                                                          flat.source_levels[0]))
    np.testing.assert_allclose(after, before, atol=1e-4)
    for a, b in zip(sample.source_levels + sample.target_levels,
                    flat.source_levels + flat.target_levels):
        assert a.shape == b.shape and b.dtype == np.float32
    # Without an up direction nothing can be levelled.
    bare = data.TrainingSample(sample.source_levels, sample.target_levels,
                               sample.T_target_source, {'name': 'bare'})
    assert level_sample(bare) is bare


def test_sample_round_trips_through_npz(tmp_path):
    sample = data.SyntheticPairDataset([10003], _tiny('camera_camera'))[0]
    path = sample.save(tmp_path / 'cache' / f'{sample.name}.npz')
    loaded = data.TrainingSample.load(path)
    assert loaded.meta['format'] == data.SAMPLE_FORMAT and loaded.name == sample.name
    np.testing.assert_array_equal(loaded.T_target_source, sample.T_target_source)
    for x, y in zip(loaded.source_levels + loaded.target_levels,
                    sample.source_levels + sample.target_levels):
        np.testing.assert_array_equal(x, y)
    cached = data.open_dataset(tmp_path / 'cache')
    assert isinstance(cached, data.CachedPairDataset) and len(cached) == 1
    assert data.sample_seeds(cached) == [10003]


def test_real_layouts_load_with_their_ground_truth(tmp_path):
    rng = np.random.default_rng(0)
    world = np.concatenate([np.c_[rng.uniform(0, 3, (3000, 2)), np.zeros(3000)],
                            np.c_[rng.uniform(0, 3, 3000), np.zeros(3000),
                                  rng.uniform(0, 2, 3000)],
                            np.c_[np.zeros(3000), rng.uniform(0, 3, 3000),
                                  rng.uniform(0, 2, 3000)]]).astype(np.float32)
    T_w_a, T_w_b = _rigid((5, 10, 20), (0.3, 0.1, 0.2)), _rigid((-10, 0, 70), (1, -0.5, 0))
    cloud_a = _map(np.linalg.inv(T_w_a), world).astype(np.float32)
    cloud_b = _map(np.linalg.inv(T_w_b), world).astype(np.float32)
    T_a_b = np.linalg.inv(T_w_a) @ T_w_b  # maps b into a
    # 3DMatch: "i j n" then T mapping fragment j into fragment i.
    scene = tmp_path / '3dmatch' / 'scene-a'
    scene.mkdir(parents=True)
    write_point_cloud(scene / 'cloud_bin_0.ply', cloud_a)
    write_point_cloud(scene / 'cloud_bin_1.ply', cloud_b)
    rows = '\n'.join(' '.join(f'{v:.12f}' for v in r) for r in T_a_b)
    (scene / 'gt.log').write_text(f'0\t1\t2\n{rows}\n0\t5\t2\n{rows}\n')
    pairs = data.threedmatch_pairs(tmp_path / '3dmatch')
    assert [p.name for p in pairs] == ['3dmatch_scene-a_1_0']  # fragment 5 is missing
    assert pairs[0].source.name == 'cloud_bin_1.ply'
    # 3DCSR: T_gt maps the lidar cloud into the kinect frame; the kinect cloud is the source.
    folder = tmp_path / '3dcsr' / 'kinect_lidar' / 'scene1' / 'pair1'
    folder.mkdir(parents=True)
    write_point_cloud(folder / 'kinect.ply', cloud_a)
    write_point_cloud(folder / 'lidar.ply', cloud_b)
    np.savetxt(folder / 'T_gt.txt', T_a_b)
    csr = data.threedcsr_pairs(tmp_path / '3dcsr')
    assert [p.name for p in csr] == ['3dcsr_kinect_lidar_scene1_pair1']
    np.testing.assert_allclose(csr[0].T_target_source, np.linalg.inv(T_a_b), atol=1e-9)
    config = data.DataConfig(voxel_size=0.1, source_voxel_size=0.05)
    for root in ('3dmatch', '3dcsr'):
        dataset = data.open_dataset(tmp_path / root, config, augment=True, seed=3)
        assert isinstance(dataset, data.RealPairDataset)
        sample = dataset[0]
        assert sample.meta['overlap'] > 0.9, sample
        assert sample.same_source == (root == '3dmatch')


@pytest.mark.skipif(not (SHARED_3DMATCH / 'redkitchen_21_34').exists(),
                    reason='shared 3DMatch data not available')
def test_gt_log_convention_matches_the_shared_pair():
    log = SHARED_3DMATCH / 'benchmarks' / '3DLoMatch' / '7-scenes-redkitchen' / 'gt.log'
    blocks = {(i, j): T for i, j, T in data.read_gt_log(log)}
    expected = np.loadtxt(SHARED_3DMATCH / 'redkitchen_21_34' / 'T_21_34.txt')
    np.testing.assert_allclose(blocks[(21, 34)], expected, atol=1e-6)


# -- loss -----------------------------------------------------------------------------------------
def test_patch_overlap_matrix_on_known_patches():
    grid = np.stack(np.meshgrid(np.arange(4), np.arange(4), [0.0]), -1).reshape(-1, 3) * 0.1
    src = np.concatenate([grid, grid + [5.0, 0, 0]])  # patch 0 and patch 1
    src_node = np.repeat([0, 1], len(grid))
    tgt = np.concatenate([grid[:8], grid + [10.0, 0, 0]])  # half of patch 0, then far away
    tgt_node = np.repeat([0, 1], [8, len(grid)])
    overlap = patch_overlap_matrix(src, src_node, 2, tgt, tgt_node, 2, radius=0.01)
    # source side 8/16 of patch 0 is covered, target side 8/8: mean 0.75.
    np.testing.assert_allclose(overlap, [[0.75, 0.0], [0.0, 0.0]], atol=1e-6)


def test_perfect_features_give_zero_loss_and_random_ones_do_not():
    n = 12
    overlap = torch.eye(n) * 0.8
    perfect = torch.eye(n, 16)
    assert float(overlap_aware_circle_loss(perfect, perfect, overlap)) == pytest.approx(0.0,
                                                                                       abs=1e-6)
    gen = torch.Generator().manual_seed(0)
    random = torch.nn.functional.normalize(torch.randn(n, 16, generator=gen), dim=1)
    assert float(overlap_aware_circle_loss(random, random.flip(0), overlap)) > 0.5
    # Dense: a 0.3 m grid matched to itself, one-hot features per point.
    grid = torch.tensor(np.stack(np.meshgrid(np.arange(4), np.arange(4), [0.0]), -1)
                        .reshape(-1, 3) * 0.3, dtype=torch.float32)
    feats = torch.eye(len(grid))
    corr = torch.arange(len(grid))[:, None].repeat(1, 2)
    kw = dict(positive_radius=0.05, safe_radius=0.1)
    assert float(dense_circle_loss(feats, feats, grid, grid, corr, **kw)) == pytest.approx(
        0.0, abs=1e-6)
    assert float(dense_circle_loss(feats, feats.roll(1, 0), grid, grid, corr, **kw)) > 0.5


def test_loss_is_finite_without_positives():
    feats = torch.nn.functional.normalize(torch.randn(10, 8), dim=1).requires_grad_()
    no_overlap = torch.zeros(10, 10)
    loss = overlap_aware_circle_loss(feats, feats, no_overlap)
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.isfinite(feats.grad).all()
    empty = torch.zeros((0, 2), dtype=torch.long)
    points = torch.rand(10, 3)
    loss = dense_circle_loss(feats, feats, points, points, empty, positive_radius=0.05,
                             safe_radius=0.1)
    assert float(loss.detach()) == 0.0
    # Clouds 100 m apart: the targets hold no positive at all, yet the loss runs.
    sample = data.SyntheticPairDataset([10003], _tiny('camera_camera'))[0]
    T = sample.T_target_source.copy()
    T[:3, 3] += 100.0
    targets = build_targets(sample.source_levels, sample.target_levels, T, voxel_size=0.2)
    assert targets.patch_overlap.max() == 0 and len(targets.dense_correspondences) == 0
    model = CrossPCRNet(ModelConfig.from_dict({**ModelConfig().to_dict(), **TINY_MODEL}))
    out = model(pyramid_tensors(sample.source_levels, model.config),
                pyramid_tensors(sample.target_levels, model.config))
    terms = CrossPCRLoss()(out, targets.to_torch('cpu'))
    terms.total.backward()
    assert math.isfinite(float(terms.total.detach()))


def test_overfitting_one_pair_lowers_the_loss():
    torch.manual_seed(0)
    sample = data.SyntheticPairDataset([10003], _tiny('camera_camera'), augment=False)[0]
    model = CrossPCRNet(ModelConfig.from_dict({**ModelConfig().to_dict(), **TINY_MODEL}))
    src = pyramid_tensors(sample.source_levels, model.config)
    tgt = pyramid_tensors(sample.target_levels, model.config)
    targets = build_targets(sample.source_levels, sample.target_levels,
                            sample.T_target_source, voxel_size=0.2).to_torch('cpu')
    criterion = CrossPCRLoss()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        terms = criterion(model(src, tgt), targets, torch.Generator().manual_seed(1))
        optimizer.zero_grad()
        terms.total.backward()
        optimizer.step()
        losses.append(float(terms.total.detach()))
    assert np.mean(losses[-3:]) < 0.6 * losses[0], losses


def test_patch_inlier_ratio_counts_overlapping_superpoint_matches():
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(40, 8))
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    overlap = np.zeros((40, 40), np.float32)
    overlap[np.arange(40), np.arange(40)] = 0.5
    assert patch_inlier_ratio(feats, feats, overlap, top_k=10) == 1.0
    # Matches that land on the wrong patch count as outliers.
    assert patch_inlier_ratio(feats, feats[::-1], overlap, top_k=40) == 0.0
    overlap[np.arange(40), np.arange(40)[::-1]] = 0.2
    assert patch_inlier_ratio(feats, feats[::-1], overlap, top_k=40) == 1.0
    assert patch_inlier_ratio(feats[:0], feats, overlap[:0]) == 0.0


def test_feature_match_inlier_ratio_scores_matches_under_the_ground_truth():
    rng = np.random.default_rng(1)
    target = rng.uniform(0, 3, (200, 3))
    T = _rigid((30, -10, 80), (1.0, 2.0, -0.5))
    source = _map(np.linalg.inv(T), target)  # source[k] is target[k] seen from the source
    feats = rng.normal(size=(200, 32))
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    assert feature_match_inlier_ratio(feats, feats, source, target, T, top_k=50) == 1.0
    shuffled = feats[rng.permutation(200)]
    assert feature_match_inlier_ratio(feats, shuffled, source, target, T, top_k=50) < 0.2
    assert feature_match_inlier_ratio(feats, feats, source, target, np.eye(4)) < 0.2


# -- training loop --------------------------------------------------------------------------------
def _sets(flag: str, values: dict) -> list[str]:
    return [a for k, v in values.items() for a in (flag, f'{k}={json.dumps(v)}')]


class _Stop(Exception):
    pass


@pytest.mark.parametrize('stop_in', ['validate', '_write_curve'])
def test_a_run_stopped_in_a_validation_validates_on_resume(tmp_path, monkeypatch, stop_in):
    """A run stopped in the validation of its checkpoint (or just after logging it) resumes
    by running that validation, logged once; it used to go on without it."""
    from cross_pcr_ros.model import train as train_module

    cache = tmp_path / 'cache'
    assert cli.main(['synth', '--out', str(cache), '--seeds', '10003:10005', '--kind', 'same',
                     *_sets('--set', TINY_DATA)]) == 0
    run = tmp_path / 'run'
    common = ['train', '--data', str(cache), '--val-data', str(cache), '--out', str(run),
              '--val-pairs', '1', '--rr-pairs', '0', '--seed', '7', '--max-steps', '2',
              '--val-every', '2']
    real = getattr(train_module, stop_in)

    def stopped(*args, **kwargs):
        real(*args, **kwargs)
        raise _Stop

    monkeypatch.setattr(train_module, stop_in, stopped)
    with pytest.raises(_Stop):
        cli.main([*common, *_sets('--model', TINY_MODEL)])
    state = torch.load(run / 'checkpoints' / 'state.pt', weights_only=True)
    assert state['step'] == 2 and state['validating'] and state['history'] == []
    monkeypatch.setattr(train_module, stop_in, real)
    assert cli.main([*common, '--resume']) == 0
    records = [json.loads(line) for line in (run / 'metrics.jsonl').read_text().splitlines()]
    assert [r['step'] for r in records if r['type'] == 'val'] == [2]
    state = torch.load(run / 'checkpoints' / 'state.pt', weights_only=True)
    assert not state['validating'] and [v['step'] for v in state['history']] == [2]
    _, _, extra = load_checkpoint(run / 'checkpoints' / 'best.pt')
    assert extra['step'] == 2 and extra['val']['step'] == 2
    assert json.loads((run / 'summary.json').read_text())['last_val']['step'] == 2


def test_train_writes_a_run_folder_and_resumes(tmp_path, capsys):
    cache = tmp_path / 'cache'
    assert cli.main(['synth', '--out', str(cache), '--seeds', '10003:10005', '--kind', 'same',
                     *_sets('--set', TINY_DATA)]) == 0
    assert sorted(p.name for p in cache.glob('*.npz')) == ['synth_010003.npz',
                                                           'synth_010004.npz']
    run = tmp_path / 'run'
    common = ['train', '--data', str(cache), '--val-data', str(cache), '--out', str(run),
              '--val-pairs', '1', '--rr-pairs', '0', '--seed', '7']
    assert cli.main([*common, '--max-steps', '3', *_sets('--model', TINY_MODEL)]) == 0
    for name in ('config.json', 'run.json', 'metrics.jsonl', 'val_curve.csv', 'summary.json',
                 'checkpoints/last.pt', 'checkpoints/best.pt', 'checkpoints/state.pt'):
        assert (run / name).is_file(), name
    config = json.loads((run / 'config.json').read_text())
    assert config['model']['widths'] == [8, 16, 32] and config['train']['seed'] == 7
    invocation = json.loads((run / 'run.json').read_text())['invocations'][0]
    assert {'command', 'versions', 'device', 'data_seed'} <= set(invocation)
    assert invocation['data_seed'] == 7
    assert invocation['sample_seeds'] == {'train': [10003, 10004], 'val': [10003, 10004]}
    assert set(invocation['versions']) >= {'torch', 'numpy', 'python'}
    records = [json.loads(line) for line in (run / 'metrics.jsonl').read_text().splitlines()]
    assert [r['step'] for r in records if r['type'] == 'train'] == [1, 3]
    assert any(r['type'] == 'val' and math.isfinite(r['loss']) for r in records)
    _, model_config, extra = load_checkpoint(run / 'checkpoints' / 'last.pt')
    assert extra['step'] == 3 and model_config.dense_dim == 16
    # The caps of the clouds it learned on, for the registrar to warn of larger ones.
    assert extra['caps'] == {'max_dense_points': TINY_DATA['max_dense_points'],
                             'max_sparse_points': TINY_DATA['max_sparse_points']}
    state_at_3 = (run / 'checkpoints' / 'state.pt').read_bytes()
    # A second run into the same folder needs --resume; resuming continues the step count.
    assert cli.main([*common, '--max-steps', '4']) == 2
    assert 'already holds a run' in capsys.readouterr().err
    # A run stopped after logging step 4 but before its checkpoint (and mid-write): the
    # resumed run logs step 4 again, and only its own record stays.
    with open(run / 'metrics.jsonl', 'a') as f:
        f.write(json.dumps({'type': 'train', 'step': 4, 'loss': -1.0}) + '\n{"type": "tr')
    assert cli.main([*common, '--max-steps', '4', '--resume']) == 0
    summary = json.loads((run / 'summary.json').read_text())
    assert summary['steps'] == 4
    records = [json.loads(line) for line in (run / 'metrics.jsonl').read_text().splitlines()]
    assert [r['step'] for r in records if r['type'] == 'train'] == [1, 3, 4]
    assert all(r['loss'] != -1.0 for r in records)
    assert len(json.loads((run / 'run.json').read_text())['invocations']) == 2
    _, _, extra = load_checkpoint(run / 'checkpoints' / 'last.pt')
    assert extra['step'] == 4
    # The optimiser's state of that same step was written with the weights.
    assert torch.load(run / 'checkpoints' / 'state.pt', weights_only=True)['step'] == 4
    # Settings the optimiser's state or the data order carry cannot change on a resume: the
    # run used to go on with the old learning rate while its files recorded the new one.
    assert cli.main([*common, '--max-steps', '5', '--resume', '--lr', '0.05']) == 2
    assert 'started with lr 0.0001 (now 0.05)' in capsys.readouterr().err
    # Nor the loss: a resume without the run's --loss settings went on with the defaults.
    assert cli.main([*common, '--max-steps', '5', '--resume', '--loss', 'log_scale=16']) == 2
    assert '--loss log_scale=24.0 (now 16.0)' in capsys.readouterr().err
    assert cli.main([*[a if a != '7' else '8' for a in common], '--max-steps', '5',
                     '--resume']) == 2
    assert 'seed 7 (now 8)' in capsys.readouterr().err
    assert json.loads((run / 'summary.json').read_text())['steps'] == 4
    # A fine-tuning run given --model resumes from its own last checkpoint when the --init
    # file has moved since (it was read before the resume was known, and refused).
    init = tmp_path / 'init.pt'
    shutil.copy(run / 'checkpoints' / 'last.pt', init)
    tune = ['train', '--data', str(cache), '--out', str(tmp_path / 'refit'), '--val-pairs', '1',
            '--rr-pairs', '0', '--seed', '7', '--init', str(init), '--model', 'dense_dim=16']
    assert cli.main([*tune, '--max-steps', '1']) == 0
    init.unlink()
    assert cli.main([*tune, '--max-steps', '2', '--resume']) == 0
    assert json.loads((tmp_path / 'refit' / 'summary.json').read_text())['steps'] == 2
    # A state without the optimiser's (damaged, or of another program) is one clear error.
    damaged = tmp_path / 'damaged'
    shutil.copytree(run, damaged)
    state = torch.load(damaged / 'checkpoints' / 'state.pt', weights_only=True)
    del state['optimizer']
    torch.save(state, damaged / 'checkpoints' / 'state.pt')
    assert cli.main([*[a if a != str(run) else str(damaged) for a in common], '--max-steps', '5',
                     '--resume']) == 2
    err = capsys.readouterr().err
    assert 'not a training state this run can resume from' in err and 'Traceback' not in err
    # A run stopped between writing last.pt (step 4) and state.pt (still step 3) resumes from
    # the state's step with the state's weights, and makes the same step 4 to the bit (it
    # used to be refused).
    behind = tmp_path / 'behind'
    shutil.copytree(run, behind)
    (behind / 'checkpoints' / 'state.pt').write_bytes(state_at_3)
    assert cli.main([*[a if a != str(run) else str(behind) for a in common], '--max-steps', '4',
                     '--resume']) == 0
    assert 'resuming from step 3' in capsys.readouterr().err
    again, _, extra = load_checkpoint(behind / 'checkpoints' / 'last.pt')
    assert extra['step'] == 4
    # ... as a run that never stopped makes it.
    straight = tmp_path / 'straight'
    assert cli.main([*[a if a != str(run) else str(straight) for a in common], '--max-steps',
                     '4', *_sets('--model', TINY_MODEL)]) == 0
    first, _, _ = load_checkpoint(straight / 'checkpoints' / 'last.pt')
    for key, value in first.state_dict().items():
        assert torch.equal(value, again.state_dict()[key]), key
    # Weights without their optimiser state cannot be resumed (and are not overwritten), nor
    # weights and a state of different steps when the state holds no weights (an older run's).
    stale = tmp_path / 'stale'
    shutil.copytree(run, stale)
    state = torch.load(stale / 'checkpoints' / 'state.pt', weights_only=True)
    del state['model']
    torch.save({**state, 'step': 3}, stale / 'checkpoints' / 'state.pt')
    stale_common = [a if a != str(run) else str(stale) for a in common]
    assert cli.main([*stale_common, '--max-steps', '5', '--resume']) == 2
    assert 'last.pt is from step 4 and state.pt from step 3' in capsys.readouterr().err
    (stale / 'checkpoints' / 'state.pt').unlink()
    weights = (stale / 'checkpoints' / 'last.pt').read_bytes()
    assert cli.main([*stale_common, '--max-steps', '5', '--resume']) == 2
    assert 'no state.pt: it cannot be resumed' in capsys.readouterr().err
    assert (stale / 'checkpoints' / 'last.pt').read_bytes() == weights
    # A new run started from those weights, levelled, with yaw-only augmentation.
    tuned = tmp_path / 'tuned'
    assert cli.main(['train', '--data', str(cache), '--out', str(tuned), '--max-steps', '1',
                     '--rotation', 'yaw', '--max-rotation', '90', '--lr-decay', '0.9',
                     '--init', str(run / 'checkpoints' / 'last.pt'),
                     *_sets('--model', {**TINY_MODEL, 'gravity_aligned': True,
                                        'sparse_skip': True})]) == 0
    config = json.loads((tuned / 'config.json').read_text())
    assert config['train']['rotation'] == 'yaw' and config['train']['max_rotation_deg'] == 90
    assert config['train']['lr_decay'] == 0.9 and config['train']['init'].endswith('last.pt')
    assert config['model']['gravity_aligned'] and config['model']['sparse_skip']
    # Fine-tuning that run again: without --model flags its model as it is (the defaults'
    # model used to take its place), with one the rest of it kept.
    again, changed = tmp_path / 'again', tmp_path / 'changed'
    start = ['--init', str(tuned / 'checkpoints' / 'last.pt'), '--max-steps', '1']
    assert cli.main(['train', '--data', str(cache), '--out', str(again), *start]) == 0
    assert json.loads((again / 'config.json').read_text())['model'] == config['model']
    assert cli.main(['train', '--data', str(cache), '--out', str(changed), *start,
                     '--model', 'sparse_skip=false']) == 0
    assert json.loads((changed / 'config.json').read_text())['model'] == {
        **config['model'], 'sparse_skip': False}


def _train_run(cache: Path, out: Path, seed: int, steps: int = 3) -> tuple[list[float], dict]:
    assert cli.main(['train', '--data', str(cache), '--out', str(out), '--max-steps', str(steps),
                     '--seed', str(seed), '--threads', '1', '--device', 'cpu',
                     *_sets('--model', TINY_MODEL)]) == 0
    # --threads held the pool for the command only: the process's setting is back.
    from cross_pcr_ros.core import parallel
    assert parallel.thread_override() is None
    records = [json.loads(line) for line in (out / 'metrics.jsonl').read_text().splitlines()]
    model, _, _ = load_checkpoint(out / 'checkpoints' / 'last.pt')
    return [r['loss'] for r in records if r['type'] == 'train'], model.state_dict()


def test_training_is_deterministic_on_the_cpu_under_a_fixed_seed(tmp_path):
    cache = tmp_path / 'cache'
    assert cli.main(['synth', '--out', str(cache), '--seeds', '10003:10005', '--kind', 'same',
                     *_sets('--set', TINY_DATA)]) == 0
    losses_a, weights_a = _train_run(cache, tmp_path / 'a', seed=3)
    losses_b, weights_b = _train_run(cache, tmp_path / 'b', seed=3)
    assert len(losses_a) == 2 and all(math.isfinite(v) for v in losses_a)
    assert losses_a == losses_b
    assert weights_a.keys() == weights_b.keys()
    assert all(torch.equal(weights_a[k], weights_b[k]) for k in weights_a)
    # Another seed draws other initial weights, rotations and anchors.
    losses_c, weights_c = _train_run(cache, tmp_path / 'c', seed=4)
    assert losses_c != losses_a
    assert not all(torch.equal(weights_a[k], weights_c[k]) for k in weights_a)


def test_train_runs_under_torchrun_with_two_cpu_ranks(tmp_path):
    import os
    import subprocess
    import sys

    cache = tmp_path / 'cache'
    assert cli.main(['synth', '--out', str(cache), '--seeds', '10003:10007', '--kind', 'same',
                     *_sets('--set', TINY_DATA)]) == 0
    run = tmp_path / 'ddp'
    env = {**os.environ, 'OMP_NUM_THREADS': '1',
           'PYTHONPATH': os.pathsep.join(filter(None, [str(REPO),
                                                       os.environ.get('PYTHONPATH')]))}
    for key in ('WORLD_SIZE', 'RANK', 'LOCAL_RANK', 'MASTER_ADDR', 'MASTER_PORT'):
        env.pop(key, None)
    done = subprocess.run(
        [sys.executable, '-m', 'torch.distributed.run', '--standalone', '--nproc_per_node', '2',
         '-m', 'cross_pcr_ros.cli', 'train', '--data', str(cache), '--val-data', str(cache),
         '--out', str(run), '--epochs', '1', '--val-pairs', '1', '--rr-pairs', '0',
         '--threads', '1', '--device', 'cpu', *_sets('--model', TINY_MODEL)],
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    invocation = json.loads((run / 'run.json').read_text())['invocations'][0]
    assert invocation['world_size'] == 2
    # Four samples shared by two ranks: one epoch is two steps of each rank.
    summary = json.loads((run / 'summary.json').read_text())
    assert summary['steps'] == 2
    records = [json.loads(line) for line in (run / 'metrics.jsonl').read_text().splitlines()]
    assert [r['step'] for r in records if r['type'] == 'train'] == [1, 2]
    assert any(r['type'] == 'val' and math.isfinite(r['loss']) for r in records)
    model, _, extra = load_checkpoint(run / 'checkpoints' / 'last.pt')
    assert extra['step'] == 2
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_each_rank_starts_cuda_on_its_own_gpu(monkeypatch):
    """Resolving auto or cuda starts CUDA on the current device: it was GPU 0 for every rank
    (made current only afterwards), so every rank held a context on GPU 0."""
    import torch.distributed as dist

    from cross_pcr_ros.model import train

    current, started = [0], []
    monkeypatch.setattr(torch.cuda, 'is_available', lambda: True)
    monkeypatch.setattr(torch.cuda, 'device_count', lambda: 4)
    monkeypatch.setattr(torch.cuda, 'current_device', lambda: current[0])
    monkeypatch.setattr(torch.cuda, 'set_device',
                        lambda d: current.__setitem__(0, torch.device('cuda', d).index
                                                      if isinstance(d, int) else d.index))

    def resolve(text):
        started.append(current[0])   # where the probe would start CUDA
        return torch.device('cpu') if text == 'cpu' else torch.device('cuda', current[0])

    monkeypatch.setattr(train, 'resolve_device', resolve)
    monkeypatch.setattr(dist, 'is_initialized', lambda: True)
    for key, value in (('WORLD_SIZE', '4'), ('RANK', '2'), ('LOCAL_RANK', '2')):
        monkeypatch.setenv(key, value)
    for text in ('auto', 'cuda'):
        current[0] = 0
        started.clear()
        ranks, device = train._init_distributed(text)
        assert started == [2] and device == torch.device('cuda', 2) and ranks.local_rank == 2
    current[0] = 0
    started.clear()
    _, device = train._init_distributed('cpu')
    assert device == torch.device('cpu') and current[0] == 0   # no GPU touched
    # An explicit cuda:N is each rank's own GPU too: resolving it would start GPU N from every
    # rank.
    current[0] = 0
    started.clear()
    asked = []
    monkeypatch.setattr(train, 'resolve_device', lambda text: asked.append(text) or resolve(text))
    _, device = train._init_distributed('cuda:0')
    assert asked == ['cuda'] and device == torch.device('cuda', 2)


@pytest.mark.parametrize('setting, match', [
    ('camera_width=abc', 'data.camera_width must be an int'),
    ('camera_width=-5', 'data.camera_width must be > 0'),
    ('camera_width=0', 'data.camera_width must be > 0'),
    ('camera_width=64.0', 'data.camera_width must be an int'),
    ('noise_sigma=-0.1', 'data.noise_sigma must be >= 0'),
    ('noise_sigma=nan', 'data.noise_sigma must be finite'),
    ('kind_weights=[1, a, 1, 1]', 'data.kind_weights must be a number'),
])
def test_synth_refuses_bad_data_settings_in_one_line(tmp_path, capsys, setting, match):
    """They used to end in a traceback (text for a number, a negative width inside the
    simulation) or to write no sample and exit 0 (a zero width)."""
    code = cli.main(['synth', '--out', str(tmp_path / 'out'), '--seeds', '10003', '--set',
                     setting])
    err = capsys.readouterr().err
    assert code == 2 and 'Traceback' not in err and match in err.strip().splitlines()[-1], err
    assert not (tmp_path / 'out').exists()


def test_data_settings_refuse_an_int_too_large_for_a_float():
    """It raised a bare OverflowError."""
    from cross_pcr_ros.core.errors import ConfigError
    from cross_pcr_ros.model.data import DataConfig

    for key in ('camera_width', 'noise_sigma'):
        with pytest.raises(ConfigError, match=f'data.{key} must be finite'):
            DataConfig().replace(**{key: 10 ** 400})


def test_synth_refuses_a_file_for_its_folder(tmp_path, capsys):
    file = tmp_path / 'cloud.ply'
    file.write_text('x')
    assert cli.main(['synth', '--out', str(file), '--seeds', '10003']) == 2
    assert 'is a file, not a folder' in capsys.readouterr().err
    assert file.read_text() == 'x'


def test_synth_refuses_a_damaged_log_in_one_line(tmp_path, capsys):
    """A synth.json cut short (an interrupted write) or of another shape is named in a clear
    error, not a traceback; the log is written whole through a file beside it."""
    cache = tmp_path / 'cache'
    argv = ['synth', '--out', str(cache), '--seeds', '10003:10004', '--kind', 'same',
            *_sets('--set', TINY_DATA)]
    assert cli.main(argv) == 0
    assert json.loads((cache / 'synth.json').read_text())['invocations']
    assert not list(cache.glob('*.partial'))
    capsys.readouterr()
    for damaged in ('{"invocations": [', '[1, 2]'):
        (cache / 'synth.json').write_text(damaged)
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert 'not a log of cross-pcr synth' in err and 'Traceback' not in err, err


def test_synth_takes_the_kind_from_set_and_refuses_two_that_disagree(tmp_path, capsys):
    """--set kind=... was overridden by --kind's default (mixed) without a word."""
    cache = tmp_path / 'cache'
    argv = ['synth', '--out', str(cache), '--seeds', '10003:10004', *_sets('--set', TINY_DATA)]
    assert cli.main([*argv, '--set', 'kind=same']) == 0
    (run,) = json.loads((cache / 'synth.json').read_text())['invocations']
    assert json.dumps(run).count('"kind": "same"') >= 1 and '"mixed"' not in json.dumps(run)
    assert cli.main([*argv, '--kind', 'lidar', '--set', 'kind=sfm']) == 2
    assert '--kind lidar and --set kind=sfm disagree' in capsys.readouterr().err


def test_best_checkpoint_choice_ranks_a_non_finite_loss_last():
    from cross_pcr_ros.model.train import _better

    finite = {'registration_recall': 0.5, 'patch_inlier_ratio': 0.1, 'inlier_ratio': 0.1,
              'loss': 2.0}
    diverged = dict(finite, loss=float('nan'))
    assert _better(finite, diverged) and not _better(diverged, finite)
    assert _better(dict(finite, loss=1.0), finite)             # ties: the lower loss
    assert _better(dict(finite, registration_recall=0.6), finite)
    assert not _better({}, finite)


def test_train_device_is_checked_as_the_extractor_checks_it():
    from cross_pcr_ros.core.errors import ConfigError
    from cross_pcr_ros.model.train import resolve_device

    assert resolve_device('cpu').type == 'cpu'
    for bad in ('mps', 'meta', 'gpu'):
        with pytest.raises(ConfigError, match='train.device'):
            resolve_device(bad)
    import torch
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match='train.device'):
            resolve_device('cuda:1')


def test_a_stored_config_with_bad_sizes_is_refused_at_loading(tmp_path):
    import torch

    from cross_pcr_ros.core.errors import ConfigError
    from cross_pcr_ros.model.checkpoint import FORMAT, load_checkpoint

    for bad in ({'sigma_d': 0.0}, {'d_ffn': -4}, {'radius_factor': -1.0}):
        path = tmp_path / 'bad.pt'
        torch.save({'format': FORMAT, 'config': bad, 'state_dict': {}, 'extra': {}}, path)
        with pytest.raises(ConfigError, match='stored model config is not valid'):
            load_checkpoint(path)


@pytest.mark.parametrize('option, value, message', [
    ('--val-pairs', '0', 'val_pairs >= 1 (got 0)'), ('--val-every', '-1', 'val_every >= 0'),
    ('--rr-pairs', '-2', 'rr_pairs >= 0'), ('--workers', '-1', 'workers >= 0')])
def test_train_refuses_counts_that_mean_nothing(tmp_path, capsys, option, value, message):
    """A validation of no pair recorded NaN for every metric; a negative period silently
    meant another schedule."""
    assert cli.main(['train', '--data', str(tmp_path), '--out', str(tmp_path / 'run'), option,
                     value]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / 'run').exists()


def test_a_cuda_that_does_not_start_is_a_config_error_and_auto_takes_the_cpu(monkeypatch):
    """torch.cuda.is_available() can be true while CUDA cannot start (a busy or broken GPU):
    'auto' used to pick it and fail later with torch's own RuntimeError (a traceback in the
    CLI), 'cuda' the same."""
    import torch

    from cross_pcr_ros.core.errors import ConfigError
    from cross_pcr_ros.model.extractor import resolve_device

    def fails(*args, **kwargs):
        raise RuntimeError('CUDA error: all CUDA-capable devices are busy or unavailable')

    monkeypatch.setattr(torch.cuda, 'is_available', lambda: True)
    monkeypatch.setattr(torch.cuda, 'device_count', lambda: 1)
    monkeypatch.setattr(torch.cuda, 'current_device', fails)
    assert resolve_device('auto') == torch.device('cpu')
    with pytest.raises(ConfigError, match='CUDA does not start'):
        resolve_device('cuda')


@pytest.mark.parametrize('argv, rotation, max_deg', [
    ([], 'so3', 180.0),
    (['--rotation', 'yaw', '--max-rotation', '10'], 'yaw', 10.0),
    (['--rotation', 'none'], 'none', 180.0),
    (['--rotation', 'yaw', '--data-set', 'rotation=so3'], 'so3', 180.0),
    (['--rotation', 'yaw', '--max-rotation', '10', '--data-set', 'rotation=so3'], 'so3', 180.0)])
def test_the_rotation_asked_for_also_turns_a_real_pairs_own_augmentation(
        tmp_path, monkeypatch, argv, rotation, max_deg):
    """A real pair's augmentation turned its source by the data's default (SO(3), up to
    180 deg) whatever --rotation said: a yaw-only run trained on SO(3) turns. --rotation and
    --max-rotation now set it too, unless --data-set names another."""
    from cross_pcr_ros.model import train as training

    seen = {}

    def fake_train(config, **kwargs):
        seen['config'], seen['data'] = config, kwargs['data_config']
        raise training.ConfigError('stop here')

    monkeypatch.setattr(training, 'train', fake_train)
    assert cli.main(['train', '--data', str(tmp_path), '--out', str(tmp_path / 'run'),
                     *argv]) == 2
    assert seen['data'].rotation == rotation and seen['data'].max_rotation_deg == max_deg
    assert seen['config'].rotation == (rotation if '--data-set' not in argv else 'yaw')


def test_a_resume_on_another_number_of_ranks_and_diverged_weights_are_refused(tmp_path):
    """Each rank's share of an epoch decides where its epochs and learning-rate steps fall: a
    run resumed on another number of ranks would decay at other steps and skip or repeat
    samples. A checkpoint with NaN weights is refused when loaded, not at the first frame."""
    from cross_pcr_ros.core.errors import ConfigError
    from cross_pcr_ros.model.checkpoint import save_checkpoint
    from cross_pcr_ros.model.train import _check_resumed_settings, _fixed_settings, TrainConfig

    config = TrainConfig(data='d', out='o')
    state = {'settings': _fixed_settings(config, 10, 2)}
    _check_resumed_settings(state, config, 10, 2)
    with pytest.raises(ConfigError, match='world_size 2 \\(now 1\\)'):
        _check_resumed_settings(state, config, 10, 1)
    model_config = ModelConfig(**TINY_MODEL)
    net = CrossPCRNet(model_config)
    path = save_checkpoint(tmp_path / 'ok.pt', net, model_config)
    load_checkpoint(path)
    with torch.no_grad():
        next(net.parameters()).fill_(float('nan'))
    bad = save_checkpoint(tmp_path / 'nan.pt', net, model_config)
    with pytest.raises(ConfigError, match='hold NaN or inf'):
        load_checkpoint(bad)


def test_the_validation_registrations_keep_the_maps_sparse_level(monkeypatch, tmp_path):
    """The registrar of the validation's RR took its sparse cap from the sources alone: maps
    whose sparse level is larger than every source's were thinned below what training saw."""
    import types

    import cross_pcr_ros.core as core
    from cross_pcr_ros.model.train import registration_recall

    seen = []

    class FakeRegistrar:
        def __init__(self, config):
            seen.append((config.pyramid.max_dense_points, config.pyramid.max_sparse_points))
            raise core.ConfigError('stop')

    monkeypatch.setattr(core, 'Registrar', FakeRegistrar)
    levels = lambda n: [np.zeros((4 * n, 3)), np.zeros((2 * n, 3)), np.zeros((n, 3))]  # noqa: E731
    samples = [types.SimpleNamespace(source_levels=levels(117), target_levels=levels(256),
                                     meta={}, name='s')]
    out = registration_recall(tmp_path / 'x.pt', samples, ModelConfig(**TINY_MODEL), 'cpu')
    # Both caps: the dense one the largest dense level of the samples (none thinned).
    assert seen == [(4 * 256, 256)] and math.isnan(out['registration_recall'])


def test_synth_refuses_to_keep_samples_of_another_pyramid(tmp_path, capsys):
    """A second synth into a folder with another voxel kept the old samples and logged the new
    settings: the folder held one layout and named another."""
    cache = tmp_path / 'cache'
    argv = ['synth', '--out', str(cache), '--seeds', '10003:10004', '--kind', 'same',
            *_sets('--set', TINY_DATA)]
    assert cli.main(argv) == 0
    assert cli.main(argv) == 0 and '(0 written)' in capsys.readouterr().out   # the same: kept
    assert cli.main([*argv, '--set', 'voxel_size=0.25']) == 2
    assert 'was made with voxel_size 0.2 (now 0.25)' in capsys.readouterr().err
    assert cli.main([*argv, '--set', 'voxel_size=0.25', '--overwrite']) == 0
    (sample,) = cache.glob('*.npz')
    assert data.TrainingSample.load(sample).meta['voxel_size'] == 0.25


@pytest.mark.parametrize('resume', [False, True])
def test_init_with_model_overrides_starts_from_the_checkpoints_model(tmp_path, monkeypatch,
                                                                     resume):
    """--init with --model overrides: the checkpoint's model with them on top, with --resume
    too (into an empty --out it starts from the checkpoint; into a run it must match it)."""
    from cross_pcr_ros.model import train as training
    from cross_pcr_ros.model.checkpoint import save_checkpoint

    tiny = ModelConfig(**TINY_MODEL)
    path = save_checkpoint(tmp_path / 'tiny.pt', CrossPCRNet(tiny), tiny)
    seen = {}

    def fake_train(config, **kwargs):
        seen['model'] = kwargs['model_config']
        raise training.ConfigError('stop here')

    monkeypatch.setattr(training, 'train', fake_train)
    assert cli.main(['train', '--data', str(tmp_path), '--out', str(tmp_path / 'run'),
                     '--init', str(path), '--model', 'sparse_skip=true',
                     *(['--resume'] if resume else [])]) == 2
    assert seen['model'] == tiny.replace(sparse_skip=True)


@pytest.mark.parametrize('overrides, match', [
    ({'max_dense_anchors': 1.9}, 'max_dense_anchors must be an int'),
    ({'positive_overlap': True}, 'positive_overlap must be a number'),
    ({'positive_overlap': 1.0}, r'positive_overlap must be in \[0, 1\)'),
    ({'log_scale': 0}, 'log_scale must be > 0'),
    ({'pos_margin': 'abc'}, 'pos_margin must be a number'),
    ({'neg_margin': float('nan')}, 'neg_margin must be finite'),
    ({'dense_weight': -1.0}, 'dense_weight must be >= 0'),
    ({'dense_safe_radius': 0.5}, 'dense_safe_radius .* must be at least dense_positive_radius'),
    ({'sparse_margin': 1.0}, 'unknown keys'),
])
def test_loss_settings_out_of_their_range_are_refused(overrides, match):
    """--loss values were cast as they came: 1.9 anchors became 1, true an overlap of 1.0 that
    makes no pair positive, a scale of 0 a NaN loss, and text a traceback."""
    from cross_pcr_ros.core.errors import ConfigError
    from cross_pcr_ros.model.train import loss_config_from

    with pytest.raises(ConfigError, match=match):
        loss_config_from(overrides)
    config = loss_config_from({'log_scale': 16, 'max_dense_anchors': 64})
    assert (config.log_scale, config.max_dense_anchors) == (16.0, 64)
    assert isinstance(config.log_scale, float)


def test_the_cuda_probe_runs_a_kernel_not_only_an_allocation(monkeypatch):
    """A torch build without kernels for the GPU (or cuBLAS that cannot start) allocates fine
    and fails at the first kernel: the probe runs one, so 'auto' takes the CPU and 'cuda' is a
    ConfigError instead of a RuntimeError at the first cloud."""
    import torch

    from cross_pcr_ros.core.errors import ConfigError
    from cross_pcr_ros.model.extractor import resolve_device

    ones = torch.ones

    def no_kernel(*args, device=None, **kwargs):
        if device is not None and torch.device(device).type == 'cuda':
            raise RuntimeError('CUDA error: no kernel image is available for execution on the '
                               'device')
        return ones(*args, device=device, **kwargs)

    monkeypatch.setattr(torch.cuda, 'is_available', lambda: True)
    monkeypatch.setattr(torch.cuda, 'device_count', lambda: 1)
    monkeypatch.setattr(torch.cuda, 'current_device', lambda: 0)
    monkeypatch.setattr(torch, 'ones', no_kernel)
    assert resolve_device('auto') == torch.device('cpu')
    with pytest.raises(ConfigError, match='no kernel image'):
        resolve_device('cuda')


def test_a_multi_process_run_joins_with_the_long_collective_timeout(monkeypatch):
    """The other ranks wait at a barrier while rank 0 validates (minutes): the process group
    is joined with train.DIST_TIMEOUT, not the backend's default."""
    import torch.distributed as dist

    from cross_pcr_ros.model import train

    joined = []
    monkeypatch.setattr(dist, 'is_initialized', lambda: False)
    monkeypatch.setattr(dist, 'init_process_group', lambda **kwargs: joined.append(kwargs))
    for key, value in (('WORLD_SIZE', '2'), ('RANK', '1'), ('LOCAL_RANK', '1')):
        monkeypatch.setenv(key, value)
    ranks, device = train._init_distributed('cpu')
    assert joined == [{'backend': 'gloo', 'timeout': train.DIST_TIMEOUT}]
    assert train.DIST_TIMEOUT.total_seconds() >= 3600 and ranks.rank == 1
