"""Point cloud primitives against slow, independent per-point references."""

from collections import defaultdict

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cross_pcr_ros.core import pointcloud
from cross_pcr_ros.core.pointcloud import (estimate_normals, farthest_point_sampling,
                                           voxel_downsample)


@pytest.fixture
def cloud():
    rng = np.random.default_rng(3)
    # A noisy plane, a noisy sphere cap and a few isolated points far away.
    plane = np.column_stack([rng.uniform(-1, 1, (600, 2)), rng.normal(0, 0.003, 600)])
    d = rng.normal(size=(400, 3))
    sphere = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.5 + [3.0, 0.0, 0.0]
    lonely = np.array([[10.0, 10.0, 10.0], [-10.0, 5.0, 2.0]])
    return np.vstack([plane, sphere, lonely]).astype(np.float32)


def test_voxel_downsample_matches_a_dictionary_of_voxels(cloud):
    voxel = 0.13
    cells = defaultdict(list)
    for p in cloud.astype(np.float64):
        cells[tuple(np.floor(p / voxel).astype(int))].append(p)
    expected = np.array([np.mean(cells[key], axis=0) for key in sorted(cells)])
    got = voxel_downsample(cloud, voxel)
    assert got.dtype == np.float32
    assert got.shape == expected.shape
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(expected, axis=0), atol=1e-6)


def test_voxel_downsample_of_nothing():
    assert voxel_downsample(np.zeros((0, 3), np.float32), 0.1).shape == (0, 3)


@pytest.mark.parametrize('max_neighbors', [8, 300])
@pytest.mark.parametrize('chunk_rows', [None, 97])
@pytest.mark.parametrize('offset', [0.0, 1000.0])
def test_normals_match_per_point_pca(cloud, max_neighbors, chunk_rows, offset, monkeypatch):
    # chunk_rows: the row-chunked pair list of large clouds; offset: a cloud far from the
    # origin (a map in UTM-like coordinates) must not lose precision to the raw moments.
    if chunk_rows is not None:
        monkeypatch.setattr(pointcloud, 'NORMAL_CHUNK_ROWS', chunk_rows)
    cloud = (cloud.astype(np.float64) + offset).astype(np.float32)
    view = np.array([0.0, 0.0, 5.0]) + offset
    radius = 0.15
    normals, variation = estimate_normals(cloud, radius, max_neighbors=max_neighbors,
                                          viewpoint=view)
    tree = cKDTree(cloud)
    for i in range(0, len(cloud), 7):
        dist, idx = tree.query(cloud[i], k=min(max_neighbors, len(cloud)))
        idx = idx[dist <= radius]
        if len(idx) < 3:
            assert not normals[i].any()
            assert variation[i] == pytest.approx(1.0 / 3.0)
            continue
        nb = cloud[idx].astype(np.float64)
        evals, evecs = np.linalg.eigh(np.cov(nb.T, bias=True))
        n = evecs[:, 0]
        if n @ (view - cloud[i]) < 0:
            n = -n
        assert abs(float(normals[i] @ n)) == pytest.approx(1.0, abs=1e-4)
        assert float(normals[i] @ (view - cloud[i])) >= 0
        assert variation[i] == pytest.approx(evals[0] / evals.sum(), abs=1e-5)
    # The isolated points have no neighbours: zero normal.
    assert not normals[-2:].any()


def test_plane_normals_point_along_z(cloud):
    normals, _ = estimate_normals(cloud[:600], 0.15, viewpoint=np.array([0.0, 0.0, 5.0]))
    assert np.all(normals[:, 2] > 0.95)


def test_farthest_point_sampling_is_greedy_farthest(cloud):
    chosen = farthest_point_sampling(cloud, 20)
    assert len(set(chosen.tolist())) == 20
    for j in range(1, 20):
        d = np.min(np.linalg.norm(cloud[:, None] - cloud[chosen[:j]][None], axis=2), axis=1)
        assert d[chosen[j]] == pytest.approx(d.max())
