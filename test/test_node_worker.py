"""The node's worker against its callbacks, in one process: what a map, a guess, a reset, a
recording request or a parameter change does when it comes while the worker is busy.

The callbacks are called directly, as the executor would, and the registrar's ``prepare`` is
wrapped to hold the worker where a test needs it held, so the orderings are exact.
"""

from __future__ import annotations

from pathlib import Path
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from cross_pcr_ros.ros.node import RegistrarNode
from cross_pcr_ros.ros.pointcloud2 import xyz_to_pointcloud2

ROOT = Path(__file__).resolve().parents[1]
MAP_FILE = ROOT / '..' / 'shared' / 'data' / '3dmatch' / 'geotransformer_demo' / 'ref.npy'

@pytest.fixture
def make_node(new_domain_id):
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=new_domain_id())
    nodes = []

    def make(**overrides) -> RegistrarNode:
        node = RegistrarNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        nodes.append(node)
        return node

    yield make
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown(context=context)


@pytest.fixture(scope='module')
def map_points() -> np.ndarray:
    if not MAP_FILE.is_file():
        pytest.skip('shared 3DMatch data missing')
    return np.load(MAP_FILE).astype(np.float32)


def until(predicate, what: str, timeout: float = 30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    pytest.fail(f'timed out waiting for {what}')


def spy_published(node: RegistrarNode) -> list:
    """``(publisher, message)`` of everything the node publishes from now on, each message a
    copy as it was sent (an output's header holds the cloud's own stamp object)."""
    import copy

    sent = []
    publish = node._publish

    def record(publisher, msg):
        sent.append((publisher, copy.deepcopy(msg)))
        publish(publisher, msg)

    node._publish = record
    return sent


def frame_status(node: RegistrarNode, sent: list, sec: int) -> dict:
    """The values of the status the node published for the cloud stamped ``sec`` (its last
    output: everything else of that frame went out before it), once it has."""
    def published():
        return next(({kv.key: kv.value for kv in m.status[0].values} for p, m in sent
                     if p is node._status_pub and m.header.stamp.sec == sec), None)

    return until(published, f'the status of the cloud stamped {sec}', timeout=120.0)


def map_msg(points: np.ndarray, sec: int = 1):
    msg = xyz_to_pointcloud2(points, frame_id='map')
    msg.header.stamp.sec = sec
    return msg


def guess_msg(x: float) -> PoseWithCovarianceStamped:
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = 'map'
    msg.pose.pose.position.x = x
    msg.pose.pose.orientation.w = 1.0
    return msg


def drain(node: RegistrarNode, map_points: np.ndarray) -> None:
    """Wait until the worker has handled what came before: a frame after it is processed."""
    done = node._counters['frames_skipped']
    node._on_cloud(xyz_to_pointcloud2(map_points[:10], frame_id='camera'))   # too few points
    until(lambda: node._counters['frames_skipped'] > done, 'the worker to drain')


def rig_node(make_node, **params):
    """A calibrating node given a simulated rig's designed extrinsic, its LiDAR scan (stamp
    10 s) prepared; returns the node and the recording."""
    from scipy.spatial.transform import Rotation

    from cross_pcr_ros.data.synthetic import make_rig_recordings

    rec = make_rig_recordings(3, 1)[0]
    T = rec.T_target_source
    guess = ','.join(f'{v:.9f}' for v in [*T[:3, 3], *Rotation.from_matrix(T[:3, :3]).as_quat()])
    node = make_node(**{'ros.mode': 'calibrate', 'ros.map_frame': 'lidar',
                        'ros.calibration_guess': guess, **params})
    scan = xyz_to_pointcloud2(rec.target, frame_id='lidar')
    scan.header.stamp.sec = 10
    node._on_map(scan)
    until(lambda: node._prepared is not None, 'the scan')
    return node, rec


class HeldPrepare:
    """Wraps ``registrar.prepare``: each call waits for :meth:`release` (once armed)."""

    def __init__(self, registrar) -> None:
        self._prepare = registrar.prepare
        self.armed = False
        self.entered = threading.Event()
        self._go = threading.Event()
        self.calls = 0
        registrar.prepare = self

    def __call__(self, *args, **kwargs):
        self.calls += 1
        if self.armed:
            self.entered.set()
            assert self._go.wait(30.0), 'never released'
        return self._prepare(*args, **kwargs)

    def release(self) -> None:
        self._go.set()


def test_maps_faster_than_they_are_prepared_do_not_starve_the_frames(make_node, map_points):
    node = make_node()
    registrar = node._registrar
    prepare = registrar.prepare

    def slow(*args, **kwargs):
        time.sleep(0.3)
        return prepare(*args, **kwargs)

    registrar.prepare = slow
    stop = threading.Event()

    def feed():   # a new map every 0.1 s, three times faster than one is prepared
        k = 0
        while not stop.is_set():
            k += 1
            node._on_map(map_msg(map_points + np.float32(1e-3 * k), sec=k))
            time.sleep(0.1)

    feeder = threading.Thread(target=feed)
    feeder.start()
    try:
        until(lambda: node._prepared is not None, 'the first map')
        node._on_cloud(xyz_to_pointcloud2(map_points[:10], frame_id='camera'))
        until(lambda: node._counters['frames_skipped'] >= 1, 'the frame to be processed',
              timeout=10.0)
        assert node._counters['maps_received'] > 2   # maps kept coming meanwhile
    finally:
        stop.set()
        feeder.join()


def test_the_same_map_again_keeps_the_prepared_map_and_the_prior(make_node, map_points):
    node = make_node()
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    prepared = node._prepared
    node._on_initial_guess(guess_msg(0.5))
    # Re-published (a map server on a timer), with a new stamp: kept as it is.
    node._on_map(map_msg(map_points, sec=2))
    drain(node, map_points)
    assert node._prepared is prepared
    assert node._prior is not None and node._prior[0, 3] == 0.5 and node._prior_is_guess
    # Another map: prepared anew, and the prior is forgotten.
    node._on_map(map_msg(map_points + np.float32(0.01), sec=3))
    until(lambda: node._prepared is not prepared, 'the other map')
    assert node._prior is None


def test_a_guess_while_the_map_is_prepared_is_kept_for_it(make_node, map_points):
    node = make_node()
    held = HeldPrepare(node._registrar)
    held.armed = True
    node._on_map(map_msg(map_points))
    assert held.entered.wait(30.0)
    node._on_initial_guess(guess_msg(0.7))   # the user's pose in the map being loaded
    held.release()
    until(lambda: node._prepared is not None, 'the map')
    assert node._prior is not None and node._prior[0, 3] == 0.7 and node._prior_is_guess
    # A guess that came before the map it is overwritten by does not stand.
    node._on_initial_guess(guess_msg(0.9))
    node._on_map(map_msg(map_points + np.float32(0.01), sec=2))
    until(lambda: node._prepared is not None and node._map_job is None
          and node._prior is None, 'the second map to clear the older guess')


def _held_map(node: RegistrarNode, points: np.ndarray, sec: int, frame: str) -> HeldPrepare:
    """Send the map ``points`` in ``frame``, stamped ``sec``, and hold its preparation: the
    worker waits inside it until :meth:`HeldPrepare.release`."""
    held = HeldPrepare(node._registrar)
    held.armed = True
    msg = map_msg(points, sec=sec)
    msg.header.frame_id = frame
    node._on_map(msg)
    assert held.entered.wait(30.0)
    return held


def _map_stands(node: RegistrarNode, frame: str) -> bool:
    """Whether the map in ``frame`` is committed, read under the lock it is committed under
    (its frame is set before the prior is settled, in one block)."""
    with node._cond:
        return node._map_frame == frame and node._map_job is None


def test_a_guess_in_the_old_maps_frame_is_dropped_for_a_new_map_in_another(make_node,
                                                                            map_points, capfd):
    """With ``ros.map_frame`` empty a new map may come in another frame. A guess that comes
    while it is prepared passes the check against the old map's frame; once the new map
    stands, a guess in the old frame is not a pose in the new one: it is ignored."""
    node = make_node(**{'ros.map_frame': ''})
    first = map_msg(map_points)
    first.header.frame_id = 'utm'
    node._on_map(first)
    until(lambda: node._prepared is not None, 'the first map')
    held = _held_map(node, map_points + np.float32(0.01), 2, 'odom')
    guess = guess_msg(0.7)
    guess.header.frame_id = 'utm'   # the map frame the node still has
    node._on_initial_guess(guess)
    assert node._prior is not None and node._prior_is_guess
    held.release()
    until(lambda: _map_stands(node, 'odom'), 'the second map')
    assert node._prior is None and not node._prior_is_guess
    assert "initial guess ignored: its frame 'utm' is not the map frame 'odom'" in \
        capfd.readouterr().err
    # A guess in the standing map's frame ('odom') while a map in 'map' is prepared, which a
    # frame registered against the 'odom' map before the new one stood: its answer, a pose in
    # 'odom' too, is dropped with the guess.
    held = _held_map(node, map_points + np.float32(0.03), 5, 'map')
    guess.header.frame_id = 'odom'
    node._on_initial_guess(guess)
    assert node._prior is not None and node._prior_is_guess
    with node._cond:                # as an accepted frame leaves it (_process)
        node._prior_is_guess = False
    held.release()
    until(lambda: _map_stands(node, 'map'), 'the map in map')
    assert node._prior is None
    # After a reset, a global answer against the old map ('map') is a pose in its frame: a
    # map in 'odom' drops it.
    held = _held_map(node, map_points + np.float32(0.04), 6, 'odom')
    node._reset_locked()
    with node._cond:
        node._prior = np.eye(4)     # as a frame registered globally against 'map' sets it
    held.release()
    until(lambda: _map_stands(node, 'odom'), 'the map in odom')
    assert node._prior is None
    assert "prior dropped: it is a pose in the frame 'map' of the map before" in \
        capfd.readouterr().err
    # A guess without a frame, while another map (in 'map') is prepared, stands for it.
    held = _held_map(node, map_points + np.float32(0.02), 7, 'map')
    guess.header.frame_id = ''
    node._on_initial_guess(guess)
    held.release()
    until(lambda: _map_stands(node, 'map'), 'the third map')
    assert node._prior is not None and node._prior[0, 3] == 0.7 and node._prior_is_guess


def test_a_guess_for_a_waiting_map_stands_when_that_map_is_sent_again(make_node, map_points):
    """A map server on a timer sends the waiting map again after the user's guess for it: the
    copy is the same map, and the guess stays meant for it."""
    node = make_node()
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the first map')
    held = HeldPrepare(node._registrar)
    held.armed = True
    node._on_map(map_msg(map_points + np.float32(0.01), sec=2))   # the worker is busy with it
    assert held.entered.wait(30.0)
    other = map_points + np.float32(0.02)
    node._on_map(map_msg(other, sec=3))      # waits for the worker
    node._on_initial_guess(guess_msg(0.7))   # the user's pose in that map
    node._on_map(map_msg(other, sec=4))      # the same map again
    held.release()
    until(lambda: held.calls == 2 and node._map_job is None and node._prepared is not None
          and node._map_stamp == 4 * 10**9, 'the waiting map')
    assert node._prior is not None and node._prior[0, 3] == 0.7 and node._prior_is_guess


def test_a_parameter_change_that_comes_with_a_map_is_applied(make_node, map_points):
    node = make_node()
    held = HeldPrepare(node._registrar)
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    first = node._registrar
    held.armed = True
    node._on_map(map_msg(map_points + np.float32(0.01), sec=2))
    assert held.entered.wait(30.0)
    # While the worker prepares that map: a core parameter changes and another map comes.
    result = node.set_parameters([Parameter('pyramid.voxel_size', value=0.06)])[0]
    assert result.successful, result.reason
    node._on_map(map_msg(map_points + np.float32(0.02), sec=3))
    held.release()
    until(lambda: node._registrar is not first, 'the registrar to be rebuilt')
    assert node._registrar.config.pyramid.voxel_size == 0.06
    until(lambda: node._map_points is not None
          and node._map_points[0, 0] == map_points[0, 0] + np.float32(0.02), 'the last map')


def test_a_rigs_scans_are_reported_once_per_throttle_period(make_node):
    """Calibrating, every LiDAR sweep is a new map: the first is reported, later ones at most
    once per ros.log_throttle, with the count of those left out."""
    node, rec = rig_node(make_node, **{'ros.log_throttle': 3600.0})
    lines = []
    logger = node.get_logger()
    info = logger.info
    logger.info = lambda text, *a, **k: (lines.append(text), info(text, *a, **k))

    def ready():
        return [t for t in lines if t.startswith('map ready')]

    def scan(sec):
        msg = xyz_to_pointcloud2(rec.target, frame_id='lidar')
        msg.header.stamp.sec = sec
        node._on_map(msg)

    try:
        # The first scan (stamped 10, rig_node's) was reported and started the period.
        for sec, left_out in ((11, 1), (12, 2), (13, 3)):   # one at a time (the latest wins)
            scan(sec)
            until(lambda: node._throttle._suppressed.get('calibration scan') == left_out,
                  f'the scan stamped {sec} left out')
        assert not ready()
        node._throttle._last.clear()   # the period is over
        scan(14)
        until(ready, 'the scan stamped 14 reported')
    finally:
        logger.info = info
    assert len(ready()) == 1 and '(prepared in' in ready()[0], ready()
    assert ready()[0].endswith('(3 more scans since the last report)'), ready()


def test_every_record_request_is_counted(make_node):
    node = make_node(**{'ros.mode': 'calibrate'})
    replies = [node._on_record(Trigger.Request(), Trigger.Response()).message
               for _ in range(2)]
    assert 'recording 1;' in replies[0] and 'recording 2;' in replies[1]
    assert node._record_requests == 2
    node._on_reset(Trigger.Request(), Trigger.Response())
    assert node._record_requests == 0


def _record_twice(node: RegistrarNode, rec, before_second=None) -> list[dict]:
    """Two ~/record requests, each answered by the rig's camera frame (its own noise, stamped
    10 s and 10.05 s, at the scan's stamp); ``before_second()`` runs between them. Returns the
    two frames' status values."""
    from cross_pcr_ros.data.synthetic import voxel_downsample

    sent = spy_published(node)
    points = voxel_downsample(rec.source, 0.02)
    statuses = []
    for seed, nanosec in ((1, 0), (2, 50_000_000)):
        if seed == 2 and before_second is not None:
            before_second()
        node._on_record(Trigger.Request(), Trigger.Response())
        noisy = points + np.random.default_rng(seed).normal(scale=0.003, size=points.shape)
        camera = xyz_to_pointcloud2(noisy.astype(np.float32), frame_id='camera')
        camera.header.stamp.sec, camera.header.stamp.nanosec = 10, nanosec
        node._on_cloud(camera)
        statuses.append(until(lambda: next(
            ({kv.key: kv.value for kv in m.status[0].values} for p, m in sent
             if p is node._status_pub and m.header.stamp.sec == 10
             and m.header.stamp.nanosec == nanosec), None), 'the recording', timeout=120.0))
    return statuses


def test_a_second_recording_of_the_same_place_is_refused(make_node):
    """Several ~/record calls at a standstill: one place counted twice would make the
    extrinsic's sigmas read small (three copies read 0); the repeat is refused and said."""
    node, rec = rig_node(make_node)
    first, second = _record_twice(node, rec)
    # The first is accepted (from the designed extrinsic, the rig's own): the second repeats
    # an accepted place, not a rejected one that it could take again.
    assert first['accepted'] == 'true' and first['calibration_recordings'] == '1', first
    assert second['calibration'].startswith('recording refused: the camera and the LiDAR see '
                                            'what recording 1 saw'), second
    with node._cond:
        assert len(node._calibrator) == 1 and node._record_requests == 0


def test_a_reset_during_the_same_place_check_drops_the_recording(make_node):
    """The same-place check runs outside the lock; a ~/reset landing there clears the
    recordings, and the repeat's index then points past them: the recording is dropped and
    said, not an internal error."""
    node, rec = rig_node(make_node)
    calibrator = node._calibrator
    same_place = calibrator.same_place

    def reset_inside(*args, **kwargs):
        found = same_place(*args, **kwargs)
        node._on_reset(Trigger.Request(), Trigger.Response())
        return found

    def arm():
        calibrator.same_place = reset_inside

    statuses = _record_twice(node, rec, before_second=arm)
    # (Accepted, so that the old code indexed the cleared recordings to see whether it retook
    # a rejected one.)
    assert statuses[1]['accepted'] == 'true', statuses[1]
    assert statuses[1]['calibration'].startswith('recording dropped: ~/reset'), statuses[1]
    assert node._counters['errors'] == 0
    with node._cond:
        assert len(node._calibrator) == 0


def test_a_reset_during_the_calibration_fit_is_not_undone(make_node):
    from cross_pcr_ros.data.synthetic import voxel_downsample

    node, rec = rig_node(make_node)
    calibrator = node._calibrator
    estimate = calibrator.estimate

    def reset_during_the_fit(*args, **kwargs):
        result = estimate(*args, **kwargs)
        assert result is not None   # the designed extrinsic starts a fit of one recording
        node._on_reset(Trigger.Request(), Trigger.Response())
        return result

    calibrator.estimate = reset_during_the_fit
    node._on_record(Trigger.Request(), Trigger.Response())
    camera = xyz_to_pointcloud2(voxel_downsample(rec.source, 0.02), frame_id='camera')
    camera.header.stamp.sec = 10
    node._on_cloud(camera)
    until(lambda: node._last_status.message.split(':')[0] in ('accepted', 'rejected'),
          'the recording', timeout=120.0)
    values = {kv.key: kv.value for kv in node._last_status.values}
    assert values.get('calibration') == 'not updated: ~/reset came during the fit', (
        node._last_status.message, values)
    assert node._calibration_T is None and len(node._calibrator) == 0


def test_a_reset_is_answered_after_the_extrinsic_file_of_the_recordings_before_it(
        make_node, tmp_path, monkeypatch):
    """A ~/reset that comes while the extrinsic is being written waits for the write: once it
    is answered, no file of the recordings it cleared can follow. The node's state lock stays
    free during the write (a slow disk held up the heartbeat and every callback)."""
    import cross_pcr_ros.ros.node as node_module
    from cross_pcr_ros.data.synthetic import voxel_downsample

    out = tmp_path / 'extrinsic.yaml'
    node, rec = rig_node(make_node, **{'ros.calibration_file': str(out)})
    render, seen = node_module.extrinsic_yaml, {}

    def reset_during_the_write(*args, **kwargs):
        reset = threading.Thread(target=node._on_reset,
                                 args=(Trigger.Request(), Trigger.Response()))
        reset.start()
        reset.join(0.5)
        seen['reset_waited'] = reset.is_alive()
        seen['thread'] = reset

        def try_the_lock():
            seen['lock_free'] = node._cond.acquire(timeout=2.0)
            if seen['lock_free']:
                node._cond.release()

        other = threading.Thread(target=try_the_lock)
        other.start()
        other.join(5.0)
        return render(*args, **kwargs)

    monkeypatch.setattr(node_module, 'extrinsic_yaml', reset_during_the_write)
    node._on_record(Trigger.Request(), Trigger.Response())
    camera = xyz_to_pointcloud2(voxel_downsample(rec.source, 0.02), frame_id='camera')
    camera.header.stamp.sec = 10
    node._on_cloud(camera)
    until(lambda: 'thread' in seen and not seen['thread'].is_alive(), 'the reset', 120.0)
    assert seen['reset_waited'] and out.is_file() and seen['lock_free']
    assert node._calibration_T is None and len(node._calibrator) == 0   # the reset stands


def test_a_utm_map_message_registers_in_its_own_coordinates(make_node):
    from test_large_coordinates import OFFSET
    from test_pointcloud2 import make_cloud, structured
    from test_registrar import load_pair

    from cross_pcr_ros.core.geometry import relative_motion, translated

    source, target, gt = load_pair('3dmatch-geotransformer-demo')
    utm = target.astype(np.float64) + OFFSET
    msg = make_cloud(structured(utm, dtype={'names': ['x', 'y', 'z'], 'formats': ['<f8'] * 3}))
    msg.header.frame_id = 'map'
    node = make_node(**{'ros.camera_frame': 'camera'})
    node._on_map(msg)
    until(lambda: node._prepared is not None, 'the UTM map')
    assert node._map_points.dtype == np.float64 and node._prepared.origin.any()
    poses = []
    publish = node._publish
    node._publish = lambda publisher, m: (poses.append(m) if publisher is node._pose_pub
                                          else None, publish(publisher, m))
    node._on_cloud(xyz_to_pointcloud2(source, frame_id='camera'))
    until(lambda: node._last_status.message.split(':')[0] in ('accepted', 'rejected', 'skipped'),
          'the frame', timeout=120.0)
    assert node._last_status.message == 'accepted', node._last_status.message
    rot, trans = relative_motion(node._prior, translated(gt, OFFSET))
    assert rot < 5.0 and trans < 0.2, (rot, trans)   # this pair: 1.3 deg, 0.09 m
    # The pose's covariance is measured about the map's local origin: the same figure as for
    # the map at the origin (a shift left out would put the points 5e5 m off their surfaces).
    assert len(poses) == 1
    local = node._registrar.register(source, target)
    assert local.accepted
    from cross_pcr_ros.ros.covariance import surface_covariance
    prepared = node._registrar.prepare(target)
    expected = surface_covariance(local.T_target_source, local.source_points, prepared.dense,
                                  prepared.normals, prepared.dense_tree,
                                  gate=node._registrar.config.acceptance.inlier_distance
                                  * node._registrar.config.pyramid.voxel_size,
                                  noise_floor=node._settings.covariance_noise_floor,
                                  scale=node._settings.covariance_scale)
    published = np.array(poses[0].pose.covariance).reshape(6, 6)
    # The two answers differ a little (here 1 % in the variances): 10 % of the largest.
    np.testing.assert_allclose(published, expected, rtol=0, atol=0.1 * np.diag(expected).max())
    np.testing.assert_allclose(np.diag(published), np.diag(expected), rtol=0.1)


def test_whole_numbers_for_real_parameters_and_an_unquoted_camera_height(make_node):
    # rclpy types a parameter by its default: without dynamic typing a `1` for a double in a
    # parameter file stops the node, and `ros2 param set ... 2` is refused.
    node = make_node(**{'pyramid.voxel_size': 1, 'ros.max_frame_age': 5,
                        'ros.gravity_in_camera': '0,1,0', 'ros.camera_height': 1.2})
    assert node._registrar.config.pyramid.voxel_size == 1.0
    assert node._settings.max_frame_age == 5.0 and isinstance(node._settings.max_frame_age, float)
    assert node._settings.camera_height == '1.2'
    result = node.set_parameters([Parameter('ros.covariance_scale', value=2)])[0]
    assert result.successful, result.reason
    assert node._settings.covariance_scale == 2.0
    # The ranges still hold, whatever the type.
    result = node.set_parameters([Parameter('pyramid.voxel_size', value=-1)])[0]
    assert not result.successful and 'pyramid.voxel_size' in result.reason
    result = node.set_parameters([Parameter('ros.max_frame_age', value='soon')])[0]
    assert not result.successful and 'ros.max_frame_age' in result.reason


def test_a_change_the_map_cannot_take_keeps_the_registrar_and_its_map(make_node, map_points):
    node = make_node()
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    registrar, prepared = node._registrar, node._prepared
    # Valid on its own, but the 3DMatch fragment (a few metres) thins to too few points.
    result = node.set_parameters([Parameter('pyramid.voxel_size', value=5.0)])[0]
    assert result.successful, result.reason
    until(lambda: 'core parameters not applied' in node._last_status.message, 'the refusal')
    assert node._registrar is registrar and node._prepared is prepared
    # Later statuses keep saying so, until a change is applied.
    drain(node, map_points)
    keys = {kv.key for kv in node._last_status.values}
    assert 'parameters_not_applied' in keys and 'skipped' in node._last_status.message
    # Set back to a value that works, the node rebuilds and prepares the map again; the
    # later status stays, no longer saying the parameters are not applied.
    assert node.set_parameters([Parameter('pyramid.voxel_size', value=0.06)])[0].successful
    until(lambda: node._registrar is not registrar, 'the rebuild')
    until(lambda: 'parameters_not_applied' not in {kv.key for kv in node._last_status.values},
          'the untagged status')
    assert 'skipped' in node._last_status.message
    assert 'not applied' not in node._last_status.message
    assert node._prepared is not None and node._prepared is not prepared
    # A checkpoint is checked only where the backend uses it.
    rebuilt = node._registrar
    result = node.set_parameters([Parameter('features.checkpoint', value='/nope/x.pt')])[0]
    assert result.successful, result.reason
    until(lambda: node._registrar is not rebuilt, 'the rebuild with the checkpoint set')
    assert node._unapplied is None
    drain(node, map_points)
    assert 'parameters_not_applied' not in {kv.key for kv in node._last_status.values}


def test_an_applied_change_replaces_the_refusal_with_its_own_status(make_node, map_points):
    node = make_node()
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    assert node.set_parameters([Parameter('pyramid.voxel_size', value=5.0)])[0].successful
    until(lambda: 'core parameters not applied' in node._last_status.message, 'the refusal')
    registrar = node._registrar
    assert node.set_parameters([Parameter('pyramid.voxel_size', value=0.06)])[0].successful
    until(lambda: node._registrar is not registrar, 'the rebuild')
    # The status says so at once: the heartbeat no longer repeats the refusal's ERROR.
    until(lambda: node._last_status.message == 'core parameters applied', 'the OK status')
    assert node._last_status.level == DiagnosticStatus.OK
    assert 'parameters_not_applied' not in {kv.key for kv in node._last_status.values}


def test_calibration_keeps_a_prior_set_by_the_user(make_node):
    node = make_node(**{'ros.mode': 'calibrate', 'prior.translation_radius': 0.5})
    prior = node._registrar.config.prior
    assert (prior.mode, prior.translation_radius, prior.rotation_radius) == ('restrict', 0.5,
                                                                             10.0)
    assert (node._calibrator.max_shift_m, node._calibrator.max_turn_deg) == (0.5, 10.0)
    default = make_node(**{'ros.mode': 'calibrate'})
    assert default._registrar.config.prior.translation_radius == 0.25
    assert default._calibrator.max_shift_m == 0.25


def test_calibration_recordings_survive_a_change_that_keeps_their_preparation(make_node,
                                                                             map_points):
    node = make_node(**{'ros.mode': 'calibrate'})
    cloud = node._registrar.prepare(map_points)
    node._calibrator.add(cloud, cloud, None)
    # An acceptance threshold: the recorded clouds are prepared as before, so they stay.
    calibrator = node._calibrator
    assert node.set_parameters([Parameter('acceptance.min_fitness', value=0.25)])[0].successful
    until(lambda: node._calibrator is not calibrator, 'the rebuild')
    drain(node, map_points)   # the worker's round, the re-added recording with it, is over
    assert len(node._calibrator) == 1
    calibrator = node._calibrator
    # The range gate: the recorded camera clouds were gated with the old one, so they go.
    assert node.set_parameters([Parameter('pyramid.max_range', value=7.5)])[0].successful
    until(lambda: node._calibrator is not calibrator, 'the second rebuild')
    drain(node, map_points)
    assert len(node._calibrator) == 0
    node._calibrator.add(cloud, cloud, None)
    calibrator = node._calibrator
    # The voxel: they would be prepared otherwise, so they go.
    assert node.set_parameters([Parameter('pyramid.voxel_size', value=0.06)])[0].successful
    until(lambda: node._calibrator is not calibrator, 'the third rebuild')
    drain(node, map_points)
    assert len(node._calibrator) == 0


def test_a_parameter_the_node_does_not_have_is_reported(make_node, capfd):
    make_node(**{'pyramid.voxelsize': 0.1})
    assert "parameter 'pyramid.voxelsize' is not a parameter of this node" in \
        capfd.readouterr().err


def test_a_missing_checkpoint_of_the_learned_backend_is_refused_at_once(make_node):
    pytest.importorskip('torch')
    node = make_node(**{'features.backend': 'learned'})
    result = node.set_parameters([Parameter('features.checkpoint', value='/nope/x.pt')])[0]
    assert not result.successful and 'features.checkpoint: no such file' in result.reason


def test_a_map_the_index_refuses_falls_back_to_the_whole_map(make_node, map_points):
    # Two invalid points marked by a huge value: the crop index refuses the map, the frames
    # are registered against the whole (prepared) map instead of failing.
    strays = np.vstack([map_points, np.full((2, 3), 2e6, np.float32)])
    node = make_node(**{'ros.map_crop_radius': 5.0})
    node._on_map(map_msg(strays))
    until(lambda: node._prepared is not None, 'the map')
    values = {}
    assert node._map_crop(np.eye(4), 5.0, values) is node._prepared
    assert 'the whole map' in values['map_crop'] and 'more than' in values['map_crop']
    # The refusal is remembered for this map: the index (a sort of the whole map) is not
    # tried again on every frame.
    import cross_pcr_ros.ros.node as node_module
    tries = []
    real = node_module.MapIndex
    node_module.MapIndex = lambda *a, **k: tries.append(1) or real(*a, **k)
    try:
        again = {}
        assert node._map_crop(np.eye(4), 5.0, again) is node._prepared
        assert 'more than' in again['map_crop'] and tries == []
    finally:
        node_module.MapIndex = real


def test_a_guess_before_the_first_map_is_kept_for_it(make_node, map_points):
    node = make_node()
    node._on_initial_guess(guess_msg(0.4))   # sent at start-up, before the map server's map
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    drain(node, map_points)
    assert node._prior is not None and node._prior[0, 3] == 0.4 and node._prior_is_guess


def test_a_change_that_keeps_the_preparation_keeps_the_prepared_map(make_node, map_points):
    node = make_node(**{'ros.map_crop_radius': 5.0})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    registrar, prepared = node._registrar, node._prepared
    node._map_crop(np.eye(4), 5.0, {})
    local = node._local_map
    assert local is not None and local.registrar is registrar
    assert node.set_parameters([Parameter('acceptance.min_fitness', value=0.25)])[0].successful
    until(lambda: node._registrar is not registrar, 'the rebuild')
    assert node._prepared is prepared                 # not prepared again
    assert node._registrar.config.acceptance.min_fitness == 0.25
    # The crops stand, and the next come from the new registrar (the old one, a learned
    # network with it, was kept alive by the crops' index).
    assert node._local_map is local and local.registrar is node._registrar
    assert node.set_parameters([Parameter('pyramid.voxel_size', value=0.06)])[0].successful
    until(lambda: node._prepared is not prepared, 'the map prepared again for the voxel')


def test_calibrating_the_cloud_nearest_the_scan_is_registered(make_node):
    from builtin_interfaces.msg import Time as TimeMsg
    from rclpy.time import Time

    node = make_node(**{'ros.mode': 'calibrate'})
    assert node._frames.maxlen >= 16
    assert make_node()._frames.maxlen == 1   # localizing: the latest frame wins
    clouds = []
    # A negative stamp among them (rclpy's Time refuses it): no exception, it is never nearest.
    for sec, nanosec in ((4, 600_000_000), (-1, 0), (5, 50_000_000), (5, 400_000_000)):
        msg = xyz_to_pointcloud2(np.zeros((3, 3)), frame_id='camera')
        msg.header.stamp = TimeMsg(sec=sec, nanosec=nanosec)
        clouds.append(msg)
    with pytest.raises(ValueError):
        Time.from_msg(clouds[1].header.stamp)
    with node._cond:   # the worker waits for a notification that never comes meanwhile
        node._map_stamp = 5_000_000_000
        node._frames.extend(_frame(c) for c in clouds)
        dropped = node._counters['frames_dropped']
        chosen = node._next_frame()
        left = [f.msg for f in node._frames]
        node._frames.clear()
        node._map_stamp = None
    assert chosen.msg is clouds[2]                      # 0.05 s from the scan
    assert left == [clouds[3]]                          # a later one waits for the next scan
    assert node._counters['frames_dropped'] == dropped + 2


def _frame(msg):
    from cross_pcr_ros.ros.node import _Frame

    return _Frame(msg, time.monotonic())


def test_a_recording_is_prepared_as_register_prepares_a_frame(make_node, map_points):
    node = make_node(**{'ros.mode': 'calibrate', 'ros.calibration_stamp_tolerance': 0.0})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the scan')
    calls = []
    prepare = node._registrar.prepare

    def spy(cloud, **kwargs):
        calls.append(kwargs)
        return prepare(cloud, **kwargs)

    node._registrar.prepare = spy
    future = node._on_record(Trigger.Request(), Trigger.Response())
    assert future.success
    node._on_cloud(xyz_to_pointcloud2(map_points[::2], frame_id='camera'))
    # register() also calls prepare for its (prepared) target: the source's call is the one.
    until(lambda: [c for c in calls if c.get('name') == 'source'], 'the recording')
    (kwargs,) = [c for c in calls if c.get('name') == 'source']
    np.testing.assert_array_equal(kwargs['viewpoint'], np.zeros(3))
    assert kwargs['apply_range_gate'] is True and kwargs['up'] is None


def test_publishing_during_shutdown_is_quiet_and_otherwise_not(make_node):
    node = make_node()

    class Gone:
        def publish(self, msg):
            raise RuntimeError('publisher handle is invalid')

    with pytest.raises(RuntimeError):
        node._publish(Gone(), object())     # a real failure while running is not hidden
    with node._cond:                        # the worker stays asleep meanwhile
        node._stop = True                   # shutting down: the worker finishing a fit
        try:
            node._publish(Gone(), object())
        finally:
            node._stop = False


def test_negative_stamps_are_rejected_with_their_reason(make_node, map_points):
    from builtin_interfaces.msg import Time as TimeMsg

    node = make_node(**{'ros.max_frame_age': 1.0})
    # A map stamped before 1970: refused before anything of the node changes.
    bad_map = map_msg(map_points)
    bad_map.header.stamp = TimeMsg(sec=-5, nanosec=0)
    node._on_map(bad_map)
    until(lambda: 'map refused' in node._last_status.message, 'the map refusal')
    assert node._prepared is None and node._map_stamp is None
    assert 'not a valid time' in node._last_status.message
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    # A cloud stamped so: skipped with its reason, counted, and the worker goes on.
    skipped = node._counters['frames_skipped']
    cloud = xyz_to_pointcloud2(map_points[:5000], frame_id='camera')
    cloud.header.stamp = TimeMsg(sec=-1, nanosec=0)
    node._on_cloud(cloud)
    # The count goes up before the status is set: wait for both.
    until(lambda: node._counters['frames_skipped'] > skipped
          and node._last_status.message.startswith('skipped'), 'the skip')
    assert 'stamp' in node._last_status.message and node._counters['errors'] == 0
    drain(node, map_points)   # the worker still runs


def test_an_error_that_repeats_on_every_frame_is_logged_throttled(make_node, capfd):
    node = make_node(**{'ros.log_throttle': 60.0})
    errors = node._counters['errors']

    def broken(_):
        raise KeyError('a defect')

    for _ in range(3):
        node._guarded(broken, None)
    assert node._counters['errors'] == errors + 3       # every one counted
    err = capfd.readouterr().err
    assert err.count('unexpected error in the registrar worker') == 1 and 'KeyError' in err


def _status_values(node: RegistrarNode) -> dict:
    return {kv.key: kv.value for kv in node._last_status.values}


def _register_frame(node: RegistrarNode, cloud, sec: int) -> tuple[str, dict]:
    """Hand ``cloud`` stamped ``sec`` to the node and wait for its verdict (the sec-th frame)."""
    cloud.header.stamp.sec = sec
    node._on_cloud(cloud)
    until(lambda: node._counters['frames_processed'] >= sec and node._last_status is not None
          and node._last_status.message.split(':')[0] in ('accepted', 'rejected'),
          f'frame {sec}', timeout=120.0)
    return node._last_status.message, _status_values(node)


def test_the_prior_is_forgotten_after_reset_prior_after_rejects(make_node, map_points):
    # Every frame rejected (no answer has ten million inliers): the guess stays the prior for
    # two rejections, then is dropped.
    node = make_node(**{'ros.reset_prior_after_rejects': 2,
                        'acceptance.min_inliers': 10_000_000, 'ros.camera_frame': 'camera'})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    node._on_initial_guess(guess_msg(0.0))
    cloud = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    seen = []
    for sec in (1, 2, 3):
        message, values = _register_frame(node, cloud, sec)
        seen.append((message.split(':')[0], values['prior']))
    assert seen == [('rejected', 'true'), ('rejected', 'true'), ('rejected', 'false')], seen


def test_points_at_the_origin_are_dropped_by_the_node(make_node, map_points):
    # A depth driver marks missing pixels with (0, 0, 0): they are no points.
    node = make_node(**{'ros.camera_frame': 'camera'})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    cloud = np.vstack([map_points[::2], np.zeros((400, 3), np.float32)])
    _, values = _register_frame(node, xyz_to_pointcloud2(cloud, frame_id='camera'), 1)
    assert int(values['finite_points']) == len(map_points[::2]), values


def _skip_frame(node: RegistrarNode, cloud, sec: int) -> str:
    """Hand ``cloud`` stamped ``sec`` to the node and wait for it to be skipped; its status."""
    cloud.header.stamp.sec = sec
    skipped = node._counters['frames_skipped']
    node._on_cloud(cloud)
    until(lambda: node._counters['frames_skipped'] > skipped
          and node._last_status.message.startswith('skipped'), f'frame {sec} skipped')
    return node._last_status.message


def test_a_cloud_of_no_returns_is_refused_for_what_its_points_are(make_node, map_points):
    """Points at the origin are finite: a cloud of them is refused as no returns, not as a
    cloud without finite points (where a user would look for NaNs); the map alike."""
    node = make_node(**{'ros.camera_frame': 'camera', 'ros.min_points': 50})
    node._on_map(map_msg(np.zeros((100, 3), np.float32)))
    until(lambda: 'map refused' in node._last_status.message, 'the refusal')
    assert 'no valid point (of 100: 100 at the origin (no return))' in \
        node._last_status.message, node._last_status.message
    node._on_map(map_msg(map_points, sec=2))
    until(lambda: node._prepared is not None, 'the map')
    cloud = np.vstack([np.zeros((90, 3), np.float32), np.full((6, 3), np.nan, np.float32),
                       map_points[:4]])
    message = _skip_frame(node, xyz_to_pointcloud2(cloud, frame_id='camera'), 3)
    assert '4 valid points of 100: 6 not finite, 90 at the origin (no return), fewer than ' \
        'ros.min_points 50' in message, message
    message = _skip_frame(node, xyz_to_pointcloud2(cloud[:90], frame_id='camera'), 4)
    assert 'empty cloud (0 valid points of 90: 90 at the origin (no return))' in message


def test_each_kind_of_malformed_cloud_is_logged_within_the_throttle(make_node, capfd):
    node = make_node(**{'ros.camera_frame': 'camera', 'ros.log_throttle': 60.0})
    cloud = np.random.default_rng(0).uniform(-1, 1, (200, 3)).astype(np.float32)
    no_z = xyz_to_pointcloud2(cloud, frame_id='camera')
    no_z.fields = no_z.fields[:2]
    short = xyz_to_pointcloud2(cloud, frame_id='camera')
    short.data = bytes(short.data)[:-12]
    shorter = xyz_to_pointcloud2(cloud, frame_id='camera')
    shorter.data = bytes(shorter.data)[:-24]
    for sec, msg in enumerate([no_z, short, shorter], start=1):
        _skip_frame(node, msg, sec)
    err = capfd.readouterr().err
    assert 'lacks the field(s) z' in err and 'PointCloud2 data has 2388 bytes' in err
    # The same malformation with other numbers is the same reason: throttled.
    assert 'PointCloud2 data has 2376 bytes' not in err


def test_a_guess_while_a_frame_is_registered_stands_and_the_frame_is_still_published(
        make_node, map_points):
    node = make_node(**{'ros.camera_frame': 'camera'})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    registrar = node._registrar
    register = registrar.register
    entered, go = threading.Event(), threading.Event()

    def held(*args, **kwargs):
        entered.set()
        assert go.wait(60.0), 'never released'
        return register(*args, **kwargs)

    registrar.register = held
    cloud = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    cloud.header.stamp.sec = 1
    node._on_cloud(cloud)
    assert entered.wait(30.0)
    node._on_initial_guess(guess_msg(0.7))     # while the frame is being registered
    go.set()
    until(lambda: node._counters['frames_processed'] >= 1 and node._last_status is not None
          and node._last_status.message.split(':')[0] in ('accepted', 'rejected'), 'the frame',
          timeout=120.0)
    values = _status_values(node)
    assert values.get('prior_superseded') == 'true', values
    # The guess is the next frame's prior, not the frame's answer.
    assert node._prior is not None and node._prior[0, 3] == 0.7 and node._prior_is_guess


@pytest.mark.parametrize('publish_rejected', [False, True])
def test_a_rejected_frame_reaches_transform_only_when_asked(make_node, map_points,
                                                            publish_rejected):
    node = make_node(**{'ros.publish_rejected_transform': publish_rejected,
                        'acceptance.min_inliers': 10_000_000, 'ros.camera_frame': 'camera'})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    sent = []
    publish = node._publish

    def spy(publisher, msg):
        sent.append((publisher, msg))
        return publish(publisher, msg)

    node._publish = spy
    message, _ = _register_frame(node, xyz_to_pointcloud2(map_points[::2], frame_id='camera'), 1)
    assert message.startswith('rejected'), message
    transforms = [m for p, m in sent if p is node._transform_pub]
    assert len(transforms) == int(publish_rejected)
    assert not [m for p, m in sent if p is node._pose_pub]    # ~/pose: accepted results only
    if publish_rejected:
        assert transforms[0].header.frame_id == 'map' and transforms[0].child_frame_id == 'camera'


def test_a_cloud_stamped_ahead_of_the_node_clock_is_skipped(make_node, map_points):
    # A sender whose clock runs a day ahead: its transform would be stamped in the future.
    node = make_node(**{'ros.max_frame_age': 1.0, 'ros.camera_frame': 'camera'})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    cloud = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    now = node.get_clock().now().to_msg()
    cloud.header.stamp.sec, cloud.header.stamp.nanosec = now.sec + 86_400, now.nanosec
    node._on_cloud(cloud)
    # The count goes up before the status is set: wait for both.
    until(lambda: node._counters['frames_skipped'] >= 1
          and node._last_status.message.startswith('skipped'), 'the refusal')
    message = node._last_status.message
    assert message.startswith('skipped: cloud is stamped 86')
    assert 'ahead of the node clock' in message
    assert node._counters['frames_processed'] == 0


def test_an_all_nan_map_is_refused_with_its_size(make_node):
    node = make_node()
    node._on_map(map_msg(np.full((500, 3), np.nan, np.float32)))
    until(lambda: 'map refused' in node._last_status.message, 'the refusal')
    assert 'no valid point (of 500: 500 not finite)' in node._last_status.message, \
        node._last_status.message
    assert node._last_status.level == DiagnosticStatus.ERROR and node._prepared is None


def test_a_sim_time_clock_that_has_not_started_checks_no_age(make_node, map_points):
    # use_sim_time before the first /clock: the node clock reads 0, and every cloud would be
    # 'ahead' of it.
    node = make_node(**{'use_sim_time': True, 'ros.max_frame_age': 1.0,
                        'ros.camera_frame': 'camera'})
    assert node.get_clock().now().nanoseconds == 0
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    cloud = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    cloud.header.stamp.sec = 1_700_000_000     # a driver on wall time
    node._on_cloud(cloud)
    until(lambda: node._counters['frames_processed'] + node._counters['frames_skipped'] >= 1,
          'the frame', timeout=120.0)
    assert node._counters['frames_processed'] == 1, node._last_status.message
    assert 'input_age_s' not in _status_values(node)


def test_an_applied_change_replaces_only_the_refusal_status(make_node, map_points):
    node = make_node()
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    assert node.set_parameters([Parameter('pyramid.voxel_size', value=5.0)])[0].successful
    until(lambda: 'core parameters not applied' in node._last_status.message, 'the refusal')
    # A later, other ERROR (a map in a frame the node does not take) is what stays.
    wrong = map_msg(map_points + np.float32(0.01), sec=2)
    wrong.header.frame_id = 'elsewhere'
    node._on_map(wrong)
    until(lambda: 'map refused' in node._last_status.message, 'the map refusal')
    registrar = node._registrar
    assert node.set_parameters([Parameter('pyramid.voxel_size', value=0.06)])[0].successful
    until(lambda: node._registrar is not registrar, 'the rebuild')
    assert 'map refused' in node._last_status.message
    assert node._last_status.level == DiagnosticStatus.ERROR


def _room(n: int = 6000, seed: int = 0) -> np.ndarray:
    """Points on the floor and two walls of a 4 x 3 x 2.5 m room (float32)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform([0, 0, 0], [4, 3, 2.5], (n, 3))
    side = rng.integers(0, 3, n)
    p[side == 0, 2] = 0.0
    p[side == 1, 0] = 0.0
    p[side == 2, 1] = 0.0
    return p.astype(np.float32)


def _published(node: RegistrarNode) -> list[DiagnosticArray]:
    """Every /diagnostics array the node publishes from now on."""
    sent: list[DiagnosticArray] = []
    publish = node._publish_status

    def record(status, stamp):
        array = DiagnosticArray(status=[status])
        # A copy: the stamp may be the cloud message's own, which a test reuses.
        array.header.stamp.sec, array.header.stamp.nanosec = stamp.sec, stamp.nanosec
        sent.append(array)
        publish(status, stamp)

    node._publish_status = record
    return sent


def test_a_bad_stamp_skip_is_stamped_with_the_node_clock(make_node):
    from builtin_interfaces.msg import Time as TimeMsg

    node = make_node()
    sent = _published(node)
    cloud = xyz_to_pointcloud2(_room(500), frame_id='camera')
    cloud.header.stamp = TimeMsg(sec=-1, nanosec=0)
    node._on_cloud(cloud)
    status = until(lambda: next((a for a in list(sent)
                                 if a.status[0].message.startswith('skipped')), None),
                   'the skip')
    values = {kv.key: kv.value for kv in status.status[0].values}
    assert values['skip_reason'] == 'bad stamp' and values['cloud_stamp'].startswith('-1')
    assert status.header.stamp.sec > 0     # a time a monitor can read


def _raising_node_with_a_guess(make_node, error: Exception, **params) -> RegistrarNode:
    """A node with a map and an initial guess whose registrar raises ``error`` on every frame."""
    node = make_node(**{'ros.camera_frame': 'camera', **params})
    node._on_map(map_msg(_room()))
    until(lambda: node._prepared is not None, 'the map')
    node._on_initial_guess(guess_msg(0.0))

    def raises(*args, **kwargs):
        raise error

    node._registrar.register = raises
    return node


def _frame_statuses(node: RegistrarNode, count: int) -> list[dict]:
    """The status values of ``count`` frames stamped 1, 2, ... handed to the node in turn."""
    sent = _published(node)
    cloud = xyz_to_pointcloud2(_room(2000, seed=1), frame_id='camera')
    out = []
    for sec in range(1, count + 1):
        cloud.header.stamp.sec = sec
        node._on_cloud(cloud)
        status = until(lambda: next((a.status[0] for a in list(sent)
                                     if a.header.stamp.sec == sec), None), f'frame {sec}')
        out.append({kv.key: kv.value for kv in status.values})
    return out


def test_a_crash_on_every_frame_is_logged_throttled_and_forgets_the_prior(make_node, capfd):
    node = _raising_node_with_a_guess(make_node, ValueError('a defect'),
                                      **{'ros.reset_prior_after_rejects': 2,
                                         'ros.log_throttle': 60.0})
    seen = [(v['skip_reason'], v['prior']) for v in _frame_statuses(node, 3)]
    assert seen == [('internal error', 'true'), ('internal error', 'true'),
                    ('internal error', 'false')], seen
    assert node._counters['errors'] == 3
    err = capfd.readouterr().err
    assert err.count('registration crashed') == 1 and 'ValueError: a defect' in err


def test_a_frame_the_registrar_refuses_leaves_the_prior(make_node):
    """A frame the registrar refuses as input (here: too few points after its voxels) says no
    more of the prior than a cloud under ros.min_points: a guess stays."""
    from cross_pcr_ros.core.errors import InputError

    node = _raising_node_with_a_guess(
        make_node, InputError('source has too few points after voxel downsampling'),
        **{'ros.reset_prior_after_rejects': 1})
    for values in _frame_statuses(node, 2):
        assert (values['skip_reason'], values['prior']) == ('registration error', 'true')
    assert node._prior is not None and node._counters['errors'] == 0


def test_the_heartbeat_says_when_no_status_came_for_too_long(make_node):
    node = make_node(**{'ros.stale_after': 60.0})
    sent = _published(node)
    node._set_status(DiagnosticStatus.OK, 'accepted', {}, None)
    node._on_status_timer()
    fresh = sent[-1].status[0]
    assert (fresh.level, fresh.message) == (DiagnosticStatus.OK, 'accepted')
    assert {kv.key: kv.value for kv in fresh.values}['stale'] == 'false'
    assert node.set_parameters([Parameter('ros.stale_after', value=0.2)])[0].successful
    time.sleep(0.3)
    node._on_status_timer()
    stale = sent[-1].status[0]
    assert stale.level == DiagnosticStatus.WARN
    assert stale.message.startswith('stale: no status for') and '(last: accepted)' in stale.message
    assert {kv.key: kv.value for kv in stale.values}['stale'] == 'true'
    node._set_status(DiagnosticStatus.ERROR, 'skipped: internal error', {}, None)
    time.sleep(0.3)
    node._on_status_timer()
    assert sent[-1].status[0].level == DiagnosticStatus.ERROR   # never lowered


def test_a_refused_map_is_prepared_again_when_the_parameters_change(make_node, map_points):
    """A map refused for the voxel ('a smaller pyramid.voxel_size may help') used to be
    dropped: following that advice left the node without a map until it restarted, since a
    latched map is not sent again."""
    node = make_node(**{'pyramid.voxel_size': 4.0})
    node._on_map(map_msg(map_points))
    until(lambda: 'map refused' in node._last_status.message, 'the refusal')
    assert 'a change of the core parameters that prepares it otherwise tries it again' in \
        node._last_status.message
    drain(node, map_points)
    node._on_cloud(xyz_to_pointcloud2(map_points[::2], frame_id='camera'))
    until(lambda: 'the last one was refused' in node._last_status.message, 'the skip')
    assert node.set_parameters([Parameter('pyramid.voxel_size', value=0.1)])[0].successful
    until(lambda: node._last_status.message == 'map ready, waiting for clouds',
          'the map prepared again')
    assert node._prepared is not None
    assert node._map_refusal is None and node._refused_map is None
    # A newer map refused while an older one stands is the one tried again, not the old one.
    small = map_msg(map_points * np.float32(0.01), sec=2)      # 3 cm across
    node._on_map(small)
    until(lambda: node._refused_map is not None, 'the small map refused')
    assert node._map_points.shape == map_points.shape          # the old map stands
    assert node.set_parameters([Parameter('pyramid.voxel_size', value=0.002)])[0].successful
    until(lambda: node._map_points.max() < 0.1, 'the small map prepared')
    assert node._refused_map is None and node._map_refusal is None
    # A map wrong in itself (another frame than ros.map_frame) is not kept for a retry.
    other = make_node(**{'ros.map_frame': 'map'})
    wrong = map_msg(map_points)
    wrong.header.frame_id = 'elsewhere'
    other._on_map(wrong)
    until(lambda: 'map refused' in other._last_status.message, 'the refusal')
    assert other._refused_map is None
    assert 'tries it again' not in other._last_status.message


def test_a_refused_map_is_superseded_by_the_map_sent_again(make_node, map_points):
    """A refused map stayed marked for a retry when the standing map was sent again (a map
    server on a timer), so a later voxel change swapped in the refused map though the server
    published the other; and any core change, one that prepares as before too, prepared it
    again (seconds for a large map)."""
    node = make_node()
    standing = map_msg(map_points)
    node._on_map(standing)
    until(lambda: node._prepared is not None, 'the map')
    small = map_msg(map_points * np.float32(0.01), sec=2)            # 3 cm across: refused
    node._on_map(small)
    until(lambda: node._refused_map is not None, 'the small map refused')
    # The refused map sent again (a map server on a timer) is refused as it was, not decoded
    # and prepared once more.
    prepared = []
    prepare = node._registrar.prepare
    node._registrar.prepare = lambda *a, **k: prepared.append(1) or prepare(*a, **k)
    received = node._counters['maps_received']
    node._on_map(small)
    until(lambda: node._counters['maps_received'] > received and node._map_job is None,
          'the map job taken')
    drain(node, map_points)
    assert not prepared and node._refused_map is not None and node._map_refusal is not None
    del node._registrar.prepare
    refused = node._refused_map
    # A change that prepares as before: the refused map is not prepared again (a retry
    # refuses it anew, with the new registrar).
    assert node.set_parameters([Parameter('acceptance.min_fitness', value=0.2)])[0].successful
    until(lambda: node._registrar.config.acceptance.min_fitness == 0.2, 'the change')
    drain(node, map_points)
    assert node._refused_map is refused
    # The standing map sent again: the refused one is no longer the map being published.
    node._on_map(standing)
    until(lambda: node._refused_map is None, 'the refusal superseded')
    assert node.set_parameters([Parameter('pyramid.voxel_size', value=0.002)])[0].successful
    until(lambda: abs(node._registrar.config.pyramid.voxel_size - 0.002) < 1e-12, 'the voxel')
    drain(node, map_points)
    assert node._map_points.shape == map_points.shape                # not the small map
    assert node._map_refusal is None


def test_a_guess_before_the_first_map_is_checked_against_its_frame(make_node, map_points):
    """With an empty ros.map_frame the node learns the map's frame from the map: a guess in
    another frame sent before it used to stand, and be used against that map."""
    node = make_node(**{'ros.map_frame': ''})
    node._on_initial_guess(guess_msg(50.0))          # in 'map'
    odom = map_msg(map_points)
    odom.header.frame_id = 'odom'
    node._on_map(odom)
    drain(node, map_points)                           # the map job is done
    assert node._prepared is not None and node._prior is None
    same = make_node(**{'ros.map_frame': ''})
    same._on_initial_guess(guess_msg(1.0))
    same._on_map(map_msg(map_points))                 # in 'map' too: the guess stands
    drain(same, map_points)
    assert same._prepared is not None and same._prior is not None and same._prior[0, 3] == 1.0
    # Calibrating, the guess stood for the extrinsic's start too: that goes back to the
    # parameter's.
    rig = make_node(**{'ros.mode': 'calibrate', 'ros.map_frame': '',
                       'ros.calibration_guess': '0.1,0,0,0,0,0,1'})
    rig._on_initial_guess(guess_msg(50.0))
    assert rig._calibration_init[0, 3] == 50.0
    scan = map_msg(map_points)
    scan.header.frame_id = 'lidar'
    rig._on_map(scan)
    drain(rig, map_points)
    assert rig._prior is None and rig._calibration_init[0, 3] == 0.1
    # A reset between the guess and the map clears the prior, not the extrinsic's start: the
    # map's frame still rules the guess out as that start.
    reset = make_node(**{'ros.mode': 'calibrate', 'ros.map_frame': '',
                         'ros.calibration_guess': '0.1,0,0,0,0,0,1'})
    reset._on_initial_guess(guess_msg(50.0))
    reset._on_reset(Trigger.Request(), Trigger.Response())
    assert reset._prior is None and not reset._prior_is_guess
    reset._on_map(scan)
    drain(reset, map_points)
    assert reset._calibration_init[0, 3] == 0.1


@pytest.mark.parametrize('where', ['folder', 'unknown user'])
def test_a_calibration_file_not_written_is_a_warning(make_node, tmp_path, where):
    """It was reported at OK: a monitor watching levels never saw that the file the node
    promises to rewrite was not written. A path of an unknown user's home ('~nobody/x')
    raised outside the write's error handling: an internal error on every recording, the
    frame's status never sent."""
    from cross_pcr_ros.data.synthetic import voxel_downsample

    folder = tmp_path / 'a_folder'
    folder.mkdir()
    path = str(folder) if where == 'folder' else '~no_such_user_of_this_machine/extrinsic.yaml'
    node, rec = rig_node(make_node, **{'ros.calibration_file': path})
    node._on_record(Trigger.Request(), Trigger.Response())
    camera = xyz_to_pointcloud2(voxel_downsample(rec.source, 0.02), frame_id='camera')
    camera.header.stamp.sec = 10
    node._on_cloud(camera)
    until(lambda: node._last_status.message.split(':')[0].split(';')[0] in ('accepted',
                                                                             'rejected'),
          'the recording', timeout=120.0)
    status = node._last_status
    assert status.message.startswith('accepted; calibration not written'), status.message
    assert status.level == DiagnosticStatus.WARN


def test_reset_heartbeat_and_worker_errors_stay_answered(make_node, map_points, monkeypatch):
    """A ~/reset waiting for an extrinsic write that hangs answers busy after a bounded wait
    (it blocked a thread of the executor for good); the heartbeat has its own callback group
    (it shared the reset's, so it stopped too); an unexpected error in the worker is an ERROR
    status (the heartbeat went on repeating the last status, OK perhaps); a refused map while
    an older one stands is said on every later status, not on one."""
    import cross_pcr_ros.ros.node as node_module

    node = make_node()
    assert node._status_timer.callback_group is not node._service_group
    monkeypatch.setattr(node_module, 'RESET_WAIT_S', 0.2)
    with node._extrinsic_lock:   # as while the worker writes ros.calibration_file
        busy = node._on_reset(Trigger.Request(), Trigger.Response())
    assert not busy.success and busy.message.startswith('busy')
    node._prior = np.eye(4)
    done = node._on_reset(Trigger.Request(), Trigger.Response())
    assert done.success and node._prior is None

    def broken():
        raise ValueError('a defect')

    node._guarded(broken)
    status = node._last_status
    assert status.level == DiagnosticStatus.ERROR
    assert status.message == 'internal error in broken: ValueError: a defect'

    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    node._on_map(map_msg(map_points * np.float32(0.01), sec=2))    # 3 cm across: refused
    until(lambda: node._map_refusal is not None, 'the small map refused')
    later = node._status(DiagnosticStatus.OK, 'accepted', {})
    values = {kv.key: kv.value for kv in later.values}
    assert later.level == DiagnosticStatus.WARN and 'map_refused' in values
    assert 'older map' in later.message


def test_a_frame_keeps_the_settings_it_started_with(make_node, map_points):
    """A parameter change that lands while a frame is registered takes effect from the next
    frame: the frame's outputs are made with the settings it started with (each helper read
    the node's settings again, so one frame could mix two sets)."""
    import dataclasses

    node = make_node()
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    started, seen = node._settings, {}
    register, debug = node._register, node._publish_debug

    def register_then_change(frame, values, s=None):
        out = register(frame, values, s)
        node._settings = dataclasses.replace(started, max_marker_lines=7)   # mid-frame
        return out

    def record_debug(*args, **kwargs):
        seen['s'] = kwargs.get('s')
        return debug(*args, **kwargs)

    node._register, node._publish_debug = register_then_change, record_debug
    frame = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    frame.header.stamp.sec = 3
    node._on_cloud(frame)
    until(lambda: 's' in seen, 'the frame', timeout=120.0)
    assert seen['s'] is started and node._settings.max_marker_lines == 7


def test_a_cloud_stamped_zero_is_registered_with_a_warning(make_node, map_points):
    """Its results go out stamped 0, which a tf2 listener does not take as the frame's time:
    the node says so (throttled) instead of publishing them silently."""
    node = make_node()
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    warnings = []
    logger = node.get_logger()
    node.get_logger = lambda: type('L', (), {'warning': lambda self, text: warnings.append(text),
                                             '__getattr__': lambda self, n: getattr(logger, n)})()
    sent = spy_published(node)
    node._on_cloud(xyz_to_pointcloud2(map_points[::2], frame_id='camera'))   # stamp 0
    assert frame_status(node, sent, 0)['accepted'] == 'true'
    assert any('cloud stamped 0 (unset)' in text for text in warnings), warnings
    # Its transform goes out stamped 0, but not on /tf: tf2 would keep every such transform.
    assert [m.header.stamp.sec for pub, m in sent if pub is node._transform_pub] == [0]
    assert not [m for pub, m in sent if pub is node._tf_pub]
    assert any('not broadcast on /tf: the cloud is stamped 0' in text for text in warnings)
    stamped = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    stamped.header.stamp.sec = 5
    warnings.clear()
    node._on_cloud(stamped)
    assert frame_status(node, sent, 5)['accepted'] == 'true'
    assert not any('stamped 0' in text for text in warnings), warnings
    if node._tf_pub is not None:
        assert [t.header.stamp.sec for pub, m in sent if pub is node._tf_pub
                for t in m.transforms] == [5]


def test_base_pose_is_the_camera_pose_through_the_mount(make_node, map_points):
    """ros.camera_in_base: each accepted result also goes out on ~/base_pose as the base's pose,
    T_map_camera T_base_camera^-1, with the covariance carried over; without it, nothing."""
    from scipy.spatial.transform import Rotation

    from cross_pcr_ros.ros.covariance import carried_covariance

    mount = np.eye(4)
    mount[:3, :3] = Rotation.from_euler('xyz', [-90, 0, -90], degrees=True).as_matrix()
    mount[:3, 3] = [0.3, -0.05, 1.2]
    q = Rotation.from_matrix(mount[:3, :3]).as_quat()
    text = ','.join(f'{v:.12g}' for v in [*mount[:3, 3], *q])
    node = make_node(**{'ros.camera_in_base': text})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    sent = spy_published(node)
    frame = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    frame.header.stamp.sec = 7
    node._on_cloud(frame)
    assert frame_status(node, sent, 7)['accepted'] == 'true'

    def pose_of(msg):
        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix()
        T[:3, 3] = [p.x, p.y, p.z]
        return T, np.asarray(msg.pose.covariance).reshape(6, 6)

    [camera] = [m for pub, m in sent if pub is node._pose_pub]
    [base] = [m for pub, m in sent if pub is node._base_pose_pub]
    assert (base.header.frame_id, base.header.stamp.sec) == ('map', 7)
    T_cam, cov_cam = pose_of(camera)
    T_base, cov_base = pose_of(base)
    np.testing.assert_allclose(T_base, T_cam @ np.linalg.inv(mount), atol=1e-9)
    lever = T_cam[:3, :3] @ np.linalg.inv(mount)[:3, 3]
    np.testing.assert_allclose(cov_base, carried_covariance(cov_cam, lever), atol=1e-15)

    assert node.set_parameters([Parameter('ros.camera_in_base', value='')])[0].successful
    again = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    again.header.stamp.sec = 8
    node._on_cloud(again)
    assert frame_status(node, sent, 8)['accepted'] == 'true'
    assert [m.header.stamp.sec for pub, m in sent if pub is node._base_pose_pub] == [7]
    assert [m.header.stamp.sec for pub, m in sent if pub is node._pose_pub] == [7, 8]
    refused = node.set_parameters([Parameter('ros.camera_in_base', value='1,2,3')])[0]
    assert not refused.successful and 'ros.camera_in_base' in refused.reason


def test_a_guess_beyond_any_frame_on_earth_is_ignored_and_frames_go_on(make_node, map_points,
                                                                      capfd):
    """A guess 1e300 m out used to become the prior, which the core then refused on every
    frame (a skip with no prior epoch, so never reset): every frame was skipped."""
    node = make_node(**{'ros.camera_frame': 'camera'})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    node._on_initial_guess(guess_msg(1e300))
    assert node._prior is None
    assert 'initial guess ignored' in capfd.readouterr().err
    message, _ = _register_frame(node, xyz_to_pointcloud2(map_points[::2], frame_id='camera'), 1)
    assert message.split(':')[0] in ('accepted', 'rejected'), message


def test_a_status_leaves_out_a_value_that_is_not_finite(make_node, map_points):
    """A rejected frame without inliers has no RMSE: its status said 'nan', which a monitor
    reading the values as numbers takes as a number."""
    node = make_node(**{'ros.camera_frame': 'camera'})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    node._set_status(DiagnosticStatus.WARN, 'rejected: low_fitness',
                     {'inlier_rmse': float('nan'), 'fitness': 0.0, 'x': np.float32('inf')}, None)
    values = _status_values(node)
    assert 'inlier_rmse' not in values and 'x' not in values and values['fitness'] == '0'
    node._on_status_timer()   # the heartbeat repeats it the same way
    assert all(v not in ('nan', 'inf', '-inf') for v in _status_values(node).values())


def test_a_cloud_stamped_zero_is_registered_when_frame_ages_are_checked(make_node, map_points):
    """README: a cloud stamped 0 is registered, with a warning. With ros.max_frame_age set it
    was skipped as decades old."""
    node = make_node(**{'ros.camera_frame': 'camera', 'ros.max_frame_age': 0.5})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    cloud = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    node._on_cloud(cloud)   # stamped 0
    # The count goes up before the frame's status is set: both waited for.
    until(lambda: node._counters['frames_processed'] >= 1 and node._last_status is not None
          and node._last_status.message.split(':')[0] in ('accepted', 'rejected'),
          'the frame', timeout=120.0)
    assert node._counters['frames_skipped'] == 0
    assert 'input_age_s' not in _status_values(node)


def _refusal_said(node: RegistrarNode) -> bool:
    """Whether the map refusal last noted is in the status (set after its log line)."""
    refusal = node._map_refusal
    return refusal is not None and node._last_status.message.startswith(f'map refused: {refusal}')


def test_a_map_refused_again_and_again_is_logged_throttled(make_node, map_points, capfd):
    """A map server on a timer re-sends a map the node refuses: one ERROR line per
    ros.log_throttle, not one per copy; the status still says it every time."""
    node = make_node(**{'ros.map_frame': 'map', 'ros.log_throttle': 60.0})
    for sec in (1, 2, 3):
        msg = map_msg(map_points, sec=sec)
        msg.header.frame_id = 'odom'
        node._map_refusal = None
        node._on_map(msg)
        until(lambda: _refusal_said(node), f'the refusal of map {sec}')
    assert capfd.readouterr().err.count('map refused') == 1
    # The same reason with other counts (each scan of a calibration is a map of its own): one
    # line too.
    for sec, count in ((4, 5), (5, 6), (6, 7)):
        node._map_refusal = None
        node._on_map(map_msg(map_points[:count], sec=sec))
        until(lambda: _refusal_said(node), f'the refusal of map {sec}')
    err = capfd.readouterr().err
    assert err.count('map refused') == 1 and '5 ' in err


def test_the_map_crop_is_centred_where_the_frame_lands_not_on_the_camera(make_node):
    """A depth camera's points lie ahead of it: the crop was centred on the camera, spending
    half its sphere behind it, and a crop reused a little further on missed the far part of
    the frame. It is centred on the prior applied to the frame's median point."""
    rng = np.random.default_rng(4)
    world = rng.uniform([-20.0, -20.0, 0.0], [20.0, 20.0, 3.0], size=(200_000, 3))
    node = make_node(**{'ros.map_crop_radius': 2.0})
    node._on_map(map_msg(world.astype(np.float32)))
    until(lambda: node._prepared is not None, 'the map')
    # The camera at (5, 0, 1) looking along the map's +x (its optical z), the frame 3 m ahead.
    prior = np.eye(4)
    prior[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    prior[:3, 3] = [5.0, 0.0, 1.0]
    frame = rng.uniform([-1.0, -1.0, 2.0], [1.0, 1.0, 4.0], size=(5000, 3)).astype(np.float32)
    values = {}
    crop = node._map_crop(prior, 2.0, values, frame)
    np.testing.assert_allclose(values['map_crop_centre'], [8.0, 0.0, 1.0], atol=0.1)
    points = crop.levels[0].astype(np.float64) + crop.origin
    assert np.linalg.norm(points.mean(axis=0)[:2] - [8.0, 0.0]) < 0.3
    # Where the frame lands, the crop holds the map (the camera's own spot is 3 m away).
    landed = frame @ prior[:3, :3].T + prior[:3, 3]
    assert np.linalg.norm(points - landed.mean(axis=0), axis=1).min() < 0.1
    # Without points (or none finite), the camera's position, as before.
    node._local_map = None
    values = {}
    node._map_crop(prior, 2.0, values, np.full((3, 3), np.nan, np.float32))
    np.testing.assert_allclose(values['map_crop_centre'], [5.0, 0.0, 1.0])


def test_a_result_with_alternatives_publishes_them_after_the_answer(make_node, map_points):
    """~/candidates: the answer first, then its alternatives best first, in the map frame at
    the cloud's stamp; one that is not finite is left out; a frame without alternatives sends
    the answer alone (no set of an earlier frame left standing)."""
    import dataclasses

    node = make_node(**{'ros.camera_frame': 'camera'})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    registrar = node._registrar
    register = registrar.register
    turned = np.diag([-1.0, -1.0, 1.0, 1.0])
    turned[:3, 3] = [1.0, 2.0, 3.0]
    broken = np.full((4, 4), np.nan)
    extra = {'alternatives': np.stack([turned, broken]),
             'alternative_scores': np.array([0.9, 0.5])}

    def with_alternatives(*args, **kwargs):
        return dataclasses.replace(register(*args, **kwargs), **extra)

    registrar.register = with_alternatives
    sent = spy_published(node)
    cloud = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    cloud.header.stamp.sec = 5
    node._on_cloud(cloud)
    values = frame_status(node, sent, 5)
    assert values['num_alternatives'] == '2', values
    arrays = [m for p, m in sent if p is node._candidates_pub]
    assert len(arrays) == 1
    msg = arrays[0]
    assert msg.header.frame_id == 'map' and msg.header.stamp.sec == 5
    assert len(msg.poses) == 2
    transform = next(m for p, m in sent if p is node._transform_pub)
    first, second = msg.poses
    assert first.position.x == pytest.approx(transform.transform.translation.x)
    assert first.orientation.w == pytest.approx(transform.transform.rotation.w)
    assert (second.position.x, second.position.y, second.position.z) == (1.0, 2.0, 3.0)
    assert abs(second.orientation.z) == pytest.approx(1.0)   # 180 deg about z
    # Without alternatives the answer alone.
    extra = {}
    cloud.header.stamp.sec = 6
    node._on_cloud(cloud)
    values = frame_status(node, sent, 6)
    assert values['num_alternatives'] == '0'
    arrays = [m for p, m in sent if p is node._candidates_pub]
    assert len(arrays) == 2 and len(arrays[1].poses) == 1 and arrays[1].header.stamp.sec == 6


def test_the_heartbeat_beats_under_sim_time_before_any_clock(make_node):
    """With use_sim_time and no /clock (a bag not started) the node clock stands still; the
    heartbeat runs on the steady clock, so monitors still hear from the node."""
    from rclpy.executors import SingleThreadedExecutor

    node = make_node(**{'use_sim_time': True, 'ros.status_period': 0.1})
    sent = _published(node)
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + 5.0
        while len(sent) < 3 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.remove_node(node)
        executor.shutdown()
    assert len(sent) >= 3, len(sent)
    assert node.get_clock().now().nanoseconds == 0   # sim time, no /clock yet


def test_a_map_index_that_fails_otherwise_falls_back_and_is_not_retried(make_node, map_points,
                                                                        monkeypatch):
    """Not only the index's own refusals: an error building it (out of memory on a small
    computer) leaves the frame on the whole map, and is remembered for that map."""
    import cross_pcr_ros.ros.node as node_module

    node = make_node(**{'ros.map_crop_radius': 5.0})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    tries = []

    def broken(*args, **kwargs):
        tries.append(1)
        raise MemoryError('no room for the index')

    monkeypatch.setattr(node_module, 'MapIndex', broken)
    values = {}
    assert node._map_crop(np.eye(4), 5.0, values) is node._prepared
    assert 'MemoryError' in values['map_crop'] and 'the whole map' in values['map_crop']
    again = {}
    assert node._map_crop(np.eye(4), 5.0, again) is node._prepared
    assert tries == [1] and 'MemoryError' in again['map_crop']


def test_an_error_before_the_registration_counts_against_the_prior(make_node, map_points,
                                                                   monkeypatch):
    """An unexpected error while the prior is made (here the motion model's) is booked as a
    registration's would be: after ros.reset_prior_after_rejects of them the prior goes."""
    import cross_pcr_ros.ros.node as node_module

    node = make_node(**{'ros.reset_prior_after_rejects': 2, 'ros.camera_frame': 'camera',
                        'ros.motion_model': 'constant_velocity'})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')

    def broken(*args, **kwargs):
        raise RuntimeError('motion model broke')

    monkeypatch.setattr(node_module, 'constant_velocity_prior', broken)
    with node._cond:
        node._prior, node._prior_is_guess = np.eye(4), False
    cloud = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    for sec in (1, 2):
        cloud.header.stamp.sec = sec
        node._on_cloud(cloud)
        until(lambda: node._counters['errors'] >= sec, f'the error of frame {sec}')
    until(lambda: node._prior is None, 'the prior to be forgotten')


def test_a_map_whose_preparation_fails_otherwise_is_refused_with_the_error(make_node,
                                                                          map_points):
    """An error preparing the map that is not the registrar's own refusal (out of memory)
    still leaves a refusal the frames name, not 'no map yet'."""
    node = make_node(**{'ros.camera_frame': 'camera'})

    def broken(*args, **kwargs):
        raise MemoryError('no room for the map')

    prepare = node._registrar.prepare
    node._registrar.prepare = broken
    node._on_map(map_msg(map_points))
    until(lambda: 'map refused' in node._last_status.message, 'the refusal')
    assert 'internal error: MemoryError' in node._last_status.message
    assert 'tries it again' not in node._last_status.message   # no parameter will help
    assert node._map_refusal is not None and 'MemoryError' in node._map_refusal
    assert node._counters['errors'] == 1
    message = _skip_frame(node, xyz_to_pointcloud2(map_points[::2], frame_id='camera'), 1)
    assert 'no map yet' not in message and 'MemoryError' in message, message
    # The same map sent again (a map server on a timer) is tried again, not refused unseen.
    node._registrar.prepare = prepare
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map prepared on its second coming')


def test_a_cloud_stamped_well_before_the_last_accepted_one_forgets_the_prior(make_node,
                                                                           map_points):
    """A bag that loops: its first clouds come after its last ones, and the end pose is no
    prior for them. A cloud a little out of order keeps it."""
    node = make_node(**{'ros.camera_frame': 'camera'})
    node._on_map(map_msg(map_points))
    until(lambda: node._prepared is not None, 'the map')
    sent = spy_published(node)
    cloud = xyz_to_pointcloud2(map_points[::2], frame_id='camera')
    cloud.header.stamp.sec = 100
    node._on_cloud(cloud)
    assert frame_status(node, sent, 100)['accepted'] == 'true'
    cloud.header.stamp.sec = 99         # BACKWARD_JUMP_S (1 s) back: kept
    node._on_cloud(cloud)
    kept = frame_status(node, sent, 99)
    assert kept['prior'] == 'true' and 'time_jump_s' not in kept, kept
    cloud.header.stamp.sec = 10
    node._on_cloud(cloud)
    values = frame_status(node, sent, 10)
    # (From the frame stamped 99, accepted too.)
    assert values['prior'] == 'false' and float(values['time_jump_s']) == -89.0, values
    # Without ros.use_previous_as_prior no last pose is a prior: nothing to forget or say.
    assert node.set_parameters([Parameter('ros.use_previous_as_prior', value=False)])[
        0].successful
    cloud.header.stamp.sec = 2
    node._on_cloud(cloud)
    assert 'time_jump_s' not in frame_status(node, sent, 2)
