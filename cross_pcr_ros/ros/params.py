"""ROS parameters of the registrar node: the core config tree plus the node's own settings.

Every leaf of :class:`~cross_pcr_ros.core.config.RegistrarConfig` becomes a parameter under its
dotted key (``pyramid.voxel_size``); the node's own settings live under ``ros.``
(``ros.map_frame``), the section the core config skips when it reads a parameter file. Each
parameter gets a descriptor with its meaning, unit and range from the same metadata that documents
the config, and a set-parameters callback validates every change before it is applied.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math
import os
from typing import Any, Callable, Iterable, Mapping

import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..core.config import (LeafSpec, leaf_specs, NODE_CORE_DEFAULTS, param, RegistrarConfig,
                           ROS_SECTION, yaml12_float)
from ..core.errors import ConfigError
from ..core.geometry import MAX_REACH, unit_vector

__all__ = [
    'NODE_CORE_DEFAULTS', 'NodeSettings', 'ParameterSpec', 'core_config', 'declare_parameters',
    'default_parameters', 'node_settings', 'parameter_specs', 'render_yaml', 'validate_parameters',
]

_PREFIX = ROS_SECTION + '.'

#: Core leaves that cannot change while the node runs (they select code, not numbers).
STRUCTURAL_CORE_KEYS = frozenset({'features.backend', 'features.device'})


_INT64_MIN, _INT64_MAX = -(2 ** 63), 2 ** 63 - 1


@dataclass(frozen=True)
class NodeSettings:
    """The node's own settings (parameters ``ros.<name>``); the core never sees them."""

    mode: str = param(
        'localize', 'localize: register camera clouds against a map (robot localisation); '
        'calibrate: the map topic carries the LiDAR scans of a camera-LiDAR rig, and every '
        'cloud recorded through ~/record is added to the extrinsic the node fits and publishes '
        'on /tf_static (see the README, Extrinsic calibration).',
        choices=('localize', 'calibrate'))
    map_file: str = param(
        '', 'Map cloud file (.pcd, .ply, .npy, map frame) loaded at start; empty = take the map '
        'from the map topic instead.')
    map_frame: str = param(
        'map', 'Frame of the map: header.frame_id of every output; a map message in another '
        "frame is refused. Empty = use the map message's frame.")
    gravity_in_camera: str = param(
        '', 'Direction of gravity (down) in the camera frame as "x,y,z", for a camera fixed on '
        'a ground robot (e.g. "0,1,0" for a level optical frame); registration then turns only '
        'about the vertical (see the gravity.* keys). It points down: an accelerometer at rest '
        'reads up; a vector pointing up is not caught and can give accepted upside-down '
        'answers. Empty = unknown.')
    camera_height: str = param(
        '', "Height of the camera's origin in the map frame along the map's up [m] (its mount "
        "height on a ground robot plus the floor's height in the map, e.g. \"1.2\"); needs "
        'ros.gravity_in_camera. Registration then keeps it (see gravity.height_tolerance). '
        'Empty = unknown.')
    camera_in_base: str = param(
        '', "The camera's mount on the robot, T_base_camera (the camera frame's pose in the "
        'base frame) as "x,y,z,qx,qy,qz,qw" (m, unit quaternion): each accepted result is also '
        "published on ~/base_pose as the base's pose in the map, T_map_base = T_map_camera "
        "T_base_camera^-1, with its covariance carried over (a pose filter such as "
        "robot_localization reads a pose as the base's). Empty = ~/base_pose is not "
        'published.')
    camera_frame: str = param(
        '', 'Required frame of input clouds (child frame of ~/transform). Empty = accept any '
        "frame and use each cloud's header.frame_id.")
    map_durability: str = param(
        'transient_local', 'Durability of the map subscription; volatile is needed for map '
        'publishers that are volatile (e.g. pcl_ros pcd_to_pointcloud).',
        choices=('transient_local', 'volatile'))
    map_reliability: str = param(
        'reliable', 'Reliability of the map subscription (best_effort also matches best-effort '
        'publishers, and needs map_durability volatile: DDS keeps no map for a best-effort '
        'reader that comes later).', choices=('reliable', 'best_effort'))
    cloud_reliability: str = param(
        'best_effort', 'Reliability of the cloud subscription; best_effort matches every '
        'publisher, reliable only reliable ones.', choices=('best_effort', 'reliable'))
    cloud_queue_size: int = param(
        1, 'Clouds buffered for the worker; when full the oldest is dropped (and counted).',
        low=1, high=1000)
    max_frame_age: float = param(
        0.0, 'Refuse clouds whose stamp is older than this on the node clock (sim time '
        'aware), or further ahead of it (a sender whose clock is off); 0 = off. Not checked '
        'while a sim-time clock has not started (no /clock yet).', unit='s',
        low=0.0, high=3600.0)
    min_points: int = param(
        100, 'Refuse clouds with fewer finite points.', low=1, high=100_000_000)
    use_previous_as_prior: bool = param(
        True, 'Pass the last accepted transform to the registrar as init_T_target_source '
        '(false: every frame registers globally, but an ~/initial_guess still counts until '
        'a registration is accepted).')
    confirm_initial_guess: bool = param(
        True, 'localize, prior.mode track: a frame whose prior is an ~/initial_guess that no '
        'accepted registration has confirmed yet goes through the chain (as prior.mode '
        'restrict, with its ambiguity check) instead of being tracked from it; the node '
        "tracks from its own accepted poses. A user's guess is rough (from a guess 10 deg and "
        '0.5 m off, tracking accepted 3 answers more than the chain on 60 test views, all '
        'three wrong; the chain called them ambiguous).')
    motion_model: str = param(
        'constant_velocity', "localize: a frame's prior from the node's own accepted poses. "
        'none: the last accepted pose; constant_velocity: the motion between the last two '
        "accepted poses continued to the frame's stamp (as a tracking odometry assumes), so a "
        'turning or driving camera starts nearer its pose. Falls back to the last pose when '
        'those two are more than ros.motion_max_gap apart or the frame is further after them, '
        'after a rejection, and when the step predicted exceeds prior.translation_radius or '
        'prior.rotation_radius.', choices=('constant_velocity', 'none'))
    motion_max_gap: float = param(
        1.0, 'constant_velocity: longest time between the two accepted poses, and from the later '
        'one to the frame, over which the motion is continued.', unit='s', low=0.0,
        high=3600.0)
    map_crop_radius: float = param(
        0.0, 'localize: with a prior (the last accepted pose or ~/initial_guess), register '
        'against the map points within this radius of where the prior puts the middle of the '
        'frame (its median point) instead of the whole map, which is thinned to '
        'pyramid.max_dense_points: a building-scale map keeps its detail where the camera '
        "looks. The frame's extent about its middle plus the prior's uncertainty, and a third "
        'more (e.g. 5 for a depth camera seeing 6 m). The crop is prepared again once its '
        'centre has moved a quarter of the radius; without a prior, or where the crop holds too '
        'few points, the whole map is used. 0 = always the whole map.',
        unit='m', low=0.0, high=100_000.0)
    reset_prior_after_rejects: int = param(
        3, 'Forget the prior after this many consecutive rejections (global relocalisation); '
        '0 = never.', low=0, high=1_000_000)
    publish_rejected_transform: bool = param(
        False, 'Also publish ~/transform for rejected results (the status says they were '
        'rejected); ~/pose is never published for them.')
    publish_tf: bool = param(
        True, 'Broadcast accepted results on /tf as ros.map_frame -> ros.tf_child_frame '
        '(tf2_msgs/TFMessage, stamped with the cloud) in ros.mode localize; calibrating, only '
        'the extrinsic is published, on /tf_static. Rejected results never reach /tf.')
    tf_child_frame: str = param(
        '', 'Child frame of the /tf broadcast. Empty = the camera frame followed by '
        '"_registered", which never becomes a second parent of a camera frame that the '
        "robot's own tree (URDF, drivers) already places; name the camera frame itself when "
        'nothing else publishes it.')
    publish_aligned_cloud: bool = param(
        True, 'Publish ~/aligned_cloud (the input cloud in the map frame) while it has '
        'subscribers.')
    publish_correspondences: bool = param(
        True, 'Publish ~/correspondences and ~/correspondence_markers while they have '
        'subscribers.')
    max_marker_lines: int = param(
        2000, 'Cap on correspondence lines in ~/correspondence_markers.', low=1,
        high=1_000_000)
    covariance_noise_floor: float = param(
        0.01, 'Lower bound of the residual standard deviation used in the pose covariance.',
        unit='m', low=1e-6, high=10.0)
    covariance_scale: float = param(
        1.0, 'Multiplier of the pose covariance (correspondences are not independent; > 1 is '
        'more honest).', low=1e-6, high=1e6)
    log_throttle: float = param(
        5.0, 'Rejections with the same reason are logged at most once per this period.',
        unit='s', low=0.0, high=3600.0)
    threads: int = param(
        1, "Threads of the registration core's block pool (see CROSS_PCR_THREADS); 1 leaves "
        'the other cores to the executor taking in clouds (an early release measured 2.4 '
        'frames/s with 1 and 1.3 with 2 on 2 cores at 30 Hz; later runs showed no difference, '
        "docs/node_throughput.md); 0 = the core's default (CROSS_PCR_THREADS, else the CPUs, "
        'at most 8).', low=0, high=256)
    calibration_guess: str = param(
        '', 'calibrate: the extrinsic as designed, T_map_camera as "x,y,z,qx,qy,qz,qw" (m, '
        'unit quaternion); registrations stay near it (prior.mode restrict, 0.25 m, 10 deg) '
        'and the joint fit starts from it until 3 are accepted. Empty = none (~/initial_guess '
        'also sets it).')
    calibration_file: str = param(
        '', 'calibrate: YAML file rewritten with the extrinsic after every recording '
        '(quaternion, rpy, matrix, URDF joint); empty = none.')
    calibration_stamp_tolerance: float = param(
        0.1, 'calibrate: a cloud is registered only against a scan stamped within this of it '
        '(the two taken together); 0 = any scan.', unit='s', low=0.0, high=3600.0)
    calibration_max_recordings: int = param(
        30, 'calibrate: recordings kept (the oldest is dropped beyond); the joint fit runs over '
        'all of them after each recording (about 0.1 s per recording on 2 cores).', low=1,
        high=1000)
    calibration_jackknife: bool = param(
        False, 'calibrate: also the jackknife sigma over recordings after each recording '
        '(/diagnostics calibration_jackknife_deg / _m; the sigma to trust, see the README), '
        'one more fit per recording: its cost grows with the square of the recordings.')
    status_period: float = param(
        1.0, 'Period of the /diagnostics heartbeat: the last status again with the counters of '
        'the moment and seconds_since_status, whether clouds arrive or not.', unit='s',
        low=0.05, high=3600.0)
    stale_after: float = param(
        10.0, 'A heartbeat this long after the last status (no cloud handled: the camera '
        'stopped, or the worker is busy on one job) says so at WARN level at least, with '
        'stale: true (0 = off: it repeats the last level).', unit='s', low=0.0, high=86400.0)


#: Text parameters that hold a number or nothing: an unquoted number given for one is taken
#: as its text (``-p ros.camera_height:=1.2``).
NUMERIC_TEXT = frozenset({_PREFIX + 'camera_height'})
#: Node settings that only take effect when the node starts.
STRUCTURAL_NODE_KEYS = frozenset(_PREFIX + k for k in (
    'mode', 'map_file', 'map_frame', 'map_durability', 'map_reliability', 'cloud_reliability',
    'cloud_queue_size', 'calibration_max_recordings', 'calibration_jackknife', 'status_period'))


@dataclass(frozen=True)
class ParameterSpec:
    """One declared parameter: its leaf spec, whether it is core or node, and read-only."""

    leaf: LeafSpec
    core: bool
    read_only: bool

    @property
    def name(self) -> str:
        """Full parameter name (``pyramid.voxel_size``, ``ros.map_frame``)."""
        return self.leaf.key

    def descriptor(self) -> ParameterDescriptor:
        """ROS descriptor: description, range or choices, read-only flag.

        Real-valued parameters (and :data:`NUMERIC_TEXT`) are dynamically typed: rclpy takes a
        parameter's type from its default, so a ``1`` for a double in a parameter file or from
        ``ros2 param set`` would be refused; :func:`validate_parameters` checks the value
        instead, and an integer counts as the real number it is.
        """
        leaf = self.leaf
        desc = ParameterDescriptor(name=leaf.key, description=leaf.describe(),
                                   read_only=self.read_only,
                                   dynamic_typing=leaf.type is float or leaf.key in NUMERIC_TEXT)
        if leaf.choices:
            desc.additional_constraints = 'One of: ' + ', '.join(leaf.choices)
        if leaf.type is float and (leaf.low is not None or leaf.high is not None):
            desc.floating_point_range = [FloatingPointRange(
                from_value=-math.inf if leaf.low is None else float(leaf.low),
                to_value=math.inf if leaf.high is None else float(leaf.high), step=0.0)]
        elif leaf.type is int and (leaf.low is not None or leaf.high is not None):
            desc.integer_range = [IntegerRange(
                from_value=_INT64_MIN if leaf.low is None else int(leaf.low),
                to_value=_INT64_MAX if leaf.high is None else int(leaf.high), step=1)]
        return desc


def parameter_specs() -> list[ParameterSpec]:
    """Every parameter the node declares: core leaves first, then ``ros.*``, in order."""
    specs = [ParameterSpec(_node_default(leaf), True, leaf.key in STRUCTURAL_CORE_KEYS)
             for leaf in leaf_specs(RegistrarConfig)]
    specs += [ParameterSpec(leaf, False, leaf.key in STRUCTURAL_NODE_KEYS)
              for leaf in leaf_specs(NodeSettings, _PREFIX)]
    return specs


def _node_default(leaf: LeafSpec) -> LeafSpec:
    """``leaf`` with the node's default where :data:`NODE_CORE_DEFAULTS` names one."""
    if leaf.key not in NODE_CORE_DEFAULTS:
        return leaf
    default = NODE_CORE_DEFAULTS[leaf.key]
    return replace(leaf, default=default,
                   doc=f'{leaf.doc} The node defaults to {default} (the library to '
                       f'{leaf.default}).')


def default_parameters() -> dict[str, Any]:
    """``{name: default}`` of every declared parameter (what ``config/registrar.yaml`` holds)."""
    return {spec.name: spec.leaf.default for spec in parameter_specs()}


def core_config(values: Mapping[str, Any]) -> RegistrarConfig:
    """Build the core config from parameter values (``ros.*`` and unknown names ignored; core
    keys not given take the node's defaults, :data:`NODE_CORE_DEFAULTS`).

    :raises ConfigError: naming the first bad key.
    """
    core_keys = {spec.name for spec in parameter_specs() if spec.core}
    flat = {**NODE_CORE_DEFAULTS, **{k: v for k, v in values.items() if k in core_keys}}
    return RegistrarConfig.from_flat(flat)


#: The ``ros.*`` settings that name a frame.
FRAME_KEYS = ('map_frame', 'camera_frame', 'tf_child_frame')


def node_settings(values: Mapping[str, Any]) -> NodeSettings:
    """Build the node settings from parameter values (``ros.*``; others ignored).

    :raises ConfigError: naming the first bad key.
    """
    kwargs = {}
    for spec in parameter_specs():
        if spec.core or spec.name not in values:
            continue
        value = _check_leaf(spec.leaf, values[spec.name])
        kwargs[spec.name[len(_PREFIX):]] = value
    settings = NodeSettings(**kwargs)
    gravity = gravity_vector(settings.gravity_in_camera)
    if camera_height(settings.camera_height) is not None and gravity is None:
        raise ConfigError(f'{_PREFIX}camera_height needs {_PREFIX}gravity_in_camera (the '
                          "height is measured along the map's up)")
    calibration_guess(settings.calibration_guess)
    camera_mount(settings.camera_in_base)
    if settings.map_reliability == 'best_effort' and settings.map_durability == 'transient_local':
        # DDS hands the samples a publisher keeps for late joiners to reliable readers only.
        raise ConfigError(f'{_PREFIX}map_reliability best_effort receives no map published '
                          f'before the node started: set {_PREFIX}map_durability to volatile '
                          '(a latched map server needs reliable)')
    for key in FRAME_KEYS:
        frame = getattr(settings, key)
        if frame != frame.strip() or any(c.isspace() for c in frame):
            # A frame id never holds a blank: one left from a copied value would be matched
            # against the clouds' frame ids, and published, as it stands.
            raise ConfigError(f'{_PREFIX}{key} {frame!r} holds a blank (frame ids have none)')
    child = settings.tf_child_frame.lstrip('/')
    if child and child == settings.map_frame.lstrip('/'):
        raise ConfigError(f'{_PREFIX}tf_child_frame must differ from {_PREFIX}map_frame, both '
                          f'are {child!r}')
    return settings


def gravity_vector(text: str) -> tuple[float, float, float] | None:
    """Parse ``ros.gravity_in_camera``: ``None`` when empty, else the unit direction.

    :raises ConfigError: unless three finite numbers of length at least 1e-9 (what the
        registrar takes as a direction).
    """
    if not text.strip():
        return None
    try:
        values = tuple(float(v) for v in text.split(','))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values) \
            or _norm(values) < 1e-9:
        raise ConfigError(f'{_PREFIX}gravity_in_camera must be "x,y,z" (three finite numbers, '
                          f'of length at least 1e-9) or empty, got {text!r}')
    return tuple(float(v) for v in unit_vector(np.array(values)))  # type: ignore[return-value]


def _norm(values) -> float:
    with np.errstate(over='ignore'):   # beyond 1e308: inf, large enough for a check
        return float(np.linalg.norm(values))



def calibration_guess(text: str) -> np.ndarray | None:
    """Parse ``ros.calibration_guess``: ``None`` when empty, else the (4, 4) transform.

    :raises ConfigError: unless seven finite numbers with a non-zero quaternion and a position
        within twice :data:`~cross_pcr_ros.core.geometry.MAX_REACH`.
    """
    return _pose_text(text, 'calibration_guess')


def camera_mount(text: str) -> np.ndarray | None:
    """Parse ``ros.camera_in_base``: ``None`` when empty, else the (4, 4) ``T_base_camera``.

    :raises ConfigError: as :func:`calibration_guess`.
    """
    return _pose_text(text, 'camera_in_base')


def _pose_text(text: str, key: str) -> np.ndarray | None:
    """``"x,y,z,qx,qy,qz,qw"`` as a (4, 4) transform, None for an empty text; the error names
    ``ros.<key>``."""
    if not text.strip():
        return None
    try:
        values = [float(v) for v in text.split(',')]
    except ValueError:
        values = []
    T = pose_matrix(values[:3], values[3:]) if len(values) == 7 else None
    if T is None:
        raise ConfigError(f'{_PREFIX}{key} must be "x,y,z,qx,qy,qz,qw" (seven '
                          f'finite numbers, a non-zero quaternion, a position within '
                          f'{2 * MAX_REACH:g} m) or empty, got {text!r}')
    return T


def pose_matrix(position, quaternion) -> np.ndarray | None:
    """(4, 4) pose from a position (3,) [m] and an (x, y, z, w) quaternion (normalised here).

    :returns: None when a value is not finite, the quaternion is zero, or the position lies
        further than twice :data:`~cross_pcr_ros.core.geometry.MAX_REACH` along an axis (the
        core refuses such a transform: no two frames on Earth are that far apart).
    """
    from scipy.spatial.transform import Rotation

    t = np.asarray(position, dtype=np.float64).reshape(3)
    q = np.asarray(quaternion, dtype=np.float64).reshape(4)
    if (not (np.isfinite(t).all() and np.isfinite(q).all()) or np.abs(t).max() > 2 * MAX_REACH
            or _norm(q) < 1e-9):
        return None
    q = unit_vector(q)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = t
    return T


def camera_height(text: str) -> float | None:
    """Parse ``ros.camera_height``: ``None`` when empty.

    :raises ConfigError: unless one finite number.
    """
    if not text.strip():
        return None
    try:
        value = float(text)
    except ValueError:
        value = float('nan')
    if not math.isfinite(value):
        raise ConfigError(f'{_PREFIX}camera_height must be a finite number [m] or empty, got '
                          f'{text!r}')
    return value


#: Keys whose change a learned checkpoint may not suit (its pyramid depth and voxel).
LEARNED_PYRAMID_KEYS = frozenset({'features.backend', 'features.checkpoint',
                                  'features.scale_to_checkpoint', 'pyramid.num_levels',
                                  'pyramid.voxel_size'})


def validate_parameters(changes: Mapping[str, Any], current: Mapping[str, Any]) -> str | None:
    """Check a batch of parameter changes against the current values.

    :param changes: ``{name: new value}``.
    :param current: ``{name: value}`` of the parameters declared so far.
    :returns: ``None`` when the batch is valid, else the reason naming the parameter.
    """
    merged = {**current, **changes}
    try:
        if any(spec.core and spec.name in changes for spec in parameter_specs()):
            config = core_config(merged)
            checkpoint = config.features.checkpoint
            if 'features.checkpoint' in changes and checkpoint and \
                    config.features.backend == 'learned' and \
                    not os.path.isfile(os.path.expanduser(checkpoint)):
                return f'features.checkpoint: no such file {checkpoint!r}'
            if config.features.backend == 'learned' and changes.keys() & LEARNED_PYRAMID_KEYS:
                # What the registrar refuses at its construction, refused here, not accepted
                # and then left unapplied.
                from ..model.extractor import check_config
                check_config(config.features, config.pyramid.num_levels,
                             config.pyramid.voxel_size)
        # All node keys: some are checked together (ros.camera_height needs a gravity).
        node_settings({k: v for k, v in merged.items() if k.startswith(_PREFIX)})
    except ConfigError as exc:
        return str(exc)
    except Exception as exc:  # noqa: BLE001 - a refusal, never an exception in rclpy's service
        return f'invalid parameters ({type(exc).__name__}: {exc})'
    return None


def declare_parameters(node: Node) -> Callable[[list[Parameter]], SetParametersResult]:
    """Declare every parameter on ``node`` with its descriptor and install the validator.

    Values come from the node's overrides (``--params-file``, ``-p``) and default to the
    config defaults. Once all are declared they are checked together, so a bad value in a
    parameter file fails the node's start with the reason; the installed validator checks
    every later change.

    :returns: the installed set-parameters callback.
    :raises rclpy.exceptions.InvalidParameterValueException: on a bad override.
    """
    declaring = True

    def on_set(params: list[Parameter]) -> SetParametersResult:
        if declaring:
            # rclpy declares one parameter at a time: the keys checked together would meet
            # the defaults of those declared after them, not their overrides (a valid file
            # refused). All of them are checked at once below.
            return SetParametersResult(successful=True)
        changes = {p.name: p.value for p in params}
        current = {name: node.get_parameter(name).value for name in names
                   if node.has_parameter(name)}
        reason = validate_parameters(changes, current)
        return SetParametersResult(successful=reason is None, reason=reason or '')

    specs = parameter_specs()
    names = [spec.name for spec in specs]
    node.add_on_set_parameters_callback(on_set)
    node.declare_parameters('', [(spec.name, spec.leaf.default, spec.descriptor())
                                 for spec in specs])
    declaring = False
    values = parameter_values(node, names)
    reason = validate_parameters(values, {})
    if reason is not None:
        # The first parameter the reason names (or the file as a whole) and its value; of
        # names found at one place, the longest (ros.map_frame inside ros.map_frame_id).
        name = min((n for n in names if n in reason),
                   key=lambda n: (reason.index(n), -len(n)), default='parameters')
        raise InvalidParameterValueException(name, values.get(name, ''), reason)
    return on_set


def parameter_values(node: Node, names: Iterable[str] | None = None) -> dict[str, Any]:
    """Current ``{name: value}`` of the declared parameters (all when ``names`` is None)."""
    names = [spec.name for spec in parameter_specs()] if names is None else list(names)
    return {p.name: p.value for p in node.get_parameters(names)}


def render_yaml(node_name: str = '/**') -> str:
    """Parameter file with every parameter at its default and its description as a comment.

    The output is what ``config/registrar.yaml`` ships (``python -m cross_pcr_ros.ros.params``
    prints it). Its section is ``/**`` by default, which rcl gives to the node it is passed to
    whatever its name and namespace: a section named ``registrar`` would reach ``/registrar``
    only, and a node launched under a namespace (``/robot1/registrar``) would silently keep
    its declared defaults instead.
    """
    lines = [f'{node_name}:', '  ros__parameters:']
    section = None
    for spec in parameter_specs():
        parts = spec.name.split('.')
        if len(parts) > 2:
            raise ConfigError(f'parameter {spec.name} is nested too deep for render_yaml')
        if len(parts) == 2 and parts[0] != section:
            section = parts[0]
            lines.append(f'    {section}:')
        indent = '      ' if len(parts) == 2 else '    '
        if len(parts) == 1:
            section = None
        entry = f'{indent}{parts[-1]}: {_yaml_scalar(spec.leaf.default)}'
        comment = spec.leaf.describe() + (' (read-only)' if spec.read_only else '')
        lines.extend(_wrap_comment(indent, comment))
        lines.append(entry)
    return '\n'.join(lines) + '\n'


def _wrap_comment(indent: str, text: str, width: int = 99) -> list[str]:
    out, line = [], indent + '#'
    for word in text.split():
        if len(line) + 1 + len(word) > width and line != indent + '#':
            out.append(line)
            line = indent + '#'
        line += ' ' + word
    out.append(line)
    return out


def _yaml_scalar(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        text = repr(value)
        if 'e' in text and '.' not in text.split('e')[0]:
            mantissa, exponent = text.split('e')
            text = f'{mantissa}.0e{exponent}'
        return text
    if isinstance(value, int):
        return str(value)
    return "'" + str(value).replace("'", "''") + "'"


def _check_leaf(leaf: LeafSpec, value: Any) -> Any:
    kind = leaf.type
    if kind is float:
        # `ros2 param set ... 1e-2` reads the value as YAML 1.1, where it is a string; the
        # core settings take it the same way.
        value = yaml12_float(value)
    if not isinstance(value, bool) and isinstance(value, (int, float)):
        if kind is float and isinstance(value, int):
            value = float(value)   # a YAML or command-line 1 for a real number
        elif leaf.key in NUMERIC_TEXT:
            value = repr(float(value))   # an unquoted number for a number-or-empty text
    ok = (isinstance(value, bool) if kind is bool
          else isinstance(value, kind) and not isinstance(value, bool))
    if not ok:
        raise ConfigError(f'{leaf.key} must be a {kind.__name__}, got {value!r}')
    if kind is float and not math.isfinite(value):
        raise ConfigError(f'{leaf.key} must be finite, got {value!r}')
    if leaf.choices and value not in leaf.choices:
        raise ConfigError(f'{leaf.key} must be one of {", ".join(leaf.choices)}, got {value!r}')
    if leaf.low is not None and value < leaf.low:
        raise ConfigError(f'{leaf.key} must be >= {leaf.low:g}, got {value!r}')
    if leaf.high is not None and value > leaf.high:
        raise ConfigError(f'{leaf.key} must be <= {leaf.high:g}, got {value!r}')
    return value


if __name__ == '__main__':
    print(render_yaml(), end='')
