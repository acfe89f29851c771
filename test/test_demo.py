"""``make demo`` end to end: simulation, the node in a child process, two registration phases."""

import os
import subprocess
import sys
import tempfile


def test_demo_runs_both_phases_and_reports_the_error(new_domain_id):
    env = dict(os.environ)
    env['RMW_IMPLEMENTATION'] = 'rmw_fastrtps_cpp'
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_LOG_DIR'] = tempfile.mkdtemp(prefix='cross_pcr_demo_test_')
    domain = new_domain_id()
    proc = subprocess.run(
        [sys.executable, '-m', 'cross_pcr_ros.demo', '--domain-id', str(domain), '--timeout',
         '150'], env=env, capture_output=True, text=True, timeout=220)
    out = proc.stdout
    assert proc.returncode == 0, out + proc.stderr
    assert '1) global relocalisation' in out
    assert '2) localisation from a rough initial guess' in out
    assert out.count('[demo] node status: accepted=') == 2
    # The prior-guided phase of the default scene is accepted and right (deterministic seed).
    phase2 = out.split('2) localisation')[1]
    assert 'accepted=true' in phase2 and 'SUCCESS' in phase2, out
