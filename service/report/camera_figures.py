"""Per-camera figures of ``depfusion report``: one PNG per state array of a main camera and iteration.

:data:`KINDS` are the figure kinds in page order (thesis Figures 3.2-3.14).
Two depth error maps are derived from stored arrays with the fusion's own
kernels when the tasks did not store them: Figure 3.5 (eqs. (3.10)-(3.11) on
the interpolated depths, after discontinuity detection) and Figure 3.12
(eqs. (3.24)-(3.26) on the solved depths and residual).
:func:`camera_figures` runs in worker processes when the report draws
cameras in parallel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from depfusion.storage.report import write_png
from depfusion.storage.store import open_store, state_path
from depfusion.workers import discontinuity as disc_k
from depfusion.workers import visibility as vis_k
from depfusion.workers.options import FusionOptions

from . import figures as fig_k

__all__ = ["Kind", "KINDS", "FigureEntry", "camera_figures"]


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

_LABEL_LEGEND = [("v = 2 data", fig_k.LABEL_COLOURS[2]), ("v = 1 interpolated", fig_k.LABEL_COLOURS[1]),
                 ("v = 0 hidden", fig_k.LABEL_COLOURS[0])]
_DISC_LEGEND = [("discontinuity", fig_k.DISCONTINUITY_COLOUR)]
_ORDER_LEGEND = [("order 2", fig_k.ORDER_COLOURS[2]), ("order 1", fig_k.ORDER_COLOURS[1]),
                 ("order 0", fig_k.ORDER_COLOURS[0]), ("not visible", fig_k.ORDER_COLOURS[3])]
_ERROR_DISCONTINUITY = np.array([255, 0, 255], np.uint8)  # magenta over error maps


@dataclass(frozen=True)
class FigureEntry:
    camera: str | None  # None for convergence plots
    iteration: int | None  # None for the input image and convergence plots
    kind: str
    path: str  # relative to the report folder
    title: str
    size: tuple[int, int]  # (height, width) pixels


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


class _CameraFigures:
    """The figures of one main camera, each written to the staging folder as it is drawn."""

    def __init__(self, staging, cam, dpi):
        self.staging, self.cam, self.dpi = staging, cam, dpi
        self.entries = []

    def put(self, k, kind, rgb, colorbar=None, legend=None):
        cam = self.cam
        spec = _KIND.get(kind)
        label = spec.title if spec else "Input image"
        title = f"{cam}, iteration {k}: {label}" + (f" ({spec.thesis})" if spec else "") if k is not None else f"{cam}: {label}"
        pixels = fig_k.render_map(rgb, title=title, colorbar=colorbar, legend=legend, dpi=self.dpi)
        rel = f"figures/{cam}/image.png" if k is None else f"figures/{cam}/it{k:03d}-{kind}.png"
        write_png(Path(self.staging) / rel, pixels)
        self.entries.append(FigureEntry(cam, k, kind, rel, title, pixels.shape[:2]))

    def scalar(self, k, kind, values, mask, *, cmap="viridis", limits=None, log=False, label="", overlay=None):
        rgb, used = fig_k.scalar_colours(values, mask, cmap=cmap, limits=limits, log=log)
        legend = None
        if overlay is not None:
            rgb[overlay] = _ERROR_DISCONTINUITY
            legend = [("discontinuity", _ERROR_DISCONTINUITY)]
        self.put(k, kind, rgb, colorbar={"cmap": cmap, "limits": used, "log": log, "label": label}, legend=legend)


def camera_figures(store_path, staging, cam, iterations, options: dict, dpi) -> dict:
    """All figures of one main camera; returns their entries, the kinds absent per iteration and the
    median absolute residual per iteration."""
    store = open_store(store_path)
    o = FusionOptions.from_dict(options, source=f"{store_path}/commits/fusion")
    figs = _CameraFigures(staging, cam, dpi)
    absent, medians = [], {}
    dlim = _depth_limits(store, cam, iterations)
    figs.put(None, "image", store.read_image(cam))
    for k in iterations:
        if k == 0:
            _initial_figures(figs, store, cam, dlim)
        else:
            _iteration_figures(figs, store, k, cam, o, dlim, absent, medians)
    return {"camera": cam, "entries": figs.entries, "absent": absent, "residual_median": medians}


def _initial_figures(figs, store, cam, dlim):
    """Iteration 0: initial depths (3.8), contrast (3.3.4), initial visibility (3.3.2)."""
    depth = _read(store, 0, cam, "depth")
    if depth is not None:
        figs.scalar(0, "depth0", depth, depth > 0, limits=dlim, label="depth (z)")
    contrast = _read(store, 0, cam, "contrast")
    if contrast is not None:
        figs.scalar(0, "contrast", contrast, None, limits=(0.0, 1.0), label="contrast")
    vis = _read(store, 0, cam, "visibility")
    if vis is not None:
        figs.put(0, "visibility0", fig_k.label_colours(vis), legend=_LABEL_LEGEND)


def _iteration_figures(figs, store, k, cam, o, dlim, absent, medians):
    """Iteration ``k`` >= 1 in :data:`KINDS` order; appends ``(kind, k)`` to ``absent`` for the
    visibility task's arrays it did not store and ``medians[k]`` (median |residual|)."""
    vd = _read(store, k, cam, "visibility_discontinuity")
    disc = _read(store, k, cam, "discontinuity")
    disc = None if disc is None else disc.astype(bool)
    di = _read(store, k, cam, "depth_interpolated")
    if di is not None and vd is not None:
        figs.scalar(k, "depth_interpolated", di, (vd >= 1) & (di > 0), limits=dlim, label="depth (z)")
        err = _read(store, k, cam, "depth_error")
        if err is None:
            _, err = disc_k.local_depth_error(di, vd >= 1, sigma_lambda=o.sigma_lambda)  # (3.10)-(3.11)
        figs.scalar(k, "depth_error", err, vd >= 1, log=True, label="normalised depth error", overlay=disc)
    if vd is not None:
        figs.put(k, "visibility_discontinuity", fig_k.label_colours(vd, disc), legend=_LABEL_LEGEND + _DISC_LEGEND)
    order = _read(store, k, cam, "order")
    if order is not None:
        figs.put(k, "order", fig_k.order_colours(order), legend=_ORDER_LEGEND)
    depth = _read(store, k, cam, "depth")
    residual = _read(store, k, cam, "residual")
    if depth is not None and vd is not None:
        figs.scalar(k, "depth", depth, (vd >= 1) & (depth > 0), limits=dlim, label="depth (z)")
    if residual is not None and vd is not None:
        figs.scalar(k, "residual", residual, vd >= 1, cmap="magma", log=True, label="|residual|")
        r = np.abs(residual[vd >= 1])
        medians[k] = float(np.median(r)) if r.size else float("nan")
    ran_visibility = store.exists(state_path(k, "visibility", cam))  # not in the last iteration (3.7)
    _visibility_figures(figs, store, k, cam, o, vd, disc, depth, residual, ran_visibility, absent)


def _visibility_figures(figs, store, k, cam, o, vd, disc, depth, residual, ran_visibility, absent):
    """The visibility step's figures of iteration ``k``: colour error (3.23), depth error with residual
    (3.24)-(3.26), histogram match (3.27)-(3.28), visibility (3.6.4)."""
    ce = _read(store, k, cam, "colour_error")
    if ce is not None:
        figs.scalar(k, "colour_error", ce, None, label="colour error")
    elif ran_visibility:
        absent.append(("colour_error", k))
    der = _read(store, k, cam, "depth_error_residual")
    if der is None and depth is not None and residual is not None and vd is not None:
        sigma_sq = vis_k.residual_sigma(residual, depth, vd >= 1, sigma_lambda0_sq=o.sigma_lambda0_sq)  # (3.25)-(3.26)
        der = vis_k.depth_error_8(depth, vd >= 1, sigma_sq, reference=o.depth_error_reference)  # (3.24)
    if der is not None and vd is not None:
        figs.scalar(k, "depth_error_residual", der, vd >= 1, log=True, label="depth error", overlay=disc)
    hm = _read(store, k, cam, "histogram_match")
    if hm is not None:
        figs.scalar(k, "histogram_match", hm, None, limits=fig_k.robust_limits(hm, None, percentiles=(0, 100)),
                    label="histogram match")
    elif ran_visibility:
        absent.append(("histogram_match", k))
    vis = _read(store, k, cam, "visibility") if ran_visibility else None
    if vis is not None:
        figs.put(k, "visibility", fig_k.label_colours(vis, disc), legend=_LABEL_LEGEND + _DISC_LEGEND)
