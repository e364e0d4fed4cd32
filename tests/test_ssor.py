"""Triangular solves of the SSOR preconditioner (workers/depth/_ssor.py) and the SSOR-CG of the depth solve."""

import numpy as np
import pytest
import scipy.sparse as sp

from depfusion.workers.depth._ssor import SSORTriangles
from depfusion.workers.depth.solver import _pcg_sgs, _SweepPace


def _spd(n=300, seed=0, empty=()):
    """A random sparse SPD matrix (a 2-D grid Laplacian plus random couplings), rows ``empty`` cleared."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    lap1 = sp.diags([-np.ones(side - 1), 2 * np.ones(side), -np.ones(side - 1)], [-1, 0, 1])
    L = (sp.kron(sp.eye(side), lap1) + sp.kron(lap1, sp.eye(side))).tocsr()[:n, :n]
    R = sp.random(n, n, density=3 / n, random_state=rng)
    M = (L + 0.1 * (R @ R.T) + 0.01 * sp.eye(n)).tocsr()
    if len(empty):
        keep = np.ones(n)
        keep[list(empty)] = 0
        K = sp.diags(keep)
        M = (K @ M @ K).tocsr()
        M.eliminate_zeros()
    return M


def test_triangular_solves_match_numpy():
    M = _spd(257, seed=1)
    T = SSORTriangles(M)
    A = M.toarray()
    v = np.random.default_rng(2).standard_normal(M.shape[0])
    np.testing.assert_allclose(T.lower_solve(v), np.linalg.solve(np.tril(A), v), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(T.upper_solve(v), np.linalg.solve(np.triu(A), v), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(T.lower_product(v), np.tril(A) @ v, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(T.diagonal_product(v), np.diag(A) * v, rtol=1e-12, atol=1e-12)
    T.close()


def test_empty_rows_give_zero_and_duplicates_are_summed():
    M = _spd(100, seed=3, empty=(5, 50))
    a = M.indptr[8]  # two more entries (7, 7) at the end of row 7, so row 7 holds its diagonal three times
    data = np.insert(M.data, a, [1.0, 1.0])
    indices = np.insert(M.indices, a, [7, 7])
    indptr = M.indptr + np.where(np.arange(M.shape[0] + 1) >= 8, 2, 0)
    dup = sp.csr_matrix((data, indices, indptr), shape=M.shape)
    assert not dup.has_canonical_format and dup.nnz == M.nnz + 2
    # row 7 had its diagonal split into three summed entries: same solves as M + 2 e7 e7^T
    ref = (M + sp.csr_matrix(([2.0], ([7], [7])), shape=M.shape)).tocsr()
    T, Tr = SSORTriangles(dup), SSORTriangles(ref)
    v = np.ones(100)
    out = T.lower_solve(v)
    assert out[5] == 0.0 and out[50] == 0.0
    np.testing.assert_allclose(out, Tr.lower_solve(v), rtol=1e-14)
    np.testing.assert_allclose(T.upper_solve(v), Tr.upper_solve(v), rtol=1e-14)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="square"):
        SSORTriangles(sp.csr_matrix(np.ones((2, 3))))
    with pytest.raises(ValueError, match="row 1 has entries but no diagonal"):
        SSORTriangles(sp.csr_matrix(np.array([[1.0, 2.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 1.0]])))


def test_the_matrix_is_not_copied():
    M = _spd(400, seed=8)
    M.sum_duplicates()
    T = SSORTriangles(M)
    assert T._arrays[2] is M.data and T.nbytes == M.indptr.itemsize * 400  # the diagonal offsets


def test_ssor_cg_solves_to_the_tolerance_and_is_repeatable():
    M = _spd(900, seed=4, empty=(10,))
    x_true = np.random.default_rng(5).standard_normal(900)
    x_true[10] = 0.0
    r = M @ x_true
    target = 1e-10 * np.linalg.norm(r)
    dx, it = _pcg_sgs(M, r, target, 2000)
    assert 0 < it < 2000
    assert np.linalg.norm(r - M @ dx) <= target
    assert dx[10] == 0.0
    np.testing.assert_allclose(dx, x_true, rtol=0, atol=1e-7)
    dx2, it2 = _pcg_sgs(M, r, target, 2000)
    assert it2 == it and np.array_equal(dx, dx2)


def _jacobi_cg(M, r, target, maxiter):
    """Diagonal-preconditioned CG from 0 until ``||r - M dx|| <= target``: the iteration count."""
    dinv = 1.0 / M.diagonal()
    r = r.copy()
    z = dinv * r
    p = z.copy()
    rz = r @ z
    it = 0
    while it < maxiter and np.linalg.norm(r) > target:
        q = M @ p
        alpha = rz / (p @ q)
        r -= alpha * q
        it += 1
        z = dinv * r
        rz, rz_old = r @ z, rz
        p = z + (rz / rz_old) * p
    return it


def test_ssor_cg_needs_fewer_iterations_than_jacobi_cg():
    M = _spd(1600, seed=6)
    r = M @ np.random.default_rng(7).standard_normal(1600)
    target = 1e-8 * np.linalg.norm(r)
    _, it_sgs = _pcg_sgs(M, r, target, 5000)
    it_jac = _jacobi_cg(M, r, target, 5000)
    assert it_sgs < 0.7 * it_jac


def test_fused_cg_step_is_eisenstats_product_and_update():
    """cg_direction / cg_update against the dense pieces: p = z + beta p, q = B p with
    B = (D + L)^-1 M (D + U)^-1 written as t + (D + L)^-1 (p - D t)."""
    M = _spd(150, seed=16, empty=(7,))
    M.sum_duplicates()
    T = SSORTriangles(M)
    A = M.toarray()
    DL, DU, D = np.tril(A), np.triu(A), np.diag(np.diag(A))
    DL[7, 7] = DU[7, 7] = 1.0  # (the empty row, solved as 0)
    rng = np.random.default_rng(17)
    z, p0, y0, rb0 = (rng.standard_normal(150) for _ in range(4))
    z[7] = p0[7] = 0.0  # an empty row: its direction stays 0
    beta = 0.7
    p, t, u, q = p0.copy(), np.empty(150), np.empty(150), np.empty(150)
    pq = T.cg_direction(z, beta, p, t, u, q)
    p_ref = z + beta * p0
    t_ref = np.linalg.solve(DU, p_ref)
    q_ref = np.linalg.solve(DL, M.toarray()) @ t_ref
    np.testing.assert_allclose(p, p_ref, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(t, t_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(q, q_ref, rtol=1e-9, atol=1e-11)
    assert pq == pytest.approx(p_ref @ q_ref, rel=1e-10)
    y, rb, z2 = y0.copy(), rb0.copy(), np.empty(150)
    rz = T.cg_update(0.3, p, q, y, rb, z2)
    np.testing.assert_allclose(y, y0 + 0.3 * p_ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(rb, rb0 - 0.3 * q, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(z2, D @ rb, rtol=1e-12, atol=1e-12)
    assert rz == pytest.approx(rb @ D @ rb, rel=1e-12)
    T.close()


def test_single_precision_sweeps_still_reach_the_double_precision_tolerance():
    M = _spd(1600, seed=14)
    M.sum_duplicates()
    r = M @ np.random.default_rng(15).standard_normal(1600)
    target = 1e-9 * np.linalg.norm(r)
    dx, it = _pcg_sgs(M, r, target, 5000, sweep_dtype=np.float32)
    assert np.linalg.norm(r - M @ dx) <= target  # checked against the double-precision M
    T = SSORTriangles(M, sweep_dtype=np.float32)
    assert T.nbytes >= 4 * M.nnz and T._arrays[2].dtype == np.float32
    with pytest.raises(ValueError, match="sweep_dtype"):
        SSORTriangles(M, sweep_dtype=np.int32)


def _striped(n=900, seed=20):
    """A grid matrix (30 x 30, its rows as 10 stripes of 3 grid rows) with random far couplings."""
    M = _spd(n, seed=seed, empty=(17, 400))
    M.sum_duplicates()
    return M, np.arange(0, n, 90)


def test_segment_needs_are_the_nearest_rows_of_the_other_threads():
    """Against a brute force: per segment and thread, the last row of that thread below the
    segment's rows that they read, and the first one above."""
    from depfusion.workers.depth._wavefront import _segment_needs, _segments

    M, stripes = _striped()
    n = M.shape[0]
    for threads in (2, 3):
        seg, owner = _segments(stripes, n, threads)
        T = SSORTriangles(M, stripes=stripes, threads=threads)
        lower, upper = _segment_needs(M.indptr, M.indices, T._diag, seg, owner, threads)
        row_owner = np.repeat(owner, np.diff(seg))
        for s in range(owner.size):
            rows = range(seg[s], seg[s + 1])
            for w in range(threads):
                if w == owner[s]:
                    continue
                below = [j for i in rows for j in M.indices[M.indptr[i]:M.indptr[i + 1]]
                         if row_owner[j] == w and j < i]
                above = [j for i in rows for j in M.indices[M.indptr[i]:M.indptr[i + 1]]
                         if row_owner[j] == w and j > i]
                assert lower[s, w] == (max(below) if below else -1), (s, w)
                assert upper[s, w] == (min(above) if above else n), (s, w)
        T.close()


def test_wavefront_sweeps_are_the_global_sweeps_on_any_number_of_threads():
    """Stripes shared by 1, 2 or 3 threads give the plain one-block SSOR bit for bit (p . q summed per segment)."""
    M, stripes = _striped()
    n = M.shape[0]
    plain = SSORTriangles(M, sweep_dtype=np.float32)
    rng = np.random.default_rng(21)
    z, p0, v = (rng.standard_normal(n) for _ in range(3))
    z[[17, 400]] = p0[[17, 400]] = 0.0

    def run(T):
        p, t, u, q = p0.copy(), np.empty(n), np.empty(n), np.empty(n)
        pq = T.cg_direction(z, 0.4, p, t, u, q)
        return p, t, u, q, pq, T.lower_solve(v), T.upper_solve(v)

    ref = run(plain)
    for threads in (1, 2, 3):
        T = SSORTriangles(M, stripes=stripes, threads=threads, sweep_dtype=np.float32)
        assert T.threads == threads == T.active_threads
        got = run(T)
        for a, b in zip(ref[:4] + ref[5:], got[:4] + got[5:]):
            assert np.array_equal(a, b)
        assert got[4] == pytest.approx(ref[4], rel=1e-12)
        if threads > 1:
            T.active_threads = 1  # the same segments in order on one thread
            again = run(T)
            assert all(np.array_equal(a, b) for a, b in zip(got[:4] + got[5:], again[:4] + again[5:]))
            assert again[4] == got[4]
        T.close()


def test_wavefront_cg_reaches_the_tolerance_and_threads_do_not_change_it():
    M, stripes = _striped(seed=22)
    x_true = np.random.default_rng(23).standard_normal(900)
    x_true[[17, 400]] = 0.0
    r = M @ x_true
    target = 1e-10 * np.linalg.norm(r)
    runs = [_pcg_sgs(M, r, target, 2000, stripes=stripes, threads=t, stats={}) for t in (1, 2)]
    (dx1, it1), (dx2, it2) = runs
    assert np.linalg.norm(r - M @ dx1) <= target
    np.testing.assert_allclose(dx1, x_true, atol=1e-7)
    assert it1 == it2 and np.array_equal(dx1, dx2)


def test_wavefront_arguments_are_checked():
    M, stripes = _striped()
    with pytest.raises(ValueError, match="give stripes"):
        SSORTriangles(M, threads=2)
    with pytest.raises(ValueError, match="threads must be an integer"):
        SSORTriangles(M, stripes=stripes, threads=0)
    with pytest.raises(ValueError, match="stripes must increase"):
        SSORTriangles(M, stripes=[0, 90, 90])
    with pytest.raises(ValueError, match="stripes must increase"):
        SSORTriangles(M, stripes=[0, 901])
    with pytest.raises(ValueError, match="stripes must be a 1-D array"):
        SSORTriangles(M, stripes=[[0, 90]])
    T = SSORTriangles(M, stripes=stripes, threads=2)
    assert len(T._pool._threads) == 2  # started with the object, before any sweep needs them
    with pytest.raises(ValueError, match="active_threads must be 1 or 2"):
        T.active_threads = 3
    T.close()


def test_sweep_pace_keeps_the_faster_thread_count():
    """Every 16th iteration probes the other count; it is kept when it beat the recent median by 20%."""
    pace = _SweepPace(2)
    counts = []
    for it in range(48):
        c = pace.choose(it)
        counts.append(c)
        pace.record(c, 0.05 if c == 1 else 0.10)  # one thread twice as fast (a busy core)
    assert counts[:15] == [2] * 15 and counts[15] == 1  # the first probe
    assert set(counts[16:]) == {1, 2} and counts[16:31] == [1] * 15  # switched, then probes 2 again
    assert pace.current == 1 and pace.iterations == {1: 31, 2: 17}  # probes of 2 at iterations 31 and 47
    steady = _SweepPace(2)
    for it in range(48):
        c = steady.choose(it)
        steady.record(c, 0.05 if c == 2 else 0.08)
    assert steady.current == 2 and steady.iterations == {1: 3, 2: 45}
    noisy = _SweepPace(2)  # a probe only 15% faster (the host's noise) does not switch
    for it in range(48):
        c = noisy.choose(it)
        noisy.record(c, 0.085 if c == 1 else 0.10)
    assert noisy.current == 2 and noisy.iterations == {1: 3, 2: 45}
    single = _SweepPace(1)
    assert all(single.choose(it) == 1 for it in range(40))
