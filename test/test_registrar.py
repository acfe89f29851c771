"""End to end on real 3DMatch scans with ground truth (../shared/data) and API behaviour."""

import copy
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from cross_pcr_ros.core import (ConfigError, InputError, PreparedCloud, Registrar, RegistrarConfig,
                                RegistrationResult, register)
from cross_pcr_ros.core.geometry import relative_motion
from cross_pcr_ros.core.result import FrozenDict
from cross_pcr_ros.core.pointcloud import voxel_downsample

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'
needs_data = pytest.mark.skipif(not (DATA / 'manifest.json').exists(),
                                reason='shared data folder not found')


def load_pair(name):
    """A real pair of the manifest (skips the test when the shared data is missing)."""
    if not (DATA / 'manifest.json').exists():
        pytest.skip('shared data folder not found')
    entry = next(e for e in json.loads((DATA / 'manifest.json').read_text())
                 if e['name'] == name)
    src = np.load(DATA / entry['source'])[:, :3].astype(np.float32)
    tgt = np.load(DATA / entry['target'])[:, :3].astype(np.float32)
    return src, tgt, np.array(entry['gt'])


@pytest.fixture(scope='module')
def demo_pair():
    return load_pair('3dmatch-geotransformer-demo')


def success(result, gt, re_max=15.0, te_max=0.3):
    rot, trans = relative_motion(result.T_target_source, gt)
    return float(rot) < re_max and float(trans) < te_max


@needs_data
@pytest.mark.parametrize('target_voxel', [None, 0.05, 0.1])
def test_real_3dmatch_pair_registers_under_density_difference(demo_pair, target_voxel):
    """The paper's 3DMatch-DD protocol: only the target is voxel-downsampled."""
    src, tgt, gt = demo_pair
    if target_voxel:
        tgt = voxel_downsample(tgt, target_voxel)
    result = Registrar().register(src, tgt)
    rot, trans = relative_motion(result.T_target_source, gt)
    assert result.accepted, result.reason
    assert rot < 5.0 and trans < 0.2, (rot, trans)
    # The correspondences the answer agrees with (its inlier_mask) are mostly right under the
    # ground truth too (0.76-0.79 within 0.1 m at the three target voxels; the ground truth
    # itself lies 1.3 deg and 0.09 m from the answer).
    res = np.linalg.norm(result.correspondences_source @ gt[:3, :3].T + gt[:3, 3]
                         - result.correspondences_target, axis=1)
    assert result.inlier_mask.sum() > 300
    assert np.mean(res[result.inlier_mask] < 0.1) > 0.6


@needs_data
def test_staged_and_one_call_give_the_same_transform(demo_pair):
    src, tgt, _ = demo_pair
    registrar = Registrar()
    prepared_map = registrar.prepare(tgt)
    assert isinstance(prepared_map, PreparedCloud)
    staged = registrar.register(src, prepared_map)
    one_call = register(src, tgt)
    np.testing.assert_allclose(staged.T_target_source, one_call.T_target_source, atol=1e-9)
    # Deterministic under the same seed.
    again = registrar.register(src, prepared_map)
    np.testing.assert_array_equal(staged.T_target_source, again.T_target_source)


@needs_data
def test_prepared_cloud_arrays_are_read_only_and_the_input_is_not(demo_pair):
    src, tgt, _ = demo_pair
    registrar = Registrar()
    prepared = registrar.prepare(tgt)
    arrays = [*prepared.levels, prepared.normals, prepared.variation, prepared.lines,
              prepared.planar, prepared.origin, prepared.features.dense,
              prepared.features.sparse, prepared.axes]
    # The normals without the line points' (a copy of the normals only where lines exist).
    lined = Registrar(RegistrarConfig().replace(**{'features.line_linearity': 0.8})).prepare(tgt)
    assert lined.line_directions is not None and lined.plane_normals is not lined.normals
    arrays += [lined.plane_normals, lined.axes]
    for array in arrays:
        with pytest.raises(ValueError):
            array[...] = 0
    assert tgt.flags.writeable   # the caller's cloud keeps its flag
    before = registrar.register(src, prepared)
    # A read-only map still registers, and gives what a fresh one gives.
    np.testing.assert_array_equal(before.T_target_source,
                                  registrar.register(src, tgt).T_target_source)


@needs_data
def test_result_object_is_complete_and_read_only(demo_pair):
    src, tgt, _ = demo_pair
    result = Registrar().register(src, tgt)
    assert isinstance(result, RegistrationResult)
    assert result.T_target_source.shape == (4, 4) and result.T_target_source.dtype == np.float64
    assert 0.0 <= result.fitness <= 1.0 and np.isfinite(result.inlier_rmse)
    assert result.correspondence_set.shape[1] == 2
    assert result.inlier_mask.shape == (result.num_correspondences,)
    assert result.num_hypotheses > 0 and result.timings_ms['total'] > 0
    for stage in ('sparse_candidates', 'spectral', 'second_order', 'dense', 'svd', 'selection',
                  'refinement'):
        assert stage in result.timings_ms
    with pytest.raises(ValueError):
        result.T_target_source[0, 0] = 2.0
    # Nothing can be made writeable again, and the prepared clouds are not the result's arrays.
    for array in (result.T_target_source, result.source_points, result.target_points,
                  result.correspondence_set, result.inlier_mask):
        with pytest.raises(ValueError):
            array.setflags(write=True)
    with pytest.raises(TypeError):
        result.info['ambiguity'] = 0.0
    with pytest.raises(TypeError):
        result.timings_ms.pop('total')
    with pytest.raises(TypeError):
        result.info.update(x=1)
    with pytest.raises(TypeError):
        result.info.__init__(b=2)
    assert 'accepted' in repr(result)
    clone = pickle.loads(pickle.dumps(result))
    np.testing.assert_array_equal(clone.T_target_source, result.T_target_source)
    assert clone.info == result.info and clone.timings_ms == result.timings_ms
    assert isinstance(clone.info, FrozenDict) and not clone.source_points.flags.writeable
    assert copy.deepcopy(result).info == result.info
    mine = dict(result.info)
    mine['note'] = 'mine'
    assert 'note' not in result.info
    doc = json.loads(json.dumps(result.to_dict(), allow_nan=False))
    np.testing.assert_array_equal(doc['T_target_source'], result.T_target_source)
    assert (doc['accepted'], doc['reason'], doc['num_inliers']) == (
        result.accepted, result.reason, result.num_inliers)
    assert doc['fitness'] == result.fitness and doc['info']['ambiguity'] == result.info[
        'ambiguity']
    assert doc['timings_ms']['total'] == round(result.timings_ms['total'], 3)
    assert len(doc['alternatives']) == len(result.alternatives)
    for alt, T, score in zip(doc['alternatives'], result.alternatives, result.alternative_scores):
        np.testing.assert_array_equal(alt['T_target_source'], T)
        assert alt['score'] == score
    # No inlier: the RMSE is NaN, which JSON has not: null.
    none = copy.copy(result)
    object.__setattr__(none, 'inlier_rmse', float('nan'))
    assert json.loads(json.dumps(none.to_dict(), allow_nan=False))['inlier_rmse'] is None
    # Values a caller's own info may hold: numpy NaN and nested arrays, as JSON takes them.
    from cross_pcr_ros.core.result import _jsonable
    assert _jsonable(np.float64('nan')) is None
    nested = {'a': [np.float32(1.5), np.array([np.inf, 2.0])]}
    assert _jsonable(nested) == {'a': [1.5, [None, 2.0]]}


@needs_data
@pytest.mark.parametrize('overrides', [
    {'sparse.top_k': 1},                      # one-to-one generation
    {'sparse.second_order': 'product'},       # paper-literal product form
    {'sparse.second_order': 'off'},
    {'dense.enabled': False},                 # one stage
    {'estimation.rescore_top': 0},            # the paper's sparse count alone
    {'refinement.method': 'gicp'},
])
def test_ablation_switches_run_and_still_register_easy_pair(demo_pair, overrides):
    src, tgt, gt = demo_pair
    result = Registrar(RegistrarConfig().replace(**overrides)).register(src, tgt)
    assert result.num_hypotheses > 0
    # 1.3-1.6 deg and 0.09-0.12 m off for every switch, measured: a broken one is not.
    assert success(result, gt, 3.0, 0.15), (overrides, relative_motion(result.T_target_source, gt))


@needs_data
def test_fitness_and_rmse_are_those_of_the_dense_points_at_the_answer(demo_pair):
    """``fitness`` and ``inlier_rmse`` recomputed by brute force (every dense source point
    against every dense map point) at the returned pose."""
    from scipy.spatial.distance import cdist

    src, tgt, _ = demo_pair
    registrar = Registrar()
    source, target = registrar.prepare(src), registrar.prepare(tgt)
    result = registrar.register(source, target)
    moved = (source.dense.astype(np.float64) + source.origin) @ result.T_target_source[:3, :3].T \
        + result.T_target_source[:3, 3]
    fixed = target.dense.astype(np.float64) + target.origin
    nearest = np.concatenate([cdist(chunk, fixed).min(axis=1)
                              for chunk in np.array_split(moved, 8)])
    gate = registrar.config.acceptance.inlier_distance * registrar.config.pyramid.voxel_size
    inliers = nearest < gate
    assert 0.3 < inliers.mean() < 1.0
    assert result.fitness == pytest.approx(inliers.mean(), abs=2e-3)
    assert result.inlier_rmse == pytest.approx(np.sqrt(np.mean(nearest[inliers] ** 2)), rel=1e-3)


@needs_data
def test_initial_guess_seed_and_restrict(demo_pair):
    src, tgt, gt = demo_pair
    seeded = Registrar().register(src, tgt, init_T_target_source=gt)
    assert success(seeded, gt, 5.0, 0.2)
    cfg = RegistrarConfig().replace(**{'prior.mode': 'restrict'})
    restricted = Registrar(cfg).register(src, tgt, init_T_target_source=gt)
    assert restricted.accepted and success(restricted, gt, 5.0, 0.2)
    # A guess far from the truth: the restricted search cannot reach the true pose, and the
    # answer, wherever it lands, must not be accepted as right.
    far = gt.copy()
    far[:3, 3] += [2.0, 0.0, 0.0]
    wrong = Registrar(cfg).register(src, tgt, init_T_target_source=far)
    assert not wrong.accepted and not success(wrong, gt), wrong.reason
    # The answer's distance from the guess is reported with it (here 1.4 m and 45 deg).
    assert wrong.info['prior_translation'] > 1.0


def test_a_seed_guess_reaches_a_pose_the_chain_alone_misses():
    """prior.mode seed (the default): the guess, refined, competes with the chain's poses. On
    tuning seed 15 the chain alone lands 92 deg off; from the benchmark's guess (10 deg and
    0.5 m off) the answer is the truth to 0.1 deg and 1 cm, far closer than the guess."""
    source, target, gt, guess = tracking_case(15)
    registrar = Registrar()
    assert registrar.config.prior.mode == 'seed'
    tgt = registrar.prepare(target)
    alone = registrar.register(source, tgt)
    assert not success(alone, gt)
    seeded = registrar.register(source, tgt, init_T_target_source=guess)
    assert success(seeded, gt, 1.0, 0.02), relative_motion(seeded.T_target_source, gt)


def test_the_prior_filter_keeps_the_matches_of_every_pose_within_its_radii():
    """restrict mode keeps a candidate match (p, q) only where the guess puts p near q. Every
    pose within the prior's radii (a turn about the source level's centroid and a shift) keeps
    all its true matches; a shift beyond the largest slack loses all; and the slack grows
    with a point's distance from that centroid, not from the source origin."""
    from scipy.spatial.transform import Rotation

    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'restrict'}))
    prior = registrar.config.prior
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-2.0, 2.0, size=(400, 3)) + [0.0, 0.0, 4.0]   # 4 m ahead of a camera
    centre = cloud.mean(axis=0)
    init = np.eye(4)
    init[:3, :3] = Rotation.from_euler('xyz', [10, -20, 35], degrees=True).as_matrix()
    init[:3, 3] = [1.0, -2.0, 0.5]

    def pose(scale):
        # The guess followed by a turn about the centroid and a shift, each `scale` times the
        # prior's radius, about and along a random direction.
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        turn = Rotation.from_rotvec(axis / np.linalg.norm(axis)
                                    * np.radians(scale * prior.rotation_radius)).as_matrix()
        local = np.eye(4)
        local[:3, :3] = turn
        local[:3, 3] = centre - turn @ centre + shift / np.linalg.norm(shift) * (
            scale * prior.translation_radius)
        return init @ local

    for _ in range(5):
        near = pose(0.99)
        q = cloud @ near[:3, :3].T + near[:3, 3]
        assert registrar._consistent_with_prior(cloud, q, init, cloud).all()
    # A shift beyond the slack of the point farthest from the centroid drops every match.
    lever = np.linalg.norm(cloud - centre, axis=1).max()
    slack = (prior.translation_radius + lever * 2 * np.sin(np.radians(prior.rotation_radius) / 2)
             + 2 * 0.05 * 4)   # two voxels of the sparse level (0.05 m, 3 levels)
    q = cloud @ init[:3, :3].T + init[:3, 3] + [1.02 * slack, 0.0, 0.0]
    assert not registrar._consistent_with_prior(cloud, q, init, cloud).any()
    # Two matches 1.5 m off where the guess puts them: the one near the centroid is dropped,
    # the one 4 m from it kept (its lever makes room for a turn of the full rotation radius).
    p = np.array([centre + [0.05, 0.0, 0.0], centre + [4.0, 0.0, 0.0]])
    q = p @ init[:3, :3].T + init[:3, 3] + [0.0, 1.5, 0.0]
    assert registrar._consistent_with_prior(p, q, init, cloud).tolist() == [False, True]


def test_a_runner_up_that_wins_the_ambiguity_check_is_the_answer(monkeypatch):
    """When the ambiguity check finds that a runner-up, refined to convergence, beats the
    re-scoring's winner, the answer is that runner-up's final refinement (the winner's own
    refinement, run beside the check, is dropped), and the result says so."""
    from cross_pcr_ros.core import parallel

    source, target, gt, _ = tracking_case(1)
    seen = {}
    real = Registrar._ambiguity

    def rival_wins(self, src, tgt, poses, free_space, gravity=None, *, stride=0, init=None):
        real(self, src, tgt, poses, free_space, gravity, stride=stride, init=init)
        rot, trans = relative_motion(poses[:1], poses)
        index = int(np.flatnonzero(~self._same_pose(rot, trans))[0])
        seen.update(src=src, tgt=tgt, winner=poses[0], rival=poses[index])
        return 0.5, (index, poses[index]), []

    monkeypatch.setattr(Registrar, '_ambiguity', rival_wins)
    for threads in (1, 2):
        parallel.set_max_threads(threads)
        try:
            registrar = Registrar()
            result = registrar.register(source, target)
        finally:
            parallel.set_max_threads(None)
        expected, _ = registrar._final_refinement(seen['src'], seen['tgt'], seen['rival'], None,
                                                  coarse_to_fine=False)
        assert result.info['runner_up_won'] is True and result.info['ambiguity'] == 0.5
        np.testing.assert_allclose(result.T_target_source, expected, atol=1e-9)
        rot, _ = relative_motion(result.T_target_source, seen['winner'])
        assert rot > registrar.config.acceptance.distinct_rotation
        assert 'refinement' in result.timings_ms and len(result.alternatives) == 0


def tracking_case(seed):
    """A well-posed synthetic view, its map prepared, and the benchmark's guess (10 deg, 0.5 m
    off the truth)."""
    from cross_pcr_ros.data.synthetic import make_well_posed_pair
    from cross_pcr_ros.evaluation.bench import perturbed_guess

    pair = make_well_posed_pair(seed)
    guess = perturbed_guess(pair.T_target_source, f'lidar-s{seed}-v{pair.view}')
    return (pair.source.astype(np.float32), pair.target.astype(np.float32),
            pair.T_target_source, guess)


def test_tracking_returns_the_refined_guess_without_descriptors_when_it_passes(monkeypatch):
    """prior.mode track: a guess that refines into an answer passing every check is the result;
    the source gets no descriptors and the chain does not run. The answer is the one the chain
    finds from the same guess, and its correspondences are inliers under it."""
    source, target, gt, guess = tracking_case(1)
    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'track'}))
    tgt = registrar.prepare(target)
    encoded = []
    encode = registrar._extractor.encode
    monkeypatch.setattr(registrar._extractor, 'encode',
                        lambda feats: encoded.append(len(feats.levels[0])) or encode(feats))
    tracked = registrar.register(source, tgt, init_T_target_source=guess)
    assert tracked.accepted and tracked.info['track'] is True, tracked.reason
    assert encoded == [] and 'track' in tracked.timings_ms and 'dense' not in tracked.timings_ms
    assert success(tracked, gt, 2.0, 0.05)
    assert tracked.num_correspondences >= registrar.config.acceptance.min_inliers
    residual = np.linalg.norm(
        tracked.correspondences_source @ tracked.T_target_source[:3, :3].T
        + tracked.T_target_source[:3, 3] - tracked.correspondences_target, axis=1)
    limit = registrar.config.acceptance.inlier_distance * registrar.config.pyramid.voxel_size
    assert tracked.inlier_mask.all() and (residual < limit).all()
    chain = Registrar(RegistrarConfig().replace(**{'prior.mode': 'restrict'})).register(
        source, tgt, init_T_target_source=guess)
    rot, trans = relative_motion(tracked.T_target_source, chain.T_target_source)
    assert chain.accepted and rot < 0.1 and trans < 0.005, (rot, trans)


def test_tracking_falls_back_to_the_chain_when_the_refined_guess_fails_a_check(monkeypatch):
    """A guess whose refinement violates free space (it slides to 10 deg and 0.37 m off): the
    chain runs as with prior.mode restrict, gives the same answer to the bit (taking the
    attempt's wide refinement of the guess instead of running it again), and says why the
    tracked one was rejected."""
    source, target, gt, guess = tracking_case(7)
    base = RegistrarConfig()
    registrar = Registrar(base.replace(**{'prior.mode': 'track'}))
    tgt = registrar.prepare(target)
    wide_runs = []
    refine = registrar._refine
    from cross_pcr_ros.core.registrar import GUESS_SCHEDULE
    monkeypatch.setattr(registrar, '_refine', lambda *a, **k: (
        wide_runs.append(1) if k.get('schedule') == GUESS_SCHEDULE else None) or refine(*a, **k))
    result = registrar.register(source, tgt, init_T_target_source=guess)
    assert wide_runs == [1]
    assert result.info['track_rejected'].startswith('free_space_violation'), result.info
    assert 'track' in result.timings_ms and 'dense' in result.timings_ms
    chain = Registrar(base.replace(**{'prior.mode': 'restrict'})).register(
        source, tgt, init_T_target_source=guess)
    np.testing.assert_array_equal(result.T_target_source, chain.T_target_source)
    assert (result.accepted, result.reason) == (chain.accepted, chain.reason)
    assert result.accepted and success(result, gt, 5.0, 0.2)


@pytest.mark.parametrize('seed, tracked', [(1, True), (7, False)])
def test_tracking_describes_a_raw_target_only_when_the_chain_runs(monkeypatch, seed, tracked):
    """Given the map as points, a tracked answer costs no descriptors of it; when the chain
    runs, the map gets them then, and every answer is the one given the map prepared."""
    source, target, _, guess = tracking_case(seed)
    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'track'}))
    expected = registrar.register(source, registrar.prepare(target), init_T_target_source=guess)
    encoded = []
    encode = registrar._extractor.encode
    monkeypatch.setattr(registrar._extractor, 'encode',
                        lambda feats: encoded.append(len(feats.levels[0])) or encode(feats))
    result = registrar.register(source, target, init_T_target_source=guess)
    assert result.info.get('track', False) is tracked
    assert len(encoded) == (0 if tracked else 2)   # none, or the source's and the map's
    np.testing.assert_array_equal(result.T_target_source, expected.T_target_source)
    assert (result.accepted, result.reason) == (expected.accepted, expected.reason)


@pytest.mark.parametrize('seed, tracked', [(1, True), (7, False)])
def test_a_map_prepared_without_descriptors_is_described_once_when_the_chain_needs_them(
        monkeypatch, seed, tracked):
    """prepare(descriptors=False) holds the geometry only. Tracked frames against it compute no
    descriptors; the first frame that runs the chain describes it, the next ones reuse that (no
    second description of the map); every answer is the one given the map fully prepared."""
    source, target, _, guess = tracking_case(seed)
    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'track'}))
    full = registrar.prepare(target)
    expected = registrar.register(source, full, init_T_target_source=guess)
    bare = registrar.prepare(target, descriptors=False)
    assert bare.features is None and full.features is not None
    np.testing.assert_array_equal(bare.dense, full.dense)
    encoded = []
    encode = registrar._extractor.encode
    monkeypatch.setattr(registrar._extractor, 'encode',
                        lambda feats: encoded.append(len(feats.levels[0])) or encode(feats))
    for _ in range(2):
        result = registrar.register(source, bare, init_T_target_source=guess)
        assert result.info.get('track', False) is tracked
        np.testing.assert_array_equal(result.T_target_source, expected.T_target_source)
        assert (result.accepted, result.reason) == (expected.accepted, expected.reason)
    map_size = len(bare.dense)
    # the source's descriptors each time the chain runs, the map's once
    assert encoded.count(map_size) == (0 if tracked else 1), encoded
    assert len(encoded) == (0 if tracked else 3), encoded
    assert bare.features is None   # the prepared cloud itself is as it was (read-only arrays)
    # Described with the registrar's map up: prepare() with descriptors gives that copy again,
    # equal to the full preparation's descriptors.
    described = registrar.prepare(bare)
    assert described.features is not None
    np.testing.assert_array_equal(described.features.dense, full.features.dense)
    np.testing.assert_array_equal(described.features.sparse, full.features.sparse)
    restricted = registrar.replace(**{'prior.mode': 'restrict'})
    again = restricted.register(source, bare, init_T_target_source=guess)
    chain = restricted.register(source, full, init_T_target_source=guess)
    np.testing.assert_array_equal(again.T_target_source, chain.T_target_source)


def test_given_gravity_the_search_runs_without_a_feature_hypothesis(monkeypatch):
    """Given gravity the search's up is measured: when the features make no hypothesis (here
    the dense stage returns none), the search still finds the pose; without gravity there is
    no up to search about, and the answer is no_hypotheses."""
    source, target, gt, _ = tracking_case(1)
    registrar = Registrar()
    tgt = registrar.prepare(target)
    monkeypatch.setattr(registrar, '_dense_stage', lambda *a, **k: (
        np.zeros((0, 4, 4)), np.zeros((0, 2), dtype=np.int64)))
    down = gt[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    result = registrar.register(source, tgt, gravity_source=down)
    assert result.info['num_hypotheses'] == 0 and result.info['winner'] == 'search'
    assert success(result, gt, 5.0, 0.1), result.reason
    alone = registrar.register(source, tgt)
    assert alone.reason.startswith('no_hypotheses')


def test_replace_shares_the_extractor_and_takes_the_prepared_clouds():
    """Registrar.replace: another prior mode on the same extractor; a map prepared by either
    registers the same as a registrar built afresh with that config; keys that change what a
    prepared cloud holds are refused."""
    source, target, _, guess = tracking_case(1)
    tracking = Registrar(RegistrarConfig().replace(**{'prior.mode': 'track'}))
    restricted = tracking.replace(**{'prior.mode': 'restrict'})
    assert restricted._extractor is tracking._extractor
    assert (tracking.config.prior.mode, restricted.config.prior.mode) == ('track', 'restrict')
    assert restricted.config == RegistrarConfig().replace(**{'prior.mode': 'restrict'})
    fresh = Registrar(restricted.config)
    shared = restricted.register(source, tracking.prepare(target), init_T_target_source=guess)
    alone = fresh.register(source, fresh.prepare(target), init_T_target_source=guess)
    np.testing.assert_array_equal(shared.T_target_source, alone.T_target_source)
    assert (shared.accepted, shared.reason) == (alone.accepted, alone.reason)
    for key, value in (('pyramid.voxel_size', 0.1), ('features.backend', 'learned')):
        with pytest.raises(ConfigError, match=key):
            tracking.replace(**{key: value})
    with pytest.raises(ConfigError, match='prior.mode'):
        tracking.replace(**{'prior.mode': 'maybe'})


def test_preparation_lists_what_a_prepared_cloud_depends_on():
    """Equal preparations prepare alike (each can use the other's clouds); what only a
    registration reads (acceptance, prior, the range gate, the device) leaves it equal."""
    base = Registrar()
    cloud = base.prepare(np.random.default_rng(0).uniform(-2, 2, (3000, 3)))
    for key, value in (('acceptance.min_fitness', 0.5), ('prior.mode', 'track'),
                       ('pyramid.max_range', 5.0), ('features.device', 'cpu')):
        other = Registrar(RegistrarConfig().replace(**{key: value}))
        assert other.preparation() == base.preparation() and other.can_use(cloud), key
    for key, value in (('pyramid.voxel_size', 0.1), ('seed', 3),
                       ('estimation.plane_count', 2)):
        other = Registrar(RegistrarConfig().replace(**{key: value}))
        assert other.preparation() != base.preparation() and not other.can_use(cloud), key
        assert other.preparation()[key] == value
    held = base.preparation()
    held['seed'] = -1                      # a copy: the registrar's own stays
    assert base.preparation()['seed'] == 0


def test_bad_inputs_raise_clear_errors():
    registrar = Registrar()
    good = np.random.default_rng(0).uniform(-1, 1, (2000, 3))
    with pytest.raises(InputError, match='source'):
        registrar.register(np.zeros((10, 2)), good)
    with pytest.raises(InputError, match='target'):
        registrar.register(good, np.full((100, 3), np.nan))
    with pytest.raises(InputError, match='too few points'):
        registrar.register(good, np.zeros((50, 3)))
    with pytest.raises(InputError, match='init_T_target_source'):
        registrar.register(good, good, init_T_target_source=np.eye(3))
    prepared = Registrar(RegistrarConfig().replace(**{'pyramid.voxel_size': 0.1})).prepare(good)
    with pytest.raises(InputError, match='prepare it again'):
        registrar.register(good, prepared)


def test_non_finite_descriptors_stop_with_a_clear_error():
    # A backend gone wrong (e.g. a diverged checkpoint) must not reach the matcher: NaN would
    # rank first among the similarities.
    from cross_pcr_ros.core import RegistrationError
    from cross_pcr_ros.core.features import CloudFeatures, SignInvariantFPFH

    class Broken(SignInvariantFPFH):
        def encode(self, cloud):
            good = super().encode(cloud)
            dense = good.dense.copy()
            dense[0, 0] = np.nan
            return CloudFeatures(dense, good.sparse)

    registrar = Registrar()
    registrar._extractor = Broken(registrar.config.features)
    cloud = np.random.default_rng(2).uniform(-1, 1, (3000, 3))
    with pytest.raises(RegistrationError, match='non-finite descriptors'):
        registrar.prepare(cloud)


def test_featureless_input_is_rejected_not_trusted():
    # A single plane: translation in the plane is unobservable, so the answer must be rejected.
    rng = np.random.default_rng(1)
    plane = np.c_[rng.uniform(-2, 2, (20000, 2)), np.zeros(20000)].astype(np.float32)
    shifted = plane + np.array([0.3, 0.1, 0.0], np.float32)
    result = Registrar().register(plane, shifted)
    assert not result.accepted
    # The degeneracy check itself says so (another check would also reject it, for a reason
    # that does not name the cause).
    assert result.reason.startswith('degenerate:'), result.reason
    assert np.isfinite(result.T_target_source).all()


def test_each_acceptance_check_rejects_with_its_own_reason(monkeypatch):
    from scipy.spatial.transform import Rotation

    from cross_pcr_ros.data.synthetic import make_well_posed_pair

    pair = make_well_posed_pair(1)
    gt = pair.T_target_source
    down = gt[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    # Fitness: the truth's own fitness is about 0.7, under a demanded 0.99.
    result = Registrar(RegistrarConfig().replace(**{'acceptance.min_fitness': 0.99})).register(
        pair.source, pair.target, init_T_target_source=gt, gravity_source=down)
    assert result.reason.startswith('low_fitness:'), result.reason
    # The prior: the answer (the truth) lies 1.3 m from a guess allowed to move 1 m.
    guess = gt.copy()
    guess[0, 3] += 1.3
    restricted = Registrar(RegistrarConfig().replace(**{'prior.mode': 'restrict',
                                                        'prior.translation_radius': 1.0}))
    result = restricted.register(pair.source, pair.target, init_T_target_source=guess)
    rot, trans = relative_motion(gt, result.T_target_source)
    assert rot < 5 and trans < 0.1 and result.reason.startswith('far_from_prior:'), result.reason
    far = relative_motion(guess, result.T_target_source)
    assert result.info['prior_translation'] == pytest.approx(float(far[1]))
    assert result.info['prior_rotation_deg'] == pytest.approx(float(far[0]))
    # The same distance where an earlier check rejects: a demanded fitness of 0.99.
    strict = restricted.replace(**{'acceptance.min_fitness': 0.99})
    result = strict.register(pair.source, pair.target, init_T_target_source=guess)
    assert result.reason.startswith('low_fitness:'), result.reason
    far = relative_motion(guess, result.T_target_source)
    assert result.info['prior_translation'] == pytest.approx(float(far[1]))
    assert result.info['prior_translation'] > 1.0
    # Gravity and height: refinements keep every answer upright and at the height, so only a
    # final pose forced off them shows the checks (free space is checked before them: off).
    tilted = gt.copy()
    tilted[:3, :3] = Rotation.from_euler('x', 8, degrees=True).as_matrix() @ gt[:3, :3]
    lifted = gt.copy()
    lifted[2, 3] += 0.3
    registrar = Registrar(RegistrarConfig().replace(**{'acceptance.free_space_check': False}))
    for T, kwargs, code in ((tilted, {}, 'gravity'),
                            (lifted, {'source_height': float(gt[2, 3])}, 'height')):
        monkeypatch.setattr(registrar, '_final_refinement', lambda *a, T=T, **k: (T.copy(), None))
        result = registrar.register(pair.source, pair.target, gravity_source=down, **kwargs)
        assert result.reason.split(':')[0] == code, result.reason


def test_more_bad_inputs_name_what_is_wrong():
    registrar = Registrar()
    good = np.random.default_rng(0).uniform(-1, 1, (2000, 3)).astype(np.float32)
    with pytest.raises(InputError, match='gravity_source must be a finite non-zero 3-vector'):
        registrar.register(good, good, gravity_source='down')
    with pytest.raises(InputError, match='up must be a finite 3-vector'):
        registrar.prepare(good, up=[0.0, 0.0])
    with pytest.raises(InputError, match='viewpoint must be a finite 3-vector'):
        registrar.prepare(good, viewpoint=[0.0, np.nan, 0.0])
    with pytest.raises(InputError, match='looks transposed'):
        registrar.register(good.T, good)
    gated = Registrar(RegistrarConfig().replace(**{'pyramid.max_range': 0.01}))
    with pytest.raises(InputError, match=r'2000 of 2000 outside .*check pyramid.min_range'):
        gated.register(good, good)
    # A target prepared with other descriptor settings is refused, naming them.
    other = Registrar(RegistrarConfig().replace(**{'features.normal_radius': 3.0}))
    with pytest.raises(InputError, match=r'features.normal_radius 6.0 \(this registrar: 3.0\)'):
        other.register(good, registrar.prepare(good))
    # ... but not for settings that leave a prepared cloud as it is.
    ranged = Registrar(RegistrarConfig().replace(**{'pyramid.max_range': 50.0}))
    ranged.prepare(registrar.prepare(good))
    # A driver's invalid-point marker (FLT_MAX) or a stray far out is named, not an IndexError.
    for far in (np.finfo(np.float32).max, 1e20, 2e7):
        marked = np.vstack([good, [[far, 0.0, 0.0]]]).astype(np.float32)
        with pytest.raises(InputError, match=r'source has 1 points more than 1e\+07 m .*'
                                             r'pyramid.max_range'):
            registrar.register(marked, good)
        with pytest.raises(InputError, match='target has 1 points more than'):
            registrar.register(good, marked)
    marked = np.vstack([good, [[1e20, 0.0, 0.0]]]).astype(np.float32)
    Registrar(RegistrarConfig().replace(**{'pyramid.max_range': 100.0})).prepare(
        marked, apply_range_gate=True)  # gated out first
    # Markers in most rows (a depth frame mostly without returns): the origin is not taken
    # at a marker, so they are counted and refused, or gated away, and the valid points stay
    # (the valid ones were refused as far, or gated away, or the message blamed float32).
    gate = Registrar(RegistrarConfig().replace(**{'pyramid.max_range': 100.0}))
    for far, dtype in ((np.finfo(np.float32).max, np.float32), (1e20, np.float32),
                       (1e20, np.float64), (np.finfo(np.float64).max, np.float64)):
        mostly = np.vstack([good, np.full((3 * len(good), 3), far)]).astype(dtype)
        with pytest.raises(InputError, match=f'source has {3 * len(good)} points more than'):
            registrar.register(mostly, good)
        kept = gate.prepare(mostly, apply_range_gate=True)
        assert kept.num_input_points == len(good) and not kept.origin.any()
        np.testing.assert_allclose(kept.dense.mean(axis=0),
                                   gate.prepare(good).dense.mean(axis=0), atol=1e-6)


def test_too_few_points_says_what_can_help():
    """A smaller voxel was advised for every cloud with too few points: also for 5 points, for
    points that all coincide, and below the smallest voxel allowed, where it cannot help."""
    registrar = Registrar()
    rng = np.random.default_rng(1)
    with pytest.raises(InputError, match='needs at least 10 points'):
        registrar.prepare(rng.uniform(-1, 1, (5, 3)))
    with pytest.raises(InputError, match='its points all coincide'):
        registrar.prepare(np.ones((1000, 3)))
    # 300 rows at 3 places: no voxel makes 10 points of them.
    with pytest.raises(InputError, match='only 3 of its points are distinct; a registration '
                                         'needs at least 10'):
        registrar.prepare(np.repeat(rng.uniform(-1, 1, (3, 3)), 100, axis=0))
    tiny = Registrar(RegistrarConfig().replace(**{'pyramid.voxel_size': 1e-4}))
    with pytest.raises(InputError, match=r'only 0.0001 m across \(scale it up'):
        tiny.prepare(rng.uniform(0, 1e-4, (1000, 3)))
    with pytest.raises(InputError, match='a smaller pyramid.voxel_size may help'):
        registrar.prepare(rng.uniform(0, 0.1, (1000, 3)))


def test_a_config_built_directly_is_checked_as_a_file_is():
    from cross_pcr_ros.core.config import PyramidConfig

    with pytest.raises(ConfigError, match='pyramid.voxel_size'):
        Registrar(RegistrarConfig(pyramid=PyramidConfig(voxel_size=-0.1)))
    with pytest.raises(ConfigError, match='seed'):
        Registrar(RegistrarConfig(seed=-1))
    with pytest.raises(ConfigError, match='must be a RegistrarConfig'):
        Registrar({'seed': 1})
    # Zero distinctness or ambiguity would reject every answer: refused.
    for key in ('acceptance.distinct_rotation', 'acceptance.distinct_translation',
                'acceptance.max_ambiguity', 'acceptance.max_ambiguity_gravity'):
        with pytest.raises(ConfigError, match=key):
            RegistrarConfig().replace(**{key: 0.0})
    # replace keeps prepared clouds usable: the planes' settings are held, like pyramid's.
    with pytest.raises(ConfigError, match='estimation.plane_distance'):
        Registrar().replace(**{'estimation.plane_distance': 1.5})
    # So is the seed, which draws the point caps' subsets: another seed prepares other points,
    # and a registration on a cloud prepared with seed 0 gave another answer with seed 5.
    with pytest.raises(ConfigError, match='seed'):
        Registrar().replace(seed=5)
    cloud = np.random.default_rng(0).uniform(-2, 2, (30000, 3))
    capped = Registrar(RegistrarConfig().replace(**{'pyramid.max_dense_points': 2000}))
    other = Registrar(capped.config.replace(seed=5))
    prepared = capped.prepare(cloud)
    assert not other.can_use(prepared) and capped.can_use(prepared)
    assert not np.array_equal(other.prepare(cloud).dense, prepared.dense)
    # An array is no prepared cloud: asked, not raised (it raised AttributeError).
    assert not capped.can_use(cloud) and not capped.can_use(None)


def test_numpy_numbers_are_config_values():
    config = RegistrarConfig().replace(**{'sparse.top_k': np.int64(2),
                                          'pyramid.voxel_size': np.float64(0.06)})
    assert config.sparse.top_k == 2 and type(config.sparse.top_k) is int
    assert type(config.pyramid.voxel_size) is float
    with pytest.raises(ConfigError, match='must be an int'):
        RegistrarConfig().replace(**{'sparse.top_k': np.float64(2.5)})


def test_an_init_within_the_tolerance_is_made_a_rotation(demo_pair):
    from cross_pcr_ros.core.geometry import as_transform

    T = np.eye(4)
    T[:3, :3] *= 1.0003                          # within as_transform's 1e-3 tolerance
    T[3, 3] = 1.0 + 5e-4
    fixed = as_transform(T)
    np.testing.assert_allclose(fixed[:3, :3].T @ fixed[:3, :3], np.eye(3), atol=1e-12)
    assert fixed[3].tolist() == [0.0, 0.0, 0.0, 1.0]
    exact = np.eye(4)
    exact[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.array_equal(as_transform(exact), exact)   # a rotation is left to the bit
    source, target, gt = demo_pair
    guess = gt.copy()
    guess[:3, :3] *= 1.0003
    result = Registrar(RegistrarConfig().replace(**{'prior.mode': 'track'})).register(
        source, target, init_T_target_source=guess)
    assert abs(np.linalg.det(result.T_target_source[:3, :3]) - 1.0) < 1e-9



def test_building_a_registrar_imports_open3d_so_no_registration_pays_for_it():
    import subprocess
    import sys

    pytest.importorskip('open3d')
    probe = ('import sys\n'
             'from cross_pcr_ros.core import Registrar\n'
             "before = 'open3d' in sys.modules\n"
             'Registrar()\n'
             "print(before, 'open3d' in sys.modules)\n")
    out = subprocess.run([sys.executable, '-c', probe], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1]).stdout.split()
    assert out == ['False', 'True']


def test_a_prior_that_rules_out_every_dense_candidate_leaves_the_guess(monkeypatch):
    # The sparse candidates pass the prior's filter, the dense ones do not: no dense group can
    # grow, and the registration goes on with the guess (it used to index an empty array).
    from cross_pcr_ros.data.synthetic import make_well_posed_pair

    pair = make_well_posed_pair(1)
    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'restrict'}))
    calls = []

    def sparse_only(self, p, q, init, cloud):
        calls.append(len(p))
        return np.full(len(p), len(calls) == 1)

    monkeypatch.setattr(Registrar, '_consistent_with_prior', sparse_only)
    result = registrar.register(pair.source, pair.target,
                                init_T_target_source=pair.T_target_source)
    assert len(calls) == 2 and result.info['num_dense_candidates'] == 0
    assert {'dense', 'svd'} <= set(result.timings_ms)   # the stages a frame always reports
    assert np.isfinite(result.T_target_source).all()
    rot, trans = relative_motion(pair.T_target_source, result.T_target_source)
    assert rot < 2 and trans < 0.05   # the guess, refined


def _sparse_count(T, source_sparse, target_sparse, tau):
    """Share of the sparse source points within tau of a sparse target point under T (4, 4),
    brute force."""
    moved = source_sparse.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    nearest = np.min(np.linalg.norm(moved[:, None] - target_sparse[None].astype(np.float64),
                                    axis=2), axis=1)
    return float(np.mean(nearest < tau))


@pytest.mark.parametrize('mode', ['global', 'guess', 'track'])
def test_score_is_the_answers_own_sparse_count(mode):
    """``score`` is the truncated count at the returned pose, whichever stage found it (the
    chain's winner used to report the count of its raw hypothesis, before refinement)."""
    source, target, gt, guess = tracking_case(1)
    registrar = Registrar(RegistrarConfig().replace(
        **{'prior.mode': 'track' if mode == 'track' else 'restrict'}))
    src = registrar.prepare(source, apply_range_gate=True, viewpoint=np.zeros(3), up=None)
    tgt = registrar.prepare(target)
    result = registrar.register(src, tgt, init_T_target_source=None if mode == 'global'
                                else guess)
    assert success(result, gt, 5.0, 0.1), result.reason
    assert result.info.get('track', False) is (mode == 'track')
    tau = registrar.config.estimation.tau * registrar.config.pyramid.voxel_size
    expected = _sparse_count(result.T_target_source, src.levels[-1], tgt.levels[-1], tau)
    assert result.score == pytest.approx(expected, abs=1e-12)


def test_support_counts_correspondence_groups_not_the_guess(monkeypatch):
    """With no correspondence group left the guess is the only hypothesis: it is no vote for
    the answer (support 0), even a guess at the answer (here the truth itself)."""
    source, target, gt, guess = tracking_case(2)
    registrar = Registrar(RegistrarConfig().replace(**{'prior.mode': 'restrict'}))
    tgt = registrar.prepare(target)
    with_groups = registrar.register(source, tgt, init_T_target_source=guess)
    assert with_groups.info['support'] >= 1
    assert with_groups.info['support'] <= with_groups.num_hypotheses - 1
    monkeypatch.setattr(registrar, '_dense_stage', lambda *a, **k: (
        np.zeros((0, 4, 4)), np.zeros((0, 2), dtype=np.int64)))
    alone = registrar.register(source, tgt, init_T_target_source=gt)
    assert success(alone, gt, 5.0, 0.1), alone.reason
    assert alone.num_hypotheses == 1 and alone.info['support'] == 0


def test_a_pickled_prepared_cloud_stays_read_only_and_results_compare_by_identity(demo_pair):
    """A prepared map sent to a worker process is as read-only as the original; a result
    compares by identity (its arrays have no single truth value) instead of raising."""
    import pickle

    source, target, _ = demo_pair
    registrar = Registrar()
    prepared = pickle.loads(pickle.dumps(registrar.prepare(target)))
    assert not prepared.dense.flags.writeable and not prepared.features.dense.flags.writeable
    with pytest.raises(ValueError):
        prepared.dense[0, 0] = 1.0
    result = registrar.register(source, prepared)
    copy = pickle.loads(pickle.dumps(result))
    assert result == result and copy != result and copy in [copy]
    np.testing.assert_array_equal(copy.T_target_source, result.T_target_source)
    with pytest.raises(ConfigError, match='RegistrarConfig'):
        Registrar({})


def test_the_sparse_level_of_a_large_map_is_sampled_from_a_pool_and_covers_it_as_well():
    """Farthest point sampling over a large map's whole sparse level took 8 of the 10 s of
    preparing a 2M-point map; it now draws from a random pool of SPARSE_FPS_POOL times the
    cap. Checked against exact sampling over the whole level: as few as that, from the level,
    and covering it nearly as closely. A level within the pool is sampled exactly as before."""
    from scipy.spatial import cKDTree

    from cross_pcr_ros.core.pointcloud import build_pyramid, farthest_point_sampling
    from cross_pcr_ros.core.registrar import SPARSE_FPS_POOL

    rng = np.random.default_rng(5)
    xy = rng.uniform(0.0, 60.0, size=(200_000, 2))
    points = np.column_stack([xy, np.sin(xy[:, 0] / 5.0)]).astype(np.float32)
    cap = 40
    config = RegistrarConfig().replace(**{'pyramid.max_sparse_points': cap})
    level = build_pyramid(points, config.pyramid.voxel_size, config.pyramid.num_levels)[-1]
    assert len(level) > SPARSE_FPS_POOL * cap   # the pool applies
    sparse = Registrar(config).prepare(points).sparse
    assert len(sparse) == cap
    assert len(cKDTree(level).query(sparse)[0].nonzero()[0]) == 0   # points of the level
    exact = level[farthest_point_sampling(level, cap)]
    cover = cKDTree(sparse).query(level)[0].max()
    assert cover <= 1.3 * cKDTree(exact).query(level)[0].max()
    # Within the pool: the exact sampling of the whole level, as before.
    small = points[points[:, 0] < 20.0]
    level = build_pyramid(small, config.pyramid.voxel_size, config.pyramid.num_levels)[-1]
    few = RegistrarConfig().replace(**{'pyramid.max_sparse_points': len(level) // 20 + 1})
    np.testing.assert_array_equal(
        Registrar(few).prepare(small).sparse,
        level[farthest_point_sampling(level, few.pyramid.max_sparse_points)])


def test_a_small_blob_on_one_wall_of_the_map_is_not_accepted():
    """A 3000-point Gaussian blob (5 cm) against a corner of three planes was accepted with no
    credible rival: its inliers all lie on one plane of the map, along which it slides freely
    (the map normals' smallest eigenvalue 2e-29; the blob's own normals are noise and passed
    the source-side check)."""
    rng = np.random.default_rng(0)
    room = rng.uniform([0.0, 0.0, 0.0], [4.0, 3.0, 2.5], size=(6000, 3))
    side = rng.integers(0, 3, size=6000)
    room[side == 0, 2] = 0.0
    room[side == 1, 0] = 0.0
    room[side == 2, 1] = 0.0
    blob = np.random.default_rng(1).normal(size=(3000, 3)).astype(np.float32) * 0.05 + 30.0
    result = Registrar().register(blob, room.astype(np.float32))
    assert result.info['normal_eigenvalue'] > 0.03   # the source-side check passes
    assert not result.accepted
    assert result.reason.startswith('degenerate: map normal eigenvalue'), result.reason
    assert result.info['map_normal_eigenvalue'] < 1e-6


@needs_data
@pytest.mark.parametrize('name', ['lidar-small-gicp', '3dlomatch-redkitchen-34-to-21'])
def test_the_other_real_pairs_register_or_are_rejected_not_accepted_wrong(name):
    """The outdoor LiDAR pair registers at the benchmark's outdoor voxel (0.3 deg and 7 mm off
    there); the 3DLoMatch pair (28 % overlap), which the README reports as failing without
    gravity, is not accepted wrong."""
    from cross_pcr_ros.data.io import read_point_cloud
    from cross_pcr_ros.evaluation import bench
    from cross_pcr_ros.evaluation.evaluate import load_manifest

    pair = next(p for p in load_manifest(DATA / 'manifest.json') if p.name == name)
    source = read_point_cloud(pair.source)[:, :3]
    target = read_point_cloud(pair.target)[:, :3]
    outdoor = name.startswith('lidar')
    overrides = dict(bench.PROFILES['outdoor_lidar' if outdoor else 'indoor'].registrar_overrides)
    result = Registrar(RegistrarConfig().replace(**overrides)).register(source, target)
    rot, trans = relative_motion(result.T_target_source, pair.T_target_source)
    if outdoor:
        assert result.accepted and rot < 1.0 and trans < 0.05, (rot, trans, result.reason)
    else:
        assert not result.accepted or (rot < 15.0 and trans < 0.3), (rot, trans)
        # Rejected by one of the checks of an answer (here: degenerate), not for want of one.
        assert result.accepted or result.reason.split(':')[0] in (
            'degenerate', 'ambiguous', 'low_fitness', 'free_space_violation'), result.reason


@needs_data
def test_tracking_from_the_answer_itself_stays_on_it(demo_pair):
    """The last pose fed back as the guess (what the node's tracking does): the wide gates of a
    guess's refinement alone pulled it 0.4 m off on this pair and the frame fell back to the
    chain; the guess refined at the answer's own gate as well keeps it."""
    src, tgt, _ = demo_pair
    answer = Registrar().register(src, tgt)
    assert answer.accepted
    tracked = Registrar(RegistrarConfig().replace(**{'prior.mode': 'track'})).register(
        src, tgt, init_T_target_source=answer.T_target_source)
    assert tracked.accepted and tracked.info.get('track'), tracked.reason
    rot, trans = relative_motion(tracked.T_target_source, answer.T_target_source)
    assert rot < 0.1 and trans < 0.01, (rot, trans)


def test_gravity_in_any_unit_and_heights_within_reach():
    """A raw accelerometer reading in any unit is a direction (only a zero vector is not);
    a camera height beyond any frame on Earth is refused, as a guess that far is."""
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-2, 2, (3000, 3)).astype(np.float32)
    registrar = Registrar()
    tiny = registrar.register(cloud, cloud, gravity_source=[0.0, 0.0, -1e-10])
    unit = registrar.register(cloud, cloud, gravity_source=[0.0, 0.0, -1.0])
    np.testing.assert_array_equal(tiny.T_target_source, unit.T_target_source)
    with pytest.raises(InputError, match='non-zero'):
        registrar.register(cloud, cloud, gravity_source=[0.0, 0.0, 0.0])
    with pytest.raises(InputError, match='source_height is 1e\\+300 m'):
        registrar.register(cloud, cloud, gravity_source=[0.0, 0.0, -1.0], source_height=1e300)


def test_replace_names_what_it_refuses_and_seeds_fit_a_ros_integer():
    with pytest.raises(ConfigError, match='range gate and device included'):
        Registrar().replace(**{'pyramid.max_range': 2.0})
    with pytest.raises(ConfigError, match='seed must be <='):
        RegistrarConfig().replace(seed=2 ** 63)
    assert RegistrarConfig().replace(seed=2 ** 63 - 1).seed == 2 ** 63 - 1


def test_a_result_carries_its_alternatives_read_only_and_in_its_json():
    turned = np.diag([-1.0, -1.0, 1.0, 1.0])
    fields = dict(T_target_source=np.eye(4), fitness=0.5, inlier_rmse=0.01,
                  correspondence_set=np.zeros((0, 2), np.int64),
                  source_points=np.zeros((0, 3), np.float32),
                  target_points=np.zeros((0, 3), np.float32), inlier_mask=np.zeros(0, bool),
                  num_hypotheses=1, score=0.5, accepted=False, reason='ambiguous')
    plain = RegistrationResult(**fields)
    assert plain.alternatives.shape == (0, 4, 4) and plain.alternative_scores.shape == (0,)
    assert 'alternatives' not in repr(plain)
    assert plain.to_dict()['alternatives'] == []
    result = RegistrationResult(**fields, alternatives=turned[None],
                                alternative_scores=np.array([0.9]))
    assert 'alternatives=1, ' in repr(result)
    for array in (result.alternatives, result.alternative_scores):
        with pytest.raises(ValueError):
            array.setflags(write=True)
    assert result.to_dict()['alternatives'] == [{'T_target_source': turned.tolist(),
                                                 'score': 0.9}]
    clone = pickle.loads(pickle.dumps(result))
    np.testing.assert_array_equal(clone.alternatives, result.alternatives)
    assert not clone.alternatives.flags.writeable
    with pytest.raises(ValueError, match='1 alternatives but 2'):
        RegistrationResult(**fields, alternatives=turned[None],
                           alternative_scores=np.array([0.9, 0.8]))
