"""Flat-bottomed 2D hopper with one or more orifices, built of frozen particles.

Frame (lengths in d): x = 0 at the left side wall's inner surface, x = ``width``
at the right one; z vertical with the centres of the bottom-row particles at
z = 0.

* Side walls: one column each of touching frozen particles of the largest grain
  diameter 1+p (a rough wall), centres at x = -(1+p)/2 and width + (1+p)/2,
  at z = 0, (1+p), 2(1+p), ... up to the last centre <= ``wall_height``.
* Bottom: a row of frozen particles of the smallest diameter 1-p (a relatively
  smooth wall) at z = 0. Each solid segment [a, b] of the bottom (wall to
  orifice, orifice to orifice, orifice to wall) holds n = ceil((b-a)/(1-p))
  particles, evenly spaced, whose outer surfaces sit exactly at a and b, so the
  clear width of every orifice (between the surfaces of its two bounding
  bottom particles, along z = 0) is exactly ``D``.
* Plugs: every orifice is closed by frozen particles of kind PLUG (diameter
  1-p) spread evenly between its two bounding bottom particles, each
  overlapping its neighbours slightly so that no grain can pass. Their ids are
  in ``state.meta["plugs"] = {orifice_index: [pid, ...]}``; remove them to open.

Paper geometry (Kunte, Doshi & Orpe): height about 1.2 x width
(:data:`PAPER_HEIGHT_OVER_WIDTH`), polydispersity 15 % (:data:`PAPER_P`), width
more than twice the largest inter-orifice distance w studied; see
:func:`paper_hopper`.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .state import PLUG, WALL, State, unit_mean_mass_density

#: hopper height / width in the paper
PAPER_HEIGHT_OVER_WIDTH = 1.2
#: polydispersity in the paper (diameters uniform in [1-p, 1+p] d)
PAPER_P = 0.15
#: the paper's hopper is wider than this multiple of the largest w studied
PAPER_WIDTH_OVER_MAX_W = 2.0

#: free space [d] between a wall column's outer surface and the box edge
BOX_MARGIN_X = 2.0
#: default space [d] above the wall top in the box (``Hopper.top`` overrides)
BOX_MARGIN_TOP = 5.0
#: a fill's target height must stay this far [d] below the wall top
#: (:mod:`hopperjam.fill`; the config checks it)
FILL_TOP_CLEARANCE = 2.0
#: plug particles are spaced at this fraction of their diameter (slight overlap)
PLUG_SPACING_FRACTION = 0.98
#: tolerance used when counting how many bottom particles fill a segment
_EPS = 1e-9


from .errors import GeometryError  # noqa: E402  (defined with the other errors)


def _fmt(v):
    return f"{v:g}" if isinstance(v, (int, float, np.floating, np.integer)) else repr(v)


def disc_area_below(offset, radius):
    """Area [d^2] of a disc of ``radius`` [d] on the near side of a straight line at the
    signed distance ``offset`` [d] from its centre (the line's coordinate minus the
    centre's, along the line's normal): 0 for offset <= -radius, pi radius^2 for offset
    >= radius (a circular segment between). Broadcasts over arrays."""
    q = np.clip(offset / radius, -1.0, 1.0)
    return radius ** 2 * (np.arcsin(q) + q * np.sqrt(1.0 - q * q) + 0.5 * math.pi)


def mean_grain_area(p):
    """<pi d^2 / 4> for d uniform in [1-p, 1+p] [d^2]."""
    return 0.25 * math.pi * (1.0 + p * p / 3.0)


def n_grains_for(width, fill_height, p, packing_fraction=0.82):
    """The grains of a fill to ``fill_height`` [d] in a hopper ``width`` [d] wide,
    diameters uniform in [1-p, 1+p] d: packing_fraction * width * H / mean grain area,
    rounded (what :func:`hopperjam.fill.fill` inserts)."""
    return int(round(packing_fraction * width * fill_height / mean_grain_area(p)))


@dataclass(frozen=True)
class Hopper:
    """A flat-bottomed hopper; all lengths in d.

    ``width`` (L): inner width between the side walls' inner surfaces.
    ``wall_height``: height of the side walls above the bottom (z = 0).
    ``D``: clear orifice width (between the surfaces of the two bottom particles
    bounding the opening). ``n_orifices``; ``w``: edge-to-edge gap between
    adjacent orifices (centre-to-centre pitch w + D). ``centers``: explicit
    orifice centres measured from x = 0 (None: ``n_orifices`` orifices at pitch
    w + D placed symmetrically about width/2; when given, ``n_orifices`` must
    match or be left at 1 and ``w`` is ignored). ``p``: polydispersity.
    ``exit_depth``: the box extends this far below the bottom. ``top``: the
    box's upper edge (None: wall_height + :data:`BOX_MARGIN_TOP`).
    """

    width: float
    wall_height: float
    D: float
    n_orifices: int = 1
    w: float = 0.0
    centers: tuple | None = None
    p: float = PAPER_P
    exit_depth: float = 10.0
    top: float | None = None

    def __post_init__(self):
        if self.centers is not None:
            object.__setattr__(self, "centers", tuple(float(c) for c in self.centers))
            if self.n_orifices == 1 and len(self.centers) != 1:
                object.__setattr__(self, "n_orifices", len(self.centers))

    # ---------------------------------------------------------- validation
    def validate(self) -> None:
        """Raise :class:`GeometryError` (naming the field) if the hopper is invalid."""
        def bad(field, value, why):
            raise GeometryError(f"hopper.{field} = {_fmt(value)}: {why}", field=field, why=why)

        for f in ("width", "wall_height", "D", "w", "p", "exit_depth"):
            v = getattr(self, f)
            if not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                bad(f, v, "must be a finite number")
        if self.width <= 0:
            bad("width", self.width, "must be > 0")
        if self.wall_height <= 0:
            bad("wall_height", self.wall_height, "must be > 0")
        if self.D <= 0:
            bad("D", self.D, "must be > 0")
        if not (0 <= self.p < 1):
            bad("p", self.p, "must be in [0, 1)")
        if self.w < 0:
            bad("w", self.w, "must be >= 0")
        if self.exit_depth <= 0:
            bad("exit_depth", self.exit_depth, "must be > 0")
        if not isinstance(self.n_orifices, (int, np.integer)) or isinstance(self.n_orifices, bool):
            bad("n_orifices", self.n_orifices, "must be an integer")
        if self.n_orifices < 1:
            bad("n_orifices", self.n_orifices, "must be >= 1")
        if self.top is not None and not (self.top > self.wall_height):
            bad("top", self.top, f"must be > wall_height = {_fmt(self.wall_height)}")
        if self.centers is not None:
            c = self.centers
            if len(c) != self.n_orifices:
                bad("centers", c, f"has {len(c)} entries but n_orifices = {self.n_orifices}")
            if not all(math.isfinite(v) for v in c):
                bad("centers", c, "must be finite")
            if any(c[i + 1] <= c[i] for i in range(len(c) - 1)):
                bad("centers", c, "must be strictly increasing")
        dmin = 1.0 - self.p
        edges = self._edges()
        field = "centers" if self.centers is not None else "w"
        for i in range(len(edges) - 1):
            gap = edges[i + 1, 0] - edges[i, 1]
            val = self.centers if self.centers is not None else self.w
            if gap <= 0:
                bad(field, val, f"orifices {i} and {i + 1} overlap (gap {gap:g} d)")
            if gap < dmin - _EPS:
                bad(field, val, f"gap {gap:g} d between orifices {i} and {i + 1} cannot hold "
                                f"one bottom particle (diameter {dmin:g} d)")
        # orifices laid out from D and w (centred): say what width they need, since the
        # value changed may have been D or w rather than the width
        span = edges[-1, 1] - edges[0, 0]
        n = len(edges)
        laid = "D" if n == 1 else f"{n} D + " + ("w" if n == 2 else f"{n - 1} w")
        need = "" if self.centers is not None else (
            f" (the orifices span {laid} = {span:g} d: the width must be at least "
            f"{_fmt(span + 2.0)} d, or {'D' if n == 1 else 'D or w'} smaller)")
        what = "centers" if self.centers is not None else "width"
        if edges[0, 0] < 1.0 - _EPS:
            bad(what, getattr(self, what),
                f"orifice 0's left edge x = {edges[0, 0]:g} d is closer than 1 d to the left "
                f"wall{need}")
        if edges[-1, 1] > self.width - 1.0 + _EPS:
            bad(what, getattr(self, what),
                f"orifice {len(edges) - 1}'s right edge x = {edges[-1, 1]:g} d is closer than "
                f"1 d to the right wall (x = {_fmt(self.width)}){need}")

    # ---------------------------------------------------------- orifices
    def _centers(self):
        if self.centers is not None:
            return np.asarray(self.centers, dtype=np.float64)
        n = int(self.n_orifices)
        pitch = self.w + self.D
        return 0.5 * self.width + (np.arange(n) - 0.5 * (n - 1)) * pitch

    def _edges(self):
        c = self._centers()
        return np.stack([c - 0.5 * self.D, c + 0.5 * self.D], axis=1)

    def orifice_centers(self) -> np.ndarray:
        """(n,) x of the orifice centres [d]."""
        return self._centers()

    def orifice_edges(self) -> np.ndarray:
        """(n, 2) x of the left and right clear edges of every orifice [d]."""
        return self._edges()

    # ---------------------------------------------------------- box
    @property
    def wall_diameter(self):
        return 1.0 + self.p

    @property
    def bottom_diameter(self):
        return 1.0 - self.p

    @property
    def box(self):
        """(xlo, xhi, zlo, zhi) of the simulation box [d]."""
        dw = self.wall_diameter
        zhi = self.top if self.top is not None else self.wall_height + BOX_MARGIN_TOP
        return (-dw - BOX_MARGIN_X, self.width + dw + BOX_MARGIN_X, -float(self.exit_depth),
                float(zhi))

    def as_dict(self):
        d = asdict(self)
        if d["centers"] is not None:
            d["centers"] = list(d["centers"])
        return d


def paper_hopper(D, w, n_orifices=2, *, w_max=None, margin=5.0, p=PAPER_P, **kw) -> Hopper:
    """A hopper with the paper's proportions: width = 2 * max(w_max, w) + the
    orifices (n D) + 2 ``margin`` (so more than twice the largest w), and
    wall_height = 1.2 x width."""
    wm = float(w if w_max is None else max(w_max, w))
    width = PAPER_WIDTH_OVER_MAX_W * wm + n_orifices * D + 2.0 * margin
    return Hopper(width=width, wall_height=PAPER_HEIGHT_OVER_WIDTH * width, D=D,
                  n_orifices=n_orifices, w=w, p=p, **kw)


def _segment(a, b, diameter):
    """Centres of particles of ``diameter`` filling [a, b] with outer surfaces at a, b."""
    r = 0.5 * diameter
    length = b - a
    n = max(1, int(math.ceil(length / diameter - _EPS)))
    if n == 1:
        return np.array([0.5 * (a + b)])
    return np.linspace(a + r, b - r, n)


def _column(x, top, diameter):
    n = int(math.floor(top / diameter + _EPS)) + 1
    return np.full(n, x), diameter * np.arange(n)


def build_walls(h: Hopper, convention="disc", density=None) -> State:
    """The frozen hopper (walls, bottom row, closed plugs) as a :class:`State`.

    Order of the particles (and pids): left wall column (bottom to top), right
    wall column, bottom row (left to right), plugs (orifice by orifice).
    ``meta``: ``plugs`` {orifice index: [pids]}, ``orifices`` (edges as a list
    of [left, right]), ``hopper`` (the Hopper's fields), ``p``, ``convention``,
    ``density``.
    """
    h.validate()
    if density is None:
        density = unit_mean_mass_density(h.p, convention)
    dw, db = h.wall_diameter, h.bottom_diameter
    xs, zs, ds, ks = [], [], [], []

    def add(x, z, d, k):
        xs.append(np.asarray(x, float))
        zs.append(np.asarray(z, float))
        ds.append(np.full(len(xs[-1]), d))
        ks.append(np.full(len(xs[-1]), k, np.int8))

    add(*_column(-0.5 * dw, h.wall_height, dw), dw, WALL)
    add(*_column(h.width + 0.5 * dw, h.wall_height, dw), dw, WALL)
    edges = h.orifice_edges()
    bounds = [0.0] + [v for e in edges for v in e] + [float(h.width)]
    for a, b in zip(bounds[0::2], bounds[1::2]):
        xb = _segment(a, b, db)
        add(xb, np.zeros_like(xb), db, WALL)
    plugs = {}
    n0 = sum(len(x) for x in xs)
    for i, (a, b) in enumerate(edges):
        # between the centres of the two bounding bottom particles, a - r and b + r
        lo, hi = a - 0.5 * db, b + 0.5 * db
        nseg = int(math.ceil((hi - lo) / (PLUG_SPACING_FRACTION * db) - _EPS))
        xp = lo + (hi - lo) * np.arange(1, nseg) / nseg
        add(xp, np.zeros_like(xp), db, PLUG)
        plugs[i] = list(range(n0, n0 + len(xp)))
        n0 += len(xp)
    st = State.from_arrays(np.concatenate(xs), np.concatenate(zs), np.concatenate(ds),
                           np.concatenate(ks), density=density, convention=convention,
                           box=h.box)
    st.meta["plugs"] = plugs
    st.meta["orifices"] = edges.tolist()
    st.meta["hopper"] = h.as_dict()
    st.meta["p"] = float(h.p)
    st.meta["convention"] = convention
    st.meta["density"] = float(density)
    return st
