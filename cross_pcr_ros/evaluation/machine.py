"""Facts about the machine and the checkout that every benchmark report states."""

from __future__ import annotations

import importlib.metadata
import os
import platform
from pathlib import Path
import subprocess


def source_revision() -> str | None:
    """``git describe --always --dirty`` of the package's checkout, ``None`` outside one."""
    repo = Path(__file__).resolve().parents[2]
    try:
        done = subprocess.run(['git', 'describe', '--always', '--dirty', '--abbrev=12'],
                              cwd=repo, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return (done.stdout.strip() or None) if done.returncode == 0 else None


def load_average() -> list[float] | None:
    """1, 5 and 15 minute load averages, ``None`` where unknown."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def cpu_model() -> str:
    """The CPU's model name."""
    try:
        with open('/proc/cpuinfo') as info:
            for line in info:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or 'unknown CPU'


def version(package: str) -> str:
    """Installed version of a distribution, ``'not installed'`` when missing."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        if package == 'cross_pcr_ros':
            from .. import __version__
            return __version__
        return 'not installed'
