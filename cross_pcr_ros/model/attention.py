"""Attention backbone over the sparse level: geometric self-attention and cross-attention.

Follows GeoTransformer's design (Qin et al. 2022) as Cross-PCR does:

- the *geometric structure embedding* ``r_ij`` of superpoints i (query) and j (key) is
  ``W_D g(d_ij / sigma_d) + max_x W_A g(theta^x_ij / sigma_a)``, with ``g`` the sinusoidal
  embedding, ``d_ij = |p_j - p_i|`` and ``theta^x_ij`` the angle between ``p_x - p_i`` and
  ``p_j - p_i`` for the k nearest neighbours x of p_i;
- self-attention adds ``q_i . W_P r_ij`` to the scores ``q_i . k_j``;
- cross-attention is plain multi-head attention from one cloud to the other;
- every attention is followed by a feed-forward layer, both post-norm with residuals.

Keys may be a subset (at most ``max_keys`` superpoints, farthest point sampled) while every
superpoint stays a query, so a large sparse level costs O(N * M) instead of O(N^2).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn
import torch.nn.functional as F


def sinusoidal_embedding(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer sinusoidal embedding of scalars.

    ``g(x)[2i] = sin(x / 10000^(2i/dim))``, ``g(x)[2i+1] = cos(x / 10000^(2i/dim))``.

    :param x: (...) float tensor.
    :param dim: even embedding width.
    :returns: (..., dim).
    """
    half = torch.arange(0, dim, 2, device=x.device, dtype=x.dtype)
    freq = torch.exp(half * (-math.log(10000.0) / dim))  # (dim / 2,)
    omega = x.unsqueeze(-1) * freq  # (..., dim / 2)
    return torch.stack([torch.sin(omega), torch.cos(omega)], dim=-1).flatten(-2)


def farthest_point_indices(points: torch.Tensor, count: int) -> torch.Tensor:
    """Greedy farthest point sampling on the device, starting at index 0.

    :param points: (N, 3).
    :param count: samples wanted.
    :returns: (min(count, N),) int64 indices.
    """
    n = len(points)
    if count >= n:
        return torch.arange(n, device=points.device)
    chosen = torch.empty(count, dtype=torch.int64, device=points.device)
    dist = torch.full((n,), float('inf'), device=points.device, dtype=points.dtype)
    # The index stays a (1,) tensor on the device: indexing with a 0-d one reads it back to the
    # host, a wait for the GPU on every step.
    current = torch.zeros(1, dtype=torch.int64, device=points.device)
    for i in range(count):
        chosen[i:i + 1] = current
        dist = torch.minimum(dist, (points - points.index_select(0, current)).square().sum(dim=1))
        current = torch.argmax(dist).view(1)
    return chosen


class GeometricStructureEmbedding(nn.Module):
    """Pairwise distance and triplet angle embedding of one cloud's superpoints.

    Both terms are a projected sinusoidal embedding of one scalar, ``W g(x) + b``, a smooth
    function of x. With ``table_step > 0`` it is evaluated once on a grid of x (spacing
    ``table_step``, in units of sigma) and linearly interpolated; the angle term alone would
    otherwise cost an (N * M * k, d) x (d, d) product. The interpolation error is about
    ``table_step^2 / 8`` times the weight scale (4e-5 at 1/64). ``table_step = 0`` evaluates
    it exactly, and so does a distance table that would have more than ``max(N * M, 65536)``
    rows: the table grows with the largest distance (about 320 rows a metre at
    ``sigma_d`` 0.2), so with 256 superpoints beyond about 200 m in the network's units (a
    difference of order 1e-5 from the table), and for any cloud with a stray point far out.

    :param d_model: embedding width (even).
    :param sigma_d: distance scale [m].
    :param sigma_a: angle scale [deg].
    :param angle_k: neighbours per superpoint for the angle term.
    :param chunk_elements: bound on the elements of the per-chunk (c, M, k, d) angle tensor;
        query rows are processed in chunks that respect it.
    :param table_step: grid spacing of the lookup tables (0 = exact evaluation).
    """

    def __init__(self, d_model: int, *, sigma_d: float, sigma_a: float, angle_k: int = 3,
                 chunk_elements: int = 1 << 22, table_step: float = 1.0 / 64) -> None:
        super().__init__()
        if d_model % 2:
            raise ValueError(f'd_model must be even, got {d_model}')
        self.d_model = d_model
        self.sigma_d = float(sigma_d)
        self.factor_a = 180.0 / (float(sigma_a) * math.pi)  # radians -> units of sigma_a
        self.angle_k = angle_k
        self.chunk_elements = chunk_elements
        self.table_step = float(table_step)
        self.proj_d = nn.Linear(d_model, d_model)
        self.proj_a = nn.Linear(d_model, d_model)

    def _embedder(self, proj: nn.Linear, x_max: float, max_rows: int | None = None):
        """Function x -> proj(g(x)) for x in [0, x_max], exact or through a lookup table.

        :param max_rows: the table's largest size; beyond it (a cloud kilometres across, one
            stray point far out) the function is evaluated exactly instead, which then costs
            less than the table would.
        """
        d = self.d_model
        step = self.table_step
        size = int(math.ceil(x_max / step)) + 2 if step > 0 else 0
        if step <= 0 or (max_rows is not None and size > max_rows):
            return lambda x: proj(sinusoidal_embedding(x, d))
        grid = torch.arange(size, device=proj.weight.device, dtype=proj.weight.dtype) * step
        table = proj(sinusoidal_embedding(grid, d))  # (G, d)

        def lookup(x: torch.Tensor) -> torch.Tensor:
            pos = (x / step).flatten()  # (S,)
            low = pos.floor().clamp(0, size - 2)
            frac = (pos - low).to(table.dtype)  # (S,)
            low = low.long()
            # A two-row weighted bag per scalar: gather and interpolation in one pass.
            out = F.embedding_bag(torch.stack([low, low + 1], dim=1), table, mode='sum',
                                  per_sample_weights=torch.stack([1 - frac, frac], dim=1))
            return out.view(*x.shape, d)  # (..., d)
        return lookup

    def forward(self, points: torch.Tensor, keys: torch.Tensor | None = None, *,
                chunk_rows: int | None = None) -> torch.Tensor:
        """Embed every (query, key) pair.

        :param points: (N, 3) superpoints [m].
        :param keys: (M,) int64 key subset (``None`` = all N).
        :param chunk_rows: query rows per chunk (``None`` = from ``chunk_elements``).
        :returns: (N, M, d_model).
        """
        n, d = len(points), self.d_model
        # Every term is translation invariant; about their centroid the points keep the
        # precision cdist's matrix-product form loses far from the origin (its squared norms,
        # 1e7 m^2 at 3 km, would leave float32 metres of error in the distances).
        points = points - points.mean(dim=0) if n else points
        key_points = points if keys is None else points[keys]  # (M, 3)
        m = len(key_points)
        k = min(self.angle_k, n - 1)
        # The largest pairwise distance (the table's reach) and each point's k nearest others,
        # a block of rows at a time: memory O(block * N), not three N x N matrices.
        block = max(1, (1 << 22) // max(1, n))
        x_max, knn_blocks = 0.0, []
        for lo in range(0, n, block):
            dist = torch.cdist(points[lo:lo + block], points)  # (b, N)
            x_max = max(x_max, float(dist.max()))
            if k > 0:
                rows = torch.arange(lo, min(n, lo + block), device=points.device)
                dist[rows - lo, rows] = float('inf')   # not its own neighbour
                knn_blocks.append(dist.topk(k, dim=1, largest=False).indices)
        embed_d = self._embedder(self.proj_d, x_max / self.sigma_d, max_rows=max(n * m, 1 << 16))
        if k > 0:
            knn = torch.cat(knn_blocks)  # (N, k)
            ref = points[knn] - points.unsqueeze(1)  # (N, k, 3)
            embed_a = self._embedder(self.proj_a, math.pi * self.factor_a)
        if chunk_rows is None:
            chunk_rows = max(1, self.chunk_elements // max(1, m * max(k, 1) * d))
        out = []
        for start in range(0, n, chunk_rows):
            p = points[start:start + chunk_rows]  # (c, 3)
            anchor = key_points.unsqueeze(0) - p.unsqueeze(1)  # (c, M, 3)
            dist = torch.linalg.vector_norm(anchor, dim=-1)  # (c, M)
            e = embed_d(dist / self.sigma_d)  # (c, M, d)
            if k > 0:
                r = ref[start:start + chunk_rows].unsqueeze(1)  # (c, 1, k, 3)
                a = anchor.unsqueeze(2)  # (c, M, 1, 3)
                cross = torch.linalg.cross(r.expand(-1, m, -1, -1), a.expand(-1, -1, k, -1))
                sin = torch.linalg.vector_norm(cross, dim=-1)  # (c, M, k)
                cos = (r * a).sum(dim=-1)  # (c, M, k)
                angle = torch.atan2(sin, cos)  # (c, M, k) in [0, pi]
                e = e + embed_a(angle * self.factor_a).amax(dim=2)  # (c, M, k, d) -> (c, M, d)
            out.append(e)
        return torch.cat(out, dim=0)


class MultiHeadAttention(nn.Module):
    """Multi-head attention with an optional geometric term, post-norm residual.

    Scores are ``(q_i . k_j + q_i . W_P r_ij) / sqrt(d_head)``. ``q_i . W_P r_ij`` is computed
    as ``(W_P^T q_i) . r_ij`` per head, which never materialises the projected (N, M, d)
    embedding (H times the width of the queries instead of d times). ``W_P`` has no bias: a
    bias adds the same value to every key of a query and cancels in the softmax.

    :param geometric: whether the layer takes the structure embedding (self-attention).
    """

    def __init__(self, d_model: int, num_heads: int, *, geometric: bool,
                 dropout: float = 0.0) -> None:
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f'd_model {d_model} is not divisible by num_heads {num_heads}')
        self.num_heads = num_heads
        self.d_head = d_model // num_heads
        self.proj_q = nn.Linear(d_model, d_model)
        self.proj_k = nn.Linear(d_model, d_model)
        self.proj_v = nn.Linear(d_model, d_model)
        self.proj_p = nn.Linear(d_model, d_model, bias=False) if geometric else None
        self.proj_out = nn.Linear(d_model, d_model)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, memory: torch.Tensor,
                embedding: torch.Tensor | None = None) -> torch.Tensor:
        """Attend from ``x`` to ``memory``.

        :param x: (N, d) query features.
        :param memory: (M, d) key/value features.
        :param embedding: (N, M, d) structure embedding (geometric layers only).
        :returns: (N, d).
        """
        n, m, h, c = len(x), len(memory), self.num_heads, self.d_head
        q = self.proj_q(x).view(n, h, c)  # (N, H, c)
        k = self.proj_k(memory).view(m, h, c)  # (M, H, c)
        v = self.proj_v(memory).view(m, h, c)  # (M, H, c)
        scores = torch.einsum('nhc,mhc->hnm', q, k)  # (H, N, M)
        if self.proj_p is not None:
            if embedding is None:
                raise ValueError('a geometric attention layer needs the structure embedding')
            w_p = self.proj_p.weight.view(h, c, -1)  # (H, c, d)
            q_p = torch.einsum('nhc,hcd->nhd', q, w_p)  # (N, H, d)
            scores = scores + torch.einsum('nhd,nmd->hnm', q_p, embedding)  # (H, N, M)
        attn = torch.softmax(scores / math.sqrt(c), dim=-1)  # (H, N, M)
        attn = self.dropout(attn)
        context = torch.einsum('hnm,mhc->nhc', attn, v).reshape(n, h * c)  # (N, d)
        return self.norm(x + self.dropout(self.proj_out(context)))


class FeedForward(nn.Module):
    """Linear(d -> d_ffn) -> ReLU -> Linear(d_ffn -> d), post-norm residual."""

    def __init__(self, d_model: int, d_ffn: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.expand = nn.Linear(d_model, d_ffn)
        self.squeeze = nn.Linear(d_ffn, d_model)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, d) -> (N, d)."""
        return self.norm(x + self.dropout(self.squeeze(F.relu(self.expand(x)))))


class AttentionLayer(nn.Module):
    """One attention followed by a feed-forward layer."""

    def __init__(self, d_model: int, num_heads: int, d_ffn: int, *, geometric: bool,
                 dropout: float = 0.0) -> None:
        super().__init__()
        self.attention = MultiHeadAttention(d_model, num_heads, geometric=geometric,
                                            dropout=dropout)
        self.ffn = FeedForward(d_model, d_ffn, dropout)

    def forward(self, x: torch.Tensor, memory: torch.Tensor,
                embedding: torch.Tensor | None = None) -> torch.Tensor:
        """(N, d), (M, d), optional (N, M, d) -> (N, d)."""
        return self.ffn(self.attention(x, memory, embedding))


class AttentionBackbone(nn.Module):
    """Alternating self- and cross-attention over a source and a target superpoint set.

    Self layers share their weights between the two clouds; a cross layer updates both clouds
    from the features both had before it (so swapping source and target swaps the outputs).

    :param blocks: sequence of ``'self'`` / ``'cross'``.
    """

    def __init__(self, blocks: Sequence[str], d_model: int, num_heads: int, d_ffn: int,
                 dropout: float = 0.0) -> None:
        super().__init__()
        unknown = sorted(set(blocks) - {'self', 'cross'})
        if unknown:
            raise ValueError(f'attention blocks must be self or cross, got {unknown}')
        self.blocks = tuple(blocks)
        self.layers = nn.ModuleList(
            AttentionLayer(d_model, num_heads, d_ffn, geometric=kind == 'self', dropout=dropout)
            for kind in self.blocks)

    def forward(self, source: torch.Tensor, target: torch.Tensor, *,
                source_embedding: torch.Tensor | None, target_embedding: torch.Tensor | None,
                source_keys: torch.Tensor | None = None,
                target_keys: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Refine both superpoint feature sets.

        :param source: (N, d) source superpoint features; ``target``: (M, d).
        :param source_embedding: (N, N_k, d) structure embedding of the source towards its keys.
        :param target_embedding: (M, M_k, d) likewise for the target.
        :param source_keys: (N_k,) int64 key subset of the source (``None`` = all).
        :param target_keys: (M_k,) int64 key subset of the target (``None`` = all).
        :returns: refined (N, d) and (M, d).
        """
        def keys(x: torch.Tensor, idx: torch.Tensor | None) -> torch.Tensor:
            return x if idx is None else x[idx]

        for kind, layer in zip(self.blocks, self.layers):
            if kind == 'self':
                source = layer(source, keys(source, source_keys), source_embedding)
                target = layer(target, keys(target, target_keys), target_embedding)
            else:
                source, target = (layer(source, keys(target, target_keys)),
                                  layer(target, keys(source, source_keys)))
        return source, target
