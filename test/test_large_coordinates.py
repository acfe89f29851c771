"""Clouds with large coordinates (a map in UTM): registered about a local origin, in float64
where the input is, and float32 input that has already lost the millimetres refused."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core import InputError, Registrar
from cross_pcr_ros.core.geometry import as_local_points, as_points, LARGE_COORDINATE, translated
from cross_pcr_ros.core.localmap import MapIndex
from test_registrar import demo_pair, load_pair, needs_data, success  # noqa: F401

#: A UTM-like position (easting, northing, height) [m]: float32 spacing there is 0.5 m.
OFFSET = np.array([500_123.4, 4_500_567.8, 101.2])


def test_small_coordinates_are_left_exactly_as_before():
    rng = np.random.default_rng(0)
    points = rng.normal(scale=100.0, size=(1000, 3))
    points[5] = np.nan
    local, origin = as_local_points(points)
    assert not origin.any() and np.array_equal(local, as_points(points))
    assert np.array_equal(as_local_points(points.astype(np.float32))[0],
                          as_points(points.astype(np.float32)))


def test_large_float64_coordinates_keep_their_millimetres():
    rng = np.random.default_rng(1)
    points = rng.uniform(-20, 20, size=(5000, 3)) + OFFSET
    points[7] = np.inf
    local, origin = as_local_points(points)
    assert local.dtype == np.float32 and len(local) == 4999
    assert np.abs(local).max() < 25.0 and np.array_equal(origin, np.floor(origin))
    kept = np.delete(points, 7, axis=0)
    assert np.abs(local.astype(np.float64) + origin - kept).max() < 1e-5
    # Just beyond the threshold in float32 is still resolved well enough: taken about an origin.
    moderate = (rng.uniform(-5, 5, size=(100, 3)) + 2 * LARGE_COORDINATE).astype(np.float32)
    local, origin = as_local_points(moderate)
    assert origin.any() and np.abs(local).max() < 10.0


def test_a_few_stray_far_points_do_not_move_the_cloud():
    room = np.random.default_rng(6).uniform(-10, 10, size=(1000, 3))
    room[0] = [1e6, 0.0, 0.0]                       # one stray return
    local, origin = as_local_points(room)
    assert not origin.any() and np.array_equal(local, as_points(room))
    local, origin = as_local_points(room.astype(np.float32) + np.float32(0.0))
    assert not origin.any()                          # float32: not refused for one point
    with pytest.raises(InputError, match='looks transposed'):
        as_local_points((room + OFFSET).T)


def test_large_float32_coordinates_are_refused_with_the_resolution():
    points = (np.random.default_rng(2).uniform(-5, 5, size=(100, 3)) + OFFSET).astype(
        np.float32)
    with pytest.raises(InputError, match=r'float32 coordinates about .* 0\.5 m apart'):
        as_local_points(points)
    with pytest.raises(InputError, match='float32 coordinates'):
        Registrar().prepare(points)


def test_float16_coordinates_are_refused_where_they_are_coarse(tmp_path):
    """float16 never reaches the float32 limit (its largest value is 65504): a map 3000 m out
    in float16, 2 m between its values, was prepared without a word. Near the origin float16
    stays usable."""
    rng = np.random.default_rng(4)
    far = (rng.uniform(-5, 5, size=(100, 3)) + 3000.0).astype(np.float16)
    with pytest.raises(InputError, match=r'float16 coordinates up to .* 2 m apart'):
        as_local_points(far)
    with pytest.raises(InputError, match='float16 coordinates'):
        Registrar().prepare(far)
    # Read from a file, too (the readers made them float32 before any check).
    from cross_pcr_ros.data.io import read_point_cloud

    np.save(tmp_path / 'far16.npy', far)
    with pytest.raises(InputError, match=r'far16.npy has float16 coordinates up to .* 2 m apart'):
        read_point_cloud(tmp_path / 'far16.npy')
    near = rng.uniform(-5, 5, size=(100, 3)).astype(np.float16)
    np.save(tmp_path / 'near16.npy', near)
    assert read_point_cloud(tmp_path / 'near16.npy').dtype == np.float32
    local, origin = as_local_points(near)
    np.testing.assert_array_equal(local, near.astype(np.float32))
    assert not origin.any()


def test_map_index_crops_a_utm_map_in_its_own_coordinates():
    rng = np.random.default_rng(3)
    points = rng.uniform(-30, 30, size=(20000, 3)) + OFFSET
    index = MapIndex(points, cell_size=4.0)
    centre = OFFSET + [3.0, -2.0, 0.5]
    crop = index.crop(centre, 6.0)
    expected = points[np.linalg.norm(points - centre, axis=1) <= 6.0]
    assert crop.dtype == np.float64 and len(crop) == len(expected) > 50
    np.testing.assert_allclose(np.sort(crop, axis=0), np.sort(expected, axis=0), atol=1e-5)


@needs_data
def test_a_utm_map_registers_as_at_the_origin(demo_pair):  # noqa: F811
    source, target, gt = demo_pair
    registrar = Registrar()
    near = registrar.register(source, target)
    utm = target.astype(np.float64) + OFFSET
    prepared = registrar.prepare(utm)
    assert prepared.origin.any()
    far = registrar.register(source, prepared)
    gt_utm = translated(gt, OFFSET)
    assert near.accepted and far.accepted, (near.reason, far.reason)
    assert success(far, gt_utm) and success(near, gt)   # this pair: 1.3 deg, 0.09 m
    # The same answer, moved by the offset (the local origin only changes float32 rounding).
    assert success(far, translated(near.T_target_source, OFFSET), 0.5, 0.01)
    # Correspondences come back in the map's frame, in float64.
    ends = far.correspondences_target
    assert ends.dtype == np.float64
    moved = far.correspondences_source @ far.T_target_source[:3, :3].T + far.T_target_source[
        :3, 3]
    inliers = far.inlier_mask
    limit = registrar.config.acceptance.inlier_distance * registrar.config.pyramid.voxel_size
    assert np.median(np.linalg.norm(moved - ends, axis=1)[inliers]) < limit

    # Tracking from a guess in UTM, and a source height measured in the map's frame: as at
    # the origin, and at the pose the chain found (the guess is 4.4 deg and 0.17 m from it; the
    # tracked answer 0.01 deg and 1 mm, given gravity and the height 1e-5 deg).
    guess = gt.copy()
    guess[:3, :3] = Rotation.from_euler('z', 4.0, degrees=True).as_matrix() @ guess[:3, :3]
    guess[:3, 3] += [0.08, -0.05, 0.03]
    tracker = registrar.replace(**{'prior.mode': 'track'})
    gravity = gt[:3, :3].T @ np.array([0.0, 0.0, -1.0])   # the target's down, source frame
    for run in (lambda cloud, offset: tracker.register(
                    source, cloud, init_T_target_source=translated(guess, offset)),
                lambda cloud, offset: registrar.register(
                    source, cloud, gravity_source=gravity,
                    source_height=float(gt[2, 3] + offset[2]))):
        at_origin, in_utm = run(target, np.zeros(3)), run(prepared, OFFSET)
        assert at_origin.accepted and in_utm.accepted, (at_origin.reason, in_utm.reason)
        assert success(in_utm, gt_utm)
        assert success(at_origin, near.T_target_source, 0.2, 0.01)
        assert success(in_utm, translated(at_origin.T_target_source, OFFSET), 0.5, 0.01)


@needs_data
def test_a_source_in_utm_is_refused(demo_pair):  # noqa: F811
    source, target, _ = demo_pair
    with pytest.raises(InputError, match='sensor frame'):
        Registrar().register(source.astype(np.float64) + OFFSET, target)


@pytest.mark.parametrize('suffix', ['.npy', '.txt'])
def test_files_keep_float64_utm_coordinates(tmp_path, suffix):
    from cross_pcr_ros.data.io import read_point_cloud

    points = np.random.default_rng(4).uniform(-5, 5, size=(200, 3)) + OFFSET
    path = tmp_path / f'map{suffix}'
    if suffix == '.npy':
        np.save(path, points)
    else:
        np.savetxt(path, points, fmt='%.6f')
    read = read_point_cloud(path)
    assert read.dtype == np.float64
    np.testing.assert_allclose(read, points, atol=1e-6)
    small = tmp_path / f'small{suffix}'
    (np.save(small, points - OFFSET) if suffix == '.npy'
     else np.savetxt(small, points - OFFSET, fmt='%.6f'))
    assert read_point_cloud(small).dtype == np.float32   # as before


PCD_DOUBLE = """# .PCD v0.7
VERSION 0.7
FIELDS x y z
SIZE 8 8 8
TYPE F F F
COUNT 1 1 1
WIDTH 2
HEIGHT 1
VIEWPOINT 0 0 0 1 0 0 0
POINTS 2
DATA ascii
500123.4567 4500567.8912 101.2345
500124.4567 4500568.8912 102.2345
"""
PLY_DOUBLE = """ply
format ascii 1.0
element vertex 2
property double x
property double y
property double z
end_header
500123.4567 4500567.8912 101.2345
500124.4567 4500568.8912 102.2345
"""


@pytest.mark.parametrize('suffix, text', [('.pcd', PCD_DOUBLE), ('.ply', PLY_DOUBLE)])
def test_double_fields_of_pcd_and_ply_keep_utm_coordinates(tmp_path, suffix, text):
    from cross_pcr_ros.data.io import read_point_cloud

    path = tmp_path / f'map{suffix}'
    path.write_text(text)
    read = read_point_cloud(path)
    assert read.dtype == np.float64
    np.testing.assert_allclose(read, [[500123.4567, 4500567.8912, 101.2345],
                                      [500124.4567, 4500568.8912, 102.2345]], atol=1e-9)


@needs_data
def test_evaluate_downsamples_a_utm_target_about_its_origin(demo_pair, tmp_path):  # noqa: F811
    from cross_pcr_ros.evaluation.evaluate import evaluate, Pair

    source, target, gt = demo_pair
    np.save(tmp_path / 'src.npy', source)
    np.save(tmp_path / 'tgt.npy', target.astype(np.float64) + OFFSET)
    pair = Pair('utm', tmp_path / 'src.npy', tmp_path / 'tgt.npy', translated(gt, OFFSET))
    report = evaluate([pair], Registrar(), target_voxel=0.05)
    (record,) = report.cross_pcr.records
    assert record.T_target_source is not None, record.reason   # not refused as float32
    assert record.rotation_error_deg < 5.0 and record.translation_error < 0.2, record


def test_the_range_gate_of_a_far_cloud_is_measured_from_its_frames_origin():
    """prepare(apply_range_gate=True) gates by the distance from the cloud's frame origin, not
    from the local origin a UTM cloud is kept about: a map 4500 km out has no point within
    3 m of its frame's origin."""
    from cross_pcr_ros.core import RegistrarConfig

    rng = np.random.default_rng(3)
    cloud = rng.uniform(-4, 4, (20_000, 3)) + [500_000.0, 4_500_000.0, 100.0]
    registrar = Registrar(RegistrarConfig().replace(**{'pyramid.max_range': 3.0}))
    with pytest.raises(InputError, match='outside pyramid.min_range / max_range'):
        registrar.prepare(cloud, apply_range_gate=True)
    assert registrar.prepare(cloud).num_input_points == len(cloud)
