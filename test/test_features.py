"""Handcrafted descriptors: the math of the pair features and invariances of the descriptor."""

import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cross_pcr_ros.core.config import FeatureConfig
from cross_pcr_ros.core.features import (FeatureInput, fpfh, SignInvariantFPFH,
                                         sign_invariant_pair_features)
from cross_pcr_ros.core.pointcloud import build_pyramid, estimate_normals


def unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_pair_features_match_the_darboux_definition_and_ignore_normal_signs():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(500, 3))
    q = p + rng.normal(scale=0.2, size=(500, 3))
    n_p, n_q = unit(rng, 500), unit(rng, 500)
    alpha, phi, theta = sign_invariant_pair_features(p, n_p, q, n_q)
    # Reference: the classic PFH frame u = n_p, v = u x d, w = u x v, by np.cross.
    d = (q - p) / np.linalg.norm(q - p, axis=1, keepdims=True)
    v = np.cross(n_p, d)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    w = np.cross(n_p, v)
    np.testing.assert_allclose(alpha, np.abs((v * n_q).sum(1)), atol=1e-5)
    np.testing.assert_allclose(phi, np.abs((n_p * d).sum(1)), atol=1e-5)
    np.testing.assert_allclose(theta, np.arctan2(np.abs((w * n_q).sum(1)),
                                                 np.abs((n_p * n_q).sum(1))), atol=1e-4)
    flips = rng.choice([-1.0, 1.0], size=(500, 1))
    for a, b in zip((alpha, phi, theta), sign_invariant_pair_features(p, n_p * flips, q, -n_q)):
        np.testing.assert_allclose(a, b, atol=1e-6)


def box_room(rng, n=20000):
    pts = rng.uniform(0, 1, (n, 3)) * [4.0, 3.0, 2.5]
    face = rng.integers(0, 6, n)
    pts[np.arange(n), face % 3] = np.where(face < 3, 0.0, [4.0, 3.0, 2.5][0])
    pts[face == 4, 1] = 3.0
    pts[face == 5, 2] = 2.5
    table = rng.uniform(0, 1, (n // 5, 3)) * [1.0, 0.6, 0.0] + [1.5, 1.0, 0.75]
    return np.vstack([pts, table]).astype(np.float32)


def test_descriptor_is_rotation_invariant_and_normalised():
    rng = np.random.default_rng(1)
    cloud = box_room(rng)
    R = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix().astype(np.float32)
    extractor = SignInvariantFPFH(FeatureConfig())

    def describe(points):
        levels = build_pyramid(points, 0.05, 3)
        normals, _ = estimate_normals(levels[0], 0.3)
        return extractor.encode(FeatureInput(tuple(levels), normals, 0.05))

    a, b = describe(cloud), describe(cloud @ R.T)
    np.testing.assert_allclose(np.linalg.norm(a.sparse, axis=1), 1.0, rtol=1e-5)
    # Grids differ after rotation, so compare the descriptors of nearest sparse points.
    moved = build_pyramid(cloud, 0.05, 3)[-1] @ R.T
    other = build_pyramid(cloud @ R.T, 0.05, 3)[-1]
    nearest = np.argmin(np.linalg.norm(moved[:, None] - other[None], axis=-1), axis=1)
    same = np.sum(a.sparse * b.sparse[nearest], axis=1)
    assert np.median(same) > 0.97


def test_fpfh_histograms_sum_to_100_per_block():
    rng = np.random.default_rng(2)
    pts = box_room(rng, 4000).astype(np.float64)
    normals, _ = estimate_normals(pts.astype(np.float32), 0.3)
    desc = fpfh(pts, normals.astype(np.float64), radius=0.5, max_neighbors=64)
    assert desc.shape == (len(pts), 33)
    sums = desc.reshape(-1, 3, 11).sum(axis=2)
    np.testing.assert_allclose(sums[sums.sum(1) > 0], 100.0, rtol=1e-4)


def slow_fpfh(points, normals, radius, max_neighbors):
    """Sign-invariant FPFH point by point, from its definition."""
    n = len(points)
    has_normal = np.linalg.norm(normals, axis=1) > 0.5
    neighbours = []
    for i in range(n):
        d = np.linalg.norm(points - points[i], axis=1)
        order = np.argsort(d, kind='stable')[:max_neighbors + 1]
        neighbours.append([j for j in order
                           if 0 < d[j] <= radius and has_normal[i] and has_normal[j]])
    spfh = np.zeros((n, 33))
    for i, nb in enumerate(neighbours):
        for j in nb:
            alpha, phi, theta = sign_invariant_pair_features(
                points[i][None], normals[i][None], points[j][None], normals[j][None])
            for block, value in enumerate((alpha[0], phi[0], theta[0] / (np.pi / 2))):
                spfh[i, block * 11 + min(int(value * 11), 10)] += 1
        spfh[i] *= 100.0 / max(len(nb), 1)
    out = spfh.copy()
    for i, nb in enumerate(neighbours):
        for j in nb:
            out[i] += spfh[j] / np.linalg.norm(points[j] - points[i]) / max(len(nb), 1)
    blocks = out.reshape(n, 3, 11)
    blocks *= 100.0 / np.maximum(blocks.sum(axis=2, keepdims=True), 1e-12)
    return blocks.reshape(n, 33)


@pytest.mark.parametrize('with_open3d', [True, False])
def test_fpfh_matches_its_definition_point_by_point(with_open3d, monkeypatch):
    if not with_open3d:
        monkeypatch.setitem(sys.modules, 'open3d', None)  # the KD-tree path
    rng = np.random.default_rng(6)
    pts = box_room(rng, 500).astype(np.float64)
    normals, _ = estimate_normals(pts.astype(np.float32), 0.3)
    normals = normals.astype(np.float64)
    normals[::37] = 0.0  # points without a normal take no part
    desc = fpfh(pts, normals, radius=0.6, max_neighbors=40)  # most rows at the cap
    np.testing.assert_allclose(desc, slow_fpfh(pts, normals, 0.6, 40), atol=2e-3)


def test_context_descriptor_doubles_the_dimension():
    rng = np.random.default_rng(3)
    levels = build_pyramid(box_room(rng, 6000), 0.05, 3)
    normals, _ = estimate_normals(levels[0], 0.3)
    cloud = FeatureInput(tuple(levels), normals, 0.05)
    plain = SignInvariantFPFH(FeatureConfig()).encode(cloud)
    wide = SignInvariantFPFH(FeatureConfig(context_radius=32.0)).encode(cloud)
    assert plain.dense.shape[1] == 33 and wide.dense.shape[1] == 66
    np.testing.assert_allclose(np.linalg.norm(wide.sparse, axis=1), 1.0, rtol=1e-5)
