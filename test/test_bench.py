"""The benchmark suite (``cross-pcr bench``): a quick run on a tiny subset, and its helpers."""

import json
import math
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cross_pcr_ros.cli import main
from cross_pcr_ros.core.config import RegistrarConfig
from cross_pcr_ros.core.errors import InputError
from cross_pcr_ros.evaluation import baselines, bench, metrics
from cross_pcr_ros.evaluation.evaluate import load_manifest, PairRecord

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'
DEMO = '3dmatch-geotransformer-demo'
LIDAR = 'lidar-small-gicp'
METHODS = ['cross_pcr', 'fgr', 'o3d_icp']
DATASETS = {'real', 'real_rotated', '3dmatch_dd_0.1', 'synthetic_lidar_all_views',
            'synthetic_lidar_well_posed'}
SUMMARY_KEYS = {'num_pairs', 'num_successes', 'registration_recall', 'inlier_ratio',
                'feature_matching_recall', 'rotation_error_deg', 'translation_error',
                'median_time_s', 'num_accepted', 'acceptance_precision', 'p95_time_s',
                'time_ratio', 'time_ratio_guess', 'median_peak_memory_mib',
                'max_peak_memory_mib', 'selected_inlier_ratio', 'status',
                'registration_recall_ci95', 'num_accepted_right', 'num_right_with_alternatives'}
needs_data = pytest.mark.skipif(not (DATA / 'manifest.json').is_file(),
                                reason='shared data not present')


@pytest.fixture(scope='module')
def quick_run(tmp_path_factory):
    """One real pair (plain, rotated once and 3DMatch-DD 0.1 m), 1 synthetic LiDAR seed, a
    global baseline and a local refiner."""
    pytest.importorskip('open3d')
    if not (DATA / 'manifest.json').is_file():
        pytest.skip('shared data folder not present')
    out = tmp_path_factory.mktemp('bench')
    argv = ['bench', '--quick', '--output-dir', str(out), '--data', str(DATA), '--pairs', DEMO,
            '--synthetic-seeds', '1000', '--methods', ','.join(METHODS),
            '--datasets', 'real,real_rotated,3dmatch_dd,synthetic_lidar', '--target-voxels',
            '0.1', '--rotations', '1', '--perturbation', '5,0.4']
    status = main(argv)
    return status, out


def _numbers(node, where=''):
    """Every number in a JSON tree with its path."""
    if isinstance(node, bool) or node is None or isinstance(node, str):
        return
    if isinstance(node, (int, float)):
        yield where, node
    elif isinstance(node, dict):
        for key, value in node.items():
            yield from _numbers(value, f'{where}.{key}')
    elif isinstance(node, list):
        for index, value in enumerate(node):
            yield from _numbers(value, f'{where}[{index}]')


def test_quick_bench_writes_a_complete_json(quick_run):
    status, out = quick_run
    assert status == 0
    doc = json.loads((out / bench.JSON_NAME).read_text())
    assert {'environment', 'settings', 'criterion', 'methods', 'datasets', 'wall_time_s'} <= set(
        doc)
    env = doc['environment']
    assert env['command'].startswith('cross-pcr bench --quick')
    assert env['hardware']['cores'] >= 1 and env['hardware']['cpu']
    assert {'python', 'numpy', 'scipy', 'open3d', 'cross_pcr_ros'} <= set(env['versions'])
    from importlib.metadata import version
    assert env['versions']['torch'] == version('torch')
    # No learned method in this run: no learned device, and none claimed in the report.
    assert env['hardware']['learned_device'] is None and env['hardware']['gpu'] is None
    assert 'the learned backend on' not in (out / bench.MARKDOWN_NAME).read_text()
    assert doc['methods'] == METHODS
    assert doc['unavailable'] == {}
    assert doc['settings']['synthetic_seeds'] == [1000]
    assert doc['settings']['rotations'] == 1
    assert doc['settings']['perturbation'] == {'rotation_deg': 5.0, 'translation': 0.4}
    assert set(doc['settings']['method_settings']) == set(METHODS)
    assert set(doc['datasets']) == DATASETS

    real = doc['datasets']['real']
    assert real['num_pairs'] == 1 and real['pairs'][0]['name'] == DEMO
    # The registrar registers the demo pair (1.3 deg and 0.09 m off in the benchmark), scored
    # here against the manifest's ground truth, and the recall counts it.
    record = real['pairs'][0]['methods']['cross_pcr']
    re, te = metrics.transform_errors(np.array(record['T_target_source']),
                                      _ground_truth(DEMO, real['pairs'][0]['tags']))
    assert re < 3.0 and te < 0.15 and record['success'] and record['accepted'], (re, te)
    assert real['subsets']['all']['methods']['cross_pcr']['registration_recall'] == 1.0
    assert real['profiles'][0]['config']['pyramid']['voxel_size'] == pytest.approx(0.05)
    assert doc['datasets']['3dmatch_dd_0.1']['profiles'][0]['baseline_voxel'] == 0.1
    views = doc['datasets']['synthetic_lidar_all_views']
    assert set(views['subsets']) == {'all', 'well_posed', 'degenerate', 'low_overlap'}
    assert sum(views['subsets'][s]['num_pairs']
               for s in ('well_posed', 'degenerate', 'low_overlap')) == 1
    well_posed = doc['datasets']['synthetic_lidar_well_posed']
    assert all(p['tags']['difficulty'] == 'well_posed' for p in well_posed['pairs'])

    for key, dataset in doc['datasets'].items():
        assert dataset['num_pairs'] == len(dataset['pairs']) >= 1, key
        for pair in dataset['pairs']:
            assert set(pair['methods']) == set(METHODS)
            guess = np.array(pair['tags']['init_T_target_source'])
            gt = _ground_truth(pair['name'], pair['tags'])
            if gt is not None:  # 5 deg and 0.4 m from the (orthonormalised) ground truth
                delta = guess[:3, :3] @ Rotation.from_matrix(gt[:3, :3]).as_matrix().T
                assert np.degrees(Rotation.from_matrix(delta).magnitude()) == pytest.approx(
                    5.0, abs=1e-5)
                assert np.linalg.norm(guess[:3, 3] - gt[:3, 3]) == pytest.approx(0.4, abs=1e-6)
            for record in pair['methods'].values():
                assert record['time_s'] is not None and record['time_s'] > 0
                assert record['rotation_error_deg'] is not None
                assert record['peak_memory_mib'] is not None and record['peak_memory_mib'] >= 0
            # The local refiner has no correspondences; the registrar's IR sel. is a share.
            assert pair['methods']['o3d_icp']['inlier_ratio'] is None
            assert 0 <= pair['methods']['cross_pcr']['selected_inlier_ratio'] <= 1
        all_pairs = dataset['subsets']['all']
        assert all_pairs['num_pairs'] == dataset['num_pairs']
        for method, summary in all_pairs['methods'].items():
            assert set(summary) == SUMMARY_KEYS
            assert summary['status'] == 'ok'
            assert 0.0 <= summary['registration_recall'] <= 1.0
            low, high = summary['registration_recall_ci95']
            assert low <= summary['registration_recall'] <= high
            assert summary['median_time_s'] <= summary['p95_time_s']
            assert 0 <= summary['median_peak_memory_mib'] <= summary['max_peak_memory_mib']
            assert summary['time_ratio'] > 0
            # Only the registrar checks itself; the baselines have no verdict.
            assert (summary['num_accepted'] is None) == (method != 'cross_pcr')
            assert (summary['inlier_ratio'] is None) == (method == 'o3d_icp')
        assert all_pairs['methods']['cross_pcr']['time_ratio'] == pytest.approx(1.0)
    for where, value in _numbers(doc):
        assert math.isfinite(value), where


def _ground_truth(name, tags):
    """The ground truth of a manifest-based bench pair, computed here from the manifest and the
    tags (``None`` for a synthetic pair)."""
    base = tags.get('base_pair', name)
    if 'seed' in tags:
        return None
    gt = next(p for p in load_manifest(DATA / 'manifest.json') if p.name == base).T_target_source
    if 'source_rotation' not in tags:
        return gt
    R = np.array(tags['source_rotation'])
    return gt @ np.block([[R.T, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])


def test_rotated_records_are_scored_against_the_composed_ground_truth(quick_run):
    status, out = quick_run
    rotated = json.loads((out / bench.JSON_NAME).read_text())['datasets']['real_rotated']
    assert rotated['num_pairs'] == 1
    pair = rotated['pairs'][0]
    assert pair['name'] == f'{DEMO}-rot0' and pair['tags']['base_pair'] == DEMO
    R = np.array(pair['tags']['source_rotation'])
    assert pair['tags']['rotation_deg'] == pytest.approx(
        np.degrees(Rotation.from_matrix(R).magnitude()), abs=0.01)
    gt = _ground_truth(pair['name'], pair['tags'])
    for record in pair['methods'].values():
        re, te = metrics.transform_errors(np.array(record['T_target_source']), gt)
        assert record['rotation_error_deg'] == pytest.approx(re, abs=1e-6)
        assert record['translation_error'] == pytest.approx(te, abs=1e-6)


def test_quick_bench_writes_markdown_tables(quick_run):
    status, out = quick_run
    text = (out / bench.MARKDOWN_NAME).read_text()
    assert text.startswith('# Benchmarks\n')
    assert 'Quick mode' in text
    assert '`cross-pcr bench --quick' in text
    for needle in ('- hardware: ', ' GiB memory', '- versions: ', 'numpy ', 'open3d ',
                   'scipy ', 'small_gicp ', 'probreg ', '- date: ', '## Protocol',
                   '## Methods', '## Settings per dataset', '## Overview: registration recall',
                   '## Real pairs (manifest)', '## Real pairs, randomly rotated',
                   '## 3DMatch-DD, target voxel 0.1 m', 'well-posed views', 'all views',
                   'rotated by 5 deg', 'shifted by 0.4 m', '- Memory: ', 'VmHWM',
                   '- random rotations per real pair (real_rotated): 1'):
        assert needle in text, needle
    # The headline table comes first: per dataset, RR and time ratio of every method.
    assert text.index('## Headline') < text.index('- command: ') < text.index('## Protocol')
    headline, accepted = text.split('## Headline', 1)[1].split('- command: ', 1)[0].split(
        'RR counts every right answer', 1)
    accepted, alternatives = accepted.split("Right among the registrar's answer", 1)
    # The registrar's answer or one of its alternatives right, beside its RR: never fewer.
    assert '| dataset | pairs | cross_pcr |' in alternatives
    alternative_rows = [line for line in alternatives.splitlines() if line.startswith('| ')][2:]
    assert len(alternative_rows) == len(DATASETS)
    doc = json.loads((out / bench.JSON_NAME).read_text())
    for row in alternative_rows:
        cells = [c.strip() for c in row.strip('|').split('|')]
        with_alternatives = int(cells[2].split('(', 1)[1].split('/', 1)[0])
        # The count is the records' own: the right answers (rank 0) and the pairs whose
        # alternative of some rank is right, against the ground truth of the run.
        records = [p['methods']['cross_pcr'] for p in doc['datasets'][cells[0]]['pairs']]
        assert with_alternatives == sum(1 for r in records if r['alternative_rank'] >= 0)
        for r in records:
            assert (r['alternative_rank'] == 0) == r['success'], r
            assert r['alternative_rank'] <= r['num_alternatives'], r
    assert '| dataset | pairs | ' + ' | '.join(METHODS) + ' |' in headline
    headline_rows = [line for line in headline.splitlines() if line.startswith('| ')][2:]
    assert len(headline_rows) == len(DATASETS)
    for row in headline_rows:
        cells = [c.strip() for c in row.strip('|').split('|')]
        assert cells[2].endswith(', 1.00x'), cells
        assert all('%' in c and c.endswith('x') for c in cells[2:]), cells
    # Then what the self-checking methods accepted and got right, per dataset.
    assert '| dataset | pairs | cross_pcr |' in accepted
    accepted_rows = [line for line in accepted.splitlines() if line.startswith('| ')][2:]
    assert len(accepted_rows) == len(DATASETS)
    assert all('precision' in row for row in accepted_rows)
    header = ('| subset | method | pairs | RR | RR 95 % CI | +/- vs ref. | RE [deg] | '
              'TE [m] | IR | FMR | IR sel. | accepted | precision | accepted & right | '
              'median [s] | p95 [s] | x cross_pcr | peak MiB | max MiB |')
    assert text.count(header) == len(DATASETS)
    rows = [line for line in text.splitlines() if line.startswith('| all | ')]
    assert len(rows) == len(DATASETS) * len(METHODS)
    for row in rows:
        cells = [c.strip() for c in row.strip('|').split('|')]
        assert len(cells) == 19
        assert cells[1] in METHODS
        assert cells[3].endswith(')') and '%' in cells[3]
        # The interval holds the rate.
        rate = float(cells[3].split(' %')[0])
        low, high = (float(v) for v in cells[4].rstrip(' %').split('-'))
        assert low <= rate <= high
        assert (cells[5] == '-') == (cells[1] == 'cross_pcr')
        # Accepted and right: a count and its share for the registrar, '-' for a baseline.
        assert (cells[13] == '-') == (cells[1] != 'cross_pcr'), cells
        float(cells[14])
        float(cells[15])
        assert cells[16].endswith('x')
        assert float(cells[17]) <= float(cells[18])


def test_bench_help_stays_light():
    code = ('import sys\n'
            'from cross_pcr_ros import cli\n'
            'assert cli.main(["bench", "--help"]) == 0\n'
            'heavy = [m for m in ("numpy", "open3d", "torch") if m in sys.modules]\n'
            'assert not heavy, heavy\n')
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo))
    done = subprocess.run([sys.executable, '-c', code], cwd=repo, env=env, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    for option in ('--synthetic-seeds', '--rotations', '--perturbation'):
        assert option in done.stdout


def test_summarize_method_adds_the_time_percentile():
    records = [PairRecord(f'p{i}', 'cross_pcr', np.eye(4), 1.0, 0.01, 0.01, 0.5, 10, True, 'ok',
                          True, float(i)) for i in range(1, 21)]
    summary = bench.summarize_method('cross_pcr', records)
    assert summary.p95_time_s == pytest.approx(np.percentile(np.arange(1, 21), 95))
    assert summary.summary.median_time_s == pytest.approx(10.5)
    assert summary.summary.registration_recall == 1.0
    assert summary.to_dict()['p95_time_s'] == pytest.approx(19.05)
    assert math.isnan(bench.summarize_method('fgr', []).p95_time_s)


def test_parsers():
    assert bench.parse_seeds('1000:1003') == (1000, 1001, 1002)
    assert bench.parse_seeds('3, 5') == (3, 5)
    assert bench.parse_seeds('7') == (7,)
    assert bench.parse_voxels('0.05,0.1') == (0.05, 0.1)
    assert bench.parse_list(' a, ,b ') == ('a', 'b')
    for bad in ('5:5', 'x', '-1', ''):
        with pytest.raises(InputError):
            bench.parse_seeds(bad)
    for bad in ('0', 'a', '-0.1', ''):
        with pytest.raises(InputError):
            bench.parse_voxels(bad)


@pytest.mark.parametrize('args, match', [
    (['--methods', 'cross_pcr,icp'], "unknown method 'icp'"),
    (['--datasets', 'kitti'], "unknown dataset 'kitti'"),
    (['--synthetic-seeds', 'a:b'], 'seeds must be'),
    (['--target-voxels', '0'], 'positive'),
    (['--perturbation', '10'], 'perturbation must be'),
    (['--perturbation', '200,0.5'], 'perturbation must be'),
    (['--rotations', '0', '--datasets', 'real_rotated'], 'rotations must be'),
    (['--datasets', ','], 'the dataset selection is empty'),
    # Options the selected datasets would ignore, and run options with --replot.
    (['--pairs', 'demo', '--datasets', 'synthetic_lidar'], '--pairs applies to the datasets'),
    (['--target-voxels', '0.1', '--datasets', 'real'], '--target-voxels applies to'),
    (['--rotations', '2', '--datasets', 'real,3dmatch_dd'], '--rotations applies to'),
    (['--synthetic-seeds', '1000', '--datasets', 'real'], '--synthetic-seeds applies to'),
    (['--replot', '--methods', 'cross_pcr'], '--methods does not combine with --replot'),
    (['--replot', '--set', 'sparse.top_k=1'], '--set does not combine with --replot'),
])
def test_bad_options_are_user_errors(capsys, tmp_path, args, match):
    status = main(['bench', '--output-dir', str(tmp_path), *args])
    assert status == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / bench.JSON_NAME).exists()


def test_missing_data_folder_is_a_user_error(capsys, tmp_path):
    status = main(['bench', '--data', str(tmp_path), '--datasets', 'real',
                   '--output-dir', str(tmp_path)])
    assert status == 2
    assert 'manifest.json' in capsys.readouterr().err
    with pytest.raises(InputError, match='manifest.json'):
        bench.find_data_dir(tmp_path)


@pytest.mark.skipif(not (DATA / 'manifest.json').is_file(), reason='shared data not present')
def test_unknown_pair_is_a_user_error(capsys, tmp_path):
    status = main(['bench', '--data', str(DATA), '--pairs', 'nope', '--datasets', 'real',
                   '--output-dir', str(tmp_path)])
    assert status == 2
    assert "unknown pair 'nope'" in capsys.readouterr().err


def test_perturbed_guess_has_the_stated_size_and_depends_only_on_the_name():
    rng = np.random.default_rng(3)
    gt = np.eye(4)
    gt[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    gt[:3, 3] = rng.normal(size=3)
    guess = bench.perturbed_guess(gt, 'pair-a', (10.0, 0.5))
    re, te = metrics.transform_errors(guess, gt)
    assert re == pytest.approx(10.0, abs=1e-9) and te == pytest.approx(0.5, abs=1e-12)
    assert not metrics.is_success(re, te)  # the guess alone is no success
    # The rotation turns about the source origin: the guess maps it 0.5 m from the truth and
    # moves a point 1 m in front of it by at most 0.5 m + 2 sin(5 deg).
    point = np.array([0.0, 0.0, 1.0])
    moved = np.linalg.norm(metrics.transform_points(guess, point[None])
                           - metrics.transform_points(gt, point[None]))
    assert moved <= 0.5 + 2 * np.sin(np.radians(5.0)) + 1e-9
    assert np.array_equal(guess, bench.perturbed_guess(gt, 'pair-a', (10.0, 0.5)))
    other = bench.perturbed_guess(gt, 'pair-b', (10.0, 0.5))
    assert not np.allclose(other, guess)
    assert metrics.transform_errors(other, gt) == pytest.approx((10.0, 0.5), abs=1e-9)
    assert np.allclose(bench.perturbed_guess(gt, 'pair-a', (0.0, 0.0)), gt)
    with pytest.raises(InputError, match='perturbation'):
        bench.perturbed_guess(gt, 'pair-a', (10.0, -1.0))


def test_rotate_source_composes_the_ground_truth():
    rng = np.random.default_rng(5)
    source = rng.uniform(-3, 3, size=(500, 3)).astype(np.float32)
    gt = np.eye(4)
    gt[:3, :3] = Rotation.from_euler('zyx', [30, -10, 5], degrees=True).as_matrix()
    gt[:3, 3] = [1.0, -2.0, 0.5]
    angles = []
    for index in range(200):
        R = bench.random_rotation('some-pair', index)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0.999999
        angles.append(np.degrees(Rotation.from_matrix(R).magnitude()))
    # Uniform on SO(3): the angle density is (1 - cos) / pi, so large angles dominate.
    assert max(angles) > 150.0 and np.median(angles) > 100.0
    assert np.array_equal(bench.random_rotation('some-pair', 7), bench.random_rotation(
        'some-pair', 7))
    assert not np.allclose(bench.random_rotation('some-pair', 7),
                           bench.random_rotation('other-pair', 7))
    R = bench.random_rotation('some-pair', 0)
    rotated, new_gt = bench.rotate_source(source, gt, R)
    # Independent: scipy applies the rotation, the old ground truth maps the original points.
    assert np.allclose(rotated, Rotation.from_matrix(R).apply(source), atol=1e-5)
    expected = source.astype(float) @ gt[:3, :3].T + gt[:3, 3]
    assert np.allclose(metrics.transform_points(new_gt, rotated), expected, atol=1e-4)
    assert np.allclose(new_gt[:3, 3], gt[:3, 3])
    assert metrics.rotation_error_deg(new_gt[:3, :3], gt[:3, :3]) == pytest.approx(
        np.degrees(Rotation.from_matrix(R).magnitude()), abs=1e-6)


@pytest.mark.parametrize('kernel_peak', [True, False])
def test_peak_memory_sees_a_200_mb_allocation(kernel_peak):
    if not Path('/proc/self/statm').exists():
        pytest.skip('needs /proc/self/statm')

    def allocate():
        block = np.ones(200 * 2 ** 20 // 8)  # touched pages, so resident
        total = float(block.sum())
        del block
        return total

    with bench.PeakMemory(kernel_peak=kernel_peak) as memory:
        allocate()
    assert 190.0 < memory.peak_mib < 400.0, memory.peak_mib
    with bench.PeakMemory(kernel_peak=kernel_peak) as idle:
        sum(range(10000))
    assert 0.0 <= idle.peak_mib < 20.0, idle.peak_mib
    if memory.kernel_peak:
        # The kernel's mark measured it: no thread took the GIL inside the timing.
        assert memory.samples == 0


def test_peak_memory_thread_samples_while_the_call_runs(monkeypatch):
    if not Path('/proc/self/statm').exists():
        pytest.skip('needs /proc/self/statm')
    import time

    with bench.PeakMemory(interval_s=0.001, kernel_peak=False) as memory:
        block = np.ones(100 * 2 ** 20 // 8)
        time.sleep(0.05)  # releases the GIL: the thread samples the grown RSS
        del block
    assert memory.samples >= 5
    assert memory.peak_mib > 90.0


def test_missing_packages_are_reported_as_not_installed(monkeypatch, tmp_path):
    pytest.importorskip('open3d')
    for module in ('small_gicp', 'probreg', 'probreg.filterreg'):
        monkeypatch.setitem(sys.modules, module, None)  # makes `import module` fail
    assert baselines.availability('small_gicp') == (
        'not installed (pip install small-gicp==1.0.1)')
    assert baselines.availability('filterreg').startswith('not installed')
    assert baselines.availability('o3d_icp') is None

    report = bench.run_bench(datasets=('synthetic_lidar',), seeds=(1000,),
                             methods=('small_gicp', 'filterreg', 'o3d_icp'),
                             config=_fast_config())
    assert set(report.unavailable) == {'small_gicp', 'filterreg'}
    assert report.methods == ('cross_pcr', 'o3d_icp', 'small_gicp', 'filterreg')
    for dataset in report.datasets:
        summaries = dataset.subsets['all']
        assert summaries['o3d_icp'].ran and summaries['o3d_icp'].summary.num_pairs == 1
        for method in ('small_gicp', 'filterreg'):
            assert not summaries[method].ran
            out = summaries[method].to_dict()
            assert out['status'].startswith('not installed') and out['registration_recall'] is None
            assert dataset.records[method][0].reason.startswith('not installed')
    text = bench.format_markdown(report)
    headline = text.split('## Headline', 1)[1].split('RR counts every right answer', 1)[0]
    rows = [line for line in headline.splitlines() if line.startswith('| synthetic')]
    assert rows
    for row in rows:
        cells = [c.strip() for c in row.strip('|').split('|')]
        assert cells[-2:] == ['not installed', 'not installed'], cells
        assert '%' in cells[2] and '%' in cells[3], cells
    assert 'not installed (pip install small-gicp==1.0.1)' in text
    doc = json.loads(json.dumps(report.to_dict(), allow_nan=False))
    assert doc['unavailable']['filterreg'].startswith('not installed')


def test_learned_methods_run_the_default_checkpoint_or_say_why_not(monkeypatch, tmp_path):
    torch = pytest.importorskip('torch')
    from cross_pcr_ros.model import extractor
    from cross_pcr_ros.model.checkpoint import save_checkpoint
    from cross_pcr_ros.model.network import CrossPCRNet, ModelConfig

    monkeypatch.setattr(extractor, 'DEFAULT_CHECKPOINT', tmp_path / 'absent.pt')
    assert bench.learned_availability().startswith('no checkpoint shipped')
    report = bench.run_bench(datasets=('synthetic_lidar',), seeds=(1000,),
                             methods=bench.LEARNED_METHODS, config=_fast_config())
    assert set(report.unavailable) == set(bench.LEARNED_METHODS)
    assert report.environment['hardware']['learned_device'] is None   # it did not run
    # With a (tiny, untrained) checkpoint in place both run through the registrar.
    torch.manual_seed(0)
    config = ModelConfig(widths=(8, 16, 16), dense_dim=8, norm_groups=4, d_model=16,
                         num_heads=2, d_ffn=32, attention_blocks=('self', 'cross'),
                         sparse_dim=16, max_keys=64, gravity_aligned=True)
    net = CrossPCRNet(config)
    monkeypatch.setattr(extractor, 'DEFAULT_CHECKPOINT',
                        save_checkpoint(tmp_path / 'default.pt', net, config, {}))
    assert bench.learned_availability() is None
    report = bench.run_bench(datasets=('synthetic_lidar',), seeds=(1000,),
                             methods=bench.LEARNED_METHODS, config=_fast_config())
    assert report.unavailable == {}
    # The device it ran on (features.device auto: the CPU here), said in the report.
    assert report.environment['hardware']['learned_device'] == str(
        extractor.resolve_device('auto'))
    assert 'the learned backend on ' in bench.format_markdown(report)
    for dataset in report.datasets:
        for method in bench.LEARNED_METHODS:
            (record,) = dataset.records[method]
            assert not record.reason.startswith('error'), record.reason
            assert math.isfinite(record.time_s)
    # A checkpoint the config names needs none shipped.
    named = save_checkpoint(tmp_path / 'named.pt', net, config, {})
    monkeypatch.setattr(extractor, 'DEFAULT_CHECKPOINT', tmp_path / 'absent.pt')
    assert bench._unavailable(bench.LEARNED_METHODS, _fast_config().replace(
        **{'features.checkpoint': str(named)})) == {}
    # A configured checkpoint that does not load: unavailable with the reason, not a run of
    # failures that reads as RR 0 %.
    broken = tmp_path / 'broken.pt'
    broken.write_bytes(b'not a checkpoint')
    config = _fast_config().replace(**{'features.checkpoint': str(broken)})
    unavailable = bench._unavailable(('cross_pcr',) + tuple(bench.LEARNED_METHODS), config)
    assert set(unavailable) == set(bench.LEARNED_METHODS)
    assert all(why.startswith('the checkpoint does not load') and str(broken) in why
               for why in unavailable.values()), unavailable


def _fast_config():
    from cross_pcr_ros.core.config import RegistrarConfig

    return RegistrarConfig().replace(**{'refinement.method': 'none'})


def test_parse_perturbation():
    assert bench.parse_perturbation('10,0.5') == (10.0, 0.5)
    assert bench.parse_perturbation(' 0 , 0 ') == (0.0, 0.0)
    for bad in ('10', '10,0.5,1', 'a,b', '-1,0.5', '181,0.5', '10,-0.1', ''):
        with pytest.raises(InputError, match='perturbation'):
            bench.parse_perturbation(bad)


def test_summarize_method_ratios_and_memory():
    def record(name, method, time_s, memory):
        return bench.BenchRecord(name, method, np.eye(4), 1.0, 0.01, 0.01, math.nan, 0, None,
                                 '', True, time_s, memory)

    ours = [record(f'p{i}', 'cross_pcr', 2.0 * (i + 1), 100.0) for i in range(3)]
    theirs = [record(f'p{i}', 'o3d_icp', 0.5 * (i + 1), m) for i, m in enumerate((5, 7, 30))]
    summary = bench.summarize_method('o3d_icp', theirs, reference=ours)
    assert summary.time_ratio == pytest.approx(0.25)
    assert math.isnan(summary.time_ratio_guess)
    assert summary.median_peak_memory_mib == 7 and summary.max_peak_memory_mib == 30
    assert math.isnan(summary.summary.inlier_ratio)
    assert summary.to_dict()['status'] == 'ok'


def test_noisy_gravity_is_the_true_down_off_by_the_stated_error():
    from scipy.spatial.transform import Rotation

    from cross_pcr_ros.evaluation.bench import GRAVITY_ERROR_DEG, noisy_gravity

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', [30, -50, 100], degrees=True).as_matrix()
    down = np.array([0.0, 0.0, -1.0])
    g = noisy_gravity(T, 'pair-a', down)
    true = T[:3, :3].T @ down
    assert np.linalg.norm(g) == pytest.approx(1.0)
    assert np.degrees(np.arccos(np.clip(g @ true, -1, 1))) == pytest.approx(GRAVITY_ERROR_DEG)
    assert np.array_equal(g, noisy_gravity(T, 'pair-a', down))
    assert not np.allclose(g, noisy_gravity(T, 'pair-b', down))


def test_quick_bench_draws_its_figure_and_links_it(quick_run):
    pytest.importorskip('matplotlib')
    _, out = quick_run
    png = out / bench.PLOT_NAME
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    text = (out / bench.MARKDOWN_NAME).read_text()
    headline = text.split('## Headline', 1)[1].split('## Protocol', 1)[0]
    assert f']({bench.PLOT_NAME})' in headline


def test_recall_grid_reads_the_document_and_marks_what_did_not_run():
    def summary(recall, pairs=4, status='ok'):
        return {'registration_recall': recall, 'num_pairs': pairs, 'median_time_s': 1.0,
                'status': status}
    document = {'methods': ['cross_pcr', 'fgr', 'small_gicp'], 'datasets': {
        'real': {'subsets': {'all': {'methods': {
            'cross_pcr': summary(0.75), 'fgr': summary(0.25),
            'small_gicp': summary(None, pairs=0, status='not installed')}}}},
        'empty': {'subsets': {'all': {'methods': {
            'cross_pcr': summary(None, pairs=0), 'fgr': summary(None, pairs=0)}}}},
        'synthetic': {'subsets': {'all': {'methods': {
            'cross_pcr': summary(0.5), 'fgr': summary(0.0)}}}}}}
    rows, methods, grid = bench.recall_grid(document)
    assert rows == ['real', 'synthetic'] and methods == document['methods']
    np.testing.assert_array_equal(grid[:, :2], [[75.0, 25.0], [50.0, 0.0]])
    assert np.isnan(grid[:, 2]).all()


def test_replot_draws_the_figure_from_a_stored_json(quick_run, tmp_path, capsys):
    pytest.importorskip('matplotlib')
    _, out = quick_run
    (tmp_path / bench.JSON_NAME).write_text((out / bench.JSON_NAME).read_text())
    assert main(['bench', '--replot', '--output-dir', str(tmp_path)]) == 0
    assert (tmp_path / bench.PLOT_NAME).read_bytes()[:4] == b'\x89PNG'
    assert not (tmp_path / bench.MARKDOWN_NAME).exists()  # nothing else is written


@pytest.mark.parametrize('content, match', [(None, 'cannot read'), ('{"x": 1', 'cannot read'),
                                            ('{"methods": []}', 'not a benchmarks.json')])
def test_replot_of_a_missing_or_foreign_json_is_a_user_error(tmp_path, capsys, content, match):
    if content is not None:
        (tmp_path / bench.JSON_NAME).write_text(content)
    if match == 'not a benchmarks.json':
        pytest.importorskip('matplotlib')
    assert main(['bench', '--replot', '--output-dir', str(tmp_path)]) == 2
    assert match in capsys.readouterr().err


def test_noisy_height_is_the_true_height_off_by_the_stated_error():
    from cross_pcr_ros.evaluation.bench import HEIGHT_ERROR, noisy_height

    T = np.eye(4)
    T[:3, 3] = [1.0, -2.0, 1.3]
    down = np.array([0.0, 0.0, -1.0])
    heights = {name: noisy_height(T, name, down) for name in (f'pair-{i}' for i in range(40))}
    assert all(abs(abs(h - 1.3) - HEIGHT_ERROR) < 1e-12 for h in heights.values())
    assert {h > 1.3 for h in heights.values()} == {True, False}  # both signs are drawn
    assert noisy_height(T, 'pair-0', down) == heights['pair-0']
    # Along another down axis: the coordinate of the origin along its opposite.
    assert abs(noisy_height(T, 'pair-0', np.array([0.0, 1.0, 0.0])) - 2.0) == \
        pytest.approx(HEIGHT_ERROR)


def test_planar_methods_give_the_registrar_gravity_and_the_height(monkeypatch):
    from cross_pcr_ros.core import Registrar

    calls = []
    original = Registrar.register

    def spy(self, source, target, **kwargs):
        calls.append(kwargs)
        return original(self, source, target, **kwargs)

    monkeypatch.setattr(Registrar, 'register', spy)
    report = bench.run_bench(datasets=('synthetic_lidar',), seeds=(1000,),
                             methods=bench.HEIGHT_METHODS, config=_fast_config())
    for dataset in report.datasets:
        for method in bench.HEIGHT_METHODS:
            assert len(dataset.records[method]) >= 1
    # cross_pcr (always run) gets neither; the planar methods gravity and a height, the guess
    # method the guess too.
    plain = [c for c in calls if c.get('source_height') is None]
    planar = [c for c in calls if c.get('source_height') is not None]
    assert plain and all(c.get('gravity_source') is None for c in plain)
    assert planar and all(c.get('gravity_source') is not None for c in planar)
    assert {c.get('init_T_target_source') is None for c in planar} == {True, False}
    assert all(math.isfinite(c['source_height']) for c in planar)


def test_the_tracking_method_runs_the_registrar_in_track_mode_from_the_guess(monkeypatch):
    from cross_pcr_ros.core import Registrar

    calls = []
    original = Registrar.register

    def spy(self, source, target, **kwargs):
        calls.append((self.config.prior.mode, kwargs.get('init_T_target_source') is not None))
        return original(self, source, target, **kwargs)

    monkeypatch.setattr(Registrar, 'register', spy)
    report = bench.run_bench(datasets=('synthetic_lidar',), seeds=(1000,),
                             methods=(bench.CROSS_PCR_GUESS, bench.CROSS_PCR_TRACK),
                             config=_fast_config())
    for dataset in report.datasets:
        assert len(dataset.records[bench.CROSS_PCR_TRACK]) >= 1
    assert ('track', True) in calls and ('restrict', True) in calls
    assert all(guessed for mode, guessed in calls if mode == 'track')
    assert bench.paired_reference(bench.CROSS_PCR_TRACK, bench.METHODS) == 'cross_pcr_guess'


def test_paired_counts_compare_two_methods_pair_by_pair():
    from types import SimpleNamespace as Record

    mine = [Record(name=n, success=ok) for n, ok in
            [('a', True), ('b', True), ('c', False), ('d', False), ('e', True)]]
    theirs = [Record(name=n, success=ok) for n, ok in
              [('a', True), ('b', False), ('c', True), ('d', False), ('f', True)]]
    # b only mine, c only theirs; e and f have no partner.
    assert bench.paired_counts(mine, theirs) == (1, 1)
    assert bench.paired_counts(theirs, mine) == (1, 1)
    assert bench.paired_counts(mine, theirs, {'a', 'b'}) == (1, 0)
    assert bench.paired_counts(mine, mine) == (0, 0)


def test_a_local_method_is_paired_with_the_registrar_from_the_same_guess():
    everything = bench.METHODS
    assert bench.paired_reference('small_gicp', everything) == 'cross_pcr_guess'
    assert bench.paired_reference('cross_pcr_planar_guess', everything) == 'cross_pcr_guess'
    # The registrar from the guess itself, the global methods, and a run without it: cross_pcr.
    assert bench.paired_reference('cross_pcr_guess', everything) == 'cross_pcr'
    assert bench.paired_reference('fpfh_ransac', everything) == 'cross_pcr'
    assert bench.paired_reference('cross_pcr_gravity', everything) == 'cross_pcr'
    assert bench.paired_reference('o3d_icp', ['cross_pcr', 'o3d_icp']) == 'cross_pcr'


def test_ransac_at_equal_settings_runs_at_the_registrars_voxel(monkeypatch):
    pytest.importorskip('open3d')
    calls = []
    original = baselines.run_baseline

    def spy(name, source, target, *, voxel_size, **kwargs):
        calls.append((name, voxel_size))
        return original(name, source, target, voxel_size=voxel_size, **kwargs)

    monkeypatch.setattr(baselines, 'run_baseline', spy)
    config = _fast_config()
    report = bench.run_bench(datasets=('synthetic_lidar',), seeds=(1000,),
                             methods=('fpfh_ransac', bench.FPFH_RANSAC_EQUAL), config=config)
    lidar = bench.PROFILES['synthetic_lidar']
    # Both are Open3D's FPFH + RANSAC: one at the voxel tuned for it, one at the registrar's
    # (the two differ for these pairs, so the test tells them apart).
    assert lidar.baseline_voxel != config.pyramid.voxel_size
    pairs = len(report.datasets[0].records['fpfh_ransac'])
    assert pairs >= 1
    assert sorted(set(calls)) == [('fpfh_ransac', config.pyramid.voxel_size),
                                  ('fpfh_ransac', lidar.baseline_voxel)]
    # One call per pair and method, and one untimed warm-up call per method.
    assert len(calls) == 2 * pairs * len(report.datasets) + 2
    for dataset in report.datasets:
        records = dataset.records[bench.FPFH_RANSAC_EQUAL]
        assert records and all(r.method == bench.FPFH_RANSAC_EQUAL for r in records)
        # Like the other RANSAC rows: the IR of its inlier matches, no self-check.
        assert all(math.isfinite(r.selected_inlier_ratio) and r.accepted is None
                   for r in records)
    assert bench.FPFH_RANSAC_EQUAL in bench.method_settings(config)


def test_the_local_baselines_start_from_the_registrars_widest_guess_gate(monkeypatch, tmp_path):
    """From the same guess both reach as far: the baselines' first gate is the larger of
    their own 4 voxels and the registrar's widest refinement gate of a guess (0.6 m)."""
    from cross_pcr_ros.core.registrar import GUESS_SCHEDULE

    config = RegistrarConfig()
    widest = (GUESS_SCHEDULE[0] * config.refinement.max_correspondence_distance
              * config.pyramid.voxel_size)
    assert widest == pytest.approx(0.6)
    assert bench.local_first_gate(0.05) == pytest.approx(0.6)
    assert bench.local_first_gate(0.25) == pytest.approx(baselines.COARSE_GATE * 0.25)
    gates = []

    def spy(name, source, target, init, *, voxel_size, max_correspondence_distance=None):
        gates.append((name, voxel_size, max_correspondence_distance))
        return baselines.BaselineResult(name, np.asarray(init, np.float64), 0.01)

    monkeypatch.setattr(baselines, 'run_local', spy)
    report = bench.run_bench(datasets=('synthetic_lidar',), seeds=(1000,),
                             methods=('o3d_icp',), config=_fast_config())
    assert gates and len(report.datasets[0].records['o3d_icp']) >= 1
    for name, voxel, gate in gates:
        assert name == 'o3d_icp'
        assert gate == pytest.approx(bench.local_first_gate(voxel, _fast_config()))

    # The report replaces its files whole; a figure of an older run does not stay beside it.
    (tmp_path / bench.PLOT_NAME).write_bytes(b'old figure')
    (tmp_path / bench.JSON_NAME).write_text('{}')
    monkeypatch.setattr(bench, 'write_plot', lambda document, path: False)
    bench.write_report(report, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([bench.JSON_NAME,
                                                                  bench.MARKDOWN_NAME])
    assert json.loads((tmp_path / bench.JSON_NAME).read_text())['methods']
    assert 'accepted & right' in (tmp_path / bench.MARKDOWN_NAME).read_text()


def test_an_unexpected_error_on_one_pair_is_recorded_and_the_run_goes_on(monkeypatch):
    """A defect that raises on one pair is that pair's failure with its error, not the end of
    a half-hour run without a report."""
    from cross_pcr_ros.core import RegistrarConfig

    runner = bench._Runner(RegistrarConfig(), [bench.CROSS_PCR], {}, (10.0, 0.5), 1, None)
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-1, 1, (400, 3)).astype(np.float32)
    pair = runner._pair('p', cloud, cloud.copy(), np.eye(4))
    registrar = runner._registrar(bench.PROFILES['synthetic_sfm'], False)

    def defect(*args, **kwargs):
        raise ValueError('operands could not be broadcast together')

    monkeypatch.setattr(registrar, 'register', defect)
    record = runner._run(bench.CROSS_PCR, pair, bench.PROFILES['synthetic_sfm'])
    assert not record.success and record.accepted is False
    assert record.reason == 'error: ValueError: operands could not be broadcast together'


def test_each_method_runs_once_untimed_before_its_first_record(monkeypatch):
    """The first call of a method in the process pays for code run for the first time: it is
    made once, untimed and thrown away, and every record after it is measured; the progress
    count and the records see only the measured calls."""
    from cross_pcr_ros.core import RegistrarConfig

    seen = []
    runner = bench._Runner(RegistrarConfig(), [bench.CROSS_PCR], {}, (10.0, 0.5), 2,
                           lambda done, total, record: seen.append(done))
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-1, 1, (400, 3)).astype(np.float32)
    pairs = [runner._pair(name, cloud, cloud.copy(), np.eye(4)) for name in ('a', 'b')]
    registrar = runner._registrar(bench.PROFILES['synthetic_sfm'], False)
    calls = []
    real = registrar.register
    monkeypatch.setattr(registrar, 'register', lambda *a, **k: calls.append(1) or real(*a, **k))
    records = [runner._run(bench.CROSS_PCR, pair, bench.PROFILES['synthetic_sfm'])
               for pair in pairs]
    assert len(calls) == 3 and seen == [1, 2] and runner.done == 2
    assert [r.name for r in records] == ['a', 'b']


def test_peak_memory_collects_garbage_before_the_call(monkeypatch):
    """An earlier call's garbage is collected on entry, not inside the measured call."""
    collected = []
    monkeypatch.setattr(bench.gc, 'collect', lambda *a: collected.append(1) or 0)
    with bench.PeakMemory():
        assert collected == [1]
    assert collected == [1]


def test_the_memory_method_says_whether_the_kernel_mark_took_part():
    from cross_pcr_ros.evaluation.bench import PeakMemory

    assert 'VmHWM reset per call' in PeakMemory.describe(True)
    refused = PeakMemory.describe(False)
    assert 'refused the reset' in refused and 'reset per call' not in refused


def test_ir_sel_of_the_registrar_is_the_ir_of_the_correspondences_its_answer_agrees_with():
    """IR sel.: of the registrar's final correspondences, those within the inlier distance under
    its answer, judged under the ground truth (computed here from the residuals directly)."""
    from cross_pcr_ros.core import Registrar
    from cross_pcr_ros.data.synthetic import make_well_posed_pair

    pair = make_well_posed_pair(1)
    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'restrict'}))
    guess = bench.perturbed_guess(pair.T_target_source, 'ir-sel')
    result = registrar.register(pair.source, pair.target, init_T_target_source=guess)
    src, tgt = result.correspondences_source, result.correspondences_target
    assert len(src) > 100

    def residual(T):
        return np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - tgt, axis=1)

    cfg = registrar.config
    agree = residual(result.T_target_source) < cfg.acceptance.inlier_distance * \
        cfg.pyramid.voxel_size
    true = residual(pair.T_target_source) < metrics.INLIER_THRESHOLD
    assert agree.sum() > 10 and not agree.all()
    ir, selected = bench.registrar_inlier_ratios(result, pair.T_target_source)
    assert ir == pytest.approx(true.mean())
    assert selected == pytest.approx(true[agree].mean())
    assert selected > ir


def test_alternative_rank_finds_the_first_right_alternative_and_the_summary_counts_it():
    """0 for a right answer, the 1-based rank of the first right alternative, -1 for none; the
    summary counts the pairs with any of them right, for the registrar's methods only."""
    gt = np.eye(4)
    near = np.eye(4)
    near[:3, 3] = [0.1, 0.0, 0.0]            # within 0.3 m
    far = np.eye(4)
    far[:3, 3] = [1.0, 0.0, 0.0]
    turned = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about z
    assert bench.alternative_rank(True, np.zeros((0, 4, 4)), gt) == 0
    assert bench.alternative_rank(False, np.stack([far, turned, near, near]), gt) == 3
    assert bench.alternative_rank(False, np.stack([far, turned]), gt) == -1
    assert bench.alternative_rank(False, np.zeros((0, 4, 4)), gt) == -1

    def record(method, success, rank):
        return bench.BenchRecord('p', method, np.eye(4), 1.0, 0.01, 0.01, math.nan, 0, False,
                                 'ambiguous', success, 1.0, alternative_rank=rank,
                                 num_alternatives=None if rank is None else 2)

    records = [record('cross_pcr', True, 0), record('cross_pcr', False, 2),
               record('cross_pcr', False, -1), record('cross_pcr', False, None)]
    summary = bench.summarize_method('cross_pcr', records)
    assert summary.num_right_with_alternatives == 2
    assert summary.to_dict()['num_right_with_alternatives'] == 2
    assert records[1].to_dict()['alternative_rank'] == 2
    baseline = [bench.BenchRecord('p', 'fgr', np.eye(4), 1.0, 0.01, 0.01, 0.1, 5, None, '',
                                  True, 1.0)]
    assert bench.summarize_method('fgr', baseline).num_right_with_alternatives is None
