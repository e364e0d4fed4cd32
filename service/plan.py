"""The fusion plan: which cameras are main, which pairs feed them, the options.

A plan is small and picklable; every task gets it with the store path and
its camera or pair id, and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

from depfusion.storage.store import Store, StoreError
from depfusion.workers.cameras import camera_groups, covering_main_cameras, pair_coverage, select_main_cameras
from depfusion.workers.options import CameraSelection, FusionOptions

__all__ = ["Plan", "make_plan", "balanced_owners", "grouped_owners"]

MIN_SHARE = 0.05  # the least share of a pair that balanced_owners moves to its other main camera
LEVEL_TOLERANCE = 0.02  # balanced_owners levels until no two cameras sharing a pair differ by more (share of the mean)


@dataclass(frozen=True)
class PairRef:
    name: str
    cameras: tuple[str, str]


@dataclass(frozen=True)
class Plan:
    store: str
    camera_ids: tuple[str, ...]
    main: tuple[str, ...]
    pairs: tuple[PairRef, ...]  # pairs with at least one main camera (3.2: supporting-only pairs unused)
    options: FusionOptions
    # (pair, main camera, first, last): that camera's equations task builds the rows of the pair's
    # correspondences [first N, last N) (fractions; N the pair's current count)
    owners: tuple[tuple[str, str, float, float], ...] = ()
    # the main cameras' solve groups (5.2, FusionOptions.max_cameras_per_solve); () or one group: one system
    groups: tuple[tuple[str, ...], ...] = ()
    coverage: float = 1.0  # share of all correspondences in pairs with a main camera (the data fused)

    @property
    def grouped(self) -> bool:
        """The depths are solved in more than one group (5.2), one depth task each."""
        return len(self.groups) > 1

    @property
    def solve_groups(self) -> tuple[tuple[str, ...], ...]:
        """The groups of main cameras whose depths are one system each; ``(main,)`` when not grouped."""
        return self.groups if self.grouped else (self.main,)

    def group_of(self, camera: str) -> int:
        """Index of the solve group of main camera ``camera``."""
        return next(g for g, members in enumerate(self.solve_groups) if camera in members)

    @staticmethod
    def group_name(group: int) -> str:
        """``group00``: the name of a solve group in its depth task's key (``depth-it001-group00``)."""
        return f"group{group:02d}"

    def solved_with(self, camera: str, other: str) -> bool:
        """``other`` is a main camera whose depths are unknowns of ``camera``'s system (its group's)."""
        return self.is_main(other) and (not self.grouped or self.group_of(other) == self.group_of(camera))

    def owned(self, camera: str) -> list[tuple[PairRef, float, float]]:
        """The pairs whose rows the equations task of ``camera`` builds (3.5.1), with
        the share of their correspondences, ``(pair, first, last)``. Without
        ``owners``, each pair wholly by its first main camera."""
        out = []
        for p in self.pairs:
            if any(name == p.name for name, *_ in self.owners):
                out.extend((p, lo, hi) for name, c, lo, hi in self.owners if name == p.name and c == camera)
            elif (p.cameras[0] if p.cameras[0] in self.main else p.cameras[1]) == camera:
                out.append((p, 0.0, 1.0))
        return out

    def is_main(self, camera: str) -> bool:
        return camera in self.main

    def camera_number(self, camera: str) -> int:
        return self.camera_ids.index(camera)

    def pairs_of(self, camera: str) -> list[tuple[PairRef, int, str]]:
        """Pairs of ``camera`` as (pair, side of camera in it (0/1), other camera)."""
        out = []
        for p in self.pairs:
            if camera in p.cameras:
                side = p.cameras.index(camera)
                out.append((p, side, p.cameras[1 - side]))
        return out

    def partners(self, camera: str) -> list[str]:
        return sorted({other for _, _, other in self.pairs_of(camera)}, key=self.camera_number)


def make_plan(store: Store, options: FusionOptions, *, main_cameras=None, grouped=True) -> Plan:
    """Choose the main cameras from the store's pairs (``FusionOptions.camera_selection``: all of
    them, a covering set of ``max_main_cameras``, or the thesis' rule of 3.2), or check the given
    ones; with ``grouped=False`` one system of all main cameras whatever ``max_cameras_per_solve`` says."""
    options.check()
    pairs = []
    for name in store.pair_names():
        pairs.append(PairRef(name, store.pair_cameras(name)))
    given = main_cameras if main_cameras is not None else store.main_cameras
    cameras = [p.cameras for p in pairs]
    sizes = {p.name: store.pair_size(p.name) for p in pairs}
    weights = [sizes[p.name] for p in pairs]
    try:
        if given is None and options.camera_selection == CameraSelection.ALL:
            main = covering_main_cameras(store.camera_ids, cameras, weights, max_cameras=options.max_main_cameras)
        else:
            main = select_main_cameras(store.camera_ids, cameras,
                                       min_pairs_per_main_camera=options.min_pairs_per_main_camera, given=given)
    except ValueError as exc:
        field = "main_cameras" if given is not None else "pairs"
        value = list(given) if given is not None else list(store.pair_names())
        raise StoreError(f"{store.path}: {field} = {value}: {exc}") from None
    coverage = pair_coverage(main, cameras, weights)
    used = tuple(p for p in pairs if p.cameras[0] in main or p.cameras[1] in main)
    groups = camera_groups(main, [p.cameras for p in used],
                           max_cameras_per_solve=options.max_cameras_per_solve if grouped else 0)
    if len(groups) <= 1:
        return Plan(str(store.path), tuple(store.camera_ids), main, used, options, balanced_owners(used, main, sizes),
                    coverage=coverage)
    return Plan(str(store.path), tuple(store.camera_ids), main, used, options, grouped_owners(used, groups, sizes),
                groups, coverage)


def grouped_owners(pairs, groups, sizes: dict) -> tuple[tuple[str, str, float, float], ...]:
    """:func:`balanced_owners` within each solve group (5.2).

    A group's equations tasks build the rows of its pairs, balanced among its
    cameras; a pair across two groups is built whole by both its cameras,
    each in its own direction, with the other camera's current depths known
    (3.14). Returns ``(pair, camera, first, last)`` as :func:`balanced_owners`.
    """
    return tuple(o for g in groups
                 for o in balanced_owners(tuple(p for p in pairs if set(p.cameras) & set(g)), g, sizes))


def balanced_owners(pairs, main, sizes: dict) -> tuple[tuple[str, str, float, float], ...]:
    """Which main camera's equations task builds the rows of which correspondences, balanced.

    The equations tasks run a few at a time, and each costs about the rows it
    builds: a main-main pair has twice the rows per match of a main-supporting
    one (two projective rows and two data rows, 2.49-2.50). Pairs with one
    main camera go to it; then the others, largest first, to the one of their
    two main cameras with the least so far (ties: the first in ``main``).
    Last, the loads are levelled: while some camera has more than
    ``LEVEL_TOLERANCE`` of the mean above a camera it shares a main-main pair
    with, the pair of largest difference moves half of it (at most what the
    busier camera still builds of that pair) to the other, so load travels
    along chains of pairs. Each pair ends split at most once between its two
    cameras, and a share under ``MIN_SHARE`` of the pair is not split off (it
    stays, or the whole pair moves).

    Equal tasks make the stage's time the same whichever tasks the scheduler
    puts on the same worker. On the thesis-size castle (9 pairs, 4 main
    cameras) the first-main-camera rule gave the four tasks 5 : 5 : 3 : 1
    units of rows; whole pairs give 4 : 4 : 3 : 3, which is balanced only when
    each worker gets a 4 and a 3 (the local cluster gave one worker both 4s:
    the stage took 7.5 s, the other worker idle for the last 2.6 s); levelled,
    3.5 each.

    Returns ``(pair, camera, first, last)``: the camera builds the rows of the
    correspondences from ``first`` to ``last`` (fractions of the pair's count).
    """
    load = {c: 0.0 for c in main}
    weight = {p.name: float(sizes.get(p.name, 1)) * (2 if all(c in load for c in p.cameras) else 1) for p in pairs}
    whole = {}
    flexible = []
    for p in pairs:
        mains = [c for c in main if c in p.cameras]
        if len(mains) == 1:
            whole[p.name] = mains[0]
            load[mains[0]] += weight[p.name]
        else:
            flexible.append((p, mains))
    for p, mains in sorted(flexible, key=lambda pm: -weight[pm[0].name]):  # stable: scene order among equals
        owner = min(mains, key=lambda c: load[c])
        load[owner] += weight[p.name]
        whole[p.name] = owner
    held = {p.name: {whole[p.name]: 1.0} for p, _ in flexible}  # per flexible pair: camera -> share of it
    mean = sum(load.values()) / max(len(load), 1)
    for _ in range(64 * len(flexible)):  # a few steps per pair; a chain of pairs levels geometrically
        moves = [(load[top] - load[other], p, top, other) for p, mains in flexible for top in mains
                 if weight[p.name] > 0 and held[p.name].get(top, 0.0) > 0.0 for other in mains if other != top]
        if not moves:
            break
        gap, p, top, other = max(moves, key=lambda m: m[0])  # (ties: the first pair, the first camera)
        if gap <= LEVEL_TOLERANCE * mean:
            break
        moved = min(gap / 2.0, held[p.name][top] * weight[p.name])
        held[p.name][top] -= moved / weight[p.name]
        held[p.name][other] = held[p.name].get(other, 0.0) + moved / weight[p.name]
        load[top] -= moved
        load[other] += moved
    shares = {p.name: [(whole[p.name], 0.0, 1.0)] for p in pairs if p.name not in held}
    for p, _ in flexible:
        parts = {c: f for c, f in held[p.name].items() if f > 0.0}  # (two parts include the first owner)
        if len(parts) == 1 or min(parts.values()) < MIN_SHARE:  # (a sliver is not worth a second pass)
            shares[p.name] = [(max(parts, key=parts.get), 0.0, 1.0)]
        else:
            first = whole[p.name]
            (second,) = set(parts) - {first}
            shares[p.name] = [(first, 0.0, parts[first]), (second, parts[first], 1.0)]
    return tuple((p.name, c, lo, hi) for p in pairs for c, lo, hi in shares[p.name])
