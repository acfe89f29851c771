"""Registrar facade (work in progress: the matching chain is being filled in)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import RegistrarConfig
from .result import RegistrationResult


@dataclass(frozen=True)
class PreparedCloud:
    """A cloud after preprocessing (pyramid, normals, features); reusable across calls."""

    points: np.ndarray


class Registrar:
    """Cross-PCR registration with a fixed configuration."""

    def __init__(self, config: RegistrarConfig | None = None) -> None:
        self.config = config or RegistrarConfig()

    def prepare(self, cloud: np.ndarray, *, viewpoint=None) -> PreparedCloud:
        raise NotImplementedError

    def register(self, source, target, *, init_T_target_source=None) -> RegistrationResult:
        raise NotImplementedError


def register(source, target, *, config=None, init_T_target_source=None) -> RegistrationResult:
    """One-call registration: ``Registrar(config).register(source, target, ...)``."""
    return Registrar(config).register(source, target, init_T_target_source=init_T_target_source)
