"""Arches: the statistics of the arches stored at each jam, and To, Lai & Pak's
restricted random-walk model of their formation.

* :class:`Arches`: from a :class:`~hopperjam.runs.Run`, a run folder or a study folder
  (every point), or hand-made arches: per arch the number of grains n, the span (the
  horizontal distance between the end grains' centres [d]), the height (the highest
  centre above the straight line through the end grains' centres [d]) and the aspect
  ratio (height over half the span: Garcimartín, Zuriguel, Pugnaloni & Janda, PRE 82,
  031306 (2010) find it close to 1), and the arch vectors (between consecutive arch
  grains' centres) with their angles' histogram. The arch itself is defined in
  :mod:`hopperjam.protocol.arches`.
* :class:`ArchWalk`: the model of To, Lai & Pak, PRL 86, 71 (2001) and To & Lai, PRE 66,
  011308 (2002), in the version stated on the class (the rules as this module applies
  them: read its text before comparing with the papers' numbers): an arch of
  monodisperse discs as a walk of unit steps whose angles are restricted by each disc's
  stability; the jamming probability J(D) of an orifice D wide, the distributions of the
  arch's number of discs and span.

Units: lengths in d (the grain or disc diameter), angles in degrees.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import AnalysisError
from .core import _Computed

#: the note for a run whose database holds no arch table
NO_ARCH_TABLE = ("written before arches were stored (results schema version 1, before "
                 "2026-12-24): no arches to read")


def arch_stats(x, z):
    """(n, span, height, aspect, angles) of one arch whose grains' centres are ``x``,
    ``z`` [d] from left to right: :func:`hopperjam.protocol.arches.arch_geometry` and the
    angles [degrees] of its arch vectors."""
    from ..protocol.arches import arch_geometry, arch_vectors

    span, height, aspect = arch_geometry(x, z)
    return len(x), span, height, aspect, arch_vectors(x, z)[2]


def _read_source(source):
    """[(D [d], arches list, label, note)] of a Run, a run folder or a study folder."""
    from ..runs import Run

    if isinstance(source, Run):
        return [(float(source.config.hopper.D), source.arches(), str(source.path),
                 None if source.has_arches else NO_ARCH_TABLE)]
    p = Path(source)
    if not p.is_dir():
        raise AnalysisError(f"{p}: no such folder")
    if (p / "points").is_dir():
        out = []
        for pj in sorted((p / "points").glob("*/point.json")):
            if not (pj.parent / "results.sqlite").is_file():
                continue
            try:
                m = json.loads(pj.read_text())
                D = float(m["D"])
            except (ValueError, KeyError, TypeError) as e:
                raise AnalysisError(f"{pj}: not a point.json that study run writes ({e})") from None
            arches, note = _read_db(pj.parent / "results.sqlite")
            out.append((D, arches, pj.parent.name, note))
        if not out:
            raise AnalysisError(f"{p}: no point of the study has results yet")
        return out
    run = Run.open(p)
    return _read_source(run)


def _read_db(db):
    """(arches, note) of the last run in the results database ``db``."""
    from ..store import Store

    with Store(db, read_only=True) as st:
        row = st.db.execute("SELECT run_id FROM runs ORDER BY run_id DESC LIMIT 1").fetchone()
        if row is None:
            return [], "no run"
        return st.arches(int(row[0])), (None if st.has_arches else NO_ARCH_TABLE)


class Arches(_Computed):
    """Statistics of the arches stored at the jams (:mod:`hopperjam.protocol.arches`).

    ``bins``: the arch-vector angle histogram's bins over [-90, 90] degrees.
    :meth:`compute` takes a :class:`~hopperjam.runs.Run`, a run folder or a study folder
    (its points' D from ``point.json``), or ``arches=`` a list of arch dicts (``grains``:
    [pid, x, z, r] rows from left to right; ``D`` per arch or ``D=`` for all). Arches
    where none was found (method "none") are counted (:attr:`n_missing`) and left out.

    :meth:`table`: one row per arch (D, avalanche, orifice, time [tau], n, span, height
    [d], aspect); :meth:`summary`: per D the count, the means and standard errors of n,
    span, height and aspect ratio, the median aspect ratio; :meth:`angle_histogram`: the
    arch vectors' angles; :attr:`notes`: why a source has no arches (a database written
    before they were stored)."""

    def __init__(self, bins: int = 18):
        self.bins = int(bins)

    def compute(self, source=None, *, arches=None, D=None):
        if (source is None) == (arches is None):
            raise AnalysisError("Arches.compute: give a run or study (source) or arches=")
        if arches is not None:
            groups = [(D, list(arches), "arches", None)]
        else:
            groups = _read_source(source)
        rows, angles, self.notes, self.n_missing = [], [], [], 0
        for d0, arch_list, label, note in groups:
            if note is not None:
                self.notes.append(f"{label}: {note}")
            for a in arch_list:
                if a.get("method", "boundary") == "none" or not a.get("grains"):
                    self.n_missing += 1
                    continue
                g = np.asarray(a["grains"], float)
                n, span, height, aspect, ang = arch_stats(g[:, 1], g[:, 2])
                dd = a.get("D", d0)
                rows.append(dict(D=math.nan if dd is None else float(dd),
                                 avalanche=a.get("avalanche"), orifice=a.get("orifice"),
                                 time=a.get("time"), n=int(n), span=span, height=height,
                                 aspect=aspect))
                angles.append((rows[-1]["D"], ang))
        self._rows = rows
        self._angles = angles
        return self._finish()

    def summary(self) -> list[dict]:
        """Per D: n_arches, mean and standard error of n, span, height, aspect ratio, and
        the median aspect ratio (arches of one grain, with no span, left out of the
        geometry's means)."""
        self._need()
        out = []
        for d0 in sorted({r["D"] for r in self._rows}, key=lambda v: (math.isnan(v), v)):
            sel = [r for r in self._rows if r["D"] == d0 or (math.isnan(d0) and math.isnan(r["D"]))]
            row = dict(D=d0, n_arches=len(sel))
            for k in ("n", "span", "height", "aspect"):
                v = np.array([r[k] for r in sel], float)
                v = v[np.isfinite(v)]
                row[f"{k}_mean"] = float(v.mean()) if v.size else math.nan
                row[f"{k}_err"] = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else math.nan
            a = np.array([r["aspect"] for r in sel], float)
            a = a[np.isfinite(a)]
            row["aspect_median"] = float(np.median(a)) if a.size else math.nan
            out.append(row)
        return out

    def angles(self, D=None) -> np.ndarray:
        """The arch vectors' angles [degrees] (of the arches at ``D``, or all)."""
        self._need()
        parts = [a for d0, a in self._angles if D is None or abs(d0 - D) < 1e-9]
        return np.concatenate(parts) if parts else np.zeros(0)

    def angle_histogram(self, D=None, density=True):
        """(bin edges [degrees], values) of the arch-vector angles over [-90, 90] in
        :attr:`bins` bins; ``density``: normalised to unit area [1/degree]."""
        ang = self.angles(D)
        edges = np.linspace(-90.0, 90.0, self.bins + 1)
        h, _ = np.histogram(np.clip(ang, -90.0, 90.0), bins=edges,
                            density=bool(density) and ang.size > 0)
        return edges, h

    def n_distribution(self, D=None):
        """(n values, fraction of the arches with that many grains) at ``D`` (or all)."""
        self._need()
        n = np.array([r["n"] for r in self._rows
                      if D is None or abs(r["D"] - D) < 1e-9], int)
        if n.size == 0:
            return np.zeros(0, int), np.zeros(0)
        vals, counts = np.unique(n, return_counts=True)
        return vals, counts / n.size

    def plot(self, ax=None, what="angles"):
        """``what``: "angles" (the arch-vector angle histogram per D), "n" (the fraction
        of arches with n grains per D) or "aspect" (aspect ratio against span)."""
        self._need()
        ax = self._axes(ax)
        Ds = sorted({r["D"] for r in self._rows if math.isfinite(r["D"])}) or [None]
        for d0 in Ds:
            lab = "" if d0 is None else f"D = {d0:g} d"
            if what == "angles":
                e, h = self.angle_histogram(d0)
                ax.step(e[:-1], h, where="post", label=lab)
                ax.set_xlabel("arch vector angle [deg]")
                ax.set_ylabel("density [1/deg]")
            elif what == "n":
                v, f = self.n_distribution(d0)
                ax.plot(v, f, "o-", label=lab)
                ax.set_xlabel("grains in the arch n")
                ax.set_ylabel("fraction of arches")
            elif what == "aspect":
                sel = [r for r in self._rows if d0 is None or r["D"] == d0]
                ax.plot([r["span"] for r in sel], [r["aspect"] for r in sel], ".", label=lab)
                ax.axhline(1.0, color="0.6", lw=0.8)
                ax.set_xlabel("span [d]")
                ax.set_ylabel("aspect ratio (height / half span)")
            else:
                raise AnalysisError(f"Arches.plot: what = {what!r}: angles, n or aspect")
        if Ds != [None]:
            ax.legend(fontsize=9)
        return ax


# ------------------------------------------------------------------ the walk model
class ArchWalk(_Computed):
    """To, Lai & Pak's restricted random walk (PRL 86, 71 (2001); To & Lai, PRE 66,
    011308 (2002)), as this class applies it. The papers' exact rules were not at hand
    when it was written (2026-12-24); this is the version that follows from their
    description (an arch is a chain of touching monodisperse discs whose end discs rest
    on the orifice's edges, seen as the trajectory of a random walker restricted by each
    disc's stability), stated in full:

    * an arch of n discs of diameter 1 is a walk of n - 1 unit steps from the first
      disc's centre, at angles theta_1 .. theta_{n-1} from the horizontal, each drawn
      uniformly in (-90, 90) degrees (the walk goes left to right);
    * **stability** (a frictionless disc held by the compressive contact forces of its two
      neighbours against its weight: the upward vertical must lie between the directions
      from them to it): theta_1 > theta_2 > ... > theta_{n-1}, a convex chain. The walk
      is *restricted*: it dies at the first step whose angle is not below the last one's;
    * **reach**: a disc resting on an orifice's edge with its centre over the opening
      has its centre within 1/2 d of the edge, so the arch spans an orifice of width D
      (clear, in disc diameters) when the horizontal distance X between its end discs'
      centres lies in [D - 1, D]. The first disc is on the left edge; X grows with each
      step, and the walk forms an arch (the orifice jams) when it first reaches
      X >= D - 1 alive with X <= D; a walk that dies first, or steps past D, does not.
      A single disc (X = 0) spans D <= 1.

    J(D) is the probability of forming an arch. It is estimated by Monte Carlo without
    killing walkers: each next angle is drawn uniformly below the last and the walk
    carries the weight of its survival so far, prod (theta_k + 90) / 180 (an unbiased
    estimate of the killed walk's probabilities, with less noise). Also the
    distribution of n and of X (the span) among the arches formed, and their angles.
    What the model leaves out: friction (it allows non-convex arches, so the model's
    arches are the frictionless ones), polydispersity, the supports' contact angles and
    the flow that brings the discs.

    ``D``: the orifice widths [d]; ``n_walks`` walkers per D; ``seed``; ``max_steps``
    (a walk's weight falls as 1/n!, so 40 steps is far beyond any arch that counts);
    ``reach`` = (a, b): the window of X is [D + a, D + b] [d], (-1, 0) by default (the
    end discs' centres over the opening, as above); (0, 1) puts them over the bottom
    within 1/2 d beyond each edge, where the flat-bottomed hopper's arches end (a
    variant, not the papers')."""

    def __init__(self, D=(1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 6.0), n_walks=200_000,
                 seed=0, max_steps=40, reach=(-1.0, 0.0)):
        self.D = [float(v) for v in np.atleast_1d(D)]
        self.n_walks = int(n_walks)
        self.seed = int(seed)
        self.max_steps = int(max_steps)
        self.reach = (float(reach[0]), float(reach[1]))
        if not self.reach[0] < self.reach[1]:
            raise AnalysisError(f"ArchWalk: reach = {reach}: the window's start must be "
                                f"below its end")

    @staticmethod
    def walk(D, n_walks, rng, max_steps=40, reach=(-1.0, 0.0)):
        """The walks of one D: arrays (weight of each walker's arch, 0 where it formed
        none; n discs; span X [d]; summed weights of its step angles, as an (n_walks,
        max_steps) array of angles [degrees], NaN past its end)."""
        h = 0.5 * math.pi
        w = np.ones(n_walks)
        X = np.zeros(n_walks)
        theta = np.full(n_walks, h)  # the first step is free: below +90 degrees
        alive = np.ones(n_walks, bool)
        weight = np.zeros(n_walks)
        n = np.ones(n_walks, int)
        ang = np.full((n_walks, max_steps), np.nan)
        lo, hi = D + reach[0], D + reach[1]
        if lo <= 0.0 <= hi:  # a single disc spans it
            return np.ones(n_walks), n, X, ang
        for k in range(max_steps):
            u = rng.random(n_walks)
            # the next angle uniform in (-90 deg, theta); the survival of that restriction
            # (its chance under the unrestricted draw) is the weight
            if k > 0:
                w = w * (theta + h) / (2.0 * h)
            new = -h + u * (theta + h)
            theta = np.where(alive, new, theta)
            ang[alive, k] = np.degrees(theta[alive])
            X = np.where(alive, X + np.cos(theta), X)
            n = np.where(alive, n + 1, n)
            there = alive & (X >= lo)
            inside = there & (X <= hi)
            weight[inside] = w[inside]
            alive &= ~there
            if not alive.any():
                break
        return weight, n, X, ang

    def compute(self):
        rng = np.random.default_rng(self.seed)
        self._rows, self._arches = [], {}
        for d0 in self.D:
            wgt, n, X, ang = self.walk(d0, self.n_walks, rng, self.max_steps, self.reach)
            J = float(wgt.mean())
            err = float(wgt.std(ddof=1) / math.sqrt(wgt.size)) if wgt.size > 1 else math.nan
            formed = wgt > 0
            tot = float(wgt[formed].sum())
            mean = (lambda v: float(np.sum(wgt[formed] * v[formed]) / tot)) if tot > 0 else (
                lambda v: math.nan)
            self._arches[d0] = (wgt[formed], n[formed], X[formed], ang[formed])
            self._rows.append(dict(D=d0, J=J, J_err=err, n_mean=mean(n.astype(float)),
                                   span_mean=mean(X), n_walks=self.n_walks))
        return self._finish()

    def n_distribution(self, D):
        """(n values, probability among the arches formed at ``D``)."""
        self._need()
        w, n, _, _ = self._arches[float(D)]
        if w.size == 0:
            return np.zeros(0, int), np.zeros(0)
        vals = np.unique(n)
        return vals, np.array([w[n == v].sum() for v in vals]) / w.sum()

    def span_distribution(self, D, bins=20):
        """(bin edges [d], probability density) of the span X of the arches at ``D``."""
        self._need()
        w, _, X, _ = self._arches[float(D)]
        edges = np.linspace(max(float(D) + self.reach[0], 0.0), float(D) + self.reach[1],
                            bins + 1)
        if w.size == 0:
            return edges, np.zeros(bins)
        h, _ = np.histogram(X, bins=edges, weights=w, density=True)
        return edges, h

    def angle_histogram(self, D, bins=18):
        """(bin edges [degrees], density) of the step angles of the arches at ``D``."""
        self._need()
        w, _, _, ang = self._arches[float(D)]
        edges = np.linspace(-90.0, 90.0, bins + 1)
        if w.size == 0:
            return edges, np.zeros(bins)
        ww = np.broadcast_to(w[:, None], ang.shape)
        ok = np.isfinite(ang)
        h, _ = np.histogram(ang[ok], bins=edges, weights=ww[ok], density=True)
        return edges, h

    def plot(self, ax=None):
        """J(D) with its Monte Carlo error (log scale)."""
        self._need()
        ax = self._axes(ax)
        D = [r["D"] for r in self._rows]
        J = [r["J"] for r in self._rows]
        ax.errorbar(D, J, yerr=[r["J_err"] for r in self._rows], fmt="o-", ms=4,
                    label="restricted random walk")
        ax.set_yscale("log")
        ax.set_xlabel("D [d]")
        ax.set_ylabel("jamming probability J")
        return ax
