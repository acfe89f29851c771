"""The full content of a point cloud file: coordinates, layout, colours and every other field."""

from __future__ import annotations

from dataclasses import dataclass
import os
import re
from typing import Mapping, Sequence

import numpy as np

from ..core.errors import InputError
from ..core.geometry import reaches_far, refuse_coarse_floats


#: A line break followed by a line of nothing but blanks, or such a first line.
_BLANK_LINE = re.compile(rb'[\r\n][ \t\f\v]*(?:\r\n|\r(?!\n)|\n)[ \t\f\v]*\S')
_BLANK_FIRST_LINE = re.compile(rb'[ \t\f\v]*(?:\r\n|\r|\n)')
#: Bytes that separate tokens (what ``bytes.split()`` splits on).
_WHITESPACE = np.zeros(256, dtype=bool)
_WHITESPACE[list(b' \t\n\r\x0b\x0c')] = True


def text_rows(body: bytes) -> list[bytes]:
    """The non-blank lines of a text body (``\n``, ``\r\n`` or ``\r`` ends a line): blank
    lines hold no point (some writers leave one after the header)."""
    rows = body.splitlines()
    if _BLANK_LINE.search(body) or _BLANK_FIRST_LINE.match(body):
        rows = [row for row in rows if row.strip()]
    return rows


def tokens_per_row(rows: list[bytes]) -> np.ndarray:
    """(R,) the number of whitespace-separated tokens of each row, counted on the bytes at
    once (a loop over a million rows would cost a second)."""
    buf = np.frombuffer(b'\n'.join(rows) + b'\n', dtype=np.uint8)
    space = _WHITESPACE[buf]
    starts = np.flatnonzero(~space[1:] & space[:-1]) + 1     # the first byte of each token
    if len(buf) and not space[0]:
        starts = np.concatenate([[0], starts])
    breaks = np.flatnonzero(buf == ord('\n'))                # the end of each row
    return np.bincount(np.searchsorted(breaks, starts), minlength=len(rows))


def row_tokens(path: str, rows: list[bytes], count: int, width: int, names: list[str], *,
               kind: str, item: str) -> list[bytes]:
    """The tokens of the first ``count`` of ``rows``, each of which must hold ``width`` values
    (a line with a value too many or too few would shift every later one).

    :param names: the fields a row holds, named in errors; ``kind``: the format (``'PCD'``);
        ``item``: what a row is (``'point'``).
    :raises InputError: fewer rows than ``count``, or a row of another width.
    """
    if len(rows) < count:
        raise InputError(f'{path}: {kind} ascii data has {len(rows)} {item} lines, {count} '
                         'expected')
    rows = rows[:count]
    per_row = tokens_per_row(rows)
    if (per_row != width).any():
        bad = int(np.argmax(per_row != width))
        raise InputError(f'{path}: {kind} ascii {item} {bad} has {per_row[bad]} values, '
                         f'{width} expected ({" ".join(names)})')
    return b' '.join(rows).split()


def stored_coordinates(xyz: np.ndarray | Sequence[np.ndarray],
                       path: str = 'the file') -> np.ndarray:
    """A file's (..., 3) coordinates as float32, or as float64 when they are stored in float64
    (or as integers) and reach beyond :data:`~cross_pcr_ros.core.geometry.LARGE_COORDINATE`
    (a map in UTM: float32 would keep them only to 0.5 m there; the registrar takes a local
    origin).

    :param xyz: the (..., 3) coordinates, or the x, y and z fields as stored, each (...,):
        their narrowest type decides (a ``double x`` beside a ``float y`` keeps y's float32
        rounding, which float64 would only hide from the checks that refuse it).
    :raises InputError: float16 coordinates that lie more than 1 cm apart
        (:func:`~cross_pcr_ros.core.geometry.refuse_coarse_floats`), named by ``path``.
    """
    if isinstance(xyz, np.ndarray):
        columns = [xyz]
        stacked = xyz
    else:
        columns = [np.asarray(c) for c in xyz]
        stacked = np.stack(columns, axis=-1)
    if isinstance(xyz, np.ndarray):
        refuse_coarse_floats(xyz, path)
    else:
        for column in columns:
            if column.dtype.kind == 'f' and column.dtype.itemsize < 4:
                # Each field in its own type: refused by its own reach, not a neighbour's.
                refuse_coarse_floats(column[..., None], path)
    exact = all(c.dtype.kind in 'iu' or (c.dtype.kind == 'f' and c.dtype.itemsize >= 8)
                for c in columns)
    if exact and reaches_far(stacked):
        return np.ascontiguousarray(stacked, dtype=np.float64)
    return np.ascontiguousarray(stacked, dtype=np.float32)


@dataclass(frozen=True, repr=False)
class PointCloudFields:
    """A point cloud as stored in its file, organised layout and invalid points kept.

    :ivar path: the file it came from.
    :ivar xyz: float32 coordinates in the file's frame [m] (float64 where the file stores
        float64 beyond 1e4 m: :func:`stored_coordinates`): (H, W, 3) for an organised cloud
        (a PCD with ``HEIGHT > 1``, or an (H, W, C) ``.npy``), otherwise (N, 3). Missing points
        stay NaN.
    :ivar colors: uint8 RGB with the leading shape of ``xyz`` plus (3,), or None.
    :ivar fields: every stored field by name (including ``x``, ``y``, ``z``) with its stored dtype
        and the leading shape of ``xyz``; a field with ``COUNT > 1`` gets a trailing axis.
    :ivar viewpoint: (7,) float64 PCD acquisition viewpoint ``tx ty tz qw qx qy qz``, or None.
    """

    path: str
    xyz: np.ndarray
    colors: np.ndarray | None
    fields: Mapping[str, np.ndarray]
    viewpoint: np.ndarray | None = None

    @property
    def organized(self) -> bool:
        """Whether the cloud keeps an image layout (``xyz`` is (H, W, 3))."""
        return self.xyz.ndim == 3

    @property
    def height(self) -> int:
        """Rows of the layout (1 for an unorganised cloud)."""
        return self.xyz.shape[0] if self.organized else 1

    @property
    def width(self) -> int:
        """Columns of the layout (the point count for an unorganised cloud)."""
        return self.xyz.shape[1] if self.organized else self.xyz.shape[0]

    @property
    def finite_mask(self) -> np.ndarray:
        """Bool mask, shape of ``xyz`` without its last axis: all three coordinates finite."""
        return np.isfinite(self.xyz).all(axis=-1)

    @property
    def points(self) -> np.ndarray:
        """(N, 3) finite points (the dtype of :attr:`xyz`), in storage (row-major) order."""
        return np.ascontiguousarray(self.xyz[self.finite_mask])

    @property
    def point_colors(self) -> np.ndarray | None:
        """(N, 3) uint8 colours of :attr:`points`, or None."""
        if self.colors is None:
            return None
        return np.ascontiguousarray(self.colors[self.finite_mask])

    def __repr__(self) -> str:
        layout = f'{self.height}x{self.width}' if self.organized else f'{self.width}'
        valid = int(self.finite_mask.sum())
        return (f'PointCloudFields(path={self.path!r}, layout={layout}, finite={valid}, '
                f'colors={self.colors is not None}, fields={list(self.fields)})')


def read_bytes(path: str | os.PathLike) -> tuple[str, bytes]:
    """The path as a string and the whole file, or an :class:`InputError` naming the path."""
    path = os.fspath(path)
    try:
        with open(path, 'rb') as f:
            return path, f.read()
    except OSError as err:
        raise InputError(f'{path}: cannot read: {err.strerror}') from err
