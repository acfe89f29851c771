"""The ``cross-pcr`` command line, through ``main(argv)``.

Plumbing tests use a fake registrar; the end-to-end tests run the real one on the shared pairs.
"""

import json
import math
import os
from pathlib import Path
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
import yaml

import cross_pcr_ros.core
from cross_pcr_ros import cli
from cross_pcr_ros.core import RegistrarConfig, RegistrationResult
from cross_pcr_ros.core.config import leaf_specs
from cross_pcr_ros.core.errors import InputError, RegistrationError
from cross_pcr_ros.core.geometry import relative_motion
from cross_pcr_ros.data.io import read_point_cloud, read_point_cloud_fields, read_transform
from cross_pcr_ros.evaluation import metrics
from cross_pcr_ros.evaluation.evaluate import load_manifest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / 'shared' / 'data'
DEMO = DATA / '3dmatch' / 'geotransformer_demo'
needs_data = pytest.mark.skipif(not (DATA / 'manifest.json').is_file(),
                                reason='shared data folder not found')

RESULT_KEYS = {'T_target_source', 'fitness', 'inlier_rmse', 'num_correspondences', 'num_inliers',
               'accepted', 'reason', 'timings_ms', 'alternatives'}
RECORD_KEYS = {'name', 'method', 'T_target_source', 'rotation_error_deg', 'translation_error',
               'rmse', 'inlier_ratio', 'num_correspondences', 'accepted', 'reason', 'success',
               'time_s'}
SUMMARY_KEYS = {'num_pairs', 'num_successes', 'registration_recall', 'inlier_ratio',
                'feature_matching_recall', 'rotation_error_deg', 'translation_error',
                'median_time_s', 'num_accepted', 'acceptance_precision',
                'num_accepted_right'}


# -- fixtures -------------------------------------------------------------------------------------
def _gt():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', [10.0, -20.0, 30.0], degrees=True).as_matrix()
    T[:3, 3] = [0.4, -0.2, 1.0]
    return T


class FakeRegistrar:
    """Stands in for the core registrar: answers ``T`` with 7 inlier and 3 outlier matches."""

    T = _gt()
    accepted = True
    fail = False
    calls = []

    def __init__(self, config=None):
        self.config = config

    def register(self, source, target, *, init_T_target_source=None, gravity_source=None,
                 source_height=None):
        type(self).calls.append({'config': self.config, 'source': source, 'target': target,
                                 'init': init_T_target_source, 'gravity': gravity_source,
                                 'height': source_height})
        if self.fail:
            raise RegistrationError('too few points')
        src = np.asarray(source[:10], dtype=np.float32)
        tgt = metrics.transform_points(_gt(), src).astype(np.float32)
        tgt[7:] += 1.0
        return RegistrationResult(
            T_target_source=np.array(self.T), fitness=0.7, inlier_rmse=0.01,
            correspondence_set=np.stack([np.arange(10), np.arange(10)], axis=1),
            source_points=src, target_points=tgt,
            inlier_mask=np.arange(10) < 7, num_hypotheses=5, score=0.6,
            accepted=self.accepted, reason='ok' if self.accepted else 'ambiguous',
            timings_ms={'total': 12.5})


@pytest.fixture
def fake(monkeypatch):
    FakeRegistrar.calls = []
    monkeypatch.setattr(cross_pcr_ros.core, 'Registrar', FakeRegistrar)
    return FakeRegistrar


@pytest.fixture
def clouds(tmp_path):
    rng = np.random.default_rng(0)
    source = rng.uniform(-1.0, 1.0, size=(500, 3)).astype(np.float32)
    target = metrics.transform_points(_gt(), source).astype(np.float32)
    np.save(tmp_path / 'source.npy', source)
    np.save(tmp_path / 'target.npy', target)
    return tmp_path / 'source.npy', tmp_path / 'target.npy'


def _run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _user_error(capsys, *argv, match):
    code, out, err = _run(capsys, *argv)
    assert code == 2, (out, err)
    assert 'Traceback' not in err
    lines = err.strip().splitlines()
    assert lines and match in lines[-1], err
    return lines[-1]


# -- basics ---------------------------------------------------------------------------------------
def test_help_and_version(capsys):
    code, out, _ = _run(capsys, '--help')
    assert code == 0
    for command in ('register', 'evaluate', 'config'):
        assert command in out
    code, out, _ = _run(capsys, '--version')
    assert code == 0 and out.startswith('cross-pcr ')
    code, _, err = _run(capsys)
    assert code == 2 and 'usage' in err


def test_import_and_help_stay_light():
    code = ('import sys\n'
            'from cross_pcr_ros import cli\n'
            'assert cli.main(["register", "--help"]) == 0\n'
            'heavy = [m for m in ("torch", "open3d", "rclpy") if m in sys.modules]\n'
            'assert not heavy, heavy\n')
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, '-c', code], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def test_baseline_names_match_the_registry():
    from cross_pcr_ros.evaluation.baselines import BASELINES

    assert cli.BASELINE_NAMES == tuple(BASELINES)


@pytest.mark.parametrize('text, key, value', [
    ('sparse.top_k=1', 'sparse.top_k', 1),
    ('pyramid.voxel_size=0.1', 'pyramid.voxel_size', 0.1),
    ('dense.enabled=false', 'dense.enabled', False),
    ('refinement.method=none', 'refinement.method', 'none'),
    ('sparse.second_order=off', 'sparse.second_order', 'off'),
    ('acceptance.max_ambiguity=1', 'acceptance.max_ambiguity', 1),
    ('features.device=cuda:0', 'features.device', 'cuda:0'),
    ('a.b=x=y', 'a.b', 'x=y'),
    (' seed = 3', 'seed', 3),
    # Numbers as a ROS parameter file reads them (rcl): no base 60, no '_' digits, no 0b or
    # 0o; a leading 0 is octal and 0x hexadecimal, as C's strtol reads them.
    ('search.yaw_steps=1:20', 'search.yaw_steps', '1:20'),
    ('seed=1_000', 'seed', '1_000'),
    ('seed=0b101', 'seed', '0b101'),
    ('seed=0o17', 'seed', '0o17'),
    ('seed=010', 'seed', 8),
    ('seed=-0x1f', 'seed', -31),
    ('acceptance.tau=1e-2', 'acceptance.tau', 0.01),
])
def test_set_values_parse_as_yaml_scalars(text, key, value):
    assert cli._parse_override(text) == (key, value)


# -- register -------------------------------------------------------------------------------------
def test_register_writes_result_and_correspondences(capsys, fake, clouds, tmp_path):
    out_json = tmp_path / 'out' / 'result.json'
    corr = tmp_path / 'out' / 'corr.ply'
    code, out, err = _run(capsys, 'register', *clouds, '--output', out_json,
                          '--correspondences', corr)
    assert code == 0, err
    assert out.count('\n') == 1 and out.startswith('RegistrationResult(accepted')
    result = json.loads(out_json.read_text())
    assert RESULT_KEYS <= set(result)
    assert np.allclose(result['T_target_source'], fake.T)
    assert np.array(result['T_target_source']).shape == (4, 4)
    assert (result['num_correspondences'], result['num_inliers']) == (10, 7)
    assert result['accepted'] is True and result['reason'] == 'ok'
    assert result['timings_ms'] == {'total': 12.5}
    # Both ends of each correspondence in the target frame, inliers green, outliers red.
    fields = read_point_cloud_fields(corr)
    assert fields.xyz.shape == (20, 3)
    assert fields.colors is not None
    green = (fields.colors[:, 1] > 150) & (fields.colors[:, 0] < 50)
    red = (fields.colors[:, 0] > 150) & (fields.colors[:, 1] < 50)
    assert green.sum() == 14 and red.sum() == 6
    source = np.load(clouds[0])[:10]
    mapped = metrics.transform_points(fake.T, source)
    assert np.allclose(fields.xyz[:7], mapped[:7], atol=1e-5)
    assert np.allclose(fields.xyz[10:17], mapped[:7], atol=1e-5)


def test_register_passes_config_overrides_and_init(capsys, fake, clouds, tmp_path):
    config = tmp_path / 'config.yaml'
    config.write_text('pyramid:\n  voxel_size: 0.1\nsparse:\n  top_k: 5\n')
    init = tmp_path / 'init.txt'
    np.savetxt(init, _gt())
    code, _, err = _run(capsys, 'register', *clouds, '--config', config,
                        '--set', 'sparse.top_k=1', '--set', 'refinement.method=none',
                        '--init', init, '-v')
    assert code == 0, err
    call = fake.calls[-1]
    assert call['config'].pyramid.voxel_size == 0.1
    assert call['config'].sparse.top_k == 1
    assert call['config'].refinement.method == 'none'
    assert np.allclose(call['init'], _gt())
    assert call['source'].shape == (500, 3)
    assert call['gravity'] is None


def test_register_passes_gravity(capsys, fake, clouds):
    code, _, err = _run(capsys, 'register', *clouds, '--gravity', '0,1,-0.1')
    assert code == 0, err
    assert fake.calls[-1]['gravity'] == (0.0, 1.0, -0.1)
    for bad in ('0,0,0', '1,2', 'nan,0,1', 'a,b,c'):
        code, _, err = _run(capsys, 'register', *clouds, '--gravity', bad)
        assert code == 2 and '--gravity' in err
    assert fake.calls[-1]['height'] is None
    # A negative first component, as an IMU's down often has, with or without '='.
    for argv in (['--gravity', '-0.1,0.99,0.05'], ['--gravity=-0.1,0.99,0.05']):
        code, _, err = _run(capsys, 'register', *clouds, *argv)
        assert code == 0, err
        assert fake.calls[-1]['gravity'] == (-0.1, 0.99, 0.05)


def test_a_result_is_the_next_runs_guess(capsys, fake, clouds, tmp_path):
    """register's result.json as --init of the next registration (it was refused as rows of
    the wrong width)."""
    result = tmp_path / 'result.json'
    code, _, err = _run(capsys, 'register', *clouds, '-o', result)
    assert code == 0, err
    code, _, err = _run(capsys, 'register', *clouds, '--init', result)
    assert code == 0, err
    np.testing.assert_allclose(fake.calls[-1]['init'], _gt(), atol=1e-12)


def test_outputs_that_are_one_file_or_an_input_are_refused(capsys, fake, clouds, tmp_path):
    source, target = clouds
    out = tmp_path / 'out.json'
    _user_error(capsys, 'register', source, target, '-o', out, '--correspondences',
                tmp_path / '.' / 'out.json', match='--output and --correspondences are the same')
    _user_error(capsys, 'register', source, target, '--correspondences', source,
                match='--correspondences is the source')
    _user_error(capsys, 'calibrate', source, '-t', target, '-o', out, '--results', out,
                match='--output and --results are the same file')
    _user_error(capsys, 'calibrate', source, '-t', target, '-o', target,
                match='--output is a recording')
    # The extrinsic is YAML: under another extension --init could not read it back.
    _user_error(capsys, 'calibrate', source, '-t', target, '-o', tmp_path / 'ext.json',
                match="unknown extension '.json'")
    assert not fake.calls and not out.exists()
    # Nor --config, nor evaluate's manifest or a file of its pairs: each run used to end
    # with the input replaced by the report.
    config = tmp_path / 'my.yaml'
    config.write_text('seed: 3\n')
    _user_error(capsys, 'register', source, target, '--config', config, '-o', config,
                match='--output is --config')
    _user_error(capsys, 'calibrate', source, '-t', target, '--config', config, '--results',
                config, match='--results is --config')
    manifest = _manifest(tmp_path, clouds)
    before = manifest.read_bytes()
    _user_error(capsys, 'evaluate', manifest, '-o', manifest, match='--output is the manifest')
    _user_error(capsys, 'evaluate', manifest, '-o', source,
                match='--output is a file of pair relative')
    _user_error(capsys, 'evaluate', manifest, '-o', tmp_path / 'gt.txt',
                match='--output is a file of pair')
    _user_error(capsys, 'evaluate', manifest, '--ablation', '-o', target,
                match='--output is a file of pair')
    assert not fake.calls and manifest.read_bytes() == before
    assert config.read_text() == 'seed: 3\n'
    # A symlink loop in an output's folder is the write's error, a message and not a trace.
    loop = tmp_path / 'loop'
    loop.symlink_to(loop)
    code, _, err = _run(capsys, 'register', source, target, '-o', loop / 'x.json')
    assert code == 2 and 'Traceback' not in err and 'loop' in err, err
    np.testing.assert_array_equal(np.load(source).shape, (500, 3))   # untouched


def test_register_crops_the_target_around_the_guess(capsys, fake, clouds, tmp_path):
    _, target = clouds
    points = np.load(target)
    init = tmp_path / 'init.txt'
    np.savetxt(init, _gt())
    code, _, err = _run(capsys, 'register', *clouds, '--init', init, '--crop-radius', '1.0')
    assert code == 0, err
    cropped = np.asarray(fake.calls[-1]['target'])
    # About where the guess puts the source's median point, as the node crops (not about the
    # source origin, the camera).
    middle = _gt()[:3, :3] @ np.median(np.load(clouds[0]), axis=0) + _gt()[:3, 3]
    inside = np.linalg.norm(points - middle, axis=1) <= 1.0
    at_origin = np.linalg.norm(points - _gt()[:3, 3], axis=1) <= 1.0
    assert 3 <= len(cropped) == inside.sum() < len(points) and inside.sum() != at_origin.sum()
    np.testing.assert_array_equal(np.sort(cropped, axis=0), np.sort(points[inside], axis=0))
    _user_error(capsys, 'register', *clouds, '--crop-radius', '1.0',
                match='--crop-radius needs --init')
    far = _gt()
    far[:3, 3] += 100.0
    np.savetxt(init, far)
    _user_error(capsys, 'register', *clouds, '--init', init, '--crop-radius', '1.0',
                match='is the guess in the target?')
    code, _, err = _run(capsys, 'register', *clouds, '--init', init, '--crop-radius', '-1')
    assert code == 2 and '--crop-radius' in err


def test_register_passes_a_height_with_gravity_only(capsys, fake, clouds):
    code, _, err = _run(capsys, 'register', *clouds, '--gravity', '0,1,0', '--height', '1.25')
    assert code == 0, err
    assert fake.calls[-1]['height'] == 1.25 and fake.calls[-1]['gravity'] == (0.0, 1.0, 0.0)
    _user_error(capsys, 'register', *clouds, '--height', '1.25', match='--height needs --gravity')
    for bad in ('nan', 'inf', 'high'):
        code, _, err = _run(capsys, 'register', *clouds, '--gravity', '0,1,0', '--height', bad)
        assert code == 2 and '--height' in err


def test_rejected_registration_still_exits_zero(capsys, fake, clouds, tmp_path):
    fake.accepted = False
    try:
        code, out, _ = _run(capsys, 'register', *clouds, '-o', tmp_path / 'r.json')
    finally:
        fake.accepted = True
    assert code == 0
    assert 'rejected: ambiguous' in out
    assert json.loads((tmp_path / 'r.json').read_text())['accepted'] is False


def test_register_bad_inputs_exit_2(capsys, fake, clouds, tmp_path):
    source, target = clouds
    _user_error(capsys, 'register', tmp_path / 'nope.ply', target, match='not found')
    _user_error(capsys, 'register', source, target, '--set', 'sparse.nope=1',
                match='sparse.nope')
    _user_error(capsys, 'register', source, target, '--set', 'sparse.top_k=many',
                match='sparse.top_k')
    _user_error(capsys, 'register', source, target, '--set', 'sparse.top_k', match='KEY=VALUE')
    _user_error(capsys, 'register', source, target, '--config', tmp_path / 'none.yaml',
                match='not found')
    bad_config = tmp_path / 'bad.yaml'
    bad_config.write_text('pyramid:\n  voxel_sise: 0.1\n')
    _user_error(capsys, 'register', source, target, '--config', bad_config,
                match='pyramid.voxel_sise')
    three = tmp_path / 'three.txt'
    np.savetxt(three, np.eye(3))
    _user_error(capsys, 'register', source, target, '--init', three, match='--init')
    scaled = tmp_path / 'scaled.txt'
    np.savetxt(scaled, np.diag([2.0, 2.0, 2.0, 1.0]))
    _user_error(capsys, 'register', source, target, '--init', scaled, match='scaled.txt')
    garbage = tmp_path / 'garbage.txt'
    garbage.write_text('1 2 3 4\nfour rows of\nnumbers please\n!\n')
    _user_error(capsys, 'register', source, target, '--init', garbage, match='--init')
    _user_error(capsys, 'register', source, target, '--init', tmp_path / 'none.txt',
                match='--init')
    broken = tmp_path / 'broken.npy'
    broken.write_bytes(b'not a numpy file')
    _user_error(capsys, 'register', broken, target, match='broken.npy')
    assert fake.calls == []


# -- config ---------------------------------------------------------------------------------------
def test_config_prints_every_leaf_with_its_description(capsys, tmp_path):
    code, out, _ = _run(capsys, 'config')
    assert code == 0
    loaded = yaml.safe_load(out)
    assert RegistrarConfig.from_dict(loaded) == RegistrarConfig()
    flat = RegistrarConfig.from_dict(loaded).flat()
    comments = ' '.join(line.strip().lstrip('# ') for line in out.splitlines()
                        if line.strip().startswith('#'))
    for spec in leaf_specs():
        assert spec.key in flat
        assert spec.doc.split()[0] in comments
    # The printed text is a loadable config file.
    path = tmp_path / 'printed.yaml'
    path.write_text(out)
    assert RegistrarConfig.from_yaml(path) == RegistrarConfig()


def test_config_shows_overrides_and_json(capsys):
    code, out, _ = _run(capsys, 'config', '--format', 'yaml', '--set', 'sparse.top_k=1',
                        '--set', 'refinement.method=none')
    assert code == 0
    loaded = RegistrarConfig.from_dict(yaml.safe_load(out))
    assert loaded.sparse.top_k == 1 and loaded.refinement.method == 'none'
    assert 'Default: 3.' in out
    code, out, _ = _run(capsys, 'config', '--format', 'json')
    assert code == 0
    assert json.loads(out) == RegistrarConfig().to_dict()


# -- evaluate -------------------------------------------------------------------------------------
def _manifest(tmp_path, clouds, **extra):
    gt_file = tmp_path / 'gt.txt'
    np.savetxt(gt_file, _gt())
    entries = [
        {'name': 'relative', 'source': 'source.npy', 'target': 'target.npy',
         'gt': _gt().tolist()},
        {'source': str(clouds[0]), 'target': str(clouds[1]), 'gt': 'gt.txt', 'difficulty': 1},
    ]
    path = tmp_path / 'manifest.json'
    path.write_text(json.dumps(entries))
    return path


def test_manifest_paths_and_names(tmp_path, clouds):
    pairs = load_manifest(_manifest(tmp_path, clouds))
    assert [p.name for p in pairs] == ['relative', 'source->target']
    assert pairs[0].source == tmp_path / 'source.npy'
    assert np.allclose(pairs[1].T_target_source, _gt())


def test_manifest_names_must_differ(tmp_path, clouds):
    path = _manifest(tmp_path, clouds)
    entries = json.loads(Path(path).read_text())
    entries[1]['name'] = entries[0]['name']
    Path(path).write_text(json.dumps(entries))
    with pytest.raises(InputError, match="name 'relative' is taken by an earlier entry"):
        load_manifest(path)


def test_unnamed_pairs_of_scenes_with_the_same_file_names_are_named_by_their_paths(tmp_path,
                                                                                  clouds):
    """The 3DMatch layout: every scene holds cloud_bin_0 and cloud_bin_1. Unnamed, their pairs
    were all 'cloud_bin_0->cloud_bin_1' and the second was refused; each is now named by its
    paths as written, a pair whose short name is its own keeps it, and the same pair written
    twice is still refused."""
    for scene in ('kitchen', 'hotel'):
        (tmp_path / scene).mkdir()
        for i, cloud in enumerate(clouds):
            (tmp_path / scene / f'cloud_bin_{i}.npy').write_bytes(Path(cloud).read_bytes())
    entries = [{'source': f'{scene}/cloud_bin_0.npy', 'target': f'{scene}/cloud_bin_1.npy',
                'gt': _gt().tolist()} for scene in ('kitchen', 'hotel')]
    entries.append({'source': str(clouds[0]), 'target': str(clouds[1]), 'gt': _gt().tolist()})
    path = tmp_path / 'manifest.json'
    path.write_text(json.dumps(entries))
    assert [p.name for p in load_manifest(path)] == [
        'kitchen/cloud_bin_0->cloud_bin_1', 'hotel/cloud_bin_0->cloud_bin_1', 'source->target']
    # An explicit name that a default would take sends the default to its paths.
    entries[2]['name'] = 'cloud_bin_0->cloud_bin_1'
    entries = entries[1:]
    path.write_text(json.dumps(entries))
    assert [p.name for p in load_manifest(path)] == [
        'hotel/cloud_bin_0->cloud_bin_1', 'cloud_bin_0->cloud_bin_1']
    # Files of two folders: the two paths.
    entries[0]['target'] = 'kitchen/cloud_bin_1.npy'
    path.write_text(json.dumps(entries))
    assert load_manifest(path)[0].name == 'hotel/cloud_bin_0.npy->kitchen/cloud_bin_1.npy'
    path.write_text(json.dumps(entries[:1] * 2))
    with pytest.raises(InputError, match='is taken by an earlier entry'):
        load_manifest(path)


def test_the_table_clips_long_names_keeping_their_start_and_end():
    """Names of 3DMatch scenes share their start: clipped at the end, the rows of one scene
    read the same."""
    from cross_pcr_ros.evaluation.evaluate import _clip

    names = [f'sun3d-home_at-home_at_scan1_2013_jan_1/cloud_bin_{i}->cloud_bin_{i + 1}'
             for i in (0, 1, 10)]
    clipped = [_clip(n, 50) for n in names]
    assert all(len(c) == 50 and c.startswith('sun3d-home_at-ho') for c in clipped)
    assert len(set(clipped)) == 3 and clipped[2].endswith('cloud_bin_10->cloud_bin_11')
    assert _clip('short', 50) == 'short'


def test_an_inverted_ground_truth_is_doubted_by_name_and_in_the_report(capsys, fake, clouds,
                                                                         tmp_path):
    """A gt written as T_source_target scored every method as failing, with nothing to say
    why: the run now warns, naming the pair, and the report keeps the doubt."""
    path = tmp_path / 'manifest.json'
    inverted = np.linalg.inv(_gt())
    path.write_text(json.dumps([{'name': 'swapped', 'source': str(clouds[0]),
                                 'target': str(clouds[1]), 'gt': inverted.tolist()}]))
    out_json = tmp_path / 'results.json'
    code, _, err = _run(capsys, 'evaluate', path, '-o', out_json)
    assert code == 0
    assert 'pair swapped: ' in err and 'T_source_target' in err
    assert 'T_source_target' in json.loads(out_json.read_text())['ground_truth_doubts']['swapped']
    # The right one raises no doubt.
    code, _, err = _run(capsys, 'evaluate', _manifest(tmp_path, clouds), '-o', out_json)
    assert code == 0 and 'T_source_target' not in err and 'check the files' not in err
    assert 'ground_truth_doubts' not in json.loads(out_json.read_text())


@needs_data
def test_the_shared_pairs_ground_truth_is_not_doubted_and_its_inverse_is():
    from cross_pcr_ros.evaluation.evaluate import ground_truth_doubt

    for pair in load_manifest(DATA / 'manifest.json'):
        source, target = read_point_cloud(pair.source), read_point_cloud(pair.target)
        assert ground_truth_doubt(source, target, pair.T_target_source) is None, pair.name
        doubt = ground_truth_doubt(source, target, np.linalg.inv(pair.T_target_source))
        assert doubt is not None and 'T_source_target' in doubt, pair.name
        # Another pair's files: next to nothing overlaps.
        far = pair.T_target_source.copy()
        far[:3, 3] += 1000.0
        assert 'check the files' in ground_truth_doubt(source, target, far), pair.name


def test_evaluate_writes_records_and_summary(capsys, fake, clouds, tmp_path):
    out_json = tmp_path / 'results.json'
    code, out, err = _run(capsys, 'evaluate', _manifest(tmp_path, clouds), '-o', out_json)
    assert code == 0, err
    assert 'relative' in out and 'RR 100.0%' in out
    # capsys is not a terminal: one progress line per registration.
    assert 'evaluate 1/2 (50%)' in err and 'evaluate 2/2 (100%)' in err
    doc = json.loads(out_json.read_text())
    assert {'pairs', 'summary', 'config', 'criterion', 'target_voxel', 'manifest'} <= set(doc)
    assert 'baselines' not in doc
    assert len(doc['pairs']) == 2
    for record in doc['pairs']:
        assert set(record) == RECORD_KEYS
        assert record['method'] == 'cross_pcr'
        assert record['success'] is True and record['accepted'] is True
        assert record['rotation_error_deg'] == pytest.approx(0.0, abs=1e-3)
        assert record['translation_error'] == pytest.approx(0.0, abs=1e-6)
        assert record['inlier_ratio'] == pytest.approx(0.7)
    summary = doc['summary']
    assert set(summary) == SUMMARY_KEYS
    assert summary['registration_recall'] == 1.0
    assert summary['inlier_ratio'] == pytest.approx(0.7)
    assert summary['feature_matching_recall'] == 1.0
    assert summary['acceptance_precision'] == 1.0


def test_evaluate_counts_failures_and_applies_target_voxel(capsys, fake, clouds, tmp_path):
    wrong = _gt()
    wrong[:3, 3] += [0.0, 0.0, 0.5]
    fake.T = wrong
    try:
        code, _, err = _run(capsys, 'evaluate', _manifest(tmp_path, clouds), '-o',
                            tmp_path / 'r.json', '--target-voxel', '0.5', '--set', 'seed=4')
    finally:
        fake.T = _gt()
    assert code == 0, err
    assert all(len(c['target']) < 500 for c in fake.calls)
    assert all(len(c['source']) == 500 for c in fake.calls)
    assert fake.calls[0]['config'].seed == 4
    doc = json.loads((tmp_path / 'r.json').read_text())
    assert doc['target_voxel'] == 0.5
    assert [r['success'] for r in doc['pairs']] == [False, False]
    assert doc['pairs'][0]['translation_error'] == pytest.approx(0.5)
    assert doc['summary']['registration_recall'] == 0.0
    assert doc['summary']['rotation_error_deg'] is None
    assert doc['summary']['acceptance_precision'] == 0.0


def test_evaluate_runs_baselines_at_the_target_voxel_where_that_is_larger(
        capsys, fake, clouds, tmp_path, monkeypatch):
    """As the bench runs 3DMatch-DD: FPFH at the sparser cloud's voxel, not at 0.05 m on a
    0.5 m target; --baseline-voxel still decides where it is given."""
    import cross_pcr_ros.evaluation.baselines as baselines

    voxels = []

    def run_baseline(name, source, target, *, voxel_size, seed=0):
        voxels.append(voxel_size)
        raise baselines.InputError('not run here')

    monkeypatch.setattr(baselines, 'run_baseline', run_baseline)
    for extra, expected in (([], 0.5), (['--baseline-voxel', '0.2'], 0.2)):
        voxels.clear()
        code, _, err = _run(capsys, 'evaluate', _manifest(tmp_path, clouds), '-o',
                            tmp_path / 'r.json', '--target-voxel', '0.5', '--baseline',
                            'fpfh_ransac', *extra)
        assert code == 0, err
        assert voxels and set(voxels) == {expected}
        assert json.loads((tmp_path / 'r.json').read_text())['baseline_voxel'] == expected


def test_evaluate_records_registrar_errors(capsys, fake, clouds, tmp_path):
    fake.fail = True
    try:
        code, out, _ = _run(capsys, 'evaluate', _manifest(tmp_path, clouds), '-o',
                            tmp_path / 'r.json')
    finally:
        fake.fail = False
    assert code == 0
    doc = json.loads((tmp_path / 'r.json').read_text())
    assert doc['pairs'][0]['reason'] == 'error: too few points'
    assert doc['pairs'][0]['T_target_source'] is None
    assert 'error: too few points' in out


def test_a_pair_whose_registration_raised_counts_with_its_time_until_then():
    """As the bench counts failures: the time until the pair failed stands, so that a method
    whose failures are quick does not look faster over fewer pairs (the README says so)."""
    from cross_pcr_ros.evaluation.evaluate import PairRecord, summarize_records

    def record(reason, time_s, success):
        return PairRecord('p', 'cross_pcr', np.eye(4) if success else None,
                          1.0 if success else np.nan, 0.01 if success else np.nan, 0.01, 0.5,
                          10, success, reason, success, time_s)

    summary = summarize_records([record('ok', 1.3, True), record('error: too few', 0.1, False)])
    assert summary.registration_recall == 0.5 and summary.median_time_s == pytest.approx(0.7)


def test_evaluate_writes_its_results_when_the_reader_closed_the_pipe(fake, clouds, tmp_path,
                                                                     monkeypatch):
    """`cross-pcr evaluate ... -o r.json | head`: the table's printing fails on the closed
    pipe, and the run still writes its results (it exited 2 without them, after the whole
    run); a non-finite estimate is written as null, so the file stays strict JSON."""
    import builtins

    wrong = np.full((4, 4), np.nan)
    fake.T = wrong
    printed = []
    real_print = builtins.print

    def closed_pipe(*args, **kwargs):
        if kwargs.get('file') in (None, sys.stdout):
            printed.append(args)
            raise BrokenPipeError(32, 'Broken pipe')
        return real_print(*args, **kwargs)

    saved = os.dup(sys.stdout.fileno())   # _print_out points the descriptor at /dev/null
    monkeypatch.setattr(builtins, 'print', closed_pipe)
    try:
        code = cli.main(['evaluate', str(_manifest(tmp_path, clouds)), '-o',
                         str(tmp_path / 'r.json')])
    finally:
        fake.T = _gt()
        os.dup2(saved, sys.stdout.fileno())
        os.close(saved)
    assert code == 0 and printed
    doc = json.loads((tmp_path / 'r.json').read_text(), parse_constant=pytest.fail)
    assert len(doc['pairs']) == 2 and doc['pairs'][0]['T_target_source'][0] == [None] * 4


def test_evaluate_reads_a_manifest_as_utf8_and_refuses_other_text(capsys, fake, clouds,
                                                                  tmp_path):
    """A byte-order mark is taken (as the cloud readers take it); Latin-1 text is a one-line
    error, exit 2 (it was a traceback, exit 1)."""
    path = _manifest(tmp_path, clouds)
    text = path.read_text()
    path.write_bytes(b'\xef\xbb\xbf' + text.encode())
    code, _, err = _run(capsys, 'evaluate', path, '-o', tmp_path / 'r.json')
    assert code == 0, err
    path.write_bytes(text.replace('relative', 'caf\u00e9').encode('latin-1'))
    _user_error(capsys, 'evaluate', path, match='is not UTF-8 text')


def test_evaluate_scores_a_malformed_result_as_that_pairs_failure(tmp_path, clouds):
    """A registrar of one's own that returns a malformed result fails its pair; the others'
    records stand (the run ended there, losing them)."""
    from types import SimpleNamespace

    from cross_pcr_ros.evaluation.evaluate import evaluate, load_manifest

    answers = iter([np.eye(3, 4), _gt()])

    class Own:
        config = None

        def register(self, source, target, **_):
            points = np.zeros((0, 3))
            return SimpleNamespace(T_target_source=next(answers), correspondences_source=points,
                                   correspondences_target=points, num_correspondences=0,
                                   accepted=True, reason='ok')

    report = evaluate(load_manifest(_manifest(tmp_path, clouds)), Own())
    first, second = report.cross_pcr.records
    assert first.reason.startswith('error: scoring: InputError') and not first.success
    assert second.success


@pytest.mark.parametrize('content, match', [
    ('{"source": "a"}', 'non-empty JSON list'),
    ('[]', 'non-empty JSON list'),
    ('[{"source": "source.npy", "target": "target.npy"}]', 'lacks gt'),
    ('[{"source": "source.npy", "target": "gone.npy", "gt": "gt.txt"}]', 'not found'),
    ('[{"source": "source.npy", "target": "target.npy", "gt": [[1, 0], [0, 1]]}]', '4x4'),
    ('[{"name": "x", "source": "source.npy", "target": "target.npy", "gt": "gone.txt"}]',
     'pair 1 of 1 (x): gt file not found'),
    ('[oops', 'not valid JSON'),
])
def test_evaluate_bad_manifest_exits_2(capsys, fake, clouds, tmp_path, content, match):
    path = tmp_path / 'bad.json'
    path.write_text(content)
    _user_error(capsys, 'evaluate', path, match=match)
    _user_error(capsys, 'evaluate', tmp_path / 'missing.json', match='not found')
    assert fake.calls == []


def test_evaluate_reads_every_cloud_before_the_first_registration(capsys, fake, clouds,
                                                                  tmp_path):
    """An unreadable cloud at the second pair used to end the run after the first, its
    result lost; now nothing is registered and the message names the pair."""
    manifest = _manifest(tmp_path, clouds)
    entries = json.loads(manifest.read_text())
    (tmp_path / 'empty.ply').write_text('ply\nformat ascii 1.0\nelement vertex 0\n'
                                        'property float x\nproperty float y\n'
                                        'property float z\nend_header\n')
    entries[1]['target'] = 'empty.ply'
    manifest.write_text(json.dumps(entries))
    out = tmp_path / 'r.json'
    message = _user_error(capsys, 'evaluate', manifest, '-o', out, match='empty.ply')
    assert 'pair source->empty' in message
    assert fake.calls == [] and not out.exists()
    # A bad option is said before the clouds are read (that can take minutes), and the
    # ablation on other data than the manifest's does not read them.
    _user_error(capsys, 'evaluate', manifest, '--height', match='--height needs --gravity')
    _user_error(capsys, 'evaluate', manifest, '--ablation-rows', 'full',
                match='--ablation-rows needs --ablation')
    from cross_pcr_ros.core.errors import ConfigError

    def no_checkpoint(self, config=None):
        raise ConfigError('features.checkpoint: no such file')

    with pytest.MonkeyPatch.context() as patch:   # a registrar that cannot be built
        patch.setattr(fake, '__init__', no_checkpoint)
        _user_error(capsys, 'evaluate', manifest, match='features.checkpoint: no such file')
    import cross_pcr_ros.evaluation.ablation as ablation_module

    class Ran(Exception):
        pass

    def run_ablation(*args, **kwargs):
        raise Ran(kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ablation_module, 'run_ablation', run_ablation)
        with pytest.raises(Ran) as ran:
            cli.main(['evaluate', '--ablation', '--ablation-data', 'synthetic_lidar'])
        # A manifest that ablation data without manifest would ignore is refused, not skipped
        # (a missing one ran as well).
        _user_error(capsys, 'evaluate', tmp_path / 'missing.json', '--ablation',
                    '--ablation-data', 'synthetic_lidar', match='does not use a manifest')
    assert list(ran.value.args[0]['data']) == ['synthetic_lidar']


def test_evaluate_bad_options_exit_2(capsys, fake, clouds, tmp_path):
    manifest = _manifest(tmp_path, clouds)
    _user_error(capsys, 'evaluate', manifest, '--target-voxel', '-1', match='positive')
    _user_error(capsys, 'evaluate', manifest, '--baseline', 'icp', match='invalid choice')
    _user_error(capsys, 'evaluate', manifest, '--synthetic', 'lidar', match='not both')
    _user_error(capsys, 'evaluate', manifest, '--synthetic-seeds', '1000',
                match='needs --synthetic')
    _user_error(capsys, 'evaluate', match='give a MANIFEST or --synthetic')
    _user_error(capsys, 'evaluate', '--synthetic', 'camera', match='invalid choice')


def test_evaluate_synthetic_pairs_with_gravity(capsys, fake, tmp_path):
    from cross_pcr_ros.data.synthetic import make_well_posed_pair

    out_json = tmp_path / 'results.json'
    code, out, err = _run(capsys, 'evaluate', '--synthetic', 'lidar', '--synthetic-seeds',
                          '1000', '--gravity', '-o', out_json)
    assert code == 0, err
    doc = json.loads(out_json.read_text())
    pair = make_well_posed_pair(1000, beams=16)
    name = f'lidar-s1000-v{pair.view}'
    assert [r['name'] for r in doc['pairs']] == [name]
    assert doc['synthetic']['kind'] == 'lidar' and doc['synthetic']['seeds'] == [1000]
    assert doc['gravity'] == [0.0, 0.0, -1.0]
    # The registrar got the pair's clouds and the map's down seen from the camera, 1 deg off.
    (call,) = fake.calls
    assert np.array_equal(call['source'], pair.source)
    assert np.array_equal(call['target'], pair.target)
    true_down = pair.T_target_source[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    gravity = np.asarray(call['gravity'])
    assert math.isclose(np.linalg.norm(gravity), 1.0, abs_tol=1e-9)
    assert math.degrees(math.acos(np.clip(gravity @ true_down, -1, 1))) == \
        pytest.approx(1.0, abs=1e-6)
    assert call['height'] is None and doc['height'] is False
    # With --height as well: the camera origin's height along the map's up, 2 cm off.
    fake.calls.clear()
    code, out, err = _run(capsys, 'evaluate', '--synthetic', 'lidar', '--synthetic-seeds',
                          '1000', '--gravity', '--height')
    assert code == 0, err
    assert abs(fake.calls[0]['height'] - pair.T_target_source[2, 3]) == pytest.approx(0.02)
    _user_error(capsys, 'evaluate', '--synthetic', 'lidar', '--height',
                match='--height needs --gravity')
    # Without --gravity the registrar sees only the clouds.
    fake.calls.clear()
    code, out, err = _run(capsys, 'evaluate', '--synthetic', 'sfm', '--synthetic-seeds', '1000')
    assert code == 0, err
    assert fake.calls[0]['gravity'] is None and 'sfm-s1000-v' in out


# -- end to end on real pairs ---------------------------------------------------------------------
@needs_data
def test_register_real_pair(capsys, tmp_path):
    out_json = tmp_path / 'result.json'
    corr = tmp_path / 'corr.ply'
    code, out, err = _run(capsys, 'register', DEMO / 'src.npy', DEMO / 'ref.npy',
                          '--output', out_json, '--correspondences', corr)
    assert code == 0, err
    assert out.startswith('RegistrationResult(')
    result = json.loads(out_json.read_text())
    assert RESULT_KEYS <= set(result)
    re, te = metrics.transform_errors(np.array(result['T_target_source']),
                                      np.load(DEMO / 'gt.npy'))
    assert re < 5.0 and te < 0.2, (re, te)   # this pair: about 1.3 deg, 0.09 m
    assert len(read_point_cloud(corr)) == 2 * result['num_correspondences']


@needs_data
def test_evaluate_real_pairs(capsys, tmp_path):
    shared = json.loads((DATA / 'manifest.json').read_text())
    demo = dict(shared[0], source=str(DATA / shared[0]['source']),
                target=str(DATA / shared[0]['target']))
    kitchen_gt = read_transform(DATA / '3dmatch' / 'redkitchen_21_34' / 'T_21_34.txt')
    assert np.allclose(kitchen_gt, shared[1]['gt'], atol=1e-6)
    manifest = tmp_path / 'manifest.json'
    manifest.write_text(json.dumps([demo]))
    out_json = tmp_path / 'results.json'
    code, out, err = _run(capsys, 'evaluate', manifest, '--output', out_json,
                          '--baseline', 'fpfh_ransac')
    assert code == 0, err
    doc = json.loads(out_json.read_text())
    assert doc['summary']['num_pairs'] == 1
    record = doc['pairs'][0]
    assert record['name'] == '3dmatch-geotransformer-demo'
    assert record['success'] is True, record
    assert math.isfinite(record['time_s']) and record['num_correspondences'] > 0
    baseline = doc['baselines']['fpfh_ransac']
    assert set(baseline['pairs'][0]) == RECORD_KEYS
    assert baseline['pairs'][0]['accepted'] is None
    assert baseline['voxel_size'] == pytest.approx(0.05)
    assert baseline['summary']['num_accepted'] is None
    assert 'fpfh_ransac' in out and 'cross_pcr' in out


# -- calibrate ------------------------------------------------------------------------------------
@pytest.fixture(scope='module')
def rig(tmp_path_factory):
    """Eight recordings of a simulated camera-LiDAR rig, its extrinsic and a CAD guess of it."""
    from cross_pcr_ros.data.synthetic import make_rig_recordings

    folder = tmp_path_factory.mktemp('rig')
    recordings = make_rig_recordings(3, 8)
    sources, targets = [], []
    for rec in recordings:
        sources.append(folder / f'camera{rec.index}.npy')
        targets.append(folder / f'lidar{rec.index}.npy')
        np.save(sources[-1], rec.source)
        np.save(targets[-1], rec.target)
    truth = recordings[0].T_target_source
    cad = truth.copy()
    cad[:3, :3] = Rotation.from_euler('xyz', [3, -2, 4], degrees=True).as_matrix() @ truth[:3, :3]
    cad[:3, 3] += [0.05, -0.04, 0.03]
    np.savetxt(folder / 'cad.txt', cad)
    return folder, sources, targets, truth


def test_calibrate_recovers_the_rig_extrinsic_from_a_cad_guess(capsys, rig):
    folder, sources, targets, truth = rig
    out_yaml, out_json = folder / 'extrinsic.yaml', folder / 'results.json'
    code, out, err = _run(capsys, 'calibrate', *sources,
                          *[a for t in targets for a in ('-t', t)], '--init', folder / 'cad.txt',
                          '--parent-frame', 'velodyne', '--child-frame', 'camera_optical',
                          '--output', out_yaml, '--results', out_json)
    assert code == 0, err
    assert 'T_velodyne_camera_optical' in out and '<origin xyz=' in out
    data = yaml.safe_load(out_yaml.read_text())
    T = np.asarray(data['matrix'])
    rot, trans = relative_motion(T, truth)
    # The guess is 5.4 deg and 7 cm off; the average of the kept registrations is far closer.
    assert rot < 1.0 and trans < 0.03, (rot, trans)
    document = json.loads(out_json.read_text())
    records = document['registrations']
    assert len(records) == 8 and document['extrinsic']['samples']['total'] == sum(
        r['accepted'] for r in records)
    joint = document['extrinsic']['joint']
    assert joint['recordings'] == 8 and joint['correspondences'] > 1000
    assert 0 < joint['translation_sigma_m'] < 0.01
    kept = [r for r in records if r.get('used')]
    assert len(kept) == data['samples']['used'] >= 3
    for r in records:                       # every record says what happened to it
        assert r['accepted'] or ('used' not in r and r['reason'] != 'ok')
    assert 'not independent' not in err      # eight places of their own


def test_calibrate_warns_that_recordings_of_one_scan_are_not_independent(capsys, rig):
    """Frames against one scan (a static rig, or a pair given twice) are not independent
    samples: the standard errors and the jackknife read as if they were (0 for repeats)."""
    folder, sources, targets, _ = rig
    for argv in ([*sources[:2], '-t', targets[0]],
                 [sources[0], sources[0], '-t', targets[0], '-t', targets[0]]):
        code, _, err = _run(capsys, 'calibrate', *argv, '--init', folder / 'cad.txt',
                            '--min-samples', 1, '--output', folder / 'one_scan.yaml')
        assert code in (0, 1) and 'not independent' in err, err
        # The pair given twice is also told as one place twice; two places against one scan
        # are two places.
        assert ('repeats the place of' in err) == (argv[0] == argv[1]), err


def test_calibrate_says_why_the_joint_fit_starts_from_the_guess(capsys, rig, monkeypatch):
    """Enough accepted registrations that disagree also start the joint fit from --init:
    that is said, not 'fewer than --min-samples'."""
    import dataclasses

    from cross_pcr_ros.core.extrinsics import Calibrator

    estimate = Calibrator.estimate
    monkeypatch.setattr(Calibrator, 'estimate', lambda self, guess=None: dataclasses.replace(
        estimate(self, guess), start='guess', average=None))
    folder, sources, targets, _ = rig
    out_json = folder / 'disagree.json'
    code, _, err = _run(capsys, 'calibrate', *sources[:3], *[a for t in targets[:3]
                                                              for a in ('-t', t)],
                        '--init', folder / 'cad.txt', '--min-samples', 1,
                        '--results', out_json)
    accepted = sum(r['accepted'] for r in json.loads(out_json.read_text())['registrations'])
    assert code == 0 and 'the joint fit starts from --init alone' in err
    assert accepted >= 1 and 'that disagree' in err and 'fewer than' not in err, err


def test_calibrate_with_too_few_accepted(capsys, rig):
    folder, sources, targets, truth = rig
    # With the designed extrinsic the joint fit starts from it, and says so.
    out_yaml, out_json = folder / 'cad_only.yaml', folder / 'cad_only.json'
    code, out, err = _run(capsys, 'calibrate', *sources[:2], '-t', targets[0], '-t', targets[1],
                          '--init', folder / 'cad.txt', '--min-samples', 3, '--output', out_yaml,
                          '--results', out_json)
    assert code == 0 and 'the joint fit starts from --init alone' in err
    data = yaml.safe_load(out_yaml.read_text())
    assert 'samples' not in data and data['joint']['recordings'] == 2
    # Without the joint fit (or without --init) nothing is written.
    for extra, hint in ((['--init', folder / 'cad.txt', '--no-joint'], 'record more places)'),
                        ([], 'or give the designed extrinsic as --init')):
        out_yaml, out_json = folder / 'none.yaml', folder / 'none.json'
        code, out, err = _run(capsys, 'calibrate', sources[0], '-t', targets[0], *extra,
                              '--min-samples', 2, '--output', out_yaml, '--results', out_json)
        assert code == 1 and 'fewer than --min-samples 2: no extrinsic' in err and hint in err
        assert not out_yaml.exists()
        assert json.loads(out_json.read_text())['extrinsic'] is None


def test_calibrate_refuses_mismatched_targets(capsys, rig):
    folder, sources, targets, _ = rig
    _user_error(capsys, 'calibrate', *sources[:3], '-t', targets[0], '-t', targets[1],
                match='give one --target or one per source: 3 sources, 2 targets')
    _user_error(capsys, 'calibrate', sources[0], '-t', folder / 'missing.npy',
                match='cloud file not found')


def test_calibrate_defaults_are_the_cores():
    from cross_pcr_ros.core import extrinsics

    args = cli.build_parser().parse_args(['calibrate', 'a.npy', '-t', 'b.npy'])
    assert (*cli._calibration_radii(args), args.min_samples) == (
        extrinsics.CALIBRATION_RADIUS_M, extrinsics.CALIBRATION_RADIUS_DEG,
        extrinsics.MIN_SAMPLES)
    args = cli.build_parser().parse_args(['calibrate', 'a.npy', '-t', 'b.npy', '--radius-m',
                                          '0.1'])
    assert cli._calibration_radii(args) == (0.1, extrinsics.CALIBRATION_RADIUS_DEG)


def test_register_checks_its_outputs_before_registering(tmp_path, capsys):
    # A wrong output extension, or an output folder under a file, stops the run at once (no
    # registration is lost after the work is done).
    blocker = tmp_path / 'a_file'
    blocker.write_text('x')
    src = tmp_path / 'missing_src.npy'   # never read: the outputs are checked first
    for extra, message in ((['--correspondences', str(tmp_path / 'c.obj')],
                            "unknown extension '.obj'"),
                           (['-o', str(blocker / 'r.json')], 'is a file'),
                           (['-o', str(tmp_path)], 'is a folder')):
        assert cli.main(['register', str(src), str(src), *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and 'not found' not in err, err


def test_config_errors_are_one_line_and_exponent_floats_are_numbers(tmp_path, capsys):
    bad = tmp_path / 'bad.yaml'
    bad.write_bytes(b'\xff\xfe\x00bad')
    broken = tmp_path / 'broken.yaml'
    broken.write_text('pyramid:\n  voxel_size: [1, 2\n')
    for path, message in ((bad, "can't decode"), (broken, '(line 3, column 1)')):
        assert cli.main(['config', '--config', str(path)]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert cli.main(['config', '--format', 'json', '--set', 'pyramid.voxel_size=1e-2']) == 0
    assert json.loads(capsys.readouterr().out)['pyramid']['voxel_size'] == 0.01


def test_calibrate_radii_need_init(tmp_path, capsys):
    cloud = tmp_path / 'c.npy'
    np.save(cloud, np.zeros((10, 3), dtype=np.float32))
    assert cli.main(['calibrate', str(cloud), '-t', str(cloud), '--radius-m', '0.1']) == 2
    assert '--radius-m and --radius-deg need --init' in capsys.readouterr().err


def test_calibrate_refuses_a_radius_given_twice(tmp_path, capsys):
    # --set prior.translation_radius used to win silently over --radius-m.
    cloud = tmp_path / 'c.npy'
    np.save(cloud, np.zeros((10, 3), dtype=np.float32))
    guess = tmp_path / 'guess.txt'
    guess.write_text('1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n')
    for flag, key in (('--radius-m', 'prior.translation_radius'),
                      ('--radius-deg', 'prior.rotation_radius')):
        assert cli.main(['calibrate', str(cloud), '-t', str(cloud), '--init', str(guess), flag,
                         '0.1', '--set', f'{key}=0.5']) == 2
        assert f'--set {key} and {flag} both set the same radius' in capsys.readouterr().err


def test_calibrate_trusts_its_start_as_far_as_the_radii_go(capsys, rig, monkeypatch):
    # The joint fit may move the start by as much as the registrations may move the guess
    # (--radius-m / --radius-deg); without --init, by the core's defaults.
    from cross_pcr_ros.core import extrinsics

    seen = []
    real = extrinsics.Calibrator

    def spy(*args, **kwargs):
        calibrator = real(*args, **kwargs)
        seen.append((calibrator.max_shift_m, calibrator.max_turn_deg))
        return calibrator

    monkeypatch.setattr(extrinsics, 'Calibrator', spy)
    folder, sources, targets, _ = rig
    code, _, err = _run(capsys, 'calibrate', sources[0], '-t', targets[0], '--init',
                        folder / 'cad.txt', '--radius-m', 0.5, '--radius-deg', 20,
                        '--min-samples', 1, '--output', folder / 'wide.yaml')
    assert code == 0, err
    code, _, err = _run(capsys, 'calibrate', sources[0], '-t', targets[0], '--min-samples', 1,
                        '--output', folder / 'plain.yaml')
    # A prior given with --set bounds both, as it bounds the registrations.
    code, _, err = _run(capsys, 'calibrate', sources[0], '-t', targets[0], '--init',
                        folder / 'cad.txt', '--set', 'prior.translation_radius=0.4',
                        '--min-samples', 1, '--output', folder / 'set.yaml')
    # So does one a --config file sets (as the node keeps it), unless --radius-m names it.
    config = folder / 'wide_prior.yaml'
    config.write_text('prior:\n  translation_radius: 0.45\n')
    for extra in ([], ['--radius-m', 0.3]):
        code, _, err = _run(capsys, 'calibrate', sources[0], '-t', targets[0], '--init',
                            folder / 'cad.txt', '--config', config, *extra,
                            '--min-samples', 1, '--output', folder / 'config.yaml')
        assert code == 0, err
    assert seen == [(0.5, 20.0), (extrinsics.CALIBRATION_RADIUS_M,
                                  extrinsics.CALIBRATION_RADIUS_DEG),
                    (0.4, extrinsics.CALIBRATION_RADIUS_DEG),
                    (0.45, extrinsics.CALIBRATION_RADIUS_DEG),
                    (0.3, extrinsics.CALIBRATION_RADIUS_DEG)]


def test_calibrate_with_the_nodes_parameter_file_restricts_as_the_node_does(capsys, rig,
                                                                          monkeypatch):
    """The shipped parameter file sets prior.mode track, the node's default: the node then
    calibrates under restrict about the guess, and calibrate took the file's track as a
    choice and kept it."""
    import cross_pcr_ros.core

    seen = []
    real = cross_pcr_ros.core.Registrar

    def spy(config=None):
        seen.append(config.prior.mode)
        return real(config)

    monkeypatch.setattr(cross_pcr_ros.core, 'Registrar', spy)
    folder, sources, targets, _ = rig
    # A plain config file that sets track is a choice, kept (as the node keeps one).
    plain = folder / 'track.yaml'
    plain.write_text('prior:\n  mode: track\n')
    # A ROS parameter file of one's own that leaves the prior out chooses none (it was read
    # as the library's prior.mode seed, which differs from the node's track: kept).
    own = folder / 'own_ros.yaml'
    own.write_text('/**:\n  ros__parameters:\n    pyramid:\n      voxel_size: 0.05\n')
    for name, config in (('node', REPO / 'config' / 'registrar.yaml'), ('plain', plain),
                         ('own', own)):
        code, _, err = _run(capsys, 'calibrate', sources[0], '-t', targets[0], '--init',
                            folder / 'cad.txt', '--config', config, '--min-samples', 1,
                            '--output', folder / f'{name}.yaml')
        assert code == 0, err
    assert seen == ['restrict', 'track', 'restrict']


def test_calibrate_goes_on_past_a_recording_it_cannot_prepare(capsys, rig, tmp_path):
    folder, sources, targets, _ = rig
    few = tmp_path / 'two_points.npy'
    np.save(few, np.zeros((2, 3), dtype=np.float32))
    out_json = tmp_path / 'results.json'
    code, out, err = _run(capsys, 'calibrate', sources[0], few, sources[1], '-t', targets[0],
                          '-t', targets[1], '-t', targets[1], '--init', folder / 'cad.txt',
                          '--min-samples', 1, '--results', out_json)
    assert code == 0, err
    assert '[2/3] two_points.npy' in out and 'not registered' in out and str(few) in out
    records = json.loads(out_json.read_text())['registrations']
    assert len(records) == 3 and records[1]['reason'].startswith('error: ')
    assert str(few) in records[1]['reason'] and not records[1]['accepted']


def test_calibrate_refuses_a_frame_to_itself(capsys, rig):
    folder, sources, targets, _ = rig
    for parent, child in (('lidar', 'lidar'), ('/lidar', 'lidar'), ('', 'camera')):
        _user_error(capsys, 'calibrate', sources[0], '-t', targets[0], '--parent-frame', parent,
                    '--child-frame', child, match='two different non-empty frame names')
    for name in ('velo dyne', 'lidar"', "cam'"):
        _user_error(capsys, 'calibrate', sources[0], '-t', targets[0], '--parent-frame', name,
                    match='a frame name has no blank or quote')


def test_calibrate_writes_frame_names_as_tf2_names_them(capsys, rig, monkeypatch):
    """A leading '/' and blanks around the names are what was checked, so what is written;
    the extrinsic file is written whole (through a file beside it)."""
    import cross_pcr_ros.data.io as io

    folder, sources, targets, _ = rig
    written = []
    whole = io.write_text_whole
    monkeypatch.setattr(io, 'write_text_whole', lambda path, text: (written.append(path),
                                                                    whole(path, text)))
    out_yaml, out_json = folder / 'slash.yaml', folder / 'slash.json'
    code, out, err = _run(capsys, 'calibrate', *sources[:2], '-t', targets[0], '-t', targets[1],
                          '--init', folder / 'cad.txt', '--min-samples', 3, '--parent-frame',
                          '/velodyne ', '--child-frame', ' camera_optical', '--output', out_yaml,
                          '--results', out_json)
    assert code == 0, err
    assert out_yaml in written
    text = out_yaml.read_text()
    data = yaml.safe_load(text)
    assert (data['parent_frame'], data['child_frame']) == ('velodyne', 'camera_optical')
    assert '/velodyne' not in text and '/velodyne' not in out
    extrinsic = json.loads(out_json.read_text())['extrinsic']
    assert (extrinsic['parent_frame'], extrinsic['child_frame']) == ('velodyne', 'camera_optical')


def test_calibrate_evaluate_and_benchmarks_check_their_outputs_first(tmp_path, capsys):
    """An output that cannot be written stops the run before any registration (and before a
    benchmark's half hour), not after it."""
    blocker = tmp_path / 'a_file'
    blocker.write_text('x')
    cloud = tmp_path / 'c.npy'
    np.save(cloud, np.zeros((10, 3), dtype=np.float32))
    manifest = tmp_path / 'm.json'
    manifest.write_text('[]')
    for argv, message in (
            (['calibrate', cloud, '-t', cloud, '--output', tmp_path], 'is a folder'),
            (['calibrate', cloud, '-t', cloud, '--results', blocker / 'r.json'], 'is a file'),
            (['evaluate', manifest, '-o', tmp_path], 'is a folder'),
            (['bench', '--output-dir', blocker], 'is a file, not a folder'),
            (['scaling', '--output-dir', blocker / 'docs'], 'is a file'),
            (['node-bench', '--output-dir', blocker], 'is a file, not a folder'),
            (['motion-bench', '--output-dir', blocker], 'is a file, not a folder'),
            (['calibration-bench', '--output-dir', blocker / 'docs'], 'is a file')):
        _user_error(capsys, *argv, match=message)


def test_benchmark_durations_and_rates_must_be_finite(capsys):
    """Refused before the minute of simulation and the node start, not after."""
    for option in ('--duration', '--rate', '--timeout'):
        for text in ('inf', 'nan', '0'):
            _user_error(capsys, 'node-bench', option, text, match=f'{option} must be a finite')
    for text in ('inf', 'nan'):
        _user_error(capsys, 'motion-bench', '--rate', text, match='finite --rate')


def test_the_ablation_refuses_options_it_would_ignore(capsys, tmp_path):
    for extra in (['--synthetic', 'lidar'], ['--synthetic-seeds', '1000:1002'], ['--gravity'],
                  ['--height'], ['--baseline-voxel', '0.1'], ['--baseline', 'fgr']):
        _user_error(capsys, 'evaluate', '--ablation', *extra,
                    match=f'{extra[0]} does not combine with --ablation')
    _user_error(capsys, 'evaluate', '--ablation', '--ablation-data', 'synthetic_lidar',
                '--target-voxel', '0.1', match='--target-voxel applies to the manifest pairs')


def test_a_baseline_that_raises_keeps_its_time_and_the_run_goes_on(monkeypatch, clouds):
    from cross_pcr_ros.evaluation import baselines, evaluate
    from cross_pcr_ros.evaluation.evaluate import load_manifest

    def crash(name, source, target, *, voxel_size):
        time.sleep(0.05)
        raise RuntimeError('[Open3D Error] something inside')

    monkeypatch.setattr(baselines, 'run_baseline', crash)
    pair = load_manifest(_manifest(clouds[0].parent, clouds))[0]
    source = np.load(pair.source)
    record = evaluate._run_baseline(pair, 'fgr', source, source, 0.05, 'cross_source', 0.1)
    assert not record.success and 'RuntimeError' in record.reason
    assert record.time_s >= 0.05


def test_scaling_sizes_that_are_not_finite_are_user_errors(capsys):
    for text in ('inf', '1e400', 'nan'):
        _user_error(capsys, 'scaling', '--source-sizes', text, match='sizes must be integers')


def test_a_baseline_that_is_not_installed_is_refused_before_any_run(monkeypatch, clouds):
    from cross_pcr_ros.core import MissingDependencyError, Registrar
    from cross_pcr_ros.evaluation import baselines, evaluate
    from cross_pcr_ros.evaluation.evaluate import load_manifest

    monkeypatch.setattr(baselines, 'availability',
                        lambda name: 'not installed (pip install open3d==0.20.0)')
    pairs = load_manifest(_manifest(clouds[0].parent, clouds))
    ran = []
    registrar = Registrar()
    monkeypatch.setattr(registrar, 'register', lambda *a, **k: ran.append(1))
    with pytest.raises(MissingDependencyError, match='baseline fgr: not installed'):
        evaluate.evaluate(pairs, registrar, baselines=('fgr',))
    assert ran == []


def test_an_unexpected_error_of_the_registrar_is_that_pair_s_failure(monkeypatch, clouds):
    from cross_pcr_ros.core import Registrar
    from cross_pcr_ros.evaluation import evaluate
    from cross_pcr_ros.evaluation.evaluate import load_manifest

    pairs = load_manifest(_manifest(clouds[0].parent, clouds))
    registrar = Registrar()

    def defect(*args, **kwargs):
        raise IndexError('index 7 is out of bounds')

    monkeypatch.setattr(registrar, 'register', defect)
    report = evaluate.evaluate(pairs, registrar)
    records = report.cross_pcr.records
    assert len(records) == len(pairs)
    assert all(not r.success and 'IndexError: index 7' in r.reason for r in records)


def test_options_a_command_would_ignore_are_refused(capsys, fake, clouds, tmp_path):
    """--baseline-voxel without --baseline, synth --seeds with --from and synth --seed without
    it were dropped without a word."""
    manifest = _manifest(tmp_path, clouds)
    _user_error(capsys, 'evaluate', manifest, '--baseline-voxel', '0.1',
                match='--baseline-voxel sets the voxel of --baseline methods')
    _user_error(capsys, 'synth', '--out', tmp_path / 's', '--from', tmp_path, '--seeds', '1:2',
                match='leave out --seeds')
    _user_error(capsys, 'synth', '--out', tmp_path / 's', '--seeds', '1:2', '--seed', '3',
                match='synth --seed seeds the augmentation of --from pairs')
    assert fake.calls == []


def test_an_extrinsics_urdf_line_escapes_its_frame_names():
    from xml.etree import ElementTree

    from cross_pcr_ros.core.extrinsics import extrinsic_dict

    urdf = extrinsic_dict(np.eye(4), 'base&link', 'cam"<1>')['urdf']
    joint = ElementTree.fromstring(urdf)
    assert joint.find('parent').get('link') == 'base&link'
    assert joint.find('child').get('link') == 'cam"<1>'


def test_the_demo_refuses_a_timeout_or_domain_id_that_cannot_work(capsys):
    from cross_pcr_ros import demo

    for argv, match in ((['--timeout', '-1'], '--timeout must be'),
                        (['--timeout', 'inf'], '--timeout must be'),
                        (['--domain-id', '300'], '--domain-id must be')):
        with pytest.raises(SystemExit) as stop:
            demo.main(argv)
        assert stop.value.code == 2 and match in capsys.readouterr().err


def test_register_writes_its_result_to_dev_stdout(capfd, fake, clouds):
    """`-o /dev/stdout`: the result JSON goes to this process's output, after the printed
    summary (its folder /dev is not checked for writing)."""
    code = cli.main(['register', *map(str, clouds), '-o', '/dev/stdout'])
    out = capfd.readouterr().out
    assert code == 0 and out.index('RegistrationResult') < out.index('"T_target_source"')
