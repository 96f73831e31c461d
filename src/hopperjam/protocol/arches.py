"""The arch over a jammed orifice, found from a state's positions alone.

Definition (after To, Lai & Pak, PRL 86, 71 (2001) and Garcimartín, Zuriguel, Pugnaloni
& Janda, PRE 82, 031306 (2010): an arch is a chain of mutually touching grains across the
outlet whose two end grains rest on its edges): the **arch** of a jammed orifice is the
lowest chain of touching grains that spans it, from the frozen particle at its left edge
(the last bottom particle left of the opening) to one of the frozen particles right of
it. "Lowest" is made exact by tracing the boundary of the empty region under the arch:
starting at the left edge particle, the walk goes from particle to touching particle,
always taking the contact that turns most to the right (the first one counter-clockwise
from the direction it came from), which keeps the void below the orifice on its right;
it stops at the first frozen particle right of the opening. Grains it passes twice (a
grain that hangs from the arch, touching one arch grain only, or a loop) are cut out, so
the arch is a simple chain: each grain touches the next. Two particles touch when their
centres are closer than the sum of their radii (the engines' own rule: a positive
overlap). Frozen particles are ends only: the walk does not go from one frozen particle
to another.

Nothing here changes the state or draws a random number: the discharge calls it at each
confirmed jam and the run goes on bit for bit as without it.
"""
from __future__ import annotations

import math

import numpy as np

from ..state import GRAIN

#: how the arch was found: traced along the void's boundary, or none found (no chain of
#: touching grains spans the opening at the jam's confirmation)
METHODS = ("boundary", "none")


def _touching(x, z, r, cut):
    """Index pairs (i < j) of the discs (x, z, r) that overlap (centre distance below
    r_i + r_j); ``cut``: the largest possible r_i + r_j."""
    from scipy.spatial import cKDTree

    if x.size < 2:
        return np.zeros((0, 2), np.int64)
    pairs = cKDTree(np.column_stack((x, z))).query_pairs(cut, output_type="ndarray")
    if pairs.size == 0:
        return np.zeros((0, 2), np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    keep = np.hypot(x[i] - x[j], z[i] - z[j]) < r[i] + r[j]
    return pairs[keep]


def trace_arch(x, z, r, frozen, left, right, max_steps=None):
    """The arch over the opening (``left``, ``right``) [d] among the discs of centres
    ``x``, ``z`` and radii ``r`` (arrays of one length; ``frozen`` (N,) bool: walls and
    bottom, the rest grains), as the module text defines it: (indices of the arch's
    grains from left to right, index of its left support, index of its right support),
    or None where no chain of touching grains spans the opening."""
    x, z, r = (np.asarray(a, float) for a in (x, z, r))
    frozen = np.asarray(frozen, bool)
    left_bank = frozen & (x < left + 1e-9)
    right_bank = frozen & (x > right - 1e-9)
    # the starts: the frozen particles of the bottom row left of the opening, nearest
    # first (the edge particle, unless no grain rests on it)
    cand = np.flatnonzero(left_bank & (np.abs(z) < 0.5))  # (the bottom row: centres at z = 0)
    if cand.size == 0:
        return None
    pairs = _touching(x, z, r, 2.0 * float(r.max()))
    if pairs.size == 0:
        return None
    i, j = pairs[:, 0], pairs[:, 1]
    both_frozen = frozen[i] & frozen[j]
    i, j = i[~both_frozen], j[~both_frozen]
    nbrs = {}
    for a, b in zip(np.concatenate((i, j)).tolist(), np.concatenate((j, i)).tolist()):
        nbrs.setdefault(a, []).append(b)
    for start in cand[np.argsort(-x[cand], kind="stable")].tolist():
        if start not in nbrs:
            continue
        found = _trace_from(start, x, z, frozen, right_bank, nbrs, max_steps)
        if found is not None:
            return _trim(found, left_bank, right_bank, nbrs, x)
    return None


def _trim(found, left_bank, right_bank, nbrs, x):
    """The traced chain cut to the part that spans the opening: from its last grain that
    rests on a frozen particle left of the opening to the first one after it that rests on
    one right of it (grains lying on the bottom beside the opening, on the void's edge, are
    the arch's bases, not the arch); each end's support the frozen particle it touches
    nearest the opening."""
    chain, a, b = found
    on_left = [k for k, g in enumerate(chain) if any(left_bank[w] for w in nbrs[g])]
    k0 = on_left[-1] if on_left else 0
    k1 = next((k for k in range(k0, len(chain)) if any(right_bank[w] for w in nbrs[chain[k]])),
              len(chain) - 1)
    arch = chain[k0:k1 + 1]
    if on_left:
        a = max((w for w in nbrs[arch[0]] if left_bank[w]), key=lambda w: x[w])
    b = min((w for w in nbrs[arch[-1]] if right_bank[w]), key=lambda w: x[w])
    return arch, a, b


def _trace_from(start, x, z, frozen, right_bank, nbrs, max_steps):
    """The boundary walk of :func:`trace_arch` from the frozen particle ``start``:
    (chain, left support, right support) or None."""
    if max_steps is None:
        max_steps = 2 * sum(len(v) for v in nbrs.values()) + 16
    two_pi = 2.0 * math.pi
    node, back = start, -0.5 * math.pi  # as if arrived from below the opening
    chain, pos = [], {}
    support = start
    seen_edges = set()
    for _ in range(max_steps):
        best, best_turn = None, None
        for w in nbrs.get(node, ()):
            a = math.atan2(z[w] - z[node], x[w] - x[node])
            turn = (a - back) % two_pi
            if turn <= 1e-12:  # the way back comes last
                turn = two_pi
            if best_turn is None or turn < best_turn or (turn == best_turn and w < best):
                best, best_turn = w, turn
        if best is None:
            return None
        edge = (node, best)
        if edge in seen_edges:  # the walk goes round the same face again: no span
            return None
        seen_edges.add(edge)
        back = math.atan2(z[node] - z[best], x[node] - x[best])
        node = best
        if frozen[node]:
            if right_bank[node]:
                if not chain:
                    return None
                return chain, support, node
            # back on the bottom (or a wall) left of the opening: the arch starts again
            chain, pos = [], {}
            support = node
            continue
        if node in pos:  # a grain passed again: cut the loop or the branch out
            k = pos[node]
            for g in chain[k + 1:]:
                del pos[g]
            chain = chain[:k + 1]
        else:
            pos[node] = len(chain)
            chain.append(node)
    return None


def arch_geometry(x, z):
    """Span, height and aspect ratio of an arch whose grains' centres are ``x``, ``z``
    [d] (left to right): the span is the horizontal distance between the end grains'
    centres [d]; the height the largest height of a centre above the straight line
    through the end grains' centres [d] (measured vertically); the aspect ratio the
    height over half the span (Garcimartín et al. 2010; a semicircle's is 1). NaN where
    undefined (fewer than two grains, or no span)."""
    x, z = np.asarray(x, float), np.asarray(z, float)
    if x.size < 2:
        return math.nan, math.nan, math.nan
    span = float(x[-1] - x[0])
    if span <= 0.0:
        return span, math.nan, math.nan
    line = z[0] + (z[-1] - z[0]) * (x - x[0]) / span
    height = float(np.max(z - line))
    return span, height, height / (0.5 * span)


def arch_vectors(x, z):
    """The vectors between consecutive arch grains' centres (dx, dz) [d] and their angles
    [degrees] from the horizontal, in (-180, 180] (an arch from left to right: mostly
    between -90 and 90)."""
    x, z = np.asarray(x, float), np.asarray(z, float)
    dx, dz = np.diff(x), np.diff(z)
    return dx, dz, np.degrees(np.arctan2(dz, dx))


def find_jam_arch(state, edges):
    """The arch over the opening ``edges`` = (left, right) [d] of ``state`` (a
    :class:`~hopperjam.state.State`), as the module text defines it, among the particles
    near the opening. A dict: ``method`` ("boundary", or "none" where no spanning chain
    is found), ``grains`` (list of [pid, x, z, r] from left to right, [d]), ``supports``
    (the left and right frozen particles it rests on, [pid, x, z, r]), ``contacts`` (the
    overlaps [d] along the chain from the left support to the right one: one more than
    the grains), ``span``, ``height`` [d] and ``aspect`` (:func:`arch_geometry`). Reads
    the state only."""
    st = state
    left, right = float(edges[0]), float(edges[1])
    D = right - left
    near = ((st.x > left - D - 3.0) & (st.x < right + D + 3.0) & (st.z > -2.0)
            & (st.z < 3.0 * D + 4.0))
    idx = np.flatnonzero(near)
    x, z, r = st.x[idx], st.z[idx], st.radius[idx]
    frozen = st.kind[idx] != GRAIN
    found = trace_arch(x, z, r, frozen, left, right) if idx.size else None
    if found is None:
        return dict(method="none", grains=[], supports=[], contacts=[], span=math.nan,
                    height=math.nan, aspect=math.nan)
    chain, a, b = found
    pid = st.pid[idx]

    def row(k):
        return [int(pid[k]), float(x[k]), float(z[k]), float(r[k])]

    path = [a, *chain, b]
    contacts = [float(r[p] + r[q] - math.hypot(x[p] - x[q], z[p] - z[q]))
                for p, q in zip(path[:-1], path[1:])]
    span, height, aspect = arch_geometry(x[chain], z[chain])
    return dict(method="boundary", grains=[row(k) for k in chain],
                supports=[row(a), row(b)], contacts=contacts, span=span, height=height,
                aspect=aspect)
