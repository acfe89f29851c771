"""Pose covariance of a registration result, in the convention of ``PoseWithCovariance``.

Semantics: the 6 x 6 covariance of the camera pose in the map frame, ordered
``(x, y, z, rot_x, rot_y, rot_z)``: the position error in map axes [m^2] and the orientation
error as a small rotation about the fixed map axes applied on the left of the rotation [rad^2]
(``R_true = Exp(dtheta) R``), as REP-103 / ``robot_localization`` read it.

It is the Gauss-Newton covariance of the point-to-point fit over the inlier correspondences,
``cov = scale * sigma^2 * (sum_i J_i^T J_i)^-1`` with ``J_i = [I, -[R s_i]x]``, where ``sigma`` is
the per-axis residual standard deviation (never below a noise floor). It treats correspondences
as independent, so it is optimistic; ``scale`` inflates it. Directions the correspondences do not
constrain (a degenerate view) get the maximum variance instead of an infinite one, so the matrix is
always finite, symmetric and positive definite.
"""

from __future__ import annotations

import numpy as np

__all__ = ['pose_covariance']


def _skew(v: np.ndarray) -> np.ndarray:
    """(K, 3, 3) cross-product matrices of (K, 3) vectors."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def pose_covariance(T_target_source: np.ndarray, source: np.ndarray, target: np.ndarray, *,
                    noise_floor: float = 0.01, scale: float = 1.0, min_variance: float = 1e-9,
                    max_variance: float = 1e2) -> np.ndarray:
    """Covariance of ``T_target_source`` from its inlier correspondences.

    :param T_target_source: (4, 4) transform mapping source (camera) points into the target
        (map) frame.
    :param source: (K, 3) source ends of the inlier correspondences, source frame [m].
    :param target: (K, 3) target ends, target frame [m].
    :param noise_floor: lower bound of the residual standard deviation ``sigma`` [m].
    :param scale: multiplier of the whole matrix.
    :param min_variance: lower clip of the eigenvalues (keeps the matrix positive definite).
    :param max_variance: upper clip of the eigenvalues, and the variance of unconstrained
        directions.
    :returns: (6, 6) float64 covariance, order ``(x, y, z, rot_x, rot_y, rot_z)``, units m^2,
        m rad, rad^2.
    """
    T = np.asarray(T_target_source, dtype=np.float64)
    source = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    target = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    keep = np.isfinite(source).all(axis=1) & np.isfinite(target).all(axis=1)
    source, target = source[keep], target[keep]
    if len(source) == 0 or not np.isfinite(T).all():
        return np.eye(6) * max_variance

    rotated = source @ T[:3, :3].T                                        # (K, 3)
    residual = rotated + T[:3, 3] - target                                # (K, 3)
    sigma2 = max(float(np.mean(np.sum(residual ** 2, axis=1))) / 3.0, noise_floor ** 2)

    jac = np.concatenate([np.broadcast_to(np.eye(3), (len(source), 3, 3)), -_skew(rotated)],
                         axis=2)                                          # (K, 3, 6)
    hessian = np.einsum('kij,kil->jl', jac, jac)                          # (6, 6)
    eigval, eigvec = np.linalg.eigh(hessian)
    # Eigenvalues far below the largest mean the direction is unconstrained.
    tiny = max(float(eigval[-1]), 1.0) * 1e-12
    with np.errstate(divide='ignore'):
        variance = np.where(eigval > tiny, scale * sigma2 / np.maximum(eigval, tiny),
                            max_variance)
    variance = np.clip(variance, min_variance, max_variance)
    cov = (eigvec * variance) @ eigvec.T
    return 0.5 * (cov + cov.T)
