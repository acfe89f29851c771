"""Shared set-up of the benchmark figures (matplotlib is a bench-only extra)."""

from __future__ import annotations

import logging
from typing import Any


def pyplot(log: logging.Logger) -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend, or ``None`` (with a warning on
    ``log``) when matplotlib is not installed."""
    try:
        import matplotlib
        matplotlib.use('Agg')
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning('matplotlib is not installed (pip install matplotlib==3.11.2): '
                    'no plot written')
        return None
    return plt
