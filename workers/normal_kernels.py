"""Compiled kernels of the equations tasks: normal-equation products of fixed-width row blocks,
thesis (3.18)-(3.19), and the bilinear weights of the projective and data rows (3.5.2).

:func:`workers.depth_system.normal_block` reduces a camera's equation rows
(:class:`workers.depth_system.EquationBlock`: dense ``(n_rows, k)`` column
and value arrays) to ``A^T A`` and ``A^T b``. Through scipy that is five
passes with their temporaries (the CSR of ``A``, its transpose, the
product's size pass, the product, the index sort). Here it is two compiled
kernels (numba, GIL released):

* :func:`block_entries` maps a block's camera-local pixel entries to the
  columns of the layout, straight into the row-major arrays of ``A``;
* :func:`gram` forms ``A^T A`` (canonical CSR: sorted columns, exact zeros
  dropped) and ``A^T b`` from them.

:func:`gram` performs the arithmetic of scipy's ``csr_matmat`` on
``A.T.tocsr()`` and ``A`` (Gustavson's row-by-row product; each entry's
products summed in the same order) and of ``csr_matvec``, so the results are
bit-identical to ``(A.T @ A).sort_indices()`` and ``A.T @ b``. :func:`bilinear`
is :func:`workers.depth_system._bilinear` in one pass (the same numbers).
:func:`merge_rows` sums the cameras' blocks into the system's band of rows
(the depth task's reduction) the way scipy's chained CSR additions do, but
straight into the result's arrays.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["block_entries", "gram", "bilinear", "merge_rows"]


@numba.njit(nogil=True, cache=True)
def _block_entries(cols, cams, vals, pixel_pos, slot_offset, slot_size, bigmap, G, V, e0, rowptr, r0):  # pragma: no cover
    n = cols.shape[0]
    kp = pixel_pos.size
    e = e0
    for r in range(n):
        for t in range(kp):
            c = pixel_pos[t]
            s = cams[r, c]
            if cols[r, c] < 0 or cols[r, c] >= slot_size[s]:
                return r * cols.shape[1] + c, e
            g = bigmap[slot_offset[s] + cols[r, c]]
            if g < 0:
                return r * cols.shape[1] + c, e
            if vals[r, c] != 0:
                G[e] = g
                V[e] = vals[r, c]
                e += 1
        rowptr[r0 + r + 1] = e
    return -1, e


def block_entries(cols, cams, vals, pixel_pos, slot_offset, slot_size, bigmap, G, V, e0, rowptr, r0):
    """Write a block's non-zero pixel entries as layout columns into ``G``, ``V`` from entry ``e0``, row by row.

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
        Positions ``0 .. k - 1`` of the pixel entries (the others are centres).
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
def _gram(rowptr, G, V, b, n_cols):  # pragma: no cover - compiled
    n_rows = rowptr.size - 1
    # the transpose (CSC of A) as row numbers only: a column's entries in row order and, within a row, in
    # entry order (as csr_tocsc); zero entries add nothing (a sum that ends at 0 is dropped either way) and
    # are left out. The value of an entry is found again in its row (the k-th occurrence of the column there).
    colptr = np.zeros(n_cols + 1, np.int64)
    for e in range(G.size):
        if V[e] != 0:
            colptr[G[e] + 1] += 1
    for i in range(n_cols):
        colptr[i + 1] += colptr[i]
    crow = np.empty(colptr[n_cols], np.int32)
    fill = colptr[:-1].copy()
    for r in range(n_rows):
        for e in range(rowptr[r], rowptr[r + 1]):
            if V[e] != 0:
                p = fill[G[e]]
                crow[p] = r
                fill[G[e]] = p + 1
    # bound of the product's entries: per row the summed lengths of the rows it meets (at most n_cols)
    bound = 0
    widest = 0
    for i in range(n_cols):
        s = 0
        for p in range(colptr[i], colptr[i + 1]):
            r = crow[p]
            s += rowptr[r + 1] - rowptr[r]
        s = min(s, n_cols)
        bound += s
        widest = max(widest, s)
    Atb = np.empty(n_cols)
    indptr = np.empty(n_cols + 1, np.int64)
    indices = np.empty(bound, G.dtype)  # pages past the final entry count are never touched (no memory)
    data = np.empty(bound, np.float64)
    sums = np.zeros(n_cols)
    mark = np.full(n_cols, -1, G.dtype)
    touched = np.empty(max(widest, 1), G.dtype)
    indptr[0] = 0
    nz = 0
    for i in range(n_cols):
        t = 0
        acc = 0.0  # A^T b: csr_matvec's running sum from 0 over the column's entries
        occ = 0
        for p in range(colptr[i], colptr[i + 1]):
            r = crow[p]
            occ = occ + 1 if p > colptr[i] and crow[p - 1] == r else 0  # which occurrence of i in row r
            v = 0.0
            seen = 0
            for e in range(rowptr[r], rowptr[r + 1]):
                if G[e] == i and V[e] != 0:
                    if seen == occ:
                        v = V[e]
                        break
                    seen += 1
            acc += v * b[r]
            for e in range(rowptr[r], rowptr[r + 1]):
                w = V[e]
                if w == 0:
                    continue
                k = G[e]
                if mark[k] != i:  # first contribution: 0 + v w
                    mark[k] = i
                    sums[k] = v * w
                    touched[t] = k
                    t += 1
                else:
                    sums[k] += v * w
        Atb[i] = acc
        for a in range(1, t):  # insertion sort of the row's columns (a few dozen, partly ordered)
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
        indptr[i + 1] = nz
    return indptr, indices, data, nz, Atb


def gram(rowptr, G, V, b, n_cols):
    """``A^T A`` and ``A^T b`` of the row-major sparse ``A`` (rows ``rowptr``, columns ``G``, values ``V``).

    Bit-identical to scipy's ``A.T.tocsr() @ A`` (with ``sort_indices``) and
    ``A.T.tocsr() @ b`` (module docstring).

    Parameters
    ----------
    rowptr : (n_rows + 1,) int64
    G : (nnz,) int32 or int64
        Columns ``< n_cols``; duplicates within a row are allowed (summed).
    V : (nnz,) float64
    b : (n_rows,) float64
    n_cols : int

    Returns
    -------
    indptr : (n_cols + 1,) int64
    indices : (nnz_out,) dtype of ``G``
    data : (nnz_out,) float64
        ``A^T A`` as CSR with sorted columns and no zeros (views of arrays
        allocated at a bound; their untouched pages take no memory).
    Atb : (n_cols,) float64
    """
    rowptr = np.ascontiguousarray(rowptr, np.int64)
    n_cols = int(n_cols)
    if rowptr.ndim != 1 or rowptr.size < 1 or rowptr[0] != 0:
        raise ValueError(f"rowptr must be (n_rows + 1,) starting at 0, got shape {rowptr.shape}")
    if G.shape != V.shape or G.ndim != 1 or int(rowptr[-1]) != G.size:
        raise ValueError(f"G and V must be (nnz,) with nnz = rowptr[-1] = {int(rowptr[-1])}, got {G.shape}, {V.shape}")
    if b.shape != (rowptr.size - 1,):
        raise ValueError(f"b must have shape ({rowptr.size - 1},), got {b.shape}")
    if G.size and (int(G.min()) < 0 or int(G.max()) >= n_cols):
        raise ValueError(f"G must hold columns in [0, {n_cols}), got [{int(G.min())}, {int(G.max())}]")
    indptr, indices, data, nz, Atb = _gram(rowptr, G, np.ascontiguousarray(V, np.float64),
                                           np.ascontiguousarray(b, np.float64), n_cols)
    return indptr, indices[:nz], data[:nz], Atb



@numba.njit(nogil=True, cache=True)
def _bilinear(xy, p_round, vis, width, height, index, weight):  # pragma: no cover - compiled
    for n in range(xy.shape[0]):
        x, y = xy[n, 0], xy[n, 1]
        x0 = np.int64(np.floor(x))
        y0 = np.int64(np.floor(y))
        fx, fy = x - x0, y - y0
        ok = x0 >= 0 and x0 + 1 < width and y0 >= 0 and y0 + 1 < height
        if ok:
            i = y0 * width + x0
            ok = vis[i] >= 1 and vis[i + 1] >= 1 and vis[i + width] >= 1 and vis[i + width + 1] >= 1
        if ok:
            index[n, 0], index[n, 1], index[n, 2], index[n, 3] = i, i + 1, i + width, i + width + 1
            weight[n, 0] = (1 - fx) * (1 - fy)
            weight[n, 1] = fx * (1 - fy)
            weight[n, 2] = (1 - fx) * fy
            weight[n, 3] = fx * fy
        else:
            p = p_round[n]
            index[n, 0], index[n, 1], index[n, 2], index[n, 3] = p, p, p, p
            weight[n, 0], weight[n, 1], weight[n, 2], weight[n, 3] = 1.0, 0.0, 0.0, 0.0


def bilinear(xy, p_round, visibility, width, height):
    """Bilinear weights of the 4 pixels around sub-pixel points, nearest pixel where one is not an unknown.

    The compiled :func:`workers.depth_system._bilinear` (the same numbers, one pass, no temporaries).

    Parameters
    ----------
    xy : (n, 2) float64
        Sub-pixel points (x right, y down), finite.
    p_round : (n,) int
        Their rounded row-major pixels.
    visibility : (H, W) int array
        Unknowns are ``v >= 1``.
    width, height : int

    Returns
    -------
    index : (n, 4) int64
        Row-major pixels ``(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)``,
        or the rounded pixel 4 times.
    weight : (n, 4) float64
        Bilinear weights, or ``(1, 0, 0, 0)``.
    """
    xy = np.asarray(xy, dtype=np.float64)
    n = xy.shape[0]
    index = np.empty((n, 4), np.int64)
    weight = np.empty((n, 4), np.float64)
    vis = np.ascontiguousarray(visibility).reshape(-1)
    if vis.size != int(width) * int(height):
        raise ValueError(f"visibility must have {int(width) * int(height)} pixels, got {vis.size}")
    _bilinear(xy, np.asarray(p_round).reshape(-1), vis, int(width), int(height), index, weight)
    return index, weight


@numba.njit(nogil=True, cache=True)
def _merge_rows(datas, inds, ptrs, maps, n_rows, out_data, out_ind, out_ptr, r0, e0):  # pragma: no cover
    m = len(datas)
    head = np.empty(m, np.int64)
    end = np.empty(m, np.int64)
    e = e0
    for i in range(n_rows):
        for q in range(m):
            head[q] = ptrs[q][i]
            end[q] = ptrs[q][i + 1]
        while True:
            col = -1
            for q in range(m):  # the smallest column at the parts' heads
                if head[q] < end[q]:
                    c = maps[q][inds[q][head[q]]]
                    if col < 0 or c < col:
                        col = c
            if col < 0:
                break
            s = 0.0
            first = True
            for q in range(m):  # in part order, as (S_0 + S_1) + S_2 ...
                if head[q] < end[q] and maps[q][inds[q][head[q]]] == col:
                    v = datas[q][head[q]]
                    s = v if first else s + v
                    first = False
                    head[q] += 1
            if m == 1 or s != 0:  # one part: its entries as they are; a sum drops exact zeros (csr_binop)
                out_ind[e] = col
                out_data[e] = s
                e += 1
        out_ptr[r0 + i + 1] = e
    return e


def merge_rows(parts, n_rows, out_data, out_indices, out_indptr, r0, e0):
    """Sum rows of canonical CSR blocks into rows ``r0 : r0 + n_rows`` of a CSR being written.

    The result is bit-identical to scipy's ``S_0 + S_1 + ...`` of the parts'
    row slices (with one part: that slice as it is), but is written straight
    into ``out_*`` from entry ``e0``: no temporary sums.

    Parameters
    ----------
    parts : sequence of (data, indices, indptr, col_map)
        Per block its row slice: ``indptr`` (n_rows + 1,) into ``data`` /
        ``indices`` (sorted, no duplicates within a row), and ``col_map``
        (increasing) mapping its columns to the result's.
    n_rows, r0, e0 : int
    out_data : float64 array, out_indices : int array
        At least ``e0`` plus the parts' entries long.
    out_indptr : int array
        ``out_indptr[r0 + i + 1]`` is set for every row ``i``.

    Returns
    -------
    int
        The entries written up to here.
    """
    if not parts:
        out_indptr[r0 + 1 : r0 + n_rows + 1] = e0
        return int(e0)
    datas = tuple(np.ascontiguousarray(d, np.float64) for d, _, _, _ in parts)
    inds = tuple(np.ascontiguousarray(i, np.int64) if i.dtype != np.int32 else i for _, i, _, _ in parts)
    if len({a.dtype for a in inds}) > 1:
        inds = tuple(np.asarray(a, np.int64) for a in inds)
    ptrs = tuple(np.asarray(p, np.int64) for _, _, p, _ in parts)
    maps = tuple(np.asarray(c, np.int64) for _, _, _, c in parts)
    for p in ptrs:
        if p.shape != (n_rows + 1,):
            raise ValueError(f"parts: every indptr must have n_rows + 1 = {n_rows + 1} entries, got {p.shape}")
    return int(_merge_rows(datas, inds, ptrs, maps, int(n_rows), out_data, out_indices, out_indptr, int(r0), int(e0)))
