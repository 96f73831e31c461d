"""Progress bars of a fill and a discharge run (tqdm; in a notebook, its widget where
ipywidgets is installed: ``tqdm.auto``). Each can be switched off (``disable=True``).

Both write to ``sys.stderr`` (as it is when the bar is made), refreshing every 0.5 s on
a terminal and every 15 s otherwise (a log file gets a line now and then, not
thousands).
"""
from __future__ import annotations

import math
import sys
import time

from .stats import never_jams_note


def _tqdm():
    """tqdm's class: the notebook widget inside a Jupyter kernel, else the text bar."""
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - tqdm without its auto module
        from tqdm import tqdm
    return tqdm


class FillProgress:
    """tqdm bar over a fill's simulated time [tau] up to ``t_max``, with t, KE per grain
    [m g d] and an ETA towards ``ke_threshold``; called as ``progress(t, ke)`` by
    :func:`hopperjam.fill.fill`."""

    def __init__(self, t_max, ke_threshold, disable=None):
        tqdm = _tqdm()
        self.t_max = t_max
        self.thr = ke_threshold
        tty = sys.stderr.isatty()
        self.bar = tqdm(total=t_max, unit="tau", desc="fill", disable=disable, dynamic_ncols=True,
                        mininterval=0.5 if tty else 15.0, file=sys.stderr,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.0f} tau "
                                   "[{elapsed}{postfix}]")
        self.t0 = time.perf_counter()
        self.hist = []  # (wall s, log KE)

    def __call__(self, t, ke):
        now = time.perf_counter() - self.t0
        self.hist.append((now, math.log(ke) if ke > 0 else -math.inf))
        self.bar.set_postfix_str(f"t={t:.2f} tau, KE/grain={ke:.3g} mgd, ETA {self._eta(t, now)}",
                                 refresh=False)
        self.bar.update(max(0.0, min(t, self.t_max) - self.bar.n))

    def _eta(self, t, now):
        # upper bound: the wall time to reach t_max at the current pace
        bound = now / t * (self.t_max - t) if t > 0 else math.inf
        # estimate: extrapolate the recent decay of log KE to the threshold
        est = math.inf
        if len(self.hist) >= 4:
            (w0, l0), (w1, l1) = self.hist[-4], self.hist[-1]
            if w1 > w0 and l1 < l0 and math.isfinite(l1):
                est = (math.log(self.thr) - l1) / ((l1 - l0) / (w1 - w0))
        eta = min(bound, max(est, 0.0))
        if not math.isfinite(eta):
            return "?"
        m, s = divmod(int(round(eta)), 60)
        h, m = divmod(m, 60)
        return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"

    def close(self):
        self.bar.close()


class RunProgress:
    """tqdm bar over a discharge run's avalanches, with the current avalanche's size s
    [grains], the exit rate [grains/tau] and the simulated discharge time [tau]."""

    def __init__(self, disable=False):
        from collections import deque

        self.every = 0.5 if sys.stderr.isatty() else 15.0
        self.last = -math.inf
        self.hist = deque(maxlen=12)  # (simulated time, exits so far)
        self.run = self.bar = None
        self.disabled = disable

    def start(self, run, total, t0):
        """Show the bar for ``run`` (a DischargeRun made with this object's callbacks),
        ``total`` avalanches, the discharge's time counted from ``t0`` [tau]."""
        tqdm = _tqdm()
        self.run, self.t0 = run, t0
        self.bar = tqdm(total=total, initial=run.ds.avalanche, unit="av", desc="run",
                        disable=self.disabled, dynamic_ncols=True, mininterval=self.every,
                        file=sys.stderr,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n}/{total} avalanches "
                                   "[{elapsed}<{remaining}{postfix}]")

    def on_avalanche(self, row):
        if self.bar is not None:
            self.bar.update(1)

    def on_check(self, sim):
        if self.disabled or self.bar is None:
            return
        now = time.monotonic()
        if now - self.last < self.every:
            return
        self.last = now
        ds = self.run.ds
        t = sim.time
        self.hist.append((t, ds.total_exits))
        (ta, ea), (tb, eb) = self.hist[0], self.hist[-1]
        rate = (eb - ea) / (tb - ta) if tb > ta else 0.0
        note = never_jams_note(ds.edges[0][1] - ds.edges[0][0], len(ds.edges),
                               t - ds.av_start_time) if ds.edges else None
        self.bar.set_postfix_str(f"s={sum(ds.av_exits)}, {rate:.2f} grains/tau, "
                                 f"t={t - self.t0:.2f} tau"
                                 + ("; no jam yet: probably too wide to jam" if note else ""),
                                 refresh=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()
