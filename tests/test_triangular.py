"""Block triangular solves (workers/triangular.py) and the block-SSOR CG of the depth solve."""

import numpy as np
import pytest
import scipy.sparse as sp

from workers import depth_system as ds
from workers.triangular import BlockTriangles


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


@pytest.mark.parametrize("blocks", [1, 2, 3])
def test_triangular_solves_match_scipy(blocks):
    M = _spd(257, seed=1)
    T = BlockTriangles(M, blocks=blocks)
    assert len(T.bounds) == blocks and T.bounds[0][0] == 0 and T.bounds[-1][1] == M.shape[0]
    # the block-diagonal part, built independently
    Bd = sp.block_diag([M[r0:r1, r0:r1] for r0, r1 in T.bounds], format="csr").toarray()
    v = np.random.default_rng(2).standard_normal(M.shape[0])
    np.testing.assert_allclose(T.lower_solve(v), np.linalg.solve(np.tril(Bd), v), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(T.upper_solve(v), np.linalg.solve(np.triu(Bd), v), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(T.lower_product(v), np.tril(Bd) @ v, rtol=1e-12, atol=1e-12)
    # what the blocks leave out is exactly the coupling between blocks
    np.testing.assert_allclose(T.coupling_product(v), (M.toarray() - Bd) @ v, rtol=1e-12, atol=1e-12)
    assert T.coupled == (blocks > 1)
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
    T, Tr = BlockTriangles(dup, blocks=2), BlockTriangles(ref, blocks=2)
    v = np.ones(100)
    out = T.lower_solve(v)
    assert out[5] == 0.0 and out[50] == 0.0
    np.testing.assert_allclose(out, Tr.lower_solve(v), rtol=1e-14)
    np.testing.assert_allclose(T.upper_solve(v), Tr.upper_solve(v), rtol=1e-14)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="blocks"):
        BlockTriangles(_spd(20), blocks=0)
    with pytest.raises(ValueError, match="square"):
        BlockTriangles(sp.csr_matrix(np.ones((2, 3))))
    with pytest.raises(ValueError, match="row 1 has entries but no diagonal"):
        BlockTriangles(sp.csr_matrix(np.array([[1.0, 2.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 1.0]])))


def test_the_matrix_is_not_copied():
    M = _spd(400, seed=8)
    M.sum_duplicates()
    T = BlockTriangles(M, blocks=2)
    assert T._arrays[2] is M.data and T.nbytes == 3 * M.indptr.itemsize * 400 + 2 * 400  # offsets, skip flags, row kinds


@pytest.mark.parametrize("blocks", [1, 2, 4])
def test_block_ssor_cg_solves_to_the_tolerance_and_is_repeatable(blocks):
    M = _spd(900, seed=4, empty=(10,))
    x_true = np.random.default_rng(5).standard_normal(900)
    x_true[10] = 0.0
    r = M @ x_true
    target = 1e-10 * np.linalg.norm(r)
    dx, it = ds._pcg_sgs(M, r, target, 2000, blocks=blocks)
    assert 0 < it < 2000
    assert np.linalg.norm(r - M @ dx) <= target
    assert dx[10] == 0.0
    np.testing.assert_allclose(dx, x_true, rtol=0, atol=1e-7)
    dx2, it2 = ds._pcg_sgs(M, r, target, 2000, blocks=blocks)  # threads do not change the sums
    assert it2 == it and np.array_equal(dx, dx2)


def test_one_block_is_global_ssor_fewer_iterations_than_jacobi():
    M = _spd(1600, seed=6)
    r = M @ np.random.default_rng(7).standard_normal(1600)
    target = 1e-8 * np.linalg.norm(r)
    _, it_sgs = ds._pcg_sgs(M, r, target, 5000, blocks=1)
    d = M.diagonal()
    _, it_jac = ds._pcg_jacobi(M.__matmul__, 1.0 / d, r, target, 5000)
    assert it_sgs < 0.7 * it_jac


def _ordered_reference(M, label, exact, shift):
    """Dense ``D + L``, ``D + U``, ``D`` and ``O`` of the block ordering, built directly."""
    n = M.shape[0]
    A = M.toarray()
    exact = np.asarray(exact)
    is_e = np.zeros(n, bool)
    is_e[exact] = True
    block = label.copy()
    block[is_e] = label.max() + 1  # the exact block comes last
    rank = np.where(is_e, n, 0) + np.arange(n)  # order: others, then exact
    same = block[:, None] == block[None, :]
    between_threads = ~same & ~is_e[:, None] & ~is_e[None, :]
    O = np.where(between_threads, A, 0.0)
    D = np.where(same & (is_e[:, None] | np.eye(n, dtype=bool)), A, 0.0)
    D[exact, exact] += shift * A[exact, exact]
    lower = np.where(~between_threads & ~same & (rank[:, None] > rank[None, :]), A, 0.0)
    lower += np.where(same & ~is_e[:, None] & (rank[:, None] > rank[None, :]), A, 0.0)
    return D + lower, D + lower.T, D, O


@pytest.mark.parametrize("blocks", [1, 2])
def test_exact_block_is_ordered_last_and_factorised(blocks):
    M = _spd(150, seed=9)
    exact = np.array([3, 4, 5, 40, 41, 77, 120, 149])
    T = BlockTriangles(M, blocks=blocks, exact=exact, exact_shift=1e-3)
    label = np.zeros(150, int)
    for k, (r0, r1) in enumerate(T.bounds):
        label[r0:r1] = k
    DL, DU, D, O = _ordered_reference(M, label, exact, 1e-3)
    v = np.random.default_rng(10).standard_normal(150)
    np.testing.assert_allclose(T.lower_solve(v), np.linalg.solve(DL, v), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(T.upper_solve(v), np.linalg.solve(DU, v), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(T.lower_product(v), DL @ v, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(T.coupling_product(v), O @ v, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(T.diagonal_product(v), D @ v, rtol=1e-12, atol=1e-12)
    # the splitting M = (D + L) + (D + U) - (2 D - diag-block(M)) + O
    np.testing.assert_allclose(T.diagonal_product(v, splitting=True), (DL + DU - M.toarray() + O) @ v,
                               rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("blocks,exact", [(1, []), (2, []), (2, [3, 4, 5, 40, 41, 77, 120, 149])])
def test_fused_cg_step_is_eisenstats_product_and_update(blocks, exact):
    """cg_direction / cg_update against the dense pieces: p = z + beta p, q = B p with
    B = (D + L)^-1 M (D + U)^-1 written as t + (D + L)^-1 (p - (2 D - diag-block(M)) t + O t)."""
    M = _spd(150, seed=16, empty=(7,))
    M.sum_duplicates()
    T = BlockTriangles(M, blocks=blocks, exact=exact, exact_shift=1e-3)
    label = np.zeros(150, int)
    for k, (r0, r1) in enumerate(T.bounds):
        label[r0:r1] = k
    DL, DU, D, O = _ordered_reference(M, label, np.asarray(exact, int), 1e-3)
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


def test_exact_block_cuts_iterations_on_data_less_unknowns():
    """A grid where a strip of unknowns has only a smoothness operator, the rest strong data
    (like interpolated pixels between data): solving the strip as one block converges faster."""
    side = 40
    lap1 = sp.diags([-np.ones(side - 1), 2 * np.ones(side), -np.ones(side - 1)], [-1, 0, 1])
    lap = (sp.kron(sp.eye(side), lap1) + sp.kron(lap1, sp.eye(side))).tocsr()
    biharmonic = (lap @ lap).tocsr()
    x, y = np.meshgrid(np.arange(side), np.arange(side))
    hole = ((x - 20) ** 2 + (y - 20) ** 2 < 100).ravel()
    M = (biharmonic + sp.diags(np.where(hole, 0.0, 10.0))).tocsr()
    M.sum_duplicates()
    r = M @ np.random.default_rng(11).standard_normal(side * side)
    target = 1e-8 * np.linalg.norm(r)
    dx0, it0 = ds._pcg_sgs(M, r, target, 5000)
    dx1, it1 = ds._pcg_sgs(M, r, target, 5000, exact=np.flatnonzero(hole))
    for dx in (dx0, dx1):
        assert np.linalg.norm(r - M @ dx) <= target
    assert it1 < 0.5 * it0


def test_exact_block_may_be_singular_on_its_own():
    """An island of unknowns coupled only among themselves by a difference operator
    (constant null vector): the shift keeps the factorisation regular, CG still solves."""
    M = _spd(100, seed=12).tolil()
    island = [96, 97, 98, 99]
    for i in island:
        M[i, :] = 0
        M[:, i] = 0
    D1 = sp.diags([-np.ones(3), np.ones(4)], [1, 0], shape=(3, 4))
    M[96:, 96:] = (D1.T @ D1).toarray()  # singular: constant vectors
    M = M.tocsr()
    M.sum_duplicates()
    x = np.random.default_rng(13).standard_normal(100)
    x[island] = [1.0, 2.0, 0.5, -1.0]
    r = M @ x  # consistent
    target = 1e-10 * np.linalg.norm(r)
    dx, it = ds._pcg_sgs(M, r, target, 2000, blocks=2, exact=island + [10, 11])
    assert np.linalg.norm(r - M @ dx) <= target
    np.testing.assert_allclose(dx[:96], x[:96], atol=1e-7)
    with pytest.raises(ValueError, match="exact must hold unknowns"):
        BlockTriangles(M, exact=[100])


def test_single_precision_sweeps_still_reach_the_double_precision_tolerance():
    M = _spd(1600, seed=14)
    M.sum_duplicates()
    r = M @ np.random.default_rng(15).standard_normal(1600)
    target = 1e-9 * np.linalg.norm(r)
    dx, it = ds._pcg_sgs(M, r, target, 5000, blocks=2, exact=[5, 6, 7], sweep_dtype=np.float32)
    assert np.linalg.norm(r - M @ dx) <= target  # checked against the double-precision M
    T = BlockTriangles(M, sweep_dtype=np.float32)
    assert T.nbytes >= 4 * M.nnz and T._arrays[2].dtype == np.float32
    with pytest.raises(ValueError, match="sweep_dtype"):
        BlockTriangles(M, sweep_dtype=np.int32)


def _striped(n=900, seed=20):
    """A grid matrix (30 x 30, its rows as 10 stripes of 3 grid rows) with random far couplings."""
    M = _spd(n, seed=seed, empty=(17, 400))
    M.sum_duplicates()
    return M, np.arange(0, n, 90)


def test_segment_needs_are_the_nearest_rows_of_the_other_threads():
    """Against a brute force: per segment and thread, the last row of that thread below the
    segment's rows that they read, and the first one above."""
    from workers.triangular import _segment_needs, _segments

    M, stripes = _striped()
    n = M.shape[0]
    for threads in (2, 3):
        seg, owner = _segments(stripes, n, threads)
        T = BlockTriangles(M, stripes=stripes, threads=threads)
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


@pytest.mark.parametrize("exact", [[], [3, 4, 5, 95, 96, 400, 899]])
def test_wavefront_sweeps_are_the_global_sweeps_on_any_number_of_threads(exact):
    """Stripes shared by 1, 2 or 3 threads give the plain one-block SSOR bit for bit (p . q summed per segment)."""
    M, stripes = _striped()
    n = M.shape[0]
    plain = BlockTriangles(M, exact=exact, exact_shift=1e-3, sweep_dtype=np.float32)
    rng = np.random.default_rng(21)
    z, p0, v = (rng.standard_normal(n) for _ in range(3))
    z[[17, 400]] = p0[[17, 400]] = 0.0

    def run(T):
        p, t, u, q = p0.copy(), np.empty(n), np.empty(n), np.empty(n)
        pq = T.cg_direction(z, 0.4, p, t, u, q)
        return p, t, u, q, pq, T.lower_solve(v), T.upper_solve(v)

    ref = run(plain)
    for threads in (1, 2, 3):
        T = BlockTriangles(M, stripes=stripes, threads=threads, exact=exact, exact_shift=1e-3, sweep_dtype=np.float32)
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
    runs = [ds._pcg_sgs(M, r, target, 2000, stripes=stripes, threads=t, exact=[5, 6], stats={}) for t in (1, 2)]
    (dx1, it1), (dx2, it2) = runs
    assert np.linalg.norm(r - M @ dx1) <= target
    np.testing.assert_allclose(dx1, x_true, atol=1e-7)
    assert it1 == it2 and np.array_equal(dx1, dx2)


def test_wavefront_arguments_are_checked():
    M, stripes = _striped()
    with pytest.raises(ValueError, match="give stripes"):
        BlockTriangles(M, threads=2)
    with pytest.raises(ValueError, match="need blocks=1"):
        BlockTriangles(M, blocks=2, stripes=stripes)
    with pytest.raises(ValueError, match="threads must be an integer"):
        BlockTriangles(M, stripes=stripes, threads=0)
    with pytest.raises(ValueError, match="stripes must increase"):
        BlockTriangles(M, stripes=[0, 90, 90])
    with pytest.raises(ValueError, match="stripes must increase"):
        BlockTriangles(M, stripes=[0, 901])
    with pytest.raises(ValueError, match="stripes must be a 1-D array"):
        BlockTriangles(M, stripes=[[0, 90]])
    T = BlockTriangles(M, stripes=stripes, threads=2)
    assert len(T._pool._threads) == 2  # started with the object, before any sweep needs them
    with pytest.raises(ValueError, match="active_threads must be 1 or 2"):
        T.active_threads = 3
    T.close()


def test_sweep_pace_keeps_the_faster_thread_count():
    """Every 16th iteration probes the other count; it is kept when it beat the recent median by 20%."""
    pace = ds._SweepPace(2)
    counts = []
    for it in range(48):
        c = pace.choose(it)
        counts.append(c)
        pace.record(c, 0.05 if c == 1 else 0.10)  # one thread twice as fast (a busy core)
    assert counts[:15] == [2] * 15 and counts[15] == 1  # the first probe
    assert set(counts[16:]) == {1, 2} and counts[16:31] == [1] * 15  # switched, then probes 2 again
    assert pace.current == 1 and pace.iterations == {1: 31, 2: 17}  # probes of 2 at iterations 31 and 47
    steady = ds._SweepPace(2)
    for it in range(48):
        c = steady.choose(it)
        steady.record(c, 0.05 if c == 2 else 0.08)
    assert steady.current == 2 and steady.iterations == {1: 3, 2: 45}
    noisy = ds._SweepPace(2)  # a probe only 15% faster (the host's noise) does not switch
    for it in range(48):
        c = noisy.choose(it)
        noisy.record(c, 0.085 if c == 1 else 0.10)
    assert noisy.current == 2 and noisy.iterations == {1: 3, 2: 45}
    single = ds._SweepPace(1)
    assert all(single.choose(it) == 1 for it in range(40))
