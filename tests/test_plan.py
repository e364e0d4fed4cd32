"""Who builds which rows: the equations tasks' balanced share of the pairs (service/plan.py)."""

from __future__ import annotations

import dataclasses

import numpy as np

from depfusion.service import fusion as fusion_mod
from depfusion.service.fusion import run_fusion
from depfusion.service.plan import PairRef, Plan, balanced_owners, grouped_owners
from depfusion.service.state import read_state
from depfusion.storage.copying import copy_store
from depfusion.storage.store import open_store
from tests.fusion_runs import fuse_small_castle
from depfusion.workers.options import FusionOptions


def _ring(n_cameras, offsets):
    cams = [f"cam{k:02d}" for k in range(n_cameras)]
    return [PairRef(f"{cams[a]}-{cams[a + d]}", (cams[a], cams[a + d]))
            for a in range(n_cameras) for d in offsets if a + d < n_cameras], cams


def _units(owners, pairs, main, sizes):
    """Rows per main camera in units of one main-supporting pair's."""
    both = {p.name: all(c in main for c in p.cameras) for p in pairs}
    load = dict.fromkeys(main, 0.0)
    for name, cam, lo, hi in owners:
        load[cam] += (hi - lo) * sizes[name] * (2 if both[name] else 1)
    return [load[c] / 100.0 for c in main]


def test_the_thesis_case_is_levelled_to_equal_tasks():
    # 6 cameras, pairs (i, i+1) and (i, i+2), cam01..cam04 main (benchmarks/iteration.py --case thesis):
    # 5 main-main pairs (2 units each), 4 main-supporting (1 unit), 14 units; the first-main-camera rule
    # gives 5 5 3 1, whole pairs 4 4 3 3 (unequal when one worker runs both 4s)
    pairs, cams = _ring(6, (1, 2))
    main = cams[1:5]
    sizes = {p.name: 100 for p in pairs}
    owners = balanced_owners(pairs, main, sizes)
    assert _units(owners, pairs, main, sizes) == [3.5, 3.5, 3.5, 3.5]
    assert sum(1 for p in pairs if sum(name == p.name for name, *_ in owners) > 1) <= 3  # few pairs split
    for p in pairs:  # every correspondence once, by one of the pair's main cameras
        shares = sorted((lo, hi, cam) for name, cam, lo, hi in owners if name == p.name)
        assert shares[0][0] == 0.0 and shares[-1][1] == 1.0
        assert all(a[1] == b[0] for a, b in zip(shares, shares[1:]))
        assert all(cam in main and cam in p.cameras for _, _, cam in shares)
        assert len(shares) <= 2 and all(hi - lo >= 0.05 for lo, hi, _ in shares)  # split once, no slivers


def test_levelling_follows_the_pairs_between_cameras():
    # a chain cam00 - cam01 - cam02 - cam03, all main: whole pairs give 6 6 6 0; cam03 can take load
    # only from cam02, which passes on load from cam01, and cam01 from cam00
    pairs, cams = _ring(4, (1,))
    sizes = {p.name: 300 for p in pairs}
    owners = balanced_owners(pairs, cams, sizes)
    units = _units(owners, pairs, cams, sizes)
    assert abs(sum(units) - 18.0) < 1e-9, units
    assert all(abs(a - b) <= 0.02 * 4.5 + 1e-9 for a, b in zip(units, units[1:])), units  # each pair levelled
    assert max(units) - min(units) <= 3 * 0.02 * 4.5, units  # so the chain of 3 pairs to within 3 steps


def test_a_pair_without_matches_is_never_split():
    pairs, cams = _ring(3, (1,))  # cam00 - cam01 - cam02, all main; cam01-cam02 has no matches
    sizes = {"cam00-cam01": 100, "cam01-cam02": 0}
    owners = balanced_owners(pairs, cams, sizes)
    assert [(n, c) for n, c, *_ in owners if n == "cam01-cam02"] == [("cam01-cam02", "cam01")]
    assert _units(owners, pairs, cams, sizes) == [1.0, 1.0, 0.0]  # cam00-cam01 halved


def test_pairs_with_one_main_camera_go_to_it_whole():
    pairs, cams = _ring(4, (1,))
    main = ["cam01"]
    owners = balanced_owners([p for p in pairs if "cam01" in p.cameras], main, {})
    assert owners == (("cam00-cam01", "cam01", 0.0, 1.0), ("cam01-cam02", "cam01", 0.0, 1.0))


def test_no_sliver_of_a_pair_is_split_off():
    pairs, cams = _ring(3, (1, 2))  # all main, sizes nearly equal: the greedy pass gives cam01 two pairs,
    sizes = {"cam00-cam01": 100, "cam01-cam02": 101, "cam00-cam02": 102}  # cam02 none; levelling would
    owners = balanced_owners(pairs, cams, sizes)  # leave cam01 0.5% of cam01-cam02: the pair moves whole
    assert sorted(owners) == [("cam00-cam01", "cam01", 0.0, 1.0), ("cam00-cam02", "cam00", 0.0, 1.0),
                              ("cam01-cam02", "cam02", 0.0, 1.0)]


def test_plan_owned_defaults_to_the_first_main_camera():
    pairs, cams = _ring(3, (1,))
    plan = Plan("x", tuple(cams), ("cam01", "cam02"), tuple(pairs), FusionOptions())
    assert [(p.name, lo, hi) for p, lo, hi in plan.owned("cam01")] == [("cam00-cam01", 0.0, 1.0),
                                                                      ("cam01-cam02", 0.0, 1.0)]
    assert plan.owned("cam02") == []


def test_a_pair_across_solve_groups_is_built_by_both_cameras():
    # the thesis case in two groups (5.2): cam01-cam03, cam02-cam03, cam02-cam04 cross; cam01-cam02 and
    # cam03-cam04 stay inside, with their two main cameras
    pairs, cams = _ring(6, (1, 2))
    main, groups = tuple(cams[1:5]), (("cam01", "cam02"), ("cam03", "cam04"))
    sizes = {p.name: 100 for p in pairs}
    owners = grouped_owners(pairs, groups, sizes)
    plan = Plan("x", tuple(cams), main, tuple(pairs), FusionOptions(max_cameras_per_solve=2), owners, groups)
    assert plan.grouped and plan.solve_groups == groups and plan.group_of("cam03") == 1
    assert plan.solved_with("cam01", "cam02") and not plan.solved_with("cam01", "cam03")
    assert not plan.solved_with("cam01", "cam00")  # supporting
    by = {p.name: sorted((cam, lo, hi) for name, cam, lo, hi in owners if name == p.name) for p in pairs}
    for name in ("cam01-cam03", "cam02-cam03", "cam02-cam04"):
        a, b = name.split("-")
        assert by[name] == sorted([(a, 0.0, 1.0), (b, 0.0, 1.0)])  # each side whole, in its own group
    for name, group in (("cam01-cam02", groups[0]), ("cam03-cam04", groups[1])):
        assert sum(hi - lo for _, lo, hi in by[name]) == 1.0 and all(c in group for c, _, _ in by[name])
    assert [c for c, _, _ in by["cam00-cam01"]] == ["cam01"] and [c for c, _, _ in by["cam04-cam05"]] == ["cam04"]
    assert {p.name for p, _, _ in plan.owned("cam03")} >= {"cam01-cam03", "cam02-cam03"}
    single = Plan("x", tuple(cams), main, tuple(pairs), FusionOptions(), balanced_owners(pairs, main, sizes))
    assert not single.grouped and single.solve_groups == (main,) and single.solved_with("cam01", "cam03")


def test_split_pairs_give_the_same_depths(tmp_path, monkeypatch):
    """Every main-main pair halved between its two cameras' tasks: the same system, so the
    same depths (to the solver's tolerance) and the same visibility as one owner per pair."""
    options = FusionOptions(num_iterations=1, min_iterations=1)
    scene, store, _, _ = fuse_small_castle(tmp_path, options)
    s = open_store(store)
    whole = {c: read_state(s, 1, c, "depth") for c in s.committed("fusion")["metadata"]["main_cameras"]}

    make_plan = fusion_mod.make_plan

    def halved(*a, **kw):
        plan = make_plan(*a, **kw)
        owners = []
        for p in plan.pairs:
            if all(plan.is_main(c) for c in p.cameras):
                owners += [(p.name, p.cameras[1], 0.0, 0.5), (p.name, p.cameras[0], 0.5, 1.0)]
            else:
                owners.append((p.name, next(c for c in p.cameras if plan.is_main(c)), 0.0, 1.0))
        assert len(owners) > len(plan.pairs)  # the scene has main-main pairs to split
        return dataclasses.replace(plan, owners=tuple(owners))

    monkeypatch.setattr(fusion_mod, "make_plan", halved)
    again = copy_store(store, tmp_path / "again.zarr")
    run_fusion(again, options, scheduler="sync")
    s2 = open_store(again)
    for c, depth in whole.items():
        np.testing.assert_allclose(read_state(s2, 1, c, "depth"), depth, rtol=1e-5, atol=0, err_msg=c)
