"""Selective run: solve only the depths that still change (thesis 5.3, future work).

The thesis (5.3, "Selective run"): "After some parts of the surface are
estimated correctly, they do not further change in the iterations. Such
regions could be removed from the set of unknown depths in order to save
computational resources, as the solver can focus on the problematic parts."

Here a pixel stays an unknown of iteration ``k``'s depth system (it is
*active*) when, within ``margin_px`` of it, something changed since the solve
of iteration ``k - 1``: a depth moved by more than ``max_change`` of itself
between the solves of ``k - 2`` and ``k - 1``, a visibility label differs, or
a correspondence moved (repair, 3.5.6). The other visible pixels are *fixed*
at their current depth: :func:`eliminate_fixed` moves them to the right side
of every row that refers to them (an exact elimination: the reduced least
squares has the solution of the full one restricted to the active pixels when
the fixed values are the full solution's). Pixels frozen in one iteration have
no depth change in the next, so they stay fixed until something near them
changes; the service solves the final iteration whole, so the depths it
returns are always a solution of the complete system (3.5.4).
"""

from __future__ import annotations

import cv2
import numba
import numpy as np

from .depth.rows import EquationBlock

#: Ours, 5.3 (selective run): pixels within this many px of a change stay unknowns (:func:`active_pixels`).
FREEZE_MARGIN_PX = 4

__all__ = ["FREEZE_MARGIN_PX", "selective_step", "centres_settled", "active_pixels", "moved_points", "partner_changed",
           "moved_correspondence_pixels", "selective_unknowns", "fixed_pixels", "fixed_interior",
           "matches_with_unknowns", "eliminate_fixed", "keep_fixed"]


def moved_points(points, previous_points, centre, *, max_change=1e-5):
    """Correspondences whose point moved by more than ``max_change`` of its distance to ``centre``.

    Parameters
    ----------
    points, previous_points : (N, 3) float arrays
        The triangulated points ``X`` of one pair's correspondences now and at
        the previous solve (3.5.6 repairs and re-triangulates them).
    centre : (3,) array_like
        Centre ``C`` of the camera whose depths are tested.
    max_change : float, optional
        Relative threshold.

    Returns
    -------
    moved : (N,) bool
    """
    points = np.asarray(points, dtype=np.float64)
    previous_points = np.asarray(previous_points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if previous_points.shape != points.shape:
        raise ValueError(f"previous_points must have the shape of points {points.shape}, got {previous_points.shape}")
    if not max_change > 0:
        raise ValueError(f"max_change must be > 0, got {max_change!r}")
    centre = np.asarray(centre, dtype=np.float64).reshape(3)
    shift = np.linalg.norm(points - previous_points, axis=1)
    reach = np.linalg.norm(previous_points - centre, axis=1)
    with np.errstate(invalid="ignore"):
        return ~(shift <= max_change * reach)  # NaN points count as moved


def partner_changed(pixel, partner_pixel, partner_depth, partner_previous_depth, partner_visibility,
                    partner_previous_visibility, *, size, max_change=1e-5):
    """Pixels whose correspondences see a changed depth in a partner solved in another group (5.2, 5.3).

    With solve groups (5.2) a main camera of another group enters this
    camera's projective rows at its current depths (3.14), so a row changes
    when the partner's depth at the correspondence changes. A correspondence
    seen at ``pixel`` here and ``partner_pixel`` in the partner marks its
    pixel when, at ``partner_pixel``, the partner's depth moved by more than
    ``max_change`` of itself between its last two solves or its label
    changed; :func:`active_pixels` takes these as ``moved``.

    Parameters
    ----------
    pixel, partner_pixel : (M,) int arrays
        Rounded row-major pixels of the correspondences here and in the
        partner, -1 outside.
    partner_depth, partner_previous_depth : (H, W) float arrays
        The partner's depths of the last two solves (0 where none).
    partner_visibility, partner_previous_visibility : (H, W) int arrays
        Its labels in those solves' systems.
    size : int
        Pixels of this camera (the length of the result).
    max_change : float, optional
        Relative depth change below which the partner's depth is settled.

    Returns
    -------
    (size,) bool
        The marked pixels, flat.
    """
    pixel = np.asarray(pixel).reshape(-1)
    partner_pixel = np.asarray(partner_pixel).reshape(-1)
    if pixel.shape != partner_pixel.shape:
        raise ValueError(f"pixel and partner_pixel must have one entry per correspondence, got "
                         f"{pixel.shape[0]} and {partner_pixel.shape[0]}")
    shape = np.shape(partner_depth)
    for name, arr in (("partner_previous_depth", partner_previous_depth), ("partner_visibility", partner_visibility),
                      ("partner_previous_visibility", partner_previous_visibility)):
        if np.shape(arr) != shape:
            raise ValueError(f"{name} must have the shape of partner_depth {shape}, got {np.shape(arr)}")
    if not max_change > 0:
        raise ValueError(f"max_change must be > 0, got {max_change!r}")
    ok = (pixel >= 0) & (partner_pixel >= 0)
    q = partner_pixel[ok]
    d1 = np.asarray(partner_depth, np.float64).reshape(-1)[q]
    d0 = np.asarray(partner_previous_depth, np.float64).reshape(-1)[q]
    changed = (np.abs(d1 - d0) > max_change * np.abs(d1)) | (
        np.asarray(partner_visibility).reshape(-1)[q] != np.asarray(partner_previous_visibility).reshape(-1)[q])
    out = np.zeros(int(size), bool)
    out[pixel[ok][changed]] = True
    return out


def active_pixels(depth, previous_depth, visibility, previous_visibility, *, moved=None, max_change=1e-5,
                  margin_px=FREEZE_MARGIN_PX):
    """Unknowns of this iteration's depth system under the selective run (5.3).

    A visible pixel is *changed* when it was not visible at the previous
    solve, its label differs, ``|lambda - lambda_prev| > max_change * lambda``
    (the last two solves), or ``moved`` marks it; the active pixels are the
    visible pixels within ``margin_px`` (a square window) of a changed one.

    Parameters
    ----------
    depth : (H, W) float array
        Depths ``lambda`` of the last solve (iteration ``k - 1``).
    previous_depth : (H, W) float array
        Depths of the solve before it (``k - 2``); 0 where it had none.
    visibility : (H, W) int array
        Labels ``v`` of this iteration's system (after 3.4); unknowns are ``v >= 1``.
    previous_visibility : (H, W) int array
        Labels of the last solve's system.
    moved : (H, W) bool array, optional
        Pixels whose correspondences moved (:func:`moved_points`).
    max_change : float, optional
        Relative depth change below which a pixel is settled.
    margin_px : int, optional
        Chebyshev distance from a changed pixel within which pixels stay active.

    Returns
    -------
    active : (H, W) bool
        ``True`` for the unknowns to solve; fixed are ``visibility >= 1 & ~active``.
    """
    depth = np.asarray(depth)
    shape = depth.shape
    if depth.ndim != 2:
        raise ValueError(f"depth must be 2-D (H, W), got shape {shape}")
    for name, arr in (("previous_depth", previous_depth), ("visibility", visibility),
                      ("previous_visibility", previous_visibility), ("moved", moved)):
        if arr is not None and np.shape(arr) != shape:
            raise ValueError(f"{name} must have the shape of depth {shape}, got {np.shape(arr)}")
    if not max_change > 0:
        raise ValueError(f"max_change must be > 0, got {max_change!r}")
    if int(margin_px) != margin_px or margin_px < 0:
        raise ValueError(f"margin_px must be an integer >= 0, got {margin_px!r}")
    visibility = np.asarray(visibility)
    previous_visibility = np.asarray(previous_visibility)
    visible = visibility >= 1
    d = np.asarray(depth, dtype=np.float64)
    d0 = np.asarray(previous_depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        settled = (np.abs(d - d0) <= max_change * d) & (d0 > 0)
    changed = visible & ((visibility != previous_visibility) | ~settled)
    if moved is not None:
        changed |= np.asarray(moved, dtype=bool)
    if margin_px > 0 and changed.any():
        side = 2 * int(margin_px) + 1
        changed = cv2.dilate(changed.view(np.uint8), np.ones((side, side), np.uint8)).view(bool)
    return changed & visible


def fixed_interior(fixed):
    """Fixed pixels whose whole 3 x 3 window is fixed (outside the image counts as fixed).

    A correspondence's bilinear entries (2.49), (2.50) lie in the 2 x 2 pixels
    around its sub-pixel position, inside the 3 x 3 window of its rounded
    pixel: on this mask all of them are fixed, so its rows would be dropped.

    Parameters
    ----------
    fixed : (H, W) bool array

    Returns
    -------
    (H, W) bool
    """
    fixed = np.asarray(fixed, dtype=bool)
    if fixed.ndim != 2:
        raise ValueError(f"fixed must be 2-D (H, W), got shape {fixed.shape}")
    return cv2.erode(fixed.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)  # (the border does not erode)


def eliminate_fixed(block, fixed, values):
    """``block`` with the fixed pixel unknowns moved to the right side (5.3).

    Every entry ``a`` on a fixed pixel ``p`` of camera ``c`` becomes part of
    the right side, ``b -= a * values[c][p]``, and an explicit zero on one of
    the row's remaining pixel entries (rows keep their width). Rows left with
    no non-zero pixel entry are dropped: they no longer constrain an unknown.

    Parameters
    ----------
    block : EquationBlock
    fixed : dict
        ``{camera id: (H * W,) bool}``, the fixed pixels of a camera
        (row-major); cameras not in it have none.
    values : dict
        ``{camera id: (H * W,) float}``, their depths.

    Returns
    -------
    EquationBlock
        The same object when no entry is fixed.
    """
    if block.n_rows == 0:
        return block
    slots = [(k, cam) for k, cam in enumerate(block.cameras) if cam in fixed]
    if not slots:
        return block
    n_slots = len(block.cameras)
    sizes = np.zeros(n_slots, np.int64)
    offsets = np.zeros(n_slots, np.int64)
    masks, vals_parts, start = [], [], 0
    for k, cam in slots:
        f = np.asarray(fixed[cam], bool).reshape(-1)
        v = np.asarray(values[cam], np.float64).reshape(-1)
        if v.shape != f.shape:
            raise ValueError(f"values[{cam!r}] must have the shape of fixed[{cam!r}] {f.shape}, got {v.shape}")
        offsets[k], sizes[k] = start, f.size
        start += f.size
        masks.append(f)
        vals_parts.append(v)
    mask = masks[0] if len(masks) == 1 else np.concatenate(masks)
    value = vals_parts[0] if len(vals_parts) == 1 else np.concatenate(vals_parts)
    cols = np.ascontiguousarray(block.cols)
    cams = np.ascontiguousarray(block.cams)
    vals = np.ascontiguousarray(block.vals, dtype=np.float64)
    rhs = np.ascontiguousarray(block.rhs, dtype=np.float64)
    keep = np.empty(block.n_rows, np.bool_)
    n_keep, n_fixed, bad = _count(cols, cams, vals, mask.view(np.uint8), offsets, sizes, keep)
    if bad >= 0:
        r, e = divmod(int(bad), cols.shape[1])
        slot = int(cams[r, e])
        if not 0 <= slot < n_slots:
            raise ValueError(f"block {block.kind!r} has an entry with camera slot {slot} of {n_slots}")
        raise ValueError(f"block {block.kind!r} refers to pixel {int(cols[r, e])} beyond camera "
                         f"{block.cameras[slot]!r}'s {int(sizes[slot])} pixels")
    if n_fixed == 0:
        return block
    out_cols = np.empty((n_keep, cols.shape[1]), cols.dtype)
    out_cams = np.empty((n_keep, cols.shape[1]), cams.dtype)
    out_vals = np.empty((n_keep, cols.shape[1]), np.float64)
    out_rhs = np.empty(n_keep, np.float64)
    _fill(cols, cams, vals, rhs, mask.view(np.uint8), value, offsets, sizes, keep, out_cols, out_cams, out_vals, out_rhs)
    return EquationBlock(out_cols, out_cams, out_vals, out_rhs, block.cameras, block.kind)


def centres_settled(depth, centres, previous_centres, *, max_change):
    """Whether a camera's rows kept their centres through the last depth step (5.3, 3.5.5).

    The selective run fixes depths only while the centres of a camera and of
    its main partners (its projective rows) moved by at most ``max_change``
    of the camera's median depth; otherwise every row changed and all
    visible pixels are solved.

    Parameters
    ----------
    depth : (H, W) float array
        The camera's depths of the last solve (0 where none).
    centres, previous_centres : (n, 3) array_like
        The centres of the camera and its main partners after and before the last depth step.
    max_change : float
        ``freeze_max_change``.

    Returns
    -------
    bool
        False also when the camera has no depth.
    """
    depth = np.asarray(depth)
    scale = float(np.median(depth[depth > 0])) if (depth > 0).any() else 0.0
    if not scale > 0:
        return False
    for C, C0 in zip(centres, previous_centres):
        if np.linalg.norm(np.asarray(C) - np.asarray(C0)) > max_change * scale:
            return False
    return True


def selective_step(depth, previous_depth, visibility, previous_visibility, moved, partners, *, max_change,
                   margin_px=FREEZE_MARGIN_PX):
    """The selective run's unknowns of one main camera (5.3): :func:`active_pixels` with the moves marked.

    The changed pixels are the pixels of every correspondence that moved,
    appeared or changed its data visibility since the last solve (the
    repair's lists, 3.5.6, old and new position) and, for each partner solved
    in another group (5.2), the pixels whose correspondences see its depth or
    label change (:func:`partner_changed`).

    Parameters
    ----------
    depth, previous_depth : (H, W) float arrays
        The camera's depths of the last two solves.
    visibility : (H, W) uint8 array
        Its labels of this iteration's system.
    previous_visibility : (H, W) uint8 array
        Its labels of the last solve's system.
    moved : sequence of (N_k,) int arrays
        Per pair, the flat pixels of its moved correspondences.
    partners : sequence of (pixel, partner_pixel, partner_depth, partner_previous_depth, partner_visibility,
               partner_previous_visibility)
        Per pair with a main camera of another solve group, the arguments of :func:`partner_changed`.
    max_change : float
        ``freeze_max_change``.
    margin_px : int, optional
        ``FREEZE_MARGIN_PX``.

    Returns
    -------
    active : (H, W) bool
    """
    visibility = np.asarray(visibility)
    changed = np.zeros(visibility.size, bool)
    for pixels in moved:
        changed[pixels] = True
    for args in partners:
        changed |= partner_changed(*args, size=visibility.size, max_change=max_change)
    return active_pixels(depth, previous_depth, visibility, previous_visibility, moved=changed.reshape(visibility.shape),
                         max_change=max_change, margin_px=margin_px)


def selective_unknowns(visibilities: dict, actives: dict) -> dict:
    """The labels of the depth system's layout with the fixed pixels set to 0 (5.3).

    Parameters
    ----------
    visibilities : dict of (H, W) uint8 arrays
        Per camera, ``visibility_discontinuity``.
    actives : dict of (H, W) bool arrays
        Per camera with fixed pixels, its active pixels (:func:`selective_step`).

    Returns
    -------
    dict
        ``visibilities`` itself when ``actives`` is empty, else a copy with the cameras of ``actives`` masked.
    """
    if not actives:
        return visibilities
    out = dict(visibilities)
    for c, active in actives.items():
        out[c] = np.where(active, visibilities[c], 0).astype(visibilities[c].dtype)
    return out


def fixed_pixels(visibility, unknowns):
    """The fixed pixels (5.3): visible (``v >= 1``) and not unknowns of the system (:func:`selective_unknowns`)."""
    return (np.asarray(visibility) >= 1) & ~(np.asarray(unknowns) >= 1)


def _all_fixed(interior, pixel):
    """Matches whose rounded ``pixel`` (-1: outside) has its whole 3 x 3 window fixed, or is outside."""
    out = pixel < 0
    if interior is not None:
        ok = ~out
        out[ok] = interior[pixel[ok]]
    return out


def matches_with_unknowns(pixel_i, pixel_j, interior_i, interior_j, *, j_solved):
    """The correspondences that get rows (3.5.1) under the selective run (5.3).

    No rows for a match every entry of whose rows would be a fixed depth: its
    rounded pixel's 3 x 3 window is fixed (:func:`fixed_interior`) or outside
    the image in camera ``i`` and, when ``j``'s depths are unknowns of the
    same system (``j_solved``), in ``j`` too.

    Parameters
    ----------
    pixel_i, pixel_j : (M,) int64 arrays
        Rounded pixels of the matches in ``i`` and ``j`` (-1: outside).
    interior_i, interior_j : (H * W,) bool arrays or None
        Flat :func:`fixed_interior` of each camera, None for a camera without fixed pixels.
    j_solved : bool
        ``j`` is a main camera of this system.

    Returns
    -------
    use : (M,) bool
    """
    use = ~_all_fixed(interior_i, pixel_i)
    if j_solved:
        use |= ~_all_fixed(interior_j, pixel_j)
    return use


def moved_correspondence_pixels(X, previous_X, repaired, flags, previous_flags, cameras_before, cameras_after, *,
                                max_change):
    """The pixels of one pair's correspondences that moved in the repair, for the next selective run (5.3).

    A correspondence moved when it was repaired or split (3.5.6), its data
    visibility changed, or its point moved by more than ``max_change`` of its
    distance to the first camera's centre (:func:`moved_points`); its pixels
    at the last solve (old point, old centres) and at the next (new point, new
    centres) are marked.

    Parameters
    ----------
    X : (M, 3) float array
        The pair's correspondences after the repair.
    previous_X : (M, 3) float array
        Each one's point before it (its source row).
    repaired : (M,) bool
        Rows repaired or new.
    flags, previous_flags : (M, 2) bool
        Data visibility per side after and before the repair.
    cameras_before, cameras_after : sequence of Camera-like
        The pair's main cameras (the first the one whose centre scales the test) with the centres of the
        last solve and of the next one.
    max_change : float
        ``freeze_max_change``.

    Returns
    -------
    list of int32 arrays
        Per camera, the sorted unique flat pixels.
    """
    from .correspondences import project_rounded

    moved = repaired | (flags != previous_flags).any(axis=1) | moved_points(
        X, previous_X, cameras_before[0].C, max_change=max_change)
    out = []
    for before, after in zip(cameras_before, cameras_after):
        _, old = project_rounded(before, previous_X[moved])  # where the last solve had the rows
        _, new = project_rounded(after, X[moved])  # where the next one has them
        pixels = np.unique(np.concatenate([old, new]))
        out.append(pixels[pixels >= 0].astype(np.int32))
    return out


def keep_fixed(depth, residual, fixed, depth0, residual0):
    """Give the fixed pixels (5.3) their depth and residual of before the solve, in place; their count.

    Parameters
    ----------
    depth, residual : (H, W) arrays
        The solve's depths and residuals (3.25) of one camera.
    fixed : (H, W) bool
    depth0 : (H, W) array
        The depths the solve started from (``depth_interpolated``).
    residual0 : (H, W) array
        The last solve's residuals.
    """
    depth[fixed] = depth0[fixed]
    residual[fixed] = residual0[fixed]
    return int(np.count_nonzero(fixed))


@numba.njit(nogil=True, cache=True)
def _is_fixed(c, s, mask, offsets, sizes):  # pragma: no cover - compiled
    return c >= 0 and sizes[s] > 0 and mask[offsets[s] + c] != 0


@numba.njit(nogil=True, cache=True)
def _count(cols, cams, vals, mask, offsets, sizes, keep):  # pragma: no cover - compiled
    """Rows to keep (a non-zero entry on an unknown pixel) and the number of fixed entries; or the
    flat position of an entry beyond its camera's pixels (else -1)."""
    n, w = cols.shape
    n_keep = 0
    n_fixed = 0
    for r in range(n):
        free = False
        for e in range(w):
            c = cols[r, e]
            s = cams[r, e]
            if s < 0 or s >= sizes.size or (c >= 0 and sizes[s] > 0 and c >= sizes[s]):
                return 0, 0, r * w + e
            if _is_fixed(c, s, mask, offsets, sizes):
                n_fixed += 1
            elif c >= 0 and vals[r, e] != 0.0:
                free = True
        keep[r] = free
        if free:
            n_keep += 1
    return n_keep, n_fixed, -1


@numba.njit(nogil=True, cache=True)
def _fill(cols, cams, vals, rhs, mask, value, offsets, sizes, keep, out_cols, out_cams, out_vals,
          out_rhs):  # pragma: no cover - compiled
    """The kept rows, fixed entries moved to the right side and made zeros on the row's first free entry."""
    n, w = cols.shape
    m = 0
    for r in range(n):
        if not keep[r]:
            continue
        first = -1
        for e in range(w):
            if cols[r, e] >= 0 and vals[r, e] != 0.0 and not _is_fixed(cols[r, e], cams[r, e], mask, offsets, sizes):
                first = e
                break
        b = rhs[r]
        for e in range(w):
            c = cols[r, e]
            s = cams[r, e]
            if _is_fixed(c, s, mask, offsets, sizes):
                b -= vals[r, e] * value[offsets[s] + c]  # b - a lambda_fixed
                out_cols[m, e] = cols[r, first]
                out_cams[m, e] = cams[r, first]
                out_vals[m, e] = 0.0
            else:
                out_cols[m, e] = c
                out_cams[m, e] = s
                out_vals[m, e] = vals[r, e]
        out_rhs[m] = b
        m += 1
