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
        width=args.width,
        height=args.height,
        num_cameras=args.num_cameras,
        overwrite=args.overwrite,
    )
    print(f"wrote scene {scene.root}: {len(scene.cameras)} cameras, {len(scene.pairs)} pairs")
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
