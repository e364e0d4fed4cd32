"""Repair of correspondences, thesis 3.5.6, and the moving data visibility (3.5.5).

After the depth solve, a correspondence ``X^ij`` seen at pixel ``p`` of main
camera ``i`` and ``q`` of camera ``j`` is repaired when it is visible without
data support in at least one of them (``v_ip = 1`` or ``v_jq = 1``):

* only one of them is 1: ``X`` becomes the back-projection of the estimated
  depth in that camera, eq. (3.21) ``X = C_i + lambda_ip R_i^T K_i^-1 x_ip``
  or eq. (3.22) for ``j`` (``x`` = centre of the pixel);
* both are 1: ``X`` becomes the back-projection in ``i`` and a *new*
  correspondence is appended from the back-projection in ``j`` (the split).

Repaired correspondences are re-projected (3.5.1); their new pixels get data
visibility ``v = 2`` (3.5.5, last paragraph: the visibility moves with the
data), see :func:`mark_data_visibility`. The whole step of one pair, with the
re-triangulation after the centres moved (3.5.5), is :func:`repair_step`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from depfusion.workers.geometry import back_project, project

__all__ = ["RepairStep", "repair_step", "RepairResult", "repair_correspondences", "pixel_index", "mark_data_visibility"]


def pixel_index(cam, X):
    """Row-major pixel index ``round(x) + round(y) * width`` of points (3.3.1, 3.5.1).

    Parameters
    ----------
    cam : Camera-like
        ``K``, ``R``, ``C``, ``width``, ``height``.
    X : (M, 3) array_like

    Returns
    -------
    index : (M,) int64
        -1 for points behind the camera or outside the image.
    """
    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    x, depth = project(cam.K, cam.R, cam.C, X)
    W, H = int(cam.width), int(cam.height)
    with np.errstate(invalid="ignore"):
        u = np.rint(x[:, 0])
        v = np.rint(x[:, 1])
        ok = (depth > 0) & np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    out = np.full(X.shape[0], -1, dtype=np.int64)
    out[ok] = (u[ok] + v[ok] * W).astype(np.int64)
    return out


@dataclass
class RepairResult:
    """Output of :func:`repair_correspondences`.

    Attributes
    ----------
    X : (M + n_split, 3) float64
        All correspondences: the ``M`` input rows (repaired ones moved), then
        the ``n_split`` new ones.
    moved : (M + n_split,) bool
        Rows that were repaired or are new (their pixels get ``v = 2``).
    source : (M + n_split,) int64
        Input row each output row comes from (``arange(M)`` then the split rows).
    n_split : int
        Number of new correspondences (both sides had ``v = 1``).
    n_repaired : int
        Number of input rows that were moved.
    pixel_index_i, pixel_index_j : (M + n_split,) int64
        Pixels of every output row after re-projection (-1 outside or behind);
        for unmoved rows the input indices.
    """

    X: np.ndarray
    moved: np.ndarray
    source: np.ndarray
    n_split: int
    n_repaired: int
    pixel_index_i: np.ndarray
    pixel_index_j: np.ndarray


def _lookup(name, vis, index):
    vis = np.asarray(vis)
    out = np.zeros(index.shape[0], dtype=np.int16)
    ok = index >= 0
    if ok.any() and index[ok].max() >= vis.size:
        raise ValueError(f"{name} has index {int(index[ok].max())} >= image size {vis.size}")
    out[ok] = vis.reshape(-1)[index[ok]]
    return out


def _centres(cam, index):
    W = int(cam.width)
    return np.stack([(index % W).astype(np.float64), (index // W).astype(np.float64)], axis=1)


def _check_inputs(X, cam_i, cam_j, pixel_index_i, pixel_index_j, visibility_i, visibility_j, depth_i, depth_j):
    """The inputs of :func:`repair_correspondences` checked: ``X`` (M, 3) float64 and the pixels (M,) int64."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"X must have shape (M, 3), got {X.shape}")
    M = X.shape[0]
    pi = np.asarray(pixel_index_i).reshape(-1).astype(np.int64)
    pj = np.asarray(pixel_index_j).reshape(-1).astype(np.int64)
    if pi.shape[0] != M:
        raise ValueError(f"pixel_index_i must have one entry per correspondence: {pi.shape[0]} != {M}")
    if pj.shape[0] != M:
        raise ValueError(f"pixel_index_j must have one entry per correspondence: {pj.shape[0]} != {M}")
    Hi, Wi = int(cam_i.height), int(cam_i.width)
    for name, arr in (("visibility_i", visibility_i), ("depth_i", depth_i)):
        if np.shape(arr) != (Hi, Wi):
            raise ValueError(f"{name} must have shape {(Hi, Wi)} of camera {cam_i.id!r}, got {np.shape(arr)}")
    if visibility_j is not None:
        Hj, Wj = int(cam_j.height), int(cam_j.width)
        if depth_j is None:
            raise ValueError("depth_j is required when visibility_j is given (j is a main camera)")
        for name, arr in (("visibility_j", visibility_j), ("depth_j", depth_j)):
            if np.shape(arr) != (Hj, Wj):
                raise ValueError(f"{name} must have shape {(Hj, Wj)} of camera {cam_j.id!r}, got {np.shape(arr)}")
    return X, pi, pj


def _usable(name, visibility, depth, index):
    """Rows whose pixel is interpolated (``v = 1``) with a depth ``> 0``, and the depths at the pixels."""
    v = _lookup(name, visibility, index)
    lam = np.zeros(index.shape[0])
    ok = index >= 0
    lam[ok] = np.asarray(depth, dtype=np.float64).reshape(-1)[index[ok]]
    return (v == 1) & (lam > 0), lam


def repair_correspondences(
    X,
    cam_i,
    cam_j,
    pixel_index_i,
    pixel_index_j,
    visibility_i,
    visibility_j,
    depth_i,
    depth_j,
):
    """Repair the correspondences of one pair, thesis 3.5.6.

    A correspondence whose pixel is outside an image counts as ``v = 0``
    there. A supporting camera ``j`` (``visibility_j is None``) counts as
    ``v_jq = 2``. A side is only used when its estimated depth is ``> 0``.

    Parameters
    ----------
    X : (M, 3) array_like
        Correspondences of the pair ``(i, j)``.
    cam_i, cam_j : Camera-like
        ``K``, ``R``, ``C`` (the updated centres), ``width``, ``height``;
        ``cam_i`` is a main camera.
    pixel_index_i, pixel_index_j : (M,) int arrays
        Row-major pixels of ``X`` in each camera (-1 outside), as used by the solve.
    visibility_i : (H_i, W_i) int array
    visibility_j : (H_j, W_j) int array or None
        None for a supporting camera.
    depth_i : (H_i, W_i) float array
        Estimated depths of camera ``i``.
    depth_j : (H_j, W_j) float array or None
        Estimated depths of ``j`` (None for a supporting camera).

    Returns
    -------
    RepairResult
    """
    X, pi, pj = _check_inputs(X, cam_i, cam_j, pixel_index_i, pixel_index_j, visibility_i, visibility_j, depth_i,
                              depth_j)
    M = X.shape[0]
    use_i, lam_i = _usable("pixel_index_i", visibility_i, depth_i, pi)
    if visibility_j is None:  # a supporting camera
        use_j, lam_j = np.zeros(M, dtype=bool), np.zeros(M)
    else:
        use_j, lam_j = _usable("pixel_index_j", visibility_j, depth_j, pj)

    both = use_i & use_j
    only_i = use_i & ~use_j
    only_j = use_j & ~use_i
    X_new = X.copy()
    from_i = use_i  # only_i and both: back-projection in i, eq. (3.21)
    if from_i.any():
        X_new[from_i] = back_project(cam_i.K, cam_i.R, cam_i.C, _centres(cam_i, pi[from_i]), lam_i[from_i])
    if only_j.any():
        X_new[only_j] = back_project(cam_j.K, cam_j.R, cam_j.C, _centres(cam_j, pj[only_j]), lam_j[only_j])
    split_src = np.flatnonzero(both)
    X_split = back_project(cam_j.K, cam_j.R, cam_j.C, _centres(cam_j, pj[split_src]), lam_j[split_src]) \
        if split_src.size else np.zeros((0, 3))
    moved_in = only_i | only_j | both
    X_all = np.vstack([X_new, X_split])
    moved = np.concatenate([moved_in, np.ones(split_src.size, dtype=bool)])
    source = np.concatenate([np.arange(M, dtype=np.int64), split_src.astype(np.int64)])
    new_pi = np.concatenate([pi, np.full(split_src.size, -1, np.int64)])
    new_pj = np.concatenate([pj, np.full(split_src.size, -1, np.int64)])
    if moved.any():
        new_pi[moved] = pixel_index(cam_i, X_all[moved])
        new_pj[moved] = pixel_index(cam_j, X_all[moved])
    return RepairResult(X_all, moved, source, int(split_src.size), int(np.count_nonzero(moved_in)), new_pi, new_pj)


@dataclass
class RepairStep:
    """Output of :func:`repair_step`.

    Attributes
    ----------
    result : RepairResult
        The repaired correspondences (:func:`repair_correspondences`).
    visible : (M', 2) bool
        Data visibility of every output row per side, in the pair's order.
    retriangulated : int
        Points triangulated again with the new centres.
    moved_pixels : list of int32 arrays or None
        With ``max_change``: per main camera (i, then j), the pixels of the rows that moved
        (:func:`workers.selective.moved_correspondence_pixels`).
    """

    result: RepairResult
    visible: np.ndarray
    retriangulated: int
    moved_pixels: list | None = None


def _data_side(pixel, visibility, source):
    """Rows whose pixel (of their source row) still has ``v = 2``."""
    keep = np.zeros(len(source), bool)
    ok = pixel[source] >= 0
    keep[ok] = visibility.reshape(-1)[pixel[source][ok]] == 2
    return keep


def repair_step(X, visible, visibility_i, depth_i, visibility_j=None, depth_j=None, measured=None, *,
                cameras_before, cameras_after, swapped, max_change=0.0):
    """The repair of one pair, thesis 3.5.6, with the data visibility moving with the matches (3.5.5).

    With ``measured`` (the centres moved, 3.5.5) the points that still equal
    the triangulation of their measured pixels are triangulated again with the
    new centres (:func:`workers.centres.retriangulate`); the points' pixels at
    the last solve's centres are repaired (:func:`repair_correspondences`);
    repaired rows are data on both sides, the others keep a side's data
    support where their pixel still has ``v = 2``.

    Parameters
    ----------
    X : (M, 3) float array
        The pair's correspondences of the last iteration.
    visible : (M, 2) bool array
        Their data visibility per side, in the pair's order.
    visibility_i, depth_i : (H_i, W_i) arrays
        Labels (``visibility_discontinuity``) and solved depths of the main camera ``i``.
    visibility_j, depth_j : (H_j, W_j) arrays, optional
        The same of ``j`` when it is a main camera.
    measured : ((M, 2), (M, 2)) float arrays, optional
        The measured pixels in ``i`` and ``j``, to re-triangulate with.
    cameras_before, cameras_after : (Camera-like, Camera-like)
        ``i`` and ``j`` with the centres of the last solve and the updated ones.
    swapped : bool
        ``i`` is the pair's second camera.
    max_change : float
        ``freeze_max_change``; > 0: the moved rows' pixels for the next selective run (5.3).

    Returns
    -------
    RepairStep
    """
    from depfusion.workers import centres as _centres_k
    from depfusion.workers.correspondences import project_rounded
    from depfusion.workers.geometry import projection_matrix
    from depfusion.workers.selective import moved_correspondence_pixels

    X_in = X
    retriangulated = 0
    if measured is not None:  # the centres moved (3.5.5): unrepaired points follow their measurements
        P = [[projection_matrix(c.K, c.R, c.C) for c in cams] for cams in (cameras_before, cameras_after)]
        X, changed = _centres_k.retriangulate(X, P[0][0], P[0][1], P[1][0], P[1][1], *measured)
        retriangulated = int(np.count_nonzero(changed))
    pi, pj = (project_rounded(c, X)[1] for c in cameras_before)  # = initialise.project_points, without BLAS
    j_main = visibility_j is not None
    result = repair_correspondences(X, *cameras_after, pi, pj, visibility_i, visibility_j, depth_i, depth_j)
    src = result.source
    keep_i = _data_side(pi, visibility_i, src)
    keep_j = _data_side(pj, visibility_j, src) if j_main else np.ones(len(src), bool)
    side_i = (keep_i & visible[src, 1 if swapped else 0]) | result.moved
    side_j = (keep_j & visible[src, 0 if swapped else 1]) | result.moved
    flags = np.stack([side_j, side_i] if swapped else [side_i, side_j], axis=1)
    moved = None
    if max_change > 0:  # for the next iteration's selective run (5.3)
        n = 2 if j_main else 1
        moved = moved_correspondence_pixels(result.X, X_in[src], result.moved, flags, visible[src],
                                            cameras_before[:n], cameras_after[:n], max_change=max_change)
    return RepairStep(result, flags, retriangulated, moved)


def mark_data_visibility(visibility, pixel_index):
    """Set ``v = 2`` at the given pixels (the data visibility follows the data, 3.5.5).

    Parameters
    ----------
    visibility : (H, W) uint8 array
    pixel_index : (N,) int array
        Row-major pixels; entries ``< 0`` are ignored.

    Returns
    -------
    visibility : (H, W) uint8
        A copy with ``v = 2`` at the pixels.
    """
    out = np.array(visibility, dtype=np.uint8, copy=True)
    idx = np.asarray(pixel_index).reshape(-1)
    idx = idx[idx >= 0]
    if idx.size and idx.max() >= out.size:
        raise ValueError(f"pixel_index has index {int(idx.max())} >= image size {out.size}")
    out.reshape(-1)[idx] = 2
    return out
