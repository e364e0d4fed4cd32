"""Camera selection, thesis 3.2: main cameras and supporting cameras.

By default every camera with data is main (:func:`covering_main_cameras`):
a main camera's depths come only from its own pairs (3.3.1), so a pair
between two supporting cameras is data the fusion never sees, and a
supporting camera's centre is held by the main ones instead of holding
them. The thesis' rule (:func:`select_main_cameras`: in at least two pairs,
connected) stays available; it leaves the ends of a chain of pairs out.
"""

from __future__ import annotations

from collections import defaultdict, deque
from typing import Iterable, Mapping, Sequence

__all__ = ["select_main_cameras", "covering_main_cameras", "pair_coverage", "camera_groups"]


def pair_coverage(main: Sequence[str], pairs: Sequence[tuple[str, str]], weights: Sequence[float] | None = None) -> float:
    """Share of the correspondences (``weights``: matches per pair) whose pair has a main camera.

    Those are the data the fusion uses (3.3.1: a main camera takes the data
    of its own pairs; a pair of two supporting cameras feeds nobody). 1.0
    when there are no pairs.
    """
    weights = [1.0] * len(pairs) if weights is None else [float(w) for w in weights]
    total = sum(weights)
    if total <= 0:
        return 1.0
    main = set(main)
    return sum(w for (a, b), w in zip(pairs, weights) if a in main or b in main) / total


def covering_main_cameras(
    camera_ids: Sequence[str],
    pairs: Sequence[tuple[str, str]],
    weights: Sequence[float] | None = None,
    *,
    max_cameras: int = 0,
) -> tuple[str, ...]:
    """Main cameras that cover the scene's data: all of them, or at most ``max_cameras``.

    Every camera in at least one pair is main when ``max_cameras`` is 0 or
    at least their number. Otherwise the set is grown greedily: first the
    camera whose pairs hold the most correspondences not yet in a main
    camera's pair (a weighted vertex cover of the pair graph, so the chosen
    cameras use as much of the data as the budget allows), then, once every
    pair has a main camera, the cameras with the most correspondences (more
    main cameras fuse more). Ties go to the earlier camera.

    Parameters
    ----------
    camera_ids : sequence of str
        All cameras, in scene order.
    pairs : sequence of (str, str)
        The stereo pairs.
    weights : sequence of float, optional
        Correspondences per pair (default 1 each).
    max_cameras : int, optional
        The budget of main cameras; 0: no limit.

    Returns
    -------
    main : tuple of str
        Main camera ids in scene order.

    Raises
    ------
    ValueError
        If no camera is in a pair, or ``max_cameras`` is negative.
    """
    if max_cameras < 0:
        raise ValueError(f"max_cameras must be >= 0, got {max_cameras}")
    order = {c: i for i, c in enumerate(camera_ids)}
    pairs = [tuple(p) for p in pairs]
    weights = [1.0] * len(pairs) if weights is None else [float(w) for w in weights]
    incident: dict[str, list[int]] = defaultdict(list)
    for k, (a, b) in enumerate(pairs):
        for c in (a, b):
            if c not in order:
                raise ValueError(f"pairs: pair ({a}, {b}) names a camera not in camera_ids")
        incident[a].append(k)
        if b != a:
            incident[b].append(k)
    candidates = [c for c in camera_ids if incident[c]]
    if not candidates:
        raise ValueError("no camera is in a pair, so none can be main; match pairs first (depfusion match)")
    if max_cameras == 0 or max_cameras >= len(candidates):
        return tuple(candidates)
    covered = [False] * len(pairs)
    chosen: list[str] = []
    while len(chosen) < max_cameras:
        rest = [c for c in candidates if c not in chosen]
        gain = {c: sum(weights[k] for k in incident[c] if not covered[k]) for c in rest}
        data = {c: sum(weights[k] for k in incident[c]) for c in rest}
        best = max(rest, key=lambda c: (gain[c], data[c], -order[c]))
        chosen.append(best)
        for k in incident[best]:
            covered[k] = True
    return tuple(sorted(chosen, key=order.__getitem__))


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


def camera_groups(
    main: Sequence[str],
    pairs: Iterable[tuple[str, str]],
    *,
    max_cameras_per_solve: int = 0,
) -> tuple[tuple[str, ...], ...]:
    """Split the main cameras into groups solved as separate depth systems (5.2).

    The thesis' open problem "Scenes with high complexity" (5.2): the coupled
    depth system over all main cameras (3.5.4) outgrows memory with many of
    them; "a solution could be to decompose the problem to subsets of
    cameras". The main cameras are ordered breadth-first through the pairs
    between them (from the first main camera, neighbours in ``main`` order,
    each connected component after the previous one), and that order is cut
    into ``ceil(n / max_cameras_per_solve)`` consecutive groups whose sizes
    differ by at most one, so neighbours share a group (on a chain or an
    arc of cameras: runs of consecutive cameras).

    Parameters
    ----------
    main : sequence of str
        The main cameras, in scene order (:func:`select_main_cameras`).
    pairs : iterable of (str, str)
        The stereo pairs; only those between two main cameras count.
    max_cameras_per_solve : int, optional
        Most cameras in a group; 0 (default), or at least ``len(main)``: one
        group of all main cameras (the thesis' single system).

    Returns
    -------
    groups : tuple of tuple of str
        The groups, each in ``main`` order; every main camera in exactly one.

    Raises
    ------
    ValueError
        If ``max_cameras_per_solve`` is negative.
    """
    if max_cameras_per_solve < 0:
        raise ValueError(f"max_cameras_per_solve must be >= 0, got {max_cameras_per_solve}")
    main = tuple(main)
    if max_cameras_per_solve == 0 or len(main) <= max_cameras_per_solve:
        return (main,) if main else ()
    rank = {c: i for i, c in enumerate(main)}
    neighbours = {c: set() for c in main}
    for a, b in pairs:
        if a in neighbours and b in neighbours and a != b:
            neighbours[a].add(b)
            neighbours[b].add(a)
    order, seen = [], set()
    for start in main:
        if start in seen:
            continue
        seen.add(start)
        queue = deque([start])
        while queue:
            c = queue.popleft()
            order.append(c)
            for d in sorted(neighbours[c] - seen, key=rank.__getitem__):
                seen.add(d)
                queue.append(d)
    n_groups = -(-len(main) // max_cameras_per_solve)
    small, extra = divmod(len(main), n_groups)
    groups, start = [], 0
    for g in range(n_groups):
        size = small + (1 if g < extra else 0)
        groups.append(tuple(sorted(order[start:start + size], key=rank.__getitem__)))
        start += size
    return tuple(groups)
