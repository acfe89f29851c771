"""Evaluation: the paper's metrics, the Open3D baselines and the benchmark harness.

- :mod:`.metrics` (numpy): RE, TE, IR, RMSE, success criteria, RR / FMR summaries;
- :mod:`.baselines`: Open3D FPFH + RANSAC (optionally + ICP) and FGR;
- :mod:`.evaluate`: runs a manifest of pairs with ground truth (``cross-pcr evaluate``).

Open3D loads only when a baseline runs.
"""

from .metrics import (alignment_rmse, BenchmarkSummary, inlier_ratio, is_success,
                      rotation_error_deg, summarize, transform_errors, translation_error)

__all__ = [
    'BenchmarkSummary', 'alignment_rmse', 'inlier_ratio', 'is_success', 'rotation_error_deg',
    'summarize', 'transform_errors', 'translation_error',
]
