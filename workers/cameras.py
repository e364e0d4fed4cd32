"""Camera selection, thesis 3.2: main cameras and supporting cameras."""

from __future__ import annotations

from collections import defaultdict
from typing import Iterable, Sequence

__all__ = ["select_main_cameras"]


def select_main_cameras(
    camera_ids: Sequence[str],
    pairs: Iterable[tuple[str, str]],
    *,
    min_pairs_per_main_camera: int = 2,
    given: Sequence[str] | None = None,
) -> tuple[str, ...]:
    """Choose the main cameras T_m; the rest support them (thesis 3.2).

    A main camera is in at least ``min_pairs_per_main_camera`` disparity maps
    ``M_ij, M_ik`` (j != k), and the main cameras are connected by pairs
    between them, "in order to enable the information flow between them".
    Of the cameras with enough pairs, the largest set connected through
    main-main pairs is kept (ties: the one holding the earliest camera).

    Parameters
    ----------
    camera_ids : sequence of str
        All cameras, in scene order (the order fixes camera numbers).
    pairs : iterable of (str, str)
        The stereo pairs.
    min_pairs_per_main_camera : int, optional
        Minimum number of pairs of a main camera (thesis: two).
    given : sequence of str, optional
        Main cameras chosen by the user; checked, not changed.

    Returns
    -------
    main : tuple of str
        Main camera ids in scene order.

    Raises
    ------
    ValueError
        If ``given`` names an unknown camera, or no camera qualifies.
    """
    if min_pairs_per_main_camera < 1:
        raise ValueError(f"min_pairs_per_main_camera must be >= 1, got {min_pairs_per_main_camera}")
    order = {c: i for i, c in enumerate(camera_ids)}
    pairs = [tuple(p) for p in pairs]
    for a, b in pairs:
        if a not in order or b not in order:
            raise ValueError(f"pairs: pair ({a}, {b}) names a camera not in camera_ids")
    if given is not None:
        unknown = [c for c in given if c not in order]
        if unknown:
            raise ValueError(f"given: unknown camera(s) {', '.join(unknown)}")
        if not given:
            raise ValueError("given: the list of main cameras is empty")
        return tuple(sorted(dict.fromkeys(given), key=order.__getitem__))
    partners: dict[str, set[str]] = defaultdict(set)
    for a, b in pairs:
        partners[a].add(b)
        partners[b].add(a)
    candidates = {c for c in camera_ids if len(partners[c]) >= min_pairs_per_main_camera}
    if not candidates:
        raise ValueError(
            f"pairs: no camera is in {min_pairs_per_main_camera} or more pairs, so none can be main (thesis 3.2); "
            "match more pairs or name the main cameras"
        )
    best: list[str] = []
    seen: set[str] = set()
    for start in sorted(candidates, key=order.__getitem__):
        if start in seen:
            continue
        component, stack = [], [start]
        seen.add(start)
        while stack:
            c = stack.pop()
            component.append(c)
            for d in partners[c]:
                if d in candidates and d not in seen:
                    seen.add(d)
                    stack.append(d)
        if len(component) > len(best):
            best = component
    return tuple(sorted(best, key=order.__getitem__))
