"""Force evaluation and velocity-Verlet stepping (LAMMPS ``fix nve/sphere`` order).

One step: half kick v += dt/2 F/m, omega += dt/2 T/I; drift x += dt v; (rebuild
the neighbour list if some particle moved more than skin/2); forces; half kick.
Frozen particles have 1/m = 1/I = 0 and never move. Gravity acts on grains
along -z.

Layout of the force evaluation (per thread, over its share of the pairs):
1. ``gather``: a scalar loop that copies the pair's relative position, relative
   velocity and rotation term into contiguous per-pair arrays;
2. ``pair_law``: one flat, branch-free loop of the contact law over those
   arrays, which LLVM vectorizes (it does not vectorize loops with indexed
   loads on this target);
3. ``scatter``: a scalar loop adding the pair forces onto the thread's own force
   arrays. A final loop over particles sums the threads' arrays, adds gravity
   and does the half kick (and, between steps, the next half kick and drift).

Parameter vector ``prm`` (float64): see ``P_*`` indices below.
"""
import numpy as np
from numba import njit, prange

from .contact import hooke_history

P_KN, P_KT, P_GN, P_GT, P_MU, P_DT, P_HALFSKIN, P_XLO, P_XHI, P_ZLO, P_ZHI, P_OVMAX = range(12)
N_PRM = 12

OK, NEED_REBUILD, BAD_POSITION, BAD_OVERLAP = 0, 1, 2, 3

#: no fast-math in the pair law: it would buy ~5 % of the law's time and cost the
#: agreement with LAMMPS (1e-16 relative without it, 4e-12 with it)
LAW_FASTMATH = False


# The per-pair loops take array slices and loop from 0, and the pair indices as
# unsigned views: with an offset loop start or signed indices numba keeps
# negative-index wraparound code that stops LLVM from vectorizing the law and
# slows the indexed loops by ~1.6x.


@njit(cache=True, error_model="numpy")
def gather(x, z, vx, vz, w, radius, pi, pj, gdx, gdz, gvx, gvz, gws):
    """Relative position, velocity and rotation term of each pair into contiguous arrays."""
    for k in range(pi.shape[0]):
        i = pi[k]
        j = pj[k]
        gdx[k] = x[i] - x[j]
        gdz[k] = z[i] - z[j]
        gvx[k] = vx[i] - vx[j]
        gvz[k] = vz[i] - vz[j]
        gws[k] = radius[i] * w[i] + radius[j] * w[j]


@njit(cache=True, error_model="numpy", fastmath=LAW_FASTMATH)
def pair_law(gdx, gdz, gvx, gvz, gws, prs, pme, sx, sz, pfx, pfz, ptq, pov,
             kn, kt, inv_kt, gn, gt, mu, dt, update):
    """The contact law over contiguous per-pair arrays (vectorized)."""
    for k in range(gdx.shape[0]):
        fx, fz, tor, s1, s2, ov = hooke_history(
            gdx[k], gdz[k], prs[k], gvx[k], gvz[k], gws[k], pme[k], sx[k], sz[k],
            kn, kt, inv_kt, gn, gt, mu, dt, update)
        pfx[k] = fx
        pfz[k] = fz
        ptq[k] = tor
        sx[k] = s1
        sz[k] = s2
        pov[k] = ov


@njit(cache=True, error_model="numpy")
def scatter(pi, pj, radius, pfx, pfz, ptq, pov, F):
    """Zero F (3, N) = (fx, fz, torque) and add the pair forces onto it; returns the
    largest overlap."""
    n = F.shape[1]
    for i in range(n):
        F[0, i] = 0.0
        F[1, i] = 0.0
        F[2, i] = 0.0
    mo = -1.0e300
    for k in range(pi.shape[0]):
        i = pi[k]
        j = pj[k]
        F[0, i] += pfx[k]
        F[1, i] += pfz[k]
        F[0, j] -= pfx[k]
        F[1, j] -= pfz[k]
        F[2, i] -= radius[i] * ptq[k]
        F[2, j] -= radius[j] * ptq[k]
        mo = max(mo, pov[k])
    return mo


@njit(parallel=True, cache=True, error_model="numpy")
def compute_forces(update, x, z, vx, vz, w, radius, pi, pj, prs, pme, npairs, sx, sz,
                   G, pfx, pfz, ptq, pov, F, prm, maxov):
    """Contact forces of all listed pairs into the per-thread arrays F (T, 3, N).

    ``prs, pme`` (P,): per-pair radius sum and effective mass (set at each list
    build); ``G`` (5, P) scratch; ``update`` (1.0 / 0.0) says whether the shear
    history advances; ``maxov`` (T,) receives the largest overlap per thread.
    """
    kn = prm[P_KN]
    kt = prm[P_KT]
    inv_kt = 1.0 / kt
    gn = prm[P_GN]
    gt = prm[P_GT]
    mu = prm[P_MU]
    dt = prm[P_DT]
    nthreads = F.shape[0]
    ui = pi.view(np.uint32)
    uj = pj.view(np.uint32)
    for t in prange(nthreads):
        lo = t * npairs // nthreads
        hi = (t + 1) * npairs // nthreads
        a, b = ui[lo:hi], uj[lo:hi]
        g0, g1, g2, g3, g4 = G[0][lo:hi], G[1][lo:hi], G[2][lo:hi], G[3][lo:hi], G[4][lo:hi]
        fx, fz, tq, ov = pfx[lo:hi], pfz[lo:hi], ptq[lo:hi], pov[lo:hi]
        gather(x, z, vx, vz, w, radius, a, b, g0, g1, g2, g3, g4)
        pair_law(g0, g1, g2, g3, g4, prs[lo:hi], pme[lo:hi], sx[lo:hi], sz[lo:hi], fx, fz, tq,
                 ov, kn, kt, inv_kt, gn, gt, mu, dt, update)
        maxov[t] = scatter(a, b, radius, fx, fz, tq, ov, F[t])


@njit(cache=True, error_model="numpy")
def _sum_threads(fx, fz, tq, F, gforce, lo, hi):
    """fx, fz, tq[lo:hi] = sum over threads of F[:, :, lo:hi], plus gravity on fz."""
    a, b, c = fx[lo:hi], fz[lo:hi], tq[lo:hi]
    g = gforce[lo:hi]
    f0, f1, f2 = F[0, 0, lo:hi], F[0, 1, lo:hi], F[0, 2, lo:hi]
    for k in range(a.shape[0]):
        a[k] = f0[k]
        b[k] = g[k] + f1[k]
        c[k] = f2[k]
    for s in range(1, F.shape[0]):
        f0, f1, f2 = F[s, 0, lo:hi], F[s, 1, lo:hi], F[s, 2, lo:hi]
        for k in range(a.shape[0]):
            a[k] += f0[k]
            b[k] += f1[k]
            c[k] += f2[k]


@njit(cache=True, error_model="numpy")
def _kick(vx, vz, w, fx, fz, tq, inv_m, inv_I, hdt):
    """Half kick v += hdt F/m, omega += hdt T/I over (slices of) the arrays."""
    for k in range(vx.shape[0]):
        vx[k] = vx[k] + hdt * fx[k] * inv_m[k]
        vz[k] = vz[k] + hdt * fz[k] * inv_m[k]
        w[k] = w[k] + hdt * tq[k] * inv_I[k]


@njit(cache=True, error_model="numpy")
def _drift(x, z, vx, vz, x0, z0, inv_m, dt, xlo, xhi, zlo, zhi):
    """x += dt v over (slices of) the arrays. Returns (largest squared displacement
    since the last list build, index of a mobile particle outside the box or not
    finite, or -1)."""
    m = 0.0
    nbad = 0
    for k in range(x.shape[0]):
        xi = x[k] + dt * vx[k]
        zi = z[k] + dt * vz[k]
        x[k] = xi
        z[k] = zi
        ddx = xi - x0[k]
        ddz = zi - z0[k]
        m = max(m, ddx * ddx + ddz * ddz)
        inside = (xi >= xlo) & (xi <= xhi) & (zi >= zlo) & (zi <= zhi)
        nbad += (inv_m[k] > 0.0) & (not inside)
    bad = -1
    if nbad > 0:
        for k in range(x.shape[0]):
            inside = (x[k] >= xlo) & (x[k] <= xhi) & (z[k] >= zlo) & (z[k] <= zhi)
            if inv_m[k] > 0.0 and not inside:
                bad = k
                break
    return m, bad


@njit(parallel=True, cache=True, error_model="numpy")
def reduce_forces(fx, fz, tq, F, gforce):
    """fx, fz, tq = sum of the threads' arrays F (T, 3, N), plus gravity on fz."""
    nthreads = F.shape[0]
    n = fx.shape[0]
    for t in prange(nthreads):
        _sum_threads(fx, fz, tq, F, gforce, t * n // nthreads, (t + 1) * n // nthreads)


@njit(parallel=True, cache=True, error_model="numpy")
def kick_drift(drift, x, z, vx, vz, w, fx, fz, tq, F, gforce, inv_m, inv_I, x0, z0, prm,
               maxd2, bad):
    """Sum the threads' forces (plus gravity ``gforce``) into fx, fz, tq; half kick.

    With ``drift`` it then starts the next step: second half kick and drift
    x += dt v, recording per thread the largest squared displacement since the
    last list build (``maxd2``) and a particle outside the box or not finite
    (``bad``, -1 if none). Frozen particles (1/m = 0) do not move and are not
    checked (a frozen particle may lie outside the box, e.g. a huge flat-wall disc).
    """
    nthreads = F.shape[0]
    n = x.shape[0]
    hdt = 0.5 * prm[P_DT]
    for t in prange(nthreads):
        lo = t * n // nthreads
        hi = (t + 1) * n // nthreads
        _sum_threads(fx, fz, tq, F, gforce, lo, hi)
        args = (vx[lo:hi], vz[lo:hi], w[lo:hi], fx[lo:hi], fz[lo:hi], tq[lo:hi], inv_m[lo:hi],
                inv_I[lo:hi], hdt)
        _kick(*args)
        maxd2[t] = 0.0
        bad[t] = -1
        if drift:
            _kick(*args)
            m, b = _drift(x[lo:hi], z[lo:hi], vx[lo:hi], vz[lo:hi], x0[lo:hi], z0[lo:hi],
                          inv_m[lo:hi], prm[P_DT], prm[P_XLO], prm[P_XHI], prm[P_ZLO], prm[P_ZHI])
            maxd2[t] = m
            bad[t] = b + lo if b >= 0 else -1


@njit(parallel=True, cache=True, error_model="numpy")
def start_step(x, z, vx, vz, w, fx, fz, tq, inv_m, inv_I, x0, z0, prm, maxd2, bad):
    """First half of a step from stored forces: half kick and drift (see kick_drift)."""
    nthreads = maxd2.shape[0]
    n = x.shape[0]
    for t in prange(nthreads):
        lo = t * n // nthreads
        hi = (t + 1) * n // nthreads
        _kick(vx[lo:hi], vz[lo:hi], w[lo:hi], fx[lo:hi], fz[lo:hi], tq[lo:hi], inv_m[lo:hi],
              inv_I[lo:hi], 0.5 * prm[P_DT])
        m, b = _drift(x[lo:hi], z[lo:hi], vx[lo:hi], vz[lo:hi], x0[lo:hi], z0[lo:hi],
                      inv_m[lo:hi], prm[P_DT], prm[P_XLO], prm[P_XHI], prm[P_ZLO], prm[P_ZHI])
        maxd2[t] = m
        bad[t] = b + lo if b >= 0 else -1


@njit(cache=True, error_model="numpy")
def advance(nsteps, resume, x, z, vx, vz, w, fx, fz, tq, radius, inv_m, inv_I, gforce,
            pi, pj, prs, pme, npairs, sx, sz, G, pfx, pfz, ptq, pov, F, x0, z0, prm, info):
    """Advance up to ``nsteps`` velocity-Verlet steps.

    Returns the number of steps completed. ``info[0]`` gets the status: OK;
    NEED_REBUILD (the next step is half done: positions drifted, the list must
    be rebuilt, then call again with ``resume=True``); BAD_POSITION or
    BAD_OVERLAP (``info[1]`` the particle index or the pair index). With
    ``resume`` the first step starts at its force evaluation. The forces in
    fx, fz, tq must be those of the current positions when not resuming.
    """
    nthreads = F.shape[0]
    lim2 = prm[P_HALFSKIN] * prm[P_HALFSKIN]
    ovmax = prm[P_OVMAX]
    maxd2 = np.zeros(nthreads)
    bad = np.zeros(nthreads, np.int64)
    maxov = np.zeros(nthreads)
    info[0] = OK
    info[1] = -1
    if nsteps <= 0:
        return 0
    if not resume:
        start_step(x, z, vx, vz, w, fx, fz, tq, inv_m, inv_I, x0, z0, prm, maxd2, bad)
    s = 0
    while True:
        if not (resume and s == 0):
            for t in range(nthreads):
                if bad[t] >= 0:
                    info[0] = BAD_POSITION
                    info[1] = bad[t]
                    return s
            if maxd2.max() > lim2:
                info[0] = NEED_REBUILD
                return s
        compute_forces(1.0, x, z, vx, vz, w, radius, pi, pj, prs, pme, npairs, sx, sz,
                       G, pfx, pfz, ptq, pov, F, prm, maxov)
        if maxov.max() > ovmax:
            info[0] = BAD_OVERLAP
            for k in range(npairs):
                if pov[k] > ovmax:
                    info[1] = k
                    break
            return s
        last = s == nsteps - 1
        kick_drift(not last, x, z, vx, vz, w, fx, fz, tq, F, gforce, inv_m, inv_I, x0, z0,
                   prm, maxd2, bad)
        s += 1
        if last:
            return s
