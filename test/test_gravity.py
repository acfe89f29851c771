"""Gravity-aware registration: the yaw-only fit, the vertical TRIM and the registrar's use."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core import InputError, Registrar, RegistrarConfig
from cross_pcr_ros.core.errors import RegistrationError
from cross_pcr_ros.core.geometry import (align_vectors, axis_angle_matrix, relative_motion,
                                         weighted_kabsch)
from cross_pcr_ros.core.matching import trim_distance
from cross_pcr_ros.data.synthetic import make_well_posed_pair

UP = np.array([0.0, 0.0, 1.0])


def test_align_vectors_turns_a_onto_b_by_the_smallest_angle():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        R = align_vectors(a, b)
        assert np.allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        angle = np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b),
                                             -1, 1)))
        assert np.degrees(Rotation.from_matrix(R).magnitude()) == pytest.approx(angle, abs=1e-6)
    R = align_vectors(UP, -UP)
    assert np.allclose(R @ UP, -UP)
    with pytest.raises(InputError):
        align_vectors(np.zeros(3), UP)


def test_axis_fit_recovers_a_yaw_and_matches_a_brute_force_search():
    rng = np.random.default_rng(1)
    P = rng.normal(size=(50, 3))
    R_true = axis_angle_matrix(UP, 0.7)
    Q = P @ R_true.T + [1.0, -2.0, 0.5]
    T = weighted_kabsch(P, Q, axis=UP)
    assert np.allclose(T[:3, :3], R_true, atol=1e-9)
    assert np.allclose(T[:3, 3], [1.0, -2.0, 0.5], atol=1e-9)
    # A tilted motion with noise: the fit is the best turn about UP (checked on a fine grid).
    R_tilted = Rotation.from_euler('zx', [40, 8], degrees=True).as_matrix()
    Q = P @ R_tilted.T + rng.normal(0, 0.05, P.shape)
    w = rng.uniform(0.1, 1.0, len(P))
    T = weighted_kabsch(P, Q, w, axis=UP)
    assert np.allclose(T[:3, :3] @ UP, UP, atol=1e-9)

    def cost(R):
        pc = P - np.average(P, axis=0, weights=w)
        qc = Q - np.average(Q, axis=0, weights=w)
        return np.sum(w * np.sum((pc @ R.T - qc) ** 2, axis=1))

    grid = np.radians(np.arange(-180, 180, 0.01))
    best = min(grid, key=lambda t: cost(axis_angle_matrix(UP, t)))
    assert cost(T[:3, :3]) <= cost(axis_angle_matrix(UP, best)) + 1e-9


def test_vertical_trim_rejects_pairs_a_tilt_would_need():
    rng = np.random.default_rng(2)
    p = rng.uniform(-2, 2, (30, 3)).astype(np.float32)
    yaw = axis_angle_matrix(UP, 1.1)
    q_yaw = (p @ yaw.T + [0.3, 0.1, -0.2]).astype(np.float32)
    tilt = Rotation.from_euler('x', 30, degrees=True).as_matrix()
    q_tilt = (p @ tilt.T).astype(np.float32)
    # Any rigid motion keeps lengths: plain TRIM is zero for both.
    # (float32 distances: about 1e-3 m of round-off, against sigma = 0.1 m in use)
    assert trim_distance(p, q_tilt, p, q_tilt).max() < 5e-3
    # Turns about the vertical keep horizontal lengths and height differences too; tilts do not.
    assert trim_distance(p, q_yaw, p, q_yaw, up=UP).max() < 5e-3
    assert trim_distance(p, q_tilt, p, q_tilt, up=UP).max() > 0.5


@pytest.mark.parametrize('up', [UP, np.array([0.6, 0.0, -0.8])])
def test_vertical_trim_matches_brute_force(up):
    """TRIM given gravity against a double loop: per pair of matches, the difference of their
    horizontal lengths and of their height differences, combined as sqrt(dh^2 + dz^2)."""
    rng = np.random.default_rng(4)
    a_s, a_t, b_s, b_t = (rng.normal(scale=2.0, size=(n, 3)) for n in (6, 6, 8, 8))

    def parts(x, y):
        d = x - y
        height = float(d @ up)
        return np.linalg.norm(d - height * up), height

    ref = np.empty((6, 8))
    for i in range(6):
        for j in range(8):
            (hs, zs), (ht, zt) = parts(a_s[i], b_s[j]), parts(a_t[i], b_t[j])
            ref[i, j] = np.hypot(hs - ht, zs - zt)
    np.testing.assert_allclose(trim_distance(a_s, a_t, b_s, b_t, up=up), ref, atol=2e-4)


def test_icp_about_an_axis_keeps_the_tilt_and_fits_yaw_and_translation():
    from scipy.spatial import cKDTree

    from cross_pcr_ros.core import estimation
    from cross_pcr_ros.core.geometry import transform_points
    from cross_pcr_ros.core.pointcloud import estimate_normals

    rng = np.random.default_rng(8)

    def room(n=6000):
        # Floor and three walls of a 2 x 3 m room, 2.5 m high.
        p = rng.uniform([0, 0, 0], [2, 3, 2.5], (n, 3))
        face = rng.integers(0, 4, n)
        p[face == 0, 2] = 0.0
        p[face == 1, 0] = 0.0
        p[face == 2, 1] = 0.0
        p[face == 3, 0] = 2.0
        return p.astype(np.float32)

    tgt = room()
    normals, _ = estimate_normals(tgt, 0.15)
    T_true = np.eye(4)
    T_true[:3, :3] = axis_angle_matrix(UP, 0.6)
    T_true[:3, 3] = [0.3, -0.2, 0.05]
    src = transform_points(np.linalg.inv(T_true), room()).astype(np.float32)
    start = T_true.copy()
    start[:3, :3] = axis_angle_matrix(UP, 0.04) @ T_true[:3, :3]
    start[:3, 3] += [0.06, -0.05, 0.03]
    tree = cKDTree(tgt)
    est = estimation.point_to_plane_icp(start, src, tree, tgt, normals, max_distance=0.3,
                                        iterations=40, axis=UP)
    rot, trans = relative_motion(est, T_true)
    assert rot < 0.3 and trans < 0.01
    # From a start tilted by 2 deg the constrained fit keeps exactly that tilt (mapped up
    # directions make the same angle with the axis), while the free fit removes it.
    tilted = start.copy()
    tilted[:3, :3] = Rotation.from_euler('x', 2, degrees=True).as_matrix() @ start[:3, :3]
    up_src = T_true[:3, :3].T @ UP

    def tilt(T):
        return np.degrees(np.arccos(np.clip(T[:3, :3] @ up_src @ UP, -1, 1)))

    kept = estimation.point_to_plane_icp(tilted, src, tree, tgt, normals, max_distance=0.3,
                                         iterations=40, axis=UP)
    free = estimation.point_to_plane_icp(tilted, src, tree, tgt, normals, max_distance=0.3,
                                         iterations=40)
    assert tilt(kept) == pytest.approx(tilt(tilted), abs=1e-6) and tilt(tilted) > 1.9
    assert tilt(free) < 0.3


@pytest.fixture(scope='module')
def pair():
    return make_well_posed_pair(1)


def test_registrar_uses_gravity_and_checks_the_answer_against_it(pair):
    gt = pair.T_target_source
    down_in_camera = gt[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    registrar = Registrar(RegistrarConfig())
    result = registrar.register(pair.source, pair.target, gravity_source=down_in_camera)
    rot, trans = relative_motion(result.T_target_source, gt)
    assert rot < 2.0 and trans < 0.05, result
    assert result.info['gravity_tilt_deg'] < 1.0
    # Refined without gravity, the answer stays within a degree of it: the data agree.
    assert result.info['free_tilt_deg'] < 1.5 and result.accepted, result.reason
    # A gravity 10 deg off (an IMU mounted askew): the answer held upright to it fits well
    # enough to pass every other check, 10 deg off the truth; it was accepted. The clouds
    # alone turn it back by the error, which the check reads.
    askew = Rotation.from_euler('x', 10, degrees=True).as_matrix() @ down_in_camera
    off = registrar.register(pair.source, pair.target, gravity_source=askew)
    assert not off.accepted and off.reason.startswith('gravity: the clouds tilt'), off.reason
    assert off.info['free_tilt_deg'] == pytest.approx(10.0, abs=1.5)
    assert off.info['free_fitness'] > off.info['upright_fitness']   # the clouds prefer it
    # A gravity 40 deg off: no answer that agrees with it fits, so none is accepted as such.
    wrong = Rotation.from_euler('x', 40, degrees=True).as_matrix() @ down_in_camera
    bad = registrar.register(pair.source, pair.target, gravity_source=wrong)
    assert not bad.accepted
    with pytest.raises(InputError, match='gravity_source'):
        registrar.register(pair.source, pair.target, gravity_source=[0.0, 0.0, 0.0])
    with pytest.raises(InputError, match='gravity_source'):
        registrar.register(pair.source, pair.target, gravity_source=[np.nan, 0.0, 1.0])
    # text and booleans are not numbers (numpy would read '-1' and True as -1.0 and 1.0)
    for text in (['0', '0', '-1'], [False, False, True], [0, 0, True]):
        with pytest.raises(InputError, match='gravity_source must be a finite non-zero '
                                             '3-vector of numbers'):
            registrar.register(pair.source, pair.target, gravity_source=text)


def test_a_tilt_that_fits_worse_than_upright_is_no_evidence_against_gravity(pair, monkeypatch):
    """A right answer was rejected as `gravity` because its free refinement wandered 30 deg
    along what the view leaves loose, fitting worse than the answer held upright (a benchmark
    view given gravity and its height). Here the free refinement is made to wander so."""
    gt = pair.T_target_source
    down_in_camera = gt[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    registrar = Registrar(RegistrarConfig())
    refine = registrar._refine
    wandered = []

    def wandering(src, tgt, T, *, iterations, gravity=None, points=None, **kwargs):
        out = refine(src, tgt, T, iterations=iterations, gravity=gravity, points=points,
                     **kwargs)
        if gravity is None and points is None and np.ndim(T) == 2:
            # the free final refinement: turned 30 deg about a horizontal axis at the camera
            turn = np.eye(4)
            turn[:3, :3] = Rotation.from_euler('x', 30, degrees=True).as_matrix()
            turn[:3, 3] = out[:3, 3] - turn[:3, :3] @ out[:3, 3]
            wandered.append(1)
            return turn @ out
        return out

    monkeypatch.setattr(registrar, '_refine', wandering)
    result = registrar.register(pair.source, pair.target, gravity_source=down_in_camera)
    rot, trans = relative_motion(result.T_target_source, gt)
    assert wandered and rot < 2.0 and trans < 0.05
    assert result.info['free_tilt_deg'] == pytest.approx(30.0, abs=1.5)
    assert result.info['free_fitness'] < result.info['upright_fitness']
    assert result.accepted, result.reason


def test_a_tilt_that_fits_only_as_well_as_upright_is_no_evidence_against_gravity(pair):
    """At a coarse voxel the fitness saturates: the free refinement drifts 12 deg and both
    poses fit 1.0. The tie counted against the gravity, and a right answer given the exact
    gravity was rejected as 'the gravity given may be off'."""
    gt = pair.T_target_source
    down_in_camera = gt[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    registrar = Registrar(RegistrarConfig().replace(**{'pyramid.voxel_size': 0.2,
                                                       'prior.mode': 'track'}))
    result = registrar.register(pair.source, pair.target, gravity_source=down_in_camera,
                                init_T_target_source=gt)
    assert result.info['free_tilt_deg'] > registrar.config.gravity.tolerance
    assert result.info['free_fitness'] == result.info['upright_fitness']
    rot, trans = relative_motion(result.T_target_source, gt)
    assert rot < 1.0 and trans < 0.1
    assert result.accepted, result.reason


def test_the_sign_check_rejects_an_answer_that_the_negated_gravity_beats(pair):
    """A gravity pointing up (an accelerometer's reading passed as is) gave an answer upside
    down that passed every check; gravity.check_sign registers again with it negated."""
    gt = pair.T_target_source
    down_in_camera = gt[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    plain = Registrar(RegistrarConfig())
    upside_down = plain.register(pair.source, pair.target, gravity_source=-down_in_camera)
    rot, _ = relative_motion(upside_down.T_target_source, gt)
    assert upside_down.accepted and rot > 170   # the failure the check is for
    checking = plain.replace(**{'gravity.check_sign': True})
    caught = checking.register(pair.source, pair.target, gravity_source=-down_in_camera)
    assert not caught.accepted and 'gravity.check_sign' in caught.reason, caught.reason
    assert caught.info['negated_accepted'] and caught.info['negated_fitness'] > caught.fitness
    # The right gravity: the negated one fits worse, and the answer stands as without the check.
    right = checking.register(pair.source, pair.target, gravity_source=down_in_camera)
    alone = plain.register(pair.source, pair.target, gravity_source=down_in_camera)
    assert right.accepted and right.info['negated_fitness'] < right.fitness
    np.testing.assert_array_equal(right.T_target_source, alone.T_target_source)
    assert right.timings_ms['gravity_sign'] > 0 and 'gravity_sign' not in alone.timings_ms
    # A second registration that fails leaves the answer as its checks left it, and says so.
    def failing(*args, **kwargs):
        raise RegistrationError('descriptors are not finite')

    failed = checking.replace()
    real = failed._match_and_estimate
    calls = []

    def first_only(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs) if len(calls) == 1 else failing()

    failed._match_and_estimate = first_only
    kept = failed.register(pair.source, pair.target, gravity_source=down_in_camera)
    assert kept.accepted and kept.info['negated_error'] == 'descriptors are not finite'
    np.testing.assert_array_equal(kept.T_target_source, alone.T_target_source)
    # A guess skips it (the negated gravity would contradict the guess's own tilt).
    guessed = checking.register(pair.source, pair.target, gravity_source=down_in_camera,
                                init_T_target_source=gt)
    assert 'negated_fitness' not in guessed.info


def test_a_guess_half_a_metre_off_is_pulled_in_by_the_wide_schedule(pair):
    """The guess gets gates up to 4x the usual one during re-scoring (GUESS_SCHEDULE)."""
    from cross_pcr_ros.core.registrar import GUESS_SCHEDULE

    registrar = Registrar(RegistrarConfig())
    src, tgt = registrar.prepare(pair.source), registrar.prepare(pair.target)
    guess = pair.T_target_source.copy()
    guess[:3, 3] += [0.35, -0.3, 0.1]  # 0.47 m off
    narrow = registrar._refine(src, tgt, guess, iterations=10, coarse_to_fine=True)
    wide = registrar._refine(src, tgt, guess, iterations=10, schedule=GUESS_SCHEDULE)
    assert relative_motion(narrow, pair.T_target_source)[1] > 0.1
    assert relative_motion(wide, pair.T_target_source)[1] < 0.05


# -- a known height (a camera on a ground robot) --------------------------------------------------
def _box_room(rng, n=6000):
    # Floor, ceiling and three walls of a 2 x 3 m room, 2.5 m high, plus a 0.7 m table top.
    p = rng.uniform([0, 0, 0], [2, 3, 2.5], (n, 3))
    face = rng.integers(0, 6, n)
    p[face == 0, 2] = 0.0
    p[face == 1, 0] = 0.0
    p[face == 2, 1] = 0.0
    p[face == 3, 0] = 2.0
    p[face == 4, 2] = 2.5
    table = face == 5
    p[table] = rng.uniform([0.4, 0.5, 0.7], [1.2, 1.3, 0.7], (int(table.sum()), 3))
    return p.astype(np.float32)


def test_icp_at_a_known_height_keeps_it_exactly_and_fits_yaw_and_the_horizontal_shift():
    from scipy.spatial import cKDTree

    from cross_pcr_ros.core import estimation
    from cross_pcr_ros.core.geometry import transform_points
    from cross_pcr_ros.core.pointcloud import estimate_normals

    rng = np.random.default_rng(9)
    tgt = _box_room(rng)
    normals, _ = estimate_normals(tgt, 0.15)
    T_true = np.eye(4)
    T_true[:3, :3] = axis_angle_matrix(UP, 0.6) @ Rotation.from_euler(
        'x', -100, degrees=True).as_matrix()  # a camera looking sideways, like an optical frame
    T_true[:3, 3] = [0.9, 1.4, 1.25]
    src = transform_points(np.linalg.inv(T_true), _box_room(rng)).astype(np.float32)
    start = T_true.copy()
    start[:3, :3] = axis_angle_matrix(UP, 0.05) @ T_true[:3, :3]
    start[:3, 3] += [0.07, -0.06, 0.2]  # 0.2 m too high
    tree = cKDTree(tgt)
    est = estimation.point_to_plane_icp(start, src, tree, tgt, normals, max_distance=0.3,
                                        iterations=40, axis=UP, height=1.25)
    assert est[2, 3] == pytest.approx(1.25, abs=1e-9)
    rot, trans = relative_motion(est, T_true)
    assert rot < 0.3 and trans < 0.01
    # Held at a wrong height the fit stays there: the height is a constraint, not a start.
    off = estimation.point_to_plane_icp(start, src, tree, tgt, normals, max_distance=0.3,
                                        iterations=40, axis=UP, height=1.45)
    assert off[2, 3] == pytest.approx(1.45, abs=1e-9)
    # The tilt is kept as with the axis alone.
    assert np.allclose(est[:3, :3] @ (start[:3, :3].T @ UP), UP, atol=1e-9)
    with pytest.raises(ValueError, match='height needs axis'):
        estimation.point_to_plane_icp(start, src, tree, tgt, normals, max_distance=0.3,
                                      height=1.25)


def test_search_at_a_known_height_keeps_only_translations_that_reach_it():
    from cross_pcr_ros.core.correlative import yaw_translation_search
    from cross_pcr_ros.core.geometry import transform_points

    rng = np.random.default_rng(10)
    tgt = _box_room(rng, 8000)
    T_true = np.eye(4)
    T_true[:3, :3] = axis_angle_matrix(UP, 1.0)
    T_true[:3, 3] = [0.9, 1.4, 1.25]
    src = transform_points(np.linalg.inv(T_true), _box_room(rng, 4000))
    free, _ = yaw_translation_search(src, tgt, up=UP, cell=0.1, yaw_steps=36)
    held, scores = yaw_translation_search(src, tgt, up=UP, cell=0.1, yaw_steps=36,
                                          height=1.25, height_tolerance=0.05)
    assert len(held) and np.all(np.abs(held[:, 2, 3] - 1.25) <= 0.05 + 0.1 + 1e-9)
    assert np.all(np.diff(scores) <= 0)
    rot, trans = relative_motion(held[0], T_true)
    assert rot < 6.0 and trans < 0.2
    # Asked for half a metre higher, every pose is there, where the free search has none.
    high, _ = yaw_translation_search(src, tgt, up=UP, cell=0.1, yaw_steps=36, height=1.75,
                                     height_tolerance=0.05)
    assert len(high) and np.all(np.abs(high[:, 2, 3] - 1.75) <= 0.05 + 0.1 + 1e-9)
    assert np.abs(free[:, 2, 3] - 1.75).min() > 0.3
    # No translation of the grid puts the source origin 20 m up.
    none, none_scores = yaw_translation_search(src, tgt, up=UP, cell=0.1, yaw_steps=36,
                                               height=20.0, height_tolerance=0.05)
    assert none.shape == (0, 4, 4) and none_scores.shape == (0,)


def test_registrar_at_a_known_height(pair):
    gt = pair.T_target_source
    down_in_camera = gt[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    registrar = Registrar(RegistrarConfig())
    height = float(gt[2, 3]) + 0.02  # the mount height, 2 cm off
    result = registrar.register(pair.source, pair.target, gravity_source=down_in_camera,
                                source_height=height)
    assert result.accepted, result.reason
    rot, trans = relative_motion(result.T_target_source, gt)
    assert rot < 2.0 and trans < 0.05, result
    assert result.info['height_error'] <= registrar.config.gravity.height_tolerance
    # The height is a constraint the caller vouches for: given half a metre too high, the
    # answer is held there (within the tolerance) rather than at the truth.
    tolerance = registrar.config.gravity.height_tolerance
    for offset in (0.3, 0.5):
        held = registrar.register(pair.source, pair.target, gravity_source=down_in_camera,
                                  source_height=height + offset)
        assert abs(held.T_target_source[2, 3] - (height + offset)) <= tolerance + 1e-9
        assert held.info['height_error'] <= tolerance + 1e-9
    with pytest.raises(InputError, match='source_height needs gravity_source'):
        registrar.register(pair.source, pair.target, source_height=height)
    for bad in (float('nan'), 'high', True, '1.5', [1.5]):
        with pytest.raises(InputError, match='source_height must be a finite number'):
            registrar.register(pair.source, pair.target, gravity_source=down_in_camera,
                               source_height=bad)
