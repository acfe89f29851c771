"""The correlative turn-and-translation search, and the ambiguity check that uses it."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core import InputError, Registrar, RegistrarConfig
from cross_pcr_ros.core import correlative as correlative_module
from cross_pcr_ros.core.correlative import yaw_translation_search
from cross_pcr_ros.core.geometry import relative_motion, transform_points


def plane(rng, origin, u, v, n):
    """n random points on the parallelogram origin + a u + b v, a, b in [0, 1)."""
    a, b = rng.random((2, n, 1))
    return origin + a * np.asarray(u, float) + b * np.asarray(v, float)


def asymmetric_corner(rng):
    """Floor, two walls and a box off-centre: one pose fits, no turn of it does. [m]"""
    parts = [plane(rng, [0, 0, 0], [5, 0, 0], [0, 4, 0], 6000),
             plane(rng, [0, 0, 0], [5, 0, 0], [0, 0, 2.5], 3000),
             plane(rng, [0, 0, 0], [0, 4, 0], [0, 0, 2.5], 2500),
             plane(rng, [3, 1, 0], [0.8, 0, 0], [0, 0, 1.0], 500),
             plane(rng, [3, 1, 1.0], [0.8, 0, 0], [0, 0.5, 0], 300),
             plane(rng, [3, 1.5, 0], [0.8, 0, 0], [0, 0, 1.0], 500)]
    return np.concatenate(parts)


def pose(yaw_deg, t, up_rotation=np.eye(3)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('z', yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    # Conjugate by the frame change so that the turn is about up_rotation @ z.
    C = np.eye(4)
    C[:3, :3] = up_rotation
    return C @ T @ np.linalg.inv(C)


@pytest.mark.parametrize('tilted', [False, True])
def test_search_finds_a_known_turn_and_translation(tilted):
    rng = np.random.default_rng(0)
    scene = asymmetric_corner(rng)
    R_up = (Rotation.from_rotvec([0.4, -0.3, 0.2]).as_matrix() if tilted else np.eye(3))
    target = scene @ R_up.T
    up = R_up @ np.array([0.0, 0.0, 1.0])
    gt = pose(57.0, [0.7, -1.3, 0.2], R_up)
    # The source: a part of the scene around the box, in its own frame.
    part = target[np.linalg.norm(scene[:, :2] - [3.2, 1.2], axis=1) < 2.5]
    source = transform_points(np.linalg.inv(gt), part)
    poses, scores = yaw_translation_search(source, target, up=up, cell=0.1, yaw_steps=120)
    assert poses.shape[1:] == (4, 4) and scores.shape == (len(poses),)
    assert np.all(np.diff(scores) <= 1e-9) and 0.0 < scores[0] <= 1.0
    rot, trans = relative_motion(poses[0], gt)
    # Within half a yaw step (1.5 deg) and about a cell.
    assert rot < 2.0 and trans < 0.2, (rot, trans)
    # Every returned pose keeps up: it turns about up only.
    np.testing.assert_allclose(poses[:, :3, :3] @ up, np.broadcast_to(up, (len(poses), 3)),
                               atol=1e-9)
    # The truth lands nearly all source points on the target's cells.
    assert scores[0] > 0.9


def test_search_scores_are_the_likelihood_field_at_the_returned_poses():
    """Each returned score, recomputed by brute force: every source point moved by the pose,
    binned on the target's grid (a cell below the target's corner), scores exp(-d^2 / 2) with d
    the distance in cells to the nearest occupied target cell; the mean over the points."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(7)
    target = asymmetric_corner(rng)
    gt = pose(33.0, [0.4, -0.6, 0.0])
    part = target[np.linalg.norm(target[:, :2] - [3.2, 1.2], axis=1) < 1.8]
    source = transform_points(np.linalg.inv(gt), part[::3])
    cell = 0.25
    poses, scores = yaw_translation_search(source, target, up=np.array([0.0, 0.0, 1.0]),
                                           cell=cell, yaw_steps=36, peaks_per_yaw=2)
    corner = target.min(axis=0) - cell
    top = np.ceil((target.max(axis=0) - target.min(axis=0)) / cell).astype(int) + 2  # last cell
    occupied = np.unique(np.floor((target - corner) / cell).astype(int), axis=0)
    tree = cKDTree(occupied)
    checked = 0
    for T, score in zip(poses[:20], scores[:20]):
        cells = np.floor((transform_points(T, source) - corner) / cell).astype(int)
        if (cells < 0).any() or (cells > top).any():
            continue   # a point off the target's grid scores 0 there: not this reference
        d, _ = tree.query(cells)
        # (1e-4: a point within rounding of a cell border may bin into the next cell here.)
        assert score == pytest.approx(np.mean(np.exp(-0.5 * d ** 2)), abs=1e-4)
        checked += 1
    assert checked >= 5


def test_a_stray_source_point_far_out_does_not_coarsen_the_search():
    """One invalid return kilometres away neither sizes the grid nor changes the poses."""
    rng = np.random.default_rng(0)
    scene = asymmetric_corner(rng)
    gt = pose(57.0, [0.7, -1.3, 0.2])
    part = scene[np.linalg.norm(scene[:, :2] - [3.2, 1.2], axis=1) < 2.5]
    source = transform_points(np.linalg.inv(gt), part)
    up = np.array([0.0, 0.0, 1.0])
    clean, clean_scores = yaw_translation_search(source, scene, up=up, cell=0.1, yaw_steps=120,
                                                 max_cells=2_000_000)
    stray = np.vstack([source, [[2000.0, 0.0, 0.0]]])
    poses, scores = yaw_translation_search(stray, scene, up=up, cell=0.1, yaw_steps=120,
                                           max_cells=2_000_000)
    np.testing.assert_allclose(poses, clean, atol=1e-9)
    np.testing.assert_allclose(scores, clean_scores)
    rot, trans = relative_motion(poses[0], gt)
    assert rot < 2.0 and trans < 0.2, (rot, trans)
    # The same in the target (a map with an invalid return): the poses do not change.
    for far in ([60.0, 60.0, 20.0], [1e6, 0.0, 0.0]):
        stray_map = np.vstack([scene, [far]])
        poses, scores = yaw_translation_search(source, stray_map, up=up, cell=0.1,
                                               yaw_steps=120, max_cells=2_000_000)
        np.testing.assert_allclose(poses, clean, atol=1e-9)
        np.testing.assert_allclose(scores, clean_scores)


def test_search_grid_cap_coarsens_the_cell_and_still_finds_the_pose():
    rng = np.random.default_rng(1)
    target = asymmetric_corner(rng)
    gt = pose(-100.0, [0.3, 0.4, 0.0])
    part = target[np.linalg.norm(target[:, :2] - [3.2, 1.2], axis=1) < 2.5]
    source = transform_points(np.linalg.inv(gt), part)
    poses, _ = yaw_translation_search(source, target, up=[0, 0, 1], cell=0.02, yaw_steps=72,
                                      max_cells=300_000)
    rot, trans = relative_motion(poses[0], gt)
    assert rot < 3.0 and trans < 0.35, (rot, trans)


@pytest.mark.parametrize('tilted', [False, True])
def test_with_normals_a_point_scores_only_on_surfaces_of_its_orientation(tilted):
    """A wall patch fits two places of the target equally by position, but only one by surface
    orientation (the other's points are given normals of a wall turned by 90 degrees): the
    plain correlation cannot tell them apart, the one split by orientation can."""
    rng = np.random.default_rng(3)
    tilt = (Rotation.from_euler('xy', [25.0, -40.0], degrees=True).as_matrix() if tilted
            else np.eye(3))
    patch = plane(rng, [0, 0, 0.5], [0, 1.0, 0], [0, 0, 1.0], 800)
    floor = plane(rng, [-4, -4, 0], [9, 0, 0], [0, 9, 0], 3000)
    real = patch + [3.0, 2.0, 0.0]
    decoy = patch + [-2.0, -3.0, 0.0]
    target = np.concatenate([floor, real, decoy]) @ tilt.T
    normals = np.concatenate([np.tile([0, 0, 1.0], (len(floor), 1)),
                              np.tile([1.0, 0, 0], (len(real), 1)),
                              np.tile([0, 1.0, 0], (len(decoy), 1))]) @ tilt.T
    source = patch - [0.0, 0.5, 1.0]  # the patch about its centre, facing x
    source_normals = np.tile([1.0, 0, 0], (len(source), 1))
    up = tilt @ [0, 0, 1.0]
    common = dict(source=source @ tilt.T, target=target, up=up, cell=0.1, yaw_steps=36)

    # Within 0.35 m: along the wall only the patch's edges hold it (the places are 7 m apart).
    def landing(poses):  # where each pose puts the patch's centre, in the untilted frame
        return poses[:, :3, 3] @ tilt

    poses, scores = yaw_translation_search(**common)
    centres = landing(poses)
    at_decoy = np.linalg.norm(centres - [-2.0, -2.5, 1.0], axis=1) < 0.35
    at_real = np.linalg.norm(centres - [3.0, 2.5, 1.0], axis=1) < 0.35
    assert at_decoy.any() and at_real.any()
    assert scores[at_decoy].max() > 0.9 * scores[at_real].max()
    poses, scores = yaw_translation_search(**common, source_normals=source_normals @ tilt.T,
                                           target_normals=normals)
    centres = landing(poses)
    assert np.linalg.norm(centres[0] - [3.0, 2.5, 1.0]) < 0.35, centres[0]
    at_decoy = np.linalg.norm(centres - [-2.0, -2.5, 1.0], axis=1) < 0.35
    assert not at_decoy.any() or scores[at_decoy].max() < 0.5 * scores[0]


def test_an_orientation_channel_the_map_lacks_supports_nothing():
    """A map with walls of one direction only (and a floor): a source wall of the other
    direction has no surface of its orientation to land on, wherever it goes."""
    rng = np.random.default_rng(0)
    yz = rng.uniform([0, 0], [10, 3], (3000, 2))
    walls = np.vstack([np.c_[np.zeros(3000), yz], np.c_[np.full(3000, 4.0), yz]])
    floor = np.c_[rng.uniform(0, 4, 3000), rng.uniform(0, 10, 3000), np.zeros(3000)]
    target = np.vstack([walls, floor])
    target_normals = np.vstack([np.tile([1.0, 0, 0], (6000, 1)), np.tile([0, 0, 1.0], (3000, 1))])
    xz = rng.uniform([0, 0], [2, 2], (500, 2))
    source = np.c_[xz[:, 0], np.full(500, 1.0), xz[:, 1]] + [1, 1, 0.5]
    _, scores = yaw_translation_search(source, target, up=np.array([0, 0, 1.0]), cell=0.1,
                                       yaw_steps=1, source_normals=np.tile([0, 1.0, 0], (500, 1)),
                                       target_normals=target_normals)
    assert scores.max() < 1e-6


def test_the_search_peaks_stay_apart_across_the_grid_wrap():
    """A source spanning the map's length peaks at the shift 0 along it, whose neighbour -1
    lies at the far end of the FFT grid: it is one cell away all the same."""
    rng = np.random.default_rng(1)

    def plane(n, axis, value, hi):
        p = rng.uniform(0, hi, (n, 3))
        p[:, axis] = value
        return p

    size = (4.0, 0.6, 2.0)
    target = np.vstack([plane(3000, 2, 0, size), plane(1500, 1, 0, size),
                        plane(1500, 1, size[1], size), plane(300, 0, 0, size),
                        plane(300, 0, size[0], size)])
    source = target[rng.choice(len(target), 2000, replace=False)]
    poses, _ = yaw_translation_search(source, target, up=np.array([0, 0, 1.0]), cell=0.1,
                                      yaw_steps=1, peaks_per_yaw=4)
    t = poses[:, :3, 3]
    gaps = [np.abs(t[i] - t[j]).max() / 0.1 for i in range(len(t)) for j in range(i)]
    assert min(gaps) > 2 - 1e-6, gaps


def test_search_rejects_normals_that_do_not_match_their_points():
    rng = np.random.default_rng(2)
    with pytest.raises(InputError, match='normals'):
        yaw_translation_search(rng.random((50, 3)), rng.random((40, 3)), up=[0, 0, 1],
                               cell=0.1, source_normals=rng.random((49, 3)),
                               target_normals=rng.random((40, 3)))


@pytest.mark.parametrize('kwargs', [dict(source=np.zeros((0, 3))),
                                    dict(target=np.full((5, 3), np.nan)),
                                    dict(cell=0.0), dict(yaw_steps=0)])
def test_search_rejects_bad_input(kwargs):
    rng = np.random.default_rng(2)
    args = dict(source=rng.random((50, 3)), target=rng.random((50, 3)), up=[0, 0, 1], cell=0.1)
    args.update(kwargs)
    with pytest.raises(InputError):
        yaw_translation_search(**args)


def symmetric_room(rng):
    """A 6 x 4 x 3 m room with two equal boxes placed point-symmetrically: a 180 degree turn
    about the vertical through the centre maps it onto itself. [m]"""
    parts = [plane(rng, [0, 0, 0], [6, 0, 0], [0, 4, 0], 12000),
             plane(rng, [0, 0, 0], [6, 0, 0], [0, 0, 3], 5000),
             plane(rng, [0, 4, 0], [6, 0, 0], [0, 0, 3], 5000),
             plane(rng, [0, 0, 0], [0, 4, 0], [0, 0, 3], 4000),
             plane(rng, [6, 0, 0], [0, 4, 0], [0, 0, 3], 4000)]
    box = [plane(rng, [1, 0.6, 0], [1.0, 0, 0], [0, 0, 0.8], 600),
           plane(rng, [1, 0.6, 0.8], [1.0, 0, 0], [0, 0.7, 0], 500),
           plane(rng, [2, 0.6, 0], [0, 0.7, 0], [0, 0, 0.8], 500)]
    box = np.concatenate(box)
    turned = np.array([6.0, 4.0, 0.0]) + box * [-1, -1, 1]
    return np.concatenate(parts + [box, turned])


def test_ambiguity_sees_the_symmetric_alternative_the_search_finds():
    rng = np.random.default_rng(3)
    room = symmetric_room(rng)
    gt = pose(20.0, [0.5, 0.2, 0.0])
    # The source sees one corner and its box; the other corner looks the same.
    part = room[np.linalg.norm(room[:, :2] - [1.4, 0.9], axis=1) < 2.0]
    source = transform_points(np.linalg.inv(gt), part).astype(np.float32)
    base = RegistrarConfig().replace(**{'acceptance.free_space_check': False})
    gravity = np.linalg.inv(gt)[:3, :3] @ np.array([0.0, 0.0, -1.0])
    result = Registrar(base).register(source, room.astype(np.float32),
                                      init_T_target_source=gt, gravity_source=gravity)
    # The guess competes, so the answer is the truth or its mirror; either way the check must
    # see the other one and refuse to choose.
    assert result.info['ambiguity'] >= 0.9, result.info
    assert not result.accepted and result.reason.startswith('ambiguous'), result.reason
    assert 'search' in result.timings_ms
    # The truth and its mirror are the answer and an alternative (one way or the other), the
    # best alternative the rival the check measured.
    mirror = np.diag([-1.0, -1.0, 1.0, 1.0])
    mirror[:2, 3] = [6.0, 4.0]
    mirror = mirror @ gt
    poses = np.concatenate([result.T_target_source[None], result.alternatives])
    for expected in (gt, mirror):
        rot, trans = relative_motion(expected[None], poses)
        assert np.any((rot < 3.0) & (trans < 0.15)), (rot, trans)
    assert result.alternatives.shape[1:] == (4, 4) and not result.alternatives.flags.writeable
    assert result.alternative_scores[0] == pytest.approx(result.info['ambiguity'])
    assert np.all(np.diff(result.alternative_scores) <= 0)
    # A map far from its origin (prepared about a local one): the same poses, moved with it.
    offset = np.array([5.0e5, 5.0e6, 300.0])
    far = Registrar(base).register(source, room + offset, init_T_target_source=gt + np.pad(
        offset[:, None], ((0, 1), (3, 0))), gravity_source=gravity)
    # (The best alternative, the mirror: weaker ones may refine elsewhere as rounding moves.)
    assert len(far.alternatives) and far.reason.startswith('ambiguous'), far.reason
    moved = result.alternatives[0].copy()
    moved[:3, 3] += offset
    rot, trans = relative_motion(far.alternatives[0], moved)
    assert rot < 0.5 and trans < 0.02, (rot, trans)
    # Switched off, nothing in the chain proposes the mirror here: accepted, blind to it.
    off = base.replace(**{'search.enabled': False})
    plain = Registrar(off).register(source, room.astype(np.float32), init_T_target_source=gt,
                                    gravity_source=gravity)
    assert 'search' not in plain.timings_ms
    assert plain.accepted and plain.info['ambiguity'] < 0.75, (plain.reason, plain.info)
    rot, trans = relative_motion(plain.T_target_source, gt)
    assert rot < 2.0 and trans < 0.1


def test_surface_fitness_matches_a_brute_force_reference():
    from scipy.spatial import cKDTree

    from cross_pcr_ros.core.estimation import surface_fitness
    rng = np.random.default_rng(4)
    target = rng.random((400, 3)) * [4, 4, 0.2]
    t_normals = rng.normal(size=(400, 3)) + [0, 0, 3]
    t_normals /= np.linalg.norm(t_normals, axis=1, keepdims=True)
    source = rng.random((300, 3)) * [4, 4, 0.3]
    s_normals = rng.normal(size=(300, 3)) + [0, 0, 2]
    s_normals /= np.linalg.norm(s_normals, axis=1, keepdims=True)
    T = pose(7.0, [0.05, -0.03, 0.02])
    radius, distance, angle = 0.3, 0.05, 30.0
    got = surface_fitness(T, source, s_normals, cKDTree(target), t_normals, radius=radius,
                          distance=distance, max_angle_deg=angle)
    on = np.zeros(len(source), dtype=bool)
    for i, (p, n) in enumerate(zip(source, s_normals)):
        q = T[:3, :3] @ p + T[:3, 3]
        d = np.linalg.norm(target - q, axis=1)
        j = int(np.argmin(d))
        if d[j] > radius:
            continue
        on_plane = abs((q - target[j]) @ t_normals[j]) < distance
        same = abs((T[:3, :3] @ n) @ t_normals[j]) > np.cos(np.radians(angle))
        on[i] = on_plane and same
    assert got == pytest.approx(on.mean())
    assert 0 < on.sum() < len(source)
    # Weighted: the weight on a surface over the total weight.
    weights = rng.random(len(source))
    got = surface_fitness(T, source, s_normals, cKDTree(target), t_normals, radius=radius,
                          distance=distance, max_angle_deg=angle, weights=weights)
    assert got == pytest.approx(weights[on].sum() / weights.sum())


@pytest.mark.parametrize('tilted', [False, True])
def test_a_search_winner_without_gravity_needs_a_chain_pose_to_confirm_it(monkeypatch, tilted):
    """Without a measured up, a pose only the search found is rejected as unconfirmed where the
    map is tilted (the search turned about an axis guessed from the map), or everywhere with
    ``acceptance.confirm_search: always``; in a level map it is accepted, and given gravity the
    same pose is never unconfirmed."""
    from cross_pcr_ros.core import registrar as registrar_module
    rng = np.random.default_rng(5)
    # Tilted by 30 deg, no dominant axis of the map lies within 10 deg of its configured z.
    R_map = Rotation.from_rotvec([np.radians(30.0), 0.0, 0.0]).as_matrix() if tilted else np.eye(3)
    level_target = asymmetric_corner(rng)
    target = (level_target @ R_map.T).astype(np.float32)
    M = np.eye(4)
    M[:3, :3] = R_map
    gt = M @ pose(40.0, [0.4, 0.3, 0.0])
    part = level_target[np.linalg.norm(level_target[:, :2] - [1.5, 1.2], axis=1) < 2.5]
    source = transform_points(np.linalg.inv(gt), part @ R_map.T).astype(np.float32)
    # A chain that can only propose a wrong pose, and a search that finds the truth.
    wrong = M @ pose(-90.0, [3.0, -2.0, 0.0]) @ np.linalg.inv(M) @ gt
    monkeypatch.setattr(registrar_module.Registrar, '_dense_stage',
                        lambda self, *args, **kwargs: (wrong[None].copy(),
                                                       np.zeros((0, 2), dtype=np.int64)))
    monkeypatch.setattr(registrar_module.Registrar, '_search',
                        lambda self, src, tgt, subset, normals, planes, best, gravity, info:
                        gt[None].copy())
    base = RegistrarConfig().replace(**{'acceptance.free_space_check': False})
    for confirm in ('tilted', 'always'):
        config = base.replace(**{'acceptance.confirm_search': confirm})
        result = Registrar(config).register(source, target)
        assert result.info.get('winner') == 'search'
        assert result.info['search_confirmed'] is False
        rot, trans = relative_motion(result.T_target_source, gt)
        assert rot < 2.0 and trans < 0.1
        if tilted or confirm == 'always':
            assert not result.accepted and result.reason.startswith('unconfirmed'), result.reason
        else:
            assert result.accepted, result.reason
    if not tilted:
        gravity = np.linalg.inv(gt)[:3, :3] @ np.array([0.0, 0.0, -1.0])
        measured = Registrar(base).register(source, target, gravity_source=gravity)
        assert measured.info.get('winner') == 'search' and 'search_confirmed' not in measured.info
        assert not measured.reason.startswith('unconfirmed')
        rot, trans = relative_motion(measured.T_target_source, gt)
        assert rot < 2.0 and trans < 0.1


def view_of(scene, gt, centre, radius):
    """The points of ``scene`` within ``radius`` of ``centre`` (x, y), in the frame that ``gt``
    maps onto the scene, float32. [m]"""
    part = scene[np.linalg.norm(scene[:, :2] - np.asarray(centre, float), axis=1) < radius]
    return transform_points(np.linalg.inv(gt), part).astype(np.float32)


def prepared_without_free_space(source, scene):
    """A registrar without the free-space check, and both clouds prepared by it."""
    registrar = Registrar(RegistrarConfig().replace(**{'acceptance.free_space_check': False}))
    return registrar, registrar.prepare(source), registrar.prepare(scene)


def test_ambiguity_examines_each_distinct_rival_once(monkeypatch):
    """Copies of one rival (the chain and the search often find the same pose) must not use up
    the refinement budget before a distinct, credible rival is looked at."""
    from cross_pcr_ros.core import estimation
    from cross_pcr_ros.core.registrar import MAX_AMBIGUITY_REFINEMENTS

    rng = np.random.default_rng(5)
    room = symmetric_room(rng).astype(np.float32)
    gt = pose(20.0, [0.5, 0.2, 0.0])
    registrar, src, tgt = prepared_without_free_space(view_of(room, gt, [1.4, 0.9], 2.0), room)
    gravity = registrar._gravity(np.linalg.inv(gt)[:3, :3] @ np.array([0.0, 0.0, -1.0]))
    # The mirror: 180 deg about the vertical through the room centre (3, 2).
    mirror = pose(180.0, [6.0, 4.0, 0.0]) @ gt
    # A rival that tilts the source 30 deg against the gravity given: never credible.
    tilted = gt.copy()
    tilted[:3, :3] = Rotation.from_euler('x', 30, degrees=True).as_matrix() @ gt[:3, :3]
    tilted[:3, 3] += [1.0, 0.0, 0.0]
    refined = []

    def no_refinement(src_, tgt_, T, **kwargs):
        refined.append(T)
        return T

    monkeypatch.setattr(registrar, '_refine', no_refinement)
    poses = np.stack([gt] + [tilted] * (MAX_AMBIGUITY_REFINEMENTS + 1) + [mirror])
    free_space = estimation.FreeSpaceTest(src.dense)
    ambiguity, better, _ = registrar._ambiguity(src, tgt, poses, free_space, gravity)
    # The tilted copies were looked at once, then the mirror, which fits about as well.
    assert len(refined) == 2
    np.testing.assert_allclose(refined[1], mirror)
    assert ambiguity > 0.8
    # The mirror on its own gives the same ratio.
    refined.clear()
    alone, _, _ = registrar._ambiguity(src, tgt, np.stack([gt, mirror]), free_space, gravity)
    assert alone == pytest.approx(ambiguity)


def test_map_normal_eigenvalue_reports_the_planes_the_view_lands_on():
    rng = np.random.default_rng(8)
    corner = asymmetric_corner(rng).astype(np.float32)
    gt = pose(10.0, [0.2, -0.1, 0.0])
    source = transform_points(np.linalg.inv(gt), corner).astype(np.float32)
    registrar = Registrar(RegistrarConfig())
    result = registrar.register(source, corner, init_T_target_source=gt)
    info = result.info
    # The same surfaces on both sides: floor, two walls and a box constrain every direction.
    assert info['map_normal_eigenvalue'] > 0.05
    assert info['map_normal_eigenvalue'] == pytest.approx(info['normal_eigenvalue'], abs=0.03)
    # A view of the floor alone: every normal it lands on is vertical.
    floor = plane(rng, [0, 0, 0], [5, 0, 0], [0, 4, 0], 6000).astype(np.float32)
    flat = registrar.register(transform_points(np.linalg.inv(gt), floor).astype(np.float32),
                              corner, init_T_target_source=gt)
    assert flat.info['map_normal_eigenvalue'] < 0.01
    assert not flat.accepted


def test_search_score_does_not_saturate_in_a_box_room():
    """In a plain room most turns put every source point within a cell of some wall: a score
    that only counts such points ties them all at 1. The likelihood field still ranks the truth
    first, alone, and places it within a cell."""
    from cross_pcr_ros.core.estimation import distinct_order

    rng = np.random.default_rng(4)
    room = np.concatenate([plane(rng, [0, 0, 0], [6, 0, 0], [0, 4, 0], 12000),
                           plane(rng, [0, 0, 0], [6, 0, 0], [0, 0, 3], 5000),
                           plane(rng, [0, 4, 0], [6, 0, 0], [0, 0, 3], 5000),
                           plane(rng, [0, 0, 0], [0, 4, 0], [0, 0, 3], 4000),
                           plane(rng, [6, 0, 0], [0, 4, 0], [0, 0, 3], 4000),
                           plane(rng, [1, 0.6, 0], [0.6, 0, 0], [0, 0, 0.5], 300),
                           plane(rng, [1, 0.6, 0.5], [0.6, 0, 0], [0, 0.4, 0], 200)])
    gt = pose(35.0, [0.4, -0.2, 0.0])
    source = view_of(room, gt, [1.5, 1.2], 2.5)
    cell = 0.2
    poses, scores = yaw_translation_search(source, room, up=[0, 0, 1], cell=cell, yaw_steps=72)
    top = distinct_order(poses, scores, rotation_deg=10.0, translation=0.3, limit=5)
    rot, trans = relative_motion(poses[top[0]], gt)
    assert rot < 3.0 and trans < cell, (rot, trans)
    # Every distinct alternative scores clearly lower.
    assert np.all(scores[top[1:]] < scores[top[0]] - 0.01), scores[top]


def test_a_runner_up_that_scores_higher_than_the_winner_is_returned(monkeypatch):
    """The short re-scoring can prefer a worse pose; refined and scored on every point, the
    better runner-up is handed back as the answer, and the ratio is the old winner's over it."""
    from cross_pcr_ros.core import estimation

    rng = np.random.default_rng(9)
    scene = asymmetric_corner(rng).astype(np.float32)
    gt = pose(25.0, [0.3, 0.1, 0.0])
    registrar, src, tgt = prepared_without_free_space(view_of(scene, gt, [3.2, 1.2], 2.5), scene)
    monkeypatch.setattr(registrar, '_refine', lambda s, t, T, **kwargs: T)
    wrong = pose(0.0, [0.0, 0.0, 0.5]) @ gt  # lifted half a metre off the floor
    free_space = estimation.FreeSpaceTest(src.dense)
    ratio, better, _ = registrar._ambiguity(src, tgt, np.stack([wrong, gt]), free_space)
    assert better is not None and better[0] == 1
    np.testing.assert_allclose(better[1], gt)
    score = registrar._scorer(src, tgt, free_space)
    assert ratio == pytest.approx(score(wrong) / score(gt))
    assert 0.0 <= ratio < 1.0
    # In the usual order nothing is handed back.
    ratio, better, _ = registrar._ambiguity(src, tgt, np.stack([gt, wrong]), free_space)
    assert better is None and ratio == pytest.approx(score(wrong) / score(gt))


def test_a_weak_rival_is_settled_on_the_subset(monkeypatch):
    """With a stride, a rival is refined on the re-scoring subset first; one that scores under
    half of max_ambiguity of the winner there is reported at that ratio without the costly
    refinement on every point, a strong one still gets it."""
    from cross_pcr_ros.core import estimation

    rng = np.random.default_rng(11)
    scene = asymmetric_corner(rng).astype(np.float32)
    gt = pose(25.0, [0.3, 0.1, 0.0])
    registrar, src, tgt = prepared_without_free_space(view_of(scene, gt, [3.2, 1.2], 2.5), scene)
    calls = []

    def no_refinement(src_, tgt_, T, **kwargs):
        calls.append(kwargs.get('points'))
        return T

    monkeypatch.setattr(registrar, '_refine', no_refinement)
    free_space = estimation.FreeSpaceTest(src.dense)
    stride = 4
    subset_score = registrar._scorer(src, tgt, free_space, stride)
    weak = pose(0.0, [1.5, -1.0, 0.8]) @ gt  # lifted and moved: hardly anything lands
    ratio, better, _ = registrar._ambiguity(src, tgt, np.stack([gt, weak]), free_space,
                                         stride=stride)
    assert better is None
    assert ratio == pytest.approx(max(subset_score(weak), 0.0) / subset_score(gt))
    assert ratio < 0.5 * registrar.config.acceptance.max_ambiguity
    assert len(calls) == 1 and len(calls[0]) == len(src.dense[::stride])
    # A strong rival (the mirror pose of a symmetric room) goes on to every point, and the
    # ratio is the one on every point, as without a stride.
    room = symmetric_room(rng).astype(np.float32)
    gt = pose(20.0, [0.5, 0.2, 0.0])
    registrar, src, tgt = prepared_without_free_space(view_of(room, gt, [1.4, 0.9], 2.0), room)
    monkeypatch.setattr(registrar, '_refine', no_refinement)
    mirror = pose(180.0, [6.0, 4.0, 0.0]) @ gt
    free_space = estimation.FreeSpaceTest(src.dense)
    calls.clear()
    ratio, _, _ = registrar._ambiguity(src, tgt, np.stack([gt, mirror]), free_space, stride=stride)
    assert len(calls) == 2 and calls[1] is None
    plain, _, _ = registrar._ambiguity(src, tgt, np.stack([gt, mirror]), free_space)
    assert ratio == pytest.approx(plain) and ratio > 0.8


def test_a_restricting_prior_rules_rivals_out_of_the_ambiguity_check(monkeypatch):
    """In restrict mode a rival outside the prior's radii is no alternative: the answer could
    not be it. The same rival counts when no prior restricts."""
    from cross_pcr_ros.core import estimation

    rng = np.random.default_rng(5)
    room = symmetric_room(rng).astype(np.float32)
    gt = pose(20.0, [0.5, 0.2, 0.0])
    registrar, src, tgt = prepared_without_free_space(view_of(room, gt, [1.4, 0.9], 2.0), room)
    # Scored on the map as it is with and without the prior (the floor counts as filled only
    # without a restricting one, estimation.fill_floor), so that the ratios compare.
    registrar = Registrar(registrar.config.replace(**{'estimation.fill_floor': False}))
    monkeypatch.setattr(registrar, '_refine', lambda s, t, T, **kwargs: T)
    mirror = pose(180.0, [6.0, 4.0, 0.0]) @ gt
    free_space = estimation.FreeSpaceTest(src.dense)
    poses = np.stack([gt, mirror])
    free, _, _ = registrar._ambiguity(src, tgt, poses, free_space)
    assert free > 0.8
    strict = Registrar(registrar.config.replace(**{'prior.mode': 'restrict'}))
    monkeypatch.setattr(strict, '_refine', lambda s, t, T, **kwargs: T)
    restricted, _, _ = strict._ambiguity(src, tgt, poses, free_space, init=gt)
    assert restricted == 0.0
    # A guess between the two (its radii reach both) leaves the rival in.
    both = Registrar(strict.config.replace(**{'prior.translation_radius': 10.0,
                                               'prior.rotation_radius': 180.0}))
    monkeypatch.setattr(both, '_refine', lambda s, t, T, **kwargs: T)
    assert both._ambiguity(src, tgt, poses, free_space, init=gt)[0] == pytest.approx(free)


@pytest.mark.parametrize('with_gravity', [False, True])
def test_gravity_has_its_own_ambiguity_threshold(monkeypatch, with_gravity):
    """A rival at 0.77 of the winner is ambiguous without gravity (max_ambiguity 0.75) and
    acceptable given gravity (max_ambiguity_gravity 0.8); 0.85 is ambiguous either way."""
    rng = np.random.default_rng(8)
    corner = asymmetric_corner(rng).astype(np.float32)
    gt = pose(10.0, [0.2, -0.1, 0.0])
    source = transform_points(np.linalg.inv(gt), corner).astype(np.float32)
    registrar = Registrar(RegistrarConfig())
    acc = registrar.config.acceptance
    assert acc.max_ambiguity < 0.77 < acc.max_ambiguity_gravity < 0.85
    kwargs = {'init_T_target_source': gt}
    if with_gravity:
        kwargs['gravity_source'] = np.linalg.inv(gt)[:3, :3] @ np.array([0.0, 0.0, -1.0])
    target = registrar.prepare(corner)
    for ratio in (0.77, 0.85):
        monkeypatch.setattr(registrar, '_ambiguity', lambda *a, r=ratio, **k: (r, None, []))
        result = registrar.register(source, target, **kwargs)
        ambiguous = ratio >= (acc.max_ambiguity_gravity if with_gravity else acc.max_ambiguity)
        assert result.accepted is not ambiguous, result.reason
        if ambiguous:
            name = 'max_ambiguity_gravity' if with_gravity else 'max_ambiguity'
            assert result.reason.startswith('ambiguous') and f'acceptance.{name} ' in result.reason


def test_max_ambiguity_one_never_rejects_as_ambiguous(monkeypatch):
    """acceptance.max_ambiguity 1 is documented as "never reject as ambiguous": a rival that
    ties the winner (ratio 1.0) must not reject the answer then."""
    rng = np.random.default_rng(8)
    corner = asymmetric_corner(rng).astype(np.float32)
    gt = pose(10.0, [0.2, -0.1, 0.0])
    source = transform_points(np.linalg.inv(gt), corner).astype(np.float32)
    for limit, rejected in ((1.0, False), (0.99, True)):
        registrar = Registrar(RegistrarConfig().replace(**{'acceptance.max_ambiguity': limit}))
        monkeypatch.setattr(registrar, '_ambiguity', lambda *a, **k: (1.0, None, []))
        result = registrar.register(source, corner, init_T_target_source=gt)
        assert result.reason.startswith('ambiguous') is rejected, result.reason


def test_the_weak_rival_shortcut_uses_the_gravity_threshold(monkeypatch):
    """Given gravity the verdict compares with max_ambiguity_gravity: a rival under half of
    max_ambiguity but not under half of max_ambiguity_gravity still gets its full refinement
    (the shortcut must not settle it at its subset ratio by the other threshold)."""
    from cross_pcr_ros.core import estimation

    rng = np.random.default_rng(11)
    scene = asymmetric_corner(rng).astype(np.float32)
    gt = pose(25.0, [0.3, 0.1, 0.0])
    registrar, src, tgt = prepared_without_free_space(view_of(scene, gt, [3.2, 1.2], 2.5), scene)
    free_space = estimation.FreeSpaceTest(src.dense)
    subset_score = registrar._scorer(src, tgt, free_space, 4)
    weak = pose(60.0, [0.3, 0.0, 0.0]) @ gt  # a turn: upright, about a fifth lands
    quick = max(subset_score(weak), 0.0) / subset_score(gt)
    gravity = registrar._gravity(np.linalg.inv(gt)[:3, :3] @ np.array([0.0, 0.0, -1.0]))
    calls = []

    def no_refinement(src_, tgt_, T, **kwargs):
        calls.append(kwargs.get('points'))
        return T
    # Thresholds around the rival's subset ratio: under half of the one, over half of the other.
    for plain, with_gravity, full in ((2.2 * quick, 1.6 * quick, True),
                                      (1.6 * quick, 2.2 * quick, False)):
        config = registrar.config.replace(**{'acceptance.max_ambiguity': min(plain, 1.0),
                                             'acceptance.max_ambiguity_gravity':
                                                 min(with_gravity, 1.0)})
        strict = Registrar(config)
        monkeypatch.setattr(strict, '_refine', no_refinement)
        calls.clear()
        strict._ambiguity(src, tgt, np.stack([gt, weak]), free_space, gravity, stride=4)
        assert (len(calls) == 2) is full, (quick, plain, with_gravity, len(calls))


def test_without_rescoring_the_prior_still_rules_hypotheses_out(monkeypatch):
    """estimation.rescore_top 0 ranks the raw hypotheses by their sparse counts: in restrict
    mode one beyond the prior's radii (kept by the loose pre-filter) may neither win nor count
    as a rival, as on the re-scored path."""
    from cross_pcr_ros.core import estimation

    rng = np.random.default_rng(8)
    corner = asymmetric_corner(rng).astype(np.float32)
    gt = pose(10.0, [0.2, -0.1, 0.0])
    source = transform_points(np.linalg.inv(gt), corner).astype(np.float32)
    registrar = Registrar(RegistrarConfig().replace(**{
        'estimation.rescore_top': 0, 'prior.mode': 'restrict', 'search.enabled': False}))
    far = pose(0.0, [1.3, 0.0, 0.0]) @ gt  # 1.3 m: within the pre-filter's 1.5 m, not 1 m
    monkeypatch.setattr(registrar, '_dense_stage',
                        lambda *a, **k: (np.stack([far, gt]), np.zeros((0, 2), np.int64)))
    monkeypatch.setattr(estimation, 'truncated_count_scores',
                        lambda hyps, *a, **k: np.array([0.9, 0.6, 0.6][:len(hyps)]))
    result = registrar.register(source, corner, init_T_target_source=gt)
    rot, trans = relative_motion(result.T_target_source, gt)
    assert trans < 0.1 and not result.reason.startswith('far_from_prior'), result.reason
    assert result.info['ambiguity'] == 0.0


def test_gicp_refinement_keeps_gravity(monkeypatch):
    """refinement.method gicp cannot hold a pose upright: given gravity the upright
    refinements run point-to-plane about the vertical (GICP only where no gravity is held)."""
    from cross_pcr_ros.core import estimation

    rng = np.random.default_rng(8)
    corner = asymmetric_corner(rng).astype(np.float32)
    gt = pose(10.0, [0.2, -0.1, 0.0])
    source = transform_points(np.linalg.inv(gt), corner).astype(np.float32)
    registrar = Registrar(RegistrarConfig().replace(**{'refinement.method': 'gicp'}))
    held, gicp_under = [False], []
    real = Registrar._refine

    def spy(self_, src, tgt, T, **kwargs):
        held[0] = kwargs.get('gravity') is not None
        try:
            return real(self_, src, tgt, T, **kwargs)
        finally:
            held[0] = False
    monkeypatch.setattr(Registrar, '_refine', spy)
    monkeypatch.setattr(estimation, 'gicp', lambda T, *a, **k: gicp_under.append(held[0])
                        or np.asarray(T, np.float64))
    gravity = np.linalg.inv(gt)[:3, :3] @ np.array([0.0, 0.0, -1.0])
    result = registrar.register(source, corner, init_T_target_source=gt, gravity_source=gravity)
    assert not result.reason.startswith('gravity'), result.reason
    assert True not in gicp_under
    before = len(gicp_under)
    free = registrar.register(source, corner, init_T_target_source=gt)
    # Without gravity: GICP, in the refinements of this registration.
    assert len(gicp_under) > before and free.T_target_source.shape == (4, 4)


def test_gicp_keeps_the_pose_where_open3d_returns_nan():
    """On noise-free planes Open3D's GICP returns NaN (singular covariances): the pose stays."""
    pytest.importorskip('open3d')
    from cross_pcr_ros.core import estimation

    g = np.linspace(0.0, 2.0, 15)
    a, b = (x.ravel() for x in np.meshgrid(g, g))
    z = np.zeros_like(a)
    room = np.vstack([np.c_[a, b, z], np.c_[a, z, b], np.c_[z, a, b]])
    start = pose(0.0, [0.05, 0.02, 0.01])
    T = estimation.gicp(start, room, room, max_distance=0.15, iterations=30, neighbor_radius=0.3)
    np.testing.assert_array_equal(T, start)


def test_gicp_refinement_takes_the_points_and_gates_asked_for(monkeypatch):
    """The GICP branch refines the subset it is given, through the same gates as
    point-to-plane (the guess's wide schedule, coarse to fine)."""
    from cross_pcr_ros.core import estimation

    rng = np.random.default_rng(8)
    corner = asymmetric_corner(rng).astype(np.float32)
    registrar = Registrar(RegistrarConfig().replace(**{'refinement.method': 'gicp'}))
    src = tgt = registrar.prepare(corner)
    calls = []
    monkeypatch.setattr(estimation, 'gicp', lambda T, moving, fixed, **k: calls.append(
        (len(moving), k['max_distance'], k['iterations'])) or np.asarray(T, np.float64))
    gate = registrar.config.refinement.max_correspondence_distance * \
        registrar.config.pyramid.voxel_size
    subset = src.dense[::3]
    registrar._refine(src, tgt, np.stack([np.eye(4)] * 2), iterations=10, points=subset,
                      schedule=(4.0, 2.0, 1.0))
    assert calls == [(len(subset), f * gate, 10) for f in (4.0, 2.0, 1.0)] * 2
    calls.clear()
    registrar._refine(src, tgt, np.eye(4), iterations=9, coarse_to_fine=True)
    assert calls == [(len(src.dense), 2.0 * gate, 3), (len(src.dense), gate, 9)]


def test_a_non_finite_estimate_is_rejected_not_raised(monkeypatch):
    rng = np.random.default_rng(8)
    corner = asymmetric_corner(rng).astype(np.float32)
    registrar = Registrar()
    monkeypatch.setattr(registrar, '_final_refinement',
                        lambda *a, **k: (np.full((4, 4), np.nan), None))
    result = registrar.register(corner, corner)
    assert not result.accepted and result.reason.startswith('non_finite')
    np.testing.assert_array_equal(result.T_target_source, np.eye(4))
    # A map about a local origin (UTM): still the identity of the map's own frame.
    far = corner.astype(np.float64) + [500_000.0, 4_500_000.0, 0.0]
    result = registrar.register(corner, far)
    assert result.reason.startswith('non_finite')
    np.testing.assert_allclose(result.T_target_source, np.eye(4), atol=1e-9)


def test_no_hypotheses_reports_the_identity_of_the_target_frame(monkeypatch):
    from cross_pcr_ros.core import matching

    rng = np.random.default_rng(8)
    corner = asymmetric_corner(rng).astype(np.float32)
    registrar = Registrar()
    # No candidate survives: nothing to make a hypothesis of.
    monkeypatch.setattr(matching, 'topk_candidates', lambda a, b, k, **kw: (
        np.zeros((0, 2), np.int64), np.zeros(0, np.float32)))
    for target in (corner, corner.astype(np.float64) + [500_000.0, 4_500_000.0, 0.0]):
        result = registrar.register(corner, target)
        assert not result.accepted and result.reason.startswith('no_hypotheses')
        # The identity of the map's own frame, also about a local origin (UTM).
        np.testing.assert_allclose(result.T_target_source, np.eye(4), atol=1e-9)


def test_replace_refuses_what_a_prepared_cloud_depends_on():
    from cross_pcr_ros.core.registrar import _preparation

    learned = RegistrarConfig().replace(**{'features.backend': 'learned'})
    assert 'gravity.target_down' in _preparation(learned)
    assert 'gravity.target_down' not in _preparation(RegistrarConfig())
    # The handcrafted descriptors do not level a map: its up can change.
    Registrar().replace(**{'gravity.target_down': '+z'})


def test_the_best_of_the_credible_rivals_counts(monkeypatch):
    """The ambiguity is the best of up to CREDIBLE_RIVALS credible rivals, not the first one:
    a strong rival behind a weaker one still makes the answer ambiguous, one that beats the
    winner is handed back, and rivals past the cap are not looked at."""
    from cross_pcr_ros.core import estimation
    from cross_pcr_ros.core.registrar import CREDIBLE_RIVALS

    assert CREDIBLE_RIVALS == 3
    rng = np.random.default_rng(11)
    scene = asymmetric_corner(rng).astype(np.float32)
    registrar, src, tgt = prepared_without_free_space(scene, scene)
    # Poses a metre apart (all distinct), with made-up scores.
    poses = np.stack([pose(0.0, [float(i), 0.0, 0.0]) for i in range(5)])

    def scorer(values):
        def make(src_, tgt_, free_space_, stride=1, floor=False):
            return lambda T: values[int(round(T[0, 3]))]
        return make

    monkeypatch.setattr(registrar, '_refine', lambda s, t, T, **kwargs: T)
    free_space = estimation.FreeSpaceTest(src.dense)
    monkeypatch.setattr(registrar, '_scorer', scorer([1.0, 0.5, 0.9, 0.2, 0.99]))
    ratio, better, alternatives = registrar._ambiguity(src, tgt, poses, free_space)
    assert ratio == pytest.approx(0.9) and better is None  # the fifth (0.99) is past the cap
    # Every credible rival compared is an alternative, best first, with its ratio.
    assert [r for r, _ in alternatives] == pytest.approx([0.9, 0.5, 0.2])
    assert [T[0, 3] for _, T in alternatives] == [2.0, 1.0, 3.0]
    monkeypatch.setattr(registrar, '_scorer', scorer([1.0, 0.5, 1.25, 0.2, 0.3]))
    ratio, better, alternatives = registrar._ambiguity(src, tgt, poses, free_space)
    assert better is not None and better[0] == 2
    assert ratio == pytest.approx(1.0 / 1.25)
    # The rival won: the pose it beat joins the alternatives, all measured against it.
    assert [r for r, _ in alternatives] == pytest.approx([1 / 1.25, 0.5 / 1.25, 0.2 / 1.25])
    assert [T[0, 3] for _, T in alternatives] == [0.0, 1.0, 3.0]
    # ... where it is a credible rival of the new answer (here: not, say, for free space).
    credible = registrar._credible_rival
    monkeypatch.setattr(registrar, '_credible_rival', lambda answer, pose, *a: (
        pose[0, 3] != 0.0 and credible(answer, pose, *a)))
    _, better, alternatives = registrar._ambiguity(src, tgt, poses, free_space)
    assert better[0] == 2 and [T[0, 3] for _, T in alternatives] == [1.0, 3.0]
    monkeypatch.setattr(registrar, '_credible_rival', credible)
    # Two rivals beat the winner: the one that wins is measured against the other.
    for values in ([1.0, 1.35, 1.4, 0.2, 0.3], [1.0, 1.4, 1.35, 0.2, 0.3]):
        monkeypatch.setattr(registrar, '_scorer', scorer(values))
        ratio, better, _ = registrar._ambiguity(src, tgt, poses, free_space)
        assert better is not None and better[0] == values.index(1.4)
        assert ratio == pytest.approx(1.35 / 1.4)
    # Two starts that refine to the same better pose are one answer, not rivals of each other.

    def refine(s, t, T, **kwargs):
        T = np.array(T, dtype=np.float64)
        if round(T[0, 3]) == 2:
            T[0, 3] = 1.0   # slides onto the pose the first rival reached
        return T

    monkeypatch.setattr(registrar, '_refine', refine)
    monkeypatch.setattr(registrar, '_scorer', scorer([1.0, 1.4, 9.9, 0.5, 0.3]))
    ratio, better, alternatives = registrar._ambiguity(src, tgt, poses, free_space)
    assert better is not None and better[0] == 1
    assert ratio == pytest.approx(1.0 / 1.4)
    # The start that slid onto the answer is neither a rival nor an alternative.
    assert [T[0, 3] for _, T in alternatives] == [0.0, 3.0]


@pytest.mark.parametrize('flip_deg', [180.0, 90.0])
def test_without_gravity_the_search_also_turns_about_the_source_axes(flip_deg):
    """A best hypothesis upside down (or on its side) implies a wrong up, and a search about it
    alone cannot find the truth; the searches about the source's dominant axes do."""
    rng = np.random.default_rng(5)
    target = asymmetric_corner(rng).astype(np.float32)
    tilt = Rotation.from_euler('xyz', [20.0, -30.0, 50.0], degrees=True).as_matrix()
    gt = pose(40.0, [0.4, 0.3, 0.0])
    gt[:3, :3] = gt[:3, :3] @ tilt.T  # the source frame is not levelled
    source = view_of(target, gt, [1.5, 1.2], 2.5)
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler('x', flip_deg, degrees=True).as_matrix()
    wrong = gt @ flip

    def search(axes):
        registrar, src, tgt = prepared_without_free_space(source, target)
        registrar = Registrar(registrar.config.replace(**{'search.source_axes': axes}))
        stride = -(-len(src.dense) // registrar.config.estimation.rescore_points)
        info = {}
        poses = registrar._search(src, tgt, src.dense[::stride], src.normals[::stride],
                                  src.plane_normals[::stride], wrong, None, info)
        rot, trans = relative_motion(gt[None], poses)
        return float(np.min(rot + 10.0 * trans)), info['search_ups'], len(poses)

    best, ups, count = search(True)
    assert best < 3.0 and ups >= 4
    config = RegistrarConfig().search
    assert count == config.candidates + (ups - 1) * config.axis_candidates
    best, ups, count = search(False)
    assert best > 30.0 and ups == 1 and count == config.candidates


@pytest.mark.parametrize('target_up', ['auto', 'gravity'])
def test_without_gravity_a_tilted_target_is_searched_about_its_own_axis(target_up,
                                                                         monkeypatch):
    """A map in a tilted frame (as 3DMatch fragments are: a camera's): searched about the map's
    z, which is no axis of its room, no raw pose of the search is upright in the room;
    ``search.target_up`` auto searches about the map's most populated axis instead, and its
    raw poses hold the truth. A level map keeps the configured up."""
    from cross_pcr_ros.core.registrar import _AXES

    rng = np.random.default_rng(5)
    room = asymmetric_corner(rng)
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler('xyz', [35.0, -20.0, 10.0], degrees=True).as_matrix()
    target = transform_points(tilt, room).astype(np.float32)
    gt_room = pose(40.0, [0.4, 0.3, 0.0])
    source = view_of(room, gt_room, [1.5, 1.2], 2.5)
    gt = tilt @ gt_room
    wrong = gt @ pose(180.0, [0.0, 0.0, 0.0])  # a best hypothesis turned half round
    registrar, src, tgt = prepared_without_free_space(source, target)
    registrar = Registrar(registrar.config.replace(**{'search.target_up': target_up}))
    down = registrar._search_down(tgt, None)
    configured = _AXES[registrar.config.gravity.target_down]
    room_up = tilt[:3, :3] @ np.array([0.0, 0.0, 1.0])
    if target_up == 'auto':
        # The floor has the most normals: its axis, either sign.
        assert abs(down @ room_up) > 0.99
        level = registrar.prepare(room.astype(np.float32))
        np.testing.assert_array_equal(registrar._search_down(level, None), configured)
    else:
        np.testing.assert_array_equal(down, configured)
    # The raw poses of the search (a refinement from far off can still pull some in).
    monkeypatch.setattr(registrar, '_refine', lambda s_, t_, T, **kwargs: T)
    stride = -(-len(src.dense) // registrar.config.estimation.rescore_points)
    poses = registrar._search(src, tgt, src.dense[::stride], src.normals[::stride],
                              src.plane_normals[::stride], wrong, None, {})
    rot, trans = relative_motion(gt[None], poses)
    if target_up == 'auto':
        # Within half a turn step of the axis searches (360 / 24 deg) and a cell or two.
        assert np.any((rot < 8.0) & (trans < 0.3)), (rot.min(), trans.min())
    else:
        # Every pose stands one of the source's axes along the map's z, which is this far
        # from each axis of the room.
        off = np.degrees(np.arccos(np.abs(tilt[:3, :3].T @ np.array([0, 0, 1.0])).max()))
        assert off > 25.0 and rot.min() > off - 5.0, (off, rot.min())


def test_the_score_weighs_what_stands_off_the_largest_planes_more():
    """A map with a gap in its wall where the view's wall lands (a patch the LiDAR missed):
    counted point by point, a slide that moves the view's wall onto covered wall but its box
    off the map's box fits better than the truth; with the floor and walls weighed at
    ``estimation.plane_weight`` the truth wins."""
    rng = np.random.default_rng(12)
    floor = plane(rng, [0, 0, 0], [6, 0, 0], [0, 6, 0], 9000)
    wall = plane(rng, [0, 0, 0], [6, 0, 0], [0, 0, 2.5], 6000)
    box = np.concatenate([plane(rng, [2.5, 2.0, 0], [0.6, 0, 0], [0, 0, 0.8], 500),
                          plane(rng, [2.5, 2.0, 0.8], [0.6, 0, 0], [0, 0.6, 0], 500),
                          plane(rng, [2.5, 2.6, 0], [0.6, 0, 0], [0, 0, 0.8], 500)])
    gap = (wall[:, 0] > 1.2) & (wall[:, 0] < 3.4) & (wall[:, 2] > 0.6)
    target = np.concatenate([floor, wall[~gap], box]).astype(np.float32)
    seen = np.concatenate([floor, wall, box])
    seen = seen[(seen[:, 0] > 1.0) & (seen[:, 0] < 4.0) & (seen[:, 1] < 3.5)]
    source = seen.astype(np.float32)  # the truth is the identity
    slide = pose(0.0, [2.2, 0.0, 0.0])
    registrar, src, tgt = prepared_without_free_space(source, target)
    assert src.planar.mean() > 0.7 and not src.planar[np.all(
        (src.dense > [2.5, 2.0, 0.05]) & (src.dense < [3.1, 2.6, 0.75]), axis=1)].any()
    free_space = None  # the scorer does not use it with the check off

    def scores(weight):
        r = Registrar(registrar.config.replace(**{'estimation.plane_weight': weight}))
        score = r._scorer(src, tgt, free_space)
        return score(np.eye(4)), score(slide)

    truth, wrong = scores(1.0)
    assert wrong > truth
    truth, wrong = scores(RegistrarConfig().estimation.plane_weight)
    assert truth > wrong


def floorless_room():
    """A 6 x 6 m room whose map holds its floor only in the corners (a 16-beam map's arcs),
    and a view of the middle's floor, a wall and a box, whose truth is the identity: (target,
    source, view floor) float32, float32, float64 [m]."""
    rng = np.random.default_rng(3)
    floor = plane(rng, [0, 0, 0], [6, 0, 0], [0, 6, 0], 20000)
    floor = floor[np.linalg.norm(floor[:, :2] - 3.0, axis=1) > 2.6]   # arcs in the corners
    walls = np.concatenate([plane(rng, [0, 0, 0], [6, 0, 0], [0, 0, 2.5], 5000),
                            plane(rng, [0, 0, 0], [0, 6, 0], [0, 0, 2.5], 5000),
                            plane(rng, [6, 0, 0], [0, 6, 0], [0, 0, 2.5], 5000),
                            plane(rng, [0, 6, 0], [6, 0, 0], [0, 0, 2.5], 5000)])
    box = np.concatenate([plane(rng, [2.6, 2.6, 0], [0.5, 0, 0], [0, 0, 0.5], 400),
                          plane(rng, [2.6, 2.6, 0.5], [0.5, 0, 0], [0, 0.5, 0], 400),
                          plane(rng, [2.6, 2.6, 0], [0, 0.5, 0], [0, 0, 0.5], 400)])
    target = np.concatenate([floor, walls, box]).astype(np.float32)
    view_floor = plane(rng, [1.5, 1.5, 0], [2.0, 0, 0], [0, 2.0, 0], 6000)
    view_wall = plane(rng, [1.5, 0, 0], [2.0, 0, 0], [0, 0, 1.0], 1500)
    source = np.concatenate([view_floor, view_wall, box]).astype(np.float32)
    return target, source, view_floor


def test_the_score_counts_the_floor_a_sparse_map_lacks():
    """A room whose map holds its floor only far from the middle (a 16-beam map's arcs) and a
    view of the middle's floor, a wall and a box: counted against the map alone, a wrong pose
    that lays the view's floor on a wall (fully mapped) fits better than the truth; with
    ``estimation.fill_floor`` the floor counts as filled and the truth wins (where the up is
    unknown: no gravity, no restricting prior). The filled points
    score the truth as the surface score on the dense level plus
    :func:`~cross_pcr_ros.core.pointcloud.floor_gaps`' points does; the wrong pose, whose
    points land nowhere near the floor, scores the same either way."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation as R_

    from cross_pcr_ros.core import estimation, pointcloud
    target, source, view_floor = floorless_room()
    # The view's floor stood up on the wall x = 0 (turned about y), its wall still on y = 0.
    wrong = np.eye(4)
    wrong[:3, :3] = R_.from_euler('y', -90, degrees=True).as_matrix()
    wrong[:3, 3] = -wrong[:3, :3] @ [1.5, 0, 0] + [0, 0, 0.3]
    assert np.abs(transform_points(wrong, view_floor)[:, 0]).max() < 1e-9
    registrar, src, tgt = prepared_without_free_space(source, target)

    def scores(fill, floor=True):
        r = Registrar(registrar.config.replace(**{'estimation.fill_floor': fill}))
        score = r._scorer(src, tgt, None, floor=floor)
        return score(np.eye(4)), score(wrong)

    truth_off, wrong_off = scores(False)
    truth_on, wrong_on = scores(True)
    assert wrong_off > truth_off
    assert truth_on > wrong_on + 0.3
    assert wrong_on == wrong_off
    # Only where the up is unknown: given gravity or a restricting guess, the map as it is.
    assert scores(True, floor=False) == (truth_off, wrong_off)
    assert registrar._fills_floor(None, None)
    assert registrar._fills_floor(None, np.eye(4))  # a seed: the chain runs globally
    assert not registrar._fills_floor(object(), None)
    restricting = Registrar(registrar.config.replace(**{'prior.mode': 'restrict'}))
    assert not restricting._fills_floor(None, np.eye(4))
    # The filled points are floor_gaps' on the dense level: the score recomputed on them.
    est = registrar.config.estimation
    voxel = registrar.config.pyramid.voxel_size
    gaps, up = pointcloud.floor_gaps(tgt.dense, tgt.normals, [0, 0, 1.0], cell=2 * voxel,
                                     close=est.fill_close * voxel,
                                     thickness=est.plane_distance * voxel)
    assert len(gaps) > 500 and np.abs(gaps[:, 2]).max() < 0.02
    weights = np.where(src.planar, est.plane_weight, 1.0)
    reference = estimation.surface_fitness(
        np.eye(4), src.dense, src.normals, cKDTree(np.concatenate([tgt.dense, gaps])),
        np.concatenate([tgt.normals, up]), radius=est.surface_radius * voxel,
        distance=est.surface_distance * voxel, max_angle_deg=est.surface_angle,
        weights=weights if src.planar.any() and est.plane_weight < 1 else None)
    assert truth_on == pytest.approx(reference, abs=1e-12)
    # Nothing to fill in a map that is not level along its configured up (turned by 30 deg).
    turned = registrar.prepare(target @ R_.from_rotvec([0.4, 0.3, 0.0]).as_matrix().T)
    assert registrar._floor_up(turned) is None
    assert registrar._floor_up(tgt) == pytest.approx([0, 0, 1.0])
    assert tgt.floor_filled(None, 0.6, 0.04).tree is tgt.dense_tree


@pytest.mark.parametrize('given_gravity', [False, True])
def test_the_search_looks_in_the_filled_floor_only_without_an_up(monkeypatch, given_gravity):
    """Without gravity the correlative search (and the turned alternatives) correlate with the
    map and its filled floor, the points the surface score counts; given gravity with the map
    as it is."""
    target, source, _ = floorless_room()
    registrar = Registrar(RegistrarConfig().replace(**{'acceptance.free_space_check': False}))
    tgt = registrar.prepare(target)
    filled = registrar._surface(tgt, floor=True).points
    assert len(filled) > len(tgt.dense) + 500
    calls = []
    real = correlative_module.yaw_translation_search

    def spy(src, map_points, *args, **kwargs):
        calls.append(map_points)
        return real(src, map_points, *args, **kwargs)

    monkeypatch.setattr(correlative_module, 'yaw_translation_search', spy)
    registrar.register(source, tgt, gravity_source=[0, 0, -1.0] if given_gravity else None)
    assert len(calls) >= 2
    expected = tgt.dense if given_gravity else filled
    assert all(points is expected for points in calls)


@pytest.mark.parametrize('channels', [False, True])
def test_the_registrar_hands_the_search_its_normals_only_when_asked(monkeypatch, channels):
    """``search.normal_channels`` decides whether the search gets the source's (turned into
    the matching frame) and the map's normals."""
    from cross_pcr_ros.core import correlative
    rng = np.random.default_rng(5)
    target = asymmetric_corner(rng).astype(np.float32)
    gt = pose(40.0, [0.4, 0.3, 0.0])
    source = view_of(target, gt, [1.5, 1.2], 2.5)
    calls = []
    real = correlative.yaw_translation_search

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(correlative, 'yaw_translation_search', spy)
    # Without the turned alternatives, which search one turn each and never split by normals.
    registrar = Registrar(RegistrarConfig().replace(**{'search.normal_channels': channels,
                                                       'search.turns': 1}))
    gravity = np.linalg.inv(gt)[:3, :3] @ np.array([0.0, 0.0, -1.0])
    result = registrar.register(source, target, gravity_source=gravity)
    assert len(calls) == 1
    if not channels:
        assert 'source_normals' not in calls[0] and 'target_normals' not in calls[0]
        return
    n = calls[0]['source_normals']
    assert n.shape[1] == 3 and np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    assert len(calls[0]['target_normals']) == len(registrar.prepare(target).dense)
    rot, trans = relative_motion(result.T_target_source, gt)
    assert rot < 2.0 and trans < 0.1


def test_a_rival_needs_only_the_looser_free_space_bound(monkeypatch):
    """A rival that violates free space more than an accepted answer may
    (``acceptance.max_free_space_violation``) but within ``rival_free_space_violation`` still
    makes the winner ambiguous: refined on the re-scoring subset and held to a gravity a degree
    off, the truth itself can violate that much. Past the looser bound it is passed over."""
    from cross_pcr_ros.core import estimation

    rng = np.random.default_rng(5)
    room = symmetric_room(rng).astype(np.float32)
    gt = pose(20.0, [0.5, 0.2, 0.0])
    registrar = Registrar(RegistrarConfig())
    acc = registrar.config.acceptance
    assert acc.free_space_check and acc.max_free_space_violation < 0.08
    assert 0.08 < acc.rival_free_space_violation
    src, tgt = registrar.prepare(view_of(room, gt, [1.4, 0.9], 2.0)), registrar.prepare(room)
    mirror = pose(180.0, [6.0, 4.0, 0.0]) @ gt
    poses = np.stack([gt, mirror])
    free_space = estimation.FreeSpaceTest(src.dense)
    monkeypatch.setattr(free_space, 'violation', lambda T, target, **kwargs: (0.08, None))
    monkeypatch.setattr(registrar, '_refine', lambda s, t, T, **kwargs: T)
    ratio, _, _ = registrar._ambiguity(src, tgt, poses, free_space)
    assert ratio > 0.8
    strict = Registrar(registrar.config.replace(**{'acceptance.rival_free_space_violation':
                                                   acc.max_free_space_violation}))
    monkeypatch.setattr(strict, '_refine', lambda s, t, T, **kwargs: T)
    assert strict._ambiguity(src, tgt, poses, free_space)[0] == 0.0


@pytest.mark.parametrize('distinct', [6.0, 12.0])
def test_the_search_candidates_are_distinct_by_its_own_translation(distinct):
    """The search's candidates are its best poses at least ``search.distinct_translation``
    voxels (or ``acceptance.distinct_rotation``) apart, so a wider spacing spends them on more
    places of the room instead of neighbours of one peak; the best pose stays first."""
    rng = np.random.default_rng(5)
    room = symmetric_room(rng).astype(np.float32)
    gt = pose(20.0, [0.5, 0.2, 0.0])
    registrar, src, tgt = prepared_without_free_space(view_of(room, gt, [1.4, 0.9], 2.0), room)
    registrar = Registrar(registrar.config.replace(**{'search.distinct_translation': distinct}))
    cfg = registrar.config
    voxel = cfg.pyramid.voxel_size
    stride = -(-len(src.dense) // cfg.estimation.rescore_points)
    frame = registrar._gravity(np.linalg.inv(gt)[:3, :3] @ np.array([0.0, 0.0, -1.0]))
    subset = src.dense[::stride]
    poses, best = registrar._search_about(frame, subset, src.normals[::stride], tgt,
                                          cfg.search.yaw_steps, cfg.search.candidates,
                                          tgt.dense)
    assert len(poses) == cfg.search.candidates
    rot, trans = relative_motion(poses[:, None], poses[None])
    apart = (rot >= cfg.acceptance.distinct_rotation) | (trans >= distinct * voxel)
    assert apart[~np.eye(len(poses), dtype=bool)].all()
    raw, scores = yaw_translation_search(frame.to_matching(subset), tgt.dense,
                                         up=-frame.target_down, cell=cfg.search.cell * voxel,
                                         yaw_steps=cfg.search.yaw_steps,
                                         max_cells=cfg.search.max_cells)
    assert best == pytest.approx(scores[0])
    np.testing.assert_allclose(poses[0], frame.from_matching(raw[:1])[0], atol=1e-9)


@pytest.mark.parametrize('height', [False, True])
def test_the_turned_alternatives_of_a_wrong_turn_hold_the_truth(height):
    """A best pose a quarter turn off the truth: its turns by 90, 180 and 270 degrees about the
    map's up, each with its own best translations, include the truth (refined), and every one
    keeps the source upright (and at the height given)."""
    rng = np.random.default_rng(7)
    scene = asymmetric_corner(rng).astype(np.float32)
    gt = pose(20.0, [0.4, -0.3, 1.2])
    registrar, src, tgt = prepared_without_free_space(view_of(scene, gt, [2.5, 1.8], 2.5), scene)
    cfg = registrar.config
    stride = -(-len(src.dense) // cfg.estimation.rescore_points)
    subset = src.dense[::stride]
    source_height = 1.2 if height else None
    frame = registrar._gravity(np.linalg.inv(gt)[:3, :3] @ np.array([0.0, 0.0, -1.0]),
                               source_height)
    wrong = pose(90.0, [4.0, 0.5, 0.0]) @ gt
    turned = registrar._turned(src, tgt, subset, src.plane_normals[::stride], wrong, frame)
    assert 0 < len(turned) <= (cfg.search.turns - 1) * cfg.search.turn_candidates
    rot, trans = relative_motion(gt[None], turned)
    assert np.any((rot < 2.0) & (trans < 0.1)), (rot, trans)
    assert (frame.tilt_deg(turned) < cfg.gravity.tolerance).all()
    if height:
        assert (frame.height_error(turned) <= cfg.gravity.height_tolerance).all()
    # Each is one of the turns of the wrong pose (before refinement moved it a little).
    turn = np.degrees(np.arctan2(turned[:, 1, 0], turned[:, 0, 0])
                      - np.arctan2(wrong[1, 0], wrong[0, 0])) % 90.0
    assert (np.minimum(turn, 90.0 - turn) < 5.0).all(), turn


def test_turns_off_adds_no_turned_poses():
    rng = np.random.default_rng(7)
    scene = asymmetric_corner(rng).astype(np.float32)
    gt = pose(20.0, [0.4, -0.3, 1.2])
    source = view_of(scene, gt, [2.5, 1.8], 2.5)
    gravity = np.linalg.inv(gt)[:3, :3] @ np.array([0.0, 0.0, -1.0])
    base = RegistrarConfig().replace(**{'acceptance.free_space_check': False})
    on = Registrar(base).register(source, scene, gravity_source=gravity)
    off = Registrar(base.replace(**{'search.turns': 1})).register(source, scene,
                                                                 gravity_source=gravity)
    assert 'turns' in on.timings_ms and on.info['num_turned'] > 0
    assert 'turns' not in off.timings_ms and 'num_turned' not in off.info
    for result in (on, off):
        rot, trans = relative_motion(result.T_target_source, gt)
        assert rot < 2.0 and trans < 0.1, (rot, trans)


def test_a_grid_smaller_than_the_peaks_asked_for_still_gives_its_best_poses():
    """A tiny cloud makes a grid of a hundred-odd cells; asking for 16 peaks per turn (the
    turned alternatives ask for 4 x search.turn_candidates) must not fail."""
    poses, scores = yaw_translation_search(
        np.zeros((1, 3)), np.zeros((1, 3)), up=np.array([0.0, 0.0, 1.0]), cell=0.2,
        yaw_steps=1, peaks_per_yaw=16)
    assert len(poses) >= 1 and scores[0] == pytest.approx(1.0)


def test_the_grid_stays_within_max_cells_for_a_long_flat_map(monkeypatch):
    """The cell grows until the whole grid (padding included) is within the cap, also for a
    map long in one direction and flat (where a cube-root growth alone leaves it 2x over)."""
    from scipy import fft
    shapes = []
    forward = fft.rfftn

    def recording(a, s=None, **kw):
        shapes.append(tuple(s))
        return forward(a, s, **kw)
    monkeypatch.setattr(correlative_module.fft, 'rfftn', recording)
    # FFT sizes as the grid's own: the cap is then checked exactly.
    monkeypatch.setattr(correlative_module.fft, 'next_fast_len', lambda n: n)
    rng = np.random.default_rng(0)
    target = np.column_stack([rng.uniform(0, 200, 20000), rng.uniform(0, 200, 20000),
                              rng.uniform(0, 0.3, 20000)])
    source = rng.uniform(-1, 1, (500, 3))
    yaw_translation_search(source, target, up=np.array([0.0, 0.0, 1.0]), cell=0.2,
                                       yaw_steps=1, max_cells=500_000)
    assert shapes and np.prod(shapes[0]) <= 500_000
    with pytest.raises(InputError, match='max_cells'):
        yaw_translation_search(source, target, up=np.array([0.0, 0.0, 1.0]), cell=0.2,
                               max_cells=300)


def test_an_undefined_normal_weighs_nothing_in_any_channel():
    # Isolated points have zero normals: they used to count fully as a wall.
    channels = correlative_module._Channels(np.tile([1.0, 0.0, 0.0], (50, 1)))
    normals = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
                        [np.sqrt(0.5), np.sqrt(0.5), 0.0]])
    np.testing.assert_allclose(channels.weights(normals),
                               [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0.5, 0.5]],
                               atol=1e-12)


@pytest.mark.parametrize('shape, size', [((15, 15, 9), (48, 44, 27)), ((7, 5, 3), (7, 5, 3)),
                                         ((4, 9, 2), (25, 16, 11))])
def test_the_pruned_forward_transform_is_rfftn_to_the_bit(shape, size):
    from scipy import fft
    grid = np.random.default_rng(1).random(shape).astype(np.float32)
    assert np.array_equal(correlative_module._padded_rfftn(grid, list(size)),
                          fft.rfftn(grid, size))


def test_the_search_gives_what_it_gave_with_scipys_padded_transform(monkeypatch):
    from scipy import fft
    rng = np.random.default_rng(2)
    target = asymmetric_corner(rng)
    source = transform_points(pose(30, [0.4, -0.2, 0.1]), target[::7])
    up = np.array([0.0, 0.0, 1.0])
    poses, scores = yaw_translation_search(source, target, up=up, cell=0.2, yaw_steps=12)
    monkeypatch.setattr(correlative_module, '_padded_rfftn',
                        lambda grid, size: fft.rfftn(grid, size))
    ref_poses, ref_scores = yaw_translation_search(source, target, up=up, cell=0.2,
                                                   yaw_steps=12)
    assert np.array_equal(poses, ref_poses) and np.array_equal(scores, ref_scores)
