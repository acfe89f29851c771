"""``make demo``: the registrar node on an embedded synthetic cross-source scene.

What it does, end to end, with real ROS 2 pub/sub between two processes:

1. simulates a room, a 16-beam spinning LiDAR map (three scan positions merged) and one
   640 x 480 depth-camera frame by ray casting (:mod:`cross_pcr_ros.data.synthetic`), drawing
   camera views until one is well posed (enough overlap, not a single wall);
2. starts the ``registrar`` node in a child process with the shipped parameter file and the
   shared-memory Fast DDS profile;
3. publishes the map (reliable, transient local) and the organised camera cloud (best effort,
   NaN for missing depth) from this process;
4. waits for ``/registrar/transform`` (or the reject reason on ``/diagnostics``) and prints the
   estimated ``T_map_camera``, the simulation's ground truth and the error between them.

Run ``python -m cross_pcr_ros.demo --help`` for options (``--seed`` picks another scene).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import numpy as np

#: Scene used when no seed is given (any seed works; see the README for measured rates).
DEFAULT_SEED = 7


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


def _quaternion_to_matrix(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns 0 when the node published an answer (accepted or not)."""
    parser = argparse.ArgumentParser(prog='cross_pcr_ros.demo', description=__doc__.split('\n')[0])
    parser.add_argument('--seed', type=int, default=DEFAULT_SEED, help='scene seed')
    parser.add_argument('--timeout', type=float, default=90.0, help='seconds to wait [s]')
    parser.add_argument('--domain-id', type=int, default=None,
                        help='ROS domain id (default: derived from the process id)')
    args = parser.parse_args(argv)

    from cross_pcr_ros.core.geometry import relative_motion
    from cross_pcr_ros.data.synthetic import make_well_posed_pair

    print(f'[demo] simulating room, 16-beam LiDAR map and depth camera (seed {args.seed})')
    pair = make_well_posed_pair(args.seed)
    print(f'[demo] {pair!r}')

    domain = args.domain_id if args.domain_id is not None else 100 + os.getpid() % 100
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
    try:
        return _run_client(pair, domain, args.timeout, relative_motion)
    finally:
        node_proc.terminate()
        try:
            node_proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            node_proc.kill()


def _run_client(pair, domain: int, timeout: float, relative_motion) -> int:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TransformStamped
    from rclpy.qos import (DurabilityPolicy, QoSProfile, qos_profile_sensor_data,
                           ReliabilityPolicy)
    from sensor_msgs.msg import PointCloud2

    from cross_pcr_ros.ros.pointcloud2 import xyz_to_pointcloud2

    rclpy.init(domain_id=domain)
    try:
        node = rclpy.create_node('cross_pcr_demo')
        map_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        map_pub = node.create_publisher(PointCloud2, 'map', map_qos)
        cloud_pub = node.create_publisher(PointCloud2, 'cloud', qos_profile_sensor_data)
        got: dict = {}
        node.create_subscription(TransformStamped, '/registrar/transform',
                                 lambda m: got.setdefault('transform', m), 10)

        def on_status(msg: DiagnosticArray) -> None:
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                if 'accepted' in values:  # the status of a registration attempt
                    got['status'] = values

        node.create_subscription(DiagnosticArray, '/diagnostics', on_status, 10)

        deadline = time.monotonic() + timeout
        print('[demo] waiting for the node to subscribe ...')
        while (map_pub.get_subscription_count() == 0 or cloud_pub.get_subscription_count() == 0):
            rclpy.spin_once(node, timeout_sec=0.1)
            if time.monotonic() > deadline:
                print('[demo] the node did not come up in time', file=sys.stderr)
                return 1
        stamp = node.get_clock().now().to_msg()
        map_pub.publish(xyz_to_pointcloud2(pair.target, frame_id='map', stamp=stamp))
        print(f'[demo] published map: {len(pair.target)} LiDAR points')
        cloud = xyz_to_pointcloud2(pair.source_organized, frame_id='camera', stamp=stamp)
        sent = 0
        next_send = 0.0
        while 'transform' not in got and 'status' not in got:
            now = time.monotonic()
            if now > deadline:
                print('[demo] no answer from the node in time', file=sys.stderr)
                return 1
            if now >= next_send:
                cloud.header.stamp = node.get_clock().now().to_msg()
                cloud_pub.publish(cloud)
                sent += 1
                if sent == 1:
                    print(f'[demo] publishing camera cloud: {pair.source_organized.shape[1]} x '
                          f'{pair.source_organized.shape[0]} organised, '
                          f'{len(pair.source)} valid points')
                next_send = now + 2.0
            rclpy.spin_once(node, timeout_sec=0.05)
        # The status of the same attempt follows the transform closely.
        end = time.monotonic() + 2.0
        while 'status' not in got and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        return _report(pair, got, relative_motion)
    finally:
        rclpy.try_shutdown()


def _report(pair, got: dict, relative_motion) -> int:
    np.set_printoptions(precision=4, suppress=True)
    status = got.get('status', {})
    print('[demo] node status: ' + ', '.join(f'{k}={v}' for k, v in sorted(status.items())
                                             if k in ('accepted', 'reason', 'fitness',
                                                      'inlier_rmse', 'num_hypotheses',
                                                      'time_total_ms', 'node_ms')))
    gt = pair.T_target_source
    print('[demo] ground truth T_map_camera:\n' + str(gt))
    if 'transform' not in got:
        print('[demo] the node rejected the frame and published no transform '
              f'(reason: {status.get("reason", "unknown")})')
        return 0
    tf = got['transform'].transform
    T = np.eye(4)
    T[:3, :3] = _quaternion_to_matrix(tf.rotation)
    T[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
    rot, trans = relative_motion(T, gt)
    print('[demo] estimated T_map_camera (from /registrar/transform):\n' + str(T))
    ok = rot < 15.0 and trans < 0.3
    print(f'[demo] error vs ground truth: rotation {float(rot):.2f} deg, translation '
          f'{float(trans):.3f} m -> {"SUCCESS" if ok else "FAILURE"} '
          '(criterion RE < 15 deg, TE < 0.3 m)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
