"""Behaviour unchanged, bit for bit: a fixed-seed discharge run of a tiny two-orifice
hopper gives the avalanche sequence recorded from the code before the run path moved
into the library (``tests/data/discharge_record.json``, written by
``tests/data/make_discharge_record.py``): sizes, per-orifice sizes, exit and event
times, through the command line, and stopped after its first avalanche and resumed."""
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
RECORD = json.loads((DATA / "discharge_record.json").read_text())


def _maker():
    spec = importlib.util.spec_from_file_location("make_discharge_record",
                                                  DATA / "make_discharge_record.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MAKER = _maker()


def _results(out):
    return dict(config=RECORD["config"], **MAKER.read_results(Path(out) / "results.sqlite"))


def _hj(*args):
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "hopperjam.cli", *map(str, args)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return r


def test_the_record_is_the_config_of_its_maker():
    assert RECORD["config"] == MAKER.CONFIG
    assert [a[1] for a in RECORD["avalanches"]] == [55, 32, 19]
    assert all(sum(a[2]) == a[1] for a in RECORD["avalanches"])


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """The command line's run of the record's config (it fills first)."""
    d = tmp_path_factory.mktemp("record")
    cfg = d / "record.toml"
    cfg.write_text(RECORD["config"])
    _hj("run", cfg, "--out", d / "run", "--quiet")
    return d


def test_the_command_line_gives_the_recorded_sequence(cli_run):
    assert _results(cli_run / "run") == RECORD


def test_a_run_stopped_and_resumed_gives_the_recorded_sequence(cli_run, tmp_path):
    """From the same fill: one avalanche, then --resume with the record's three."""
    fill = cli_run / "run" / "fill.ckpt.npz"
    text = RECORD["config"].replace("n_avalanches = 3", "n_avalanches = 1")
    text += f'fill_checkpoint = "{fill}"\n'
    cfg = tmp_path / "one.toml"
    cfg.write_text(text)
    out = tmp_path / "run"
    _hj("run", cfg, "--out", out, "--quiet")
    assert len(_results(out)["avalanches"]) == 1
    full = tmp_path / "three.toml"
    full.write_text(text.replace("n_avalanches = 1", "n_avalanches = 3"))
    _hj("run", "--resume", out, full, "--quiet")
    assert _results(out) == RECORD


@pytest.fixture(scope="module")
def api_run(tmp_path_factory):
    """The library's run of the record's config: Run.create, fill, discharge."""
    import hopperjam as hj

    d = tmp_path_factory.mktemp("api") / "run"
    run = hj.Run.create(d, hj.load_config(RECORD["config"]))
    fill = run.fill(threads=1, progress=False)
    assert fill.settled and fill.height == fill.fill_height > 0
    res = run.discharge(progress=False)
    assert (res.status, res.avalanches, res.reason) == ("done", 3, "3 avalanches recorded")
    return run


def test_the_library_gives_the_recorded_sequence(api_run):
    assert _results(api_run.path) == RECORD
    assert (api_run.path / "config.toml").read_text() == RECORD["config"]


def test_the_run_tables_hold_the_recorded_sequence(api_run):
    """avalanches(), avalanches(per_orifice=True) (the long table), exits(), events()."""
    import hopperjam as hj

    run = hj.Run.open(api_run.path)
    av = run.avalanches()
    rec = RECORD["avalanches"]
    assert av["idx"].tolist() == [a[0] for a in rec]
    assert av["size"].tolist() == [a[1] for a in rec]
    assert av["start"].tolist() == [a[4] for a in rec] and av["end"].tolist() == [a[5] for a in rec]
    per = run.avalanches(per_orifice=True)
    assert list(per.columns) == ["idx", "orifice", "size", "unjams"]
    assert per.values.tolist() == [[a[0], o, s, u] for a in rec
                                   for o, (s, u) in enumerate(zip(a[2], a[3]))]
    ex, ev = run.exits(), run.events()
    assert ex[["avalanche", "orifice", "time"]].values.tolist() == RECORD["exits"]
    assert ev[["avalanche", "orifice", "kind", "time"]].values.tolist() == RECORD["events"]
    # the same times on the opening's clock (the first avalanche's start)
    assert run.t_open == rec[0][4]
    assert (ex["time_since_open"] == ex["time"] - rec[0][4]).all()
    assert (av["start_since_open"] == av["start"] - rec[0][4]).all()
    s = run.summary()
    assert s["status"] == "done" and s["avalanches"] == 3
    assert s["mean_size"] == sum(a[1] for a in rec) / 3
    assert s["exits"] == [sum(1 for e in RECORD["exits"] if e[1] == o) for o in (0, 1)]


def test_the_run_timeline_holds_the_recorded_sequence(api_run):
    """Run.timeline(): the rows (plain data, the runs layer); the analysis' RunTimeline
    built from the run as from its store."""
    import numpy as np

    import hopperjam as hj
    from hopperjam.analysis.timeline import RunTimeline
    from hopperjam.store import Store

    run = hj.Run.open(api_run.path)
    rows = run.timeline()
    assert rows.n_orifices == 2 and rows.exits.tolist() == [[float(v) for v in e]
                                                            for e in RECORD["exits"]]
    assert [list(e) for e in rows.events] == RECORD["events"]
    tl = RunTimeline.from_run(run)
    assert tl.sizes_per_orifice.tolist() == [a[2] for a in RECORD["avalanches"]]
    with Store(api_run.path / "results.sqlite", read_only=True) as st:
        ts = RunTimeline.from_store(st, run.run_id)
    for k in (0, 1):
        assert np.array_equal(tl.exit_times(k), ts.exit_times(k))
        assert np.array_equal(tl.jammed_intervals(k), ts.jammed_intervals(k))


def test_a_library_run_interrupted_then_resumed_gives_the_recorded_sequence(api_run, tmp_path):
    """A stop request (as a Ctrl-C's: the thread's external stop) after the first
    avalanche ends discharge() at its next check with RunInterrupted, every result
    committed; Run.open(...).discharge() continues to the recorded sequence."""
    import hopperjam as hj
    from hopperjam.stopsignals import set_external_stop

    cfg = hj.load_config(RECORD["config"]).with_overrides(
        run={"fill_checkpoint": str(api_run.path / "fill.ckpt.npz")})
    run = hj.Run.create(tmp_path / "run", cfg)

    class StopAfterOne:
        seen = 0

        def start(self, run, total, t0):
            pass

        def on_avalanche(self, row):
            self.seen += 1

        def on_check(self, sim):
            pass

        def close(self):
            pass

    bar = StopAfterOne()
    prev = set_external_stop(lambda: bar.seen >= 1)
    try:
        with pytest.raises(hj.RunInterrupted) as e:
            run.discharge(progress=bar)
    finally:
        set_external_stop(prev)
    assert e.value.kept_all and isinstance(e.value, KeyboardInterrupt)
    assert e.value.out == tmp_path / "run"  # the way on, in the library's terms
    assert e.value.message.endswith(f"continue with hopperjam.Run.open({str(tmp_path / 'run')!r})"
                                    f".discharge()")
    assert len(run.avalanches()) == 1
    assert run.summary()["status"] == "running"
    res = hj.Run.open(tmp_path / "run").discharge(progress=False)
    assert res.status == "done"
    assert _results(tmp_path / "run") == RECORD


def test_the_folder_contract_refuses_what_it_would_break(tmp_path):
    """Run.create on a folder that holds a run, a study or a profile, Run.open of no
    folder or no run, and fill() into a started run's folder: one-line UserErrors (kinds
    of HopperjamError), nothing written."""
    import hopperjam as hj
    from hopperjam.store import Store

    cfg = hj.load_config(RECORD["config"])
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with Store(run_dir / "results.sqlite") as st:
        st.new_run("discharge", RECORD["config"], 3, "x")
    (run_dir / "config.toml").write_text(RECORD["config"])
    with pytest.raises(hj.UserError, match="already holds a run"):
        hj.Run.create(run_dir, cfg)
    with pytest.raises(hj.HopperjamError, match="holds a run started from the fill there"):
        hj.Run.open(run_dir).fill(threads=1, progress=False)
    assert not (run_dir / "fill.ckpt.npz").exists()
    study = tmp_path / "study"
    study.mkdir()
    (study / "study.json").write_text("{}")
    with pytest.raises(hj.UserError, match="a study folder"):
        hj.Run.create(study, cfg)
    prof = tmp_path / "prof"
    prof.mkdir()
    with Store(prof / "results.sqlite") as st:
        st.new_run("profile", "{}", 0, "x")
    with pytest.raises(hj.UserError, match="a profile folder"):
        hj.Run.create(prof, cfg)
    with pytest.raises(hj.UserError, match="no such directory"):
        hj.Run.open(tmp_path / "none")
    with pytest.raises(hj.UserError, match="no run in"):
        hj.Run.open(study)
    with pytest.raises(hj.ConfigError, match=r"hopper\.D = -3"):
        hj.Run.create(tmp_path / "bad", {"hopper": {"width": 12.0, "wall_height": 14.4,
                                                     "D": -3.0}, "fill": {"height": 9.6}})
    assert not (tmp_path / "bad").exists()
