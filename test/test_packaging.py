"""The ROS package as a Jazzy workspace sees it: what ``colcon build`` installs, and whether
``package.xml`` declares every package the code imports at run time."""

import ast
import os
from pathlib import Path
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / 'cross_pcr_ros'
#: Third-party modules the code may import without a package.xml entry: optional, imported
#: where they are used and guarded (rosdep has no Ubuntu 24.04 package for them; see the
#: comment in package.xml), or needed by the benchmarks and the trainer only.
OPTIONAL = {'open3d', 'torch', 'matplotlib'}
#: rosdep keys of the Python modules that are not ROS packages.
PYTHON_KEYS = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml'}


def _imported_modules() -> set[str]:
    """Top-level names of every non-standard module imported anywhere in the package."""
    found = set()
    for path in PACKAGE.rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            found.update(name.split('.')[0] for name in names)
    return {name for name in found
            if name not in sys.stdlib_module_names and name != 'cross_pcr_ros'}


def _exec_depends() -> set[str]:
    root = ET.parse(ROOT / 'package.xml').getroot()
    return {e.text.strip() for e in root.iter() if e.tag in ('exec_depend', 'depend')}


def test_package_xml_declares_every_runtime_import():
    declared = _exec_depends()
    modules = _imported_modules()
    # The ROS packages the node imports: rclpy, the message packages, the ament index.
    assert {'rclpy', 'sensor_msgs', 'tf2_msgs', 'rcl_interfaces'} <= modules
    missing = sorted(PYTHON_KEYS.get(m, m) for m in modules - OPTIONAL
                     if PYTHON_KEYS.get(m, m) not in declared)
    assert not missing, f'package.xml lacks <exec_depend> for {missing}'
    # No rosdep key that Jazzy's Ubuntu cannot resolve (pip keys stop `rosdep install`).
    assert not [d for d in declared if d.endswith('-pip') or d == 'python3-torch']


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory):
    """The package built by colcon (from PyPI, as in this environment) into a fresh install
    folder, from a copy of what the repository tracks."""
    colcon = Path(sys.executable).parent / 'colcon'
    if not colcon.exists():
        pytest.skip('colcon is not installed (make venv installs colcon-common-extensions)')
    workspace = tmp_path_factory.mktemp('ws')
    source = workspace / 'src' / 'cross_pcr_ros'
    try:
        tracked = subprocess.run(['git', 'ls-files', '-z'], cwd=ROOT, capture_output=True,
                                 check=True).stdout.decode().split('\0')
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f'not a git checkout, or git is missing ({exc}): no list of tracked files')
    for name in filter(None, tracked):
        if name.startswith(('.ci/', 'docs/', 'test/')) or not (ROOT / name).is_file():
            continue
        target = source / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, target)
    env = {k: v for k, v in os.environ.items() if not k.startswith(('AMENT_', 'COLCON_'))}
    result = subprocess.run([str(colcon), 'build', '--packages-select', 'cross_pcr_ros'],
                            cwd=workspace, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return workspace / 'install' / 'cross_pcr_ros'


def test_colcon_build_installs_what_ros2_run_and_launch_use(colcon_install):
    # `ros2 run cross_pcr_ros registrar` looks in lib/<package>; `ros2 launch` and the node's
    # defaults in share/<package>; `ros2 pkg` in the ament index.
    executable = colcon_install / 'lib' / 'cross_pcr_ros' / 'registrar'
    assert executable.is_file() and os.access(executable, os.X_OK)
    assert "'console_scripts', 'registrar'" in executable.read_text().replace("','", "', '")
    (entry_points,) = colcon_install.glob('lib/python3*/site-packages/cross_pcr_ros-*/'
                                          'entry_points.txt')
    assert 'registrar = cross_pcr_ros.ros.node:main' in entry_points.read_text()
    # The installed package is the source's (the node module among it).
    (installed,) = colcon_install.glob('lib/python3*/site-packages/cross_pcr_ros/ros/node.py')
    assert installed.read_bytes() == (PACKAGE / 'ros' / 'node.py').read_bytes()
    share = colcon_install / 'share' / 'cross_pcr_ros'
    for name in ('package.xml', 'LICENSE', 'config/registrar.yaml', 'config/fastdds_shm.xml',
                 'config/fastdds_shm_network.xml',
                 'launch/registrar.launch.py'):
        assert (share / name).read_bytes() == (ROOT / name).read_bytes(), name
    marker = colcon_install / 'share' / 'ament_index' / 'resource_index' / 'packages'
    assert (marker / 'cross_pcr_ros').is_file()
    assert (colcon_install / 'lib' / 'cross_pcr_ros' / 'cross-pcr').is_file()

