"""cross-pcr motion-bench: the node's prior rule on a simulated sweep, end to end."""

import numpy as np
import pytest

from cross_pcr_ros.evaluation.motion import (format_markdown, MODELS, run_motion_bench,
                                             Scenario)


@pytest.fixture(scope='module')
def report():
    # A still camera and a panning one, 4 frames each of one tuning room at 3 Hz.
    return run_motion_bench([1], [Scenario(0.0, 0.0, 4.0), Scenario(20.0, 0.2, 2.0)],
                            frames=4, log=lambda *_: None)


def test_both_models_track_a_still_camera_and_only_one_predicts(report):
    still = report['scenarios'][0]['totals']
    for model in MODELS:
        assert still[model]['frames'] == 4 and still[model]['empty'] == 0
        assert still[model]['right'] == still[model]['accepted'] == 4, still[model]
        assert still[model]['wrong_accepted'] == 0
    # From the third frame on the last two accepted poses give the prior.
    assert still['none']['predicted'] == 0 and still['constant_velocity']['predicted'] == 2


def test_a_panning_camera_is_tracked_and_reported(report):
    sweep = report['scenarios'][1]
    # 4 frames at 3 Hz sample 0, 17.3, 17.3 and 0 deg: 17.3 deg apart at most, where the
    # sine's steepest chord would say 20 (the frames never straddle it).
    assert sweep['max_step_deg'] == pytest.approx(17.3)
    for model in MODELS:
        totals = sweep['totals'][model]
        # Accepted and right, not only right (a rejected frame counts as right when its
        # answer is), and no wrong answer accepted.
        assert totals['accepted'] >= 3 and totals['wrong_accepted'] == 0
        assert totals['right'] >= 3 and totals['accepted'] <= totals['frames']
        assert len(sweep['rows'][0][model]['times_s']) == 4
    text = format_markdown(report, 'cross-pcr motion-bench --seeds 1')
    assert '| ros.motion_model | frames | right | accepted |' in text
    assert text.count('| `constant_velocity` |') == 2 and 'pan +-20 deg' in text


def test_cli_writes_the_report_and_refuses_bad_arguments(tmp_path):
    import json

    from cross_pcr_ros import cli

    assert cli.main(['motion-bench', '--output-dir', str(tmp_path), '--seeds', '1',
                     '--frames', '2']) == 0
    document = json.loads((tmp_path / 'motion.json').read_text())
    assert document['settings']['seeds'] == [1] and len(document['scenarios']) == 2
    assert document['scenarios'][0]['totals']['none']['frames'] == 2
    text = (tmp_path / 'motion.md').read_text()
    # The command as it was run, every option (the frames too), and the seeds' split.
    command = f'cross-pcr motion-bench --output-dir {tmp_path} --seeds 1 --frames 2'
    assert f'`{command}`' in text and document['settings']['command'] == command
    assert 'Seeds 1-1 (tuning seeds)' in text
    assert cli.main(['motion-bench', '--output-dir', str(tmp_path), '--frames', '1']) != 0


def test_an_empty_frame_leaves_the_motion_as_the_node_does():
    """The node refuses a cloud under ros.min_points before registering it: the two accepted
    poses before it still predict the next prior."""
    import numpy as np

    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.evaluation.motion import _sweep, _track

    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'track'}))
    pair, stamps, poses, clouds = _sweep(1, Scenario(0.0, 0.0, 4.0), 5, 3.0, 320, 240)
    clouds[2] = np.zeros((0, 3), np.float32)
    out = _track(registrar, registrar.prepare(pair.target.astype(np.float32)), stamps, poses,
                 clouds, 'constant_velocity')
    assert out['empty'] == 1 and out['accepted'] == 4, out
    assert out['predicted'] == 2     # frames 3 and 4, from frames 0-1 and 1-3


def test_the_prior_is_forgotten_after_the_nodes_rejections_in_a_row():
    """As the node: after ros.reset_prior_after_rejects rejections in a row (its default) the
    frames are registered without a prior; the sweep used to go on from the last accepted
    pose (here the first true pose) for ever."""
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.evaluation.motion import _sweep, _track, RESET_PRIOR_AFTER_REJECTS
    from cross_pcr_ros.ros.params import NodeSettings

    assert RESET_PRIOR_AFTER_REJECTS == NodeSettings().reset_prior_after_rejects
    # Every answer rejected: a fitness no registration reaches.
    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'track',
                                                       'acceptance.min_fitness': 1.0}))
    pair, stamps, poses, clouds = _sweep(1, Scenario(0.0, 0.0, 4.0), 5, 3.0, 160, 120)
    seen = []
    register = registrar.register

    def spy(cloud, target, init_T_target_source=None):
        seen.append(init_T_target_source is not None)
        return register(cloud, target, init_T_target_source=init_T_target_source)

    registrar.register = spy
    out = _track(registrar, registrar.prepare(pair.target.astype(np.float32)), stamps, poses,
                 clouds, 'none')
    assert out['accepted'] == 0 and out['without_prior'] == 2, out
    assert seen == [True, True, True, False, False]
