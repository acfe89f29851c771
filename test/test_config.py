"""Config tree: construction, validation, dotted keys, YAML."""

import dataclasses

import pytest

from cross_pcr_ros.core import ConfigError, RegistrarConfig
from cross_pcr_ros.core.config import leaf_specs


@pytest.mark.parametrize('device', ['auto', 'cpu', 'cpu:0', 'cuda', 'cuda:0', 'cuda:12'])
def test_every_device_form_is_taken(device):
    assert RegistrarConfig.from_flat({'features.device': device}).features.device == device


def test_round_trip_and_flat_keys():
    cfg = RegistrarConfig()
    assert RegistrarConfig.from_dict(cfg.to_dict()) == cfg
    assert RegistrarConfig.from_flat(cfg.flat()) == cfg
    assert cfg.flat()['pyramid.voxel_size'] == 0.05


def test_replace_with_dotted_keys_and_frozen():
    cfg = RegistrarConfig().replace(**{'sparse.top_k': 1, 'dense.enabled': False})
    assert cfg.sparse.top_k == 1 and cfg.dense.enabled is False
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.sparse.top_k = 3


@pytest.mark.parametrize('key, value, message', [
    ('sparse.nope', 1, 'sparse.nope'),
    ('pyramid.voxel_size', -1.0, 'pyramid.voxel_size'),
    ('sparse.second_order', 'maybe', 'one of'),
    ('dense.enabled', 'yes', 'bool'),
    ('sparse.top_k', 2.5, 'int'),
    ('bogus', 1, 'bogus'),
    ('features.device', 'gpu', "features.device: 'gpu' is not one of its forms"),
    ('features.device', 'cuda:x', 'features.device'),
    ('features.device', '', 'features.device'),
])
def test_bad_values_name_their_key(key, value, message):
    with pytest.raises(ConfigError, match=message):
        RegistrarConfig.from_flat({key: value})


def test_yaml_plain_and_ros_forms(tmp_path):
    plain = tmp_path / 'plain.yaml'
    plain.write_text('pyramid:\n  voxel_size: 0.1\nsparse:\n  top_k: 2\n')
    cfg = RegistrarConfig.from_yaml(plain)
    assert cfg.pyramid.voxel_size == 0.1 and cfg.sparse.top_k == 2
    ros = tmp_path / 'ros.yaml'
    ros.write_text('registrar:\n  ros__parameters:\n    ros:\n      map_frame: map\n'
                   '    pyramid.voxel_size: 0.2\n')
    assert RegistrarConfig.from_yaml(ros).pyramid.voxel_size == 0.2


def test_every_leaf_is_documented_and_ros_typed():
    specs = list(leaf_specs())
    assert len(specs) == len(RegistrarConfig().flat())
    for spec in specs:
        assert spec.doc, spec.key
        assert spec.type in (bool, int, float, str), spec.key
        if spec.choices:
            assert spec.default in spec.choices


def test_ros_parameter_files_merge_wildcard_and_node_sections(tmp_path):
    """ROS applies the /** section and then the node's own; a namespaced node (ns: node:) is
    read as well; sections of two different nodes are refused, not half read."""
    path = tmp_path / 'params.yaml'
    path.write_text('/**:\n  ros__parameters:\n    seed: 3\n    sparse:\n      top_k: 4\n'
                    'registrar:\n  ros__parameters:\n    sparse:\n      top_k: 2\n')
    config = RegistrarConfig.from_yaml(path)
    assert (config.seed, config.sparse.top_k) == (3, 2)
    path.write_text('robot:\n  registrar:\n    ros__parameters:\n      sparse.top_k: 5\n')
    assert RegistrarConfig.from_yaml(path).sparse.top_k == 5
    # Sections apply in file order, as a node applies them (test_params checks a real one);
    # another node's wildcard section is not read, this node's is.
    path.write_text('registrar:\n  ros__parameters:\n    seed: 7\n'
                    '/**:\n  ros__parameters:\n    seed: 3\n    sparse.top_k: 4\n'
                    '/**/other:\n  ros__parameters:\n    no_such_key: 1\n'
                    '/**/registrar:\n  ros__parameters:\n    sparse.top_k: 6\n')
    config = RegistrarConfig.from_yaml(path)
    assert (config.seed, config.sparse.top_k) == (3, 6)
    path.write_text('registrar:\n  ros__parameters:\n    seed: 1\n'
                    'other:\n  ros__parameters:\n    seed: 2\n')
    with pytest.raises(ConfigError, match='several nodes'):
        RegistrarConfig.from_yaml(path)
    # Another node's section alone was read as the registrar's, and the registrar's own
    # wildcard section dropped.
    for text in ('camera_driver:\n  ros__parameters:\n    sparse.top_k: 7\n',
                 '/ns/camera_driver:\n  ros__parameters:\n    sparse.top_k: 7\n'
                 '/**/registrar:\n  ros__parameters:\n    sparse.num_keys: 50\n'):
        path.write_text(text)
        with pytest.raises(ConfigError, match='camera_driver, not of the registrar'):
            RegistrarConfig.from_yaml(path)


def test_ros_parameter_files_may_set_rclpy_parameters_for_every_node(tmp_path):
    """use_sim_time and the like are rclpy's, which a /** section often sets for all nodes."""
    path = tmp_path / 'params.yaml'
    path.write_text('/**:\n  ros__parameters:\n    use_sim_time: true\n    seed: 3\n'
                    'registrar:\n  ros__parameters:\n    start_type_description_service: false\n'
                    '    qos_overrides:\n      /map:\n        subscription:\n'
                    '          reliability: reliable\n')
    assert RegistrarConfig.from_yaml(path).seed == 3
    path.write_text('use_sim_time: true\n')   # a plain core file has no such key
    with pytest.raises(ConfigError, match='unknown config key use_sim_time'):
        RegistrarConfig.from_yaml(path)


def test_config_files_read_numbers_as_ros_does(tmp_path):
    """As rcl reads a parameter file (checked against a node given one): 1:20 is not base 60
    and 1_000 not a thousand; 010 is octal and 0x4 hexadecimal, as C's strtol reads them."""
    path = tmp_path / 'c.yaml'
    path.write_text('seed: 010\nsparse:\n  top_k: 0x4\n')
    config = RegistrarConfig.from_yaml(path)
    assert (config.seed, config.sparse.top_k) == (8, 4)
    path.write_text('seed: 1_000\n')
    with pytest.raises(ConfigError, match='seed'):
        RegistrarConfig.from_yaml(path)
    path.write_text('seed: 1:20\n')
    with pytest.raises(ConfigError, match='seed'):
        RegistrarConfig.from_yaml(path)


def test_odd_keys_and_values_are_config_errors_or_taken():
    import numpy as np
    with pytest.raises(ConfigError, match='unknown config key'):
        RegistrarConfig.from_dict({1: 2, 'x': 3})
    assert RegistrarConfig.from_dict({'sparse': {'mutual': np.True_}}).sparse.mutual is True
    with pytest.raises(ConfigError, match='must exceed pyramid.min_range'):
        RegistrarConfig().replace(**{'pyramid.min_range': 5.0, 'pyramid.max_range': 1.0})
    assert RegistrarConfig().replace(**{'pyramid.min_range': 5.0}).pyramid.max_range == 0.0
    # A descriptor level the pyramid does not have (it was taken as the last one, silently),
    # and a context descriptor with no coarser level left.
    with pytest.raises(ConfigError, match='features.level .5. must be at most'):
        RegistrarConfig().replace(**{'features.level': 5})
    with pytest.raises(ConfigError, match='features.context_radius needs a level coarser'):
        RegistrarConfig().replace(**{'features.level': 2, 'features.context_radius': 24.0})
    assert RegistrarConfig().replace(**{'features.level': 2}).features.level == 2
    assert RegistrarConfig().replace(**{'features.context_radius': 24.0}).features.level == 1
    with pytest.raises(ConfigError, match='sparse.max_candidates must be <='):
        RegistrarConfig().replace(**{'sparse.max_candidates': 50_000})


def test_a_word_a_parameter_file_reads_as_a_boolean_is_refused_with_the_way_out(tmp_path):
    """off is a boolean to rcl and to this reader alike (dense.second_order has a mode 'off'):
    the refusal says to quote it, and quoted it is taken."""
    path = tmp_path / 'c.yaml'
    path.write_text('dense:\n  second_order: off\n')
    with pytest.raises(ConfigError, match="quote the word, 'off'"):
        RegistrarConfig.from_yaml(path)
    path.write_text("dense:\n  second_order: 'off'\n")
    assert RegistrarConfig.from_yaml(path).dense.second_order == 'off'


def test_an_integer_beyond_the_float_range_is_a_config_error():
    with pytest.raises(ConfigError, match='pyramid.voxel_size must be finite'):
        RegistrarConfig.from_flat({'pyramid.voxel_size': 10**400})
    with pytest.raises(ConfigError, match='prior.translation_radius must be finite'):
        RegistrarConfig().replace(**{'prior.translation_radius': 10**400})
