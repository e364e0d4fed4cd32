"""Dense two-view stereo: the pipeline (rectification in :mod:`.rectify`, SGBM and its filters in
:mod:`.sgbm`), the disparity range and the matches.

The pipeline for one pair of calibrated views (cameras ``P = K R [I | -C]``,
thesis eq. (2.10)) is

1. :func:`rectify_pair` -- rectifying homographies ``H1``, ``H2`` (original
   -> rectified pixel coordinates) from ``cv2.stereoRectify``, turned so the
   baseline always runs along the rectified x axis with ``x2 = x1 - d``,
   ``d > 0`` (any baseline direction in the original images works),
2. :func:`disparity_range_from_box` (scene bounds known) or
   :func:`coarse_disparity_range` (a downsampled pass with a wide range
   derived from where the optical axes converge) -- the SGBM search range,
3. :func:`sgbm_disparity` in both directions, :func:`left_right_check`,
   :func:`filter_speckles`,
4. :func:`disparity_to_matches` -- back to original pixel coordinates.

:func:`match_views` runs all of it. These matches are the pairwise input of
the fusion (thesis section 3.1, the "disparity maps" ``D_ij``).

Disparity convention everywhere: a rectified disparity map ``d`` lives on the
rectified grid of the first camera; pixel ``(u, v)`` matches ``(u - d, v)`` in
the rectified second view; NaN or ``d <= 0`` is invalid (in
:func:`disparity_to_matches`; the raw SGBM maps here may hold any sign since
the rectified canvases are shifted).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from depfusion.workers.matching.rectify import (  # noqa: F401  (re-exported: stereo is the pipeline's one entry)
    Rectification, apply_homography, rectify_pair, shift_second_view, warp_to_rectified,
)
from depfusion.workers.matching.sgbm import _num_disparities, filter_speckles, left_right_check, sgbm_disparity, sgbm_left_right  # noqa: F401

__all__ = [
    "Rectification",
    "apply_homography",
    "rectify_pair",
    "shift_second_view",
    "warp_to_rectified",
    "disparity_range_from_box",
    "optical_axes_convergence",
    "coarse_disparity_range",
    "sgbm_disparity",
    "sgbm_left_right",
    "left_right_check",
    "filter_speckles",
    "disparity_to_matches",
    "points_in_box",
    "ViewMatches",
    "match_views",
]


def _rectified_depths_and_disparities(rect, C1, points):
    cam = (np.asarray(points, dtype=np.float64) - np.asarray(C1, dtype=np.float64).reshape(3)) @ rect.R.T
    z = cam[:, 2]
    return z, rect.disparity_of_depth(z)


def disparity_range_from_box(rect, C1, bounds):
    """Disparity range of an axis-aligned world box in a rectified pair.

    Rectified disparity ``d = f B / z + const`` is monotone in the rectified
    depth ``z``, which is affine in the world point, so its extremes over
    the box are at the box corners.

    Parameters
    ----------
    rect : Rectification
    C1 : (3,) array_like
        Centre of the first camera.
    bounds : (2, 3) array_like
        World box ``[min; max]``.

    Returns
    -------
    (dmin, dmax) : tuple of float, or None when part of the box lies behind
    the rectified cameras (the range is then unbounded).
    """
    bounds = np.asarray(bounds, dtype=np.float64)
    if bounds.shape != (2, 3):
        raise ValueError(f"bounds must have shape (2, 3), got {bounds.shape}")
    idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    corners = bounds[idx, [0, 1, 2]]
    z, d = _rectified_depths_and_disparities(rect, C1, corners)
    if np.any(z <= 0):
        return None
    return float(d.min()), float(d.max())


def optical_axes_convergence(C1, z1, C2, z2):
    """Point nearest to both optical axes ``C_i + s z_i`` (midpoint of the common perpendicular).

    Parameters
    ----------
    C1, C2 : (3,) array_like
        Camera centres.
    z1, z2 : (3,) array_like
        Viewing directions (third rows of ``R``).

    Returns
    -------
    X : (3,) ndarray or None
        None when the axes are (nearly) parallel or meet behind a camera.
    """
    C1 = np.asarray(C1, dtype=np.float64).reshape(3)
    C2 = np.asarray(C2, dtype=np.float64).reshape(3)
    a = np.asarray(z1, dtype=np.float64).reshape(3)
    b = np.asarray(z2, dtype=np.float64).reshape(3)
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    w = C1 - C2
    ab = a @ b
    den = 1.0 - ab * ab
    if den < 1e-8:
        return None
    s = (ab * (b @ w) - (a @ w)) / den
    t = ((b @ w) - ab * (a @ w)) / den
    if s <= 0 or t <= 0:
        return None
    return 0.5 * ((C1 + s * a) + (C2 + t * b))


def disparity_to_matches(disparity, H1, H2, *, shape1=None, shape2=None, mask=None):
    """Turn a rectified disparity map into matches in original pixel coordinates.

    Rectified pixel ``(u, v)`` of view 1 with disparity ``d`` matches
    ``(u - d, v)`` of view 2; both are mapped back with ``H1^-1`` and
    ``H2^-1``.

    Parameters
    ----------
    disparity : (h, w) array_like
        On the rectified grid of view 1; NaN or ``d <= 0`` is invalid.
    H1, H2 : (3, 3) array_like
        Original -> rectified pixel homographies of views 1 and 2.
    shape1, shape2 : (int, int), optional
        ``(height, width)`` of the original images; matches falling outside
        either image (beyond the pixel borders) are dropped.
    mask : (h, w) bool array_like, optional
        Only pixels where True are used.

    Returns
    -------
    x1, x2 : (N, 2) float64 ndarray
        Matched pixels in the original images, row-major order of ``(v, u)``.
    """
    d = np.asarray(disparity, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D, got shape {d.shape}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != d.shape:
            raise ValueError(f"mask must have the disparity's shape {d.shape}, got {mask.shape}")
        valid &= mask
    v, u = np.nonzero(valid)
    dv = d[v, u]
    r1 = np.stack([u, v], axis=1).astype(np.float64)
    r2 = np.stack([u - dv, v], axis=1)
    x1 = apply_homography(np.linalg.inv(np.asarray(H1, dtype=np.float64)), r1)
    x2 = apply_homography(np.linalg.inv(np.asarray(H2, dtype=np.float64)), r2)
    keep = np.all(np.isfinite(x1), axis=1) & np.all(np.isfinite(x2), axis=1)
    for x, shape, name in ((x1, shape1, "shape1"), (x2, shape2, "shape2")):
        if shape is None:
            continue
        if len(shape) < 2:
            raise ValueError(f"{name} must be (height, width), got {shape!r}")
        hh, ww = int(shape[0]), int(shape[1])
        keep &= (x[:, 0] >= -0.5) & (x[:, 1] >= -0.5) & (x[:, 0] <= ww - 0.5) & (x[:, 1] <= hh - 0.5)
    return x1[keep], x2[keep]


def points_in_box(points, bounds, *, margin=0.0):
    """Which ``(N, 3)`` points lie in the ``(2, 3)`` box ``[min; max]`` grown by ``margin`` x its size."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    bounds = np.asarray(bounds, dtype=np.float64)
    if bounds.shape != (2, 3):
        raise ValueError(f"bounds must have shape (2, 3), got {bounds.shape}")
    grow = margin * (bounds[1] - bounds[0])
    return np.all((points >= bounds[0] - grow) & (points <= bounds[1] + grow), axis=1)


def _rectified_points(rect, C1, u, v, d):
    """World points of rectified pixels ``(u, v)`` of view 1 with disparities ``d``.

    In the rectified pair ``z = f B / (d - (K1[0, 2] - K2[0, 2]))`` and
    ``X = C1 + z R^T K1^-1 (u, v, 1)^T`` (eq. (2.5) for the rectified camera).
    """
    dd = np.asarray(d, dtype=np.float64) - (rect.K1[0, 2] - rect.K2[0, 2])
    with np.errstate(divide="ignore"):
        z = rect.K1[0, 0] * rect.baseline / dd
    K = rect.K1
    xn = (u - K[0, 2]) / K[0, 0] * z  # rectified camera frame (x, y, z); K1 has no skew
    yn = (v - K[1, 2]) / K[1, 1] * z
    R = rect.R
    C1 = np.asarray(C1, dtype=np.float64).reshape(3)
    return np.stack([C1[k] + R[0, k] * xn + R[1, k] * yn + R[2, k] * z for k in range(3)], axis=1)


def _inside_images(disparity, rect, shape1, shape2):
    """Pixels with a positive disparity whose both ends map inside the original images."""
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(disparity) & (disparity > 0)
    v, u = np.nonzero(ok)
    good = np.ones(len(u), dtype=bool)
    for H, du, (hh, ww) in ((rect.H1, 0.0, shape1), (rect.H2, disparity[v, u], shape2)):
        x = apply_homography(np.linalg.inv(H), np.stack([u - du, v], axis=1).astype(np.float64))
        good &= (x[:, 0] >= -0.5) & (x[:, 1] >= -0.5) & (x[:, 0] <= ww - 0.5) & (x[:, 1] <= hh - 0.5)
    ok[v[~good], u[~good]] = False
    return ok


def _sample_mask(mask, x):
    """mask[round(y), round(x)] for (N, 2) points, False outside."""
    h, w = mask.shape
    c = np.rint(x).astype(np.intp)
    inside = (c[:, 0] >= 0) & (c[:, 1] >= 0) & (c[:, 0] < w) & (c[:, 1] < h)
    out = np.zeros(len(x), dtype=bool)
    out[inside] = mask[c[inside, 1], c[inside, 0]]
    return out


def _filtered_disparity(left, right, dmin, dmax, *, block_size, uniqueness_ratio, mode, lr_max_diff,
                        speckle_size, speckle_diff):
    lo, n = _num_disparities(dmin, dmax)
    dL, dR = sgbm_left_right(left, right, min_disparity=lo, num_disparities=n, block_size=block_size,
                             uniqueness_ratio=uniqueness_ratio, mode=mode)
    d = left_right_check(dL, dR, max_diff=lr_max_diff)
    if speckle_size > 0:
        d = filter_speckles(d, max_size=speckle_size, max_diff=speckle_diff)
    return d, (lo, lo + n - 1)


def coarse_disparity_range(left, right, wide_range, *, mask=None, scale=4, block_size=5,
                           uniqueness_ratio=10, mode="3way", percentiles=(1.0, 99.0), min_valid=0.002):
    """Disparity range from a downsampled SGBM pass over a wide range.

    Parameters
    ----------
    left, right : (h, w[, 3]) uint8 ndarray
        Rectified images.
    wide_range : (float, float)
        Full-resolution disparity interval to search at coarse scale.
    mask : (h, w) bool ndarray, optional
        Rectified foreground of the left view; only its pixels vote.
    scale : int
        Downsampling factor.
    percentiles : (float, float)
        Robust extremes of the coarse disparities that are kept.
    min_valid : float
        Fraction of coarse pixels that must be valid; else None is returned.

    Returns
    -------
    (dmin, dmax) in full-resolution pixels, or None.
    """
    if scale < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    lo, hi = wide_range
    if not hi > lo:
        raise ValueError(f"wide_range must be increasing, got {wide_range!r}")
    h, w = left.shape[:2]
    size = (max(1, int(round(w / scale))), max(1, int(round(h / scale))))
    sl = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
    sr = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
    sx = size[0] / w
    d, _ = _filtered_disparity(sl, sr, lo * sx, hi * sx, block_size=block_size, uniqueness_ratio=uniqueness_ratio,
                               mode=mode, lr_max_diff=1.0, speckle_size=max(4, (size[0] * size[1]) // 2000),
                               speckle_diff=1.0)
    valid = np.isfinite(d)
    if mask is not None:
        m = cv2.resize(np.asarray(mask, dtype=np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
        valid &= m
    if valid.sum() < max(10, min_valid * d.size):
        return None
    p_lo, p_hi = np.percentile(d[valid], percentiles)
    return float(p_lo / sx), float(p_hi / sx)


@dataclass(frozen=True)
class ViewMatches:
    """Result of :func:`match_views`.

    Attributes
    ----------
    x1, x2 : (N, 2) float64 ndarray
        Matches in original pixel coordinates.
    rect : Rectification
        Rectification used (``H2`` includes the disparity shift).
    disparity : (h, w) float32 ndarray
        Final rectified disparity of view 1 (NaN invalid), ``u2 = u1 - d``.
    disparity_range : (int, int)
        Range searched by SGBM, in the disparity of ``rect``.
    range_source : str
        "bounds", "coarse" or "wide".
    """

    x1: np.ndarray = field(repr=False)
    x2: np.ndarray = field(repr=False)
    rect: Rectification
    disparity: np.ndarray = field(repr=False)
    disparity_range: tuple[int, int]
    range_source: str


def match_views(image1, image2, K1, R1, C1, K2, R2, C2, *, bounds=None, foreground1=None, foreground2=None,
                block_size=5, uniqueness_ratio=10, mode="3way", lr_max_diff=1.0, speckle_size=None,
                speckle_diff=1.0, margin=8.0, coarse_scale=4, wide_depth_factor=2.0, box_margin=0.05):
    """Dense matches between two calibrated views (rectify, SGBM, LR check, speckles, map back).

    Parameters
    ----------
    image1, image2 : (H_i, W_i, 3) or (H_i, W_i) uint8 ndarray
    K1, R1, C1, K2, R2, C2 : cameras ``P = K R [I | -C]``.
    bounds : (2, 3) array_like, optional
        World box of the scene; sets the disparity search range. Without it
        a coarse pass at ``1/coarse_scale`` resolution searches the
        disparities of depths ``z0 / wide_depth_factor .. z0 *
        wide_depth_factor`` around the optical axes' convergence ``z0``.
    foreground1, foreground2 : (H_i, W_i) bool ndarray, optional
        Only matches with both ends on foreground pixels are kept (e.g. not
        on Middlebury's black background).
    block_size, uniqueness_ratio, mode : see :func:`sgbm_disparity`.
    lr_max_diff : float
        Left-right tolerance (pixels).
    speckle_size : int, optional
        Largest speckle removed; default ``area / 3000`` of the rectified image.
    speckle_diff : float
        Speckle connectivity step, pixels.
    margin : float
        Pixels added on both ends of the disparity range.
    box_margin : float or None
        With ``bounds``: matches whose triangulated point lies outside the
        box grown by this fraction of its size on every side are dropped
        (None: keep them).

    Returns
    -------
    ViewMatches
    """
    image1, image2 = _check_images(image1, image2, foreground1, foreground2)
    size1 = (image1.shape[1], image1.shape[0])
    size2 = (image2.shape[1], image2.shape[0])
    rect = rectify_pair(K1, R1, C1, K2, R2, C2, size1, size2)
    C1 = np.asarray(C1, dtype=np.float64).reshape(3)
    C2 = np.asarray(C2, dtype=np.float64).reshape(3)
    sgbm = {"block_size": block_size, "uniqueness_ratio": uniqueness_ratio, "mode": mode}
    drange = None if bounds is None else disparity_range_from_box(rect, C1, bounds)
    source = "bounds"
    if drange is None:
        wide = _wide_disparity_range(rect, C1, R1, C2, R2, wide_depth_factor)
        drange = _coarse_or_wide_range(rect, image1, image2, foreground1, wide, coarse_scale, sgbm)
        source = "coarse" if drange is not None else "wide"
        drange = wide if drange is None else drange
    dmin, dmax = drange[0] - margin, drange[1] + margin
    # shift so the search starts at 0 (the canvas of view 2 moves; matches do not)
    shift = float(np.floor(dmin)) - 1.0
    rect = shift_second_view(rect, shift)
    left = warp_to_rectified(image1, rect.H1, rect.size)
    right = warp_to_rectified(image2, rect.H2, rect.size)
    if speckle_size is None:
        speckle_size = max(10, (rect.size[0] * rect.size[1]) // 3000)
    d, searched = _filtered_disparity(left, right, dmin - shift, dmax - shift, lr_max_diff=lr_max_diff,
                                      speckle_size=speckle_size, speckle_diff=speckle_diff, **sgbm)
    d = _valid_disparity(d, rect, C1, image1.shape[:2], image2.shape[:2], bounds, box_margin)
    x1, x2 = disparity_to_matches(d, rect.H1, rect.H2)
    keep = np.ones(len(x1), dtype=bool)
    if foreground1 is not None:
        keep &= _sample_mask(np.asarray(foreground1, bool), x1)
    if foreground2 is not None:
        keep &= _sample_mask(np.asarray(foreground2, bool), x2)
    return ViewMatches(x1[keep], x2[keep], rect, d, (int(searched[0] + shift), int(searched[1] + shift)), source)


def _check_images(image1, image2, foreground1, foreground2):
    """The two images as arrays, after checking dtypes and shapes (foreground masks: the images' shape)."""
    image1 = np.asarray(image1)
    image2 = np.asarray(image2)
    for name, img in (("image1", image1), ("image2", image2)):
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise ValueError(f"{name} must be a uint8 (H, W[, 3]) image, got {img.shape} {img.dtype}")
    if image1.ndim != image2.ndim:
        raise ValueError("image1 and image2 must both be colour or both grey")
    for name, fg, img in (("foreground1", foreground1, image1), ("foreground2", foreground2, image2)):
        if fg is not None and np.shape(fg) != img.shape[:2]:
            raise ValueError(f"{name} must have shape {img.shape[:2]}, got {np.shape(fg)}")
    return image1, image2


def _wide_disparity_range(rect, C1, R1, C2, R2, wide_depth_factor):
    """Disparities of the depths ``z0 / wide_depth_factor .. z0 * wide_depth_factor`` around the optical
    axes' convergence ``z0``; from 2 baselines to infinity when the axes do not converge in front."""
    X0 = optical_axes_convergence(C1, np.asarray(R1)[2], C2, np.asarray(R2)[2])
    if X0 is not None:
        z0 = float(((X0 - C1) @ rect.R.T)[2])
    if X0 is None or not z0 > 0:
        return (float(rect.disparity_of_depth(1e12)), float(rect.disparity_of_depth(2.0 * rect.baseline)))
    return (float(rect.disparity_of_depth(z0 * wide_depth_factor)), float(rect.disparity_of_depth(z0 / wide_depth_factor)))


def _coarse_or_wide_range(rect, image1, image2, foreground1, wide, coarse_scale, sgbm):
    """The disparity range a coarse pass over ``wide`` finds (widened by 10 % on both ends), or None."""
    # bring the wide range near zero to keep the padded canvases small
    r0 = shift_second_view(rect, wide[0])
    left = warp_to_rectified(image1, r0.H1, r0.size)
    right = warp_to_rectified(image2, r0.H2, r0.size)
    fgr = None if foreground1 is None else warp_to_rectified(np.asarray(foreground1, bool), r0.H1, r0.size,
                                                             interpolation="nearest")
    coarse = coarse_disparity_range(left, right, (0.0, wide[1] - wide[0]), mask=fgr, scale=coarse_scale, **sgbm)
    if coarse is None:
        return None
    drange = (coarse[0] + wide[0], coarse[1] + wide[0])
    extra = 0.1 * (drange[1] - drange[0])
    return (drange[0] - extra, drange[1] + extra)


def _valid_disparity(d, rect, C1, shape1, shape2, bounds, box_margin):
    """``d`` with NaN where a match leaves an image or (with ``bounds`` and ``box_margin``) its
    triangulated point leaves the box grown by ``box_margin``."""
    valid = _inside_images(d, rect, shape1, shape2)
    if bounds is not None and box_margin is not None:
        v, u = np.nonzero(valid)
        out = ~points_in_box(_rectified_points(rect, C1, u, v, d[v, u]), bounds, margin=box_margin)
        valid[v[out], u[out]] = False
    return np.where(valid, d, np.float32(np.nan))
