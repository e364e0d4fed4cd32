"""Normal-equation blocks of equation rows, thesis (3.18)-(3.19).

Each equations task reduces its rows to a :class:`NormalBlock` (``A_B^T
A_B``, ``A_B^T b_B`` over the cameras they touch) with :func:`normal_block`;
the depth task sums them (:func:`workers.depth.reduction.normal_system`).
The product is compiled (:mod:`workers.depth._normal_kernels`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from depfusion.workers.depth import _normal_kernels as nk

__all__ = ["NormalBlock", "normal_block"]


@dataclass(frozen=True)
class NormalBlock:
    """Normal-equation contribution ``A_B^T A_B``, ``A_B^T b_B`` of some rows, in a local space.

    The columns of the rows ``A_B`` are the depth unknowns of the cameras
    ``cameras`` (camera-local visible pixels in the order of
    :class:`workers.depth.layout.UnknownLayout`, the cameras one after the other).

    Build with :func:`normal_block`; sum with :func:`workers.depth.reduction.normal_system`.

    Attributes
    ----------
    cameras : tuple
        Main camera ids of the local space, in system order.
    pixel_counts : tuple of int
        Visible pixels per camera (checked against the global layout).
    pixel : (n, n) scipy.sparse.csr_matrix
        ``A_B^T A_B``; ``n = sum(pixel_counts)``.
    rhs_pixel : (n,) ndarray
        ``A_B^T b_B``.
    n_rows : int
        Rows summed.
    upper : bool
        ``pixel`` is only the upper triangle of ``A_B^T A_B`` (with the diagonal).
    """

    cameras: tuple
    pixel_counts: tuple
    pixel: sp.csr_matrix = field(repr=False)
    rhs_pixel: np.ndarray = field(repr=False)
    n_rows: int = 0
    upper: bool = False  # ``pixel`` holds the upper triangle only (columns >= row)

    @property
    def nbytes(self) -> int:
        m = self.pixel
        return int(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes + self.rhs_pixel.nbytes)


def csr_view(data, indices, indptr, shape, *, sorted_indices=False):
    """CSR matrix on the given arrays, without copying them.

    scipy's constructor copies index and data arrays that are views of less
    than half of a larger array (``prune``); row bands of one big matrix are.
    """
    M = sp.csr_matrix(shape, dtype=data.dtype)
    M.data, M.indices, M.indptr = data, indices, indptr
    if sorted_indices:
        M.has_sorted_indices = True
    return M


def triangle(M):
    """The upper triangle (with the diagonal) of a canonical CSR, canonical."""
    U = sp.triu(M, format="csr")
    U.sort_indices()
    return U


def _block_cameras(blk, layout):
    """Per camera slot of ``blk``, the layout's index of that camera (0 for unused slots), checked."""
    lo_s, hi_s = int(blk.cams.min()), int(blk.cams.max())  # (np.unique of all entries is slower)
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
    return slots, cidx


def _gather_rows(prepared, layout, used, n_rows):
    """The rows of ``prepared`` blocks as row-major sparse arrays ``[rowptr, G, V, b]`` in layout columns."""
    local = {c: k for k, c in enumerate(used)}
    sizes = [layout.index_maps[c].size for c in used]
    moff = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    maps = layout.index_maps[used[0]] if len(used) == 1 else np.concatenate([layout.index_maps[c] for c in used])
    nnz = sum(blk.n_rows * blk.cols.shape[1] for blk, _ in prepared)
    G = nk.empty(nnz, maps.dtype)  # at the bound: the zero entries are left out (untouched pages: no memory)
    V = nk.empty(nnz, np.float64)  # (nk.empty: no transparent huge pages, whose first touch can stall)
    rowptr = nk.empty(n_rows + 1, np.int64)
    rowptr[0] = 0
    b = np.empty(n_rows, np.float64)
    r0 = e0 = 0
    for blk, cidx in prepared:
        nr = blk.n_rows
        pos = np.arange(blk.cols.shape[1])
        lcs = np.array([local.get(int(c), 0) for c in cidx], np.int64)  # slot -> camera of maps
        bad, e0 = nk.block_entries(blk.cols, blk.cams, blk.vals, pos, moff[lcs], np.asarray(sizes, np.int64)[lcs],
                                   maps, G, V, e0, rowptr, r0)
        if bad >= 0:
            cam = blk.cameras[int(blk.cams.reshape(-1)[bad])]
            raise ValueError(f"assemble: block {blk.kind!r} refers to invisible pixels of camera {cam!r}")
        b[r0 : r0 + nr] = np.ascontiguousarray(blk.rhs, np.float64)
        r0 += nr
    return [rowptr, G[:e0], V[:e0], b]


def _pixel_gram(blocks, layout, *, source=None, upper=False):
    """``A^T A`` (canonical CSR) and ``A^T b`` of the rows of ``blocks`` (at least one row), compiled.

    The rows as :func:`workers.depth.assembly.assemble` offsets them (the same
    checks), followed by ``A.T @ A`` (sorted) and ``A.T @ b``, bit-identical
    to scipy's when no row names a pixel twice, else equal to rounding
    (:mod:`workers.depth._normal_kernels`): the entries mapped to layout
    columns in one compiled pass per block (each row's columns sorted), then
    one compiled product (transpose with ``A^T b``, Gustavson's row-by-row
    product for the upper triangle, mirrored in place). With ``source`` (the
    caller's list of the blocks) the blocks are let go before the product,
    and the rows before the mirror. With ``upper`` ``pixel`` is the upper
    triangle only (not mirrored). Returns ``(pixel, rhs_pixel, n_rows)``.
    """
    n_rows = sum(blk.n_rows for blk in blocks)
    n = layout.n_pixels
    used, prepared = [], []  # the layout's cameras that the blocks touch
    for blk in blocks:
        slots, cidx = _block_cameras(blk, layout)
        for slot in slots:
            if cidx[slot] not in used:
                used.append(int(cidx[slot]))
        prepared.append((blk, cidx))
    used.sort()
    rows = _gather_rows(prepared, layout, used, n_rows)
    if source is not None:  # the rows are in `rows` now: let the blocks go before the product
        del blk
        prepared.clear()
        blocks.clear()
        source.clear()
    indptr, indices, data, rhs_pixel = nk.gram_consume(rows, n, upper=upper)  # (empties `rows`)
    if indices.dtype == np.int32 and indptr[-1] < 2**31 - 1:
        indptr = indptr.astype(np.int32)
    pixel = csr_view(data, indices, indptr, (n, n), sorted_indices=True)
    pixel.has_canonical_format = True
    return pixel, rhs_pixel, n_rows


def normal_block(blocks, layout, *, consume=False, upper=False):
    """Normal-equation block :class:`NormalBlock` of equation blocks, thesis (3.18)-(3.19).

    Offsets ``blocks`` into ``layout`` (as :func:`workers.depth.assembly.assemble`,
    with the same checks) and forms ``A^T A`` and ``A^T b`` of those rows
    only. ``layout`` is usually a sub-layout of the system's: the main
    cameras the rows touch, in system order, built from the same visibility
    maps, so one task per camera can form its block and the reduction
    (:func:`workers.depth.reduction.normal_system`) only adds them.

    Parameters
    ----------
    blocks : list of EquationBlock
    layout : UnknownLayout
    consume : bool, optional
        Empty the list ``blocks`` as soon as the rows are copied into the
        product's input, so the blocks can be freed before the product: an
        equations task at thesis scale holds 380 MB of rows. The caller must
        hold no other reference to them for that to help.
    upper : bool, optional
        Keep only the upper triangle of ``A^T A`` (columns >= row, with the
        diagonal: about half the entries; :func:`workers.depth.reduction.normal_system`
        completes the sum). Half the memory, and half the bytes when the
        block travels to the depth task.

    Returns
    -------
    NormalBlock
    """
    source = blocks if consume else None
    blocks = [blk for blk in blocks if blk.n_rows]
    n = layout.n_pixels
    pixel_counts = tuple(int(layout.pixel_offsets[k + 1] - layout.pixel_offsets[k]) for k in range(layout.n_cameras))
    if not blocks:
        if source is not None:
            source.clear()
        return NormalBlock(layout.camera_ids, pixel_counts, sp.csr_matrix((n, n)), np.zeros(n), 0, upper=upper)
    pixel, rhs_pixel, n_rows = _pixel_gram(blocks, layout, source=source, upper=upper)
    return NormalBlock(layout.camera_ids, pixel_counts, pixel, rhs_pixel, n_rows, upper=upper)
