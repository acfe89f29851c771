"""PLY (Stanford polygon) files: the ``vertex`` element of ascii and binary files.

Only the vertex element is decoded; elements before it are skipped, which for binary files
requires them to have no list properties (true of every writer we know: vertices come first).
Colour comes from ``red green blue`` (or ``r g b``, ``diffuse_red ...``) properties: uint8 as is,
floats in [0, 1] scaled by 255.
"""

from __future__ import annotations

import os

import numpy as np

from ..core.errors import InputError
from .fields import PointCloudFields, read_bytes, stored_coordinates

_TYPES = {'char': 'i1', 'int8': 'i1', 'uchar': 'u1', 'uint8': 'u1',
          'short': 'i2', 'int16': 'i2', 'ushort': 'u2', 'uint16': 'u2',
          'int': 'i4', 'int32': 'i4', 'uint': 'u4', 'uint32': 'u4',
          'float': 'f4', 'float32': 'f4', 'double': 'f8', 'float64': 'f8'}
_FORMATS = {'ascii': None, 'binary_little_endian': '<', 'binary_big_endian': '>'}
_COLOR_NAMES = (('red', 'green', 'blue'), ('r', 'g', 'b'),
                ('diffuse_red', 'diffuse_green', 'diffuse_blue'))


class _Element:
    def __init__(self, name: str, count: int) -> None:
        self.name = name
        self.count = count
        self.properties: list[tuple[str, str]] = []
        self.has_list = False


def _parse_header(path: str, raw: bytes) -> tuple[str, list[_Element], int]:
    if not raw.startswith(b'ply'):
        raise InputError(f'{path}: not a PLY file (no "ply" magic)')
    end = raw.find(b'end_header')
    if end < 0:
        raise InputError(f'{path}: PLY header has no end_header')
    newline = raw.find(b'\n', end)
    if newline < 0:
        raise InputError(f'{path}: PLY file ends inside its header')
    fmt = None
    elements: list[_Element] = []
    for line in raw[:end].decode('ascii', errors='replace').splitlines()[1:]:
        tokens = line.split()
        if not tokens or tokens[0] in ('comment', 'obj_info'):
            continue
        try:
            if tokens[0] == 'format':
                fmt = tokens[1]
            elif tokens[0] == 'element':
                elements.append(_Element(tokens[1], int(tokens[2])))
            elif tokens[0] == 'property':
                if not elements:
                    raise InputError(f'{path}: PLY property before any element')
                if tokens[1] == 'list':
                    elements[-1].has_list = True
                    elements[-1].properties.append((tokens[4], 'list'))
                elif tokens[1] in _TYPES:
                    elements[-1].properties.append((tokens[2], _TYPES[tokens[1]]))
                else:
                    raise InputError(f'{path}: PLY property type {tokens[1]!r} is unknown')
        except (IndexError, ValueError) as err:
            raise InputError(f'{path}: malformed PLY header line {line!r}') from err
    if fmt not in _FORMATS:
        raise InputError(f'{path}: unsupported PLY format {fmt!r}')
    return fmt, elements, newline + 1


def read_ply(path: str | os.PathLike) -> PointCloudFields:
    """Read the vertices of a PLY file with all their properties.

    :param path: a ``.ply`` file whose ``vertex`` element has ``x``, ``y``, ``z``.
    :return: the cloud; ``xyz`` is (N, 3) float32 in the file's frame.
    :raises InputError: on a malformed header, truncated data or missing coordinates.
    """
    path, raw = read_bytes(path)
    fmt, elements, offset = _parse_header(path, raw)
    vertex_at = next((i for i, e in enumerate(elements) if e.name == 'vertex'), None)
    if vertex_at is None:
        raise InputError(f'{path}: PLY file has no vertex element')
    vertex = elements[vertex_at]
    if vertex.has_list:
        raise InputError(f'{path}: PLY vertex element has a list property, not supported')
    names = [name for name, _ in vertex.properties]
    for axis in 'xyz':
        if axis not in names:
            raise InputError(f'{path}: PLY vertex element has no {axis!r} property '
                             f'(properties: {names})')
    if fmt == 'ascii':
        record = _read_ascii_vertices(path, raw[offset:], elements, vertex_at)
    else:
        endian = _FORMATS[fmt]
        for e in elements[:vertex_at]:
            if e.has_list:
                raise InputError(f'{path}: binary PLY element {e.name!r} with list properties '
                                 'precedes the vertices, not supported')
            offset += e.count * np.dtype([(n, endian + t) for n, t in e.properties]).itemsize
        dtype = np.dtype([(n, endian + t) for n, t in vertex.properties])
        if len(raw) - offset < vertex.count * dtype.itemsize:
            raise InputError(f'{path}: PLY data is truncated: {vertex.count} vertices of '
                             f'{dtype.itemsize} bytes do not fit')
        record = np.frombuffer(raw, dtype=dtype, count=vertex.count, offset=offset)
    fields = {name: np.ascontiguousarray(record[name]).astype(record[name].dtype.newbyteorder('='))
              for name in names}
    xyz = stored_coordinates(np.stack([fields[a] for a in 'xyz'], axis=-1))
    return PointCloudFields(path=path, xyz=xyz, colors=_colors(fields), fields=fields)


def _read_ascii_vertices(path: str, body: bytes, elements: list[_Element],
                         vertex_at: int) -> np.ndarray:
    lines = body.splitlines()
    start = sum(e.count for e in elements[:vertex_at])
    vertex = elements[vertex_at]
    rows = lines[start:start + vertex.count]
    width = len(vertex.properties)
    tokens = b' '.join(rows).split()
    if len(rows) < vertex.count or len(tokens) != vertex.count * width:
        raise InputError(f'{path}: PLY ascii data has {len(rows)} vertex lines and '
                         f'{len(tokens)} values, {vertex.count} x {width} expected')
    try:
        values = np.array(tokens, dtype=np.float64).reshape(vertex.count, width)
    except ValueError as err:
        raise InputError(f'{path}: PLY ascii vertex data has a non-numeric value') from err
    record = np.empty(vertex.count, dtype=[(n, t) for n, t in vertex.properties])
    for i, (name, _) in enumerate(vertex.properties):
        record[name] = values[:, i]
    return record


def _colors(fields: dict[str, np.ndarray]) -> np.ndarray | None:
    for names in _COLOR_NAMES:
        if all(n in fields for n in names):
            rgb = np.stack([fields[n] for n in names], axis=-1)
            if rgb.dtype.kind == 'f':
                scale = 255.0 if rgb.size == 0 or np.nanmax(rgb) <= 1.0 else 1.0
                rgb = np.clip(np.round(np.nan_to_num(rgb) * scale), 0, 255)
            return rgb.astype(np.uint8)
    return None


def write_ply(path: str | os.PathLike, xyz: np.ndarray,
              colors: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY with float ``x y z`` and optional uchar ``red green blue``.

    :param path: the output ``.ply`` path.
    :param xyz: (N, 3) float32 coordinates [m].
    :param colors: (N, 3) uint8 RGB, or None.
    """
    path = os.fspath(path)
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    props = [('x', '<f4'), ('y', '<f4'), ('z', '<f4')]
    if colors is not None:
        props += [('red', 'u1'), ('green', 'u1'), ('blue', 'u1')]
    record = np.empty(xyz.shape[0], dtype=props)
    for i, axis in enumerate('xyz'):
        record[axis] = xyz[:, i]
    if colors is not None:
        rgb = np.asarray(colors).reshape(-1, 3)
        for i, name in enumerate(('red', 'green', 'blue')):
            record[name] = rgb[:, i]
    header = ['ply', 'format binary_little_endian 1.0', f'element vertex {xyz.shape[0]}']
    header += [f'property {"float" if t == "<f4" else "uchar"} {n}' for n, t in props]
    header.append('end_header')
    with open(path, 'wb') as f:
        f.write(('\n'.join(header) + '\n').encode('ascii'))
        f.write(record.tobytes())
