"""Camera selection, thesis 3.2: main cameras and supporting cameras."""

from __future__ import annotations

from collections import defaultdict, deque
from typing import Iterable, Sequence

__all__ = ["select_main_cameras", "camera_groups"]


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
