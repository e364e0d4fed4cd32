"""The fusion plan: which cameras are main, which pairs feed them, the options.

A plan is small and picklable; every task gets it with the store path and
its camera or pair id, and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

from storage.store import Store, StoreError
from workers.cameras import select_main_cameras
from workers.options import FusionOptions

__all__ = ["Plan", "make_plan"]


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


def make_plan(store: Store, options: FusionOptions, *, main_cameras=None) -> Plan:
    """Choose the main cameras (3.2) from the store's pairs, or check the given ones."""
    options.check()
    pairs = []
    for name in store.pair_names():
        pairs.append(PairRef(name, store.pair_cameras(name)))
    given = main_cameras if main_cameras is not None else store.main_cameras
    try:
        main = select_main_cameras(
            store.camera_ids,
            [p.cameras for p in pairs],
            min_pairs_per_main_camera=options.min_pairs_per_main_camera,
            given=given,
        )
    except ValueError as exc:
        field = "main_cameras" if given is not None else "pairs"
        value = list(given) if given is not None else list(store.pair_names())
        raise StoreError(f"{store.path}: {field} = {value}: {exc}") from None
    used = tuple(p for p in pairs if p.cameras[0] in main or p.cameras[1] in main)
    return Plan(str(store.path), tuple(store.camera_ids), main, used, options)
