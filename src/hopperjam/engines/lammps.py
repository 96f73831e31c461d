"""LAMMPS as a second engine: the same hopper, stepped by LAMMPS in-process.

:class:`LammpsEngine` implements :class:`hopperjam.engines.base.EngineInterface`
with LAMMPS' Python module (``pip install hopperjam[lammps]``). Units: d, m,
tau = sqrt(d/g) (LAMMPS ``units lj`` with d = m = g = 1).

The model is the one of :mod:`hopperjam.lammps_ref` (and of the shared benchmark
deck): ``atom_style sphere``, ``dimension 2``, ``boundary f f p``,
``pair_style gran/hooke/history kn kt gamma_n gamma_t mu 1`` (our
:class:`~hopperjam.engines.cpu.ContactParams`), ``fix nve/sphere`` on the grains only
(``disc`` for I = m r^2 / 2), ``fix gravity``, ``fix enforce2d``, and ``fix freeze``
on the wall and plug particles (types 2 and 3), which are not integrated, so a
grain-frozen contact has m_eff = m_grain as in our engine. The particles go to
LAMMPS through a data file with the density back-computed from our mass as a
sphere (:func:`hopperjam.io.lammps_data.write_data`), so LAMMPS gets the masses of
the State. LAMMPS atom id = pid + :func:`~hopperjam.io.lammps_data.lammps_id_offset`.

Keeping ``state`` in sync (the engine contract, see :mod:`hopperjam.engines.base`):

* after every :meth:`LammpsEngine.run`, x, v, omega, f and torque of all atoms are
  gathered from LAMMPS (``gather_atoms_concat``, all ranks) into ``state``, whose
  arrays stay in ascending pid order;
* before a run, ``state.x, z, vx, vz, omega`` are compared with what was last
  gathered; the particles the protocol changed are scattered back
  (``scatter_atoms_subset``; under MPI followed by ``displace_atoms all move 0 0 0``,
  which migrates atoms that moved far to their new rank) and that run starts with
  LAMMPS' setup (``run N``: neighbour lists and forces rebuilt, as after any change
  between runs); a run with nothing changed continues exactly (``run N pre no``),
  so a run cut into pieces equals an uncut one bit for bit.

Differences from the numba engine, all documented here:

* forces on frozen particles are 0 in ``state.fx, fz, torque`` (``fix freeze``
  zeroes them); ours holds the contact forces on them. Only grain forces agree.
* after the protocol puts grains back at the top, LAMMPS recomputes all forces
  at the setup (with the current velocities v(n+1) instead of the half-step
  velocities of the last step, and with gravity on the moved grains), while our
  engine keeps the last step's forces (and the zeroed forces of the moved
  grains). This changes the trajectory at round-off level at each reinsertion.
* :meth:`LammpsEngine.pair_forces` comes from ``compute pair/local`` (normal part,
  ``fx fy``, plus tangential part ``p1 p2``) and ``compute property/local patom1
  patom2``. LAMMPS evaluates it with ``pair->single()`` at the current positions,
  velocities and stored shear history: equal (to round-off) to the force of the
  last evaluation right after a setup (``run 0``, or a first run), but after a
  normal step its damping part uses v(n+1) where the step used v(n+1/2). The
  touching pairs and their overlaps (what the protocol uses) are exact.
* overlaps above ``params.overlap_max`` and positions that are not finite are
  checked at the end of each :meth:`run` call (ours checks every step); a grain
  leaving the box is LAMMPS' "Lost atoms" error. Both raise SimulationError.

Checkpoints (:mod:`hopperjam.checkpoint`) hold the State (forces included) plus
LAMMPS' ``write_restart`` file, which carries the contact (shear) history
(``fix NEIGH_HISTORY``). A restored engine does LAMMPS' setup (``run 0``: lists,
ghost atoms), puts the saved forces and torques of the last step back and goes on
with ``run N pre no``; the saved engine does the same setup right after writing the
restart, so on one rank the continued run is bit-identical to the uninterrupted one
(tested). If the saved engine had a setup pending (the protocol
had just moved grains), the restored one does that setup too. Under MPI the
continuation has not been checked bit for bit.
"""
from __future__ import annotations

import ctypes
import os
import re
import struct
import tempfile

import numpy as np

from .cpu import ContactParams, SimulationError, check_params
from ..io.lammps_data import lammps_id_offset
from ..lammps_ref import (_inertia_keyword, _local_array, lammps_from_state, model_commands,
                          new_lammps)
from ..state import State
from .mpi import world as _mpi_world

#: per-contact computes (see :meth:`LammpsEngine.pair_forces`)
LOCAL_COMPUTES = ("compute hjpl all pair/local dist fx fy p1 p2",
                  "compute hjpa all property/local patom1 patom2")

#: scatter_atoms_subset needs LAMMPS' atom map (id -> local index)
ATOM_MAP = "atom_modify map yes"

_SYNCED = ("x", "z", "vx", "vz", "omega")

_HISTORY_ID = re.compile(rb"NEIGH_HISTORY_HH(\d+)\x00")
_DUMMY = "NEIGH_HISTORY_HH_DUMMY"


def _next_pair_instance(threads=1) -> int:
    """The number LAMMPS will give the next pair style made in this process."""
    lmp = new_lammps(threads)
    try:
        lmp.commands_list(["units lj", "dimension 2", "atom_style sphere",
                           "region hjbox block 0 1 0 1 -0.5 0.5", "create_box 1 hjbox",
                           "pair_style gran/hooke/history 1.0 NULL 0.0 NULL 0.5 1"])
        dummy = [f for f in lmp.available_ids("fix") if f.startswith(_DUMMY)]
    finally:
        lmp.close()
    if len(dummy) != 1:
        raise RuntimeError("LammpsEngine: cannot find the pair style's history fix")
    return int(dummy[0][len(_DUMMY):]) + 1


def _retarget_history(blob: bytes, old: int, new: int) -> bytes:
    """Rename the history fix ``NEIGH_HISTORY_HH<old>`` to ``..HH<new>`` in a restart
    file (each occurrence is an int32 length, counting the NUL, then the string)."""
    def entry(k):
        name = f"NEIGH_HISTORY_HH{k}".encode() + b"\x00"
        return struct.pack("<i", len(name)) + name
    return blob.replace(entry(old), entry(new))


class LammpsEngine:
    """A :class:`~hopperjam.state.State` stepped by LAMMPS (``kind = "lammps"``).

    ``state``: the particles (its arrays are put in ascending pid order and then
    kept in sync, see the module docstring); ``params``: the contact law
    (:class:`~hopperjam.engines.cpu.ContactParams`); ``threads``: OpenMP threads per MPI
    rank (``-sf omp -pk omp K`` when > 1). Under ``mpirun -np N`` every rank makes
    its own LammpsEngine on the same state (the LAMMPS instance spans the ranks)
    and gets the same gathered data back.
    """

    kind = "lammps"

    def __init__(self, state: State, params: ContactParams = ContactParams(), threads=1,
                 *, _restart: bytes | None = None, _restart_setup: bool = True):
        check_params(params, state)
        order = np.argsort(state.pid, kind="stable")
        if not np.array_equal(order, np.arange(state.n)):
            state.permute(order)
        self.state = state
        self.params = params
        self.threads = int(threads) if threads else 1
        self.world = _mpi_world()
        clock = state.meta.get("clock")
        if not clock or clock.get("dt") != params.dt:
            state.meta["clock"] = {"step": int(state.step), "time": float(state.time),
                                   "dt": float(params.dt)}
        self._off = lammps_id_offset(state)
        self._box = tuple(state.box)
        self._pairs = None
        self.setups = 0
        if _restart is None:
            self.lmp = lammps_from_state(state, params, threads=self.threads,
                                         pre_commands=[ATOM_MAP],
                                         extra_commands=list(LOCAL_COMPUTES)
                                         + [f"reset_timestep {int(state.step)}"])
        else:
            self.lmp = self._from_restart(_restart)
        self._needs_setup = True
        natoms = int(self.lmp.get_natoms())
        if natoms != state.n:
            self.close()
            raise RuntimeError(f"LAMMPS holds {natoms} atoms, the state {state.n}")
        self._snapshot()
        if _restart is not None and not _restart_setup:
            self._setup_keeping_forces()

    def _setup_keeping_forces(self):
        """LAMMPS' setup (``run 0``: atoms sorted, neighbour lists and ghosts built),
        then the forces and torques of the last step (``state``'s) put back, so that the
        next run goes on with ``pre no`` as if no setup had happened, but from lists
        and an atom order that depend only on the current positions and atom order.

        Done after a restart, and by the saved engine itself after writing the restart
        (:meth:`restart_bytes`): both then continue from the same setup, bit for bit.
        Without the second, the uninterrupted engine kept the atom order of its last
        sort (step 0, or a multiple of LAMMPS' sort interval) and lists from its last
        rebuild, while the restored one sorted and built them at the checkpoint's
        step; the force sums then ran in another order wherever a grain had changed
        sort bin in between (seen as 1e-18 differences within 10 steps)."""
        st = self.state
        saved = (st.fx.copy(), st.fz.copy(), st.torque.copy())
        self._command("run 0 post no")
        n = st.n
        ids = (ctypes.c_int * n)(*self._ids().tolist())
        zeros = np.zeros(n)
        for name, cols in (("f", (saved[0], saved[1], zeros)),
                           ("torque", (zeros, zeros, saved[2]))):
            a = np.ascontiguousarray(np.column_stack(cols), dtype=np.float64).ravel()
            self.lmp.scatter_atoms_subset(name, 1, 3, n, ids, (ctypes.c_double * (3 * n))(*a.tolist()))
        st.fx[:], st.fz[:], st.torque[:] = saved
        self._needs_setup = False
        self._pairs = None

    # ------------------------------------------------------------ helpers
    def close(self):
        """Free the LAMMPS instance (collective under MPI)."""
        if getattr(self, "lmp", None) is not None:
            self.lmp.close()
            self.lmp = None

    def __del__(self):  # pragma: no cover - best effort
        try:
            if self.world.size == 1:
                self.close()
        except Exception:
            pass

    def _snapshot(self):
        self._last = {k: getattr(self.state, k).copy() for k in _SYNCED}
        self._props = (self.state.radius.copy(), self.state.mass.copy())

    def _ids(self, idx=None):
        p = self.state.pid if idx is None else self.state.pid[idx]
        return p + self._off

    def _gather(self):
        """Copy x, v, omega, f, torque of every atom from LAMMPS into ``state``."""
        lmp = self.lmp
        st = self.state
        ids = np.ctypeslib.as_array(lmp.gather_atoms_concat("id", 0, 1)).astype(np.int64)
        order = np.argsort(ids)
        if not np.array_equal(ids[order], self._ids()):
            raise RuntimeError("LAMMPS atom ids differ from the state's pids")

        def get(name):
            a = np.ctypeslib.as_array(lmp.gather_atoms_concat(name, 1, 3))
            return a.reshape(-1, 3)[order]

        x, v, om, f, tq = (get(k) for k in ("x", "v", "omega", "f", "torque"))
        st.x[:], st.z[:] = x[:, 0], x[:, 1]
        st.vx[:], st.vz[:] = v[:, 0], v[:, 1]
        st.omega[:] = om[:, 2]
        st.fx[:], st.fz[:] = f[:, 0], f[:, 1]
        st.torque[:] = tq[:, 2]
        self._snapshot()

    def _scatter(self, idx):
        """Send x, v, omega of the particles ``idx`` to LAMMPS."""
        st = self.state
        n = int(idx.size)
        if n == 0:
            return
        ids = (ctypes.c_int * n)(*self._ids(idx).tolist())
        zeros = np.zeros(n)
        for name, cols in (("x", (st.x[idx], st.z[idx], zeros)),
                           ("v", (st.vx[idx], st.vz[idx], zeros)),
                           ("omega", (zeros, zeros, st.omega[idx]))):
            a = np.ascontiguousarray(np.column_stack(cols), dtype=np.float64).ravel()
            data = (ctypes.c_double * (3 * n))(*a.tolist())
            self.lmp.scatter_atoms_subset(name, 1, 3, n, ids, data)
        if self.world.size > 1:
            self.lmp.command("displace_atoms all move 0 0 0")  # migrate far moves
        self._needs_setup = True
        self._pairs = None

    def _check_shape(self):
        st = self.state
        if st.x.shape[0] != self._last["x"].shape[0]:
            raise ValueError("the number of particles changed: use LammpsEngine.remove()")

    def _sync(self):
        """Push the protocol's in-place changes of x, z, vx, vz, omega to LAMMPS."""
        self._check_shape()
        st = self.state
        changed = np.zeros(st.n, bool)
        for k in _SYNCED:
            changed |= getattr(st, k) != self._last[k]
        idx = np.flatnonzero(changed)
        self._scatter(idx)
        if idx.size:
            self._snapshot()

    def _command(self, cmd):
        try:
            self.lmp.command(cmd)
        except Exception as e:  # LAMMPS errors come as plain exceptions
            raise SimulationError(f"step {self.state.step}: LAMMPS: "
                                  f"{' '.join(str(e).split())}") from None

    # ----------------------------------------------------------- interface
    def run(self, nsteps):
        """Advance ``nsteps`` steps (``run N``, with LAMMPS' setup only after a change)."""
        n = int(nsteps)
        if n < 0:
            raise ValueError(f"nsteps = {n}: must be >= 0")
        self._sync()
        if n == 0 and not self._needs_setup:
            return self
        pre = "" if self._needs_setup else " pre no"
        self._command(f"run {n}{pre} post no")
        if self._needs_setup:
            self.setups += 1
        self._needs_setup = False
        self._pairs = None
        self._gather()
        st = self.state
        st.step += n
        clock = st.meta["clock"]
        st.time = clock["time"] + (st.step - clock["step"]) * clock["dt"]
        self._check()
        return self

    def _check(self):
        st = self.state
        bad = ~np.isfinite(st.x + st.z)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise SimulationError(f"step {st.step}: grain {int(st.pid[i])} is not finite")
        i, j, _, _, ov = self.pair_forces()
        if ov.size and ov.max() > self.params.overlap_max:
            q = int(np.argmax(ov))
            raise SimulationError(
                f"step {st.step}: overlap {ov[q]:.4g} d between particles {int(st.pid[i[q]])} "
                f"and {int(st.pid[j[q]])} exceeds overlap_max = {self.params.overlap_max:g} d")

    def remove(self, mask):
        """Delete the particles where ``mask`` (N,) is true (``delete_atoms ... compress
        no``: the other ids stay); LAMMPS keeps the history of the other contacts."""
        mask = np.asarray(mask, bool)
        self._sync()
        idx = np.flatnonzero(mask)
        if idx.size:
            ids = self._ids(idx).tolist()
            for k in range(0, len(ids), 500):
                self._command("group hjrm id " + " ".join(map(str, ids[k:k + 500])))
            self._command("delete_atoms group hjrm compress no")
            self._command("group hjrm delete")
        self.state.remove(mask)
        self._needs_setup = True
        self._pairs = None
        self._snapshot()

    def state_changed(self):
        """Push the whole state's x, v, omega to LAMMPS; the next run starts with a setup.
        Radius, mass and box changes are not supported (NotImplementedError)."""
        self._check_shape()
        st = self.state
        if tuple(st.box) != self._box:
            raise NotImplementedError("LammpsEngine: the box cannot change")
        if not (np.array_equal(st.radius, self._props[0]) and np.array_equal(st.mass, self._props[1])):
            raise NotImplementedError("LammpsEngine: radii and masses cannot change")
        self._scatter(np.arange(st.n))
        self._snapshot()

    def compute_forces(self, update=False):
        """LAMMPS' setup force call (``run 0``: the shear history is not advanced) into
        ``state.fx, fz, torque`` (0 on frozen particles). ``update=True`` is not
        available (LAMMPS only advances the history inside a step)."""
        if update:
            raise NotImplementedError("LammpsEngine.compute_forces(update=True)")
        self._sync()
        self._command("run 0 post no")
        self.setups += 1
        self._needs_setup = False
        self._pairs = None
        self._gather()

    def pair_forces(self):
        """(i, j, fx, fz, overlap) of the touching pairs: indices into the state arrays,
        the force on i by j [mg] (``compute pair/local``: normal ``fx fy`` plus
        tangential ``p1 p2``), overlap [d]. See the module docstring for how it
        relates to the last step's forces. Pending changes are first pushed to LAMMPS
        with a setup (``run 0``)."""
        if self._pairs is not None:
            return self._pairs
        if self._needs_setup or any(np.any(getattr(self.state, k) != self._last[k])
                                    for k in _SYNCED):
            self.compute_forces(update=False)
        pl = self.world.allgather_rows(_local_array(self.lmp, "hjpl", 5))
        pa = self.world.allgather_rows(_local_array(self.lmp, "hjpa", 2))
        if pl.shape[0] != pa.shape[0]:
            raise RuntimeError(f"LAMMPS pair/local ({pl.shape[0]}) and property/local "
                               f"({pa.shape[0]}) lists differ in length")
        st = self.state
        i = np.searchsorted(st.pid, pa[:, 0].astype(np.int64) - self._off)
        j = np.searchsorted(st.pid, pa[:, 1].astype(np.int64) - self._off)
        dist = pl[:, 0]
        ov = st.radius[i] + st.radius[j] - dist
        t = ov > 0
        self._pairs = (i[t].astype(np.int64), j[t].astype(np.int64), pl[t, 1] + pl[t, 3],
                       pl[t, 2] + pl[t, 4], ov[t])
        return self._pairs

    # --------------------------------------------------------- checkpoints
    @property
    def needs_setup(self) -> bool:
        """True when the next run starts with LAMMPS' setup (after a change)."""
        self._sync()
        return self._needs_setup

    def restart_bytes(self) -> bytes:
        """LAMMPS' ``write_restart`` file (atoms, velocities, pair style and the
        contact history) as bytes. Collective; the bytes are complete on rank 0 only
        (rank 0 writes the file), the other ranks return b''. With the state's
        forces and :attr:`needs_setup` they make a checkpoint (see
        :meth:`from_restart`)."""
        self._sync()
        fd, path = tempfile.mkstemp(prefix="hopperjam-", suffix=".restart")
        os.close(fd)
        try:
            self._command(f"write_restart {path}")
            with open(path, "rb") as fh:
                blob = fh.read() if self.world.root else b""
        finally:
            os.unlink(path)
        if not self._needs_setup:  # else the next runs of both start with a setup
            self._setup_keeping_forces()
        return blob

    def _from_restart(self, blob: bytes):
        """A LAMMPS instance from ``write_restart`` bytes (read by rank 0), with the
        model's fixes and computes set again (they are not in a restart file; the
        pair style and its shear history are).

        The shear history is stored under the id of the pair style's history fix,
        ``NEIGH_HISTORY_HH<k>``, where k counts the pair styles made so far in the
        process (LAMMPS' static ``Pair::instance_me``), and LAMMPS restores it only
        into a fix of the same id. So the number the next pair style will get is found
        first (a throwaway instance with a pair style reports its own number c in its
        placeholder fix ``NEIGH_HISTORY_HH_DUMMY<c>``; the next one is c + 1), the id
        in the restart bytes is rewritten to it (a length-prefixed string in the file
        header) and the file is read once."""
        m = _HISTORY_ID.search(blob)
        if m is not None:
            nxt = _next_pair_instance(self.threads)
            blob = _retarget_history(blob, int(m.group(1)), nxt)
        lmp = new_lammps(self.threads)
        fd, path = tempfile.mkstemp(prefix="hopperjam-", suffix=".restart")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(blob)
            lmp.command(ATOM_MAP)
            lmp.command(f"read_restart {path}")
            if m is not None:
                want = f"{_DUMMY}{nxt}"
                if want not in lmp.available_ids("fix"):
                    raise RuntimeError(f"LammpsEngine: the restart's history fix is not {want}; "
                                       f"the contact history would be lost")
        except Exception:
            lmp.close()
            raise
        finally:
            os.unlink(path)
        # the model again: the pair style too -- the same style only gets its settings
        # again (history and coefficients stay), which matters: LAMMPS 2025 does not
        # restore gran/hooke/history's limit_damping flag from a restart file, and an
        # arbitrary value there clipped the attractive damping force of separating
        # contacts to zero (measured: a contact that should carry 0.2 mg had none)
        cmds = model_commands(self.params, inertia=_inertia_keyword(self.state))
        lmp.commands_list(["comm_modify vel yes"] + cmds + list(LOCAL_COMPUTES))
        return lmp

    @classmethod
    def from_restart(cls, state: State, params: ContactParams, threads, blob: bytes,
                     needs_setup: bool = True):
        """The engine of a checkpoint: ``state`` (as saved, forces included), LAMMPS'
        restart bytes (:meth:`restart_bytes`) and whether the saved engine's next run
        would have started with a setup. With ``needs_setup=False`` the saved forces
        are put back after a ``run 0`` and the run continues without a setup: measured
        bit-identical to the uninterrupted run (one rank; tests/test_lammps_engine.py)."""
        return cls(state, params, threads, _restart=blob, _restart_setup=needs_setup)

    @classmethod
    def from_engine(cls, engine, threads=None):
        """A LammpsEngine holding a copy of another engine's state and its params
        (the contact history is not carried over: LAMMPS starts without it)."""
        st = engine.state.copy()
        return cls(st, engine.params, engine.threads if threads is None else threads)


__all__ = ["LammpsEngine", "LOCAL_COMPUTES"]
