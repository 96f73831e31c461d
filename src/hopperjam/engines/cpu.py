"""The CPU engine: steps a :class:`~hopperjam.state.State` with the contact law.

Units: d, m, tau = sqrt(d/g) (so g = 1).
"""
from __future__ import annotations

import math
from contextlib import contextmanager

import numba
import numpy as np

from ..kernels import neighbors as nb
from ..kernels import step as ks
from ..params import DT_FRACTION_OF_CONTACT_TIME, ContactParams, dt_limit
from ..state import GRAIN, Contacts, State

__all__ = ["ContactParams", "DT_FRACTION_OF_CONTACT_TIME", "Engine", "SimulationError",
           "check_params", "dt_bound", "numba_threads"]


from ..errors import SimulationError  # noqa: E402  (defined with the other errors)


def dt_bound(params: ContactParams, state: State):
    """Largest allowed dt [tau]: 1/10 of the shortest binary contact time t_c =
    pi / sqrt(kn/m_eff - gamma_n^2/4), m_eff taken for the two lightest grains
    (or the lightest grain against a frozen particle, whichever is smaller)."""
    g = state.mobile
    if not np.any(g):
        return math.inf
    return dt_limit(params.kn, params.gamma_n, 0.5 * float(state.mass[g].min()))


def check_params(params: ContactParams, state: State):
    """Raise ValueError unless kn, kt > 0 and dt is within :func:`dt_bound` (every
    engine checks its parameters with this)."""
    bound = dt_bound(params, state)
    if params.dt > bound:
        raise ValueError(
            f"dt = {params.dt:g} tau is above the stability bound {bound:.3g} tau "
            f"(1/10 of the shortest binary contact time for kn = {params.kn:g})")
    if params.kn <= 0 or params.kt_ <= 0:
        raise ValueError("kn and kt must be > 0")


@contextmanager
def numba_threads(k):
    """Run the enclosed kernels with ``k`` numba threads (at most numba's pool size),
    then restore the caller's setting. The parallel kernels split their work into one
    chunk per row of the per-thread buffers; a pool larger than that only adds threads
    that wait at every region's barrier, which on a busy machine (other processes on
    the cores) costs a scheduler slice per parallel region: measured here, a
    one-thread fill took 5 s with numba's pool at 1 and up to 580 s at 2 with two other
    runs on the 2 cores."""
    k = max(1, min(int(k), numba.config.NUMBA_NUM_THREADS))
    old = numba.get_num_threads()
    if old != k:
        numba.set_num_threads(k)
    try:
        yield
    finally:
        if old != k:
            numba.set_num_threads(old)


class Engine:
    """Velocity-Verlet DEM of a 2D state with Hookean contacts and shear history.

    ``threads``: numba threads for the parallel kernels (None: all cores); the kernels
    run with exactly this many (:func:`numba_threads`), whatever the caller's numba
    setting.
    The neighbour buffers have a fixed capacity; on overflow they are grown
    (to 1.5x what was needed) and the list is built again, here in Python.
    Implements :class:`hopperjam.engines.base.EngineInterface` (``kind = "cpu"``).
    """

    kind = "cpu"

    def __init__(self, state: State, params: ContactParams = ContactParams(), threads=None,
                 contacts: Contacts | None = None):
        self.state = state
        self.params = params
        check_params(params, state)
        self.threads = int(threads) if threads else numba.config.NUMBA_NUM_THREADS
        self._info = np.zeros(2, np.int64)
        self._gforce = None
        self.prm = self._prm()
        clock = state.meta.get("clock")
        if not clock or clock.get("dt") != params.dt:
            # simulated time is clock.time + (step - clock.step) dt, so that it does not
            # depend on how a run is cut into pieces
            state.meta["clock"] = {"step": int(state.step), "time": float(state.time),
                                   "dt": float(params.dt)}
        self.rebuilds = 0
        self._alloc_thread_buffers()
        self.contacts = contacts
        if contacts is None:
            self._needs_setup = True
            self.rebuild()
        else:
            # restart: the state's forces are those of its last step
            self._needs_setup = False
            self._alloc_pair_buffers(contacts.capacity)
            self._pair_constants()

    # ------------------------------------------------------------- buffers
    def _alloc_thread_buffers(self):
        self._F = np.zeros((self.threads, 3, self.state.n))
        self._maxov = np.zeros(self.threads)

    def _alloc_pair_buffers(self, cap):
        self._pf = (np.zeros(cap), np.zeros(cap), np.zeros(cap), np.zeros(cap))
        self._G = np.zeros((5, cap))
        self._prs = np.zeros(cap)
        self._pme = np.ones(cap)

    def _pair_constants(self):
        """Per-pair radius sum and effective mass (1/m = 0 for frozen particles, so a
        grain-frozen pair gets the grain's mass, as LAMMPS with fix freeze)."""
        st = self.state
        c = self.contacts
        m = c.npairs
        i, j = c.pi[:m], c.pj[:m]
        self._prs[:m] = st.radius[i] + st.radius[j]
        self._pme[:m] = 1.0 / (st.inv_mass[i] + st.inv_mass[j])

    def _prm(self):
        p = self.params
        xlo, xhi, zlo, zhi = self.state.box
        prm = np.zeros(ks.N_PRM)
        prm[ks.P_KN] = p.kn
        prm[ks.P_KT] = p.kt_
        prm[ks.P_GN] = p.gamma_n
        prm[ks.P_GT] = p.gamma_t_
        prm[ks.P_MU] = p.mu
        prm[ks.P_DT] = p.dt
        prm[ks.P_HALFSKIN] = 0.5 * p.skin
        prm[ks.P_XLO], prm[ks.P_XHI], prm[ks.P_ZLO], prm[ks.P_ZHI] = xlo, xhi, zlo, zhi
        prm[ks.P_OVMAX] = p.overlap_max
        return prm

    @property
    def gforce(self):
        """Gravity force on each particle (N,) [mg]: -m g for grains, 0 for frozen."""
        if self._gforce is None or self._gforce.shape[0] != self.state.n:
            st = self.state
            self._gforce = np.where(st.kind == GRAIN, -self.params.g * st.mass, 0.0)
        return self._gforce

    def remove(self, mask):
        """Delete the particles where ``mask`` (N,) is true, keeping the shear history
        of the contacts between the particles that stay."""
        st = self.state
        mask = np.asarray(mask, bool)
        keep = ~mask
        new_index = np.cumsum(keep) - 1
        c = self.contacts
        m = c.npairs
        ok = keep[c.pi[:m]] & keep[c.pj[:m]]
        pi = new_index[c.pi[:m][ok]].astype(np.int32)
        pj = new_index[c.pj[:m][ok]].astype(np.int32)
        new = Contacts.empty(int(keep.sum()), c.capacity)
        k = pi.shape[0]
        new.pi[:k], new.pj[:k] = pi, pj
        new.sx[:k], new.sz[:k] = c.sx[:m][ok], c.sz[:m][ok]
        new.npairs = k
        new.x0[:], new.z0[:] = c.x0[keep], c.z0[keep]
        new.builds = c.builds
        st.remove(mask)
        self.contacts = new
        self.state_changed()

    def state_changed(self):
        """Call after moving particles (or changing their properties) from outside
        the engine; use :meth:`remove` to delete particles."""
        if self.contacts is not None and self.contacts.x0.shape[0] != self.state.n:
            raise ValueError("the number of particles changed: use Engine.remove()")
        if self._F.shape[2] != self.state.n:
            self._alloc_thread_buffers()
        self.prm = self._prm()
        self._gforce = None
        self.rebuild()
        self._needs_setup = True

    # -------------------------------------------------------------- lists
    def rebuild(self):
        """Sort particles by cell, rebuild the Verlet list, carry the shear history."""
        st = self.state
        p = self.params
        n = st.n
        xlo, xhi, zlo, zhi = st.box
        rmax = float(st.radius.max()) if n else 0.5
        cell = 2.0 * rmax + p.skin
        ncx, ncz = nb.cell_grid(xlo, xhi, zlo, zhi, cell)
        csx = (xhi - xlo) / ncx
        csz = (zhi - zlo) / ncz
        old = self.contacts
        perm, start = nb.cell_sort(st.x, st.z, xlo, zlo, csx, csz, ncx, ncz)
        st.permute(perm)
        self._gforce = None
        inv = np.empty(n, np.int64)
        inv[perm] = np.arange(n)
        frozen = st.kind != GRAIN
        cap = old.capacity if old is not None else max(64, 8 * n)
        while True:
            new = Contacts.empty(n, cap)
            m = nb.build_pairs(st.x, st.z, st.radius, frozen, xlo, zlo, csx, csz, ncx, ncz,
                               start, p.skin, new.pi, new.pj)
            if m <= cap:
                break
            cap = int(1.5 * m) + 64  # overflow: grow the buffers and build again
        new.npairs = m
        if old is not None and old.npairs:
            nb.transfer_history(old.pi, old.pj, old.sx, old.sz, old.npairs, inv,
                                new.pi, new.pj, new.sx, new.sz, m, n)
        new.x0[:] = st.x
        new.z0[:] = st.z
        new.builds = (old.builds if old is not None else 0) + 1
        self.contacts = new
        if not hasattr(self, "_pf") or self._pf[0].shape[0] != new.capacity:
            self._alloc_pair_buffers(new.capacity)
        self._pair_constants()
        self.rebuilds += 1

    # ------------------------------------------------------------- forces
    def compute_forces(self, update=False):
        """Evaluate forces into state.fx, fz, torque (no integration). With
        ``update=False`` the shear history is not advanced (LAMMPS' setup call)."""
        st = self.state
        c = self.contacts
        pfx, pfz, ptq, pov = self._pf
        with numba_threads(self.threads):
            ks.compute_forces(1.0 if update else 0.0, st.x, st.z, st.vx, st.vz, st.omega,
                              st.radius, c.pi, c.pj, self._prs, self._pme, c.npairs, c.sx, c.sz,
                              self._G, pfx, pfz, ptq, pov, self._F, self.prm, self._maxov)
            ks.reduce_forces(st.fx, st.fz, st.torque, self._F, self.gforce)
        self._needs_setup = False

    def pair_forces(self):
        """Per-pair results of the last force evaluation: (i, j, fx, fz, overlap),
        the force on i by j, for the listed pairs that touch."""
        c = self.contacts
        m = c.npairs
        pfx, pfz, _, pov = self._pf
        sel = pov[:m] > 0
        return c.pi[:m][sel], c.pj[:m][sel], pfx[:m][sel], pfz[:m][sel], pov[:m][sel]

    # --------------------------------------------------------------- run
    def run(self, nsteps):
        """Advance ``nsteps`` steps. Raises :class:`SimulationError` on failure,
        leaving the state as it was at the failing step."""
        with numba_threads(self.threads):
            return self._run(nsteps)

    def _run(self, nsteps):
        if self._needs_setup:
            self.compute_forces(update=False)
        st = self.state
        prm = self.prm
        gforce = self.gforce
        done = 0
        resume = False
        while done < nsteps:
            c = self.contacts
            pfx, pfz, ptq, pov = self._pf
            k = ks.advance(nsteps - done, resume, st.x, st.z, st.vx, st.vz, st.omega,
                           st.fx, st.fz, st.torque, st.radius, st.inv_mass, st.inv_inertia,
                           gforce, c.pi, c.pj, self._prs, self._pme, c.npairs, c.sx, c.sz,
                           self._G, pfx, pfz, ptq, pov, self._F, c.x0, c.z0, prm, self._info)
            done += k
            st.step += k
            clock = st.meta["clock"]
            st.time = clock["time"] + (st.step - clock["step"]) * clock["dt"]
            status = int(self._info[0])
            if status == ks.NEED_REBUILD:
                self.rebuild()
                gforce = self.gforce
                resume = True
                continue
            resume = False
            if status == ks.BAD_POSITION:
                i = int(self._info[1])
                raise SimulationError(
                    f"step {st.step + 1}: grain {int(st.pid[i])} is "
                    f"{'not finite' if not np.isfinite(st.x[i] + st.z[i]) else 'outside the box'} "
                    f"at x = {st.x[i]:.6g} d, z = {st.z[i]:.6g} d (box {st.box})")
            if status == ks.BAD_OVERLAP:
                q = int(self._info[1])
                i, j = int(c.pi[q]), int(c.pj[q])
                raise SimulationError(
                    f"step {st.step}: overlap {pov[q]:.4g} d between particles {int(st.pid[i])} "
                    f"and {int(st.pid[j])} exceeds overlap_max = {self.params.overlap_max:g} d")
        return self
