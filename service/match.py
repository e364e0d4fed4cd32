"""``depfusion match``: choose stereo pairs and match them densely into the scene.

For each pair: rectify, SGBM in both directions with sub-pixel disparities,
left-right check, speckle filter, back to original pixels
(:func:`workers.stereo.match_views`); matches on near-black pixels (the
Middlebury background) are dropped. The matches go to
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

from storage import images
from storage.errors import InputError
from storage.scene import Pair, load_scene, write_matches, write_scene
from workers import geometry, pairs as pairs_kernels, silhouette, stereo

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

from storage.pairs_file import PairsFileError, parse_pairs, read_pairs_file  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)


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
    """Neighbouring pairs by viewing direction (:func:`workers.pairs.choose_pairs`).

    The scene centre is the middle of ``scene.bounds`` when present, else
    the point nearest to all optical axes.
    """
    C = np.array([c.C for c in scene.cameras], dtype=np.float64)
    d = np.array([np.asarray(c.R)[2] for c in scene.cameras], dtype=np.float64)
    centre = None if scene.bounds is None else np.asarray(scene.bounds).mean(axis=0)
    chosen = pairs_kernels.choose_pairs(C, d, max_pairs_per_camera=max_pairs_per_camera, centre=centre)
    ids = scene.camera_ids
    return [(ids[i], ids[j]) for i, j in sorted(chosen)]


def _match_job(root, cam1, cam2, bounds, dark_threshold):
    """Match one pair (runs in a worker process or inline)."""
    t0 = time.perf_counter()
    root = Path(root)
    img1 = images.read_image(root / cam1.image)
    img2 = images.read_image(root / cam2.image)
    fg1 = fg2 = None
    if dark_threshold > 0:
        fg1 = silhouette.foreground_mask(img1, threshold=dark_threshold)
        fg2 = silhouette.foreground_mask(img2, threshold=dark_threshold)
    res = stereo.match_views(img1, img2, cam1.K, cam1.R, cam1.C, cam2.K, cam2.R, cam2.C, bounds=bounds,
                             foreground1=fg1, foreground2=fg2)
    if len(res.x1):
        F = geometry.fundamental_matrix(cam1.K, cam1.R, cam1.C, cam2.K, cam2.R, cam2.C)
        med = float(np.median(geometry.epipolar_distance(F, res.x1, res.x2)))
    else:
        med = float("nan")
    return (res.x1.astype(np.float32), res.x2.astype(np.float32), res.disparity_range, res.range_source, med,
            time.perf_counter() - t0)


def match_scene(scene_root, *, pairs="auto", max_pairs_per_camera=2, processes=1, dark_threshold=0.22) -> MatchReport:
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
    dark_threshold : float
        Pixels darker than this (0..1, every channel) are never matched;
        0 disables the mask. The default 0.22 is a little above the
        Middlebury silhouette threshold 0.19: in templeRing views 28..31 the
        dim grey gantry cloth (0.19..0.27) would otherwise be matched.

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
    if not 0.0 <= dark_threshold < 1.0:
        raise MatchOptionError(f"dark_threshold = {dark_threshold!r}: must be in [0, 1)")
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
    jobs = [(str(root), scene.camera(a), scene.camera(b), bounds, float(dark_threshold)) for a, b in chosen]
    log.info("matching %d pair(s) with %d process(es)", len(jobs), processes)
    notes = []
    if processes > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=int(min(processes, len(jobs)))) as pool:
            outputs = list(pool.map(_match_job, *zip(*jobs)))
    else:
        outputs = [_match_job(*job) for job in jobs]
    results = []
    new_pairs = []
    for (a, b), (x1, x2, drange, source, med, secs) in zip(chosen, outputs):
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
