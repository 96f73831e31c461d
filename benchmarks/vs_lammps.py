"""Speed of our engine against LAMMPS on the shared settled-hopper case.

    python benchmarks/vs_lammps.py [--data PATH] [--steps 20000] [--threads 1 2]
                                   [--small] [--warmup 200] [--json OUT.json]

Both codes run the same case: the shared settled hopper (../shared/bench/
hopper_D8_settled.data beside the repository) with the plug removed; ours via
``Engine(state, threads=K)``, LAMMPS in-process via its Python module with the
shared deck (common.lmp, forces.lmp; OPENMP package for K > 1). Each is timed
around its run of N steps after an untimed warm-up. ``--small`` cuts the case to
the ~1000 lowest grains (walls kept). See hopperjam.lammps_ref.compare_speed.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from hopperjam import lammps_ref as L  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(L.default_bench_data()),
                    help="LAMMPS data file of the case (default: the shared case, %(default)s)")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--warmup", type=int, default=200, help="untimed steps before the timed run")
    ap.add_argument("--small", action="store_true", help="~1000-grain case (lowest grains only)")
    ap.add_argument("--small-grains", type=int, default=1000)
    ap.add_argument("--only", choices=["hopperjam", "lammps"], help="time one code only")
    ap.add_argument("--json", metavar="PATH", help="also write the results as JSON here")
    a = ap.parse_args(argv)

    codes = (a.only,) if a.only else ("hopperjam", "lammps")
    if "lammps" in codes and not L.lammps_available():
        ap.error(f"LAMMPS is not available: {L.INSTALL_HINT}")

    def progress(r):
        print(f"  {r['code']:>9} threads={r['threads']}: {r['grain_steps_per_s']:.4g} grain-steps/s "
              f"({r['grains']} grains, {r['steps']} steps in {r['seconds']:.2f} s)", flush=True)

    rows = L.compare_speed(a.data, nsteps=a.steps, threads=a.threads, small=a.small,
                           warmup=a.warmup, small_grains=a.small_grains, codes=codes,
                           progress=progress)
    print()
    print(L.format_table(rows, small=a.small))
    if a.json:
        out = {"case": "small" if a.small else "full", "data": a.data, "steps": a.steps,
               "warmup": a.warmup, "host": platform.node(), "cpus": os.cpu_count(),
               "load_average": os.getloadavg(), "rows": rows}
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
