"""Pose covariance of a registration result, in the convention of ``PoseWithCovariance``.

Semantics: the 6 x 6 covariance of the camera pose in the map frame, ordered
``(x, y, z, rot_x, rot_y, rot_z)``: the position error in map axes [m^2] and the orientation
error as a small rotation about the fixed map axes applied on the left of the rotation [rad^2]
(``R_true = Exp(dtheta) R``), as REP-103 / ``robot_localization`` read it.

What the node publishes is :func:`surface_covariance`: the Gauss-Newton covariance of the
point-to-plane fit of the camera's dense points to the map's surfaces at the answer,
``cov = scale * sigma^2 * (sum_i J_i^T J_i)^-1`` with ``J_i = [n_i, (R s_i) x n_i]`` and ``sigma``
the point-to-plane residual's standard deviation (never below a noise floor). A slide along a
wall or a floor changes no point-to-plane residual, so such a direction gets a large variance
(the view does not observe it), and the figure does not depend on which correspondences the
registration happened to end with (a tracked answer's or the matching's). :func:`pose_covariance`
is the same for given point-to-point correspondences (``J_i = [I, -[R s_i]x]``), which also
count slides along a surface as observed. Both treat correspondences as independent, so they
are optimistic; ``scale`` inflates them. Directions nothing constrains get the maximum variance
instead of an infinite one, so the matrix is always finite, symmetric and positive definite.
"""

from __future__ import annotations

import numpy as np

__all__ = ['carried_covariance', 'pose_covariance', 'surface_covariance']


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
    return _inverse(hessian, sigma2, scale=scale, min_variance=min_variance,
                    max_variance=max_variance)


def surface_covariance(T_target_source: np.ndarray, source: np.ndarray, target_points: np.ndarray,
                       target_normals: np.ndarray, target_tree, *, gate: float,
                       noise_floor: float = 0.01, scale: float = 1.0, min_variance: float = 1e-9,
                       max_variance: float = 1e2) -> np.ndarray:
    """Covariance of ``T_target_source`` from the source points on the target's surfaces.

    Each source point moved by the transform is matched to its nearest target point within
    ``gate``; the pair counts with that point's plane (points without a normal are left out).

    :param T_target_source: (4, 4) transform mapping source (camera) points into the target
        (map) frame.
    :param source: (N, 3) source points, source frame [m] (the registration's dense level).
    :param target_points: (M, 3) target points [m] in the frame of ``target_tree``;
        ``target_normals`` (M, 3) their unit normals (zero rows: none).
    :param target_tree: ``scipy.spatial.cKDTree`` of ``target_points``.
    :param gate: largest distance of a match [m] (the registrar's inlier distance).
    :param noise_floor: lower bound of the residual standard deviation ``sigma`` [m].
    :returns: (6, 6) float64 covariance as :func:`pose_covariance`'s.
    """
    T = np.asarray(T_target_source, dtype=np.float64)
    source = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    source = source[np.isfinite(source).all(axis=1)]
    if len(source) == 0 or not np.isfinite(T).all():
        return np.eye(6) * max_variance
    rotated = source @ T[:3, :3].T
    dist, idx = target_tree.query(rotated + T[:3, 3], k=1, distance_upper_bound=gate)
    found = np.isfinite(dist)
    normals = np.asarray(target_normals, dtype=np.float64)[idx[found]]
    planar = np.linalg.norm(normals, axis=1) > 0.5
    rotated, normals = rotated[found][planar], normals[planar]
    if len(rotated) == 0:
        return np.eye(6) * max_variance
    nearest = np.asarray(target_points, dtype=np.float64)[idx[found][planar]]
    residual = np.einsum('kd,kd->k', normals, rotated + T[:3, 3] - nearest)
    sigma2 = max(float(np.mean(residual ** 2)), noise_floor ** 2)
    # d r / d (t, theta) for T' = (Exp(theta) R, t + dt) about the camera: n . dt +
    # ((R s) x n) . theta.
    jac = np.concatenate([normals, np.cross(rotated, normals)], axis=1)  # (K, 6)
    return _inverse(jac.T @ jac, sigma2, scale=scale, min_variance=min_variance,
                    max_variance=max_variance)


def carried_covariance(cov: np.ndarray, lever: np.ndarray) -> np.ndarray:
    """The covariance of a frame rigidly attached to the camera (a robot's base), from the
    camera pose's.

    A turn ``dtheta`` of the camera about its own position swings the attached frame's origin,
    ``lever`` away from it, by ``dtheta x lever``; the turn itself is the same for both frames.
    So ``cov_base = J cov J^T`` with ``J = [[I, -[lever]x], [0, I]]``.

    :param cov: (6, 6) covariance of the camera pose in this module's convention.
    :param lever: (3,) from the camera's origin to the attached frame's origin, in map axes [m]
        (``R_map_camera @ t_camera_base``).
    :returns: (6, 6) float64 covariance of the attached frame's pose, same convention.
    """
    jac = np.eye(6)
    jac[:3, 3:] = -_skew(np.asarray(lever, dtype=np.float64).reshape(1, 3))[0]
    out = jac @ np.asarray(cov, dtype=np.float64) @ jac.T
    return 0.5 * (out + out.T)


def _inverse(hessian: np.ndarray, sigma2: float, *, scale: float, min_variance: float,
             max_variance: float) -> np.ndarray:
    """``scale * sigma2 * hessian^-1`` with its eigenvalues clipped (module notes)."""
    eigval, eigvec = np.linalg.eigh(hessian)
    # Eigenvalues far below the largest mean the direction is unconstrained.
    tiny = max(float(eigval[-1]), 1.0) * 1e-12
    with np.errstate(divide='ignore'):
        variance = np.where(eigval > tiny, scale * sigma2 / np.maximum(eigval, tiny),
                            max_variance)
    variance = np.clip(variance, min_variance, max_variance)
    cov = (eigvec * variance) @ eigvec.T
    return 0.5 * (cov + cov.T)
