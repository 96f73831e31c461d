"""The engine interface that the protocol, the fill checks and the checkpoints use.

Two engines implement it: :class:`hopperjam.engines.cpu.Engine` (``kind = "cpu"``, numba)
and :class:`hopperjam.engines.lammps.LammpsEngine` (``kind = "lammps"``, LAMMPS
in-process through its Python module). Units: d, m, tau = sqrt(d/g).

The contract (what :mod:`hopperjam.protocol` relies on):

* ``state``: a :class:`hopperjam.state.State` holding the particles as of the end of
  the last :meth:`run` (positions, velocities, forces, step, time).
* **The protocol may write** ``state.x, z, vx, vz, omega`` (and ``fx, fz, torque``)
  **in place between two** :meth:`run` **calls** -- e.g. it puts the grains that
  left back at the top (``protocol.discharge.place_at_top``) without telling the
  engine. The engine must pick these changes up at the next :meth:`run`: the
  numba engine because the moved grains trigger its Verlet-list check, the LAMMPS
  engine by comparing the arrays with what it last gathered and scattering the
  changed particles back to LAMMPS. Changing the number of particles this way is
  not allowed: use :meth:`remove`. After other changes (radii, masses, the box)
  call :meth:`state_changed` (the LAMMPS engine refuses radius, mass and box changes).
* ``run(nsteps)``: advance ``nsteps`` velocity-Verlet steps of ``params.dt``; raises
  :class:`hopperjam.engines.cpu.SimulationError` on a numerical failure; returns self.
* ``remove(mask)``: delete the particles where ``mask`` (N,) is true (the plugs when
  an orifice opens), keeping the shear history of the contacts that stay.
* ``pair_forces()``: ``(i, j, fx, fz, overlap)`` of the touching pairs -- i, j are
  indices into the current state arrays (each pair once), (fx, fz) [mg] the contact
  force on i by j, overlap [d] > 0.
* ``state_changed()``: call after changing the state other than by the in-place
  writes above.
* ``params`` (:class:`hopperjam.engines.cpu.ContactParams`), ``threads`` (int) and
  ``kind`` ("cpu" or "lammps", stored in checkpoints).
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..state import State


@runtime_checkable
class EngineInterface(Protocol):
    """What every engine provides (see the module docstring for the contract)."""

    kind: str
    state: State
    threads: int

    def run(self, nsteps: int) -> "EngineInterface": ...

    def remove(self, mask: np.ndarray) -> None: ...

    def pair_forces(self) -> tuple: ...

    def state_changed(self) -> None: ...


__all__ = ["EngineInterface"]
