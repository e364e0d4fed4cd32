"""Scale evidence of the distributed service (issue 4, section 5).

Two modes.

**Default (speed-up and overhead).** A synthetic scene (``service.synth``,
default ``castle``, 10 cameras on an arc, 480 x 360, 2 pairs per camera: the
8 middle cameras are main) is rendered, matched and ingested once into
``--workdir`` (cached, named like ``benchmarks/iteration.py``'s cases). One
fusion run = ``initialise`` + ``--iterations`` iterations, every stage
(discontinuity, equations, depth, repair, visibility) of every iteration,
called three ways on one store with one plan (``service.plan.make_plan``):

* ``direct``: a loop in this process calling the task functions of
  ``service/tasks/`` (the same kernels, same arguments, no dask);
* ``1w``: a ``distributed.LocalCluster`` of 1 worker process x 1 thread
  (127.0.0.1), each stage's tasks submitted with their service keys
  (``equations-it001-cam03``) and waited for before the next stage (a
  barrier per stage; the equations' normal-equation blocks stay on the
  workers and go to the depth reduction as futures, as in ``service.fusion``);
* ``2w``: the same on 2 worker processes x 1 thread.

The three are interleaved ``--repeats`` times (medians are quoted) because
the 2-core machine is shared. Every task is wrapped to report its worker-side
CPU seconds (``time.process_time``), wall seconds and peak RSS (VmHWM after
resetting it through ``/proc/self/clear_refs``: the task's own peak).
Per-worker peak RSS is ``getrusage(RUSAGE_SELF).ru_maxrss`` of each worker.

* ``speedup_2w`` = T(1w) / T(2w), T = wall time of the per-camera stages
  (initialise, discontinuity, equations, visibility) summed, each stage timed
  from its first submit to its last result.
* ``overhead_frac`` = (T(1w) - T(direct)) / T(direct) over whole iterations
  1..N (all stages, including the depth reduction and the repairs; the
  initialisation is reported apart).
* CPU-based numbers, less sensitive to the load: ``cpu_overhead_frac`` =
  (CPU of driver + scheduler + worker processes during the 1w run - CPU of
  the direct run) / CPU of the direct run; ``balance_speedup_2w`` = task CPU
  of a per-camera stage / CPU of the busier worker in it, summed over the
  stages: the speed-up 2 workers give when each has a core of its own.

**``--large``.** The thesis' largest scene size (4.2, St. Martin: 34 cameras,
114 pairs, 10 M correspondences, 4 main cameras, 12 h for 10 iterations):
a synthetic castle of 34 cameras on an arc (8 deg triangulation angle between
neighbours, so the arc spans 305 deg without wrapping), up to 7 pairs per
camera (``match_scene(max_pairs_per_camera=7)``: 111 pairs, neighbours 1 to 4
steps apart), 544 x 408 so that the pairs hold about 10 M correspondences. It
runs through the real service, ``python -m depfusion.service.cli run STORE --out OUT
--workers 2 --threads-per-worker 1 --iterations 2 --main-cameras ...``, while
a thread samples the RSS of every process of the run (driver with the
scheduler, worker processes) every 0.25 s; the stage times come from the
job's ``_job/log.jsonl``.

    .venv/bin/python benchmarks/scaling.py                      # 10 cams 480x360, 1 iteration, 2 repeats
    .venv/bin/python benchmarks/scaling.py --num-cameras 12 --width 640 --height 480 --repeats 3
    .venv/bin/python benchmarks/scaling.py --large              # 34 cams, 111 pairs, ~10 M correspondences

Default mode's last line: ``speedup_2w=<float> overhead_frac=<float>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

PER_CAMERA = ("initialise", "discontinuity", "equations", "visibility")
ITER_STAGES = ("discontinuity", "equations", "depth", "repair", "visibility")


# --------------------------------------------------------------------------- scene (cached)

def case_name(scene, seed, num_cameras, ppc, width, height, baseline=None) -> str:
    """Same naming as benchmarks/iteration.py (plus ``_b<deg>`` for a non-default camera spacing)."""
    name = f"{scene}_s{seed}_c{num_cameras}_p{ppc}_{width}x{height}"
    return name + (f"_b{baseline:g}" if baseline is not None else "")


def prepare(workdir, scene, *, seed=0, num_cameras=10, ppc=2, width=480, height=360, baseline=None,
            match_processes=2) -> tuple[dict, Path]:
    """Render + match + ingest once (cached under ``workdir``); returns (info, store path)."""
    from depfusion.service.synth import make_synthetic
    from depfusion.service.match import match_scene
    from depfusion.storage.scene import load_scene, read_matches
    from depfusion.service.ingest import ingest
    from depfusion.workers.synthetic.scenes import MATCH_DARK_THRESHOLD, scene_spec

    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    name = case_name(scene, seed, num_cameras, ppc, width, height, baseline)
    scene_dir, store_dir, info_file = work / name, work / f"{name}.zarr", work / f"{name}.json"
    if info_file.exists() and store_dir.exists():
        return json.loads(info_file.read_text()), store_dir
    t0 = time.perf_counter()
    if not (scene_dir / "scene.json").exists():
        spec = scene_spec(scene, seed=seed)
        if baseline is not None:  # the camera spacing of the arc (not a CLI option of `depfusion synth`)
            spec = dataclasses.replace(spec, baseline_angle_deg=float(baseline))
        make_synthetic(spec, scene_dir, width=width, height=height, num_cameras=num_cameras, seed=seed,
                       match=False, overwrite=True)
        t_render = time.perf_counter() - t0
        match_scene(scene_dir, max_pairs_per_camera=ppc, dark_threshold=MATCH_DARK_THRESHOLD,
                    processes=match_processes)
        t_match = time.perf_counter() - t0 - t_render
    else:
        t_render = t_match = float("nan")
    sc = load_scene(scene_dir)
    matches = {f"{a}-{b}": int(len(read_matches(sc.root, p)[0])) for p in sc.pairs for a, b in [p.cameras]}
    t1 = time.perf_counter()
    ingest(scene_dir, store_dir, overwrite=True)
    info = {"scale": None, "width": width, "height": height, "num_cameras": num_cameras, "matches": matches,
            "scene_seconds": t1 - t0, "render_seconds": t_render, "match_seconds": t_match,
            "ingest_seconds": time.perf_counter() - t1}
    info_file.write_text(json.dumps(info))
    return info, store_dir


# --------------------------------------------------------------------------- task wrapper (runs on workers)

def _timed(fn, *args):
    """Call a task; add its CPU seconds, wall seconds, pid and peak RSS (VmHWM, reset first) to its result."""
    import os as _os
    import time as _time

    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset VmHWM to the current RSS (Linux >= 4.0)
        reset = True
    except OSError:
        reset = False
    c0, w0 = _time.process_time(), _time.perf_counter()
    out = fn(*args)
    cpu, wall = _time.process_time() - c0, _time.perf_counter() - w0
    hwm = None
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(("VmHWM:", "VmRSS:")):
                    kb = int(line.split()[1])
                    if line.startswith("VmHWM:"):
                        hwm = kb / 1024.0
    except OSError:
        pass
    out = dict(out)
    out["_bench"] = {"cpu": cpu, "wall": wall, "pid": _os.getpid(), "peak_mb": hwm if reset else None,
                     "start": w0, "stop": w0 + wall}
    return out


def _maxrss_mb():
    import resource as _r

    return _r.getrusage(_r.RUSAGE_SELF).ru_maxrss / 1024.0


def _warm():
    """Import what the tasks import lazily (so the first timed task does not pay for it)."""
    import importlib

    for mod in ("depfusion.service.tasks", "depfusion.workers.depth", "scipy.sparse.linalg", "scipy.ndimage", "maxflow"):
        try:
            importlib.import_module(mod)
        except ImportError:
            pass
    return True


def _pid():
    import os as _os

    return _os.getpid()


# --------------------------------------------------------------------------- one fusion run, three ways

class Runner:
    """Runs the stages of a plan directly (``client=None``) or on a distributed Client, one barrier per stage."""

    def __init__(self, plan, client=None, tag=""):
        self.plan, self.client, self.tag = plan, client, tag

    def stage(self, name, calls):
        """``calls``: list of (key, fn, args). Returns (wall seconds, results)."""
        t0 = time.perf_counter()
        if self.client is None:
            results = [_timed(fn, *args) for _, fn, args in calls]
        else:
            futures = [self.client.submit(_timed, fn, *args, key=key + self.tag, pure=False) for key, fn, args in calls]
            if name == "equations":  # blocks stay on the workers (the depth task gets the futures)
                from distributed import wait

                with self.client.as_current():
                    wait(futures)
                results = futures
            else:
                results = self.client.gather(futures)
        return time.perf_counter() - t0, results

    def run(self, iterations):
        from depfusion.service.state import step_name
        from depfusion.service.tasks import (depth_task, discontinuity_task, equations_task, initialise_task, repair_task,
                                   visibility_task)

        plan = self.plan
        rec = {"stages": {}, "tasks": {}}

        def keep(stage_key, wall, results):
            rec["stages"][stage_key] = wall
            if results and not isinstance(results[0], dict):  # equations futures: fetch only the small stats
                results = self.client.gather([self.client.submit(lambda e: {"_bench": e["_bench"]}, f, pure=False)
                                              for f in results])
            rec["tasks"][stage_key] = [r["_bench"] for r in results]

        wall, res = self.stage("initialise", [(step_name("initialise", 0, c), initialise_task, (plan, c))
                                              for c in plan.main])
        keep("initialise-it000", wall, res)
        thresholds = {}
        for k in range(1, iterations + 1):
            wall, disc = self.stage("discontinuity", [(step_name("discontinuity", k, c), discontinuity_task,
                                                       (plan, k, c, thresholds.get(c))) for c in plan.main])
            keep(f"discontinuity-it{k:03d}", wall, disc)
            if k == 1:
                thresholds = {r["camera"]: r["threshold"] for r in disc}
            wall, eqs = self.stage("equations", [(step_name("equations", k, c), equations_task, (plan, k, c))
                                                 for c in plan.main])
            keep(f"equations-it{k:03d}", wall, eqs)
            wall, solve = self.stage("depth", [(step_name("depth", k), depth_task, (plan, k, eqs))])
            del eqs
            keep(f"depth-it{k:03d}", wall, solve)
            rec.setdefault("depth", []).append({x: solve[0][x] for x in ("unknowns", "equations", "nonzeros")})
            wall, rep = self.stage("repair", [(step_name("repair", k, p.name), repair_task, (plan, k, p.name))
                                              for p in plan.pairs])
            keep(f"repair-it{k:03d}", wall, rep)
            solve_r = {key: v for key, v in solve[0].items() if key != "_bench"}
            wall, vis = self.stage("visibility", [(step_name("visibility", k, c), visibility_task,
                                                   (plan, k, c, solve_r)) for c in plan.main])
            keep(f"visibility-it{k:03d}", wall, vis)
        return rec


def _proc_cpu(pids):
    import psutil

    total = 0.0
    for pid in pids:
        try:
            t = psutil.Process(pid).cpu_times()
            total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


def _cluster(n_workers, memory_limit):
    import logging

    import distributed

    import dask

    from depfusion.service.cluster import LOCAL_WORKER_CONFIG

    logging.getLogger("distributed").setLevel(logging.ERROR)
    with dask.config.set(LOCAL_WORKER_CONFIG):  # the workers `depfusion run` starts
        cluster = distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                           dashboard_address=":0", memory_limit=memory_limit,
                                           silence_logs=logging.ERROR)
    client = distributed.Client(cluster, set_as_default=False)
    client.wait_for_workers(n_workers)
    return cluster, client


def _summary(rec, iterations):
    st = rec["stages"]
    per_cam = sum(v for k, v in st.items() if k.split("-")[0] in PER_CAMERA)
    its = sum(v for k, v in st.items() if not k.startswith("initialise"))
    cpu = {k: sum(t["cpu"] for t in ts) for k, ts in rec["tasks"].items()}
    return {"per_camera_wall": per_cam, "iterations_wall": its, "stages": st, "task_cpu": cpu}


def _balance(rec):
    """Sum over per-camera stages of task CPU, and of the busier worker's task CPU."""
    tot = busiest = 0.0
    for k, ts in rec["tasks"].items():
        if k.split("-")[0] not in PER_CAMERA:
            continue
        per = {}
        for t in ts:
            per[t["pid"]] = per.get(t["pid"], 0.0) + t["cpu"]
        tot += sum(per.values())
        busiest += max(per.values())
    return tot, busiest


def bench(args) -> int:
    from depfusion.service.plan import make_plan
    from depfusion.storage.copying import copy_store
    from depfusion.storage.store import open_store
    from depfusion.workers.options import FusionOptions

    info, store_src = prepare(args.workdir, args.scene, seed=args.seed, num_cameras=args.num_cameras,
                              ppc=args.pairs_per_camera, width=args.width, height=args.height,
                              baseline=args.baseline_angle)
    run_dir = Path(args.workdir) / (store_src.stem + ".scaling.zarr")
    shutil.rmtree(run_dir, ignore_errors=True)
    copy_store(store_src, run_dir)
    store = open_store(run_dir, "r+")
    main = args.main_cameras.split(",") if args.main_cameras else None
    plan = make_plan(store, FusionOptions(num_iterations=args.iterations), main_cameras=main)
    n_corr = sum(info["matches"].values())
    print(f"scene {args.scene} {args.width}x{args.height}, {args.num_cameras} cameras, main {len(plan.main)} "
          f"({','.join(plan.main)}), {len(plan.pairs)} pairs used, {n_corr} correspondences; "
          f"iterations {args.iterations}, repeats {args.repeats}; cpus {os.cpu_count()}", flush=True)

    clusters = {}
    for n in (1, 2):
        clusters[n] = _cluster(n, args.memory_limit)
    worker_pids = {n: list(c.run(_pid).values()) for n, (_, c) in clusters.items()}
    _warm()
    for _, c in clusters.values():
        c.run(_warm)
    me = os.getpid()
    sampler = Sampler(me)  # RSS of this process (client + scheduler) and the workers, per mode
    sampler.start()
    runs = {"direct": [], "1w": [], "2w": []}
    loads = []
    try:
        for r in range(args.repeats):
            for mode in ("direct", "1w", "2w"):
                load0 = os.getloadavg()[0]
                sampler.mode = mode
                if mode == "direct":
                    c0 = time.process_time()
                    rec = Runner(plan).run(args.iterations)
                    rec["all_cpu"] = time.process_time() - c0
                else:
                    n = int(mode[0])
                    pids = [me] + worker_pids[n]
                    c0 = _proc_cpu(pids)
                    rec = Runner(plan, clusters[n][1], tag=f"-r{r}").run(args.iterations)
                    rec["all_cpu"] = _proc_cpu(pids) - c0
                rec["load"] = (load0, os.getloadavg()[0])
                loads.append(rec["load"][1])
                s = _summary(rec, args.iterations)
                rec.update(s)
                runs[mode].append(rec)
                print(f"repeat {r} {mode:>6}: per-camera stages {s['per_camera_wall']:7.2f} s, iterations "
                      f"{s['iterations_wall']:7.2f} s, process CPU {rec['all_cpu']:7.2f} s, load {rec['load'][0]:.1f}"
                      f"->{rec['load'][1]:.1f}  " + " ".join(f"{k}={v:.2f}" for k, v in s["stages"].items()),
                      flush=True)
    finally:
        sampler.stop_.set()
        for cl, c in clusters.values():
            c.close()
            cl.close()
    sampled = lambda mode, pid: sampler.peak.get((mode, pid), 0.0)  # noqa: E731

    med = lambda mode, key: statistics.median(r[key] for r in runs[mode])  # noqa: E731
    stage_keys = list(runs["direct"][0]["stages"])
    print()
    print(f"{'stage':<22}" + "".join(f"{m + ' wall':>12}" for m in runs) + f"{'2w/1w':>8}"
          + "".join(f"{m + ' cpu':>11}" for m in runs))
    for key in stage_keys:
        w = {m: statistics.median(r["stages"][key] for r in runs[m]) for m in runs}
        c = {m: statistics.median(r["task_cpu"][key] for r in runs[m]) for m in runs}
        print(f"{key:<22}" + "".join(f"{w[m]:>12.2f}" for m in runs) + f"{w['1w'] / max(w['2w'], 1e-9):>8.2f}"
              + "".join(f"{c[m]:>11.2f}" for m in runs))
    t1, t2 = med("1w", "per_camera_wall"), med("2w", "per_camera_wall")
    td, t1i = med("direct", "iterations_wall"), med("1w", "iterations_wall")
    speedup = t1 / t2
    overhead = (t1i - td) / td
    per_rep = [(a["per_camera_wall"] / b["per_camera_wall"]) for a, b in zip(runs["1w"], runs["2w"])]
    cpu_d, cpu_1 = med("direct", "all_cpu"), med("1w", "all_cpu")
    tot, busiest = map(sum, zip(*[_balance(r) for r in runs["2w"]]))
    task_cpu_1w = statistics.median(sum(v for k, v in r["task_cpu"].items() if k.split("-")[0] in PER_CAMERA)
                                    for r in runs["1w"])
    task_cpu_2w = statistics.median(sum(v for k, v in r["task_cpu"].items() if k.split("-")[0] in PER_CAMERA)
                                    for r in runs["2w"])
    print()
    print(f"per-camera stages wall: 1w {t1:.2f} s, 2w {t2:.2f} s -> speed-up {speedup:.2f} "
          f"(per repeat {', '.join(f'{x:.2f}' for x in per_rep)}); task CPU 1w {task_cpu_1w:.2f} s, "
          f"2w {task_cpu_2w:.2f} s (CPU inflation {task_cpu_2w / task_cpu_1w:.2f}x)")
    print(f"balance_speedup_2w (task CPU / busier worker's CPU, per-camera stages) = {tot / busiest:.2f}")
    print(f"iterations 1..{args.iterations} wall: direct {td:.2f} s, dask 1w {t1i:.2f} s -> overhead_frac "
          f"{overhead:+.3f}; initialise: direct {statistics.median(r['stages']['initialise-it000'] for r in runs['direct']):.2f} s")
    print(f"process CPU (driver+scheduler+workers) of a whole run: direct {cpu_d:.2f} s, 1w {cpu_1:.2f} s -> "
          f"cpu_overhead_frac {(cpu_1 - cpu_d) / cpu_d:+.3f}")
    depth_peaks = {m: max(t["peak_mb"] or 0 for r in runs[m] for k, ts in r["tasks"].items()
                          if k.startswith("depth") for t in ts) for m in ("1w", "2w")}
    task_peaks = {m: max(t["peak_mb"] or 0 for r in runs[m] for k, ts in r["tasks"].items()
                         if not k.startswith("depth") for t in ts) for m in ("1w", "2w")}
    task_peak = {}  # per worker pid: the largest task peak (VmHWM, reset before each task)
    for m in ("1w", "2w"):
        for r in runs[m]:
            for k, ts in r["tasks"].items():
                for t in ts:
                    task_peak[t["pid"]] = max(task_peak.get(t["pid"], 0.0), t["peak_mb"] or 0.0)
    w1 = ", ".join(f"{sampled('1w', p):.0f}" for p in worker_pids[1])
    w2 = ", ".join(f"{sampled('2w', p):.0f}" for p in worker_pids[2])
    print(f"peak RSS (sampled every 0.25 s): driver = client + scheduler during 1w runs {sampled('1w', me):.0f} MB, "
          f"2w runs {sampled('2w', me):.0f} MB, direct runs (all tasks in it) {sampled('direct', me):.0f} MB; "
          f"workers 1w {w1} MB, 2w {w2} MB")
    print(f"peak RSS per worker from its tasks' VmHWM: 1w {', '.join(f'{task_peak.get(p, 0):.0f}' for p in worker_pids[1])}"
          f" MB, 2w {', '.join(f'{task_peak.get(p, 0):.0f}' for p in worker_pids[2])} MB; depth reduction task "
          f"{depth_peaks['1w']:.0f} MB (1w) {depth_peaks['2w']:.0f} MB (2w); largest other task "
          f"{task_peaks['1w']:.0f} MB (1w) {task_peaks['2w']:.0f} MB (2w)")
    print(f"depth system: {runs['direct'][0]['depth']}")
    print(f"load average (1 min) during the runs: min {min(loads):.1f} median {statistics.median(loads):.1f} "
          f"max {max(loads):.1f} on {os.cpu_count()} cpus")
    if not args.keep_runs:
        shutil.rmtree(run_dir, ignore_errors=True)
    print(f"speedup_2w={speedup:.3f} overhead_frac={overhead:.3f}")
    return 0


# --------------------------------------------------------------------------- --large: the real service

class Sampler(threading.Thread):
    """Samples RSS of a process and all its descendants every ``period`` s."""

    def __init__(self, pid, period=0.25):
        super().__init__(daemon=True)
        self.pid, self.period = pid, period
        self.peak, self.names, self.stop_ = {}, {}, threading.Event()
        self.total_peak = 0.0
        self.mode = None  # when set, peaks are kept per (mode, pid)

    def run(self):
        import psutil

        try:
            root = psutil.Process(self.pid)
        except psutil.NoSuchProcess:
            return
        while not self.stop_.is_set():
            try:
                procs = [root] + root.children(recursive=True)
            except psutil.NoSuchProcess:
                break
            total = 0.0
            for p in procs:
                try:
                    rss = p.memory_info().rss / 2**20
                    if p.pid not in self.names:
                        cmd = " ".join(p.cmdline())
                        self.names[p.pid] = ("driver+scheduler" if p.pid == self.pid else
                                             "worker" if "multiprocessing" in cmd or "spawn" in cmd else
                                             cmd[:60])
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    continue
                total += rss
                key = p.pid if self.mode is None else (self.mode, p.pid)
                self.peak[key] = max(self.peak.get(key, 0.0), rss)
            self.total_peak = max(self.total_peak, total)
            self.stop_.wait(self.period)


def large(args) -> int:
    from depfusion.storage.store import open_store

    t0 = time.perf_counter()
    info, store_src = prepare(args.workdir, args.scene, seed=args.seed, num_cameras=args.num_cameras,
                              ppc=args.pairs_per_camera, width=args.width, height=args.height,
                              baseline=args.baseline_angle)
    print(f"scene prepared (cached) in {time.perf_counter() - t0:.0f} s: render {info['render_seconds']:.0f} s, "
          f"match {info['match_seconds']:.0f} s, ingest {info['ingest_seconds']:.0f} s", flush=True)
    src = open_store(store_src)
    cams = src.cameras()
    img_bytes = sum(c.width * c.height * 3 for c in cams)
    n_corr = sum(info["matches"].values())
    corr_bytes = n_corr * (3 * 8 + 2 * 2 * 4)  # X float64 (N,3) + xi, xj float32 (N,2)
    if args.main_cameras:
        main = args.main_cameras
    else:  # the thesis' St. Martin run: 4 main cameras; the middle ones of the arc
        mid = len(cams) // 2
        main = ",".join(c.id for c in cams[mid - 2: mid + 2])
    main_l = main.split(",")
    used = [p for p in info["matches"] if set(p.split("-")) & set(main_l)]
    print(f"{len(cams)} cameras {args.width}x{args.height}, {len(info['matches'])} pairs, {n_corr} correspondences "
          f"({n_corr / len(info['matches']):.0f} per pair); images {img_bytes / 2**20:.0f} MB decoded, "
          f"correspondences {corr_bytes / 2**20:.0f} MB; main cameras {main} use {len(used)} pairs, "
          f"{sum(info['matches'][p] for p in used)} correspondences", flush=True)
    out = Path(args.workdir) / (store_src.stem + ".large-run.zarr")
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "depfusion.service.cli", "run", str(store_src), "--out", str(out), "--iterations",
           str(args.iterations), "--workers", "2", "--threads-per-worker", "1", "--main-cameras", main]
    if args.memory_limit != "auto":
        cmd += ["--memory-limit", args.memory_limit]
    print("$ " + " ".join(cmd), flush=True)
    load0 = os.getloadavg()
    t1 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    sampler = Sampler(proc.pid)
    sampler.start()
    loads = []
    lines = []
    for line in proc.stdout:
        lines.append(line.rstrip())
        print("  | " + line.rstrip(), flush=True)
        loads.append(os.getloadavg()[0])
    rc = proc.wait()
    wall = time.perf_counter() - t1
    sampler.stop_.set()
    sampler.join()
    print(f"exit {rc}, {wall:.1f} s wall; load average {load0[0]:.1f} at start, {os.getloadavg()[0]:.1f} at end")
    log_file = out / "_job" / "log.jsonl"
    stages = {}
    if log_file.exists():
        for raw in log_file.read_text().splitlines():
            e = json.loads(raw)
            if e.get("event") == "stage":
                stages.setdefault(e["iteration"], {})[e["stage"]] = e
            elif e.get("event") == "iteration":
                stages.setdefault(e["iteration"], {})["_iteration"] = e
    for k, st in sorted(stages.items()):
        parts = []
        for s, e in st.items():
            if s == "_iteration":
                continue
            extra = ""
            if s == "depth":
                extra = f" [unknowns {e.get('unknowns')}, nnz {e.get('nonzeros')}, CG {e.get('solver_iterations')}]"
            parts.append(f"{s} {e.get('seconds', float('nan')):.1f} s (wall to {e.get('wall', float('nan')):.1f}){extra}")
        print(f"iteration {k}: " + "; ".join(parts))
    peaks = sorted(((sampler.names.get(pid, "?"), mb, pid) for pid, mb in sampler.peak.items()), key=lambda t: -t[1])
    print("peak RSS per process: " + ", ".join(f"{n} (pid {pid}) {mb:.0f} MB" for n, mb, pid in peaks if mb > 20))
    print(f"peak RSS sum over processes {sampler.total_peak:.0f} MB; all images + all correspondences "
          f"{(img_bytes + corr_bytes) / 2**20:.0f} MB")
    worker_peak = max((mb for n, mb, _ in peaks if n == "worker"), default=float("nan"))
    print(f"large: cameras={len(cams)} pairs={len(info['matches'])} correspondences={n_corr} wall_s={wall:.1f} "
          f"max_worker_rss_mb={worker_peak:.0f} images_mb={img_bytes / 2**20:.0f} exit={rc}")
    if not args.keep_runs and rc == 0:
        shutil.rmtree(out, ignore_errors=True)
    return rc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--large", action="store_true", help="the thesis' largest scene size through `depfusion run`")
    ap.add_argument("--scene", default="castle", choices=("castle", "relief", "vase"))
    ap.add_argument("--num-cameras", type=int, default=None, help="cameras on the arc (default 10; --large 34)")
    ap.add_argument("--width", type=int, default=None, help="default 480 (--large 544)")
    ap.add_argument("--height", type=int, default=None, help="default 360 (--large 408)")
    ap.add_argument("--pairs-per-camera", type=int, default=None, help="default 2 (--large 7)")
    ap.add_argument("--baseline-angle", type=float, default=None,
                    help="triangulation angle between arc neighbours, deg (default the scene's 10; --large 8)")
    ap.add_argument("--iterations", type=int, default=None, help="default 1 (--large 2)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--main-cameras", default=None, help="a,b,c (default automatic; --large the 4 middle ones)")
    ap.add_argument("--memory-limit", default="auto", help="per worker (default auto)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default="/tmp/depfusion-bench")
    ap.add_argument("--keep-runs", action="store_true")
    ap.add_argument("--prepare-only", action="store_true", help="only render, match and ingest the scene")
    args = ap.parse_args(argv)
    defaults = dict(num_cameras=34, width=544, height=408, pairs_per_camera=7, baseline_angle=8.0, iterations=2) \
        if args.large else dict(num_cameras=10, width=480, height=360, pairs_per_camera=2, baseline_angle=None,
                                iterations=1)
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.prepare_only:
        info, store = prepare(args.workdir, args.scene, seed=args.seed, num_cameras=args.num_cameras,
                              ppc=args.pairs_per_camera, width=args.width, height=args.height,
                              baseline=args.baseline_angle)
        print(f"{store}: {len(info['matches'])} pairs, {sum(info['matches'].values())} correspondences, "
              f"prepared in {info['scene_seconds']:.0f} s")
        return 0
    return large(args) if args.large else bench(args)


if __name__ == "__main__":
    sys.exit(main())
