"""Orifice schedules ([schedule], hopperjam.protocol.gates) on the tiny two-orifice hopper
of the run record (tests/data/discharge_record.json): a closed orifice passes no grain,
closing and opening keep every grain and put the plug where nothing overlaps it, a
schedule that never closes gives the recorded run bit for bit, a scheduled run resumed
from its checkpoints gives the uninterrupted sequence, and the config's errors."""
import json
from pathlib import Path

import numpy as np
import pytest

import hopperjam as hj
from hopperjam.state import GRAIN

DATA = Path(__file__).parent / "data"
RECORD = json.loads((DATA / "discharge_record.json").read_text())
BASE = hj.load_config(RECORD["config"])


@pytest.fixture(scope="module")
def fill_ck(tmp_path_factory):
    """The record's fill (its config, one thread)."""
    d = tmp_path_factory.mktemp("fill")
    run = hj.Run.create(d, BASE)
    assert run.fill(threads=1, progress=False).settled
    return d / "fill.ckpt.npz"


def _rows(db):
    from hopperjam.store import Store

    with Store(db, read_only=True) as st:
        av = [[a["idx"], a["size"], a["size_per_orifice"], a["unjams_per_orifice"],
               a["start_time"], a["end_time"], a["steps"]] for a in st.avalanches(1)]
        return dict(avalanches=av, exits=[list(e) for e in st.exits(1)],
                    events=[list(e) for e in st.events(1)])


def test_a_schedule_that_never_closes_gives_the_recorded_run_bit_for_bit(fill_ck, tmp_path):
    """periodic with duty 1 (always open): the schedule's operation runs at every check
    and changes nothing: the record's avalanches, exits and events, exactly."""
    cfg = BASE.with_overrides(schedule={"kind": "periodic", "period": 5.0, "duty": 1.0},
                              run={"fill_checkpoint": str(fill_ck)})
    run = hj.Run.create(tmp_path / "run", cfg)
    res = run.discharge(progress=False)
    assert res.status == "done"
    assert _rows(run.results_path) == {k: RECORD[k] for k in ("avalanches", "exits", "events")}
    s = run.summary()
    assert s["schedule"] == "periodic" and s["closes"] == [0, 0]


class Watch:
    """A progress object whose on_check looks at the state after every check (after
    the schedule's operation): grains counted, and at each check where an orifice has
    just closed, the overlaps of the grains with its plug and with everything."""

    def __init__(self):
        self.n, self.closes, self.plug_overlap, self.max_overlap = set(), 0, [], []
        self.shut = None

    def start(self, run, total, t0):
        self.run = run

    def on_avalanche(self, row):
        pass

    def close(self):
        pass

    def on_check(self, sim):
        st = sim.engine.state
        self.n.add(st.n_grains)
        g = self.run.ds.gates
        if g is None:
            return
        shut = list(g["shut"])
        if self.shut is not None:
            for o, (a, b) in enumerate(zip(self.shut, shut)):
                if b and not a:
                    self.closes += 1
                    self._check(st, g, o)
        self.shut = shut

    def _check(self, st, g, o):
        grains = np.flatnonzero(st.kind == GRAIN)
        idx = st.index_of(np.array([r[0] for r in g["home"][o]], np.int64))
        assert np.allclose(st.x[idx], [r[1] for r in g["home"][o]])  # the plug is in place
        d = np.hypot(st.x[grains][:, None] - st.x[None, :], st.z[grains][:, None] - st.z[None, :])
        ov = st.radius[grains][:, None] + st.radius[None, :] - d
        ov[np.arange(grains.size), grains] = -np.inf  # (a grain with itself)
        self.plug_overlap.append(float(ov[:, idx].max()))
        self.max_overlap.append(float(ov.max()))


def _closed(events, o, t_end):
    out, cur = [], None
    for _, k, kind, t in events:
        if k != o:
            continue
        if kind == "close":
            cur = t
        elif kind == "open" and cur is not None:
            out.append((cur, t))
            cur = None
    if cur is not None:
        out.append((cur, t_end))
    return out


def test_a_closed_orifice_passes_no_grain_and_the_plug_goes_where_nothing_overlaps_it(
        fill_ck, tmp_path):
    cfg = BASE.with_overrides(
        schedule={"kind": "periodic", "period": 6.0, "duty": 0.5, "phase": [0.0, 3.0]},
        run={"fill_checkpoint": str(fill_ck), "max_time": 30.0, "n_avalanches": 100})
    run = hj.Run.create(tmp_path / "run", cfg)
    watch = Watch()
    res = run.discharge(progress=watch)
    r = _rows(run.results_path)
    from hopperjam.checkpoint import load_checkpoint

    fill = load_checkpoint(fill_ck)[0].state
    assert watch.n == {fill.n_grains}  # no grain made or lost
    assert res.run.engine.state.n == fill.n  # nor a plug particle: parked, not removed
    # every close at a check: the plug in place, no grain overlapping it, no overlap
    # above the contact law's own
    assert watch.closes >= 8
    assert max(watch.plug_overlap) <= 0.0
    assert max(watch.max_overlap) < cfg.contact.overlap_max
    t_end = max(e[2] for e in r["exits"]) + 100.0
    for o in (0, 1):
        shut = _closed(r["events"], o, t_end)
        assert len(shut) >= 4
        assert not [e for e in r["exits"] if e[1] == o and any(a < e[2] <= b for a, b in shut)]
        # nor is it jammed: no jam logged there
        assert not [e for e in r["events"] if e[1] == o and e[2] == "jam"
                    and any(a < e[3] < b for a, b in shut)]
        assert any(e[1] == o for e in r["exits"])
    for a in r["avalanches"]:  # the avalanches as ever: sizes the sums of their exits
        assert a[1] == sum(a[2]) == sum(1 for e in r["exits"] if e[0] == a[0])
    s = run.summary()
    assert s["schedule"] == "periodic" and min(s["closes"]) >= 4
    # the timeline draws the closed stretches
    import matplotlib

    matplotlib.use("Agg")
    from hopperjam.analysis.timeline import RunTimeline, timeline_figure

    tl = RunTimeline.from_run(run)
    for o in (0, 1):
        iv = tl.closed_intervals(o)
        assert np.allclose(iv, np.array(_closed(r["events"], o, tl.t_end + tl.t_open))
                           - tl.t_open)
        for a, b in tl.jammed_intervals(o):  # closed is not jammed
            assert not any(a < c < b for c in tl.event_times(o, "close"))
    timeline_figure(tl, tmp_path / "timeline.png")
    assert (tmp_path / "timeline.png").stat().st_size > 0


def _discharge_run(fill_ck, settings, db, t_end, rid=None):
    from hopperjam.checkpoint import load_checkpoint
    from hopperjam.protocol.run import DischargeRun
    from hopperjam.store import Store

    h = BASE.geometry()
    store = Store(db)
    if rid is None:
        rid = store.new_run("t", "", 3, "test")
        eng, _, _ = load_checkpoint(fill_ck, threads=1)
        run = DischargeRun(eng, h.orifice_edges(), h.width, settings, store, rid,
                           np.random.default_rng(3), n_avalanches=100, max_time=t_end)
        run.commit()
    else:
        run = DischargeRun.resume(store, rid, settings, h.width, n_avalanches=100,
                                  max_time=t_end)
    return store, rid, run


SCHEDULES = {
    "telegraph": {"kind": "telegraph", "mean_open": 3.0, "mean_closed": 1.5, "seed": 7},
    "rule": {"kind": "rule", "close_after": 6, "reopen_after": 1.0, "reopen_jammed": True},
}


@pytest.mark.parametrize("name", sorted(SCHEDULES))
def test_a_scheduled_run_resumed_from_its_checkpoints_gives_the_same_sequence(
        fill_ck, tmp_path, name):
    """Cut at three arbitrary steps (results and checkpoint committed, everything in
    memory forgotten: a kill -9 after a commit) and resumed from the database: the
    uninterrupted run's exits, events (closes and opens included) and avalanches."""
    from hopperjam.checkpoint import load_checkpoint

    cfg = BASE.with_overrides(schedule=SCHEDULES[name])
    settings = cfg.discharge_settings()
    t_end = load_checkpoint(fill_ck)[0].state.time + 25.0
    sref, rref, ref = _discharge_run(fill_ck, settings, tmp_path / "ref.sqlite", t_end)
    ref.run()
    ref.commit()
    want = _rows(tmp_path / "ref.sqlite")
    kinds = {e[2] for e in want["events"]}
    assert {"close", "open"} <= kinds
    sref.close()
    path = tmp_path / "cut.sqlite"
    store, rid, run = _discharge_run(fill_ck, settings, path, t_end)
    for cut in (3000, 17000, 45000):
        run.sim.run(max_steps=cut)
        run.commit()
        store.close()
        store, rid, run = _discharge_run(fill_ck, settings, path, t_end, rid=rid)
    run.run()
    run.commit()
    store.close()
    assert _rows(path) == want
    if name == "rule":  # close_after: closed at the first check with 6 exits since it opened
        ev, ex = want["events"], want["exits"]
        t0 = ref.ds.opened_at
        for o in (0, 1):
            opens = [t0] + [e[3] for e in ev if e[1] == o and e[2] == "open"]
            for a, b in _closed(ev, o, np.inf):
                start = max(t for t in opens if t <= a)
                n_before = sum(1 for e in ex if e[1] == o and start < e[2] < a)
                n_at = sum(1 for e in ex if e[1] == o and start < e[2] <= a)
                assert n_before < 6 <= n_at
                if np.isfinite(b):
                    assert b - a == pytest.approx(1.0, abs=2 * 100 * cfg.contact.dt)
        for _, o, kind, t in ev:  # reopen: a jammed orifice beside a flowing one
            if kind == "reopen":
                assert any(e[1] == 1 - o and t - cfg.protocol.t_quiet < e[2] <= t for e in ex)


BAD = [
    ({"kind": "periodic", "period": 4.0}, "schedule.duty: required"),
    ({"kind": "periodic", "period": -4.0, "duty": 0.5}, "schedule.period = -4: must be > 0"),
    ({"kind": "periodic", "period": 4.0, "duty": 1.5}, "schedule.duty = 1.5: must be <= 1"),
    ({"kind": "periodic", "period": 1e-3, "duty": 0.5}, "schedule.period = 0.001: must be at "
                                                        "least two protocol checks"),
    ({"kind": "periodic", "period": 4.0, "duty": 0.5, "phase": [0.0]},
     "schedule.phase = [0.0]: needs one entry per orifice (2"),
    ({"kind": "periodic", "period": 4.0, "duty": 0.5, "mean_open": 1.0},
     "schedule.mean_open = 1: is not used by kind = \"periodic\""),
    ({"kind": "telegraph", "mean_open": 1.0}, "schedule.mean_closed: required"),
    ({"kind": "telegraph", "mean_open": 1.0, "mean_closed": 0.0},
     "schedule.mean_closed = 0: must be > 0"),
    ({"kind": "times"}, "schedule.toggles: toggles or closed is required"),
    ({"kind": "times", "toggles": [[1.0, 0.5], []]}, "orifice 0: times must increase"),
    ({"kind": "times", "closed": [[[1.0, 2.0], [1.5, 3.0]], []]},
     "orifice 0: intervals must be increasing and apart"),
    ({"kind": "times", "toggles": [[1.0], []], "closed": [[[1.0, 2.0]], []]},
     "give toggles or closed, not both"),
    ({"kind": "rule"}, "schedule.close_after: required"),
    ({"kind": "rule", "close_after": 0}, "schedule.close_after = 0: must be >= 1"),
    ({"kind": "rule", "close_after": 5, "orifices": [2]}, "orifice 2 does not exist"),
    ({"kind": "gate"}, "schedule.kind = 'gate': must be one of"),
    ({"kind": "rule", "close_after": 5, "colse": 1}, "schedule.colse: unknown key"),
]


@pytest.mark.parametrize("section,msg", BAD)
def test_a_bad_schedule_is_one_line_naming_the_field(section, msg):
    with pytest.raises(hj.ConfigError) as e:
        BASE.with_overrides(schedule=section)
    text = str(e.value)
    assert msg in text and "\n" not in text and text.startswith("config error: schedule.")


def test_the_schedule_section_reads_from_toml_and_round_trips():
    toml = RECORD["config"] + '\n[schedule]\nkind = "times"\nclosed = [[[1, 2.5]], []]\n'
    cfg = hj.load_config(toml)
    assert cfg.schedule.toggle_times(0) == [1.0, 2.5] and cfg.schedule.toggle_times(1) == []
    plan = cfg.discharge_settings().schedule
    assert plan.gated(0) and not plan.gated(1)
    again = hj.load_config(cfg.with_overrides(run={"seed": 3}).to_toml())
    assert again.schedule == cfg.schedule
    assert BASE.schedule is None and BASE.discharge_settings().schedule is None
    assert cfg.with_overrides(schedule=None).schedule is None
    with pytest.raises(hj.ConfigError, match="schedule.kind = 'rule': is not supported by the "
                                             "cuda engine"):
        BASE.with_overrides(schedule={"kind": "rule", "close_after": 3},
                            engine={"kind": "cuda"})
    with pytest.raises(hj.ConfigError, match=r"orifice 1 is not opened"):
        BASE.with_overrides(schedule={"kind": "rule", "close_after": 3, "orifices": [1]},
                            protocol={"open_orifices": [0]})


def test_the_telegraph_stretches_are_a_function_of_the_seed_only():
    from hopperjam.protocol.gates import TelegraphGate

    g = TelegraphGate(2.0, 1.0, seed=5)
    a = [g.stretch(1, k, k % 2 == 1) for k in range(2000)]
    assert a == [TelegraphGate(2.0, 1.0, seed=5).stretch(1, k, k % 2 == 1) for k in range(2000)]
    assert a != [g.stretch(0, k, k % 2 == 1) for k in range(2000)]
    assert np.mean(a[0::2]) == pytest.approx(2.0, rel=0.1)
    assert np.mean(a[1::2]) == pytest.approx(1.0, rel=0.1)


def test_while_every_orifice_is_closed_the_avalanche_waits(fill_ck, tmp_path):
    """Both orifices closed at the opening (the first avalanche starts when orifice 0
    opens, at 2 tau) and again from 6 to 7.5 tau (no exit, jam or avalanche end there:
    the avalanche waits); the listed closes and opens, and none else."""
    cfg = BASE.with_overrides(
        schedule={"kind": "times", "closed": [[[0.0, 2.0], [6.0, 7.5]], [[0.0, 3.0], [6.0, 7.5]]]},
        run={"fill_checkpoint": str(fill_ck), "max_time": 15.0, "n_avalanches": 100})
    run = hj.Run.create(tmp_path / "run", cfg)
    res = run.discharge(progress=False)
    r = _rows(run.results_path)
    t0 = res.run.ds.opened_at
    dt = cfg.protocol.check_every * cfg.contact.dt
    gate = [(o, kind, round(t - t0, 6)) for _, o, kind, t in r["events"]
            if kind in ("close", "open")]
    want = [(0, "close", 0.0), (1, "close", 0.0), (0, "open", 2.0), (1, "open", 3.0),
            (0, "close", 6.0), (1, "close", 6.0), (0, "open", 7.5), (1, "open", 7.5)]
    assert [(o, k) for o, k, _ in gate] == [(o, k) for o, k, _ in want]
    assert all(0.0 <= t - w < dt + 1e-9 for (_, _, t), (_, _, w) in zip(gate, want))
    first = r["avalanches"][0] if r["avalanches"] else None
    assert min(e[2] for e in r["exits"]) - t0 > 2.0
    if first is not None:
        assert 2.0 <= first[4] - t0 < 2.0 + dt + 1e-9
    quiet = (t0 + 6.0 + dt, t0 + 7.5)
    assert not [e for e in r["exits"] if quiet[0] < e[2] <= quiet[1]]
    assert not [e for e in r["events"] if e[2] == "jam" and quiet[0] < e[3] < quiet[1]]
    assert not [a for a in r["avalanches"] if quiet[0] < a[5] < quiet[1]]
