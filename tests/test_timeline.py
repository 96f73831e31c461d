"""The run timeline (hopperjam.analysis.timeline, `hopperjam show DIR --plot`) on
hand-made rows whose counts are known: two orifices, one unjam, an unfinished
avalanche."""
import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from hopperjam.analysis import NotComputed
from hopperjam.analysis.core import AnalysisError
from hopperjam.analysis.timeline import GAP_KEEP, RunTimeline, timeline_figure

T_OPEN = 10.0  # the simulation time of the opening [tau]


def _rows():
    """Avalanche 0 (t 10-14): orifice 0 passes 3 grains, jams at 11.2, is reopened at
    12.0 and passes 2 more; orifice 1 passes 4 and jams at 13.5, orifice 0 jams at 14.
    Avalanche 1 (t 15-16): orifice 1 alone, 2 grains. Then 3 exits of an avalanche that
    has not ended (2 through orifice 0, 1 through orifice 1)."""
    exits = [(0, 0, 10.1), (0, 0, 10.4), (0, 0, 10.7), (0, 0, 12.1), (0, 0, 12.6),
             (0, 1, 10.2), (0, 1, 11.0), (0, 1, 12.0), (0, 1, 13.0),
             (1, 1, 15.2), (1, 1, 15.5),
             (2, 0, 16.5), (2, 1, 16.6), (2, 0, 16.9)]
    events = [(0, 0, "jam", 11.2), (0, 0, "unjam", 12.0), (0, 1, "jam", 13.5),
              (0, 0, "jam", 14.0), (1, 0, "jam", 15.0), (1, 1, "jam", 16.0)]
    avalanches = [dict(idx=0, size=9, size_per_orifice=[5, 4], start_time=10.0, end_time=14.0),
                  dict(idx=1, size=2, size_per_orifice=[0, 2], start_time=15.0, end_time=16.0)]
    return exits, events, avalanches


def test_counts_events_and_spans_are_the_rows():
    tl = RunTimeline().compute(*_rows())
    assert tl.n_orifices == 2 and tl.t_open == T_OPEN
    np.testing.assert_allclose(tl.exit_times(0), [0.1, 0.4, 0.7, 2.1, 2.6, 6.5, 6.9])
    np.testing.assert_allclose(tl.exit_times(1), [0.2, 1.0, 2.0, 3.0, 5.2, 5.5, 6.6])
    np.testing.assert_allclose(tl.event_times(0, "jam"), [1.2, 4.0, 5.0])
    np.testing.assert_allclose(tl.event_times(0, "unjam"), [2.0])
    assert tl.event_times(1, "unjam").size == 0
    # while jammed (1.2 to 2.0 tau) orifice 0's count stays at 3
    assert tl.cumulative_at(0, [1.2, 1.99, 2.1, 100.0]).tolist() == [3, 3, 4, 7]
    np.testing.assert_allclose(tl.spans, [[0.0, 4.0], [5.0, 6.0]])
    assert tl.sizes_per_orifice.tolist() == [[5, 4], [0, 2]]
    # every exit is in a recorded avalanche or the unfinished one
    assert tl.open_exits.tolist() == [2, 1]
    assert tl.sizes_per_orifice.sum() + tl.open_exits.sum() == len(_rows()[0])


def test_jammed_stretches_run_from_a_jam_to_the_reopening():
    """An orifice stands jammed from each jam to its next unjam in the same avalanche,
    else to the next avalanche's start (the unfinished one's: its first exit, 6.5 tau);
    a plugged orifice (no exit) throughout."""
    tl = RunTimeline().compute(*_rows())
    np.testing.assert_allclose(tl.jammed_intervals(0), [[1.2, 2.0], [4.0, 5.0], [5.0, 6.5]])
    np.testing.assert_allclose(tl.jammed_intervals(1), [[3.5, 5.0], [6.0, 6.5]])
    exits, events, avalanches = _rows()
    only0 = [e for e in exits if e[1] == 0]
    plugged = RunTimeline().compute(only0, [e for e in events if e[1] == 0], [
        dict(a, size_per_orifice=[a["size_per_orifice"][0], 0]) for a in avalanches],
        n_orifices=2)
    np.testing.assert_allclose(plugged.jammed_intervals(1), [[0.0, 6.9]])


def test_thinning_keeps_the_pauses_flat():
    """A long curve is cut to about max_points, but an exit before and after each pause
    longer than GAP_KEEP stays, so a jammed stretch is drawn flat at its true count."""
    t = np.concatenate([np.linspace(0.0, 50.0, 5001), np.linspace(60.0, 100.0, 4000)])
    exits = [(0, 0, T_OPEN + x) for x in t]
    tl = RunTimeline(max_points=100).compute(exits, [], [])
    tt, c = tl.thinned(0)
    assert tt.size < 250 and (tt[0], c[0]) == (0.0, 0.0)
    assert GAP_KEEP < 10.0  # the pause from 50 to 60 tau is kept whole
    (i,) = np.flatnonzero(tt == 50.0)
    assert tt[i + 1] == 60.0 and (c[i], c[i + 1]) == (5001, 5002)
    assert (tt[-1], c[-1]) == (100.0, 9001)
    # each kept point is the exact count at its time
    np.testing.assert_array_equal(c[1:], tl.cumulative_at(0, tt[1:]))


def test_guards_and_bad_rows():
    with pytest.raises(NotComputed):
        RunTimeline().exit_times(0)
    with pytest.raises(AnalysisError, match="no exits yet"):
        RunTimeline().compute([], [], [])
    with pytest.raises(AnalysisError, match="orifice 1"):
        RunTimeline().compute(*_rows(), n_orifices=1)
    with pytest.raises(ValueError, match="max_points = 2"):
        RunTimeline(max_points=2)
    with pytest.raises(ValueError, match="kind"):
        RunTimeline().compute(*_rows()).event_times(0, "clog")


def test_figure_has_its_three_panels(tmp_path):
    tl = RunTimeline().compute(*_rows())
    fig = timeline_figure(tl, tmp_path / "t.png", "title")
    a, strips, b = fig.axes
    assert (tmp_path / "t.png").stat().st_size > 0
    # a curve per orifice (steps from (0, 0) to its last exit) and the events on them
    curves = [ln for ln in a.get_lines() if ln.get_label().startswith("orifice")]
    assert [ln.get_label() for ln in curves] == ["orifice 0: 7 exits", "orifice 1: 7 exits"]
    assert curves[0].get_ydata()[-1] == 7 and curves[0].get_drawstyle() == "steps-post"
    marks = [(ln.get_marker(), ln.get_xdata().tolist(), ln.get_ydata().tolist())
             for ln in a.get_lines() if ln.get_xdata().size and ln.get_linestyle() == "None"]
    assert ("o", [2.0], [3]) in marks  # the unjam, at orifice 0's count then
    assert any(m == "x" and y == [3, 5, 5] for m, _, y in marks)
    # the bars: a step curve per orifice over the 2 avalanches (and the gap between
    # them), stacked, then the unfinished one (3 exits so far)
    (s0, s1), hatched = b.patches[:2], b.patches[2:]
    for step, top, base in ((s0, [5, 0, 0], [0, 0, 0]), (s1, [9, 0, 2], [5, 0, 0])):
        values, edges, baseline = step.get_data()
        assert values.tolist() == top and baseline.tolist() == base
        assert edges.tolist() == [0.0, 4.0, 5.0, 6.0]
    assert [p.get_height() for p in hatched] == [3]
    # the strips: per orifice its whole span, then its jammed stretches over it
    bars = [c.get_paths() for c in strips.collections]
    assert [len(p) for p in bars] == [1, 3, 1, 2]
    import matplotlib.pyplot as plt
    plt.close(fig)
