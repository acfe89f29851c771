"""Map index crops against a brute-force filter; the local map cache."""

import numpy as np
import pytest

from cross_pcr_ros.core import (crop_centre, InputError, LocalMap, MapIndex, Registrar,
                                RegistrarConfig)
from cross_pcr_ros.core.geometry import relative_motion
from cross_pcr_ros.data.synthetic import make_well_posed_pair


@pytest.fixture(scope='module')
def big_cloud():
    rng = np.random.default_rng(5)
    # A dense block plus scattered points: many cells of the grid stay empty.
    block = rng.uniform([-30, -20, -1], [30, 20, 4], (200_000, 3))
    scattered = rng.uniform([-300, -200, -10], [300, 200, 40], (2_000, 3))
    return np.vstack([block, scattered]).astype(np.float32)


@pytest.mark.parametrize('centre, radius, cell', [((0.0, 0.0, 1.0), 5.0, 2.0),
                                                  ((29.0, -19.5, 0.0), 3.3, 1.0),
                                                  ((-10.0, 7.0, 2.0), 12.0, 2.5),
                                                  ((100.0, 50.0, 10.0), 60.0, 2.0)])
def test_crop_equals_a_brute_force_sphere(big_cloud, centre, radius, cell):
    index = MapIndex(big_cloud, cell_size=cell)
    got = index.crop(np.array(centre), radius)
    inside = np.linalg.norm(big_cloud - np.array(centre, np.float32), axis=1) <= radius
    expected = big_cloud[inside]
    assert len(got) == len(expected)
    key = lambda a: a[np.lexsort(a.T)]  # noqa: E731
    np.testing.assert_array_equal(key(got), key(expected))


def test_crop_outside_the_map_is_empty(big_cloud):
    index = MapIndex(big_cloud)
    assert index.crop(np.array([500.0, 0.0, 0.0]), 10.0).shape == (0, 3)
    with pytest.raises(InputError):
        index.crop(np.array([np.nan, 0.0, 0.0]), 1.0)
    with pytest.raises(InputError):
        MapIndex(big_cloud, cell_size=0.0)


def test_local_map_reuses_its_crop_until_the_guess_moves():
    pair = make_well_posed_pair(3)
    registrar = Registrar(RegistrarConfig())
    local = LocalMap(pair.target, registrar, radius=6.0, reuse_distance=0.5)
    centre = pair.T_target_source[:3, 3]
    first = local.around(centre)
    assert local.around(centre + [0.3, 0.0, 0.0]) is first
    assert local.num_prepared == 1
    moved = local.around(centre + [1.0, 0.0, 0.0])
    assert moved is not first and local.num_prepared == 2
    with pytest.raises(InputError, match='is the pose guess in the map'):
        local.around(centre + [100.0, 0.0, 0.0])


def test_a_local_map_crop_is_described_by_its_first_chain_and_then_kept(monkeypatch):
    """By default a crop holds its geometry only; the first registration that runs the feature
    chain describes it, later ones on the same crop reuse that; descriptors=True describes each
    crop at once. Both give the same answer."""
    pair = make_well_posed_pair(1)
    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'restrict'}))
    guess = pair.T_target_source.copy()
    guess[:3, 3] += [0.1, -0.1, 0.05]
    lazy = LocalMap(pair.target, registrar, radius=6.0)
    eager = LocalMap(pair.target, registrar, radius=6.0, descriptors=True)
    crop = lazy.around(guess[:3, 3])
    assert crop.features is None and eager.around(guess[:3, 3]).features is not None
    encoded = []
    encode = registrar._extractor.encode
    monkeypatch.setattr(registrar._extractor, 'encode',
                        lambda feats: encoded.append(len(feats.levels[0])) or encode(feats))
    first = registrar.register(pair.source, lazy.around(guess[:3, 3]),
                               init_T_target_source=guess)
    second = registrar.register(pair.source, lazy.around(guess[:3, 3]),
                                init_T_target_source=guess)
    assert encoded.count(len(crop.dense)) == 1, encoded   # the crop once, the source twice
    assert len(encoded) == 3
    reference = registrar.register(pair.source, eager.around(guess[:3, 3]),
                                   init_T_target_source=guess)
    for result in (first, second):
        np.testing.assert_array_equal(result.T_target_source, reference.T_target_source)
        assert result.accepted == reference.accepted


def test_registration_against_a_crop_of_a_tiled_map():
    """The room's map repeated on a grid: only the crop around the guess makes it unique."""
    pair = make_well_posed_pair(1)   # a view that constrains every direction
    span = np.ptp(pair.target, axis=0) + 2.0
    tiles = [pair.target + np.array([i * span[0], j * span[1], 0], np.float32)
             for i in range(3) for j in range(3)]
    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'restrict'}))
    guess = pair.T_target_source.copy()
    guess[:3, 3] += [0.1, -0.1, 0.05]
    # 6 m: about the depth camera range.
    local = LocalMap(np.vstack(tiles), registrar, radius=6.0)
    result = registrar.register(pair.source, local.around(guess[:3, 3]),
                                init_T_target_source=guess)
    rot, trans = relative_motion(pair.T_target_source, result.T_target_source)
    assert result.accepted and rot < 2.0 and trans < 0.1, (result.reason, rot, trans)
    # Without the crop, the eight other copies of the room are rivals as good as the truth.
    whole = Registrar().register(pair.source, np.vstack(tiles))
    assert not whole.accepted, whole.reason


def test_crop_wider_than_the_map_and_bad_centres(big_cloud):
    index = MapIndex(big_cloud, cell_size=2.0)
    # A box of more cells than the map occupies takes the occupied cells' path: the same sphere.
    for radius in (1000.0, 1e30):
        got = index.crop(np.zeros(3), radius)
        assert len(got) == len(big_cloud)
    for radius in (np.inf, np.nan, -1.0, 0.0):
        with pytest.raises(InputError, match='radius must be finite and > 0'):
            index.crop(np.zeros(3), radius)
    with pytest.raises(InputError, match='not a 4x4 pose: pass guess'):
        index.crop(np.eye(4), 3.0)
    with pytest.raises(InputError, match='3 finite coordinates'):
        index.crop(np.zeros(2), 3.0)


def test_a_guess_moved_in_place_leaves_the_cached_crop():
    """The README's ``local.around(guess[:3, 3])`` passes a view of the caller's pose: a loop
    that moves that pose in place must get the crop of its new place, not the first one
    forever (the cached centre was that view, and followed the guess)."""
    rng = np.random.default_rng(2)
    points = rng.uniform([0, 0, 0], [100, 100, 3], (60_000, 3))

    class Preparer:   # the crop itself stands for the prepared cloud
        def prepare(self, crop, name, descriptors):
            return np.array(crop)

    local = LocalMap(points, Preparer(), radius=8.0)
    guess = np.eye(4)
    guess[:3, 3] = [10.0, 10.0, 1.0]
    first = local.around(guess[:3, 3])
    guess[:3, 3] = [60.0, 60.0, 1.0]
    second = local.around(guess[:3, 3])
    assert local.num_prepared == 2 and second is not first
    np.testing.assert_allclose(second.mean(axis=0)[:2], [60.0, 60.0], atol=0.5)
    guess[:3, 3] += [20.0, 0.0, 0.0]
    third = local.around(guess[:3, 3])
    assert local.num_prepared == 3
    np.testing.assert_allclose(third.mean(axis=0)[:2], [80.0, 60.0], atol=0.5)
    # Still reused for a small move, in place or not.
    guess[:3, 3] += [0.5, 0.0, 0.0]
    assert local.around(guess[:3, 3]) is third and local.num_prepared == 3


def test_float64_markers_beyond_float32_are_refused_not_dropped(big_cloud):
    """A DBL_MAX (or 1e39) marker in a float64 cloud is refused with its count, as an FLT_MAX
    one is; it was cast to inf and dropped without a word."""
    from cross_pcr_ros.core.geometry import as_points

    cloud = np.vstack([big_cloud.astype(np.float64), [[1e39, 0.0, 0.0]],
                       [[0.0, -np.finfo(np.float64).max, 0.0]], [[np.nan, 0.0, 0.0]]])
    with pytest.raises(InputError, match='the map has 2 points more than 1e\\+06 m'):
        MapIndex(cloud)
    kept = as_points(cloud)
    assert len(kept) == len(big_cloud) + 2   # the NaN row is dropped, the markers kept
    assert np.isfinite(kept).all() and kept[-1, 1] == -np.finfo(np.float32).max
    with pytest.raises(InputError, match='2 points more than 1e\\+07 m'):
        Registrar().prepare(cloud)


def test_stray_points_far_away_are_refused_with_their_count(big_cloud):
    # Some tools mark invalid points with a huge finite value: its grid cell would overflow.
    strays = np.vstack([big_cloud, np.full((2, 3), 1e20, np.float32)])
    with pytest.raises(InputError, match='the map has 2 points more than 1e\\+06 m'):
        MapIndex(strays)


def test_local_map_reuse_distance_lies_within_the_radius():
    cloud = np.random.default_rng(0).uniform(-5, 5, (1000, 3)).astype(np.float32)
    registrar = Registrar(RegistrarConfig())
    for reuse in (6.0, 8.0, -0.1):
        with pytest.raises(InputError, match='reuse_distance must be at least 0 and less'):
            LocalMap(cloud, registrar, radius=6.0, reuse_distance=reuse)
    for reuse in (np.nan, '1', True):
        with pytest.raises(InputError, match='reuse_distance must be a finite number'):
            LocalMap(cloud, registrar, radius=6.0, reuse_distance=reuse)
    assert LocalMap(cloud, registrar, radius=6.0).reuse_distance == 1.5
    assert LocalMap(cloud, registrar, radius=6.0, reuse_distance=0.0).reuse_distance == 0.0


def test_local_map_radius_is_a_finite_positive_number():
    cloud = np.random.default_rng(0).uniform(-5, 5, (1000, 3)).astype(np.float32)
    registrar = Registrar(RegistrarConfig())
    # text and booleans are refused, not read as numbers ('6' used to raise a bare TypeError)
    for radius in ('6', True, None, np.inf, 10 ** 400):
        with pytest.raises(InputError, match='radius must be a finite number'):
            LocalMap(cloud, registrar, radius=radius)
    for radius in (0, -1.0):
        with pytest.raises(InputError, match='radius must be finite and > 0'):
            LocalMap(cloud, registrar, radius=radius)
    assert LocalMap(cloud, registrar, radius=np.float32(6)).radius == 6.0
    assert LocalMap(cloud, registrar, radius=6).radius == 6.0
    assert LocalMap(cloud, registrar, radius=np.array(6.0)).radius == 6.0   # a 0-d array


def test_a_point_on_a_cell_edge_and_the_sphere_is_cropped():
    # 4.2 = 6 x 0.7 lies on a cell edge: in float32 it fell into the next cell, beyond the
    # cells that the crop (in float64) looks in, though it lies inside the sphere.
    cell = 0.7
    points = np.array([[6 * cell, 0.05, 0.05], [6 * cell + 5, 3, 3], [6 * cell - 5, -3, -3]])
    centre = np.array([6 * cell - 2.5, 0.05, 0.05])
    stored = points[0].astype(np.float32).astype(np.float64)
    assert np.linalg.norm(stored - centre) < 2.5
    np.testing.assert_array_equal(MapIndex(points, cell_size=cell).crop(centre, 2.5),
                                  stored[None].astype(np.float32))


def test_a_float64_map_reaching_300_km_keeps_its_far_points_exact():
    # Two clusters 300 km apart in UTM: float32 about the median rounded the far one to 1.5 cm.
    rng = np.random.default_rng(2)
    near = rng.uniform(-20, 20, (2000, 3)) + [500_000.0, 4_500_000.0, 100.0]
    far = rng.uniform(-20, 20, (1000, 3)) + [800_000.0, 4_500_000.0, 100.0]
    cloud = np.vstack([near, far])
    index = MapIndex(cloud)
    for centre in (near[0], far[0]):
        got = index.crop(centre, 10.0)
        expected = cloud[np.linalg.norm(cloud - centre, axis=1) <= 10.0]
        key = lambda a: a[np.lexsort(a.T)]  # noqa: E731
        assert got.dtype == np.float64 and len(got) == len(expected) > 0
        np.testing.assert_allclose(key(got), key(expected), rtol=0, atol=1e-6)


def test_a_float64_crop_centre_is_not_rounded_to_float32():
    # 300 km out, float32 steps are 3.1 cm: a point 4.99 m from the centre of a 5 m sphere was
    # dropped when the centre was rounded so.
    rng = np.random.default_rng(4)
    centre = np.array([300_000.0123, 0.0, 0.0])
    cloud = np.vstack([rng.uniform(-5, 5, (1000, 3)),
                       centre + [[4.99, 0, 0], [-4.99, 0, 0], [5.01, 0, 0]]])
    got = MapIndex(cloud).crop(centre, 5.0)
    np.testing.assert_allclose(np.sort(got[:, 0]), centre[0] + np.array([-4.99, 4.99]),
                               rtol=0, atol=1e-6)
    # Integer coordinates are exact too: they take the float64 path.
    whole = np.vstack([rng.integers(-5, 5, (1000, 3)), [[300_003, 0, 0]]]).astype(np.int64)
    index = MapIndex(whole)
    assert index.points.dtype == np.float64
    np.testing.assert_array_equal(index.crop([300_000.0, 0.0, 0.0], 5.0), [[300_003, 0, 0]])


def test_crop_arguments_that_are_not_numbers_are_input_errors(big_cloud):
    index = MapIndex(big_cloud[:1000])
    for centre, radius in (('abc', 1.0), ((0.0, 0.0, 0.0), '1'), ((0.0, 0.0, 0.0), None)):
        with pytest.raises(InputError, match='crop'):
            index.crop(centre, radius)
    with pytest.raises(InputError, match='cell_size'):
        MapIndex(big_cloud[:1000], cell_size='2')


def test_the_crop_centre_is_where_the_guess_puts_the_frames_median_point():
    from scipy.spatial.transform import Rotation

    from cross_pcr_ros.core import crop_centre

    rng = np.random.default_rng(4)
    frame = rng.uniform(0, 1, (1000, 3)) + [0.0, 0.0, 3.0]   # ahead of the camera
    frame[::50] = np.nan
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('z', 30, degrees=True).as_matrix()
    T[:3, 3] = [5.0, -2.0, 1.0]
    middle = np.median(frame[np.isfinite(frame).all(axis=1)], axis=0)
    np.testing.assert_allclose(crop_centre(T, frame), T[:3, :3] @ middle + T[:3, 3])
    np.testing.assert_array_equal(crop_centre(T, None), T[:3, 3])
    np.testing.assert_array_equal(crop_centre(T, np.full((4, 3), np.nan)), T[:3, 3])


def test_the_crop_centre_leaves_out_markers_and_what_the_range_gate_drops():
    """A driver's FLT_MAX markers of missing returns are finite: in the median they moved the
    centre 0.3 m at a fifth of the points and out of the map past half of them."""
    from cross_pcr_ros.core import crop_centre

    rng = np.random.default_rng(5)
    frame = (rng.uniform(0, 1, (1000, 3)) + [0.0, 0.0, 3.0]).astype(np.float32)
    clean = np.median(frame.astype(np.float64), axis=0)
    marked = frame.copy()
    marked[rng.random(1000) < 0.6] = np.finfo(np.float32).max
    T = np.eye(4)
    T[:3, 3] = [5.0, -2.0, 1.0]
    kept = np.isfinite(marked).all(axis=1) & (marked[:, 0] < 1e30)
    np.testing.assert_allclose(crop_centre(T, marked),
                               np.median(marked[kept].astype(np.float64), axis=0) + T[:3, 3])
    assert np.linalg.norm(crop_centre(T, marked) - (clean + T[:3, 3])) < 0.1
    # The range gate the registration applies: only the points it keeps count.
    near = np.concatenate([frame, np.full((3000, 3), [0.0, 0.0, 0.2], np.float32)])
    gated = crop_centre(T, near, min_range=1.0)
    np.testing.assert_allclose(gated, clean + T[:3, 3])
    assert crop_centre(T, near)[2] < 1.5    # ungated, the near points win the median
    far = np.concatenate([frame, np.full((3000, 3), [0.0, 0.0, 30.0], np.float32)])
    np.testing.assert_allclose(crop_centre(T, far, max_range=10.0), clean + T[:3, 3])


def test_crop_centre_refuses_what_is_no_pose_or_no_frame():
    """A transposed (3, N) frame gave a wrong centre without a word; a 3x3 pose or (N, 2)
    points raised numpy's errors."""
    points = np.random.default_rng(0).uniform(-1, 1, (500, 3)) + [0.0, 0.0, 3.0]
    assert np.allclose(crop_centre(np.eye(4), points), np.median(points, axis=0), atol=0.1)
    for T, frame, match in ((np.eye(4), points.T, 'transposed'), (np.eye(3), points, '4x4|4, 4'),
                            (np.eye(4), points[:, :2], 'shape'),
                            (np.diag([2.0, 2, 2, 1]), points, 'rotation|orthonormal|rigid'),
                            (np.full((4, 4), np.nan), points, 'finite')):
        with pytest.raises(InputError, match=match):
            crop_centre(T, frame)


def test_a_cell_size_too_small_for_the_map_is_refused_not_one_cell():
    """Cell numbers past int64 (or past float64's units) put every point in one cell and
    every crop came back empty."""
    points = np.random.default_rng(1).uniform(-10, 10, (1000, 3))
    for cell_size in (1e-200, 5e-324):
        with pytest.raises(InputError, match='too many to index'):
            MapIndex(points, cell_size=cell_size)
    assert len(MapIndex(points, cell_size=0.5).crop(np.zeros(3), 3.0)) > 0
