"""``sensor_msgs/PointCloud2`` <-> numpy conversion.

The decoder builds a structured numpy dtype from the message's fields and views ``msg.data``
through it without copying, honouring ``point_step`` padding, field offsets and counts, the
byte order (``is_bigendian``), organised clouds (``height > 1``) and ``row_step`` padding.
``is_dense`` is never trusted: points are filtered with ``isfinite`` after x, y and z are picked.

Colours follow the PCL / RViz convention: a FLOAT32 (or UINT32, INT32) field named ``rgb`` or
``rgba`` whose 32 bits hold ``0xAARRGGBB``. The encoder writes alpha 0 (``0x00RRGGBB``), whose
float bit pattern can never be a NaN.
"""

from __future__ import annotations

from typing import Iterable

from builtin_interfaces.msg import Time
import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from ..core.errors import InputError
from ..core.geometry import keep_overflowed, reaches_far

__all__ = [
    'DATATYPES', 'PointCloud2Error', 'colour_field', 'describe', 'fields_dtype', 'pack_rgb',
    'pointcloud2_to_xyz', 'pointcloud2_to_xyz_rgb', 'read_fields', 'unpack_rgb',
    'xyz_to_pointcloud2',
]

#: PointField datatype constant -> numpy type code (byte order added per message).
DATATYPES: dict[int, str] = {
    PointField.INT8: 'i1',
    PointField.UINT8: 'u1',
    PointField.INT16: 'i2',
    PointField.UINT16: 'u2',
    PointField.INT32: 'i4',
    PointField.UINT32: 'u4',
    PointField.FLOAT32: 'f4',
    PointField.FLOAT64: 'f8',
}

_COLOUR_FIELDS = ('rgb', 'rgba')
#: Datatypes a packed colour can have (4 bytes, 0xAARRGGBB).
_PACKED_COLOUR_TYPES = (PointField.FLOAT32, PointField.UINT32, PointField.INT32)


class PointCloud2Error(InputError):
    """A PointCloud2 message is malformed or lacks a required field; the message says how."""


def fields_dtype(msg: PointCloud2, names: Iterable[str] | None = None, *,
                 check_fit: bool = True) -> np.dtype:
    """Structured dtype of one point of ``msg`` (its itemsize is ``msg.point_step``).

    :param msg: the cloud message.
    :param names: fields to include (all when ``None``); each must exist in ``msg.fields``.
    :param check_fit: require every field to lie inside ``point_step``; when False (for a cloud
        without points) the itemsize grows to hold the fields instead.
    :returns: a structured dtype with the fields at their byte offsets, in the message's byte
        order; a field with ``count > 1`` becomes a sub-array of shape ``(count,)``.
    :raises PointCloud2Error: on an unknown datatype, a field outside ``point_step``, a
        missing field name, or a wanted one that the message holds twice (a repeated name
        among the fields not wanted, such as PCL's ``_`` padding, is left alone).
    """
    order = '>' if msg.is_bigendian else '<'
    by_name: dict[str, PointField] = {}
    repeated: set[str] = set()
    for f in msg.fields:
        if f.name in by_name:
            repeated.add(f.name)
        else:
            by_name[f.name] = f
    # A name asked for twice is read once.
    wanted = ([n for n in by_name if n not in repeated] if names is None
              else list(dict.fromkeys(names)))
    twice = [n for n in wanted if n in repeated]
    if twice:
        raise PointCloud2Error(f'PointCloud2 has the field {twice[0]!r} twice')
    missing = [n for n in wanted if n not in by_name]
    if missing:
        raise PointCloud2Error(
            f'PointCloud2 lacks the field(s) {", ".join(missing)} (it has: '
            f'{", ".join(by_name) or "no fields"})')
    spec: dict[str, list] = {'names': [], 'formats': [], 'offsets': [],
                             'itemsize': int(msg.point_step)}
    for name in wanted:
        f = by_name[name]
        code = DATATYPES.get(f.datatype)
        if code is None:
            raise PointCloud2Error(f'PointCloud2 field {name!r} has unknown datatype '
                                   f'{f.datatype} (valid: 1..8)')
        count = max(int(f.count), 1)
        base = np.dtype(order + code)
        end = int(f.offset) + base.itemsize * count
        if end > spec['itemsize'] and not check_fit:
            spec['itemsize'] = end
        elif end > spec['itemsize']:
            raise PointCloud2Error(
                f'PointCloud2 field {name!r} (offset {f.offset}, {count} x {base.itemsize} '
                f'bytes) does not fit in point_step {msg.point_step}')
        spec['names'].append(name)
        spec['formats'].append(base if count == 1 else (base, (count,)))
        spec['offsets'].append(int(f.offset))
    try:
        return np.dtype(spec)
    except (ValueError, TypeError, OverflowError) as exc:
        # Sizes numpy cannot lay out (a point_step, offset or count beyond a C int).
        raise PointCloud2Error(f'PointCloud2 fields cannot be laid out (point_step '
                               f'{msg.point_step}): {exc}') from None


def _points_view(msg: PointCloud2, names: Iterable[str] | None) -> np.ndarray:
    """Zero-copy (height, width) structured view of ``msg.data`` (read-only)."""
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    data = msg.data
    size = len(data)
    if height == 0 or width == 0:
        # No point: no data, or only rows of padding (row_step x height bytes).
        if size != 0 and size != row_step * height:
            raise PointCloud2Error(
                f'PointCloud2 is {height} x {width} points but carries {size} data bytes')
        return np.empty((height, width), dtype=fields_dtype(msg, names, check_fit=False))
    if point_step <= 0:
        raise PointCloud2Error(f'PointCloud2 point_step must be positive, got {point_step}')
    dtype = fields_dtype(msg, names)
    if row_step < width * point_step:
        raise PointCloud2Error(
            f'PointCloud2 row_step {row_step} is smaller than width x point_step = '
            f'{width} x {point_step}')
    if size != row_step * height:
        raise PointCloud2Error(
            f'PointCloud2 data has {size} bytes, expected row_step x height = '
            f'{row_step} x {height} = {row_step * height}')
    buffer = np.frombuffer(data, dtype=np.uint8)
    view = np.ndarray((height, width), dtype=dtype, buffer=buffer,
                      strides=(row_step, point_step))
    view.flags.writeable = False
    return view


def _native(values: np.ndarray) -> np.ndarray:
    """Copy into native byte order (always a new contiguous array)."""
    return np.ascontiguousarray(values, dtype=values.dtype.newbyteorder('='))


def read_fields(msg: PointCloud2, names: Iterable[str] | None = None, *,
                keep_organized: bool = False) -> dict[str, np.ndarray]:
    """Decode named fields of every point, without filtering anything.

    :param msg: the cloud message.
    :param names: field names to read (all fields when ``None``).
    :param keep_organized: return ``(height, width)`` arrays instead of flat ``(N,)`` ones,
        ``N = height * width`` in row-major order.
    :returns: ``{name: array}`` in native byte order with the field's own dtype; shape
        ``(N,)`` (or ``(height, width)``), with a trailing ``(count,)`` axis when ``count > 1``.
    :raises PointCloud2Error: on a malformed message or a missing field.
    """
    view = _points_view(msg, names)
    if not keep_organized:
        view = view.reshape(-1)
    return {name: _native(view[name]) for name in view.dtype.names or ()}


def _xyz_organized(msg: PointCloud2, drop_origin: bool = False,
                   large_as_float64: bool = False) -> np.ndarray:
    """(height, width, 3) float32 coordinates; a point with any non-finite coordinate (or,
    with ``drop_origin``, one exactly at (0, 0, 0)) is NaN. With ``large_as_float64``, FLOAT64,
    INT32 and UINT32 coordinates beyond :data:`~cross_pcr_ros.core.geometry.LARGE_COORDINATE`
    stay exact, in float64."""
    if not msg.fields and not len(msg.data) and int(msg.height) * int(msg.width) == 0:
        # A bare message (no fields, no points: "nothing" from some publishers) is an empty
        # cloud, not a malformed one.
        return np.empty((int(msg.height), int(msg.width), 3), dtype=np.float32)
    view = _points_view(msg, ('x', 'y', 'z'))
    for axis in 'xyz':
        if view.dtype.fields[axis][0].shape:
            raise PointCloud2Error(f'PointCloud2 field {axis!r} must have count 1')
    dtype = np.float32
    kinds = {a: view.dtype.fields[a][0] for a in 'xyz'}
    # FLOAT64, INT32 and UINT32 axes hold values float32 would round (a UTM northing in whole
    # metres or centimetres as much as a FLOAT64 one).
    wide = [a for a, t in kinds.items() if t.itemsize == 8 or (t.kind in 'iu' and t.itemsize >= 4)]
    # Any such axis that reaches far (UTM x and y beside a FLOAT32 z): float32 would round it.
    if large_as_float64 and any(reaches_far(view[a]) for a in wide):
        dtype = np.float64
    xyz = np.empty(view.shape + (3,), dtype=dtype)
    with np.errstate(over='ignore', invalid='ignore'):
        for i, axis in enumerate('xyz'):
            xyz[..., i] = view[axis]
            if dtype == np.float32 and kinds[axis].kind == 'f' and kinds[axis].itemsize == 8:
                # A DBL_MAX marker kept at FLT_MAX, as the registrar keeps it in float64 arrays.
                keep_overflowed(xyz.reshape(-1, 3)[:, i], view[axis].reshape(-1))
    # Column by column: a third of the time of isfinite over (..., 3) and all(axis=-1).
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    valid = np.isfinite(x)
    valid &= np.isfinite(y)
    valid &= np.isfinite(z)
    if drop_origin:
        valid &= (x != 0) | (y != 0) | (z != 0)
    xyz[~valid] = np.nan
    return xyz


def pointcloud2_to_xyz(msg: PointCloud2, *, keep_organized: bool = False,
                       drop_origin: bool = False, large_as_float64: bool = False
                       ) -> np.ndarray:
    """Decode the x, y, z coordinates of a cloud.

    Any numeric datatype is accepted for x, y and z (FLOAT64 included) and cast to float32
    (unless ``large_as_float64`` keeps a UTM map in float64); a finite FLOAT64 value beyond the
    float32 range (a DBL_MAX invalid-point marker) comes back at float32's extreme, as an FLT_MAX
    marker does, for the registrar to refuse or range-gate; NaN and infinite ones are dropped.

    :param msg: the cloud message.
    :param keep_organized: keep the ``(height, width)`` layout and mark invalid points NaN
        instead of dropping them.
    :param drop_origin: also treat points exactly at (0, 0, 0) as invalid: drivers such as
        Ouster's and Livox's mark a missing return so, and a depth of 0 means no depth.
    :param large_as_float64: keep the coordinates as float64 when a FLOAT64, INT32 or UINT32
        one of them (x and y of a UTM map beside a FLOAT32 z, say) reaches beyond
        :data:`~cross_pcr_ros.core.geometry.LARGE_COORDINATE` (a map in UTM, which float32
        would round to 0.5 m); the registrar takes a local origin for them.
    :returns: (N, 3) float32 (float64 under ``large_as_float64``) finite points in
        ``msg.header.frame_id`` [m] (row-major order), or (height, width, 3) with NaN rows for
        invalid points when ``keep_organized``.
    :raises PointCloud2Error: on a malformed message or missing x/y/z.
    """
    xyz = _xyz_organized(msg, drop_origin, large_as_float64)
    if keep_organized:
        return xyz
    flat = xyz.reshape(-1, 3)
    return np.ascontiguousarray(flat[~np.isnan(flat[:, 0])])


def colour_field(msg: PointCloud2) -> str | None:
    """Name of the packed colour field (``rgb`` or ``rgba``) of ``msg``, or ``None``: the first
    of them in that order that is readable as one (FLOAT32, UINT32 or INT32, count 1), so that
    an unusable ``rgb`` beside a valid ``rgba`` does not hide the colours."""
    usable = {f.name for f in msg.fields
              if f.datatype in _PACKED_COLOUR_TYPES and max(int(f.count), 1) == 1}
    return next((n for n in _COLOUR_FIELDS if n in usable), None)


def pointcloud2_to_xyz_rgb(msg: PointCloud2, *, drop_origin: bool = False,
                           ) -> tuple[np.ndarray, np.ndarray | None]:
    """Decode finite points and, when the cloud has a packed ``rgb``/``rgba`` field (4 bytes:
    FLOAT32, UINT32 or INT32, count 1), their colours.

    :param msg: the cloud message.
    :param drop_origin: as in :func:`pointcloud2_to_xyz`.
    :returns: ``(points, colours)``: (N, 3) float32 finite points [m] and (N, 3) uint8 RGB of
        the same points, or ``None`` when the cloud has no packed colour field or one of
        another layout (the colours are optional: the points are still decoded).
    :raises PointCloud2Error: on a malformed message or missing x/y/z.
    """
    xyz = _xyz_organized(msg, drop_origin).reshape(-1, 3)
    keep = ~np.isnan(xyz[:, 0])
    points = np.ascontiguousarray(xyz[keep])
    name = colour_field(msg)
    if name is None:
        return points, None
    try:
        packed = read_fields(msg, (name,))[name]
        if packed.ndim != 1:
            return points, None
        return points, unpack_rgb(packed[keep])
    except PointCloud2Error:
        return points, None


def unpack_rgb(packed: np.ndarray, *, alpha: bool = False) -> np.ndarray:
    """Split packed ``0xAARRGGBB`` colours.

    :param packed: (...) float32 (PCL's packed ``rgb``/``rgba``) or uint32/int32 values, native
        byte order (as :func:`read_fields` returns them).
    :param alpha: also return the alpha byte.
    :returns: (..., 3) uint8 RGB, or (..., 4) uint8 RGBA when ``alpha``.
    :raises PointCloud2Error: on another dtype.
    """
    packed = np.asarray(packed)
    if packed.dtype.itemsize != 4 or packed.dtype.kind not in 'fui':
        raise PointCloud2Error(f'packed colours must be 4-byte values, got {packed.dtype}')
    bits = np.ascontiguousarray(packed, dtype=packed.dtype.newbyteorder('=')).view(np.uint32)
    channels = [(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF]
    if alpha:
        channels.append(bits >> 24)
    return np.stack(channels, axis=-1).astype(np.uint8)


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """Pack colours as ``0x00RRGGBB`` into float32 bit patterns (never NaN: alpha is 0).

    :param rgb: (..., 3) uint8 colours (other integer dtypes are accepted when in 0..255).
    :returns: (...) float32 packed colours.
    :raises PointCloud2Error: on a wrong shape or out-of-range values.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim < 1 or rgb.shape[-1] != 3:
        raise PointCloud2Error(f'rgb must have shape (..., 3), got {rgb.shape}')
    if rgb.dtype != np.uint8:
        if rgb.dtype.kind not in 'ui' or rgb.size and (rgb.min() < 0 or rgb.max() > 255):
            raise PointCloud2Error(f'rgb must be uint8 (0..255), got {rgb.dtype}')
    c = rgb.astype(np.uint32)
    return ((c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]).view(np.float32)


def xyz_to_pointcloud2(points: np.ndarray, *, frame_id: str, stamp: Time | None = None,
                       rgb: np.ndarray | None = None,
                       large_as_float64: bool = False) -> PointCloud2:
    """Encode points (and optional colours) as a little-endian PointCloud2.

    The message has FLOAT32 fields ``x``, ``y``, ``z`` (offsets 0, 4, 8) and, when ``rgb`` is
    given, a FLOAT32 ``rgb`` field at offset 12 holding ``0x00RRGGBB``; with
    ``large_as_float64`` and coordinates beyond
    :data:`~cross_pcr_ros.core.geometry.LARGE_COORDINATE` (a map in UTM, which float32 would
    round to 0.5 m), FLOAT64 ``x``, ``y``, ``z`` (offsets 0, 8, 16) and ``rgb`` at 24.

    :param points: (N, 3) points, or (H, W, 3) for an organised cloud, in ``frame_id`` [m];
        cast to float32 (or float64, above). ``is_dense`` is set only when every coordinate is
        finite.
    :param frame_id: ``header.frame_id``.
    :param stamp: ``header.stamp`` (a ``builtin_interfaces/Time``, or anything with
        ``to_msg()`` such as ``rclpy.time.Time``); zero when ``None``.
    :param rgb: optional (N, 3) (or (H, W, 3)) uint8 colours of the points.
    :returns: the message (``data`` assigned from ``bytes``, which rclpy copies fast).
    :raises PointCloud2Error: on a wrong shape of ``points`` or ``rgb``.
    """
    points = np.asarray(points)
    if points.ndim not in (2, 3) or points.shape[-1] != 3:
        raise PointCloud2Error(f'points must have shape (N, 3) or (H, W, 3), got {points.shape}')
    if points.dtype.kind not in 'fiu':
        raise PointCloud2Error(f'points must be numeric, got {points.dtype}')
    height, width = (1, points.shape[0]) if points.ndim == 2 else points.shape[:2]
    names = ['x', 'y', 'z']
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != points.shape:
            raise PointCloud2Error(f'rgb must have the shape of points {points.shape}, '
                                   f'got {rgb.shape}')
        names.append('rgb')
    wide = large_as_float64 and reaches_far(points)
    xyz = '<f8' if wide else '<f4'
    formats = [xyz] * 3 + ['<f4'] * (len(names) - 3)
    cloud = np.empty((height, width), dtype={'names': names, 'formats': formats})
    offsets = [cloud.dtype.fields[n][1] for n in names]
    flat = points.reshape(height, width, 3)
    with np.errstate(over='ignore', invalid='ignore'):
        cloud['x'], cloud['y'], cloud['z'] = flat[..., 0], flat[..., 1], flat[..., 2]
    if rgb is not None:
        cloud['rgb'] = pack_rgb(rgb.reshape(height, width, 3))

    msg = PointCloud2()
    if stamp is not None:
        msg.header.stamp = stamp if isinstance(stamp, Time) else stamp.to_msg()
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(height), int(width)
    msg.fields = [PointField(name=n, offset=int(offset), count=1,
                             datatype=PointField.FLOAT64 if wide and n != 'rgb'
                             else PointField.FLOAT32)
                  for n, offset in zip(names, offsets)]
    msg.is_bigendian = False
    msg.point_step = cloud.dtype.itemsize
    msg.row_step = msg.point_step * int(width)
    msg.is_dense = bool(np.isfinite(cloud['x']).all() and np.isfinite(cloud['y']).all()
                        and np.isfinite(cloud['z']).all())
    msg.data = cloud.tobytes()
    return msg


def describe(msg: PointCloud2) -> str:
    """One-line summary of a cloud's layout, for log messages."""
    fields = ', '.join(f'{f.name}:{DATATYPES.get(f.datatype, f.datatype)}@{f.offset}'
                       + (f'x{f.count}' if f.count > 1 else '') for f in msg.fields)
    return (f'{msg.height}x{msg.width} points, point_step {msg.point_step}, row_step '
            f'{msg.row_step}, {len(msg.data)} bytes, '
            f'{"big" if msg.is_bigendian else "little"}-endian, fields [{fields}]')
