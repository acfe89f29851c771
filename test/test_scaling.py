"""The scaling benchmark: a tiny sweep end to end, the memory sampler, the tiled map."""

import importlib.util
import json
import math

import numpy as np
import pytest

from cross_pcr_ros.cli import main
from cross_pcr_ros.core import RegistrarConfig
from cross_pcr_ros.evaluation import scaling


def test_tiled_map_repeats_the_room_on_a_grid():
    room = np.random.default_rng(0).uniform(0, 4, (1000, 3)).astype(np.float32)
    big = scaling._tiled_map(room, 4500)
    assert big.shape == (4500, 3)
    np.testing.assert_array_equal(big[:1000], room)
    # The second tile is the room shifted by its extent plus 1 m along one axis, plus jitter.
    shift = big[1000:2000] - room
    assert np.allclose(np.median(shift, axis=0), [0, np.ptp(room[:, 1]) + 1.0, 0], atol=0.01)


def test_cli_tiny_sweep_writes_the_report(tmp_path, capsys, monkeypatch):
    from cross_pcr_ros.evaluation import baselines

    voxels = []
    real_ransac = baselines.fpfh_ransac

    def recording_ransac(*args, voxel_size, **kwargs):
        voxels.append(voxel_size)
        return real_ransac(*args, voxel_size=voxel_size, **kwargs)

    monkeypatch.setattr(baselines, 'fpfh_ransac', recording_ransac)
    code = main(['scaling', '--output-dir', str(tmp_path), '--source-sizes', '3000,12000',
                 '--map-sizes', '100000', '--repeats', '1', '--backends', 'learned',
                 '--rivals', 'decoded,track,global,fpfh_ransac,fpfh_ransac_equal'])
    assert code == 0
    out = capsys.readouterr().out
    assert 'map_crop' in out and 'wrote' in out
    report = json.loads((tmp_path / 'scaling.json').read_text())
    sweeps = {p['sweep'] for p in report['points']}
    assert sweeps == {'source', 'map_crop', 'map_crop_track', 'map_whole', 'backend', 'rival'}
    # Tracking against a fresh crop: the same crop, the answer as near the truth.
    crops = {p['sweep']: p for p in report['points'] if p['sweep'].startswith('map_crop')}
    assert crops['map_crop_track']['extra']['crop_points'] == \
        crops['map_crop']['extra']['crop_points'] > 0
    assert crops['map_crop_track']['accepted'] == 1
    # The crop is centred where the guess puts the frame's median point, as the node centres
    # it (not at the camera: a depth frame lies ahead of it), counted here by brute force.
    from cross_pcr_ros.data.synthetic import make_well_posed_pair
    pair = make_well_posed_pair(scaling.DEFAULT_SEED)
    guess = scaling._perturbed(pair.T_target_source, rotation_deg=10.0, translation=0.2,
                               seed=scaling.DEFAULT_SEED)
    middle = guess[:3, :3] @ np.median(pair.source, axis=0) + guess[:3, 3]
    big = scaling._tiled_map(pair.target, 100_000).astype(np.float64)
    inside = np.linalg.norm(big - middle, axis=1) <= scaling.DEFAULT_CROP_RADIUS
    assert crops['map_crop']['extra']['crop_points'] == pytest.approx(inside.sum(), abs=5)
    at_camera = np.linalg.norm(big - guess[:3, 3], axis=1) <= scaling.DEFAULT_CROP_RADIUS
    assert at_camera.sum() != inside.sum()
    assert "## Map size, cropped about the frame's middle under the guess, tracking" in \
        (tmp_path / 'scaling.md').read_text()
    # The learned backend on the largest source (without torch it is reported as not
    # measured); an unknown one is reported, not dropped.
    unavailable = report['settings']['unavailable_backends']
    if importlib.util.find_spec('torch') is None:
        assert 'learned' in unavailable and 'torch' in unavailable['learned']
    else:
        (learned,) = [p for p in report['points'] if p['sweep'] == 'backend']
        assert learned['label'] == 'learned' and learned['size'] == 12000
        assert '| learned | 12,000 |' in (tmp_path / 'scaling.md').read_text()
    for p in report['points']:
        assert p['latency_s'] > 0
        if p['sweep'] != 'rival':
            # A guess 0.2 m / 10 deg off: every run ends near the truth.
            assert p['translation_error_m'] < 0.1, p
    # The rivals ran on the largest source; an unknown one is reported, not dropped.
    rivals = {p['label']: p for p in report['points'] if p['sweep'] == 'rival'}
    assert rivals['global']['size'] == 12000
    # From the message: the same frame decoded inside the timing ends where the chain does.
    if importlib.util.find_spec('sensor_msgs') is None:
        assert 'decoded' in report['settings']['unavailable_rivals']
    else:
        assert rivals['decoded']['size'] == 12000
        assert rivals['decoded']['translation_error_m'] < 0.1
    # Tracking from the same guess ends near the truth, as the chain does.
    assert rivals['track']['size'] == 12000 and rivals['track']['translation_error_m'] < 0.1
    if importlib.util.find_spec('open3d') is None:
        assert 'fpfh_ransac' in report['settings']['unavailable_rivals']
    else:
        ransac = rivals['fpfh_ransac']
        assert ransac['size'] == 12000 and ransac['accepted'] == 0
        assert np.isfinite(ransac['rotation_error_deg'])
        # The same RANSAC at the benchmark's camera-vs-LiDAR voxel, then at the registrar's.
        assert voxels == [scaling.RIVAL_VOXEL, RegistrarConfig().pyramid.voxel_size]
        assert report['settings']['registrar_voxel_m'] == RegistrarConfig().pyramid.voxel_size
        assert rivals['fpfh_ransac_equal']['accepted'] == 0
        assert "| Open3D FPFH + RANSAC, 100k iterations, at this registrar's voxel | 12,000 |" \
            in (tmp_path / 'scaling.md').read_text()
    md = (tmp_path / 'scaling.md').read_text()
    assert '| 12,000 |' in md
    # The stage profile of the largest source adds up to (at most) its total, but for the
    # two stages that may run beside others (each of them within the total).
    profile = report['profile_ms']
    beside = {'guess_refinement', 'refinement'}
    stages = sum(v for k, v in profile.items() if k != 'total' and k not in beside)
    assert 0 < stages <= profile['total'] * 1.01
    assert all(profile.get(k, 0.0) <= profile['total'] for k in beside)
    assert '| prepare_source |' in md
    assert '| fpfh | 12,000 |' in md
    assert '| this registrar from the guess | 12,000 |' in md
    assert '| this registrar, no guess | 12,000 |' in md
    assert '| this registrar tracking from the guess (`prior.mode=track`) | 12,000 |' in md


@pytest.mark.parametrize('bad', ['--repeats=0', '--source-sizes=abc', '--map-sizes=5'])
def test_cli_rejects_bad_options(bad, tmp_path, capsys):
    assert main(['scaling', '--output-dir', str(tmp_path), bad]) == 2


def test_frame_message_is_the_frame_a_camera_sends():
    pytest.importorskip('sensor_msgs')
    from cross_pcr_ros.ros.pointcloud2 import pointcloud2_to_xyz

    points = np.random.default_rng(3).uniform(-2, 2, (1000, 3)).astype(np.float32)
    message = scaling._frame_message(points)
    assert (message.height, message.width, message.point_step) == (480, 640, 16)
    assert {f.name for f in message.fields} == {'x', 'y', 'z', 'rgb'} and not message.is_dense
    np.testing.assert_array_equal(pointcloud2_to_xyz(message, drop_origin=True), points)
    with pytest.raises(ValueError):
        scaling._frame_message(np.zeros((10, 3)), width=3, height=3)


@pytest.mark.parametrize('option, value, match', [
    ('--rivals', 'track,bogus', "--rivals: unknown 'bogus'"),
    ('--backends', 'nonsense', "--backends: unknown 'nonsense'"),
])
def test_unknown_names_are_refused_before_the_sweeps(capsys, tmp_path, option, value, match):
    assert main(['scaling', '--output-dir', str(tmp_path), option, value]) == 2
    assert match in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_the_library_reports_unknown_names_instead_of_dropping_them():
    report = scaling.run_scaling(source_sizes=(3000,), map_sizes=(), repeats=1,
                                 backends=('nonsense',), rivals=('bogus',))
    assert 'nonsense' in report.settings['unavailable_backends']
    assert 'bogus' in report.settings['unavailable_rivals']
    md = scaling.format_markdown(report, None)
    assert '| nonsense | - | not measured:' in md   # reported, not dropped
    assert '| bogus | - | not measured: unknown' in md


def test_a_repeat_that_raised_does_not_fail_a_point_most_repeats_got_right():
    right = [(1.0, 50.0, 0.3, 0.01, True), (1.2, 52.0, 0.5, 0.02, True)]
    raised = (0.4, 40.0, math.nan, math.nan, False)
    point = scaling._point('source', 300_000, right + [raised])
    assert point.rotation_error_deg == pytest.approx(0.5) and point.translation_error_m == \
        pytest.approx(0.02)
    assert point.accepted == 2 and point.repeats == 3
    # Most repeats raising, or one right among a wrong and a raising one: not right.
    point = scaling._point('source', 300_000, right[:1] + [raised, raised])
    assert math.isnan(point.rotation_error_deg) and math.isnan(point.translation_error_m)
    wrong = (1.1, 50.0, 25.0, 0.5, False)
    point = scaling._point('source', 300_000, right[:1] + [wrong, raised])
    assert point.rotation_error_deg == pytest.approx(25.0)
    assert point.translation_error_m == pytest.approx(0.5)


def test_right_counts_the_repeats_right_on_their_own():
    """Medians of RE and TE taken apart can come from two repeats: (2 deg, 0.2 m) reads right
    though only one of these three repeats is."""
    runs = [(1.0, 50.0, 1.0, 5.0, False), (1.0, 50.0, 20.0, 0.1, False),
            (1.0, 50.0, 2.0, 0.2, False)]
    point = scaling._point('rival', 274_411, runs, label='fpfh_ransac')
    assert (point.rotation_error_deg, point.translation_error_m) == (2.0, 0.2)
    assert point.right == 1 and point.repeats == 3


def test_growth_is_the_least_squares_log_log_slope_through_every_size():
    def point(size, latency):
        return scaling.Point('source', size, latency, 1.0, 0.1, 0.01, 1, 1)

    # Linear time: slope 1. Otherwise the fit through every point, not the ends' ratio.
    linear = scaling.ScalingReport([point(n, 1e-5 * n) for n in (1000, 10_000, 100_000)], {}, {})
    assert linear.growth('source') == pytest.approx(1.0)
    bump = scaling.ScalingReport([point(1000, 1.0), point(10_000, 4.0), point(100_000, 1.0)],
                                 {}, {})
    expected = np.polyfit(np.log([1000, 10_000, 100_000]), np.log([1.0, 4.0, 1.0]), 1)[0]
    assert bump.growth('source') == pytest.approx(expected) == pytest.approx(0.0)
    steep = scaling.ScalingReport([point(1000, 1.0), point(10_000, 4.0), point(100_000, 4.0)],
                                  {}, {})
    assert steep.growth('source') == pytest.approx(
        np.polyfit(np.log([1e3, 1e4, 1e5]), np.log([1.0, 4.0, 4.0]), 1)[0])
    assert math.isnan(scaling.ScalingReport([point(1000, 1.0)], {}, {}).growth('source'))
