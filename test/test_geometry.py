"""Pure SE(3) math against analytic truth."""

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core.errors import InputError
from cross_pcr_ros.core.geometry import (as_points, as_transform, constant_velocity_prior,
                                         continued_motion, invert,
                                         relative_motion, rotation_angle_deg, transform_points,
                                         weighted_kabsch)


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


def test_kabsch_takes_one_weighting_for_a_whole_batch():
    """(K,) weights with (B, K, 3) points, as documented: the same as (B, K) copies."""
    rng = np.random.default_rng(2)
    P = rng.normal(size=(3, 20, 3))
    Q = P + rng.normal(scale=0.1, size=P.shape)
    w = rng.uniform(0.1, 1.0, 20)
    np.testing.assert_array_equal(weighted_kabsch(P, Q, w),
                                  weighted_kabsch(P, Q, np.tile(w, (3, 1))))


@pytest.mark.parametrize('axis', [None, [0.0, 0.0, 1.0]])
def test_kabsch_falls_back_to_uniform_weights_where_no_weight_is_positive(axis):
    """A batch element whose weights are all zero, negative or NaN is fitted with uniform
    weights; the other elements keep their own."""
    rng = np.random.default_rng(6)
    P = rng.normal(size=(3, 25, 3))
    Q = P @ Rotation.from_euler('z', 30, degrees=True).as_matrix().T + [0.2, -0.1, 0.3]
    Q += rng.normal(scale=0.05, size=Q.shape)
    W = rng.uniform(0.1, 1.0, (3, 25))
    W[1] = 0.0
    W[2] = np.where(np.arange(25) % 2, -1.0, np.nan)
    got = weighted_kabsch(P, Q, W, axis=axis)
    np.testing.assert_array_equal(got[0], weighted_kabsch(P[0], Q[0], W[0], axis=axis))
    for b in (1, 2):
        np.testing.assert_allclose(got[b], weighted_kabsch(P[b], Q[b], axis=axis), atol=1e-12)
        assert not np.allclose(got[b], weighted_kabsch(P[b], Q[b], W[0], axis=axis))


def test_kabsch_weights_ignore_outliers():
    rng = np.random.default_rng(1)
    T = random_transform(rng)
    P = rng.normal(size=(40, 3))
    Q = transform_points(T, P)
    Q[:10] += rng.normal(scale=5.0, size=(10, 3))  # gross outliers
    w = np.ones(40)
    w[:10] = 0.0
    np.testing.assert_allclose(weighted_kabsch(P, Q, w), T, atol=1e-9)


@pytest.mark.parametrize('axis', [None, [0.0, 0.0, 1.0]])
def test_kabsch_counts_a_non_finite_weight_as_zero(axis):
    # One NaN and one inf weight on gross outliers: the batch still solves, element by
    # element, as if those weights were 0 (the SVD of the whole batch used to fail).
    rng = np.random.default_rng(4)
    T = random_transform(rng)
    if axis is not None:
        T[:3, :3] = Rotation.from_rotvec([0, 0, 0.8]).as_matrix()
    P = rng.normal(size=(2, 30, 3))
    Q = transform_points(T, P.reshape(-1, 3)).reshape(2, 30, 3)
    Q[:, :2] += 10.0
    W = np.ones((2, 30))
    W[1, 0], W[1, 1] = np.nan, np.inf
    zeroed = W.copy()
    zeroed[1, :2] = 0.0
    got = weighted_kabsch(P, Q, W, axis=axis)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got[1], T, atol=1e-9)
    np.testing.assert_allclose(got, weighted_kabsch(P, Q, zeroed, axis=axis), atol=1e-12)


def test_kabsch_reflection_is_corrected():
    # Planar points mirrored: the unconstrained optimum is a reflection; we must return det +1.
    P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    Q = P * np.array([1, -1, 1])
    T = weighted_kabsch(P, Q)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    # The turn by 180 deg about x maps the plane onto its mirror image exactly.
    np.testing.assert_allclose(T, np.diag([1.0, -1.0, -1.0, 1.0]), atol=1e-9)
    np.testing.assert_allclose(transform_points(T, P), Q, atol=1e-9)


def test_invert_and_relative_motion():
    rng = np.random.default_rng(2)
    T = random_transform(rng)
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    rot, trans = relative_motion(T, T)
    assert rot == pytest.approx(0.0, abs=1e-6) and trans == pytest.approx(0.0)
    # A known step in T's own frame: 30 deg about z and 0.5 m, measured back.
    step = np.eye(4)
    c, s = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    step[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    step[:3, 3] = [0.3, 0.0, 0.4]
    rot, trans = relative_motion(T @ step, T)
    assert rot == pytest.approx(30.0, abs=1e-6) and trans == pytest.approx(0.5, abs=1e-12)


def test_continued_motion_is_constant_velocity():
    """0 gives the later pose, 1 repeats the motion (T_b T_a^-1 T_b); a camera turning about
    its own axis while moving along it goes on turning and moving at the same rate."""
    rng = np.random.default_rng(3)
    T_a, T_b = random_transform(rng, 40.0), random_transform(rng, 40.0)
    np.testing.assert_allclose(continued_motion(T_a, T_b, 0.0), T_b, atol=1e-12)
    np.testing.assert_allclose(continued_motion(T_a, T_b, 1.0), T_b @ invert(T_a) @ T_b,
                               atol=1e-9)
    base = random_transform(rng)

    def pose(k):   # k steps of 10 deg about the camera's z and 0.1 m along it
        step = np.eye(4)
        step[:3, :3] = Rotation.from_euler('z', 10.0 * k, degrees=True).as_matrix()
        step[2, 3] = 0.1 * k
        return base @ step

    np.testing.assert_allclose(continued_motion(pose(1), pose(2), 0.5), pose(2.5), atol=1e-9)
    np.testing.assert_allclose(continued_motion(pose(1), pose(2), 3.0), pose(5), atol=1e-9)
    np.testing.assert_allclose(continued_motion(pose(2), pose(2), 2.0), pose(2), atol=1e-12)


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


@pytest.mark.parametrize('value', [1e300, -3e7, 1e30])
def test_a_translation_beyond_any_frame_on_earth_is_refused_without_overflow(value):
    """A translation of 1e300 m (an unset marker) used to reach the registration and overflow
    in its norms; it is refused, with no floating-point warning on the way, while a UTM-sized
    one (4.5e6 m) stays valid."""
    T = np.eye(4)
    T[1, 3] = value
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        with pytest.raises(InputError, match='translates by'):
            as_transform(T, 'guess')
        T = np.eye(4)
        T[:3, :3] = value   # not a rotation: refused without overflowing in R^T R
        with pytest.raises(InputError, match='rigid'):
            as_transform(T)
    T = np.eye(4)
    T[:3, 3] = [4.5e6, 5.0e5, 100.0]
    np.testing.assert_array_equal(as_transform(T), T)


def test_constant_velocity_prior_is_the_motion_continued_or_none():
    """A camera driving on an arc (0.2 m along its own x and 6 deg about its z per 0.5 s) is
    predicted where it is 0.5 s later, and 0.25 s later half a step on; stale, out-of-order
    or too large steps give no prediction (the node then takes the last accepted pose)."""
    step = np.eye(4)
    step[:3, :3] = Rotation.from_euler('z', 6.0, degrees=True).as_matrix()
    step[0, 3] = 0.2
    motion = [(10.0, np.eye(4)), (10.5, step)]

    def predict(poses, stamp):
        return constant_velocity_prior(poses, stamp, max_gap=1.0, max_rotation_deg=30.0,
                                       max_translation=1.0)

    np.testing.assert_allclose(predict(motion, 11.0), step @ step, atol=1e-9)
    # Half the interval: half the turn (about the same axis) and half the distance.
    quarter = predict(motion, 10.75)
    rot, trans = relative_motion(quarter, step)
    assert rot == pytest.approx(3.0, abs=1e-6) and trans == pytest.approx(0.1, abs=1e-9)
    turn = Rotation.from_matrix(step[:3, :3].T @ quarter[:3, :3]).as_rotvec()
    np.testing.assert_allclose(turn / np.linalg.norm(turn), [0, 0, 1], atol=1e-9)
    assert predict(motion[1:], 10.75) is None                       # one pose
    assert predict(motion, 11.75) is None                           # frame too late
    assert predict([(9.0, np.eye(4)), motion[1]], 10.75) is None    # poses too far apart
    assert predict(motion[::-1], 10.75) is None                     # out of order
    assert predict(motion, 10.5) is None                            # the same stamp
    jump = np.eye(4)
    jump[0, 3] = 1.2
    assert predict([(10.0, np.eye(4)), (10.5, jump)], 11.0) is None  # a 1.2 m step
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler('z', 40.0, degrees=True).as_matrix()
    assert predict([(10.0, np.eye(4)), (10.5, turn)], 11.0) is None  # a 40 deg step
    # Poses 0.1 s apart carried 0.9 s on (nine steps): their noise, not the motion, would
    # decide; up to twice the step is still carried.
    near = [(10.4, np.eye(4)), (10.5, step)]
    assert predict(near, 11.4) is None
    assert predict(near, 10.7) is not None
    # A frame skipped at 3 Hz: twice the step, whatever the rounding of the stamps.
    assert predict([(0.0, np.eye(4)), (1 / 3, step)], 3 / 3) is not None


def test_align_vectors_is_exact_for_nearly_opposite_directions():
    """Where a and b are a hair from opposite, the cross product is mostly rounding: the turn
    must still put a on b to machine precision."""
    from cross_pcr_ros.core.geometry import align_vectors
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(300):
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        p = np.cross(a, rng.normal(size=3))
        for eps in (1e-11, 1e-9, 1e-7):
            b = -a + eps * p / np.linalg.norm(p)
            R = align_vectors(a, b)
            worst = max(worst, np.linalg.norm(R @ a - b / np.linalg.norm(b)))
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert worst < 1e-12


def test_integer_coordinates_far_out_keep_their_local_origin():
    from cross_pcr_ros.core.geometry import as_local_points
    rng = np.random.default_rng(0)
    local = rng.integers(0, 3000, (500, 3))
    points = local + np.array([4_500_000, 300_000, 10])
    xyz, origin = as_local_points(points.astype(np.int64))
    np.testing.assert_allclose(xyz + origin, points, atol=1e-3)
    assert origin[0] > 4e6


def test_an_infinite_value_does_not_make_a_cloud_far():
    from cross_pcr_ros.core.geometry import reaches_far
    assert not reaches_far(np.array([[1.0, 2.0, np.inf], [np.nan, 0.0, 0.0]]))
    assert reaches_far(np.array([[1.0, 2.0, np.inf], [2e4, 0.0, 0.0]]))



@pytest.mark.parametrize('bad', [np.eye(4).astype(str), np.eye(4, dtype=bool),
                                 np.eye(4) + 0j, [[True, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                   [0, 0, 0, 1]]])
def test_a_transform_of_text_booleans_or_complex_numbers_is_refused(bad):
    with pytest.raises(InputError, match='real numbers'):
        as_transform(bad, 'init_T_target_source')
