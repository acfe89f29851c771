"""Node parameters: the shipped YAML equals the declared defaults, descriptors, validation,
and the shipped Fast DDS profile and launch file."""

import ast
import math
from pathlib import Path
import sys
import types
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.parameter import Parameter
import yaml

from cross_pcr_ros.core import RegistrarConfig
from cross_pcr_ros.core.config import leaf_specs
from cross_pcr_ros.core.errors import ConfigError
from cross_pcr_ros.ros.params import (camera_height, core_config, declare_parameters,
                                      default_parameters, NODE_CORE_DEFAULTS,
                                      node_settings, NodeSettings, parameter_specs,
                                      parameter_values, render_yaml, validate_parameters)

ROOT = Path(__file__).resolve().parents[1]
YAML = ROOT / 'config' / 'registrar.yaml'
REGENERATE = 'regenerate it with: python -m cross_pcr_ros.ros.params > config/registrar.yaml'


def _flatten(tree, prefix=''):
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f'{prefix}{key}.'))
        else:
            out[prefix + key] = value
    return out


def _yaml_parameters() -> dict:
    data = yaml.safe_load(YAML.read_text())
    assert list(data) == ['/**'] and list(data['/**']) == ['ros__parameters']
    return _flatten(data['/**']['ros__parameters'])


@pytest.fixture
def node(new_domain_id):
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=new_domain_id())
    created = []

    def make(**overrides):
        n = rclpy.create_node('registrar', context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        created.append(n)
        declare_parameters(n)
        return n

    yield make
    for n in created:
        n.destroy_node()
    rclpy.try_shutdown(context=context)


def test_yaml_equals_declared_defaults_exactly():
    shipped = _yaml_parameters()
    defaults = default_parameters()
    assert list(shipped) == list(defaults), REGENERATE
    for key, value in defaults.items():
        assert shipped[key] == value and type(shipped[key]) is type(value), (key, REGENERATE)


def test_yaml_is_the_rendered_defaults_and_loads_as_the_default_config():
    assert YAML.read_text() == render_yaml(), REGENERATE
    node_defaults = RegistrarConfig().replace(**NODE_CORE_DEFAULTS)
    assert RegistrarConfig.from_yaml(YAML) == node_defaults
    assert core_config(_yaml_parameters()) == node_defaults
    assert node_settings(_yaml_parameters()) == NodeSettings()


def test_every_core_leaf_and_node_setting_is_a_parameter():
    names = [spec.name for spec in parameter_specs()]
    assert len(names) == len(set(names))
    assert [s.key for s in leaf_specs()] == [s.name for s in parameter_specs() if s.core]
    assert all(n.startswith('ros.') for s, n in zip(parameter_specs(), names) if not s.core)
    assert {'ros.map_file', 'ros.map_frame', 'ros.camera_frame', 'ros.map_durability',
            'ros.map_reliability', 'ros.publish_aligned_cloud', 'ros.max_frame_age'} <= set(names)


def test_live_node_declares_the_yaml_with_descriptors(node):
    n = node()
    declared = {name: n.get_parameter(name).value for name in default_parameters()}
    assert declared == _yaml_parameters()
    everything = set(n.list_parameters([], 0).names)  # what a parameter client lists
    assert everything - set(declared) <= {'use_sim_time', 'start_type_description_service'}

    voxel = n.describe_parameter('pyramid.voxel_size')
    assert 'Voxel size' in voxel.description and '[m]' in voxel.description
    assert voxel.floating_point_range[0].from_value == pytest.approx(1e-4)
    assert voxel.floating_point_range[0].to_value == pytest.approx(100.0)
    levels = n.describe_parameter('pyramid.num_levels')
    assert (levels.integer_range[0].from_value, levels.integer_range[0].to_value) == (2, 6)
    assert n.describe_parameter('features.backend').read_only
    assert n.describe_parameter('ros.map_durability').read_only
    assert 'volatile' in n.describe_parameter('ros.map_durability').additional_constraints
    assert not n.describe_parameter('acceptance.min_fitness').read_only


def test_overrides_reach_the_configs(node):
    n = node(**{'pyramid.voxel_size': 0.1, 'ros.map_frame': 'world', 'sparse.top_k': 1})
    values = parameter_values(n)
    assert core_config(values).pyramid.voxel_size == 0.1
    assert core_config(values).sparse.top_k == 1
    assert node_settings(values).map_frame == 'world'


def test_node_tracks_by_default_and_can_be_set_back(node):
    """The node's prior.mode default is track (the library's stays seed), declared, described
    and overridable; a core config built from partial values takes the node's default too."""
    assert RegistrarConfig().prior.mode == 'seed'
    n = node()
    assert n.get_parameter('prior.mode').value == 'track'
    assert core_config(parameter_values(n)).prior.mode == 'track'
    assert 'The node defaults to track' in n.describe_parameter('prior.mode').description
    assert core_config({'sparse.top_k': 1}).prior.mode == 'track'
    assert core_config({'prior.mode': 'seed'}).prior.mode == 'seed'
    n2 = node(**{'prior.mode': 'seed'})
    assert core_config(parameter_values(n2)).prior.mode == 'seed'


@pytest.mark.parametrize('name, value, reason', [
    ('pyramid.voxel_size', -1.0, 'out of range'),             # descriptor range
    ('sparse.second_order', 'maybe', 'sparse.second_order must be one of'),
    ('ros.camera_frame', 3, 'Wrong parameter type'),
    ('ros.map_frame', 'world', 'read-only'),
    ('ros.map_durability', 'durable', 'read-only'),
    ('features.device', 'cuda', 'read-only'),
    ('acceptance.min_fitness', 1.5, 'out of range'),
    ('ros.gravity_in_camera', '0,1', 'gravity_in_camera must be'),
    ('ros.camera_height', '1.2', 'camera_height needs ros.gravity_in_camera'),
    ('ros.camera_height', 'high', 'camera_height must be a finite number'),
    ('ros.camera_frame', ' camera ', "ros.camera_frame ' camera ' holds a blank"),
    ('ros.tf_child_frame', 'camera link', 'holds a blank'),
    ('ros.camera_in_base', '0.1,0,1.2', 'ros.camera_in_base must be "x,y,z,qx,qy,qz,qw"'),
    ('ros.camera_in_base', '0,0,0,0,0,0,0', 'a non-zero quaternion'),
])
def test_bad_changes_are_refused_with_a_reason(node, name, value, reason):
    n = node()
    before = n.get_parameter(name).value
    result = n.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful and reason in result.reason
    assert n.get_parameter(name).value == before


def test_good_change_is_applied(node):
    n = node()
    result = n.set_parameters([Parameter('acceptance.min_fitness', value=0.5)])[0]
    assert result.successful
    assert core_config(parameter_values(n)).acceptance.min_fitness == 0.5


def test_bad_override_fails_the_start(node):
    with pytest.raises(InvalidParameterValueException):
        node(**{'sparse.second_order': 'maybe'})
    # The error names the first parameter its reason names, with that parameter's value (it
    # named ros.gravity_in_camera, empty, for a camera height given without it).
    with pytest.raises(InvalidParameterValueException) as error:
        node(**{'ros.camera_height': '1.2'})
    assert '(1.2)' in str(error.value) and 'ros.camera_height needs' in str(error.value)
    with pytest.raises(InvalidParameterValueException, match="ros.map_frame ' map' holds a"):
        node(**{'ros.map_frame': ' map'})


def test_overrides_checked_together_are_checked_once_all_are_declared(node):
    """features.context_radius is declared before features.level: checked as it was
    declared, it met the default level 1 and refused a valid file (level 0 of 2 levels)."""
    n = node(**{'pyramid.num_levels': 2, 'features.level': 0, 'features.context_radius': 5.0})
    config = core_config(parameter_values(n))
    assert (config.pyramid.num_levels, config.features.level,
            config.features.context_radius) == (2, 0, 5.0)
    # Together invalid (no level coarser than 1 of 2): refused, and named.
    with pytest.raises(InvalidParameterValueException, match='features.context_radius'):
        node(**{'pyramid.num_levels': 2, 'features.level': 1, 'features.context_radius': 5.0})


def test_a_whole_real_number_for_an_integer_is_refused_by_the_node_and_the_core(tmp_path,
                                                                              node):
    """``top_k: 3.0`` in a parameter file: the node refuses a double for an integer parameter,
    so the core's reader (the CLI's ``--config`` and ``--set``) refuses it too; it used to take
    it as 3, and a file tuned offline then stopped the node at start-up."""
    with pytest.raises((InvalidParameterValueException, InvalidParameterTypeException)):
        node(**{'sparse.top_k': 3.0})
    path = tmp_path / 'p.yaml'
    path.write_text('registrar:\n  ros__parameters:\n    sparse:\n      top_k: 3.0\n')
    with pytest.raises(ConfigError, match=r'sparse.top_k must be an int, got 3.0 \(write 3'):
        RegistrarConfig.from_yaml(path)
    with pytest.raises(ConfigError, match='must be an int'):
        RegistrarConfig().replace(**{'sparse.top_k': np.float64(3.0)})
    path.write_text('registrar:\n  ros__parameters:\n    sparse:\n      top_k: 3\n')
    assert RegistrarConfig.from_yaml(path).sparse.top_k == 3
    node(**{'sparse.top_k': 3})


def test_validate_parameters_without_a_node():
    assert validate_parameters({'sparse.top_k': 2}, {}) is None
    # `ros2 param set` sends 1e-2 as a string (YAML 1.1): a number for the ros.* reals too.
    assert validate_parameters({'ros.max_frame_age': '1e-2'}, {}) is None
    assert 'ros.max_frame_age' in validate_parameters({'ros.max_frame_age': 'soon'}, {})
    assert 'sparse.top_k' in validate_parameters({'sparse.top_k': 0}, {})
    assert 'ros.max_frame_age' in validate_parameters({'ros.max_frame_age': -1.0}, {})
    assert 'ros.min_points' in validate_parameters({'ros.min_points': 1.5}, {})
    assert validate_parameters({'ros.gravity_in_camera': '0, 1, 0'}, {}) is None
    for bad in ('0,0,0', 'down', '1,nan,0', '1,2,3,4', '1e-12,0,0'):
        assert 'ros.gravity_in_camera' in validate_parameters({'ros.gravity_in_camera': bad}, {})
    # Components so large that their norm overflows: a direction all the same.
    assert validate_parameters({'ros.gravity_in_camera': '1e200,1e200,0'}, {}) is None
    from cross_pcr_ros.ros.params import gravity_vector
    assert gravity_vector('1e200,1e200,0') == pytest.approx((2 ** -0.5, 2 ** -0.5, 0.0))
    assert gravity_vector('0,9.81,0') == (0.0, 1.0, 0.0)
    # A height needs a gravity, given in the same batch or already set; each alone is checked.
    level = {'ros.gravity_in_camera': '0,1,0'}
    assert validate_parameters({'ros.camera_height': '1.2', **level}, {}) is None
    assert validate_parameters({'ros.camera_height': ' 0.85 '}, level) is None
    assert 'needs ros.gravity_in_camera' in validate_parameters({'ros.camera_height': '1.2'}, {})
    assert 'needs ros.gravity_in_camera' in validate_parameters(
        {'ros.gravity_in_camera': ''}, {'ros.camera_height': '1.2', **level})
    for bad in ('nan', 'inf', '1.2 m'):
        assert 'ros.camera_height must be' in validate_parameters({'ros.camera_height': bad},
                                                                  level)
    assert camera_height('') is None and camera_height('-0.25') == -0.25


# -- shipped transport profile and launch file ----------------------------------------------------
@pytest.mark.parametrize('name, addresses', [('fastdds_shm.xml', ['127.0.0.1']),
                                              ('fastdds_shm_network.xml', [])])
def test_fastdds_profile_is_shm_plus_udp(name, addresses):
    """The default: UDP on loopback only (this host); the network one: UDP everywhere."""
    ns = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(ROOT / 'config' / name).getroot()
    descriptors = {d.findtext('f:transport_id', namespaces=ns): d
                   for d in root.iterfind('.//f:transport_descriptor', ns)}
    types_ = {k: d.findtext('f:type', namespaces=ns) for k, d in descriptors.items()}
    assert sorted(types_.values()) == ['SHM', 'UDPv4']
    shm = next(d for d in descriptors.values() if d.findtext('f:type', namespaces=ns) == 'SHM')
    assert int(shm.findtext('f:segment_size', namespaces=ns)) >= 8 * 2 ** 20
    udp = next(d for d in descriptors.values() if d.findtext('f:type', namespaces=ns) == 'UDPv4')
    assert [a.text for a in udp.iterfind('.//f:address', ns)] == addresses
    participant = root.find('f:participant', ns)
    assert participant.get('is_default_profile') == 'true'
    assert participant.findtext('.//f:useBuiltinTransports', namespaces=ns) == 'false'
    used = [t.text for t in participant.iterfind('.//f:userTransports/f:transport_id', ns)]
    assert sorted(used) == sorted(descriptors)


class _Recorder:
    """Stand-in for a launch action class: records its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class _Argument:
    """Stand-in for LaunchConfiguration: performs to the value the test's context gives."""

    def __init__(self, name):
        self.name = name

    def perform(self, context):
        return context.get(self.name, '')

    def __eq__(self, other):
        return isinstance(other, _Argument) and other.name == self.name


def test_launch_file_builds_with_the_shipped_files(monkeypatch):
    source = (ROOT / 'launch' / 'registrar.launch.py').read_text()
    ast.parse(source)   # launch / launch_ros are not installable here: stub them
    stubs = {
        'launch': {'LaunchDescription': lambda actions: list(actions)},
        'launch.actions': {'DeclareLaunchArgument': _Recorder, 'OpaqueFunction': _Recorder},
        'launch.substitutions': {'LaunchConfiguration': _Argument},
        'launch_ros': {},
        'launch_ros.actions': {'Node': _Recorder},
        # a string parameter's value, marked as a string (launch_ros would read it as YAML)
        'launch_ros.parameter_descriptions': {
            'ParameterValue': lambda value, value_type: value if value_type is str
            else pytest.fail(value_type)},
        'ament_index_python': {},
        'ament_index_python.packages': {
            'get_package_share_directory': lambda pkg: str(ROOT) if pkg == 'cross_pcr_ros'
            else pytest.fail(pkg)},
    }
    for name, attrs in stubs.items():
        module = types.ModuleType(name)
        module.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, module)
    namespace: dict = {}
    exec(compile(source, 'registrar.launch.py', 'exec'), namespace)
    actions = namespace['generate_launch_description']()

    declared = {a.args[0]: a.kwargs['default_value'] for a in actions
                if isinstance(a, _Recorder) and 'default_value' in a.kwargs}
    assert declared['dds_profile'] == '' and declared['use_shm'] == 'true'
    assert declared['namespace'] == ''
    assert (ROOT / 'config' / 'fastdds_shm_network.xml').is_file()
    # No environment action (it would reach every later node of a launch file that includes
    # this one): the profile goes into the node's own environment, the one given, else the
    # one exported, else the shipped shared-memory profile; none with use_shm:=false.
    assert all(not a.args or a.args[0] != 'FASTRTPS_DEFAULT_PROFILES_FILE' for a in actions
               if isinstance(a, _Recorder))
    assert Path(declared['params_file']) == YAML
    (opaque,) = [a for a in actions if isinstance(a, _Recorder) and 'function' in a.kwargs]

    def node_for(**given):
        context = {**declared, **given}
        (node,) = opaque.kwargs['function'](context)
        assert node.kwargs['package'] == 'cross_pcr_ros'
        assert node.kwargs['executable'] == 'registrar' and node.kwargs['name'] == 'registrar'
        assert node.kwargs['parameters'][0] == _Argument('params_file')
        assert node.kwargs['namespace'] == _Argument('namespace')
        return node.kwargs['parameters'][1:]

    def environment(**given):
        (node,) = opaque.kwargs['function']({**declared, **given})
        return node.kwargs['additional_env']

    monkeypatch.delenv('FASTRTPS_DEFAULT_PROFILES_FILE', raising=False)
    shipped = str(ROOT / 'config' / 'fastdds_shm.xml')
    assert environment() == {'FASTRTPS_DEFAULT_PROFILES_FILE': shipped}
    assert environment(use_shm='false') is None and environment(use_shm='Off') is None
    # Given empty (forwarded from an including launch file's empty default): on, as by default.
    assert environment(use_shm='') == {'FASTRTPS_DEFAULT_PROFILES_FILE': shipped}
    # A boolean argument that is neither true nor false is refused, not read as false.
    for bad in ({'use_shm': 'ture'}, {'use_sim_time': 'enabled'}):
        with pytest.raises(ValueError, match='neither true nor false'):
            opaque.kwargs['function']({**declared, **bad})
    assert environment(dds_profile='/x/net.xml') == {'FASTRTPS_DEFAULT_PROFILES_FILE':
                                                     '/x/net.xml'}
    monkeypatch.setenv('FASTRTPS_DEFAULT_PROFILES_FILE', '/mine.xml')
    assert environment() == {'FASTRTPS_DEFAULT_PROFILES_FILE': '/mine.xml'}

    # By default the parameter file alone sets the parameters (its ros.mode, its map file).
    assert node_for() == []
    # An argument given overrides its parameter, with the parameter's type; the others stay.
    (overrides,) = node_for(mode='calibrate', map_frame='velodyne', map_durability='volatile',
                            map_reliability='best_effort', use_sim_time='true')
    assert overrides == {'ros.mode': 'calibrate', 'ros.map_frame': 'velodyne',
                         'ros.map_durability': 'volatile', 'ros.map_reliability': 'best_effort',
                         'use_sim_time': True}
    assert node_for(use_sim_time='on') == [{'use_sim_time': True}]
    assert node_for(use_sim_time='No') == [{'use_sim_time': False}]
    assert node_for(map_file='maps/office.pcd') == [{'ros.map_file': 'maps/office.pcd'}]
    # Given empty is given: the map message's own frame (the file's 'map' does not stay).
    assert node_for(map_frame='') == [{'ros.map_frame': ''}]
    # The others given empty (a launch file of one's own forwarding its empty defaults) are
    # not given: the parameter file's values stay.
    assert node_for(mode='', map_file='', use_sim_time='', calibration_file='') == []
    assert node_for(calibration_guess='0,0,0,0,0,0,1', calibration_file='x.yaml') == [
        {'ros.calibration_guess': '0,0,0,0,0,0,1', 'ros.calibration_file': 'x.yaml'}]
    # A string that YAML would read as a number or a boolean stays a string (the stub fails on
    # any other value_type).
    assert node_for(calibration_file='2024', map_frame='no') == [
        {'ros.calibration_file': '2024', 'ros.map_frame': 'no'}]
    # Every overridden parameter is one the node declares, with the shipped file's type.
    from cross_pcr_ros.ros.params import default_parameters

    defaults = default_parameters()
    for _, parameter, kind in namespace['OVERRIDES']:
        if parameter != 'use_sim_time':
            assert isinstance(defaults[parameter], kind), parameter


def test_a_best_effort_map_subscription_must_be_volatile():
    """DDS keeps a latched map for reliable readers only: best_effort with transient_local
    would wait for a map forever, without an incompatible-QoS event to say why."""
    from cross_pcr_ros.ros.params import node_settings

    with pytest.raises(ConfigError, match='set ros.map_durability to volatile'):
        node_settings({'ros.map_reliability': 'best_effort'})
    settings = node_settings({'ros.map_reliability': 'best_effort',
                              'ros.map_durability': 'volatile'})
    assert (settings.map_reliability, settings.map_durability) == ('best_effort', 'volatile')


def test_calibration_guess_is_parsed_or_refused():
    from scipy.spatial.transform import Rotation

    from cross_pcr_ros.ros.params import calibration_guess, node_settings

    assert calibration_guess('') is None
    T = calibration_guess('0.1, -0.2, 0.3, 0, 0, 0.7071068, 0.7071068')
    np.testing.assert_allclose(T[:3, 3], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(T[:3, :3], Rotation.from_euler('z', 90, degrees=True).as_matrix(),
                               atol=1e-6)
    for bad in ('1,2,3', '0,0,0,0,0,0,0', '0,0,0,0,0,0,nan', 'a,b,c,d,e,f,g',
                '1e300,0,0,0,0,0,1'):
        with pytest.raises(ConfigError, match='calibration_guess'):
            node_settings({'ros.calibration_guess': bad})
    # A quaternion whose norm overflows is still a rotation (it crashed the parameter service).
    huge = calibration_guess('0, 0, 0, 0, 0, 1e200, 1e200')
    np.testing.assert_allclose(huge[:3, :3], T[:3, :3], atol=1e-6)
    from cross_pcr_ros.ros.params import pose_matrix
    np.testing.assert_allclose(pose_matrix([0, 0, 0], [1e300, 0, 0, 0])[:3, :3],
                               np.diag([1.0, -1.0, -1.0]), atol=1e-12)


def _parameters_given(path, node_name, domain_id, names):
    """``{name: value}`` (None where not set) that a node named ``node_name`` takes from the
    parameter file ``path``, as rcl reads it."""
    context = rclpy.Context()
    rclpy.init(args=['--ros-args', '--params-file', str(path)], context=context,
               domain_id=domain_id)
    try:
        probe = rclpy.create_node(node_name, context=context,
                                  automatically_declare_parameters_from_overrides=True)
        values = {name: probe.get_parameter(name).value if probe.has_parameter(name) else None
                  for name in names}
        probe.destroy_node()
        return values
    finally:
        rclpy.try_shutdown(context=context)


@pytest.mark.parametrize('namespace', ['', 'robot1', 'robots/front'])
def test_shipped_file_reaches_the_node_in_any_namespace(tmp_path, new_domain_id, namespace):
    """rcl gives the shipped file's section to the registrar also under a namespace (a section
    named ``registrar`` reaches ``/registrar`` alone, and a namespaced node kept its declared
    defaults without a word). Checked on a copy of the file with two values changed, as a user
    edits it, against a node started the way ``Node(namespace=...)`` starts it."""
    data = yaml.safe_load(YAML.read_text())
    data['/**']['ros__parameters']['sparse']['top_k'] = 5
    data['/**']['ros__parameters']['pyramid']['voxel_size'] = 0.1
    path = tmp_path / 'mine.yaml'
    path.write_text(yaml.safe_dump(data))
    context = rclpy.Context()
    rclpy.init(args=['--ros-args', '--params-file', str(path)], context=context,
               domain_id=new_domain_id())
    try:
        n = rclpy.create_node('registrar', namespace=namespace, context=context)
        declare_parameters(n)
        assert n.get_fully_qualified_name() == f'/{namespace}/registrar'.replace('//', '/')
        values = parameter_values(n, ['sparse.top_k', 'pyramid.voxel_size'])
        assert values == {'sparse.top_k': 5, 'pyramid.voxel_size': 0.1}
        assert core_config(parameter_values(n)).sparse.top_k == 5
        n.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    # The core's reader of a parameter file takes the same section.
    assert RegistrarConfig.from_yaml(path).sparse.top_k == 5


def test_config_files_read_numbers_as_rcl_reads_a_parameter_file(tmp_path, new_domain_id):
    """The core's YAML reader against rcl itself: a node given the same file."""
    from cross_pcr_ros.core.config import yaml_load

    scalars = ['010', '-010', '08', '0', '+4', '0x1f', '-0x1f', '0o17', '0b101', '1:20',
               '1_000', '1e-2', '1.', '.5', '-.inf', '3', 'abc', 'true',
               # rcl's booleans, strtod's words and hexadecimal floats, its range errors
               # (kept as text), integers past int64 (floats), YAML's null words (text).
               'y', 'N', 'Off', 'inf', '-nan', 'Infinity', '0x1p3', '0X1.8P1', '1e400',
               '-1e400', '1e-400', '1e-310', '0x1p-1100', '9223372036854775807',
               '9223372036854775808', '-9223372036854775809', '0x8000000000000000', '~',
               'null', 'NULL', '2001-12-14', '"3"', "'y'", '1e', '.e5', '0x']
    path = tmp_path / 'p.yaml'
    path.write_text('probe:\n  ros__parameters:\n'
                    + ''.join(f'    p{i}: {text}\n' for i, text in enumerate(scalars)))
    given = _parameters_given(path, 'probe', new_domain_id(),
                              [f'p{i}' for i in range(len(scalars))])
    for i, text in enumerate(scalars):
        ros, ours = given[f'p{i}'], yaml_load(text)
        same = (type(ours), ours) == (type(ros), ros) or (
            isinstance(ros, float) and math.isnan(ros) and isinstance(ours, float)
            and math.isnan(ours))
        assert same, (text, ros, ours)


@pytest.mark.parametrize('text', [
    'registrar:\n  ros__parameters:\n    seed: 1\n/**/registrar:\n  ros__parameters:\n'
    '    seed: 2\n',
    '/*/registrar:\n  ros__parameters:\n    seed: 4\n',
    '/ns/**:\n  ros__parameters:\n    seed: 5\n',
    'registrar:\n  ros__parameters:\n    seed: 6\n/**:\n  ros__parameters:\n    seed: 7\n'
    '    sparse.top_k: 5\n',
    '/**:\n  ros__parameters:\n    seed: 8\nregistrar:\n  ros__parameters:\n    seed: 9\n',
    '/**/other:\n  ros__parameters:\n    seed: 10\n/**:\n  ros__parameters:\n    sparse:\n'
    '      top_k: 6\n',
])
def test_parameter_file_sections_apply_as_a_node_applies_them(tmp_path, new_domain_id, text):
    """Which sections of a parameter file reach the node, and in which order, against a node
    named registrar given the same file: the core's reader used to apply the node's own
    section last and to read /*/registrar and /ns/** as the node's."""
    path = tmp_path / 'p.yaml'
    path.write_text(text)
    ros = _parameters_given(path, 'registrar', new_domain_id(), ('seed', 'sparse.top_k'))
    config = RegistrarConfig.from_yaml(path)
    defaults = RegistrarConfig()
    ours = {'seed': config.seed if config.seed != defaults.seed else None,
            'sparse.top_k': (config.sparse.top_k if config.sparse.top_k != defaults.sparse.top_k
                             else None)}
    assert ours == ros


def test_a_learned_checkpoint_refuses_a_pyramid_it_does_not_suit(node):
    """The registrar refuses, when it is built, a pyramid the checkpoint was not trained
    with: the change was accepted and then left unapplied (blocking every later change); it is
    refused with the reason now. One it suits is taken."""
    n = node(**{'features.backend': 'learned'})
    result = n.set_parameters([Parameter('pyramid.num_levels', value=4)])[0]
    assert not result.successful and 'trained with 3 levels' in result.reason, result.reason
    assert n.get_parameter('pyramid.num_levels').value == 3
    result = n.set_parameters([Parameter('pyramid.voxel_size', value=0.1)])[0]
    assert result.successful   # features.scale_to_checkpoint is on by default
    result = n.set_parameters([Parameter('features.scale_to_checkpoint', value=False)])[0]
    assert not result.successful and 'voxel_size' in result.reason, result.reason
