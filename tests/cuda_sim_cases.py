"""Cases for tests/test_cuda_sim.py, run in a subprocess with NUMBA_ENABLE_CUDASIM=1
(numba reads that variable once, when numba.cuda is first imported, so the simulator
cannot be switched on inside a pytest process that may already have imported it).

``python tests/cuda_sim_cases.py [--group k | CASE...]`` prints one JSON object (of
every case, those of GROUPS[k], or those named): for each case the measured
differences between the replica engine (:mod:`hopperjam.engines.cuda`, kernels in the
CUDA simulator) and the CPU engine on the same state, or ``{"skip": reason}`` when
numba.cuda cannot be imported. Tiny systems only: the simulator runs each GPU thread
as a Python thread.
"""
from __future__ import annotations

import io
import json
import os
import sys

os.environ.setdefault("NUMBA_ENABLE_CUDASIM", "1")

import numpy as np  # noqa: E402

from hopperjam.engines.cpu import ContactParams, Engine  # noqa: E402
from hopperjam.state import GRAIN, WALL, State, unit_mean_mass_density  # noqa: E402

BLOCK = 16  # few simulated threads per block: the simulator starts one thread each


def two_grains(oblique):
    """Head-on: equal grains 1e-4 d apart approaching at 1 d/tau (the contact lasts
    ~63 steps). Oblique: centres 0.4 d apart vertically, different sizes, spins, so
    that the contact slides and rolls (tangential history)."""
    dens = unit_mean_mass_density(0.15, "disc")
    if oblique:
        dx = float(np.sqrt(1.0001 ** 2 - 0.4 ** 2))  # 1e-4 d apart
        return State.from_arrays([0.0, dx], [5.0, 5.4], [1.1, 0.9], [GRAIN, GRAIN],
                                 density=dens, vx=[0.7, -0.6], vz=[0.1, -0.2],
                                 omega=[3.0, -1.0], box=(-6, 7, 0, 10))
    return State.from_arrays([0.0, 1.0001], [5.0, 5.0], [1.0, 1.0], [GRAIN, GRAIN], density=dens,
                             vx=[0.5, -0.5], box=(-6, 7, 0, 10))


def packing(n_grains=36, seed=0, vscale=0.3):
    """A dense random packing: a row of frozen wall discs (d = 0.85) at z = 0 and grains
    (d uniform in [1, 1.03]) on a jittered triangular lattice of spacing 1 d above it,
    so that nearly every neighbour pair overlaps (by up to ~0.04 d); random velocities
    and spins of size ``vscale``."""
    rng = np.random.default_rng(seed)
    nx = 6
    xs, zs, ds, ks = [], [], [], []
    for k in range(9):
        xs.append(-0.5 + 0.85 * k)
        zs.append(0.0)
        ds.append(0.85)
        ks.append(WALL)
    for m in range(n_grains):
        row, col = divmod(m, nx)
        xs.append(col + 0.5 * (row % 2) + rng.uniform(-0.005, 0.005))
        zs.append(0.93 + 0.866 * row + rng.uniform(-0.005, 0.005))
        ds.append(rng.uniform(1.0, 1.03))
        ks.append(GRAIN)
    n = len(xs)
    dens = unit_mean_mass_density(0.15, "disc")
    return State.from_arrays(xs, zs, ds, ks, density=dens,
                             vx=rng.normal(0, vscale, n), vz=rng.normal(0, vscale, n),
                             omega=rng.normal(0, vscale, n), box=(-3, 9, -2, 12))


def by_pid(st):
    o = np.argsort(st.pid)
    return {k: getattr(st, k)[o] for k in ("x", "z", "vx", "vz", "omega", "fx", "fz", "torque")}


def diffs(a, b):
    """Largest absolute differences per field, and the scales (max |value|)."""
    A, B = by_pid(a), by_pid(b)
    return {k: [float(np.max(np.abs(A[k] - B[k]))), float(np.max(np.abs(B[k])))] for k in A}


def history_by_pid(st, c):
    """{(pid_i, pid_j): (sx, sz)} with pid_i < pid_j, history as seen from pid_i."""
    m = c.npairs
    out = {}
    for i, j, sx, sz in zip(c.pi[:m], c.pj[:m], c.sx[:m], c.sz[:m]):
        a, b = int(st.pid[i]), int(st.pid[j])
        if sx == 0.0 and sz == 0.0:
            continue
        out[(a, b) if a < b else (b, a)] = (sx, sz) if a < b else (-sx, -sz)
    return out


def history_diff(st_a, ca, st_b, cb):
    ha, hb = history_by_pid(st_a, ca), history_by_pid(st_b, cb)
    same = sorted(ha) == sorted(hb)
    d = max((max(abs(ha[k][0] - hb[k][0]), abs(ha[k][1] - hb[k][1])) for k in ha if k in hb),
            default=0.0)
    scale = max((max(abs(v[0]), abs(v[1])) for v in hb.values()), default=0.0)
    return {"same_pairs": same, "n_pairs": len(hb), "max_diff": float(d), "scale": float(scale)}


def case_two_grains(oblique, steps=80, chunk=20):
    from hopperjam.engines.cuda import ReplicaEngine
    p = ContactParams(g=0.0)
    cpu = Engine(two_grains(oblique), p, threads=1)
    gpu = ReplicaEngine([two_grains(oblique)], p, block=BLOCK, check_every=7)
    worst = {}
    hist = {"same_pairs": True, "n_pairs": 0, "max_diff": 0.0, "scale": 0.0}
    for _ in range(steps // chunk):
        cpu.run(chunk)
        gpu.run(chunk)
        for k, v in diffs(gpu.state(0), cpu.state).items():
            w = worst.get(k, [0.0, 0.0])
            worst[k] = [max(w[0], v[0]), max(w[1], v[1])]
        h = history_diff(gpu.state(0), gpu.contacts(0), cpu.state, cpu.contacts)
        hist = {"same_pairs": hist["same_pairs"] and h["same_pairs"],
                "n_pairs": max(hist["n_pairs"], h["n_pairs"]),
                "max_diff": max(hist["max_diff"], h["max_diff"]),
                "scale": max(hist["scale"], h["scale"])}
    return {"diff": worst, "steps": [gpu.state(0).step, cpu.state.step], "history": hist}


def case_packing_forces():
    """Forces on the packing, with the shear history the CPU engine built in 20 steps
    taken over by the replica engine (setup force call, history not advanced)."""
    from hopperjam.engines.cuda import ReplicaEngine
    p = ContactParams()
    cpu = Engine(packing(), p, threads=1)
    cpu.run(20)
    gpu = ReplicaEngine([cpu.state.copy()], p, block=BLOCK, contacts=[cpu.contacts])
    gpu.state_changed(0)
    cpu.compute_forces(update=False)
    out = {"diff": diffs(gpu.state(0), cpu.state)}
    # per-pair forces, matched by pid
    def pairs(eng, st):
        i, j, fx, fz, ov = eng.pair_forces()
        return {tuple(sorted((int(st.pid[a]), int(st.pid[b])))):
                ((f, g) if st.pid[a] < st.pid[b] else (-f, -g))
                for a, b, f, g in zip(i, j, fx, fz)}
    pg, pc = pairs(gpu.view(0), gpu.state(0)), pairs(cpu, cpu.state)
    out["pairs"] = {"same_pairs": sorted(pg) == sorted(pc), "n": len(pc),
                    "max_diff": float(max(max(abs(pg[k][0] - pc[k][0]), abs(pg[k][1] - pc[k][1]))
                                          for k in pc)),
                    "scale": float(max(max(abs(v[0]), abs(v[1])) for v in pc.values()))}
    out["touching_pairs"] = int(cpu.contacts.touching_count())
    return out


def case_packing_trajectory(steps=30):
    """A short dense trajectory from the same fresh state, a small skin so that the
    lists are rebuilt (history carried) inside it."""
    from hopperjam.engines.cuda import ReplicaEngine
    p = ContactParams(skin=0.004)
    cpu = Engine(packing(vscale=2.0, seed=1), p, threads=1)
    gpu = ReplicaEngine([packing(vscale=2.0, seed=1)], p, block=BLOCK, check_every=10,
                        nb_capacity=3, cell_capacity=2)
    b0 = cpu.contacts.builds
    cpu.run(steps)
    gpu.run(steps)
    return {"diff": diffs(gpu.state(0), cpu.state), "cpu_builds": cpu.contacts.builds - b0,
            "grown": [gpu.K, gpu.C],
            "history": history_diff(gpu.state(0), gpu.contacts(0), cpu.state, cpu.contacts)}


def case_replicas(steps=20):
    """Two different replicas stepped together equal each stepped alone (bit for bit)."""
    from hopperjam.engines.cuda import ReplicaEngine
    p = ContactParams(skin=0.004)
    mk = [lambda: packing(n_grains=18, vscale=2.0, seed=2), lambda: two_grains(True)]
    both = ReplicaEngine([mk[0](), mk[1]()], p, block=BLOCK, check_every=6)
    both.run(steps)
    out = {}
    for r in range(2):
        alone = ReplicaEngine([mk[r]()], p, block=BLOCK, check_every=6)
        alone.run(steps)
        a, b = by_pid(both.state(r)), by_pid(alone.state(0))
        out[f"replica{r}"] = {"max_abs_diff": float(max(np.max(np.abs(a[k] - b[k])) for k in a)),
                              "steps": [both.state(r).step, alone.state(0).step]}
    # only replica 1 runs: replica 0 must not move
    x0 = both.state(0).x.copy()
    both.view(1).run(5)
    out["view_run"] = {"other_moved": float(np.max(np.abs(both.state(0).x - x0))),
                       "steps": [both.state(0).step, both.state(1).step]}
    return out


def case_exits(steps=200):
    """Grains in free fall (no contacts) counted as they cross z = zexit: compared with
    the crossing count from the kinematics z(t) = z0 + v0 t - g t^2 / 2 (the last grain
    starts below the line moving up: it crosses upward and is not counted)."""
    from hopperjam.engines.cuda import ReplicaEngine
    p = ContactParams()
    z0 = np.array([0.002, 0.008, 0.5, 3.0, -0.003])
    st = State.from_arrays([0.0, 2.0, 4.0, 6.0, 8.0], z0, [1.0] * 5, [GRAIN] * 5,
                           density=unit_mean_mass_density(0.15, "disc"),
                           vz=[-1.0, -2.0, -0.5, 0.0, 1.0], box=(-2, 10, -5, 5))
    v0 = st.vz.copy()
    gpu = ReplicaEngine([st], p, block=BLOCK, zexit=0.0, check_every=50)
    gpu.run(steps)
    t = steps * p.dt
    expected = int(np.count_nonzero((z0 >= 0.0) & (z0 + v0 * t - 0.5 * t * t < 0.0)))
    return {"counted": int(gpu.exits[0]), "expected": expected}


def case_remove():
    """Engine.remove on both engines (the protocol's opening), then 20 steps."""
    from hopperjam.engines.cuda import ReplicaEngine
    p = ContactParams()
    cpu = Engine(packing(), p, threads=1)
    gpu = ReplicaEngine([packing()], p, block=BLOCK)
    cpu.run(10)
    gpu.run(10)
    gone = {3, 11, 20}  # pids (a wall disc and two grains)
    cpu.remove(np.isin(cpu.state.pid, list(gone)))
    v = gpu.view(0)
    v.remove(np.isin(v.state.pid, list(gone)))
    cpu.run(20)
    v.run(20)
    return {"diff": diffs(v.state, cpu.state), "n": [v.state.n, cpu.state.n],
            "history": history_diff(v.state, v.contacts, cpu.state, cpu.contacts)}


def small_hopper():
    """A 6 d wide hopper (D = 2.5, plugs removed) with three grains: one in the opening
    moving down fast, one already below the exit line, one on two bottom discs (so
    that the surface profile has a grain with 2 contacts)."""
    from hopperjam.geometry import Hopper, build_walls
    from hopperjam.state import PLUG
    h = Hopper(width=6.0, wall_height=4.0, D=2.5, exit_depth=2.0)
    walls = build_walls(h)
    walls.remove(walls.kind == PLUG)
    mid = float(h.orifice_centers()[0])
    gx = np.array([mid - 0.6, mid + 0.55, 0.65])
    gz = np.array([0.004, -0.012, 0.8971])  # the last pressed 1e-4 d onto two bottom discs
    n = walls.n
    dens = unit_mean_mass_density(0.15, "disc")
    st = State.from_arrays(np.concatenate([walls.x, gx]), np.concatenate([walls.z, gz]),
                           np.concatenate([walls.diameter, [1.0, 0.9, 1.0]]),
                           np.concatenate([walls.kind, [GRAIN] * 3]), density=dens,
                           vx=np.concatenate([np.zeros(n), [0.0, 0.5, 0.0]]),
                           vz=np.concatenate([np.zeros(n), [-10.0, -10.0, 0.0]]), box=walls.box)
    st.meta["plugs"] = {}
    return h, st


def case_protocol(steps=40, jams=False):
    """The discharge protocol (open, exit counting, reinsertion at the top with the
    surface from pair_forces) on the GPU engine's view and on the CPU engine: same
    result rows, same states. ``jams``: with t_quiet = 10 steps and v_rest = 100 d/tau,
    so that orifices jam at the checks (from the device scan's speeds on the GPU),
    avalanches end, arches are found and broken."""
    import tempfile
    from hopperjam.engines.cuda import ReplicaEngine
    from hopperjam.protocol.discharge import DischargeSettings
    from hopperjam.protocol.run import DischargeRun
    from hopperjam.store import Store
    p = ContactParams()
    settings = DischargeSettings(check_every=10, remove_depth=0.02)
    if jams:
        settings = DischargeSettings(check_every=10, remove_depth=0.02, t_quiet=10 * p.dt,
                                     v_rest=100.0)
    out = {}
    rows = {}
    states = {}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("cpu", "gpu"):
            h, st = small_hopper()
            if name == "cpu":
                eng = Engine(st, p, threads=1)
            else:
                eng = ReplicaEngine([st], p, block=BLOCK, zexit=settings.exit_below).view(0)
            store = Store(os.path.join(tmp, f"{name}.sqlite"))
            rid = store.new_run("t", "", 0, "test")
            run = DischargeRun(eng, h.orifice_edges(), h.width, settings, store, rid,
                               np.random.default_rng(5), n_avalanches=1,
                               max_time=eng.state.time + steps * p.dt, checkpoint_every_s=1e9)
            run.run()
            run.commit()
            rows[name] = store.exits(rid)
            results[name] = {"events": [list(e) for e in store.events(rid)],
                             "avalanches": [{k: a[k] for k in ("size", "size_per_orifice",
                                                               "start_time", "end_time")}
                                            for a in store.avalanches(rid)]}
            states[name] = eng.state
            out[f"touching_{name}"] = int(eng.pair_forces()[0].shape[0])
            store.close()
    out["exits"] = {k: [list(r) for r in v] for k, v in rows.items()}
    out["results"] = results
    out["diff"] = diffs(states["gpu"], states["cpu"])
    out["steps"] = [states["gpu"].step, states["cpu"].step]
    st = states["gpu"]
    falling = np.flatnonzero(st.kind == GRAIN)[:2]  # the two grains that start moving down
    out["reinserted_pids"] = sorted(int(st.pid[i]) for i in falling if st.z[i] > 0.5)
    out["falling_pids"] = sorted(int(st.pid[i]) for i in falling)
    return out


def case_protocol_replicas(steps=40, start=(0, 0)):
    """Two replicas of the small hopper, each with its own DischargeRun and seed, run
    together by run_replicas; the same as each replica's run alone (bit for bit).
    ``start``: the replicas' first steps (different: their checks fall on different
    launches, as for fills that settled at different times)."""
    import tempfile
    from hopperjam.engines.cuda import ReplicaEngine
    from hopperjam.protocol.discharge import DischargeSettings
    from hopperjam.protocol.replicas import run_replicas
    from hopperjam.protocol.run import DischargeRun
    from hopperjam.store import Store
    p = ContactParams()
    settings = DischargeSettings(check_every=10, remove_depth=0.02)
    seeds = [5, 6]
    out = {}

    def hopper_at(r):
        st = small_hopper()[1]
        st.step, st.time = int(start[r]), start[r] * p.dt
        return st
    with tempfile.TemporaryDirectory() as tmp:
        def runs_on(engine, replicas, tag):
            runs = []
            for k, r in enumerate(replicas):
                h, _ = small_hopper()
                store = Store(os.path.join(tmp, f"{tag}{k}.sqlite"))
                rid = store.new_run("t", "", seeds[r], "test")
                v = engine.view(k)
                runs.append(DischargeRun(v, h.orifice_edges(), h.width, settings, store, rid,
                                         np.random.default_rng(seeds[r]), n_avalanches=1,
                                         max_time=v.state.time + steps * p.dt,
                                         checkpoint_every_s=1e9))
            return runs

        both = ReplicaEngine([hopper_at(0), hopper_at(1)], p, block=BLOCK)
        runs = run_replicas(both, runs_on(both, [0, 1], "both"))
        res = {}
        for r, run in enumerate(runs):
            run.commit()
            res[r] = {"exits": [list(e) for e in run.store.exits(run.run_id)],
                      "x": run.engine.state.x.tolist(), "z": run.engine.state.z.tolist(),
                      "step": run.engine.state.step}
        for r in (0, 1):
            alone = ReplicaEngine([hopper_at(r)], p, block=BLOCK)
            run = runs_on(alone, [r], f"alone{r}")[0]
            run.run()
            run.commit()
            st = run.engine.state
            out[f"replica{r}"] = {
                "same_exits": res[r]["exits"] == [list(e) for e in run.store.exits(run.run_id)],
                "n_exits": len(res[r]["exits"]),
                "max_abs_diff": float(max(np.max(np.abs(np.array(res[r]["x"]) - st.x)),
                                          np.max(np.abs(np.array(res[r]["z"]) - st.z)))),
                "steps": [res[r]["step"], st.step]}
        out["replicas_differ"] = bool(res[0]["x"] != res[1]["x"])  # different seeds
    return out


def case_replicas_signal(steps=40, start=(0, 1003)):
    """Two replicas of the small hopper run by run_replicas, checks every 10 steps at
    different launches (replica 1 starts at step 1003); replica 0's check at its step 20
    sends this process SIGINT: each replica stops at its next check (replica 0 at that
    same check, replica 1 at its next, step 1030), commits its rows and a checkpoint there,
    and run_replicas then raises KeyboardInterrupt."""
    import signal
    import tempfile
    from hopperjam.engines.cuda import ReplicaEngine
    from hopperjam.protocol.discharge import DischargeSettings
    from hopperjam.protocol.replicas import run_replicas
    from hopperjam.protocol.run import DischargeRun
    from hopperjam.store import Store
    p = ContactParams()
    settings = DischargeSettings(check_every=10, remove_depth=0.02)
    out = {}

    def ask(sim):
        if sim.step == 20:
            os.kill(os.getpid(), signal.SIGINT)

    # Python's own SIGINT handler, even if this process was started with SIGINT ignored
    signal.signal(signal.SIGINT, signal.default_int_handler)

    sts = []
    for r in (0, 1):
        st = small_hopper()[1]
        st.step, st.time = int(start[r]), start[r] * p.dt
        sts.append(st)
    eng = ReplicaEngine(sts, p, block=BLOCK)
    with tempfile.TemporaryDirectory() as tmp:
        runs = []
        for r in (0, 1):
            h, _ = small_hopper()
            store = Store(os.path.join(tmp, f"r{r}.sqlite"))
            rid = store.new_run("t", "", 5 + r, "test")
            v = eng.view(r)
            runs.append(DischargeRun(v, h.orifice_edges(), h.width, settings, store, rid,
                                     np.random.default_rng(5 + r), n_avalanches=1,
                                     max_time=v.state.time + steps * p.dt,
                                     checkpoint_every_s=1e9,
                                     on_check=ask if r == 0 else None))
        try:
            run_replicas(eng, runs)
            out["raised"] = False
        except KeyboardInterrupt:
            out["raised"] = True
        out["interrupted"] = [run.interrupted for run in runs]
        out["steps"] = [run.engine.state.step for run in runs]
        out["checkpoint_steps"] = [run.store.checkpoint(run.run_id)[0] for run in runs]
        out["stored_exits"] = [len(run.store.exits(run.run_id)) for run in runs]
        out["exits_so_far"] = [run.ds.total_exits for run in runs]
        out["pending_rows"] = [len(run.ds.rows_exits) for run in runs]
        out["sigint_handler_back"] = signal.getsignal(signal.SIGINT) is signal.default_int_handler
        for run in runs:
            run.store.close()
    return out


def case_study_batch(steps=8):
    """validate --avalanches --engine cuda's path (validate.run_avalanche_study with the
    cuda engine: hopperjam.study_cuda): two points of a validate study (D = 3 and 3.5 in
    an 8 d wide hopper filled to 3 d, filled on the CPU by the study; settled to 1e-3
    m g d per grain, so the fills end at different times) as replicas of one engine, a
    few steps (``max_steps``); then the same steps as two calls of half as many."""
    import tempfile
    from pathlib import Path

    from hopperjam.runs import FILL_CHECKPOINT, fill_time
    from hopperjam.study_cuda import run_study_cuda
    from hopperjam.validate import avalanche_point, avalanche_result, avalanche_study
    pts = [avalanche_point("D=3", 3.0, width=8.0), avalanche_point("D=3.5", 3.5, width=8.0)]
    kw = dict(seeds=[0], n_avalanches=1, wall_budget=60.0, height=3.0, ke_fill=1e-3)

    def final(study):
        xs = []
        for p in study.points:
            from hopperjam.store import Store
            with Store(study.pdir(p) / "results.sqlite", read_only=True) as st:
                b = st.checkpoint(1)[2]
            with np.load(io.BytesIO(b)) as f:
                xs.append(np.concatenate([f["state.x"], f["state.z"], f["state.vx"]]))
        return xs

    with tempfile.TemporaryDirectory() as tmp:
        study = avalanche_study(Path(tmp) / "one", pts, **kw)
        run_study_cuda(study, workers=1, progress=False, log=lambda line: None,
                       max_steps=steps)
        res = [avalanche_result(study.pdir(p), 1) for p in study.points]
        stored = [json.loads((study.out / "study.json").read_text())["results"][p.key]["reason"]
                  for p in study.points]
        from hopperjam.runs import Run
        status = [Run.open(study.pdir(p)).summary()["status"] for p in study.points]
        t0 = [fill_time(study.pdir(p) / FILL_CHECKPOINT) for p in study.points]
        # read back without running again
        back = [avalanche_result(study.pdir(p), 1) for p in study.points]
        x1 = final(study)
        split = avalanche_study(Path(tmp) / "split", pts, **kw)
        for _ in range(2):  # an interrupted call, run again: continues from the checkpoints
            run_study_cuda(split, workers=1, progress=False, log=lambda line: None,
                           max_steps=steps // 2)
        res2 = [avalanche_result(split.pdir(p), 1) for p in split.points]
        x2 = final(split)
        runs = [Run.open(split.pdir(p)).run_id for p in split.points]
    return {"t_discharge": [r["t_discharge"] for r in res], "n_grains": [r["n_grains"] for r in res],
            "n_avalanches": [int(r["sizes"].size) for r in res], "steps": steps,
            "dt": ContactParams().dt, "stored": status, "reasons": stored, "t0": t0,
            "back_t_discharge": [r["t_discharge"] for r in back],
            "back_n_grains": [r["n_grains"] for r in back],
            "split_t_discharge": [r["t_discharge"] for r in res2], "runs": runs,
            "split_max_abs_diff": [float(np.max(np.abs(a - b))) for a, b in zip(x1, x2)]}


def case_replace_and_checkpoint(steps=10):
    """(a) replace(): a replica refilled with a new system runs as a fresh engine on it,
    the other replica as if nothing happened; (b) a view's checkpoint (the CPU format),
    loaded and put on a new replica engine, continues bit for bit."""
    import tempfile
    from hopperjam.checkpoint import load_checkpoint, save_checkpoint
    from hopperjam.engines.cuda import ReplicaEngine
    p = ContactParams(skin=0.004)
    a = lambda: packing(n_grains=18, vscale=2.0, seed=3)  # noqa: E731
    b = lambda: two_grains(True)  # noqa: E731
    eng = ReplicaEngine([a(), b()], p, block=BLOCK)
    eng.run(steps)
    eng.replace(1, packing(n_grains=12, vscale=1.0, seed=4))
    eng.run(steps)
    ref0 = ReplicaEngine([a()], p, block=BLOCK).run(2 * steps)
    ref1 = ReplicaEngine([packing(n_grains=12, vscale=1.0, seed=4)], p, block=BLOCK).run(steps)
    out = {"replace": [diff_max(eng.state(0), ref0.state(0)), diff_max(eng.state(1), ref1.state(0))],
           "replace_steps": [eng.state(0).step, eng.state(1).step]}
    # checkpoint of replica 0 after 2 steps chunks; resume and continue
    straight = ReplicaEngine([a()], p, block=BLOCK).run(steps).run(steps)
    first = ReplicaEngine([a()], p, block=BLOCK).run(steps)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "c.npz")
        save_checkpoint(path, first.view(0))
        cpu, _, _ = load_checkpoint(path)
    resumed = ReplicaEngine([cpu.state], cpu.params, block=BLOCK, contacts=[cpu.contacts])
    resumed.run(steps)
    out["checkpoint"] = diff_max(resumed.state(0), straight.state(0))
    out["checkpoint_steps"] = [resumed.state(0).step, straight.state(0).step]
    return out


def case_scan():
    """The protocol's device scan (ReplicaEngine.discharge_scan) against scan_state on
    the host, for three replicas with one, two and three rest regions and 2, 4 and 6
    grains below their floor (the room for exits starts at 2 and grows); then after an
    edit of one replica's host state (uploaded before the scan) and after 5 steps."""
    from hopperjam.engines.cuda import ReplicaEngine
    from hopperjam.protocol.discharge import Scan, scan_state
    specs = [(0.0, -1.1, [(0.5, 3.5, 3.0)]),
             (-0.5, -1.1, [(0.0, 2.0, 2.0), (3.0, 5.5, 1.5)]),
             (0.0, -5.0, [(0.0, 2.0, 2.0), (2.0, 4.0, 2.5), (4.0, 6.0, 1.0)])]
    states = []
    for r in range(3):
        st = packing(seed=r)
        g = np.flatnonzero(st.kind == GRAIN)
        for m, i in enumerate(g[-(2 + 2 * r):]):  # top-row grains moved below the floor
            st.x[i] = -2.0 + 1.1 * m
            st.z[i] = -1.0 - 0.3 * (m % 2)
        states.append(st)
    eng = ReplicaEngine(states, ContactParams(), block=BLOCK)
    eng._scan_cap = 2

    def compare(a, b):
        oa, ob = np.argsort(a.pid), np.argsort(b.pid)
        return {"pids": a.pid[oa].tolist(), "same_pids": a.pid[oa].tolist() == b.pid[ob].tolist(),
                "x_diff": float(np.max(np.abs(a.x[oa] - b.x[ob]), initial=0.0)),
                "n_gone": [a.n_gone, b.n_gone],
                "v2_diff": float(np.max(np.abs(a.v2max - b.v2max))),
                "v2_scale": float(np.max(b.v2max)), "n_regions": [len(a.v2max), len(b.v2max)]}

    out = {}
    for tag in ("start", "edited", "run"):
        if tag == "edited":
            st = eng.state(1)
            i = int(np.flatnonzero(st.kind == GRAIN)[0])
            st.x[i], st.z[i] = 7.0, -1.5  # a grain moved below both lines of replica 1
        if tag == "run":
            eng.run(5)
        dev = [Scan(*eng.discharge_scan(r, *specs[r])) for r in range(3)]
        out[tag] = [compare(dev[r], scan_state(eng.state(r), *specs[r])) for r in range(3)]
    out["cap"] = eng._scan_cap
    counts = []  # the device's contact count against the one from the recorded pairs
    for r in range(3):
        i, j, *_ = eng.pair_forces(r)
        n = eng.states_[r].n
        ref = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
        dev = eng.contact_counts(r)
        counts.append({"same": dev.tolist() == ref.tolist(), "touching": int(i.size)})
    out["contact_counts"] = counts
    return out


def case_scan_traffic(steps=40):
    """Two replicas (packings, nothing near the exit line) with the discharge protocol:
    after the opening, the checks download no state, only the scan (one for both
    replicas at each check)."""
    import tempfile
    from hopperjam.engines.cuda import ReplicaEngine
    from hopperjam.protocol.discharge import DischargeSettings
    from hopperjam.protocol.replicas import run_replicas
    from hopperjam.protocol.run import DischargeRun
    from hopperjam.store import Store
    # (packings, not hoppers: no free surface to record or bound)
    settings = DischargeSettings(check_every=10, surface_every=0.0)
    eng = ReplicaEngine([packing(seed=0), packing(seed=1)], ContactParams(), block=BLOCK)
    count = {"fetch": 0, "fetch_all": 0, "scan": 0}

    def counting(name, fn):
        def wrapped(*a):
            if np.any(eng._stale):
                count[name] += 1
            return fn(*a)
        return wrapped
    eng._fetch = counting("fetch", eng._fetch)
    eng._fetch_all = counting("fetch_all", eng._fetch_all)
    scan = eng._scan

    def counting_scan():
        count["scan"] += 1
        scan()
    eng._scan = counting_scan
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(os.path.join(tmp, "t.sqlite"))
        runs = []
        for r in range(2):
            rid = store.new_run(f"t{r}", "", r, "test")
            runs.append(DischargeRun(eng.view(r), [(2.0, 3.0)], 5.0, settings, store, rid,
                                     np.random.default_rng(r), n_avalanches=1,
                                     checkpoint_every_s=1e9))
        run_replicas(eng, runs, max_steps=1)  # the opening (remove: a re-layout)
        for k in count:
            count[k] = 0
        run_replicas(eng, runs, max_steps=steps - 1)
        out = dict(count, stale=eng._stale.tolist(),
                   steps=[eng.view(r).step for r in range(2)],
                   exits=[run.ds.total_exits for run in runs])
        store.close()
    return out


def diff_max(a, b):
    """Largest absolute difference over every dynamic field, matched by pid."""
    A, B = by_pid(a), by_pid(b)
    return float(max(np.max(np.abs(A[k] - B[k])) for k in A))


CASES = {
    "head_on": lambda: case_two_grains(False),
    "oblique": lambda: case_two_grains(True),
    "packing_forces": case_packing_forces,
    "packing_trajectory": case_packing_trajectory,
    "replicas": case_replicas,
    "exits": case_exits,
    "remove": case_remove,
    "protocol": case_protocol,
    "protocol_jams": lambda: case_protocol(jams=True),
    "protocol_replicas": case_protocol_replicas,
    "protocol_replicas_offset": lambda: case_protocol_replicas(start=(0, 1003)),
    "study_batch": case_study_batch,
    "replicas_signal": case_replicas_signal,
    "replace_and_checkpoint": case_replace_and_checkpoint,
    "scan": case_scan,
    "scan_traffic": case_scan_traffic,
}

#: two halves of CASES of about equal time in the simulator (``--group 0`` and ``--group
#: 1``: tests/test_cuda_sim.py runs them in two subprocesses at once)
GROUPS = (["study_batch", "protocol_replicas", "head_on", "oblique", "packing_forces",
           "protocol", "protocol_jams", "packing_trajectory", "remove"],
          ["scan_traffic", "replace_and_checkpoint", "protocol_replicas_offset", "scan",
           "exits", "replicas", "replicas_signal"])
assert sorted(sum(GROUPS, [])) == sorted(CASES)


def main(names):
    try:
        from numba import cuda  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the installation
        print(json.dumps({"skip": f"numba.cuda cannot be imported: {e}"}))
        return
    # (outside the try: a bug in hopperjam's own GPU kernels fails the tests, not skips)
    from hopperjam.kernels.cuda import replicas  # noqa: F401
    out = {}
    for name in names or CASES:
        out[name] = CASES[name]()
    print(json.dumps(out))


if __name__ == "__main__":
    args = sys.argv[1:]
    main(GROUPS[int(args[1])] if args[:1] == ["--group"] else args)
