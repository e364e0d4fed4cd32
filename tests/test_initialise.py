"""Initialisation kernels (thesis 3.3) and the grid max-flow (2.3.3)."""

import numpy as np
import pytest

from depfusion.workers import geometry
from depfusion.workers.initialise import (
    data_penalty,
    data_visibility,
    image_contrast,
    initial_visibility,
    mean_depth,
    project_points,
)
from depfusion.workers.maxflow_grid import binary_maxflow


def _disk(h, w, cy, cx, r):
    y, x = np.mgrid[:h, :w]
    return (y - cy) ** 2 + (x - cx) ** 2 <= r * r


# --- max-flow, eqs. (2.71)-(2.72) ------------------------------------------------------
def test_maxflow_low_penalty_disk_is_source_side():
    disk = _disk(30, 40, 15, 20, 7)
    pen = np.where(disk, 0.2, 0.8)
    c = binary_maxflow(pen, 0.15)
    assert c.dtype == bool
    np.testing.assert_array_equal(c, disk)


def test_maxflow_zero_smoothness_is_threshold():
    rng = np.random.default_rng(1)
    pen = rng.uniform(0, 1, (25, 31))
    pen[np.abs(pen - 0.5) < 1e-3] = 0.3  # no ties
    np.testing.assert_array_equal(binary_maxflow(pen, 0.0), pen < 0.5)


def test_maxflow_large_smoothness_removes_single_pixel_flip():
    pen = np.full((9, 9), 0.3)
    pen[4, 4] = 0.9  # alone it would be C = 0 (gain 0.8 < 4 nu)
    pen2 = np.full((9, 9), 0.7)
    pen2[2, 6] = 0.1
    assert binary_maxflow(pen, 0.0)[4, 4] == 0
    assert binary_maxflow(pen, 0.5).all()
    assert not binary_maxflow(pen2, 0.5).any()


def test_maxflow_cost_is_minimal_on_tiny_grid():
    # brute force over all 2^9 labellings of a 3 x 3 grid: the cut minimises eq. (2.70)
    rng = np.random.default_rng(3)
    pen = rng.uniform(0, 1, (3, 3))
    nu = 0.2

    def energy(c):
        data = np.where(c, pen, 1 - pen).sum()
        pairs = (c[:, 1:] != c[:, :-1]).sum() + (c[1:, :] != c[:-1, :]).sum()
        return data + nu * pairs

    best = min(energy(np.array([(k >> i) & 1 for i in range(9)], bool).reshape(3, 3)) for k in range(512))
    assert energy(binary_maxflow(pen, nu)) == pytest.approx(best, abs=1e-9)


def test_maxflow_mask_excludes_pixels_and_their_edges():
    pen = np.full((5, 5), 0.3)
    mask = np.ones((5, 5), bool)
    mask[:, 2] = False
    pen[:, 3:] = 0.45  # weakly visible right part, would stay with neighbours anyway
    c = binary_maxflow(pen, 10.0, mask=mask)
    assert not c[:, 2].any()
    assert c[:, [0, 1, 3, 4]].all()


def test_maxflow_rejects_bad_input():
    with pytest.raises(ValueError, match="penalty"):
        binary_maxflow(np.full((3, 3), 1.5), 0.1)
    with pytest.raises(ValueError, match="smoothness"):
        binary_maxflow(np.zeros((3, 3)), -1)
    with pytest.raises(ValueError, match="mask"):
        binary_maxflow(np.zeros((3, 3)), 0.1, mask=np.ones((2, 3), bool))


# --- projection and data, eqs. (3.1)-(3.4), (3.8) ---------------------------------------
def _camera():
    K = np.array([[100.0, 0, 9.5], [0, 100.0, 7.5], [0, 0, 1]])
    return K, np.eye(3), np.zeros(3)


def test_project_points_rounds_and_drops_outside_and_behind():
    K, R, C = _camera()
    # wanted pixel coordinates (x, y) at depth 2; back-project to build the points
    pix = np.array([[3.4, 2.6], [0.0, 0.0], [19.49, 14.49], [19.6, 3.0], [-0.6, 1.0], [5.5, 6.5]])
    X = geometry.back_project(K, R, C, pix, np.full(len(pix), 2.0))
    X = np.vstack([X, [[0.0, 0.0, -1.0]]])  # behind the camera
    idx, depth = project_points(K, R, C, X, 20, 15)
    assert idx.dtype == np.int64
    expected = [3 * 20 + 3, 0, 14 * 20 + 19, -1, -1, 7 * 20 + 6, -1]
    np.testing.assert_array_equal(idx, expected)
    np.testing.assert_allclose(depth[:6], 2.0)
    assert depth[6] < 0


def test_data_visibility_and_mean_depth():
    idx = np.array([0, 5, 5, 5, -1, 11])
    dep = np.array([1.0, 2.0, 3.0, 4.0, 100.0, 7.0])
    vis = data_visibility(idx, (3, 4))
    assert vis.dtype == np.uint8
    expected = np.zeros((3, 4), np.uint8)
    expected.flat[[0, 5, 11]] = 2
    np.testing.assert_array_equal(vis, expected)
    md = mean_depth(idx, dep, (3, 4))
    assert md.dtype == np.float32
    exp = np.zeros((3, 4), np.float32)
    exp.flat[[0, 5, 11]] = [1.0, 3.0, 7.0]  # eq. (3.8): mean of 2, 3, 4 in pixel 5
    np.testing.assert_allclose(md, exp)
    with pytest.raises(ValueError, match="pixel_index"):
        data_visibility(np.array([12]), (3, 4))
    with pytest.raises(ValueError, match="depth"):
        mean_depth(idx, dep[:3], (3, 4))


# --- initial visibility, eqs. (3.5)-(3.7) -------------------------------------------------
def test_initial_visibility_fills_holes_not_far_regions():
    h, w = 40, 60
    data = np.zeros((h, w), bool)
    data[5:25, 5:25] = True
    data[14:17, 14:17] = False  # a 3 x 3 hole in the data
    data[8:12, 9] = False  # a thin gap
    vis = initial_visibility(data)
    assert vis.dtype == np.uint8
    assert (vis[data] == 2).all()
    assert (vis[14:17, 14:17] == 1).all()  # hole interpolated
    assert (vis[8:12, 9] == 1).all()
    assert (vis[:, 40:] == 0).all()  # far from data
    assert (vis[30:, :] == 0).all()
    # some rim is interpolated around the data, but not more than a few pixels
    rim = (vis == 1) & ~(np.pad(np.ones((20, 20), bool), ((5, 15), (5, 35))))
    assert rim.sum() < 4 * 20 * 3


def test_data_penalty_reading_of_eq_3_5():
    data = np.zeros((30, 30), np.uint8)
    data[:, :15] = 2
    pen = data_penalty(data, beta=0.075, data_blur_sigma_px=0.0)
    # (1 + alpha)/2 - beta - alpha/2 V: V = 2 -> 1/3 - 0.075, V = 0 -> 2/3 - 0.075
    np.testing.assert_allclose(pen[0, 0], 1 / 3 - 0.075, atol=1e-6)
    np.testing.assert_allclose(pen[0, -1], 2 / 3 - 0.075, atol=1e-6)
    blurred = data_penalty(data, beta=0.075)
    assert blurred[0, 0] == pytest.approx(1 / 3 - 0.075, abs=1e-6)
    assert np.all(np.diff(blurred[10]) >= -1e-7)  # rises monotonically away from the data
    with pytest.raises(ValueError, match="data_vis"):
        data_penalty(np.ones((3, 3), np.uint8))  # 1 is not a data label


# --- contrast, 3.3.4 ------------------------------------------------------------------------
def test_contrast_constant_is_zero_and_checkerboard_high():
    flat = np.full((12, 14, 3), 137, np.uint8)
    np.testing.assert_array_equal(image_contrast(flat), 0)
    np.testing.assert_array_equal(image_contrast(flat, normalisation="absolute"), 0)
    y, x = np.mgrid[:12, :14]
    board = np.repeat((((x + y) % 2) * 255).astype(np.uint8)[:, :, None], 3, axis=2)
    c = image_contrast(board)
    assert c.dtype == np.float32
    assert c.max() == pytest.approx(1.0)
    assert c.min() > 0.9  # every 3x3 window of a checkerboard is 4/5 or 5/4 mixed
    ca = image_contrast(board, normalisation="absolute")
    assert 0.95 < ca.min() <= ca.max() <= 1.0  # std of 5 ones, 4 zeros = 0.497


def test_contrast_step_is_local():
    img = np.zeros((10, 10, 3), np.uint8)
    img[:, 5:] = 200
    c = image_contrast(img)
    assert (c[:, 4:6] == 1).all()
    assert (c[:, :3] == 0).all() and (c[:, 7:] == 0).all()
    with pytest.raises(ValueError, match="image"):
        image_contrast(np.zeros((4, 4, 3), np.float32))
