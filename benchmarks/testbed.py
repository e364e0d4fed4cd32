"""The realistic test bed: depfusion as a user runs it against its peers on photo-textured scenes.

    python benchmarks/testbed.py --work DIR [--scenes town,bark] [--regimes exact,perturbed]
        [--methods depfusion,mean_depth,raw_points,tsdf,colmap] [--reuse] [--size WxH]
        [--json FILE] [--depfusion-args "--iterations 3"] [--seed 0]

Scenes: ``benchmarks/testbed_scenes.py`` (town, bark, blob, facade, interior;
8-12 cameras at 640 x 480 or 800 x 600, photo textures from the scikit-image
and matplotlib wheels). Regimes: ``exact`` (true cameras) and ``perturbed``
(every camera centre moved by 0.3 % of the mean depth after matching, as
``make_synthetic(..., perturb_centres=0.003)`` does). For each scene x regime:

1. the scene is generated (``service.synth.make_synthetic``, which runs
   depfusion's own matcher) and cached under ``DIR/scenes`` (reused when
   present; the perturbed scene is the exact one copied with its centres
   moved), and the share of matches within 1 px of the truth is measured by
   ray casting the first image's match into the true scene;
2. ``depfusion ingest SCENE --out input.zarr``, then, timed together,
   ``depfusion run input.zarr --out out.zarr`` with its defaults (plus
   ``--depfusion-args``) and ``depfusion export out.zarr --format ply``;
3. the peers on EVERY camera, each in its own child process through
   ``benchmarks/peers.py`` (``peers_runners``): the per-pixel mean depth of
   every camera (eq. (3.8) from the ingested correspondences), the raw
   triangulated matches of every pair, Open3D's TSDF and COLMAP's stereo
   fusion of the all-camera mean depths (``peers.SETTINGS``);
4. every result scored by ``service.evaluate.evaluate`` as peers.py does
   (tau 0.5 % and 1 % of the mean depth, recall over the true surface seen by
   at least two cameras), plus for depfusion the mean centre error of all
   cameras, raw and after a similarity alignment to the truth, input and
   output, relative to the mean depth.

Prints one table and a verdict line per scene and regime; ``--json`` writes
every number. Each method's result is kept as ``DIR/runs/<scene>/<method>.json``
and ``--reuse`` skips a method whose result is there.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import peers  # noqa: E402  (benchmarks/peers.py: child processes, settings, scoring)
import testbed_scenes  # noqa: E402

REGIMES = {"exact": 0.0, "perturbed": 0.003}
METHODS = ("depfusion", "mean_depth", "raw_points", "tsdf", "colmap")
PEERS = METHODS[1:]


# -- scenes -------------------------------------------------------------------

def scene_root(work, name, size, regime):
    return Path(work) / "scenes" / f"{name}_{size[0]}x{size[1]}_{regime}"


def ensure_scene(work, name, size, regime, seed):
    """The cached scene folder of ``name`` in ``regime``, generated when absent."""
    from depfusion.service.synth import make_synthetic

    root = scene_root(work, name, size, regime)
    if (root / "scene.json").is_file():
        return root
    exact = scene_root(work, name, size, "exact")
    if not (exact / "scene.json").is_file():
        t0 = time.perf_counter()
        make_synthetic(testbed_scenes.testbed_spec(name, seed=seed), exact, width=size[0], height=size[1], seed=seed,
                       overwrite=True)
        print(f"# generated {exact.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    if REGIMES[regime] > 0:
        perturbed_copy(exact, root, REGIMES[regime], seed)
    return root


def perturbed_copy(exact, out, fraction, seed):
    """Copy the exact scene to ``out`` and move every centre by ``fraction`` of the mean depth."""
    from depfusion.service.synth import perturb_written_centres
    from depfusion.storage.images import atomic_write_bytes
    from depfusion.storage.synth import read_gt_info

    tmp = out.parent / f".{out.name}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(exact, tmp)
    info = read_gt_info(tmp)
    info.update(perturb_centres=float(fraction), perturb_length=float(fraction) * info["mean_depth"])
    atomic_write_bytes(tmp / "gt" / "info.json", (json.dumps(info, indent=1, allow_nan=False) + "\n").encode())
    perturb_written_centres(tmp, seed=seed, length=info["perturb_length"])
    shutil.rmtree(out, ignore_errors=True)
    os.replace(tmp, out)


def match_errors(primitives, cam_a, cam_b, xa, xb):
    """Distance (px) in camera b between each match ``xb`` and the true image of the surface point
    seen at ``xa`` in camera a (ray cast into the analytic scene); ``inf`` where that ray hits nothing."""
    from depfusion.workers import geometry
    from depfusion.workers import synthetic as rd

    rays = np.column_stack([xa.astype(np.float64), np.ones(len(xa))]) @ (cam_a.R.T @ np.linalg.inv(cam_a.K)).T
    t, hit = rd.cast(primitives, cam_a.C, rays)
    err = np.full(len(xa), np.inf)
    ok = hit >= 0
    proj, depth = geometry.project(cam_b.K, cam_b.R, cam_b.C, cam_a.C + t[ok, None] * rays[ok])
    err[ok] = np.where(depth > 0, np.linalg.norm(proj - xb[ok], axis=1), np.inf)
    return err


def match_quality(work, name, size, seed):
    """Share of matches within 1 px (and 2 px) of the truth per pair of the exact scene, cached."""
    from depfusion.storage.scene import load_scene, read_matches

    root = scene_root(work, name, size, "exact")
    cache = root.parent / f"{root.name}.matches.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    spec = testbed_scenes.testbed_spec(name, seed=seed)
    scene = load_scene(root)
    pairs, total = [], np.zeros(3)
    for pair in scene.pairs:
        a, b = (scene.camera(c) for c in pair.cameras)
        xa, xb = read_matches(root, pair)
        err = match_errors(spec.primitives, a, b, xa, xb)
        counts = np.array([len(err), np.count_nonzero(err <= 1.0), np.count_nonzero(err <= 2.0)])
        total += counts
        pairs.append({"pair": list(pair.cameras), "matches": int(counts[0]), "within_1px": counts[1] / max(counts[0], 1),
                      "within_2px": counts[2] / max(counts[0], 1), "background": float(np.mean(np.isinf(err)))})
    out = {"scene": name, "cameras": len(scene.cameras), "pairs": pairs, "matches": int(total[0]),
           "within_1px": total[1] / max(total[0], 1), "within_2px": total[2] / max(total[0], 1)}
    cache.write_text(json.dumps(out, indent=1))
    return out


# -- methods ------------------------------------------------------------------

def _depfusion_cli():
    exe = Path(sys.executable).with_name("depfusion")
    return [str(exe)] if exe.is_file() else [sys.executable, "-c", "import sys; from depfusion.service.cli import main; sys.exit(main())"]


def _cli(args, log):
    """Run one depfusion command, its output appended to ``log``; wall seconds."""
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"$ depfusion {shlex.join(args)}\n")
        f.flush()
        proc = subprocess.run(_depfusion_cli() + args, stdout=f, stderr=subprocess.STDOUT, cwd=peers.REPO)
    if proc.returncode != 0:
        raise RuntimeError(f"depfusion {args[0]} failed (exit {proc.returncode}), see {log}")
    return time.perf_counter() - t0


def ingest(scene, run):
    """``depfusion ingest`` of the scene into ``run/input.zarr`` (once: ``run/input.done`` marks it)."""
    store, done = run / "input.zarr", run / "input.done"
    if not done.is_file():
        run.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(store, ignore_errors=True)
        seconds = _cli(["ingest", str(scene), "--out", str(store)], run / "ingest.log")
        done.write_text(f"{seconds:.2f}\n")
    return store


def run_depfusion(store, run, extra):
    """``depfusion run`` (defaults + ``extra``) and ``depfusion export``, as a user types them."""
    from depfusion.storage.store import open_store

    out, ply, log = run / "depfusion.zarr", run / "depfusion.ply", run / "depfusion.log"
    shutil.rmtree(out, ignore_errors=True)
    log.unlink(missing_ok=True)
    t_run = _cli(["run", str(store), "--out", str(out), *extra], log)
    t_export = _cli(["export", str(out), "--format", "ply", "-o", str(ply)], log)
    record = open_store(out, "r").committed("fusion")["metadata"]
    return ply, {"seconds": t_run + t_export, "run_seconds": t_run, "export_seconds": t_export,
                 "main_cameras": record["main_cameras"], "iterations": record["iterations"],
                 "converged": record["converged"], "args": list(extra)}


def run_peer(method, store, run):
    settings = {**peers.SETTINGS[method], **({} if method == "raw_points" else {"cameras": "all"})}
    ply = run / f"{method}.ply"
    info, wall, mb = peers.run_child(method, store, run / method, ply, settings)
    return ply, {"seconds": wall, "peak_mb": mb, "settings": settings,
                 **{k: info.get(k) for k in ("vertices", "faces", "inner_seconds")}}


def centre_errors(in_store, out_store, root):
    """Mean centre error of all cameras / mean depth: input and output, raw and similarity-aligned."""
    from quality import _similarity
    from depfusion.service.state import cameras_at
    from depfusion.storage.store import open_store
    from depfusion.storage.synth import read_cameras_true, read_gt_info

    true = read_cameras_true(root)
    mean_depth = float(read_gt_info(root)["mean_depth"])
    inp = open_store(in_store, "r")
    ids = [c for c in inp.camera_ids if c in true]
    T = np.array([true[c] for c in ids])
    out = open_store(out_store, "r")
    final = cameras_at(out, out.committed("fusion")["metadata"]["iterations"])
    res = {}
    for key, C in (("input", np.array([c.C for c in inp.cameras()])), ("output", np.array([final[c].C for c in ids]))):
        s, R, t = _similarity(C, T)
        res[key] = float(np.linalg.norm(C - T, axis=1).mean()) / mean_depth
        res[key + "_aligned"] = float(np.linalg.norm(s * C @ R.T + t - T, axis=1).mean()) / mean_depth
    return res


def run_method(method, scene, store, run, extra):
    """Run and score one method; the result dict (also written to ``run/<method>.json``)."""
    if method == "depfusion":
        ply, info = run_depfusion(store, run, extra)
    else:
        ply, info = run_peer(method, store, run)
    t0 = time.perf_counter()
    r = peers.score(ply, scene)
    info.update(f1=r["fscore"][0], f2=r["fscore"][1], precision=r["precision"], recall=r["recall"],
                acc_median=r["accuracy_median"], tau=r["tau"], score_seconds=time.perf_counter() - t0)
    if method == "depfusion":
        info["centres"] = centre_errors(store, run / "depfusion.zarr", scene)
    (run / f"{method}.json").write_text(json.dumps(info, indent=1, default=str))
    return info


# -- report -------------------------------------------------------------------

HEADER = ("| scene | regime | method | F@0.5% | F@1% | P@0.5% | R@0.5% | seconds |\n"
          "|---|---|---|---|---|---|---|---|")


def fmt_row(scene, regime, method, r):
    return (f"| {scene} | {regime} | {method} | {r['f1']:.3f} | {r['f2']:.3f} | {r['precision'][0]:.3f} | "
            f"{r['recall'][0]:.3f} | {r['seconds']:.1f} |")


def verdict(scene, regime, results):
    """One line: depfusion against the targets (F above every peer, recall, precision, centres, time)."""
    d = results.get("depfusion")
    if d is None:
        return f"verdict {scene} {regime}: depfusion not run"
    parts = []
    others = {m: r for m, r in results.items() if m != "depfusion"}
    for key, label in (("f1", "F@0.5%"), ("f2", "F@1%")):
        if others:
            best = max(others, key=lambda m: others[m][key])
            ok = d[key] > others[best][key]
            parts.append(f"{label} {d[key]:.3f} vs best peer {best} {others[best][key]:.3f} "
                         f"({d[key] - others[best][key]:+.3f}) {'ok' if ok else 'LOSS'}")
    for key, peer, label, cmp in (("recall", "mean_depth", "R@0.5%", "ge"), ("precision", "raw_points", "P@0.5%", "gt")):
        if peer in others:
            a, b = d[key][0], others[peer][key][0]
            ok = a >= b if cmp == "ge" else a > b
            parts.append(f"{label} {a:.3f} vs {peer} {b:.3f} {'ok' if ok else 'LOSS'}")
    c = d.get("centres")
    if c and regime != "exact":
        ratio = c["output_aligned"] / c["input_aligned"] if c["input_aligned"] else float("nan")
        parts.append(f"centres aligned {c['input_aligned']:.5f} -> {c['output_aligned']:.5f} (x{ratio:.2f}, "
                     f"{'ok' if ratio <= 0.5 else 'LOSS'}), raw {c['input']:.5f} -> {c['output']:.5f}")
    parts.append(f"time {d['seconds']:.0f} s" + (f" = {d['seconds'] / others['tsdf']['seconds']:.1f} x tsdf"
                                                 if "tsdf" in others else ""))
    return f"verdict {scene} {regime}: " + "; ".join(parts)


def run_bed(args):
    report = {"command": "python benchmarks/testbed.py " + shlex.join(args.argv), "scenes": {}, "rows": []}
    extra = shlex.split(args.depfusion_args)
    for name in args.scenes:
        size = args.size or testbed_scenes.default_size(name)
        entry = report["scenes"].setdefault(name, {"size": list(size), "regimes": {}})
        for regime in args.regimes:
            t0 = time.perf_counter()
            scene = ensure_scene(args.work, name, size, regime, args.seed)
            entry["match_quality"] = match_quality(args.work, name, size, args.seed)
            run = Path(args.work) / "runs" / scene.name
            store = ingest(scene, run)
            results = {}
            for method in args.methods:
                cached = run / f"{method}.json"
                if args.reuse and cached.is_file():
                    results[method] = json.loads(cached.read_text())
                else:
                    try:
                        results[method] = run_method(method, scene, store, run, extra)
                    except RuntimeError as exc:
                        print(f"# {name} {regime} {method}: {exc}", flush=True)
                        continue
                print(fmt_row(name, regime, method, results[method]), flush=True)
                report["rows"].append({"scene": name, "regime": regime, "method": method, **results[method]})
            line = verdict(name, regime, results)
            print(line, flush=True)
            entry["regimes"][regime] = {"verdict": line, "seconds": time.perf_counter() - t0}
    return report


def _size(text):
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/depfusion-testbed"))
    ap.add_argument("--scenes", default=",".join(testbed_scenes.SCENES))
    ap.add_argument("--regimes", default=",".join(REGIMES))
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--reuse", action="store_true", help="skip methods whose result json exists")
    ap.add_argument("--size", type=_size, default=None, help="WxH for every scene (default: each scene's own)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--depfusion-args", default="", help="extra arguments of `depfusion run` (experiments only)")
    ap.add_argument("--json", type=Path, default=None, help="write every number here")
    args = ap.parse_args(argv)
    args.argv = argv
    args.scenes = [s for s in args.scenes.split(",") if s]
    args.regimes = [r for r in args.regimes.split(",") if r]
    args.methods = [m for m in args.methods.split(",") if m]
    for key, values, known in (("scenes", args.scenes, testbed_scenes.SCENES), ("regimes", args.regimes, REGIMES),
                               ("methods", args.methods, METHODS)):
        bad = [v for v in values if v not in known]
        if bad:
            ap.error(f"--{key}: unknown {', '.join(bad)} (choose from {', '.join(known)})")
    t0 = time.perf_counter()
    print(HEADER, flush=True)
    report = run_bed(args)
    report["seconds"] = time.perf_counter() - t0
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1, default=str))
    print(f"total {report['seconds']:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
