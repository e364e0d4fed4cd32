import pytest

from workers.cameras import camera_groups, select_main_cameras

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
