"""Data rows of the depth system, eq. (2.50)."""

from __future__ import annotations

import numpy as np

from depfusion.workers.depth.rows import EquationBlock, bilinear_weights, check_index, check_points, depth_along

__all__ = ["data_equations"]


def data_equations(cam, X, pixel_index, visibility, *, subpixel=None, sigma_lambda=1.0):
    """Data rows ``(lambda_bar_ip - lambda_ip) / sigma_lambda`` of eq. (2.50).

    ``lambda_bar`` is the depth of the correspondence itself, the z-depth of
    ``X`` in the camera (the least-squares solution of its projective
    constraints, eq. (2.18), for the current centres). One row per
    correspondence whose pixel has ``v = 2``; with ``subpixel`` the depth at
    the correspondence's projection is the bilinear interpolation of the 4
    surrounding pixels (as in :func:`workers.depth.projective.projective_equations`).

    The projective rows (2.49) alone fix the depth along the rays only to
    ``sin^2`` of the triangulation angle (they equate z-depths, not points),
    a near-null direction that lets whole patches slide along the rays at
    almost no cost; these rows anchor it, as eq. (2.50) does.

    Parameters
    ----------
    cam : Camera-like
        A main camera (``id``, ``K``, ``R``, ``C``, ``width``, ``height``).
    X : (M, 3) array_like
        Correspondence points.
    pixel_index : (M,) int array
        Row-major pixel of ``X`` in the camera (-1 outside).
    visibility : (H, W) int array
    subpixel : (M, 2) array, optional
    sigma_lambda : float, optional

    Returns
    -------
    block : EquationBlock
        ``kind="data"``, width 1 (4 with ``subpixel``).
    """
    X, M = check_points(X, sigma_lambda)
    W, H = int(cam.width), int(cam.height)
    p = check_index("pixel_index", pixel_index, M, W * H)
    visibility = np.asarray(visibility)
    if visibility.shape != (H, W):
        raise ValueError(f"visibility must have shape {(H, W)} of camera {cam.id!r}, got {visibility.shape}")
    keep = p >= 0
    keep[keep] &= visibility.reshape(-1)[p[keep]] == 2
    depth = depth_along(X[keep], cam.C, np.asarray(cam.R, dtype=np.float64)[2])
    keep_idx = np.flatnonzero(keep)
    good = depth > 0
    keep_idx, depth = keep_idx[good], depth[good]
    p = p[keep_idx]
    if subpixel is None:
        idx, w = p[:, None], np.ones((p.size, 1))
    else:
        sub = np.asarray(subpixel, dtype=np.float64)
        if sub.shape != (M, 2):
            raise ValueError(f"subpixel must have shape ({M}, 2), got {sub.shape}")
        idx, w = bilinear_weights(sub[keep_idx], p, visibility, W, H)
    inv = 1.0 / sigma_lambda
    return EquationBlock(
        idx.astype(np.int32), np.zeros(idx.shape, np.int8), w * inv, depth * inv, (cam.id,), "data"
    )

