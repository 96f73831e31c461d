"""The form of s0(D): A exp(C D^2) against A (D_c - D)^-gamma
(hopperjam.analysis.S0Forms: maximum likelihood on exponential sizes, AIC) on the
single-orifice sizes of every docs/data/avalanches_D*.json. Two selections: "narrow",
the 20 d wide hopper at each D where there is one (the point "single"; at D = 4.5 d the
40 d wide one, the only single-orifice point), and "all", every single-orifice point of
the D pooled (hoppers 20-50 d wide). An avalanche left unfinished counts as
right-censored where the run kept its exits. The laws' s0 at D = 5 d, where they
part, is printed and stored (s0_at_5). Writes docs/data/s0_forms.json and prints
the table.

    python docs/data/s0_forms.py
"""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from hopperjam.analysis import S0Forms

HERE = Path(__file__).resolve().parent


def selections():
    narrow, pooled = {}, {}
    for f in sorted(HERE.glob("avalanches_D*.json")):
        pts = json.loads(f.read_text())["points"]
        for name, p in pts.items():
            if p["n_orifices"] != 1:
                continue
            n = sum(len(r["sizes"]) for r in p["runs"])
            tot = sum(sum(r["sizes"]) + (r.get("open") or 0) for r in p["runs"])
            a = pooled.setdefault(p["D"], [0, 0.0, []])
            a[0] += n
            a[1] += tot
            a[2].append(f"{f.name}:{name}")
            if name == "single" or (p["D"] not in narrow and
                                    not any(q == "single" for q in pts)):
                narrow[p["D"]] = [n, tot, [f"{f.name}:{name}"]]
    return {"narrow": narrow, "all": pooled}


def main():
    t0 = time.time()
    import platform

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE,
                            capture_output=True, text=True).stdout.strip()
    out = {"description": __doc__.split("\n\n")[0].replace("\n", " "),
           "provenance": {"command": "python docs/data/s0_forms.py",
                          "seeds": "those of the avalanches_D*.json runs",
                          "wall_time": "", "machine": f"{platform.machine()}, "
                          f"{os.cpu_count()} cores", "commit": commit or "not recorded",
                          "date": time.strftime("%Y-%m-%d")},
           "selections": {}}
    for name, sel in selections().items():
        D = sorted(sel)
        f = S0Forms().compute(D=D, n=[sel[d][0] for d in D], total=[sel[d][1] for d in D])
        out["selections"][name] = dict(
            D=D, n=[sel[d][0] for d in D], total=[sel[d][1] for d in D],
            points=[sel[d][2] for d in D],
            forms=[{k: r[k] for k in ("form", "params", "errors", "loglik", "aic",
                                       "delta_aic", "weight")} for r in f.table()],
            best=f.best, decisive=f.decisive, verdict=f.verdict(),
            s0_at_5={fm: float(f.s0(fm, [5.0])[0]) for fm in f.FORMS})
        print(f"{name}: D = {D}, n = {[sel[d][0] for d in D]}")
        for r in f.table():
            ps = ", ".join(f"{k} = {v:.3g} +- {r['errors'][k]:.2g}" for k, v in r["params"].items())
            print(f"  {r['form']:>8}: {ps}; AIC {r['aic']:.1f} (delta {r['delta_aic']:.2f}, "
                  f"weight {r['weight']:.2f})")
        print(f"  {f.verdict()}; at D = 5 d the laws give s0 = "
              + ", ".join(f"{f.s0(fm, [5.0])[0]:.3g} ({fm})" for fm in f.FORMS))
    out["provenance"]["wall_time"] = f"{time.time() - t0:.1f} s (the fits; the runs: see "\
                                      f"the avalanches_D*.json files)"
    (HERE / "s0_forms.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
