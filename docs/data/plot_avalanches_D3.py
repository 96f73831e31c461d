"""Draw docs/figures/avalanches_D3.png from docs/data/avalanches_D3.json (the D = 3 d
runs of ``hopperjam validate --avalanches``, every seed pooled), with the figure of
``validate --avalanches --plot``: P(S > s) of each point, and s_m/s0 and s_c/s0 against
the gap w. Sizes in grains, lengths in d.

    python docs/data/plot_avalanches_D3.py [OUT.png]
"""
import json
import sys
from pathlib import Path

import numpy as np

from hopperjam.validate import compare_sizes, enhancement, mean_with_error, plot_avalanche_check

HERE = Path(__file__).resolve().parent


def pooled(point):
    return np.concatenate([np.asarray(r["sizes"], np.int64) for r in point["runs"]])


def main(out):
    pts = json.loads((HERE / "avalanches_D3.json").read_text())["points"]
    s0 = pooled(pts["single"])
    m, e = mean_with_error(s0)
    res = {"single": [dict(D=pts["single"]["D"], n=int(s0.size), mean=m, err=e,
                           sizes=s0.tolist())], "double": [], "control": []}
    for key, p in sorted(pts.items(), key=lambda kv: kv[1].get("w", 0.0)):
        if key == "single":
            continue
        s = pooled(p)
        if p.get("open_orifices") is not None:
            c = compare_sizes(s, s0, "two-sided")
            res["control"].append(dict(w=p["w"], n=int(s.size), sizes=s.tolist(),
                                       ratio_s0=c["ratio"], ratio_s0_err=c["err"]))
        else:
            en = enhancement(s, s0)
            res["double"].append(dict(w=p["w"], n=int(s.size), sizes=s.tolist(),
                                      ratio=en["ratio"], ratio_err=en["err"]))
    plot_avalanche_check(res, out)
    for r in res["double"]:
        print(f"w = {r['w']:g}: n = {r['n']}, s_m/s0 = {r['ratio']:.2f} +- {r['ratio_err']:.2f}")
    for r in res["control"]:
        print(f"control w = {r['w']:g}: n = {r['n']}, s_c/s0 = {r['ratio_s0']:.2f} +- "
              f"{r['ratio_s0_err']:.2f}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else HERE.parent / "figures" / "avalanches_D3.png")
