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

#: fast-math flags for the pair law: no nnan/ninf, so NaN still propagates
LAW_FASTMATH = {"contract", "arcp", "nsz", "reassoc", "afn"}


@njit(cache=True, error_model="numpy")
def gather(lo, hi, x, z, vx, vz, w, radius, pi, pj, gdx, gdz, gvx, gvz, gws):
    for k in range(lo, hi):
        i = pi[k]
        j = pj[k]
        gdx[k] = x[i] - x[j]
        gdz[k] = z[i] - z[j]
        gvx[k] = vx[i] - vx[j]
        gvz[k] = vz[i] - vz[j]
        gws[k] = radius[i] * w[i] + radius[j] * w[j]


@njit(cache=True, error_model="numpy", fastmath=LAW_FASTMATH)
def pair_law(lo, hi, gdx, gdz, gvx, gvz, gws, prs, pme, sx, sz, pfx, pfz, ptq, pov,
             kn, kt, inv_kt, gn, gt, mu, dt, update):
    for k in range(lo, hi):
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
def scatter(lo, hi, pi, pj, radius, pfx, pfz, ptq, pov, F):
    """Add pair forces [lo, hi) onto F (3, N) = (fx, fz, torque); returns max overlap."""
    n = F.shape[1]
    for i in range(n):
        F[0, i] = 0.0
        F[1, i] = 0.0
        F[2, i] = 0.0
    mo = -1.0e300
    for k in range(lo, hi):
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
    for t in prange(nthreads):
        lo = t * npairs // nthreads
        hi = (t + 1) * npairs // nthreads
        gather(lo, hi, x, z, vx, vz, w, radius, pi, pj, G[0], G[1], G[2], G[3], G[4])
        pair_law(lo, hi, G[0], G[1], G[2], G[3], G[4], prs, pme, sx, sz, pfx, pfz, ptq, pov,
                 kn, kt, inv_kt, gn, gt, mu, dt, update)
        maxov[t] = scatter(lo, hi, pi, pj, radius, pfx, pfz, ptq, pov, F[t])


@njit(parallel=True, cache=True, error_model="numpy")
def reduce_forces(fx, fz, tq, F, gforce):
    """fx, fz, tq = sum of the threads' arrays F (T, 3, N), plus gravity on fz."""
    nthreads = F.shape[0]
    n = fx.shape[0]
    for t in prange(nthreads):
        lo = t * n // nthreads
        hi = (t + 1) * n // nthreads
        for i in range(lo, hi):
            a0 = 0.0
            a1 = gforce[i]
            a2 = 0.0
            for s in range(nthreads):
                a0 += F[s, 0, i]
                a1 += F[s, 1, i]
                a2 += F[s, 2, i]
            fx[i] = a0
            fz[i] = a1
            tq[i] = a2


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
    dt = prm[P_DT]
    hdt = 0.5 * dt
    xlo = prm[P_XLO]
    xhi = prm[P_XHI]
    zlo = prm[P_ZLO]
    zhi = prm[P_ZHI]
    for t in prange(nthreads):
        lo = t * n // nthreads
        hi = (t + 1) * n // nthreads
        m = 0.0
        b = -1
        for i in range(lo, hi):
            a0 = 0.0
            a1 = gforce[i]
            a2 = 0.0
            for s in range(nthreads):
                a0 += F[s, 0, i]
                a1 += F[s, 1, i]
                a2 += F[s, 2, i]
            fx[i] = a0
            fz[i] = a1
            tq[i] = a2
            im = inv_m[i]
            iI = inv_I[i]
            vxi = vx[i] + hdt * a0 * im
            vzi = vz[i] + hdt * a1 * im
            wi = w[i] + hdt * a2 * iI
            if drift:
                vxi = vxi + hdt * a0 * im
                vzi = vzi + hdt * a1 * im
                wi = wi + hdt * a2 * iI
                xi = x[i] + dt * vxi
                zi = z[i] + dt * vzi
                x[i] = xi
                z[i] = zi
                ddx = xi - x0[i]
                ddz = zi - z0[i]
                m = max(m, ddx * ddx + ddz * ddz)
                if im > 0.0 and not (xi >= xlo and xi <= xhi and zi >= zlo and zi <= zhi):
                    b = i
            vx[i] = vxi
            vz[i] = vzi
            w[i] = wi
        maxd2[t] = m
        bad[t] = b


@njit(parallel=True, cache=True, error_model="numpy")
def start_step(x, z, vx, vz, w, fx, fz, tq, inv_m, inv_I, x0, z0, prm, maxd2, bad):
    """First half of a step from stored forces: half kick and drift (see kick_drift)."""
    nthreads = maxd2.shape[0]
    n = x.shape[0]
    dt = prm[P_DT]
    hdt = 0.5 * dt
    xlo = prm[P_XLO]
    xhi = prm[P_XHI]
    zlo = prm[P_ZLO]
    zhi = prm[P_ZHI]
    for t in prange(nthreads):
        lo = t * n // nthreads
        hi = (t + 1) * n // nthreads
        m = 0.0
        b = -1
        for i in range(lo, hi):
            vxi = vx[i] + hdt * fx[i] * inv_m[i]
            vzi = vz[i] + hdt * fz[i] * inv_m[i]
            w[i] = w[i] + hdt * tq[i] * inv_I[i]
            xi = x[i] + dt * vxi
            zi = z[i] + dt * vzi
            vx[i] = vxi
            vz[i] = vzi
            x[i] = xi
            z[i] = zi
            ddx = xi - x0[i]
            ddz = zi - z0[i]
            m = max(m, ddx * ddx + ddz * ddz)
            if inv_m[i] > 0.0 and not (xi >= xlo and xi <= xhi and zi >= zlo and zi <= zhi):
                b = i
        maxd2[t] = m
        bad[t] = b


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
