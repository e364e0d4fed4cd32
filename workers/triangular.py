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
SSOR-CG into three passes per block. With one block, ``stripes`` let several
threads share the one sweep as a wavefront (the same results, bit for bit):
each waits, segment by segment, for the rows the others still owe it.
"""

from __future__ import annotations

import platform
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
import scipy.sparse as sp
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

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


# --------------------------------------------------------------------------------------
# wavefront: threads that share one sweep wait for the rows they read (atomics below)
# --------------------------------------------------------------------------------------

#: Rows of a wavefront segment: a thread publishes its progress after each segment and
#: checks the other threads' before one. On the thesis-scale system of iteration 1 (stripes
#: of one 8-pixel tile row), 32 to 128 rows gave the same times (43 to 48 ms for both passes
#: on two threads, against 70 to 74 ms on one), 512 rows were slower.
SEGMENT_ROWS = 64

#: Row parts of the passes without a sweep (products, CG's vector update) with stripes: two threads
#: run them when the wavefront has two or more.
_ROW_PARTS = 2

#: Spins on a busy thread's progress before a waiting thread yields its core (sched_yield):
#: only an oversubscribed machine gets there.
_SPINS = 4096
_X86 = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")
_YIELD = sys.platform != "win32"  # sched_yield is POSIX


@intrinsic
def _load_acquire(typingctx, array, index):  # pragma: no cover - compiled
    """``array[index]`` read atomically (acquire): the loop that waits on it cannot hoist it."""
    sig = array.dtype(array, index)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        return builder.load_atomic(ptr, ordering="acquire", align=aryty.dtype.bitwidth // 8)

    return sig, codegen


@intrinsic
def _store_release(typingctx, array, index, value):  # pragma: no cover - compiled
    """``array[index] = value`` atomically (release): every write before it is seen before it."""
    sig = types.void(array, index, value)

    def codegen(context, builder, signature, args):
        aryty, _, valty = signature.args
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        v = context.cast(builder, args[2], valty, aryty.dtype)
        builder.store_atomic(v, ptr, ordering="release", align=aryty.dtype.bitwidth // 8)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _relax(typingctx, spins):  # pragma: no cover - compiled
    """A spin-wait step: the CPU's pause (x86), and from ``_SPINS`` spins on ``sched_yield`` (POSIX)."""
    sig = types.void(spins)

    def codegen(context, builder, signature, args):
        many = builder.icmp_signed(">=", args[0], ir.Constant(args[0].type, _SPINS))
        with builder.if_else(many) as (then, otherwise):
            with then:
                if _YIELD:
                    yield_ = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(32), []),
                                                            "sched_yield")
                    builder.call(yield_, [])
            with otherwise:
                if _X86:
                    pause = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), []),
                                                           "llvm.x86.sse2.pause")
                    builder.call(pause, [])
        return context.get_dummy_value()

    return sig, codegen


@numba.njit(nogil=True, cache=True)
def _segment_needs(indptr, indices, diag, seg, owner, threads):  # pragma: no cover - compiled
    """Per segment and thread ``w``: the last row of ``w`` below the segment's rows that they read
    (forward sweeps; -1 if none), and the first above (backward sweeps; ``n`` if none).

    Each row's columns are sorted: the nearest other-thread columns on either side of its
    diagonal are found by scanning outwards, stopping once every other thread has one.
    """
    nseg = owner.size
    n = seg[nseg]
    row_owner = np.empty(n, np.uint8)
    for s in range(nseg):
        for i in range(seg[s], seg[s + 1]):
            row_owner[i] = owner[s]
    lower = np.full((nseg, threads), -1, np.int64)
    upper = np.full((nseg, threads), n, np.int64)
    found = np.zeros(threads, np.uint8)
    for s in range(nseg):
        me = owner[s]
        for i in range(seg[s], seg[s + 1]):
            a, d, e = np.int64(indptr[i]), np.int64(diag[i]), np.int64(indptr[i + 1])
            found[:] = 0
            left = threads - 1
            k = d - 1
            while k >= a and left > 0:  # below the diagonal, nearest first
                j = np.int64(indices[k])
                w = row_owner[j]
                if w != me and found[w] == 0:
                    found[w] = 1
                    left -= 1
                    if j > lower[s, w]:
                        lower[s, w] = j
                k -= 1
            found[:] = 0
            left = threads - 1
            k = d + 1 if d < e and np.int64(indices[d]) == i else d
            while k < e and left > 0:  # above it
                j = np.int64(indices[k])
                w = row_owner[j]
                if w != me and found[w] == 0:
                    found[w] = 1
                    left -= 1
                    if j < upper[s, w]:
                        upper[s, w] = j
                k += 1
    return lower, upper


@numba.njit(nogil=True, cache=True)
def _progress(marker):  # pragma: no cover - compiled
    """Every thread's published progress, read once."""
    seen = np.empty(marker.size, np.int64)
    for w in range(marker.size):
        seen[w] = _load_acquire(marker, w)
    return seen


@numba.njit(nogil=True, cache=True)
def _wait(marker, me, need, s, seen, forward):  # pragma: no cover - compiled
    """Until every other thread ``w`` has finished the rows segment ``s`` reads from it.

    Forwards, ``w``'s rows below ``marker[w]`` are done and ``need[s, w]`` is the last one read;
    backwards, its rows from ``marker[w]`` on, and ``need[s, w]`` the first one read.
    """
    for w in range(marker.size):
        if w != me:
            spins = 0
            while (seen[w] <= need[s, w]) if forward else (seen[w] > need[s, w]):
                _relax(spins)
                spins += 1
                seen[w] = _load_acquire(marker, w)


@numba.njit(nogil=True, cache=True)
def _lower_solve(indptr, indices, data, start, diag, skip, seg, mine, need, marker, me, b, out):  # pragma: no cover - compiled
    """``out = (D + L)^-1 b`` on the segments ``mine`` (forwards); empty and ``skip`` rows give 0."""
    seen = _progress(marker)
    for m in range(mine.size):
        sg = mine[m]
        _wait(marker, me, need, sg, seen, True)
        for i in range(seg[sg], seg[sg + 1]):
            if skip[i] or indptr[i] == indptr[i + 1]:
                out[i] = 0.0
                continue
            s = b[i]
            for k in range(start[i], diag[i]):
                s -= data[k] * out[indices[k]]
            out[i] = s / data[diag[i]]
        _store_release(marker, me, seg[sg + 1])
    _store_release(marker, me, seg[seg.size - 1])


@numba.njit(nogil=True, cache=True)
def _upper_solve(indptr, indices, data, diag, end, skip, seg, mine, need, marker, me, b, out):  # pragma: no cover - compiled
    """``out = (D + U)^-1 b`` on the segments ``mine`` (backwards); empty and ``skip`` rows give 0."""
    seen = _progress(marker)
    for m in range(mine.size - 1, -1, -1):
        sg = mine[m]
        _wait(marker, me, need, sg, seen, False)
        for i in range(seg[sg + 1] - 1, seg[sg] - 1, -1):
            if skip[i] or indptr[i] == indptr[i + 1]:
                out[i] = 0.0
                continue
            s = b[i]
            for k in range(diag[i] + _ONE, end[i]):
                s -= data[k] * out[indices[k]]
            out[i] = s / data[diag[i]]
        _store_release(marker, me, seg[sg])
    _store_release(marker, me, seg[0])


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
def _cg_upper(indptr, indices, data, diag, end, skip, seg, mine, need, marker, me, z, beta, corr, p, t):  # pragma: no cover - compiled
    """CG's new direction and ``t = (D + U)^-1 p`` on the segments ``mine``, in one backward pass.

    ``p = z + beta p`` on the rows outside the exact block (``skip`` 1, whose
    ``p`` the caller updates); the rows the exact block touches (``skip`` 2)
    take ``corr``, its coupling, off. Exact and empty rows give ``t = 0``.
    """
    seen = _progress(marker)
    for m in range(mine.size - 1, -1, -1):
        sg = mine[m]
        _wait(marker, me, need, sg, seen, False)
        for i in range(seg[sg + 1] - 1, seg[sg] - 1, -1):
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
        _store_release(marker, me, seg[sg])
    _store_release(marker, me, seg[0])


@numba.njit(nogil=True, cache=True)
def _cg_lower(indptr, indices, data, start, diag, end, skip, seg, mine, need, marker, me, p, t, u, q, partial):  # pragma: no cover - compiled
    """``q = t + (D + L)^-1 (p - D t + O t)`` on the segments ``mine`` in one forward pass; ``p . q`` of
    each segment's rows into ``partial``.

    ``u`` receives the triangular solve; exact (``skip`` 1) and empty rows
    give ``u = 0`` and are left out of ``q`` and of the sum (``t`` must be 0
    on the exact block here).
    """
    seen = _progress(marker)
    for m in range(mine.size):
        sg = mine[m]
        _wait(marker, me, need, sg, seen, True)
        pq = 0.0
        for i in range(seg[sg], seg[sg + 1]):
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
        partial[sg] = pq
        _store_release(marker, me, seg[sg + 1])
    _store_release(marker, me, seg[seg.size - 1])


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


def _parts(indptr, parts):
    """Row ranges of ``parts`` contiguous parts of about equal entries."""
    n = indptr.size - 1
    cuts = np.searchsorted(indptr, np.linspace(0, indptr[-1], parts + 1)[1:-1]) if parts > 1 and n > 1 else []
    edges = sorted({0, n, *(int(c) for c in cuts)})
    return list(zip(edges[:-1], edges[1:]))


def _segments(stripes, n, threads):
    """Segment bounds (at most :data:`SEGMENT_ROWS` rows, within a stripe) and each segment's thread."""
    stripes = np.asarray(stripes)
    if stripes.ndim != 1 or not np.issubdtype(stripes.dtype, np.integer):
        raise ValueError(f"stripes must be a 1-D array of row indices, got {stripes.dtype} shape {stripes.shape}")
    if stripes.size and (stripes[0] < 0 or stripes[-1] > n or np.any(np.diff(stripes) <= 0)):
        raise ValueError(f"stripes must increase strictly within [0, {n}], got {stripes[:8]!r} ...")
    edges = np.unique(np.concatenate([[0, n], stripes.astype(np.int64)]))
    counts = -(-np.diff(edges) // SEGMENT_ROWS)  # segments a stripe
    first = np.repeat(edges[:-1], counts)
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    seg = np.append(first + within * SEGMENT_ROWS, n).astype(np.int64)
    owner = (np.repeat(np.arange(counts.size), counts) % threads).astype(np.uint8)
    return seg, owner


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

    With one block, ``stripes`` and ``threads`` share each sweep out as a
    *wavefront*: the rows fall into stripes (consecutive ranges, e.g. a
    camera's tile rows, :meth:`workers.depth_system.UnknownLayout.tile_rows`),
    stripe ``s`` goes to thread ``s % threads``, and a thread starts a segment
    of :data:`SEGMENT_ROWS` rows only once the other threads have finished
    every row it reads (its entries' columns, found once here). Each row is
    computed as in the plain sweep, so the results do not depend on
    ``threads`` (nor on timing): they are the global SSOR's, except that
    ``p . q`` is summed per segment. A sweep is bound by its row loops (about
    20 entries a row, one running sum each; as fast as a product over the same
    rows), not by memory bandwidth: on the thesis-scale system two threads
    take both passes of an iteration in 43 to 48 ms instead of 70 to 74 ms.

    Parameters
    ----------
    M : (n, n) scipy.sparse matrix
        Symmetric positive semi-definite; every row with entries has a diagonal entry.
    blocks : int, optional
        Contiguous thread blocks, about equal in entries. Results depend on
        ``blocks`` (not on timing).
    stripes : (k,) int array, optional
        First rows of the wavefront's stripes, increasing, in ``[0, n]``
        (0 and ``n`` implied); needs ``blocks=1``. Results depend on them.
    threads : int, optional
        Threads of the wavefront (with ``stripes``). Results do not depend on it.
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

    def __init__(self, M, *, blocks=1, stripes=None, threads=1, exact=None, exact_shift=1e-6,
                 sweep_dtype=np.float64):
        if int(blocks) < 1:
            raise ValueError(f"blocks must be >= 1, got {blocks!r}")
        if not (isinstance(threads, (int, np.integer)) and 1 <= threads <= 64):
            raise ValueError(f"threads must be an integer in [1, 64], got {threads!r}")
        if threads > 1 and stripes is None:
            raise ValueError("threads > 1 shares the sweep by stripes: give stripes")
        if stripes is not None and int(blocks) != 1:
            raise ValueError(f"stripes share the one global sweep: they need blocks=1, got blocks={blocks!r}")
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
        self.bounds = _parts(M.indptr, blocks)
        edges = [0] + [b for _, b in self.bounds]
        if stripes is None:  # one segment a block, no waiting (one progress slot, never read)
            self._seg = np.asarray(edges, np.int64)
            self._lanes = [(np.array([b], np.int64), 0) for b in range(len(self.bounds))]
            owner = np.zeros(len(self.bounds), np.uint8)
            wave = 1
        else:
            self._seg, owner = _segments(stripes, n, int(threads))
            wave = int(threads)
            self._lanes = [(np.flatnonzero(owner == w).astype(np.int64), w) for w in range(wave)]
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
        if wave > 1:
            self._need_lower, self._need_upper = _segment_needs(self._arrays[0], self._arrays[1], self._diag, self._seg,
                                                                 owner, wave)
        else:
            self._need_lower = np.full((owner.size, 1), -1, np.int64)
            self._need_upper = np.full((owner.size, 1), n, np.int64)
        self._marker = np.zeros(wave, np.int64)  # each thread's progress in the sweep (the kernels' atomics)
        self._active = wave
        self._striped = stripes is not None
        # the row-wise passes (products, CG's vector update) in _ROW_PARTS parts of about equal entries
        # with stripes, however many threads run them, so that their sums do not depend on the threads
        self._parts = _parts(M.indptr, _ROW_PARTS) if self._striped else self.bounds
        self._all_segments = np.arange(owner.size, dtype=np.int64)
        self._partial = np.zeros(owner.size)  # p . q of each segment
        lanes = max(len(self._lanes), len(self.bounds), len(self._parts) if wave > 1 else 1)
        self._pool = ThreadPoolExecutor(lanes) if lanes > 1 else None
        if self._pool is not None:  # every thread started now: a lane of a wavefront must never wait for a
            started = threading.Barrier(lanes)  # thread that cannot start (it would wait for ever)
            list(self._pool.map(lambda _: started.wait(timeout=60), range(lanes)))

    @property
    def nbytes(self) -> int:
        """Bytes kept besides ``M`` (offsets, a single-precision copy, the exact block's rows and factor, the
        wavefront's segments)."""
        b = self._start.nbytes + self._diag.nbytes + self._end.nbytes + self._skip.nbytes + self._flags.nbytes
        if self._striped:  # the wavefront's segment tables
            b += sum(a.nbytes for a in (self._seg, self._need_lower, self._need_upper, self._partial,
                                        self._all_segments))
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

    def _map(self, run):
        """``run(r0, r1)`` over the row parts (the thread blocks; the wavefront's ``threads`` parts, on one
        thread one after the other when :attr:`active_threads` is 1), in order."""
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
        """``run(segments, thread)`` in each lane (a thread block, or a thread of the wavefront)."""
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
        seg, marker = self._seg, self._marker
        self._sweep(lambda mine, me: _cg_upper(indptr, indices, data, self._diag, self._end, self._flags, seg, mine,
                                               self._need_upper, marker, me, z, beta, corr, p, t), forward=False)
        self._sweep(lambda mine, me: _cg_lower(indptr, indices, data, self._start, self._diag, self._end, self._skip,
                                               seg, mine, self._need_lower, marker, me, p, t, u, q, self._partial),
                    forward=True)
        pq = float(self._partial.sum())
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
        self._sweep(lambda mine, me: _upper_solve(*self._arrays, self._diag, self._end, self._skip, self._seg, mine,
                                                  self._need_upper, self._marker, me, v, out), forward=False)
        if self.exact.size:
            out[self.exact] = x_exact
        return out

    def lower_solve(self, v, out=None):
        """``(D + L)^-1 v`` (the thread blocks forwards, then the exact block)."""
        v = np.ascontiguousarray(v, dtype=np.float64)
        out = np.empty(self.n) if out is None else out
        self._sweep(lambda mine, me: _lower_solve(*self._arrays, self._start, self._diag, self._skip, self._seg, mine,
                                                  self._need_lower, self._marker, me, v, out), forward=True)
        if self.exact.size:  # out is 0 on the exact block here
            out[self.exact] = self._lu.solve(v[self.exact] - self._exact_rows @ out)
        return out

    def lower_product(self, v, out=None):
        """``(D + L) v``."""
        v = np.ascontiguousarray(v, dtype=np.float64)
        out = np.empty(self.n) if out is None else out
        vz = self._without_exact(v)
        self._map(lambda r0, r1: _lower_product(*self._arrays, self._start, self._diag, self._skip, r0, r1, vz, out))
        if self.exact.size:
            out[self.exact] = self._exact_rows @ v + self._shift * v[self.exact]
        return out

    def coupling_product(self, v, out=None):
        """``O v``: the entries between different thread blocks (0 with one block)."""
        v = np.ascontiguousarray(v, dtype=np.float64)
        out = np.empty(self.n) if out is None else out
        vz = self._without_exact(v)
        self._map(lambda r0, r1: _coupling_product(*self._arrays, self._start, self._end, self._skip, r0, r1, vz, out))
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
