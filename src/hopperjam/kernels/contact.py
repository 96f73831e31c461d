"""The contact law, written once: Hookean spring-dashpot with tangential history.

This is LAMMPS ``pair_style gran/hooke/history`` with ``dampflag = 1``
(Silbert et al., Phys. Rev. E 64, 051302 (2001); LAMMPS src/GRANULAR/
pair_gran_hooke_history.cpp), specialised to 2D: every z component of LAMMPS
is zero, LAMMPS' y is our vertical z and the only angular velocity is about the
out-of-plane axis.

For a pair (i, j) with separation vector r_ij = x_i - x_j (length r) and
overlap delta = r_i + r_j - r > 0:

  normal:     F_n = kn delta n - m_eff gamma_n v_n
  tangential: F_t = -kt xi - m_eff gamma_t v_t, |F_t| <= mu |F_n|

with m_eff = 1 / (1/m_i + 1/m_j) (1/m = 0 for a frozen particle, so m_eff is
the grain's own mass against a frozen particle, as LAMMPS does with
``fix freeze``), v_t the tangential relative velocity at the contact point
including rotation, and xi the stored shear displacement: incremented by
v_t dt every step, projected back onto the tangent plane, and, when sliding,
rescaled so that the tangential force equals mu |F_n| (LAMMPS' rescaling,
which keeps the damping part).
"""
import math

from numba import njit


@njit(inline="always", cache=True)
def hooke_history(dx, dz, radsum, vrx, vrz, wsum, meff, sx, sz,
                  kn, kt, inv_kt, gamma_n, gamma_t, mu, dt, update):
    """Contact force of j on i for one pair; branch-free, so a loop of it vectorizes.

    Parameters (float64 scalars): ``dx, dz`` = x_i - x_j [d]; ``radsum`` = r_i + r_j
    [d]; ``vrx, vrz`` = v_i - v_j [d/tau]; ``wsum`` = r_i omega_i + r_j omega_j
    [d/tau]; ``meff`` [m]; ``sx, sz`` stored shear displacement [d]; ``kn, kt``
    [mg/d] and ``inv_kt`` = 1/kt; ``gamma_n, gamma_t`` [1/tau]; ``mu``; ``dt``
    [tau]; ``update`` 1.0 to advance the history this call, 0.0 not to (LAMMPS'
    setup force call).

    Returns ``(fx, fz, tor, sx_new, sz_new, overlap)``: the force on i [mg] (the
    force on j is its negative); ``tor``, such that torque_i -= r_i * tor and
    torque_j -= r_j * tor [mg]; the new shear displacement (0 when not touching);
    the overlap [d] (negative when apart).

    Every branch of LAMMPS' code is evaluated and selected arithmetically with
    0/1 masks, so that the result equals LAMMPS' to round-off (the sliding
    rescale multiplies by 1/kt where LAMMPS divides by kt).
    """
    rsq = dx * dx + dz * dz
    r = math.sqrt(rsq)
    rinv = 1.0 / r
    rsqinv = rinv * rinv
    overlap = radsum - r
    touch = 1.0 * (overlap > 0.0)

    vnnr = vrx * dx + vrz * dz
    vtx = vrx - dx * vnnr * rsqinv
    vtz = vrz - dz * vnnr * rsqinv
    wr = wsum * rinv

    ccel = kn * overlap * rinv - meff * gamma_n * vnnr * rsqinv

    vtrx = vtx + dz * wr
    vtrz = vtz - dx * wr

    sx1 = sx + update * vtrx * dt
    sz1 = sz + update * vtrz * dt
    nonzero = 1.0 * (sx1 * sx1 + sz1 * sz1 != 0.0)
    rsht = (sx1 * dx + sz1 * dz) * rsqinv
    sx2 = sx1 - update * rsht * dx
    sz2 = sz1 - update * rsht * dz

    dampx = meff * gamma_t * vtrx
    dampz = meff * gamma_t * vtrz
    fsx = -(kt * sx2 + dampx)
    fsz = -(kt * sz2 + dampz)
    fs = math.sqrt(fsx * fsx + fsz * fsz)
    fn = mu * abs(ccel * r)
    slide = 1.0 * (fs > fn)
    ratio = fn / max(fs, 1e-300)
    keep = slide * nonzero
    # not sliding: scale 1; sliding with history: fn/fs; sliding without: 0
    scale = (1.0 - slide) + keep * ratio
    sx3 = keep * (ratio * (sx2 + dampx * inv_kt) - dampx * inv_kt) + (1.0 - keep) * sx2
    sz3 = keep * (ratio * (sz2 + dampz * inv_kt) - dampz * inv_kt) + (1.0 - keep) * sz2
    fsx = fsx * scale
    fsz = fsz * scale

    fx = touch * (dx * ccel + fsx)
    fz = touch * (dz * ccel + fsz)
    tor = touch * rinv * (dx * fsz - dz * fsx)
    return fx, fz, tor, touch * sx3, touch * sz3, overlap


@njit(cache=True)
def contact_time(kn, gamma_n, meff):
    """Duration of a binary contact of the damped linear spring [tau]:
    t_c = pi / sqrt(kn/m_eff - gamma_n^2/4)."""
    w2 = kn / meff - 0.25 * gamma_n * gamma_n
    if w2 <= 0.0:
        return 0.0
    return 3.141592653589793 / w2 ** 0.5


@njit(cache=True)
def restitution(kn, gamma_n, meff):
    """Normal restitution coefficient of the damped linear spring:
    e = exp(-pi gamma_n / sqrt(4 kn/m_eff - gamma_n^2))."""
    return math.exp(-3.141592653589793 * gamma_n / (4.0 * kn / meff - gamma_n * gamma_n) ** 0.5)
