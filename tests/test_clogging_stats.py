"""Clogging statistics (hopperjam.analysis.clogging) on hand-made data with known answers."""
import math

import numpy as np
import pandas as pd
import pytest

from hopperjam.analysis.clogging import ExitGaps, S0Forms, lapses, power_tail, unjam_counts
from hopperjam.errors import AnalysisError

D = np.array([2.5, 3.0, 3.5, 4.0, 4.5])


def test_s0_forms_recover_an_exact_exponential_squared_law():
    """Totals exactly n s0(D) of s0 = 1.3 exp(0.38 D^2): the maximum-likelihood exp form
    returns the law itself, with the exponential errors (C's from 500 avalanches)."""
    n = np.full(D.size, 100)
    f = S0Forms().compute(D=D, n=n, total=n * 1.3 * np.exp(0.38 * D ** 2))
    p, e = f.fit("exp")["params"], f.fit("exp")["errors"]
    assert p["C"] == pytest.approx(0.38, abs=1e-6)
    assert math.exp(p["ln_A"]) == pytest.approx(1.3, rel=1e-5)
    assert 0.005 < e["C"] < 0.02
    assert f.best == "exp"
    assert np.allclose(f.s0("exp", D), 1.3 * np.exp(0.38 * D ** 2), rtol=1e-5)
    assert sum(r["weight"] for r in f.table()) == pytest.approx(1.0)


def test_s0_forms_tell_a_critical_divergence_from_sampled_sizes():
    """Exponential sizes drawn about s0 = 50 (5.2 - D)^-2 (fixed seed): the critical form
    wins by more than 2 in AIC, and its D_c and gamma are within 2 se of the truth."""
    rng = np.random.default_rng(1)
    n = np.full(D.size, 100)
    m = 50 * (5.2 - D) ** -2.0
    tot = np.array([rng.exponential(mm, nn).sum() for mm, nn in zip(m, n)])
    f = S0Forms().compute(D=D, n=n, total=tot)
    assert f.best == "critical" and f.decisive
    p, e = f.fit("critical")["params"], f.fit("critical")["errors"]
    assert abs(p["D_c"] - 5.2) < 2 * e["D_c"] and abs(p["gamma"] - 2.0) < 2 * e["gamma"]
    assert "describes s0(D) better" in f.verdict()


def test_s0_forms_need_three_D():
    with pytest.raises(AnalysisError, match="three or more D"):
        S0Forms().compute(D=[3, 4], n=[10, 10], total=[300, 3000])


def test_power_tail_recovers_a_pareto_exponent():
    """Pareto lapses with alpha = 2.5 above t_min = 1 (fixed seed): the MLE within 2 se,
    with t_min given and chosen by the KS rule."""
    rng = np.random.default_rng(3)
    x = (1 - rng.random(3000)) ** (-1 / 1.5)
    for tm in (1.0, None):
        r = power_tail(x, tm)
        assert abs(r["alpha"] - 2.5) < 2 * r["se"], r
        assert r["se"] == pytest.approx((r["alpha"] - 1) / math.sqrt(r["n_tail"]))
    with pytest.raises(AnalysisError, match="10 or more"):
        power_tail(x[:5])


def _exits():
    # orifice 0: exits at 0, 1, 3 (avalanche 0), then 10, 10.5 (avalanche 1)
    # orifice 1: exits at 0.5, 6.5 (avalanche 0): one 6 tau lapse, a jam that reopened
    return pd.DataFrame(dict(avalanche=[0, 0, 0, 0, 0, 1, 1], orifice=[0, 1, 0, 0, 1, 0, 0],
                             time=[0.0, 0.5, 1.0, 3.0, 6.5, 10.0, 10.5]))


def test_lapses_stay_within_an_avalanche():
    lp = lapses(_exits())
    assert lp[0].tolist() == [1.0, 2.0, 0.5] and lp[1].tolist() == [6.0]
    assert lapses(_exits(), within_avalanche=False)[0].tolist() == [1.0, 2.0, 7.0, 0.5]


def test_unjam_counts_under_both_definitions():
    ev = pd.DataFrame(dict(avalanche=[0, 0], orifice=[1, 1], kind=["jam", "unjam"],
                           time=[1.5, 6.4]))
    t = unjam_counts(_exits(), ev, t_q=(0.75, 1.5, 5.0))
    gap = t[t.definition == "gap"]
    assert gap.unjams.tolist() == [3, 2, 1]  # lapses above 0.75: 1, 2, 6; above 1.5: 2, 6
    assert gap.per_avalanche.tolist() == [0.75, 0.5, 0.25]  # 2 avalanches x 2 orifices
    (proj,) = t[t.definition == "project"].itertuples()
    assert proj.unjams == 1 and proj.per_avalanche == 0.25


def test_exit_gaps_call_a_heavy_tail_a_clog():
    """Lapses with a Pareto tail alpha = 1.5 (a diverging mean) at one orifice and
    exponential lapses at the other: the first is a clog, the second flows."""
    rng = np.random.default_rng(5)
    heavy = np.cumsum(0.05 * (1 - rng.random(800)) ** (-1 / 0.5))
    light = np.cumsum(rng.exponential(0.05, 800))
    ex = pd.DataFrame(dict(avalanche=np.zeros(1600, int),
                           orifice=np.r_[np.zeros(800, int), np.ones(800, int)],
                           time=np.r_[heavy, light]))
    g = ExitGaps().compute(ex)
    r0, r1 = g.table()
    assert r0["clog"] and not r0["flow"] and abs(r0["alpha"] - 1.5) < 3 * r0["se"]
    assert r1["flow"] and not r1["clog"]


def _tables(first0, first1, durations):
    """Hand-made two-orifice avalanches (each starting at 100 k tau, orifices first
    jamming after first0[k], first1[k]) and single-orifice avalanches of ``durations``."""
    n = len(first0)
    av2 = pd.DataFrame(dict(idx=np.arange(n), start=100.0 * np.arange(n)))
    ev = [(k, o, "jam", 100.0 * k + t) for k in range(n)
          for o, t in ((0, first0[k]), (1, first1[k]))]
    ev2 = pd.DataFrame(ev, columns=["avalanche", "orifice", "kind", "time"])
    av1 = pd.DataFrame(dict(idx=np.arange(len(durations)), duration=durations,
                            start=np.zeros(len(durations))))
    return (av2, ev2), (av1, ev2.iloc[:0])


def test_independence_of_two_orifices_on_hand_made_avalanches():
    """Two orifices whose first jams are independent draws of the single orifice's
    durations: ratios 1 within 2 se, both flowing ~ S1^2; orifices that keep each other
    flowing three times as long: ratio about 3, and the KS test tells."""
    from hopperjam.analysis.clogging import Independence

    rng = np.random.default_rng(7)
    one = rng.exponential(10.0, 400)
    dbl, sgl = _tables(rng.exponential(10.0, 400), rng.exponential(10.0, 400), one)
    rows = {r["what"]: r for r in Independence().compute(dbl, sgl).table()}
    for what in ("orifice 0", "orifice 1", "both"):
        assert abs(rows[what]["ratio"] - 1) < 2 * rows[what]["se_ratio"], rows[what]
    assert rows["both"]["mean_1"] == pytest.approx(5.0, rel=0.15)  # min of two: mean 10/2
    # the events of an unfinished avalanche (no row in the avalanches table) are left out
    (av2, ev2), sgl2 = _tables(rng.exponential(10.0, 5), rng.exponential(10.0, 5), one)
    ev2 = pd.concat([ev2, pd.DataFrame([(5, 0, "jam", 510.0)], columns=ev2.columns)])
    assert {r["what"]: r["n"] for r in Independence().compute((av2, ev2), sgl2).table()} == \
        {"orifice 0": 5, "orifice 1": 5, "both": 5}
    dbl, sgl = _tables(rng.exponential(30.0, 400), rng.exponential(30.0, 400), one)
    rows = {r["what"]: r for r in Independence().compute(dbl, sgl).table()}
    assert rows["orifice 0"]["ratio"] == pytest.approx(3.0, rel=0.2)
    assert rows["orifice 0"]["p_ks"] < 1e-6


def test_exit_rate_of_a_poisson_stream():
    from hopperjam.analysis.clogging import exit_rate

    rng = np.random.default_rng(11)
    t = np.cumsum(rng.exponential(0.1, 4000))  # 10 grains/tau
    W, dW, n = exit_rate(t, t_skip=3.0)
    assert abs(W - 10.0) < 3 * dW and 0 < dW < 1.0 and n > 3500


def test_flow_rates_find_the_minimum_of_two_openings():
    """Hand-made rates: W1 = 10 at mu = 0.5, two openings 24 at w = 1, 17 at w = 4, 20 at
    w = 16, one opening of 2 D 26: the shape of the reference (highest at zero separation,
    a minimum, then about twice one opening) is found; flat rates are not called a dip."""
    from hopperjam.analysis.clogging import FlowRates

    def rows(pair):
        out = [dict(D=6.0, w=0.0, n_orifices=1, mu=0.5, W=10.0, dW=0.1),
               dict(D=12.0, w=0.0, n_orifices=1, mu=0.5, W=26.0, dW=0.2)]
        return out + [dict(D=6.0, w=w, n_orifices=2, mu=0.5, W=W, dW=0.2) for w, W in pair]

    f = FlowRates().compute_rows(rows([(1.0, 24.0), (4.0, 17.0), (16.0, 20.0)]))
    (curve,) = f.curves().values()
    assert [c[0] for c in curve] == [0.0, 1.0, 4.0, 16.0]
    assert curve[0][1] == pytest.approx(1.3) and curve[2][1] == pytest.approx(0.85)
    ((_, got, verdict),) = f.report_rows()
    assert verdict.startswith("agrees") and "w = 4 d" in verdict
    f = FlowRates().compute_rows(rows([(1.0, 20.0), (4.0, 20.1), (16.0, 19.9)]))
    ((_, _, verdict),) = f.report_rows()
    assert verdict.startswith("disagrees: no minimum")


def test_never_jams_note_after_five_times_the_longest_expected_avalanche():
    """D = 3 d: one orifice jams after ~10 tau (s0 ~ 40 grains at 4 grains/tau): a note
    after 50 tau of flow without a jam; two orifices after 5 x 10 x that."""
    from hopperjam.stats import expected_avalanche, never_jams_note

    T1 = expected_avalanche(3.0)["duration"]
    assert 9 < T1 < 11
    assert never_jams_note(3.0, 1, 4.9 * T1) is None
    assert "too wide for this hopper to jam" in never_jams_note(3.0, 1, 5.1 * T1)
    assert never_jams_note(3.0, 2, 49 * T1) is None
    assert "two or more orifices" in never_jams_note(3.0, 2, 51 * T1)
