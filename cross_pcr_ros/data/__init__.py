"""Data: point cloud and transform files, synthetic cross-source scenes.

The file readers and writers need only numpy. The synthetic scene and sensor simulation lives in
:mod:`cross_pcr_ros.data.synthetic` and needs Open3D; its public names are also reachable here,
imported on first access, so importing this package stays fast.
"""

import importlib

from .fields import PointCloudFields
from .io import (
    check_rigid,
    POINT_CLOUD_EXTENSIONS,
    read_point_cloud,
    read_point_cloud_fields,
    read_transform,
    write_point_cloud,
    write_transform,
)

_SYNTHETIC = ('make_room', 'simulate_lidar_map', 'simulate_depth_camera', 'simulate_sfm_like',
              'make_cross_source_pair', 'make_well_posed_pair', 'SyntheticPair')

__all__ = [
    'POINT_CLOUD_EXTENSIONS',
    'PointCloudFields',
    'check_rigid',
    'read_point_cloud',
    'read_point_cloud_fields',
    'read_transform',
    'write_point_cloud',
    'write_transform',
    *_SYNTHETIC,
]


def __getattr__(name):
    if name in _SYNTHETIC:
        return getattr(importlib.import_module('.synthetic', __name__), name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
