"""Validation of the engine against analytic results and against LAMMPS.

``hopperjam validate [--against lammps]`` prints the table made by
:func:`run_validation`; the fast test suite (tests/test_physics.py) asserts on
the same scenarios, which live here so that tests and command share them.

Units: d, m, tau = sqrt(d/g).
"""
from __future__ import annotations

import math
import time

import numpy as np

from .engine import ContactParams, Engine
from .kernels.contact import contact_time, restitution
from .kernels.neighbors import brute_force_pairs
from .state import GRAIN, WALL, State


# ------------------------------------------------------------------ scenarios
def two_discs(v, gap=1e-3, d=(1.0, 1.0), kinds=(GRAIN, GRAIN), convention="disc", b=0.0):
    """Two discs, the left one moving along +x at v [d/tau], the right one offset by
    an impact parameter b [d] in z, surfaces ``gap`` [d] apart along the line of centres."""
    x = np.array([0.0, math.sqrt((0.5 * (d[0] + d[1]) + gap) ** 2 - b * b)])
    z = np.array([0.0, b])
    return State.from_arrays(x, z, np.array(d), np.array(kinds, np.int8), density=4 / math.pi,
                             convention=convention, vx=np.array([v, 0.0]),
                             box=(-50.0, 50.0, -50.0, 50.0))


def collide(st, params, nsteps):
    """Step two discs one step at a time; returns (engine, overlap per step [d])."""
    e = Engine(st, params, threads=1)
    ov = []
    for _ in range(nsteps):
        e.run(1)
        s = e.state
        o = np.argsort(s.pid)
        x, z, r = s.x[o], s.z[o], s.radius[o]
        ov.append(r[0] + r[1] - math.hypot(x[1] - x[0], z[1] - z[0]))
    return e, np.array(ov)


def crossing_times(ov, dt):
    """Times [tau] where the overlap series crosses zero (linear interpolation)."""
    t = []
    for k in range(1, len(ov)):
        if (ov[k - 1] <= 0) != (ov[k] <= 0):
            t.append(dt * (k - 1 + ov[k - 1] / (ov[k - 1] - ov[k])))
    return t


def head_on(frozen_partner=False, dt=1e-6, v=1.0):
    """Head-on collision: returns (restitution, contact time, their analytic values)."""
    params = ContactParams(g=0.0, dt=dt)
    kinds = (GRAIN, WALL) if frozen_partner else (GRAIN, GRAIN)
    st = two_discs(v=v, gap=1e-4, kinds=kinds)
    m0 = st.mass[0]
    meff = m0 if frozen_partner else 0.5 * m0
    tc = contact_time(params.kn, params.gamma_n, meff)
    e_exp = restitution(params.kn, params.gamma_n, meff)
    eng, ov = collide(st, params, int((1e-4 / v + 1.3 * tc) / dt))
    t = crossing_times(ov, dt)
    s = eng.state
    o = np.argsort(s.pid)
    e_num = (s.vx[o][1] - s.vx[o][0]) / v
    duration = t[1] - t[0] if len(t) == 2 else float("nan")
    return e_num, duration, e_exp, tc, eng


def incline(theta, mu, convention="disc", t_end=0.25):
    """A disc on a locally flat frozen surface (a frozen disc of radius 1e5 d)
    inclined by theta, under gravity. Returns (acceleration along the slope [g],
    spin-up rate [1/tau^2], mass, moment of inertia)."""
    R = 1e5
    r = 0.5
    params = ContactParams(mu=mu)
    m = State.from_arrays(np.zeros(1), np.zeros(1), np.array([1.0]), np.array([GRAIN], np.int8),
                          density=4 / math.pi, convention=convention).mass[0]
    delta = m * math.cos(theta) / params.kn  # equilibrium overlap
    c = R + r - delta
    st = State.from_arrays(np.array([0.0, c * math.sin(theta)]), np.array([0.0, -c * math.cos(theta)]),
                           np.array([1.0, 2 * R]), np.array([GRAIN, WALL], np.int8),
                           density=4 / math.pi, convention=convention,
                           box=(-20.0, 20.0, -20.0, 20.0))
    eng = Engine(st, params, threads=1)
    eng.run(int(t_end / params.dt))
    s = eng.state
    g = s.kind == GRAIN
    along = -(s.x[g][0] * math.cos(theta) + s.z[g][0] * math.sin(theta))
    return 2 * along / t_end ** 2, s.omega[g][0] / t_end, m, s.inertia[g][0]


def gas(n=40, seed=1, box=8.0):
    """Grains with random velocities in a square box of frozen discs."""
    rng = np.random.default_rng(seed)
    xs, zs, ds, ks = [], [], [], []
    for t in np.arange(-0.5, box + 0.51, 0.9):
        for (a, b) in ((t, -0.5), (t, box + 0.5), (-0.5, t), (box + 0.5, t)):
            xs.append(a)
            zs.append(b)
            ds.append(1.0)
            ks.append(WALL)
    side = int(math.ceil(math.sqrt(n)))
    sp = box / side
    for k in range(n):
        xs.append((k // side + 0.5) * sp)
        zs.append((k % side + 0.5) * sp)
        ds.append(rng.uniform(0.85, 1.15))
        ks.append(GRAIN)
    ks = np.array(ks, np.int8)
    v = np.where(ks == GRAIN, 1.0, 0.0)
    return State.from_arrays(np.array(xs), np.array(zs), np.array(ds), ks, density=4 / math.pi,
                             vx=v * rng.normal(size=len(ks)), vz=v * rng.normal(size=len(ks)),
                             box=(-3.0, box + 3.0, -3.0, box + 3.0))


def total_energy(eng):
    """Kinetic + gravitational + elastic (1/2 kn delta^2 per contact) energy [m g d]."""
    s = eng.state
    g = s.mobile
    e = s.kinetic_energy() + eng.params.g * np.sum(s.mass[g] * s.z[g])
    for i, j in brute_force_pairs(s.x, s.z, s.radius, ~g, 0.0):
        dlt = s.radius[i] + s.radius[j] - math.hypot(s.x[i] - s.x[j], s.z[i] - s.z[j])
        if dlt > 0:
            e += 0.5 * eng.params.kn * dlt * dlt
    return e


def energy_drift(steps=40000):
    """Relative total-energy change of a dissipation-free (gamma = mu = 0) gas."""
    eng = Engine(gas(), ContactParams(gamma_n=0.0, mu=0.0, g=1.0), threads=1)
    e0 = total_energy(eng)
    eng.run(steps)
    return abs(total_energy(eng) - e0) / abs(e0), eng


# ----------------------------------------------------------------- the table
def _row(name, measured, reference, tol, unit=""):
    rel = abs(measured - reference) / abs(reference) if reference else abs(measured)
    return dict(check=name, measured=measured, reference=reference, rel_error=rel, tol=tol,
                ok=bool(rel <= tol), unit=unit)


def run_validation(against_lammps=False, progress=print):
    """Run the analytic checks (and the LAMMPS ones) and return the table rows."""
    rows = []
    t0 = time.time()
    for frozen in (False, True):
        who = "grain-wall" if frozen else "grain-grain"
        e, tc, e_exp, tc_exp, _ = head_on(frozen, dt=1e-6)
        rows.append(_row(f"restitution e, head-on {who}, dt=1e-6", e, e_exp, 5e-3))
        rows.append(_row(f"contact time, head-on {who}, dt=1e-6", tc, tc_exp, 5e-3, "tau"))
    e, _, e_exp, _, _ = head_on(False, dt=2.5e-5, v=0.5)
    rows.append(_row("restitution e, grain-grain, paper dt 2.5e-5", e, e_exp, 5e-3))
    mu = 0.5
    for conv, k in (("disc", 0.5), ("lammps-sphere", 0.4)):
        th = math.atan(0.5 * mu * (1 + 1 / k))
        a, *_ = incline(th, mu, conv)
        rows.append(_row(f"rolling on incline below threshold ({conv}): a", a,
                         math.sin(th) / (1 + k), 2e-2, "g"))
    mu = 0.3
    th = math.atan(2.0 * mu * 3.0)
    a, alpha, m, inertia = incline(th, mu, "disc")
    rows.append(_row("sliding above threshold: a = g(sin - mu cos)", a,
                     math.sin(th) - mu * math.cos(th), 2e-2, "g"))
    rows.append(_row("sliding above threshold: spin-up mu m g cos r / I", alpha,
                     mu * m * math.cos(th) * 0.5 / inertia, 2e-2, "1/tau^2"))
    drift, _ = energy_drift()
    rows.append(dict(check="energy drift, gamma = mu = 0, 40000 steps", measured=drift,
                     reference=0.0, rel_error=drift, tol=1e-4, ok=bool(drift < 1e-4), unit=""))
    if progress:
        progress(f"analytic checks done in {time.time() - t0:.1f} s")
    if against_lammps:
        rows += lammps_rows()
    return rows


def lammps_rows():
    """Forces on the shared settled packing and a two-grain collision, against LAMMPS."""
    from . import lammps_ref as L
    from .io.lammps_data import read_data

    rows = []
    st = read_data(L.default_bench_data())
    ref = L.lammps_forces(st)
    eng = Engine(st, threads=1)
    eng.compute_forces(update=False)
    idx = st.index_of(ref["pid"])
    scale = np.abs(np.r_[ref["fx"], ref["fz"]]).max()
    err = max(np.abs(st.fx[idx] - ref["fx"]).max(), np.abs(st.fz[idx] - ref["fz"]).max()) / scale
    rows.append(dict(check="settled packing: per-particle forces vs LAMMPS (max / max|F|)",
                     measured=err, reference=0.0, rel_error=err, tol=1e-12, ok=bool(err < 1e-12),
                     unit=""))
    st2 = two_discs(v=1.0, gap=1e-4, b=0.4)
    params = ContactParams(g=0.0)
    lref = L.lammps_run(st2.copy(), params, nsteps=200)
    e2 = Engine(st2, params, threads=1)
    e2.run(200)
    i2 = e2.state.index_of(lref["pid"]) if "pid" in lref else np.argsort(e2.state.pid)
    dx = max(np.abs(e2.state.x[i2] - lref["x"]).max(), np.abs(e2.state.z[i2] - lref["z"]).max())
    rows.append(dict(check="oblique two-grain collision: positions vs LAMMPS after 200 steps [d]",
                     measured=dx, reference=0.0, rel_error=dx, tol=1e-12, ok=bool(dx < 1e-12),
                     unit="d"))
    return rows


def format_table(rows):
    lines = [f"{'check':<68} {'measured':>12} {'reference':>12} {'rel.err':>9} {'tol':>7}  ok"]
    for r in rows:
        lines.append(f"{r['check']:<68} {r['measured']:>12.6g} {r['reference']:>12.6g} "
                     f"{r['rel_error']:>9.2e} {r['tol']:>7.0e}  {'yes' if r['ok'] else 'NO'}")
    return "\n".join(lines)


# ------------------------------------------------- discharge rate (Beverloo)
def discharge_rate(D, width=40.0, height=30.0, t_flow=20.0, t_skip=3.0, seed=0, threads=None,
                   params=ContactParams(), ke_fill=1e-4, blocks=4):
    """Steady exit rate W [grains/tau] through one orifice of width D [d].

    A hopper ``width`` wide is filled to ``height`` (settled to ``ke_fill`` mgd per
    grain: the flow erases what is left), opened, and run with the discharge
    protocol (constant fill height) for ``t_flow`` tau. W is the number of exits
    after the first ``t_skip`` tau divided by the time; its error is the standard
    error over ``blocks`` equal time blocks. Returns (W, error, n_exits).
    """
    import tempfile

    from .fill import fill
    from .geometry import Hopper
    from .protocol.discharge import DischargeSettings
    from .protocol.run import DischargeRun
    from .store import Store

    h = Hopper(width=width, wall_height=1.2 * width, D=D)
    r = fill(h, height, params=params, seed=seed, ke_threshold=ke_fill, t_max=60.0,
             threads=threads)
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(f"{tmp}/r.sqlite")
        rid = store.new_run("beverloo", "", seed, "validate")
        t0 = r.engine.state.time
        run = DischargeRun(r.engine, h.orifice_edges(), h.width, DischargeSettings(), store, rid,
                           np.random.default_rng(seed), n_avalanches=10 ** 9,
                           max_time=t0 + t_flow, checkpoint_every_s=1e9)
        run.run()
        run.commit()
        times = np.array([e[2] for e in store.exits(rid)]) - t0
        store.close()
    edges = np.linspace(t_skip, t_flow, blocks + 1)
    counts = np.histogram(times, bins=edges)[0]
    rates = counts / np.diff(edges)
    return float(rates.mean()), float(rates.std(ddof=1) / math.sqrt(blocks)), int(counts.sum())


def beverloo_fit(D, W, dW):
    """Fit W = C (D - k)^(3/2) and, with the exponent b free, W = C (D - k)^b.
    Returns dict(C, dC, k, dk, b, db, C_free, k_free)."""
    from scipy.optimize import curve_fit

    D, W, dW = map(np.asarray, (D, W, dW))
    f32 = lambda d, c, k: c * np.clip(d - k, 1e-9, None) ** 1.5  # noqa: E731
    p, cov = curve_fit(f32, D, W, p0=(1.0, 1.0), sigma=dW, absolute_sigma=True)
    fb = lambda d, c, k, b: c * np.clip(d - k, 1e-9, None) ** b  # noqa: E731
    q, covq = curve_fit(fb, D, W, p0=(p[0], p[1], 1.5), sigma=dW, absolute_sigma=True,
                        maxfev=20000)
    e, eq = np.sqrt(np.diag(cov)), np.sqrt(np.diag(covq))
    return dict(C=p[0], dC=e[0], k=p[1], dk=e[1], C_free=q[0], k_free=q[1], b=q[2], db=eq[2])


# ------------------------------------------- avalanche statistics (clogging)
def avalanche_sizes_for(D, n_orifices=1, w=0.0, width=24.0, height=20.0, n_avalanches=50,
                        wall_budget=600.0, seed=0, threads=None, params=ContactParams(),
                        ke_fill=1e-4, progress=None):
    """Run the discharge protocol on a small hopper and return its avalanches.

    A hopper ``width`` [d] wide with ``n_orifices`` orifices of width ``D`` [d] at
    edge-to-edge gap ``w`` [d] is filled to ``height`` [d] (settled to ``ke_fill``
    mgd per grain), opened, and run until ``n_avalanches`` avalanches are recorded
    or ``wall_budget`` seconds have passed. ``progress(row)`` is called after each
    avalanche. Returns dict(sizes (n,), per_orifice (n, n_orifices), unjams (n,
    n_orifices), durations (n,) [tau], events (list of (avalanche, orifice, kind,
    time)), t_discharge [tau], wall [s], n_grains).
    """
    import tempfile

    from .fill import fill
    from .geometry import Hopper
    from .protocol.discharge import DischargeSettings
    from .protocol.run import DischargeRun
    from .store import Store

    h = Hopper(width=width, wall_height=1.2 * width + 6.0, D=D, n_orifices=n_orifices, w=w)
    r = fill(h, height, params=params, seed=seed, ke_threshold=ke_fill, t_max=80.0,
             threads=threads)
    wall0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(f"{tmp}/r.sqlite")
        rid = store.new_run("avalanches", "", seed, "validate")
        t0 = r.engine.state.time
        run = DischargeRun(r.engine, h.orifice_edges(), h.width, DischargeSettings(), store, rid,
                           np.random.default_rng(seed), n_avalanches=n_avalanches,
                           wall_budget=wall_budget, checkpoint_every_s=1e9,
                           on_avalanche=progress)
        run.run()
        run.commit()
        av = store.avalanches(rid)
        events = store.events(rid)
        t_end = run.engine.state.time
        store.close()
    n_grains = int(np.sum(r.engine.state.kind == GRAIN))
    return dict(sizes=np.array([a["size"] for a in av], np.int64),
                per_orifice=np.array([a["size_per_orifice"] for a in av], np.int64).reshape(-1, n_orifices),
                unjams=np.array([a["unjams_per_orifice"] for a in av], np.int64).reshape(-1, n_orifices),
                durations=np.array([a["duration"] for a in av], float),
                events=events, t_discharge=t_end - t0, wall=time.perf_counter() - wall0,
                n_grains=n_grains)


def avalanche_sizes_batch(points, width=24.0, height=20.0, n_avalanches=50, wall_budget=600.0,
                          seed=0, threads=None, params=ContactParams(), ke_fill=1e-4,
                          progress=None, max_steps=None):
    """:func:`avalanche_sizes_for` for several study points at once on the GPU engine.

    ``points``: list of dicts with ``D`` [d] and optionally ``n_orifices``, ``w`` [d],
    ``width`` [d] (default ``width``). Each point's hopper is filled on the CPU as in
    :func:`avalanche_sizes_for` (same seed), then all points become replicas of one
    :class:`~hopperjam.cuda_engine.ReplicaEngine` and their discharge runs advance
    together (:func:`hopperjam.protocol.replicas.run_replicas`); a point that has its
    ``n_avalanches`` (or has used ``wall_budget`` seconds) stops costing work.
    ``progress(k, row)`` is called after each avalanche of point k; ``max_steps``
    caps the steps (tests). Returns one result dict per point, in
    :func:`avalanche_sizes_for`'s format (``wall`` is the shared wall time).
    """
    import tempfile

    from .cuda_engine import ReplicaEngine
    from .fill import fill
    from .geometry import Hopper
    from .protocol.discharge import DischargeSettings
    from .protocol.replicas import run_replicas
    from .protocol.run import DischargeRun
    from .store import Store

    settings = DischargeSettings()
    hoppers, fills = [], []
    for pt in points:
        wd = float(pt.get("width", width))
        h = Hopper(width=wd, wall_height=1.2 * wd + 6.0, D=float(pt["D"]),
                   n_orifices=int(pt.get("n_orifices", 1)), w=float(pt.get("w", 0.0)))
        r = fill(h, height, params=params, seed=seed, ke_threshold=ke_fill, t_max=80.0,
                 threads=threads)
        hoppers.append(h)
        fills.append(r.engine)
    eng = ReplicaEngine([e.state for e in fills], params, contacts=[e.contacts for e in fills],
                        zexit=settings.exit_below)
    t0 = [e.state.time for e in fills]
    wall0 = time.perf_counter()
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        runs = []
        for k, h in enumerate(hoppers):
            store = Store(f"{tmp}/r{k}.sqlite")
            rid = store.new_run("avalanches", "", seed, "validate")
            cb = None if progress is None else (lambda row, k=k: progress(k, row))
            runs.append(DischargeRun(eng.view(k), h.orifice_edges(), h.width, settings, store,
                                     rid, np.random.default_rng(seed), n_avalanches=n_avalanches,
                                     wall_budget=wall_budget, checkpoint_every_s=1e9,
                                     on_avalanche=cb))
        run_replicas(eng, runs, max_steps=max_steps)
        wall = time.perf_counter() - wall0
        for k, run in enumerate(runs):
            run.commit()
            av = run.store.avalanches(run.run_id)
            n_or = hoppers[k].n_orifices
            st = run.engine.state
            out.append(dict(
                sizes=np.array([a["size"] for a in av], np.int64),
                per_orifice=np.array([a["size_per_orifice"] for a in av], np.int64).reshape(-1, n_or),
                unjams=np.array([a["unjams_per_orifice"] for a in av], np.int64).reshape(-1, n_or),
                durations=np.array([a["duration"] for a in av], float),
                events=run.store.events(run.run_id), t_discharge=st.time - t0[k], wall=wall,
                n_grains=int(np.sum(st.kind == GRAIN))))
            run.store.close()
    return out


def mean_with_error(s):
    """Mean of the sizes ``s`` and its standard error (sample std / sqrt(n))."""
    s = np.asarray(s, float)
    if s.size < 2:
        return float(s.mean()) if s.size else float("nan"), float("nan")
    return float(s.mean()), float(s.std(ddof=1) / math.sqrt(s.size))


def exponential_tail(s, quantile=0.5):
    """Test the tail of the size distribution ``s`` for an exponential form.

    The sizes above the ``quantile`` threshold s_c are shifted by s_c; for an
    exponential tail P(s > x) ~ exp(-x / lambda) the excesses are exponential
    with mean lambda (memoryless), estimated by their mean (maximum likelihood,
    error lambda / sqrt(n)). Returns dict(threshold, lam, dlam, n_tail, ks_p:
    the Kolmogorov-Smirnov p-value of the excesses against that exponential,
    lam_over_mean: lambda / <s>, which is 1 for a purely exponential distribution).
    """
    from scipy import stats

    s = np.asarray(s, float)
    sc = float(np.quantile(s, quantile))
    ex = s[s > sc] - sc
    if ex.size < 3:
        return dict(threshold=sc, lam=float("nan"), dlam=float("nan"), n_tail=int(ex.size),
                    ks_p=float("nan"), lam_over_mean=float("nan"))
    lam = float(ex.mean())
    p = float(stats.kstest(ex, "expon", args=(0.0, lam)).pvalue)
    return dict(threshold=sc, lam=lam, dlam=lam / math.sqrt(ex.size), n_tail=int(ex.size),
                ks_p=p, lam_over_mean=lam / float(s.mean()))


def s0_fit(D, s, ds):
    """Fit <s> = A exp(C D^2) by weighted least squares of ln<s> against D^2
    (weights from the relative errors ds/s). Returns dict(A, dA, C, dC, chi2, dof)."""
    D, s, ds = (np.asarray(a, float) for a in (D, s, ds))
    y = np.log(s)
    sy = ds / s
    X = np.column_stack([np.ones_like(D), D ** 2])
    Wt = 1.0 / sy ** 2
    cov = np.linalg.inv(X.T @ (X * Wt[:, None]))
    beta = cov @ (X.T @ (Wt * y))
    res = y - X @ beta
    chi2 = float(np.sum(Wt * res ** 2))
    A = math.exp(beta[0])
    return dict(A=A, dA=A * math.sqrt(cov[0, 0]), C=float(beta[1]), dC=math.sqrt(cov[1, 1]),
                chi2=chi2, dof=int(D.size - 2))
