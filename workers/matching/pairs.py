"""Automatic choice of stereo pairs from camera poses.

Candidates are all camera pairs whose viewing directions are close, whose
triangulation angle at the scene centre is large enough for depth to be
measurable, and whose baseline is bounded relative to the depth (so the
views still overlap and look alike). They are taken greedily, closest
viewing directions first, while both cameras are in fewer than
``max_pairs_per_camera`` pairs. The thesis (section 3.1) takes its input
depth maps from such neighbouring pairs.
"""

from __future__ import annotations

import numpy as np

__all__ = ["scene_centre", "pair_candidates", "choose_pairs"]


def _unit_rows(a, name):
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    n = np.linalg.norm(a, axis=1, keepdims=True)
    if np.any(n == 0):
        raise ValueError(f"{name} contains a zero vector")
    return a / n


def scene_centre(centres, directions):
    """Least-squares point nearest to all optical axes ``C_i + s d_i``.

    Parameters
    ----------
    centres : (N, 3) array_like
        Camera centres ``C_i``.
    directions : (N, 3) array_like
        Viewing directions (third rows of ``R_i``).

    Returns
    -------
    X : (3,) ndarray, or None when the axes are (nearly) parallel.
    """
    C = np.asarray(centres, dtype=np.float64)
    d = _unit_rows(directions, "directions")
    if C.shape != d.shape:
        raise ValueError(f"centres and directions must have one shape, got {C.shape} and {d.shape}")
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (N, 3, 3) projectors orthogonal to the axes
    A = proj.sum(axis=0)
    b = np.einsum("nij,nj->i", proj, C)
    w = np.linalg.eigvalsh(A)
    if w[0] < 1e-6 * max(w[-1], 1e-300):
        return None
    return np.linalg.solve(A, b)


def pair_candidates(centres, directions, *, centre=None, min_angle=2.0, max_view_angle=45.0,
                    max_baseline_ratio=0.6):
    """All admissible pairs with their scores.

    Parameters
    ----------
    centres, directions : (N, 3) array_like
        Camera centres and viewing directions.
    centre : (3,) array_like, optional
        The scene point the cameras look at (default :func:`scene_centre`;
        when that does not exist, the mean of centres plus a unit step along
        the mean direction).
    min_angle : float
        Smallest triangulation angle at ``centre`` (degrees).
    max_view_angle : float
        Largest angle between the viewing directions (degrees).
    max_baseline_ratio : float
        Largest ``|C_i - C_j| / depth``, depth being the mean distance of the
        two centres to ``centre`` along their axes.

    Returns
    -------
    pairs : list of (i, j, view_angle, triangulation_angle, ratio), ``i < j``,
        sorted by view angle.
    """
    C = np.asarray(centres, dtype=np.float64)
    d = _unit_rows(directions, "directions")
    if C.shape != d.shape:
        raise ValueError(f"centres and directions must have one shape, got {C.shape} and {d.shape}")
    if not min_angle >= 0:
        raise ValueError(f"min_angle must be >= 0, got {min_angle}")
    if not max_baseline_ratio > 0:
        raise ValueError(f"max_baseline_ratio must be > 0, got {max_baseline_ratio}")
    if centre is None:
        centre = scene_centre(C, d)
        if centre is None:
            centre = C.mean(axis=0) + d.mean(axis=0)
    centre = np.asarray(centre, dtype=np.float64).reshape(3)
    depth = np.sum((centre - C) * d, axis=1)
    rays = centre - C
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    n = len(C)
    i, j = np.triu_indices(n, k=1)
    view = np.degrees(np.arccos(np.clip(np.sum(d[i] * d[j], axis=1), -1, 1)))
    tri = np.degrees(np.arccos(np.clip(np.sum(rays[i] * rays[j], axis=1), -1, 1)))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.linalg.norm(C[i] - C[j], axis=1) / (0.5 * (depth[i] + depth[j]))
    ok = (depth[i] > 0) & (depth[j] > 0) & (tri >= min_angle) & (view <= max_view_angle) & (ratio <= max_baseline_ratio)
    order = np.lexsort((j[ok], i[ok], view[ok]))
    sel = np.nonzero(ok)[0][order]
    return [(int(i[k]), int(j[k]), float(view[k]), float(tri[k]), float(ratio[k])) for k in sel]


def choose_pairs(centres, directions, *, max_pairs_per_camera=2, **criteria):
    """Neighbouring pairs, each camera in at most ``max_pairs_per_camera`` pairs.

    Parameters
    ----------
    centres, directions : (N, 3) array_like
        Camera centres and viewing directions.
    max_pairs_per_camera : int
        >= 1.
    **criteria
        ``centre``, ``min_angle``, ``max_view_angle``, ``max_baseline_ratio``
        of :func:`pair_candidates`.

    Returns
    -------
    pairs : list of (i, j) with ``i < j``, in order of choice.
    """
    if int(max_pairs_per_camera) != max_pairs_per_camera or max_pairs_per_camera < 1:
        raise ValueError(f"max_pairs_per_camera must be an integer >= 1, got {max_pairs_per_camera!r}")
    C = np.asarray(centres, dtype=np.float64)
    count = np.zeros(len(C), dtype=int)
    out = []
    for i, j, *_ in pair_candidates(centres, directions, **criteria):
        if count[i] < max_pairs_per_camera and count[j] < max_pairs_per_camera:
            out.append((i, j))
            count[i] += 1
            count[j] += 1
    return out
