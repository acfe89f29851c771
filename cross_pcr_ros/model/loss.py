"""Training losses of Cross-PCR: ``L = L_s + L_d``.

- ``L_s``, :func:`overlap_aware_circle_loss`: the overlap-aware circle loss of GeoTransformer on
  the sparse (superpoint) features. Each superpoint owns a patch of dense points (every dense
  point joins its nearest superpoint, :func:`point_to_node_partition`); the overlap of a source
  and a target patch under the ground truth (:func:`patch_overlap_matrix`) makes the pair a
  positive (overlap > 0.1, weighted by ``sqrt(overlap)``) or a negative (overlap 0).
- ``L_d``, :func:`dense_circle_loss`: a plain circle loss on the dense features: anchors are a
  bounded random sample of ground-truth correspondences; positives lie within a small radius
  under the ground truth, negatives beyond a safe radius.

Both use :func:`weighted_circle_loss` on feature distances ``d = |f_i - f_j|`` of L2-normalised
features (``d`` in [0, 2]). With ``O_p = Delta_p = 0.1``, ``O_n = Delta_n = 1.4`` and scale
``gamma = 24`` (Sun et al., CVPR 2020, in GeoTransformer's distance form), per anchor ``i``::

    w_p = [d_ip - O_p]_+ * s_ip            (detached; s_ip the positive's scale, or 1)
    w_n = [O_n - d_in]_+                   (detached)
    L_i = (softplus(LSE_p(gamma w_p (d_ip - Delta_p)) + LSE_n(gamma w_n (Delta_n - d_in)))
           - log(1 + |P_i| |N_i|)) / gamma

averaged over the anchors that have at least one positive and one negative, rows and columns
of the distance matrix alike. The self-paced weights vanish at the optimum and leave the
constant ``log(1 + |P_i| |N_i|) / gamma``; it is subtracted, so an embedding that puts every
positive within ``O_p`` and every negative beyond ``O_n`` scores exactly 0 (the gradients are
those of the textbook form). The log-sum-exps run over the positives (negatives) only.

Ground truth is prepared in numpy (:func:`build_targets`, once per sample, in the data
pipeline); the losses are pure torch functions with thin ``nn.Module`` wrappers that follow the
inputs' device.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from scipy.spatial import cKDTree
import torch
from torch import nn
import torch.nn.functional as F


@dataclass(frozen=True)
class LossConfig:
    """Loss hyper-parameters; lengths in [voxels] are multiples of the dense voxel size.

    :ivar positive_overlap: patch overlap above which two superpoints are a positive pair.
    :ivar patch_radius: [voxels] a patch point overlaps the other patch when a point of it lies
        within this radius under the ground truth.
    :ivar dense_positive_radius: [voxels] dense points closer than this under the ground truth
        are positives (1 voxel = 0.05 m at the default voxel).
    :ivar dense_safe_radius: [voxels] dense points farther than this are negatives (0.1 m).
    :ivar max_dense_anchors: ground-truth dense correspondences sampled per pair.
    :ivar pos_margin: ``Delta_p`` and ``O_p`` of the circle loss (feature distance).
    :ivar neg_margin: ``Delta_n`` and ``O_n`` of the circle loss (feature distance).
    :ivar log_scale: ``gamma`` of the circle loss.
    :ivar sparse_weight: weight of ``L_s`` in the total.
    :ivar dense_weight: weight of ``L_d`` in the total.
    """

    positive_overlap: float = 0.1
    patch_radius: float = 1.5
    dense_positive_radius: float = 1.0
    dense_safe_radius: float = 2.0
    max_dense_anchors: int = 256
    pos_margin: float = 0.1
    neg_margin: float = 1.4
    log_scale: float = 24.0
    sparse_weight: float = 1.0
    dense_weight: float = 1.0


# -- ground truth (numpy) -------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LossTargets:
    """Ground truth of one pair for :class:`CrossPCRLoss` (numpy; see :meth:`to_torch`).

    :ivar patch_overlap: (N_s, N_t) float32 overlap ratio of each source / target patch pair.
    :ivar source_valid: (N_s,) bool source superpoints that own at least one dense point.
    :ivar target_valid: (N_t,) bool target superpoints that own at least one dense point.
    :ivar source_dense: (M_s, 3) float32 source dense points mapped into the target frame by the
        ground truth [m].
    :ivar target_dense: (M_t, 3) float32 target dense points [m], target frame.
    :ivar dense_correspondences: (K, 2) int64 ``(source row, target row)`` of dense points closer
        than the positive radius under the ground truth.
    :ivar positive_radius: dense positive radius [m].
    :ivar safe_radius: dense negative radius [m].
    """

    patch_overlap: np.ndarray
    source_valid: np.ndarray
    target_valid: np.ndarray
    source_dense: np.ndarray
    target_dense: np.ndarray
    dense_correspondences: np.ndarray
    positive_radius: float
    safe_radius: float

    def to_torch(self, device: torch.device | str) -> TorchTargets:
        """The same ground truth as tensors on ``device``."""
        def put(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device)

        return TorchTargets(
            patch_overlap=put(self.patch_overlap), source_valid=put(self.source_valid),
            target_valid=put(self.target_valid), source_dense=put(self.source_dense),
            target_dense=put(self.target_dense),
            dense_correspondences=put(self.dense_correspondences),
            positive_radius=self.positive_radius, safe_radius=self.safe_radius)


@dataclass(frozen=True, eq=False)
class TorchTargets:
    """:class:`LossTargets` as tensors (same fields, same shapes)."""

    patch_overlap: torch.Tensor
    source_valid: torch.Tensor
    target_valid: torch.Tensor
    source_dense: torch.Tensor
    target_dense: torch.Tensor
    dense_correspondences: torch.Tensor
    positive_radius: float
    safe_radius: float


def point_to_node_partition(points: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Assign every point to its nearest node (superpoint).

    :param points: (N, 3) dense points [m].
    :param nodes: (M, 3) superpoints [m], M >= 1.
    :returns: (N,) int64 node index of each point.
    """
    if len(points) == 0:
        return np.zeros(0, np.int64)
    _, idx = cKDTree(nodes).query(points, k=1)
    return np.asarray(idx, dtype=np.int64)


def patch_overlap_matrix(source_points: np.ndarray, source_node: np.ndarray, num_source: int,
                         target_points: np.ndarray, target_node: np.ndarray, num_target: int,
                         radius: float) -> np.ndarray:
    """Overlap ratio of every source patch with every target patch.

    With both clouds in one frame, the source side of the pair ``(i, j)`` is the share of the
    points of source patch ``i`` that have a point of target patch ``j`` within ``radius``; the
    target side likewise; the overlap is their mean (as in GeoTransformer).

    :param source_points: (N, 3) source dense points, target frame (ground truth applied) [m].
    :param source_node: (N,) int64 patch of each source point, in [0, num_source).
    :param target_points: (M, 3) target dense points [m].
    :param target_node: (M,) int64 patch of each target point, in [0, num_target).
    :param radius: overlap radius [m].
    :returns: (num_source, num_target) float32 overlaps in [0, 1].
    """
    overlap = np.zeros((num_source, num_target), np.float64)
    if len(source_points) == 0 or len(target_points) == 0:
        return overlap.astype(np.float32)
    close = cKDTree(source_points).sparse_distance_matrix(
        cKDTree(target_points), radius, output_type='ndarray')
    a = close['i'].astype(np.int64)
    b = close['j'].astype(np.int64)
    if len(a) == 0:
        return overlap.astype(np.float32)
    src_size = np.bincount(source_node, minlength=num_source).astype(np.float64)
    tgt_size = np.bincount(target_node, minlength=num_target).astype(np.float64)
    sn, tn = source_node[a], target_node[b]
    # Source side: each source point counts once per target patch it reaches.
    key = np.unique(a * num_target + tn)
    np.add.at(overlap, (source_node[key // num_target], key % num_target),
              0.5 / src_size[source_node[key // num_target]])
    # Target side: each target point counts once per source patch it reaches.
    key = np.unique(b * num_source + sn)
    np.add.at(overlap, (key % num_source, target_node[key // num_source]),
              0.5 / tgt_size[target_node[key // num_source]])
    return np.clip(overlap, 0.0, 1.0).astype(np.float32)


def build_targets(source_levels: tuple[np.ndarray, ...] | list[np.ndarray],
                  target_levels: tuple[np.ndarray, ...] | list[np.ndarray],
                  T_target_source: np.ndarray, *, voxel_size: float,
                  config: LossConfig = LossConfig()) -> LossTargets:
    """Ground truth of one pair, on the levels the network sees.

    Dense rows follow ``levels[0]`` and superpoint rows ``levels[-1]``, as the network's
    outputs do.

    :param source_levels: source pyramid, densest first, (N_l, 3) float32 [m], source frame.
    :param target_levels: target pyramid, target frame.
    :param T_target_source: (4, 4) ground truth mapping source points into the target frame.
    :param voxel_size: dense voxel [m]; the [voxels] radii of ``config`` scale with it.
    """
    T = np.asarray(T_target_source, dtype=np.float64)
    src = (np.asarray(source_levels[0], np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    tgt = np.asarray(target_levels[0], np.float32)
    src_nodes = (np.asarray(source_levels[-1], np.float64) @ T[:3, :3].T
                 + T[:3, 3]).astype(np.float32)
    tgt_nodes = np.asarray(target_levels[-1], np.float32)
    src_node = point_to_node_partition(src, src_nodes)
    tgt_node = point_to_node_partition(tgt, tgt_nodes)
    overlap = patch_overlap_matrix(src, src_node, len(src_nodes), tgt, tgt_node, len(tgt_nodes),
                                   config.patch_radius * voxel_size)
    positive_radius = config.dense_positive_radius * voxel_size
    if len(src) and len(tgt):
        close = cKDTree(src).sparse_distance_matrix(cKDTree(tgt), positive_radius,
                                                    output_type='ndarray')
        corr = np.stack([close['i'], close['j']], axis=1).astype(np.int64)
    else:
        corr = np.zeros((0, 2), np.int64)
    return LossTargets(
        patch_overlap=overlap,
        source_valid=np.bincount(src_node, minlength=len(src_nodes)) > 0,
        target_valid=np.bincount(tgt_node, minlength=len(tgt_nodes)) > 0,
        source_dense=src, target_dense=tgt, dense_correspondences=corr.reshape(-1, 2),
        positive_radius=positive_radius, safe_radius=config.dense_safe_radius * voxel_size)


# -- losses (torch) -------------------------------------------------------------------------------
def feature_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between L2-normalised features, ``sqrt(2 - 2 x.y)``.

    :param x: (N, C) unit rows.
    :param y: (M, C) unit rows.
    :returns: (N, M) distances in [0, 2]; clamped below at 1e-4 so the gradient stays finite.
    """
    return torch.sqrt(torch.clamp(2.0 - 2.0 * (x @ y.T), min=1e-8))


def _circle_side(dists: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor,
                 pos_scales: torch.Tensor | None, *, pos_margin: float, neg_margin: float,
                 log_scale: float) -> torch.Tensor | None:
    """Mean circle loss over the rows of ``dists`` that have a positive and a negative."""
    rows = pos.any(dim=1) & neg.any(dim=1)
    if not bool(rows.any()):
        return None
    d, p, n = dists[rows], pos[rows], neg[rows]  # (R, M)
    w_pos = torch.clamp(d.detach() - pos_margin, min=0.0)
    if pos_scales is not None:
        w_pos = w_pos * pos_scales[rows]
    w_neg = torch.clamp(neg_margin - d.detach(), min=0.0)
    lse_pos = torch.logsumexp((log_scale * w_pos * (d - pos_margin)).masked_fill(~p, -math.inf),
                              dim=1)
    lse_neg = torch.logsumexp((log_scale * w_neg * (neg_margin - d)).masked_fill(~n, -math.inf),
                              dim=1)
    floor = torch.log1p(p.sum(dim=1).to(d.dtype) * n.sum(dim=1).to(d.dtype))
    return ((F.softplus(lse_pos + lse_neg) - floor) / log_scale).mean()


def weighted_circle_loss(dists: torch.Tensor, pos_mask: torch.Tensor, neg_mask: torch.Tensor, *,
                         pos_margin: float = 0.1, neg_margin: float = 1.4,
                         log_scale: float = 24.0,
                         pos_scales: torch.Tensor | None = None) -> torch.Tensor:
    """Circle loss over a distance matrix, both ways (rows as anchors, then columns).

    :param dists: (N, M) feature distances.
    :param pos_mask: (N, M) bool positive pairs.
    :param neg_mask: (N, M) bool negative pairs (disjoint from the positives).
    :param pos_margin: ``Delta_p = O_p``.
    :param neg_margin: ``Delta_n = O_n``.
    :param log_scale: ``gamma``.
    :param pos_scales: (N, M) extra weights of the positives (e.g. ``sqrt(overlap)``).
    :returns: scalar, 0 at the optimum; ``0 * dists.sum()`` (still in the graph) when no anchor
        has both a positive and a negative.
    """
    kw = dict(pos_margin=pos_margin, neg_margin=neg_margin, log_scale=log_scale)
    row = _circle_side(dists, pos_mask, neg_mask, pos_scales, **kw)
    col = _circle_side(dists.T, pos_mask.T, neg_mask.T,
                       None if pos_scales is None else pos_scales.T, **kw)
    sides = [s for s in (row, col) if s is not None]
    if not sides:
        return dists.sum() * 0.0
    return sum(sides) / len(sides)


def overlap_aware_circle_loss(source_feats: torch.Tensor, target_feats: torch.Tensor,
                              patch_overlap: torch.Tensor, *,
                              source_valid: torch.Tensor | None = None,
                              target_valid: torch.Tensor | None = None,
                              positive_overlap: float = 0.1, pos_margin: float = 0.1,
                              neg_margin: float = 1.4, log_scale: float = 24.0) -> torch.Tensor:
    """``L_s``: circle loss on superpoint features, positives weighted by ``sqrt(overlap)``.

    :param source_feats: (N_s, C) L2-normalised source superpoint features.
    :param target_feats: (N_t, C) L2-normalised target superpoint features.
    :param patch_overlap: (N_s, N_t) patch overlap ratios under the ground truth.
    :param source_valid: (N_s,) bool superpoints with a patch (others are neither positive nor
        negative); ``None`` = all.
    :param target_valid: (N_t,) bool, likewise.
    :param positive_overlap: overlap above which a pair is positive; overlap 0 is negative.
    :returns: scalar loss.
    """
    dists = feature_distance(source_feats, target_feats)  # (N_s, N_t)
    valid = torch.ones_like(patch_overlap, dtype=torch.bool)
    if source_valid is not None:
        valid = valid & source_valid[:, None]
    if target_valid is not None:
        valid = valid & target_valid[None, :]
    pos = (patch_overlap > positive_overlap) & valid
    neg = (patch_overlap == 0) & valid
    scales = torch.sqrt(patch_overlap.clamp(min=0.0)) * pos
    return weighted_circle_loss(dists, pos, neg, pos_margin=pos_margin, neg_margin=neg_margin,
                                log_scale=log_scale, pos_scales=scales)


def dense_circle_loss(source_feats: torch.Tensor, target_feats: torch.Tensor,
                      source_points: torch.Tensor, target_points: torch.Tensor,
                      correspondences: torch.Tensor, *, positive_radius: float,
                      safe_radius: float, max_anchors: int = 256,
                      generator: torch.Generator | None = None, pos_margin: float = 0.1,
                      neg_margin: float = 1.4, log_scale: float = 24.0) -> torch.Tensor:
    """``L_d``: circle loss on dense features around sampled ground-truth correspondences.

    Up to ``max_anchors`` rows of ``correspondences`` are drawn; the loss runs on the distance
    matrix between their distinct source and target points: positives closer than
    ``positive_radius`` under the ground truth, negatives beyond ``safe_radius``.

    :param source_feats: (M_s, C) L2-normalised source dense features.
    :param target_feats: (M_t, C) L2-normalised target dense features.
    :param source_points: (M_s, 3) source dense points in the target frame (ground truth
        applied) [m].
    :param target_points: (M_t, 3) target dense points [m].
    :param correspondences: (K, 2) int64 ``(source row, target row)`` ground-truth pairs.
    :param positive_radius: positive radius [m].
    :param safe_radius: negative radius [m], >= ``positive_radius``.
    :param max_anchors: correspondences sampled (all when fewer).
    :param generator: CPU generator of the sampling (``None``: the global one).
    :returns: scalar loss; 0 (in the graph) without correspondences.
    """
    k = int(correspondences.shape[0])
    if k == 0:
        return (source_feats.sum() + target_feats.sum()) * 0.0
    if k > max_anchors:
        pick = torch.randperm(k, generator=generator, device='cpu')[:max_anchors]
        correspondences = correspondences[pick.to(correspondences.device)]
    src_idx = torch.unique(correspondences[:, 0])
    tgt_idx = torch.unique(correspondences[:, 1])
    geo = torch.cdist(source_points[src_idx].float(), target_points[tgt_idx].float())
    pos = geo < positive_radius
    neg = geo > safe_radius
    dists = feature_distance(source_feats[src_idx], target_feats[tgt_idx])
    return weighted_circle_loss(dists, pos, neg, pos_margin=pos_margin, neg_margin=neg_margin,
                                log_scale=log_scale)


# -- modules --------------------------------------------------------------------------------------
class OverlapAwareCircleLoss(nn.Module):
    """Thin module over :func:`overlap_aware_circle_loss`."""

    def __init__(self, config: LossConfig = LossConfig()) -> None:
        super().__init__()
        self.config = config

    def forward(self, source_feats: torch.Tensor, target_feats: torch.Tensor,
                targets: TorchTargets) -> torch.Tensor:
        c = self.config
        return overlap_aware_circle_loss(
            source_feats, target_feats, targets.patch_overlap,
            source_valid=targets.source_valid, target_valid=targets.target_valid,
            positive_overlap=c.positive_overlap, pos_margin=c.pos_margin,
            neg_margin=c.neg_margin, log_scale=c.log_scale)


class DenseCircleLoss(nn.Module):
    """Thin module over :func:`dense_circle_loss`."""

    def __init__(self, config: LossConfig = LossConfig()) -> None:
        super().__init__()
        self.config = config

    def forward(self, source_feats: torch.Tensor, target_feats: torch.Tensor,
                targets: TorchTargets,
                generator: torch.Generator | None = None) -> torch.Tensor:
        c = self.config
        return dense_circle_loss(
            source_feats, target_feats, targets.source_dense, targets.target_dense,
            targets.dense_correspondences, positive_radius=targets.positive_radius,
            safe_radius=targets.safe_radius, max_anchors=c.max_dense_anchors,
            generator=generator, pos_margin=c.pos_margin, neg_margin=c.neg_margin,
            log_scale=c.log_scale)


@dataclass(frozen=True)
class LossOutput:
    """Terms of the total loss of one pair (scalar tensors)."""

    total: torch.Tensor
    sparse: torch.Tensor
    dense: torch.Tensor


class CrossPCRLoss(nn.Module):
    """``L = w_s L_s + w_d L_d`` on the four outputs of the network's pairwise step."""

    def __init__(self, config: LossConfig = LossConfig()) -> None:
        super().__init__()
        self.config = config
        self.sparse = OverlapAwareCircleLoss(config)
        self.dense = DenseCircleLoss(config)

    def forward(self, features: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
                targets: TorchTargets, generator: torch.Generator | None = None) -> LossOutput:
        """Loss of one pair.

        :param features: ``(source_dense (M_s, C), source_sparse (N_s, C), target_dense
            (M_t, C), target_sparse (N_t, C))``, L2-normalised, rows as in the pyramid levels.
        :param targets: ground truth from :func:`build_targets`.
        :param generator: CPU generator of the dense anchor sampling.
        """
        src_dense, src_sparse, tgt_dense, tgt_sparse = features
        l_s = self.sparse(src_sparse, tgt_sparse, targets)
        l_d = self.dense(src_dense, tgt_dense, targets, generator)
        total = self.config.sparse_weight * l_s + self.config.dense_weight * l_d
        return LossOutput(total=total, sparse=l_s, dense=l_d)
