"""``cross-pcr calibration-bench`` on a small run: what it measures and what it writes."""

from __future__ import annotations

import functools
import json

import numpy as np

from cross_pcr_ros import cli
from cross_pcr_ros.core.geometry import relative_motion
from cross_pcr_ros.evaluation import calibration


def test_cad_guess_is_off_by_the_stated_amounts():
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, -0.1]
    guess = calibration.cad_guess(T, 1000)
    rot, trans = relative_motion(guess, T)
    assert abs(rot - calibration.CAD_ROTATION_DEG) < 1e-9
    assert abs(trans - calibration.CAD_TRANSLATION_M) < 1e-12
    np.testing.assert_array_equal(calibration.cad_guess(T, 1000), guess)


def test_small_run_reports_the_joint_fit_and_the_average_where_there_is_one(tmp_path, capsys):
    """Three places: a joint fit always (from the average or the designed extrinsic); an
    average exactly when at least MIN_SAMPLES (3) registrations were accepted."""
    code = cli.main(['calibration-bench', '--output-dir', str(tmp_path), '--seeds', '3',
                     '--places', '3', '--modes', 'cad'])
    assert code == 0
    document = json.loads((tmp_path / 'calibration.json').read_text())
    (row,) = document['results']
    assert (row['seed'], row['mode'], row['places']) == (3, 'cad', 3)
    assert row['accepted'] == len(row['single_rotation_deg']) <= 3
    # With the designed extrinsic there is always a joint fit: from the average or the guess.
    assert row['joint_start'] in ('average', 'cad')
    assert row['joint_rotation_error_deg'] is not None and row['joint_translation_sigma_m'] > 0
    # The joint fit lands on the rig's extrinsic, well inside the CAD guess's error (measured:
    # 0.09 deg and 2 mm, two of the three places accepted).
    assert row['accepted'] >= 1
    assert row['joint_rotation_error_deg'] < min(0.5, calibration.CAD_ROTATION_DEG / 2)
    assert row['joint_translation_error_m'] < min(0.01, calibration.CAD_TRANSLATION_M / 2)
    assert (row['rotation_error_deg'] is None) == (row['accepted'] < calibration.MIN_SAMPLES)
    assert sum(row['reasons'].values()) == 3 - row['accepted']
    summary = document['summary']['cad']
    assert summary['rigs'] == 1 and summary['fitted'] == 1
    text = (tmp_path / 'calibration.md').read_text()
    assert '# Extrinsic calibration of a camera-LiDAR rig' in text
    assert '| 3 | cad |' in text and 'registrar config: the defaults' in text
    assert 'seed 3 cad:' in capsys.readouterr().err


def test_a_recording_that_raises_counts_as_not_registered(monkeypatch):
    """As `cross-pcr calibrate` takes it: one place lost, the calibration goes on."""
    from cross_pcr_ros.core import Registrar
    from cross_pcr_ros.core.errors import InputError

    register, calls = Registrar.register, []

    def first_fails(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise InputError('a recording the registrar cannot take')
        return register(self, *args, **kwargs)

    monkeypatch.setattr(Registrar, 'register', first_fails)
    report = calibration.run_calibration_bench([3], 3, modes=('cad',))
    (row,) = report.results
    assert row.reasons.get('error') == 1 and row.accepted <= 2
    assert sum(row.reasons.values()) == 3 - row.accepted


def test_bench_seeds_and_voxels_must_not_repeat():
    import pytest

    from cross_pcr_ros.core.errors import InputError
    from cross_pcr_ros.evaluation.bench import parse_seeds, parse_voxels

    with pytest.raises(InputError, match='must not repeat'):
        parse_seeds('1020,1021,1020')
    with pytest.raises(InputError, match='must not repeat'):
        parse_voxels('0.1,0.05,0.1')
    assert parse_seeds('1020:1023') == (1020, 1021, 1022)


def test_seed_sets_are_labelled_by_what_saw_them():
    from cross_pcr_ros.evaluation.bench import DEFAULT_SEEDS, seed_split_label

    # Decisions have followed the default seeds too since they became the default.
    assert seed_split_label(DEFAULT_SEEDS) == 'test seeds that earlier decisions saw'
    assert seed_split_label(range(1040, 1060)) == 'test seeds'
    assert seed_split_label(calibration.SEEDS) == 'test seeds that earlier decisions saw'
    assert seed_split_label(range(0, 60)) == 'tuning seeds'
    assert seed_split_label([1500]) == 'seeds of no split'
    assert seed_split_label([5, 1030]) == 'seeds of several splits'


def test_a_joint_fit_that_fails_keeps_the_average_and_says_why(tmp_path, monkeypatch):
    """The average came out of the same call as the joint fit: when the fit raised, the row
    said 'not averaged' and every failure read 'not trusted (moved too far)'."""
    from cross_pcr_ros.core import extrinsics
    from cross_pcr_ros.core.errors import InputError

    def refused(*args, **kwargs):
        raise InputError('the recordings do not constrain the extrinsic: (a test)')

    monkeypatch.setattr(extrinsics, 'refine_extrinsic', refused)
    # Averaged from two accepted (of four places here), so that the run stays short.
    monkeypatch.setattr(calibration, 'Calibrator',
                        functools.partial(extrinsics.Calibrator, min_samples=2))
    code = cli.main(['calibration-bench', '--output-dir', str(tmp_path), '--seeds', '3',
                     '--places', '4', '--modes', 'cad'])
    assert code == 0
    (row,) = json.loads((tmp_path / 'calibration.json').read_text())['results']
    assert 'do not constrain' in row['failure'] and row['accepted'] == 2
    assert row['rotation_error_deg'] is not None and row['kept'] == 2
    text = (tmp_path / 'calibration.md').read_text()
    assert 'refused (surfaces face too few ways)' in text and 'moved too far' not in text


def test_cad_mode_keeps_a_prior_the_config_sets(monkeypatch):
    """The prior given with --set or --config bounds the registrations and the joint fit, as
    `cross-pcr calibrate --init` keeps it (the bench replaced it by 0.25 m / 10 deg while its
    report listed the override as used)."""
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.core.errors import InputError
    from cross_pcr_ros.core.extrinsics import Calibrator

    priors, limits = [], []

    def register(self, *args, **kwargs):
        priors.append((self.config.prior.mode, self.config.prior.translation_radius,
                       self.config.prior.rotation_radius))
        raise InputError('not run here')

    init = Calibrator.__init__

    def calibrator(self, *args, **kwargs):
        init(self, *args, **kwargs)
        limits.append((self.max_shift_m, self.max_turn_deg))

    monkeypatch.setattr(Registrar, 'register', register)
    monkeypatch.setattr(Calibrator, '__init__', calibrator)
    config = RegistrarConfig().replace(**{'prior.translation_radius': 0.5,
                                          'prior.rotation_radius': 20.0})
    calibration.run_calibration_bench([3], 2, modes=('cad',), config=config)
    assert priors and set(priors) == {('restrict', 0.5, 20.0)}
    assert limits == [(0.5, 20.0)]
    priors.clear()
    limits.clear()
    calibration.run_calibration_bench([3], 2, modes=('cad',))
    assert set(priors) == {('restrict', 0.25, 10.0)} and limits == [(0.25, 10.0)]


def test_the_command_keeps_the_prior_as_calibrate_does(monkeypatch, tmp_path):
    """A --set prior key stays even at its default value, and a ROS 2 parameter file's prior
    is read against the node's defaults: the shipped file's prior.mode track is no choice."""
    from pathlib import Path

    import pytest

    shipped = Path(__file__).resolve().parents[1] / 'config' / 'registrar.yaml'
    kept = []

    class Stop(Exception):
        pass

    def spy(*args, keep_prior=None, **kwargs):
        kept.append(keep_prior)
        raise Stop

    monkeypatch.setattr(calibration, 'run_calibration_bench', spy)
    for extra, expected in ((['--config', str(shipped)], []),
                            (['--set', 'prior.translation_radius=1.0'],
                             ['prior.translation_radius']),
                            (['--set', 'prior.mode=track'], ['prior.mode'])):
        with pytest.raises(Stop):
            cli.main(['calibration-bench', '--output-dir', str(tmp_path), '--seeds', '3',
                      '--places', '1', *extra])
        assert kept.pop() == expected
