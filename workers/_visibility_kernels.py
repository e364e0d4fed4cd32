"""Compiled per-pixel kernels of the visibility step (thesis 3.6), for :mod:`workers.visibility`.

numba kernels that release the GIL (the camera tasks of a step run in threads at once). Each
one computes exactly what the vectorised numpy code of the same step would, element by element
in the same order, so the results are bit-identical; the public functions in
:mod:`workers.visibility` check the arguments and call these.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["colour_error_sums", "median3x3_reflect", "histogram_match", "depth_error_8_kernel", "penalty_sums"]


@numba.njit(nogil=True, cache=True)
def colour_error_sums(image_flat, p, cj, scale, n_pixels):  # pragma: no cover - compiled
    """Per pixel the sum over correspondences ``p`` of ``||I_i(p)/255 - c_j||^2`` (float64, summed over
    RGB in channel order, then over correspondences in their order, as np.bincount) and their count;
    ``c_j = cj / 255`` with ``scale`` (uint8 colours), else ``cj``."""
    collector = np.zeros(n_pixels)
    counter = np.zeros(n_pixels, np.int64)
    for n in range(p.shape[0]):
        q = p[n]
        if scale:
            c0, c1, c2 = cj[n, 0] / 255.0, cj[n, 1] / 255.0, cj[n, 2] / 255.0
        else:
            c0, c1, c2 = np.float64(cj[n, 0]), np.float64(cj[n, 1]), np.float64(cj[n, 2])
        d0 = image_flat[q, 0] / 255.0 - c0
        d1 = image_flat[q, 1] / 255.0 - c1
        d2 = image_flat[q, 2] / 255.0 - c2
        collector[q] += d0 * d0 + d1 * d1 + d2 * d2
        counter[q] += 1
    return collector, counter


@numba.njit(nogil=True, cache=True)
def median3x3_reflect(a):  # pragma: no cover - compiled
    """3 x 3 median filter with ``mode='reflect'`` (``d c b a | a b c d | d c b a``), as
    ``scipy.ndimage.median_filter(a, size=3, mode='reflect')``: the fifth of the nine values
    (a median-of-9 exchange network, Paeth 1990; an exact selection)."""
    h, w = a.shape
    out = np.empty_like(a)
    for y in range(h):
        y0 = y - 1 if y > 0 else 0
        y2 = y + 1 if y < h - 1 else h - 1
        for x in range(w):
            x0 = x - 1 if x > 0 else 0
            x2 = x + 1 if x < w - 1 else w - 1
            p0, p1, p2 = a[y0, x0], a[y0, x], a[y0, x2]
            p3, p4, p5 = a[y, x0], a[y, x], a[y, x2]
            p6, p7, p8 = a[y2, x0], a[y2, x], a[y2, x2]
            p1, p2 = min(p1, p2), max(p1, p2)
            p4, p5 = min(p4, p5), max(p4, p5)
            p7, p8 = min(p7, p8), max(p7, p8)
            p0, p1 = min(p0, p1), max(p0, p1)
            p3, p4 = min(p3, p4), max(p3, p4)
            p6, p7 = min(p6, p7), max(p6, p7)
            p1, p2 = min(p1, p2), max(p1, p2)
            p4, p5 = min(p4, p5), max(p4, p5)
            p7, p8 = min(p7, p8), max(p7, p8)
            p3 = max(p0, p3)
            p5 = min(p5, p8)
            p4, p7 = min(p4, p7), max(p4, p7)
            p6 = max(p3, p6)
            p4 = max(p1, p4)
            p2 = min(p2, p5)
            p4 = min(p4, p7)
            p4, p2 = min(p4, p2), max(p4, p2)
            p4 = max(p6, p4)
            out[y, x] = min(p4, p2)
    return out


@numba.njit(nogil=True, cache=True)
def histogram_match(image, invisible, wbin, threshold):  # pragma: no cover - compiled
    """Eqs. (3.27)-(3.28) (see :func:`workers.visibility.invisible_histogram`): the count of each
    pixel's RGB bin over the invisible pixels, median filtered 3 x 3 (reflect), divided by the
    number of invisible pixels (float64, so the share of the filtered count), 0 below ``threshold``."""
    h, w = invisible.shape
    nb = 256 // wbin
    bins = np.empty((h, w), np.int64)
    counts = np.zeros(nb * nb * nb, np.int64)
    n_inv = 0
    for y in range(h):
        for x in range(w):
            b = (np.int64(image[y, x, 0] // wbin) * nb + image[y, x, 1] // wbin) * nb + image[y, x, 2] // wbin
            bins[y, x] = b
            if invisible[y, x]:
                counts[b] += 1
                n_inv += 1
    per_pixel = np.empty((h, w), np.int64)
    for y in range(h):
        for x in range(w):
            per_pixel[y, x] = counts[bins[y, x]]
    med = median3x3_reflect(per_pixel)
    out = np.zeros((h, w), np.float32)
    for y in range(h):
        for x in range(w):
            d = med[y, x] / n_inv
            if d >= threshold:
                out[y, x] = np.float32(d)
    return out


@numba.njit(nogil=True, cache=True)
def depth_error_8_kernel(lam, visible, sig, planar):  # pragma: no cover - compiled
    """Eq. (3.24) per visible pixel (see :func:`workers.visibility.depth_error_8`), float64.

    The sums run over the neighbours in the order of the vectorised version (8-neighbourhood
    NW N NE W E SW S SE; planar pairs E-W, S-N, SE-NW, SW-NE), so the values are the same."""
    h, w = lam.shape
    out = np.zeros((h, w))
    ny = (-1, -1, -1, 0, 0, 1, 1, 1)
    nx = (-1, 0, 1, -1, 1, -1, 0, 1)
    py = (0, 1, 1, 1)
    px = (1, 0, 1, -1)
    for y in range(h):
        for x in range(w):
            if not visible[y, x]:
                continue
            c = lam[y, x]
            total = 0.0
            count = 0
            for k in range(8):
                yy, xx = y + ny[k], x + nx[k]
                if 0 <= yy < h and 0 <= xx < w and visible[yy, xx]:
                    d = c - lam[yy, xx]
                    total += d * d
                    count += 1
            if planar:
                ptotal = 0.0
                pcount = 0
                for k in range(4):
                    ya, xa = y - py[k], x - px[k]
                    yb, xb = y + py[k], x + px[k]
                    if (0 <= ya < h and 0 <= xa < w and 0 <= yb < h and 0 <= xb < w
                            and visible[ya, xa] and visible[yb, xb]):
                        d = c - 0.5 * (lam[ya, xa] + lam[yb, xb])
                        ptotal += d * d
                        pcount += 1
                if pcount > 0:
                    total = ptotal
                    count = pcount
            if count > 0:
                out[y, x] = total / (2.0 * sig[y, x] * count)
    return out


@numba.njit(nogil=True, cache=True)
def penalty_sums(colour, hist, depth_err, data_pen):  # pragma: no cover - compiled
    """The summed penalties of the two max-flow passes of 3.6.4, float64, clipped to [0, 1]:
    ``hist + colour + data`` and ``depth + data``; ``bad[k]`` is True when map k (in the argument
    order) has a value that is not finite or negative (the penalties are then not to be used)."""
    h, w = colour.shape
    image_pen = np.empty((h, w))
    depth_pen = np.empty((h, w))
    bad = np.zeros(4, np.bool_)
    for y in range(h):
        for x in range(w):
            c = np.float64(colour[y, x])
            m = np.float64(hist[y, x])
            e = np.float64(depth_err[y, x])
            d = np.float64(data_pen[y, x])
            if not (np.isfinite(c) and c >= 0):
                bad[0] = True
            if not (np.isfinite(m) and m >= 0):
                bad[1] = True
            if not (np.isfinite(e) and e >= 0):
                bad[2] = True
            if not (np.isfinite(d) and d >= 0):
                bad[3] = True
            image_pen[y, x] = min(max(m + c + d, 0.0), 1.0)
            depth_pen[y, x] = min(max(e + d, 0.0), 1.0)
    return image_pen, depth_pen, bad
