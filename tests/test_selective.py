"""The selective run (thesis 5.3): fixed depths eliminated exactly, active pixels, and a fused run with it."""

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from depfusion.service.state import read_state
from depfusion.storage.store import open_store
from tests.fusion_runs import fuse_small_castle, quality_against_mean
from depfusion.workers import depth as ds
from depfusion.workers.options import FusionOptions
from depfusion.workers.selective import active_pixels, eliminate_fixed, fixed_interior, moved_points, partner_changed


def _data_block(pixels, depths, camera="a", weight=1.0):
    n = len(pixels)
    return ds.EquationBlock(np.asarray(pixels, np.int32).reshape(n, 1), np.zeros((n, 1), np.int8),
                            np.full((n, 1), weight), weight * np.asarray(depths, np.float64), (camera,), "data")


def _solve(blocks, visibility, camera="a"):
    layout = ds.UnknownLayout.from_visibility([camera], [visibility], np.zeros((1, 3)))
    A, b = ds.assemble(blocks, layout)
    x = spla.lsqr(A, b, atol=1e-14, btol=1e-14, iter_lim=20000)[0]
    m = layout.index_maps[0]
    out = np.zeros(m.size)
    out[m >= 0] = x[m[m >= 0]]  # (to_maps rounds to float32)
    return out.reshape(visibility.shape), A.shape[0]


def test_eliminating_the_full_solutions_values_gives_the_same_solution():
    """Fix half of a surface at the full least-squares solution: the rest solves to the same depths."""
    rng = np.random.default_rng(1)
    vis = np.full((12, 14), 2, np.int8)
    vis[5, 3:9] = 0  # a cut, so stencils end there
    surface, _ = ds.surface_equations(vis, rng.uniform(0.1, 1.0, vis.shape), camera="a", surface_order=2)
    pix = np.flatnonzero(vis.ravel() >= 1)
    data = _data_block(pix, 3.0 + 0.1 * rng.standard_normal(pix.size), weight=0.5)
    full, n_full = _solve([surface, data], vis)
    fixed = np.zeros(vis.shape, bool)
    fixed[:, :7] = vis[:, :7] >= 1  # the left half
    blocks = [eliminate_fixed(b, {"a": fixed.ravel()}, {"a": full.ravel()}) for b in (surface, data)]
    part, n_part = _solve(blocks, np.where(fixed, 0, vis))
    rest = (vis >= 1) & ~fixed
    np.testing.assert_allclose(part[rest], full[rest], rtol=1e-9)
    assert n_part < n_full  # rows on fixed pixels only are gone


def test_eliminate_moves_fixed_entries_to_the_right_side_by_hand():
    blk = ds.EquationBlock(np.array([[0, 1, 2], [1, 1, 1]], np.int32), np.zeros((2, 3), np.int8),
                           np.array([[1.0, -2.0, 1.0], [3.0, 0.0, 0.0]]), np.array([0.5, 6.0]), ("a",), "surface")
    fixed = np.array([False, True, False])
    out = eliminate_fixed(blk, {"a": fixed}, {"a": np.array([0.0, 5.0, 0.0])})
    assert out.n_rows == 1 and out.width == 3  # the second row referred to the fixed pixel only
    np.testing.assert_array_equal(out.vals, [[1.0, 0.0, 1.0]])
    np.testing.assert_array_equal(out.rhs, [0.5 + 10.0])  # b - a * lambda_fixed = 0.5 - (-2) * 5
    assert out.cols[0, 1] in (0, 2)  # the zero entry points at an unknown of the same row
    assert eliminate_fixed(blk, {"b": fixed}, {"b": np.zeros(3)}) is blk  # no entry on camera b
    assert eliminate_fixed(blk, {"a": np.zeros(3, bool)}, {"a": np.zeros(3)}) is blk


def test_eliminate_checks_its_arguments():
    blk = _data_block([0, 5], [1.0, 2.0])
    with pytest.raises(ValueError, match="beyond camera 'a'"):
        eliminate_fixed(blk, {"a": np.ones(3, bool)}, {"a": np.zeros(3)})
    with pytest.raises(ValueError, match=r"values\['a'\]"):
        eliminate_fixed(blk, {"a": np.ones(9, bool)}, {"a": np.zeros(4)})


def test_active_pixels_are_the_changes_and_their_margin():
    vis = np.full((20, 20), 2, np.int8)
    vis[:, 15:] = 0
    depth = np.full(vis.shape, 4.0)
    depth[vis == 0] = 0
    before = depth.copy()
    assert not active_pixels(depth, before, vis, vis, max_change=1e-4, margin_px=2).any()  # all settled
    depth[10, 5] *= 1 + 2e-4
    act = active_pixels(depth, before, vis, vis, max_change=1e-4, margin_px=2)
    want = np.zeros(vis.shape, bool)
    want[8:13, 3:8] = True
    np.testing.assert_array_equal(act, want)
    depth[10, 5] = 4.0 * (1 + 5e-5)  # below the threshold
    assert not active_pixels(depth, before, vis, vis, max_change=1e-4, margin_px=2).any()
    labels = vis.copy()
    labels[0, 14] = 1  # a label change at the edge of the visible part
    act = active_pixels(depth, before, labels, vis, max_change=1e-4, margin_px=1)
    assert act.sum() == 4 and act[0:2, 13:15].all()  # clipped to the image and to the visible pixels
    fresh = before.copy()
    fresh[3, 3] = 0  # no depth at the previous solve: newly visible
    assert active_pixels(depth, fresh, vis, vis, max_change=1e-4, margin_px=0).sum() == 1
    moved = np.zeros(vis.shape, bool)
    moved[19, 0] = True
    assert active_pixels(depth, before, vis, vis, moved=moved, max_change=1e-4, margin_px=0)[19, 0]


def test_active_pixels_checks_its_arguments():
    d = np.ones((4, 4))
    with pytest.raises(ValueError, match="previous_visibility"):
        active_pixels(d, d, d, np.ones((3, 4)))
    with pytest.raises(ValueError, match="max_change"):
        active_pixels(d, d, d, d, max_change=0)
    with pytest.raises(ValueError, match="margin_px"):
        active_pixels(d, d, d, d, margin_px=1.5)


def test_partner_changed_marks_matches_of_a_moved_or_relabelled_partner_pixel():
    """5.2 with 5.3: a partner of another group enters our rows at its depths, so its changes are ours."""
    d0 = np.full((3, 4), 10.0)
    d1 = d0.copy()
    d1[0, 1] = 10.01  # moved by 1e-3 of itself
    d1[2, 3] = 10.00001  # by 1e-6: settled
    v0 = np.full((3, 4), 2, np.uint8)
    v1 = v0.copy()
    v1[1, 2] = 1  # relabelled
    partner = np.array([1, 11, 6, 0, 5, -1])  # flat pixels in the partner
    pixel = np.array([7, 8, 9, 10, -1, 3])  # here (a 2 x 6 image: 12 pixels)
    got = partner_changed(pixel, partner, d1, d0, v1, v0, size=12, max_change=1e-4)
    assert got.shape == (12,) and np.flatnonzero(got).tolist() == [7, 9]  # -1 on either side: no mark
    with pytest.raises(ValueError, match="partner_previous_depth must have the shape"):
        partner_changed(pixel, partner, d1, d0[:2], v1, v0, size=12)
    with pytest.raises(ValueError, match="one entry per correspondence"):
        partner_changed(pixel[:2], partner, d1, d0, v1, v0, size=12)
    with pytest.raises(ValueError, match="max_change must be > 0"):
        partner_changed(pixel, partner, d1, d0, v1, v0, size=12, max_change=0)


def test_moved_points_relative_to_the_distance():
    C = np.zeros(3)
    X0 = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 10.0], [1.0, 2.0, 3.0]])
    X = X0 + np.array([[2e-4, 0, 0], [5e-5, 0, 0], [np.nan, 0, 0]])
    np.testing.assert_array_equal(moved_points(X, X0, C, max_change=1e-5), [True, False, True])
    with pytest.raises(ValueError, match="previous_points"):
        moved_points(X, X0[:2], C)


@pytest.fixture(scope="module")
def selective_run(tmp_path_factory):
    # (this small scene's resected centres move by up to 1.1e-4 of the depth per iteration, which blocks
    # freezing at 1e-4; at 320x240 and above 1e-4 freezes 60 to 90% of the pixels)
    options = FusionOptions(num_iterations=5, min_iterations=5, freeze_max_change=3e-4)
    return fuse_small_castle(tmp_path_factory.mktemp("selective"), options)


def test_a_selective_run_fixes_settled_depths_and_solves_the_last_iteration_whole(selective_run):
    scene, store, result, log = selective_run
    s = open_store(store)
    fixed = {e["iteration"]: e["fixed"] for e in log[1:]}
    assert fixed[1] == fixed[2] == 0  # two solves are needed before anything settles
    assert fixed[3] > 0 and fixed[4] > 0.2 * (log[4]["unknowns"] + fixed[4])  # measured: 18%, 29%
    assert fixed[5] == 0 and log[5]["final"]  # the final depths solve the complete system (3.5.4)
    assert log[4]["solver"]["converged"] and log[5]["solver"]["relative_residual"] <= 1e-6
    n = 0
    for c in result.main:
        vis = read_state(s, 4, c, "visibility_discontinuity")
        frozen = (vis >= 1) & ~read_state(s, 4, c, "active").astype(bool)
        n += int(frozen.sum())
        depth, interpolated = read_state(s, 4, c, "depth"), read_state(s, 4, c, "depth_interpolated")
        np.testing.assert_array_equal(depth[frozen], interpolated[frozen])  # fixed: kept as they were
        assert not s.exists(f"state/it005/{c}/active")
    assert n == fixed[4]


def test_a_selective_run_keeps_the_quality(selective_run):
    """Against the per-pixel mean, as test_fusion's 3-iteration run. Measured on this scene at 5
    iterations: median 0.735, floaters 0.489 of the mean's, coverage +0.18 points (every pixel
    solved in every iteration: 0.729, 0.476, +0.08)."""
    scene, store, result, _ = selective_run
    before, after, _, _ = quality_against_mean(scene, store, result.main, 5)
    assert after["median"] < 0.8 * before["median"]
    assert after["floaters"] < 0.7 * before["floaters"]
    assert after["coverage"] > before["coverage"] - 0.01


def test_fixed_interior_is_the_erosion_that_keeps_the_border():
    fixed = np.ones((6, 7), bool)
    fixed[2, 3] = False
    want = np.ones((6, 7), bool)
    want[1:4, 2:5] = False
    np.testing.assert_array_equal(fixed_interior(fixed), want)  # the image border does not erode
    with pytest.raises(ValueError, match="fixed"):
        fixed_interior(np.ones(4, bool))


def test_a_selective_run_with_solve_groups_fixes_settled_depths_too(selective_run, tmp_path):
    """5.3 with 5.2's solve groups: a partner of another group enters the rows at its depths, and
    the matches that see its depth or label change keep their pixels unknown (partner_changed).
    Measured on this scene (2 groups of 2): fixed 0% and 18% of the unknowns in iterations 3 and 4
    (the coupled run: 19%, 29%); median 0.723, floaters 0.486 of the mean's (coupled: 0.735, 0.520)."""
    scene, store, result, log = fuse_small_castle(
        tmp_path, FusionOptions(num_iterations=5, min_iterations=5, freeze_max_change=3e-4, max_cameras_per_solve=2))
    fixed = {e["iteration"]: e["fixed"] for e in log[1:]}
    assert fixed[1] == fixed[2] == 0 and fixed[5] == 0 and log[5]["final"]
    assert fixed[4] > 0.1 * (log[4]["unknowns"] + fixed[4])
    assert all(e["solver"]["converged"] for e in log[1:])
    s = open_store(store)
    for c in result.main:
        vis = read_state(s, 4, c, "visibility_discontinuity")
        frozen = (vis >= 1) & ~read_state(s, 4, c, "active").astype(bool)
        np.testing.assert_array_equal(read_state(s, 4, c, "depth")[frozen],
                                      read_state(s, 4, c, "depth_interpolated")[frozen])
    _, after, _, _ = quality_against_mean(scene, store, result.main, 5)
    _, ref, _, _ = quality_against_mean(*selective_run[:2], selective_run[2].main, 5)
    assert after["median"] < 1.1 * ref["median"] and after["floaters"] < 1.1 * ref["floaters"]


def test_the_selective_step_marks_the_moved_matches_and_their_margin():
    """selective_step: a moved correspondence's pixel and its margin stay active; with settled depths
    and labels the rest is fixed; the centres' test and the rows' choice of matches."""
    from depfusion.workers.selective import centres_settled, matches_with_unknowns, selective_step, selective_unknowns

    depth = np.full((10, 12), 5.0)
    vis = np.full((10, 12), 2, np.uint8)
    active = selective_step(depth, depth.copy(), vis, vis.copy(), [np.array([3 * 12 + 4])], [],
                            max_change=1e-4, margin_px=1)
    assert active[2:5, 3:6].all() and active.sum() == 9
    assert centres_settled(depth, [[0, 0, 0]], [[0, 0, 4e-4]], max_change=1e-4)  # 4e-4 <= 1e-4 * 5
    assert not centres_settled(depth, [[0, 0, 0]], [[0, 0, 6e-4]], max_change=1e-4)
    assert not centres_settled(np.zeros((2, 2)), [[0, 0, 0]], [[0, 0, 0]], max_change=1e-4)
    unknowns = selective_unknowns({"a": vis}, {"a": active})
    assert np.array_equal(unknowns["a"] >= 1, active) and selective_unknowns({"a": vis}, {})["a"] is vis
    interior = np.zeros(4, bool)
    interior[1] = True
    pi, pj = np.array([0, 1, 1, -1]), np.array([1, 1, -1, 0])
    assert matches_with_unknowns(pi, pj, interior, None, j_solved=False).tolist() == [True, False, False, False]
    assert matches_with_unknowns(pi, pj, interior, interior, j_solved=True).tolist() == [True, False, False, True]
