"""Only ``cross_pcr_ros.ros`` may import rclpy or ROS message packages.

Each check runs in a fresh interpreter and looks at ``sys.modules`` after every import, so the
first module that drags ROS in is named.
"""

import json
import os
from pathlib import Path
import subprocess
import sys

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / 'cross_pcr_ros'

_PROBE = r"""
import importlib, json, sys

def ros_modules():
    found = set()
    for name in list(sys.modules):
        top = name.split('.')[0]
        if (top in {'rclpy', 'rcl_interfaces', 'builtin_interfaces', 'rpyutils', 'tf2_ros',
                    'launch', 'launch_ros', 'message_filters', 'ament_index_python'}
                or top.startswith('rosidl')
                or top.endswith(('_msgs', '_srvs', '_interfaces'))):
            found.add(top)
    return sorted(found)

report = {}
for module in sys.argv[1:]:
    before = set(ros_modules())
    try:
        importlib.import_module(module)
    except Exception as exc:
        report[module] = {'error': f'{type(exc).__name__}: {exc}'}
        continue
    report[module] = {'new': sorted(set(ros_modules()) - before)}
print(json.dumps(report))
"""


def _modules(include_ros: bool) -> list[str]:
    names = []
    for path in sorted(PACKAGE.rglob('*.py')):
        rel = path.relative_to(ROOT).with_suffix('')
        parts = list(rel.parts)
        if parts[-1] == '__main__':      # importing it would run it
            continue
        if parts[-1] == '__init__':
            parts = parts[:-1]
        if (len(parts) > 1 and parts[1] == 'ros') != include_ros:
            continue
        names.append('.'.join(parts))
    return names


def _probe(modules: list[str]) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
    out = subprocess.run([sys.executable, '-c', _PROBE, *modules], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_nothing_outside_ros_imports_rclpy_or_messages():
    modules = _modules(include_ros=False)
    assert 'cross_pcr_ros' in modules and 'cross_pcr_ros.core.registrar' in modules
    report = _probe(modules)
    errors = {m: r['error'] for m, r in report.items() if 'error' in r}
    assert not errors, f'modules that fail to import: {errors}'
    offenders = {m: r['new'] for m, r in report.items() if r['new']}
    assert not offenders, f'modules outside cross_pcr_ros.ros importing ROS: {offenders}'


def test_probe_detects_ros_imports():
    modules = _modules(include_ros=True)
    assert 'cross_pcr_ros.ros.node' in modules
    report = _probe(['cross_pcr_ros.ros.node'])
    assert {'rclpy', 'sensor_msgs'} <= set(report['cross_pcr_ros.ros.node']['new'])
