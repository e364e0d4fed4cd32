"""The explicit sparse system ``A x = b`` of equation blocks, eq. (3.15).

The fusion never builds ``A`` (each equations task reduces its rows to a
normal block, :mod:`workers.depth.normal`); :func:`assemble` is the explicit
form, for :func:`workers.depth.solver.solve` and
:func:`workers.depth.results.residual_map` on rows.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["assemble"]


def _row_buffers(n_rows, nnz, n_cols):
    """Empty CSR arrays for ``n_rows`` rows, ``nnz`` entries and ``n_cols`` columns (int32
    indices when they fit), and the right side: ``indices, data, indptr, b``; ``indptr[0] = 0``."""
    idx_dtype = np.int32 if max(n_cols, nnz) < 2**31 - 1 else np.int64
    indptr = np.empty(n_rows + 1, np.int64)
    indptr[0] = 0
    return np.empty(nnz, idx_dtype), np.empty(nnz, np.float64), indptr, np.empty(n_rows, np.float64)


def _global_columns(blk, layout):
    """The layout columns of every entry of ``blk`` (flat), checked."""
    cols = blk.cols.reshape(-1)
    cams = blk.cams.reshape(-1)
    if cols.size and cols.min() < 0:
        raise ValueError(f"assemble: block {blk.kind!r} has negative pixel indices")
    glob = np.empty(cols.size, np.int64)
    done = np.zeros(cols.size, bool)
    for slot, cam in enumerate(blk.cameras):
        on = cams == slot
        if not on.any():
            continue
        if cam not in layout.camera_ids:
            raise ValueError(f"assemble: block {blk.kind!r} has entries on camera {cam!r}, not a main camera")
        g = layout.index_maps[layout.camera_index(cam)][cols[on]]
        if g.size and g.min() < 0:
            raise ValueError(f"assemble: block {blk.kind!r} refers to invisible pixels of camera {cam!r}")
        glob[on] = g
        done |= on
    if not done.all():
        raise ValueError(f"assemble: block {blk.kind!r} has entries with a camera slot out of range")
    return glob


def assemble(blocks, layout):
    """Offset the blocks into one sparse system ``A x = b``, eq. (3.15).

    Pixel entries map through ``layout`` (an entry on a pixel that is not an
    unknown is an error). Vectorised: one pass per block and camera, no loop
    over rows.

    Parameters
    ----------
    blocks : sequence of EquationBlock
    layout : UnknownLayout

    Returns
    -------
    A : (n_rows, n_unknowns) scipy.sparse.csr_matrix
        Explicit zeros (padding of lower-order surface rows) dropped.
    b : (n_rows,) ndarray
    """
    blocks = [blk for blk in blocks if blk.n_rows]
    n_rows = sum(blk.n_rows for blk in blocks)
    nnz = sum(blk.vals.size for blk in blocks)
    indices, data, indptr, b = _row_buffers(n_rows, nnz, layout.n_unknowns)
    r0 = e0 = 0
    for blk in blocks:
        n, k = blk.vals.shape
        indices[e0 : e0 + n * k] = _global_columns(blk, layout)
        data[e0 : e0 + n * k] = blk.vals.reshape(-1)
        indptr[r0 + 1 : r0 + n + 1] = e0 + k * np.arange(1, n + 1)
        b[r0 : r0 + n] = blk.rhs
        r0 += n
        e0 += n * k
    if indices.dtype == np.int32:
        indptr = indptr.astype(np.int32)
    A = sp.csr_matrix((data, indices, indptr), shape=(n_rows, layout.n_unknowns))
    A.eliminate_zeros()  # padding of lower-order surface rows
    return A, b
