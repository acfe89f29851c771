"""Per-point input features of the network.

``ones`` (the paper's choice) leaves all geometry to the KPConv encoder. ``fpfh`` gives each dense
point a one and the sign-invariant FPFH of the handcrafted backend
(:class:`~cross_pcr_ros.core.features.SignInvariantFPFH`, its default radii: normals within 6
voxels, descriptors within 16 voxels on level 1, at most 300 neighbours), so the encoder starts
from a rotation-invariant local descriptor and the attention backbone adds the context that
tells repeated structures apart. Both training and inference compute the inputs here, from the
levels alone, so they always agree.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..core.config import FeatureConfig
from ..core.features import FeatureInput, NUM_BINS, SignInvariantFPFH
from ..core.pointcloud import estimate_normals

#: ``ModelConfig.input_features`` choices.
INPUT_FEATURES = ('ones', 'fpfh')
#: Width of the FPFH descriptor.
FPFH_DIM = 3 * NUM_BINS
#: The handcrafted settings the ``fpfh`` inputs use (fixed: a checkpoint depends on them).
FPFH_SETTINGS = FeatureConfig()


def same_normals(config: FeatureConfig) -> bool:
    """Whether a registrar with this feature config estimates the normals the inputs use."""
    return (config.normal_radius == FPFH_SETTINGS.normal_radius
            and config.max_neighbors == FPFH_SETTINGS.max_neighbors)


def input_features(levels: Sequence[np.ndarray], kind: str, voxel_size: float, *,
                   normals: np.ndarray | None = None) -> np.ndarray | None:
    """Input features of a cloud's dense points.

    :param levels: pyramid levels, densest first, (N_l, 3) [m].
    :param kind: one of :data:`INPUT_FEATURES`.
    :param voxel_size: dense voxel [m].
    :param normals: (N_0, 3) normals of the dense level made with the settings of
        :data:`FPFH_SETTINGS` (the registrar's defaults), to skip estimating them again;
        ``None`` = estimate them here.
    :returns: ``None`` for ``ones`` (the model makes them), else (N_0, 1 + 33) float32: a one
        and the L2-normalised FPFH of each dense point. Rotation invariant.
    :raises ValueError: on an unknown ``kind``.
    """
    if kind == 'ones':
        return None
    if kind != 'fpfh':
        raise ValueError(f'input features: one of {INPUT_FEATURES}, got {kind!r}')
    levels = tuple(np.ascontiguousarray(p, dtype=np.float32) for p in levels)
    settings = FPFH_SETTINGS
    if normals is None:
        normals, _ = estimate_normals(levels[0], settings.normal_radius * voxel_size,
                                      max_neighbors=settings.max_neighbors)
    feats = SignInvariantFPFH(settings).encode(
        FeatureInput(levels=levels, normals=normals, voxel_size=voxel_size)).dense
    return np.hstack([np.ones((len(feats), 1), np.float32), feats]).astype(np.float32)
