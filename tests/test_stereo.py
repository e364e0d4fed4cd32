"""Known-answer tests of the stereo kernels (workers/matching/stereo.py, pairs.py, silhouette.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tests.conftest import look_at
from depfusion.workers import geometry
from depfusion.workers.matching import pairs, silhouette, stereo

W, H = 160, 120
K = np.array([[150.0, 0.0, (W - 1) / 2], [0.0, 150.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


def _texture(seed=0, w=W, h=H):
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (h, w, 3)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 1.2)
    tex = (tex - tex.min()) / (tex.max() - tex.min()) * 200 + 40
    return tex.astype(np.uint8)


def _rot_y(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _plane_pair(C2, R2, depth=5.0):
    """Camera 1 at the origin (R = I); plane Z = depth; image 2 = warp of image 1 by the plane homography."""
    C2 = np.asarray(C2, float)
    n = np.array([0.0, 0.0, 1.0])
    Hp = K @ R2 @ (np.eye(3) - np.outer(C2, n) / depth) @ np.linalg.inv(K)  # x2 ~ Hp x1 on the plane
    img1 = _texture()
    img2 = cv2.warpPerspective(img1, Hp, (W, H), flags=cv2.INTER_LINEAR)
    valid2 = cv2.warpPerspective(np.ones((H, W), np.uint8), Hp, (W, H), flags=cv2.INTER_NEAREST) > 0
    return img1, img2, Hp, valid2


BASELINES = {
    "right": ([0.4, 0.0, 0.0], 2.0),
    "left": ([-0.4, 0.0, 0.0], -2.0),
    "down (vertical)": ([0.0, 0.4, 0.0], 0.0),
    "up (vertical)": ([0.0, -0.4, 0.0], 1.0),
}


@pytest.mark.parametrize("name", list(BASELINES))
@pytest.mark.parametrize("with_bounds", [True, False], ids=["bounds", "coarse"])
def test_plane_matches_follow_plane_homography(name, with_bounds):
    C2, yaw = BASELINES[name]
    R2 = _rot_y(yaw)
    img1, img2, Hp, valid2 = _plane_pair(C2, R2)
    bounds = np.array([[-5.0, -5.0, 4.0], [5.0, 5.0, 6.0]]) if with_bounds else None
    res = stereo.match_views(img1, img2, K, np.eye(3), np.zeros(3), K, R2, C2, bounds=bounds)
    assert res.range_source == ("bounds" if with_bounds else "coarse")
    assert res.rect.vertical == ("vertical" in name)
    expected = stereo.apply_homography(Hp, res.x1)
    inside = stereo._sample_mask(cv2.erode(valid2.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool), expected)
    err = np.linalg.norm(res.x2 - expected, axis=1)[inside]
    assert inside.sum() > 0.5 * W * H  # most of the overlap is matched
    assert np.median(err) < 0.25
    assert np.mean(err < 1.0) > 0.97
    F = geometry.fundamental_matrix(K, np.eye(3), np.zeros(3), K, R2, C2)
    assert np.median(geometry.epipolar_distance(F, res.x1, res.x2)) < 0.05


@pytest.mark.parametrize("C2", [[0.5, 0, 0], [-0.5, 0, 0], [0, 0.5, 0], [0, -0.5, 0], [0.3, -0.4, 0.1]])
def test_rectification_rows_agree_and_disparity_positive(C2):
    rng = np.random.default_rng(3)
    C1 = np.array([0.0, 0.0, -4.0])
    R1 = look_at(C1, (0, 0, 0))
    C2 = C1 + np.asarray(C2, float)
    R2 = look_at(C2, (0.1, 0.0, 0.0))
    rect = stereo.rectify_pair(K, R1, C1, K, R2, C2, (W, H), (W, H))
    X = rng.uniform(-0.5, 0.5, (100, 3))
    x1, _ = geometry.project(K, R1, C1, X)
    x2, _ = geometry.project(K, R2, C2, X)
    r1 = stereo.apply_homography(rect.H1, x1)
    r2 = stereo.apply_homography(rect.H2, x2)
    np.testing.assert_allclose(r1[:, 1], r2[:, 1], atol=1e-6)  # horizontal epipolar lines
    d = r1[:, 0] - r2[:, 0]
    # x2 = x1 - d with f B / z > 0 whatever the baseline direction (canvases add a constant)
    assert np.all(d - (rect.K1[0, 2] - rect.K2[0, 2]) > 0)
    z = ((X - C1) @ rect.R.T)[:, 2]
    np.testing.assert_allclose(d, rect.disparity_of_depth(z), atol=1e-6)
    rng_box = stereo.disparity_range_from_box(rect, C1, np.array([[-0.5] * 3, [0.5] * 3]))
    assert rng_box[0] <= d.min() and d.max() <= rng_box[1]
    # the rectified images are rotated, never mirrored
    assert np.linalg.det(rect.H1) > 0 and np.linalg.det(rect.H2) > 0
    assert np.linalg.det(rect.R) == pytest.approx(1.0)
    assert rect.vertical == (abs(C2 - C1)[1] > abs(C2 - C1)[0])


def test_rectification_rejects_coincident_centres():
    with pytest.raises(ValueError, match="coincide"):
        stereo.rectify_pair(K, np.eye(3), np.zeros(3), K, np.eye(3), np.zeros(3), (W, H), (W, H))


@pytest.mark.parametrize("shift,min_disparity", [(7.5, 0), (-5.25, -16), (20.0, 16)])
def test_sgbm_subpixel_shift(shift, min_disparity):
    left = _texture(1)
    M = np.array([[1.0, 0.0, -shift], [0.0, 1.0, 0.0]])  # right(u) = left(u + shift): d = shift
    right = cv2.warpAffine(left, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    d = stereo.sgbm_disparity(left, right, min_disparity=min_disparity, num_disparities=32)
    core = d[10:-10, 30:-30]
    assert np.mean(np.isfinite(core)) > 0.95  # padding: no column lost to the search range
    assert np.nanmedian(core) == pytest.approx(shift, abs=0.2)  # SGBM's parabola fit locks a little
    assert set(np.unique(np.round(core[np.isfinite(core)] * 16) % 16)) - {0} or shift == int(shift)  # sub-pixel
    with pytest.raises(ValueError, match="num_disparities"):
        stereo.sgbm_disparity(left, right, min_disparity=0, num_disparities=20)


def test_left_right_check_removes_inconsistent_region():
    dl = np.full((20, 40), 5.0, np.float32)
    dr = np.full((20, 40), 5.0, np.float32)
    dr[5:10, 20:30] = 9.0  # the right view disagrees here
    out = stereo.left_right_check(dl, dr, max_diff=1.0)
    bad = np.zeros_like(dl, bool)
    bad[5:10, 25:35] = True  # left pixels u with u - 5 in 20..29
    bad[:, :5] = True  # u - 5 < 0: no partner
    assert np.all(np.isnan(out[bad]))
    np.testing.assert_array_equal(out[~bad], 5.0)
    dl[0, 10] = np.nan
    assert np.isnan(stereo.left_right_check(dl, dr)[0, 10])


def test_sgbm_left_right_maps_agree_on_shift():
    left = _texture(2)
    right = np.ascontiguousarray(np.roll(left, -6, axis=1))  # right(u) = left(u + 6)
    dL, dR = stereo.sgbm_left_right(left, right, min_disparity=0, num_disparities=16)
    assert np.nanmedian(dL[:, 20:-20]) == pytest.approx(6, abs=0.1)
    assert np.nanmedian(dR[:, 20:-20]) == pytest.approx(6, abs=0.1)


def test_filter_speckles_removes_small_blobs():
    d = np.full((40, 40), 10.0, np.float32)
    d[5:8, 5:8] = 30.0  # 9-pixel speckle
    d[20:35, 20:35] = 20.0  # large region survives
    d[0, 39] = np.nan
    out = stereo.filter_speckles(d, max_size=20, max_diff=1.0)
    assert np.all(np.isnan(out[5:8, 5:8]))
    np.testing.assert_array_equal(out[20:35, 20:35], 20.0)
    assert np.isnan(out[0, 39])
    assert out[0, 0] == 10.0
    np.testing.assert_array_equal(stereo.filter_speckles(d, max_size=5)[5:8, 5:8], 30.0)


def test_disparity_to_matches_identity_and_known_homographies():
    d = np.full((4, 6), np.nan, np.float32)
    d[1, 2] = 1.5
    d[3, 5] = 4.0
    d[2, 2] = 0.0  # invalid
    d[0, 0] = -1.0  # invalid
    x1, x2 = stereo.disparity_to_matches(d, np.eye(3), np.eye(3))
    np.testing.assert_allclose(x1, [[2, 1], [5, 3]])
    np.testing.assert_allclose(x2, [[0.5, 1], [1, 3]])
    H1 = np.array([[2.0, 0, 3], [0, 2.0, -1], [0, 0, 1]])  # original -> rectified
    H2 = np.array([[0.0, 1, 0], [-1, 0, 10], [0, 0, 1]])
    y1, y2 = stereo.disparity_to_matches(d, H1, H2)
    np.testing.assert_allclose(stereo.apply_homography(H1, y1), x1, atol=1e-12)
    np.testing.assert_allclose(stereo.apply_homography(H2, y2), x2, atol=1e-12)
    z1, z2 = stereo.disparity_to_matches(d, np.eye(3), np.eye(3), shape1=(4, 6), shape2=(4, 1))
    np.testing.assert_allclose(z1, [[2, 1]])  # (1, 3) in view 2 is outside a 1 px wide image
    mask = np.zeros((4, 6), bool)
    mask[3, 5] = True
    m1, _ = stereo.disparity_to_matches(d, np.eye(3), np.eye(3), mask=mask)
    np.testing.assert_allclose(m1, [[5, 3]])
    with pytest.raises(ValueError, match="mask"):
        stereo.disparity_to_matches(d, np.eye(3), np.eye(3), mask=mask[:2])


def test_foreground_masks_drop_dark_matches():
    img1, img2, Hp, _ = _plane_pair([0.4, 0, 0], _rot_y(2.0))
    fg1 = np.ones((H, W), bool)
    fg1[:, : W // 2] = False  # pretend the left half of view 1 is background
    res = stereo.match_views(img1, img2, K, np.eye(3), np.zeros(3), K, _rot_y(2.0), [0.4, 0, 0], foreground1=fg1)
    assert len(res.x1) > 1000
    assert np.all(res.x1[:, 0] >= W // 2 - 0.5)


def test_box_filter_drops_points_outside_bounds():
    img1, img2, _, _ = _plane_pair([0.4, 0, 0], _rot_y(2.0))
    # the plane is at Z = 5; a box that only holds its upper half (y < 0 in camera 1)
    bounds = np.array([[-5.0, -5.0, 4.0], [5.0, 0.0, 6.0]])
    res = stereo.match_views(img1, img2, K, np.eye(3), np.zeros(3), K, _rot_y(2.0), [0.4, 0, 0], bounds=bounds,
                             box_margin=0.0)
    assert len(res.x1) > 1000
    assert np.all(res.x1[:, 1] <= K[1, 2] + 1.0)
    assert stereo.points_in_box(np.array([[0, 0, 5.0], [0, 1, 5.0]]), bounds).tolist() == [True, False]


def test_optical_axes_convergence():
    X = stereo.optical_axes_convergence([-1, 0, 0], [1, 0, 1], [1, 0, 0], [-1, 0, 1])
    np.testing.assert_allclose(X, [0, 0, 1], atol=1e-12)
    assert stereo.optical_axes_convergence([0, 0, 0], [0, 0, 1], [1, 0, 0], [0, 0, 1]) is None  # parallel
    assert stereo.optical_axes_convergence([-1, 0, 0], [-1, 0, 1], [1, 0, 0], [1, 0, 1]) is None  # behind


def _ring(n=12, radius=3.0):
    C, d = [], []
    for k in range(n):
        a = 2 * np.pi * k / n
        c = np.array([radius * np.cos(a), 0.0, radius * np.sin(a)])
        C.append(c)
        d.append(look_at(c, (0, 0, 0))[2])
    return np.array(C), np.array(d)


def test_pairs_on_a_ring_pick_neighbours():
    C, d = _ring(12)
    np.testing.assert_allclose(pairs.scene_centre(C, d), 0, atol=1e-9)
    chosen = pairs.choose_pairs(C, d, max_pairs_per_camera=2)
    assert sorted(chosen) == sorted(tuple(sorted((k, (k + 1) % 12))) for k in range(12))
    for m in (1, 3, 4):
        chosen = pairs.choose_pairs(C, d, max_pairs_per_camera=m)
        counts = np.bincount(np.ravel(chosen), minlength=12)
        assert counts.max() <= m
        assert all(min(abs(i - j), 12 - abs(i - j)) <= (m + 1) // 2 for i, j in chosen)  # nearest first
    one = pairs.choose_pairs(C, d, max_pairs_per_camera=1)
    used = {c for p in one for c in p}
    assert len(used) == 2 * len(one)  # no camera twice
    assert all(k in used or (k + 1) % 12 in used for k in range(12))  # maximal: no neighbour pair left


def test_pairs_respect_angle_and_baseline_limits():
    C, d = _ring(12)  # neighbours 30 degrees apart, baseline / depth = 0.52
    assert pairs.choose_pairs(C, d, min_angle=35.0) == []  # 60 deg pairs exceed the default view angle
    wide = pairs.choose_pairs(C, d, min_angle=35.0, max_view_angle=90, max_baseline_ratio=2.0)
    assert wide and all(min(abs(i - j), 12 - abs(i - j)) == 2 for i, j in wide)
    assert pairs.choose_pairs(C, d, max_baseline_ratio=0.4) == []
    C2 = np.vstack([C, [[0.0, 0.0, 3.05]]])  # a camera looking away from the centre
    d2 = np.vstack([d, [[0.0, 0.0, 1.0]]])
    assert all(12 not in p for p in pairs.choose_pairs(C2, d2, max_pairs_per_camera=3))
    with pytest.raises(ValueError, match="max_pairs_per_camera"):
        pairs.choose_pairs(C, d, max_pairs_per_camera=0)


def test_silhouette_recipe_closes_holes_and_thresholds():
    img = np.zeros((80, 80, 3), np.uint8)
    cv2.circle(img, (40, 40), 25, (0, 0, 200), -1)  # bright in one channel only
    img[38:42, 38:42] = 10  # small dark hole inside
    img[5, 5] = (40, 40, 40)  # below 0.19 * 255
    fg = silhouette.foreground_mask(img)
    assert fg[40, 40] == 0 and fg[20, 40] and not fg[5, 5]
    sil = silhouette.silhouette_mask(img)
    assert sil[40, 40]  # hole closed by dilate 10 / erode 7
    assert sil[40, 40 + 27] and not sil[40, 40 + 31]  # grows by about 3 px
    with pytest.raises(ValueError, match="threshold"):
        silhouette.foreground_mask(img, threshold=1.5)
