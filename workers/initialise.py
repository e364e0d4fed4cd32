"""Initialisation of one main camera, thesis section 3.3.

Projection of the correspondences (3.3.1), the initial data visibility
(eq. (3.4)), the initial visibility by a "blind" max-flow (3.3.2,
eqs. (3.5)-(3.7)), the initial depths (3.3.3, eq. (3.8)) and the image
contrast (3.3.4). Pure array kernels: no I/O.

Pixel indices are row-major linear indices ``p = row * width + col`` (the
thesis, written for MATLAB, uses the column-major ``round(x) + round(y) h``).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from depfusion.workers import geometry
from depfusion.workers.maxflow_grid import binary_maxflow

__all__ = [
    "project_points",
    "data_visibility",
    "mean_depth",
    "data_penalty",
    "initial_visibility",
    "image_contrast",
]


def _shape2(shape, name="shape"):
    try:
        h, w = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (H, W), got {shape!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"{name} must be positive, got {shape!r}")
    return h, w


def check_pixel_index(pixel_index, n_pixels, name="pixel_index"):
    """A 1-D int64 array of row-major pixel indices in ``[0, n_pixels)`` or -1 (outside)."""
    idx = np.asarray(pixel_index)
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"{name} must be a 1-D integer array, got {idx.shape} {idx.dtype}")
    if idx.size and (idx.min() < -1 or idx.max() >= n_pixels):
        raise ValueError(f"{name} must be -1 or in [0, {n_pixels}), got [{idx.min()}, {idx.max()}]")
    return idx.astype(np.int64, copy=False)


def _data_mask(data_vis, name="data_vis"):
    """Bool mask of data support from a bool map or a 0/2 map of eq. (3.4)."""
    a = np.asarray(data_vis)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a (H, W) array, got shape {a.shape}")
    if a.dtype == bool:
        return a
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must be bool or integer 0/2, got dtype {a.dtype}")
    if not np.all((a == 0) | (a == 2)):
        raise ValueError(f"{name} must contain only 0 and 2 (eq. (3.4)), got {np.unique(a)[:8]}")
    return a == 2


def project_points(K, R, C, X, width, height):
    """Project correspondences into a camera and round to pixels, eqs. (3.1)-(3.3).

    ``lambda (x, y, 1)^T = P (X, 1)^T`` with ``P = K R [I | -C]``; the pixel is
    ``(round(x), round(y))`` with halves rounded up (``floor(x + 0.5)``, as
    MATLAB's ``round`` for the non-negative coordinates that matter) and its
    row-major index ``p = round(y) * width + round(x)``.

    Parameters
    ----------
    K, R : (3, 3) array_like
        Internal parameters and rotation (world to camera).
    C : (3,) array_like
        Camera centre.
    X : (N, 3) array_like
        World points.
    width, height : int
        Image size in pixels.

    Returns
    -------
    pixel_index : (N,) ndarray of int64
        Linear pixel index, or -1 for points behind the camera (``lambda <= 0``),
        not finite, or rounding outside the image (3.5.1: "such points ignored").
    depth : (N,) ndarray of float64
        ``lambda`` of every point (also of the ignored ones).
    """
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise ValueError(f"width and height must be positive, got {width} x {height}")
    pixels, depth = geometry.project(K, R, C, X)  # eq. (3.1), (3.3)
    with np.errstate(invalid="ignore"):
        col = np.floor(pixels[:, 0] + 0.5)
        row = np.floor(pixels[:, 1] + 0.5)
        ok = (
            np.isfinite(col) & np.isfinite(row) & (depth > 0)
            & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        )
    index = np.full(depth.shape, -1, dtype=np.int64)
    index[ok] = row[ok].astype(np.int64) * width + col[ok].astype(np.int64)
    return index, depth


def data_visibility(pixel_index, shape):
    """Initial data visibility ``V(0)``, eq. (3.4).

    Parameters
    ----------
    pixel_index : (N,) array_like of int
        Row-major pixel index of every correspondence, -1 to ignore.
    shape : (H, W)

    Returns
    -------
    data_vis : (H, W) ndarray of uint8
        2 where at least one correspondence projects, else 0.
    """
    h, w = _shape2(shape)
    idx = check_pixel_index(pixel_index, h * w)
    out = np.zeros(h * w, dtype=np.uint8)
    out[idx[idx >= 0]] = 2  # eq. (3.4)
    return out.reshape(h, w)


def mean_depth(pixel_index, depth, shape):
    """Initial depths: mean of the projected depths per pixel, eq. (3.8).

    Parameters
    ----------
    pixel_index : (N,) array_like of int
        Row-major pixel index, -1 to ignore.
    depth : (N,) array_like of float
        Projected depth ``lambda`` of each correspondence.
    shape : (H, W)

    Returns
    -------
    depth_map : (H, W) ndarray of float32
        ``(1/K) sum_j lambda_p(X_j)`` over the K correspondences in the pixel
        (a counter and a sum per pixel); 0 where K = 0.
    """
    h, w = _shape2(shape)
    idx = check_pixel_index(pixel_index, h * w)
    depth = np.asarray(depth, dtype=np.float64).reshape(-1)
    if depth.shape != idx.shape:
        raise ValueError(f"depth must have one value per pixel_index: {depth.shape} != {idx.shape}")
    ok = idx >= 0
    if not np.all(np.isfinite(depth[ok])):
        raise ValueError("depth must be finite where pixel_index >= 0")
    count = np.bincount(idx[ok], minlength=h * w)
    total = np.bincount(idx[ok], weights=depth[ok], minlength=h * w)
    out = np.zeros(h * w, dtype=np.float64)
    np.divide(total, count, out=out, where=count > 0)  # eq. (3.8)
    return out.reshape(h, w).astype(np.float32)


def data_penalty(data_vis, *, alpha=1.0 / 3.0, beta=0.05, data_blur_sigma_px=2.0):
    """Max-flow penalty ``D_data`` of the data visibility, eq. (3.5).

    Reading of eq. (3.5). Printed as ``G (x) (1 - alpha/2 + alpha/2 V(0) + beta)``,
    the bracket taken literally is 0.91 without data and 1.24 with data, i.e.
    larger than 1 and *higher* where data are, which under eq. (2.72) (higher
    ``D'`` -> ``C = 0``) would hide the data. The consistent reading is the
    visibility score ``s = (1 - alpha)/2 + (alpha/2) V(0) + beta``: symmetric
    around 1/2 (``(1 -/+ alpha)/2`` for V = 0 / 2), ``alpha`` its contrast and
    ``beta > 0`` a shift "towards v = 1" (more holes filled), as the text says.
    The penalty for ``C = 1`` is its complement, blurred:

        D_data = G(sigma^2) (x) (1 - s) = G (x) ((1 + alpha)/2 - beta - (alpha/2) V(0))

    With the defaults a data pixel inside data gets 0.26, a pixel far from
    data 0.59; without interaction a pixel becomes visible where the blurred
    V(0) exceeds ``1 - 2 beta / alpha`` (0.55), so holes between data fill
    while areas far from data stay invisible. The Gaussian is normalised and
    uses ``mode='nearest'`` at the image border.

    Parameters
    ----------
    data_vis : (H, W) array_like
        Data visibility: bool, or uint8 with values 0/2 (eq. (3.4)).
    alpha, beta, data_blur_sigma_px : float
        ``alpha``, ``beta`` and the Gaussian sigma (pixels) of eq. (3.5);
        ``data_blur_sigma_px = 0`` means no blur.

    Returns
    -------
    penalty : (H, W) ndarray of float32, in [0, 1]
    """
    data = _data_mask(data_vis)
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if not -1.0 < beta < 1.0:
        raise ValueError(f"beta must be in (-1, 1), got {beta}")
    if not data_blur_sigma_px >= 0:
        raise ValueError(f"data_blur_sigma_px must be >= 0, got {data_blur_sigma_px}")
    v0 = 2.0 * data.astype(np.float64)
    if data_blur_sigma_px > 0:
        v0 = ndimage.gaussian_filter(v0, data_blur_sigma_px, mode="nearest")  # G(sigma^2) (x)
    penalty = (1.0 + alpha) / 2.0 - beta - 0.5 * alpha * v0  # eq. (3.5), complement of the score
    return np.clip(penalty, 0.0, 1.0).astype(np.float32)


def initial_visibility(
    data_vis, *, alpha=1.0 / 3.0, beta=0.05, data_blur_sigma_px=2.0, maxflow_smoothness=0.15
):
    """Initial visibility ``V*(0)`` by a blind max-flow, eqs. (3.5)-(3.7).

    ``C = maxflow(D_data, nu)`` (eq. (3.6), ``D_data`` from :func:`data_penalty`),
    then (eq. (3.7)) ``v = 2`` where data, ``v = 1`` where ``C = 1`` without
    data, ``v = 0`` otherwise.

    Parameters
    ----------
    data_vis : (H, W) array_like
        Data visibility ``V(0)``: bool, or uint8 0/2.
    alpha, beta, data_blur_sigma_px : float
        See :func:`data_penalty`.
    maxflow_smoothness : float
        ``nu`` of eq. (2.71).

    Returns
    -------
    visibility : (H, W) ndarray of uint8 in {0, 1, 2}
    """
    data = _data_mask(data_vis)
    penalty = data_penalty(data, alpha=alpha, beta=beta, data_blur_sigma_px=data_blur_sigma_px)
    cut = binary_maxflow(penalty, maxflow_smoothness)  # eq. (3.6)
    out = np.where(data, 2, np.where(cut, 1, 0)).astype(np.uint8)  # eq. (3.7)
    return out


def image_contrast(image, *, normalisation="max"):
    """Image contrast, thesis 3.3.4.

    Per colour channel the standard deviation of the 3 x 3 neighbourhood
    (population std, ``sqrt(E[x^2] - E[x]^2)`` from uniform filters, border
    ``mode='reflect'`` like MATLAB's ``stdfilt``), then the mean over the
    channels, then normalised to ``[0, 1]``.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) ndarray of uint8
    normalisation : {"max", "absolute"}
        ``"max"`` (default): divide by the image's largest contrast (an image
        without contrast gives 0 everywhere). ``"absolute"``: colours in
        ``[0, 1]`` divided by 0.5, the largest possible std, so values are
        comparable between images (the thesis' Figure 3.3 peaks at about
        0.3, which suggests this reading).

    Returns
    -------
    contrast : (H, W) ndarray of float32 in [0, 1]
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"image must be a uint8 (H, W[, 3]) array, got {image.shape} {image.dtype}")
    if normalisation not in ("max", "absolute"):
        raise ValueError(f"normalisation must be 'max' or 'absolute', got {normalisation!r}")
    x = image.astype(np.float64) / 255.0
    if x.ndim == 2:
        x = x[:, :, None]
    size = (3, 3, 1)
    m1 = ndimage.uniform_filter(x, size=size, mode="reflect")
    m2 = ndimage.uniform_filter(x * x, size=size, mode="reflect")
    std = np.sqrt(np.clip(m2 - m1 * m1, 0.0, None))
    std[std < 1e-7] = 0.0  # rounding noise of E[x^2] - E[x]^2 in flat areas
    contrast = std.mean(axis=2)
    if normalisation == "max":
        top = contrast.max()
        if top > 0:
            contrast = contrast / top
    else:
        contrast = np.clip(contrast / 0.5, 0.0, 1.0)
    return contrast.astype(np.float32)
