"""``depfusion evaluate``: a reconstruction against the true surface (docs/evaluation.md).

RESULT is a mesh file (PLY, GLB) or a fused store (its mesh is built as
``depfusion export`` builds it, without writing a file). Both surfaces are
sampled area-uniformly at one spacing; distances are exact point-to-triangle
distances (``workers.evaluation.surface_distances``). Scores follow Tanks and
Temples (precision, recall, F-score at tau) plus accuracy statistics, the
completeness of the true surface the cameras see, per-view depth errors and
camera centre errors when the ground truth has them.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from depfusion.storage.errors import InputError
from depfusion.storage.results import ResultFileError, read_result_mesh, read_scene_truth, result_kind
from depfusion.workers import evaluation as ev

from .bars import progress

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_TAUS", "MAX_SAMPLES", "DISTANCE_CAP", "EvaluateError", "evaluate", "format_table"]

#: Default thresholds, as fractions of the mean camera depth.
DEFAULT_TAUS = (0.005, 0.01)
#: Samples per surface at most; the spacing grows beyond it.
MAX_SAMPLES = 1_000_000
#: Distances from the true surface to the result are clipped at this multiple of the largest tau.
DISTANCE_CAP = 10.0


class EvaluateError(InputError):
    """Arguments of ``evaluate`` that cannot be used; the message names the field and the value."""


def _parse_taus(taus, mean_depth):
    """Absolute thresholds from numbers (world units) or strings like ``"0.5%"`` (of the mean depth)."""
    out, rel = [], []
    for t in taus:
        text = str(t).strip()
        try:
            if text.endswith("%"):
                if mean_depth is None:
                    raise EvaluateError(
                        f"--tau = {text!r}: a percentage needs the mean camera depth; give --scene (or an absolute --tau)"
                    )
                value = float(text[:-1]) / 100.0 * mean_depth
            else:
                value = float(text)
        except ValueError:
            raise EvaluateError(f"--tau = {text!r}: not a number (world units) or a percentage like 0.5%") from None
        if not (math.isfinite(value) and value > 0):
            raise EvaluateError(f"--tau = {text!r}: must be > 0")
        out.append(value)
        rel.append(value / mean_depth if mean_depth else None)
    if not out:
        raise EvaluateError("--tau = []: give at least one threshold")
    return out, rel


def _store_mesh(store, redundancy_removal=True):
    """The mesh of a fused store as ``service.export.export_mesh`` builds it, plus its per-view state."""
    from depfusion.service.export import fused_mesh

    mesh = fused_mesh(store.path, redundancy_removal=redundancy_removal)
    verts, faces, base = [], [], 0
    for part in mesh.parts:
        verts.append(np.asarray(part.vertices, np.float64))
        faces.append(np.asarray(part.faces, np.int64) + base)
        base += len(part.vertices)
    V = np.concatenate(verts) if verts else np.zeros((0, 3))
    F = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    return V, F, mesh.iteration, mesh.plan.main, mesh.states, mesh.cameras


def _mesh_samples(vertices, faces, spacing, seed):
    """Area-uniform samples, their faces, and the distance reference (samples + face centroids)."""
    pts, fid = ev.sample_surface(vertices, faces, spacing=spacing, seed=seed, return_faces=True)
    centroids = vertices[faces].mean(axis=1)
    ref = np.concatenate([pts, centroids])
    ref_f = np.concatenate([fid, np.arange(len(faces))])
    return pts, ref, ref_f


def _samples(vertices, faces, spacing, seed):
    """:func:`_mesh_samples` of a mesh; a point cloud's vertices are its samples (no faces to refer to)."""
    if not len(faces):
        return vertices, vertices, None
    pts, ref, ref_f = _mesh_samples(vertices, faces, spacing, seed)
    return (ref if len(pts) == 0 else pts), ref, ref_f


def _finite(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def evaluate(result, gt=None, *, taus=None, scene=None, spacing=None, min_views=1, seen_tolerance=0.005,
             redundancy_removal=True, seed=0) -> dict:
    """Scores of ``result`` against the true surface ``gt``.

    Parameters
    ----------
    result : path
        A ``.ply``/``.glb`` mesh, or a fused depfusion store.
    gt : path, optional
        The true surface (``.ply``/``.glb``); default ``SCENE/gt/mesh.ply``.
    taus : sequence of float or str, optional
        Thresholds in world units, or strings ``"0.5%"`` (of the mean camera
        depth); default 0.5 % and 1 % of the mean camera depth.
    scene : path, optional
        Scene folder with the cameras and ``gt/`` (depth maps, true centres,
        ``info.json``). Default: the store's source scene, else the folder
        holding ``gt/`` when ``gt`` is ``.../gt/mesh.ply``.
    spacing : float, optional
        Sampling spacing of both surfaces; default ``min(tau) / 2`` (raised so
        that no surface gets more than :data:`MAX_SAMPLES` samples).
    min_views : int
        A true-surface sample is "seen" when at least this many cameras see it
        (by their true depth maps, ``workers.evaluation.seen_in_view``).
    seen_tolerance : float
        Relative depth tolerance of that z-buffer test.
    redundancy_removal : bool
        Build a store's mesh with thesis 3.8.1 (as ``depfusion export`` does).
    seed : int
        Seed of the surface sampling.

    Returns
    -------
    dict
        ``tau``, ``precision``, ``recall``, ``fscore``, ``completeness``
        (lists following ``tau``), ``accuracy_mean``, ``accuracy_median``,
        ``accuracy_p90`` and more (docs/evaluation.md), ``per_view`` and
        ``centres`` (None when not available).
    """
    t_start = time.perf_counter()
    seconds = {}
    x, stages = _read_inputs(result, gt, scene, min_views, redundancy_removal, seconds)

    # cameras for visibility: the true ones (scene), else the store's
    cameras = x.truth.cameras if x.truth is not None else (tuple(x.store_cams.values()) if x.store_cams else ())
    t = time.perf_counter()
    depths, seen_source = _view_depths(x.truth, cameras, x.G_v, x.G_f)
    seconds["gt_depth"] = time.perf_counter() - t
    mean_depth = _mean_depth(x.truth, depths)
    tau_abs, tau_rel = _parse_taus(_default_taus(taus, mean_depth), mean_depth)

    area_gt = float(ev.triangle_areas(x.G_v, x.G_f).sum())
    area_res = float(ev.triangle_areas(x.R_v, x.R_f).sum()) if len(x.R_f) else 0.0
    spacing = _spacing(spacing, tau_abs, area_gt, area_res)

    t = time.perf_counter()
    g_pts, g_ref, g_ref_f = _samples(x.G_v, x.G_f, spacing, seed)
    r_pts, r_ref, r_ref_f = _samples(x.R_v, x.R_f, spacing, seed + 1)
    seconds["sample"] = time.perf_counter() - t
    stages.update()

    t = time.perf_counter()
    seen = _seen_mask(g_pts, cameras, depths, seen_tolerance, min_views) if seen_source else None
    seconds["seen"] = time.perf_counter() - t
    stages.update()

    t = time.perf_counter()
    cap = DISTANCE_CAP * max(tau_abs)
    d_rg, d_gr = _distances((r_pts, r_ref, r_ref_f, x.R_v, x.R_f), (g_pts, g_ref, g_ref_f, x.G_v, x.G_f), seen, cap)
    seconds["distances"] = time.perf_counter() - t
    stages.update()
    stages.close()
    report = ev.scores_from_distances(d_rg, d_gr, tau_abs, gt_seen_mask=seen)

    t = time.perf_counter()
    per_view = _per_view(x.truth, x.main, x.states, x.R_v, x.R_f)
    seconds["per_view"] = time.perf_counter() - t
    report.update({"tau_relative": tau_rel, "mean_depth": mean_depth, "spacing": float(spacing), "distance_cap": float(cap)})
    report.update(_surface_fields(x, area_res, area_gt))
    report.update(
        {
            "seen": seen_source,
            "min_views": int(min_views),
            "gt_seen_share": float(np.mean(seen)) if seen is not None and seen.size else None,
            "per_view": per_view,
            "centres": _centres(x.store, x.truth, x.store_cams, x.iteration),
        }
    )
    _finish(report, seconds, t_start, x.result)
    return report


@dataclass
class _Inputs:
    """What :func:`evaluate` reads: the result (R_*), its store's state if any, the scene and the truth (G_*)."""

    result: object
    kind: str
    store: object
    R_v: np.ndarray
    R_f: np.ndarray
    iteration: int | None
    main: tuple | None
    states: dict | None
    store_cams: dict | None
    scene: object
    truth: object
    gt: Path
    G_v: np.ndarray
    G_f: np.ndarray


def _read_inputs(result, gt, scene, min_views, redundancy_removal, seconds):
    """``(_Inputs, stages)``: the result and the true surface read (timed into ``seconds``), and the
    progress bar of the stages, two of five done."""
    result, kind = _result_kind(result)
    if int(min_views) < 1:
        raise EvaluateError(f"--min-views (min_views) = {min_views!r}: must be >= 1")
    t = time.perf_counter()
    store, (R_v, R_f, iteration, main, states, store_cams) = _read_result(result, kind, redundancy_removal)
    seconds["read_result"] = time.perf_counter() - t
    stages = progress(total=5, desc="evaluate", unit="stage")  # read, read gt, sample, seen, distances
    stages.update()

    scene = _find_scene(scene, store, gt)
    truth = read_scene_truth(scene) if scene is not None else None
    gt = _gt_path(gt, truth)
    t = time.perf_counter()
    G_v, G_f = _read_gt(gt)
    seconds["read_gt"] = time.perf_counter() - t
    stages.update()
    inputs = _Inputs(result, kind, store, R_v, R_f, iteration, main, states, store_cams, scene, truth, gt, G_v, G_f)
    return inputs, stages


def _surface_fields(x: _Inputs, area_res, area_gt) -> dict:
    """The report's description of what was compared."""
    return {
        "result": str(x.result),
        "result_kind": x.kind,
        "result_vertices": int(len(x.R_v)),
        "result_faces": int(len(x.R_f)),
        "result_area": area_res,
        "iteration": x.iteration,
        "gt": str(x.gt),
        "gt_faces": int(len(x.G_f)),
        "gt_area": area_gt,
        "scene": None if x.scene is None else str(x.scene),
    }


def _finish(report, seconds, t_start, result) -> None:
    """The stage times and JSON-ready statistics (NaN and inf become None) of the report; log it."""
    seconds["total"] = time.perf_counter() - t_start
    report["seconds"] = {k: round(v, 3) for k, v in seconds.items()}
    for key in ("accuracy_mean", "accuracy_median", "accuracy_p90", "completeness_mean", "completeness_median",
                "completeness_p90"):
        report[key] = _finite(report[key])
    log.info("evaluate %s: F = %s at tau = %s (%.1f s)", result, report["fscore"], report["tau"], seconds["total"])


def _result_kind(result):
    """``(result, kind)``: a URL is a store; a path is a store or a mesh file by :func:`result_kind`."""
    from depfusion.storage.store import is_url

    if is_url(result):
        return result, "store"
    result = Path(result)
    return result, result_kind(result)


def _read_result(result, kind, redundancy_removal):
    """``(store, (vertices, faces, iteration, main, states, cameras))`` of a store (its fused mesh and
    per-view state), or ``(None, (vertices, faces, None, None, None, None))`` of a mesh file."""
    if kind == "store":
        from depfusion.storage.store import open_store

        store = open_store(result, "r")
        return store, _store_mesh(store, redundancy_removal)
    R_v, R_f = read_result_mesh(result)
    return None, (R_v, R_f, None, None, None, None)


def _find_scene(scene, store, gt):
    """The scene folder: ``scene`` (checked), else the store's source, else the folder holding ``gt/``."""
    if scene is None:
        candidates = []
        if store is not None and store.info.get("source"):
            candidates.append(Path(store.info["source"]))
        if gt is not None and Path(gt).parent.name == "gt":
            candidates.append(Path(gt).parent.parent)
        return next((c for c in candidates if (c / "scene.json").is_file()), None)
    if not (Path(scene) / "scene.json").is_file():
        raise EvaluateError(f"{scene}: --scene = {str(scene)!r}: has no scene.json")
    return scene


def _gt_path(gt, truth) -> Path:
    """The true surface: ``gt``, else the scene's ``gt/mesh.ply``."""
    if gt is None:
        if truth is None or truth.mesh is None:
            raise EvaluateError("--gt = None: give the true surface (GT.ply), or a --scene with gt/mesh.ply")
        gt = truth.mesh
    return Path(gt)


def _read_gt(gt: Path):
    """The true surface's ``(vertices, faces)``: points, or triangles with an area."""
    try:
        G_v, G_f = read_result_mesh(gt)
    except ResultFileError as exc:
        raise ResultFileError(f"--gt: {exc}") from None
    if len(G_v) == 0 or (len(G_f) and ev.triangle_areas(G_v, G_f).sum() <= 0):
        raise EvaluateError(f"{gt}: --gt = {len(G_v)} vertices, {len(G_f)} faces: the true surface needs points, "
                            "or triangles with an area")
    return G_v, G_f


def _view_depths(truth, cameras, G_v, G_f):
    """``(depths, seen_source)``: the true depth maps by camera id (the scene's ``gt/depth``, else the
    true mesh rasterized in the cameras), and where they came from (None without any)."""
    depths = dict(truth.depths) if truth is not None else {}
    seen_source = "gt/depth" if depths else None
    if not depths and cameras and len(G_f):
        depths = {c.id: ev.rasterize_depth(G_v, G_f, c.K, c.R, c.C, c.width, c.height) for c in cameras}
        seen_source = "rasterized gt mesh"
    return depths, seen_source


def _mean_depth(truth, depths):
    """The mean camera depth: the scene's, else the mean of the true depth maps' positive pixels."""
    mean_depth = truth.mean_depth if truth is not None else None
    if mean_depth is None and depths:
        vals = np.concatenate([d[d > 0].astype(np.float64) for d in depths.values()])
        mean_depth = float(vals.mean()) if vals.size else None
    return mean_depth


def _default_taus(taus, mean_depth):
    """``taus``, or :data:`DEFAULT_TAUS` as percentages of the mean camera depth."""
    if taus is not None:
        return taus
    if mean_depth is None:
        raise EvaluateError(
            "--tau = default: the default is 0.5% and 1% of the mean camera depth, but there are no cameras; "
            "give --tau in world units or a --scene"
        )
    return [f"{100 * r:g}%" for r in DEFAULT_TAUS]


def _spacing(spacing, tau_abs, area_gt, area_res):
    """The sampling spacing: ``spacing`` (checked), else ``min(tau) / 2`` raised to at most MAX_SAMPLES."""
    if spacing is None:
        spacing = min(tau_abs) / 2.0
        return max(spacing, math.sqrt(max(area_gt, area_res) / MAX_SAMPLES))
    if not (math.isfinite(spacing) and spacing > 0):
        raise EvaluateError(f"spacing = {spacing!r}: must be > 0")
    return spacing


def _seen_mask(g_pts, cameras, depths, seen_tolerance, min_views):
    """Which true-surface samples at least ``min_views`` cameras see (by their true depth maps)."""
    seen_count = np.zeros(len(g_pts), np.int32)
    for c in cameras:
        if c.id in depths:
            seen_count += ev.seen_in_view(g_pts, c.K, c.R, c.C, depths[c.id], tolerance=seen_tolerance)
    return seen_count >= int(min_views)


def _distances(res, true, seen, cap):
    """``(d_rg, d_gr)``: result samples to the true surface, and the seen true samples to the result
    (clipped at ``cap``; NaN where unseen). ``res`` and ``true`` are ``(samples, reference,
    reference faces, vertices, faces)`` of :func:`_samples` and the mesh."""
    r_pts, r_ref, r_ref_f, R_v, R_f = res
    g_pts, g_ref, g_ref_f, G_v, G_f = true
    wanted = np.flatnonzero(seen) if seen is not None else np.arange(len(g_pts))
    d_gr = np.full(len(g_pts), np.nan)  # only the seen samples count
    if len(r_pts):
        d_rg = ev.surface_distances(r_pts, g_ref, reference_faces=g_ref_f, vertices=G_v if g_ref_f is not None else None,
                                    faces=G_f if g_ref_f is not None else None)
        d_gr[wanted] = ev.surface_distances(
            g_pts[wanted], r_ref, reference_faces=r_ref_f, vertices=R_v if r_ref_f is not None else None,
            faces=R_f if r_ref_f is not None else None, max_distance=cap,
        )
        d_gr[wanted] = np.minimum(d_gr[wanted], cap)
    else:
        d_rg = np.zeros(0)
        d_gr[wanted] = cap
    return d_rg, d_gr


def _per_view(truth, main, states, R_v, R_f):
    """Per-view depth errors against the true depth maps: the store's depth maps of its main cameras,
    or the result mesh rasterized in every true camera; None without true depth maps."""
    if truth is None or not truth.depths:
        return None
    per_view = []
    true_cams = {c.id: c for c in truth.cameras}
    views = main if states is not None else tuple(c.id for c in truth.cameras)
    for cid in views:
        if cid not in truth.depths:
            continue
        if states is not None:
            depth, visibility, _ = states[cid]
            q = ev.depth_quality(depth, visibility >= 1, truth.depths[cid])
            source = "store"
        else:
            c = true_cams[cid]
            depth = ev.rasterize_depth(R_v, R_f, c.K, c.R, c.C, c.width, c.height)
            q = ev.depth_quality(depth, depth > 0, truth.depths[cid])
            source = "rasterized result"
        per_view.append({"camera": cid, "source": source, **{k: _finite(v) for k, v in q.items()}})
    return per_view


def _centres(store, truth, store_cams, iteration):
    """Input and final camera centre errors of a store's cameras with true centres; None otherwise."""
    if store is None or truth is None or not truth.centres_true:
        return None
    ids = [c for c in store.camera_ids if c in truth.centres_true]
    if not ids:
        return None
    true = np.array([truth.centres_true[c] for c in ids])
    final = np.array([store_cams[c].C for c in ids])
    initial = np.array([{c.id: c for c in store.cameras()}[c].C for c in ids])
    e_final = ev.centre_errors(final, true)
    e_init = ev.centre_errors(initial, true)
    return {
        "cameras": [{"camera": c, "initial": float(a), "final": float(b)} for c, a, b in zip(ids, e_init, e_final)],
        "mean_initial": float(e_init.mean()),
        "mean_final": float(e_final.mean()),
        "iteration": iteration,
    }


def _num(x, fmt="{:.4g}"):
    return "-" if x is None else fmt.format(x)


def format_table(report: dict) -> str:
    """A few lines of text for a person: what was compared, then the scores per tau."""
    r = report
    lines = [
        f"result  {r['result']} ({r['result_kind']}, {r['result_faces']:,} triangles"
        + (f", iteration {r['iteration']}" if r.get("iteration") is not None else "") + ")",
        f"gt      {r['gt']} ({r['gt_faces']:,} triangles, area {r['gt_area']:.4g})",
    ]
    if r.get("seen"):
        lines.append(
            f"seen    {100 * r['gt_seen_share']:.1f}% of the true surface by >= {r['min_views']} camera(s) ({r['seen']})"
        )
    else:
        lines.append("seen    no cameras: recall and completeness are over the whole true surface")
    lines.append(
        f"samples spacing {r['spacing']:.4g}: result {r['result_samples']:,}, gt {r['gt_samples']:,}"
        f" (seen {r['gt_seen_samples']:,}); mean camera depth {_num(r['mean_depth'])}"
    )
    lines.append(
        f"accuracy      result -> true surface: mean {_num(r['accuracy_mean'])}  median {_num(r['accuracy_median'])}"
        f"  p90 {_num(r['accuracy_p90'])}"
    )
    lines.append(
        f"completeness  seen true surface -> result: mean {_num(r['completeness_mean'])}"
        f"  median {_num(r['completeness_median'])}  p90 {_num(r['completeness_p90'])}"
    )
    lines.append("")
    lines.append(f"{'tau':>10} {'(depth)':>8} {'precision':>10} {'recall':>8} {'F-score':>8} {'complete':>9}")
    for i, tau in enumerate(r["tau"]):
        rel = r["tau_relative"][i] if r.get("tau_relative") else None
        lines.append(
            f"{tau:>10.4g} {_num(None if rel is None else 100 * rel, '{:.2g}%'):>8} {r['precision'][i]:>10.4f}"
            f" {r['recall'][i]:>8.4f} {r['fscore'][i]:>8.4f} {r['completeness'][i]:>9.4f}"
        )
    if r.get("per_view"):
        lines.append("")
        lines.append(f"{'camera':>10} {'pixels':>8} {'median':>8} {'<1%':>7} {'>5%':>7} {'covered':>8}  depth of")
        for v in r["per_view"]:
            lines.append(
                f"{v['camera']:>10} {v['pixels']:>8,} {_num(None if v['median'] is None else 100 * v['median'], '{:.3f}%'):>8}"
                f" {_num(None if v['within'] is None else 100 * v['within'], '{:.1f}%'):>7}"
                f" {_num(None if v['floaters'] is None else 100 * v['floaters'], '{:.1f}%'):>7}"
                f" {100 * v['coverage']:>7.1f}%  {v['source']}"
            )
    c = r.get("centres")
    if c:
        lines.append("")
        lines.append(f"{'camera':>10} {'centre error: input':>20} {'final':>10}")
        for e in c["cameras"]:
            lines.append(f"{e['camera']:>10} {e['initial']:>20.4g} {e['final']:>10.4g}")
        lines.append(f"{'mean':>10} {c['mean_initial']:>20.4g} {c['mean_final']:>10.4g}")
    return "\n".join(lines)
