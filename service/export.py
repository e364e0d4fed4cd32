"""``depfusion export``: the fused depth maps as one textured mesh, thesis 3.8.

Per main camera: redundancy removal (3.8.1, eqs. (3.29)-(3.30), then a
max-flow re-run on the remaining data visibility), back-projection (2.5),
uniform grid triangulation (Figure 3.15, no triangles across
discontinuities), texturing from the camera of origin (3.8.4); with our
additions (FusionOptions, section 3.8, docs/fusion.md): a 2 px overlap seam
after redundancy removal, hidden data pixels filled and far-off vertices
replaced at their data depth, no triangles across relative depth jumps; optionally a quadric
decimation per camera (``simplify``, the thesis' future work "output mesh
optimisation", ``workers.simplify``); then a binary PLY, a VRML 2.0 file
(3.8.5), a glTF 2.0 binary (GLB) or an OBJ with vertex colours
(``storage.mesh``), one node / shape / object per camera.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from depfusion.storage.mesh import MeshPart, write_glb, write_obj, write_ply, write_vrml
from depfusion.storage.errors import InputError
from depfusion.storage.store import StoreError, open_store
from depfusion.workers import geometry
from depfusion.workers import initialise as init_k
from depfusion.workers import mesh as mesh_k
from depfusion.workers.depth_maps import normal_map

from .bars import progress
from .plan import Plan, PairRef
from .state import cameras_at, pair_points, read_state

log = logging.getLogger(__name__)

__all__ = ["FORMATS", "MESH_FORMATS", "ExportError", "ExportSummary", "output_format", "FusedMesh", "final_state",
           "fused_mesh", "fused_points", "export_mesh", "export_points", "export_colmap_dense", "export"]

#: The file formats of the mesh (and of the point cloud: ply), by suffix.
MESH_FORMATS = ("ply", "glb", "obj", "wrl")
#: Everything ``depfusion export`` writes: the mesh formats, and a COLMAP dense workspace (a folder).
FORMATS = MESH_FORMATS + ("colmap-dense",)


class ExportError(InputError):
    """An output file or format that ``depfusion export`` cannot write."""


@dataclass(frozen=True)
class ExportSummary:
    path: Path
    format: str
    iteration: int
    cameras: tuple[str, ...]
    vertices: int
    faces: int
    simplify: float | None = None
    faces_before: int | None = None  # before simplification (None: not simplified)
    images: int = 0  # colmap-dense: the workspace's images (``vertices``: its sparse model's points)

    def __str__(self) -> str:
        if self.format == "points":
            return (f"wrote {self.path} (ply point cloud with normals): {self.vertices:,} points from "
                    f"{len(self.cameras)} cameras, iteration {self.iteration}")
        if self.format == "colmap-dense":
            return (f"wrote {self.path} (COLMAP dense workspace): depth and normal maps of {len(self.cameras)} "
                    f"cameras, {self.images} images, a sparse model with {self.vertices:,} points, "
                    f"iteration {self.iteration}")
        text = (
            f"wrote {self.path} ({self.format}): {self.vertices:,} vertices, {self.faces:,} triangles "
            f"from {len(self.cameras)} cameras, iteration {self.iteration}"
        )
        if self.simplify is not None:
            text += f"; simplified to {self.simplify:g} of {self.faces_before:,} triangles"
        return text


def final_state(store, iteration: int, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth, visibility and discontinuity of a main camera after ``iteration``.

    The last iteration ends with the depth step (3.7), so its visibility is
    the one the solve used (after discontinuity detection)."""
    depth = read_state(store, iteration, camera, "depth")
    visibility = read_state(store, iteration, camera, "visibility_discontinuity")
    discontinuity = read_state(store, iteration, camera, "discontinuity").astype(bool)
    return depth, visibility, discontinuity


def fusion_record(store):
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
        if o.redundancy_overlap_px > 0:  # ours: keep a seam of overlap with the cameras that took over
            out[c] = mesh_k.keep_overlap(visibility, out[c], radius_px=o.redundancy_overlap_px)
    return out


def check_simplify(ratio) -> float | None:
    """``ratio`` as a float in (0, 1], or None; ValueError naming ``simplify`` otherwise."""
    if ratio is None:
        return None
    try:
        r = float(ratio)
    except (TypeError, ValueError):
        raise ValueError(f"simplify must be a number in (0, 1], got {ratio!r}") from None
    if not (0.0 < r <= 1.0):
        raise ValueError(f"simplify must be in (0, 1] (the fraction of triangles kept), got {ratio!r}")
    return r


@dataclass(frozen=True)
class FusedMesh:
    """The mesh of a fused store, per main camera, and the state it came from."""

    iteration: int
    plan: Plan
    cameras: dict  # camera id -> depfusion.storage.scene.Camera at ``iteration`` (centres re-estimated)
    states: dict  # main camera id -> (depth, visibility, discontinuity), see ``final_state``
    parts: list  # MeshPart per exported camera
    faces_before: int  # triangles before simplification


def _data_depth(store, plan: Plan, iteration, camera, cams):
    """Per-pixel mean depth (eq. (3.8)) of all correspondences of ``camera``'s pairs as of ``iteration``
    (repaired and re-triangulated points), whether or not the fusion still flags them as data: the
    repair (3.5.6) drops the flag where the pixel was hidden, which is where the fill is wanted."""
    from .tasks import camera_correspondences

    cam = cams[camera]
    idx, depth, _ = camera_correspondences(store, plan, iteration, camera, cams)
    return init_k.mean_depth(idx, depth, (cam.height, cam.width))


def camera_vertices(store, plan: Plan, iteration, cams, camera, state, visibility):
    """Vertex depths and mask of one main camera: the thesis' surface pixels (3.8.2) plus the
    data fill and replacement of ``FusionOptions.export_data_fill`` / ``export_data_tolerance``
    (``workers.mesh.data_fill``). Returns depth, mask, filled, replaced (H, W)."""
    o = plan.options
    depth, vis_final, discontinuity = state
    mask = mesh_k.surface_mask(depth, visibility >= 1, discontinuity=discontinuity)
    if not (o.export_data_fill or o.export_data_tolerance > 0):
        none = np.zeros(mask.shape, bool)
        return np.asarray(depth, np.float64), mask, none, none
    data = _data_depth(store, plan, iteration, camera, cams)
    # not the pixels redundancy removal (3.8.1) took away: another camera represents them
    fill = ~((vis_final >= 1) & (visibility == 0)) if o.export_data_fill else None
    return mesh_k.data_fill(depth, mask, data, fill=fill, replace_tolerance=o.export_data_tolerance)


@dataclass(frozen=True)
class _Surfaces:
    """A fused store's surface pixels per wanted main camera, before they become a mesh or points."""

    store: object
    iteration: int
    plan: Plan
    cameras: dict  # camera id -> Camera at ``iteration``
    states: dict  # main camera id -> final_state
    wanted: tuple
    visibility: dict  # wanted camera id -> visibility after redundancy removal (or the fusion's)


def _surfaces(store_path, *, redundancy_removal=True, cameras=None, options=None) -> _Surfaces:
    store = open_store(store_path, "r")
    record = fusion_record(store)
    iteration = int(record["iterations"])
    from depfusion.workers.options import FusionOptions

    options = FusionOptions.from_dict({**record["options"], **(options or {})}, source=f"{store.path}/commits/fusion")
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
    return _Surfaces(store, iteration, plan, cams, states, wanted, visibility)


def _camera_surfaces(f: _Surfaces, desc: str):
    """(camera id, its camera, surface depth, mask) of each wanted camera, with a progress bar."""
    for c in progress(f.wanted, desc=desc, unit="camera"):
        depth, mask, _, _ = camera_vertices(f.store, f.plan, f.iteration, f.cameras, c, f.states[c], f.visibility[c])
        yield c, f.cameras[c], depth, mask


def fused_mesh(store_path, *, redundancy_removal: bool = True, cameras=None, simplify: float | None = None,
               options: dict | None = None) -> FusedMesh:
    """Build (without writing) the mesh ``export_mesh`` writes; the arguments are ``export_mesh``'s.

    ``options``: FusionOptions fields (e.g. ``{"export_data_fill": False}``) that override the
    fusion's recorded ones for the export."""
    simplify = check_simplify(simplify)
    f = _surfaces(store_path, redundancy_removal=redundancy_removal, cameras=cameras, options=options)
    store, plan, options = f.store, f.plan, f.plan.options
    parts = []
    faces_before = 0
    for c, cam, depth, mask in _camera_surfaces(f, "mesh"):
        vertices, faces, colours = mesh_k.camera_mesh(
            cam.K, cam.R, cam.C, depth, mask, store.read_image(c), max_depth_jump=options.export_max_depth_jump
        )
        faces_before += len(faces)
        if simplify is not None and simplify < 1.0 and len(faces):
            from depfusion.workers.simplify import simplify_mesh

            vertices, faces, colours = simplify_mesh(vertices, faces, colours, ratio=simplify)
        parts.append(MeshPart(c, plan.camera_number(c), vertices, faces, colours))
    return FusedMesh(f.iteration, plan, f.cameras, f.states, parts, faces_before)


def output_format(out, format: str | None = None, *, overwrite: bool = False) -> str:
    """The format of the mesh file ``out``: its suffix's (``.ply``, ``.glb``, ``.obj``, ``.wrl``).

    With ``format`` given, the suffix must be that format's. An existing
    ``out`` is refused unless ``overwrite`` (and a folder always).

    Raises
    ------
    ExportError
        Naming the file, the option and the value.
    """
    out = Path(out)
    suffix = out.suffix.lower().lstrip(".")
    if format is not None and format not in MESH_FORMATS:
        raise ExportError(f"{out}: --format = {format!r}: must be one of {', '.join(MESH_FORMATS)}")
    if suffix not in MESH_FORMATS:
        raise ExportError(f"{out}: -o = {str(out)!r}: the suffix {out.suffix or '(none)'!r} names no mesh format; "
                          f"use {', '.join('.' + f for f in MESH_FORMATS)}, or --format colmap-dense for a folder")
    if format is not None and format != suffix:
        raise ExportError(f"{out}: --format = {format!r}: the file's suffix {out.suffix!r} says {suffix}; "
                          f"name the file *.{format} or drop --format")
    if out.is_dir():
        raise ExportError(f"{out}: -o = {str(out)!r}: is a folder")
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise ExportError(f"{out}: -o = {str(out)!r}: exists; pass --overwrite to replace it")
    return suffix


def export_mesh(
    store_path,
    out,
    *,
    format: str | None = None,
    overwrite: bool = False,
    redundancy_removal: bool = True,
    cameras=None,
    simplify: float | None = None,
    y_up: bool = False,
) -> ExportSummary:
    """Write the mesh of a fused store to ``out``.

    Parameters
    ----------
    store_path : str or Path
        A fused store (``commits/fusion`` present).
    out : str or Path
        File to write (atomically); its suffix gives the format.
    format : {"ply", "glb", "obj", "wrl"}, optional
        Binary PLY, glTF 2.0 binary, Wavefront OBJ with ``v x y z r g b``
        colours, or VRML 2.0 (see ``storage.mesh``); when given, the suffix
        of ``out`` must agree (:func:`output_format`).
    overwrite : bool
        Replace an existing ``out`` (else it is refused, before any work).
    redundancy_removal : bool
        Thesis 3.8.1 (default True).
    cameras : sequence of str, optional
        Main cameras to export (default all).
    simplify : float, optional
        Fraction of triangles to keep per camera, in (0, 1], by quadric
        decimation (``workers.simplify.simplify_mesh``); None or 1: none.
    y_up : bool
        GLB only: give the root node the rotation that takes the exported
        cameras' mean up vector to +y (glTF's up); vertices stay in the
        world frame. Ignored for the other formats (they have no transform).
    """
    format = output_format(out, format, overwrite=overwrite)
    simplify = check_simplify(simplify)
    mesh = fused_mesh(store_path, redundancy_removal=redundancy_removal, cameras=cameras, simplify=simplify)
    iteration, cams, parts, faces_before = mesh.iteration, mesh.cameras, mesh.parts, mesh.faces_before
    wanted = tuple(p.camera_id for p in parts)
    out = Path(out)
    if format == "glb":
        rotation = geometry.up_rotation(np.stack([cams[c].R for c in wanted])) if (y_up and wanted) else None
        write_glb(out, parts, rotation=rotation)
    else:
        {"ply": write_ply, "obj": write_obj, "wrl": write_vrml}[format](out, parts)
    summary = ExportSummary(
        out,
        format,
        iteration,
        wanted,
        sum(len(p.vertices) for p in parts),
        sum(len(p.faces) for p in parts),
        simplify,
        faces_before if simplify is not None else None,
    )
    log.info("%s", summary)
    return summary


def fused_points(store_path, *, redundancy_removal: bool = True, cameras=None) -> tuple[int, list, list]:
    """The surface pixels of ``export_mesh`` as points with normals and colours, without triangles.

    Every surface pixel of each wanted main camera (3.8.2) is back-projected
    (eq. (2.5)); its normal is the normal of the back-projected depth map by
    central differences (``workers.depth_maps.normal_map``), facing its
    camera, in the world frame; its colour is the camera's (3.8.4).

    Returns
    -------
    iteration : int
    parts : list of depfusion.storage.mesh.MeshPart (no faces)
    normals : list of (M, 3) float32, one per part
    """
    f = _surfaces(store_path, redundancy_removal=redundancy_removal, cameras=cameras)
    parts, normals = [], []
    for c, cam, depth, mask in _camera_surfaces(f, "points"):
        X, index = mesh_k.back_project_depth_map(cam.K, cam.R, cam.C, depth, mask)
        n_cam = normal_map(cam.K, np.where(mask, depth, 0.0)).reshape(-1, 3)[index]
        normals.append(n_cam @ np.asarray(cam.R, dtype=np.float64))  # R^T n, as rows
        colours = mesh_k.colours_from_image(f.store.read_image(c), index)
        parts.append(MeshPart(c, f.plan.camera_number(c), X, np.zeros((0, 3), np.int64), colours))
    return f.iteration, parts, normals


def export_points(store_path, out, *, overwrite: bool = False, redundancy_removal: bool = True,
                  cameras=None) -> ExportSummary:
    """Write the fused surface as a binary PLY point cloud with ``nx, ny, nz`` normals and colours.

    For surface reconstruction from oriented points (screened Poisson in
    MeshLab or Open3D). ``out`` must end in ``.ply`` (:func:`output_format`).
    """
    output_format(out, "ply", overwrite=overwrite)  # (refuses another suffix)
    iteration, parts, normals = fused_points(store_path, redundancy_removal=redundancy_removal, cameras=cameras)
    write_ply(Path(out), parts, normals=normals)
    summary = ExportSummary(Path(out), "points", iteration, tuple(p.camera_id for p in parts),
                            sum(len(p.vertices) for p in parts), 0)
    log.info("%s", summary)
    return summary


def export_colmap_dense(store_path, out, *, overwrite: bool = False, cameras=None, redundancy_removal: bool = False,
                        points_per_pair: int = 4000) -> ExportSummary:
    """Write the fused depth maps as a COLMAP dense workspace (``storage.colmap_dense``).

    ``stereo/depth_maps/<id>.png.geometric.bin``: each wanted main camera's
    surface depths (the pixels ``export_mesh`` triangulates, 0 elsewhere);
    ``stereo/normal_maps/``: their normals by central differences (camera
    frame, facing the camera); ``sparse/`` (text): every camera with the
    re-estimated centres of the last iteration, ``K`` as is (COLMAP's dense
    convention), and up to ``points_per_pair`` of each pair's triangulated
    correspondences as two-view tracks (COLMAP's fusion walks between the
    images that share points); ``images/<id>.png``: every camera's image.
    Redundancy removal (3.8.1) is off by default: COLMAP's fusion merges the
    maps where they overlap.
    """
    from depfusion.storage.colmap_dense import check_workspace_out, pair_tracks, write_dense_workspace

    out = Path(out)
    if out.suffix.lower().lstrip(".") in MESH_FORMATS:
        raise ExportError(f"{out}: --format = 'colmap-dense': writes a folder, but -o names a .{out.suffix[1:]} file")
    check_workspace_out(out, overwrite, "-o")
    f = _surfaces(store_path, redundancy_removal=redundancy_removal, cameras=cameras)
    depths, normals = {}, {}
    for c, cam, depth, mask in _camera_surfaces(f, "depth maps"):
        depths[c] = np.where(mask, depth, 0.0).astype(np.float32)
        normals[c] = normal_map(cam.K, depths[c])
    ids = list(f.store.camera_ids)
    pairs = [(ids.index(a), ids.index(b), pair_points(f.store, f.iteration, p.name)[0])
             for p in f.plan.pairs for a, b in [p.cameras]]
    points, tracks = pair_tracks(pairs, per_pair=points_per_pair)
    images = {c: f.store.read_image(c) for c in ids}
    write_dense_workspace(out, [f.cameras[c] for c in ids], images, depths, normals, points, tracks,
                          overwrite=overwrite, text=True)
    summary = ExportSummary(out, "colmap-dense", f.iteration, tuple(depths), len(points), 0, images=len(ids))
    log.info("%s", summary)
    return summary


def export(store_path, out, *, format=None, overwrite=False, points=False, redundancy_removal=None, cameras=None,
           simplify=None, y_up=False):
    """``depfusion export``: a mesh (:func:`export_mesh`), a point cloud (``points``, :func:`export_points`)
    or a COLMAP dense workspace (``format="colmap-dense"``, :func:`export_colmap_dense`).

    ``redundancy_removal`` None: on (3.8.1) for meshes and points, off for a workspace.
    """
    if format is not None and format not in FORMATS:
        raise ExportError(f"{out}: --format = {format!r}: must be one of {', '.join(FORMATS)}")
    if format == "colmap-dense":
        for flag, value in (("--points", points), ("--simplify", simplify), ("--y-up", y_up)):
            if value:
                raise ExportError(f"{out}: {flag} = {value!r}: not for --format colmap-dense (depth maps)")
        return export_colmap_dense(store_path, out, overwrite=overwrite, cameras=cameras,
                                   redundancy_removal=bool(redundancy_removal))
    removal = True if redundancy_removal is None else bool(redundancy_removal)
    if points:
        if format not in (None, "ply") or simplify is not None:
            raise ExportError(f"{out}: --points = True: a point cloud is a .ply file, without --simplify")
        return export_points(store_path, out, overwrite=overwrite, redundancy_removal=removal, cameras=cameras)
    return export_mesh(store_path, out, format=format, overwrite=overwrite, redundancy_removal=removal,
                       cameras=cameras, simplify=simplify, y_up=y_up)
