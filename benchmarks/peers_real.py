"""Section 5 of benchmarks/peers.py: real data without ground truth (Middlebury templeRing and dino).

For each data set: import (``depfusion import middlebury``) into the work
folder, match (``depfusion match``), run depfusion and the peers on the same
input, then the silhouette consistency of every result
(``workers.matching.silhouette.silhouette_consistency``): the share of its vertices
that project inside the object's silhouette in every view that sees them,
silhouettes by the Middlebury recipe (``workers.matching.silhouette.silhouette_mask``:
threshold 0.19, dilate 10 px, erode 7 px). The images are read from
``../shared/data/middlebury`` and never copied into the repository.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
MIDDLEBURY = REPO.parent / "shared" / "data" / "middlebury"

#: (label, par file, views): templeRing 13-31 as the issue asks; dino: its first 16 views (time budget)
DATASETS = (
    ("templeRing", MIDDLEBURY / "templeRing" / "templeR_par.txt", "13-31"),
    ("dino", MIDDLEBURY / "dino" / "dino_par.txt", "1-16"),
)


def _depfusion(*args):
    subprocess.run([str(Path(sys.executable).parent / "depfusion"), *map(str, args)], check=True, cwd=REPO,
                   stdout=subprocess.DEVNULL)


def silhouette_scores(ply, scene_root):
    from depfusion.storage.results import read_result_mesh
    from depfusion.storage.scene import load_scene
    from depfusion.storage import images as img_io
    from depfusion.workers.matching.silhouette import silhouette_consistency, silhouette_mask

    scene = load_scene(scene_root)
    cams = [(c.K, c.R, c.C) for c in scene.cameras]
    masks = [silhouette_mask(img_io.read_image(Path(scene_root) / c.image)) for c in scene.cameras]
    V, _ = read_result_mesh(ply)
    return silhouette_consistency(V, cams, masks)


def real_data(work, settings, run_child, methods=("depfusion", "mean_depth", "tsdf", "colmap", "raw_points")):
    rows = []
    print("| data | method | vertices | inside every silhouette | views per vertex | seconds | peak MB |\n"
          "|---|---|---|---|---|---|---|", flush=True)
    for label, par, views in DATASETS:
        base = Path(work) / "real" / label
        scene = base / "scene"
        if not (scene / "scene.json").is_file():
            _depfusion("import", "middlebury", par, "--images", par.parent, "--out", scene, "--views", views,
                       "--overwrite")
            _depfusion("match", scene)
        store = None
        for m in methods:
            out = base / f"{m}.ply"
            source = scene if m == "depfusion" else store
            info, wall, mb = run_child(m, source, base / m, out, settings[m])
            if m == "depfusion":
                store = info["store"]
            s = silhouette_scores(out, scene)
            row = {"data": f"{label} ({views})", "method": m, "vertices": s["seen"], "share": s["share"],
                   "views_per_point": s["views_per_point"], "seconds": wall, "peak_mb": mb}
            rows.append(row)
            print(f"| {row['data']} | {m} | {row['vertices']:,} | {100 * row['share']:.2f}% | "
                  f"{row['views_per_point']:.1f} | {wall:.1f} | {mb:.0f} |", flush=True)
    return rows
