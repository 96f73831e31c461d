"""The 3D engine (spheres): the law, the lists, analytic checks, checkpoints, LAMMPS.

Units: d, m, tau = sqrt(d/g). The scenarios live in hopperjam.validate3d.
"""
import math

import numpy as np
import pytest

from hopperjam import lammps_ref as L
from hopperjam.engines.cpu3d import Engine3D
from hopperjam.kernels.contact import hooke_history, hooke_history_3d
from hopperjam.kernels.neighbors3d import brute_force_pairs_3d
from hopperjam.kernels.step3d import forces_all_pairs_3d
from hopperjam.params import ContactParams
from hopperjam.state import GRAIN, WALL
from hopperjam.state3d import State3D
from hopperjam.validate3d import (TOL3D, energy_drift_3d, gas_3d, head_on_3d, incline_3d,
                                  oblique_impact, packing_3d)

KN, KT, GN, GT, MU, DT = 2e6, 2e6 * 2 / 7, 50.0, 25.0, 0.5, 2.5e-5
#: sha256 of _law_2d_outputs() with the 2D law as it was before 2D and 3D shared their
#: formulas (commit dc52b8f; the same with the shared helpers)
LAW_2D_SHA256 = "19fefd22b3d7428a2b588ee03b754b90e9551bb21708544a0e70c43183033009"


def _random_pairs(rng, n, scale):
    d = rng.normal(size=(n, 3))
    rs = rng.uniform(0.9, 1.1, n)
    d *= (rs * rng.uniform(0.97, 1.02, n) / np.linalg.norm(d, axis=1))[:, None]
    return (d, rs, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.uniform(0.3, 1, n),
            scale * rng.normal(size=(n, 3)))


@pytest.mark.parametrize("update", [0.0, 1.0])
def test_3d_law_on_a_plane_is_the_2d_law_bit_for_bit(update):
    """Every y-free planar contact (LAMMPS' 2D: x, y in the plane, rotation about z):
    the 3D law gives the 2D law's numbers exactly (the shared formulas, plus exact
    additions of zero), sliding and sticking contacts, fresh and old histories."""
    rng = np.random.default_rng(1)
    for scale in (0.0, 1e-4, 1e-2):
        d, rs, v, w, me, s = _random_pairs(rng, 400, scale)
        for k in range(400):
            a = hooke_history(d[k, 0], d[k, 1], rs[k], v[k, 0], v[k, 1], w[k, 2], me[k],
                              s[k, 0], s[k, 1], KN, KT, 1 / KT, GN, GT, MU, DT, update)
            b = hooke_history_3d(d[k, 0], d[k, 1], 0.0, rs[k], v[k, 0], v[k, 1], 0.0, 0.0, 0.0,
                                 w[k, 2], me[k], s[k, 0], s[k, 1], 0.0, KN, KT, 1 / KT, GN, GT,
                                 MU, DT, update)
            assert (b[0], b[1], b[5], b[6], b[7], b[9]) == (a[0], a[1], a[2], a[3], a[4], a[5])
            assert b[2] == 0.0 and b[3] == 0.0 and b[4] == 0.0 and b[8] == 0.0


def test_3d_law_rotates_with_the_frame():
    """Rotating positions, velocities, spins and history rotates force, torque and the
    new history (to round-off: the rotated r_ij has ~1 ulp of another length, which the
    overlap r_i + r_j - r passes on as kn * 1e-16 d, hence the kn term): the law has no
    preferred axis."""
    rng = np.random.default_rng(2)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    d, rs, v, w, me, s = _random_pairs(rng, 300, 1e-3)
    s -= ((s * d).sum(axis=1) / (d * d).sum(axis=1))[:, None] * d  # in the tangent plane
    n_touch = 0
    for k in range(300):
        args = lambda R: (*(R @ d[k]), rs[k], *(R @ v[k]), *(R @ w[k]), me[k], *(R @ s[k]),  # noqa: E731
                          KN, KT, 1 / KT, GN, GT, MU, DT, 1.0)
        a = np.array(hooke_history_3d(*args(np.eye(3))))
        b = np.array(hooke_history_3d(*args(q)))
        for sl in (slice(0, 3), slice(3, 6), slice(6, 9)):
            scale = max(np.abs(a[sl]).max(), 1e-300)
            atol = KN * 1e-15 if sl.start < 6 else 1e-15  # the history: ~1e-3 d
            assert np.abs(q @ a[sl] - b[sl]).max() <= 1e-12 * scale + atol
        n_touch += a[9] > 0
    assert n_touch > 100


@pytest.mark.parametrize("capacity", [None, 10])
def test_cell_list_equals_brute_force_3d(capacity):
    """The cell + Verlet list lists exactly the brute-force pairs (also after an
    overflow of a too-small buffer), and forces through it equal all-pairs forces."""
    st = packing_3d(v=1.0)
    params = ContactParams(overlap_max=1.0)
    eng = Engine3D(st, params)
    if capacity:
        eng.rebuild(capacity=capacity)
        assert eng.overflows >= 1 and eng.contacts.capacity > eng.contacts.npairs
    s = eng.state
    bf = brute_force_pairs_3d(s.x, s.y, s.z, s.radius, ~s.mobile, params.skin)
    expected = {(int(min(s.pid[i], s.pid[j])), int(max(s.pid[i], s.pid[j]))) for i, j in bf}
    assert eng.listed_pairs() == expected
    assert len(expected) == eng.contacts.npairs > 200
    shear = np.zeros((3, s.n, s.n))
    for update in (False, True):
        eng.compute_forces(update=update)
        f, t = forces_all_pairs_3d(s.pos, s.vel, s.omega, s.radius, s.inv_mass, ~s.mobile,
                                   eng.gforce, params.kn, params.kt_, params.gamma_n,
                                   params.gamma_t_, params.mu, params.dt, float(update), shear)
        np.testing.assert_allclose(s.force, f, rtol=0, atol=1e-12 * np.abs(f).max())
        np.testing.assert_allclose(s.torque, t, rtol=0, atol=1e-12 * np.abs(t).max())


def test_history_carried_through_rebuilds():
    """A gas with a tiny skin (the list rebuilt every few steps, particles re-sorted,
    the history carried) follows the same trajectory as with a skin so large that the
    list is never rebuilt, to round-off."""
    out = []
    for skin in (0.002, 3.0):
        eng = Engine3D(gas_3d(), ContactParams(skin=skin, mu=0.3))
        eng.run(4000)
        s = eng.state
        o = np.argsort(s.pid)
        out.append((eng.rebuilds, s.pos[:, o], s.omega[:, o]))
    assert out[0][0] > 20 and out[1][0] == 1
    assert np.abs(out[0][1] - out[1][1]).max() < 1e-9
    assert np.abs(out[0][2] - out[1][2]).max() < 1e-7


@pytest.mark.parametrize("frozen_partner", [False, True])
def test_head_on_restitution_and_contact_time_3d(frozen_partner):
    e, tc, e_exp, tc_exp, eng = head_on_3d(frozen_partner)
    assert e == pytest.approx(e_exp, rel=TOL3D["head_on"])
    assert tc == pytest.approx(tc_exp, rel=TOL3D["head_on"])
    s = eng.state
    assert np.abs(s.omega).max() < 1e-9  # head-on: no spin
    if not frozen_partner:
        p = (s.mass * s.vel).sum(axis=1)
        assert np.linalg.norm(p - s.mass[0] * np.array([1, 2, 2]) / 3) < 1e-12


def test_oblique_sticking_impact_reverses_the_tangential_velocity():
    """mu large, no dissipation: the contact point's tangential velocity is reversed
    (kt = 2/7 kn: the tangential period equals the normal one for solid spheres);
    linear momentum exact, angular momentum about the origin to overlap / d."""
    r = oblique_impact(mu=1e3)
    assert r["beta"] == pytest.approx(-1.0, abs=TOL3D["sticking"])
    assert r["spin_off"] < 1e-9 * abs(r["spin"])  # spin about n x t only
    assert r["L"] < 1e-3 * r["m"] * 0.1
    s = r["engine"].state
    assert np.linalg.norm((s.mass * s.vel).sum(axis=1) - r["p0"]) < 1e-12


def test_oblique_sticking_impact_on_a_wall():
    r = oblique_impact(mu=1e3, wall=True)
    assert r["beta"] == pytest.approx(-1.0, abs=TOL3D["wall_impact"])
    assert r["jn"] == pytest.approx(2 * r["m"] * 1.0, rel=1e-3)  # e = 1 without damping


def test_oblique_sliding_impact_impulse_ratio_and_spin_up():
    """On a flat wall, a contact that slides throughout (gamma = 0): J_n = 2 m v_n
    (e = 1), J_t = mu J_n, spin-up omega = r J_t / I about n x t."""
    mu = 0.1
    r = oblique_impact(mu=mu, v_t=2.0, wall=True)
    assert r["jn"] == pytest.approx(2 * r["m"] * 1.0, rel=1e-3)
    assert r["jt"] / r["jn"] == pytest.approx(mu, rel=TOL3D["wall_impact"])
    assert r["spin"] == pytest.approx(r["r"] * r["jt"] / r["I"], rel=TOL3D["wall_impact"])
    assert r["spin_off"] < 1e-9 * abs(r["spin"])
    assert r["beta"] > 0.5  # still sliding forward at the end


def test_slides_above_threshold_on_incline_3d():
    """tan(theta) = 7 mu (twice the rolling threshold 7/2 mu of a solid sphere): it
    slides, a = g (sin - mu cos), spin-up mu m g cos r / I, straight downhill."""
    mu = 0.2
    th = math.atan(2 * 3.5 * mu)
    a, alpha, off, m, inertia = incline_3d(th, mu)
    assert a == pytest.approx(math.sin(th) - mu * math.cos(th), rel=TOL3D["sliding"])
    assert alpha == pytest.approx(mu * m * math.cos(th) * 0.5 / inertia, rel=TOL3D["sliding"])
    assert off < 1e-6


def test_rolls_below_threshold_on_incline_3d():
    """tan(theta) = 7/4 mu (half the threshold): it rolls, a = 5/7 g sin, alpha r = a."""
    mu = 0.2
    th = math.atan(0.5 * 3.5 * mu)
    a, alpha, off, _, _ = incline_3d(th, mu)
    assert a == pytest.approx(5 / 7 * math.sin(th), rel=TOL3D["rolling"])
    assert alpha * 0.5 == pytest.approx(a, rel=TOL3D["rolling"])


def test_energy_conserved_without_dissipation_3d():
    """gamma = 0, mu = 0: the total energy of a gas under gravity in a box of frozen
    spheres (many collisions, list rebuilds) is conserved to TOL3D['drift']."""
    drift, eng = energy_drift_3d(mu=0.0)
    assert eng.rebuilds > 20
    assert drift < TOL3D["drift"]


def test_energy_with_sticking_springs_3d():
    """gamma = 0, mu = 1e3 (tangential springs that never slide): the energy, elastic
    tangential part 1/2 kt |s|^2 included, is kept to TOL3D['drift_sticking'] and the
    loss is the time step's: several times smaller at dt / 2."""
    drift, _ = energy_drift_3d(mu=1e3)
    assert drift < TOL3D["drift_sticking"]
    half, _ = energy_drift_3d(steps=80000, mu=1e3, dt=1.25e-5)
    assert half < drift / 3


def test_checkpoint_bit_identical(tmp_path):
    params = ContactParams(mu=0.3)
    a = Engine3D(gas_3d(seed=5), params)
    a.run(1500)
    a.save(tmp_path / "c.npz")
    a.run(1500)
    b = Engine3D.load(tmp_path / "c.npz")
    assert b.rebuilds == 0  # the saved list, not a new one
    b.run(1500)
    for k in ("pos", "vel", "omega", "force", "torque", "pid"):
        assert np.array_equal(getattr(a.state, k), getattr(b.state, k)), k
    assert np.array_equal(a.contacts.shear, b.contacts.shear)
    assert a.state.step == b.state.step == 3000


def test_frozen_spheres_stay_put_and_carry_a_grain():
    st = State3D.from_arrays([[0, 0, 0], [0, 0, 1 - 1e-6]], [1.0, 1.0], [WALL, GRAIN],
                             box=(-5, 5, -5, 5, -5, 5))
    eng = Engine3D(st, ContactParams())
    eng.run(40000)
    s = eng.state
    w = s.kind == WALL
    assert np.array_equal(s.pos[:, w].ravel(), [0.0, 0.0, 0.0])
    g = ~w
    assert s.force[2, w][0] == pytest.approx(-s.mass[g][0], rel=1e-6)  # the grain's weight
    assert abs(s.vel[2, g][0]) < 1e-6


# ------------------------------------------------------------------- LAMMPS
needs_lammps = pytest.mark.skipif(not L.lammps_available(),
                                  reason=f"LAMMPS Python module not importable; install it "
                                         f"with: {L.INSTALL_HINT}")


@pytest.mark.lammps
@needs_lammps
@pytest.mark.parametrize("nsteps", [0, 300])
def test_packing_forces_equal_lammps_3d(nsteps):
    """~100 grains on frozen spheres, many contacts, random velocities and spins:
    per-grain forces and torques equal LAMMPS' (3D, same parameters) to round-off,
    at setup and after 300 steps."""
    from hopperjam.validate3d import packing_vs_lammps

    r = packing_vs_lammps(nsteps)
    assert r["n_grains"] == 100 and r["n_contacts"] > 100
    assert r["force_err"] < 1e-10, r
    assert r["torque_err"] < 1e-10, r
    assert r["pos_err"] < 1e-12


@pytest.mark.lammps
@needs_lammps
@pytest.mark.parametrize("v_t", [0.0, 0.3, 1.5])
def test_two_sphere_trajectory_equals_lammps_3d(v_t):
    from hopperjam.validate3d import two_sphere_trajectory_error

    assert two_sphere_trajectory_error(v_t) < 1e-10


def test_planar_run_equals_the_2d_engine():
    """The 2D engine (LAMMPS-sphere inertia) and the 3D engine on the same grains in the
    plane y = 0 follow the same trajectories (2D (x, z) -> 3D (x, 0, z), omega ->
    (0, -omega, 0): the 2D out-of-plane axis is x cross z = -y), to round-off. (Measured:
    bit for bit in this dilute gas -- the same pair order, and the law's 3D operations
    on a plane are the 2D ones; a grain with several contacts may differ by round-off,
    the engines add gravity in another order.)"""
    from hopperjam.engines.cpu import Engine
    from hopperjam.state import State
    from hopperjam.validate import gas

    g2 = gas(n=30, seed=3)
    st2 = State.from_arrays(g2.x, g2.z, g2.diameter, g2.kind, density=6 / np.pi,
                            convention="lammps-sphere", vx=g2.vx, vz=g2.vz,
                            omega=np.where(g2.kind == GRAIN, 3.0 * np.sin(np.arange(g2.n)), 0.0),
                            box=g2.box)
    zeros = np.zeros(st2.n)
    st3 = State3D.from_arrays(np.c_[st2.x, zeros, st2.z], st2.diameter, st2.kind,
                              mass=st2.mass, vel=np.c_[st2.vx, zeros, st2.vz],
                              omega=np.c_[zeros, -st2.omega, zeros],
                              box=(g2.box[0], g2.box[1], -1.0, 1.0, g2.box[2], g2.box[3]))
    params = ContactParams(mu=0.3)
    e2 = Engine(st2, params, threads=1)
    e3 = Engine3D(st3, params)
    for _ in range(4):
        e2.run(1000)
        e3.run(1000)
        a, b = e2.state, e3.state
        i2, i3 = np.argsort(a.pid), np.argsort(b.pid)
        assert np.abs(b.pos[1]).max() == 0.0 and np.abs(b.omega[[0, 2]]).max() == 0.0
        assert np.abs(a.x[i2] - b.x[i3]).max() < 1e-10
        assert np.abs(a.z[i2] - b.z[i3]).max() < 1e-10
        assert np.abs(a.omega[i2] + b.omega[1, i3]).max() < 1e-7
    assert e2.rebuilds > 1 and e3.rebuilds > 1


def test_validate_3d_rows_pass():
    """The rows ``hopperjam validate --3d`` prints (the analytic ones) all pass."""
    from hopperjam.validate3d import run_validation_3d

    rows = run_validation_3d(progress=None)
    assert len(rows) == 13 and all(r["ok"] for r in rows), [r for r in rows if not r["ok"]]


def test_validate_3d_flag_only_with_the_checks(capsys):
    """--3d belongs to the checks: with another mode it is refused in one line."""
    from hopperjam.cli import main

    assert main(["validate", "--3d", "--beverloo"]) == 2
    assert "validate --3d: only with the checks" in capsys.readouterr().err


def test_errors_name_the_grain_and_the_pair():
    from hopperjam.errors import SimulationError

    st = State3D.from_arrays([[0, 0, 0]], [1.0], [GRAIN], vel=[[50.0, 0, 0]],
                             box=(-1, 1, -1, 1, -1, 1))
    with pytest.raises(SimulationError, match="grain 0 is outside the box"):
        Engine3D(st, ContactParams(g=0.0)).run(2000)
    st = State3D.from_arrays([[0, 0, 0], [0, 0, 0.9]], [1.0, 1.0], [WALL, GRAIN],
                             box=(-5, 5, -5, 5, -5, 5))
    with pytest.raises(SimulationError, match=r"overlap 0\.09\d* d between 0 and 1 exceeds"):
        Engine3D(st, ContactParams()).run(1)
    with pytest.raises(ValueError, match="stability bound"):
        Engine3D(st, ContactParams(dt=1e-2))


def _law_2d_outputs():
    """The 2D pair law (kernels.step.pair_law) on 20000 fixed random pairs, update 0 and 1,
    histories 0, 1e-4 and 1e-2 d (sticking and sliding contacts): every output's bytes."""
    from hopperjam.kernels.step import pair_law

    rng = np.random.default_rng(7)
    P = 20000
    gdx, gdz = rng.normal(size=P), rng.normal(size=P)
    nrm = np.hypot(gdx, gdz)
    rs = rng.uniform(0.9, 1.1, P)
    r = rs * rng.uniform(0.97, 1.02, P)
    gdx *= r / nrm
    gdz *= r / nrm
    gvx, gvz, gws = rng.normal(size=P), rng.normal(size=P), rng.normal(size=P)
    pme = rng.uniform(0.3, 1, P)
    out = []
    for update in (0.0, 1.0):
        for scale in (0.0, 1e-4, 1e-2):
            sx, sz = scale * rng.normal(size=P), scale * rng.normal(size=P)
            pfx, pfz, ptq, pov = (np.zeros(P) for _ in range(4))
            pair_law(gdx, gdz, gvx, gvz, gws, rs, pme, sx, sz, pfx, pfz, ptq, pov,
                     2e6, 2e6 * 2 / 7, 1 / (2e6 * 2 / 7), 50.0, 25.0, 0.5, 2.5e-5, update)
            out += [pfx, pfz, ptq, pov, sx, sz]
    return b"".join(a.tobytes() for a in out)


def test_2d_law_unchanged_bit_for_bit():
    """The 2D law's outputs are those of the code before 2D and 3D shared their formulas
    (sha256 taken then, docs/notes/2026-12-24-3d-engine.md): a change of the shared
    helpers that changes one bit of the 2D law fails here. (A build that rounds
    otherwise -- FMA contraction, fast-math -- fails too, as the LAMMPS checks do.)"""
    import hashlib

    assert hashlib.sha256(_law_2d_outputs()).hexdigest() == LAW_2D_SHA256
