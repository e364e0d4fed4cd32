"""Compiled bilinear weights of the projective and data rows (thesis 3.5.2), for :mod:`workers.depth.rows`."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["bilinear"]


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

    Compiled, one pass, no temporaries (the weights of :func:`workers.depth.rows.bilinear_weights`).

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
