"""Visualisation of the fused depth maps, thesis section 3.8.

The steps, per main camera ``i``:

1. Redundancy removal (3.8.1): :func:`grid_size` (eq. (3.29)),
   :func:`redundancy_ratio` (eq. (3.30)) and :func:`remove_redundancy`
   (steps 1-3 of 3.8.1). Step 4, the max-flow re-run with the reduced data
   visibility, is done by the caller with the visibility kernel.
2. Back-projection of the depth map to 3D points (3.8.2, eq. (2.5)):
   :func:`back_project_depth_map`.
3. Triangulation on the image grid (3.8.3, Figure 3.15):
   :func:`triangulate_grid`.
4. Texturing from the camera of origin (3.8.4): :func:`colours_from_image`.

:func:`camera_mesh` runs 2-4 for one camera and returns a compact mesh
(vertices, faces, colours), which ``storage.export`` writes (3.8.5).

Pixels are addressed by their row-major linear index ``p = x + y * W``
(thesis 3.3.1); pixel ``p`` has its centre at image coordinates
``(p % W, p // W)`` (centre of the top-left pixel at (0, 0)).

Direction of the redundancy ratio
---------------------------------
Eq. (3.30) is printed as ``r_ip = g_ip / g_jq``, but the text around it says
that ``r_ip > 1`` means camera ``i`` should represent the surface, that data
with ``r_ip < 0.9`` is removed from ``i``, and that the camera with the
highest resolution ``R = 1 / g`` (the lowest grid size) represents each part
of the surface. With ``g = lambda / f`` (eq. (3.29)) a larger ``g`` is a
coarser sampling, so the printed ratio would make the *coarser* camera win.
The three textual statements agree with each other and with the stated goal
only for the ratio of resolutions

    r_ip = R_ip / R_jq = g_jq / g_ip,

which is what is implemented here: ``r_ip > 1`` <=> camera ``i`` samples the
surface more finely than its best competitor ``j``; the near camera beats the
far one.
"""

from __future__ import annotations

import numpy as np

from . import geometry
from ._mesh_kernels import grid_triangles

__all__ = [
    "focal_length",
    "grid_size",
    "redundancy_ratio",
    "remove_redundancy",
    "keep_overlap",
    "surface_mask",
    "data_fill",
    "back_project_depth_map",
    "triangulate_grid",
    "colours_from_image",
    "camera_mesh",
    "grid_mesh",
]

# Triangles of the grid square with corners l1 (top-left, offset 0), l2 (top-right, +1),
# l3 (bottom-left, +W), l4 (bottom-right, +W+1). Row k is the triangle *omitting* corner k+1.
# Each is ordered counter-clockwise as seen from the camera (x right, y down on the screen):
# for a fronto-parallel patch the normal (b - a) x (c - a) is -z_camera, towards the camera.
#   omit l1: (l2, l3, l4)   omit l2: (l1, l3, l4)   omit l3: (l1, l4, l2)   omit l4: (l1, l3, l2)
# Scheme a) of Figure 3.15 splits the square along the l1-l4 diagonal = {omit l2, omit l3};
# scheme b) splits it along the l2-l3 diagonal = {omit l1, omit l4}.
_CORNERS = np.array([[1, 2, 3], [0, 2, 3], [0, 3, 1], [0, 2, 1]])  # corner numbers 0..3 = l1..l4


def _as_image_array(array, name, ndim=2):
    array = np.asarray(array)
    if array.ndim != ndim:
        raise ValueError(f"{name} must be a {ndim}-D array, got shape {array.shape}")
    return array


def _same_shape(array, shape, name):
    if array.shape != shape:
        raise ValueError(f"{name} must have the depth map's shape {shape}, got {array.shape}")


def check_mesh(vertices, faces, colours=None, *, where="", finite=True):
    """Validated triangle mesh arrays: ``(V, F)`` or ``(V, F, C)``.

    ``vertices`` (M, 3) finite float64, ``faces`` (F, 3) int64 indexing them
    (an empty array becomes (0, 3)), ``colours`` (M, 3) uint8 when given;
    ``finite=False`` lets non-finite vertices through.
    ``ValueError`` naming the argument (prefixed by ``where``) otherwise.
    """
    pre = f"{where}: " if where else ""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{pre}vertices must have shape (M, 3), got {v.shape}")
    if finite and not np.all(np.isfinite(v)):
        raise ValueError(f"{pre}vertices must be finite")
    if f.size == 0:
        f = np.empty((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{pre}faces must be (F, 3) integers, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{pre}faces must index [0, {len(v)}), got [{f.min()}, {f.max()}]")
    f = f.astype(np.int64, copy=False)
    if colours is None:
        return v, f
    c = np.asarray(colours)
    if c.shape != v.shape or c.dtype != np.uint8:
        raise ValueError(f"{pre}colours must be ({len(v)}, 3) uint8, got {c.shape} {c.dtype}")
    return v, f, c


def focal_length(K):
    """Focal length ``f`` in pixels of a camera: the mean of ``K[0,0]`` and ``K[1,1]``.

    Parameters
    ----------
    K : (3, 3) array_like
        Internal parameters.

    Returns
    -------
    f : float
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    f = 0.5 * (abs(K[0, 0]) + abs(K[1, 1]))
    if not np.isfinite(f) or f <= 0:
        raise ValueError(f"K must have a positive focal length, got K[0,0]={K[0, 0]}, K[1,1]={K[1, 1]}")
    return float(f)


def grid_size(depth, focal):
    """Grid size of surface points, eq. (3.29): ``g_ip = lambda_ip / f_i``.

    The distance between the back-projections of two neighbouring pixels at
    depth ``lambda``; the resolution is ``R = 1 / g``.

    Parameters
    ----------
    depth : array_like, any shape
        z-depths ``lambda``.
    focal : float or array_like broadcastable to ``depth``
        Focal lengths ``f`` in pixels (see :func:`focal_length`).

    Returns
    -------
    g : ndarray, shape of ``depth`` broadcast with ``focal``, float64
        NaN where the depth is not finite and positive.
    """
    depth = np.asarray(depth, dtype=np.float64)
    focal = np.asarray(focal, dtype=np.float64)
    if np.any(~np.isfinite(focal) | (focal <= 0)):
        raise ValueError("focal must be finite and positive")
    with np.errstate(invalid="ignore"):
        g = depth / focal  # eq. (3.29)
        return np.where(np.isfinite(depth) & (depth > 0), g, np.nan)


def redundancy_ratio(depth, focal, pixel_index, other_grid, other_camera_number):
    """Best relative resolution of camera ``i`` against other cameras, eq. (3.30).

    Step 1 of 3.8.1 ("collect best r_ip for all data"). For every
    correspondence ``X_ij,pq`` of camera ``i`` (pixel ``p``) with another main
    camera ``j`` (pixel ``q``) the caller gives ``g_jq`` (:func:`grid_size` of
    ``lambda_jq`` in camera ``j``; pass only correspondences whose pixel ``q``
    is part of ``j``'s surface, i.e. ``v_jq > 0``). Per pixel ``p`` the best
    competitor is the one with the smallest ``g_jq`` (exact ties: the higher
    camera number), and

        r_ip = g_jq / g_ip = R_ip / R_jq,    g_ip = lambda_ip / f_i,

    the ratio of resolutions, so that ``r_ip > 1`` means camera ``i`` samples
    the surface more finely and should represent it (the thesis text; the
    printed eq. (3.30) is inverted, see the module docstring).

    Parameters
    ----------
    depth : (H, W) array_like
        Depth map ``lambda_i`` of camera ``i``.
    focal : float
        Focal length ``f_i`` in pixels.
    pixel_index : (N,) array_like of int
        Linear pixel index ``p = x + y * W`` in camera ``i`` of each correspondence.
    other_grid : (N,) array_like
        Grid size ``g_jq`` of each correspondence in its other camera ``j``.
    other_camera_number : (N,) array_like of int
        Number of that other camera ``j`` (its position in the main camera list).

    Returns
    -------
    ratio : (H, W) ndarray, float64
        Best ``r_ip``; NaN where the pixel has no usable correspondence or no
        valid depth.
    best_camera_number : (H, W) ndarray, int64
        Number of the best competitor ``j``; -1 where ``ratio`` is NaN.
    """
    depth = _as_image_array(depth, "depth")
    H, W = depth.shape
    pixel_index = np.asarray(pixel_index).reshape(-1)
    other_grid = np.asarray(other_grid, dtype=np.float64).reshape(-1)
    other_camera_number = np.asarray(other_camera_number).reshape(-1)
    n = pixel_index.shape[0]
    if other_grid.shape[0] != n:
        raise ValueError(f"other_grid must have one value per correspondence: {other_grid.shape[0]} != {n}")
    if other_camera_number.shape[0] != n:
        raise ValueError(
            f"other_camera_number must have one value per correspondence: {other_camera_number.shape[0]} != {n}"
        )
    if n and not np.issubdtype(pixel_index.dtype, np.integer):
        raise ValueError(f"pixel_index must be integer, got dtype {pixel_index.dtype}")
    if n and (pixel_index.min() < 0 or pixel_index.max() >= H * W):
        raise ValueError(f"pixel_index must lie in [0, {H * W}), got [{pixel_index.min()}, {pixel_index.max()}]")
    if n and not np.issubdtype(other_camera_number.dtype, np.integer):
        raise ValueError(f"other_camera_number must be integer, got dtype {other_camera_number.dtype}")
    g_i = grid_size(depth, focal).reshape(-1)  # eq. (3.29) in camera i

    ratio = np.full(H * W, np.nan)
    best = np.full(H * W, -1, dtype=np.int64)
    ok = np.isfinite(other_grid) & (other_grid > 0)
    p, g_j, cam = pixel_index[ok].astype(np.int64), other_grid[ok], other_camera_number[ok].astype(np.int64)
    if p.size:
        # best correspondence per pixel: smallest g_jq, then highest camera number
        order = np.lexsort((-cam, g_j, p))
        p, g_j, cam = p[order], g_j[order], cam[order]
        first = np.ones(p.size, dtype=bool)
        first[1:] = p[1:] != p[:-1]
        p, g_j, cam = p[first], g_j[first], cam[first]
        with np.errstate(invalid="ignore", divide="ignore"):
            r = g_j / g_i[p]  # eq. (3.30) as a ratio of resolutions R_ip / R_jq
        valid = np.isfinite(r)
        ratio[p[valid]] = r[valid]
        best[p[valid]] = cam[valid]
    return ratio.reshape(H, W), best.reshape(H, W)


def remove_redundancy(
    visibility,
    ratio,
    camera_number,
    other_best_camera_number,
    *,
    redundancy_low=0.9,
    redundancy_high=1.1,
):
    """New data visibility of camera ``i`` after redundancy removal, 3.8.1 steps 2-3.

    With ``r_ip`` from :func:`redundancy_ratio` (``r > 1``: camera ``i`` has
    the finer grid):

    2. where ``r_ip < redundancy_low`` the data is removed, ``v_ip = 2 -> 1``;
    3. where ``redundancy_low <= r_ip <= redundancy_high`` (cameras of about
       the same resolution, ``r`` oscillates around 1 in all of them) and this
       camera's number is lower than its competitor's, ``v_ip = 2 -> 1``: the
       camera with the higher number represents the surface.

    Pixels with ``v != 2`` or NaN ratio are unchanged. Step 4 (max-flow with
    the new data visibility) is left to the caller.

    Parameters
    ----------
    visibility : (H, W) array_like of uint8
        Visibility ``v_i``: 0 hidden, 1 interpolated, 2 data-supported.
    ratio : (H, W) array_like
        Best ratio ``r_ip``, NaN where there is no competitor.
    camera_number : int
        Number of camera ``i``.
    other_best_camera_number : (H, W) array_like of int
        Number of the competitor that gave ``ratio`` (-1 where none).
    redundancy_low, redundancy_high : float
        Bounds of the tie band, ``FusionOptions.redundancy_low/high`` (0.9, 1.1).

    Returns
    -------
    visibility : (H, W) ndarray, uint8
        A new array; the input is not modified.
    """
    visibility = _as_image_array(visibility, "visibility")
    ratio = np.asarray(ratio, dtype=np.float64)
    other = np.asarray(other_best_camera_number)
    _same_shape(ratio, visibility.shape, "ratio")
    _same_shape(other, visibility.shape, "other_best_camera_number")
    if not (0 < redundancy_low <= redundancy_high):
        raise ValueError(
            f"redundancy_low, redundancy_high must satisfy 0 < low <= high, got {redundancy_low}, {redundancy_high}"
        )
    data = visibility == 2
    with np.errstate(invalid="ignore"):
        worse = ratio < redundancy_low  # step 2: a clearly finer camera exists
        tie = (ratio >= redundancy_low) & (ratio <= redundancy_high) & (camera_number < other)  # step 3
    out = np.array(visibility, dtype=np.uint8, copy=True)
    out[data & (worse | tie)] = 1
    return out


def keep_overlap(before, after, *, radius_px=2):
    """Visibility after redundancy removal with a seam of overlap kept (ours, after 3.8.1).

    Pixels visible before the removal (``before >= 1``) but not after it,
    within ``radius_px`` (chessboard distance) of a pixel still visible after
    it, get their label of ``before`` back, so that the parts of neighbouring
    cameras overlap by a few pixels instead of leaving gaps at the seams the
    max-flow re-run (3.8.1 step 4) draws.

    Parameters
    ----------
    before, after : (H, W) array_like of uint8
        Visibility before redundancy removal and after it (with the max-flow re-run).
    radius_px : int
        Width of the kept seam in pixels; 0 returns ``after`` unchanged.

    Returns
    -------
    visibility : (H, W) ndarray of uint8
    """
    from scipy import ndimage

    before = _as_image_array(before, "before")
    after = np.asarray(after)
    _same_shape(after, before.shape, "after")
    if isinstance(radius_px, bool) or int(radius_px) != radius_px or radius_px < 0:
        raise ValueError(f"radius_px must be an integer >= 0, got {radius_px!r}")
    out = np.array(after, dtype=np.uint8, copy=True)
    if radius_px == 0:
        return out
    kept = after >= 1
    near = ndimage.maximum_filter(kept, size=2 * int(radius_px) + 1, mode="constant", cval=False)
    back = near & ~kept & (before >= 1)
    out[back] = np.asarray(before, dtype=np.uint8)[back]
    return out


def surface_mask(depth, visible, *, discontinuity=None):
    """Pixels that become mesh vertices: visible, not on a discontinuity, finite depth > 0.

    Parameters
    ----------
    depth : (H, W) array_like
    visible : (H, W) array_like
        Bool mask, or a visibility map (any value > 0 counts as visible).
    discontinuity : (H, W) array_like of bool, optional
        Discontinuity map (3.4); its pixels are excluded.

    Returns
    -------
    mask : (H, W) ndarray of bool
    """
    depth = _as_image_array(depth, "depth")
    visible = np.asarray(visible)
    _same_shape(visible, depth.shape, "visible")
    with np.errstate(invalid="ignore"):
        mask = (visible > 0) & np.isfinite(depth) & (depth > 0)
    if discontinuity is not None:
        discontinuity = np.asarray(discontinuity)
        _same_shape(discontinuity, depth.shape, "discontinuity")
        mask &= ~discontinuity.astype(bool)
    return mask


def data_fill(depth, mask, data_depth, *, fill=None, replace_tolerance=0.0):
    """Vertex depths of the export with the data depths put back (ours, after 3.8.2).

    The fused depth map leaves out pixels the data supports: pixels on a
    discontinuity line (3.4.3) and pixels the visibility max-flow (3.6.4)
    hid, and at depth edges the surface model smooths the fused depth away
    from the data. With ``data_depth``, the per-pixel mean depth of the
    correspondences that project into a pixel (eq. (3.8) applied to the
    final correspondences; 0 where none):

    * ``fill``: pixels in ``fill`` that are not in ``mask`` and have a data
      depth become vertices with that depth;
    * ``replace_tolerance`` > 0: vertices in ``mask`` whose fused depth
      differs from their data depth by more than ``replace_tolerance`` times
      the data depth take the data depth.

    Parameters
    ----------
    depth : (H, W) array_like
        Fused depths ``lambda``.
    mask : (H, W) array_like of bool
        Vertices of the thesis' export (:func:`surface_mask`).
    data_depth : (H, W) array_like
        Data depths, 0 (or not finite) where a pixel has no correspondence.
    fill : (H, W) array_like of bool, optional
        Pixels that may be filled (default none).
    replace_tolerance : float
        Relative tolerance of the replacement; 0 disables it.

    Returns
    -------
    depth : (H, W) ndarray of float64
        Vertex depths (a new array).
    mask : (H, W) ndarray of bool
        Vertices.
    filled, replaced : (H, W) ndarray of bool
        Pixels added, and vertices whose depth was replaced.
    """
    depth = _as_image_array(depth, "depth")
    mask = np.asarray(mask, dtype=bool)
    _same_shape(mask, depth.shape, "mask")
    data = np.asarray(data_depth, dtype=np.float64)
    _same_shape(data, depth.shape, "data_depth")
    if not (np.isfinite(replace_tolerance) and replace_tolerance >= 0):
        raise ValueError(f"replace_tolerance must be a number >= 0, got {replace_tolerance!r}")
    with np.errstate(invalid="ignore"):
        has = np.isfinite(data) & (data > 0)
    out = np.array(depth, dtype=np.float64, copy=True)
    if fill is None:
        filled = np.zeros(depth.shape, bool)
    else:
        fill = np.asarray(fill, dtype=bool)
        _same_shape(fill, depth.shape, "fill")
        filled = fill & ~mask & has
    replaced = np.zeros(depth.shape, bool)
    if replace_tolerance > 0:
        with np.errstate(invalid="ignore"):
            replaced = mask & has & ~(np.abs(out - data) <= replace_tolerance * data)
    take = filled | replaced
    out[take] = data[take]
    return out, mask | filled, filled, replaced


def back_project_depth_map(K, R, C, depth, visible):
    """3D points of the visible pixels of a depth map, 3.8.2 / eq. (2.5).

    ``X_ip = C_i + lambda_ip R_i^T K_i^-1 (x, y, 1)^T`` at the pixel centres.

    Parameters
    ----------
    K, R, C : camera ``P = K R [I | -C]``; (3, 3), (3, 3), (3,).
    depth : (H, W) array_like
        z-depths ``lambda``.
    visible : (H, W) array_like
        Bool mask or visibility map (> 0 is visible). Pixels with a depth that
        is not finite and positive are skipped as well (see :func:`surface_mask`).

    Returns
    -------
    points : (M, 3) ndarray, float64
    pixel_index : (M,) ndarray, int64
        Row-major linear index ``x + y * W`` of each point's pixel, increasing.
    """
    depth = _as_image_array(depth, "depth")
    W = depth.shape[1]
    pixel_index = np.flatnonzero(surface_mask(depth, visible))
    pixels = np.stack([pixel_index % W, pixel_index // W], axis=1).astype(np.float64)
    points = geometry.back_project(K, R, C, pixels, depth.reshape(-1)[pixel_index])  # eq. (2.5)
    return points, pixel_index


def triangulate_grid(depth, visible, *, discontinuity=None, max_depth_jump=None):
    """Triangles of a depth map on its image grid, 3.8.3 / Figure 3.15.

    Every grid square has corners l1 (top-left, pixel ``p``), l2 (top-right,
    ``p + 1``), l3 (bottom-left, ``p + W``) and l4 (bottom-right, ``p + W + 1``)
    with depths ``lambda_1..4``. Only pixels of :func:`surface_mask` (visible,
    not on a discontinuity, valid depth) are vertices.

    * all four corners visible: if ``|lambda_1 - lambda_4| < |lambda_2 - lambda_3|``
      use scheme a), the split along the l1-l4 diagonal, triangles
      (l1, l3, l4) and (l1, l4, l2); otherwise scheme b), the split along the
      l2-l3 diagonal, (l1, l3, l2) and (l2, l3, l4). The diagonal joins the two
      corners of the most similar depth.
    * exactly one corner invisible (the border of the surface): the single
      triangle of the other three.
    * two or more invisible: no triangle.

    Triangles never span a discontinuity, as discontinuity pixels are not
    vertices. With ``max_depth_jump`` set, a triangle is also dropped when its
    relative depth range ``(max - min) / min`` over its three corners exceeds
    it (a guard against "curtains" across depth jumps the discontinuity map
    missed; e.g. 0.05). Default None (or 0): off, the thesis has no such rule.

    Winding: every triangle is counter-clockwise as seen from the camera
    (on screen, x right, y down), so its normal ``(b - a) x (c - a)`` of the
    back-projected points faces the camera.

    Parameters
    ----------
    depth : (H, W) array_like
    visible : (H, W) array_like
        Bool mask or visibility map (> 0 is visible).
    discontinuity : (H, W) array_like of bool, optional
    max_depth_jump : float, optional
        Largest relative depth range within a triangle; None or 0 disables the test.

    Returns
    -------
    faces : (F, 3) ndarray, int64
        Linear pixel indices ``x + y * W`` of the triangle corners, ordered
        by grid square (row-major).
    """
    depth = _as_image_array(depth, "depth")
    H, W = depth.shape
    if max_depth_jump is not None and not (np.isfinite(max_depth_jump) and max_depth_jump >= 0):
        raise ValueError(f"max_depth_jump must be None, 0 (off) or a positive number, got {max_depth_jump!r}")
    if max_depth_jump == 0:
        max_depth_jump = None
    mask = surface_mask(depth, visible, discontinuity=discontinuity)
    if H < 2 or W < 2:
        return np.empty((0, 3), dtype=np.int64)
    # square by square (row-major), the triangle omitting corner k (l1..l4 = 0..3) when k is the single
    # missing corner, or when all four are visible and the Figure 3.15 scheme contains it (compiled)
    args = (np.ascontiguousarray(mask), np.ascontiguousarray(depth, dtype=np.float64), _CORNERS,
            0.0 if max_depth_jump is None else float(max_depth_jump))
    faces = np.empty((grid_triangles(*args, np.empty((0, 3), np.int64)), 3), dtype=np.int64)  # count, then fill
    if len(faces):
        grid_triangles(*args, faces)
    return faces


def colours_from_image(image, pixel_index):
    """Vertex colours from the camera of origin, 3.8.4: the point of ``lambda_ip`` gets ``I_ip``.

    Parameters
    ----------
    image : (H, W, 3) array_like of uint8
        RGB image of the camera.
    pixel_index : (M,) array_like of int
        Linear pixel indices ``x + y * W``.

    Returns
    -------
    colours : (M, 3) ndarray, uint8
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    pixel_index = np.asarray(pixel_index).reshape(-1)
    n = image.shape[0] * image.shape[1]
    if pixel_index.size:
        if not np.issubdtype(pixel_index.dtype, np.integer):
            raise ValueError(f"pixel_index must be integer, got dtype {pixel_index.dtype}")
        if pixel_index.min() < 0 or pixel_index.max() >= n:
            raise ValueError(f"pixel_index must lie in [0, {n}), got [{pixel_index.min()}, {pixel_index.max()}]")
    return image.reshape(n, 3)[pixel_index]


def camera_mesh(K, R, C, depth, visible, image, *, discontinuity=None, max_depth_jump=None, keep_isolated=False):
    """Textured mesh of one main camera's depth map, 3.8.2-3.8.4.

    Back-projects the surface pixels (:func:`back_project_depth_map`),
    triangulates them on the grid (:func:`triangulate_grid`) and colours them
    from the camera's image (:func:`colours_from_image`).

    Parameters
    ----------
    K, R, C : camera ``P = K R [I | -C]``.
    depth : (H, W) array_like
        Depth map ``lambda_i`` (after redundancy removal and the max-flow re-run).
    visible : (H, W) array_like
        Bool mask or visibility map (> 0 is part of the surface).
    image : (H, W, 3) array_like of uint8
        RGB image of the camera.
    discontinuity : (H, W) array_like of bool, optional
    max_depth_jump : float, optional
        See :func:`triangulate_grid`.
    keep_isolated : bool
        Keep vertices that belong to no triangle (default False: drop them).

    Returns
    -------
    vertices : (M, 3) ndarray, float64
    faces : (F, 3) ndarray, int64
        Indices into ``vertices``, counter-clockwise as seen from the camera.
    colours : (M, 3) ndarray, uint8
    """
    depth = _as_image_array(depth, "depth")
    image = np.asarray(image)
    if image.shape[:2] != depth.shape:
        raise ValueError(f"image must have the depth map's size {depth.shape}, got {image.shape}")
    vertices, faces, pixel_index = grid_mesh(K, R, C, depth, visible, discontinuity=discontinuity,
                                             max_depth_jump=max_depth_jump, keep_isolated=keep_isolated)
    return vertices, faces, colours_from_image(image, pixel_index)


def grid_mesh(K, R, C, depth, visible, *, discontinuity=None, max_depth_jump=None, keep_isolated=False):
    """The untextured mesh of a depth map, 3.8.2-3.8.3: :func:`camera_mesh` without the colours.

    Returns
    -------
    vertices : (M, 3) ndarray, float64
        Back-projected surface pixels (:func:`back_project_depth_map`).
    faces : (F, 3) ndarray, int64
        Indices into ``vertices`` (:func:`triangulate_grid`).
    pixel_index : (M,) ndarray, int64
        Each vertex's row-major pixel.
    """
    depth = _as_image_array(depth, "depth")
    mask = surface_mask(depth, visible, discontinuity=discontinuity)
    faces = triangulate_grid(depth, mask, max_depth_jump=max_depth_jump)
    if not keep_isolated:
        used = np.zeros(mask.size, dtype=bool)
        used[faces.reshape(-1)] = True
        mask = used.reshape(mask.shape)
    vertices, pixel_index = back_project_depth_map(K, R, C, depth, mask)
    # compact re-indexing: pixel index -> position in the vertex list
    lookup = np.full(mask.size, -1, dtype=np.int64)
    lookup[pixel_index] = np.arange(pixel_index.size)
    return vertices, lookup[faces], pixel_index
