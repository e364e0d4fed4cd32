"""Visibility kernels (thesis 3.6): penalties and the two max-flow passes."""

import numpy as np
import pytest

from depfusion.workers.initialise import data_penalty
from depfusion.workers.visibility import (
    colour_consistent,
    depth_error_8,
    estimate_visibility,
    far_side_colour_test,
    gather_colours,
    image_colour_error,
    invisible_histogram,
    residual_sigma,
)

BLUE = (0, 0, 255)
RED = (255, 0, 0)


# --- colour error, eq. (3.23) ----------------------------------------------------------------
def test_image_colour_error_mean_per_pixel_and_clip():
    img = np.zeros((3, 4, 3), np.uint8)
    img[1, 1] = (255, 255, 255)
    idx = np.array([5, 5, 0, -1, 7])
    cj = np.array([[255, 255, 255], [255, 255, 0], [0, 0, 255], [9, 9, 9], [51, 0, 0]], np.uint8)
    pen = image_colour_error(img, idx, cj, sigma_image_sq=2.0)
    # pixel 5: differences 0 and 1 (one channel) -> mean 0.5 / (2 * 2) = 0.125
    assert pen[1, 1] == pytest.approx(0.125)
    assert pen[0, 0] == pytest.approx(1.0 / 4.0)
    assert pen[1, 3] == pytest.approx(0.2**2 / 4.0)
    assert pen.sum() == pytest.approx(0.125 + 0.25 + 0.01)
    # with the default sigma_I^2 = 0.16 a full channel difference saturates
    assert image_colour_error(img, idx, cj)[0, 0] == 1.0
    # float colours are taken as [0, 1]
    pen_f = image_colour_error(img, idx, cj / 255.0, sigma_image_sq=2.0)
    np.testing.assert_allclose(pen_f, pen, atol=1e-7)
    with pytest.raises(ValueError, match="colours_j"):
        image_colour_error(img, idx, cj[:2])


def test_gather_colours():
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    out = gather_colours(img, np.array([4, -1, 0]))
    np.testing.assert_array_equal(out, [img[1, 1], [0, 0, 0], img[0, 0]])


# --- depth error with residual, eqs. (3.24)-(3.26) -------------------------------------------
def test_residual_sigma():
    depth = np.full((2, 3), 2.0)
    residual = np.array([[1.0, 1.0, 1.0], [10.0, 0.1, 1e6]])
    vis = np.ones((2, 3), bool)
    vis[1, 2] = False  # invisible: not in the median, variance 1
    s = residual_sigma(residual, depth, vis, sigma_lambda0_sq=1e-4, max_ratio=10.0)
    # median residual 1: typical pixels get sigma0^2 lambda^2
    np.testing.assert_allclose(s[0], 4e-4, rtol=1e-6)
    np.testing.assert_allclose(s[1, :2], [4e-5, 4e-3], rtol=1e-6)  # ten times the residual -> a tenth
    assert s[1, 2] == 1.0
    # scale-free: doubling all depths scales the variance by four, scaling residuals changes nothing
    s2 = residual_sigma(residual * 7.0, depth * 2.0, vis, sigma_lambda0_sq=1e-4)
    np.testing.assert_allclose(s2[vis], 4 * s[vis], rtol=1e-6)
    with pytest.raises(ValueError, match="sigma_lambda0_sq"):
        residual_sigma(residual, depth, vis, sigma_lambda0_sq=0.0)


def test_depth_error_8_outlier_and_neighbours():
    depth = np.ones((9, 9))
    depth[4, 4] = 1.1
    vis = np.ones((9, 9), bool)
    vis[0, :] = False
    depth[0, :] = 50.0  # invisible: must not count
    err = depth_error_8(depth, vis, 0.5, reference="thesis")
    assert err[4, 4] == pytest.approx(0.01, rel=1e-5)  # mean over 8 of 0.01 / (2 * 0.5)
    assert err[3, 3] == pytest.approx(0.01 / 8, rel=1e-5)
    assert err[1, 4] == 0.0  # its row-0 neighbours are invisible
    assert err[0, 4] == 0.0
    # per-pixel sigma^2 and the border average over the available neighbours only
    sig = np.full((9, 9), 0.5)
    sig[4, 4] = 0.05
    err2 = depth_error_8(depth, vis, sig, reference="thesis")
    assert err2[4, 4] == pytest.approx(0.1, rel=1e-5)
    d = np.zeros((3, 3))
    d[0, 0] = 1.0
    e = depth_error_8(d, np.ones((3, 3), bool), 0.5, reference="thesis")
    assert e[0, 0] == pytest.approx(1.0)  # 3 neighbours, each 1, mean 1 / (2 * 0.5)
    with pytest.raises(ValueError, match="residual_sigma_sq"):
        depth_error_8(d, np.ones((3, 3), bool), 0.0)


def test_depth_error_8_thesis_is_eq_3_24_as_printed():
    """d_p = 1 / (2 sigma_p^2 |N(p|V)|) sum_{q in N8(p|V)} (lambda_p - lambda_q)^2, by hand on a 2 x 3 grid."""
    from depfusion.workers.options import FusionOptions

    depth = np.array([[1.0, 2.0, 4.0], [3.0, 5.0, 60.0]])
    vis = np.array([[True, True, True], [True, True, False]])  # the 60 is hidden: no neighbour of anyone
    sig = np.array([[0.5, 0.25, 0.5], [0.5, 2.0, 0.5]])
    reference = FusionOptions(depth_error_reference="thesis").depth_error_reference
    err = depth_error_8(depth, vis, sig, reference=reference)
    expected = np.array([
        [(1 + 4 + 16) / (2 * 0.5 * 3),            # (0, 0): 2, 3, 5
         (1 + 4 + 1 + 9) / (2 * 0.25 * 4),        # (0, 1): 1, 4, 3, 5
         (4 + 1) / (2 * 0.5 * 2)],                # (0, 2): 2, 5
        [(4 + 1 + 4) / (2 * 0.5 * 3),             # (1, 0): 1, 2, 5
         (16 + 9 + 1 + 4) / (2 * 2.0 * 4),        # (1, 1): 1, 2, 4, 3
         0.0],                                    # hidden
    ])
    np.testing.assert_allclose(err, expected, rtol=1e-6)
    # the default compares with the mean of opposite neighbours: (0, 1) has one visible pair, (0, 0)-(0, 2);
    # (1, 1)'s only pair in the grid, (1, 0)-(1, 2), is hidden, so it keeps the 8-neighbour form
    planar = depth_error_8(depth, vis, sig)
    assert planar[0, 1] == pytest.approx((2 - (1 + 4) / 2) ** 2 / (2 * 0.25 * 1), rel=1e-6)
    assert planar[1, 1] == pytest.approx(expected[1, 1], rel=1e-6)
    with pytest.raises(ValueError, match="reference must be one of thesis, planar, got 'flat'"):
        depth_error_8(depth, vis, sig, reference="flat")


def test_depth_error_8_planar_ignores_slopes_not_outliers():
    yy, xx = np.mgrid[0:9, 0:9]
    plane = 2.0 + 0.02 * xx + 0.01 * yy  # a sloped plane: 1% depth change a pixel
    vis = np.ones((9, 9), bool)
    err = depth_error_8(plane, vis, 0.5)
    corners = np.zeros((9, 9), bool)
    corners[::8, ::8] = True  # no opposite pair at all: they fall back to (3.24)
    assert np.max(err[~corners]) < 1e-12 and np.all(err[corners] > 0)
    assert np.min(depth_error_8(plane, vis, 0.5, reference="thesis")[1:-1, 1:-1]) > 1e-5  # literal (3.24) flags it
    bumped = plane.copy()
    bumped[4, 4] += 0.1
    err = depth_error_8(bumped, vis, 0.5)
    assert err[4, 4] == pytest.approx(0.01, rel=1e-6)  # 4 opposite pairs, each 0.1^2, / (2 * 0.5)
    assert err[3, 3] == pytest.approx(0.05**2 / 4, rel=1e-6)  # only its diagonal pair sees the bump
    # the border pixel has no opposite pair in x: its vertical pair still counts
    assert err[0, 4] == pytest.approx(0.0, abs=1e-12)


# --- invisible histogram, eqs. (3.27)-(3.28) -------------------------------------------------
def test_invisible_histogram_matches_background_colour():
    img = np.zeros((20, 30, 3), np.uint8)
    img[:, :] = RED
    img[:, :10] = BLUE
    img[:, 10:13] = (2, 1, 254)  # same bin as blue (width 4)
    vis = np.ones((20, 30), bool)
    vis[:, :10] = False
    h = invisible_histogram(img, vis)
    assert h.dtype == np.float32
    np.testing.assert_allclose(h[:, :13], 1.0)  # all invisible pixels share that bin
    np.testing.assert_array_equal(h[:, 14:], 0.0)
    # nothing invisible -> no response
    np.testing.assert_array_equal(invisible_histogram(img, np.ones((20, 30), bool)), 0)


def test_invisible_histogram_inhomogeneous_background_is_suppressed():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (40, 40, 3)).astype(np.uint8)
    vis = np.zeros((40, 40), bool)
    h = invisible_histogram(img, vis)  # every bin holds << 2 % of the pixels
    np.testing.assert_array_equal(h, 0)
    h0 = invisible_histogram(img, vis, histogram_threshold=0.0)
    assert 0 < h0.max() < 0.02


# --- the two max-flow passes, 3.6.4 -----------------------------------------------------------
def _zeros(shape):
    return np.zeros(shape, np.float32)


def test_plane_outlier_is_hidden_data_and_stays_visible():
    shape = (20, 20)
    data = np.full(shape, 2, np.uint8)
    depth = np.ones(shape)
    depth[10, 10] = 1.1
    vis = data > 0
    derr = depth_error_8(depth, vis, 0.01 / 1.8)  # outlier 0.9, neighbours 0.11
    assert derr[10, 10] == pytest.approx(0.9, rel=1e-4)
    pen = data_penalty(data)
    v = estimate_visibility(data, _zeros(shape), invisible_histogram(
        np.zeros(shape + (3,), np.uint8), vis), derr, pen)
    expected = np.full(shape, 2, np.uint8)
    expected[10, 10] = 1  # data hidden, depth to be interpolated
    np.testing.assert_array_equal(v, expected)


def test_overlap_border_in_background_colour_is_hidden():
    shape = (24, 40)
    img = np.zeros(shape + (3,), np.uint8)
    img[:] = RED
    img[:, :15] = BLUE  # background
    data = np.zeros(shape, np.uint8)
    data[:, 11:] = 2  # stereo overlapped the object by 4 px into the background
    vis = data > 0  # current visibility: background hidden
    hist = invisible_histogram(img, vis)
    v = estimate_visibility(data, _zeros(shape), hist, _zeros(shape), data_penalty(data))
    assert (v[:, :15] == 0).all()  # the overlap strip is hidden
    assert (v[:, 16:] == 2).all()
    assert (v[:, 15] == 2).all()


def test_colour_error_hides_data_and_holes_are_filled():
    shape = (30, 30)
    data = np.zeros(shape, np.uint8)
    data[5:25, 5:25] = 2
    data[13:16, 13:16] = 0  # a hole in the data
    cerr = _zeros(shape)
    cerr[5:9, 18:25] = 1.0  # inconsistent colours across the cameras
    v = estimate_visibility(data, cerr, _zeros(shape), _zeros(shape), data_penalty(data))
    assert (v[13:16, 13:16] == 1).all()
    assert (v[5:9, 18:25] == 0).all()
    assert (v[10:25, 5:12] == 2).all()
    assert (v[:, 28:] == 0).all() and (v[28:, :] == 0).all()
    disc = np.zeros(shape, bool)
    disc[20, :] = True
    v2 = estimate_visibility(
        data, cerr, _zeros(shape), _zeros(shape), data_penalty(data), discontinuity=disc
    )
    assert (v2[20] == 0).all()
    np.testing.assert_array_equal(v2[~disc], v[~disc])
    with pytest.raises(ValueError, match="depth_error"):
        estimate_visibility(data, cerr, cerr, -cerr - 1, cerr)
    with pytest.raises(ValueError, match="data_vis"):
        estimate_visibility(np.ones(shape, np.uint8), cerr, cerr, cerr, cerr)


def _two_planes(rng):
    """Fronto-parallel cameras (f = 100, principal point (40, 10), 80 x 20) at
    x = 0, +0.5, -0.5: a background plane z = 10 (disparity 5 px) and a
    foreground plane z = 5 for world x < 0 (disparity 10 px), each with a
    random colour per pixel-sized cell, so projections at the true depths
    land exactly on pixel centres of the same colour."""
    f, cx, cy, w, h = 100.0, 40.0, 10.0, 80, 20
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    bg = rng.integers(0, 256, (400, h, 3), dtype=np.uint8)  # cell n = round(10 x)
    fg = rng.integers(0, 256, (400, h, 3), dtype=np.uint8)  # cell m = round(20 x)
    u = np.arange(w)

    def render(cx_cam):
        x_fg = cx_cam + (u - cx) * 5 / f
        front = x_fg < -1e-9
        img = np.where(front[None, :, None], fg[np.round(20 * x_fg).astype(int) + 200][:, np.arange(h)].transpose(1, 0, 2),
                       bg[np.round(10 * (cx_cam + (u - cx) * 10 / f)).astype(int) + 200][:, np.arange(h)].transpose(1, 0, 2))
        depth = np.where(front, 5.0, 10.0)[None, :].repeat(h, 0)
        return np.ascontiguousarray(img), depth

    cams = {c: (K, np.eye(3), np.array([c, 0.0, 0.0])) for c in (0.0, 0.5, -0.5)}
    return cams, {c: render(c) for c in cams}


def test_far_side_colour_test_flags_the_fattened_foreground_only():
    rng = np.random.default_rng(3)
    cams, views = _two_planes(rng)
    image, truth = views[0.0]
    depth = truth.copy()
    depth[:, 40:42] = 5.0  # the foreground fattened by 2 px into the background (its edge is at u = 40)
    others = [cams[c] + (views[c][0],) for c in (0.5, -0.5)]
    flagged = far_side_colour_test(depth, np.ones(depth.shape, bool), image, cams[0.0], others, window_px=3)
    assert flagged[:, 40:42].all()  # the far side (z = 10) matches their colour exactly
    assert not flagged[:, :40].any() and not flagged[:, 42:].any()  # true depths: own error 0
    # the true map has nothing to flag; a looser ratio does not change that
    assert not far_side_colour_test(truth, np.ones(truth.shape, bool), image, cams[0.0], others, colour_ratio=1.0).any()
    # hidden pixels are neither tested nor a far side
    vis = np.ones(depth.shape, bool)
    vis[:, 42:] = False
    assert not far_side_colour_test(depth, vis, image, cams[0.0], others).any()


def test_far_side_colour_test_checks_arguments():
    cams, views = _two_planes(np.random.default_rng(0))
    image, depth = views[0.0]
    vis = np.ones(depth.shape, bool)
    with pytest.raises(ValueError, match="window_px"):
        far_side_colour_test(depth, vis, image, cams[0.0], [], window_px=0)
    with pytest.raises(ValueError, match="colour_ratio"):
        far_side_colour_test(depth, vis, image, cams[0.0], [], colour_ratio=0)
    with pytest.raises(ValueError, match="visible"):
        far_side_colour_test(depth, vis[:, :5], image, cams[0.0], [])


def test_colour_consistent_confirms_true_depths_only():
    rng = np.random.default_rng(5)
    cams, views = _two_planes(rng)
    image, truth = views[0.0]
    others = [cams[c] + (views[c][0],) for c in (0.5, -0.5)]
    cand = np.zeros(truth.shape, bool)
    cand[5:15, 10:70] = True
    ok = colour_consistent(truth, cand, image, cams[0.0], others)
    # true depths land on the same colour (error 0) in both cameras, except the background's 5 px
    # beside the foreground's edge (u = 40), which one of the two cameras sees occluded
    assert ok[5:15, 10:40].all() and ok[5:15, 45:70].all() and not ok[:, 40:45].any() and not ok[~cand].any()
    assert colour_consistent(truth, cand, image, cams[0.0], others, min_cameras=1)[5:15, 10:70].all()
    wrong = truth * 1.3  # off the surface: random colours elsewhere
    bad = colour_consistent(wrong, cand, image, cams[0.0], others)
    assert bad.mean() < 0.05
    # min_cameras: with a camera that sees something else, the other one confirms alone (1) but not
    # as one of two (2, the default); a single other camera is never enough for 2
    blind = [others[0], others[1][:3] + (np.zeros_like(image),)]
    alone = colour_consistent(truth, cand, image, cams[0.0], blind, min_cameras=1)
    assert alone[5:15, 10:40].all() and alone[5:15, 45:70].all()
    assert not colour_consistent(truth, cand, image, cams[0.0], blind).any()
    assert not colour_consistent(truth, cand, image, cams[0.0], others[:1]).any()
    assert not colour_consistent(truth, cand, image, cams[0.0], []).any()
    assert not colour_consistent(np.zeros_like(truth), cand, image, cams[0.0], others).any()  # no depth


def test_colour_consistent_checks_arguments():
    cams, views = _two_planes(np.random.default_rng(0))
    image, depth = views[0.0]
    cand = np.ones(depth.shape, bool)
    with pytest.raises(ValueError, match="colour_floor"):
        colour_consistent(depth, cand, image, cams[0.0], [], colour_floor=-1)
    with pytest.raises(ValueError, match="candidates"):
        colour_consistent(depth, cand[:, :5], image, cams[0.0], [])
    with pytest.raises(ValueError, match="min_cameras"):
        colour_consistent(depth, cand, image, cams[0.0], [], min_cameras=0)
    with pytest.raises(ValueError, match="others"):
        colour_consistent(depth, cand, image, cams[0.0], [cams[0.5]])


# --- compiled kernels against the vectorised definitions they replaced -------------------------
def _depth_error_8_reference(depth, visible, sig, planar):
    lam = np.where(visible, depth, 0.0).astype(np.float64)
    h, w = lam.shape
    pl, pv = np.pad(lam, 1), np.pad(visible, 1)
    total, count = np.zeros((h, w)), np.zeros((h, w))
    for dy, dx in [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]:
        nb = pl[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
        nv = pv[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] & visible
        total += np.where(nv, (lam - nb) ** 2, 0.0)
        count += nv
    if planar:
        ptotal, pcount = np.zeros((h, w)), np.zeros((h, w))
        for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
            a = pl[1 - dy : 1 - dy + h, 1 - dx : 1 - dx + w]
            b = pl[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            both = pv[1 - dy : 1 - dy + h, 1 - dx : 1 - dx + w] & pv[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] & visible
            ptotal += np.where(both, (lam - 0.5 * (a + b)) ** 2, 0.0)
            pcount += both
        total, count = np.where(pcount > 0, ptotal, total), np.where(pcount > 0, pcount, count)
    out = np.zeros((h, w))
    np.divide(total, 2.0 * sig * count, out=out, where=count > 0)
    return out.astype(np.float32)


@pytest.mark.parametrize("shape", [(1, 5), (5, 1), (19, 23)])
def test_compiled_penalties_equal_their_definitions(shape):
    """Bit for bit on any machine: the kernels do the definitions' IEEE operations in their order, with no
    BLAS or libm call (numba fuses no multiply-adds without fastmath)."""
    from scipy import ndimage

    rng = np.random.default_rng(11)
    h, w = shape
    img = rng.integers(0, 256, shape + (3,), dtype=np.uint8)
    img[: h // 2 + 1] //= 64  # few colours: equal shares, ties in the median
    for p in (0.3, 0.8):
        visible = rng.random(shape) < p
        # eqs. (3.27)-(3.28): share of the invisible pixels in the bin, 3 x 3 median (reflect), threshold
        for wbin, h0 in ((4, 0.02), (32, 0.2), (1, 0.0)):
            nb = 256 // wbin
            q = (img // wbin).astype(np.int64)
            bins = (q[:, :, 0] * nb + q[:, :, 1]) * nb + q[:, :, 2]
            hist = np.bincount(bins[~visible], minlength=nb**3) / np.count_nonzero(~visible)
            ref = ndimage.median_filter(hist[bins], size=3, mode="reflect")
            ref = np.where(ref >= h0, ref, 0.0).astype(np.float32)
            np.testing.assert_array_equal(invisible_histogram(img, visible, histogram_bin_width=wbin,
                                                              histogram_threshold=h0), ref)
        # eq. (3.24)
        depth = (rng.random(shape) * 4 + 1).astype(np.float32)
        sig = (rng.random(shape) + 0.5).astype(np.float32)
        for planar in (True, False):
            np.testing.assert_array_equal(depth_error_8(depth, visible, sig, reference="planar" if planar else "thesis"),
                                          _depth_error_8_reference(depth, visible, sig.astype(np.float64), planar))
    # eq. (3.23): sums per pixel in the order of the correspondences (np.bincount)
    idx = rng.integers(-1, h * w, 6 * h * w)
    for cj in (rng.integers(0, 256, (idx.size, 3), dtype=np.uint8), rng.random((idx.size, 3))):
        ok = idx >= 0
        c = cj.astype(np.float64) / 255.0 if cj.dtype == np.uint8 else cj
        sq = np.sum((img.reshape(-1, 3)[idx[ok]].astype(np.float64) / 255.0 - c[ok]) ** 2, axis=1)
        s, n = np.bincount(idx[ok], weights=sq, minlength=h * w), np.bincount(idx[ok], minlength=h * w)
        ref = np.clip(np.divide(s, n, out=np.zeros(h * w), where=n > 0) / (2 * 0.16), 0, 1)
        np.testing.assert_array_equal(image_colour_error(img, idx, cj), ref.reshape(h, w).astype(np.float32))


def test_compiled_projection_equals_project_points():
    from depfusion.workers.correspondences import project_rounded as _project_rounded
    from depfusion.storage.scene import Camera
    from depfusion.workers.geometry import project
    from depfusion.workers.initialise import project_points

    rng = np.random.default_rng(12)
    K = np.array([[500.0, 0.5, 160.0], [0.0, 510.0, 120.0], [0.0, 0.0, 1.0]])
    a = 0.3
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    C = np.array([0.1, -0.2, -3.0])
    X = rng.normal(size=(20000, 3))
    X[:10] = C  # at the centre: depth 0
    X[10:20] = C - 2 * R[2]  # behind the camera
    X[20] = np.nan
    cam = Camera("c", "c.png", 320, 240, K, R, C)
    xy, got = _project_rounded(cam, X)
    ref, _ = project_points(K, R, C, X, 320, 240)
    # (the reference projects through BLAS, whose rounding differs by CPU; the pixels still agree: no projection
    # of these points lies within 5e-7 px of a rounding boundary, far above either's 1e-12 px error)
    np.testing.assert_array_equal(got, ref)
    assert np.all(got[:21] == -1) and np.count_nonzero(got >= 0) > 1000
    with np.errstate(divide="ignore", invalid="ignore"):
        np.testing.assert_allclose(xy[21:], project(K, R, C, X[21:])[0], rtol=1e-12, atol=1e-9)


def test_estimate_visibility_names_a_bad_map():
    maps = [np.zeros((3, 3), np.float32) for _ in range(4)]
    maps[2][1, 1] = -0.5
    with pytest.raises(ValueError, match="depth_error"):
        estimate_visibility(np.zeros((3, 3), bool), *maps)
    maps[2][1, 1] = 0.0
    maps[0][0, 0] = np.nan
    with pytest.raises(ValueError, match="colour_error"):
        estimate_visibility(np.zeros((3, 3), bool), *maps)
