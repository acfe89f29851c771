"""Point cloud and transform files.

Point clouds: ``.ply`` (ascii, binary), ``.pcd`` (ascii, binary, binary_compressed), ``.npy``
(N x C or H x W x C, C >= 3; the first three columns are x y z) and ``.xyz`` / ``.txt`` / ``.csv``
(whitespace or comma separated, first three columns, ``#`` comments). Every reader here is our
own code on numpy; none needs Open3D.

Transforms: a 4 x 4 rigid matrix as text (4 rows of 4 numbers) or ``.npy``.

Every problem raises :class:`~cross_pcr_ros.core.errors.InputError` naming the file.
"""

from __future__ import annotations

import codecs
import json
import os
import re
import sys

import numpy as np

from ..core.errors import InputError
from ..core.geometry import holds_bool, reaches_far
from .fields import PointCloudFields, stored_coordinates
from .pcd import read_pcd, write_pcd
from .ply import read_ply, write_ply

#: Extensions :func:`read_point_cloud` understands (lower case).
POINT_CLOUD_EXTENSIONS = ('.ply', '.pcd', '.npy', '.xyz', '.txt', '.csv')
#: Tolerance of the rigidity check of :func:`read_transform` (absolute, per entry).
RIGID_TOLERANCE = 1e-3
#: More columns than this in a table of 3 or 4 rows: points saved as columns (a transposed
#: array), not 3 points with that many values each.
MAX_TABLE_COLUMNS = 16
#: Largest text transform file :func:`read_transform` reads [bytes]: 16 numbers with comments.
MAX_TRANSFORM_BYTES = 64 * 1024

_COMMENT = re.compile(rb'#[^\r\n]*')
_SEPARATORS = bytes.maketrans(b',;', b'  ')
#: Separators (and blanks) that end a line: empty trailing cells.
_TRAILING_SEPARATORS = re.compile(rb'[,;][,; \t]*$', re.M)
#: A separator right after another one, or at the start of a line: an empty cell.
_INNER_EMPTY_CELL = re.compile(rb'[,;][ \t]*[,;]')
_LEADING_EMPTY_CELL = re.compile(rb'^[ \t]*[,;]', re.M)
#: A number written with a decimal comma (1,5: digits on both sides) that blanks separate from
#: another value on its line (before or after it): a tab- or space-separated export of a locale
#: that writes 1,5. A comma with a blank on one side (``1 ,2 ,3``) separates.
_DECIMAL_COMMA = rb'[-+]?\d+,\d+(?:[eE][-+]?\d+)?'
_BLANK_DECIMAL_COMMAS = re.compile(
    rb'(?:^|[ \t])' + _DECIMAL_COMMA + rb'(?=[ \t]+[^\s,;])'
    rb'|[^\s,;][ \t]+' + _DECIMAL_COMMA + rb'[ \t]*$', re.M)


def write_text_whole(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a file beside it and ``os.replace``: ``path`` is the
    old file or the new one, never half of one, and nothing is left behind on failure. A
    symbolic link is followed (the file it names is replaced, the link stays); a path that is
    not a regular file (a pipe), or one under ``/dev`` or ``/proc`` (``/dev/stdout``, which may
    be a file the shell opened: replacing it would cut this process's output off), is written
    to directly."""
    target = os.fspath(path)
    in_place = written_in_place(target)
    if not in_place:
        target = os.path.realpath(target)
    partial = target + '.partial'
    try:
        if in_place:
            _write_stream(target, text)
        else:
            with open(partial, 'w') as handle:
                handle.write(text)
            os.replace(partial, target)
    except OSError as exc:
        if exc.filename is None:   # a failed write names no file: name the one asked for
            raise OSError(exc.errno, exc.strerror or str(exc), target) from exc
        raise
    finally:
        if not in_place and os.path.exists(partial):
            os.unlink(partial)


_DESCRIPTOR = re.compile(r'/dev/(stdout|stderr|fd/(\d+))|/proc/self/fd/(\d+)')


def _write_stream(path: str, text: str) -> None:
    """Write ``text`` to a device, pipe or descriptor path as it is: ``/dev/stdout`` and the
    like through this process's own descriptor (opened anew, a file the shell redirected it to
    would be truncated, or written over where the descriptor stands), anything else appended
    to."""
    match = _DESCRIPTOR.fullmatch(os.path.abspath(path))
    if match is None:
        with open(path, 'a') as handle:
            handle.write(text)
        return
    fd = {'stdout': 1, 'stderr': 2}.get(match.group(1)) or int(match.group(2) or match.group(3))
    sys.stdout.flush()
    sys.stderr.flush()
    data = text.encode()
    while data:
        data = data[os.write(fd, data):]


def written_in_place(path: str | os.PathLike) -> bool:
    """Whether :func:`write_text_whole` writes ``path`` as it is rather than through a file
    beside it: a device or an open descriptor (``/dev/stdout``, ``/proc/self/fd/1``), or an
    existing path that is not a regular file (a pipe)."""
    path = os.fspath(path)
    return (os.path.abspath(path).startswith(('/dev/', '/proc/'))
            or (os.path.exists(path) and not os.path.isfile(path)))


def _save_npy(path: str, array: np.ndarray) -> None:
    """``np.save`` to exactly ``path``: given a name, numpy appends ``.npy`` unless the name
    ends in a lower-case ``.npy`` (``cloud.NPY`` would become ``cloud.NPY.npy``)."""
    with open(path, 'wb') as handle:
        np.save(handle, array)


def _extension(path: str, allowed: tuple[str, ...]) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext not in allowed:
        raise InputError(f'{path}: unknown point cloud extension {ext or "(none)"!r} '
                         f'(expected one of {", ".join(allowed)})')
    return ext


def _check_exists(path: str) -> None:
    if not os.path.exists(path):
        raise InputError(f'{path}: no such file')
    if os.path.isdir(path):
        raise InputError(f'{path}: is a directory, not a file')


def read_point_cloud_fields(path: str | os.PathLike) -> PointCloudFields:
    """Read a point cloud file keeping its layout, invalid points, colours and extra fields.

    :param path: a file with one of :data:`POINT_CLOUD_EXTENSIONS`.
    :return: the cloud as stored; ``xyz`` is (H, W, 3) for an organised PCD (``HEIGHT > 1``)
        or an (H, W, C) ``.npy``, else (N, 3); float32 [m], NaN kept.
    :raises InputError: the file is missing or unreadable, has an unknown extension or a
        malformed content.
    """
    path = os.fspath(path)
    ext = _extension(path, POINT_CLOUD_EXTENSIONS)
    _check_exists(path)
    if ext == '.pcd':
        return read_pcd(path)
    if ext == '.ply':
        return read_ply(path)
    if ext == '.npy':
        return _read_npy(path)
    return _read_text(path)


def read_point_cloud(path: str | os.PathLike) -> np.ndarray:
    """Read the finite points of a point cloud file.

    :param path: a file with one of :data:`POINT_CLOUD_EXTENSIONS`.
    :return: (N, 3) float32 C-contiguous points in the file's frame [m] (float64 where the
        file stores float64 coordinates beyond 1e4 m, a map in UTM: the registrar takes a local
        origin for them); points with a NaN or infinite coordinate are dropped, the rest keep
        their stored order.
    :raises InputError: the file is missing, has an unknown extension, a malformed content or
        no finite point.
    """
    cloud = read_point_cloud_fields(path)
    points = cloud.points
    if points.shape[0] == 0:
        total = int(np.prod(cloud.xyz.shape[:-1]))
        raise InputError(f'{cloud.path}: point cloud has no finite points ({total} stored)')
    return points


def _table_fields(path: str, table: np.ndarray) -> PointCloudFields:
    """A cloud from an (..., C) numeric table: x y z, then ``c3, c4, ...``."""
    if table.dtype.names is not None:
        raise InputError(f'{path}: a structured array ({table.dtype}); save the points as an '
                         'N x 3 (or N x C) numeric array, e.g. np.column_stack([a["x"], a["y"], '
                         'a["z"]])')
    if table.ndim not in (2, 3) or table.shape[-1] < 3:
        raise InputError(f'{path}: expected an N x C (or H x W x C) array with C >= 3, got '
                         f'shape {table.shape}')
    if table.ndim == 2 and table.shape[0] in (3, 4) and table.shape[1] > MAX_TABLE_COLUMNS:
        raise InputError(f'{path}: shape {table.shape} looks transposed (points as columns); '
                         'save them one per row (points.T)')
    if not np.issubdtype(table.dtype, np.number) or np.iscomplexobj(table):
        raise InputError(f'{path}: expected a real numeric array, got dtype {table.dtype}')
    xyz = stored_coordinates(table[..., :3], str(path))
    fields = {'x': xyz[..., 0], 'y': xyz[..., 1], 'z': xyz[..., 2]}
    for c in range(3, table.shape[-1]):
        fields[f'c{c}'] = table[..., c]
    colors = None
    if table.shape[-1] == 6:
        rgb = table[..., 3:6]
        # Integers in [0, 255], but not all 0 or 1: those are the normals of axis-aligned
        # surfaces (x y z nx ny nz, as boxes and CAD exports write them).
        if rgb.size and np.all((rgb >= 0) & (rgb <= 255) & (rgb == np.round(rgb))) and \
                rgb.max() > 1:
            colors = rgb.astype(np.uint8)
    return PointCloudFields(path=path, xyz=xyz, colors=colors, fields=fields)


def _load_npy(path: str) -> np.ndarray:
    """``np.load`` of one array, or :class:`InputError` (a damaged header fails in numpy's
    parser in several ways; a renamed ``.npz`` loads as an archive, not an array; a file that
    is not a ``.npy`` at all, or whose header promises more data than it holds, is said to be
    so before numpy reads it)."""
    _check_npy_header(path)
    try:
        array = np.load(path, allow_pickle=False)
    except MemoryError:
        raise
    except Exception as err:
        raise InputError(f'{path}: not a readable .npy array: {type(err).__name__}: '
                         f'{err}') from err
    if not isinstance(array, np.ndarray):
        if hasattr(array, 'close'):
            array.close()
        raise InputError(f'{path}: not a .npy array (an .npz archive renamed?)')
    return array


def _check_npy_header(path: str) -> None:
    """:class:`InputError` for a file without NumPy's magic (text or another format named
    ``.npy``: numpy would advise unpickling it) or whose header's shape needs more bytes than
    follow it (a truncated or damaged file: numpy would try to allocate them first). An
    ``.npz`` (a zip archive) is left to :func:`_load_npy`."""
    try:
        with open(path, 'rb') as f:
            magic = f.read(6)
            if magic.startswith(b'PK'):
                return
            if magic != b'\x93NUMPY':
                raise InputError(f'{path}: not a .npy file (no NumPy header; a text cloud '
                                 'should be named .xyz, .txt or .csv)')
            f.seek(0)
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                return   # a later format: numpy checks it
            data_start = f.tell()
            size = os.fstat(f.fileno()).st_size
    except InputError:
        raise
    except OSError as err:
        raise InputError(f'{path}: cannot read: {err.strerror}') from err
    except Exception:  # noqa: BLE001 - a damaged header: np.load says how, below
        return
    if dtype.hasobject:
        return   # refused by np.load (allow_pickle=False)
    needed = int(np.prod(shape, dtype=np.float64) * dtype.itemsize)
    if needed > size - data_start:
        raise InputError(f'{path}: its header says shape {tuple(shape)} of {dtype} '
                         f'({needed:,} bytes), but {size - data_start:,} bytes follow it: a '
                         'truncated or damaged file')


def _read_npy(path: str) -> PointCloudFields:
    return _table_fields(path, _load_npy(path))


def _numeric(tokens: list[bytes]) -> bool:
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return True


def _tokenised_rows(path: str, raw: bytes) -> list[list[bytes]]:
    """Split text into rows of tokens: ``#`` starts a comment, commas and semicolons separate;
    on a line separated by semicolons, a comma is a decimal comma (a spreadsheet export of a
    locale that writes 1,5), and so is every comma of a file without semicolons whose values
    are separated by blanks where a number written so stands between blanks. Separators
    at the end of a line (empty trailing cells) and a leading UTF-8 byte-order mark are dropped.

    :raises InputError: an empty cell at the start of a line or between two separators (it
        would shift every later column of its row), or a semicolon line that holds commas and
        full stops together, or a file of blank-separated decimal commas that holds full stops
        (the decimal mark cannot be told).
    """
    if raw.startswith(codecs.BOM_UTF8):
        raw = raw[len(codecs.BOM_UTF8):]
    if b'\r' in raw:   # CRLF or CR line ends: one kind, so that lines and their numbers agree
        raw = raw.replace(b'\r\n', b'\n').replace(b'\r', b'\n')
    if b'#' in raw:
        raw = _COMMENT.sub(b'', raw)
    if b',' in raw and b';' not in raw and (b' ' in raw or b'\t' in raw) and \
            (blank := _BLANK_DECIMAL_COMMAS.search(raw)) is not None:
        # Read as commas that separate, 1,5<tab>2,5<tab>3,5 would be the point (1, 5, 2).
        if b'.' in raw:
            line = raw.count(b'\n', 0, blank.start()) + 1
            raise InputError(f'{path}: line {line} separates its values by blanks and writes '
                             'them with decimal commas, and the file holds full stops too: '
                             'cannot tell which is the decimal mark')
        raw = raw.replace(b',', b'.')
    if b',' in raw or b';' in raw:
        # The regular expressions only where a cheap search finds what they look for (they
        # would take a third of the time of reading a large file).
        if any(end in raw for end in (b',\n', b';\n', b' \n', b'\t\n')) or \
                raw.rstrip(b' \t\n').endswith((b',', b';')):
            raw = _TRAILING_SEPARATORS.sub(b'', raw)
        empty = None
        if any(pair in raw for pair in (b',,', b';;', b',;', b';,', b', ', b'; ', b',\t',
                                        b';\t')):
            empty = _INNER_EMPTY_CELL.search(raw)
        if empty is None and (raw[:1] in (b',', b';', b' ', b'\t') or any(
                start in raw for start in (b'\n,', b'\n;', b'\n ', b'\n\t'))):
            empty = _LEADING_EMPTY_CELL.search(raw)
        if empty is not None:
            line = raw.count(b'\n', 0, empty.start()) + 1
            raise InputError(f'{path}: line {line} has an empty cell (a separator with no '
                             'value before it)')
    if b';' in raw and b',' in raw:
        lines = raw.splitlines()
        for number, line in enumerate(lines):
            if b';' in line and b',' in line:
                if b'.' in line:
                    raise InputError(f'{path}: line {number + 1} uses ";", "," and "." '
                                     'together: cannot tell which is the decimal mark')
                lines[number] = line.replace(b',', b'.')
        raw = b'\n'.join(lines)
    return [line.split() for line in raw.translate(_SEPARATORS).splitlines()]


def _read_text(path: str) -> PointCloudFields:
    try:
        with open(path, 'rb') as f:
            raw = f.read()
    except OSError as err:
        raise InputError(f'{path}: cannot read: {err.strerror}') from err
    rows = _tokenised_rows(path, raw)
    numbers = [i for i, r in enumerate(rows, start=1) if r]
    rows = [r for r in rows if r]
    if rows and not any(_numeric([t]) for t in rows[0]):
        rows, numbers = rows[1:], numbers[1:]  # a header row such as "x,y,z"
    widths = [len(r) for r in rows]
    width = min(widths, default=3)
    if width < 3:
        number = numbers[widths.index(width)]
        raise InputError(f'{path}: line {number} has {width} values, at least 3 expected')
    try:
        if max(widths, default=width) == width:
            flat = [t for r in rows for t in r]
        else:
            flat = [t for r in rows for t in r[:width]]
        table = np.array(flat, dtype=np.float64).reshape(-1, width)
    except ValueError as err:
        # Said with its line (found only now: the conversion above is the fast path).
        bad = next(((number, token) for number, row in zip(numbers, rows)
                    for token in row[:width] if not _numeric([token])), None)
        where = (f'line {bad[0]} has the non-numeric value {bad[1].decode(errors="replace")!r}'
                 if bad else f'a non-numeric value ({err})')
        raise InputError(f'{path}: text point cloud: {where}') from err
    return _table_fields(path, table)


def _as_points(path: str, points: np.ndarray) -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim not in (2, 3) or arr.shape[-1] != 3:
        raise InputError(f'{path}: points must be (N, 3) or (H, W, 3), got shape {arr.shape}')
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise InputError(f'{path}: points must be real numbers, got dtype {arr.dtype}')
    # float64 (or integer) coordinates beyond LARGE_COORDINATE (a map in UTM) are written in
    # float64: float32 would round them by up to a quarter metre at 4,500 km.
    exact = arr.dtype.kind in 'iu' or (arr.dtype.kind == 'f' and arr.dtype.itemsize >= 8)
    wide = exact and reaches_far(arr)
    return np.ascontiguousarray(arr, dtype=np.float64 if wide else np.float32)


def _as_colors(path: str, colors: np.ndarray | None, lead: tuple[int, ...]) -> np.ndarray | None:
    if colors is None:
        return None
    rgb = np.asarray(colors)
    if rgb.shape != lead + (3,):
        raise InputError(f'{path}: colors must have shape {lead + (3,)}, got {rgb.shape}')
    if rgb.dtype == np.uint8:
        return rgb
    if np.issubdtype(rgb.dtype, np.floating):
        if rgb.size and not (np.nanmin(rgb) >= 0.0 and np.nanmax(rgb) <= 1.0):
            raise InputError(f'{path}: float colors must lie in [0, 1]')
        return np.round(np.nan_to_num(rgb) * 255.0).astype(np.uint8)
    if np.issubdtype(rgb.dtype, np.integer):
        if rgb.size and not (rgb.min() >= 0 and rgb.max() <= 255):
            raise InputError(f'{path}: integer colors must lie in [0, 255]')
        return rgb.astype(np.uint8)
    raise InputError(f'{path}: colors must be uint8 or float in [0, 1], got {rgb.dtype}')


def write_point_cloud(path: str | os.PathLike, points: np.ndarray,
                      colors: np.ndarray | None = None, *, pcd_data: str = 'binary') -> None:
    """Write a point cloud file; the extension picks the format.

    - ``.ply``: binary little endian, float ``x y z`` and uchar ``red green blue``.
    - ``.pcd``: float ``x y z`` and packed ``rgb``; an (H, W, 3) input stays organised.
    - ``.npy``: float32 (N, 3), or (N, 6) with the colours as 0-255 values in columns 3-5.
    - ``.xyz`` / ``.txt`` / ``.csv``: one point a line, ``x y z [r g b]``, space separated
      (comma separated for ``.csv``).

    :param path: the output path.
    :param points: (N, 3) or (H, W, 3) coordinates [m], written as float32; float64 or integer
        coordinates beyond :data:`~cross_pcr_ros.core.geometry.LARGE_COORDINATE` (a map in UTM)
        as float64 (``double`` in PLY, size 8 in PCD, 17 digits in text), which
        :func:`read_point_cloud` reads back exactly. Only ``.pcd`` and ``.npy`` keep an (H, W)
        layout; other formats flatten it.
    :param colors: RGB with the leading shape of ``points``: uint8, or float in [0, 1].
    :param pcd_data: PCD data kind: ``binary``, ``ascii`` or ``binary_compressed``.
    :raises InputError: unknown extension, wrong shapes or colour range.
    """
    path = os.fspath(path)
    ext = _extension(path, POINT_CLOUD_EXTENSIONS)
    xyz = _as_points(path, points)
    rgb = _as_colors(path, colors, xyz.shape[:-1])
    if ext == '.pcd':
        write_pcd(path, xyz, rgb, data=pcd_data)
    elif ext == '.ply':
        write_ply(path, xyz.reshape(-1, 3), None if rgb is None else rgb.reshape(-1, 3))
    elif ext == '.npy':
        table = xyz if rgb is None else np.concatenate([xyz, rgb.astype(xyz.dtype)], axis=-1)
        _save_npy(path, table)
    else:
        fmt = ['%.17g' if xyz.dtype == np.float64 else '%.9g'] * 3
        table = xyz.reshape(-1, 3).astype(np.float64)
        if rgb is not None:
            table = np.concatenate([table, rgb.reshape(-1, 3).astype(np.float64)], axis=1)
            fmt += ['%d'] * 3
        np.savetxt(path, table, fmt=fmt, delimiter=',' if ext == '.csv' else ' ')


def check_rigid(T: np.ndarray, *, name: str = 'transform',
                tolerance: float = RIGID_TOLERANCE) -> np.ndarray:
    """Validate a 4 x 4 rigid transform.

    :param T: the matrix.
    :param name: what to call it in the error message (a file path, an argument name).
    :param tolerance: absolute tolerance per entry of ``R^T R - I``, of ``det R - 1`` and of the
        last row against ``0 0 0 1``.
    :return: (4, 4) float64 copy of ``T``.
    :raises InputError: wrong shape, non-finite entries, a non-orthonormal or reflecting
        rotation, or a last row other than ``0 0 0 1``.
    """
    try:
        raw = np.asarray(T)
    except ValueError as exc:   # ragged rows
        raise InputError(f'{name}: expected a 4 x 4 transform ({exc})') from None
    if raw.dtype.kind not in 'iuf' or holds_bool(T):   # not text, booleans or complex numbers
        raise InputError(f'{name}: a transform holds real numbers, got dtype {raw.dtype}')
    T = raw.astype(np.float64)
    if T.shape != (4, 4):
        raise InputError(f'{name}: expected a 4 x 4 transform, got shape {T.shape}')
    if not np.isfinite(T).all():
        raise InputError(f'{name}: transform has non-finite entries')
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > tolerance:
        raise InputError(f'{name}: last row of the transform is {T[3].tolist()}, expected '
                         '[0, 0, 0, 1]')
    R = T[:3, :3]
    error = np.abs(R.T @ R - np.eye(3)).max()
    if error > tolerance:
        hint = ('a matrix rounded to 3 decimals is off by about that much: write it with 6 or '
                'more' if error < 0.01 else 'it scales or shears: not a rotation')
        raise InputError(f'{name}: rotation is not orthonormal (max |R^T R - I| = {error:.3g} > '
                         f'{tolerance:g}; {hint})')
    det = np.linalg.det(R)
    if abs(det - 1.0) > tolerance:
        raise InputError(f'{name}: rotation has determinant {det:.6g}, expected +1')
    return T


def read_transform(path: str | os.PathLike) -> np.ndarray:
    """Read a rigid transform, e.g. a ground truth ``T_target_source``.

    :param path: a text file of 4 rows of 4 numbers (whitespace or comma separated, ``#``
        comments), a ``.npy`` holding a (4, 4) array, or a ``.json`` / ``.yaml`` / ``.yml``
        document that is a 4 x 4 list of rows or holds one under ``T_target_source`` (the
        output of ``cross-pcr register`` and of ``evaluate``'s records) or ``matrix`` (the
        extrinsic that ``cross-pcr calibrate`` writes).
    :return: (4, 4) float64 homogeneous transform (rotation block and translation in metres).
    :raises InputError: missing file, malformed content or a transform that is not rigid
        within :data:`RIGID_TOLERANCE`.
    """
    path = os.fspath(path)
    _check_exists(path)
    if path.lower().endswith(('.json', '.yaml', '.yml')):
        return check_rigid(_document_matrix(path), name=path)
    if path.lower().endswith('.npy'):
        T = _load_npy(path)
        if not np.issubdtype(T.dtype, np.number):
            raise InputError(f'{path}: expected a numeric array, got dtype {T.dtype}')
        return check_rigid(T, name=path)
    if path.lower().endswith(('.ply', '.pcd')):
        raise InputError(f'{path}: a point cloud file, not a 4 x 4 transform (a text file of '
                         '4 rows of 4 numbers, .npy, .json or .yaml)')
    try:
        with open(path, 'rb') as f:
            # A transform is a few hundred bytes: more than this is a cloud passed by mistake,
            # which is not read whole to say so.
            raw = f.read(MAX_TRANSFORM_BYTES + 1)
    except OSError as err:
        raise InputError(f'{path}: cannot read: {err.strerror}') from err
    if len(raw) > MAX_TRANSFORM_BYTES or b'\0' in raw:
        raise InputError(f'{path}: not a 4 x 4 transform: '
                         + ('binary content' if b'\0' in raw else
                            f'more than {MAX_TRANSFORM_BYTES // 1024} KiB of text')
                         + ' (a point cloud passed as a transform?)')
    rows = [r for r in _tokenised_rows(path, raw) if r]
    if len(rows) != 4 or any(len(r) != 4 for r in rows):
        widths = [len(r) for r in rows]
        shown = (str(widths) if len(widths) <= 8
                 else f'{len(widths)} rows, the first of {widths[:4]}')
        raise InputError(f'{path}: expected 4 rows of 4 numbers, got {shown} numbers')
    try:
        T = np.array(rows, dtype=np.float64)
    except ValueError as err:
        raise InputError(f'{path}: transform has a non-numeric entry: {err}') from err
    return check_rigid(T, name=path)


#: Keys under which a JSON or YAML document holds a transform (:func:`read_transform`).
TRANSFORM_KEYS = ('T_target_source', 'matrix')


def _document_matrix(path: str) -> np.ndarray:
    """The 4 x 4 matrix of a JSON or YAML document: the document itself, or its entry under
    one of :data:`TRANSFORM_KEYS`."""
    try:
        with open(path, 'rb') as f:
            text = f.read().decode('utf-8-sig')
    except OSError as err:
        raise InputError(f'{path}: cannot read: {err.strerror}') from err
    except UnicodeDecodeError as err:
        raise InputError(f'{path}: not UTF-8 text ({err.reason} at byte {err.start})') from None
    if path.lower().endswith('.json'):
        try:
            document = json.loads(text)
        except ValueError as err:      # json.JSONDecodeError
            raise InputError(f'{path}: not valid JSON: {err}') from None
    else:
        import yaml

        from ..core.config import yaml_error, yaml_load

        try:
            document = yaml_load(text)  # numbers typed as the config files type them
        except yaml.YAMLError as err:
            raise InputError(f'{path}: not valid YAML: {yaml_error(err)}') from None
    if document is None:
        raise InputError(f'{path}: an empty document, no transform')
    if isinstance(document, dict):
        key = next((k for k in TRANSFORM_KEYS if k in document), None)
        if key is None:
            raise InputError(f'{path}: expected a 4 x 4 list of rows, or one under '
                             f'{" or ".join(TRANSFORM_KEYS)}; found the keys '
                             f'{", ".join(map(str, list(document)[:8]))}')
        document = document[key]
        if document is None:
            raise InputError(f'{path}: {key} is null, no transform'
                             + (' (the registration it comes from failed)'
                                if key == 'T_target_source' else ''))
    try:
        matrix = np.array(document)
        kind = matrix.dtype.kind   # text ('1') and booleans are not numbers
        if kind in 'iu' and holds_bool(document):
            kind = 'b'   # true among numbers: numpy reads it as 1
        matrix = matrix.astype(np.float64)
    except (TypeError, ValueError, OverflowError) as err:
        raise InputError(f'{path}: the transform is not a 4 x 4 list of numbers: {err}') from None
    if kind not in 'iuf':
        raise InputError(f'{path}: the transform is not a 4 x 4 list of numbers (it holds '
                         f'{"booleans" if kind == "b" else "text or other values"})')
    return matrix


def write_transform(path: str | os.PathLike, T: np.ndarray) -> None:
    """Write a rigid transform as text (4 rows, full float64 precision) or ``.npy``.

    :param path: the output path; ``.npy`` writes a binary array, anything else text.
    :param T: (4, 4) rigid transform.
    :raises InputError: ``T`` is not a rigid 4 x 4 transform.
    """
    path = os.fspath(path)
    T = check_rigid(T, name=path)
    if path.lower().endswith('.npy'):
        _save_npy(path, T)
    else:
        np.savetxt(path, T, fmt='%.17g')
