"""The replica engine: R independent hoppers stepped together on one GPU (numba.cuda).

Same contact law (:func:`hopperjam.kernels.contact.hooke_history`, compiled for the
device from the same source), the same velocity-Verlet order, dt, Verlet skin and
rebuild rule (a replica's list is rebuilt when one of its particles has moved more
than skin/2 since the last build, LAMMPS ``neigh_modify check yes``) and the same
treatment of frozen particles (1/m = 1/I = 0, m_eff = the grain's mass) as the CPU
:class:`hopperjam.engines.cpu.Engine`; so replica r evolves as a CPU engine on the same
state would, to round-off (the force sums run in another order). Units: d, m, tau.

Kernels and layout: :mod:`hopperjam.kernels.cuda.replicas`. The host talks to the
device only every ``check_every`` steps (a few integers per replica: step counters,
status, exit counters), at the end of a run, when the discharge protocol checks
(:meth:`ReplicaEngine.discharge_scan`: a few numbers per replica, all replicas in one
scan) and when a caller asks for a replica's state (downloaded lazily, that replica's
slices only; uploaded again before the next run, so that the discharge protocol may
edit it in place as it does the CPU engine's).

:class:`ReplicaView` is one replica seen through the CPU engine's interface
(``state``, ``run``, ``remove``, ``pair_forces``, ``state_changed``, ``contacts``),
which is what the protocol (:mod:`hopperjam.protocol`) and checkpoints use.

Without a GPU, set ``NUMBA_ENABLE_CUDASIM=1`` before numba.cuda is first imported:
the kernels then run, very slowly, in numba's CUDA simulator (tests/test_cuda_sim.py).
"""
from __future__ import annotations

import math

import numpy as np

from .cpu import ContactParams, SimulationError, dt_bound
from ..kernels import neighbors as nb
from ..kernels import step as ks
from ..state import GRAIN, Contacts, State

_DYNAMIC = ("x", "z", "vx", "vz", "omega", "fx", "fz", "torque")
_BIG = np.int64(1) << 62


def _cuda():
    try:
        from numba import cuda
    except Exception as e:  # pragma: no cover - depends on the installation
        raise RuntimeError(f"numba.cuda cannot be imported ({e}); install numba-cuda "
                           f"(pip install -e '.[cuda]')") from e
    from ..kernels.cuda import replicas as kr
    return cuda, kr


def cuda_available():
    """(True, '') when kernels can run (a GPU, or the simulator), else (False, why)."""
    try:
        cuda, _ = _cuda()
    except Exception as e:
        return False, str(e)
    try:
        if cuda.is_available():
            return True, ""
        return False, "no CUDA GPU found (numba.cuda.is_available() is False)"
    except Exception as e:  # pragma: no cover
        return False, f"CUDA not usable: {e}"


class _HostList:
    """A replica's full neighbour list on the host, local indices: ``nnb`` (n,),
    ``nbr`` (K, n) int32, ``sx, sz`` (K, n) history as seen from the row's particle,
    ``x0, z0`` (n,) positions at the last build."""

    def __init__(self, nnb, nbr, sx, sz, x0, z0):
        self.nnb, self.nbr, self.sx, self.sz, self.x0, self.z0 = nnb, nbr, sx, sz, x0, z0

    @classmethod
    def empty(cls, st: State, K):
        n = st.n
        return cls(np.zeros(n, np.int32), np.zeros((K, n), np.int32), np.zeros((K, n)),
                   np.zeros((K, n)), st.x.copy(), st.z.copy())

    @classmethod
    def from_contacts(cls, c: Contacts, n, K):
        """Full rows from a CPU half list: pair (i, j) with history s gives j in row i
        with s and i in row j with -s (LAMMPS keeps the history for the first)."""
        m = c.npairs
        i = np.concatenate([c.pi[:m], c.pj[:m]]).astype(np.int64)
        j = np.concatenate([c.pj[:m], c.pi[:m]]).astype(np.int64)
        sx = np.concatenate([c.sx[:m], -c.sx[:m]])
        sz = np.concatenate([c.sz[:m], -c.sz[:m]])
        order = np.lexsort((j, i))
        i, j, sx, sz = i[order], j[order], sx[order], sz[order]
        nnb = np.bincount(i, minlength=n).astype(np.int32)
        K = max(K, int(nnb.max()) if n else 1)
        start = np.concatenate([[0], np.cumsum(nnb)[:-1]])
        slot = np.arange(i.shape[0]) - start[i]
        h = cls(nnb, np.zeros((K, n), np.int32), np.zeros((K, n)), np.zeros((K, n)),
                c.x0.copy(), c.z0.copy())
        h.nbr[slot, i] = j
        h.sx[slot, i] = sx
        h.sz[slot, i] = sz
        return h

    def pairs(self):
        """(i, j, slot) of each unordered pair once (i < j)."""
        K, n = self.nbr.shape
        slot, i = np.nonzero(np.arange(K)[:, None] < self.nnb[None, :])
        j = self.nbr[slot, i]
        sel = i < j
        return i[sel], j[sel], slot[sel]

    def to_contacts(self, n):
        """The CPU engine's half list (history of the lower index)."""
        i, j, slot = self.pairs()
        order = np.lexsort((j, i))
        i, j, slot = i[order], j[order], slot[order]
        m = i.shape[0]
        c = Contacts.empty(n, max(64, 2 * m))
        c.pi[:m], c.pj[:m] = i, j
        c.sx[:m], c.sz[:m] = self.sx[slot, i], self.sz[slot, i]
        c.npairs = m
        c.x0[:], c.z0[:] = self.x0, self.z0
        return c

    def remove(self, keep):
        """The rows of the particles kept, renumbered, without the removed neighbours."""
        new_index = np.cumsum(keep) - 1
        K = self.nbr.shape[0]
        nbr, sx, sz = self.nbr[:, keep], self.sx[:, keep], self.sz[:, keep]
        nnb_old = self.nnb[keep]
        n = nbr.shape[1]
        out = _HostList(np.zeros(n, np.int32), np.zeros((K, n), np.int32), np.zeros((K, n)),
                        np.zeros((K, n)), self.x0[keep].copy(), self.z0[keep].copy())
        for col in range(n):
            js = nbr[:nnb_old[col], col]
            ok = keep[js]
            k = int(ok.sum())
            out.nbr[:k, col] = new_index[js[ok]]
            out.sx[:k, col] = sx[:nnb_old[col], col][ok]
            out.sz[:k, col] = sz[:nnb_old[col], col][ok]
            out.nnb[col] = k
        return out


class ReplicaEngine:
    """R independent 2D DEM systems (replicas) stepped together on one GPU.

    ``states``: list of :class:`~hopperjam.state.State` (each replica's particles,
    box, step; the objects are kept and updated, see :meth:`state`); ``params``: the
    :class:`~hopperjam.engines.cpu.ContactParams` shared by all replicas; ``zexit`` [d]
    (float or one per replica): a grain whose centre crosses below it is counted in
    :attr:`exits`; ``check_every``: steps between host checks of the device's
    counters; ``block``: threads per block; ``nb_capacity`` / ``cell_capacity``:
    initial neighbours per particle / particles per cell (grown on overflow);
    ``record_pairs``: keep the per-pair forces of each run's last step
    (:meth:`pair_forces`, needed by the protocol); ``contacts``: optional list of CPU
    half lists (:class:`~hopperjam.state.Contacts`, e.g. ``Engine.contacts``), one per
    replica, whose history and build positions are taken over (the state's forces are
    then taken as those of its last step, as a restart of the CPU engine does).
    """

    def __init__(self, states, params: ContactParams = ContactParams(), *, zexit=0.0,
                 check_every=1000, block=128, nb_capacity=8, cell_capacity=8,
                 record_pairs=True, contacts=None):
        self.cuda, self.kr = _cuda()
        states = list(states)
        if not states:
            raise ValueError("states: give at least one replica")
        for r, st in enumerate(states):
            if st.n < 1:
                raise ValueError(f"replica {r}: no particles")
            bound = dt_bound(params, st)
            if params.dt > bound:
                raise ValueError(f"replica {r}: dt = {params.dt:g} tau is above the stability "
                                 f"bound {bound:.3g} tau")
            clock = st.meta.get("clock")
            if not clock or clock.get("dt") != params.dt:
                st.meta["clock"] = {"step": int(st.step), "time": float(st.time),
                                    "dt": float(params.dt)}
        if params.kn <= 0 or params.kt_ <= 0:
            raise ValueError("kn and kt must be > 0")
        self.params = params
        self.states_ = states
        self.R = len(states)
        z = np.broadcast_to(np.asarray(zexit, np.float64), (self.R,))
        self.zexit = np.array(z)
        self.check_every = int(check_every)
        self.block = int(block)
        self.K = int(nb_capacity)
        self.C = int(cell_capacity)
        self.record_pairs = bool(record_pairs)
        self.rebuilds = 0  # host-side rebuild requests (state changes), not skin rebuilds
        self._exits = np.zeros(self.R, np.int64)
        self._stale = np.zeros(self.R, bool)   # host state older than the device's
        self._out = np.zeros(self.R, bool)     # host state handed out: upload before a run
        # the discharge protocol's device scan (discharge_scan): each replica's question
        # (None: never asked), whether its last answer still holds, the answers
        self._scan_spec = [None] * self.R
        self._scan_ok = np.zeros(self.R, bool)
        self._scan_cap = 32
        self._scan_dev = None
        if contacts is not None:
            lists = [_HostList.from_contacts(c, st.n, self.K) for c, st in zip(contacts, states)]
            self.K = max(self.K, max(h.nbr.shape[0] for h in lists))
            self._layout(lists)
        else:
            self._layout([_HostList.empty(st, self.K) for st in states])
            self._rebuild_and_setup(np.ones(self.R, bool))

    @classmethod
    def from_engines(cls, engines, **kw):
        """The replica engine that continues CPU engines (:class:`hopperjam.engines.cpu.Engine`,
        e.g. fills or loaded checkpoints), one replica each: their states, lists and shear
        histories, and their forces (set up again where the engine needed it, e.g. after
        ``state_changed``). They must share their contact parameters. ``kw``: as the
        constructor (``zexit``, ...)."""
        engines = list(engines)
        if not engines:
            raise ValueError("engines: give at least one")
        params = engines[0].params
        for r, e in enumerate(engines):
            if e.params != params:
                raise ValueError(f"engines[{r}]: other contact parameters than engines[0] "
                                 f"(one replica engine has one set)")
        out = cls([e.state for e in engines], params, contacts=[e.contacts for e in engines],
                  **kw)
        for r, e in enumerate(engines):
            if getattr(e, "_needs_setup", False):
                out.state_changed(r)
        return out

    # ------------------------------------------------------------ layout
    def _layout(self, lists):
        """(Re)build every device array from the host states and lists."""
        cuda = self.cuda
        sts = self.states_
        p = self.params
        R = self.R
        sizes = np.array([st.n for st in sts], np.int64)
        self.roff = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        N = int(self.roff[-1])
        self.N = N
        K = max([self.K] + [h.nbr.shape[0] for h in lists])
        self.K = K
        cat = {k: np.concatenate([getattr(st, k) for st in sts]) for k in _DYNAMIC}
        rad = np.concatenate([st.radius for st in sts])
        inv_m = np.concatenate([st.inv_mass for st in sts])
        inv_I = np.concatenate([st.inv_inertia for st in sts])
        kind = np.concatenate([st.kind for st in sts])
        mass = np.concatenate([st.mass for st in sts])
        gf = np.where(kind == GRAIN, -p.g * mass, 0.0)
        rep = np.repeat(np.arange(R, dtype=np.int32), sizes)
        box = np.array([st.box for st in sts], np.float64)
        grid = np.zeros((R, 4))
        ngrid = np.zeros((R, 2), np.int32)
        ncell = np.zeros(R, np.int64)
        for r, st in enumerate(sts):
            xlo, xhi, zlo, zhi = st.box
            cell = 2.0 * float(st.radius.max()) + p.skin
            ncx, ncz = nb.cell_grid(xlo, xhi, zlo, zhi, cell)
            grid[r] = (xlo, zlo, (xhi - xlo) / ncx, (zhi - zlo) / ncz)
            ngrid[r] = (ncx, ncz)
            ncell[r] = ncx * ncz
        coff = np.concatenate([[0], np.cumsum(ncell)]).astype(np.int64)
        self.NC = int(coff[-1])
        nnb = np.concatenate([h.nnb for h in lists]).astype(np.int32)
        nbr = np.zeros((K, N), np.int32)
        sx = np.zeros((K, N))
        sz = np.zeros((K, N))
        for r, h in enumerate(lists):
            a, b = self.roff[r], self.roff[r + 1]
            k = h.nbr.shape[0]
            nbr[:k, a:b] = h.nbr + a
            sx[:k, a:b] = h.sx
            sz[:k, a:b] = h.sz
        x0 = np.concatenate([h.x0 for h in lists])
        z0 = np.concatenate([h.z0 for h in lists])
        prm = np.zeros(ks.N_PRM)
        prm[ks.P_KN], prm[ks.P_KT], prm[ks.P_GN], prm[ks.P_GT] = p.kn, p.kt_, p.gamma_n, p.gamma_t_
        prm[ks.P_MU], prm[ks.P_DT], prm[ks.P_HALFSKIN], prm[ks.P_OVMAX] = (
            p.mu, p.dt, 0.5 * p.skin, p.overlap_max)
        steps = np.array([st.step for st in sts], np.int64)
        to = cuda.to_device
        d = {k: to(v) for k, v in cat.items()}
        self.d = d
        d.update(rad=to(rad), inv_m=to(inv_m), inv_I=to(inv_I), gf=to(gf),
                 frozen=to((kind != GRAIN).astype(np.int8)), rep=to(rep), roff=to(self.roff),
                 box=to(box), grid=to(grid), ngrid=to(ngrid), coff=to(coff),
                 ccount=to(np.zeros(self.NC, np.int32)),
                 cslot=to(np.zeros(self.NC * self.C, np.int32)),
                 nnb=to(nnb), nbr=to(nbr), sx=to(sx), sz=to(sz),
                 tnbr=to(np.zeros((K, N), np.int32)), tsx=to(np.zeros((K, N))),
                 tsz=to(np.zeros((K, N))), x0=to(x0), z0=to(z0), prm=to(prm),
                 steps=to(np.stack([steps, steps])), target=to(steps.copy()),
                 status=to(np.zeros(R, np.int32)), info=to(np.full(R, _BIG, np.int64)),
                 need=to(np.zeros((2, R), np.int32)), sel=to(np.zeros(R, np.int32)),
                 zexit=to(self.zexit), exits=to(self._exits.copy()),
                 grow=to(np.zeros(2, np.int64)))
        rs = (K, N) if self.record_pairs else (1, 1)
        d.update(rfx=to(np.zeros(rs)), rfz=to(np.zeros(rs)), rov=to(np.full(rs, -1.0)))
        self._p = 0
        self._steps = steps
        self._stale[:] = False
        self._out[:] = False
        self._scan_ok[:] = False
        self._scan_dev = None

    def _grid(self, n):
        return max(1, (n + self.block - 1) // self.block), self.block

    # ------------------------------------------------------- host <-> device
    def _fetch(self, r):
        """Bring replica r's dynamic arrays to its host State if they are stale (its
        slices only: the protocol asks for a few replicas' states per check, those
        that put grains back or end an avalanche; :meth:`_fetch_all` brings all)."""
        if not self._stale[r]:
            return
        a, b = int(self.roff[r]), int(self.roff[r + 1])
        st = self.states_[r]
        for k in _DYNAMIC:
            setattr(st, k, self.d[k][a:b].copy_to_host())
        self._stale[r] = False

    def _fetch_all(self):
        """Bring every stale replica's arrays to the host, in one copy per array."""
        stale = np.flatnonzero(self._stale)
        if stale.size <= 1:
            for q in stale:
                self._fetch(q)
            return
        full = {k: self.d[k].copy_to_host() for k in _DYNAMIC}
        for q in stale:
            a, b = int(self.roff[q]), int(self.roff[q + 1])
            st = self.states_[q]
            for k in _DYNAMIC:
                setattr(st, k, full[k][a:b].copy())
        self._stale[:] = False

    def _push(self):
        """Upload the host states handed out since the last run (they may have been
        edited in place, as the protocol does): each one's slices, or one copy per
        array when more than a quarter of the replicas are out."""
        out = np.flatnonzero(self._out)
        for r in out:
            if self.states_[r].n != int(self.roff[r + 1] - self.roff[r]):
                raise ValueError(f"replica {r}: the number of particles changed: use remove()")
        if out.size > 1 and 4 * out.size > self.R:
            self._fetch_all()
            for k in _DYNAMIC:
                self.d[k].copy_to_device(np.concatenate([getattr(st, k) for st in self.states_]))
            self._out[:] = False
            return
        for r in out:
            a, b = int(self.roff[r]), int(self.roff[r + 1])
            st = self.states_[r]
            for k in _DYNAMIC:
                self.d[k][a:b].copy_to_device(np.ascontiguousarray(getattr(st, k)))
            self._out[r] = False

    def state(self, r):
        """Replica r's :class:`State` (its current arrays; edits are uploaded before the
        next run)."""
        self._fetch(r)
        self._out[r] = True
        self._scan_ok[r] = False
        return self.states_[r]

    @property
    def states(self):
        self._fetch_all()  # one copy per array for all of them
        return [self.state(r) for r in range(self.R)]

    def _host_lists(self):
        """Every replica's list as host arrays (for a re-layout)."""
        nnb = self.d["nnb"].copy_to_host()
        nbr = self.d["nbr"].copy_to_host()
        sx = self.d["sx"].copy_to_host()
        sz = self.d["sz"].copy_to_host()
        x0 = self.d["x0"].copy_to_host()
        z0 = self.d["z0"].copy_to_host()
        out = []
        for r in range(self.R):
            a, b = int(self.roff[r]), int(self.roff[r + 1])
            out.append(_HostList(nnb[a:b].copy(), nbr[:, a:b] - a, sx[:, a:b].copy(),
                                 sz[:, a:b].copy(), x0[a:b].copy(), z0[a:b].copy()))
        return out

    def _rows(self, name, r):
        """Replica r's columns of a (K, N) device array, one contiguous copy per row."""
        a, b = int(self.roff[r]), int(self.roff[r + 1])
        arr = self.d[name]
        return np.stack([arr[k, a:b].copy_to_host() for k in range(arr.shape[0])])

    def _host_list(self, r):
        """Replica r's list as host arrays, without copying the other replicas'."""
        a, b = int(self.roff[r]), int(self.roff[r + 1])
        return _HostList(self.d["nnb"][a:b].copy_to_host(), self._rows("nbr", r) - a,
                         self._rows("sx", r), self._rows("sz", r),
                         self.d["x0"][a:b].copy_to_host(), self.d["z0"][a:b].copy_to_host())

    def _sync_all(self):
        self._push()
        self._fetch_all()
        self._exits = self.d["exits"].copy_to_host()

    # ------------------------------------------------------------ kernels
    def _launch_build(self, p, mode):
        d = self.d
        g = self._grid(self.N)
        self.kr.k_bin[g](p, mode, d["x"], d["z"], d["rep"], d["steps"], d["target"], d["status"],
                         d["sel"], d["need"], d["grid"], d["ngrid"], d["coff"], d["ccount"],
                         d["cslot"], d["grow"])
        self.kr.k_build[g](p, mode, d["x"], d["z"], d["rad"], d["frozen"], d["rep"], d["steps"],
                           d["target"], d["status"], d["sel"], d["need"], d["grid"], d["ngrid"],
                           d["coff"], d["ccount"], d["cslot"], float(self.params.skin),
                           d["nnb"], d["nbr"], d["sx"], d["sz"], d["tnbr"], d["tsx"], d["tsz"],
                           d["x0"], d["z0"], d["grow"])

    def _launch_forces(self, p, mode, update):
        d = self.d
        g = self._grid(max(self.N, self.R))
        self.kr.k_forces[g](p, mode, update, d["x"], d["z"], d["vx"], d["vz"], d["omega"],
                            d["fx"], d["fz"], d["torque"], d["rad"], d["inv_m"], d["gf"],
                            d["rep"], d["steps"], d["target"], d["status"], d["info"], d["sel"],
                            d["need"], d["grid"], d["ngrid"], d["coff"], d["ccount"], d["nnb"], d["nbr"], d["sx"],
                            d["sz"], d["prm"], 1 if self.record_pairs else 0, d["rfx"],
                            d["rfz"], d["rov"])

    def _iterate(self):
        d = self.d
        p = self._p
        self._launch_build(p, self.kr.MODE_LOOP)
        self._launch_forces(p, self.kr.MODE_LOOP, 1.0)
        self.kr.k_finish[self._grid(self.N)](
            p, d["x"], d["z"], d["vx"], d["vz"], d["omega"], d["fx"], d["fz"], d["torque"],
            d["inv_m"], d["inv_I"], d["x0"], d["z0"], d["rep"], d["roff"], d["steps"],
            d["target"], d["status"], d["info"], d["need"], d["box"], d["zexit"], d["exits"],
            d["prm"])
        self._p = 1 - p

    def _rebuild_and_setup(self, sel):
        """Rebuild the lists (carrying history) of the selected replicas and evaluate
        their forces without advancing the history (the CPU engine's setup call)."""
        self._push()
        d = self.d
        p = self._p
        R = self.R
        while True:
            need = np.zeros((2, R), np.int32)
            need[p] = sel
            d["need"].copy_to_device(need)
            d["sel"].copy_to_device(sel.astype(np.int32))
            self._launch_build(p, self.kr.MODE_SELECT)
            status = d["status"].copy_to_host()
            over = sel & ((status == self.kr.CELL_OVERFLOW) | (status == self.kr.NB_OVERFLOW))
            if not over.any():
                break
            self._grow(over, status)
        self._launch_forces(p, self.kr.MODE_SELECT, 0.0)
        d["need"].copy_to_device(np.zeros((2, R), np.int32))
        d["sel"].copy_to_device(np.zeros(R, np.int32))
        self._check_errors(d["status"].copy_to_host())
        self._stale |= sel
        self._scan_ok &= ~sel
        self.rebuilds += 1

    def _grow(self, over, status):
        """Grow the cell and/or neighbour capacity after an overflow; clear those
        replicas' status (their rebuild is then redone)."""
        cuda = self.cuda
        d = self.d
        grow = d["grow"].copy_to_host()
        if np.any(over & (status == self.kr.CELL_OVERFLOW)):
            self.C = max(self.C + 1, int(grow[0]) + 2)
            d["cslot"] = cuda.to_device(np.zeros(self.NC * self.C, np.int32))
        d["ccount"] = cuda.to_device(np.zeros(self.NC, np.int32))
        if np.any(over & (status == self.kr.NB_OVERFLOW)):
            K = max(self.K + 1, int(math.ceil(1.25 * int(grow[1]))) + 2)
            for name, dt in (("nbr", np.int32), ("sx", np.float64), ("sz", np.float64)):
                old = d[name].copy_to_host()
                new = np.zeros((K, self.N), dt)
                new[:self.K] = old
                d[name] = cuda.to_device(new)
            for name, dt in (("tnbr", np.int32), ("tsx", np.float64), ("tsz", np.float64)):
                d[name] = cuda.to_device(np.zeros((K, self.N), dt))
            if self.record_pairs:
                for name in ("rfx", "rfz", "rov"):
                    d[name] = cuda.to_device(np.zeros((K, self.N)))
            self.K = K
        status = status.copy()
        status[over] = self.kr.OK
        d["status"].copy_to_device(status)
        d["grow"].copy_to_device(np.zeros(2, np.int64))

    def _check_errors(self, status):
        kr = self.kr
        bad = np.flatnonzero((status == kr.BAD_POSITION) | (status == kr.BAD_OVERLAP))
        if not bad.size:
            return
        r = int(bad[0])
        info = self.d["info"].copy_to_host()
        self._steps = self.d["steps"][self._p].copy_to_host()
        self._stale[:] = True
        self._scan_ok[:] = False
        self._set_clocks()
        i = int(info[r] - self.roff[r])
        st = self.state(r)
        # the error stays until the replica is replaced or the engine rebuilt
        if status[r] == kr.BAD_POSITION:
            raise SimulationError(
                f"replica {r}, step {st.step + 1}: grain {int(st.pid[i])} is "
                f"{'not finite' if not np.isfinite(st.x[i] + st.z[i]) else 'outside the box'} "
                f"at x = {st.x[i]:.6g} d, z = {st.z[i]:.6g} d (box {st.box})")
        raise SimulationError(
            f"replica {r}, step {st.step}: an overlap at particle {int(st.pid[i])} exceeds "
            f"overlap_max = {self.params.overlap_max:g} d")

    def _set_clocks(self):
        for r, st in enumerate(self.states_):
            st.step = int(self._steps[r])
            clock = st.meta["clock"]
            st.time = clock["time"] + (st.step - clock["step"]) * clock["dt"]

    # --------------------------------------------------------------- run
    def run(self, nsteps, replicas=None):
        """Advance the chosen replicas (all by default) ``nsteps`` steps together.

        Raises :class:`SimulationError` naming the replica on a failure (a grain
        outside its box or not finite, an overlap above ``overlap_max``)."""
        nsteps = int(nsteps)
        if nsteps <= 0:
            return self
        d = self.d
        kr = self.kr
        self._push()
        sel = np.zeros(self.R, bool)
        sel[np.arange(self.R) if replicas is None else np.asarray(replicas, np.int64)] = True
        target = self._steps + np.where(sel, nsteps, 0)
        d["target"].copy_to_device(target)
        d["need"].copy_to_device(np.zeros((2, self.R), np.int32))
        d["info"].copy_to_device(np.full(self.R, _BIG, np.int64))
        p = self._p
        kr.k_start[self._grid(self.N)](
            p, d["x"], d["z"], d["vx"], d["vz"], d["omega"], d["fx"], d["fz"], d["torque"],
            d["inv_m"], d["inv_I"], d["x0"], d["z0"], d["rep"], d["steps"], d["target"],
            d["status"], d["info"], d["need"], d["box"], d["zexit"], d["exits"], d["prm"])
        remaining = nsteps
        while True:
            for _ in range(min(remaining, self.check_every)):
                self._iterate()
            steps = d["steps"][self._p].copy_to_host()
            status = d["status"].copy_to_host()
            self._exits = d["exits"].copy_to_host()
            self._steps = steps
            self._check_errors(status)
            over = (status == kr.CELL_OVERFLOW) | (status == kr.NB_OVERFLOW)
            if over.any():
                self._grow(over, status)
                need = d["need"].copy_to_host()
                need[self._p, over] = 1
                d["need"].copy_to_device(need)
            remaining = int(np.max(target - steps))
            if remaining <= 0:
                break
        self._steps = steps
        self._stale |= sel
        self._scan_ok &= ~sel
        self._set_clocks()
        return self

    # ------------------------------------------------------------ queries
    @property
    def exits(self):
        """Grains counted crossing z = zexit downward, per replica (R,), as of the last
        host check."""
        return self._exits.copy()

    @property
    def n_grains(self):
        return np.array([st.n_grains for st in self.states_])

    def pair_forces(self, r):
        """Replica r's per-pair results of its last force evaluation, as
        :meth:`hopperjam.engines.cpu.Engine.pair_forces`: (i, j, fx, fz, overlap), the force
        on i by j, for each touching pair once (i < j, local indices)."""
        if not self.record_pairs:
            raise RuntimeError("pair_forces needs record_pairs=True")
        a, b = int(self.roff[r]), int(self.roff[r + 1])
        nnb = self.d["nnb"][a:b].copy_to_host()
        K = self.K
        nbr = self._rows("nbr", r) - a
        rfx, rfz, rov = self._rows("rfx", r), self._rows("rfz", r), self._rows("rov", r)
        slot, i = np.nonzero(np.arange(K)[:, None] < nnb[None, :])
        j = nbr[slot, i]
        sel = (i < j) & (rov[slot, i] > 0)
        i, j, slot = i[sel], j[sel], slot[sel]
        return (i.astype(np.int32), j.astype(np.int32), rfx[slot, i], rfz[slot, i],
                rov[slot, i])

    def discharge_scan(self, r, exit_below, remove_below, regions):
        """Replica r's answer to the discharge protocol's per-check question, computed on
        the device without downloading its state: (pids (n,), x (n,) [d]) of its grains
        below ``exit_below``, the number below ``remove_below`` [d], and the largest v^2
        [(d/tau)^2] in each rest region ``regions`` [(left, right, height), d] (0 where
        empty), the fields of the :class:`~hopperjam.protocol.discharge.Scan` that
        :func:`hopperjam.protocol.discharge.scan_state` computes from a state.

        The first call of a replica registers its question. A call for a replica whose
        state changed since its last answer (a run, an upload, a state handed out)
        scans every such registered replica at once: two small kernels and two
        downloads of a few numbers per replica for all of them."""
        spec = (float(exit_below), float(remove_below),
                tuple((float(a), float(b), float(h)) for a, b, h in regions))
        if self._scan_spec[r] != spec:
            self._scan_spec[r] = spec
            self._scan_ok[r] = False
            self._scan_dev = None
        if not self._scan_ok[r]:
            self._scan()
        si, sf = self._scan_host
        nomax = self._scan_dev["nomax"]
        n = int(si[r, 0])
        idx = si[r, 2:2 + n]
        no = len(spec[2])
        return (self.states_[r].pid[idx], sf[r, nomax:nomax + n].copy(), int(si[r, 1]),
                sf[r, :no].copy())

    def _scan(self):
        """Scan every registered replica whose answer is out of date (see
        :meth:`discharge_scan`); grows the room for exits when it overflows."""
        kr = self.kr
        reg = np.array([sp is not None for sp in self._scan_spec])
        son = reg & ~self._scan_ok
        self._push()
        while True:
            if self._scan_dev is None:  # new buffers: every registered replica again
                self._scan_buffers()
                son = reg.copy()
            sd = self._scan_dev
            d = self.d
            sd["son"].copy_to_device(son.astype(np.int8))
            kr.k_scan_reset[self._grid(self.R)](sd["son"], sd["si"], sd["sf"], sd["nomax"])
            kr.k_scan[self._grid(self.N)](d["x"], d["z"], d["vx"], d["vz"], d["frozen"],
                                          d["rep"], d["roff"], sd["son"], sd["zb"], sd["zg"],
                                          sd["nor"], sd["oreg"], sd["si"], sd["sf"], sd["nomax"])
            si = sd["si"].copy_to_host()
            sf = sd["sf"].copy_to_host()
            need = int(si[son, 0].max()) if son.any() else 0
            if need <= self._scan_cap:
                break
            self._scan_cap = max(2 * self._scan_cap, need)
            self._scan_dev = None
        hi, hf = self._scan_host
        hi[son] = si[son]
        hf[son] = sf[son]
        self._scan_ok |= son

    def _scan_buffers(self):
        """The scan's device arrays from the registered questions (the exit lines, the
        rest regions, room for ``_scan_cap`` exits per replica) and their host copies;
        every answer is then out of date."""
        to = self.cuda.to_device
        nomax = max(1, max(len(sp[2]) for sp in self._scan_spec if sp is not None))
        zb = np.zeros(self.R)
        zg = np.zeros(self.R)
        nor = np.zeros(self.R, np.int32)
        oreg = np.zeros((self.R, nomax, 3))
        for q, sp in enumerate(self._scan_spec):
            if sp is not None:
                zb[q], zg[q], nor[q] = sp[0], sp[1], len(sp[2])
                if sp[2]:
                    oreg[q, :len(sp[2])] = sp[2]
        shape_i, shape_f = (self.R, 2 + self._scan_cap), (self.R, nomax + self._scan_cap)
        self._scan_dev = dict(zb=to(zb), zg=to(zg), nor=to(nor), oreg=to(oreg),
                              son=to(np.zeros(self.R, np.int8)),
                              si=to(np.zeros(shape_i, np.int32)), sf=to(np.zeros(shape_f)),
                              nomax=nomax)
        self._scan_host = (np.zeros(shape_i, np.int32), np.zeros(shape_f))
        self._scan_ok[:] = False

    def contact_counts(self, r):
        """Replica r's touching contacts per particle (n,), from its last force
        evaluation: as :func:`hopperjam.protocol.discharge.contact_counts` gives from
        :meth:`pair_forces`, counted on the device (one download of n integers)."""
        if not self.record_pairs:
            raise RuntimeError("contact_counts needs record_pairs=True")
        a, b = int(self.roff[r]), int(self.roff[r + 1])
        out = self.cuda.device_array(b - a, np.int32)
        self.kr.k_contact_count[self._grid(b - a)](a, self.d["nnb"], self.d["rov"], out)
        return out.copy_to_host().astype(np.int64)

    def contacts(self, r):
        """Replica r's list as the CPU engine's half list (for checkpoints)."""
        return self._host_list(r).to_contacts(self.states_[r].n)

    # ---------------------------------------------------------- mutations
    def remove(self, r, mask):
        """Delete replica r's particles where ``mask`` is true, keeping the history of
        the contacts between those that stay (as :meth:`Engine.remove`)."""
        self._sync_all()
        lists = self._host_lists()
        keep = ~np.asarray(mask, bool)
        lists[r] = lists[r].remove(keep)
        self.states_[r].remove(mask)
        self._relayout(lists, r)

    def replace(self, r, state: State):
        """Put a new system into replica r (e.g. the next point of a study)."""
        bound = dt_bound(self.params, state)
        if self.params.dt > bound:
            raise ValueError(f"replica {r}: dt above the stability bound {bound:.3g} tau")
        state.meta["clock"] = {"step": int(state.step), "time": float(state.time),
                               "dt": float(self.params.dt)}
        self._sync_all()
        lists = self._host_lists()
        lists[r] = _HostList.empty(state, self.K)
        self.states_[r] = state
        self._exits[r] = 0
        self._relayout(lists, r)

    def state_changed(self, r):
        """Call after moving replica r's particles from outside the engine: rebuild its
        list (carrying the history) and evaluate its forces again (setup call)."""
        sel = np.zeros(self.R, bool)
        sel[r] = True
        self._rebuild_and_setup(sel)

    def _relayout(self, lists, r):
        self._layout(lists)
        sel = np.zeros(self.R, bool)
        sel[r] = True
        self._rebuild_and_setup(sel)

    def view(self, r):
        return ReplicaView(self, r)

    def memory_bytes(self):
        """Bytes of the device arrays."""
        return int(sum(a.nbytes for a in self.d.values()))


class ReplicaView:
    """Replica ``r`` of a :class:`ReplicaEngine` through the CPU engine's interface
    (``state``, ``params``, ``run``, ``remove``, ``pair_forces``, ``state_changed``,
    ``contacts``, ``threads``, ``rebuilds``): what the discharge protocol and the
    checkpoints use. ``run`` steps this replica only."""

    threads = 1

    def __init__(self, engine: ReplicaEngine, r: int):
        self.engine = engine
        self.r = int(r)
        self._needs_setup = False

    @property
    def state(self):
        return self.engine.state(self.r)

    @property
    def params(self):
        return self.engine.params

    @property
    def step(self):
        """This replica's step, without downloading its state."""
        return self.engine.states_[self.r].step

    @property
    def time(self):
        """This replica's time [tau], without downloading its state."""
        return self.engine.states_[self.r].time

    def contact_counts(self):
        """:meth:`ReplicaEngine.contact_counts` of this replica."""
        return self.engine.contact_counts(self.r)

    def discharge_scan(self, exit_below, remove_below, regions):
        """:meth:`ReplicaEngine.discharge_scan` of this replica."""
        return self.engine.discharge_scan(self.r, exit_below, remove_below, regions)

    @property
    def rebuilds(self):
        return self.engine.rebuilds

    @property
    def contacts(self):
        return self.engine.contacts(self.r)

    def run(self, nsteps):
        self.engine.run(nsteps, replicas=[self.r])
        return self

    def remove(self, mask):
        self.engine.remove(self.r, mask)

    def pair_forces(self):
        return self.engine.pair_forces(self.r)

    def state_changed(self):
        self.engine.state_changed(self.r)
