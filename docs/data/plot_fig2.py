"""The paper's Fig. 2 from the validation runs: every docs/data/avalanches_D*.json with
two-orifice points, (a) the mean avalanche size per orifice s_m = <s>/2 against the
edge-to-edge gap w, one colour per D, with that D's single-orifice s0 (the point
"single", the 20 d hopper) dashed; (b) s_m/s0 against w, and, as open markers, s_m/s_c,
over the control of the same hopper and fill with one orifice open (where it was run);
beside a point whose runs kept the exits of the avalanches their budgets cut off, a pale
bar: the 95 % interval of s_m counting them, with <s>c/2 as an open diamond (s0's error
aside in (b)). Sizes in grains, lengths in d; errors are standard errors, the ratios'
propagated from both (hopperjam.validate.compare_sizes). Prints the rows docs/validation.md quotes.

    python docs/data/plot_fig2.py [OUT.png]

OUT defaults to docs/figures/fig2_validation.png.
"""
import json
import sys
from pathlib import Path

import numpy as np

from hopperjam.analysis.core import censored_interval, censored_mean, jam_split, ratio_with_error
from hopperjam.plotting import LEGEND_SIZE, NOTE_SIZE, PANEL_SIZE
from hopperjam.validate import (compare_sizes, enhancement, mean_with_error, pooled_open,
                                pooled_sizes)

HERE = Path(__file__).resolve().parent


def rows(folder=HERE):
    """One dict per two-orifice point of every data file in ``folder``, sorted by (D, w):
    D, w, width [d], n, s_m, s_m_err [grains], s0, s0_err (the file's "single" point),
    ratio, ratio_err, p (one-sided rank test of s/2 against s0), open (the exits of the
    avalanches the budgets cut off, where every run kept them, else None) and s_m_ci
    (the 95 % interval of s_m counting them, analysis.core.censored_interval) and s_m_c
    (<s>c/2, the censored mean; both with open taken as 0 where not kept), split: where
    runs kept their unjams, :func:`hopperjam.analysis.core.jam_split` over those runs
    (g, the grains per jam of an orifice, with g_err, k, the jams per orifice per
    avalanche, n_split, the avalanches it counts, and g_ratio = g/s0 with g_ratio_err;
    else None), and, where the file has the point's control (one orifice open, same
    hopper and fill), s_c, s_c_err, ratio_c, ratio_c_err (s_m/s_c) and p_c; seeds
    (fills) pooled."""
    out = []
    for f in sorted(Path(folder).glob("avalanches_D*.json")):
        pts = json.loads(f.read_text())["points"]
        if "single" not in pts:
            continue
        s0 = pooled_sizes(pts["single"])
        m0, e0 = mean_with_error(s0)
        for key, p in pts.items():
            if p["n_orifices"] != 2 or p.get("open_orifices") is not None:
                continue
            s = pooled_sizes(p)
            sm, esm = mean_with_error(s / 2.0)
            en = enhancement(s, s0)
            o = pooled_open(p)
            lo, hi = censored_interval(s, o or 0)
            r = dict(D=float(p["D"]), w=float(p["w"]), width=float(p["width"]),
                     n=int(s.size), s_m=sm, s_m_err=esm, s0=m0, s0_err=e0,
                     ratio=en["ratio"], ratio_err=en["err"], p=en["p"], open=o,
                     s_m_ci=(lo / 2.0, hi / 2.0), s_m_c=censored_mean(s, o or 0) / 2.0,
                     seeds=[run["seed"] for run in p["runs"]], split=None)
            kept = [run for run in p["runs"] if run.get("unjams") is not None]
            if kept:
                j = jam_split(np.concatenate([run["sizes"] for run in kept]),
                              np.concatenate([run["unjams"] for run in kept]), 2)
                gr, egr = ratio_with_error(j["g"], j["g_err"], m0, e0)
                r["split"] = dict(j, n_split=sum(len(run["sizes"]) for run in kept),
                                  g_ratio=gr, g_ratio_err=egr)
            ctrl = next((c for c in pts.values() if c.get("open_orifices") is not None
                         and c["n_orifices"] == 2 and c["w"] == p["w"]
                         and c["width"] == p["width"]), None)
            if ctrl is not None:
                sc = pooled_sizes(ctrl)
                mc, ec = mean_with_error(sc)
                cc = compare_sizes(s / 2.0, sc, "greater")
                r.update(s_c=mc, s_c_err=ec, ratio_c=cc["ratio"], ratio_c_err=cc["err"],
                         p_c=cc["p"])
            out.append(r)
    return sorted(out, key=lambda r: (r["D"], r["w"]))


def _minor_label(v, _pos):
    """Log-axis minor ticks: label 2, 3 and 5 times a power of ten only."""
    m = v / 10.0 ** np.floor(np.log10(v))
    return f"{v:g}" if round(m) in (2, 3, 5) and abs(m - round(m)) < 1e-6 else ""


def plot(rr, out):
    """Draw (a) and (b) of ``rows()`` into ``out``; returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 6.6))
    for i, D in enumerate(sorted({r["D"] for r in rr})):
        g = [r for r in rr if r["D"] == D]
        col = f"C{i}"
        w = np.array([r["w"] for r in g])
        a.errorbar(w, [r["s_m"] for r in g], yerr=[r["s_m_err"] for r in g], marker="o",
                   color=col, capsize=2, label=f"D = {D:g} d (n = {sum(r['n'] for r in g)})")
        a.axhline(g[0]["s0"], color=col, ls="--", lw=1)
        b.errorbar(w, [r["ratio"] for r in g], yerr=[r["ratio_err"] for r in g], marker="o",
                   color=col, capsize=2, label=rf"D = {D:g} d: $s_m/s_0$")
        k = [r for r in g if r["open"] is not None]
        if k:  # the 95 % interval counting the unfinished avalanches (s0's error aside)
            # the bar's top is cut at 10 <s>c/2 (an arrow head where it goes on)
            top = [min(r["s_m_ci"][1], 10.0 * r["s_m_c"]) for r in k]
            cut = [(r["w"] - 0.3, t) for r, t in zip(k, top) if t < r["s_m_ci"][1]]
            for ax, div, lab in ((a, 1.0, r"95 % interval, $\langle s\rangle_c/2$ (unfinished counted)"),
                                 (b, g[0]["s0"], None)):
                ax.vlines([r["w"] - 0.3 for r in k], [r["s_m_ci"][0] / div for r in k],
                          [t / div for t in top], color=col, lw=4, alpha=0.3,
                          label=f"D = {D:g} d: {lab}" if lab else None)
                ax.plot([r["w"] - 0.3 for r in k], [r["s_m_c"] / div for r in k], "D",
                        mfc="none", color=col, ms=5)
                ax.plot([x for x, _ in cut], [t / div for _, t in cut], "^", color=col,
                        alpha=0.5, ms=6)
        c = [r for r in g if "ratio_c" in r]
        if c:
            b.errorbar([r["w"] + 0.3 for r in c], [r["ratio_c"] for r in c],
                       yerr=[r["ratio_c_err"] for r in c], marker="s", mfc="none", ls=":",
                       color=col, capsize=2, label=rf"D = {D:g} d: $s_m/s_c$ (control)")
    a.set_ylabel(r"$s_m = \langle s\rangle / 2$ [grains] (dashed: $s_0$)")
    b.axhline(1.0, color="k", ls="--", lw=1)
    b.set_ylabel(r"$s_m / s_0$, $s_m / s_c$")
    for ax, t in zip((a, b), "ab"):
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(FuncFormatter(_minor_label))
        ax.set_xlabel("w [d] (edge-to-edge gap)")
        ax.set_title(f"({t})", loc="left", fontsize=PANEL_SIZE)
        # below the axes: the data reach every corner of them (w = 30 d at the right)
        ax.legend(fontsize=LEGEND_SIZE, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=1)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def main(out):
    rr = rows()
    plot(rr, out)
    for r in rr:
        c = (f", s_m/s_c = {r['ratio_c']:.2f} +- {r['ratio_c_err']:.2f} (p = {r['p_c']:.1g})"
             if "ratio_c" in r else "")
        if r["split"] is not None:
            j = r["split"]
            c += (f"; over {j['n_split']} avalanches: g = {j['g']:.1f} +- {j['g_err']:.1f} "
                  f"grains per orifice jam, g/s0 = {j['g_ratio']:.2f} +- "
                  f"{j['g_ratio_err']:.2f}, k = {j['k']:.2f} jams per orifice per avalanche")
        if r["open"] is not None:  # the runs kept their unfinished avalanches' exits
            lo, hi = r["s_m_ci"]
            c += (f"; open = {r['open']}, s_m 95 % interval {lo:.0f}-{hi:.0f}, over s0 "
                  f"{lo / r['s0']:.1f}-{hi / r['s0']:.1f}")
        print(f"D = {r['D']:g}, w = {r['w']:g} ({r['width']:g} d wide, seeds "
              f"{', '.join(map(str, r['seeds']))}): n = {r['n']}, s_m = {r['s_m']:.1f} +- "
              f"{r['s_m_err']:.1f}, s0 = {r['s0']:.1f} +- {r['s0_err']:.1f}, s_m/s0 = "
              f"{r['ratio']:.2f} +- {r['ratio_err']:.2f} (p = {r['p']:.1g}){c}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else HERE.parent / "figures" / "fig2_validation.png")
