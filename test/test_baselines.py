"""Open3D baselines on a synthetic scene with a known transform."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core.errors import InputError
from cross_pcr_ros.evaluation import baselines, metrics

pytest.importorskip('open3d')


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


def test_baselines_on_independently_sampled_copy(easy_case):
    source, T, rng = easy_case
    target = metrics.transform_points(T, _scene(rng))
    for name, max_re, max_te in (('fpfh_ransac', 4.0, 0.08), ('fpfh_ransac_icp', 1.0, 0.02),
                                 ('fgr', 4.0, 0.08)):
        result = baselines.run_baseline(name, source, target, voxel_size=0.05, seed=1)
        re, te = metrics.transform_errors(result.T_target_source, T)
        assert re < max_re and te < max_te, (name, re, te)
        assert result.method == name


def test_result_is_read_only(easy_case):
    source, T, _ = easy_case
    result = baselines.fgr(source, metrics.transform_points(T, source), voxel_size=0.1)
    assert result.T_target_source.shape == (4, 4)
    with pytest.raises(ValueError):
        result.T_target_source[0, 0] = 2.0
    with pytest.raises(AttributeError):
        result.time_s = 0.0
    assert repr(result).startswith('BaselineResult(fgr')


def test_bad_inputs():
    with pytest.raises(InputError, match='unknown baseline'):
        baselines.run_baseline('icp', np.zeros((10, 3)), np.zeros((10, 3)))
    with pytest.raises(InputError, match='source'):
        baselines.fpfh_ransac(np.zeros((10, 2)), np.zeros((10, 3)))
    with pytest.raises(InputError, match='voxel_size'):
        baselines.fpfh_ransac(np.ones((10, 3)), np.ones((10, 3)), voxel_size=0.0)
