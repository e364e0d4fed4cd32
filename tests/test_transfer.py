"""Transfer of depths to other cameras (thesis 5.3): the rendering, the choice among sources, the rows, a run."""

import numpy as np
import pytest

from service.fusion import run_fusion
from service.state import read_state
from service.synth import make_synthetic
from service.ingest import ingest
from storage.store import open_store
from workers import depth as ds
from workers.options import FusionOptions
from workers.transfer import nearest_consistent, off_depth_jumps, surface_seen_from, transfer_candidates

W, H = 40, 30
K = np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])


def _view(C):
    return (K, np.eye(3), np.asarray(C, float), W, H)


def test_a_plane_is_rendered_into_another_camera_at_its_true_depth():
    """A plane z = 4 + 0.1 x seen by a camera at the origin, rendered into one moved along x: every pixel the
    plane's triangles cover gets the plane's depth there; pixels beyond its edge get none."""
    yy, xx = np.mgrid[:H, :W].astype(float)
    # the plane n.X = d with n = (-0.1, 0, 1), d = 4: depth of the ray (u, v, 1) scaled is d / (n . ray)
    rays = np.stack([(xx - 20) / 50, (yy - 15) / 50, np.ones_like(xx)], -1)
    n = np.array([-0.1, 0.0, 1.0])
    depth = 4.0 / (rays @ n)
    seen = surface_seen_from(depth, np.ones((H, W), bool), (K, np.eye(3), np.zeros(3)), _view([0.4, 0, 0]))
    hit = seen > 0
    assert 0.6 * H * W < hit.sum() < H * W  # the moved view sees past the plane's edge
    assert not hit[:, -1].any()  # 0.4 to the right, its right column looks past the plane (x < 0.8 at z ~ 4)
    X = np.stack([(xx - 20) / 50, (yy - 15) / 50, np.ones_like(xx)], -1) * seen[..., None] + [0.4, 0, 0]
    np.testing.assert_allclose((X @ n)[hit], 4.0, rtol=1e-9)  # its points lie on the plane


def test_no_triangle_spans_a_depth_jump():
    """Two fronto-parallel planes at depths 4 and 6, side by side: no rendered pixel lies between them."""
    depth = np.full((H, W), 4.0)
    depth[:, 20:] = 6.0
    seen = surface_seen_from(depth, np.ones((H, W), bool), (K, np.eye(3), np.zeros(3)), _view([0.2, 0, 0]))
    values = seen[seen > 0]
    assert values.size > 0.5 * H * W
    assert np.all(np.isclose(values, 4.0) | np.isclose(values, 6.0))
    with pytest.raises(ValueError, match="max_depth_jump"):
        surface_seen_from(depth, depth > 0, (K, np.eye(3), np.zeros(3)), _view([0, 0, 0]), max_depth_jump=0)


def test_candidates_are_hidden_pixels_off_the_lines_that_a_source_covers():
    visibility = np.zeros((4, 5), np.uint8)
    visibility[:, :2] = 2
    lines = np.zeros((4, 5), bool)
    lines[:, 2] = True
    seen = np.zeros((4, 5))
    seen[:, 1:4] = 3.0  # covers a visible column, the line and one hidden column
    cand = transfer_candidates(visibility, lines, [seen])
    assert cand.shape == (1, 4, 5)
    assert cand[0].sum() == 4 and cand[0][:, 3].all()
    with pytest.raises(ValueError, match=r"seen\[0\]"):
        transfer_candidates(visibility, lines, [np.zeros((3, 5))])


def test_the_nearest_surface_that_the_images_confirm_wins():
    """At a pixel two sources disagree: the nearer one is taken when its colour agrees; when only the farther
    one agrees (the nearer is a surface this camera cannot see), the farther."""
    shape = (6, 6)
    visibility = np.zeros(shape, np.uint8)
    visibility[:, 0] = 2  # the visible surface the regions touch
    near, far = np.full(shape, 2.0), np.full(shape, 5.0)
    consistent = np.ones((2,) + shape, bool)
    consistent[0, :, 3:] = False  # the near source fails on the right half
    transferred, depth, source = nearest_consistent([near, far], consistent, visibility, min_region_px=1)
    assert transferred.all()
    assert np.all(depth[:, :3] == 2.0) and np.all(source[:, :3] == 0)
    assert np.all(depth[:, 3:] == 5.0) and np.all(source[:, 3:] == 1)


def test_small_regions_stand_only_beside_the_visible_surface():
    shape = (10, 10)
    visibility = np.zeros(shape, np.uint8)
    visibility[:, :2] = 2
    seen = np.zeros(shape)
    consistent = np.zeros((1,) + shape, bool)
    consistent[0, 0:2, 2] = True  # 2 px, beside the visible columns: kept
    consistent[0, 5, 6] = True  # 1 px alone: dropped
    consistent[0, 7:9, 6:8] = True  # 4 px alone: kept (min_region_px = 4)
    seen[consistent[0]] = 3.0
    transferred, depth, source = nearest_consistent([seen], consistent, visibility, min_region_px=4)
    assert transferred.sum() == 6 and not transferred[5, 6] and transferred[7:9, 6:8].all()
    assert np.all(depth[~transferred] == 0) and np.all(source[~transferred] == -1)
    with pytest.raises(ValueError, match="min_region_px"):
        nearest_consistent([seen], consistent, visibility, min_region_px=0)
    with pytest.raises(ValueError, match="consistent must have shape"):
        nearest_consistent([seen, seen], consistent, visibility)


def test_a_transferred_pixel_beside_a_depth_jump_stays_hidden():
    """The background given back beside a foreground edge: the column next to the edge stays hidden (a line
    between the two surfaces); beside a visible pixel of the same depth it is transferred."""
    shape = (5, 8)
    own = np.zeros(shape)
    own[:, :3] = 4.0  # foreground, visible
    visible = own > 0
    transferred = np.zeros(shape, bool)
    transferred[:, 3:] = True
    t_depth = np.where(transferred, 6.0, 0.0)  # background
    kept = off_depth_jumps(transferred, t_depth, own, visible, max_depth_jump=0.02)
    assert not kept[:, 3].any() and kept[:, 4:].all()
    own[:, :3] = 6.05  # the same surface, within 2%
    kept = off_depth_jumps(transferred, t_depth, own, own > 0, max_depth_jump=0.02)
    assert np.array_equal(kept, transferred)
    with pytest.raises(ValueError, match="one shape"):
        off_depth_jumps(transferred, t_depth[:, :4], own, visible)


def test_transfer_rows_hold_the_transferred_depths():
    depth = np.zeros((3, 4))
    depth[1, 2], depth[2, 0] = 5.0, 7.5
    block = ds.transfer_equations("cam01", depth, sigma_lambda=0.5)
    assert block.kind == "data" and block.cameras == ("cam01",) and block.n_rows == 2
    assert sorted(block.cols[:, 0].tolist()) == [6, 8]
    x = block.rhs / block.vals[:, 0]  # each row alone: lambda = its depth
    np.testing.assert_allclose(np.sort(x), [5.0, 7.5])
    np.testing.assert_allclose(block.vals, 2.0)
    with pytest.raises(ValueError, match="sigma_lambda"):
        ds.transfer_equations("cam01", depth, sigma_lambda=0)
    with pytest.raises(ValueError, match="transferred must be"):
        ds.transfer_equations("cam01", depth.reshape(-1))


@pytest.mark.parametrize("field, value", [("transfer_from_iteration", -1), ("transfer_max_depth_jump", 0.0),
                                          ("transfer_colour_floor", -1.0), ("transfer_colour_cameras", 0),
                                          ("transfer_min_region_px", 0), ("transfer_sigma_factor", 0.0),
                                          ("transfer_histogram_bin_width", 3)])
def test_transfer_options_are_range_checked(field, value):
    with pytest.raises(ValueError, match=field):
        FusionOptions(**{field: value}).check()


def _covered(s, iteration, camera, gt):
    depth = read_state(s, iteration, camera, "depth")
    surface = (read_state(s, iteration, camera, "visibility_discontinuity") >= 1) & (gt > 0)
    close = surface & (np.abs(depth - gt) <= 0.05 * np.where(gt > 0, gt, 1))
    return close.sum() / (gt > 0).sum()


def test_a_fused_castle_covers_more_of_the_true_surface_with_the_transfer(tmp_path):
    """End to end (5.3): with the transfer each main camera covers more of the true surface, the transferred
    pixels lie on it, and the receipts and the iteration log count them."""
    scene = make_synthetic("castle", tmp_path / "castle", width=160, height=120, num_cameras=4)
    coverage, receipts, errors = {}, {}, {}
    for start in (0, 2):
        store = ingest(scene.root, tmp_path / f"castle_{start}.zarr")
        result = run_fusion(store, FusionOptions(num_iterations=4, transfer_from_iteration=start), scheduler="sync")
        s = open_store(store)
        for c in result.main:
            gt = np.load(scene.root / "gt" / "depth" / f"{c}.npy")
            coverage[start, c] = _covered(s, result.iterations, c, gt)
            receipts[start, c] = s.committed(f"discontinuity-it002-{c}")["metadata"]["transferred"]
            if start:
                t = (read_state(s, result.iterations, c, "transferred") > 0) & (gt > 0)
                depth = read_state(s, result.iterations, c, "depth")
                errors[c] = np.abs(depth[t] - gt[t]) / gt[t]
        logged = s.committed("iteration-it002")["metadata"]["stages"]["discontinuity"]["transferred"]
        assert logged == sum(receipts[start, c] for c in result.main)
    main = result.main
    assert all(receipts[0, c] == 0 for c in main) and all(receipts[2, c] > 0 for c in main)
    gain = [coverage[2, c] - coverage[0, c] for c in main]
    assert min(gain) > 0 and np.mean(gain) > 0.01  # more than a point of the true surface (measured: 0.7 to 5.9 points)
    # on the true surface (160 x 120: median 0.36 to 0.68% per camera, 2.7% of them more than 5% off)
    assert all(e.size > 0 and np.median(e) < 0.01 for e in errors.values())
    assert np.mean(np.concatenate(list(errors.values())) > 0.05) < 0.05


def test_the_transfer_can_start_in_iteration_one(tmp_path):
    """From iteration 1 the sources are the initial maps (3.3), which have no discontinuity lines yet."""
    scene = make_synthetic("castle", tmp_path / "castle", width=96, height=72, num_cameras=4)
    store = ingest(scene.root, tmp_path / "castle.zarr")
    result = run_fusion(store, FusionOptions(num_iterations=2, transfer_from_iteration=1), scheduler="sync")
    s = open_store(store)
    counts = [s.committed(f"discontinuity-it001-{c}")["metadata"]["transferred"] for c in result.main]
    assert all(n > 0 for n in counts)
    t = read_state(s, 1, result.main[0], "transferred") > 0
    assert np.all(read_state(s, 1, result.main[0], "visibility_discontinuity")[t] == 1)
