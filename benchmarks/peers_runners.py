"""The methods compared by ``benchmarks/peers.py``, one function each, run in a child process.

Every peer gets the same input, read from depfusion's store after its run:
the input cameras (perturbed centres stay perturbed), the images, the
correspondences' triangulated points and, for the depth-map peers, the
per-pixel mean depth maps of the main cameras (thesis 3.3.3, eq. (3.8),
stored as ``state/it000/<cam>/depth``). With the setting ``cameras="all"``
(``benchmarks/testbed.py``) the depth-map peers instead use the mean depth
maps of every camera, computed from the correspondences of an ingested store
(:func:`mean_depth_maps`). Each runner writes one PLY (mesh or point cloud,
through ``storage.mesh.write_ply``) and returns a small dict.

Runners: ``depfusion`` (ingest, ``run_fusion`` with the threads scheduler,
``export_mesh``), ``mean_depth`` (the mean depth maps back-projected),
``tsdf`` (Open3D's ``VoxelBlockGrid`` TSDF integration of those maps),
``colmap`` (COLMAP's stereo fusion through pycolmap on those maps written as
a dense workspace) and ``raw_points`` (the triangulated correspondences).
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import numpy as np

from depfusion.storage.mesh import MeshPart, write_ply
from depfusion.storage.store import open_store
from depfusion.workers import mesh as mesh_k
from depfusion.workers.depth_maps import normal_map

log = logging.getLogger(__name__)

__all__ = ["RUNNERS", "load_input", "normal_map", "run"]


# -- the shared input ---------------------------------------------------------

def mean_depth_maps(cams, pairs, ids):
    """The per-pixel mean depth (thesis eq. (3.8)) of every camera in ``ids`` from the points of all
    its pairs, projected and rounded as in 3.3.1 (``workers.initialise``); 0 where no point falls."""
    from depfusion.workers import initialise as init_k

    parts = {c: ([], []) for c in ids}
    for a, b, _, X in pairs:
        for c in {a, b} & set(parts):
            cam = cams[c]
            idx, z = init_k.project_points(cam.K, cam.R, cam.C, X, cam.width, cam.height)
            parts[c][0].append(idx)
            parts[c][1].append(z)
    out = {}
    for c, (idx, z) in parts.items():
        cam = cams[c]
        idx = np.concatenate(idx) if idx else np.zeros(0, np.int64)
        z = np.concatenate(z) if z else np.zeros(0)
        out[c] = init_k.mean_depth(idx, np.where(idx >= 0, z, 0.0), (cam.height, cam.width))
    return out


def load_input(store_path, *, depth=True, cameras="main"):
    """Input shared by the peers: cameras (dict id -> Camera, input centres), the ids of the cameras
    with depth maps, images, mean depth maps (0 where no data) and the pairs' points.

    ``cameras="main"``: depfusion's main cameras and their initial depths
    (``state/it000``, needs a fused store); ``"all"``: every camera, its
    mean depth computed here from the correspondences (:func:`mean_depth_maps`;
    any store, e.g. one just ingested).
    """
    if cameras not in ("main", "all"):
        raise ValueError(f"cameras must be 'main' or 'all', got {cameras!r}")
    store = open_store(store_path, "r")
    cams = {c.id: c for c in store.cameras()}
    images = {c: store.read_image(c) for c in cams}
    pairs = []
    for name in store.pair_names():
        (a, b), xi, _, X = store.read_pair(name)
        pairs.append((a, b, np.asarray(xi), np.asarray(X)))
    if cameras == "all":
        main = tuple(cams)
        return cams, main, images, mean_depth_maps(cams, pairs, main) if depth else {}, pairs
    record = store.committed("fusion")
    main = tuple(record["metadata"]["main_cameras"]) if record else tuple(store.main_cameras or cams)
    depths = {}
    if depth:
        for c in main:
            d = store.read_array(f"state/it000/{c}/depth").astype(np.float32)
            v = store.read_array(f"state/it000/{c}/visibility")
            depths[c] = np.where((v >= 1) & np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
    return cams, main, images, depths, pairs


def _colours(image, pixel_index):
    return mesh_k.colours_from_image(image, pixel_index)


def _write_points(out, parts):
    write_ply(out, [MeshPart(cid, k, v, np.zeros((0, 3), np.int64), c) for k, (cid, v, c) in enumerate(parts)])
    return sum(len(p[1]) for p in parts)


# -- the methods --------------------------------------------------------------

def run_depfusion(scene, work, out, *, iterations=5, config=None):
    """depfusion: ingest the scene, fuse (threads scheduler), export the mesh (3.8)."""
    from depfusion.service.export import export_mesh
    from depfusion.service.fusion import run_fusion
    from depfusion.service.ingest import ingest
    from depfusion.workers.options import FusionOptions

    store = Path(work) / "depfusion.zarr"
    ingest(scene, store, overwrite=True)
    options = FusionOptions.from_dict({**(config or {}), "num_iterations": int(iterations)}, source="peers")
    result = run_fusion(store, options, scheduler="threads")
    summary = export_mesh(store, out, format="ply", overwrite=True)  # (this benchmark's own output)
    return {"vertices": summary.vertices, "faces": summary.faces, "iterations": result.iterations,
            "main": list(result.main), "store": str(store)}


def run_mean_depth(store, work, out, *, cameras="main"):
    """The per-pixel mean depth maps (3.8) of the main (or all) cameras, back-projected (2.5): a point cloud."""
    cams, main, images, depths, _ = load_input(store, cameras=cameras)
    parts = []
    for c in main:
        cam = cams[c]
        X, idx = mesh_k.back_project_depth_map(cam.K, cam.R, cam.C, depths[c], depths[c] > 0)
        parts.append((c, X, _colours(images[c], idx)))
    return {"vertices": _write_points(out, parts), "faces": 0}


def run_raw_points(store, work, out):
    """The correspondences' triangulated points (the fusion's input X), all pairs."""
    cams, _, images, _, pairs = load_input(store, depth=False)
    parts = []
    for a, b, xi, X in pairs:
        cam = cams[a]
        px = np.clip(np.rint(xi).astype(np.int64), 0, [cam.width - 1, cam.height - 1])
        parts.append((f"{a}-{b}", X, _colours(images[a], px[:, 0] + px[:, 1] * cam.width)))
    return {"vertices": _write_points(out, parts), "faces": 0}


def run_tsdf(store, work, out, *, voxel_px=1.0, trunc_voxels=4.0, weight_threshold=1.0, block_resolution=16,
             cameras="main"):
    """Open3D TSDF integration (``t.geometry.VoxelBlockGrid``) of the mean depth maps, marching cubes mesh.

    ``voxel_px``: voxel size in pixel footprints at the median depth of the
    maps (depth / focal length); ``trunc_voxels``: truncation in voxels;
    ``weight_threshold``: minimum integrated weight (views) of a voxel kept by
    the mesh extraction; ``cameras``: whose mean depth maps (:func:`load_input`).
    """
    import open3d as o3d
    import open3d.core as o3c

    cams, main, images, depths, _ = load_input(store, cameras=cameras)
    main = tuple(c for c in main if np.any(depths[c] > 0))  # a camera in no pair has no depth: Open3D refuses it
    all_d = np.concatenate([depths[c][depths[c] > 0] for c in main])
    focal = np.mean([mesh_k.focal_length(cams[c].K) for c in main])
    voxel = float(voxel_px * np.median(all_d) / focal)
    depth_max = float(all_d.max() * 1.05)
    block = voxel * int(block_resolution)
    keys = []
    for c in main:  # hash-map capacity: the blocks the back-projected maps touch, dilated by one block
        cam = cams[c]
        X, _ = mesh_k.back_project_depth_map(cam.K, cam.R, cam.C, depths[c], depths[c] > 0)
        keys.append(np.unique(np.floor(X / block).astype(np.int64), axis=0))
    keys = np.unique(np.concatenate(keys), axis=0)
    offsets = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    block_count = int(len(np.unique((keys[:, None, :] + offsets[None]).reshape(-1, 3), axis=0)) * 1.2) + 64
    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=int(block_resolution),
        block_count=block_count,
        device=device,
    )
    for c in main:
        cam = cams[c]
        E = np.eye(4)
        E[:3, :3] = cam.R
        E[:3, 3] = -cam.R @ cam.C
        intr = o3c.Tensor(np.asarray(cam.K, dtype=np.float64))
        extr = o3c.Tensor(E)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depths[c], dtype=np.float32))).to(device)
        colour = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(images[c], dtype=np.float32) / 255.0)).to(device)
        coords = vbg.compute_unique_block_coordinates(depth, intr, extr, 1.0, depth_max, float(trunc_voxels))
        vbg.integrate(coords, depth, colour, intr, extr, 1.0, depth_max, float(trunc_voxels))
    mesh = vbg.extract_triangle_mesh(weight_threshold=float(weight_threshold))
    V = mesh.vertex.positions.numpy().astype(np.float64)
    F = mesh.triangle.indices.numpy().astype(np.int64) if "indices" in mesh.triangle else np.zeros((0, 3), np.int64)
    if "colors" in mesh.vertex:
        C = np.clip(np.rint(mesh.vertex.colors.numpy() * 255), 0, 255).astype(np.uint8)
    else:
        C = np.full((len(V), 3), 128, np.uint8)
    write_ply(out, [MeshPart("tsdf", 0, V, F, C)])
    if len(V) == 0:
        raise RuntimeError("tsdf: the VoxelBlockGrid returned an empty mesh")
    return {"vertices": int(len(V)), "faces": int(len(F)), "voxel": voxel, "blocks": block_count}


def run_colmap(store, work, out, *, min_num_pixels=2, max_depth_error=0.01, max_reproj_error=2.0,
               max_normal_error=10.0, track_points=4000, check=True, cameras="main"):
    """COLMAP stereo fusion (pycolmap) of the mean depth maps written as a dense workspace.

    The sparse model carries up to ``track_points`` of each pair's triangulated
    points as two-view tracks, so the fusion walks between the images of every
    pair. Normals (required by COLMAP) come from the depth maps by central
    differences (:func:`workers.depth_maps.normal_map`). With ``check``, the written depth and
    normal maps are read back with pycolmap's readers and compared.
    ``cameras``: whose mean depth maps (:func:`load_input`).
    """
    import pycolmap

    from depfusion.storage.colmap_dense import pair_tracks, write_dense_workspace

    cams, main, images, depths, pairs = load_input(store, cameras=cameras)
    order = list(cams)
    points, tracks = pair_tracks([(order.index(a), order.index(b), X) for a, b, _, X in pairs],
                                 per_pair=int(track_points), seed=0)
    normals = {c: normal_map(cams[c].K, depths[c]) for c in main}
    ws = Path(work) / "colmap_workspace"
    if ws.exists():
        shutil.rmtree(ws)
    write_dense_workspace(ws, [cams[c] for c in order], images, depths, normals, points, tracks)
    if check:
        for c in main:
            dm = pycolmap.DepthMap()
            dm.read(str(ws / "stereo" / "depth_maps" / f"{c}.png.geometric.bin"))
            assert np.array_equal(dm.to_array(), depths[c]), f"{c}: depth map does not round-trip through pycolmap"
            nm = pycolmap.NormalMap()
            nm.read(str(ws / "stereo" / "normal_maps" / f"{c}.png.geometric.bin"))
            # pycolmap's to_array views COLMAP's channel-planar buffer as interleaved: compare the raw order
            planar = np.moveaxis(normals[c], 2, 0).reshape(-1)
            assert (nm.width, nm.height) == (cams[c].width, cams[c].height), f"{c}: normal map size"
            assert np.array_equal(nm.to_array().reshape(-1), planar), f"{c}: normal map is not channel-planar"
        rec = pycolmap.Reconstruction(str(ws / "sparse"))
        assert rec.num_images() == len(order) and rec.num_points3D() == len(points), "sparse model"
    options = pycolmap.StereoFusionOptions()
    options.min_num_pixels = int(min_num_pixels)
    options.max_depth_error = float(max_depth_error)
    options.max_reproj_error = float(max_reproj_error)
    options.max_normal_error = float(max_normal_error)
    options.num_threads = 2
    fused_dir = Path(work) / "colmap_fused"
    fused_dir.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.stereo_fusion(str(fused_dir), str(ws), input_type="geometric", options=options)
    P = rec.points3D
    V = np.array([p.xyz for p in P.values()], dtype=np.float64).reshape(-1, 3)
    C = np.array([p.color for p in P.values()], dtype=np.uint8).reshape(-1, 3)
    write_ply(out, [MeshPart("colmap", 0, V, np.zeros((0, 3), np.int64), C)])
    if len(V) == 0:
        raise RuntimeError("colmap: stereo fusion returned no points")
    return {"vertices": int(len(V)), "faces": 0}


RUNNERS = {
    "depfusion": run_depfusion,
    "mean_depth": run_mean_depth,
    "tsdf": run_tsdf,
    "colmap": run_colmap,
    "raw_points": run_raw_points,
}


def run(method, source, work, out, settings):
    """Run one method; returns its dict plus ``inner_seconds`` (without interpreter start-up)."""
    t0 = time.perf_counter()
    Path(work).mkdir(parents=True, exist_ok=True)
    info = RUNNERS[method](source, work, out, **settings)
    info["inner_seconds"] = time.perf_counter() - t0
    return info
