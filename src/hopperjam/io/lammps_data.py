"""Read and write LAMMPS data files, ``atom_style sphere``, 2D.

Atoms section columns: ``id type diameter density x y z [ix iy iz]``; Velocities
section: ``id vx vy vz wx wy wz``. LAMMPS' y is hopperjam's vertical z; LAMMPS'
omega_z is hopperjam's omega. Masses follow LAMMPS (``lammps-sphere``: mass =
pi/6 d^3 density, I = 2/5 m r^2) unless another convention is asked for.

A type map says what each LAMMPS type is, e.g. ``{1: "grain", 2: "wall", 3: "plug"}``.
"""
from __future__ import annotations

import os

import numpy as np

from ..state import KIND_NAMES, State, mass_and_inertia

DEFAULT_TYPE_MAP = {1: "grain", 2: "wall", 3: "plug"}


from ..errors import DataFileError  # noqa: E402  (defined with the other errors)


def _sections(lines):
    """Split a data file into header lines and {section name: list of lines}."""
    header = []
    sections = {}
    cur = None
    names = {"Atoms", "Velocities", "Masses", "Bonds", "Angles", "Ellipsoids"}
    for raw in lines:
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        word = line.split()[0]
        if word in names:
            cur = word
            sections[cur] = []
            continue
        if cur is None:
            header.append(line)
        else:
            sections[cur].append(line)
    return header, sections


def read_data(path, type_map=None, convention="lammps-sphere"):
    """Read a LAMMPS data file into a :class:`State`.

    ``type_map``: {lammps type: "grain" | "wall" | "plug"} (default 1 grain,
    2 wall, 3 plug). A type missing from the map is an error. The box is the file's
    xlo xhi / ylo yhi. ``pid`` is the LAMMPS atom id. ``meta['lammps_type']``
    keeps the original types by pid.
    """
    type_map = dict(DEFAULT_TYPE_MAP if type_map is None else type_map)
    for t, k in type_map.items():
        if k not in KIND_NAMES:
            raise DataFileError(f"type_map[{t}] = {k!r}: must be one of {KIND_NAMES}")
    if os.path.isdir(path):
        raise DataFileError(f"{path}: is a folder, not a LAMMPS data file")
    try:
        with open(path) as fh:
            header, sec = _sections(fh.readlines())
    except UnicodeDecodeError:
        raise DataFileError(f"{path}: not a LAMMPS data file (not text)") from None
    box = {}
    for line in header:
        w = line.split()
        if len(w) >= 4 and w[2] in ("xlo", "ylo", "zlo"):
            box[w[2]] = (float(w[0]), float(w[1]))
    if "xlo" not in box or "ylo" not in box:
        raise DataFileError(f"{path}: no xlo xhi / ylo yhi box lines")
    if "Atoms" not in sec:
        raise DataFileError(f"{path}: no Atoms section")
    rows = [r.split() for r in sec["Atoms"] if r]
    try:
        a = np.array([[float(v) for v in r[:7]] for r in rows])
    except (ValueError, IndexError) as e:
        raise DataFileError(f"{path}: Atoms section is not atom_style sphere "
                            f"(id type diameter density x y z): {e}") from None
    if not rows:
        raise DataFileError(f"{path}: the Atoms section is empty")
    declared = [int(w[0]) for w in (line.split() for line in header)
                if len(w) == 2 and w[1] == "atoms" and w[0].isdigit()]
    if declared and declared[0] != len(rows):
        raise DataFileError(f"{path}: the header says {declared[0]} atoms, the Atoms section "
                            f"has {len(rows)}")
    if not np.all(np.isfinite(a)):
        bad = int(np.argmax(~np.all(np.isfinite(a), axis=1)))
        raise DataFileError(f"{path}: Atoms line of atom {rows[bad][0]}: a value that is not "
                            f"a finite number")
    if np.any(a[:, 2] <= 0) or np.any(a[:, 3] <= 0):
        bad = int(np.argmax((a[:, 2] <= 0) | (a[:, 3] <= 0)))
        raise DataFileError(f"{path}: atom {rows[bad][0]}: diameter and density must be > 0")
    ids = a[:, 0].astype(np.int64)
    uniq, counts = np.unique(ids, return_counts=True)
    if np.any(counts > 1):
        raise DataFileError(f"{path}: atom id {int(uniq[np.argmax(counts > 1)])} appears "
                            f"{int(counts.max())} times in the Atoms section")
    types = a[:, 1].astype(np.int64)
    unknown = sorted(set(types.tolist()) - set(type_map))
    if unknown:
        raise DataFileError(f"type_map: LAMMPS type {unknown[0]} in {path} has no kind (give it one)")
    kind = np.array([KIND_NAMES.index(type_map[t]) for t in types], np.int8)
    diam = a[:, 2]
    dens = a[:, 3]
    m, inertia = mass_and_inertia(diam, dens, convention)
    vx = np.zeros(len(ids))
    vz = np.zeros(len(ids))
    om = np.zeros(len(ids))
    if "Velocities" in sec:
        try:
            v = np.array([[float(x) for x in r.split()[:7]] for r in sec["Velocities"] if r],
                         float).reshape(-1, 7)
        except ValueError as e:
            raise DataFileError(f"{path}: Velocities section is not id vx vy vz wx wy wz: "
                                f"{e}") from None
        pos = {int(i): k for k, i in enumerate(ids)}
        missing = [int(i) for i in v[:, 0] if int(i) not in pos]
        if missing:
            raise DataFileError(f"{path}: Velocities of atom {missing[0]}, which is not in "
                                f"the Atoms section")
        idx = np.array([pos[int(i)] for i in v[:, 0]], np.int64)
        if np.unique(idx).size != idx.size:
            raise DataFileError(f"{path}: an atom id appears twice in the Velocities section")
        if not np.all(np.isfinite(v)):
            raise DataFileError(f"{path}: Velocities: a value that is not a finite number")
        vx[idx] = v[:, 1]
        vz[idx] = v[:, 2]
        om[idx] = v[:, 6]
    st = State.from_arrays(a[:, 4], a[:, 5], diam, kind, m, inertia, vx=vx, vz=vz, omega=om,
                           pid=ids, box=(*box["xlo"], *box["ylo"]))
    st.meta["lammps_type"] = dict(zip(ids.tolist(), types.tolist()))
    st.meta["density"] = dict(zip(ids.tolist(), dens.tolist()))
    st.meta["convention"] = convention
    return st


def lammps_id_offset(state: State) -> int:
    """LAMMPS atom id = pid + this offset: 0 when every pid is >= 1, else 1 - min(pid)
    (LAMMPS ids start at 1)."""
    return max(0, 1 - int(state.pid.min())) if state.n else 0


def write_data(path, state: State, type_of_kind=None, density=None, title="hopperjam state"):
    """Write ``state`` as a LAMMPS data file (atom_style sphere, 2D, thin z slab).

    ``type_of_kind``: {"grain": 1, "wall": 2, "plug": 3} by default. The density
    column is recovered from the mass as a LAMMPS sphere (so that LAMMPS gets
    the same masses) unless ``density`` (N,) is given. Atom ids are the pids, shifted
    by a constant so that the smallest is 1 if some pid is below 1 (LAMMPS ids
    start at 1). Written atomically.
    """
    tk = {"grain": 1, "wall": 2, "plug": 3} if type_of_kind is None else type_of_kind
    d = state.diameter
    rho = density if density is not None else state.mass / (np.pi / 6.0 * d ** 3)
    order = np.argsort(state.pid)
    xlo, xhi, zlo, zhi = state.box
    types = np.array([tk[KIND_NAMES[k]] for k in state.kind])
    lines = [f"LAMMPS data file: {title} (hopperjam; y is the vertical z)", "",
             f"{state.n} atoms", f"{max(tk.values())} atom types", "",
             f"{xlo!r} {xhi!r} xlo xhi", f"{zlo!r} {zhi!r} ylo yhi", "-0.5 0.5 zlo zhi", "",
             "Atoms # sphere", ""]
    ids = state.pid + lammps_id_offset(state)
    for i in order:
        lines.append(f"{int(ids[i])} {int(types[i])} {float(d[i])!r} {float(rho[i])!r} "
                     f"{float(state.x[i])!r} {float(state.z[i])!r} 0 0 0 0")
    lines += ["", "Velocities", ""]
    for i in order:
        lines.append(f"{int(ids[i])} {float(state.vx[i])!r} {float(state.vz[i])!r} 0 0 0 "
                     f"{float(state.omega[i])!r}")
    from ..outpaths import durable_replace, naming

    tmp = f"{path}.tmp"
    try:
        with naming(path), open(tmp, "w") as fh:
            fh.write("\n".join(lines) + "\n")
        durable_replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
