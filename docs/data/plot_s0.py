"""s0(D): the single-orifice avalanche sizes of every docs/data/avalanches_D*.json (the
point "single" of each, every seed pooled), their exponential tails and the fit
<s> = A exp(C D^2) (the paper's Fig. 3b: C = 0.26), drawn with the figure of
``hopperjam validate --avalanches --plot``: (a) P(S > s) at each D, (b) <s> against D
with the fit; with them, as open markers and dash-dotted lines, the other single-orifice
points (one centred orifice in a wider hopper) and the fit through the widest hopper's
point at each D. Sizes in grains, lengths in d. Prints the table of docs/validation.md.

    python docs/data/plot_s0.py [OUT.png]

OUT defaults to docs/figures/s0_D.png.
"""
import json
import sys
from pathlib import Path

import numpy as np

from hopperjam.validate import (censored_mean, exponential_tail, mean_with_error,
                                plot_avalanche_check, pooled_open, pooled_sizes, s0_fit)

HERE = Path(__file__).resolve().parent


def _summary(p):
    """A single-orifice point of a data file, every seed pooled: {D, n, mean, err,
    sizes, seeds, width, open, mean_c}; open: the exits of the runs' unfinished last
    avalanches [grains], where every run kept them (else None), and mean_c = (sum of
    sizes + open)/n, the maximum-likelihood mean of exponential sizes with those
    avalanches right-censored (docs/conventions.md; None without open)."""
    s = pooled_sizes(p)
    m, e = mean_with_error(s)
    o = pooled_open(p)
    return dict(D=float(p["D"]), n=int(s.size), mean=m, err=e, sizes=s.tolist(),
                seeds=[r["seed"] for r in p["runs"]], width=p["width"], open=o,
                mean_c=None if o is None else censored_mean(s, o))


def singles(folder=HERE):
    """[{D, n, mean, err, sizes, seeds, width, tail}], one per data file with a "single"
    point, sorted by D (tail: :func:`~hopperjam.validate.exponential_tail` of the
    sizes)."""
    out = []
    for f in sorted(folder.glob("avalanches_D*.json")):
        p = json.loads(f.read_text())["points"].get("single")
        if p is None:
            continue
        d = _summary(p)
        out.append(dict(d, tail=exponential_tail(np.asarray(d["sizes"], np.int64))))
    return sorted(out, key=lambda r: r["D"])


def wider(folder=HERE):
    """[{D, n, mean, err, sizes, seeds, width, key}]: the other single-orifice points of
    the data files (one centred orifice in a hopper wider than the "single" point's; in
    a file with no "single" point, such as D = 4.5 d's, wider than the narrowest
    "single" point of the other files), sorted by D and width."""
    files = [json.loads(f.read_text())["points"]
             for f in sorted(Path(folder).glob("avalanches_D*.json"))]
    narrowest = min((pts["single"]["width"] for pts in files if "single" in pts),
                    default=0.0)
    out = []
    for pts in files:
        ref = pts["single"]["width"] if "single" in pts else narrowest
        for key, p in pts.items():
            if key == "single" or p["n_orifices"] != 1 or p["width"] <= ref:
                continue
            out.append(dict(_summary(p), key=key))
    return sorted(out, key=lambda r: (r["D"], r["width"]))


def widest(folder=HERE):
    """The widest hopper's single-orifice point at each D, of :func:`singles` and
    :func:`wider`, sorted by D: the series with the least of the hopper's walls in it."""
    best = {}
    for p in singles(folder) + wider(folder):
        if p["D"] not in best or p["width"] > best[p["D"]]["width"]:
            best[p["D"]] = p
    return [best[D] for D in sorted(best)]


def local_slopes(points):
    """[(D1, D2, slope, err)]: ln(<s>2/<s>1)/(D2^2 - D1^2) between neighbouring points
    (C of the fit, between two D only), its error propagated from the two standard
    errors."""
    out = []
    for a, b in zip(points, points[1:]):
        dd = b["D"] ** 2 - a["D"] ** 2
        out.append((a["D"], b["D"], float(np.log(b["mean"] / a["mean"]) / dd),
                    float(np.hypot(a["err"] / a["mean"], b["err"] / b["mean"]) / dd)))
    return out


def fit(single):
    """:func:`~hopperjam.validate.s0_fit` of the points of :func:`singles`."""
    return s0_fit([p["D"] for p in single], [p["mean"] for p in single],
                  [p["err"] for p in single])


def fit_in_place(single, wide):
    """:func:`fit` with the point ``wide`` (of :func:`wider`) in place of the point of
    ``single`` at its D."""
    return fit([dict(q, mean=wide["mean"], err=wide["err"]) if q["D"] == wide["D"] else q
                for q in single])


def _censored(p):
    return (f"unfinished at the end {p['open']}, <s>c = {p['mean_c']:.1f} "
            f"({p['mean_c'] / p['mean']:.3f} <s>)")


def main(out):
    single = singles()
    if len(single) < 2:
        raise SystemExit(f"plot_s0: {len(single)} single-orifice point(s) in {HERE}; "
                         "the fit needs two D or more")
    f = fit(single)
    wide = wider()
    far = widest()
    g_far = (fit(far) if [(p["D"], p["width"]) for p in far]
             != [(p["D"], p["width"]) for p in single] else None)
    plot_avalanche_check({"single": single, "fit": f, "single_wide": wide,
                          "fit_wide": g_far}, out)
    print("| D [d] | seeds | n | <s> +- se [grains] | tail scale / <s> | KS p |")
    for p in single:
        t = p["tail"]
        print(f"| {p['D']:g} | {', '.join(map(str, p['seeds']))} | {p['n']} | "
              f"{p['mean']:.1f} +- {p['err']:.1f} | {t['lam_over_mean']:.2f} | {t['ks_p']:.2f} |")
    for p in single:
        if p["open"] is not None:
            print(f"  D = {p['D']:g}: {_censored(p)}")
    print(f"<s> = A exp(C D^2): C = {f['C']:.3f} +- {f['dC']:.3f}, A = {f['A']:.2f} +- "
          f"{f['dA']:.2f}, chi2/dof = {f['chi2']:.2f}/{f['dof']}  (the paper: C = 0.26)")
    for p in wide:
        print(f"wider hopper: D = {p['D']:g}, {p['width']:g} d wide, seeds "
              f"{', '.join(map(str, p['seeds']))}: n = {p['n']}, <s> = {p['mean']:.1f} +- "
              f"{p['err']:.1f}" + ("" if p["open"] is None else f"; {_censored(p)}"))
        if p["D"] not in {q["D"] for q in single}:
            continue
        g = fit_in_place(single, p)
        print(f"  with it in place of the {single[0]['width']:g} d point: C = {g['C']:.3f} +- "
              f"{g['dC']:.3f}, A = {g['A']:.2f} +- {g['dA']:.2f}, chi2/dof = "
              f"{g['chi2']:.2f}/{g['dof']}")
    print("local slopes ln(s2/s1)/(D2^2 - D1^2): "
          + "; ".join(f"{a:g}-{b:g} d {c:.2f} +- {e:.2f}" for a, b, c, e in local_slopes(single)))
    if g_far is not None:
        print("the widest hopper at each D ("
              + ", ".join(f"{p['D']:g} d: {p['width']:g} d wide" for p in far)
              + f"): C = {g_far['C']:.3f} +- {g_far['dC']:.3f}, A = {g_far['A']:.2f} +- "
              f"{g_far['dA']:.2f}, chi2/dof = {g_far['chi2']:.2f}/{g_far['dof']}; local slopes "
              + "; ".join(f"{a:g}-{b:g} d {c:.2f} +- {e:.2f}" for a, b, c, e in local_slopes(far)))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else HERE.parent / "figures" / "s0_D.png")
