"""The ``depfusion`` command line.

Every subcommand maps to one function in ``service`` or ``storage``; this
module only parses arguments, reports, and turns bad input
(:class:`storage.errors.InputError`) into a message on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from depfusion.storage.errors import InputError

log = logging.getLogger("depfusion")

EXIT_BAD_INPUT = 2


def _views(text: str) -> list[int]:
    """Parse ``13-31`` or ``13,15,20-22`` into a list of view numbers."""
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--views: {text!r} is not like 13-31 or 1,3,5-7") from None
    return out


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be in [0, 1)")
    return value


def cmd_validate(args) -> int:
    from depfusion.service.validate import summarize, summarize_store
    from depfusion.storage.store import open_input

    kind, obj = open_input(args.scene)
    print(summarize(obj) if kind == "scene" else summarize_store(obj))
    return 0


def _ingest_bar(items, what):
    """``service.ingest.ingest``'s ``each``: a progress bar of the images, then of the pairs, on a terminal."""
    from depfusion.service.bars import progress

    return progress(items, desc=f"ingest {what}", unit="pair" if what == "pairs" else "image")


def cmd_ingest(args) -> int:
    from depfusion.service.ingest import ingest

    store = ingest(args.scene, args.out, overwrite=args.overwrite, each=_ingest_bar)
    print(f"wrote store {store}")
    return 0


def cmd_import_middlebury(args) -> int:
    from depfusion.storage.middlebury import import_middlebury

    scene = import_middlebury(args.par_file, args.images, args.out, views=args.views, overwrite=args.overwrite)
    print(f"wrote scene {scene.root}: {len(scene.cameras)} cameras")
    return 0


def cmd_import_colmap(args) -> int:
    from depfusion.storage.colmap import import_colmap

    scene = import_colmap(args.model_dir, args.images, args.out, overwrite=args.overwrite)
    print(f"wrote scene {scene.root}: {len(scene.cameras)} cameras")
    return 0


def cmd_import_colmap_dense(args) -> int:
    from depfusion.service.depth_import import import_colmap_dense

    print(import_colmap_dense(args.workspace, args.out, depth_kind=args.depth_kind, **_depth_import_kwargs(args)))
    return 0


def cmd_import_depth_maps(args) -> int:
    from depfusion.service.depth_import import import_depth_maps

    print(import_depth_maps(args.folder, args.out, **_depth_import_kwargs(args)))
    return 0


def _depth_import_kwargs(args) -> dict:
    return {"max_pairs_per_camera": args.max_pairs_per_camera, "depth_tolerance": args.depth_tolerance,
            "max_reprojection": args.max_reprojection, "overwrite": args.overwrite}


def cmd_match(args) -> int:
    from depfusion.service.match import match_scene

    report = match_scene(
        args.scene,
        pairs=args.pairs,
        max_pairs_per_camera=args.max_pairs_per_camera,
        dark_threshold=args.dark_threshold,
    )
    print(report)
    return 0


def cmd_synth(args) -> int:
    from depfusion.service.synth import SynthError, make_synthetic, write_colmap_copies
    from depfusion.storage.colmap_dense import check_workspace_out

    outs = {"--colmap": args.colmap, "--colmap-dense": args.colmap_dense}
    for flag, folder in outs.items():  # before anything is rendered: bad outputs leave nothing behind
        if folder is not None:
            check_workspace_out(folder, args.overwrite, flag)
            if Path(folder).absolute() == Path(args.out).absolute():
                raise SynthError(f"{folder}: {flag} = {str(folder)!r}: the same folder as --out")
    if not 0.0 <= args.depth_noise < 0.1:
        raise SynthError(f"synth: --depth-noise = {args.depth_noise!r}: must be a fraction in [0, 0.1)")
    scene = make_synthetic(
        args.name,
        args.out,
        seed=args.seed,
        perturb_centres=args.perturb_centres,
        perturb_cameras=args.perturb_cameras,
        width=args.width,
        height=args.height,
        num_cameras=args.num_cameras,
        overwrite=args.overwrite,
    )
    print(f"wrote scene {scene.root}: {len(scene.cameras)} cameras, {len(scene.pairs)} pairs")
    if args.colmap is not None or args.colmap_dense is not None:
        for folder in write_colmap_copies(scene.root, colmap=args.colmap, colmap_dense=args.colmap_dense,
                                          depth_noise=args.depth_noise, seed=args.seed, overwrite=args.overwrite):
            print(f"wrote {'COLMAP dense workspace' if folder == args.colmap_dense else 'COLMAP sparse model'} {folder}")
    return 0


def _camera_list(text: str) -> list[str]:
    ids = [t for t in text.split(",") if t]
    if not ids:
        raise argparse.ArgumentTypeError(f"{text!r} names no camera; use a,b,c")
    return ids


def _location(text: str):
    """A store or scene argument: an fsspec URL (``s3://...``, ``file://...``) stays a string, else a Path."""
    return text if "://" in text else Path(text)


def _fusion_options(args):
    from depfusion.storage.config import ConfigError, read_config
    from depfusion.workers.options import FusionOptions

    values = read_config(args.config) if args.config else {}
    if args.iterations is not None:
        values["num_iterations"] = args.iterations
    if args.order is not None:
        values["surface_order"] = args.order
    try:
        return FusionOptions.from_dict(values, source=str(args.config or "command line"))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _cluster_spec(args):
    from depfusion.service.cluster import ClusterSpec

    return ClusterSpec(
        scheduler=args.scheduler,
        workers=args.workers,
        threads_per_worker=args.threads_per_worker,
        memory_limit=args.memory_limit,
        tls_config=None if args.tls_config is None else str(args.tls_config),
    )


def _prepare_store(args):
    """Ingest a scene (or copy a store) into ``--out``; the store location."""
    from depfusion.service.ingest import ingest
    from depfusion.storage.copying import copy_store
    from depfusion.storage.store import open_input, same_location

    kind, _ = open_input(args.input)
    if kind == "scene":
        return ingest(args.input, args.out, overwrite=args.overwrite, each=_ingest_bar)
    if not same_location(args.input, args.out):
        return copy_store(args.input, args.out, overwrite=args.overwrite)
    return args.out


def _print_iteration(entry):
    labels = entry["labels"]
    line = f"iteration {entry['iteration']:>2}: hidden {labels[0]:,} interpolated {labels[1]:,} data {labels[2]:,}"
    if entry["iteration"] > 0:
        s = entry["solver"]
        shift = max(entry["centre_shift"].values(), default=0.0)
        line += (
            f" | repaired {entry['repaired']:,} split {entry['split']:,} | solve {s['method']} "
            f"{s['iterations']} it, residual {s['relative_residual']:.1e}"
            + (f", {entry['fixed']:,} depths fixed (5.3)" if entry.get("fixed") else "")
            + f" | max centre shift {shift:.3g} | {entry['seconds']['wall']:.1f} s"
        )
    print(line, flush=True)


EXIT_FAILED, EXIT_CANCELLED = 1, 3


def _drive(store, **kwargs) -> int:
    """Run a job in this process (run, resume, or a detached driver), reporting how it ended."""
    from depfusion.service.fusion import FusionStopped, SchedulerLost
    from depfusion.service.jobs import LeaseLost, run_job

    def started(record):
        print(f"job {record['job_id']} on {record['store']}", flush=True)
        if record.get("dashboard"):
            print(f"dashboard: {record['dashboard']}", flush=True)

    try:
        result, record = run_job(store, progress=_print_iteration, on_start=started, **kwargs)
    except FusionStopped as exc:
        print(f"depfusion {kwargs.get('resume') and 'resume' or 'run'}: job cancelled ({exc}); "
              f"`depfusion resume {store}` continues it", file=sys.stderr)
        return EXIT_CANCELLED
    except SchedulerLost as exc:
        print(f"depfusion: {exc}; the committed iterations are kept: `depfusion resume {store}` continues",
              file=sys.stderr)
        return EXIT_FAILED
    except LeaseLost as exc:
        print(f"depfusion: {exc}", file=sys.stderr)
        return EXIT_FAILED
    state = "converged" if result.converged else "stopped"
    resumed = f" (resumed after iteration {result.resumed_from})" if result.resumed_from is not None else ""
    print(f"fused {store}: main cameras {', '.join(result.main)}; {state} after {result.iterations} iterations"
          f"{resumed}, {result.seconds:.1f} s", flush=True)
    return 0


def cmd_run(args) -> int:
    if args.job_id is not None:  # the detached driver started by `depfusion submit`, with its lock's token
        token = os.environ.pop("DEPFUSION_LOCK_TOKEN", None)
        return _drive(args.out, job_id=args.job_id, adopt=True, adopt_token=token, cluster=_cluster_spec(args))
    options = _fusion_options(args)
    cluster = _cluster_spec(args).check()  # before the store is made: bad flags leave nothing behind
    store = _prepare_store(args)
    return _drive(store, options=options, main_cameras=args.main_cameras, cluster=cluster, progress_bar=True)


def cmd_submit(args) -> int:
    from depfusion.service.jobs import submit_job

    options = _fusion_options(args)
    cluster = _cluster_spec(args).check()  # before the store is made: bad flags leave nothing behind
    store = _prepare_store(args)
    record = submit_job(store, options, main_cameras=args.main_cameras, cluster=cluster, verbose=args.verbose)
    print(record["job_id"])
    print(f"submitted job {record['job_id']} on {record['store']} (driver pid {record['pid']}, log "
          f"{record['log_file']}); `depfusion status {record['store']}`", file=sys.stderr)
    return 0


def cmd_resume(args) -> int:
    if args.detach:
        from depfusion.service.jobs import submit_job

        record = submit_job(args.store, cluster=_cluster_spec(args), resume=True, verbose=args.verbose)
        print(record["job_id"])
        return 0
    return _drive(args.store, resume=True, cluster=_cluster_spec(args), progress_bar=True)


def cmd_unlock(args) -> int:
    from depfusion.service.lease import unlock
    from depfusion.storage.store import open_store

    print(unlock(open_store(args.store, "r+"), confirmed=args.yes))
    return 0


def cmd_status(args) -> int:
    import json

    from depfusion.service.jobs import format_status, job_status

    status = job_status(args.store)
    print(json.dumps(status, sort_keys=True) if args.json else format_status(status))
    return 0


def cmd_cancel(args) -> int:
    from depfusion.service.jobs import cancel_job, format_status

    status = cancel_job(args.store, wait=args.wait)
    print(format_status(status))
    return 0 if status["state"] == "cancelled" else EXIT_FAILED


def _keep_ratio(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be in (0, 1], the fraction of triangles kept")
    return value


def _default_export(store, format) -> Path:
    """STORE with the format's suffix (a folder ``STORE-colmap-dense`` for colmap-dense), beside a local
    store; in the current folder for a URL store."""
    path = Path(str(store).rstrip("/").rsplit("/", 1)[-1]) if isinstance(store, str) else Path(store)
    if format == "colmap-dense":
        return path.with_name(f"{path.stem}-colmap-dense")
    return path.with_suffix(f".{format or 'ply'}")


def cmd_export(args) -> int:
    from depfusion.service.export import export

    summary = export(
        args.store,
        args.out or _default_export(args.store, args.format),
        format=args.format,
        overwrite=args.overwrite,
        redundancy_removal=False if args.no_redundancy_removal else None,
        cameras=args.cameras,
        simplify=args.simplify,
        y_up=args.y_up,
        points=args.points,
    )
    print(summary)
    return 0


def cmd_evaluate(args) -> int:
    import json

    from depfusion.service.evaluate import evaluate, format_table

    report = evaluate(args.result, args.gt, taus=args.tau, scene=args.scene, min_views=args.min_views)
    print(json.dumps(report, allow_nan=False) if args.json else format_table(report))
    return 0


def cmd_report(args) -> int:
    from depfusion.service.report import build_report

    summary = build_report(
        args.store, args.out, cameras=args.cameras, dpi=args.dpi, processes=args.processes,
        model=not args.no_3d, simplify=args.simplify,
    )
    print(summary)
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse, with ``--output`` read as ``--out`` (the spelling ``export`` and ``report`` used before)."""

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else list(args)
        args = ["--out" if a == "--output" else "--out=" + a[9:] if a.startswith("--output=") else a for a in args]
        return super().parse_known_args(args, namespace)


_COMMON = argparse.ArgumentParser(add_help=False)
_COMMON.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                     help="log progress to stderr (also accepted before the command)")


def _command(sub, name, help, func=None):
    p = sub.add_parser(name, help=help, description=help, parents=[_COMMON])
    if func is not None:
        p.set_defaults(func=func)
    return p


def _out(p, help, *, type=Path, required=True):
    p.add_argument("-o", "--out", type=type, required=required, default=None, help=help)


def _overwrite(p, what="a depfusion scene at --out (never another folder)"):
    p.add_argument("--overwrite", action="store_true", help=f"replace {what}")


def _add_import(sub):
    p = _command(sub, "import", "make a scene from another tool's calibration or depth maps")
    isub = p.add_subparsers(dest="source", required=True, metavar="SOURCE")
    q = _command(isub, "middlebury", "a Middlebury multi-view *_par.txt", cmd_import_middlebury)
    q.add_argument("par_file", type=Path, help="the *_par.txt camera file")
    q.add_argument("--images", type=Path, required=True, help="folder holding the images it names")
    _out(q, "scene folder to create")
    q.add_argument("--views", type=_views, default=None, help="view numbers to keep, e.g. 13-31 (default: all with images)")
    _overwrite(q)
    q = _command(isub, "colmap", "a COLMAP sparse model (text or binary)", cmd_import_colmap)
    q.add_argument("model_dir", type=Path, help="folder with cameras/images/points3D .txt or .bin")
    q.add_argument("--images", type=Path, required=True, help="folder holding the images")
    _out(q, "scene folder to create")
    _overwrite(q)
    q = _command(isub, "colmap-dense", "a COLMAP dense workspace: its depth maps become the pairs' matches",
                 cmd_import_colmap_dense)
    q.add_argument("workspace", type=Path, help="folder with images/, sparse/ and stereo/depth_maps/")
    q.add_argument("--depth-kind", choices=("geometric", "photometric"), default=None,
                   help="depth maps to read (default: each image's geometric map, else its photometric one)")
    _depth_import_options(q)
    q = _command(isub, "depth-maps", "a folder of images, MVSNet cameras (cams/*_cam.txt) and PFM/NPY depth maps",
                 cmd_import_depth_maps)
    q.add_argument("folder", type=Path, help="folder with images/, cams/ and depths/ (docs/importers.md)")
    _depth_import_options(q)


def _depth_import_options(q):
    _out(q, "scene folder to create")
    q.add_argument("--max-pairs-per-camera", type=int, default=2, help="pairs chosen per camera (default 2)")
    q.add_argument("--depth-tolerance", type=float, default=0.01,
                   help="largest relative difference of the two depth maps at a kept correspondence (default 0.01)")
    q.add_argument("--max-reprojection", type=float, default=1.0,
                   help="largest forward-backward reprojection distance in pixels (default 1)")
    _overwrite(q)


def _dark_threshold(text: str):
    if text == "auto":
        return text
    try:
        return _fraction(text)
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"{exc}, or 'auto'") from None


def _add_match(sub):
    p = _command(sub, "match", "choose pairs and run dense stereo matching (SGBM) into the scene", cmd_match)
    p.add_argument("scene", type=Path, help="scene folder")
    p.add_argument("--pairs", default="auto", help="'auto' or a file of 'camA camB' lines (default auto)")
    p.add_argument("--max-pairs-per-camera", type=int, default=2, help="pairs chosen per camera with --pairs auto (default 2)")
    p.add_argument("--dark-threshold", type=_dark_threshold, default="auto", metavar="auto|F",
                   help="never match pixels whose brightest channel is below this share of white; 'auto' (default) "
                        "applies 0.22 only to images whose border is a uniform near-black backdrop (as Middlebury's) "
                        "and says so; 0 = off")


def _cluster_options(p):
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="tcp://HOST:PORT or tls://HOST:PORT of a running dask scheduler; threads, processes or "
                        "sync for dask's in-process schedulers (default: a local cluster of processes on 127.0.0.1)")
    p.add_argument("--workers", type=int, default=None, help="local cluster: worker processes (default: one per core)")
    p.add_argument("--threads-per-worker", type=int, default=None, help="local cluster: threads per worker (default 1)")
    p.add_argument("--memory-limit", default=None, help="local cluster: memory per worker, e.g. 2GiB (default: auto)")
    p.add_argument("--tls-config", type=Path, default=None, help="JSON file naming ca_file, cert, key (see docs/service.md)")


_ORDER_HELP = ("surface model of the depth equations (thesis 2.3): 0 constant (fronto-parallel planes), 1 planar "
               "(slanted planes), 2 quadratic surface (default 2)")


def _fusion_options_args(p):
    from depfusion.workers.options import FusionOptions

    p.add_argument("input", type=_location, help="scene folder or depfusion store (path or fsspec URL)")
    _out(p, "output store, a path or URL (a scene is ingested into it)", type=_location)
    p.add_argument("--iterations", type=int, default=None, help=f"iterations (default {FusionOptions.num_iterations}, thesis 3.7); stops earlier on convergence")
    p.add_argument("--main-cameras", type=_camera_list, default=None, help="main cameras a,b,c (default: every camera with a pair; see the camera_selection and max_main_cameras options)")
    p.add_argument("--order", type=int, choices=(0, 1, 2), default=None, help=_ORDER_HELP)
    p.add_argument("--config", type=Path, default=None, help="JSON file of options (see docs/fusion.md)")
    _overwrite(p, "an existing --out store")
    _cluster_options(p)


def _add_jobs(sub):
    p = _command(sub, "run", "fuse a scene or store into depth and visibility maps (thesis ch. 3)", cmd_run)
    _fusion_options_args(p)
    p.add_argument("--job-id", default=None, help=argparse.SUPPRESS)  # the detached driver of `submit`
    p = _command(sub, "submit", "like run, but detached: prints the job id and returns at once", cmd_submit)
    _fusion_options_args(p)
    p = _command(sub, "status", "state, iteration, stage, progress and last error of a store's job", cmd_status)
    p.add_argument("store", type=_location, help="the job's store (path or URL)")
    p.add_argument("--json", action="store_true", help="one JSON object (state, iteration, stage, committed_iterations, error, ...)")
    p = _command(sub, "cancel", "stop a store's running job cleanly (it can be resumed)", cmd_cancel)
    p.add_argument("store", type=_location, help="the job's store (path or URL)")
    p.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the driver to stop (default 60)")
    p = _command(sub, "resume", "continue a killed or cancelled job from its last committed iteration", cmd_resume)
    p.add_argument("store", type=_location, help="the job's store (path or URL)")
    p.add_argument("--detach", action="store_true", help="run detached, like submit")
    _cluster_options(p)
    p = _command(sub, "unlock", "remove a store's stale or damaged lock, saying whose it was", cmd_unlock)
    p.add_argument("store", type=_location, help="the store (path or URL)")
    p.add_argument("--yes", action="store_true", help="really remove it (a live lock is never removed)")


def _add_export(sub):
    from depfusion.service.export import FORMATS

    p = _command(sub, "export", "write the fused surface as a mesh or point cloud (PLY, glTF binary, OBJ, VRML) "
                 "or as a COLMAP dense workspace", cmd_export)
    p.add_argument("store", type=_location, help="a fused store (path or fsspec URL)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="output format (default: the suffix of -o; ply without -o); with -o a file, it must agree "
                        "with the suffix; a folder output (colmap-dense) has no suffix and needs it")
    p.add_argument("--points", action="store_true",
                   help="ply: a point cloud with normals and colours (no faces), e.g. for Poisson reconstruction")
    p.add_argument("--simplify", type=_keep_ratio, default=None, metavar="RATIO",
                   help="quadric decimation per camera keeping this fraction of the triangles, 0 < RATIO <= 1")
    p.add_argument("--y-up", action="store_true", help="glb: rotate the root node so the cameras' mean up is +y")
    _out(p, "file (or, for colmap-dense, folder) to write (default: STORE with the format's suffix)", required=False)
    _overwrite(p, "an existing output file (or a workspace depfusion wrote)")
    p.add_argument("--cameras", type=_camera_list, default=None, help="only these main cameras")
    p.add_argument("--no-redundancy-removal", action="store_true", help="keep every camera's full surface (skip thesis 3.8.1)")


def _add_synth(sub):
    p = _command(sub, "synth", "render a synthetic scene with exact ground truth", cmd_synth)
    p.add_argument("name", help="scene kind: castle, relief or vase")
    _out(p, "scene folder to create")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--perturb-centres", type=_fraction, default=0.0, metavar="FRACTION",
                   help="move the written camera centres by this fraction of the mean depth, after matching")
    p.add_argument("--perturb-cameras", type=_camera_list, default=None, metavar="A,B",
                   help="perturb only these cameras' centres (default: all)")
    p.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height in pixels (default 480)")
    p.add_argument("--num-cameras", type=int, default=6, help="cameras on the arc (default 6)")
    p.add_argument("--colmap", type=Path, default=None, metavar="DIR",
                   help="also write the scene as a COLMAP sparse model (text) with its images: DIR/sparse, DIR/images")
    p.add_argument("--colmap-dense", type=Path, default=None, metavar="DIR",
                   help="also write a COLMAP dense workspace whose depth maps are the true ones (see --depth-noise)")
    p.add_argument("--depth-noise", type=float, default=0.0, metavar="SIGMA",
                   help="--colmap-dense: relative noise of the depth maps, e.g. 0.005 (default 0: exact)")
    _overwrite(p, "a depfusion scene at --out and folders depfusion wrote at --colmap / --colmap-dense")


def _add_evaluate(sub):
    p = _command(sub, "evaluate", "score a mesh or fused store against the true surface (docs/evaluation.md)", cmd_evaluate)
    p.add_argument("result", type=_location, help="RESULT: a .ply or .glb mesh or point cloud, or a fused store (path or URL)")
    p.add_argument("--gt", type=Path, default=None,
                   help="the true surface GT.ply (ASCII or binary, mesh or points) or GT.glb (default SCENE/gt/mesh.ply)")
    p.add_argument("--tau", action="append", default=None, metavar="T",
                   help="threshold in world units, or a percentage of the mean camera depth like 0.5%%; "
                        "repeat for several (default 0.5%% and 1%%)")
    p.add_argument("--scene", type=Path, default=None,
                   help="scene folder with cameras and gt/ (default: the store's source scene, or the folder of gt/)")
    p.add_argument("--min-views", type=int, default=1, metavar="N",
                   help="true surface counts as seen when N cameras see it (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def _add_report(sub):
    p = _command(sub, "report", "write PNG figures (thesis Figs. 3.2-3.14), convergence plots and index.html "
                 "with a 3D view", cmd_report)
    p.add_argument("store", type=_location, help="a fused store (path or fsspec URL)")
    _out(p, "report folder to create (a previous report there is replaced)")
    p.add_argument("--cameras", type=_camera_list, default=None, help="only these main cameras")
    p.add_argument("--dpi", type=int, default=72, help="figure resolution (default 72)")
    p.add_argument("--processes", type=int, default=1, help="cameras drawn in parallel processes (default 1)")
    p.add_argument("--simplify", type=_keep_ratio, default=None, metavar="RATIO",
                   help="keep this fraction of the 3D view's triangles (quadric decimation), 0 < RATIO <= 1")
    p.add_argument("--no-3d", action="store_true", help="no 3D view (skip the GLB export)")


def _version() -> str:
    from depfusion import __version__

    return __version__


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="depfusion",
        description="Fuse pairwise stereo matches into consistent depth maps and a textured mesh (Tylecek 2008).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    parser.add_argument("--version", action="version", version=f"depfusion {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = _command(sub, "validate", "check a scene (or a store) and print a one-screen summary", cmd_validate)
    p.add_argument("scene", type=_location, help="scene folder (with scene.json) or a depfusion zarr store (path or URL)")
    p = _command(sub, "ingest", "write a scene into a zarr v3 store", cmd_ingest)
    p.add_argument("scene", type=Path, help="scene folder")
    _out(p, "store to create, e.g. OUT.zarr (a path or an fsspec URL)", type=_location)
    _overwrite(p, "an existing store")
    _add_import(sub)
    _add_match(sub)
    _add_jobs(sub)
    _add_export(sub)
    _add_synth(sub)
    _add_evaluate(sub)
    _add_report(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    from depfusion.service.memory import small_pages

    small_pages()  # this process' arrays too (export, in-process schedulers): see service/memory.py
    try:
        return args.func(args)
    except InputError as exc:
        print(f"depfusion {args.command}: error:\n{exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
