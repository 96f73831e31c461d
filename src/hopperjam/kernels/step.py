"""Force evaluation and velocity-Verlet stepping (LAMMPS ``fix nve/sphere`` order).

One step: half kick v += dt/2 F/m, omega += dt/2 T/I; drift x += dt v; (rebuild
the neighbour list if some particle moved more than skin/2); forces; half kick.
Frozen particles have 1/m = 1/I = 0 and never move. Gravity acts on grains
along -z. The per-pair work is one flat branch-free loop writing per-pair
results, followed by a separate scatter loop onto per-thread force arrays
(chunked over threads with ``prange``), then a reduction over threads fused
with the half kick.

Parameter vector ``prm`` (float64): see ``P_*`` indices below.
"""
import numpy as np
from numba import njit, prange

from .contact import hooke_history

P_KN, P_KT, P_GN, P_GT, P_MU, P_DT, P_HALFSKIN, P_XLO, P_XHI, P_ZLO, P_ZHI, P_OVMAX = range(12)
N_PRM = 12

OK, NEED_REBUILD, BAD_POSITION, BAD_OVERLAP = 0, 1, 2, 3


@njit(parallel=True, cache=True)
def compute_forces(update, x, z, vx, vz, w, radius, inv_m, pi, pj, npairs, sx, sz,
                   pfx, pfz, ptq, pov, Fx, Fz, Tq, prm, maxov):
    """Contact forces of all listed pairs into per-thread arrays ``Fx, Fz, Tq`` (T, N).

    ``update`` (1.0 / 0.0) says whether the shear history advances. ``maxov``
    (T,) receives the largest overlap per thread.
    """
    kn = prm[P_KN]
    kt = prm[P_KT]
    gn = prm[P_GN]
    gt = prm[P_GT]
    mu = prm[P_MU]
    dt = prm[P_DT]
    nthreads = Fx.shape[0]
    n = x.shape[0]
    for t in prange(nthreads):
        lo = t * npairs // nthreads
        hi = (t + 1) * npairs // nthreads
        for k in range(lo, hi):
            i = pi[k]
            j = pj[k]
            dx = x[i] - x[j]
            dz = z[i] - z[j]
            ri = radius[i]
            rj = radius[j]
            meff = 1.0 / (inv_m[i] + inv_m[j])
            fx, fz, tor, s1, s2, ov = hooke_history(
                dx, dz, dx * dx + dz * dz, ri + rj, ri, rj, vx[i] - vx[j], vz[i] - vz[j],
                w[i], w[j], meff, sx[k], sz[k], kn, kt, gn, gt, mu, dt, update)
            pfx[k] = fx
            pfz[k] = fz
            ptq[k] = tor
            sx[k] = s1
            sz[k] = s2
            pov[k] = ov
        for i in range(n):
            Fx[t, i] = 0.0
            Fz[t, i] = 0.0
            Tq[t, i] = 0.0
        mo = -1.0e300
        for k in range(lo, hi):
            i = pi[k]
            j = pj[k]
            Fx[t, i] += pfx[k]
            Fz[t, i] += pfz[k]
            Fx[t, j] -= pfx[k]
            Fz[t, j] -= pfz[k]
            Tq[t, i] -= radius[i] * ptq[k]
            Tq[t, j] -= radius[j] * ptq[k]
            if pov[k] > mo:
                mo = pov[k]
        maxov[t] = mo


@njit(parallel=True, cache=True)
def reduce_forces(fx, fz, tq, Fx, Fz, Tq, gforce):
    """fx = sum over threads + gravity (``gforce`` = -m g for grains, 0 for frozen)."""
    nthreads = Fx.shape[0]
    n = fx.shape[0]
    for t in prange(nthreads):
        lo = t * n // nthreads
        hi = (t + 1) * n // nthreads
        for i in range(lo, hi):
            a = 0.0
            b = 0.0
            c = 0.0
            for s in range(nthreads):
                a += Fx[s, i]
                b += Fz[s, i]
                c += Tq[s, i]
            fx[i] = a
            fz[i] = b + gforce[i]
            tq[i] = c


@njit(parallel=True, cache=True)
def half_kick(vx, vz, w, fx, fz, tq, inv_m, inv_I, hdt, nthreads, bad, prm):
    """v += hdt F/m, omega += hdt T/I; also checks positions later (see drift)."""
    n = vx.shape[0]
    for t in prange(nthreads):
        lo = t * n // nthreads
        hi = (t + 1) * n // nthreads
        for i in range(lo, hi):
            vx[i] += hdt * fx[i] * inv_m[i]
            vz[i] += hdt * fz[i] * inv_m[i]
            w[i] += hdt * tq[i] * inv_I[i]


@njit(parallel=True, cache=True)
def drift(x, z, vx, vz, x0, z0, dt, nthreads, maxd2, bad, prm):
    """x += dt v; per-thread largest squared displacement since the last build into
    ``maxd2``; per-thread index of a particle outside the box or not finite into
    ``bad`` (-1 if none)."""
    n = x.shape[0]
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
            xi = x[i] + dt * vx[i]
            zi = z[i] + dt * vz[i]
            x[i] = xi
            z[i] = zi
            ddx = xi - x0[i]
            ddz = zi - z0[i]
            d2 = ddx * ddx + ddz * ddz
            if d2 > m:
                m = d2
            if not (xi >= xlo and xi <= xhi and zi >= zlo and zi <= zhi):
                b = i
        maxd2[t] = m
        bad[t] = b


@njit(cache=True)
def advance(nsteps, resume, x, z, vx, vz, w, fx, fz, tq, radius, inv_m, inv_I, gforce,
            pi, pj, npairs, sx, sz, pfx, pfz, ptq, pov, Fx, Fz, Tq, x0, z0, prm, info):
    """Advance up to ``nsteps`` velocity-Verlet steps.

    Returns the number of steps completed. ``info[0]`` gets the status: OK;
    NEED_REBUILD (the current step is half done: positions drifted, the list
    must be rebuilt, then call again with ``resume=True``); BAD_POSITION or
    BAD_OVERLAP (``info[1]`` the particle index or the pair index). With
    ``resume`` the first step starts at its force evaluation.
    """
    nthreads = Fx.shape[0]
    dt = prm[P_DT]
    hdt = 0.5 * dt
    lim2 = prm[P_HALFSKIN] * prm[P_HALFSKIN]
    ovmax = prm[P_OVMAX]
    maxd2 = np.zeros(nthreads)
    bad = np.zeros(nthreads, np.int64)
    maxov = np.zeros(nthreads)
    info[0] = OK
    info[1] = -1
    for s in range(nsteps):
        if not (resume and s == 0):
            half_kick(vx, vz, w, fx, fz, tq, inv_m, inv_I, hdt, nthreads, bad, prm)
            drift(x, z, vx, vz, x0, z0, dt, nthreads, maxd2, bad, prm)
            for t in range(nthreads):
                if bad[t] >= 0:
                    info[0] = BAD_POSITION
                    info[1] = bad[t]
                    return s
            if maxd2.max() > lim2:
                info[0] = NEED_REBUILD
                return s
        compute_forces(1.0, x, z, vx, vz, w, radius, inv_m, pi, pj, npairs, sx, sz,
                       pfx, pfz, ptq, pov, Fx, Fz, Tq, prm, maxov)
        reduce_forces(fx, fz, tq, Fx, Fz, Tq, gforce)
        half_kick(vx, vz, w, fx, fz, tq, inv_m, inv_I, hdt, nthreads, bad, prm)
        if maxov.max() > ovmax:
            info[0] = BAD_OVERLAP
            for k in range(npairs):
                if pov[k] > ovmax:
                    info[1] = k
                    break
            return s + 1
    return nsteps
