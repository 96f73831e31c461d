"""The arches of small one-orifice runs at D = 3, 4, 5 d against To, Lai & Pak's
restricted random walk (hopperjam.analysis.ArchWalk): docs/data/arches.json and
docs/figures/arches.png. Notes: docs/notes/2026-12-24-arches.md.

    python docs/data/arches.py --make RUN_DIR ... [--wall-time TEXT]  # writes arches.json
    python docs/data/arches.py                                         # draws the figure

--make reads each run folder's arches (Run.arches()) and its avalanches, keeps one row per
arch (n, span, height, aspect ratio, the end grains' centres from the orifice's edges, the
arch-vector angles), and adds the model's numbers (ArchWalk, seed 0) at the runs' D and
on a grid of D.
"""
import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "arches.json"
FIG = HERE.parent / "figures" / "arches.png"
MODEL_D = [1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 6.0]
N_WALKS = 200_000


def _commit():
    try:
        return subprocess.run(["git", "-C", str(HERE), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "not recorded"


def run_entry(path):
    import hopperjam as hj
    from hopperjam.analysis.arches import arch_stats

    run = hj.Run.open(path)
    cfg = run.config
    (left, right), = cfg.geometry().orifice_edges()
    av = run.avalanches()
    rows, missing = [], 0
    for a in run.arches():
        if a["method"] != "boundary":
            missing += 1
            continue
        g = np.asarray(a["grains"], float)
        n, span, height, aspect, ang = arch_stats(g[:, 1], g[:, 2])
        rows.append(dict(avalanche=a["avalanche"], time=round(a["time"], 4), n=int(n),
                         span=round(span, 4), height=round(height, 4),
                         aspect=None if not math.isfinite(aspect) else round(aspect, 4),
                         left_end=round(float(g[0, 1] - left), 4),
                         right_end=round(float(g[-1, 1] - right), 4),
                         convex=bool(np.all(np.diff(ang) < 0.0)),
                         angles=[round(float(v), 2) for v in ang]))
    s = run.summary()
    return dict(D=float(cfg.hopper.D), width=float(cfg.hopper.width),
                fill_height=float(cfg.fill.height), kn=float(cfg.contact.kn),
                dt=float(cfg.contact.dt), p=float(cfg.grains.p), mu=float(cfg.contact.mu),
                fill_seed=int(cfg.fill.seed), run_seed=int(cfg.run.seed),
                status=s["status"], discharge_time=round(float(s["checkpoint_time"]), 2),
                exits=int(sum(s["exits"])),
                n_avalanches=int(len(av)), sizes=[int(v) for v in av["size"]],
                arches=rows, arches_not_found=missing)


def model_entry(Ds, reach=(-1.0, 0.0)):
    from hopperjam.analysis import ArchWalk

    m = ArchWalk(D=sorted(set(MODEL_D) | set(Ds)), n_walks=N_WALKS, seed=0,
                 reach=reach).compute()
    out = dict(n_walks=N_WALKS, seed=0, reach=list(reach), rows=[])
    for r in m.table():
        row = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in r.items()}
        if r["D"] in Ds:
            v, p = m.n_distribution(r["D"])
            row["n_distribution"] = {str(int(a)): round(float(b), 6) for a, b in zip(v, p)
                                     if b >= 1e-6}
            e, h = m.angle_histogram(r["D"], bins=18)
            row["angle_density"] = [round(float(x), 6) for x in h]
        out["rows"].append(row)
    return out


def make(paths, wall_time):
    runs = [run_entry(p) for p in paths]
    Ds = [r["D"] for r in runs]
    d = dict(
        description=("Arches stored at the jams of small one-orifice runs (tests/tiny.py's "
                     "soft contacts) and To, Lai & Pak's restricted random walk as "
                     "hopperjam.analysis.ArchWalk states it; lengths in d, angles in degrees, "
                     "left_end / right_end: the end grains' centres less the orifice's left "
                     "/ right edge"),
        provenance=dict(command="python docs/data/arches.py --make " + " ".join(
                            f"<run D={r['D']:g}>" for r in runs),
                        seeds="fill seed 1, run seed 7 (each run); model seed 0",
                        wall_time=wall_time,
                        machine="the development machine: 2 cores (shared with a study), "
                                "Python 3.11, nice 10, 1 thread",
                        commit=_commit(), date="2026-12-24"),
        runs=runs, model=model_entry(Ds), model_flat=model_entry(Ds, (0.0, 1.0)))
    OUT.write_text(json.dumps(d, indent=1) + "\n")
    print(f"wrote {OUT}")


def summary(run):
    """Per run: arches, means and standard errors of n, span, aspect; mean size."""
    a = run["arches"]

    def me(k):
        v = np.array([x[k] for x in a if x[k] is not None], float)
        return (float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size))) if v.size > 1 else (
            math.nan, math.nan)
    sizes = np.asarray(run["sizes"], float)
    inside = sum(1 for x in a if 0.0 <= x["left_end"] <= 0.5 and -0.5 <= x["right_end"] <= 0.0)
    flat = sum(1 for x in a if -0.5 <= x["left_end"] <= 0.0 and 0.0 <= x["right_end"] <= 0.5)
    return dict(D=run["D"], n_arches=len(a), n=me("n"), span=me("span"), height=me("height"),
                aspect=me("aspect"),
                aspect_median=float(np.median([x["aspect"] for x in a if x["aspect"] is not None]))
                if a else math.nan,
                mean_size=float(sizes.mean()) if sizes.size else math.nan,
                size_err=float(sizes.std(ddof=1) / math.sqrt(sizes.size)) if sizes.size > 1 else math.nan,
                n_avalanches=int(sizes.size), ends_in_reach=inside, ends_beside=flat,
                convex=sum(1 for x in a if x["convex"]))


def plot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = json.loads(OUT.read_text())
    fig, axs = plt.subplots(1, 3, figsize=(13, 3.8))
    m = d["model"]["rows"]
    axs[0].semilogy([r["D"] for r in m], [r["J"] for r in m], "o-", ms=4,
                    label="walk model: J(D)")
    sims = [summary(r) for r in d["runs"]]
    axs[0].semilogy([s["D"] for s in sims], [1.0 / s["mean_size"] for s in sims], "s",
                    label="runs: 1 / <s> (per grain)")
    axs[0].set_xlabel("D [d]")
    axs[0].set_ylabel("jamming probability")
    axs[0].legend(fontsize=8)
    for r in d["runs"]:
        n = np.array([a["n"] for a in r["arches"]])
        if n.size:
            v, c = np.unique(n, return_counts=True)
            axs[1].plot(v, c / n.size, "s-", label=f"runs, D = {r['D']:g}")
    for r in m:
        if "n_distribution" in r:
            v = sorted(int(k) for k in r["n_distribution"])
            axs[1].plot(v, [r["n_distribution"][str(k)] for k in v], "o--",
                        label=f"model, D = {r['D']:g}")
    axs[1].set_xlabel("grains in the arch n")
    axs[1].set_ylabel("fraction")
    axs[1].legend(fontsize=7)
    edges = np.linspace(-90, 90, 19)
    for r in d["runs"]:
        ang = np.concatenate([a["angles"] for a in r["arches"]] or [np.zeros(0)])
        if ang.size:
            h, _ = np.histogram(ang, bins=edges, density=True)
            axs[2].step(edges[:-1], h, where="post", label=f"runs, D = {r['D']:g}")
    for r in m:
        if "angle_density" in r:
            axs[2].step(edges[:-1], r["angle_density"], where="post", ls="--",
                        label=f"model, D = {r['D']:g}")
    axs[2].set_xlabel("arch vector angle [deg]")
    axs[2].set_ylabel("density [1/deg]")
    axs[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(FIG, dpi=110)
    print(f"wrote {FIG}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--make", nargs="+", metavar="RUN_DIR")
    ap.add_argument("--wall-time", default="not recorded")
    a = ap.parse_args(argv)
    if a.make:
        make(a.make, a.wall_time)
    else:
        plot()
    return 0


if __name__ == "__main__":
    sys.exit(main())
