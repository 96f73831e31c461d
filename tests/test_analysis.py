"""Analysis compute objects on synthetic data with known answers (seeded draws)."""
import math

import numpy as np
import pytest

from hopperjam.analysis import (AnalysisError, AvalancheStats, FlowCorrelation, FlowProfiles,
                                GapDependence, NotComputed, PointData, S0Fit, SizeDistribution,
                                exp_fit, read_profile)

RNG_SEED = 12345


def _point(D, w, n_or, sizes, seed=0):
    return PointData(f"D{D}_n{n_or}_w{w}_s{seed}", D, w, n_or, 0.5, seed,
                     np.asarray(sizes, float))


def test_exp_fit_exact():
    x = np.array([0.0, 1.0, 2.0, 3.0])
    f = exp_fit(x, 2.0 * np.exp(0.3 * x), dy=0.1 * 2.0 * np.exp(0.3 * x))
    assert f["a"] == pytest.approx(2.0, rel=1e-10)
    assert f["b"] == pytest.approx(0.3, rel=1e-10)
    # weighted straight line in ln y with sigma 0.1 at 4 points: var(b) = 0.01 / sum (x - xbar)^2
    assert f["db"] == pytest.approx(0.1 / math.sqrt(5.0), rel=1e-6)
    with pytest.raises(AnalysisError):
        exp_fit([1.0], [1.0])


def test_avalanche_stats_and_guard():
    st = AvalancheStats()
    with pytest.raises(NotComputed):
        st.rows
    sizes = [10, 20, 30, 40]
    st.compute([_point(3.0, 5.0, 2, sizes[:2], seed=0), _point(3.0, 5.0, 2, sizes[2:], seed=1)])
    (r,) = st.rows  # the two seeds pooled
    assert r["n"] == 4 and r["seeds"] == 2
    assert r["mean_s"] == 25.0 and r["s_m"] == 12.5
    assert r["se_s"] == pytest.approx(np.std(sizes, ddof=1) / 2.0)
    assert r["se_s_m"] == pytest.approx(r["se_s"] / 2)
    assert st.plot().get_xlabel() == "w [d]"


def test_s0_fit_recovers_exponential_squared_law():
    """s0 = A exp(C D^2) with the paper's C = 0.26, exponential avalanche sizes drawn
    with that mean: the fit recovers C within 3 of its own standard errors."""
    rng = np.random.default_rng(RNG_SEED)
    A, C = 0.5, 0.26
    Ds = [3.0, 3.5, 4.0, 4.5, 5.0]
    pts = [_point(D, 0.0, 1, rng.exponential(A * math.exp(C * D * D), 300)) for D in Ds]
    fit = S0Fit().compute(AvalancheStats().compute(pts))
    f = fit.fit
    assert 0 < f["dC"] < 0.02
    assert abs(f["C"] - C) < 3 * f["dC"]
    assert abs(math.log(f["A"] / A)) < 3 * f["dA"] / f["A"]
    # s0 at a measured D is the measured mean; elsewhere the fit
    assert fit.s0(4.0)[0] == pytest.approx(pts[2].sizes.mean())
    v, e = fit.s0(3.25)
    assert v == pytest.approx(f["A"] * math.exp(f["C"] * 3.25 ** 2)) and e > 0
    assert fit.plot().get_yscale() == "log"


def test_size_distribution_tail():
    rng = np.random.default_rng(RNG_SEED)
    # exponential sizes: the tail of s/<s> has lam = 1
    d = SizeDistribution(x_min=1.0).compute({"a": rng.exponential(40.0, 2000),
                                            "b": rng.exponential(400.0, 2000)})
    p = d.pooled
    assert p["n"] == 4000
    assert abs(p["lam"] - 1.0) < 3 * p["d_lam"]
    # uniform sizes on [0, 2<s>]: s/<s> ~ U(0, 2), excess above 1 is U(0, 1), lam = 1/2
    u = SizeDistribution(x_min=1.0).compute({"u": rng.uniform(0, 200.0, 4000)})
    assert abs(u.pooled["lam"] - 0.5) < 3 * u.pooled["d_lam"]
    assert d.plot() is not None


def test_gap_dependence_ratio_and_errors():
    s0pts = [_point(3.0, 0.0, 1, [10.0, 30.0])]  # s0 = 20 +- 10
    two = [_point(3.0, 5.0, 2, [100.0, 140.0]), _point(3.0, 20.0, 2, [40.0, 44.0])]
    st = AvalancheStats().compute(s0pts + two)
    g = GapDependence().compute(st, S0Fit().compute(st))
    r5, r20 = g.rows
    assert r5["s_m"] == 60.0 and r5["ratio"] == pytest.approx(3.0)
    rel = math.hypot(10.0 / 60.0, 10.0 / 20.0)  # se(s_m) = 20/2 = 10; se(s0) = 10
    assert r5["se_ratio"] == pytest.approx(3.0 * rel)
    assert r20["ratio"] == pytest.approx(21.0 / 20.0)
    ax = g.plot(which="ratio")
    assert "s_0" in ax.get_ylabel()


def test_stats_and_gap_split_s_m_into_grains_per_jam_and_jams():
    """AvalancheStats' g, k (analysis.core.jam_split) over the pooled fills, by hand: fill
    0 has avalanches of 100 and 140 grains with 1 and 0 unjams, fill 1 one of 60 with
    2 (on orifices 0 and 1): J = 3 x 2 + 3 = 9 jams, g = 300/9, k = 9/6, and s_m = g k;
    gap.csv's g/s0 times k is s_m/s0. Without the unjams of a fill: nan, the rest kept;
    one orifice: g = <s>, k = 1."""
    s0pts = [_point(3.0, 0.0, 1, [10.0, 30.0])]
    s0pts[0].unjams = np.zeros((2, 1))
    a, b = _point(3.0, 5.0, 2, [100.0, 140.0], seed=0), _point(3.0, 5.0, 2, [60.0], seed=1)
    a.unjams, b.unjams = np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[1.0, 1.0]])
    st = AvalancheStats().compute(s0pts + [a, b])
    one, two = st.rows
    assert one["g"] == 20.0 and one["k"] == 1.0 and one["u_frac"] == 0.0
    assert two["g"] == pytest.approx(300.0 / 9.0) and two["k"] == pytest.approx(1.5)
    assert two["g_err"] == pytest.approx(300.0 / 9.0 / 3.0) and two["u_frac"] == pytest.approx(3 / 9)
    assert two["g"] * two["k"] == pytest.approx(two["s_m"])
    (gr,) = GapDependence().compute(st, S0Fit().compute(st)).rows
    assert gr["g_ratio"] == pytest.approx(300.0 / 9.0 / 20.0) and gr["k"] == two["k"]
    assert gr["g_ratio"] * gr["k"] == pytest.approx(gr["ratio"])
    rel = math.hypot(1.0 / 3.0, 10.0 / 20.0)  # g_err/g = 1/sqrt(J); se(s0)/s0
    assert gr["se_g_ratio"] == pytest.approx(gr["g_ratio"] * rel)
    b.unjams = None
    (_, two) = AvalancheStats().compute(s0pts + [a, b]).rows
    assert math.isnan(two["g"]) and math.isnan(two["k"]) and two["s_m"] == 50.0


def _write_profile(path, D, u0=2.0, lu=20.0, T0=50.0, lT=15.0, v0=3.0, lv=3.0, xmax=40,
                   v_err_rel=0.01):
    x = np.arange(0.0, xmax + 0.5, 1.0)
    rows = ["# D = %g" % D, "# band_center = 4.0", "# band_height = 3.0", "# bin_width = 1.0",
            "# flowing_time = 100.0", "# n_blocks = 10", "x,n,v,v_err,u,u_err,T,T_err"]
    for xi in x:
        v, u, T = v0 * math.exp(-xi / lv), u0 * math.exp(-xi / lu), T0 * math.exp(-xi / lT)
        rows.append(f"{xi},{100},{v},{v_err_rel * v},{u},{0.01 * u},{T},{0.01 * T}")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_profile_reader(tmp_path):
    p = read_profile(_write_profile(tmp_path / "p.csv", 3.0))
    assert p.D == 3.0 and p.meta["n_blocks"] == 10
    assert p.at("u", 10.0) == pytest.approx(2.0 * math.exp(-0.5), rel=1e-12)
    assert p.at("u", 10.5) == pytest.approx(0.5 * (p.at("u", 10) + p.at("u", 11)))
    assert math.isnan(p.at("u", 41.0))
    bad = tmp_path / "bad.csv"
    bad.write_text("# D = 3\nx,n\n0,1\n")
    with pytest.raises(AnalysisError, match="band_center"):
        read_profile(bad)
    fp = FlowProfiles(x_ratio=45.0).compute([p])
    (row,) = fp.table()
    assert row["x_ratio"] == 40.0  # the profile ends at 40 d
    assert row["u_over_v"] == pytest.approx(2.0 / 3.0 * math.exp(-40 / 20 + 40 / 3), rel=1e-9)
    # 1 % errors on u and v: resolved, and 1.41 % on the ratio
    assert row["v_resolved"] and row["u_over_v_err"] == pytest.approx(
        row["u_over_v"] * math.sqrt(2) * 0.01, rel=1e-6)
    assert fp.plot(quantity="T").get_ylabel() == "T [mg/d]"


def test_velocity_ratio_bound_where_v_is_noise(tmp_path):
    """Far from the orifice v falls into its noise: u/v is then reported as the lower
    bound u / (v + 2 v_err), in the analysis table, the report text and the plot."""
    from hopperjam.analysis.core import format_ratio, velocity_ratio
    from hopperjam.analysis.report import _uv

    r = velocity_ratio(1.0, 0.1, 0.01, 0.01)  # v = 1 se: not resolved
    assert not r["resolved"] and r["lower"] == pytest.approx(1.0 / 0.03)
    assert r["ratio"] == pytest.approx(100.0)
    assert format_ratio(dict(r, v=0.01, v_err=0.01)) == ("> 33.3 (v = 0.01 +- 0.01 d/tau, "
                                                          "not resolved from 0)")
    r = velocity_ratio(1.0, 0.1, 0.1, 0.01)  # v = 10 se
    assert r["resolved"] and r["err"] == pytest.approx(10.0 * math.hypot(0.1, 0.1))
    assert format_ratio(r) == "10 +- 1.4"
    assert not velocity_ratio(1.0, 0.1, -0.05, 0.01)["resolved"]
    assert math.isnan(velocity_ratio(1.0, 0.1, -0.05, 0.01)["lower"])  # v + 2 se < 0
    nan_err = velocity_ratio(1.0, math.nan, 0.1, math.nan)  # one block: no errors
    assert nan_err["resolved"] and format_ratio(nan_err) == "10"
    # a profile whose v errors are 100 %: v = 1 se everywhere
    fp = FlowProfiles(x_ratio=30.0).compute([read_profile(_write_profile(
        tmp_path / "p.csv", 3.0, v_err_rel=1.0))])
    (row,) = fp.table()
    assert not row["v_resolved"]
    assert row["u_over_v_min"] == pytest.approx(row["u_over_v"] / 3.0, rel=1e-9)
    assert _uv(row).startswith(f"u/v > {row['u_over_v'] / 3:.3g} (v = ")
    assert len(fp.plot(quantity="u/v").lines[0].get_xdata()) == 0  # nothing resolved


def test_flow_correlation_recovers_exponential(tmp_path):
    """s_m(w) = s0 exp(b u(w)) with u from a synthetic profile and b = 1.5 tau/d;
    two orifices, exponential sizes of mean 2 s_m: the fit of s_m against u(w) (at
    x = w) recovers b, the intercept is s0, and the collapse fit in u/u(0) has slope
    b u(0)."""
    rng = np.random.default_rng(RNG_SEED)
    D, s0, b, u0 = 3.0, 20.0, 1.5, 2.0
    prof = read_profile(_write_profile(tmp_path / "p.csv", D, u0=u0))
    pts = [_point(D, 0.0, 1, rng.exponential(s0, 4000))]
    ws = [12.0, 16.0, 20.0, 25.0, 30.0, 35.0]
    for w in ws:
        s_m = s0 * math.exp(b * prof.at("u", w))
        pts.append(_point(D, w, 2, rng.exponential(2 * s_m, 1500)))
    pts.append(_point(D, 5.0, 2, rng.exponential(1e4, 10)))  # w < w_min: left out
    st = AvalancheStats().compute(pts)
    g = GapDependence().compute(st, S0Fit().compute(st))
    fc = FlowCorrelation(at="w", w_min=10.0).compute(g, FlowProfiles().compute([prof]))
    assert [r["w"] for r in fc.table()] == ws
    f = fc.fits[("u", D)]
    assert abs(f["b"] - b) < 3 * f["db"]
    assert abs(f["a"] - s0) < 3 * f["da"]
    c = fc.fits[("u_norm", None)]
    assert abs(c["b"] - b * u0) < 3 * c["db"]
    # the other conventions read the profile further out
    fe = FlowCorrelation(at="center", w_min=10.0).compute(g, FlowProfiles().compute([prof]))
    assert fe.table()[0]["x"] == 12.0 + D
    for q in ("u", "T", "u_norm", "T_norm"):
        assert fc.plot(which=q) is not None
    with pytest.raises(AnalysisError):
        FlowCorrelation(at="middle")


def test_figures_and_report(tmp_path):
    """The figures (PNG and PDF, the paper's panels) and the report's comparison table
    from a synthetic study with s0 = 0.5 exp(0.26 D^2) and profiles."""
    from hopperjam.analysis.report import Results, comparison, make_figures, write_report

    rng = np.random.default_rng(RNG_SEED)
    pts, profs = [], []
    for D in (3.0, 3.5):
        s0 = 0.5 * math.exp(0.26 * D * D)
        pts.append(_point(D, 0.0, 1, rng.exponential(s0, 200)))
        profs.append(read_profile(_write_profile(tmp_path / f"p{D}.csv", D, xmax=45)))
        for w in (2.5, 12.0, 18.0, 25.0):
            pts.append(_point(D, w, 2, rng.exponential(2 * s0 * (1 + 20 / w), 100)))
    st = AvalancheStats().compute(pts)
    s0f = S0Fit().compute(st)
    gap = GapDependence().compute(st, s0f)
    fp = FlowProfiles().compute(profs)
    res = Results(tmp_path, {"collapse_w_min": 20.0}, st, s0f, SizeDistribution().compute(st),
                  gap, fp, FlowCorrelation(w_min=10.0).compute(gap, fp))
    figs = make_figures(res, tmp_path / "figures")
    names = sorted(p.name for p in figs)
    assert names == sorted(f"{n}.{e}" for n in ("fig2", "fig3", "fig4", "sizes")
                           for e in ("png", "pdf"))
    assert all(p.stat().st_size > 1000 for p in figs)
    rows = comparison(res)
    assert rows[0][0].startswith("s0 ~ exp(0.26 D^2)")
    assert f"{s0f.fit['C']:.3f}" in rows[0][1]
    small = [r for r in rows if "order of magnitude" in r[0]][0]
    assert "at w = 2.5 d" in small[1] and small[2].startswith("agrees (above 1, one-sided p")
    collapse = [r for r in rows if r[0].startswith("collapse")][0]
    assert "w = 25: chi2/dof" in collapse[1]
    rep = write_report(res, figs).read_text()
    assert "| the paper says | we get | verdict |" in rep and "figures/fig4.png" in rep
    assert "within 2 standard errors of the paper's value and its relative error is below " \
           "30 %" in rep
    # two gaps above fit_w_min only: no Fig. 4, a sentence instead (and an old one removed)
    few = [p for p in pts if p.w != 18.0]
    st2 = AvalancheStats().compute(few)
    gap2 = GapDependence().compute(st2, S0Fit().compute(st2))
    res2 = Results(tmp_path, {"collapse_w_min": 20.0, "fit_w_min": 10.0}, st2, S0Fit().compute(st2),
                   SizeDistribution().compute(st2), gap2, fp,
                   FlowCorrelation(w_min=10.0).compute(gap2, fp))
    figs2 = make_figures(res2, tmp_path / "figures")
    assert not any(p.stem == "fig4" for p in figs2)
    assert not (tmp_path / "figures" / "fig4.png").exists()
    rep2 = write_report(res2, figs2).read_text()
    assert "Fig. 4 (s_m against u(w) and T(w)) is not drawn: gaps above fit_w_min with a " \
           "profile (D = 3 d: 2, D = 3.5 d: 2): fewer than 3" in rep2
    fig4_row = [r for r in comparison(res2) if "Fig. 4c, d" in r[0]][0]
    assert fig4_row[2].startswith("not measured")


def test_verdict_rule():
    """'agrees' only within 2 se and below 30 % relative error; imprecise measurements say
    so with their relative error; a precise one further off says how far; one-sided tests
    at p < 0.01."""
    from hopperjam.analysis.core import agreement, one_sided

    assert agreement(0.25, 0.02, 0.26)[0] == "agrees"
    v, det = agreement(0.186, 0.116, 0.26)  # issue 41's C: 62 % relative error
    assert v == "not measured precisely enough" and det == "relative error 62 %"
    v, det = agreement(0.40, 0.03, 0.26)
    assert v == "disagrees" and det.startswith("4.7 se")
    assert agreement(0.30, 0.05, 0.26)[0] == "agrees"  # 0.8 se, 17 %
    assert agreement(150.0, 30.0, 100.0, tol=0.5)[0] == "agrees"  # "about 100"
    assert agreement(float("nan"), 1.0, 1.0)[0] == "not measured"
    assert one_sided(1.91, 0.17, 1.0)[0] == "shown"
    v, p = one_sided(2.39, 1.36, 1.0)  # issue 41's seed-1 w = 2.5 d point
    assert v == "not measured precisely enough" and 0.1 < p < 0.2
    assert one_sided(0.40, 0.22, 1.0)[0] == "the opposite shown"
    assert one_sided(1.0, 0.0, 1.0)[0] == "not measured precisely enough"


def test_unfinished_avalanche_columns():
    p = _point(3.0, 2.5, 2, [10.0, 20.0, 30.0])
    p.open_size = 140
    (r,) = AvalancheStats().compute([p]).rows
    assert r["open_s"] == 140 and r["mean_s"] == 20.0
    # exponential sizes, one right-censored at 140: MLE mean = (sum + 140) / n_complete
    assert r["mean_s_cens"] == pytest.approx((60.0 + 140.0) / 3)
    assert r["open_matters"]  # 140/3 over the se 5.8: <s> and <s>c differ beyond it
    # two fills of one point: open_s is what both left unfinished, the sum that <s>c uses
    q = _point(3.0, 2.5, 2, [40.0], seed=1)
    q.open_size = 60
    (r,) = AvalancheStats().compute([p, q]).rows
    assert r["open_s"] == 200 and r["n"] == 4
    from hopperjam.analysis.core import censored_interval
    assert (r["ci_lo"], r["ci_hi"]) == censored_interval([10.0, 20.0, 30.0, 40.0], 200)
    assert r["ci_lo"] < r["mean_s_cens"] < r["ci_hi"]
    assert r["mean_s_cens"] == pytest.approx((100.0 + 200.0) / 4)


def test_open_matters():
    from hopperjam.analysis.core import open_matters

    assert open_matters(200, 21.0, 8000) and not open_matters(200, 21.0, 4000)
    assert not open_matters(5, 3.0, 0) and not open_matters(1, math.nan, 0)
    assert open_matters(1, math.nan, 10)  # one finished avalanche: no se to compare


def test_budget_bias_against_simulated_fills():
    """Exponential sizes, one avalanche after another, in fills whose budget is lam mean
    sizes of exits (20000 fills, those with a finished avalanche kept): <s> of the
    finished ones averages budget_bias(lam) (analytic: 1 - lam e^-lam/(1 - e^-lam)),
    and (sum + open)/n (censored_mean) lies above the mean, so the two bracket it;
    the figures docs/conventions.md quotes."""
    from hopperjam.analysis.core import budget_bias, censored_mean

    assert (round(budget_bias(3), 2), round(budget_bias(5), 3)) == (0.84, 0.966)
    assert 1 - budget_bias(10) < 1e-3
    rng = np.random.default_rng(5)
    for lam in (3.0, 10.0):
        s = rng.exponential(1.0, (20000, int(3 * lam) + 30))
        ends = np.cumsum(s, axis=1)
        assert (ends[:, -1] > lam).all()  # every fill's budget ends inside the draws
        done = ends <= lam
        n = done.sum(axis=1)
        keep = n >= 1
        total = np.where(done, s, 0.0).sum(axis=1)[keep]
        plain = total / n[keep]
        assert abs(plain.mean() - budget_bias(lam)) < 4 * plain.std() / np.sqrt(plain.size)
        cens = np.array([censored_mean(np.where(d, x, 0.0)[d], lam - t)
                         for d, x, t in zip(done[keep][:2000], s[keep][:2000], total[:2000])])
        assert cens.mean() > 1.05 and plain.mean() < 1.01


def test_jam_split():
    """s_m = g k exactly; one orifice (no unjams): g = <s>, k = 1; a hand example:
    avalanches of 30 and 10 grains through two orifices with 3 and 1 unjams hold
    (2 + 3) + (2 + 1) = 8 jams: g = 40/8, k = 8/4."""
    from hopperjam.analysis.core import jam_split

    j = jam_split([30, 10], [[2, 1], [0, 1]], 2)
    assert (j["g"], j["k"], j["jams"], j["u_frac"]) == (5.0, 2.0, 8, 0.5)
    assert j["g_err"] == pytest.approx(5.0 / math.sqrt(8))
    assert j["g"] * j["k"] == pytest.approx(np.mean([30, 10]) / 2)
    one = jam_split([4, 6, 11], np.zeros((3, 1)), 1)
    assert (one["g"], one["k"]) == (7.0, 1.0)
    with pytest.raises(ValueError, match="0 avalanches"):
        jam_split([], np.zeros((0, 2)), 2)


def test_censored_interval_covers_the_mean():
    """Exponential sizes of mean 1, one avalanche after another, fills whose budget is
    lam mean sizes of exits: censored_interval of the finished sizes and the open
    exits covers the mean in as many of 20000 fills as the Poisson count of ends says
    (Garwood's interval: at least 95 %, below 99 %); for one avalanche seen and one
    unfinished, the chi-square values by hand."""
    from scipy.stats import chi2, poisson

    from hopperjam.analysis.core import censored_interval

    def covers(sizes, open_):
        lo, hi = censored_interval(sizes, open_)
        return lo <= 1.0 <= hi

    rng = np.random.default_rng(7)
    for lam in (2.0, 6.0, 25.0):
        s = rng.exponential(1.0, (20000, int(3 * lam) + 30))
        ends = np.cumsum(s, axis=1)
        assert (ends[:, -1] > lam).all()
        done = ends <= lam
        n = done.sum(axis=1)
        # each fill's budget is lam exits, so its interval depends on its n alone:
        # computed once per n, from the first fill with that n
        first = {int(k): i for i, k in reversed(list(enumerate(n)))}
        ok = {k: covers(s[i][done[i]], lam - s[i][done[i]].sum()) for k, i in first.items()}
        cover = np.mean([ok[int(k)] for k in n])
        # the exact coverage: the Poisson(lam) probability of the counts it covers
        ks = np.arange(int(lam * 4) + 40)
        exact = sum(poisson.pmf(k, lam) for k in ks
                    if covers(np.full(k, lam / (k + 1)), lam / (k + 1)))
        assert exact >= 0.95 and exact < 0.99, (lam, exact)
        assert abs(cover - exact) < 4 * math.sqrt(exact * (1 - exact) / n.size), (lam, cover)
    lo, hi = censored_interval([30.0], 10.0)
    assert lo == pytest.approx(80.0 / chi2.ppf(0.975, 4))
    assert hi == pytest.approx(80.0 / chi2.ppf(0.025, 2))
    assert censored_interval([], 50.0)[1] == math.inf
    with pytest.raises(ValueError, match="conf = 1.5"):
        censored_interval([1.0], 0.0, conf=1.5)


@pytest.mark.parametrize("point_json, db, why", [
    ('{"D": 3}', None, "point.json: not a point.json that study run writes (no 'key')"),
    ("not json", None, "point.json: not a point.json that study run writes (Expecting value"),
    ('{"key": "p", "D": 3, "w": 0, "n_orifices": 1, "mu": 0.5, "seed": 0}', b"garbage",
     "results.sqlite: not a results database (file is not a database)"),
])
def test_damaged_point_folder_is_one_line(tmp_path, capsys, point_json, db, why):
    """`hopperjam analyze` / `figures` of a study folder with a damaged point (its
    point.json, or a results.sqlite that is not a database): one line naming the file,
    exit 2, no traceback."""
    from hopperjam import cli

    pdir = tmp_path / "points" / "p"
    pdir.mkdir(parents=True)
    (pdir / "point.json").write_text(point_json)
    if db is not None:
        (pdir / "results.sqlite").write_bytes(db * 200)
    for cmd in ("analyze", "figures"):
        assert cli.main([cmd, str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"hopperjam: error: {pdir}/{why}") and err.count("\n") == 1


def test_analyze_a_missing_or_plain_folder_is_one_line(tmp_path, capsys):
    """`hopperjam analyze` / `figures` of a path that does not exist says so, and of a
    folder without points/ that it is not a study folder: one line, exit 2."""
    from hopperjam import cli

    for path, why in ((tmp_path / "nope", "no such folder"),
                      (tmp_path, "not a study folder (no points/)")):
        for cmd in ("analyze", "figures"):
            assert cli.main([cmd, str(path)]) == 2
            err = capsys.readouterr().err
            assert err == f"hopperjam: error: {path}: {why}\n"
    assert not (tmp_path / "nope").exists()


def _study_point(root, sizes, seed=0, D=2.5, w=0.0, unjams=None, open_exits=0):
    """A point folder of a study at D (point.json; 2.5 d), one orifice (two with
    ``unjams``, each avalanche's unjams per orifice), in the tiny hopper, with ``sizes``
    stored as its avalanches and ``open_exits`` exits of an unfinished one after them;
    returns (its folder, its config text)."""
    import json

    from hopperjam.store import Store
    from tiny import tiny_hopper

    n_or = 1 if unjams is None else len(unjams[0])
    unjams = [[0]] * len(sizes) if unjams is None else unjams
    pdir = root / "points" / f"D{D:g}_n{n_or}_w{w:g}_mu0.5_s{seed}"
    pdir.mkdir(parents=True)
    cfg = tiny_hopper()
    (pdir / "config.toml").write_text(cfg)
    (pdir / "point.json").write_text(json.dumps(dict(key=pdir.name, D=D, w=w, n_orifices=n_or,
                                                     mu=0.5, seed=seed)))
    with Store(pdir / "results.sqlite") as st:
        rid = st.new_run("discharge", cfg, seed, "test")
        st.commit(rid, avalanches=[dict(idx=i, size=int(s), size_per_orifice=[int(s)] * n_or,
                                        unjams_per_orifice=u, start_time=0.0, end_time=1.0,
                                        duration=1.0, steps=1)
                                   for i, (s, u) in enumerate(zip(sizes, unjams))],
                  exits=[(len(sizes), 0, 2.0)] * open_exits)
    return pdir, cfg


def test_study_figures_draw_the_point_with_the_most_unjams(tmp_path):
    """`hopperjam figures` adds timeline.{png,pdf}: the run of the two-orifice point at
    the smallest D with the most unjams per avalanche (analysis.timeline), read from
    its results database without writing to it."""
    from hopperjam.analysis.report import analyze, make_figures
    from hopperjam.analysis.timeline import study_timeline_point

    _study_point(tmp_path, [10, 20, 30], seed=0)
    _study_point(tmp_path, [100, 140], seed=0, w=5.0, unjams=[[1, 0], [0, 0]], open_exits=3)
    best, _ = _study_point(tmp_path, [100, 140], seed=0, w=10.0, unjams=[[1, 0], [1, 1]],
                           open_exits=4)
    _study_point(tmp_path, [100, 140], seed=0, D=3.0, w=5.0, unjams=[[2, 2], [2, 2]])
    assert study_timeline_point(tmp_path) == best  # the smallest D first, then unjams
    before = (best / "results.sqlite").stat().st_mtime_ns
    figs = make_figures(analyze(tmp_path))
    assert {p.name for p in figs} >= {"timeline.png", "timeline.pdf"}
    assert (best / "results.sqlite").stat().st_mtime_ns == before
    assert study_timeline_point(tmp_path / "points") is None  # not a study folder


def test_analysis_reads_the_unjams_from_the_store(tmp_path):
    """The study analysis reads each avalanche's unjams from the points' results
    databases: points.csv and gap.csv carry the jam split, the tables print g/s0 and k
    (one orifice: 10, 20, 30 grains, s0 = 20; two: 100 and 140 grains with 1 and 2
    unjams, J = 7, g = 240/7, k = 7/4), and the exits of the avalanche left unfinished
    (studies.read_point: 9 after the two-orifice point's last) are its open_s. The
    report's comparison gives the paper's mechanism a row: 3 of the 7 jams reopened."""
    import csv

    from hopperjam.analysis.report import analyze, comparison, tables_text

    _study_point(tmp_path, [10, 20, 30], seed=0)
    _study_point(tmp_path, [100, 140], seed=0, w=5.0, unjams=[[1, 0], [1, 1]], open_exits=9)
    res = analyze(tmp_path)
    rows = {int(r["n_orifices"]): r for r in
            csv.DictReader(open(tmp_path / "analysis" / "points.csv"))}
    assert float(rows[1]["g"]) == 20.0 and float(rows[1]["k"]) == 1.0
    assert float(rows[2]["g"]) == pytest.approx(240 / 7) and float(rows[2]["k"]) == 1.75
    assert (rows[1]["open_s"], rows[2]["open_s"]) == ("0", "9")
    (gap,) = csv.DictReader(open(tmp_path / "analysis" / "gap.csv"))
    assert float(gap["g_ratio"]) == pytest.approx(240 / 7 / 20) and float(gap["k"]) == 1.75
    text = tables_text(res)
    (line,) = [ln for ln in text.splitlines()  # the s_m(w) table's row (10 columns)
               if ln.split()[:2] == ["2.5", "5"] and len(ln.split()) == 10]
    assert line.split()[-3:] == [f"{240 / 7 / 20:.2f}", f"{res.gap.rows[0]['se_g_ratio']:.2f}",
                                 "1.75"]
    (row,) = [r for r in comparison(res) if r[0].startswith("a jammed orifice unjams")]
    assert row[1] == (f"at w = 5 d, s_m/s0 = (g/s0) k: D = 2.5 d: 43 % of orifice jams "
                      f"reopened, k = 1.75 jams per orifice per avalanche, g/s0 = 1.71 +- "
                      f"{res.gap.rows[0]['se_g_ratio']:.2f}") and row[2] == "unjams seen (k > 1)"
    other = tmp_path / "none"  # no unjam at all
    _study_point(other, [10, 20, 30], seed=0)
    _study_point(other, [40, 60], seed=0, w=5.0, unjams=[[0, 0], [0, 0]])
    (row,) = [r for r in comparison(analyze(other)) if r[0].startswith("a jammed orifice")]
    assert "0 % of orifice jams reopened, k = 1.00" in row[1] and row[2] == "no unjam recorded"


def test_report_notes_avalanches_larger_than_the_hopper(tmp_path):
    """A point whose mean avalanche exceeds its hopper's contents (the fill's grains,
    from the point's config.toml) gets a note in the analysis: the hopper may be too
    small for its D. The points table carries the contents."""
    from hopperjam.analysis.report import analyze
    from hopperjam.config import loads_config
    from hopperjam.store import Store

    pdir, cfg = _study_point(tmp_path, [200, 300, 400])
    grains = loads_config(cfg).fill_grains()
    assert 100 < grains < 140  # the tiny hopper: about 120 grains
    r = analyze(tmp_path)
    assert r.stats.rows[0]["grains"] == grains
    (note,) = [n for n in r.notes if n.startswith("mean avalanche larger")]
    assert note.endswith(f"2.5/0/1 (<s> = 300 > {grains} grains)")
    # sizes below the contents: no such note
    with Store(pdir / "results.sqlite") as st:
        st.db.execute("UPDATE avalanches SET size = 10")
        st.db.commit()
    assert not [n for n in analyze(tmp_path).notes if n.startswith("mean avalanche larger")]


def test_fill_spread_counts_fills():
    """<s>'s standard error counted over fills (seeds) rather than avalanches, and the
    test of the fills agreeing, on draws with known structure."""
    from hopperjam.analysis.core import fill_spread, mean_with_error

    rng = np.random.default_rng(RNG_SEED)
    # fills of equal n: the pooled mean's error over fills is std(fill means) / sqrt(F)
    gs = [rng.exponential(100.0, 20) for _ in range(5)]
    r = fill_spread(gs + [np.zeros(0)])  # a fill without sizes does not count
    assert r["fills"] == 5
    assert r["se"] == pytest.approx(np.std([g.mean() for g in gs], ddof=1) / math.sqrt(5),
                                    rel=1e-12)
    # independent exponential sizes in 60 fills of 10-39: both errors estimate the same
    # thing, and the fills agree (over 2000 such sets the ratio was 0.99 +- 0.09, about
    # 1/sqrt(2 * 59), and p < 0.05 in 3.8 % of them)
    gs = [rng.exponential(100.0, int(k)) for k in rng.integers(10, 40, 60)]
    r = fill_spread(gs)
    se = mean_with_error(np.concatenate(gs))[1]
    assert 0.8 < r["se"] / se < 1.2 and r["p"] > 0.05
    # fills with their own means, 300 and 700: over avalanches the error is about
    # 574 / sqrt(200) = 41, over fills about std(300, 700, 300, 700) / 2 = 115
    gs = [rng.exponential(m, 50) for m in (300.0, 700.0, 300.0, 700.0)]
    r = fill_spread(gs)
    se = mean_with_error(np.concatenate(gs))[1]
    assert r["p"] < 1e-3 and r["se"] > 1.5 * se
    # one fill, or sizes all equal: nothing to say
    one = fill_spread([gs[0], []])
    assert one["fills"] == 1 and math.isnan(one["se"]) and math.isnan(one["p"])
    assert math.isnan(fill_spread([[5.0, 5.0], [5.0]])["p"])


def test_stats_and_report_note_fills_that_disagree(tmp_path):
    """AvalancheStats carries se_fills and p_fills where seeds are pooled, and the
    analysis notes a point whose fills differ beyond sampling."""
    from hopperjam.analysis.report import analyze

    p0 = _point(3.0, 0.0, 1, [10, 20, 30], seed=0)
    (r,) = AvalancheStats().compute([p0]).rows
    assert math.isnan(r["se_fills"]) and math.isnan(r["p_fills"])
    _study_point(tmp_path, range(10, 20), seed=0)
    _study_point(tmp_path, range(100, 110), seed=1)
    res = analyze(tmp_path)
    (r,) = res.stats.rows
    assert r["seeds"] == 2 and r["n"] == 20 and r["p_fills"] < 1e-3
    # two fills of 10: std(14.5, 104.5) / sqrt(2) = 45
    assert r["se_fills"] == pytest.approx(45.0)
    (note,) = [n for n in res.notes if n.startswith("fills differ")]
    assert note.endswith(f"2.5/0/1 (2 fills, p = {r['p_fills']:.2g}; se {r['se_s']:.3g} over "
                         "avalanches, 45 over fills)")
    assert "se_fills" in (tmp_path / "analysis" / "points.csv").read_text().splitlines()[0]
    # fills that agree: no note
    other = tmp_path / "b"
    _study_point(other, range(10, 20), seed=0)
    _study_point(other, range(11, 21), seed=1)
    assert not [n for n in analyze(other).notes if n.startswith("fills differ")]


def test_format_mean():
    from hopperjam.analysis.core import format_mean

    assert format_mean(12.345, 1.5) == "12.3 +- 1.5"
    assert format_mean(12.345, float("nan"), ".2f") == "12.35"  # one value: no error
    assert format_mean(float("nan"), float("nan")) == "-"  # none


def test_s0_fit_with_errors_over_fills(tmp_path):
    """S0Fit(errors="fills") takes, at a point whose fills disagree, the larger of the
    two standard errors; the report gives that fit beside the usual one."""
    from hopperjam.analysis.report import analyze, comparison, tables_text

    rng = np.random.default_rng(RNG_SEED)
    for D, means in ((3.0, (20.0, 20.0)), (3.5, (60.0, 60.0)), (4.0, (150.0, 450.0))):
        for seed, m in enumerate(means):
            _study_point(tmp_path, np.maximum(1, rng.exponential(m, 40).round()), seed, D)
    res = analyze(tmp_path)
    rows = {r["D"]: r for r in res.stats.rows}
    assert rows[4.0]["p_fills"] < 0.05 and rows[3.0]["p_fills"] > 0.05
    assert rows[4.0]["se_fills"] > rows[4.0]["se_s"]
    alt = {r["D"]: r["se_s0"] for r in res.s0_fills._rows}
    assert alt[4.0] == rows[4.0]["se_fills"] and alt[3.0] == rows[3.0]["se_s"]
    assert res.s0_fills.fit["dC"] > res.s0.fit["dC"]
    g = res.s0_fills.fit
    assert f"C = {g['C']:.3f} +- {g['dC']:.3f} 1/d^2" in tables_text(res)
    assert "with the errors counted over fills" in comparison(res)[0][1]
    # fills that agree everywhere: no second fit
    other = tmp_path / "agree"
    for D in (3.0, 4.0):
        for seed in (0, 1):
            _study_point(other, range(int(10 * D), int(10 * D) + 10), seed, D)
    assert analyze(other).s0_fills is None
    with pytest.raises(AnalysisError, match="errors = 'seeds'"):
        S0Fit(errors="seeds")


def test_size_tail_is_compared_with_exponential_sizes_of_the_same_counts():
    """Each point normalized by its own mean pulls the tail in when it has few avalanches:
    exponential sizes, 2 per point, give lam = 0.5, not 1; lam_exp says so, and the
    measured lam agrees with it."""
    rng = np.random.default_rng(RNG_SEED)
    sd = SizeDistribution().compute({i: rng.exponential(10.0, 2) for i in range(2000)})
    p = sd.pooled
    assert p["lam_exp"] == pytest.approx(0.5, abs=0.02)
    assert abs(p["lam"] - p["lam_exp"]) < 2 * p["d_lam"]
    big = SizeDistribution().compute({0: rng.exponential(10.0, 4000)}).pooled
    assert big["lam_exp"] == pytest.approx(1.0, abs=0.01)


def test_the_report_reads_the_analysis_settings_of_a_copied_spec(tmp_path):
    """STUDY/study.toml is a copy whose ``base`` names a file beside the original spec
    (``../quick.toml`` of a preset): the [analysis] table is still the report's (it fell
    back to the defaults silently: fit_w_min 10 instead of the preset's 4)."""
    from hopperjam.analysis.report import _settings

    (tmp_path / "study.toml").write_text(
        'base = "../nowhere.toml"\n\n[[series]]\nname = "s"\nD = [3.0]\n\n'
        '[analysis]\nfit_w_min = 4.0\ntail_x_min = 0.5\n')
    st, note = _settings(tmp_path)
    assert note is None
    assert st["fit_w_min"] == 4.0 and st["tail_x_min"] == 0.5
    (tmp_path / "study.toml").write_text('[analysis]\nfit_w_min = -1.0\n')
    st, note = _settings(tmp_path)
    assert st["fit_w_min"] == 10.0 and "could not be read" in note and "fit_w_min" in note


def test_log_axes_are_labelled_in_plain_numbers():
    """plain_log_ticks: 0.6, 20, 300 as written, not 6e-01; big and small decades as
    powers of ten (fig4's T panel read "1e+07")."""
    import matplotlib.figure

    from hopperjam.plotting import plain_log_ticks

    ax = matplotlib.figure.Figure().subplots()
    ax.set_yscale("log")
    ax.set_ylim(10.0, 3e7)
    plain_log_ticks(ax)
    fmt = ax.yaxis.get_major_formatter()
    assert [fmt(v) for v in (0.6, 20.0, 300.0, 1e7, 1e-4)] == ["0.6", "20", "300",
                                                               "$10^{7}$", "$10^{-4}$"]
