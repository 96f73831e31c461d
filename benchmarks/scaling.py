"""Cost per grain-step against system size, and memory per grain.

The shared settled hopper (../shared/bench, 4736 grains, plug removed) is cut to
about 1000 grains (the lowest ones) or tiled side by side k times (k copies of the
hopper, walls included, each shifted by the box width) to reach 1e4 and 1e5
grains. Each case runs ``--steps`` timed steps after a warm-up.

    python benchmarks/scaling.py [--steps 2000] [--threads 1 2] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numba
import numpy as np

from hopperjam.engines.cpu import ContactParams, Engine
from hopperjam.io.lammps_data import read_data
from hopperjam.state import GRAIN, PER_PARTICLE, PLUG, State

HERE = os.path.dirname(os.path.abspath(__file__))


def base_state(path):
    st = read_data(path)
    st.remove(st.kind == PLUG)
    return st


def tiled(st: State, k: int) -> State:
    xlo, xhi, zlo, zhi = st.box
    L = xhi - xlo
    parts = {name: [] for name in PER_PARTICLE}
    for c in range(k):
        for name in PER_PARTICLE:
            a = getattr(st, name)
            if name == "x":
                a = a + c * L
            elif name == "pid":
                a = a + c * (int(st.pid.max()) + 1)
            parts[name].append(a)
    arrays = {name: np.concatenate(v) for name, v in parts.items()}
    out = State(**arrays, box=(xlo, xlo + k * L, zlo, zhi))
    return out


def cut(st: State, n_grains: int) -> State:
    g = np.flatnonzero(st.kind == GRAIN)
    keep_g = g[np.argsort(st.z[g])][:n_grains]
    keep = st.kind != GRAIN
    keep[keep_g] = True
    out = st.copy()
    out.remove(~keep)
    return out


def memory_per_grain(eng: Engine) -> float:
    st = eng.state
    b = sum(getattr(st, k).nbytes for k in PER_PARTICLE)
    c = eng.contacts
    b += sum(a.nbytes for a in (c.pi, c.pj, c.sx, c.sz, c.x0, c.z0))
    b += eng._F.nbytes + eng._G.nbytes + sum(a.nbytes for a in eng._pf)
    b += eng._prs.nbytes + eng._pme.nbytes
    return b / st.n_grains


def measure(st: State, steps: int, threads: int, warmup: int = 300):
    numba.set_num_threads(threads)
    eng = Engine(st, ContactParams(), threads=threads)
    eng.run(warmup)
    t = time.perf_counter()
    eng.run(steps)
    dt = time.perf_counter() - t
    n = st.n_grains
    return dict(grains=n, particles=st.n, threads=threads, steps=steps, seconds=dt,
                steps_per_s=steps / dt, grain_steps_per_s=n * steps / dt,
                ns_per_grain_step=dt / (n * steps) * 1e9, bytes_per_grain=memory_per_grain(eng),
                pairs_per_grain=eng.contacts.npairs / n)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None,
                    help="LAMMPS data file (default: the shared benchmark case, "
                         "hopperjam.lammps_ref.default_bench_data)")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    if a.data is None:
        from hopperjam.lammps_ref import default_bench_data

        a.data = str(default_bench_data())
    base = base_state(a.data)
    cases = [("~1e3", cut(base, 1000)), ("~5e3", base), ("~1e4", tiled(base, 2)),
             ("~1e5", tiled(base, 21))]
    rows = []
    print(f"{'case':>6} {'grains':>7} {'thr':>3} {'steps/s':>9} {'grain-steps/s':>13} "
          f"{'ns/grain-step':>13} {'bytes/grain':>11}")
    for name, st in cases:
        for t in a.threads:
            r = measure(st.copy(), a.steps, t)
            r["case"] = name
            rows.append(r)
            print(f"{name:>6} {r['grains']:>7} {t:>3} {r['steps_per_s']:>9.0f} "
                  f"{r['grain_steps_per_s']:>13.3e} {r['ns_per_grain_step']:>13.1f} "
                  f"{r['bytes_per_grain']:>11.0f}", flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return rows


if __name__ == "__main__":
    main()
