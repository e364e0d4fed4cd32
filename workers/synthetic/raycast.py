"""Ray casting of the synthetic scenes' primitives: pixel rays, nearest hits, exact depth maps.

Conventions follow the thesis, section 2.1.1: a camera is ``P = K R [I |
-C]`` (eq. (2.10)), and the optical ray of pixel ``x`` is ``X = C + lambda
R^T K^-1 x`` (eq. (2.5)). :func:`pixel_rays` returns exactly these
directions ``R^T K^-1 x``, whose camera-frame z-component is 1, so the ray
parameter of a hit *is* its z-depth ``lambda``. The nearest hit over all
primitives wins (:func:`cast`); :func:`cast_image` casts a camera's
sub-sample grid, testing each primitive only where its box can be seen.
"""

from __future__ import annotations

import numpy as np

__all__ = ["pixel_rays", "cast", "cast_image", "surface_normals", "depth_map"]

CHUNK = 65536  # rays (or points) per chunk: keeps the working set in cache


def _slab(origin, inv, lo, hi):
    """Entry and exit ray parameters of the box [lo, hi]; ``inv`` = 1 / dirs as (3, N) rows.

    Returns (t_near, t_far); the box is missed where t_near > t_far.
    """
    tn = None
    for k in range(3):
        with np.errstate(invalid="ignore"):
            a = (lo[k] - origin[k]) * inv[k]
            b = (hi[k] - origin[k]) * inv[k]
        lo_k = np.fmin(a, b)  # fmin/fmax: a nan (0 * inf, ray in the slab plane) counts as unbounded
        hi_k = np.fmax(a, b)
        if tn is None:
            tn, tf = lo_k, hi_k
        else:
            tn = np.fmax(tn, lo_k)
            tf = np.fmin(tf, hi_k)
    tn = np.where(np.isnan(tn), -np.inf, tn)
    tf = np.where(np.isnan(tf), np.inf, tf)
    return tn, tf


def pixel_rays(K, R, width, height, *, samples=1):
    """Ray directions ``R^T K^-1 x`` (eq. (2.5)) of a ``samples x samples`` grid in every pixel.

    Sub-pixel offsets are ``(k + 0.5) / samples - 0.5``, so ``samples=1`` gives
    the pixel centres (top-left pixel centre = (0, 0)). The camera-frame
    z-component of every direction is 1: a ray parameter is a z-depth.

    Returns
    -------
    dirs : (height * samples, width * samples, 3) ndarray
        Row ``y * samples + j``, column ``x * samples + i``.
    """
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    off = (np.arange(samples) + 0.5) / samples - 0.5
    xs = (np.arange(width)[:, None] + off[None, :]).ravel()
    ys = (np.arange(height)[:, None] + off[None, :]).ravel()
    K = np.asarray(K, float)
    if K.shape != (3, 3) or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"K must be (3, 3) with last row (0, 0, 1), got {K.tolist()}")
    M = np.asarray(R, float).T @ np.linalg.inv(K)  # columns: d/dx, d/dy, and the ray of pixel (0, 0)
    dirs = ys[:, None, None] * M[:, 1] + M[:, 2]
    return dirs + xs[None, :, None] * M[:, 0]


def _cast_block(primitives, boxes, origin, d, best, which, ks):
    """Update nearest hits ``best``/``which`` (M,) of rays ``d`` (M, 3) with primitives ``ks``."""
    with np.errstate(divide="ignore"):
        inv = 1.0 / d.T
    for k in ks:
        b = boxes[k]
        lo, hi = _slab(origin, inv, b[0], b[1])
        hi = np.minimum(hi, best)
        sel = np.nonzero((lo <= hi) & (hi > 0))[0]
        if sel.size == 0:
            continue
        t = primitives[k].intersect(origin, d[sel], lo[sel], hi[sel])
        closer = t < best[sel]
        best[sel[closer]] = t[closer]
        which[sel[closer]] = k


def cast(primitives, origin, dirs):
    """Nearest hit of every ray ``origin + t * dirs`` with the primitives.

    Parameters
    ----------
    primitives : sequence of primitives
    origin : (3,) array_like
        Common ray origin (the camera centre), outside every primitive.
    dirs : (N, 3) array_like
        Ray directions.

    Returns
    -------
    t : (N,) ndarray
        Ray parameter of the nearest hit, ``inf`` where nothing is hit.
    index : (N,) ndarray of int
        Index of the primitive hit, -1 where nothing is hit.
    """
    origin = np.asarray(origin, float).reshape(3)
    dirs = np.asarray(dirs, float)
    if dirs.ndim != 2 or dirs.shape[1] != 3:
        raise ValueError(f"dirs must have shape (N, 3), got {dirs.shape}")
    n = len(dirs)
    t_all = np.full(n, np.inf)
    idx_all = np.full(n, -1, dtype=np.int64)
    boxes = [p.bounds() for p in primitives]
    ks = range(len(primitives))
    for s in range(0, n, CHUNK):
        _cast_block(primitives, boxes, origin, dirs[s : s + CHUNK], t_all[s : s + CHUNK], idx_all[s : s + CHUNK], ks)
    return t_all, idx_all


def _screen_rects(boxes, K, R, C, width, height, samples):
    """Per box, the (row0, row1, col0, col1) block of the sub-sample grid that can see it.

    The image of a box in front of the camera lies in the convex hull of its
    projected corners; a box reaching behind the camera gets the whole grid.
    """
    Hs, Ws = height * samples, width * samples
    out = []
    for lo, hi in boxes:
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        cam = (corners - C) @ np.asarray(R, float).T
        if np.any(cam[:, 2] <= 1e-9 * (1.0 + np.abs(cam).max())):
            out.append((0, Hs, 0, Ws))
            continue
        pix = cam @ np.asarray(K, float).T
        pix = pix[:, :2] / pix[:, 2:3]
        g = (pix + 0.5) * samples - 0.5  # sub-sample grid coordinates
        c0, r0 = np.floor(g.min(axis=0)).astype(int) - 1
        c1, r1 = np.ceil(g.max(axis=0)).astype(int) + 2
        out.append((max(r0, 0), min(r1, Hs), max(c0, 0), min(c1, Ws)))
    return out


def cast_image(primitives, K, R, C, width, height, samples):
    """:func:`cast` for the sub-sample grid of a camera, skipping primitives outside each block's view.

    Returns
    -------
    dirs : (H * samples * W * samples, 3), t : (...,), index : (...,) -- row-major over the grid.
    """
    C = np.asarray(C, float).reshape(3)
    dirs = pixel_rays(K, R, width, height, samples=samples)
    Hs, Ws = dirs.shape[:2]
    boxes = [p.bounds() for p in primitives]
    rects = _screen_rects(boxes, K, R, C, width, height, samples)
    t = np.full((Hs, Ws), np.inf)
    idx = np.full((Hs, Ws), -1, dtype=np.int64)
    rows = max(1, CHUNK // Ws)
    for r0 in range(0, Hs, rows):
        r1 = min(Hs, r0 + rows)
        # group the primitives by the column range they need within these rows
        groups: dict = {}
        for k, (a, b, c0, c1) in enumerate(rects):
            y0, y1 = max(a, r0), min(b, r1)
            if y0 < y1 and c0 < c1:
                groups.setdefault((y0, y1, c0, c1), []).append(k)
        if not groups:
            continue
        # one pass over the union block keeps the nearest-hit order simple and exact
        y0 = min(g[0] for g in groups)
        y1 = max(g[1] for g in groups)
        x0 = min(g[2] for g in groups)
        x1 = max(g[3] for g in groups)
        block_t = t[y0:y1, x0:x1].copy()
        block_i = idx[y0:y1, x0:x1].copy()
        for (a, b, c0, c1), ks in groups.items():
            sub = (slice(a - y0, b - y0), slice(c0 - x0, c1 - x0))
            bt = block_t[sub].copy().reshape(-1)
            bi = block_i[sub].copy().reshape(-1)
            _cast_block(primitives, boxes, C, dirs[a:b, c0:c1].reshape(-1, 3), bt, bi, ks)
            block_t[sub] = bt.reshape(b - a, c1 - c0)
            block_i[sub] = bi.reshape(b - a, c1 - c0)
        t[y0:y1, x0:x1] = block_t
        idx[y0:y1, x0:x1] = block_i
    return dirs.reshape(-1, 3), t.reshape(-1), idx.reshape(-1)


def surface_normals(primitives, points, index):
    """Outward unit normals at hit points; zeros where ``index`` is -1."""
    points = np.asarray(points, float)
    out = np.zeros_like(points)
    for k, p in enumerate(primitives):
        sel = np.nonzero(index == k)[0]
        if sel.size:
            out[sel] = p.normal(points[sel])
    return out


def depth_map(primitives, K, R, C, width, height):
    """Exact z-depth at every pixel centre, 0 where no surface is seen.

    Returns
    -------
    depth : (height, width) float64
    """
    _, t, _ = cast_image(primitives, K, R, C, width, height, 1)
    return np.where(np.isfinite(t), t, 0.0).reshape(height, width)
