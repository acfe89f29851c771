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
    # The first phase's answer and the alternatives it was weighed against, each measured.
    phase1 = out.split('1) global relocalisation')[1].split('2) localisation')[0]
    assert '/registrar/candidates: the answer and' in phase1, out
    assert '[demo]   answer: ' in phase1 and 'from the ground truth' in phase1
    # The prior-guided phase of the default scene is accepted and right (deterministic seed).
    phase2 = out.split('2) localisation')[1]
    assert 'accepted=true' in phase2 and 'SUCCESS' in phase2, out


def test_exit_status_fails_on_any_accepted_wrong_answer():
    from cross_pcr_ros.demo import exit_status

    assert exit_status(['rejected', 'success']) == 0
    assert exit_status(['success', 'success']) == 0
    # An accepted wrong pose is a localiser's worst answer: the other one's success hides none.
    assert exit_status(['accepted_wrong', 'success']) == 1
    assert exit_status(['rejected', 'rejected']) == 1


class _Pair:
    def __init__(self, T):
        self.T_target_source = T


def _transform(T):
    from geometry_msgs.msg import TransformStamped
    from scipy.spatial.transform import Rotation

    msg = TransformStamped()
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (
        float(v) for v in T[:3, 3])
    q = msg.transform.rotation
    q.x, q.y, q.z, q.w = (float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat())
    return msg


def test_an_answer_that_stays_at_the_guess_is_no_success(capsys):
    """The guess itself is 10 deg off, within the criterion's 15 deg, and 0.3 m off, a rounding
    over its 0.3 m: handed back, it used to count as a SUCCESS of the second phase."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from cross_pcr_ros.core.geometry import relative_motion
    from cross_pcr_ros.demo import _report, GUESS_SHIFT, GUESS_TURN_DEG

    truth = np.eye(4)
    truth[:3, 3] = [1.0, 2.0, 1.2]
    near_guess = truth.copy()
    near_guess[:3, :3] = Rotation.from_euler('z', GUESS_TURN_DEG - 0.5, degrees=True).as_matrix()
    near_guess[:3, 3] += 0.95 * GUESS_SHIFT
    guess = (GUESS_TURN_DEG, float(np.linalg.norm(GUESS_SHIFT)))
    status = {'accepted': 'true', 'prior_source': 'initial_guess'}
    pair = _Pair(truth)
    rot, trans = relative_motion(near_guess, truth)
    assert rot < 15 and trans < 0.3
    assert _report(pair, status, _transform(near_guess), relative_motion) == 'success'
    assert _report(pair, status, _transform(near_guess), relative_motion,
                   guess=guess) == 'accepted_wrong'
    close = truth.copy()
    close[:3, 3] += [0.01, 0.0, -0.01]
    assert _report(pair, status, _transform(close), relative_motion, guess=guess) == 'success'
    # Right, but not from the guess: the guess was used up by another frame.
    assert _report(pair, dict(status, prior_source='last_accepted'), _transform(close),
                   relative_motion, guess=guess) == 'accepted_wrong'
    assert _report(pair, {'accepted': 'false'}, None, relative_motion, guess=guess) == 'rejected'
    assert 'SUCCESS' in capsys.readouterr().out


FAKE_NODE = """
import os, sys
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.qos import qos_profile_sensor_data, DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
rclpy.init(domain_id=int(sys.argv[1]))
node = rclpy.create_node('registrar')
qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
node.create_subscription(PointCloud2, 'map', lambda m: None, qos)
node.create_subscription(PoseWithCovarianceStamped, '/registrar/initial_guess', lambda m: None, 10)
node.create_subscription(PointCloud2, 'cloud', lambda m: os._exit(3), qos_profile_sensor_data)
rclpy.spin(node)
"""


def test_the_demo_stops_waiting_when_the_node_dies_while_registering(new_domain_id, capsys):
    """It used to resend the cloud until its whole timeout ran out, then blame the time: it
    says the node died instead, and never that it timed out."""
    from cross_pcr_ros.core.geometry import relative_motion
    from cross_pcr_ros.data.synthetic import make_well_posed_pair
    from cross_pcr_ros.demo import _run_client

    domain = new_domain_id()
    env = dict(os.environ, RMW_IMPLEMENTATION='rmw_fastrtps_cpp',
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    node = subprocess.Popen([sys.executable, '-c', FAKE_NODE, str(domain)], env=env)
    try:
        pair = make_well_posed_pair(1)
        assert _run_client(pair, domain, 120.0, relative_motion, node) == 1
    finally:
        node.kill()
        node.wait()
    err = capsys.readouterr().err
    assert 'the node exited (status 3) while registering' in err, err
    assert 'timed out' not in err, err


def test_the_default_domain_ids_keep_below_the_ephemeral_ports(monkeypatch):
    """ROS's advice on Linux: domain ids 0-101 (a higher id's Fast DDS ports, 7400 + 250 per
    id, can meet ports the kernel hands out); 0 is left to a running system."""
    from cross_pcr_ros import ros

    ids = set()
    for pid in range(1000, 1400):
        monkeypatch.setattr(ros.os, 'getpid', lambda pid=pid: pid)
        ids.add(ros.process_domain_id())
    assert ids == set(range(1, ros.MAX_SAFE_DOMAIN_ID + 1))
    # The domain's last unicast port with 50 participants (Fast DDS: 7400 + 250 d + 11 + 2 p).
    assert 7400 + 250 * ros.MAX_SAFE_DOMAIN_ID + 11 + 2 * 50 < 32768
