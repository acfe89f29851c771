"""Checkpoints of :class:`~cross_pcr_ros.model.network.CrossPCRNet`.

A checkpoint is a plain dict ``{'format', 'config', 'state_dict', 'extra'}`` of builtins and
tensors, so it loads with ``torch.load(weights_only=True)`` (no pickled code runs).
"""

from __future__ import annotations

import functools
import hashlib
import io
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..core.errors import ConfigError
from .network import CrossPCRNet, ModelConfig

FORMAT = 'cross_pcr_ros.model/1'


def save_checkpoint(path: str | os.PathLike, model: CrossPCRNet, config: ModelConfig,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write the weights, the config and extra information (e.g. training statistics).

    Written to a temporary file and renamed, so a reader never sees half a checkpoint.

    :param path: target file (``.pt``); parent folders are created.
    :param model: the network (any device; tensors are saved on the CPU).
    :param config: its config.
    :param extra: builtins (numbers, strings, lists, dicts; numpy values and paths are
        converted), e.g. epoch and metrics.
    :returns: the path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    payload = {'format': FORMAT, 'config': config.to_dict(), 'state_dict': state,
               'extra': _plain(dict(extra or {}))}
    tmp = path.with_name(path.name + '.tmp')
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def _plain(value: Any) -> Any:
    """Numpy scalars and arrays, tuples and paths as builtins (``weights_only`` loads those)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def load_checkpoint(path: str | os.PathLike, *, device: torch.device | str = 'cpu',
                    data: bytes | None = None
                    ) -> tuple[CrossPCRNet, ModelConfig, dict[str, Any]]:
    """Load a checkpoint on the CPU (``weights_only``, strict keys), then move it.

    :param path: file written by :func:`save_checkpoint`.
    :param device: where the model goes.
    :param data: the file's bytes, already read (then ``path`` only names it in errors): the
        weights loaded are those of the bytes a caller hashed, even when the file is replaced
        in between (a training run writing ``last.pt``).
    :returns: ``(model in eval mode on device, config, extra)``.
    :raises ConfigError: when the file is not a checkpoint of this format or its keys differ.
    """
    payload = read_torch_file(path, data=data)
    config = _stored_config(path, payload)
    if not isinstance(payload.get('state_dict'), dict):
        raise ConfigError(f'{path}: the checkpoint lacks its config or its weights')
    try:
        model = CrossPCRNet(config)
    except (TypeError, ValueError, ZeroDivisionError, RuntimeError) as exc:
        raise ConfigError(f'{path}: the stored model config is not valid: {exc}') from exc
    # load_state_dict casts what it copies: integer (or boolean) weights would load truncated,
    # silently.
    parameters = dict(model.named_parameters())
    integral = [name for name, tensor in payload['state_dict'].items()
                if isinstance(tensor, torch.Tensor) and not tensor.is_floating_point()
                and name in parameters]
    if integral:
        raise ConfigError(f'{path}: {len(integral)} weight tensors are not floating point (e.g. '
                          f'{integral[0]}): not weights this format writes')
    try:
        model.load_state_dict(payload['state_dict'], strict=True)
    except RuntimeError as exc:
        raise ConfigError(f'{path}: weights do not fit the stored config: {exc}') from exc
    broken = [name for name, tensor in payload['state_dict'].items()
              if isinstance(tensor, torch.Tensor) and tensor.is_floating_point()
              and not bool(torch.isfinite(tensor).all())]
    if broken:   # a run that diverged: said here, not at the first registration
        raise ConfigError(f'{path}: {len(broken)} weight tensors hold NaN or inf (e.g. '
                          f'{broken[0]}): the run that wrote it diverged')
    extra = payload.get('extra', {})
    if not isinstance(extra, dict):
        raise ConfigError(f"{path}: the checkpoint's extra must be a mapping, got "
                          f'{type(extra).__name__}')
    model.to(device).eval()
    return model, config, dict(extra)


@functools.lru_cache(maxsize=8)
def read_model_config(path: str, mtime_ns: int, size: int) -> ModelConfig:
    """The model config a checkpoint file stores (the file's version, ``mtime_ns`` and
    ``size``, keys the cache: a file written anew is read again).

    :raises ConfigError: when the file is not a checkpoint of this format or its config is
        not valid.
    """
    return stored_model_config(path)


def stored_model_config(path: str | os.PathLike) -> ModelConfig:
    """The model config stored in the checkpoint at ``path`` (the model a fine-tuning run
    from it trains).

    :raises ConfigError: see :func:`read_torch_file` and :func:`_stored_config`.
    """
    return _stored_config(path, read_torch_file(path))


def _stored_config(path: str | os.PathLike, payload: Any) -> ModelConfig:
    """The model config of a checkpoint's ``payload`` (read from ``path``).

    :raises ConfigError: a payload of another format, without a config, or with an invalid one.
    """
    if not isinstance(payload, dict) or payload.get('format') != FORMAT:
        raise ConfigError(f'{path} is not a {FORMAT} checkpoint')
    if not isinstance(payload.get('config'), dict):
        raise ConfigError(f'{path}: the checkpoint lacks its config or its weights')
    try:
        return ModelConfig.from_dict(payload['config'])
    except (TypeError, ValueError, ZeroDivisionError, RuntimeError) as exc:
        raise ConfigError(f'{path}: the stored model config is not valid: {exc}') from exc


def read_torch_file(path: str | os.PathLike, *, data: bytes | None = None) -> Any:
    """``torch.load`` on the CPU with ``weights_only``, its failures as one package error.

    :param data: the file's bytes, already read (``path`` then only names it in errors).
    :raises ConfigError: on a file that is missing, truncated, corrupt or not of torch's format.
    """
    try:
        source = path if data is None else io.BytesIO(data)
        return torch.load(source, map_location='cpu', weights_only=True)
    except MemoryError:
        raise
    except Exception as exc:
        # A damaged pickle fails in many ways inside torch's weights-only unpickler (KeyError,
        # AttributeError, TypeError, UnpicklingError, BadZipFile, ...): all of them one error.
        raise ConfigError(f'{path}: not a readable checkpoint ({type(exc).__name__}: '
                          f'{_torch_detail(exc)})') from exc


def _torch_detail(exc: BaseException) -> str:
    """The line of a ``torch.load`` failure that says what is wrong. The weights-only
    unpickler's message goes on to advise loading the file with ``weights_only=False`` or
    allowing its globals, which would run whatever code the pickle holds: only its own error
    (``WeightsUnpickler error: ...``, which names an unsupported global) is kept."""
    text = re.sub(r'\x1b\[[0-9;]*m', '', str(exc))
    if not text.strip():
        return 'no detail'
    if not text.startswith('Weights only load failed'):
        return text.splitlines()[0]
    for line in text.splitlines():
        if 'WeightsUnpickler error:' in line:
            # Its first sentence: what follows advises allowing the global.
            error = line.split('WeightsUnpickler error:', 1)[1].strip().split('. ')[0]
            return f'weights-only load failed: {error.rstrip(".")}'
    return 'weights-only load failed: the file holds more than tensors and builtins'


def read_bytes(path: str | os.PathLike) -> bytes:
    """The whole file, or a :class:`ConfigError` that says why not."""
    try:
        with open(path, 'rb') as f:
            return f.read()
    except OSError as exc:
        raise ConfigError(f'{path}: cannot read the checkpoint ({exc.strerror or exc})') from exc


def sha256_of(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file (recorded in run folders next to results)."""
    digest = hashlib.sha256()
    try:
        with open(path, 'rb') as f:
            for block in iter(lambda: f.read(1 << 20), b''):
                digest.update(block)
    except OSError as exc:
        raise ConfigError(f'{path}: cannot read the checkpoint ({exc.strerror or exc})') from exc
    return digest.hexdigest()
