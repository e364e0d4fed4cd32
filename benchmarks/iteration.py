"""Benchmark of whole fusion iterations (thesis ch. 3) at thesis scale (3.9.1).

Cases (``--case``; each scene option below overrides its preset, and the
cache names hold every scene parameter):

* ``thesis`` (default), the issue's size: the thesis' reference case (3.9.1)
  is 4 main cameras at 1100 x 850, nc ~ 3e6 correspondences and nv ~ 1.5e6
  visible pixels, about one hour per iteration. Here: the ``castle``
  (:func:`service.synth.make_synthetic`) seen by 6 cameras on an arc with
  focal length ``FOCAL_THESIS`` = 0.66 x width (``focal_factor``; the default
  1.2 fills the frame with the ground box), pairs (i, i+1) and (i, i+2)
  (``--pair-offsets 1,2``: 9 pairs, written as a ``--pairs`` file), main
  cameras cam01..cam04 (``--main-cameras``). At scale 1: 1.51M initially
  visible pixels (40% of 4 x 935k), 3.14M correspondences (matches: 332k to
  371k per pair); at 0.25: 0.38M and 0.78M.
* ``castle62``, the castle with automatic pairs and main cameras:
  the castle, 6 cameras, default focal, automatic pairs (the 5 neighbours,
  ``--pairs-per-camera 2``), automatic main cameras (the 4 middle ones, 2
  pairs each); at scale 1 2.31M visible (62%) and 2.61M correspondences.

Scale = number of pixels: image side * sqrt(scale), everything else fixed.

Scenes and ingested stores are cached under ``--workdir`` (rendering and
matching are not timed); each timed run fuses a fresh copy of the store in a
child process of this script (``--child``), so the peak RSS
(``getrusage(RUSAGE_SELF).ru_maxrss`` + ``RUSAGE_CHILDREN``) is per size; with
``--scheduler local`` (the LocalCluster of ``depfusion run``) it is at least
the peak of the summed RSS of all the cluster's processes, sampled every 50 ms
(which counts the shared library pages once per process; the peak of their
summed PSS, which counts them once, is printed beside it).
Timed: the initialisation and each iteration (stage seconds from the
iteration log; ``equations`` from the equations tasks' commits, which the log
does not sum; ``solve`` = the CG/solver time inside ``depth``).

    .venv/bin/python benchmarks/iteration.py                         # 0.25 0.5 1 2, as depfusion run (local)
    .venv/bin/python benchmarks/iteration.py --case castle62 --scales 1   # the earlier case
    .venv/bin/python benchmarks/iteration.py --scales 1 --scheduler threads
    .venv/bin/python benchmarks/iteration.py --scales 1 --scheduler threads --profile depth --iterations 1
    .venv/bin/python benchmarks/iteration.py --scales 1 --scheduler sync    # one task at a time

The last line is ``iteration_s=<float> peak_rss_mb=<float>`` for scale 1:
iteration_s is the wall time of iteration 1 (a complete iteration; with
``--iterations 2`` the second one is the final, visibility-less one). With
``--iterations 5`` or more, iterations 3 to K-1 run the selective run of 5.3
(``freeze_max_change``; ``--set freeze_max_change=0`` turns it off): a line
before the last gives their median wall time and share of unknowns. With
``--scheduler local`` the table's ``rss_MB`` is each iteration's own peak of
the cluster's summed RSS, and a second table gives each iteration's user and
system CPU seconds summed over the cluster's processes (the system share shows
the page faults of fresh memory, which vary with the host: docs/service.md,
"Memory").

    .venv/bin/python benchmarks/iteration.py --scales 1 --iterations 6   # 3 selective iterations

Each timed run prints the kernel's page cache at its start. On a VM whose
host keeps little memory ready, guest memory beyond that costs 14 to 19 times
more to touch first, and the page cache takes its share: two alternated pairs
at scale 1 took 17.7 / 18.7 s for iteration 1 after emptying the cache and
25.5 / 20.9 s beside 1.9 GB of it (docs/service.md, "Memory").
``--drop-caches`` (root) empties it before each timed fusion:

    sudo .venv/bin/python benchmarks/iteration.py --scales 1 --drop-caches
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import os
import pstats
import resource
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path


BASE_W, BASE_H = 1100, 850
FOCAL_THESIS = 0.66  # focal length / width of the thesis-size case (see CASES)
STAGES = ("discontinuity", "equations", "depth", "solve", "repair", "visibility", "wall")
CPU_STAGES = ("discontinuity", "equations", "depth", "repair", "visibility")


# --case presets; explicit --scene/--cameras/--pairs-per-camera/--pair-offsets/--focal-factor/--main-cameras
# override them (an explicit --pairs-per-camera alone means automatic pairs)
CASES = {
    # the size (3.9.1): a wider view (focal FOCAL_THESIS x width instead of 1.2: the castle fills less
    # of the frame, more black background) and the pairs (i, i+1), (i, i+2) (9 pairs; the middle cameras are in
    # 4), the 4 middle cameras main. (Automatic pairs do not give this set: 3 per camera gives 7 pairs, 4 adds
    # the 30-degree pair cam01-cam04.)
    "thesis": {"scene": "castle", "cameras": 6, "pairs_per_camera": 4, "pair_offsets": "1,2",
               "focal_factor": FOCAL_THESIS, "main_cameras": "cam01,cam02,cam03,cam04"},
    # the case of sessions 1-4: default focal (1.2 x width), automatic pairs, 2 per camera (the 5 neighbours),
    # automatic main cameras (the 4 middle ones); about 62% of the main pixels visible
    "castle62": {"scene": "castle", "cameras": 6, "pairs_per_camera": 2, "pair_offsets": "none",
                 "focal_factor": None, "main_cameras": "auto"},
}


def apply_case(args) -> None:
    """Fill the scene options the user did not give from ``CASES[args.case]``."""
    if args.pairs_per_camera is not None and args.pair_offsets is None:
        args.pair_offsets = "none"
    for key, value in CASES[args.case].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.main_cameras in ("", "auto"):
        args.main_cameras = None
    if args.pair_offsets in ("", "none"):
        args.pair_offsets = None


def pair_list(args) -> list[tuple[str, str]] | None:
    """The explicit pairs (cam i, cam i + o) of ``--pair-offsets``, or None (automatic pairs)."""
    if args.pair_offsets is None:
        return None
    offsets = sorted({int(o) for o in args.pair_offsets.split(",")})
    if not offsets or offsets[0] < 1:
        raise SystemExit(f"--pair-offsets = {args.pair_offsets!r}: must be positive integers, e.g. 1,2")
    return [(f"cam{i:02d}", f"cam{i + o:02d}") for i in range(args.cameras) for o in offsets if i + o < args.cameras]


def size_of(scale: float) -> tuple[int, int]:
    f = math.sqrt(scale)
    return int(round(BASE_W * f)), int(round(BASE_H * f))


def case_name(args, scale) -> str:
    w, h = size_of(scale)
    focal = "" if args.focal_factor is None else f"_f{args.focal_factor:g}"  # (none: the old castle62 names)
    pairs = (f"p{args.pairs_per_camera}" if args.pair_offsets is None
             else "o" + "-".join(str(o) for o in sorted({int(o) for o in args.pair_offsets.split(",")})))
    return f"{args.scene}_s{args.seed}_c{args.cameras}_{pairs}{focal}_{w}x{h}"


def prepare(args, scale) -> dict:
    """Render + match + ingest (cached); returns the scene's counts."""
    from depfusion.service.match import match_scene
    from depfusion.service.synth import make_synthetic
    from depfusion.workers.synthetic.scenes import MATCH_DARK_THRESHOLD
    from depfusion.storage.scene import load_scene, read_matches
    from depfusion.service.ingest import ingest

    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    name = case_name(args, scale)
    scene_dir, store_dir, info_file = work / name, work / f"{name}.zarr", work / f"{name}.json"
    if info_file.exists() and store_dir.exists():
        return json.loads(info_file.read_text())
    w, h = size_of(scale)
    t0 = time.perf_counter()
    if not (scene_dir / "scene.json").exists():
        make_synthetic(args.scene, scene_dir, width=w, height=h, num_cameras=args.cameras, seed=args.seed,
                       match=args.pairs_per_camera == 2 and args.pair_offsets is None, overwrite=True,
                       focal_factor=args.focal_factor)
        if args.pair_offsets is not None:
            pairs_file = work / f"{name}.pairs.txt"
            pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pair_list(args)))
            match_scene(scene_dir, pairs=pairs_file, dark_threshold=MATCH_DARK_THRESHOLD)
        elif args.pairs_per_camera != 2:
            match_scene(scene_dir, max_pairs_per_camera=args.pairs_per_camera, dark_threshold=MATCH_DARK_THRESHOLD)
    t_scene = time.perf_counter() - t0
    scene = load_scene(scene_dir)
    matches = {f"{a}-{b}": int(len(read_matches(scene.root, p)[0])) for p in scene.pairs for a, b in [p.cameras]}
    ingest(scene_dir, store_dir, overwrite=True)
    info = {"scale": scale, "width": w, "height": h, "focal_factor": args.focal_factor, "matches": matches,
            "scene_seconds": t_scene,
            "ingest_seconds": time.perf_counter() - t0 - t_scene}
    info_file.write_text(json.dumps(info))
    return info


class _TreeMemory:
    """Peak of the summed RSS of this process and all its descendants (the LocalCluster's workers),
    sampled every 50 ms: getrusage gives only the largest single descendant. The summed RSS counts
    the pages the processes share (the libraries' code) once per process; ``pss_peak`` is the peak
    of the summed proportional set size (``/proc/PID/smaps_rollup``), which counts them once,
    sampled once a second only (``PSS_EVERY``): reading smaps_rollup walks a process' whole address
    space under its memory-map lock, which the workers' allocations then wait for. Alternated runs at
    scale 1, the same code: iteration 1 19.7 and 22.5 s with PSS every 50 ms, 18.3 and 17.9 s with 1 s.
    The process tree is listed once a second too (psutil scans all of /proc for it). This process takes
    10 to 12% of a core through the solve either way (12 to 17% in a run that listed it every 50 ms);
    most of it is dask's scheduler, which the LocalCluster runs here (5% of a core when idle)."""

    PSS_EVERY = 20  # RSS samples per PSS sample

    def __init__(self):
        import psutil

        self._me = psutil.Process()
        self._peak = 0.0
        self._lap = 0.0  # the peak since the last lap()
        self.pss_peak = float("nan")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        import psutil

        sample = 0
        tree = [self._me]
        while not self._stop.wait(0.05):
            total = 0
            pss = 0 if sample % self.PSS_EVERY == 0 else None
            if pss is not None:  # the process tree once a second: listing it scans all of /proc
                tree = [self._me, *self._me.children(recursive=True)]
            sample += 1
            for p in tree:
                try:
                    total += p.memory_info().rss
                    if pss is not None:
                        pss += p.memory_full_info().pss
                except psutil.Error:  # a process that just ended
                    pass
                except AttributeError:  # no PSS on this platform
                    pss = None
            self._peak = max(self._peak, total / 2**20)
            self._lap = max(self._lap, total / 2**20)
            if pss is not None:
                self.pss_peak = pss / 2**20 if self.pss_peak != self.pss_peak else max(self.pss_peak, pss / 2**20)

    def cpu(self) -> tuple[float, float]:
        """User and system CPU seconds so far, summed over this process and its descendants alive now."""
        import psutil

        user = system = 0.0
        for p in [self._me, *self._me.children(recursive=True)]:
            try:
                t = p.cpu_times()
            except psutil.Error:  # a process that just ended
                continue
            user, system = user + t.user, system + t.system
        return user, system

    def lap(self) -> float:
        """The peak summed RSS since the last call (or the start), in MB."""
        peak, self._lap = self._lap, 0.0
        return peak

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self._peak


def child(args, scale) -> dict:
    """Fuse a fresh copy of the cached store; print one JSON line."""
    from depfusion.service import fusion as fusion_mod
    from depfusion.service.fusion import run_fusion
    from depfusion.storage.copying import copy_store
    from depfusion.storage.store import open_store
    from depfusion.workers.options import FusionOptions

    info = prepare(args, scale)
    work = Path(args.workdir)
    name = case_name(args, scale)
    run_dir = work / f"{name}.run-{args.scheduler}.zarr"
    shutil.rmtree(run_dir, ignore_errors=True)
    copy_store(work / f"{name}.zarr", run_dir)

    profiles = {}
    if args.profile:
        stage = args.profile
        fn_name = f"{stage}_task"
        original = getattr(fusion_mod, fn_name)

        def profiled(*a, **kw):
            prof = cProfile.Profile()
            try:
                return prof.runcall(original, *a, **kw)
            finally:
                s = io.StringIO()
                pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(args.profile_top)
                profiles.setdefault(stage, []).append(s.getvalue())

        setattr(fusion_mod, fn_name, profiled)

    # CPU seconds per stage and iteration: thread CPU of each task (tasks of one stage may run at once under
    # the threads scheduler), process CPU for the depth reduction (it runs alone; its products use a thread pool)
    cpu = {}
    lock = threading.Lock()

    def timed(stage, original):
        clock = time.process_time if stage == "depth" else time.thread_time

        def run(plan, *a, **kw):
            k = 0 if stage == "initialise" else int(a[0])
            c0 = clock()
            try:
                return original(plan, *a, **kw)
            finally:
                with lock:
                    d = cpu.setdefault(k, {})
                    d[stage] = d.get(stage, 0.0) + clock() - c0

        return run

    if args.scheduler not in ("processes", "local"):  # (wrappers would run, and count, in the worker processes)
        for name in ("initialise", "discontinuity", "equations", "depth", "repair", "visibility"):  # (not `stage`:
            setattr(fusion_mod, f"{name}_task", timed(name, getattr(fusion_mod, f"{name}_task")))  # profiled uses it)

    entries = []
    process_cpu = [time.process_time()]
    load = [os.getloadavg()[0]]

    laps = []
    tree_cpu = []  # (user, system) of the process tree before the run and after each iteration

    def progress(entry):
        entries.append(entry)
        if tree is not None:
            laps.append(tree.lap())
            tree_cpu.append(tree.cpu())
        process_cpu.append(time.process_time())
        load.append(os.getloadavg()[0])
        print(json.dumps({"iteration": entry["iteration"], "seconds": entry["seconds"]}), file=sys.stderr, flush=True)

    main = None if args.main_cameras is None else args.main_cameras.split(",")
    options = FusionOptions.from_assignments(args.set, num_iterations=args.iterations)
    tree = _TreeMemory() if args.scheduler == "local" else None
    if tree is not None:
        tree_cpu.append(tree.cpu())
    t0 = time.perf_counter()
    if args.scheduler == "local":  # the product's default (depfusion run): a LocalCluster of 1-thread processes
        from depfusion.service.cluster import ClusterSpec, connect

        with connect(ClusterSpec(), location=str(run_dir)) as (client, _):
            result = run_fusion(run_dir, options, scheduler=client,
                                progress=progress, main_cameras=main)
    else:
        result = run_fusion(run_dir, options, scheduler=args.scheduler,
                            progress=progress, main_cameras=main)
    total = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    rss_children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    tree_mb = tree.stop() if tree is not None else float("nan")
    tree_pss_mb = tree.pss_peak if tree is not None else float("nan")

    store = open_store(run_dir)
    its = []
    for e in entries[1:]:
        k = e["iteration"]
        sec = dict(e["seconds"])
        sec["equations"] = sum(store.committed(f"equations-it{k:03d}-{c}")["metadata"]["seconds"] for c in result.main)
        depth_rec = store.committed(f"depth-it{k:03d}")["metadata"]
        sec["solve"] = float(depth_rec["solver"].get("seconds", float("nan")))
        n = len(its) + 1
        its.append({"iteration": k, "seconds": sec, "cpu": cpu.get(k, {}),
                    "process_cpu": process_cpu[n + 1] - process_cpu[n], "load": load[n + 1], "unknowns": e["unknowns"], "fixed": e.get("fixed", 0),
                    "tree_peak_mb": laps[n] if len(laps) > n else float("nan"),
                    "tree_cpu": ([b - a for a, b in zip(tree_cpu[n], tree_cpu[n + 1])]
                                 if len(tree_cpu) > n + 1 else None),
                    "correspondences": e["correspondences"],
                    "visible": e["labels"][1] + e["labels"][2], "labels": e["labels"],
                    "equations": depth_rec["equations"], "nonzeros": depth_rec["nonzeros"],
                    "solver": {k2: e["solver"].get(k2) for k2 in ("method", "iterations", "converged", "sweep_threads", "sweep_ms")}})
    e0 = entries[0]
    out = {
        "scale": scale, "width": info["width"], "height": info["height"], "main": list(result.main),
        "pixels": len(result.main) * info["width"] * info["height"], "matches": sum(info["matches"].values()),
        "init_visible": e0["labels"][1] + e0["labels"][2], "init_seconds": e0["seconds"]["initialise"],
        "init_cpu": cpu.get(0, {}).get("initialise", float("nan")), "load_start": load[0],
        "iterations": its, "total_seconds": total,
        "peak_rss_mb": rss + rss_children if tree is None else max(rss + rss_children, tree_mb),
        "rss_self_mb": rss, "rss_children_mb": rss_children, "tree_peak_mb": tree_mb, "tree_pss_mb": tree_pss_mb,
        "scheduler": str(args.scheduler), "profiles": profiles,
    }
    if not args.keep_runs:
        shutil.rmtree(run_dir, ignore_errors=True)
    return out


def selective_lines(results) -> list[str]:
    """One line per size with iterations of the selective run (5.3): their median wall and unknowns."""
    lines = []
    for r in results:
        its = [it for it in r["iterations"] if it.get("fixed", 0) > 0]
        if its:
            share = statistics.median([it["unknowns"] / (it["unknowns"] + it["fixed"]) for it in its])
            lines.append(f"# scale {r['scale']:g} selective iterations (5.3) {[it['iteration'] for it in its]}: "
                         f"median wall {statistics.median([it['seconds']['wall'] for it in its]):.1f} s, "
                         f"unknowns {100 * share:.0f}% of the visible pixels (the final iteration is solved whole)")
    return lines


def rss_of(result, iteration) -> float:
    """The iteration's peak summed RSS of the cluster (``--scheduler local``), else the run's peak RSS."""
    lap = iteration.get("tree_peak_mb", float("nan"))
    return lap if lap == lap else result["peak_rss_mb"]


def fmt_table(results) -> list[str]:
    lines = []
    hdr = (f"{'scale':>5} {'WxH':>9} {'pixels':>8} {'visible':>8} {'corresp':>8} {'unknowns':>8} {'init_s':>7} "
           f"{'it':>2} " + " ".join(f"{s[:6]:>7}" for s in STAGES) + f" {'rss_MB':>7} {'load':>5}")
    lines.append(hdr)
    for r in results:
        for it in r["iterations"]:
            s = it["seconds"]
            lines.append(
                f"{r['scale']:>5g} {r['width']:>4}x{r['height']:<4} {r['pixels'] / 1e6:>7.2f}M "
                f"{it['visible'] / 1e6:>7.2f}M {it['correspondences'] / 1e6:>7.2f}M {it['unknowns'] / 1e6:>7.2f}M "
                f"{r['init_seconds']:>7.1f} {it['iteration']:>2} "
                + " ".join(f"{s.get(k, 0.0):>7.1f}" for k in STAGES) + f" {rss_of(r, it):>7.0f} {it['load']:>5.1f}")
    if results and results[0].get("scheduler") in ("processes", "local"):
        lines.append("(CPU seconds per stage are not measured here: the tasks run in worker processes)")
        if any(it.get("tree_cpu") for r in results for it in r["iterations"]):
            # the host's state shows in the system CPU: page faults of fresh memory (docs/service.md, "Memory")
            lines.append("CPU seconds of the process tree per iteration (client, scheduler, nannies, workers)")
            lines.append(f"{'scale':>5} {'it':>2} {'user':>7} {'system':>7} {'load':>5}")
            for r in results:
                for it in r["iterations"]:
                    user, system = it.get("tree_cpu") or (float("nan"), float("nan"))
                    lines.append(f"{r['scale']:>5g} {it['iteration']:>2} {user:>7.1f} {system:>7.1f} {it['load']:>5.1f}")
        return lines
    lines.append("CPU seconds (process_time; stages: task thread CPU, depth: process CPU incl. its thread pool)")
    lines.append(f"{'scale':>5} {'it':>2} {'init':>6} " + " ".join(f"{s[:6]:>7}" for s in CPU_STAGES)
                 + f" {'iter':>7} {'load':>5}")
    for r in results:
        for it in r["iterations"]:
            c = it.get("cpu", {})
            lines.append(f"{r['scale']:>5g} {it['iteration']:>2} {r.get('init_cpu', float('nan')):>6.1f} "
                         + " ".join(f"{c.get(k, 0.0):>7.1f}" for k in CPU_STAGES)
                         + f" {it.get('process_cpu', float('nan')):>7.1f} {it['load']:>5.1f}")
    return lines


def page_cache_mb() -> float:
    """The kernel's page cache (``Cached`` of /proc/meminfo) in MB, or NaN where there is none."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("Cached:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def drop_caches() -> None:
    """Write back dirty pages and empty the page cache (``/proc/sys/vm/drop_caches``; root on Linux)."""
    os.sync()
    try:
        with open("/proc/sys/vm/drop_caches", "w") as f:
            f.write("3\n")
    except OSError as exc:
        print(f"--drop-caches: cannot write /proc/sys/vm/drop_caches ({exc.strerror}); "
              "run as root on Linux, or leave the flag out", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scales", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0])
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--scheduler", default="local", choices=("sync", "threads", "processes", "local"),
                    help="local (default): the LocalCluster of 1-thread processes that depfusion run uses; "
                         "or one of dask's in-process schedulers (threads: CPU seconds per stage are measured)")
    ap.add_argument("--workdir", default="/tmp/depfusion-bench")
    ap.add_argument("--case", default="thesis", choices=tuple(CASES),
                    help="scene preset: thesis (the issue's size, default) or castle62 (the earlier case); "
                         "the options below override it")
    ap.add_argument("--scene", default=None, choices=("castle", "relief", "vase"))
    ap.add_argument("--cameras", type=int, default=None)
    ap.add_argument("--pairs-per-camera", type=int, default=None, help="automatic pairs, at most this many per camera")
    ap.add_argument("--pair-offsets", default=None,
                    help="explicit pairs (cam i, cam i+o) for these o, e.g. 1,2; none: automatic pairs")
    ap.add_argument("--focal-factor", type=float, default=None,
                    help="focal length / width (make_synthetic's focal_factor; the case's value, else 1.2)")
    ap.add_argument("--main-cameras", default=None, help="a,b,c, or auto (the case's value, else automatic)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per size (child) before it is killed")
    ap.add_argument("--profile", choices=("discontinuity", "equations", "depth", "repair", "visibility"),
                    help="cProfile this stage's tasks (with --scheduler threads or sync) and print the top functions")
    ap.add_argument("--profile-top", type=int, default=15)
    ap.add_argument("--keep-runs", action="store_true", help="keep the fused store copies")
    ap.add_argument("--drop-caches", action="store_true",
                    help="empty the kernel's page cache before each timed fusion (Linux, root): on a VM whose host "
                         "keeps little memory ready, the cache slows the fusion's fresh memory (docs/service.md, "
                         "Memory)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON",
                    help="a FusionOptions field (repeatable), e.g. --set freeze_max_change=1e-4")
    ap.add_argument("--child", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--prepare", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.profile and args.scheduler in ("local", "processes"):
        ap.error(f"--profile {args.profile} profiles tasks in this process: use it with --scheduler threads or sync, "
                 f"not {args.scheduler}")
    apply_case(args)

    if args.child is not None:
        res = prepare(args, args.child) if args.prepare else child(args, args.child)
        print("RESULT " + json.dumps(res))
        return 0

    passthrough = ["--iterations", str(args.iterations), "--scheduler", args.scheduler, "--workdir", args.workdir,
                   "--scene", args.scene, "--cameras", str(args.cameras), "--pairs-per-camera",
                   str(args.pairs_per_camera), "--seed", str(args.seed), "--profile-top", str(args.profile_top),
                   "--case", args.case, "--main-cameras", args.main_cameras or "auto",
                   "--pair-offsets", args.pair_offsets or "none"]
    if args.focal_factor is not None:
        passthrough += ["--focal-factor", repr(args.focal_factor)]
    if args.profile:
        passthrough += ["--profile", args.profile]
    if args.keep_runs:
        passthrough += ["--keep-runs"]
    for item in args.set:
        passthrough += ["--set", item]
    results = []
    for scale in args.scales:
        for prep in (True, False):
            cmd = [sys.executable, __file__, "--child", str(scale)] + (["--prepare"] if prep else []) + passthrough
            if not prep:  # (the timed runs: their page cache at the start, emptied first with --drop-caches)
                if args.drop_caches:
                    drop_caches()
                cache_mb = page_cache_mb()
            t0 = time.perf_counter()
            try:
                proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, timeout=args.timeout)
            except subprocess.TimeoutExpired:
                print(f"scale {scale:g}: {'prepare' if prep else 'fusion'} exceeded --timeout {args.timeout:g} s; skipped",
                      flush=True)
                break
            line = next((ln for ln in proc.stdout.splitlines()[::-1] if ln.startswith("RESULT ")), None)
            if proc.returncode != 0 or line is None:
                print(f"scale {scale:g}: child failed (exit {proc.returncode}); skipped", flush=True)
                break
            res = json.loads(line[len("RESULT "):])
            if prep:
                print(f"scale {scale:g}: scene {res['width']}x{res['height']}, matches per pair {res['matches']} "
                      f"(prepared in {time.perf_counter() - t0:.0f} s)", flush=True)
                continue
            res["page_cache_mb"] = cache_mb
            results.append(res)
            its = res["iterations"]
            print(f"scale {scale:g}: main {res['main']}, matches {res['matches']}, init visible {res['init_visible']}, "
                  f"solver {[it['solver'] for it in its]}, equations {[it['equations'] for it in its]}, "
                  f"nnz {[it['nonzeros'] for it in its]}, total {res['total_seconds']:.1f} s, "
                  f"page cache at the start {cache_mb:.0f} MB, "
                  f"rss self {res['rss_self_mb']:.0f} MB children {res['rss_children_mb']:.0f} MB"
                  + (f" process tree {res['tree_peak_mb']:.0f} MB (summed PSS {res.get('tree_pss_mb', float('nan')):.0f} MB)"
                     if res.get("tree_peak_mb") == res.get("tree_peak_mb") else ""), flush=True)
            for stage, texts in res["profiles"].items():
                for n, text in enumerate(texts, 1):
                    print(f"--- cProfile {stage} call {n} (scale {scale:g}) ---")
                    print(text)
    print(f"scheduler={args.scheduler} case={args.case} scene={args.scene} cameras={args.cameras} "
          f"pairs={'offsets ' + args.pair_offsets if args.pair_offsets else f'auto, {args.pairs_per_camera} per camera'} "
          f"focal_factor={args.focal_factor} "
          f"main_cameras={args.main_cameras or 'auto'} seed={args.seed} iterations={args.iterations}")
    for line in fmt_table(results):
        print(line)
    full = next((r for r in results if r["scale"] == 1.0), None)
    if full is not None:
        it1 = full["iterations"][0]
        cpu = ("" if args.scheduler in ("processes", "local")  # (this process only schedules then)
               else f"process CPU {it1.get('process_cpu', float('nan')):.1f} s, ")
        print(f"# scale 1 iteration 1: {cpu}load average {it1['load']:.1f} "
              f"(wall times grow with the load of this shared machine), page cache at the start "
              f"{full['page_cache_mb']:.0f} MB{' (emptied)' if args.drop_caches else ''}")
    for line in selective_lines(results):
        print(line)
    if full is not None:
        print(f"iteration_s={it1['seconds']['wall']:.3f} peak_rss_mb={full['peak_rss_mb']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
