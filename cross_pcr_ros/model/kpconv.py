"""Kernel point convolution (KPConv, Thomas et al. 2019) and its blocks, in plain torch.

For a query point ``q`` with padded neighbours ``s_j`` (features ``f_j``) and kernel points
``k_i`` the rigid KPConv is::

    out(q) = 1 / n(q) * sum_j sum_i h(s_j - q, k_i) f_j W_i,
    h(y, k) = max(0, 1 - |y - k| / sigma),

with ``n(q)`` the number of real (non-shadow) neighbours and one ``(C_in, C_out)`` weight matrix
``W_i`` per kernel point. The kernel influences ``h`` depend only on geometry, so they are
computed once per neighbour table and radius (:class:`Neighborhood`) and shared by every layer
that convolves over that table.
"""

from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

SHADOW_DISTANCE = 1e6
"""Coordinate of the shadow point [m]: far from everything, so its influence is zero."""


def kernel_points(kernel_size: int = 15) -> torch.Tensor:
    """Fixed kernel arrangement in the unit ball: the centre plus a Fibonacci sphere.

    Deterministic (no optimisation, no random rotation), so checkpoints do not store it.

    :param kernel_size: number of kernel points K >= 1.
    :returns: (K, 3) float64 points; the first is the origin, the others have unit norm.
    """
    count = kernel_size - 1
    points = torch.zeros(kernel_size, 3, dtype=torch.float64)
    if count > 0:
        i = torch.arange(count, dtype=torch.float64) + 0.5
        z = 1.0 - 2.0 * i / count
        ring = torch.sqrt(torch.clamp(1.0 - z * z, min=0.0))
        phi = math.pi * (3.0 - math.sqrt(5.0)) * i
        points[1:] = torch.stack([ring * torch.cos(phi), ring * torch.sin(phi), z], dim=1)
    return points


def kernel_influence(queries: torch.Tensor, supports: torch.Tensor, neighbors: torch.Tensor,
                     kernel: torch.Tensor, sigma: float) -> torch.Tensor:
    """Linear kernel influences ``h(s_j - q, k_i)``.

    :param queries: (M, 3) query points [m].
    :param supports: (N, 3) support points [m].
    :param neighbors: (M, K) int64 neighbour indices into ``supports``; N = shadow.
    :param kernel: (P, 3) kernel points relative to the query [m].
    :param sigma: influence distance [m].
    :returns: (M, P, K) influences in [0, 1], zero for shadow neighbours.
    """
    shadow = supports.new_full((1, 3), SHADOW_DISTANCE)
    padded = torch.cat([supports, shadow], dim=0)  # (N + 1, 3)
    rel = padded[neighbors] - queries.unsqueeze(1)  # (M, K, 3)
    kernel = kernel.to(rel.dtype)
    # |y - k|^2 = |y|^2 - 2 y.k + |k|^2 never builds the (M, K, P, 3) difference tensor; y and
    # k are both within the radius, so the cancellation error is about eps * radius^2.
    sq = (rel.square().sum(-1, keepdim=True) - 2.0 * (rel @ kernel.T)
          + kernel.square().sum(-1))  # (M, K, P)
    dist = sq.clamp(min=0.0).sqrt()  # (M, K, P)
    influence = torch.clamp(1.0 - dist / sigma, min=0.0)  # (M, K, P)
    return influence.transpose(1, 2).contiguous()  # (M, P, K)


def kpconv(features: torch.Tensor, neighbors: torch.Tensor, influence: torch.Tensor,
           weights: torch.Tensor) -> torch.Tensor:
    """Rigid KPConv from precomputed influences.

    :param features: (N, C_in) support features.
    :param neighbors: (M, K) int64 neighbour indices; N = shadow (zero feature).
    :param influence: (M, P, K) kernel influences (:func:`kernel_influence`).
    :param weights: (P, C_in, C_out) one weight matrix per kernel point.
    :returns: (M, C_out) features of the queries, divided by the real neighbour count.
    """
    num_support, c_in = features.shape
    padded = torch.cat([features, features.new_zeros(1, c_in)], dim=0)  # (N + 1, C_in)
    gathered = padded[neighbors]  # (M, K, C_in)
    weighted = torch.matmul(influence.to(features.dtype), gathered)  # (M, P, C_in)
    out = weighted.flatten(1) @ weights.reshape(-1, weights.shape[-1])  # (M, C_out)
    count = (neighbors < num_support).sum(dim=1, keepdim=True).clamp(min=1)  # (M, 1)
    return out / count.to(out.dtype)


class Neighborhood:
    """One neighbour table (queries, supports, padded indices) with cached kernel influences.

    Created per forward pass (the cache holds tensors of that pass only).

    :param queries: (M, 3) points [m].
    :param supports: (N, 3) points [m].
    :param neighbors: (M, K) int64 indices into ``supports``, shadow N.
    """

    def __init__(self, queries: torch.Tensor, supports: torch.Tensor,
                 neighbors: torch.Tensor) -> None:
        self.queries = queries
        self.supports = supports
        self.neighbors = neighbors
        self._influence: dict[tuple, torch.Tensor] = {}

    @property
    def strided(self) -> bool:
        """Whether queries and supports differ (the shortcut then needs pooling)."""
        return self.queries is not self.supports

    def influence(self, kernel: torch.Tensor, sigma: float, key: tuple) -> torch.Tensor:
        """(M, P, K) influences of ``kernel`` with ``sigma``, cached under ``key``."""
        if key not in self._influence:
            self._influence[key] = kernel_influence(self.queries, self.supports,
                                                    self.neighbors, kernel, sigma)
        return self._influence[key]


class KPConv(nn.Module):
    """Rigid KPConv layer (no bias; a norm follows it).

    :param in_channels: C_in.
    :param out_channels: C_out.
    :param radius: convolution radius [m]; kernel points lie at ``kernel_extent * radius``.
    :param sigma: influence distance [m].
    :param kernel_size: number of kernel points.
    :param kernel_extent: radius of the kernel sphere as a share of ``radius``.
    """

    def __init__(self, in_channels: int, out_channels: int, *, radius: float, sigma: float,
                 kernel_size: int = 15, kernel_extent: float = 0.66) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.radius = float(radius)
        self.sigma = float(sigma)
        self.kernel_size = kernel_size
        self.kernel_extent = float(kernel_extent)
        kernel = (kernel_points(kernel_size) * kernel_extent * radius).float()
        # Derived from the arguments, so not part of the state dict.
        self.register_buffer('kernel', kernel, persistent=False)  # (P, 3)
        self.weights = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))
        # Each output sums P * C_in products: scale like a linear layer of that fan-in.
        bound = 1.0 / math.sqrt(kernel_size * in_channels) * math.sqrt(3.0)
        nn.init.uniform_(self.weights, -bound, bound)

    @property
    def geometry_key(self) -> tuple:
        """Key under which layers with the same kernel geometry share influences."""
        return (self.kernel_size, self.kernel_extent, self.radius, self.sigma)

    def forward(self, features: torch.Tensor, nbhd: Neighborhood) -> torch.Tensor:
        """Convolve support features onto the queries.

        :param features: (N, C_in) features of ``nbhd.supports``.
        :param nbhd: the neighbour table.
        :returns: (M, C_out).
        """
        influence = nbhd.influence(self.kernel, self.sigma, self.geometry_key)  # (M, P, K)
        return kpconv(features, nbhd.neighbors, influence, self.weights)

    def extra_repr(self) -> str:
        return (f'{self.in_channels}, {self.out_channels}, radius={self.radius:g}, '
                f'sigma={self.sigma:g}, kernel_size={self.kernel_size}')


class GroupNorm(nn.Module):
    """Group norm over the points of one cloud: (N, C) -> (N, C).

    :param num_groups: wanted group count; its greatest common divisor with ``channels`` is
        used, so narrow layers still work (8 groups of 12 channels: 4, not 6; the rule is kept,
        as the group count is not stored in a checkpoint).
    """

    def __init__(self, num_groups: int, channels: int) -> None:
        super().__init__()
        groups = math.gcd(max(1, num_groups), channels)
        self.norm = nn.GroupNorm(groups, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C) -> (N, C)."""
        return self.norm(x.t().unsqueeze(0)).squeeze(0).t()  # (1, C, N) inside


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU(0.1) (the activation optional)."""

    def __init__(self, in_channels: int, out_channels: int, num_groups: int, *,
                 activation: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = GroupNorm(num_groups, out_channels)
        self.activation = activation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C_in) -> (N, C_out)."""
        x = self.norm(self.linear(x))
        return F.leaky_relu(x, 0.1) if self.activation else x


class ConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU(0.1)."""

    def __init__(self, in_channels: int, out_channels: int, num_groups: int, *, radius: float,
                 sigma: float, kernel_size: int = 15, kernel_extent: float = 0.66) -> None:
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, radius=radius, sigma=sigma,
                           kernel_size=kernel_size, kernel_extent=kernel_extent)
        self.norm = GroupNorm(num_groups, out_channels)

    def forward(self, features: torch.Tensor, nbhd: Neighborhood) -> torch.Tensor:
        """(N, C_in) support features -> (M, C_out) query features."""
        return F.leaky_relu(self.norm(self.conv(features, nbhd)), 0.1)


class ResidualBlock(nn.Module):
    """Bottleneck residual KPConv block.

    ``unary(C_in -> C/4) -> KPConv -> GroupNorm -> LeakyReLU -> unary(C/4 -> C_out, no
    activation)``, plus a shortcut (max-pooled over the neighbours when the queries are not the
    supports, projected when the widths differ), then LeakyReLU(0.1).

    :param strided: queries differ from supports (subsampling or a resampled branch).
    """

    def __init__(self, in_channels: int, out_channels: int, num_groups: int, *, radius: float,
                 sigma: float, strided: bool = False, kernel_size: int = 15,
                 kernel_extent: float = 0.66) -> None:
        super().__init__()
        mid = max(out_channels // 4, 8)
        self.strided = strided
        self.unary1 = (UnaryBlock(in_channels, mid, num_groups) if in_channels != mid
                       else nn.Identity())
        self.conv = KPConv(mid, mid, radius=radius, sigma=sigma, kernel_size=kernel_size,
                           kernel_extent=kernel_extent)
        self.norm = GroupNorm(num_groups, mid)
        self.unary2 = UnaryBlock(mid, out_channels, num_groups, activation=False)
        self.shortcut = (UnaryBlock(in_channels, out_channels, num_groups, activation=False)
                         if in_channels != out_channels else nn.Identity())

    def forward(self, features: torch.Tensor, nbhd: Neighborhood) -> torch.Tensor:
        """(N, C_in) support features -> (M, C_out) query features."""
        if nbhd.strided != self.strided:
            raise ValueError(f'ResidualBlock(strided={self.strided}) got a table with '
                             f'strided={nbhd.strided}')
        x = self.unary1(features)  # (N, mid)
        x = F.leaky_relu(self.norm(self.conv(x, nbhd)), 0.1)  # (M, mid)
        x = self.unary2(x)  # (M, C_out)
        short = max_pool(features, nbhd.neighbors) if self.strided else features  # (M, C_in)
        return F.leaky_relu(x + self.shortcut(short), 0.1)


def max_pool(features: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """Max of the neighbour features (shadow rows count as zero).

    :param features: (N, C); ``neighbors``: (M, K) int64, shadow N.
    :returns: (M, C).
    """
    padded = torch.cat([features, features.new_zeros(1, features.shape[1])], dim=0)
    return padded[neighbors].amax(dim=1)  # (M, K, C) -> (M, C)


def nearest_upsample(features: torch.Tensor, nearest: torch.Tensor) -> torch.Tensor:
    """Features of the nearest coarse point.

    :param features: (N_{l+1}, C) coarse features; ``nearest``: (N_l,) int64.
    :returns: (N_l, C).
    """
    return features[nearest]


def interpolate(features: torch.Tensor, indices: torch.Tensor,
                weights: torch.Tensor) -> torch.Tensor:
    """Inverse-distance-weighted k-NN feature propagation (PointNet++ UP).

    :param features: (N_{l+1}, C) coarse features.
    :param indices: (N_l, k) int64; ``weights``: (N_l, k), rows summing to 1.
    :returns: (N_l, C).
    """
    return (features[indices] * weights.to(features.dtype).unsqueeze(-1)).sum(dim=1)
