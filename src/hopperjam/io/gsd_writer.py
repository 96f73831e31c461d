"""Trajectories as GSD files (HOOMD schema, ``gsd.hoomd``) that OVITO opens.

Mapping of a :class:`~hopperjam.state.State` onto a GSD frame:

* 2D box: ``configuration.box = [Lx, Ly, 0, 0, 0, 0]``, ``dimensions = 2``, with
  Lx = xhi - xlo and Ly = zhi - zlo [d].
* positions (N, 3) float32: our (x, z) become GSD's (x, y), **shifted so the box is
  centred on the origin** (HOOMD's convention): ``gsd = ours - origin`` with
  ``origin = ((xlo + xhi)/2, (zlo + zhi)/2)``. The shift is stored per frame in the
  log entry ``hopperjam/origin`` [d], so ours = gsd + origin.
* ``particles.diameter`` [d], ``velocity`` (vx, vz, 0) [d/tau], ``mass`` [m],
  ``moment_inertia`` (0, 0, I) [m d^2] (rotation is about GSD's z, which keeps the
  handedness of our (x, z, out-of-plane) frame).
* ``typeid`` with ``types = ["grain", "wall", "plug"]`` (the state's ``kind``).
* Per-particle log entries: ``particles/pid`` (persistent id, int64) and
  ``particles/omega`` (angular velocity [1/tau]). Particles are written in pid order.
* Frame log entries: ``hopperjam/step``, ``hopperjam/time`` [tau]; ``configuration.step``
  is the step too. Writers may add their own (``log=`` of :meth:`GSDWriter.write`), e.g.
  the orifice states of :class:`hopperjam.io.trajectory.TrajectoryWriter`.
"""
from __future__ import annotations

import os

import gsd.hoomd
import numpy as np

from ..outpaths import durable_replace
from ..state import KIND_NAMES, State

TYPES = list(KIND_NAMES)  # ["grain", "wall", "plug"], typeid == state.kind


def state_to_frame(state: State, log=None) -> gsd.hoomd.Frame:
    """One GSD frame of ``state`` (see the module docstring for the mapping); ``log``:
    extra frame log entries {name: array}."""
    xlo, xhi, zlo, zhi = state.box
    ox, oz = 0.5 * (xlo + xhi), 0.5 * (zlo + zhi)
    order = np.argsort(state.pid, kind="stable")
    n = state.n
    f = gsd.hoomd.Frame()
    f.configuration.step = int(state.step)
    f.configuration.dimensions = 2
    f.configuration.box = [float(xhi - xlo), float(zhi - zlo), 0.0, 0.0, 0.0, 0.0]
    f.particles.N = n
    f.particles.types = TYPES
    pos = np.zeros((n, 3), np.float32)
    pos[:, 0] = state.x[order] - ox
    pos[:, 1] = state.z[order] - oz
    f.particles.position = pos
    vel = np.zeros((n, 3), np.float32)
    vel[:, 0] = state.vx[order]
    vel[:, 1] = state.vz[order]
    f.particles.velocity = vel
    f.particles.typeid = state.kind[order].astype(np.uint32)
    f.particles.diameter = (2.0 * state.radius[order]).astype(np.float32)
    f.particles.mass = state.mass[order].astype(np.float32)
    moi = np.zeros((n, 3), np.float32)
    moi[:, 2] = state.inertia[order]
    f.particles.moment_inertia = moi
    f.log = {
        "hopperjam/step": np.array([state.step], np.int64),
        "hopperjam/time": np.array([state.time], np.float64),
        "hopperjam/origin": np.array([ox, oz], np.float64),
        "particles/pid": state.pid[order].astype(np.int64),
        "particles/omega": state.omega[order].astype(np.float32),
    }
    for k, v in (log or {}).items():
        f.log[k] = np.asarray(v)
    return f


class GSDWriter:
    """Write states as frames of a GSD file.

    ``mode``: ``"w"`` (create or truncate), ``"x"`` (create, fail if it exists) or
    ``"a"`` (append). Use as a context manager or call :meth:`close`.
    """

    def __init__(self, path, mode="w"):
        if mode not in ("w", "x", "a"):
            raise ValueError(f"mode {mode!r}: must be 'w', 'x' or 'a'")
        self.path = os.fspath(path)
        self._f = gsd.hoomd.open(name=self.path, mode=mode)
        self.frames_written = 0

    def write(self, state: State, log=None):
        """Append one frame with ``state`` (``log``: extra frame log entries)."""
        if self._f is None:
            raise ValueError("GSDWriter is closed")
        self._f.append(state_to_frame(state, log))
        self.frames_written += 1

    def flush(self):
        if self._f is not None:
            self._f.flush()

    def close(self):
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def write_frame(path, state: State):
    """Write ``state`` as the only frame of a new GSD file, atomically (a temporary
    file beside ``path`` is renamed onto it)."""
    path = os.fspath(path)
    tmp = f"{path}.tmp-{os.getpid()}.gsd"
    try:
        with GSDWriter(tmp, "w") as w:
            w.write(state)
        durable_replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


_STANDARD_LOG = ("hopperjam/step", "hopperjam/time", "hopperjam/origin", "particles/pid",
                 "particles/omega")


def frame_to_dict(f):
    """One GSD frame written by :class:`GSDWriter`, in our coordinates: a dict with
    ``step``, ``time`` [tau], ``box`` (xlo, xhi, zlo, zhi) [d], ``x``, ``z`` [d],
    ``vx``, ``vz`` [d/tau], ``diameter`` [d], ``mass`` [m], ``inertia`` [m d^2],
    ``kind`` (typeid), ``types``, ``pid``, ``omega`` [1/tau] and ``log`` (the other
    frame log entries, e.g. orifice states)."""
    log = f.log or {}
    ox, oz = (log["hopperjam/origin"] if "hopperjam/origin" in log else (0.0, 0.0))
    lx, ly = float(f.configuration.box[0]), float(f.configuration.box[1])
    pos = np.asarray(f.particles.position, np.float64)
    vel = np.asarray(f.particles.velocity, np.float64)
    n = int(f.particles.N)
    return {
        "step": int(f.configuration.step),
        "time": float(log["hopperjam/time"][0]) if "hopperjam/time" in log else None,
        "box": (float(ox - lx / 2), float(ox + lx / 2), float(oz - ly / 2), float(oz + ly / 2)),
        "x": pos[:, 0] + ox,
        "z": pos[:, 1] + oz,
        "vx": vel[:, 0],
        "vz": vel[:, 1],
        "diameter": np.asarray(f.particles.diameter, np.float64),
        "mass": np.asarray(f.particles.mass, np.float64),
        "inertia": np.asarray(f.particles.moment_inertia, np.float64)[:, 2],
        "kind": np.asarray(f.particles.typeid, np.int64),
        "types": list(f.particles.types),
        "pid": np.asarray(log.get("particles/pid", np.arange(n)), np.int64),
        "omega": np.asarray(log.get("particles/omega", np.zeros(n)), np.float64),
        "log": {k: np.asarray(v) for k, v in log.items() if k not in _STANDARD_LOG},
    }


def read_frames(path):
    """Read a GSD file written by :class:`GSDWriter` back into our coordinates: a list
    of :func:`frame_to_dict` dicts."""
    with gsd.hoomd.open(name=os.fspath(path), mode="r") as traj:
        return [frame_to_dict(f) for f in traj]
