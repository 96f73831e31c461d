"""Do the fills of one point agree? The single-orifice D = 4 d avalanches of
docs/data/avalanches_D4.json (every "single*" point: hoppers 20, 30, 40 and 50 d wide, one
run per fill), fill by fill. Prints the table and the tests of docs/validation.md
("Fills at D = 4 d"):

* the dispersion of the fill means, T = sum_f n_f (m_f - m)^2 / m^2 (m: the pooled
  mean; for exponential sizes with one common mean each term is about chi^2_1), and its
  p-value by simulation: exponential sizes with the fills' n, ``N_SIM`` sets;
* the same p-value with the pooled sizes shuffled among the fills instead (no assumption
  on the sizes' distribution);
* the Kruskal-Wallis test across fills and <s>'s standard error counted over fills
  (:func:`hopperjam.analysis.core.fill_spread`);
* order within a fill: the mean autocorrelation of the sizes at lags 1-10 about the
  fill's own mean, against ``N_PERM`` shuffles within each fill (a fill whose mean
  drifts gives a positive one; a fill with a constant mean of its own does not);
* a trend within each fill: Spearman's rank correlation of size with avalanche index;
* the fit <s> = A exp(C D^2) with D = 4 d as every fill pooled, its error over fills.

Sizes in grains, widths in d.

    python docs/data/fills.py [OUT.png]

OUT (the figure, :func:`plot`) defaults to docs/figures/fills_D4.png.
"""
import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats

from hopperjam.analysis.core import fill_spread, mean_with_error
from hopperjam.plotting import LEGEND_SIZE, NOTE_SIZE, PANEL_SIZE

HERE = Path(__file__).resolve().parent
N_SIM = 20000
N_PERM = 2000
LAGS = 10
SEED = 2026


def fills(folder=HERE):
    """[{width, seed, sizes}]: every fill of the single-orifice D = 4 d points, in the
    order of the data file (width, then seed)."""
    pts = json.loads((Path(folder) / "avalanches_D4.json").read_text())["points"]
    out = []
    for key, p in pts.items():
        if key.startswith("single") and p.get("n_orifices", 1) == 1:
            out += [dict(width=float(p["width"]), seed=int(r["seed"]),
                         sizes=np.asarray(r["sizes"], float)) for r in p["runs"]]
    return sorted(out, key=lambda f: (f["width"], f["seed"]))


def dispersion(groups) -> float:
    """T = sum_f n_f (m_f - m)^2 / m^2 of the size arrays ``groups``."""
    n = np.array([g.size for g in groups], float)
    m_f = np.array([g.mean() for g in groups])
    m = float(np.sum(n * m_f) / n.sum())
    return float(np.sum(n * (m_f - m) ** 2) / m ** 2)


def dispersion_p(groups, n_sim=N_SIM, seed=SEED) -> float:
    """P(T >= T observed) for exponential sizes with one common mean and the fills' n
    (T does not depend on that mean), by ``n_sim`` simulated sets."""
    rng = np.random.default_rng(seed)
    t_obs = dispersion(groups)
    sizes = [g.size for g in groups]
    hits = sum(dispersion([rng.exponential(1.0, k) for k in sizes]) >= t_obs
               for _ in range(n_sim))
    return hits / n_sim


def dispersion_perm_p(groups, n_perm=N_SIM, seed=SEED) -> float:
    """P(T >= T observed) when the pooled sizes are dealt out to the fills at random
    (``n_perm`` shuffles; no assumption on the sizes' distribution)."""
    rng = np.random.default_rng(seed)
    t_obs = dispersion(groups)
    pooled = np.concatenate(groups)
    cuts = np.cumsum([g.size for g in groups])[:-1]
    hits = sum(dispersion(np.split(rng.permutation(pooled), cuts)) >= t_obs
               for _ in range(n_perm))
    return hits / n_perm


def order_acf(groups, lags=LAGS) -> float:
    """The mean over lags 1..``lags`` of the sizes' autocorrelation about each fill's own
    mean, the fills pooled (lagged products summed over fills, over the pooled variance)."""
    num, cnt, var, nv = np.zeros(lags), np.zeros(lags), 0.0, 0
    for g in groups:
        x = g - g.mean()
        var, nv = var + float(x @ x), nv + x.size
        for k in range(1, min(lags, x.size - 1) + 1):
            num[k - 1] += float(x[:-k] @ x[k:])
            cnt[k - 1] += x.size - k
    ok = cnt > 0
    return float(np.mean(num[ok] / cnt[ok]) / (var / nv))


def order_p(groups, n_perm=N_PERM, seed=SEED) -> tuple[float, float]:
    """(observed :func:`order_acf`, the fraction of ``n_perm`` shuffles within each fill
    whose value is at least as large)."""
    rng = np.random.default_rng(seed)
    obs = order_acf(groups)
    hits = sum(order_acf([rng.permutation(g) for g in groups]) >= obs for _ in range(n_perm))
    return obs, hits / n_perm


def fit_with_fills(folder=HERE, D4=None) -> dict:
    """<s> = A exp(C D^2) (:func:`hopperjam.validate.s0_fit`) through the single points
    of D = 3 and 3.5 d (20 d hoppers; their fills agree, so their errors count
    avalanches) and D = 4 d with every fill of :func:`fills` pooled, its error counted
    over fills (``D4``: (mean, se), made here when None). Returns the fit's dict."""
    from hopperjam.validate import pooled_sizes, s0_fit

    D, s, ds = [], [], []
    for name, d in (("avalanches_D3.json", 3.0), ("avalanches_D35.json", 3.5)):
        p = json.loads((Path(folder) / name).read_text())["points"]["single"]
        m, e = mean_with_error(pooled_sizes(p))
        D, s, ds = D + [d], s + [m], ds + [e]
    if D4 is None:
        groups = [f["sizes"] for f in fills(folder)]
        D4 = (mean_with_error(np.concatenate(groups))[0], fill_spread(groups)["se"])
    return s0_fit(D + [4.0], s + [D4[0]], ds + [D4[1]])


def summary(folder=HERE) -> dict:
    """Everything the script prints: {fills: [{width, seed, n, mean, se, rho, rho_p}],
    n, mean, se (over avalanches), se_fills, kw_p, T, T_p (exponential sizes), T_perm_p
    (shuffled sizes), cv (std / mean of the pooled sizes; 1 for exponential ones), acf,
    acf_p, fit (:func:`fit_with_fills`)}."""
    fs = fills(folder)
    groups = [f["sizes"] for f in fs]
    rows = []
    for f in fs:
        m, e = mean_with_error(f["sizes"])
        rho, rho_p = stats.spearmanr(np.arange(f["sizes"].size), f["sizes"])
        rows.append(dict(width=f["width"], seed=f["seed"], n=int(f["sizes"].size), mean=m,
                         se=e, rho=float(rho), rho_p=float(rho_p)))
    pooled = np.concatenate(groups)
    m, e = mean_with_error(pooled)
    spread = fill_spread(groups)
    acf, acf_p = order_p(groups)
    fit = fit_with_fills(folder, (m, spread["se"]))
    return dict(fit=fit, fills=rows, n=int(pooled.size), mean=m, se=e, se_fills=spread["se"],
                kw_p=spread["p"], T=dispersion(groups), T_p=dispersion_p(groups),
                T_perm_p=dispersion_perm_p(groups), cv=float(pooled.std(ddof=1) / m), acf=acf,
                acf_p=acf_p)


def plot(s, path):
    """The figure: each fill's <s> with its standard error, by hopper width, against the
    pooled mean with its error over avalanches (dark band) and over fills (light band).
    ``s``: :func:`summary`'s dict. Writes ``path`` and returns the Figure."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6), constrained_layout=True)
    rows = s["fills"]
    x = np.arange(len(rows))
    ax.axhspan(s["mean"] - s["se_fills"], s["mean"] + s["se_fills"], color="0.9",
               label=f"pooled <s> +- se over fills ({s['se_fills']:.0f})")
    ax.axhspan(s["mean"] - s["se"], s["mean"] + s["se"], color="0.75",
               label=f"+- se over avalanches ({s['se']:.0f})")
    ax.axhline(s["mean"], color="k", lw=0.8)
    colors = {w: f"C{i}" for i, w in enumerate(sorted({r["width"] for r in rows}))}
    for w, c in colors.items():
        k = [i for i, r in enumerate(rows) if r["width"] == w]
        ax.errorbar(x[k], [rows[i]["mean"] for i in k], [rows[i]["se"] for i in k], fmt="o",
                    color=c, capsize=3, label=f"hopper {w:g} d wide")
    ax.set_xticks(x, [f"seed {r['seed']}\nn = {r['n']}" for r in rows], fontsize=NOTE_SIZE)
    ax.set_ylabel("<s> of the fill [grains]")
    ax.set_title(f"one orifice, D = 4 d: {len(rows)} fills (spread p = {s['T_perm_p']:.3f})",
                 fontsize=10)
    ax.legend(fontsize=LEGEND_SIZE, loc="upper left")
    fig.savefig(path, dpi=120)
    return fig


def sentences(s) -> str:
    """docs/validation.md's sentences on the fills, from :func:`summary`'s dict (the
    test of the docs reads them back)."""
    f = s["fit"]
    return (f"Over the {len(s['fills'])} fills (n = {s['n']}): <s> = {s['mean']:.1f} grains, "
            f"se {s['se']:.1f} over avalanches and {s['se_fills']:.1f} over fills. The "
            f"dispersion of the fill means is T = {s['T']:.1f} ({len(s['fills']) - 1} dof): "
            f"p = {s['T_p']:.3f} for exponential sizes ({N_SIM} simulated sets), "
            f"{s['T_perm_p']:.3f} with the sizes shuffled among the fills (std/mean of the "
            f"sizes {s['cv']:.2f}); Kruskal-Wallis p = {s['kw_p']:.3f}. Within a fill the "
            f"sizes {'keep no order' if s['acf_p'] >= 0.05 else 'drift'}: their mean "
            f"autocorrelation at lags 1-{LAGS} is "
            f"{s['acf']:+.3f}, p = {s['acf_p']:.2f} ({N_PERM} shuffles within fills). With "
            f"D = 4 d as every fill pooled and its error over fills, the fit gives "
            f"C = {f['C']:.3f} +- {f['dC']:.3f}, A = {f['A']:.2f} +- {f['dA']:.2f}, "
            f"chi2/dof = {f['chi2']:.2f}/{f['dof']}.")


def main():
    s = summary()
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else HERE.parent / "figures" / "fills_D4.png"
    plot(s, out)
    print("| hopper width [d] | seed | n | <s> +- se [grains] | trend: Spearman rho (p) |")
    print("| --- | --- | --- | --- | --- |")
    for r in s["fills"]:
        print(f"| {r['width']:g} | {r['seed']} | {r['n']} | {r['mean']:.0f} +- {r['se']:.0f} | "
              f"{r['rho']:+.2f} ({r['rho_p']:.2f}) |")
    print()
    print(sentences(s))


if __name__ == "__main__":
    main()
