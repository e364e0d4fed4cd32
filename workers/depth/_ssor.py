"""Triangular solves of a symmetric CSR matrix for the SSOR preconditioner, compiled (3.5.4).

The depth solve (:func:`workers.depth.solver.solve_normal`) preconditions CG
with symmetric Gauss-Seidel (SSOR, omega = 1). Its work is two triangular
solves per iteration, ``(D + L)^-1`` and ``(D + U)^-1`` with ``U = L^T``.
:class:`SSORTriangles` works on the matrix's own arrays: in a row with
sorted columns, the entries of the lower triangle, the diagonal and the
upper triangle are consecutive, so one offset per row (the diagonal's) is
all it stores; no triangle is copied. The kernels are compiled by numba and
release the GIL. Besides the single solves and products,
:meth:`SSORTriangles.cg_direction` and :meth:`SSORTriangles.cg_update` fuse a
whole iteration of Eisenstat's SSOR-CG into three passes. ``stripes`` let
several threads share each sweep as a wavefront (the same results, bit for
bit): each waits, segment by segment, for the rows the others still owe it.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
import scipy.sparse as sp

from depfusion.workers.depth._normal_kernels import empty, unsigned
from depfusion.workers.depth._wavefront import _progress, _segment_needs, _segments, _store_release, _wait

__all__ = ["SSORTriangles"]

#: Row parts of the passes without a sweep (products, CG's vector update) with stripes: two threads
#: run them when the wavefront has two or more.
_ROW_PARTS = 2

# The kernels index with unsigned integers (views of the CSR's arrays, _normal_kernels.unsigned): numba
# then drops the negative-index wraparound it adds to every signed index, which makes
# the sweeps on one thread 1.5 to 1.8 times faster. Offsets move by ``_ONE``, an
# unsigned 1: ``k + 1`` would be signed.
_ONE = np.uint32(1)


@numba.njit(nogil=True, cache=True)
def _diagonal_offsets(indptr, indices, diag):  # pragma: no cover - compiled
    """Per row ``i``: the position of its diagonal entry (its first entry with column >= i).

    Returns the first row with entries but no diagonal entry, or -1.
    """
    bad = -1
    for i in range(indptr.size - 1):
        a = indptr[i]
        e = indptr[i + 1]
        k = a
        while k < e and indices[k] < i:
            k += 1
        diag[i] = k
        if e > a and (k == e or indices[k] != i) and bad < 0:
            bad = i
    return bad


@numba.njit(nogil=True, cache=True)
def _lower_solve(indptr, indices, data, diag, seg, mine, need, marker, me, b, out):  # pragma: no cover - compiled
    """``out = (D + L)^-1 b`` on the segments ``mine`` (forwards); empty rows give 0."""
    seen = _progress(marker)
    for m in range(mine.size):
        sg = mine[m]
        _wait(marker, me, need, sg, seen, True)
        for i in range(seg[sg], seg[sg + 1]):
            if indptr[i] == indptr[i + 1]:
                out[i] = 0.0
                continue
            s = b[i]
            for k in range(indptr[i], diag[i]):
                s -= data[k] * out[indices[k]]
            out[i] = s / data[diag[i]]
        _store_release(marker, me, seg[sg + 1])
    _store_release(marker, me, seg[seg.size - 1])


@numba.njit(nogil=True, cache=True)
def _upper_solve(indptr, indices, data, diag, seg, mine, need, marker, me, b, out):  # pragma: no cover - compiled
    """``out = (D + U)^-1 b`` on the segments ``mine`` (backwards); empty rows give 0."""
    seen = _progress(marker)
    for m in range(mine.size - 1, -1, -1):
        sg = mine[m]
        _wait(marker, me, need, sg, seen, False)
        for i in range(seg[sg + 1] - 1, seg[sg] - 1, -1):
            if indptr[i] == indptr[i + 1]:
                out[i] = 0.0
                continue
            s = b[i]
            for k in range(diag[i] + _ONE, indptr[i + 1]):
                s -= data[k] * out[indices[k]]
            out[i] = s / data[diag[i]]
        _store_release(marker, me, seg[sg])
    _store_release(marker, me, seg[0])


@numba.njit(nogil=True, cache=True)
def _lower_product(indptr, indices, data, diag, r0, r1, x, out):  # pragma: no cover - compiled
    """``out[r0:r1] = (D + L) x``."""
    for i in range(r0, r1):
        s = 0.0
        if indptr[i] < indptr[i + 1]:
            for k in range(indptr[i], diag[i] + _ONE):
                s += data[k] * x[indices[k]]
        out[i] = s


@numba.njit(nogil=True, cache=True)
def _cg_upper(indptr, indices, data, diag, seg, mine, need, marker, me, z, beta, p, t):  # pragma: no cover - compiled
    """CG's new direction ``p = z + beta p`` and ``t = (D + U)^-1 p`` on the segments ``mine``, in one
    backward pass. Empty rows give ``t = 0``."""
    seen = _progress(marker)
    for m in range(mine.size - 1, -1, -1):
        sg = mine[m]
        _wait(marker, me, need, sg, seen, False)
        for i in range(seg[sg + 1] - 1, seg[sg] - 1, -1):
            pi = z[i] + beta * p[i]
            p[i] = pi
            if indptr[i] == indptr[i + 1]:
                t[i] = 0.0
                continue
            s = pi
            for k in range(diag[i] + _ONE, indptr[i + 1]):
                s -= data[k] * t[indices[k]]
            t[i] = s / data[diag[i]]
        _store_release(marker, me, seg[sg])
    _store_release(marker, me, seg[0])


@numba.njit(nogil=True, cache=True)
def _cg_lower(indptr, indices, data, diag, seg, mine, need, marker, me, p, t, u, q, partial):  # pragma: no cover - compiled
    """``q = t + (D + L)^-1 (p - D t)`` on the segments ``mine`` in one forward pass; ``p . q`` of
    each segment's rows into ``partial``.

    ``u`` receives the triangular solve; empty rows give ``u = 0`` and are
    left out of ``q`` and of the sum.
    """
    seen = _progress(marker)
    for m in range(mine.size):
        sg = mine[m]
        _wait(marker, me, need, sg, seen, True)
        pq = 0.0
        for i in range(seg[sg], seg[sg + 1]):
            if indptr[i] == indptr[i + 1]:
                u[i] = 0.0
                q[i] = t[i]
                continue
            dk = diag[i]
            s = p[i] - data[dk] * t[i]
            for k in range(indptr[i], dk):
                s -= data[k] * u[indices[k]]
            ui = s / data[dk]
            u[i] = ui
            qi = t[i] + ui
            q[i] = qi
            pq += p[i] * qi
        partial[sg] = pq
        _store_release(marker, me, seg[sg + 1])
    _store_release(marker, me, seg[seg.size - 1])


@numba.njit(nogil=True, cache=True)
def _cg_update(diagonal, r0, r1, alpha, p, q, y, rb, z):  # pragma: no cover - compiled
    """``y += alpha p``, ``rb -= alpha q``, ``z = D rb`` on rows ``r0:r1``; returns their ``rb . z``."""
    rz = 0.0
    for i in range(r0, r1):
        y[i] += alpha * p[i]
        ri = rb[i] - alpha * q[i]
        rb[i] = ri
        zi = diagonal[i] * ri
        z[i] = zi
        rz += ri * zi
    return rz


def _parts(indptr, parts):
    """Row ranges of ``parts`` contiguous parts of about equal entries."""
    n = indptr.size - 1
    cuts = np.searchsorted(indptr, np.linspace(0, indptr[-1], parts + 1)[1:-1]) if parts > 1 and n > 1 else []
    edges = sorted({0, n, *(int(c) for c in cuts)})
    return list(zip(edges[:-1], edges[1:]))


def _checked_matrix(M, threads, stripes):
    """``M`` as canonical square CSR; the wavefront arguments checked."""
    if not (isinstance(threads, (int, np.integer)) and 1 <= threads <= 64):
        raise ValueError(f"threads must be an integer in [1, 64], got {threads!r}")
    if threads > 1 and stripes is None:
        raise ValueError("threads > 1 shares the sweep by stripes: give stripes")
    if not (sp.issparse(M) and M.format == "csr"):
        M = sp.csr_matrix(M)
    if M.shape[0] != M.shape[1]:
        raise ValueError(f"M must be square, got shape {M.shape}")
    if not M.has_canonical_format:
        M = M.copy()
        M.sum_duplicates()
    return M


def _sweep_values(M, sweep_dtype):
    """``M``'s values in ``sweep_dtype`` (``M.data`` itself when it has that type)."""
    sweep_dtype = np.dtype(sweep_dtype)
    if sweep_dtype not in (np.float32, np.float64):
        raise ValueError(f"sweep_dtype must be float32 or float64, got {sweep_dtype}")
    if sweep_dtype == M.data.dtype:
        return M.data
    values = empty(M.data.size, sweep_dtype)  # (no transparent huge pages: see _normal_kernels.empty)
    values[:] = M.data
    return values


class SSORTriangles:
    """SSOR pieces ``M = L + D + U`` of a symmetric CSR matrix (see the module).

    ``D`` is the diagonal of ``M``, ``L`` and ``U = L^T`` its strict
    triangles. ``M``'s arrays are used in place (a canonical CSR, sorted
    without duplicates, is not copied).

    ``stripes`` and ``threads`` share each sweep out as a *wavefront*: the
    rows fall into stripes (consecutive ranges, e.g. a camera's tile rows,
    :meth:`workers.depth.layout.UnknownLayout.tile_rows`), stripe ``s`` goes
    to thread ``s % threads``, and a thread starts a segment of
    :data:`workers.depth._wavefront.SEGMENT_ROWS` rows only once the other threads have finished
    every row it reads (its entries' columns, found once here). Each row is
    computed as in the plain sweep, so the results do not depend on
    ``threads`` (nor on timing), except that ``p . q`` is summed per
    segment. A sweep is bound by its row loops (about 20 entries a row, one
    running sum each; as fast as a product over the same rows), not by
    memory bandwidth: on the thesis-scale system two threads take both
    passes of an iteration in 43 to 48 ms instead of 70 to 74 ms.

    Parameters
    ----------
    M : (n, n) scipy.sparse matrix
        Symmetric positive semi-definite; every row with entries has a diagonal entry.
    stripes : (k,) int array, optional
        First rows of the wavefront's stripes, increasing, in ``[0, n]``
        (0 and ``n`` implied). Results depend on them.
    threads : int, optional
        Threads of the wavefront (with ``stripes``). Results do not depend on it.
    sweep_dtype : numpy dtype, optional
        Type of the entries the sweeps read: ``np.float32`` keeps a copy of
        ``M``'s values in single precision (4 bytes an entry) for the
        memory-bound sweeps, which then act on that rounded matrix; sums are
        in double precision.
    """

    def __init__(self, M, *, stripes=None, threads=1, sweep_dtype=np.float64):
        M = _checked_matrix(M, threads, stripes)
        n = M.shape[0]
        self.n = n
        values = _sweep_values(M, sweep_dtype)
        self._matrix_values = M.data
        self._arrays = (unsigned(M.indptr), unsigned(M.indices), values)
        diag = np.empty(n, M.indptr.dtype)  # int32 below 2^31 entries: the sweeps read fewer bytes
        bad = _diagonal_offsets(M.indptr, M.indices, diag)
        if bad >= 0:
            raise ValueError(f"M: row {bad} has entries but no diagonal entry")
        self._diag = unsigned(diag)
        filled = np.diff(M.indptr) > 0
        self._diagonal = np.zeros(n)
        self._diagonal[filled] = values[self._diag[filled]]  # rounded as the sweeps read it
        self._striped = stripes is not None
        self._setup_wavefront(M, stripes, threads)
        # the row-wise passes (products, CG's vector update) in _ROW_PARTS parts of about equal entries
        # with stripes, however many threads run them, so that their sums do not depend on the threads
        self._parts = _parts(M.indptr, _ROW_PARTS) if self._striped else [(0, n)]
        self._start_pool(max(len(self._lanes), len(self._parts) if self.threads > 1 else 1))

    def _setup_wavefront(self, M, stripes, threads):
        """Segments, their threads (lanes) and the rows each segment waits for."""
        n = self.n
        if stripes is None:  # one segment, no waiting (one progress slot, never read)
            self._seg = np.asarray([0, n], np.int64)
            self._lanes = [(np.array([0], np.int64), 0)]
            owner = np.zeros(1, np.uint8)
            wave = 1
        else:
            self._seg, owner = _segments(stripes, n, int(threads))
            wave = int(threads)
            self._lanes = [(np.flatnonzero(owner == w).astype(np.int64), w) for w in range(wave)]
        if wave > 1:
            self._need_lower, self._need_upper = _segment_needs(self._arrays[0], self._arrays[1], self._diag, self._seg,
                                                                 owner, wave)
        else:
            self._need_lower = np.full((owner.size, 1), -1, np.int64)
            self._need_upper = np.full((owner.size, 1), n, np.int64)
        self._marker = np.zeros(wave, np.int64)  # each thread's progress in the sweep (the kernels' atomics)
        self._active = wave
        self._all_segments = np.arange(owner.size, dtype=np.int64)
        self._partial = np.zeros(owner.size)  # p . q of each segment

    def _start_pool(self, lanes):
        self._pool = ThreadPoolExecutor(lanes) if lanes > 1 else None
        if self._pool is not None:  # every thread started now: a lane of a wavefront must never wait for a
            started = threading.Barrier(lanes)  # thread that cannot start (it would wait for ever)
            list(self._pool.map(lambda _: started.wait(timeout=60), range(lanes)))

    @property
    def nbytes(self) -> int:
        """Bytes kept besides ``M`` (offsets, a single-precision copy, the wavefront's segments)."""
        b = self._diag.nbytes
        if self._striped:  # the wavefront's segment tables
            b += sum(a.nbytes for a in (self._seg, self._need_lower, self._need_upper, self._partial,
                                        self._all_segments))
        if self._arrays[2] is not self._matrix_values:
            b += self._arrays[2].nbytes
        return int(b)

    def _map(self, run):
        """``run(r0, r1)`` over the row parts (the wavefront's parts, on one thread one after the other when
        :attr:`active_threads` is 1), in order."""
        if self._pool is None or (self._striped and self._active == 1):
            return [run(*b) for b in self._parts]
        return list(self._pool.map(lambda b: run(*b), self._parts))

    @property
    def threads(self) -> int:
        """Threads of the wavefront (1 without ``stripes``)."""
        return self._marker.size

    @property
    def active_threads(self) -> int:
        """Threads the next sweeps use: 1 or :attr:`threads` (settable; results do not change)."""
        return self._active

    @active_threads.setter
    def active_threads(self, value):
        if value not in (1, self.threads):
            raise ValueError(f"active_threads must be 1 or {self.threads}, got {value!r}")
        self._active = int(value)

    def _sweep(self, run, *, forward):
        """``run(segments, thread)`` in each lane (a thread of the wavefront)."""
        if self._active == 1 and self.threads > 1:  # the wavefront's segments in order on one thread
            self._marker[:] = self.n if forward else 0  # (the others' progress: all done, no waiting)
            run(self._all_segments, 0)
            return
        self._marker[:] = 0 if forward else self.n  # nothing done yet: rows below 0 / from n on
        if len(self._lanes) == 1:
            run(*self._lanes[0])
        else:
            list(self._pool.map(lambda lane: run(*lane), self._lanes))

    def cg_direction(self, z, beta, p, t, u, q):
        """The product step of Eisenstat's SSOR-CG, fused (see :func:`workers.depth.solver._pcg_sgs`).

        In place: ``p = z + beta p``, ``t = (D + U)^-1 p`` and
        ``q = t + (D + L)^-1 (p - D t)``, i.e. the direction and its product
        with ``B = (D + L)^-1 M (D + U)^-1``; ``u`` is workspace. Two passes
        over the rows instead of the separate solves, products and vector
        operations.

        Returns ``p . q``.
        """
        indptr, indices, data = self._arrays
        seg, marker = self._seg, self._marker
        self._sweep(lambda mine, me: _cg_upper(indptr, indices, data, self._diag, seg, mine, self._need_upper, marker,
                                               me, z, beta, p, t), forward=False)
        self._sweep(lambda mine, me: _cg_lower(indptr, indices, data, self._diag, seg, mine, self._need_lower, marker,
                                               me, p, t, u, q, self._partial), forward=True)
        return float(self._partial.sum())

    def cg_update(self, alpha, p, q, y, rb, z):
        """CG's update, fused: ``y += alpha p``, ``rb -= alpha q``, ``z = D rb``; returns ``rb . z``."""
        return float(sum(self._map(lambda r0, r1: _cg_update(self._diagonal, r0, r1, alpha, p, q, y, rb, z))))

    def upper_solve(self, v, out=None):
        """``(D + U)^-1 v`` (backwards)."""
        v = np.ascontiguousarray(v, dtype=np.float64)
        out = np.empty(self.n) if out is None else out
        self._sweep(lambda mine, me: _upper_solve(*self._arrays, self._diag, self._seg, mine, self._need_upper,
                                                  self._marker, me, v, out), forward=False)
        return out

    def lower_solve(self, v, out=None):
        """``(D + L)^-1 v`` (forwards)."""
        v = np.ascontiguousarray(v, dtype=np.float64)
        out = np.empty(self.n) if out is None else out
        self._sweep(lambda mine, me: _lower_solve(*self._arrays, self._diag, self._seg, mine, self._need_lower,
                                                  self._marker, me, v, out), forward=True)
        return out

    def lower_product(self, v, out=None):
        """``(D + L) v``."""
        v = np.ascontiguousarray(v, dtype=np.float64)
        out = np.empty(self.n) if out is None else out
        self._map(lambda r0, r1: _lower_product(*self._arrays, self._diag, r0, r1, v, out))
        return out

    def diagonal_product(self, v, out=None):
        """``D v``."""
        return np.multiply(self._diagonal, np.asarray(v, dtype=np.float64), out=out)

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
