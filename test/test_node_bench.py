"""``cross_pcr_ros.evaluation.node_bench``: a short real run against the node in its own process.

The benchmark runs in a fresh interpreter (``python -m cross_pcr_ros.evaluation.node_bench``):
Fast DDS reads the shared-memory profile when a process creates its first participant, and the
other tests of this session create theirs without it.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from cross_pcr_ros.evaluation import node_bench

ROOT = Path(__file__).resolve().parents[1]
DURATION, RATE = 4.0, 5.0


@pytest.fixture(scope='module')
def bench_run(tmp_path_factory, new_domain_id):
    """``(report, stdout, output dir)`` of a 4 s run at 5 Hz: 50k-point map, 160 x 120 frames,
    one node parameter given on the command line."""
    out = tmp_path_factory.mktemp('node_bench')
    path = [str(ROOT)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(path),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', RMW_IMPLEMENTATION='rmw_fastrtps_cpp')
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)   # the benchmark picks the shipped profile
    done = subprocess.run(
        [sys.executable, '-m', 'cross_pcr_ros.evaluation.node_bench', '--duration', str(DURATION),
         '--rate', str(RATE), '--map-points', '50000', '--frames', '4', '--width', '160',
         '--height', '120', '--domain-id', str(new_domain_id()), '--timeout', '40',
         '--param', 'ros.motion_model:=none', '--output-dir', str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=150)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    report = json.loads((out / 'node_throughput.json').read_text())
    return report, done.stdout, out


def test_report_has_every_section(bench_run):
    report, stdout, out = bench_run
    assert set(node_bench.REPORT_KEYS) <= set(report)
    assert report['command'].startswith('python -m cross_pcr_ros.evaluation.node_bench')
    assert report['settings']['dds_profile'] == 'config/fastdds_shm.xml'
    assert report['scene']['map_points'] == 50000
    assert report['scene']['frame_bytes'] == 160 * 120 * 12          # organised xyz float32
    assert report['hardware']['cores'] >= 1 and len(report['hardware']['load_average_end']) == 3
    assert report['versions']['rclpy'] and report['date']
    for line in ('published', 'received by the node', 'registered', 'dropped by design',
                 'latency stamp -> ~/transform', 'node RSS [MiB]', 'node CPU', 'other processes'):
        assert line in stdout
    page = (out / 'node_throughput.md').read_text()
    assert node_bench.MARKER_BEGIN in page and node_bench.MARKER_END in page
    assert '| registered |' in page


def test_frames_are_received_registered_and_accounted_for(bench_run):
    frames = bench_run[0]['frames']
    assert frames['published'] == round(DURATION * RATE)
    assert frames['received'] >= 1 and frames['registered'] >= 1
    assert frames['registered'] == frames['accepted'] + frames['rejected']
    handled = (frames['registered'] + frames['dropped_latest_frame_wins'] + frames['skipped']
               + frames['failed_registrations'])
    assert handled <= frames['received'] <= frames['published']
    assert frames['unfinished_at_end'] == frames['received'] - handled
    assert frames['not_delivered'] == frames['published'] - frames['received']
    assert frames['errors'] == 0 and frames['skipped'] == 0
    assert frames['failed_registrations'] == 0
    # ros.publish_rejected_transform: every registered frame answers on ~/transform
    assert 1 <= frames['transforms_received'] <= frames['registered']


def test_registrations_that_raised_are_reported_as_failed_not_skipped(bench_run):
    import copy

    report = copy.deepcopy(bench_run[0])
    rows = dict(node_bench._rows(report))
    assert 'failed' not in rows['registered']          # none: the line as before
    report['frames'].update(failed_registrations=3, errors=3)
    assert '; 3 failed with an error (3 errors)' in dict(node_bench._rows(report))['registered']


def test_latencies_are_finite_positive_and_ordered(bench_run):
    report = bench_run[0]
    latency = report['latency_ms']
    assert latency['count'] == report['frames']['transforms_received']
    for key in ('median', 'p95', 'min', 'max'):
        assert math.isfinite(latency[key]) and latency[key] > 0
    assert latency['min'] <= latency['median'] <= latency['p95'] <= latency['max']
    registration = report['node_timing_ms']['registration']
    assert registration['count'] >= 1 and registration['min'] > 0
    # a transform cannot come back before the node has registered the cloud
    assert latency['min'] >= 0.9 * registration['min']
    # The frames are views of the map (4 of them, cycled): each accepted answer is near the
    # truth (a run measured 0.07 m and 1.4 deg at worst), and some are accepted.
    accuracy = report['accuracy']
    assert accuracy['accepted'] >= 1
    assert accuracy['te_max_m'] < 0.15 and accuracy['re_max_deg'] < 3.0


def test_memory_and_cpu_are_sampled(bench_run):
    report = bench_run[0]
    rss = report['memory']['rss_mib']
    # The sampler runs through the run (a loaded machine may delay some of its ticks).
    assert rss['samples'] >= int(DURATION / node_bench.RSS_PERIOD) // 2
    assert 20.0 < rss['start'] <= rss['max'] and rss['end'] <= rss['max']
    assert report['memory']['vm_hwm_mib'] >= rss['max']
    assert rss['slope_second_half_per_min'] is not None and len(rss['floor_second_half']) == 2
    assert len(report['memory']['series_s_mib']) == rss['samples']
    cpu = report['cpu']
    assert 0.0 < cpu['node_cores'] <= report['hardware']['cores'] + 0.1
    assert 0.0 <= cpu['driver_cores'] and cpu['machine_busy_cores'] >= cpu['node_cores'] - 0.1


def test_write_outputs_keeps_the_hand_written_page(bench_run, tmp_path):
    report = bench_run[0]
    page = tmp_path / 'node_throughput.md'
    page.write_text(f'# Title\n\nhand-written\n\n{node_bench.MARKER_BEGIN}\nold figures\n'
                    f'{node_bench.MARKER_END}\n\n## After\n')
    node_bench.write_outputs(report, tmp_path)
    text = page.read_text()
    assert text.startswith('# Title\n\nhand-written\n\n') and text.endswith('\n\n## After\n')
    assert 'old figures' not in text and text.count(node_bench.MARKER_BEGIN) == 1
    assert f"| published | {report['frames']['published']} clouds" in text
    assert json.loads((tmp_path / 'node_throughput.json').read_text()) == report


def test_summarize_series_reports_the_second_half_slope():
    t = np.arange(0.0, 60.0, 0.5)
    flat_then_rising = np.where(t < 30.0, 100.0, 100.0 + (t - 30.0) / 60.0 * 12.0)
    summary = node_bench.summarize_series(t, flat_then_rising)
    assert summary['samples'] == len(t) and summary['start'] == 100.0
    assert math.isclose(summary['slope_second_half_per_min'], 12.0, rel_tol=1e-6)
    assert math.isclose(summary['max'], summary['end'])
    flat = node_bench.summarize_series(t, np.full(len(t), 7.0))
    assert abs(flat['slope_second_half_per_min']) < 1e-9
    assert abs(flat['floor_slope_second_half_per_min']) < 1e-9
    # a flat floor with peaks: the floor slope is 0, the floor the flat level
    peaks = np.where(np.arange(len(t)) % 7 == 3, 150.0, 100.0)
    peaks[-20:-16] = 150.0                   # a 2 s peak, shorter than a floor block
    spiky = node_bench.summarize_series(t, peaks)
    assert spiky['floor_second_half'] == [100.0, 100.0] and spiky['max'] == 150.0
    assert abs(spiky['floor_slope_second_half_per_min']) < 1e-9
    assert abs(spiky['slope_second_half_per_min']) > 1.0
    creep = node_bench.summarize_series(t, peaks + t / 60.0 * 3.0)
    assert math.isclose(creep['floor_slope_second_half_per_min'], 3.0, rel_tol=0.15)
    assert node_bench.summarize_series([], [])['slope_second_half_per_min'] is None
    with pytest.raises(ValueError):
        node_bench.summarize_series([0.0, 1.0], [1.0])


def test_add_arguments_defaults_are_the_issue_figures():
    import argparse

    args = node_bench.add_arguments(argparse.ArgumentParser()).parse_args([])
    assert (args.duration, args.rate, args.map_points) == (60.0, 30.0, 1_000_000)
    assert args.output_dir == Path('docs') and not args.unorganized


def test_extra_parameters_reach_the_node_after_the_benchmarks_own(bench_run):
    report, _, _ = bench_run
    settings = report['settings']
    assert settings['node_parameters'] == [*node_bench.NODE_PARAMETERS, 'ros.motion_model:=none']
    assert settings['node_command'].endswith('-p ros.motion_model:=none')


def test_malformed_extra_parameters_are_refused_before_anything_runs():
    import argparse

    args = node_bench.add_arguments(argparse.ArgumentParser()).parse_args(
        ['--param', 'prior.mode:=restrict', '--param', 'ros.threads:=2'])
    assert args.param == ['prior.mode:=restrict', 'ros.threads:=2']
    for bad in ('prior.mode=restrict', ':=3'):
        with pytest.raises(ValueError, match='name:=value'):
            node_bench.run_node_bench(parameters=[bad])


def test_machine_cpu_keeps_the_hypervisors_steal_apart(monkeypatch):
    """Steal is time the hypervisor gave other machines: it used to count as busy, so as the
    CPU use of 'other processes' here."""
    import os

    from cross_pcr_ros.evaluation import node_bench

    class FakePath:
        def __init__(self, path):
            assert path == '/proc/stat'

        def read_text(self):
            return 'cpu  100 20 30 400 5 6 7 50 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n'

    monkeypatch.setattr(node_bench, 'Path', FakePath)
    tick = os.sysconf('SC_CLK_TCK')
    cpu = node_bench._machine_cpu()
    assert cpu['busy'] == pytest.approx((100 + 20 + 30 + 6 + 7) / tick)
    assert cpu['steal'] == pytest.approx(50 / tick) and cpu['nice'] == pytest.approx(20 / tick)
    assert cpu['total'] == pytest.approx(618 / tick)
