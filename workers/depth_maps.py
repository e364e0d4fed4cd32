"""Per-camera depth maps as the fusion's input: consistent correspondences and surface normals.

The thesis takes its input from pairwise stereo, "disparity maps" of
neighbouring pairs (section 3.1). Other tools (COLMAP's patch-match stereo,
MVSNet-style networks) deliver a depth map per camera instead. For a pair of
such maps, :func:`consistent_matches` keeps the pixels where the two maps
describe the same surface, as the pair's correspondences: a pixel of camera
``a`` with a depth is back-projected (eq. (2.5)), projected into ``b``
(eq. (2.1)), and kept when ``b``'s depth at the nearest pixel agrees with the
point's depth in ``b`` (relative difference at most ``depth_tolerance``) and
``b``'s surface point there projects back to within ``max_reprojection`` pixels
of the pixel it came from (forward-backward consistency). Both directions are
taken, so each camera's pixels find their partners in the other. This is the
geometric consistency test of COLMAP's stereo fusion (``max_depth_error``,
``max_reproj_error``), reduced to one pair.

:func:`normal_map` gives the surface normal of a depth map by central
differences of its back-projected points, as COLMAP's normal maps hold it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DEPTH_TOLERANCE", "MAX_REPROJECTION", "consistent_matches", "one_way_matches", "normal_map"]

#: Largest relative difference of the two depths of a kept correspondence (COLMAP's fusion default).
DEPTH_TOLERANCE = 0.01
#: Largest distance (pixels) between a pixel and the back-projection of its partner's surface point.
MAX_REPROJECTION = 1.0


def _camera(cam, name):
    K, R, C = cam
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64).reshape(3)
    if K.shape != (3, 3) or R.shape != (3, 3):
        raise ValueError(f"{name} must be (K (3, 3), R (3, 3), C (3,)), got shapes {K.shape}, {R.shape}")
    return K, R, C


def _depth(depth, name):
    depth = np.asarray(depth)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"{name} must be a 2-D float array, got shape {depth.shape} dtype {depth.dtype}")
    return depth


def _rays(K, R, pixels):
    """World directions ``R^T K^-1 (x, y, 1)`` (camera z-component 1) of ``pixels`` (N, 2)."""
    homog = np.column_stack([pixels, np.ones(len(pixels))])
    return np.linalg.solve(K, homog.T).T @ R


def _project(K, R, C, X):
    cam = (X - C) @ R.T
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = (cam @ K.T)[:, :2] / z[:, None]
    return xy, z


def one_way_matches(depth_a, cam_a, depth_b, cam_b, *, depth_tolerance=DEPTH_TOLERANCE,
                    max_reprojection=MAX_REPROJECTION):
    """Pixels of ``a`` whose surface point ``b``'s depth map confirms, and where they land in ``b``.

    Parameters
    ----------
    depth_a, depth_b : (H, W) array_like of float
        z-depths; a pixel whose depth is not finite and positive has none.
    cam_a, cam_b : (K, R, C)
        The cameras of the maps, ``P = K R [I | -C]``, in the maps' pixels
        (centre of the top-left pixel at (0, 0)).
    depth_tolerance : float
        Largest ``|z - d_b| / d_b``: ``z`` the depth of ``a``'s point in
        ``b``, ``d_b`` ``b``'s depth at the nearest pixel.
    max_reprojection : float
        Largest distance in ``a``'s pixels between the pixel and the
        projection of ``b``'s surface point at that nearest pixel.

    Returns
    -------
    xa : (N, 2) float64
        The kept pixels of ``a`` (integer coordinates, row-major order).
    xb : (N, 2) float64
        Their points' projections into ``b`` (sub-pixel).
    """
    depth_a, depth_b = _depth(depth_a, "depth_a"), _depth(depth_b, "depth_b")
    Ka, Ra, Ca = _camera(cam_a, "cam_a")
    Kb, Rb, Cb = _camera(cam_b, "cam_b")
    if not (depth_tolerance > 0 and max_reprojection > 0):
        raise ValueError(f"depth_tolerance and max_reprojection must be > 0, got {depth_tolerance}, {max_reprojection}")
    with np.errstate(invalid="ignore"):
        rows, cols = np.nonzero(np.isfinite(depth_a) & (depth_a > 0))
    xa = np.column_stack([cols, rows]).astype(np.float64)
    X = Ca + depth_a[rows, cols].astype(np.float64)[:, None] * _rays(Ka, Ra, xa)
    xb, z = _project(Kb, Rb, Cb, X)
    Hb, Wb = depth_b.shape
    with np.errstate(invalid="ignore"):
        ok = (z > 0) & np.all(np.isfinite(xb), axis=1)
        ok &= (xb[:, 0] > -0.5) & (xb[:, 0] < Wb - 0.5) & (xb[:, 1] > -0.5) & (xb[:, 1] < Hb - 0.5)
    nearest = np.zeros((len(xb), 2), np.int64)
    nearest[ok] = np.rint(xb[ok]).astype(np.int64).clip(0, [Wb - 1, Hb - 1])
    d_b = depth_b[nearest[:, 1], nearest[:, 0]].astype(np.float64)
    with np.errstate(invalid="ignore"):
        ok &= np.isfinite(d_b) & (d_b > 0)
        ok &= np.abs(z - d_b) <= depth_tolerance * d_b
    idx = np.flatnonzero(ok)
    Y = Cb + d_b[idx, None] * _rays(Kb, Rb, nearest[idx].astype(np.float64))  # b's surface point
    back, zb = _project(Ka, Ra, Ca, Y)
    with np.errstate(invalid="ignore"):
        good = (zb > 0) & (np.linalg.norm(back - xa[idx], axis=1) <= max_reprojection)
    idx = idx[good]
    return xa[idx], xb[idx]


def consistent_matches(depth_a, cam_a, depth_b, cam_b, *, depth_tolerance=DEPTH_TOLERANCE,
                       max_reprojection=MAX_REPROJECTION):
    """A pair's correspondences from two depth maps that agree, both directions.

    :func:`one_way_matches` from ``a`` to ``b`` (``a``'s pixels, sub-pixel
    positions in ``b``), then from ``b`` to ``a``; the two lists are
    concatenated (a pixel of either camera appears at most once per direction).

    Parameters
    ----------
    depth_a, cam_a, depth_b, cam_b, depth_tolerance, max_reprojection
        See :func:`one_way_matches`.

    Returns
    -------
    xa, xb : (N, 2) float32
        Matched image coordinates in ``a`` and ``b``.
    """
    kw = {"depth_tolerance": depth_tolerance, "max_reprojection": max_reprojection}
    a1, b1 = one_way_matches(depth_a, cam_a, depth_b, cam_b, **kw)
    b2, a2 = one_way_matches(depth_b, cam_b, depth_a, cam_a, **kw)
    return (np.concatenate([a1, a2]).astype(np.float32), np.concatenate([b1, b2]).astype(np.float32))


def normal_map(K, depth, *, max_relative_step=0.05):
    """Unit normals (camera frame, facing the camera) of a depth map, by central differences.

    Parameters
    ----------
    K : (3, 3) array_like
        Intrinsics of the map's pixels.
    depth : (H, W) array_like
        z-depths, 0 where none.
    max_relative_step : float
        Neighbours whose depth differs by more than this share are not used
        (depth edges); where no usable neighbour pair exists the normal is
        the reversed viewing ray.

    Returns
    -------
    normals : (H, W, 3) float32
        0 where the map has no depth.
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([x, y, np.ones_like(x)], axis=-1) @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T
    P = depth[..., None] * rays
    valid = depth > 0

    def diff(axis):
        fwd = np.roll(P, -1, axis=axis) - P
        bwd = P - np.roll(P, 1, axis=axis)
        vf = np.roll(valid, -1, axis=axis)
        vb = np.roll(valid, 1, axis=axis)
        if axis == 0:
            vf[-1, :] = False
            vb[0, :] = False
        else:
            vf[:, -1] = False
            vb[:, 0] = False
        with np.errstate(divide="ignore", invalid="ignore"):
            okf = valid & vf & (np.abs(fwd[..., 2]) <= max_relative_step * np.maximum(depth, 1e-12))
            okb = valid & vb & (np.abs(bwd[..., 2]) <= max_relative_step * np.maximum(depth, 1e-12))
        d = np.where((okf & okb)[..., None], 0.5 * (fwd + bwd), np.where(okf[..., None], fwd, bwd))
        return d, okf | okb

    dx, okx = diff(1)
    dy, oky = diff(0)
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1)
    good = okx & oky & (norm > 0)
    fallback = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    n = np.where(good[..., None], n / np.where(norm > 0, norm, 1)[..., None], fallback)
    flip = np.sum(n * rays, axis=-1) > 0
    n[flip] *= -1
    n[~valid] = 0
    return n.astype(np.float32)
