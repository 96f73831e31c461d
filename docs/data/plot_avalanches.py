"""Draw the avalanche-size figure of one of docs/data/avalanches_*.json (the runs of
``hopperjam validate --avalanches`` at one D, every seed pooled), with the figure of
``validate --avalanches --plot``: P(S > s) of each point, and s_m/s0 and s_c/s0 against
the gap w. Sizes in grains, lengths in d. Prints each point's ratio as docs/validation.md
gives it.

    python docs/data/plot_avalanches.py [DATA.json [OUT.png]]

DATA defaults to avalanches_D3.json; OUT to docs/figures/<DATA's stem>.png.
"""
import json
import sys
from pathlib import Path

from hopperjam.validate import (compare_sizes, enhancement, mean_with_error, plot_avalanche_check,
                                pooled_sizes)

HERE = Path(__file__).resolve().parent


def ratios(data):
    """The figure's numbers from the data file ``data``: {"single": [...], "double":
    [...], "control": [...], "wide": [...]}, the form ``plot_avalanche_check`` draws
    ("wide": one centred orifice in a hopper wider than the single point's, its mean
    size and its ratio to s0 with the two-sided rank test's p)."""
    pts = json.loads(Path(data).read_text())["points"]
    s0 = pooled_sizes(pts["single"])
    m, e = mean_with_error(s0)
    res = {"single": [dict(D=pts["single"]["D"], n=int(s0.size), mean=m, err=e,
                           sizes=s0.tolist())], "double": [], "control": [], "wide": []}
    for key, p in sorted(pts.items(), key=lambda kv: kv[1].get("w", 0.0)):
        if key == "single":
            continue
        s = pooled_sizes(p)
        if p["n_orifices"] == 1:
            # one centred orifice in a wider hopper: that of the two-orifice point whose
            # width 2 D + w + 12 d it has (validate --avalanches' rule)
            c = compare_sizes(s, s0, "two-sided")
            mw, ew = mean_with_error(s)
            res["wide"].append(dict(w=p["width"] - 2 * p["D"] - 12.0, width=p["width"],
                                    n=int(s.size), sizes=s.tolist(), mean=mw, err=ew,
                                    ratio_s0=c["ratio"], ratio_s0_err=c["err"], p=c["p"]))
        elif p.get("open_orifices") is not None:
            c = compare_sizes(s, s0, "two-sided")
            res["control"].append(dict(w=p["w"], n=int(s.size), sizes=s.tolist(),
                                       ratio_s0=c["ratio"], ratio_s0_err=c["err"]))
        else:
            en = enhancement(s, s0)
            res["double"].append(dict(w=p["w"], n=int(s.size), sizes=s.tolist(),
                                      ratio=en["ratio"], ratio_err=en["err"]))
    return res


def main(data, out):
    res = ratios(data)
    plot_avalanche_check(res, out)
    r = res["single"][0]
    print(f"single D = {r['D']:g}: n = {r['n']}, s0 = {r['mean']:.1f} +- {r['err']:.1f}")
    for r in res["double"]:
        print(f"w = {r['w']:g}: n = {r['n']}, s_m/s0 = {r['ratio']:.2f} +- {r['ratio_err']:.2f}")
    for r in res["control"]:
        print(f"control w = {r['w']:g}: n = {r['n']}, s_c/s0 = {r['ratio_s0']:.2f} +- "
              f"{r['ratio_s0_err']:.2f}")
    for r in res["wide"]:
        print(f"one centred orifice, {r['width']:g} d wide: n = {r['n']}, <s> = "
              f"{r['mean']:.1f} +- {r['err']:.1f}, s/s0 = {r['ratio_s0']:.2f} +- "
              f"{r['ratio_s0_err']:.2f} (two-sided p = {r['p']:.2g})")


if __name__ == "__main__":
    data = Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "avalanches_D3.json"
    main(data, sys.argv[2] if len(sys.argv) > 2 else HERE.parent / "figures" / f"{data.stem}.png")
