"""Brute-force all-pairs forces: the reference the neighbour lists are tested against.

Same contact law (``contact.hooke_history``), no lists, O(N^2): for tests and
validation only. Shear history is given per pair as dense (N, N) arrays (the
history of the pair for particle i, as in ``contact.hooke_history``).
"""
import numpy as np
from numba import njit

from .contact import hooke_history


@njit(cache=True, error_model="numpy")
def forces_all_pairs(x, z, vx, vz, w, radius, inv_m, frozen, g_force, kn, kt, gamma_n,
                     gamma_t, mu, dt, update, shear_x, shear_z):
    """Forces (fx, fz, torque), each (N,), on every particle, from all touching pairs.

    ``g_force`` (N,) is added to fz (gravity). ``shear_x, shear_z`` (N, N) hold the
    history for i < j and are updated in place when ``update`` is 1.0.
    """
    n = x.shape[0]
    fx = np.zeros(n)
    fz = g_force.copy()
    tq = np.zeros(n)
    inv_kt = 1.0 / kt
    for i in range(n):
        for j in range(i + 1, n):
            if frozen[i] and frozen[j]:
                continue
            dx = x[i] - x[j]
            dz = z[i] - z[j]
            rs = radius[i] + radius[j]
            if dx * dx + dz * dz >= rs * rs:
                shear_x[i, j] = 0.0
                shear_z[i, j] = 0.0
                continue
            meff = 1.0 / (inv_m[i] + inv_m[j])
            f1, f2, tor, s1, s2, ov = hooke_history(
                dx, dz, rs, vx[i] - vx[j], vz[i] - vz[j], radius[i] * w[i] + radius[j] * w[j],
                meff, shear_x[i, j], shear_z[i, j], kn, kt, inv_kt, gamma_n, gamma_t, mu, dt,
                update)
            shear_x[i, j] = s1
            shear_z[i, j] = s2
            fx[i] += f1
            fz[i] += f2
            fx[j] -= f1
            fz[j] -= f2
            tq[i] -= radius[i] * tor
            tq[j] -= radius[j] * tor
    return fx, fz, tq
