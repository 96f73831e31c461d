"""Discharge through the D ~ 8 orifice of the shared settled hopper: hopperjam vs LAMMPS.

Both codes start from the same state (plug deleted) and run ``--tau`` tau without
reinsertion (no grain falls out of the box within 3 tau). Every ``--every`` steps
the grains whose centre is below the bottom (z < 0) are counted; the rate W
[grains/tau] is the slope of that count after ``--skip`` tau, with a Poisson
error sqrt(N)/T.

    python benchmarks/discharge_vs_lammps.py [--tau 3] [--skip 1]
"""
import argparse
import math

import numba
import numpy as np

from hopperjam import lammps_ref as L
from hopperjam.engine import Engine
from hopperjam.io.lammps_data import read_data
from hopperjam.state import GRAIN, PLUG


def rate(times, counts, skip):
    sel = times >= skip
    t, c = times[sel], counts[sel]
    slope = np.polyfit(t, c, 1)[0]
    n = c[-1] - c[0]
    return slope, math.sqrt(max(n, 1)) / (t[-1] - t[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tau", type=float, default=3.0)
    ap.add_argument("--skip", type=float, default=1.0)
    ap.add_argument("--every", type=int, default=2000)
    a = ap.parse_args(argv)
    st = read_data(L.default_bench_data())
    st.remove(st.kind == PLUG)
    dt = 2.5e-5
    nsteps = int(round(a.tau / dt / a.every)) * a.every
    grain = st.kind == GRAIN
    ref = L.lammps_run(st.copy(), None, nsteps, threads=2, sample_every=a.every)
    gpid = set(st.pid[grain].tolist())
    gcol = np.array([p in gpid for p in ref["pid"]])
    lt = np.asarray(ref["traj_steps"]) * dt
    lc = (np.asarray(ref["traj_z"])[:, gcol] < 0).sum(axis=1)
    numba.set_num_threads(2)
    eng = Engine(st, threads=2)
    ours_c = [int(np.count_nonzero(grain & (st.z < 0)))]
    for _ in range(nsteps // a.every):
        eng.run(a.every)
        ours_c.append(int(np.count_nonzero((st.kind == GRAIN) & (st.z < 0))))
    ot = np.arange(len(ours_c)) * a.every * dt
    W1, e1 = rate(ot, np.array(ours_c), a.skip)
    W2, e2 = rate(lt, lc, a.skip)
    print(f"hopperjam: W = {W1:.2f} +- {e1:.2f} grains/tau ({ours_c[-1]} below z = 0 at {a.tau:g} tau)")
    print(f"LAMMPS:    W = {W2:.2f} +- {e2:.2f} grains/tau ({lc[-1]} below z = 0 at {a.tau:g} tau)")
    print(f"difference {W1 - W2:+.2f} = {(W1 - W2) / math.hypot(e1, e2):+.2f} sigma")


if __name__ == "__main__":
    main()
