"""Compiled projection of correspondences into a camera, eqs. (3.1)-(3.3) (thesis 3.5.1).

Used where the equations of a camera are built: the sub-pixel projections and rounded pixels
of the points in one pass, GIL released.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["project_points_rounded"]


@numba.njit(nogil=True, cache=True, error_model="numpy")
def project_points_rounded(K, R, C, X, width, height, xy, index):  # pragma: no cover - compiled
    """Sub-pixel projections ``xy`` (N, 2) of ``X`` and their row-major pixels ``index`` (N,)
    (eqs. (3.1)-(3.3): ``floor(x + 0.5)``; -1 behind the camera, not finite or outside), in place.

    The arithmetic of ``workers.initialise.project_points`` element by element (the camera frame
    ``R (X - C)``, then ``K`` and the division by the depth, with numpy's inf / NaN at depth 0), in
    one pass: no BLAS (whose threads spend 10 to 25 times the CPU on these tall 3-wide products)
    and no temporaries.
    """
    for i in range(X.shape[0]):
        d0 = X[i, 0] - C[0]
        d1 = X[i, 1] - C[1]
        d2 = X[i, 2] - C[2]
        c0 = d0 * R[0, 0] + d1 * R[0, 1] + d2 * R[0, 2]
        c1 = d0 * R[1, 0] + d1 * R[1, 1] + d2 * R[1, 2]
        c2 = d0 * R[2, 0] + d1 * R[2, 1] + d2 * R[2, 2]
        x = (c0 * K[0, 0] + c1 * K[0, 1] + c2 * K[0, 2]) / c2
        y = (c0 * K[1, 0] + c1 * K[1, 1] + c2 * K[1, 2]) / c2
        xy[i, 0] = x
        xy[i, 1] = y
        col = np.floor(x + 0.5)
        row = np.floor(y + 0.5)
        if np.isfinite(col) and np.isfinite(row) and c2 > 0 and col >= 0 and col < width and row >= 0 and row < height:
            index[i] = np.int64(row) * width + np.int64(col)
        else:
            index[i] = -1
