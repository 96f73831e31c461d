"""3D cell list and Verlet (half) neighbour list with fixed-capacity buffers.

The 3D counterpart of :mod:`hopperjam.kernels.neighbors`, same rules: a pair (i, j)
is listed when |x_i - x_j| < r_i + r_j + skin [d] and not both are frozen;
particles are first sorted by cell (the returned permutation); the engine rebuilds
the list when a particle has moved more than skin/2 since the last build (LAMMPS'
``neigh_modify check yes``). Cells are numbered c = (cz * ncy + cy) * ncx + cx; the
half stencil is the own cell (j > i) and the 13 cells after it in that order.
"""
import numpy as np
from numba import njit

from .neighbors import find_pair, pair_rows, sort_by_cell


@njit(cache=True)
def cell_grid_3d(xlo, xhi, ylo, yhi, zlo, zhi, cell):
    """Number of cells along x, y, z for cells at least ``cell`` [d] wide."""
    return (max(1, int((xhi - xlo) / cell)), max(1, int((yhi - ylo) / cell)),
            max(1, int((zhi - zlo) / cell)))


@njit(cache=True, inline="always")
def _cell_of(v, lo, cs, nc):
    """Cell index along one axis, clamped to the grid (outside: the edge cell)."""
    return min(max(int((v - lo) / cs), 0), nc - 1)


@njit(cache=True)
def cell_sort_3d(x, y, z, lo, cs, nc):
    """Counting sort of particles by cell; ``lo, cs, nc`` (3,) the grid's lower corner
    [d], cell sizes [d] and counts. Returns (perm, cell_start): ``perm[k]`` the old
    index of the k-th particle in cell order, ``cell_start`` (ncell + 1,) offsets."""
    n = x.shape[0]
    cid = np.empty(n, np.int64)
    for i in range(n):
        cid[i] = ((_cell_of(z[i], lo[2], cs[2], nc[2]) * nc[1]
                   + _cell_of(y[i], lo[1], cs[1], nc[1])) * nc[0]
                  + _cell_of(x[i], lo[0], cs[0], nc[0]))
    return sort_by_cell(cid, nc[0] * nc[1] * nc[2])


@njit(cache=True)
def build_pairs_3d(x, y, z, radius, frozen, lo, cs, nc, cell_start, skin, pi, pj):
    """Fill ``pi, pj`` (capacity P) with the half list of particles sorted by cell.
    Returns the number of pairs found; if it exceeds P the buffers hold only the
    first P and the caller must grow them and build again (overflow)."""
    cap = pi.shape[0]
    npairs = 0
    ncx, ncy, ncz = nc[0], nc[1], nc[2]
    for i in range(x.shape[0]):
        cx = _cell_of(x[i], lo[0], cs[0], ncx)
        cy = _cell_of(y[i], lo[1], cs[1], ncy)
        cz = _cell_of(z[i], lo[2], cs[2], ncz)
        xi, yi, zi, ri, fi = x[i], y[i], z[i], radius[i], frozen[i]
        for s in range(14):  # s = 0: own cell; 1..13: (oz, oy, ox) after (0, 0, 0)
            q = s + 13  # index of the offset in {-1, 0, 1}^3, (oz + 1) * 9 + (oy + 1) * 3 + ox + 1
            oz = q // 9 - 1
            oy = (q // 3) % 3 - 1
            ox = q % 3 - 1
            nx, ny, nz = cx + ox, cy + oy, cz + oz
            if nx < 0 or nx >= ncx or ny < 0 or ny >= ncy or nz < 0 or nz >= ncz:
                continue
            c = (nz * ncy + ny) * ncx + nx
            j0 = i + 1 if s == 0 else cell_start[c]
            for j in range(j0, cell_start[c + 1]):
                if fi and frozen[j]:
                    continue
                dx = xi - x[j]
                dy = yi - y[j]
                dz = zi - z[j]
                cut = ri + radius[j] + skin
                if dx * dx + dy * dy + dz * dz < cut * cut:
                    if npairs < cap:
                        pi[npairs] = i
                        pj[npairs] = j
                    npairs += 1
    return npairs


@njit(cache=True)
def transfer_history_3d(old_pi, old_pj, old_s, old_n, inv_perm, new_pi, new_pj, new_s,
                        new_n, n):
    """Carry the shear history of still-listed pairs into a new list.

    ``old_s, new_s`` (3, P): the history (sx, sy, sz); ``inv_perm[old_index] =
    new_index``. A pair stored the other way round gets the negated history. Pairs
    that left the list lose theirs. Returns the number of contacts carried."""
    row = pair_rows(new_pi, new_n, n)
    for k in range(new_n):
        new_s[0, k] = 0.0
        new_s[1, k] = 0.0
        new_s[2, k] = 0.0
    carried = 0
    for k in range(old_n):
        if old_s[0, k] == 0.0 and old_s[1, k] == 0.0 and old_s[2, k] == 0.0:
            continue
        dest, sign = find_pair(row, new_pj, inv_perm[old_pi[k]], inv_perm[old_pj[k]])
        if dest >= 0:
            for c in range(3):
                new_s[c, dest] = sign * old_s[c, k]
            carried += 1
    return carried


@njit(cache=True)
def brute_force_pairs_3d(x, y, z, radius, frozen, skin):
    """All pairs within r_i + r_j + skin, not both frozen, by brute force (for tests).
    Returns (P, 2) with i < j."""
    n = x.shape[0]
    out = []
    for i in range(n):
        for j in range(i + 1, n):
            if frozen[i] and frozen[j]:
                continue
            dx = x[i] - x[j]
            dy = y[i] - y[j]
            dz = z[i] - z[j]
            cut = radius[i] + radius[j] + skin
            if dx * dx + dy * dy + dz * dz < cut * cut:
                out.append((i, j))
    res = np.empty((len(out), 2), np.int64)
    for k in range(len(out)):
        res[k, 0] = out[k][0]
        res[k, 1] = out[k][1]
    return res
