"""A study's whole analysis, its figures (the paper's layout) and the report.

* :func:`analyze`: every compute object on a study folder; tables as CSV in
  ``STUDY/analysis/`` and as text.
* :func:`make_figures`: ``STUDY/figures/fig2.{png,pdf}`` (a: s_m(w), b: s_m/s0),
  ``fig3.{png,pdf}`` (a: schematic, b: s0(D), c-e: v, u, T profiles),
  ``fig4.{png,pdf}`` (a-d: s_m against u(w), T(w) and the collapse),
  ``sizes.{png,pdf}`` (distribution of s/<s>), ``timeline.{png,pdf}`` (one two-orifice
  point's run against time: each orifice's exits, jams and unjams, and its avalanches;
  :mod:`hopperjam.analysis.timeline`).
* :func:`write_report`: ``STUDY/report.md`` with the figures and the table
  "paper says / we get".

Units: sizes in grains, lengths in d, speeds in d/tau, stresses in mg/d.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..outpaths import save_atomic
from .core import (AnalysisError, AvalancheStats, FlowCorrelation, FlowProfiles, GapDependence,
                   S0Fit, SizeDistribution, format_ratio, load_points)


@dataclass
class Results:
    """The analysis of one study; an object is None where its data were missing, and
    ``notes`` says why."""

    study: Path
    settings: dict
    stats: AvalancheStats
    s0: S0Fit | None = None
    sizes: SizeDistribution | None = None
    gap: GapDependence | None = None
    profiles: FlowProfiles | None = None
    flow: FlowCorrelation | None = None
    notes: list = field(default_factory=list)
    #: the s0 fit with the errors of points whose fills disagree counted over fills
    #: (S0Fit(errors="fills")); None where no single-orifice point's fills disagree
    s0_fills: S0Fit | None = None


def _settings(study: Path) -> dict:
    """The study spec's [analysis] table (defaults when the spec is not readable)."""
    from ..studies import Analysis, load_study

    try:
        spec, _ = load_study(study / "study.toml")
        return spec.analysis.model_dump()
    except Exception:  # noqa: BLE001 -- analysis of a folder without its spec
        return Analysis().model_dump()


def profile_files(study: Path) -> list[Path]:
    return sorted((Path(study) / "profiles").glob("**/*.csv"))


def analyze(study) -> Results:
    """Run every analysis on the study folder and write its tables to STUDY/analysis/."""
    study = Path(study)
    st = _settings(study)
    pts = load_points(study)
    stats = AvalancheStats().compute(pts)
    if not stats.rows:
        raise AnalysisError(f"{study}: no point has avalanches yet")
    res = Results(study, st, stats)
    cens = [f"{r['D']:g}/{r['w']:g}/{r['n_orifices']} (<s> = {r['mean_s']:.0f}, <s>c = "
            f"{r['mean_s_cens']:.0f}, se {r['se_s']:.0f})" for r in stats.rows
            if r["open_matters"]]
    if cens:
        res.notes.append("censored by the budget (D/w/n_orifices): the avalanches left "
                         "unfinished move the mean by more than its standard error; <s> "
                         "(finished avalanches) and <s>c (the unfinished counted as "
                         "censored) bracket it, so a longer budget would narrow it: "
                         + ", ".join(cens))
    # an avalanche larger than the hopper's contents on average: its grains pass the
    # orifice more than once per avalanche (docs/validation.md, the wider hoppers at D = 4 d)
    big = [f"{r['D']:g}/{r['w']:g}/{r['n_orifices']} (<s> = {r['mean_s']:.0f} > "
           f"{r['grains']} grains)" for r in stats.rows
           if r["grains"] and r["n"] >= 2 and r["mean_s"] > r["grains"]]
    if big:
        res.notes.append("mean avalanche larger than the hopper's contents (D/w/n_orifices; "
                         "its grains pass the orifice more than once per avalanche; a wider "
                         "hopper tells whether its size matters: at D = 4 d, hoppers 20 and "
                         "40 d wide gave the same <s> and one 30 d wide less, not a trend "
                         "with width, docs/validation.md): " + ", ".join(big))
    # fills (seeds) of one point that disagree: its avalanches are not independent, and
    # the standard error counted over avalanches understates <s>'s uncertainty
    split = [f"{r['D']:g}/{r['w']:g}/{r['n_orifices']} ({r['seeds']} fills, p = "
             f"{r['p_fills']:.2g}; se {r['se_s']:.3g} over avalanches, {r['se_fills']:.3g} "
             f"over fills)" for r in stats.rows if r["p_fills"] < S0Fit.FILLS_ALPHA]
    if split:
        res.notes.append("fills differ by more than sampling allows (D/w/n_orifices; "
                         "Kruskal-Wallis across seeds; <s>'s se and the fits count "
                         "avalanches, so they understate the uncertainty; se_fills in "
                         "points.csv counts fills): " + ", ".join(split))
    empty = [p.key for p in pts if p.sizes.size == 0]
    if empty:
        res.notes.append(f"{len(empty)} point(s) without a complete avalanche yet (left out): "
                         + ", ".join(empty))
    try:
        res.s0 = S0Fit().compute(stats)
    except AnalysisError as e:
        res.notes.append(f"s0: {e}")
    if res.s0 is not None and res.s0.fit is not None and any(
            r["n_orifices"] == 1 and r["p_fills"] < S0Fit.FILLS_ALPHA for r in stats.rows):
        res.s0_fills = S0Fit(errors="fills").compute(stats)
    try:
        res.sizes = SizeDistribution(x_min=st["tail_x_min"]).compute(stats)
    except AnalysisError as e:
        res.notes.append(f"size distribution: {e}")
    try:
        res.gap = GapDependence().compute(stats, res.s0)
    except AnalysisError as e:
        res.notes.append(f"gap dependence: {e}")
    files = profile_files(study)
    if files:
        try:
            res.profiles = FlowProfiles().compute(files)
        except AnalysisError as e:
            res.notes.append(f"profiles: {e}")
    else:
        res.notes.append("profiles not available (no STUDY/profiles/**/*.csv): Figs. 3c-e and "
                         "4 and the u/v comparison are skipped")
    if res.profiles is not None and res.gap is not None:
        try:
            res.flow = FlowCorrelation(at=st["profile_at"], w_min=st["fit_w_min"]).compute(
                res.gap, res.profiles)
        except AnalysisError as e:
            res.notes.append(f"flow correlation: {e}")
    out = study / "analysis"
    out.mkdir(exist_ok=True)
    stats.to_csv(out / "points.csv")
    for name, obj in (("s0.csv", res.s0), ("sizes.csv", res.sizes), ("gap.csv", res.gap),
                      ("profiles.csv", res.profiles), ("flow.csv", res.flow)):
        if obj is not None:
            obj.to_csv(out / name)
    return res


# ----------------------------------------------------------------- text
def _f(v, fmt=".3g"):
    if v is None:
        return "n/a"
    if isinstance(v, float) and not math.isfinite(v):
        return "n/a"
    return format(v, fmt) if isinstance(v, (int, float)) else str(v)


def _uv(row) -> str:
    """A :class:`~hopperjam.analysis.core.FlowProfiles` row's u/v as text: "u/v = 29.4 +-
    12", or "u/v > 62.8 (v = ... not resolved from 0)" where v is not resolved."""
    t = format_ratio(dict(ratio=row["u_over_v"], err=row["u_over_v_err"],
                          resolved=row["v_resolved"], lower=row["u_over_v_min"],
                          v=row["v_x"], v_err=row["v_x_err"]))
    return f"u/v {t}" if t.startswith(">") else f"u/v = {t}"


def tables_text(res: Results) -> str:
    """The tables as plain text (what ``hopperjam analyze`` prints)."""
    L = [f"study {res.study}", "",
         "points (sizes in grains; se = standard error; se_f = <s>'s se counted over fills "
         "(seeds), where there are two or more; open = exits of the avalanches left "
         "unfinished at the end, summed over fills, not counted; <s>c = (sum s + open) / n, "
         "the exponential MLE with them censored):",
         f"{'D':>5} {'w':>6} {'n_or':>4} {'mu':>5} {'n':>5} {'<s>':>9} {'se':>8} {'se_f':>8} "
         f"{'s_m':>9} {'se':>8} {'rse':>6} {'open':>6} {'<s>c':>7}"]
    for r in res.stats.rows:
        L.append(f"{r['D']:>5g} {r['w']:>6g} {r['n_orifices']:>4d} {r['mu']:>5g} {r['n']:>5d} "
                 f"{_f(r['mean_s'], '.1f'):>9} {_f(r['se_s'], '.1f'):>8} "
                 f"{_f(r['se_fills'], '.1f'):>8} "
                 f"{_f(r['s_m'], '.1f'):>9} {_f(r['se_s_m'], '.1f'):>8} {_f(r['rse'], '.2f'):>6} "
                 f"{r['open_s']:>6d} {_f(r['mean_s_cens'], '.1f'):>7}")
    if res.s0 is not None:
        f = res.s0.fit
        L += ["", "s0(D) = A exp(C D^2):" + (
            f" A = {f['A']:.3g} +- {f['dA']:.2g} grains, C = {f['C']:.3f} +- {f['dC']:.3f} "
            f"1/d^2 (paper: C = 0.26)" if f else " one D only, no fit")]
        if res.s0_fills is not None:
            g = res.s0_fills.fit
            L.append(f"  with the errors over fills where the fills differ: A = {g['A']:.3g} "
                     f"+- {g['dA']:.2g} grains, C = {g['C']:.3f} +- {g['dC']:.3f} 1/d^2")
    if res.sizes is not None:
        p = res.sizes.pooled
        L += ["", f"s/<s> tail (x > {res.sizes.x_min:g}): P ~ exp(-x/lam), lam = "
                  f"{_f(p['lam'], '.2f')} +- {_f(p['d_lam'], '.2f')} ({p['n_tail']} of {p['n']} "
                  f"avalanches; exponential sizes: lam = 1)"]
    if res.gap is not None:
        L += ["", "s_m(w) and s_m/s0 = (g/s0) k (g = grains through an orifice per jam of "
                  "it, k = jams per orifice per avalanche: docs/conventions.md):",
              f"{'D':>5} {'w':>6} {'s_m':>9} {'se':>8} {'s0':>8} {'s_m/s0':>8} {'se':>7} "
              f"{'g/s0':>7} {'se':>6} {'k':>5}"]
        for r in res.gap.rows:
            L.append(f"{r['D']:>5g} {r['w']:>6g} {_f(r['s_m'], '.1f'):>9} "
                     f"{_f(r['se_s_m'], '.1f'):>8} {_f(r['s0'], '.1f'):>8} "
                     f"{_f(r['ratio'], '.2f'):>8} {_f(r['se_ratio'], '.2f'):>7} "
                     f"{_f(r['g_ratio'], '.2f'):>7} {_f(r['se_g_ratio'], '.2f'):>6} "
                     f"{_f(r['k'], '.2f'):>5}")
    if res.profiles is not None:
        L += ["", "profiles (at the orifice centre; u/v at x_ratio):"]
        for r in res.profiles.table():
            L.append(f"  D = {r['D']:g}: v(0) = {_f(r['v0'])} d/tau, u(0) = {_f(r['u0'])} d/tau, "
                     f"T(0) = {_f(r['T0'])} mg/d, {_uv(r)} at x = "
                     f"{_f(r['x_ratio'])} d")
    if res.flow is not None:
        L += ["", f"fits y = a exp(b x) for w > {res.flow.w_min:g} d (profiles read at "
                  f"{res.flow.at!r}):"]
        for r in res.flow.fit_rows():
            L.append(f"  {r['quantity']:>6} D = {r['D']}: a = {_f(r['a'])} +- {_f(r['da'])}, "
                     f"b = {_f(r['b'])} +- {_f(r['db'])} ({r['n']} points)")
    if res.notes:
        L += ["", "notes:"] + [f"  {n}" for n in res.notes]
    return "\n".join(L)


# --------------------------------------------------------------- figures
def _save(fig, out: Path, name: str) -> list[Path]:
    from matplotlib.ticker import LogFormatter

    for ax in fig.axes:  # minor log ticks labelled in plain numbers (within a decade or so)
        if ax.get_yscale() == "log":
            ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False,
                                                      minor_thresholds=(1, 0.4)))
    paths = []
    for ext in ("png", "pdf"):
        paths.append(save_atomic(out / f"{name}.{ext}", lambda p: fig.savefig(p, dpi=150)))
    return paths


def _blank(ax, text):
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=8,
            wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])


def _schematic(ax):
    """Fig. 3a: a single-orifice flat-bottomed hopper of width L, fill height H."""
    L, Hw, H, D = 1.0, 1.2, 0.8, 0.12
    ax.plot([0, 0], [0, Hw], "k-", lw=3)
    ax.plot([L, L], [0, Hw], "k-", lw=3)
    ax.plot([0, 0.5 * (L - D)], [0, 0], "k-", lw=2)
    ax.plot([0.5 * (L + D), L], [0, 0], "k-", lw=2)
    ax.fill_between([0, L], 0, H, color="0.85")
    ax.annotate("", xy=(0, -0.12), xytext=(L, -0.12), arrowprops=dict(arrowstyle="<->"))
    ax.text(0.5 * L, -0.2, "L", ha="center", va="top")
    ax.annotate("", xy=(L + 0.08, 0), xytext=(L + 0.08, H), arrowprops=dict(arrowstyle="<->"))
    ax.text(L + 0.12, 0.5 * H, "H", va="center")
    ax.text(0.5 * L, 0.05, "D", ha="center", va="bottom")
    ax.annotate("", xy=(0.2, 1.02), xytext=(0.2, 0.92), arrowprops=dict(arrowstyle="->"))
    ax.text(0.23, 0.96, "z", fontsize=8)
    ax.annotate("", xy=(0.3, 0.92), xytext=(0.2, 0.92), arrowprops=dict(arrowstyle="->"))
    ax.text(0.31, 0.9, "x", fontsize=8)
    ax.set_xlim(-0.15, L + 0.3)
    ax.set_ylim(-0.35, Hw + 0.05)
    ax.set_aspect("equal")
    ax.axis("off")


def make_figures(res: Results, out=None) -> list[Path]:
    """Write the figures as PNG and PDF into ``out`` (default STUDY/figures/)."""
    import matplotlib.pyplot as plt

    out = Path(out) if out is not None else res.study / "figures"
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    # Fig. 2
    fig, axs = plt.subplots(1, 2, figsize=(9, 3.6))
    if res.gap is not None:
        res.gap.plot(axs[0], which="s_m")
        res.gap.plot(axs[1], which="ratio")
    else:
        _blank(axs[0], "no two-orifice points")
        _blank(axs[1], "no two-orifice points")
    for ax, t in zip(axs, "ab"):
        ax.set_title(f"({t})", loc="left", fontsize=9)
    fig.tight_layout()
    paths += _save(fig, out, "fig2")
    plt.close(fig)
    # Fig. 3
    fig = plt.figure(figsize=(12, 7))
    gs = fig.add_gridspec(2, 6)
    axs = [fig.add_subplot(gs[0, 0:2]), fig.add_subplot(gs[0, 2:5]),
           fig.add_subplot(gs[1, 0:2]), fig.add_subplot(gs[1, 2:4]), fig.add_subplot(gs[1, 4:6])]
    _schematic(axs[0])
    if res.s0 is not None:
        res.s0.plot(axs[1])
    else:
        _blank(axs[1], "no single-orifice points")
    for ax, q in zip(axs[2:], ("v", "u", "T")):
        if res.profiles is not None:
            res.profiles.plot(ax, quantity=q)
        else:
            _blank(ax, "profiles not available")
    for ax, t in zip(axs, "abcde"):
        ax.set_title(f"({t})", loc="left", fontsize=9)
    fig.tight_layout()
    paths += _save(fig, out, "fig3")
    plt.close(fig)
    # Fig. 4
    fig, axs = plt.subplots(2, 2, figsize=(8, 6.5))
    for ax, q, t in zip(axs.ravel(), ("u", "T", "u_norm", "T_norm"), "abcd"):
        if res.flow is not None:
            res.flow.plot(ax, which=q)
        else:
            _blank(ax, "profiles not available" if res.profiles is None else
                   "no two-orifice point with a profile above fit_w_min")
        ax.set_title(f"({t})", loc="left", fontsize=9)
    fig.tight_layout()
    paths += _save(fig, out, "fig4")
    plt.close(fig)
    # sizes
    if res.sizes is not None:
        fig, ax = plt.subplots(figsize=(4.5, 3.5))
        res.sizes.plot(ax)
        fig.tight_layout()
        paths += _save(fig, out, "sizes")
        plt.close(fig)
    # one two-orifice run against time: the jamming-unjamming sequence (Fig. 1's story)
    paths += _timeline(res, out)
    return paths


def _timeline(res: Results, out: Path) -> list[Path]:
    """``timeline.{png,pdf}``: :func:`~hopperjam.analysis.timeline.timeline_figure` of the
    run of :func:`~hopperjam.analysis.timeline.study_timeline_point` ([] without one)."""
    import matplotlib.pyplot as plt

    from ..store import Store
    from .timeline import RunTimeline, study_timeline_point, timeline_figure

    pdir = study_timeline_point(res.study)
    if pdir is None:
        return []
    with Store(pdir / "results.sqlite", read_only=True) as st:
        (run_id,) = st.db.execute("SELECT MAX(run_id) FROM runs").fetchone()
        try:
            tl = RunTimeline.from_store(st, run_id)
        except AnalysisError:
            return []
    n = len(tl.spans)
    fig = timeline_figure(tl, title=f"point {pdir.name}: {n} avalanche{'s' if n != 1 else ''}")
    paths = _save(fig, out, "timeline")
    plt.close(fig)
    return paths


# ---------------------------------------------------------------- report
def _unjam_row(res: Results, small: list[dict], wmin: float) -> tuple[str, str, str]:
    """The comparison row of the paper's mechanism, at the smallest gap ``wmin`` (its
    GapDependence rows ``small``): the share of orifice jams reopened while the other
    orifice flowed and s_m/s0 = (g/s0) k (:func:`~hopperjam.analysis.core.jam_split`)."""
    key = ("D", "w", "n_orifices", "mu")
    u = {tuple(r[q] for q in key): r["u_frac"] for r in res.stats.rows}
    known = [(r, u[tuple(r[q] for q in key)]) for r in small if r["k"] == r["k"]]
    say = ("a jammed orifice unjams spontaneously while the other flows, so the flow lasts "
           "longer than through one orifice (p. 1)")
    if not known:
        return say, "unjams not recorded", "n/a"
    txt = "; ".join(f"D = {r['D']:g} d: {100 * uf:.0f} % of orifice jams reopened, k = "
                    f"{r['k']:.2f} jams per orifice per avalanche, g/s0 = {_f(r['g_ratio'], '.2f')}"
                    f" +- {_f(r['se_g_ratio'], '.2f')}" for r, uf in known)
    seen = any(uf > 0 for _, uf in known)
    return (say, f"at w = {wmin:g} d, s_m/s0 = (g/s0) k: {txt}",
            "unjams seen (k > 1)" if seen else "no unjam recorded")


def comparison(res: Results) -> list[tuple[str, str, str]]:
    """(paper says, we get, verdict) rows."""
    rows = []
    st = res.settings
    f = res.s0.fit if res.s0 is not None else None
    if f:
        ok = abs(f["C"] - 0.26) <= 2 * f["dC"]
        if not math.isfinite(f["dC"]) or f["dC"] > 0.13:
            verdict = "inconclusive (standard error of C above half the paper's value)"
        else:
            verdict = "agrees (within 2 se)" if ok else "differs (more than 2 se)"
        alt = ""
        if res.s0_fills is not None:
            g = res.s0_fills.fit
            alt = (f"; C = {g['C']:.3f} +- {g['dC']:.3f} with the errors counted over fills "
                   f"where the fills differ")
        rows.append(("s0 ~ exp(0.26 D^2) (Fig. 3b)",
                     f"s0 = {f['A']:.3g} exp(({f['C']:.3f} +- {f['dC']:.3f}) D^2) from "
                     f"{f['n']} D values" + alt, verdict))
    else:
        rows.append(("s0 ~ exp(0.26 D^2) (Fig. 3b)", "no fit (fewer than 2 single-orifice D)",
                     "n/a"))
    g = res.gap.rows if res.gap is not None else []
    g = [r for r in g if r["ratio"] == r["ratio"]]
    if g:
        wmin = min(r["w"] for r in g)
        small = [r for r in g if r["w"] == wmin]
        best = max(small, key=lambda r: r["ratio"])
        cens, censored = "", False
        for r in res.stats.rows:
            if (r["D"], r["w"], r["n_orifices"]) == (best["D"], best["w"], best["n_orifices"]) \
                    and r["open_s"] > 0 and best["s0"] == best["s0"]:
                censored = r["open_matters"]
                cens = (f"; counting the unfinished avalanches ({r['open_s']} exits so far) "
                        f"as censored: s_m/s0 = "
                        f"{r['mean_s_cens'] / r['n_orifices'] / best['s0']:.2f}")
        rows.append(("s_m larger than s0 by up to about an order of magnitude at small w (Fig. 2)",
                     f"s_m/s0 = {best['ratio']:.2f} +- {best['se_ratio']:.2f} at w = "
                     f"{wmin:g} d (D = {best['D']:g} d){cens}; largest over all w: "
                     f"{max(r['ratio'] for r in g):.2f}",
                     "inconclusive: the avalanches the budget cut off move it beyond its "
                     "error (see <s>c)" if censored
                     else "enhanced (by more than 2 se)" if best["ratio"] - 2 * best["se_ratio"] > 1
                     else "reduced (by more than 2 se)" if best["ratio"] + 2 * best["se_ratio"] < 1
                     else "not significantly different from 1"))
        rows.append(_unjam_row(res, small, wmin))
        wmax = max(r["w"] for r in g)
        big = [r for r in g if r["w"] == wmax]
        txt = "; ".join(f"D = {r['D']:g}: {r['ratio']:.2f} +- {r['se_ratio']:.2f}" for r in big)
        near = all(abs(r["ratio"] - 1) <= 2 * r["se_ratio"] for r in big)
        rows.append(("s_m -> s0 at large w (Fig. 2a, dashed lines)",
                     f"s_m/s0 at w = {wmax:g} d: {txt}",
                     "consistent with 1 (2 se)" if near else "not yet at 1"))
        cw = st.get("collapse_w_min", 20.0)
        Ds = sorted({r["D"] for r in g})
        far = [r for r in g if r["w"] > cw]
        if len(Ds) >= 2 and far:
            by_w = {}
            for r in far:
                by_w.setdefault(r["w"], []).append(r)
            spreads = []
            for w, rr in sorted(by_w.items()):
                if len(rr) >= 2:
                    v = np.array([r["ratio"] for r in rr])
                    e = np.array([r["se_ratio"] for r in rr])
                    chi2 = float(np.sum((v - np.average(v, weights=1 / e ** 2)) ** 2 / e ** 2))
                    spreads.append(f"w = {w:g}: chi2/dof = {chi2 / (len(rr) - 1):.2f}")
            rows.append((f"collapse of s_m/s0 across D for w > 20 d (Fig. 2b; here w > {cw:g} d)",
                         "; ".join(spreads) or "no w with two or more D", "see chi2/dof (~1: "
                         "collapse within errors)"))
        else:
            rows.append(("collapse of s_m/s0 across D for w > 20 d (Fig. 2b)",
                         f"n/a: the sweep has {len(Ds)} D value(s) and "
                         f"{len(far)} point(s) with w > {cw:g} d", "n/a"))
    else:
        rows.append(("s_m enhanced at small w, s_m -> s0 at large w (Fig. 2)",
                     "no two-orifice points with s0", "n/a"))
    if res.profiles is not None:
        txt = "; ".join(f"D = {r['D']:g}: {_uv(r)} at x = {_f(r['x_ratio'])} d"
                        for r in res.profiles.table())
        rows.append(("u/v reaches about 100 by x = 45 d (Fig. 3c, d)", txt,
                     "x = 45 d not in the profile" if all(r["x_ratio"] < 45 - 1e-9 for r in
                                                          res.profiles.table()) else "see values"))
    else:
        rows.append(("u/v reaches about 100 by x = 45 d (Fig. 3c, d)", "profiles not available",
                     "n/a"))
    if res.flow is not None:
        fr = [r for r in res.flow.fit_rows() if r["quantity"] in ("u_norm", "T_norm")]
        txt = "; ".join(f"s_m/s0 = {r['a']:.2g} exp(({r['b']:.2g} +- {r['db']:.1g}) "
                        f"{r['quantity'].replace('_norm', '/' + r['quantity'][0] + '(0)')})"
                        for r in fr)
        rows.append(("s_m/s0 grows exponentially with u(w)/u(0) and T(w)/T(0), intercept ~ 1 "
                     "(Fig. 4c, d)", txt or "no fit", "see fits"))
    return rows


def write_report(res: Results, figures: list[Path], extra: dict | None = None) -> Path:
    """STUDY/report.md: settings, the comparison table, the tables and the figures."""
    extra = extra or {}
    L = ["# hopperjam study report", "",
         f"Study folder: `{res.study}`. Units: sizes in grains, lengths in d, speeds in d/tau, "
         f"stresses in mg/d. Definitions: docs/conventions.md.", ""]
    for k, v in extra.items():
        L.append(f"* {k}: {v}")
    if extra:
        L.append("")
    L += ["## Paper says / we get", "", "| the paper says | we get | verdict |",
          "| --- | --- | --- |"]
    for a, b, c in comparison(res):
        L.append(f"| {a} | {b} | {c} |")
    L += ["", "## Tables", "", "```", tables_text(res), "```", "", "## Figures", ""]
    for p in figures:
        if p.suffix == ".png":
            L += [f"![{p.stem}](figures/{p.name})", ""]
    path = res.study / "report.md"
    tmp = path.with_name(f".report.md.tmp-{os.getpid()}")
    tmp.write_text("\n".join(L) + "\n")
    os.replace(tmp, path)
    return path
