"""The Cross-PCR feature network: density-robust encoder, KPConv decoder, attention backbone.

Staged like the registrar: :meth:`CrossPCRNet.encode` runs once per cloud (a map is encoded
once), :meth:`CrossPCRNet.pair` once per registration (the clouds see each other through
cross-attention). ``forward(src, tgt) == pair(encode(src), encode(tgt))``.

Size of the default :class:`ModelConfig` (widths 32/64/128, dense 64, attention d = 128 with 4
heads and 3 x (self, cross), sparse 128): 1.13 M parameters with the density-robust encoder
(encoder 0.22 M, attention 0.84 M, embedding and projections 0.07 M), 1.01 M with the
KPConv-FPN ablation (encoder 0.10 M). On one CPU core, for a 3DMatch fragment at 0.05 m
(about 5200 / 1450 / 410 points per level): pyramid tables 0.1-0.15 s, ``encode`` 0.4-0.5 s
per cloud, ``pair`` about 0.13 s; peak memory of an inference pair about 0.2 GB above
the loaded model, about 1 GB for a training step (forward and backward).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
import math
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from ..core.errors import ConfigError
from .attention import AttentionBackbone, GeometricStructureEmbedding, farthest_point_indices
from .encoder import make_encoder
from .inputs import FPFH_DIM, INPUT_FEATURES, input_features
from .pyramid import PyramidTensors, build_pyramid_tensors

ENCODERS = ('dre', 'kpconv_fpn')


@dataclass(frozen=True)
class ModelConfig:
    """Every hyperparameter of :class:`CrossPCRNet`; stored in checkpoints as a plain dict.

    Pyramid and kernels:

    :ivar voxel_size: dense-level voxel [m]; level l has ``voxel_size * 2**l``. Must match the
        registrar's ``pyramid.voxel_size``.
    :ivar num_levels: pyramid levels L (dense first, sparse last); must match
        ``pyramid.num_levels``.
    :ivar radius_factor: KPConv radius of a level [voxels of that level].
    :ivar sigma_factor: kernel influence distance sigma as a share of the radius.
    :ivar kernel_size: kernel points per KPConv.
    :ivar kernel_extent: radius of the kernel sphere as a share of the KPConv radius.
    :ivar neighbor_limits: neighbour cap per level (the last repeats for deeper pyramids).

    Encoder:

    :ivar encoder: ``'dre'`` (density-robust encoder) or ``'kpconv_fpn'`` (the ablation).
    :ivar input_features: what each dense point carries into the encoder: ``'ones'`` (geometry
        only, as in the paper) or ``'fpfh'`` (a one and the point's sign-invariant FPFH, see
        :mod:`.inputs`).
    :ivar input_dim: input feature width: 1 for ``ones``, 34 for ``fpfh`` (set from
        ``input_features`` when left at 1).
    :ivar widths: feature width per level, ``num_levels`` entries.
    :ivar dense_dim: width of the dense-level output features.
    :ivar norm_groups: GroupNorm groups (reduced to a divisor of narrow layers).
    :ivar fps_ratio: share of a level kept by the sparser branch of a multi-density block.
    :ivar sparse_radius_scale: radius factor of that branch (2^(1/3) for ratio 1/2).

    Attention:

    :ivar d_model: attention width.
    :ivar num_heads: attention heads.
    :ivar d_ffn: feed-forward hidden width.
    :ivar attention_blocks: layer sequence of ``'self'`` / ``'cross'``.
    :ivar sigma_d: distance scale of the structure embedding [m].
    :ivar sigma_a: angle scale of the structure embedding [deg].
    :ivar angle_k: nearest neighbours of the angle term.
    :ivar max_keys: at most this many superpoints (farthest point subset) serve as attention
        keys; all superpoints are queries.
    :ivar embedding_chunk: element budget of one chunk of the angle embedding.
    :ivar sparse_dim: width of the sparse output features.
    :ivar dropout: dropout in the attention layers (training only).
    :ivar sparse_skip: add the superpoint features from before the backbone to its output (a
        residual around the whole backbone). Post-norm attention stacks can collapse every
        superpoint onto one feature early in training (measured: mean pairwise cosine 0.998
        after 1000 CPU steps); the skip keeps the encoder's distinctions in the output.

    Inputs:

    :ivar gravity_aligned: the network sees gravity-levelled clouds: each cloud is turned about
        its centroid so that its up direction becomes +z before the pyramid (training levels
        the samples that know their up direction; at inference the extractor levels the clouds
        whose up is known, see :class:`~cross_pcr_ros.core.features.FeatureInput`). KPConv is
        not rotation invariant; levelled inputs leave only yaw for the network to learn.
    """

    voxel_size: float = 0.05
    num_levels: int = 3
    radius_factor: float = 2.5
    sigma_factor: float = 0.8
    kernel_size: int = 15
    kernel_extent: float = 0.66
    neighbor_limits: tuple[int, ...] = (38, 36, 36, 38)
    encoder: str = 'dre'
    input_features: str = 'ones'
    input_dim: int = 1
    widths: tuple[int, ...] = (32, 64, 128)
    dense_dim: int = 64
    norm_groups: int = 8
    fps_ratio: float = 0.5
    sparse_radius_scale: float = 1.26
    d_model: int = 128
    num_heads: int = 4
    d_ffn: int = 256
    attention_blocks: tuple[str, ...] = ('self', 'cross') * 3
    sigma_d: float = 0.2
    sigma_a: float = 15.0
    angle_k: int = 3
    max_keys: int = 256
    embedding_chunk: int = 1 << 22
    sparse_dim: int = 128
    dropout: float = 0.0
    sparse_skip: bool = False
    gravity_aligned: bool = False

    def __post_init__(self) -> None:
        self._check_types()
        problems = []
        if self.num_heads < 1:
            raise ConfigError(f'model config: num_heads must be >= 1, got {self.num_heads}')
        if self.input_features not in INPUT_FEATURES:
            problems.append(f'input_features must be one of {INPUT_FEATURES}, got '
                            f'{self.input_features!r}')
        elif self.input_features == 'fpfh' and self.input_dim == 1:
            object.__setattr__(self, 'input_dim', 1 + FPFH_DIM)
        if self.input_features == 'fpfh' and self.input_dim != 1 + FPFH_DIM:
            problems.append(f'input_features fpfh needs input_dim {1 + FPFH_DIM}, got '
                            f'{self.input_dim}')
        if self.input_features == 'ones' and self.input_dim != 1:
            # A stem trained on wider inputs would see all-ones columns.
            problems.append(f'input_features ones needs input_dim 1, got {self.input_dim}')
        if not (math.isfinite(self.voxel_size) and self.voxel_size > 0):
            problems.append(f'voxel_size must be a finite number > 0, got {self.voxel_size}')
        if self.num_levels < 2:
            problems.append(f'num_levels must be >= 2, got {self.num_levels}')
        if len(self.widths) != self.num_levels:
            problems.append(f'widths needs {self.num_levels} entries, got {self.widths}')
        if not self.neighbor_limits or min(self.neighbor_limits) < 1:
            problems.append(f'neighbor_limits must be positive, got {self.neighbor_limits}')
        if self.encoder not in ENCODERS:
            problems.append(f'encoder must be one of {ENCODERS}, got {self.encoder!r}')
        if set(self.attention_blocks) - {'self', 'cross'}:
            problems.append(f'attention_blocks: self or cross, got {self.attention_blocks}')
        if self.d_model % self.num_heads or self.d_model % 2:
            problems.append(f'd_model {self.d_model} must be even and divisible by num_heads '
                            f'{self.num_heads}')
        if not 0 < self.fps_ratio <= 1:
            problems.append(f'fps_ratio must be in (0, 1], got {self.fps_ratio}')
        if self.max_keys < 1 or self.kernel_size < 1 or self.angle_k < 0:
            problems.append('max_keys and kernel_size must be >= 1, angle_k >= 0')
        # Sizes and scales a stored config could hold wrongly: caught here, not as a torch
        # error when the network is built or a division by zero at the first cloud.
        sizes = {'input_dim': self.input_dim, 'widths': min(self.widths, default=1),
                 'dense_dim': self.dense_dim,
                 'd_model': self.d_model, 'd_ffn': self.d_ffn, 'sparse_dim': self.sparse_dim,
                 'norm_groups': self.norm_groups, 'embedding_chunk': self.embedding_chunk}
        problems += [f'{name} must be >= 1, got {getattr(self, name)}'
                     for name, value in sizes.items() if value < 1]
        scales = ('radius_factor', 'sigma_factor', 'kernel_extent', 'sparse_radius_scale',
                  'sigma_d', 'sigma_a')
        problems += [f'{name} must be a finite number > 0, got {getattr(self, name)}'
                     for name in scales
                     if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0)]
        if not 0 <= self.dropout < 1:
            problems.append(f'dropout must be in [0, 1), got {self.dropout}')
        if problems:
            raise ConfigError('model config: ' + '; '.join(problems))

    def _check_types(self) -> None:
        """Each value of the type of its field's default (a whole number for a real one is
        taken); lists from a checkpoint or YAML become tuples, so configs compare and hash.

        :raises ConfigError: naming the fields of another type.
        """
        problems = []
        for f in fields(self):
            value, default = getattr(self, f.name), f.default
            if isinstance(default, tuple):
                items = value if isinstance(value, (list, tuple)) else None
                kind = type(default[0]) if default else object
                if items is None or not all(isinstance(v, kind) and not isinstance(v, bool)
                                            for v in items):
                    problems.append(f'{f.name} must be a list of {kind.__name__}, got {value!r}')
                else:
                    object.__setattr__(self, f.name, tuple(items))
            elif isinstance(default, bool):
                if not isinstance(value, bool):
                    problems.append(f'{f.name} must be true or false, got {value!r}')
            elif isinstance(default, float):
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    problems.append(f'{f.name} must be a number, got {value!r}')
                else:
                    object.__setattr__(self, f.name, float(value))
            elif isinstance(default, (int, str)):
                if isinstance(value, bool) or not isinstance(value, type(default)):
                    problems.append(f'{f.name} must be {type(default).__name__}, got {value!r}')
        if problems:
            raise ConfigError('model config: ' + '; '.join(problems))

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of builtins (lists for tuples), as stored in a checkpoint."""
        out = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys are a :class:`ConfigError`."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f'model config: unknown keys {unknown}')
        return cls(**data)

    def replace(self, **changes: Any) -> ModelConfig:
        """Copy with some fields changed."""
        data = self.to_dict()
        data.update(changes)
        return ModelConfig.from_dict(data)


def model_pyramid(levels: Sequence[np.ndarray], config: ModelConfig,
                  device: torch.device | str = 'cpu', *,
                  inputs: np.ndarray | None = None) -> PyramidTensors:
    """Neighbour tables of one cloud with a model config's radii and limits, plus the input
    features that config asks for (none for ``ones``).

    :param inputs: (N_0, input_dim) input features made already by
        :func:`.inputs.input_features`; ``None`` = make them from ``levels``.
    """
    if inputs is None:
        inputs = input_features(levels, config.input_features, config.voxel_size)
    return build_pyramid_tensors(
        levels, voxel_size=config.voxel_size, radius_factor=config.radius_factor,
        neighbor_limits=config.neighbor_limits, fps_ratio=config.fps_ratio,
        sparse_radius_scale=config.sparse_radius_scale, device=device, inputs=inputs)


@dataclass(frozen=True, eq=False)
class Encoded:
    """Per-cloud output of :meth:`CrossPCRNet.encode` (tensors on the model's device).

    :ivar dense: (N_0, dense_dim) decoder features of the dense level (not normalised).
    :ivar sparse: (N_L, d_model) sparse-level features before attention (not normalised).
    :ivar points: (N_L, 3) sparse points [m].
    :ivar keys: (M,) int64 attention key subset of the sparse points, ``None`` = all.
    :ivar embedding: (N_L, M, d_model) geometric structure embedding (queries x keys), ``None``
        when the backbone has no self-attention.
    """

    dense: torch.Tensor
    sparse: torch.Tensor
    points: torch.Tensor
    keys: torch.Tensor | None
    embedding: torch.Tensor | None

    def __reduce__(self) -> tuple[type, tuple]:
        # Pickled as CPU copies (a prepared map sent to a worker process): a CUDA tensor's
        # pickle is restored onto CUDA, which fails where there is none or in a forked child.
        # The extractor moves a state onto its own device when it uses it.
        return type(self), tuple(None if t is None else t.detach().cpu()
                                 for t in (self.dense, self.sparse, self.points, self.keys,
                                           self.embedding))


class CrossPCRNet(nn.Module):
    """Cross-PCR features for the dense and the sparse level of two clouds.

    :param config: hyperparameters.
    """

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or ModelConfig()
        self.encoder = make_encoder(config, config.encoder)
        self.input_proj = nn.Linear(config.widths[-1], config.d_model)
        self.embedding = GeometricStructureEmbedding(
            config.d_model, sigma_d=config.sigma_d, sigma_a=config.sigma_a,
            angle_k=config.angle_k, chunk_elements=config.embedding_chunk)
        self.backbone = AttentionBackbone(config.attention_blocks, config.d_model,
                                          config.num_heads, config.d_ffn, config.dropout)
        self.output_proj = nn.Linear(config.d_model, config.sparse_dim)

    @property
    def device(self) -> torch.device:
        """Device of the parameters."""
        return next(self.parameters()).device

    def num_parameters(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def pyramid(self, levels: Sequence[np.ndarray],
                device: torch.device | str | None = None) -> PyramidTensors:
        """Neighbour tables of one cloud with this model's radii and limits, and its input
        features (:func:`.inputs.input_features`).

        :param levels: the core's pyramid, ``num_levels`` (N_l, 3) arrays [m], densest first.
        :param device: default: the model's device.
        """
        cfg = self.config
        if len(levels) != cfg.num_levels:
            raise ValueError(f'model expects {cfg.num_levels} levels, got {len(levels)}')
        return model_pyramid(levels, cfg, self.device if device is None else device)

    def encode(self, pyr: PyramidTensors) -> Encoded:
        """Per-cloud part: encoder, decoder, input projection, structure embedding.

        :param pyr: the cloud's pyramid (on the model's device).
        :returns: :class:`Encoded`.
        """
        dense_points = pyr.points[0]
        # 1. Input features: ones (geometry only) or the ones and FPFH the pyramid carries.
        if self.config.input_features == 'ones':
            inputs = dense_points.new_ones(len(dense_points), self.config.input_dim)  # (N_0, 1)
        else:
            inputs = pyr.inputs
            if inputs is None or tuple(inputs.shape) != (len(dense_points),
                                                         self.config.input_dim):
                got = None if inputs is None else tuple(inputs.shape)
                raise ValueError(f'model takes ({len(dense_points)}, {self.config.input_dim}) '
                                 f'{self.config.input_features} inputs, the pyramid has {got}')
        # 2. Encoder over the pyramid, decoder back to the dense level.
        dense, sparse = self.encoder(pyr, inputs)  # (N_0, C_dense), (N_L, C_L)
        # 3. Project the sparse features to the attention width.
        sparse = self.input_proj(sparse)  # (N_L, d)
        # 4. Structure embedding of the cloud's superpoints towards its keys.
        points = pyr.points[-1]  # (N_L, 3)
        keys = None
        if len(points) > self.config.max_keys:
            keys = farthest_point_indices(points, self.config.max_keys)  # (M,)
        embedding = None
        if 'self' in self.config.attention_blocks:
            embedding = self.embedding(points, keys)  # (N_L, M, d)
        return Encoded(dense=dense, sparse=sparse, points=points, keys=keys,
                       embedding=embedding)

    def pair(self, src: Encoded, tgt: Encoded) -> tuple[torch.Tensor, torch.Tensor,
                                                         torch.Tensor, torch.Tensor]:
        """Pairwise part: attention backbone over both sparse sets, output projections.

        :returns: L2-normalised ``(src_dense (N_0, dense_dim), src_sparse (N_L, sparse_dim),
            tgt_dense (M_0, dense_dim), tgt_sparse (M_L, sparse_dim))``.
        """
        # 5. Alternating geometric self-attention and cross-attention.
        src_sparse, tgt_sparse = self.backbone(
            src.sparse, tgt.sparse, source_embedding=src.embedding,
            target_embedding=tgt.embedding, source_keys=src.keys, target_keys=tgt.keys)
        if self.config.sparse_skip:
            src_sparse = src_sparse + src.sparse  # (N_L, d)
            tgt_sparse = tgt_sparse + tgt.sparse  # (M_L, d)
        # 6. Output projection and normalisation.
        src_sparse = F.normalize(self.output_proj(src_sparse), dim=1)  # (N_L, C_s)
        tgt_sparse = F.normalize(self.output_proj(tgt_sparse), dim=1)  # (M_L, C_s)
        return (F.normalize(src.dense, dim=1), src_sparse, F.normalize(tgt.dense, dim=1),
                tgt_sparse)

    def forward(self, src_pyr: PyramidTensors,
                tgt_pyr: PyramidTensors) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                                  torch.Tensor]:
        """``pair(encode(src_pyr), encode(tgt_pyr))``."""
        return self.pair(self.encode(src_pyr), self.encode(tgt_pyr))
