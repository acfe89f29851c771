"""Extrinsic calibration of a rigid sensor pair from many registrations.

A depth camera bolted to a LiDAR sees every scene from the same relative pose
``T_parent_child`` (``p_parent = T_parent_child @ p_child``; the parent is the LiDAR, whose
scan is the registration target, the child the camera, whose cloud is the source). Every
registration of a camera frame against the LiDAR scan taken at the same instant, at another
place, estimates it; :func:`average_extrinsic` keeps the estimates that agree and averages them,
and :func:`refine_extrinsic` then fits that one transform to all recordings at once.

Typical use, the steps of ``cross-pcr calibrate --init`` and of the node's calibrate mode
(registrations restricted to the designed extrinsic, :func:`calibration_config`; then
:class:`Calibrator`: the average and the joint fit at gates of 4, 2 and 1 voxels, with its
checks)::

    import numpy as np
    from cross_pcr_ros.core import Registrar
    from cross_pcr_ros.core.extrinsics import calibration_config, Calibrator, extrinsic_yaml

    registrar = Registrar(calibration_config(config))    # within 0.25 m / 10 deg of the guess
    calibrator = Calibrator(config.pyramid.voxel_size, jackknife=True)   # the same limits
    for frame, scan in recordings:          # one per place: move the rig between them
        # Each cloud prepared once, as a registration prepares it (the camera's range gate and
        # normals towards the sensor), for its registration and the joint fit alike.
        child = registrar.prepare(frame, viewpoint=np.zeros(3), apply_range_gate=True, up=None)
        parent = registrar.prepare(scan)
        if calibrator.same_place(child, parent) is not None:
            continue                        # the rig has not moved: no new sample
        result = registrar.register(child, parent, init_T_target_source=cad_guess)
        calibrator.add(child, parent, result.T_target_source if result.accepted else None)
    calibration = calibrator.estimate(guess=cad_guess)
    print(extrinsic_yaml(calibration.T_parent_child, 'lidar', 'camera_optical',
                         average=calibration.average, joint=calibration.joint))
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import logging
import math
from typing import Sequence
from xml.sax.saxutils import quoteattr

import numpy as np

from .errors import InputError
from .geometry import as_transform, axis_angle_matrix, invert, relative_motion

LOG = logging.getLogger(__name__)

__all__ = ['Calibration', 'Calibrator', 'ExtrinsicEstimate', 'JointRefinement',
           'average_extrinsic', 'calibration_config', 'jackknife_extrinsic', 'mean_transform',
           'refine_extrinsic',
           'rpy_from_matrix', 'extrinsic_dict', 'extrinsic_yaml']

#: How far a registration may end from the designed extrinsic (``prior.translation_radius``,
#: ``prior.rotation_radius`` with ``prior.mode=restrict``): a mount drawn in CAD is rarely off
#: by more, and a wider radius lets a frame facing a corridor slide.
CALIBRATION_RADIUS_M = 0.25
CALIBRATION_RADIUS_DEG = 10.0
#: Fewest accepted registrations that are averaged.
MIN_SAMPLES = 3
#: Gates of the joint fit, coarse to fine [voxels of ``pyramid.voxel_size``].
JOINT_GATES_VOXELS = (4.0, 2.0, 1.0)
#: :meth:`Calibrator.same_place`: the share of a cloud's dense points within
#: :data:`SAME_PLACE_VOXELS` voxels of an earlier recording's that marks it a repeat.
SAME_PLACE_SHARE = 0.9
SAME_PLACE_VOXELS = 2.0



@dataclass(frozen=True, eq=False)
class ExtrinsicEstimate:
    """The averaged extrinsic and how much the registrations behind it agree.

    :ivar T_parent_child: (4, 4) float64, ``p_parent = T_parent_child @ p_child``.
    :ivar used: (N,) bool, the samples kept (the others lie outside the gates).
    :ivar rotation_deviation_deg: (N,) angle of each sample from ``T_parent_child`` [deg].
    :ivar translation_deviation_m: (N,) distance of each sample's translation from it [m].
    :ivar rotation_gate_deg: samples farther than this in rotation were dropped [deg].
    :ivar translation_gate_m: samples farther than this in translation were dropped [m].
        (Where :func:`average_extrinsic`'s rounds swung between two kept sets, no set is
        the one its own gates keep: the heavier is kept, and a kept sample can then lie just
        outside the gates about its mean, which are the ones reported.)
    :ivar weights: (N,) the weights of the mean, or None for equal ones; the spreads and the
        standard errors are weighted as the mean is.
    """

    T_parent_child: np.ndarray
    used: np.ndarray
    rotation_deviation_deg: np.ndarray
    translation_deviation_m: np.ndarray
    rotation_gate_deg: float
    translation_gate_m: float
    weights: np.ndarray | None = None

    @property
    def num_samples(self) -> int:
        """Samples given."""
        return int(len(self.used))

    @property
    def num_used(self) -> int:
        """Samples kept and averaged (with a weight above zero)."""
        return int(np.count_nonzero(self._kept_weights() > 0))

    def _kept_weights(self) -> np.ndarray:
        """(N,) the weights of the mean: those given, zero where a sample was dropped."""
        w = np.ones(len(self.used)) if self.weights is None else self.weights
        return np.where(self.used, w, 0.0)

    def _spread(self, deviation: np.ndarray) -> float:
        if self.weights is None:
            return float(np.sqrt(np.mean(deviation[self.used] ** 2)))
        w = self._kept_weights()
        return float(np.sqrt(w @ deviation ** 2 / w.sum()))

    def _effective_count(self) -> float:
        """Kish's effective sample size (sum w)^2 / sum w^2 of the kept samples: their count
        with equal weights, fewer where a few weights dominate."""
        if self.weights is None:
            return float(self.num_used)
        w = self._kept_weights()
        return float(w.sum() ** 2 / (w @ w))

    @property
    def rotation_spread_deg(self) -> float:
        """Root mean square angle of the kept samples from the mean [deg] (weighted as the
        mean is)."""
        return self._spread(self.rotation_deviation_deg)

    @property
    def translation_spread_m(self) -> float:
        """Root mean square distance of the kept samples from the mean [m] (weighted)."""
        return self._spread(self.translation_deviation_m)

    @property
    def rotation_standard_error_deg(self) -> float | None:
        """Standard error of the mean's rotation, spread / sqrt(n - 1) with n the effective
        number of kept samples (their count with equal weights); None below two, or where one
        weight holds (nearly) all of the others' (an effective count of 1).

        Assumes independent errors of the registrations; a bias they share (the same surfaces
        seen at every place) is not in it. It is of the whole angle (the spread is of the 3-D
        angles), unlike :attr:`JointRefinement.rotation_sigma_deg`, a sigma along one axis:
        for errors alike on all three axes this is about sqrt(3) times a one-axis sigma.
        """
        n = self._effective_count()
        if self.num_used < 2 or n - 1 <= 1e-9:
            return None
        return self.rotation_spread_deg / math.sqrt(n - 1)

    @property
    def translation_standard_error_m(self) -> float | None:
        """Standard error of the mean's translation, of the whole 3-D distance; None below two
        samples (see above)."""
        n = self._effective_count()
        if self.num_used < 2 or n - 1 <= 1e-9:
            return None
        return self.translation_spread_m / math.sqrt(n - 1)


def _as_transforms(transforms: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    items = list(transforms)
    if not items:
        raise InputError('no transforms to average')
    return np.stack([as_transform(T, f'transform {i}') for i, T in enumerate(items)])


def _as_weights(weights: Sequence[float] | np.ndarray | None, n: int) -> np.ndarray:
    if weights is None:
        return np.ones(n)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(w) != n or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise InputError(f'weights must be {n} finite non-negative numbers, not all zero')
    return w


def mean_transform(transforms: Sequence[np.ndarray] | np.ndarray,
                   weights: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
    """Weighted mean of rigid transforms.

    The rotation is the chordal L2 mean: the rotation nearest (in the Frobenius norm) to the
    weighted sum of the rotation matrices, its SVD projection onto SO(3). The translation is the
    weighted mean of the translations.

    :param transforms: (N, 4, 4) rigid transforms.
    :param weights: (N,) non-negative weights; None = equal.
    :returns: (4, 4) float64.
    :raises InputError: no transforms, a non-rigid one, or bad weights.
    """
    Ts = _as_transforms(transforms)
    w = _as_weights(weights, len(Ts))
    return _mean(Ts, w)


def _mean(Ts: np.ndarray, w: np.ndarray) -> np.ndarray:
    M = np.einsum('n,nij->ij', w, Ts[:, :3, :3])
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    out = np.eye(4)
    out[:3, :3] = U @ D @ Vt
    out[:3, 3] = w @ Ts[:, :3, 3] / w.sum()
    return out


def average_extrinsic(transforms: Sequence[np.ndarray] | np.ndarray,
                      weights: Sequence[float] | np.ndarray | None = None, *,
                      gate_medians: float = 2.5, min_rotation_gate_deg: float = 1.0,
                      min_translation_gate_m: float = 0.02,
                      max_iterations: int = 20) -> ExtrinsicEstimate:
    """Average estimates of one fixed transform, dropping those that disagree with the rest.

    Starts from the sample whose deviations from all others are smallest (a medoid, so a
    minority of wrong registrations, a turned or shifted pose, cannot pull the start), then
    alternates: gate every sample by its rotation angle and translation distance from the
    current mean, and average the kept ones (:func:`mean_transform`). Each gate is
    ``gate_medians`` times the median deviation of the kept samples from the mean (for errors
    that are isotropic Gaussian in three dimensions, 2.45 medians is their 99.7 % quantile, the
    three-sigma point of one dimension), but at least the given floor, so tightly agreeing
    samples are not thinned out by their own precision. That quantile holds for many samples:
    the median of a few is itself noisy, and with both gates above their floors (errors of
    0.5 deg and 1 cm per axis, floors negligible; 300 simulated sets each) 11 % of agreeing
    samples fell outside with 3 samples, 4-7 % with 4-6, 3.5 % with 8 and 1.3 % with 20. With
    the default floors and registrations more precise than them, few are dropped.

    :param transforms: (N, 4, 4) estimates of ``T_parent_child``, N >= 1.
    :param weights: (N,) non-negative weights of the mean (e.g. inlier counts); None = equal.
        A sample of weight zero gets its deviations reported, but neither starts, gates nor
        moves the mean.
    :param gate_medians: width of the gates in median deviations.
    :param min_rotation_gate_deg: floor of the rotation gate [deg].
    :param min_translation_gate_m: floor of the translation gate [m].
    :param max_iterations: cap on gate-and-average rounds (it stops when the kept set repeats
        after a round about a mean; the first round gates about the medoid). Where the rounds
        swing between kept sets instead (a sample on the edge of a gate, which moves with the
        mean), it stops at the first repeat and keeps the heaviest of the sets (by weight, then
        count of weighted samples), with the gates measured about that set's mean.
    :returns: the estimate with per-sample deviations and the kept mask.
    :raises InputError: no transforms, a non-rigid one, bad weights or gate settings; or two
        weighted samples further apart than ``gate_medians`` times a floor (two cannot say
        which is wrong: their mean would be neither).
    """
    Ts = _as_transforms(transforms)
    w = _as_weights(weights, len(Ts))
    if not (gate_medians > 0 and min_rotation_gate_deg > 0 and min_translation_gate_m > 0
            and max_iterations >= 1):
        raise InputError('gate_medians, min_rotation_gate_deg and min_translation_gate_m must be '
                         'positive and max_iterations at least 1')
    # Zero-weight samples are only reported on: the start and the gates come from the others.
    weighted = np.flatnonzero(w > 0)
    if len(weighted) == 2:
        # The gates of two samples (2.5 times half their gap) always keep both.
        rot, trans = relative_motion(Ts[weighted[0]], Ts[weighted[1]])
        if rot > gate_medians * min_rotation_gate_deg or \
                trans > gate_medians * min_translation_gate_m:
            raise InputError(f'the two registrations disagree by {float(rot):.2f} deg and '
                             f'{float(trans):.3f} m: two cannot tell which is wrong; record '
                             'a third place')
    # Pairwise deviations in units of the gate floors; the medoid minimises their median.
    rot, trans = relative_motion(Ts[weighted, None], Ts[None, weighted])
    pair_cost = rot / min_rotation_gate_deg + trans / min_translation_gate_m
    center = Ts[weighted[int(np.argmin(np.median(pair_cost, axis=1)))]]
    used = w > 0

    def gates(center: np.ndarray, kept: np.ndarray) -> tuple[float, float, np.ndarray,
                                                            np.ndarray]:
        # Gates from the kept weighted samples' median deviations about ``center``.
        rot_dev, trans_dev = relative_motion(center, Ts)
        counted = kept & (w > 0)
        return (max(min_rotation_gate_deg, gate_medians * float(np.median(rot_dev[counted]))),
                max(min_translation_gate_m, gate_medians * float(np.median(trans_dev[counted]))),
                rot_dev, trans_dev)

    bases: list[tuple[bool, ...]] = []   # the kept sets whose means were gated about
    for iteration in range(max_iterations):
        if iteration > 0:
            bases.append(tuple(used))
        rot_gate, trans_gate, rot_dev, trans_dev = gates(center, used)
        keep = (rot_dev <= rot_gate) & (trans_dev <= trans_gate)
        if not (w[keep] > 0).any():  # only zero-weight samples near: keep the nearest weighted
            keep = np.zeros_like(used)
            cost = np.where(w > 0, rot_dev / rot_gate + trans_dev / trans_gate, np.inf)
            keep[int(np.argmin(cost))] = True
        # The first round gates about the medoid, not a mean: it settles nothing, even when it
        # keeps every sample (its gates were measured about another pose).
        settled = iteration > 0 and np.array_equal(keep, used)
        if not settled and tuple(keep) in bases[:-1]:
            # The rounds swing between sets (a sample on the edge of a gate that moves with
            # the mean): the heaviest of them is kept, with the gates about its own mean.
            cycle = [np.array(b) for b in bases[bases.index(tuple(keep)):]]
            used = max(cycle, key=lambda b: (float(w[b].sum()), int((b & (w > 0)).sum())))
            center = _mean(Ts[used], w[used])
            rot_gate, trans_gate, _, _ = gates(center, used)
            break
        center = _mean(Ts[keep], w[keep])
        used = keep
        if settled:
            break
    rot_dev, trans_dev = relative_motion(center, Ts)
    return ExtrinsicEstimate(T_parent_child=center, used=used,
                             rotation_deviation_deg=np.asarray(rot_dev, dtype=np.float64),
                             translation_deviation_m=np.asarray(trans_dev, dtype=np.float64),
                             rotation_gate_deg=float(rot_gate),
                             translation_gate_m=float(trans_gate),
                             weights=None if weights is None else w)


@dataclass(frozen=True, eq=False)
class JointRefinement:
    """The extrinsic fitted to every recording at once (:func:`refine_extrinsic`).

    :ivar T_parent_child: (4, 4) float64 refined extrinsic.
    :ivar covariance: (6, 6) float64 of (rot_x, rot_y, rot_z [rad], x, y, z [m]) in the parent
        frame: sigma^2 H^-1 of the last Gauss-Newton step, sigma^2 from the weighted residuals.
        It treats every correspondence as independent, which neighbouring points of one surface
        are not, so it is a lower bound; the spread of the single registrations is the other
        check.
    :ivar correspondences: (R,) int, matched points per recording in the last iteration.
    :ivar rms_m: weighted root mean square point-to-plane residual [m].
    :ivar iterations: Gauss-Newton iterations run over all gates.
    :ivar jackknife_covariance: (6, 6) float64 of the same parameters, or None: the jackknife
        over recordings (:func:`jackknife_extrinsic`), which sees the errors that differ from
        place to place and is the one to trust (on simulated rigs the error lay within twice
        its sigma in 9 of 10 on the tuning seeds and 7 of 10 on the test seeds, within twice
        the Hessian's in 1 and 2; docs/calibration.md).
    """

    T_parent_child: np.ndarray
    covariance: np.ndarray
    correspondences: np.ndarray
    rms_m: float
    iterations: int
    jackknife_covariance: np.ndarray | None = None

    @property
    def rotation_sigma_deg(self) -> float:
        """Standard deviation of the rotation along its worst axis [deg] (one axis: the 3-D
        error it leaves is larger, about sqrt(3) times for errors alike on every axis)."""
        return math.degrees(_worst_axis_sigma(self.covariance[:3, :3]))

    @property
    def translation_sigma_m(self) -> float:
        """Standard deviation of the translation along its worst axis [m]."""
        return _worst_axis_sigma(self.covariance[3:, 3:])

    @property
    def rotation_jackknife_deg(self) -> float | None:
        """Jackknife standard deviation of the rotation, worst axis [deg]; None without one."""
        if self.jackknife_covariance is None:
            return None
        return math.degrees(_worst_axis_sigma(self.jackknife_covariance[:3, :3]))

    @property
    def translation_jackknife_m(self) -> float | None:
        """Jackknife standard deviation of the translation, worst axis [m]; None without."""
        if self.jackknife_covariance is None:
            return None
        return _worst_axis_sigma(self.jackknife_covariance[3:, 3:])


def _worst_axis_sigma(block: np.ndarray) -> float:
    """Square root of the largest eigenvalue of a (3, 3) covariance block (inf when the block
    is not finite: a direction nothing constrains)."""
    if not np.isfinite(block).all():
        return math.inf
    return math.sqrt(max(float(np.linalg.eigvalsh(block)[-1]), 0.0))


#: Smallest eigenvalue of the joint fit's normal matrix, relative to its largest, below which
#: some direction of the extrinsic is not constrained by the recordings (a plane seen alone
#: leaves its two slides and its turn free).
DEGENERATE_EIGENVALUE_RATIO = 1e-10
#: Smallest eigenvalue of the mean ``n n^T`` of the normals the joint fit matched, over all
#: recordings, below which a shift of the extrinsic along the surfaces is left to the normals'
#: noise (a floor seen at every place, or a floor and one wall: their corner): such a fit is
#: refused. Three perpendicular surfaces seen alike give 1/3; the registrar's acceptance check
#: of a single view asks 0.03 (``acceptance.min_normal_eigenvalue``).
MIN_NORMAL_EIGENVALUE = 0.01
#: ... unless at least this many matches (Cauchy-weighted) have a normal within 60 deg
#: (:data:`FACING_COS`) of the weakest direction: real surfaces facing it, however many
#: places see the floor alone beside them (the normals' noise tilts them by tenths of a degree,
#: never by 60).
MIN_FACING_MATCHES = 100
FACING_COS = 0.5


def _geometry_only(cloud):
    """A prepared cloud without its descriptors (the same geometry arrays), or as it is."""
    if getattr(cloud, 'features', None) is None:
        return cloud
    return dataclasses.replace(cloud, features=None, described_up=None)


def _repeats(cloud, earlier) -> bool:
    """Whether :data:`SAME_PLACE_SHARE` of ``cloud``'s dense points lie within
    :data:`SAME_PLACE_VOXELS` voxels of ``earlier``'s (both prepared clouds)."""
    if cloud.voxel_size != earlier.voxel_size or len(cloud.dense) == 0:
        return False
    local = cloud.dense.astype(np.float64) + (cloud.origin - earlier.origin)
    dist, _ = earlier.dense_tree.query(local, k=1,
                                       distance_upper_bound=SAME_PLACE_VOXELS * cloud.voxel_size)
    return float(np.isfinite(dist).mean()) >= SAME_PLACE_SHARE


def refine_extrinsic(T_init: np.ndarray, recordings: Sequence[tuple], *,
                     gates_m: Sequence[float] = (0.2, 0.1), iterations: int = 30,
                     tolerance: float = 1e-6) -> JointRefinement:
    """Fit one extrinsic to all recordings together: point-to-plane ICP over every pair.

    A recording alone may constrain the extrinsic in some directions only (a rig facing a wall
    and the floor leaves a slide along their corner free: the registrar rejects such a view as
    degenerate). Places see different surfaces, so together they constrain all six degrees of
    freedom. Each Gauss-Newton step sums, over every recording, the distances of the parent's
    points (the LiDAR's, accurate along their beams) to the planes of their nearest child points
    (the dense camera's, whose normals are reliable; a 16-beam scan's are not), with a Cauchy
    kernel of a third of the gate; the gates run coarse to fine. It solves for the inverse,
    ``T_child_parent``, and returns ``T_parent_child``.

    :param T_init: (4, 4) start, ``p_parent = T @ p_child`` (e.g. :func:`average_extrinsic`'s
        result or the designed extrinsic): within about the first gate of the truth.
    :param recordings: ``(child, parent)`` pairs of prepared clouds
        (:class:`~cross_pcr_ros.core.registrar.PreparedCloud`: their dense points, the child's
        normals and KD-tree are used), e.g. camera frame and LiDAR scan of one place.
    :param gates_m: correspondence gates [m], coarse to fine.
    :param iterations: cap on iterations per gate.
    :param tolerance: stop a gate when a step is smaller (rad and m combined).
    :returns: the refined extrinsic and its covariance.
    :raises InputError: a bad start, no recordings, no correspondence at all, or recordings
        that leave some direction of the extrinsic free (surfaces facing too few ways: under
        :data:`MIN_NORMAL_EIGENVALUE` and fewer than :data:`MIN_FACING_MATCHES` matches facing
        the weakest way; or a normal matrix :data:`DEGENERATE_EIGENVALUE_RATIO` from
        singular).
    """
    T = as_transform(T_init, 'T_init')
    if not recordings:
        raise InputError('no recordings to refine the extrinsic on')
    if not gates_m or min(gates_m) <= 0 or iterations < 1:
        raise InputError('gates_m must be positive distances and iterations at least 1')
    data = []
    for child, parent in recordings:
        if child.origin.any():
            raise InputError("a recording's camera frame was prepared about a local origin "
                             "(coordinates beyond 1e4 m): give it in the camera's own frame")
        has_normal = np.linalg.norm(child.normals, axis=1) > 0.5
        # The scan's points in its own frame (a scan prepared about a local origin moved back).
        data.append((np.asarray(parent.levels[0], np.float64) + parent.origin, child.dense_tree,
                     np.asarray(child.levels[0], np.float64),
                     np.asarray(child.normals, np.float64), has_normal))
    S = invert(T)                                  # T_child_parent: parent points move
    counts = np.zeros(len(data), dtype=np.int64)
    H = np.zeros((6, 6))
    sigma2, rms, total = 1.0, math.nan, 0
    for gate in gates_m:
        scale = gate / 3.0
        for _ in range(iterations):
            H, g = np.zeros((6, 6)), np.zeros(6)
            wr2, wsum, n = 0.0, 0.0, 0
            matched = []   # (normals, weights) of each recording's matches
            R, t = S[:3, :3], S[:3, 3]
            for k, (moving, tree, fixed, normals, has_normal) in enumerate(data):
                rotated = moving @ R.T
                dist, idx = tree.query(rotated + t, k=1, distance_upper_bound=gate,
                                       workers=-1)
                hit = np.isfinite(dist)
                hit[hit] = has_normal[idx[hit]]
                counts[k] = int(hit.sum())
                if not counts[k]:
                    continue
                nrm = normals[idx[hit]]
                rp = rotated[hit]
                r = np.einsum('ij,ij->i', nrm, rp + t - fixed[idx[hit]])
                w = 1.0 / (1.0 + (r / scale) ** 2)
                # r = n.(R p + t - q) with R <- exp(dtheta) R, t <- t + dt:
                # dr/dtheta = (R p) x n, dr/dt = n.
                J = np.concatenate([np.cross(rp, nrm), nrm], axis=1)
                matched.append((nrm, w))
                H += (J * w[:, None]).T @ J
                g += (J * w[:, None]).T @ r
                wr2 += float(w @ (r * r))
                wsum += float(w.sum())
                n += counts[k]
            if n < 6:
                raise InputError(f'no correspondences within {gate:g} m in any recording: the '
                                 'start is too far from the extrinsic')
            sigma2 = wr2 / max(wsum - 6.0, 1.0)
            rms = math.sqrt(wr2 / wsum)
            total += 1
            try:
                delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
            except np.linalg.LinAlgError as exc:
                raise InputError(f'the recordings do not constrain the extrinsic: {exc}') \
                    from exc
            S_next = np.eye(4)
            angle = float(np.linalg.norm(delta[:3]))
            if angle > 0.0:
                S_next[:3, :3] = axis_angle_matrix(delta[:3] / angle, angle) @ R
            else:
                S_next[:3, :3] = R
            S_next[:3, 3] = t + delta[3:]
            S = S_next
            if float(np.linalg.norm(delta)) < tolerance:
                break
    # H's translation block is sum w n n^T: which ways the matched surfaces face. Its share
    # alone would fall as places that see the floor only are added, though they take nothing
    # away: the matches that face the weakest way, counted, hold it too.
    facing, axes = np.linalg.eigh(H[3:, 3:] / max(wsum, 1e-12))
    weak = axes[:, 0]
    holding = sum(float(w[np.abs(nrm @ weak) >= FACING_COS].sum()) for nrm, w in matched)
    if facing[0] < MIN_NORMAL_EIGENVALUE and holding < MIN_FACING_MATCHES:
        raise InputError('the recordings do not constrain the extrinsic: the surfaces they '
                         f"match face too few ways (smallest eigenvalue of their normals' "
                         f'mean n n^T {facing[0]:.4f} < {MIN_NORMAL_EIGENVALUE:g}, and '
                         f'{holding:.0f} matches face that way, under {MIN_FACING_MATCHES}), '
                         'so a shift along them changes no residual; record places where the '
                         'camera and the LiDAR see surfaces facing three ways')
    eigenvalues, eigenvectors = np.linalg.eigh(H)
    if not eigenvalues[0] > DEGENERATE_EIGENVALUE_RATIO * eigenvalues[-1]:
        free = eigenvectors[:, 0]
        kind = 'a turn' if np.linalg.norm(free[:3]) > np.linalg.norm(free[3:]) else 'a shift'
        raise InputError('the recordings do not constrain the extrinsic: '
                         f'{kind} of it changes no residual (normal matrix eigenvalues '
                         f'{eigenvalues[0]:.3g} against {eigenvalues[-1]:.3g}); record places '
                         'where the camera and the LiDAR see surfaces facing three ways')
    cov_S = sigma2 * np.linalg.inv(H)
    # T = S^-1: dtheta_T = -R_S^T dtheta_S, dt_T = -R_S^T (dt_S + t_S x dtheta_S).
    Rt, ts = S[:3, :3].T, S[:3, 3]
    skew = np.array([[0.0, -ts[2], ts[1]], [ts[2], 0.0, -ts[0]], [-ts[1], ts[0], 0.0]])
    A = np.zeros((6, 6))
    A[:3, :3] = -Rt
    A[3:, :3] = -Rt @ skew
    A[3:, 3:] = -Rt
    covariance = A @ cov_S @ A.T if np.isfinite(cov_S).all() else cov_S
    return JointRefinement(T_parent_child=invert(S), covariance=covariance,
                           correspondences=counts, rms_m=float(rms), iterations=total)


def jackknife_extrinsic(joint: JointRefinement, recordings: Sequence[tuple], *,
                        gate_m: float, iterations: int = 30) -> JointRefinement:
    """Add the jackknife covariance over recordings to a joint fit.

    Refits the extrinsic once without each recording (from the joint answer, at the finest
    gate ``gate_m``, to the joint fit's own convergence: ``iterations`` per gate and a step
    under 1e-6) and takes ``(n - 1) / n`` times the scatter of the n answers about their mean,
    in rotation vectors and translations (refits stopped early move less, and the scatter came
    out 20-30 % small at 10 iterations). Unlike the Hessian's covariance it carries the
    errors that each place brings (a surface the camera sees a little off, a slide a view leaves
    loose), which dominate the real error.

    :param joint: :func:`refine_extrinsic`'s result on ``recordings``.
    :param recordings: the same ``(child, parent)`` pairs, at least 3.
    :returns: ``joint`` with ``jackknife_covariance`` set.
    :raises InputError: fewer than 3 recordings.
    """
    from scipy.spatial.transform import Rotation

    n = len(recordings)
    if n < 3:
        raise InputError(f'the jackknife needs at least 3 recordings, got {n}')
    T = joint.T_parent_child
    params = []
    for i in range(n):
        rest = list(recordings[:i]) + list(recordings[i + 1:])
        try:
            L = refine_extrinsic(T, rest, gates_m=(gate_m,), iterations=iterations,
                                 tolerance=1e-6).T_parent_child
        except InputError as exc:
            raise InputError(f'the fit without recording {i} failed: {exc}') from exc
        rotvec = Rotation.from_matrix(T[:3, :3].T @ L[:3, :3]).as_rotvec()
        params.append(np.concatenate([T[:3, :3] @ rotvec, L[:3, 3] - T[:3, 3]]))
    P = np.asarray(params)
    D = P - P.mean(axis=0)
    covariance = (n - 1) / n * D.T @ D
    return dataclasses.replace(joint, jackknife_covariance=covariance)


def calibration_config(config, *, radius_m: float = CALIBRATION_RADIUS_M,
                       radius_deg: float = CALIBRATION_RADIUS_DEG, keep: Sequence[str] = ()):
    """``config`` with the prior of a calibration: restrict to ``radius_m`` / ``radius_deg``.

    :param config: a :class:`~cross_pcr_ros.core.config.RegistrarConfig`.
    :param keep: dotted keys the caller set explicitly; those stay as they are.
    """
    prior = {'prior.mode': 'restrict', 'prior.translation_radius': float(radius_m),
             'prior.rotation_radius': float(radius_deg)}
    return config.replace(**{k: v for k, v in prior.items() if k not in set(keep)})


#: The settings :func:`calibration_config` replaces.
CALIBRATION_PRIOR_KEYS = ('prior.mode', 'prior.translation_radius', 'prior.rotation_radius')


def prior_keys_set(config, defaults) -> list[str]:
    """The :data:`CALIBRATION_PRIOR_KEYS` whose value in ``config`` differs from ``defaults``
    (both :class:`~cross_pcr_ros.core.config.RegistrarConfig`): a prior the user chose, which a
    calibration keeps (``keep`` of :func:`calibration_config`)."""
    values, base = config.flat(), defaults.flat()
    return [k for k in CALIBRATION_PRIOR_KEYS if values[k] != base[k]]


@dataclass(frozen=True, eq=False)
class Calibration:
    """An extrinsic and what it rests on (:meth:`Calibrator.estimate`).

    :ivar T_parent_child: (4, 4) float64, ``p_parent = T @ p_child``.
    :ivar start: ``average`` (of the accepted registrations) or ``guess`` (the designed
        extrinsic, with fewer than ``min_samples`` accepted): where the joint fit started.
    :ivar average: the average, when there were enough accepted registrations.
    :ivar joint: the joint fit, unless it was switched off.
    """

    T_parent_child: np.ndarray
    start: str
    average: ExtrinsicEstimate | None
    joint: JointRefinement | None


class Calibrator:
    """Recordings of a rig and the extrinsic they give, as ``cross-pcr calibrate`` computes it.

    Add each recording (the prepared camera frame and LiDAR scan, and the registration of one
    onto the other) with :meth:`add`; :meth:`estimate` averages the accepted registrations that
    agree (:func:`average_extrinsic`, at least ``min_samples`` of them) and fits the result to
    all recordings at once (:func:`refine_extrinsic`), or starts that fit from the designed
    extrinsic when fewer were accepted.

    :param voxel_size: the registrar's dense voxel [m]; the joint fit's gates are
        :data:`JOINT_GATES_VOXELS` of it.
    :param min_samples: fewest accepted registrations to average.
    :param max_recordings: the oldest recording is dropped beyond this many (0 = no cap).
    :param joint: fit jointly (True) or report the average alone.
    :param jackknife: also the jackknife covariance of the joint fit (one more fit per
        recording, at the finest gate: a few seconds for a dozen recordings on 2 cores).
    :param max_shift_m: the joint fit may move its start by at most this [m] ...
    :param max_turn_deg: ... and turn it by at most this [deg]; farther, the start (a guess far
        off, or an average of wrong registrations) is not trusted and no extrinsic is given.
    """

    def __init__(self, voxel_size: float, *, min_samples: int = MIN_SAMPLES,
                 max_recordings: int = 0, joint: bool = True, jackknife: bool = False,
                 max_shift_m: float = CALIBRATION_RADIUS_M,
                 max_turn_deg: float = CALIBRATION_RADIUS_DEG) -> None:
        if not voxel_size > 0 or min_samples < 1 or max_recordings < 0:
            raise InputError('voxel_size must be positive, min_samples at least 1 and '
                             'max_recordings not negative')
        self.gates_m = tuple(g * float(voxel_size) for g in JOINT_GATES_VOXELS)
        self.min_samples = int(min_samples)
        self.max_recordings = int(max_recordings)
        self.joint = bool(joint)
        self.jackknife = bool(jackknife)
        self.max_shift_m, self.max_turn_deg = float(max_shift_m), float(max_turn_deg)
        # NaN would turn the check of the start off (nothing compares greater than it).
        for name, value in (('max_shift_m', self.max_shift_m),
                            ('max_turn_deg', self.max_turn_deg)):
            if not value >= 0:
                raise InputError(f'{name} must be a number >= 0 (inf: no limit), got {value}')
        self._recordings: list[tuple] = []       # (child, parent, T or None when rejected)

    def __len__(self) -> int:
        return len(self._recordings)

    @property
    def num_accepted(self) -> int:
        """Recordings whose registration was accepted."""
        return sum(1 for *_, T in self._recordings if T is not None)

    def add(self, child, parent, T_parent_child: np.ndarray | None) -> None:
        """Add one recording.

        :param child: prepared camera frame; :param parent: prepared LiDAR scan
            (:class:`~cross_pcr_ros.core.registrar.PreparedCloud`).
        :param T_parent_child: the accepted registration of the frame onto the scan, or None
            when it was rejected (the recording still takes part in the joint fit).
        """
        T = None if T_parent_child is None else as_transform(T_parent_child, 'T_parent_child')
        # The joint fit reads the geometry only: a cloud's descriptors are not kept (a learned
        # backend's hold about 100 MiB per cloud, and the node keeps up to 30 recordings).
        self._recordings.append((_geometry_only(child), _geometry_only(parent), T))
        if self.max_recordings and len(self._recordings) > self.max_recordings:
            del self._recordings[0]

    def same_place(self, child, parent) -> int | None:
        """The index of an earlier recording that ``child`` and ``parent`` (prepared camera
        frame and LiDAR scan) repeat, or None: a rig that has not moved between two recordings
        sees its scene from the same pose, and the two are no independent samples (counted
        twice, a place shrinks the standard errors and the jackknife; three copies read 0).

        A repeat: in both clouds at least :data:`SAME_PLACE_SHARE` of the dense points lie
        within :data:`SAME_PLACE_VOXELS` voxels of the earlier recording's (a still rig's
        clouds differ by their noise and by which points the dense cap kept; a step or a turn
        moves most of the LiDAR's surrounding walls further than that, even where the camera
        slides along the one surface it sees).
        """
        for i, (earlier_child, earlier_parent, _) in enumerate(self._recordings):
            if _repeats(child, earlier_child) and _repeats(parent, earlier_parent):
                return i
        return None

    def retake(self, index: int, child, parent, T_parent_child: np.ndarray | None) -> None:
        """Put a recording in the place of recording ``index`` (a place taken again: its
        first registration rejected, this one accepted)."""
        T = None if T_parent_child is None else as_transform(T_parent_child, 'T_parent_child')
        self._recordings[index] = (_geometry_only(child), _geometry_only(parent), T)

    def clear(self) -> None:
        """Forget every recording."""
        self._recordings.clear()

    @property
    def recordings(self) -> tuple[tuple, ...]:
        """The recordings, oldest first: ``(child, parent, T_parent_child or None)`` as
        :meth:`add` took them, less their descriptors."""
        return tuple(self._recordings)

    def accepted_transforms(self) -> list[np.ndarray]:
        """The accepted registrations, in the order they were added."""
        return [T for *_, T in self._recordings if T is not None]

    def estimate(self, guess: np.ndarray | None = None) -> Calibration | None:
        """The extrinsic from the recordings so far.

        :param guess: the designed extrinsic; the joint fit starts from it when fewer than
            ``min_samples`` registrations were accepted.
        :returns: None when there is nothing to start from (too few accepted and no guess, or
            no joint fit without enough accepted).
        :raises InputError: two accepted registrations that disagree and no guess to start
            from instead (:func:`average_extrinsic`), the joint fit found no correspondence,
            the recordings leave some direction of the extrinsic free, or the fit moved its
            start farther than ``max_shift_m`` / ``max_turn_deg`` (a guess far off). A
            jackknife that fails (a recording the others cannot do without) leaves
            ``jackknife_covariance`` None,
            with a logged warning.
        """
        recordings = list(self._recordings)   # one view of them, should clear() come meanwhile
        accepted = [T for *_, T in recordings if T is not None]
        average = None
        if len(accepted) >= self.min_samples:
            try:
                average = average_extrinsic(accepted)
            except InputError as exc:   # two that disagree: the guess, if there is one
                if guess is None or not self.joint:
                    raise
                LOG.warning('the accepted registrations are not averaged (%s): the joint fit '
                            'starts from the guess', exc)
        if average is not None:
            start, origin = average.T_parent_child, 'average'
        elif guess is not None and self.joint and recordings:
            start, origin = as_transform(guess, 'guess'), 'guess'
        else:
            return None
        if not self.joint:
            return Calibration(T_parent_child=start, start=origin, average=average, joint=None)
        pairs = [(c, p) for c, p, _ in recordings]
        joint = refine_extrinsic(start, pairs, gates_m=self.gates_m)
        turn, shift = relative_motion(joint.T_parent_child, start)
        if shift > self.max_shift_m or turn > self.max_turn_deg:
            raise InputError(f'the joint fit moved its start (the {origin}) by {float(shift):.3f} '
                             f'm and {float(turn):.2f} deg, more than {self.max_shift_m:g} m / '
                             f'{self.max_turn_deg:g} deg: the start is not trusted')
        if self.jackknife and len(pairs) < 3:
            LOG.warning('no jackknife covariance for the extrinsic: it needs 3 recordings, '
                        'there are %d; the Hessian sigma alone is a lower bound (record more '
                        'places)', len(pairs))
        elif self.jackknife:
            try:
                joint = jackknife_extrinsic(joint, pairs, gate_m=min(self.gates_m))
            except InputError as exc:
                # A recording the others cannot do without (the only one that sees some
                # surface): the joint fit stands, without the jackknife's spread.
                LOG.warning('no jackknife covariance for the extrinsic: %s', exc)
        return Calibration(T_parent_child=joint.T_parent_child, start=origin, average=average,
                           joint=joint)


def rpy_from_matrix(R: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw [rad] about the fixed axes x, y, z (URDF): ``R = Rz(y) Ry(p) Rx(r)``.

    :param R: (3, 3) rotation.
    :returns: roll and yaw in (-pi, pi], pitch in [-pi/2, pi/2]; at pitch +-pi/2 (gimbal lock)
        roll is 0 and yaw takes the whole turn about the vertical.
    """
    R = np.asarray(R, dtype=np.float64)
    # atan2 of the sine and the cosine: asin loses half the digits near +-pi/2.
    cos_pitch = math.hypot(R[0, 0], R[1, 0])
    pitch = math.atan2(-R[2, 0], cos_pitch)
    if cos_pitch > 1e-9:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:  # x axis vertical: only roll - yaw (or roll + yaw) is defined
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    # A half turn whose sine is -0.0 or a rounding below zero comes out as -pi.
    return (math.pi if roll == -math.pi else roll), pitch, (math.pi if yaw == -math.pi else yaw)


def _quaternion_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    q = q / np.linalg.norm(q)
    if q[3] < 0:  # one of the two signs, w >= 0, for a stable file
        q = -q
    return tuple(float(v) for v in q)  # type: ignore[return-value]


def _g(value: float, digits: int = 9) -> float:
    return float(f'{value:.{digits}g}')


def extrinsic_dict(T_parent_child: np.ndarray, parent_frame: str, child_frame: str, *,
                   average: ExtrinsicEstimate | None = None,
                   joint: JointRefinement | None = None) -> dict:
    """An extrinsic as plain data: frames, translation, quaternion, rpy, matrix, snippets.

    :param T_parent_child: (4, 4) the extrinsic, ``p_parent = T @ p_child``.
    :param parent_frame: frame of the registration target (the LiDAR).
    :param child_frame: frame of the registration source (the camera).
    :param average: the average it comes from or started from (adds ``samples``).
    :param joint: the joint refinement it comes from (adds ``joint``).
    :returns: a dict that :func:`extrinsic_yaml` writes; only finite floats, strings, ints and
        None.
    """
    T = as_transform(T_parent_child, 'T_parent_child')
    x, y, z = (_g(v) for v in T[:3, 3])
    qx, qy, qz, qw = (_g(v) for v in _quaternion_xyzw(T[:3, :3]))
    roll, pitch, yaw = (_g(v) for v in rpy_from_matrix(T[:3, :3]))
    out = {
        'convention': f'p_{parent_frame} = T * p_{child_frame} (the pose of {child_frame} in '
                      f'{parent_frame})',
        'parent_frame': parent_frame,
        'child_frame': child_frame,
        'translation': {'x': x, 'y': y, 'z': z},
        'rotation': {'x': qx, 'y': qy, 'z': qz, 'w': qw},
        'rpy': {'roll': roll, 'pitch': pitch, 'yaw': yaw},
        'matrix': [[_g(v) for v in row] for row in T.tolist()],
        'urdf': (f'<joint name={quoteattr(f"{parent_frame}_to_{child_frame}")} type="fixed">'
                 f'<parent link={quoteattr(parent_frame)}/><child link={quoteattr(child_frame)}/>'
                 f'<origin xyz="{x:g} {y:g} {z:g}" rpy="{roll:g} {pitch:g} {yaw:g}"/></joint>'),
        'static_transform_publisher': (
            f'ros2 run tf2_ros static_transform_publisher --x {x:g} --y {y:g} --z {z:g} '
            f'--qx {qx:g} --qy {qy:g} --qz {qz:g} --qw {qw:g} --frame-id {parent_frame} '
            f'--child-frame-id {child_frame}'),
    }
    if average is not None:
        rot_se = average.rotation_standard_error_deg
        trans_se = average.translation_standard_error_m
        out['samples'] = {
            'total': average.num_samples,
            'used': average.num_used,
            'rotation_spread_deg': _g(average.rotation_spread_deg, 4),
            'translation_spread_m': _g(average.translation_spread_m, 4),
            'rotation_standard_error_deg': None if rot_se is None else _g(rot_se, 4),
            'translation_standard_error_m': None if trans_se is None else _g(trans_se, 4),
            'rotation_gate_deg': _g(average.rotation_gate_deg, 4),
            'translation_gate_m': _g(average.translation_gate_m, 4),
        }
    if joint is not None:
        finite = bool(np.isfinite(joint.covariance).all())
        out['joint'] = {
            'recordings': int(len(joint.correspondences)),
            'correspondences': int(joint.correspondences.sum()),
            'rms_m': _g(joint.rms_m, 4),
            'rotation_sigma_deg': _g(joint.rotation_sigma_deg, 4) if finite else None,
            'translation_sigma_m': _g(joint.translation_sigma_m, 4) if finite else None,
            'rotation_jackknife_deg': (None if joint.rotation_jackknife_deg is None
                                       else _g(joint.rotation_jackknife_deg, 4)),
            'translation_jackknife_m': (None if joint.translation_jackknife_m is None
                                        else _g(joint.translation_jackknife_m, 4)),
            'iterations': int(joint.iterations),
        }
    return out


def extrinsic_yaml(T_parent_child: np.ndarray, parent_frame: str, child_frame: str, *,
                   average: ExtrinsicEstimate | None = None,
                   joint: JointRefinement | None = None) -> str:
    """An extrinsic as a commented YAML document (see :func:`extrinsic_dict`).

    Translation in metres, quaternion (x, y, z, w), rpy in radians about the fixed axes x, y, z
    as URDF reads them, the 4 x 4 matrix row-major.
    """
    import yaml

    header = (f'# Extrinsic of {child_frame} in {parent_frame}: p_{parent_frame} = T * '
              f'p_{child_frame}.\n'
              '# translation [m]; rotation: unit quaternion (x, y, z, w); rpy [rad]: roll, '
              'pitch, yaw\n# about the fixed axes x, y, z (URDF: R = Rz(yaw) Ry(pitch) '
              'Rx(roll)); matrix: 4 x 4, row-major.\n')
    body = yaml.safe_dump(extrinsic_dict(T_parent_child, parent_frame, child_frame,
                                         average=average, joint=joint),
                          sort_keys=False, default_flow_style=None, width=1000)
    return header + body
