"""Discontinuity estimation of one main camera, thesis section 3.4.

Depth interpolation for newly visible pixels (edge-preserving median,
eq. (3.9)), the local depth error on the visible 4-neighbourhood
(eqs. (3.10), (3.11)), thresholding (eq. (3.12)) and the binary morphology
of MATLAB's ``bwmorph``: 'clean', 'bridge', 'thin', 'diag'. The whole step of
one main camera, with the lines kept over the iterations and the far-side
colour test, is :func:`discontinuity_step`.

The morphology uses 3 x 3 lookup tables over a correlation with a
powers-of-two kernel, as ``bwmorph``/``applylut`` do; outside the image is 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from depfusion.workers import _discontinuity_kernels as _dk
from depfusion.workers import visibility as _vis

if TYPE_CHECKING:
    from depfusion.workers.options import FusionOptions

__all__ = [
    "FAR_SIDE_COLOUR_PX",
    "RELEASE_LINE_CAMERAS",
    "DiscontinuityStep",
    "discontinuity_step",
    "keep_discontinuity",
    "smooth_line_pixels",
    "interpolate_depths",
    "local_depth_error",
    "detect_discontinuities",
    "bwmorph_clean",
    "bwmorph_bridge",
    "bwmorph_thin",
    "bwmorph_diag",
]

#: Ours (after 3.4.3, 3.6.1): after the discontinuity detection, hide (v = 0) visible pixels with a deeper
#: visible pixel (> 3%) within this many pixels whose depth explains their colour in the other cameras
#: better (depfusion.workers.visibility.far_side_colour_test: the matcher fattens the foreground into the
#: background; :func:`discontinuity_step`, 0: off).
FAR_SIDE_COLOUR_PX = 3
#: Ours (3.4.3, 5.2): a released line pixel's depth explains its colour in at least this many other
#: cameras (:func:`discontinuity_step`, ``release_line_*`` of FusionOptions).
RELEASE_LINE_CAMERAS = 2

# ---------------------------------------------------------------------------------------
# 3 x 3 neighbourhood codes. Bit k of the code is the neighbour ``_OFFSETS[k]`` (dy, dx);
# bit 8 is the centre. Order: E, NE, N, NW, W, SW, S, SE (counter-clockwise from east,
# i.e. x1 .. x8 of Lam, Lee & Suen 1992).
_OFFSETS = [(0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1)]
_KERNEL = np.zeros((3, 3), dtype=np.int32)
for _k, (_dy, _dx) in enumerate(_OFFSETS):
    _KERNEL[1 + _dy, 1 + _dx] = 1 << _k
_KERNEL[1, 1] = 1 << 8


def _codes(bw):
    """(H, W) int32 neighbourhood code of every pixel, zero padding (``applylut``)."""
    return ndimage.correlate(bw.astype(np.int32), _KERNEL, mode="constant", cval=0)


def _bits(code):
    return [(code >> k) & 1 for k in range(9)]


def _ring_components(b):
    """Number of 8-connected components of the set neighbours (centre excluded)."""
    cells = [k for k in range(8) if b[k]]
    parent = {k: k for k in cells}

    def find(k):
        while parent[k] != k:
            k = parent[k]
        return k

    for i in cells:
        for j in cells:
            (yi, xi), (yj, xj) = _OFFSETS[i], _OFFSETS[j]
            if i < j and max(abs(yi - yj), abs(xi - xj)) == 1:
                parent[find(i)] = find(j)
    return len({find(k) for k in cells})


def _build_luts():
    clean = np.zeros(512, dtype=bool)
    bridge = np.zeros(512, dtype=bool)
    diag = np.zeros(512, dtype=bool)
    corner_pairs = {(1 << 1) | (1 << 3), (1 << 3) | (1 << 5), (1 << 5) | (1 << 7), (1 << 7) | (1 << 1)}
    # (edge a, edge b, corner between them)
    elbows = [(2, 0, 1), (2, 4, 3), (6, 4, 5), (6, 0, 7)]
    for code in range(512):
        b = _bits(code)
        ring = code & 0xFF
        if b[8]:
            # 'clean': a 1 stays unless all 8 neighbours are 0.
            clean[code] = ring != 0
            bridge[code] = True
            diag[code] = True
            continue
        # 'bridge': a 0 becomes 1 if its 1-neighbours form at least two 8-connected
        # groups, except two lone corners on the same side (which MATLAB leaves:
        # 119 of the 256 patterns fire, as its documentation states).
        bridge[code] = _ring_components(b) >= 2 and ring not in corner_pairs
        # 'diag': a 0 becomes 1 if two of its 4-neighbours at a right angle are 1 and
        # the corner between them is 0 -- the centre and that corner are background
        # pixels connected only diagonally; filling removes the 8-connection.
        diag[code] = any(b[e1] and b[e2] and not b[c] for e1, e2, c in elbows)
    return clean, bridge, diag


def _build_thin_luts():
    """Deletion LUTs of the two sub-iterations of Lam, Lee & Suen (1992), Algorithm A1
    (Guo & Hall 1989), p. 879 -- the algorithm of MATLAB's ``bwmorph(bw, 'thin')``."""
    first = np.zeros(512, dtype=bool)
    second = np.zeros(512, dtype=bool)
    for code in range(512):
        x = _bits(code)  # x[0] .. x[7] = x1 .. x8
        if not x[8]:
            continue
        # G1: crossing number X_H(p) = 1.
        xh = sum(1 for i in (0, 2, 4, 6) if not x[i] and (x[i + 1] or x[(i + 2) % 8]))
        # G2: 2 <= min(n1, n2) <= 3.
        n1 = sum(1 for k in (1, 3, 5, 7) if x[k - 1] or x[k])
        n2 = sum(1 for k in (1, 3, 5, 7) if x[k] or x[(k + 1) % 8])
        g12 = xh == 1 and 2 <= min(n1, n2) <= 3
        # G3: (x2 | x3 | ~x8) & x1 == 0;  G3': (x6 | x7 | ~x4) & x5 == 0.
        g3 = not ((x[1] or x[2] or not x[7]) and x[0])
        g3p = not ((x[5] or x[6] or not x[3]) and x[4])
        first[code] = g12 and g3
        second[code] = g12 and g3p
    return first, second


_CLEAN_LUT, _BRIDGE_LUT, _DIAG_LUT = _build_luts()
_THIN_LUT1, _THIN_LUT2 = _build_thin_luts()


def _as_bw(bw, name="bw"):
    bw = np.asarray(bw)
    if bw.ndim != 2:
        raise ValueError(f"{name} must be a (H, W) array, got shape {bw.shape}")
    return bw.astype(bool)


def bwmorph_clean(bw):
    """MATLAB ``bwmorph(bw, 'clean')``: remove isolated 1s (no 8-neighbour set).

    Parameters
    ----------
    bw : (H, W) array_like of bool

    Returns
    -------
    (H, W) ndarray of bool
    """
    bw = _as_bw(bw)
    return _dk.lut_apply(bw, _CLEAN_LUT)


def bwmorph_bridge(bw):
    """MATLAB ``bwmorph(bw, 'bridge')``: set 0s that have two unconnected 1-neighbours.

    Parameters
    ----------
    bw : (H, W) array_like of bool

    Returns
    -------
    (H, W) ndarray of bool
    """
    bw = _as_bw(bw)
    return _dk.lut_apply(bw, _BRIDGE_LUT)


def bwmorph_diag(bw):
    """MATLAB ``bwmorph(bw, 'diag')``: diagonal fill eliminating 8-connectivity of the
    background.

    Parameters
    ----------
    bw : (H, W) array_like of bool

    Returns
    -------
    (H, W) ndarray of bool
    """
    bw = _as_bw(bw)
    return _dk.lut_apply(bw, _DIAG_LUT)


def bwmorph_thin(bw, *, max_iterations=None):
    """MATLAB ``bwmorph(bw, 'thin', Inf)``: thin objects to lines.

    Two sub-iterations per pass (Lam, Lee & Suen 1992, Algorithm A1), each a
    parallel deletion by lookup table; repeated until nothing changes (or
    ``max_iterations`` passes).

    Parameters
    ----------
    bw : (H, W) array_like of bool
    max_iterations : int, optional
        Number of passes; default until convergence (``n = Inf``).

    Returns
    -------
    (H, W) ndarray of bool
    """
    skel = np.array(_as_bw(bw), dtype=bool, copy=True, order="C")
    if max_iterations is not None and max_iterations < 0:
        raise ValueError(f"max_iterations must be >= 0, got {max_iterations}")
    # compiled (depfusion.workers._discontinuity_kernels): each sub-iteration reads the codes before deleting, as
    # ``skel[lut[_codes(skel)]] = False`` did; a pass that deletes nothing ends the loop
    return _dk.thin_passes(skel, _THIN_LUT1, _THIN_LUT2, -1 if max_iterations is None else int(max_iterations))


# ---------------------------------------------------------------------------------------
def _check_depth_mask(depth, mask, depth_name, mask_name):
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"{depth_name} must be a (H, W) array, got shape {depth.shape}")
    mask = np.asarray(mask)
    if mask.shape != depth.shape:
        raise ValueError(f"{mask_name} must have shape {depth.shape}, got {mask.shape}")
    return depth, mask.astype(bool)


def interpolate_depths(
    depth,
    known,
    wanted,
    *,
    min_interpolation_neighbours=3,
    max_interpolation_radius_px=5,
):
    """Edge-preserving median interpolation of unknown depths, eq. (3.9).

    ``lambda_p = median(lambda_q | q in N*(p, N_min, r_max), v_q >= 1)``: for each
    wanted pixel the median of the known depths in the smallest square window
    of radius ``r = 1 .. r_max`` (Chebyshev distance, ``(2r + 1)^2`` pixels,
    including ``p`` itself if known) that holds at least ``N_min`` of them.
    An even count takes the mean of the two middle values (as MATLAB's
    ``median``, in float32). A compiled loop over the wanted pixels
    (:func:`workers._discontinuity_kernels.median_interpolate`, GIL released).

    Parameters
    ----------
    depth : (H, W) array_like of float
        Depths; read only where ``known``.
    known : (H, W) array_like of bool
        Known visible depths of the previous iteration (``v >= 1`` with a depth).
    wanted : (H, W) array_like of bool
        Pixels to interpolate (typically ``v = 1`` without a depth).
    min_interpolation_neighbours : int
        ``N_min >= 1``.
    max_interpolation_radius_px : int
        ``r_max >= 1``.

    Returns
    -------
    depth_out : (H, W) ndarray of float32
        ``depth`` with the interpolated values at the resolved wanted pixels
        (failed wanted pixels keep their input value).
    failed : (H, W) ndarray of bool
        Wanted pixels with fewer than ``N_min`` known depths within ``r_max``;
        the caller sets ``v = 0`` there (3.4.1).
    """
    depth, known = _check_depth_mask(depth, known, "depth", "known")
    wanted = np.asarray(wanted)
    if wanted.shape != depth.shape:
        raise ValueError(f"wanted must have shape {depth.shape}, got {wanted.shape}")
    wanted = wanted.astype(bool)
    n_min = int(min_interpolation_neighbours)
    r_max = int(max_interpolation_radius_px)
    if n_min < 1:
        raise ValueError(f"min_interpolation_neighbours must be >= 1, got {min_interpolation_neighbours}")
    if r_max < 1:
        raise ValueError(f"max_interpolation_radius_px must be >= 1, got {max_interpolation_radius_px}")
    h, w = depth.shape
    values = np.where(known, depth, np.nan).astype(np.float32)
    if np.any(~np.isfinite(values[known])):
        raise ValueError("depth must be finite where known")
    out = depth.astype(np.float32, copy=True)
    failed = np.zeros((h, w), dtype=bool)
    rows, cols = np.nonzero(wanted)
    # compiled (depfusion.workers._discontinuity_kernels), per wanted pixel: the smallest radius with >= N_min known
    # depths, their median in float32 (as the sorted window blocks of radius 1 .. r_max did)
    _dk.median_interpolate(values, known, rows, cols, n_min, r_max, out, failed)  # eq. (3.9)
    return out, failed


def local_depth_error(depth, visible, *, sigma_lambda=1.0):
    """Local depth error on the visible 4-neighbourhood, eqs. (3.10) and (3.11).

    ``delta_p = 1 / (2 sigma_lambda^2) sum_{q in N4(p), v_p, v_q >= 1} (lambda_p - lambda_q)^2``
    (eq. (3.10)) and the normalised ``delta'_p = delta_p / lambda_p`` (eq. (3.11),
    as printed: divided by the depth, not its square).

    Parameters
    ----------
    depth : (H, W) array_like of float
    visible : (H, W) array_like of bool
        ``v >= 1``.
    sigma_lambda : float
        ``sigma_lambda > 0`` (3.4.3: fixed to 1).

    Returns
    -------
    error : (H, W) ndarray of float32
        ``delta``; 0 at invisible pixels.
    normalised_error : (H, W) ndarray of float32
        ``delta'``; 0 at invisible pixels and where ``lambda <= 0``.
    """
    depth, visible = _check_depth_mask(depth, visible, "depth", "visible")
    if not sigma_lambda > 0:
        raise ValueError(f"sigma_lambda must be > 0, got {sigma_lambda}")
    lam = np.where(visible, depth, 0.0).astype(np.float64)
    if not np.all(np.isfinite(lam)):
        raise ValueError("depth must be finite where visible")
    # compiled (depfusion.workers._discontinuity_kernels): per pixel the sums of the vertical and horizontal pairs in the
    # order of the vectorised version, divided by 2 sigma^2 (eq. (3.10)) and by the depth (eq. (3.11))
    err, norm = _dk.local_depth_error_kernel(lam, visible, 2.0 * sigma_lambda**2)
    return err.astype(np.float32), norm.astype(np.float32)


def detect_discontinuities(normalised_error, visible, *, threshold=None, discontinuity_factor=20.0):
    """Discontinuity map by thresholding and ``bwmorph``, eq. (3.12) and 3.4.3.

    ``d_p = 1`` if ``delta'_p >= delta_0`` (eq. (3.12)) at visible pixels, with
    ``delta_0 = K_D * median(delta' over visible pixels)`` when ``threshold`` is
    None (the first iteration; the caller keeps the returned threshold for
    later ones). A zero error is never a discontinuity (so a median of 0, e.g.
    on exact fronto-parallel planes, does not flag every visible pixel).
    Then 'clean', 'bridge', 'thin' (to convergence) and 'diag', in this order.

    Parameters
    ----------
    normalised_error : (H, W) array_like of float
        ``delta'`` of eq. (3.11).
    visible : (H, W) array_like of bool
        ``v >= 1``.
    threshold : float, optional
        ``delta_0``; computed when None.
    discontinuity_factor : float
        ``K_D > 0``.

    Returns
    -------
    discontinuity : (H, W) ndarray of bool
        ``D*``; the caller sets ``v = 0`` where it is True.
    threshold : float
        ``delta_0`` used.
    """
    err, visible = _check_depth_mask(normalised_error, visible, "normalised_error", "visible")
    err = err.astype(np.float64)
    if not np.all(np.isfinite(err[visible])):
        raise ValueError("normalised_error must be finite where visible")
    if threshold is None:
        if not discontinuity_factor > 0:
            raise ValueError(f"discontinuity_factor must be > 0, got {discontinuity_factor}")
        threshold = float(discontinuity_factor * np.median(err[visible])) if visible.any() else 0.0
    else:
        threshold = float(threshold)
        if not np.isfinite(threshold) or threshold < 0:
            raise ValueError(f"threshold must be finite and >= 0, got {threshold}")
    raw = visible & (err >= threshold) & (err > 0)  # eq. (3.12)
    d = bwmorph_clean(raw)
    d = bwmorph_bridge(d)
    d = bwmorph_thin(d)
    d = bwmorph_diag(d)
    return d, threshold


def keep_discontinuity(discontinuity, previous_discontinuity):
    """Discontinuity lines that persist over the iterations (ours, 3.4.3, 5.2).

    The visibility step keeps ``v = 0`` on ``d = 1`` (3.4.3), and the next
    detection sees only visible pixels (eq. (3.10) sums over visible
    neighbours), so a line hidden in iteration k cannot be found again in
    k + 1: it vanishes (cf. 5.2, "vanishing discontinuity"), the max-flow
    (3.6.4, blind to depth in its first pass) makes its pixels visible again,
    and iteration k + 2 finds it anew. The labels then oscillate with period
    two and the convergence test of 5.2 never fires. Keeping the previous
    line (``d_k = D*_k or d_{k-1}``) stops that; in the iterations where the
    line was found, the depth maps are the same as before.
    The kept pixels where the depth no longer jumps are found by
    :func:`smooth_line_pixels` (the caller re-admits those the images confirm).

    Parameters
    ----------
    discontinuity : (H, W) bool array
        ``D*`` of this iteration (:func:`detect_discontinuities`).
    previous_discontinuity : (H, W) bool array
        ``d = 1`` pixels of the previous iteration.

    Returns
    -------
    discontinuity : (H, W) ndarray of bool
        The union.
    kept : (H, W) ndarray of bool
        Previous line pixels that this iteration's detection did not find.
    """
    d = np.asarray(discontinuity)
    previous = np.asarray(previous_discontinuity)
    if d.ndim != 2:
        raise ValueError(f"discontinuity must be a (H, W) array, got shape {d.shape}")
    if previous.shape != d.shape:
        raise ValueError(f"previous_discontinuity must have shape {d.shape}, got {previous.shape}")
    d = d.astype(bool)
    kept = previous.astype(bool) & ~d
    return d | kept, kept



_RING = np.ones((3, 3), dtype=bool)
_RING[1, 1] = False


def smooth_line_pixels(discontinuity, candidates, depth, visible, *, depth_jump=0.03, radius_px=1, min_neighbours=3):
    """Line pixels across which the depth no longer jumps (ours, 3.4.3, 5.2).

    A line kept from an earlier iteration (:func:`keep_discontinuity`) stays
    even where the depths around it have since become continuous: the lines
    of successive iterations lie side by side at one edge (the union grows
    thicker) or remain where a neighbour's error has been repaired, and each
    such pixel hides true surface for good. A ``candidates`` pixel qualifies
    here when every pixel of its window (Chebyshev radius ``radius_px``) is a
    line pixel or visible with a depth (so no hidden side can hold the jump),
    at least ``min_neighbours`` of its 8 neighbours are visible, and the
    visible depths of the window span at most ``depth_jump`` relative
    (``max <= min * (1 + depth_jump)``). Its depth estimate is the median of
    the visible 8 neighbours (eq. (3.9) with ``r_max = 1``). The caller
    checks the estimate against the images before it re-admits the pixel
    (:func:`workers.visibility.colour_consistent`).

    Parameters
    ----------
    discontinuity : (H, W) array_like of bool
        All line pixels of this iteration (found and kept).
    candidates : (H, W) array_like of bool
        Pixels that may be released (the kept ones).
    depth : (H, W) array_like of float
        Depths, read where ``visible``.
    visible : (H, W) array_like of bool
        Visible pixels (``v >= 1``).
    depth_jump : float
        Relative depth range still counted as continuous, > 0.
    radius_px : int
        Window radius, >= 1 (1: the 8 neighbours; measured on the 320 x 240
        castle, 2 releases a tenth as many pixels).
    min_neighbours : int
        Visible neighbours required, 1 to 8.

    Returns
    -------
    smooth : (H, W) ndarray of bool
        Candidates across which the depth no longer jumps.
    estimate : (H, W) ndarray of float32
        ``depth`` with the median of the visible neighbours at ``smooth`` pixels.
    """
    depth, visible = _check_depth_mask(depth, visible, "depth", "visible")
    line = np.asarray(discontinuity)
    cand = np.asarray(candidates)
    if line.shape != depth.shape:
        raise ValueError(f"discontinuity must have shape {depth.shape}, got {line.shape}")
    if cand.shape != depth.shape:
        raise ValueError(f"candidates must have shape {depth.shape}, got {cand.shape}")
    if not depth_jump > 0:
        raise ValueError(f"depth_jump must be > 0, got {depth_jump}")
    if isinstance(radius_px, bool) or int(radius_px) != radius_px or radius_px < 1:
        raise ValueError(f"radius_px must be an integer >= 1, got {radius_px!r}")
    if isinstance(min_neighbours, bool) or int(min_neighbours) != min_neighbours or not 1 <= min_neighbours <= 8:
        raise ValueError(f"min_neighbours must be an integer in 1..8, got {min_neighbours!r}")
    line = line.astype(bool)
    cand = cand.astype(bool) & line
    lam = depth.astype(np.float64)
    known = visible & ~line & np.isfinite(lam) & (lam > 0)
    if not cand.any() or not known.any():
        return np.zeros(depth.shape, bool), depth.astype(np.float32, copy=True)
    ring = np.ones((2 * int(radius_px) + 1,) * 2, dtype=bool)
    ring[int(radius_px), int(radius_px)] = False
    open_ = ndimage.maximum_filter(~(known | line), footprint=ring, mode="constant", cval=False)
    count = ndimage.correlate(known.astype(np.int32), _RING.astype(np.int32), mode="constant", cval=0)
    hi = ndimage.maximum_filter(np.where(known, lam, 0.0), footprint=ring, mode="constant", cval=0.0)
    lo = ndimage.minimum_filter(np.where(known, lam, np.inf), footprint=ring, mode="constant", cval=np.inf)
    with np.errstate(invalid="ignore"):
        smooth = cand & ~open_ & (count >= int(min_neighbours)) & np.isfinite(lo) & (hi <= lo * (1.0 + depth_jump))
    estimate, failed = interpolate_depths(np.where(known, lam, 0.0), known, smooth,
                                          min_interpolation_neighbours=int(min_neighbours), max_interpolation_radius_px=1)
    smooth &= ~failed
    out = depth.astype(np.float32, copy=True)
    out[smooth] = estimate[smooth]
    return smooth, out


@dataclass
class DiscontinuityStep:
    """Output of :func:`discontinuity_step` for one main camera.

    Attributes
    ----------
    depth : (H, W) float32
        Interpolated depths (``depth_interpolated``), 0 where ``v = 0``.
    visibility : (H, W) uint8
        Labels after the step (``visibility_discontinuity``).
    discontinuity : (H, W) bool
        ``d = 1`` pixels (found and kept).
    normalised_error : (H, W) float32
        ``delta'`` of eq. (3.11) (Fig. 3.5).
    threshold : float
        ``delta_0`` used (eq. (3.12)).
    interpolated, failed : (H, W) bool
        Newly visible pixels interpolated by eq. (3.9), and those it could not (now ``v = 0``).
    kept, released : (H, W) bool
        Line pixels kept from the previous iteration, and kept pixels re-admitted (``v = 1``).
    far_side : (H, W) bool
        Pixels the far-side colour test hid.
    """

    depth: np.ndarray
    visibility: np.ndarray
    discontinuity: np.ndarray
    normalised_error: np.ndarray
    threshold: float
    interpolated: np.ndarray
    failed: np.ndarray
    kept: np.ndarray
    released: np.ndarray
    far_side: np.ndarray


def discontinuity_step(depth, visibility, previous_discontinuity=None, image=None, others=(), *, camera=None,
                       threshold=None, options: FusionOptions,
                       far_side_colour_px: int = FAR_SIDE_COLOUR_PX) -> DiscontinuityStep:
    """Discontinuity estimation of one main camera, thesis 3.4, with our additions.

    In order: median interpolation of the newly visible pixels, eq. (3.9)
    (``v = 0`` where it fails, 3.4.1); local depth error, eqs. (3.10)-(3.11);
    thresholding and ``bwmorph``, eq. (3.12); with ``previous_discontinuity``
    the previous lines kept (:func:`keep_discontinuity`, 5.2) and those
    across which the depth no longer jumps re-admitted where the images
    confirm their depth (:func:`smooth_line_pixels`,
    :func:`workers.visibility.colour_consistent`); ``v = 0`` on ``d = 1``
    (3.4.3); the far-side colour test (after 3.6.1,
    :func:`workers.visibility.far_side_colour_test`); finally depth 0 where
    ``v = 0``.

    Parameters
    ----------
    depth : (H, W) array_like of float
        The last solve's depths.
    visibility : (H, W) uint8 array
        The last visibility labels 0, 1, 2 (3.6).
    previous_discontinuity : (H, W) bool array, optional
        The last iteration's lines, to keep (``keep_discontinuity_from``); None: not kept.
    image : (H, W, 3) uint8 array, optional
        This camera's image; required by the colour tests (far side, released lines).
    others : sequence of (K, R, C, image)
        The cameras this one shares a pair with, for the colour tests.
    camera : Camera-like
        This camera (``K``, ``R``, ``C``, ``width``, ``height``); required by the colour tests.
    threshold : float, optional
        ``delta_0`` of the first iteration; None in the first (computed, eq. (3.12)).
    options : FusionOptions
        ``min_interpolation_neighbours``, ``max_interpolation_radius_px``,
        ``sigma_lambda``, ``discontinuity_factor``, ``release_line_*``,
        ``far_side_colour_*``.
    far_side_colour_px : int, optional
        Window of the far-side colour test, pixels (``FAR_SIDE_COLOUR_PX``; 0: off).

    Returns
    -------
    DiscontinuityStep
    """
    o = options
    depth = np.asarray(depth).astype(np.float32)
    visibility = np.array(visibility, dtype=np.uint8, copy=True)
    visible = visibility >= 1
    known = visible & (depth > 0)
    wanted = visible & ~(depth > 0)
    depth, failed = interpolate_depths(
        depth, known, wanted, min_interpolation_neighbours=o.min_interpolation_neighbours,
        max_interpolation_radius_px=o.max_interpolation_radius_px)  # eq. (3.9)
    visibility[failed] = 0  # 3.4.1: interpolation failed -> hidden
    visible = visibility >= 1
    _, normalised = local_depth_error(depth, visible, sigma_lambda=o.sigma_lambda)  # eqs. (3.10)-(3.11)
    discontinuity, used = detect_discontinuities(
        normalised, visible, threshold=threshold, discontinuity_factor=o.discontinuity_factor)  # eq. (3.12)
    view = None if camera is None else (camera.K, camera.R, camera.C)
    kept = np.zeros(discontinuity.shape, bool)
    released = np.zeros(discontinuity.shape, bool)
    if previous_discontinuity is not None:  # the lines do not vanish (ours, 3.4.3, 5.2)
        discontinuity, kept = keep_discontinuity(discontinuity, previous_discontinuity)
        if o.release_line_depth_jump > 0 and kept.any():  # ... unless the depth no longer jumps there (ours)
            smooth, estimate = smooth_line_pixels(discontinuity, kept, depth, visible,
                                                  depth_jump=o.release_line_depth_jump)
            released = _vis.colour_consistent(estimate, smooth, image, view, others,
                                              colour_floor=o.release_line_colour_floor,
                                              min_cameras=RELEASE_LINE_CAMERAS)
            discontinuity &= ~released
            kept &= ~released
            visibility[released] = 1  # re-admitted with the neighbours' median depth (3.9)
            depth[released] = estimate[released]
    visibility[discontinuity] = 0  # 3.4.3: v = 0 where d = 1
    far_side = np.zeros(visibility.shape, bool)
    if far_side_colour_px > 0:  # the matcher's fattening (ours, after 3.6.1)
        far_side = _vis.far_side_colour_test(
            depth, visibility >= 1, image, view, others, window_px=far_side_colour_px,
            colour_ratio=o.far_side_colour_ratio, colour_floor=o.far_side_colour_floor)
        visibility[far_side] = 0
    depth[visibility == 0] = 0
    return DiscontinuityStep(depth, visibility, discontinuity, np.asarray(normalised, np.float32), used,
                             wanted & ~failed, failed, kept, released, far_side)
