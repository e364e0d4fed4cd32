"""``depfusion report``: :func:`build_report` writes the figures of a fused store like thesis
Figures 3.2-3.14, convergence plots and an ``index.html`` with an interactive 3D view.

Per main camera and iteration one PNG per state array present in the store
(``figures/<cam>/itKKK-<kind>.png``, kinds in :data:`KINDS`,
:mod:`service.report.camera_figures`), the input image, four convergence
plots from the ``iteration-itKKK`` logs (``figures/convergence-<name>.png``)
and ``index.html`` (:mod:`service.report.page`), which shows them and the
GLB of :func:`service.export.export_mesh` in a three.js viewer (vendored in
``service/report/assets/three``, three 0.180.0, MIT). The GLB is embedded
base64 in ``assets/model.js``. The report is staged and renamed into place
when complete (``storage.report.ReportFolder``).
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from depfusion.storage.report import ReportFolder, javascript_global, read_bytes
from depfusion.storage.store import StoreError, open_store
from depfusion.workers.options import FusionOptions

from .. import export as export_service
from ..bars import progress
from ..state import step_name
from . import figures as fig_k
from .camera_figures import KINDS, FigureEntry, camera_figures
from .page import importmap_script, page_html, view_hint

log = logging.getLogger(__name__)

__all__ = ["KINDS", "CONVERGENCE", "FigureEntry", "ReportSummary", "build_report"]

#: Convergence plots: name -> title.
CONVERGENCE = {
    "labels": "Pixels per visibility label (all main cameras)",
    "repaired": "Repaired and split correspondences, changed labels",
    "residual": "Residual of the depth solve",
    "centre_shift": "Camera centre shift per iteration (3.5.5)",
}


@dataclass
class ReportSummary:
    path: Path
    cameras: tuple[str, ...]
    iterations: tuple[int, ...]
    figures: list[FigureEntry] = field(default_factory=list)
    absent: dict = field(default_factory=dict)  # kind -> iterations where it is not in the store
    model: str | None = None  # relative GLB path, None without 3D view
    model_note: str = ""
    seconds: float = 0.0

    def __str__(self) -> str:
        n = sum(1 for f in self.figures if f.camera is not None)
        m = sum(1 for f in self.figures if f.camera is None)
        view = f"3D view of {self.model}" if self.model else f"no 3D view ({self.model_note})"
        return (f"wrote {self.path / 'index.html'}: {n} figures of {len(self.cameras)} cameras x "
                f"{len(self.iterations)} iterations, {m} convergence plots, {view}; {self.seconds:.1f} s")


def _series(logs, key):
    return np.array([float(e[key]) if key in e else np.nan for e in logs])


def _convergence(folder, logs, cams, medians, dpi) -> list[FigureEntry]:
    x = np.array([e["iteration"] for e in logs], dtype=float)
    later = [e for e in logs if e["iteration"] >= 1]
    xl = np.array([e["iteration"] for e in later], dtype=float)
    plots = {
        "labels": dict(x=x, series=[(f"v = {v}", [e["labels"][v] for e in logs]) for v in (2, 1, 0)],
                       ylabel="pixels", log="symlog", colours=[fig_k.LABEL_COLOURS[v] for v in (2, 1, 0)]),
        "repaired": dict(x=xl, series=[("repaired", _series(later, "repaired")), ("split", _series(later, "split")),
                                       ("changed labels", _series(later, "changed_labels"))],
                         ylabel="count", log="symlog"),
        "residual": dict(
            x=xl,
            series=[("relative, warm start", [e.get("solver", {}).get("initial_relative_residual", np.nan) for e in later]),
                    ("relative, solved", [e.get("solver", {}).get("relative_residual", np.nan) for e in later])]
            + [(f"median |r| {c}", [medians.get(c, {}).get(int(k), np.nan) for k in xl]) for c in cams],
            ylabel="residual", log=True),
        "centre_shift": dict(x=xl, series=[(c, [e.get("centre_shift", {}).get(c, np.nan) for e in later]) for c in cams],
                             ylabel="shift (world units)", log=True),
    }
    entries = []
    for name, spec in plots.items():
        pixels = fig_k.render_plot(spec["x"], spec["series"], title=CONVERGENCE[name], xlabel="iteration",
                                   ylabel=spec["ylabel"], log=spec["log"], dpi=dpi, colours=spec.get("colours"))
        rel = folder.png(f"figures/convergence-{name}.png", pixels)
        entries.append(FigureEntry(None, None, name, rel, CONVERGENCE[name], pixels.shape[:2]))
    return entries


def _iteration_logs(store) -> list[dict]:
    logs = []
    k = 0
    while True:
        rec = store.committed(step_name("iteration", k))
        if rec is None:
            return logs
        logs.append(rec["metadata"])
        k += 1


def build_report(store_path, out_dir, *, glb=None, cameras=None, dpi: int = 72, processes: int = 1,
                 model: bool = True, simplify: float | None = None) -> ReportSummary:
    """Write the report of a fused store into the folder ``out_dir``.

    Parameters
    ----------
    store_path : path
        A store after ``depfusion run`` (at least iteration 0 committed).
    out_dir : path
        Report folder; an existing report (or empty folder) there is replaced
        when the new one is complete; any other existing path is refused.
    glb : path, optional
        A GLB to show instead of exporting one with
        ``service.export.export_mesh(store, ..., format="glb")``.
    cameras : sequence of str, optional
        Only these main cameras (default all).
    dpi : int
        Figure resolution (72: a 640x480 camera gives 461x310 pixel maps).
    processes : int
        Cameras drawn in parallel worker processes (1: inline).
    model : bool
        Include the 3D view (export the GLB).
    simplify : float, optional
        Fraction of the triangles the exported GLB keeps (``export_mesh(simplify=)``).

    Returns
    -------
    ReportSummary
    """
    t0 = time.perf_counter()
    if not isinstance(processes, (int, np.integer)) or processes < 1:
        raise ValueError(f"processes must be an integer >= 1, got {processes!r}")
    if not isinstance(dpi, (int, np.integer)) or not 20 <= dpi <= 300:
        raise ValueError(f"dpi must be an integer in [20, 300], got {dpi!r}")
    store = open_store(store_path)
    logs = _iteration_logs(store)
    if not logs:
        raise StoreError(f"{store.path}: commits/iteration-it000 = missing: the store holds no fused state; "
                         "run `depfusion run` first")
    fusion = store.committed("fusion")
    fusion_meta = fusion["metadata"] if fusion else {}
    options = fusion_meta.get("options") or FusionOptions().to_dict()
    cams = _report_cameras(store, fusion_meta, cameras)
    iterations = tuple(int(e["iteration"]) for e in logs)

    with ReportFolder(out_dir) as folder:
        summary = ReportSummary(Path(out_dir), cams, iterations)
        jobs = [(str(store.path), str(folder.staging), c, iterations, options, int(dpi)) for c in cams]
        medians = _add_camera_figures(summary, jobs, processes)
        summary.figures += _convergence(folder, logs, cams, medians, dpi)
        if model:
            _add_model(folder, summary, store, fusion, glb, simplify)
        else:
            summary.model_note = "3D view not requested"
        folder.text("index.html", page_html(summary, store, logs, fusion_meta, cams))
        summary.path = folder.finish()
    summary.seconds = time.perf_counter() - t0
    log.info("%s", summary)
    return summary


def _report_cameras(store, fusion_meta, cameras) -> tuple[str, ...]:
    """The main cameras of the fusion, or those of them in ``cameras``."""
    if fusion_meta.get("main_cameras"):
        main = tuple(fusion_meta["main_cameras"])
    else:
        main = tuple(c for c in store.camera_ids if store.committed(step_name("initialise", 0, c)))
    cams = main if cameras is None else tuple(cameras)
    unknown = [c for c in cams if c not in main]
    if unknown:
        raise StoreError(f"{store.path}: --cameras = {','.join(unknown)}: not main cameras of the fusion ({', '.join(main)})")
    return cams


def _add_camera_figures(summary, jobs, processes) -> dict:
    """Draw every camera's figures (in ``processes`` worker processes), add them and the kinds absent
    to ``summary``; returns camera -> iteration -> median |residual|."""
    if processes > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=int(min(processes, len(jobs)))) as pool:
            results = list(progress(pool.map(camera_figures, *zip(*jobs)), total=len(jobs), desc="report figures",
                                    unit="camera"))
    else:
        results = [camera_figures(*job) for job in progress(jobs, desc="report figures", unit="camera")]
    medians = {}
    for r in results:
        summary.figures += r["entries"]
        medians[r["camera"]] = r["residual_median"]
        for kind, k in r["absent"]:
            summary.absent.setdefault(kind, set()).add(k)
    summary.absent = {k: sorted(v) for k, v in summary.absent.items()}
    return medians


def _add_model(folder, summary, store, fusion, glb, simplify):
    """The 3D view: the GLB (``glb``, else exported from the store) and the viewer's assets; or a note
    in ``summary.model_note`` why there is none."""
    cams, iterations = summary.cameras, summary.iterations
    if glb is not None:
        data = read_bytes(glb)
        summary.model = folder.data("model.glb", data)
    elif fusion is None:
        summary.model_note = "no 3D view: the fusion is not finished (commits/fusion is missing)"
    elif "glb" in getattr(export_service, "FORMATS", ()):
        mesh = export_service.export_mesh(store.path, folder.path("model.glb"), format="glb", cameras=cams,
                                          simplify=simplify, y_up=True)
        log.info("report: %s", mesh)
        summary.model = "model.glb"
        data = read_bytes(folder.path("model.glb"))
    else:
        summary.model_note = "3D view unavailable: this depfusion's export has no GLB format"
    if summary.model:
        folder.text("assets/three-importmap.js", importmap_script())
        folder.text("assets/model.js", javascript_global("DEPFUSION_GLB", data))
        folder.text("assets/view.js", javascript_global("DEPFUSION_VIEW", view_hint(store, iterations[-1], cams)))
