"""Fusion quality against exact ground truth on the synthetic scenes (issue 3 targets).

Per scene (``depfusion synth``, default 320 x 240, 5 cameras on an arc: the 3
middle ones are main, the 2 ends support them) the fusion runs
``--iterations`` iterations and every main camera's depth map is compared
with the true z-depths (:func:`workers.evaluation.depth_quality`), for the
per-pixel mean of 3.3.3 ("mean", iteration 0) and the fused result ("fused",
the last iteration): median relative error, share within 1%, floaters (more
than 5% off, among pixels with a surface in both), coverage (share of the
true surface with a surface within 5%). Values are the mean over the main
cameras (and the range).

With ``--perturb F`` the castle is fused again with its written centres
moved by ``F`` times the mean depth (only the main cameras' by default, so the
exact supporting cameras fix the gauge; ``--perturb-which all`` moves all).
Printed: the mean main-centre error before and after (raw, and after the
similarity transform of all centres that best aligns them to the truth,
Umeyama), and the fused median error of the unperturbed and the perturbed run.

    .venv/bin/python benchmarks/quality.py                       # castle relief vase + perturbed castle

Scenes are cached under ``--workdir``. The last line is
``quality castle_median=.. castle_floaters=.. ... centre_ratio=.. centre_aligned_ratio=..``
with the fused/mean ratios (floaters, median) and the after/before centre
error ratios.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from pathlib import Path

import numpy as np

from depfusion.service.fusion import run_fusion
from depfusion.service.state import read_state
from depfusion.service.synth import make_synthetic
from depfusion.service.ingest import ingest
from depfusion.storage.store import open_store
from depfusion.workers.evaluation import depth_quality
from depfusion.workers.options import FusionOptions

KEYS = ("median", "within", "floaters", "coverage")


def _scene(workdir, name, args, perturb=0.0, which="main"):
    tag = f"{name}_{args.width}x{args.height}_{args.cameras}" + (f"_p{perturb:g}_{which}" if perturb else "")
    root = Path(workdir) / tag
    if not (root / "scene.json").exists():
        cams = None
        if perturb and which == "main":
            cams = [f"cam{i:02d}" for i in range(1, args.cameras - 1)]  # the arc's middle cameras are main
        make_synthetic(name, root, width=args.width, height=args.height, num_cameras=args.cameras,
                       perturb_centres=perturb, perturb_cameras=cams, overwrite=True)
    return root


def _fuse(root, options, workdir, tag):
    store = Path(workdir) / f"{tag}.zarr"
    if store.exists():
        shutil.rmtree(store)
    ingest(root, store)
    t0 = time.perf_counter()
    result = run_fusion(store, options, scheduler=args_scheduler)
    return store, result, time.perf_counter() - t0


def _quality(root, store, result):
    s = open_store(store)
    rows = {"mean": [], "fused": []}
    K = result.iterations
    for c in result.main:
        gt = np.load(root / "gt" / "depth" / f"{c}.npy")
        d0 = read_state(s, 0, c, "depth")
        rows["mean"].append(depth_quality(d0, d0 > 0, gt))
        rows["fused"].append(depth_quality(read_state(s, K, c, "depth"),
                                           read_state(s, K, c, "visibility_discontinuity") >= 1, gt))
    return rows


def _summary(rows):
    return {k: (float(np.mean([r[k] for r in rows])), float(np.min([r[k] for r in rows])),
                float(np.max([r[k] for r in rows]))) for k in KEYS}


def _similarity(src, dst):
    """Umeyama: s, R, t minimising ||s R src + t - dst||."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (a ** 2).sum(1).mean()
    return s, R, md - s * R @ ms


def centre_errors(store, result, root):
    """Mean main-centre error before/after, raw and similarity-aligned, relative to the mean depth."""
    s = open_store(store)
    ids = list(s.camera_ids)
    truth = json.loads((root / "gt" / "cameras_true.json").read_text())
    true = np.array([next(c["C"] for c in truth["cameras"] if c["id"] == i) for i in ids], float)
    info = json.loads((root / "gt" / "info.json").read_text()) if (root / "gt" / "info.json").exists() else {}
    mean_depth = float(info.get("mean_depth", np.linalg.norm(true, axis=1).mean()))
    before = np.stack([c.C for c in s.cameras()])
    after = s.read_array(f"state/it{result.iterations:03d}/centres")
    main = [ids.index(c) for c in result.main]
    out = {}
    for name, C in (("before", before), ("after", after)):
        out[name] = float(np.linalg.norm(C[main] - true[main], axis=1).mean()) / mean_depth
        sc, R, t = _similarity(C, true)
        aligned = sc * C @ R.T + t
        out[name + "_aligned"] = float(np.linalg.norm(aligned[main] - true[main], axis=1).mean()) / mean_depth
    return out


def _fmt(summary):
    return "  ".join(f"{k} {m:.4%} [{lo:.4%}..{hi:.4%}]" if k == "median" else f"{k} {m:.2%} [{lo:.2%}..{hi:.2%}]"
                     for k, (m, lo, hi) in summary.items())


def main(argv=None):
    global args_scheduler
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", nargs="*", default=["castle", "relief", "vase"])
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--cameras", type=int, default=5)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--perturb", type=float, default=0.003, help="centre perturbation (0: skip that run)")
    p.add_argument("--perturb-which", choices=("main", "all"), default="main")
    p.add_argument("--perturb-scene", default="castle")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=JSON", help="a FusionOptions field")
    p.add_argument("--workdir", default="/tmp/depfusion-quality")
    p.add_argument("--scheduler", default="threads")
    a = p.parse_args(argv)
    args_scheduler = a.scheduler
    logging.basicConfig(level=logging.WARNING)
    options = FusionOptions.from_assignments(a.set, num_iterations=a.iterations, min_iterations=a.iterations)
    Path(a.workdir).mkdir(parents=True, exist_ok=True)
    last = {}
    fused_median = {}
    for name in a.scenes:
        root = _scene(a.workdir, name, a)
        store, result, sec = _fuse(root, options, a.workdir, name)
        rows = _quality(root, store, result)
        m, f = _summary(rows["mean"]), _summary(rows["fused"])
        print(f"{name}: {result.iterations} iterations, {sec:.1f} s, main {','.join(result.main)}")
        print(f"  mean : {_fmt(m)}")
        print(f"  fused: {_fmt(f)}")
        ratios = {k: f[k][0] / m[k][0] if m[k][0] else float("nan") for k in ("median", "floaters")}
        print(f"  fused/mean: median {ratios['median']:.3f}  floaters {ratios['floaters']:.3f}  "
              f"within {f['within'][0] - m['within'][0]:+.2%}  coverage {f['coverage'][0] - m['coverage'][0]:+.2%}")
        last[f"{name}_median"] = ratios["median"]
        last[f"{name}_floaters"] = ratios["floaters"]
        fused_median[name] = f["median"][0]
    if a.perturb > 0:
        name = a.perturb_scene
        root = _scene(a.workdir, name, a, a.perturb, a.perturb_which)
        store, result, sec = _fuse(root, options, a.workdir, f"{name}_perturbed")
        rows = _quality(root, store, result)
        m, f = _summary(rows["mean"]), _summary(rows["fused"])
        ce = centre_errors(store, result, root)
        print(f"{name} perturbed {a.perturb:g} ({a.perturb_which}): {result.iterations} iterations, {sec:.1f} s")
        print(f"  mean : {_fmt(m)}")
        print(f"  fused: {_fmt(f)}")
        print(f"  centre error / mean depth: raw {ce['before']:.5f} -> {ce['after']:.5f}  "
              f"aligned {ce['before_aligned']:.5f} -> {ce['after_aligned']:.5f}")
        if name in fused_median:
            print(f"  fused median: unperturbed {fused_median[name]:.4%}  perturbed {f['median'][0]:.4%}  "
                  f"(perturbed mean {m['median'][0]:.4%})")
        last["centre_ratio"] = ce["after"] / ce["before"] if ce["before"] else float("nan")
        last["centre_aligned_ratio"] = ce["after_aligned"] / ce["before_aligned"] if ce["before_aligned"] else float("nan")
        last["perturbed_median"] = f["median"][0]
    print("quality " + " ".join(f"{k}={v:.3f}" if "median" not in k or "ratio" in k or k.endswith("_median") and k != "perturbed_median"
                                else f"{k}={v:.5f}" for k, v in last.items()))


args_scheduler = "threads"

if __name__ == "__main__":
    main()
