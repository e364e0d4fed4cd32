"""Compiled per-pixel kernels of the discontinuity step (thesis 3.4), for :mod:`workers.discontinuity`.

numba kernels that release the GIL (the camera tasks of a step run in threads at once). Each
one computes exactly what the vectorised numpy code of the same step would, element by element
in the same order, so the results are bit-identical; the public functions in
:mod:`workers.discontinuity` check the arguments and call these.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["lut_apply", "thin_passes", "median_interpolate", "local_depth_error_kernel"]


@numba.njit(nogil=True, cache=True, inline="always")
def _code(bw, y, x, h, w):  # pragma: no cover - compiled
    """3 x 3 neighbourhood code of depfusion.workers.discontinuity (bit k: neighbour k, E NE N NW W SW S SE; bit 8: centre)."""
    c = 256 if bw[y, x] else 0
    up = y > 0
    dn = y < h - 1
    lf = x > 0
    rt = x < w - 1
    if rt and bw[y, x + 1]:
        c |= 1
    if up and rt and bw[y - 1, x + 1]:
        c |= 2
    if up and bw[y - 1, x]:
        c |= 4
    if up and lf and bw[y - 1, x - 1]:
        c |= 8
    if lf and bw[y, x - 1]:
        c |= 16
    if dn and lf and bw[y + 1, x - 1]:
        c |= 32
    if dn and bw[y + 1, x]:
        c |= 64
    if dn and rt and bw[y + 1, x + 1]:
        c |= 128
    return c


@numba.njit(nogil=True, cache=True)
def lut_apply(bw, lut):  # pragma: no cover - compiled
    """``lut[code(bw)]`` of every pixel, zero outside (MATLAB's ``applylut``); (H, W) bool."""
    h, w = bw.shape
    out = np.empty((h, w), np.bool_)
    for y in range(h):
        for x in range(w):
            out[y, x] = lut[_code(bw, y, x, h, w)]
    return out


@numba.njit(nogil=True, cache=True)
def thin_passes(skel, lut1, lut2, max_iterations):  # pragma: no cover - compiled
    """Thinning passes in place (two parallel sub-iterations each); ``max_iterations < 0``: to convergence."""
    h, w = skel.shape
    ys = np.empty(h * w, np.int64)
    xs = np.empty(h * w, np.int64)
    done = 0
    while max_iterations < 0 or done < max_iterations:
        removed = 0
        for sub in range(2):
            lut = lut1 if sub == 0 else lut2
            n = 0
            for y in range(h):
                for x in range(w):
                    if skel[y, x] and lut[_code(skel, y, x, h, w)]:
                        ys[n] = y
                        xs[n] = x
                        n += 1
            for k in range(n):  # parallel deletion: codes taken before any pixel is deleted
                skel[ys[k], xs[k]] = False
            removed += n
        done += 1
        if removed == 0:
            break
    return skel


@numba.njit(nogil=True, cache=True)
def median_interpolate(values, known, rows, cols, n_min, r_max, out, failed):  # pragma: no cover - compiled
    """Eq. (3.9) at the pixels ``rows, cols``: the median of the known ``values`` (float32) in the
    smallest window of radius 1..r_max holding >= n_min of them (mean of the middle two when even,
    in float32); sets ``out`` there, or ``failed`` when no radius has enough."""
    h, w = values.shape
    buf = np.empty((2 * r_max + 1) ** 2, np.float32)
    half = np.float32(0.5)
    for n in range(rows.shape[0]):
        y, x = rows[n], cols[n]
        resolved = False
        for r in range(1, r_max + 1):
            k = 0
            for yy in range(max(y - r, 0), min(y + r, h - 1) + 1):
                for xx in range(max(x - r, 0), min(x + r, w - 1) + 1):
                    if known[yy, xx]:
                        buf[k] = values[yy, xx]
                        k += 1
            if k >= n_min:
                s = np.sort(buf[:k])
                out[y, x] = half * (s[(k - 1) // 2] + s[k // 2])
                resolved = True
                break
        if not resolved:
            failed[y, x] = True


@numba.njit(nogil=True, cache=True)
def local_depth_error_kernel(lam, visible, two_sigma_sq):  # pragma: no cover - compiled
    """Eqs. (3.10)-(3.11) (see :func:`workers.discontinuity.local_depth_error`), float64: per pixel the
    squared differences to its visible 4-neighbours added in the order of the vectorised version
    (down, up, right, left), divided by ``2 sigma^2``, and that divided by the depth."""
    h, w = lam.shape
    err = np.zeros((h, w))
    norm = np.zeros((h, w))
    for y in range(h):
        for x in range(w):
            if not visible[y, x]:
                continue
            c = lam[y, x]
            e = 0.0
            if y + 1 < h and visible[y + 1, x]:
                d = c - lam[y + 1, x]
                e += d * d
            if y > 0 and visible[y - 1, x]:
                d = lam[y - 1, x] - c
                e += d * d
            if x + 1 < w and visible[y, x + 1]:
                d = c - lam[y, x + 1]
                e += d * d
            if x > 0 and visible[y, x - 1]:
                d = lam[y, x - 1] - c
                e += d * d
            e = e / two_sigma_sq
            err[y, x] = e
            if c > 0:
                norm[y, x] = e / c
    return err, norm
