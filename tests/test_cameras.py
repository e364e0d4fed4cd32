import pytest

from workers.cameras import select_main_cameras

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
