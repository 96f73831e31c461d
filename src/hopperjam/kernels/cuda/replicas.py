"""CUDA kernels of the replica engine: R independent hoppers in one flat layout.

Units: d, m, tau = sqrt(d/g). Everything is float64, so that the contact law gives
the CPU engine's numbers to round-off.

Layout (structure of arrays, one thread per particle, coalesced):

* per particle, shape (N,) with N = sum of the replicas' sizes: ``x, z, vx, vz, w``
  (omega), ``fx, fz, tq`` (torque), ``rad``, ``inv_m``, ``inv_I`` (0 for frozen
  particles), ``gf`` (gravity force, -m g for grains, 0 for frozen), ``frozen``
  (int8, kind != GRAIN), ``x0, z0`` (positions at the last list build), ``rep``
  (int32, the particle's replica); replica r owns the particles
  ``roff[r] <= i < roff[r + 1]``.
* full neighbour list, fixed capacity K per particle, shape (K, N) so that
  thread i reads ``nbr[k, i]`` next to thread i+1's: ``nnb`` (N,), ``nbr``
  (int32, global indices, each row sorted by j), ``sx, sz`` the shear history of
  the pair as seen from i (for the pair (j, i) it is exactly the negative). A pair
  (i, j) is listed when |x_i - x_j| < r_i + r_j + skin and not both are frozen,
  as in :mod:`hopperjam.kernels.neighbors`.
* cells per replica (cell size >= 2 r_max + skin, the replica's box), flat over
  replicas with offsets ``coff``; fixed capacity C per cell: ``ccount`` (NC,),
  ``cslot`` (NC * C,) particle indices. Counts are zero except between the binning
  and the force kernel of a step that rebuilds (which zeroes them again).
* per replica (R,): ``steps`` (2, R) int64, the step counter in two copies that
  alternate from one loop iteration to the next (parity ``p``): kernels read
  ``steps[p]`` and one thread per replica writes ``steps[1 - p]``, so that no
  kernel writes what its other threads read; ``target`` (R,) the step to reach;
  ``need`` (2, R) the rebuild flags, with the same alternation; ``status`` (R,)
  OK or the first failure; ``info`` (R,) the failing particle (global index);
  ``exits`` (R,) grains that crossed z = ``zexit[r]`` downward.

Why one thread per particle over a full list (each pair's law evaluated twice)
rather than one thread per pair with atomic adds: no atomics, and each particle
sums its forces in a fixed order (its neighbours sorted by index), so a run is
deterministic; the law is exactly antisymmetric in IEEE arithmetic (every term
changes sign exactly when i and j are swapped), so the two copies of a pair's
history stay exact negatives of each other and Newton's third law holds exactly
for every pair.

One step of the loop (velocity Verlet, LAMMPS ``fix nve/sphere`` order, as
:mod:`hopperjam.kernels.step`), for the replicas with steps[p] < target and status
OK; the first half kick and drift of a run's first step is :func:`k_start`:

1. :func:`k_bin` and :func:`k_build`: only replicas whose ``need[p]`` is set (some
   particle moved more than skin/2 since the last build): bin into cells, build
   each particle's list, sort it, carry the history of pairs still listed;
2. :func:`k_forces`: contact forces (the shared law) and gravity;
3. :func:`k_finish`: half kick, step + 1; unless that was the last step, the next
   step's half kick and drift, the skin check (sets ``need[1 - p]``), the box check
   and the exit count.

Checked without a GPU (numba-cuda 0.30.4, NVVM/ptxas of CUDA 12.9, sm_90): every kernel
compiles; k_forces uses 118 registers per thread, the others 24-64, no spills (the
protocol's k_scan, k_scan_reset and k_contact_count: 30, 24 and 30). NVVM
contracts multiply-adds into FMAs, so on a GPU the law agrees with the CPU engine to
round-off rather than bit for bit (the simulator runs the Python source: bit for bit in
the two-grain tests); the law stays exactly antisymmetric, since both threads of a
pair run the same instructions on exactly negated inputs.

Overflow of a cell or of a neighbour row sets the replica's status to
CELL_OVERFLOW / NB_OVERFLOW and records the size needed (``grow``): the replica
stops where it is (drifted, list not rebuilt) until the host grows the buffers
and clears the status; the rebuild is then redone from the same positions, which
gives the same list and history (building is idempotent).
"""
from numba import cuda

from ..contact import hooke_history
from ..step import P_DT, P_GN, P_GT, P_HALFSKIN, P_KN, P_KT, P_MU, P_OVMAX

#: the contact law of :mod:`hopperjam.kernels.contact`, compiled for the device from
#: the same Python source (one law for both engines)
law = cuda.jit(device=True)(hooke_history.py_func)

OK, CELL_OVERFLOW, NB_OVERFLOW, BAD_POSITION, BAD_OVERLAP = 0, 1, 2, 3, 4
STATUS_NAMES = ("ok", "cell overflow", "neighbour overflow", "bad position", "bad overlap")

#: gate modes: MODE_LOOP acts on replicas with steps[p] < target; MODE_SELECT on
#: replicas with sel[r] != 0 (setup force call, list build outside the loop)
MODE_LOOP, MODE_SELECT = 0, 1

#: replica box array ``box`` (R, 4): xlo, xhi, zlo, zhi [d]; cell grid ``grid``
#: (R, 4): x origin, z origin, cell width, cell height [d]; ``ngrid`` (R, 2): ncx, ncz


@cuda.jit(device=True)
def _active(r, p, mode, steps, target, status, sel):
    if status[r] != OK:
        return False
    if mode == MODE_LOOP:
        return steps[p, r] < target[r]
    return sel[r] != 0


@cuda.jit(device=True)
def _kick(i, vx, vz, w, fx, fz, tq, inv_m, inv_I, hdt):
    vx[i] = vx[i] + hdt * fx[i] * inv_m[i]
    vz[i] = vz[i] + hdt * fz[i] * inv_m[i]
    w[i] = w[i] + hdt * tq[i] * inv_I[i]


@cuda.jit(device=True)
def _drift(i, r, pn, x, z, vx, vz, inv_m, x0, z0, box, zexit, prm, need, status, info, exits):
    """x += dt v; the skin check (need[pn, r]), the box check and the exit count."""
    dt = prm[P_DT]
    zold = z[i]
    xi = x[i] + dt * vx[i]
    zi = z[i] + dt * vz[i]
    x[i] = xi
    z[i] = zi
    ddx = xi - x0[i]
    ddz = zi - z0[i]
    hs = prm[P_HALFSKIN]
    if ddx * ddx + ddz * ddz > hs * hs:
        need[pn, r] = 1
    if inv_m[i] > 0.0:
        inside = (xi >= box[r, 0]) and (xi <= box[r, 1]) and (zi >= box[r, 2]) and (zi <= box[r, 3])
        if not inside:
            status[r] = BAD_POSITION
            cuda.atomic.min(info, r, i)
        if zold >= zexit[r] and zi < zexit[r]:
            cuda.atomic.add(exits, r, 1)


@cuda.jit
def k_start(p, x, z, vx, vz, w, fx, fz, tq, inv_m, inv_I, x0, z0, rep, steps, target, status,
            info, need, box, zexit, exits, prm):
    """First half of a run's first step: half kick and drift (sets need[p])."""
    i = cuda.grid(1)
    if i >= x.shape[0]:
        return
    r = rep[i]
    if status[r] != OK or steps[p, r] >= target[r]:
        return
    _kick(i, vx, vz, w, fx, fz, tq, inv_m, inv_I, 0.5 * prm[P_DT])
    _drift(i, r, p, x, z, vx, vz, inv_m, x0, z0, box, zexit, prm, need, status, info, exits)


@cuda.jit
def k_bin(p, mode, x, z, rep, steps, target, status, sel, need, grid, ngrid, coff, ccount,
          cslot, grow):
    """Put the particles of the replicas to rebuild into their cells (atomic slots)."""
    i = cuda.grid(1)
    if i >= x.shape[0]:
        return
    r = rep[i]
    if need[p, r] == 0 or not _active(r, p, mode, steps, target, status, sel):
        return
    ncx = ngrid[r, 0]
    ncz = ngrid[r, 1]
    cx = min(max(int((x[i] - grid[r, 0]) / grid[r, 2]), 0), ncx - 1)
    cz = min(max(int((z[i] - grid[r, 1]) / grid[r, 3]), 0), ncz - 1)
    c = coff[r] + cz * ncx + cx
    cap = cslot.shape[0] // ccount.shape[0]
    s = cuda.atomic.add(ccount, c, 1)
    if s < cap:
        cslot[c * cap + s] = i
    else:
        status[r] = CELL_OVERFLOW
        cuda.atomic.max(grow, 0, s + 1)


@cuda.jit
def k_build(p, mode, x, z, rad, frozen, rep, steps, target, status, sel, need, grid, ngrid,
            coff, ccount, cslot, skin, nnb, nbr, sx, sz, tnbr, tsx, tsz, x0, z0, grow):
    """Each particle's new neighbour row, sorted by index, with the history of the
    pairs it had (matched by index; pairs no longer listed lose it)."""
    i = cuda.grid(1)
    if i >= x.shape[0]:
        return
    r = rep[i]
    if need[p, r] == 0 or not _active(r, p, mode, steps, target, status, sel):
        return
    K = nbr.shape[0]
    ncx = ngrid[r, 0]
    ncz = ngrid[r, 1]
    cap = cslot.shape[0] // ccount.shape[0]
    xi = x[i]
    zi = z[i]
    ri = rad[i]
    fi = frozen[i]
    cx = min(max(int((xi - grid[r, 0]) / grid[r, 2]), 0), ncx - 1)
    cz = min(max(int((zi - grid[r, 1]) / grid[r, 3]), 0), ncz - 1)
    cnt = 0
    for oz in range(-1, 2):
        nz = cz + oz
        if nz < 0 or nz >= ncz:
            continue
        for ox in range(-1, 2):
            nx = cx + ox
            if nx < 0 or nx >= ncx:
                continue
            c = coff[r] + nz * ncx + nx
            for s in range(min(ccount[c], cap)):
                j = cslot[c * cap + s]
                if j == i or (fi != 0 and frozen[j] != 0):
                    continue
                dx = xi - x[j]
                dz = zi - z[j]
                cut = ri + rad[j] + skin
                if dx * dx + dz * dz < cut * cut:
                    if cnt < K:
                        tnbr[cnt, i] = j
                    cnt += 1
    if cnt > K:
        status[r] = NB_OVERFLOW
        cuda.atomic.max(grow, 1, cnt)
        return
    # insertion sort of the row by neighbour index (fixed summation order)
    for a in range(1, cnt):
        v = tnbr[a, i]
        b = a - 1
        while b >= 0 and tnbr[b, i] > v:
            tnbr[b + 1, i] = tnbr[b, i]
            b -= 1
        tnbr[b + 1, i] = v
    # carry the history: both rows are sorted, merge
    a = 0
    nold = nnb[i]
    for k in range(cnt):
        j = tnbr[k, i]
        while a < nold and nbr[a, i] < j:
            a += 1
        if a < nold and nbr[a, i] == j:
            tsx[k, i] = sx[a, i]
            tsz[k, i] = sz[a, i]
        else:
            tsx[k, i] = 0.0
            tsz[k, i] = 0.0
    for k in range(cnt):
        nbr[k, i] = tnbr[k, i]
        sx[k, i] = tsx[k, i]
        sz[k, i] = tsz[k, i]
    nnb[i] = cnt
    x0[i] = xi
    z0[i] = zi


@cuda.jit
def k_forces(p, mode, update, x, z, vx, vz, w, fx, fz, tq, rad, inv_m, gf, rep, steps, target,
             status, info, sel, need, grid, ngrid, coff, ccount, nnb, nbr, sx, sz, prm, record, rfx,
             rfz, rov):
    """Contact forces on each particle from its row (the shared law), plus gravity.

    ``update`` 1.0 advances the history, 0.0 not (the setup call). With ``record``
    the per-neighbour force on i (rfx, rfz) and overlap (rov) are kept, on the last
    step of a run only. Also (threads over cells / replicas): clears the cell counts
    of the replicas that rebuilt and the rebuild flags need[1 - p].
    Launch with at least max(N, R) threads.
    """
    i = cuda.grid(1)
    if i < target.shape[0]:
        need[1 - p, i] = 0
    if i >= x.shape[0]:
        return
    r = rep[i]
    if need[p, r] != 0:
        # every count > 0 of this replica came from a particle binned in that cell at
        # these positions, so each particle zeroes its own cell (benign equal writes)
        ncx = ngrid[r, 0]
        cx = min(max(int((x[i] - grid[r, 0]) / grid[r, 2]), 0), ncx - 1)
        cz = min(max(int((z[i] - grid[r, 1]) / grid[r, 3]), 0), ngrid[r, 1] - 1)
        ccount[coff[r] + cz * ncx + cx] = 0
    if not _active(r, p, mode, steps, target, status, sel):
        return
    kn = prm[P_KN]
    kt = prm[P_KT]
    inv_kt = 1.0 / kt
    gn = prm[P_GN]
    gt = prm[P_GT]
    mu = prm[P_MU]
    dt = prm[P_DT]
    ovmax = prm[P_OVMAX]
    keep = record != 0 and (mode != MODE_LOOP or steps[p, r] + 1 == target[r])
    xi = x[i]
    zi = z[i]
    vxi = vx[i]
    vzi = vz[i]
    ri = rad[i]
    rwi = ri * w[i]
    imi = inv_m[i]
    ax = 0.0
    az = 0.0
    at = 0.0
    bad = False
    for k in range(nnb[i]):
        j = nbr[k, i]
        f1, f2, tor, s1, s2, ov = law(
            xi - x[j], zi - z[j], ri + rad[j], vxi - vx[j], vzi - vz[j], rwi + rad[j] * w[j],
            1.0 / (imi + inv_m[j]), sx[k, i], sz[k, i], kn, kt, inv_kt, gn, gt, mu, dt, update)
        sx[k, i] = s1
        sz[k, i] = s2
        ax += f1
        az += f2
        at -= ri * tor
        if ov > ovmax:
            bad = True
        if keep:
            rfx[k, i] = f1
            rfz[k, i] = f2
            rov[k, i] = ov
    fx[i] = ax
    fz[i] = gf[i] + az
    tq[i] = at
    if bad:
        status[r] = BAD_OVERLAP
        cuda.atomic.min(info, r, i)


@cuda.jit
def k_finish(p, x, z, vx, vz, w, fx, fz, tq, inv_m, inv_I, x0, z0, rep, roff, steps, target,
             status, info, need, box, zexit, exits, prm):
    """End of a step (half kick, step + 1) and, unless it was the replica's last,
    the first half of the next (half kick, drift, checks into need[1 - p])."""
    i = cuda.grid(1)
    if i >= x.shape[0]:
        return
    r = rep[i]
    run = status[r] == OK and steps[p, r] < target[r]
    if i == roff[r]:
        steps[1 - p, r] = steps[p, r] + (1 if run else 0)
    if not run:
        return
    hdt = 0.5 * prm[P_DT]
    _kick(i, vx, vz, w, fx, fz, tq, inv_m, inv_I, hdt)
    if steps[p, r] + 1 < target[r]:
        _kick(i, vx, vz, w, fx, fz, tq, inv_m, inv_I, hdt)
        _drift(i, r, 1 - p, x, z, vx, vz, inv_m, x0, z0, box, zexit, prm, need, status, info,
               exits)


# ------------------------------------------------------------ protocol scan
#: the discharge protocol's per-check question, answered on the device (one thread per
#: particle, all replicas at once) so that the host downloads a few numbers per replica
#: instead of its state (:meth:`hopperjam.engines.cuda.ReplicaEngine.discharge_scan`).
#: Per replica r with ``son[r]`` set: ``zb[r]`` the exit line, ``zg[r]`` the line below
#: which a grain is put back, ``nor[r]`` orifices with rest regions ``oreg[r, o]`` =
#: (left, right, height) [d]. Out: ``si[r, 0]`` grains with z < zb (their local indices
#: in ``si[r, 2:]`` as far as there is room, in ``sf[r, nomax:]`` their x), ``si[r, 1]``
#: grains with z < zg, ``sf[r, o]`` the largest v^2 [(d/tau)^2] of the grains with
#: left < x < right and 0 < z < height (0 when there are none).


@cuda.jit
def k_scan_reset(son, si, sf, nomax):
    """Zero the counters and v^2 maxima of the replicas to scan (one thread per replica)."""
    r = cuda.grid(1)
    if r >= son.shape[0] or son[r] == 0:
        return
    si[r, 0] = 0
    si[r, 1] = 0
    for o in range(nomax):
        sf[r, o] = 0.0


@cuda.jit
def k_scan(x, z, vx, vz, frozen, rep, roff, son, zb, zg, nor, oreg, si, sf, nomax):
    """The protocol scan of every grain of the replicas with son[r] set (see above)."""
    i = cuda.grid(1)
    if i >= x.shape[0] or frozen[i] != 0:
        return
    r = rep[i]
    if son[r] == 0:
        return
    xi = x[i]
    zi = z[i]
    if zi < zb[r]:
        k = cuda.atomic.add(si, (r, 0), 1)
        cap = si.shape[1] - 2
        if k < cap:
            si[r, 2 + k] = i - roff[r]
            sf[r, nomax + k] = xi
    if zi < zg[r]:
        cuda.atomic.add(si, (r, 1), 1)
    if zi <= 0.0:
        return
    for o in range(nor[r]):
        if xi > oreg[r, o, 0] and xi < oreg[r, o, 1] and zi < oreg[r, o, 2]:
            cuda.atomic.max(sf, (r, o), vx[i] * vx[i] + vz[i] * vz[i])


@cuda.jit
def k_contact_count(a, nnb, rov, out):
    """Touching contacts (overlap > 0 at the last force evaluation with pairs recorded)
    of particles a .. a + out.size - 1, into out (local index)."""
    k = cuda.grid(1)
    if k >= out.shape[0]:
        return
    i = a + k
    c = 0
    for m in range(nnb[i]):
        if rov[m, i] > 0.0:
            c += 1
    out[k] = c
