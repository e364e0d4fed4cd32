"""Benchmark of the depth system (thesis 3.5, 3.9) at thesis scale.

Synthetic case: 4 main cameras (1100 x 850 at scale 1) and 2 supporting
cameras on a ring, looking at a smooth bumpy height field; ~40 % of each main
image sees the surface (~1.5M visible pixels at scale 1). Every visible pixel
of a main camera gives one correspondence per pair it is in (4 main-main
pairs, 4 main-supporting pairs: ~3M correspondences at scale 1): the ray
through a jittered point of the pixel hits the surface, plus Gaussian noise.

Each scale runs in a child process so that its peak RSS
(``resource.getrusage``) is its own. Build = the kernels ``surface_equations``
+ ``projective_equations`` + ``assemble`` (scene synthesis is not counted);
solve = :func:`workers.depth.solve` (SSOR-CG) warm-started from the true
depths plus noise, the centres constant.

    .venv/bin/python benchmarks/solver.py                      # all scales
    .venv/bin/python benchmarks/solver.py --scales 0.25 0.5 1

The last line is ``solve_s=<float> build_s=<float> peak_rss_mb=<float>`` at
scale 1 (when scale 1 is run).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np

from depfusion.workers import depth as ds
from depfusion.workers.geometry import project


def height(x, y):
    return 0.12 * np.sin(2.1 * x) * np.cos(1.7 * y) + 0.06 * np.cos(3.3 * x + 1.1 * y)


def look_at(C, target):
    z = target - C
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.vstack([x, np.cross(z, x), z])


def make_camera(cid, C, W, H):
    f = 0.93 * W  # ~40 % of the image on the surface square
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    return SimpleNamespace(id=cid, K=K, R=look_at(np.asarray(C, float), np.zeros(3)), C=np.asarray(C, float), width=W, height=H)


def intersect(cam, u, v):
    """Depth (z in camera) where pixel rays (u, v) hit the height field; NaN outside the square."""
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(cam.K).T @ cam.R  # cam-z = 1
    t = (0.0 - cam.C[2]) / rays[..., 2]
    for _ in range(8):
        P = cam.C + t[..., None] * rays
        t = (height(P[..., 0], P[..., 1]) - cam.C[2]) / rays[..., 2]
    P = cam.C + t[..., None] * rays
    inside = (np.abs(P[..., 0]) <= 1.5) & (np.abs(P[..., 1]) <= 1.5)
    return np.where(inside, t, np.nan), P


def pixel_index(cam, X):
    x, d = project(cam.K, cam.R, cam.C, X)
    u = np.rint(x[:, 0])
    v = np.rint(x[:, 1])
    ok = (d > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return np.where(ok, u + v * cam.width, -1).astype(np.int64)


def make_case(scale, seed=0, noise=0.002):
    rng = np.random.default_rng(seed)
    W, H = int(round(1100 * np.sqrt(scale))), int(round(850 * np.sqrt(scale)))
    ring = [(4.0 * np.cos(a), 4.0 * np.sin(a) * 0.6, -3.2) for a in np.radians([200, 250, 290, 340])]
    mains = [make_camera(f"m{k}", C, W, H) for k, C in enumerate(ring)]
    sups = [make_camera("s0", (0.0, -2.5, -3.6), W, H), make_camera("s1", (0.0, 2.5, -3.6), W, H)]
    pairs = [(0, 1, True), (1, 2, True), (2, 3, True), (3, 0, True), (0, 0, False), (1, 0, False), (2, 1, False), (3, 1, False)]
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    truth, footprint = [], []
    for cam in mains:
        d, _ = intersect(cam, uu, vv)
        truth.append(np.nan_to_num(d, nan=0.0))
        footprint.append(np.isfinite(d))
    corr = []
    for i, j, main in pairs:
        ci = mains[i]
        cj = mains[j] if main else sups[j]
        vs, us = np.nonzero(footprint[i])
        us = us + rng.uniform(-0.5, 0.5, us.size)
        vs = vs + rng.uniform(-0.5, 0.5, vs.size)
        _, P = intersect(ci, us, vs)
        X = P + rng.normal(0, noise, P.shape)
        pi, pj = pixel_index(ci, X), pixel_index(cj, X)
        ok = (pi >= 0) & (pj >= 0)
        corr.append((i, j, main, X[ok], pi[ok], pj[ok]))
    vis = []
    for k in range(len(mains)):
        v = footprint[k].astype(np.uint8)
        flat = v.reshape(-1)
        for i, j, main, X, pi, pj in corr:
            if i == k:
                flat[pi] = 2
            if main and j == k:
                flat[pj] = 2
        v[~footprint[k]] = 0
        vis.append(v)
    contrast = [np.clip(0.5 + 0.4 * np.sin(uu / 37.0) * np.cos(vv / 23.0), 0, 1) for _ in mains]
    x0_depths = [t + rng.normal(0, 0.01, t.shape) * (t > 0) for t in truth]
    return SimpleNamespace(mains=mains, sups=sups, corr=corr, vis=vis, contrast=contrast, truth=truth, x0=x0_depths, W=W, H=H)


def build(case):
    blocks = []
    for cam, v, c in zip(case.mains, case.vis, case.contrast):
        blk, _ = ds.surface_equations(v, c, camera=cam.id)
        blocks.append(blk)
    for i, j, main, X, pi, pj in case.corr:
        cj = case.mains[j] if main else case.sups[j]
        vj = case.vis[j] if main else None
        blocks.append(ds.projective_equations(case.mains[i], cj, X, pi, pj, case.vis[i], vj, j_is_main=main))
    layout = ds.UnknownLayout.from_visibility([c.id for c in case.mains], case.vis, [c.C for c in case.mains])
    A, b = ds.assemble(blocks, layout)
    return A, b, layout


def child(scale, maxiter):
    case = make_case(scale)
    n_corr = sum(len(c[3]) for c in case.corr)
    t0 = time.perf_counter()
    A, b, layout = build(case)
    build_s = time.perf_counter() - t0
    x0 = ds.initial_vector(layout, case.x0)
    del case.x0
    x, info = ds.solve(A, b, x0, maxiter=maxiter, check=False)
    sol = ds.unpack(x, layout)
    err = np.concatenate([np.abs(d - t)[v > 0] for d, t, v in zip(sol.depths, case.truth, case.vis)])
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out = dict(scale=scale, method=info["method"], visible=layout.n_pixels, correspondences=n_corr,
               rows=A.shape[0], nnz=A.nnz, build_s=build_s, solve_s=info["seconds"],
               iterations=info["iterations"], residual=info["relative_residual"],
               initial_residual=info["initial_relative_residual"], converged=info["converged"],
               median_depth_err=float(np.median(err)), peak_rss_mb=rss)
    print(json.dumps(out))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0])
    ap.add_argument("--maxiter", type=int, default=3000)
    ap.add_argument("--timeout", type=float, default=900)
    ap.add_argument("--child", type=float, metavar="SCALE", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        child(args.child, args.maxiter)
        return
    rows = []
    print(f"{'scale':>5} {'visible':>9} {'corr':>9} {'nnz':>10} {'build_s':>8} {'solve_s':>8} "
          f"{'iters':>6} {'residual':>9} {'med_err':>9} {'rss_mb':>8}")
    for scale in args.scales:
        cmd = [sys.executable, __file__, "--child", str(scale), "--maxiter", str(args.maxiter)]
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
        except subprocess.TimeoutExpired:
            print(f"{scale:>5}  timed out after {args.timeout:.0f} s", flush=True)
            continue
        if res.returncode != 0:
            print(f"{scale:>5}  failed: {res.stderr.strip().splitlines()[-1:]}", flush=True)
            continue
        r = json.loads(res.stdout.strip().splitlines()[-1])
        rows.append(r)
        print(f"{scale:>5} {r['visible']:>9} {r['correspondences']:>9} {r['nnz']:>10} "
              f"{r['build_s']:>8.2f} {r['solve_s']:>8.2f} {r['iterations']:>6} {r['residual']:>9.2e} "
              f"{r['median_depth_err']:>9.2e} {r['peak_rss_mb']:>8.0f}", flush=True)
    one = [r for r in rows if r["scale"] == 1.0]
    if one:
        r = one[0]
        print(f"solve_s={r['solve_s']:.3f} build_s={r['build_s']:.3f} peak_rss_mb={r['peak_rss_mb']:.1f}")


if __name__ == "__main__":
    main()
