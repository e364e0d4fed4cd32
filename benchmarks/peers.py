"""depfusion against its peers on the synthetic ground-truth scenes (issue 5, sections 4 and 5).

    python benchmarks/peers.py [--work DIR] [--markdown docs/BENCHMARKS.md] [--tune] [--real]

For every scene (castle, relief, vase, each also with perturbed centres) the
scene is rendered (``service.synth.make_synthetic``), depfusion runs on it and
then every peer runs on the same input read from depfusion's store (see
``benchmarks/peers_runners.py``): the per-pixel mean depth maps of thesis 3.8
back-projected, Open3D's TSDF (VoxelBlockGrid) of those maps, COLMAP's stereo
fusion (pycolmap) of those maps, the raw triangulated points. Each method runs
in its own child process: wall time is the child's, peak memory its peak RSS
(``os.wait4`` rusage). All results are scored by ``service.evaluate.evaluate``.

``--tune`` first tries a few settings of the TSDF and COLMAP peers on the
castle and the vase and reports them; ``--real`` adds the silhouette check on
templeRing and dino (section 5). Peers need ``pip install .[bench]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
MIDDLEBURY = REPO.parent / "shared" / "data" / "middlebury"

METHODS = ("depfusion", "mean_depth", "tsdf", "colmap", "raw_points")
#: Settings kept for each peer (chosen with --tune: the best mean F-score over both taus on castle and vase).
SETTINGS = {
    "depfusion": {"iterations": 5},
    "mean_depth": {},
    "tsdf": {"voxel_px": 1.0, "trunc_voxels": 8.0, "weight_threshold": 1.0},
    "colmap": {"min_num_pixels": 1, "max_depth_error": 0.01, "max_reproj_error": 2.0, "max_normal_error": 10.0},
    "raw_points": {},
}
TUNE = {
    "tsdf": [
        {"voxel_px": v, "trunc_voxels": t, "weight_threshold": w}
        for v, t, w in ((0.5, 4.0, 1.0), (1.0, 4.0, 1.0), (1.0, 8.0, 1.0), (2.0, 4.0, 1.0), (1.0, 4.0, 2.0))
    ],
    "colmap": [
        {"min_num_pixels": m, "max_depth_error": d, "max_reproj_error": 2.0, "max_normal_error": n}
        for m, d, n in ((1, 0.01, 10.0), (2, 0.01, 10.0), (2, 0.02, 30.0), (2, 0.01, 180.0), (3, 0.01, 10.0))
    ],
}


def run_child(method, source, work, out, settings):
    """Run one method in a child process; (info dict, wall seconds, peak RSS in MB)."""
    cmd = [sys.executable, str(HERE / "peers.py"), "_child", method, str(source), str(work), str(out), json.dumps(settings)]
    log = Path(work) / f"{method}.log"
    Path(work).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, cwd=REPO)
        stdout = proc.stdout.read()
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{method} failed (exit {proc.returncode}), see {log}")
    info = json.loads(stdout.decode().strip().splitlines()[-1])
    return info, wall, usage.ru_maxrss / 1024.0


def child_main(argv):
    import peers_runners

    method, source, work, out, settings = argv
    info = peers_runners.run(method, source, work, out, json.loads(settings))
    print(json.dumps(info, default=str))
    return 0


def make_scenes(work, names, *, width, height, num_cameras, perturb):
    from depfusion.service.synth import make_synthetic

    scenes = []
    for name in names:
        for p in (0.0, perturb):
            label = name if p == 0 else f"{name}+perturbed"
            root = Path(work) / "scenes" / label.replace("+", "_")
            if not (root / "scene.json").is_file():
                make_synthetic(name, root, perturb_centres=p, width=width, height=height, num_cameras=num_cameras,
                               overwrite=True)
            scenes.append((label, root))
    return scenes


def score(ply, scene):
    from depfusion.service.evaluate import evaluate
    from depfusion.storage.synth import read_gt_info

    mean_depth = float(read_gt_info(scene)["mean_depth"])
    # samples every 0.25% of the mean depth (half the smaller tau): the evaluator's default (tau/4) is 10x slower
    r = evaluate(ply, scene=scene, spacing=0.0025 * mean_depth, min_views=2)
    return r


def run_scene(label, scene, work, settings, methods=METHODS):
    """Run ``methods`` on one scene and score them; without "depfusion" its earlier store is reused."""
    rows = []
    work = Path(work) / label.replace("+", "_")
    results = []
    if "depfusion" in methods:
        info, wall, mb = run_child("depfusion", scene, work / "depfusion", work / "depfusion.ply", settings["depfusion"])
        results.append(("depfusion", info, wall, mb, work / "depfusion.ply"))
    store = work / "depfusion" / "depfusion.zarr"
    for m in [m for m in methods if m != "depfusion"]:
        out = work / f"{m}.ply"
        info, wall, mb = run_child(m, store, work / m, out, settings[m])
        results.append((m, info, wall, mb, out))
    for m, info, wall, mb, out in results:
        r = score(out, scene)
        rows.append({"scene": label, "method": m, "f1": r["fscore"][0], "f2": r["fscore"][1],
                     "precision": r["precision"], "recall": r["recall"], "acc_median": r["accuracy_median"],
                     "seconds": wall, "inner_seconds": info.get("inner_seconds"), "peak_mb": mb,
                     "vertices": info.get("vertices"), "faces": info.get("faces"), "tau": r["tau"],
                     "tau_relative": r["tau_relative"]})
        print(fmt_row(rows[-1]), flush=True)
    return rows


def fmt_row(r):
    p = "/".join(f"{x:.3f}" for x in r["precision"])
    q = "/".join(f"{x:.3f}" for x in r["recall"])
    acc = "-" if r["acc_median"] is None else f"{1000 * r['acc_median']:.2f}"
    return (f"| {r['scene']} | {r['method']} | {r['f1']:.3f} | {r['f2']:.3f} | {p} | {q} | {acc} | "
            f"{r['seconds']:.1f} | {r['peak_mb']:.0f} |")


HEADER = ("| scene | method | F@0.5% | F@1% | precision (0.5%/1%) | recall (0.5%/1%) | accuracy median (mm) | "
          "seconds | peak MB |\n|---|---|---|---|---|---|---|---|---|")


def tune(scenes, work, settings):
    """Every TUNE setting of the TSDF and COLMAP peers on the given scenes (needs depfusion's store)."""
    out = []
    for label, scene in scenes:
        w = Path(work) / "tune" / label.replace("+", "_")
        info, _, _ = run_child("depfusion", scene, w / "depfusion", w / "depfusion.ply", settings["depfusion"])
        for method, grid in TUNE.items():
            for k, s in enumerate(grid):
                ply = w / f"{method}{k}.ply"
                _, wall, mb = run_child(method, info["store"], w / f"{method}{k}", ply, s)
                r = score(ply, scene)
                out.append({"scene": label, "method": method, "settings": s, "f1": r["fscore"][0], "f2": r["fscore"][1],
                            "seconds": wall})
                print(f"tune {label} {method} {s}: F {r['fscore'][0]:.3f}/{r['fscore'][1]:.3f} {wall:.1f} s", flush=True)
    return out


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_child"]:
        return child_main(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/depfusion-peers"))
    ap.add_argument("--scenes", default="castle,relief,vase")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--num-cameras", type=int, default=5)
    ap.add_argument("--perturb", type=float, default=0.003)
    ap.add_argument("--tune", action="store_true", help="first try the TUNE settings on castle and vase")
    ap.add_argument("--real", action="store_true", help="also the silhouette check on templeRing and dino")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--methods", default=",".join(METHODS), help="methods to run (peers reuse depfusion's store)")
    ap.add_argument("--json", type=Path, default=None, help="write all rows as JSON here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    scenes = make_scenes(args.work, args.scenes.split(","), width=args.width, height=args.height,
                         num_cameras=args.num_cameras, perturb=args.perturb)
    report = {"command": "python benchmarks/peers.py " + " ".join(argv), "settings": SETTINGS}
    if args.tune:
        report["tune"] = tune([s for s in scenes if s[0] in ("castle", "vase")], args.work, SETTINGS)
    if not args.no_synthetic:
        print(HEADER, flush=True)
        rows = []
        for label, scene in scenes:
            rows += run_scene(label, scene, args.work, SETTINGS, args.methods.split(","))
        report["rows"] = rows
    if args.real:
        from peers_real import real_data

        report["real"] = real_data(args.work, SETTINGS, run_child)
    report["seconds"] = time.perf_counter() - t0
    if args.json:
        args.json.write_text(json.dumps(report, indent=1, default=str))
    print(f"total {report['seconds']:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
