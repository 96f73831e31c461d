"""Cross-checks of our engine against LAMMPS run in-process (hopperjam.lammps_ref).

Needs the optional ``lammps`` package: pip install hopperjam[lammps].
"""
import sys

import numpy as np
import pytest

from hopperjam import lammps_ref as L
from hopperjam.engines.cpu import ContactParams, Engine
from hopperjam.state import GRAIN, PLUG, State

SKIP_REASON = f"LAMMPS Python module not importable; install it with: {L.INSTALL_HINT}"
needs_lammps = [pytest.mark.lammps, pytest.mark.skipif(not L.lammps_available(), reason=SKIP_REASON)]


#: force agreement required, relative to the largest force (see test_forces_settled_packing)
REL_TOL = 1e-14


def lammps_test(f):
    for m in needs_lammps:
        f = m(f)
    return f


@pytest.fixture(scope="module")
def settled():
    path = L.default_bench_data()
    if not path.exists():
        pytest.skip(f"shared benchmark data {path} not found")
    from hopperjam.io.lammps_data import read_data
    return read_data(path)


def sorted_by_pid(st, name):
    return getattr(st, name)[st.index_of(np.sort(st.pid))]


def test_unavailable_message(monkeypatch):
    monkeypatch.setattr(L, "_lammps_module", None)
    monkeypatch.setitem(sys.modules, "lammps", None)  # makes `import lammps` fail
    with pytest.raises(L.LammpsUnavailable, match=r"pip install hopperjam\[lammps\]"):
        L.load_lammps()
    assert not L.lammps_available()
    assert issubclass(L.LammpsUnavailable, RuntimeError)


@lammps_test
def test_forces_settled_packing(settled):
    """Static settled hopper, plug in place: per-particle forces, torques and
    per-atom stresses equal LAMMPS' run 0 to round-off."""
    st = settled.copy()
    ref = L.lammps_forces(st)
    eng = Engine(st, threads=1)
    eng.compute_forces(update=False)
    idx = st.index_of(ref["pid"])
    assert np.array_equal(st.pid[idx], ref["pid"])
    fscale = np.abs(np.r_[ref["fx"], ref["fz"]]).max()
    assert fscale > 10.0  # the bottom of a ~60 d deep packing carries a lot
    g = ~ref["frozen"]
    assert g.sum() == settled.n_grains
    assert np.all(ref["frozen_raw_fx"] == 0.0)  # fix freeze zeroes them in LAMMPS
    # Measured: 1.2e-16 of the largest force (docs/validation.md), the same operations
    # in the same order as LAMMPS. The round-off floor of a build that rounds otherwise
    # (FMA, fast-math) is higher: the overlap radsum - r of a contact carries ~1 ulp of
    # r (d), times kn = 2e6 that is ~4e-10 mg per contact, ~2e-12 of the largest force
    # here. REL_TOL = 1e-14 sits between the two: it fails on such a build, which then
    # needs its own look, rather than hide a real difference of that size.
    tol = REL_TOL * fscale
    for k in ("fx", "fz"):
        err = np.abs(getattr(st, k)[idx] - ref[k])
        assert err[g].max() < tol, (k, err[g].max() / fscale)
        assert err[~g].max() < tol, (k, err[~g].max() / fscale)  # rebuilt from pair/local
    tq_err = np.abs(st.torque[idx] - ref["torque"]).max()
    assert tq_err < tol * float(st.radius.max())
    # per-contact forces: same touching pairs
    pi, pj, pfx, pfz, _ = eng.pair_forces()
    assert len(pi) == len(ref["pair_i"])
    # per-atom stress (virial) from our per-pair forces
    dx = st.x[pi] - st.x[pj]
    dz = st.z[pi] - st.z[pj]
    for key, prod in (("sxx", dx * pfx), ("szz", dz * pfz), ("sxz", dx * pfz)):
        s = np.zeros(st.n)
        np.add.at(s, pi, -0.5 * prod)
        np.add.at(s, pj, -0.5 * prod)
        sscale = np.abs(ref["szz"]).max()
        assert np.abs(s[idx] - ref[key]).max() < REL_TOL * sscale, key


def _two_grains(dz, omega2, vz1=0.0):
    rad = 0.5 * 0.9 + 0.5 * 1.0
    gap = 0.02
    x2 = np.sqrt(rad ** 2 - dz ** 2) + gap
    return State.from_arrays([0.0, x2], [0.0, dz], [1.0, 0.9], [GRAIN, GRAIN],
                             density=6.0 / np.pi, convention="lammps-sphere",
                             vx=[1.0, -1.0], vz=[vz1, 0.0], omega=[0.0, omega2],
                             box=(-5.0, 5.0, -5.0, 5.0))


def _our_trajectory(st, params, nsteps, every):
    eng = Engine(st, params, threads=1)
    xs = [sorted_by_pid(st, "x").copy()]
    zs = [sorted_by_pid(st, "z").copy()]
    for _ in range(nsteps // every):
        eng.run(every)
        xs.append(sorted_by_pid(st, "x").copy())
        zs.append(sorted_by_pid(st, "z").copy())
    return np.array(xs), np.array(zs)


@lammps_test
@pytest.mark.parametrize("g", [0.0, 1.0])
@pytest.mark.parametrize("case", ["head-on", "oblique", "oblique-sliding"])
def test_two_grain_collision(case, g):
    """Binary collisions (pids 0, 1; no walls): whole trajectories agree."""
    dz, om = {"head-on": (0.0, 3.0), "oblique": (0.5, 0.0), "oblique-sliding": (0.8, -20.0)}[case]
    params = ContactParams(g=g)
    st = _two_grains(dz, om)
    nsteps, every = 1600, 4
    ref = L.lammps_run(st, params, nsteps, sample_every=every)
    xs, zs = _our_trajectory(st, params, nsteps, every)
    assert np.array_equal(ref["traj_steps"], np.arange(0, nsteps + 1, every))
    i = st.index_of(ref["pid"])
    # the grains did collide (velocities changed) and separated
    assert np.all(np.abs(st.vx[i] - np.array([1.0, -1.0])) > 0.1)
    assert np.abs(xs - ref["traj_x"]).max() < 1e-10
    assert np.abs(zs - ref["traj_z"]).max() < 1e-10
    for k in ("vx", "vz", "omega"):
        assert np.abs(getattr(st, k)[i] - ref[k]).max() < 1e-8, k
    if case != "head-on" or om:
        assert np.abs(ref["omega"]).max() > 0.1  # friction acted


@lammps_test
def test_short_discharge_trajectory(settled):
    """Settled hopper with the plug removed: 400 steps of both codes agree."""
    st = settled.copy()
    st.remove(st.kind == PLUG)
    nsteps = 400
    ref = L.lammps_run(st, None, nsteps)
    Engine(st, threads=1).run(nsteps)
    i = st.index_of(ref["pid"])
    assert np.abs(st.x[i] - ref["x"]).max() < 1e-9
    assert np.abs(st.z[i] - ref["z"]).max() < 1e-9
    assert np.abs(st.vz[i] - ref["vz"]).max() < 1e-7
    # something moved: grains above the orifice accelerate
    assert np.abs(ref["vz"]).max() > 1e-3


@pytest.mark.slow
@lammps_test
def test_discharge_trajectory_divergence_time(settled):
    """From the same opened state, LAMMPS and hopperjam stay together until chaos
    amplifies round-off: report the first sampled time at which the positions differ
    by 1e-6 d (must be well past 1000 steps = 0.025 tau)."""
    from hopperjam.validate import divergence_time

    st = settled.copy()
    st.remove(st.kind == PLUG)
    first, _, _ = divergence_time(st, nsteps=20000, every=250)
    print(f"positions first differ by 1e-6 d at step {first} (t = {first and first * 2.5e-5} tau)")
    assert first is None or first > 1000


@pytest.mark.slow
@lammps_test
def test_validate_against_lammps_table_passes(settled):
    """The table of ``hopperjam validate --against lammps`` end to end (about 20 s): every
    row within its tolerance, the LAMMPS rows among them (measured: forces 1.2e-16 of the
    largest, per-contact 9.8e-18, stresses 2.2e-16, trajectories 0 to 1.6e-19 d, the
    divergence after 0.11 tau)."""
    from hopperjam.validate import run_validation

    rows = run_validation(against_lammps=True, progress=None)
    assert len(rows) >= 17 and sum("LAMMPS" in r["check"] or "pair/local" in r["check"]
                                   or "stress/atom" in r["check"] for r in rows) >= 6
    assert [r["check"] for r in rows if not r["ok"]] == []


def test_the_shipped_benchmark_case_is_the_shared_one(tmp_path, monkeypatch):
    """src/hopperjam/data/hopper_D8_settled.data.xz unpacks to the shared case byte for
    byte (its sha256; and the shared file itself where this machine has it), and
    default_bench_data falls back to it, unpacked once into the cache, where
    ../shared/bench is missing; a damaged cached copy is unpacked again."""
    import hashlib

    def sha(p):
        return hashlib.sha256(p.read_bytes()).hexdigest()

    shared = L.default_bench_dir() / "hopper_D8_settled.data"
    if shared.is_file():
        assert sha(shared) == L.BENCH_SHA256
    monkeypatch.setenv("HOPPERJAM_BENCH_DIR", str(tmp_path / "no-such-folder"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    path = L.default_bench_data()
    assert path == tmp_path / "cache" / "hopperjam" / "hopper_D8_settled.data"
    assert sha(path) == L.BENCH_SHA256
    from hopperjam.io.lammps_data import read_data

    st = read_data(path)  # the README's counts: 4736 grains, 286 wall, 9 plug particles
    from hopperjam.state import GRAIN, PLUG, WALL

    assert [int(np.sum(st.kind == k)) for k in (GRAIN, WALL, PLUG)] == [4736, 286, 9]
    before = path.stat().st_mtime_ns
    assert L.default_bench_data() == path and path.stat().st_mtime_ns == before  # reused
    path.write_text("damaged")
    assert sha(L.default_bench_data()) == L.BENCH_SHA256
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # no temporary left
