"""The page of ``depfusion report``: ``index.html``, the import map of the vendored three.js modules and
where the 3D view opens.

The page works from ``file://`` without a server: the ES modules of the
viewer (``assets/``, three 0.180.0, MIT, see ``assets/three/VENDORED.md``)
are served through an import map of ``data:`` URLs
(:func:`importmap_script`); ``index.html?view=3d`` shows only the 3D view,
filling the window.
"""

from __future__ import annotations

import base64
import html
import re
from typing import TYPE_CHECKING

import numpy as np

from depfusion.storage.report import javascript_global, read_asset

from .camera_figures import KINDS

if TYPE_CHECKING:
    from .build import ReportSummary

__all__ = ["THREE_MODULES", "importmap_script", "page_html", "camera_colours", "view_hint"]

_KIND = {k.name: k for k in KINDS}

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



def importmap_script() -> str:
    """``assets/three-importmap.js``: a classic script adding the import map of ``data:`` URL modules."""
    imports = {}
    for spec, rel in THREE_MODULES.items():
        src = read_asset(rel).decode("utf-8")
        for a, b in _REWRITE.items():
            src = src.replace(f'"{a}"', f'"{b}"').replace(f"'{a}'", f"'{b}'")
        if _RELATIVE_IMPORT.search(src):
            raise RuntimeError(f"vendored module {rel} still has a relative import; extend depfusion.service.report.page._REWRITE")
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


def page_html(summary: ReportSummary, store, logs, fusion_meta, cams) -> str:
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


def view_hint(store, iteration, cams) -> dict:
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
