"""PLY (Stanford polygon) files: the ``vertex`` element of ascii and binary files.

Only the vertex element is decoded; elements before it are skipped (in a binary file one with
list properties, faces written before the vertices, is read as fixed records where every list
is as long as the first record's, a million triangles in 0.01 s, and walked record by record
otherwise, about a microsecond a record).
Colour comes from ``red green blue`` (or ``r g b``, ``diffuse_red ...``) properties: uint8 as is,
uint16 (16-bit colour, as PDAL writes a LAS file's) scaled to 8 bits unless no value exceeds
255 (8-bit values in 16-bit channels), other integers as is when they lie in [0, 255], floats
in [0, 1] scaled by 255; any other colour leaves the cloud uncoloured rather than wrapping it.
"""

from __future__ import annotations

import os
import re

import numpy as np

from ..core.errors import InputError
from .fields import PointCloudFields, read_bytes, row_tokens, stored_coordinates, text_rows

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
        #: per list property, by name: the PLY types of its count and of its items
        self.lists: dict[str, tuple[str, str]] = {}


def _parse_header(path: str, raw: bytes) -> tuple[str, list[_Element], int]:
    if not raw.startswith(b'ply'):
        raise InputError(f'{path}: not a PLY file (no "ply" magic)')
    # The line itself, not the words inside a comment ("comment see end_header below").
    found = re.search(rb'(?m)^end_header[ \t]*\r?$', raw)
    if found is None:
        raise InputError(f'{path}: PLY header has no end_header')
    end = found.start()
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
                if elements:
                    kind = tokens[1]
                    name = tokens[4] if kind == 'list' else tokens[2]
                    list_types = (tokens[2], tokens[3]) if kind == 'list' else None
        except (IndexError, ValueError) as err:
            raise InputError(f'{path}: malformed PLY header line {line!r}') from err
        if tokens[0] == 'element' and elements[-1].count < 0:
            raise InputError(f'{path}: PLY element {elements[-1].name!r} has a negative '
                             f'count ({elements[-1].count})')
        if tokens[0] != 'property':
            continue
        if not elements:
            raise InputError(f'{path}: PLY property before any element')
        element = elements[-1]
        if kind != 'list' and kind not in _TYPES:
            raise InputError(f'{path}: PLY property type {kind!r} is unknown')
        if list_types is not None:
            # Checked only where a list is walked (a binary element before the vertices).
            element.lists[name] = list_types
        if any(name == other for other, _ in element.properties):
            raise InputError(f'{path}: PLY element {element.name!r} has two properties called '
                             f'{name!r}')
        element.has_list |= kind == 'list'
        element.properties.append((name, 'list' if kind == 'list' else _TYPES[kind]))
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
                offset = _skip_records(path, raw, offset, e, endian)
            else:
                offset += e.count * np.dtype([(n, endian + t) for n, t in e.properties]).itemsize
        dtype = np.dtype([(n, endian + t) for n, t in vertex.properties])
        if len(raw) - offset < vertex.count * dtype.itemsize:
            raise InputError(f'{path}: PLY data is truncated: {vertex.count} vertices of '
                             f'{dtype.itemsize} bytes do not fit')
        record = np.frombuffer(raw, dtype=dtype, count=vertex.count, offset=offset)
    fields = {name: np.ascontiguousarray(record[name]).astype(record[name].dtype.newbyteorder('='))
              for name in names}
    xyz = stored_coordinates([fields[a] for a in 'xyz'], str(path))
    return PointCloudFields(path=path, xyz=xyz, colors=_colors(fields), fields=fields)


def _skip_records(path: str, raw: bytes, offset: int, element: _Element, endian: str) -> int:
    """The offset past the binary records of ``element``, which holds list properties: each
    record's lists are as long as their counts say. Where every record's lists are as long as
    the first's (a mesh of triangles), all records are read at once as fixed ones and their
    counts checked; otherwise they are walked one by one."""
    layout = []
    for name, kind in element.properties:
        if kind != 'list':
            layout.append((name, np.dtype(endian + kind), None))
            continue
        count_type, item_type = element.lists[name]
        if count_type not in _TYPES or item_type not in _TYPES or \
                _TYPES[count_type][0] not in 'iu':
            raise InputError(f'{path}: PLY list property {name!r} has count and item types '
                             f'{count_type!r} and {item_type!r} (an integer count and a '
                             'known item type are needed)')
        layout.append((name, np.dtype(endian + _TYPES[count_type]),
                       np.dtype(endian + _TYPES[item_type])))

    def one(at: int) -> tuple[int, list[int]]:
        counts = []
        for _, kind, item in layout:
            if item is None:
                at += kind.itemsize
                continue
            if at + kind.itemsize > len(raw):
                raise InputError(f'{path}: PLY data is truncated inside element '
                                 f'{element.name!r}')
            count = int(np.frombuffer(raw, dtype=kind, count=1, offset=at)[0])
            if count < 0:
                raise InputError(f'{path}: PLY element {element.name!r} has a list of '
                                 f'{count} items')
            counts.append(count)
            at += kind.itemsize + count * item.itemsize
        return at, counts

    if element.count == 0:
        return offset
    _, first = one(offset)
    fields, lists = [], iter(first)
    for i, (name, kind, item) in enumerate(layout):
        fields.append((f'f{i}', kind))
        if item is not None:
            fields.append((f'f{i}_items', item, (next(lists),)))
    fixed = np.dtype(fields)
    if len(raw) - offset >= element.count * fixed.itemsize:
        records = np.frombuffer(raw, dtype=fixed, count=element.count, offset=offset)
        counted = [f'f{i}' for i, (_, _, item) in enumerate(layout) if item is not None]
        if all((records[name] == value).all() for name, value in zip(counted, first)):
            return offset + element.count * fixed.itemsize
    for _ in range(element.count):
        offset, _ = one(offset)
    if offset > len(raw):
        raise InputError(f'{path}: PLY data is truncated inside element {element.name!r}')
    return offset


def _read_ascii_vertices(path: str, body: bytes, elements: list[_Element],
                         vertex_at: int) -> np.ndarray:
    lines = text_rows(body)
    start = sum(e.count for e in elements[:vertex_at])
    vertex = elements[vertex_at]
    width = len(vertex.properties)
    tokens = row_tokens(path, lines[start:], vertex.count, width,
                        [n for n, _ in vertex.properties], kind='PLY', item='vertex')
    try:
        values = np.array(tokens, dtype=np.float64).reshape(vertex.count, width)
    except ValueError as err:
        raise InputError(f'{path}: PLY ascii vertex data has a non-numeric value') from err
    record = np.empty(vertex.count, dtype=[(n, t) for n, t in vertex.properties])
    for i, (name, type_) in enumerate(vertex.properties):
        column = values[:, i]
        kind = np.dtype(type_)
        if kind.kind in 'iu' and len(column):
            # Every PLY integer fits a float64 exactly: a fraction, NaN or a value beyond the
            # type's range is an error, not a silent cast.
            info = np.iinfo(kind)
            whole = np.isfinite(column).all() and (column == np.floor(column)).all()
            if not whole or column.min() < info.min or column.max() > info.max:
                raise InputError(f'{path}: PLY ascii property {name!r} has a value that is not '
                                 f'an integer of type {kind} ({info.min} to {info.max})')
        record[name] = column
    return record


def _colors(fields: dict[str, np.ndarray]) -> np.ndarray | None:
    for names in _COLOR_NAMES:
        if all(n in fields for n in names):
            return colors_to_uint8(np.stack([fields[n] for n in names], axis=-1))
    return None


def colors_to_uint8(rgb: np.ndarray) -> np.ndarray | None:
    """(..., 3) uint8 colours from colour channels stored as ``rgb``'s dtype (module notes), or
    None where they are not colours this reader knows (an integer channel beyond [0, 255]
    that is not uint16)."""
    if rgb.dtype.kind == 'f':
        scale = 255.0 if rgb.size == 0 or np.nanmax(rgb) <= 1.0 else 1.0
        return np.clip(np.round(np.nan_to_num(rgb) * scale), 0, 255).astype(np.uint8)
    if rgb.dtype == np.uint8:
        return rgb
    if rgb.dtype == np.uint16 and rgb.size and rgb.max() > 255:
        # 16-bit colour: 65535 is full scale (rounded to the nearest 8-bit level). Channels
        # that never exceed 255 hold 8-bit values (many LAS writers store them so).
        return ((rgb.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    if rgb.dtype.kind in 'iu' and (rgb.size == 0 or (rgb.min() >= 0 and rgb.max() <= 255)):
        return rgb.astype(np.uint8)
    return None


def write_ply(path: str | os.PathLike, xyz: np.ndarray,
              colors: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY with float ``x y z`` and optional uchar ``red green blue``.

    :param path: the output ``.ply`` path.
    :param xyz: (N, 3) float32 coordinates [m]; float64 ones are written as ``double``.
    :param colors: (N, 3) uint8 RGB, or None.
    """
    path = os.fspath(path)
    xyz = np.asarray(xyz)
    coordinate = '<f8' if xyz.dtype == np.float64 else '<f4'
    xyz = xyz.astype(coordinate[1:], copy=False).reshape(-1, 3)
    props = [('x', coordinate), ('y', coordinate), ('z', coordinate)]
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
    kinds = {'<f4': 'float', '<f8': 'double', 'u1': 'uchar'}
    header += [f'property {kinds[t]} {n}' for n, t in props]
    header.append('end_header')
    with open(path, 'wb') as f:
        f.write(('\n'.join(header) + '\n').encode('ascii'))
        f.write(record.tobytes())
