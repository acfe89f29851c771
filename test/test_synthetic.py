"""Synthetic cross-source scenes: determinism, ground truth, sensor structure, the protocol."""

import math

import numpy as np
import pytest

pytest.importorskip('open3d')

from cross_pcr_ros.core.errors import InputError  # noqa: E402
from cross_pcr_ros.data import synthetic as syn  # noqa: E402

SEED = 7


@pytest.fixture(scope='module')
def room():
    return syn.make_room(SEED)


@pytest.fixture(scope='module')
def lidar(room):
    return syn.simulate_lidar_map(room, SEED)


@pytest.fixture(scope='module')
def pair():
    return syn.make_cross_source_pair(SEED)


def _noise_bound(z):
    """Largest distance to the surface a non-flying depth pixel may have [m].

    Axial error: 6 sigma of the noise plus half a disparity quantisation step, times 1.3 for the
    ray's obliquity at the image corners (the pixel ray is up to 1.25 x longer than its z).
    """
    step = z ** 2 * 0.125 / (525.0 * 0.075)
    return 1.3 * (6.0 * syn.depth_noise_sigma(z) + step / 2.0) + 1e-3


def _to_world(T, points):
    return points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]


# --- room ------------------------------------------------------------------------------------

def test_room_is_closed_box_with_furniture(room):
    assert np.all((room.size[:2] >= [4.0, 3.0]) & (room.size[:2] <= [8.0, 6.0]))
    assert 2.5 <= room.size[2] <= 3.0
    assert {'table', 'box', 'cylinder', 'door'} <= set(room.labels)
    lo, hi = room.vertices.min(axis=0), room.vertices.max(axis=0)
    np.testing.assert_allclose(lo, 0.0, atol=1e-9)
    np.testing.assert_allclose(hi, room.size, atol=1e-9)
    # Every ray from a free point hits something: the room is closed.
    rng = np.random.default_rng(0)
    origins = room.sample_free_positions(rng, 20, height=(0.5, 2.0))
    dirs = rng.normal(size=(20, 500, 3))
    t, normals = room.cast_rays(origins[:, None], dirs)
    assert np.isfinite(t).all()
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-5)
    assert len(room.mesh.triangles) == room.triangles.shape[0]


def test_rooms_differ_and_break_symmetry():
    sizes = {tuple(syn.make_room(s).size.round(3)) for s in range(5)}
    assert len(sizes) == 5
    room = syn.make_room(SEED)
    # Mirroring the furniture boxes across the room's centre never maps the layout onto itself.
    boxes = room.obstacles
    for axis in (0, 1):
        mirrored = boxes.copy()
        mirrored[:, :, axis] = room.size[axis] - boxes[:, ::-1, axis]
        gaps = [np.abs(boxes - m).max(axis=(1, 2)).min() for m in mirrored]
        assert max(gaps) > 0.1


def test_free_positions_are_free(room):
    rng = np.random.default_rng(1)
    p = room.sample_free_positions(rng, 200, height=(0.5, 2.0), margin=0.3)
    assert room.is_free(p, 0.3).all()
    assert (room.distance(p) >= 0.3 - 1e-6).all()


def test_room_options():
    bare = syn.make_room(3, size=(5.0, 4.0, 2.6), tables=0, boxes=0, shelves=0, cylinders=0,
                         partition=False)
    assert bare.labels == ('door',)
    with pytest.raises(InputError, match='room size'):
        syn.make_room(3, size=(1.0, 4.0, 2.6))
    with pytest.raises(InputError, match='non-negative'):
        syn.make_room(-1)


# --- determinism -----------------------------------------------------------------------------

def test_same_seed_same_arrays(pair):
    again = syn.make_cross_source_pair(SEED)
    for name in ('source', 'target', 'T_target_source', 'source_organized'):
        np.testing.assert_array_equal(getattr(again, name), getattr(pair, name))
    assert again.overlap == pair.overlap
    assert again.min_normal_eigenvalue == pair.min_normal_eigenvalue
    np.testing.assert_array_equal(syn.make_room(SEED).vertices, pair.room.vertices)


def test_other_seed_or_view_differs(pair):
    other_view = syn.make_cross_source_pair(SEED, view=1)
    np.testing.assert_array_equal(other_view.target, pair.target)  # same room and map
    assert not np.allclose(other_view.T_target_source, pair.T_target_source)
    other_seed = syn.make_cross_source_pair(SEED + 1)
    assert other_seed.target.shape != pair.target.shape or \
        not np.array_equal(other_seed.target, pair.target)


def test_arrays_are_read_only(pair):
    with pytest.raises(ValueError):
        pair.source[0, 0] = 1.0
    with pytest.raises(ValueError):
        pair.T_target_source[0, 3] = 1.0


# --- depth camera ----------------------------------------------------------------------------

def test_camera_pose_is_optical_frame():
    T = syn.camera_pose([1.0, 2.0, 1.5], yaw=0.0, pitch=0.0)
    # Looking along world +x with z up: camera z -> +x, camera x (right) -> -y, y (down) -> -z.
    np.testing.assert_allclose(T[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    T = syn.camera_pose([0, 0, 0], yaw=0.3, pitch=0.4, roll=0.1)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    assert T[2, 2] == pytest.approx(-math.sin(0.4))  # positive pitch looks down


def test_depth_points_lie_on_the_room(room):
    rng = np.random.default_rng(5)
    for k in range(3):
        T = syn.sample_camera_pose(room, rng)
        frame = syn.simulate_depth_camera(room, T, (SEED, k))
        ok = frame.valid & ~frame.flying
        cam = frame.organized[ok]
        assert cam.shape[0] > 0.2 * 640 * 480
        dist = room.distance(_to_world(T, cam))
        assert np.all(dist < _noise_bound(cam[:, 2].astype(np.float64)))
        # The noise is there: points are not exactly on the surfaces.
        assert np.median(dist) > 1e-4


def test_pair_ground_truth(pair):
    T = pair.T_target_source
    dist = pair.room.distance(_to_world(T, pair.source))
    z = pair.source[:, 2].astype(np.float64)
    # Flying pixels (a small share) are off the surfaces by design.
    assert np.mean(dist < _noise_bound(z)) > 0.98
    # The map is in the same (world) frame: its points lie on the room too.
    map_dist = pair.room.distance(pair.target)
    assert np.percentile(map_dist, 99.9) < 6 * 0.015


def test_room_fit_at_the_truth_and_below_the_floor(pair):
    T = pair.T_target_source
    on_surface, see_through = pair.room_fit(T)
    assert on_surface > 0.95 and see_through < 0.01
    # Lowered by 0.3 m, the floor's points sink under the floor: off every surface, and their
    # rays cross the floor 0.3 m / sin(incidence) > 0.1 m before them. Walls stay walls.
    floor = _to_world(T, pair.source)[:, 2] < 0.02
    assert floor.mean() > 0.1
    lowered = T.copy()
    lowered[2, 3] -= 0.3
    on_low, through_low = pair.room_fit(lowered)
    assert through_low >= 0.9 * floor.mean()
    assert on_low <= on_surface - 0.9 * floor.mean()
    # A stride gives the same shares within sampling noise.
    strided = pair.room_fit(T, stride=7)
    assert abs(strided[0] - on_surface) < 0.02 and strided[1] < 0.01


@pytest.mark.parametrize('bad', [dict(T_target_source=np.eye(3)),
                                 dict(T_target_source=np.full((4, 4), np.nan)),
                                 dict(T_target_source=np.eye(4), stride=0),
                                 dict(T_target_source=np.eye(4), stride=1.5)])
def test_room_fit_rejects_bad_input(pair, bad):
    with pytest.raises(InputError):
        pair.room_fit(**bad)


def test_organised_frame_has_nan_where_dropped(room):
    T = syn.camera_pose([room.size[0] / 2, room.size[1] / 2, 1.2], yaw=0.5, pitch=0.3)
    frame = syn.simulate_depth_camera(room, T, 11, width=160, height=120, fx=131.25,
                                      dropout=0.2, holes=0.0)
    assert frame.organized.shape == (120, 160, 3) and frame.organized.dtype == np.float32
    nan = np.isnan(frame.organized)
    assert (nan.any(axis=-1) == nan.all(axis=-1)).all()  # a pixel is missing as a whole
    np.testing.assert_array_equal(nan[..., 2], ~frame.valid)
    assert 0.15 < (~frame.valid).mean() < 0.5
    np.testing.assert_array_equal(frame.points, frame.organized[frame.valid])
    z = frame.points[:, 2]
    assert z.min() >= 0.4 and z.max() <= 4.5
    holes = syn.simulate_depth_camera(room, T, 11, width=160, height=120, fx=131.25,
                                      dropout=0.0, holes=30.0, flying_pixel_prob=0.0,
                                      edge_dropout=0.0, grazing_deg=(89.0, 90.0))
    assert 0.05 < (~holes.valid).mean() < 0.95


def test_flying_pixels_at_depth_edges(pair):
    frame = syn.simulate_depth_camera(pair.room, pair.T_target_source, (SEED, 0))
    assert 0 < frame.flying.sum() < 0.05 * frame.flying.size
    assert np.isfinite(frame.organized[frame.flying]).all()
    none = syn.simulate_depth_camera(pair.room, pair.T_target_source, (SEED, 0),
                                     flying_pixel_prob=0.0)
    assert none.flying.sum() == 0


def test_depth_quantisation_modes(room):
    T = syn.camera_pose([room.size[0] / 2, room.size[1] / 2, 1.2], yaw=1.0, pitch=0.2)
    kw = dict(width=80, height=60, fx=65.625, noise_scale=0.0, dropout=0.0, holes=0.0)
    mm = syn.simulate_depth_camera(room, T, 0, quantization='millimetre', **kw).depth
    z = mm[np.isfinite(mm)].astype(np.float64)
    np.testing.assert_allclose(z * 1000.0, np.round(z * 1000.0), atol=1e-3)
    disp = syn.simulate_depth_camera(room, T, 0, quantization='disparity', **kw).depth
    d = 65.625 * 0.075 / disp[np.isfinite(disp)].astype(np.float64)
    np.testing.assert_allclose(d / 0.125, np.round(d / 0.125), atol=1e-3)
    with pytest.raises(InputError, match='quantization'):
        syn.simulate_depth_camera(room, T, 0, quantization='bits', **kw)


# --- LiDAR -----------------------------------------------------------------------------------

def test_lidar_ring_structure(lidar):
    assert lidar.points.dtype == np.float32 and lidar.elevations_deg.size == 16
    np.testing.assert_allclose(lidar.elevations_deg, np.linspace(-15, 15, 16))
    assert lidar.scan_poses.shape == (3, 4, 4)
    for s, T in enumerate(lidar.scan_poses):
        mine = lidar.scan_index == s
        local = (lidar.points[mine].astype(np.float64) - T[:3, 3]) @ T[:3, :3]
        elevation = np.degrees(np.arcsin(local[:, 2] / np.linalg.norm(local, axis=1)))
        # Range noise is along the beam, so every point keeps its beam's elevation exactly.
        np.testing.assert_allclose(elevation, lidar.elevations_deg[lidar.ring[mine]], atol=0.01)
        per_ring = np.bincount(lidar.ring[mine], minlength=16)
        assert per_ring.min() > 0.5 * 1800  # 1800 azimuths per ring, some lost
        assert per_ring.max() <= 1800


def test_lidar_points_on_room(room, lidar):
    dist = room.distance(lidar.points)
    assert np.percentile(dist, 99.9) < 6 * 0.015
    assert np.median(dist) > 1e-3  # noisy
    assert room.is_free(lidar.scan_positions, 0.4).all()


def test_lidar_options(room):
    few = syn.simulate_lidar_map(room, 1, beams=4, scan_positions=1,
                                 horizontal_resolution_deg=2.0, range_noise=0.0, dropout=0.0,
                                 positions=[room.size / 2 * [1, 1, 0] + [0, 0, 1.0]])
    assert np.unique(few.ring).tolist() == [0, 1, 2, 3]
    assert few.points.shape[0] <= 4 * 180
    np.testing.assert_allclose(room.distance(few.points), 0.0, atol=1e-3)
    tilted = syn.simulate_lidar_map(room, 1, scan_positions=2, max_tilt_deg=10.0)
    R = tilted.scan_poses[:, :3, :3]
    assert np.all(np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1))) <= 10.0 + 1e-9)
    with pytest.raises(InputError):
        syn.simulate_lidar_map(room, 1, beams=0)


# --- SfM-like --------------------------------------------------------------------------------

def test_sfm_like(room):
    sfm = syn.simulate_sfm_like(room, 2)
    again = syn.simulate_sfm_like(room, 2)
    np.testing.assert_array_equal(sfm.points, again.points)
    dist = room.distance(sfm.points)
    assert np.percentile(dist, 99) < 4 * 0.03
    assert np.median(dist) > 0.005  # centimetre noise
    # Uneven density: occupied 10 cm voxels hold very different point counts.
    keys = np.floor(sfm.points / 0.1).astype(np.int64)
    _, counts = np.unique(keys, axis=0, return_counts=True)
    assert np.percentile(counts, 90) > 4 * np.percentile(counts, 10)


def test_sfm_pair(room):
    pair = syn.make_cross_source_pair(SEED, target_sensor='sfm', width=320, height=240,
                                      fx=262.5, room=room)
    assert pair.target_sensor == 'sfm'
    assert pair.source_organized.shape == (240, 320, 3)
    with pytest.raises(InputError, match='target_sensor'):
        syn.make_cross_source_pair(SEED, target_sensor='radar')


# --- the well-posed protocol -----------------------------------------------------------------

def _plane(normal, n=40, extent=2.0, offset=0.0):
    normal = np.asarray(normal, dtype=np.float64)
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = np.meshgrid(np.linspace(0, extent, n), np.linspace(0, extent, n))
    return (a.reshape(-1, 1) * u + b.reshape(-1, 1) * v + offset * normal)


def test_view_metrics_on_analytic_geometry():
    wall = _plane([1, 0, 0])
    overlap, eig = syn.view_metrics(wall, wall)
    assert overlap == 1.0 and eig < 1e-3
    corner = np.concatenate([_plane([1, 0, 0]), _plane([0, 1, 0]), _plane([0, 0, 1])])
    _, eig_corner = syn.view_metrics(corner, corner)
    assert eig_corner == pytest.approx(1.0 / 3.0, abs=0.03)
    two = np.concatenate([_plane([1, 0, 0]), _plane([0, 0, 1])])
    assert syn.view_metrics(two, two)[1] < 1e-3  # wall + floor: translation along the edge
    far = wall + [1.0, 0.0, 0.0]
    assert syn.view_metrics(wall, far)[0] == 0.0
    target = wall[wall[:, 2] < 1.0]  # half of the wall is mapped
    assert 0.45 < syn.view_metrics(wall, target)[0] < 0.65


def test_pair_metadata_is_consistent(pair):
    assert pair.source.dtype == np.float32 and pair.target.dtype == np.float32
    assert pair.T_target_source.dtype == np.float64
    assert pair.source_organized.shape == (480, 640, 3)
    assert 0.0 <= pair.overlap <= 1.0 and 0.0 <= pair.min_normal_eigenvalue <= 1.0 / 3 + 1e-6
    assert pair.well_posed == (pair.overlap >= 0.6 and pair.min_normal_eigenvalue >= 0.03)
    world = _to_world(pair.T_target_source, pair.source)
    overlap, eig = syn.view_metrics(world, pair.target)
    assert overlap == pytest.approx(pair.overlap, abs=1e-3)
    assert eig == pytest.approx(pair.min_normal_eigenvalue, abs=1e-4)
    # A wrong pose sees less of the map.
    shifted = world + [0.5, -0.4, 0.3]
    assert syn.view_metrics(shifted, pair.target)[0] < pair.overlap
    assert 'SyntheticPair(' in repr(pair) and '\n' not in repr(pair)


def test_well_posed_pair():
    pair = syn.make_well_posed_pair(SEED + 2, width=320, height=240, fx=262.5)
    assert pair.well_posed and pair.difficulty == 'well_posed'
    assert pair.overlap >= 0.6 and pair.min_normal_eigenvalue >= 0.03
    # The same view through the one-pair function is identical, and the earlier views fail.
    same = syn.make_cross_source_pair(SEED + 2, view=pair.view, width=320, height=240, fx=262.5)
    np.testing.assert_array_equal(same.source, pair.source)
    for view in range(pair.view):
        earlier = syn.make_cross_source_pair(SEED + 2, view=view, width=320, height=240,
                                             fx=262.5)
        assert not earlier.well_posed and earlier.difficulty != 'well_posed'


def test_views_vary(room):
    pairs = [syn.make_cross_source_pair(SEED, view=v, width=160, height=120, fx=131.25,
                                        room=room) for v in range(12)]
    positions = np.array([p.T_target_source[:3, 3] for p in pairs])
    axes = np.array([p.T_target_source[:3, 2] for p in pairs])
    assert positions.std(axis=0).min() > 0.3
    # No two views look the same way: their optical axes at least 10 deg apart.
    assert (axes @ axes.T)[~np.eye(12, dtype=bool)].max() < np.cos(np.radians(10.0))
    # and spread about the room: the typical pair of optical axes is far apart (0.09 here:
    # about 85 deg), not 12 views of one wall a degree apart.
    cosines = (axes @ axes.T)[~np.eye(12, dtype=bool)]
    assert np.median(cosines) < 0.5
    eig = np.array([p.min_normal_eigenvalue for p in pairs])
    assert eig.max() > 0.05  # some views are well-conditioned


def test_source_voxel_size(pair):
    small = syn.make_cross_source_pair(SEED, source_voxel_size=0.05)
    assert small.source.shape[0] < pair.source.shape[0] / 10
    np.testing.assert_array_equal(small.source_organized, pair.source_organized)
    dist = pair.room.distance(_to_world(small.T_target_source, small.source))
    assert np.median(dist) < 0.02


def test_rig_recordings_share_one_extrinsic_and_lie_on_the_room():
    from cross_pcr_ros.data.synthetic import draw_rig_extrinsic, make_rig_recordings

    recordings = make_rig_recordings(3, 3)
    T_lc = draw_rig_extrinsic(3)
    assert len(recordings) == 3 and [r.index for r in recordings] == [0, 1, 2]
    room = syn.make_room(3)
    for rec in recordings:
        np.testing.assert_array_equal(rec.T_target_source, T_lc)
        # The scan is in the LiDAR frame and the frame in the camera frame: the rig's pose and
        # the extrinsic put both on the room's surfaces (up to the sensors' noise).
        T_wl = rec.T_world_target
        scan_world = rec.target @ T_wl[:3, :3].T + T_wl[:3, 3]
        assert np.median(room.distance(scan_world)) < 0.02
        T_wc = T_wl @ T_lc
        view_world = rec.source[::50] @ T_wc[:3, :3].T + T_wc[:3, 3]
        assert np.median(room.distance(view_world)) < 0.02
        assert np.linalg.norm(rec.target, axis=1).min() >= 0.5     # LiDAR min range
        assert abs(T_wl[2, 2] - 1.0) < 1e-12                      # the rig stands level
        assert 0.0 <= rec.overlap <= 1.0
    again = make_rig_recordings(3, 1)[0]
    np.testing.assert_array_equal(again.source, recordings[0].source)
    np.testing.assert_array_equal(again.target, recordings[0].target)


def test_rig_extrinsic_is_a_camera_ahead_of_and_below_the_lidar():
    from cross_pcr_ros.data.synthetic import draw_rig_extrinsic

    for seed in range(5):
        T = draw_rig_extrinsic(seed)
        assert 0.05 <= T[0, 3] <= 0.25 and abs(T[1, 3]) <= 0.1 and -0.2 <= T[2, 3] <= -0.05
        forward = T[:3, 2]                                # the optical axis in the LiDAR frame
        assert forward[0] > np.cos(np.radians(40.0)) and forward[2] <= 1e-9
    with pytest.raises(InputError, match='count'):
        syn.make_rig_recordings(0, 0)


def test_a_view_kept_after_its_last_pose_draw_is_warned_of(monkeypatch, caplog):
    """No pose can see more than every pixel: the last draw is kept, and the log says so."""
    import logging

    monkeypatch.setattr(syn, '_MIN_VALID_FRACTION', 1.01)
    monkeypatch.setattr(syn, '_MAX_POSE_DRAWS', 2)
    with caplog.at_level(logging.WARNING, logger=syn._LOG.name):
        pair = syn.make_cross_source_pair(3, width=64, height=48, fx=52.5)
    assert len(pair.source) > 0
    assert any('no pose of 2 drawn sees 101 % valid pixels' in r.getMessage()
               for r in caplog.records)
