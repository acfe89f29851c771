"""Training of :class:`~cross_pcr_ros.model.network.CrossPCRNet` (``cross-pcr train``).

One pair per step (the two clouds of a registration differ too much in size to batch), Adam with
an exponential learning-rate decay per epoch, the loss of :mod:`.loss`, and periodic validation
with the paper's metrics:

- IR: share of the ``top_k`` most similar dense feature matches (each source dense point with
  its nearest target feature) whose residual under the ground truth is below 0.1 m;
- FMR: share of validation pairs with IR above 5 %;
- RR: the full registrar chain (``features.backend=learned``) with the current weights on a few
  validation pairs; RE < 15 deg and TE < 0.3 m for cross-source pairs, RMSE < 0.2 m for
  same-source ones.

Each run is a folder::

    <out>/config.json        resolved train, model, loss and data settings
    <out>/run.json           command, versions, device, world size, data, seeds; one entry
                             per invocation (resumes included)
    <out>/metrics.jsonl      one JSON record per logged train step and per validation (a
                             resume drops those after its checkpoint, which it logs again)
    <out>/val_curve.csv      validation metrics per validation step
    <out>/val_curve.png      the same as a plot (when matplotlib is installed)
    <out>/checkpoints/last.pt, best.pt   model checkpoints (:func:`.checkpoint.save_checkpoint`)
    <out>/checkpoints/state.pt           optimizer, scheduler, step, the anchor sampler's
                                         state (resume; dropout's is not kept)
    <out>/summary.json       written at the end: steps, best validation, checkpoint hashes

Multi-GPU: start under ``torchrun``; with ``WORLD_SIZE > 1`` the process group is initialised
from the environment, each rank trains on its :class:`DistributedSampler` share with DDP, and
only rank 0 validates and writes.
"""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass, field, fields, replace
import datetime
import json
import logging
import math
import os
from pathlib import Path
import platform
import sys
import time
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from ..core.errors import ConfigError
from ..core.geometry import align_vectors, turn_about_centroid
from ..evaluation import metrics
from .checkpoint import read_torch_file, save_checkpoint, sha256_of, stored_model_config
from .data import (_number, DataConfig, open_dataset, random_rotation, rebuild_levels,
                   sample_seeds, split_overlap, TrainingSample)
from .loss import build_targets, CrossPCRLoss, LossConfig, LossTargets
from .network import CrossPCRNet, model_pyramid, ModelConfig
from .pyramid import PyramidTensors

_LOG = logging.getLogger(__name__)

#: Collective timeout of a multi-process run: long enough for rank 0's validation between
#: barriers.
DIST_TIMEOUT = datetime.timedelta(hours=2)
#: Record keys of a validation, in the CSV column order.
VAL_KEYS = ('step', 'epoch', 'loss', 'patch_inlier_ratio', 'inlier_ratio',
            'feature_matching_recall',
            'registration_recall', 'rotation_error_deg', 'translation_error', 'num_pairs',
            'num_rr_pairs', 'time_s')


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run (the model, loss and data have their own configs).

    :ivar data: training data folder (``.npz`` cache, 3DMatch or 3DCSR layout).
    :ivar val_data: validation data folder; empty = no validation (best = last).
    :ivar out: run folder.
    :ivar epochs: passes over the training data.
    :ivar lr: Adam learning rate.
    :ivar weight_decay: Adam weight decay.
    :ivar lr_decay: learning-rate factor applied after each epoch.
    :ivar max_grad_norm: gradient norm clip (0 = off).
    :ivar device: ``auto`` (CUDA when available), ``cpu``, ``cuda``, ``cuda:N``; under torchrun
        each rank takes ``cuda:LOCAL_RANK``.
    :ivar resume: continue the run in ``out`` from its last checkpoint.
    :ivar init: checkpoint whose weights start a new run (fine-tuning, or a changed model):
        every parameter whose name and shape match is copied, the rest keeps its fresh
        initialisation; ignored when resuming.
    :ivar max_steps: stop after this many optimizer steps in total (0 = run all epochs).
    :ivar seed: seed of the data order, the rotation augmentation and the anchor sampling.
    :ivar rotation: extra random source rotation drawn per epoch and sample: ``so3``, ``yaw``
        or ``none`` (cached samples already carry the rotation drawn when they were written).
    :ivar max_rotation_deg: largest angle of that rotation [deg].
    :ivar val_every: validate every this many steps (0 = after each epoch); always at the end.
    :ivar val_pairs: validation pairs for the loss, IR and FMR (the first ones).
    :ivar rr_pairs: of those, pairs registered with the full chain for RR (0 = skip RR).
    :ivar top_k: feature matches per pair for IR.
    :ivar log_every: log a train record every this many steps.
    :ivar checkpoint_every: also save ``last.pt`` every this many steps (0 = at validations
        and at the end only).
    :ivar workers: data loader worker processes (0 = load in the training process).
    :ivar threads: torch intra-op CPU threads of this process (0 = torch's default). On a CPU
        shared with other work, 1 can be several times faster than more.
    """

    data: str
    val_data: str = ''
    out: str = 'runs/train'
    epochs: int = 40
    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95
    max_grad_norm: float = 10.0
    device: str = 'auto'
    resume: bool = False
    init: str = ''
    max_steps: int = 0
    seed: int = 0
    rotation: str = 'so3'
    max_rotation_deg: float = 180.0
    val_every: int = 0
    val_pairs: int = 32
    rr_pairs: int = 4
    top_k: int = 256
    log_every: int = 10
    checkpoint_every: int = 0
    workers: int = 0
    threads: int = 0

    def __post_init__(self) -> None:
        if self.rotation not in ('so3', 'yaw', 'none'):
            raise ConfigError(f'train.rotation: so3, yaw or none, got {self.rotation!r}')
        if self.epochs < 1 or self.lr <= 0 or self.max_steps < 0:
            raise ConfigError('train: need epochs >= 1, lr > 0, max_steps >= 0')
        # A validation of no pair records NaN for every metric; a negative period silently
        # meant "after each epoch" or "never".
        counts = {'val_pairs': (self.val_pairs, 1), 'rr_pairs': (self.rr_pairs, 0),
                  'val_every': (self.val_every, 0), 'log_every': (self.log_every, 1),
                  'checkpoint_every': (self.checkpoint_every, 0), 'workers': (self.workers, 0),
                  'threads': (self.threads, 0), 'top_k': (self.top_k, 1)}
        bad = [f'{name} >= {low} (got {value})' for name, (value, low) in counts.items()
               if value < low]
        if bad:
            raise ConfigError('train: need ' + ', '.join(bad))


@dataclass(frozen=True)
class TrainResult:
    """What a run left behind.

    :ivar run_dir: the run folder.
    :ivar steps: optimizer steps done in total (resumed runs included).
    :ivar epoch: epochs begun.
    :ivar last_checkpoint: path of ``last.pt``.
    :ivar best_checkpoint: path of ``best.pt``.
    :ivar best: the validation record of the best checkpoint (empty without validation).
    :ivar last_val: the last validation record (empty without validation).
    """

    run_dir: Path
    steps: int
    epoch: int
    last_checkpoint: Path
    best_checkpoint: Path
    best: dict[str, Any] = field(default_factory=dict)
    last_val: dict[str, Any] = field(default_factory=dict)


# -- data -----------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PreparedPair:
    """A sample ready for the network: pyramid tensors (CPU) and loss targets."""

    sample: TrainingSample
    source: PyramidTensors
    target: PyramidTensors
    targets: LossTargets


def pyramid_tensors(levels: Sequence[np.ndarray], config: ModelConfig,
                    device: torch.device | str = 'cpu') -> PyramidTensors:
    """Neighbour tables (and input features) of one cloud with a model config's settings."""
    return model_pyramid(levels, config, device)


def rotate_source(sample: TrainingSample, R: np.ndarray, angle_deg: float) -> TrainingSample:
    """The sample with its source rotated by ``R`` about the dense centroid (ground truth
    follows)."""
    levels, A = turn_about_centroid(sample.source_levels, R)
    meta = dict(sample.meta)
    if 'up_source' in meta:
        meta['up_source'] = (R @ np.asarray(meta['up_source'], np.float64)).tolist()
    meta['train_rotation_deg'] = angle_deg
    return TrainingSample(levels, sample.target_levels, sample.T_target_source @ np.linalg.inv(A),
                          meta)


def level_sample(sample: TrainingSample) -> TrainingSample:
    """The sample with both clouds turned about their dense centroids so that gravity up is +z.

    The source's up is ``meta['up_source']``; the target's is the same direction mapped by the
    ground truth. The ground truth follows, so what is left between the clouds is a rotation
    about z. A sample without ``up_source`` is returned unchanged.
    """
    if 'up_source' not in sample.meta:
        return sample
    T = np.asarray(sample.T_target_source, np.float64)
    up_s = np.asarray(sample.meta['up_source'], np.float64)
    z = np.array([0.0, 0.0, 1.0])
    src, A_s = turn_about_centroid(sample.source_levels, align_vectors(up_s, z))
    tgt, A_t = turn_about_centroid(sample.target_levels, align_vectors(T[:3, :3] @ up_s, z))
    meta = {**sample.meta, 'up_source': z.tolist(), 'levelled': True}
    return TrainingSample(src, tgt, A_t @ T @ np.linalg.inv(A_s), meta)


class PairDataset(Dataset):
    """Torch view of a pair dataset: samples fitted to the model, with loss targets.

    :param base: a dataset of :class:`TrainingSample` (see :func:`.data.open_dataset`).
    :param model_config: the model (voxel, levels, radii).
    :param loss_config: the loss (radii of the targets).
    :param max_sparse_points: superpoint cap used when levels are rebuilt.
    :param rotation: per-epoch extra source rotation (``none`` for validation).
    :param max_rotation_deg: its largest angle [deg].
    :param seed: seed of that rotation, drawn from ``(seed, epoch, index)``.
    """

    def __init__(self, base: Any, model_config: ModelConfig, loss_config: LossConfig, *,
                 max_sparse_points: int = 256, rotation: str = 'none',
                 max_rotation_deg: float = 180.0, seed: int = 0) -> None:
        self.base = base
        self.model_config = model_config
        self.loss_config = loss_config
        self.max_sparse_points = max_sparse_points
        self.rotation = rotation
        self.max_rotation_deg = max_rotation_deg
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the random rotations of an epoch."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.base)

    def sample(self, index: int) -> TrainingSample:
        """The sample at ``index``, fitted to the model's pyramid and rotated for the epoch."""
        cfg = self.model_config
        sample = rebuild_levels(self.base[index], voxel_size=cfg.voxel_size,
                                num_levels=cfg.num_levels,
                                max_sparse_points=self.max_sparse_points)
        if self.rotation != 'none':
            rng = np.random.default_rng([self.seed, self.epoch, int(index)])
            R, angle = random_rotation(rng, self.rotation, self.max_rotation_deg,
                                       sample.meta.get('up_source'))
            sample = rotate_source(sample, R, angle)
        if cfg.gravity_aligned:
            sample = level_sample(sample)
        return sample

    def __getitem__(self, index: int) -> PreparedPair:
        sample = self.sample(index)
        cfg = self.model_config
        targets = build_targets(sample.source_levels, sample.target_levels,
                                sample.T_target_source, voxel_size=cfg.voxel_size,
                                config=self.loss_config)
        return PreparedPair(sample, pyramid_tensors(sample.source_levels, cfg),
                            pyramid_tensors(sample.target_levels, cfg), targets)


def init_from(model: CrossPCRNet, path: Path) -> tuple[int, int]:
    """Copy the weights of a checkpoint into ``model`` where names and shapes match.

    :returns: ``(tensors copied, tensors left as they were)``.
    :raises ConfigError: when ``path`` is not a checkpoint or nothing matches.
    """
    payload = read_torch_file(path)
    if not isinstance(payload, dict) or not isinstance(payload.get('state_dict'), dict):
        raise ConfigError(f'--init {path}: not a checkpoint')
    source = payload['state_dict']
    state = model.state_dict()
    match = {k: v for k, v in source.items() if k in state and state[k].shape == v.shape}
    if not match:
        raise ConfigError(f'--init {path}: no parameter of that checkpoint fits this model')
    state.update(match)
    model.load_state_dict(state)
    return len(match), len(state) - len(match)


def _first(batch: list[PreparedPair]) -> PreparedPair:
    return batch[0]


# -- validation metrics ---------------------------------------------------------------------------
def feature_match_inlier_ratio(source_feats: np.ndarray, target_feats: np.ndarray,
                               source_points: np.ndarray, target_points: np.ndarray,
                               T_target_source: np.ndarray, *, top_k: int = 256,
                               threshold: float = metrics.INLIER_THRESHOLD) -> float:
    """IR of the ``top_k`` most similar nearest-feature matches.

    Each source point is matched to the target point of the most similar feature; the
    ``top_k`` matches of highest similarity are kept and scored with
    :func:`~cross_pcr_ros.evaluation.metrics.inlier_ratio`.

    :param source_feats: (N, C) L2-normalised source features.
    :param target_feats: (M, C) L2-normalised target features.
    :param source_points: (N, 3) source points [m], source frame.
    :param target_points: (M, 3) target points [m], target frame.
    :param T_target_source: (4, 4) ground truth.
    :returns: IR in [0, 1] (0 without points).
    """
    if len(source_feats) == 0 or len(target_feats) == 0:
        return 0.0
    rows, cols = _top_feature_matches(source_feats, target_feats, top_k)
    return metrics.inlier_ratio(source_points[rows], target_points[cols], T_target_source,
                                threshold)


def patch_inlier_ratio(source_feats: np.ndarray, target_feats: np.ndarray,
                       patch_overlap: np.ndarray, *, top_k: int = 64) -> float:
    """Share of the ``top_k`` most similar superpoint matches whose patches overlap.

    Each source superpoint is matched to the target superpoint of the most similar feature; of
    the ``top_k`` matches of highest similarity, the share with a patch overlap above 0 under
    the ground truth (GeoTransformer's patch inlier ratio).

    :param source_feats: (N_s, C) L2-normalised source superpoint features.
    :param target_feats: (N_t, C) L2-normalised target superpoint features.
    :param patch_overlap: (N_s, N_t) overlap ratios from :func:`~.loss.build_targets`.
    :returns: PIR in [0, 1] (0 without superpoints).
    """
    if len(source_feats) == 0 or len(target_feats) == 0:
        return 0.0
    rows, cols = _top_feature_matches(source_feats, target_feats, top_k)
    return float(np.mean(np.asarray(patch_overlap)[rows, cols] > 0))


def _top_feature_matches(source_feats: np.ndarray, target_feats: np.ndarray,
                         top_k: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the ``top_k`` most similar nearest-feature matches (non-empty
    inputs), most similar first."""
    sim = np.asarray(source_feats, np.float32) @ np.asarray(target_feats, np.float32).T
    best = np.argmax(sim, axis=1)
    score = sim[np.arange(len(best)), best]
    keep = np.argsort(-score, kind='stable')[:top_k]
    return keep, best[keep]


# -- distributed ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_text: str) -> tuple[_Dist, torch.device]:
    world = int(os.environ.get('WORLD_SIZE', '1'))
    if world <= 1:
        return _Dist(), resolve_device(device_text)
    import torch.distributed as dist

    rank = int(os.environ.get('RANK', '0'))
    local = int(os.environ.get('LOCAL_RANK', '0'))
    if str(device_text).strip().lower().startswith('cuda:'):
        # Each rank takes the GPU of its local rank; resolving cuda:N itself would start a
        # context on GPU N from every rank.
        _LOG.warning('train.device %s: under torchrun each rank uses the GPU of its '
                     'LOCAL_RANK; the index is ignored', device_text)
        device_text = 'cuda'
    # The device asked for must be there (an explicit cuda without CUDA used to train on the
    # CPU without a word); each rank then takes the GPU of its local rank. That GPU is made
    # current first: resolving auto or cuda starts CUDA on the current device, which would
    # otherwise be GPU 0 for every rank (a context each there, and a failure on GPUs in
    # exclusive-process mode).
    if (not str(device_text).strip().lower().startswith('cpu') and torch.cuda.is_available()
            and local < torch.cuda.device_count()):
        torch.cuda.set_device(local)
    wanted = resolve_device(device_text)
    if wanted.type == 'cuda':
        if local >= torch.cuda.device_count():
            raise ConfigError(f'train.device: LOCAL_RANK {local} but only '
                              f'{torch.cuda.device_count()} CUDA device(s) exist')
        device = torch.device('cuda', local)
        torch.cuda.set_device(device)
        backend = 'nccl'
    else:
        device = torch.device('cpu')
        backend = 'gloo'
    if not dist.is_initialized():
        # The other ranks wait at a barrier while rank 0 validates (minutes, on the CPU-heavy
        # registrar): NCCL's default timeout could abort them all.
        dist.init_process_group(backend=backend, timeout=DIST_TIMEOUT)
    return _Dist(rank, world, local), device


def resolve_device(text: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; ``cpu``, ``cuda`` or ``cuda:N`` that exists:
    the devices the extractor takes too (its validation runs the extractor), checked before
    any data is opened.

    :raises ConfigError: a malformed or unsupported name, or a CUDA device that is not there.
    """
    from .extractor import resolve_device as extractor_device

    return extractor_device(text, name='train.device')


# -- the run --------------------------------------------------------------------------------------
class _RunFiles:
    """Paths of a run folder."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.config = root / 'config.json'
        self.run = root / 'run.json'
        self.metrics = root / 'metrics.jsonl'
        self.csv = root / 'val_curve.csv'
        self.png = root / 'val_curve.png'
        self.summary = root / 'summary.json'
        self.checkpoints = root / 'checkpoints'
        self.last = self.checkpoints / 'last.pt'
        self.best = self.checkpoints / 'best.pt'
        self.state = self.checkpoints / 'state.pt'


def train(config: TrainConfig, *, model_config: ModelConfig | None = None,
          loss_config: LossConfig = LossConfig(), data_config: DataConfig | None = None,
          command: Sequence[str] | None = None,
          on_step: Callable[[int, int, dict[str, Any]], None] | None = None) -> TrainResult:
    """Train (or resume training) and write the run folder.

    :param config: run settings.
    :param model_config: the network; ``None`` = the defaults, or the checkpoint's on resume (a
        resumed run always keeps the config it started with).
    :param loss_config: loss hyper-parameters.
    :param data_config: augmentation of real-data layouts (3DMatch, 3DCSR), made on the fly;
        its voxel and levels follow the model. Cached ``.npz`` samples keep the augmentation
        they were written with (plus ``config.rotation``).
    :param command: the command line recorded in ``run.json``.
    :param on_step: progress callback ``(step, total_steps, record)`` after each step (rank 0).
    :returns: a :class:`TrainResult`.
    :raises ConfigError: the run folder already holds a run and ``resume`` is off, or settings
        are invalid.
    :raises InputError: missing or unreadable data.
    """
    dist_info, device = _init_distributed(config.device)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    files = _RunFiles(Path(config.out))
    resume_state = None
    if files.last.exists() and not config.resume:
        raise ConfigError(f'{files.root} already holds a run; pass --resume to continue it or '
                          f'choose another --out')
    if config.resume:
        if files.last.exists() and files.state.exists():
            payload = read_torch_file(files.last)
            if not isinstance(payload, dict) or not isinstance(payload.get('config'), dict):
                raise ConfigError(f'{files.last}: not a checkpoint of this trainer')
            stored = ModelConfig.from_dict(payload['config'])
            if model_config is not None and model_config != stored:
                raise ConfigError(f'{files.last}: the run was started with another model '
                                  f'config; resume without model overrides')
            model_config = stored
            state = read_torch_file(files.state)
            steps = (payload.get('extra', {}).get('step'),
                     state.get('step') if isinstance(state, dict) else None)
            if steps[0] != steps[1]:
                if not isinstance(state, dict) or 'model' not in state:
                    raise ConfigError(f'{files.root}: {files.last.name} is from step {steps[0]} '
                                      f'and {files.state.name} from step {steps[1]} (the run '
                                      'stopped between writing them): it cannot be resumed '
                                      'consistently')
                # The state holds the weights of its own step: the run goes on from there.
                _LOG.warning('%s: %s is from step %s and %s from step %s (the run stopped '
                             'between writing them): resuming from step %s', files.root,
                             files.last.name, steps[0], files.state.name, steps[1], steps[1])
            resume_state = (payload, state)
        elif files.last.exists():
            # Weights without the optimiser's state (a run stopped before its first state
            # was written, or a state file removed): starting over would overwrite them.
            raise ConfigError(f'{files.root} holds {files.last.name} but no '
                              f'{files.state.name}: it cannot be resumed; choose another --out '
                              f'or remove the folder')
        else:
            _LOG.warning('%s: nothing to resume, starting a new run', files.root)
    if model_config is None and config.init and resume_state is None:
        # Fine-tuning without model settings: the model of the checkpoint it starts from (the
        # defaults would leave its unmatched tensors, and its input kind, behind).
        model_config = stored_model_config(config.init)
        _LOG.info("--init %s: its model config is this run's", config.init)
    model_config = model_config or ModelConfig()
    torch.manual_seed(config.seed + dist_info.rank)

    data_config = replace(data_config or DataConfig(), voxel_size=model_config.voxel_size,
                          num_levels=model_config.num_levels)
    base_train = open_dataset(config.data, data_config, augment=True, seed=config.seed)
    test_seeds = split_overlap(sample_seeds(base_train), 'test')
    if test_seeds:
        _LOG.warning('training data holds %d benchmark test seeds (1000-1099), e.g. %s',
                     len(test_seeds), test_seeds[:3])
    max_sparse = _max_sparse(base_train)
    # The point caps of the clouds the network learns on, recorded in its checkpoints: a
    # registrar with larger caps gives it more superpoints than it ever attended over.
    caps = {'max_dense_points': _max_dense(base_train), 'max_sparse_points': max_sparse}
    train_data = PairDataset(base_train, model_config, loss_config, max_sparse_points=max_sparse,
                             rotation=config.rotation, max_rotation_deg=config.max_rotation_deg,
                             seed=config.seed)
    val_data = None
    if config.val_data:
        base_val = open_dataset(config.val_data, data_config, augment=False,
                                seed=config.seed + 1)
        # The validation pairs choose best.pt: test seeds there, or the training rooms
        # themselves, make the choice a look at data it is later judged on.
        val_seeds = sample_seeds(base_val)
        test_val = split_overlap(val_seeds, 'test')
        if test_val:
            _LOG.warning('validation data holds %d benchmark test seeds (1000-1099), e.g. %s: '
                         'best.pt is chosen on them', len(test_val), test_val[:3])
        shared = sorted(set(val_seeds) & set(sample_seeds(base_train)))
        if shared:
            _LOG.warning('validation and training data share %d seeds, e.g. %s',
                         len(shared), shared[:3])
        val_data = PairDataset(base_val, model_config, loss_config, max_sparse_points=max_sparse)

    model = CrossPCRNet(model_config)
    if config.init and resume_state is None:
        copied, fresh = init_from(model, Path(config.init))
        _LOG.info('initialised %d tensors from %s; %d keep their fresh values', copied,
                  config.init, fresh)
    model = model.to(device)
    criterion = CrossPCRLoss(loss_config)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr,
                                 weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=config.lr_decay)
    anchors = torch.Generator().manual_seed(config.seed * 1000 + dist_info.rank)
    step, best, history = 0, {}, []
    fixed = _fixed_settings(config, len(train_data), dist_info.world_size, loss_config)
    if resume_state is not None:
        payload, state = resume_state
        _check_resumed_settings(state, config, len(train_data), dist_info.world_size,
                                loss_config)
        try:
            model.load_state_dict(state.get('model', payload['state_dict']), strict=True)
            optimizer.load_state_dict(state['optimizer'])
            scheduler.load_state_dict(state['scheduler'])
            step = int(state['step'])
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise ConfigError(f'{files.state}: not a training state this run can resume from '
                              f'({type(exc).__name__}: {exc})') from exc
        best = dict(state.get('best', {}))
        history = list(state.get('history', []))
        if 'anchor_rng' in state:
            anchors.set_state(state['anchor_rng'])
        _LOG.info('resumed %s at step %d', files.root, step)

    net: torch.nn.Module = model
    if dist_info.world_size > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(
            model, device_ids=[device.index] if device.type == 'cuda' else None)

    per_rank = math.ceil(len(train_data) / dist_info.world_size)
    total = config.epochs * per_rank
    if config.max_steps:
        total = min(total, config.max_steps)
    if dist_info.main:
        files.root.mkdir(parents=True, exist_ok=True)
        if resume_state is None:  # leftovers of a run that stopped before its first checkpoint
            for stale in (files.metrics, files.csv, files.png, files.run, files.summary):
                stale.unlink(missing_ok=True)
        else:
            # Records logged after the checkpoint resumed from: the resumed run makes them
            # again (they used to appear twice).
            _drop_records_after(files.metrics, step,
                                validation_too=bool(resume_state[1].get('validating')))
        _write_json(files.config, {
            'train': asdict(config), 'model': model_config.to_dict(),
            'loss': asdict(loss_config),
            'data': {'train': _describe(base_train), 'val': _describe(val_data and val_data.base),
                     'max_sparse_points': max_sparse}})
        _record_invocation(files, command, device, dist_info, config, len(train_data),
                           0 if val_data is None else len(val_data), step,
                           sample_seeds={'train': _seed_range(base_train),
                                         'val': _seed_range(val_data and val_data.base)})

    last_val: dict[str, Any] = history[-1] if history else {}

    def checkpoint_validated(step: int, epoch: int,
                             train_loss: float | None) -> tuple[dict[str, Any], dict[str, Any]]:
        """Validate the weights of ``step`` (written to ``last.pt``), record the result and
        save ``last.pt``, ``best.pt`` (when better) and the state with it; returns the
        validation record and the best record."""
        val = validate(model, val_data, config, loss_config, step=step, epoch=epoch,
                       checkpoint=files.last, device=device)
        if val:
            history.append(val)
            _append_jsonl(files.metrics, {'type': 'val', **val})
            _write_curve(files, history)
        improved = not best or _better(val, best)
        new_best = dict(val) if improved else best
        extra = _extra(config, step, epoch, {'loss': train_loss}, val, caps)
        save_checkpoint(files.last, model, model_config, extra)
        if improved:
            save_checkpoint(files.best, model, model_config, extra)
        _save_state(files.state, model, optimizer, scheduler, step, new_best, history,
                    anchors, fixed, extra, validating=False)
        return val, new_best

    if resume_state is not None and dist_info.main:
        state = resume_state[1]
        extra = dict(state.get('extra') or resume_state[0].get('extra', {}))
        if state.get('model') is not None and resume_state[0].get('extra', {}).get('step') != step:
            # last.pt is of another step than the state resumed from: the state's weights.
            save_checkpoint(files.last, model, model_config, extra)
        if state.get('validating'):
            # The run stopped in the validation of its last checkpoint: it is done now.
            _LOG.info('validating step %d, which the run stopped in', step)
            last_val, best = checkpoint_validated(step, int(extra.get('epoch', 0)),
                                                  extra.get('train_loss'))
    _barrier(dist_info)
    epoch = step // per_rank
    while step < total:
        train_data.set_epoch(epoch)
        order = _epoch_order(len(train_data), epoch, config.seed, dist_info)
        skip = step - epoch * per_rank
        loader = DataLoader(train_data, batch_size=1, sampler=order[skip:],
                            num_workers=config.workers, collate_fn=_first)
        model.train()
        ready = time.perf_counter()
        for pair in loader:
            tick = time.perf_counter()
            data_time = tick - ready
            out = net(pair.source.to(device), pair.target.to(device))
            terms = criterion(out, pair.targets.to_torch(device), anchors)
            optimizer.zero_grad(set_to_none=True)
            terms.total.backward()
            if config.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.max_grad_norm)
            optimizer.step()
            step += 1
            lr = optimizer.param_groups[0]['lr']
            epoch_done = step % per_rank == 0
            if epoch_done:
                scheduler.step()
            record = {'type': 'train', 'step': step, 'epoch': epoch,
                      'loss': float(terms.total.detach()),
                      'loss_sparse': float(terms.sparse.detach()),
                      'loss_dense': float(terms.dense.detach()),
                      'lr': lr,
                      'step_time_s': time.perf_counter() - tick, 'data_time_s': data_time,
                      'sample': pair.sample.name}
            if dist_info.main:
                if step % config.log_every == 0 or step == 1 or step == total:
                    _append_jsonl(files.metrics, record)
                    _LOG.info('step %d/%d loss %.4f (sparse %.4f, dense %.4f) %.2f s', step,
                              total, record['loss'], record['loss_sparse'],
                              record['loss_dense'], record['step_time_s'])
                if on_step is not None:
                    on_step(step, total, record)
            validate_now = step == total or (
                config.val_every > 0 and step % config.val_every == 0) or (
                config.val_every == 0 and epoch_done)
            if validate_now or (config.checkpoint_every and step % config.checkpoint_every == 0):
                if dist_info.main:
                    extra = _extra(config, step, epoch, record, last_val, caps)
                    save_checkpoint(files.last, model, model_config, extra)
                    # The optimiser's state of the same step at once, before a validation
                    # that may take minutes: a run stopped in it resumes from this step, and
                    # validates it first.
                    _save_state(files.state, model, optimizer, scheduler, step, best, history,
                                anchors, fixed, extra, validating=validate_now)
                    if validate_now:
                        last_val, best = checkpoint_validated(step, epoch, record['loss'])
                _barrier(dist_info)
            if step >= total:
                break
            ready = time.perf_counter()
        epoch += 1
    if dist_info.main:
        summary = {'steps': step, 'epoch': epoch, 'best': best, 'last_val': last_val,
                   'last_checkpoint': files.last.name,
                   'last_sha256': sha256_of(files.last) if files.last.exists() else None,
                   'best_checkpoint': files.best.name,
                   'best_sha256': sha256_of(files.best) if files.best.exists() else None}
        _write_json(files.summary, summary)
    _barrier(dist_info)
    return TrainResult(files.root, step, epoch, files.last, files.best, best, last_val)


def validate(model: CrossPCRNet, data: PairDataset | None, config: TrainConfig,
             loss_config: LossConfig, *, step: int, epoch: int, checkpoint: Path | None,
             device: torch.device) -> dict[str, Any]:
    """Loss, PIR, IR and FMR on the first ``val_pairs`` pairs, RR on the first ``rr_pairs``.

    :param checkpoint: the current weights on disk, for the registrar (RR); ``None`` skips RR.
    :returns: a record with the keys of :data:`VAL_KEYS` (``nan`` where a metric did not run);
        empty without validation data.
    """
    if data is None or len(data) == 0:
        return {}
    tick = time.perf_counter()
    criterion = CrossPCRLoss(loss_config)
    gen = torch.Generator().manual_seed(12345)
    count = min(len(data), config.val_pairs)
    losses, ratios, patches, samples = [], [], [], []
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        for k in range(count):
            pair = data[k]
            out = model(pair.source.to(device), pair.target.to(device))
            losses.append(float(criterion(out, pair.targets.to_torch(device), gen).total))
            src_dense, src_sparse, tgt_dense, tgt_sparse = (t.detach().cpu().numpy()
                                                            for t in out)
            patches.append(patch_inlier_ratio(src_sparse, tgt_sparse,
                                              pair.targets.patch_overlap))
            ratios.append(feature_match_inlier_ratio(
                src_dense, tgt_dense, pair.sample.source_levels[0],
                pair.sample.target_levels[0], pair.sample.T_target_source, top_k=config.top_k))
            samples.append(pair.sample)
    model.train(was_training)
    rr = {'registration_recall': math.nan, 'rotation_error_deg': math.nan,
          'translation_error': math.nan, 'num_rr_pairs': 0}
    if checkpoint is not None and config.rr_pairs > 0:
        rr = registration_recall(checkpoint, samples[:config.rr_pairs], model.config, device)
    return {'step': step, 'epoch': epoch, 'loss': float(np.mean(losses)),
            'patch_inlier_ratio': float(np.mean(patches)),
            'inlier_ratio': float(np.mean(ratios)),
            'feature_matching_recall': metrics.feature_matching_recall(ratios),
            **rr, 'num_pairs': count, 'time_s': time.perf_counter() - tick}


def registration_recall(checkpoint: Path, samples: Sequence[TrainingSample],
                        model_config: ModelConfig, device: torch.device) -> dict[str, Any]:
    """RR of the full registrar chain with the weights of ``checkpoint``.

    :returns: ``registration_recall``, mean ``rotation_error_deg`` / ``translation_error`` over
        the successes, ``num_rr_pairs``; ``nan`` metrics when the learned backend cannot run.
    """
    from ..core import Registrar, RegistrarConfig
    from ..core.errors import CrossPCRError

    # The sparse cap the samples were made with: their largest sparse level, sources and
    # targets alike (the sources alone would thin the maps below what training saw).
    max_sparse = max((max(len(s.source_levels[-1]), len(s.target_levels[-1]))
                      for s in samples), default=256)
    max_dense = max((max(len(s.source_levels[0]), len(s.target_levels[0]))
                     for s in samples), default=5000)
    overrides = {'features.backend': 'learned', 'features.checkpoint': str(checkpoint),
                 'features.device': str(device), 'pyramid.voxel_size': model_config.voxel_size,
                 'pyramid.num_levels': model_config.num_levels,
                 'pyramid.max_dense_points': max(100, max_dense),
                 'pyramid.max_sparse_points': max(16, max_sparse)}
    out = {'registration_recall': math.nan, 'rotation_error_deg': math.nan,
           'translation_error': math.nan, 'num_rr_pairs': 0}
    try:
        registrar = Registrar(RegistrarConfig().replace(**overrides))
    except (CrossPCRError, ImportError) as err:
        _LOG.warning('RR skipped: the learned backend does not run (%s)', err)
        return out
    success, re_ok, te_ok = [], [], []
    for sample in samples:
        source, target = sample.source_levels[0], sample.target_levels[0]
        try:
            # Levelled samples have gravity along -z in both clouds.
            gravity = (np.array([0.0, 0.0, -1.0])
                       if model_config.gravity_aligned and sample.meta.get('levelled') else None)
            result = registrar.register(source, target, gravity_source=gravity)
        except CrossPCRError as err:
            _LOG.info('RR: %s failed: %s', sample.name, err)
            success.append(False)
            continue
        T = np.asarray(result.T_target_source, np.float64)
        re, te = metrics.transform_errors(T, sample.T_target_source)
        rmse = metrics.alignment_rmse(source, T, sample.T_target_source)
        ok = metrics.is_success(re, te, rmse=rmse, criterion=(
            metrics.RMSE if sample.same_source else metrics.CROSS_SOURCE))
        _LOG.debug('RR %s: RE %.1f deg, TE %.3f m, RMSE %.3f m, %s', sample.name, re, te, rmse,
                   'ok' if ok else 'fail')
        success.append(ok)
        if ok:
            re_ok.append(re)
            te_ok.append(te)
    out.update(registration_recall=metrics.registration_recall(success),
               rotation_error_deg=float(np.mean(re_ok)) if re_ok else math.nan,
               translation_error=float(np.mean(te_ok)) if te_ok else math.nan,
               num_rr_pairs=len(success))
    return out


# -- helpers --------------------------------------------------------------------------------------
def _data_cap(dataset: Any, name: str) -> int:
    """The point cap ``name`` (``max_dense_points``, ``max_sparse_points``) the dataset's
    samples were made with: its config's, else (a folder of ``cross-pcr synth`` samples) the
    one its first sample records, else (samples written before they recorded it)
    ``DataConfig``'s default."""
    if hasattr(dataset, 'config'):
        return int(getattr(dataset.config, name))
    if dataset is not None and len(dataset):
        value = dataset[0].meta.get(name)
        if isinstance(value, int) and value > 0:
            return value
    return int(getattr(DataConfig(), name))


def _max_dense(dataset: Any) -> int:
    return _data_cap(dataset, 'max_dense_points')


def _max_sparse(dataset: Any) -> int:
    return _data_cap(dataset, 'max_sparse_points')


def _seed_range(dataset: Any) -> list[int] | None:
    seeds = sample_seeds(dataset) if dataset is not None else None
    return [min(seeds), max(seeds)] if seeds else None


def _describe(dataset: Any) -> dict[str, Any] | None:
    if dataset is None:
        return None
    info: dict[str, Any] = {'type': type(dataset).__name__, 'size': len(dataset)}
    for attr in ('folder',):
        if hasattr(dataset, attr):
            info[attr] = Path(getattr(dataset, attr)).as_posix()
    seeds = _seed_range(dataset)
    if seeds:
        info['seeds'] = seeds
    if hasattr(dataset, 'config'):
        info['config'] = dataset.config.to_dict()
    return info


def _epoch_order(n: int, epoch: int, seed: int, dist_info: _Dist) -> list[int]:
    if dist_info.world_size > 1:
        from torch.utils.data.distributed import DistributedSampler

        sampler = DistributedSampler(range(n), num_replicas=dist_info.world_size,
                                     rank=dist_info.rank, shuffle=True, seed=seed)
        sampler.set_epoch(epoch)
        return list(sampler)
    gen = torch.Generator().manual_seed(seed * 100003 + epoch)
    return torch.randperm(n, generator=gen, device='cpu').tolist()


def _better(a: dict[str, Any], b: dict[str, Any]) -> bool:
    def key(r: dict[str, Any]) -> tuple[float, float, float, float]:
        def val(name: str, worst: float = -math.inf) -> float:
            v = r.get(name, math.nan)
            return worst if v is None or not math.isfinite(v) else float(v)
        # Higher is better for the rates, lower for the loss: a missing or non-finite value
        # is the worst of each (a diverged, NaN loss never wins a tie).
        return (val('registration_recall'), val('patch_inlier_ratio'), val('inlier_ratio'),
                -val('loss', math.inf))
    if not a:
        return False
    return key(a) > key(b)


#: Settings a resumed run must keep: the optimiser's and scheduler's state carry the first
#: three, and the data order and augmentation of the epochs done depend on the others.
RESUME_FIXED = ('lr', 'weight_decay', 'lr_decay', 'seed', 'data', 'rotation', 'max_rotation_deg')


def _fixed_settings(config: TrainConfig, num_train: int, world_size: int,
                    loss_config: LossConfig | None = None) -> dict[str, Any]:
    # The number of ranks too: each rank's share of an epoch, and so the epoch of a step, the
    # learning-rate decay and the samples of the epoch cut short, follow from it. The loss
    # too: a resume without the run's --loss settings went on with the defaults.
    fixed = {**{name: getattr(config, name) for name in RESUME_FIXED}, 'num_train': num_train,
             'world_size': world_size}
    if loss_config is not None:
        fixed['loss'] = asdict(loss_config)
    return fixed


def _check_resumed_settings(state: dict, config: TrainConfig, num_train: int,
                            world_size: int, loss_config: LossConfig | None = None) -> None:
    """Refuse a resume with other :data:`RESUME_FIXED` settings, another number of
    training samples or of ranks, than the run's state was written with (the optimiser's state
    would keep the old ones while the run's files recorded the new; a state of an older version
    of this trainer has no record and is not checked)."""
    stored = state.get('settings')
    if not isinstance(stored, dict):
        return
    now = _fixed_settings(config, num_train, world_size, loss_config)
    changed = [f'{name} {stored[name]!r} (now {now[name]!r})' for name in now
               if name in stored and stored[name] != now[name] and name != 'loss']
    if isinstance(stored.get('loss'), dict) and 'loss' in now:
        changed += [f'--loss {key}={stored["loss"][key]!r} (now {value!r})'
                    for key, value in now['loss'].items()
                    if key in stored['loss'] and stored['loss'][key] != value]
    if changed:
        raise ConfigError('the run to resume was started with ' + ', '.join(changed)
                          + ': resume with its settings, or start a new run (--init takes '
                          'its weights)')


def _save_state(path: Path, model, optimizer, scheduler, step: int, best, history, anchors,
                settings: dict[str, Any], extra: dict[str, Any], *, validating: bool) -> None:
    """What ``--resume`` needs of ``step``, written whole or not at all (a temporary file
    renamed over the old one): the model's weights (so a run stopped between writing
    ``last.pt`` and this file resumes from this step), the optimiser's, scheduler's and
    sampler's state, the settings it holds (:data:`RESUME_FIXED`), the checkpoint's ``extra``,
    and ``validating``: whether the validation of this step is still to come (a resume then
    runs it first)."""
    tmp = path.with_name(path.name + '.tmp')
    weights = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    torch.save({'model': weights, 'optimizer': optimizer.state_dict(),
                'scheduler': scheduler.state_dict(), 'step': step, 'best': best,
                'history': history, 'anchor_rng': anchors.get_state(), 'settings': settings,
                'extra': _jsonable(extra), 'validating': validating}, tmp)
    os.replace(tmp, path)


def _extra(config: TrainConfig, step: int, epoch: int, record: dict[str, Any],
           val: dict[str, Any], caps: dict[str, int]) -> dict[str, Any]:
    return {'step': step, 'epoch': epoch, 'seed': config.seed, 'data': config.data,
            'train_loss': record.get('loss'), 'val': _jsonable(val),
            'trained_with': 'cross_pcr_ros.model.train', 'caps': dict(caps)}


def _record_invocation(files: _RunFiles, command: Sequence[str] | None, device: torch.device,
                       dist_info: _Dist, config: TrainConfig, num_train: int, num_val: int,
                       step: int, sample_seeds: dict[str, list[int] | None]) -> None:
    from .. import __version__

    entry = {
        'command': list(command) if command is not None else list(sys.argv),
        'started': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
        'start_step': step,
        'versions': {'cross_pcr_ros': __version__, 'python': platform.python_version(),
                     'torch': torch.__version__, 'numpy': np.__version__},
        'device': str(device),
        'device_name': (torch.cuda.get_device_name(device) if device.type == 'cuda'
                        else platform.processor() or platform.machine()),
        'world_size': dist_info.world_size,
        'data': config.data, 'val_data': config.val_data,
        # The seed of the augmentation and the sample order (and of the weights' start), and
        # the first and last seed of the synthetic samples (None for real data).
        'data_seed': config.seed, 'sample_seeds': sample_seeds,
        'train': asdict(config),
        'num_train_pairs': num_train, 'num_val_pairs': num_val,
    }
    document = {'invocations': []}
    if files.run.exists():
        try:
            document = json.loads(files.run.read_text())
        except ValueError:
            pass
    document.setdefault('invocations', []).append(entry)
    _write_json(files.run, document)


def _write_curve(files: _RunFiles, history: list[dict[str, Any]]) -> None:
    with open(files.csv, 'w', newline='') as f:
        writer = csv.DictWriter(f, fieldnames=VAL_KEYS, extrasaction='ignore')
        writer.writeheader()
        for row in history:
            writer.writerow(row)
    try:
        import matplotlib
        matplotlib.use('Agg')
        import matplotlib.pyplot as plt
    except ImportError:
        if not getattr(_write_curve, 'warned', False):
            _LOG.info('matplotlib is not installed: wrote %s, no plot (pip install matplotlib)',
                      files.csv)
            _write_curve.warned = True
        return
    steps = [r['step'] for r in history]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for name, label in (('patch_inlier_ratio', 'PIR (sparse)'), ('inlier_ratio', 'IR (dense)'),
                        ('feature_matching_recall', 'FMR'),
                        ('registration_recall', 'RR')):
        top.plot(steps, [r.get(name, math.nan) for r in history], marker='o', label=label)
    top.set_ylim(0, 1)
    top.set_ylabel('validation')
    top.legend()
    bottom.plot(steps, [r.get('loss', math.nan) for r in history], marker='o', color='k')
    bottom.set_ylabel('validation loss')
    bottom.set_xlabel('step')
    fig.tight_layout()
    fig.savefig(files.png, dpi=100)
    plt.close(fig)


def _barrier(dist_info: _Dist) -> None:
    if dist_info.world_size > 1:
        import torch.distributed as dist

        dist.barrier()


def _drop_records_after(path: Path, step: int, *, validation_too: bool = False) -> None:
    """Rewrite the JSON-lines file ``path`` (whole, or not at all) without its records of
    steps after ``step``, and with ``validation_too`` without the validation record of
    ``step`` itself (a validation the resume runs again); a line that is not a record (a
    write cut short) goes too."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if not isinstance(record, dict):
            continue
        at = int(record.get('step', 0))
        if at < step or (at == step and not (validation_too and record.get('type') == 'val')):
            kept.append(line)
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(''.join(f'{line}\n' for line in kept))
    os.replace(tmp, path)


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    with open(path, 'a') as f:
        f.write(json.dumps(_jsonable(record)) + '\n')


def _write_json(path: Path, document: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(json.dumps(_jsonable(document), indent=2) + '\n')
    os.replace(tmp, path)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (np.floating, np.integer)):
        return _jsonable(value.item())
    if isinstance(value, Path):
        return value.as_posix()
    return value


def train_config_from(**values: Any) -> TrainConfig:
    """A :class:`TrainConfig` from keyword values, ``None`` meaning the default."""
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f'train: unknown settings {unknown}')
    base = TrainConfig(data=str(values.pop('data')))
    return replace(base, **{k: v for k, v in values.items() if v is not None})



def loss_config_from(overrides: dict[str, Any]) -> LossConfig:
    """A :class:`LossConfig` with some fields changed.

    :raises ConfigError: an unknown name, a value that is not a finite number of the field's
        kind (an int takes no real number: 1.9 anchors were 1), or one out of its range: radii,
        ``log_scale`` and anchors above 0 (a scale of 0 made the loss NaN), the safe radius at
        least the positive one, ``positive_overlap`` in [0, 1) (1.0 made no pair positive),
        margins and weights not negative.
    """
    known = {f.name: f for f in fields(LossConfig)}
    unknown = sorted(set(overrides) - set(known))
    if unknown:
        raise ConfigError(f'loss: unknown keys {unknown}; one of {", ".join(known)}')
    base = LossConfig()
    config = replace(base, **{k: _number(f'loss {k}', v, type(getattr(base, k)))
                              for k, v in overrides.items()})
    positive = ('patch_radius', 'dense_positive_radius', 'dense_safe_radius', 'log_scale',
                'max_dense_anchors')
    for name in positive:
        if not getattr(config, name) > 0:
            raise ConfigError(f'loss {name} must be > 0, got {getattr(config, name)}')
    for name in ('pos_margin', 'neg_margin', 'sparse_weight', 'dense_weight'):
        if getattr(config, name) < 0:
            raise ConfigError(f'loss {name} must be >= 0, got {getattr(config, name)}')
    if not 0 <= config.positive_overlap < 1:
        raise ConfigError(f'loss positive_overlap must be in [0, 1), got '
                          f'{config.positive_overlap}')
    if config.dense_safe_radius < config.dense_positive_radius:
        raise ConfigError(f'loss dense_safe_radius ({config.dense_safe_radius}) must be at least '
                          f'dense_positive_radius ({config.dense_positive_radius})')
    return config
