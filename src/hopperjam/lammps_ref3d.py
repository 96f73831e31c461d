"""In-process LAMMPS in 3D: the reference of the 3D engine (:mod:`hopperjam.engines.cpu3d`).

The model: ``dimension 3``, ``atom_style sphere``, ``pair_style gran/hooke/history kn kt
gamma_n gamma_t mu 1``, ``fix nve/sphere`` on the grains (type 1), ``fix gravity g
vector 0 0 -1`` on them, ``fix freeze`` on the frozen particles (type 2), frozen pairs
excluded from the list, ``neigh_modify delay 0 every 1 check yes``. Axes and ids: our
x, y, z are LAMMPS' x, y, z; the LAMMPS atom id is ``pid + 1``. Masses, velocities and
angular velocities are written into LAMMPS' arrays after ``read_data`` (a serial
instance), so LAMMPS holds exactly our masses (a density back-computed from the mass
would round them). Needs ``pip install hopperjam[lammps]``.
"""
from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from .lammps_ref import new_lammps, read_dump
from .state import GRAIN
from .state3d import State3D

SETTINGS_3D = ["units lj", "dimension 3", "atom_style sphere", "boundary f f f",
               "comm_modify vel yes"]


def model_commands_3d(params):
    """The LAMMPS commands of the 3D model after ``read_data``."""
    p = params
    cmds = [
        "group grains type 1",
        "group wall type 2",
        f"pair_style gran/hooke/history {p.kn!r} {p.kt_!r} {p.gamma_n!r} {p.gamma_t_!r} {p.mu!r} 1",
        "pair_coeff * *",
        f"neighbor {p.skin!r} bin",
        "neigh_modify delay 0 every 1 check yes exclude group wall wall",
        f"timestep {p.dt!r}",
        "fix integ grains nve/sphere",
    ]
    if p.g != 0.0:
        cmds.append(f"fix grav grains gravity {p.g!r} vector 0 0 -1")
    cmds.append("fix frozen wall freeze")
    return cmds


def write_data_3d(path, state: State3D):
    """A LAMMPS data file (atom_style sphere: id type diameter density x y z) of
    ``state``; grains are type 1, frozen particles type 2; 17 significant digits."""
    st = state
    xlo, xhi, ylo, yhi, zlo, zhi = st.box
    # the box must hold every particle (frozen ones may lie outside the grains' box)
    lo = np.minimum([xlo, ylo, zlo], st.pos.min(axis=1) - 1.0)
    hi = np.maximum([xhi, yhi, zhi], st.pos.max(axis=1) + 1.0)
    vol = np.pi / 6.0 * (2.0 * st.radius) ** 3
    lines = ["LAMMPS data file (hopperjam 3D)", "", f"{st.n} atoms", "2 atom types", ""]
    for a, b, ax in zip(lo, hi, "xyz"):
        lines.append(f"{float(a)!r} {float(b)!r} {ax}lo {ax}hi")
    lines += ["", "Atoms # sphere", ""]
    for k in range(st.n):
        typ = 1 if st.kind[k] == GRAIN else 2
        vals = (2.0 * st.radius[k], st.mass[k] / vol[k], *st.pos[:, k])
        lines.append(f"{int(st.pid[k]) + 1} {typ} " + " ".join(repr(float(v)) for v in vals))
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def _order(lmp):
    n = lmp.extract_setting("nlocal")
    ids = np.array(lmp.numpy.extract_atom("id"), copy=True)[:n].astype(np.int64)
    return ids, np.argsort(ids), n


def lammps3d_from_state(state: State3D, params, extra_commands=()):
    """A serial LAMMPS instance holding ``state`` (exact masses, velocities, angular
    velocities) with the 3D model of ``params``; call ``.close()``."""
    lmp = new_lammps(1)
    try:
        lmp.commands_list(SETTINGS_3D)
        with tempfile.TemporaryDirectory(prefix="hopperjam-lmp3d-") as tmp:
            path = os.path.join(tmp, "state.data")
            write_data_3d(path, state)
            lmp.command(f"read_data {path}")
        ids, order, n = _order(lmp)
        src = state.index_of(ids - 1)  # our index of each LAMMPS atom
        lmp.numpy.extract_atom("rmass")[:n] = state.mass[src]
        lmp.numpy.extract_atom("v")[:n] = state.vel[:, src].T
        lmp.numpy.extract_atom("omega")[:n] = state.omega[:, src].T
        lmp.commands_list(model_commands_3d(params))
        lmp.commands_list(list(extra_commands))
    except Exception:
        lmp.close()
        raise
    return lmp


def lammps3d_run(state: State3D, params, nsteps, sample_every=None):
    """Run LAMMPS ``nsteps`` steps from ``state`` (``nsteps = 0``: its setup force call,
    which does not advance the history). Returns a dict ordered by ascending ``pid``:
    ``pid``, ``pos, vel, omega, force, torque`` (3, N) at the end (force and torque of
    frozen particles are zero: fix freeze), ``wall_s`` the wall time of the ``run``
    command [s]; with ``sample_every = k`` also ``traj_steps`` (S,) and ``traj_pos``
    (S, 3, N), the positions every k steps (a dump with 17 digits)."""
    tmp = tempfile.TemporaryDirectory(prefix="hopperjam-lmp3drun-")
    dump = os.path.join(tmp.name, "traj.dump")
    extra = []
    if sample_every:
        extra = [f"dump tr all custom {int(sample_every)} {dump} id x y z",
                 "dump_modify tr sort id format float %.17g"]
    lmp = lammps3d_from_state(state, params, extra)
    try:
        t0 = time.perf_counter()
        lmp.command(f"run {int(nsteps)}")
        wall = time.perf_counter() - t0
        if sample_every:
            lmp.command("undump tr")
        ids, order, n = _order(lmp)
        out = {"pid": ids[order] - 1, "wall_s": wall}
        for key, name in (("pos", "x"), ("vel", "v"), ("omega", "omega"), ("force", "f"),
                          ("torque", "torque")):
            out[key] = np.array(lmp.numpy.extract_atom(name)[:n], copy=True)[order].T.copy()
    finally:
        lmp.close()
    if sample_every:
        out["traj_steps"], frames = read_dump(dump, out["pid"] + 1)
        out["traj_pos"] = frames[:, :, :3].transpose(0, 2, 1)  # (F, 3, N)
    tmp.cleanup()
    return out
