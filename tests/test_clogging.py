"""Clogging statistics: the estimators on synthetic data with known answers (fast), and
the protocol's avalanche statistics on a small hopper (slow)."""
import math

import numpy as np
import pytest

from hopperjam.validate import (avalanche_sizes_for, enhancement, exponential_tail, mean_with_error,
                                s0_fit)


def test_exponential_tail_recovers_scale():
    rng = np.random.default_rng(3)
    s = np.floor(rng.exponential(40.0, size=4000)) + 1  # geometric-like integer sizes, mean ~40.5
    t = exponential_tail(s)
    # memoryless: excesses over the median have the same scale as the whole distribution
    assert abs(t["lam"] - 40.5) < 3 * t["dlam"]
    assert t["ks_p"] > 0.01
    assert abs(t["lam_over_mean"] - 1.0) < 0.1


def test_exponential_tail_rejects_a_narrow_distribution():
    rng = np.random.default_rng(4)
    s = rng.normal(100.0, 5.0, size=2000)
    t = exponential_tail(s)
    assert t["ks_p"] < 1e-6
    assert t["lam_over_mean"] < 0.1


def test_mean_with_error():
    s = np.array([1.0, 2.0, 3.0, 6.0])
    m, e = mean_with_error(s)
    assert m == 3.0
    assert math.isclose(e, np.std(s, ddof=1) / 2.0)


def test_enhancement_ratio_error_and_p():
    """s_m/s0 on seeded exponential sizes: a true ratio of 2 is recovered within 3 of
    its stated errors and is clearly above 1 (small p); a true ratio of 1 is not
    (p not small); the error is the propagated one."""
    rng = np.random.default_rng(7)
    one = rng.exponential(40.0, 400)
    two = 2.0 * rng.exponential(80.0, 300)  # s_m = s/2 has mean 80
    e = enhancement(two, one)
    assert abs(e["ratio"] - 2.0) < 3 * e["err"]
    assert e["z"] > 5 and e["p"] < 1e-6
    same = enhancement(2.0 * rng.exponential(40.0, 300), one)
    assert abs(same["ratio"] - 1.0) < 3 * same["err"] and same["p"] > 1e-3
    # exact propagation on a tiny case: both relative errors 1/2
    e = enhancement([2.0, 6.0], [1.0, 3.0])  # s_m = 1, 3: mean 2 +- 1; s0: 2 +- 1
    assert e["ratio"] == pytest.approx(1.0)
    assert e["err"] == pytest.approx(math.hypot(0.5, 0.5))
    assert math.isnan(enhancement([5.0], [1.0, 2.0])["err"])


def test_s0_fit_exact_and_noisy():
    D = np.array([3.0, 3.5, 4.0, 4.5, 5.0])
    s = 2.0 * np.exp(0.26 * D ** 2)
    f = s0_fit(D, s, 0.05 * s)
    assert math.isclose(f["C"], 0.26, rel_tol=1e-10)
    assert math.isclose(f["A"], 2.0, rel_tol=1e-9)
    # noisy means: the fit's stated error covers the truth (seeded draws)
    rng = np.random.default_rng(5)
    n = 200
    means, errs = [], []
    for mu in s:
        x = rng.exponential(mu, size=n)
        m, e = mean_with_error(x)
        means.append(m)
        errs.append(e)
    f = s0_fit(D, means, errs)
    assert abs(f["C"] - 0.26) < 3 * f["dC"]
    assert f["dC"] < 0.02


@pytest.mark.slow
def test_single_orifice_avalanches_and_two_orifice_unjamming():
    """D = 3 in a 16 d hopper clogs repeatedly with an exponential-looking size
    distribution; with two such orifices 5 d apart, orifices unjam while the other flows
    and the per-orifice avalanche size is larger than the single-orifice one."""
    one = avalanche_sizes_for(3.0, width=16.0, height=12.0, n_avalanches=30, wall_budget=900)
    assert one["sizes"].size >= 10
    m0, e0 = mean_with_error(one["sizes"])
    t = exponential_tail(one["sizes"])
    assert t["ks_p"] > 0.01
    two = avalanche_sizes_for(3.0, n_orifices=2, w=5.0, width=24.0, height=12.0,
                              n_avalanches=5, wall_budget=900)
    assert two["unjams"].sum() > 0
    assert "unjam" in [e[2] for e in two["events"]]
    # s_m = <s>/2 above s0, never skipped: with no avalanche finished in the budget, the
    # unfinished one's exits so far (a lower bound of its size) stand in for it
    s_two = two["sizes"] if two["sizes"].size else np.array([float(two["open"])])
    assert s_two.size and s_two.mean() / 2 > m0 + 2 * e0


def test_avalanche_sizes_for_one_orifice_open():
    """``open_orifices = [0]`` reaches the protocol: on the tiny two-orifice hopper (soft,
    fast contacts) every grain of the avalanches leaves through orifice 0, and without it
    both orifices flow."""
    from hopperjam.engines.cpu import ContactParams

    kw = dict(n_orifices=2, w=3.0, width=14.0, height=9.6, n_avalanches=1, wall_budget=300,
              seed=1, params=ContactParams(kn=2e5, dt=5e-5), ke_fill=1e-5)
    c = avalanche_sizes_for(2.5, open_orifices=[0], **kw)
    assert c["sizes"].size == 1
    assert np.all(c["per_orifice"][:, 0] == c["sizes"]) and np.all(c["per_orifice"][:, 1] == 0)
    both = avalanche_sizes_for(2.5, **kw)
    assert both["per_orifice"][:, 1].sum() > 0
