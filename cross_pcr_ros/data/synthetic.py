"""Synthetic cross-source scenes: a procedural room seen by a depth camera and mapped by a LiDAR.

Everything is deterministic in the seed and runs headless on the CPU with Open3D's
``RaycastingScene``.

Frames and conventions:

- **world / map frame**: z up, the floor is ``z = 0`` and the room spans
  ``[0, size_x] x [0, size_y] x [0, size_z]`` [m]. The LiDAR and SfM-like maps live here.
- **camera frame** (optical): x right, y down, z forward [m]. ``T_world_camera`` maps camera
  points into the world frame, so for a pair ``T_target_source == T_world_camera``.
- **LiDAR frame**: x forward, y left, z up; beam elevations are angles above the xy plane.

Seeds: each function takes a non-negative ``seed`` (an int or a tuple of ints) and derives its
own random stream from it, so the room of seed 3 does not change when a sensor option changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import functools
import logging
import math
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from ..core.errors import CrossPCRError, InputError

_LOG = logging.getLogger(__name__)

#: Protocol thresholds of a well-posed pair (see the design notes): overlap and the smallest
#: eigenvalue of the mean normal outer product of the view.
WELL_POSED_MIN_OVERLAP = 0.6
WELL_POSED_MIN_EIGENVALUE = 0.03
#: Distance under ground truth within which a camera point counts as overlapping the map [m].
OVERLAP_DISTANCE = 0.1
#: The view is voxelised at this size before overlap and normals are measured [m], so both
#: metrics weigh surface area rather than pixels (near surfaces get far more pixels).
METRIC_VOXEL_SIZE = 0.05
#: Radius of the normal estimation of the eigenvalue metric [m].
METRIC_NORMAL_RADIUS = 0.1
#: :meth:`SyntheticPair.room_fit`: a view point within this of the room's surfaces is on them [m].
ROOM_FIT_DISTANCE = 0.05
#: :meth:`SyntheticPair.room_fit`: a ray sees through the room when a surface lies more than this
#: in front of its point [m].
ROOM_FIT_MARGIN = 0.1

# A camera pose that sees fewer valid pixels than this share is redrawn (at most so many times).
_MIN_VALID_FRACTION = 0.2
_MAX_POSE_DRAWS = 20
# Random stream tags, one per consumer of a seed.
_ROOM, _LIDAR, _SFM, _VIEW, _CAMERA, _RIG = 1, 2, 3, 4, 5, 6

_Seed = int | Sequence[int]


def _o3d():
    try:
        import open3d
    except ImportError as err:  # pragma: no cover - open3d is a runtime dependency
        from ..core.errors import MissingDependencyError
        raise MissingDependencyError(
            'the synthetic scenes need Open3D: pip install open3d==0.20.0') from err
    return open3d


def _rng(seed: _Seed, *stream: int) -> np.random.Generator:
    """The generator of one stream of ``seed``: the seed's words and the stream's tags as one
    list. Kept as it is, since every figure of the docs rests on the data it draws, though two
    streams can share a list: the depth noise of view v, ``[seed, v, camera tag 5]``, draws what
    view 5's pose, ``[seed, view tag 4, 5]``, draws when v is 4 (and a tuple seed can collide
    with another seed's stream). The splits do not meet: their first words differ."""
    entropy = _seed_list(seed)
    if any(s < 0 for s in entropy):
        raise InputError(f'seed must be non-negative, got {seed!r}')
    return np.random.default_rng(entropy + list(stream))


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation about a unit axis."""
    k = np.asarray(axis, dtype=np.float64)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel-barycentre subsampling, deterministic and order independent.

    :param points: (N, 3) float points [m].
    :param voxel_size: edge of the cubic voxels [m], > 0.
    :return: (K, 3) float32 barycentres of the occupied voxels, sorted by voxel key.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if voxel_size <= 0:
        raise InputError(f'voxel_size must be positive, got {voxel_size}')
    if pts.shape[0] == 0:
        return np.zeros((0, 3), np.float32)
    keys = np.floor(pts / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    linear = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(linear, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=pts[:, i], minlength=counts.size)
                     for i in range(3)], axis=1)
    return (sums / counts[:, None]).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Room

_BOX_QUADS = np.array([[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4],
                       [2, 6, 7, 3], [0, 2, 3, 1], [4, 5, 7, 6]])
_BOX_TRIANGLES = np.concatenate([_BOX_QUADS[:, [0, 1, 2]], _BOX_QUADS[:, [0, 2, 3]]])
_BOX_CORNERS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)],
                        dtype=np.float64) - 0.5


class _MeshBuilder:
    """Accumulates triangle soups and the obstacle box of each furniture item."""

    def __init__(self) -> None:
        self.vertices: list[np.ndarray] = []
        self.triangles: list[np.ndarray] = []
        self.count = 0

    def add(self, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        self.vertices.append(vertices)
        self.triangles.append(triangles + self.count)
        self.count += vertices.shape[0]
        return vertices

    def box(self, center, size, yaw: float = 0.0, *, inward: bool = False) -> np.ndarray:
        v = (_BOX_CORNERS * np.asarray(size)) @ _rot_z(yaw).T + np.asarray(center)
        tri = _BOX_TRIANGLES[:, [0, 2, 1]] if inward else _BOX_TRIANGLES
        return self.add(v, tri)

    def cylinder(self, center_xy, radius: float, z0: float, z1: float,
                 segments: int = 24) -> np.ndarray:
        a = np.arange(segments) * (2.0 * math.pi / segments)
        ring = np.stack([center_xy[0] + radius * np.cos(a), center_xy[1] + radius * np.sin(a)],
                        axis=1)
        v = np.concatenate([np.c_[ring, np.full(segments, z0)], np.c_[ring, np.full(segments, z1)],
                            [[center_xy[0], center_xy[1], z0], [center_xy[0], center_xy[1], z1]]])
        i = np.arange(segments)
        j = (i + 1) % segments
        bottom, top = 2 * segments, 2 * segments + 1
        tri = np.concatenate([np.c_[i, j, j + segments], np.c_[i, j + segments, i + segments],
                              np.c_[np.full(segments, bottom), j, i],
                              np.c_[np.full(segments, top), i + segments, j + segments]])
        return self.add(v, tri)


@dataclass(frozen=True, eq=False, repr=False)
class Room:
    """A closed box room with furniture, as a triangle soup in the world frame.

    :ivar vertices: (V, 3) float64 vertex positions [m], world frame (z up, floor at z = 0).
    :ivar triangles: (F, 3) int32 vertex indices.
    :ivar size: (3,) float64 interior extent ``(x, y, z)`` [m]; the room spans ``[0, size]``.
    :ivar obstacles: (K, 2, 3) float64 axis-aligned ``(min, max)`` corners of each furniture
        item [m], used to keep sensors out of furniture.
    :ivar labels: the kind of each obstacle (``table``, ``box``, ``shelf``, ``cylinder``,
        ``partition``, ``door``).
    :ivar seed: the seed it was built from.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    size: np.ndarray
    obstacles: np.ndarray
    labels: tuple[str, ...]
    seed: _Seed = 0

    @functools.cached_property
    def mesh(self):
        """The room as a legacy ``open3d.geometry.TriangleMesh`` (built once, read-only use)."""
        o3d = _o3d()
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices.copy()),
                                         o3d.utility.Vector3iVector(self.triangles.copy()))
        mesh.compute_triangle_normals()
        return mesh

    @functools.cached_property
    def scene(self):
        """An ``open3d.t.geometry.RaycastingScene`` holding the room (built once)."""
        o3d = _o3d()
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                            o3d.core.Tensor(self.triangles.astype(np.uint32)))
        return scene

    def cast_rays(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, ...]:
        """First hit of each ray.

        :param origins: (..., 3) ray origins [m], world frame.
        :param directions: (..., 3) ray directions (any length; it is the unit of ``t``).
        :return: ``t`` (...) float64 hit parameter (inf for a miss) and (..., 3) float64 unit
            normals of the hit triangles.
        """
        o3d = _o3d()
        rays = np.concatenate(np.broadcast_arrays(origins, directions), axis=-1)
        out = self.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        return (out['t_hit'].numpy().astype(np.float64),
                out['primitive_normals'].numpy().astype(np.float64))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance of world points to the room's surfaces [m], shape (N,)."""
        o3d = _o3d()
        query = o3d.core.Tensor(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        return self.scene.compute_distance(query).numpy().astype(np.float64)

    def is_free(self, positions: np.ndarray, margin: float = 0.3) -> np.ndarray:
        """Whether world positions lie inside the room and ``margin`` away from every obstacle.

        :param positions: (N, 3) positions [m], world frame.
        :param margin: clearance to walls, floor, ceiling and furniture boxes [m].
        :return: (N,) bool.
        """
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        inside = np.all((p >= margin) & (p <= self.size - margin), axis=1)
        if self.obstacles.size:
            lo = self.obstacles[None, :, 0] - margin
            hi = self.obstacles[None, :, 1] + margin
            hit = np.all((p[:, None] >= lo) & (p[:, None] <= hi), axis=2).any(axis=1)
            inside &= ~hit
        return inside

    def sample_free_positions(self, rng: np.random.Generator, count: int, *,
                              height: tuple[float, float], margin: float = 0.3,
                              max_tries: int = 10000) -> np.ndarray:
        """Draw free positions uniformly over the floor at a height in ``height`` [m].

        :return: (count, 3) float64 positions, world frame.
        :raises CrossPCRError: if the room has not enough free space.
        """
        found: list[np.ndarray] = []
        batch = max(64, 4 * count)
        for _ in range(max(1, max_tries // batch)):
            xy = rng.uniform([0.0, 0.0], self.size[:2], size=(batch, 2))
            z = rng.uniform(height[0], height[1], size=(batch, 1))
            cand = np.concatenate([xy, z], axis=1)
            found.extend(cand[self.is_free(cand, margin)])
            if len(found) >= count:
                return np.array(found[:count])
        raise CrossPCRError(f'room of seed {self.seed!r} has no free space for {count} '
                            f'positions at height {height} m with margin {margin} m')

    def __repr__(self) -> str:
        sx, sy, sz = self.size
        return (f'Room(seed={self.seed!r}, size={sx:.2f}x{sy:.2f}x{sz:.2f} m, '
                f'obstacles={len(self.labels)}, triangles={self.triangles.shape[0]})')


# Outward directions of the four walls in the xy plane: y = 0, x = size_x, y = size_y, x = 0.
_WALL_NORMALS = ((0.0, -1.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))


class _Layout:
    """Footprint bookkeeping so furniture does not interpenetrate."""

    def __init__(self, size: np.ndarray, rng: np.random.Generator) -> None:
        self.size = size
        self.rng = rng
        self.footprints: list[np.ndarray] = []  # (2, 2) xy min / max

    def fits(self, lo: np.ndarray, hi: np.ndarray, clearance: float) -> bool:
        if np.any(lo < 0.0) or np.any(hi > self.size[:2]):
            return False
        for fp in self.footprints:
            if np.all(lo < fp[1] + clearance) and np.all(hi > fp[0] - clearance):
                return False
        return True

    def place(self, half_extent_xy: np.ndarray, yaw: float, *, clearance: float = 0.35,
              against_wall: bool = False, tries: int = 60) -> tuple[np.ndarray, float] | None:
        """Find a free spot for a footprint of local half extents ``half_extent_xy`` [m].

        Against a wall, the footprint's local +y axis points at the wall and its yaw is set
        accordingly. Returns ``(centre_xy, yaw)``, or None when no spot is found.
        """
        for _ in range(tries):
            if against_wall:
                back = _WALL_NORMALS[int(self.rng.integers(4))]
                yaw = math.atan2(back[1], back[0]) - math.pi / 2
            ext = np.abs(_rot_z(yaw)[:2, :2]) @ half_extent_xy
            lo, hi = ext + 0.01, self.size[:2] - ext - 0.01
            if np.any(lo > hi):
                continue
            c = self.rng.uniform(lo, hi)
            if against_wall:
                axis = 0 if back[0] else 1
                c[axis] = hi[axis] if back[axis] > 0 else lo[axis]
            if self.fits(c - ext, c + ext, clearance):
                self.footprints.append(np.stack([c - ext, c + ext]))
                return c, yaw
        return None


def make_room(seed: _Seed, *, size: Sequence[float] | None = None, tables: int | None = None,
              boxes: int | None = None, shelves: int | None = None,
              cylinders: int | None = None, partition: bool | None = None) -> Room:
    """Build a procedural indoor room: a box room with tables, boxes, shelves and cylinders.

    Sizes and counts not given are drawn from the seed: the room is 4-8 x 3-6 x 2.5-3 m;
    1-2 tables, 2-5 boxes (sometimes stacked), 0-2 shelves against walls, 1-3 cylinders
    (pillars or bins), a door frame on one wall and sometimes a partial partition wall. Furniture
    yaw is axis-aligned or random; the random layout breaks the room's mirror symmetries.

    :param seed: non-negative int (or tuple of ints).
    :param size: interior extent ``(x, y, z)`` [m], or None to draw it.
    :return: the room in the world frame (floor at z = 0, a corner at the origin).
    """
    rng = _rng(seed, _ROOM)
    if size is None:
        room_size = np.array([rng.uniform(4.0, 8.0), rng.uniform(3.0, 6.0),
                              rng.uniform(2.5, 3.0)])
    else:
        room_size = np.asarray(size, dtype=np.float64)
        if room_size.shape != (3,) or np.any(room_size < 1.5):
            raise InputError(f'room size must be 3 extents of at least 1.5 m, got {size!r}')
    build = _MeshBuilder()
    build.box(room_size / 2, room_size, inward=True)
    layout = _Layout(room_size, rng)
    obstacles: list[np.ndarray] = []
    labels: list[str] = []

    def record(label: str, *parts: np.ndarray) -> None:
        v = np.concatenate(parts)
        obstacles.append(np.stack([v.min(axis=0), v.max(axis=0)]))
        labels.append(label)

    def draw_yaw() -> float:
        return float(rng.uniform(0.0, math.pi)) if rng.random() < 0.4 else 0.0

    # A door frame: jambs and a header protruding from one wall (a breaks-symmetry landmark).
    wall = int(rng.integers(4))
    along_len = room_size[0] if wall in (0, 2) else room_size[1]
    s = float(rng.uniform(0.3, along_len - 1.3))
    depth, jamb = 0.06, 0.08
    parts = []
    for a0, a1, z0, z1 in ((s, s + jamb, 0.0, 2.1), (s + 0.9 + jamb, s + 0.9 + 2 * jamb, 0.0, 2.1),
                           (s, s + 0.9 + 2 * jamb, 2.02, 2.1)):
        if wall in (0, 2):  # see _WALL_NORMALS
            y0 = 0.0 if wall == 0 else room_size[1] - depth
            c = [(a0 + a1) / 2, y0 + depth / 2, (z0 + z1) / 2]
            e = [a1 - a0, depth, z1 - z0]
        else:
            x0 = 0.0 if wall == 3 else room_size[0] - depth
            c = [x0 + depth / 2, (a0 + a1) / 2, (z0 + z1) / 2]
            e = [depth, a1 - a0, z1 - z0]
        parts.append(build.box(c, e))
    record('door', *parts)
    door = np.concatenate(parts)
    layout.footprints.append(np.stack([door.min(axis=0)[:2] - 0.4, door.max(axis=0)[:2] + 0.4]))

    has_partition = bool(rng.random() < 0.4) if partition is None else partition
    if has_partition:
        along_x = room_size[0] >= room_size[1]
        length = float(rng.uniform(0.3, 0.5)) * (room_size[1] if along_x else room_size[0])
        pos = float(rng.uniform(0.35, 0.65)) * (room_size[0] if along_x else room_size[1])
        from_far = bool(rng.random() < 0.5)
        if along_x:
            y = room_size[1] - length / 2 if from_far else length / 2
            c, e = [pos, y, room_size[2] / 2], [0.1, length, room_size[2]]
        else:
            x = room_size[0] - length / 2 if from_far else length / 2
            c, e = [x, pos, room_size[2] / 2], [length, 0.1, room_size[2]]
        v = build.box(c, e)
        layout.footprints.append(np.stack([v.min(axis=0)[:2], v.max(axis=0)[:2]]))
        record('partition', v)

    counts = {
        'shelf': int(rng.integers(0, 3)) if shelves is None else shelves,
        'table': int(rng.integers(1, 3)) if tables is None else tables,
        'box': int(rng.integers(2, 6)) if boxes is None else boxes,
        'cylinder': int(rng.integers(1, 4)) if cylinders is None else cylinders,
    }
    for _ in range(counts['shelf']):
        w, d, h = rng.uniform(0.8, 2.0), rng.uniform(0.3, 0.45), rng.uniform(1.6, 2.2)
        spot = layout.place(np.array([w / 2, d / 2]), 0.0, against_wall=True)
        if spot is None:
            continue
        (cx, cy), yaw = spot
        # In the shelf's own frame the back panel is at +y (against the wall), open at -y.
        R = _rot_z(yaw)

        def panel(local_c, ext):
            return build.box(np.array([cx, cy, 0.0]) + R @ np.asarray(local_c), ext, yaw)

        parts = []
        parts.append(panel([0.0, d / 2 - 0.01, h / 2], [w, 0.02, h]))
        for sx in (-1.0, 1.0):
            parts.append(panel([sx * (w / 2 - 0.01), 0.0, h / 2], [0.02, d, h]))
        levels = int(rng.integers(3, 6))
        for k in range(levels + 1):
            z = 0.05 + k * (h - 0.07) / levels
            parts.append(panel([0.0, 0.0, z], [w, d, 0.02]))
        record('shelf', *parts)
    for _ in range(counts['table']):
        w, d, h = rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.0), rng.uniform(0.72, 0.78)
        spot = layout.place(np.array([w / 2, d / 2]), draw_yaw(),
                            against_wall=bool(rng.random() < 0.4))
        if spot is None:
            continue
        (cx, cy), yaw = spot
        R = _rot_z(yaw)
        parts = [build.box([cx, cy, h - 0.02], [w, d, 0.04], yaw)]
        for sx in (-1.0, 1.0):
            for sy in (-1.0, 1.0):
                leg = R @ np.array([sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), 0.0])
                parts.append(build.box([cx + leg[0], cy + leg[1], (h - 0.04) / 2],
                                       [0.05, 0.05, h - 0.04], yaw))
        record('table', *parts)
    for _ in range(counts['box']):
        w, d, h = rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.2)
        spot = layout.place(np.array([w / 2, d / 2]), draw_yaw(), clearance=0.25,
                            against_wall=bool(rng.random() < 0.5))
        if spot is None:
            continue
        (cx, cy), yaw = spot
        parts = [build.box([cx, cy, h / 2], [w, d, h], yaw)]
        if rng.random() < 0.3:
            w2, d2 = w * rng.uniform(0.5, 0.9), d * rng.uniform(0.5, 0.9)
            h2 = rng.uniform(0.2, 0.5)
            yaw2 = yaw + float(rng.uniform(-0.5, 0.5))
            parts.append(build.box([cx, cy, h + h2 / 2], [w2, d2, h2], yaw2))
        record('box', *parts)
    for _ in range(counts['cylinder']):
        r = float(rng.uniform(0.1, 0.3))
        spot = layout.place(np.array([r, r]), 0.0, clearance=0.3)
        if spot is None:
            continue
        (cx, cy), _ = spot
        top = room_size[2] if rng.random() < 0.35 else float(rng.uniform(0.4, 1.2))
        record('cylinder', build.cylinder((cx, cy), r, 0.0, top))
    return Room(vertices=_frozen(np.concatenate(build.vertices)),
                triangles=_frozen(np.concatenate(build.triangles).astype(np.int32)),
                size=_frozen(room_size), obstacles=_frozen(np.array(obstacles).reshape(-1, 2, 3)),
                labels=tuple(labels), seed=seed)


# --------------------------------------------------------------------------------------------
# LiDAR


@dataclass(frozen=True, eq=False, repr=False)
class LidarMap:
    """A multi-beam LiDAR map: several spinning scans merged in the world frame.

    :ivar points: (M, 3) float32 map points [m], world frame.
    :ivar ring: (M,) int16 beam index of each point (0 = lowest elevation).
    :ivar scan_index: (M,) int16 index of the scan each point came from.
    :ivar scan_poses: (S, 4, 4) float64 ``T_world_lidar`` of each scan.
    :ivar elevations_deg: (B,) float64 beam elevations [deg] in the LiDAR frame.
    """

    points: np.ndarray
    ring: np.ndarray
    scan_index: np.ndarray
    scan_poses: np.ndarray
    elevations_deg: np.ndarray

    @property
    def scan_positions(self) -> np.ndarray:
        """(S, 3) float64 scan origins [m], world frame."""
        return self.scan_poses[:, :3, 3]

    def __repr__(self) -> str:
        return (f'LidarMap(points={self.points.shape[0]}, beams={self.elevations_deg.size}, '
                f'scans={self.scan_poses.shape[0]})')


def _spread_positions(room: Room, rng: np.random.Generator, count: int, *,
                      height: tuple[float, float], margin: float) -> np.ndarray:
    """Free positions spread over the room (greedy farthest point among random candidates)."""
    cand = room.sample_free_positions(rng, max(8 * count, 32), height=height, margin=margin)
    chosen = [0]
    dist = np.linalg.norm(cand[:, :2] - cand[0, :2], axis=1)
    while len(chosen) < count:
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(cand[:, :2] - cand[nxt, :2], axis=1))
    return cand[chosen]


def simulate_lidar_map(room: Room, seed: _Seed, *, beams: int = 16, scan_positions: int = 3,
                       positions: np.ndarray | None = None,
                       vertical_fov_deg: tuple[float, float] = (-15.0, 15.0),
                       horizontal_resolution_deg: float = 0.2, range_noise: float = 0.015,
                       min_range: float = 0.5, max_range: float = 100.0,
                       sensor_height: tuple[float, float] = (0.6, 1.6),
                       max_tilt_deg: float = 0.0, dropout: float = 0.02) -> LidarMap:
    """Simulate a spinning multi-beam LiDAR (VLP-16 by default) scanning the room.

    Each scan casts ``beams`` rings at evenly spaced elevations over ``vertical_fov_deg`` and
    ``360 / horizontal_resolution_deg`` azimuths (random start phase). Ranges get Gaussian noise
    along the beam; returns outside ``[min_range, max_range]`` and a random ``dropout`` share
    (more at grazing incidence) are lost. The scans are merged with their exact poses.

    :param room: the scene.
    :param seed: non-negative int (or tuple of ints).
    :param beams: number of beams (rings).
    :param scan_positions: number of scans; positions are drawn spread over the free floor.
    :param positions: (S, 3) explicit scan origins [m] instead of drawn ones.
    :param vertical_fov_deg: lowest and highest beam elevation [deg].
    :param horizontal_resolution_deg: azimuth step [deg]; 0.2 is a VLP-16 at 10 Hz.
    :param range_noise: range noise sigma [m].
    :param min_range: closest valid return [m].
    :param max_range: farthest valid return [m].
    :param sensor_height: height range of drawn scan origins [m].
    :param max_tilt_deg: each scan is tilted about a random horizontal axis by up to this [deg].
    :param dropout: probability of a lost return at normal incidence.
    :return: the merged map.
    """
    if beams < 1 or scan_positions < 1 or horizontal_resolution_deg <= 0:
        raise InputError(f'need beams >= 1, scan_positions >= 1, horizontal_resolution_deg > 0; '
                         f'got {beams}, {scan_positions}, {horizontal_resolution_deg}')
    rng = _rng(seed, _LIDAR)
    if positions is None:
        origins = _spread_positions(room, rng, scan_positions, height=sensor_height, margin=0.4)
    else:
        origins = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    elevations = np.linspace(vertical_fov_deg[0], vertical_fov_deg[1], beams)
    azimuths = np.arange(0.0, 360.0, horizontal_resolution_deg)
    el, az = np.meshgrid(np.radians(elevations), np.radians(azimuths), indexing='ij')
    local = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    ring_ids = np.broadcast_to(np.arange(beams)[:, None], el.shape).reshape(-1)
    points, rings, scans, poses = [], [], [], []
    for s, origin in enumerate(origins):
        R = _rot_z(float(rng.uniform(-math.pi, math.pi)))
        if max_tilt_deg > 0:
            axis_angle = float(rng.uniform(0.0, 2.0 * math.pi))
            axis = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
            R = _rot_axis(axis, math.radians(float(rng.uniform(0.0, max_tilt_deg)))) @ R
        dirs = local.reshape(-1, 3) @ R.T
        t, normals = room.cast_rays(origin, dirs)
        cos_inc = np.abs(np.sum(normals * dirs, axis=1))
        r = t + rng.normal(0.0, range_noise, size=t.shape)
        p_drop = dropout + (1.0 - dropout) * np.clip((0.2 - cos_inc) / 0.2, 0.0, 1.0) ** 2
        keep = (np.isfinite(t) & (r >= min_range) & (r <= max_range)
                & (rng.random(t.shape) >= p_drop))
        points.append(origin + dirs[keep] * r[keep, None])
        rings.append(ring_ids[keep])
        scans.append(np.full(int(keep.sum()), s))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, origin
        poses.append(T)
    return LidarMap(points=_frozen(np.concatenate(points).astype(np.float32)),
                    ring=_frozen(np.concatenate(rings).astype(np.int16)),
                    scan_index=_frozen(np.concatenate(scans).astype(np.int16)),
                    scan_poses=_frozen(np.array(poses)), elevations_deg=_frozen(elevations))


# --------------------------------------------------------------------------------------------
# SfM-like reconstruction


@dataclass(frozen=True, eq=False, repr=False)
class SfmMap:
    """An SfM-like reconstruction of the room: uneven density, centimetre noise, holes.

    :ivar points: (K, 3) float32 points [m], world frame.
    :ivar camera_positions: (V, 3) float64 positions of the virtual cameras [m], world frame.
    """

    points: np.ndarray
    camera_positions: np.ndarray

    def __repr__(self) -> str:
        return f'SfmMap(points={self.points.shape[0]}, cameras={self.camera_positions.shape[0]})'


def simulate_sfm_like(room: Room, seed: _Seed, *, views: int = 8, rays_per_view: int = 20000,
                      noise: tuple[float, float] = (0.01, 0.03), holes: int = 6,
                      hole_radius: tuple[float, float] = (0.15, 0.5),
                      texture_scale: float = 0.6, min_keep: float = 0.05) -> SfmMap:
    """Simulate a multi-view-stereo / SfM point cloud of the room.

    Virtual cameras at free positions see the room in random directions; each surface point is
    kept with a probability given by a smooth random "texture" field (textureless regions
    reconstruct sparsely, down to ``min_keep``), jittered with isotropic noise between
    ``noise[0]`` (textured) and ``noise[1]`` (textureless) sigma, and ``holes`` spherical
    regions around surface points are removed.

    :param room: the scene.
    :param seed: non-negative int (or tuple of ints).
    :param views: number of virtual camera positions.
    :param rays_per_view: rays cast from each position, uniform over the sphere.
    :param noise: point noise sigma range [m].
    :param holes: number of holes.
    :param hole_radius: radius range of the holes [m].
    :param texture_scale: spatial scale of the texture field [m].
    :param min_keep: keep probability in the least textured regions.
    :return: the reconstruction.
    """
    rng = _rng(seed, _SFM)
    origins = _spread_positions(room, rng, views, height=(0.8, 1.8), margin=0.4)
    dirs = rng.normal(size=(views, rays_per_view, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    t, _ = room.cast_rays(origins[:, None, :], dirs)
    hit = np.isfinite(t)
    pts = (origins[:, None, :] + dirs * t[..., None])[hit]
    freq = rng.normal(0.0, 1.0 / texture_scale, size=(12, 3))
    phase = rng.uniform(0.0, 2.0 * math.pi, size=12)
    texture = np.cos(pts @ freq.T + phase).sum(axis=1) / math.sqrt(6.0)  # about N(0, 1)
    texture01 = 1.0 / (1.0 + np.exp(-2.0 * texture))
    keep = rng.random(pts.shape[0]) < min_keep + (1.0 - min_keep) * texture01
    if holes > 0 and pts.shape[0]:
        centres = pts[rng.integers(0, pts.shape[0], size=holes)]
        radii = rng.uniform(hole_radius[0], hole_radius[1], size=holes)
        near = cKDTree(centres).query(pts, k=1)
        keep &= near[0] > radii[near[1]]
    sigma = noise[0] + (noise[1] - noise[0]) * (1.0 - texture01[keep])
    out = pts[keep] + rng.normal(size=(int(keep.sum()), 3)) * sigma[:, None]
    return SfmMap(points=_frozen(out.astype(np.float32)), camera_positions=_frozen(origins))


# --------------------------------------------------------------------------------------------
# Depth camera


def depth_noise_sigma(z: np.ndarray) -> np.ndarray:
    """Axial noise sigma of a Kinect-like depth camera: ``0.0012 + 0.0019 (z - 0.4)^2`` [m]."""
    return 0.0012 + 0.0019 * (np.asarray(z) - 0.4) ** 2


def intrinsics_matrix(width: int, height: int, fx: float, fy: float | None = None,
                      cx: float | None = None, cy: float | None = None) -> np.ndarray:
    """(3, 3) float64 pinhole matrix; the principal point defaults to the image centre [px]."""
    fy = fx if fy is None else fy
    cx = (width - 1) / 2.0 if cx is None else cx
    cy = (height - 1) / 2.0 if cy is None else cy
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False, repr=False)
class DepthFrame:
    """One simulated depth image, as an organised cloud in the camera (optical) frame.

    :ivar organized: (H, W, 3) float32 points [m], camera frame; NaN where there is no depth.
    :ivar points: (N, 3) float32 finite points of ``organized`` in row-major order.
    :ivar depth: (H, W) float32 measured depth z [m]; NaN where missing.
    :ivar flying: (H, W) bool pixels turned into flying pixels (depth between two surfaces).
    :ivar K: (3, 3) float64 intrinsics [px].
    :ivar T_world_camera: (4, 4) float64 camera pose; maps camera points into the world.
    """

    organized: np.ndarray
    points: np.ndarray
    depth: np.ndarray
    flying: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool pixels with a depth."""
        return np.isfinite(self.depth)

    def __repr__(self) -> str:
        h, w = self.depth.shape
        return (f'DepthFrame({w}x{h}, valid={self.points.shape[0]}, '
                f'flying={int(self.flying.sum())})')


def _edge_neighbour_depth(z: np.ndarray) -> np.ndarray:
    """Per pixel, the 8-neighbour depth that differs most from the pixel's own (NaN-safe)."""
    h, w = z.shape
    pad = np.pad(z, 1, constant_values=np.nan)
    best = np.full_like(z, np.nan)
    best_gap = np.zeros_like(z)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            nb = pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
            gap = np.abs(nb - z)
            better = np.isfinite(gap) & (gap > best_gap)
            best = np.where(better, nb, best)
            best_gap = np.where(better, gap, best_gap)
    return best


def simulate_depth_camera(room: Room, T_world_camera: np.ndarray, seed: _Seed, *,
                          width: int = 640, height: int = 480, fx: float = 525.0,
                          fy: float | None = None, cx: float | None = None,
                          cy: float | None = None, min_depth: float = 0.4,
                          max_depth: float = 4.5, noise_scale: float = 1.0,
                          quantization: str = 'disparity', baseline: float = 0.075,
                          disparity_step: float = 0.125, dropout: float = 0.01,
                          holes: float = 2.0, flying_pixel_prob: float = 0.5,
                          edge_dropout: float = 0.3, edge_threshold: float = 0.05,
                          grazing_deg: tuple[float, float] = (70.0, 88.0)) -> DepthFrame:
    """Simulate a Kinect-like pinhole depth camera.

    Steps: cast one ray per pixel (the ray through pixel ``(u, v)`` is
    ``((u - cx) / fx, (v - cy) / fy, 1)``, so the hit parameter is the depth z); mark depth
    edges (an 8-neighbour jump above ``edge_threshold + 0.02 z``) and turn a share of edge
    pixels into flying pixels (depth blended between the two surfaces) or drop them; add
    Gaussian noise of sigma :func:`depth_noise_sigma` x ``noise_scale``; quantise (``disparity``:
    ``fx * baseline / z`` rounded to ``disparity_step`` px like a Kinect v1, ``millimetre``, or
    ``none``); drop random pixels, pixels at grazing incidence (probability rising linearly over
    ``grazing_deg``) and ``Poisson(holes)`` elliptic blobs; drop depth outside
    ``[min_depth, max_depth]``.

    :param room: the scene.
    :param T_world_camera: (4, 4) camera pose, optical frame (x right, y down, z forward).
    :param seed: non-negative int (or tuple of ints) of the noise.
    :param width: image width [px].
    :param height: image height [px].
    :param fx: focal length [px]; ``fy`` defaults to it, ``cx, cy`` to the image centre.
    :param min_depth: nearest valid depth [m].
    :param max_depth: farthest valid depth [m].
    :param noise_scale: multiplies the noise sigma (0 = no Gaussian noise; ``quantization``
        and the missing and flying pixels still apply).
    :param quantization: ``disparity``, ``millimetre`` or ``none``.
    :param baseline: projector-camera baseline of the disparity quantisation [m].
    :param disparity_step: disparity quantum [px].
    :param dropout: probability of a missing pixel anywhere.
    :param holes: mean number of elliptic missing blobs (4-40 px semi-axes).
    :param flying_pixel_prob: share of depth-edge pixels that become flying pixels.
    :param edge_dropout: share of the other depth-edge pixels that are dropped.
    :param edge_threshold: depth jump that makes an edge, plus 2 % of the depth [m].
    :param grazing_deg: incidence angles [deg] over which the drop probability rises 0 -> 1.
    :return: the frame in the camera frame.
    """
    T = np.asarray(T_world_camera, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError(f'T_world_camera must be 4 x 4, got shape {T.shape}')
    if quantization not in ('disparity', 'millimetre', 'none'):
        raise InputError(f'quantization must be disparity, millimetre or none, got '
                         f'{quantization!r}')
    rng = _rng(seed, _CAMERA)
    K = intrinsics_matrix(width, height, fx, fy, cx, cy)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)],
                        axis=-1)
    rays_world = rays_cam @ T[:3, :3].T
    z0, normals = room.cast_rays(T[:3, 3], rays_world)
    z0 = np.where(np.isfinite(z0), z0, np.nan)
    z = z0.copy()

    other = _edge_neighbour_depth(z0)
    edge = np.abs(other - z0) > edge_threshold + 0.02 * z0
    draw = rng.random(z.shape)
    flying = edge & (draw < flying_pixel_prob)
    blend = rng.uniform(0.15, 0.85, size=z.shape)
    z = np.where(flying, z0 + blend * (other - z0), z)
    drop = edge & ~flying & (draw < flying_pixel_prob + (1 - flying_pixel_prob) * edge_dropout)

    z = z + rng.normal(size=z.shape) * (noise_scale * depth_noise_sigma(z))
    if quantization == 'disparity':
        step = disparity_step
        disparity = np.round(K[0, 0] * baseline / np.maximum(z, 1e-6) / step) * step
        z = K[0, 0] * baseline / np.maximum(disparity, step)
    elif quantization == 'millimetre':
        z = np.round(z * 1000.0) / 1000.0

    cos_inc = np.abs(np.sum(normals * rays_world, axis=-1)) / np.linalg.norm(rays_world, axis=-1)
    angle = np.degrees(np.arccos(np.clip(cos_inc, 0.0, 1.0)))
    p_grazing = np.clip((angle - grazing_deg[0]) / (grazing_deg[1] - grazing_deg[0]), 0.0, 1.0)
    drop |= rng.random(z.shape) < np.maximum(dropout, p_grazing)
    for _ in range(int(rng.poisson(holes))):
        cu, cv = rng.uniform(0, width), rng.uniform(0, height)
        a, b = rng.uniform(4.0, 40.0, size=2)
        phi = rng.uniform(0.0, math.pi)
        du, dv = u - cu, v - cv
        ru = du * math.cos(phi) + dv * math.sin(phi)
        rv = -du * math.sin(phi) + dv * math.cos(phi)
        drop |= (ru / a) ** 2 + (rv / b) ** 2 <= 1.0
    drop |= ~np.isfinite(z) | (z < min_depth) | (z > max_depth)
    z = np.where(drop, np.nan, z)
    flying &= ~drop

    organized = (rays_cam * z[..., None]).astype(np.float32)
    points = organized[np.isfinite(z)]
    return DepthFrame(organized=_frozen(organized), points=_frozen(points),
                      depth=_frozen(z.astype(np.float32)), flying=_frozen(flying),
                      K=_frozen(K), T_world_camera=_frozen(T.copy()))


def camera_pose(position: Sequence[float], yaw: float, pitch: float,
                roll: float = 0.0) -> np.ndarray:
    """``T_world_camera`` of an optical-frame camera at ``position`` looking along yaw/pitch.

    :param position: (3,) camera centre [m], world frame (z up).
    :param yaw: heading of the optical axis about world z [rad], 0 = +x.
    :param pitch: downward tilt of the optical axis [rad] (positive looks down).
    :param roll: rotation about the optical axis [rad].
    :return: (4, 4) float64 pose.
    """
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw),
                        -math.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward], axis=1)
    if roll:
        R = _rot_axis(forward, roll) @ R
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, position
    return T


def sample_camera_pose(room: Room, rng: np.random.Generator, *,
                       height: tuple[float, float] = (0.5, 2.0),
                       pitch_deg: tuple[float, float] = (-10.0, 45.0), max_roll_deg: float = 5.0,
                       margin: float = 0.3) -> np.ndarray:
    """Draw a camera pose at a free position, random heading, some pitch and roll.

    :return: (4, 4) float64 ``T_world_camera``.
    """
    position = room.sample_free_positions(rng, 1, height=height, margin=margin)[0]
    yaw = float(rng.uniform(-math.pi, math.pi))
    pitch = math.radians(float(rng.uniform(*pitch_deg)))
    roll = math.radians(float(rng.uniform(-max_roll_deg, max_roll_deg)))
    return camera_pose(position, yaw, pitch, roll)


# --------------------------------------------------------------------------------------------
# Pairs


def view_metrics(points_world: np.ndarray, target: np.ndarray | cKDTree) -> tuple[float, float]:
    """Overlap and conditioning of a view against a map: the benchmark protocol's two measures,
    taken on the view's voxels where the protocol words the overlap on its points (pixels,
    most of which lie on the nearest surface; the README says what the pixel share would
    change).

    The view is voxelised at :data:`METRIC_VOXEL_SIZE`. Overlap is the share of its voxels
    within :data:`OVERLAP_DISTANCE` of the map; the eigenvalue is the smallest eigenvalue of
    ``mean(n n^T)`` over Open3D radius normals (radius :data:`METRIC_NORMAL_RADIUS`), which is
    near 0 when the view only constrains some directions (a single wall, a wall and a floor).

    :param points_world: (N, 3) view points [m] in the map frame (ground truth applied).
    :param target: (M, 3) map points [m], or a KD-tree of them.
    :return: ``(overlap, min_normal_eigenvalue)``; both 0 for an empty view.
    """
    o3d = _o3d()
    view = voxel_downsample(points_world, METRIC_VOXEL_SIZE)
    if view.shape[0] < 3:
        return 0.0, 0.0
    tree = target if isinstance(target, cKDTree) else cKDTree(np.asarray(target))
    dist, _ = tree.query(view, k=1, distance_upper_bound=OVERLAP_DISTANCE, workers=-1)
    overlap = float(np.mean(np.isfinite(dist)))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(view.astype(np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=METRIC_NORMAL_RADIUS, max_nn=30))
    n = np.asarray(cloud.normals)
    eig = float(np.linalg.eigvalsh(n.T @ n / n.shape[0])[0])
    return overlap, max(eig, 0.0)


@dataclass(frozen=True, eq=False, repr=False)
class SyntheticPair:
    """A depth-camera view (source) and a map of the same room (target) with ground truth.

    :ivar source: (N, 3) float32 camera points [m], camera (optical) frame; the finite pixels of
        ``source_organized``, voxel-downsampled when the pair was made with a voxel size.
    :ivar target: (M, 3) float32 map points [m], map (world) frame.
    :ivar T_target_source: (4, 4) float64 ground truth: maps camera points into the map (the
        camera pose in the map).
    :ivar source_organized: (H, W, 3) float32 full frame [m], camera frame, NaN for no depth.
    :ivar overlap: share of the view (voxelised at 0.05 m) within 0.1 m of the map.
    :ivar min_normal_eigenvalue: smallest eigenvalue of ``mean(n n^T)`` over the view's
        normals (0 = degenerate, 1/3 = isotropic).
    :ivar K: (3, 3) float64 camera intrinsics [px].
    :ivar target_sensor: ``lidar`` or ``sfm``.
    :ivar sensor_positions: (S, 3) float64 LiDAR scan origins or SfM camera positions [m],
        map frame.
    :ivar seed: the seed of the room and map.
    :ivar view: index of the camera view drawn for this seed.
    :ivar room: the scene, for ground-truth checks.
    """

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    source_organized: np.ndarray
    overlap: float
    min_normal_eigenvalue: float
    K: np.ndarray
    target_sensor: str
    sensor_positions: np.ndarray
    seed: _Seed
    view: int
    room: Room = field(repr=False)

    @property
    def well_posed(self) -> bool:
        """Whether the pair passes the protocol: overlap >= 0.6 and eigenvalue >= 0.03."""
        return (self.overlap >= WELL_POSED_MIN_OVERLAP
                and self.min_normal_eigenvalue >= WELL_POSED_MIN_EIGENVALUE)

    def room_fit(self, T_target_source: np.ndarray, *, stride: int = 1) -> tuple[float, float]:
        """How well the view fits the room's true surfaces when placed with a pose.

        The ground-truth counterpart of a registrar's score: the room's mesh, not the map
        sampled from it. At the truth the view lies on the surfaces (up to its noise) and sees
        through none. A wrong pose that scores as well as the truth against the map but fits the
        room worse lost on what the map covers; one that fits the room as well (a view of a bare
        corner put into another corner) cannot be told from the truth by any map of this room.

        :param T_target_source: (4, 4) pose of the camera in the map (room) frame.
        :param stride: use every ``stride``-th source point.
        :returns: ``(on_surface, see_through)``: the share of the points within
            :data:`ROOM_FIT_DISTANCE` of a surface, and the share whose ray from the camera
            meets a surface more than :data:`ROOM_FIT_MARGIN` before the point.
        :raises InputError: on a malformed pose or stride.
        """
        T = np.asarray(T_target_source, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise InputError(f'T_target_source must be a finite (4, 4) matrix, got shape '
                             f'{T.shape}')
        if isinstance(stride, bool) or int(stride) != stride or stride < 1:
            raise InputError(f'stride must be a whole number >= 1, got {stride!r}')
        points = np.asarray(self.source, dtype=np.float64)[::int(stride)]
        if len(points) == 0:
            return 0.0, 0.0
        world = points @ T[:3, :3].T + T[:3, 3]
        on_surface = float(np.mean(self.room.distance(world) < ROOM_FIT_DISTANCE))
        rays = world - T[:3, 3]
        length = np.linalg.norm(rays, axis=1)
        seen = length > 1e-9
        hit, _ = self.room.cast_rays(np.broadcast_to(T[:3, 3], rays[seen].shape),
                                     rays[seen] / length[seen, None])
        see_through = float(np.count_nonzero(hit < length[seen] - ROOM_FIT_MARGIN)
                            / len(points))
        return on_surface, see_through

    @property
    def difficulty(self) -> str:
        """Difficulty bin: ``well_posed``, ``degenerate`` (eigenvalue too small, checked first)
        or ``low_overlap``."""
        if self.min_normal_eigenvalue < WELL_POSED_MIN_EIGENVALUE:
            return 'degenerate'
        if self.overlap < WELL_POSED_MIN_OVERLAP:
            return 'low_overlap'
        return 'well_posed'

    def __repr__(self) -> str:
        return (f'SyntheticPair(seed={self.seed!r}, view={self.view}, '
                f'target_sensor={self.target_sensor!r}, source={self.source.shape[0]}, '
                f'target={self.target.shape[0]}, overlap={self.overlap:.2f}, '
                f'min_normal_eigenvalue={self.min_normal_eigenvalue:.3f}, '
                f'difficulty={self.difficulty})')


@dataclass(frozen=True)
class _Scene:
    room: Room
    target_sensor: str
    target: np.ndarray
    sensor_positions: np.ndarray
    tree: cKDTree


def _seed_list(seed: _Seed) -> list[int]:
    return [int(seed)] if isinstance(seed, (int, np.integer)) else [int(s) for s in seed]


def _make_scene(seed: _Seed, target_sensor: str, *, beams: int, scan_positions: int,
                horizontal_resolution_deg: float, room: Room | None) -> _Scene:
    room = make_room(seed) if room is None else room
    if target_sensor == 'lidar':
        lidar = simulate_lidar_map(room, seed, beams=beams, scan_positions=scan_positions,
                                   horizontal_resolution_deg=horizontal_resolution_deg)
        target, positions = lidar.points, lidar.scan_positions
    elif target_sensor == 'sfm':
        sfm = simulate_sfm_like(room, seed)
        target, positions = sfm.points, sfm.camera_positions
    else:
        raise InputError(f'target_sensor must be lidar or sfm, got {target_sensor!r}')
    return _Scene(room=room, target_sensor=target_sensor, target=target,
                  sensor_positions=positions, tree=cKDTree(target))


def _make_view(scene: _Scene, seed: _Seed, view: int, *, width: int, height: int, fx: float,
               camera_noise_scale: float, source_voxel_size: float | None) -> SyntheticPair:
    rng = _rng(seed, _VIEW, view)
    for attempt in range(_MAX_POSE_DRAWS):
        T = sample_camera_pose(scene.room, rng)
        frame = simulate_depth_camera(scene.room, T, _seed_list(seed) + [view], width=width,
                                      height=height, fx=fx, noise_scale=camera_noise_scale)
        if frame.points.shape[0] >= _MIN_VALID_FRACTION * width * height:
            break
        _LOG.debug('seed %r view %d: pose %d sees too little, redrawing', seed, view, attempt)
    else:
        _LOG.warning('seed %r view %d: no pose of %d drawn sees %.0f %% valid pixels; the last '
                     'one is used', seed, view, _MAX_POSE_DRAWS, 100 * _MIN_VALID_FRACTION)
    R, t = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
    overlap, eig = view_metrics(frame.points @ R.T + t, scene.tree)
    source = frame.points
    if source_voxel_size:
        source = _frozen(voxel_downsample(source, source_voxel_size))
    return SyntheticPair(source=source, target=scene.target, T_target_source=frame.T_world_camera,
                         source_organized=frame.organized, overlap=overlap,
                         min_normal_eigenvalue=eig, K=frame.K, target_sensor=scene.target_sensor,
                         sensor_positions=scene.sensor_positions, seed=seed, view=view,
                         room=scene.room)


def make_cross_source_pair(seed: _Seed, *, view: int = 0, target_sensor: str = 'lidar',
                           beams: int = 16, scan_positions: int = 3,
                           horizontal_resolution_deg: float = 0.2, width: int = 640,
                           height: int = 480, fx: float = 525.0,
                           camera_noise_scale: float = 1.0,
                           source_voxel_size: float | None = None,
                           room: Room | None = None) -> SyntheticPair:
    """Make one cross-source pair: a depth-camera view against a map of the same room.

    The room (:func:`make_room`) and the map (:func:`simulate_lidar_map` or
    :func:`simulate_sfm_like`) come from ``seed``; the camera pose (:func:`sample_camera_pose`:
    a free position at 0.5-2 m height, random heading, pitch -10..45 deg, roll up to 5 deg) and
    the depth noise come from ``(seed, view)``. A pose that sees less than 20 % valid pixels is
    redrawn, up to 20 draws (then the last is kept, with a warning). Views are not filtered:
    about a third see only a wall or a wall and the floor; see
    :attr:`SyntheticPair.well_posed` and :func:`make_well_posed_pair`.

    :param seed: non-negative int (or tuple of ints) of the room and map.
    :param view: index of the camera view within the room.
    :param target_sensor: ``lidar`` (spinning multi-beam map) or ``sfm`` (SfM-like cloud).
    :param beams: LiDAR beams.
    :param scan_positions: LiDAR scans merged into the map.
    :param horizontal_resolution_deg: LiDAR azimuth step [deg].
    :param width: image width [px].
    :param height: image height [px].
    :param fx: focal length [px] (fy = fx, principal point at the centre).
    :param camera_noise_scale: multiplies the depth noise sigma.
    :param source_voxel_size: voxel size [m] to downsample ``source``; None keeps every pixel.
    :param room: a room to use instead of ``make_room(seed)``.
    :return: the pair with ground truth and difficulty metadata.
    """
    scene = _make_scene(seed, target_sensor, beams=beams, scan_positions=scan_positions,
                        horizontal_resolution_deg=horizontal_resolution_deg, room=room)
    return _make_view(scene, seed, view, width=width, height=height, fx=fx,
                      camera_noise_scale=camera_noise_scale, source_voxel_size=source_voxel_size)


def make_well_posed_pair(seed: _Seed, *, max_views: int = 50, target_sensor: str = 'lidar',
                         beams: int = 16, scan_positions: int = 3,
                         horizontal_resolution_deg: float = 0.2, width: int = 640,
                         height: int = 480, fx: float = 525.0, camera_noise_scale: float = 1.0,
                         source_voxel_size: float | None = None,
                         room: Room | None = None) -> SyntheticPair:
    """Draw views ``0, 1, 2, ...`` of the room of ``seed`` until one is well-posed.

    Same options as :func:`make_cross_source_pair`; the room and the map are built once.

    :param max_views: views to try before giving up.
    :return: the first well-posed pair (its ``view`` says which).
    :raises CrossPCRError: no well-posed view among the first ``max_views``.
    """
    scene = _make_scene(seed, target_sensor, beams=beams, scan_positions=scan_positions,
                        horizontal_resolution_deg=horizontal_resolution_deg, room=room)
    for view in range(max_views):
        pair = _make_view(scene, seed, view, width=width, height=height, fx=fx,
                          camera_noise_scale=camera_noise_scale,
                          source_voxel_size=source_voxel_size)
        if pair.well_posed:
            return pair
    raise CrossPCRError(f'seed {seed!r}: no well-posed view among the first {max_views}')


# --------------------------------------------------------------------------------------------
# A camera-LiDAR rig, for extrinsic calibration


def draw_rig_extrinsic(seed: _Seed) -> np.ndarray:
    """A plausible ``T_lidar_camera`` of a depth camera mounted next to a spinning LiDAR.

    The camera (optical frame) sits 0.05-0.25 m ahead of the LiDAR (frame x forward, z up),
    up to 0.1 m to the side and 0.05-0.2 m below, looking ahead with a yaw within +-30 deg, a
    downward pitch of 0-25 deg and a roll within +-5 deg; all drawn from ``seed``.

    :returns: (4, 4) float64, ``p_lidar = T @ p_camera``.
    """
    rng = _rng(seed, _RIG)
    offset = [rng.uniform(0.05, 0.25), rng.uniform(-0.1, 0.1), -rng.uniform(0.05, 0.2)]
    return camera_pose(offset, yaw=math.radians(rng.uniform(-30.0, 30.0)),
                       pitch=math.radians(rng.uniform(0.0, 25.0)),
                       roll=math.radians(rng.uniform(-5.0, 5.0)))


@dataclass(frozen=True, eq=False, repr=False)
class RigRecording:
    """One place of a camera-LiDAR rig: the camera frame and the LiDAR scan taken together.

    :ivar source: (N, 3) float32 camera points [m], camera (optical) frame.
    :ivar target: (M, 3) float32 points of one LiDAR scan [m], LiDAR frame.
    :ivar T_target_source: (4, 4) float64 the rig's extrinsic ``T_lidar_camera`` (the same for
        every recording of a rig).
    :ivar T_world_target: (4, 4) float64 pose of the LiDAR in the room.
    :ivar overlap: share of the view (voxelised at 0.05 m) within 0.1 m of the scan.
    :ivar min_normal_eigenvalue: as :attr:`SyntheticPair.min_normal_eigenvalue`.
    :ivar seed: the seed of the room and the rig.
    :ivar index: the place within the room.
    """

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    T_world_target: np.ndarray
    overlap: float
    min_normal_eigenvalue: float
    seed: _Seed
    index: int

    @property
    def well_posed(self) -> bool:
        """The protocol of :attr:`SyntheticPair.well_posed`, against the scan."""
        return (self.overlap >= WELL_POSED_MIN_OVERLAP
                and self.min_normal_eigenvalue >= WELL_POSED_MIN_EIGENVALUE)

    def __repr__(self) -> str:
        return (f'RigRecording(seed={self.seed!r}, index={self.index}, '
                f'source={self.source.shape[0]}, target={self.target.shape[0]}, '
                f'overlap={self.overlap:.2f}, '
                f'min_normal_eigenvalue={self.min_normal_eigenvalue:.3f})')


def make_rig_recordings(seed: _Seed, count: int = 8, *,
                        T_lidar_camera: np.ndarray | None = None, beams: int = 16,
                        horizontal_resolution_deg: float = 0.2,
                        height: tuple[float, float] = (0.8, 1.5), width: int = 640,
                        image_height: int = 480, fx: float = 525.0,
                        room: Room | None = None) -> list[RigRecording]:
    """Carry a camera-LiDAR rig to ``count`` places in the room of ``seed`` and record each.

    At each place the rig stands level at a free position (``height`` above the floor) with a
    random heading; the LiDAR takes one scan (:func:`simulate_lidar_map` with that single
    origin), and the camera, at ``T_world_lidar @ T_lidar_camera``, one frame
    (:func:`simulate_depth_camera`). A place whose frame has under 20 % valid pixels is drawn
    again. Recordings are not filtered by overlap or degeneracy (see
    :attr:`RigRecording.well_posed`): a rig facing a bare wall is part of a calibration run.

    :param seed: non-negative int (or tuple of ints): room, places, noise and, unless given,
        the extrinsic (:func:`draw_rig_extrinsic`).
    :param count: places.
    :param T_lidar_camera: (4, 4) extrinsic; None = drawn from ``seed``.
    :param beams: LiDAR beams.
    :param horizontal_resolution_deg: LiDAR azimuth step [deg].
    :param height: range of the LiDAR's height above the floor [m].
    :param width: image width [px].
    :param image_height: image height [px].
    :param fx: focal length [px].
    :param room: a room instead of ``make_room(seed)``.
    :returns: ``count`` recordings sharing one ``T_target_source``.
    :raises InputError: ``count`` below 1 or a malformed extrinsic.
    """
    if isinstance(count, bool) or int(count) != count or count < 1:
        raise InputError(f'count must be a whole number >= 1, got {count!r}')
    room = make_room(seed) if room is None else room
    if T_lidar_camera is None:
        T_lc = draw_rig_extrinsic(seed)
    else:
        T_lc = np.asarray(T_lidar_camera, dtype=np.float64)
        if T_lc.shape != (4, 4) or not np.isfinite(T_lc).all():
            raise InputError(f'T_lidar_camera must be a finite (4, 4) matrix, got shape '
                             f'{T_lc.shape}')
    T_lc = _frozen(T_lc.copy())
    rng = _rng(seed, _RIG, 1)
    out = []
    for index in range(int(count)):
        for attempt in range(_MAX_POSE_DRAWS):
            origin = room.sample_free_positions(rng, 1, height=height, margin=0.6)
            scan = simulate_lidar_map(room, _seed_list(seed) + [_RIG, index, attempt],
                                      beams=beams, positions=origin,
                                      horizontal_resolution_deg=horizontal_resolution_deg)
            T_wl = scan.scan_poses[0]
            frame = simulate_depth_camera(room, T_wl @ T_lc,
                                          _seed_list(seed) + [_RIG, index, attempt],
                                          width=width, height=image_height, fx=fx)
            if frame.points.shape[0] >= _MIN_VALID_FRACTION * width * image_height:
                break
        else:
            _LOG.warning('seed %r recording %d: no place of %d drawn sees %.0f %% valid pixels; '
                         'the last one is used', seed, index, _MAX_POSE_DRAWS,
                         100 * _MIN_VALID_FRACTION)
        target = _frozen(((scan.points - T_wl[:3, 3]) @ T_wl[:3, :3]).astype(np.float32))
        in_lidar = frame.points @ T_lc[:3, :3].T.astype(np.float32) + T_lc[:3, 3]
        overlap, eig = view_metrics(in_lidar, cKDTree(target))
        out.append(RigRecording(source=frame.points, target=target, T_target_source=T_lc,
                                T_world_target=_frozen(np.array(T_wl)), overlap=overlap,
                                min_normal_eigenvalue=eig, seed=seed, index=index))
    return out
