"""The termination criterion of 5.2 (depfusion.service.fusion.has_converged) on iteration logs."""

from depfusion.service.fusion import has_converged
from depfusion.workers.options import FusionOptions

IT0 = {"labels": [0, 0, 100_000]}


def entry(changed, repaired, since=None, visible=100_000, corr=50_000):
    e = {"labels": [0, visible // 2, visible - visible // 2], "changed_labels": changed,
         "repaired": repaired, "correspondences": corr}
    if since is not None:
        e["changed_since"] = since
    return e


def test_a_two_cycle_of_the_counts_settles_with_lag_2():
    cycle = [IT0, entry(3000, 2000), entry(6000, 1600), entry(3050, 2030)]  # period 2, within 5% of k-2
    assert has_converged(cycle, FusionOptions())
    assert not has_converged(cycle, FusionOptions(), lag=1)  # against k-1 only it does not


def test_a_two_cycle_of_the_labels_is_small_against_k_minus_2():
    # 6000 labels change against k-1, 40 against k-2 (the map alternates); repairs small
    history = [IT0, entry(3000, 50), entry(5000, 40), entry(6000, 30, since=[6000, 40])]
    assert has_converged(history, FusionOptions())
    history[-1]["changed_since"] = [6000, 5900]
    assert not has_converged(history, FusionOptions())  # 5.9% changed, 6000 far from 5000 and 3000


def test_both_quantities_must_settle():
    o = FusionOptions()
    assert not has_converged([IT0, entry(10, 10)], o)  # one iteration is not enough
    assert has_converged([IT0, entry(5000, 900), entry(150, 90)], o)  # both fractions small
    assert not has_converged([IT0, entry(4000, 700), entry(150, 1800)], o)  # labels small, repairs growing
    assert not has_converged([IT0, entry(2700, 90), entry(4700, 95)], o)  # repairs small, labels growing
    assert has_converged([IT0, entry(4000, 1500), entry(4100, 1480)], o)  # both counts stopped changing
