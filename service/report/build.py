"""``depfusion report``: figures of a fused store like thesis Figures 3.2-3.14,
convergence plots and an ``index.html`` with an interactive 3D view.

Per main camera and iteration one PNG per state array present in the store
(``figures/<cam>/itKKK-<kind>.png``, kinds in :data:`KINDS`), the input
image, four convergence plots from the ``iteration-itKKK`` logs
(``figures/convergence-<name>.png``) and ``index.html``, which shows them
and the GLB of :func:`service.export.export_mesh` in a three.js viewer
(vendored in ``service/report_assets/three``, three 0.180.0, MIT). The page
works from ``file://`` without a server: the GLB is embedded base64 in
``assets/model.js`` and the ES modules are served through an import map of
``data:`` URLs (``assets/three-importmap.js``); ``index.html?view=3d`` shows
only the 3D view, filling the window.

Two depth error maps are derived from stored arrays with the fusion's own
kernels when the tasks did not store them: Figure 3.5 (eqs. (3.10)-(3.11)
on the interpolated depths, after discontinuity detection, so the depths of
discontinuity pixels are missing from it) and Figure 3.12 (eqs.
(3.24)-(3.26) on the solved depths and residual). The image colour error
(3.10) and the invisible histogram match (3.13) are drawn only when stored
(``colour_error``, ``histogram_match``).
"""

from __future__ import annotations

import base64
import html
import logging
import re
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from storage.report import ReportFolder, javascript_global, read_asset, read_bytes, write_png
from storage.store import StoreError, open_store, state_path
from workers import discontinuity as disc_k
from . import figures as fig_k
from workers import visibility as vis_k
from workers.options import FusionOptions

from .. import export as export_service
from ..bars import progress
from ..state import step_name

log = logging.getLogger(__name__)

__all__ = ["KINDS", "CONVERGENCE", "FigureEntry", "ReportSummary", "build_report"]


@dataclass(frozen=True)
class Kind:
    name: str
    title: str
    thesis: str  # section / figure


#: Figure kinds in page order; ``it000`` has depth, contrast, visibility only.
KINDS = (
    Kind("depth0", "Initial mean of depths", "Fig. 3.2, eq. (3.8)"),
    Kind("contrast", "Image contrast", "Fig. 3.3, 3.3.4"),
    Kind("visibility0", "Initial visibility", "3.3.2, eqs. (3.5)-(3.7)"),
    Kind("depth_interpolated", "Interpolated depths", "Fig. 3.4, eq. (3.9)"),
    Kind("depth_error", "Depth error with discontinuities", "Fig. 3.5, eqs. (3.10)-(3.11)"),
    Kind("visibility_discontinuity", "Visibility after discontinuity detection", "3.4.3"),
    Kind("order", "Depth model order", "Fig. 3.6, 3.5.3"),
    Kind("depth", "Depths after the solve", "Fig. 3.8 upper, eq. (3.19)"),
    Kind("residual", "Residual of the solve", "Fig. 3.8 lower, eq. (3.25)"),
    Kind("colour_error", "Image colour error", "Fig. 3.10, eq. (3.23)"),
    Kind("depth_error_residual", "Depth error with residual", "Fig. 3.12, eqs. (3.24)-(3.26)"),
    Kind("histogram_match", "Invisible colour histogram match", "Fig. 3.13, eqs. (3.27)-(3.28)"),
    Kind("visibility", "Visibility with discontinuities", "Fig. 3.14, 3.6.4"),
)
_KIND = {k.name: k for k in KINDS}

#: Convergence plots: name -> title.
CONVERGENCE = {
    "labels": "Pixels per visibility label (all main cameras)",
    "repaired": "Repaired and split correspondences, changed labels",
    "residual": "Residual of the depth solve",
    "centre_shift": "Camera centre shift per iteration (3.5.5)",
}

_LABEL_LEGEND = [("v = 2 data", fig_k.LABEL_COLOURS[2]), ("v = 1 interpolated", fig_k.LABEL_COLOURS[1]),
                 ("v = 0 hidden", fig_k.LABEL_COLOURS[0])]
_DISC_LEGEND = [("discontinuity", fig_k.DISCONTINUITY_COLOUR)]
_ORDER_LEGEND = [("order 2", fig_k.ORDER_COLOURS[2]), ("order 1", fig_k.ORDER_COLOURS[1]),
                 ("order 0", fig_k.ORDER_COLOURS[0]), ("not visible", fig_k.ORDER_COLOURS[3])]
_ERROR_DISCONTINUITY = np.array([255, 0, 255], np.uint8)  # magenta over error maps

# three.js modules of the viewer: import specifier -> vendored file (npm three 0.180.0)
THREE_MODULES = {
    "three": "three/build/three.module.min.js",
    "three/core": "three/build/three.core.min.js",
    "three/addons/loaders/GLTFLoader.js": "three/examples/jsm/loaders/GLTFLoader.js",
    "three/addons/controls/OrbitControls.js": "three/examples/jsm/controls/OrbitControls.js",
    "three/addons/utils/BufferGeometryUtils.js": "three/examples/jsm/utils/BufferGeometryUtils.js",
    "depfusion/viewer": "viewer.js",
}
# relative imports inside them, which a data: URL module cannot resolve, become specifiers
_REWRITE = {
    "./three.core.min.js": "three/core",
    "../utils/BufferGeometryUtils.js": "three/addons/utils/BufferGeometryUtils.js",
}
_RELATIVE_IMPORT = re.compile(r"""(?:\bfrom|\bimport)\s*\(?\s*["']\.\.?/""")


@dataclass(frozen=True)
class FigureEntry:
    camera: str | None  # None for convergence plots
    iteration: int | None  # None for the input image and convergence plots
    kind: str
    path: str  # relative to the report folder
    title: str
    size: tuple[int, int]  # (height, width) pixels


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


# ---------------------------------------------------------------------------
# per-camera figures (runs in worker processes when processes > 1)


def _read(store, k, cam, name):
    path = state_path(k, name, cam)
    return store.read_array(path) if store.exists(path) else None


def _depth_limits(store, cam, iterations):
    for k in reversed(iterations):
        depth = _read(store, k, cam, "depth")
        if depth is not None:
            vis = _read(store, k, cam, "visibility_discontinuity")
            mask = (depth > 0) if vis is None else (vis >= 1) & (depth > 0)
            return fig_k.robust_limits(depth, mask)
    return None


def _camera_figures(store_path, staging, cam, iterations, options: dict, dpi) -> dict:
    """All figures of one main camera; returns their entries and residual statistics."""
    store = open_store(store_path)
    o = FusionOptions.from_dict(options, source=f"{store_path}/commits/fusion")
    entries, absent, medians = [], [], {}
    dlim = _depth_limits(store, cam, iterations)

    def put(k, kind, rgb, colorbar=None, legend=None):
        spec = _KIND.get(kind)
        label = spec.title if spec else "Input image"
        title = f"{cam}, iteration {k}: {label}" + (f" ({spec.thesis})" if spec else "") if k is not None else f"{cam}: {label}"
        pixels = fig_k.render_map(rgb, title=title, colorbar=colorbar, legend=legend, dpi=dpi)
        rel = f"figures/{cam}/image.png" if k is None else f"figures/{cam}/it{k:03d}-{kind}.png"
        write_png(Path(staging) / rel, pixels)
        entries.append(FigureEntry(cam, k, kind, rel, title, pixels.shape[:2]))

    def scalar(k, kind, values, mask, *, cmap="viridis", limits=None, log=False, label="", overlay=None):
        rgb, used = fig_k.scalar_colours(values, mask, cmap=cmap, limits=limits, log=log)
        legend = None
        if overlay is not None:
            rgb[overlay] = _ERROR_DISCONTINUITY
            legend = [("discontinuity", _ERROR_DISCONTINUITY)]
        put(k, kind, rgb, colorbar={"cmap": cmap, "limits": used, "log": log, "label": label}, legend=legend)

    put(None, "image", store.read_image(cam))
    for k in iterations:
        if k == 0:
            depth = _read(store, 0, cam, "depth")
            if depth is not None:
                scalar(0, "depth0", depth, depth > 0, limits=dlim, label="depth (z)")
            contrast = _read(store, 0, cam, "contrast")
            if contrast is not None:
                scalar(0, "contrast", contrast, None, limits=(0.0, 1.0), label="contrast")
            vis = _read(store, 0, cam, "visibility")
            if vis is not None:
                put(0, "visibility0", fig_k.label_colours(vis), legend=_LABEL_LEGEND)
            continue
        vd = _read(store, k, cam, "visibility_discontinuity")
        disc = _read(store, k, cam, "discontinuity")
        disc = None if disc is None else disc.astype(bool)
        di = _read(store, k, cam, "depth_interpolated")
        if di is not None and vd is not None:
            scalar(k, "depth_interpolated", di, (vd >= 1) & (di > 0), limits=dlim, label="depth (z)")
            err = _read(store, k, cam, "depth_error")
            if err is None:
                _, err = disc_k.local_depth_error(di, vd >= 1, sigma_lambda=o.sigma_lambda)  # (3.10)-(3.11)
            scalar(k, "depth_error", err, vd >= 1, log=True, label="normalised depth error", overlay=disc)
        if vd is not None:
            put(k, "visibility_discontinuity", fig_k.label_colours(vd, disc), legend=_LABEL_LEGEND + _DISC_LEGEND)
        order = _read(store, k, cam, "order")
        if order is not None:
            put(k, "order", fig_k.order_colours(order), legend=_ORDER_LEGEND)
        depth = _read(store, k, cam, "depth")
        residual = _read(store, k, cam, "residual")
        if depth is not None and vd is not None:
            scalar(k, "depth", depth, (vd >= 1) & (depth > 0), limits=dlim, label="depth (z)")
        if residual is not None and vd is not None:
            scalar(k, "residual", residual, vd >= 1, cmap="magma", log=True, label="|residual|")
            r = np.abs(residual[vd >= 1])
            medians[k] = float(np.median(r)) if r.size else float("nan")
        ran_visibility = store.exists(state_path(k, "visibility", cam))  # not in the last iteration (3.7)
        ce = _read(store, k, cam, "colour_error")
        if ce is not None:
            scalar(k, "colour_error", ce, None, label="colour error")
        elif ran_visibility:
            absent.append(("colour_error", k))
        der = _read(store, k, cam, "depth_error_residual")
        if der is None and depth is not None and residual is not None and vd is not None:
            sigma_sq = vis_k.residual_sigma(residual, depth, vd >= 1, sigma_lambda0_sq=o.sigma_lambda0_sq)  # (3.25)-(3.26)
            der = vis_k.depth_error_8(depth, vd >= 1, sigma_sq)  # (3.24)
        if der is not None and vd is not None:
            scalar(k, "depth_error_residual", der, vd >= 1, log=True, label="depth error", overlay=disc)
        hm = _read(store, k, cam, "histogram_match")
        if hm is not None:
            scalar(k, "histogram_match", hm, None, limits=fig_k.robust_limits(hm, None, percentiles=(0, 100)),
                   label="histogram match")
        elif ran_visibility:
            absent.append(("histogram_match", k))
        vis = _read(store, k, cam, "visibility") if ran_visibility else None
        if vis is not None:
            put(k, "visibility", fig_k.label_colours(vis, disc), legend=_LABEL_LEGEND + _DISC_LEGEND)
    return {"camera": cam, "entries": entries, "absent": absent, "residual_median": medians}


# ---------------------------------------------------------------------------
# convergence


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


# ---------------------------------------------------------------------------
# viewer assets and the page


def importmap_script() -> str:
    """``assets/three-importmap.js``: a classic script adding the import map of ``data:`` URL modules."""
    imports = {}
    for spec, rel in THREE_MODULES.items():
        src = read_asset(rel).decode("utf-8")
        for a, b in _REWRITE.items():
            src = src.replace(f'"{a}"', f'"{b}"').replace(f"'{a}'", f"'{b}'")
        if _RELATIVE_IMPORT.search(src):
            raise RuntimeError(f"vendored module {rel} still has a relative import; extend service.report._REWRITE")
        imports[spec] = "data:text/javascript;base64," + base64.b64encode(src.encode("utf-8")).decode("ascii")
    return (
        javascript_global("DEPFUSION_IMPORTS", imports)
        + "(function () {\n  var map = document.createElement('script');\n  map.type = 'importmap';\n"
        "  map.textContent = JSON.stringify({imports: window.DEPFUSION_IMPORTS});\n"
        "  document.currentScript.after(map);\n})();\n"
    )


_CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.5em; color: #222; }
h1 { font-size: 1.5em; margin: 0 0 .3em; } h2 { margin-top: 1.6em; } h3 { margin: 1.2em 0 .4em; }
#viewer { width: 100%; max-width: 960px; height: 540px; background: #1e2a38; position: relative; }
#viewer-status { color: #555; font-size: .9em; }
.grid { display: flex; flex-wrap: wrap; gap: 6px; }
.grid figure { margin: 0; width: 240px; } .grid img { width: 240px; border: 1px solid #ddd; }
.grid figcaption { font-size: .75em; color: #555; }
.plots img { max-width: 48%; min-width: 360px; }
table.meta td { padding: 0 1em 0 0; vertical-align: top; } .note { color: #8a4b00; }
html.viewer-only body { margin: 0; } html.viewer-only body > * { display: none; }
html.viewer-only body > #viewer-section { display: block; } html.viewer-only #viewer-section > * { display: none; }
html.viewer-only #viewer { display: block; position: fixed; inset: 0; width: auto; height: auto; max-width: none; }
"""


def _store_name(store) -> str:
    """The last part of a store's path or URL."""
    return str(store.path).rstrip("/").rsplit("/", 1)[-1]


def _page(summary: ReportSummary, store, logs, fusion_meta, cams) -> str:
    e = html.escape
    figs = summary.figures
    conv = [f for f in figs if f.camera is None]
    last = logs[-1] if logs else {}
    rows = [
        ("store", str(store.path)),
        ("main cameras", ", ".join(cams)),
        ("iterations", f"{len(summary.iterations) - 1} (converged)" if fusion_meta.get("converged")
         else f"{len(summary.iterations) - 1}"),
        ("last labels v=0/1/2", " / ".join(f"{n:,}" for n in last.get("labels", []))),
    ]
    out = [
        "<!doctype html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>depfusion report: {e(_store_name(store))}</title>",
        "<script>if (/[?&]view=3d\\b/.test(location.search)) document.documentElement.classList.add('viewer-only');</script>",
        f"<style>{_CSS}</style>",
    ]
    if summary.model:
        out += ['<script src="assets/three-importmap.js"></script>', '<script src="assets/model.js"></script>',
                '<script src="assets/view.js"></script>']
    out += ["</head><body>",
            f"<h1>depfusion report: {e(_store_name(store))}</h1>",
            '<table class="meta">' + "".join(f"<tr><td>{e(a)}</td><td>{e(b)}</td></tr>" for a, b in rows) + "</table>",
            '<section id="viewer-section"><h2>3D view</h2>']
    if summary.model:
        out.append('<div id="viewer"></div><p id="viewer-status">the 3D view needs JavaScript and WebGL 2</p>')
        out.append(f'<p><a href="{e(summary.model)}">{e(summary.model)}</a> (glTF binary, from <code>depfusion export --format glb</code>)</p>')
    else:
        out.append(f'<p class="note">{e(summary.model_note)}</p>')
    out.append("</section>")
    out.append('<section id="convergence"><h2>Convergence</h2><div class="plots">')
    out += [f'<a href="{e(f.path)}"><img src="{e(f.path)}" alt="{e(f.title)}" title="{e(f.title)}"></a>' for f in conv]
    out.append("</div></section>")
    if summary.absent:
        missing = ", ".join(f"{_KIND[k].title} ({_KIND[k].thesis})" for k in summary.absent)
        out.append(f'<p class="note">Not in this store (computed by the visibility task, not stored): {e(missing)}.</p>')
    for c in cams:
        out.append(f'<section id="cam-{e(c)}"><h2>Camera {e(c)}</h2>')
        mine = [f for f in figs if f.camera == c]
        for k in [None] + list(summary.iterations):
            row = [f for f in mine if f.iteration == k]
            if not row:
                continue
            out.append(f"<h3>{'input image' if k is None else f'iteration {k}'}</h3><div class=\"grid\">")
            for f in row:
                cap = "input image" if k is None else f"{_KIND[f.kind].title} ({_KIND[f.kind].thesis})"
                out.append(f'<figure><a href="{e(f.path)}"><img loading="lazy" src="{e(f.path)}" alt="{e(f.title)}"></a>'
                           f"<figcaption>{e(cap)}</figcaption></figure>")
            out.append("</div>")
        out.append("</section>")
    if summary.model:
        out.append('<script type="module">import "depfusion/viewer";</script>')
    out += ["</body></html>", ""]
    return "\n".join(out)


def camera_colours(n: int) -> list[str]:
    """``n`` distinct colours (``#rrggbb``), one per main camera in order: hues a golden angle apart."""
    import colorsys

    out = []
    for i in range(n):
        r, g, b = colorsys.hsv_to_rgb((0.07 + 0.618034 * i) % 1.0, 0.8, 0.95)
        out.append("#%02x%02x%02x" % (round(255 * r), round(255 * g), round(255 * b)))
    return out


def _view_hint(store, iteration, cams) -> dict:
    """Where the 3D view opens: through the first main camera (its centre at ``iteration``, viewing
    direction, up, and the half-angle tangents of its image, world frame), and the colour of each
    main camera for the view's camera-of-origin colouring."""
    from ..state import cameras_at

    at = cameras_at(store, iteration)
    first = at[cams[0]]
    R, K = np.asarray(first.R, dtype=np.float64), np.asarray(first.K, dtype=np.float64)
    return {
        "from": first.id,
        "eye": np.asarray(first.C, dtype=np.float64).reshape(3).tolist(),
        "forward": R[2].tolist(),
        "up": (-R[1]).tolist(),  # image y points down
        "tan_x": float(first.width / 2.0 / K[0, 0]),
        "tan_y": float(first.height / 2.0 / K[1, 1]),
        "cameras": [{"id": c, "colour": colour} for c, colour in zip(cams, camera_colours(len(cams)))],
    }


# ---------------------------------------------------------------------------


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
    if fusion_meta.get("main_cameras"):
        main = tuple(fusion_meta["main_cameras"])
    else:
        main = tuple(c for c in store.camera_ids if store.committed(step_name("initialise", 0, c)))
    cams = main if cameras is None else tuple(cameras)
    unknown = [c for c in cams if c not in main]
    if unknown:
        raise StoreError(f"{store.path}: --cameras = {','.join(unknown)}: not main cameras of the fusion ({', '.join(main)})")
    iterations = tuple(int(e["iteration"]) for e in logs)

    with ReportFolder(out_dir) as folder:
        summary = ReportSummary(Path(out_dir), cams, iterations)
        jobs = [(str(store.path), str(folder.staging), c, iterations, options, int(dpi)) for c in cams]
        if processes > 1 and len(jobs) > 1:
            with ProcessPoolExecutor(max_workers=int(min(processes, len(jobs)))) as pool:
                results = list(progress(pool.map(_camera_figures, *zip(*jobs)), total=len(jobs), desc="report figures",
                                        unit="camera"))
        else:
            results = [_camera_figures(*job) for job in progress(jobs, desc="report figures", unit="camera")]
        medians = {}
        for r in results:
            summary.figures += r["entries"]
            medians[r["camera"]] = r["residual_median"]
            for kind, k in r["absent"]:
                summary.absent.setdefault(kind, set()).add(k)
        summary.absent = {k: sorted(v) for k, v in summary.absent.items()}
        summary.figures += _convergence(folder, logs, cams, medians, dpi)

        if model:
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
                folder.text("assets/view.js", javascript_global("DEPFUSION_VIEW", _view_hint(store, iterations[-1], cams)))
        else:
            summary.model_note = "3D view not requested"
        folder.text("index.html", _page(summary, store, logs, fusion_meta, cams))
        summary.path = folder.finish()
    summary.seconds = time.perf_counter() - t0
    log.info("%s", summary)
    return summary
