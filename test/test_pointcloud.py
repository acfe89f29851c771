"""Point cloud primitives against slow, independent per-point references."""

from collections import defaultdict

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cross_pcr_ros.core import pointcloud
from cross_pcr_ros.core.pointcloud import (estimate_normals, farthest_point_sampling,
                                           radius_knn, voxel_downsample)


@pytest.fixture
def cloud():
    rng = np.random.default_rng(3)
    # A noisy plane, a noisy sphere cap and a few isolated points far away.
    plane = np.column_stack([rng.uniform(-1, 1, (600, 2)), rng.normal(0, 0.003, 600)])
    d = rng.normal(size=(400, 3))
    sphere = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.5 + [3.0, 0.0, 0.0]
    lonely = np.array([[10.0, 10.0, 10.0], [-10.0, 5.0, 2.0]])
    return np.vstack([plane, sphere, lonely]).astype(np.float32)


@pytest.mark.parametrize('cells_per_point', [0, 10**4])
def test_voxel_downsample_matches_a_dictionary_of_voxels(cloud, cells_per_point, monkeypatch):
    # 0: voxel keys sorted; 10^4: counted on the full grid of the bounding box. Both number
    # the voxels in key order.
    monkeypatch.setattr(pointcloud, 'DENSE_GRID_CELLS_PER_POINT', cells_per_point)
    voxel = 0.13
    cells = defaultdict(list)
    for p in cloud.astype(np.float64):
        cells[tuple(np.floor(p / voxel).astype(int))].append(p)
    expected = np.array([np.mean(cells[key], axis=0) for key in sorted(cells)])
    got = voxel_downsample(cloud, voxel)
    assert got.dtype == np.float32
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_voxel_downsample_paths_agree_bitwise_on_a_depth_frame_sized_cloud(monkeypatch):
    rng = np.random.default_rng(8)
    frame = rng.uniform([-2, -1.5, 0.3], [2, 1.5, 4.0], (50_000, 3)).astype(np.float32)
    grid = voxel_downsample(frame, 0.05)
    monkeypatch.setattr(pointcloud, 'DENSE_GRID_CELLS_PER_POINT', 0)
    np.testing.assert_array_equal(grid, voxel_downsample(frame, 0.05))


def test_voxel_downsample_whose_grid_has_more_cells_than_an_int64_counts():
    # A 1 mm voxel, 100 points in distinct voxels and one stray 4300 km out: the box has
    # (2^32 - 1) x (2^32 + 1) cells per layer, 2^64 - 1 in all, where one flat int64 key per
    # voxel wraps round and merged distinct voxels.
    voxel = 0.001
    stray = np.array([0.0005, (2**32 - 256 + 0.5) * voxel, (2**32 + 0.5) * voxel])
    key = [int(np.floor(np.float32(c) / voxel)) for c in stray]
    j = np.arange(100)
    real = np.c_[j * voxel + voxel / 2, np.full(100, (key[1] - (2**32 - 2) + 0.5) * voxel),
                 (key[2] - 2**32 + j + 0.5) * voxel]
    points = np.vstack([real, stray]).astype(np.float32)
    cells = defaultdict(list)
    for p in points:
        cells[tuple(int(k) for k in np.floor(p / np.float32(voxel)))].append(p.astype(np.float64))
    expected = np.array([np.mean(cells[k], axis=0) for k in sorted(cells)])
    got = voxel_downsample(points, voxel)
    assert got.shape == (101, 3)
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)


def test_voxel_downsample_of_nothing():
    assert voxel_downsample(np.zeros((0, 3), np.float32), 0.1).shape == (0, 3)


@pytest.mark.parametrize('max_neighbors', [8, 300])
@pytest.mark.parametrize('chunk_rows', [None, 97])
@pytest.mark.parametrize('offset', [0.0, 1000.0])
def test_normals_match_per_point_pca(cloud, max_neighbors, chunk_rows, offset, monkeypatch):
    # chunk_rows: the row-chunked pair list of large clouds; offset: a cloud far from the
    # origin (a map in UTM-like coordinates) must not lose precision to the raw moments.
    if chunk_rows is not None:
        monkeypatch.setattr(pointcloud, 'NORMAL_CHUNK_ROWS', chunk_rows)
    cloud = (cloud.astype(np.float64) + offset).astype(np.float32)
    view = np.array([0.0, 0.0, 5.0]) + offset
    radius = 0.15
    normals, variation = estimate_normals(cloud, radius, max_neighbors=max_neighbors,
                                          viewpoint=view)
    tree = cKDTree(cloud)
    for i in range(0, len(cloud), 7):
        dist, idx = tree.query(cloud[i], k=min(max_neighbors, len(cloud)))
        idx = idx[dist <= radius]
        if len(idx) < 3:
            assert not normals[i].any()
            assert variation[i] == pytest.approx(1.0 / 3.0)
            continue
        nb = cloud[idx].astype(np.float64)
        evals, evecs = np.linalg.eigh(np.cov(nb.T, bias=True))
        n = evecs[:, 0]
        if n @ (view - cloud[i]) < 0:
            n = -n
        assert abs(float(normals[i] @ n)) == pytest.approx(1.0, abs=1e-4)
        assert float(normals[i] @ (view - cloud[i])) >= 0
        assert variation[i] == pytest.approx(evals[0] / evals.sum(), abs=1e-5)
    # The isolated points have no neighbours: zero normal.
    assert not normals[-2:].any()


def test_plane_normals_point_along_z(cloud):
    normals, _ = estimate_normals(cloud[:600], 0.15, viewpoint=np.array([0.0, 0.0, 5.0]))
    assert np.all(normals[:, 2] > 0.95)


def test_farthest_point_sampling_is_greedy_farthest(cloud):
    chosen = farthest_point_sampling(cloud, 20)
    assert len(set(chosen.tolist())) == 20
    for j in range(1, 20):
        d = np.min(np.linalg.norm(cloud[:, None] - cloud[chosen[:j]][None], axis=2), axis=1)
        assert d[chosen[j]] == pytest.approx(d.max())


@pytest.mark.parametrize('with_open3d', [True, False])
def test_radius_knn_is_the_kd_tree_table(cloud, with_open3d, monkeypatch):
    if not with_open3d:
        monkeypatch.setitem(__import__('sys').modules, 'open3d', None)  # import fails
    cloud = np.vstack([cloud, cloud[:5]]).astype(np.float64)  # duplicates: zero distances
    k, radius = 12, 0.2
    dist, idx = radius_knn(cloud, k, radius)
    ref_dist, ref_idx = cKDTree(cloud).query(cloud, k=k, distance_upper_bound=radius)
    assert dist.shape == idx.shape == (len(cloud), k) and idx.dtype == np.int64
    np.testing.assert_array_equal(np.isfinite(dist), np.isfinite(ref_dist))
    found = np.isfinite(ref_dist)
    np.testing.assert_allclose(dist[found], ref_dist[found], atol=1e-9)
    assert np.all(idx[~found] == len(cloud))
    # Equal distances may come in another order (and at the cap, either of two tied points):
    # the nearer ones are the same set, every listed point is at its listed distance.
    for row in range(len(cloud)):
        got, ref = idx[row][found[row]], ref_idx[row][found[row]]
        np.testing.assert_allclose(np.linalg.norm(cloud[got] - cloud[row], axis=1),
                                   dist[row][found[row]], atol=1e-9)
        last = ref_dist[row][found[row]].max(initial=0.0)
        nearer = ref_dist[row][found[row]] < last - 1e-9
        assert set(got[nearer]) == set(ref[nearer])


def _axis_match(found, expected):
    """Largest angle [deg] between each found axis and its expected one, sign-free."""
    cos = np.abs(np.sum(np.asarray(found) * np.asarray(expected), axis=1))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())


def test_dominant_axes_recover_a_rotated_room_frame_most_populated_first():
    # Normals of a room seen by a camera: much floor, one wall, a little of another, noise and
    # some clutter in random directions; the whole frame turned by a random rotation.
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(21)
    R = Rotation.random(random_state=3).as_matrix()
    parts = [np.tile(axis, (count, 1)) * rng.choice([-1.0, 1.0], (count, 1))
             for axis, count in ((np.array([0.0, 0.0, 1.0]), 3000),
                                 (np.array([1.0, 0.0, 0.0]), 1500),
                                 (np.array([0.0, 1.0, 0.0]), 600))]
    normals = np.vstack(parts + [rng.normal(size=(800, 3))])
    normals[:5100] += rng.normal(0.0, 0.03, (5100, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals = normals[rng.permutation(len(normals))] @ R.T
    axes = pointcloud.dominant_axes(normals)
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
    assert _axis_match(axes, R.T[[2, 0, 1]]) < 3.0


def test_dominant_axes_of_a_single_plane_and_of_too_few_normals():
    n = np.tile([0.0, 0.6, 0.8], (50, 1))
    axes = pointcloud.dominant_axes(n)
    assert _axis_match(axes[:1], n[:1]) < 1e-6
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(pointcloud.dominant_axes(np.zeros((10, 3))), np.eye(3))
    np.testing.assert_array_equal(pointcloud.dominant_axes(np.zeros((0, 3))), np.eye(3))


def test_largest_planes_find_the_floor_and_walls_of_a_tilted_room_and_not_its_clutter():
    """A floor, two walls and a box (smaller than a tenth of the points) turned by a random
    rotation: the three planes are found, the box and scattered clutter are not, whatever
    order the points come in."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(8)

    def patch(origin, u, v, n, normal):
        a, b = rng.random((2, n, 1))
        pts = np.asarray(origin, float) + a * np.asarray(u, float) + b * np.asarray(v, float)
        return pts + rng.normal(0, 0.005, (n, 3)), np.tile(normal, (n, 1)).astype(float)

    parts = [patch([0, 0, 0], [5, 0, 0], [0, 4, 0], 3000, [0, 0, 1]),
             patch([0, 0, 0], [5, 0, 0], [0, 0, 2.5], 1500, [0, 1, 0]),
             patch([0, 0, 0], [0, 4, 0], [0, 0, 2.5], 1200, [1, 0, 0]),
             patch([2, 2, 0.3], [0.6, 0, 0], [0, 0, 0.6], 300, [0, 1, 0]),
             patch([2, 2, 0.9], [0.6, 0, 0], [0, 0.6, 0], 300, [0, 0, 1])]
    clutter = rng.random((400, 3)) * [4, 3, 2] + [0.5, 0.5, 0.2]
    points = np.vstack([p for p, _ in parts] + [clutter])
    normals = np.vstack([n for _, n in parts] + [rng.normal(size=(400, 3))])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    truth = np.zeros(len(points), dtype=bool)
    truth[:5700] = True
    # Clutter points that happen to lie within the band of a plane count as on it.
    band = (np.abs(points[:, 2]) < 0.04) | (np.abs(points[:, 1]) < 0.04) | \
        (np.abs(points[:, 0]) < 0.04)
    R = Rotation.random(random_state=4).as_matrix()
    order = rng.permutation(len(points))
    on = pointcloud.largest_planes(points[order] @ R.T + [1.0, -2.0, 0.5], normals[order] @ R.T,
                                   count=3, distance=0.04)
    got = np.empty_like(on)
    got[order] = on
    assert got[truth].all()
    assert not got[(~truth) & ~band].any()
    # More rounds than planes of a tenth: the box's faces do not qualify.
    assert (pointcloud.largest_planes(points, normals, count=6, distance=0.04) == got).all()
    assert not pointcloud.largest_planes(points, normals, count=0, distance=0.04).any()
    assert not pointcloud.largest_planes(points[:2], normals[:2], count=3, distance=0.04).any()


def _ring_room(rng, *, floor=True):
    """A 6 x 5 m room: four walls 2.5 m high, and (with ``floor``) a floor sampled as a
    spinning LiDAR at (3, 2.5, 1.2) sees it, on rings of 3.2, 3.6 and 4.1 m only (inside the
    walls), with noisy line normals. Points [m] and unit normals."""
    parts, normals = [], []
    for origin, u, v, n in [([0, 0, 0], [6, 0, 0], [0, 0, 2.5], [0, 1, 0]),
                            ([0, 5, 0], [6, 0, 0], [0, 0, 2.5], [0, 1, 0]),
                            ([0, 0, 0], [0, 5, 0], [0, 0, 2.5], [1, 0, 0]),
                            ([6, 0, 0], [0, 5, 0], [0, 0, 2.5], [1, 0, 0])]:
        a, b = rng.random((2, 3000, 1))
        parts.append(np.asarray(origin, float) + a * np.asarray(u, float)
                     + b * np.asarray(v, float))
        normals.append(np.tile(n, (3000, 1)).astype(float))
    if floor:
        theta = rng.random(6000) * 2 * np.pi
        r = rng.choice([3.2, 3.6, 4.1], 6000)
        ring = np.column_stack([3 + r * np.cos(theta), 2.5 + r * np.sin(theta),
                                rng.normal(0, 0.005, 6000)])
        ring = ring[(ring[:, 0] > 0) & (ring[:, 0] < 6) & (ring[:, 1] > 0) & (ring[:, 1] < 5)]
        noisy = np.column_stack([rng.normal(0, 0.3, (len(ring), 2)), np.ones(len(ring))])
        parts.append(ring)
        normals.append(noisy / np.linalg.norm(noisy, axis=1, keepdims=True))
    return np.concatenate(parts), np.concatenate(normals)


def test_floor_gaps_fill_a_ring_sampled_floor_inside_the_walls_only():
    """The floor of a room a LiDAR saw in a few arcs comes back whole: every new point on the
    floor with the up as its normal, every spot of the floor within a cell and a half of a
    new or a ring point, nothing outside the walls, and no new point where a ring is.

    A ring point's cell and its neighbours get no new point, so a spot next to a ring can be
    up to two and a half cells from the nearest new one; elsewhere half a cell's diagonal."""
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(2)
    points, normals = _ring_room(rng)
    new, up = pointcloud.floor_gaps(points, normals, np.array([0, 0, 1.0]), cell=0.1,
                                    close=0.6, thickness=0.04)
    assert len(new) > 1500 and new.dtype == np.float32
    assert np.abs(new[:, 2]).max() < 0.01
    np.testing.assert_array_equal(up, np.tile(np.float32([0, 0, 1]), (len(new), 1)))
    assert (new[:, 0] > -0.1).all() and (new[:, 0] < 6.1).all()
    assert (new[:, 1] > -0.1).all() and (new[:, 1] < 5.1).all()
    floor = points[np.abs(points[:, 2]) < 0.04]  # the band: rings and the walls' feet
    spots = np.stack(np.meshgrid(np.arange(0.1, 6.0, 0.07), np.arange(0.1, 5.0, 0.07)),
                     axis=-1).reshape(-1, 2)
    dist, _ = cKDTree(np.concatenate([new[:, :2], floor[:, :2]])).query(spots)
    assert dist.max() < 0.25
    far = cKDTree(floor[:, :2]).query(spots)[0] > 0.3
    assert far.mean() > 0.5 and cKDTree(new[:, :2]).query(spots[far])[0].max() < 0.075
    assert cKDTree(floor[:, :2]).query(new[:, :2])[0].min() > 0.05


def test_floor_gaps_need_a_floor_and_a_grid_of_bounded_size():
    """Walls alone: their lowest band holds enough points but faces sideways, so there is no
    floor to fill; nor for no points, or a footprint of more cells than the bound."""
    rng = np.random.default_rng(2)
    points, normals = _ring_room(rng, floor=False)
    up = np.array([0, 0, 1.0])
    assert len(pointcloud.floor_gaps(points, normals, up, cell=0.1, close=0.6,
                                     thickness=0.04)[0]) == 0
    assert len(pointcloud.floor_gaps(points[:0], normals[:0], up, cell=0.1, close=0.6,
                                     thickness=0.04)[0]) == 0
    points, normals = _ring_room(rng)
    side = int(np.sqrt(pointcloud.MAX_FILL_CELLS))
    assert len(pointcloud.floor_gaps(points, normals, up, cell=6.0 / side, close=0.6,
                                     thickness=0.04)[0]) == 0


def test_normal_degeneracy_is_the_smallest_eigenvalue_and_never_negative():
    """One plane's normals constrain nothing along it: 0, never a rounded -1e-17 (a reason
    read "normal eigenvalue -0.000"); three orthogonal planes in equal shares: 1/3."""
    from cross_pcr_ros.core.pointcloud import normal_degeneracy

    rng = np.random.default_rng(0)
    tilted = rng.normal(size=3)
    tilted /= np.linalg.norm(tilted)
    # float32, as a prepared cloud's normals: eigvalsh reads -2e-7 here.
    flat = np.repeat(tilted[None], 997, axis=0).astype(np.float32)
    assert normal_degeneracy(flat) == 0.0
    box = np.repeat(np.eye(3), 100, axis=0)
    assert normal_degeneracy(box) == pytest.approx(1.0 / 3.0)
