"""The normal equations of the whole system, summed from the cameras' blocks, thesis (3.19).

The depth task's reduction: :func:`normal_system` adds the equations tasks'
:class:`workers.depth.normal.NormalBlock` s into one :class:`NormalSystem`,
``N x = A^T b``, whose product ``N x`` the solver
(:func:`workers.depth.solver.solve_normal`) and the residual (3.25) use.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp

from depfusion.workers.depth import _normal_kernels as nk
from depfusion.workers.depth._reduction_kernels import merge_rows
from depfusion.workers.depth.normal import csr_view, triangle

__all__ = ["NormalSystem", "normal_system", "MIN_THREADED_NNZ"]

#: Fewer stored entries than this: one thread (a thread hand-off costs more than the product).
MIN_THREADED_NNZ = 1_000_000

_EXECUTORS = {}


def _executor(threads):
    """A shared thread pool of ``threads`` workers (created on first use)."""
    key = (os.getpid(), threads)  # a forked child does not inherit the pool's threads
    ex = _EXECUTORS.get(key)
    if ex is None:
        ex = _EXECUTORS[key] = ThreadPoolExecutor(threads, thread_name_prefix="depfusion-matvec")
    return ex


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
        B = csr_view(M.data[a:b], M.indices[a:b], M.indptr[r0:r1 + 1] - a, (r1 - r0, M.shape[1]),
                     sorted_indices=bool(M.has_sorted_indices))  # views: no copy of P
        bands.append((r0, r1, B))
    return bands


class NormalSystem:
    """The normal equations ``N x = A^T b`` (3.19) of the whole system, summed from blocks.

    ``N`` over the pixel unknowns is one CSR matrix (the blocks' entries
    summed, rows sorted). Build with :func:`normal_system`.

    Attributes
    ----------
    layout : UnknownLayout
    pixel : (n_unknowns, n_unknowns) scipy.sparse.csr_matrix
        ``N``.
    rhs : (n_unknowns,) ndarray
        ``A^T b``.
    diagonal : (n_unknowns,) ndarray
        Diagonal of ``N``.
    n_rows : int
        Equations summed.
    """

    def __init__(self, layout, pixel, rhs, diagonal, n_rows, *, threads=1):
        self.layout = layout
        self.pixel = pixel
        self.rhs = rhs
        self.diagonal = diagonal
        self.n_rows = int(n_rows)
        self.shape = (layout.n_unknowns, layout.n_unknowns)
        self.threads = max(1, int(threads))
        self._bands = _row_bands(pixel, self.threads)
        self._last_residual = None  # (x copy, r, rel) of the last :meth:`residual`

    @property
    def nnz(self) -> int:
        """Stored entries of ``N``."""
        return int(self.pixel.nnz)

    def matvec(self, x):
        """``N @ x`` for (n_unknowns,) ``x``, split over ``threads`` row bands."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        y = np.empty(self.shape[0])
        if len(self._bands) > 1:  # scipy's CSR product releases the GIL
            def band(k):
                r0, r1, M = self._bands[k]
                y[r0:r1] = M @ x
            list(_executor(len(self._bands)).map(band, range(len(self._bands))))
        else:
            y[:] = self.pixel @ x
        return y

    __matmul__ = matvec

    def residual(self, x):
        """``A^T (A x - b) = N x - A^T b`` and ``||.|| / ||A^T b||`` (3.25).

        The last result is kept (with a copy of ``x``): the solver's closing
        residual and the residual map (:func:`workers.depth.results.normal_residual_map`)
        of the same ``x`` cost one product, not two. Returns a new ``r`` each call.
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


def _canonical(M):
    """``M`` as CSR with sorted indices and no duplicates (a copy only when it is not)."""
    if not (sp.issparse(M) and M.format == "csr"):  # (re-wrapping a CSR would prune, i.e. copy, its views)
        M = sp.csr_matrix(M)
    if not M.has_canonical_format:
        M = M.copy()
        M.sum_duplicates()
    return M


def _band_rows(parts, k, n_k):
    """The row slices that camera ``k``'s band of rows takes from ``parts`` (see :func:`_sum_bands`)."""
    band = []
    for part in parts:
        if part is None:
            continue
        M, rows, cmap = part
        for kk, lo in rows:
            if kk == k:
                band.append((M.data, M.indices, M.indptr[lo : lo + n_k + 1], cmap))
    return band


def _sum_bands(parts, offsets, n_cols, *, release=False, upper=False):
    """Sum of canonical CSR blocks embedded by monotone row/column maps, one camera band at a time.

    ``parts``: ``(M, [(camera k, local row offset), ...], col_map)`` where
    camera ``k``'s rows ``offsets[k]:offsets[k + 1]`` of the sum are rows
    ``lo : lo + n_k`` of ``M`` and ``col_map`` (increasing) maps ``M``'s
    columns. Each band of the result is the sorted merge of the blocks' row
    slices (as scipy's canonical CSR addition;
    :func:`workers.depth._reduction_kernels.merge_rows`), written straight into
    one preallocated CSR. With ``release`` the list ``parts`` is emptied,
    each part as soon as its last band is summed (so that it can be freed).
    With ``upper`` the parts are upper triangles (so is their sum, the maps
    being increasing), and the sum is mirrored in place into the whole
    symmetric matrix (:func:`workers.depth._normal_kernels.mirror`). Returns
    the canonical (sorted, no duplicates) CSR sum.
    """
    last_band = [max((kk for kk, _ in rows), default=-1) for _, rows, _ in parts]
    n_rows = int(offsets[-1])
    bound = sum(int(M.nnz) for M, _, _ in parts)  # nnz of the sum <= this
    if upper:  # room for the mirrored lower triangle
        bound *= 2
    idx_dtype = np.int32 if max(bound, n_cols) < 2**31 - 1 else np.int64
    # allocated at the bound, written band by band: pages past the final nnz are never touched (no RSS);
    # without transparent huge pages, whose first touch can stall (depfusion.workers.depth._normal_kernels.empty)
    data = nk.empty(bound, np.float64)
    indices = nk.empty(bound, idx_dtype)
    indptr = np.empty(n_rows + 1, idx_dtype)
    indptr[0] = 0
    e0 = 0
    for k in range(len(offsets) - 1):
        r0, n_k = int(offsets[k]), int(offsets[k + 1]) - int(offsets[k])
        band = _band_rows(parts, k, n_k)
        e0 = merge_rows(band, n_k, data, indices, indptr, r0, e0)
        del band
        if release:
            for i, kk in enumerate(last_band):
                if kk <= k:
                    parts[i] = None
    if upper:
        full, e0 = nk.mirror(indptr, indices, data, n_cols)
        indptr = full.astype(idx_dtype) if idx_dtype != np.int64 else full
    data, indices = data[:e0], indices[:e0]
    out = csr_view(data, indices, indptr, (n_rows, n_cols), sorted_indices=True)
    out.has_canonical_format = True
    return out


def _embedding(nb, layout, pdtype):
    """Where block ``nb`` goes in ``layout``: its ``[(camera, local row offset)]`` and its column map."""
    pmap, rows, order = [], [], []
    lo = 0
    for k, cam in enumerate(nb.cameras):
        ci = layout.camera_index(cam)
        o0, o1 = int(layout.pixel_offsets[ci]), int(layout.pixel_offsets[ci + 1])
        if o1 - o0 != nb.pixel_counts[k]:
            raise ValueError(f"normal_system: block has {nb.pixel_counts[k]} pixels of camera {cam!r}, "
                             f"the layout {o1 - o0} (built from other visibility maps?)")
        pmap.append(np.arange(o0, o1, dtype=pdtype))
        rows.append((ci, lo))
        order.append(ci)
        lo += o1 - o0
    if order != sorted(order):
        raise ValueError(f"normal_system: block cameras {nb.cameras!r} are not in system order")
    return rows, (np.concatenate(pmap) if pmap else np.zeros(0, pdtype))


def normal_system(normal_blocks, layout, *, threads=1, consume=False):
    """Sum :class:`workers.depth.normal.NormalBlock` s into the :class:`NormalSystem` (3.19).

    Parameters
    ----------
    normal_blocks : iterable of NormalBlock
        Their cameras must be main cameras of ``layout`` with the same visible
        pixel counts (the same visibility maps).
    layout : UnknownLayout
        Layout of the whole system.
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
    n = layout.n_pixels
    rhs = np.zeros(n)
    parts = []
    n_rows = 0
    pdtype = np.int32 if n < 2**31 - 1 else np.int64
    for nb in nblocks:
        rows, pmap = _embedding(nb, layout, pdtype)
        parts.append((_canonical(nb.pixel) if nb.upper or not upper else triangle(_canonical(nb.pixel)), rows, pmap))
        rhs[pmap] += nb.rhs_pixel
        n_rows += nb.n_rows
    nb = None
    if consume:
        nblocks.clear()
    pixel = _sum_bands(parts, layout.pixel_offsets, n, release=consume, upper=upper)  # sorted: products 2x faster
    del parts
    diagonal = np.zeros(n)
    diagonal[:] = pixel.diagonal()
    return NormalSystem(layout, pixel, rhs, diagonal, n_rows, threads=threads)
