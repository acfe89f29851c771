"""Registration metrics (numpy), with the names and units of the Cross-PCR paper.

Per pair:

- RE, :func:`rotation_error_deg`: ``arccos((tr(R_est^T R_gt) - 1) / 2)`` [deg];
- TE, :func:`translation_error`: ``|t_est - t_gt|`` [m];
- IR, :func:`inlier_ratio`: fraction of correspondences whose residual under the ground truth is
  below 0.1 m;
- :func:`alignment_rmse`: RMSE between the source points mapped by the ground truth and by the
  estimate [m] (the same-source success criterion);
- :func:`overlap`: the share of the source that a transform puts within 0.1 m of the target
  (a check of a manifest's ground truth, not a score of a method).

A pair is a success (:func:`is_success`) under the cross-source criterion when RE < 15 deg and
TE < 0.3 m (the default), or under the same-source criterion when the RMSE is below 0.2 m.

Over a benchmark (:func:`summarize`): RR, the fraction of successful pairs; IR, the mean inlier
ratio; FMR, the fraction of pairs with IR > 5 %; RE and TE as means over the successful pairs;
the median time; and the acceptance precision, the fraction of results the registrar accepted that
are successes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import math
from statistics import NormalDist
from typing import Any, Sequence

import numpy as np

from ..core.errors import InputError
from ..core.geometry import rotation_angle_deg

#: Success criteria understood by :func:`is_success`.
CROSS_SOURCE = 'cross_source'
RMSE = 'rmse'
SUCCESS_CRITERIA = (CROSS_SOURCE, RMSE)

#: Paper thresholds.
MAX_ROTATION_ERROR_DEG = 15.0
MAX_TRANSLATION_ERROR = 0.3
MAX_RMSE = 0.2
INLIER_THRESHOLD = 0.1
FMR_THRESHOLD = 0.05
#: Source points that :func:`overlap` compares at most (an even stride through the cloud).
OVERLAP_SAMPLES = 5000


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic angle between two rotations.

    :param R_est: (3, 3) estimated rotation.
    :param R_gt: (3, 3) ground-truth rotation.
    :returns: the angle of ``M = R_est^T R_gt`` in degrees, in [0, 180], as
        ``atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2)``: for rotations the same as
        ``arccos((tr M - 1) / 2)``, but well conditioned at small angles, where a ground truth
        that is rigid to 1e-4 only would move the arccos form by a degree.
    """
    R_est = _matrix('R_est', R_est, 3)
    R_gt = _matrix('R_gt', R_gt, 3)
    return float(rotation_angle_deg(R_est.T @ R_gt))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Euclidean distance between two translations.

    :param t_est: (3,) estimated translation [m].
    :param t_gt: (3,) ground-truth translation [m].
    :returns: ``|t_est - t_gt|`` [m].
    """
    t_est = _vector('t_est', t_est)
    t_gt = _vector('t_gt', t_gt)
    return float(np.linalg.norm(t_est - t_gt))


def transform_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """Rotation and translation error of an estimated ``T_target_source``.

    :param T_est: (4, 4) estimated transform, source to target frame.
    :param T_gt: (4, 4) ground-truth transform, source to target frame.
    :returns: ``(RE [deg], TE [m])``.
    """
    T_est = _matrix('T_est', T_est, 4)
    T_gt = _matrix('T_gt', T_gt, 4)
    return (rotation_error_deg(T_est[:3, :3], T_gt[:3, :3]),
            translation_error(T_est[:3, 3], T_gt[:3, 3]))


def inlier_ratio(src_corr: np.ndarray, tgt_corr: np.ndarray, T_gt: np.ndarray,
                 threshold: float = INLIER_THRESHOLD) -> float:
    """Fraction of correspondences that the ground truth maps within ``threshold``.

    Correspondence ``k`` is an inlier when ``|R_gt src_corr[k] + t_gt - tgt_corr[k]| < threshold``.

    :param src_corr: (K, 3) source ends, source frame [m].
    :param tgt_corr: (K, 3) target ends, target frame [m].
    :param T_gt: (4, 4) ground-truth ``T_target_source``.
    :param threshold: inlier residual bound [m].
    :returns: IR in [0, 1]; 0 when there are no correspondences.
    """
    src = _points('src_corr', src_corr)
    tgt = _points('tgt_corr', tgt_corr)
    if len(src) != len(tgt):
        raise InputError(f'src_corr and tgt_corr differ in length: {len(src)} vs {len(tgt)}')
    if len(src) == 0:
        return 0.0
    residual = np.linalg.norm(transform_points(T_gt, src) - tgt, axis=1)
    return float(np.mean(residual < threshold))


def alignment_rmse(points_source: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """RMSE between source points mapped by the estimate and by the ground truth.

    :param points_source: (N, 3) source points, source frame [m].
    :param T_est: (4, 4) estimated ``T_target_source``.
    :param T_gt: (4, 4) ground-truth ``T_target_source``.
    :returns: ``sqrt(mean_i |T_est p_i - T_gt p_i|^2)`` [m]; ``nan`` for an empty cloud.
    """
    points = _points('points_source', points_source)
    if len(points) == 0:
        return math.nan
    diff = transform_points(T_est, points) - transform_points(T_gt, points)
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))


def overlap(points_source: np.ndarray, points_target: np.ndarray, T: np.ndarray,
            threshold: float = INLIER_THRESHOLD) -> float | list[float]:
    """Share of the source points that ``T`` maps within ``threshold`` of a target point.

    :param points_source: (N, 3) source points, source frame [m]; at most
        :data:`OVERLAP_SAMPLES` of them are compared, an even stride through the cloud.
    :param points_target: (M, 3) target points, target frame [m]. Non-finite points of
        either cloud are left out, and so are the target points beyond ``threshold`` of the
        box the mapped source spans (a large map is searched near the source only).
    :param T: (4, 4) ``T_target_source``, or (K, 4, 4) transforms, compared over the same
        target points.
    :param threshold: distance bound [m].
    :returns: the share in [0, 1] (a list of K shares for K transforms); ``nan`` when either
        cloud is empty.
    """
    from scipy.spatial import cKDTree

    many = np.ndim(T) == 3
    transforms = [_matrix('T', t, 4) for t in (T if many else [T])]
    source = _points('points_source', points_source)
    target = _points('points_target', points_target)
    source = source[np.isfinite(source).all(axis=1)]
    target = target[np.isfinite(target).all(axis=1)]
    if len(source) == 0 or len(target) == 0:
        return [math.nan] * len(transforms) if many else math.nan
    source = source[::-(-len(source) // OVERLAP_SAMPLES)]
    moved = [transform_points(t, source) for t in transforms]
    lo = np.min([m.min(axis=0) for m in moved], axis=0) - threshold
    hi = np.max([m.max(axis=0) for m in moved], axis=0) + threshold
    near = target[((target >= lo) & (target <= hi)).all(axis=1)]
    if len(near) == 0:
        shares = [0.0] * len(moved)
    else:
        tree = cKDTree(near)
        shares = [float(np.mean(tree.query(m, distance_upper_bound=threshold)[0] < threshold))
                  for m in moved]
    return shares if many else shares[0]


def is_success(rotation_error: float, translation_error: float, *, rmse: float | None = None,
               criterion: str = CROSS_SOURCE,
               max_rotation_error_deg: float = MAX_ROTATION_ERROR_DEG,
               max_translation_error: float = MAX_TRANSLATION_ERROR,
               max_rmse: float = MAX_RMSE) -> bool:
    """Whether a registration counts towards the registration recall.

    :param rotation_error: RE [deg] (``nan`` when the pair produced no transform).
    :param translation_error: TE [m].
    :param rmse: :func:`alignment_rmse` [m]; needed by the ``rmse`` criterion.
    :param criterion: ``cross_source`` (RE < 15 deg and TE < 0.3 m) or ``rmse`` (RMSE < 0.2 m).
    :returns: ``True`` on success; ``False`` when a needed error is ``nan``.
    """
    if criterion == CROSS_SOURCE:
        return bool(rotation_error < max_rotation_error_deg
                    and translation_error < max_translation_error)
    if criterion == RMSE:
        if rmse is None:
            raise InputError('the rmse success criterion needs the alignment rmse')
        return bool(rmse < max_rmse)
    raise InputError(f'unknown success criterion {criterion!r}; one of '
                     f'{", ".join(SUCCESS_CRITERIA)}')


def registration_recall(success: Sequence[bool]) -> float:
    """Fraction of successful pairs (``nan`` for no pairs)."""
    flags = np.asarray(success, dtype=bool)
    return float(flags.mean()) if flags.size else math.nan


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate, e.g. of an RR over a few pairs.

    With 20 pairs a measured 70 % is 48-85 % at 95 % confidence: differences of one or two
    pairs between methods or runs are within it.

    :param successes: successes ``k``, ``0 <= k <= trials``.
    :param trials: trials ``n`` (> 0).
    :param confidence: two-sided confidence level in (0, 1).
    :returns: ``(low, high)`` in [0, 1].
    :raises InputError: on counts or a level outside those ranges.
    """
    k, n = int(successes), int(trials)
    if n <= 0 or not 0 <= k <= n:
        raise InputError(f'wilson_interval: need 0 <= successes <= trials and trials > 0, got '
                         f'{successes} of {trials}')
    if not 0.0 < confidence < 1.0:
        raise InputError(f'wilson_interval: confidence must be in (0, 1), got {confidence}')
    z = NormalDist().inv_cdf(0.5 + confidence / 2)  # the two-sided normal quantile
    p = k / n
    denominator = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    # At k = 0 or k = n one end is the rate itself (exactly, not to the last bit).
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return low, high


def feature_matching_recall(inlier_ratios: Sequence[float],
                            threshold: float = FMR_THRESHOLD) -> float:
    """Fraction of pairs whose inlier ratio exceeds ``threshold`` (``nan`` values are ignored).

    :param inlier_ratios: (P,) per-pair IR in [0, 1].
    :param threshold: IR a pair must exceed, 0.05 in the paper.
    :returns: FMR in [0, 1]; ``nan`` when no pair has an IR.
    """
    ratios = np.asarray(inlier_ratios, dtype=float)
    ratios = ratios[np.isfinite(ratios)]
    return float(np.mean(ratios > threshold)) if ratios.size else math.nan


@dataclass(frozen=True)
class BenchmarkSummary:
    """Aggregate metrics over a set of pairs; ``nan`` where a metric has no data.

    :ivar num_pairs: number of pairs.
    :ivar num_successes: pairs meeting the success criterion.
    :ivar registration_recall: RR, ``num_successes / num_pairs``.
    :ivar inlier_ratio: IR, mean over the pairs that have one.
    :ivar feature_matching_recall: FMR, fraction of pairs with IR above ``fmr_threshold``.
    :ivar rotation_error_deg: mean RE over the successful pairs [deg].
    :ivar translation_error: mean TE over the successful pairs [m].
    :ivar median_time_s: median wall time per pair [s].
    :ivar num_accepted: pairs the method accepted (``None`` for methods without a self-check).
    :ivar acceptance_precision: fraction of accepted pairs that are successes.
    :ivar num_accepted_right: pairs the method accepted that are successes (``None`` without a
        self-check): what a user who trusts only accepted answers gets (RR counts every
        success, accepted or not).
    """

    num_pairs: int
    num_successes: int
    registration_recall: float
    inlier_ratio: float
    feature_matching_recall: float
    rotation_error_deg: float
    translation_error: float
    median_time_s: float
    num_accepted: int | None
    acceptance_precision: float
    num_accepted_right: int | None = None

    @property
    def accepted_recall(self) -> float:
        """Share of all pairs accepted and right (``nan`` without a self-check or pairs)."""
        if self.num_accepted_right is None or not self.num_pairs:
            return math.nan
        return self.num_accepted_right / self.num_pairs

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form; ``nan`` becomes ``None``."""
        return {k: _finite_or_none(v) for k, v in asdict(self).items()}

    def __str__(self) -> str:
        return (f'RR {_pct(self.registration_recall)} ({self.num_successes}/{self.num_pairs})  '
                f'IR {_pct(self.inlier_ratio)}  FMR {_pct(self.feature_matching_recall)}  '
                f'RE {_number(self.rotation_error_deg, 2)} deg  '
                f'TE {_number(self.translation_error, 3)} m  '
                f'median time {_number(self.median_time_s, 2)} s  '
                + ('no self-check' if self.num_accepted is None else
                   f'accepted {self.num_accepted} (precision '
                   f'{_pct(self.acceptance_precision)}, accepted and right '
                   f'{self.num_accepted_right})'))


def _number(value: float, digits: int) -> str:
    """``value`` with ``digits`` decimals, or ``n/a`` when it is not finite (nothing measured)."""
    return f'{value:.{digits}f}' if math.isfinite(value) else 'n/a'


def summarize(success: Sequence[bool], inlier_ratios: Sequence[float],
              rotation_errors: Sequence[float], translation_errors: Sequence[float],
              times_s: Sequence[float], accepted: Sequence[bool | None] | None = None, *,
              fmr_threshold: float = FMR_THRESHOLD) -> BenchmarkSummary:
    """Aggregate per-pair metrics.

    :param success: (P,) success flags.
    :param inlier_ratios: (P,) IR per pair (``nan`` where unknown).
    :param rotation_errors: (P,) RE [deg] (``nan`` where the pair produced no transform).
    :param translation_errors: (P,) TE [m].
    :param times_s: (P,) wall time per pair [s] (``nan`` where unknown, e.g. a baseline that
        raised: left out of the median).
    :param accepted: (P,) the method's own verdict per pair; ``None`` (or all entries ``None``)
        for methods without one.
    :param fmr_threshold: IR a pair must exceed to count towards FMR.
    """
    flags = np.asarray(success, dtype=bool)
    re = np.asarray(rotation_errors, dtype=float)
    te = np.asarray(translation_errors, dtype=float)
    times = np.asarray(times_s, dtype=float)
    ratios = np.asarray(inlier_ratios, dtype=float)
    n = len(flags)
    if not (len(re) == len(te) == len(times) == len(ratios) == n):
        raise InputError('summarize: all per-pair sequences must have the same length')
    verdict = np.zeros(n, dtype=bool)
    has_verdict = accepted is not None and any(a is not None for a in accepted)
    if accepted is not None:
        if len(accepted) != n:
            raise InputError('summarize: accepted must have one entry per pair')
        verdict = np.array([bool(a) for a in accepted], dtype=bool)
    finite_ratios = ratios[np.isfinite(ratios)]
    num_accepted = int(verdict.sum())
    return BenchmarkSummary(
        num_pairs=n,
        num_successes=int(flags.sum()),
        registration_recall=registration_recall(flags),
        inlier_ratio=float(finite_ratios.mean()) if finite_ratios.size else math.nan,
        feature_matching_recall=feature_matching_recall(ratios, fmr_threshold),
        rotation_error_deg=float(re[flags].mean()) if flags.any() else math.nan,
        translation_error=float(te[flags].mean()) if flags.any() else math.nan,
        median_time_s=(float(np.median(times[np.isfinite(times)]))
                       if np.isfinite(times).any() else math.nan),
        num_accepted=num_accepted if has_verdict else None,
        acceptance_precision=(float(flags[verdict].mean()) if num_accepted else math.nan),
        num_accepted_right=int((flags & verdict).sum()) if has_verdict else None,
    )


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a rigid transform.

    :param T: (4, 4) transform.
    :param points: (N, 3) points [m].
    :returns: (N, 3) float64 ``points @ R^T + t``.
    """
    T = _matrix('T', T, 4)
    return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]


# -- internals ------------------------------------------------------------------------------------
def _matrix(name: str, value: Any, size: int) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (size, size):
        raise InputError(f'{name} must be ({size}, {size}), got shape {array.shape}')
    return array


def _vector(name: str, value: Any) -> np.ndarray:
    array = np.asarray(value, dtype=float).reshape(-1)
    if array.shape != (3,):
        raise InputError(f'{name} must have 3 elements, got shape {np.shape(value)}')
    return array


def _points(name: str, value: Any) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.size == 0:
        return array.reshape(0, 3)
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f'{name} must be (N, 3), got shape {array.shape}')
    return array


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _pct(value: float) -> str:
    return '  n/a' if not math.isfinite(value) else f'{100.0 * value:5.1f}%'
