"""The correspondences of one main camera as its tasks use them: projections (3.3.1, 3.5.1) and
the data-visible flags that move with the matches (3.5.5, 3.6.1).

A pair's correspondences are world points ``X`` (N, 3) with a per-side
data-visible flag ``visible`` (N, 2) (the repair's, 3.5.6). The service reads
them per pair; these functions only compute, one pair at a time.
"""

from __future__ import annotations

import numpy as np

from depfusion.workers import initialise as _init

__all__ = ["project_rounded", "camera_correspondences", "visibility_correspondences", "concatenate"]


def project_rounded(cam, X):
    """Sub-pixel projections and rounded pixels of points, eqs. (3.1)-(3.3), in one pass.

    The same numbers as ``workers.geometry.project`` and
    ``workers.initialise.project_points`` (pixel ``floor(x + 0.5)``, -1 behind
    the camera, not finite or outside), compiled
    (``workers._projection_kernels.project_points_rounded``, GIL released; the two
    functions would project every point twice, through BLAS).

    Parameters
    ----------
    cam : Camera-like
        ``K``, ``R``, ``C``, ``width``, ``height``.
    X : (M, 3) array_like
        World points.

    Returns
    -------
    xy : (M, 2) float64
        Sub-pixel projections.
    index : (M,) int64
        Row-major pixel index, -1 for points ignored (3.5.1).
    """
    from depfusion.workers._projection_kernels import project_points_rounded

    X = np.ascontiguousarray(X, dtype=np.float64)
    xy = np.empty((X.shape[0], 2))
    index = np.empty(X.shape[0], np.int64)
    project_points_rounded(np.ascontiguousarray(cam.K, dtype=np.float64), np.ascontiguousarray(cam.R, dtype=np.float64),
                           np.ascontiguousarray(cam.C, dtype=np.float64).reshape(3), X, int(cam.width),
                           int(cam.height), xy, index)
    return xy, index


def camera_correspondences(X, visible, cam, *, side):
    """One pair's correspondences projected into one of its cameras, eqs. (3.1)-(3.3) (3.3.1).

    Parameters
    ----------
    X : (N, 3) array_like
        The pair's points.
    visible : (N, 2) bool array
        Data-visible flag per side.
    cam : Camera-like
        The camera, side ``side`` of the pair.
    side : {0, 1}
        The camera's side.

    Returns
    -------
    index : (N,) int64
        Pixel index in ``cam`` (-1: ignored), :func:`workers.initialise.project_points`.
    depth : (N,) float64
        ``lambda`` of every point.
    data : (N,) bool
        Data-visible on this side and in the image.
    """
    index, depth = _init.project_points(cam.K, cam.R, cam.C, X, cam.width, cam.height)
    return index, depth, visible[:, side] & (index >= 0)


def visibility_correspondences(X, visible, cam, other_cam, other_image, *, side, other_main):
    """One pair's correspondences as the visibility step of ``cam`` uses them (3.5.5, 3.6.1).

    A correspondence is data for ``cam`` when this side is data-visible and in
    the image and, when the other camera is main, also data-visible and in
    the image there; of those, the ones in the other image give that image's
    colour at their pixel (eq. (3.23)).

    Parameters
    ----------
    X : (N, 3) array_like
        The pair's points.
    visible : (N, 2) bool array
        Data-visible flag per side.
    cam, other_cam : Camera-like
        The main camera (side ``side``) and the other camera of the pair.
    other_image : (H_o, W_o, 3) uint8 array
        The other camera's image.
    side : {0, 1}
        ``cam``'s side.
    other_main : bool
        The other camera is a main camera.

    Returns
    -------
    data : (M,) int64
        Pixels of ``cam`` of the data correspondences.
    coloured : (L,) int64
        Pixels of ``cam`` of those also in the other image.
    colours : (L, 3) uint8
        Their colours in the other image.
    """
    _, idx = project_rounded(cam, X)
    _, idx_o = project_rounded(other_cam, X)
    other_ok = idx_o >= 0
    flag = visible[:, side] & (idx >= 0)
    if other_main:
        flag &= visible[:, 1 - side] & other_ok
    coloured = flag & other_ok
    return idx[flag], idx[coloured], other_image.reshape(-1, 3)[idx_o[coloured]]


def concatenate(parts, dtype, tail=()):
    """``np.concatenate(parts)``, or an empty ``(0, *tail)`` array of ``dtype`` for no parts."""
    return np.concatenate(parts) if parts else np.zeros((0,) + tuple(tail), dtype)
