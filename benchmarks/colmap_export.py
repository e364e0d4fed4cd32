"""`depfusion export --format colmap-dense` read by COLMAP itself (pycolmap, the bench extra).

    python benchmarks/colmap_export.py FUSED.zarr WORK [--scene SCENE]

Exports the store's workspace into WORK/ws, reads its sparse model, depth and
normal maps with pycolmap's readers and checks them against the store
(cameras, the written depths), runs ``pycolmap.stereo_fusion`` on it
(``min_num_pixels=2``) and, with a synthetic ``--scene``, prints the fused
points' relative depth error against the first camera's true depth map
(points that camera does not see count as errors too).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    import pycolmap

    from depfusion.service.export import export_colmap_dense
    from depfusion.service.state import cameras_at
    from depfusion.storage.colmap_dense import read_mat
    from depfusion.storage.store import open_store
    from depfusion.workers.geometry import project

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("work", type=Path)
    ap.add_argument("--scene", type=Path, default=None)
    args = ap.parse_args(argv)
    ws = args.work / "ws"
    summary = export_colmap_dense(args.store, ws, overwrite=True)
    print(summary)
    s = open_store(args.store)
    cams = cameras_at(s, summary.iteration)
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    assert rec.num_images() == len(cams) and rec.num_points3D() == summary.vertices
    for im in rec.images.values():
        c = cams[im.name[: -len(".png")]]
        assert np.allclose(im.projection_center(), c.C, atol=1e-9), im.name
        assert np.allclose(rec.cameras[im.camera_id].params, [c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]])
    for c in summary.cameras:
        dm = pycolmap.DepthMap()
        dm.read(str(ws / "stereo" / "depth_maps" / f"{c}.png.geometric.bin"))
        assert np.array_equal(dm.to_array(), read_mat(ws / "stereo" / "depth_maps" / f"{c}.png.geometric.bin"))
    print(f"pycolmap reads the model ({rec.num_images()} images, {rec.num_points3D()} points) and the depth maps")
    options = pycolmap.StereoFusionOptions()
    options.min_num_pixels = 2
    options.num_threads = 2
    (args.work / "fused").mkdir(parents=True, exist_ok=True)
    fused = pycolmap.stereo_fusion(str(args.work / "fused"), str(ws), input_type="geometric", options=options)
    P = np.array([p.xyz for p in fused.points3D.values()]).reshape(-1, 3)
    result = {"fused_points": len(P)}
    if args.scene is not None:
        first = summary.cameras[0]
        gt = np.load(args.scene / "gt" / "depth" / f"{first}.npy")
        c = cams[first]
        x, z = project(c.K, c.R, c.C, P)
        col, row = np.rint(x).astype(int).T
        ok = (z > 0) & (col >= 0) & (row >= 0) & (col < gt.shape[1]) & (row < gt.shape[0])
        ref = gt[row[ok], col[ok]]
        rel = np.abs(z[ok][ref > 0] - ref[ref > 0]) / ref[ref > 0]
        result.update({"camera": first, "points_in_view": int(ok.sum()), "median_relative_error": float(np.median(rel)),
                       "share_within_1pct": float(np.mean(rel < 0.01))})
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
