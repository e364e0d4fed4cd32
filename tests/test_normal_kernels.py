"""Compiled normal-equation kernels of the depth system (workers/depth/_normal_kernels.py,
_bilinear_kernels.py, _reduction_kernels.py) against scipy, and the normal system they build (3.19)."""

import numpy as np
import pytest
import scipy.sparse as sp

from depfusion.workers import depth as ds
from depfusion.workers.depth import _normal_kernels as nk
from depfusion.workers.depth.rows import bilinear_weights

from tests.depth_scenes import three_camera_blocks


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
