"""Map points on a line (one LiDAR ring across a floor): detected by their neighbourhood's shape,
and given the plane of the matched source point in the refinement and the surface score."""

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core import estimation
from cross_pcr_ros.core.pointcloud import estimate_normals


def ring_floor_room(rng: np.random.Generator, *, ring_gap: float = 0.5) -> np.ndarray:
    """A floor seen as rings (lines along x, ``ring_gap`` apart, 2 cm point spacing) and two
    densely sampled walls (x = 3 and y = 3), as a 16-beam LiDAR sees a room far from it."""
    x = np.arange(0.0, 3.0, 0.02)
    rings = [np.column_stack([x, np.full_like(x, y), np.zeros_like(x)])
             for y in np.arange(0.1, 3.0, ring_gap)]
    u, v = np.meshgrid(np.arange(0.0, 3.0, 0.05), np.arange(0.05, 2.0, 0.05))
    wall_x = np.column_stack([np.full(u.size, 3.0), u.ravel(), v.ravel()])
    wall_y = np.column_stack([u.ravel(), np.full(u.size, 3.0), v.ravel()])
    cloud = np.vstack(rings + [wall_x, wall_y])
    return cloud + rng.normal(scale=0.002, size=cloud.shape)


def dense_floor_room(rng: np.random.Generator) -> np.ndarray:
    """The same room as a depth camera sees it: floor and walls densely sampled."""
    u, v = np.meshgrid(np.arange(0.05, 2.9, 0.05), np.arange(0.05, 2.9, 0.05))
    floor = np.column_stack([u.ravel(), v.ravel(), np.zeros(u.size)])
    a, b = np.meshgrid(np.arange(0.05, 2.9, 0.05), np.arange(0.05, 1.9, 0.05))
    wall_x = np.column_stack([np.full(a.size, 3.0), a.ravel(), b.ravel()])
    wall_y = np.column_stack([a.ravel(), np.full(a.size, 3.0), b.ravel()])
    cloud = np.vstack([floor, wall_x, wall_y])
    return cloud + rng.normal(scale=0.002, size=cloud.shape)


def test_points_on_a_ring_get_its_direction_and_points_on_planes_none():
    rng = np.random.default_rng(0)
    cloud = ring_floor_room(rng).astype(np.float32)
    normals, variation, lines = estimate_normals(cloud, 0.3, max_neighbors=300,
                                                 line_linearity=0.8)
    on_line = np.any(lines != 0, axis=1)
    floor = cloud[:, 2] < 0.01
    walls = ~floor
    # Away from the walls every ring point is on a line along x; the walls are planes.
    inner = floor & (cloud[:, 0] > 0.4) & (cloud[:, 0] < 2.6) & (cloud[:, 1] < 2.6)
    assert on_line[inner].all()
    assert np.allclose(np.abs(lines[inner, 0]), 1.0, atol=1e-3)
    assert np.allclose(np.linalg.norm(lines[on_line], axis=1), 1.0, atol=1e-5)
    assert on_line[walls].mean() < 0.01
    # The other outputs are those of the call without lines.
    plain_normals, plain_variation = estimate_normals(cloud, 0.3, max_neighbors=300)
    assert np.array_equal(plain_normals, normals)
    assert np.array_equal(plain_variation, variation)
    # A stricter linearity marks fewer points, never more.
    _, _, strict = estimate_normals(cloud, 0.3, max_neighbors=300, line_linearity=0.999)
    assert not np.any(np.any(strict != 0, axis=1) & ~on_line)
    assert np.any(strict != 0, axis=1).sum() < on_line.sum()


def test_across_lines_keeps_the_source_normal_across_the_line_only():
    tilt = np.radians(30.0)
    normals = np.array([[0.0, np.sin(tilt), np.cos(tilt)], [0.0, np.sin(tilt), np.cos(tilt)],
                        [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    lines = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    tilted = np.array([0.3, 0.1, 0.95])
    tilted /= np.linalg.norm(tilted)
    mapped = np.array([tilted, [0.99, 0.0, np.sqrt(1 - 0.99 ** 2)], [1.0, 0.0, 0.0],
                       [0.0, 0.0, 1.0]])
    out = estimation.across_lines(normals, lines, mapped)
    # Row 0: the source normal less its part along the line, unit length.
    expected = np.array([0.0, tilted[1], tilted[2]]) / np.hypot(tilted[1], tilted[2])
    assert np.allclose(out[0], expected)
    # Row 1: the source normal runs along the line (no plane across it): the target's stays.
    assert np.array_equal(out[1], normals[1])
    # Row 2: not on a line.
    assert np.array_equal(out[2], normals[2])
    # Row 3: 90 deg from the line's own normal (a floor point against a ring that PCA put on
    # a wall, or a wall point against a floor ring at the corner): the target's stays.
    assert np.array_equal(out[3], normals[3])
    assert np.allclose(normals[0], [0.0, np.sin(tilt), np.cos(tilt)])  # input not modified


def _noisy_ring_normals(cloud: np.ndarray, normals: np.ndarray, lines: np.ndarray,
                        tilt_deg: float = 35.0) -> np.ndarray:
    """The ring points' normals turned by ``tilt_deg`` about their ring, the sign alternating
    from ring to ring: the noise PCA leaves on a line, whose normal is any direction across it
    (on the tuning maps a third to a half of the floor's are more than 25 deg off)."""
    out = normals.copy()
    on_line = np.flatnonzero(np.any(lines != 0, axis=1))
    sign = np.where(np.round(cloud[on_line, 1] / 0.5) % 2 == 0, 1.0, -1.0)
    tilt = np.radians(tilt_deg)
    out[on_line] = np.column_stack([np.zeros(len(on_line)), sign * np.sin(tilt),
                                    np.full(len(on_line), np.cos(tilt))])
    return out


def test_icp_takes_the_height_from_the_source_plane_on_ring_points():
    rng = np.random.default_rng(1)
    fixed = ring_floor_room(rng)
    floor = fixed[:, 2] < 0.01
    # The walls' own normals; the rings' noisy ones, their direction x.
    normals = np.where(fixed[:, [0]] > 2.99, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    lines = np.zeros_like(fixed)
    lines[floor] = [1.0, 0.0, 0.0]
    normals = _noisy_ring_normals(fixed, normals, lines)
    moving = dense_floor_room(rng)
    moving_normals = np.where(moving[:, [0]] > 2.99, [[1.0, 0.0, 0.0]],
                              np.where(moving[:, [1]] > 2.99, [[0.0, 1.0, 0.0]],
                                       [[0.0, 0.0, 1.0]]))
    start = np.eye(4)
    start[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.02]).as_matrix()
    start[:3, 3] = [0.04, -0.03, 0.12]

    def errors(**kwargs):
        T = estimation.point_to_plane_icp(start, moving, cKDTree(fixed), fixed, normals,
                                          max_distance=0.3, iterations=40, **kwargs)
        return (np.degrees(Rotation.from_matrix(T[:3, :3]).magnitude()),
                float(np.linalg.norm(T[:3, 3])))

    rot, trans = errors(moving_normals=moving_normals, fixed_lines=lines)
    assert rot < 0.2 and trans < 0.005
    # The reference: the noisy ring normals alone tilt the answer.
    rot_plain, trans_plain = errors()
    assert rot_plain > 3 * rot and trans_plain > 3 * trans, (rot_plain, trans_plain)
    # A ring whose noisy normal is 90 deg from the source's plane is left as it is.
    across = normals.copy()
    across[floor] = [0.0, 1.0, 0.0]
    T = estimation.point_to_plane_icp(start, moving, cKDTree(fixed), fixed, across,
                                      max_distance=0.3, iterations=40,
                                      moving_normals=moving_normals, fixed_lines=lines)
    assert abs(T[2, 3]) > 0.1  # nothing holds the height then


def test_surface_fitness_counts_floor_points_on_rings_only_with_lines():
    rng = np.random.default_rng(2)
    target = ring_floor_room(rng)
    normals, _, lines = estimate_normals(target.astype(np.float32), 0.3, max_neighbors=300,
                                         line_linearity=0.8)
    normals = _noisy_ring_normals(target, normals, lines)
    source = dense_floor_room(rng)
    source_normals, _ = estimate_normals(source.astype(np.float32), 0.15,
                                         viewpoint=np.array([1.5, 1.5, 1.0]))
    floor = source[:, 2] < 0.01
    tree = cKDTree(target)
    kwargs = dict(radius=0.3, distance=0.05, max_angle_deg=30.0)
    weights = floor.astype(np.float64)  # the floor's share alone
    with_lines = estimation.surface_fitness(np.eye(4), source, source_normals, tree, normals,
                                            weights=weights, target_lines=lines, **kwargs)
    without = estimation.surface_fitness(np.eye(4), source, source_normals, tree, normals,
                                         weights=weights, **kwargs)
    assert with_lines > 0.9
    assert without < 0.1
    # Lifted by 0.1 m the floor is off the rings' plane either way.
    lifted = np.eye(4)
    lifted[2, 3] = 0.1
    assert estimation.surface_fitness(lifted, source, source_normals, tree, normals,
                                      weights=weights, target_lines=lines, **kwargs) < 0.1


def test_a_prepared_lidar_map_marks_its_floor_rings_and_a_camera_frame_almost_nothing():
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.data.synthetic import make_cross_source_pair

    pair = make_cross_source_pair(3, target_sensor='lidar', beams=16)
    registrar = Registrar(RegistrarConfig().replace(**{'features.line_linearity': 0.8}))
    prepared_map = registrar.prepare(pair.target)
    frame = registrar.prepare(pair.source, up=None)
    on_line = np.any(prepared_map.lines != 0, axis=1)
    low = prepared_map.dense[:, 2] < 0.05
    assert on_line[low].mean() > 0.2
    assert on_line[~low].mean() < 0.1
    assert np.any(frame.lines != 0, axis=1).mean() < 0.01
    # The plane normals drop exactly the line points' normals.
    assert not prepared_map.plane_normals[on_line].any()
    assert np.array_equal(prepared_map.plane_normals[~on_line], prepared_map.normals[~on_line])
    # Off: no point is on a line, and every normal is as before.
    off = Registrar(RegistrarConfig().replace(**{'features.line_linearity': 0.0}))
    prepared_off = off.prepare(pair.target)
    assert not prepared_off.lines.any()
    assert np.array_equal(prepared_off.normals, prepared_map.normals)
