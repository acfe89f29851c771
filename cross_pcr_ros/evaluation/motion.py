"""``cross-pcr motion-bench``: the node's priors on a simulated camera sweep.

What ``ros.motion_model`` changes, measured with the library alone and the node's rule for the
prior: a camera at the well-posed view of a tuning seed's room pans about the vertical by
``pan_deg * sin(phi)`` and sways along its own x by ``sway_m * sin(phi)``, ``phi = 2 pi t /
period_s``; a 640 x 480 depth frame is simulated every ``1 / rate_hz`` s (the rate a node
registers at, not the camera's) and registered with ``prior.mode: track`` against the room's
16-beam map. The first frame's prior is its true pose; then, as in the node, an accepted answer
becomes the prior and a rejected one leaves it, until :data:`RESET_PRIOR_AFTER_REJECTS`
rejections in a row forget it (the node's ``ros.reset_prior_after_rejects`` default): the next
frames are registered without a prior, globally, until one is accepted. A registration that
raises counts as neither (the node skips such a frame). ``none`` takes the last accepted pose;
``constant_velocity`` continues the motion of the last two accepted frames to the new frame's
stamp (:func:`cross_pcr_ros.core.geometry.constant_velocity_prior`), and after a rejection
starts again from the last accepted pose. Both models run on the same frames, in an order that
alternates from seed to seed. Success: RE < 15 deg and TE < 0.3 m.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import json
import math
from pathlib import Path
import shlex
import time
from typing import Any, Sequence

import numpy as np

from ..core import CrossPCRError, Registrar, RegistrarConfig
from ..data.io import write_text_whole
from .bench import config_diff, seed_split_label
from ..core.geometry import axis_angle_matrix, constant_velocity_prior, relative_motion

__all__ = ['MODELS', 'SCENARIOS', 'Scenario', 'format_markdown', 'run_motion_bench',
           'run_from_args']

#: Rejections in a row after which the prior is forgotten: the node's default of
#: ``ros.reset_prior_after_rejects``.
RESET_PRIOR_AFTER_REJECTS = 3
#: Motion models of the node (``ros.motion_model``).
MODELS = ('none', 'constant_velocity')
#: The rooms' vertical (the map frame's z), the axis the camera pans about.
_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Scenario:
    """A sweep: pan amplitude [deg], sway amplitude [m], period [s]."""

    pan_deg: float
    sway_m: float
    period_s: float

    @property
    def name(self) -> str:
        return f'pan +-{self.pan_deg:g} deg, sway +-{self.sway_m:g} m, period {self.period_s:g} s'


#: Default sweeps: 20 and 17 deg at most between two of their frames at 3 Hz.
SCENARIOS = (Scenario(40.0, 0.3, 4.0), Scenario(20.0, 0.2, 2.0))


def _sweep(seed: int, scenario: Scenario, frames: int, rate_hz: float, width: int,
           height: int):
    """``(pair, stamps (F,), poses (F, 4, 4), clouds)`` of one seed's sweep."""
    from ..data.synthetic import make_well_posed_pair, simulate_depth_camera

    fx = 525.0 * width / 640.0
    pair = make_well_posed_pair(seed, width=width, height=height, fx=fx)
    base = np.asarray(pair.T_target_source, dtype=np.float64)
    stamps = np.arange(frames) / rate_hz
    poses, clouds = [], []
    for i, t in enumerate(stamps):
        s = math.sin(2.0 * math.pi * t / scenario.period_s)
        T = base.copy()
        T[:3, :3] = axis_angle_matrix(_UP, math.radians(scenario.pan_deg * s)) @ base[:3, :3]
        T[:3, 3] = base[:3, 3] + scenario.sway_m * s * base[:3, 0]
        frame = simulate_depth_camera(pair.room, T, (seed, 500 + i), width=width,
                                      height=height, fx=fx)
        poses.append(T)
        clouds.append(np.asarray(frame.points, dtype=np.float32))
    return pair, stamps, np.stack(poses), clouds


def _track(registrar: Registrar, target, stamps, poses, clouds, model: str) -> dict[str, Any]:
    """One model over one sweep: counts and times, the node's prior rule."""
    radii = registrar.config.prior
    prior, motion, rejects = poses[0].copy(), [], 0
    out = {'frames': len(stamps), 'right': 0, 'accepted': 0, 'wrong_accepted': 0,
           'tracked': 0, 'predicted': 0, 'empty': 0, 'errors': 0, 'without_prior': 0,
           'times_s': []}
    for t, truth, cloud in zip(stamps, poses, clouds):
        if len(cloud) < 100:     # the node refuses such a cloud (ros.min_points), before
            out['empty'] += 1    # registering it: the prior and its motion stay
            continue
        init = prior
        out['without_prior'] += prior is None
        if model == 'constant_velocity' and prior is not None:
            predicted = constant_velocity_prior(
                motion, float(t), max_gap=1.0, max_rotation_deg=radii.rotation_radius,
                max_translation=radii.translation_radius)
            if predicted is not None:
                init = predicted
                out['predicted'] += 1
        tick = time.perf_counter()
        try:
            result = registrar.register(cloud, target, init_T_target_source=init)
        except CrossPCRError as exc:
            # The node skips such a frame and goes on: so does the sweep (the frame counts,
            # neither right nor accepted; as in the node, the prior, its motion and the
            # rejections in a row stay).
            out['times_s'].append(time.perf_counter() - tick)
            out['errors'] += 1
            out.setdefault('error_messages', []).append(f'{float(t):.3f} s: {exc}')
            continue
        out['times_s'].append(time.perf_counter() - tick)
        rot, trans = relative_motion(np.asarray(result.T_target_source), truth)
        right = bool(rot < 15.0 and trans < 0.3)
        out['right'] += right
        out['tracked'] += bool(result.info.get('track'))
        if result.accepted:
            out['accepted'] += 1
            out['wrong_accepted'] += not right
            prior = np.asarray(result.T_target_source, dtype=np.float64)
            motion = (motion + [(float(t), prior)])[-2:]
            rejects = 0
        else:
            motion = []
            rejects += 1
            if rejects >= RESET_PRIOR_AFTER_REJECTS:
                prior = None
    return out


def run_motion_bench(seeds: Sequence[int], scenarios: Sequence[Scenario] = SCENARIOS, *,
                     frames: int = 13, rate_hz: float = 3.0, width: int = 640, height: int = 480,
                     config: RegistrarConfig | None = None, log=print) -> dict[str, Any]:
    """Run both motion models on every seed's sweep of every scenario.

    :returns: the report: ``settings``, and per scenario the per-seed rows and the totals of
        each model (frames, right, accepted, wrong_accepted, tracked, predicted, empty, total
        registration time [s]).
    """
    cfg = (config or RegistrarConfig()).replace(**{'prior.mode': 'track'})
    registrar = Registrar(cfg)
    report: dict[str, Any] = {
        'settings': {'seeds': list(seeds), 'frames': frames, 'rate_hz': rate_hz,
                     'width': width, 'height': height, 'prior.mode': 'track',
                     'motion_max_gap_s': 1.0},
        'scenarios': []}
    for scenario in scenarios:
        rows, totals = [], {m: {} for m in MODELS}
        for k, seed in enumerate(seeds):
            pair, stamps, poses, clouds = _sweep(seed, scenario, frames, rate_hz, width, height)
            target = registrar.prepare(pair.target.astype(np.float32))
            row = {'seed': int(seed), 'view': int(pair.view)}
            for model in (MODELS if k % 2 == 0 else MODELS[::-1]):
                row[model] = _track(registrar, target, stamps, poses, clouds, model)
            rows.append(row)
            log(f'[motion-bench] {scenario.name}, seed {seed}: '
                + ', '.join(f'{m} {row[m]["right"]}/{row[m]["frames"]} right' for m in MODELS))
        for model in MODELS:
            keys = ('frames', 'right', 'accepted', 'wrong_accepted', 'tracked', 'predicted',
                    'empty', 'errors', 'without_prior')
            totals[model] = {key: sum(r[model][key] for r in rows) for key in keys}
            times = [t for r in rows for t in r[model]['times_s']]
            totals[model]['time_s'] = round(float(np.sum(times)), 3)
            totals[model]['median_s'] = round(float(np.median(times)), 3) if times else None
        for r in rows:
            for model in MODELS:
                r[model]['times_s'] = [round(t, 4) for t in r[model]['times_s']]
        report['scenarios'].append({'scenario': scenario.name, 'pan_deg': scenario.pan_deg,
                                    'sway_m': scenario.sway_m, 'period_s': scenario.period_s,
                                    'max_step_deg': round(_max_step_deg(scenario, frames,
                                                                        rate_hz), 1),
                                    'rows': rows, 'totals': totals})
    return report


def _max_step_deg(scenario: Scenario, frames: int, rate_hz: float) -> float:
    """Largest pan between two consecutive frames of the sweep [deg] (the frames sample the
    sine from t = 0, so not always across its steepest chord)."""
    stamps = np.arange(frames) / rate_hz
    pans = scenario.pan_deg * np.sin(2.0 * np.pi * stamps / scenario.period_s)
    return float(np.abs(np.diff(pans)).max(initial=0.0))


def format_markdown(report: dict[str, Any], command: str) -> str:
    """``docs/motion.md``: the module's method, the settings and one table per scenario."""
    s = report['settings']
    lines = ['# Priors of a tracking node: last pose or constant velocity', '',
             f'Measured by `{command}` ({report.get("date", "")}, revision '
             f'`{report.get("revision", "")}`).', '',
             'A camera at the well-posed view of each seed pans about the vertical and sways '
             'along its own x (a sine); a depth frame every 1 / rate s is registered with '
             "`prior.mode: track` against the room's 16-beam map, from the node's prior: the "
             'last accepted pose (`none`) or the motion of the last two accepted frames '
             'continued to the new stamp (`constant_velocity`; after a rejection the last '
             'accepted pose). The first prior is the first true pose; after '
             f'{RESET_PRIOR_AFTER_REJECTS} rejections in a row there is none, as in the node '
             '(`ros.reset_prior_after_rejects`), and frames are registered globally until one '
             'is accepted ("without prior"). Success: RE < 15 deg and TE < 0.3 m, accepted or '
             'not ("right"). The method in full: the doc of '
             '`cross_pcr_ros/evaluation/motion.py`.',
             '',
             f'Seeds {s["seeds"][0]}-{s["seeds"][-1]} ({seed_split_label(s["seeds"])}), '
             f'{s["frames"]} frames each '
             f'at {s["rate_hz"]:g} Hz, {s["width"]} x {s["height"]}; times are registration '
             'times with the map prepared once.', '']
    for sc in report['scenarios']:
        lines += [f'## {sc["scenario"]}', '',
                  f'Up to {sc["max_step_deg"]:g} deg of pan between two frames.', '',
                  '| ros.motion_model | frames | right | accepted | accepted wrong | tracked | '
                  'predicted priors | without prior | total time [s] | median [s] |',
                  '| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |']
        for model in MODELS:
            t = sc['totals'][model]
            frames = t['frames'] - t['empty']
            lines.append(f'| `{model}` | {frames} | {t["right"]} | {t["accepted"]} | '
                         f'{t["wrong_accepted"]} | {t["tracked"]} | {t["predicted"]} | '
                         f'{t.get("without_prior", 0)} | {t["time_s"]:.2f} | {t["median_s"]} |')
        lines.append('')
        for model in MODELS:
            if sc['totals'][model].get('errors'):
                lines += [f'`{model}`: {sc["totals"][model]["errors"]} frames raised an error '
                          '(neither right nor accepted; their messages are in the JSON).', '']
    return '\n'.join(lines)


def run_from_args(args: argparse.Namespace) -> int:
    """``cross-pcr motion-bench``: run, print the tables, write ``motion.md`` and ``.json``."""
    import datetime
    import subprocess

    from .bench import parse_seeds

    report = run_motion_bench(parse_seeds(args.seeds), frames=args.frames,
                              rate_hz=args.rate, config=getattr(args, 'config', None))
    report['date'] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')
    try:
        report['revision'] = subprocess.run(
            ['git', 'rev-parse', '--short=12', 'HEAD'], capture_output=True, text=True,
            cwd=Path(__file__).resolve().parents[2], check=False).stdout.strip()
    except OSError:
        report['revision'] = ''
    argv = getattr(args, 'argv', None)
    command = (shlex.join(['cross-pcr', *argv]) if argv is not None else
               f'cross-pcr motion-bench --seeds {args.seeds} --output-dir {args.output_dir}')
    report['settings']['command'] = command
    if getattr(args, 'config', None) is not None:
        # prior.mode aside, which the sweep sets itself.
        report['settings']['config_overrides'] = {
            k: v for k, v in config_diff(args.config).items() if k != 'prior.mode'}
    text = format_markdown(report, command)
    print(text)
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text_whole(out / 'motion.md', text)
    write_text_whole(out / 'motion.json', json.dumps(report, indent=1) + '\n')
    print(f'wrote {out / "motion.md"} and {out / "motion.json"}')
    return 0
