"""PCD (Point Cloud Library) files: ``ascii``, ``binary`` and ``binary_compressed`` data.

The header names the fields with their byte size, type (``F`` float, ``I`` signed, ``U``
unsigned) and count, then ``WIDTH`` x ``HEIGHT`` (``HEIGHT > 1`` is an organised cloud),
``VIEWPOINT``, ``POINTS`` and the ``DATA`` kind. ``binary`` data is an array of packed records;
``binary_compressed`` data is ``uint32 compressed_size, uint32 size`` then an LZF stream of the
fields one after another (all ``x``, then all ``y``, ...). Colour is a 4-byte field ``rgb`` or
``rgba`` holding ``0xAARRGGBB``, stored as ``F`` (the bits of a float) or ``U``; in ``ascii``
data an ``F`` colour written as plain digits is the integer ``0xAARRGGBB`` (as PCL writes it),
one with a point or an exponent the decimal value of the float holding those bits (older
writers), and ``nan`` black. Separate
``r g b`` (or ``red green blue``) fields are read as PLY colours are.
"""

from __future__ import annotations

import os
from typing import Callable

import numpy as np

from ..core.errors import InputError
from .fields import PointCloudFields, read_bytes, row_tokens, stored_coordinates, text_rows
from .lzf import lzf_compress, lzf_decompress
from .ply import colors_to_uint8

_TYPES = {('F', 4): '<f4', ('F', 8): '<f8',
          ('I', 1): 'i1', ('I', 2): '<i2', ('I', 4): '<i4', ('I', 8): '<i8',
          ('U', 1): 'u1', ('U', 2): '<u2', ('U', 4): '<u4', ('U', 8): '<u8'}
_DATA_KINDS = ('ascii', 'binary', 'binary_compressed')
#: Largest COUNT of a field: far beyond any descriptor's (FPFH 33, SHOT 352); more is a damaged
#: header, whose record numpy could not even describe.
MAX_COUNT = 1 << 20
_MAX_HEADER_LINES = 100


def _parse_header(path: str, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """Return the header entries (key -> tokens) and the offset of the data."""
    header: dict[str, list[str]] = {}
    pos = 0
    for _ in range(_MAX_HEADER_LINES):
        if pos >= len(raw):
            raise InputError(f'{path}: PCD header has no DATA line')
        end = raw.find(b'\n', pos)
        end = len(raw) if end < 0 else end  # a last line without its newline
        line = raw[pos:end].decode('ascii', errors='replace').strip()
        pos = end + 1
        if not line or line.startswith('#'):
            continue
        key, *tokens = line.split()
        header[key.upper()] = tokens
        if key.upper() == 'DATA':
            return header, pos
    raise InputError(f'{path}: PCD header has no DATA line in its first '
                     f'{_MAX_HEADER_LINES} lines')


def _header_ints(path: str, header: dict[str, list[str]], key: str) -> list[int]:
    try:
        return [int(t) for t in header[key]]
    except KeyError:
        raise InputError(f'{path}: PCD header lacks {key}') from None
    except ValueError as err:
        raise InputError(f'{path}: PCD header {key} is not a list of integers: '
                         f'{header[key]}') from err


def _header_count(path: str, header: dict[str, list[str]], key: str) -> int:
    """The single non-negative integer of the header line ``key``."""
    values = _header_ints(path, header, key)
    if len(values) != 1 or values[0] < 0:
        raise InputError(f'{path}: PCD header {key} must be one non-negative integer, not '
                         f'{" ".join(header[key]) or "nothing"}')
    return values[0]


def _record_dtype(path: str, header: dict[str, list[str]]) -> tuple[np.dtype, list[str]]:
    """The packed record dtype and the field names as written (padding fields are ``_``)."""
    names = header.get('FIELDS', header.get('COLUMNS'))
    if not names:
        raise InputError(f'{path}: PCD header lacks FIELDS')
    sizes = _header_ints(path, header, 'SIZE')
    types = [t.upper() for t in header.get('TYPE', [])]
    counts = _header_ints(path, header, 'COUNT') if 'COUNT' in header else [1] * len(names)
    if not len(sizes) == len(types) == len(counts) == len(names):
        raise InputError(f'{path}: PCD header has {len(names)} FIELDS but {len(sizes)} SIZE, '
                         f'{len(types)} TYPE and {len(counts)} COUNT entries')
    unique: list[str] = []
    formats = []
    for i, (name, size, kind, count) in enumerate(zip(names, sizes, types, counts)):
        if (kind, size) not in _TYPES:
            raise InputError(f'{path}: PCD field {name!r} has unsupported TYPE {kind} '
                             f'SIZE {size}')
        if count < 1 or (count > 1 and name in ('x', 'y', 'z')) or count > MAX_COUNT:
            raise InputError(f'{path}: PCD field {name!r} has COUNT {count}'
                             + (' (a coordinate must have COUNT 1)' if name in ('x', 'y', 'z')
                                and count > 1 else '')
                             + (f' (more than {MAX_COUNT:,}: a damaged header)'
                                if count > MAX_COUNT else ''))
        # Padding fields are all called '_'; any repeated name gets a suffix.
        label = name if name != '_' and name not in unique else f'_{name}{i}'
        unique.append(label)
        formats.append((label, _TYPES[kind, size], (count,)) if count > 1
                       else (label, _TYPES[kind, size]))
    return np.dtype(formats), names


def _unpack_colors(packed: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB from a 4-byte packed ``rgb``/``rgba`` field (float bits or uint)."""
    bits = packed.view(np.uint32) if packed.dtype.kind == 'f' else packed.astype(np.uint32)
    return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF],
                    axis=-1).astype(np.uint8)


def read_pcd(path: str | os.PathLike) -> PointCloudFields:
    """Read a PCD file with all its fields and its organised layout.

    :param path: a ``.pcd`` file with ``x``, ``y`` and ``z`` fields.
    :return: the cloud; ``xyz`` is (HEIGHT, WIDTH, 3) when ``HEIGHT > 1``, else (N, 3).
    :raises InputError: on a malformed header, truncated or corrupt data, or missing x/y/z.
    """
    path, raw = read_bytes(path)
    header, offset = _parse_header(path, raw)
    dtype, names = _record_dtype(path, header)
    width = _header_count(path, header, 'WIDTH') if 'WIDTH' in header else None
    height = _header_count(path, header, 'HEIGHT') if 'HEIGHT' in header else 1
    points = _header_count(path, header, 'POINTS') if 'POINTS' in header else None
    if width is None and points is None:
        raise InputError(f'{path}: PCD header has neither WIDTH nor POINTS')
    width = width if width is not None else points // max(height, 1)
    points = points if points is not None else width * height
    if width * height != points:
        raise InputError(f'{path}: PCD WIDTH x HEIGHT = {width} x {height} does not match '
                         f'POINTS {points}')
    kind = header['DATA'][0].lower() if header['DATA'] else ''
    body = raw[offset:]
    if kind == 'ascii':
        record = _read_ascii(path, body, dtype, points)
    elif kind == 'binary':
        if len(body) < points * dtype.itemsize:
            raise InputError(f'{path}: PCD binary data holds {len(body)} bytes, '
                             f'{points * dtype.itemsize} expected for {points} points')
        record = np.frombuffer(body, dtype=dtype, count=points)
    elif kind == 'binary_compressed':
        record = _read_compressed(path, body, dtype, points)
    else:
        raise InputError(f'{path}: unsupported PCD DATA kind {kind!r} (expected one of '
                         f'{", ".join(_DATA_KINDS)})')
    for axis in 'xyz':
        if axis not in dtype.names:
            raise InputError(f'{path}: PCD has no {axis!r} field (fields: {names})')
    lead = (height, width) if height > 1 else (points,)
    fields = {name: np.ascontiguousarray(record[name]).reshape(lead + record[name].shape[1:])
              for name in dtype.names if not name.startswith('_')}
    xyz = stored_coordinates([fields[a] for a in 'xyz'], str(path))
    colors = None
    for name in ('rgb', 'rgba'):
        field = fields.get(name)
        if field is not None and field.dtype.itemsize == 4 and field.shape == lead:
            colors = _unpack_colors(field)
            break
    for channels in (('r', 'g', 'b'), ('red', 'green', 'blue')):
        if colors is None and all(fields.get(c) is not None and fields[c].shape == lead
                                  for c in channels):
            colors = colors_to_uint8(np.stack([fields[c] for c in channels], axis=-1))
    viewpoint = None
    if len(header.get('VIEWPOINT', [])) == 7:
        try:
            viewpoint = np.array([float(t) for t in header['VIEWPOINT']])
        except ValueError:
            viewpoint = None
    return PointCloudFields(path=path, xyz=xyz, colors=colors, fields=fields,
                            viewpoint=viewpoint)


def _read_ascii(path: str, body: bytes, dtype: np.dtype, points: int) -> np.ndarray:
    columns = sum(int(np.prod(dtype[name].shape)) for name in dtype.names)
    # One point per line, not a flat stream of values.
    tokens = row_tokens(path, text_rows(body), points, columns, list(dtype.names), kind='PCD',
                        item='point')
    try:
        values = np.array(tokens, dtype=np.float64).reshape(points, columns)
    except ValueError:
        values = None   # each field parses its own tokens: the one at fault names itself
    record = np.empty(points, dtype=dtype)
    col = 0
    for name in dtype.names:
        width = int(np.prod(dtype[name].shape))
        target = record[name]
        parsed = None if values is None else values[:, col:col + width]
        if parsed is not None and target.dtype.kind == 'f' and name not in ('rgb', 'rgba'):
            column = parsed
        else:
            # Integers and colours also from their own tokens: a float64 keeps 53 bits only.
            def text(first: int = col, width: int = width) -> np.ndarray:
                return np.array([tokens[c::columns] for c in range(first, first + width)],
                                dtype=bytes).T.reshape(points, width)

            column = _ascii_column(path, name, text, target.dtype, parsed)
        target[...] = column.reshape((points,) + dtype[name].shape)
        col += width
    return record


def _ascii_column(path: str, name: str, text: Callable[[], np.ndarray], dtype: np.dtype,
                  parsed: np.ndarray | None = None) -> np.ndarray:
    """The values of field ``name`` from its (N, width) tokens (``text()`` makes them), as
    ``dtype`` exactly: integers parsed as integers (a 64-bit stamp keeps every digit), checked
    against the type's range. ``parsed``: the same tokens as float64 when they all parsed
    (exact for integers of up to 32 bits, which then skip a second parse)."""
    try:
        if dtype.kind == 'f':
            values = text().astype(np.float64) if parsed is None else parsed
        elif parsed is not None and dtype.itemsize <= 4 and np.isfinite(parsed).all() \
                and (parsed == np.floor(parsed)).all():
            values = parsed
        else:
            tokens = text()
            try:
                values = tokens.astype(np.int64)
            except OverflowError:
                if dtype.kind != 'u':
                    raise
                values = tokens.astype(np.uint64)   # beyond int64: only uint64 holds it
    except (ValueError, OverflowError) as err:
        kind = 'a number' if dtype.kind == 'f' else f'an integer of type {dtype}'
        raise InputError(f'{path}: PCD ascii field {name!r} has a value that is not {kind}: '
                         f'{err}') from err
    if dtype.kind in 'iu':
        info = np.iinfo(dtype)
        if values.size and (values.min() < info.min or values.max() > info.max):
            raise InputError(f'{path}: PCD ascii field {name!r} has a value outside the range '
                             f'of its type {dtype} ({info.min} to {info.max})')
        return values.astype(dtype)
    if name in ('rgb', 'rgba'):
        # PCL writes a float colour as the integer 0xAARRGGBB (digits only); older writers the
        # decimal value of the float holding those bits. NaN carries no bits in text: black.
        bits = np.char.isdigit(text()) & (values < 2.0 ** 32)
        out = np.where(np.isnan(values), 0.0, values).astype(np.float32)
        out[bits] = values[bits].astype(np.uint32).view(np.float32)
        return out
    return values


def _read_compressed(path: str, body: bytes, dtype: np.dtype, points: int) -> np.ndarray:
    if len(body) < 8:
        raise InputError(f'{path}: PCD binary_compressed data lacks its size header')
    compressed_size, size = (int(v) for v in np.frombuffer(body[:8], dtype='<u4'))
    if size != points * dtype.itemsize:
        raise InputError(f'{path}: PCD binary_compressed data decodes to {size} bytes, '
                         f'{points * dtype.itemsize} expected for {points} points')
    if len(body) < 8 + compressed_size:
        raise InputError(f'{path}: PCD binary_compressed data is truncated ({len(body) - 8} of '
                         f'{compressed_size} bytes)')
    try:
        raw = lzf_decompress(body[8:8 + compressed_size], size) if size else b''
    except ValueError as err:
        raise InputError(f'{path}: PCD binary_compressed data is corrupt: {err}') from err
    record = np.empty(points, dtype=dtype)
    offset = 0
    for name in dtype.names:
        sub = dtype[name]
        base = sub.base if sub.shape else sub
        count = int(np.prod(sub.shape)) if sub.shape else 1
        column = np.frombuffer(raw, dtype=base, count=points * count, offset=offset)
        record[name] = column.reshape((points,) + sub.shape)
        offset += points * count * base.itemsize
    return record


def _pack_colors(colors: np.ndarray) -> np.ndarray:
    """Float32 ``rgb`` field (PCL convention) from (..., 3) uint8 colours."""
    c = colors.astype(np.uint32)
    bits = (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]
    return bits.astype(np.uint32).view(np.float32)


def write_pcd(path: str | os.PathLike, xyz: np.ndarray, colors: np.ndarray | None = None, *,
              data: str = 'binary') -> None:
    """Write a PCD file with fields ``x y z`` (and ``rgb`` when colours are given).

    :param path: the output ``.pcd`` path.
    :param xyz: (N, 3), or (H, W, 3) for an organised cloud, float32 coordinates [m] (float64
        ones are written with size 8); NaN marks a missing point and is written as is.
    :param colors: uint8 RGB with the leading shape of ``xyz`` plus (3,), or None.
    :param data: ``ascii``, ``binary`` or ``binary_compressed``.
    """
    path = os.fspath(path)
    if data not in _DATA_KINDS:
        raise InputError(f'{path}: unknown PCD data kind {data!r} (expected one of '
                         f'{", ".join(_DATA_KINDS)})')
    xyz = np.asarray(xyz)
    xyz = xyz.astype(np.float64 if xyz.dtype == np.float64 else np.float32, copy=False)
    height, width = xyz.shape[:2] if xyz.ndim == 3 else (1, xyz.shape[0])
    flat = xyz.reshape(-1, 3)
    columns = [('x', flat[:, 0]), ('y', flat[:, 1]), ('z', flat[:, 2])]
    if colors is not None:
        columns.append(('rgb', _pack_colors(np.asarray(colors).reshape(-1, 3))))
    names = ' '.join(name for name, _ in columns)
    kinds = [f'<f{c.dtype.itemsize}' for _, c in columns]
    header = ('# .PCD v0.7 - Point Cloud Data file format\n'
              'VERSION 0.7\n'
              f'FIELDS {names}\n'
              f'SIZE {" ".join(k[-1] for k in kinds)}\n'
              f'TYPE {" ".join("F" for _ in columns)}\n'
              f'COUNT {" ".join("1" for _ in columns)}\n'
              f'WIDTH {width}\n'
              f'HEIGHT {height}\n'
              'VIEWPOINT 0 0 0 1 0 0 0\n'
              f'POINTS {flat.shape[0]}\n'
              f'DATA {data}\n').encode('ascii')
    if data == 'ascii':
        table = np.stack([c for _, c in columns], axis=1)
        fmt = (['%.17g' if flat.dtype == np.float64 else '%.9g'] * 3
               + (['%.9g'] if colors is not None else []))
        lines = [' '.join(f % v for f, v in zip(fmt, row)) for row in table.tolist()]
        body = ('\n'.join(lines) + '\n').encode('ascii') if lines else b''
    elif data == 'binary':
        record = np.empty(flat.shape[0], dtype=[(name, k) for (name, _), k in zip(columns, kinds)])
        for name, column in columns:
            record[name] = column
        body = record.tobytes()
    else:
        raw = b''.join(np.ascontiguousarray(c, dtype=k).tobytes()
                       for (_, c), k in zip(columns, kinds))
        packed = lzf_compress(raw)
        body = np.array([len(packed), len(raw)], dtype='<u4').tobytes() + packed
    with open(path, 'wb') as f:
        f.write(header)
        f.write(body)
