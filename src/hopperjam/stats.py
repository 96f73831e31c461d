"""Statistics of avalanche sizes and flow profiles, in one place below the runs: the
mean and its standard error, the censored mean and interval of a budget's cut-off
avalanches, the split of a multi-orifice hopper's sizes into jams, the spread between
fills, ratios with their errors (docs/conventions.md has the definitions).

Units: sizes in grains; velocities in d/tau. Functions of numbers and arrays only
(numpy; scipy where named), so every layer may use them: :mod:`hopperjam.analysis`
re-exports them.
"""
from __future__ import annotations

import math

import numpy as np


def mean_with_error(s) -> tuple[float, float]:
    """Mean of the sizes ``s`` and its standard error (sample std / sqrt(n)); the mean
    is nan for no sizes, the error nan for fewer than two."""
    s = np.asarray(s, float)
    if s.size < 2:
        return float(s.mean()) if s.size else math.nan, math.nan
    return float(s.mean()), float(s.std(ddof=1) / math.sqrt(s.size))


def censored_mean(s, open_) -> float:
    """(sum of the sizes ``s`` + ``open_``)/n: the maximum-likelihood mean of exponential
    sizes when avalanches of which ``open_`` exits [grains] in all were seen are cut off
    by the budget (right-censored), docs/conventions.md; nan for no sizes. It is biased
    high by about 1/n, as <s> of the finished avalanches is biased low only for a fill
    of few avalanches (:func:`budget_bias`): the two bracket the mean."""
    s = np.asarray(s, float)
    return (float(s.sum()) + float(open_)) / s.size if s.size else math.nan


def censored_mean_with_error(s, open_) -> tuple[float, float]:
    """:func:`censored_mean` of the sizes ``s`` with the ``open_`` exits of the avalanches
    the budget cut off, and its standard error: the larger of the exponential MLE's,
    mean / sqrt(n) (n finished avalanches), and the sample error std(s)/sqrt(n) scaled
    to this mean (sizes more spread than exponential, e.g. fills that differ); for one
    size, the exponential error alone (the mean itself); nan for none."""
    s = np.asarray(s, float)
    mean = censored_mean(s, open_)
    if s.size == 0:
        return mean, math.nan
    if s.size == 1:  # no sample spread: the exponential MLE's error alone
        return mean, float(mean)
    fin, se_fin = mean_with_error(s)
    se = mean / math.sqrt(s.size)
    if fin > 0 and se_fin == se_fin:
        se = max(se, se_fin * mean / fin)
    return mean, float(se)


def censored_interval(s, open_, conf: float = 0.95) -> tuple[float, float]:
    """Confidence interval [grains] of the mean of exponential sizes from the finished
    avalanches ``s`` and the ``open_`` exits of those the budget cut off: with the
    avalanches following one another, their ends are a Poisson process in the exits,
    and a budget of T = sum s + open exits holding n ends gives Garwood's interval
    [2T / chi2_(1+conf)/2(2n + 2), 2T / chi2_(1-conf)/2(2n)] (the time-truncated
    exponential test; at least ``conf`` coverage, exact for a fixed T; the upper end is
    inf for n = 0). Pools fills by adding their T and n. For points of few avalanches,
    where std(s)/sqrt(n) is itself uncertain and the mean is skewed."""
    from scipy.stats import chi2

    s = np.asarray(s, float)
    if not 0.0 < conf < 1.0:
        raise ValueError(f"conf = {conf}: must be in (0, 1)")
    t, n, a = float(s.sum()) + float(open_), int(s.size), 1.0 - conf
    if t <= 0.0:
        return math.nan, math.nan
    lo = 2.0 * t / chi2.ppf(1.0 - a / 2.0, 2 * n + 2)
    hi = 2.0 * t / chi2.ppf(a / 2.0, 2 * n) if n > 0 else math.inf
    return float(lo), float(hi)


def jam_split(sizes, unjams, n_open: int) -> dict:
    """Where a multi-orifice hopper's larger avalanches come from. Every orifice ends an
    avalanche jammed and each unjam follows a jam, so an avalanche of size s with u
    unjams in all holds n_open + u orifice jams. Over avalanches ``sizes`` (n,) [grains]
    with ``unjams`` (n, n_orifices) (events per orifice) and ``n_open`` open orifices:
    g = sum s / J, the grains that pass an orifice per jam of it (J = all jams; g = <s>
    for one orifice), g_err = g / sqrt(J) (exponential flowing spells), k = J / (n
    n_open), the jams per orifice per avalanche (1 without unjams), and u_frac, the
    share of jams that were reopened. s_m = <s>/n_open = g k exactly: g/s0 > 1 says an
    orifice clogs less often while the other flows, k > 1 that a clogged one is
    reopened by its neighbour's flow."""
    s = np.asarray(sizes, float)
    if s.size == 0 or n_open < 1:
        raise ValueError(f"jam_split: {s.size} avalanches, n_open = {n_open}")
    u = np.asarray(unjams, float).reshape(s.size, -1)
    total_u = float(u.sum())
    jams = s.size * n_open + total_u
    g = float(s.sum()) / jams
    return dict(g=g, g_err=g / math.sqrt(jams), k=jams / (s.size * n_open),
                u_frac=total_u / jams, jams=int(jams))


def budget_bias(lam) -> float:
    """E[<s>]/mu for one fill with a budget of ``lam`` mean avalanches (its exits budget
    over the mean size mu), exponential sizes, <s> the mean of the finished avalanches
    and a fill counted only with one at least: 1 - lam e^-lam / (1 - e^-lam). Exact for
    avalanches that follow one another without a pause (a Poisson process of ends in
    the exits: given n ends, <s> = S_n/n with E[S_n] = T n/(n+1)); -16 % at lam = 3,
    -3.4 % at 5, -0.05 % at 10. docs/conventions.md."""
    lam = float(lam)
    return 1.0 - lam * math.exp(-lam) / -math.expm1(-lam)


def open_matters(n, se, open_) -> bool:
    """Whether the budget's unfinished avalanches (``open_`` exits in all) move the mean
    of ``n`` finished ones by more than its standard error ``se``: <s>c - <s> =
    open/n > se (for n < 2, where se is nan: any open exits). Then <s> and <s>c, which
    bracket the mean, differ beyond the error, and the point wants a longer budget."""
    if open_ <= 0:
        return False
    if n < 2 or se != se:
        return True
    return open_ / n > se


def fill_spread(groups) -> dict:
    """How the fills (seeds) of one point agree: ``groups`` holds one array of sizes per
    fill (fills without sizes are skipped).

    Returns dict(fills, se, p):

    * ``se``: the standard error of the pooled mean sum(s) / n counted over fills, not
      avalanches (the cluster-robust, or "sandwich", error of a ratio estimator:
      se^2 = F/(F-1) sum_f (S_f - <s> n_f)^2 / n^2, with S_f and n_f the sum and number
      of fill f's sizes; for fills of equal n it is std(fill means)/sqrt(F)). Avalanches
      of one fill are correlated when a fill keeps its own mean (docs/validation.md, D =
      4 d), and then this is the honest error; it is nan for fewer than two fills.
    * ``p``: the Kruskal-Wallis p-value against "every fill draws its sizes from one
      distribution" (scipy.stats.kruskal; nan for fewer than two fills, or all sizes
      equal). A small p says the fills differ by more than sampling allows.
    """
    gs = [np.asarray(g, float) for g in groups]
    gs = [g for g in gs if g.size]
    F = len(gs)
    if F < 2:
        return dict(fills=F, se=math.nan, p=math.nan)
    n = np.array([g.size for g in gs], float)
    S = np.array([g.sum() for g in gs])
    mean = S.sum() / n.sum()
    se = math.sqrt(F / (F - 1) * float(np.sum((S - mean * n) ** 2))) / n.sum()
    from scipy.stats import kruskal

    p = math.nan if np.ptp(np.concatenate(gs)) == 0 else float(kruskal(*gs).pvalue)
    return dict(fills=F, se=se, p=p)


def format_mean(mean, se, fmt: str = ".1f") -> str:
    """A mean and its standard error as text, "m +- se" in the format ``fmt``: "m" alone
    where se is nan (one value), "-" where the mean is nan (none)."""
    if mean != mean:
        return "-"
    return format(mean, fmt) + ("" if se != se else f" +- {format(se, fmt)}")


def ratio_with_error(a, se_a, b, se_b) -> tuple[float, float]:
    """(a / b, its standard error): the relative standard errors of a and b combined in
    quadrature (first-order propagation, a and b independent); nan where b is 0 or nan,
    or a is 0."""
    ratio = a / b if b and b == b else math.nan
    rel = math.hypot(se_a / a if a else math.nan, se_b / b if b else math.nan)
    return ratio, abs(ratio) * rel


def velocity_ratio(u, u_err, v, v_err, k=2.0) -> dict:
    """The ratio u/v of the r.m.s. to the mean velocity [d/tau each] with its standard
    error (first-order propagation of the standard errors ``u_err``, ``v_err``), and
    whether v is resolved from 0: v > ``k`` v_err. Far from the orifice the mean
    velocity falls into its noise and u/v alone means nothing; then ``lower`` is the
    bound u / (v + k v_err), the ratio with v ``k`` standard errors above its measured
    value (NaN where that is not positive). An error that is NaN (fewer than 2 blocks)
    counts as resolved, with a NaN error. Returns {ratio, err, resolved, lower}."""
    u, ue, v, ve = (float(a) for a in (u, u_err, v, v_err))
    ratio = u / v if v else math.nan
    resolved = not (math.isfinite(ve) and v <= k * ve)
    err = abs(ratio) * math.hypot(ue / u if u else math.nan, ve / v if v else math.nan)
    top = v + k * ve
    lower = u / top if math.isfinite(top) and top > 0 else math.nan
    return dict(ratio=ratio, err=err, resolved=resolved, lower=lower)


def format_ratio(r: dict) -> str:
    """:func:`velocity_ratio`'s result as text: "29.4 +- 12" when v is resolved, else
    "> 62.8 (v = 1.1e-05 +- 2.5e-05 d/tau, not resolved from 0)" (given ``v`` and
    ``v_err`` in ``r``)."""
    if r["resolved"]:
        if not math.isfinite(r["ratio"]):
            return "n/a"
        e = f" +- {r['err']:.2g}" if math.isfinite(r["err"]) else ""
        return f"{r['ratio']:.3g}{e}"
    bound = f"> {r['lower']:.3g}" if math.isfinite(r["lower"]) else "n/a"
    return f"{bound} (v = {r['v']:.2g} +- {r['v_err']:.2g} d/tau, not resolved from 0)"


# ------------------------------------------------------------------ priors
#: a prior for the pre-run estimate of <s> through one orifice [grains], s0 = A exp(C D^2):
#: the fit of docs/validation.md through the widest hopper's point at each D (one orifice,
#: D = 3 d in a 20 d hopper, 3.5 d in 39 d, 4 d in 50 d and 4.5 d in 40 d;
#: tests/test_docs_data.py keeps it equal to the data). It was (0.30, 0.476), from two
#: early points in a 24 d hopper, until 2026-12-18, then (1.3, 0.375) without D = 4.5 d,
#: then (1.35, 0.377) with D = 4 d's 40 d hopper until 2026-12-21
S0_PRIOR = (1.27, 0.383)
#: exit rate through one flowing orifice [grains/tau] (measured 5-10 on a 24 d hopper at
#: D = 3-3.5; the quick study's first D = 3 avalanches came out at 1.3-2.5, intermittent;
#: the D = 4 d runs of docs/data/avalanches_D4.json: 4.0 (20 d hopper), 3.7 (30 d, 40 d)
#: over their whole discharge, the time between avalanches included)
RATE_PRIOR = 4.0


def expected_avalanche(D: float) -> dict:
    """What the priors expect of one orifice of width ``D`` [d]: ``s0`` [grains]
    (:data:`S0_PRIOR`), ``rate`` [grains/tau] (:data:`RATE_PRIOR`) and ``duration`` =
    s0 / rate [tau], the mean time one orifice flows before it jams."""
    s0 = S0_PRIOR[0] * math.exp(S0_PRIOR[1] * D * D)
    return dict(s0=s0, rate=RATE_PRIOR, duration=s0 / RATE_PRIOR)


#: the largest s_m/s0 the paper reports (about an order of magnitude, at small gaps)
ENHANCEMENT_MAX = 10.0


def never_jams_note(D: float, n_orifices: int, flowing: float) -> str | None:
    """A sentence when a run has flowed ``flowing`` [tau] since its last avalanche ended
    (or its opening) for more than 5 times the longest mean avalanche duration the priors
    allow (:func:`expected_avalanche`; with two or more orifices, times
    :data:`ENHANCEMENT_MAX`): exponentially distributed durations exceed that in fewer
    than 1 % of avalanches, so the orifices are probably too wide (or the hopper too
    small) to jam. None otherwise."""
    e = expected_avalanche(D)
    mean = e["duration"] * (ENHANCEMENT_MAX if n_orifices > 1 else 1.0)
    if not flowing > 5.0 * mean:
        return None
    return (f"no avalanche has ended in {flowing:.0f} tau of flow; at D = {D:g} d "
            + (f"one orifice jams after about {e['duration']:.2g} tau on average"
               if n_orifices == 1 else
               f"two or more orifices jam together after at most about {mean:.2g} tau "
               f"on average")
            + f" (s0 ~ {e['s0']:.3g} grains at {e['rate']:g} grains/tau): the orifices are "
              "probably too wide for this hopper to jam")


def exp_fit(x, y, dy=None):
    """Fit y = a exp(b x) as the weighted straight line ln y = ln a + b x
    (scipy.optimize.curve_fit; weights from the relative errors dy/y, taken as absolute
    sigmas of ln y; without dy, unweighted with the residual scatter as sigma).
    Returns dict(a, da, b, db, ln_a, d_ln_a, cov, n, chi2 (of ln y against the line, in
    those sigmas; with no dy, nan), dof = n - 2). Too few points: AnalysisError."""
    from scipy.optimize import curve_fit

    from .errors import AnalysisError

    x = np.asarray(x, float)
    y = np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y) & (y > 0)
    if dy is not None:
        dy = np.asarray(dy, float)
        ok &= np.isfinite(dy) & (dy > 0)
    if ok.sum() < 2:
        raise AnalysisError(f"an exponential fit needs 2 or more positive points, got {ok.sum()}")
    x, ly = x[ok], np.log(y[ok])
    sig = dy[ok] / y[ok] if dy is not None else None
    p0 = np.polyfit(x, ly, 1) if x.size >= 2 else (0.0, ly.mean())
    popt, pcov = curve_fit(lambda t, la, b: la + b * t, x, ly, p0=(p0[1], p0[0]), sigma=sig,
                           absolute_sigma=sig is not None)
    if not np.all(np.isfinite(pcov)):  # two points, unweighted: no scatter to estimate
        pcov = np.full((2, 2), np.nan)
    la, b = popt
    dla, db = np.sqrt(np.diag(pcov))
    a = math.exp(la)
    chi2 = (float(np.sum(((ly - la - b * x) / sig) ** 2)) if sig is not None else math.nan)
    return dict(a=a, da=a * dla, b=float(b), db=float(db), ln_a=float(la), d_ln_a=float(dla),
                cov=pcov.tolist(), n=int(x.size), chi2=chi2, dof=int(x.size) - 2)
