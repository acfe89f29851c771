"""Large maps: crop the part around a pose guess, and keep it prepared while the pose stays near.

A building-scale LiDAR map has millions of points, but a depth camera sees a few metres. Preparing
the whole map for every frame would cost time linear in the map, and the dense cap
(``pyramid.max_dense_points``) would thin it until the local surfaces the camera sees are too
sparse to match. :class:`MapIndex` sorts the map into a coarse voxel grid once (O(N log N)), so a
spherical crop costs time proportional to the points near the query, not to the map.
:class:`LocalMap` adds a cache: the prepared crop is reused until the guess moves more than
``reuse_distance`` from the crop centre.

Typical use::

    local = LocalMap(map_points, registrar, radius=8.0)
    for frame, guess in frames:
        result = registrar.register(frame, local.around(guess[:3, 3]),
                                    init_T_target_source=guess)
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .geometry import as_local_points

#: Edge of the coarse grid cells that index the map [m].
DEFAULT_CELL_SIZE = 2.0


class MapIndex:
    """A map cloud sorted by coarse grid cell, for fast spherical crops.

    :param points: (N, 3+) map points [m] in the map frame (extra columns dropped).
    :param cell_size: edge of the grid cells [m]; a crop touches about
        ``(2 radius / cell_size + 1)^3`` cells.
    :raises InputError: on malformed points or a non-positive cell size.

    :ivar points: (N, 3) float32 points sorted by cell, relative to :attr:`origin`.
    :ivar origin: (3,) float64: zeros, or for a map with large coordinates (UTM) the local
        origin of :func:`~cross_pcr_ros.core.geometry.as_local_points`.
    """

    def __init__(self, points: np.ndarray, *, cell_size: float = DEFAULT_CELL_SIZE) -> None:
        if not cell_size > 0:
            raise InputError(f'cell_size must be > 0, got {cell_size}')
        pts, self.origin = as_local_points(points, 'map', min_points=1)
        self.cell_size = float(cell_size)
        cells = np.floor(pts / self.cell_size).astype(np.int64)
        self._origin = cells.min(axis=0)
        cells -= self._origin
        self._dims = cells.max(axis=0) + 1
        keys = self._flat(cells)
        order = np.argsort(keys, kind='stable')
        self.points = pts[order]
        self._keys, self._starts, counts = np.unique(keys[order], return_index=True,
                                                     return_counts=True)
        self._ends = self._starts + counts

    def __len__(self) -> int:
        return len(self.points)

    def _flat(self, cells: np.ndarray) -> np.ndarray:
        return (cells[:, 0] * self._dims[1] + cells[:, 1]) * self._dims[2] + cells[:, 2]

    def crop(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Map points within ``radius`` of ``centre``.

        :param centre: (3,) crop centre [m] in the map frame.
        :param radius: crop radius [m], > 0.
        :returns: (M, 3) float32 points (possibly none), grouped by cell; float64 when the map's
            coordinates are large (see :attr:`origin`).
        """
        centre = np.asarray(centre, dtype=np.float64).reshape(3)
        if not (np.isfinite(centre).all() and radius > 0):
            raise InputError(f'crop needs a finite centre and radius > 0, got {centre}, {radius}')
        if self.origin.any():   # the index holds the points about their origin
            crop = self._crop(centre - self.origin, radius)
            return crop.astype(np.float64) + self.origin
        return self._crop(centre, radius)

    def _crop(self, centre: np.ndarray, radius: float) -> np.ndarray:
        lo = np.maximum(np.floor((centre - radius) / self.cell_size).astype(np.int64)
                        - self._origin, 0)
        hi = np.minimum(np.floor((centre + radius) / self.cell_size).astype(np.int64)
                        - self._origin, self._dims - 1)
        if np.any(hi < lo):
            return np.zeros((0, 3), dtype=np.float32)
        axes = [np.arange(lo[d], hi[d] + 1) for d in range(3)]
        cells = np.stack(np.meshgrid(*axes, indexing='ij'), axis=-1).reshape(-1, 3)
        wanted = self._flat(cells)
        slot = np.searchsorted(self._keys, wanted)
        inside = slot < len(self._keys)
        slot, wanted = slot[inside], wanted[inside]
        slot = slot[self._keys[slot] == wanted]  # occupied cells only
        if len(slot) == 0:
            return np.zeros((0, 3), dtype=np.float32)
        # Gather the runs of the occupied cells without a Python loop over cells.
        starts, ends = self._starts[slot], self._ends[slot]
        lengths = ends - starts
        offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        candidates = self.points[np.arange(lengths.sum()) + offsets]
        d2 = ((candidates - centre.astype(np.float32)) ** 2).sum(axis=1)
        return candidates[d2 <= radius * radius]


class LocalMap:
    """The prepared crop of a large map around the current pose guess, re-prepared on demand.

    :param points: (N, 3+) map points [m], or a :class:`MapIndex`.
    :param registrar: the :class:`~cross_pcr_ros.core.Registrar` that prepares the crops.
    :param radius: crop radius [m]: the sensor's useful range plus the pose uncertainty.
    :param reuse_distance: the cached crop is reused while the query centre stays within this
        distance [m] of the crop's centre; default a quarter of ``radius``.
    :raises InputError: on a non-positive radius or a crop with too few points.
    """

    def __init__(self, points: np.ndarray | MapIndex, registrar: object, *, radius: float,
                 reuse_distance: float | None = None) -> None:
        if not radius > 0:
            raise InputError(f'radius must be > 0, got {radius}')
        self.index = points if isinstance(points, MapIndex) else MapIndex(points)
        self.registrar = registrar
        self.radius = float(radius)
        self.reuse_distance = self.radius / 4 if reuse_distance is None else float(reuse_distance)
        self._centre: np.ndarray | None = None
        self._prepared = None
        #: Crops prepared so far (a cache miss each).
        self.num_prepared = 0

    def around(self, centre: np.ndarray):
        """The prepared crop around ``centre`` (3,) [m], from the cache when close enough.

        :returns: a :class:`~cross_pcr_ros.core.PreparedCloud` of the map points within
            ``radius`` of the crop centre.
        :raises InputError: when the crop holds too few points to register against.
        """
        centre = np.asarray(centre, dtype=np.float64).reshape(3)
        if (self._prepared is not None
                and np.linalg.norm(centre - self._centre) <= self.reuse_distance):
            return self._prepared
        crop = self.index.crop(centre, self.radius)
        if len(crop) < 3:
            raise InputError(f'the map has {len(crop)} points within {self.radius:g} m of '
                             f'{np.round(centre, 2).tolist()}; is the pose guess in the map?')
        self._prepared = self.registrar.prepare(crop, name='map crop')
        self._centre = centre
        self.num_prepared += 1
        return self._prepared

    def reset(self) -> None:
        """Drop the cached crop (e.g. after the map changed)."""
        self._centre = None
        self._prepared = None
