"""``cross-pcr calibration-bench``: how well ``cross-pcr calibrate`` recovers a rig's extrinsic.

Protocol. Each seed is one room and one camera-LiDAR rig (:func:`draw_rig_extrinsic`: a depth
camera 0.05-0.25 m ahead of a 16-beam LiDAR, yawed up to 30 deg, pitched 0-25 deg down). The rig
is carried to ``places`` free positions and records one camera frame and one LiDAR scan at each
(:func:`make_rig_recordings`; no view is filtered, a rig facing a bare wall included). Every
frame is registered against its scan with the default config, in two ways:

- ``cad``: from a designed extrinsic (CAD) 5 deg and 0.07 m off the truth, in directions drawn
  from the seed, with ``prior.mode=restrict`` and the radii of ``cross-pcr calibrate``
  (0.25 m, 10 deg);
- ``global``: without any guess.

As ``cross-pcr calibrate`` does, the accepted registrations are averaged with
:func:`average_extrinsic` (when there are at least 3), and the extrinsic is then fitted to all
recordings at once with :func:`refine_extrinsic` (gates of 4, 2 and 1 voxels), starting from
the average, or in ``cad`` from the designed extrinsic when fewer were accepted. The report
gives, per seed and mode, the accepted and kept counts, the median error of the accepted single
registrations, the errors of the average and of the joint fit, and whether they lie within
twice the standard error (the average's, from its spread) or the sigmas (the joint fit's, from
its Hessian and from the jackknife over recordings) that each reports. The default seeds,
1000-1009, belong to the test split (the joint fit's gates were chosen on seeds 0-9), but to its
part that earlier benchmark runs of the registrar reported on and some of its decisions then
followed (README, Which seeds).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import logging
import math
from pathlib import Path
import sys
import time
from typing import Any, Sequence

import numpy as np

from ..core import Registrar, RegistrarConfig
from ..core.errors import CrossPCRError, InputError
from ..core.extrinsics import (average_extrinsic, CALIBRATION_RADIUS_DEG, CALIBRATION_RADIUS_M,
                               calibration_config, Calibrator, MIN_SAMPLES, prior_keys_set)
from ..core.geometry import relative_motion
from .bench import config_diff, seed_split_label

LOG = logging.getLogger(__name__)

#: Seeds of the report in docs/, of the test split (1000-1099; the tuning seeds lie below).
SEEDS = tuple(range(1000, 1010))
#: Places per rig.
PLACES = 12
#: How far the CAD guess is from the truth.
CAD_ROTATION_DEG = 5.0
CAD_TRANSLATION_M = 0.07
MODES = ('cad', 'global')


@dataclass
class RigResult:
    """One seed and mode: the single registrations and their average."""

    seed: int
    mode: str
    places: int
    accepted: int
    kept: int
    single_rotation_deg: list[float]      # errors of the accepted registrations
    single_translation_m: list[float]
    rotation_error_deg: float | None      # error of the average (None: fewer than MIN_SAMPLES)
    translation_error_m: float | None
    rotation_standard_error_deg: float | None
    translation_standard_error_m: float | None
    reasons: dict[str, int] = field(default_factory=dict)   # rejections by reason
    failure: str | None = None            # why the calibrator gave no extrinsic, if it raised
    joint_start: str | None = None        # 'average', 'cad' or None (no joint fit)
    joint_rotation_error_deg: float | None = None
    joint_translation_error_m: float | None = None
    joint_rotation_sigma_deg: float | None = None
    joint_translation_sigma_m: float | None = None
    joint_rotation_jackknife_deg: float | None = None
    joint_translation_jackknife_m: float | None = None
    joint_seconds: float = math.nan
    cad_rotation_deg: float | None = None
    cad_translation_m: float | None = None
    seconds_per_registration: float = math.nan

    @property
    def within_two_standard_errors(self) -> bool | None:
        """Both errors of the average within twice the standard errors it reports."""
        return _within_two(self.rotation_error_deg, self.translation_error_m,
                           self.rotation_standard_error_deg, self.translation_standard_error_m)

    @property
    def joint_within_two_sigma(self) -> bool | None:
        """Both errors of the joint fit within twice the sigmas of its Hessian."""
        return _within_two(self.joint_rotation_error_deg, self.joint_translation_error_m,
                           self.joint_rotation_sigma_deg, self.joint_translation_sigma_m)

    @property
    def joint_within_two_jackknife(self) -> bool | None:
        """Both errors of the joint fit within twice its jackknife sigmas."""
        return _within_two(self.joint_rotation_error_deg, self.joint_translation_error_m,
                           self.joint_rotation_jackknife_deg,
                           self.joint_translation_jackknife_m)


def _within_two(rotation_error: float | None, translation_error: float | None,
                rotation_sigma: float | None, translation_sigma: float | None) -> bool | None:
    """Both errors within twice their sigmas; None when an error or a sigma is missing.

    The errors are 3-D (an angle, a distance) and a joint fit's sigmas those of its worst axis:
    a right-sized covariance passes each in 74 % (errors alike on every axis: chi with 3
    degrees of freedom under 2) to 95 % (one axis dominant) of rigs, both at once in 55-91 %.
    An average's standard errors are 3-D figures: right ones pass both in 91 % (one axis
    dominant) to 98 % (errors alike on every axis) of rigs."""
    if None in (rotation_error, translation_error, rotation_sigma, translation_sigma):
        return None
    return rotation_error <= 2 * rotation_sigma and translation_error <= 2 * translation_sigma


@dataclass
class CalibrationReport:
    results: list[RigResult] = field(default_factory=list)
    environment: dict[str, Any] = field(default_factory=dict)


def cad_guess(T: np.ndarray, seed: int) -> np.ndarray:
    """The truth turned by :data:`CAD_ROTATION_DEG` and moved by :data:`CAD_TRANSLATION_M`.

    The rotation axis and the direction of the shift are drawn from ``seed``.
    """
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng([int(seed), 7])
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis)
                                       * math.radians(CAD_ROTATION_DEG)).as_matrix() @ out[:3, :3]
    out[:3, 3] += CAD_TRANSLATION_M * shift / np.linalg.norm(shift)
    return out



def _prepared_recording(registrar: Registrar, rec: Any, seed: int) -> tuple | None:
    """A recording's frame and scan as the node and `cross-pcr calibrate` prepare them (as
    register does), or None (logged) when either cannot be prepared: that place then counts
    as not registered, as it does there."""
    try:
        return (registrar.prepare(rec.source, viewpoint=np.zeros(3), apply_range_gate=True,
                                  name='source', up=None),
                registrar.prepare(rec.target))
    except CrossPCRError as exc:
        LOG.warning('seed %d: a recording not prepared: %s', seed, exc)
        return None

def run_calibration_bench(seeds: Sequence[int] = SEEDS, places: int = PLACES,
                          modes: Sequence[str] = MODES, *, config: RegistrarConfig | None = None,
                          keep_prior: Sequence[str] | None = None, progress=None,
                          command: Sequence[str] | None = None) -> CalibrationReport:
    """Simulate every rig, calibrate it in every mode and collect the errors.

    :param config: registrar config of both modes (``cad`` adds its prior); None = defaults.
    :param keep_prior: the ``prior.*`` keys of ``config`` that ``cad`` keeps instead of the
        calibration's prior, as ``cross-pcr calibrate`` keeps those given with ``--set`` or
        chosen by ``--config`` (None: those that differ from the library's defaults).
    :param command: the command line recorded in the report (None: the default one).
    """
    from ..data.synthetic import make_rig_recordings

    report = CalibrationReport()
    base = RegistrarConfig() if config is None else config
    # A prior the user chose stays, as `cross-pcr calibrate` keeps it, and bounds the joint
    # fit's move from its start as there.
    keep = prior_keys_set(base, RegistrarConfig()) if keep_prior is None else list(keep_prior)
    cad = calibration_config(base, keep=keep)
    trust = {'cad': {'max_shift_m': cad.prior.translation_radius,
                     'max_turn_deg': cad.prior.rotation_radius}, 'global': {}}
    registrars = {'cad': Registrar(cad), 'global': Registrar(base)}
    for seed in seeds:
        recordings = make_rig_recordings(int(seed), places)
        truth = recordings[0].T_target_source
        guess = cad_guess(truth, int(seed))
        t0 = time.perf_counter()
        # The frames as the node and `cross-pcr calibrate` prepare them (as register does).
        prepared = [_prepared_recording(registrars['global'], rec, seed) for rec in recordings]
        prepare_seconds = time.perf_counter() - t0
        for mode in modes:
            registrar = registrars[mode]
            init = guess if mode == 'cad' else None
            calibrator = Calibrator(base.pyramid.voxel_size, jackknife=True, **trust[mode])
            seconds, reasons = prepare_seconds, {}
            for pair in prepared:
                if pair is None:   # a recording that could not be prepared (logged)
                    reasons['not prepared'] = reasons.get('not prepared', 0) + 1
                    continue
                t0 = time.perf_counter()
                try:
                    result = registrar.register(*pair, init_T_target_source=init)
                except CrossPCRError as exc:
                    # As `cross-pcr calibrate` and the node take it: this place left out (not
                    # in the joint fit either), the others still count.
                    seconds += time.perf_counter() - t0
                    LOG.warning('seed %d, %s: a recording not registered: %s', seed, mode, exc)
                    reasons['error'] = reasons.get('error', 0) + 1
                    continue
                seconds += time.perf_counter() - t0
                calibrator.add(*pair, result.T_target_source if result.accepted else None)
                if not result.accepted:
                    kind = str(result.reason).split(':')[0]
                    reasons[kind] = reasons.get(kind, 0) + 1
            accepted = calibrator.accepted_transforms()
            single_rot, single_trans = ((relative_motion(np.stack(accepted), truth))
                                        if accepted else (np.zeros(0), np.zeros(0)))
            row = RigResult(seed=int(seed), mode=mode, places=places, accepted=len(accepted),
                            kept=0, single_rotation_deg=[float(v) for v in single_rot],
                            single_translation_m=[float(v) for v in single_trans],
                            rotation_error_deg=None, translation_error_m=None,
                            rotation_standard_error_deg=None, translation_standard_error_m=None,
                            seconds_per_registration=seconds / len(recordings),
                            reasons=reasons)
            if mode == 'cad':
                rot, trans = relative_motion(guess, truth)
                row.cad_rotation_deg, row.cad_translation_m = float(rot), float(trans)
            t0 = time.perf_counter()
            try:
                calibration = calibrator.estimate(init)
            except InputError as exc:   # the joint fit failed: not calibrated
                calibration, row.failure = None, str(exc)
            seconds_estimate = time.perf_counter() - t0
            estimate = None if calibration is None else calibration.average
            if calibration is None and len(accepted) >= calibrator.min_samples:
                # The average stands on its own where the joint fit after it failed.
                try:
                    estimate = average_extrinsic(accepted)
                except InputError:
                    estimate = None
            if estimate is not None:
                rot, trans = relative_motion(estimate.T_parent_child, truth)
                row.kept = estimate.num_used
                row.rotation_error_deg, row.translation_error_m = float(rot), float(trans)
                row.rotation_standard_error_deg = estimate.rotation_standard_error_deg
                row.translation_standard_error_m = estimate.translation_standard_error_m
            if calibration is not None and calibration.joint is not None:
                joint = calibration.joint
                row.joint_start = 'cad' if calibration.start == 'guess' else calibration.start
                row.joint_seconds = seconds_estimate
                rot, trans = relative_motion(joint.T_parent_child, truth)
                row.joint_rotation_error_deg, row.joint_translation_error_m = (float(rot),
                                                                               float(trans))
                row.joint_rotation_sigma_deg = joint.rotation_sigma_deg
                row.joint_translation_sigma_m = joint.translation_sigma_m
                row.joint_rotation_jackknife_deg = joint.rotation_jackknife_deg
                row.joint_translation_jackknife_m = joint.translation_jackknife_m
            report.results.append(row)
            if progress is not None:
                progress(row)
    report.environment = _environment(seeds, places, modes, command)
    report.environment['config_overrides'] = config_diff(base)
    return report


def _environment(seeds, places, modes, command=None) -> dict[str, Any]:
    from .bench import environment

    env = environment(list(command) if command is not None
                      else ['cross-pcr', 'calibration-bench', '--output-dir', 'docs'])
    env.update({
        'seeds': [int(s) for s in seeds], 'places': int(places), 'modes': list(modes),
        'cad_offset': {'rotation_deg': CAD_ROTATION_DEG, 'translation_m': CAD_TRANSLATION_M},
        'radius': {'translation_m': CALIBRATION_RADIUS_M, 'rotation_deg': CALIBRATION_RADIUS_DEG},
        'min_samples': MIN_SAMPLES,
    })
    return env


def _seconds(value: float | None) -> str:
    return '-' if value is None else f'{value:.2f} s'


def _failure_label(failure: str) -> str:
    """A joint fit's failure in a few words for the table."""
    if 'moved its start' in failure:
        return 'not trusted (moved too far)'
    if 'do not constrain' in failure:
        return 'refused (surfaces face too few ways)'
    if 'no correspondences' in failure:
        return 'failed (no correspondences)'
    if 'disagree' in failure:
        return 'not started (two registrations disagree)'
    return 'failed'


def _error(rotation_deg: float | None, translation_m: float | None) -> str:
    if rotation_deg is None or translation_m is None:
        return '-'
    return f'{rotation_deg:.2f} deg, {1e3 * translation_m:.1f} mm'


def summary(report: CalibrationReport, mode: str) -> dict[str, Any]:
    """Counts and medians over the seeds of one mode."""
    rows = [r for r in report.results if r.mode == mode]
    averaged = [r for r in rows if r.rotation_error_deg is not None]
    fitted = [r for r in rows if r.joint_rotation_error_deg is not None]

    def median(values: list) -> float | None:
        return float(np.median(values)) if values else None

    def largest(values: list) -> float | None:
        return float(max(values)) if values else None

    return {
        'rigs': len(rows), 'averaged': len(averaged), 'fitted': len(fitted),
        'fitted_from_cad': sum(1 for r in fitted if r.joint_start == 'cad'),
        'registrations': sum(r.places for r in rows), 'accepted': sum(r.accepted for r in rows),
        'accepted_wrong': sum(1 for r in rows for a, b in zip(r.single_rotation_deg,
                                                               r.single_translation_m)
                              if a >= 2.0 or b >= 0.05),
        'median_single_rotation_deg': median([v for r in rows for v in r.single_rotation_deg]),
        'median_single_translation_m': median([v for r in rows
                                               for v in r.single_translation_m]),
        'median_rotation_error_deg': median([r.rotation_error_deg for r in averaged]),
        'median_translation_error_m': median([r.translation_error_m for r in averaged]),
        'max_rotation_error_deg': largest([r.rotation_error_deg for r in averaged]),
        'max_translation_error_m': largest([r.translation_error_m for r in averaged]),
        'within_two_standard_errors': sum(1 for r in averaged if r.within_two_standard_errors),
        'joint_median_rotation_error_deg': median([r.joint_rotation_error_deg for r in fitted]),
        'joint_median_translation_error_m': median([r.joint_translation_error_m
                                                    for r in fitted]),
        'joint_max_rotation_error_deg': largest([r.joint_rotation_error_deg for r in fitted]),
        'joint_max_translation_error_m': largest([r.joint_translation_error_m for r in fitted]),
        'joint_within_two_sigma': sum(1 for r in fitted if r.joint_within_two_sigma),
        'joint_within_two_jackknife': sum(1 for r in fitted if r.joint_within_two_jackknife),
        'median_seconds_per_recording': median([r.seconds_per_registration for r in rows]),
        'median_joint_seconds': median([r.joint_seconds for r in fitted]),
        'rejected_by_reason': dict(sorted(_count_reasons(rows).items(), key=lambda kv: -kv[1])),
    }


def _count_reasons(rows: list[RigResult]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for row in rows:
        for kind, n in row.reasons.items():
            counts[kind] = counts.get(kind, 0) + n
    return counts


def format_markdown(report: CalibrationReport) -> str:
    env = report.environment
    overrides = env.get('config_overrides') or {}
    lines = [
        '# Extrinsic calibration of a camera-LiDAR rig', '',
        'Generated by `cross-pcr calibration-bench` (`cross_pcr_ros/evaluation/calibration.py`, '
        'whose module doc gives the protocol); do not edit by hand. Regenerate with `make bench` '
        'or:', '', f'    {env.get("command")}', '',
        f'- date {env.get("date")}, revision `{env.get("source_revision")}`; CPU '
        f'{env.get("hardware", {}).get("cpu")}, {env.get("hardware", {}).get("cores")} cores, '
        f'python {env.get("versions", {}).get("python")}',
        f'- rigs: synthetic seeds {env["seeds"][0]}-{env["seeds"][-1]} '
        f'({seed_split_label(env["seeds"])}), '
        f'{env["places"]} places each, 16-beam LiDAR scan + 640 x 480 depth frame per place, '
        'no view filtered; registrar config: '
        + (', '.join(f'`{k}={v}`' for k, v in overrides.items()) or 'the defaults'),
        f'- `cad`: every registration from a designed extrinsic '
        f'{env["cad_offset"]["rotation_deg"]:g} deg and {env["cad_offset"]["translation_m"]:g} m '
        f'off, restricted to {env["radius"]["translation_m"]:g} m and '
        f'{env["radius"]["rotation_deg"]:g} deg around it (the defaults of `cross-pcr calibrate '
        '--init`); `global`: no guess',
        f'- average: of the accepted registrations of a rig, when there are at least '
        f'{env["min_samples"]}; joint fit: the extrinsic fitted to all {env["places"]} '
        'recordings at once, from the average (or, in `cad` with fewer accepted, from the '
        'designed extrinsic); errors: the angle and the distance to the truth', '',
        '## Summary', '',
        '| mode | accepted registrations | accepted but wrong (>= 2 deg or >= 5 cm) | median '
        'error of one accepted | rigs averaged | average: median error | average: largest '
        'error | average within 2 standard errors | rigs fitted jointly | joint: median error '
        '| joint: largest error | joint within 2 sigma (Hessian) | joint within 2 sigma '
        '(jackknife) | time per recording | time of the joint fit and its jackknife |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|',
    ]
    for mode in env['modes']:
        s = summary(report, mode)
        from_cad = f' ({s["fitted_from_cad"]} from the CAD guess)' if s['fitted_from_cad'] else ''
        lines.append(
            f'| {mode} | {s["accepted"]} / {s["registrations"]} | {s["accepted_wrong"]} | '
            f'{_error(s["median_single_rotation_deg"], s["median_single_translation_m"])} | '
            f'{s["averaged"]} / {s["rigs"]} | '
            f'{_error(s["median_rotation_error_deg"], s["median_translation_error_m"])} | '
            f'{_error(s["max_rotation_error_deg"], s["max_translation_error_m"])} | '
            f'{s["within_two_standard_errors"]} / {s["averaged"]} | '
            f'{s["fitted"]} / {s["rigs"]}{from_cad} | '
            f'{_error(s["joint_median_rotation_error_deg"], s["joint_median_translation_error_m"])}'  # noqa: E501
            f' | {_error(s["joint_max_rotation_error_deg"], s["joint_max_translation_error_m"])} '
            f'| {s["joint_within_two_sigma"]} / {s["fitted"]} | '
            f'{s["joint_within_two_jackknife"]} / {s["fitted"]} | '
            f'{_seconds(s["median_seconds_per_recording"])} | '
            f'{_seconds(s["median_joint_seconds"])} |')
    lines += ['', "Rejected registrations by reason (the registrar's own check, "
              '`RegistrationResult.reason`):', '']
    for mode in env['modes']:
        counts = summary(report, mode)['rejected_by_reason']
        lines.append(f'- {mode}: ' + (', '.join(f'{k} {n}' for k, n in counts.items())
                                      or 'none'))
    lines += ['', '## Per rig', '',
              '| seed | mode | accepted | kept | median error of one accepted | average: error '
              '| its standard error | joint fit: start | joint fit: error | its sigma (Hessian) '
              '| its sigma (jackknife) | CAD guess error |',
              '|---|---|---|---|---|---|---|---|---|---|---|---|']
    for r in report.results:
        single = (_error(float(np.median(r.single_rotation_deg)),
                         float(np.median(r.single_translation_m)))
                  if r.single_rotation_deg else '-')
        avg = (_error(r.rotation_error_deg, r.translation_error_m)
               if r.rotation_error_deg is not None else 'not averaged')
        se = _error(r.rotation_standard_error_deg, r.translation_standard_error_m)
        joint = (_error(r.joint_rotation_error_deg, r.joint_translation_error_m)
                 if r.joint_rotation_error_deg is not None else
                 _failure_label(r.failure) if r.failure else 'not fitted')
        sigma = _error(r.joint_rotation_sigma_deg, r.joint_translation_sigma_m)
        jack = _error(r.joint_rotation_jackknife_deg, r.joint_translation_jackknife_m)
        cad = (f'{r.cad_rotation_deg:.1f} deg, {1e3 * r.cad_translation_m:.0f} mm'
               if r.cad_rotation_deg is not None else '-')
        lines.append(f'| {r.seed} | {r.mode} | {r.accepted} / {r.places} | {r.kept} | {single} '
                     f'| {avg} | {se} | {r.joint_start or "-"} | {joint} | {sigma} | {jack} '
                     f'| {cad} |')
    return '\n'.join(lines) + '\n'


def write_report(report: CalibrationReport, output_dir: str | Path) -> list[Path]:
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / 'calibration.md', out / 'calibration.json'
    md.write_text(format_markdown(report))
    document = {'environment': report.environment,
                'summary': {m: summary(report, m) for m in report.environment['modes']},
                'results': [dict(vars(r), within_two_standard_errors=r.within_two_standard_errors,
                                 joint_within_two_sigma=r.joint_within_two_sigma,
                                 joint_within_two_jackknife=r.joint_within_two_jackknife)
                            for r in report.results]}
    js.write_text(json.dumps(document, indent=2) + '\n')
    return [md, js]


def run_from_args(args) -> int:
    """Entry of ``cross-pcr calibration-bench``."""
    def progress(row: RigResult) -> None:
        avg = ('not averaged' if row.rotation_error_deg is None else
               f'average {_error(row.rotation_error_deg, row.translation_error_m)}')
        joint = ('not fitted' if row.joint_rotation_error_deg is None else
                 f'joint {_error(row.joint_rotation_error_deg, row.joint_translation_error_m)}')
        print(f'[calibration-bench] seed {row.seed} {row.mode}: {row.accepted}/{row.places} '
              f'accepted, {avg}, {joint}', file=sys.stderr, flush=True)

    argv = getattr(args, 'argv', None)
    report = run_calibration_bench(args.seeds, args.places, args.modes, config=args.config,
                                   keep_prior=getattr(args, 'keep_prior', None),
                                   progress=progress,
                                   command=None if argv is None else ['cross-pcr', *argv])
    for path in write_report(report, args.output_dir):
        print(f'wrote {path}')
    return 0
