"""Result of one registration."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, NoReturn

import numpy as np


class FrozenDict(dict):
    """A ``dict`` that refuses every change after it is made (a result's ``info`` and
    ``timings_ms``): it reads, iterates, compares, copies, pickles and goes to JSON as a dict
    does. ``dict(frozen)`` gives a plain, changeable copy."""

    __slots__ = ()

    def __init__(self, *args: object, **kwargs: object) -> None:
        if self:
            self._refuse()  # ``frozen.__init__(...)`` would fill it again
        super().__init__(*args, **kwargs)

    def _refuse(self, *args: object, **kwargs: object) -> NoReturn:
        raise TypeError(f'{type(self).__name__} is read-only; copy it with dict() to change it')

    __setitem__ = __delitem__ = __ior__ = _refuse
    clear = pop = popitem = setdefault = update = _refuse

    def __reduce__(self) -> tuple[type, tuple[dict]]:
        # Rebuilt from a plain dict: the default protocol would set the items one by one.
        return type(self), (dict(self),)

    def __copy__(self) -> 'FrozenDict':
        return self

    def __deepcopy__(self, memo: dict) -> 'FrozenDict':
        from copy import deepcopy
        return type(self)(deepcopy(dict(self), memo))


def _frozen_array(value: np.ndarray) -> np.ndarray:
    """A read-only copy of ``value`` whose memory is an immutable ``bytes`` object: unlike an
    array merely flagged read-only, nobody can turn its write flag back on."""
    frozen = np.frombuffer(np.ascontiguousarray(value).tobytes(), dtype=value.dtype)
    return frozen.reshape(value.shape)


@dataclass(frozen=True, repr=False, eq=False)
class RegistrationResult:
    """Read-only outcome of :meth:`Registrar.register`.

    :ivar T_target_source: (4, 4) float64 rigid transform mapping source points into the target
        frame: ``p_target = R @ p_source + t``.
    :ivar fitness: fraction of dense source points within ``acceptance.inlier_distance`` of the
        target after alignment, in [0, 1].
    :ivar inlier_rmse: RMSE of those inlier distances [m] (``nan`` when there are none).
    :ivar correspondence_set: (K, 2) int64 indices ``(source_index, target_index)`` into
        :attr:`source_points` / :attr:`target_points` (the dense levels) of the final
        correspondences: the dense members of every correspondence group the hypotheses came
        from (each group collects the dense matches consistent with one sparse seed), whichever
        hypothesis won; for a tracked answer (no matching), the dense inliers and their nearest
        target points. :attr:`inlier_mask` tells which of them the answer agrees with.
    :ivar source_points: (Ns, 3) float32 dense-level source points, source frame [m].
    :ivar target_points: (Nt, 3) dense-level target points, target frame [m]: float32, or
        float64 when the target was prepared about a local origin (a map in UTM).
    :ivar inlier_mask: (K,) bool, correspondence residual under the inlier distance after
        alignment.
    :ivar num_hypotheses: pose hypotheses the sparse count scored: one per correspondence group
        that the prior leaves (``prior.mode`` restrict), plus the guess when one is given; 1 for
        a tracked answer (the guess). The poses the correlative search and the turned
        alternatives add are ``info['num_searched']`` and ``info['num_turned']``.
    :ivar score: the answer's truncated chamfer-like count: the fraction of sparse source
        points within tau_0 (``estimation.tau`` voxels) of a sparse target point at
        :attr:`T_target_source`, whichever stage found it (0 when no pose was found).
    :ivar accepted: whether the self-check passed.
    :ivar reason: ``'ok'`` when accepted, otherwise why it was rejected.
    :ivar timings_ms: wall time per stage in milliseconds (``total`` included).
    :ivar alternatives: (K, 4, 4) float64 credible distinct poses that the ambiguity check
        compared with the answer (refined, none within ``acceptance.distinct_rotation`` /
        ``distinct_translation`` of the answer or of each other, none that violates free space
        past ``acceptance.rival_free_space_violation``, tilts against the gravity given or leaves
        a restricting prior), in the target frame, best first; K is at most
        ``CREDIBLE_RIVALS`` (3). Where a rival beat the re-scoring's winner and became the
        answer, that winner is one of them as the re-scoring refined it. Empty where no
        ambiguity check ran (a tracked answer, ``estimation.rescore_top`` 0) or it found no
        credible rival. A multi-hypothesis tracker, or a second view, can tell them apart.
    :ivar alternative_scores: (K,) float64 each alternative's score (the re-scoring score,
        ``estimation.rescore_metric``, on every dense point) as a fraction of the answer's
        before its final refinement. ``info['ambiguity']``, which the verdict reads, is the
        best of the rivals the check measured; one that the answer's final refinement then
        reached is no alternative, so the first score can be lower than it (and the list empty).
        A rival settled on the re-scoring subset (under half of the ambiguity threshold there)
        is refined and scored on that subset only.

    Nothing in a result can be changed: its arrays are read-only copies (the prepared clouds
    that a registration used stay untouched whatever a caller does with the result), and
    ``timings_ms`` and ``info`` are :class:`FrozenDict` (``dict(result.info)`` for a copy to
    change).
    :ivar info: further diagnostics: ``normal_eigenvalue`` (the degeneracy check's, over the
        inliers' source normals) and ``map_normal_eigenvalue`` (the same over the target normals
        where they land), ``ambiguity`` (the best credible distinct pose's score over the
        winner's), ``free_space_violation``, ``num_dense_inliers``, ``support`` (the
        correspondence groups whose hypothesis lies at the answer, within the distinct-pose
        radii; the guess is not counted), ``num_searched`` (the poses the correlative search
        added, when it ran); given gravity ``gravity_tilt_deg`` (the answer's tilt from it) and
        ``free_tilt_deg`` (the tilt of the answer refined without it: how far the clouds alone
        turn it from the gravity given, which the ``gravity`` check reads, where that tilt
        passes ``gravity.tolerance`` with ``free_fitness`` and ``upright_fitness``, the fitness
        of the free and of the upright refinement: the tilt counts only where it fits better),
        with ``gravity.check_sign``, for an accepted global answer, ``negated_fitness`` and
        ``negated_accepted`` (what the gravity negated gave; ``negated_error`` where that
        registration failed), given a height
        ``height_error`` [m]; given a guess that bounds the answer (``prior.mode`` restrict or
        track), ``prior_rotation_deg`` and ``prior_translation`` [m], the answer's distance from
        it, whatever the verdict; and counts.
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
    alternatives: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    alternative_scores: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if len(self.alternatives) != len(self.alternative_scores):
            raise ValueError(f'{len(self.alternatives)} alternatives but '
                             f'{len(self.alternative_scores)} alternative_scores')
        for name in ('T_target_source', 'correspondence_set', 'source_points', 'target_points',
                     'inlier_mask', 'alternatives', 'alternative_scores'):
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                object.__setattr__(self, name, _frozen_array(value))
        for name in ('timings_ms', 'info'):
            value = getattr(self, name)
            if not isinstance(value, FrozenDict):
                object.__setattr__(self, name, FrozenDict(value))

    def __reduce__(self) -> tuple[type, tuple]:
        # Through the constructor, so that an unpickled result is as read-only as this one.
        return type(self), tuple(getattr(self, f.name) for f in fields(self))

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
            'alternatives': [{'T_target_source': T.tolist(), 'score': float(r)}
                             for T, r in zip(self.alternatives, self.alternative_scores)],
        }

    def __repr__(self) -> str:
        t = self.T_target_source[:3, 3]
        status = 'accepted' if self.accepted else f'rejected: {self.reason}'
        return (f'RegistrationResult({status}, fitness={self.fitness:.3f}, '
                f'inlier_rmse={self.inlier_rmse:.4f}, t=[{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}], '
                f'inliers={self.num_inliers}/{self.num_correspondences}, '
                f'hypotheses={self.num_hypotheses}, '
                + (f'alternatives={len(self.alternatives)}, ' if len(self.alternatives) else '')
                + f'time={self.timings_ms.get("total", float("nan")):.0f} ms)')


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
