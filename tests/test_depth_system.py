"""Depth system of thesis 3.5 (workers/depth/): surface model, projective rows, assembly, normal blocks, solver."""

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba.core.errors import NumbaWarning

from depfusion.workers import depth as ds
from depfusion.workers.depth import reduction
from depfusion.workers.depth.solver import _pcg_sgs
from depfusion.workers.geometry import back_project, project, projection_matrix
from depfusion.workers.repair import pixel_index

from tests.depth_scenes import look_at, make_cam, three_camera_blocks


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
