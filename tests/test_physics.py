"""Physics of the engine against analytic results (tiny fixtures).

Units: d, m, tau = sqrt(d/g).
"""
import math

import numpy as np
import pytest

from hopperjam.engines.cpu import ContactParams, Engine, SimulationError
from hopperjam.kernels.neighbors import brute_force_pairs
from hopperjam.kernels.reference import forces_all_pairs
from hopperjam.state import GRAIN, WALL, State
from hopperjam.validate import TOL, collide, energy_drift, gas, head_on, incline, two_discs


@pytest.mark.parametrize("frozen_partner", [False, True])
def test_head_on_restitution_and_duration(frozen_partner):
    e_num, duration, e_exp, tc, eng = head_on(frozen_partner, dt=1e-6)
    assert duration == pytest.approx(tc, rel=TOL["head_on"])  # (measured 1.3e-5)
    assert e_num == pytest.approx(e_exp, rel=TOL["head_on"])  # (4.5e-5, 3.8e-5)
    if not frozen_partner:  # momentum is conserved between two grains
        s = eng.state
        assert (s.mass * s.vx).sum() == pytest.approx(s.mass[0] * 1.0, rel=1e-12)


def test_restitution_at_paper_dt():
    """At the paper's dt = 2.5e-5 tau (t_c / 63) the restitution is within 0.3 % (1.2e-3
    measured), and the error is that of the time step: about 25 times the one at 1e-6."""
    e_num, _, e_exp, _, _ = head_on(False, dt=2.5e-5, v=0.5)
    assert e_num == pytest.approx(e_exp, rel=TOL["paper_dt"])
    fine, _, _, _, _ = head_on(False, dt=1e-6, v=0.5)
    assert 10 < abs(e_num / e_exp - 1) / abs(fine / e_exp - 1) < 60


def test_oblique_collision_conserves_angular_momentum_and_spins_up():
    params = ContactParams(g=0.0, dt=2e-6)
    st = two_discs(v=1.0, gap=1e-4, b=0.5)
    st.vz[0] = 0.0
    eng, _ = collide(st, params, 3000)
    s = eng.state
    # linear momentum is conserved exactly; angular momentum about the origin,
    # sum m (x vz - z vx) + I omega, only up to overlap / d (the tangential force
    # acts at lever arms r_i + r_j > |x_i - x_j|, as in LAMMPS)
    assert np.sum(s.mass * s.vx) == pytest.approx(s.mass[0] * 1.0, rel=1e-12)
    assert abs(np.sum(s.mass * s.vz)) < 1e-12
    L = np.sum(s.mass * (s.x * s.vz - s.z * s.vx) + s.inertia * s.omega)
    assert abs(L) < 1e-3 * s.mass[0] * 1.0 * 0.5
    assert np.all(np.abs(s.omega) > 1e-3)  # friction made them spin
    assert s.omega[0] == pytest.approx(s.omega[1], rel=1e-12)  # equal discs, equal spin


@pytest.mark.parametrize("convention,k", [("disc", 0.5), ("lammps-sphere", 0.4)])
def test_rolls_without_slipping_below_threshold(convention, k):
    """Below tan(theta) = mu (1 + 1/k) (k = I / m r^2) the disc rolls: a = g sin / (1 + k)."""
    mu = 0.5
    theta = math.atan(0.5 * mu * (1 + 1 / k))
    a, alpha, m, inertia = incline(theta, mu, convention)
    assert a == pytest.approx(math.sin(theta) / (1 + k), rel=TOL["rolling"])  # (9e-6, 4e-6)
    assert alpha * 0.5 == pytest.approx(a, rel=TOL["rolling"])  # rolling: alpha r = a


def test_slides_above_threshold():
    """Above the threshold it slides: a = g (sin - mu cos), spin-up by the Coulomb force."""
    mu = 0.3
    theta = math.atan(2.0 * mu * 3.0)  # disc: threshold tan = 3 mu
    a, alpha, m, inertia = incline(theta, mu, "disc")
    assert a == pytest.approx(math.sin(theta) - mu * math.cos(theta), rel=TOL["sliding"])
    assert alpha == pytest.approx(mu * m * math.cos(theta) * 0.5 / inertia, rel=TOL["sliding"])


def test_energy_conserved_without_dissipation():
    drift, eng = energy_drift(steps=40000)
    assert eng.rebuilds > 3  # grains moved and the list was rebuilt
    assert drift < TOL["drift"]  # (measured 3.6e-6)


def dense_random(n=400, seed=3):
    """A random dense packing (overlaps up to a few % of d) with random velocities and spins."""
    rng = np.random.default_rng(seed)
    L = math.sqrt(n * 0.9)
    x = rng.uniform(0, L, n)
    z = rng.uniform(0, L, n)
    d = rng.uniform(0.85, 1.15, n)
    kind = np.where(rng.uniform(size=n) < 0.1, WALL, GRAIN).astype(np.int8)
    st = State.from_arrays(x, z, d, kind, density=4 / math.pi, vx=rng.normal(size=n),
                           vz=rng.normal(size=n), omega=rng.normal(size=n) * 3,
                           box=(-1.0, L + 1.0, -1.0, L + 1.0))
    return st


@pytest.mark.parametrize("threads", [1, 2])
def test_cell_list_equals_brute_force(threads):
    st = dense_random()
    params = ContactParams(overlap_max=1.0)
    eng = Engine(st, params, threads=threads)
    s = eng.state
    c = eng.contacts
    listed = {tuple(sorted((int(s.pid[i]), int(s.pid[j])))) for i, j in zip(c.pi[:c.npairs], c.pj[:c.npairs])}
    bf = brute_force_pairs(s.x, s.z, s.radius, ~s.mobile, params.skin)
    expected = {tuple(sorted((int(s.pid[i]), int(s.pid[j])))) for i, j in bf}
    assert listed == expected
    assert len(listed) == c.npairs  # no pair twice
    # forces through the lists equal the all-pairs forces, with fresh and with advanced history
    n = s.n
    shx, shz = np.zeros((n, n)), np.zeros((n, n))
    for update in (0.0, 1.0):
        eng.compute_forces(update=bool(update))
        fx, fz, tq = forces_all_pairs(s.x, s.z, s.vx, s.vz, s.omega, s.radius, s.inv_mass,
                                      ~s.mobile, eng.gforce, params.kn, params.kt_, params.gamma_n,
                                      params.gamma_t_, params.mu, params.dt, update, shx, shz)
        scale = np.abs(fx).max()
        np.testing.assert_allclose(s.fx, fx, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(s.fz, fz, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(s.torque, tq, rtol=0, atol=1e-12 * scale)


def test_history_survives_rebuilds_and_is_dropped_on_opening():
    """Through many list rebuilds (and re-sorts), every touching pair keeps a shear
    history and every open pair has none."""
    st = gas(n=40, seed=4)
    params = ContactParams(skin=0.01)
    eng = Engine(st, params, threads=1)
    s = eng.state
    pid_order = np.sort(s.pid)
    rebuilds0 = eng.rebuilds
    n_touch = 0
    for _ in range(100):
        eng.run(20)
        c = eng.contacts
        m = c.npairs
        hist = np.hypot(c.sx[:m], c.sz[:m])
        dx = s.x[c.pi[:m]] - s.x[c.pj[:m]]
        dz = s.z[c.pi[:m]] - s.z[c.pj[:m]]
        touching = np.hypot(dx, dz) < s.radius[c.pi[:m]] + s.radius[c.pj[:m]]
        assert np.all(hist[~touching] == 0.0)
        assert np.all(hist[touching] > 0.0)
        n_touch += np.count_nonzero(touching)
    assert eng.rebuilds > rebuilds0 + 5
    assert n_touch > 20
    assert np.array_equal(np.sort(s.pid), pid_order)


def test_disc_resting_on_wall_carries_its_weight():
    st = State.from_arrays(np.array([0.0, 0.0]), np.array([0.0, 1.0 - 1e-6]), np.array([1.0, 1.0]),
                           np.array([WALL, GRAIN], np.int8), density=4 / math.pi,
                           box=(-5.0, 5.0, -5.0, 5.0))
    params = ContactParams()
    eng = Engine(st, params, threads=1)
    eng.run(40000)  # 1 tau: the bounce is damped
    s = eng.state
    w = s.kind == WALL
    m = s.mass[~w][0]
    assert -s.fz[w][0] == pytest.approx(m, rel=1e-6)
    assert abs(s.vz[~w][0]) < 1e-6
    # equilibrium overlap m g / kn
    gap = abs(s.z[~w][0] - s.z[w][0])
    assert 1.0 - gap == pytest.approx(m / params.kn, rel=1e-4)


def test_settled_pile_carries_its_weight():
    """A hopper filled by sedimentation (plug closed): once at rest, the contact
    forces on the frozen wall, bottom and plug particles add up to the grains'
    total weight."""
    from hopperjam.fill import fill
    from hopperjam.geometry import Hopper

    h = Hopper(width=12, wall_height=14, D=3)
    r = fill(h, 8, params=ContactParams(kn=1e5, dt=2.5e-4), seed=2, ke_threshold=1e-8,
             t_max=60, check_every=1000, threads=1, hold=3)
    s = r.state
    assert r.settled
    g = s.mobile
    W = s.mass[g].sum()
    # the settled pile still rings elastically (KE < 1e-8 m g d per grain), so the
    # load on the walls fluctuates by ~0.3 %; its time average is the weight
    eng = r.engine
    fz, fx = [], []
    for _ in range(200):
        eng.run(20)
        fz.append(-s.fz[~s.mobile].sum())
        fx.append(s.fx[~s.mobile].sum())
    assert np.mean(fz) == pytest.approx(W, rel=1e-3)
    assert abs(np.mean(fx)) < 1e-3 * W
    # action = reaction: contact forces sum to zero, leaving gravity
    assert abs(s.fz.sum() + W) < 1e-9 * W and abs(s.fx.sum()) < 1e-9 * W


def test_nan_and_escape_stop_the_run_naming_step_and_grain():
    st = two_discs(v=1.0)
    st.vx[0] = 1e6  # leaves the box in one step
    eng = Engine(st, ContactParams(g=0.0), threads=1)
    with pytest.raises(SimulationError, match=r"step \d+: grain 0 is outside the box"):
        eng.run(100)
    st = two_discs(v=1.0)
    st.vx[0] = float("nan")
    eng = Engine(st, ContactParams(g=0.0), threads=1)
    with pytest.raises(SimulationError, match="grain 0 is not finite"):
        eng.run(10)


def test_large_overlap_stops_the_run():
    st = two_discs(v=0.0, gap=-0.2)
    eng = Engine(st, ContactParams(g=0.0), threads=1)
    with pytest.raises(SimulationError, match=r"overlap 0\.\d+ d between particles 0 and 1 exceeds overlap_max"):
        eng.run(5)


def test_dt_above_bound_refused():
    st = two_discs(v=1.0)
    with pytest.raises(ValueError, match="dt = 0.001 tau is above the stability bound"):
        Engine(st, ContactParams(dt=1e-3))


def test_kernels_run_with_the_engines_thread_count(monkeypatch):
    """``Engine(threads=1)`` runs its parallel kernels on a numba pool of one thread
    (a larger pool only waits at the barriers: 5 s against up to 580 s for a fill on a
    busy machine), and the caller's numba setting is restored afterwards, also when the
    run fails."""
    import numba

    import hopperjam.engines.cpu as E

    seen = []
    real_advance = E.ks.advance

    def spy(*a):
        seen.append(numba.get_num_threads())
        return real_advance(*a)

    monkeypatch.setattr(E.ks, "advance", spy)
    caller = numba.config.NUMBA_NUM_THREADS
    numba.set_num_threads(caller)
    eng = Engine(two_discs(v=1.0), ContactParams(g=0.0), threads=1)
    eng.run(50)
    assert seen and set(seen) == {1}
    assert numba.get_num_threads() == caller
    eng.state.vx[0] = 1e6  # a failing run (the grain leaves the box) restores it as well
    with pytest.raises(SimulationError):
        eng.run(10)
    assert numba.get_num_threads() == caller
