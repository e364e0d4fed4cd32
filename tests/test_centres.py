"""Kernels of the centre update (workers/centres.py, 3.5.5) and the surface rows cut at d = 1."""

import numpy as np
import pytest

from depfusion.workers import centres as ck
from depfusion.workers.depth import surface_equations
from depfusion.workers.geometry import project, projection_matrix, triangulate


def _camera(C, yaw=0.0):
    K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    return K, R, np.asarray(C, float)


def _points(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.8, 0.8, n), rng.uniform(5, 7, n)])


def test_resection_recovers_a_known_centre_from_exact_points():
    K, R, C = _camera([0.3, -0.2, 0.1], yaw=0.05)
    X = _points(200)
    x, _ = project(K, R, C, X)
    est, info = ck.resect_centre(K, R, x, X, C0=C + [0.05, -0.03, 0.02])
    assert np.allclose(est, C, atol=1e-9)
    assert info["points"] == 200 and info["median_angle"] < 1e-10


def test_resection_trims_outliers():
    K, R, C = _camera([0.0, 0.0, 0.0])
    X = _points(300, seed=1)
    x, _ = project(K, R, C, X)
    rng = np.random.default_rng(2)
    x = x + rng.normal(scale=0.05, size=x.shape)
    bad = np.arange(0, 300, 10)  # 10% gross outliers, 20 px off
    x[bad] += 20.0
    est, info = ck.resect_centre(K, R, x, X, C0=C)
    assert np.linalg.norm(est - C) < 2e-3  # 0.03% of the depth
    assert info["points"] < 300 - 25
    with pytest.raises(ValueError, match="X must have shape"):
        ck.resect_centre(K, R, x, X[:10])


def test_centre_from_lines_of_a_supporting_partner_and_own_depths():
    """The line rows of depfusion.workers.centres.resection_step: own surface offsets o_k
    through the partner's rays give back the true centre."""
    Ki, Ri, Ci = _camera([0.0, 0.0, 0.0])
    Kj, Rj, Cj = _camera([1.0, 0.1, 0.0], yaw=0.17)
    X = _points(100, seed=3)
    xj, _ = project(Kj, Rj, Cj, X)
    o = X - Ci  # lambda_i R_i^T K_i^-1 x_i
    est, _ = ck.centre_from_lines(Cj - o, ck.rays(Kj, Rj, xj), C0=Ci + 0.05)
    assert np.allclose(est, Ci, atol=1e-9)


def test_surface_points_back_project_a_plane_exactly():
    K, R, C = _camera([0.2, 0.1, -0.3])
    H, W = 120, 160
    depth = np.full((H, W), 6.0)
    valid = np.ones((H, W), bool)
    valid[:, 100:] = False
    px = np.array([[10.25, 20.5], [50.0, 60.0], [120.0, 30.0], [-3.0, 5.0]])
    X = ck.surface_points(K, R, C, depth, valid, px)
    x, z = project(K, R, C, X[:2])
    assert np.allclose(x, px[:2]) and np.allclose(z, 6.0)
    assert np.all(np.isnan(X[2:]))  # invalid pixel, outside the image


def test_closest_points_on_rays_meet_at_the_point():
    X = np.array([[0.1, 0.2, 5.0], [-0.4, 0.3, 6.0]])
    C0, C1 = np.zeros(3), np.array([1.0, 0.0, 0.0])
    a = (X - C0) / np.linalg.norm(X - C0, axis=1, keepdims=True)
    b = (X - C1) / np.linalg.norm(X - C1, axis=1, keepdims=True)
    assert np.allclose(ck.closest_points_on_rays(C0, a, C1, b), X)
    assert np.all(np.isnan(ck.closest_points_on_rays(C0, a, C0 + [0, 0, 1e-3], a)))  # parallel


def test_retriangulate_moves_only_unrepaired_points():
    Ki, Ri, Ci = _camera([0.0, 0.0, 0.0])
    Kj, Rj, Cj = _camera([1.0, 0.0, 0.0], yaw=0.17)
    X_true = _points(50, seed=4)
    xi, _ = project(Ki, Ri, Ci, X_true)
    xj, _ = project(Kj, Rj, Cj, X_true)
    Ci_wrong = Ci + [0.02, -0.01, 0.0]
    Pb_i, Pj = projection_matrix(Ki, Ri, Ci_wrong), projection_matrix(Kj, Rj, Cj)
    X = triangulate(Pb_i, Pj, xi, xj)  # triangulated with the wrong centre
    X[:5] += 0.1  # "repaired" rows: not at their triangulation
    X = np.vstack([X, [[0.0, 0.0, 5.0]]])  # a split row without a measurement
    new, changed = ck.retriangulate(X, Pb_i, Pj, projection_matrix(Ki, Ri, Ci), Pj, xi, xj)
    assert not changed[:5].any() and changed[5:50].all() and not changed[50]
    assert np.allclose(new[5:50], X_true[5:], atol=1e-8)
    assert np.array_equal(new[:5], X[:5]) and np.array_equal(new[50], X[50])


def test_surface_rows_do_not_cross_a_discontinuity():
    """A d = 1 column has v = 0 (3.4.3): no surface row ties the two sides."""
    H, W = 6, 10
    vis = np.full((H, W), 2, np.uint8)
    vis[:, 4] = 0  # the discontinuity line
    block, order = surface_equations(vis, np.ones((H, W)), surface_order=2)
    cols = block.cols[block.vals != 0]
    assert not np.any(cols % W == 4)  # no entry on the line
    rows = [set(c % W for c, v in zip(r, w) if v != 0) for r, w in zip(block.cols, block.vals)]
    assert not any(min(r) < 4 < max(r) for r in rows)  # and none spans it
    assert order[0, 2] == 0 and order[0, 1] == 1 and order[0, 0] == 2  # fallback towards the line


def test_retriangulate_compiled_matches_the_dlt_and_selects_unrepaired_rows():
    K, Ri, Ci = _camera([0.0, 0.0, 0.0])
    _, Rj, Cj = _camera([1.0, 0.1, 0.0], yaw=0.17)
    X = _points(400, seed=5)
    xi, xj = project(K, Ri, Ci, X)[0], project(K, Rj, Cj, X)[0]
    xi = xi + np.random.default_rng(6).normal(scale=0.2, size=xi.shape)  # not exact: the DLT is a compromise
    Pbi, Pbj = projection_matrix(K, Ri, Ci), projection_matrix(K, Rj, Cj)
    Pai, Paj = projection_matrix(K, Ri, Ci + [1e-3, 0, 0]), projection_matrix(K, Rj, Cj + [0, 2e-3, 0])
    old = np.vstack([triangulate(Pbi, Pbj, xi, xj), np.ones((7, 3))])  # 7 extra rows (split points): kept
    old[::4] += 0.01  # repaired rows: kept
    new, changed = ck.retriangulate(old, Pbi, Pbj, Pai, Paj, xi, xj)
    want = np.zeros(len(old), bool)
    want[:400] = True
    want[:400:4] = False
    assert np.array_equal(changed, want)
    ref = triangulate(Pai, Paj, xi, xj)
    assert np.allclose(new[:400][want[:400]], ref[want[:400]], rtol=1e-13, atol=1e-13)
    assert np.array_equal(new[~want], old[~want])
    with pytest.raises(ValueError, match="P_after_j"):
        ck.retriangulate(old, Pbi, Pbj, Pai, Paj[:2], xi, xj)


def test_rays_and_surface_points_write_into_out():
    K, R, C = _camera([0.2, 0.1, -0.3], yaw=0.1)
    px = np.array([[10.25, 20.5], [50.0, 60.0], [3.0, 4.0]])
    depth = np.full((120, 160), 6.0, np.float32)
    valid = np.ones((120, 160), bool)
    out = np.empty((5, 3))
    d = ck.rays(K, R, px, out=out[1:4])
    assert d.base is out and np.allclose(np.linalg.norm(out[1:4], axis=1), 1.0)
    X = ck.surface_points(K, R, C, depth, valid, px, out=out[2:5])
    assert np.array_equal(out[2:5], ck.surface_points(K, R, C, depth.astype(np.float64), valid, px))
    assert np.allclose(project(K, R, C, X)[0], px)
    with pytest.raises(ValueError, match="out must be"):
        ck.rays(K, R, px, out=np.empty((3, 3), np.float32))
    with pytest.raises(ValueError, match="out must be"):
        ck.surface_points(K, R, C, depth, valid, px, out=np.empty((2, 3)))


def test_centre_from_lines_equals_the_weighted_normal_equations():
    """The compiled sums against the 3 x 3 system written out with numpy (one reweighted pass, no trimming)."""
    rng = np.random.default_rng(7)
    C_true = np.array([0.3, -0.2, 0.1])
    Z = rng.uniform(-1, 1, (3000, 3)) + [0, 0, 6]
    u = (Z - C_true) + rng.normal(scale=1e-3, size=Z.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    Z[5] = np.nan  # ignored
    C0 = C_true + 0.01
    est, info = ck.centre_from_lines(Z, u, C0=C0, iterations=1, trim=1e9)
    ok = np.all(np.isfinite(Z), axis=1)
    Zo, uo = Z[ok], u[ok]
    w = 1.0 / np.sum((Zo - C0) ** 2, axis=1)
    A = w.sum() * np.eye(3) - (uo * w[:, None]).T @ uo
    b = w @ Zo - ((uo * w[:, None]) * np.sum(uo * Zo, axis=1)[:, None]).sum(axis=0)
    assert np.allclose(est, np.linalg.solve(A, b), rtol=0, atol=1e-12)
    assert info["points"] == 2999 and np.linalg.norm(est - C_true) < 1e-3


def test_centre_from_lines_on_views_of_a_reused_buffer():
    """The depth task's resection writes each camera's lines into the first rows of one (2, N, 3) buffer
    per thread (centres.resection_step): fits on those views equal fits on fresh arrays, bit for bit,
    whatever a previous, longer camera left in the rows beyond."""
    rng = np.random.default_rng(7)
    C = np.array([0.3, -0.2, -5.0])
    Z = rng.normal(size=(400, 3)) + [0.0, 0.0, 2.0]
    U = Z - C
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    U[::7] += rng.normal(scale=0.05, size=U[::7].shape)  # outliers for the trimming
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    buf = np.empty((2, 1000, 3))
    buf[:] = rng.normal(size=buf.shape)  # stale rows of an earlier camera
    zv, uv = buf[0, :400], buf[1, :400]
    zv[:], uv[:] = Z, U
    assert zv.flags.c_contiguous and uv.flags.c_contiguous
    got, info_v = ck.centre_from_lines(zv, uv, C0=C + 0.01)
    ref, info = ck.centre_from_lines(Z.copy(), U.copy(), C0=C + 0.01)
    assert np.array_equal(got, ref) and info_v == info
    assert np.linalg.norm(ref - C) < 1e-3
    surface = ck.surface_points(np.eye(3), np.eye(3), np.zeros(3), np.full((4, 4), 2.0), np.ones((4, 4), bool),
                                np.array([[1.5, 1.5], [0.2, 2.7]]), out=buf[0, :2])
    assert surface.base is not None and np.allclose(buf[0, :2], [[3.0, 3.0, 2.0], [0.4, 5.4, 2.0]])


def test_compiled_selection_reproduces_the_numpy_expressions():
    """centre_from_lines' finite-row test, selection and median: the numbers of the numpy
    expressions they replaced (np.isfinite(...).all(axis=1), angle[use], np.median, ok & (angle <= t))."""
    rng = np.random.default_rng(3)
    Z, u = rng.normal(size=(1001, 3)), rng.normal(size=(1001, 3))
    Z[rng.random(1001) < 0.05, 1] = np.nan
    u[rng.random(1001) < 0.05, 2] = np.inf
    ok = np.empty(1001, bool)
    n = ck._finite_rows(Z, u, ok)
    want = np.isfinite(Z).all(axis=1) & np.isfinite(u).all(axis=1)
    np.testing.assert_array_equal(ok, want)
    assert n == want.sum()
    angle = rng.random(1001)
    out = np.empty(1001)
    k = ck._gather(angle, ok, out)
    np.testing.assert_array_equal(out[:k], angle[ok])
    for m in (1, 2, 7, 10, k):  # odd and even counts
        a = rng.random(m)
        assert ck._median_in_place(a.copy()) == np.median(a)
    use = np.empty(1001, bool)
    assert ck._cut(angle, ok, 0.5, use) == np.count_nonzero(ok & (angle <= 0.5))
    np.testing.assert_array_equal(use, ok & (angle <= 0.5))


def test_keep_gauge_undoes_a_common_translation_and_scale():
    rng = np.random.default_rng(3)
    reference = rng.normal(size=(6, 3)) * 4
    moved = 1.3 * reference + np.array([0.5, -2.0, 1.0])
    out, scale = ck.keep_gauge(moved, reference)
    assert np.allclose(out, reference, atol=1e-12) and scale == pytest.approx(1 / 1.3)
    # other motions are kept: the input's mean stays, the relative configuration changes as estimated
    noisy = reference + rng.normal(size=(6, 3)) * 0.01
    out, _ = ck.keep_gauge(noisy, reference)
    assert np.allclose(out.mean(axis=0), reference.mean(axis=0), atol=1e-12)
    assert not np.allclose(out, reference, atol=1e-4)
    assert np.linalg.norm(out - reference) <= np.linalg.norm(noisy - reference)  # the best s, t: never worse
    one, s1 = ck.keep_gauge(reference[:1] + 1.0, reference[:1])
    assert np.array_equal(one, reference[:1]) and s1 == 1.0
    with pytest.raises(ValueError, match="one shape"):
        ck.keep_gauge(reference, reference[:3])
