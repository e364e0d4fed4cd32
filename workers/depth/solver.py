"""Solving the depth system, thesis 3.5.4: CG on the normal equations (3.19) with an SSOR preconditioner.

:func:`solve_normal` solves a :class:`workers.depth.reduction.NormalSystem`
(what the depth task sums), :func:`solve` the least-squares problem ``min
||A x - b||`` of explicit rows. Both run :func:`_pcg_sgs`: Eisenstat's
SSOR-CG (symmetric Gauss-Seidel, omega = 1) with the compiled triangular
solves of :mod:`workers.depth._ssor`, warm-started, until the relative
residual ``||A^T (A x - b)|| / ||A^T b||`` (3.25) reaches the tolerance.
"""

from __future__ import annotations

import logging
import time
import warnings

import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from depfusion.workers.depth._ssor import SSORTriangles

log = logging.getLogger(__name__)

__all__ = ["METHOD", "solve", "solve_normal", "normal_residual"]

#: The solver's name in its receipt: CG on ``A^T A`` with a symmetric Gauss-Seidel (SSOR) preconditioner.
METHOD = "cg_sgs"


def normal_residual(A, x, b, *, Atb=None):
    """Residual of the normal equations (3.19): ``r = A^T (A x - b)`` and ``||r|| / ||A^T b||``."""
    r = A.T @ (A @ x - b)
    if Atb is None:
        Atb = A.T @ b
    nb = float(np.linalg.norm(Atb))
    rel = float(np.linalg.norm(r)) / nb if nb > 0 else float(np.linalg.norm(r))
    return r, rel


def _solve_info(iterations, rel, init_rel, seconds, tol) -> dict:
    """The solver's receipt: method, iterations, relative residuals, the tolerance, seconds, converged."""
    return {
        "method": METHOD,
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
        f"{info['relative_residual']:.3g} after {info['iterations']} iterations. Increase maxiter, "
        f"or check the system for unknowns without data "
        f"(regions of interpolated pixels far from any correspondence).",
        RuntimeWarning,
        stacklevel=3,
    )


class _SweepPace:
    """How many threads CG's next iteration sweeps with: 1 or ``threads`` (the results do not change).

    The wavefront needs a core for each of its threads: when something else
    runs on one (another worker, I/O in the same task), a thread waits for
    the other and two threads are slower than one (with one busy process
    beside the solve: 15.0 s against 8.7 s). So every ``probe_every``-th
    iteration runs with the other count, and that count is kept when it beat
    the median of the last iterations with the current one by 20%
    (``margin``: a host's own noise reaches 10%; a busy core makes the
    wavefront 1.7x slower).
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


def _cg_pass(tri, pace, res, target, maxiter, it, check_every, work):
    """One run of Eisenstat's SSOR-CG from the residual ``res`` (see :func:`_pcg_sgs`).

    ``work`` = the vectors ``p, t, u, q, w`` (the loop allocates nothing).
    Returns ``y`` (``dx = (D + U)^-1 y``), the iteration count so far and
    whether CG broke down (``p . q <= 0``).
    """
    p, t, u, q, w = work
    rb = tri.lower_solve(res)
    y = np.zeros_like(res)
    z = tri.diagonal_product(rb)
    rz = float(rb @ z)
    beta = 0.0
    p.fill(0.0)
    ratio, checked = None, it  # ||r|| / ||r_B||_D at the last check: predicts when the next can succeed
    while it < maxiter and rz > 0:
        tri.active_threads = count = pace.choose(it)
        started = time.perf_counter()
        pq = tri.cg_direction(z, beta, p, t, u, q)  # p = z + beta p, q = B p
        pace.record(count, time.perf_counter() - started)
        if not pq > 0:
            return y, it, True
        alpha = rz / pq
        rz_new = tri.cg_update(alpha, p, q, y, rb, z)  # y += alpha p, rb -= alpha q, z = D rb
        it += 1
        if it % check_every == 0 and (ratio is None or it - checked >= 8 * check_every
                                      or ratio * np.sqrt(max(rz_new, 0.0)) <= 4.0 * target):
            true = float(np.linalg.norm(tri.lower_product(rb, w)))  # ||(D + L) r_B||, half a pass
            if true <= target:
                break
            ratio, checked = true / max(np.sqrt(max(rz_new, 0.0)), 1e-300), it
        beta = rz_new / rz
        rz = rz_new
    return y, it, False


def _pcg_sgs(M, r, target, maxiter, *, matvec=None, stripes=None, threads=1, sweep_dtype=np.float64,
             check_every=4, stats=None):
    """CG for ``M dx = r`` preconditioned by symmetric Gauss-Seidel, until ``||r - M dx|| <= target``.

    ``M = L + D + U`` symmetric positive (semi-)definite CSR
    (:class:`workers.depth._ssor.SSORTriangles`). The preconditioner is SSOR
    with ``omega = 1``, ``(D + L) D^-1 (D + U)``; Eisenstat's trick runs CG on
    ``B = (D + L)^-1 M (D + U)^-1`` (preconditioner ``D``), whose product
    ``B p = t + (D + L)^-1 (p - D t)``, ``t = (D + U)^-1 p``, takes two
    triangular solves, one pass over ``M`` in all, instead of a product and
    two Gauss-Seidel sweeps. Each iteration is two compiled passes over the
    rows (:meth:`SSORTriangles.cg_direction`: the new direction with the
    backward solve, then the forward solve and ``p . q``) and one over the
    vectors (:meth:`SSORTriangles.cg_update`). The residual of the original
    system is ``(D + L) r_B``, half a pass to form: it is checked every
    ``check_every`` iterations once the ratio ``||(D + L) r_B|| / ||r_B||_D``
    of the last check (``||r_B||_D`` is CG's own) predicts a residual within
    4x the target, else every ``8 check_every`` iterations; CG stops only on
    a checked residual, and restarts from the true residual if rounding let
    the two drift apart.

    ``stripes`` and ``threads`` share each sweep out among threads as a
    wavefront (:class:`workers.depth._ssor.SSORTriangles`): the same SSOR,
    results independent of ``threads``; when two threads turn out slower
    than one (a busy core), the iterations sweep on one (:class:`_SweepPace`).
    numpy's BLAS runs on one thread meanwhile (its idle threads spin and
    take the sweeps' cores). ``stats``, a dict, receives the iterations per
    thread count (``sweep_threads``) and their median milliseconds in the
    sweeps (``sweep_ms``).

    With ``sweep_dtype=np.float32`` the sweeps read single-precision values
    (they are bound by memory traffic: 8 instead of 12 bytes an entry, 15 to
    25% faster): CG then solves for that rounded matrix, and the true
    residual, in double precision, decides (a restart corrects the difference).

    Unknowns whose row of ``M`` is empty must have ``r = 0``; they stay 0.
    ``matvec`` (default ``M @``) is the product used for the true residual.

    Returns ``dx`` and the number of iterations.
    """
    if matvec is None:
        matvec = M.__matmul__
    n = r.shape[0]
    work = tuple(np.empty(n) for _ in range(5))  # (scale 1: 18.6 MB a vector)
    dx = np.zeros_like(r)
    res = r.copy()
    it = 0
    tri = SSORTriangles(M, stripes=stripes, threads=threads, sweep_dtype=sweep_dtype)
    pace = _SweepPace(tri.threads)
    limits = threadpool_limits(1, user_api="blas")
    try:
        for _restart in range(4):
            y, it, done = _cg_pass(tri, pace, res, target, maxiter, it, check_every, work)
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


def _check_solve_arguments(tol, maxiter, n):
    if not 0 < tol < 1:
        raise ValueError(f"tol must be in (0, 1), got {tol!r}")
    return max(1000, n // 100) if maxiter is None else maxiter


def _start(x0, n, what):
    x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=np.float64).reshape(-1).copy()
    if x0.shape[0] != n:
        raise ValueError(f"x0 must have {n} entries ({what}), got {x0.shape[0]}")
    return x0


def solve_normal(system, x0=None, *, tol=1e-6, maxiter=None, check=True, sweep_threads=1):
    """Solve a :class:`workers.depth.reduction.NormalSystem`, thesis 3.5.4 (as :func:`solve`, no rows needed).

    Same stopping measure ``||N x - A^T b|| / ||A^T b||`` (3.25), warm start,
    empty unknowns (zero diagonal) kept at ``x0``: Eisenstat's SSOR-CG on
    ``N`` (:func:`_pcg_sgs`), the sweeps reading ``N`` in single precision
    and shared by ``sweep_threads`` threads as a wavefront over the cameras'
    tile rows (:meth:`workers.depth.layout.UnknownLayout.tile_rows`).

    Parameters
    ----------
    system : NormalSystem
    x0 : (n_unknowns,) array_like, optional
        Warm start (default 0).
    tol, maxiter, check
        As :func:`solve`.
    sweep_threads : int, optional
        Threads that share each sweep (``FusionOptions.num_sweep_threads``).
        Results do not depend on it; ``system.threads`` is for the products only.

    Returns
    -------
    x : (n_unknowns,) ndarray
    info : dict
        As :func:`solve`, and ``sweep_threads``, the CG iterations per thread
        count of the sweeps, and ``sweep_ms``, their median milliseconds in the sweeps.
    """
    if not (isinstance(sweep_threads, (int, np.integer)) and sweep_threads >= 1):
        raise ValueError(f"sweep_threads must be an integer >= 1, got {sweep_threads!r}")
    n = system.shape[0]
    maxiter = _check_solve_arguments(tol, maxiter, n)
    x0 = _start(x0, n, "unknowns")
    t0 = time.perf_counter()
    nb = float(np.linalg.norm(system.rhs)) or 1.0
    r0 = system.rhs - system.matvec(x0)
    init_rel = float(np.linalg.norm(r0)) / nb
    empty = system.diagonal == 0
    iterations = 0
    extra = {}
    if init_rel <= tol:
        x = x0
    else:
        r0[empty] = 0.0
        dx, iterations = _pcg_sgs(system.pixel, r0, tol * nb, maxiter, matvec=system.matvec,
                                  stripes=system.layout.tile_rows(), threads=int(sweep_threads),
                                  sweep_dtype=np.float32, stats=extra)
        dx[empty] = 0.0
        x = x0 + dx
    _, rel = system.residual(x)
    seconds = time.perf_counter() - t0
    info = {**_solve_info(iterations, rel, init_rel, seconds, tol), **extra}
    log.info("depth solve %s (normal blocks): %d iterations, relative residual %.3g (%.2f s)",
             METHOD, iterations, rel, seconds)
    if check and not info["converged"]:
        _warn_not_converged(info, tol)
    return x, info


def solve(A, b, x0=None, *, tol=1e-6, maxiter=None, check=True):
    """Least-squares solution of ``A x = b`` via the normal equations (3.18)-(3.19).

    Warm-started from ``x0`` (previous depths; 3.5.4). The stopping measure
    is the relative residual of the normal equations, ``||A^T (A x - b)|| /
    ||A^T b||`` (eq. (3.25) with ``A`` and ``B`` of (3.19)), to reach ``tol``
    (3.9.1: 1e-6). Eisenstat's SSOR-CG on ``A^T A`` (:func:`_pcg_sgs`).

    Unknowns that appear in no row (empty columns) keep their ``x0`` value,
    and so do directions the system does not determine (e.g. a region of
    interpolated pixels with no data at all).

    Parameters
    ----------
    A : (n_rows, n) sparse matrix
    b : (n_rows,) array
    x0 : (n,) array, optional
        Warm start (zeros if None).
    tol : float, optional
        Target relative residual.
    maxiter : int, optional
        Iteration limit (default ``max(1000, n // 100)``; the thesis used
        ``200 |T_m|`` QMR iterations, 3.9.1).
    check : bool, optional
        Warn (``RuntimeWarning``, with a remedy) when ``tol`` is not reached.

    Returns
    -------
    x : (n,) ndarray
    info : dict
        ``method`` (:data:`METHOD`), ``iterations``, ``relative_residual``,
        ``tolerance`` (``tol``), ``seconds``, ``converged``,
        ``initial_relative_residual``.
    """
    A = sp.csr_matrix(A)
    n = A.shape[1]
    maxiter = _check_solve_arguments(tol, maxiter, n)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    if b.shape[0] != A.shape[0]:
        raise ValueError(f"b must have {A.shape[0]} entries (rows of A), got {b.shape[0]}")
    x0 = _start(x0, n, "columns of A")
    t0 = time.perf_counter()
    Atb = A.T @ b
    nb = float(np.linalg.norm(Atb)) or 1.0
    r0 = Atb - A.T @ (A @ x0)
    init_rel = float(np.linalg.norm(r0)) / nb
    iterations = 0
    if init_rel <= tol:
        x = x0
    else:
        N = (A.T.tocsr() @ A).tocsr()
        N.eliminate_zeros()
        empty = N.diagonal() == 0
        if empty.any():
            N = N + sp.diags(empty.astype(np.float64))  # empty unknowns: x = x0
        r0[empty] = 0.0
        dx, iterations = _pcg_sgs(N, r0, tol * nb, maxiter)
        dx[empty] = 0.0
        x = x0 + dx
    _, rel = normal_residual(A, x, b, Atb=Atb)
    seconds = time.perf_counter() - t0
    info = _solve_info(iterations, rel, init_rel, seconds, tol)
    log.info("depth solve %s: %d iterations, relative residual %.3g (%.2f s)", METHOD, iterations, rel, seconds)
    if check and not info["converged"]:
        _warn_not_converged(info, tol)
    return x, info
