"""Compiled kernels of the equations tasks: normal-equation products of fixed-width row blocks,
thesis (3.18)-(3.19).

:func:`workers.depth.normal.normal_block` reduces a camera's equation rows
(:class:`workers.depth.rows.EquationBlock`: dense ``(n_rows, k)`` column
and value arrays) to ``A^T A`` and ``A^T b``. Through scipy that is five
passes with their temporaries (the CSR of ``A``, its transpose, the
product's size pass, the product, the index sort). Here it is two compiled
kernels (numba, GIL released):

* :func:`block_entries` maps a block's camera-local pixel entries to the
  columns of the layout, straight into the row-major arrays of ``A``, each
  row's columns in increasing order;
* :func:`gram` (:func:`gram_consume`, which lets the rows go half way) forms
  ``A^T A`` (canonical CSR: sorted columns, exact zeros dropped) and
  ``A^T b`` from them.

:func:`gram` is Gustavson's row-by-row product (scipy's ``csr_matmat`` on
``A.T.tocsr()`` and ``A``) for the upper triangle only: per column ``i`` of
``A`` its rows from the entry of ``i`` on (the rows' columns increase), each
entry's products summed in scipy's order (row order), written compactly; the
lower triangle is then mirrored in place (entry ``(k, i)`` is ``(i, k)``:
``v_ri v_rk`` summed in the same row order is the same number). About half the
products of the full product and half its output before the mirror. So the
results are bit-identical to ``(A.T @ A).sort_indices()`` and ``A.T @ b``
(``csr_matvec``) when no row names a column twice; otherwise the products of
one row's repeated column are summed in another order (equal to rounding;
``A^T b`` stays bit-identical). The result is exactly symmetric; :func:`mirror` also
completes the depth task's sum of upper triangles (:mod:`workers.depth.reduction`).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["block_entries", "empty", "unsigned", "gram", "gram_consume", "mirror"]


@numba.njit(nogil=True, cache=True)
def _block_entries(cols, cams, vals, pixel_pos, slot_offset, slot_size, bigmap, G, V, e0, rowptr, r0):  # pragma: no cover
    n = cols.shape[0]
    kp = pixel_pos.size
    e = e0
    for r in range(n):
        rs = e
        for t in range(kp):
            c = pixel_pos[t]
            s = cams[r, c]
            if cols[r, c] < 0 or cols[r, c] >= slot_size[s]:
                return r * cols.shape[1] + c, e
            g = bigmap[slot_offset[s] + cols[r, c]]
            if g < 0:
                return r * cols.shape[1] + c, e
            if vals[r, c] != 0:
                x, y = g, vals[r, c]
                d = e - 1
                while d >= rs and G[d] > x:  # the row's columns in increasing order (stable)
                    G[d + 1] = G[d]
                    V[d + 1] = V[d]
                    d -= 1
                G[d + 1] = x
                V[d + 1] = y
                e += 1
        rowptr[r0 + r + 1] = e
    return -1, e


def block_entries(cols, cams, vals, pixel_pos, slot_offset, slot_size, bigmap, G, V, e0, rowptr, r0):
    """Write a block's non-zero pixel entries as layout columns into ``G``, ``V`` from entry ``e0``, row by row,
    each row's columns in increasing order (stable: repeated columns keep their order).

    Zero entries (the padding of lower-order surface rows, the nearest-pixel
    rows' weights 0) add nothing to ``A^T A`` or ``A^T b`` (a sum that ends
    at 0 is dropped either way) and are left out; they are still checked.

    Parameters
    ----------
    cols : (n, k) int32
        Camera-local row-major pixels (the entries at ``pixel_pos``).
    cams : (n, k) int8
        Camera slot of every entry.
    vals : (n, k) float64
    pixel_pos : (kp,) int64
        Positions ``0 .. k - 1`` of the entries to write.
    slot_offset, slot_size : (n_slots,) int64
        Offset and length of each slot's index map in ``bigmap``.
    bigmap : (sum of the slots' pixel counts,) int32 or int64
        The slots' index maps one after the other: layout column or -1.
    G : (>= e0 + n * kp,) int32 or int64, V : same length, float64
        Written from ``e0``.
    e0 : int
    rowptr : (>= r0 + n + 1,) int64
        ``rowptr[r0 + r + 1]`` is set to the end of row ``r``'s entries.
    r0 : int

    Returns
    -------
    bad : int
        -1, or the flat position ``r * k + c`` of the first entry on a pixel
        that is not an unknown or outside its image (then ``G``, ``V`` are partly written).
    end : int
        Entries written up to here.
    """
    bad, end = _block_entries(cols, cams, vals, np.asarray(pixel_pos, np.int64), np.asarray(slot_offset, np.int64),
                              np.asarray(slot_size, np.int64), bigmap, G, V, int(e0), rowptr, int(r0))
    return int(bad), int(end)


@numba.njit(nogil=True, cache=True)
def _empty(n, like):  # pragma: no cover - compiled
    return np.empty(n, like.dtype)


def empty(n, dtype):
    """``np.empty(n, dtype)`` from numba's allocator (plain ``malloc``).

    numpy advises the kernel to back large arrays with transparent huge
    pages; on a long-running machine whose memory is fragmented, the first
    touch of those pages stalls (compaction; at scale 1 a fresh
    process' first product 1.55 s instead of 1.1 s). The kernels' large
    buffers come from here.
    """
    return _empty(int(n), np.empty(0, dtype))


def unsigned(a):
    """``a`` (an int32 or int64 index array) viewed as the unsigned type of its width (no copy).

    numba adds a negative-index wraparound to every access through a signed
    index; kernels that index through these views (and keep their offsets
    unsigned) go without it: 1.3 to 1.8 times faster inner loops here.
    """
    return a.view(np.uint32 if a.dtype.itemsize == 4 else np.uint64)


@numba.njit(nogil=True, cache=True)
def _column_counts(rowptr, G, V, n_cols):  # pragma: no cover - compiled
    # colptr of the transpose (zero entries add nothing and are left out), its longest column, the longest
    # row, and whether every row's columns increase
    colptr = np.zeros(n_cols + 1, np.int64)
    lmax = 0
    ordered = True
    for r in range(rowptr.size - 1):
        e0, e1 = rowptr[r], rowptr[r + 1]
        lmax = max(lmax, e1 - e0)
        for e in range(e0, e1):
            if V[e] != 0:
                colptr[G[e] + 1] += 1
            if e > e0 and G[e] < G[e - 1]:
                ordered = False
    widest = 0
    for i in range(n_cols):
        widest = max(widest, colptr[i + 1])
        colptr[i + 1] += colptr[i]
    return colptr, widest, lmax, ordered


@numba.njit(nogil=True, cache=True)
def _transpose(rowptr, G, V, b, colptr, crow, bits, Atb):  # pragma: no cover - compiled
    # per column its entries in row order (within a row in entry order, as csr_tocsc), each packed as
    # (entry << 2 bits) | (offset in its row << bits) | (row length - 1): its value and row without rowptr.
    # A^T b on the way: every column's products summed in row order from 0, as csr_matvec on A^T
    fill = colptr[:-1].copy()
    Atb[:] = 0.0
    for r in range(rowptr.size - 1):
        e0, e1 = rowptr[r], rowptr[r + 1]
        tail = e1 - e0 - 1
        br = b[r]
        for e in range(e0, e1):
            w = V[e]
            if w != 0:
                g = G[e]
                p = fill[g]
                crow[p] = (e << (2 * bits)) | ((e - e0) << bits) | tail
                fill[g] = p + 1
                Atb[g] += w * br
    return fill


@numba.njit(nogil=True, cache=True)
def _upper(G, V, n_cols, colptr, crow, bits, sorted_rows, lower, uptr, indices, data, touched):  # pragma: no cover
    # Gustavson's row-by-row product for the upper triangle (columns k >= i) of every row i of A^T A, written
    # compactly from entry 0 (row i at uptr[i]); lower[k] counts the entries (i, k), i < k, that row k mirrors.
    # G, colptr, crow come as unsigned views and every index below is unsigned: numba then adds no
    # negative-index wraparound to the inner loop's accesses (1.3x at thesis scale, the same numbers)
    one = np.uint64(1)
    m1 = (one << bits) - one
    shift = np.uint64(2) * bits
    sums = np.zeros(n_cols)
    mark = np.full(n_cols, n_cols, np.uint64)  # (no row is n_cols)
    lower[:] = 0
    uptr[0] = 0
    nz = 0
    for i0 in range(n_cols):
        i = np.uint64(i0)
        t = 0
        for p in range(colptr[i], colptr[i + one]):
            q = np.uint64(crow[p])
            e = q >> shift
            e0 = e - ((q >> bits) & m1)
            end = e0 + (q & m1) + one
            v = V[e]
            start = e0
            if sorted_rows:  # the row's columns >= i: from the first occurrence of i on
                while e > e0 and G[e - one] == i:
                    e -= one
                start = e
            for f in range(start, end):  # (a zero entry adds 0 to its sum: no change, or a sum 0 dropped below)
                k = np.uint64(G[f])
                if k < i:  # (unsorted rows only)
                    continue
                if mark[k] != i:  # first contribution: 0 + v w
                    mark[k] = i
                    sums[k] = v * V[f]
                    touched[t] = k
                    t += 1
                else:
                    sums[k] += v * V[f]
        for a in range(1, t):  # insertion sort of the row's columns (a dozen, partly ordered)
            x = touched[a]
            c = a - 1
            while c >= 0 and touched[c] > x:
                touched[c + 1] = touched[c]
                c -= 1
            touched[c + 1] = x
        for q in range(t):
            k = touched[q]
            s = sums[k]
            if s != 0:
                indices[nz] = k
                data[nz] = s
                nz += 1
                if k != i:
                    lower[k] += 1
        uptr[i + one] = nz
    return nz


def _check_rows(rowptr, G, V, b, n_cols):
    rowptr = np.ascontiguousarray(rowptr, np.int64)
    if rowptr.ndim != 1 or rowptr.size < 1 or rowptr[0] != 0:
        raise ValueError(f"rowptr must be (n_rows + 1,) starting at 0, got shape {rowptr.shape}")
    if G.shape != V.shape or G.ndim != 1 or int(rowptr[-1]) != G.size:
        raise ValueError(f"G and V must be (nnz,) with nnz = rowptr[-1] = {int(rowptr[-1])}, got {G.shape}, {V.shape}")
    if b.shape != (rowptr.size - 1,):
        raise ValueError(f"b must have shape ({rowptr.size - 1},), got {b.shape}")
    if G.size and (int(G.min()) < 0 or int(G.max()) >= n_cols):
        raise ValueError(f"G must hold columns in [0, {n_cols}), got [{int(G.min())}, {int(G.max())}]")
    if G.dtype not in (np.int32, np.int64):
        raise ValueError(f"G must be int32 or int64, got {G.dtype}")
    return rowptr, np.ascontiguousarray(G), np.ascontiguousarray(V, np.float64), np.ascontiguousarray(b, np.float64)


def gram(rowptr, G, V, b, n_cols):
    """``A^T A`` and ``A^T b`` of the row-major sparse ``A`` (rows ``rowptr``, columns ``G``, values ``V``).

    Equal to scipy's ``A.T.tocsr() @ A`` (with ``sort_indices``) and
    ``A.T.tocsr() @ b`` to rounding, bit for bit when no row names a column
    twice (module docstring).

    Parameters
    ----------
    rowptr : (n_rows + 1,) int64
    G : (nnz,) int32 or int64
        Columns ``< n_cols``; duplicates within a row are allowed (summed).
        Rows whose columns increase are the fast case.
    V : (nnz,) float64
    b : (n_rows,) float64
    n_cols : int

    Returns
    -------
    indptr : (n_cols + 1,) int64
    indices : (nnz_out,) dtype of ``G``
    data : (nnz_out,) float64
        ``A^T A`` as CSR with sorted columns and no zeros, exactly symmetric
        (views of arrays allocated at a bound; their untouched pages take no memory).
    Atb : (n_cols,) float64
    """
    return gram_consume([rowptr, G, V, b], n_cols)


def gram_consume(rows, n_cols, *, upper=False):
    """:func:`gram` of ``rows = [rowptr, G, V, b]``, a list emptied once the rows are read.

    After the upper triangle is formed the list is cleared, so the caller
    that holds no other reference to the rows frees them (about 12 bytes per
    entry of ``A``) before the mirrored lower triangle fills the output.
    With ``upper`` the result is the upper triangle only (columns >= row,
    about half the entries; :func:`mirror` completes it).
    """
    n_cols = int(n_cols)
    rowptr, G, V, b = _check_rows(*rows, n_cols)
    colptr, widest, lmax, sorted_rows = _column_counts(rowptr, G, V, n_cols)
    bits = max(1, int(lmax - 1).bit_length())
    crow = empty(int(colptr[-1]), np.int32 if (max(G.size, 1) << (2 * bits)) < 2**31 else np.int64)
    Atb = empty(n_cols, np.float64)
    lower = _transpose(rowptr, G, V, b, colptr, crow, bits, Atb)
    lengths = np.diff(rowptr)
    bound = int(min(int(np.dot(lengths, lengths)), n_cols * n_cols))  # every entry of the product has a product
    indices = empty(bound, G.dtype)  # pages past the final entry count are never touched (no memory)
    data = empty(bound, np.float64)
    uptr = empty(n_cols + 1, np.int64)
    touched = np.empty(max(1, min(n_cols, int(widest) * int(lmax))), np.uint64)
    nz = _upper(unsigned(G), V, n_cols, unsigned(colptr), unsigned(crow), np.uint64(bits), bool(sorted_rows),
                lower, uptr, indices, data, touched)
    del crow, touched, rowptr, G, V, b, lengths
    rows.clear()
    if upper:
        return uptr, indices[:nz], data[:nz], Atb
    # (the product counted the lower parts; one thread: the equations tasks run side by side)
    indptr, total = mirror(uptr, indices, data, n_cols, threads=1, lower=lower, out=colptr)
    return indptr, indices[:total], data[:total], Atb


@numba.njit(nogil=True, cache=True)
def _lower_counts(indptr, indices, n_cols):  # pragma: no cover - compiled
    # per row k the entries (i, k), i < k, of an upper triangle: the entries its mirror gets in front
    lower = np.zeros(n_cols, np.int64)
    for i in range(n_cols):
        for q in range(indptr[i], indptr[i + 1]):
            if indices[q] != i:
                lower[indices[q]] += 1
    return lower


@numba.njit(nogil=True, cache=True)
def _mirror_move(uptr, indices, data, lower, indptr, n_cols):  # pragma: no cover - compiled
    # the rows' places in the full matrix (indptr) and the upper parts moved there, back to front (a row's
    # target is at or after it); returns where each row's upper part starts now
    indptr[0] = 0
    for i in range(n_cols):
        indptr[i + 1] = indptr[i] + lower[i] + (uptr[i + 1] - uptr[i])
    ustart = np.empty(n_cols, np.int64)
    for i in range(n_cols - 1, -1, -1):
        a = uptr[i]
        m = uptr[i + 1] - a
        d = indptr[i + 1] - m
        for q in range(m - 1, -1, -1):
            indices[d + q] = indices[a + q]
            data[d + q] = data[a + q]
        ustart[i] = d
    return ustart


@numba.njit(nogil=True, cache=True)
def _mirror_fill(indices, data, indptr, ustart, n_cols, k0, k1):  # pragma: no cover - compiled
    # the lower parts of rows k0:k1: entry (k, j), j < k, is the upper entry (j, k); rows j in order, so each
    # row's lower part comes out sorted. Reads only upper parts, writes only lower parts: threads on
    # disjoint row ranges do not meet
    pos = indptr[k0:k1].copy()
    for j in range(n_cols):
        for q in range(ustart[j], indptr[j + 1]):
            k = indices[q]
            if k != j and k0 <= k < k1:
                c = pos[k - k0]
                indices[c] = j
                data[c] = data[q]
                pos[k - k0] = c + 1


def mirror(indptr, indices, data, n_cols, *, threads=2, lower=None, out=None):
    """The symmetric CSR whose upper triangle (with the diagonal) is ``indptr, indices, data``, in place.

    ``indices`` and ``data`` are arrays whose first ``indptr[-1]`` entries
    hold the upper triangle's rows (sorted columns ``>= row``) and that have
    room for the whole matrix; they are overwritten with its rows (sorted,
    each entry ``(k, i)`` the same number as ``(i, k)``). The lower parts are
    filled by ``threads`` threads, each for a range of rows (every thread
    reads the whole triangle; the writes, scattered, are the cost). ``lower``
    (int64, per row its entries left of the diagonal) is counted when not
    given; ``out`` (int64, ``n_cols + 1``) receives the new ``indptr``.
    Returns the new ``indptr`` and the entry count.
    """
    indptr = np.ascontiguousarray(indptr, np.int64)
    n_cols = int(n_cols)
    if indptr.shape != (n_cols + 1,):
        raise ValueError(f"indptr must have shape ({n_cols + 1},), got {indptr.shape}")
    if lower is None:
        lower = _lower_counts(indptr, indices, n_cols)
    total = int(indptr[-1]) + int(lower.sum())
    if indices.size < total or data.size < total:
        raise ValueError(f"indices and data must have room for {total} entries, got {indices.size}, {data.size}")
    out = np.empty(n_cols + 1, np.int64) if out is None else out
    ustart = _mirror_move(indptr, indices, data, lower, out, n_cols)
    cum = np.cumsum(lower)
    cuts = [0, *(int(np.searchsorted(cum, cum[-1] * t / threads)) for t in range(1, threads)), n_cols] \
        if n_cols and threads > 1 else [0, n_cols]
    ranges = [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]
    if len(ranges) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(len(ranges)) as pool:
            list(pool.map(lambda r: _mirror_fill(indices, data, out, ustart, n_cols, r[0], r[1]), ranges))
    else:
        _mirror_fill(indices, data, out, ustart, n_cols, 0, n_cols)
    return out, total
