"""GPU replica engine: grain-steps/s for R replicas x N grains, ratio to the CPU engine,
memory per grain. Prepared for a session with a GPU (numba-cuda installed).

Each replica is a settled hopper cut to its N lowest grains (the shared 80 d wide
hopper ``hopper_D8_settled.data``, 4736 grains, D = 8 plug removed so it flows; the
frozen particles within 3 d of a kept grain stay); the R replicas are copies with
different random velocity jitters (1e-6 d/tau, one seed each), which makes them
independent trajectories. For each R x N: ``--warmup`` untimed steps (kernel
compilation on the first case, list builds), then timed steps, about
``--work`` grain-steps per case (between 200 and 5000 steps). The CPU engine
(:class:`hopperjam.engines.cpu.Engine`, all cores unless ``--cpu-threads``) runs one
replica of the same N; "ratio" = GPU rate / CPU rate (the CPU would step the R
replicas one after another at its per-grain rate). Memory: device memory used by the
engine (free memory before minus after building it, from
``cuda.current_context().get_memory_info()``) per grain, and the engine's own count
of its arrays' bytes.

With the protocol (``--protocol RxN ...``, default 64x2000 and 512x2000; ``--protocol``
alone: none): the same replicas, each with its own
:class:`~hopperjam.protocol.run.DischargeRun` (the orifice of the shared hopper,
open; exit counting, reinsertion at the top, jam detection every
``--protocol-check-every`` K steps, 100 (the default config's) and 1000; the device scan
answers each check for all replicas, states are downloaded only to put grains back)
stepped together by
:func:`~hopperjam.protocol.replicas.run_replicas` for ``--protocol-steps`` steps: the
end-to-end rate, the share of the wall time spent outside the stepping kernels (the
protocol, its device scan and the state copies between device and host), the host time
per check and replica, the scan's time per check and the replica states downloaded per
check;
the CPU engine runs one replica with the protocol for comparison. This is the rate a
study gets (``study run --engine cuda``).

    python benchmarks/gpu_replicas.py [--sizes 1x5000 8x2000 64x2000 512x2000]
        [--protocol 64x2000 512x2000] [--protocol-steps 2000]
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

from hopperjam.engines.cpu import ContactParams, Engine
from hopperjam.io.lammps_data import read_data
from hopperjam.state import GRAIN, PLUG, State

HERE = os.path.dirname(os.path.abspath(__file__))
DATA_CANDIDATES = [os.path.join(HERE, "data", "hopper_D8_settled.data"),
                   os.path.join(HERE, "..", "shared", "bench", "hopper_D8_settled.data"),
                   os.path.join(HERE, "..", "..", "shared", "bench", "hopper_D8_settled.data")]
DEFAULT_SIZES = ["1x5000", "8x2000", "64x2000", "512x2000"]
DEFAULT_PROTOCOL = ["64x2000", "512x2000"]
#: the orifice of the shared hopper: between the bottom discs at x = 35.575 and 44.075
#: (d = 0.85) once its plug is removed [d]; the inner width for reinsertion (a grain put
#: back never overlaps anything, walls included) [d]
BENCH_EDGES = [(36.0, 43.65)]
BENCH_WIDTH = 80.0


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
    from hopperjam.engines.cuda import ReplicaEngine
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


class _Timed:
    """Wraps an engine's ``run`` to add up the wall time spent in it [s]."""

    def __init__(self, engine, sync=None):
        self.engine, self.sync, self.seconds = engine, sync, 0.0
        self._run = engine.run
        engine.run = self

    def __call__(self, *a, **kw):
        t = time.perf_counter()
        out = self._run(*a, **kw)
        if self.sync is not None:
            self.sync()
        self.seconds += time.perf_counter() - t
        return out


def _protocol_runs(engines, tmp, check_every=100):
    """One DischargeRun per engine (a view of a replica, or a CPU engine), opened at its
    next step, the protocol's checks every ``check_every`` steps, results in one store
    under ``tmp``."""
    from hopperjam.protocol.discharge import DischargeSettings
    from hopperjam.protocol.run import DischargeRun
    from hopperjam.store import Store

    store = Store(os.path.join(tmp, "bench.sqlite"))
    runs = []
    for r, e in enumerate(engines):
        rid = store.new_run(f"bench{r}", "", r, "bench")
        runs.append(DischargeRun(e, BENCH_EDGES, BENCH_WIDTH,
                                 DischargeSettings(check_every=check_every), store, rid,
                                 np.random.default_rng(r), n_avalanches=10 ** 9,
                                 checkpoint_every_s=1e9))
    return store, runs


def protocol_case(cuda, base: State, R, params, steps, block, check_every=100):
    """R replicas with the discharge protocol for ``steps`` steps (see the module)."""
    import tempfile

    from hopperjam.engines.cuda import ReplicaEngine
    from hopperjam.protocol.discharge import DischargeSettings
    from hopperjam.protocol.replicas import run_replicas

    eng = ReplicaEngine([jittered(base, s) for s in range(R)], params, block=block,
                        zexit=DischargeSettings().exit_below)
    with tempfile.TemporaryDirectory() as tmp:
        store, runs = _protocol_runs([eng.view(r) for r in range(R)], tmp, check_every)
        run_replicas(eng, runs, max_steps=min(200, steps))  # warm-up: compilation, lists
        cuda.synchronize()
        kern = _Timed(eng, cuda.synchronize)
        scan = _Wrapped(eng, "_scan")
        fetch = _Wrapped(eng, "_fetch", when=lambda r: bool(eng._stale[r]))
        t = time.perf_counter()
        run_replicas(eng, runs, max_steps=steps)
        cuda.synchronize()
        sec = time.perf_counter() - t
        exits = sum(run.ds.total_exits for run in runs)
        store.close()
    grains = R * base.n_grains
    host = sec - kern.seconds
    checks = steps / check_every
    return dict(R=R, N=base.n_grains, steps=steps, seconds=sec, check_every=check_every,
                grain_steps_per_s=grains * steps / sec, kernel_seconds=kern.seconds,
                host_fraction=host / sec, host_ms_per_check_replica=1e3 * host / checks / R,
                scan_ms_per_check=1e3 * scan.seconds / checks, scans=scan.calls,
                state_downloads_per_check=fetch.calls / checks, exits=int(exits), block=block)


class _Wrapped:
    """Wraps the engine's method ``name`` to count its calls (those where ``when(*args)``
    holds) and add up their wall time [s]."""

    def __init__(self, engine, name, when=None):
        self.fn, self.when, self.calls, self.seconds = getattr(engine, name), when, 0, 0.0
        setattr(engine, name, self)

    def __call__(self, *a):
        if self.when is None or self.when(*a):
            self.calls += 1
        t = time.perf_counter()
        out = self.fn(*a)
        self.seconds += time.perf_counter() - t
        return out


def cpu_protocol_rate(base: State, params, threads, steps, check_every=100):
    """One replica with the discharge protocol on the CPU engine."""
    import tempfile

    eng = Engine(base.copy(), params, threads=threads)
    with tempfile.TemporaryDirectory() as tmp:
        store, (run,) = _protocol_runs([eng], tmp, check_every)
        run.sim.run(max_steps=min(200, steps))
        kern = _Timed(eng)
        t = time.perf_counter()
        run.sim.run(max_steps=steps)
        sec = time.perf_counter() - t
        store.close()
    host = sec - kern.seconds
    return dict(N=base.n_grains, threads=eng.threads, steps=steps, seconds=sec,
                check_every=check_every, grain_steps_per_s=base.n_grains * steps / sec,
                host_fraction=host / sec, host_ms_per_check=1e3 * host / (steps / check_every),
                exits=int(run.ds.total_exits))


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
    ap.add_argument("--protocol", nargs="*", default=DEFAULT_PROTOCOL, metavar="RxN",
                    help="R x N cases with the discharge protocol (none: --protocol alone)")
    ap.add_argument("--protocol-steps", type=int, default=2000,
                    help="timed steps of each protocol case (after 200 untimed)")
    ap.add_argument("--protocol-check-every", type=int, nargs="+", default=[100, 1000],
                    metavar="K", help="steps between the protocol's host checks, each case "
                    "with each (protocol.check_every; the default config's is 100)")
    ap.add_argument("--json", default=None, help="write the results here (default: $OUT/"
                    "gpu_replicas.json if OUT is set, else gpu_replicas.json)")
    a = ap.parse_args(argv)

    def sizes(arg, values):
        try:
            out = [tuple(int(v) for v in s.lower().split("x")) for s in values]
            assert all(len(c) == 2 and c[0] >= 1 and c[1] >= 1 for c in out)
        except (ValueError, AssertionError):
            fail(f"{arg} {' '.join(values)}: each must be RxN with R, N >= 1 (e.g. 64x2000)")
        return out

    cases = sizes("--sizes", a.sizes)
    pcases = sizes("--protocol", a.protocol)
    if a.protocol_steps < 1:
        fail(f"--protocol-steps {a.protocol_steps}: must be >= 1")
    if min(a.protocol_check_every) < 1:
        fail(f"--protocol-check-every {' '.join(map(str, a.protocol_check_every))}: each "
             f"must be >= 1")
    try:
        from numba import cuda
    except Exception as e:
        fail(f"numba.cuda cannot be imported ({e}); pip install -e '.[cuda]'")
    sim = bool(os.environ.get("NUMBA_ENABLE_CUDASIM", "0") not in ("", "0"))
    if not cuda.is_available():
        fail("no CUDA GPU available (numba.cuda.is_available() is False); "
             "set NUMBA_ENABLE_CUDASIM=1 to try a tiny setting in the simulator")
    data = a.data or next((p for p in DATA_CANDIDATES if os.path.exists(p)), None)
    if data is None:  # the copy shipped with hopperjam (src/hopperjam/data/*.xz)
        from hopperjam.lammps_ref import default_bench_data

        data = str(default_bench_data())
    if not os.path.exists(data):
        fail(f"no settled hopper data file (give --data; looked for {DATA_CANDIDATES} "
             f"and {data})")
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
    prows, pcpu = [], {}
    for (R, N), K in ((c, k) for c in pcases for k in a.protocol_check_every):
        if N not in bases:
            bases[N] = cut(full, N)
        if (N, K) not in pcpu:
            c = cpu_protocol_rate(bases[N], params, a.cpu_threads, a.cpu_steps, K)
            pcpu[N, K] = c
            print(f"CPU engine with the protocol (check every {K}), N = {c['N']}, "
                  f"{c['threads']} threads: {c['grain_steps_per_s']:.3g} grain-steps/s, host "
                  f"{c['host_ms_per_check']:.3g} ms per check", flush=True)
        row = protocol_case(cuda, bases[N], R, params, a.protocol_steps, a.block, K)
        row["ratio_to_cpu"] = row["grain_steps_per_s"] / pcpu[N, K]["grain_steps_per_s"]
        prows.append(row)
        print(f"with the protocol (check every {K}), R x N = {R} x {row['N']}: "
              f"{row['grain_steps_per_s']:.3g} grain-steps/s, x{row['ratio_to_cpu']:.3g} CPU, "
              f"{100 * row['host_fraction']:.0f} % of the time outside the kernels "
              f"({row['host_ms_per_check_replica']:.3g} ms per check and replica; the "
              f"device scan {row['scan_ms_per_check']:.3g} ms per check; "
              f"{row['state_downloads_per_check']:.3g} replica states downloaded per check), "
              f"{row['exits']} exits", flush=True)
    print()
    print(f"{'R x N':>12} {'grain-steps/s':>14} {'vs CPU':>8} {'B/grain (used)':>15} "
          f"{'B/grain (arrays)':>17}")
    for r in rows:
        print(f"{str(r['R']) + ' x ' + str(r['N']):>12} {r['grain_steps_per_s']:14.3g} "
              f"{r['ratio_to_cpu']:8.3g} {_b(r['mem_used_per_grain_B']):>15} "
              f"{r['mem_arrays_per_grain_B']:17.0f}")
    if prows:
        print(f"\nwith the protocol (host checks every K steps):\n{'R x N':>12} {'K':>5} "
              f"{'grain-steps/s':>14} {'vs CPU':>8} {'outside kernels':>16} {'ms/check/replica':>17} "
              f"{'scan ms/check':>14} {'states/check':>13}")
        for r in prows:
            print(f"{str(r['R']) + ' x ' + str(r['N']):>12} {r['check_every']:5d} "
                  f"{r['grain_steps_per_s']:14.3g} "
                  f"{r['ratio_to_cpu']:8.3g} {100 * r['host_fraction']:15.0f}% "
                  f"{r['host_ms_per_check_replica']:17.3g} {r['scan_ms_per_check']:14.3g} "
                  f"{r['state_downloads_per_check']:13.3g}")
    out = a.json or os.path.join(os.environ.get("OUT", "."), "gpu_replicas.json")
    res = dict(device=dev, simulator=sim, data=os.path.basename(data), cases=rows,
               cpu={str(k): v for k, v in cpu.items()}, protocol_cases=prows,
               protocol_cpu=list(pcpu.values()), goal_grain_steps_per_s=1e9)
    tmp = out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(res, fh, indent=1)
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
