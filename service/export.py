"""``depfusion export``: the fused depth maps as one textured mesh, thesis 3.8.

Per main camera: redundancy removal (3.8.1, eqs. (3.29)-(3.30), then a
max-flow re-run on the remaining data visibility), back-projection (2.5),
uniform grid triangulation (Figure 3.15, no triangles across
discontinuities), texturing from the camera of origin (3.8.4); then a binary
PLY or a VRML 2.0 file (3.8.5).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from storage.mesh import MeshPart, write_ply, write_vrml
from storage.store import StoreError, open_store
from workers import initialise as init_k
from workers import mesh as mesh_k

from .plan import Plan, PairRef
from .state import cameras_at, pair_points, read_state

log = logging.getLogger(__name__)

__all__ = ["FORMATS", "ExportSummary", "final_state", "export_mesh"]

FORMATS = ("ply", "wrl")


@dataclass(frozen=True)
class ExportSummary:
    path: Path
    format: str
    iteration: int
    cameras: tuple[str, ...]
    vertices: int
    faces: int

    def __str__(self) -> str:
        return (
            f"wrote {self.path} ({self.format}): {self.vertices:,} vertices, {self.faces:,} triangles "
            f"from {len(self.cameras)} cameras, iteration {self.iteration}"
        )


def final_state(store, iteration: int, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth, visibility and discontinuity of a main camera after ``iteration``.

    The last iteration ends with the depth step (3.7), so its visibility is
    the one the solve used (after discontinuity detection)."""
    depth = read_state(store, iteration, camera, "depth")
    visibility = read_state(store, iteration, camera, "visibility_discontinuity")
    discontinuity = read_state(store, iteration, camera, "discontinuity").astype(bool)
    return depth, visibility, discontinuity


def _fusion_record(store):
    record = store.committed("fusion")
    if record is None:
        raise StoreError(
            f"{store.path}: commits/fusion = missing: the store holds no finished fusion; run `depfusion run` first"
        )
    return record["metadata"]


def _redundancy(store, plan: Plan, iteration, cams, states):
    """New visibility per main camera after 3.8.1 (steps 1-4)."""
    out = {}
    focal = {c: mesh_k.focal_length(cams[c].K) for c in plan.main}
    for c in plan.main:
        depth, visibility, _ = states[c]
        cam = cams[c]
        p_all, g_all, n_all = [], [], []
        for pair, side, other in plan.pairs_of(c):
            if not plan.is_main(other):
                continue
            X, _ = pair_points(store, iteration, pair.name)
            oc = cams[other]
            p, _ = init_k.project_points(cam.K, cam.R, cam.C, X, cam.width, cam.height)
            q, _ = init_k.project_points(oc.K, oc.R, oc.C, X, oc.width, oc.height)
            o_depth, o_vis, _ = states[other]
            ok = (p >= 0) & (q >= 0)
            ok[ok] &= o_vis.reshape(-1)[q[ok]] >= 1  # q on the other camera's surface
            g = mesh_k.grid_size(o_depth.reshape(-1)[q[ok]], focal[other])  # eq. (3.29)
            p_all.append(p[ok])
            g_all.append(g)
            n_all.append(np.full(int(ok.sum()), plan.camera_number(other)))
        if not p_all:
            out[c] = visibility
            continue
        ratio, best = mesh_k.redundancy_ratio(
            depth, focal[c], np.concatenate(p_all), np.concatenate(g_all), np.concatenate(n_all)
        )  # eq. (3.30)
        reduced = mesh_k.remove_redundancy(
            visibility,
            ratio,
            plan.camera_number(c),
            best,
            redundancy_low=plan.options.redundancy_low,
            redundancy_high=plan.options.redundancy_high,
        )
        data = np.where(reduced == 2, 2, 0).astype(np.uint8)
        o = plan.options
        rerun = init_k.initial_visibility(
            data, alpha=o.alpha, beta=o.beta, data_blur_sigma_px=o.data_blur_sigma_px, maxflow_smoothness=o.maxflow_smoothness
        )  # 3.8.1 step 4: max-flow with the new data visibility
        out[c] = np.where(visibility >= 1, rerun, 0).astype(np.uint8)
    return out


def export_mesh(store_path, out, *, format: str = "ply", redundancy_removal: bool = True, cameras=None) -> ExportSummary:
    """Write the mesh of a fused store to ``out`` (``format`` "ply" or "wrl")."""
    if format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    store = open_store(store_path, "r")
    record = _fusion_record(store)
    iteration = int(record["iterations"])
    from workers.options import FusionOptions

    options = FusionOptions.from_dict(record["options"], source=f"{store.path}/commits/fusion")
    main = tuple(record["main_cameras"])
    pairs = tuple(PairRef(n, store.pair_cameras(n)) for n in store.pair_names())
    plan = Plan(str(store.path), tuple(store.camera_ids), main, pairs, options)
    wanted = main if cameras is None else tuple(cameras)
    unknown = [c for c in wanted if c not in main]
    if unknown:
        raise StoreError(f"{store.path}: --cameras = {','.join(unknown)}: not main cameras of the fusion ({', '.join(main)})")
    cams = cameras_at(store, iteration)
    states = {c: final_state(store, iteration, c) for c in main}
    visibility = _redundancy(store, plan, iteration, cams, states) if redundancy_removal else {c: states[c][1] for c in main}
    parts = []
    for c in wanted:
        depth, _, discontinuity = states[c]
        cam = cams[c]
        vertices, faces, colours = mesh_k.camera_mesh(
            cam.K, cam.R, cam.C, depth, visibility[c] >= 1, store.read_image(c), discontinuity=discontinuity
        )
        parts.append(MeshPart(c, plan.camera_number(c), vertices, faces, colours))
    out = Path(out)
    (write_ply if format == "ply" else write_vrml)(out, parts)
    summary = ExportSummary(
        out, format, iteration, wanted, sum(len(p.vertices) for p in parts), sum(len(p.faces) for p in parts)
    )
    log.info("%s", summary)
    return summary
