"""Baselines on a synthetic scene with a known transform, local refiners on a real pair."""

from pathlib import Path
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core.errors import InputError, MissingDependencyError
from cross_pcr_ros.evaluation import baselines, bench, metrics

pytest.importorskip('open3d')

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'
LOCAL = list(baselines.LOCAL_BASELINES)


def _box_surface(rng, center, size, count):
    """``count`` points uniform on the surface of an axis-aligned box [m]."""
    size = np.asarray(size, dtype=float)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]] * 2)
    face = rng.choice(6, count, p=areas / areas.sum())
    points = rng.uniform(-0.5, 0.5, size=(count, 3)) * size
    axis = face % 3
    points[np.arange(count), axis] = np.where(face < 3, 0.5, -0.5) * size[axis]
    return points + center


def _scene(rng, count=8000):
    """A slab floor, three boxes and a ball: about 3 x 3 x 1 m, rich enough for FPFH."""
    ball = rng.normal(size=(count // 6, 3))
    ball = 0.3 * ball / np.linalg.norm(ball, axis=1, keepdims=True) + [-0.5, -0.4, 0.3]
    return np.concatenate([
        _box_surface(rng, [0.0, 0.0, -0.05], [3.0, 3.0, 0.1], count // 3),
        _box_surface(rng, [0.6, 0.4, 0.3], [0.5, 0.8, 0.6], count // 6),
        _box_surface(rng, [-0.7, 0.5, 0.2], [0.4, 0.4, 0.4], count // 8),
        _box_surface(rng, [0.1, -0.8, 0.5], [0.9, 0.3, 1.0], count // 6),
        ball,
    ])


@pytest.fixture(scope='module')
def easy_case():
    rng = np.random.default_rng(0)
    source = _scene(rng)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('zyx', [40.0, 10.0, -5.0], degrees=True).as_matrix()
    T[:3, 3] = [0.5, -0.3, 0.2]
    return source, T, rng


def test_ransac_recovers_a_rigidly_transformed_copy(easy_case):
    source, T, _ = easy_case
    target = metrics.transform_points(T, source)
    result = baselines.fpfh_ransac(source, target, voxel_size=0.05)
    re, te = metrics.transform_errors(result.T_target_source, T)
    assert re < 3.0 and te < 0.05, result
    assert result.method == 'fpfh_ransac'
    assert result.time_s > 0.0
    assert result.fitness > 0.8
    # Identical clouds: most nearest-FPFH matches are exact.
    ir = metrics.inlier_ratio(result.correspondences_source, result.correspondences_target, T)
    assert ir > 0.3
    # The matches RANSAC kept under its answer are nearly all true, and far more than a few.
    assert len(result.selected_source) > 100
    selected = metrics.inlier_ratio(result.selected_source, result.selected_target, T)
    assert selected > 0.9 > ir


def test_baselines_on_independently_sampled_copy(easy_case):
    source, T, rng = easy_case
    target = metrics.transform_points(T, _scene(rng))
    for name, max_re, max_te in (('fpfh_ransac', 4.0, 0.08), ('fpfh_ransac_icp', 1.0, 0.02),
                                 ('fgr', 4.0, 0.08)):
        result = baselines.run_baseline(name, source, target, voxel_size=0.05, seed=1)
        re, te = metrics.transform_errors(result.T_target_source, T)
        assert re < max_re and te < max_te, (name, re, te)
        assert result.method == name


def test_fgr_runs_the_graduated_non_convexity_down_to_its_gate_in_metres(easy_case,
                                                                         monkeypatch):
    """Open3D reads FGR's correspondence distance only with decrease_mu (its default is off),
    and in units of the clouds' diameter unless use_absolute_scale: the baseline sets both, so
    its 0.5-voxel gate is a gate in metres that the optimisation reaches."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    made = []
    real = reg.FastGlobalRegistrationOption

    def recording(**kwargs):
        option = real(**kwargs)
        made.append(option)
        return option

    monkeypatch.setattr(reg, 'FastGlobalRegistrationOption', recording)
    source, T, rng = easy_case
    result = baselines.fgr(source, metrics.transform_points(T, _scene(rng)), voxel_size=0.05)
    (option,) = made
    assert option.decrease_mu and option.use_absolute_scale
    assert option.maximum_correspondence_distance == pytest.approx(0.025)
    re, te = metrics.transform_errors(result.T_target_source, T)
    assert re < 4.0 and te < 0.08, (re, te)


def test_a_target_prepared_once_gives_the_same_answer(easy_case):
    source, T, rng = easy_case
    target = metrics.transform_points(T, _scene(rng))
    prepared = baselines.prepare_fpfh(target, 0.05)
    assert len(prepared.cloud.points) > 0 and prepared.feature.data.shape[0] == 33
    for fn in (baselines.fpfh_ransac, baselines.fgr):
        raw = fn(source, target, voxel_size=0.05, seed=3)
        once = fn(source, prepared, voxel_size=0.05, seed=3)
        np.testing.assert_array_equal(once.T_target_source, raw.T_target_source)
        np.testing.assert_array_equal(once.correspondences_target, raw.correspondences_target)
    with pytest.raises(InputError, match='prepared with voxel_size 0.05'):
        baselines.fpfh_ransac(source, prepared, voxel_size=0.1)
    with pytest.raises(InputError, match='target'):
        baselines.prepare_fpfh(np.zeros((0, 3)), 0.05)


def test_result_is_read_only(easy_case):
    source, T, _ = easy_case
    result = baselines.fgr(source, metrics.transform_points(T, source), voxel_size=0.1)
    assert result.T_target_source.shape == (4, 4)
    with pytest.raises(ValueError):
        result.T_target_source[0, 0] = 2.0
    with pytest.raises(AttributeError):
        result.time_s = 0.0
    assert repr(result).startswith('BaselineResult(fgr')
    with pytest.raises(ValueError):
        result.correspondences_source[0, 0] = 2.0


def test_putative_matches_are_found_after_the_call_once(easy_case, monkeypatch):
    """The FPFH matches that IR is measured on are found when first asked for, after the
    method returned: neither their time nor their memory is the method's. Asked again, the
    same arrays come back."""
    source, T, _ = easy_case
    calls = []
    real = baselines._feature_matches

    def counting(*args):
        calls.append(1)
        return real(*args)
    monkeypatch.setattr(baselines, '_feature_matches', counting)
    result = baselines.fpfh_ransac(source, metrics.transform_points(T, source), voxel_size=0.1)
    assert calls == []
    first = result.correspondences_source
    assert len(first) > 0 and calls == [1]
    assert result.correspondences_source is first and len(result.correspondences_target) == \
        len(first) and calls == [1]


def test_ransac_selection_is_its_inlier_feature_matches(monkeypatch):
    """IR sel. of RANSAC: the feature matches within its inlier distance under its answer.
    Open3D's correspondence_set, used before, pairs every source point with its nearest
    target point in space under the answer, feature match or not: with half the features
    scrambled it still held every point, and IR sel. read near 100 %."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(3)
    source = _scene(rng)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('z', 30.0, degrees=True).as_matrix()
    T[:3, 3] = [0.4, 0.1, 0.0]
    target = metrics.transform_points(T, source)
    real = baselines._prepare
    scrambled = {}

    def prepare(o3d, name, points, voxel_size):
        cloud, feature = real(o3d, name, points, voxel_size)
        data = np.array(feature.data)
        if name == 'source':
            half = rng.permutation(data.shape[1])[: data.shape[1] // 2]
            data[:, half] = data[:, rng.permutation(half)]
            feature.data = data
        scrambled[name] = np.asarray(cloud.points).copy()
        scrambled[name + '_features'] = data
        scrambled['points'] = scrambled.get('points', len(cloud.points))
        return cloud, feature

    monkeypatch.setattr(baselines, '_prepare', prepare)
    result = baselines.fpfh_ransac(source, target, voxel_size=0.05)
    re, te = metrics.transform_errors(result.T_target_source, T)
    assert re < 3.0 and te < 0.05
    src, tgt = result.selected_source, result.selected_target
    # The scrambled half's feature matches are mostly wrong: they are not selected (before,
    # every point within the inlier distance of the map under the answer was).
    assert 0 < len(src) < 0.7 * scrambled['points']
    # Every selected pair lies within the inlier distance under the answer, and is a feature
    # match: its target end is the nearest FPFH neighbour of its source end.
    moved = metrics.transform_points(result.T_target_source, src)
    assert (np.linalg.norm(moved - tgt, axis=1) < 0.075).all()
    row = cKDTree(scrambled['source']).query(src)[1]
    nearest = cKDTree(scrambled['target_features'].T).query(
        scrambled['source_features'][:, row].T)[1]
    np.testing.assert_allclose(scrambled['target'][nearest], tgt)
    assert metrics.inlier_ratio(src, tgt, T) > 0.9


def test_bad_inputs():
    with pytest.raises(InputError, match='unknown baseline'):
        baselines.run_baseline('icp', np.zeros((10, 3)), np.zeros((10, 3)))
    with pytest.raises(InputError, match='source'):
        baselines.fpfh_ransac(np.zeros((10, 2)), np.zeros((10, 3)))
    with pytest.raises(InputError, match='voxel_size'):
        baselines.fpfh_ransac(np.ones((10, 3)), np.ones((10, 3)), voxel_size=0.0)


def _skip_unless_installed(name):
    why = baselines.availability(name)
    if why is not None:
        pytest.skip(f'{name}: {why}')


@pytest.fixture(scope='module')
def rotated_lidar_pair():
    """The real outdoor LiDAR pair with its source turned by 160 deg (identity is far from the
    truth) and the bench's guess, 10 deg and 0.5 m off."""
    if not (DATA / 'manifest.json').is_file():
        pytest.skip('shared data not present')
    from cross_pcr_ros.data.io import read_point_cloud
    from cross_pcr_ros.evaluation.evaluate import load_manifest

    pair = next(p for p in load_manifest(DATA / 'manifest.json') if p.name == 'lidar-small-gicp')
    source, T = bench.rotate_source(read_point_cloud(pair.source), pair.T_target_source,
                                    bench.random_rotation(pair.name, 0))
    guess = bench.perturbed_guess(T, pair.name, (10.0, 0.5))
    return source, read_point_cloud(pair.target), T, guess


@pytest.mark.parametrize('name', LOCAL)
def test_local_refiner_converges_from_the_perturbed_guess(rotated_lidar_pair, name):
    _skip_unless_installed(name)
    source, target, T, guess = rotated_lidar_pair
    assert metrics.transform_errors(guess, T)[1] == pytest.approx(0.5)
    assert metrics.transform_errors(np.eye(4), T)[0] > 100.0
    result = baselines.run_local(name, source, target, guess, voxel_size=0.25)
    re, te = metrics.transform_errors(result.T_target_source, T)
    assert re < 3.0 and te < 0.1, (name, re, te)
    assert result.method == name and result.time_s > 0.0
    assert np.allclose(result.T_target_source[3], [0, 0, 0, 1])
    R = result.T_target_source[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)


@pytest.mark.parametrize('name', LOCAL)
def test_local_refiner_on_a_synthetic_copy(easy_case, name):
    _skip_unless_installed(name)
    source, T, rng = easy_case
    target = metrics.transform_points(T, _scene(rng))
    guess = bench.perturbed_guess(T, 'synthetic-scene', (5.0, 0.1))
    result = baselines.run_local(name, source, target, guess, voxel_size=0.05)
    re, te = metrics.transform_errors(result.T_target_source, T)
    assert re < 2.0 and te < 0.05, (name, re, te)


def test_coarse_to_fine_gates():
    assert baselines.coarse_to_fine(0.05) == pytest.approx((0.2, 0.1, 0.075))
    assert baselines.coarse_to_fine(0.25, 2.0) == pytest.approx((2.0, 1.0, 0.5, 0.375))
    assert baselines.coarse_to_fine(0.1, 0.1) == pytest.approx((0.15,))
    with pytest.raises(InputError, match='max_correspondence_distance'):
        baselines.coarse_to_fine(0.1, 0.0)
    with pytest.raises(InputError, match='voxel_size'):
        baselines.coarse_to_fine(0.0)


def test_missing_package_raises_with_the_install_command(monkeypatch, easy_case):
    source, T, _ = easy_case
    for module in ('small_gicp', 'probreg', 'probreg.filterreg'):
        monkeypatch.setitem(sys.modules, module, None)  # makes `import module` fail
    with pytest.raises(MissingDependencyError, match='pip install small-gicp==1.0.1'):
        baselines.run_local('small_gicp', source, source, T)
    with pytest.raises(MissingDependencyError, match='pip install probreg==0.3.8'):
        baselines.run_local('filterreg', source, source, T)
    assert baselines.availability('small_gicp').startswith('not installed')
    assert baselines.availability('fgr') is None


def test_local_bad_inputs(easy_case):
    source, T, _ = easy_case
    with pytest.raises(InputError, match='unknown local baseline'):
        baselines.run_local('icp', source, source, T)
    with pytest.raises(InputError, match='init_T_target_source'):
        baselines.run_local('o3d_icp', source, source, np.eye(3))
    with pytest.raises(InputError, match='target'):
        baselines.run_local('o3d_icp', source, np.zeros((5, 2)), T)
