"""Extrinsic calibration of a rigid sensor pair from many registrations.

A depth camera bolted to a LiDAR sees every scene from the same relative pose
``T_parent_child`` (``p_parent = T_parent_child @ p_child``; the parent is the LiDAR, whose
scan is the registration target, the child the camera, whose cloud is the source). Every
registration of a camera frame against the LiDAR scan taken at the same instant, at another
place, estimates it; :func:`average_extrinsic` keeps the estimates that agree and averages them.

Typical use::

    from cross_pcr_ros.core import Registrar
    from cross_pcr_ros.core.extrinsics import average_extrinsic, extrinsic_yaml

    registrar = Registrar(config)
    results = [registrar.register(frame, scan, init_T_target_source=cad_guess)
               for frame, scan in recordings]
    estimate = average_extrinsic([r.T_target_source for r in results if r.accepted])
    print(extrinsic_yaml(estimate, 'lidar', 'camera_optical'))
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Sequence

import numpy as np

from .errors import InputError
from .geometry import as_transform, relative_motion

__all__ = ['ExtrinsicEstimate', 'average_extrinsic', 'mean_transform', 'rpy_from_matrix',
           'extrinsic_dict', 'extrinsic_yaml']



@dataclass(frozen=True, eq=False)
class ExtrinsicEstimate:
    """The averaged extrinsic and how much the registrations behind it agree.

    :ivar T_parent_child: (4, 4) float64, ``p_parent = T_parent_child @ p_child``.
    :ivar used: (N,) bool, the samples kept (the others lie outside the gates).
    :ivar rotation_deviation_deg: (N,) angle of each sample from ``T_parent_child`` [deg].
    :ivar translation_deviation_m: (N,) distance of each sample's translation from it [m].
    :ivar rotation_gate_deg: samples farther than this in rotation were dropped [deg].
    :ivar translation_gate_m: samples farther than this in translation were dropped [m].
    """

    T_parent_child: np.ndarray
    used: np.ndarray
    rotation_deviation_deg: np.ndarray
    translation_deviation_m: np.ndarray
    rotation_gate_deg: float
    translation_gate_m: float

    @property
    def num_samples(self) -> int:
        """Samples given."""
        return int(len(self.used))

    @property
    def num_used(self) -> int:
        """Samples kept and averaged."""
        return int(self.used.sum())

    @property
    def rotation_spread_deg(self) -> float:
        """Root mean square angle of the kept samples from the mean [deg]."""
        return float(np.sqrt(np.mean(self.rotation_deviation_deg[self.used] ** 2)))

    @property
    def translation_spread_m(self) -> float:
        """Root mean square distance of the kept samples from the mean [m]."""
        return float(np.sqrt(np.mean(self.translation_deviation_m[self.used] ** 2)))

    @property
    def rotation_standard_error_deg(self) -> float | None:
        """Standard error of the mean's rotation (spread / sqrt(n - 1)); None for one sample.

        Assumes independent errors of the registrations; a bias they share (the same surfaces
        seen at every place) is not in it.
        """
        n = self.num_used
        return None if n < 2 else self.rotation_spread_deg / math.sqrt(n - 1)

    @property
    def translation_standard_error_m(self) -> float | None:
        """Standard error of the mean's translation; None for one sample (see above)."""
        n = self.num_used
        return None if n < 2 else self.translation_spread_m / math.sqrt(n - 1)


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
    samples are not thinned out by their own precision.

    :param transforms: (N, 4, 4) estimates of ``T_parent_child``, N >= 1.
    :param weights: (N,) non-negative weights of the mean (e.g. inlier counts); None = equal.
    :param gate_medians: width of the gates in median deviations.
    :param min_rotation_gate_deg: floor of the rotation gate [deg].
    :param min_translation_gate_m: floor of the translation gate [m].
    :param max_iterations: cap on gate-and-average rounds (it stops when the kept set repeats).
    :returns: the estimate with per-sample deviations and the kept mask.
    :raises InputError: no transforms, a non-rigid one, bad weights or gate settings.
    """
    Ts = _as_transforms(transforms)
    w = _as_weights(weights, len(Ts))
    if not (gate_medians > 0 and min_rotation_gate_deg > 0 and min_translation_gate_m > 0
            and max_iterations >= 1):
        raise InputError('gate_medians, min_rotation_gate_deg and min_translation_gate_m must be '
                         'positive and max_iterations at least 1')
    # Pairwise deviations in units of the gate floors; the medoid minimises their median.
    rot, trans = relative_motion(Ts[:, None], Ts[None, :])
    pair_cost = rot / min_rotation_gate_deg + trans / min_translation_gate_m
    center = Ts[int(np.argmin(np.median(pair_cost, axis=1)))]
    used = np.ones(len(Ts), dtype=bool)
    rot_gate, trans_gate = math.inf, math.inf
    for _ in range(max_iterations):
        rot_dev, trans_dev = relative_motion(center, Ts)
        rot_gate = max(min_rotation_gate_deg, gate_medians * float(np.median(rot_dev[used])))
        trans_gate = max(min_translation_gate_m,
                         gate_medians * float(np.median(trans_dev[used])))
        keep = (rot_dev <= rot_gate) & (trans_dev <= trans_gate)
        if not (w[keep] > 0).any():  # only zero-weight samples near: keep the nearest weighted
            keep = np.zeros_like(used)
            cost = np.where(w > 0, rot_dev / rot_gate + trans_dev / trans_gate, np.inf)
            keep[int(np.argmin(cost))] = True
        center = _mean(Ts[keep], w[keep])
        if np.array_equal(keep, used):
            break
        used = keep
    rot_dev, trans_dev = relative_motion(center, Ts)
    return ExtrinsicEstimate(T_parent_child=center, used=used,
                             rotation_deviation_deg=np.asarray(rot_dev, dtype=np.float64),
                             translation_deviation_m=np.asarray(trans_dev, dtype=np.float64),
                             rotation_gate_deg=float(rot_gate),
                             translation_gate_m=float(trans_gate))


def rpy_from_matrix(R: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw [rad] about the fixed axes x, y, z (URDF): ``R = Rz(y) Ry(p) Rx(r)``.

    :param R: (3, 3) rotation.
    :returns: roll and yaw in (-pi, pi], pitch in [-pi/2, pi/2]; at pitch +-pi/2 (gimbal lock)
        roll is 0 and yaw takes the whole turn about the vertical.
    """
    R = np.asarray(R, dtype=np.float64)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:  # x axis vertical: only roll - yaw (or roll + yaw) is defined
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    return roll, pitch, yaw


def _quaternion_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    q = q / np.linalg.norm(q)
    if q[3] < 0:  # one of the two signs, w >= 0, for a stable file
        q = -q
    return tuple(float(v) for v in q)  # type: ignore[return-value]


def _g(value: float, digits: int = 9) -> float:
    return float(f'{value:.{digits}g}')


def extrinsic_dict(estimate: ExtrinsicEstimate, parent_frame: str,
                   child_frame: str) -> dict:
    """The estimate as plain data: frames, translation, quaternion, rpy, matrix, snippets.

    :param estimate: from :func:`average_extrinsic`.
    :param parent_frame: frame of the registration target (the LiDAR).
    :param child_frame: frame of the registration source (the camera).
    :returns: a dict that :func:`extrinsic_yaml` writes; only finite floats, strings and ints.
    """
    T = estimate.T_parent_child
    x, y, z = (_g(v) for v in T[:3, 3])
    qx, qy, qz, qw = (_g(v) for v in _quaternion_xyzw(T[:3, :3]))
    roll, pitch, yaw = (_g(v) for v in rpy_from_matrix(T[:3, :3]))
    rot_se, trans_se = estimate.rotation_standard_error_deg, estimate.translation_standard_error_m
    return {
        'convention': f'p_{parent_frame} = T * p_{child_frame} (the pose of {child_frame} in '
                      f'{parent_frame})',
        'parent_frame': parent_frame,
        'child_frame': child_frame,
        'translation': {'x': x, 'y': y, 'z': z},
        'rotation': {'x': qx, 'y': qy, 'z': qz, 'w': qw},
        'rpy': {'roll': roll, 'pitch': pitch, 'yaw': yaw},
        'matrix': [[_g(v) for v in row] for row in T.tolist()],
        'urdf': (f'<joint name="{parent_frame}_to_{child_frame}" type="fixed"><parent '
                 f'link="{parent_frame}"/><child link="{child_frame}"/><origin '
                 f'xyz="{x:g} {y:g} {z:g}" rpy="{roll:g} {pitch:g} {yaw:g}"/></joint>'),
        'static_transform_publisher': (
            f'ros2 run tf2_ros static_transform_publisher --x {x:g} --y {y:g} --z {z:g} '
            f'--qx {qx:g} --qy {qy:g} --qz {qz:g} --qw {qw:g} --frame-id {parent_frame} '
            f'--child-frame-id {child_frame}'),
        'samples': {
            'total': estimate.num_samples,
            'used': estimate.num_used,
            'rotation_spread_deg': _g(estimate.rotation_spread_deg, 4),
            'translation_spread_m': _g(estimate.translation_spread_m, 4),
            'rotation_standard_error_deg': None if rot_se is None else _g(rot_se, 4),
            'translation_standard_error_m': None if trans_se is None else _g(trans_se, 4),
            'rotation_gate_deg': _g(estimate.rotation_gate_deg, 4),
            'translation_gate_m': _g(estimate.translation_gate_m, 4),
        },
    }


def extrinsic_yaml(estimate: ExtrinsicEstimate, parent_frame: str, child_frame: str) -> str:
    """The estimate as a commented YAML document (see :func:`extrinsic_dict`).

    Translation in metres, quaternion (x, y, z, w), rpy in radians about the fixed axes x, y, z
    as URDF reads them, the 4 x 4 matrix row-major.
    """
    import yaml

    header = (f'# Extrinsic of {child_frame} in {parent_frame}: p_{parent_frame} = T * '
              f'p_{child_frame}.\n'
              '# translation [m]; rotation: unit quaternion (x, y, z, w); rpy [rad]: roll, '
              'pitch, yaw\n# about the fixed axes x, y, z (URDF: R = Rz(yaw) Ry(pitch) '
              'Rx(roll)); matrix: 4 x 4, row-major.\n')
    body = yaml.safe_dump(extrinsic_dict(estimate, parent_frame, child_frame),
                          sort_keys=False, default_flow_style=None, width=1000)
    return header + body
