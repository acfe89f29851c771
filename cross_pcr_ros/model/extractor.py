"""The learned feature backend (``features.backend: learned``) behind the core's interface.

:meth:`LearnedExtractor.encode` runs the per-cloud part of :class:`CrossPCRNet` (kept on the
device in the returned state, so a map is encoded once), :meth:`LearnedExtractor.pair` the
attention backbone for one source/target pair.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import replace
from pathlib import Path
import threading
import weakref

import numpy as np
import torch
import torch.nn.functional as F

from ..core.config import FeatureConfig
from ..core.errors import ConfigError, InputError, MissingDependencyError
from ..core.features import CloudFeatures, FeatureInput, PairFeatures
from .checkpoint import load_checkpoint, read_bytes, read_model_config
from ..core.geometry import align_vectors, turn_about_centroid
from .inputs import input_features, same_normals
from .network import Encoded, model_pyramid

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / 'weights' / 'default.pt'
#: The point caps of the clouds the shipped checkpoint was trained on (``DataConfig``'s
#: defaults, docs/training.md), which its file predates recording (newer checkpoints hold
#: theirs in ``extra['caps']``).
SHIPPED_CAPS = {'max_dense_points': 5000, 'max_sparse_points': 256}
"""Checkpoint used when ``features.checkpoint`` is empty."""

_log = logging.getLogger(__name__)


def check_pyramid(model_config, name: str, scale_to_checkpoint: bool, num_levels: int,
                  voxel_size: float) -> None:
    """Whether clouds of this pyramid depth and voxel [m] suit a checkpoint trained with
    ``model_config`` (a :class:`~cross_pcr_ros.model.network.ModelConfig`; ``name`` for the
    message).

    :raises ConfigError: on another depth, or another voxel with ``scale_to_checkpoint`` off.
    """
    if num_levels != model_config.num_levels:
        raise ConfigError(f'pyramid.num_levels={num_levels} but checkpoint {name} was trained '
                          f'with {model_config.num_levels} levels; set pyramid.num_levels to '
                          'match')
    if not (math.isclose(voxel_size, model_config.voxel_size, rel_tol=1e-6)
            or scale_to_checkpoint):
        raise ConfigError(f'pyramid.voxel_size={voxel_size:g} m but checkpoint {name} was '
                          f'trained with voxel_size {model_config.voxel_size:g} m; set '
                          'pyramid.voxel_size to match, or features.scale_to_checkpoint=true to '
                          'scale the clouds for it')


def check_config(features: FeatureConfig, num_levels: int, voxel_size: float) -> None:
    """What building a :class:`LearnedExtractor` of ``features`` for this pyramid would
    refuse, checked without building it (a node checks a parameter change so): the checkpoint
    file and its model config (read once per file version).

    :raises MissingDependencyError: no checkpoint file. :raises ConfigError: a file that is no
        checkpoint, or a pyramid it does not suit.
    """
    path = Path(features.checkpoint).expanduser() if features.checkpoint else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise MissingDependencyError(f'features.checkpoint: no file at {path}')
    stat = path.stat()
    check_pyramid(read_model_config(str(path), stat.st_mtime_ns, stat.st_size), path.name,
                  features.scale_to_checkpoint, num_levels, voxel_size)


def recorded_sha256(path: Path) -> str | None:
    """The SHA-256 recorded in ``<path>.sha256`` (first word), or ``None`` without one."""
    record = path.with_name(path.name + '.sha256')
    if not record.is_file():
        return None
    words = record.read_text().split()
    return words[0].lower() if words else None


def resolve_device(spec: str, name: str = 'features.device') -> torch.device:
    """Torch device from ``features.device`` (or the setting ``name``): ``auto`` (CUDA when
    present), ``cpu``, ``cuda``, ``cuda:N``.

    :raises ConfigError: on an unknown name, or a CUDA device that is not there or does not
        start (``auto`` then takes the CPU, with a warning).
    """
    if spec == 'auto':
        spec = 'cuda' if torch.cuda.is_available() else 'cpu'
        if spec == 'cuda':
            try:
                return resolve_device('cuda', name)
            except ConfigError as exc:
                _log.warning('%s auto: %s; the CPU is used', name, exc)
                return torch.device('cpu')
    try:
        device = torch.device(spec)
    except RuntimeError as exc:
        raise ConfigError(f'{name}: unknown device {spec!r} (auto, cpu, cuda, '
                          f'cuda:N)') from exc
    if device.type == 'cuda':
        if not torch.cuda.is_available():
            raise ConfigError(f'{name}={spec!r} but CUDA is not available; use auto '
                              f'or cpu')
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f'{name}={spec!r} but only '
                              f'{torch.cuda.device_count()} CUDA device(s) exist')
        try:
            # CUDA starts here (a busy, broken or driverless GPU fails now, not in the first
            # cloud's encoding).
            if device.index is None:
                # Tensors report an index; compare like with like.
                device = torch.device('cuda', torch.cuda.current_device())
            # A kernel and a matmul, not only an allocation: a torch build without kernels for
            # this GPU, or cuBLAS that cannot start in a nearly full GPU, fail here too.
            probe = torch.ones(4, 4, device=device)
            float((probe @ probe).sum())
        except (RuntimeError, AssertionError) as exc:
            raise ConfigError(f'{name}={spec!r}: CUDA does not start ({exc}); use cpu') from exc
    elif device.type != 'cpu':
        raise ConfigError(f'{name}: unsupported device {spec!r} (auto, cpu, cuda, '
                          f'cuda:N)')
    else:
        device = torch.device('cpu')   # 'cpu:0' is the CPU, which tensors report as 'cpu'
    return device


def _on(state: Encoded, device: torch.device) -> Encoded:
    """``state`` with its tensors on ``device``: a cloud prepared by a registrar on another
    device (a map prepared on the CPU, frames on the GPU) is moved, not refused."""
    if state.dense.device == device:
        return state
    return Encoded(*(None if t is None else t.to(device)
                     for t in (state.dense, state.sparse, state.points, state.keys,
                               state.embedding)))


def _numpy(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().float().cpu().numpy(), dtype=np.float32)


class LearnedExtractor:
    """Cross-PCR network features.

    :param config: the registrar's feature config; uses ``checkpoint`` and ``device``.
    :raises MissingDependencyError: when the checkpoint file does not exist.
    :raises ConfigError: on a bad device or a file that is not a checkpoint.
    """

    name = 'learned'

    def __init__(self, config: FeatureConfig) -> None:
        self.config = config
        self.device = resolve_device(config.device)
        path = Path(config.checkpoint).expanduser() if config.checkpoint else DEFAULT_CHECKPOINT
        if not path.is_file():
            which = ('features.checkpoint' if config.checkpoint
                     else 'the default checkpoint (features.checkpoint is empty)')
            raise MissingDependencyError(
                f'{which}: no file at {path}. Train one with `cross-pcr train ...` and pass it '
                f'as features.checkpoint, or use features.backend=fpfh')
        self.checkpoint = path
        # Read once: the weights loaded are those of the bytes hashed (the hash keys the
        # prepared clouds), even when the file is replaced in between (a run writing last.pt).
        data = read_bytes(path)
        self.checkpoint_sha256 = hashlib.sha256(data).hexdigest()
        expected = recorded_sha256(DEFAULT_CHECKPOINT)
        named_shipped = path.resolve() == DEFAULT_CHECKPOINT.resolve()
        if named_shipped:
            # The shipped file, named or by default (or through a link): checked against the
            # hash recorded beside it.
            if expected is not None and expected != self.checkpoint_sha256:
                raise ConfigError(f'the shipped checkpoint {path.name} has sha256 '
                                  f'{self.checkpoint_sha256}, but {expected} is recorded next '
                                  f'to it: the file is damaged; reinstall the package')
        self.model, self.model_config, self.extra = load_checkpoint(path, device=self.device,
                                                                    data=data)
        del data
        # The shipped weights by their bytes (a copy or a link of the file too), decided once.
        self._shipped = named_shipped or expected == self.checkpoint_sha256
        self._warned_up = False
        self._said_caps = False
        self._warned_scales: set[float] = set()
        # A cloud encoded on another device (a map prepared on the CPU, frames on the GPU):
        # its state moved here once, kept while the cloud's own state lives.
        self._moved: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._moved_lock = threading.Lock()
        _log.info('learned features: %s (sha256 %s) on %s, %d parameters', path,
                  self.checkpoint_sha256[:12], self.device, self.model.num_parameters())

    def __repr__(self) -> str:
        return f'LearnedExtractor({self.checkpoint.name}, device={self.device})'

    @property
    def training_caps(self) -> dict[str, int] | None:
        """``{'max_dense_points': N, 'max_sparse_points': S}``: the caps of the clouds the
        checkpoint was trained on, or None where it does not say."""
        caps = self.extra.get('caps') if isinstance(self.extra, dict) else None
        if caps is None and self._shipped:
            caps = SHIPPED_CAPS
        if not isinstance(caps, dict):
            return None
        out = {k: caps.get(k) for k in ('max_dense_points', 'max_sparse_points')}
        return out if all(isinstance(v, int) and v > 0 for v in out.values()) else None

    def check_caps(self, max_dense_points: int, max_sparse_points: int) -> bool:
        """Say (once per extractor, at INFO) when the registrar's point caps exceed those the
        checkpoint was trained on: the network then attends over more superpoints than it saw
        in training. Not a fault: the shipped checkpoint measured better at the registrar's
        defaults than at its training caps on the benchmark's test seeds (docs/accuracy.md),
        and 1.5 times as slow; whether it said so."""
        caps = self.training_caps
        if caps is None or self._said_caps:
            return False
        if (max_dense_points <= caps['max_dense_points']
                and max_sparse_points <= caps['max_sparse_points']):
            return False
        self._said_caps = True
        _log.info('checkpoint %s was trained on clouds of at most %d dense and %d sparse '
                  'points; pyramid.max_dense_points %d and pyramid.max_sparse_points %d give '
                  'it more than it saw (%d and %d are faster)', self.checkpoint.name,
                  caps['max_dense_points'], caps['max_sparse_points'], max_dense_points,
                  max_sparse_points, caps['max_dense_points'], caps['max_sparse_points'])
        return True

    @property
    def uses_up(self) -> bool:
        """Whether the features depend on ``FeatureInput.up`` (a gravity-levelled checkpoint):
        a cloud described with one up is described again for another."""
        return bool(self.model_config.gravity_aligned)

    def check_pyramid(self, num_levels: int, voxel_size: float) -> None:
        """Whether clouds of this pyramid depth and voxel [m] suit the checkpoint (a
        :class:`~cross_pcr_ros.core.Registrar` asks when it is built, not at its first cloud).

        :raises ConfigError: on another depth, or another voxel with
            ``features.scale_to_checkpoint`` off.
        """
        check_pyramid(self.model_config, self.checkpoint.name, self.config.scale_to_checkpoint,
                      num_levels, voxel_size)

    def _scale(self, cloud: FeatureInput) -> float:
        """The factor the network sees ``cloud``'s coordinates scaled by: 1 at the
        checkpoint's voxel, else checkpoint voxel / ``cloud.voxel_size``
        (``features.scale_to_checkpoint``).

        :raises ConfigError: on another pyramid depth, or another voxel with scaling off.
        """
        cfg = self.model_config
        self.check_pyramid(len(cloud.levels), cloud.voxel_size)
        if math.isclose(cloud.voxel_size, cfg.voxel_size, rel_tol=1e-6):
            return 1.0
        scale = cfg.voxel_size / cloud.voxel_size
        if scale not in self._warned_scales:
            _log.info('checkpoint %s was trained at a %g m voxel, the clouds come at %g m: the '
                      'network sees them scaled by %.4g (features.scale_to_checkpoint)',
                      self.checkpoint.name, cfg.voxel_size, cloud.voxel_size, scale)
            self._warned_scales.add(scale)
        return scale

    def _levelled(self, cloud: FeatureInput) -> tuple[np.ndarray, ...]:
        """The levels turned about the dense centroid so that ``cloud.up`` becomes +z, as in
        training (rows unchanged, so the features still follow the levels)."""
        if cloud.up is None:
            if not self._warned_up:
                _log.warning('checkpoint %s expects gravity-levelled clouds but a cloud came '
                             'without an up direction (pass gravity to register); its '
                             'features will be poor', self.checkpoint.name)
                self._warned_up = True
            return cloud.levels
        levels, _ = turn_about_centroid(cloud.levels,
                                        align_vectors(cloud.up, np.array([0.0, 0.0, 1.0])))
        return levels

    def encode(self, cloud: FeatureInput) -> CloudFeatures:
        """See :meth:`cross_pcr_ros.core.features.FeatureExtractor.encode`.

        ``dense`` is the (N_0, dense_dim) decoder output and ``sparse`` the (N_L, d_model)
        sparse features before attention, both L2-normalised; ``state`` is the device-side
        :class:`~cross_pcr_ros.model.network.Encoded` that :meth:`pair` needs.
        """
        scale = self._scale(cloud)
        cfg = self.model_config
        levels = cloud.levels
        if scale != 1.0:
            # Every radius of the network is in checkpoint voxels: scaled, the cloud has the
            # checkpoint's voxel. Normals and turns about the centroid do not change with it.
            levels = tuple((lvl * np.float32(scale)).astype(np.float32, copy=False)
                           for lvl in levels)
            cloud = replace(cloud, levels=levels, voxel_size=cfg.voxel_size)
        # Input features are rotation invariant: made on the cloud as given, with the
        # registrar's normals when it estimated them the way the inputs need.
        inputs = input_features(levels, cfg.input_features, cfg.voxel_size,
                                normals=cloud.normals if same_normals(self.config) else None)
        levels = self._levelled(cloud) if cfg.gravity_aligned else levels
        with torch.inference_mode():
            pyr = model_pyramid(levels, cfg, self.device, inputs=inputs)
            encoded = self.model.encode(pyr)
            dense = _numpy(F.normalize(encoded.dense, dim=1))
            sparse = _numpy(F.normalize(encoded.sparse, dim=1))
        return CloudFeatures(dense=dense, sparse=sparse, state=encoded)

    def _here(self, state: Encoded) -> Encoded:
        """``state`` on this extractor's device: as it is, or moved once (a map encoded on
        another device was moved again, about 100 MiB, for every registration)."""
        if state.dense.device == self.device:
            return state
        with self._moved_lock:
            moved = self._moved.get(state)
            if moved is None:
                moved = self._moved[state] = _on(state, self.device)
        return moved

    def pair(self, source: CloudFeatures, target: CloudFeatures) -> PairFeatures:
        """See :meth:`cross_pcr_ros.core.features.FeatureExtractor.pair`: cross-attention."""
        for name, feats in (('source', source), ('target', target)):
            if not isinstance(feats.state, Encoded):
                raise InputError(f'{name} features were not made by the learned backend; '
                                 f'prepare the cloud again')
        src, tgt = self._here(source.state), self._here(target.state)
        with torch.inference_mode():
            out = self.model.pair(src, tgt)
        return PairFeatures(*(_numpy(x) for x in out))
