"""Compiled z-buffer rasterisation of projected triangles, for :mod:`workers.evaluation`."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["rasterize_triangles"]


@numba.njit(nogil=True, cache=True)
def rasterize_triangles(x, y, z, faces, width, height, zbuf):  # pragma: no cover - compiled
    """z-buffer of projected triangles at the pixel centres (``workers.evaluation.rasterize_depth``).

    ``x``, ``y``, ``z``: (V,) image coordinates and z-depths of the
    vertices; ``faces``: (F, 3) vertex indices. A triangle with a corner not
    in front of the camera (``z > 0`` false, NaN included) is skipped. Per
    triangle and pixel centre of its bounding box: the screen-space
    barycentrics by edge functions, inside when all are ``>= -1e-9``, the
    depth ``1 / sum(b / z)`` (perspective-correct), the nearest kept in
    ``zbuf`` (flat, ``height * width``, ``inf`` where none).
    """
    for t in range(faces.shape[0]):
        i0, i1, i2 = faces[t, 0], faces[t, 1], faces[t, 2]
        Z0, Z1, Z2 = z[i0], z[i1], z[i2]
        if not (Z0 > 0 and Z1 > 0 and Z2 > 0):
            continue
        X0, X1, X2 = x[i0], x[i1], x[i2]
        Y0, Y1, Y2 = y[i0], y[i1], y[i2]
        x0 = min(max(np.ceil(min(X0, X1, X2)), 0.0), width)
        x1 = min(max(np.floor(max(X0, X1, X2)), -1.0), width - 1.0)
        y0 = min(max(np.ceil(min(Y0, Y1, Y2)), 0.0), height)
        y1 = min(max(np.floor(max(Y0, Y1, Y2)), -1.0), height - 1.0)
        area = (X1 - X0) * (Y2 - Y0) - (X2 - X0) * (Y1 - Y0)
        if area == 0:
            continue
        r0, r1, r2 = 1.0 / Z0, 1.0 / Z1, 1.0 / Z2
        for py in range(int(y0), int(y1) + 1):
            for px in range(int(x0), int(x1) + 1):
                w0 = (X1 - px) * (Y2 - py) - (X2 - px) * (Y1 - py)
                w1 = (X2 - px) * (Y0 - py) - (X0 - px) * (Y2 - py)
                w2 = area - w0 - w1
                b0, b1, b2 = w0 / area, w1 / area, w2 / area
                if b0 >= -1e-9 and b1 >= -1e-9 and b2 >= -1e-9:
                    depth = 1.0 / (b0 * r0 + b1 * r1 + b2 * r2)
                    k = py * width + px
                    if depth < zbuf[k]:
                        zbuf[k] = depth
