"""Averaging an extrinsic from many registrations, and its YAML."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
import yaml

from cross_pcr_ros.core.errors import InputError
from cross_pcr_ros.core.extrinsics import (average_extrinsic, extrinsic_dict, extrinsic_yaml,
                                           mean_transform, rpy_from_matrix)
from cross_pcr_ros.core.geometry import relative_motion


def _T(rotvec_deg, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


def _noisy(T: np.ndarray, n: int, rot_deg: float, trans_m: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.repeat(T[None], n, axis=0)
    for i in range(n):
        out[i, :3, :3] = Rotation.from_rotvec(
            np.radians(rng.normal(scale=rot_deg, size=3))).as_matrix() @ T[:3, :3]
        out[i, :3, 3] += rng.normal(scale=trans_m, size=3)
    return out


TRUTH = _T([10.0, -70.0, 25.0], [0.12, -0.05, -0.1])


def test_mean_of_two_turns_about_one_axis_is_the_half_turn():
    a = _T([0.0, 0.0, 10.0], [0.0, 0.0, 0.0])
    b = _T([0.0, 0.0, 50.0], [1.0, 2.0, 3.0])
    mean = mean_transform([a, b])
    np.testing.assert_allclose(mean[:3, :3], _T([0.0, 0.0, 30.0], [0, 0, 0])[:3, :3],
                               atol=1e-12)
    np.testing.assert_allclose(mean[:3, 3], [0.5, 1.0, 1.5])
    weighted = mean_transform([a, b], weights=[3.0, 1.0])
    np.testing.assert_allclose(weighted[:3, 3], [0.25, 0.5, 0.75])


def test_mean_rotation_agrees_with_the_quaternion_mean():
    samples = _noisy(TRUTH, 40, 2.0, 0.01, seed=1)
    mean = mean_transform(samples)
    # scipy averages quaternions (the eigenvector of their outer products): another estimator
    # of the same centre, equal to second order for a small spread.
    reference = Rotation.from_matrix(samples[:, :3, :3]).mean().as_matrix()
    angle, _ = relative_motion(np.block([[mean[:3, :3], np.zeros((3, 1))], [0, 0, 0, 1]]),
                               np.block([[reference, np.zeros((3, 1))], [0, 0, 0, 1]]))
    assert angle < 1e-3
    assert abs(np.linalg.det(mean[:3, :3]) - 1.0) < 1e-12


def test_average_drops_wrong_registrations_and_beats_a_single_one():
    good = _noisy(TRUTH, 12, 0.8, 0.01, seed=2)
    flipped = TRUTH.copy()
    flipped[:3, :3] = Rotation.from_euler('z', 90, degrees=True).as_matrix() @ TRUTH[:3, :3]
    slid = TRUTH.copy()
    slid[:3, 3] += [0.6, 0.0, 0.0]
    tilted = _T([0.0, 5.0, 0.0], [0, 0, 0]) @ TRUTH
    samples = np.concatenate([good[:5], [flipped], good[5:9], [slid, tilted], good[9:]])
    estimate = average_extrinsic(samples)
    assert estimate.num_samples == 15 and estimate.num_used == 12
    assert not estimate.used[[5, 10, 11]].any() and estimate.used.sum() == 12
    rot, trans = relative_motion(estimate.T_parent_child, TRUTH)
    single_rot, single_trans = relative_motion(good, TRUTH)
    assert rot < np.median(single_rot) and trans < np.median(single_trans)
    assert rot < 0.6 and trans < 0.008
    # Spread and standard error describe the kept samples: the RMS of their rotations from
    # the average (0.8 deg of noise per axis put in).
    deviation, _ = relative_motion(estimate.T_parent_child, samples[estimate.used])
    assert estimate.rotation_spread_deg == pytest.approx(np.sqrt(np.mean(deviation ** 2)),
                                                         rel=1e-9)
    assert 0.5 < estimate.rotation_spread_deg < 2.5
    assert estimate.rotation_standard_error_deg == pytest.approx(
        estimate.rotation_spread_deg / math.sqrt(11))
    np.testing.assert_allclose(estimate.rotation_deviation_deg,
                               relative_motion(estimate.T_parent_child, samples)[0])


def test_a_wrong_minority_cannot_pull_the_start():
    good = _noisy(TRUTH, 4, 0.3, 0.005, seed=3)
    wrong = _noisy(_T([0.0, 0.0, 90.0], [0.5, 0, 0]) @ TRUTH, 3, 0.3, 0.005, seed=4)
    estimate = average_extrinsic(np.concatenate([wrong, good]))
    assert estimate.used.tolist() == [False] * 3 + [True] * 4
    rot, trans = relative_motion(estimate.T_parent_child, TRUTH)
    assert rot < 0.5 and trans < 0.01


def test_agreeing_samples_are_all_kept_thanks_to_the_gate_floors():
    samples = _noisy(TRUTH, 6, 0.05, 0.001, seed=5)
    samples[0] = TRUTH                       # one exact sample: the MAD alone would be tiny
    estimate = average_extrinsic(samples)
    assert estimate.used.all()
    assert estimate.rotation_gate_deg >= 1.0 and estimate.translation_gate_m >= 0.02


def test_one_sample_is_its_own_estimate():
    estimate = average_extrinsic([TRUTH])
    np.testing.assert_allclose(estimate.T_parent_child, TRUTH, atol=1e-12)
    assert estimate.num_used == 1 and estimate.rotation_standard_error_deg is None
    assert extrinsic_dict(estimate.T_parent_child, 'lidar', 'camera', average=estimate)[
        'samples']['translation_standard_error_m'] is None


@pytest.mark.parametrize('bad, match', [
    ([], 'no transforms'),
    ([np.eye(3)], 'must be 4x4'),
    ([np.diag([1.0, 1.0, 2.0, 1.0])], 'not a rigid transform'),
])
def test_bad_transforms_are_refused(bad, match):
    with pytest.raises(InputError, match=match):
        average_extrinsic(bad)


def test_bad_weights_are_refused():
    with pytest.raises(InputError, match='weights'):
        mean_transform([TRUTH, TRUTH], weights=[1.0, -1.0])
    with pytest.raises(InputError, match='weights'):
        average_extrinsic([TRUTH, TRUTH], weights=[1.0])


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF's fixed-axis rpy written out: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@pytest.mark.parametrize('rpy', [(0.3, -0.4, 2.5), (-2.9, 1.2, -0.7), (0.0, 0.0, 0.0),
                                 (0.2, math.pi / 2, 0.5), (1.0, -math.pi / 2, -0.3)])
def test_rpy_reproduces_the_rotation(rpy):
    R = _rpy_matrix(*rpy)
    np.testing.assert_allclose(_rpy_matrix(*rpy_from_matrix(R)), R, atol=1e-9)


@pytest.mark.parametrize('pitch', [math.pi / 2 - 1e-7, -math.pi / 2 + 1e-6, math.pi / 2 - 1e-5])
def test_rpy_keeps_its_digits_next_to_the_gimbal_lock(pitch):
    # asin(-R20) kept only half the digits there: 1.7e-7 of error in the rebuilt matrix.
    R = _rpy_matrix(0.4, pitch, -1.1)
    np.testing.assert_allclose(_rpy_matrix(*rpy_from_matrix(R)), R, atol=1e-12)


def test_rpy_angles_stay_in_their_half_open_ranges_for_negative_zeros():
    # A half turn about x with -0.0 entries: atan2(-0.0, -1) is -pi, outside (-pi, pi].
    R = np.array([[1.0, -0.0, -0.0], [-0.0, -1.0, -0.0], [-0.0, -0.0, -1.0]])
    roll, pitch, yaw = rpy_from_matrix(R)
    assert (roll, pitch, yaw) == (math.pi, 0.0, 0.0)
    roll, pitch, yaw = rpy_from_matrix(np.array([[-1.0, -0.0, -0.0], [-0.0, -1.0, -0.0],
                                                 [-0.0, -0.0, 1.0]]))
    assert (roll, yaw) == (0.0, math.pi)
    # A sine a rounding below zero is the same half turn.
    _, _, yaw = rpy_from_matrix(np.array([[-1.0, 0.0, 0.0], [-1e-17, -1.0, 0.0],
                                          [0.0, 0.0, 1.0]]))
    assert yaw == math.pi


def test_yaml_holds_one_transform_in_every_form():
    estimate = average_extrinsic(_noisy(TRUTH, 5, 0.5, 0.005, seed=6))
    text = extrinsic_yaml(estimate.T_parent_child, 'velodyne', 'camera_depth_optical_frame',
                          average=estimate)
    assert text.startswith('# Extrinsic of camera_depth_optical_frame in velodyne: '
                           'p_velodyne = T * p_camera_depth_optical_frame.')
    data = yaml.safe_load(text)
    T = np.asarray(data['matrix'])
    np.testing.assert_allclose(T, estimate.T_parent_child, atol=1e-8)
    t, q, rpy = data['translation'], data['rotation'], data['rpy']
    np.testing.assert_allclose([t['x'], t['y'], t['z']], T[:3, 3], atol=1e-8)
    np.testing.assert_allclose(Rotation.from_quat([q['x'], q['y'], q['z'], q['w']]).as_matrix(),
                               T[:3, :3], atol=1e-8)
    assert q['w'] >= 0
    np.testing.assert_allclose(_rpy_matrix(rpy['roll'], rpy['pitch'], rpy['yaw']), T[:3, :3],
                               atol=1e-8)
    assert (data['parent_frame'], data['child_frame']) == ('velodyne',
                                                           'camera_depth_optical_frame')
    assert '<parent link="velodyne"/><child link="camera_depth_optical_frame"/>' in data['urdf']
    assert f'rpy="{rpy["roll"]:g} {rpy["pitch"]:g} {rpy["yaw"]:g}"' in data['urdf']
    assert '--frame-id velodyne --child-frame-id camera_depth_optical_frame' in \
        data['static_transform_publisher']
    assert (data['samples']['used'], data['samples']['total']) == (estimate.num_used, 5)
    assert data['samples']['rotation_spread_deg'] == pytest.approx(
        estimate.rotation_spread_deg, rel=1e-3)


# -- joint refinement -----------------------------------------------------------------------------
def _plane_points(rng, origin, u, v, size, n) -> np.ndarray:
    a, b = rng.uniform(0.0, size, size=(2, n))
    return np.asarray(origin) + a[:, None] * np.asarray(u) + b[:, None] * np.asarray(v)


def _recording(registrar, planes, T_parent_child, seed):
    """(child, parent) prepared clouds sampling the same planes independently."""
    rng = np.random.default_rng(seed)
    parent = np.concatenate([_plane_points(rng, *plane, 3000) for plane in planes])
    child_parent = np.concatenate([_plane_points(rng, *plane, 6000) for plane in planes])
    R, t = T_parent_child[:3, :3], T_parent_child[:3, 3]
    child = (child_parent - t) @ R                       # p_child = R^T (p_parent - t)
    return registrar.prepare(child.astype(np.float32)), registrar.prepare(
        parent.astype(np.float32))


FLOOR = ([-1.0, -1.0, 0.0], [1, 0, 0], [0, 1, 0], 3.0)
WALL_X = ([2.0, -1.0, 0.0], [0, 1, 0], [0, 0, 1], 3.0)     # the plane x = 2
WALL_Y = ([-1.0, 2.0, 0.0], [1, 0, 0], [0, 0, 1], 3.0)     # the plane y = 2


def test_joint_refinement_fixes_what_no_single_recording_constrains():
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.core.extrinsics import refine_extrinsic

    registrar = Registrar(RegistrarConfig())
    truth = _T([3.0, -2.0, 20.0], [0.15, -0.05, -0.1])
    # A floor and one wall: a slide along their corner leaves every point on its plane.
    along_y = _recording(registrar, [FLOOR, WALL_X], truth, 1)
    along_x = _recording(registrar, [FLOOR, WALL_Y], truth, 2)
    start = _T([1.0, -1.0, 1.5], [0.0, 0.0, 0.0]) @ truth
    start[:3, 3] += [0.04, -0.03, 0.02]
    joint = refine_extrinsic(start, [along_y, along_x], gates_m=(0.2, 0.1, 0.05))
    rot, trans = relative_motion(joint.T_parent_child, truth)
    start_rot, start_trans = relative_motion(start, truth)
    assert start_rot > 2.0 and start_trans > 0.05
    assert rot < 0.1 and trans < 0.005, (rot, trans)
    assert joint.translation_sigma_m < 0.002 and (joint.correspondences > 100).all()
    # One of them alone leaves its slide along the corner held only by the patches' edges:
    # the surfaces it matches face two ways, and the fit is refused rather than reported.
    with pytest.raises(InputError, match='face too few ways'):
        refine_extrinsic(start, [along_y], gates_m=(0.2, 0.1, 0.05))


def test_places_that_see_the_floor_alone_do_not_undo_a_fit_that_stood():
    """The facing check measured the share of matches facing each way: places that see the
    floor alone (a robot driving an open hall) diluted the walls of the place that saw them,
    and a fit that stood with that place was refused once enough floor was added."""
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.core.extrinsics import MIN_NORMAL_EIGENVALUE, refine_extrinsic

    registrar = Registrar(RegistrarConfig())
    truth = _T([3.0, -2.0, 20.0], [0.15, -0.05, -0.1])
    narrow_x = ([2.0, -1.0, 0.0], [0, 1, 0], [0, 0, 1], 1.0)
    narrow_y = ([-1.0, 2.0, 0.0], [1, 0, 0], [0, 0, 1], 1.0)
    corner = _recording(registrar, [FLOOR, narrow_x, narrow_y], truth, 31)
    hall = ([-4.0, -4.0, 0.0], [1, 0, 0], [0, 1, 0], 9.0)
    floors = [_recording(registrar, [hall], truth, 40 + i) for i in range(18)]
    start = truth.copy()
    start[:3, 3] += [0.02, -0.02, 0.01]
    alone = refine_extrinsic(start, [corner])
    joint = refine_extrinsic(start, [corner, *floors])
    rot, trans = relative_motion(joint.T_parent_child, truth)
    assert rot < 0.1 and trans < 0.005, (rot, trans)
    assert joint.translation_sigma_m <= 1.5 * alone.translation_sigma_m
    # The share of the walls is below the threshold here: the count of matches facing the
    # weakest way holds the fit.
    walls = sum(np.abs(p.levels[0][:, 2]) > 0.05 for _, p in [corner]).sum()
    matches = sum(len(p.levels[0]) for _, p in [corner, *floors])
    assert walls / 2 / matches < MIN_NORMAL_EIGENVALUE
    with pytest.raises(InputError, match='face too few ways'):
        refine_extrinsic(start, floors)


def test_joint_refinement_refuses_a_start_with_no_overlap():
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.core.extrinsics import refine_extrinsic

    registrar = Registrar(RegistrarConfig())
    truth = _T([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    recording = _recording(registrar, [FLOOR, WALL_X, WALL_Y], truth, 3)
    far = _T([0.0, 0.0, 0.0], [5.0, 5.0, 5.0])
    with pytest.raises(InputError, match='no correspondences'):
        refine_extrinsic(far, [recording])
    with pytest.raises(InputError, match='no recordings'):
        refine_extrinsic(truth, [])


def test_two_registrations_that_disagree_are_not_averaged(caplog):
    """Two samples 30 deg and 0.4 m apart were both kept (the gates of two are 1.25 times
    their gap) and averaged into a pose neither supports; the joint fit started there."""
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.core.extrinsics import Calibrator

    truth = _T([3.0, -2.0, 20.0], [0.15, -0.05, -0.1])
    wrong = _T([30.0, 0.0, 0.0], [0.4, 0.0, 0.0]) @ truth
    with pytest.raises(InputError, match='two registrations disagree by 30.00 deg'):
        average_extrinsic([truth, wrong])
    close = _noisy(truth, 2, 0.3, 0.005, seed=3)
    assert average_extrinsic(close).used.all()          # two that agree: averaged
    registrar = Registrar(RegistrarConfig())
    place = _recording(registrar, [FLOOR, WALL_X, WALL_Y], truth, 5)
    calibrator = Calibrator(0.05, min_samples=2)
    calibrator.add(*place, truth)
    calibrator.add(*place, wrong)
    with pytest.raises(InputError, match='disagree'):
        calibrator.estimate()                          # nothing else to start from
    guess = truth.copy()
    guess[:3, 3] += [0.03, 0.0, 0.0]
    with caplog.at_level('WARNING', logger='cross_pcr_ros.core.extrinsics'):
        calibration = calibrator.estimate(guess)
    assert calibration.start == 'guess' and calibration.average is None
    assert 'not averaged' in caplog.text
    rot, trans = relative_motion(calibration.T_parent_child, truth)
    assert rot < 0.1 and trans < 0.005


def test_calibrator_averages_then_fits_and_says_where_it_started():
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.core.extrinsics import Calibrator

    registrar = Registrar(RegistrarConfig())
    truth = _T([3.0, -2.0, 20.0], [0.15, -0.05, -0.1])
    recordings = [_recording(registrar, planes, truth, seed) for seed, planes in
                  enumerate([[FLOOR, WALL_X], [FLOOR, WALL_Y], [FLOOR, WALL_X, WALL_Y]])]
    guess = _T([1.0, -1.0, 1.5], [0.0, 0.0, 0.0]) @ truth
    calibrator = Calibrator(0.05, min_samples=2, max_recordings=3)
    assert calibrator.estimate(guess) is None                  # nothing recorded yet
    calibrator.add(*recordings[0], None)                       # rejected: still fitted
    calibrator.add(*recordings[1], _noisy(truth, 1, 0.3, 0.01, seed=7)[0])
    first = calibrator.estimate(guess)
    assert first.start == 'guess' and first.average is None
    assert calibrator.estimate() is None                       # one accepted, no guess
    calibrator.add(*recordings[2], _noisy(truth, 1, 0.3, 0.01, seed=8)[0])
    second = calibrator.estimate(guess)
    assert second.start == 'average' and second.average.num_samples == 2
    assert len(second.joint.correspondences) == 3 == len(calibrator)
    rot, trans = relative_motion(second.T_parent_child, truth)
    assert rot < 0.1 and trans < 0.005
    # Kept without descriptors (the joint fit reads the geometry), sharing the geometry.
    assert recordings[2][0].features is not None
    kept_child, kept_parent, _ = calibrator.recordings[2]
    assert kept_child.features is None and kept_parent.features is None
    assert kept_child.levels[0] is recordings[2][0].levels[0]
    assert registrar.can_use(kept_child) and registrar.can_use(kept_parent)
    calibrator.add(*recordings[0], None)                       # the cap drops the oldest
    assert len(calibrator) == 3 and calibrator.num_accepted == 2
    assert Calibrator(0.05, joint=False, min_samples=2).estimate(guess) is None
    # A start the fit has to move far is not trusted (here: a 2.1 deg turn, 1 deg allowed).
    wary = Calibrator(0.05, max_turn_deg=1.0)
    wary.add(*recordings[2], None)
    with pytest.raises(InputError, match='moved its start'):
        wary.estimate(guess)
    calibrator.clear()
    assert len(calibrator) == 0
    # NaN limits would turn that check off (nothing compares greater than NaN).
    for bad in ({'max_turn_deg': math.nan}, {'max_shift_m': math.nan}, {'max_shift_m': -1.0}):
        with pytest.raises(InputError, match='must be a number >= 0'):
            Calibrator(0.05, **bad)
    free = Calibrator(0.05, max_turn_deg=math.inf, max_shift_m=math.inf)   # no limit
    free.add(*recordings[2], None)
    assert free.estimate(guess).start == 'guess'


def test_jackknife_sees_the_scatter_between_recordings():
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.core.extrinsics import jackknife_extrinsic, refine_extrinsic

    registrar = Registrar(RegistrarConfig())
    truth = _T([3.0, -2.0, 20.0], [0.15, -0.05, -0.1])
    # Each place sees the wall x = 2 shifted by its own bias along x (a systematic error of
    # that recording); the joint fit averages them, and their scatter is what the jackknife
    # must report: for a mean of n, the sample deviation over sqrt(n). (Biases well inside the
    # kernel's scale, 0.017 m at the 0.05 m gate, where the fit is a mean; larger ones are
    # down-weighted and the jackknife rightly grows.)
    biases = [-0.0025, 0.0, 0.0025, 0.005, -0.005]
    recordings = []
    for k, b in enumerate(biases):
        rng = np.random.default_rng(10 + k)
        planes = [FLOOR, WALL_X, WALL_Y]
        parent = np.concatenate([_plane_points(rng, *plane, 3000) for plane in planes])
        seen = np.concatenate([_plane_points(rng, *plane, 6000)
                               + np.array([b, 0.0, 0.0]) * (plane is WALL_X) for plane in planes])
        child = (seen - truth[:3, 3]) @ truth[:3, :3]
        recordings.append((registrar.prepare(child.astype(np.float32)),
                           registrar.prepare(parent.astype(np.float32))))
    joint = refine_extrinsic(truth, recordings, gates_m=(0.1, 0.05))
    assert joint.jackknife_covariance is None and joint.translation_jackknife_m is None
    joint = jackknife_extrinsic(joint, recordings, gate_m=0.05)
    expected = np.std(biases, ddof=1) / math.sqrt(len(biases))
    assert joint.translation_jackknife_m == pytest.approx(expected, rel=0.25)
    assert joint.translation_sigma_m < expected / 5         # the Hessian cannot see it
    cov = joint.jackknife_covariance
    assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > -1e-15
    with pytest.raises(InputError, match='at least 3 recordings'):
        jackknife_extrinsic(joint, recordings[:2], gate_m=0.05)


def test_weights_count_in_the_spread_and_its_standard_error():
    # Zero-weight samples shape nothing: the estimate's counts, spreads and standard errors are
    # those of the weighted samples alone.
    Ts = _noisy(TRUTH, 4, 0.05, 0.001, seed=3)
    weighted = average_extrinsic(Ts, weights=[1, 1, 0, 0])
    alone = average_extrinsic(Ts[:2])
    assert weighted.num_samples == 4 and weighted.num_used == 2 == alone.num_used
    np.testing.assert_allclose(weighted.T_parent_child, alone.T_parent_child, atol=1e-12)
    for name in ('rotation_spread_deg', 'translation_spread_m', 'rotation_standard_error_deg',
                 'translation_standard_error_m'):
        assert getattr(weighted, name) == pytest.approx(getattr(alone, name), rel=1e-9), name
    # Unequal weights: the effective count (sum w)^2 / sum w^2 = 25 / 11 of three samples.
    uneven = average_extrinsic(Ts[:3], weights=[3, 1, 1])
    w = np.array([3.0, 1.0, 1.0])
    _, trans = relative_motion(uneven.T_parent_child, Ts[:3])
    spread = math.sqrt(w @ trans ** 2 / w.sum())
    assert uneven.translation_spread_m == pytest.approx(spread, rel=1e-9)
    assert uneven.translation_standard_error_m == pytest.approx(
        spread / math.sqrt(25 / 11 - 1), rel=1e-9)


def test_recordings_that_leave_a_direction_free_are_refused(caplog):
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.core.extrinsics import (Calibrator, JointRefinement, refine_extrinsic)

    registrar = Registrar(RegistrarConfig())
    truth = _T([3.0, -2.0, 20.0], [0.15, -0.05, -0.1])
    floor_only = [_recording(registrar, [FLOOR], truth, seed) for seed in (20, 21)]
    # A floor seen alone: its two slides and its turn change no residual.
    with pytest.raises(InputError, match='do not constrain the extrinsic'):
        refine_extrinsic(truth, floor_only, gates_m=(0.1, 0.05))
    # Also with the noise of real depth, whose normals tilt by tenths of a degree and so seem to
    # hold the slides a little (the normal matrix is then far from singular).
    rng = np.random.default_rng(23)
    noisy = []
    for _ in range(2):
        parent = _plane_points(rng, *FLOOR, 3000)
        seen = _plane_points(rng, *FLOOR, 6000) + rng.normal(scale=0.005, size=(6000, 3))
        child = (seen - truth[:3, 3]) @ truth[:3, :3]
        noisy.append((registrar.prepare(child.astype(np.float32)),
                      registrar.prepare(parent.astype(np.float32))))
    cos = np.abs(noisy[0][0].normals @ (truth[:3, :3].T @ [0, 0, 1]))
    assert np.median(np.degrees(np.arccos(np.minimum(cos, 1.0)))) > 0.1
    with pytest.raises(InputError, match='face too few ways'):
        refine_extrinsic(truth, noisy, gates_m=(0.1, 0.05))
    # With a place that sees three ways the fit stands; the jackknife, which must fit without
    # that place, cannot, and is left out with a warning instead of failing the extrinsic.
    corner = _recording(registrar, [FLOOR, WALL_X, WALL_Y], truth, 22)
    calibrator = Calibrator(0.05, jackknife=True)
    for recording in (corner, *floor_only):
        calibrator.add(*recording, None)
    calibration = calibrator.estimate(truth)
    rot, trans = relative_motion(calibration.T_parent_child, truth)
    assert rot < 0.1 and trans < 0.005
    assert calibration.joint.jackknife_covariance is None
    assert calibration.joint.rotation_jackknife_deg is None
    # Two recordings are too few for a jackknife: left out, and said.
    calibrator = Calibrator(0.05, jackknife=True)
    for recording in (corner, _recording(registrar, [FLOOR, WALL_X, WALL_Y], truth, 24)):
        calibrator.add(*recording, None)
    with caplog.at_level('WARNING', logger='cross_pcr_ros.core.extrinsics'):
        calibration = calibrator.estimate(truth)
    assert calibration.joint.jackknife_covariance is None
    assert any('needs 3 recordings, there are 2' in r.getMessage() for r in caplog.records)
    # A covariance that is not finite reads as an unbounded sigma, not an error.
    blind = JointRefinement(np.eye(4), np.full((6, 6), np.inf), np.zeros(1, int), 0.0, 1)
    assert blind.rotation_sigma_deg == math.inf and blind.translation_sigma_m == math.inf


def test_the_kept_samples_are_those_the_gates_about_the_mean_keep():
    """The first round gates about the medoid: when it kept every sample the loop used to stop
    there, with gates measured about another pose than the mean it returned (a slid sample
    could stay in that the gates about the mean drop)."""
    rng = np.random.default_rng(0)
    for trial in range(300):
        n = int(rng.integers(3, 9))
        Ts = np.repeat(np.eye(4)[None], n, axis=0)
        Ts[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=np.radians(2), size=(n, 3))
                                             ).as_matrix()
        Ts[:, :3, 3] = rng.normal(scale=0.03, size=(n, 3))
        Ts[0, :3, 3] += rng.normal(scale=0.1, size=3) * rng.integers(0, 2)
        est = average_extrinsic(Ts)
        rot, trans = relative_motion(est.T_parent_child, Ts)
        rot_gate = max(1.0, 2.5 * float(np.median(rot[est.used])))
        trans_gate = max(0.02, 2.5 * float(np.median(trans[est.used])))
        assert (est.rotation_gate_deg, est.translation_gate_m) == pytest.approx(
            (rot_gate, trans_gate), rel=1e-9), trial
        np.testing.assert_array_equal((rot <= rot_gate) & (trans <= trans_gate), est.used,
                                      err_msg=str(trial))


def test_rounds_that_swing_between_two_kept_sets_stop_on_the_heavier_one():
    """Seven agreeing samples where gating about the mean of all seven keeps five and gating
    about the mean of those five keeps all seven: the loop used to swing between the two until
    its cap and return whichever set the cap's parity gave (answers 0.4 deg and 2.4 mm apart).
    It stops at the repeat, keeps the heavier set (all seven), and reports the gates about the
    mean it returns."""
    rng = np.random.default_rng(1)
    for _ in range(5361):   # the 5361st set of this random sequence is such a case
        n = int(rng.integers(3, 10))
        Ts = np.repeat(np.eye(4)[None], n, axis=0)
        Ts[:, :3, :3] = Rotation.from_rotvec(rng.normal(
            scale=np.radians(rng.uniform(0.3, 4)), size=(n, 3))).as_matrix()
        Ts[:, :3, 3] = rng.normal(scale=rng.uniform(0.005, 0.05), size=(n, 3))
    assert n == 7
    # The swing itself, by hand: the gates about the mean of all keep five, and back.
    def gated(kept):
        mean = mean_transform(Ts[kept])
        rot, trans = relative_motion(mean, Ts)
        rot_gate = max(1.0, 2.5 * float(np.median(rot[kept])))
        trans_gate = max(0.02, 2.5 * float(np.median(trans[kept])))
        return (rot <= rot_gate) & (trans <= trans_gate), (rot_gate, trans_gate)

    every = np.ones(7, bool)
    five, _ = gated(every)
    assert five.sum() == 5 and gated(five)[0].all()
    answers = [average_extrinsic(Ts, max_iterations=k) for k in (3, 4, 20, 21)]
    for est in answers:
        assert est.used.all()
        np.testing.assert_array_equal(est.T_parent_child, answers[0].T_parent_child)
        np.testing.assert_allclose(est.T_parent_child, mean_transform(Ts), atol=1e-12)
        assert (est.rotation_gate_deg, est.translation_gate_m) == pytest.approx(
            gated(every)[1], rel=1e-9)


def test_zero_weight_samples_neither_start_nor_gate_the_mean():
    """A sample of weight zero is reported on, never counted: with five of them, noisier than
    the rest, the estimate is the one of the weighted samples alone."""
    rng = np.random.default_rng(0)
    for trial in range(100):
        good = _noisy(TRUTH, 5, 0.3, 0.01, seed=trial)
        slid = TRUTH.copy()
        slid[:3, 3] += rng.normal(scale=0.06, size=3)
        ignored = _noisy(TRUTH, 5, 0.3, 0.01 * rng.uniform(2, 5), seed=1000 + trial)
        samples = np.concatenate([good, slid[None], ignored])
        weighted = average_extrinsic(samples, weights=[1.0] * 6 + [0.0] * 5)
        alone = average_extrinsic(samples[:6])
        np.testing.assert_allclose(weighted.T_parent_child, alone.T_parent_child, atol=1e-12,
                                   err_msg=str(trial))
        np.testing.assert_array_equal(weighted.used[:6], alone.used, err_msg=str(trial))
        assert (weighted.rotation_gate_deg, weighted.translation_gate_m) == pytest.approx(
            (alone.rotation_gate_deg, alone.translation_gate_m), rel=1e-12)


def test_one_dominant_weight_gives_no_standard_error():
    """Kish's effective count of weights (1e9, 1e-9, 1e-9) rounds to 1: one sample in effect,
    whose mean has no standard error (it was a division by zero)."""
    steps = [np.eye(4) for _ in range(3)]
    steps[1][0, 3], steps[2][1, 3] = 1e-3, 1e-3
    average = average_extrinsic(steps, weights=[1e9, 1e-9, 1e-9])
    assert average.rotation_standard_error_deg is None
    assert average.translation_standard_error_m is None
    even = average_extrinsic(steps)
    assert even.translation_standard_error_m > 0


def test_a_recording_of_the_same_place_is_told_from_one_of_another():
    """Calibrator.same_place: a still rig's second recording (its own noise, and another
    random choice of the dense cap, here 1500 points) repeats the place; the next place does
    not, nor the rig moved by a step, though its camera slides along what it sees."""
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.core.extrinsics import Calibrator
    from cross_pcr_ros.data.synthetic import make_rig_recordings, voxel_downsample

    registrar = Registrar(RegistrarConfig().replace(**{'pyramid.max_dense_points': 1500}))
    recordings = make_rig_recordings(3, 2)
    noise = np.random.default_rng(1)

    def place(rec, shift=np.zeros(3), jitter=0.0):
        camera = voxel_downsample(rec.source, 0.02)
        camera = camera + noise.normal(scale=jitter, size=camera.shape) if jitter else camera
        # The rig moved by `shift` (camera axes): the camera's and the LiDAR's points move the
        # other way, in their own frames.
        T = rec.T_target_source
        scan = rec.target - T[:3, :3] @ shift
        frame = registrar.prepare(camera - shift, viewpoint=np.zeros(3), apply_range_gate=True,
                                  up=None)
        assert len(frame.dense) == 1500      # capped: a random choice of its voxels
        return frame, registrar.prepare(scan)

    calibrator = Calibrator(0.05)
    first = place(recordings[0])
    assert calibrator.same_place(*first) is None      # nothing recorded yet
    calibrator.add(*first, None)
    assert calibrator.same_place(*place(recordings[0], jitter=0.005)) == 0
    assert calibrator.same_place(*place(recordings[1])) is None
    assert calibrator.same_place(*place(recordings[0], shift=np.array([0.3, 0.0, 0.0]))) is None
    # A place taken again: the recording is put in the earlier one's place.
    again = place(recordings[0], jitter=0.005)
    calibrator.retake(0, *again, recordings[0].T_target_source)
    assert len(calibrator) == 1 and calibrator.num_accepted == 1
