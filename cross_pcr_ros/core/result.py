"""Result of one registration."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True, repr=False)
class RegistrationResult:
    """Read-only outcome of :meth:`Registrar.register`.

    :ivar T_target_source: (4, 4) float64 rigid transform mapping source points into the target
        frame: ``p_target = R @ p_source + t``.
    :ivar fitness: fraction of dense source points within ``acceptance.inlier_distance`` of the
        target after alignment, in [0, 1].
    :ivar inlier_rmse: RMSE of those inlier distances [m] (``nan`` when there are none).
    :ivar correspondence_set: (K, 2) int64 indices ``(source_index, target_index)`` into
        :attr:`source_points` / :attr:`target_points` (the dense levels) of the final
        correspondences (the winning group and its sparse seeds).
    :ivar source_points: (Ns, 3) float32 dense-level source points, source frame [m].
    :ivar target_points: (Nt, 3) float32 dense-level target points, target frame [m].
    :ivar inlier_mask: (K,) bool, correspondence residual under the inlier distance after
        alignment.
    :ivar num_hypotheses: number of pose hypotheses scored.
    :ivar score: winning hypothesis score (fraction of sparse source points within tau_0).
    :ivar accepted: whether the self-check passed.
    :ivar reason: ``'ok'`` when accepted, otherwise why it was rejected.
    :ivar timings_ms: wall time per stage in milliseconds (``total`` included).
    :ivar info: further diagnostics: ``normal_eigenvalue`` (the degeneracy check's, over the
        inliers' source normals) and ``map_normal_eigenvalue`` (the same over the target normals
        where they land), ``ambiguity`` (the best credible distinct pose's score over the
        winner's), ``free_space_violation``, ``num_dense_inliers``, ``support`` and counts.
    """

    T_target_source: np.ndarray
    fitness: float
    inlier_rmse: float
    correspondence_set: np.ndarray
    source_points: np.ndarray
    target_points: np.ndarray
    inlier_mask: np.ndarray
    num_hypotheses: int
    score: float
    accepted: bool
    reason: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ('T_target_source', 'correspondence_set', 'source_points', 'target_points',
                     'inlier_mask'):
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                value.setflags(write=False)

    @property
    def num_correspondences(self) -> int:
        """Number of final correspondences."""
        return int(len(self.correspondence_set))

    @property
    def num_inliers(self) -> int:
        """Number of final correspondences flagged as inliers."""
        return int(np.count_nonzero(self.inlier_mask))

    @property
    def correspondences_source(self) -> np.ndarray:
        """(K, 3) source ends of the final correspondences, source frame [m]."""
        return self.source_points[self.correspondence_set[:, 0]]

    @property
    def correspondences_target(self) -> np.ndarray:
        """(K, 3) target ends of the final correspondences, target frame [m]."""
        return self.target_points[self.correspondence_set[:, 1]]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (the CLI's ``result.json``)."""
        return {
            'T_target_source': self.T_target_source.tolist(),
            'fitness': float(self.fitness),
            'inlier_rmse': None if not np.isfinite(self.inlier_rmse) else float(self.inlier_rmse),
            'num_correspondences': self.num_correspondences,
            'num_inliers': self.num_inliers,
            'num_hypotheses': int(self.num_hypotheses),
            'score': float(self.score),
            'accepted': bool(self.accepted),
            'reason': self.reason,
            'timings_ms': {k: round(float(v), 3) for k, v in self.timings_ms.items()},
            'info': {k: _jsonable(v) for k, v in self.info.items()},
        }

    def __repr__(self) -> str:
        t = self.T_target_source[:3, 3]
        status = 'accepted' if self.accepted else f'rejected: {self.reason}'
        return (f'RegistrationResult({status}, fitness={self.fitness:.3f}, '
                f'inlier_rmse={self.inlier_rmse:.4f}, t=[{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}], '
                f'inliers={self.num_inliers}/{self.num_correspondences}, '
                f'hypotheses={self.num_hypotheses}, '
                f'time={self.timings_ms.get("total", float("nan")):.0f} ms)')


def _jsonable(value: Any) -> Any:
    """``value`` as JSON takes it: numpy scalars and arrays as Python ones, nested lists and
    dicts element by element, NaN and infinities as None (JSON has no such numbers)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
