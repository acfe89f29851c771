"""Per-cloud encoders: the density-robust encoder (DRE) and the plain KPConv-FPN ablation.

Both map a :class:`~cross_pcr_ros.model.pyramid.PyramidTensors` and (N_0, C_in) input features
to dense-level features (N_0, dense_dim) through a KPConv decoder, and sparse-level features
(N_{L-1}, widths[-1]).

Mapping to the paper: it uses four levels {P, P~, P-, P^} with multi-density blocks (MDB) on
P, P~, P- and a strided KPConv after each. The core hands us only P~ (dense), P- and P^
(sparse), so with ``L`` levels the MDBs run on every level 0..L-1 and each but the last is
followed by the strided KPConv to the next level: three MDBs for the default three levels.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

from .kpconv import (ConvBlock, Neighborhood, ResidualBlock, UnaryBlock, interpolate,
                     nearest_upsample)
from .pyramid import PyramidTensors

if TYPE_CHECKING:
    from .network import ModelConfig


class _Geometry:
    """Neighbourhoods of one pyramid for one forward pass (influences cached per table)."""

    def __init__(self, pyr: PyramidTensors) -> None:
        self.pyr = pyr
        pts = pyr.points
        self.level = [Neighborhood(p, p, n) for p, n in zip(pts, pyr.neighbors)]
        self.down = [Neighborhood(pts[i + 1], pts[i], n) for i, n in enumerate(pyr.subsampling)]
        self.sparser = [Neighborhood(p, p[s], n)
                        for p, s, n in zip(pts, pyr.fps_indices, pyr.fps_neighbors)]


class _EncoderBase(nn.Module):
    """Shared radii, the stem, strided blocks and the FPN decoder."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.widths = tuple(int(w) for w in config.widths)
        self.groups = config.norm_groups
        self.kernel = dict(kernel_size=config.kernel_size, kernel_extent=config.kernel_extent)
        self.radii = [config.radius_factor * config.voxel_size * 2 ** level
                      for level in range(len(self.widths))]
        self.sigma_factor = config.sigma_factor
        self.sparse_scale = config.sparse_radius_scale
        stem = max(self.widths[0] // 2, 8)
        self.stem = ConvBlock(config.input_dim, stem, self.groups, **self._geom(0))
        self.stem_dim = stem
        # Strided KPConv l -> l+1 (radius of the finer level, as in KPConv).
        self.down = nn.ModuleList(
            ResidualBlock(self.widths[level], self.widths[level], self.groups, strided=True,
                          **self._geom(level))
            for level in range(len(self.widths) - 1))
        decoder = []
        for level in range(len(self.widths) - 2, -1, -1):
            in_dim = self.widths[level + 1] + self.widths[level]
            if level == 0:
                decoder.append(nn.Linear(in_dim, config.dense_dim))
            else:
                decoder.append(UnaryBlock(in_dim, self.widths[level], self.groups))
        self.decoder = nn.ModuleList(decoder)

    def _geom(self, level: int, scale: float = 1.0) -> dict:
        radius = self.radii[level] * scale
        return dict(radius=radius, sigma=self.sigma_factor * radius, **self.kernel)

    def decode(self, skips: list[torch.Tensor], pyr: PyramidTensors) -> torch.Tensor:
        """KPConv-FPN decoder: nearest upsampling, skip concatenation, unary layers.

        :param skips: ``L`` per-level features (N_l, widths[l]).
        :returns: (N_0, dense_dim) dense features.
        """
        x = skips[-1]
        for step, level in enumerate(range(len(skips) - 2, -1, -1)):
            x = nearest_upsample(x, pyr.upsampling[level])  # (N_l, C_{l+1})
            x = self.decoder[step](torch.cat([x, skips[level]], dim=1))  # (N_l, C_l)
        return x

    def _check(self, pyr: PyramidTensors, features: torch.Tensor) -> None:
        if pyr.num_levels != len(self.widths):
            raise ValueError(f'encoder built for {len(self.widths)} levels, pyramid has '
                             f'{pyr.num_levels}')
        if features.shape[0] != len(pyr.points[0]):
            raise ValueError(f'features have {features.shape[0]} rows, dense level has '
                             f'{len(pyr.points[0])} points')


class KPConvFPN(_EncoderBase):
    """Plain KPConv-FPN encoder (GeoTransformer-style), the DRE ablation.

    Per level: (strided block from the finer level,) two residual blocks; then the decoder.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        blocks = []
        for level, width in enumerate(self.widths):
            in_dim = self.stem_dim if level == 0 else self.widths[level - 1]
            blocks.append(nn.ModuleList([
                ResidualBlock(in_dim, width, self.groups, **self._geom(level)),
                ResidualBlock(width, width, self.groups, **self._geom(level))]))
        self.blocks = nn.ModuleList(blocks)

    def forward(self, pyr: PyramidTensors,
                features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encode one cloud.

        :param pyr: its pyramid.
        :param features: (N_0, input_dim) input features.
        :returns: (N_0, dense_dim) dense and (N_{L-1}, widths[-1]) sparse features.
        """
        self._check(pyr, features)
        geo = _Geometry(pyr)
        x = self.stem(features, geo.level[0])  # (N_0, stem)
        skips = []
        for level, (first, second) in enumerate(self.blocks):
            if level > 0:
                x = self.down[level - 1](x, geo.down[level - 1])  # (N_l, C_{l-1})
            x = second(first(x, geo.level[level]), geo.level[level])  # (N_l, C_l)
            skips.append(x)
        return self.decode(skips, pyr), skips[-1]


class MultiDensityBlock(nn.Module):
    """Multi-density fusion block (MDB) on one level.

    With ``G = Psi(F^l; P^l)`` (one residual KPConv block, shared by the branches):

    - ``F_d1 = Psi(FPS(G))``: queries P^l, supports the farthest point subset, radius x
      ``sparse_radius_scale``;
    - ``F_d2 = Psi(G; P^l)``;
    - ``F_d3 = Psi(UP(G))``: G propagated onto the finer level l-1 (3-NN inverse distance
      weights), queries P^l, supports P^{l-1} with that level's radius (the neighbour count
      stays about the same); absent on level 0, whose finer level the core does not keep;
    - ``F_m = MLP(Cat[F_d1, F_d2, F_d3])``, MLP = Linear(3C -> C) + GroupNorm + LeakyReLU.

    Pulling the resampled branches back onto P^l with the outer KPConv needs no extra step.
    """

    def __init__(self, in_channels: int, channels: int, num_groups: int, *, geom: dict,
                 sparse_geom: dict, dense_geom: dict | None) -> None:
        super().__init__()
        self.inner = ResidualBlock(in_channels, channels, num_groups, **geom)
        self.sparser = ResidualBlock(channels, channels, num_groups, strided=True,
                                     **sparse_geom)
        self.same = ResidualBlock(channels, channels, num_groups, **geom)
        self.denser = (ResidualBlock(channels, channels, num_groups, strided=True, **dense_geom)
                       if dense_geom is not None else None)
        branches = 3 if self.denser is not None else 2
        self.fusion = UnaryBlock(branches * channels, channels, num_groups)

    def forward(self, features: torch.Tensor, geo: _Geometry, level: int) -> torch.Tensor:
        """(N_l, C_in) -> (N_l, C) fused features of level ``level``."""
        pyr = geo.pyr
        # 1. Shared KPConv on the level.
        g = self.inner(features, geo.level[level])  # (N_l, C)
        # 2. Sparser copy: farthest point subset, back onto P^l.
        d1 = self.sparser(g[pyr.fps_indices[level]], geo.sparser[level])  # (N_l, C)
        # 3. The level itself.
        d2 = self.same(g, geo.level[level])  # (N_l, C)
        branches = [d1, d2]
        # 4. Denser copy: propagate onto the finer level, back onto P^l.
        if self.denser is not None:
            up = interpolate(g, pyr.interp_indices[level - 1],
                             pyr.interp_weights[level - 1])  # (N_{l-1}, C)
            branches.append(self.denser(up, geo.down[level - 1]))  # (N_l, C)
        # 5. Fusion.
        return self.fusion(torch.cat(branches, dim=1))  # (N_l, C)


class DensityRobustEncoder(_EncoderBase):
    """Density-robust encoder: one KPConv block, one MDB per level, strided KPConv between."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        blocks = []
        for level, width in enumerate(self.widths):
            in_dim = self.stem_dim if level == 0 else self.widths[level - 1]
            blocks.append(MultiDensityBlock(
                in_dim, width, self.groups, geom=self._geom(level),
                sparse_geom=self._geom(level, self.sparse_scale),
                dense_geom=self._geom(level - 1) if level > 0 else None))
        self.blocks = nn.ModuleList(blocks)

    def forward(self, pyr: PyramidTensors,
                features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encode one cloud.

        :param pyr: its pyramid.
        :param features: (N_0, input_dim) input features.
        :returns: (N_0, dense_dim) dense and (N_{L-1}, widths[-1]) sparse features.
        """
        self._check(pyr, features)
        geo = _Geometry(pyr)
        # 1. One KPConv block on the dense level.
        x = self.stem(features, geo.level[0])  # (N_0, stem)
        skips = []
        for level, block in enumerate(self.blocks):
            # 2. F^l = Psi(F_m^{l-1}; P^l): strided KPConv from the finer level.
            if level > 0:
                x = self.down[level - 1](x, geo.down[level - 1])  # (N_l, C_{l-1})
            # 3. Multi-density fusion on the level.
            x = block(x, geo, level)  # (N_l, C_l)
            skips.append(x)
        # 4. KPConv-FPN decoder back to the dense level.
        return self.decode(skips, pyr), skips[-1]


def make_encoder(config: ModelConfig, kind: str) -> _EncoderBase:
    """``'dre'`` -> :class:`DensityRobustEncoder`; ``'kpconv_fpn'`` -> :class:`KPConvFPN`."""
    if kind == 'dre':
        return DensityRobustEncoder(config)
    if kind == 'kpconv_fpn':
        return KPConvFPN(config)
    raise ValueError(f'unknown encoder {kind!r} (dre, kpconv_fpn)')
