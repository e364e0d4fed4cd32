"""Surface-model rows of one main camera with order fallback, thesis 2.2.2 and 3.5.3.

Eqs. (2.31) (order 0), (2.37) (order 1) and (2.41) (order 2), each row
weighted by ``1 / sigma_c,p`` (eq. (2.28)).
"""

from __future__ import annotations

import numpy as np

from depfusion.workers.depth.rows import EquationBlock, empty_block

__all__ = ["MIN_CONTRAST", "STENCILS", "surface_equations"]

#: Ours: floor of the normalised contrast in sigma_c,p (keeps weights finite), eq. (2.28), 3.5.3.
MIN_CONTRAST = 0.05

#: Finite-difference stencils of the surface model, index = order (3.5.3):
#: order 0 eq. (2.31), order 1 eq. (2.37), order 2 eq. (2.41) (Pascal's triangle).
STENCILS = (
    np.array([1.0, -1.0]),
    np.array([1.0, -2.0, 1.0]),
    np.array([1.0, -3.0, 3.0, -1.0]),
)


def _fits(mask, order, axis):
    """Pixels ``p`` whose forward stencil ``p .. p + order + 1`` along ``axis`` is in ``mask``.

    A one-sided morphological erosion by shifted ANDs (3.5.3).
    """
    out = mask.copy()
    n = mask.shape[axis]
    for s in range(1, order + 2):
        if s >= n:
            out[...] = False
            break
        if axis == 1:
            out[:, : n - s] &= mask[:, s:]
            out[:, n - s :] = False
        else:
            out[: n - s, :] &= mask[s:, :]
            out[n - s :, :] = False
    return out


def _check_surface_arguments(visibility, contrast, surface_order, smoothing_sigma, min_contrast):
    if visibility.ndim != 2:
        raise ValueError(f"visibility must be 2-D (H, W), got shape {visibility.shape}")
    if contrast.shape != visibility.shape:
        raise ValueError(f"contrast must have the shape of visibility {visibility.shape}, got {contrast.shape}")
    if surface_order not in (0, 1, 2):
        raise ValueError(f"surface_order must be 0, 1 or 2, got {surface_order!r}")
    if not smoothing_sigma > 0:
        raise ValueError(f"smoothing_sigma must be > 0, got {smoothing_sigma!r}")
    if not 0 < min_contrast <= 1:
        raise ValueError(f"min_contrast must be in (0, 1], got {min_contrast!r}")


def _stencil_rows(anchors, order, step, width, weight):
    """Rows of ``order``'s stencil anchored at ``anchors`` along ``step``, padded to ``width``."""
    n = anchors.size
    cols = np.empty((n, width), dtype=np.int32)
    vals = np.zeros((n, width), dtype=np.float64)
    w = weight.reshape(-1)[anchors]
    for k in range(width):
        if k <= order + 1:
            cols[:, k] = anchors + k * step
            vals[:, k] = w * STENCILS[order][k]
        else:
            cols[:, k] = anchors  # padding entry, value 0
    return cols, vals


def surface_equations(
    visibility,
    contrast,
    *,
    camera=0,
    surface_order=2,
    smoothing_sigma=2.0,
    min_contrast=MIN_CONTRAST,
):
    """Surface-model rows of one main camera with order fallback, 3.5.3.

    For each direction (x, then y) and each visible pixel ``p`` the row
    ``w_p * sum_k s_k lambda(p + k e)`` uses the forward stencil ``s`` of
    order ``O`` starting at ``p`` (``[1, -1]`` eq. (2.31), ``[1, -2, 1]``
    eq. (2.37), ``[1, -3, 3, -1]`` eq. (2.41), Pascal's triangle), where
    ``O`` is the highest order ``<= surface_order`` whose whole support
    ``p .. p + O + 1`` is visible: order ``O`` is applied to every unresolved
    pixel with the support, those pixels are marked resolved, and the rest
    falls back to ``O - 1``, down to order 0, the difference of two
    neighbours (3.5.3; the support test is an erosion of the visibility mask,
    done with shifted masks). A pixel whose forward neighbour is not visible
    anchors no row in that direction; it is still tied by the row anchored at
    its backward neighbour. Discontinuity pixels have ``v = 0`` and so cut
    every stencil that crosses them.

    Every row is weighted by ``1 / sigma_c,p`` with
    ``sigma_c,p = smoothing_sigma * max(contrast_p, min_contrast)``
    (eq. (2.28), ``p`` = the anchor pixel); the right side is 0.

    Parameters
    ----------
    visibility : (H, W) int array
        Visibility ``v`` (0 hidden, 1 interpolated, 2 data); unknowns are ``v >= 1``.
    contrast : (H, W) float array
        Normalised local contrast in [0, 1].
    camera : hashable, optional
        Camera id written into the block.
    surface_order : {0, 1, 2}, optional
        Highest order ``O`` of the model.
    smoothing_sigma : float, optional
        ``sigma`` of the surface model (4.2: 2).
    min_contrast : float, optional
        Floor of the contrast in ``sigma_c,p`` (keeps weights finite; ``MIN_CONTRAST``).

    Returns
    -------
    block : EquationBlock
        ``kind="surface"``, width ``surface_order + 2`` (rows of lower order
        are padded with zeros).
    order_map : (H, W) int8
        Order used per visible pixel (like thesis Figure 3.6): the lowest
        order among the rows it anchors in x and y; 0 for a visible pixel
        that anchors no row (the last pixel of its runs, or an isolated
        pixel, which gets no surface row at all); -1 where invisible.
    """
    visibility = np.asarray(visibility)
    contrast = np.asarray(contrast, dtype=np.float64)
    _check_surface_arguments(visibility, contrast, surface_order, smoothing_sigma, min_contrast)
    H, W = visibility.shape
    visible = visibility >= 1
    weight = 1.0 / (smoothing_sigma * np.maximum(np.nan_to_num(contrast, nan=0.0), min_contrast))
    width = surface_order + 2
    order_map = np.full((H, W), 127, dtype=np.int8)  # 127 = anchors nothing yet
    cols_parts, vals_parts = [], []
    for axis, step in ((1, 1), (0, W)):
        unresolved = visible.copy()
        for order in range(surface_order, -1, -1):
            sel = _fits(visible, order, axis) & unresolved
            unresolved &= ~sel
            anchors = np.flatnonzero(sel).astype(np.int32)
            if anchors.size == 0:
                continue
            flat = order_map.reshape(-1)
            flat[anchors] = np.minimum(flat[anchors], order)
            cols, vals = _stencil_rows(anchors, order, step, width, weight)
            cols_parts.append(cols)
            vals_parts.append(vals)
    order_map[order_map == 127] = 0
    order_map[~visible] = -1
    if not cols_parts:
        return empty_block(width, (camera,), "surface"), order_map
    cols = np.concatenate(cols_parts)
    vals = np.concatenate(vals_parts)
    block = EquationBlock(
        cols, np.zeros(cols.shape, np.int8), vals, np.zeros(cols.shape[0]), (camera,), "surface"
    )
    return block, order_map
