"""The free surface of a long two-orifice run, before and after the level reinsertion.

    python docs/data/plot_surface.py --from-runs OLD/results.sqlite NEW/results.sqlite
        writes docs/data/surface_D3_w20.json from the two runs' surface tables
    python docs/data/plot_surface.py
        draws docs/figures/surface_D3_w20.png from that file

The runs: the quick study preset's two-orifice hopper (36 d wide, walls 22 d, filled to
18 d), D = 3 d, w = 20 d, fill seed 1 and run seed 1, one core each; "before":
protocol.reinsert = "random" (the old rule) with surface_margin = 0 and surface_range_max
= 30 d, so that only the walls' top stops it; "after": the default "level" rule and
bounds, run for 1000 tau of discharge. Heights in d, times in tau since the opening.
"""
import json
import sqlite3
import sys
from pathlib import Path

from hopperjam.plotting import LEGEND_SIZE, NOTE_SIZE, PANEL_SIZE

HERE = Path(__file__).resolve().parent
DATA = HERE / "surface_D3_w20.json"
FIG = HERE.parent / "figures" / "surface_D3_w20.png"


def read_run(path):
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    rows = con.execute("SELECT time, mean, lowest, highest, heights FROM surface "
                       "WHERE run_id = (SELECT MAX(run_id) FROM runs) ORDER BY rowid").fetchall()
    cfg = con.execute("SELECT config FROM runs ORDER BY run_id DESC LIMIT 1").fetchone()[0]
    n_av = con.execute("SELECT COUNT(*) FROM avalanches").fetchone()[0]
    status = con.execute("SELECT status FROM runs ORDER BY run_id DESC LIMIT 1").fetchone()[0]
    con.close()
    t0 = rows[0][0]
    ref = json.loads(rows[0][4])
    dev = [max(abs(a - b) for a, b in zip(json.loads(r[4]), ref)) for r in rows]
    return dict(t=[round(r[0] - t0, 4) for r in rows], mean=[round(r[1], 3) for r in rows],
                lowest=[round(r[2], 3) for r in rows], highest=[round(r[3], 3) for r in rows],
                max_dev_from_start=[round(v, 3) for v in dev], start_profile=ref,
                last_profile=json.loads(rows[-1][4]), avalanches=n_av, status=status,
                config=cfg)


def from_runs(old, new, note):
    d = dict(description=__doc__.strip(), provenance=dict(notes=note),
             before=read_run(old), after=read_run(new))
    DATA.write_text(json.dumps(d, indent=1) + "\n")
    print("wrote", DATA)


def draw():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = json.loads(DATA.read_text())
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8), gridspec_kw=dict(width_ratios=[2, 1]))
    ax = axs[0]
    for key, col, lab in (("before", "C3", "random x (old rule)"),
                          ("after", "C0", "level (new rule)")):
        r = d[key]
        ax.fill_between(r["t"], r["lowest"], r["highest"], color=col, alpha=0.25, lw=0)
        ax.plot(r["t"], r["mean"], color=col, lw=1.2, label=f"{lab}: mean, lowest-highest")
    wall = 22.42
    ax.axhline(wall, color="k", lw=1)
    ax.text(5, wall + 0.2, "top of the side walls", fontsize=NOTE_SIZE, va="bottom")
    ax.set_xlabel("t since the opening [τ]")
    ax.set_ylabel("free surface height [d]")
    ax.set_ylim(12, 24.5)
    ax.legend(fontsize=LEGEND_SIZE, loc="lower right")
    ax.set_title("D = 3 d, w = 20 d, hopper 36 d wide, filled to 18 d", fontsize=PANEL_SIZE)
    ax = axs[1]
    for key, col in (("before", "C3"), ("after", "C0")):
        r = d[key]
        x = [k + 0.5 for k in range(len(r["last_profile"]))]
        ax.plot(x, r["last_profile"], color=col,
                label=f"{key}: t = {r['t'][-1]:.0f} τ")
    x = [k + 0.5 for k in range(len(d["after"]["start_profile"]))]
    ax.plot(x, d["after"]["start_profile"], color="0.4", ls="--", label="at the opening")
    ax.axhline(wall, color="k", lw=1)
    for c in (6.5, 29.5):  # the orifices: D = 3 d centred 11.5 d either side of the middle
        ax.axvspan(c - 1.5, c + 1.5, ymax=0.06, color="k", alpha=0.6, lw=0)
    ax.text(6.5, 12.9, "orifices", fontsize=NOTE_SIZE, ha="left", va="bottom")
    ax.set_xlabel("x [d] (from the left wall)")
    ax.set_ylabel("height [d]")
    ax.set_ylim(12, 24.5)
    ax.legend(fontsize=LEGEND_SIZE, loc="lower right")
    ax.set_title("surface profile, last record", fontsize=PANEL_SIZE)
    fig.tight_layout()
    FIG.parent.mkdir(exist_ok=True)
    fig.savefig(FIG, dpi=150)
    print("wrote", FIG)


if __name__ == "__main__":
    if len(sys.argv) >= 4 and sys.argv[1] == "--from-runs":
        from_runs(sys.argv[2], sys.argv[3], " ".join(sys.argv[4:]))
    else:
        draw()
