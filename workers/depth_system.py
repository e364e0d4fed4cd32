"""The coupled sparse least-squares depth system of thesis section 3.5.

One linear system over all main cameras (eqs. (3.15)-(3.19)):

* unknowns (eq. (3.16), :class:`UnknownLayout`): for each main camera, in the
  order of ``camera_ids``, its visible pixels (``v >= 1``) tile by tile
  (:data:`UNKNOWN_TILE`), then 3 centre unknowns per main camera (all centres
  after all pixels);
* surface-model rows per main camera (:func:`surface_equations`, eqs. (2.31),
  (2.37), (2.41) with the order fallback of 3.5.3);
* projective rows per pair (:func:`projective_equations`, eqs. (2.49), (3.14));
* a weak centre prior fixing the gauge (:func:`centre_prior`).

Each builder returns an :class:`EquationBlock` that refers to pixels by their
row-major index *in its own camera* and to camera ids, so blocks can be built
independently (one task per camera or pair) and offset into the global system
once by :func:`assemble`. :func:`solve` solves the least-squares problem
``min ||A x - b||`` (the normal equations (3.19)) warm-started from ``x0``;
:func:`unpack` and :func:`residual_map` turn the solution back into per-camera
depth maps, centres (3.5.5) and the residual ``Lambda_res`` of eq. (3.25).

The fusion's reduction never builds ``A``: each equations task reduces its
rows to a :class:`NormalBlock` (``A_B^T A_B``, ``A_B^T b_B`` over the cameras
they touch, pixel-centre part factored), :func:`normal_system` sums them into
a :class:`NormalSystem`, and :func:`solve_normal` / :func:`normal_residual_map`
solve and measure on it (same tolerance and stopping measure as :func:`solve`).

Every row is a weighted residual in depth units: surface rows are divided by
``sigma_c,p`` (eq. (2.28)) and projective rows by ``sigma_lambda``
(eq. (2.44)), so ``||A x - b||^2`` is twice the energy (2.44).
"""

from __future__ import annotations

import enum
import functools
import logging
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from workers.geometry import projection_matrix

log = logging.getLogger(__name__)

__all__ = [
    "UnknownLayout",
    "EquationBlock",
    "SolverMethod",
    "DepthSolution",
    "surface_equations",
    "projective_equations",
    "data_equations",
    "known_depths",
    "centre_prior",
    "assemble",
    "initial_vector",
    "solve",
    "normal_residual",
    "residual_map",
    "NormalBlock",
    "NormalSystem",
    "CentreRowCounts",
    "normal_block",
    "normal_system",
    "solve_normal",
    "normal_residual_map",
    "unpack",
]

#: Finite-difference stencils of the surface model, index = order (3.5.3):
#: order 0 eq. (2.31), order 1 eq. (2.37), order 2 eq. (2.41) (Pascal's triangle).
STENCILS = (
    np.array([1.0, -1.0]),
    np.array([1.0, -2.0, 1.0]),
    np.array([1.0, -3.0, 3.0, -1.0]),
)

#: Side in pixels of the square tiles in whose order a camera's unknowns are numbered
#: (tiles row by row, each tile row-major; 1 is plain row-major order). The order does not
#: change the system, only how its products and sweeps walk memory. A main-main
#: correspondence couples a pixel to a 4 x 4 neighbourhood in the other camera; with tiles,
#: the rows of one tile reach into a few tiles of that camera. Measured on the thesis-scale
#: system of iteration 1: a product with P (one thread) 44 ms instead of 68 ms, 0.75 ns an
#: entry in every camera where row-major order cost 0.79 to 1.43 ns depending on the camera;
#: SSOR-CG needed the same 104 iterations (16 x 16 tiles: the same; 32 x 32: 112).
UNKNOWN_TILE = 8


# --------------------------------------------------------------------------------------
# layout of the unknowns
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class UnknownLayout:
    """Map (main camera, pixel) -> column of the system, eq. (3.16).

    Columns ``pixel_offsets[k] : pixel_offsets[k + 1]`` are the visible pixels
    of main camera ``k`` in tile order (``tile`` x ``tile`` squares row by row,
    each row-major; ``tile=1``: row-major order); when ``estimate_centres`` the last
    ``3 * len(camera_ids)`` columns are the centres (camera ``k``, coordinate
    ``c`` at ``centre_offset + 3 k + c``). Without ``estimate_centres`` the
    centres are constants (``centres``) and have no column.

    Build it with :meth:`from_visibility`.
    """

    camera_ids: tuple
    shapes: tuple  # ((H, W), ...)
    pixel_offsets: np.ndarray = field(repr=False)  # (n_main + 1,) int64
    index_maps: tuple = field(repr=False)  # per camera (H * W,) column or -1
    centres: np.ndarray = field(repr=False)  # (n_main, 3) current centres
    estimate_centres: bool = True
    tile: int = UNKNOWN_TILE

    @classmethod
    def from_visibility(cls, camera_ids, visibilities, centres, *, estimate_centres=True, tile=UNKNOWN_TILE):
        """Layout from the visibility maps of the main cameras.

        Parameters
        ----------
        camera_ids : sequence of hashable
            Main camera ids, in system order.
        visibilities : sequence of (H, W) int arrays
            Visibility ``v`` per main camera; pixels with ``v >= 1`` are unknowns.
        centres : (n_main, 3) array_like
            Current centres ``C`` of the main cameras.
        estimate_centres : bool, optional
            Centres are unknowns (3.5.5); otherwise constants.
        tile : int, optional
            Side of the tiles that order each camera's unknowns (:data:`UNKNOWN_TILE`).
        """
        if not (isinstance(tile, (int, np.integer)) and tile >= 1):
            raise ValueError(f"tile must be an integer >= 1, got {tile!r}")
        camera_ids = tuple(camera_ids)
        if len(set(camera_ids)) != len(camera_ids):
            raise ValueError(f"camera_ids must be distinct, got {camera_ids!r}")
        if len(visibilities) != len(camera_ids):
            raise ValueError(
                f"visibilities must have one map per camera: {len(visibilities)} != {len(camera_ids)}"
            )
        centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        if centres.shape[0] != len(camera_ids):
            raise ValueError(f"centres must have shape ({len(camera_ids)}, 3), got {centres.shape}")
        counts, shapes = [], []
        for k, vis in enumerate(visibilities):
            vis = np.asarray(vis)
            if vis.ndim != 2:
                raise ValueError(f"visibilities[{k}] must be 2-D (H, W), got shape {vis.shape}")
            shapes.append(tuple(int(s) for s in vis.shape))
            counts.append(int(np.count_nonzero(vis >= 1)))
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        n_total = int(offsets[-1]) + (3 * len(camera_ids) if estimate_centres else 0)
        dtype = np.int32 if n_total < 2**31 - 1 else np.int64
        maps = []
        for k, vis in enumerate(visibilities):
            m = np.full(vis.size, -1, dtype=dtype)
            m[_tile_order(np.asarray(vis) >= 1, int(tile))] = np.arange(offsets[k], offsets[k + 1], dtype=dtype)
            maps.append(m)
        return cls(camera_ids, tuple(shapes), offsets, tuple(maps), centres.copy(), bool(estimate_centres), int(tile))

    @property
    def n_cameras(self) -> int:
        return len(self.camera_ids)

    @property
    def n_pixels(self) -> int:
        """Number of depth unknowns (visible pixels of all main cameras)."""
        return int(self.pixel_offsets[-1])

    @property
    def centre_offset(self) -> int:
        return self.n_pixels

    @property
    def n_unknowns(self) -> int:
        return self.n_pixels + (3 * self.n_cameras if self.estimate_centres else 0)

    def camera_index(self, camera_id) -> int:
        try:
            return self.camera_ids.index(camera_id)
        except ValueError:
            raise ValueError(f"camera {camera_id!r} is not a main camera of the layout") from None

    def tile_rows(self):
        """First column of every camera's tile rows (``tile`` pixel rows each), increasing (int64).

        A tile row's unknowns are consecutive columns and couple within the
        camera only to the tile rows next to it: the stripes of the sweeps'
        wavefront (:class:`workers.triangular.BlockTriangles`).
        """
        starts = []
        for k, (H, W) in enumerate(self.shapes):
            pixels = np.flatnonzero(self.index_maps[k] >= 0)
            per_row = np.bincount(pixels // W // self.tile, minlength=-(-H // self.tile))
            starts.append(self.pixel_offsets[k] + np.concatenate([[0], np.cumsum(per_row)[:-1]]))
        starts = np.concatenate(starts) if starts else np.zeros(0, np.int64)
        return np.unique(starts[starts < self.n_pixels]).astype(np.int64)

    def pixel_column(self, camera_id, pixel):
        """Columns of row-major ``pixel`` indices of a main camera (-1 where invisible)."""
        return self.index_maps[self.camera_index(camera_id)][np.asarray(pixel)]

    def to_maps(self, values):
        """Per-camera (H, W) float32 maps of per-unknown ``values`` (0 where invisible)."""
        maps = []
        for k, shape in enumerate(self.shapes):
            m = self.index_maps[k]
            out = np.zeros(m.size, np.float32)
            vis = m >= 0
            out[vis] = values[m[vis]]
            maps.append(out.reshape(shape))
        return maps

    def centre_column(self, camera_id, coordinate: int) -> int:
        """Column of centre coordinate 0, 1, 2 of a main camera."""
        if not self.estimate_centres:
            raise ValueError("centre_column: centres are constants (estimate_centres=False)")
        return self.centre_offset + 3 * self.camera_index(camera_id) + int(coordinate)


def _tile_order(mask, tile):
    """Row-major indices of the True pixels of ``mask`` (H, W), tile by tile (see :data:`UNKNOWN_TILE`)."""
    H, W = mask.shape
    if tile == 1 or (H <= tile and W <= tile):
        return np.flatnonzero(mask)
    order = _tile_permutation(H, W, tile)
    return order[mask.reshape(-1)[order]]


@functools.lru_cache(maxsize=8)
def _tile_permutation(H, W, tile):
    """All row-major pixel indices of an (H, W) image in tile order (read-only; one per image size)."""
    hp, wp = -(-H // tile) * tile, -(-W // tile) * tile
    index = np.full((hp, wp), -1, np.int64)
    index[:H, :W] = np.arange(H * W).reshape(H, W)
    order = index.reshape(hp // tile, tile, wp // tile, tile).transpose(0, 2, 1, 3).ravel()
    order = order[order >= 0]
    order.flags.writeable = False
    return order


# --------------------------------------------------------------------------------------
# equation blocks
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EquationBlock:
    """Rows of the system in camera-local indices, before :func:`assemble`.

    Every row has the same number ``k`` of entries (padding entries have value
    0), so the block is stored as dense ``(n_rows, k)`` arrays.

    Attributes
    ----------
    cols : (n_rows, k) int32
        Row-major pixel index in camera ``cameras[cams]`` (``>= 0``), or a
        centre coordinate ``c`` of that camera coded as ``-1 - c``.
    cams : (n_rows, k) int8
        Index into ``cameras`` of each entry.
    vals : (n_rows, k) float64
        Coefficients (already weighted).
    rhs : (n_rows,) float64
        Right side (already weighted).
    cameras : tuple
        Camera ids the entries refer to.
    kind : str
        ``"surface"``, ``"projective"`` or ``"prior"``.
    """

    cols: np.ndarray = field(repr=False)
    cams: np.ndarray = field(repr=False)
    vals: np.ndarray = field(repr=False)
    rhs: np.ndarray = field(repr=False)
    cameras: tuple = ()
    kind: str = ""

    @property
    def n_rows(self) -> int:
        return int(self.rhs.shape[0])

    @property
    def width(self) -> int:
        return int(self.vals.shape[1]) if self.vals.ndim == 2 else 0

    def centre_row_counts(self) -> dict:
        """Number of rows with a centre entry, per camera id."""
        out = {}
        if self.n_rows == 0:
            return out
        centre = self.cols < 0
        if not centre.any():  # (rows with constant centres, e.g. projective_equations(constant_centres=True))
            return out
        for k, cam in enumerate(self.cameras):
            n = int(np.count_nonzero(np.any(centre & (self.cams == k), axis=1)))
            if n:
                out[cam] = out.get(cam, 0) + n
        return out


def _empty_block(width, cameras, kind):
    return EquationBlock(
        np.zeros((0, width), np.int32),
        np.zeros((0, width), np.int8),
        np.zeros((0, width), np.float64),
        np.zeros(0, np.float64),
        tuple(cameras),
        kind,
    )


# --------------------------------------------------------------------------------------
# surface model, 2.2.2 and 3.5.3
# --------------------------------------------------------------------------------------


def _fits(mask, order, axis):
    """Pixels ``p`` whose forward stencil ``p .. p + order + 1`` along ``axis`` is in ``mask``.

    A one-sided morphological erosion by shifted ANDs (3.5.3).
    """
    out = mask.copy()
    n = mask.shape[axis]
    for s in range(1, order + 2):
        if s >= n:
            out[...] = False
            break
        if axis == 1:
            out[:, : n - s] &= mask[:, s:]
            out[:, n - s :] = False
        else:
            out[: n - s, :] &= mask[s:, :]
            out[n - s :, :] = False
    return out


def surface_equations(
    visibility,
    contrast,
    *,
    camera=0,
    surface_order=2,
    smoothing_sigma=2.0,
    min_contrast=0.05,
):
    """Surface-model rows of one main camera with order fallback, 3.5.3.

    For each direction (x, then y) and each visible pixel ``p`` the row
    ``w_p * sum_k s_k lambda(p + k e)`` uses the forward stencil ``s`` of
    order ``O`` starting at ``p`` (``[1, -1]`` eq. (2.31), ``[1, -2, 1]``
    eq. (2.37), ``[1, -3, 3, -1]`` eq. (2.41), Pascal's triangle), where
    ``O`` is the highest order ``<= surface_order`` whose whole support
    ``p .. p + O + 1`` is visible: order ``O`` is applied to every unresolved
    pixel with the support, those pixels are marked resolved, and the rest
    falls back to ``O - 1``, down to order 0, the difference of two
    neighbours (3.5.3; the support test is an erosion of the visibility mask,
    done with shifted masks). A pixel whose forward neighbour is not visible
    anchors no row in that direction; it is still tied by the row anchored at
    its backward neighbour. Discontinuity pixels have ``v = 0`` and so cut
    every stencil that crosses them.

    Every row is weighted by ``1 / sigma_c,p`` with
    ``sigma_c,p = smoothing_sigma * max(contrast_p, min_contrast)``
    (eq. (2.28), ``p`` = the anchor pixel); the right side is 0.

    Parameters
    ----------
    visibility : (H, W) int array
        Visibility ``v`` (0 hidden, 1 interpolated, 2 data); unknowns are ``v >= 1``.
    contrast : (H, W) float array
        Normalised local contrast in [0, 1].
    camera : hashable, optional
        Camera id written into the block.
    surface_order : {0, 1, 2}, optional
        Highest order ``O`` of the model.
    smoothing_sigma : float, optional
        ``sigma`` of the surface model (4.2: 2).
    min_contrast : float, optional
        Floor of the contrast in ``sigma_c,p`` (keeps weights finite).

    Returns
    -------
    block : EquationBlock
        ``kind="surface"``, width ``surface_order + 2`` (rows of lower order
        are padded with zeros).
    order_map : (H, W) int8
        Order used per visible pixel (like thesis Figure 3.6): the lowest
        order among the rows it anchors in x and y; 0 for a visible pixel
        that anchors no row (the last pixel of its runs, or an isolated
        pixel, which gets no surface row at all); -1 where invisible.
    """
    visibility = np.asarray(visibility)
    contrast = np.asarray(contrast, dtype=np.float64)
    if visibility.ndim != 2:
        raise ValueError(f"visibility must be 2-D (H, W), got shape {visibility.shape}")
    if contrast.shape != visibility.shape:
        raise ValueError(f"contrast must have the shape of visibility {visibility.shape}, got {contrast.shape}")
    if surface_order not in (0, 1, 2):
        raise ValueError(f"surface_order must be 0, 1 or 2, got {surface_order!r}")
    if not smoothing_sigma > 0:
        raise ValueError(f"smoothing_sigma must be > 0, got {smoothing_sigma!r}")
    if not 0 < min_contrast <= 1:
        raise ValueError(f"min_contrast must be in (0, 1], got {min_contrast!r}")
    H, W = visibility.shape
    visible = visibility >= 1
    weight = 1.0 / (smoothing_sigma * np.maximum(np.nan_to_num(contrast, nan=0.0), min_contrast))
    width = surface_order + 2
    order_map = np.full((H, W), 127, dtype=np.int8)  # 127 = anchors nothing yet
    cols_parts, vals_parts = [], []
    for axis, step in ((1, 1), (0, W)):
        unresolved = visible.copy()
        for order in range(surface_order, -1, -1):
            sel = _fits(visible, order, axis) & unresolved
            unresolved &= ~sel
            anchors = np.flatnonzero(sel).astype(np.int32)
            if anchors.size == 0:
                continue
            flat = order_map.reshape(-1)
            flat[anchors] = np.minimum(flat[anchors], order)
            n = anchors.size
            cols = np.empty((n, width), dtype=np.int32)
            vals = np.zeros((n, width), dtype=np.float64)
            w = weight.reshape(-1)[anchors]
            for k in range(width):
                if k <= order + 1:
                    cols[:, k] = anchors + k * step
                    vals[:, k] = w * STENCILS[order][k]
                else:
                    cols[:, k] = anchors  # padding entry, value 0
            cols_parts.append(cols)
            vals_parts.append(vals)
    order_map[order_map == 127] = 0
    order_map[~visible] = -1
    if not cols_parts:
        return _empty_block(width, (camera,), "surface"), order_map
    cols = np.concatenate(cols_parts)
    vals = np.concatenate(vals_parts)
    block = EquationBlock(
        cols, np.zeros(cols.shape, np.int8), vals, np.zeros(cols.shape[0]), (camera,), "surface"
    )
    return block, order_map


# --------------------------------------------------------------------------------------
# projective constraints, 2.2.1 and 3.5.2
# --------------------------------------------------------------------------------------


def _pixel_centres(pixel, width):
    """Homogeneous pixel-centre coordinates (u, v) of row-major indices (3.3.1)."""
    return (pixel % width).astype(np.float64), (pixel // width).astype(np.float64)


def _depth_along(X, C, r):
    """``(X - C) . r`` per row of (M, 3) ``X``: z-depths for ``r = R(3)``.

    Element-wise rather than a BLAS matrix-vector product: a multithreaded
    BLAS spends 10 to 25 times the CPU on such tall, 3-wide products
    (measured with OpenBLAS on 2 busy cores).
    """
    C = np.asarray(C, dtype=np.float64).reshape(3)
    r = np.asarray(r, dtype=np.float64).reshape(3)
    return (X[:, 0] - C[0]) * r[0] + (X[:, 1] - C[1]) * r[1] + (X[:, 2] - C[2]) * r[2]


def _check_points(X, sigma_lambda):
    """``X`` as (M, 3) float64 and ``M``; ``sigma_lambda`` checked positive."""
    if not sigma_lambda > 0:
        raise ValueError(f"sigma_lambda must be > 0, got {sigma_lambda!r}")
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"X must have shape (M, 3), got {X.shape}")
    return X, X.shape[0]


def _bilinear(xy, p_round, visibility, width, height):
    """Bilinear weights of the 4 pixels around sub-pixel points (x right, y down).

    Where one of the 4 pixels is outside the image or not an unknown
    (``v = 0``), the rounded pixel takes weight 1 (nearest neighbour).
    Returns ``index (n, 4)`` row-major pixels and ``weight (n, 4)``.
    """
    try:
        from workers.normal_kernels import bilinear  # compiled: the same numbers in one pass
    except ImportError:
        pass
    else:
        return bilinear(xy, p_round, visibility, width, height)
    x, y = xy[:, 0], xy[:, 1]
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    index = np.stack([y0 * width + x0, y0 * width + x0 + 1, (y0 + 1) * width + x0, (y0 + 1) * width + x0 + 1], axis=1)
    weight = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    ok = (x0 >= 0) & (x0 + 1 < width) & (y0 >= 0) & (y0 + 1 < height)
    flat = np.asarray(visibility).reshape(-1)
    ok[ok] &= np.all(flat[index[ok]] >= 1, axis=1)
    index[~ok] = p_round[~ok, None]
    weight[~ok] = (1.0, 0.0, 0.0, 0.0)
    return index, weight


def _ray_coefficients(cam_from, cam_to):
    """Vector ``m`` with ``R_to(3) R_from^T K_from^-1 (u, v, 1)^T = m . (u, v, 1)``."""
    R_to = np.asarray(cam_to.R, dtype=np.float64)
    R_from = np.asarray(cam_from.R, dtype=np.float64)
    K_from = np.asarray(cam_from.K, dtype=np.float64)
    return R_to[2] @ R_from.T @ np.linalg.inv(K_from)


def _check_index(name, index, n, size):
    index = np.asarray(index).reshape(-1)
    if index.shape[0] != n:
        raise ValueError(f"{name} must have one entry per correspondence: {index.shape[0]} != {n}")
    if not np.issubdtype(index.dtype, np.integer):
        raise ValueError(f"{name} must be integer pixel indices, got dtype {index.dtype}")
    if index.size and index.max() >= size:
        raise ValueError(f"{name} has index {int(index.max())} >= image size {size}")
    return index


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
    constant_centres=False,
    depth_j=None,
):
    """Projective rows of the correspondences of one pair, eqs. (2.49), (3.14).

    A correspondence ``X`` seen at pixel ``p`` of main camera ``i`` and pixel
    ``q`` of camera ``j`` gives (``x_ip`` = centre of pixel ``p``,
    homogeneous, 3.3.1; ``R(3)`` = third row of ``R``)::

        R_j(3) C_i + R_j(3) R_i^T K_i^-1 x_ip lambda_ip - lambda_jq = R_j(3) C_j   (2.49)

    with unknowns ``lambda_ip``, ``lambda_jq`` and ``C_i``. When ``j`` is a
    supporting camera (``j_is_main=False``), ``lambda_jq`` is the known z-depth
    of ``X`` in ``j`` and moves to the right side (3.14); ``C_j`` is fixed.

    For a main-main pair the rows are made in both directions: ``i -> j``
    (above, ``C_i`` unknown, ``C_j`` at its current value) and ``j -> i``
    (roles swapped, ``C_j`` unknown). Why both: (2.49) treats the two
    cameras asymmetrically (the residual is a depth in ``j`` and only
    ``C_i`` is estimated), so one direction would make the result depend on
    the arbitrary order of the pair, would weight the depths of the two
    cameras differently, and would never estimate the centre of a camera
    that is only ever the second of its pairs. With both directions each
    main centre is estimated from all its correspondences, each linearised
    about the other camera's current centre (the other centre is updated in
    its own rows and, across iterations, in the next system; 3.5.5). Most
    important, (2.49) alone does not use where ``q`` is, only the depth in
    ``j`` of the ray point of ``p``: one direction is the line
    ``lambda_jq = a lambda_ip + c`` in the (``lambda_ip``, ``lambda_jq``)
    plane and gives no depth by itself; the reverse direction is a second
    line, and the two cross at the triangulated depths (unless ``a a' = 1``,
    e.g. cameras with the same rotation, where main-main rows carry no depth
    at all and only supporting cameras and the surface model fix it).

    Note on the centres: ``C_i`` enters only as ``R_j(3) C_i``, a constant
    depth offset of the pair that the depths can absorb, so the centres are
    weakly determined (by the surface model and by several partners of
    different viewing directions); :func:`centre_prior` keeps them regular.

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
        and the depths ``lambda_ip``, ``lambda_jq`` at it are the bilinear
        interpolation of the 4 surrounding pixels' depths (nearest pixel
        where one of them is not an unknown). Our refinement of (2.49): with
        the rounded pixel both the ray and the depth are off by up to half a
        pixel, and the pair of rows (2.49) in both directions determines the
        depth along the rays only to ``1 / sin^2`` of the triangulation angle
        (z-depth agreement, not point agreement), so the rounding error is
        amplified about 30 times at 10 degrees; with interpolation the rows
        are exact for exact data on any locally planar surface.
    constant_centres : bool, optional
        The centres are constants of the system (``centre_update =
        "resection"``, 3.5.5): ``R_to(3) C_from`` moves to the right side at
        once and the rows have no centre entries (what :func:`assemble` and
        :func:`normal_block` would do with them, without the three columns).
    depth_j : (M,) array, optional
        With ``j_is_main=False``: the known ``lambda_jq`` of (3.14) per
        correspondence instead of the z-depth of ``X`` in ``j``; NaN drops the
        correspondence. For a main camera of another solve group (5.2,
        :func:`known_depths`: its current depths).

    Returns
    -------
    block : EquationBlock
        ``kind="projective"``, ``cameras=(cam_i.id, cam_j.id)``; per row the
        entries of ``lambda_ip`` (1, or 4 with ``subpixel_i``), of
        ``lambda_jq`` for a main-main pair (1 or 4) and of ``C_i`` (3, not
        with ``constant_centres``). Main-main: first the ``i -> j`` rows,
        then the ``j -> i`` rows, both over the same kept correspondences.
    """
    X, M = _check_points(X, sigma_lambda)
    Wi, Hi = int(cam_i.width), int(cam_i.height)
    Wj, Hj = int(cam_j.width), int(cam_j.height)
    pi = _check_index("pixel_index_i", pixel_index_i, M, Wi * Hi)
    pj = _check_index("pixel_index_j", pixel_index_j, M, Wj * Hj)
    visibility_i = np.asarray(visibility_i)
    if visibility_i.shape != (Hi, Wi):
        raise ValueError(f"visibility_i must have shape {(Hi, Wi)} of camera {cam_i.id!r}, got {visibility_i.shape}")
    keep = (pi >= 0) & (pj >= 0)
    keep[keep] &= visibility_i.reshape(-1)[pi[keep]] == 2
    if j_is_main:
        if visibility_j is None:
            raise ValueError("visibility_j is required when j_is_main")
        visibility_j = np.asarray(visibility_j)
        if visibility_j.shape != (Hj, Wj):
            raise ValueError(
                f"visibility_j must have shape {(Hj, Wj)} of camera {cam_j.id!r}, got {visibility_j.shape}"
            )
        keep[keep] &= visibility_j.reshape(-1)[pj[keep]] == 2
    elif depth_j is not None:
        depth_j = np.asarray(depth_j, dtype=np.float64).reshape(-1)
        if depth_j.shape[0] != M:
            raise ValueError(f"depth_j must have one entry per correspondence: {depth_j.shape[0]} != {M}")
        keep &= np.isfinite(depth_j)
    sub = {}
    for name, arr in (("subpixel_i", subpixel_i), ("subpixel_j", subpixel_j)):
        if arr is not None:
            arr = np.asarray(arr, dtype=np.float64)
            if arr.shape != (M, 2):
                raise ValueError(f"{name} must have shape ({M}, 2), got {arr.shape}")
            sub[name] = arr[keep]
    pi = pi[keep].astype(np.int32)
    pj = pj[keep].astype(np.int32)
    n = pi.size
    inv = 1.0 / sigma_lambda
    cameras = (cam_i.id, cam_j.id)
    Ci = np.asarray(cam_i.C, dtype=np.float64).reshape(3)
    Cj = np.asarray(cam_j.C, dtype=np.float64).reshape(3)
    Ri3 = np.asarray(cam_i.R, dtype=np.float64)[2]
    Rj3 = np.asarray(cam_j.R, dtype=np.float64)[2]

    def weights(p_from, cam_from, xy_from, vis_from):
        if xy_from is None:
            return p_from[:, None], np.ones((n, 1))
        return _bilinear(xy_from, p_from, vis_from, int(cam_from.width), int(cam_from.height))

    def rows(out, start, p_from, cam_from, cam_to, R_to3, C_from, C_to, slot_from, slot_to, from_w, to_w, xy_from):
        """One direction's rows into ``out`` (cols, cams, vals, rhs) at row ``start``."""
        cols, cams, vals, rhs = (a[start : start + n] for a in out)
        W_from = int(cam_from.width)
        u, v = _pixel_centres(p_from, W_from) if xy_from is None else (xy_from[:, 0], xy_from[:, 1])
        idx_from, w_from = from_w
        m = _ray_coefficients(cam_from, cam_to)
        a = m[0] * u + m[1] * v + m[2]
        kf = idx_from.shape[1]
        cols[:, :kf], cams[:, :kf], vals[:, :kf] = idx_from, slot_from, (a * inv)[:, None] * w_from
        c0 = kf
        if to_w is not None:
            idx_to, w_to = to_w
            kt = idx_to.shape[1]
            cols[:, kf:kf + kt], cams[:, kf:kf + kt], vals[:, kf:kf + kt] = idx_to, slot_to, -inv * w_to
            c0 += kt
        constant = float(R_to3 @ C_to) * inv
        if constant_centres:  # R_to(3) C_from moved to the right side, as assemble does with constant centres
            constant -= float(((R_to3 * inv) * C_from).sum())
        else:
            for c in range(3):
                cols[:, c0 + c], cams[:, c0 + c], vals[:, c0 + c] = -1 - c, slot_from, R_to3[c] * inv
        rhs[:] = constant

    def allocate(n_rows, k):
        k += 0 if constant_centres else 3
        return (np.empty((n_rows, k), np.int32), np.empty((n_rows, k), np.int8), np.empty((n_rows, k), np.float64),
                np.empty(n_rows, np.float64))

    if j_is_main:  # both directions into one block
        si, sj = sub.get("subpixel_i"), sub.get("subpixel_j")
        wi, wj = weights(pi, cam_i, si, visibility_i), weights(pj, cam_j, sj, visibility_j)
        out = allocate(2 * n, wi[0].shape[1] + wj[0].shape[1])
        rows(out, 0, pi, cam_i, cam_j, Rj3, Ci, Cj, 0, 1, wi, wj, si)
        rows(out, n, pj, cam_j, cam_i, Ri3, Cj, Ci, 1, 0, wj, wi, sj)
        cols, cams, vals, rhs = out
    else:
        si = sub.get("subpixel_i")
        wi = weights(pi, cam_i, si, visibility_i)
        cols, cams, vals, rhs = out = allocate(n, wi[0].shape[1])
        rows(out, 0, pi, cam_i, cam_j, Rj3, Ci, Cj, 0, None, wi, None, si)
        # known z-depth in j (of X, or given), moved right (3.14)
        lam_j = _depth_along(X[keep], Cj, Rj3) if depth_j is None else depth_j[keep]
        rhs += lam_j * inv
    return EquationBlock(cols, cams, vals, rhs, cameras, "projective")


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
    pixel = _check_index("pixel_index", pixel_index, subpixel.shape[0], H * W)
    if subpixel.ndim != 2 or subpixel.shape[1] != 2:
        raise ValueError(f"subpixel must have shape (M, 2), got {subpixel.shape}")
    out = np.full(pixel.shape[0], np.nan)
    ok = pixel >= 0
    ok[ok] = visibility.reshape(-1)[pixel[ok]] == 2
    index, weight = _bilinear(subpixel[ok], pixel[ok], visibility, W, H)
    out[ok] = (np.asarray(depth, dtype=np.float64).reshape(-1)[index] * weight).sum(axis=1)
    return out


def data_equations(cam, X, pixel_index, visibility, *, subpixel=None, sigma_lambda=1.0):
    """Data rows ``(lambda_bar_ip - lambda_ip) / sigma_lambda`` of eq. (2.50).

    ``lambda_bar`` is the depth of the correspondence itself, the z-depth of
    ``X`` in the camera (the least-squares solution of its projective
    constraints, eq. (2.18), for the current centres). One row per
    correspondence whose pixel has ``v = 2``; with ``subpixel`` the depth at
    the correspondence's projection is the bilinear interpolation of the 4
    surrounding pixels (as in :func:`projective_equations`).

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
    X, M = _check_points(X, sigma_lambda)
    W, H = int(cam.width), int(cam.height)
    p = _check_index("pixel_index", pixel_index, M, W * H)
    visibility = np.asarray(visibility)
    if visibility.shape != (H, W):
        raise ValueError(f"visibility must have shape {(H, W)} of camera {cam.id!r}, got {visibility.shape}")
    keep = p >= 0
    keep[keep] &= visibility.reshape(-1)[p[keep]] == 2
    depth = _depth_along(X[keep], cam.C, np.asarray(cam.R, dtype=np.float64)[2])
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
        idx, w = _bilinear(sub[keep_idx], p, visibility, W, H)
    inv = 1.0 / sigma_lambda
    return EquationBlock(
        idx.astype(np.int32), np.zeros(idx.shape, np.int8), w * inv, depth * inv, (cam.id,), "data"
    )


def transfer_equations(camera, transferred, *, sigma_lambda=1.0):
    """Rows ``(lambda_bar_jq - lambda_jq) / sigma_lambda`` of depths transferred from another camera (5.3).

    The data row of eq. (2.50) for a pixel ``q`` whose depth ``lambda_bar``
    is not a correspondence's but another main camera's surface seen from
    this camera (:mod:`workers.transfer`): one row per pixel, at the pixel
    itself. The transferred depth is that surface's at the start of the
    iteration, a known value, as the depths of a main camera of another
    solve group are in (3.14).

    Parameters
    ----------
    camera : str
        The camera's id.
    transferred : (H, W) array_like of float
        Transferred z-depths, 0 (or not finite) where none.
    sigma_lambda : float, optional
        > 0: the rows' standard deviation.

    Returns
    -------
    block : EquationBlock
        ``kind="data"``, width 1.
    """
    transferred = np.asarray(transferred, dtype=np.float64)
    if transferred.ndim != 2:
        raise ValueError(f"transferred must be an (H, W) depth map, got shape {transferred.shape}")
    if not (np.isfinite(sigma_lambda) and sigma_lambda > 0):
        raise ValueError(f"sigma_lambda must be > 0, got {sigma_lambda!r}")
    flat = transferred.reshape(-1)
    if flat.size >= 2**31:
        raise ValueError(f"transferred: {flat.size} pixels, more than int32 indices hold")
    p = np.flatnonzero(np.isfinite(flat) & (flat > 0))
    inv = 1.0 / sigma_lambda
    return EquationBlock(p.astype(np.int32)[:, None], np.zeros((p.size, 1), np.int8), np.full((p.size, 1), inv),
                         flat[p] * inv, (camera,), "data")


# --------------------------------------------------------------------------------------
# gauge: weak centre prior
# --------------------------------------------------------------------------------------


def centre_prior(layout, blocks, *, centre_prior_weight=1e-3, sigma_lambda=1.0):
    """Weak prior rows keeping each main centre near its input (the gauge).

    Supporting cameras are always fixed. Each main camera ``i`` gets three
    rows ``w_i (C_i,c - C^0_i,c) = 0`` with
    ``w_i = centre_prior_weight * sqrt(n_i) / sigma_lambda``, where ``n_i`` is
    the number of projective rows in ``blocks`` with ``C_i`` as unknown. A
    projective row's centre coefficients ``R_j(3) / sigma_lambda`` have unit
    norm over ``sigma_lambda``, so the ``n_i`` rows carry information
    ``~ n_i / sigma_lambda^2`` about ``C_i`` and the prior carries
    ``centre_prior_weight^2`` of that, whatever the number of
    correspondences (scale-free). It pins the components of ``C_i`` that
    the data do not see (e.g. across the optical axis of a single partner:
    (2.49) only constrains ``R_j(3) C_i``) and makes the system regular.

    Parameters
    ----------
    layout : UnknownLayout
    blocks : iterable of EquationBlock
        Projective blocks (others are ignored).
    centre_prior_weight : float, optional
        Relative weight; 0 gives no rows.
    sigma_lambda : float, optional

    Returns
    -------
    block : EquationBlock
        ``kind="prior"``, width 1; empty when ``layout.estimate_centres`` is
        False or the weight is 0.
    """
    if not centre_prior_weight >= 0:
        raise ValueError(f"centre_prior_weight must be >= 0, got {centre_prior_weight!r}")
    if not sigma_lambda > 0:
        raise ValueError(f"sigma_lambda must be > 0, got {sigma_lambda!r}")
    ids = layout.camera_ids
    if not layout.estimate_centres or centre_prior_weight == 0:
        return _empty_block(1, ids, "prior")
    counts = dict.fromkeys(ids, 0)
    for blk in blocks:
        if blk.kind != "projective":
            continue
        for cam, n in blk.centre_row_counts().items():
            if cam in counts:
                counts[cam] += n
    n_cam = len(ids)
    w = np.array([centre_prior_weight * np.sqrt(max(counts[c], 1)) / sigma_lambda for c in ids])
    w3 = np.repeat(w, 3)
    cols = np.tile(np.array([-1, -2, -3], np.int32), n_cam)[:, None]
    cams = np.repeat(np.arange(n_cam, dtype=np.int8), 3)[:, None]
    return EquationBlock(cols, cams, w3[:, None].copy(), w3 * layout.centres.reshape(-1), ids, "prior")


# --------------------------------------------------------------------------------------
# assembly
# --------------------------------------------------------------------------------------


def _row_buffers(n_rows, nnz, n_cols):
    """Empty CSR arrays for ``n_rows`` rows, ``nnz`` entries and ``n_cols`` columns (int32
    indices when they fit), and the right side: ``indices, data, indptr, b``; ``indptr[0] = 0``."""
    idx_dtype = np.int32 if max(n_cols, nnz) < 2**31 - 1 else np.int64
    indptr = np.empty(n_rows + 1, np.int64)
    indptr[0] = 0
    return np.empty(nnz, idx_dtype), np.empty(nnz, np.float64), indptr, np.empty(n_rows, np.float64)


def assemble(blocks, layout):
    """Offset the blocks into one sparse system ``A x = b``, eq. (3.15).

    Pixel entries map through ``layout`` (an entry on a pixel that is not an
    unknown is an error). Centre entries of main cameras map to the centre
    columns, or, with ``layout.estimate_centres=False``, are moved to the
    right side at the current centres. Vectorised: one pass per block and
    camera, no loop over rows.

    Parameters
    ----------
    blocks : sequence of EquationBlock
    layout : UnknownLayout

    Returns
    -------
    A : (n_rows, n_unknowns) scipy.sparse.csr_matrix
        May contain explicit zeros (padding of lower-order surface rows).
    b : (n_rows,) ndarray
    """
    blocks = [blk for blk in blocks if blk.n_rows]
    n_rows = sum(blk.n_rows for blk in blocks)
    nnz = sum(blk.vals.size for blk in blocks)
    indices, data, indptr, b = _row_buffers(n_rows, nnz, layout.n_unknowns)
    r0 = e0 = 0
    for blk in blocks:
        n, k = blk.vals.shape
        cols = blk.cols.reshape(-1)
        cams = blk.cams.reshape(-1)
        vals = blk.vals.reshape(-1).copy()
        rhs = blk.rhs.copy()
        glob = np.empty(cols.size, np.int64)
        done = np.zeros(cols.size, bool)
        is_centre = cols < 0
        for slot, cam in enumerate(blk.cameras):
            on = cams == slot
            if not on.any():
                continue
            if cam not in layout.camera_ids:
                raise ValueError(f"assemble: block {blk.kind!r} has entries on camera {cam!r}, not a main camera")
            ci = layout.camera_index(cam)
            pix = on & ~is_centre
            g = layout.index_maps[ci][cols[pix]]
            if g.size and g.min() < 0:
                raise ValueError(
                    f"assemble: block {blk.kind!r} refers to invisible pixels of camera {cam!r}"
                )
            glob[pix] = g
            cen = on & is_centre
            if cen.any():
                coord = -1 - cols[cen]
                if layout.estimate_centres:
                    glob[cen] = layout.centre_offset + 3 * ci + coord
                else:
                    # constant centre: move to the right side, keep a zero entry
                    contrib = vals[cen] * layout.centres[ci, coord]
                    rows_of = np.flatnonzero(cen) // k
                    rhs -= np.bincount(rows_of, weights=contrib, minlength=n)
                    vals[cen] = 0.0  # dropped by eliminate_zeros below
                    glob[cen] = 0
            done |= on
        if not done.all():
            raise ValueError(f"assemble: block {blk.kind!r} has entries with a camera slot out of range")
        indices[e0 : e0 + cols.size] = glob
        data[e0 : e0 + cols.size] = vals
        indptr[r0 + 1 : r0 + n + 1] = e0 + k * np.arange(1, n + 1)
        b[r0 : r0 + n] = rhs
        r0 += n
        e0 += cols.size
    if indices.dtype == np.int32:
        indptr = indptr.astype(np.int32)
    A = sp.csr_matrix((data, indices, indptr), shape=(n_rows, layout.n_unknowns))
    A.eliminate_zeros()  # padding of lower-order surface rows, constant centres
    return A, b


def initial_vector(layout, depths):
    """Warm start ``x0``: current depth maps at the pixel unknowns, current centres.

    Parameters
    ----------
    layout : UnknownLayout
    depths : sequence of (H, W) float arrays
        Previous (or initial interpolated, 3.4) depths per main camera.

    Returns
    -------
    x0 : (n_unknowns,) float64
    """
    if len(depths) != layout.n_cameras:
        raise ValueError(f"depths must have one map per main camera: {len(depths)} != {layout.n_cameras}")
    x0 = np.zeros(layout.n_unknowns)
    for k, d in enumerate(depths):
        d = np.asarray(d, dtype=np.float64)
        if d.shape != layout.shapes[k]:
            raise ValueError(f"depths[{k}] must have shape {layout.shapes[k]}, got {d.shape}")
        m = layout.index_maps[k]
        vis = m >= 0
        x0[m[vis]] = d.reshape(-1)[vis]
    if layout.estimate_centres:
        x0[layout.centre_offset :] = layout.centres.reshape(-1)
    return x0


# --------------------------------------------------------------------------------------
# solving, 3.5.4
# --------------------------------------------------------------------------------------


class SolverMethod(enum.Enum):
    """Solvers of :func:`solve` (``method=`` takes a member or its exact value)."""

    CG_AMG = "cg_amg"  # CG on A^T A, pyamg smoothed-aggregation preconditioner
    CG_JACOBI = "cg_jacobi"  # CG on A^T A, diagonal preconditioner
    CG_SGS = "cg_sgs"  # CG on A^T A, block symmetric Gauss-Seidel preconditioner (numba kernels), Eisenstat's trick
    LSMR = "lsmr"  # LSMR on A, column-scaled
    SPLU = "splu"  # SuperLU of A^T A (COLAMD ordering); slow, small systems only


def _available(method):
    try:
        if method is SolverMethod.CG_AMG:
            import pyamg  # noqa: F401
        if method is SolverMethod.CG_SGS:
            import numba  # noqa: F401
    except ImportError:
        return False
    return True


def default_method() -> "SolverMethod":
    """The fastest measured method: ``"cg_sgs"`` when numba is installed, else ``"cg_jacobi"``.

    With the centres constant in the depth solve (``centre_update="resection"``)
    warm-started CG-Jacobi needs 300 to 430 iterations to reach 1e-6 (the
    ``||A^T b||`` of the criterion no longer has the large centre part); CG with
    a symmetric Gauss-Seidel preconditioner (Eisenstat's trick, :func:`_pcg_sgs`)
    needs 120 iterations of about the cost of one product each, 2.5 to 5x less CPU,
    and its triangular solves run in parallel blocks (docs/fusion.md, "Speed at
    thesis scale"). CHOLMOD (measured, then
    dropped), SuperLU and the pyamg smoothed-aggregation setup are slower and use
    more memory (fill-in of the coupled four-camera graph).
    """
    return SolverMethod.CG_SGS if _available(SolverMethod.CG_SGS) else SolverMethod.CG_JACOBI


def _as_method(method):
    if method is None:
        return default_method()
    if isinstance(method, SolverMethod):
        return method
    try:
        return SolverMethod(method)
    except ValueError:
        names = ", ".join(repr(m.value) for m in SolverMethod)
        raise ValueError(f"method must be one of {names} or None, got {method!r}") from None


def normal_residual(A, x, b, *, Atb=None):
    """Residual of the normal equations (3.19): ``r = A^T (A x - b)`` and ``||r|| / ||A^T b||``."""
    r = A.T @ (A @ x - b)
    if Atb is None:
        Atb = A.T @ b
    nb = float(np.linalg.norm(Atb))
    rel = float(np.linalg.norm(r)) / nb if nb > 0 else float(np.linalg.norm(r))
    return r, rel


def _normal_matrix(A):
    """``A^T A`` as CSR (explicit zeros dropped) and its diagonal."""
    At = A.T.tocsr()
    N = (At @ A).tocsr()
    N.eliminate_zeros()
    return N


# --------------------------------------------------------------------------------------
# normal equations built per block of rows, summed in the reduction (3.18)-(3.19)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NormalBlock:
    """Normal-equation contribution ``A_B^T A_B``, ``A_B^T b_B`` of some rows, in a local space.

    The columns of the rows ``A_B`` are split into the depth unknowns of the
    cameras ``cameras`` (camera-local visible pixels in the order of
    :class:`UnknownLayout`, the cameras one after the other) and
    their centres (``3 * len(cameras)``, when estimated). The centre columns
    of such rows take few distinct values (the projective rows (2.49) of one
    pair and direction all have the centre coefficients ``R_j(3) /
    sigma_lambda``), so the pixel-centre block is kept factored as
    ``A_p^T A_c = U G``: ``U = A_p^T E`` sums the pixel parts of the rows of
    each distinct centre row (``E`` = row -> group indicator) and ``G`` holds
    the distinct centre rows; this stores about a third of the entries that
    the explicit (dense-row) block of ``A^T A`` has.

    Build with :func:`normal_block`; sum with :func:`normal_system`.

    Attributes
    ----------
    cameras : tuple
        Main camera ids of the local space, in system order.
    pixel_counts : tuple of int
        Visible pixels per camera (checked against the global layout).
    pixel : (n, n) scipy.sparse.csr_matrix
        ``A_p^T A_p``; ``n = sum(pixel_counts)``.
    coupling_t : (g, n) scipy.sparse.csr_matrix
        ``U^T = E^T A_p``.
    groups : (g, 3 * len(cameras)) ndarray
        ``G``, distinct centre rows (the identity when they are not few).
    centre : (3 * len(cameras),) * 2 ndarray
        ``A_c^T A_c``.
    rhs_pixel : (n,) ndarray
        ``A_p^T b``.
    rhs_centre : (3 * len(cameras),) ndarray
        ``A_c^T b``.
    centre_rows : dict
        Projective rows with a centre unknown, per camera id (for :func:`centre_prior`).
    n_rows : int
        Rows summed.
    upper : bool
        ``pixel`` is only the upper triangle of ``A_p^T A_p`` (with the diagonal).
    """

    cameras: tuple
    pixel_counts: tuple
    pixel: sp.csr_matrix = field(repr=False)
    coupling_t: sp.csr_matrix = field(repr=False)
    groups: np.ndarray = field(repr=False)
    centre: np.ndarray = field(repr=False)
    rhs_pixel: np.ndarray = field(repr=False)
    rhs_centre: np.ndarray = field(repr=False)
    centre_rows: dict = field(default_factory=dict)
    n_rows: int = 0
    upper: bool = False  # ``pixel`` holds the upper triangle only (columns >= row)

    @property
    def nbytes(self) -> int:
        mats = (self.pixel, self.coupling_t)
        return int(sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for m in mats)
                   + self.rhs_pixel.nbytes + self.groups.nbytes + self.centre.nbytes)


@dataclass(frozen=True)
class CentreRowCounts:
    """Projective-row counts per camera, standing in for the blocks in :func:`centre_prior`.

    ``centre_prior`` reads only ``kind`` and ``centre_row_counts()`` of its
    blocks; this carries the counts summed over :class:`NormalBlock`'s.
    """

    counts: dict
    kind: str = "projective"

    def centre_row_counts(self) -> dict:
        return dict(self.counts)


def _split_columns(A, n):
    """CSR ``A`` -> (``A[:, :n]`` CSR, rows with entries ``>= n``, their dense ``A[rows, n:]``)."""
    rowlen = np.diff(A.indptr)
    row_of = np.repeat(np.arange(A.shape[0], dtype=np.int64), rowlen)
    is_c = A.indices >= n
    keep_p = ~is_c
    counts = np.bincount(row_of[keep_p], minlength=A.shape[0])
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(A.indptr.dtype)
    Ap = sp.csr_matrix((A.data[keep_p], A.indices[keep_p], indptr), shape=(A.shape[0], n))
    row_c = row_of[is_c]
    rows_c = np.flatnonzero(np.bincount(row_c, minlength=A.shape[0]))
    nc = A.shape[1] - n
    slot = np.zeros(A.shape[0], np.int64)
    slot[rows_c] = np.arange(rows_c.size)
    dense = np.zeros((rows_c.size, nc))
    dense[slot[row_c], A.indices[is_c] - n] = A.data[is_c]
    return Ap, rows_c, dense


def _centre_groups(dense, *, max_groups=256):
    """Distinct rows of ``dense`` (r, m): ``(G, group index per row)``, or identity when many."""
    m = dense.shape[1]
    if dense.shape[0] == 0:
        return np.zeros((0, m)), np.zeros(0, np.int64)
    probe = np.random.default_rng(12345).standard_normal(m)
    key = dense @ probe
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    G = dense[first]
    if G.shape[0] <= max_groups and np.array_equal(G[inv], dense):
        return G, inv
    return None, None


def _centre_columns(blocks):
    """``[(block, centre_col)]``: which of each block's columns hold centres, or None when a
    column mixes centre and pixel entries (the paths with constant centres need whole columns)."""
    parts = []
    for blk in blocks:
        is_c = blk.cols < 0
        centre_col = is_c.any(axis=0)
        if centre_col.any() and not np.array_equal(is_c, np.broadcast_to(centre_col, is_c.shape)):
            return None
        parts.append((blk, centre_col))
    return parts


def _pixel_rows(blocks, layout):
    """CSR of the pixel entries of ``blocks`` in ``layout`` with the centres constant, and the right side.

    The fast path of :func:`normal_block` when ``layout.estimate_centres`` is
    False: the same rows as :func:`assemble` (same checks), the constant
    centre entries moved to the right side, but built without a pass over
    single entries: every block keeps its dense ``(n_rows, k)`` layout with
    the centre columns cut off (padding entries of lower-order surface rows
    stay as explicit zeros; they add nothing to a product). Returns None when
    a block mixes centre and pixel entries in one column (then the general
    path is used).
    """
    parts = _centre_columns(blocks)
    if parts is None:
        return None
    n_rows = sum(blk.n_rows for blk in blocks)
    nnz = sum(blk.n_rows * int(np.count_nonzero(~cc)) for blk, cc in parts)
    indices, data, indptr, b = _row_buffers(n_rows, nnz, layout.n_unknowns)
    r0 = e0 = 0
    for blk, centre_col in parts:
        n = blk.n_rows
        lo_s, hi_s = int(blk.cams.min()), int(blk.cams.max())  # (np.unique of all entries is slower)
        slots = np.arange(lo_s, hi_s + 1) if hi_s - lo_s < 2 else np.flatnonzero(
            np.bincount(blk.cams.reshape(-1) - lo_s)) + lo_s
        if slots.size and (slots[0] < 0 or slots[-1] >= len(blk.cameras)):
            raise ValueError(f"assemble: block {blk.kind!r} has entries with a camera slot out of range")
        maps, offsets, cidx = [], np.zeros(len(blk.cameras), np.int64), np.zeros(len(blk.cameras), np.int64)
        size = 0
        for slot in slots:
            cam = blk.cameras[int(slot)]
            if cam not in layout.camera_ids:
                raise ValueError(f"assemble: block {blk.kind!r} has entries on camera {cam!r}, not a main camera")
            ci = layout.camera_index(cam)
            offsets[slot], cidx[slot] = size, ci
            maps.append(layout.index_maps[ci])
            size += layout.index_maps[ci].size
        bigmap = maps[0] if len(maps) == 1 else np.concatenate(maps)
        pc = blk.cols[:, ~centre_col]
        pcam = blk.cams[:, ~centre_col]
        k = pc.shape[1]
        if len(maps) == 1:
            flat = pc.reshape(-1)
        else:
            flat = (offsets[pcam] + pc).reshape(-1)
        g = bigmap[flat]
        if g.size and g.min() < 0:
            cam = blk.cameras[int(pcam.reshape(-1)[int(np.argmin(g))])]
            raise ValueError(f"assemble: block {blk.kind!r} refers to invisible pixels of camera {cam!r}")
        indices[e0 : e0 + g.size] = g
        data[e0 : e0 + g.size] = blk.vals[:, ~centre_col].reshape(-1)
        rhs = blk.rhs
        if centre_col.any():  # constant centres: move to the right side
            cc = blk.cols[:, centre_col]
            cv = layout.centres[cidx[blk.cams[:, centre_col]], -1 - cc]
            rhs = rhs - (blk.vals[:, centre_col] * cv).sum(axis=1)
        b[r0 : r0 + n] = rhs
        indptr[r0 + 1 : r0 + n + 1] = e0 + k * np.arange(1, n + 1)
        r0 += n
        e0 += g.size
    if indices.dtype == np.int32:
        indptr = indptr.astype(np.int32)
    return sp.csr_matrix((data, indices, indptr), shape=(n_rows, layout.n_pixels)), b


def _pixel_gram(blocks, layout, *, source=None, upper=False):
    """``A^T A`` (canonical CSR) and ``A^T b`` of the rows of :func:`_pixel_rows`, compiled.

    The same checks and numbers as ``_pixel_rows`` followed by scipy's
    ``A.T @ A`` (sorted) and ``A.T @ b``, bit-identical when no row names a
    pixel twice, else equal to rounding (:mod:`workers.normal_kernels`): the
    entries mapped to layout columns in one compiled pass per block (each
    row's columns sorted), then one compiled product (transpose with ``A^T b``,
    Gustavson's row-by-row product for the upper triangle, mirrored in place)
    instead of scipy's CSR of ``A``, its transpose, the product's size pass,
    the product and the sort. The rows are let go before the mirror. At
    scale 1 this is 1.3 to 1.5 times faster than the full compiled product it
    replaced (per equations task 0.8-1.2 s instead of 0.9-1.7 s) and its peak
    over the rows is 320 MB instead of 420 MB. With ``upper`` ``pixel`` is the
    upper triangle only (not mirrored). Returns ``(pixel, rhs_pixel, n_rows)``, or None
    where ``_pixel_rows`` does (a block mixes centre and pixel entries in a
    column), for no rows, or when numba is missing.
    """
    try:
        from workers import normal_kernels as nk
    except ImportError:  # numba missing: the scipy path
        return None
    parts = _centre_columns(blocks)
    if parts is None:
        return None
    n_rows = sum(blk.n_rows for blk in blocks)
    if n_rows == 0:
        return None
    n = layout.n_pixels
    # the layout's cameras that the blocks touch, their index maps one after the other
    used, prepared = [], []
    for blk, centre_col in parts:
        lo_s, hi_s = int(blk.cams.min()), int(blk.cams.max())
        slots = np.arange(lo_s, hi_s + 1) if hi_s - lo_s < 2 else np.flatnonzero(
            np.bincount(blk.cams.reshape(-1) - lo_s)) + lo_s
        if slots.size and (slots[0] < 0 or slots[-1] >= len(blk.cameras)):
            raise ValueError(f"assemble: block {blk.kind!r} has entries with a camera slot out of range")
        cidx = np.zeros(len(blk.cameras), np.int64)
        for slot in slots:
            cam = blk.cameras[int(slot)]
            if cam not in layout.camera_ids:
                raise ValueError(f"assemble: block {blk.kind!r} has entries on camera {cam!r}, not a main camera")
            cidx[slot] = layout.camera_index(cam)
            if cidx[slot] not in used:
                used.append(int(cidx[slot]))
        rhs = blk.rhs
        if centre_col.any():  # constant centres: move to the right side
            cc = blk.cols[:, centre_col]
            cv = layout.centres[cidx[blk.cams[:, centre_col]], -1 - cc]
            rhs = rhs - (blk.vals[:, centre_col] * cv).sum(axis=1)
        prepared.append((blk, np.flatnonzero(~centre_col), cidx, np.ascontiguousarray(rhs, np.float64)))
    used.sort()
    local = {c: k for k, c in enumerate(used)}
    sizes = [layout.index_maps[c].size for c in used]
    moff = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    maps = layout.index_maps[used[0]] if len(used) == 1 else np.concatenate([layout.index_maps[c] for c in used])

    nnz = sum(blk.n_rows * pos.size for blk, pos, _, _ in prepared)
    G = nk.empty(nnz, maps.dtype)  # at the bound: the zero entries are left out (untouched pages: no memory)
    V = nk.empty(nnz, np.float64)  # (nk.empty: no transparent huge pages, whose first touch can stall)
    rowptr = nk.empty(n_rows + 1, np.int64)
    rowptr[0] = 0
    b = np.empty(n_rows, np.float64)
    r0 = e0 = 0
    for blk, pos, cidx, rhs in prepared:
        nr = blk.n_rows
        lcs = np.array([local.get(int(c), 0) for c in cidx], np.int64)  # slot -> camera of maps
        bad, e0 = nk.block_entries(blk.cols, blk.cams, blk.vals, pos, moff[lcs], np.asarray(sizes, np.int64)[lcs],
                                   maps, G, V, e0, rowptr, r0)
        if bad >= 0:
            cam = blk.cameras[int(blk.cams.reshape(-1)[bad])]
            raise ValueError(f"assemble: block {blk.kind!r} refers to invisible pixels of camera {cam!r}")
        b[r0 : r0 + nr] = rhs
        r0 += nr
    if source is not None:  # the rows are in G, V, b now: let the blocks go before the product
        del blk, rhs
        prepared.clear()
        parts.clear()
        blocks.clear()
        source.clear()
    rows = [rowptr, G[:e0], V[:e0], b]
    del G, V, rowptr, b  # the product lets the rows go after its upper triangle (gram_consume empties `rows`)
    indptr, indices, data, rhs_pixel = nk.gram_consume(rows, n, upper=upper)
    if indices.dtype == np.int32 and indptr[-1] < 2**31 - 1:
        indptr = indptr.astype(np.int32)
    pixel = _csr_view(data, indices, indptr, (n, n), sorted_indices=True)
    pixel.has_canonical_format = True
    return pixel, rhs_pixel, n_rows


def normal_block(blocks, layout, *, consume=False, upper=False):
    """Normal-equation block :class:`NormalBlock` of equation blocks, thesis (3.18)-(3.19).

    Offsets ``blocks`` into ``layout`` (with :func:`assemble`, same checks and
    handling of constant centres) and forms ``A^T A`` and ``A^T b`` of those
    rows only, the pixel-centre part factored (see :class:`NormalBlock`).
    ``layout`` is usually a sub-layout of the system's: the main cameras the
    rows touch, in system order, built from the same visibility maps, so one
    task per camera can form its block and the reduction
    (:func:`normal_system`) only adds them.

    Parameters
    ----------
    blocks : list of EquationBlock
    layout : UnknownLayout
    consume : bool, optional
        Empty the list ``blocks`` as soon as the rows are copied into the
        product's input (compiled path), so the blocks can be freed before
        the product: an equations task at thesis scale holds 380 MB of rows.
        The caller must hold no other reference to them for that to help.
    upper : bool, optional
        Keep only the upper triangle of ``A_p^T A_p`` (columns >= row, with
        the diagonal: about half the entries; :func:`normal_system` completes
        the sum). Half the memory, and half the bytes when the block travels
        to the depth task.

    Returns
    -------
    NormalBlock
    """
    source = blocks if consume else None
    blocks = [blk for blk in blocks if blk.n_rows]
    counts = {}
    for blk in blocks:
        if blk.kind == "projective":
            for cam, k in blk.centre_row_counts().items():
                counts[cam] = counts.get(cam, 0) + k
    blk = None  # (no reference left behind for consume)
    n = layout.n_pixels
    pixel_counts = tuple(int(layout.pixel_offsets[k + 1] - layout.pixel_offsets[k]) for k in range(layout.n_cameras))
    gram = None if layout.estimate_centres else _pixel_gram(blocks, layout, source=source, upper=upper)
    if gram is not None:  # centres constant, compiled: the same numbers as the scipy path below
        pixel, rhs_pixel, n_rows = gram
        return NormalBlock(layout.camera_ids, pixel_counts, pixel, sp.csr_matrix((0, n)), np.zeros((0, 0)),
                           np.zeros((0, 0)), rhs_pixel, np.zeros(0), counts, n_rows, upper=upper)
    fast = None if layout.estimate_centres else _pixel_rows(blocks, layout)
    if fast is not None:  # centres constant: no centre columns at all
        Ap, b = fast
        n_rows = Ap.shape[0]
        At = Ap.T.tocsr()
        del fast
        pixel = At @ Ap  # scipy's product drops exact zeros
        del Ap
        rhs_pixel = At @ b
        del At
        pixel.sort_indices()  # canonical: normal_system adds the blocks by sorted merges
        return NormalBlock(layout.camera_ids, pixel_counts, _triangle(pixel) if upper else pixel,
                           sp.csr_matrix((0, n)), np.zeros((0, 0)), np.zeros((0, 0)), rhs_pixel, np.zeros(0), counts,
                           n_rows, upper=upper)
    A, b = assemble(blocks, layout)
    n_rows = A.shape[0]
    Ap, rows_c, dense = _split_columns(A, n)
    del A
    At = Ap.T.tocsr()
    pixel = (At @ Ap).tocsr()
    pixel.eliminate_zeros()
    pixel.sort_indices()
    rhs_pixel = At @ b
    del At
    G, inv = _centre_groups(dense)
    if G is None:  # many distinct centre rows: U = A_p^T A_c, G = identity
        G = np.eye(dense.shape[1])
        Ac = sp.csr_matrix((dense.ravel(), (np.repeat(np.arange(rows_c.size), dense.shape[1]),
                                            np.tile(np.arange(dense.shape[1]), rows_c.size))),
                           shape=(rows_c.size, dense.shape[1]))
        coupling_t = (Ac.T.tocsr() @ Ap[rows_c]).tocsr()
    else:
        E_t = sp.csr_matrix((np.ones(rows_c.size), (inv, rows_c)), shape=(G.shape[0], n_rows))
        coupling_t = (E_t @ Ap).tocsr()
    coupling_t.eliminate_zeros()
    centre = dense.T @ dense
    rhs_centre = dense.T @ b[rows_c]
    if not layout.estimate_centres:
        G = np.zeros((0, 0))
        coupling_t = sp.csr_matrix((0, n))
        centre = np.zeros((0, 0))
        rhs_centre = np.zeros(0)
    return NormalBlock(layout.camera_ids, pixel_counts, _triangle(pixel) if upper else pixel, coupling_t, G,
                       centre, rhs_pixel, rhs_centre, counts, n_rows, upper=upper)


def _triangle(M):
    """The upper triangle (with the diagonal) of a canonical CSR, canonical."""
    U = sp.triu(M, format="csr")
    U.sort_indices()
    return U


def _merge_rows(parts, n_rows, n_cols):
    """Sum of CSR matrices whose rows/columns map injectively into an ``(n_rows, n_cols)`` CSR.

    ``parts``: ``(M, row_map, col_map)``. Entries are placed row by row
    without sorting (duplicates kept, which a product sums correctly).
    """
    lens = np.zeros(n_rows, np.int64)
    for M, rmap, _ in parts:
        lens[rmap] += np.diff(M.indptr)
    indptr = np.zeros(n_rows + 1, np.int64)
    np.cumsum(lens, out=indptr[1:])
    nnz = int(indptr[-1])
    idx_dtype = np.int32 if max(nnz, n_cols) < 2**31 - 1 else np.int64
    indices = np.empty(nnz, idx_dtype)
    data = np.empty(nnz, np.float64)
    fill = indptr[:-1].copy()
    for M, rmap, cmap in parts:
        rl = np.diff(M.indptr)
        dest = np.repeat(fill[rmap] - M.indptr[:-1], rl)
        dest += np.arange(M.nnz, dtype=np.int64)
        indices[dest] = cmap[M.indices]
        data[dest] = M.data
        fill[rmap] += rl
        del dest
    if idx_dtype == np.int32:
        indptr = indptr.astype(np.int32)
    out = sp.csr_matrix((data, indices, indptr), shape=(n_rows, n_cols))
    out.has_sorted_indices = False
    return out


def _csr_view(data, indices, indptr, shape, *, sorted_indices=False):
    """CSR matrix on the given arrays, without copying them.

    scipy's constructor copies index and data arrays that are views of less
    than half of a larger array (``prune``); row bands of one big matrix are.
    """
    M = sp.csr_matrix(shape, dtype=data.dtype)
    M.data, M.indices, M.indptr = data, indices, indptr
    if sorted_indices:
        M.has_sorted_indices = True
    return M


def _canonical(M):
    """``M`` as CSR with sorted indices and no duplicates (a copy only when it is not)."""
    if not (sp.issparse(M) and M.format == "csr"):  # (re-wrapping a CSR would prune, i.e. copy, its views)
        M = sp.csr_matrix(M)
    if not M.has_canonical_format:
        M = M.copy()
        M.sum_duplicates()
    return M


def _merge_band(band, n_k, n_cols, data, indices, indptr, r0, e0):
    """Rows ``r0 : r0 + n_k`` of :func:`_sum_bands`' result: the sum of ``band``'s row slices, written at ``e0``.

    Compiled (:func:`workers.normal_kernels.merge_rows`, no temporary sums) or,
    without numba, scipy's chained CSR additions (the same numbers).
    """
    try:
        from workers.normal_kernels import merge_rows
    except ImportError:
        merge_rows = None
    if merge_rows is not None:
        return merge_rows(band, n_k, data, indices, indptr, r0, e0)
    acc = None
    for d, ind, ptr, cmap in band:
        a = int(ptr[0])
        S = _csr_view(d[a : int(ptr[-1])], cmap[ind[a : int(ptr[-1])]], np.asarray(ptr - a, dtype=indices.dtype),
                      (n_k, n_cols), sorted_indices=True)
        acc = S if acc is None else acc + S
    if acc is None:
        indptr[r0 + 1 : r0 + n_k + 1] = e0
        return e0
    data[e0 : e0 + acc.nnz] = acc.data
    indices[e0 : e0 + acc.nnz] = acc.indices
    indptr[r0 + 1 : r0 + n_k + 1] = acc.indptr[1:] + e0
    return e0 + acc.nnz


def _sum_bands(parts, offsets, n_cols, *, release=False, upper=False):
    """Sum of canonical CSR blocks embedded by monotone row/column maps, one camera band at a time.

    ``parts``: ``(M, [(camera k, local row offset), ...], col_map)`` where
    camera ``k``'s rows ``offsets[k]:offsets[k + 1]`` of the sum are rows
    ``lo : lo + n_k`` of ``M`` and ``col_map`` (increasing) maps ``M``'s
    columns. Each band of the result is the sorted merge of the blocks' row
    slices (as scipy's canonical CSR addition, :func:`_merge_band`), written
    straight into one preallocated CSR.
    With ``release`` the list ``parts`` is emptied, each part as soon as its
    last band is summed (so that it can be freed). With ``upper`` the parts
    are upper triangles (so is their sum, the maps being increasing), and the
    sum is mirrored in place into the whole symmetric matrix
    (:func:`workers.normal_kernels.mirror`). Returns the canonical (sorted, no
    duplicates) CSR sum.
    """
    n_cam = len(offsets) - 1
    last_band = [max((kk for kk, _ in rows), default=-1) for _, rows, _ in parts]
    n_rows = int(offsets[-1])
    bound = sum(int(M.nnz) for M, _, _ in parts)  # nnz of the sum <= this
    if upper:  # room for the mirrored lower triangle
        bound *= 2
    idx_dtype = np.int32 if max(bound, n_cols) < 2**31 - 1 else np.int64
    # allocated at the bound, written band by band: pages past the final nnz are never touched (no RSS)
    try:  # without transparent huge pages, whose first touch can stall (workers.normal_kernels.empty)
        from workers.normal_kernels import empty
    except ImportError:
        empty = np.empty
    data = empty(bound, np.float64)
    indices = empty(bound, idx_dtype)
    indptr = np.empty(n_rows + 1, idx_dtype)
    indptr[0] = 0
    e0 = 0
    for k in range(n_cam):
        r0, r1 = int(offsets[k]), int(offsets[k + 1])
        n_k = r1 - r0
        band = []
        for part in parts:
            if part is None:
                continue
            M, rows, cmap = part
            for kk, lo in rows:
                if kk == k:
                    band.append((M.data, M.indices, M.indptr[lo : lo + n_k + 1], cmap))
        e0 = _merge_band(band, n_k, n_cols, data, indices, indptr, r0, e0)
        del band
        if release:
            M = None
            for i, kk in enumerate(last_band):
                if kk <= k:
                    parts[i] = None
    if upper:
        from workers.normal_kernels import mirror

        full, e0 = mirror(indptr, indices, data, n_cols)
        indptr = full.astype(idx_dtype) if idx_dtype != np.int64 else full
    data, indices = data[:e0], indices[:e0]
    out = _csr_view(data, indices, indptr, (n_rows, n_cols), sorted_indices=True)
    out.has_canonical_format = True
    return out


_EXECUTORS = {}


def _executor(threads):
    """A shared thread pool of ``threads`` workers (created on first use)."""
    import os

    key = (os.getpid(), threads)  # a forked child does not inherit the pool's threads
    ex = _EXECUTORS.get(key)
    if ex is None:
        from concurrent.futures import ThreadPoolExecutor

        ex = _EXECUTORS[key] = ThreadPoolExecutor(threads, thread_name_prefix="depfusion-matvec")
    return ex


#: Fewer stored entries than this: one thread (a thread hand-off costs more than the product).
MIN_THREADED_NNZ = 1_000_000


def _row_bands(M, threads):
    """``threads`` row bands of CSR ``M`` with about equal entries: ``[(r0, r1, M[r0:r1])]`` (views, no copy)."""
    n = M.shape[0]
    if threads <= 1 or n < 2 * threads or M.nnz < MIN_THREADED_NNZ:
        return [(0, n, M)]
    cuts = np.searchsorted(M.indptr, np.linspace(0, M.nnz, threads + 1)[1:-1])
    edges = [0] + [int(c) for c in cuts] + [n]
    bands = []
    for r0, r1 in zip(edges[:-1], edges[1:]):
        if r1 <= r0:
            continue
        a, b = int(M.indptr[r0]), int(M.indptr[r1])
        B = _csr_view(M.data[a:b], M.indices[a:b], M.indptr[r0:r1 + 1] - a, (r1 - r0, M.shape[1]),
                      sorted_indices=bool(M.has_sorted_indices))  # views: no copy of P
        bands.append((r0, r1, B))
    return bands


class NormalSystem:
    """The normal equations ``N x = A^T b`` (3.19) of the whole system, summed from blocks.

    ``N = [[P, U G], [G^T U^T, C]]`` over (pixel unknowns, centres): ``P``
    one CSR matrix (the blocks' entries summed, rows sorted),
    ``U`` (n_pixels, g) sparse and ``G`` (g, 3 n_main) dense the factored
    pixel-centre block, ``C`` the (3 n_main)^2 centre block. A product
    ``N x`` costs about one pass over ``P``. Build with :func:`normal_system`.

    Attributes
    ----------
    layout : UnknownLayout
    pixel, coupling, coupling_t, groups, centre : the parts above
    rhs : (n_unknowns,) ndarray
        ``A^T b``.
    diagonal : (n_unknowns,) ndarray
        Diagonal of ``N``.
    n_rows : int
        Equations summed.
    """

    def __init__(self, layout, pixel, coupling_t, groups, centre, rhs, diagonal, n_rows, *, threads=1):
        self.layout = layout
        self.pixel = pixel
        self.coupling_t = coupling_t
        self.groups = groups
        self.centre = centre
        self.rhs = rhs
        self.diagonal = diagonal
        self.n_rows = int(n_rows)
        self.shape = (layout.n_unknowns, layout.n_unknowns)
        self.threads = max(1, int(threads))
        self._bands = _row_bands(pixel, self.threads)
        self._last_residual = None  # (x copy, r, rel) of the last :meth:`residual`

    @property
    def coupling(self):
        """``U`` (n_pixels, g): a transposed view of ``coupling_t`` (not stored twice)."""
        return self.coupling_t.T

    @property
    def nnz(self) -> int:
        """Stored entries (P, U, G, C)."""
        return int(self.pixel.nnz + self.coupling_t.nnz + self.groups.size + self.centre.size)

    def matvec(self, x):
        """``N @ x`` for (n_unknowns,) ``x``; ``P @ x`` split over ``threads`` row bands."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        n = self.layout.n_pixels
        y = np.empty(self.shape[0])
        xp = x[:n]
        if len(self._bands) > 1:  # scipy's CSR product releases the GIL
            def band(k):
                r0, r1, M = self._bands[k]
                y[r0:r1] = M @ xp
            list(_executor(len(self._bands)).map(band, range(len(self._bands))))
        else:
            y[:n] = self.pixel @ xp
        if self.shape[0] > n:
            xc = x[n:]
            if self.groups.shape[0]:
                y[:n] += self.coupling_t.T @ (self.groups @ xc)
                y[n:] = self.groups.T @ (self.coupling_t @ xp)
            else:
                y[n:] = 0.0
            y[n:] += self.centre @ xc
        return y

    __matmul__ = matvec

    def residual(self, x):
        """``A^T (A x - b) = N x - A^T b`` and ``||.|| / ||A^T b||`` (3.25).

        The last result is kept (with a copy of ``x``): the solver's closing
        residual and the residual map (:func:`normal_residual_map`) of the
        same ``x`` cost one product, not two. Returns a new ``r`` each call.
        """
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        last = self._last_residual
        if last is not None and last[0].shape == x.shape and np.array_equal(last[0], x):
            return last[1].copy(), last[2]
        r = self.matvec(x) - self.rhs
        nb = float(np.linalg.norm(self.rhs))
        rel = float(np.linalg.norm(r)) / nb if nb > 0 else float(np.linalg.norm(r))
        self._last_residual = (x.copy(), r.copy(), rel)
        return r, rel

    def to_csr(self):
        """``N`` as one explicit CSR matrix (duplicates summed), e.g. for a factorisation."""
        n = self.layout.n_pixels
        m = self.shape[0] - n
        pc = sp.csr_matrix(self.coupling @ sp.csr_matrix(self.groups)) if self.groups.shape[0] else sp.csr_matrix((n, m))
        N = sp.bmat([[self.pixel, pc], [pc.T, sp.csr_matrix(self.centre) if m else None]], format="csr")
        N.sum_duplicates()
        return N


def normal_system(normal_blocks, layout, *, rows=(), threads=1, consume=False):
    """Sum :class:`NormalBlock` s (and extra equation rows) into the :class:`NormalSystem`.

    Parameters
    ----------
    normal_blocks : iterable of NormalBlock
        Their cameras must be main cameras of ``layout`` with the same visible
        pixel counts (the same visibility maps).
    layout : UnknownLayout
        Layout of the whole system.
    rows : sequence of EquationBlock, optional
        Further rows (e.g. the :func:`centre_prior`), offset into ``layout``.
    threads : int, optional
        Threads of a product with the system (:meth:`NormalSystem.matvec`;
        the same sums per row, so the same results as one thread).
    consume : bool, optional
        ``normal_blocks`` is a list that may be emptied: each block is then
        freed as soon as the last camera band it adds to is summed (held by
        nobody else, the blocks and the sum are not all in memory at once).

    Returns
    -------
    NormalSystem
    """
    nblocks = list(normal_blocks)
    if consume:
        normal_blocks.clear()
    upper = any(nb.upper for nb in nblocks)  # then all are summed as upper triangles and mirrored once
    if any(blk.n_rows for blk in rows):
        nblocks.append(normal_block(rows, layout, upper=upper))
    n = layout.n_pixels
    nc = layout.n_unknowns - n
    rhs = np.zeros(layout.n_unknowns)
    diagonal = np.zeros(layout.n_unknowns)
    centre = np.zeros((nc, nc))
    parts, cparts, groups = [], [], []
    g0 = 0
    n_rows = 0
    pdtype = np.int32 if n < 2**31 - 1 else np.int64
    for nb in nblocks:
        pmap, cmap, rows = [], [], []
        lo = 0
        order = []
        for k, cam in enumerate(nb.cameras):
            ci = layout.camera_index(cam)
            o0, o1 = int(layout.pixel_offsets[ci]), int(layout.pixel_offsets[ci + 1])
            if o1 - o0 != nb.pixel_counts[k]:
                raise ValueError(f"normal_system: block has {nb.pixel_counts[k]} pixels of camera {cam!r}, "
                                 f"the layout {o1 - o0} (built from other visibility maps?)")
            pmap.append(np.arange(o0, o1, dtype=pdtype))
            cmap.append(3 * ci + np.arange(3))
            rows.append((ci, lo))
            order.append(ci)
            lo += o1 - o0
        if order != sorted(order):
            raise ValueError(f"normal_system: block cameras {nb.cameras!r} are not in system order")
        pmap = np.concatenate(pmap) if pmap else np.zeros(0, pdtype)
        cmap = np.concatenate(cmap) if cmap else np.zeros(0, np.int64)
        parts.append((_canonical(nb.pixel) if nb.upper or not upper else _triangle(_canonical(nb.pixel)), rows, pmap))
        rhs[pmap] += nb.rhs_pixel
        if nc and nb.groups.size:
            Gg = np.zeros((nb.groups.shape[0], nc))
            Gg[:, cmap] = nb.groups
            groups.append(Gg)
            g = nb.groups.shape[0]
            cparts.append((nb.coupling_t, np.arange(g0, g0 + g), pmap))
            g0 += g
            centre[np.ix_(cmap, cmap)] += nb.centre
            rhs[n + cmap] += nb.rhs_centre
        n_rows += nb.n_rows
    nb = None
    if consume:
        nblocks.clear()
    pixel = _sum_bands(parts, layout.pixel_offsets, n, release=consume, upper=upper)  # sorted: products 2x faster
    del parts
    diagonal[:n] = pixel.diagonal()
    coupling_t = _merge_rows(cparts, g0, n) if cparts else sp.csr_matrix((0, n))
    G = np.concatenate(groups) if groups else np.zeros((0, nc))
    diagonal[n:] = np.diag(centre)
    return NormalSystem(layout, pixel, coupling_t, G, centre, rhs, diagonal, n_rows, threads=threads)


def _solve_info(method, iterations, rel, init_rel, seconds, tol) -> dict:
    """The solver's receipt: method, iterations, relative residuals, the tolerance, seconds, converged."""
    return {
        "method": method.value,
        "iterations": int(iterations),
        "relative_residual": rel,
        "initial_relative_residual": init_rel,
        "tolerance": tol,
        "seconds": seconds,
        "converged": bool(rel <= tol),
    }


def _warn_not_converged(info, tol) -> None:
    """Warn, with the remedies, that the solve stopped above the tolerance."""
    warnings.warn(
        f"depth solve ({info['method']}) did not reach relative residual {tol:g}: "
        f"{info['relative_residual']:.3g} after {info['iterations']} iterations. Increase maxiter, use "
        f"method='splu' (a direct factorisation), or check the system for unknowns without data "
        f"(regions of interpolated pixels far from any correspondence).",
        RuntimeWarning,
        stacklevel=3,
    )


def _pcg(matvec, prec, r, target, maxiter):
    """Preconditioned CG for ``N dx = r`` from ``dx = 0`` until ``||r - N dx|| <= target``.

    ``prec(v, out)`` applies the preconditioner, writing into ``out`` and
    returning it. In-place vector updates (a product with ``N`` is most of the
    cost). Returns ``dx`` and the number of iterations.
    """
    r = r.copy()
    dx = np.zeros_like(r)
    z = prec(r, np.empty_like(r))
    p = z.copy()
    rz = float(r @ z)
    it = 0
    while it < maxiter and float(np.linalg.norm(r)) > target and rz > 0:
        q = matvec(p)
        pq = float(p @ q)
        if not pq > 0:
            break
        alpha = rz / pq
        dx += alpha * p
        r -= alpha * q
        it += 1
        z = prec(r, z)
        rz_new = float(r @ z)
        p *= rz_new / rz
        p += z
        rz = rz_new
    return dx, it


def _pcg_jacobi(matvec, dinv, r, target, maxiter):
    """Jacobi-preconditioned CG (:func:`_pcg` with ``z = dinv * r``)."""
    return _pcg(matvec, lambda v, out: np.multiply(dinv, v, out=out), r, target, maxiter)


def _gs_csr(M):
    """``M`` as CSR with sorted int32 indices (what pyamg's C++ Gauss-Seidel kernel takes)."""
    M = sp.csr_matrix(M)
    M.sum_duplicates()
    M.sort_indices()
    if M.indices.dtype != np.int32 or M.indptr.dtype != np.int32:
        if M.nnz >= 2**31 - 1:
            raise ValueError(f"method 'cg_sgs': the matrix has {M.nnz} entries, more than int32 indices hold")
        M = sp.csr_matrix((M.data, M.indices.astype(np.int32), M.indptr.astype(np.int32)), shape=M.shape)
    return M


class _SweepPace:
    """How many threads CG's next iteration sweeps with: 1 or ``threads`` (the results do not change).

    The wavefront needs a core for each of its threads: when something else
    runs on one (another worker, I/O in the same task), a thread waits for
    the other and two threads are slower than one (measured with one busy
    process beside the solve: 15.0 s against 8.7 s). So every
    ``probe_every``-th iteration runs with the other count, and that count
    is kept when it beat the median of the last iterations with the current
    one by 20% (``margin``: the host's own noise switched it at 10%; a busy
    core makes the wavefront 1.7x slower).
    """

    def __init__(self, threads, *, probe_every=16, margin=0.8):
        self.threads = int(threads)
        self.margin = float(margin)
        self.current = self.threads
        self.probe_every = int(probe_every)
        self._recent = []
        self.seconds = {}  # per thread count, the seconds of each of its iterations

    def choose(self, it):
        """Thread count of iteration ``it`` (0-based)."""
        if self.threads == 1 or it % self.probe_every != self.probe_every - 1 or len(self._recent) < 3:
            return self.current
        return 1 if self.current == self.threads else self.threads

    @property
    def iterations(self) -> dict:
        """CG iterations per thread count."""
        return {count: len(times) for count, times in self.seconds.items()}

    def record(self, count, seconds):
        self.seconds.setdefault(count, []).append(seconds)
        if count == self.current:
            self._recent = (self._recent + [seconds])[-5:]
        elif seconds < self.margin * float(np.median(self._recent)):
            self.current, self._recent = count, [seconds]


def _pcg_sgs(M, r, target, maxiter, *, matvec=None, blocks=1, stripes=None, threads=1, exact=None,
             sweep_dtype=np.float64, check_every=4, stats=None):
    """CG for ``M dx = r`` preconditioned by block symmetric Gauss-Seidel, until ``||r - M dx|| <= target``.

    ``M = L + D + U + O`` symmetric positive (semi-)definite CSR
    (:class:`workers.triangular.BlockTriangles`): ``blocks`` contiguous
    blocks of unknowns, swept in parallel threads (``O``, their couplings,
    is left to CG; one block: ``O = 0``), and the unknowns ``exact`` as one
    more block, ordered last and solved by a sparse factorisation (``D`` is
    ``M``'s diagonal elsewhere). The preconditioner is block SSOR with
    ``omega = 1``, ``(D + L) D^-1 (D + U)``; Eisenstat's trick runs CG on
    ``B = (D + L)^-1 M (D + U)^-1`` (preconditioner ``D``), whose product
    ``B p = t + (D + L)^-1 (p - D t + O t)``, ``t = (D + U)^-1 p``, takes two
    triangular solves, one pass over ``M`` in all, instead of a product and
    two Gauss-Seidel sweeps. Each iteration is two compiled passes over every
    thread block's rows (:meth:`BlockTriangles.cg_direction`: the new direction
    with the backward solve, then ``O t``, the forward solve and ``p . q``) and
    one over the vectors (:meth:`BlockTriangles.cg_update`), all in the block
    threads. The residual of the original system is ``(D + L) r_B``, half a
    pass to form: it is checked every ``check_every`` iterations once the
    ratio ``||(D + L) r_B|| / ||r_B||_D`` of the last check (``||r_B||_D`` is
    CG's own) predicts a residual within 4x the target, else every
    ``8 check_every`` iterations; CG stops only on a checked residual, and
    restarts from the true residual if rounding let the two drift apart.

    With one block, ``stripes`` and ``threads`` share each sweep out among
    threads as a wavefront (:class:`workers.triangular.BlockTriangles`):
    the same global SSOR, results independent of ``threads``; when two
    threads turn out slower than one (a busy core), the iterations sweep on
    one (:class:`_SweepPace`). numpy's BLAS runs on one thread meanwhile (its
    idle threads spin and take the sweeps' cores: the exact block's dot
    product made a CG iteration 2x slower). ``stats``, a dict, receives the
    iterations per thread count (``sweep_threads``) and their median
    milliseconds in the sweeps (``sweep_ms``).

    Why the exact block: in the depth system (3.19) the interpolated pixels
    (v = 1) have only surface-model rows (a sixth-order operator for order 2),
    and in the depth solves of the castle 99.9% of the error left after 30 to
    100 SSOR-CG iterations sat in them (2% of the unknowns); solving them as
    one block cut the iterations 1.4x (iteration 1) to 2.9x (iteration 2).

    With ``sweep_dtype=np.float32`` the sweeps read single-precision values
    (they are bound by memory traffic: 8 instead of 12 bytes an entry, 15 to
    25% faster at scale 0.25): CG then solves for that rounded matrix, and the
    true residual, in double precision, decides (a restart corrects the
    difference; on the castle's systems none was needed).

    Unknowns whose row of ``M`` is empty must have ``r = 0``; they stay 0.
    ``matvec`` (default ``M @``) is the product used for the true residual.

    Returns ``dx`` and the number of iterations.
    """
    from threadpoolctl import threadpool_limits

    from workers.triangular import BlockTriangles

    if matvec is None:
        matvec = M.__matmul__
    n = r.shape[0]
    p, t, u, q, work = (np.empty(n) for _ in range(5))  # the loop allocates nothing (scale 1: 18.6 MB a vector)
    dx = np.zeros_like(r)
    res = r.copy()
    it = 0
    tri = BlockTriangles(M, blocks=blocks, stripes=stripes, threads=threads, exact=exact, sweep_dtype=sweep_dtype)
    pace = _SweepPace(tri.threads)
    limits = threadpool_limits(1, user_api="blas")
    try:
        for _restart in range(4):
            rb = tri.lower_solve(res)
            y = np.zeros_like(r)
            z = tri.diagonal_product(rb)
            rz = float(rb @ z)
            beta = 0.0
            p.fill(0.0)
            done = False
            ratio, checked = None, it  # ||r|| / ||r_B||_D at the last check: predicts when the next can succeed
            while it < maxiter and rz > 0:
                tri.active_threads = count = pace.choose(it)
                started = time.perf_counter()
                pq = tri.cg_direction(z, beta, p, t, u, q)  # p = z + beta p, q = B p
                pace.record(count, time.perf_counter() - started)
                if not pq > 0:
                    done = True
                    break
                alpha = rz / pq
                rz_new = tri.cg_update(alpha, p, q, y, rb, z)  # y += alpha p, rb -= alpha q, z = D rb
                it += 1
                if it % check_every == 0 and (ratio is None or it - checked >= 8 * check_every
                                              or ratio * np.sqrt(max(rz_new, 0.0)) <= 4.0 * target):
                    true = float(np.linalg.norm(tri.lower_product(rb, work)))  # ||(D + L) r_B||, half a pass
                    if true <= target:
                        break
                    ratio, checked = true / max(np.sqrt(max(rz_new, 0.0)), 1e-300), it
                beta = rz_new / rz
                rz = rz_new
            dx += tri.upper_solve(y)
            res = r - matvec(dx)
            if done or it >= maxiter or float(np.linalg.norm(res)) <= target:
                break
    finally:
        tri.close()
        limits.restore_original_limits()
    if stats is not None:
        stats["sweep_threads"] = {str(k): v for k, v in sorted(pace.iterations.items())}
        stats["sweep_ms"] = {str(k): round(1e3 * float(np.median(v)), 2) for k, v in sorted(pace.seconds.items())}
    return dx, it


def _pcg_block_sgs(matvec, P, dinv, r, target, maxiter):
    """CG for ``N dx = r`` preconditioned by symmetric Gauss-Seidel on the pixel block ``P``
    (the first ``P.shape[0]`` unknowns) and Jacobi (``dinv``) on the rest (the centres)."""
    from pyamg import amg_core

    P = _gs_csr(P)
    n = P.shape[0]

    def prec(v, out):
        np.multiply(dinv, v, out=out)
        zp = np.zeros(n)
        b = np.ascontiguousarray(v[:n])
        amg_core.gauss_seidel(P.indptr, P.indices, P.data, zp, b, 0, n, 1)
        amg_core.gauss_seidel(P.indptr, P.indices, P.data, zp, b, n - 1, -1, -1)
        out[:n] = zp
        return out

    return _pcg(matvec, prec, r, target, maxiter)


def solve_normal(system, x0=None, *, method=None, tol=1e-6, maxiter=None, check=True, interpolated=None,
                 sweep_blocks=1, sweep_threads=1):
    """:func:`solve` on a :class:`NormalSystem` (no rows needed), thesis 3.5.4.

    Same stopping measure ``||N x - A^T b|| / ||A^T b||`` (3.25), warm start,
    empty unknowns (zero diagonal) kept at ``x0``. Methods ``"cg_sgs"``
    (default with numba: without centre unknowns Eisenstat's SSOR-CG on ``P``
    in ``sweep_blocks`` parallel blocks and the ``interpolated`` unknowns
    as one factorised block, :func:`_pcg_sgs`; with them
    symmetric Gauss-Seidel on ``P`` (pyamg's kernel) and Jacobi on the
    centres), ``"cg_jacobi"`` (default without numba) and ``"cg_amg"`` /
    ``"splu"`` (on the explicit ``N``, :meth:`NormalSystem.to_csr`); ``"lsmr"``
    needs the rows (use :func:`solve`).

    Parameters
    ----------
    system : NormalSystem
    x0 : (n_unknowns,) array_like, optional
        Warm start (default 0).
    method, tol, maxiter, check
        As :func:`solve`.
    interpolated : (k,) int array, optional
        Unknowns without data rows (the interpolated pixels, v = 1, whose
        columns :meth:`UnknownLayout.pixel_column` gives); ``"cg_sgs"`` solves
        them as one block (see :func:`_pcg_sgs`), the other methods ignore it.
    sweep_blocks : int, optional
        ``"cg_sgs"``: thread blocks of the sweeps (:func:`_pcg_sgs`'s
        ``blocks``; ``FusionOptions.num_sweep_blocks``). Results depend on
        it; ``system.threads`` is for the products only.
    sweep_threads : int, optional
        ``"cg_sgs"`` with one block: threads that share each sweep as a
        wavefront over the cameras' tile rows (:meth:`UnknownLayout.tile_rows`;
        ``FusionOptions.num_sweep_threads``). Results do not depend on it.
        Ignored with ``sweep_blocks > 1`` (a thread a block).

    Returns
    -------
    x : (n_unknowns,) ndarray
    info : dict
        As :func:`solve`; ``"cg_sgs"`` without centre unknowns adds
        ``sweep_threads``, the CG iterations per thread count of the sweeps,
        and ``sweep_ms``, their median milliseconds in the sweeps.
    """
    method = _as_method(method)
    if not 0 < tol < 1:
        raise ValueError(f"tol must be in (0, 1), got {tol!r}")
    if not (isinstance(sweep_threads, (int, np.integer)) and sweep_threads >= 1):
        raise ValueError(f"sweep_threads must be an integer >= 1, got {sweep_threads!r}")
    if method is SolverMethod.LSMR:
        raise ValueError("method 'lsmr' works on the rows A, not the normal equations: use solve(A, b)")
    if not _available(method):
        raise ValueError(f"method {method.value!r} is not available: install its package "
                         f"(numba and pyamg are dependencies of depfusion: pip install 'numba>=0.60,<1' 'pyamg>=5,<6')")
    n = system.shape[0]
    x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=np.float64).reshape(-1).copy()
    if x0.shape[0] != n:
        raise ValueError(f"x0 must have {n} entries (unknowns), got {x0.shape[0]}")
    if maxiter is None:
        maxiter = max(1000, n // 100)
    t0 = time.perf_counter()
    nb = float(np.linalg.norm(system.rhs)) or 1.0
    r0 = system.rhs - system.matvec(x0)
    init_rel = float(np.linalg.norm(r0)) / nb
    diag = system.diagonal
    empty = diag == 0
    iterations = 0
    extra = {}
    if init_rel <= tol:
        x = x0
    elif method is SolverMethod.SPLU:
        N = system.to_csr()
        shift = 1e-10 * float(diag[~empty].mean()) if (~empty).any() else 1.0
        N = N + sp.diags(empty.astype(np.float64))
        lu = spla.splu((N + shift * sp.eye(n, format="csr")).tocsc(), permc_spec="COLAMD")
        r0[empty] = 0.0
        x = x0 + lu.solve(r0)
        iterations = 1
        r = system.rhs - system.matvec(x)
        r[empty] = 0.0
        if np.linalg.norm(r) / nb > tol:
            x = x + lu.solve(r)
            iterations = 2
    elif method is SolverMethod.CG_JACOBI:
        dinv = np.where(empty, 0.0, 1.0 / np.where(empty, 1.0, diag))  # empty unknowns: dx = 0
        r0[empty] = 0.0
        dx, iterations = _pcg_jacobi(system.matvec, dinv, r0, tol * nb, maxiter)
        x = x0 + dx
    elif method is SolverMethod.CG_SGS:
        r0[empty] = 0.0
        if n == system.layout.n_pixels:  # centres constant (centre_update="resection"): N = P
            stripes = system.layout.tile_rows() if int(sweep_blocks) == 1 else None
            dx, iterations = _pcg_sgs(system.pixel, r0, tol * nb, maxiter, matvec=system.matvec,
                                      blocks=int(sweep_blocks), stripes=stripes,
                                      threads=int(sweep_threads) if stripes is not None else 1,  # (blocks: 1 each)
                                      exact=interpolated, sweep_dtype=np.float32, stats=extra)
        else:
            dinv = np.where(empty, 0.0, 1.0 / np.where(empty, 1.0, diag))
            dx, iterations = _pcg_block_sgs(system.matvec, system.pixel, dinv, r0, tol * nb, maxiter)
        dx[empty] = 0.0
        x = x0 + dx
    else:
        op = spla.LinearOperator((n, n), matvec=system.matvec, dtype=np.float64)
        import pyamg

        N = system.to_csr() + sp.diags(empty.astype(np.float64))
        ml = pyamg.smoothed_aggregation_solver(N, symmetry="symmetric", max_coarse=500)
        M = ml.aspreconditioner(cycle="V")
        del N
        count = [0]

        def cb(_):
            count[0] += 1

        r0[empty] = 0.0
        dx, _ = spla.cg(op, r0, x0=np.zeros(n), rtol=tol * nb / max(float(np.linalg.norm(r0)), 1e-300),
                        atol=0.0, maxiter=maxiter, M=M, callback=cb)
        x = x0 + dx
        iterations = count[0]
    _, rel = system.residual(x)
    seconds = time.perf_counter() - t0
    info = {**_solve_info(method, iterations, rel, init_rel, seconds, tol), **extra}
    log.info("depth solve %s (normal blocks): %d iterations, relative residual %.3g (%.2f s)",
             method.value, iterations, rel, seconds)
    if check and not info["converged"]:
        _warn_not_converged(info, tol)
    return x, info


def normal_residual_map(system, x):
    """:func:`residual_map` from a :class:`NormalSystem`: ``|N x - A^T b| / Lambda_rel`` per pixel (3.25).

    Returns
    -------
    maps : list of (H, W) float32
    relative_residual : float
    """
    r, rel = system.residual(np.asarray(x, dtype=np.float64))
    scaled = np.abs(r) / rel if rel > 0 else np.zeros_like(r)
    return system.layout.to_maps(scaled), rel


def solve(A, b, x0=None, *, method=None, tol=1e-6, maxiter=None, check=True):
    """Least-squares solution of ``A x = b`` via the normal equations (3.18)-(3.19).

    Warm-started from ``x0`` (previous depths, current centres; 3.5.4). The
    stopping measure is the relative residual of the normal equations,
    ``||A^T (A x - b)|| / ||A^T b||`` (eq. (3.25) with ``A`` and ``B`` of
    (3.19)), to reach ``tol`` (3.9.1: 1e-6).

    Unknowns that appear in no row (empty columns) keep their ``x0`` value.
    Directions the system does not determine (e.g. a region of interpolated
    pixels with no data at all) keep their ``x0`` component with the CG and
    LSMR methods; the factorisations add a tiny shift ``1e-10 * mean(diag)``
    to ``A^T A`` so that they stay defined.

    Parameters
    ----------
    A : (n_rows, n) sparse matrix
    b : (n_rows,) array
    x0 : (n,) array, optional
        Warm start (zeros if None).
    method : SolverMethod or str or None, optional
        ``"cg_amg"``, ``"cg_jacobi"``, ``"cg_sgs"``, ``"lsmr"``, ``"splu"``;
        None picks :func:`default_method`.
    tol : float, optional
        Target relative residual.
    maxiter : int, optional
        Iteration limit of the iterative methods (default ``max(1000, n // 100)``;
        the thesis used ``200 |T_m|`` QMR iterations, 3.9.1). Direct methods
        run at most one step of iterative refinement.
    check : bool, optional
        Warn (``RuntimeWarning``, with a remedy) when ``tol`` is not reached.

    Returns
    -------
    x : (n,) ndarray
    info : dict
        ``method`` (value string), ``iterations``, ``relative_residual``,
        ``tolerance`` (``tol``), ``seconds``, ``converged``,
        ``initial_relative_residual``.
    """
    method = _as_method(method)
    if not 0 < tol < 1:
        raise ValueError(f"tol must be in (0, 1), got {tol!r}")
    if not _available(method):
        raise ValueError(f"method {method.value!r} is not available: install its package "
                         f"(numba and pyamg are dependencies of depfusion: pip install 'numba>=0.60,<1' 'pyamg>=5,<6')")
    A = sp.csr_matrix(A)
    n = A.shape[1]
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    if b.shape[0] != A.shape[0]:
        raise ValueError(f"b must have {A.shape[0]} entries (rows of A), got {b.shape[0]}")
    x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=np.float64).reshape(-1).copy()
    if x0.shape[0] != n:
        raise ValueError(f"x0 must have {n} entries (columns of A), got {x0.shape[0]}")
    if maxiter is None:
        maxiter = max(1000, n // 100)
    t0 = time.perf_counter()
    Atb = A.T @ b
    nb = float(np.linalg.norm(Atb)) or 1.0
    r0 = Atb - A.T @ (A @ x0)
    init_rel = float(np.linalg.norm(r0)) / nb
    iterations = 0
    if init_rel <= tol:
        x = x0
    elif method is SolverMethod.LSMR:
        colnorm = np.sqrt(np.asarray(A.multiply(A).sum(axis=0)).ravel())
        empty = colnorm == 0
        scale = np.where(empty, 0.0, 1.0 / np.where(empty, 1.0, colnorm))
        As = A @ sp.diags(scale)
        rb = b - A @ x0
        x = x0.copy()
        # LSMR's own stop (||A^T r|| <= atol ||A|| ||r||) differs from ours: restart until ours holds
        for _ in range(5):
            res = spla.lsmr(As, rb, atol=tol * 1e-2, btol=tol * 1e-2, maxiter=maxiter - iterations)
            x += scale * res[0]
            iterations += int(res[2])
            rb = b - A @ x
            rel = float(np.linalg.norm(A.T @ rb)) / nb
            if rel <= tol or iterations >= maxiter:
                break
    else:
        N = _normal_matrix(A)
        diag = N.diagonal()
        empty = diag == 0
        rhs_N = Atb
        if empty.any():
            N = N + sp.diags(empty.astype(np.float64))  # empty unknowns: x = x0
            rhs_N = Atb.copy()
            rhs_N[empty] = x0[empty]
        if method is SolverMethod.SPLU:
            shift = 1e-10 * float(diag[~empty].mean()) if (~empty).any() else 1.0
            Ns = (N + shift * sp.eye(n, format="csr")).tocsc()
            lu = spla.splu(Ns, permc_spec="COLAMD")
            fsolve = lu.solve
            x = x0 + fsolve(r0)
            iterations = 1
            r = rhs_N - N @ x
            if np.linalg.norm(r) / nb > tol:  # one step of iterative refinement
                x = x + fsolve(r)
                iterations = 2
        elif method is SolverMethod.CG_SGS:
            r0s = r0.copy()
            r0s[empty] = 0.0
            dx, iterations = _pcg_sgs(N, r0s, tol * nb, maxiter)
            dx[empty] = 0.0
            x = x0 + dx
        else:
            if method is SolverMethod.CG_JACOBI:
                dinv = 1.0 / np.where(empty, 1.0, diag)
                M = spla.LinearOperator((n, n), matvec=lambda v: dinv * v, dtype=np.float64)
            else:
                import pyamg

                ml = pyamg.smoothed_aggregation_solver(N, symmetry="symmetric", max_coarse=500)
                M = ml.aspreconditioner(cycle="V")
            count = [0]

            def cb(_):
                count[0] += 1

            # rtol relative to ||A^T b||: exactly the measure of (3.25) in terms of (3.19)
            dx, _ = spla.cg(N, r0, x0=np.zeros(n), rtol=tol * nb / max(float(np.linalg.norm(r0)), 1e-300),
                            atol=0.0, maxiter=maxiter, M=M, callback=cb)
            x = x0 + dx
            iterations = count[0]
    _, rel = normal_residual(A, x, b, Atb=Atb)
    seconds = time.perf_counter() - t0
    info = _solve_info(method, iterations, rel, init_rel, seconds, tol)
    log.info("depth solve %s: %d iterations, relative residual %.3g (%.2f s)", method.value, iterations, rel, seconds)
    if check and not info["converged"]:
        _warn_not_converged(info, tol)
    return x, info


# --------------------------------------------------------------------------------------
# results: depth maps, centres, residual (3.5.5, 3.6.2)
# --------------------------------------------------------------------------------------


@dataclass
class DepthSolution:
    """Per-camera results of the depth solve.

    Attributes
    ----------
    depths : list of (H, W) float32
        Depth ``lambda`` per main camera, 0 where invisible.
    centres : (n_main, 3) float64
        Updated centres (the input centres when not estimated).
    centre_shift : (n_main,) float64
        ``||C_new - C_old||`` per main camera.
    P : list of (3, 4) ndarray or None
        ``K R [I | -C]`` with the new centres (eq. (3.20)) when cameras were given.
    """

    depths: list
    centres: np.ndarray
    centre_shift: np.ndarray
    P: list | None = None


def unpack(x, layout, *, cameras=None):
    """Depth maps and updated centres from the solution vector (3.5.5).

    Parameters
    ----------
    x : (n_unknowns,) array
    layout : UnknownLayout
    cameras : sequence of Camera-like, optional
        Main cameras in layout order (``K``, ``R``); when given the new
        camera matrices ``P = K R [I | -C]`` (eq. (3.20)) are returned too.

    Returns
    -------
    DepthSolution
    """
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if x.shape[0] != layout.n_unknowns:
        raise ValueError(f"x must have {layout.n_unknowns} entries, got {x.shape[0]}")
    depths = layout.to_maps(x)
    if layout.estimate_centres:
        centres = x[layout.centre_offset :].reshape(-1, 3).copy()
    else:
        centres = layout.centres.copy()
    shift = np.linalg.norm(centres - layout.centres, axis=1)
    P = None
    if cameras is not None:
        if len(cameras) != layout.n_cameras:
            raise ValueError(f"cameras must list the {layout.n_cameras} main cameras, got {len(cameras)}")
        P = [projection_matrix(c.K, c.R, centres[k]) for k, c in enumerate(cameras)]
    return DepthSolution(depths, centres, shift, P)


def residual_map(A, x, b, layout):
    """Per-pixel residual ``Lambda_res`` of eq. (3.25), for eq. (3.26).

    Our reading of (3.25): in terms of the normal equations (3.19),
    ``Lambda_res = |A^T (A x - b)| / Lambda_rel`` element-wise, with the
    total relative residual ``Lambda_rel = ||A^T (A x - b)|| / ||A^T b||``.
    So ``||Lambda_res||_2 = ||A^T b||``: the map shows how the remaining
    residual is distributed over the unknowns, independent of how far the
    solver went; it is large where the data and the surface model disagree
    (Figure 3.8, lower). Eq. (3.26) then uses ``Sigma_lambda =
    sigma_lambda0^2 / Lambda_res``. When the residual is exactly zero the map
    is 0.

    Parameters
    ----------
    A : (n_rows, n_unknowns) sparse matrix
    x : (n_unknowns,) array
    b : (n_rows,) array
    layout : UnknownLayout

    Returns
    -------
    maps : list of (H, W) float32
        ``Lambda_res`` per main camera, 0 where invisible.
    relative_residual : float
        ``Lambda_rel``.
    """
    r, rel = normal_residual(A, np.asarray(x, dtype=np.float64), np.asarray(b, dtype=np.float64))
    scaled = np.abs(r) / rel if rel > 0 else np.zeros_like(r)
    return layout.to_maps(scaled), rel
