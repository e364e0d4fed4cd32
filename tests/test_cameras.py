import pytest

from depfusion.workers.cameras import camera_groups, covering_main_cameras, pair_coverage, select_main_cameras

IDS = [f"c{i}" for i in range(6)]


def test_chain_ends_support_the_middle():
    pairs = [("c0", "c1"), ("c1", "c2"), ("c2", "c3"), ("c3", "c4"), ("c4", "c5")]
    assert select_main_cameras(IDS, pairs) == ("c1", "c2", "c3", "c4")


def test_ring_all_main():
    pairs = [(IDS[i], IDS[(i + 1) % 6]) for i in range(6)]
    assert select_main_cameras(IDS, pairs) == tuple(IDS)


def test_cameras_connected_through_a_hub_are_all_main():
    # a 4-cycle c2..c5 with c0, c1 hanging on c2: everyone has two partners, all connected
    pairs = [("c0", "c1"), ("c2", "c3"), ("c3", "c4"), ("c4", "c5"), ("c5", "c2"), ("c0", "c2"), ("c1", "c2")]
    main = select_main_cameras(IDS, pairs)
    assert main == ("c0", "c1", "c2", "c3", "c4", "c5")
    split = [("c0", "c1"), ("c1", "c2"), ("c0", "c2"), ("c3", "c4"), ("c4", "c5"), ("c3", "c5"), ("c5", "c2")]
    assert len(select_main_cameras(IDS, split)) == 6


def test_disconnected_keeps_larger():
    pairs = [("c0", "c1"), ("c1", "c2"), ("c0", "c2"), ("c3", "c4"), ("c4", "c5"), ("c3", "c5")]
    pairs2 = pairs + [("c3", "c0")]
    assert select_main_cameras(IDS, pairs) == ("c0", "c1", "c2")  # tie: earliest camera's set
    assert select_main_cameras(IDS, pairs2) == tuple(IDS)


def test_given_and_errors():
    pairs = [("c0", "c1")]
    assert select_main_cameras(IDS, pairs, given=["c1", "c0"]) == ("c0", "c1")
    with pytest.raises(ValueError, match="given: unknown camera"):
        select_main_cameras(IDS, pairs, given=["cX"])
    with pytest.raises(ValueError, match="no camera is in 2 or more pairs"):
        select_main_cameras(IDS, pairs)
    with pytest.raises(ValueError, match="min_pairs_per_main_camera"):
        select_main_cameras(IDS, pairs, min_pairs_per_main_camera=0)


def test_groups_of_a_chain_are_runs_of_neighbours():
    main = ("c1", "c2", "c3", "c4")
    pairs = [("c0", "c1"), ("c1", "c2"), ("c2", "c3"), ("c3", "c4"), ("c4", "c5"), ("c1", "c3"), ("c2", "c4")]
    assert camera_groups(main, pairs, max_cameras_per_solve=2) == (("c1", "c2"), ("c3", "c4"))
    assert camera_groups(main, pairs, max_cameras_per_solve=1) == (("c1",), ("c2",), ("c3",), ("c4",))
    assert camera_groups(main, pairs, max_cameras_per_solve=3) == (("c1", "c2"), ("c3", "c4"))  # 2 groups, even
    assert camera_groups(main, pairs, max_cameras_per_solve=4) == (main,)
    assert camera_groups(main, pairs) == (main,)  # 0: one system (3.5.4)


def test_groups_of_a_ring_are_arcs_and_cover_every_camera_once():
    ids = tuple(IDS)
    pairs = [(IDS[i], IDS[(i + 1) % 6]) for i in range(6)]
    groups = camera_groups(ids, pairs, max_cameras_per_solve=3)
    # breadth-first from c0: c0, c1, c5, c2, c4, c3 -> {c0, c1, c5} and {c2, c4, c3}: each an arc
    assert groups == (("c0", "c1", "c5"), ("c2", "c3", "c4"))
    assert sorted(c for g in groups for c in g) == sorted(ids)
    # each group connected through its own pairs
    for g in groups:
        inside = [(a, b) for a, b in pairs if a in g and b in g]
        assert len(inside) == len(g) - 1


def test_groups_follow_components_and_reject_a_negative_size():
    main = ("c0", "c1", "c2", "c3")
    pairs = [("c0", "c2"), ("c1", "c3")]  # two components, {c0, c2} and {c1, c3}
    assert camera_groups(main, pairs, max_cameras_per_solve=2) == (("c0", "c2"), ("c1", "c3"))
    with pytest.raises(ValueError, match="max_cameras_per_solve must be >= 0, got -1"):
        camera_groups(main, pairs, max_cameras_per_solve=-1)


def test_every_camera_with_a_pair_is_main_by_default():
    pairs = [("c0", "c1"), ("c1", "c2"), ("c2", "c3"), ("c3", "c4")]  # c5 has no pair
    assert covering_main_cameras(IDS, pairs) == ("c0", "c1", "c2", "c3", "c4")
    assert pair_coverage(("c0", "c1", "c2", "c3", "c4"), pairs) == 1.0
    with pytest.raises(ValueError, match="no camera is in a pair"):
        covering_main_cameras(IDS, [])


def test_a_budget_of_main_cameras_covers_the_most_correspondences():
    chain = [("c0", "c1"), ("c1", "c2"), ("c2", "c3"), ("c3", "c4"), ("c4", "c5")]
    weights = [10, 10, 10, 10, 10]
    # every other camera of a chain holds every pair: c1, c3 and one of c4/c5 for the last pair
    main = covering_main_cameras(IDS, chain, weights, max_cameras=3)
    assert len(main) == 3 and pair_coverage(main, chain, weights) == 1.0
    assert main == ("c1", "c3", "c4")  # c4 before c5: it has the data of two pairs
    two = covering_main_cameras(IDS, chain, weights, max_cameras=2)
    assert pair_coverage(two, chain, weights) == pytest.approx(0.8)  # 4 of 5 pairs, the best two can do
    # weights decide: a heavy pair is covered first
    heavy = covering_main_cameras(IDS, chain, [1, 1, 1, 1, 100], max_cameras=1)
    assert heavy in (("c4",), ("c5",)) and pair_coverage(heavy, chain, [1, 1, 1, 1, 100]) >= 100 / 104
    assert pair_coverage(("c5",), chain, weights) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="max_cameras must be >= 0"):
        covering_main_cameras(IDS, chain, max_cameras=-1)
