"""Depth system of thesis 3.5 (workers/depth/): surface model, projective rows, assembly, normal blocks, solver."""

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba.core.errors import NumbaWarning

from depfusion.storage.scene import Camera
from depfusion.workers import depth as ds
from depfusion.workers.depth import _normal_kernels as nk
from depfusion.workers.depth import reduction
from depfusion.workers.depth.rows import bilinear_weights
from depfusion.workers.depth.solver import _pcg_sgs
from depfusion.workers.geometry import back_project, project, projection_matrix
from depfusion.workers.repair import pixel_index


def make_cam(cid, C, R=np.eye(3), f=40.0, W=40, H=30, cx=None, cy=None):
    cx = (W - 1) / 2 if cx is None else cx
    cy = (H - 1) / 2 if cy is None else cy
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    return Camera(cid, f"images/{cid}.png", W, H, K, np.asarray(R, float), np.asarray(C, float))


def look_at(C, target=np.zeros(3)):
    z = np.asarray(target, float) - np.asarray(C, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.vstack([x, np.cross(z, x), z])


def apply_block(block, depth):
    """Residual of each row for a depth map (pixel entries only)."""
    return np.sum(block.vals * depth.reshape(-1)[block.cols], axis=1) - block.rhs


# ---------------------------------------------------------------- surface model


@pytest.mark.parametrize("order", [0, 1, 2])
def test_stencil_reproduces_polynomial_of_its_order(order):
    H, W = 12, 15
    vis = np.full((H, W), 2, np.uint8)
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    exact = {0: np.full((H, W), 3.0), 1: 3 + 0.2 * xx - 0.1 * yy, 2: 3 + 0.2 * xx - 0.1 * yy + 0.03 * xx**2 + 0.02 * yy**2 - 0.01 * xx * yy}
    block, omap = ds.surface_equations(vis, np.full((H, W), 0.5), surface_order=order)
    full = (block.vals != 0).sum(axis=1) == order + 2  # rows of the model order (not the fallback)
    assert full.sum() > 0.5 * block.n_rows
    assert np.abs(apply_block(block, exact[order])[full]).max() < 1e-12
    # a polynomial of the next degree is not reproduced
    bumped = exact[order] + 0.01 * xx ** (order + 1)
    assert np.abs(apply_block(block, bumped)[full]).max() > 1e-4
    assert omap.max() == order and omap[0, 0] == order


def test_surface_weights_follow_contrast():
    vis = np.full((4, 6), 2, np.uint8)
    contrast = np.full((4, 6), 0.5)
    contrast[0, 0] = 0.0  # floored by min_contrast
    block, _ = ds.surface_equations(vis, contrast, surface_order=0, smoothing_sigma=2.0, min_contrast=0.05)
    first = np.flatnonzero(block.cols[:, 0] == 0)  # rows anchored at pixel 0 (x and y)
    assert np.allclose(np.abs(block.vals[first]), 1 / (2.0 * 0.05))
    other = np.flatnonzero(block.cols[:, 0] == 7)
    assert np.allclose(np.abs(block.vals[other]), 1 / (2.0 * 0.5))


def test_order_fallback_map_by_hand():
    # visible 1 x 6 run in row 1 plus a 3-pixel column; forward stencils along x and y
    vis = np.zeros((5, 8), np.uint8)
    vis[1, 1:7] = 1  # x-run of 6: anchors 1,2,3 get order 2, 4 order 1, 5 order 0, 6 none
    vis[2:4, 3] = 2  # column 3 runs y = 1..3 (3 pixels)
    block, omap = ds.surface_equations(vis, np.full(vis.shape, 0.5), surface_order=2)
    expected = np.full(vis.shape, -1, np.int8)
    # row 1: x orders 2,2,2,1,0,none; y: only (1,3) has y-support (rows 1..3 -> order 1)
    expected[1, 1:7] = [2, 2, 1, 1, 0, 0]  # (1,3): min(x=2, y=1) = 1; (1,6) anchors nothing -> 0
    expected[2, 3] = 0  # y run 2..3: order 0 anchored at (2,3)
    expected[3, 3] = 0  # anchors nothing
    assert np.array_equal(omap, expected)
    # rows: x: 3 order-2 + 1 order-1 + 1 order-0; y: (1,3) order 1, (2,3) order 0
    nz = (block.vals != 0).sum(axis=1)
    assert sorted(nz.tolist()) == sorted([4, 4, 4, 3, 2, 3, 2])
    # an invisible pixel cuts stencils (a discontinuity has v = 0)
    vis2 = np.full((1, 9), 1, np.uint8)
    vis2[0, 4] = 0
    _, omap2 = ds.surface_equations(vis2, np.full(vis2.shape, 0.5))
    assert omap2.tolist() == [[2, 1, 0, 0, -1, 2, 1, 0, 0]]


def test_surface_equations_bad_arguments():
    with pytest.raises(ValueError, match="surface_order"):
        ds.surface_equations(np.ones((3, 3)), np.ones((3, 3)), surface_order=3)
    with pytest.raises(ValueError, match="contrast"):
        ds.surface_equations(np.ones((3, 3)), np.ones((3, 4)))


# ---------------------------------------------------------------- toy scenes


def plane_scene():
    """Two parallel main cameras on a fronto-parallel plane z = 5, integer disparity 4,
    plus a supporting camera: every row is exact at the true depths."""
    H, W = 30, 40
    A = make_cam("a", [0, 0, 0])
    B = make_cam("b", [0.5, 0, 0])
    S = make_cam("s", [0.3, -0.4, -0.5], R=look_at([0.3, -0.4, -0.5], [0, 0, 5]), f=30.0)
    Z = 5.0
    vis = {}
    for c in (A, B):
        v = np.zeros((H, W), np.uint8)
        v[3:27, 3:37] = 2
        vis[c.id] = v
    p = np.flatnonzero(vis["a"].ravel() == 2)
    X_ab = back_project(A.K, A.R, A.C, np.c_[p % W, p // W], np.full(p.size, Z))
    corr = [(A, B, X_ab, True)]
    for c in (A, B):
        q = np.flatnonzero(vis[c.id].ravel() == 2)
        corr.append((c, S, back_project(c.K, c.R, c.C, np.c_[q % W, q // W], np.full(q.size, Z)), False))
    return A, B, S, vis, corr, Z


def build_system(mains, vis, corr, *, contrast=0.5, **kw):
    blocks = []
    for c in mains:
        blk, _ = ds.surface_equations(vis[c.id], np.full(vis[c.id].shape, contrast), camera=c.id)
        blocks.append(blk)
    for ci, cj, X, main in corr:
        pi, pj = pixel_index(ci, X), pixel_index(cj, X)
        blocks.append(ds.projective_equations(ci, cj, X, pi, pj, vis[ci.id], vis[cj.id] if main else None,
                                              j_is_main=main, **kw))
    layout = ds.UnknownLayout.from_visibility([c.id for c in mains], [vis[c.id] for c in mains],
                                              [c.C for c in mains])
    A, b = ds.assemble(blocks, layout)
    return A, b, layout


def test_plane_exact_correspondences_give_exact_depths():
    A, B, S, vis, corr, Z = plane_scene()
    M, b, layout = build_system([A, B], vis, corr)
    assert layout.n_unknowns == 2 * 24 * 34
    x0 = ds.initial_vector(layout, [np.full((30, 40), 4.0)] * 2)
    x, info = ds.solve(M, b, x0, tol=1e-12, maxiter=5000)
    assert info["converged"]
    sol = ds.unpack(x, layout, cameras=[A, B])
    for cam, d in zip((A, B), sol.depths):
        v = vis[cam.id] > 0
        assert np.abs(d[v] - Z).max() / Z < 1e-6
        assert np.all(d[~v] == 0) and d.dtype == np.float32
    assert np.array_equal(sol.centres, layout.centres) and not sol.centre_shift.any()  # constants of the solve
    # relative to the scale of P (entries of ~0 would otherwise be held to atol 1e-8, below the rounding)
    PB = projection_matrix(B.K, B.R, B.C)
    assert np.allclose(sol.P[1], PB, rtol=1e-7, atol=1e-9 * np.abs(PB).max())


def test_main_main_rows_in_both_directions_triangulate():
    # one correspondence; principal points chosen so X projects onto pixel centres of both
    X = np.array([[0.3, -0.2, 6.0]])
    Ca, Cb = np.array([0.0, 0, 0]), np.array([2.0, 0.3, 0.5])
    Ra, Rb = look_at(Ca, [0, 0, 6]), look_at(Cb, [0, 0, 6])
    cams = []
    for cid, C, R in (("a", Ca, Ra), ("b", Cb, Rb)):
        c0 = make_cam(cid, C, R, W=20, H=20, cx=0, cy=0)
        x, _ = project(c0.K, c0.R, c0.C, X)
        cams.append(make_cam(cid, C, R, W=20, H=20, cx=10 - x[0, 0], cy=10 - x[0, 1]))
    a, b_ = cams
    vis = {c.id: np.full((20, 20), 2, np.uint8) for c in cams}
    pa, pb = pixel_index(a, X), pixel_index(b_, X)
    assert pa[0] == pb[0] == 10 + 10 * 20
    block = ds.projective_equations(a, b_, X, pa, pb, vis["a"], vis["b"], j_is_main=True)
    assert block.n_rows == 2
    layout = ds.UnknownLayout.from_visibility(["a", "b"], [vis["a"] * 0 + (np.arange(400).reshape(20, 20) == 210) * 2] * 2,
                                              [Ca, Cb])
    M, rhs = ds.assemble([block], layout)
    assert M.shape == (2, 2)
    lam = np.linalg.solve(M.toarray(), rhs)
    truth = [project(c.K, c.R, c.C, X)[1][0] for c in cams]
    assert np.allclose(lam, truth, rtol=1e-10)


def test_supporting_rows_use_depth_of_X():
    A = make_cam("a", [0, 0, 0])
    S = make_cam("s", [1.0, 0, 0], R=look_at([1.0, 0, 0], [0, 0, 5]))
    vis = np.full((30, 40), 2, np.uint8)
    X = np.array([[0.1, 0.2, 5.0], [0.0, 0.0, 4.0]])
    pa, ps = pixel_index(A, X), pixel_index(S, X)
    vis_a = vis.copy()
    vis_a.reshape(-1)[pa[1]] = 1  # second correspondence has no data support: no row
    blk = ds.projective_equations(A, S, X, pa, ps, vis_a, None, j_is_main=False, sigma_lambda=2.0)
    assert blk.n_rows == 1 and blk.width == 1  # lambda_ip only: the centres are constants (3.5.5)
    u, v = pa[0] % 40, pa[0] // 40
    ray = A.R.T @ np.linalg.solve(A.K, [u, v, 1.0])
    assert np.isclose(blk.vals[0, 0], S.R[2] @ ray / 2.0)
    # R_j(3) C_j + lambda_jq (3.14) with R_j(3) C_i moved to the right side
    assert np.isclose(blk.rhs[0], (S.R[2] @ S.C + S.R[2] @ (X[0] - S.C) - S.R[2] @ A.C) / 2.0)


def test_known_depths_interpolate_a_plane_exactly_on_data_pixels():
    """5.2: another group's main camera enters like a supporting one, at its current depths (3.14)."""
    H, W = 12, 16
    v, u = np.mgrid[0:H, 0:W]
    depth = 5.0 + 0.1 * u - 0.05 * v  # a plane in the image: bilinear interpolation is exact on it
    vis = np.full((H, W), 2, np.uint8)
    vis[0, 0] = 1  # interpolated: an unknown, but no data there
    vis[6, 9] = 0  # hidden
    xy = np.array([[3.25, 4.5], [10.4, 2.6], [0.2, 0.1], [8.6, 5.8], [3.0, 3.0], [-7.0, 1.0]])
    pixel = np.floor(xy + 0.5).astype(np.int64) @ np.array([1, W])
    pixel[-1] = -1  # outside the image
    got = ds.known_depths(depth, vis, xy, pixel)
    plane = 5.0 + 0.1 * xy[:, 0] - 0.05 * xy[:, 1]
    np.testing.assert_allclose(got[[0, 1, 4]], plane[[0, 1, 4]], rtol=1e-12)
    assert np.isnan(got[2])  # rounds to (0, 0), v = 1: no data support
    assert np.isnan(got[3])  # rounds to (9, 6), hidden
    assert np.isnan(got[5])
    with pytest.raises(ValueError, match="one shape"):
        ds.known_depths(depth, vis[:-1], xy, pixel)
    with pytest.raises(ValueError, match="subpixel must have shape"):
        ds.known_depths(depth, vis, xy[:, :1], pixel)


def test_known_depths_fall_back_to_the_nearest_pixel_beside_a_hidden_one():
    depth = np.arange(20.0).reshape(4, 5) + 1.0
    vis = np.full((4, 5), 2, np.uint8)
    vis[1, 3] = 0  # one of the four around (2.4, 1.2)
    got = ds.known_depths(depth, vis, np.array([[2.4, 1.2]]), np.array([1 * 5 + 2]))
    assert got[0] == depth[1, 2]  # the rounded pixel's own depth


def test_supporting_rows_with_given_depths_replace_the_depth_of_X():
    A = make_cam("a", [0, 0, 0])
    S = make_cam("s", [1.0, 0, 0], R=look_at([1.0, 0, 0], [0, 0, 5]))
    vis = np.full((30, 40), 2, np.uint8)
    X = np.array([[0.1, 0.2, 5.0], [0.0, 0.0, 4.0], [-0.1, 0.1, 4.5]])
    pa, ps = pixel_index(A, X), pixel_index(S, X)
    ref = ds.projective_equations(A, S, X, pa, ps, vis, None, j_is_main=False)
    z = (X - S.C) @ S.R[2]
    same = ds.projective_equations(A, S, X, pa, ps, vis, None, j_is_main=False, depth_j=z)
    np.testing.assert_array_equal(same.vals, ref.vals)
    np.testing.assert_allclose(same.rhs, ref.rhs, rtol=1e-14)
    other = ds.projective_equations(A, S, X, pa, ps, vis, None, j_is_main=False,
                                    depth_j=[z[0] + 0.5, np.nan, z[2]])
    assert other.n_rows == 2  # NaN: no row
    np.testing.assert_allclose(other.rhs, ref.rhs[[0, 2]] + [0.5, 0.0], rtol=1e-14)
    with pytest.raises(ValueError, match="depth_j must have one entry per correspondence"):
        ds.projective_equations(A, S, X, pa, ps, vis, None, j_is_main=False, depth_j=z[:2])


def test_noisy_correspondences_better_than_per_pixel_mean():
    rng = np.random.default_rng(1)
    A, B, S, vis, corr, Z = plane_scene()
    W = 40
    noisy = []
    for ci, cj, X, main in corr:
        noisy.append((ci, cj, X + rng.normal(0, 0.05, X.shape), main))
    M, b, layout = build_system([A, B], vis, noisy, contrast=0.2)
    x0 = ds.initial_vector(layout, [np.full((30, 40), Z)] * 2)
    x, info = ds.solve(M, b, x0, tol=1e-8)
    sol = ds.unpack(x, layout)
    # per-pixel mean of the depths of the correspondences of camera a
    sums, counts = np.zeros(30 * W), np.zeros(30 * W)
    for ci, cj, X, _ in noisy:
        for cam in (ci, cj):
            if cam.id != "a":
                continue
            pa = pixel_index(cam, X)
            d = project(cam.K, cam.R, cam.C, X)[1]
            ok = (pa >= 0) & (vis["a"].reshape(-1)[np.maximum(pa, 0)] == 2)
            np.add.at(sums, pa[ok], d[ok])
            np.add.at(counts, pa[ok], 1)
    has = counts > 0
    mean_err = np.sqrt(np.mean((sums[has] / counts[has] - Z) ** 2))
    sol_err = np.sqrt(np.mean((sol.depths[0].reshape(-1)[has] - Z) ** 2))
    assert sol_err < 0.5 * mean_err


# ---------------------------------------------------------------- solvers


def test_solve_reaches_tolerance():
    A_, B, S, vis, corr, Z = plane_scene()
    rng = np.random.default_rng(2)
    corr = [(ci, cj, X + rng.normal(0, 0.01, X.shape), m) for ci, cj, X, m in corr]
    M, b, layout = build_system([A_, B], vis, corr)
    x0 = ds.initial_vector(layout, [np.full((30, 40), 4.5)] * 2)
    x, info = ds.solve(M, b, x0, tol=1e-6)
    assert info["method"] == ds.METHOD == "cg_sgs"
    assert info["converged"] and info["relative_residual"] <= 1e-6
    _, rel = ds.normal_residual(M, x, b)
    assert np.isclose(rel, info["relative_residual"])
    assert set(info) >= {"method", "iterations", "relative_residual", "tolerance", "seconds", "converged"}
    assert info["tolerance"] == 1e-6


def test_not_converged_warns_with_remedy():
    A_, B, S, vis, corr, Z = plane_scene()
    M, b, layout = build_system([A_, B], vis, corr)
    x0 = ds.initial_vector(layout, [np.full((30, 40), 1.0)] * 2)
    with pytest.warns(RuntimeWarning, match="maxiter"):
        _, info = ds.solve(M, b, x0, tol=1e-12, maxiter=2)
    assert not info["converged"]


def test_empty_columns_keep_x0():
    vis = np.zeros((5, 5), np.uint8)
    vis[2, 2] = 1  # isolated interpolated pixel: no row at all
    vis[0, 0:3] = 2
    blk, omap = ds.surface_equations(vis, np.full((5, 5), 0.5), camera="a")
    assert omap[2, 2] == 0
    layout = ds.UnknownLayout.from_visibility(["a"], [vis], [np.zeros(3)])
    pin = ds.EquationBlock(np.array([[0]], np.int32), np.zeros((1, 1), np.int8), np.ones((1, 1)),
                           np.array([2.0]), ("a",), "test")
    M, b = ds.assemble([blk, pin], layout)
    x0 = np.array([0.0, 0, 0, 7.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", NumbaWarning)  # the solver's warnings, not a first compile's
        x, info = ds.solve(M, b, x0)
    assert np.allclose(x[:3], 2.0) and x[3] == 7.0


# ---------------------------------------------------------------- residual map


def test_residual_map_reading_of_eq_3_25():
    A_, B, S, vis, corr, Z = plane_scene()
    M, b, layout = build_system([A_, B], vis, corr)
    x = ds.initial_vector(layout, [np.full((30, 40), Z)] * 2)
    pix = np.flatnonzero(layout.index_maps[0] >= 0)[5]  # the sixth visible pixel in row-major order
    x[layout.index_maps[0][pix]] += 0.1  # one wrong depth in camera a
    maps, rel = ds.residual_map(M, x, b, layout)
    r = M.T @ (M @ x - b)
    assert np.isclose(rel, np.linalg.norm(r) / np.linalg.norm(M.T @ b))
    assert np.isclose(np.linalg.norm(np.concatenate([m.ravel() for m in maps])) ** 2, np.linalg.norm(M.T @ b) ** 2)
    assert maps[0].reshape(-1)[pix] == maps[0].max()
    assert np.all(maps[0][vis["a"] == 0] == 0)
    exact = ds.initial_vector(layout, [np.full((30, 40), Z)] * 2)
    maps0, rel0 = ds.residual_map(M, exact, b, layout)
    assert rel0 < 1e-12 and max(m.max() for m in maps0) >= 0


def test_layout_and_assemble_checks():
    vis = np.zeros((3, 4), np.uint8)
    vis[1, 1:3] = 2
    layout = ds.UnknownLayout.from_visibility(["a"], [vis], [[0, 0, 0]])
    assert layout.n_unknowns == layout.n_pixels == 2
    assert layout.pixel_column("a", [5, 6, 0]).tolist() == [0, 1, -1]
    bad = ds.EquationBlock(np.array([[0]], np.int32), np.zeros((1, 1), np.int8), np.ones((1, 1)),
                           np.zeros(1), ("a",), "test")
    with pytest.raises(ValueError, match="invisible"):
        ds.assemble([bad], layout)
    with pytest.raises(ValueError, match="camera_ids"):
        ds.UnknownLayout.from_visibility(["a", "a"], [vis, vis], np.zeros((2, 3)))


def test_layout_numbers_each_camera_tile_by_tile_and_the_order_leaves_the_solution():
    """Unknowns tile by tile (tile=1: row-major); renumbering them permutes the system, not its solution."""
    vis = np.zeros((11, 19), np.uint8)
    vis[1:10, 2:18] = 2
    vis[4, 5] = 0
    rowwise = ds.UnknownLayout.from_visibility(["a"], [vis], [[0, 0, 0]], tile=1)
    assert rowwise.index_maps[0][np.flatnonzero(vis)].tolist() == list(range(int(np.count_nonzero(vis))))
    tiled = ds.UnknownLayout.from_visibility(["a"], [vis], [[0, 0, 0]], tile=4)
    cols = tiled.index_maps[0].reshape(vis.shape)
    assert sorted(cols[vis > 0].tolist()) == list(range(int(np.count_nonzero(vis))))
    assert np.all(cols[vis == 0] == -1)
    # tile (0, 0) covers rows 0-3, columns 0-3: its visible pixels (rows 1-3, columns 2-3) come first, row by row
    assert cols[1:4, 2:4].ravel().tolist() == list(range(6))
    assert cols[1, 4] == 6  # then tile (0, 1), from its first visible row
    with pytest.raises(ValueError, match="tile"):
        ds.UnknownLayout.from_visibility(["a"], [vis], [[0, 0, 0]], tile=0)
    A_, B, S, pvis, corr, Z = plane_scene()
    depths = []
    for t in (1, ds.UNKNOWN_TILE):
        blocks = [ds.surface_equations(pvis[c.id], np.full(pvis[c.id].shape, 0.5), camera=c.id)[0] for c in (A_, B)]
        for ci, cj, X, main in corr:
            blocks.append(ds.projective_equations(ci, cj, X, pixel_index(ci, X), pixel_index(cj, X), pvis[ci.id],
                                                  pvis[cj.id] if main else None, j_is_main=main))
        layout = ds.UnknownLayout.from_visibility(["a", "b"], [pvis["a"], pvis["b"]], [A_.C, B.C], tile=t)
        M, b = ds.assemble(blocks, layout)
        x0 = ds.initial_vector(layout, [np.full(pvis["a"].shape, Z + 0.2)] * 2)
        x, info = ds.solve(M, b, x0, tol=1e-10)
        assert info["converged"]
        depths.append(np.concatenate([m.ravel() for m in layout.to_maps(x)]))
    assert np.allclose(depths[0], depths[1], rtol=1e-7, atol=0)
    assert np.allclose(depths[1][depths[1] > 0], Z, rtol=1e-6)


# ---------------------------------------------------------------- normal blocks (reduction)


def three_camera_blocks():
    """Blocks of a 3-camera plane scene grouped as the equations tasks group them."""
    Z, H, W = 5.0, 30, 40
    cams = [make_cam("a", [0, 0, 0]), make_cam("b", [0.5, 0, 0]), make_cam("c", [1.0, 0.1, 0])]
    S = make_cam("s", [0.3, -0.4, -0.5], R=look_at([0.3, -0.4, -0.5], [0, 0, 5]), f=30.0)
    rng = np.random.default_rng(3)
    vis = {}
    for k, c in enumerate(cams):
        v = np.zeros((H, W), np.uint8)
        v[3 + k:27, 3:37 - k] = 2
        v[10:14, 8:12] = 1  # some interpolated pixels
        vis[c.id] = v
    contrast = {c.id: rng.uniform(0, 1, (H, W)) for c in cams}
    groups = []
    for c, partners in ((cams[0], [(cams[1], True), (S, False)]), (cams[1], [(cams[2], True)]), (cams[2], [])):
        blocks = [ds.surface_equations(vis[c.id], contrast[c.id], camera=c.id)[0]]
        q = np.flatnonzero(vis[c.id].ravel() == 2)
        X = back_project(c.K, c.R, c.C, np.c_[q % W, q // W] + rng.uniform(-0.4, 0.4, (q.size, 2)),
                         Z + rng.normal(0, 0.01, q.size))
        for cj, main in partners:
            pi, pj = pixel_index(c, X), pixel_index(cj, X)
            xi, xj = project(c.K, c.R, c.C, X)[0], project(cj.K, cj.R, cj.C, X)[0]
            blocks.append(ds.projective_equations(c, cj, X, pi, pj, vis[c.id], vis[cj.id] if main else None,
                                                  j_is_main=main, subpixel_i=xi, subpixel_j=xj))
            blocks.append(ds.data_equations(c, X, pi, vis[c.id], subpixel=xi))
        groups.append((c, blocks))
    layout = ds.UnknownLayout.from_visibility([c.id for c in cams], [vis[c.id] for c in cams],
                                              [c.C for c in cams])
    return cams, vis, groups, layout


def normal_blocks_of(cams, vis, groups, layout):
    ids = [c.id for c in cams]
    out = []
    for c, blocks in groups:
        touched = {cam for blk in blocks for cam in blk.cameras if cam in ids}
        sub = [i for i in ids if i in touched]
        local = ds.UnknownLayout.from_visibility(sub, [vis[i] for i in sub],
                                                 [cams[ids.index(i)].C for i in sub])
        out.append(ds.normal_block(blocks, local))
    return out


def test_normal_system_equals_normal_equations_of_the_rows():
    cams, vis, groups, layout = three_camera_blocks()
    all_blocks = [blk for _, blocks in groups for blk in blocks]
    A, b = ds.assemble(all_blocks, layout)
    system = ds.normal_system(normal_blocks_of(cams, vis, groups, layout), layout)
    assert system.n_rows == A.shape[0]
    N = (A.T @ A).toarray()
    Atb = A.T @ b
    assert np.allclose(system.pixel.toarray(), N, rtol=0, atol=1e-9 * np.abs(N).max())
    assert np.allclose(system.rhs, Atb, rtol=0, atol=1e-9 * np.abs(Atb).max())
    assert np.allclose(system.diagonal, np.diag(N), rtol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(3):
        v = rng.normal(size=layout.n_unknowns)
        assert np.allclose(system.matvec(v), N @ v, rtol=0, atol=1e-9 * np.abs(N @ v).max())


def _direct_solution(system):
    """The exact solution of ``N x = A^T b`` (SuperLU) and ``lambda_min(N)``: an ``x`` with
    ``N x - A^T b = r`` is within ``||r|| / lambda_min`` of it."""
    N = system.pixel.tocsc()
    x = spla.splu(N).solve(system.rhs)
    lam_min = spla.eigsh(N, k=1, sigma=0, which="LM", return_eigenvectors=False)[0]
    assert lam_min > 0
    return x, lam_min


def test_solve_normal_matches_solve_on_rows():
    """solve_normal on the summed normal blocks and solve on the rows: each solution meets the other's
    equations to the tolerance, and both are within the distance their residuals allow of the exact
    solution. The iteration counts are not compared: the two products round differently, so CG's path,
    and where it crosses the tolerance, differs by machine."""
    cams, vis, groups, layout = three_camera_blocks()
    all_blocks = [blk for _, blocks in groups for blk in blocks]
    A, b = ds.assemble(all_blocks, layout)
    system = ds.normal_system(normal_blocks_of(cams, vis, groups, layout), layout)
    x0 = ds.initial_vector(layout, [np.where(vis[c.id] >= 1, 5.2, 0.0) for c in cams])
    x_rows, info_rows = ds.solve(A, b, x0, tol=1e-6, maxiter=20000)
    x, info = ds.solve_normal(system, x0, tol=1e-6, maxiter=20000)
    for i in (info_rows, info):
        assert i["converged"] and i["relative_residual"] <= 1e-6
    # the tolerance holds for the other formulation too (1%: the rounding of the other product)
    assert ds.normal_residual(A, x, b)[1] <= 1.01e-6
    assert np.linalg.norm(system.residual(x_rows)[0]) <= 1.01e-6 * np.linalg.norm(system.rhs)
    x_exact, lam_min = _direct_solution(system)
    for v in (x, x_rows):
        assert np.linalg.norm(v - x_exact) <= 1.01 * np.linalg.norm(system.residual(v)[0]) / lam_min + 1e-9
    maps, rel_map = ds.normal_residual_map(system, x)
    maps_rows, rel_rows = ds.residual_map(A, x, b, layout)
    assert np.isclose(rel_map, rel_rows, rtol=1e-6)
    for m, mr in zip(maps, maps_rows):
        assert np.allclose(m, mr, rtol=1e-4, atol=1e-6 * mr.max())


def test_normal_system_consume_frees_blocks_and_gives_the_same_system():
    import gc
    import weakref

    cams, vis, groups, layout = three_camera_blocks()
    keep = ds.normal_system(normal_blocks_of(cams, vis, groups, layout), layout)
    nbs = normal_blocks_of(cams, vis, groups, layout)
    refs = [weakref.ref(nb.pixel) for nb in nbs]
    system = ds.normal_system(nbs, layout, consume=True)
    gc.collect()
    assert nbs == [] and all(r() is None for r in refs)  # emptied, and nothing else held the blocks
    assert (system.pixel != keep.pixel).nnz == 0
    assert np.array_equal(system.rhs, keep.rhs) and np.array_equal(system.diagonal, keep.diagonal)


def test_normal_system_rejects_other_visibility():
    cams, vis, groups, layout = three_camera_blocks()
    nbs = normal_blocks_of(cams, vis, groups, layout)
    vis2 = dict(vis)
    vis2["b"] = vis["b"].copy()
    vis2["b"][20, 20] = 0
    other = ds.UnknownLayout.from_visibility([c.id for c in cams], [vis2[c.id] for c in cams], [c.C for c in cams])
    with pytest.raises(ValueError, match="pixels of camera 'b'"):
        ds.normal_system(nbs, other)


def test_solve_normal_empty_unknowns_keep_x0():
    vis = np.zeros((5, 5), np.uint8)
    vis[2, 2] = 1  # isolated interpolated pixel: no row at all
    vis[0, 0:3] = 2
    blk, _ = ds.surface_equations(vis, np.full((5, 5), 0.5), camera="a")
    layout = ds.UnknownLayout.from_visibility(["a"], [vis], [np.zeros(3)])
    pin = ds.EquationBlock(np.array([[0]], np.int32), np.zeros((1, 1), np.int8), np.ones((1, 1)),
                           np.array([2.0]), ("a",), "test")
    system = ds.normal_system([ds.normal_block([blk, pin], layout)], layout)
    x0 = np.array([0.0, 0, 0, 7.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", NumbaWarning)  # the solver's warnings, not a first compile's
        x, info = ds.solve_normal(system, x0)
    assert np.allclose(x[:3], 2.0) and x[3] == 7.0


def test_threaded_products_are_the_single_thread_ones(monkeypatch):
    cams, vis, groups, layout = three_camera_blocks()
    nbs = normal_blocks_of(cams, vis, groups, layout)
    one = ds.normal_system(nbs, layout)
    monkeypatch.setattr(reduction, "MIN_THREADED_NNZ", 1)  # the test system is small
    for threads in (2, 3):
        many = ds.normal_system(nbs, layout, threads=threads)
        assert len(many._bands) == threads  # row bands of about equal entries, covering all rows
        assert [b[0] for b in many._bands][0] == 0 and many._bands[-1][1] == layout.n_pixels
        assert all(b0[1] == b1[0] for b0, b1 in zip(many._bands[:-1], many._bands[1:]))
        nnz = [B.nnz for _, _, B in many._bands]
        assert sum(nnz) == many.pixel.nnz and max(nnz) - min(nnz) < 0.1 * many.pixel.nnz
        v = np.random.default_rng(threads).normal(size=layout.n_unknowns)
        assert np.array_equal(many.matvec(v), one.matvec(v))  # same sums per row: bit-identical
        x0 = ds.initial_vector(layout, [np.where(vis[c.id] >= 1, 5.2, 0.0) for c in cams])
        x1, i1 = ds.solve_normal(one, x0, maxiter=20000)
        x2, i2 = ds.solve_normal(many, x0, maxiter=20000)
        assert i1["converged"] and i1["iterations"] == i2["iterations"] and np.array_equal(x1, x2)
    assert many.nnz == many.pixel.nnz


def test_solve_normal_reaches_tolerance_near_the_exact_depths():
    """The solve stops at ||N x - A^T b|| <= tol ||A^T b|| and is then within the error that residual
    allows of the exact solution: ||x - x_exact|| <= ||r|| / lambda_min(N)."""
    cams, vis, groups, layout = three_camera_blocks()
    system = ds.normal_system(normal_blocks_of(cams, vis, groups, layout), layout)
    x0 = ds.initial_vector(layout, [np.where(vis[c.id] >= 1, 5.2, 0.0) for c in cams])
    x, info = ds.solve_normal(system, x0, tol=1e-6, maxiter=20000)
    assert info["method"] == "cg_sgs" and info["converged"] and info["relative_residual"] <= 1e-6
    r, rel = system.residual(x)
    assert rel == info["relative_residual"]
    x_exact, lam_min = _direct_solution(system)
    assert np.linalg.norm(x - x_exact) <= 1.01 * np.linalg.norm(r) / lam_min + 1e-6 * np.linalg.norm(x_exact)
    assert np.abs(x - x_exact).max() < 1e-3 * np.abs(x_exact).max()


def test_cg_sgs_sweep_threads_share_the_sweep_without_changing_the_depths():
    """One block swept by 1 or 2 wavefront threads over the tile rows: the same depths, bit for bit,
    and the receipt counts the CG iterations per thread count."""
    cams, vis, groups, layout = three_camera_blocks()
    system = ds.normal_system(normal_blocks_of(cams, vis, groups, layout), layout)
    x0 = ds.initial_vector(layout, [np.where(vis[c.id] >= 1, 5.2, 0.0) for c in cams])
    assert layout.tile_rows().size > 2
    (x1, i1), (x2, i2) = (ds.solve_normal(system, x0, tol=1e-8, maxiter=20000, sweep_threads=t) for t in (1, 2))
    # by construction on any machine: every row computed as in the one-thread sweep, p . q summed per segment
    # either way, and whichever count _SweepPace picks per iteration (it reads the clock) changes no number
    assert i1["converged"] and np.array_equal(x1, x2) and i1["iterations"] == i2["iterations"]
    assert i1["sweep_threads"] == {"1": i1["iterations"]}
    assert sum(i2["sweep_threads"].values()) == i2["iterations"] and set(i2["sweep_threads"]) <= {"1", "2"}
    # (median milliseconds rounded to 0.01: 0.0 is a true reading of a sweep under 5 us on a fast core)
    assert set(i2["sweep_ms"]) == set(i2["sweep_threads"]) and all(v >= 0 for v in i2["sweep_ms"].values())


def test_sgs_cg_solves_a_random_spd_system():
    """(The triangular solves themselves: tests/test_ssor.py.)"""
    rng = np.random.default_rng(5)
    B = sp.random(60, 60, density=0.1, random_state=rng, format="csr")
    M = (B @ B.T + sp.eye(60)).tocsr()
    M.sort_indices()
    v = rng.normal(size=60)
    dx, it = _pcg_sgs(M, v, 1e-10 * np.linalg.norm(v), 500)
    assert np.linalg.norm(M @ dx - v) <= 1e-10 * np.linalg.norm(v) and it < 60


def test_normal_system_sums_blocks_on_non_adjacent_cameras():
    """A block on cameras 0 and 2 (columns not contiguous in the system) adds like the others."""
    cams, vis, groups, layout = three_camera_blocks()
    c0, c2 = cams[0], cams[2]
    q = np.flatnonzero(vis[c0.id].ravel() == 2)
    rng = np.random.default_rng(3)
    X = back_project(c0.K, c0.R, c0.C, np.c_[q % 40, q // 40] + rng.uniform(-0.4, 0.4, (q.size, 2)), np.full(q.size, 5.0))
    pi, pj = pixel_index(c0, X), pixel_index(c2, X)
    xi, xj = project(c0.K, c0.R, c0.C, X)[0], project(c2.K, c2.R, c2.C, X)[0]
    extra = ds.projective_equations(c0, c2, X, pi, pj, vis[c0.id], vis[c2.id], j_is_main=True,
                                    subpixel_i=xi, subpixel_j=xj)
    groups = groups + [(c0, [extra])]
    all_blocks = [blk for _, blocks in groups for blk in blocks]
    A, b = ds.assemble(all_blocks, layout)
    nbs = normal_blocks_of(cams, vis, groups, layout)
    assert nbs[-1].cameras == (c0.id, c2.id)
    system = ds.normal_system(nbs, layout)
    N = (A.T @ A).toarray()
    assert np.allclose(system.pixel.toarray(), N, rtol=0, atol=1e-12 * np.abs(N).max())
    assert system.pixel.has_sorted_indices
    assert np.allclose(system.rhs, A.T @ b, rtol=0, atol=1e-12 * np.abs(A.T @ b).max())


def test_normal_block_rejects_invisible_pixels():
    cams, vis, groups, layout = three_camera_blocks()
    c, blocks = groups[0]
    hidden = {k: v.copy() for k, v in vis.items()}
    hidden[cams[1].id][:] = 0  # camera 1 pixels referred to by the projective rows are no unknowns
    sub = [cams[0].id, cams[1].id]
    local = ds.UnknownLayout.from_visibility(sub, [hidden[i] for i in sub], [cams[0].C, cams[1].C])
    with pytest.raises(ValueError, match=f"invisible pixels of camera {cams[1].id!r}"):
        ds.normal_block(blocks, local)


# ---------------------------------------------------------------- compiled normal blocks (workers/depth/_normal_kernels.py)


def _scipy_normal_block(blocks, layout):
    """``A^T A`` (sorted) and ``A^T b`` of the assembled rows through scipy, and the rows ``A``, ``b``."""
    A, b = ds.assemble(blocks, layout)
    At = A.T.tocsr()
    pixel = At @ A
    pixel.sort_indices()
    return pixel, At @ b, A, b


def _same_csr(a, b):
    return (a.shape == b.shape and np.array_equal(np.asarray(a.indptr, np.int64), np.asarray(b.indptr, np.int64))
            and np.array_equal(a.indices, b.indices) and np.array_equal(a.data, b.data))


def _rounding_slack(A, b):
    """How far two evaluations of ``A^T A`` and ``A^T b`` from the same products may differ: each sum of ``m``
    products is within ``gamma_m sum |products|`` of the exact one in any order, with or without fused
    multiply-adds (Higham, Accuracy and Stability of Numerical Algorithms, 3.1), so two are within twice that.
    (A compiled kernel and scipy's compiled loops round alike only where neither fuses multiply-adds.)
    ``A``: CSR, a column may repeat in a row. Returns ``slack(rows, cols)`` for entries of ``A^T A`` and the
    slack of ``A^T b``."""
    u = np.finfo(np.float64).eps / 2
    gamma2 = lambda m: 2 * m * u / (1 - m * u)  # noqa: E731
    absA = sp.csr_matrix((np.abs(A.data), A.indices, A.indptr), shape=A.shape)  # |v| before any repeat is summed
    ones = sp.csr_matrix((np.ones(A.data.size), A.indices, A.indptr), shape=A.shape)
    S, count = (absA.T @ absA).tocsr(), (ones.T @ ones).tocsr()  # sum |products|, number of products

    def slack(rows, cols):
        return gamma2(np.asarray(count[rows, cols]).ravel()) * np.asarray(S[rows, cols]).ravel()

    return slack, gamma2(ones.T @ np.ones(A.shape[0])) * (absA.T @ np.abs(b))


def _same_csr_to_rounding(got, ref, slack):
    """The same pattern, values within ``slack(rows, cols)``. (Only a sum that is exactly 0 in one rounding
    could change the pattern; the exact cancellations of these tests are exact in any.)"""
    if not (got.shape == ref.shape and np.array_equal(np.asarray(got.indptr, np.int64), np.asarray(ref.indptr, np.int64))
            and np.array_equal(got.indices, ref.indices)):
        return False
    rows = np.repeat(np.arange(got.shape[0]), np.diff(got.indptr))
    return bool(np.all(np.abs(got.data - ref.data) <= slack(rows, got.indices)))


def _camera_blocks_and_layouts():
    """Per camera of :func:`three_camera_blocks`: its equation blocks and the sub-layout of the cameras
    they touch, as the equations task builds them."""
    cams, vis, groups, _ = three_camera_blocks()
    ids = [c.id for c in cams]
    for _, blocks in groups:
        sub = [i for i in ids if i in {cam for blk in blocks for cam in blk.cameras}]
        yield blocks, ds.UnknownLayout.from_visibility(sub, [vis[i] for i in sub], [cams[ids.index(i)].C for i in sub])


def test_compiled_normal_block_equals_scipy_to_rounding():
    """Surface rows (zero padding), projective rows main-main and supporting (bilinear, nearest-pixel
    fallback rows with weights 1, 0, 0, 0) and data rows: the same CSR pattern as scipy's product of the
    assembled rows, the values within the rounding of their sums (bit for bit where scipy's loops fuse
    no multiply-adds)."""
    for blocks, local in _camera_blocks_and_layouts():
        new = ds.normal_block(blocks, local)
        pixel, rhs, A, b = _scipy_normal_block(blocks, local)
        slack, rhs_slack = _rounding_slack(A, b)
        assert _same_csr_to_rounding(new.pixel, pixel, slack) and new.pixel.has_sorted_indices
        assert np.all(np.abs(new.rhs_pixel - rhs) <= rhs_slack)
        assert new.n_rows == A.shape[0] and new.pixel_counts == tuple(int(np.count_nonzero(m >= 0))
                                                                      for m in local.index_maps)


def test_compiled_normal_block_repeated_columns_in_a_row():
    """Rows that name one pixel several times with non-zero values (summed by scipy entry by entry,
    in entry order), exact cancellation to 0 (dropped), and an empty row."""
    vis = np.full((3, 4), 2, np.uint8)
    vis[0, 0] = 0
    layout = ds.UnknownLayout.from_visibility(["a"], [vis], np.zeros((1, 3)))
    cols = np.array([[1, 1, 5, 1], [2, 3, 2, 3], [6, 7, 6, 6], [11, 11, 11, 11]], np.int32)
    vals = np.array([[0.3, 0.7, -1.1, 1e-17], [1.0, 1.0, -1.0, -1.0], [0.1, 0.2, 0.3, 0.0], [0.0, 0, 0, 0]])
    blk = ds.EquationBlock(cols, np.zeros(cols.shape, np.int8), vals, np.array([1.0, -2.0, 0.5, 3.0]), ("a",),
                           "surface")
    new = ds.normal_block([blk], layout)
    pixel, rhs, A, b = _scipy_normal_block([blk], layout)
    slack, rhs_slack = _rounding_slack(A, b)
    assert _same_csr_to_rounding(new.pixel, pixel, slack) and np.all(np.abs(new.rhs_pixel - rhs) <= rhs_slack)
    A = A.toarray()
    assert np.allclose(new.pixel.toarray(), A.T @ A, rtol=0, atol=1e-15)


def test_compiled_bilinear_matches_the_formula():
    rng = np.random.default_rng(4)
    W, H = 9, 7
    vis = rng.integers(0, 3, (H, W)).astype(np.uint8)
    xy = np.column_stack([rng.uniform(-1.5, W + 0.5, 500), rng.uniform(-1.5, H + 0.5, 500)])
    xy[:20] = np.round(xy[:20])  # integer positions: weight 0 entries
    p = (np.clip(np.floor(xy[:, 1] + 0.5), 0, H - 1) * W + np.clip(np.floor(xy[:, 0] + 0.5), 0, W - 1)).astype(np.int64)
    index, weight = bilinear_weights(xy, p, vis, W, H)
    x0, y0 = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
    fx, fy = xy[:, 0] - x0, xy[:, 1] - y0
    ref_i = np.stack([y0 * W + x0, y0 * W + x0 + 1, (y0 + 1) * W + x0, (y0 + 1) * W + x0 + 1], axis=1)
    ref_w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    inside = (x0 >= 0) & (x0 + 1 < W) & (y0 >= 0) & (y0 + 1 < H)
    ok = inside.copy()
    ok[inside] = np.all(vis.ravel()[ref_i[inside]] >= 1, axis=1)
    assert 50 < ok.sum() < 450  # both cases occur
    assert np.array_equal(index[ok], ref_i[ok]) and np.array_equal(weight[ok], ref_w[ok])
    assert np.all(index[~ok] == p[~ok, None]) and np.all(weight[~ok] == [1.0, 0.0, 0.0, 0.0])




def _random_rows(rng, n_rows, n_cols, max_len, *, duplicates, zeros, sort, dtype):
    """Random sparse rows (row-major G, V): empty rows, optional repeated columns and zero values."""
    lengths = rng.integers(0, max_len + 1, n_rows)
    lengths[rng.random(n_rows) < 0.1] = 0  # empty rows
    rowptr = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    G = np.empty(rowptr[-1], dtype)
    for r in range(n_rows):  # (small test arrays)
        L = lengths[r]
        if duplicates:
            cols = rng.integers(0, n_cols, L)
            if L > 1:
                cols[-1] = cols[0]  # at least one repeat
        else:
            cols = rng.choice(n_cols, L, replace=False)
        G[rowptr[r] : rowptr[r + 1]] = np.sort(cols, kind="stable") if sort else cols
    V = rng.normal(size=G.size)
    if zeros:
        V[rng.random(G.size) < 0.15] = 0.0
    return rowptr, G, V, rng.normal(size=n_rows)


@pytest.mark.parametrize("duplicates", [False, True])
@pytest.mark.parametrize("sort", [False, True])
@pytest.mark.parametrize("dtype", [np.int32, np.int64])
def test_gram_against_scipy(duplicates, sort, dtype):
    """nk.gram = scipy's sorted A.T @ A and A.T @ b: the same pattern (exact zeros dropped), exactly symmetric,
    the values within the rounding of their sums (bit for bit without repeated columns in a row where scipy's
    loops fuse no multiply-adds)."""
    rng = np.random.default_rng(11 + 2 * duplicates + sort)
    n_rows, n_cols = 3000, 700
    rowptr, G, V, b = _random_rows(rng, n_rows, n_cols, 9, duplicates=duplicates, zeros=True, sort=sort, dtype=dtype)
    G0, V0 = G.copy(), V.copy()
    indptr, indices, data, Atb = nk.gram(rowptr, G, V, b, n_cols)
    assert np.array_equal(G, G0) and np.array_equal(V, V0)  # the inputs are not changed
    A = sp.csr_matrix((V, G, rowptr), shape=(n_rows, n_cols))
    At = A.T.tocsr()
    ref = At @ A
    ref.sort_indices()
    assert indices.dtype == dtype and indptr.shape == (n_cols + 1,)
    got = sp.csr_matrix((data, indices, indptr), shape=(n_cols, n_cols))
    assert got.has_sorted_indices and not np.any(data == 0)
    # the same pattern up to entries whose sum is exactly 0 in one summation order only (none occur here)
    assert np.array_equal(indptr, ref.indptr) and np.array_equal(indices, ref.indices)
    slack, rhs_slack = _rounding_slack(A, b)
    assert _same_csr_to_rounding(got, ref, slack)
    assert np.array_equal(got.T.tocsr().data, data)  # exactly symmetric
    assert np.all(np.abs(Atb - At @ b) <= rhs_slack)
    assert np.allclose(got.toarray(), A.toarray().T @ A.toarray(), rtol=0, atol=1e-12)


def test_gram_consume_empties_the_list_and_handles_long_rows():
    """gram_consume clears its list; a row of 5000 entries on 7 columns (the transpose's packed entries need
    64 bits then) and rows that cancel exactly to 0 (dropped)."""
    rng = np.random.default_rng(5)
    long_cols = np.sort(rng.integers(0, 7, 5000)).astype(np.int32)
    G = np.concatenate([long_cols, np.array([2, 3, 2, 3], np.int32), np.array([8, 9], np.int32)])
    V = np.concatenate([rng.normal(size=5000), [1.0, 1.0, -1.0, -1.0], [0.5, 0.0]])
    rowptr = np.array([0, 5000, 5002, 5004, 5006], np.int64)  # row 1 + row 2: (2, 3) cancels to 0
    b = rng.normal(size=4)
    rows = [rowptr, G, V, b]
    indptr, indices, data, Atb = nk.gram_consume(rows, 10)
    assert rows == []
    A = sp.csr_matrix((V, G, rowptr), shape=(4, 10))
    ref = A.T.tocsr() @ A
    ref.eliminate_zeros()
    ref.sort_indices()
    assert np.array_equal(indptr, ref.indptr) and np.array_equal(indices, ref.indices)
    absA = sp.csr_matrix((np.abs(V), G, rowptr), shape=(4, 10))  # (abs(A) would sum the repeats first)
    scale = (absA.T.tocsr() @ absA).toarray()[np.repeat(np.arange(10), np.diff(indptr)), indices]
    # 700 occurrences of every column in the long row: its 500 000 products per entry summed in another order
    assert np.all(np.abs(data - ref.data) <= 1e-12 * scale)
    assert np.all(np.abs(Atb - A.T.tocsr() @ b) <= _rounding_slack(A, b)[1])
    assert indices.tolist()[indptr[8] : indptr[9]] == [8] and indptr[10] == indptr[9]  # (9, 9): 0 * 0 dropped


def test_gram_rejects_bad_arguments():
    rowptr, G, V, b = np.array([0, 2]), np.array([0, 1], np.int32), np.ones(2), np.ones(1)
    with pytest.raises(ValueError, match="rowptr"):
        nk.gram(np.array([1, 2]), G, V, b, 2)
    with pytest.raises(ValueError, match="G and V"):
        nk.gram(rowptr, G, np.ones(3), b, 2)
    with pytest.raises(ValueError, match="b must"):
        nk.gram(rowptr, G, V, np.ones(2), 2)
    with pytest.raises(ValueError, match="columns in"):
        nk.gram(rowptr, G, V, b, 1)
    indptr, indices, data, Atb = nk.gram(np.zeros(1, np.int64), np.zeros(0, np.int32), np.zeros(0), np.zeros(0), 3)
    assert indptr.tolist() == [0, 0, 0, 0] and indices.size == 0 and data.size == 0 and Atb.tolist() == [0, 0, 0]
    assert all(nk.empty(5, t).dtype == t and nk.empty(5, t).shape == (5,) for t in (np.int32, np.int64, np.float64))


def test_block_entries_sorts_each_row():
    """block_entries writes every row's layout columns in increasing order (stable), zeros left out."""
    cols = np.array([[3, 1, 2, 0], [0, 0, 3, 1]], np.int32)
    cams = np.zeros(cols.shape, np.int8)
    vals = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 0.0, 7.0]])
    bigmap = np.array([10, 11, 12, 13], np.int32)
    G, V, rowptr = np.empty(8, np.int32), np.empty(8), np.zeros(3, np.int64)
    bad, end = nk.block_entries(cols, cams, vals, np.arange(4), np.zeros(1), np.array([4]), bigmap, G, V, 0, rowptr, 0)
    assert bad == -1 and end == 7 and rowptr.tolist() == [0, 4, 7]
    assert G[:7].tolist() == [10, 11, 12, 13, 10, 10, 11] and V[:7].tolist() == [4.0, 2.0, 3.0, 1.0, 5.0, 6.0, 7.0]

@pytest.mark.parametrize("n_parts", [1, 2, 3])
def test_merge_rows_is_scipys_chained_sum_bit_for_bit(n_parts):
    """The depth task's band sum (depfusion.workers.depth._reduction_kernels.merge_rows) against scipy's S_0 + S_1 + ...:
    same columns, same bits, exact cancellations dropped (one part: its explicit zero kept)."""
    from depfusion.workers.depth._reduction_kernels import merge_rows

    rng = np.random.default_rng(40 + n_parts)
    n_rows, n_cols, lo = 60, 200, 5
    mats, cmaps = [], []
    for _ in range(n_parts):
        M = sp.random(n_rows + 10, 120, density=0.08, random_state=rng, format="csr")
        M.sum_duplicates()
        mats.append(M)
        cmaps.append(np.sort(rng.choice(n_cols, size=120, replace=False)))
    mats[0].data[mats[0].indptr[lo + 2]] = 0.0  # an explicit zero in row 2 of the band
    if n_parts >= 2:  # part 1 cancels part 0 exactly in some entry of the band
        cancelled = False
        for i in range(lo, lo + n_rows):
            a0, a1 = mats[0], mats[1]
            c0 = cmaps[0][a0.indices[a0.indptr[i] : a0.indptr[i + 1]]]
            c1 = cmaps[1][a1.indices[a1.indptr[i] : a1.indptr[i + 1]]]
            common = [c for c in np.intersect1d(c0, c1) if a0.data[a0.indptr[i] + np.flatnonzero(c0 == c)[0]] != 0]
            if common:
                k0 = a0.indptr[i] + np.flatnonzero(c0 == common[0])[0]
                k1 = a1.indptr[i] + np.flatnonzero(c1 == common[0])[0]
                a1.data[k1] = -a0.data[k0]
                cancelled = True
                break
        assert cancelled
    ref = None
    for M, cmap in zip(mats, cmaps):
        S = sp.csr_matrix((M.data, cmap[M.indices], M.indptr), shape=(n_rows + 10, n_cols))[lo : lo + n_rows]
        ref = S if ref is None else ref + S
    parts = [(M.data, M.indices, M.indptr[lo : lo + n_rows + 1], cmap) for M, cmap in zip(mats, cmaps)]
    data = np.full(sum(M.nnz for M in mats) + 7, np.nan)
    indices = np.full(data.size, -1, np.int32)
    indptr = np.zeros(n_rows + 3, np.int32)
    e = merge_rows(parts, n_rows, data, indices, indptr, 2, 7)
    assert e - 7 == ref.nnz
    np.testing.assert_array_equal(indptr[3:] - 7, ref.indptr[1:])
    np.testing.assert_array_equal(indices[7:e], ref.indices)
    # bit for bit on any machine: the same additions in the same order, each rounded correctly (IEEE 754)
    assert np.array_equal(data[7:e].view(np.int64), ref.data.view(np.int64))
    assert ((data[7:e] == 0).sum() == 1) == (n_parts == 1)
    with pytest.raises(ValueError, match="indptr"):
        merge_rows([(mats[0].data, mats[0].indices, mats[0].indptr[:5], cmaps[0])], n_rows, data, indices, indptr, 0, 0)


def test_normal_system_residual_is_reused_for_the_same_x():
    """NormalSystem.residual keeps its last result: the same x gives the same r (a fresh copy) without a
    product, another x a new residual."""
    rng = np.random.default_rng(3)
    n = 30
    A = sp.random(n, n, density=0.2, random_state=rng, format="csr")
    P = (A @ A.T + sp.eye(n)).tocsr()
    P.sort_indices()
    layout = ds.UnknownLayout.from_visibility(["c"], [np.full((5, 6), 2, np.uint8)], np.zeros((1, 3)))
    system = ds.NormalSystem(layout, P, rng.standard_normal(n), P.diagonal(), n)
    x = rng.standard_normal(n)
    r1, rel1 = system.residual(x)
    np.testing.assert_allclose(r1, P @ x - system.rhs, rtol=1e-13, atol=1e-13)
    calls = []
    system.matvec = lambda v: calls.append(1) or P @ v  # noqa: E731 (count the products)
    r1[:] = 0.0  # the caller's copy: the kept one is not touched
    r2, rel2 = system.residual(x.copy())
    assert not calls and rel2 == rel1
    np.testing.assert_allclose(r2, P @ x - system.rhs, rtol=1e-13, atol=1e-13)
    y = x + 1.0
    r3, _ = system.residual(y)
    assert calls == [1]
    np.testing.assert_allclose(r3, P @ y - system.rhs, rtol=1e-13, atol=1e-13)


def test_normal_block_consume_empties_the_list_and_gives_the_same_block():
    """consume=True: the rows are let go before the product (the caller's list is emptied), the block is
    bit-identical to the one formed with the rows kept."""
    import weakref

    for blocks, local in _camera_blocks_and_layouts():
        kept = ds.normal_block(list(blocks), local)
        given = [ds.EquationBlock(b.cols.copy(), b.cams.copy(), b.vals.copy(), b.rhs.copy(), b.cameras, b.kind)
                 for b in blocks]
        alive = [weakref.ref(b.vals) for b in given if b.n_rows]
        seen = {}

        def spy(*a, **k):  # the rows' arrays are gone by the time the product runs
            seen["alive"] = sum(r() is not None for r in alive)
            return gram(*a, **k)

        gram = nk.gram_consume
        nk.gram_consume = spy
        try:
            consumed = ds.normal_block(given, local, consume=True)
        finally:
            nk.gram_consume = gram
        assert given == [] and seen["alive"] == 0
        assert _same_csr(consumed.pixel, kept.pixel) and np.array_equal(consumed.rhs_pixel, kept.rhs_pixel)
        assert consumed.n_rows == kept.n_rows


def test_upper_normal_blocks_sum_to_the_same_system():
    """Blocks kept as upper triangles: the summed system is the one of the whole blocks, bit for bit (the
    same additions, mirrored), and each block is the upper triangle of its whole block (against scipy's
    product: to the rounding of the products' sums)."""
    cams, vis, groups, layout = three_camera_blocks()
    whole, upper = [], []
    for blocks, local in _camera_blocks_and_layouts():
        full = ds.normal_block(list(blocks), local)
        half = ds.normal_block(list(blocks), local, upper=True)
        assert half.upper and not full.upper
        assert _same_csr(half.pixel, sp.triu(full.pixel, format="csr"))
        assert half.pixel.nnz < 0.7 * full.pixel.nnz
        whole.append(full)
        upper.append(half)
    blocks, local = next(_camera_blocks_and_layouts())
    pixel, _, A, b = _scipy_normal_block(blocks, local)
    scipy_half = sp.triu(pixel, format="csr")
    scipy_half.sort_indices()
    slack, _ = _rounding_slack(A, b)
    assert _same_csr_to_rounding(scipy_half, upper[0].pixel, slack)
    want = ds.normal_system(whole, layout)
    got = ds.normal_system(upper, layout)
    assert _same_csr(got.pixel, want.pixel)
    assert np.array_equal(got.rhs, want.rhs) and np.array_equal(got.diagonal, want.diagonal)
    mixed = ds.normal_system([upper[0], *whole[1:]], layout)  # a whole block among upper ones
    assert _same_csr(mixed.pixel, want.pixel)


def test_mirror_completes_an_upper_triangle_in_place():
    rng = np.random.default_rng(7)
    M = sp.random(40, 40, density=0.15, random_state=rng, format="csr")
    M = (M + M.T + sp.eye(40) * 3).tocsr()
    M.sort_indices()
    U = sp.triu(M, format="csr")
    U.sort_indices()
    for threads in (1, 2, 3):  # each thread fills the lower parts of its own rows
        indices = np.zeros(M.nnz + 5, np.int32)
        data = np.zeros(M.nnz + 5)
        indices[: U.nnz], data[: U.nnz] = U.indices, U.data
        indptr, total = nk.mirror(U.indptr, indices, data, 40, threads=threads)
        assert total == M.nnz
        got = sp.csr_matrix((data[:total], indices[:total], indptr), shape=(40, 40))
        assert _same_csr(got, M)
    with pytest.raises(ValueError, match="room"):
        nk.mirror(U.indptr, U.indices.copy(), U.data.copy(), 40)


def test_tile_rows_are_the_first_columns_of_each_cameras_tile_rows():
    """Two cameras; tile rows of 2 pixel rows: camera a (5 x 3) has rows {0,1}, {2,3}, {4}, camera b
    (4 x 2) has {0,1} (empty) and {2,3}: the columns where each non-empty tile row starts."""
    va = np.ones((5, 3), int)
    va[2:4, :] = 0  # its second tile row is empty
    vb = np.zeros((4, 2), int)
    vb[3, 1] = 1
    layout = ds.UnknownLayout.from_visibility(["a", "b"], [va, vb], np.zeros((2, 3)), tile=2)
    # a: 6 unknowns in rows 0-1, 3 in row 4 (columns 6..8); b: its one unknown is column 9
    np.testing.assert_array_equal(layout.tile_rows(), [0, 6, 9])
    assert layout.tile == 2
    with pytest.raises(ValueError, match="sweep_threads"):
        ds.solve_normal(ds.normal_system([], layout), sweep_threads=0)
