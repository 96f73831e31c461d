"""Helpers shared by the package's figures (matplotlib objects in, nothing else: no
backend is chosen here)."""
from __future__ import annotations

import math

#: font sizes [pt] of the figures' legends, notes and panel labels, chosen for figures
#: 7-13 in wide shown on a slide (legible at half size): one place for all of them
LEGEND_SIZE = 9
NOTE_SIZE = 9
PANEL_SIZE = 11


def plain_log_ticks(ax):
    """Label the log axes of ``ax`` in plain numbers ("0.6", "20", "300": not "6e-01"; 10^5
    and more, 10^-4 and less as powers of ten):
    decades always, and 2 and 5 times a decade where an axis spans less than about two
    decades."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    def plain(v, _pos=None):
        if v <= 0:
            return ""
        e = math.log10(v)
        if (v >= 1e5 or v < 1e-3) and abs(e - round(e)) < 1e-9:  # not "1e+07": 10^7
            return f"$10^{{{int(round(e))}}}$"
        return f"{v:g}"

    for axis, scale, lim in ((ax.xaxis, ax.get_xscale(), ax.get_xlim()),
                             (ax.yaxis, ax.get_yscale(), ax.get_ylim())):
        if scale != "log":
            continue
        lo, hi = sorted(lim)
        span = math.log10(hi / lo) if lo > 0 and hi > 0 else math.inf
        axis.set_major_formatter(FuncFormatter(plain))
        if span < 0.7:  # no decade, 2 or 5 inside the range: plain evenly spaced ticks
            from matplotlib.ticker import MaxNLocator

            axis.set_major_locator(MaxNLocator(nbins=4, steps=[1, 2, 2.5, 5, 10]))
            axis.set_minor_formatter(NullFormatter())
        elif span < 2.2:
            def minor(v, _pos=None):
                m = v / 10 ** math.floor(math.log10(v) + 1e-9) if v > 0 else 0
                return plain(v) if round(m, 6) in (2.0, 5.0) else ""
            axis.set_minor_formatter(FuncFormatter(minor))
        else:
            axis.set_minor_formatter(NullFormatter())
