"""One run's discharge against time: which orifice flows when, where each jams and is
reopened by its neighbour's flow (the paper's jamming-unjamming sequence, "flipping from
one orifice to the other"), and the avalanches this makes.

:class:`RunTimeline` reads a run's ``exits``, ``events`` and ``avalanches`` (the results
database of :mod:`hopperjam.store`) and gives, per orifice, the cumulative exits
[grains] against discharge time t [tau] since the opening, its jam and unjam events
and the stretches in which it stood jammed, and each avalanche's span and size per
orifice. ``hopperjam show DIR --plot OUT``
draws it (:func:`timeline_figure`).
"""
from __future__ import annotations

from ..plotting import LEGEND_SIZE, NOTE_SIZE, PANEL_SIZE  # noqa: E402  (the figures' font sizes)

from pathlib import Path

import numpy as np

from .core import AnalysisError, _Computed

#: the kinds of the ``events`` rows: the protocol's, and those of an orifice schedule
EVENT_KINDS = ("jam", "unjam", "close", "open", "reopen")

#: a gap between an orifice's exits longer than this [tau] is kept whole in the thinned
#: curve (the protocol's jam test needs t_q = 0.5 tau without an exit)
GAP_KEEP = 0.25


class RunTimeline(_Computed):
    """The discharge of one stored run against time.

    ``max_points``: the most points drawn per orifice curve; a longer run's curve is
    thinned evenly in exits, keeping both ends of every pause longer than
    :data:`GAP_KEEP` so that a jammed stretch stays flat (the counts themselves are
    exact).

    ``compute(exits, events, avalanches, n_orifices=None, min_orifices=1)`` takes the
    rows of :meth:`hopperjam.store.Store.exits` ((avalanche, orifice, time) each),
    ``events`` ((avalanche, orifice, kind, time), kind 'jam' or 'unjam') and
    ``avalanches`` (dicts with idx, size, size_per_orifice, start_time, end_time), and
    the orifice count (``n_orifices``; None: as many as the rows name, at least
    ``min_orifices``); times are the simulation's [tau] and the results count from the
    opening, ``t_open``: the first avalanche's start (else the first exit). Results
    (after ``compute``):

    * ``n_orifices``, ``t_open`` [tau]; ``t_end``: the last exit since the opening [tau];
    * ``exit_times(k)``: orifice k's exit times since the opening [tau], shape (n_k,),
      sorted; its cumulative exits at the i-th is i + 1;
    * ``event_times(k, kind)``: its 'jam' or 'unjam' times since the opening [tau] (with
      an orifice schedule also 'close', 'open', 'reopen');
    * ``closed_intervals(k)``: the stretches in which the schedule kept it closed;
    * ``spans``: (n, 2) start and end of each recorded avalanche since the opening [tau];
      ``sizes_per_orifice``: (n, n_orifices) [grains];
    * ``open_exits``: per orifice, the exits of the avalanche after the last recorded one
      (unfinished when the run stopped) [grains].
    """

    def __init__(self, max_points: int = 20000):
        if int(max_points) < 10:
            raise ValueError(f"max_points = {max_points}: must be >= 10")
        self.max_points = int(max_points)

    @classmethod
    def from_rows(cls, rows, **kw) -> "RunTimeline":
        """:meth:`compute` on a :class:`hopperjam.runs.TimelineRows` (what
        :meth:`hopperjam.runs.Run.timeline` returns), with the orifices of the run's
        config, or more if its rows name more."""
        return cls(**kw).compute(rows.exits, rows.events, rows.avalanches,
                                 min_orifices=rows.n_orifices)

    @classmethod
    def from_run(cls, run, **kw) -> "RunTimeline":
        """:meth:`from_rows` of a :class:`hopperjam.runs.Run` (``run.timeline()``)."""
        return cls.from_rows(run.timeline(), **kw)

    @classmethod
    def from_store(cls, store, run_id: int, **kw) -> "RunTimeline":
        """:meth:`from_rows` of run ``run_id`` of a :class:`~hopperjam.store.Store`
        (:func:`hopperjam.runs.timeline_rows`: the orifices those of the run's config
        where it has one, a plugged orifice having no rows)."""
        from ..runs import timeline_rows

        return cls.from_rows(timeline_rows(store, run_id), **kw)

    def compute(self, exits, events, avalanches, n_orifices: int | None = None,
                min_orifices: int = 1):
        ex = np.asarray(exits if isinstance(exits, np.ndarray) else list(exits),
                        dtype=float).reshape(-1, 3)
        ev = list(events)
        av = sorted(avalanches, key=lambda a: a["idx"])
        seen = [int(ex[:, 1].max()) + 1 if ex.size else 0]
        seen += [int(e[1]) + 1 for e in ev] + [len(a["size_per_orifice"]) for a in av]
        n = max(seen + [int(min_orifices)]) if n_orifices is None else int(n_orifices)
        if max(seen) > n:
            raise AnalysisError(f"n_orifices = {n}: the run's rows name orifice {max(seen) - 1}")
        from ..runs import opening_time_of

        t_open = opening_time_of(av, ex)
        if t_open is None:
            raise AnalysisError("the run has no exits yet: nothing to draw")
        self.n_orifices, self.t_open = n, t_open
        self._exits = [np.sort(ex[ex[:, 1] == k, 2]) - t_open for k in range(n)]
        self._events = {(k, kind): np.array(sorted(float(e[3]) - t_open for e in ev
                                                   if int(e[1]) == k and e[2] == kind))
                        for k in range(n) for kind in EVENT_KINDS}
        self.spans = np.array([[a["start_time"] - t_open, a["end_time"] - t_open] for a in av],
                              float).reshape(-1, 2)
        self.sizes_per_orifice = np.array([a["size_per_orifice"] for a in av],
                                          np.int64).reshape(-1, n)
        last = max((int(a["idx"]) for a in av), default=-1)
        after = ex[ex[:, 0] > last] if ex.size else ex
        self.open_exits = np.array([int(np.sum(after[:, 1] == k)) for k in range(n)], np.int64)
        # the unfinished avalanche's first exit (None: no such avalanche), the last exit
        self._tail_start = float(after[:, 2].min()) - t_open if after.size else None
        self.t_end = float(ex[:, 2].max()) - t_open if ex.size else 0.0
        # (a schedule's last close or open may come after the last exit)
        gate = [float(e[3]) - t_open for e in ev if e[2] in ("close", "open")]
        self.t_end = max([self.t_end] + gate)
        return self._finish()

    def exit_times(self, k: int) -> np.ndarray:
        self._need()
        return self._exits[k]

    def event_times(self, k: int, kind: str) -> np.ndarray:
        self._need()
        if kind not in EVENT_KINDS:
            raise ValueError(f"kind = {kind!r}: one of {', '.join(EVENT_KINDS)}")
        return self._events[(k, kind)]

    def closed_intervals(self, k: int) -> np.ndarray:
        """(m, 2): the stretches [tau, since the opening] in which the run's orifice
        schedule kept orifice k closed: from each 'close' to the next 'open', else to the
        end of the run (none without a schedule)."""
        self._need()
        closes, opens = self.event_times(k, "close"), self.event_times(k, "open")
        nxt = np.append(opens, np.inf)[np.searchsorted(opens, closes, side="left")]
        end = np.where(np.isfinite(nxt), nxt, max(self.t_end, *closes) if closes.size else 0.0)
        return np.stack([closes, end], axis=1).reshape(-1, 2)

    def jammed_intervals(self, k: int) -> np.ndarray:
        """(m, 2): the stretches [tau, since the opening] in which orifice k stood jammed:
        from each of its jams to its next unjam in the same avalanche, else to the start
        of the next avalanche (after the arch breaking; for the unfinished one, its first
        exit), else to the last exit of the run. An orifice without a single exit (kept
        plugged) is jammed throughout."""
        self._need()
        if self._exits[k].size == 0:
            return np.array([[0.0, self.t_end]])
        starts = list(self.spans[1:, 0])
        if len(self.spans) and self._tail_start is not None:
            starts.append(self._tail_start)
        jams, unjams = self.event_times(k, "jam"), self.event_times(k, "unjam")
        # the avalanche of each jam: the first whose end is not before it
        j = np.searchsorted(self.spans[:, 1] + 1e-9, jams, side="left")
        starts = np.asarray(starts + [self.t_end], float)
        stop = starts[np.minimum(j, starts.size - 1)]
        # the first unjam after each jam (inf: none)
        un = np.append(unjams, np.inf)[np.searchsorted(unjams, jams, side="right")]
        # a jam ends when the schedule closes the orifice (closed is not jammed) or the
        # reopen_jammed rule breaks its arch
        for kind in ("close", "reopen"):
            te = self.event_times(k, kind)
            un = np.minimum(un, np.append(te, np.inf)[np.searchsorted(te, jams, side="left")])
        return np.stack([jams, np.where(un <= stop, un, stop)], axis=1).reshape(-1, 2)

    def cumulative_at(self, k: int, t) -> np.ndarray:
        """Orifice k's exits up to time(s) ``t`` since the opening [tau], inclusive."""
        return np.searchsorted(self.exit_times(k), np.asarray(t, float), side="right")

    def thinned(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(t, cumulative exits) of orifice k, at most about ``max_points`` points (and
        both ends of each pause longer than :data:`GAP_KEEP`), starting at (0, 0)."""
        t = self.exit_times(k)
        if t.size == 0:
            return np.zeros(1), np.zeros(1)
        keep = np.zeros(t.size, bool)
        keep[::max(1, t.size // self.max_points)] = True
        keep[-1] = True
        gap = np.flatnonzero(np.diff(t) > GAP_KEEP)
        keep[gap] = keep[gap + 1] = True
        i = np.flatnonzero(keep)
        return np.concatenate([[0.0], t[i]]), np.concatenate([[0.0], i + 1.0])

    def plot(self, ax=None):
        """Each orifice's cumulative exits [grains] against t [tau], jams as crosses and
        unjams as open circles on its curve, recorded avalanches shaded in turn; with an
        orifice schedule, each orifice's closed stretches shaded in its colour."""
        ax = self._axes(ax)
        for k in range(self.n_orifices):
            shut = self.closed_intervals(k)
            if shut.size:
                ax.broken_barh([(a, b - a) for a, b in shut], (0.0, 1.0), color=f"C{k}",
                               alpha=0.12, lw=0, transform=ax.get_xaxis_transform(),
                               label=f"orifice {k} closed")
        # one artist for every shaded span (thousands in a long run)
        ax.broken_barh([(a, b - a) for a, b in self.spans[::2]], (0.0, 1.0), color="0.93",
                       lw=0, transform=ax.get_xaxis_transform())
        for k in range(self.n_orifices):
            t, c = self.thinned(k)
            color = f"C{k}"
            ax.plot(t, c, color=color, lw=1.0, drawstyle="steps-post",
                    label=f"orifice {k}: {self.exit_times(k).size} exits")
            for kind, mk in (("jam", dict(marker="x", ms=5, color=color)),
                             ("unjam", dict(marker="o", ms=5, mfc="none", color=color))):
                te = self.event_times(k, kind)
                if te.size:
                    ax.plot(te, self.cumulative_at(k, te), ls="none", **mk)
        ax.plot([], [], "kx", ms=5, label="jam")
        ax.plot([], [], "ko", ms=5, mfc="none", label="unjam (reopened)")
        ax.set_ylabel("exits [grains]")
        ax.set_xlabel("t since the opening [tau]")
        ax.legend(fontsize=LEGEND_SIZE, loc="upper left")
        return ax

    def plot_states(self, ax=None):
        """A strip per orifice: its colour while it flows, dark grey while it stands
        jammed (:meth:`jammed_intervals`), light grey while an orifice schedule keeps it
        closed (:meth:`closed_intervals`), over t [tau] since the opening."""
        ax = self._axes(ax)
        any_closed = False
        for k in range(self.n_orifices):
            ax.broken_barh([(0.0, self.t_end)], (k - 0.35, 0.7), color=f"C{k}", alpha=0.8, lw=0)
            jam = self.jammed_intervals(k)
            ax.broken_barh([(a, b - a) for a, b in jam], (k - 0.35, 0.7), color="0.25", lw=0)
            shut = self.closed_intervals(k)
            if shut.size:
                any_closed = True
                ax.broken_barh([(a, b - a) for a, b in shut], (k - 0.35, 0.7), color="0.88",
                               lw=0)
        ax.set_yticks(range(self.n_orifices), [f"orifice {k}" for k in range(self.n_orifices)],
                      fontsize=NOTE_SIZE)
        ax.set_ylim(self.n_orifices - 0.5, -0.5)
        ax.set_xlabel("t since the opening [tau]")
        title = "flowing (colour) / jammed (grey)"
        if any_closed:
            title += " / closed by the schedule (light grey)"
        ax.set_title(title, fontsize=NOTE_SIZE, loc="left")
        return ax

    def plot_sizes(self, ax=None):
        """Each recorded avalanche as a bar over its span, its height the size [grains]
        stacked by orifice (a filled step curve per orifice); the unfinished one, if
        any, hatched from its start."""
        ax = self._axes(ax)
        # one filled step curve per orifice (an artist each, not a bar per avalanche):
        # edges start, end of each avalanche in turn, the gaps between them at height 0
        edges = self.spans.ravel()
        n = len(self.spans)
        bottom = np.zeros(max(2 * n - 1, 0))
        for k in range(self.n_orifices):
            h = np.zeros_like(bottom)
            h[::2] = self.sizes_per_orifice[:, k]
            if n:
                ax.stairs(bottom + h, edges, baseline=bottom, fill=True, color=f"C{k}",
                          alpha=0.7, lw=0,
                          label=f"orifice {k}" if self.n_orifices > 1 else None)
            bottom = bottom + h
        if self.open_exits.sum():
            t0 = self.spans[-1, 1] if len(self.spans) else 0.0
            ax.bar(t0, int(self.open_exits.sum()), width=max(self.t_end - t0, 1e-9),
                   align="edge",
                   color="none", edgecolor="0.4", hatch="//", lw=0.5,
                   label=f"unfinished (>= {int(self.open_exits.sum())})")
        ax.set_ylabel("avalanche size s [grains]")
        ax.set_xlabel("t since the opening [tau]")
        if (self.n_orifices > 1 and len(self.spans)) or self.open_exits.sum():
            ax.legend(fontsize=LEGEND_SIZE, loc="upper left")
        return ax


def timeline_figure(tl: RunTimeline, path=None, title: str = ""):
    """The panels of a computed :class:`RunTimeline` on one time axis: cumulative exits
    with the events, the orifices' flowing / jammed strips, and the avalanche sizes;
    saved to ``path`` if given (any format matplotlib writes, by its suffix). Returns
    the Figure."""
    import matplotlib.pyplot as plt

    fig, (a, s, b) = plt.subplots(3, 1, figsize=(7.5, 6.5), sharex=True,
                                  gridspec_kw=dict(height_ratios=(2, 0.25 + 0.2 * tl.n_orifices,
                                                                  1)),
                                  constrained_layout=True)
    tl.plot(a)
    tl.plot_states(s)
    tl.plot_sizes(b)
    for ax in (a, s):
        ax.set_xlabel("")
    if title:
        fig.suptitle(title, fontsize=9)
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


def study_timeline_point(study_dir):
    """The point folder of a study whose run :func:`hopperjam.analysis.report.make_figures`
    draws as ``timeline``: of the points with two orifices or more and an avalanche
    recorded, the one with the most unjams per avalanche at the smallest D (the
    neighbour's reopening is the paper's subject); None without such a point (or
    without points/)."""
    from .core import load_points

    best = None
    try:
        points = load_points(study_dir)
    except AnalysisError:
        return None
    for p in points:
        if p.n_orifices < 2 or p.sizes.size == 0:
            continue
        u = float(np.sum(p.unjams)) / p.sizes.size if p.unjams is not None else 0.0
        rank = (p.D, -u, p.w, p.seed)
        if best is None or rank < best[0]:
            best = (rank, p.key)
    return None if best is None else Path(study_dir) / "points" / best[1]
