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

__all__ = ["active_pixels", "moved_points", "partner_changed", "fixed_interior", "eliminate_fixed"]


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
                  margin_px=4):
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
