"""Registration metrics against analytic truth."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core.errors import InputError
from cross_pcr_ros.evaluation import metrics


def _rigid(rotvec_deg=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


@pytest.mark.parametrize('angle', [0.0, 0.5, 1.0, 15.0, 30.0, 90.0, 135.0, 179.0, 180.0])
def test_rotation_error_is_the_relative_angle(angle):
    rng = np.random.default_rng(int(angle * 10))
    R_gt = Rotation.random(random_state=rng).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    delta = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix()
    R_est = R_gt @ delta
    assert metrics.rotation_error_deg(R_est, R_gt) == pytest.approx(angle, abs=1e-5)
    assert metrics.rotation_error_deg(R_gt, R_est) == pytest.approx(angle, abs=1e-5)
    assert metrics.rotation_error_deg(delta @ R_gt, R_gt) == pytest.approx(angle, abs=1e-5)


def test_rotation_error_clips_round_off():
    R = np.eye(3) * (1.0 + 1e-12)
    assert metrics.rotation_error_deg(R, np.eye(3)) == 0.0
    assert math.isfinite(metrics.rotation_error_deg(-np.eye(3) * (1.0 + 1e-12), np.eye(3)))


def test_rotation_error_of_a_nearly_rigid_ground_truth_stays_small():
    # A ground truth rigid to 2e-4 only (a 3DMatch file's round-off): the arccos of the trace
    # reads about a degree between it and itself; the angle of its skew part does not.
    rng = np.random.default_rng(3)
    R = Rotation.random(random_state=rng).as_matrix() + rng.normal(scale=1e-4, size=(3, 3))
    assert np.abs(R @ R.T - np.eye(3)).max() > 1e-4
    cos = (np.trace(R.T @ R) - 1.0) / 2.0
    assert np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) > 0.2   # what the old form gave
    assert metrics.rotation_error_deg(R, R) < 0.05


def test_a_time_unknown_is_left_out_of_the_median():
    summary = metrics.summarize([True, False, True], [0.5, 0.0, 0.5], [1.0, math.nan, 2.0],
                                [0.1, math.nan, 0.1], [1.0, math.nan, 3.0])
    assert summary.median_time_s == 2.0
    nothing = metrics.summarize([False], [0.0], [math.nan], [math.nan], [math.nan])
    assert math.isnan(nothing.median_time_s)


def test_translation_error_is_euclidean():
    assert metrics.translation_error([1.0, 2.0, 3.0], [4.0, 6.0, 3.0]) == pytest.approx(5.0)
    assert metrics.translation_error(np.zeros(3), np.zeros((3, 1))) == 0.0


def test_transform_errors_split_rotation_and_translation():
    T_gt = _rigid((10.0, -20.0, 5.0), (1.0, 2.0, 3.0))
    T_est = T_gt.copy()
    T_est[:3, :3] = T_gt[:3, :3] @ Rotation.from_euler('z', 7.0, degrees=True).as_matrix()
    T_est[:3, 3] += [0.0, 0.3, 0.4]
    re, te = metrics.transform_errors(T_est, T_gt)
    assert re == pytest.approx(7.0, abs=1e-6)
    assert te == pytest.approx(0.5, abs=1e-9)


def test_wrong_shapes_raise_input_error():
    with pytest.raises(InputError, match='R_est'):
        metrics.rotation_error_deg(np.eye(4), np.eye(3))
    with pytest.raises(InputError, match='t_gt'):
        metrics.translation_error(np.zeros(3), np.zeros(2))
    with pytest.raises(InputError, match='src_corr'):
        metrics.inlier_ratio(np.zeros((4, 2)), np.zeros((4, 3)), np.eye(4))
    with pytest.raises(InputError, match='differ in length'):
        metrics.inlier_ratio(np.zeros((4, 3)), np.zeros((5, 3)), np.eye(4))


def test_inlier_ratio_counts_known_inliers():
    rng = np.random.default_rng(1)
    T_gt = _rigid((0.0, 30.0, 60.0), (0.5, -1.0, 2.0))
    src = rng.uniform(-2.0, 2.0, size=(200, 3))
    tgt = metrics.transform_points(T_gt, src)
    # 74 inliers: residual 0.05 m; 126 outliers: residual 0.5 m, in random directions.
    direction = rng.normal(size=(200, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    residual = np.where(np.arange(200) < 74, 0.05, 0.5)
    order = rng.permutation(200)
    tgt_noisy = tgt + direction * residual[order, None]
    assert metrics.inlier_ratio(src, tgt_noisy, T_gt) == pytest.approx(0.37)
    assert metrics.inlier_ratio(src, tgt_noisy, T_gt, threshold=0.6) == 1.0
    assert metrics.inlier_ratio(src, tgt_noisy, T_gt, threshold=0.01) == 0.0
    assert metrics.inlier_ratio(src, tgt, np.eye(4)) < 0.1


def test_inlier_ratio_of_no_correspondences_is_zero():
    assert metrics.inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), np.eye(4)) == 0.0


def test_alignment_rmse_analytic():
    rng = np.random.default_rng(2)
    points = rng.normal(size=(500, 3))
    T_gt = _rigid((5.0, 5.0, 5.0), (1.0, 0.0, 0.0))
    shifted = T_gt.copy()
    shifted[:3, 3] += [0.0, 0.12, -0.16]
    assert metrics.alignment_rmse(points, shifted, T_gt) == pytest.approx(0.2)
    # Points on a unit circle about the z axis, rotated by theta about z: chord 2 sin(theta / 2).
    phi = rng.uniform(0.0, 2.0 * np.pi, size=100)
    circle = np.stack([np.cos(phi), np.sin(phi), rng.uniform(-1, 1, size=100)], axis=1)
    theta = np.radians(20.0)
    rmse = metrics.alignment_rmse(circle, _rigid((0.0, 0.0, 20.0)), np.eye(4))
    assert rmse == pytest.approx(2.0 * np.sin(theta / 2.0))
    assert math.isnan(metrics.alignment_rmse(np.zeros((0, 3)), np.eye(4), np.eye(4)))


def test_success_criteria():
    assert metrics.is_success(14.9, 0.29)
    assert not metrics.is_success(15.0, 0.1)
    assert not metrics.is_success(1.0, 0.3)
    assert not metrics.is_success(math.nan, math.nan)
    assert metrics.is_success(40.0, 2.0, rmse=0.19, criterion='rmse')
    assert not metrics.is_success(0.0, 0.0, rmse=0.2, criterion='rmse')
    assert metrics.is_success(4.0, 0.09, max_rotation_error_deg=5.0, max_translation_error=0.1)
    with pytest.raises(InputError):
        metrics.is_success(0.0, 0.0, criterion='rmse')
    with pytest.raises(InputError, match='unknown success criterion'):
        metrics.is_success(0.0, 0.0, criterion='bogus')


def test_recall_helpers():
    assert metrics.registration_recall([True, False, True, True]) == 0.75
    assert math.isnan(metrics.registration_recall([]))
    # IR must exceed 5 %: exactly 5 % does not count; nan (unknown) is ignored.
    assert metrics.feature_matching_recall([0.05, 0.051, 0.9, 0.0, math.nan]) == 0.5
    assert metrics.feature_matching_recall([0.2, 0.4], threshold=0.3) == 0.5


def test_summarize_by_hand():
    summary = metrics.summarize(
        success=[True, True, False, False],
        inlier_ratios=[0.5, 0.3, 0.02, 0.1],
        rotation_errors=[2.0, 4.0, 90.0, math.nan],
        translation_errors=[0.1, 0.2, 3.0, math.nan],
        times_s=[1.0, 3.0, 2.0, 10.0],
        accepted=[True, False, True, False])
    assert summary.num_pairs == 4
    assert summary.num_successes == 2
    assert summary.registration_recall == 0.5
    assert summary.inlier_ratio == pytest.approx(0.23)
    assert summary.feature_matching_recall == 0.75
    assert summary.rotation_error_deg == pytest.approx(3.0)
    assert summary.translation_error == pytest.approx(0.15)
    assert summary.median_time_s == 2.5
    assert summary.num_accepted == 2
    assert summary.acceptance_precision == 0.5
    # Right twice, but accepted only once of the two: RR 50 %, accepted and right 25 %.
    assert summary.num_accepted_right == 1 and summary.accepted_recall == 0.25
    assert 'RR  50.0%' in str(summary)


def test_summarize_without_successes_or_verdicts():
    summary = metrics.summarize([False], [math.nan], [100.0], [5.0], [0.5], [None])
    assert summary.num_accepted is None
    assert 'no self-check' in str(summary)
    assert math.isnan(summary.rotation_error_deg)
    assert math.isnan(summary.acceptance_precision)
    d = summary.to_dict()
    assert d['rotation_error_deg'] is None and d['inlier_ratio'] is None
    assert d['num_accepted'] is None and d['num_accepted_right'] is None
    assert math.isnan(summary.accepted_recall)
    assert metrics.summarize([True], [0.5], [1.0], [0.1], [1.0], [False]).num_accepted == 0
    assert d['registration_recall'] == 0.0
    with pytest.raises(InputError):
        metrics.summarize([True], [0.1, 0.2], [1.0], [0.1], [1.0])


@pytest.mark.parametrize('successes, trials', [(14, 20), (0, 20), (20, 20), (1, 3), (7, 9)])
@pytest.mark.parametrize('confidence', [0.95, 0.8])
def test_wilson_interval_matches_scipy(successes, trials, confidence):
    from scipy.stats import binomtest

    reference = binomtest(successes, trials).proportion_ci(confidence, method='wilson')
    low, high = metrics.wilson_interval(successes, trials, confidence)
    assert low == pytest.approx(reference.low, abs=1e-9)
    assert high == pytest.approx(reference.high, abs=1e-9)
    assert 0.0 <= low <= successes / trials <= high <= 1.0


def test_wilson_interval_rejects_impossible_counts():
    for args in ((3, 2), (-1, 5), (0, 0), (1, 2, 1.0), (1, 2, 0.0)):
        with pytest.raises(InputError):
            metrics.wilson_interval(*args)


def test_a_summary_without_successes_prints_no_nan():
    text = str(metrics.summarize([False], [0.0], [170.0], [3.0], [1.5], [False]))
    assert 'nan' not in text.lower() and 'RE n/a deg' in text and 'TE n/a m' in text
    assert 'median time 1.50 s' in text
    assert 'median time n/a s' in str(metrics.summarize([], [], [], [], [], None))


def test_overlap_matches_a_brute_force_count():
    """Against every pairwise distance, on a source larger than the stride's sample (the
    stride keeps every third point here) and with non-finite points left out."""
    rng = np.random.default_rng(3)
    source = rng.uniform(-1.0, 1.0, size=(3 * metrics.OVERLAP_SAMPLES - 1, 3))
    target = rng.uniform(-1.0, 1.0, size=(2000, 3))
    target[5] = np.nan
    T = _rigid((0.0, 0.0, 30.0), (0.2, 0.0, 0.0))
    sample = source[::3]
    moved = sample @ T[:3, :3].T + T[:3, 3]
    finite = target[np.isfinite(target).all(axis=1)]
    nearest = np.sqrt(((moved[:, None, :] - finite[None]) ** 2).sum(-1)).min(axis=1)
    assert metrics.overlap(source, target, T, 0.08) == pytest.approx(np.mean(nearest < 0.08))
    assert math.isnan(metrics.overlap(np.zeros((0, 3)), target, T))


def test_overlap_of_several_transforms_is_that_of_each():
    rng = np.random.default_rng(4)
    source = rng.uniform(-1.0, 1.0, size=(800, 3))
    target = rng.uniform(-3.0, 3.0, size=(5000, 3))
    transforms = np.stack([_rigid((0.0, 0.0, a), (a / 100, 0.0, 0.0)) for a in (0.0, 40.0, 200.0)])
    assert metrics.overlap(source, target, transforms, 0.1) == [
        metrics.overlap(source, target, T, 0.1) for T in transforms]
    # A source mapped where no target point lies overlaps 0, not nan.
    far = _rigid(t=(100.0, 0.0, 0.0))
    assert metrics.overlap(source, target, far) == 0.0
