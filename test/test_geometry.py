"""Pure SE(3) math against analytic truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core.errors import InputError
from cross_pcr_ros.core.geometry import (as_points, as_transform, invert, relative_motion,
                                         rotation_angle_deg, transform_points, weighted_kabsch)


def random_transform(rng, max_angle=180.0, max_t=2.0):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(axis * np.radians(rng.uniform(0, max_angle))).as_matrix()
    T[:3, 3] = rng.uniform(-max_t, max_t, 3)
    return T


@pytest.mark.parametrize('angle', [0.0, 1e-3, 0.5, 30.0, 90.0, 179.0])
def test_rotation_angle_matches_axis_angle(angle):
    R = Rotation.from_rotvec(np.radians(angle) * np.array([0.6, 0.0, 0.8])).as_matrix()
    assert rotation_angle_deg(R) == pytest.approx(angle, abs=1e-9)


def test_kabsch_recovers_exact_transform_in_batch():
    rng = np.random.default_rng(0)
    Ts = np.stack([random_transform(rng) for _ in range(8)])
    P = rng.normal(size=(8, 50, 3))
    Q = np.einsum('bij,bkj->bki', Ts[:, :3, :3], P) + Ts[:, None, :3, 3]
    est = weighted_kabsch(P, Q, np.ones((8, 50)))
    np.testing.assert_allclose(est, Ts, atol=1e-9)
    assert np.allclose(np.linalg.det(est[:, :3, :3]), 1.0)


def test_kabsch_weights_ignore_outliers():
    rng = np.random.default_rng(1)
    T = random_transform(rng)
    P = rng.normal(size=(40, 3))
    Q = transform_points(T, P)
    Q[:10] += rng.normal(scale=5.0, size=(10, 3))  # gross outliers
    w = np.ones(40)
    w[:10] = 0.0
    np.testing.assert_allclose(weighted_kabsch(P, Q, w), T, atol=1e-9)


def test_kabsch_reflection_is_corrected():
    # Planar points mirrored: the unconstrained optimum is a reflection; we must return det +1.
    P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    Q = P * np.array([1, -1, 1])
    T = weighted_kabsch(P, Q)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_invert_and_relative_motion():
    rng = np.random.default_rng(2)
    T = random_transform(rng)
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    rot, trans = relative_motion(T, T)
    assert rot == pytest.approx(0.0, abs=1e-6) and trans == pytest.approx(0.0)


def test_as_points_validation():
    pts = as_points(np.array([[0, 0, 0, 5], [np.nan, 1, 1, 1], [1, 2, 3, 0]], dtype=np.float64))
    assert pts.dtype == np.float32 and pts.shape == (2, 3) and pts.flags.c_contiguous
    with pytest.raises(InputError, match='source'):
        as_points(np.zeros((5, 2)), 'source')
    with pytest.raises(InputError, match='finite'):
        as_points(np.full((4, 3), np.inf), 'target')
    with pytest.raises(InputError):
        as_points(np.array([['a', 'b', 'c']]), 'x')


def test_as_transform_rejects_non_rigid():
    with pytest.raises(InputError, match='rigid'):
        as_transform(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(InputError, match='4x4'):
        as_transform(np.eye(3))
    assert as_transform(np.eye(4)).dtype == np.float64
