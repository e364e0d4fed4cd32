"""Semi-global block matching and its filters (step 3 of :mod:`.stereo`).

:func:`sgbm_disparity` (OpenCV's SGBM) in both directions, :func:`left_right_check` and
:func:`filter_speckles`, on rectified images; disparities as in :mod:`.stereo`.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["sgbm_disparity", "sgbm_left_right", "left_right_check", "filter_speckles"]

_MODES = {
    "sgbm": cv2.StereoSGBM_MODE_SGBM,
    "3way": cv2.StereoSGBM_MODE_SGBM_3WAY,
    "hh": cv2.StereoSGBM_MODE_HH,
    "hh4": cv2.StereoSGBM_MODE_HH4,
}



def _num_disparities(dmin, dmax):
    lo = int(np.floor(dmin))
    n = int(np.ceil(dmax)) - lo + 1
    n = max(16, 16 * int(np.ceil(n / 16)))
    return lo, n


def sgbm_disparity(left, right, *, min_disparity, num_disparities, block_size=5, uniqueness_ratio=10,
                   mode="3way", disp12_max_diff=-1, pre_filter_cap=63):
    """Sub-pixel SGBM disparity of a rectified pair (``cv2.StereoSGBM``).

    ``P1 = 8 c b^2`` and ``P2 = 32 c b^2`` for ``c`` channels and block size
    ``b``. No speckle filtering inside (see :func:`filter_speckles`). The
    images are padded so that no column is lost to the search range.

    Parameters
    ----------
    left, right : (H, W) or (H, W, 3) uint8 ndarray
        Rectified images; ``left[v, u]`` matches ``right[v, u - d]``.
    min_disparity : int
        Smallest disparity searched (may be negative).
    num_disparities : int
        Size of the search range, a positive multiple of 16.
    block_size : int
        Odd matching window size.
    uniqueness_ratio : int
        Percent margin of the best over the second best cost.
    mode : {"3way", "sgbm", "hh", "hh4"}
    disp12_max_diff : int
        cv2's internal left-right check (-1: off).

    Returns
    -------
    disparity : (H, W) float32 ndarray
        Disparity with 1/16 px resolution, NaN where invalid.
    """
    left = np.asarray(left)
    right = np.asarray(right)
    if left.shape != right.shape or left.ndim not in (2, 3) or left.dtype != np.uint8 or right.dtype != np.uint8:
        raise ValueError(f"left and right must be uint8 images of one shape, got {left.shape} {left.dtype} "
                         f"and {right.shape} {right.dtype}")
    num_disparities = int(num_disparities)
    if num_disparities <= 0 or num_disparities % 16:
        raise ValueError(f"num_disparities must be a positive multiple of 16, got {num_disparities}")
    if block_size < 1 or block_size % 2 == 0:
        raise ValueError(f"block_size must be odd and positive, got {block_size}")
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {sorted(_MODES)}, got {mode!r}")
    min_disparity = int(min_disparity)
    channels = 1 if left.ndim == 2 else left.shape[2]
    matcher = cv2.StereoSGBM_create(
        minDisparity=min_disparity,
        numDisparities=num_disparities,
        blockSize=int(block_size),
        P1=8 * channels * block_size**2,
        P2=32 * channels * block_size**2,
        disp12MaxDiff=int(disp12_max_diff),
        preFilterCap=int(pre_filter_cap),
        uniquenessRatio=int(uniqueness_ratio),
        speckleWindowSize=0,
        speckleRange=0,
        mode=_MODES[mode],
    )
    max_d = min_disparity + num_disparities - 1
    pad = max(max_d, -min_disparity, 0) + block_size
    width = left.shape[1]
    pads = ((0, 0), (pad, pad)) + (((0, 0),) if left.ndim == 3 else ())
    raw = matcher.compute(np.pad(left, pads), np.pad(right, pads))[:, pad:pad + width]
    disp = raw.astype(np.float32) / 16.0
    disp[raw < min_disparity * 16] = np.nan
    return disp


def sgbm_left_right(left, right, **kwargs):
    """SGBM disparities of both views of a rectified pair.

    The right view's map comes from matching the mirrored images
    (``right`` flipped as the left image): pixel ``(u, v)`` of ``right``
    matches ``(u + dR, v)`` of ``left``.

    Returns
    -------
    dL, dR : (H, W) float32 ndarray
        Same disparity sign convention, NaN invalid. ``kwargs`` go to
        :func:`sgbm_disparity`.
    """
    dL = sgbm_disparity(left, right, **kwargs)
    dR = sgbm_disparity(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]), **kwargs)
    return dL, np.ascontiguousarray(dR[:, ::-1])


def left_right_check(disp_left, disp_right, *, max_diff=1.0):
    """Keep disparities the right view confirms (left-right consistency).

    Pixel ``(u, v)`` with disparity ``d`` is kept when the right view's
    disparity at ``(round(u - d), v)`` differs from ``d`` by at most
    ``max_diff``.

    Parameters
    ----------
    disp_left, disp_right : (H, W) array_like
        Disparities of the left and right rectified views (NaN invalid),
        both with ``u_right = u_left - d``.
    max_diff : float
        Tolerance in pixels.

    Returns
    -------
    disparity : (H, W) float32 ndarray
        ``disp_left`` with inconsistent pixels set to NaN.
    """
    dl = np.asarray(disp_left, dtype=np.float32)
    dr = np.asarray(disp_right, dtype=np.float32)
    if dl.ndim != 2 or dl.shape != dr.shape:
        raise ValueError(f"disp_left and disp_right must be 2-D of one shape, got {dl.shape} and {dr.shape}")
    if not max_diff >= 0:
        raise ValueError(f"max_diff must be >= 0, got {max_diff}")
    h, w = dl.shape
    u = np.arange(w, dtype=np.float32)[None, :]
    with np.errstate(invalid="ignore"):
        ur = np.rint(u - dl)
    inside = np.isfinite(ur) & (ur >= 0) & (ur <= w - 1)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    other = np.full((h, w), np.nan, dtype=np.float32)
    other[inside] = dr[rows[inside], ur[inside].astype(np.intp)]
    with np.errstate(invalid="ignore"):
        ok = inside & (np.abs(dl - other) <= max_diff)
    return np.where(ok, dl, np.float32(np.nan)).astype(np.float32)


def filter_speckles(disparity, *, max_size=100, max_diff=1.0):
    """Remove small connected blobs of disparity (``cv2.filterSpeckles``).

    Neighbouring pixels belong to one blob when their disparities differ by
    at most ``max_diff``; blobs of at most ``max_size`` pixels become NaN.

    Parameters
    ----------
    disparity : (H, W) array_like
        NaN invalid; values must lie within +-2047.
    max_size : int
        Largest blob (pixels) that is removed.
    max_diff : float
        Disparity step (pixels) that still connects neighbours.

    Returns
    -------
    disparity : (H, W) float32 ndarray
    """
    d = np.asarray(disparity, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D, got shape {d.shape}")
    if max_size < 0:
        raise ValueError(f"max_size must be >= 0, got {max_size}")
    valid = np.isfinite(d)
    if valid.any() and np.abs(d[valid]).max() > 2047:
        raise ValueError("disparity values must lie within +-2047 for filter_speckles")
    sentinel = -32768
    fixed = np.full(d.shape, sentinel, dtype=np.int16)
    fixed[valid] = np.rint(d[valid] * 16).astype(np.int16)
    cv2.filterSpeckles(fixed, sentinel, int(max_size), int(round(max_diff * 16)))
    return np.where(fixed == sentinel, np.float32(np.nan), d).astype(np.float32)
