"""Compiled per-pixel kernels of the discontinuity (3.4) and visibility (3.6) stages.

numba kernels that release the GIL (the two camera tasks of a stage run in
threads at once). Each one computes exactly what the vectorised numpy code
it replaced did, element by element in the same order, so the results are
bit-identical; the public functions in :mod:`workers.discontinuity` and
:mod:`workers.visibility` check the arguments and call these.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = [
    "lut_apply",
    "thin_passes",
    "median_interpolate",
    "colour_error_sums",
    "median3x3_reflect",
    "histogram_match",
    "depth_error_8_kernel",
    "project_points_rounded",
    "local_depth_error_kernel",
    "penalty_sums",
    "rasterize_triangles",
    "grid_triangles",
]


@numba.njit(nogil=True, cache=True, inline="always")
def _code(bw, y, x, h, w):  # pragma: no cover - compiled
    """3 x 3 neighbourhood code of workers.discontinuity (bit k: neighbour k, E NE N NW W SW S SE; bit 8: centre)."""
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
