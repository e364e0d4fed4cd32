"""Visibility estimation of one main camera, thesis section 3.6.

Penalty functions for the max-flow of eq. (2.71) -- the image colour error
(3.6.1, eq. (3.23)), the local depth error with residual (3.6.2,
eqs. (3.24)-(3.26)), the invisible colour histogram (3.6.3, eqs. (3.27),
(3.28)) -- and the two max-flow passes with data hiding (3.6.4).

Visibility labels: 0 hidden, 1 interpolated, 2 data-supported.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from depfusion.workers import _visibility_kernels as _vk
from depfusion.workers.initialise import check_pixel_index
from depfusion.workers.maxflow_grid import binary_maxflow
from depfusion.workers.options import DepthErrorReference

__all__ = [
    "gather_colours",
    "image_colour_error",
    "residual_sigma",
    "depth_error_8",
    "invisible_histogram",
    "estimate_visibility",
    "far_side_colour_test",
    "colour_consistent",
]


def _image(image, name):
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} must be a (H, W, 3) uint8 array, got {image.shape} {image.dtype}")
    return image


def _map(a, shape, name, dtype=np.float64):
    a = np.asarray(a)
    if a.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {a.shape}")
    return a.astype(dtype, copy=False)


def _float_dtype(a):
    """float32 and float64 maps are read as they are (the kernels widen element by element), others as float64."""
    dt = np.asarray(a).dtype
    return dt if dt in (np.float32, np.float64) else np.float64


def gather_colours(image, pixel_index):
    """Colours of an image at row-major pixel indices.

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8
    pixel_index : (N,) array_like of int
        -1 for points not in the image.

    Returns
    -------
    colours : (N, 3) ndarray of uint8
        0 where ``pixel_index`` is -1.
    """
    image = _image(image, "image")
    h, w, _ = image.shape
    idx = check_pixel_index(pixel_index, h * w, "pixel_index")
    flat = image.reshape(-1, 3)
    out = np.zeros((idx.size, 3), dtype=np.uint8)
    ok = idx >= 0
    out[ok] = flat[idx[ok]]
    return out


def image_colour_error(image_i, pixel_index_i, colours_j, *, sigma_image_sq=0.16):
    """Image colour error penalty ``D_Ierr``, eq. (3.23).

    ``d_p = 1 / (2 sigma_I^2 |chi_p|) sum_{(q, j) in chi_p} ||I_i(p) - I_j(q)||^2``:
    the squared colour difference (colours in [0, 1], summed over the three
    channels) between pixel ``p`` of camera i and the pixel of each
    correspondence projecting to ``p`` in its other camera, averaged with a
    collector and a counter per pixel, then clipped to [0, 1]. Pixels without
    correspondences get 0.

    Note: the thesis gives ``sigma_I^2 = 0.16`` "so that 1/(2 sigma_I^2) = 30";
    these disagree (0.16 gives 3.125; 30 needs sigma_I^2 = 1/60). The option
    value is used as given.

    Parameters
    ----------
    image_i : (H, W, 3) ndarray of uint8
        Image of camera i.
    pixel_index_i : (N,) array_like of int
        Row-major pixel of each correspondence in camera i; -1 to ignore (set
        it to -1 also where the other projection is outside its image or not
        visible there). Correspondences of several pairs may be concatenated.
    colours_j : (N, 3) array_like
        Colour of each correspondence in its other camera: uint8 (scaled by
        1/255) or float already in [0, 1] (e.g. from :func:`gather_colours`).
    sigma_image_sq : float
        ``sigma_I^2 > 0``.

    Returns
    -------
    penalty : (H, W) ndarray of float32 in [0, 1]
    """
    image_i = _image(image_i, "image_i")
    h, w, _ = image_i.shape
    idx = check_pixel_index(pixel_index_i, h * w, "pixel_index_i")
    colours_j = np.asarray(colours_j)
    if colours_j.shape != (idx.size, 3):
        raise ValueError(f"colours_j must have shape ({idx.size}, 3), got {colours_j.shape}")
    scale = colours_j.dtype == np.uint8
    if scale:
        cj = colours_j
    else:
        cj = colours_j.astype(np.float64)
        if cj.size and (not np.all(np.isfinite(cj)) or cj.min() < 0 or cj.max() > 1):
            raise ValueError("colours_j of float dtype must lie in [0, 1]")
    if not sigma_image_sq > 0:
        raise ValueError(f"sigma_image_sq must be > 0, got {sigma_image_sq}")
    ok = idx >= 0
    if not ok.all():
        idx, cj = idx[ok], cj[ok]
    # compiled (depfusion.workers._visibility_kernels): the squared differences summed per pixel in the order of
    # the correspondences, as np.bincount(p, weights=...) over the (N, 3) float64 colours did
    collector, counter = _vk.colour_error_sums(image_i.reshape(-1, 3), idx, cj, scale, h * w)
    mean = np.zeros(h * w)
    np.divide(collector, counter, out=mean, where=counter > 0)
    penalty = mean / (2.0 * sigma_image_sq)  # eq. (3.23)
    return np.clip(penalty, 0.0, 1.0).reshape(h, w).astype(np.float32)


def residual_sigma(residual, depth, visible, *, sigma_lambda0_sq=1e-4, max_ratio=10.0):
    """Per-pixel depth variance ``Sigma_lambda`` from the solver residual, eqs. (3.25)-(3.26).

    Eq. (3.26) reads ``Sigma_lambda = sigma_lambda0^2 / Lambda_res`` with the
    residual ``Lambda_res`` of eq. (3.25) normalised by the total relative
    residual. The thesis gives no value of ``sigma_lambda0`` and no unit, and
    a squared depth difference scales with the depth squared, so we make both
    scale-free: the residual is taken relative to its median over the visible
    pixels (the normalisation of (3.25) then cancels), and the variance is
    relative to the depth::

        Sigma_p = sigma_lambda0^2 * lambda_p^2 / clip(|Lambda_res,p| / median|Lambda_res|, 1/max_ratio, max_ratio)

    so a pixel of typical residual tolerates depth differences of about
    ``sigma_lambda0 * lambda`` to its neighbours, and one with a ten times
    larger residual (a likely outlier, 2.3) tolerates about a third of that.

    Parameters
    ----------
    residual : (H, W) array_like of float
        ``Lambda_res`` mapped to the pixels (any sign; its magnitude is used).
    depth : (H, W) array_like of float
        Depths ``lambda`` after the solve.
    visible : (H, W) array_like of bool
        Pixels with ``v >= 1`` (the unknowns of the solve).
    sigma_lambda0_sq : float
        ``sigma_lambda0^2``, a relative variance (``1e-4``: 1% of the depth).
    max_ratio : float
        Bound of the residual ratio either way (> 1); an implementation guard.

    Returns
    -------
    sigma_sq : (H, W) ndarray of float32
        ``(sigma^i_lambda,p)^2`` in depth units squared for :func:`depth_error_8`;
        1 at invisible pixels (unused there).
    """
    residual = np.abs(np.asarray(residual, dtype=np.float64))
    depth = np.asarray(depth, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    if residual.shape != depth.shape or visible.shape != depth.shape:
        raise ValueError(f"residual, depth and visible must have one shape, got {residual.shape}, {depth.shape}, {visible.shape}")
    if not np.all(np.isfinite(residual)):
        raise ValueError("residual must be finite")
    if not sigma_lambda0_sq > 0:
        raise ValueError(f"sigma_lambda0_sq must be > 0, got {sigma_lambda0_sq}")
    if not max_ratio > 1:
        raise ValueError(f"max_ratio must be > 1, got {max_ratio}")
    ok = visible & (depth > 0)
    median = float(np.median(residual[ok])) if ok.any() else 0.0
    ratio = residual / median if median > 0 else np.ones_like(residual)  # eq. (3.25), normalised
    ratio = np.clip(ratio, 1.0 / max_ratio, max_ratio)
    sigma_sq = np.ones(depth.shape)
    sigma_sq[ok] = sigma_lambda0_sq * depth[ok] ** 2 / ratio[ok]  # eq. (3.26)
    return sigma_sq.astype(np.float32)


def depth_error_8(depth, visible, residual_sigma_sq, *, reference=DepthErrorReference.PLANAR):
    """Local depth error with residual ``D_Lambda_err``, eq. (3.24).

    ``d_p = 1 / (2 (sigma_lambda,p)^2 |N(p|V)|) sum_{q in N8(p|V)} (lambda_p - lambda_q)^2``
    over the visible 8-neighbours (Figure 3.11) of a visible pixel ``p``. Not
    clipped here (the caller's sum in :func:`estimate_visibility` is).

    ``reference`` (``FusionOptions.depth_error_reference``) says what
    ``lambda_p`` is compared with. ``"thesis"``: eq. (3.24) as printed, each
    visible 8-neighbour's depth. ``"planar"`` (the default, ours): the 8
    neighbours are taken as the 4 pairs of opposite neighbours ``q-, q+``
    (horizontal, vertical, both diagonals) and the difference is
    ``lambda_p - (lambda_q- + lambda_q+) / 2``: "locally flat" (2.3) read as
    locally planar, so that a sloped surface (a ground plane seen obliquely
    changes its depth by about 1% a pixel) is not taken for an error, while an
    outlier keeps its full difference. Pixels without a visible opposite pair
    fall back to the differences of (3.24).

    The default is ``"planar"`` because the printed form pays a slope as an
    error, and the second max-flow of 3.6.4 then takes the data of oblique
    surfaces out (v = 2 -> 1): on the synthetic castle (``depfusion synth
    castle --width 320 --height 240 --num-cameras 5``, ``depfusion run`` with
    the default options, 5 iterations) the final iteration keeps 178,714 data
    pixels (v = 2) and 43,402 interpolated ones with ``"thesis"`` against
    212,959 and 9,550 with ``"planar"``, the last solve stops at its 1000 CG
    iterations (relative residual 4.1e-6) against 144, and the exported mesh
    scores F = 0.647 / 0.758 at tau = 0.5% / 1% of the mean depth (precision
    0.880 / 0.950, recall 0.512 / 0.630) against 0.787 / 0.836 (0.974 / 0.996,
    0.660 / 0.721; ``depfusion evaluate``). On the test bed's bark
    (``benchmarks/testbed.py --scenes bark --regimes exact --size 400x300``, a
    height field of fine waves, 8 cameras) the two are close: F = 0.876 /
    0.916 with ``"thesis"`` against 0.885 / 0.921 with ``"planar"``.

    Parameters
    ----------
    depth : (H, W) array_like of float
    visible : (H, W) array_like of bool
        ``v >= 1``.
    residual_sigma_sq : float or (H, W) array_like of float
        ``(sigma^i_lambda,p)^2 > 0``, e.g. from :func:`residual_sigma`.
    reference : DepthErrorReference or {"planar", "thesis"}
        What each pixel's depth is compared with (above).

    Returns
    -------
    error : (H, W) ndarray of float32
        0 at invisible pixels and at pixels without visible neighbours.
    """
    try:
        planar = DepthErrorReference(reference) is DepthErrorReference.PLANAR
    except ValueError:
        raise ValueError(f"reference must be one of {', '.join(m.value for m in DepthErrorReference)}, "
                         f"got {reference!r}") from None
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a (H, W) array, got shape {depth.shape}")
    shape = depth.shape
    visible = _map(visible, shape, "visible", bool)
    sig = np.broadcast_to(np.asarray(residual_sigma_sq, dtype=np.float64), shape) \
        if np.ndim(residual_sigma_sq) == 0 else _map(residual_sigma_sq, shape, "residual_sigma_sq")
    if not np.all(sig[visible] > 0):
        raise ValueError("residual_sigma_sq must be > 0 where visible")
    lam = np.where(visible, depth, 0.0).astype(np.float64)
    if not np.all(np.isfinite(lam)):
        raise ValueError("depth must be finite where visible")
    # compiled (depfusion.workers._visibility_kernels): the sums of the vectorised version, pixel by pixel
    out = _vk.depth_error_8_kernel(lam, visible, np.ascontiguousarray(sig), planar)  # eq. (3.24)
    return out.astype(np.float32)


def invisible_histogram(image, visible, *, histogram_bin_width=4, histogram_threshold=0.02):
    """Invisible colour histogram match ``D*_Ihist``, eqs. (3.27)-(3.28).

    A 3-D RGB histogram with bins of width ``w_bin`` is fed with the colours
    of the invisible pixels (``v = 0``). The counts are divided by the number
    of invisible pixels, so ``h_inv`` is a share in [0, 1] and the threshold
    ``h0 = 0.02`` means "at least 2 % of the invisible pixels have this
    colour". The response of every pixel is the share of its bin
    (eq. (3.27)), median filtered 3 x 3 (``mode='reflect'``) and set to 0
    below ``h0`` (eq. (3.28)).

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8
    visible : (H, W) array_like of bool
        ``v >= 1``; the invisible pixels are its complement.
    histogram_bin_width : int
        ``w_bin``, a power of two dividing 256.
    histogram_threshold : float
        ``h0`` in [0, 1).

    Returns
    -------
    penalty : (H, W) ndarray of float32 in [0, 1]
        0 everywhere when no pixel is invisible.
    """
    image = _image(image, "image")
    h, w, _ = image.shape
    visible = _map(visible, (h, w), "visible", bool)
    wbin = int(histogram_bin_width)
    if wbin not in (1, 2, 4, 8, 16, 32) or wbin != histogram_bin_width:
        raise ValueError(f"histogram_bin_width must be 1, 2, 4, ..., 32, got {histogram_bin_width}")
    if not 0.0 <= histogram_threshold < 1.0:
        raise ValueError(f"histogram_threshold must be in [0, 1), got {histogram_threshold}")
    invisible = ~visible
    n_inv = int(invisible.sum())
    if n_inv == 0:
        return np.zeros((h, w), dtype=np.float32)
    # compiled (depfusion.workers._visibility_kernels): the median filter picks one of the nine values and
    # count -> count / n_inv is increasing, so the filtered integer counts divided afterwards are
    # the filtered float64 shares (eq. (3.27), ndimage.median_filter(size=3, mode="reflect"))
    return _vk.histogram_match(image, invisible, wbin, float(histogram_threshold))  # eq. (3.28)


def estimate_visibility(
    data_vis,
    colour_error,
    histogram_match,
    depth_error,
    data_penalty,
    *,
    maxflow_smoothness=0.15,
    discontinuity=None,
):
    """The two max-flow passes of 3.6.4.

    1. ``C_I = maxflow(D*_Ihist + D_Ierr + D_data, nu)``.
    2. ``v = C_I``, read for three labels: ``v = 2`` where ``C_I = 1`` and data
       exist, ``v = 1`` where ``C_I = 1`` without data, ``v = 0`` where
       ``C_I = 0`` (data can be hidden, never created, 2.3.2).
    3. ``C_Lambda = maxflow(D_Lambda_err + D_data, nu)``.
    4. ``v = 1`` where ``C_Lambda = 0`` and ``v = 2`` (data hidden, depth
       interpolated by the model).

    The previous labels do not enter: step 2 replaces them. The summed
    penalties are clipped to [0, 1] (the domain of ``D'`` in eq. (2.72)).

    Parameters
    ----------
    data_vis : (H, W) array_like
        Current data support: bool, or uint8 with values 0/2 (eq. (3.4)).
    colour_error : (H, W) array_like of float
        ``D_Ierr`` (:func:`image_colour_error`).
    histogram_match : (H, W) array_like of float
        ``D*_Ihist`` (:func:`invisible_histogram`).
    depth_error : (H, W) array_like of float
        ``D_Lambda_err`` (:func:`depth_error_8`).
    data_penalty : (H, W) array_like of float
        ``D_data`` of eq. (3.5) for ``data_vis``
        (:func:`workers.initialise.data_penalty`).
    maxflow_smoothness : float
        ``nu``.
    discontinuity : (H, W) array_like of bool, optional
        If given, ``v = 0`` is kept there afterwards (3.4.3: ``v = 0`` for
        ``d = 1``), so the discontinuity lines survive the passes.

    Returns
    -------
    visibility : (H, W) ndarray of uint8 in {0, 1, 2}
    """
    a = np.asarray(data_vis)
    if a.ndim != 2:
        raise ValueError(f"data_vis must be a (H, W) array, got shape {a.shape}")
    if a.dtype == bool:
        data = a
    elif np.issubdtype(a.dtype, np.integer) and np.all((a == 0) | (a == 2)):
        data = a == 2
    else:
        raise ValueError("data_vis must be bool or integer with values 0/2")
    shape = data.shape
    names = ("colour_error", "histogram_match", "depth_error", "data_penalty")
    maps = [np.ascontiguousarray(_map(m, shape, name, _float_dtype(m)))
            for name, m in zip(names, (colour_error, histogram_match, depth_error, data_penalty))]
    # compiled (depfusion.workers._visibility_kernels): both sums in float64 as (hist + colour) + data and depth + data,
    # clipped, and the check of every map in one pass
    image_pen, depth_pen, bad = _vk.penalty_sums(*maps)
    for name, b in zip(names, bad):
        if b:
            raise ValueError(f"{name} must be finite and >= 0")
    c_image = binary_maxflow(image_pen, maxflow_smoothness)  # step 1
    v = np.where(c_image, np.where(data, 2, 1), 0).astype(np.uint8)  # step 2
    c_depth = binary_maxflow(depth_pen, maxflow_smoothness)  # step 3
    v[~c_depth & (v == 2)] = 1  # step 4
    if discontinuity is not None:
        v[_map(discontinuity, shape, "discontinuity", bool)] = 0
    return v


def _reprojection_error(C, rays, own, depth, others):
    """Smallest squared colour difference (colours in [0, 1]) of the points ``C + depth * rays``
    (rays (N, 3), eq. (2.5); ``own`` (N, 3) their pixels' colours in [0, 1]) to the other
    cameras' images, sampled bilinearly; inf where no other camera sees the point."""
    X = np.asarray(C, dtype=np.float64).reshape(1, 3) + depth[:, None] * rays
    best = np.full(len(rays), np.inf)
    for Kj, Rj, Cj, image_j in others:
        Kj, Rj, Cj = (np.asarray(a, dtype=np.float64) for a in (Kj, Rj, Cj))
        hj, wj = image_j.shape[:2]
        c = (X - Cj.reshape(1, 3)) @ Rj.T @ Kj.T  # eqs. (3.1)-(3.3)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = c[:, 0] / c[:, 2]
            y = c[:, 1] / c[:, 2]
        ok = (c[:, 2] > 0) & np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x <= wj - 1) & (y >= 0) & (y <= hj - 1)
        err = np.full(len(rays), np.inf)
        if ok.any():
            x0 = np.minimum(np.floor(x[ok]).astype(np.int64), wj - 2) if wj > 1 else np.zeros(ok.sum(), np.int64)
            y0 = np.minimum(np.floor(y[ok]).astype(np.int64), hj - 2) if hj > 1 else np.zeros(ok.sum(), np.int64)
            fx = (x[ok] - x0)[:, None]
            fy = (y[ok] - y0)[:, None]
            x1 = np.minimum(x0 + 1, wj - 1)
            y1 = np.minimum(y0 + 1, hj - 1)
            im = image_j  # uint8: only the four samples per point are converted, not the image
            sample = ((1 - fy) * ((1 - fx) * im[y0, x0] + fx * im[y0, x1])
                      + fy * ((1 - fx) * im[y1, x0] + fx * im[y1, x1])) / 255.0  # bilinear
            err[ok] = np.sum((sample - own[ok]) ** 2, axis=1)
        np.minimum(best, err, out=best)
    return best


def _pixel_rays(camera, image, yy, xx):
    """``(C, rays, colours)`` of the pixels ``(yy, xx)``: the centre, the rays ``R^T K^-1 (x, y, 1)``
    (eq. (2.5): the point at depth ``lambda`` is ``C + lambda * ray``) and their colours in [0, 1]."""
    K, R, C = (np.asarray(a, dtype=np.float64) for a in camera)
    pixels = np.stack([xx, yy], axis=1).astype(np.float64)
    rays = np.linalg.solve(K, np.vstack([pixels.T, np.ones(len(pixels))])).T @ R  # eq. (2.5)
    return C, rays, image[yy, xx].astype(np.float64) / 255.0


def _colour_test_args(depth, mask, mask_name, image, camera, others):
    """Checked arguments of the colour tests between depths: ``(depth, mask, image, others)``."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a (H, W) array, got shape {depth.shape}")
    mask = _map(mask, depth.shape, mask_name, bool)
    image = _image(image, "image")
    if image.shape[:2] != depth.shape:
        raise ValueError(f"image must have shape {depth.shape + (3,)}, got {image.shape}")
    if len(camera) != 3:
        raise ValueError("camera must be a tuple (K, R, C)")
    others = list(others)
    for k, o in enumerate(others):
        if len(o) != 4:
            raise ValueError(f"others[{k}] must be a tuple (K, R, C, image)")
        _image(o[3], f"others[{k}] image")
    return depth, mask, image, others


def far_side_colour_test(depth, visible, image, camera, others, *, window_px=3, depth_jump=0.03,
                         colour_ratio=0.5, colour_floor=0.005):
    """Pixels whose colour the far side of a nearby depth jump explains better (ours, after 3.6.1).

    The matcher fattens a foreground by a few pixels into the background
    (both pairs of a camera alike), so these pixels carry the foreground's
    depth with the background's colour. For every visible pixel ``p`` with a
    visible pixel deeper by more than ``depth_jump`` (relative) within
    ``window_px`` (Chebyshev), the colour error of eq. (3.23) is evaluated for
    two hypotheses: the point at ``p``'s depth, and at the largest depth in
    that window (the far side), each projected into the other cameras
    (eqs. (3.1)-(3.3), colours sampled bilinearly; the smallest squared
    difference over the cameras, so an occlusion in one of them does not
    count). ``p`` is flagged when the far side's error is below
    ``colour_ratio`` times its own and its own exceeds ``colour_floor``.
    Bilinear rather than nearest-pixel sampling keeps the error of correct
    depths low on fine texture (the 160 x 120 castle of tests/test_fusion.py
    lost 1.1 points of coverage with nearest pixels, 0.6 with bilinear).

    Parameters
    ----------
    depth : (H, W) array_like of float
        z-depths ``lambda`` of this camera.
    visible : (H, W) array_like of bool
        ``v >= 1`` with a depth.
    image : (H, W, 3) ndarray of uint8
        This camera's image.
    camera : tuple (K, R, C)
        This camera, ``P = K R [I | -C]``.
    others : sequence of tuples (K, R, C, image)
        The other cameras and their (h, w, 3) uint8 images.
    window_px : int
        Half-width of the window searched for the far side, >= 1.
    depth_jump : float
        Relative depth difference that makes a neighbour "far", > 0.
    colour_ratio : float
        In (0, 1]: how much better the far side must explain the colour.
    colour_floor : float
        >= 0: pixels whose own squared colour error (sum over RGB in [0, 1])
        is at most this are never flagged.

    Returns
    -------
    flagged : (H, W) ndarray of bool
    """
    depth, visible, image, others = _colour_test_args(depth, visible, "visible", image, camera, others)
    shape = depth.shape
    if int(window_px) != window_px or window_px < 1:
        raise ValueError(f"window_px must be an integer >= 1, got {window_px}")
    if not depth_jump > 0:
        raise ValueError(f"depth_jump must be > 0, got {depth_jump}")
    if not 0 < colour_ratio <= 1:
        raise ValueError(f"colour_ratio must be in (0, 1], got {colour_ratio}")
    if not colour_floor >= 0:
        raise ValueError(f"colour_floor must be >= 0, got {colour_floor}")
    ok = visible & (depth > 0) & np.isfinite(depth)
    far = ndimage.maximum_filter(np.where(ok, depth, 0.0), size=2 * int(window_px) + 1, mode="constant")
    band = ok & (far > depth * (1.0 + depth_jump))
    flagged = np.zeros(shape, bool)
    if not band.any() or not others:
        return flagged
    yy, xx = np.nonzero(band)
    C, rays, colour = _pixel_rays(camera, image, yy, xx)  # once for both depths
    own = _reprojection_error(C, rays, colour, depth[yy, xx], others)
    alt = _reprojection_error(C, rays, colour, far[yy, xx], others)
    hit = np.isfinite(own) & (own > colour_floor) & (alt < colour_ratio * own)
    flagged[yy[hit], xx[hit]] = True
    return flagged



def colour_consistent(depth, candidates, image, camera, others, *, colour_floor=0.002, min_cameras=2):
    """Pixels whose depth explains their colour in another camera (ours, after 3.6.1).

    The colour error of eq. (3.23) for a single depth hypothesis: each
    ``candidates`` pixel is back-projected at its ``depth`` (eq. (2.5)),
    projected into the other cameras (eqs. (3.1)-(3.3)) and its colour
    compared with the bilinear samples there; it must match in at least
    ``min_cameras`` of them (so an occlusion in the others does not count,
    while a wrong depth that meets a similar colour in one camera by chance
    does not pass). Used to re-admit a pixel that the
    fusion hid (a discontinuity line that no longer separates two depths,
    :func:`workers.discontinuity.smooth_line_pixels`) only where the images
    confirm the interpolated depth.

    Parameters
    ----------
    depth : (H, W) array_like of float
        Depth hypotheses (z-depth ``lambda``); read at ``candidates``.
    candidates : (H, W) array_like of bool
    image : (H, W, 3) ndarray of uint8
        This camera's image.
    camera : tuple (K, R, C)
        This camera, ``P = K R [I | -C]``.
    others : sequence of tuples (K, R, C, image)
        The other cameras and their uint8 images.
    colour_floor : float
        >= 0: largest squared colour difference (sum over RGB in [0, 1]) that
        counts as consistent.
    min_cameras : int
        >= 1: cameras that must confirm the depth (1: the best camera).

    Returns
    -------
    consistent : (H, W) ndarray of bool
        Candidates with a positive finite depth whose squared colour
        difference is at most ``colour_floor`` in at least ``min_cameras``
        of the other cameras.
    """
    depth, candidates, image, others = _colour_test_args(depth, candidates, "candidates", image, camera, others)
    shape = depth.shape
    if not colour_floor >= 0:
        raise ValueError(f"colour_floor must be >= 0, got {colour_floor}")
    if isinstance(min_cameras, bool) or int(min_cameras) != min_cameras or min_cameras < 1:
        raise ValueError(f"min_cameras must be an integer >= 1, got {min_cameras!r}")
    out = np.zeros(shape, bool)
    ok = candidates & np.isfinite(depth) & (depth > 0)
    if not ok.any() or len(others) < min_cameras:
        return out
    yy, xx = np.nonzero(ok)
    C, rays, colour = _pixel_rays(camera, image, yy, xx)
    lam = depth[yy, xx]
    confirmed = np.zeros(len(yy), np.int64)
    for other in others:  # one camera at a time: the count of cameras that match
        confirmed += _reprojection_error(C, rays, colour, lam, [other]) <= colour_floor
    hit = confirmed >= int(min_cameras)
    out[yy[hit], xx[hit]] = True
    return out
