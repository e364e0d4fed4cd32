"""Figure kernels of ``depfusion report``: colour the fusion state like thesis
Figures 3.2-3.14 and draw figures into RGBA arrays (arrays in, arrays out).

Colouring (:func:`scalar_colours`, :func:`label_colours`, :func:`order_colours`)
is plain numpy plus a matplotlib colour map lookup; drawing
(:func:`render_map`, :func:`render_plot`) builds a matplotlib ``Figure`` on the
Agg canvas (no pyplot, no display, no files) and returns its pixels, so the
caller decides where they go (``storage.report.write_png``). Used by
:mod:`service.report.build`.

Fixed colours follow the thesis captions where they give them: Figure 3.14
(visibility) red v = 2, yellow v = 1, blue v = 0, discontinuities here black;
Figure 3.6 (model order) red order 2, yellow 1, light blue 0, dark blue not
visible.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "LABEL_COLOURS",
    "DISCONTINUITY_COLOUR",
    "ORDER_COLOURS",
    "HIDDEN_COLOUR",
    "robust_limits",
    "scalar_colours",
    "label_colours",
    "order_colours",
    "map_figure_size",
    "render_map",
    "render_plot",
]

#: Visibility label -> RGB (Figure 3.14): 0 hidden blue, 1 interpolated yellow, 2 data red.
LABEL_COLOURS = np.array([[49, 104, 189], [250, 214, 50], [214, 39, 40]], dtype=np.uint8)
#: Discontinuity pixels drawn over the labels (thesis: dark blue; black here, to stand out).
DISCONTINUITY_COLOUR = np.array([0, 0, 0], dtype=np.uint8)
#: Model order -> RGB (Figure 3.6): 0 light blue, 1 yellow, 2 red; index 3 = not visible (dark blue).
ORDER_COLOURS = np.array([[120, 190, 235], [250, 214, 50], [214, 39, 40], [20, 30, 110]], dtype=np.uint8)
#: Pixels without a value in a scalar map (hidden, no depth, non-positive on a log scale).
HIDDEN_COLOUR = np.array([255, 255, 255], dtype=np.uint8)

MAP_WIDTH_INCH = 6.4  # figure width of a per-camera map
_IMAGE_FRACTION = 0.76  # share of the width the image takes; the colour bar or legend the rest
_TITLE_INCH = 0.42
_MARGIN_INCH = 0.12


def _values_mask(values, mask, name="values"):
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) array, got shape {values.shape}")
    ok = np.isfinite(values)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != values.shape:
            raise ValueError(f"mask must have the shape of {name} {values.shape}, got {mask.shape}")
        ok &= mask
    return values, ok


def robust_limits(values, mask=None, *, log=False, percentiles=(1.0, 99.0)):
    """Colour limits ``(vmin, vmax)``: percentiles of the valid values.

    Parameters
    ----------
    values : (H, W) array_like of float
    mask : (H, W) array_like of bool, optional
        Pixels that have a value (default: the finite ones).
    log : bool
        Only positive values count; limits for a log scale.
    percentiles : (float, float)
        Lower and upper percentile in [0, 100].

    Returns
    -------
    (float, float) or None
        ``vmin < vmax``; None when no pixel is valid.
    """
    values, ok = _values_mask(values, mask)
    lo, hi = percentiles
    if not 0 <= lo < hi <= 100:
        raise ValueError(f"percentiles must be 0 <= low < high <= 100, got {percentiles}")
    if log:
        ok &= values > 0
    v = values[ok]
    if v.size == 0:
        return None
    vmin, vmax = (float(x) for x in np.percentile(v, [lo, hi]))
    if not vmax > vmin:  # constant map: open a small interval around the value
        pad = abs(vmin) * 0.01 if vmin != 0 else 1.0
        vmin, vmax = (vmin / 1.1, vmin * 1.1) if log else (vmin - pad, vmax + pad)
    return vmin, vmax


def scalar_colours(values, mask=None, *, cmap="viridis", limits=None, log=False):
    """Colour a scalar map with a matplotlib colour map, hidden pixels white.

    Parameters
    ----------
    values : (H, W) array_like of float
        E.g. depths (Figures 3.2, 3.4, 3.8), contrast (3.3), residual (3.8), errors.
    mask : (H, W) array_like of bool, optional
        Pixels that have a value; the others (and non-finite values, and
        non-positive ones with ``log``) get :data:`HIDDEN_COLOUR`.
    cmap : str
        A matplotlib colour map name.
    limits : (float, float), optional
        ``(vmin, vmax)``; default :func:`robust_limits`. Values outside are clipped.
    log : bool
        Logarithmic scale (``vmin > 0`` required).

    Returns
    -------
    rgb : (H, W, 3) ndarray of uint8
    limits : (float, float) or None
        The limits used (None when no pixel has a value).
    """
    from matplotlib import colormaps

    values, ok = _values_mask(values, mask)
    if log:
        ok &= values > 0
    if limits is None:
        limits = robust_limits(values, ok, log=log)
    rgb = np.empty(values.shape + (3,), dtype=np.uint8)
    rgb[...] = HIDDEN_COLOUR
    if limits is None:
        return rgb, None
    vmin, vmax = (float(x) for x in limits)
    if not vmax > vmin or (log and not vmin > 0):
        raise ValueError(f"limits must be vmin < vmax (and vmin > 0 with log), got {limits}")
    v = values[ok]
    if log:
        t = (np.log(np.clip(v, vmin, vmax)) - np.log(vmin)) / (np.log(vmax) - np.log(vmin))
    else:
        t = (np.clip(v, vmin, vmax) - vmin) / (vmax - vmin)
    lut = (colormaps[cmap](np.linspace(0.0, 1.0, 256))[:, :3] * 255 + 0.5).astype(np.uint8)
    rgb[ok] = lut[np.round(t * 255).astype(np.intp)]
    return rgb, (vmin, vmax)


def label_colours(visibility, discontinuity=None):
    """Visibility labels with discontinuities overlaid, like thesis Figure 3.14.

    Parameters
    ----------
    visibility : (H, W) array_like of int
        0 hidden, 1 interpolated, 2 data-supported (thesis 2.1.3).
    discontinuity : (H, W) array_like of bool, optional
        Pixels drawn in :data:`DISCONTINUITY_COLOUR`.

    Returns
    -------
    (H, W, 3) ndarray of uint8
    """
    v = np.asarray(visibility)
    if v.ndim != 2:
        raise ValueError(f"visibility must be an (H, W) array, got shape {v.shape}")
    if v.size and (v.min() < 0 or v.max() > 2):
        raise ValueError(f"visibility must hold labels 0, 1, 2, got values in [{v.min()}, {v.max()}]")
    rgb = LABEL_COLOURS[v.astype(np.intp)]
    if discontinuity is not None:
        d = np.asarray(discontinuity, dtype=bool)
        if d.shape != v.shape:
            raise ValueError(f"discontinuity must have the shape of visibility {v.shape}, got {d.shape}")
        rgb[d] = DISCONTINUITY_COLOUR
    return rgb


def order_colours(order):
    """Surface model order per pixel, like thesis Figure 3.6 (3.5.3).

    Parameters
    ----------
    order : (H, W) array_like of int
        0, 1, 2 at visible pixels, -1 where not visible
        (``workers.depth.surface_equations``).

    Returns
    -------
    (H, W, 3) ndarray of uint8
    """
    o = np.asarray(order)
    if o.ndim != 2:
        raise ValueError(f"order must be an (H, W) array, got shape {o.shape}")
    if o.size and (o.min() < -1 or o.max() > 2):
        raise ValueError(f"order must hold -1, 0, 1, 2, got values in [{o.min()}, {o.max()}]")
    return ORDER_COLOURS[np.where(o < 0, 3, o).astype(np.intp)]


def map_figure_size(shape, *, dpi=72):
    """Pixel size ``(height, width)`` of :func:`render_map`'s output for an image of ``shape`` (H, W)."""
    h, w = shape[:2]
    if h < 1 or w < 1:
        raise ValueError(f"shape must be positive, got {shape}")
    fw = MAP_WIDTH_INCH
    fh = fw * _IMAGE_FRACTION * h / w + _TITLE_INCH + 2 * _MARGIN_INCH
    return int(round(fh * dpi)), int(round(fw * dpi))


def _canvas_pixels(fig) -> np.ndarray:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.array(canvas.buffer_rgba(), dtype=np.uint8)  # (h, w, 4), a copy


def _colourbar_ticks(vmin, vmax, log):
    """Tick values inside [vmin, vmax] and their labels."""
    from matplotlib.ticker import LogLocator, MaxNLocator

    locator = LogLocator(base=10, numticks=6) if log else MaxNLocator(nbins=5)
    ticks = [float(t) for t in locator.tick_values(vmin, vmax) if vmin * (1 - 1e-9) <= t <= vmax * (1 + 1e-9)]
    if log and len(ticks) < 2:  # less than a decade: label the ends
        ticks = [vmin, vmax]
    return ticks, [f"{t:.3g}" for t in ticks]


def render_map(rgb, *, title, colorbar=None, legend=None, dpi=72):
    """Draw a coloured map with a title and a colour bar or a legend.

    The map is resampled to the figure with area averaging and composed
    with the colour bar and legend swatches in numpy; matplotlib (Agg) only
    draws the text, which keeps a figure at a few tens of milliseconds.

    Parameters
    ----------
    rgb : (H, W, 3) array_like of uint8
        From :func:`scalar_colours`, :func:`label_colours`, :func:`order_colours`
        or an input image.
    title : str
    colorbar : dict, optional
        ``{"cmap": str, "limits": (vmin, vmax), "log": bool, "label": str}``
        for a scalar map (``limits`` None: no bar).
    legend : sequence of (str, (r, g, b)), optional
        Fixed colours and their meaning (labels, orders).
    dpi : int
        Pixels per inch; the output is :func:`map_figure_size` pixels.

    Returns
    -------
    (h, w, 4) ndarray of uint8
        RGBA pixels of the figure, opaque.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 array, got {rgb.dtype} {rgb.shape}")
    if not dpi > 0:
        raise ValueError(f"dpi must be > 0, got {dpi}")
    base, (top, left, img_h, img_w) = _framed_map(rgb, dpi)
    H, W = base.shape[:2]
    margin = int(round(_MARGIN_INCH * dpi))
    texts = [(left, margin + int(round(_TITLE_INCH * dpi)) // 2, title, {"fontsize": 10, "va": "center", "ha": "left"})]
    x0 = left + img_w + int(0.18 * dpi)
    if colorbar is not None and colorbar.get("limits") is not None:
        texts += _draw_colourbar(base, colorbar, x0, top, img_h, W - margin, dpi)
    if legend:
        texts += _draw_legend(base, legend, x0, top, dpi)
    return _with_texts(base, texts, dpi)


def _framed_map(rgb, dpi):
    """White canvas of :func:`map_figure_size` with ``rgb`` resampled into its image box, framed in grey.

    Returns the (H, W, 3) canvas and the image box ``(top, left, height, width)``.
    """
    import cv2

    H, W = map_figure_size(rgb.shape, dpi=dpi)
    margin = int(round(_MARGIN_INCH * dpi))
    title_h = int(round(_TITLE_INCH * dpi))
    left = margin
    img_w = int(round(_IMAGE_FRACTION * MAP_WIDTH_INCH * dpi))
    img_h = max(1, H - title_h - 2 * margin)
    top = margin + title_h
    base = np.full((H, W, 3), 255, dtype=np.uint8)
    interp = cv2.INTER_AREA if img_w < rgb.shape[1] else cv2.INTER_NEAREST
    base[top:top + img_h, left:left + img_w] = cv2.resize(np.ascontiguousarray(rgb), (img_w, img_h), interpolation=interp)
    frame = (180, 180, 180)
    base[top - 1, left - 1:left + img_w + 1] = frame
    base[min(top + img_h, H - 1), left - 1:left + img_w + 1] = frame
    base[top - 1:top + img_h + 1, left - 1] = frame
    base[top - 1:top + img_h + 1, min(left + img_w, W - 1)] = frame
    return base, (top, left, img_h, img_w)


def _draw_colourbar(base, colorbar, x0, top, img_h, label_x, dpi):
    """Draw the colour bar of ``colorbar`` at column ``x0`` beside an image box of height ``img_h``
    starting at row ``top``; returns the texts (ticks, label at column ``label_x``) to draw on it."""
    from matplotlib import colormaps

    vmin, vmax = (float(v) for v in colorbar["limits"])
    log = bool(colorbar.get("log"))
    bar_w = max(4, int(0.16 * dpi))
    bar_top, bar_h = top + int(0.05 * img_h), max(8, int(0.9 * img_h))
    lut = (colormaps[colorbar.get("cmap", "viridis")](np.linspace(1.0, 0.0, bar_h))[:, :3] * 255 + 0.5).astype(np.uint8)
    base[bar_top:bar_top + bar_h, x0:x0 + bar_w] = lut[:, None, :]
    texts = []
    ticks, labels = _colourbar_ticks(vmin, vmax, log)
    for t, text in zip(ticks, labels):
        f = (np.log(t / vmin) / np.log(vmax / vmin)) if log else (t - vmin) / (vmax - vmin)
        y = bar_top + int(round((1.0 - f) * (bar_h - 1)))
        base[y, x0 + bar_w:x0 + bar_w + 4] = 0
        texts.append((x0 + bar_w + 6, y, text, {"fontsize": 7, "va": "center", "ha": "left"}))
    if colorbar.get("label"):
        texts.append((label_x, bar_top + bar_h // 2, colorbar["label"],
                      {"fontsize": 8, "va": "center", "ha": "right", "rotation": 90}))
    return texts


def _draw_legend(base, legend, x0, top, dpi):
    """Draw the legend swatches at column ``x0`` from row ``top``; returns their texts."""
    texts = []
    size = max(4, int(0.14 * dpi))
    y = top + size // 2
    for text, colour in legend:
        base[y - size // 2:y - size // 2 + size, x0:x0 + size] = 80
        base[y - size // 2 + 1:y - size // 2 + size - 1, x0 + 1:x0 + size - 1] = np.asarray(colour, np.uint8)
        texts.append((x0 + size + 5, y, text, {"fontsize": 7, "va": "center", "ha": "left"}))
        y += int(size * 1.7)
    return texts


def _with_texts(base, texts, dpi):
    """RGBA pixels of ``base`` with ``texts`` ((x, y) pixel, text, matplotlib keywords) drawn by matplotlib."""
    from matplotlib.figure import Figure

    H, W = base.shape[:2]
    fig = Figure(figsize=(W / dpi, H / dpi), dpi=dpi)
    fig.figimage(base, 0, 0, origin="upper")
    for x, y, text, kw in texts:
        fig.text(x / W, 1.0 - y / H, text, **kw)
    pixels = _canvas_pixels(fig)
    return pixels[:H, :W]


def render_plot(x, series, *, title, xlabel, ylabel, log=False, size=(6.4, 3.6), dpi=72, colours=None):
    """Draw line plots (convergence per iteration) into an RGBA array.

    Parameters
    ----------
    x : (K,) array_like
        Abscissae (iterations).
    series : sequence of (str, (K,) array_like)
        Label and values of each line; NaN values are gaps.
    title, xlabel, ylabel : str
    log : bool or "symlog"
        Logarithmic y axis (non-positive values are not drawn), or
        ``"symlog"``: logarithmic above 1, linear below (counts with zeros).
    size : (float, float)
        Figure size in inches.
    dpi : int
    colours : sequence of (r, g, b), optional
        One colour per series (default: matplotlib's cycle).

    Returns
    -------
    (round(size[1] * dpi), round(size[0] * dpi), 4) ndarray of uint8
    """
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {x.shape}")
    fig = Figure(figsize=size, dpi=dpi)
    ax = fig.add_axes((0.11, 0.15, 0.6, 0.72))
    drawn = False
    if colours is not None and len(colours) != len(series):
        raise ValueError(f"colours must have one colour per series ({len(series)}), got {len(colours)}")
    for i, (label, y) in enumerate(series):
        y = np.asarray(y, dtype=np.float64)
        if y.shape != x.shape:
            raise ValueError(f"series {label!r} has shape {y.shape}, x has {x.shape}")
        if log is True:
            y = np.where(y > 0, y, np.nan)
        if np.isfinite(y).any():
            drawn = True
        colour = None if colours is None else np.asarray(colours[i], float) / 255
        ax.plot(x, y, marker="o", markersize=3, linewidth=1.2, label=label, color=colour)
    if log == "symlog":
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylim(bottom=0)
    elif log and drawn:
        ax.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title, fontsize=10, loc="left")
    ax.set_xlabel(xlabel, fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, alpha=0.3)
    if series:
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False, borderaxespad=0)
    return _canvas_pixels(fig)
