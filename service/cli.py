"""The ``depfusion`` command line.

Every subcommand maps to one function in ``service`` or ``storage``; this
module only parses arguments, reports, and turns bad input
(:class:`storage.errors.InputError`) into a message on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from storage.errors import InputError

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
    from service.validate import summarize, summarize_store
    from storage.store import open_input

    kind, obj = open_input(args.scene)
    print(summarize(obj) if kind == "scene" else summarize_store(obj))
    return 0


def cmd_ingest(args) -> int:
    from storage.store import ingest

    store = ingest(args.scene, args.out, overwrite=args.overwrite)
    print(f"wrote store {store}")
    return 0


def cmd_import_middlebury(args) -> int:
    from storage.middlebury import import_middlebury

    scene = import_middlebury(args.par_file, args.images, args.out, views=args.views, overwrite=args.overwrite)
    print(f"wrote scene {scene.root}: {len(scene.cameras)} cameras")
    return 0


def cmd_import_colmap(args) -> int:
    from storage.colmap import import_colmap

    scene = import_colmap(args.model_dir, args.images, args.out, overwrite=args.overwrite)
    print(f"wrote scene {scene.root}: {len(scene.cameras)} cameras")
    return 0


def cmd_match(args) -> int:
    from service.match import match_scene

    report = match_scene(
        args.scene,
        pairs=args.pairs,
        max_pairs_per_camera=args.max_pairs_per_camera,
        dark_threshold=args.dark_threshold,
    )
    print(report)
    return 0


def cmd_synth(args) -> int:
    from service.synth import make_synthetic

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
    return 0


def _camera_list(text: str) -> list[str]:
    ids = [t for t in text.split(",") if t]
    if not ids:
        raise argparse.ArgumentTypeError(f"{text!r} names no camera; use a,b,c")
    return ids


def cmd_run(args) -> int:
    from service.fusion import run_fusion
    from storage.config import ConfigError, read_config
    from storage.store import copy_store, ingest, open_input
    from workers.options import FusionOptions

    values = read_config(args.config) if args.config else {}
    if args.iterations is not None:
        values["num_iterations"] = args.iterations
    if args.order is not None:
        values["surface_order"] = args.order
    try:
        options = FusionOptions.from_dict(values, source=str(args.config or "command line"))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    kind, obj = open_input(args.input)
    if kind == "scene":
        store = ingest(args.input, args.out, overwrite=args.overwrite)
    elif Path(args.input).resolve() != Path(args.out).resolve():
        store = copy_store(args.input, args.out, overwrite=args.overwrite)
    else:
        store = Path(args.out)

    def progress(entry):
        labels = entry["labels"]
        line = f"iteration {entry['iteration']:>2}: hidden {labels[0]:,} interpolated {labels[1]:,} data {labels[2]:,}"
        if entry["iteration"] > 0:
            s = entry["solver"]
            shift = max(entry["centre_shift"].values(), default=0.0)
            line += (
                f" | repaired {entry['repaired']:,} split {entry['split']:,} | solve {s['method']} "
                f"{s['iterations']} it, residual {s['relative_residual']:.1e} | max centre shift {shift:.3g}"
                f" | {entry['seconds']['wall']:.1f} s"
            )
        print(line, flush=True)

    result = run_fusion(store, options, main_cameras=args.main_cameras, scheduler=args.scheduler, progress=progress)
    state = "converged" if result.converged else "stopped"
    print(f"fused {store}: main cameras {', '.join(result.main)}; {state} after {result.iterations} iterations, {result.seconds:.1f} s")
    return 0


def cmd_export(args) -> int:
    from service.export import export_mesh

    out = args.output or Path(args.store).with_suffix(f".{args.format}")
    summary = export_mesh(
        args.store, out, format=args.format, redundancy_removal=not args.no_redundancy_removal, cameras=args.cameras
    )
    print(summary)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="depfusion",
        description="Fuse pairwise stereo matches into consistent depth maps and a textured mesh (Tylecek 2008).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("validate", help="check a scene (or a store) and print a one-screen summary")
    p.add_argument("scene", type=Path, help="scene folder (with scene.json) or a depfusion zarr store")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("ingest", help="write a scene into a zarr v3 store")
    p.add_argument("scene", type=Path, help="scene folder")
    p.add_argument("--out", type=Path, required=True, help="store to create, e.g. OUT.zarr")
    p.add_argument("--overwrite", action="store_true", help="replace an existing store")
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser("import", help="make a scene from another tool's calibration")
    isub = p.add_subparsers(dest="source", required=True, metavar="SOURCE")
    q = isub.add_parser("middlebury", help="a Middlebury multi-view *_par.txt")
    q.add_argument("par_file", type=Path, help="the *_par.txt camera file")
    q.add_argument("--images", type=Path, required=True, help="folder holding the images it names")
    q.add_argument("--out", type=Path, required=True, help="scene folder to create")
    q.add_argument("--views", type=_views, default=None, help="view numbers to keep, e.g. 13-31 (default: all with images)")
    q.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    q.set_defaults(func=cmd_import_middlebury)
    q = isub.add_parser("colmap", help="a COLMAP sparse model (text or binary)")
    q.add_argument("model_dir", type=Path, help="folder with cameras/images/points3D .txt or .bin")
    q.add_argument("--images", type=Path, required=True, help="folder holding the images")
    q.add_argument("--out", type=Path, required=True, help="scene folder to create")
    q.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    q.set_defaults(func=cmd_import_colmap)

    p = sub.add_parser("match", help="choose pairs and run dense stereo matching (SGBM) into the scene")
    p.add_argument("scene", type=Path, help="scene folder")
    p.add_argument("--pairs", default="auto", help="'auto' or a file of 'camA camB' lines")
    p.add_argument("--max-pairs-per-camera", type=int, default=2, help="pairs chosen per camera with --pairs auto (default 2)")
    p.add_argument(
        "--dark-threshold",
        type=float,
        default=0.22,
        help="ignore pixels whose brightest channel is below this share of white (near-black backgrounds); 0 = off",
    )
    p.set_defaults(func=cmd_match)

    p = sub.add_parser("run", help="fuse a scene or store into depth and visibility maps (thesis ch. 3)")
    p.add_argument("input", type=Path, help="scene folder or depfusion store")
    p.add_argument("--out", type=Path, required=True, help="output store (a scene is ingested into it)")
    p.add_argument("--iterations", type=int, default=None, help="iterations (default 10, thesis 3.7); stops earlier on convergence")
    p.add_argument("--main-cameras", type=_camera_list, default=None, help="main cameras a,b,c (default: automatic, thesis 3.2)")
    p.add_argument("--order", type=int, choices=(0, 1, 2), default=None, help="surface model order (default 2)")
    p.add_argument("--config", type=Path, default=None, help="JSON file of options (see docs/fusion.md)")
    p.add_argument("--scheduler", choices=("threads", "processes", "sync"), default="threads", help="local dask scheduler")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out store")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("export", help="write the fused surface as a mesh (PLY or VRML)")
    p.add_argument("store", type=Path, help="a fused store")
    p.add_argument("--format", choices=("ply", "wrl"), default="ply", help="mesh format (default ply)")
    p.add_argument("-o", "--output", type=Path, default=None, help="file to write (default: STORE with the format's suffix)")
    p.add_argument("--cameras", type=_camera_list, default=None, help="only these main cameras")
    p.add_argument("--no-redundancy-removal", action="store_true", help="keep every camera's full surface (skip thesis 3.8.1)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("synth", help="render a synthetic scene with exact ground truth")
    p.add_argument("name", help="scene kind: castle, relief or vase")
    p.add_argument("--out", type=Path, required=True, help="scene folder to create")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--perturb-centres",
        type=_fraction,
        default=0.0,
        metavar="FRACTION",
        help="move the written camera centres by this fraction of the mean depth, after matching",
    )
    p.add_argument(
        "--perturb-cameras",
        type=_camera_list,
        default=None,
        metavar="A,B",
        help="perturb only these cameras' centres (default: all)",
    )
    p.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height in pixels (default 480)")
    p.add_argument("--num-cameras", type=int, default=6, help="cameras on the arc (default 6)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.set_defaults(func=cmd_synth)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        return args.func(args)
    except InputError as exc:
        print(f"depfusion {args.command}: error:\n{exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
