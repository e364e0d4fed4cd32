"""Wavefront of the SSOR sweeps: threads that share one sweep wait for the rows they read (3.5.4).

The rows fall into stripes (e.g. a camera's tile rows), the stripes into
segments of at most :data:`SEGMENT_ROWS` rows, and segment ``s`` of a
stripe goes to thread ``stripe % threads``. A thread publishes its progress
(an atomic store) after each segment and, before one, waits (atomic loads,
a spin with the CPU's pause) until every other thread has finished the rows
the segment reads (:func:`_segment_needs`, found once). Used by the compiled
sweeps of :mod:`workers.depth._ssor`.
"""

from __future__ import annotations

import platform
import sys

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["SEGMENT_ROWS"]


#: Rows of a wavefront segment: a thread publishes its progress after each segment and
#: checks the other threads' before one. On the thesis-scale system (stripes of one 8-pixel
#: tile row) 32 to 128 rows take the same times (43 to 48 ms for both passes on two threads,
#: against 70 to 74 ms on one); 512 rows are slower.
SEGMENT_ROWS = 64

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
