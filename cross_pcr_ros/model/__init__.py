"""The learned Cross-PCR backend (torch only; nothing outside this package imports torch).

Import-light: submodules are loaded on first use, so ``import cross_pcr_ros.model`` does not
pull in torch.

- :mod:`.pyramid`: neighbour tables of one cloud (:func:`build_pyramid_tensors`);
- :mod:`.kpconv`: KPConv and its blocks;
- :mod:`.encoder`: density-robust encoder and the KPConv-FPN ablation;
- :mod:`.attention`: geometric self-attention and cross-attention;
- :mod:`.network`: :class:`ModelConfig` and :class:`CrossPCRNet`;
- :mod:`.checkpoint`: :func:`save_checkpoint`, :func:`load_checkpoint`;
- :mod:`.extractor`: :class:`LearnedExtractor`, the core's ``features.backend=learned``.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    'PyramidTensors': 'pyramid', 'build_pyramid_tensors': 'pyramid',
    'ModelConfig': 'network', 'CrossPCRNet': 'network', 'Encoded': 'network',
    'save_checkpoint': 'checkpoint', 'load_checkpoint': 'checkpoint', 'sha256_of': 'checkpoint',
    'LearnedExtractor': 'extractor',
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f'.{_EXPORTS[name]}', __name__), name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
