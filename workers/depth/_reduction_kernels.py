"""Compiled band sum of the depth task's reduction (thesis (3.19)), for :mod:`workers.depth.reduction`.

:func:`merge_rows` sums the cameras' normal blocks into the system's band of
rows the way scipy's chained CSR additions do, but straight into the
result's arrays.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["merge_rows"]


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
