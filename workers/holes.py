"""Support covering of holes (thesis 5.3, future work).

The thesis (5.3, "Support covering of holes"): "There are often holes without
data support in the middle of larger uniform surfaces. The visibility
estimator could favour interpolation of such holes in the interior direction.
To avoid incorrect interpolation, a condition should be defined when this is
possible. For example, to cover a hole in a planar surface, the normals on the
borders should be equal."

The visibility step (3.6) interpolates (``v = 1``) only near data: the data
penalty of eq. (3.5) is a Gaussian blur of the data visibility, so a hole
wider than a few ``sigma`` stays hidden, and the median interpolation of
eq. (3.9) reaches ``r_max`` pixels only. :func:`hole_candidates` finds the
holes: connected regions of hidden pixels off the discontinuity lines that
the visible surface encloses (not at the image border, a rim of mostly
visible pixels, at most ``max_hole_area`` of the image). :func:`cover_holes` takes the condition of
the thesis one order further, to the surface model's order (2.41): the
inverse depths ``1 / lambda`` on the hole's rim must lie on one polynomial of
that order in the image coordinates (order 1 is exactly a plane, since a
plane's inverse depth is affine in the pixel coordinates: equal normals on the
borders), within ``max_fit_error`` of the depth; the covered pixels get that surface's
depth as their starting value and become ``v = 1``, and the depth system
(3.5) then interpolates them with the surface model like every other
``v = 1`` pixel. The service adds a photo-consistency test
(:func:`workers.visibility.colour_consistent`, per hole
:func:`consistent_holes`): a rim that fits a surface can also frame an
opening onto the background, which the other cameras see elsewhere; and,
since a uniform background is consistent at any depth, the hole's colours
must not be those of the other hidden pixels
(:func:`workers.visibility.invisible_histogram`, eqs. (3.27)-(3.28)).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["hole_candidates", "cover_holes", "consistent_holes"]

# Unknowns of the rim fit per surface order (1, x, y, x^2, x y, y^2): 2.41's stencil orders.
_TERMS = {0: 1, 1: 3, 2: 6}


def _check_maps(depth, visibility, discontinuity):
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) array, got shape {depth.shape}")
    visibility = np.asarray(visibility)
    if visibility.shape != depth.shape:
        raise ValueError(f"visibility must have the shape of depth {depth.shape}, got {visibility.shape}")
    discontinuity = np.asarray(discontinuity, dtype=bool)
    if discontinuity.shape != depth.shape:
        raise ValueError(f"discontinuity must have the shape of depth {depth.shape}, got {discontinuity.shape}")
    return depth, visibility, discontinuity


def hole_candidates(visibility, discontinuity, *, max_hole_area=0.01, rim_px=2, min_rim_share=0.9):
    """Hidden regions enclosed by visible surface, thesis 5.3 ("support covering of holes").

    A hole is a 4-connected region of ``v = 0`` pixels off the discontinuity
    lines (3.4: ``d = 1``) that does not touch the image border, has
    at most ``max_hole_area`` times the image's pixels, and whose rim (the
    pixels within ``rim_px`` of it, 8-neighbourhood) is at least
    ``min_rim_share`` visible pixels off the lines (isolated hidden pixels
    and line ends beside a hole are common; a hole along a depth edge fails
    the rim fit of :func:`cover_holes`).

    Parameters
    ----------
    visibility : (H, W) int array
        Labels 0 (hidden), 1 (interpolated), 2 (data).
    discontinuity : (H, W) bool array
        ``d`` of 3.4.
    max_hole_area : float, optional
        Largest hole, as a fraction of ``H * W``.
    rim_px : int, optional
        Width of the rim in pixels (>= 1).
    min_rim_share : float, optional
        In [0, 1].

    Returns
    -------
    holes : list of (slice, slice, (h, w) bool, (h, w) bool)
        Per hole its bounding box grown by ``rim_px`` (clipped to the image),
        and in that box the hole's pixels and its rim's visible pixels off the lines.
    """
    visibility = np.asarray(visibility)
    if visibility.ndim != 2:
        raise ValueError(f"visibility must be an (H, W) array, got shape {visibility.shape}")
    discontinuity = np.asarray(discontinuity, dtype=bool)
    if discontinuity.shape != visibility.shape:
        raise ValueError(f"discontinuity must have the shape of visibility {visibility.shape}, got {discontinuity.shape}")
    if not (np.isfinite(max_hole_area) and 0 <= max_hole_area <= 1):
        raise ValueError(f"max_hole_area must be in [0, 1], got {max_hole_area!r}")
    if isinstance(rim_px, bool) or int(rim_px) != rim_px or rim_px < 1:
        raise ValueError(f"rim_px must be an integer >= 1, got {rim_px!r}")
    if not (np.isfinite(min_rim_share) and 0 <= min_rim_share <= 1):
        raise ValueError(f"min_rim_share must be in [0, 1], got {min_rim_share!r}")
    H, W = visibility.shape
    hidden = ((visibility == 0) & ~discontinuity).astype(np.uint8)  # the lines are the holes' rims, not holes
    count, labels, stats, _ = cv2.connectedComponentsWithStats(hidden, connectivity=4)
    largest = max_hole_area * H * W
    kernel = np.ones((2 * rim_px + 1, 2 * rim_px + 1), np.uint8)
    holes = []
    for k in range(1, count):  # a loop over the holes, not the pixels
        x, y, w, h, area = (int(v) for v in stats[k])
        if area > largest or x == 0 or y == 0 or x + w == W or y + h == H:
            continue
        rows = slice(max(y - rim_px, 0), min(y + h + rim_px, H))
        cols = slice(max(x - rim_px, 0), min(x + w + rim_px, W))
        inside = labels[rows, cols] == k
        rim = cv2.dilate(inside.astype(np.uint8), kernel).astype(bool) & ~inside
        lines = discontinuity[rows, cols]
        good = rim & (visibility[rows, cols] >= 1) & ~lines
        if np.count_nonzero(good) < min_rim_share * np.count_nonzero(rim):
            continue
        holes.append((rows, cols, inside, good))
    return holes


def _monomials(x, y, order):
    """Columns 1, x, y, x^2, x y, y^2 up to ``order`` (N, terms)."""
    columns = [np.ones_like(x)]
    if order >= 1:
        columns += [x, y]
    if order >= 2:
        columns += [x * x, x * y, y * y]
    return np.stack(columns, axis=1)


def _fit(xx, yy, value, order):
    """Least-squares polynomial ``value(x, y)`` of ``order``; None when the rim cannot determine it."""
    cx, cy = xx.mean(), yy.mean()
    scale = max(np.ptp(xx), np.ptp(yy), 1.0)
    A = _monomials((xx - cx) / scale, (yy - cy) / scale, order)
    coef, _, rank, _ = np.linalg.lstsq(A, value, rcond=None)
    if rank < A.shape[1]:
        return None
    return lambda x, y: _monomials((x - cx) / scale, (y - cy) / scale, order) @ coef


def cover_holes(depth, visibility, discontinuity, *, max_hole_area=0.01, rim_px=2, min_rim_share=0.9,
                max_fit_error=0.01, fit_quantile=0.9, surface_order=2):
    """Depths for the enclosed holes whose rim lies on one surface, thesis 5.3.

    For every hole of :func:`hole_candidates` the rim's inverse depths
    ``1 / lambda`` are fitted by a polynomial in the image coordinates of the
    surface model's order (2.41; lower when the rim has fewer than twice the
    terms' pixels, as the model falls back near borders, 3.5.3). The thesis'
    condition, "to cover a hole in a planar surface, the normals on the
    borders should be equal", is the order-1 case (a plane's inverse depth is
    affine in the pixel coordinates): the hole is covered when the ``fit_quantile`` quantile of
    the rim pixels' relative distances ``|lambda - fit| / lambda`` is at most
    ``max_fit_error`` (a quantile, not the largest: the rim's depths carry
    the data's noise) and the fit is positive on the hole.

    Parameters
    ----------
    depth : (H, W) array_like of float
        Depths ``lambda``, known (> 0) on the visible pixels.
    visibility : (H, W) int array
        Labels 0, 1, 2.
    discontinuity : (H, W) bool array
        ``d`` of 3.4.
    max_hole_area : float, optional
        Largest hole, as a fraction of the image's pixels.
    rim_px, min_rim_share : optional
        As :func:`hole_candidates`.
    max_fit_error : float, optional
        Largest relative distance of the rim from the fit (at ``fit_quantile``).
    fit_quantile : float, optional
        In (0, 1]: 1 asks every rim pixel to be within ``max_fit_error``.
    surface_order : {0, 1, 2}, optional
        Order ``O`` of the surface model (3.5.3).

    Returns
    -------
    covered : (H, W) ndarray of bool
        Pixels of the covered holes.
    fitted : (H, W) ndarray of float32
        ``depth`` with the covered pixels set to their fit (a new array).
    """
    depth, visibility, discontinuity = _check_maps(depth, visibility, discontinuity)
    if not (np.isfinite(max_fit_error) and max_fit_error >= 0):
        raise ValueError(f"max_fit_error must be a number >= 0, got {max_fit_error!r}")
    if not (np.isfinite(fit_quantile) and 0 < fit_quantile <= 1):
        raise ValueError(f"fit_quantile must be in (0, 1], got {fit_quantile!r}")
    if surface_order not in _TERMS or isinstance(surface_order, bool):
        raise ValueError(f"surface_order must be 0, 1 or 2, got {surface_order!r}")
    covered = np.zeros(depth.shape, bool)
    fitted = depth.astype(np.float32, copy=True)
    for rows, cols, inside, rim in hole_candidates(visibility, discontinuity, max_hole_area=max_hole_area,
                                                   rim_px=rim_px, min_rim_share=min_rim_share):
        box = depth[rows, cols]
        ry, rx = np.nonzero(rim)
        rim_depth = box[ry, rx]
        ok = np.isfinite(rim_depth) & (rim_depth > 0)
        ry, rx, rim_depth = ry[ok], rx[ok], rim_depth[ok]
        if ry.size == 0:
            continue
        order = surface_order
        while order > 0 and ry.size < 2 * _TERMS[order]:  # too few rim pixels: a lower order (3.5.3)
            order -= 1
        fit = _fit(rx.astype(np.float64), ry.astype(np.float64), 1.0 / rim_depth, order)
        if fit is None:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            distance = np.abs(1.0 / fit(rx, ry) - rim_depth) / rim_depth
        if not np.quantile(distance, fit_quantile) <= max_fit_error:  # (NaN fails)
            continue
        hy, hx = np.nonzero(inside)
        inverse = fit(hx.astype(np.float64), hy.astype(np.float64))
        if not (np.isfinite(inverse).all() and (inverse > 0).all()):
            continue
        values = 1.0 / inverse
        covered[rows, cols] |= inside
        fitted[rows.start + hy, cols.start + hx] = values
    return covered, fitted


def consistent_holes(covered, consistent, *, min_share=0.8):
    """The covered holes in which at least ``min_share`` of the pixels are ``consistent``.

    A hole is kept or dropped whole (a partly covered hole would leave
    fragments of hidden pixels in the surface): ``consistent`` is the
    photo-consistency of the fitted depths (the service uses
    :func:`workers.visibility.colour_consistent`).

    Parameters
    ----------
    covered : (H, W) bool array
        Pixels of the covered holes (:func:`cover_holes`).
    consistent : (H, W) bool array
        Pixels whose fitted depth the images confirm.
    min_share : float, optional
        In [0, 1].

    Returns
    -------
    kept : (H, W) ndarray of bool
    """
    covered = np.asarray(covered, dtype=bool)
    consistent = np.asarray(consistent, dtype=bool)
    if covered.ndim != 2:
        raise ValueError(f"covered must be an (H, W) array, got shape {covered.shape}")
    if consistent.shape != covered.shape:
        raise ValueError(f"consistent must have the shape of covered {covered.shape}, got {consistent.shape}")
    if not (np.isfinite(min_share) and 0 <= min_share <= 1):
        raise ValueError(f"min_share must be in [0, 1], got {min_share!r}")
    count, labels = cv2.connectedComponents(covered.astype(np.uint8), connectivity=4)
    size = np.bincount(labels.ravel(), minlength=count)
    agree = np.bincount(labels.ravel(), weights=(consistent & covered).ravel(), minlength=count)
    keep = agree >= min_share * size
    keep[0] = False  # the background label
    return keep[labels]
