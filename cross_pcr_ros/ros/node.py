"""The ``registrar`` node: registers camera clouds against a prepared map.

Inputs
    ``map`` (sensor_msgs/PointCloud2, reliable + transient-local by default, see
    ``ros.map_durability`` / ``ros.map_reliability``), unless ``ros.map_file`` names a file.
    ``cloud`` (sensor_msgs/PointCloud2, best-effort sensor-data QoS; the latest frame only with
    the default ``ros.cloud_queue_size`` of 1, a longer queue is first in, first out).
    ``~/initial_guess`` (geometry_msgs/PoseWithCovarianceStamped): camera pose in the map frame
    used as the next prior.

Priors (``ros.mode: localize``)
    A frame is registered from a prior: an ``~/initial_guess`` until a frame is accepted (with
    ``prior.mode: track``, the node's default, such a frame goes through the chain as under
    ``restrict``, ``ros.confirm_initial_guess``), then the node's own answers: the last
    accepted pose, or with ``ros.motion_model: constant_velocity`` the motion of the last two
    continued to the frame's stamp
    (:func:`cross_pcr_ros.core.geometry.constant_velocity_prior`). Without a prior (the first
    frame, after ``~/reset``, after ``ros.reset_prior_after_rejects`` rejections in a row) the
    frame is registered globally.

Outputs (stamped with the input cloud's stamp; frame ``ros.map_frame``)
    ``~/transform`` (geometry_msgs/TransformStamped): ``T_map_camera``, i.e.
    ``p_map = T * p_camera``; ``header.frame_id`` is the map frame, ``child_frame_id`` the camera
    frame. Published for accepted results (and rejected ones with
    ``ros.publish_rejected_transform``).
    ``~/pose`` (geometry_msgs/PoseWithCovarianceStamped): the same pose, accepted results only,
    with the covariance of :mod:`cross_pcr_ros.ros.covariance`.
    ``~/base_pose`` (geometry_msgs/PoseWithCovarianceStamped, with ``ros.camera_in_base``): the
    robot base's pose ``T_map_base = T_map_camera T_base_camera^-1``, its covariance carried
    over from the camera's (:func:`~cross_pcr_ros.ros.covariance.carried_covariance`).
    ``/tf`` (tf2_msgs/TFMessage, with ``ros.publish_tf``): the same transform, accepted results
    only, as ``map frame -> ros.tf_child_frame`` (default: the camera frame followed by
    ``_registered``, so it never gives the camera frame a second parent).
    ``~/correspondences`` (PointCloud2 x, y, z, rgb): both ends of every final correspondence in
    the map frame, inliers green, outliers red. ``~/correspondence_markers``
    (visualization_msgs/MarkerArray, one LINE_LIST). ``~/aligned_cloud`` (PointCloud2): the input
    cloud moved into the map frame. These three are computed only while subscribed, for every
    registered cloud (rejected ones too, to show why).
    ``~/candidates`` (geometry_msgs/PoseArray, localizing): for every registered cloud, the
    answer (accepted or not) and then ``RegistrationResult.alternatives``, best first.
    ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, one status named ``registrar:
    registration``): per attempt, stamped like the cloud: accepted, or the reject / skip reason,
    fitness, RMSE, hypothesis score, per-stage timings, queue latency and counters (received,
    dropped, processed, accepted, rejected, skipped, errors). The last one is repeated every
    ``ros.status_period`` (timed on the steady clock, stamped with the node clock) with
    ``seconds_since_status`` and the counters of
    that moment, whether clouds come or not: a steady heartbeat for diagnostic aggregators and
    monitors (the statuses of the clouds themselves are stamped like the clouds).

QoS: ``~/transform``, ``~/pose`` and ``~/base_pose`` are reliable + transient-local (depth 1,
a late subscriber gets the last pose); ``/tf`` is reliable + volatile (depth 100, as tf2's
broadcasters); the debug outputs are reliable + volatile (depth 1).

Services
    ``~/reset`` (std_srvs/Trigger): forget the prior (next frame is a global relocalisation);
    with ``ros.mode: calibrate``, forget the recordings and the extrinsic.
    ``~/record`` (std_srvs/Trigger, ``ros.mode: calibrate`` only): the next cloud paired with a
    scan becomes a recording of the calibration.

Calibration (``ros.mode: calibrate``)
    The map topic carries the scans of the LiDAR, the cloud topic the frames of a camera fixed
    to it. Every cloud is registered against the scan stamped with it (within
    ``ros.calibration_stamp_tolerance``), near the extrinsic so far or the designed one
    (``ros.calibration_guess`` or ``~/initial_guess``). After each recording the node
    averages the accepted ones and fits the extrinsic to all recordings at once
    (:class:`cross_pcr_ros.core.extrinsics.Calibrator`), publishes it on ``/tf_static`` (map
    frame -> ``ros.tf_child_frame``) and writes ``ros.calibration_file``.

Callbacks only store messages; a worker thread prepares maps and registers clouds, so the
executor never stalls. Bad input is logged (throttled per reason) and skipped; nothing published
ever holds a NaN.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace
import hashlib
import logging
import math
import os
from pathlib import Path
import re
import sys
import threading
import time
import traceback
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseArray, PoseWithCovarianceStamped, TransformStamped
import numpy as np
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.logging import LoggingSeverity
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSPolicyKind, QoSProfile,
                       ReliabilityPolicy)
from rclpy.time import Time
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import ColorRGBA
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

try:  # a ROS install has it; a PyPI venv gets it from .ci/build-tf2-msgs
    from tf2_msgs.msg import TFMessage
except ImportError:  # pragma: no cover - depends on the install
    TFMessage = None

from ..core import crop_centre, CrossPCRError, LocalMap, MapIndex, parallel, Registrar
from ..core.errors import ConfigError, InputError
from ..core.extrinsics import (calibration_config, Calibrator, extrinsic_yaml, MIN_SAMPLES,
                               prior_keys_set)
from ..core.geometry import constant_velocity_prior, invert, MAX_REACH
from ..data.io import write_text_whole
from .covariance import carried_covariance, surface_covariance
from .params import (calibration_guess, camera_height, camera_mount, core_config,
                     declare_parameters,
                     gravity_vector, node_settings, NodeSettings, parameter_specs,
                     parameter_values, pose_matrix)
from .pointcloud2 import (PointCloud2Error, pointcloud2_to_xyz, pointcloud2_to_xyz_rgb,
                          xyz_to_pointcloud2)

__all__ = ['RegistrarNode', 'RosLogHandler', 'main']

#: Python logger whose records (the library's) are forwarded to the node's ROS logger.
PACKAGE_LOGGER = 'cross_pcr_ros'

#: Core parameters whose change rebuilds the registrar (and re-prepares the map).
_CORE_KEYS = frozenset(spec.name for spec in parameter_specs() if spec.core and not spec.read_only)

#: A whole map whose dense points lie further apart than this many voxels (median) is thinned
#: too much to hold a camera frame (measured: 1.4 voxels in a 300k-point building of rooms still
#: registers a frame from a guess, 2.5 in a 1M-point one does not); the node then suggests
#: ros.map_crop_radius.
THINNED_MAP_VOXELS = 2.0
#: Calibrating, the clouds kept waiting for the scan stamped nearest them: half a second of a
#: 30 Hz camera, longer than a LiDAR scan takes to prepare.
CALIBRATION_FRAME_RING = 16
#: The longest a ~/reset waits for an extrinsic being written [s] before it answers busy.
RESET_WAIT_S = 5.0
#: The longest the node's destruction waits for the worker's job to end [s]: under the 5 s
#: after which ros2 launch escalates a Ctrl-C to SIGTERM.
WORKER_JOIN_S = 3.0
#: A cloud stamped more than this [s] before the last accepted one means time went back (a bag
#: that loops): the prior from that last pose is forgotten.
BACKWARD_JUMP_S = 1.0

_GREEN = np.array([0, 255, 0], dtype=np.uint8)
_RED = np.array([255, 0, 0], dtype=np.uint8)


def _dense_spacing(prepared) -> float:
    """Median distance [m] from each dense point of a prepared cloud to its nearest other."""
    if len(prepared.dense) < 2:
        return 0.0
    dist, _ = prepared.dense_tree.query(prepared.dense, k=2)
    return float(np.median(dist[:, 1]))


class RosLogHandler(logging.Handler):
    """Forward Python ``logging`` records to an rclpy logger (at the matching severity)."""

    def __init__(self, ros_logger: Any) -> None:
        super().__init__()
        self._ros_logger = ros_logger

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = f'[{record.name}] {self.format(record)}'
            if record.levelno >= logging.ERROR:
                self._ros_logger.error(text)
            elif record.levelno >= logging.WARNING:
                self._ros_logger.warning(text)
            elif record.levelno >= logging.INFO:
                self._ros_logger.info(text)
            else:
                self._ros_logger.debug(text)
        except Exception:  # a log call must never break the caller
            self.handleError(record)


class _Throttle:
    """Per-key log throttle: the first occurrence always passes, then one per period."""

    def __init__(self) -> None:
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def check(self, key: str, period: float) -> int | None:
        """Return the number of suppressed repeats when ``key`` may be logged, else ``None``."""
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return None
        self._last[key] = now
        return self._suppressed.pop(key, 0)


@dataclass
class _Frame:
    msg: PointCloud2
    received: float  # time.monotonic() at arrival


@dataclass(frozen=True)
class _RefusedMap:
    """A map the registrar could not prepare: its job (kind, payload, prior epoch), the
    preparation settings that refused it and its ``_cloud_key`` (None for a file or a scan)."""

    kind: str
    payload: Any
    epoch: int
    preparation: dict
    key: tuple | None


class _Rejected(Exception):
    """A frame is skipped: ``kind`` is the status's ``skip_reason`` and, unless ``throttle``
    names another, the throttling key; ``reason`` the full text."""

    def __init__(self, kind: str, reason: str, level: bytes = DiagnosticStatus.WARN, *,
                 epoch: tuple[int, int] | None = None, throttle: str | None = None) -> None:
        super().__init__(reason)
        self.kind, self.reason, self.level = kind, reason, level
        self.throttle = kind if throttle is None else throttle
        #: The prior's (epoch, resets) when the registration itself failed with it; None
        #: when the frame was refused before (it says nothing of the prior).
        self.epoch = epoch


def _qos(reliability: str, durability: str, depth: int) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=(ReliabilityPolicy.BEST_EFFORT if reliability == 'best_effort'
                     else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if durability == 'transient_local'
                    else DurabilityPolicy.VOLATILE))


def _apply_threads(settings: NodeSettings) -> None:
    """Size the core's block pool from ``ros.threads`` (0: the core's own default)."""
    parallel.set_max_threads(settings.threads or None)


def _seconds(stamp) -> float:
    """A builtin_interfaces/Time as seconds."""
    return stamp.sec + 1e-9 * stamp.nanosec


def _stamp_ns(stamp) -> int | None:
    """A ``builtin_interfaces/Time`` in nanoseconds, a plain int; None for one that rclpy's
    ``Time`` refuses (negative seconds, nanoseconds of 1e9 or more)."""
    sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    if sec < 0 or not 0 <= nanosec < 1_000_000_000:
        return None
    return sec * 1_000_000_000 + nanosec


def _stamp_text(stamp) -> str:
    return f'{int(stamp.sec)} s {int(stamp.nanosec)} ns'


def _strip_frame(frame_id: str) -> str:
    return frame_id.lstrip('/')


class RegistrarNode(Node):
    """ROS 2 node ``registrar`` wrapping :class:`cross_pcr_ros.core.Registrar`.

    :param kwargs: forwarded to :class:`rclpy.node.Node` (``context``, ``parameter_overrides``,
        ``cli_args``, ...).
    :raises rclpy.exceptions.InvalidParameterValueException: a parameter value is invalid.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('registrar', **kwargs)
        declare_parameters(self)
        # rclpy keeps overrides of names it never declares: a typo in a parameter file would
        # otherwise go unnoticed.
        for name in sorted(getattr(self, '_parameter_overrides', {})):
            if not self.has_parameter(name):
                self.get_logger().warning(f'parameter {name!r} is not a parameter of this node '
                                          '(a typo?); ignored')
        values = parameter_values(self)
        self._settings: NodeSettings = node_settings(values)
        _apply_threads(self._settings)
        self._calibrating = self._settings.mode == 'calibrate'
        config = core_config(values)
        self._registrar = self._make_registrar(config)
        self.add_post_set_parameters_callback(self._on_parameters_set)

        # The library logs through Python logging; show its records in the ROS log.
        self._log_handler = RosLogHandler(self.get_logger())
        self._package_logger = logging.getLogger(PACKAGE_LOGGER)
        self._saved_level = self._package_logger.level
        self._package_logger.addHandler(self._log_handler)
        debug = self.get_logger().get_effective_level() <= LoggingSeverity.DEBUG
        self._package_logger.setLevel(logging.DEBUG if debug else logging.INFO)

        # State shared with the worker thread (guarded by _cond).
        self._cond = threading.Condition()
        # Calibrating, recent clouds wait for the scan stamped nearest them (a scan is
        # prepared while the camera sends several clouds).
        self._frames: deque[_Frame] = deque(maxlen=max(
            self._settings.cloud_queue_size,
            CALIBRATION_FRAME_RING if self._calibrating else 1))
        self._map_job: tuple[str, Any] | None = None
        self._config_dirty = False
        self._unapplied: str | None = None   # why the last core change was not applied
        self._stop = False
        self._counters = dict.fromkeys(
            ('frames_received', 'frames_dropped', 'frames_processed', 'frames_accepted',
             'frames_rejected', 'frames_skipped', 'maps_received', 'errors'), 0)
        # Owned by the worker thread.
        self._map_points: np.ndarray | None = None
        self._map_frame = ''
        self._map_stamp: int | None = None   # [ns] of the map message; None for a map file
        self._map_key: tuple | None = None   # what the prepared map message held (_cloud_key)
        self._prepared = None
        # The last map the registrar could not prepare, and why: a change of the core
        # parameters that prepares clouds otherwise tries it again (a latched map is not sent
        # twice).
        self._refused_map: _RefusedMap | None = None
        self._map_refusal: str | None = None
        # With ros.map_crop_radius: the map's grid index (built on first use) and the prepared
        # crop around the prior (reused while the prior stays near its centre).
        self._map_index: MapIndex | None = None
        # Why this map has no index (a refusal is not retried on every frame): None = none yet.
        self._map_index_error: str | None = None
        self._local_map: LocalMap | None = None
        self._prior: np.ndarray | None = None
        self._prior_is_guess = False   # the prior is an ~/initial_guess not yet confirmed
        # The frame of the last ~/initial_guess, checked against the frame of the map committed
        # after it (with an empty ros.map_frame a map may come in another frame than the one
        # the guess was checked against, or before any map told the node its frame).
        self._guess_frame = ''
        # Bumped when the prior is set from outside (a guess, a reset) while the worker may be
        # registering a frame: that frame's answer does not overwrite the newer prior.
        self._prior_epoch = 0
        self._map_epoch = 0   # the prior epoch when the waiting map arrived
        self._resets = 0   # a recording in flight across a ~/reset is dropped
        # Held while the extrinsic is written and published, and by ~/reset: a reset is
        # answered after the file of the recordings before it, never followed by it, while
        # the heartbeat and the callbacks (self._cond) go on during a slow write.
        self._extrinsic_lock = threading.Lock()
        # (stamp [s], T_map_camera) of the last accepted frames since the prior was last set
        # otherwise (ros.motion_model).
        self._motion: deque[tuple[float, np.ndarray]] = deque(maxlen=2)
        # The stamp [s] of the last accepted frame: a frame stamped well before it means time
        # went back.
        self._last_accepted_stamp: float | None = None
        self._consecutive_rejects = 0
        # Calibration (ros.mode: calibrate).
        self._calibrator = self._make_calibrator(config)
        self._calibration_T: np.ndarray | None = None      # the extrinsic so far
        self._calibration_init = calibration_guess(self._settings.calibration_guess)
        self._record_requests = 0   # ~/record calls not yet served by a frame
        self._throttle = _Throttle()
        self._last_request = DiagnosticStatus.WARN, 'waiting for a map', {}
        # The last status and when it was set, as one (the heartbeat reads both).
        self._last_status_at = self._status(*self._last_request), time.monotonic()

        s = self._settings
        self._sensor_group = MutuallyExclusiveCallbackGroup()
        self._map_group = MutuallyExclusiveCallbackGroup()
        self._service_group = MutuallyExclusiveCallbackGroup()

        latched = _qos('reliable', 'transient_local', 1)
        debug_qos = _qos('reliable', 'volatile', 1)
        self._transform_pub = self.create_publisher(TransformStamped, '~/transform', latched)
        self._pose_pub = self.create_publisher(PoseWithCovarianceStamped, '~/pose', latched)
        self._base_pose_pub = self.create_publisher(PoseWithCovarianceStamped, '~/base_pose',
                                                    latched)
        self._corr_pub = self.create_publisher(PointCloud2, '~/correspondences', debug_qos)
        self._marker_pub = self.create_publisher(MarkerArray, '~/correspondence_markers',
                                                 debug_qos)
        self._aligned_pub = self.create_publisher(PointCloud2, '~/aligned_cloud', debug_qos)
        self._candidates_pub = self.create_publisher(PoseArray, '~/candidates', debug_qos)
        self._status_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._tf_pub = self._tf_static_pub = None
        if TFMessage is not None:
            self._tf_pub = self.create_publisher(TFMessage, '/tf',
                                                 _qos('reliable', 'volatile', 100))
            if self._calibrating:
                self._tf_static_pub = self.create_publisher(
                    TFMessage, '/tf_static', _qos('reliable', 'transient_local', 1))
        elif s.publish_tf:
            self.get_logger().warning(
                'ros.publish_tf is set but tf2_msgs cannot be imported: nothing is broadcast '
                'on /tf (~/transform and ~/pose still carry every result)')

        self._cloud_sub = self.create_subscription(
            PointCloud2, 'cloud', self._on_cloud,
            _qos(s.cloud_reliability, 'volatile', s.cloud_queue_size),
            callback_group=self._sensor_group,
            event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=lambda info: self._on_incompatible_qos('cloud', info)))
        self._map_sub = None
        if s.map_file:
            self._map_job = ('file', s.map_file)
        else:
            self._map_sub = self.create_subscription(
                PointCloud2, 'map', self._on_map,
                _qos(s.map_reliability, s.map_durability, 1), callback_group=self._map_group,
                event_callbacks=SubscriptionEventCallbacks(
                    incompatible_qos=lambda info: self._on_incompatible_qos('map', info)))
        self._guess_sub = self.create_subscription(
            PoseWithCovarianceStamped, '~/initial_guess', self._on_initial_guess, 1,
            callback_group=self._service_group)
        self._reset_srv = self.create_service(Trigger, '~/reset', self._on_reset,
                                              callback_group=self._service_group)
        self._record_srv = None
        if self._calibrating:
            self._record_srv = self.create_service(Trigger, '~/record', self._on_record,
                                                   callback_group=self._service_group)
        # Its own group: a ~/reset waiting for a slow calibration write does not hold the
        # heartbeat (the stale warning is the heartbeat's own).
        # On the steady clock: under use_sim_time with no /clock (a bag not playing yet, or
        # paused) the node clock stands still, and the heartbeat would stop with it.
        self._status_timer = self.create_timer(s.status_period, self._on_status_timer,
                                               callback_group=MutuallyExclusiveCallbackGroup(),
                                               clock=Clock(clock_type=ClockType.STEADY_TIME))

        self._worker = threading.Thread(target=self._run_worker, name='registrar-worker',
                                        daemon=True)
        self._worker.start()
        source = f'file {s.map_file}' if s.map_file else f'topic {self._map_sub.topic_name}'
        self.get_logger().info(
            f'registrar ready ({s.mode}): map from {source}, clouds on '
            f'{self._cloud_sub.topic_name}, voxel '
            f'{self._registrar.config.pyramid.voxel_size:g} m')

    def _make_calibrator(self, config) -> Calibrator:
        """The calibrator of a registrar config: its joint fit may move the start as far as
        the registrations may move the guess (the calibration prior's radii)."""
        s = self._settings
        prior = self._calibration_config(config).prior
        return Calibrator(config.pyramid.voxel_size, max_recordings=s.calibration_max_recordings,
                          jackknife=s.calibration_jackknife,
                          max_shift_m=prior.translation_radius,
                          max_turn_deg=prior.rotation_radius)

    @staticmethod
    def _calibration_config(config):
        """``config`` with the calibration's prior around the guess, but for the ``prior.*``
        values set to other than the node's defaults (those stay, as in ``cross-pcr
        calibrate``)."""
        return calibration_config(config, keep=prior_keys_set(config, core_config({})))

    def _make_registrar(self, config) -> Registrar:
        """The core registrar; calibrating, with the calibration's prior around the guess."""
        return Registrar(self._calibration_config(config) if self._calibrating else config)

    # -- lifecycle ----------------------------------------------------------------------------
    def destroy_node(self) -> None:
        """Stop the worker thread, detach the log handler, then destroy the node."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._worker.is_alive() and threading.current_thread() is not self._worker:
            # Shorter than launch's 5 s before it escalates to SIGTERM: once stopped, the
            # worker publishes nothing more, and a file it writes is written whole.
            self._worker.join(timeout=WORKER_JOIN_S)
            if self._worker.is_alive():
                # A job cannot be interrupted half way (a map's preparation, a calibration's
                # fit): it ends on its own and publishes nothing more.
                self.get_logger().warning(f'the worker is still busy after {WORKER_JOIN_S:g} '
                                          's; the node is destroyed without waiting for it')
        self._package_logger.removeHandler(self._log_handler)
        self._package_logger.setLevel(self._saved_level)
        parallel.set_max_threads(None)  # the process's default again
        super().destroy_node()

    # -- callbacks (store only) ---------------------------------------------------------------
    def _on_cloud(self, msg: PointCloud2) -> None:
        with self._cond:
            self._counters['frames_received'] += 1
            if len(self._frames) == self._frames.maxlen:
                self._counters['frames_dropped'] += 1
            self._frames.append(_Frame(msg, time.monotonic()))
            self._cond.notify_all()

    def _on_map(self, msg: PointCloud2) -> None:
        with self._cond:
            self._counters['maps_received'] += 1
            pending, epoch = self._map_job, self._prior_epoch   # as the map arrived
        # A guess after this map is meant for it. The same map sent again before it was loaded
        # (a map server on a timer) keeps the epoch of its first copy: a guess sent between the
        # two copies is meant for it too. Compared outside the lock (digests of two large maps
        # would hold up the frames), and kept only while that copy still waits.
        same = pending is not None and pending[0] == 'msg' and _same_cloud(pending[1], msg)
        with self._cond:
            if not (same and self._map_job is pending):
                self._map_epoch = epoch
            self._map_job = ('msg', msg)
            self._cond.notify_all()

    def _on_initial_guess(self, msg: PoseWithCovarianceStamped) -> None:
        frame = _strip_frame(msg.header.frame_id)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        T = pose_matrix([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
        if T is None:
            self.get_logger().warning('initial guess ignored: non-finite, a zero quaternion, or '
                                      f'a position beyond {2 * MAX_REACH:g} m')
            return
        with self._cond:
            # Checked and stored under the lock a map's frame is set under: a guess that comes
            # while a map is committed is checked against its frame here, or stored before the
            # worker checks it against that frame (_load_map).
            map_frame = self._output_map_frame()
            ignored = bool(frame and map_frame and frame != map_frame)
            if not ignored:
                self._store_guess(T, frame)
        if ignored:
            self.get_logger().warning(
                f'initial guess ignored: its frame {frame!r} is not the map frame '
                f'{map_frame!r}')
            return
        self.get_logger().info(f'initial guess set: t = [{p.x:.3f}, {p.y:.3f}, {p.z:.3f}]')

    def _store_guess(self, T: np.ndarray, frame: str) -> None:
        """The guess (4, 4) becomes the prior (under ``_cond``)."""
        if self._calibrating:
            self._calibration_init = T
        self._prior = T
        self._prior_is_guess = True
        self._guess_frame = frame
        self._prior_epoch += 1
        self._motion.clear()
        self._consecutive_rejects = 0

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response):
        # Waits for an extrinsic being written (answered after that file, never followed by
        # it), but not forever: a file system that hangs leaves the service answering.
        if not self._extrinsic_lock.acquire(timeout=RESET_WAIT_S):
            response.success = False
            response.message = (f'busy: the extrinsic has been written for more than '
                                f'{RESET_WAIT_S:g} s (ros.calibration_file); nothing was reset, '
                                'try again')
            return response
        try:
            self._reset_locked()
        finally:
            self._extrinsic_lock.release()
        response.success = True
        response.message = ('recordings and extrinsic cleared (the last extrinsic published '
                            'stays latched on /tf_static, and in ros.calibration_file where '
                            'set, until a new one is fitted)' if self._calibrating else
                            'prior cleared; the next frame is registered globally')
        return response

    def _reset_locked(self) -> None:
        with self._cond:
            self._prior = None
            self._prior_is_guess = False
            self._prior_epoch += 1
            self._resets += 1
            self._motion.clear()
            self._consecutive_rejects = 0
            if self._calibrating:
                self._calibrator.clear()
                self._calibration_T = None
                self._record_requests = 0

    def _on_record(self, request: Trigger.Request, response: Trigger.Response):
        with self._cond:
            self._record_requests += 1
            count = len(self._calibrator) + self._record_requests
        response.success = True
        response.message = (f'the next cloud paired with a scan becomes recording {count}; '
                            'its result follows on /diagnostics')
        return response

    def _on_incompatible_qos(self, which: str, info: Any) -> None:
        try:
            kind = QoSPolicyKind(info.last_policy_kind)
        except ValueError:
            kind = info.last_policy_kind
        if which == 'map':
            hint = {
                QoSPolicyKind.DURABILITY: 'set ros.map_durability to volatile (the map '
                                          'publisher is volatile)',
                QoSPolicyKind.RELIABILITY: 'set ros.map_reliability to best_effort and '
                                           'ros.map_durability to volatile (the map publisher '
                                           'is best-effort)',
            }.get(kind, "check the map publisher's QoS")
        else:
            hint = {
                QoSPolicyKind.RELIABILITY: 'set ros.cloud_reliability to best_effort (the '
                                           'cloud publisher is best-effort)',
            }.get(kind, "check the cloud publisher's QoS")
        name = getattr(kind, 'name', str(kind))
        self.get_logger().error(
            f'{which} subscription cannot receive from a publisher: incompatible {name} QoS '
            f'({info.total_count} publisher(s)); {hint}',
            throttle_duration_sec=5.0)

    def _on_parameters_set(self, params: list[Parameter]) -> None:
        names = {p.name for p in params}
        values = parameter_values(self)
        try:
            settings = node_settings(values)
        except ConfigError as exc:  # validated already; keep the old settings if not
            self.get_logger().error(f'parameter update not applied: {exc}')
            return
        _apply_threads(settings)
        with self._cond:
            self._settings = settings
            if 'ros.calibration_guess' in names:
                self._calibration_init = calibration_guess(settings.calibration_guess)
            if names & _CORE_KEYS:
                self._config_dirty = True
                self._cond.notify_all()

    def _on_status_timer(self) -> None:
        with self._cond:
            counters = dict(self._counters)
        status, when = self._last_status_at
        age = time.monotonic() - when
        counters['seconds_since_status'] = round(age, 3)
        level, message = status.level, status.message
        stale = 0 < self._settings.stale_after < age
        if stale:
            # No cloud handled for a while: an OK repeated would hide a dead camera or a
            # stuck worker from a monitor.
            level = max(level, DiagnosticStatus.WARN)
            message = f'stale: no status for {age:.0f} s (last: {message})'
        counters['stale'] = stale
        values = [kv for kv in status.values if kv.key not in counters]
        values += [KeyValue(key=k, value=_format_value(v)) for k, v in counters.items()
                   if not _non_finite(v)]
        fresh = DiagnosticStatus(level=level, name=status.name, message=message,
                                 hardware_id=status.hardware_id, values=values)
        self._publish_status(fresh, self.get_clock().now().to_msg())

    # -- worker -------------------------------------------------------------------------------
    def _run_worker(self) -> None:
        # Each round: a parameter change, then the latest map, then the latest frame, so that
        # maps arriving faster than they are prepared (a LiDAR's scans when calibrating) do not
        # starve the frames, and a change that comes with a map is not lost.
        while True:
            with self._cond:
                while not (self._stop or self._map_job or self._config_dirty or self._frames):
                    self._cond.wait()
                if self._stop:
                    return
                map_job, self._map_job = self._map_job, None
                map_epoch = self._map_epoch
                rebuild, self._config_dirty = self._config_dirty, False
            if rebuild:
                self._guarded(self._rebuild)
                refused = self._refused_map
                if (map_job is None and self._unapplied is None and refused is not None
                        and self._registrar.preparation() != refused.preparation):
                    # The preparation changed, perhaps as the refusal advised: the refused
                    # map again (the latest one sent, also when an older map stood in its
                    # stead), with its own prior epoch.
                    map_job, map_epoch = (refused.kind, refused.payload), refused.epoch
            if map_job is not None and not self._stop:
                # (Stopping: no map preparation of seconds after a rebuild.)
                self._guarded(self._load_map, *map_job, map_epoch)
            with self._cond:
                frame = self._next_frame()
            if frame is not None:
                self._guarded(self._process, frame)

    def _next_frame(self) -> '_Frame | None':
        """The cloud to register next (under ``_cond``): the oldest one waiting; calibrating,
        the one stamped nearest the scan (those before it could only be further from any later
        scan, and are dropped and counted)."""
        if not self._frames or self._stop:
            return None
        if self._calibrating and self._map_stamp is not None and len(self._frames) > 1:
            scan = self._map_stamp
            # Plain integers: a negative stamp (which rclpy's Time refuses) is no exception
            # here; such a cloud is rejected for its stamp when its turn comes.
            gaps = [math.inf if (ns := _stamp_ns(f.msg.header.stamp)) is None else abs(ns - scan)
                    for f in self._frames]
            for _ in range(int(np.argmin(gaps))):
                self._frames.popleft()
                self._counters['frames_dropped'] += 1
        return self._frames.popleft()

    def _guarded(self, step, *args) -> None:
        try:
            step(*args)
        except Exception as exc:  # the worker must survive anything
            with self._cond:
                self._counters['errors'] += 1
            if self._stop:
                return
            # Throttled as rejections are (ros.log_throttle), per step and error type: one that
            # repeats on every frame does not flood the log at the camera's rate.
            self._log_defect(f'error:{getattr(step, "__name__", step)}:{type(exc).__name__}',
                             'unexpected error in the registrar worker')
            # And said on /diagnostics: the heartbeat would repeat the last status, an OK one
            # perhaps, as if nothing had happened.
            try:
                self._set_status(DiagnosticStatus.ERROR,
                                 f'internal error in {getattr(step, "__name__", step)}: '
                                 f'{type(exc).__name__}: {exc}',
                                 {'skip_reason': 'internal error'}, None)
            except Exception:  # noqa: BLE001 - the status is a courtesy; the worker goes on
                pass

    def _output_map_frame(self) -> str:
        return _strip_frame(self._settings.map_frame) or self._map_frame

    def _load_map(self, kind: str, payload: Any, epoch: int = 0) -> None:
        """Prepare a map; ``epoch``: the prior epoch when it arrived (a guess or reset after
        that is kept)."""
        t0 = time.perf_counter()
        wanted = _strip_frame(self._settings.map_frame)
        # A later map (or the one that stands, sent again) supersedes a refused one.
        refused, refusal = self._refused_map, self._map_refusal
        self._refused_map = self._map_refusal = None
        key = None
        decoded = False
        try:
            if kind == 'file':
                path = os.path.expanduser(payload)
                points, frame, origin = _read_map_file(path), wanted or 'map', path
            else:
                frame = _strip_frame(payload.header.frame_id)
                origin = f'topic {self._map_sub.topic_name}'
                if _stamp_ns(payload.header.stamp) is None:
                    raise CrossPCRError(f'map stamp {_stamp_text(payload.header.stamp)} is not a '
                                        'valid time (negative seconds, or nanoseconds beyond '
                                        '1e9)')
                if wanted and frame != wanted:
                    raise CrossPCRError(f'map frame {frame!r} is not ros.map_frame {wanted!r} '
                                        '(set ros.map_frame to accept it)')
                key = None if self._calibrating else _cloud_key(payload)
                if key is not None and key == self._map_key and self._prepared is not None:
                    # The same map again (a map server publishing on a timer): keep the
                    # prepared one and the tracking state.
                    self._map_stamp = _stamp_ns(payload.header.stamp)
                    self.get_logger().debug('map unchanged: the prepared one is kept')
                    return
                if (key is not None and refused is not None and refused.key == key
                        and refused.preparation == self._registrar.preparation()):
                    # The refused map again, to the same settings: refused as it was, without
                    # decoding and preparing it once more (seconds for a large map).
                    self._refused_map = replace(refused, payload=payload, epoch=epoch)
                    self._map_refusal = refusal
                    self.get_logger().debug('map unchanged: still refused')
                    return
                points = pointcloud2_to_xyz(payload, drop_origin=True, large_as_float64=True)
                if len(points) == 0:
                    # Said here: the core sees only the valid points, and would say 0 of 0.
                    total = int(payload.width) * int(payload.height)
                    raise InputError(f'the map message has no valid point (of {total}'
                                     f'{_invalid_points(payload, 0, total)})')
            decoded = True
            prepared = self._registrar.prepare(points)
        except Exception as exc:
            # Kept when the registrar's settings refused it (they may change); a map that is
            # wrong in itself is not tried again. Any other error (out of memory on a large
            # map) is a refusal too, counted and its traceback logged (throttled, as the
            # worker's errors are): the frames then say why there is no map, rather than that
            # none came. Such a map is not kept to retry on a parameter change: the same map
            # sent again (a map server on a timer) is tried again.
            defect = not isinstance(exc, CrossPCRError)
            if defect:
                with self._cond:
                    self._counters['errors'] += 1
                self._log_defect(f'error:_load_map:{type(exc).__name__}',
                                 'preparing the map failed')
                exc = CrossPCRError(f'internal error: {type(exc).__name__}: {exc}')
            kept = decoded and not defect
            self._refused_map = (_RefusedMap(kind, payload, epoch, self._registrar.preparation(),
                                             key) if kept else None)
            self._map_refusal = str(exc)
            retry = (' (a change of the core parameters that prepares it otherwise tries it '
                     'again)' if kept else '')
            # Throttled per reason, its numbers left out (each LiDAR scan of a calibration is a
            # map: its counts differ): a map server on a timer sends the same map again and again.
            self._log_rejection('map refused: ' + _NUMBER.sub('#', str(exc)),
                                f'map refused: {exc}{retry}', error=True)
            self._set_status(DiagnosticStatus.ERROR, f'map refused: {exc}{retry}', {}, None)
            return
        first = self._prepared is None
        with self._cond:
            # Set under the lock a guess's frame is checked under (_on_initial_guess).
            previous_frame = self._map_frame
            self._map_points, self._map_frame, self._prepared = points, frame or 'map', prepared
            self._map_key = key
            self._map_index = self._local_map = None
            self._map_index_error = None
            self._map_stamp = None if kind == 'file' else _stamp_ns(payload.header.stamp)
            # A guess or reset after this map arrived is meant for it, and so is a guess
            # before the first map (there was no other map it could belong to): they stand.
            if epoch == self._prior_epoch and not first:
                self._prior = None
                self._prior_is_guess = False
                self._motion.clear()
                self._consecutive_rejects = 0
            elif self._guess_frame and self._guess_frame != self._map_frame:
                # A guess that came before this map was committed was checked against the map
                # before it (or against none, before the first map): in another frame than this
                # map's, it is ignored as it would have been had this map come first (a reset
                # since cleared it as the prior, not as the extrinsic's start).
                if self._prior_is_guess or self._calibrating:
                    self.get_logger().warning(
                        f'initial guess ignored: its frame {self._guess_frame!r} is not the '
                        f'map frame {self._map_frame!r}')
                if self._prior is not None:
                    # The guess, or a pose a frame registered from it against the old map: in
                    # the old frame either way.
                    self._prior = None
                    self._prior_is_guess = False
                    self._motion.clear()
                if self._calibrating:   # the guess stood for the extrinsic too
                    self._calibration_init = calibration_guess(self._settings.calibration_guess)
            elif (not first and previous_frame != self._map_frame and self._prior is not None
                  and not self._prior_is_guess):
                # A pose registered against the map before (after a reset or a guess for it):
                # a pose in that map's frame, not in this one.
                self.get_logger().info(
                    f'prior dropped: it is a pose in the frame {previous_frame!r} of the map '
                    f'before, not in {self._map_frame!r}')
                self._prior = None
                self._motion.clear()
            self._guess_frame = ''   # checked: later guesses meet this map's frame
        ready = (f'map ready: {len(points)} points in frame {self._map_frame!r} from {origin} '
                 f'(prepared in {1e3 * (time.perf_counter() - t0):.0f} ms)')
        if self._calibrating:
            # A rig's scans, one per LiDAR sweep: at most once per ros.log_throttle (the first
            # always, and it starts the period), not burying the recordings' lines.
            suppressed = self._throttle.check('calibration scan', self._settings.log_throttle)
            if first or suppressed is not None:
                self.get_logger().info(ready + (f' ({suppressed} more scans since the last '
                                                'report)' if suppressed else ''))
            if not first:
                return   # the last recording's status stays
        else:
            self.get_logger().info(ready)
        spacing = _dense_spacing(prepared)
        voxel = self._registrar.config.pyramid.voxel_size
        if (spacing > THINNED_MAP_VOXELS * voxel and not self._calibrating
                and self._settings.map_crop_radius <= 0):
            self.get_logger().warning(
                f'the whole map is thinned to {len(prepared.dense)} dense points, '
                f'{spacing:.3f} m apart (median; pyramid.voxel_size {voxel:g} m): a camera frame '
                'may not register against it. Set ros.map_crop_radius (e.g. 8) to register '
                'frames that have a prior against the map near them at full detail.')
        self._set_status(DiagnosticStatus.OK, 'map ready, waiting for clouds',
                         {'map_dense_spacing_m': spacing}, None)

    def _rebuild(self) -> None:
        # The new registrar and its map are made aside and swapped in only when both work: a
        # change that the backend or the map cannot take (a checkpoint that does not load, a
        # voxel too coarse for the map) leaves the node registering as before, and says so.
        try:
            config = core_config(parameter_values(self))
            registrar = self._make_registrar(config)
            # A change that leaves the preparation as it was (acceptance.*, prior.*, ...)
            # keeps the prepared map and its crops: a large map takes seconds to prepare.
            same = self._prepared is not None and registrar.can_use(self._prepared)
            prepared = (self._prepared if same or self._map_points is None
                        else registrar.prepare(self._map_points))
        except CrossPCRError as exc:
            message = (f'core parameters not applied ({exc}); the registrar and its map stay '
                       'as they were: set the parameter back or to a value that works')
            self.get_logger().error(message)
            self._unapplied = str(exc)
            self._set_status(DiagnosticStatus.ERROR, message, {}, None)
            return
        refused, self._unapplied = self._unapplied, None
        tagged = any(kv.key == 'parameters_not_applied' for kv in self._last_status.values)
        if refused is not None and tagged and not self._last_status.message.startswith(
                'core parameters not applied'):
            # A later status that said the parameters were not applied stays, no longer
            # saying so (the heartbeat repeats it).
            status = self._status(*self._last_request)
            self._last_status_at = status, self._last_status_at[1]
        elif refused is not None and tagged:
            # The refusal's ERROR would otherwise repeat on every heartbeat until a cloud or a
            # map comes.
            if prepared is None:
                self._set_status(DiagnosticStatus.WARN, 'core parameters applied; waiting for '
                                 'a map', {}, None)
            else:
                self._set_status(DiagnosticStatus.OK, 'core parameters applied', {}, None)
        gate = (self._registrar.config.pyramid.min_range, self._registrar.config.pyramid.max_range)
        self._registrar, self._prepared = registrar, prepared
        if not same:
            self._local_map = None   # its crops were prepared with the old parameters
        elif self._local_map is not None:
            # Its crops stand; the next ones come from the new registrar (the old one, and a
            # learned backend's network with it, is not kept alive by the crops' index).
            self._local_map.registrar = registrar
        self.get_logger().info('core parameters changed: registrar rebuilt'
                               + (', the prepared map kept' if same else ''))
        if self._calibrating:
            with self._cond:
                old = self._calibrator.recordings
                self._calibrator = self._make_calibrator(config)
                # Recordings prepared as the new registrar would prepare them stay (a change
                # of acceptance.* or prior.*); any other preparation setting drops them all,
                # and so does a new range gate (the camera clouds were gated with the old one).
                kept = (gate == (config.pyramid.min_range, config.pyramid.max_range)
                        and all(registrar.can_use(c) and registrar.can_use(p)
                                for c, p, _ in old))
                for recording in old if kept else ():
                    self._calibrator.add(*recording)
            if old and not kept:
                self.get_logger().warning(f'{len(old)} calibration recordings cleared: they '
                                          'were prepared with the old parameters')

    def _process(self, frame: _Frame) -> None:
        s = self._settings
        msg = frame.msg
        stamp = msg.header.stamp
        t0 = time.perf_counter()
        values: dict[str, Any] = {'queue_ms': 1e3 * (time.monotonic() - frame.received)}
        try:
            result, child, points, colours, recording, (epoch, resets), target = \
                self._register(frame, values, s)
        except _Rejected as rej:
            with self._cond:
                self._counters['frames_skipped'] += 1
                if rej.epoch is not None and rej.epoch == (self._prior_epoch, self._resets):
                    # The registration itself failed with the prior: as a rejection, it
                    # counts towards forgetting it (ros.reset_prior_after_rejects).
                    self._rejected_with_prior(s)
            self._log_rejection(rej.throttle, f'cloud skipped: {rej.reason}')
            values['skip_reason'] = rej.kind
            if rej.kind == 'bad stamp':
                # Not the cloud's stamp: a monitor could not read it as a time.
                values['cloud_stamp'] = _stamp_text(stamp)
                stamp = None
            self._set_status(rej.level, f'skipped: {rej.reason}', values, stamp)
            return

        T = np.asarray(result.T_target_source, dtype=np.float64)
        accepted = bool(result.accepted)
        with self._cond:
            self._counters['frames_processed'] += 1
            self._counters['frames_accepted' if accepted else 'frames_rejected'] += 1
            if epoch != self._prior_epoch:
                # A guess or a reset came while it ran: that prior stands.
                values['prior_superseded'] = True
            elif accepted:
                self._prior = T.copy()
                self._prior_is_guess = False
                self._motion.append((_seconds(stamp), T.copy()))
                self._last_accepted_stamp = _seconds(stamp)
                self._consecutive_rejects = 0
            else:
                self._rejected_with_prior(s)
        if self._stop:
            return
        map_frame = self._output_map_frame()
        if accepted or s.publish_rejected_transform:
            self._publish(self._transform_pub, self._transform_msg(T, stamp, map_frame, child))
        if accepted:
            pose = self._pose_msg(T, result, target, stamp, map_frame, s=s)
            self._publish(self._pose_pub, pose)
            mount = camera_mount(s.camera_in_base)
            if mount is not None and not self._calibrating:   # calibrating, T is the extrinsic
                self._publish(self._base_pose_pub, _base_pose_msg(pose, T, mount))
            if s.publish_tf and not self._calibrating:
                values['tf_child_frame'] = self._broadcast(T, stamp, map_frame, child, s=s)
        if recording is not None:
            self._record(recording, T if accepted else None, stamp, map_frame, child, values,
                         resets, s=s)
        elif not self._calibrating:
            # The answer and the distinct poses its ambiguity check weighed (a rejected answer's
            # too), for every registered frame (the answer alone where there are none, a
            # tracked frame's): what a multi-hypothesis filter, or a user in RViz, chooses
            # from, never a set of an earlier frame left standing.
            self._publish(self._candidates_pub,
                          _candidates_msg(T, result.alternatives, stamp, map_frame))
            values['num_alternatives'] = int(len(result.alternatives))
        self._publish_debug(result, T, points, colours, stamp, map_frame, s=s)

        values.update({
            'accepted': accepted, 'reason': result.reason, 'fitness': result.fitness,
            'inlier_rmse': result.inlier_rmse, 'score': result.score,
            'num_hypotheses': result.num_hypotheses,
            'num_correspondences': result.num_correspondences,
            'num_inliers': result.num_inliers, 'translation': T[:3, 3].round(4).tolist(),
            'consecutive_rejects': self._consecutive_rejects,
            'node_ms': 1e3 * (time.perf_counter() - t0),
        })
        values.update({f'time_{k}_ms': v for k, v in result.timings_ms.items()})
        values.update({f'info_{k}': v for k, v in result.info.items()})
        # (A fit a ~/reset overtook is not one: the user asked for it.)
        trouble = [f'calibration {text}' for key in ('calibration', 'calibration_file')
                   if str(text := values.get(key, '')).startswith(('not updated', 'not written'))
                   and '~/reset' not in text]
        if accepted and trouble:
            # The registration stands, but what calibrating promises (the extrinsic refitted,
            # ros.calibration_file rewritten) did not happen: a monitor must see it.
            self._set_status(DiagnosticStatus.WARN, 'accepted; ' + '; '.join(trouble), values,
                             stamp)
        elif accepted:
            self._set_status(DiagnosticStatus.OK, 'accepted', values, stamp)
        else:
            self._log_rejection('rejected:' + str(result.reason).split(':')[0],
                                f'registration rejected: {result.reason} '
                                f'(fitness {result.fitness:.3f})')
            self._set_status(DiagnosticStatus.WARN, f'rejected: {result.reason}', values, stamp)

    @property
    def _last_status(self) -> DiagnosticStatus:
        """The status last set (the heartbeat repeats it)."""
        return self._last_status_at[0]

    def _rejected_with_prior(self, s: NodeSettings) -> None:
        """Book a frame the prior did not register (under ``self._cond``): the motion model
        restarts, and the prior is forgotten after ``ros.reset_prior_after_rejects`` in a
        row."""
        self._motion.clear()
        self._consecutive_rejects += 1
        limit = s.reset_prior_after_rejects
        if limit and self._consecutive_rejects >= limit:
            self._prior = None
            self._prior_is_guess = False

    def _register(self, frame: _Frame, values: dict[str, Any],
                  s: NodeSettings | None = None):
        """Validate and decode a frame, then register it (raises :class:`_Rejected`)."""
        # The settings of the frame (_process's), read once: a change that lands mid-frame
        # takes effect from the next frame, not half way through this one.
        s = self._settings if s is None else s
        msg = frame.msg
        if _stamp_ns(msg.header.stamp) is None:
            raise _Rejected('bad stamp', f'cloud stamp {_stamp_text(msg.header.stamp)} is not a '
                            'valid time (negative seconds, or nanoseconds beyond 1e9)')
        frame_id = _strip_frame(msg.header.frame_id)
        wanted = _strip_frame(s.camera_frame)
        if wanted and frame_id != wanted:
            raise _Rejected('wrong frame', f'cloud frame {frame_id!r} is not ros.camera_frame '
                            f'{wanted!r}')
        child = wanted or frame_id
        if not child:
            raise _Rejected('no frame', 'cloud has an empty header.frame_id and '
                            'ros.camera_frame is empty')
        values['input_frame'] = frame_id
        now = self.get_clock().now()
        # A sim-time clock that has not started (no /clock yet) reads 0: no age to measure.
        unstamped = msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0
        # An unstamped cloud has no age either: it is registered, with the warning below.
        if s.max_frame_age > 0.0 and now.nanoseconds > 0 and not unstamped:
            age = (now - Time.from_msg(msg.header.stamp)).nanoseconds * 1e-9
            values['input_age_s'] = age
            if age > s.max_frame_age:
                raise _Rejected('stale', f'cloud is {age:.3f} s old (ros.max_frame_age '
                                f'{s.max_frame_age:g} s)')
            if age < -s.max_frame_age:
                # Stamped ahead of the node clock by more than a frame may age: a sender's
                # clock that is off (its transform would be stamped in the future on /tf).
                raise _Rejected('future stamp', f'cloud is stamped {-age:.3f} s ahead of the '
                                f'node clock (ros.max_frame_age {s.max_frame_age:g} s)')
        if unstamped:
            # Registered, but its transform goes out stamped 0 too, which a tf2 listener does
            # not take as the time of the frame: said (throttled), as the driver should stamp.
            self._log_rejection('zero stamp', 'cloud stamped 0 (unset): its results are '
                                'published stamped 0; stamp the clouds with their capture time')
        want_colours = s.publish_aligned_cloud and self._aligned_pub.get_subscription_count() > 0
        try:
            if want_colours:
                points, colours = pointcloud2_to_xyz_rgb(msg, drop_origin=True)
            else:
                points, colours = pointcloud2_to_xyz(msg, drop_origin=True), None
        except PointCloud2Error as exc:
            # Throttled per reason (its numbers left out): one malformation does not hide
            # another from the log.
            raise _Rejected('malformed', f'malformed cloud: {exc}',
                            throttle='malformed: ' + _NUMBER.sub('#', str(exc))) from exc
        total = int(msg.width) * int(msg.height)
        values.update({'input_points': total, 'finite_points': len(points)})
        if len(points) == 0:
            raise _Rejected('empty', f'empty cloud (0 valid points of {total}'
                            f'{_invalid_points(msg, 0, total)})')
        if len(points) < s.min_points:
            raise _Rejected('too few points', f'{len(points)} valid points of {total}'
                            f'{_invalid_points(msg, len(points), total)}, fewer than '
                            f'ros.min_points {s.min_points}')
        if self._prepared is None:
            if self._map_refusal is not None:
                raise _Rejected('no map', f'no map: the last one was refused ({self._map_refusal})'
                                + (': a change of the core parameters that prepares it '
                                   'otherwise tries it again'
                                   if self._refused_map is not None else ''))
            raise _Rejected('no map', 'no map yet (publish one on '
                            f'{self._map_sub.topic_name if self._map_sub else "the map topic"}'
                            ' or set ros.map_file)')
        recording, source = None, points
        if self._calibrating:
            tolerance = s.calibration_stamp_tolerance
            if tolerance > 0 and self._map_stamp is not None:
                gap = abs(_stamp_ns(msg.header.stamp) - self._map_stamp) * 1e-9
                values['scan_gap_s'] = gap
                if gap > tolerance:
                    raise _Rejected('unpaired', f'cloud stamped {gap:.3f} s from the last scan '
                                    f'(ros.calibration_stamp_tolerance {tolerance:g} s)')
            with self._cond:
                prior = (self._calibration_T if self._calibration_T is not None
                         else self._calibration_init)
                record = self._record_requests > 0
                epoch = self._prior_epoch, self._resets
            if record:   # the prepared frame is kept for the joint fit
                try:
                    # Prepared as register prepares a raw frame: normals towards the sensor,
                    # the range gate applied, learned features levelled by the gravity given.
                    down = gravity_vector(s.gravity_in_camera)
                    source = recording = self._registrar.prepare(
                        points, viewpoint=np.zeros(3), apply_range_gate=True, name='source',
                        up=None if down is None else -np.asarray(down, dtype=np.float64))
                except CrossPCRError as exc:
                    raise _Rejected('registration error', f'cloud not prepared: {exc}') from exc
        else:
            with self._cond:
                now, last = _seconds(msg.header.stamp), self._last_accepted_stamp
                if (last is not None and now > 0 and now < last - BACKWARD_JUMP_S
                        and self._prior is not None and not self._prior_is_guess
                        and s.use_previous_as_prior):
                    # Time went back (a bag that loops, a restarted simulation): the last
                    # pose belongs to another moment, not to this frame's neighbourhood.
                    self._prior = None
                    self._motion.clear()
                    self._consecutive_rejects = 0
                    values['time_jump_s'] = round(now - last, 3)
                    self._log_rejection('time jump', f'cloud stamped {last - now:.1f} s before '
                                        'the last accepted one: the prior is forgotten')
                # Without use_previous_as_prior an ~/initial_guess still counts, until an
                # accepted registration has confirmed it.
                prior = (self._prior if s.use_previous_as_prior or self._prior_is_guess
                         else None)
                guessed = self._prior_is_guess
                motion = list(self._motion)
                epoch = self._prior_epoch, self._resets
        values['prior'] = prior is not None
        registrar = self._registrar
        try:
            # Inside the try: an error here (the map index of a huge map out of memory, ...)
            # is booked against the prior as a registration's would be, not repeated forever.
            if prior is not None and not self._calibrating:
                values['prior_source'] = 'initial_guess' if guessed else 'last_accepted'
                if (guessed and s.confirm_initial_guess
                        and registrar.config.prior.mode == 'track'):
                    # A user's rough guess is confirmed by the chain, not tracked.
                    registrar = registrar.replace(**{'prior.mode': 'restrict'})
                    values['prior_mode'] = 'restrict'
                elif not guessed and s.motion_model == 'constant_velocity':
                    radii = registrar.config.prior
                    predicted = constant_velocity_prior(
                        motion, _seconds(msg.header.stamp), max_gap=s.motion_max_gap,
                        max_rotation_deg=radii.rotation_radius,
                        max_translation=radii.translation_radius)
                    if predicted is not None:
                        prior = predicted
                        values['prior_source'] = 'constant_velocity'
            target = self._prepared
            if prior is not None and not self._calibrating and s.map_crop_radius > 0:
                target = self._map_crop(prior, s.map_crop_radius, values, points)
            result = registrar.register(source, target,
                                              init_T_target_source=prior,
                                              gravity_source=gravity_vector(
                                                  s.gravity_in_camera),
                                              source_height=camera_height(s.camera_height))
        except CrossPCRError as exc:
            # The frame's own fault (too few points left by the range gate or the voxels, ...):
            # it says no more of the prior than a cloud under ros.min_points does.
            raise _Rejected('registration error', f'registration failed: {exc}') from exc
        except Exception as exc:
            with self._cond:
                self._counters['errors'] += 1
            # Throttled as the skips are: an error that repeats on every frame would flood the
            # log at the camera's rate.
            self._log_defect(f'crash:{type(exc).__name__}', 'registration crashed')
            raise _Rejected('internal error', f'internal error: {type(exc).__name__}: {exc}',
                            DiagnosticStatus.ERROR, epoch=epoch) from exc
        if (not np.isfinite(np.asarray(result.T_target_source, dtype=np.float64)).all()
                or result.reason.startswith('non_finite')):
            # The core reports such an estimate as the identity; it is not a pose to publish.
            raise _Rejected('non-finite', 'registration returned a non-finite transform',
                            DiagnosticStatus.ERROR, epoch=epoch)
        return result, child, points, colours, recording, epoch, (target, registrar.config)

    def _map_crop(self, prior: np.ndarray, radius: float, values: dict[str, Any],
                  points: np.ndarray | None = None):
        """The prepared map points within ``radius`` [m] of where the prior puts the middle of
        the frame's ``points`` (N, 3) (their median; the camera's position without them): a
        depth camera's points lie ahead of it, and a crop about the camera spent half its
        sphere behind it and missed the far part of the frame once reused further on. What a
        building-scale map looks like near the camera, at full detail, instead of the whole map
        thinned to its dense cap. Where the crop holds too few points (a prior off the map), the
        whole map, so that the frame is still registered and a wrong prior is rejected, counted
        and in the end forgotten (``ros.reset_prior_after_rejects``)."""
        t0 = time.perf_counter()
        try:
            local = self._local_map
            if local is None or local.radius != radius:
                if self._map_index_error is not None:
                    raise CrossPCRError(self._map_index_error)
                if self._map_index is None:
                    try:
                        self._map_index = MapIndex(self._map_points)
                    except Exception as exc:
                        # Building it sorts the whole map: once per map, not per frame (out of
                        # memory on a small computer too).
                        self._map_index_error = (
                            str(exc) if isinstance(exc, CrossPCRError)
                            else f'the map index failed: {type(exc).__name__}: {exc}')
                        raise CrossPCRError(self._map_index_error) from exc
                local = self._local_map = LocalMap(self._map_index, self._registrar,
                                                   radius=radius)
            misses = local.num_prepared
            gate = self._registrar.config.pyramid
            centre = crop_centre(prior, points, min_range=gate.min_range,
                                 max_range=gate.max_range)
            values['map_crop_centre'] = centre.round(3)
            target = local.around(centre)
        except CrossPCRError as exc:   # no crop there, or a map the index refuses
            values['map_crop'] = f'none, the whole map: {exc}'
            self._log_rejection('map crop', f'no map crop around the prior, the whole map is '
                                f'used: {exc}')
            return self._prepared
        values.update({'map_crop_points': int(target.num_input_points),
                       'map_crop_prepared': local.num_prepared > misses,
                       'map_crop_ms': 1e3 * (time.perf_counter() - t0)})
        return target

    def _record(self, source, T: np.ndarray | None, stamp, map_frame: str, camera_frame: str,
                values: dict[str, Any], resets: int, *, s: NodeSettings | None = None) -> None:
        """Add a recording to the calibration, refit it, publish it and write it; not when a
        ``~/reset`` came while it was registered (``resets`` is the count before)."""
        with self._cond:
            calibrator, scan = self._calibrator, self._prepared
        # Several ~/record calls at a standstill: one place counted many times would make the
        # extrinsic's sigmas read small (three copies read 0). Checked outside the lock (a
        # neighbour search per recording); only this thread adds recordings.
        repeat = calibrator.same_place(source, scan)
        retaken = False
        with self._cond:
            dropped = resets != self._resets or calibrator is not self._calibrator
            if not dropped:
                # Read under the lock: a ~/reset clears the recordings (and then drops this
                # one), so outside it the index could point past them.
                retaken = (repeat is not None and T is not None
                           and calibrator.recordings[repeat][2] is None)
                self._record_requests = max(0, self._record_requests - 1)
                if retaken:
                    calibrator.retake(repeat, source, scan, T)
                elif repeat is None:
                    calibrator.add(source, scan, T)
                count, accepted = len(calibrator), calibrator.num_accepted
                guess = self._calibration_init
        if dropped:
            values['calibration'] = ('recording dropped: ~/reset (or a parameter change) came '
                                     'while it was registered')
            self.get_logger().warning(values['calibration'])
            return
        if repeat is not None and not retaken:
            values['calibration'] = (f'recording refused: the camera and the LiDAR see what '
                                     f'recording {repeat + 1} saw (the rig has not moved, or '
                                     'only along surfaces that look the same): no independent '
                                     'sample; move the rig to the next place first')
            self.get_logger().warning(values['calibration'])
            return
        if retaken:
            self.get_logger().info(f'recording {repeat + 1} taken again: its place, rejected '
                                   'before, is accepted now')
        values.update({'calibration_recordings': count, 'calibration_accepted': accepted})
        try:
            calibration = self._calibrator.estimate(guess)
        except CrossPCRError as exc:
            values['calibration'] = f'not updated: {exc}'
            self.get_logger().error(f'calibration not updated: {exc}')
            return
        if calibration is None:
            values['calibration'] = (f'waiting: {accepted} of {count} recordings accepted, '
                                     f'{MIN_SAMPLES} needed (or set ros.calibration_guess)')
            self.get_logger().info(f'recording {count} added; calibration {values["calibration"]}')
            return
        T_cal = calibration.T_parent_child
        if not np.isfinite(T_cal).all():
            values['calibration'] = 'not updated: non-finite extrinsic'
            return
        joint, average = calibration.joint, calibration.average
        with self._extrinsic_lock:
            with self._cond:
                dropped = resets != self._resets   # the fit ran outside the lock
                if not dropped:
                    self._calibration_T = T_cal.copy()
            if not dropped:
                # Written and published under the extrinsic's lock only: a ~/reset waits for
                # it (and is answered after this file, never followed by it); the heartbeat
                # does not.
                self._publish_extrinsic(T_cal, average, joint, stamp, map_frame, camera_frame,
                                        values, s=s)
        if dropped:
            values['calibration'] = 'not updated: ~/reset came during the fit'
            self.get_logger().warning(f'calibration {values["calibration"]}')
            return
        values.update({'calibration': 'updated', 'calibration_start': calibration.start,
                       'calibration_translation': T_cal[:3, 3].round(5).tolist(),
                       'calibration_quaternion': _quaternion(T_cal).round(6).tolist()})
        if average is not None:
            values['calibration_averaged'] = average.num_used
        if joint is not None:
            values.update({'calibration_rms_m': joint.rms_m,
                           'calibration_sigma_deg': joint.rotation_sigma_deg,
                           'calibration_sigma_m': joint.translation_sigma_m})
            if joint.jackknife_covariance is not None:
                values.update({'calibration_jackknife_deg': joint.rotation_jackknife_deg,
                               'calibration_jackknife_m': joint.translation_jackknife_m})
        self.get_logger().info(
            f'recording {count} added ({accepted} accepted); extrinsic from the '
            f'{calibration.start}: t = {T_cal[:3, 3].round(4).tolist()}')

    def _publish_extrinsic(self, T_cal: np.ndarray, average, joint, stamp, map_frame: str,
                           camera_frame: str, values: dict[str, Any], *,
                           s: NodeSettings | None = None) -> None:
        """Write the extrinsic to ``ros.calibration_file`` (first: a shutdown that comes later
        still leaves it written) and send it on ``/tf_static``."""
        s = self._settings if s is None else s
        if s.calibration_file:
            try:
                # In the try: '~nobody/x.yaml' fails here (RuntimeError), not later.
                path = Path(s.calibration_file).expanduser()
                path.parent.mkdir(parents=True, exist_ok=True)
                write_text_whole(path, extrinsic_yaml(T_cal, map_frame, camera_frame,
                                                      average=average, joint=joint))
                values['calibration_file'] = str(path)
            except (OSError, RuntimeError, CrossPCRError) as exc:
                values['calibration_file'] = f'not written: {exc}'
                self.get_logger().error(f'calibration file not written: {exc}')
        child = self._tf_child(camera_frame, s)
        if self._tf_static_pub is None:
            values['tf_static'] = 'not sent: tf2_msgs is not available'
        elif not map_frame or child == map_frame:
            values['tf_static'] = (f'not sent: map frame {map_frame!r}, child frame {child!r} '
                                   '(set ros.map_frame / ros.tf_child_frame)')
        else:
            self._publish(self._tf_static_pub, TFMessage(transforms=[
                self._transform_msg(T_cal, stamp, map_frame, child)]))
            values['tf_static_child_frame'] = child
        if 'tf_static' in values:
            self._log_rejection('tf_static', f'extrinsic {values["tf_static"]}')

    # -- message builders ---------------------------------------------------------------------
    @staticmethod
    def _transform_msg(T: np.ndarray, stamp, map_frame: str, child: str) -> TransformStamped:
        msg = TransformStamped()
        msg.header.stamp = stamp
        msg.header.frame_id = map_frame
        msg.child_frame_id = child
        q = _quaternion(T)
        msg.transform.translation.x, msg.transform.translation.y, \
            msg.transform.translation.z = (float(v) for v in T[:3, 3])
        r = msg.transform.rotation
        r.x, r.y, r.z, r.w = (float(v) for v in q)
        return msg

    def _tf_child(self, camera_frame: str, s: NodeSettings | None = None) -> str:
        """``ros.tf_child_frame``, or the camera frame followed by ``_registered``."""
        s = self._settings if s is None else s
        return _strip_frame(s.tf_child_frame.strip()) or \
            f'{camera_frame}_registered'

    def _broadcast(self, T: np.ndarray, stamp, map_frame: str, camera_frame: str, *,
                   s: NodeSettings | None = None) -> str:
        """Send ``T`` on /tf as ``map_frame -> child``; return the child ('' when not sent)."""
        if self._tf_pub is None:
            return ''
        if stamp.sec == 0 and stamp.nanosec == 0:
            # tf2 keeps every transform stamped 0 and prunes by age from the newest: a listener
            # fed one per frame at time 0 grows without end.
            self._log_rejection('tf unstamped', 'not broadcast on /tf: the cloud is stamped 0 '
                                '(unset); stamp the clouds with their capture time')
            return ''
        child = self._tf_child(camera_frame, s)
        if not map_frame or child == map_frame:
            self._log_rejection('tf', f'not broadcast on /tf: map frame {map_frame!r}, child '
                                f'frame {child!r} (set ros.map_frame / ros.tf_child_frame)')
            return ''
        self._publish(self._tf_pub, TFMessage(transforms=[
            self._transform_msg(T, stamp, map_frame, child)]))
        return child

    def _pose_msg(self, T: np.ndarray, result, target, stamp, map_frame: str, *,
                  s: NodeSettings | None = None) -> PoseWithCovarianceStamped:
        """The pose with the covariance of the camera's dense points on the map's surfaces
        (:func:`~cross_pcr_ros.ros.covariance.surface_covariance`); ``target``: the prepared
        map the frame was registered against and the registrar's config."""
        s = self._settings if s is None else s
        msg = PoseWithCovarianceStamped()
        msg.header.stamp = stamp
        msg.header.frame_id = map_frame
        _set_pose(msg.pose.pose, T)
        prepared, config = target
        local = T.copy()
        local[:3, 3] -= prepared.origin   # the prepared map's points lie about its origin
        cov = surface_covariance(local, result.source_points, prepared.dense, prepared.normals,
                                 prepared.dense_tree,
                                 gate=config.acceptance.inlier_distance
                                 * config.pyramid.voxel_size,
                                 noise_floor=s.covariance_noise_floor, scale=s.covariance_scale)
        msg.pose.covariance = [float(v) for v in cov.reshape(-1)]
        return msg

    def _publish_debug(self, result, T: np.ndarray, points: np.ndarray,
                       colours: np.ndarray | None, stamp, map_frame: str, *,
                       s: NodeSettings | None = None) -> None:
        s = self._settings if s is None else s
        R, t = T[:3, :3], T[:3, 3]
        if s.publish_aligned_cloud and self._aligned_pub.get_subscription_count() > 0:
            # In the map frame: float64 fields where a map in UTM needs them.
            aligned = points.astype(np.float64) @ R.T + t
            keep = np.isfinite(aligned).all(axis=1)
            self._publish(self._aligned_pub, xyz_to_pointcloud2(
                aligned[keep], frame_id=map_frame, stamp=stamp,
                rgb=None if colours is None else colours[keep], large_as_float64=True))
        want_cloud = self._corr_pub.get_subscription_count() > 0
        want_markers = self._marker_pub.get_subscription_count() > 0
        if not (s.publish_correspondences and (want_cloud or want_markers)):
            return
        src = np.asarray(result.correspondences_source, dtype=np.float64) @ R.T + t
        tgt = np.asarray(result.correspondences_target, dtype=np.float64)
        inlier = np.asarray(result.inlier_mask, dtype=bool)
        if len(inlier) != len(src):
            inlier = np.zeros(len(src), dtype=bool)
        keep = np.isfinite(src).all(axis=1) & np.isfinite(tgt).all(axis=1)
        src, tgt, inlier = src[keep], tgt[keep], inlier[keep]
        colour = np.where(inlier[:, None], _GREEN, _RED).astype(np.uint8)
        if want_cloud:
            self._publish(self._corr_pub, xyz_to_pointcloud2(
                np.concatenate([src, tgt]), frame_id=map_frame, stamp=stamp,
                rgb=np.concatenate([colour, colour]), large_as_float64=True))
        if want_markers:
            self._publish(self._marker_pub, self._markers(src, tgt, inlier, stamp, map_frame,
                                                          cap=s.max_marker_lines))

    def _markers(self, src: np.ndarray, tgt: np.ndarray, inlier: np.ndarray, stamp,
                 map_frame: str, *, cap: int | None = None) -> MarkerArray:
        cap = self._settings.max_marker_lines if cap is None else cap
        if len(src) > cap:
            pick = np.linspace(0, len(src) - 1, cap).astype(np.int64)
            src, tgt, inlier = src[pick], tgt[pick], inlier[pick]
        marker = Marker()
        marker.header.stamp = stamp
        marker.header.frame_id = map_frame
        marker.ns = 'correspondences'
        marker.id = 0
        marker.type = Marker.LINE_LIST
        marker.action = Marker.ADD if len(src) else Marker.DELETE
        marker.pose.orientation.w = 1.0
        marker.scale.x = max(0.2 * self._registrar.config.pyramid.voxel_size, 1e-3)
        green = ColorRGBA(r=0.0, g=1.0, b=0.0, a=1.0)
        red = ColorRGBA(r=1.0, g=0.0, b=0.0, a=1.0)
        for a, b, ok in zip(src, tgt, inlier):
            marker.points.append(Point(x=float(a[0]), y=float(a[1]), z=float(a[2])))
            marker.points.append(Point(x=float(b[0]), y=float(b[1]), z=float(b[2])))
            c = green if ok else red
            marker.colors.extend((c, c))
        return MarkerArray(markers=[marker])

    # -- status and logs ----------------------------------------------------------------------
    def _status(self, level: bytes, message: str, values: dict[str, Any]) -> DiagnosticStatus:
        with self._cond:
            counters = dict(self._counters)
        map_points = 0 if self._map_points is None else len(self._map_points)
        items = {**values, **counters, 'map_points': map_points,
                 'map_frame': self._output_map_frame()}
        refusal = self._map_refusal
        if refusal is not None and self._prepared is not None:
            # An older map stands while the latest was refused: said on every status until a
            # map is taken (one status alone would be gone with the next frame's).
            items['map_refused'] = refusal
            if level == DiagnosticStatus.OK:
                level = DiagnosticStatus.WARN
                message = f'{message} (registered against an older map: see map_refused)'
        if self._unapplied is not None:
            # Until a change is applied, every status says the parameters are not those in use.
            items['parameters_not_applied'] = self._unapplied
            if level == DiagnosticStatus.OK:
                level = DiagnosticStatus.WARN
                message = f'{message} (core parameters not applied: see parameters_not_applied)'
        return DiagnosticStatus(
            level=level,
            name=f'{self.get_name()}: registration', message=message,
            hardware_id=self.get_fully_qualified_name(),
            values=[KeyValue(key=k, value=_format_value(v)) for k, v in items.items()
                    if not _non_finite(v)])

    def _set_status(self, level: bytes, message: str, values: dict[str, Any], stamp) -> None:
        self._last_request = level, message, values
        status = self._status(level, message, values)
        self._last_status_at = status, time.monotonic()
        if not self._stop:
            self._publish_status(status, stamp or self.get_clock().now().to_msg())

    def _publish_status(self, status: DiagnosticStatus, stamp) -> None:
        array = DiagnosticArray(status=[status])
        array.header.stamp = stamp
        self._publish(self._status_pub, array)

    def _publish(self, publisher, msg) -> None:
        """``publisher.publish(msg)``, quiet when the node is shutting down (its context or
        its publishers may be gone while the worker finishes a registration or a fit)."""
        try:
            publisher.publish(msg)
        except Exception:  # publishing during shutdown
            if not self._stop and rclpy.ok(context=self.context):
                raise

    def _log_defect(self, kind: str, what: str) -> None:
        """Log ``what`` and the traceback of the exception being handled as an ERROR, at most
        once per ``ros.log_throttle`` for ``kind``, with the count of those left out."""
        suppressed = self._throttle.check(kind, self._settings.log_throttle)
        if suppressed is not None:
            again = f' ({suppressed} similar since the last report)' if suppressed else ''
            self.get_logger().error(f'{what}{again}:\n' + traceback.format_exc())

    def _log_rejection(self, kind: str, text: str, *, error: bool = False) -> None:
        suppressed = self._throttle.check(kind, self._settings.log_throttle)
        if suppressed is None:
            return
        if suppressed:
            text += f' ({suppressed} similar since the last report)'
        if error:
            self.get_logger().error(text)
        else:
            self.get_logger().warning(text)


def _set_pose(pose, T: np.ndarray) -> None:
    """Write the (4, 4) ``T`` into a geometry_msgs/Pose's position and orientation."""
    p = pose.position
    p.x, p.y, p.z = (float(v) for v in T[:3, 3])
    o = pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in _quaternion(T))


def _candidates_msg(T: np.ndarray, alternatives: np.ndarray, stamp, frame_id: str) -> PoseArray:
    """PoseArray of the answer ``T`` (4, 4) first, then its ``alternatives`` (K, 4, 4), best
    first (camera poses in the map frame). A pose that is not finite is left out."""
    msg = PoseArray()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    for pose in (T, *alternatives):
        if np.isfinite(pose).all():
            msg.poses.append(Pose())
            _set_pose(msg.poses[-1], np.asarray(pose, dtype=np.float64))
    return msg


def _base_pose_msg(pose: PoseWithCovarianceStamped, T_map_camera: np.ndarray,
                   T_base_camera: np.ndarray) -> PoseWithCovarianceStamped:
    """The robot base's pose from the camera's ``pose`` message (its header and covariance):
    ``T_map_base = T_map_camera T_base_camera^-1``, both (4, 4)."""
    T_camera_base = invert(T_base_camera)
    msg = PoseWithCovarianceStamped()
    msg.header = pose.header
    _set_pose(msg.pose.pose, T_map_camera @ T_camera_base)
    lever = T_map_camera[:3, :3] @ T_camera_base[:3, 3]
    cov = carried_covariance(np.asarray(pose.pose.covariance, dtype=np.float64).reshape(6, 6),
                             lever)
    msg.pose.covariance = [float(v) for v in cov.reshape(-1)]
    return msg


def _same_cloud(a: PointCloud2, b: PointCloud2) -> bool:
    """Whether two cloud messages hold the same cloud (:func:`_cloud_key`); the digests only
    when the layouts agree."""
    if a is b:
        return True
    if (a.height, a.width, a.point_step, len(a.data)) != (b.height, b.width, b.point_step,
                                                          len(b.data)):
        return False
    return _cloud_key(a) == _cloud_key(b)


def _cloud_key(msg: PointCloud2) -> tuple:
    """What makes two cloud messages the same cloud: frame, layout and a digest of the data."""
    fields = tuple((f.name, f.offset, f.datatype, f.count) for f in msg.fields)
    return (_strip_frame(msg.header.frame_id), msg.height, msg.width, msg.point_step,
            msg.row_step, msg.is_bigendian, fields,
            hashlib.blake2b(memoryview(msg.data), digest_size=16).digest())


def _quaternion(T: np.ndarray) -> np.ndarray:
    """(x, y, z, w) unit quaternion of the rotation block of ``T``."""
    q = Rotation.from_matrix(np.asarray(T, dtype=np.float64)[:3, :3]).as_quat()
    return q / np.linalg.norm(q)


#: A number in a message (the reason of a refusal without its counts).
_NUMBER = re.compile(r'[-+]?\d+(?:\.\d*)?(?:e[-+]?\d+)?')


def _invalid_points(msg: PointCloud2, valid: int, total: int) -> str:
    """Why the ``total - valid`` points of a cloud that the node dropped are not points:
    ``': N not finite, M at the origin (no return)'``, the parts that are not 0 ('' when
    none is). Decodes the cloud again (only for a cloud refused for too few points)."""
    if valid >= total:
        return ''
    try:
        finite = len(pointcloud2_to_xyz(msg))
    except PointCloud2Error:
        return ''
    parts = [f'{total - finite} not finite'] if finite < total else []
    if finite > valid:
        parts.append(f'{finite - valid} at the origin (no return)')
    return ': ' + ', '.join(parts) if parts else ''


def _non_finite(value: Any) -> bool:
    """A number that is NaN or infinite (a rejected frame's RMSE of no inliers): a status
    leaves it out, as a value a monitor would read as a number."""
    return isinstance(value, (float, np.floating)) and not math.isfinite(value)


def _format_value(value: Any) -> str:
    if isinstance(value, (bool, np.bool_)):
        return 'true' if value else 'false'
    if isinstance(value, (float, np.floating)):
        return f'{float(value):.6g}'
    if isinstance(value, np.ndarray):
        return str(value.tolist())
    return str(value)


def _read_map_file(path: str) -> np.ndarray:
    """(N, 3) finite points of a map file (.pcd, .ply, .npy, ...): float32, or float64 where
    the file stores float64 coordinates beyond 1e4 m (:func:`~cross_pcr_ros.data.io.
    read_point_cloud`)."""
    from ..data.io import read_point_cloud

    return read_point_cloud(path)


def main(args: list[str] | None = None) -> int:
    """Run the registrar node until shutdown (``ros2 run cross_pcr_ros registrar``).

    :param args: command line (``--ros-args ...``); ``sys.argv`` when ``None``.
    :returns: process exit status (0, or 1 when the node could not start).
    """
    rclpy.init(args=args)
    node = None
    status = 0
    try:
        node = RegistrarNode()
        # At least four threads whatever the CPU affinity: the callbacks wait (a ~/reset on a
        # calibration write) rather than compute, and a pool of one would hold everything.
        executor = MultiThreadedExecutor(num_threads=max(4, len(os.sched_getaffinity(0))))
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (InvalidParameterValueException, InvalidParameterTypeException,
            ConfigError) as exc:
        print(f'registrar: invalid parameter: {exc}', file=sys.stderr)
        status = 1
    except CrossPCRError as exc:   # e.g. features.backend learned without torch
        print(f'registrar: cannot start: {exc}', file=sys.stderr)
        status = 1
    finally:
        try:
            if node is not None:
                node.destroy_node()
        except KeyboardInterrupt:   # a second Ctrl-C while the worker is joined
            pass
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    sys.exit(main())
