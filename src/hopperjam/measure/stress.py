"""Per-grain stress from the contact virial.

Convention (the same as LAMMPS ``compute stress/atom NULL virial`` -- or ``... pair``,
identical here since no fix of the model has a virial -- divided by the grain's area):

    sigma_ab(i) = -(1 / A_i) sum_j (1/2) r_ij,a F_ij,b,      A_i = pi r_i^2,

with r_ij = x_i - x_j [d] and F_ij the contact force on i by j [mg] (normal plus
tangential), summed over the grains and frozen particles j touching i. Each contact's
virial is split half and half between its two particles, as LAMMPS' pair styles tally
it. Units: mg/d (a 2D stress, force per length). Sign: LAMMPS' (and the usual
mechanics') -- a compressed grain has negative sigma_xx, sigma_zz; the pressure is
-(sigma_xx + sigma_zz)/2. The kinetic part (m v_a v_b) is not included (the ``virial``
keyword excludes it; the paper's normal stresses are contact stresses).

Checked against LAMMPS on the shared settled packing to round-off
(``tests/test_stress.py``) and against a two-grain contact analytically.

Indices: ``sigma_xx`` and ``sigma_zz`` are the paper's sigma_x and sigma_z (Kunte,
Doshi & Orpe, Fig. 3e); ``sigma_xz`` is LAMMPS' xy component (r_x F_z).
"""
from __future__ import annotations

import numpy as np

from ..kernels.stress import pair_virial

#: a pair whose current separation differs from r_i + r_j - overlap by more than this [d]
#: was moved since the force evaluation
STALE_TOL = 1e-9


def contact_virial(state, pi, pj, fx, fz):
    """Per-particle virial W_ab = sum_j 1/2 r_ij,a F_ij,b [mg d], arrays (N,) each.

    ``pi, pj`` (P,) indices of touching pairs and ``fx, fz`` (P,) the force on pi by
    pj [mg], e.g. from :meth:`hopperjam.engines.cpu.Engine.pair_forces`. Returns
    (wxx, wzz, wxz).
    """
    n = state.n
    wxx = np.zeros(n)
    wzz = np.zeros(n)
    wxz = np.zeros(n)
    pi = np.ascontiguousarray(pi, np.int64)
    pj = np.ascontiguousarray(pj, np.int64)
    pair_virial(pi, pj, np.ascontiguousarray(fx, np.float64), np.ascontiguousarray(fz, np.float64),
                state.x, state.z, wxx, wzz, wxz)
    return wxx, wzz, wxz


def grain_stress(engine):
    """Per-particle stress (sigma_xx, sigma_zz, sigma_xz), each (N,) [mg/d], from the
    engine's last force evaluation (see the module docstring for the convention).

    If the engine's state changed since its last force evaluation (particles removed,
    ``state_changed()``), the forces are evaluated first without advancing the shear
    history (as :meth:`Engine.run` would at its start). Pairs whose separation no
    longer matches their overlap (a particle moved from outside the engine since the
    forces were computed) are left out."""
    if getattr(engine, "_needs_setup", False):
        engine.compute_forces(update=False)
    st = engine.state
    i, j, fx, fz, ov = engine.pair_forces()
    # a particle moved since the force evaluation (the protocol puts grains back at the
    # top between steps) would give its pairs a wrong r_ij: those pairs are left out
    dist = np.hypot(st.x[i] - st.x[j], st.z[i] - st.z[j])
    ok = np.abs(dist - (st.radius[i] + st.radius[j] - ov)) <= STALE_TOL
    if not np.all(ok):
        i, j, fx, fz = i[ok], j[ok], fx[ok], fz[ok]
    wxx, wzz, wxz = contact_virial(st, i, j, fx, fz)
    inv_area = 1.0 / (np.pi * st.radius * st.radius)
    return -wxx * inv_area, -wzz * inv_area, -wxz * inv_area
