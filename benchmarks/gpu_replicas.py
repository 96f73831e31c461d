"""GPU replica engine: grain-steps/s for R replicas x N grains, ratio to the CPU engine,
memory per grain. Prepared for a session with a GPU (numba-cuda installed).

Each replica is a settled hopper cut to its N lowest grains (the shared 80 d wide
hopper ``hopper_D8_settled.data``, 4736 grains, D = 8 plug removed so it flows; the
frozen particles within 3 d of a kept grain stay); the R replicas are copies with
different random velocity jitters (1e-6 d/tau, one seed each), which makes them
independent trajectories. For each R x N: ``--warmup`` untimed steps (kernel
compilation on the first case, list builds), then timed steps, about
``--work`` grain-steps per case (between 200 and 5000 steps). The CPU engine
(:class:`hopperjam.engine.Engine`, all cores unless ``--cpu-threads``) runs one
replica of the same N; "ratio" = GPU rate / CPU rate (the CPU would step the R
replicas one after another at its per-grain rate). Memory: device memory used by the
engine (free memory before minus after building it, from
``cuda.current_context().get_memory_info()``) per grain, and the engine's own count
of its arrays' bytes.

    python benchmarks/gpu_replicas.py [--sizes 1x5000 8x2000 64x2000 512x2000]
        [--data hopper_D8_settled.data] [--work 2e9] [--warmup 300] [--json out.json]

On the GPU machine (numba-cuda, numpy, scipy there; no install needed):
``PYTHONPATH=src python3 benchmarks/gpu_replicas.py`` -- or ``sh benchmarks/gpu_check.sh``,
which also runs the simulator's test cases on the GPU first.

Without a GPU it stops at once with a message (exit 2); with NUMBA_ENABLE_CUDASIM=1 it
runs in numba's CUDA simulator (only for tiny settings, e.g.
``--sizes 2x30 --work 600 --warmup 2 --min-steps 5 --cpu-steps 20``), to check that it
runs end to end. A data file smaller than N gives its whole grain count (the table
shows the N used: 4736 for the 1x5000 case of the shared file).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from hopperjam.engine import ContactParams, Engine
from hopperjam.io.lammps_data import read_data
from hopperjam.state import GRAIN, PLUG, State

HERE = os.path.dirname(os.path.abspath(__file__))
DATA_CANDIDATES = [os.path.join(HERE, "data", "hopper_D8_settled.data"),
                   os.path.join(HERE, "..", "shared", "bench", "hopper_D8_settled.data"),
                   os.path.join(HERE, "..", "..", "shared", "bench", "hopper_D8_settled.data")]
DEFAULT_SIZES = ["1x5000", "8x2000", "64x2000", "512x2000"]


def fail(msg):
    print(f"gpu_replicas: {msg}", file=sys.stderr)
    sys.exit(2)


def base_state(path):
    st = read_data(path)
    st.remove(st.kind == PLUG)
    return st


def cut(st: State, n_grains: int) -> State:
    """The n lowest grains and the frozen particles within 3 d of one of them, in a box
    that ends 5 d above the highest particle kept."""
    from scipy.spatial import cKDTree
    g = np.flatnonzero(st.kind == GRAIN)
    kg = g[np.argsort(st.z[g], kind="stable")][:n_grains]
    f = np.flatnonzero(st.kind != GRAIN)
    tree = cKDTree(np.column_stack([st.x[kg], st.z[kg]]))
    dist, _ = tree.query(np.column_stack([st.x[f], st.z[f]]))
    keep = np.zeros(st.n, bool)
    keep[kg] = True
    keep[f[dist < 3.0]] = True
    out = st.copy()
    out.remove(~keep)
    # a box just above the kept particles (the grains flow down): fewer empty cells
    xlo, xhi, zlo, zhi = out.box
    out.box = (xlo, xhi, zlo, min(zhi, float(out.z.max() + out.radius.max()) + 5.0))
    return out


def jittered(st: State, seed: int) -> State:
    out = st.copy()
    rng = np.random.default_rng(seed)
    g = out.kind == GRAIN
    out.vx[g] += rng.normal(0.0, 1e-6, int(g.sum()))
    out.vz[g] += rng.normal(0.0, 1e-6, int(g.sum()))
    return out


def _b(v):
    return "n/a" if v is None else f"{v:.0f}"


def steps_for(work, grains, lo, hi):
    return int(min(hi, max(lo, round(work / max(grains, 1)))))


def free_memory(cuda):
    try:
        v = float(cuda.current_context().get_memory_info()[0])
        return v if np.isfinite(v) else None
    except Exception:  # the simulator has no real memory figures
        return None


def gpu_case(cuda, base: State, R, params, work, warmup, lo, hi, check_every, block):
    from hopperjam.cuda_engine import ReplicaEngine
    free0 = free_memory(cuda)
    eng = ReplicaEngine([jittered(base, s) for s in range(R)], params, check_every=check_every,
                        record_pairs=False, block=block)
    cuda.synchronize()
    free1 = free_memory(cuda)
    grains = R * base.n_grains
    eng.run(warmup)
    cuda.synchronize()
    steps = steps_for(work, grains, lo, hi)
    t = time.perf_counter()
    eng.run(steps)
    cuda.synchronize()
    sec = time.perf_counter() - t
    out = dict(R=R, N=base.n_grains, particles=eng.N, steps=steps, seconds=sec,
               grain_steps_per_s=grains * steps / sec,
               mem_used_per_grain_B=(None if free0 is None or free1 is None
                                     else (free0 - free1) / grains),
               block=block,
               mem_arrays_per_grain_B=eng.memory_bytes() / grains,
               nb_capacity=eng.K, cell_capacity=eng.C, exits=int(eng.exits.sum()))
    del eng
    return out


def cpu_rate(base: State, params, threads, steps, warmup):
    eng = Engine(base.copy(), params, threads=threads)
    eng.run(warmup)
    t = time.perf_counter()
    eng.run(steps)
    sec = time.perf_counter() - t
    return dict(N=base.n_grains, threads=eng.threads, steps=steps, seconds=sec,
                grain_steps_per_s=base.n_grains * steps / sec)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=DEFAULT_SIZES, help="R x N cases, e.g. 64x2000")
    ap.add_argument("--data", default=None, help="LAMMPS data file of a settled hopper")
    ap.add_argument("--work", type=float, default=2e9, help="grain-steps per timed case")
    ap.add_argument("--min-steps", type=int, default=200)
    ap.add_argument("--max-steps", type=int, default=5000)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--check-every", type=int, default=1000, help="steps between host checks")
    ap.add_argument("--block", type=int, default=128, help="threads per block")
    ap.add_argument("--cpu-threads", type=int, default=None, help="CPU engine threads (all cores)")
    ap.add_argument("--cpu-steps", type=int, default=1000)
    ap.add_argument("--json", default=None, help="write the results here (default: $OUT/"
                    "gpu_replicas.json if OUT is set, else gpu_replicas.json)")
    a = ap.parse_args(argv)

    try:
        cases = [tuple(int(v) for v in s.lower().split("x")) for s in a.sizes]
        assert all(len(c) == 2 and c[0] >= 1 and c[1] >= 1 for c in cases)
    except (ValueError, AssertionError):
        fail(f"--sizes {' '.join(a.sizes)}: each must be RxN with R, N >= 1 (e.g. 64x2000)")
    try:
        from numba import cuda
    except Exception as e:
        fail(f"numba.cuda cannot be imported ({e}); pip install -e '.[cuda]'")
    sim = bool(os.environ.get("NUMBA_ENABLE_CUDASIM", "0") not in ("", "0"))
    if not cuda.is_available():
        fail("no CUDA GPU available (numba.cuda.is_available() is False); "
             "set NUMBA_ENABLE_CUDASIM=1 to try a tiny setting in the simulator")
    data = a.data or next((p for p in DATA_CANDIDATES if os.path.exists(p)), None)
    if data is None or not os.path.exists(data):
        fail(f"no settled hopper data file (give --data; looked for {DATA_CANDIDATES})")
    full = base_state(data)
    params = ContactParams()
    try:
        dev = "CUDA simulator" if sim else cuda.get_current_device().name
        dev = dev.decode() if isinstance(dev, bytes) else str(dev)
    except Exception:
        dev = "?"
    print(f"device: {dev}; data: {os.path.basename(data)} ({full.n_grains} grains)", flush=True)
    bases = {}
    rows = []
    cpu = {}
    for R, N in cases:
        if N not in bases:
            bases[N] = cut(full, N)
            c = cpu_rate(bases[N], params, a.cpu_threads, a.cpu_steps, min(a.warmup, 100))
            cpu[N] = c
            print(f"CPU engine, N = {c['N']}, {c['threads']} threads: "
                  f"{c['grain_steps_per_s']:.3g} grain-steps/s", flush=True)
        row = gpu_case(cuda, bases[N], R, params, a.work, a.warmup, a.min_steps, a.max_steps,
                       a.check_every, a.block)
        row["ratio_to_cpu"] = row["grain_steps_per_s"] / cpu[N]["grain_steps_per_s"]
        rows.append(row)
        print(f"R x N = {R} x {row['N']}: {row['grain_steps_per_s']:.3g} grain-steps/s "
              f"({row['steps']} steps, {row['seconds']:.3g} s), x{row['ratio_to_cpu']:.3g} CPU, "
              f"{_b(row['mem_used_per_grain_B'])} B/grain", flush=True)
    print()
    print(f"{'R x N':>12} {'grain-steps/s':>14} {'vs CPU':>8} {'B/grain (used)':>15} "
          f"{'B/grain (arrays)':>17}")
    for r in rows:
        print(f"{str(r['R']) + ' x ' + str(r['N']):>12} {r['grain_steps_per_s']:14.3g} "
              f"{r['ratio_to_cpu']:8.3g} {_b(r['mem_used_per_grain_B']):>15} "
              f"{r['mem_arrays_per_grain_B']:17.0f}")
    out = a.json or os.path.join(os.environ.get("OUT", "."), "gpu_replicas.json")
    res = dict(device=dev, simulator=sim, data=os.path.basename(data), cases=rows,
               cpu={str(k): v for k, v in cpu.items()}, goal_grain_steps_per_s=1e9)
    tmp = out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(res, fh, indent=1)
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
