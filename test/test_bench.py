"""The benchmark suite (``cross-pcr bench``): a quick run on a tiny subset, and its helpers."""

import json
import math
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from cross_pcr_ros.cli import main
from cross_pcr_ros.core.errors import InputError
from cross_pcr_ros.evaluation import bench
from cross_pcr_ros.evaluation.evaluate import PairRecord

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'
DEMO = '3dmatch-geotransformer-demo'
METHODS = ['cross_pcr', 'fgr']
DATASETS = {'real', '3dmatch_dd_0.1', 'synthetic_lidar_all_views', 'synthetic_lidar_well_posed'}
SUMMARY_KEYS = {'num_pairs', 'num_successes', 'registration_recall', 'inlier_ratio',
                'feature_matching_recall', 'rotation_error_deg', 'translation_error',
                'median_time_s', 'num_accepted', 'acceptance_precision', 'p95_time_s'}


@pytest.fixture(scope='module')
def quick_run(tmp_path_factory):
    """One real pair (plain and 3DMatch-DD 0.1 m), 2 synthetic LiDAR seeds, 2 methods."""
    pytest.importorskip('open3d')
    if not (DATA / 'manifest.json').is_file():
        pytest.skip('shared data folder not present')
    out = tmp_path_factory.mktemp('bench')
    argv = ['bench', '--quick', '--output-dir', str(out), '--data', str(DATA), '--pairs', DEMO,
            '--synthetic-seeds', '1000:1002', '--methods', ','.join(METHODS),
            '--datasets', 'real,3dmatch_dd,synthetic_lidar', '--target-voxels', '0.1']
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
    assert doc['methods'] == METHODS
    assert doc['settings']['synthetic_seeds'] == [1000, 1001]
    assert set(doc['datasets']) == DATASETS

    real = doc['datasets']['real']
    assert real['num_pairs'] == 1 and real['pairs'][0]['name'] == DEMO
    assert real['profiles'][0]['config']['pyramid']['voxel_size'] == pytest.approx(0.05)
    assert doc['datasets']['3dmatch_dd_0.1']['profiles'][0]['baseline_voxel'] == 0.1
    views = doc['datasets']['synthetic_lidar_all_views']
    assert set(views['subsets']) == {'all', 'well_posed', 'degenerate', 'low_overlap'}
    assert sum(views['subsets'][s]['num_pairs']
               for s in ('well_posed', 'degenerate', 'low_overlap')) == 2
    well_posed = doc['datasets']['synthetic_lidar_well_posed']
    assert all(p['tags']['difficulty'] == 'well_posed' for p in well_posed['pairs'])

    for key, dataset in doc['datasets'].items():
        assert dataset['num_pairs'] == len(dataset['pairs']) >= 1, key
        for pair in dataset['pairs']:
            assert set(pair['methods']) == set(METHODS)
            for record in pair['methods'].values():
                assert record['time_s'] is not None and record['time_s'] > 0
                assert record['rotation_error_deg'] is not None
        all_pairs = dataset['subsets']['all']
        assert all_pairs['num_pairs'] == dataset['num_pairs']
        for method, summary in all_pairs['methods'].items():
            assert set(summary) == SUMMARY_KEYS
            assert 0.0 <= summary['registration_recall'] <= 1.0
            assert summary['median_time_s'] <= summary['p95_time_s']
            # Only the registrar checks itself; the baselines have no verdict.
            assert (summary['num_accepted'] is None) == (method != 'cross_pcr')
    for where, value in _numbers(doc):
        assert math.isfinite(value), where


def test_quick_bench_writes_markdown_tables(quick_run):
    status, out = quick_run
    text = (out / bench.MARKDOWN_NAME).read_text()
    assert text.startswith('# Benchmarks\n')
    assert 'Quick mode' in text
    assert '`cross-pcr bench --quick' in text
    for needle in ('- hardware: ', '- versions: ', 'numpy ', 'open3d ', 'scipy ', '- date: ',
                   '## Protocol', '## Settings per dataset', '## Overview: registration recall',
                   '## Real pairs (manifest)', '## 3DMatch-DD, target voxel 0.1 m',
                   'well-posed views', 'all views'):
        assert needle in text, needle
    header = ('| subset | method | pairs | RR | RE [deg] | TE [m] | IR | FMR | accepted | '
              'precision | median [s] | p95 [s] |')
    assert text.count(header) == len(DATASETS)
    rows = [line for line in text.splitlines() if line.startswith('| all | ')]
    assert len(rows) == len(DATASETS) * len(METHODS)
    for row in rows:
        cells = [c.strip() for c in row.strip('|').split('|')]
        assert len(cells) == 12
        assert cells[1] in METHODS
        assert cells[3].endswith(')') and '%' in cells[3]
        float(cells[10])
        float(cells[11])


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
    assert '--synthetic-seeds' in done.stdout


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
