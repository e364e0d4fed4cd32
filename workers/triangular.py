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
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
import scipy.sparse as sp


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
        for k in range(diag[i] + 1, end[i]):
            s -= data[k] * out[indices[k]]
        out[i] = s / data[diag[i]]


@numba.njit(nogil=True, cache=True)
def _lower_product(indptr, indices, data, start, diag, skip, r0, r1, x, out):  # pragma: no cover - compiled
    """``out[r0:r1] = (D + L) x`` of the diagonal block ``r0:r1`` (0 in ``skip`` rows)."""
    for i in range(r0, r1):
        s = 0.0
        if not skip[i] and indptr[i] < indptr[i + 1]:
            for k in range(start[i], diag[i] + 1):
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
        values = M.data if sweep_dtype == M.data.dtype else M.data.astype(sweep_dtype)
        self._matrix_values = M.data
        self._arrays = (M.indptr, M.indices, values)
        blocks = max(1, min(int(blocks), n // 2 if n >= 2 else 1))
        cuts = np.searchsorted(M.indptr, np.linspace(0, M.nnz, blocks + 1)[1:-1]) if blocks > 1 else []
        edges = sorted({0, n, *(int(c) for c in cuts)})
        self.bounds = list(zip(edges[:-1], edges[1:]))
        self._start = np.empty(n, np.int64)
        self._diag = np.empty(n, np.int64)
        self._end = np.empty(n, np.int64)
        for r0, r1 in self.bounds:
            bad = _row_offsets(M.indptr, M.indices, r0, r1, self._start, self._diag, self._end)
            if bad >= 0:
                raise ValueError(f"M: row {bad} has entries but no diagonal entry")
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
        self._pool = ThreadPoolExecutor(len(self.bounds)) if len(self.bounds) > 1 else None

    @property
    def nbytes(self) -> int:
        """Bytes kept besides ``M`` (offsets, a single-precision copy; the exact block's rows and factor)."""
        b = self._start.nbytes + self._diag.nbytes + self._end.nbytes + self._skip.nbytes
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
