"""Discharge through the D ~ 8 orifice of the shared settled hopper: hopperjam vs LAMMPS.

Both codes start from the same state (plug deleted) and run ``--tau`` tau without
reinsertion (no grain falls out of the box within 3 tau). Every ``--every`` steps
the grains whose centre is below the bottom (z < 0) are counted; the rate W
[grains/tau] is the slope of that count after ``--skip`` tau, with a Poisson
error sqrt(N)/T (:func:`hopperjam.validate.discharge_vs_lammps`, also a row of
``hopperjam validate --against lammps --discharge``).

    python benchmarks/discharge_vs_lammps.py [--tau 3] [--skip 1] [--threads 2]
"""
import argparse
import math

import numba

from hopperjam.validate import discharge_vs_lammps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tau", type=float, default=3.0)
    ap.add_argument("--skip", type=float, default=1.0)
    ap.add_argument("--every", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    numba.set_num_threads(min(a.threads, numba.config.NUMBA_NUM_THREADS))
    r = discharge_vs_lammps(tau=a.tau, skip=a.skip, every=a.every, threads=a.threads)
    W1, e1, W2, e2 = r["W_ours"], r["dW_ours"], r["W_lammps"], r["dW_lammps"]
    print(f"hopperjam: W = {W1:.2f} +- {e1:.2f} grains/tau ({r['n_ours']} below z = 0 at {r['tau']:g} tau)")
    print(f"LAMMPS:    W = {W2:.2f} +- {e2:.2f} grains/tau ({r['n_lammps']} below z = 0 at {r['tau']:g} tau)")
    print(f"difference {W1 - W2:+.2f} = {(W1 - W2) / math.hypot(e1, e2):+.2f} sigma")


if __name__ == "__main__":
    main()
