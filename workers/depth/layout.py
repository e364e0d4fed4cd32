"""The unknowns of the depth system and their order, eq. (3.16) (thesis 3.5).

For each main camera, in the order of ``camera_ids``, its visible pixels
(``v >= 1``) tile by tile (:data:`UNKNOWN_TILE`). The centres are constants
of the system (3.5.5: they are resected after the solve, :mod:`workers.centres`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

__all__ = ["UNKNOWN_TILE", "UnknownLayout", "initial_vector"]

#: Side in pixels of the square tiles in whose order a camera's unknowns are numbered
#: (tiles row by row, each tile row-major; 1 is plain row-major order). The order does not
#: change the system, only how its products and sweeps walk memory. A main-main
#: correspondence couples a pixel to a 4 x 4 neighbourhood in the other camera; with tiles,
#: the rows of one tile reach into a few tiles of that camera. On the thesis-scale system a
#: product with P (one thread) takes 44 ms instead of 68 ms in row-major order, and SSOR-CG
#: needs the same iterations (16 x 16 tiles: the same; 32 x 32: 8% more).
UNKNOWN_TILE = 8


@dataclass(frozen=True)
class UnknownLayout:
    """Map (main camera, pixel) -> column of the system, eq. (3.16).

    Columns ``pixel_offsets[k] : pixel_offsets[k + 1]`` are the visible pixels
    of main camera ``k`` in tile order (``tile`` x ``tile`` squares row by row,
    each row-major; ``tile=1``: row-major order). The centres ``centres`` are
    constants of the system and have no column.

    Build it with :meth:`from_visibility`.
    """

    camera_ids: tuple
    shapes: tuple  # ((H, W), ...)
    pixel_offsets: np.ndarray = field(repr=False)  # (n_main + 1,) int64
    index_maps: tuple = field(repr=False)  # per camera (H * W,) column or -1
    centres: np.ndarray = field(repr=False)  # (n_main, 3) current centres
    tile: int = UNKNOWN_TILE

    @classmethod
    def from_visibility(cls, camera_ids, visibilities, centres, *, tile=UNKNOWN_TILE):
        """Layout from the visibility maps of the main cameras.

        Parameters
        ----------
        camera_ids : sequence of hashable
            Main camera ids, in system order.
        visibilities : sequence of (H, W) int arrays
            Visibility ``v`` per main camera; pixels with ``v >= 1`` are unknowns.
        centres : (n_main, 3) array_like
            Current centres ``C`` of the main cameras (constants of the system).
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
        dtype = np.int32 if int(offsets[-1]) < 2**31 - 1 else np.int64
        maps = []
        for k, vis in enumerate(visibilities):
            m = np.full(vis.size, -1, dtype=dtype)
            m[_tile_order(np.asarray(vis) >= 1, int(tile))] = np.arange(offsets[k], offsets[k + 1], dtype=dtype)
            maps.append(m)
        return cls(camera_ids, tuple(shapes), offsets, tuple(maps), centres.copy(), int(tile))

    @property
    def n_cameras(self) -> int:
        return len(self.camera_ids)

    @property
    def n_pixels(self) -> int:
        """Number of depth unknowns (visible pixels of all main cameras)."""
        return int(self.pixel_offsets[-1])

    @property
    def n_unknowns(self) -> int:
        """Columns of the system: the depth unknowns (:attr:`n_pixels`)."""
        return self.n_pixels

    def camera_index(self, camera_id) -> int:
        try:
            return self.camera_ids.index(camera_id)
        except ValueError:
            raise ValueError(f"camera {camera_id!r} is not a main camera of the layout") from None

    def tile_rows(self):
        """First column of every camera's tile rows (``tile`` pixel rows each), increasing (int64).

        A tile row's unknowns are consecutive columns and couple within the
        camera only to the tile rows next to it: the stripes of the sweeps'
        wavefront (:class:`workers.depth._ssor.SSORTriangles`).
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


def initial_vector(layout, depths):
    """Warm start ``x0`` (3.5.4): the current depth maps at the pixel unknowns.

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
    return x0
