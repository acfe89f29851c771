"""``make demo``: the registrar node on an embedded synthetic cross-source scene.

What it does, end to end, with real ROS 2 pub/sub between two processes:

1. simulates a room, a 16-beam spinning LiDAR map (three scan positions merged) and one
   640 x 480 depth-camera frame by ray casting (:mod:`cross_pcr_ros.data.synthetic`), drawing
   camera views until one is well posed (enough overlap, not a single wall);
2. starts the ``registrar`` node in a child process with the shipped parameter file and the
   shared-memory Fast DDS profile;
3. publishes the map (reliable, transient local) and the organised camera cloud (best effort,
   NaN for missing depth) from this process;
4. asks for a global relocalisation (no prior), then for a localisation from a rough initial
   guess on ``/registrar/initial_guess`` (the true pose moved by 0.3 m and 10 deg, as a user would
   click it in RViz); for each it waits for ``/registrar/transform`` or the reject reason on
   ``/diagnostics`` and prints the estimated ``T_map_camera``, the simulation's ground truth and
   the error between them.

Success is the benchmark's criterion (RE < 15 deg and TE < 0.3 m) for the global answer; from
the guess, whose own error is 10 deg and 0.3 m, an answer must also halve both errors, come
from that guess (``prior_source``) and be accepted. The exit status is 0 when one answer
succeeded and none was accepted wrong.

Run ``python -m cross_pcr_ros.demo --help`` for options (``--seed`` picks another scene).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

#: Scene used when no seed is given. Other seeds give other rooms and views; the README gives
#: the measured success and rejection rates over many of them.
DEFAULT_SEED = 1
#: The initial guess of the second attempt: the true pose turned about the map's z [deg] and
#: shifted [m] (0.3 m in all).
GUESS_TURN_DEG = 10.0
GUESS_SHIFT = np.array([0.2, -0.2, 0.1])


def _share_file(*parts: str) -> Path:
    """A file shipped in the package share folder (installed or source tree)."""
    try:
        from ament_index_python.packages import get_package_share_directory

        candidate = Path(get_package_share_directory('cross_pcr_ros')).joinpath(*parts)
        if candidate.exists():
            return candidate
    except Exception:  # noqa: BLE001 - not installed through ament: use the source tree
        pass
    return Path(__file__).resolve().parents[1].joinpath(*parts)


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns 0 when one of its two answers was accepted and right, else 1."""
    parser = argparse.ArgumentParser(prog='cross_pcr_ros.demo', description=__doc__.split('\n')[0])
    parser.add_argument('--seed', type=int, default=DEFAULT_SEED, help='scene seed')
    parser.add_argument('--timeout', type=float, default=150.0,
                        help='seconds to wait for the node, its map and both answers [s]')
    parser.add_argument('--domain-id', type=int, default=None,
                        help='ROS domain id (default: derived from the process id)')
    args = parser.parse_args(argv)
    if not 0 < args.timeout < float('inf'):
        parser.error(f'--timeout must be a finite number of seconds > 0, got {args.timeout:g}')
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        parser.error(f'--domain-id must be a ROS domain id, 0 to 232, got {args.domain_id}')

    from cross_pcr_ros.core.geometry import relative_motion
    from cross_pcr_ros.data.synthetic import make_well_posed_pair

    print(f'[demo] simulating room, 16-beam LiDAR map and depth camera (seed {args.seed})')
    pair = make_well_posed_pair(args.seed)
    print(f'[demo] {pair!r}')

    from cross_pcr_ros.ros import process_domain_id

    domain = args.domain_id if args.domain_id is not None else process_domain_id()
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env['RMW_IMPLEMENTATION'] = 'rmw_fastrtps_cpp'
    env['ROS_DOMAIN_ID'] = str(domain)
    env.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE', str(_share_file('config',
                                                                     'fastdds_shm.xml')))
    log_dir = tempfile.mkdtemp(prefix='cross_pcr_demo_log_')
    env.setdefault('ROS_LOG_DIR', log_dir)
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'RMW_IMPLEMENTATION',
                                           'ROS_DOMAIN_ID', 'FASTRTPS_DEFAULT_PROFILES_FILE',
                                           'ROS_LOG_DIR')})
    params = _share_file('config', 'registrar.yaml')
    node_cmd = [sys.executable, '-m', 'cross_pcr_ros.ros.node', '--ros-args',
                '--params-file', str(params), '-p', 'ros.map_frame:=map']
    print(f'[demo] starting the registrar node (domain {domain}): {" ".join(node_cmd[1:])}')
    node_proc = subprocess.Popen(node_cmd, env=env)
    # A SIGTERM (a CI timeout) ends the demo through the finally below, node included.
    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        return _run_client(pair, domain, args.timeout, relative_motion, node_proc)
    finally:
        signal.signal(signal.SIGTERM, previous)
        node_proc.terminate()
        try:
            node_proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            node_proc.kill()
            node_proc.wait()
        shutil.rmtree(log_dir, ignore_errors=True)


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)


def _run_client(pair, domain: int, timeout: float, relative_motion, node_proc=None) -> int:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped, TransformStamped
    from rclpy.qos import (DurabilityPolicy, QoSProfile, qos_profile_sensor_data,
                           ReliabilityPolicy)
    from scipy.spatial.transform import Rotation
    from sensor_msgs.msg import PointCloud2

    from cross_pcr_ros.ros.pointcloud2 import xyz_to_pointcloud2

    rclpy.init(domain_id=domain)
    try:
        node = rclpy.create_node('cross_pcr_demo')
        map_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        map_pub = node.create_publisher(PointCloud2, 'map', map_qos)
        cloud_pub = node.create_publisher(PointCloud2, 'cloud', qos_profile_sensor_data)
        guess_pub = node.create_publisher(PoseWithCovarianceStamped, '/registrar/initial_guess',
                                          1)
        transforms: dict[int, TransformStamped] = {}
        statuses: dict[int, dict] = {}
        node.create_subscription(TransformStamped, '/registrar/transform',
                                 lambda m: transforms.setdefault(m.header.stamp.sec, m), 10)
        candidates: dict[int, PoseArray] = {}
        node.create_subscription(PoseArray, '/registrar/candidates',
                                 lambda m: candidates.setdefault(m.header.stamp.sec, m), 10)

        def on_status(msg: DiagnosticArray) -> None:
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                if 'accepted' in values:  # the status of a registration attempt
                    statuses.setdefault(msg.header.stamp.sec, values)

        node.create_subscription(DiagnosticArray, '/diagnostics', on_status, 10)
        deadline = time.monotonic() + timeout

        def spin_until(done, what: str) -> bool:
            while not done():
                if node_proc is not None and node_proc.poll() is not None:
                    print(f'[demo] the node exited (status {node_proc.returncode}) before '
                          f'{what} was ready: see its output above', file=sys.stderr)
                    return False
                if time.monotonic() > deadline:
                    print(f'[demo] timed out waiting for {what}', file=sys.stderr)
                    return False
                rclpy.spin_once(node, timeout_sec=0.05)
            return True

        print('[demo] waiting for the node to subscribe ...')
        if not spin_until(lambda: (map_pub.get_subscription_count() > 0
                                   and cloud_pub.get_subscription_count() > 0
                                   and guess_pub.get_subscription_count() > 0), 'the node'):
            return 1
        map_pub.publish(xyz_to_pointcloud2(pair.target, frame_id='map',
                                           stamp=node.get_clock().now().to_msg()))
        print(f'[demo] published map: {len(pair.target)} LiDAR points (16 beams, 3 scans)')
        cloud = xyz_to_pointcloud2(pair.source_organized, frame_id='camera')
        print(f'[demo] camera cloud: {pair.source_organized.shape[1]} x '
              f'{pair.source_organized.shape[0]} organised, {len(pair.source)} valid points')

        def attempt(sec: int) -> tuple[dict, TransformStamped | None] | None:
            cloud.header.stamp.sec, cloud.header.stamp.nanosec = sec, 0
            next_send = 0.0
            while sec not in statuses:  # best effort: resend until the node has it
                if node_proc is not None and node_proc.poll() is not None:
                    print(f'[demo] the node exited (status {node_proc.returncode}) while '
                          'registering: see its output above', file=sys.stderr)
                    return None
                if time.monotonic() > deadline:
                    print('[demo] no answer from the node in time', file=sys.stderr)
                    return None
                if time.monotonic() >= next_send:
                    cloud_pub.publish(cloud)
                    next_send = time.monotonic() + 3.0
                rclpy.spin_once(node, timeout_sec=0.05)
            end = time.monotonic() + 1.0
            while ((sec not in transforms or sec not in candidates)
                   and time.monotonic() < end):
                rclpy.spin_once(node, timeout_sec=0.05)
            return statuses[sec], transforms.get(sec)

        print('\n[demo] 1) global relocalisation: no prior')
        answer = attempt(1)
        if answer is None:
            return 1
        verdicts = [_report(pair, *answer, relative_motion)]
        _report_candidates(pair, candidates.get(1), relative_motion)

        print("\n[demo] 2) localisation from a rough initial guess, as from RViz's "
              '"2D Pose Estimate": the true pose moved by 0.3 m and turned by 10 deg')
        guess_T = pair.T_target_source.copy()
        guess_T[:3, :3] = (Rotation.from_euler('z', GUESS_TURN_DEG, degrees=True).as_matrix()
                           @ guess_T[:3, :3])
        guess_T[:3, 3] += GUESS_SHIFT
        guess = PoseWithCovarianceStamped()
        guess.header.frame_id = 'map'
        guess.pose.pose.position.x, guess.pose.pose.position.y, guess.pose.pose.position.z = (
            float(v) for v in guess_T[:3, 3])
        qx, qy, qz, qw = Rotation.from_matrix(guess_T[:3, :3]).as_quat()
        o = guess.pose.pose.orientation
        o.x, o.y, o.z, o.w = float(qx), float(qy), float(qz), float(qw)
        guess_pub.publish(guess)
        for _ in range(10):
            rclpy.spin_once(node, timeout_sec=0.05)
        answer = attempt(2)
        if answer is None:
            return 1
        verdicts.append(_report(pair, *answer, relative_motion,
                                guess=(GUESS_TURN_DEG, float(np.linalg.norm(GUESS_SHIFT)))))
        return exit_status(verdicts)
    finally:
        rclpy.try_shutdown()


def _report_candidates(pair, msg, relative_motion) -> None:
    """Print the poses of ``~/candidates`` (the answer, then its alternatives) against the
    ground truth."""
    from .ros.params import pose_matrix

    if msg is None:
        print('[demo] no candidates received')
        return
    print(f'[demo] /registrar/candidates: the answer and {len(msg.poses) - 1} alternative(s) '
          'the node weighed it against (what a multi-hypothesis filter could track)')
    for index, pose in enumerate(msg.poses):
        p, q = pose.position, pose.orientation
        T = pose_matrix([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
        rot, trans = relative_motion(T, pair.T_target_source)
        print(f'[demo]   {"answer" if index == 0 else f"alternative {index}"}: '
              f'{float(rot):.1f} deg, {float(trans):.2f} m from the ground truth')


def exit_status(verdicts: list[str]) -> int:
    """0 when one attempt succeeded and none was accepted wrong (an accepted wrong pose is a
    localiser's worst answer, whatever the other attempt did), else 1."""
    return 0 if 'success' in verdicts and 'accepted_wrong' not in verdicts else 1


def _report(pair, status: dict, transform, relative_motion,
            guess: tuple[float, float] | None = None) -> str:
    """Print one attempt; returns its verdict: ``'success'``, ``'accepted_wrong'`` or
    ``'rejected'``.

    :param guess: the initial guess's own rotation [deg] and translation [m] errors, for an
        attempt from it: success then also needs both halved and the status's
        ``prior_source`` to be that guess (an answer that stayed at the guess proves nothing).
    """
    np.set_printoptions(precision=4, suppress=True)
    print('[demo] node status: ' + ', '.join(
        f'{k}={status[k]}' for k in ('accepted', 'reason', 'fitness', 'inlier_rmse',
                                     'num_hypotheses', 'prior_source', 'time_total_ms')
        if k in status))
    if transform is None:
        print('[demo] the node did not trust this answer and published no transform')
        return 'rejected'
    from .ros.params import pose_matrix

    t, q = transform.transform.translation, transform.transform.rotation
    T = pose_matrix([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])
    rot, trans = relative_motion(T, pair.T_target_source)
    print('[demo] ground truth T_map_camera:\n' + str(pair.T_target_source))
    print('[demo] estimated T_map_camera (/registrar/transform):\n' + str(T))
    right = bool(rot < 15.0 and trans < 0.3)
    criterion = 'RE < 15 deg, TE < 0.3 m'
    if guess is not None:
        right = bool(right and rot < guess[0] / 2 and trans < guess[1] / 2
                     and status.get('prior_source') == 'initial_guess')
        criterion += (f", and half the guess's {guess[0]:g} deg and {guess[1]:.2f} m, from "
                      f'that guess (prior_source {status.get("prior_source")})')
    accepted = str(status.get('accepted', '')).lower() == 'true'
    ok = right and accepted
    verdict = 'SUCCESS' if ok else ('FAILURE' if accepted else
                                    'REJECTED by the node (published as ros.publish_rejected_'
                                    'transform asks), ' + ('right' if right else 'wrong'))
    print(f'[demo] error vs ground truth: rotation {float(rot):.2f} deg, translation '
          f'{float(trans):.3f} m -> {verdict} (criterion {criterion})')
    return 'success' if ok else ('accepted_wrong' if accepted else 'rejected')


if __name__ == '__main__':
    sys.exit(main())
