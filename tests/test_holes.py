"""Support covering of holes (thesis 5.3): which holes qualify, the rim fit, the consistency share, a fused run."""

import numpy as np
import pytest

from service.fusion import run_fusion
from service.state import read_state
from service.synth import make_synthetic
from service.ingest import ingest
from storage.store import open_store
from workers.geometry import back_project
from workers.holes import consistent_holes, cover_holes, hole_candidates
from workers.options import FusionOptions


def _surface(H=40, W=50, order=2):
    """Depths whose inverse is a polynomial of ``order`` in the pixel coordinates (order 1: a plane)."""
    yy, xx = np.mgrid[:H, :W].astype(np.float64)
    inverse = 0.2 + 4e-4 * xx + 8e-4 * yy
    if order == 2:
        inverse += 1.2e-5 * xx * yy - 8e-6 * xx * xx
    return 1.0 / inverse


def _with_hole(depth, rows, cols):
    visibility = np.full(depth.shape, 2, np.uint8)
    visibility[rows, cols] = 0
    known = depth.copy()
    known[visibility == 0] = 0
    return known, visibility


def test_a_hole_in_a_quadratic_surface_gets_the_surface_back():
    """Order 2 reproduces a quadratic (in inverse depth) exactly, so the covered depths are the true ones."""
    true = _surface(order=2)
    known, vis = _with_hole(true, slice(10, 20), slice(15, 30))
    covered, fitted = cover_holes(known, vis, np.zeros(vis.shape, bool), max_hole_area=0.1)
    assert covered.sum() == 150 and covered[10:20, 15:30].all()
    np.testing.assert_allclose(fitted[covered], true[covered], rtol=1e-6)
    np.testing.assert_array_equal(fitted[~covered], known[~covered].astype(np.float32))  # the rest untouched


def test_order_one_is_the_thesis_plane_condition():
    """Order 1 (equal normals on the borders): a plane's hole is covered, a curved surface's is not."""
    plane = _surface(order=1)
    curved = 1.0 / (1.0 / plane + 1e-4 * (np.mgrid[:40, :50][1] - 22.0) ** 2)  # rim up to 4% off a plane
    for depth, expected in ((plane, 150), (curved, 0)):
        known, vis = _with_hole(depth, slice(10, 20), slice(15, 30))
        covered, _ = cover_holes(known, vis, np.zeros(vis.shape, bool), max_hole_area=0.1, surface_order=1)
        assert covered.sum() == expected


def test_a_rim_off_the_surface_keeps_the_hole_hidden():
    """A step in the rim (a depth edge along the hole) breaks the fit: nothing is covered."""
    true = _surface()
    true[:, 22:] += 0.5  # a 10% step through the hole
    known, vis = _with_hole(true, slice(10, 20), slice(15, 30))
    covered, _ = cover_holes(known, vis, np.zeros(vis.shape, bool), max_hole_area=0.1)
    assert not covered.any()
    covered, _ = cover_holes(known, vis, np.zeros(vis.shape, bool), max_hole_area=0.1, max_fit_error=0.2)
    assert covered.sum() == 150  # a loose enough fit tolerance admits it


def test_a_rim_without_depths_covers_nothing(recwarn):
    _, vis = _with_hole(_surface(), slice(10, 20), slice(15, 30))
    covered, fitted = cover_holes(np.zeros(vis.shape), vis, np.zeros(vis.shape, bool), max_hole_area=0.1)
    assert not covered.any() and not fitted.any() and len(recwarn) == 0


def test_which_hidden_regions_are_holes():
    """Not the ones at the image border, larger than max_hole_area, along a line, or with much hidden rim."""
    H, W = 60, 80
    vis = np.full((H, W), 2, np.uint8)
    d = np.zeros((H, W), bool)
    vis[0:4, 10:20] = 0  # touches the border
    vis[10:14, 10:14] = 0  # a 16-pixel hole, its 48-pixel rim visible: kept
    vis[30:50, 10:40] = 0  # 600 pixels: too large for 0.1 of 4800
    vis[10:14, 30:34] = 0
    d[12, 35] = True  # one line pixel in the rim (1 of 48): kept, that pixel left out of the rim
    vis[10:14, 50:54] = 0
    d[8:16, 55] = True  # a line along a side of the rim (8 of 48): not a hole
    vis[40:44, 60:64] = 0
    vis[38, 56:80] = 0  # rim pixels hidden (12 of 48), not 4-connected to the hole: not a hole (the strip
    # reaches the image border)
    vis[40:44, 58] = 0
    vis[52:54, 60:70] = 0
    d[52:54, 60:70] = True  # a hidden line is not a hole
    holes = hole_candidates(vis, d, max_hole_area=0.1, rim_px=2)
    assert [(r.start, c.start, int(inside.sum())) for r, c, inside, _ in holes] == [(8, 8, 16), (8, 28, 16)]
    (rows, cols, inside, rim), (_, cols2, _, rim2) = holes
    assert rim.sum() == 8 * 8 - 16 and not (inside & rim).any()
    assert rim2.sum() == 8 * 8 - 16 - 1 and not rim2[12 - 8, 35 - cols2.start]
    assert len(hole_candidates(vis, d, max_hole_area=0.1, min_rim_share=1.0)) == 1
    loose = {(r.start, c.start, int(inside.sum())) for r, c, inside, _ in hole_candidates(vis, d, max_hole_area=0.1,
                                                                                       min_rim_share=0.7)}
    assert {(8, 48, 16), (38, 58, 16)} <= loose  # the line's and the hidden rim's
    assert hole_candidates(vis, d, max_hole_area=0.0) == []


def test_consistent_holes_keeps_or_drops_whole_holes():
    covered = np.zeros((10, 20), bool)
    covered[2:5, 2:6] = True  # 12 pixels, 10 consistent
    covered[2:5, 10:14] = True  # 12 pixels, 6 consistent
    consistent = np.zeros_like(covered)
    consistent[2:5, 2:6] = True
    consistent[2, 2:4] = False
    consistent[2:5, 10:12] = True
    consistent[7, 7] = True  # outside every hole: ignored
    kept = consistent_holes(covered, consistent, min_share=0.8)
    np.testing.assert_array_equal(kept, covered & (np.arange(20) < 8)[None, :])
    assert consistent_holes(covered, consistent, min_share=0.5).sum() == 24
    assert consistent_holes(covered, consistent, min_share=0.0).sum() == 24


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: cover_holes(np.ones((4, 4)), np.ones((4, 5)), np.zeros((4, 4), bool)), "visibility must have"),
        (lambda: cover_holes(np.ones(4), np.ones(4), np.zeros(4, bool)), "depth must be an"),
        (lambda: cover_holes(np.ones((4, 4)), np.ones((4, 4)), np.zeros((4, 4), bool), max_fit_error=-1),
         "max_fit_error"),
        (lambda: cover_holes(np.ones((4, 4)), np.ones((4, 4)), np.zeros((4, 4), bool), surface_order=3),
         "surface_order"),
        (lambda: hole_candidates(np.ones((4, 4)), np.zeros((4, 4), bool), max_hole_area=2), "max_hole_area"),
        (lambda: hole_candidates(np.ones((4, 4)), np.zeros((4, 4), bool), rim_px=0), "rim_px"),
        (lambda: hole_candidates(np.ones((4, 4)), np.zeros((4, 4), bool), min_rim_share=-0.1), "min_rim_share"),
        (lambda: cover_holes(np.ones((4, 4)), np.ones((4, 4)), np.zeros((4, 4), bool), fit_quantile=0), "fit_quantile"),
        (lambda: consistent_holes(np.ones((4, 4), bool), np.ones((4, 4), bool), min_share=1.5), "min_share"),
        (lambda: consistent_holes(np.ones((4, 4), bool), np.ones((4, 3), bool)), "consistent must have"),
    ],
)
def test_bad_arguments_are_named(call, message):
    with pytest.raises(ValueError, match=message):
        call()


@pytest.mark.parametrize("field, value", [("max_hole_area", 1.5), ("hole_rim_px", 0), ("hole_rim_share", 1.2),
                                          ("hole_max_fit_error", -0.1), ("hole_fit_quantile", 0.0),
                                          ("hole_colour_floor", -1.0), ("hole_colour_cameras", 0),
                                          ("hole_min_consistent", 2.0)])
def test_hole_options_are_range_checked(field, value):
    with pytest.raises(ValueError, match=field):
        FusionOptions(**{field: value}).check()


def _cut_hole(scene, centre, radius):
    """Drop every correspondence whose true point lies within ``radius`` of ``centre`` on the ground (z = 0):
    a hole in the middle of the ground, as a matcher leaves one in an untextured patch."""
    from storage.scene import read_matches, write_matches

    cams = {c.id: c for c in scene.cameras}
    for pair in scene.pairs:
        a = pair.cameras[0]
        xi, xj = read_matches(scene.root, pair)
        gt = np.load(scene.root / "gt" / "depth" / f"{a}.npy")
        u = np.clip(np.round(xi).astype(int), 0, [gt.shape[1] - 1, gt.shape[0] - 1])
        X = back_project(cams[a].K, cams[a].R, cams[a].C, xi.astype(float), gt[u[:, 1], u[:, 0]])
        keep = np.hypot(X[:, 0] - centre[0], X[:, 1] - centre[1]) >= radius
        write_matches(scene.root, pair.matches, xi[keep], xj[keep])


def _hole_pixels(scene, camera, centre, radius):
    cam = next(c for c in scene.cameras if c.id == camera)
    gt = np.load(scene.root / "gt" / "depth" / f"{camera}.npy")
    yy, xx = np.nonzero(gt > 0)
    X = back_project(cam.K, cam.R, cam.C, np.column_stack([xx, yy]).astype(float), gt[yy, xx])
    inside = np.zeros(gt.shape, bool)
    inside[yy, xx] = np.hypot(X[:, 0] - centre[0], X[:, 1] - centre[1]) < radius
    return inside, gt


def test_a_hole_cut_into_the_ground_is_covered_with_the_true_surface(tmp_path):
    """End to end (5.3): without the covering the max-flow interpolates only the hole's border; with it the
    hole is surface again, at the true depth to a fraction of a percent."""
    centre, radius = (2.0, -0.3), 0.25  # on the castle's ground, clear of the buildings, seen by every camera
    scene = make_synthetic("castle", tmp_path / "castle", width=160, height=120, num_cameras=4)
    _cut_hole(scene, centre, radius)
    covered, errors, receipts = {}, {}, {}
    for area in (0.0, 0.05):
        store = ingest(scene.root, tmp_path / f"castle_{area}.zarr")
        result = run_fusion(store, FusionOptions(num_iterations=4, max_hole_area=area, transfer_from_iteration=0),
                            scheduler="sync")  # the covering alone, without the transfer of 5.3
        s = open_store(store)
        for c in result.main:
            hole, gt = _hole_pixels(scene, c, centre, radius)
            assert hole.sum() > 60  # the hole is in every view
            surface = hole & (read_state(s, result.iterations, c, "visibility_discontinuity") >= 1)
            depth = read_state(s, result.iterations, c, "depth")
            covered[area, c] = surface.sum() / hole.sum()
            errors[area, c] = float(np.median(np.abs(depth[surface] - gt[surface]) / gt[surface]))
            receipts[area, c] = s.committed(f"discontinuity-it002-{c}")["metadata"]["holes_covered"]
        logged = s.committed("iteration-it002")["metadata"]["stages"]["discontinuity"]["holes_covered"]
        assert logged == sum(receipts[area, c] for c in result.main)  # the iteration's log counts them
    main = result.main
    assert all(receipts[0.0, c] == 0 for c in main) and sum(receipts[0.05, c] for c in main) > 150
    assert max(covered[0.0, c] for c in main) < 0.7  # the max-flow reaches only the hole's border
    assert sum(covered[0.05, c] >= 0.95 for c in main) >= 3
    # a camera whose partners do not confirm its hole keeps about its border interpolation (a tenth of the hole)
    assert all(covered[0.05, c] >= covered[0.0, c] - 0.1 for c in main)
    assert all(errors[0.05, c] < 0.006 for c in main if covered[0.05, c] >= 0.95)


def test_a_hole_in_the_hidden_pixels_colours_stays_hidden(monkeypatch):
    """The service's test (3.6.3): with every colour confirmed by the other cameras, a hole showing the
    colour of the hidden pixels (an opening onto the background) is dropped, one of the surface's kept."""
    from service import tasks
    from workers import visibility as vis_k

    monkeypatch.setattr(vis_k, "colour_consistent", lambda depth, candidates, *a, **k: np.asarray(candidates, bool))
    depth = _surface(60, 80, order=1)
    visibility = np.full(depth.shape, 2, np.uint8)
    visibility[:, :10] = 0  # the background, at the image border
    image = np.full(depth.shape + (3,), 180, np.uint8)
    image[:, :10] = 5
    for rows, cols, colour in ((slice(10, 20), slice(20, 30), 5), (slice(35, 45), slice(50, 60), 120)):
        visibility[rows, cols] = 0
        image[rows, cols] = colour
    known = np.where(visibility >= 1, depth, 0).astype(np.float32)
    cam = type("Cam", (), {"K": np.eye(3), "R": np.eye(3), "C": np.zeros(3)})()
    options = FusionOptions(max_hole_area=0.05).check()
    covered, fitted = tasks._covered_holes(options, known, visibility, np.zeros(depth.shape, bool), cam,
                                           lambda: (image, []))
    assert covered.sum() == 100 and covered[35:45, 50:60].all()
    np.testing.assert_allclose(fitted[covered], depth[covered], rtol=1e-5)  # the fitted depths
