"""SE(3) helpers, input validation and batched weighted Kabsch."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def keep_overflowed(cast: np.ndarray, source: np.ndarray) -> None:
    """Put back, in place, the entries of ``cast`` (float32, contiguous or 1-D, so that its
    flattening is a view) that its cast from ``source`` (float64, as many entries) made
    infinite although they are finite: at float32's
    extreme, with their sign. A finite coordinate past float32's range (a DBL_MAX or 1e300
    invalid-point marker) is not a missing one: kept so, as an FLT_MAX marker is, the range gate
    or the refusal of far points sees it instead of losing it as a non-finite point."""
    flat_cast, flat_source = cast.reshape(-1), np.asarray(source).reshape(-1)
    lost = np.flatnonzero(np.isinf(flat_cast))
    if len(lost):
        values = flat_source[lost]
        finite = np.isfinite(values)
        top = float(np.finfo(np.float32).max)
        flat_cast[lost[finite]] = np.clip(values[finite], -top, top)


def point_array(points: object, name: str = 'points') -> np.ndarray:
    """``points`` as an array of shape (N, >=3) of real numbers, unconverted (a view where
    it can be), or a clear :class:`InputError` (wrong shape, transposed, not numbers)."""
    try:
        array = np.asarray(points)
    except (TypeError, ValueError) as exc:
        raise InputError(f'{name} is not array-like: {exc}') from exc
    if array.ndim != 2 or array.shape[1] < 3:
        raise InputError(f'{name} must have shape (N, 3) or (N, >3), got {array.shape} '
                         f'({array.dtype})')
    if array.shape[0] in (3, 4) and array.shape[1] > 4:
        raise InputError(f'{name} has shape {array.shape}: it looks transposed; pass (N, 3) '
                         'points, one per row')
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise InputError(f'{name} must hold real numbers, got dtype {array.dtype}')
    return array


def as_points(points: object, name: str = 'points', *, min_points: int = 1) -> np.ndarray:
    """Validate and convert an input cloud to a contiguous (N, 3) float32 array.

    Extra columns (intensity, colour) are dropped; rows with a non-finite coordinate are removed.
    A finite float64 coordinate beyond float32's range is kept at float32's extreme (not
    dropped as the inf a cast makes of it), so that a cloud with such markers is refused with
    their count, or range-gated, as one with FLT_MAX markers is.

    :param points: array-like of shape (N, >=3), any real dtype.
    :param name: argument name used in error messages.
    :param min_points: minimum number of finite points required.
    :raises InputError: on a wrong shape or dtype, or fewer than ``min_points`` finite points.
    """
    array = point_array(points, name)
    with np.errstate(over='ignore'):   # float64 beyond float32's range: inf, mended below
        xyz = np.ascontiguousarray(array[:, :3], dtype=np.float32)
    # Column by column: an all() over the short axis is an order of magnitude slower.
    finite = np.isfinite(xyz[:, 0]) & np.isfinite(xyz[:, 1]) & np.isfinite(xyz[:, 2])
    if not finite.all():
        if array.dtype.kind == 'f' and array.dtype.itemsize > 4:
            lost = np.flatnonzero(~finite)
            restored = xyz[lost]
            keep_overflowed(restored, array[lost, :3])
            xyz[lost] = restored
            finite[lost] = np.isfinite(restored).all(axis=1)
        xyz = np.ascontiguousarray(xyz[finite])
    if len(xyz) < min_points:
        raise InputError(f'{name} has {len(xyz)} finite points of {len(array)}; at least '
                         f'{min_points} needed')
    return xyz


#: Coordinates beyond this magnitude [m] are registered about a local origin: float32, which the
#: pipeline computes in, resolves 1 mm up to here (its spacing at 1e4 m is 0.98 mm).
LARGE_COORDINATE = 1e4
#: Farthest a point may lie from its cloud's (local) origin [m]: 10 000 km, beyond any coordinate
#: of a frame on Earth. Beyond it a point is an invalid-point marker (FLT_MAX, 1e20), whose
#: per-axis voxel key would overflow.
MAX_REACH = 1e7
#: float32 input beyond this magnitude [m] is refused: its spacing there is 7.8 mm and more
#: (0.5 m at UTM northings of 4.5e6 m), lost before any origin could be taken.
FLOAT32_COORDINATE_LIMIT = 1e5
#: Input in a float type narrower than float32 (float16) is refused where its coordinates are
#: further apart than this [m] (float16: beyond 16 m from the origin).
COARSEST_SPACING = 0.01


def reaches_far(values: np.ndarray) -> bool:
    """Whether any finite entry of ``values`` (any shape) lies beyond
    :data:`LARGE_COORDINATE` in magnitude; NaN is skipped, an empty array is not far."""
    values = np.asarray(values)
    if values.size == 0:
        return False
    with np.errstate(invalid='ignore'):
        magnitude = np.abs(values)
        # inf is not a coordinate (a dropped return): only finite entries count.
        return bool(np.any((magnitude > LARGE_COORDINATE) & np.isfinite(magnitude)))


def as_local_points(points: object, name: str = 'points', *,
                    min_points: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """:func:`as_points` about a local origin when the coordinates are large (a map in UTM).

    :returns: ``(xyz, origin)``: (N, 3) float32 finite points ``p - origin`` and the (3,)
        float64 origin: zeros when the median point lies within :data:`LARGE_COORDINATE` of
        the frame's origin (then ``xyz`` is what :func:`as_points` returns, to the bit; a few
        stray far points do not move the cloud), else the floor of the median point, taken
        before any rounding to float32. The median is over the points within
        :data:`MAX_REACH` (invalid-point markers, however many, do not move it).
    :raises InputError: as :func:`as_points`, on float32 (or narrower) input whose median
        point lies beyond :data:`FLOAT32_COORDINATE_LIMIT`, and on float16 input whose
        coordinates reach where they lie more than :data:`COARSEST_SPACING` apart.
    """
    try:
        array = np.asarray(points)
    except (TypeError, ValueError) as exc:
        raise InputError(f'{name} is not array-like: {exc}') from exc
    if np.issubdtype(array.dtype, np.integer):
        # Integer coordinates (millimetres, say) are exact: float64 keeps them so far out.
        array = array.astype(np.float64)
    if array.ndim == 2 and array.shape[1] >= 3:
        refuse_coarse_floats(array[:, :3], name)
    if (array.ndim != 2 or array.shape[1] < 3 or len(array) == 0
            or (array.shape[0] in (3, 4) and array.shape[1] > 4)
            or not np.issubdtype(array.dtype, np.floating)):
        return as_points(array, name, min_points=min_points), np.zeros(3)   # or its error
    xyz = array[:, :3]
    if not reaches_far(xyz):
        return as_points(array, name, min_points=min_points), np.zeros(3)
    finite = np.isfinite(xyz[:, 0]) & np.isfinite(xyz[:, 1]) & np.isfinite(xyz[:, 2])
    if not finite.any():
        return as_points(array, name, min_points=min_points), np.zeros(3)
    # The median of the points that can be coordinates (within MAX_REACH), in float64: a
    # frame mostly of invalid-point markers (FLT_MAX, 1e20) must not have its origin taken at
    # a marker (its valid points were then refused as far, or gated away), and a float32
    # median of FLT_MAX overflows.
    candidates = xyz[finite].astype(np.float64)
    plausible = np.abs(candidates).max(axis=1) <= MAX_REACH
    if not plausible.any():
        return as_points(array, name, min_points=min_points), np.zeros(3)
    centre = np.median(candidates[plausible], axis=0)
    reach = float(np.abs(centre).max())
    if reach <= LARGE_COORDINATE:
        return as_points(array, name, min_points=min_points), np.zeros(3)
    if array.dtype.itemsize < 8 and reach > FLOAT32_COORDINATE_LIMIT:
        spacing = float(np.spacing(np.float32(reach)))
        raise InputError(f'{name} has {array.dtype} coordinates about {reach:.6g} m from its '
                         f'origin, where they are only {spacing:g} m apart: pass float64 '
                         'points (a map in UTM, say), or subtract a local origin first')
    origin = np.floor(centre)
    local = np.ascontiguousarray(candidates - origin, dtype=np.float32)   # cast once, above
    if len(local) < min_points:
        raise InputError(f'{name} has {len(local)} finite points of {len(array)}; at least '
                         f'{min_points} needed')
    return local, origin


def refuse_coarse_floats(xyz: np.ndarray, name: str) -> None:
    """Refuse (..., C) coordinates (C = 3 for points, 1 for one stored field) in a float type
    narrower than float32 (float16) where they lie more than :data:`COARSEST_SPACING` apart:
    float16 never reaches the float32 limit (its largest value is 65504), but its spacing is
    2 m at 3000 m.

    :raises InputError: naming ``name``, the reach and the spacing there.
    """
    xyz = np.asarray(xyz)
    if not (xyz.dtype.kind == 'f' and xyz.dtype.itemsize < 4) or xyz.size == 0:
        return
    flat = xyz.reshape(-1, xyz.shape[-1])
    reach = float(np.abs(flat[np.isfinite(flat).all(axis=1)]).max(initial=0.0))
    spacing = float(np.spacing(xyz.dtype.type(reach)))
    if spacing > COARSEST_SPACING:
        raise InputError(f'{name} has {xyz.dtype} coordinates up to {reach:.6g} m from its '
                         f'origin, where they are only {spacing:g} m apart: pass float32 or '
                         'float64 points')


def finite_number(value: object, name: str, unit: str = 'm') -> float:
    """``value`` as a float, or :class:`InputError` when it is not a finite real number.

    Text such as ``'1.5'`` and booleans are refused: ``float()`` would take them, and a
    caller who passes them has mixed up an argument.

    :param value: an int, float, numpy real scalar or 0-d array.
    :param name: the argument's name, for the message.
    :param unit: its unit, for the message.
    """
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]   # a 0-d array: its scalar
    ok = (isinstance(value, (int, float, np.integer, np.floating))
          and not isinstance(value, (bool, np.bool_)))
    try:
        number = float(value) if ok else float('nan')
    except OverflowError:   # an int too large for a float
        number = float('inf')
    if not np.isfinite(number):
        raise InputError(f'{name} must be a finite number [{unit}], got {value!r}')
    return number


def holds_bool(value: object) -> bool:
    """Whether ``value`` is a boolean or a (nested) list or tuple holding one: numpy reads
    ``[True, 0, 0]`` as integers, so a dtype check alone does not see it."""
    if isinstance(value, (bool, np.bool_)):
        return True
    return isinstance(value, (list, tuple)) and any(holds_bool(x) for x in value)


def unit_vector(vector: np.ndarray) -> np.ndarray:
    """``vector`` divided by its norm, scaled by its largest component first, so that
    components near 1e200 (whose norm overflows to inf) still give their direction.

    :param vector: (N,) finite, not all zero.
    :returns: (N,) float64 unit vector.
    """
    vector = np.asarray(vector, dtype=np.float64)
    vector = vector / np.abs(vector).max()
    return vector / np.linalg.norm(vector)


def translated(T: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """``Tr(offset) @ T``: the (4, 4) transform ``T`` with ``offset`` (3,) added to its
    translation (a transform into a frame whose origin moved by ``-offset``)."""
    out = np.array(T, dtype=np.float64)
    out[:3, 3] += offset
    return out


def as_transform(matrix: object, name: str = 'transform', *, tol: float = 1e-3) -> np.ndarray:
    """Validate a rigid transform and return it as a (4, 4) float64 array.

    :raises InputError: if it is not 4x4, not finite, or its rotation is not orthonormal with
        determinant +1 (within ``tol``), or its last row is not ``[0, 0, 0, 1]``, or its
        translation is longer than twice :data:`MAX_REACH` (no two frames of points within
        reach of their origins lie that far apart: a unit mix-up, or an unset marker value).
    """
    try:
        raw = np.asarray(matrix)
        # real numbers only: not text, booleans or complex (whose imaginary part a cast drops)
        real = raw.dtype.kind in 'iuf' and not holds_bool(matrix)
        T = raw.astype(np.float64) if real else None
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f'{name} is not a numeric 4x4 matrix: {exc}') from exc
    if T is None:
        raise InputError(f'{name} must be a 4x4 matrix of real numbers, got dtype {raw.dtype}')
    if T.shape != (4, 4):
        raise InputError(f'{name} must be 4x4, got shape {T.shape}')
    if not np.isfinite(T).all():
        raise InputError(f'{name} has non-finite entries')
    reach = float(np.abs(T[:3, 3]).max())
    if reach > 2 * MAX_REACH:
        # Checked per axis before any norm, which would overflow on 1e300.
        raise InputError(f'{name} translates by {reach:.3g} m along an axis, more than '
                         f'{2 * MAX_REACH:g} m: no two frames within reach of the Earth lie '
                         'that far apart')
    R = T[:3, :3]
    # A rotation's entries lie in [-1, 1]; larger ones are refused before a product that
    # could overflow.
    off = np.abs(R.T @ R - np.eye(3)).max() if np.abs(R).max() <= 2.0 else np.inf
    if (off > tol or abs(np.linalg.det(R) - 1.0) > tol
            or np.abs(T[3] - [0, 0, 0, 1]).max() > tol):
        raise InputError(f'{name} is not a rigid transform (rotation not orthonormal, det != 1, '
                         f'or last row != [0, 0, 0, 1])')
    if off > 1e-12:   # within the tolerance but not a rotation: the nearest one
        U, _, Vt = np.linalg.svd(R)
        T[:3, :3] = U @ Vt
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points; returns (N, 3) in the points' dtype."""
    return (points @ T[:3, :3].T.astype(points.dtype) + T[:3, 3].astype(points.dtype))


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle(s) of (..., 3, 3) rotation matrices, in degrees.

    Uses ``atan2(|axis| sin, cos)`` rather than ``arccos((tr R - 1) / 2)``, which loses precision
    near 0 (a 1e-7 error in the trace reads as 0.05 deg).
    """
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                    R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    sin = np.linalg.norm(vee, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def relative_motion(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation angle [deg] and translation distance [m] between transforms.

    :param T_a: (..., 4, 4) transforms; broadcast against ``T_b``.
    :param T_b: (..., 4, 4) transforms.
    :returns: angle of ``R_a^T R_b`` in degrees, and ``|t_a - t_b|`` in metres.
    """
    R = np.swapaxes(T_a[..., :3, :3], -1, -2) @ T_b[..., :3, :3]
    return rotation_angle_deg(R), np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)


def continued_motion(T_a: np.ndarray, T_b: np.ndarray, fraction: float) -> np.ndarray:
    """``T_b`` moved on by ``fraction`` times the motion from ``T_a`` to ``T_b``: constant
    velocity between two poses of a sensor.

    The motion ``D = T_a^-1 T_b`` is taken in the sensor's own frame; its rotation is scaled
    along its axis and its translation linearly, and the result is ``T_b D^fraction`` (exactly
    ``T_b T_a^-1 T_b`` at 1, ``T_b`` at 0).

    :param T_a: (4, 4) earlier pose; ``T_b`` (4, 4) later pose (e.g. ``T_map_camera``).
    :param fraction: time since ``T_b`` over the time from ``T_a`` to ``T_b``.
    :returns: (4, 4) float64 pose.
    """
    from scipy.spatial.transform import Rotation

    D = invert(np.asarray(T_a, dtype=np.float64)) @ np.asarray(T_b, dtype=np.float64)
    step = np.eye(4)
    step[:3, :3] = Rotation.from_rotvec(
        Rotation.from_matrix(D[:3, :3]).as_rotvec() * float(fraction)).as_matrix()
    step[:3, 3] = D[:3, 3] * float(fraction)
    return np.asarray(T_b, dtype=np.float64) @ step


#: :func:`constant_velocity_prior` carries the last step at most this many times its own length
#: ahead: further, the poses' noise outweighs their motion.
MAX_EXTRAPOLATION = 2.0


def constant_velocity_prior(motion, stamp: float, *, max_gap: float, max_rotation_deg: float,
                            max_translation: float) -> np.ndarray | None:
    """A tracked sensor's pose at ``stamp`` [s] from its last two poses, at constant velocity
    (:func:`continued_motion`): the node's ``ros.motion_model: constant_velocity``.

    :param motion: ``[(stamp_a, T_a), (stamp_b, T_b)]``, oldest first (stamps [s], (4, 4)
        poses); fewer than two give None.
    :param max_gap: longest time [s] between the two poses, and from the later one to
        ``stamp``.
    :param max_rotation_deg: largest trusted predicted step from ``T_b`` [deg];
        ``max_translation`` the same [m] (a larger one is likelier a wrong pose than motion).
    :returns: (4, 4) predicted pose, or None where there are fewer than two poses, the stamps
        are out of order or too far apart, ``stamp`` lies more than :data:`MAX_EXTRAPOLATION`
        times their gap after the later one, or the step is too large.
    """
    if len(motion) < 2:
        return None
    (t_a, T_a), (t_b, T_b) = motion[-2:]
    if not (0.0 < t_b - t_a <= max_gap and 0.0 < stamp - t_b <= max_gap):
        return None
    fraction = (stamp - t_b) / (t_b - t_a)
    # Within rounding of the cap: a frame skipped at a fixed rate (stamps k / 3 s) is twice
    # the step to the bit only on paper.
    if fraction > MAX_EXTRAPOLATION * (1.0 + 1e-9):
        # Two poses 0.1 s apart carried 10 times further: their noise (a degree, a few
        # centimetres each) becomes a step of 17 deg and 0.4 m.
        return None
    predicted = continued_motion(T_a, T_b, fraction)
    rot, trans = relative_motion(T_b, predicted)
    if rot > max_rotation_deg or trans > max_translation:
        return None
    return predicted


def weighted_kabsch(source: np.ndarray, target: np.ndarray,
                    weights: np.ndarray | None = None, *,
                    axis: np.ndarray | None = None) -> np.ndarray:
    """Batched weighted rigid fit (Kabsch / Umeyama without scale) with determinant correction.

    Solves ``argmin_{R,t} sum_k w_k |R p_k + t - q_k|^2`` per batch element; with ``axis`` the
    rotation is restricted to turns about that axis (the closed form ``theta = atan2(B, A)`` with
    ``A = sum w q.p_perp`` and ``B = sum w q.(u x p)`` on centred points), e.g. a yaw-only fit of
    gravity-aligned clouds.

    :param source: (B, K, 3) or (K, 3) source points p.
    :param target: (B, K, 3) or (K, 3) target points q.
    :param weights: (B, K) or (K,) non-negative weights; ``None`` = uniform. A negative or
        non-finite weight counts as 0; a batch element without a positive weight falls back to
        uniform weights.
    :param axis: optional (3,) rotation axis (normalised here).
    :returns: (B, 4, 4) or (4, 4) float64 transforms mapping source into target.
    """
    single = source.ndim == 2
    P = np.atleast_3d(source.astype(np.float64)).reshape(-1, source.shape[-2], 3)
    Q = np.atleast_3d(target.astype(np.float64)).reshape(-1, target.shape[-2], 3)
    if weights is None:
        W = np.ones(P.shape[:2])
    else:
        W = np.asarray(weights, dtype=np.float64)
        if W.ndim == 1 and len(P) > 1:
            W = np.broadcast_to(W, P.shape[:2])   # one (K,) weighting for every element
        W = W.reshape(P.shape[:2])
        W = np.where(np.isfinite(W), W, 0.0).clip(min=0.0)
    total = W.sum(axis=1, keepdims=True)
    empty = total[:, 0] <= 0
    if empty.any():
        W[empty] = 1.0
        total = W.sum(axis=1, keepdims=True)
    W = W / total
    p_mean = np.einsum('bk,bkd->bd', W, P)
    q_mean = np.einsum('bk,bkd->bd', W, Q)
    Pc = P - p_mean[:, None]
    Qc = Q - q_mean[:, None]
    if axis is not None:
        R = _axis_fit(Pc, Qc, W, np.asarray(axis, dtype=np.float64))
        T = np.tile(np.eye(4), (len(R), 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = q_mean - np.einsum('bij,bj->bi', R, p_mean)
        return T[0] if single else T
    H = np.einsum('bk,bki,bkj->bij', W, Pc, Qc)  # (B, 3, 3)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.transpose(0, 2, 1) @ U.transpose(0, 2, 1)))
    d[d == 0] = 1.0
    D = np.zeros((len(d), 3, 3))
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = Vt.transpose(0, 2, 1) @ D @ U.transpose(0, 2, 1)
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = q_mean - np.einsum('bij,bj->bi', R, p_mean)
    return T[0] if single else T


def _axis_fit(Pc: np.ndarray, Qc: np.ndarray, W: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(B, 3, 3) best rotations about ``axis`` for centred (B, K, 3) points and (B, K) weights."""
    u = axis / np.linalg.norm(axis)
    perp = Pc - (Pc @ u)[..., None] * u
    A = np.einsum('bk,bkd,bkd->b', W, Qc, perp)
    B = np.einsum('bk,bkd,bkd->b', W, Qc, np.cross(u, Pc))
    theta = np.arctan2(B, A)
    return axis_angle_matrix(u, theta)


def axis_angle_matrix(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotations by ``angle`` [rad] (scalar or (B,)) about a unit ``axis`` (3,), by Rodrigues.

    :returns: (3, 3) for a scalar angle, else (B, 3, 3).
    """
    u = np.asarray(axis, dtype=np.float64)
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    a = np.asarray(angle, dtype=np.float64)
    R = (np.eye(3) + np.sin(a)[..., None, None] * K
         + (1.0 - np.cos(a))[..., None, None] * (K @ K))
    return R


def align_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) that turns direction ``a`` (3,) onto direction ``b`` (3,).

    :raises InputError: on a zero or non-finite vector.
    """
    a = np.asarray(a, dtype=np.float64).reshape(3)
    b = np.asarray(b, dtype=np.float64).reshape(3)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if not (np.isfinite(na) and np.isfinite(nb) and na > 0 and nb > 0):
        raise InputError(f'cannot align zero or non-finite vectors {a}, {b}')
    a, b = a / na, b / nb
    cross = np.cross(a, b)
    sin, cos = np.linalg.norm(cross), float(a @ b)
    if sin < 1e-12:
        if cos > 0:
            return np.eye(3)
        # Opposite: half a turn about any axis perpendicular to a.
        helper = np.eye(3)[int(np.argmin(np.abs(a)))]
        perp = np.cross(a, helper)
        return axis_angle_matrix(perp / np.linalg.norm(perp), np.pi)
    axis = cross / sin
    if sin < 1e-6:
        # Nearly opposite (or parallel): the cross product's rounding is then a large part of
        # it, along a and b; only its part perpendicular to both is the axis.
        axis = axis - (axis @ a) * a
        axis = axis - (axis @ b) * b
        axis /= np.linalg.norm(axis)
    return axis_angle_matrix(axis, np.arctan2(sin, cos))


def turn_about_centroid(levels, R: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Turn every level of a pyramid by ``R`` about the centroid of its first (dense) level.

    :param levels: sequence of (N_l, 3) point arrays [m], densest first.
    :param R: (3, 3) rotation.
    :returns: the turned levels as float32, rows unchanged, and the (4, 4) motion
        ``A = [R, c - R c]`` that maps the old coordinates to the new ones.
    """
    R = np.asarray(R, dtype=np.float64)
    c = np.asarray(levels[0], np.float64).mean(axis=0)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, c - R @ c
    turned = tuple(((np.asarray(p, np.float64) - c) @ R.T + c).astype(np.float32)
                   for p in levels)
    return turned, A
