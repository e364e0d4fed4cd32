"""``depfusion report``: figures of a fused store, convergence plots and an HTML page with a 3D view.

* :mod:`.build` -- :func:`build_report`, the orchestration (read the store,
  draw, write the report folder);
* :mod:`.camera_figures` -- the per-camera figures (:data:`KINDS`, thesis
  Figures 3.2-3.14);
* :mod:`.figures` -- figure kernels: colouring of state arrays and drawing
  into RGBA arrays;
* :mod:`.page` -- ``index.html``, the import map of the vendored three.js
  modules, where the 3D view opens;
* ``assets/`` -- the viewer (``viewer.js``) and three.js (package data).
"""

from .build import CONVERGENCE, KINDS, FigureEntry, ReportSummary, build_report

__all__ = ["KINDS", "CONVERGENCE", "FigureEntry", "ReportSummary", "build_report"]
