"""The registrar node in its own process, driven through real rclpy publishers and subscribers.

The map is a real 3DMatch fragment; the camera cloud is a part of it moved into a camera frame
by a known transform (with depth noise and NaN points), so the expected answer is known exactly.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
import signal
import subprocess
import sys
import textwrap
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
import numpy as np
import pytest
from rcl_interfaces.msg import Log
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, QoSProfile, qos_profile_sensor_data, ReliabilityPolicy
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray
import yaml

from cross_pcr_ros.ros.covariance import carried_covariance, pose_covariance, surface_covariance
from cross_pcr_ros.ros.node import PACKAGE_LOGGER, RegistrarNode, RosLogHandler
from cross_pcr_ros.ros.pointcloud2 import pointcloud2_to_xyz_rgb, xyz_to_pointcloud2

ROOT = Path(__file__).resolve().parents[1]
MAP_FILE = ROOT / '..' / 'shared' / 'data' / '3dmatch' / 'geotransformer_demo' / 'ref.npy'
PARAMS = ROOT / 'config' / 'registrar.yaml'
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
#: Type hash of tf2_msgs/msg/TFMessage in ROS 2 Jazzy (as a real install advertises it).
JAZZY_TF_MESSAGE_HASH = 'RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087'

def _env(domain_id: int, **extra: str) -> dict:
    path = [str(ROOT)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]
    return dict(os.environ, ROS_DOMAIN_ID=str(domain_id), PYTHONPATH=os.pathsep.join(path),
                **extra)


class NodeProcess:
    """``python -m cross_pcr_ros.ros.node`` with the shipped parameter file, output to a file."""

    def __init__(self, domain_id: int, log_path: Path, *overrides: str) -> None:
        self.log_path = log_path
        args = [sys.executable, '-m', 'cross_pcr_ros.ros.node', '--ros-args',
                '--params-file', str(PARAMS)]
        for item in overrides:
            args += ['-p', item]
        self._log = open(log_path, 'wb')
        self.proc = subprocess.Popen(args, cwd=ROOT, env=_env(domain_id), stdout=self._log,
                                     stderr=subprocess.STDOUT)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors='replace')

    def stop(self) -> int:
        if self.alive():
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


class Peer:
    """The test side: one node in its own context, spun from the test thread only."""

    def __init__(self, domain_id: int, node_log: NodeProcess | None = None) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('registrar_test_peer', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.node_log = node_log
        self.received: dict[str, list] = {}

    def record(self, msg_type, topic: str, qos, key: str | None = None) -> list:
        store = self.received.setdefault(key or topic, [])
        self.node.create_subscription(msg_type, topic, store.append, qos)
        return store

    def spin_until(self, predicate, what: str, timeout: float = 30.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            value = predicate()
            if value:
                return value
            if self.node_log is not None and not self.node_log.alive():
                pytest.fail(f'registrar died while waiting for {what}:\n'
                            + self.node_log.output()[-3000:])
            self.executor.spin_once(timeout_sec=0.05)
        log = self.node_log.output()[-3000:] if self.node_log else ''
        pytest.fail(f'timed out after {timeout:g} s waiting for {what}\n{log}')

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self.node.destroy_node()
        self.executor.shutdown()
        rclpy.try_shutdown(context=self.context)


def _stamped(items: list, sec: int):
    return [m for m in items if m.header.stamp.sec == sec]


def _status(array: DiagnosticArray) -> tuple[str, dict]:
    status = array.status[0]
    return status.message, {kv.key: kv.value for kv in status.values}


def _rotation_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    cos = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _transform_of(msg: TransformStamped) -> np.ndarray:
    t, q = msg.transform.translation, msg.transform.rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [t.x, t.y, t.z]
    return T


@pytest.fixture(scope='module')
def scene():
    """(map points, camera points with NaN rows, T_map_camera ground truth)."""
    if not MAP_FILE.is_file():
        pytest.skip('shared 3DMatch data missing')
    map_points = np.load(MAP_FILE).astype(np.float32)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('zyx', [40.0, 10.0, -5.0], degrees=True).as_matrix()
    T[:3, 3] = [0.5, -0.3, 0.2]
    part = map_points[map_points[:, 0] < np.quantile(map_points[:, 0], 0.7)]
    camera = (part - T[:3, 3]) @ T[:3, :3]                   # p_camera = R^T (p_map - t)
    camera += np.random.default_rng(0).normal(scale=0.005, size=camera.shape)
    camera = np.concatenate([camera, np.full((100, 3), np.nan)]).astype(np.float32)
    return map_points, camera, T


@pytest.fixture(scope='module')
def registrar(scene, new_domain_id, tmp_path_factory):
    """A running node (map from the topic) and a peer wired to all its topics."""
    domain = new_domain_id()
    proc = NodeProcess(domain, tmp_path_factory.mktemp('node') / 'registrar.log',
                       'ros.camera_frame:=camera', 'ros.log_throttle:=0.0')
    peer = Peer(domain, proc)
    try:
        peer.record(TransformStamped, '/registrar/transform', LATCHED, 'transform')
        peer.record(PoseWithCovarianceStamped, '/registrar/pose', LATCHED, 'pose')
        peer.record(PointCloud2, '/registrar/aligned_cloud', 1, 'aligned')
        peer.record(PointCloud2, '/registrar/correspondences', 1, 'corr')
        peer.record(MarkerArray, '/registrar/correspondence_markers', 1, 'markers')
        peer.record(DiagnosticArray, '/diagnostics', 50, 'status')
        peer.record(TFMessage, '/tf', TF_QOS, 'tf')
        peer.record(Log, '/rosout', QoSProfile(depth=500, durability=DurabilityPolicy.
                                               TRANSIENT_LOCAL), 'rosout')
        peer.map_pub = peer.node.create_publisher(PointCloud2, 'map', LATCHED)
        peer.cloud_pub = peer.node.create_publisher(PointCloud2, 'cloud', qos_profile_sensor_data)
        peer.spin_until(lambda: peer.cloud_pub.get_subscription_count() > 0
                        and peer.map_pub.get_subscription_count() > 0, 'the node to subscribe')
        for topic in ('/registrar/transform', '/registrar/pose', '/registrar/aligned_cloud',
                      '/registrar/correspondences', '/registrar/correspondence_markers', '/tf'):
            peer.spin_until(lambda: peer.node.count_publishers(topic) > 0, f'{topic} publisher')
        peer.map_pub.publish(xyz_to_pointcloud2(scene[0], frame_id='map'))
        peer.spin_until(lambda: any(_status(m)[0].startswith('map ready')
                                    for m in peer.received['status']), 'the map to be prepared')
        # Debug outputs are computed only for subscribers the node has discovered: warm up
        # until one cloud brought all of them back.
        for sec in range(10, 40):
            send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), sec)
            peer.spin_for(0.2)
            if all(_stamped(peer.received[k], sec) for k in ('aligned', 'corr')) and any(
                    m.markers[0].header.stamp.sec == sec for m in peer.received['markers']):
                break
        else:
            pytest.fail('the node never published its debug outputs')
        yield peer
    finally:
        peer.close()
        rc = proc.stop()
    assert rc == 0, f'registrar exited with {rc}:\n{proc.output()[-3000:]}'


def send(peer: Peer, msg: PointCloud2, sec: int, *, resend: float = 3.0):
    """Publish a cloud stamped ``sec`` until the node reports on it; return its status."""
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, 0
    last = -np.inf

    def reported():
        nonlocal last
        if time.monotonic() - last > resend:   # best effort: the first one may predate matching
            peer.cloud_pub.publish(msg)
            last = time.monotonic()
        return next((m for m in reversed(peer.received['status'])
                     if m.header.stamp.sec == sec), None)

    return _status(peer.spin_until(reported, f'the status of cloud {sec}'))


def _tf_stamped(peer: Peer, sec: int) -> list[TransformStamped]:
    return [t for m in peer.received['tf'] for t in m.transforms if t.header.stamp.sec == sec]


def test_registers_a_cloud_and_publishes_every_output(registrar, scene):
    peer = registrar
    _, camera, T_true = scene
    message, values = send(peer, xyz_to_pointcloud2(camera, frame_id='camera'), 100)
    assert message == 'accepted' and values['accepted'] == 'true' and values['reason'] == 'ok'
    assert int(values['finite_points']) == len(camera) - 100
    assert float(values['time_total_ms']) > 0 and 'frames_dropped' in values

    transform = peer.spin_until(lambda: _stamped(peer.received['transform'], 100), 'transform')[0]
    assert (transform.header.frame_id, transform.child_frame_id) == ('map', 'camera')
    T = _transform_of(transform)
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.02
    assert _rotation_deg(T[:3, :3], T_true[:3, :3]) < 1.0

    broadcast = peer.spin_until(lambda: _tf_stamped(peer, 100), '/tf')
    assert [(t.header.frame_id, t.child_frame_id) for t in broadcast] == \
        [('map', 'camera_registered')]
    np.testing.assert_array_equal(_transform_of(broadcast[0]), T)

    pose = peer.spin_until(lambda: _stamped(peer.received['pose'], 100), 'pose')[0]
    assert pose.header.frame_id == 'map'
    p = pose.pose.pose.position
    assert np.allclose([p.x, p.y, p.z], T[:3, 3])
    cov = np.asarray(pose.pose.covariance).reshape(6, 6)
    assert np.isfinite(cov).all() and np.allclose(cov, cov.T)
    assert (np.linalg.eigvalsh(cov) > 0).all() and (np.diag(cov) < 1.0).all()

    aligned = peer.spin_until(lambda: _stamped(peer.received['aligned'], 100), 'aligned')[0]
    points, _ = pointcloud2_to_xyz_rgb(aligned)
    finite = camera[np.isfinite(camera).all(axis=1)]
    assert aligned.header.frame_id == 'map' and aligned.is_dense
    np.testing.assert_allclose(points, finite @ T[:3, :3].T + T[:3, 3], atol=1e-4)

    corr = peer.spin_until(lambda: _stamped(peer.received['corr'], 100), 'correspondences')[0]
    ends, colours = pointcloud2_to_xyz_rgb(corr)
    assert len(ends) == corr.width * corr.height == 2 * int(values['num_correspondences'])
    assert colours is not None and np.isfinite(ends).all()
    green = (colours == [0, 255, 0]).all(axis=1)
    assert (green | (colours == [255, 0, 0]).all(axis=1)).all()
    assert green.sum() == 2 * int(values['num_inliers']) > 0

    markers = peer.spin_until(lambda: [m for m in peer.received['markers']
                                       if m.markers[0].header.stamp.sec == 100], 'markers')[0]
    line = markers.markers[0]
    assert line.type == Marker.LINE_LIST and line.header.frame_id == 'map'
    assert len(line.points) == len(line.colors) > 0 and len(line.points) % 2 == 0
    assert all(np.isfinite([q.x, q.y, q.z]).all() for q in line.points)


def _parameter_setter(peer: Peer):
    client = AsyncParameterClient(peer.node, '/registrar')
    assert client.wait_for_services(timeout_sec=10.0)

    def set_param(name, value):
        future = client.set_parameters([Parameter(name, value=value)])
        peer.spin_until(future.done, f'setting {name}')
        return future.result().results[0]

    return set_param


def test_pose_is_published_only_when_accepted(registrar, scene):
    peer = registrar
    set_param = _parameter_setter(peer)
    refused = set_param('pyramid.voxel_size', -1.0)
    assert not refused.successful and 'pyramid.voxel_size' in refused.reason

    assert set_param('acceptance.min_inliers', 10_000_000).successful
    try:
        message, values = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 101)
        assert message.startswith('rejected:') and values['accepted'] == 'false'
        assert 'inlier' in values['reason']
        peer.spin_for(1.0)
        assert not _stamped(peer.received['pose'], 101)
        assert not _stamped(peer.received['transform'], 101)   # default: accepted only
        assert not _tf_stamped(peer, 101)
        rosout = [m.msg for m in peer.received['rosout'] if m.name == 'registrar']
        assert any('registration rejected' in m for m in rosout)
    finally:
        assert set_param('acceptance.min_inliers', 30).successful
    message, _ = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 102)
    assert message == 'accepted'
    peer.spin_until(lambda: _stamped(peer.received['pose'], 102), 'pose after the reset')


def test_gravity_parameter_reaches_the_registrar(registrar, scene):
    peer = registrar
    set_param = _parameter_setter(peer)
    T_true = scene[2]
    down = T_true[:3, :3].T @ np.array([0.0, 0.0, -1.0])   # the map's -z seen from the camera
    refused = set_param('ros.gravity_in_camera', '0,0')
    assert not refused.successful and 'gravity_in_camera' in refused.reason
    refused = set_param('ros.camera_height', '1.2')   # no gravity yet
    assert not refused.successful and 'needs ros.gravity_in_camera' in refused.reason
    try:
        assert set_param('ros.gravity_in_camera', ','.join(f'{v:.6f}' for v in down)).successful
        message, _ = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 110)
        assert message == 'accepted'
        T = _transform_of(peer.spin_until(lambda: _stamped(peer.received['transform'], 110),
                                          'transform')[0])
        assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.02
        # The camera's height reaches it too: at the true height the answer stays, 5 m up
        # nothing fits (the answer is held there) and the frame is rejected.
        assert set_param('ros.camera_height', f'{T_true[2, 3]:.4f}').successful
        message, _ = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 112)
        assert message == 'accepted'
        assert set_param('ros.camera_height', f'{T_true[2, 3] + 5.0:.4f}').successful
        message, values = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 113)
        assert message.startswith('rejected:'), values
        assert set_param('ros.camera_height', '').successful
        # A gravity 40 deg off: no answer agrees with it, so none is accepted.
        tilted = Rotation.from_euler('x', 40, degrees=True).as_matrix() @ down
        assert set_param('ros.gravity_in_camera',
                         ','.join(f'{v:.6f}' for v in tilted)).successful
        message, values = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 111)
        assert message.startswith('rejected:'), values
    finally:
        assert set_param('ros.camera_height', '').successful
        assert set_param('ros.gravity_in_camera', '').successful


def test_tf_child_frame_and_switch(registrar, scene):
    peer = registrar
    set_param = _parameter_setter(peer)
    refused = set_param('ros.tf_child_frame', '/map')
    assert not refused.successful and 'must differ from ros.map_frame' in refused.reason
    # The same type as a real Jazzy /tf, so tf2 listeners and RViz take it.
    infos = [i for i in peer.node.get_publishers_info_by_topic('/tf')
             if i.node_name == 'registrar']
    assert [(i.topic_type, str(i.topic_type_hash)) for i in infos] == \
        [('tf2_msgs/msg/TFMessage', JAZZY_TF_MESSAGE_HASH)]
    try:
        assert set_param('ros.tf_child_frame', 'camera_link').successful
        message, values = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 120)
        assert message == 'accepted' and values['tf_child_frame'] == 'camera_link'
        broadcast = peer.spin_until(lambda: _tf_stamped(peer, 120), '/tf')
        assert [t.child_frame_id for t in broadcast] == ['camera_link']
        transform = peer.spin_until(lambda: _stamped(peer.received['transform'], 120),
                                    'transform')[0]
        assert transform.child_frame_id == 'camera'    # ~/transform keeps the cloud's frame
        np.testing.assert_array_equal(_transform_of(broadcast[0]), _transform_of(transform))

        assert set_param('ros.publish_tf', False).successful
        message, values = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 121)
        assert message == 'accepted' and 'tf_child_frame' not in values
        peer.spin_until(lambda: _stamped(peer.received['transform'], 121), 'transform')
        peer.spin_for(0.5)
        assert not _tf_stamped(peer, 121)
    finally:
        assert set_param('ros.publish_tf', True).successful
        assert set_param('ros.tf_child_frame', '').successful


def test_stale_clouds_are_skipped(registrar, scene):
    peer = registrar
    set_param = _parameter_setter(peer)
    assert set_param('ros.max_frame_age', 5.0).successful
    try:
        message, values = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 150)
    finally:
        assert set_param('ros.max_frame_age', 0.0).successful
    assert message.startswith('skipped: cloud is') and 'ros.max_frame_age 5 s' in message
    assert float(values['input_age_s']) > 5.0


def _malformed_length(camera):
    msg = xyz_to_pointcloud2(camera[:500], frame_id='camera')
    msg.data = bytes(msg.data)[:-5]
    return msg


def _missing_z(camera):
    msg = xyz_to_pointcloud2(camera[:500], frame_id='camera')
    msg.fields = msg.fields[:2]
    return msg


def _unknown_type(camera):
    msg = xyz_to_pointcloud2(camera[:500], frame_id='camera')
    msg.fields[0].datatype = 42
    return msg


def _organised_nan(camera):
    return xyz_to_pointcloud2(np.full((48, 64, 3), np.nan, dtype=np.float32), frame_id='camera')


@pytest.mark.parametrize('make, sec, expected', [
    (_malformed_length, 200, 'malformed cloud: PointCloud2 data has'),
    (_missing_z, 201, 'lacks the field(s) z'),
    (_unknown_type, 202, 'unknown datatype 42'),
    (lambda c: xyz_to_pointcloud2(c[:0], frame_id='camera'), 203, 'empty cloud'),
    (_organised_nan, 204, 'empty cloud (0 valid points of 3072: 3072 not finite)'),
    (lambda c: xyz_to_pointcloud2(c[:50], frame_id='camera'), 205, 'fewer than ros.min_points'),
    (lambda c: xyz_to_pointcloud2(c, frame_id='base_link'), 206, "'base_link' is not ros.camera"),
])
def test_bad_clouds_are_logged_and_skipped(registrar, scene, make, sec, expected):
    peer = registrar
    message, values = send(peer, make(scene[1]), sec)
    assert message.startswith('skipped:') and expected in message
    peer.spin_until(lambda: any(expected in m.msg for m in peer.received['rosout']
                                if m.name == 'registrar' and m.level == Log.WARN),
                    f'a logged rejection containing {expected!r}')
    assert not _stamped(peer.received['transform'], sec)
    assert peer.node_log.alive()


def test_node_keeps_working_after_bad_input(registrar, scene):
    peer = registrar
    message, _ = send(peer, _malformed_length(scene[1]), 299)
    assert message.startswith('skipped: malformed')
    message, values = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 300)
    assert message == 'accepted' and int(values['frames_skipped']) >= 1
    assert int(values['errors']) == 0 and peer.node_log.alive()


_SETTLED = ('frames_processed', 'frames_dropped', 'frames_skipped')


def _idle(peer: Peer) -> dict:
    """The counters of the node's latest status once every cloud it received is accounted for:
    registered, dropped or skipped, none waiting or in work (a slow registration may have made
    :func:`send` publish a cloud twice)."""
    def settled():
        _, values = _status(peer.received['status'][-1])
        done = sum(int(values[k]) for k in _SETTLED)
        return values if int(values['frames_received']) == done else None

    return peer.spin_until(settled, 'the node to finish every cloud it received')


def test_latest_frame_wins_and_drops_are_counted(registrar, scene):
    peer = registrar
    send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 400)
    before = _idle(peer)
    msg = xyz_to_pointcloud2(scene[1], frame_id='camera')
    burst = range(401, 406)
    for sec in burst:  # back to back: far faster than the worker registers them
        msg.header.stamp.sec = sec
        peer.cloud_pub.publish(msg)
    message, _ = _status(peer.spin_until(
        lambda: _stamped(peer.received['status'], 405), 'the status of the last cloud')[-1])
    assert message == 'accepted'                           # the freshest frame is registered
    after = _idle(peer)
    processed = {m.header.stamp.sec for m in peer.received['status']} & set(burst)
    assert len(processed) <= 3
    delta = {k: int(after[k]) - int(before[k]) for k in ('frames_received',) + _SETTLED}
    # Every cloud seen is accounted for: each registered one reported its own status, the
    # others were dropped for a newer one (best effort may also lose some on the way: those
    # were never received).
    assert delta['frames_processed'] == len(processed) and delta['frames_skipped'] == 0
    assert delta['frames_received'] == len(processed) + delta['frames_dropped'] <= len(burst)


def test_reset_service_and_initial_guess(registrar, scene):
    peer = registrar
    client = peer.node.create_client(Trigger, '/registrar/reset')
    assert client.wait_for_service(timeout_sec=10.0)
    future = client.call_async(Trigger.Request())
    peer.spin_until(future.done, 'reset')
    assert future.result().success
    # The node restricts to its prior (prior.mode track; an initial guess is confirmed by the
    # chain, as restrict): a guess whose heading is 40 deg off (more than
    # prior.rotation_radius) gives a rejection that says so; one near the truth (position 6 cm
    # off, heading right, roll and pitch unknown) is accepted; the next frame is tracked from
    # that answer, and the one after from the motion of the last two.
    pub = peer.node.create_publisher(PoseWithCovarianceStamped, '/registrar/initial_guess', 1)
    peer.spin_until(lambda: pub.get_subscription_count() > 0, 'initial guess subscription')

    def guess_msg(yaw: float) -> PoseWithCovarianceStamped:
        guess = PoseWithCovarianceStamped()
        guess.header.frame_id = 'map'
        guess.pose.pose.position.x, guess.pose.pose.position.y = 0.45, -0.25
        q = guess.pose.pose.orientation
        q.x, q.y, q.z, q.w = Rotation.from_euler('z', yaw, degrees=True).as_quat()
        return guess

    def guess_count() -> int:
        return sum('initial guess set' in m.msg for m in peer.received['rosout'])

    # The far guess comes while frame 301 (no prior: the global chain) is being registered:
    # 301's answer must not overwrite it, so 302 starts from the guess. (Should the guess
    # reach the node first, 301 is itself registered from it; 302 is then the same.)
    seen = guess_count()
    timer = threading.Timer(0.15, pub.publish, (guess_msg(0.0),))
    timer.start()
    try:
        first, first_values = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 301)
    finally:
        timer.join()
    peer.spin_until(lambda: guess_count() > seen, 'the initial guess to be taken')
    assert (first == 'accepted' and first_values['prior'] == 'false'
            or first_values.get('prior_source') == 'initial_guess'), (first, first_values)
    verdicts = {302: send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), 302)}
    seen = guess_count()
    pub.publish(guess_msg(40.0))
    peer.spin_until(lambda: guess_count() > seen, 'the initial guess to be taken')
    for sec in (303, 304, 305):
        verdicts[sec] = send(peer, xyz_to_pointcloud2(scene[1], frame_id='camera'), sec)
    (far, far_values), (near, near_values), (next_, next_values), (third, third_values) = \
        verdicts.values()
    assert far.startswith('rejected: far_from_prior') and 'rotation_radius' in far, far
    assert near == 'accepted', near
    for values in (far_values, near_values):
        assert values['prior_source'] == 'initial_guess' and values['prior_mode'] == 'restrict'
        assert 'info_track' not in values and 'time_track_ms' not in values
    assert next_ == 'accepted' and next_values['prior_source'] == 'last_accepted'
    assert next_values['info_track'] == 'true' and 'prior_mode' not in next_values
    # Two accepted frames 1 s apart (ros.motion_max_gap): the third starts from their motion
    # continued (the camera stands still, so the same pose) and is tracked.
    assert third == 'accepted' and third_values['prior_source'] == 'constant_velocity'
    assert third_values['info_track'] == 'true'


def test_incompatible_map_qos_names_the_parameter(registrar):
    peer = registrar
    volatile = peer.node.create_publisher(PointCloud2, 'map', QoSProfile(
        depth=1, durability=DurabilityPolicy.VOLATILE))
    try:
        peer.spin_until(lambda: any('ros.map_durability' in m.msg
                                    for m in peer.received['rosout'] if m.name == 'registrar'),
                        'the incompatible-QoS report')
    finally:
        peer.node.destroy_publisher(volatile)


def test_nothing_published_holds_nan(registrar):
    peer = registrar
    for msg in peer.received['aligned'] + peer.received['corr']:
        points, _ = pointcloud2_to_xyz_rgb(msg)
        assert len(points) == msg.width * msg.height
    for msg in peer.received['transform'] + [t for m in peer.received['tf']
                                             for t in m.transforms]:
        assert np.isfinite(_transform_of(msg)).all()
    for msg in peer.received['pose']:
        assert np.isfinite(np.asarray(msg.pose.covariance)).all()
    assert peer.received['transform'] and peer.received['aligned']


def test_map_from_file(scene, new_domain_id, tmp_path):
    domain = new_domain_id()
    proc = NodeProcess(domain, tmp_path / 'registrar.log', f'ros.map_file:={MAP_FILE.resolve()}',
                       'ros.map_frame:=world')
    peer = Peer(domain, proc)
    try:
        transforms = peer.record(TransformStamped, '/registrar/transform', LATCHED)
        statuses = peer.record(DiagnosticArray, '/diagnostics', 50, 'status')
        peer.cloud_pub = peer.node.create_publisher(PointCloud2, 'cloud', qos_profile_sensor_data)
        peer.spin_until(lambda: any(_status(m)[0].startswith('map ready') for m in statuses),
                        'the map file to be prepared')
        assert peer.node.count_subscribers('map') == 0
        peer.spin_until(lambda: peer.cloud_pub.get_subscription_count() > 0, 'subscription')
        message, values = send(peer, xyz_to_pointcloud2(scene[1], frame_id='cam'), 7)
        assert message == 'accepted' and values['map_frame'] == 'world'
        msg = peer.spin_until(lambda: _stamped(transforms, 7), 'transform')[0]
        assert (msg.header.frame_id, msg.child_frame_id) == ('world', 'cam')
        assert np.linalg.norm(_transform_of(msg)[:3, 3] - scene[2][:3, 3]) < 0.02
    finally:
        peer.close()
        assert proc.stop() == 0, proc.output()[-3000:]


def test_calibration_mode_fits_publishes_and_writes_the_rig_extrinsic(new_domain_id, tmp_path):
    from cross_pcr_ros.data.synthetic import make_rig_recordings, voxel_downsample

    recordings = make_rig_recordings(3, 4)
    truth = recordings[0].T_target_source
    cad = truth.copy()
    cad[:3, :3] = Rotation.from_euler('xyz', [3, -2, 4], degrees=True).as_matrix() @ truth[:3, :3]
    cad[:3, 3] += [0.05, -0.04, 0.03]
    guess = ','.join(f'{v:.9f}' for v in [*cad[:3, 3], *Rotation.from_matrix(
        cad[:3, :3]).as_quat()])
    out = tmp_path / 'extrinsic.yaml'
    domain = new_domain_id()
    proc = NodeProcess(domain, tmp_path / 'registrar.log', 'ros.mode:=calibrate',
                       'ros.camera_frame:=camera', 'ros.map_frame:=lidar',
                       f'ros.calibration_file:={out}', f'ros.calibration_guess:={guess}',
                       'ros.calibration_jackknife:=true', 'ros.log_throttle:=0.0',
                       'ros.cloud_reliability:=reliable')
    peer = Peer(domain, proc)
    try:
        peer.record(DiagnosticArray, '/diagnostics', 50, 'status')
        static = peer.record(TFMessage, '/tf_static', LATCHED, 'tf_static')
        rosout = peer.record(Log, '/rosout', QoSProfile(
            depth=500, durability=DurabilityPolicy.TRANSIENT_LOCAL), 'rosout')
        peer.map_pub = peer.node.create_publisher(PointCloud2, 'map', LATCHED)
        # Reliable: these clouds (up to 54k points, 0.9 MB) lose fragments over best-effort UDP
        # without the shared-memory profile; a rig's recordings are taken deliberately anyway.
        peer.cloud_pub = peer.node.create_publisher(PointCloud2, 'cloud', QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE))
        record = peer.node.create_client(Trigger, '/registrar/record')
        assert record.wait_for_service(timeout_sec=10.0)
        peer.spin_until(lambda: peer.cloud_pub.get_subscription_count() > 0
                        and peer.map_pub.get_subscription_count() > 0, 'the node to subscribe')
        values = {}
        for k, rec in enumerate(recordings):
            sec = 10 * (k + 1)
            scan = xyz_to_pointcloud2(rec.target, frame_id='lidar')
            scan.header.stamp.sec = sec
            peer.map_pub.publish(scan)
            peer.spin_until(lambda: sum('map ready' in m.msg for m in rosout) > k,
                            f'scan {k} to be prepared')
            camera = voxel_downsample(rec.source, 0.02)
            if k == 0:   # a frame from another moment is not registered against this scan
                message, _ = send(peer, xyz_to_pointcloud2(camera, frame_id='camera'), sec + 5)
                assert message.startswith('skipped: cloud stamped 5.000 s from the last scan')
            future = record.call_async(Trigger.Request())
            peer.spin_until(future.done, 'record')
            assert future.result().success and f'recording {k + 1}' in future.result().message
            message, values = send(peer, xyz_to_pointcloud2(camera, frame_id='camera'), sec)
            assert int(values['calibration_recordings']) == k + 1, (message, values)
            # The designed extrinsic starts the joint fit until three are accepted.
            assert values['calibration'] == 'updated', values
        assert int(values['calibration_accepted']) >= 1
        # The jackknife (on from three recordings) is wider than the Hessian's lower bound.
        assert float(values['calibration_jackknife_m']) > float(values['calibration_sigma_m'])
        sent = peer.spin_until(lambda: [t for m in static for t in m.transforms
                                        if t.header.stamp.sec == 40], '/tf_static')[-1]
        assert (sent.header.frame_id, sent.child_frame_id) == ('lidar', 'camera_registered')
        T = _transform_of(sent)
        assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.02
        assert _rotation_deg(T[:3, :3], truth[:3, :3]) < 1.0          # the guess: 5.4 deg, 7 cm
        written = yaml.safe_load(out.read_text())
        np.testing.assert_allclose(np.asarray(written['matrix']), T, atol=1e-6)
        assert (written['parent_frame'], written['child_frame']) == ('lidar', 'camera')
        assert written['joint']['recordings'] == 4
        # Without a request nothing is recorded; a reset forgets the recordings.
        scan.header.stamp.sec = 50
        peer.map_pub.publish(scan)
        peer.spin_until(lambda: sum('map ready' in m.msg for m in rosout) > 4, 'the last scan')
        message, values = send(peer, xyz_to_pointcloud2(camera, frame_id='camera'), 50)
        assert message.split(':')[0] in ('accepted', 'rejected')
        assert 'calibration_recordings' not in values
        reset = peer.node.create_client(Trigger, '/registrar/reset')
        future = reset.call_async(Trigger.Request())
        peer.spin_until(future.done, 'reset')
        assert 'recordings and extrinsic cleared' in future.result().message
        # A reset while a requested recording is being registered drops it (should the reset
        # reach the node first, nothing is recorded); either way the next one is the first.
        for sec in (60, 70):
            scan.header.stamp.sec = sec
            peer.map_pub.publish(scan)
            peer.spin_until(lambda: sum('map ready' in m.msg for m in rosout) > sec // 10 - 1,
                            f'the scan at {sec} s')
            future = record.call_async(Trigger.Request())
            peer.spin_until(future.done, 'record')
            if sec == 60:
                futures = []
                timer = threading.Timer(
                    0.15, lambda: futures.append(reset.call_async(Trigger.Request())))
                timer.start()
                try:
                    message, values = send(peer, xyz_to_pointcloud2(camera, frame_id='camera'),
                                           sec)
                finally:
                    timer.join()
                peer.spin_until(lambda: futures and futures[0].done(), 'reset')
                assert 'calibration_recordings' not in values, values
            else:
                message, values = send(peer, xyz_to_pointcloud2(camera, frame_id='camera'),
                                       sec)
                assert int(values['calibration_recordings']) == 1, (message, values)
    finally:
        peer.close()
        assert proc.stop() == 0, proc.output()[-3000:]


def test_bad_parameter_file_value_fails_the_start(new_domain_id, tmp_path):
    proc = NodeProcess(new_domain_id(), tmp_path / 'registrar.log', 'sparse.second_order:=maybe')
    assert proc.proc.wait(timeout=60) == 1
    assert 'sparse.second_order must be one of' in proc.output()
    proc.stop()


# -- transport --------------------------------------------------------------------------------
_PUBLISHER = textwrap.dedent("""
    import time, numpy as np, rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2
    from cross_pcr_ros.ros.pointcloud2 import xyz_to_pointcloud2
    rclpy.init()
    node = rclpy.create_node('big_cloud_publisher')
    pub = node.create_publisher(PointCloud2, 'big', qos_profile_sensor_data)
    end = time.monotonic() + 30
    while pub.get_subscription_count() == 0 and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(0.5)
    points = np.random.default_rng(0).random((300000, 3), dtype=np.float32)
    msg = xyz_to_pointcloud2(points, frame_id='camera', rgb=np.zeros((300000, 3), np.uint8))
    for i in range(20):
        msg.header.stamp.sec = i
        pub.publish(msg)
        time.sleep(0.1)
    node.destroy_node()
    rclpy.shutdown()
""")

_SUBSCRIBER = textwrap.dedent("""
    import time, rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2
    rclpy.init()
    node = rclpy.create_node('big_cloud_subscriber')
    got, last = set(), [time.monotonic() + 30]   # quiet period ends the wait
    def on_cloud(msg):
        if len(msg.data) == 300000 * 16:
            got.add(msg.header.stamp.sec)
            last[0] = time.monotonic()
    node.create_subscription(PointCloud2, 'big', on_cloud, qos_profile_sensor_data)
    while len(got) < 20 and time.monotonic() - last[0] < 3.0:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(len(got), flush=True)
    node.destroy_node()
    rclpy.shutdown()
""")


def test_large_best_effort_clouds_arrive_with_the_shm_profile(new_domain_id):
    """300k points (4.8 MB) on sensor-data QoS between processes: with the shipped profile
    (almost) all arrive; without it most are silently lost."""
    env = _env(new_domain_id(), FASTRTPS_DEFAULT_PROFILES_FILE=str(ROOT / 'config' /
                                                                   'fastdds_shm.xml'))
    sub = subprocess.Popen([sys.executable, '-c', _SUBSCRIBER], cwd=ROOT, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pub = subprocess.run([sys.executable, '-c', _PUBLISHER], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=90)
    assert pub.returncode == 0, pub.stderr
    try:
        out, err = sub.communicate(timeout=45)
    finally:
        if sub.poll() is None:
            sub.kill()
    assert sub.returncode == 0, err
    assert int(out.split()[-1]) >= 18, f'only {out.strip()} of 20 clouds arrived\n{err}'


# -- in-process ---------------------------------------------------------------------------------
class _FakeRosLogger:
    def __init__(self):
        self.calls = []

    def __getattr__(self, level):
        return lambda text: self.calls.append((level, text))


def test_library_log_records_reach_the_ros_logger():
    fake = _FakeRosLogger()
    handler = RosLogHandler(fake)
    logger = logging.getLogger('cross_pcr_ros.core.some_module')
    logger.addHandler(handler)
    try:
        logger.warning('voxel %s too small', 0.01)
        logger.error('boom')
    finally:
        logger.removeHandler(handler)
    assert fake.calls == [('warning', '[cross_pcr_ros.core.some_module] voxel 0.01 too small'),
                          ('error', '[cross_pcr_ros.core.some_module] boom')]


def test_node_attaches_and_detaches_its_log_handler(new_domain_id):
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=new_domain_id())
    package = logging.getLogger(PACKAGE_LOGGER)
    try:
        node = RegistrarNode(context=context)
        assert node.get_name() == 'registrar'
        assert any(isinstance(h, RosLogHandler) for h in package.handlers)
        node.destroy_node()
        assert not any(isinstance(h, RosLogHandler) for h in package.handlers)
    finally:
        rclpy.try_shutdown(context=context)


def test_threads_parameter_sizes_the_core_pool_and_is_released(new_domain_id, monkeypatch):
    from rclpy.parameter import Parameter

    from cross_pcr_ros.core import parallel
    monkeypatch.setenv('CROSS_PCR_THREADS', '3')
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=new_domain_id())
    try:
        node = RegistrarNode(context=context)
        assert parallel.max_threads() == 1  # ros.threads default, over the environment
        node.set_parameters([Parameter('ros.threads', value=2)])
        assert parallel.max_threads() == 2
        node.set_parameters([Parameter('ros.threads', value=0)])  # the core's own choice
        assert parallel.max_threads() == 3
        node.set_parameters([Parameter('ros.threads', value=1)])
        node.destroy_node()
        assert parallel.max_threads() == 3
    finally:
        parallel.set_max_threads(None)
        rclpy.try_shutdown(context=context)


def test_carried_covariance_matches_sampled_camera_poses():
    """The base's covariance against samples: camera poses drawn from the camera's covariance
    (R = Exp(dtheta) R0, t = t0 + dt), each carried through the mount, then the spread of
    the base's own (dt, dtheta) in the same convention."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    cov = (A @ A.T) * 1e-5                              # small: first order holds
    R0 = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    t0 = np.array([2.0, -1.0, 0.5])
    T_camera_base = np.eye(4)
    T_camera_base[:3, :3] = Rotation.from_rotvec([0.5, 0.1, -0.4]).as_matrix()
    T_camera_base[:3, 3] = [0.4, 1.1, -0.7]
    base0 = R0 @ T_camera_base[:3, :3], R0 @ T_camera_base[:3, 3] + t0
    draws = rng.multivariate_normal(np.zeros(6), cov, size=200_000)
    R = Rotation.from_rotvec(draws[:, 3:]).as_matrix() @ R0
    t = t0 + draws[:, :3]
    t_base = np.einsum('nij,j->ni', R, T_camera_base[:3, 3]) + t
    R_base = R @ T_camera_base[:3, :3]
    dtheta = Rotation.from_matrix(R_base @ base0[0].T).as_rotvec()
    sampled = np.cov(np.hstack([t_base - base0[1], dtheta]).T)
    carried = carried_covariance(cov, R0 @ T_camera_base[:3, 3])
    scale = np.sqrt(np.outer(np.diag(carried), np.diag(carried)))
    assert np.abs(sampled - carried).max() / scale.max() < 0.02
    np.testing.assert_allclose(carried[3:, 3:], cov[3:, 3:])   # one rigid body: one turn
    np.testing.assert_allclose(carried_covariance(cov, np.zeros(3)), cov)


def test_pose_covariance_matches_the_analytic_translation_variance():
    rng = np.random.default_rng(0)
    source = rng.uniform(-2, 2, size=(4000, 3))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', [10, 20, 30], degrees=True).as_matrix()
    T[:3, 3] = [1.0, 2.0, 3.0]
    sigma = 0.02
    target = source @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=sigma, size=source.shape)
    cov = pose_covariance(T, source, target, noise_floor=1e-4)
    # Points centred on the camera origin: translation and rotation decouple, and the
    # translation variance is sigma^2 / K per axis.
    np.testing.assert_allclose(np.diag(cov)[:3], sigma ** 2 / len(source), rtol=0.1)
    assert np.all(np.diag(cov)[3:] < np.diag(cov)[:3])
    floored = pose_covariance(T, source, target, noise_floor=0.1)
    np.testing.assert_allclose(np.diag(floored)[:3], 0.1 ** 2 / len(source), rtol=0.05)
    assert np.allclose(pose_covariance(T, source, target, noise_floor=1e-4, scale=4.0), 4 * cov)


def test_pose_covariance_of_a_degenerate_view_is_finite_and_capped():
    line = np.zeros((100, 3))
    line[:, 0] = np.linspace(-1, 1, 100)     # rotation about x is unobservable
    cov = pose_covariance(np.eye(4), line, line, max_variance=50.0)
    eig = np.linalg.eigvalsh(cov)
    assert np.isfinite(cov).all() and eig.min() > 0 and np.isclose(eig.max(), 50.0)
    assert np.isclose(cov[3, 3], 50.0)
    assert np.allclose(pose_covariance(np.eye(4), line[:0], line[:0]), np.eye(6) * 1e2)


def _surfaces(rng, planes, n, noise):
    """Points on axis-aligned planes through the origin region, with their exact normals and
    ``noise`` [m] along the normal: (points, normals)."""
    points, normals = [], []
    for axis in planes:
        p = rng.uniform(-2, 2, size=(n, 3))
        p[:, axis] = 2.0 + rng.normal(scale=noise, size=n)
        points.append(p)
        normals.append(np.broadcast_to(np.eye(3)[axis], (n, 3)))
    return np.concatenate(points), np.concatenate(normals)


def test_surface_covariance_sees_what_a_view_of_planes_constrains():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', [5, -10, 30], degrees=True).as_matrix()
    T[:3, 3] = [0.0, 0.0, 0.2]   # above the middle of the floor: no lever couples z and tilt
    sigma = 0.01
    # The map: a floor (z) seen densely; the camera sees the same floor (in its own frame).
    map_points, map_normals = _surfaces(rng, [2], 20000, 0.0)
    seen, _ = _surfaces(rng, [2], 3000, sigma)
    camera = (seen - T[:3, 3]) @ T[:3, :3]
    cov = surface_covariance(T, camera, map_points, map_normals, cKDTree(map_points), gate=0.1,
                             noise_floor=1e-4, max_variance=50.0)
    # Along the floor's normal: sigma^2 / K, as for a mean of K independent offsets.
    assert cov[2, 2] == pytest.approx(sigma ** 2 / len(camera), rel=0.15)
    # A slide along the floor and a turn about its normal change no residual: unconstrained.
    for i in (0, 1, 5):
        assert cov[i, i] == pytest.approx(50.0), i
    # The point-to-point model on nearest neighbours reads those slides as known to millimetres:
    # what this covariance is for.
    matched = cKDTree(map_points).query(camera @ T[:3, :3].T + T[:3, 3])[1]
    naive = pose_covariance(T, camera, map_points[matched], noise_floor=1e-4)
    assert naive[0, 0] < 1e-5
    # Three walls: every direction constrained, small and positive definite.
    map_points, map_normals = _surfaces(rng, [0, 1, 2], 20000, 0.0)
    seen, _ = _surfaces(rng, [0, 1, 2], 3000, sigma)
    camera = (seen - T[:3, 3]) @ T[:3, :3]
    cov = surface_covariance(T, camera, map_points, map_normals, cKDTree(map_points), gate=0.1,
                             noise_floor=1e-4)
    eig = np.linalg.eigvalsh(cov)
    assert np.allclose(cov, cov.T) and eig.min() > 0 and eig.max() < 1e-3
    np.testing.assert_allclose(np.diag(cov)[:3], sigma ** 2 / 3000, rtol=0.25)
    # Nothing within the gate, or no finite point: the capped diagonal, never NaN.
    far = camera + 100.0
    assert np.allclose(surface_covariance(T, far, map_points, map_normals, cKDTree(map_points),
                                          gate=0.1), np.eye(6) * 1e2)
    assert np.allclose(surface_covariance(T, camera[:0], map_points, map_normals,
                                          cKDTree(map_points), gate=0.1), np.eye(6) * 1e2)


def test_map_crop_keeps_a_large_map_detailed_near_the_prior(new_domain_id, tmp_path):
    """A 1M-point building of identical rooms: thinned whole to the dense cap, the map no longer
    registers the frame from a guess (and the node says so when the map arrives); cropped
    around the guess, it does, and the crop is reused while the prior stays near it."""
    from cross_pcr_ros.data.synthetic import make_well_posed_pair
    from cross_pcr_ros.evaluation.bench import perturbed_guess
    from cross_pcr_ros.evaluation.scaling import _tiled_map

    pair = make_well_posed_pair(1, target_sensor='lidar', beams=16)
    map_file = tmp_path / 'building.npy'
    np.save(map_file, _tiled_map(pair.target.astype(np.float32), 1_000_000))
    frame = pair.source[::10].astype(np.float32)
    truth = pair.T_target_source
    guess = perturbed_guess(truth, 'map crop', (10.0, 0.2))
    domain = new_domain_id()
    proc = NodeProcess(domain, tmp_path / 'registrar.log', f'ros.map_file:={map_file}',
                       'ros.log_throttle:=0.0')
    peer = Peer(domain, proc)
    try:
        transforms = peer.record(TransformStamped, '/registrar/transform', LATCHED)
        statuses = peer.record(DiagnosticArray, '/diagnostics', 50, 'status')
        rosout = peer.record(Log, '/rosout', QoSProfile(
            depth=500, durability=DurabilityPolicy.TRANSIENT_LOCAL), 'rosout')
        peer.cloud_pub = peer.node.create_publisher(PointCloud2, 'cloud', qos_profile_sensor_data)
        guess_pub = peer.node.create_publisher(PoseWithCovarianceStamped,
                                               '/registrar/initial_guess', 1)
        ready = peer.spin_until(lambda: next((_status(m) for m in statuses
                                              if _status(m)[0].startswith('map ready')), None),
                                'the map file to be prepared', timeout=60.0)
        assert float(ready[1]['map_dense_spacing_m']) > 0.1   # 2.5 voxels
        peer.spin_until(lambda: any('ros.map_crop_radius' in m.msg for m in rosout),
                        'the hint to crop the thinned map')
        peer.spin_until(lambda: peer.cloud_pub.get_subscription_count() > 0
                        and guess_pub.get_subscription_count() > 0, 'subscriptions')

        def give_guess(T=guess):
            msg = PoseWithCovarianceStamped()
            msg.header.frame_id = 'map'
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            p.x, p.y, p.z = T[:3, 3]
            q.x, q.y, q.z, q.w = Rotation.from_matrix(T[:3, :3]).as_quat()
            taken = sum('initial guess set' in m.msg for m in rosout)
            guess_pub.publish(msg)
            peer.spin_until(lambda: sum('initial guess set' in m.msg for m in rosout) > taken,
                            'the initial guess to be taken')

        cloud = xyz_to_pointcloud2(frame, frame_id='camera')
        # The whole map, from the guess: thinned everywhere, it does not hold the frame.
        give_guess()
        message, values = send(peer, cloud, 11)
        assert values['prior'] == 'true' and 'map_crop_points' not in values
        assert message != 'accepted'

        assert _parameter_setter(peer)('ros.map_crop_radius', 6.0).successful
        give_guess()
        message, values = send(peer, cloud, 12)
        assert message == 'accepted', values.get('reason')
        assert values['map_crop_prepared'] == 'true'
        assert 50_000 < int(values['map_crop_points']) < 500_000
        T = _transform_of(peer.spin_until(lambda: _stamped(transforms, 12), 'transform')[0])
        assert _rotation_deg(T[:3, :3], truth[:3, :3]) < 1.5
        assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.05
        # The next frame starts from that answer, a few centimetres from the guess: same crop.
        message, values = send(peer, cloud, 13)
        assert message == 'accepted' and values['map_crop_prepared'] == 'false'
        # A prior 1 km off the map: no crop there; the frame still goes to the whole map, so
        # the wrong prior is rejected and counted (not skipped forever).
        off = guess.copy()
        off[:3, 3] += [1000.0, 0.0, 0.0]
        give_guess(off)
        message, values = send(peer, cloud, 14)
        assert values['map_crop'].startswith('none, the whole map')
        assert not message.startswith('skipped') and values['consecutive_rejects'] == '1'
    finally:
        peer.close()
        assert proc.stop() == 0, proc.output()[-3000:]
