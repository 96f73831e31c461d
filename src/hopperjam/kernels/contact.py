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

Two laws, one set of formulas. :func:`hooke_history` is the 2D law (discs in the x-z
plane), :func:`hooke_history_3d` the 3D one (spheres; LAMMPS' formulas in x, y, z
with z vertical). What does not depend on the dimension is written once, as small
``inline="always"`` functions that both laws call: the normal coefficient
(:func:`_normal_coeff`), the tangential spring-dashpot of one component
(:func:`_spring_dashpot`), the Coulomb test and its factors (:func:`_coulomb`) and the
rescaled history of one component (:func:`_rescaled_shear`). What does depend on it
(dot and cross products, the norm of the tangential force, the torque) is written
out in each law. numba inlines the helpers into its IR before LLVM sees the code, and
they keep the 2D law's operations in the same order, so the 2D law compiles to the
same arithmetic as before the split: its results are bit-identical (checked against
hashes taken before the split, and by tests/test_physics.py and
tests/test_run_record.py). With every y component zero and the rotation about z only,
the 3D law performs the 2D law's operations plus exact additions of zero, so it
equals the 2D law bit for bit on a planar contact (tests/test_sphere3d.py).
"""
import math

from numba import njit


@njit(inline="always", cache=True)
def _normal_coeff(kn, overlap, rinv, meff, gamma_n, vnnr, rsqinv):
    """LAMMPS' ``ccel``: the normal force is ``ccel * r_ij`` (spring minus dashpot)."""
    return kn * overlap * rinv - meff * gamma_n * vnnr * rsqinv


@njit(inline="always", cache=True)
def _spring_dashpot(s, vtr, meff, gamma_t, kt):
    """One component of the tangential force before the Coulomb test:
    returns (damping term m_eff gamma_t v_t, force -(kt s + damping))."""
    damp = meff * gamma_t * vtr
    return damp, -(kt * s + damp)


@njit(inline="always", cache=True)
def _coulomb(fs, ccel, r, mu, nonzero):
    """Coulomb test |F_t| > mu |F_n| without a branch. ``fs`` = |F_t|, ``nonzero`` 1.0
    if the (advanced) history is not the zero vector. Returns (scale, keep, ratio):
    the factor on the tangential force (1 sticking; fn/fs sliding with history; 0
    sliding without), 1.0 where the history is rescaled, and fn/fs."""
    fn = mu * abs(ccel * r)
    slide = 1.0 * (fs > fn)
    ratio = fn / max(fs, 1e-300)
    keep = slide * nonzero
    # not sliding: scale 1; sliding with history: fn/fs; sliding without: 0
    scale = (1.0 - slide) + keep * ratio
    return scale, keep, ratio


@njit(inline="always", cache=True)
def _rescaled_shear(s, damp, inv_kt, keep, ratio):
    """One component of the history after the Coulomb test (LAMMPS' rescaling, which
    keeps the damping part: kt s_new + damp = ratio (kt s + damp))."""
    return keep * (ratio * (s + damp * inv_kt) - damp * inv_kt) + (1.0 - keep) * s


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

    ccel = _normal_coeff(kn, overlap, rinv, meff, gamma_n, vnnr, rsqinv)

    vtrx = vtx + dz * wr
    vtrz = vtz - dx * wr

    sx1 = sx + update * vtrx * dt
    sz1 = sz + update * vtrz * dt
    nonzero = 1.0 * (sx1 * sx1 + sz1 * sz1 != 0.0)
    rsht = (sx1 * dx + sz1 * dz) * rsqinv
    sx2 = sx1 - update * rsht * dx
    sz2 = sz1 - update * rsht * dz

    dampx, fsx = _spring_dashpot(sx2, vtrx, meff, gamma_t, kt)
    dampz, fsz = _spring_dashpot(sz2, vtrz, meff, gamma_t, kt)
    fs = math.sqrt(fsx * fsx + fsz * fsz)
    scale, keep, ratio = _coulomb(fs, ccel, r, mu, nonzero)
    sx3 = _rescaled_shear(sx2, dampx, inv_kt, keep, ratio)
    sz3 = _rescaled_shear(sz2, dampz, inv_kt, keep, ratio)
    fsx = fsx * scale
    fsz = fsz * scale

    fx = touch * (dx * ccel + fsx)
    fz = touch * (dz * ccel + fsz)
    tor = touch * rinv * (dx * fsz - dz * fsx)
    return fx, fz, tor, touch * sx3, touch * sz3, overlap


@njit(inline="always", cache=True)
def hooke_history_3d(dx, dy, dz, radsum, vrx, vry, vrz, wsx, wsy, wsz, meff, sx, sy, sz,
                     kn, kt, inv_kt, gamma_n, gamma_t, mu, dt, update):
    """The 3D law (spheres) for one pair: force of j on i; branch-free.

    LAMMPS ``pair_style gran/hooke/history`` with ``dampflag = 1`` in three
    dimensions, same conventions as :func:`hooke_history`. Parameters (float64
    scalars): ``dx, dy, dz`` = x_i - x_j [d]; ``radsum`` = r_i + r_j [d];
    ``vrx, vry, vrz`` = v_i - v_j [d/tau]; ``wsx, wsy, wsz`` = r_i omega_i + r_j
    omega_j [d/tau] (omega [1/tau]); ``meff`` [m]; ``sx, sy, sz`` the stored shear
    displacement [d] (the history of the pair as seen from i); ``kn, kt`` [mg/d],
    ``inv_kt`` = 1/kt; ``gamma_n, gamma_t`` [1/tau]; ``mu``; ``dt`` [tau]; ``update``
    1.0 to advance the history, 0.0 not to (LAMMPS' setup force call).

    With n = r_ij / r: v_t = v_r - (v_r.n) n, relative velocity of the contact
    point v_tr = v_t + r_ij x (r_i omega_i + r_j omega_j) / r; the history advances
    by v_tr dt and is projected back onto the tangent plane, s -= (s.n) n (both only
    when ``update``); F_t = -(kt s + m_eff gamma_t v_tr), rescaled to mu |F_n| when
    larger (the history with it, keeping the damping part; F_t = 0 when the history
    is the zero vector, as LAMMPS).

    Returns ``(fx, fy, fz, tx, ty, tz, sx_new, sy_new, sz_new, overlap)``: the force
    on i [mg] (on j its negative); ``t = r_ij x F_t / r`` [mg], such that
    torque_i -= r_i t and torque_j -= r_j t [mg d]; the new history (0 when not
    touching) [d]; the overlap [d] (negative when apart).
    """
    rsq = dx * dx + dy * dy + dz * dz
    r = math.sqrt(rsq)
    rinv = 1.0 / r
    rsqinv = rinv * rinv
    overlap = radsum - r
    touch = 1.0 * (overlap > 0.0)

    vnnr = vrx * dx + vry * dy + vrz * dz
    vtx = vrx - dx * vnnr * rsqinv
    vty = vry - dy * vnnr * rsqinv
    vtz = vrz - dz * vnnr * rsqinv
    wrx = wsx * rinv
    wry = wsy * rinv
    wrz = wsz * rinv

    ccel = _normal_coeff(kn, overlap, rinv, meff, gamma_n, vnnr, rsqinv)

    # v_t + r_ij x w_r, written as LAMMPS does: v_t - (w_r x r_ij)
    vtrx = vtx - (dz * wry - dy * wrz)
    vtry = vty - (dx * wrz - dz * wrx)
    vtrz = vtz - (dy * wrx - dx * wry)

    sx1 = sx + update * vtrx * dt
    sy1 = sy + update * vtry * dt
    sz1 = sz + update * vtrz * dt
    nonzero = 1.0 * (sx1 * sx1 + sy1 * sy1 + sz1 * sz1 != 0.0)
    rsht = (sx1 * dx + sy1 * dy + sz1 * dz) * rsqinv
    sx2 = sx1 - update * rsht * dx
    sy2 = sy1 - update * rsht * dy
    sz2 = sz1 - update * rsht * dz

    dampx, fsx = _spring_dashpot(sx2, vtrx, meff, gamma_t, kt)
    dampy, fsy = _spring_dashpot(sy2, vtry, meff, gamma_t, kt)
    dampz, fsz = _spring_dashpot(sz2, vtrz, meff, gamma_t, kt)
    fs = math.sqrt(fsx * fsx + fsy * fsy + fsz * fsz)
    scale, keep, ratio = _coulomb(fs, ccel, r, mu, nonzero)
    sx3 = _rescaled_shear(sx2, dampx, inv_kt, keep, ratio)
    sy3 = _rescaled_shear(sy2, dampy, inv_kt, keep, ratio)
    sz3 = _rescaled_shear(sz2, dampz, inv_kt, keep, ratio)
    fsx = fsx * scale
    fsy = fsy * scale
    fsz = fsz * scale

    fx = touch * (dx * ccel + fsx)
    fy = touch * (dy * ccel + fsy)
    fz = touch * (dz * ccel + fsz)
    tx = touch * rinv * (dy * fsz - dz * fsy)
    ty = touch * rinv * (dz * fsx - dx * fsz)
    tz = touch * rinv * (dx * fsy - dy * fsx)
    return (fx, fy, fz, tx, ty, tz, touch * sx3, touch * sy3, touch * sz3, overlap)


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
