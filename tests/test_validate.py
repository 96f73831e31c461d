import math

import numpy as np
import pytest

from hopperjam.validate import beverloo_fit


def test_beverloo_fit_recovers_synthetic_law():
    D = np.arange(6.0, 13.0)
    W = 1.3 * (D - 1.2) ** 1.5
    dW = 0.01 * W
    rng = np.random.default_rng(0)
    f = beverloo_fit(D, W + rng.normal(size=D.size) * dW, dW)
    assert f["C"] == pytest.approx(1.3, abs=3 * f["dC"] + 1e-9)
    assert f["k"] == pytest.approx(1.2, abs=3 * f["dk"] + 1e-9)
    assert f["b"] == pytest.approx(1.5, abs=3 * f["db"] + 1e-9)


def _per_point(fake):
    """``validate.run_avalanche_study`` replaced: ``fake(D, n_orifices=, w=, width=,
    height=, n_avalanches=, wall_budget=, seed=, open_orifices=)`` gives each point's
    result (the simulations replaced; the study path itself runs in the tests below)."""
    def run(study, engine="cpu", workers=1, on_avalanche=None, log=print):
        stop = study.spec.stop
        return {p.key: fake(p.D, n_orifices=p.n_orifices, w=p.w,
                            width=p.config["hopper"]["width"],
                            height=p.config["fill"]["height"], n_avalanches=stop.n_avalanches,
                            wall_budget=stop.wall_budget, seed=p.seed,
                            open_orifices=p.config.get("protocol", {}).get("open_orifices"))
                for p in study.points}
    return run


@pytest.mark.parametrize("Ds, rc, last", [
    (["8"], 0, "no fit: the fits need 3 widths or more (--D); the rates only"),
    (["6", "8"], 0, "no fit: the fits need 3 widths or more (--D); the rates only"),
    (["6", "8", "10"], 0, "exponent free: needs 4 widths or more (--D); not fitted"),
    (["6", "7", "8", "9", "10", "11", "12"], 0, "exponent free: b = 1.50 +- "),
    (["6", "7", "8", "9"], 1, "no fit: a rate has no error (too few exits in 1 tau of counted "
                              "flow; raise --t-flow)"),
])
def test_validate_beverloo_rows_fits_and_progress(monkeypatch, capsys, Ds, rc, last):
    """``validate --beverloo`` wiring, the rates replaced by the law W = 1.3 (D - 1.2)^1.5
    (1 % errors; none for the last case): a row per D, the fits that the number of widths
    allows (no traceback with one or two), the progress callbacks of the fill and the
    flow driven, exit 1 when a rate has no error."""
    import hopperjam.validate as V
    from hopperjam import cli

    calls = []

    def fake_rate(D, t_flow=20.0, t_skip=3.0, progress=None, fill_progress=None, **kw):
        calls.append((D, t_flow, t_skip))
        fill_progress(1.0, 1e-3)
        for t in (0.0, 0.5 * t_flow, t_flow):
            progress(t)
        W = 1.3 * (D - 1.2) ** 1.5
        return W, (0.01 * W if rc == 0 else 0.0), 100

    monkeypatch.setattr(V, "discharge_rate", fake_rate)
    t_flow = "4" if rc else "20"
    assert cli.main(["validate", "--beverloo", "--D", *Ds, "--t-flow", t_flow]) == rc
    out, err = capsys.readouterr()
    assert [c[0] for c in calls] == [float(D) for D in Ds]
    assert all(c[1:] == (float(t_flow), 3.0) for c in calls)
    lines = out.splitlines()
    assert [float(ln.split()[0]) for ln in lines[1:1 + len(Ds)]] == [float(D) for D in Ds]
    assert lines[-1].startswith(last), out
    assert "Traceback" not in err and f"beverloo D = {Ds[-1]} ({len(Ds)}/{len(Ds)})" in err
    if len(Ds) >= 3 and rc == 0:
        assert "W = C (D - k)^(3/2): C = 1.300 +- " in out


def test_validate_avalanches_table_and_json(monkeypatch, capsys, tmp_path):
    """``hopperjam validate --avalanches`` wiring: each point's sizes go into the table
    and the JSON (the simulations replaced by seeded exponential sizes; the physics is
    in tests/test_clogging.py), s_m/s0 comes with its error and p-value, and the exit
    status is 0 when the checks pass."""
    import json

    import hopperjam.validate as V
    from hopperjam import cli

    rng = np.random.default_rng(3)
    means = {(1, 3.0): 40.0, (1, 3.5): 80.0, (1, 4.0): 300.0, (2, 3.0): 2 * 100.0}
    calls = []

    def fake(D, n_orifices=1, w=0.0, width=24.0, height=20.0, n_avalanches=50, **kw):
        calls.append((D, n_orifices, w, width, height, n_avalanches))
        s = rng.exponential(means[(n_orifices, D)], n_avalanches).astype(np.int64) + 1
        return dict(sizes=s, per_orifice=np.c_[s], unjams=np.ones((s.size, n_orifices), int),
                    durations=np.ones(s.size), events=[], t_discharge=10.0, wall=1.0,
                    n_grains=100, open=8000 if D == 4.0 else 7)  # (D = 4: a long one cut)

    monkeypatch.setattr(V, "run_avalanche_study", _per_point(fake))
    monkeypatch.chdir(tmp_path)  # the default store, runs/validate-avalanches
    rc = cli.main(["validate", "--avalanches", "--D", "3", "3.5", "4", "--D2", "3",
                   "--w", "5", "--n", "200", "--width", "20", "--height", "15", "--json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    res = json.loads(out[out.index("{"):])
    assert [p["n"] for p in res["single"]] == [200, 200, 200]
    assert res["fit"]["C"] > 0
    # the avalanches cut off by the budget: a column, and a note where one is over <s>
    assert [p["open"] for p in res["single"]] == [7, 7, 8000]
    d4 = res["single"][2]
    assert d4["mean_c"] == pytest.approx(d4["mean"] + 8000 / 200)
    # (8000/200 = 40 grains over the se of about 21; 7/200 is under the others')
    (note,) = [ln for ln in out.splitlines() if ln.startswith("the budget's unfinished")]
    assert note.endswith(f"a longer --budget narrows it: D = 4: <s>c = {d4['mean_c']:.1f}")
    (two,) = res["double"]
    assert two["width"] == 23.0  # widened so that the gap fits: 2 D + w + 12
    assert calls[-1] == (3.0, 2, 5.0, 23.0, 15.0, 200)
    assert two["ratio"] == pytest.approx(two["sm"] / res["single"][0]["mean"])
    assert abs(two["ratio"] - 2.5) < 3 * two["ratio_err"] and two["p_not_above"] < 1e-6
    assert two["unjams"] == 400


def test_validate_avalanches_control(monkeypatch, capsys, tmp_path):
    """``--control``: each two-orifice hopper is run again with orifice 0 open only (same
    width, seed and height); its sizes are compared with s0 (two-sided) and with s_m."""
    import json

    import hopperjam.validate as V
    from hopperjam import cli

    rng = np.random.default_rng(5)
    calls = []

    def fake(D, n_orifices=1, w=0.0, width=24.0, height=20.0, n_avalanches=50,
             open_orifices=None, **kw):
        calls.append((n_orifices, w, width, open_orifices))
        mean = 40.0 if n_orifices == 1 or open_orifices == [0] else 160.0
        s = rng.exponential(mean, n_avalanches).astype(np.int64) + 1
        return dict(sizes=s, per_orifice=np.c_[s], unjams=np.ones((s.size, n_orifices), int),
                    durations=np.ones(s.size), events=[], t_discharge=10.0, wall=1.0,
                    n_grains=100)

    monkeypatch.setattr(V, "run_avalanche_study", _per_point(fake))
    monkeypatch.chdir(tmp_path)  # the default store, runs/validate-avalanches
    rc = cli.main(["validate", "--avalanches", "--D", "3", "--D2", "3", "--w", "5", "10",
                   "--n", "300", "--width", "20", "--height", "15", "--control", "--json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "control" in out
    res = json.loads(out[out.index("{"):])
    assert calls[-2:] == [(2, 5.0, 23.0, [0]), (2, 10.0, 28.0, [0])]
    for c, two in zip(res["control"], res["double"]):
        assert c["width"] == two["width"] and c["n"] == 300
        # same distribution as s0: ratio near 1 and no rank difference called
        assert abs(c["ratio_s0"] - 1.0) < 3 * c["ratio_s0_err"] and c["p_equal_s0"] > 1e-3
        # s_m / 2 = 80 against s_c = 40: clearly above
        assert abs(c["sm_over_sc"] - 2.0) < 3 * c["sm_over_sc_err"] and c["p_not_above"] < 1e-6


def test_validate_avalanches_pools_seeds(monkeypatch, capsys, tmp_path):
    """``--seed 0 1 2``: every point runs once per seed and the sizes are pooled (the
    table's n and mean are those of the pooled sizes; the JSON keeps them per seed)."""
    import json

    import hopperjam.validate as V
    from hopperjam import cli

    seen = []

    def fake(D, n_orifices=1, w=0.0, width=24.0, height=20.0, n_avalanches=50, seed=0, **kw):
        seen.append((n_orifices, seed))
        s = np.arange(1, n_avalanches + 1, dtype=np.int64) * (seed + 1) * n_orifices
        return dict(sizes=s, per_orifice=np.c_[s], unjams=np.ones((s.size, n_orifices), int),
                    durations=np.ones(s.size), events=[], t_discharge=10.0, wall=1.0,
                    n_grains=100)

    monkeypatch.setattr(V, "run_avalanche_study", _per_point(fake))
    monkeypatch.chdir(tmp_path)  # the default store, runs/validate-avalanches
    cli.main(["validate", "--avalanches", "--D", "3", "--D2", "3", "--w", "5", "--n", "4",
              "--seed", "0", "1", "2", "--json"])
    out = capsys.readouterr().out
    res = json.loads(out[out.index("{"):])
    assert sorted(seen) == [(1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2)]
    assert res["seeds"] == [0, 1, 2]
    one, two = res["single"][0], res["double"][0]
    assert one["sizes_by_seed"] == [[1, 2, 3, 4], [2, 4, 6, 8], [3, 6, 9, 12]]
    assert one["n"] == 12 and one["mean"] == pytest.approx(60 / 12)
    assert one["t"] == 30.0
    assert two["n"] == 12 and two["sm"] == pytest.approx(one["mean"])  # <s>/2, sizes doubled
    # the seeds (fills) against each other: se over fills of sums 10, 20, 30 of 4 sizes
    # each, mean 5: sqrt(3/2 * (10^2 + 0 + 10^2)) / 12
    assert one["se_fills"] == pytest.approx(math.sqrt(1.5 * 200.0) / 12)
    assert 0 < one["p_fills"] < 1 and f"p = {one['p_fills']:.2g}, se over fills 1.4" in out


def test_avalanche_point_continues_its_stored_run(tmp_path):
    """``store``: a point already in the study folder is read back, not run again; asked
    for more avalanches, its run continues from its checkpoint and gives exactly the
    sizes of one uninterrupted run (a D = 2 orifice in a hopper 8 d wide, filled to 4 d:
    it clogs within seconds)."""
    import hopperjam as hj
    from hopperjam.validate import avalanche_sizes_for

    db = tmp_path / "av"
    kw = dict(width=8.0, height=4.0, wall_budget=120, seed=1)
    first = avalanche_sizes_for(2.0, n_avalanches=1, store=db, **kw)
    again = avalanche_sizes_for(2.0, n_avalanches=1, store=db, **kw)
    assert again["sizes"].tolist() == first["sizes"].tolist()
    assert again["t_discharge"] == first["t_discharge"]
    (pdir,) = (db / "points").iterdir()
    assert hj.Run.open(pdir).summary()["status"] == "done"
    more = avalanche_sizes_for(2.0, n_avalanches=2, store=db, **kw)
    straight = avalanche_sizes_for(2.0, n_avalanches=2, **kw)
    assert more["sizes"].tolist() == straight["sizes"].tolist()
    assert more["sizes"].tolist()[:1] == first["sizes"].tolist()
    assert more["sizes"][1] > 10  # (seed 1: 34 grains, 35 tau of flow after the resume)
    assert more["t_discharge"] == straight["t_discharge"]
    assert more["wall"] > first["wall"]  # summed over the calls
    assert len(more["events"]) == len(straight["events"])
    assert first["open"] == more["open"] == 0  # each has its avalanches: none unfinished
    assert len(list((db / "fills").iterdir())) == 1  # filled once


def test_avalanche_point_stopped_by_its_budget_keeps_the_unfinished_avalanche(tmp_path):
    """A run whose wall budget ends before its avalanches (a D = 5 d orifice in a hopper
    10 d wide, which flows for long) returns ``open``, the exits of the avalanche it
    was in: with the finished avalanches' sizes, every exit the run recorded; the point
    is left unfinished ("stopped"), for the next call to continue."""
    import hopperjam as hj
    from hopperjam.validate import avalanche_sizes_for

    db = tmp_path / "av"
    r = avalanche_sizes_for(5.0, n_avalanches=50, width=10.0, height=6.0, wall_budget=4,
                            seed=1, store=db)
    (pdir,) = (db / "points").iterdir()
    run = hj.Run.open(pdir)
    assert run.summary()["status"] == "stopped"
    ex = run.exits()
    assert r["open"] + int(r["sizes"].sum()) == len(ex)
    assert int((ex["avalanche"] == len(r["sizes"])).sum()) == r["open"]
    assert r["t_discharge"] < 2.0 or r["open"] > 0  # (2 tau: grains are leaving by then)


def test_avalanche_point_matches_the_record_of_the_old_path():
    """The new path (a point of a study: its fill made by ``Run.fill`` in the study's
    fills/ folder and saved, its discharge started by ``Run.discharge`` from that
    checkpoint) gives the avalanches that the old ``avalanche_sizes_for`` (its own fill,
    its own DischargeRun on the engine the fill left) gave for the same point before
    the change: D = 3 d, a hopper 12 d wide filled to 10 d, seed 0, three avalanches
    (tests/data/validate_avalanche_record.json, recorded with the old code)."""
    import json
    from pathlib import Path

    from hopperjam.validate import avalanche_sizes_for

    rec = json.loads((Path(__file__).parent / "data" /
                      "validate_avalanche_record.json").read_text())
    r = avalanche_sizes_for(3.0, width=12.0, height=10.0, n_avalanches=3, wall_budget=1200,
                            seed=0)
    assert r["sizes"].tolist() == rec["sizes"]
    assert r["per_orifice"].tolist() == rec["per_orifice"]
    assert r["unjams"].tolist() == rec["unjams"]
    assert r["durations"].tolist() == rec["durations"]
    assert [list(e) for e in r["events"]] == rec["events"]
    assert r["t_discharge"] == rec["t_discharge"]
    assert r["n_grains"] == rec["n_grains"] and r["open"] == rec["open"]


def test_validate_avalanches_store_is_a_study_of_runs(tmp_path, capsys):
    """``validate --avalanches --store DIR`` on a tiny point: DIR is a study folder
    (study.toml, study.json, points/<key>/ and fills/<key>/), its point a run folder that
    ``hj.Run.open`` reads (the JSON's sizes are its avalanches), ``hopperjam study
    status`` reads the folder; the same command again reads the point back (nothing
    run); a --store file of the old format (one results database of point runs) is
    refused in one line, the file left as it was."""
    import json

    import hopperjam as hj
    from hopperjam import cli
    from hopperjam.store import Store
    from hopperjam.studies import study_status

    db = tmp_path / "av"
    argv = ["validate", "--avalanches", "--D", "2", "--w", "--n", "1", "--width", "8",
            "--height", "4", "--budget", "120", "--seed", "1", "--store", str(db), "--json"]
    cli.main(argv)
    out, err = capsys.readouterr()
    res = json.loads(out[out.index("{"):])
    assert (db / "study.toml").is_file() and (db / "study.json").is_file()
    (pdir,) = (db / "points").iterdir()
    assert pdir.name == "D2_n1_w0_mu0.5_s1_L8_H4"
    av = hj.Run.open(pdir).avalanches()
    assert av["size"].tolist() == res["single"][0]["sizes"]
    assert len(list((db / "fills").iterdir())) == 1
    assert study_status(db)["totals"]["done"] == 1
    cli.main(argv)
    out2, err = capsys.readouterr()
    assert "(1 of 1 point runs finished there before)" in err
    assert json.loads(out2[out2.index("{"):])["single"] == res["single"]
    old = tmp_path / "old.sqlite"
    with Store(old) as st:
        st.new_run('validate-avalanches {"D": 2.0, "seed": 1}', "{}", 1, "0.1")
    before = old.read_bytes()
    rc = cli.main(argv[:-3] + ["--store", str(old)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert err == (f"hopperjam: error: validate --store {old}: a results database of the "
                   f"old format (one run per point, before the points became a study's): "
                   f"not resumed; give a folder (the points' study, e.g. "
                   f"runs/validate-avalanches)\n")
    assert old.read_bytes() == before


def test_validate_avalanches_workers_interrupted_and_resumed(tmp_path):
    """``--workers 2`` with two seeds, stopped by SIGINT to the main process after the
    first avalanche (as GNU timeout or a batch system does): exit 130, one line, no
    traceback. The same command again continues from the store and gives the sizes that
    the same point and seed give in one uninterrupted in-process run."""
    import json
    import signal
    import subprocess
    import sys

    db = tmp_path / "av"
    cmd = [sys.executable, "-m", "hopperjam.cli", "validate", "--avalanches", "--D", "2", "--w",
           "--n", "2", "--width", "8", "--height", "4", "--budget", "120", "--workers", "2",
           "--seed", "0", "1", "--store", str(db), "--json"]
    # SIGINT's default disposition in the command, as a terminal or a batch system gives
    # it: a shell without job control starts its background jobs with SIGINT ignored
    # (POSIX), and Python then installs no KeyboardInterrupt handler (a CI run under
    # `nohup ... &` got rc 1 here, the command's results, not 130)
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    err = []
    for line in p.stderr:
        err.append(line)
        if "avalanche 1/2:" in line:
            p.send_signal(signal.SIGINT)
            break
    rest_out, rest_err = p.communicate(timeout=120)
    err = "".join(err) + rest_err
    assert p.returncode == 130, err
    assert "validate: interrupted" in err and str(db) in err
    assert "Traceback" not in err, err
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 1) and "Traceback" not in r.stderr, r.stderr  # 1: too few to pass
    assert f"results in {db}" in r.stderr
    res = json.loads(r.stdout[r.stdout.index("{"):])
    (one,) = res["single"]
    assert [len(s) for s in one["sizes_by_seed"]] == [2, 2]
    from hopperjam.validate import avalanche_sizes_for

    ref = avalanche_sizes_for(2.0, width=8.0, height=4.0, n_avalanches=2, wall_budget=120,
                              seed=1)
    assert one["sizes_by_seed"][1] == ref["sizes"].tolist()
    import hopperjam as hj

    # each point and seed continued its run (one run in its folder), not filled again
    assert sorted(p.name for p in (db / "fills").iterdir()) == sorted(
        p.name for p in (db / "fills").iterdir() if (p / "fill.ckpt.npz").is_file())
    assert len(list((db / "fills").iterdir())) == 2
    for pdir in (db / "points").iterdir():
        assert hj.Run.open(pdir).run_id == 1
    # all there now: a third call reads both back
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert "(2 of 2 point runs finished there before)" in r.stderr, r.stderr


@pytest.mark.parametrize("kind", ["not a database", "a run's folder", "a run's database"])
def test_validate_avalanches_bad_store(tmp_path, capsys, kind):
    """A --store that is a file (notes, or a hopperjam run's results database) or a
    folder that this command did not make (a run's: the points' study must not land in
    it): one line naming the option and the path, exit 2, the path left as it was."""
    import sqlite3

    from hopperjam import cli
    from hopperjam.store import Store

    path = tmp_path / "x.sqlite"
    if kind != "not a database":
        db = tmp_path / "run" / "results.sqlite"
        db.parent.mkdir()
        with Store(db) as st:
            st.new_run("r", "", 0, "x")
        path = db if kind == "a run's database" else db.parent
    else:
        path.write_text("my notes, not a database\n" * 100)
    rc = cli.main(["validate", "--avalanches", "--D", "3", "--w", "--store", str(path)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and f"--store {path}" in err, err
    if kind == "a run's folder":
        assert err.endswith("holds files that are not a validate --avalanches study (no "
                            f"{path / 'study.toml'} made by it): give another folder\n")
        assert sorted(p.name for p in path.iterdir()) == ["results.sqlite"]
    else:
        assert err.endswith(": is a file; give a folder (the points' study, e.g. "
                            "runs/validate-avalanches)\n")
    if kind == "a run's database":
        with sqlite3.connect(path) as c:
            assert c.execute("SELECT name FROM runs").fetchall() == [("r",)]
    elif kind == "not a database":
        assert path.read_text() == "my notes, not a database\n" * 100


@pytest.mark.parametrize("argv, msg", [
    (["--avalanches", "--D", "3", "--D2", "0", "--w", "5"],
     "validate --D2 = 0 (point w=5, hopper 24 d wide): must be > 0"),
    (["--avalanches", "--D", "3", "--D2", "3", "--w", "5", "-5"],
     "validate --w = -5 (point w=-5, hopper 24 d wide): must be >= 0"),
    (["--avalanches", "--D", "3", "--D2", "3", "--w", "0"],
     "validate --w = 0 (point w=0, hopper 24 d wide): orifices 0 and 1 overlap (gap 0 d)"),
    (["--avalanches", "--D", "3", "--seed", "0", "-1"], "validate --seed = -1: must be >= 0"),
    (["--avalanches", "--D", "3", "30", "--width", "20"],
     "validate --width = 20 (point D=30, hopper 20 d wide): orifice 0's left edge x = -5 d is "
     "closer than 1 d to the left wall (the orifices span D = 30 d: the width must be at "
     "least 32 d, or D smaller)"),
    (["--avalanches", "--D", "3", "--width", "20", "--height", "29"],
     "validate --height = 29 (point D=3, hopper 20 d wide): must be <= 28 d (the hopper's "
     "walls are 30 d high)"),
    (["--beverloo", "--D", "8", "39"],
     "validate --D = 39 (the hopper 40 d wide): orifice 0's left edge x = 0.5 d is closer "
     "than 1 d to the left wall (the orifices span D = 39 d: the width must be at least "
     "41 d, or D smaller)"),
    (["--beverloo", "--t-flow", "1"],
     "validate --t-flow = 1: must be > 3 tau (the first 3 tau of the flow are skipped)"),
])
def test_validate_bad_point_stops_before_any_run(monkeypatch, tmp_path, capsys, argv, msg):
    """A bad point anywhere in the list is one line naming the flag and its value, exit
    2, before any point runs (the good ones first would spend their budgets) and before
    the --store is made."""
    import hopperjam.validate as V
    from hopperjam import cli

    def no_run(*a, **kw):
        raise AssertionError("a point ran")

    monkeypatch.setattr(V, "run_avalanche_study", no_run)
    monkeypatch.setattr(V, "discharge_rate", no_run)
    db = tmp_path / "sub" / "av"
    store = ["--store", str(db)] if "--avalanches" in argv else []  # (its flag only)
    rc = cli.main(["validate", *argv, *store])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    assert err == f"hopperjam: error: {msg}\n"
    assert not db.parent.exists()


def test_validate_avalanches_cuda_runs_every_point_and_seed_at_once(monkeypatch, capsys,
                                                                     tmp_path):
    """``--engine cuda``: the study holds every point (single orifices, two orifices,
    controls with orifice 1 plugged) and seed, run on the cuda engine (the study's GPU
    path, every point a replica of one engine), and each result lands in its own row
    (the GPU is replaced by seeded sizes; the study's GPU path itself is tested under
    the CUDA simulator in tests/test_cuda_sim.py)."""
    import json

    import hopperjam.validate as V
    from hopperjam import cli
    from hopperjam.cli import validate as validate_cli

    batches = []

    def fake(D, n_orifices=1, w=0.0, n_avalanches=50, seed=0, open_orifices=None, **kw):
        batches[-1][1].append((D, n_orifices, w, open_orifices, seed))
        mean = 40.0 if n_orifices == 1 or open_orifices == [0] else 160.0
        s = np.random.default_rng(seed).exponential(mean, n_avalanches).astype(np.int64) + 1
        return dict(sizes=s, per_orifice=np.c_[s], unjams=np.ones((s.size, n_orifices), int),
                    durations=np.ones(s.size), events=[], t_discharge=1.0, wall=1.0,
                    n_grains=100)

    def fake_run(study, engine="cpu", **kw):
        batches.append((engine, []))
        return _per_point(fake)(study, engine, **kw)

    monkeypatch.setattr(validate_cli, "_check_cuda", lambda: None)
    monkeypatch.setattr(V, "run_avalanche_study", fake_run)
    monkeypatch.chdir(tmp_path)
    rc = cli.main(["validate", "--avalanches", "--engine", "cuda", "--D", "3", "--w", "5",
                   "--control", "--n", "300", "--seed", "0", "7", "--json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    ((engine, pts),) = batches
    assert engine == "cuda"
    assert pts == [(3.0, 1, 0.0, None, 0), (3.0, 1, 0.0, None, 7), (3.0, 2, 5.0, None, 0),
                   (3.0, 2, 5.0, None, 7), (3.0, 2, 5.0, [0], 0), (3.0, 2, 5.0, [0], 7)]
    res = json.loads(out[out.index("{"):])
    assert res["single"][0]["n"] == res["double"][0]["n"] == res["control"][0]["n"] == 600
    c = res["control"][0]
    assert abs(c["ratio_s0"] - 1.0) < 0.1 and abs(c["sm_over_sc"] - 2.0) < 0.3


def test_discharge_rate_counts_exits_after_the_skip():
    """validate.discharge_rate (behind ``validate --beverloo``) on a small hopper with
    soft, fast contacts: grains flow through a D = 5 orifice, and W is the exits after
    t_skip over the time (equal blocks: their mean rate is the total rate)."""
    from hopperjam.engines.cpu import ContactParams
    from hopperjam.validate import discharge_rate

    W, dW, n = discharge_rate(5.0, width=14.0, height=8.0, t_flow=5.0, t_skip=1.0, threads=1,
                              params=ContactParams(kn=2e5, dt=5e-5), ke_fill=1e-3)
    assert n > 10
    assert W == pytest.approx(n / 4.0, rel=1e-12)
    assert dW >= 0.0


def test_show_lists_the_runs_of_a_store(tmp_path, capsys):
    """``hopperjam show FILE``: one line per stored run, with its avalanche count, mean
    size and standard error and, for a point of an old-format validate --avalanches
    store (one results database, a run per point), its parameters;
    ``--run N`` prints that run's avalanches; a wrong N or a file that is not a
    database is one line."""
    import math

    from hopperjam import cli
    import json

    from hopperjam.store import Store
    from hopperjam.validate import POINT_PREFIX

    db = tmp_path / "av.sqlite"
    sizes = [3, 10, 41]
    name = POINT_PREFIX + json.dumps(dict(D=3.0, n_orifices=2, w=10.0, width=28.0, height=15.0,
                                          seed=11, ke_fill=1e-4, open_orifices=[0],
                                          version="0.1"), sort_keys=True)
    with Store(db) as st:
        rid = st.new_run(name, "{}", 11, "test")
        st.commit(rid, avalanches=[dict(idx=k, size=s, size_per_orifice=[s, 0],
                                        unjams_per_orifice=[0, 0], start_time=k, end_time=k + 0.5,
                                        duration=0.5, steps=100) for k, s in enumerate(sizes)])
        st.set_status(rid, "done")
        st.new_run("something else", "", 0, "test")
    assert cli.main(["show", str(db)]) == 0
    out = capsys.readouterr().out
    line = [ln for ln in out.splitlines() if ln.strip().startswith("1 ")][0]
    se = math.sqrt(sum((s - 18.0) ** 2 for s in sizes) / 2 / 3)
    assert line.split()[:6] == ["1", "done", "3", "18.00", "+-", f"{se:.2f}"]
    assert "D=3 orifices 2 w=10 open [0] width 28 height 15 seed 11" in line
    assert "something else" in out
    assert cli.main(["show", str(db), "--run", "1"]) == 0
    out = capsys.readouterr().out
    assert "3 avalanches, mean s = 18.00" in out and "seed 11" in out.splitlines()[0]
    assert cli.main(["show", str(db), "--run", "9"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--run 9" in err and "runs 1, 2" in err
    bad = tmp_path / "notes.txt"
    bad.write_text("not a database\n" * 50)
    assert cli.main(["show", str(bad)]) == 2
    assert "not a results database" in capsys.readouterr().err


def test_avalanche_log_eta(monkeypatch, capsys):
    """validate --avalanches' line per avalanche: count out of n and an ETA from the
    rate since this call's first avalanche, capped by the budget left; it survives
    pickling (the --workers path) with its clock restarted."""
    import pickle

    from hopperjam.cli import validate as validate_cli

    clock = [1000.0]
    monkeypatch.setattr(validate_cli.time, "monotonic", lambda: clock[0])
    log = validate_cli._AvalancheLog("w=5", n=10, budget=3600.0)
    row = dict(size=7, size_per_orifice=[3, 4], unjams_per_orifice=[0, 1])
    clock[0] += 100.0
    log(dict(row, idx=2))  # resumed at 3 avalanches: no rate yet
    clock[0] += 60.0
    log(dict(row, idx=4))  # 2 avalanches in 60 s: 5 left take 150 s
    clock[0] += 3400.0
    log(dict(row, idx=5))  # 3 in 3460 s: 4 left would take 4613 s; 40 s of budget left
    log(dict(row, idx=9))
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == ("  w=5: avalanche 3/10: s = 7 (per orifice [3, 4], unjams [0, 1]), "
                        "at most 0:58:20 left (--budget)")
    assert lines[1].endswith("avalanche 5/10: s = 7 (per orifice [3, 4], unjams [0, 1]), "
                             "ETA 0:02:30")
    assert lines[2].endswith("ETA 0:00:40") and lines[3].endswith("point done")
    clock[0] = 5.0
    again = pickle.loads(pickle.dumps(log))
    assert again.first is None and again.t0 == 5.0 and again.n == 10


def test_validate_avalanches_plot(monkeypatch, capsys, tmp_path):
    """``--plot FILE``: the figure of the size distributions, <s>(D) with its fit and
    s_m/s0 against w (with the control); a wrong format is refused before anything runs."""
    import json

    import hopperjam.validate as V
    from hopperjam import cli

    rng = np.random.default_rng(8)

    def fake(D, n_orifices=1, w=0.0, n_avalanches=50, open_orifices=None, **kw):
        mean = 40.0 * np.exp(0.3 * (D ** 2 - 9)) * (2 if n_orifices == 2 else 1)
        mean *= 0.5 if open_orifices == [0] else 1.0
        s = rng.exponential(mean, n_avalanches).astype(np.int64) + 1
        return dict(sizes=s, per_orifice=np.c_[s], unjams=np.ones((s.size, n_orifices), int),
                    durations=np.ones(s.size), events=[], t_discharge=10.0, wall=1.0,
                    n_grains=100)

    monkeypatch.setattr(V, "run_avalanche_study", _per_point(fake))
    monkeypatch.chdir(tmp_path)
    args = ["validate", "--avalanches", "--D", "3", "3.5", "--w", "5", "10", "--n", "50",
            "--control", "--json"]
    assert cli.main(args + ["--plot", "fig.txt"]) == 2
    assert "--plot fig.txt: unknown figure format 'txt'" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # refused before the store was made
    cli.main(args + ["--plot", "fig.png"])
    out = capsys.readouterr().out
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig = V.plot_avalanche_check(json.loads(out[out.index("{"):]), tmp_path / "again.pdf")
    a, b, c = fig.axes
    assert len(a.get_lines()) == 2 + 2 + 2  # two D's, two w's, two controls
    assert b.get_yscale() == "log" and len(b.get_lines()) >= 1  # the fit curve
    legend = [t.get_text() for t in c.get_legend().get_texts()]
    assert legend == [r"$s_m/s_0$, two orifices", r"$s_c/s_0$, orifice 1 plugged"]
    assert (tmp_path / "again.pdf").stat().st_size > 1000
    # the optional centred orifice in a wider hopper (docs/data/plot_avalanches.py)
    res = json.loads(out[out.index("{"):])
    res["wide"] = [dict(w=10.0, width=29.0, n=3, sizes=[5, 50, 500], ratio_s0=1.2,
                        ratio_s0_err=0.3)]
    a, _, c = V.plot_avalanche_check(res, tmp_path / "wide.png").axes
    assert len(a.get_lines()) == 2 + 2 + 2 + 1
    assert "one orifice, centred, 29 d wide (n = 3)" in [t.get_text() for t in
                                                         a.get_legend().get_texts()]
    assert [t.get_text() for t in c.get_legend().get_texts()][-1] == (
        r"$s/s_0$, one centred orifice, same width")
    # the optional single-orifice points of wider hoppers (docs/data/plot_s0.py): a line
    # in (a), an open marker in (b), and (b)'s filled markers then name their width
    res["single_wide"] = [dict(D=3.5, n=3, mean=60.0, err=20.0, sizes=[5, 50, 125],
                               width=39.0)]
    for p in res["single"]:
        p["width"] = 20.0
    a, b, _ = V.plot_avalanche_check(res, tmp_path / "single_wide.png").axes
    assert len(a.get_lines()) == 2 + 2 + 2 + 1 + 1
    assert "one orifice, D = 3.5, 39 d wide (n = 3)" in [t.get_text() for t in
                                                         a.get_legend().get_texts()]
    assert [t.get_text() for t in b.get_legend().get_texts()][1:] == [
        "hopper 20 d wide", "hopper 39 d wide"]
    (bars,) = [c for c in b.containers if c.get_label() == "hopper 39 d wide"]
    assert bars.lines[0].get_xydata().tolist() == [[3.5, 60.0]]
    assert a.get_xlabel() == "avalanche size s [grains]"
    # means over a factor of 10 apart (docs/data/plot_s0.py with D = 4.5 d): (a) draws
    # s/<s>, each against its own mean, with exp(-x); a second fit through the widest
    # hoppers is drawn dash-dotted in (b)
    res["single_wide"].append(dict(D=4.5, n=2, mean=1250.0, err=750.0, sizes=[500, 2000],
                                   width=40.0))
    res["fit_wide"] = dict(A=1.3, C=0.38, dC=0.02)
    a, b, _ = V.plot_avalanche_check(res, tmp_path / "scaled.png").axes
    assert a.get_xlabel().startswith("avalanche size over its mean")
    assert a.get_ylabel() == r"P(S/$\langle s\rangle$ > x)"
    lines = {ln.get_label(): ln for ln in a.get_lines()}
    assert r"$e^{-x}$ (exponential)" in lines
    x45 = lines["one orifice, D = 4.5, 40 d wide (n = 2)"].get_xdata()
    assert list(x45[:2]) == pytest.approx([0.4, 1.6])
    (fw,) = [ln for ln in b.get_lines() if ln.get_label().startswith("widest hoppers")]
    assert fw.get_xdata()[-1] == 4.5 and fw.get_ydata()[-1] == pytest.approx(
        1.3 * np.exp(0.38 * 4.5 ** 2))


def test_avalanche_study_points_express_the_old_hopper_and_fill(tmp_path):
    """A validate study's points hold in their config what the old path built in code:
    the hopper (width, walls 1.2 width + 6 d, D, n_orifices, w), the fill (height,
    settled to 1e-4 m g d per grain within 80 tau, fill.seed), the contact law, the
    seed of the arch-breaking draws (run.seed) and, for a control, the plugged orifice
    (protocol.open_orifices); the control shares its two-orifice hopper's fill. Nothing
    runs here."""
    from hopperjam.config import load_config
    from hopperjam.engines.cpu import ContactParams
    from hopperjam.validate import avalanche_hopper, avalanche_point, avalanche_study

    prm = ContactParams(kn=2e5, dt=5e-5, mu=0.3)
    study = avalanche_study(tmp_path / "st", [
        avalanche_point("D=3", 3.0, width=20.0),
        avalanche_point("w=5", 3.5, 2, 5.0, width=23.0),
        avalanche_point("control w=5", 3.5, 2, 5.0, width=23.0, open_orifices=[0])],
        seeds=[11], n_avalanches=7, wall_budget=30.0, height=15.0, params=prm)
    one, two, ctl = study.points
    assert [p.key for p in study.points] == [
        "D3_n1_w0_mu0.3_s11_L20_H15", "D3.5_n2_w5_mu0.3_s11_L23_H15",
        "D3.5_n2_w5_mu0.3_s11_L23_H15_open0"]
    assert ctl.fill_key == two.fill_key != one.fill_key
    for p, h in ((one, avalanche_hopper(3.0, width=20.0)),
                 (ctl, avalanche_hopper(3.5, 2, 5.0, width=23.0))):
        c = load_config(study.pdir(p) / "config.toml")
        assert c.geometry() == h
        assert (c.fill.height, c.fill.ke_threshold, c.fill.t_max, c.fill.seed) == (
            15.0, 1e-4, 80.0, 11)
        assert c.contact_params() == prm
        assert (c.run.seed, c.run.n_avalanches, c.run.wall_budget) == (11, 7, 30.0)
    assert load_config(study.pdir(ctl) / "config.toml").protocol.open_orifices == [0]
    assert load_config(study.pdir(two) / "config.toml").protocol.open_orifices is None
