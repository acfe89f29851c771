"""ROS-free Cross-PCR registration core.

Typical use::

    from cross_pcr_ros.core import Registrar, RegistrarConfig

    registrar = Registrar(RegistrarConfig())
    result = registrar.register(source_points, target_points)
    print(result.T_target_source, result.accepted, result.reason)

Staged use (prepare the map once, register many frames)::

    map_cloud = registrar.prepare(map_points)
    for frame in frames:
        result = registrar.register(frame, map_cloud)

Large maps (millions of points): crop around where the pose guess puts the frame with
:class:`LocalMap`::

    local = LocalMap(map_points, registrar, radius=5.0)
    middle = crop_centre(guess, frame)   # where the guess puts the frame's median point
    result = registrar.register(frame, local.around(middle), init_T_target_source=guess)
"""

from .config import RegistrarConfig
from .errors import (ConfigError, CrossPCRError, InputError, MissingDependencyError,
                     RegistrationError)
from .localmap import crop_centre, LocalMap, MapIndex
from .registrar import PreparedCloud, Registrar, register
from .result import RegistrationResult

__all__ = [
    'ConfigError', 'CrossPCRError', 'InputError', 'LocalMap', 'MapIndex', 'crop_centre',
    'MissingDependencyError', 'PreparedCloud', 'Registrar', 'RegistrarConfig',
    'RegistrationError', 'RegistrationResult', 'register',
]
