"""The one-screen summary printed by ``depfusion validate``.

The numbers per pair come from :func:`pair_statistics`, which the matcher's
report and the tests use too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from depfusion.storage.scene import Camera, Pair, Scene, read_matches, read_pair_disparity
from depfusion.workers import geometry

__all__ = ["PairStatistics", "pair_statistics", "summarize", "summarize_store", "format_summary"]


@dataclass(frozen=True)
class PairStatistics:
    name: str
    matches: int
    median_epipolar_px: float  # symmetric epipolar distance, pixels
    within_1p5_px: float  # share of matches within 1.5 px of their epipolar lines
    median_angle_deg: float  # triangulation angle at the triangulated point, degrees


def pair_statistics(name: str, cam_i: Camera, cam_j: Camera, xi: np.ndarray, xj: np.ndarray) -> PairStatistics:
    """Epipolar agreement and triangulation angle of one pair's matches."""
    if len(xi) == 0:
        return PairStatistics(name, 0, float("nan"), float("nan"), float("nan"))
    F = geometry.fundamental_matrix(cam_i.K, cam_i.R, cam_i.C, cam_j.K, cam_j.R, cam_j.C)
    dist = geometry.epipolar_distance(F, xi, xj)
    Pi = geometry.projection_matrix(cam_i.K, cam_i.R, cam_i.C)
    Pj = geometry.projection_matrix(cam_j.K, cam_j.R, cam_j.C)
    X = geometry.triangulate(Pi, Pj, xi, xj)
    angle = geometry.triangulation_angle(cam_i.C, cam_j.C, X)
    return PairStatistics(
        name,
        int(len(xi)),
        float(np.median(dist)),
        float(np.mean(dist <= 1.5)),
        float(np.nanmedian(angle)),
    )


def _scene_pair_matches(scene: Scene) -> Iterable[tuple[Pair, np.ndarray, np.ndarray]]:
    for pair in scene.pairs:
        if pair.matches is not None:
            xi, xj = read_matches(scene.root, pair)
        else:
            from depfusion.workers.matching.stereo import disparity_to_matches

            xi, xj = disparity_to_matches(read_pair_disparity(scene.root, pair), pair.H1, pair.H2)
        yield pair, xi, xj


def format_summary(
    title: str,
    cameras: Sequence[Camera],
    pair_stats: Sequence[PairStatistics],
    main_cameras: Sequence[str] | None,
) -> str:
    sizes = sorted({f"{c.width}x{c.height}" for c in cameras})
    lines = [
        title,
        f"cameras      {len(cameras)} ({', '.join(sizes)}): {_id_range([c.id for c in cameras])}",
        f"main cameras {', '.join(main_cameras) if main_cameras else 'automatic (thesis 3.2, chosen at fusion)'}",
        f"pairs        {len(pair_stats)}, {sum(s.matches for s in pair_stats):,} matches",
    ]
    if pair_stats:
        lines.append(f"  {'pair':<28} {'matches':>9} {'epi med px':>10} {'<=1.5px':>8} {'angle deg':>9}")
        for s in pair_stats:
            lines.append(
                f"  {s.name:<28} {s.matches:>9,} {s.median_epipolar_px:>10.3f} "
                f"{100 * s.within_1p5_px:>7.1f}% {s.median_angle_deg:>9.2f}"
            )
        med_epi = np.nanmedian([s.median_epipolar_px for s in pair_stats])
        med_ang = np.nanmedian([s.median_angle_deg for s in pair_stats])
        lines.append(f"  median over pairs: epipolar distance {med_epi:.3f} px, triangulation angle {med_ang:.2f} deg")
    else:
        lines.append("  no pairs yet: run `depfusion match`")
    return "\n".join(lines)


def summarize(scene: Scene) -> str:
    """A one-screen summary of a validated scene."""
    stats = []
    for pair, xi, xj in _scene_pair_matches(scene):
        stats.append(pair_statistics(pair.name, scene.camera(pair.cameras[0]), scene.camera(pair.cameras[1]), xi, xj))
    return format_summary(f"scene {scene.root}: valid ({scene.to_json()['format']})", scene.cameras, stats, scene.main_cameras)


def summarize_store(store) -> str:
    """The same summary for an ingested store (opening it checks its layout version)."""
    cams = {c.id: c for c in store.cameras()}
    stats = []
    for name in store.pair_names():
        (a, b), xi, xj = store.read_matches(name)
        stats.append(pair_statistics(name, cams[a], cams[b], xi, xj))
    title = f"store {store.path}: valid (layout {store.info.get('layout')})"
    return format_summary(title, tuple(cams.values()), stats, store.main_cameras)


def _id_range(ids: list[str]) -> str:
    if len(ids) <= 6:
        return ", ".join(ids)
    return f"{', '.join(ids[:3])}, ..., {', '.join(ids[-2:])}"
