"""Free-spot search for grains put back at the top (the hot loop of
:func:`hopperjam.protocol.discharge.place_at_top`)."""
from numba import njit


@njit(cache=True)
def first_clear(x, z, radius, xs, zs, r, skip, clearance):
    """Index of the first candidate centre (xs[k], zs[k]) [d] where a disc of radius
    ``r`` [d] overlaps no particle, keeping ``clearance`` [d] to each; -1 if none.

    ``x, z, radius`` (N,) [d] the particles; ``xs, zs`` (K,) the candidates;
    particle ``skip`` (the grain being placed) is ignored. A candidate is clear when
    (x_j - xs)^2 + (z_j - zs)^2 > (r_j + r + clearance)^2 for every other j.
    """
    n = x.shape[0]
    for k in range(xs.shape[0]):
        cx = xs[k]
        cz = zs[k]
        clear = True
        for j in range(n):
            if j == skip:
                continue
            dx = x[j] - cx
            dz = z[j] - cz
            s = radius[j] + r + clearance
            if not (dx * dx + dz * dz > s * s):
                clear = False
                break
        if clear:
            return k
    return -1
