"""Block triangular solves of a symmetric CSR matrix, compiled (3.5.4).

The depth solve (:func:`workers.depth_system.solve_normal`, method
``cg_sgs``) preconditions CG with symmetric Gauss-Seidel (SSOR, omega = 1).
Its work is two triangular solves per iteration, ``(D + L)^-1`` and
``(D + U)^-1`` with ``U = L^T``, which are sequential within a block of
unknowns. :class:`BlockTriangles` splits the unknowns into a few contiguous
blocks and works on the matrix's own arrays: in a row with sorted columns,
the entries of the block's lower triangle, the diagonal and the block's
upper triangle are consecutive, so three offsets per row (block start,
diagonal, block end) are all it stores; no triangle is copied. The kernels
are compiled by numba and release the GIL, so the blocks run in parallel
threads (block-Jacobi SSOR: the couplings between blocks, the entries
outside those offsets, are left to CG). One block is the plain global SSOR.
Besides the single solves and products, :meth:`BlockTriangles.cg_direction`
and :meth:`BlockTriangles.cg_update` fuse a whole iteration of Eisenstat's
SSOR-CG into three passes per block (the solve is bound by memory traffic).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
import scipy.sparse as sp

from workers.normal_kernels import empty, unsigned

# The kernels index with unsigned integers (views of the CSR's arrays, normal_kernels.unsigned): numba
# then drops the negative-index wraparound it adds to every signed index, which made
# the sweeps on one thread 1.5 to 1.8 times slower. Offsets move by ``_ONE``, an
# unsigned 1: ``k + 1`` would be signed.
_ONE = np.uint32(1)


@numba.njit(nogil=True, cache=True)
def _row_offsets(indptr, indices, r0, r1, start, diag, end):  # pragma: no cover - compiled
    """Per row ``i`` of ``r0:r1``: first entry with column >= r0, the diagonal's, first >= r1.

    Returns the first row with entries but no diagonal entry, or -1.
    """
    bad = -1
    for i in range(r0, r1):
        a = indptr[i]
        e = indptr[i + 1]
        k = a
        while k < e and indices[k] < r0:
            k += 1
        start[i] = k
        while k < e and indices[k] < i:
            k += 1
        diag[i] = k
        if e > a and (k == e or indices[k] != i) and bad < 0:
            bad = i
        while k < e and indices[k] < r1:
            k += 1
        end[i] = k
    return bad


@numba.njit(nogil=True, cache=True)
def _lower_solve(indptr, indices, data, start, diag, skip, r0, r1, b, out):  # pragma: no cover - compiled
    """``out[r0:r1] = (D + L)^-1 b[r0:r1]`` of the diagonal block ``r0:r1``; empty and ``skip`` rows give 0."""
    for i in range(r0, r1):
        if skip[i] or indptr[i] == indptr[i + 1]:
            out[i] = 0.0
            continue
        s = b[i]
        for k in range(start[i], diag[i]):
            s -= data[k] * out[indices[k]]
        out[i] = s / data[diag[i]]


@numba.njit(nogil=True, cache=True)
def _upper_solve(indptr, indices, data, diag, end, skip, r0, r1, b, out):  # pragma: no cover - compiled
    """``out[r0:r1] = (D + U)^-1 b[r0:r1]`` of the diagonal block ``r0:r1``; empty and ``skip`` rows give 0."""
    for i in range(r1 - 1, r0 - 1, -1):
        if skip[i] or indptr[i] == indptr[i + 1]:
            out[i] = 0.0
            continue
        s = b[i]
        for k in range(diag[i] + _ONE, end[i]):
            s -= data[k] * out[indices[k]]
        out[i] = s / data[diag[i]]


@numba.njit(nogil=True, cache=True)
def _lower_product(indptr, indices, data, start, diag, skip, r0, r1, x, out):  # pragma: no cover - compiled
    """``out[r0:r1] = (D + L) x`` of the diagonal block ``r0:r1`` (0 in ``skip`` rows)."""
    for i in range(r0, r1):
        s = 0.0
        if not skip[i] and indptr[i] < indptr[i + 1]:
            for k in range(start[i], diag[i] + _ONE):
                s += data[k] * x[indices[k]]
        out[i] = s


@numba.njit(nogil=True, cache=True)
def _coupling_product(indptr, indices, data, start, end, skip, r0, r1, x, out):  # pragma: no cover - compiled
    """``out[r0:r1] = O x``: the entries of rows ``r0:r1`` outside the diagonal block (0 in ``skip`` rows)."""
    for i in range(r0, r1):
        s = 0.0
        if not skip[i]:
            for k in range(indptr[i], start[i]):
                s += data[k] * x[indices[k]]
            for k in range(end[i], indptr[i + 1]):
                s += data[k] * x[indices[k]]
        out[i] = s


@numba.njit(nogil=True, cache=True)
def _cg_upper(indptr, indices, data, diag, end, skip, r0, r1, z, beta, corr, p, t):  # pragma: no cover - compiled
    """CG's new direction and ``t = (D + U)^-1 p`` on rows ``r0:r1``, in one backward pass.

    ``p = z + beta p`` on the rows outside the exact block (``skip`` 1, whose
    ``p`` the caller updates); the rows the exact block touches (``skip`` 2)
    take ``corr``, its coupling, off. Exact and empty rows give ``t = 0``.
    """
    for i in range(r1 - 1, r0 - 1, -1):
        flag = skip[i]
        if flag == 1:
            t[i] = 0.0
            continue
        pi = z[i] + beta * p[i]
        p[i] = pi
        if indptr[i] == indptr[i + 1]:
            t[i] = 0.0
            continue
        s = pi - corr[i] if flag == 2 else pi
        for k in range(diag[i] + _ONE, end[i]):
            s -= data[k] * t[indices[k]]
        t[i] = s / data[diag[i]]


@numba.njit(nogil=True, cache=True)
def _cg_lower(indptr, indices, data, start, diag, end, skip, r0, r1, p, t, u, q):  # pragma: no cover - compiled
    """``q = t + (D + L)^-1 (p - D t + O t)`` on rows ``r0:r1`` in one forward pass; returns their ``p . q``.

    ``u`` receives the triangular solve; exact (``skip`` 1) and empty rows
    give ``u = 0`` and are left out of ``q`` and of the sum (``t`` must be 0
    on the exact block here).
    """
    pq = 0.0
    for i in range(r0, r1):
        if skip[i] == 1 or indptr[i] == indptr[i + 1]:
            u[i] = 0.0
            q[i] = t[i]
            continue
        dk = diag[i]
        s = p[i] - data[dk] * t[i]
        for k in range(indptr[i], start[i]):
            s += data[k] * t[indices[k]]
        for k in range(end[i], indptr[i + 1]):
            s += data[k] * t[indices[k]]
        for k in range(start[i], dk):
            s -= data[k] * u[indices[k]]
        ui = s / data[dk]
        u[i] = ui
        qi = t[i] + ui
        q[i] = qi
        pq += p[i] * qi
    return pq


@numba.njit(nogil=True, cache=True)
def _cg_update(skip, diagonal, r0, r1, alpha, p, q, y, rb, z):  # pragma: no cover - compiled
    """``y += alpha p``, ``rb -= alpha q``, ``z = D rb`` (not on the exact block) on rows ``r0:r1``; returns their ``rb . z``."""
    rz = 0.0
    for i in range(r0, r1):
        y[i] += alpha * p[i]
        ri = rb[i] - alpha * q[i]
        rb[i] = ri
        if skip[i] != 1:
            zi = diagonal[i] * ri
            z[i] = zi
            rz += ri * zi
    return rz


class BlockTriangles:
    """SSOR pieces ``M = L + D + U + O`` of a symmetric CSR matrix, in blocks (see the module).

    The unknowns are split into ``blocks`` contiguous blocks, each solved by
    its own thread, and optionally one *exact* block ``E`` (any set of
    unknowns, ordered after all others) that is factorised. ``D`` is
    block-diagonal: the diagonal of ``M`` on the thread blocks and
    ``M_EE + S`` on ``E`` (``S`` a relative shift ``exact_shift`` of its
    diagonal, so that a block whose rows only couple among themselves, e.g. a
    patch of interpolated pixels that touches no data, stays regular);
    ``L``, ``U = L^T`` are the strict triangles inside the thread blocks plus
    the couplings between ``E`` and the rest; ``O`` holds the entries
    between different thread blocks. ``M``'s arrays are used in place (a
    canonical CSR, sorted without duplicates, is not copied).

    Parameters
    ----------
    M : (n, n) scipy.sparse matrix
        Symmetric positive semi-definite; every row with entries has a diagonal entry.
    blocks : int, optional
        Contiguous thread blocks, about equal in entries. Results depend on
        ``blocks`` (not on timing).
    exact : (k,) int array, optional
        Unknowns of the exact block (rows without entries are left out).
    exact_shift : float, optional
        ``S = exact_shift * diag(M_EE)``.
    sweep_dtype : numpy dtype, optional
        Type of the entries the sweeps read: ``np.float32`` keeps a copy of
        ``M``'s values in single precision (4 bytes an entry) for the
        memory-bound sweeps, which then act on that rounded matrix (the exact
        block stays in double precision); sums are in double precision.

    Attributes
    ----------
    bounds : list of (int, int)
        Row range of each thread block.
    exact : (k,) ndarray of int64
        The exact block's unknowns.
    """

    def __init__(self, M, *, blocks=1, exact=None, exact_shift=1e-6, sweep_dtype=np.float64):
        if int(blocks) < 1:
            raise ValueError(f"blocks must be >= 1, got {blocks!r}")
        if not exact_shift >= 0:
            raise ValueError(f"exact_shift must be >= 0, got {exact_shift!r}")
        if not (sp.issparse(M) and M.format == "csr"):
            M = sp.csr_matrix(M)
        if M.shape[0] != M.shape[1]:
            raise ValueError(f"M must be square, got shape {M.shape}")
        if not M.has_canonical_format:
            M = M.copy()
            M.sum_duplicates()
        n = M.shape[0]
        self.n = n
        sweep_dtype = np.dtype(sweep_dtype)
        if sweep_dtype not in (np.float32, np.float64):
            raise ValueError(f"sweep_dtype must be float32 or float64, got {sweep_dtype}")
        if sweep_dtype == M.data.dtype:
            values = M.data
        else:  # (memory without transparent huge pages: their first touch can stall, see normal_kernels.empty)
            values = empty(M.data.size, sweep_dtype)
            values[:] = M.data
        self._matrix_values = M.data
        self._arrays = (unsigned(M.indptr), unsigned(M.indices), values)
        blocks = max(1, min(int(blocks), n // 2 if n >= 2 else 1))
        cuts = np.searchsorted(M.indptr, np.linspace(0, M.nnz, blocks + 1)[1:-1]) if blocks > 1 else []
        edges = sorted({0, n, *(int(c) for c in cuts)})
        self.bounds = list(zip(edges[:-1], edges[1:]))
        offset = M.indptr.dtype  # int32 below 2^31 entries: the sweeps read fewer bytes
        self._start = np.empty(n, offset)
        self._diag = np.empty(n, offset)
        self._end = np.empty(n, offset)
        for r0, r1 in self.bounds:
            bad = _row_offsets(M.indptr, M.indices, r0, r1, self._start, self._diag, self._end)
            if bad >= 0:
                raise ValueError(f"M: row {bad} has entries but no diagonal entry")
        self._start, self._diag, self._end = (unsigned(a) for a in (self._start, self._diag, self._end))
        filled = np.diff(M.indptr) > 0
        self._diagonal = np.zeros(n)
        self._diagonal[filled] = values[self._diag[filled]]  # rounded as the sweeps read it
        self._skip = np.zeros(n, np.uint8)
        exact = np.zeros(0, np.int64) if exact is None else np.unique(np.asarray(exact, dtype=np.int64).reshape(-1))
        if exact.size and (exact[0] < 0 or exact[-1] >= n):
            raise ValueError(f"exact must hold unknowns in [0, {n}), got {exact[0]} .. {exact[-1]}")
        self.exact = exact[np.diff(M.indptr)[exact] > 0]
        if self.exact.size:
            import scipy.sparse.linalg as spla

            self._skip[self.exact] = 1
            self._exact_rows = M[self.exact]  # M_E,: (CSR)
            cols = self._exact_rows.T.tocsr()  # M_:,E, kept for the rows it touches only
            self._touched = np.flatnonzero(np.diff(cols.indptr) > 0)
            self._exact_cols = cols[self._touched]
            self._work = np.empty(n)  # no temporary of n values per sweep (each one page-faults afresh)
            block = self._exact_rows[:, self.exact].tocsr()
            self._shift = exact_shift * block.diagonal()
            self._exact_block = (block + sp.diags(self._shift)).tocsr()
            self._lu = spla.splu(self._exact_block.tocsc(), permc_spec="MMD_AT_PLUS_A",
                                 options={"SymmetricMode": True})
        # the CG kernels' row kinds: 1 exact block, 2 coupled to it (its correction), 0 the others
        self._flags = self._skip.copy()
        if self.exact.size:
            self._flags[self._touched[self._skip[self._touched] == 0]] = 2
        self._pool = ThreadPoolExecutor(len(self.bounds)) if len(self.bounds) > 1 else None

    @property
    def nbytes(self) -> int:
        """Bytes kept besides ``M`` (offsets, a single-precision copy; the exact block's rows and factor)."""
        b = self._start.nbytes + self._diag.nbytes + self._end.nbytes + self._skip.nbytes + self._flags.nbytes
        if self._arrays[2] is not self._matrix_values:
            b += self._arrays[2].nbytes
        if self.exact.size:
            b += self._work.nbytes + self._touched.nbytes
            for m in (self._exact_rows, self._exact_cols, self._exact_block):
                b += m.data.nbytes + m.indices.nbytes + m.indptr.nbytes
            b += 12 * (self._lu.L.nnz + self._lu.U.nnz)
        return int(b)

    @property
    def coupled(self) -> bool:
        """Whether there is more than one thread block (so ``O`` may be nonzero)."""
        return len(self.bounds) > 1

    def _each(self, run):
        if self._pool is None:
            run(*self.bounds[0])
        else:
            list(self._pool.map(lambda b: run(*b), self.bounds))

    def _map(self, run):
        if self._pool is None:
            return [run(*self.bounds[0])]
        return list(self._pool.map(lambda b: run(*b), self.bounds))

    def cg_direction(self, z, beta, p, t, u, q):
        """The product step of Eisenstat's SSOR-CG, fused (see :func:`workers.depth_system._pcg_sgs`).

        In place: ``p = z + beta p``, ``t = (D + U)^-1 p`` and
        ``q = t + (D + L)^-1 (p - (2 D - diag-block(M)) t + O t)``, i.e. the
        direction and its product with ``B = (D + L)^-1 M (D + U)^-1``; ``u``
        is workspace. Each thread block takes two passes over its rows instead
        of the separate solves, products and vector operations.

        Returns ``p . q``.
        """
        exact = self.exact
        corr = self._work if exact.size else z  # (read only on rows coupled to the exact block)
        if exact.size:
            p_exact = z[exact] + beta * p[exact]
            p[exact] = p_exact
            t_exact = self._lu.solve(p_exact)
            corr[self._touched] = self._exact_cols @ t_exact
        indptr, indices, data = self._arrays
        self._each(lambda r0, r1: _cg_upper(indptr, indices, data, self._diag, self._end, self._flags, r0, r1,
                                            z, beta, corr, p, t))
        pq = sum(self._map(lambda r0, r1: _cg_lower(indptr, indices, data, self._start, self._diag, self._end,
                                                    self._skip, r0, r1, p, t, u, q)))
        if exact.size:  # t is 0 on the exact block until here; u is 0 there
            w_exact = p_exact - (self._exact_block @ t_exact + self._shift * t_exact)
            q_exact = t_exact + self._lu.solve(w_exact - self._exact_rows @ u)
            t[exact] = t_exact
            q[exact] = q_exact
            pq += float(p_exact @ q_exact)
        return float(pq)

    def cg_update(self, alpha, p, q, y, rb, z):
        """CG's update, fused: ``y += alpha p``, ``rb -= alpha q``, ``z = D rb``; returns ``rb . z``."""
        rz = sum(self._map(lambda r0, r1: _cg_update(self._skip, self._diagonal, r0, r1, alpha, p, q, y, rb, z)))
        if self.exact.size:
            r_exact = rb[self.exact]
            z_exact = self._exact_block @ r_exact
            z[self.exact] = z_exact
            rz += float(r_exact @ z_exact)
        return float(rz)

    def _without_exact(self, v):
        if not self.exact.size:
            return v
        np.copyto(self._work, v)
        self._work[self.exact] = 0.0
        return self._work

    def upper_solve(self, v, out=None):
        """``(D + U)^-1 v`` (the exact block first, then the thread blocks backwards)."""
        v = np.ascontiguousarray(v, dtype=np.float64)
        out = np.empty(self.n) if out is None else out
        if self.exact.size:
            x_exact = self._lu.solve(v[self.exact])
            np.copyto(self._work, v)
            self._work[self._touched] -= self._exact_cols @ x_exact
            v = self._work
        self._each(lambda r0, r1: _upper_solve(*self._arrays, self._diag, self._end, self._skip, r0, r1, v, out))
        if self.exact.size:
            out[self.exact] = x_exact
        return out

    def lower_solve(self, v, out=None):
        """``(D + L)^-1 v`` (the thread blocks forwards, then the exact block)."""
        v = np.ascontiguousarray(v, dtype=np.float64)
        out = np.empty(self.n) if out is None else out
        self._each(lambda r0, r1: _lower_solve(*self._arrays, self._start, self._diag, self._skip, r0, r1, v, out))
        if self.exact.size:  # out is 0 on the exact block here
            out[self.exact] = self._lu.solve(v[self.exact] - self._exact_rows @ out)
        return out

    def lower_product(self, v, out=None):
        """``(D + L) v``."""
        v = np.ascontiguousarray(v, dtype=np.float64)
        out = np.empty(self.n) if out is None else out
        vz = self._without_exact(v)
        self._each(lambda r0, r1: _lower_product(*self._arrays, self._start, self._diag, self._skip, r0, r1, vz, out))
        if self.exact.size:
            out[self.exact] = self._exact_rows @ v + self._shift * v[self.exact]
        return out

    def coupling_product(self, v, out=None):
        """``O v``: the entries between different thread blocks (0 with one block)."""
        v = np.ascontiguousarray(v, dtype=np.float64)
        out = np.empty(self.n) if out is None else out
        vz = self._without_exact(v)
        self._each(lambda r0, r1: _coupling_product(*self._arrays, self._start, self._end, self._skip, r0, r1, vz, out))
        return out

    def diagonal_product(self, v, out=None, *, splitting=False):
        """``D v``; with ``splitting`` ``(2 D - diag-block(M)) v``, the part that
        ``M = (D + L) + (D + U) - (2 D - diag-block(M))`` subtracts (equal to
        ``D v`` off the exact block)."""
        v = np.asarray(v, dtype=np.float64)
        out = np.multiply(self._diagonal, v, out=out)
        if self.exact.size:
            ve = v[self.exact]
            out[self.exact] = self._exact_block @ ve + (self._shift * ve if splitting else 0.0)
        return out

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
