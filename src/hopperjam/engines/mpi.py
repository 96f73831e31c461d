"""MPI for the LAMMPS engine run under ``mpirun -np N``.

Every rank runs the same hopperjam code on the same gathered data (same seeds), so
every decision is the same on every rank, except those taken on wall-clock time
(checkpoints, the wall budget): those go through :meth:`World.agree`, which takes
rank 0's decision, and a held signal, which stops every rank if any rank has it
(:meth:`World.agree_stop`). Only rank 0 writes files. mpi4py (``pip install hopperjam[lammps]``)
is imported only when the job has more than one rank.

The rank and size are read from the launcher's environment (MPICH/Hydra: PMI_RANK,
PMI_SIZE; Open MPI: OMPI_COMM_WORLD_RANK/SIZE; Slurm: PMI or SLURM_PROCID/NTASKS).
"""
from __future__ import annotations

import os
import time

_ENV = (("PMI_RANK", "PMI_SIZE"), ("OMPI_COMM_WORLD_RANK", "OMPI_COMM_WORLD_SIZE"),
        ("PMIX_RANK", "OMPI_COMM_WORLD_SIZE"), ("SLURM_PROCID", "SLURM_NTASKS"))


def _launcher(slurm=True):
    """(rank, size) from the first launcher whose variables are set, or None."""
    for r, s in _ENV if slurm else _ENV[:-1]:
        if s in os.environ and r in os.environ:
            try:
                return max(0, int(os.environ[r])), max(1, int(os.environ[s]))
            except ValueError:
                pass
    return None


def launcher_size(slurm=True) -> int:
    """Number of ranks the MPI launcher started (1 when not under mpirun). ``slurm``:
    count Slurm's SLURM_PROCID / SLURM_NTASKS too, which a batch script that was given
    several tasks also has, though it runs as one process (an MPI world then has one
    rank: :func:`world` goes by the world's own size)."""
    got = _launcher(slurm)
    return 1 if got is None else got[1]


def launcher_rank() -> int:
    """This process's rank as the launcher says (0 when not under mpirun)."""
    got = _launcher()
    return 0 if got is None else got[0]


#: the tag of a rank's message to rank 0 that a signal arrived there while it waited
STOP_TAG = 20816
#: how long [s] rank 0 waits for the other ranks to take its "stop" (:meth:`World.release`)
RELEASE_WAIT_S = 60.0


class World:
    """rank, size and the few collective operations hopperjam needs.

    ``plan_shared``: whether rank 0 has sent the other ranks, waiting in
    :meth:`wait_for_root`, what to do (:meth:`bcast` of the run's plan, or
    :meth:`release`)."""

    def __init__(self, comm=None):
        self.comm = comm
        self.rank = 0 if comm is None else comm.Get_rank()
        self.size = 1 if comm is None else comm.Get_size()
        self.plan_shared = False
        self._asked = False

    @property
    def root(self) -> bool:
        return self.rank == 0

    def agree(self, flag):
        """Rank 0's ``flag`` on every rank (a decision taken on wall-clock time)."""
        return flag if self.comm is None else self.comm.bcast(flag, root=0)

    def agree_stop(self, requested, over):
        """Whether to stop a run, the same on every rank: (``requested`` on any rank -- a
        SIGINT / SIGTERM that reached only some ranks stops them all --, rank 0's
        ``over``: a wall-budget decision). One collective."""
        if self.comm is None:
            return bool(requested), bool(over)
        views = self.comm.allgather((bool(requested), bool(over)))
        return any(r for r, _ in views), views[0][1]

    def bcast(self, obj):
        return obj if self.comm is None else self.comm.bcast(obj, root=0)

    def allgather_rows(self, a):
        """Concatenate the (k, c) arrays of every rank, in rank order."""
        if self.comm is None:
            return a
        import numpy as np

        parts = self.comm.allgather(a)
        return np.concatenate(parts, axis=0) if parts else a

    def wait_for_root(self, poll_s=0.05, held=None, timeout_s=None):
        """A barrier that sleeps while it waits (MPI barriers spin and would steal a
        core from rank 0 during a long fill). ``held``: a rank > 0's
        :class:`~hopperjam.stopsignals.DeferredStop`; once it holds a signal, rank 0 is
        told (:meth:`ask_root_to_stop`), so that its fill stops as at a signal of its own
        (:meth:`stop_asked`) and it releases the ranks. ``timeout_s``: give up after
        that long; returns whether every rank arrived."""
        if self.comm is None:
            return True
        req = self.comm.Ibarrier()
        t0 = time.monotonic()
        while not req.Test():
            if held is not None and held.requested:
                self.ask_root_to_stop()
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                return False
            time.sleep(poll_s)
        return True

    def ask_root_to_stop(self):
        """Rank > 0: tell rank 0, once, that a SIGINT / SIGTERM arrived here."""
        if self.comm is None or self.root or self._asked:
            return
        self._asked = True
        self.comm.send(True, dest=0, tag=STOP_TAG)  # a few bytes: sent eagerly, no wait

    def stop_asked(self) -> bool:
        """Rank 0: whether a rank > 0 has asked to stop (:meth:`ask_root_to_stop`); once
        True, stays True."""
        if self.comm is not None and self.root and not self._asked:
            from mpi4py import MPI  # noqa: PLC0415  (imported by the comm's maker)

            while self.comm.iprobe(source=MPI.ANY_SOURCE, tag=STOP_TAG):
                self.comm.recv(source=MPI.ANY_SOURCE, tag=STOP_TAG)
                self._asked = True
        return self._asked

    def release(self, rc):
        """Rank 0, ending before it has shared the run's plan (an error, an interrupt):
        the ranks waiting in :meth:`wait_for_root` end too, with status ``rc``, quietly
        (rank 0 says why). A rank that has ended meanwhile (a second Ctrl-C a second
        after the first ends a rank at once) never arrives: after ``RELEASE_WAIT_S`` the
        job is aborted instead."""
        if self.comm is None or self.plan_shared:
            return
        if not self.wait_for_root(timeout_s=RELEASE_WAIT_S):
            import sys

            sys.stderr.flush()
            self.comm.Abort(int(rc))
        self.bcast({"stop": int(rc)})
        self.plan_shared = True


_world = None


def world() -> World:
    """The job's World (a single-rank World when not launched by mpirun)."""
    global _world
    if _world is None:
        if launcher_size() > 1:
            try:
                from mpi4py import MPI  # noqa: PLC0415
            except ImportError:
                raise RuntimeError("this job was started by mpirun with several ranks, but "
                                   "mpi4py is not installed: pip install hopperjam[lammps]") from None
            _world = World(MPI.COMM_WORLD)
        else:
            _world = World(None)
    return _world


__all__ = ["World", "world", "launcher_size", "launcher_rank"]
