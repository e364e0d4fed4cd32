"""Projective rows of the correspondences of a pair, thesis 2.2.1 and 3.5.2: eqs. (2.49), (3.14).

For a main-main pair the rows are made in both directions, ``i -> j`` and
``j -> i`` (roles swapped). (2.49) treats the two cameras asymmetrically
(the residual is a depth in ``j``), so one direction would make the result
depend on the arbitrary order of the pair and would weight the depths of the
two cameras differently. Most important, (2.49) alone does not use where
``q`` is, only the depth in ``j`` of the ray point of ``p``: one direction is
the line ``lambda_jq = a lambda_ip + c`` in the (``lambda_ip``,
``lambda_jq``) plane and gives no depth by itself; the reverse direction is
a second line, and the two cross at the triangulated depths (unless ``a a' =
1``, e.g. cameras with the same rotation, where main-main rows carry no depth
at all and only supporting cameras and the surface model fix it).

Our refinement of (2.49), with the sub-pixel projections: the ray ``x_ip``
runs through the correspondence's own projection and the depths
``lambda_ip``, ``lambda_jq`` at it are the bilinear interpolation of the 4
surrounding pixels' depths. With the rounded pixel both the ray and the
depth are off by up to half a pixel, and the pair of rows (2.49) in both
directions determines the depth along the rays only to ``1 / sin^2`` of the
triangulation angle (z-depth agreement, not point agreement), so the
rounding error is amplified about 30 times at 10 degrees; with interpolation
the rows are exact for exact data on any locally planar surface.

Also :func:`known_depths`, the known ``lambda_jq`` of (3.14) for a main camera
solved in another group (5.2).
"""

from __future__ import annotations

import numpy as np

from depfusion.workers.depth.rows import EquationBlock, bilinear_weights, check_index, check_points, depth_along

__all__ = ["projective_equations", "known_depths"]


def _pixel_centres(pixel, width):
    """Homogeneous pixel-centre coordinates (u, v) of row-major indices (3.3.1)."""
    return (pixel % width).astype(np.float64), (pixel // width).astype(np.float64)


def _ray_coefficients(cam_from, cam_to):
    """Vector ``m`` with ``R_to(3) R_from^T K_from^-1 (u, v, 1)^T = m . (u, v, 1)``."""
    R_to = np.asarray(cam_to.R, dtype=np.float64)
    R_from = np.asarray(cam_from.R, dtype=np.float64)
    K_from = np.asarray(cam_from.K, dtype=np.float64)
    return R_to[2] @ R_from.T @ np.linalg.inv(K_from)


def _checked_visibility(name, visibility, cam):
    visibility = np.asarray(visibility)
    shape = (int(cam.height), int(cam.width))
    if visibility.shape != shape:
        raise ValueError(f"{name} must have shape {shape} of camera {cam.id!r}, got {visibility.shape}")
    return visibility


def _kept(cam_i, cam_j, pi, pj, visibility_i, visibility_j, j_is_main, depth_j, M):
    """Correspondences that make rows (``v = 2`` on both sides, inside both images, a known ``depth_j``)."""
    keep = (pi >= 0) & (pj >= 0)
    keep[keep] &= visibility_i.reshape(-1)[pi[keep]] == 2
    if j_is_main:
        if visibility_j is None:
            raise ValueError("visibility_j is required when j_is_main")
        visibility_j = _checked_visibility("visibility_j", visibility_j, cam_j)
        keep[keep] &= visibility_j.reshape(-1)[pj[keep]] == 2
    elif depth_j is not None:
        depth_j = np.asarray(depth_j, dtype=np.float64).reshape(-1)
        if depth_j.shape[0] != M:
            raise ValueError(f"depth_j must have one entry per correspondence: {depth_j.shape[0]} != {M}")
        keep &= np.isfinite(depth_j)
    return keep, visibility_j, depth_j


def _kept_subpixels(subpixel_i, subpixel_j, keep, M):
    """The sub-pixel projections (or None) of the kept correspondences."""
    out = []
    for name, arr in (("subpixel_i", subpixel_i), ("subpixel_j", subpixel_j)):
        if arr is not None:
            arr = np.asarray(arr, dtype=np.float64)
            if arr.shape != (M, 2):
                raise ValueError(f"{name} must have shape ({M}, 2), got {arr.shape}")
            arr = arr[keep]
        out.append(arr)
    return out


def _depth_weights(p, cam, xy, visibility):
    """Entries of a depth ``lambda`` at the correspondences: the rounded pixel, or bilinear at ``xy``."""
    if xy is None:
        return p[:, None], np.ones((p.size, 1))
    return bilinear_weights(xy, p, visibility, int(cam.width), int(cam.height))


def _allocate(n_rows, k):
    """Empty ``(cols, cams, vals, rhs)`` of ``n_rows`` rows of width ``k``."""
    return (np.empty((n_rows, k), np.int32), np.empty((n_rows, k), np.int8), np.empty((n_rows, k), np.float64),
            np.empty(n_rows, np.float64))


def _direction_rows(out, start, p_from, cam_from, cam_to, slots, from_w, to_w, xy_from, inv):
    """One direction's rows (2.49) into ``out`` (cols, cams, vals, rhs) from row ``start``.

    ``slots`` = (slot of ``cam_from``, slot of ``cam_to``); ``to_w`` None: ``cam_to``'s
    depths are known (3.14) and the caller adds them to the right side. Both centres are
    constants: ``R_to(3) (C_to - C_from)`` is the right side.
    """
    n = p_from.size
    cols, cams, vals, rhs = (a[start : start + n] for a in out)
    u, v = _pixel_centres(p_from, int(cam_from.width)) if xy_from is None else (xy_from[:, 0], xy_from[:, 1])
    idx_from, w_from = from_w
    m = _ray_coefficients(cam_from, cam_to)
    a = m[0] * u + m[1] * v + m[2]
    kf = idx_from.shape[1]
    cols[:, :kf], cams[:, :kf], vals[:, :kf] = idx_from, slots[0], (a * inv)[:, None] * w_from
    if to_w is not None:
        idx_to, w_to = to_w
        kt = idx_to.shape[1]
        cols[:, kf:kf + kt], cams[:, kf:kf + kt], vals[:, kf:kf + kt] = idx_to, slots[1], -inv * w_to
    R_to3 = np.asarray(cam_to.R, dtype=np.float64)[2]
    C_from = np.asarray(cam_from.C, dtype=np.float64).reshape(3)
    C_to = np.asarray(cam_to.C, dtype=np.float64).reshape(3)
    constant = float(R_to3 @ C_to) * inv
    constant -= float(((R_to3 * inv) * C_from).sum())
    rhs[:] = constant


def projective_equations(
    cam_i,
    cam_j,
    X,
    pixel_index_i,
    pixel_index_j,
    visibility_i,
    visibility_j,
    *,
    j_is_main,
    sigma_lambda=1.0,
    subpixel_i=None,
    subpixel_j=None,
    depth_j=None,
):
    """Projective rows of the correspondences of one pair, eqs. (2.49), (3.14).

    A correspondence ``X`` seen at pixel ``p`` of main camera ``i`` and pixel
    ``q`` of camera ``j`` gives (``x_ip`` = centre of pixel ``p``,
    homogeneous, 3.3.1; ``R(3)`` = third row of ``R``)::

        R_j(3) R_i^T K_i^-1 x_ip lambda_ip - lambda_jq = R_j(3) (C_j - C_i)   (2.49)

    with unknowns ``lambda_ip``, ``lambda_jq``; the centres are constants of
    the system (resected after the solve, 3.5.5). When ``j`` is a supporting
    camera (``j_is_main=False``), ``lambda_jq`` is the known z-depth of ``X``
    in ``j`` and moves to the right side (3.14).

    For a main-main pair the rows are made in both directions, ``i -> j``
    and ``j -> i`` (see the module).

    Only correspondences with ``v_ip = 2`` and ``v_jq = 2`` (supporting
    cameras count as visible) whose projections are inside both images
    (pixel index ``>= 0``) make rows. Rows are weighted by ``1 / sigma_lambda``.

    Parameters
    ----------
    cam_i, cam_j : Camera-like
        Objects with ``id``, ``K``, ``R``, ``C``, ``width``, ``height``
        (:class:`storage.scene.Camera`); ``cam_i`` is a main camera.
    X : (M, 3) array_like
        Correspondence points; used only for the known depth in a supporting ``j``.
    pixel_index_i, pixel_index_j : (M,) int arrays
        Row-major pixel index ``round(x) + round(y) * width`` of ``X`` in each
        camera, -1 where outside the image or behind the camera (3.5.1).
    visibility_i : (H_i, W_i) int array
        Visibility of main camera ``i``.
    visibility_j : (H_j, W_j) int array or None
        Visibility of ``j``; ignored (treated as 2) when ``j`` is supporting.
    j_is_main : bool
        ``j`` is a main camera (its depths are unknowns).
    sigma_lambda : float, optional
        ``sigma_lambda`` of eq. (2.44) (3.4.3: 1).
    subpixel_i, subpixel_j : (M, 2) arrays, optional
        Sub-pixel projections of ``X`` in each camera. When given, the ray
        ``x_ip`` of (2.49) runs through the correspondence's own projection
        and the depths at it are the bilinear interpolation of the 4
        surrounding pixels' depths (nearest pixel where one of them is not an
        unknown; see the module).
    depth_j : (M,) array, optional
        With ``j_is_main=False``: the known ``lambda_jq`` of (3.14) per
        correspondence instead of the z-depth of ``X`` in ``j``; NaN drops the
        correspondence. For a main camera of another solve group (5.2,
        :func:`known_depths`: its current depths).

    Returns
    -------
    block : EquationBlock
        ``kind="projective"``, ``cameras=(cam_i.id, cam_j.id)``; per row the
        entries of ``lambda_ip`` (1, or 4 with ``subpixel_i``) and of
        ``lambda_jq`` for a main-main pair (1 or 4). Main-main: first the
        ``i -> j`` rows, then the ``j -> i`` rows, both over the same kept
        correspondences.
    """
    X, M = check_points(X, sigma_lambda)
    pi = check_index("pixel_index_i", pixel_index_i, M, int(cam_i.width) * int(cam_i.height))
    pj = check_index("pixel_index_j", pixel_index_j, M, int(cam_j.width) * int(cam_j.height))
    visibility_i = _checked_visibility("visibility_i", visibility_i, cam_i)
    keep, visibility_j, depth_j = _kept(cam_i, cam_j, pi, pj, visibility_i, visibility_j, j_is_main, depth_j, M)
    si, sj = _kept_subpixels(subpixel_i, subpixel_j, keep, M)
    pi = pi[keep].astype(np.int32)
    pj = pj[keep].astype(np.int32)
    n = pi.size
    inv = 1.0 / sigma_lambda
    wi = _depth_weights(pi, cam_i, si, visibility_i)
    if j_is_main:  # both directions into one block
        wj = _depth_weights(pj, cam_j, sj, visibility_j)
        out = _allocate(2 * n, wi[0].shape[1] + wj[0].shape[1])
        _direction_rows(out, 0, pi, cam_i, cam_j, (0, 1), wi, wj, si, inv)
        _direction_rows(out, n, pj, cam_j, cam_i, (1, 0), wj, wi, sj, inv)
    else:
        out = _allocate(n, wi[0].shape[1])
        _direction_rows(out, 0, pi, cam_i, cam_j, (0, None), wi, None, si, inv)
        # known z-depth in j (of X, or given), moved right (3.14)
        Cj = np.asarray(cam_j.C, dtype=np.float64).reshape(3)
        Rj3 = np.asarray(cam_j.R, dtype=np.float64)[2]
        lam_j = depth_along(X[keep], Cj, Rj3) if depth_j is None else depth_j[keep]
        out[3][:] += lam_j * inv
    cols, cams, vals, rhs = out
    return EquationBlock(cols, cams, vals, rhs, (cam_i.id, cam_j.id), "projective")


def known_depths(depth, visibility, subpixel, pixel_index):
    """Depths of correspondences in a main camera solved in another group, for (3.14) (5.2).

    When the main cameras are solved in groups (5.2, "decompose the problem
    to subsets of cameras"), a main camera ``j`` outside a group enters that
    group's projective rows like a supporting camera, with its current
    depths as the known ``lambda_jq`` of (3.14): the bilinear interpolation
    of ``depth`` at the correspondence's sub-pixel projection over the 4
    pixels around it (the nearest pixel where one of them is not an unknown,
    ``v = 0``: as :func:`projective_equations` interpolates the unknowns).
    As for the main-main rows (2.49), only data-supported pixels
    (``v_jq = 2``) give rows.

    Parameters
    ----------
    depth : (H, W) array
        ``lambda`` of camera ``j``.
    visibility : (H, W) int array
        Its visibility (0 hidden, 1 interpolated, 2 data).
    subpixel : (M, 2) array
        Sub-pixel projections of the correspondences in ``j`` (x right, y down).
    pixel_index : (M,) int array
        Their rounded row-major pixels, -1 outside the image (3.5.1).

    Returns
    -------
    (M,) float64
        The depths; NaN where ``pixel_index`` is -1 or ``v != 2`` there.
    """
    depth = np.asarray(depth)
    visibility = np.asarray(visibility)
    if depth.ndim != 2 or visibility.shape != depth.shape:
        raise ValueError(f"depth and visibility must be (H, W) arrays of one shape, got {depth.shape} and {visibility.shape}")
    H, W = depth.shape
    subpixel = np.asarray(subpixel, dtype=np.float64)
    pixel = check_index("pixel_index", pixel_index, subpixel.shape[0], H * W)
    if subpixel.ndim != 2 or subpixel.shape[1] != 2:
        raise ValueError(f"subpixel must have shape (M, 2), got {subpixel.shape}")
    out = np.full(pixel.shape[0], np.nan)
    ok = pixel >= 0
    ok[ok] = visibility.reshape(-1)[pixel[ok]] == 2
    index, weight = bilinear_weights(subpixel[ok], pixel[ok], visibility, W, H)
    out[ok] = (np.asarray(depth, dtype=np.float64).reshape(-1)[index] * weight).sum(axis=1)
    return out
