"""Transfer of depths to other cameras, thesis 5.3 (future work), ours.

The thesis: "The interpolated depths could be transferred to other cameras by
creating new correspondences. The problems behind this are to which camera
pair(s) should the new correspondence be added and if it is correct to do
so, with respect to occlusions."

Here a main camera ``j`` takes a depth for a pixel it hides (``v = 0``, off
its discontinuity lines) from another main camera's surface (its pixels with
``v >= 1``, data or interpolated): that surface is triangulated on its grid as
for the export (3.8.3, Figure 3.15, no triangle across a depth jump) and
rendered into ``j`` (:func:`surface_seen_from`, a z-buffer). The occlusion
question is answered by the images: a rendered depth is taken only where it
explains ``j``'s colour in the other cameras
(:func:`workers.visibility.colour_consistent`), and of several surfaces the
nearest that does (:func:`nearest_consistent`): a nearer surface that ``j``
sees would have ``j``'s colour, a farther one that ``j`` cannot see would not.
Which pair takes the "new correspondence": none; the transferred depth
becomes a row of its own in ``j``'s system (a data row (2.50) whose depth is
the source surface's, :func:`workers.depth.transfer_equations`), so
``j``'s surface there follows the source camera's, one iteration behind it,
as the groups of 5.2 follow each other.

The whole step of one camera is :func:`transfer_step` (called by
:func:`workers.discontinuity.discontinuity_step`). Off by default
(``FusionOptions.transfer_from_iteration = 0``); what it gains and costs is
measured in docs/fusion.md.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from . import visibility as _vis
from .evaluation import rasterize_depth
from .mesh import grid_mesh

if TYPE_CHECKING:
    from workers.options import FusionOptions

__all__ = ["transfer_step", "untransferred", "surface_seen_from", "transfer_candidates", "nearest_consistent",
           "off_depth_jumps"]


def _camera(camera, name, size=3):
    if not (isinstance(camera, (tuple, list)) and len(camera) == size):
        raise ValueError(f"{name} must be a tuple of {size} items, got {type(camera).__name__}")
    return camera


def surface_seen_from(depth, visible, camera, view, *, discontinuity=None, max_depth_jump=0.02):
    """z-depth map of one camera's surface as another camera sees it (a z-buffer).

    The surface pixels (visible, off the discontinuity lines, with a positive
    depth) are back-projected (eq. (2.5)) and triangulated on the grid as for
    the export (:func:`workers.mesh.grid_mesh`; 3.8.3, Figure 3.15; no
    triangle whose depth range exceeds ``max_depth_jump`` of its nearest
    corner), and the triangles are rendered into ``view`` at its pixel
    centres, the nearest winning (:func:`workers.evaluation.rasterize_depth`).

    Parameters
    ----------
    depth : (H, W) array_like
        z-depths ``lambda_i`` of the source camera.
    visible : (H, W) array_like
        Its visibility map or a bool mask (> 0: part of the surface).
    camera : tuple (K, R, C)
        The source camera, ``P = K R [I | -C]``.
    view : tuple (K, R, C, width, height)
        The camera to render into.
    discontinuity : (H, W) array_like of bool, optional
        The source's discontinuity lines (no vertex on them).
    max_depth_jump : float, optional
        > 0: largest relative depth range of a triangle (the export's rule, 0.02).

    Returns
    -------
    (height, width) ndarray of float64
        The z-depth in ``view`` of the nearest surface triangle at each pixel
        centre, 0 where none projects.
    """
    K, R, C = _camera(camera, "camera")
    Kv, Rv, Cv, width, height = _camera(view, "view", 5)
    if not (np.isfinite(max_depth_jump) and max_depth_jump > 0):
        raise ValueError(f"max_depth_jump must be > 0, got {max_depth_jump!r}")
    vertices, faces, _ = grid_mesh(K, R, C, depth, visible, discontinuity=discontinuity,
                                   max_depth_jump=max_depth_jump)
    return rasterize_depth(vertices, faces, Kv, Rv, Cv, width, height)


def transfer_candidates(visibility, discontinuity, seen):
    """Per source, the pixels that may take its depth: hidden, off the lines, and covered by its surface.

    Parameters
    ----------
    visibility : (H, W) int array
        The camera's labels (0 hidden, 1 interpolated, 2 data).
    discontinuity : (H, W) array_like of bool
        Its discontinuity lines (never candidates: they separate depths).
    seen : sequence of (H, W) arrays
        The other cameras' surfaces in this camera (:func:`surface_seen_from`), 0 where none.

    Returns
    -------
    candidates : (S, H, W) ndarray of bool
        Per source, the hidden pixels off the lines that its surface covers.
    """
    visibility = np.asarray(visibility)
    discontinuity = np.asarray(discontinuity, dtype=bool)
    if visibility.ndim != 2 or discontinuity.shape != visibility.shape:
        raise ValueError(f"visibility and discontinuity must be (H, W) maps of one shape, got "
                         f"{visibility.shape} and {discontinuity.shape}")
    hidden = (visibility == 0) & ~discontinuity
    out = np.zeros((len(seen),) + visibility.shape, bool)
    for s, z in enumerate(seen):
        z = np.asarray(z)
        if z.shape != visibility.shape:
            raise ValueError(f"seen[{s}] must have the visibility's shape {visibility.shape}, got {z.shape}")
        out[s] = hidden & np.isfinite(z) & (z > 0)
    return out


def nearest_consistent(seen, consistent, visibility, *, min_region_px=4):
    """The transferred depth of each pixel: the nearest source whose depth the images confirm.

    Of the sources whose depth at a pixel is ``consistent`` (their surface
    explains the pixel's colour), the nearest is taken: the camera sees the
    nearest of the surfaces that it can see (an occluder it sees has its
    colour; a surface behind one does not). The transferred pixels then
    form 4-connected regions; a region smaller than ``min_region_px`` that
    touches no visible pixel (8-neighbourhood) is dropped (too small to be
    more than a chance match).

    Parameters
    ----------
    seen : sequence of (H, W) arrays
        Per source, its depths in this camera (0 where none).
    consistent : (S, H, W) array_like of bool
        Per source, where its depth passed the colour test.
    visibility : (H, W) int array
        The camera's labels (``>= 1`` is visible).
    min_region_px : int, optional
        >= 1: smallest region that may stand alone (4 px).

    Returns
    -------
    transferred : (H, W) ndarray of bool
    depth : (H, W) ndarray of float64
        The transferred depth (0 elsewhere).
    source : (H, W) ndarray of int8
        Index of the source in ``seen`` (-1 elsewhere).
    """
    import scipy.ndimage as ndi

    visibility = np.asarray(visibility)
    consistent = np.asarray(consistent, dtype=bool)
    if consistent.shape != (len(seen),) + visibility.shape:
        raise ValueError(f"consistent must have shape {(len(seen),) + visibility.shape}, got {consistent.shape}")
    if isinstance(min_region_px, bool) or int(min_region_px) != min_region_px or min_region_px < 1:
        raise ValueError(f"min_region_px must be an integer >= 1, got {min_region_px!r}")
    shape = visibility.shape
    depth = np.full(shape, np.inf)
    source = np.full(shape, -1, np.int8)
    for s, z in enumerate(seen):
        z = np.asarray(z, dtype=np.float64)
        take = consistent[s] & (z < depth)
        depth[take] = z[take]
        source[take] = s
    transferred = source >= 0
    if transferred.any() and min_region_px > 1:
        labels, n = ndi.label(transferred)
        size = np.bincount(labels.reshape(-1), minlength=n + 1)
        touches = np.zeros(n + 1, bool)
        near = ndi.binary_dilation(visibility >= 1, structure=np.ones((3, 3), bool))
        touches[np.unique(labels[near & transferred])] = True
        keep = (size >= min_region_px) | touches
        keep[0] = False
        transferred = keep[labels]
    depth[~transferred] = 0.0
    source[~transferred] = -1
    return transferred, depth, source


def off_depth_jumps(transferred, transferred_depth, depth, visible, *, max_depth_jump=0.02):
    """Transferred pixels without a depth jump to the camera's own surface beside them.

    The discontinuity lines (3.4) were found before the transfer, so a
    transferred depth beside a visible pixel of another depth (the background
    that the far-side test hid beside a foreground edge, now given the
    background's depth) would join the two surfaces in the surface model
    (2.31)-(2.41) and smooth across the edge. Such pixels stay hidden: a line
    one pixel wide between the two, as a discontinuity line is (3.4.3).

    Parameters
    ----------
    transferred : (H, W) array_like of bool
    transferred_depth : (H, W) array_like of float
        Their depths.
    depth : (H, W) array_like of float
        The camera's own depths, read where ``visible`` and not ``transferred``.
    visible : (H, W) array_like of bool
    max_depth_jump : float, optional
        > 0: largest relative difference ``|a - b| / min(a, b)`` to an 8-neighbour.

    Returns
    -------
    (H, W) ndarray of bool
        ``transferred`` without the pixels that have a jump to a neighbour.
    """
    transferred = np.asarray(transferred, dtype=bool)
    shape = transferred.shape
    t_depth = np.asarray(transferred_depth, dtype=np.float64)
    own = np.asarray(depth, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    if len(shape) != 2 or t_depth.shape != shape or own.shape != shape or visible.shape != shape:
        raise ValueError(f"transferred, transferred_depth, depth and visible must be (H, W) maps of one shape, got "
                         f"{shape}, {t_depth.shape}, {own.shape} and {visible.shape}")
    if not (np.isfinite(max_depth_jump) and max_depth_jump > 0):
        raise ValueError(f"max_depth_jump must be > 0, got {max_depth_jump!r}")
    neighbour = np.where(visible & ~transferred & (own > 0), own, np.nan)
    H, W = shape
    pad = np.pad(neighbour, 1, constant_values=np.nan)
    jump = np.zeros(shape, bool)
    with np.errstate(invalid="ignore"):
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy or dx:
                    n = pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
                    jump |= np.abs(n - t_depth) > max_depth_jump * np.minimum(n, t_depth)
    return transferred & ~jump


def transfer_step(depth, visibility, discontinuity, image, others, *, camera, sources, options: FusionOptions):
    """Depths transferred to one main camera's hidden pixels from the other main cameras' surfaces (5.3).

    Each source's surface of the last iteration (``v >= 1``) is rendered into
    ``camera`` (:func:`surface_seen_from`); a hidden pixel off the lines
    (:func:`transfer_candidates`) takes a rendered depth where it explains the
    pixel's colour in the other cameras
    (:func:`workers.visibility.colour_consistent`) and the colour is not one
    of the other hidden pixels' (the invisible histogram of eqs.
    (3.27)-(3.28), ``h0`` in bins of ``transfer_histogram_bin_width``), the
    nearest such surface at each pixel (:func:`nearest_consistent`), and not
    beside a depth jump to this camera's own surface (:func:`off_depth_jumps`).

    Parameters
    ----------
    depth : (H, W) float array
        This camera's depths (after the discontinuity detection).
    visibility : (H, W) uint8 array
        Its labels.
    discontinuity : (H, W) bool array
        Its lines.
    image : (H, W, 3) uint8 array
        Its image.
    others : sequence of (K, R, C, image)
        The cameras it shares a pair with (the colour tests).
    camera : Camera-like
        ``K``, ``R``, ``C``, ``width``, ``height`` of this camera.
    sources : sequence of (depth, visibility, discontinuity or None, Camera-like)
        The other main cameras' last maps (their lines None before the first discontinuity step).
    options : FusionOptions
        ``transfer_max_depth_jump``, ``transfer_colour_floor``, ``transfer_colour_cameras``,
        ``transfer_min_region_px``, ``transfer_histogram_bin_width``, ``histogram_threshold``.

    Returns
    -------
    transferred : (H, W) float32
        The transferred depths, 0 where none.
    """
    o = options
    view = (camera.K, camera.R, camera.C, camera.width, camera.height)
    seen = [surface_seen_from(d, v, (c.K, c.R, c.C), view, discontinuity=lines, max_depth_jump=o.transfer_max_depth_jump)
            for d, v, lines, c in sources]
    candidates = transfer_candidates(visibility, discontinuity, seen)
    out = np.zeros(visibility.shape, np.float32)
    if not candidates.any():
        return out
    background = _vis.invisible_histogram(image, visibility >= 1, histogram_bin_width=o.transfer_histogram_bin_width,
                                          histogram_threshold=o.histogram_threshold) > 0  # eq. (3.28)
    consistent = np.stack([
        _vis.colour_consistent(z, c & ~background, image, view[:3], others,
                               colour_floor=o.transfer_colour_floor, min_cameras=o.transfer_colour_cameras)
        for z, c in zip(seen, candidates)])
    transferred, transferred_depth, _ = nearest_consistent(seen, consistent, visibility,
                                                           min_region_px=o.transfer_min_region_px)
    transferred = off_depth_jumps(transferred, transferred_depth, depth, visibility >= 1,
                                  max_depth_jump=o.transfer_max_depth_jump)
    out[transferred] = transferred_depth[transferred]
    return out


def untransferred(visibility, transferred):
    """The labels with the transferred pixels hidden, as they were before the transfer (5.3).

    What the repair (3.5.6) reads: a match on a transferred pixel is one that
    this camera hid, and the repair would move it onto the other camera's
    surface and make it data on both sides (measured on the castle: 3x the
    repairs, and the data pixels' median error 0.089% -> 0.095%).

    Parameters
    ----------
    visibility : (H, W) uint8 array
        ``visibility_discontinuity``.
    transferred : (H, W) float array
        The transferred depths (0 where none).

    Returns
    -------
    visibility : (H, W) array of ``visibility``'s dtype
    """
    return np.where(transferred > 0, 0, visibility).astype(visibility.dtype)
