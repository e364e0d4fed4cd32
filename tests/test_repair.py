"""Repair of correspondences, thesis 3.5.6."""

import numpy as np
import pytest

from depfusion.storage.scene import Camera
from depfusion.workers.repair import mark_data_visibility, pixel_index, repair_correspondences

H, W = 30, 40


def cam(cid, C):
    K = np.array([[40.0, 0, 19.5], [0, 40.0, 14.5], [0, 0, 1]])
    return Camera(cid, f"images/{cid}.png", W, H, K, np.eye(3), np.asarray(C, float))


A, B = cam("a", [0, 0, 0]), cam("b", [1.0, 0, 0])


def state():
    vis_a = np.full((H, W), 2, np.uint8)
    vis_b = np.full((H, W), 2, np.uint8)
    dep_a = np.full((H, W), 4.0)
    dep_b = np.full((H, W), 5.0)
    return vis_a, vis_b, dep_a, dep_b


def test_pixel_index_rounds_and_rejects():
    X = np.array([[0.0, 0.0, 4.0], [0.0, 0.0, -4.0], [10.0, 0.0, 1.0]])
    idx = pixel_index(A, X)
    assert idx.tolist() == [20 + 14 * 40, -1, -1]  # (19.5, 14.5) rounds half to even: (20, 14)


def test_single_sided_repair_back_projects_in_that_camera():
    vis_a, vis_b, dep_a, dep_b = state()
    X = np.array([[0.1, 0.2, 3.0], [0.3, 0.1, 6.0], [0.0, 0.0, 5.0]])
    pa = np.array([10 + 5 * 40, 30 + 20 * 40, 7])
    pb = np.array([12 + 6 * 40, 20 + 14 * 40, 8])
    vis_a.reshape(-1)[pa[0]] = 1  # row 0: only i has v = 1
    vis_b.reshape(-1)[pb[1]] = 1  # row 1: only j has v = 1
    # row 2: both data-supported: untouched
    res = repair_correspondences(X, A, B, pa, pb, vis_a, vis_b, dep_a, dep_b)
    assert res.n_split == 0 and res.n_repaired == 2
    # eq. (3.21): X = C_a + 4 K^-1 (10, 5, 1) = 4 ((10 - 19.5) / 40, (5 - 14.5) / 40, 1)
    assert np.allclose(res.X[0], [-0.95, -0.95, 4.0])
    # eq. (3.22): X = C_b + 5 K^-1 (20, 14, 1) = (1 + 5 * 0.5 / 40, 5 * -0.5 / 40, 5)
    assert np.allclose(res.X[1], [1.0625, -0.0625, 5.0])
    assert np.array_equal(res.X[2], X[2])
    assert res.moved.tolist() == [True, True, False]
    assert res.source.tolist() == [0, 1, 2]
    # re-projected pixels: row 0 lands back on pixel (10, 5) of a
    assert res.pixel_index_i[0] == pa[0]
    assert res.pixel_index_j[1] == pb[1]
    assert res.pixel_index_i[2] == pa[2] and res.pixel_index_j[2] == pb[2]
    assert res.pixel_index_j[0] == pixel_index(B, res.X[:1])[0]


def test_two_sided_repair_splits():
    vis_a, vis_b, dep_a, dep_b = state()
    X = np.array([[0.1, 0.2, 3.0]])
    pa = np.array([10 + 5 * 40])
    pb = np.array([20 + 14 * 40])
    vis_a.reshape(-1)[pa] = 1
    vis_b.reshape(-1)[pb] = 1
    res = repair_correspondences(X, A, B, pa, pb, vis_a, vis_b, dep_a, dep_b)
    assert res.n_split == 1 and res.X.shape == (2, 3)
    assert np.allclose(res.X[0], [-0.95, -0.95, 4.0])  # back-projection in i
    assert np.allclose(res.X[1], [1.0625, -0.0625, 5.0])  # new one from j
    assert res.moved.tolist() == [True, True] and res.source.tolist() == [0, 0]
    assert res.pixel_index_j[1] == pb[0] and res.pixel_index_i[0] == pa[0]
    # the data visibility moves with the repaired correspondences (3.5.5)
    new_a = mark_data_visibility(vis_a, res.pixel_index_i[res.moved])
    assert new_a.reshape(-1)[pa[0]] == 2 and vis_a.reshape(-1)[pa[0]] == 1


def test_supporting_camera_counts_as_visible():
    vis_a, _, dep_a, _ = state()
    X = np.array([[0.1, 0.2, 3.0], [0.2, 0.2, 3.0]])
    pa = np.array([10 + 5 * 40, 11 + 5 * 40])
    pb = np.array([12, -1])
    vis_a.reshape(-1)[pa] = 1
    res = repair_correspondences(X, A, B, pa, pb, vis_a, None, dep_a, None)
    assert res.n_split == 0 and res.n_repaired == 2
    assert np.allclose(res.X[0], [-0.95, -0.95, 4.0])


def test_bad_shapes_raise():
    vis_a, vis_b, dep_a, dep_b = state()
    with pytest.raises(ValueError, match="pixel_index_j"):
        repair_correspondences(np.zeros((2, 3)), A, B, [0, 1], [0], vis_a, vis_b, dep_a, dep_b)
    with pytest.raises(ValueError, match="depth_i"):
        repair_correspondences(np.zeros((1, 3)), A, B, [0], [0], vis_a, vis_b, dep_a[:5], dep_b)
