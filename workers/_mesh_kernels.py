"""Compiled triangulation of the depth grid (thesis 3.8.3, Figure 3.15), for :mod:`workers.mesh`."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["grid_triangles"]


@numba.njit(nogil=True, cache=True)
def grid_triangles(mask, lam, corners, max_depth_jump, out):  # pragma: no cover - compiled
    """The triangles of ``workers.mesh.triangulate_grid`` (Figure 3.15), square by square, row-major.

    ``mask``: (H, W) bool vertices; ``lam``: (H, W) float64 depths;
    ``corners``: (4, 3) corner numbers (l1..l4 = 0..3) of the triangle that
    omits corner k; ``max_depth_jump`` > 0 drops a triangle whose depth range
    exceeds that share of its smallest depth (0: off); ``out``: (F, 3) int64,
    filled with the pixel indices of the corners, or (0, 3) to count them
    only (then the exact size is allocated: first touches of memory are
    slow). Returns the number of triangles.
    """
    write = out.shape[0] > 0
    H, W = mask.shape
    offset = np.array([0, 1, W, W + 1])
    m = np.zeros(4, np.bool_)
    d = np.zeros(4)
    n = 0
    for yy in range(H - 1):
        for xx in range(W - 1):
            m[0], m[1], m[2], m[3] = mask[yy, xx], mask[yy, xx + 1], mask[yy + 1, xx], mask[yy + 1, xx + 1]
            count = int(m[0]) + int(m[1]) + int(m[2]) + int(m[3])
            if count < 3:
                continue
            d[0], d[1], d[2], d[3] = lam[yy, xx], lam[yy, xx + 1], lam[yy + 1, xx], lam[yy + 1, xx + 1]
            scheme_a = abs(d[0] - d[3]) < abs(d[1] - d[2])
            p = yy * W + xx
            for k in range(4):
                if count == 3:
                    use = not m[k]
                elif scheme_a:
                    use = k == 1 or k == 2
                else:
                    use = k == 0 or k == 3
                if not use:
                    continue
                a, b, c = corners[k, 0], corners[k, 1], corners[k, 2]
                if max_depth_jump > 0:
                    lo = min(d[a], d[b], d[c])
                    if max(d[a], d[b], d[c]) - lo > max_depth_jump * lo:
                        continue
                if write:
                    out[n, 0], out[n, 1], out[n, 2] = p + offset[a], p + offset[b], p + offset[c]
                n += 1
    return n
