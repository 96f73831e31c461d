"""The LAMMPS engine (hopperjam.engines.lammps.LammpsEngine) against our numba Engine
on the same states, and the protocol / CLI running on it (also under mpirun).

Needs the optional ``lammps`` package: pip install hopperjam[lammps].
"""
import math
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hopperjam import lammps_ref as L
from hopperjam.checkpoint import load_checkpoint, save_checkpoint
from hopperjam.engines.cpu import ContactParams, Engine
from hopperjam.engines import EngineInterface, convert_engine, make_engine
from hopperjam.state import GRAIN, PLUG, State
import procs
from tiny import tiny_hopper

SKIP_REASON = f"LAMMPS Python module not importable; install it with: {L.INSTALL_HINT}"
HAVE_LAMMPS = L.lammps_available()
pytestmark = [pytest.mark.lammps, pytest.mark.skipif(not HAVE_LAMMPS, reason=SKIP_REASON)]


@pytest.fixture(scope="module")
def small():
    """The 300 lowest grains of the shared settled hopper (walls and D = 8 plug kept)."""
    path = L.default_bench_data()
    if not path.exists():
        pytest.skip(f"shared benchmark data {path} not found")
    return L.bench_state(path, small=True, small_grains=300)


def by_pid(st, name):
    return getattr(st, name)[np.argsort(st.pid)]


def pair_table(eng):
    """{(pid_lo, pid_hi): (fx, fz, overlap)} with the force on pid_lo."""
    i, j, fx, fz, ov = eng.pair_forces()
    st = eng.state
    out = {}
    for a, b, f1, f2, o in zip(st.pid[i], st.pid[j], fx, fz, ov):
        s = 1.0 if a < b else -1.0
        out[(min(a, b), max(a, b))] = (s * f1, s * f2, o)
    return out


def test_engines_implement_the_interface(small):
    from hopperjam.engines.lammps import LammpsEngine

    st = small.copy()
    e = Engine(st.copy(), threads=1)
    le = LammpsEngine(st.copy())
    assert isinstance(e, EngineInterface) and e.kind == "cpu"
    assert isinstance(le, EngineInterface) and le.kind == "lammps"
    assert make_engine("lammps", st.copy()).kind == "lammps"
    assert convert_engine(e, "cpu") is e
    le.close()


@pytest.mark.parametrize("dz, omega2", [(0.0, 3.0), (0.5, 0.0), (0.8, -20.0)])
def test_two_grain_collision_identical(dz, omega2):
    """Head-on, oblique and oblique-sliding collisions under gravity: LammpsEngine
    (run in pieces of 4 steps) and Engine give the same trajectories."""
    rad = 0.5 * 0.9 + 0.5 * 1.0
    x2 = math.sqrt(rad ** 2 - dz ** 2) + 0.02
    st = State.from_arrays([0.0, x2], [0.0, dz], [1.0, 0.9], [GRAIN, GRAIN],
                           density=6.0 / np.pi, convention="lammps-sphere",
                           vx=[1.0, -1.0], omega=[0.0, omega2], box=(-5.0, 5.0, -5.0, 5.0))
    params = ContactParams(g=1.0)
    ours = Engine(st.copy(), params, threads=1)
    le = make_engine("lammps", st.copy(), params)
    dmax = 0.0
    for _ in range(400):
        ours.run(4)
        le.run(4)
        for k in ("x", "z"):
            dmax = max(dmax, np.abs(by_pid(ours.state, k) - by_pid(le.state, k)).max())
    assert dmax < 1e-10
    for k in ("vx", "vz", "omega"):
        assert np.abs(by_pid(ours.state, k) - by_pid(le.state, k)).max() < 1e-8
    assert np.all(np.abs(by_pid(le.state, "vx") - np.array([1.0, -1.0])) > 0.1)  # collided
    assert le.state.step == ours.state.step == 1600
    assert le.state.time == pytest.approx(1600 * params.dt, rel=1e-12)


def test_dense_state_agrees_and_pieces_equal_one_run(small):
    """The small settled packing, plug removed: 400 steps in pieces of 100 are bit for
    bit LAMMPS' single ``run 400``, and agree with our engine to round-off."""
    st = small.copy()
    st.remove(st.kind == PLUG)
    ref = L.lammps_run(st.copy(), None, 400)
    le = make_engine("lammps", st.copy())
    for _ in range(4):
        le.run(100)
    assert np.array_equal(le.state.pid + 0, ref["pid"])
    for k in ("x", "z", "vx", "vz", "omega"):
        assert np.array_equal(getattr(le.state, k), ref[k]), k
    ours = Engine(st.copy(), threads=1)
    ours.run(400)
    i = ours.state.index_of(le.state.pid)
    assert np.abs(ours.state.x[i] - le.state.x).max() < 1e-9
    assert np.abs(ours.state.z[i] - le.state.z).max() < 1e-9
    g = le.state.kind == GRAIN
    fscale = np.abs(le.state.fz[g]).max()
    assert np.abs(ours.state.fz[i][g] - le.state.fz[g]).max() < 1e-12 * fscale
    assert np.abs(le.state.vz[g]).max() > 1e-3  # the grains above the opening move


def test_pair_forces_equal(small):
    """Per-contact forces: LammpsEngine.pair_forces (pair/local) equals our
    pair_forces after a setup force call, on the static packing and after 300 steps."""
    st = small.copy()
    ours = Engine(st.copy(), threads=1)
    le = make_engine("lammps", st.copy())
    for steps in (0, 300):
        if steps:
            st2 = st.copy()
            st2.remove(st2.kind == PLUG)
            ours = Engine(st2.copy(), threads=1)
            le = make_engine("lammps", st2.copy())
            ours.run(steps)
            le.run(steps)
        ours.compute_forces(update=False)  # a setup call: current v, history not advanced
        a, b = pair_table(ours), pair_table(le)
        # the same touching pairs (up to overlaps at round-off level)
        assert {k for k in a if a[k][2] > 1e-12} <= set(b)
        assert {k for k in b if b[k][2] > 1e-12} <= set(a)
        assert len(a) > (400 if steps == 0 else 20)  # (the cut packing expands when let go)
        common = set(a) & set(b)
        fmax = max(abs(v[1]) for v in a.values())
        assert max(abs(a[k][0] - b[k][0]) + abs(a[k][1] - b[k][1]) for k in common) < 1e-12 * fmax
        assert max(abs(a[k][2] - b[k][2]) for k in common) < 1e-12
        if steps:  # the shear history acts: some contact forces have a tangential part
            i, j, fx, fz, _ = ours.pair_forces()
            s_ = ours.state
            nx, nz = s_.x[i] - s_.x[j], s_.z[i] - s_.z[j]
            ft = np.abs(fx * nz - fz * nx) / np.hypot(nx, nz)
            assert ft.max() > 1e-3 * fmax


def test_remove_keeps_the_history(small):
    """remove(): the plug goes (delete_atoms), the other contacts keep their shear
    history, and the run goes on like our engine's after Engine.remove."""
    st = small.copy()
    ours = Engine(st.copy(), threads=1)
    le = make_engine("lammps", st.copy())
    ours.run(200)
    le.run(200)
    n0, nplug = le.state.n, int(np.count_nonzero(le.state.kind == PLUG))
    assert nplug > 0
    ours.remove(ours.state.kind == PLUG)
    le.remove(le.state.kind == PLUG)
    assert le.state.n == n0 - nplug == int(le.lmp.get_natoms()) == ours.state.n
    assert not np.any(le.state.kind == PLUG)
    ours.run(300)
    le.run(300)
    i = ours.state.index_of(le.state.pid)
    assert np.abs(ours.state.x[i] - le.state.x).max() < 1e-9
    assert np.abs(ours.state.z[i] - le.state.z).max() < 1e-9


def test_in_place_changes_are_picked_up(small):
    """The protocol's way: move a grain (and zero its velocity) in state arrays, then
    run. LAMMPS must pick it up: the grain falls freely from there, z0 - g t^2 / 2
    (velocity Verlet is exact under a constant force)."""
    st = small.copy()
    le = make_engine("lammps", st)
    le.run(10)
    s = le.state
    g = np.flatnonzero(s.kind == GRAIN)
    k = g[np.argmin(s.z[g])]
    pid = int(s.pid[k])
    x0, z0 = 0.5 * (s.box[0] + s.box[1]), s.z[g].max() + 5.0
    s.x[k], s.z[k] = x0, z0
    s.vx[k] = s.vz[k] = s.omega[k] = 0.0
    le.run(40)
    k = int(np.flatnonzero(le.state.pid == pid)[0])
    t = 40 * le.params.dt
    assert le.state.x[k] == x0
    assert le.state.z[k] == pytest.approx(z0 - 0.5 * t * t, abs=1e-12)
    assert le.state.vz[k] == pytest.approx(-t, abs=1e-12)


def test_checkpoint_resume_bit_identical(small, tmp_path):
    """save_checkpoint / load_checkpoint of a LammpsEngine (State + write_restart with
    the contact history): the continued run equals the uninterrupted one bit for bit."""
    st = small.copy()
    st.remove(st.kind == PLUG)
    le = make_engine("lammps", st)
    le.run(300)
    save_checkpoint(tmp_path / "c.npz", le, np.random.default_rng(5), {"a": 1})
    le2, rng, extra = load_checkpoint(tmp_path / "c.npz")
    assert le2.kind == "lammps" and extra == {"a": 1} and rng is not None
    assert le2.state.step == le.state.step
    for _ in range(3):
        le.run(400)
        le2.run(400)
    for k in ("x", "z", "vx", "vz", "omega"):
        assert np.array_equal(getattr(le.state, k), getattr(le2.state, k)), k
    # the history did matter: a fresh LAMMPS instance on the saved state (no history)
    # does not reproduce the run
    save_checkpoint(tmp_path / "d.npz", le, None)
    snap = load_checkpoint(tmp_path / "d.npz")[0].state.copy()
    fresh = make_engine("lammps", snap)
    le.run(200)
    fresh.run(200)
    assert np.abs(fresh.state.x - le.state.x).max() > 1e-9


@pytest.fixture(scope="module")
def tiny_fill(tmp_path_factory):
    """A tiny hopper (soft, fast contacts, about 120 grains) filled by the numba engine."""
    import numba

    from hopperjam.fill import fill
    from hopperjam.geometry import Hopper

    old = numba.get_num_threads()
    numba.set_num_threads(1)
    h = Hopper(width=12, wall_height=14.4, D=2.5)
    r = fill(h, 9.6, params=ContactParams(kn=2e5, dt=5e-5), seed=1, ke_threshold=1e-5,
             t_max=40, threads=1)
    numba.set_num_threads(old)
    d = tmp_path_factory.mktemp("tinyfill")
    save_checkpoint(d / "fill.ckpt.npz", r.engine)
    return h, d / "fill.ckpt.npz"


def test_protocol_on_lammps_engine(tiny_fill, tmp_path):
    """DischargeRun on the LammpsEngine: the orifice opens (plugs deleted), grains leave
    and are put back at the top, exits land in the database, nothing is lost."""
    from hopperjam.protocol.discharge import DischargeSettings
    from hopperjam.protocol.run import DischargeRun
    from hopperjam.store import Store

    h, ck = tiny_fill
    eng = convert_engine(load_checkpoint(ck)[0], "lammps", 1)
    pids = np.sort(eng.state.pid[eng.state.kind == GRAIN])
    t0 = eng.state.time
    store = Store(tmp_path / "r.sqlite")
    rid = store.new_run("discharge", "", 3, "test")
    run = DischargeRun(eng, h.orifice_edges(), h.width, DischargeSettings(), store, rid,
                       np.random.default_rng(3), n_avalanches=5, max_time=t0 + 4.0,
                       checkpoint_every_s=1e9)
    run.run()
    run.commit()
    exits = store.exits(rid)
    assert len(exits) >= 3
    times = np.array([e[2] for e in exits])
    assert np.all((times > t0) & (times <= t0 + 4.0 + 1e-9))
    st = run.engine.state
    assert not np.any(st.kind == PLUG)
    assert np.array_equal(np.sort(st.pid[st.kind == GRAIN]), pids)  # every grain still there
    assert st.n == int(run.engine.lmp.get_natoms())
    assert run.ds.total_exits == len(exits)
    # some grains fell far enough to be put back at the top (they leave `crossed`);
    # each put-back was scattered to LAMMPS and followed by a setup
    assert len(run.ds.crossed) < run.ds.total_exits
    assert run.engine.setups >= 3  # first run, after the plug removal, after a put-back
    g = st.kind == GRAIN
    assert st.z[g].min() > -h.exit_depth
    ck2 = store.checkpoint(rid)
    store.close()
    from hopperjam.checkpoint import blob_engine_kind
    assert blob_engine_kind(ck2[2]) == "lammps"


def test_unavailable_message(monkeypatch):
    import hopperjam.lammps_ref as ref

    monkeypatch.setattr(ref, "_lammps_module", None)
    monkeypatch.setitem(sys.modules, "lammps", None)
    with pytest.raises(ref.LammpsUnavailable, match=r"pip install hopperjam\[lammps\]"):
        make_engine("lammps", State.from_arrays([0.0], [0.0], [1.0], [GRAIN], density=1.0))


# ------------------------------------------------------------------ the command line
TINY = tiny_hopper(ke_threshold=1e-5) + """\
[run]
n_avalanches = 3
max_time = {max_time}
seed = 3
checkpoint_every = 60.0
fill_checkpoint = "{fill}"
"""


def _env():
    env = dict(os.environ)
    env["NUMBA_NUM_THREADS"] = "1"
    env["OMP_NUM_THREADS"] = "1"
    return env


def _exits(db):
    con = sqlite3.connect(db)
    try:
        return con.execute("SELECT avalanche, orifice, time FROM exits ORDER BY rowid").fetchall()
    finally:
        con.close()


@pytest.fixture(scope="module")
def cli_fill(tiny_fill):
    """The tiny fill's checkpoint, for run.fill_checkpoint."""
    return tiny_fill[1]


def _run_cli(cmd, tmp, fill, name, max_time=1.5, extra=()):
    cfg = tmp / f"{name}.toml"
    cfg.write_text(TINY.format(max_time=max_time, fill=fill))
    r = subprocess.run([*cmd, "run", str(cfg), "--out", str(tmp / name), "--quiet", *extra],
                       env=_env(), capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout + r.stderr
    return r, _exits(tmp / name / "results.sqlite")


def _checkpoint_state(db):
    """Positions (by pid) and step of the run's checkpoint in results.sqlite."""
    import io

    con = sqlite3.connect(db)
    try:
        blob = con.execute("SELECT blob FROM checkpoints").fetchone()[0]
    finally:
        con.close()
    with np.load(io.BytesIO(blob), allow_pickle=False) as f:
        o = np.argsort(f["state.pid"])
        return f["state.pid"][o], f["state.x"][o], f["state.z"][o], int(f["step"])


def test_cli_run_engine_lammps(cli_fill, tmp_path):
    """hopperjam run --engine lammps: results in results.sqlite; --resume continues
    with the LAMMPS engine and refuses to switch engines."""
    hj = [sys.executable, "-m", "hopperjam.cli"]
    r, ex = _run_cli(hj, tmp_path, cli_fill, "l", max_time=1.4, extra=["--engine", "lammps"])
    assert "engine lammps" in r.stderr
    assert len(ex) >= 1
    cfg = tmp_path / "l.toml"
    cfg.write_text(TINY.format(max_time=1.8, fill=cli_fill))
    r2 = subprocess.run([*hj, "run", "--resume", str(tmp_path / "l"), str(cfg), "--quiet",
                         "--engine", "cpu"], env=_env(), capture_output=True, text=True,
                        timeout=300)
    assert r2.returncode == 2 and "a LAMMPS run continues on LAMMPS" in r2.stderr
    r3 = subprocess.run([*hj, "run", "--resume", str(tmp_path / "l"), str(cfg), "--quiet",
                         "--engine", "lammps"], env=_env(), capture_output=True, text=True,
                        timeout=300)
    assert r3.returncode == 0, r3.stderr
    ex3 = _exits(tmp_path / "l" / "results.sqlite")
    assert ex3[:len(ex)] == ex  # nothing lost or counted twice
    # the stopped-and-resumed run is the uninterrupted one, bit for bit
    _, exu = _run_cli(hj, tmp_path, cli_fill, "u", max_time=1.8, extra=["--engine", "lammps"])
    assert exu == ex3 and len(exu) > len(ex) - 1
    pu, xu, zu, su = _checkpoint_state(tmp_path / "u" / "results.sqlite")
    pl, xl, zl, sl = _checkpoint_state(tmp_path / "l" / "results.sqlite")
    assert su == sl and np.array_equal(pu, pl)
    assert np.array_equal(xu, xl) and np.array_equal(zu, zl)


def _mpiexec():
    for name in ("mpiexec", "mpirun"):
        p = Path(sys.prefix) / "bin" / name
        if p.exists():
            return str(p)
    return shutil.which("mpiexec")


@pytest.mark.skipif(_mpiexec() is None, reason="mpiexec not found (the mpich wheel ships it)")
def test_mpirun_two_ranks_matches_one(cli_fill, tmp_path):
    """mpirun -np 2 hopperjam run --engine lammps: one run in the database (rank 0
    writes), and the same discharge as -np 1 until the runs diverge (the domain
    decomposition changes the order of the force sums): after 0.6 tau the grains are
    at the same places to 1e-6 d. (Measured over 6 tau: the first 4 exits at the same
    sampled times, the 5th 0.1 tau apart.)"""
    try:
        import mpi4py  # noqa: F401
    except ImportError:
        pytest.skip("mpi4py not installed (pip install hopperjam[lammps])")
    hj = [sys.executable, "-m", "hopperjam.cli"]
    _, one = _run_cli(hj, tmp_path, cli_fill, "np1", max_time=0.6, extra=["--engine", "lammps"])
    r, two = _run_cli([_mpiexec(), "-np", "2", *hj], tmp_path, cli_fill, "np2", max_time=0.6,
                      extra=["--engine", "lammps"])
    assert "2 MPI ranks" in r.stderr
    assert two == one
    p1, x1, z1, s1 = _checkpoint_state(tmp_path / "np1" / "results.sqlite")
    p2, x2, z2, s2 = _checkpoint_state(tmp_path / "np2" / "results.sqlite")
    assert s1 == s2 and np.array_equal(p1, p2)
    assert max(np.abs(x1 - x2).max(), np.abs(z1 - z2).max()) < 1e-6
    with np.load(cli_fill) as f:  # the grains above the orifice have moved since the fill
        zf = dict(zip(f["state.pid"].tolist(), f["state.z"].tolist()))
    assert np.abs(z1 - np.array([zf[p] for p in p1.tolist()])).max() > 0.1
    con = sqlite3.connect(tmp_path / "np2" / "results.sqlite")
    assert con.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 1
    con.close()


def _ranks(below):
    """{rank: pid} of the MPI ranks among the pids ``below`` (their PMI_RANK)."""
    out = {}
    for q in below:
        for e in procs.environ(q):
            if e.startswith(b"PMI_RANK="):
                out[int(e.split(b"=", 1)[1])] = q
    return out


@pytest.mark.skipif(_mpiexec() is None, reason="mpiexec not found (the mpich wheel ships it)")
@pytest.mark.parametrize("signum, rc, to", [("SIGTERM", 143, "mpiexec"), ("SIGINT", 130, "mpiexec"),
                                            ("SIGTERM", None, "rank 1")])
def test_mpirun_two_ranks_stopped_by_a_signal_commit_and_resume(cli_fill, tmp_path, signum, rc,
                                                                to):
    """SIGTERM (a batch system's time limit) or SIGINT to mpiexec, which passes it to
    both ranks, or SIGTERM to rank 1 alone: both ranks stop at the same check (a signal
    on any rank stops them all), rank 0 commits there, though no periodic checkpoint was
    due, and says so in one line; no process is left; the run resumes on two ranks."""
    import signal
    import time

    try:
        import mpi4py  # noqa: F401
    except ImportError:
        pytest.skip("mpi4py not installed (pip install hopperjam[lammps])")
    cfg = tmp_path / "c.toml"
    cfg.write_text(TINY.format(max_time=200.0, fill=cli_fill).replace(
        "checkpoint_every = 60.0", "checkpoint_every = 1e6"))
    out = tmp_path / "out"
    db = out / "results.sqlite"
    hj = [_mpiexec(), "-np", "2", sys.executable, "-m", "hopperjam.cli"]
    proc = subprocess.Popen([*hj, "run", str(cfg), "--out", str(out), "--engine", "lammps",
                             "--quiet"], env=_env(), start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        t0 = time.monotonic()
        first = None
        while first is None:
            assert proc.poll() is None and time.monotonic() - t0 < 240, proc.stdout.read()
            try:
                con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
                first = con.execute("SELECT step, time FROM checkpoints").fetchone()
                con.close()
            except sqlite3.OperationalError:  # not created yet
                pass
            time.sleep(0.1)
        time.sleep(2.0)
        below = procs.descendants(proc.pid)
        ranks = _ranks(below)
        assert sorted(ranks) == [0, 1], below
        target = proc.pid if to == "mpiexec" else ranks[1]
        os.kill(target, getattr(signal, signum))
        text, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    if rc is None:  # (mpiexec's status then is the first nonzero rank's)
        assert proc.returncode in (130, 143), text
    else:
        assert proc.returncode == rc, text
    assert "Traceback" not in text
    lines = [ln for ln in text.splitlines() if ln.startswith("hopperjam:")]
    assert len(lines) == 1 and "holds every result up to the interrupt" in lines[0], text
    con = sqlite3.connect(db)
    (step, t), = con.execute("SELECT step, time FROM checkpoints").fetchall()
    n_exits = con.execute("SELECT COUNT(*) FROM exits").fetchone()[0]
    con.close()
    assert step > first[0] and step % 100 == 0
    assert [q for q in below if procs.alive(q)] == []  # the proxy and both ranks have ended
    cfg.write_text(TINY.format(max_time=t - first[1] + 0.3, fill=cli_fill))
    r = subprocess.run([*hj, "run", "--resume", str(out), str(cfg), "--quiet", "--engine",
                        "lammps"], env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert len(_exits(db)) >= n_exits


def _wait_for(cond, proc, what, limit=240.0):
    import time

    t0 = time.monotonic()
    while not cond():
        assert proc.poll() is None, f"ended before {what}: {proc.stdout.read()}"
        assert time.monotonic() - t0 < limit, f"no {what} within {limit:g} s"
        time.sleep(0.05)


@pytest.mark.skipif(_mpiexec() is None, reason="mpiexec not found (the mpich wheel ships it)")
@pytest.mark.parametrize("to", ["mpiexec", "rank 1"])
def test_mpirun_interrupted_during_the_fill_keeps_it_and_continues_it(tmp_path, to):
    """SIGTERM during the fill that rank 0 makes while rank 1 waits, to mpiexec (both
    ranks) or to rank 1 alone (passed on to rank 0): rank 0's fill stops at its next
    check and keeps its partial file, rank 1 is released; status 143, one line, no
    MPI abort, no process left. Run again, the fill continues from that file (and,
    stopped again, keeps a later state). (Before: rank 0 said "error: Interrupted()" and
    aborted the job with status 2; a signal to rank 1 alone left the job hanging.)"""
    import signal

    from hopperjam.checkpoint import blob_summary

    try:
        import mpi4py  # noqa: F401
    except ImportError:
        pytest.skip("mpi4py not installed (pip install hopperjam[lammps])")
    cfg = tmp_path / "f.toml"  # never settles before t_max = 200 tau: a long fill
    cfg.write_text(tiny_hopper(ke_threshold=1e-14).replace("t_max = 40.0", "t_max = 200.0")
                   + "[run]\nn_avalanches = 3\nseed = 3\ncheckpoint_every = 0.2\n")
    out = tmp_path / "out"
    part = out / "fill.partial.npz"
    hj = [_mpiexec(), "-np", "2", sys.executable, "-m", "hopperjam.cli", "run", str(cfg),
          "--out", str(out), "--engine", "lammps", "--quiet"]
    times = []
    for call in range(2):
        proc = subprocess.Popen(hj, env=_env(), start_new_session=True, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        try:
            if call == 0:  # the fill has written its partial file: it is filling
                _wait_for(part.is_file, proc, "partial fill")
            else:  # ... and continued from it, written again later
                _wait_for(lambda: blob_summary(part.read_bytes())["time"] > times[0], proc,
                          "continued fill")
            below = procs.descendants(proc.pid)
            ranks = _ranks(below)
            assert sorted(ranks) == [0, 1], below
            os.kill(proc.pid if to == "mpiexec" else ranks[1], signal.SIGTERM)
            text, _ = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        assert proc.returncode == 143, text
        assert "Traceback" not in text and "Abort" not in text, text
        lines = [ln for ln in text.splitlines() if ln.startswith("hopperjam:")]
        times.append(blob_summary(part.read_bytes())["time"])
        said = (f"hopperjam: interrupted during the fill; {part} keeps it "
                f"(t = {times[-1]:.2f} tau): run the same command again to continue")
        if call == 0:
            assert lines == [said], text
        else:
            assert lines == [f"hopperjam: continuing the interrupted fill in {part} "
                             f"(t = {times[0]:.2f} tau)", said], text
        assert [q for q in below if procs.alive(q)] == []
        assert not (out / "fill.ckpt.npz").exists()
    assert times[1] > times[0]


@pytest.mark.skipif(_mpiexec() is None, reason="mpiexec not found (the mpich wheel ships it)")
def test_mpirun_error_before_the_run_is_one_line(cli_fill, tmp_path):
    """An error on rank 0 before the run (here: the cpu engine asked for on two ranks)
    ends both ranks with status 2 and the one line, without MPI's abort message."""
    try:
        import mpi4py  # noqa: F401
    except ImportError:
        pytest.skip("mpi4py not installed (pip install hopperjam[lammps])")
    cfg = tmp_path / "e.toml"
    cfg.write_text(TINY.format(max_time=1.0, fill=cli_fill))
    r = subprocess.run([_mpiexec(), "-np", "2", sys.executable, "-m", "hopperjam.cli", "run",
                        str(cfg), "--out", str(tmp_path / "o"), "--engine", "cpu", "--quiet"],
                       env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    assert r.stdout == "" and r.stderr.splitlines() == [
        "hopperjam: error: mpirun with 2 ranks: only the LAMMPS engine runs on several ranks "
        "(use --engine lammps or engine.kind = \"lammps\")"], r.stderr


@pytest.mark.skipif(_mpiexec() is None, reason="mpiexec not found (the mpich wheel ships it)")
def test_mpirun_of_another_command_is_one_line(tmp_path):
    """mpiexec -np 2 hopperjam fill: both ranks would fill the same folder (one won its
    lock, the other failed on it); now status 2, one line from rank 0, nothing made."""
    cfg = tmp_path / "f.toml"
    cfg.write_text(tiny_hopper())
    r = subprocess.run([_mpiexec(), "-np", "2", sys.executable, "-m", "hopperjam.cli", "fill",
                        str(cfg), "--out", str(tmp_path / "o"), "--quiet"], env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.splitlines() == [
        "hopperjam: error: mpirun with 2 ranks: only 'hopperjam run' (engine lammps) runs on "
        "several ranks; run 'hopperjam fill' without mpirun"], r.stderr
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------- engine choice, validate
def _args(engine):
    import argparse

    return argparse.Namespace(engine=engine)


def test_engine_choice_errors(monkeypatch):
    """--engine / engine.kind: cuda is refused, several MPI ranks need lammps, and a
    missing lammps package is one line with the install hint."""
    import hopperjam.lammps_ref as ref
    from hopperjam.cli.run import UserError, _engine_kind
    from hopperjam.config import loads_config
    from hopperjam.engines.mpi import World

    cfg = loads_config(TINY.format(max_time=1.0, fill="x").replace('fill_checkpoint = "x"\n', ""))

    class Two(World):
        rank, size = 0, 2

        def __init__(self):
            pass

    one = World(None)
    assert _engine_kind(_args(None), cfg, one) == "cpu"
    assert _engine_kind(_args("lammps"), cfg, one) == "lammps"
    with pytest.raises(UserError, match="only the LAMMPS engine runs on several ranks"):
        _engine_kind(_args("cpu"), cfg, Two())
    with pytest.raises(UserError, match="cuda"):
        _engine_kind(_args("cuda"), cfg, one)
    monkeypatch.setattr(ref, "_lammps_module", None)
    monkeypatch.setitem(sys.modules, "lammps", None)
    with pytest.raises(UserError, match=r"engine 'lammps': .*pip install hopperjam\[lammps\]"):
        _engine_kind(_args("lammps"), cfg, one)


def test_validate_two_grain_rows_and_table():
    """The validate rows' two-grain trajectory check (the function the table uses) and
    the table's notes for rows without a relative error."""
    from hopperjam.validate import format_table, two_grain_trajectory_error

    assert two_grain_trajectory_error(0.5, nsteps=800) < 1e-10
    rows = [dict(check="a", measured=0.11, reference=0.025, rel_error=float("nan"),
                 tol=float("nan"), ok=True, unit="tau", note="must exceed 0.025 tau")]
    text = format_table(rows)
    assert "yes [1]" in text and "[1] must exceed 0.025 tau" in text


def test_release_aborts_when_a_rank_never_arrives(monkeypatch):
    """World.release (rank 0 ending before the run): a rank that has ended meanwhile never
    reaches the barrier; after RELEASE_WAIT_S the job is aborted with the status, not
    left hanging. With every rank there, the "stop" plan is broadcast instead."""
    from hopperjam.engines import mpi

    class Comm:
        def __init__(self, arrives):
            self.arrives, self.aborted, self.sent = arrives, None, []

        def Get_rank(self):
            return 0

        def Get_size(self):
            return 2

        def Ibarrier(self):
            comm = self

            class Req:
                def Test(self):
                    return comm.arrives

            return Req()

        def Abort(self, rc):
            self.aborted = rc
            raise SystemExit(rc)  # (MPI_Abort does not return)

        def bcast(self, obj, root=0):
            self.sent.append(obj)
            return obj

    monkeypatch.setattr(mpi, "RELEASE_WAIT_S", 0.2)
    gone = mpi.World(Comm(arrives=False))
    with pytest.raises(SystemExit):
        gone.release(130)
    assert gone.comm.aborted == 130 and gone.comm.sent == []
    there = mpi.World(Comm(arrives=True))
    there.release(2)
    assert there.comm.sent == [{"stop": 2}] and there.plan_shared
    there.release(2)  # once only
    assert there.comm.sent == [{"stop": 2}]
