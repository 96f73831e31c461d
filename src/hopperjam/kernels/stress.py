"""Per-particle contact virial (the hot loop of :mod:`hopperjam.measure.stress`).

For each touching pair (i, j) with r_ij = x_i - x_j [d] and F_ij the contact force
on i by j [mg], both particles get half of the pair's virial product:

    W_ab(i) += 1/2 r_ij,a F_ij,b,   W_ab(j) += 1/2 r_ij,a F_ij,b

(r_ji F_ji = r_ij F_ij, so the two halves are equal). This is how LAMMPS tallies the
per-atom virial of a pair style (``Pair::ev_tally_xyz`` with newton on: half to each
atom); ``compute stress/atom`` reports -W [mg d].
"""
from numba import njit


@njit(cache=True, error_model="numpy")
def pair_virial(pi, pj, fx, fz, x, z, wxx, wzz, wxz):
    """Add the pair virial to ``wxx, wzz, wxz`` (N,) [mg d] (zero them first).

    ``pi, pj`` (P,) particle indices; ``fx, fz`` (P,) force on ``pi`` by ``pj`` [mg];
    ``x, z`` (N,) positions at the force evaluation [d]. ``wxz`` is the x-z product
    r_x F_z (LAMMPS' xy component; for central and tangential forces alike it is
    the one LAMMPS stores, with r_z F_x not kept separately).
    """
    for k in range(pi.shape[0]):
        i = pi[k]
        j = pj[k]
        dx = x[i] - x[j]
        dz = z[i] - z[j]
        vxx = 0.5 * dx * fx[k]
        vzz = 0.5 * dz * fz[k]
        vxz = 0.5 * dx * fz[k]
        wxx[i] += vxx
        wzz[i] += vzz
        wxz[i] += vxz
        wxx[j] += vxx
        wzz[j] += vzz
        wxz[j] += vxz
