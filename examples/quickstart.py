"""hopperjam as a library: a tiny two-orifice hopper filled, three avalanches, a table
and a figure (about 20 s on one core). Run: python examples/quickstart.py [OUT_DIR]"""
import sys

import matplotlib.pyplot as plt

import hopperjam as hj

out = sys.argv[1] if len(sys.argv) > 1 else "runs/quickstart"
cfg = hj.load_config({  # lengths in d, times in tau = sqrt(d/g)
    "contact": {"kn": 2e5, "dt": 5e-5},
    "hopper": {"width": 12.0, "wall_height": 14.4, "D": 2.5, "n_orifices": 2, "w": 3.0},
    "fill": {"height": 9.6, "seed": 1, "ke_threshold": 1e-5, "t_max": 40.0},
    "run": {"seed": 3}})
run = hj.Run.create(out, cfg)
fill = run.fill(threads=1, progress=False)
print(f"fill: settled {fill.settled}, {fill.n_grains} grains, height {fill.height:.2f} d")
run.discharge(n_avalanches=3, progress=False)
av = run.avalanches()                       # one row per avalanche
per = run.avalanches(per_orifice=True)      # one row per avalanche and orifice
print(av[["idx", "size", "duration"]])
print(per.pivot(index="idx", columns="orifice", values="size"))
fig, ax = plt.subplots()
ax.bar(av["idx"], av["size"])
ax.set(xlabel="avalanche", ylabel="size s [grains]")
fig.savefig(f"{out}/sizes.png")
print(f"wrote {out}/sizes.png")
