"""Discontinuity kernels (thesis 3.4): interpolation, local depth error, bwmorph."""

import numpy as np
import pytest

from depfusion.workers.discontinuity import (
    bwmorph_bridge,
    bwmorph_clean,
    bwmorph_diag,
    bwmorph_thin,
    detect_discontinuities,
    interpolate_depths,
    keep_discontinuity,
    local_depth_error,
    smooth_line_pixels,
)


def _bw(rows):
    return np.array([[c == "1" for c in r] for r in rows.split()], dtype=bool)


# --- bwmorph lookup tables ---------------------------------------------------------------
def test_clean_removes_only_isolated_pixels():
    bw = _bw("10000 00000 00100 00010 00000")
    out = bwmorph_clean(bw)
    np.testing.assert_array_equal(out, _bw("00000 00000 00100 00010 00000"))


def test_bridge_matlab_documentation_example():
    bw = _bw("100 101 001")
    np.testing.assert_array_equal(bwmorph_bridge(bw), _bw("110 111 011"))


def test_bridge_gap_and_same_side_corner_exception():
    # a one-pixel gap in a line is bridged
    bw = _bw("00000 00000 11011 00000 00000")
    np.testing.assert_array_equal(bwmorph_bridge(bw), _bw("00000 00000 11111 00000 00000"))
    # two pixels two apart vertically: the pixel between them is bridged (two opposite
    # 4-neighbours), the ones beside it see two corners on the same side: left alone
    bw = _bw("00000 01000 00000 01000 00000")
    np.testing.assert_array_equal(bwmorph_bridge(bw), _bw("00000 01000 01000 01000 00000"))
    # 1-pixels that are already connected are not bridged
    bw = _bw("00000 01100 00000 00000 00000")
    np.testing.assert_array_equal(bwmorph_bridge(bw), bw)


def test_diag_fills_diagonal_background_connection():
    # the background pixels (1,1) and (2,2) touch only diagonally across the
    # foreground diagonal (1,2)-(2,1); both are filled (symmetric rule)
    bw = _bw("00000 00100 01000 00000 00000")
    np.testing.assert_array_equal(bwmorph_diag(bw), _bw("00000 01100 01100 00000 00000"))
    # an axis-aligned line has no diagonal background connection
    line = _bw("00000 00000 11111 00000 00000")
    np.testing.assert_array_equal(bwmorph_diag(line), line)
    # a diagonal line becomes 4-connected
    d = bwmorph_diag(np.eye(5, dtype=bool))
    assert d.sum() > 5 and np.all(d[np.arange(4), np.arange(1, 5)] | d[np.arange(1, 5), np.arange(4)])


def test_thin_bar_to_centre_line_and_skimage_doc_example():
    bar = np.zeros((7, 11), bool)
    bar[2:5, 1:10] = True
    expected = np.zeros_like(bar)
    expected[3, 2:9] = True
    np.testing.assert_array_equal(bwmorph_thin(bar), expected)
    sq = np.zeros((7, 7), bool)
    sq[1:-1, 2:-2] = True
    sq[0, 1] = True
    expected = np.zeros_like(sq)
    expected[[0, 1, 2, 3, 4], [1, 2, 3, 3, 3]] = True
    np.testing.assert_array_equal(bwmorph_thin(sq), expected)
    # one pass of a line does nothing
    np.testing.assert_array_equal(bwmorph_thin(expected, max_iterations=1), expected)


def test_thin_keeps_ring_around_hole():
    ring = np.zeros((11, 11), bool)
    ring[1:10, 1:10] = True
    ring[4:7, 4:7] = False
    out = bwmorph_thin(ring)
    assert out.sum() < ring.sum() and not out[4:7, 4:7].any()
    from scipy import ndimage

    # still one 8-connected object enclosing the hole (Euler number preserved)
    assert ndimage.label(out, structure=np.ones((3, 3)))[1] == 1
    assert ndimage.label(~out)[1] == 2


# --- interpolation, eq. (3.9) ----------------------------------------------------------------
def test_median_interpolation_preserves_step():
    h, w = 12, 20
    depth = np.where(np.arange(w) < 10, 1.0, 2.0)[None, :].repeat(h, 0)
    wanted = np.zeros((h, w), bool)
    wanted[2:10:2, 9] = True  # last column of the near side, every other row
    wanted[5, 10] = True  # first column of the far side
    known = ~wanted
    out, failed = interpolate_depths(np.where(known, depth, 0.0), known, wanted)
    assert not failed.any()
    # 3 x 3 windows hold 5 near and 2 far depths: the median keeps the near side
    # (a mean would blend to 1.29)
    np.testing.assert_array_equal(out[2:10:2, 9], 1.0)
    assert out[5, 10] == 2.0
    np.testing.assert_array_equal(out[known], depth[known])  # known depths untouched
    assert out.dtype == np.float32


def test_interpolation_grows_radius_and_fails_beyond_rmax():
    depth = np.zeros((30, 30))
    known = np.zeros((30, 30), bool)
    known[0, 0:3] = True
    depth[0, 0:3] = [1.0, 2.0, 4.0]
    wanted = np.zeros((30, 30), bool)
    wanted[1, 1] = True  # r = 1 sees all three -> median 2
    wanted[4, 1] = True  # needs r = 4
    wanted[20, 20] = True  # nothing within r_max -> failure
    wanted[6, 1] = True  # needs r = 6 > r_max = 5
    out, failed = interpolate_depths(depth, known, wanted)
    assert out[1, 1] == 2.0 and out[4, 1] == 2.0
    np.testing.assert_array_equal(np.argwhere(failed), [[6, 1], [20, 20]])
    # N_min = 4 is never reached: everything fails; N_min = 2 takes the even median
    _, failed = interpolate_depths(depth, known, wanted, min_interpolation_neighbours=4)
    assert failed.sum() == 4
    known2 = known.copy()
    known2[0, 2] = False
    out, _ = interpolate_depths(depth, known2, wanted, min_interpolation_neighbours=2)
    assert out[1, 1] == 1.5  # mean of the two middle values
    with pytest.raises(ValueError, match="max_interpolation_radius_px"):
        interpolate_depths(depth, known, wanted, max_interpolation_radius_px=0)
    with pytest.raises(ValueError, match="wanted"):
        interpolate_depths(depth, known, wanted[:5])


# --- local depth error and detection, eqs. (3.10)-(3.12) ---------------------------------------
def test_local_depth_error_counts_visible_neighbours_only():
    depth = np.array([[1.0, 2.0, 4.0], [1.0, 1.0, 1.0]])
    vis = np.array([[True, True, False], [True, True, True]])
    err, norm = local_depth_error(depth, vis, sigma_lambda=1.0)
    # pixel (0,1): neighbours (0,0) visible diff 1, (0,2) invisible, (1,1) diff 1 -> 2 / 2
    assert err[0, 1] == pytest.approx(1.0)
    assert norm[0, 1] == pytest.approx(0.5)  # eq. (3.11): / lambda = 2
    assert err[0, 2] == 0 and norm[0, 2] == 0
    assert err[1, 2] == 0  # its only visible neighbour (1,1) has the same depth
    err2, _ = local_depth_error(depth, vis, sigma_lambda=2.0)
    np.testing.assert_allclose(err2, err / 4)


def test_two_planes_give_a_line_along_the_step():
    h, w = 30, 40
    x = np.arange(w)[None, :].repeat(h, 0).astype(float)
    depth = np.where(x < 20, 1.0 + 0.001 * x, 1.5 + 0.001 * x)  # tilted planes, step at x = 20
    vis = np.ones((h, w), bool)
    _, norm = local_depth_error(depth, vis)
    d, thr = detect_discontinuities(norm, vis)
    assert thr == pytest.approx(20.0 * np.median(norm))
    assert thr > 0
    assert not d[:, :18].any() and not d[:, 22:].any()
    # one line: every inner row has exactly one discontinuity pixel at the step
    inner = d[2:-2, 18:22]
    np.testing.assert_array_equal(inner.sum(axis=1), 1)
    assert np.all(np.isin(np.nonzero(inner)[1] + 18, [19, 20]))
    # the stored threshold is reused
    d2, thr2 = detect_discontinuities(norm, vis, threshold=thr)
    assert thr2 == thr
    np.testing.assert_array_equal(d2, d)


def test_detection_ignores_invisible_and_zero_error():
    norm = np.zeros((10, 10), np.float32)
    vis = np.ones((10, 10), bool)
    d, thr = detect_discontinuities(norm, vis)
    assert thr == 0 and not d.any()
    norm[:, 5] = 1.0
    vis[:, 5] = False
    d, _ = detect_discontinuities(norm, vis, threshold=0.5)
    assert not d.any()
    with pytest.raises(ValueError, match="threshold"):
        detect_discontinuities(norm, vis, threshold=-1.0)


def _step_line():
    """Two planes with a step at column 5 (depth 1 left, 2 right): the detected line."""
    depth = np.ones((12, 12), np.float32)
    depth[:, 5:] = 2.0
    visible = np.ones_like(depth, bool)
    _, norm = local_depth_error(depth, visible)
    d, thr = detect_discontinuities(norm, visible, threshold=0.1)
    return depth, d, thr


def test_a_hidden_line_vanishes_and_keep_discontinuity_keeps_it():
    depth, d1, thr = _step_line()
    assert d1.any()
    # iteration k + 1: the line is hidden (v = 0, 3.4.3); nothing across it is visible, so it is not found
    visible = ~d1
    _, norm = local_depth_error(np.where(visible, depth, 0), visible)
    d2, _ = detect_discontinuities(norm, visible, threshold=thr)
    assert not (d2 & d1).any()
    kept, old = keep_discontinuity(d2, d1)
    assert np.array_equal(kept, d1 | d2) and np.array_equal(old, d1 & ~d2)
    again, old2 = keep_discontinuity(d1, d1)  # a line found again is not "kept"
    assert np.array_equal(again, d1) and not old2.any()


def test_keep_discontinuity_checks_shapes():
    with pytest.raises(ValueError, match="previous_discontinuity"):
        keep_discontinuity(np.zeros((3, 3), bool), np.zeros((3, 4), bool))
    with pytest.raises(ValueError, match="discontinuity"):
        keep_discontinuity(np.zeros(3, bool), np.zeros(3, bool))


# --- compiled kernels against the vectorised definitions they replaced -------------------------
def _thin_reference(bw):
    from depfusion.workers.discontinuity import _THIN_LUT1, _THIN_LUT2, _codes

    skel = bw.copy()
    while True:
        before = int(skel.sum())
        for lut in (_THIN_LUT1, _THIN_LUT2):
            skel[lut[_codes(skel)]] = False
        if int(skel.sum()) == before:
            return skel


def _interpolate_reference(depth, known, wanted, n_min, r_max):
    """Eq. (3.9) pixel by pixel on a small array (float32 median, mean of the middle two)."""
    h, w = depth.shape
    out = depth.astype(np.float32, copy=True)
    failed = np.zeros((h, w), bool)
    values = depth.astype(np.float32)
    for y, x in zip(*np.nonzero(wanted)):
        for r in range(1, r_max + 1):
            win = (slice(max(y - r, 0), y + r + 1), slice(max(x - r, 0), x + r + 1))
            v = np.sort(values[win][known[win]])
            if v.size >= n_min:
                out[y, x] = np.float32(0.5) * (v[(v.size - 1) // 2] + v[v.size // 2])
                break
        else:
            failed[y, x] = True
    return out, failed


def _local_depth_error_reference(depth, visible, sigma):
    lam = np.where(visible, depth, 0.0).astype(np.float64)
    err = np.zeros(lam.shape)
    for a, b in (((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
                 ((slice(None), slice(None, -1)), (slice(None), slice(1, None)))):
        sq = np.where(visible[a] & visible[b], (lam[a] - lam[b]) ** 2, 0.0)
        err[a] += sq
        err[b] += sq
    err /= 2.0 * sigma**2
    norm = np.zeros_like(err)
    np.divide(err, lam, out=norm, where=visible & (lam > 0))
    return err.astype(np.float32), norm.astype(np.float32)


@pytest.mark.parametrize("shape", [(1, 6), (6, 1), (2, 2), (23, 31)])
def test_compiled_morphology_equals_lookup_tables(shape):
    from depfusion.workers.discontinuity import _BRIDGE_LUT, _CLEAN_LUT, _DIAG_LUT, _codes

    rng = np.random.default_rng(7)
    for p in (0.1, 0.4, 0.7):
        bw = rng.random(shape) < p
        for fn, lut in ((bwmorph_clean, _CLEAN_LUT), (bwmorph_bridge, _BRIDGE_LUT), (bwmorph_diag, _DIAG_LUT)):
            np.testing.assert_array_equal(fn(bw), lut[_codes(bw)])
            np.testing.assert_array_equal(fn(bw.T), lut[_codes(bw.T)])  # a non C-ordered input
        np.testing.assert_array_equal(bwmorph_thin(bw), _thin_reference(bw))
        assert bwmorph_thin(bw, max_iterations=0).tolist() == bw.tolist()


def test_compiled_interpolation_and_depth_error_equal_their_definitions():
    """Bit for bit on any machine: the kernels do the definitions' IEEE operations in their order, with no
    BLAS or libm call (numba fuses no multiply-adds without fastmath)."""
    rng = np.random.default_rng(8)
    for shape in ((1, 7), (17, 13)):
        depth = (rng.random(shape) * 5 + 1).astype(np.float32)
        for p in (0.2, 0.6):
            known = rng.random(shape) < p
            wanted = ~known & (rng.random(shape) < 0.8)
            for n_min, r_max in ((1, 1), (3, 2), (9, 3)):
                out, failed = interpolate_depths(depth, known, wanted, min_interpolation_neighbours=n_min,
                                                 max_interpolation_radius_px=r_max)
                ref_out, ref_failed = _interpolate_reference(depth, known, wanted, n_min, r_max)
                assert out.dtype == np.float32
                np.testing.assert_array_equal(out, ref_out)  # bit-identical
                np.testing.assert_array_equal(failed, ref_failed)
            for sigma in (1.0, 0.3):
                for got, ref in zip(local_depth_error(depth, known, sigma_lambda=sigma),
                                    _local_depth_error_reference(depth, known, sigma)):
                    assert got.dtype == np.float32
                    np.testing.assert_array_equal(got, ref)


# --- kept lines that no longer separate two depths (ours, 3.4.3) ---------------------------------
def test_smooth_line_pixels_releases_only_lines_with_continuous_surroundings():
    # a plane z = 10 + 0.01 x with a vertical line at x = 3 (kept from an earlier iteration) and a
    # true step (z = 20 for x >= 7) with a line at x = 6 beside it
    h, w = 6, 10
    x = np.arange(w, dtype=float)[None, :].repeat(h, 0)
    depth = np.where(x >= 7, 20.0, 10.0 + 0.01 * x)
    line = np.zeros((h, w), bool)
    line[:, 3] = True
    line[:, 6] = True
    visible = ~line
    smooth, est = smooth_line_pixels(line, line, np.where(visible, depth, 0), visible, depth_jump=0.03)
    # x = 3: neighbours 10.02 and 10.04 -> released, median of the (even count of) neighbours = 10.03
    assert smooth[1:-1, 3].all() and not smooth[:, 6].any()  # x = 6: the step still jumps (10.05 vs 20)
    np.testing.assert_allclose(est[1:-1, 3], 10.03, rtol=1e-6)
    # image rows 0 and h-1: neighbours outside the image do not count as hidden, 5 visible -> released too
    assert smooth[0, 3] and smooth[-1, 3]
    np.testing.assert_array_equal(est[~smooth], np.where(visible, depth, 0)[~smooth].astype(np.float32))
    # a hidden (v = 0) neighbour may hold the far side: not released
    vis2 = visible.copy()
    vis2[2, 4] = False
    smooth2, _ = smooth_line_pixels(line, line, np.where(vis2, depth, 0), vis2, depth_jump=0.03)
    assert not smooth2[1:4, 3].any() and smooth2[5, 3]
    # radius_px = 2: the whole 5 x 5 window must be visible or line, and continuous
    smooth3, _ = smooth_line_pixels(line, line, np.where(vis2, depth, 0), vis2, radius_px=2)
    assert not smooth3[:5, 3].any() and smooth3[5, 3] and not smooth3[:, 6].any()
    # only candidates are released; a tighter jump keeps the slope's line (range 0.02/10.02 = 0.2%)
    only, _ = smooth_line_pixels(line, line & (np.arange(h)[:, None] < 2), np.where(visible, depth, 0), visible)
    assert only[:2, 3].all() and not only[2:].any()
    tight, _ = smooth_line_pixels(line, line, np.where(visible, depth, 0), visible, depth_jump=0.001)
    assert not tight.any()


def test_smooth_line_pixels_checks_arguments():
    z = np.zeros((4, 4))
    b = np.zeros((4, 4), bool)
    with pytest.raises(ValueError, match="depth_jump"):
        smooth_line_pixels(b, b, z, b, depth_jump=0)
    with pytest.raises(ValueError, match="radius_px"):
        smooth_line_pixels(b, b, z, b, radius_px=0)
    with pytest.raises(ValueError, match="min_neighbours"):
        smooth_line_pixels(b, b, z, b, min_neighbours=9)
    with pytest.raises(ValueError, match="candidates"):
        smooth_line_pixels(b, b[:3], z, b)
    with pytest.raises(ValueError, match="visible"):
        smooth_line_pixels(b, b, z, b[:, :3])


def test_discontinuity_step_is_the_chain_of_3_4():
    """discontinuity_step without the colour tests: (3.9) fills the newly visible pixels, a depth step
    becomes a line (3.12) with v = 0 and depth 0 on it, and a pixel the median cannot reach is hidden."""
    from depfusion.workers.discontinuity import discontinuity_step
    from depfusion.workers.options import FusionOptions

    H, W = 20, 30
    depth = np.full((H, W), 4.0)
    depth[:, 15:] = 6.0
    visibility = np.full((H, W), 2, np.uint8)
    depth[5, 5] = 0  # newly visible: interpolated
    visibility[5, 5] = 1
    depth[10:, :8] = 0
    visibility[10:, :8] = 0
    visibility[15, 2] = 1  # newly visible among hidden pixels only: the interpolation fails
    options = FusionOptions(release_line_depth_jump=0)  # (the colour tests compare images)
    r = discontinuity_step(depth, visibility, options=options, far_side_colour_px=0)
    assert r.interpolated[5, 5] and r.depth[5, 5] == 4.0 and r.visibility[5, 5] == 1
    assert r.failed[15, 2] and r.visibility[15, 2] == 0
    assert r.discontinuity[1:-1, 14:16].any(axis=1).all()  # the step is a line (thinning may shorten its ends)
    assert np.all(r.visibility[r.discontinuity] == 0) and np.all(r.depth[r.visibility == 0] == 0)
    assert not (r.kept.any() or r.released.any() or r.far_side.any())
    # the kernels one after the other give the same maps
    filled, failed = interpolate_depths(depth, (visibility >= 1) & (depth > 0), (visibility >= 1) & (depth == 0))
    visible = (visibility >= 1) & ~failed
    _, normalised = local_depth_error(filled, visible)
    lines, threshold = detect_discontinuities(normalised, visible)
    assert threshold == r.threshold and np.array_equal(lines, r.discontinuity)
    # kept lines: last iteration's line pixels stay lines
    previous = np.zeros((H, W), bool)
    previous[2, 20] = True
    kept = discontinuity_step(depth, visibility, previous, options=options, threshold=r.threshold,
                              far_side_colour_px=0)
    assert kept.kept[2, 20] and kept.discontinuity[2, 20] and kept.visibility[2, 20] == 0
