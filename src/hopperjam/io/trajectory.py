"""Trajectory output of a discharge run: GSD frames every ``output.gsd_every`` tau.

:class:`TrajectoryWriter` is an :class:`~hopperjam.protocol.schedule.Operation`
(trigger: every ``period`` steps) that appends the state to ``DIR/trajectory.gsd``
(:mod:`hopperjam.io.gsd_writer`: OVITO opens it) with, per frame, the orifice states
of the protocol as frame log entries:

* ``hopperjam/orifice_edges`` (n, 2) float64: left and right edge of each orifice [d];
* ``hopperjam/orifice_state`` (n,) uint8: 0 closed (plugged, not opened yet, or closed
  by the run's schedule),
  1 flowing (open, not jammed), 2 jammed (uint8, not int8: GSD's int8 is its character
  type, and OVITO shows an int8 array as a string that ends at the first 0, closed);
* ``hopperjam/avalanche`` (1,) int64: the avalanche counter of the protocol.

Frames are flushed as they are written. A resumed run first drops the frames written
after its checkpoint (:func:`truncate_after`), so the file holds each step once.
"""
from __future__ import annotations

import os

import gsd.hoomd
import numpy as np

from ..protocol.schedule import Operation, Periodic
from ..outpaths import durable_replace
from .gsd_writer import GSDWriter

CLOSED, FLOWING, JAMMED = 0, 1, 2
STATE_NAMES = ("closed", "flowing", "jammed")


def orifice_states(ds):
    """(n,) uint8 states (CLOSED / FLOWING / JAMMED) from a DischargeState."""
    n = len(ds.edges)
    out = np.zeros(n, np.uint8)
    if ds.opened:
        for o in range(n):
            if ds.is_closed(o):
                continue
            out[o] = JAMMED if ds.jammed[o] else FLOWING
    return out


class TrajectoryWriter(Operation):
    """Append a GSD frame with the orifice states every ``period`` steps.

    ``path``: the GSD file; ``ds``: the protocol's DischargeState (None: no orifice
    entries); ``mode``: ``"w"`` (new file) or ``"a"`` (continue one).
    """

    def __init__(self, path, period, ds=None, mode="w"):
        self.path = os.fspath(path)
        self.trigger = Periodic(int(period))
        self.ds = ds
        self._w = GSDWriter(self.path, mode)

    def log(self):
        if self.ds is None:
            return {}
        return {"hopperjam/orifice_edges": np.asarray(self.ds.edges, np.float64).reshape(-1, 2),
                "hopperjam/orifice_state": orifice_states(self.ds),
                "hopperjam/avalanche": np.array([self.ds.avalanche], np.int64)}

    def act(self, sim):
        self._w.write(sim.engine.state, self.log())
        self._w.flush()

    def close(self):
        self._w.close()


def truncate_after(path, step):
    """Keep only the frames of ``path`` at steps <= ``step`` (rewritten under a
    temporary name and renamed). Returns the number of frames kept."""
    path = os.fspath(path)
    if not os.path.exists(path):
        return 0
    with gsd.hoomd.open(name=path, mode="r") as traj:
        steps = [int(f.configuration.step) for f in traj]
        if all(s <= step for s in steps):
            return len(steps)
        tmp = f"{path}.tmp-{os.getpid()}.gsd"
        try:
            with gsd.hoomd.open(name=tmp, mode="w") as out:
                for f, s in zip(traj, steps):
                    if s <= step:
                        out.append(f)
            durable_replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    return sum(1 for s in steps if s <= step)
