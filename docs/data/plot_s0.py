"""s0(D): the single-orifice avalanche sizes of every docs/data/avalanches_D*.json (the
point "single" of each, every seed pooled), their exponential tails and the fit
<s> = A exp(C D^2) (the paper's Fig. 3b: C = 0.26), drawn with the figure of
``hopperjam validate --avalanches --plot``: (a) P(S > s) at each D, (b) <s> against D
with the fit; with them, as open markers and dash-dotted lines, the other single-orifice
points (one centred orifice in a wider hopper). Sizes in grains, lengths in d. Prints
the table of docs/validation.md.

    python docs/data/plot_s0.py [OUT.png]

OUT defaults to docs/figures/s0_D.png.
"""
import json
import sys
from pathlib import Path

import numpy as np

from hopperjam.validate import (exponential_tail, mean_with_error, plot_avalanche_check,
                                pooled_sizes, s0_fit)

HERE = Path(__file__).resolve().parent


def _summary(p):
    """A single-orifice point of a data file, every seed pooled: {D, n, mean, err,
    sizes, seeds, width}."""
    s = pooled_sizes(p)
    m, e = mean_with_error(s)
    return dict(D=float(p["D"]), n=int(s.size), mean=m, err=e, sizes=s.tolist(),
                seeds=[r["seed"] for r in p["runs"]], width=p["width"])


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
    the data files (one centred orifice in a hopper wider than the "single" point's),
    sorted by D and width."""
    out = []
    for f in sorted(folder.glob("avalanches_D*.json")):
        pts = json.loads(f.read_text())["points"]
        for key, p in pts.items():
            if (key == "single" or p["n_orifices"] != 1 or "single" not in pts
                    or p["width"] <= pts["single"]["width"]):
                continue
            out.append(dict(_summary(p), key=key))
    return sorted(out, key=lambda r: (r["D"], r["width"]))


def fit(single):
    """:func:`~hopperjam.validate.s0_fit` of the points of :func:`singles`."""
    return s0_fit([p["D"] for p in single], [p["mean"] for p in single],
                  [p["err"] for p in single])


def fit_in_place(single, wide):
    """:func:`fit` with the point ``wide`` (of :func:`wider`) in place of the point of
    ``single`` at its D."""
    return fit([dict(q, mean=wide["mean"], err=wide["err"]) if q["D"] == wide["D"] else q
                for q in single])


def main(out):
    single = singles()
    if len(single) < 2:
        raise SystemExit(f"plot_s0: {len(single)} single-orifice point(s) in {HERE}; "
                         "the fit needs two D or more")
    f = fit(single)
    wide = wider()
    plot_avalanche_check({"single": single, "fit": f, "single_wide": wide}, out)
    print("| D [d] | seeds | n | <s> +- se [grains] | tail scale / <s> | KS p |")
    for p in single:
        t = p["tail"]
        print(f"| {p['D']:g} | {', '.join(map(str, p['seeds']))} | {p['n']} | "
              f"{p['mean']:.1f} +- {p['err']:.1f} | {t['lam_over_mean']:.2f} | {t['ks_p']:.2f} |")
    print(f"<s> = A exp(C D^2): C = {f['C']:.3f} +- {f['dC']:.3f}, A = {f['A']:.2f} +- "
          f"{f['dA']:.2f}, chi2/dof = {f['chi2']:.2f}/{f['dof']}  (the paper: C = 0.26)")
    for p in wide:
        print(f"wider hopper: D = {p['D']:g}, {p['width']:g} d wide, seeds "
              f"{', '.join(map(str, p['seeds']))}: n = {p['n']}, <s> = {p['mean']:.1f} +- "
              f"{p['err']:.1f}")
        g = fit_in_place(single, p)
        print(f"  with it in place of the {single[0]['width']:g} d point: C = {g['C']:.3f} +- "
              f"{g['dC']:.3f}, A = {g['A']:.2f} +- {g['dA']:.2f}, chi2/dof = "
              f"{g['chi2']:.2f}/{g['dof']}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else HERE.parent / "figures" / "s0_D.png")
