"""Large maps: crop the part around a pose guess, and keep it prepared while the pose stays near.

A building-scale LiDAR map has millions of points, but a depth camera sees a few metres. Preparing
the whole map for every frame would cost time linear in the map, and the dense cap
(``pyramid.max_dense_points``) would thin it until the local surfaces the camera sees are too
sparse to match. :class:`MapIndex` sorts the map into a coarse voxel grid once (O(N log N)), so a
spherical crop costs time proportional to the points near the query, not to the map.
:class:`LocalMap` adds a cache: the prepared crop is reused until the guess moves more than
``reuse_distance`` from the crop centre.

Typical use::

    local = LocalMap(map_points, registrar, radius=5.0)
    for frame, guess in frames:
        # Where the guess puts the frame (a depth camera's points lie ahead of it).
        middle = crop_centre(guess, frame)
        result = registrar.register(frame, local.around(middle), init_T_target_source=guess)
"""

from __future__ import annotations

import threading

import numpy as np

from .errors import InputError
from .geometry import (as_local_points, as_transform, finite_number, MAX_REACH, point_array,
                       reaches_far)

#: Edge of the coarse grid cells that index the map [m].
DEFAULT_CELL_SIZE = 2.0
#: Farthest a map point may lie from the map's (local) origin [m]: 1000 km. Beyond it a point is
#: a stray or an invalid-point marker, and the index's grid of cells would grow too large.
MAX_MAP_REACH = 1e6


#: :func:`crop_centre` takes the median of an even subset of at most about this many points.
CENTRE_POINTS = 20_000


def crop_centre(T_target_source: np.ndarray, points: np.ndarray | None, *,
                min_range: float = 0.0, max_range: float = 0.0) -> np.ndarray:
    """(3,) float64 crop centre in the target frame: where ``T_target_source`` (4, 4) puts the
    middle of a frame's (N, 3) ``points`` (the median of the ones a registration keeps, over
    an even subset of about :data:`CENTRE_POINTS`), or the frame's origin without any. A depth
    camera's points lie ahead of it, so a crop about the camera spends half its sphere behind
    it.

    Kept are the finite points within :data:`~cross_pcr_ros.core.geometry.MAX_REACH` of the
    frame's origin (a driver's FLT_MAX markers of missing returns are finite) and within the
    range gate ``min_range`` / ``max_range`` [m] (0 = off; pass ``pyramid.min_range`` /
    ``max_range``, as the registration gates the frame).

    :raises InputError: on a ``T_target_source`` that is not a rigid transform, or ``points``
        not of shape (N, >=3) (a transposed (3, N) frame would give a wrong centre silently).
    """
    T = as_transform(T_target_source, 'T_target_source')
    middle = np.zeros(3)
    if points is not None:
        points = point_array(points, 'points')
    if points is not None and len(points):
        subset = np.asarray(points[::max(1, len(points) // CENTRE_POINTS)],
                            dtype=np.float64)[:, :3]
        with np.errstate(over='ignore', invalid='ignore'):
            reach = np.linalg.norm(subset, axis=1)
        keep = np.isfinite(reach) & (reach <= MAX_REACH) & (reach >= min_range)
        if max_range > 0:
            keep &= reach <= max_range
        if keep.any():
            middle = np.median(subset[keep], axis=0)
    return T[:3, 3] + T[:3, :3] @ middle


def _centre(centre: object) -> np.ndarray:
    """(3,) float64 finite crop centre, or a clear error (a whole 4x4 pose is a common slip)."""
    try:
        array = np.asarray(centre, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f'the crop centre must be 3 finite coordinates, got {centre!r}') from exc
    if array.shape == (4, 4):
        raise InputError('the crop centre is a position (3,), not a 4x4 pose: pass '
                         'guess[:3, 3]')
    if array.size != 3 or not np.isfinite(array).all():
        raise InputError(f'the crop centre must be 3 finite coordinates, got '
                         f'{np.round(array, 3).tolist()}')
    # A copy, read-only: the caller's guess[:3, 3] is a view of its pose, which it may move in
    # place; a crop's centre kept as that view would follow it and never be left.
    array = array.reshape(3).copy()
    array.setflags(write=False)
    return array


class MapIndex:
    """A map cloud sorted by coarse grid cell, for fast spherical crops.

    :param points: (N, 3+) map points [m] in the map frame (extra columns dropped).
    :param cell_size: edge of the grid cells [m]; a crop touches about
        ``(2 radius / cell_size + 1)^3`` cells.
    :raises InputError: on malformed points or a non-positive cell size.

    :ivar points: (N, 3) float32 points sorted by cell, relative to :attr:`origin` (float64
        for a float64 or integer map that reaches beyond
        :data:`~cross_pcr_ros.core.geometry.LARGE_COORDINATE` from it: twice the memory).
    :ivar origin: (3,) float64: zeros, or for a map with large coordinates (UTM) the local
        origin of :func:`~cross_pcr_ros.core.geometry.as_local_points`.
    """

    def __init__(self, points: np.ndarray, *, cell_size: float = DEFAULT_CELL_SIZE) -> None:
        cell_size = finite_number(cell_size, 'cell_size')
        if not cell_size > 0:
            raise InputError(f'cell_size must be > 0, got {cell_size}')
        pts, self.origin = as_local_points(points, 'map', min_points=1)
        raw = np.asarray(points)
        exact = raw.dtype.kind in 'iu' or (raw.dtype.kind == 'f' and raw.dtype.itemsize >= 8)
        if exact and reaches_far(pts):
            # A float64 (or integer) map reaching beyond LARGE_COORDINATE from its origin keeps
            # float64: float32 would round its far parts (1.5 cm at 300 km).
            xyz = raw[:, :3].astype(np.float64)
            pts = xyz[np.isfinite(xyz).all(axis=1)] - self.origin
        far = int(np.count_nonzero(np.abs(pts).max(axis=1) > MAX_MAP_REACH))
        if far:
            raise InputError(f'the map has {far} points more than {MAX_MAP_REACH:g} m from its '
                             'other points (strays, or invalid points marked by a huge value); '
                             'remove them first')
        self.cell_size = float(cell_size)
        # In float64, as the crop's bounds are: a point within a float32 step of a cell edge
        # lies in the cell that the crop looks in.
        with np.errstate(over='ignore'):
            reach = float(np.abs(pts).max()) / self.cell_size
        if not reach < 2.0 ** 52:
            # Past it the integer cell numbers overflow (or lose their units): every point
            # would fall in one cell, and every crop come back empty.
            raise InputError(f'the map reaches {reach:.3g} cells of {self.cell_size:g} m from '
                             'its origin: too many to index; take a larger cell_size')
        cells = np.floor(pts.astype(np.float64, copy=False) / self.cell_size).astype(np.int64)
        self._origin = cells.min(axis=0)
        cells -= self._origin
        self._dims = cells.max(axis=0) + 1
        if np.prod(self._dims.astype(np.float64)) >= 2.0 ** 62:
            raise InputError(f'the map spans {self._dims.tolist()} cells of {self.cell_size:g} m: '
                             'too many to index; take a larger cell_size')
        keys = self._flat(cells)
        order = np.argsort(keys, kind='stable')
        self.points = pts[order]
        self._keys, self._starts, counts = np.unique(keys[order], return_index=True,
                                                     return_counts=True)
        self._ends = self._starts + counts
        # The occupied cells themselves (K, 3), in key order, for crops wider than the map.
        self._cells = np.stack(np.unravel_index(self._keys, tuple(self._dims)), axis=1)

    def __len__(self) -> int:
        return len(self.points)

    def _flat(self, cells: np.ndarray) -> np.ndarray:
        return (cells[:, 0] * self._dims[1] + cells[:, 1]) * self._dims[2] + cells[:, 2]

    def crop(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Map points within ``radius`` of ``centre``.

        :param centre: (3,) crop centre [m] in the map frame.
        :param radius: crop radius [m], > 0.
        :returns: (M, 3) float32 points (possibly none), grouped by cell; float64 when the map's
            coordinates are large (see :attr:`origin` and :attr:`points`).
        """
        centre = _centre(centre)
        try:
            value = finite_number(radius, 'the crop radius')
        except InputError:   # text, None, NaN, inf: refused below
            value = -1.0
        if not value > 0:
            raise InputError(f'the crop radius must be finite and > 0, got {radius!r}')
        radius = value
        if self.origin.any():   # the index holds the points about their origin
            crop = self._crop(centre - self.origin, radius)
            return crop.astype(np.float64) + self.origin
        return self._crop(centre, radius)

    def _crop(self, centre: np.ndarray, radius: float) -> np.ndarray:
        # Cell bounds clipped to the grid while still floats: a radius far beyond the map
        # cannot overflow the integer cells.
        lo = np.floor((centre - radius) / self.cell_size) - self._origin
        hi = np.floor((centre + radius) / self.cell_size) - self._origin
        if np.any(hi < 0) or np.any(lo > self._dims - 1):
            return np.zeros((0, 3), dtype=np.float32)
        lo = np.clip(lo, 0, self._dims - 1).astype(np.int64)
        hi = np.clip(hi, 0, self._dims - 1).astype(np.int64)
        if np.prod((hi - lo + 1).astype(np.float64)) <= len(self._keys):
            axes = [np.arange(lo[d], hi[d] + 1) for d in range(3)]
            cells = np.stack(np.meshgrid(*axes, indexing='ij'), axis=-1).reshape(-1, 3)
            wanted = self._flat(cells)
            slot = np.searchsorted(self._keys, wanted)
            inside = slot < len(self._keys)
            slot, wanted = slot[inside], wanted[inside]
            slot = slot[self._keys[slot] == wanted]  # occupied cells only
        else:
            # A box of more cells than the map occupies: test the occupied ones instead (the
            # same cells in the same key order, in memory that the map bounds).
            within = np.all((self._cells >= lo) & (self._cells <= hi), axis=1)
            slot = np.flatnonzero(within)
        if len(slot) == 0:
            return np.zeros((0, 3), dtype=np.float32)
        # Gather the runs of the occupied cells without a Python loop over cells.
        starts, ends = self._starts[slot], self._ends[slot]
        lengths = ends - starts
        offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        candidates = self.points[np.arange(lengths.sum()) + offsets]
        # In the points' own precision: a float64 index keeps its far points exact.
        d2 = ((candidates - centre.astype(candidates.dtype)) ** 2).sum(axis=1)
        if radius * radius >= float(np.finfo(np.float32).max):
            return candidates   # a sphere beyond float32's range holds every candidate
        return candidates[d2 <= radius * radius]


class LocalMap:
    """The prepared crop of a large map around the current pose guess, re-prepared on demand.

    Threads may share one: a crop is cached together with its centre (two threads that miss
    the cache at once both prepare a crop, and the later one stays cached).

    :param points: (N, 3+) map points [m], or a :class:`MapIndex`.
    :param registrar: the :class:`~cross_pcr_ros.core.Registrar` that prepares the crops.
    :param radius: crop radius [m] about the centre asked for: with the frame's middle as the
        centre (where the guess puts the frame's median point), the frame's extent about it
        plus the pose uncertainty; with the sensor's position, its whole useful range.
    :param reuse_distance: the cached crop is reused while the query centre stays within this
        distance [m] of the crop's centre; default a quarter of ``radius``, and less than it
        (the radius should cover this distance too).
    :param descriptors: prepare each crop's descriptors at once; False (default) = its geometry
        only, described by the first registration that runs the feature chain on it (a tracked
        frame, ``prior.mode: track``, needs none: a crop change then costs a fraction of the
        time), and kept so for the crop's next registrations.
    :raises InputError: on a non-positive or infinite radius, a reuse distance outside
        [0, radius), or a crop with too few points.
    """

    def __init__(self, points: np.ndarray | MapIndex, registrar: object, *, radius: float,
                 reuse_distance: float | None = None, descriptors: bool = False) -> None:
        radius = finite_number(radius, 'radius')
        if radius <= 0:
            raise InputError(f'radius must be finite and > 0, got {radius}')
        reuse = (radius / 4 if reuse_distance is None
                 else finite_number(reuse_distance, 'reuse_distance'))
        if not 0 <= reuse < radius:
            raise InputError(f'reuse_distance must be at least 0 and less than the radius '
                             f'({radius:g} m), got {reuse}')
        self.index = points if isinstance(points, MapIndex) else MapIndex(points)
        self.registrar = registrar
        self.radius = float(radius)
        self.reuse_distance = float(reuse)
        self.descriptors = bool(descriptors)
        # (centre, prepared crop), replaced as one: a thread reading it never pairs one crop's
        # centre with another crop.
        self._cached: tuple[np.ndarray, object] | None = None
        self._count_lock = threading.Lock()
        #: Crops prepared so far (a cache miss each; counted under a lock, for threads).
        self.num_prepared = 0

    def around(self, centre: np.ndarray):
        """The prepared crop around ``centre`` (3,) [m], from the cache when close enough.

        :returns: a :class:`~cross_pcr_ros.core.PreparedCloud` of the map points within
            ``radius`` of the crop centre.
        :raises InputError: when the crop holds too few points to register against.
        """
        centre = _centre(centre)
        cached = self._cached
        if cached is not None and np.linalg.norm(centre - cached[0]) <= self.reuse_distance:
            return cached[1]
        crop = self.index.crop(centre, self.radius)
        if len(crop) < 3:
            raise InputError(f'the map has {len(crop)} points within {self.radius:g} m of '
                             f'{np.round(centre, 2).tolist()}; is the pose guess in the map?')
        prepared = self.registrar.prepare(crop, name='map crop', descriptors=self.descriptors)
        self._cached = (centre, prepared)
        with self._count_lock:
            self.num_prepared += 1
        return prepared

    def reset(self) -> None:
        """Drop the cached crop: the next :meth:`around` prepares a new one. The index holds
        a copy of the map's points, so a changed map needs a new ``LocalMap`` (or one built on
        a new :class:`MapIndex`); this does not read the map again."""
        self._cached = None
