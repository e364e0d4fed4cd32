"""``depfusion match``: choose stereo pairs and match them densely into the scene.

For each pair: rectify, SGBM in both directions with sub-pixel disparities,
left-right check, speckle filter, back to original pixels
(:func:`workers.matching.stereo.match_views`); in an image whose border is
a uniform near-black backdrop (the Middlebury set-up,
:func:`workers.matching.silhouette.dark_backdrop`) matches on near-black
pixels are dropped. The matches go to
``pairs/<a>-<b>.npz`` and ``scene.json`` is rewritten with the new pairs,
replacing earlier pairs between the same two cameras. They are the input
"disparity maps" of the fusion (thesis section 3.1).
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from depfusion.storage import images
from depfusion.storage.errors import InputError
from depfusion.storage.scene import Pair, load_scene, write_matches, write_scene
from depfusion.workers import geometry
from depfusion.workers.matching import pairs as pairs_kernels, silhouette, stereo

from .bars import progress

__all__ = [
    "PairsFileError",
    "MatchOptionError",
    "PairResult",
    "MatchReport",
    "parse_pairs",
    "read_pairs_file",
    "auto_pairs",
    "match_scene",
]

from depfusion.storage.pairs_file import PairsFileError, parse_pairs, read_pairs_file  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)

#: The dark mask's threshold in an image with a dark backdrop (``dark_threshold="auto"``).
DARK_THRESHOLD = 0.22


class MatchOptionError(InputError):
    """A bad option value of ``depfusion match``."""


@dataclass(frozen=True)
class PairResult:
    """What matching one pair produced."""

    cameras: tuple[str, str]
    matches: int
    disparity_range: tuple[int, int]  # searched, in pixels of the rectified pair
    range_source: str  # "bounds", "coarse" or "wide"
    median_epipolar: float  # px, symmetric distance to the calibration's epipolar lines
    seconds: float
    file: str

    def __str__(self) -> str:
        a, b = self.cameras
        return (f"{a}-{b}: {self.matches} matches, disparity {self.disparity_range[0]}..{self.disparity_range[1]} "
                f"({self.range_source}), median epipolar distance {self.median_epipolar:.3f} px, {self.seconds:.2f} s")


@dataclass(frozen=True)
class MatchReport:
    """Summary of ``match_scene``; ``str()`` gives a short human summary."""

    scene_root: Path
    results: tuple[PairResult, ...]
    seconds: float
    processes: int = 1
    notes: tuple[str, ...] = field(default=())

    def __str__(self) -> str:
        lines = [f"matched {len(self.results)} pair(s) in {self.scene_root} in {self.seconds:.1f} s"
                 f" ({self.processes} process{'es' if self.processes > 1 else ''})"]
        lines += [f"  {r}" for r in self.results]
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def auto_pairs(scene, max_pairs_per_camera: int = 2) -> list[tuple[str, str]]:
    """Neighbouring pairs by viewing direction (:func:`workers.matching.pairs.choose_pairs`).

    The scene centre is the middle of ``scene.bounds`` when present, else
    the point nearest to all optical axes.
    """
    C = np.array([c.C for c in scene.cameras], dtype=np.float64)
    d = np.array([np.asarray(c.R)[2] for c in scene.cameras], dtype=np.float64)
    centre = None if scene.bounds is None else np.asarray(scene.bounds).mean(axis=0)
    chosen = pairs_kernels.choose_pairs(C, d, max_pairs_per_camera=max_pairs_per_camera, centre=centre)
    ids = scene.camera_ids
    return [(ids[i], ids[j]) for i, j in sorted(chosen)]


def _dark_mask(image, dark_threshold):
    """The foreground of ``image`` outside its dark pixels, or None (no mask), and the threshold used."""
    if dark_threshold == "auto":
        dark_threshold = DARK_THRESHOLD if silhouette.dark_backdrop(image, threshold=DARK_THRESHOLD) else 0.0
    if dark_threshold <= 0:
        return None, 0.0
    return silhouette.foreground_mask(image, threshold=dark_threshold), float(dark_threshold)


def _match_job(root, cam1, cam2, bounds, dark_threshold):
    """Match one pair (runs in a worker process or inline)."""
    t0 = time.perf_counter()
    root = Path(root)
    img1 = images.read_image(root / cam1.image)
    img2 = images.read_image(root / cam2.image)
    fg1, t1 = _dark_mask(img1, dark_threshold)
    fg2, t2 = _dark_mask(img2, dark_threshold)
    res = stereo.match_views(img1, img2, cam1.K, cam1.R, cam1.C, cam2.K, cam2.R, cam2.C, bounds=bounds,
                             foreground1=fg1, foreground2=fg2)
    if len(res.x1):
        F = geometry.fundamental_matrix(cam1.K, cam1.R, cam1.C, cam2.K, cam2.R, cam2.C)
        med = float(np.median(geometry.epipolar_distance(F, res.x1, res.x2)))
    else:
        med = float("nan")
    return (res.x1.astype(np.float32), res.x2.astype(np.float32), res.disparity_range, res.range_source, med,
            time.perf_counter() - t0, {cam1.id: t1, cam2.id: t2})


def _check_dark_threshold(dark_threshold):
    if isinstance(dark_threshold, str) and dark_threshold == "auto":
        return dark_threshold
    if isinstance(dark_threshold, bool) or not isinstance(dark_threshold, (int, float, np.floating)) \
            or not 0.0 <= dark_threshold < 1.0:
        raise MatchOptionError(f"--dark-threshold = {dark_threshold!r}: must be 'auto' or a number in [0, 1)")
    return float(dark_threshold)


def _dark_note(used: dict) -> str:
    masked = sorted(c for c, t in used.items() if t > 0)
    if not masked:
        return "dark mask: off (no image's border is a uniform dark backdrop)" if len(used) else ""
    levels = sorted({t for t in used.values() if t > 0})
    return (f"dark mask below {', '.join(f'{t:g}' for t in levels)} in {len(masked)} of {len(used)} images"
            f" ({', '.join(masked)})")


def match_scene(scene_root, *, pairs="auto", max_pairs_per_camera=2, processes=1, dark_threshold="auto") -> MatchReport:
    """Choose pairs, match them densely, write ``pairs/<a>-<b>.npz`` and ``scene.json``.

    Parameters
    ----------
    scene_root : path
        Scene folder.
    pairs : "auto" or path
        ``auto`` (neighbours by viewing direction, see :func:`auto_pairs`) or
        a text file of ``camA camB`` lines.
    max_pairs_per_camera : int
        With ``auto``: most pairs a camera is in (>= 1).
    processes : int
        Pairs matched in parallel worker processes (1: inline).
    dark_threshold : "auto" or float
        Pixels darker than this (0..1, every channel) are never matched;
        0 disables the mask. ``"auto"`` (default) masks below
        :data:`DARK_THRESHOLD` = 0.22 only the images whose border is a
        uniform near-black backdrop (:func:`workers.matching.silhouette.dark_backdrop`),
        and matches every pixel of the others: a fixed threshold drops dark
        but textured surfaces of ordinary photos (shadows, dark paint,
        foliage), while on Middlebury's black backdrop the mask keeps the
        matcher off the background. 0.22 is a little above the Middlebury
        silhouette threshold 0.19: in templeRing views 28..31 the dim grey
        gantry cloth (0.19..0.27) would otherwise be matched. The report's
        notes say which images were masked.

    Returns
    -------
    MatchReport
    """
    t0 = time.perf_counter()
    if isinstance(max_pairs_per_camera, bool) or not isinstance(max_pairs_per_camera, (int, np.integer)) \
            or max_pairs_per_camera < 1:
        raise MatchOptionError(f"--max-pairs-per-camera = {max_pairs_per_camera!r}: must be an integer >= 1")
    if not isinstance(processes, (int, np.integer)) or processes < 1:
        raise MatchOptionError(f"processes = {processes!r}: must be an integer >= 1")
    dark_threshold = _check_dark_threshold(dark_threshold)
    scene = load_scene(scene_root)
    root = Path(scene.root)
    if str(pairs) == "auto":
        chosen = auto_pairs(scene, int(max_pairs_per_camera))
        if not chosen:
            raise MatchOptionError(
                f"{root / 'scene.json'}: cameras = {len(scene.cameras)} camera(s): no two cameras look at the "
                "scene from close enough directions with a usable baseline; give --pairs FILE")
    else:
        chosen = read_pairs_file(pairs, scene.camera_ids)
    bounds = None if scene.bounds is None else np.asarray(scene.bounds, dtype=np.float64)
    jobs = [(str(root), scene.camera(a), scene.camera(b), bounds, dark_threshold) for a, b in chosen]
    log.info("matching %d pair(s) with %d process(es)", len(jobs), processes)
    if processes > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=int(min(processes, len(jobs)))) as pool:
            outputs = list(progress(pool.map(_match_job, *zip(*jobs)), total=len(jobs), desc="match", unit="pair"))
    else:
        outputs = [_match_job(*job) for job in progress(jobs, desc="match", unit="pair")]
    used = {c: t for out in outputs for c, t in out[6].items()}
    notes = [n for n in (_dark_note(used),) if n]
    log.info("%s", notes[0] if notes else "no pairs")
    results = []
    new_pairs = []
    for (a, b), (x1, x2, drange, source, med, secs, _) in zip(chosen, outputs):
        rel = f"pairs/{a}-{b}.npz"
        write_matches(root, rel, x1, x2)
        new_pairs.append(Pair((a, b), matches=rel))
        results.append(PairResult((a, b), int(len(x1)), tuple(int(v) for v in drange), source, med, secs, rel))
        log.info("%s", results[-1])
        if len(x1) == 0:
            notes.append(f"{a}-{b}: no matches survived")
    replaced = {frozenset(p.cameras) for p in new_pairs}
    kept = [p for p in scene.pairs if frozenset(p.cameras) not in replaced]
    write_scene(scene.with_pairs(kept + new_pairs), root)
    return MatchReport(root, tuple(results), time.perf_counter() - t0, int(processes), tuple(notes))
