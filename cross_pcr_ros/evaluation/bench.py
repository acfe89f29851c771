"""The benchmark suite behind ``cross-pcr bench``: every dataset, every method, one report.

In one run, this project's :class:`~cross_pcr_ros.core.Registrar` and the baselines of
:mod:`.baselines` register the same pairs of these datasets:

``real``
    the pairs of ``manifest.json`` in the data folder (3DMatch RGB-D fragments, an outdoor
    spinning-LiDAR pair);
``real_rotated``
    the same pairs, each with its source rotated about the source origin by a few random
    rotations (uniform on SO(3), so up to 180 deg; the rotation is composed into the ground
    truth), so that no result rests on one lucky pose;
``3dmatch_dd``
    the paper's 3DMatch-DD protocol: the manifest pairs under ``3dmatch/`` with only the target
    voxel-downsampled (0.05 and 0.1 m by default);
``synthetic_lidar``
    simulated depth-camera frames against a merged 16-beam LiDAR map of the same room
    (:mod:`cross_pcr_ros.data.synthetic`): view 0 of every seed (all views, reported as a whole
    and per difficulty bin), and the first well-posed view of every seed;
``synthetic_sfm``
    depth-camera frames against an SfM-like reconstruction, view 0 of every seed.

Methods (:data:`METHODS`, settings in :func:`method_settings`): global ones see only the two
clouds (``cross_pcr``, ``cross_pcr_learned`` on the learned backend, Open3D FPFH + RANSAC with
and without ICP, FGR); ``cross_pcr_gravity`` and ``cross_pcr_learned_gravity`` also get the
direction of gravity in the source frame, as an IMU would give it (the ground
truth's, turned by :data:`GRAVITY_ERROR_DEG` about an axis drawn from the pair name);
``cross_pcr_planar`` gets that gravity and the height of the source origin along the target's
up, as a camera on a ground robot has it (the ground truth's, off by :data:`HEIGHT_ERROR`);
local ones (:data:`LOCAL_METHODS`: ``cross_pcr_guess``, ``cross_pcr_planar_guess`` with the
gravity and the height too, ``cross_pcr_track`` tracking from the guess, Open3D
point-to-plane ICP and GICP, small_gicp GICP, probreg FilterReg) also get the same initial
guess per pair, the ground truth perturbed by a fixed rotation and translation in directions
drawn from the pair name (:func:`perturbed_guess`). A method whose package is missing is
reported as not installed.

Each dataset has fixed settings (:data:`PROFILES`): dotted-key overrides of the registrar
config, applied on top of the config the caller passes (defaults unless ``--config`` / ``--set``),
and the baselines' voxel, chosen for the sparser cloud of the pair. They are part of the bench
definition, not of the manifest format, and every report states them.

Per pair and method (:class:`BenchRecord`): RE, TE, RMSE, IR of the method's correspondences,
success, wall time and the peak memory of the call (:class:`PeakMemory`). Per dataset, subset
and method (:class:`MethodSummary`): the paper's summary
(:func:`~cross_pcr_ros.evaluation.evaluate.summarize_records`), the 95th percentile of the time,
the ratio of the median time to ``cross_pcr``'s on the same pairs and the peak memory.
:func:`write_report` writes ``benchmarks.md`` (tables, settings, command, hardware, versions,
date) and ``benchmarks.json`` (the same plus every per-pair record) into one folder.

Everything is deterministic in the seeds and pair names except the times, the memory and
Open3D's multi-threaded RANSAC.
"""

from __future__ import annotations

from collections import Counter
import ctypes
import ctypes.util
from dataclasses import dataclass, field, replace as dataclass_replace
import datetime
import gc
import json
import logging
import math
import os
from pathlib import Path
import platform
import shlex
import sys
import threading
import time
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence
import zlib

import numpy as np

from ..core.config import RegistrarConfig
from ..core.errors import CrossPCRError, InputError
from . import metrics
from .machine import (cpu_model as _cpu_model, load_average as _load_average,
                      source_revision as _source_revision, version as _version)
from .evaluate import CROSS_PCR, load_manifest, Pair, PairRecord, summarize_records
from .figures import pyplot

LOG = logging.getLogger(__name__)

#: Dataset groups in run order (the ``--datasets`` choices).
DATASET_GROUPS = ('real', 'real_rotated', '3dmatch_dd', 'synthetic_lidar', 'synthetic_sfm')
#: The registrar given the perturbed guess (``prior.mode`` from :data:`GUESS_OVERRIDES`).
CROSS_PCR_GUESS = 'cross_pcr_guess'
#: The registrar given gravity in the source frame (no pose guess).
CROSS_PCR_GRAVITY = 'cross_pcr_gravity'
#: What "gravity" is on the 3DMatch pairs, whose frames have no vertical (said wherever the
#: gravity methods are described).
NO_VERTICAL_NOTE = (
    "On the 3DMatch pairs, whose frames have no vertical, it is the target frame's "
    '`gravity.target_down` axis (-z) carried into the source frame by the ground truth: a '
    "direction known in both frames, as gravity is, but not the room's vertical (none of the "
    "targets' three dominant plane normals lies within 33 deg of it), so what the "
    'gravity-aware steps expect of a level floor does not hold there, and the gravity-aligned '
    'learned checkpoint sees the clouds tilted.')
#: Error of that gravity direction [deg] (a consumer IMU at rest does better than 1 deg).
GRAVITY_ERROR_DEG = 1.0
#: The registrar with the learned backend (the shipped checkpoint), alone and given gravity.
CROSS_PCR_LEARNED = 'cross_pcr_learned'
CROSS_PCR_LEARNED_GRAVITY = 'cross_pcr_learned_gravity'
#: Registrar overrides of the learned methods: the backend, at the registrar's default point
#: caps (at the caps of its training it did worse on the test seeds: docs/accuracy.md).
LEARNED_OVERRIDES: Mapping[str, Any] = {'features.backend': 'learned'}
#: The registrar given gravity and the source origin's height along the target's up (a camera
#: on a ground robot), without and with the guess.
CROSS_PCR_PLANAR = 'cross_pcr_planar'
CROSS_PCR_PLANAR_GUESS = 'cross_pcr_planar_guess'
#: The registrar given the perturbed guess with ``prior.mode`` track (the guess refined alone
#: first, the chain only when that answer fails a check).
CROSS_PCR_TRACK = 'cross_pcr_track'
#: Error of that height [m], up or down as drawn from the pair name (a mount height measured to
#: a few centimetres, a floor that is not quite flat).
HEIGHT_ERROR = 0.02
#: Open3D FPFH + RANSAC at the registrar's settings: the dense voxel of the dataset's registrar
#: config (``pyramid.voxel_size``) instead of the baseline voxel tuned for RANSAC, so both work
#: at the same resolution and inlier scale (the same FPFH + RANSAC code as ``fpfh_ransac``).
FPFH_RANSAC_EQUAL = 'fpfh_ransac_equal'
#: Baselines that report the correspondences their answer rests on (RANSAC's inliers).
SELECTING_BASELINES = ('fpfh_ransac', 'fpfh_ransac_icp', FPFH_RANSAC_EQUAL)
#: Bench methods that run a baseline under another name, and that baseline.
BASELINE_OF: Mapping[str, str] = {FPFH_RANSAC_EQUAL: 'fpfh_ransac'}
#: Methods that see only the two clouds (the ``*_gravity`` ones plus a gravity direction,
#: ``cross_pcr_planar`` plus gravity and the height).
GLOBAL_METHODS = (CROSS_PCR, CROSS_PCR_GRAVITY, CROSS_PCR_PLANAR, CROSS_PCR_LEARNED,
                  CROSS_PCR_LEARNED_GRAVITY, 'fpfh_ransac', 'fpfh_ransac_icp', FPFH_RANSAC_EQUAL,
                  'fgr')
#: The registrar's methods.
REGISTRAR_METHODS = (CROSS_PCR, CROSS_PCR_GRAVITY, CROSS_PCR_PLANAR, CROSS_PCR_LEARNED,
                     CROSS_PCR_LEARNED_GRAVITY, CROSS_PCR_GUESS, CROSS_PCR_PLANAR_GUESS,
                     CROSS_PCR_TRACK)
#: The registrar's methods given gravity.
GRAVITY_METHODS = (CROSS_PCR_GRAVITY, CROSS_PCR_PLANAR, CROSS_PCR_LEARNED_GRAVITY,
                   CROSS_PCR_PLANAR_GUESS)
#: The registrar's methods given gravity and the height.
HEIGHT_METHODS = (CROSS_PCR_PLANAR, CROSS_PCR_PLANAR_GUESS)
#: The registrar's methods on the learned backend.
LEARNED_METHODS = (CROSS_PCR_LEARNED, CROSS_PCR_LEARNED_GRAVITY)
#: The registrar's methods given the guess.
GUESS_METHODS = (CROSS_PCR_GUESS, CROSS_PCR_PLANAR_GUESS, CROSS_PCR_TRACK)
#: Methods that start from the perturbed guess.
LOCAL_METHODS = (CROSS_PCR_GUESS, CROSS_PCR_PLANAR_GUESS, CROSS_PCR_TRACK, 'o3d_icp',
                 'o3d_gicp', 'small_gicp', 'filterreg')
#: Methods in report order (the ``--methods`` choices); ``cross_pcr`` always runs.
METHODS = GLOBAL_METHODS + LOCAL_METHODS
#: Registrar overrides of ``cross_pcr_guess``: the guess restricts candidates and answers
#: (``prior.translation_radius`` 1 m and ``prior.rotation_radius`` 30 deg cover the guess).
GUESS_OVERRIDES: Mapping[str, Any] = {'prior.mode': 'restrict'}
#: Registrar overrides of ``cross_pcr_track`` on top of those.
TRACK_OVERRIDES: Mapping[str, Any] = {'prior.mode': 'track'}
#: Size of the perturbation of the ground truth that makes the guess: rotation [deg] about a
#: random axis through the source origin, translation [m] in a random direction. The guess has
#: RE and TE of these sizes; 0.5 m >= 0.3 m makes the guess alone a failure.
DEFAULT_PERTURBATION = (10.0, 0.5)
#: Random rotations per real pair in ``real_rotated`` (full and quick mode).
DEFAULT_ROTATIONS = 3
QUICK_ROTATIONS = 1
#: Seeds of the synthetic datasets' test split (the tuning seeds lie below it, the training
#: seeds far above). The default set, 1020-1039, had been looked at by no decision when it
#: became the default; 1000-1019, the default before, had informed some (README, Results), and
#: two decisions have followed 1020-1039 since (README, Which seeds).
TEST_SPLIT = tuple(range(1000, 1100))
DEFAULT_SEEDS = tuple(range(1020, 1040))
#: The quick mode's smoke-test subset.
QUICK_SEEDS = tuple(range(1000, 1002))


#: Test seeds that earlier benchmark runs reported on and some decisions then followed (README,
#: Which seeds): not clean held-out seeds. 1040 and up are unseen by any decision (1040-1079
#: measured once, docs/heldout; a decision that follows them makes them seen).
SEEN_TEST_SEEDS = range(1000, 1040)


def seed_split_label(seeds: Sequence[int]) -> str:
    """What a report calls a seed set: ``test seeds`` (all in :data:`TEST_SPLIT` past
    :data:`SEEN_TEST_SEEDS`), ``test seeds that earlier decisions saw`` (all in those),
    ``tuning seeds`` (all below the test split), ``training seeds`` / ``validation seeds`` (the
    learned backend's splits), ``seeds of no split`` (all outside every split), else ``seeds
    of several splits``."""
    from ..model.data import SPLITS

    values = [int(s) for s in seeds]
    spans = {'test seeds': range(SEEN_TEST_SEEDS.stop, TEST_SPLIT[-1] + 1),
             'test seeds that earlier decisions saw': SEEN_TEST_SEEDS,
             'tuning seeds': range(0, TEST_SPLIT[0]),
             'training seeds': SPLITS['train'], 'validation seeds': SPLITS['val']}
    for label, span in spans.items():
        if values and all(v in span for v in values):
            return label
    if values and not any(v in span for v in values for span in spans.values()):
        return 'seeds of no split'
    return 'seeds of several splits'

#: Quick mode runs the slowest dataset, ``synthetic_sfm``, on fewer seeds.
QUICK_SFM_SEEDS = (1000,)
#: Target voxels of the 3DMatch-DD protocol [m].
DEFAULT_TARGET_VOXELS = (0.05, 0.1)
QUICK_TARGET_VOXELS = (0.1,)
#: LiDAR beams of the synthetic maps.
SYNTHETIC_BEAMS = 16
#: The data folder, relative to the repository root or the working directory.
DEFAULT_DATA = Path('..') / 'shared' / 'data'
#: File names written by :func:`write_report`.
MARKDOWN_NAME = 'benchmarks.md'
JSON_NAME = 'benchmarks.json'
#: The figure next to them (written when matplotlib is installed).
PLOT_NAME = 'benchmarks.png'
#: The dataset of the figure's time-against-recall panel: the set of the accuracy target.
PLOT_TIME_DATASET = 'synthetic_lidar_well_posed'
#: Percentile of the time reported next to the median.
TIME_PERCENTILE = 95.0
#: Period of the resident-memory sampler [s].
MEMORY_INTERVAL_S = 0.002
#: Random stream tags mixed with the pair name's CRC-32.
_GUESS_STREAM, _ROTATION_STREAM, _GRAVITY_STREAM, _HEIGHT_STREAM = 1, 2, 3, 4
_MIB = float(1 << 20)


@dataclass(frozen=True, eq=False)
class Profile:
    """Fixed settings of one kind of data.

    :ivar name: profile name.
    :ivar registrar_overrides: dotted-key overrides of the registrar config.
    :ivar baseline_voxel: voxel of the Open3D baselines [m] (normals ``2x``, FPFH ``5x``).
    :ivar why: the reason for these values, for the report.
    """

    name: str
    registrar_overrides: Mapping[str, Any]
    baseline_voxel: float
    why: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {'name': self.name, 'registrar_overrides': dict(self.registrar_overrides),
                'baseline_voxel': self.baseline_voxel, 'why': self.why}


#: Settings by profile name. A real pair takes the profile of the top folder of its source file
#: in the data folder (:data:`FOLDER_PROFILES`), ``indoor`` otherwise.
PROFILES: dict[str, Profile] = {
    'indoor': Profile(
        'indoor', {}, 0.05,
        'RGB-D fragments at 3DMatch scale: the default config (0.05 m voxel); baselines at '
        "Open3D's usual 0.05 m."),
    'outdoor_lidar': Profile(
        'outdoor_lidar', {'pyramid.voxel_size': 0.25}, 0.25,
        'outdoor spinning LiDAR, tens of metres: a 0.25 m voxel (every [voxels] length scales '
        'with it) for both.'),
    'synthetic_lidar': Profile(
        'synthetic_lidar', {}, 0.15,
        'depth camera vs 16-beam map: rings lie about 0.1-0.2 m apart at room ranges, so the '
        'baselines get 0.3 m normals spanning several rings and a 0.75 m FPFH; 0.05-0.2 m did '
        'no better on tuning seeds 0-7.'),
    'synthetic_sfm': Profile(
        'synthetic_sfm', {}, 0.15,
        'depth camera vs SfM-like cloud (points about 0.02 m apart, holes): the registrar at '
        "0.05 m; the baselines at the LiDAR profile's 0.15 m (the same camera frames): on "
        'tuning seeds 0-11 every voxel of 0.05-0.2 m registered none, 0.15 m in a sixth of the '
        'time of 0.05 m, and on test seeds 0.15 m registered pairs that 0.05 m missed.'),
}
FOLDER_PROFILES = {'3dmatch': 'indoor', 'lidar': 'outdoor_lidar'}


@dataclass(frozen=True)
class BenchRecord(PairRecord):
    """Outcome of one method on one pair (the fields of
    :class:`~cross_pcr_ros.evaluation.evaluate.PairRecord` plus two).

    :ivar name: pair name.
    :ivar method: method name.
    :ivar T_target_source: (4, 4) estimate, or ``None`` when the method raised an error or did
        not run.
    :ivar rotation_error_deg: RE [deg] (``nan`` without an estimate).
    :ivar translation_error: TE [m].
    :ivar rmse: RMSE of the source cloud under estimate vs ground truth [m].
    :ivar inlier_ratio: IR of the method's correspondences under the ground truth: the final
        ones of the registrar, the putative FPFH matches of the FPFH baselines; ``nan`` for
        methods without correspondences (the local refiners).
    :ivar num_correspondences: number of correspondences the IR is measured on.
    :ivar accepted: the method's own verdict (``None`` for methods without a self-check).
    :ivar reason: why it was rejected (``ok`` when accepted, ``error: ...`` on an error,
        ``not installed ...`` when its package is missing).
    :ivar success: whether the pair meets the success criterion.
    :ivar time_s: wall time of the registration [s] (loading excluded).
    :ivar peak_memory_mib: peak resident memory of the process during the call above its level
        just before [MiB] (:class:`PeakMemory`).
    :ivar selected_inlier_ratio: IR of the correspondences the estimate rests on: the
        registrar's final ones that its answer agrees with (:func:`registrar_inlier_ratios`),
        RANSAC's inlier matches; ``nan`` for other methods.
    :ivar alternative_rank: the registrar's: 0 when its answer meets the success criterion,
        else the 1-based rank of the first of its ``alternatives`` that does, ``-1`` when none
        does; ``None`` for other methods and where no result came back.
    :ivar num_alternatives: how many alternatives the registrar returned (``None`` as above).
    """

    peak_memory_mib: float = math.nan
    selected_inlier_ratio: float = math.nan
    alternative_rank: int | None = None
    num_alternatives: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form; ``nan`` becomes ``None``."""
        return {**super().to_dict(), 'peak_memory_mib': _finite(self.peak_memory_mib),
                'selected_inlier_ratio': _finite(self.selected_inlier_ratio),
                'alternative_rank': self.alternative_rank,
                'num_alternatives': self.num_alternatives}


@dataclass(frozen=True)
class MethodSummary:
    """The paper's metrics of one method on one subset, plus time and memory.

    :ivar method: method name.
    :ivar summary: RR, IR, FMR, mean RE / TE over successes, median time, acceptance.
    :ivar p95_time_s: 95th percentile of the wall time per pair [s].
    :ivar time_ratio: median time over ``cross_pcr``'s median time on the same pairs.
    :ivar time_ratio_guess: the same against ``cross_pcr_guess`` (``nan`` when it did not run).
    :ivar median_peak_memory_mib: median of the per-call peak memory [MiB].
    :ivar max_peak_memory_mib: largest per-call peak memory [MiB].
    :ivar selected_inlier_ratio: mean IR of the selected correspondences (see
        :class:`BenchRecord`).
    :ivar num_right_with_alternatives: the registrar's: pairs whose answer or one of its
        alternatives is right (:attr:`BenchRecord.alternative_rank` >= 0); ``None`` for other
        methods.
    :ivar status: ``ok``, or why the method did not run (``not installed (pip install ...)``).
    """

    method: str
    summary: metrics.BenchmarkSummary
    p95_time_s: float
    time_ratio: float = math.nan
    time_ratio_guess: float = math.nan
    median_peak_memory_mib: float = math.nan
    max_peak_memory_mib: float = math.nan
    selected_inlier_ratio: float = math.nan
    num_right_with_alternatives: int | None = None
    status: str = 'ok'

    @property
    def ran(self) -> bool:
        """Whether the method ran (its package is installed)."""
        return self.status == 'ok'

    def to_dict(self) -> dict[str, Any]:
        """The summary's JSON form with the fields above added (``nan`` becomes ``None``) and
        ``registration_recall_ci95``, the RR's Wilson 95 % interval ``[low, high]``; every
        metric is ``None`` for a method that did not run."""
        out = self.summary.to_dict()
        out.update(p95_time_s=_finite(self.p95_time_s), time_ratio=_finite(self.time_ratio),
                   time_ratio_guess=_finite(self.time_ratio_guess),
                   median_peak_memory_mib=_finite(self.median_peak_memory_mib),
                   max_peak_memory_mib=_finite(self.max_peak_memory_mib),
                   selected_inlier_ratio=_finite(self.selected_inlier_ratio),
                   num_right_with_alternatives=self.num_right_with_alternatives)
        s = self.summary
        out['registration_recall_ci95'] = (
            list(metrics.wilson_interval(s.num_successes, s.num_pairs)) if s.num_pairs else None)
        if not self.ran:
            out = {k: (v if k == 'num_pairs' else None) for k, v in out.items()}
        out['status'] = self.status
        return out


@dataclass(frozen=True)
class DatasetResult:
    """All records of one dataset and their summaries.

    :ivar key: dataset key, e.g. ``synthetic_lidar_all_views``.
    :ivar title: heading of its section.
    :ivar description: what the pairs are.
    :ivar profiles: the settings its pairs ran with (the real pairs take one per folder).
    :ivar configs: the registrar config of each profile (its overrides applied to the base).
    :ivar records: method -> one record per pair, in pair order.
    :ivar tags: pair name -> metadata: ``profile`` and the guess (``init_T_target_source``);
        rotated pairs also the base pair and the rotation; synthetic pairs also seed, view,
        overlap, eigenvalue, difficulty and point counts.
    :ivar subsets: subset name -> method -> summary; ``all`` first.
    :ivar skipped: pairs that could not be made, with the reason.
    :ivar wall_time_s: wall time of the dataset, simulation and loading included [s].
    :ivar pair_table: whether the report lists every pair.
    """

    key: str
    title: str
    description: str
    profiles: tuple[Profile, ...]
    configs: tuple[RegistrarConfig, ...]
    records: dict[str, tuple[BenchRecord, ...]]
    tags: dict[str, dict[str, Any]]
    subsets: dict[str, dict[str, MethodSummary]]
    skipped: tuple[str, ...] = ()
    wall_time_s: float = math.nan
    pair_table: bool = False

    @property
    def num_pairs(self) -> int:
        """Number of registered pairs."""
        return len(self.records[CROSS_PCR])

    def profile_size(self, profile: Profile) -> int:
        """Number of pairs that ran with ``profile``."""
        return sum(t.get('profile') == profile.name for t in self.tags.values())

    def verdicts(self, method: str = CROSS_PCR) -> Counter:
        """Count of a registrar method's verdicts by kind (``ok``, ``ambiguous``, ...)."""
        return Counter(r.reason.split(':')[0] for r in self.records.get(method, ()))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form with every per-pair record."""
        pairs = []
        for index, record in enumerate(self.records[CROSS_PCR]):
            pairs.append({'name': record.name, 'tags': self.tags.get(record.name, {}),
                          'methods': {m: rs[index].to_dict() for m, rs in self.records.items()}})
        return {
            'key': self.key,
            'title': self.title,
            'description': self.description,
            'profiles': [dict(p.to_dict(), config=c.to_dict())
                         for p, c in zip(self.profiles, self.configs)],
            'num_pairs': self.num_pairs,
            'subsets': {name: {'num_pairs': _subset_size(methods),
                               'methods': {m: s.to_dict() for m, s in methods.items()}}
                        for name, methods in self.subsets.items()},
            'cross_pcr_verdicts': dict(self.verdicts()),
            'cross_pcr_guess_verdicts': dict(self.verdicts(CROSS_PCR_GUESS)),
            'skipped': list(self.skipped),
            'wall_time_s': _finite(self.wall_time_s),
            'pairs': pairs,
        }


@dataclass(frozen=True)
class BenchReport:
    """Result of :func:`run_bench`.

    :ivar datasets: one result per dataset, in run order.
    :ivar methods: the methods of the report (those not installed included).
    :ivar environment: command, date, hardware and versions (:func:`environment`).
    :ivar settings: the run's options (data folder, seeds, target voxels, rotations,
        perturbation, quick) and the settings of every method.
    :ivar wall_time_s: wall time of the whole run [s].
    :ivar unavailable: method -> why it did not run (``not installed (pip install ...)``).
    """

    datasets: tuple[DatasetResult, ...]
    methods: tuple[str, ...]
    environment: dict[str, Any]
    settings: dict[str, Any]
    wall_time_s: float
    unavailable: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The ``benchmarks.json`` document."""
        return {
            'environment': self.environment,
            'settings': self.settings,
            'criterion': _criterion_dict(),
            'methods': list(self.methods),
            'unavailable': dict(self.unavailable),
            'wall_time_s': _finite(self.wall_time_s),
            'datasets': {d.key: d.to_dict() for d in self.datasets},
        }


@dataclass(frozen=True, eq=False)
class BenchPair:
    """One pair as the methods get it.

    :ivar name: pair name (it seeds the guess).
    :ivar source: (N, 3) float32 source points, source frame [m].
    :ivar target: (M, 3) float32 target points, target frame [m].
    :ivar T_target_source: (4, 4) float64 ground truth.
    :ivar init_T_target_source: (4, 4) float64 guess of the local methods
        (:func:`perturbed_guess`).
    :ivar gravity_source: (3,) float64 gravity direction in the source frame given to
        ``cross_pcr_gravity`` (:func:`noisy_gravity`).
    :ivar source_height: height [m] of the source origin along the target's up given to
        ``cross_pcr_planar`` (:func:`noisy_height`).
    """

    name: str
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    init_T_target_source: np.ndarray
    gravity_source: np.ndarray
    source_height: float = math.nan


# -- running ----------------------------------------------------------------------------------
def run_bench(*, data_dir: str | Path | None = None,
              datasets: Sequence[str] = DATASET_GROUPS, methods: Sequence[str] = METHODS,
              seeds: Sequence[int] = DEFAULT_SEEDS, sfm_seeds: Sequence[int] | None = None,
              target_voxels: Sequence[float] = DEFAULT_TARGET_VOXELS,
              rotations: int = DEFAULT_ROTATIONS,
              perturbation: tuple[float, float] = DEFAULT_PERTURBATION,
              pair_names: Sequence[str] | None = None, config: RegistrarConfig | None = None,
              quick: bool = False, command: Sequence[str] | None = None,
              on_record: Callable[[int, int, BenchRecord], None] | None = None) -> BenchReport:
    """Run the benchmark suite.

    :param data_dir: folder holding ``manifest.json`` (``None``: :func:`find_data_dir`); needed
        only by ``real``, ``real_rotated`` and ``3dmatch_dd``.
    :param datasets: groups from :data:`DATASET_GROUPS`.
    :param methods: names from :data:`METHODS`; ``cross_pcr`` runs whether listed or not.
    :param seeds: seeds of the synthetic datasets (one pair per seed and dataset).
    :param sfm_seeds: seeds of ``synthetic_sfm`` (``None``: ``seeds``).
    :param target_voxels: target voxels of the 3DMatch-DD protocol [m].
    :param rotations: random rotations per real pair in ``real_rotated`` (>= 1).
    :param perturbation: ``(rotation [deg], translation [m])`` of the guess of the local methods.
    :param pair_names: run only these manifest pairs (``None``: all).
    :param config: base registrar config (``None``: defaults); profiles override it.
    :param quick: recorded in the report (the caller picks the smaller sets).
    :param command: the command line, for the report.
    :param on_record: called as ``on_record(done, total, record)`` after each registration.
    :raises InputError: on an unknown dataset, method or pair name, a bad seed, voxel, rotation
        count or perturbation, or a missing data folder.
    """
    datasets = choose('dataset', datasets, DATASET_GROUPS)
    if not datasets:
        raise InputError(f'the dataset selection is empty; one of {", ".join(DATASET_GROUPS)}')
    methods = choose('method', [CROSS_PCR, *methods], METHODS)
    seeds = tuple(int(s) for s in seeds)
    sfm_seeds = seeds if sfm_seeds is None else tuple(int(s) for s in sfm_seeds)
    if any(s < 0 for s in seeds + sfm_seeds):
        raise InputError(f'seeds must be non-negative, got {list(seeds + sfm_seeds)}')
    target_voxels = tuple(float(v) for v in target_voxels)
    if any(not v > 0 for v in target_voxels):
        raise InputError(f'target voxels must be > 0, got {list(target_voxels)}')
    if isinstance(rotations, bool) or int(rotations) != rotations or rotations < 1:
        raise InputError(f'rotations must be a whole number >= 1, got {rotations!r}')
    perturbation = _check_perturbation(perturbation)
    if pair_names is not None and not pair_names:
        raise InputError('the pair selection is empty')
    base = config or RegistrarConfig()
    start = time.perf_counter()
    misses = PeakMemory.without_kernel_peak
    env = environment(command)

    real: list[tuple[Pair, Profile]] = []
    data = None
    if {'real', 'real_rotated', '3dmatch_dd'} & set(datasets):
        data = find_data_dir(data_dir)
        real = _manifest_pairs(data, pair_names)
    dd_pairs = [(p, prof) for p, prof in real if _top_folder(p, data) == '3dmatch']
    if '3dmatch_dd' in datasets and not dd_pairs:
        LOG.warning('no 3dmatch pair selected: 3dmatch_dd skipped')
        datasets = tuple(d for d in datasets if d != '3dmatch_dd')
        if not datasets:
            raise InputError('no dataset left: 3dmatch_dd needs a 3dmatch pair of the manifest '
                             'among the pairs selected')
    found: dict[str, str] = {}
    unavailable = _unavailable(methods, base, found=found)
    for method, why in unavailable.items():
        LOG.warning('%s: %s; reported as such', method, why)
    # The learned backend's device, where it runs (its times are a GPU's there, and the peak
    # memory figures count the process's resident memory, not the GPU's).
    env['hardware']['learned_device'] = found.get('learned_device')
    env['hardware']['gpu'] = _gpu_name(env['hardware']['learned_device'])
    counts = {'real': len(real), 'real_rotated': len(real) * int(rotations),
              '3dmatch_dd': len(dd_pairs) * len(target_voxels),
              'synthetic_lidar': 2 * len(seeds), 'synthetic_sfm': len(sfm_seeds)}
    runner = _Runner(base, methods, unavailable, perturbation,
                     sum(counts[d] for d in datasets) * (len(methods) - len(unavailable)),
                     on_record)
    results: list[DatasetResult] = []
    for group in datasets:
        if group == 'real':
            results.append(runner.real(real))
        elif group == 'real_rotated':
            results.append(runner.real_rotated(real, int(rotations)))
        elif group == '3dmatch_dd':
            results.extend(runner.density_difference(dd_pairs, v) for v in target_voxels)
        elif group == 'synthetic_lidar':
            results.extend(runner.synthetic_lidar(seeds))
        else:
            results.append(runner.synthetic_sfm(sfm_seeds))
    settings = {
        'quick': bool(quick),
        'data': None if data is None else _display_path(data),
        'datasets': list(datasets),
        'synthetic_seeds': list(seeds),
        'synthetic_sfm_seeds': list(sfm_seeds),
        'synthetic_beams': SYNTHETIC_BEAMS,
        'target_voxels': list(target_voxels),
        'rotations': int(rotations),
        'perturbation': {'rotation_deg': perturbation[0], 'translation': perturbation[1]},
        'pairs': None if pair_names is None else list(pair_names),
        'base_config_overrides': config_diff(base),
        'guess_overrides': dict(GUESS_OVERRIDES),
        'profiles': {name: p.to_dict() for name, p in PROFILES.items()},
        'method_settings': {m: method_settings(base)[m] for m in methods},
        'memory': PeakMemory.describe(PeakMemory.without_kernel_peak == misses),
    }
    env['load_average'] = _load_average()
    return BenchReport(tuple(results), tuple(methods), env, settings,
                       time.perf_counter() - start, unavailable)


def local_first_gate(voxel: float, config: RegistrarConfig | None = None) -> float:
    """First (widest) correspondence gate [m] of the local baselines at baseline voxel
    ``voxel`` [m]: the larger of their own ``COARSE_GATE`` voxels and the widest gate this
    registrar refines a guess with (``GUESS_SCHEDULE[0]`` times its ICP gate), so that both
    reach as far from the same guess."""
    from ..core.registrar import GUESS_SCHEDULE
    from .baselines import COARSE_GATE

    cfg = config or RegistrarConfig()
    widest = (GUESS_SCHEDULE[0] * cfg.refinement.max_correspondence_distance
              * cfg.pyramid.voxel_size)
    return max(COARSE_GATE * voxel, widest)


def method_settings(config: RegistrarConfig | None = None) -> dict[str, str]:
    """What every method runs with, by name (for the report); ``v`` is the dataset's baseline
    voxel.

    :param config: the base registrar config, for the prior radii of ``cross_pcr_guess``
        (``None``: defaults).
    """
    from . import baselines as bl

    prior = (config or RegistrarConfig()).prior

    widest = local_first_gate(0.0, config)
    gates = (f'gates halving from the larger of {bl.COARSE_GATE:g}v and the widest gate this '
             f"registrar's refinement of a guess takes ({widest:g} m at its default voxel; the "
             'first gate of each dataset is under Settings per dataset) down to '
             f'{bl.FINE_GATE:g}v')
    o3d_common = 'both clouds voxel-downsampled with v, normals within 2v (30 nn), FPFH within 5v'
    return {
        CROSS_PCR: "this package's Registrar with the dataset's config (defaults plus the "
                   'profile overrides under Settings per dataset); no guess.',
        CROSS_PCR_GRAVITY: 'the same as `cross_pcr`, plus `gravity_source`: the direction of '
                           "gravity in the source frame (the ground truth's, off by "
                           f'{GRAVITY_ERROR_DEG:g} deg, as from an IMU); `gravity.tolerance='
                           f'{(config or RegistrarConfig()).gravity.tolerance:g}` deg. '
                           + NO_VERTICAL_NOTE,
        CROSS_PCR_PLANAR: 'the same as `cross_pcr_gravity`, plus `source_height`: the height '
                          "of the source origin along the target's up (the ground truth's, off "
                          f'by {HEIGHT_ERROR:g} m up or down, as a measured mount height on a '
                          'ground robot); `gravity.height_tolerance='
                          f'{(config or RegistrarConfig()).gravity.height_tolerance:g}` m.',
        CROSS_PCR_PLANAR_GUESS: 'the same as `cross_pcr_guess`, plus the gravity and the '
                                'height of `cross_pcr_planar` (a ground robot tracking its '
                                'pose).',
        CROSS_PCR_TRACK: 'the same as `cross_pcr_guess` with ' + _overrides_text(TRACK_OVERRIDES)
                         + ': the guess refined alone first, without descriptors or matching, '
                         'and that answer returned when it passes the acceptance checks (no '
                         'ambiguity check); else the chain as `cross_pcr_guess`. IR: the '
                         "refinement's nearest neighbours within the inlier distance where "
                         'that answer stood.',
        CROSS_PCR_LEARNED: 'the same as `cross_pcr` with `features.backend=learned` (the '
                           'shipped checkpoint, trained at a 0.05 m voxel; at another voxel '
                           'the network sees the clouds scaled to it, '
                           '`features.scale_to_checkpoint`; see docs/training.md).',
        CROSS_PCR_LEARNED_GRAVITY: 'the same as `cross_pcr_gravity` with '
                                   '`features.backend=learned`; a gravity-aligned checkpoint '
                                   'levels both clouds with it.',
        CROSS_PCR_GUESS: 'the same config plus ' + _overrides_text(GUESS_OVERRIDES)
                         + f' (with `prior.translation_radius={prior.translation_radius:g}` m, '
                         f'`prior.rotation_radius={prior.rotation_radius:g}` deg); the guess as '
                         '`init_T_target_source`.',
        'fpfh_ransac': f'Open3D: {o3d_common} (100 nn); RANSAC on nearest-FPFH matches (no mutual '
                       'filter), 3-point samples, edge-length (0.9) and distance (1.5v) checkers, '
                       'inlier distance 1.5v, 100k iterations, confidence 0.999, seed 0.',
        'fpfh_ransac_icp': '`fpfh_ransac`, then Open3D point-to-plane ICP with a v gate, 30 '
                           'iterations.',
        FPFH_RANSAC_EQUAL: "`fpfh_ransac` at this registrar's voxel: v is the dense voxel of "
                           "the dataset's registrar config (`pyramid.voxel_size`: "
                           f'{(config or RegistrarConfig()).pyramid.voxel_size:g} m unless '
                           'Settings per dataset overrides it) instead of the baseline voxel, '
                           'so both methods see the clouds at the same resolution and judge '
                           'inliers on the same scale. Not the same descriptors: its normals '
                           'and FPFH keep their radii of 2v and 5v, where this registrar '
                           "describes a coarser level with radii of "
                           f'{(config or RegistrarConfig()).features.normal_radius:g} and '
                           f'{(config or RegistrarConfig()).features.feature_radius:g} voxels.',
        'fgr': f'Open3D Fast Global Registration on the same FPFH ({o3d_common}), the '
               "paper's graduated non-convexity (`decrease_mu`) down to a gate of 0.5v in "
               'metres (`use_absolute_scale`), 64 iterations.',
        'o3d_icp': f'Open3D point-to-plane ICP from the guess: voxel v, target normals within 2v '
                   f'(30 nn), {gates}, {bl.STAGE_ITERATIONS} iterations per gate.',
        'o3d_gicp': "Open3D generalized ICP from the guess: voxel v, Open3D's default "
                    f'covariances, {gates}, {bl.STAGE_ITERATIONS} iterations per gate.',
        'small_gicp': 'small_gicp GICP from the guess: `preprocess_points` at v with 20-neighbour '
                      f'covariances, {gates}, {bl.STAGE_ITERATIONS} iterations per gate, '
                      f'{bl.usable_cores()} threads (the usable cores).',
        'filterreg': 'probreg FilterReg from the guess, point-to-plane on the target normals: '
                     'voxel v, normals within 2v (30 nn), GMM sigma from a quarter of the '
                     "ICP refiners' first gate, re-estimated every EM iteration (floor v/2), "
                     'outlier weight 0.1, 50 iterations.',
    }


def noisy_gravity(T_target_source: np.ndarray, name: str, target_down: np.ndarray, *,
                  error_deg: float = GRAVITY_ERROR_DEG) -> np.ndarray:
    """The target's down direction seen in the source frame, turned by ``error_deg`` about an
    axis drawn from ``name``: what an IMU would report, with its error.

    :returns: (3,) float64 unit vector in the source frame.
    """
    T = np.asarray(T_target_source, dtype=np.float64)
    true = _orthonormal(T[:3, :3]).T @ np.asarray(target_down, dtype=np.float64)
    rng = np.random.default_rng([_name_seed(name), _GRAVITY_STREAM])
    axis = _unit(np.cross(true, rng.normal(size=3)))
    return _axis_angle(axis, math.radians(error_deg)) @ true


def noisy_height(T_target_source: np.ndarray, name: str, target_down: np.ndarray, *,
                 error: float = HEIGHT_ERROR) -> float:
    """The height of the source origin along the target's up (the opposite of
    ``target_down``), off by ``error`` [m] up or down as drawn from ``name``: a camera's mount
    height on a ground robot, measured to a few centimetres."""
    T = np.asarray(T_target_source, dtype=np.float64)
    rng = np.random.default_rng([_name_seed(name), _HEIGHT_STREAM])
    sign = 1.0 if rng.random() < 0.5 else -1.0
    return float(-(T[:3, 3] @ np.asarray(target_down, dtype=np.float64)) + sign * error)


def perturbed_guess(T_target_source: np.ndarray, name: str,
                    perturbation: tuple[float, float] = DEFAULT_PERTURBATION) -> np.ndarray:
    """The ground truth perturbed by a fixed-size rigid motion in directions seeded by ``name``.

    The rotation of ``perturbation[0]`` degrees about a random axis through the position of
    the source origin in the target frame, and the translation of ``perturbation[1]`` m in a
    random direction: ``R = R_d R_gt``, ``t = t_gt + d``, so the guess has RE and TE of these
    sizes (:func:`~cross_pcr_ros.evaluation.metrics.transform_errors`; ``R_gt`` is first made
    exactly orthonormal, as the manifest's ground truth already is when it is loaded).

    :param T_target_source: (4, 4) ground truth.
    :param name: pair name; its CRC-32 seeds the axis and the direction.
    :param perturbation: ``(rotation [deg], translation [m])``.
    :returns: (4, 4) float64 guess.
    """
    rotation_deg, translation = _check_perturbation(perturbation)
    T = np.asarray(T_target_source, dtype=np.float64)
    rng = np.random.default_rng([_name_seed(name), _GUESS_STREAM])
    axis = _unit(rng.normal(size=3))
    direction = _unit(rng.normal(size=3))
    guess = np.eye(4)
    guess[:3, :3] = _axis_angle(axis, math.radians(rotation_deg)) @ _orthonormal(T[:3, :3])
    guess[:3, 3] = T[:3, 3] + translation * direction
    return guess


def random_rotation(name: str, index: int) -> np.ndarray:
    """Rotation ``index`` of pair ``name`` in ``real_rotated``: uniform on SO(3) (angles up to
    180 deg), seeded by the name's CRC-32 and the index.

    :returns: (3, 3) float64 rotation matrix.
    """
    rng = np.random.default_rng([_name_seed(name), _ROTATION_STREAM, int(index)])
    w, x, y, z = _unit(rng.normal(size=4))  # uniform unit quaternion
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotate_source(source: np.ndarray, T_target_source: np.ndarray,
                  R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate the source about its origin and compose the rotation into the ground truth.

    :param source: (N, 3) source points [m].
    :param T_target_source: (4, 4) ground truth of the unrotated source.
    :param R: (3, 3) rotation applied to the source points (``p' = R p``).
    :returns: ``(R p`` as float32, ``T_target_source @ [[R^T, 0], [0, 1]])``: the new ground
        truth maps every rotated point where the old one mapped the original.
    """
    R = np.asarray(R, dtype=np.float64)
    points = (np.asarray(source, dtype=np.float64) @ R.T).astype(np.float32)
    undo = np.eye(4)
    undo[:3, :3] = R.T
    return points, np.asarray(T_target_source, dtype=np.float64) @ undo


class PeakMemory:
    """Peak resident memory of this process during a ``with`` block, above the level at entry.

    Where the kernel allows it, the process's own high-water mark (``VmHWM`` of
    ``/proc/self/status``, reset at entry by writing ``5`` to ``/proc/self/clear_refs``) is read
    at exit: the exact peak, whatever ran. Where it refuses the reset, a background thread reads
    the resident set size from ``/proc/self/statm`` every ``interval_s`` instead (it cannot run
    while a C extension holds the GIL, and Open3D and small_gicp do for a whole call). The
    thread runs only then: it takes the GIL every ``interval_s``, which slows a Python-heavy
    method (this registrar) and not one that holds the GIL in C, an unequal cost inside the
    timing. Before the
    level at entry is read, freed heap memory goes back to the system (glibc ``malloc_trim``)
    so that earlier calls do not hide this one's growth.

    :ivar before_mib: resident memory at entry [MiB].
    :ivar peak_mib: after the block, the peak above ``before_mib`` [MiB] (>= 0; ``nan`` without
        ``/proc/self/statm``).
    :ivar samples: number of readings the thread took.
    :ivar kernel_peak: whether the kernel's high-water mark took part.
    """

    def __init__(self, interval_s: float = MEMORY_INTERVAL_S, *,
                 kernel_peak: bool = True) -> None:
        self.interval_s = float(interval_s)
        self.before_mib = math.nan
        self.peak_mib = math.nan
        self.samples = 0
        self.kernel_peak = bool(kernel_peak)
        self._fd: int | None = None
        self._max = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    #: Measurements in this process whose kernel high-water mark could not be reset (they
    #: rest on the sampling thread alone).
    without_kernel_peak = 0

    @staticmethod
    def describe(kernel_peak: bool = True) -> str:
        """One line for the report. ``kernel_peak``: whether the kernel's high-water mark took
        part in every measurement the report holds."""
        how = ('the kernel high-water mark VmHWM reset per call (exact; no sampling thread '
               'runs inside the timing)' if kernel_peak else
               f'/proc/self/statm sampled every {1e3 * MEMORY_INTERVAL_S:g} ms by a thread '
               'only: this kernel refused the reset of its high-water mark VmHWM, so what a C '
               'extension allocates and frees while it holds the GIL can be missed')
        return (f'peak resident memory of the process during the call minus its level just '
                f'before [MiB]: {how}; garbage collected and freed heap returned to the system '
                'before each call. Includes the buffers a method allocates for its own '
                'downsampling and features; shared-library loading and the first run of '
                "each method's code (an untimed warm-up call on the run's first pair) happen "
                'before.')

    def __enter__(self) -> 'PeakMemory':
        # An earlier call's garbage is collected here, not inside this one's timing.
        gc.collect()
        _trim_heap()
        try:
            self._fd = os.open('/proc/self/statm', os.O_RDONLY)
        except OSError:
            self._fd = None
            return self
        before = self._rss()
        self.before_mib = before / _MIB
        self._max = before
        if self.kernel_peak:
            self.kernel_peak = _reset_high_water_mark()
            PeakMemory.without_kernel_peak += not self.kernel_peak
        self._stop.clear()
        if not self.kernel_peak:   # the kernel's mark is exact: no thread in the timing then
            self._thread = threading.Thread(target=self._sample, name='peak-memory',
                                            daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._fd is None:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        peak = max(self._max, self._rss())
        if self.kernel_peak:
            hwm = _high_water_mark()
            if hwm is not None:
                peak = max(peak, hwm)
        os.close(self._fd)
        self._fd = None
        self.peak_mib = max(0.0, peak / _MIB - self.before_mib)

    def _rss(self) -> int:
        fields = os.pread(self._fd, 256, 0).split()
        return int(fields[1]) * _PAGE_SIZE

    def _sample(self) -> None:
        while not self._stop.wait(self.interval_s):
            value = self._rss()
            self.samples += 1
            if value > self._max:
                self._max = value


class _Runner:
    """Runs the datasets, sharing registrars and the progress count."""

    def __init__(self, base: RegistrarConfig, methods: Sequence[str],
                 unavailable: Mapping[str, str], perturbation: tuple[float, float], total: int,
                 on_record: Callable[[int, int, BenchRecord], None] | None) -> None:
        self.base = base
        self.methods = tuple(methods)
        self.unavailable = dict(unavailable)
        self.perturbation = perturbation
        self.total = total
        self.done = 0
        self.on_record = on_record
        self._registrars: dict[str, Any] = {}
        self._warmed: set[str] = set()

    @property
    def _runs_per_pair(self) -> int:
        return len(self.methods) - len(self.unavailable)

    # datasets
    def real(self, pairs: Sequence[tuple[Pair, Profile]]) -> DatasetResult:
        cases = ((self._load(pair), prof, {'profile': prof.name}) for pair, prof in pairs)
        return self._dataset(
            'real', 'Real pairs (manifest)',
            'The pairs of the shared manifest: 3DMatch RGB-D fragments (one of them a 3DLoMatch '
            'low-overlap pair) and an outdoor spinning-LiDAR pair; each pair takes the settings '
            'of its folder (see Settings).',
            tuple(dict.fromkeys(prof for _, prof in pairs)), cases, pair_table=True)

    def real_rotated(self, pairs: Sequence[tuple[Pair, Profile]],
                     rotations: int) -> DatasetResult:
        def cases() -> Iterator[tuple[BenchPair, Profile, dict[str, Any]]]:
            for pair, prof in pairs:
                loaded = self._load(pair)
                for index in range(rotations):
                    R = random_rotation(pair.name, index)
                    source, T = rotate_source(loaded.source, pair.T_target_source, R)
                    name = f'{pair.name}-rot{index}'
                    angle = metrics.rotation_error_deg(R, np.eye(3))
                    yield (self._pair(name, source, loaded.target, T), prof,
                           {'profile': prof.name, 'base_pair': pair.name, 'rotation': index,
                            'rotation_deg': round(angle, 2),
                            'source_rotation': np.round(R, 9).tolist()})

        return self._dataset(
            'real_rotated', 'Real pairs, randomly rotated',
            f'Every pair of the manifest {rotations} times, its source rotated about the source '
            'origin by a random rotation (uniform on SO(3), so up to 180 deg, seeded by the pair '
            'name and the index) and the rotation composed into the ground truth. The target '
            'and the profiles are those of the real pairs.',
            tuple(dict.fromkeys(prof for _, prof in pairs)), cases())

    def density_difference(self, pairs: Sequence[tuple[Pair, Profile]],
                           voxel: float) -> DatasetResult:
        from ..core.pointcloud import voxel_downsample

        indoor = PROFILES['indoor']
        profile = Profile(
            f'3dmatch_dd_{voxel:g}', indoor.registrar_overrides,
            max(indoor.baseline_voxel, voxel),
            f'the default config; baselines at the voxel of the sparser cloud ({voxel:g} m '
            'target) or 0.05 m, whichever is larger.')

        def cases() -> Iterator[tuple[BenchPair, Profile, dict[str, Any]]]:
            for pair, _ in pairs:
                loaded = self._load(pair)
                target = voxel_downsample(loaded.target, float(voxel))
                yield (self._pair(pair.name, loaded.source, target, pair.T_target_source),
                       profile, {'profile': profile.name})

        return self._dataset(
            f'3dmatch_dd_{voxel:g}', f'3DMatch-DD, target voxel {voxel:g} m',
            f'The 3DMatch pairs of the manifest with only the target voxel-downsampled to '
            f"{voxel:g} m (the paper's density-difference protocol).",
            (profile,), cases(), pair_table=True)

    def synthetic_lidar(self, seeds: Sequence[int]) -> list[DatasetResult]:
        from ..data import synthetic

        profile = PROFILES['synthetic_lidar']
        all_views = self._synthetic(
            'synthetic_lidar_all_views',
            f'Synthetic: depth camera vs {SYNTHETIC_BEAMS}-beam LiDAR map, all views',
            f'A full 640 x 480 depth-camera frame (source) against a merged map of three '
            f'{SYNTHETIC_BEAMS}-beam LiDAR scans of the same procedural room (target); view 0 '
            'of every seed, unfiltered, so degenerate and poorly covered views are included. '
            "Subsets by difficulty: well_posed (overlap >= 0.6: the share of the view's 5 cm "
            'voxels within 0.1 m of the map, and normal eigenvalue >= 0.03 over those voxels), '
            'degenerate (eigenvalue < 0.03), low_overlap (the rest).',
            profile, seeds,
            lambda seed: synthetic.make_cross_source_pair(
                seed, target_sensor='lidar', beams=SYNTHETIC_BEAMS), 'lidar', bins=True)
        well_posed = self._synthetic(
            'synthetic_lidar_well_posed',
            f'Synthetic: depth camera vs {SYNTHETIC_BEAMS}-beam LiDAR map, well-posed views',
            'The same rooms and maps; for every seed the first well-posed view (views 0, 1, ... '
            'drawn until overlap >= 0.6 and normal eigenvalue >= 0.03). The acceptance target '
            'of the design is RR >= 80 % here.',
            profile, seeds,
            lambda seed: synthetic.make_well_posed_pair(
                seed, target_sensor='lidar', beams=SYNTHETIC_BEAMS), 'lidar', bins=False)
        return [all_views, well_posed]

    def synthetic_sfm(self, seeds: Sequence[int]) -> DatasetResult:
        from ..data import synthetic

        return self._synthetic(
            'synthetic_sfm_all_views', 'Synthetic: depth camera vs SfM-like cloud, all views',
            'A full depth-camera frame (source) against an SfM-like reconstruction of the same '
            'room (target: texture-dependent density and noise, random holes); view 0 of every '
            'seed, unfiltered, with the same difficulty subsets.',
            PROFILES['synthetic_sfm'], seeds,
            lambda seed: synthetic.make_cross_source_pair(seed, target_sensor='sfm'), 'sfm',
            bins=True)

    # helpers
    def _synthetic(self, key: str, title: str, description: str, profile: Profile,
                   seeds: Sequence[int], make: Callable[[int], Any], prefix: str, *,
                   bins: bool) -> DatasetResult:
        skipped: list[str] = []

        def cases() -> Iterator[tuple[BenchPair, Profile, dict[str, Any]]]:
            for seed in seeds:
                try:
                    sample = make(seed)
                except CrossPCRError as exc:
                    LOG.warning('%s: seed %d skipped: %s', key, seed, exc)
                    skipped.append(f'seed {seed}: {exc}')
                    self.total -= self._runs_per_pair
                    continue
                name = f'{prefix}-s{seed}-v{sample.view}'
                tags = {'profile': profile.name, 'seed': seed, 'view': int(sample.view),
                        'overlap': round(float(sample.overlap), 4),
                        'min_normal_eigenvalue': round(float(sample.min_normal_eigenvalue), 4),
                        'difficulty': sample.difficulty,
                        'source_points': int(len(sample.source)),
                        'target_points': int(len(sample.target))}
                # float32, as the clouds of the real pairs are read
                pair = self._pair(name, np.asarray(sample.source, dtype=np.float32),
                                  np.asarray(sample.target, dtype=np.float32),
                                  np.array(sample.T_target_source, dtype=np.float64))
                yield pair, profile, tags

        subsets = ('well_posed', 'degenerate', 'low_overlap') if bins else ()
        return self._dataset(key, title, description, (profile,), cases(), subsets=subsets,
                             skipped=skipped)

    def _dataset(self, key: str, title: str, description: str, profiles: tuple[Profile, ...],
                 cases: Iterable[tuple[BenchPair, Profile, dict[str, Any]]], *,
                 subsets: Sequence[str] = (), skipped: Sequence[str] = (),
                 pair_table: bool = False) -> DatasetResult:
        start = time.perf_counter()
        records: dict[str, list[BenchRecord]] = {m: [] for m in self.methods}
        tags: dict[str, dict[str, Any]] = {}
        for pair, profile, pair_tags in cases:
            tags[pair.name] = dict(pair_tags, init_T_target_source=np.round(
                pair.init_T_target_source, 9).tolist())
            for method in self.methods:
                records[method].append(self._run(method, pair, profile))
        frozen = {m: tuple(rs) for m, rs in records.items()}
        members = {'all': None}
        for difficulty in subsets:
            members[difficulty] = {n for n, t in tags.items() if t.get('difficulty') == difficulty}
        summaries = {name: self._summaries(frozen, names) for name, names in members.items()}
        configs = tuple(self.base.replace(**dict(p.registrar_overrides)) for p in profiles)
        return DatasetResult(key, title, description, profiles, configs, frozen, tags,
                             summaries, tuple(skipped), time.perf_counter() - start,
                             pair_table)

    def _summaries(self, records: Mapping[str, Sequence[BenchRecord]],
                   names: set[str] | None) -> dict[str, MethodSummary]:
        chosen = {m: [r for r in rs if names is None or r.name in names]
                  for m, rs in records.items()}
        return {m: summarize_method(m, rs, reference=chosen[CROSS_PCR],
                                    reference_guess=chosen.get(CROSS_PCR_GUESS),
                                    status=self.unavailable.get(m, 'ok'))
                for m, rs in chosen.items()}

    def _pair(self, name: str, source: np.ndarray, target: np.ndarray,
              T: np.ndarray) -> BenchPair:
        T = np.array(T, dtype=np.float64)
        guess = perturbed_guess(T, name, self.perturbation)
        down = target_down_vector(self.base)
        gravity = noisy_gravity(T, name, down)
        for array in (source, target, T, guess, gravity):
            array.setflags(write=False)
        return BenchPair(name, source, target, T, guess, gravity, noisy_height(T, name, down))

    def _load(self, pair: Pair) -> BenchPair:
        from ..data.io import read_point_cloud

        return self._pair(pair.name, read_point_cloud(pair.source),
                          read_point_cloud(pair.target), pair.T_target_source)

    def _run(self, method: str, pair: BenchPair, profile: Profile) -> BenchRecord:
        if method in self.unavailable:
            return _failure(pair, method, self.unavailable[method], math.nan, None)
        run = self._run_registrar if method in REGISTRAR_METHODS else self._run_baseline
        if method not in self._warmed:
            # One untimed call first, its record thrown away: the first call of a method
            # pays for code paths run for the first time in the process (lazy imports,
            # library pages read in), which would count against whichever pair came first.
            self._warmed.add(method)
            run(method, pair, profile)
        record = run(method, pair, profile)
        self.done += 1
        LOG.info('[%d/%d] %s %s: %s', self.done, self.total, record.name, record.method,
                 'ok' if record.success else 'fail')
        if self.on_record is not None:
            self.on_record(self.done, self.total, record)
        return record

    def _run_registrar(self, method: str, pair: BenchPair, profile: Profile) -> BenchRecord:
        guess = method in GUESS_METHODS
        try:
            registrar = self._registrar(profile, guess, learned=method in LEARNED_METHODS,
                                        track=method == CROSS_PCR_TRACK)
        except CrossPCRError as exc:
            return _failure(pair, method, f'error: {exc}', math.nan, None)
        except Exception as exc:  # e.g. a checkpoint torch cannot load: the run goes on
            LOG.exception('%s: building the registrar failed', method)
            return _failure(pair, method, f'error: {type(exc).__name__}: {exc}', math.nan, None)
        init = pair.init_T_target_source if guess else None
        gravity = pair.gravity_source if method in GRAVITY_METHODS else None
        height = pair.source_height if method in HEIGHT_METHODS else None
        memory = PeakMemory()
        start = time.perf_counter()
        try:
            with memory:
                start = time.perf_counter()
                result = registrar.register(pair.source, pair.target, init_T_target_source=init,
                                            gravity_source=gravity, source_height=height)
                elapsed = time.perf_counter() - start
        except CrossPCRError as exc:
            return _failure(pair, method, f'error: {exc}', time.perf_counter() - start, False,
                            memory.peak_mib)
        except Exception as exc:
            # A defect on one pair is recorded as a failure with its error (and logged with
            # its traceback), not allowed to end a half-hour run without a report.
            LOG.exception('%s on %s failed', method, pair.name)
            return _failure(pair, method, f'error: {type(exc).__name__}: {exc}',
                            time.perf_counter() - start, False, memory.peak_mib)
        ir, selected = registrar_inlier_ratios(result, pair.T_target_source)
        record = _score(pair, method, result.T_target_source, ir, result.num_correspondences,
                        bool(result.accepted), str(result.reason), elapsed, memory.peak_mib,
                        selected)
        return dataclass_replace(
            record, alternative_rank=alternative_rank(record.success, result.alternatives,
                                                      pair.T_target_source),
            num_alternatives=len(result.alternatives))

    def _run_baseline(self, method: str, pair: BenchPair, profile: Profile) -> BenchRecord:
        from . import baselines

        memory = PeakMemory()
        voxel = profile.baseline_voxel
        if method == FPFH_RANSAC_EQUAL:
            voxel = self.base.replace(**profile.registrar_overrides).pyramid.voxel_size
        start = time.perf_counter()
        try:
            with memory:
                start = time.perf_counter()   # after the memory probe's setup, as above
                if method in baselines.LOCAL_BASELINES:
                    result = baselines.run_local(
                        method, pair.source, pair.target, pair.init_T_target_source,
                        voxel_size=voxel,
                        max_correspondence_distance=local_first_gate(
                            voxel, self.base.replace(**profile.registrar_overrides)))
                else:
                    result = baselines.run_baseline(BASELINE_OF.get(method, method),
                                                    pair.source, pair.target, voxel_size=voxel)
        except Exception as exc:  # a third-party failure on one pair must not end the run
            LOG.warning('%s on %s failed: %s', method, pair.name, exc)
            # Its time until it failed counts, as a failed registration's does: a method
            # whose failures left its times out would look faster over fewer pairs.
            return _failure(pair, method, f'error: {exc}', time.perf_counter() - start, None,
                            memory.peak_mib)
        T = pair.T_target_source
        if method in baselines.LOCAL_BASELINES:
            ir, count = math.nan, 0
        else:
            ir = metrics.inlier_ratio(result.correspondences_source,
                                      result.correspondences_target, T)
            count = len(result.correspondences_source)
        selected = math.nan
        if method in SELECTING_BASELINES:
            selected = metrics.inlier_ratio(result.selected_source, result.selected_target, T)
        return _score(pair, method, result.T_target_source, ir, count, None, '', result.time_s,
                      memory.peak_mib, selected)

    def _registrar(self, profile: Profile, guess: bool, learned: bool = False,
                   track: bool = False) -> Any:
        from ..core import Registrar

        overrides = dict(profile.registrar_overrides)
        if guess:
            overrides.update(GUESS_OVERRIDES)
        if track:
            overrides.update(TRACK_OVERRIDES)
        if learned:
            overrides.update(LEARNED_OVERRIDES)
        key = json.dumps(overrides, sort_keys=True)
        if key not in self._registrars:
            self._registrars[key] = Registrar(self.base.replace(**overrides))
        return self._registrars[key]


def alternative_rank(success: bool, alternatives: np.ndarray, T_gt: np.ndarray) -> int:
    """0 when the answer is right (``success``), else the 1-based rank of the first of
    ``alternatives`` (K, 4, 4) that meets the success criterion against ``T_gt`` (4, 4), -1
    when none does."""
    if success:
        return 0
    for rank, T in enumerate(alternatives, start=1):
        re, te = metrics.transform_errors(np.asarray(T, dtype=np.float64), T_gt)
        if metrics.is_success(re, te, criterion=metrics.CROSS_SOURCE):
            return rank
    return -1


def registrar_inlier_ratios(result: Any, T_gt: np.ndarray) -> tuple[float, float]:
    """IR and IR sel. of a :class:`~cross_pcr_ros.core.RegistrationResult` under the ground
    truth ``T_gt`` (4, 4): the IR of all its final correspondences (the dense members of every
    correspondence group), and of those its answer agrees with (``inlier_mask``: within the
    inlier distance under the answer, as RANSAC's inlier matches are under its answer); 0 where
    there are none (an answer of the correlative search rests on no feature match)."""
    src, tgt = result.correspondences_source, result.correspondences_target
    mask = np.asarray(result.inlier_mask, dtype=bool)
    return (metrics.inlier_ratio(src, tgt, T_gt),
            metrics.inlier_ratio(src[mask], tgt[mask], T_gt))


def summarize_method(method: str, records: Sequence[BenchRecord | PairRecord], *,
                     reference: Sequence[BenchRecord | PairRecord] | None = None,
                     reference_guess: Sequence[BenchRecord | PairRecord] | None = None,
                     status: str = 'ok') -> MethodSummary:
    """:func:`~cross_pcr_ros.evaluation.evaluate.summarize_records` plus the 95th percentile of
    the time, the time ratios, the peak memory and the IR of the selected correspondences.

    :param method: method name.
    :param records: its records on one subset.
    :param reference: ``cross_pcr``'s records on the same subset, for ``time_ratio``.
    :param reference_guess: ``cross_pcr_guess``'s, for ``time_ratio_guess``.
    :param status: ``ok``, or why the method did not run.
    """
    times = _finite_values(r.time_s for r in records)
    p95 = float(np.percentile(times, TIME_PERCENTILE)) if times.size else math.nan
    memory = _finite_values(getattr(r, 'peak_memory_mib', math.nan) for r in records)
    selected = _finite_values(getattr(r, 'selected_inlier_ratio', math.nan) for r in records)
    ranks = [getattr(r, 'alternative_rank', None) for r in records]
    # A registrar's record without a result (an error) counts as wrong; other methods have none.
    with_alternatives = (sum(1 for rank in ranks if rank is not None and rank >= 0)
                         if method in REGISTRAR_METHODS else None)
    return MethodSummary(
        method, summarize_records(records), p95,
        time_ratio=_time_ratio(records, reference),
        time_ratio_guess=_time_ratio(records, reference_guess),
        median_peak_memory_mib=float(np.median(memory)) if memory.size else math.nan,
        max_peak_memory_mib=float(memory.max()) if memory.size else math.nan,
        selected_inlier_ratio=float(selected.mean()) if selected.size else math.nan,
        num_right_with_alternatives=with_alternatives, status=status)


# -- inputs -----------------------------------------------------------------------------------
def find_data_dir(explicit: str | Path | None = None) -> Path:
    """The folder holding ``manifest.json``.

    :param explicit: a folder given by the user; otherwise :data:`DEFAULT_DATA` is looked up
        against the working directory, then against the repository root of this package.
    :raises InputError: no such folder, or it lacks ``manifest.json``.
    """
    if explicit is not None:
        folder = Path(explicit)
        if not (folder / 'manifest.json').is_file():
            raise InputError(f'data folder {folder} has no manifest.json')
        return folder
    repo = Path(__file__).resolve().parents[2]
    for root in (Path.cwd(), repo):
        folder = root / DEFAULT_DATA
        if (folder / 'manifest.json').is_file():
            return folder
    raise InputError(f'no {DEFAULT_DATA / "manifest.json"} next to the working directory or the '
                     'repository; pass --data DIR, or run only the synthetic datasets '
                     '(--datasets synthetic_lidar,synthetic_sfm)')


def parse_seeds(text: str) -> tuple[int, ...]:
    """Seeds from ``A:B`` (``A`` up to ``B - 1``), ``a,b,c`` or a single ``n``.

    :raises InputError: on a malformed or empty selection.
    """
    text = text.strip()
    try:
        if ':' in text:
            low, _, high = text.partition(':')
            seeds = tuple(range(int(low), int(high)))
        else:
            seeds = tuple(int(s) for s in text.split(',') if s.strip())
    except ValueError:
        raise InputError(f'seeds must be A:B, a,b,c or n, got {text!r}') from None
    if not seeds or any(s < 0 for s in seeds):
        raise InputError(f'seeds must select at least one non-negative seed, got {text!r}')
    if len(set(seeds)) != len(seeds):
        # One pair twice would be two records of one name: paired counts and time ratios
        # match records by name.
        raise InputError(f'seeds must not repeat, got {text!r}')
    return seeds


def parse_list(text: str) -> tuple[str, ...]:
    """Comma-separated names, blanks dropped."""
    return tuple(s.strip() for s in text.split(',') if s.strip())


def parse_voxels(text: str) -> tuple[float, ...]:
    """Comma-separated positive voxel sizes [m].

    :raises InputError: on a value that is not a positive number.
    """
    try:
        voxels = tuple(float(s) for s in parse_list(text))
    except ValueError:
        raise InputError(f'target voxels must be numbers, got {text!r}') from None
    if not voxels or any(not (0 < v < math.inf) for v in voxels):
        raise InputError(f'target voxels must be positive numbers, got {text!r}')
    if len(set(voxels)) != len(voxels):
        raise InputError(f'target voxels must not repeat (each is one dataset), got {text!r}')
    return voxels


def parse_perturbation(text: str) -> tuple[float, float]:
    """``DEG,M``: rotation [deg] in [0, 180] and translation [m] >= 0 of the guess.

    :raises InputError: on anything else.
    """
    parts = parse_list(text)
    try:
        values = tuple(float(s) for s in parts)
    except ValueError:
        values = ()
    if len(values) != 2:
        raise InputError(f'the perturbation must be DEG,M (e.g. 10,0.5), got {text!r}')
    return _check_perturbation(values)


def environment(command: Sequence[str] | None = None) -> dict[str, Any]:
    """Command, date, hardware and library versions of a run."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count()
    return {
        'command': None if command is None else shlex.join(command),
        'date': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
        'hardware': {'cpu': _cpu_model(), 'cores': os.cpu_count(), 'usable_cores': usable,
                     'memory_gib': _memory_gib(), 'machine': platform.machine()},
        'platform': platform.platform(terse=True),
        'load_average': _load_average(),
        'source_revision': _source_revision(),
        'versions': {'cross_pcr_ros': _version('cross_pcr_ros'),
                     'python': platform.python_version(), 'numpy': np.__version__,
                     'scipy': _version('scipy'), 'open3d': _version('open3d'),
                     'small_gicp': _version('small_gicp'), 'probreg': _version('probreg'),
                     'torch': _version('torch')},
    }


def _gpu_name(device: str | None) -> str | None:
    """The name of the CUDA ``device`` (``'cuda:N'``) the learned backend runs on, else None
    (torch is loaded by then: the learned registrar was built)."""
    torch = sys.modules.get('torch')
    if torch is None or not device or not device.startswith('cuda'):
        return None
    try:
        return torch.cuda.get_device_name(torch.device(device))
    except Exception:  # noqa: BLE001 - a name is a courtesy of the report
        return None


# -- report -----------------------------------------------------------------------------------
def write_report(report: BenchReport, output_dir: str | Path) -> tuple[Path, Path]:
    """Write ``benchmarks.md``, ``benchmarks.json`` and (with matplotlib) ``benchmarks.png``
    into ``output_dir`` (created if needed).

    :returns: the paths of the markdown and the JSON file.
    """
    from ..data.io import write_text_whole

    folder = Path(output_dir)
    folder.mkdir(parents=True, exist_ok=True)
    md = folder / MARKDOWN_NAME
    js = folder / JSON_NAME
    document = report.to_dict()
    # Everything is made before anything is replaced: a failure leaves the previous report
    # whole, and a success leaves no file of another run beside it.
    text = json.dumps(document, indent=1, allow_nan=False) + '\n'
    png, fresh = folder / PLOT_NAME, folder / (PLOT_NAME + '.partial.png')
    try:
        plotted = write_plot(document, fresh)
        markdown = format_markdown(report, plot=PLOT_NAME if plotted else None)
        write_text_whole(js, text)
        write_text_whole(md, markdown)
        if plotted:
            os.replace(fresh, png)
        else:
            png.unlink(missing_ok=True)   # a figure of an older run would contradict the tables
    finally:
        fresh.unlink(missing_ok=True)
    return md, js



def recall_grid(document: Mapping[str, Any]) -> tuple[list[str], list[str], np.ndarray]:
    """Datasets (rows), methods (columns) and their RR [%] on subset ``all`` from a
    :meth:`BenchReport.to_dict` document (or the JSON file read back); NaN where a method did
    not run (not installed, failed to load) or a dataset has no pairs."""
    methods = list(document['methods'])
    rows, values = [], []
    for key, dataset in document['datasets'].items():
        summaries = dataset['subsets'].get('all', {}).get('methods', {})
        if not any(summaries.get(m, {}).get('num_pairs') for m in methods):
            continue
        rows.append(key)
        values.append([_plot_value(summaries.get(m), 'registration_recall', 100.0)
                       for m in methods])
    return rows, methods, np.array(values, dtype=np.float64).reshape(len(rows), len(methods))


def write_plot(document: Mapping[str, Any], path: Path) -> bool:
    """The figure of a bench run: RR of every method on every dataset (a colour table), and
    each method's median time against its RR on :data:`PLOT_TIME_DATASET` (or the first
    dataset when that one did not run).

    :param document: :meth:`BenchReport.to_dict` output, or ``benchmarks.json`` read back.
    :returns: False (with a log line) without matplotlib or without a dataset to draw.
    """
    plt = pyplot(LOG)
    if plt is None:
        return False
    rows, methods, grid = recall_grid(document)
    if not rows:
        LOG.warning('no dataset with pairs: no plot written')
        return False
    fig, (left, right) = plt.subplots(1, 2, figsize=(16, 0.45 * len(rows) + 4.5),
                                      gridspec_kw={'width_ratios': [1.6, 1]})
    image = left.imshow(np.ma.masked_invalid(grid), cmap='viridis', vmin=0, vmax=100,
                        aspect='auto')
    image.cmap.set_bad('lightgrey')
    for (r, c), value in np.ndenumerate(grid):
        left.text(c, r, 'n/a' if np.isnan(value) else f'{value:.0f}', ha='center',
                  va='center', fontsize=8, color='black' if np.isnan(value) or value > 60
                  else 'white')
    left.set_xticks(range(len(methods)), methods, rotation=45, ha='right', fontsize=8)
    left.set_yticks(range(len(rows)), rows, fontsize=8)
    left.set_title('registration recall [%] (subset all)')
    fig.colorbar(image, ax=left, fraction=0.03)
    key = PLOT_TIME_DATASET if PLOT_TIME_DATASET in rows else rows[0]
    summaries = document['datasets'][key]['subsets']['all']['methods']
    for method in methods:
        time_s = _plot_value(summaries.get(method), 'median_time_s')
        recall = _plot_value(summaries.get(method), 'registration_recall', 100.0)
        if not (np.isfinite(time_s) and np.isfinite(recall) and time_s > 0):
            continue
        ours = method in REGISTRAR_METHODS
        right.scatter(time_s, recall, marker='o' if method in GLOBAL_METHODS else 's',
                      color='tab:red' if ours else 'tab:blue', zorder=3)
        right.annotate(method, (time_s, recall), textcoords='offset points', xytext=(4, 3),
                       fontsize=7)
    right.set_xscale('log')
    right.set_ylim(-5, 105)
    right.set_xlabel('median time per pair [s] (log)')
    right.set_ylabel('registration recall [%]')
    right.set_title(f'{key}: time against recall\n(circles: global, squares: from a guess; '
                    'red: this package)', fontsize=9)
    right.grid(True, which='both', alpha=0.3)
    env = document.get('environment', {})
    fig.suptitle(f'cross-pcr bench, {env.get("date", "")}, '
                 f'{env.get("hardware", {}).get("cpu", "")}, revision '
                 f'{env.get("source_revision") or "unknown"}', fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _plot_value(summary: Mapping[str, Any] | None, name: str, scale: float = 1.0) -> float:
    """A summary figure for the plot, NaN when the method did not run or has no value."""
    if not summary or summary.get('status', 'ok') != 'ok' or not summary.get('num_pairs'):
        return math.nan
    value = summary.get(name)
    return math.nan if value is None else float(value) * scale


def _inputs_text(method: str) -> str:
    """What a method gets besides the clouds, for the Methods table."""
    extras = (['guess'] if method in LOCAL_METHODS else []) + (
        ['gravity'] if method in GRAVITY_METHODS else []) + (
        ['height'] if method in HEIGHT_METHODS else [])
    return ' + '.join(['clouds', *extras])


def format_headline(report: BenchReport) -> str:
    """Markdown table: per dataset (subset ``all``), every method's RR and its median time as a
    multiple of ``cross_pcr``'s on the same pairs."""
    return _per_dataset(report, report.methods, lambda ms: (
        f'{_rr(ms.summary)}, {_ratio(ms.time_ratio)}'))


def format_accepted(report: BenchReport) -> str:
    """Markdown table: per dataset (subset ``all``), the share of pairs each self-checking
    method accepted and got right, then its acceptance precision."""
    def cell(ms: MethodSummary) -> str:
        s = ms.summary
        if s.num_accepted_right is None:
            return '-'
        return (f'{_pct(s.accepted_recall)} ({s.num_accepted_right}/{s.num_pairs}), '
                f'precision {_pct(s.acceptance_precision)}')

    return _per_dataset(report, [m for m in report.methods if m.startswith(CROSS_PCR)], cell)


def format_alternatives(report: BenchReport) -> str:
    """Markdown table: per dataset (subset ``all``), the share of pairs where the registrar's
    answer or one of its ``alternatives`` is right, and the plain RR beside it."""
    def cell(ms: MethodSummary) -> str:
        s = ms.summary
        if ms.num_right_with_alternatives is None or not s.num_pairs:
            return '-'
        share = ms.num_right_with_alternatives / s.num_pairs
        return f'{_pct(share)} ({ms.num_right_with_alternatives}/{s.num_pairs}; RR {_rr(s)})'

    return _per_dataset(report, [m for m in report.methods if m in REGISTRAR_METHODS
                                 and m != CROSS_PCR_TRACK], cell)


def _per_dataset(report: BenchReport, methods: Sequence[str],
                 cell: Callable[[MethodSummary], str]) -> str:
    """Markdown table of one ``cell`` per method and dataset (subset ``all``; a method that did
    not run shows its status), datasets without pairs left out."""
    rows = []
    for dataset in report.datasets:
        summaries = dataset.subsets['all']
        if not _subset_size(summaries):
            continue
        rows.append([dataset.key, str(_subset_size(summaries))]
                    + [_status_cell(summaries[m]) or cell(summaries[m]) for m in methods])
    return _table(['dataset', 'pairs', *methods], rows)


def format_overview(report: BenchReport) -> str:
    """Markdown table of the RR of every method on every dataset and subset."""
    head = ['dataset', 'subset', 'pairs', *report.methods]
    rows = []
    for dataset in report.datasets:
        for subset, methods in dataset.subsets.items():
            if subset not in ('all', 'well_posed') or not _subset_size(methods):
                continue
            cells = [dataset.key, subset, str(_subset_size(methods))]
            cells += [_status_cell(methods[m]) or _rr(methods[m].summary)
                      for m in report.methods]
            rows.append(cells)
    return _table(head, rows)


def format_markdown(report: BenchReport, plot: str | None = None) -> str:
    """The ``benchmarks.md`` text; ``plot``: the file name of the figure next to it, if any."""
    from ..core.registrar import CREDIBLE_RIVALS

    env = report.environment
    hw = env['hardware']
    versions = ', '.join(f'{k} {v}' for k, v in env['versions'].items())
    settings = report.settings
    seeds = settings['synthetic_seeds']
    rotation_deg, translation = _perturbation_of(settings)
    local = [m for m in report.methods if m in LOCAL_METHODS]
    lines = [
        '# Benchmarks',
        '',
        'Generated by `cross-pcr bench`; do not edit by hand, rerun the command.'
        + (' **Quick mode: a smoke test on small subsets, not reference numbers.**'
           if settings['quick'] else ''),
        '',
        '## Headline',
        '',
        'Registration recall (RE < {:g} deg and TE < {:g} m) of every method on every dataset, '
        "then its median time as a multiple of `cross_pcr`'s on the same pairs in the same "
        'run. `cross_pcr` and the FPFH baselines see only the two clouds'.format(
            metrics.MAX_ROTATION_ERROR_DEG, metrics.MAX_TRANSLATION_ERROR)
        + ('; ' + ', '.join(f'`{m}`' for m in GRAVITY_METHODS if m in report.methods)
           + f' also get the direction of gravity in the source frame ({GRAVITY_ERROR_DEG:g} '
           'deg off, as from an IMU; ' + NO_VERTICAL_NOTE.rstrip('.') + ')'
           if any(m in report.methods for m in GRAVITY_METHODS) else '')
        + ('; ' + ', '.join(f'`{m}`' for m in HEIGHT_METHODS if m in report.methods)
           + f" also the source origin's height along the target's up ({HEIGHT_ERROR:g} m off, "
           'as a camera on a ground robot)'
           if any(m in report.methods for m in HEIGHT_METHODS) else '')
        + ('; ' + ', '.join(f'`{m}`' for m in local) + f' start from the ground truth '
           f'perturbed by {rotation_deg:g} deg and {translation:g} m (see Protocol).'
           if local else '.'),
        '',
        format_headline(report),
        '',
        'RR counts every right answer, also one the registrar rejected itself. What a user '
        'who takes only accepted answers gets: the share of pairs accepted and right, then '
        'the share of accepted answers that are right (precision).',
        '',
        format_accepted(report),
        '',
        "Right among the registrar's answer and its alternatives (`RegistrationResult."
        "alternatives`: the credible distinct poses its ambiguity check compared, at most "
        f'{CREDIBLE_RIVALS}), then its RR: what a multi-hypothesis tracker or a second '
        'view has to choose from.',
        '',
        format_alternatives(report),
        '',
        *([f'![registration recall of every method on every dataset, and time against recall]'
           f'({plot})', ''] if plot else []),
        f'- command: `{env["command"] or "run_bench()"}` (`cross-pcr` is '
        '`python -m cross_pcr_ros.cli`)',
        f'- date: {env["date"]}',
        f'- wall time: {_duration(report.wall_time_s)}',
        f'- hardware: {hw["cpu"]}, {hw["cores"]} cores ({hw["usable_cores"]} usable), '
        f'{hw.get("memory_gib", "?")} GiB memory'
        + (f'; the learned backend on {hw["learned_device"]}'
           + (f' ({hw["gpu"]}: its times are the GPU\'s, its memory not in the peak figures)'
              if hw.get('gpu') else '') if hw.get('learned_device') else '')
        + f', {env["platform"]}'
        + (f'; load average at the end {env["load_average"][0]:g} / '
           f'{env["load_average"][1]:g} / {env["load_average"][2]:g} (1 / 5 / 15 min)'
           if env.get('load_average') else ''),
        f'- versions: {versions}; source revision '
        f'`{env.get("source_revision") or "unknown"}`',
        f'- data: `{settings["data"]}`' if settings['data'] else '- data: not used',
        f'- synthetic seeds: {_seed_text(seeds)} ({len(seeds)} seeds'
        + (f' of the test split {_seed_text(TEST_SPLIT)}, apart from the tuning seeds below it '
           'and the training seeds above it'
           + (f'; {seed_split_label(seeds)}: not clean held-out figures (README, Which seeds)'
              if any(s in SEEN_TEST_SEEDS for s in seeds) else '')
           if set(seeds) <= set(TEST_SPLIT) else
           ', not all of them in the test split '
           f'{_seed_text(TEST_SPLIT)}: not held-out figures')
        + f'), {settings["synthetic_beams"]}-beam LiDAR maps'
        + ('' if settings['synthetic_sfm_seeds'] == seeds else
           f'; SfM-like pairs on seeds {_seed_text(settings["synthetic_sfm_seeds"])}'),
        f'- random rotations per real pair (real_rotated): {settings.get("rotations", "-")}',
        f'- methods: {", ".join(report.methods)}'
        + (''.join(f'; `{m}` {why}' for m, why in report.unavailable.items())),
        '',
        '## Protocol',
        '',
        f'- Success: RE < {metrics.MAX_ROTATION_ERROR_DEG:g} deg and TE < '
        f"{metrics.MAX_TRANSLATION_ERROR:g} m (the paper's cross-source criterion, used for "
        'every dataset). RR is the share of successful pairs; RE and TE are means over the '
        'successful pairs.',
        '- RR 95 % CI: the Wilson score interval of the RR over the pairs of the row (a few '
        'pairs leave it wide: 14 of 20 is 48-85 %). +/- vs ref.: pairs the method registers '
        'that the reference does not, and the other way round, on the same pairs (a paired '
        f'count, which tells methods apart where their intervals overlap); the reference is '
        f'`{CROSS_PCR_GUESS}` for the other methods that start from the guess (the same '
        f'inputs), `{CROSS_PCR}` for the rest.',
        f'- IR: share of correspondences within {metrics.INLIER_THRESHOLD:g} m under the ground '
        'truth (a fixed distance, as in 3DMatch, whatever the voxel: matches between points '
        'a coarse voxel apart score below 100 % even when they are right); '
        "the registrar's methods (`cross_pcr*`): their final correspondences (those of "
        "`cross_pcr_track` where its tracked answer stood: the refinement's nearest neighbours "
        'within the inlier distance); FPFH baselines: '
        'the putative FPFH nearest-neighbour matches; the local refiners have none (`-`). FMR: '
        f'share of pairs with IR > {100 * metrics.FMR_THRESHOLD:g} %. IR sel.: IR of the '
        "correspondences the answer rests on: the registrar's final ones that its answer "
        'agrees with (within its inlier distance under the answer, `inlier_mask`; 0 where '
        "none does, as for an answer of the correlative search alone), RANSAC's inlier "
        'matches (its nearest-FPFH matches of every source point, not a subset, within its '
        'inlier distance under its answer; for `fpfh_ransac_icp` the answer of its RANSAC '
        "stage, before the ICP; not Open3D's `correspondence_set`, which pairs every source "
        'point with its nearest target point under the answer, whatever the features '
        'matched).',
        "- Accepted / precision: the registrar's methods check their own answer; "
        'precision is the share of accepted results that are successes; accepted & right: '
        'the pairs accepted that are successes (and their share of all pairs). RR counts a '
        'success whether the method accepted it or not. The baselines have no self-check '
        '(`-`).',
        '- Time: wall time of one registration, arrays in to transform out, on the CPU '
        '(loading and simulation excluded; each method first runs once, untimed, on the '
        "run's first pair): median and 95th percentile (interpolated linearly: with 20 pairs "
        'between the two longest times, with 2 or 3 pairs near the longest); x cross_pcr: the '
        "method's median divided by `cross_pcr`'s median on the same pairs of the same run "
        '(the JSON also holds `time_ratio_guess`, against `cross_pcr_guess`).',
        f'- Memory: {settings.get("memory") or PeakMemory.describe(True)} Median and largest '
        'over the pairs.',
        f'- Guess of the local methods: the ground truth rotated by {rotation_deg:g} deg about '
        'a random axis through the position of the source origin and shifted by '
        f'{translation:g} m in a random direction, both directions drawn from a generator '
        'seeded by the CRC-32 of the pair name; so the guess has TE = '
        f'{translation:g} m and RE = {rotation_deg:g} deg'
        + (' and fails the criterion by itself.' if not metrics.is_success(
            rotation_deg, translation) else '.')
        + ' Every local method gets the same guess for a pair.',
        '- Seeds: registrar `seed` 0, Open3D seed 0, synthetic scenes from their seeds, guesses '
        'and rotations from the pair names; only the times, the memory and '
        "Open3D's multi-threaded RANSAC may vary between runs.",
    ]
    if settings['base_config_overrides']:
        lines.append('- Base config (from `--config` / `--set`): ' + ', '.join(
            f'`{k}={v}`' for k, v in settings['base_config_overrides'].items()))
    described = settings.get('method_settings') or method_settings()
    lines += ['', '## Methods', '',
              'v is the baseline voxel of the dataset (Settings per dataset).', '',
              _table(['method', 'input', 'settings', 'package'],
                     [[m, _inputs_text(m),
                       described.get(m, '-'), _package_text(m, env, report.unavailable)]
                      for m in report.methods])]
    lines += ['', '## Settings per dataset', '',
              _table(['dataset', 'profile', 'pairs', 'cross_pcr overrides',
                      'baseline voxel [m]', 'local first gate [m]', 'why'],
                     [[d.key, p.name, str(d.profile_size(p)),
                       _overrides_text(p.registrar_overrides), f'{p.baseline_voxel:g}',
                       f'{local_first_gate(p.baseline_voxel, c):g}', p.why]
                      for d in report.datasets for p, c in zip(d.profiles, d.configs)]),
              '', '## Overview: registration recall', '', format_overview(report)]
    for dataset in report.datasets:
        lines += ['', f'## {dataset.title}', '', dataset.description, '']
        if dataset.skipped:
            lines += ['Skipped: ' + '; '.join(dataset.skipped), '']
        if len(dataset.subsets) > 1:
            lines += ['Pairs per subset: ' + ', '.join(
                f'{name} {_subset_size(m)}' for name, m in dataset.subsets.items()) + '.', '']
        lines.append(_summary_table(dataset, report.methods))
        for method in REGISTRAR_METHODS:
            verdicts = dataset.verdicts(method)
            if method in report.methods and method not in report.unavailable and verdicts:
                lines += ['', f'`{method}` verdicts: ' + ', '.join(
                    f'{k} {n}' for k, n in verdicts.most_common()) + '.']
        if dataset.pair_table:
            lines += ['', _pair_table(dataset, report.methods, report.unavailable)]
        lines.append(f'\nDataset wall time: {_duration(dataset.wall_time_s)}.')
    return '\n'.join(lines) + '\n'


def _summary_table(dataset: DatasetResult, methods: Sequence[str]) -> str:
    head = ['subset', 'method', 'pairs', 'RR', 'RR 95 % CI', '+/- vs ref.', 'RE [deg]',
            'TE [m]', 'IR', 'FMR', 'IR sel.', 'accepted', 'precision', 'accepted & right',
            'median [s]', 'p95 [s]',
            'x cross_pcr', 'peak MiB', 'max MiB']
    rows = []
    for subset, summaries in dataset.subsets.items():
        if not _subset_size(summaries):
            continue
        members = None if subset == 'all' else {
            name for name, tags in dataset.tags.items() if tags.get('difficulty') == subset}
        for method in methods:
            ms = summaries[method]
            s = ms.summary
            if not ms.ran:
                rows.append([subset, method, str(s.num_pairs), _status_cell(ms)]
                            + ['-'] * (len(head) - 4))
                continue
            won, lost = paired_counts(dataset.records[method],
                                      dataset.records[paired_reference(method, methods)],
                                      members)
            rows.append([
                subset, method, str(s.num_pairs), _rr(s), _interval(s),
                '-' if method == CROSS_PCR else f'+{won} / -{lost}',
                _num(s.rotation_error_deg, 2),
                _num(s.translation_error, 3), _pct(s.inlier_ratio),
                _pct(s.feature_matching_recall), _pct(ms.selected_inlier_ratio),
                '-' if s.num_accepted is None else str(s.num_accepted),
                '-' if s.num_accepted is None else _pct(s.acceptance_precision),
                '-' if s.num_accepted_right is None else
                f'{s.num_accepted_right} ({_pct(s.accepted_recall)})',
                _num(s.median_time_s, 2), _num(ms.p95_time_s, 2), _ratio(ms.time_ratio),
                _num(ms.median_peak_memory_mib, 0), _num(ms.max_peak_memory_mib, 0)])
    return _table(head, rows)


def _pair_table(dataset: DatasetResult, methods: Sequence[str],
                unavailable: Mapping[str, str] | None = None) -> str:
    head = ['pair', 'method', 'RE [deg]', 'TE [m]', 'IR', 'accepted', 'success', 'time [s]',
            'peak MiB']
    rows = []
    skip = set(unavailable or ())
    for index, record in enumerate(dataset.records[CROSS_PCR]):
        for method in methods:
            if method in skip:
                continue
            r = dataset.records[method][index]
            rows.append([record.name, method, _num(r.rotation_error_deg, 2),
                         _num(r.translation_error, 3), _pct(r.inlier_ratio),
                         '-' if r.accepted is None else ('yes' if r.accepted else
                                                         f'no ({r.reason.split(":")[0]})'),
                         'yes' if r.success else 'no', _num(r.time_s, 2),
                         _num(getattr(r, 'peak_memory_mib', math.nan), 0)])
    return _table(head, rows)


# -- internals --------------------------------------------------------------------------------
def choose(kind: str, names: Iterable[str], known: Sequence[str]) -> tuple[str, ...]:
    """``known`` names that are in ``names``, in ``known``'s order.

    :raises InputError: naming the first unknown name.
    """
    chosen = set(names)
    unknown = sorted(chosen - set(known))
    if unknown:
        raise InputError(f'unknown {kind} {unknown[0]!r}; one of {", ".join(known)}')
    return tuple(n for n in known if n in chosen)


def _manifest_pairs(data: Path, names: Sequence[str] | None) -> list[tuple[Pair, Profile]]:
    pairs = load_manifest(data / 'manifest.json')
    if names is not None:
        known = [p.name for p in pairs]
        unknown = [n for n in names if n not in known]
        if unknown:
            raise InputError(f'unknown pair {unknown[0]!r}; the manifest has {", ".join(known)}')
        pairs = [p for p in pairs if p.name in names]
    return [(p, PROFILES[FOLDER_PROFILES.get(_top_folder(p, data), 'indoor')]) for p in pairs]


def _top_folder(pair: Pair, data: Path | None) -> str:
    try:
        return pair.source.resolve().relative_to(data.resolve()).parts[0]
    except (ValueError, AttributeError, IndexError):
        return ''


def config_diff(config: RegistrarConfig) -> dict[str, Any]:
    """The dotted settings of ``config`` that differ from the defaults (for the reports)."""
    defaults = RegistrarConfig().flat()
    return {k: v for k, v in config.flat().items() if defaults.get(k) != v}


def _criterion_dict() -> dict[str, Any]:
    return {'kind': metrics.CROSS_SOURCE,
            'max_rotation_error_deg': metrics.MAX_ROTATION_ERROR_DEG,
            'max_translation_error': metrics.MAX_TRANSLATION_ERROR,
            'inlier_threshold': metrics.INLIER_THRESHOLD, 'fmr_threshold': metrics.FMR_THRESHOLD,
            'time_percentile': TIME_PERCENTILE}


def _subset_size(methods: Mapping[str, MethodSummary]) -> int:
    return next(iter(methods.values())).summary.num_pairs if methods else 0


def _display_path(path: Path) -> str:
    """The path relative to the working directory where possible (reports hold no machine
    paths)."""
    try:
        return os.path.relpath(path)
    except ValueError:
        return str(path)


def _finite(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '|'.join(' --- ' for _ in head) + '|']
    lines += ['| ' + ' | '.join(cell.replace('|', '/') for cell in row) + ' |' for row in rows]
    return '\n'.join(lines)


def paired_reference(method: str, methods: Sequence[str]) -> str:
    """The method a row's paired count compares with: ``cross_pcr_guess`` for the other local
    methods when it ran (the same inputs: the clouds and the guess), else ``cross_pcr``."""
    if method in LOCAL_METHODS and method != CROSS_PCR_GUESS and CROSS_PCR_GUESS in methods:
        return CROSS_PCR_GUESS
    return CROSS_PCR


def paired_counts(records: Sequence[Any], reference: Sequence[Any],
                  names: set[str] | None = None) -> tuple[int, int]:
    """On the pairs both have a record of (``names`` only, when given): how many ``records``
    registers and ``reference`` does not, and how many the other way round. A paired count on
    the same pairs tells two methods apart where their recalls' intervals overlap."""
    theirs = {r.name: bool(r.success) for r in reference
              if names is None or r.name in names}
    won = lost = 0
    for record in records:
        if record.name in theirs:
            won += bool(record.success) and not theirs[record.name]
            lost += theirs[record.name] and not bool(record.success)
    return won, lost


def _interval(summary: metrics.BenchmarkSummary) -> str:
    if not summary.num_pairs:
        return '-'
    low, high = metrics.wilson_interval(summary.num_successes, summary.num_pairs)
    return f'{100 * low:.0f}-{100 * high:.0f} %'


def _rr(summary: metrics.BenchmarkSummary) -> str:
    if not summary.num_pairs:
        return '-'
    return (f'{100 * summary.registration_recall:.1f} % '
            f'({summary.num_successes}/{summary.num_pairs})')


def _pct(value: float) -> str:
    return '-' if value is None or not math.isfinite(value) else f'{100 * value:.1f} %'


def _num(value: float, digits: int) -> str:
    return '-' if value is None or not math.isfinite(value) else f'{value:.{digits}f}'


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return '-'
    minutes, rest = divmod(seconds, 60.0)
    return f'{int(minutes)} min {rest:.0f} s' if minutes else f'{rest:.1f} s'


def _seed_text(seeds: Sequence[int]) -> str:
    if not seeds:
        return 'none'
    if len(seeds) == 1:
        return str(seeds[0])
    if list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
        return f'{seeds[0]}-{seeds[-1]}'
    return ', '.join(str(s) for s in seeds)


def _overrides_text(overrides: Mapping[str, Any]) -> str:
    return ', '.join(f'`{k}={v}`' for k, v in overrides.items()) or 'none (defaults)'


def target_down_vector(config: RegistrarConfig) -> np.ndarray:
    """(3,) unit vector of ``config.gravity.target_down`` (e.g. ``-z`` -> (0, 0, -1))."""
    axis = config.gravity.target_down
    down = np.zeros(3)
    down['xyz'.index(axis[1])] = 1.0 if axis[0] == '+' else -1.0
    return down


def _check_perturbation(perturbation: Sequence[float]) -> tuple[float, float]:
    values = tuple(float(v) for v in perturbation)
    if (len(values) != 2 or not 0.0 <= values[0] <= 180.0 or not 0.0 <= values[1] < math.inf):
        raise InputError('the perturbation must be (rotation in [0, 180] deg, translation >= 0 '
                         f'm), got {list(perturbation)}')
    return values


def _perturbation_of(settings: Mapping[str, Any]) -> tuple[float, float]:
    value = settings.get('perturbation') or {}
    return (float(value.get('rotation_deg', DEFAULT_PERTURBATION[0])),
            float(value.get('translation', DEFAULT_PERTURBATION[1])))


def _unavailable(methods: Sequence[str], base: Any = None, *,
                 found: dict[str, str] | None = None) -> dict[str, str]:
    """Methods whose package cannot be imported, or (learned) whose checkpoint does not load
    with the run's config ``base`` (a ``RegistrarConfig``; None: the defaults), with the
    reason. ``found``, where given, gets ``learned_device``: the device the learned registrar
    built here resolved to (none when it does not run)."""
    from . import baselines

    out = {}
    learned_why: str | None = None
    if any(m in LEARNED_METHODS for m in methods):
        from ..core import Registrar, RegistrarConfig

        config = base or RegistrarConfig()
        # A checkpoint the config names needs none shipped; the load below checks it.
        learned_why = None if config.features.checkpoint else learned_availability()
        if learned_why is None:
            # The checkpoint the run would use, loaded once: one that does not load makes the
            # method unavailable, not a row of failures that looks like a run.
            try:
                learned = Registrar(config.replace(**LEARNED_OVERRIDES))
            except Exception as exc:
                learned_why = f'the checkpoint does not load: {type(exc).__name__}: {exc}'
            else:
                if found is not None:
                    # Where it runs, for the report (features.device auto takes a GPU that
                    # works).
                    found['learned_device'] = str(getattr(learned._extractor, 'device', 'cpu'))
    for method in methods:
        if method in LEARNED_METHODS and learned_why is not None:
            out[method] = learned_why
        baseline = BASELINE_OF.get(method, method)
        if baseline in baselines.REQUIREMENTS:
            why = baselines.availability(baseline)
            if why is not None:
                out[method] = why
    return out


def learned_availability() -> str | None:
    """``None`` when the learned backend can run with its default checkpoint, else why not."""
    try:
        import torch  # noqa: F401

        from ..model.extractor import DEFAULT_CHECKPOINT
    except ImportError as exc:
        return f'not installed ({exc})'
    if not DEFAULT_CHECKPOINT.is_file():
        return 'no checkpoint shipped (train one: cross-pcr train, see docs/training.md)'
    return None


def _name_seed(name: str) -> int:
    return zlib.crc32(name.encode('utf-8'))


def _unit(vector: np.ndarray) -> np.ndarray:
    return vector / np.linalg.norm(vector)


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``R`` (SVD projection)."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    return U @ D @ Vt


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rotation by ``angle`` [rad] about the unit ``axis``."""
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def _score(pair: BenchPair, method: str, T_est: np.ndarray, ir: float, count: int,
           accepted: bool | None, reason: str, time_s: float, memory_mib: float,
           selected_ir: float) -> BenchRecord:
    T_est = np.array(T_est, dtype=np.float64)
    re, te = metrics.transform_errors(T_est, pair.T_target_source)
    rmse = metrics.alignment_rmse(pair.source, T_est, pair.T_target_source)
    success = metrics.is_success(re, te, criterion=metrics.CROSS_SOURCE)
    return BenchRecord(pair.name, method, T_est, re, te, rmse, float(ir), int(count), accepted,
                       reason, success, float(time_s), float(memory_mib), float(selected_ir))


def _failure(pair: BenchPair, method: str, reason: str, time_s: float, accepted: bool | None,
             memory_mib: float = math.nan) -> BenchRecord:
    from . import baselines

    ir = math.nan if method in baselines.LOCAL_BASELINES else 0.0
    # Methods whose answer rests on selected correspondences select none when they fail: 0,
    # as their IR is, so that both columns average over the same pairs.
    selected = 0.0 if method in REGISTRAR_METHODS + SELECTING_BASELINES else math.nan
    return BenchRecord(pair.name, method, None, math.nan, math.nan, math.nan, ir, 0, accepted,
                       reason, False, float(time_s), float(memory_mib), selected)


def _finite_values(values: Iterable[float]) -> np.ndarray:
    array = np.array([math.nan if v is None else v for v in values], dtype=float)
    return array[np.isfinite(array)]


def _time_ratio(records: Sequence[Any], reference: Sequence[Any] | None) -> float:
    """Median time of ``records`` over the median time of ``reference`` on the pairs where both
    have a time."""
    if not reference:
        return math.nan
    ref = {r.name: r.time_s for r in reference}
    both = [(r.time_s, ref[r.name]) for r in records
            if r.name in ref and math.isfinite(r.time_s) and math.isfinite(ref[r.name])]
    if not both:
        return math.nan
    mine, theirs = np.median(np.array(both), axis=0)
    return float(mine / theirs) if theirs > 0 else math.nan


def _memory_gib() -> float | None:
    try:
        with open('/proc/meminfo') as info:
            for line in info:
                if line.startswith('MemTotal:'):
                    return round(int(line.split()[1]) / (1 << 20), 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


try:
    _PAGE_SIZE = os.sysconf('SC_PAGE_SIZE')
except (AttributeError, ValueError, OSError):  # not on a POSIX system
    _PAGE_SIZE = 4096
_LIBC: list[Any] = []


def _trim_heap() -> None:
    """Return freed heap memory to the system (glibc only; a no-op elsewhere)."""
    if not _LIBC:
        try:
            _LIBC.append(ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6').malloc_trim)
        except (OSError, AttributeError):
            _LIBC.append(None)
    if _LIBC[0] is not None:
        _LIBC[0](0)


def _reset_high_water_mark() -> bool:
    """Reset the kernel's peak-RSS mark of this process (Linux >= 4.0); whether it worked."""
    try:
        with open('/proc/self/clear_refs', 'w') as refs:
            refs.write('5')
    except OSError:
        return False
    return _high_water_mark() is not None


def _high_water_mark() -> int | None:
    """``VmHWM`` of this process [bytes], ``None`` where unknown."""
    try:
        with open('/proc/self/status') as status:
            for line in status:
                if line.startswith('VmHWM:'):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _package_text(method: str, env: Mapping[str, Any], unavailable: Mapping[str, str]) -> str:
    if method in unavailable:
        return unavailable[method]
    versions = env.get('versions', {})
    package = {'small_gicp': 'small_gicp', 'filterreg': 'probreg'}.get(method)
    if package is None:
        package = 'cross_pcr_ros' if method in REGISTRAR_METHODS else 'open3d'
    return f'{package} {versions.get(package, "?")}'


def _status_cell(summary: MethodSummary) -> str:
    """``not installed`` (or the reason) for a method that did not run, else ``''``."""
    if summary.ran:
        return ''
    return 'not installed' if summary.status.startswith('not installed') else summary.status


def _ratio(value: float) -> str:
    return '-' if value is None or not math.isfinite(value) else f'{value:.2f}x'
