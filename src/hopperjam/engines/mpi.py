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


def launcher_size() -> int:
    """Number of ranks the MPI launcher started (1 when not under mpirun)."""
    for r, s in _ENV:
        if s in os.environ and r in os.environ:
            try:
                return max(1, int(os.environ[s]))
            except ValueError:
                pass
    return 1


class World:
    """rank, size and the few collective operations hopperjam needs."""

    def __init__(self, comm=None):
        self.comm = comm
        self.rank = 0 if comm is None else comm.Get_rank()
        self.size = 1 if comm is None else comm.Get_size()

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

    def wait_for_root(self, poll_s=0.05):
        """A barrier that sleeps while it waits (MPI barriers spin and would steal a
        core from rank 0 during a long fill)."""
        if self.comm is None:
            return
        req = self.comm.Ibarrier()
        while not req.Test():
            time.sleep(poll_s)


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


__all__ = ["World", "world", "launcher_size"]
