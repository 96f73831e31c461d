"""Cell list and Verlet (half) neighbour list with fixed-capacity buffers.

A pair (i, j) enters the list when |x_i - x_j| < r_i + r_j + skin and not both
particles are frozen. Particles are first sorted by cell (the returned
permutation), so that the pairs of a cell touch neighbouring memory. The list
is rebuilt (by the engine) when some particle has moved more than skin/2 since
the last build, exactly LAMMPS' ``neigh_modify check yes`` rule, so no contact
can be missed in between.
"""
import numpy as np
from numba import njit


@njit(cache=True)
def cell_grid(xlo, xhi, zlo, zhi, cell):
    """Number of cells along x and z for cells at least ``cell`` wide."""
    ncx = max(1, int((xhi - xlo) / cell))
    ncz = max(1, int((zhi - zlo) / cell))
    return ncx, ncz


@njit(cache=True)
def sort_by_cell(cid, ncell):
    """Counting sort of particles by their cell index ``cid`` (N,) in 0 .. ncell-1 (2D
    and 3D lists alike). Returns (perm, cell_start): ``perm[k]`` the old index of the
    k-th particle in cell order, ``cell_start`` (ncell + 1,) offsets."""
    n = cid.shape[0]
    count = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        count[cid[i] + 1] += 1
    for c in range(ncell):
        count[c + 1] += count[c]
    start = count.copy()
    fill = count[:ncell].copy()
    perm = np.empty(n, np.int64)
    for i in range(n):
        c = cid[i]
        perm[fill[c]] = i
        fill[c] += 1
    return perm, start


@njit(cache=True)
def pair_rows(pi, npairs, n):
    """Row offsets (n + 1,) of a half list sorted by its first particle: the pairs of
    particle a are ``row[a] .. row[a + 1] - 1``."""
    row = np.zeros(n + 1, np.int64)
    for k in range(npairs):
        row[pi[k] + 1] += 1
    for i in range(n):
        row[i + 1] += row[i]
    return row


@njit(cache=True, inline="always")
def find_pair(row, pj, a, b):
    """Where the pair (a, b) sits in a half list with rows ``row`` (:func:`pair_rows`):
    (index, 1.0) stored as (a, b), (index, -1.0) stored as (b, a) (its shear history
    is then the negative), (-1, 0.0) when it is not listed."""
    for q in range(row[a], row[a + 1]):
        if pj[q] == b:
            return q, 1.0
    for q in range(row[b], row[b + 1]):
        if pj[q] == a:
            return q, -1.0
    return -1, 0.0


@njit(cache=True)
def cell_sort(x, z, xlo, zlo, csx, csz, ncx, ncz):
    """Counting sort of particles by cell. Returns (perm, cell_start) with
    ``perm[k]`` the old index of the k-th particle in cell order and
    ``cell_start`` (ncx*ncz + 1,) offsets. Particles outside the grid go to the
    nearest edge cell."""
    n = x.shape[0]
    cid = np.empty(n, np.int64)
    for i in range(n):
        cx = int((x[i] - xlo) / csx)
        cz = int((z[i] - zlo) / csz)
        cx = min(max(cx, 0), ncx - 1)
        cz = min(max(cz, 0), ncz - 1)
        cid[i] = cz * ncx + cx
    return sort_by_cell(cid, ncx * ncz)


@njit(cache=True)
def build_pairs(x, z, radius, frozen, xlo, zlo, csx, csz, ncx, ncz, cell_start, skin,
                pi, pj):
    """Fill ``pi, pj`` (capacity P) with the half list of particles already sorted by
    cell. Returns the number of pairs found; if that exceeds P the buffers hold
    only the first P and the caller must grow them and call again (overflow)."""
    cap = pi.shape[0]
    npairs = 0
    n = x.shape[0]
    for i in range(n):
        cx = min(max(int((x[i] - xlo) / csx), 0), ncx - 1)
        cz = min(max(int((z[i] - zlo) / csz), 0), ncz - 1)
        xi = x[i]
        zi = z[i]
        ri = radius[i]
        fi = frozen[i]
        # half stencil: own cell (j > i), right, and the three cells above
        for s in range(5):
            if s == 0:
                ox, oz = 0, 0
            elif s == 1:
                ox, oz = 1, 0
            elif s == 2:
                ox, oz = -1, 1
            elif s == 3:
                ox, oz = 0, 1
            else:
                ox, oz = 1, 1
            nx = cx + ox
            nz = cz + oz
            if nx < 0 or nx >= ncx or nz >= ncz:
                continue
            c = nz * ncx + nx
            j0 = cell_start[c]
            if s == 0:
                j0 = i + 1
            for j in range(j0, cell_start[c + 1]):
                if fi and frozen[j]:
                    continue
                dx = xi - x[j]
                dz = zi - z[j]
                cut = ri + radius[j] + skin
                if dx * dx + dz * dz < cut * cut:
                    if npairs < cap:
                        pi[npairs] = i
                        pj[npairs] = j
                    npairs += 1
    return npairs


@njit(cache=True)
def transfer_history(old_pi, old_pj, old_sx, old_sz, old_n, inv_perm,
                     new_pi, new_pj, new_sx, new_sz, new_n, n):
    """Carry the shear history of still-listed pairs into a new list.

    ``inv_perm[old_index] = new_index``. A pair stored the other way round in the
    new list gets the negated history (the history is that of the first particle).
    Pairs that left the list (they are then apart by more than the skin) lose
    their history. Returns the number of contacts carried.
    """
    row = pair_rows(new_pi, new_n, n)
    for k in range(new_n):
        new_sx[k] = 0.0
        new_sz[k] = 0.0
    carried = 0
    for k in range(old_n):
        if old_sx[k] == 0.0 and old_sz[k] == 0.0:
            continue
        q, sign = find_pair(row, new_pj, inv_perm[old_pi[k]], inv_perm[old_pj[k]])
        if q >= 0:  # (sign * s is s or -s exactly)
            new_sx[q] = sign * old_sx[k]
            new_sz[q] = sign * old_sz[k]
            carried += 1
    return carried


@njit(cache=True)
def brute_force_pairs(x, z, radius, frozen, skin):
    """All pairs within r_i + r_j + skin, by brute force (for tests). Returns (P, 2)."""
    n = x.shape[0]
    out = []
    for i in range(n):
        for j in range(i + 1, n):
            if frozen[i] and frozen[j]:
                continue
            dx = x[i] - x[j]
            dz = z[i] - z[j]
            cut = radius[i] + radius[j] + skin
            if dx * dx + dz * dz < cut * cut:
                out.append((i, j))
    res = np.empty((len(out), 2), np.int64)
    for k in range(len(out)):
        res[k, 0] = out[k][0]
        res[k, 1] = out[k][1]
    return res
