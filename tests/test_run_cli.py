"""``hopperjam run`` as a user runs it (subprocesses, one numba thread): the results
database, resumption after kill -9, config errors."""
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest
from tiny import tiny_hopper

# the tiny hopper (tests/tiny.py), about 120 grains
TINY = tiny_hopper(ke_threshold=1e-5) + """\
[run]
n_avalanches = {n}
max_time = {max_time}
seed = 3
checkpoint_every = {ck}
{extra}
"""


def tiny(n=2, max_time=60.0, ck=60.0, extra=""):
    return TINY.format(n=n, max_time=max_time, ck=ck, extra=extra)


def _env():
    env = dict(os.environ)
    env["NUMBA_NUM_THREADS"] = "1"
    return env


def hj(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "hopperjam.cli", *map(str, args)],
                          env=_env(), capture_output=True, text=True, timeout=timeout)


def hj_start(*args):
    return subprocess.Popen([sys.executable, "-m", "hopperjam.cli", *map(str, args)],
                            env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)


def query(db, sql):
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def results(db):
    """Every result row of run 1, in insertion order."""
    return dict(
        avalanches=query(db, "SELECT * FROM avalanches WHERE run_id = 1 ORDER BY idx"),
        exits=query(db, "SELECT * FROM exits WHERE run_id = 1 ORDER BY rowid"),
        events=query(db, "SELECT * FROM events WHERE run_id = 1 ORDER BY rowid"))


@pytest.fixture(scope="module")
def fill_dir(tmp_path_factory):
    """One fill of the tiny hopper (``hopperjam fill``), shared by the tests."""
    d = tmp_path_factory.mktemp("fill")
    (d / "tiny.toml").write_text(tiny())
    r = hj("fill", d / "tiny.toml", "--out", d / "out", "--threads", 1, "--quiet")
    assert r.returncode == 0, r.stderr
    return d / "out"


def test_run_fills_then_records_consistent_results(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny(n=2, max_time=60.0))
    out = tmp_path / "run"
    r = hj("run", cfg, "--out", out, "--threads", 1)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert "2 avalanches recorded" in r.stdout and "mean s =" in r.stdout
    assert "grain-steps/s" in r.stdout and "per orifice: #0" in r.stdout
    for f in ("fill.ckpt.npz", "config.toml", "results.sqlite"):
        assert (out / f).is_file()
    db = out / "results.sqlite"
    tables = {t for (t,) in query(db, "SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"runs", "avalanches", "exits", "events", "checkpoints"} <= tables
    (run,) = query(db, "SELECT run_id, name, config, seed, code_version, status FROM runs")
    from hopperjam import __version__
    assert run[:4] == (1, "discharge", cfg.read_text(), 3)
    assert run[4].startswith(__version__) and run[5] == "done"
    res = results(db)
    assert len(res["avalanches"]) == 2
    for (_, idx, size, per, unjams, start, end, dur, steps, arch) in res["avalanches"]:
        assert size > 0 and sum(json.loads(per)) == size
        assert sum(1 for e in res["exits"] if e[1] == idx) == size
        assert end >= start and dur == pytest.approx(end - start) and steps > 0
        assert any(e[1] == idx and e[3] == "jam" for e in res["events"])
        assert json.loads(arch)[0]["removed"]
        assert all(start <= e[3] <= end + 1e-9 for e in res["exits"] if e[1] == idx)
    assert all(e[1] <= 2 and e[2] == 0 for e in res["exits"])  # one orifice
    assert {e[3] for e in res["events"]} <= {"jam", "unjam"}
    assert query(db, "SELECT count(*) FROM checkpoints") == [(1,)]
    # a second run into the same folder is refused; the results stay
    r2 = hj("run", cfg, "--out", out, "--threads", 1)
    assert r2.returncode == 2 and len(r2.stderr.strip().splitlines()) == 1
    assert "already holds a run" in r2.stderr and "--resume" in r2.stderr
    assert results(db) == res
    # show prints the table
    r3 = hj("show", out)
    assert r3.returncode == 0, r3.stderr
    assert "2 avalanches, mean s" in r3.stdout
    assert "running now" not in r3.stdout  # (a finished run: no line on who runs it)


def _checkpoint_step(db):
    try:
        rows = query(db, "SELECT step FROM checkpoints WHERE run_id = 1")
    except sqlite3.OperationalError:  # not created yet
        return None
    return rows[0][0] if rows else None


def _wait_for_progress(proc, db, min_wall):
    """Return once ``proc`` has run ``min_wall`` s and committed a checkpoint later than
    the one it started from, and 0.2 s more (somewhere between two checkpoints)."""
    t0 = time.monotonic()
    first = None
    while True:
        assert proc.poll() is None, f"the run ended before it was killed: {proc.stderr.read()}"
        step = _checkpoint_step(db)
        if first is None:
            first = step
        elif step is not None and step != first and time.monotonic() - t0 >= min_wall:
            break
        assert time.monotonic() - t0 < 60, "no checkpoint progress"
        time.sleep(0.05)
    time.sleep(0.2)  # somewhere between two checkpoints


def _kill_after_progress(proc, db, min_wall):
    """SIGKILL ``proc`` once it has run ``min_wall`` s and committed a checkpoint later
    than the one it started from; returns the step of the last checkpoint."""
    _wait_for_progress(proc, db, min_wall)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    proc.stderr.close()
    return _checkpoint_step(db)


def test_kill9_and_resume_gives_the_uninterrupted_results(fill_dir, tmp_path):
    extra = f'fill_checkpoint = "{fill_dir / "fill.ckpt.npz"}"'
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny(n=6, max_time=200.0, ck=0.5, extra=extra))
    ref_dir, cut_dir = tmp_path / "ref", tmp_path / "cut"
    r = hj("run", cfg, "--out", ref_dir, "--threads", 1, "--quiet")
    assert r.returncode == 0, r.stderr
    ref = results(ref_dir / "results.sqlite")
    assert len(ref["avalanches"]) == 6

    db = cut_dir / "results.sqlite"
    steps = []
    proc = hj_start("run", cfg, "--out", cut_dir, "--threads", 1, "--quiet")
    steps.append(_kill_after_progress(proc, db, 3.0))
    proc = hj_start("run", "--resume", cut_dir, "--quiet")
    steps.append(_kill_after_progress(proc, db, 3.0))
    assert steps[1] > steps[0]
    assert query(db, "SELECT status FROM runs") == [("running",)]
    got_partial = results(db)
    assert len(got_partial["avalanches"]) < 6  # killed before the end
    # show says the run was interrupted (its status is still "running"; nobody holds it)
    r = hj("show", cut_dir)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == (
        f"not running now: interrupted after its last checkpoint; hopperjam run --resume "
        f"{cut_dir} continues it")
    r = hj("run", "--resume", cut_dir, "--quiet")
    assert r.returncode == 0, r.stderr
    assert "6 avalanches recorded" in r.stdout
    got = results(db)
    assert got["avalanches"] == ref["avalanches"]
    assert got["exits"] == ref["exits"]  # nothing lost, nothing counted twice
    assert got["events"] == ref["events"]
    assert query(db, "PRAGMA integrity_check") == [("ok",)]
    assert query(db, "SELECT status FROM runs") == [("done",)]
    # resuming a finished run does nothing
    r = hj("run", "--resume", cut_dir, "--quiet")
    assert r.returncode == 0 and "already done" in r.stdout
    assert results(db) == ref


def test_kill9_and_resume_of_a_scheduled_run_gives_the_uninterrupted_results(fill_dir,
                                                                            tmp_path):
    """An orifice schedule ([schedule], a random telegraph gate on the one orifice, so
    that the avalanche also waits while it is closed) under kill -9 and --resume: the
    uninterrupted run's closes, opens, exits and avalanches."""
    extra = (f'fill_checkpoint = "{fill_dir / "fill.ckpt.npz"}"\n\n[schedule]\n'
             f'kind = "telegraph"\nmean_open = 2.0\nmean_closed = 0.7\nseed = 5\n')
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny(n=4, max_time=200.0, ck=0.5, extra=extra))
    ref_dir, cut_dir = tmp_path / "ref", tmp_path / "cut"
    r = hj("run", cfg, "--out", ref_dir, "--threads", 1)
    assert r.returncode == 0, r.stderr
    assert "schedule      telegraph: closes per orifice: #0 " in r.stdout
    ref = results(ref_dir / "results.sqlite")
    assert len(ref["avalanches"]) == 4
    assert {"close", "open"} <= {e[3] for e in ref["events"]}
    db = cut_dir / "results.sqlite"
    proc = hj_start("run", cfg, "--out", cut_dir, "--threads", 1, "--quiet")
    _kill_after_progress(proc, db, 3.0)
    assert len(results(db)["avalanches"]) < 4
    r = hj("run", "--resume", cut_dir, "--quiet")
    assert r.returncode == 0, r.stderr
    assert results(db) == ref
    # the resume keeps the schedule it was started with
    other = tmp_path / "other.toml"
    other.write_text(cfg.read_text().replace("seed = 5", "seed = 6"))
    r = hj("run", "--resume", cut_dir, other, "--quiet")
    assert r.returncode == 2 and "schedule.seed = 5 there, 6 in this config" in r.stderr


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a background job's shell ignores it


@pytest.mark.parametrize("signum, rc", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_a_run_with_every_result_kept_and_it_resumes(fill_dir, tmp_path,
                                                                     signum, rc):
    """SIGTERM (kill, GNU timeout, a batch system's time limit) ends hopperjam run as
    Ctrl-C does: one line saying where the results are and how to continue, no
    traceback, status 143 (128 + 15; 130 for SIGINT). The run first stops at its next
    check and commits there, so the store holds everything up to the signal, though
    no periodic checkpoint was due (every 1e6 s); then --resume runs it to its end."""
    import re

    extra = f'fill_checkpoint = "{fill_dir / "fill.ckpt.npz"}"'
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny(n=4, max_time=200.0, ck=1e6, extra=extra))
    out = tmp_path / "out"
    db = out / "results.sqlite"
    proc = subprocess.Popen([sys.executable, "-m", "hopperjam.cli", "run", str(cfg), "--out",
                             str(out), "--threads", "1", "--quiet"], env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)
    t0 = time.monotonic()
    while _checkpoint_step(db) is None:  # the opening checkpoint
        assert proc.poll() is None and time.monotonic() - t0 < 60, proc.stderr.read()
        time.sleep(0.05)
    (first, t_first), = query(db, "SELECT step, time FROM checkpoints WHERE run_id = 1")
    time.sleep(2.0)
    os.kill(proc.pid, signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == rc, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    m = re.fullmatch(rf"hopperjam: interrupted; {re.escape(str(db))} holds every result up "
                     rf"to the interrupt \(t = ([0-9.]+) tau, (\d+) avalanches\): continue "
                     rf"with hopperjam run --resume {re.escape(str(out))}", last)
    assert m, last
    (step, t), = query(db, "SELECT step, time FROM checkpoints WHERE run_id = 1")
    assert step > first and step % 100 == 0  # committed at a check (check_every = 100)
    assert t - t_first == pytest.approx(float(m[1]), abs=1e-3)  # the time the line gives
    assert len(query(db, "SELECT idx FROM avalanches WHERE run_id = 1")) == int(m[2])
    assert max((e for e, in query(db, "SELECT time FROM exits WHERE run_id = 1")), default=t) <= t
    r = hj("run", "--resume", out, "--quiet")
    assert r.returncode == 0, r.stderr
    assert "4 avalanches recorded" in r.stdout
    assert query(db, "SELECT status FROM runs") == [("done",)]


@pytest.mark.parametrize("extra, needle", [
    ("[protocol]\nk_arch = 0", "protocol.k_arch = 0: must be >= 1"),
    ("[protocol]\nremove_depth = 12.0", "protocol.remove_depth = 12: must be < hopper.exit_depth"),
    ("[protocol]\nopen_orifices = [1]", "protocol.open_orifices = [1]: orifice 1 does not exist"),
])
def test_bad_run_config_is_one_line_exit_2(tmp_path, extra, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(tiny() + "\n" + extra + "\n")
    r = hj("run", cfg, "--out", tmp_path / "out", "--threads", 1)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hopperjam: error: config error: ")
    assert needle in lines[0]
    assert not (tmp_path / "out" / "results.sqlite").exists()


def test_resume_without_a_run_is_one_line_exit_2(tmp_path):
    r = hj("run", "--resume", tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "no run" in r.stderr


def test_run_fill_and_study_folders_are_not_mixed(tmp_path, capsys):
    """fill into a folder holding a run would replace the run's fill and config.toml (the
    run could no longer resume): refused, the folder untouched. A study (study run,
    reproduce) into a run folder, a run, fill or profile into a study folder, a profile
    into a run folder (it would overwrite config.toml and add its run to the database)
    and a run or --resume on a profile folder: refused too. One line each, exit 2,
    in-process."""
    from pathlib import Path

    from hopperjam import cli
    from hopperjam.store import Store

    cfg = tmp_path / "t.toml"
    cfg.write_text(tiny())
    run = tmp_path / "run"
    run.mkdir()
    st = Store(run / "results.sqlite")
    st.new_run("r", "", 0, "x")
    st.close()
    (run / "config.toml").write_text("the run's own")
    def files():  # (a reader of a WAL database leaves its -shm and -wal beside it)
        return sorted(p.name for p in run.iterdir() if not p.name.endswith(("-shm", "-wal")))

    before = files()
    assert cli.main(["fill", str(cfg), "--out", str(run), "--quiet"]) == 2
    assert capsys.readouterr().err == (
        f"hopperjam: error: --out {run}: {run / 'results.sqlite'} holds a run started from "
        f"the fill there, which a new fill would replace (with its config.toml): choose "
        f"another --out\n")
    spec = Path(__file__).parents[1] / "configs" / "studies" / "quick.toml"
    for argv in (["study", "run", str(spec)], ["reproduce", "--spec", str(spec)]):
        assert cli.main([*argv, "--out", str(run)]) == 2
        assert capsys.readouterr().err == (
            f"hopperjam: error: --out {run}: a run folder ({run / 'results.sqlite'} holds a "
            f"run of hopperjam run), not a study folder: choose another --out\n")
    assert files() == before
    assert (run / "config.toml").read_text() == "the run's own"
    study = tmp_path / "study"
    study.mkdir()
    (study / "study.json").write_text("{}")
    for cmd in ("fill", "run"):
        assert cli.main([cmd, str(cfg), "--out", str(study), "--quiet"]) == 2
        assert capsys.readouterr().err == (
            f"hopperjam: error: --out {study}: a study folder ({study / 'study.json'}), not a "
            f"{cmd} folder: choose another --out\n")
    assert [p.name for p in study.iterdir()] == ["study.json"]
    assert cli.main(["profile", str(cfg), "--out", str(study), "--quiet"]) == 2
    assert capsys.readouterr().err.endswith("not a profile folder: choose another --out\n")
    # a profile's folder (its database holds the run "profile") and a run's
    assert cli.main(["profile", str(cfg), "--out", str(run), "--quiet"]) == 2
    assert capsys.readouterr().err == (
        f"hopperjam: error: --out {run}: {run / 'results.sqlite'} holds a discharge run "
        f"(hopperjam run), not a profile's: choose another --out\n")
    assert (run / "config.toml").read_text() == "the run's own"
    prof = tmp_path / "prof"
    prof.mkdir()
    st = Store(prof / "results.sqlite")
    st.new_run("profile", "{}", 0, "x")
    st.close()
    for argv, then in ((["run", str(cfg), "--out", str(prof)], "choose another --out"),
                       (["run", "--resume", str(prof)],
                        "the same hopperjam profile command continues it")):
        assert cli.main(argv) == 2
        flag = "--resume" if "--resume" in argv else "--out"
        assert capsys.readouterr().err == (
            f"hopperjam: error: {flag} {prof}: a profile folder ({prof / 'results.sqlite'} "
            f"holds the run of hopperjam profile), not a run folder: {then}\n")


def _fill_state(path):
    import numpy as np

    with np.load(path) as f:
        o = np.argsort(f["state.pid"])
        return {k: f[f"state.{k}"][o] for k in ("pid", "x", "z", "vx", "vz", "omega")}, \
            int(f["step"])


@pytest.mark.parametrize("command", ["fill", "run"])
def test_sigterm_during_the_fill_keeps_it_and_the_same_command_continues_it(
        fill_dir, tmp_path, monkeypatch, capsys, command):
    """SIGTERM at the fill's 3rd check (hopperjam fill, or the fill that hopperjam run
    makes first): status 143 and one line naming DIR/fill.partial.npz; the same command
    again continues the fill from there (one line says so), ends with the fill of an
    uninterrupted one bit for bit, and removes the partial file."""
    import numpy as np

    from hopperjam import cli

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny(n=1, max_time=30.0))
    out = tmp_path / "out"
    calls = []
    progress = cli.common._FillProgress.__call__

    def signal_third(self, t, ke):
        progress(self, t, ke)
        calls.append(t)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(cli.common._FillProgress, "__call__", signal_third)
    argv = [command, str(cfg), "--out", str(out), "--threads", "1", "--quiet"]
    old = signal.signal(signal.SIGTERM, signal.SIG_DFL)  # cli.main's handler goes over it
    try:
        assert cli.main(argv) == 143
    finally:
        signal.signal(signal.SIGTERM, old)
    err = capsys.readouterr().err.strip().splitlines()
    part = out / "fill.partial.npz"
    assert err[-1].startswith(f"hopperjam: interrupted during the fill; {part} keeps it (t = ")
    assert err[-1].endswith(" tau): run the same command again to continue")
    assert "Traceback" not in "\n".join(err)
    assert part.is_file() and not (out / "fill.ckpt.npz").exists()
    _, step = _fill_state(part)
    assert step == 3 * 2000  # fill.check_every
    assert cli.main(["show", str(out)]) == 2  # no run yet, and a line on the fill
    shown = capsys.readouterr().err.strip()
    assert shown.startswith(f"hopperjam: error: {out}: no ") and shown.endswith(
        f"; its fill was interrupted at t = {err[-1].split('(t = ')[1].split(' tau')[0]} tau "
        f"({part}): run the command that made it again to continue")
    from hopperjam.checkpoint import blob_summary

    wall_first = blob_summary(part.read_bytes())["extra"]["partial_fill"]["wall_s"]
    monkeypatch.undo()
    assert cli.main(argv) == 0
    assert "hopperjam: continuing the interrupted fill in " in capsys.readouterr().err
    assert not part.exists()
    # the fill's recorded wall time counts the interrupted call's too
    wall = blob_summary((out / "fill.ckpt.npz").read_bytes())["extra"]["wall_s"]
    assert 0 < wall_first < wall
    a, sa = _fill_state(out / "fill.ckpt.npz")
    b, sb = _fill_state(fill_dir / "fill.ckpt.npz")
    assert sa == sb
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_a_settled_fill_already_in_the_folder_is_not_made_again(fill_dir, tmp_path):
    """A run into a folder that holds a settled fill of its settings (a start of the run
    stopped between its fill and its discharge, or hopperjam fill into the same folder)
    starts from it; and run --resume DIR of a folder that holds no run yet, only its
    config.toml and fill (stopped during or just after its fill), starts the run there
    instead of refusing. Both give the results of a run started from that fill."""
    import shutil

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny(n=2, max_time=60.0))
    ref = tmp_path / "ref"
    r = hj("run", cfg, "--out", ref, "--threads", 1, "--quiet")  # fills itself
    assert r.returncode == 0, r.stderr
    for how in ("again", "resume"):
        d = tmp_path / how
        shutil.copytree(fill_dir, d)  # config.toml, fill.ckpt.npz, fill.data, fill.gsd
        argv = ("run", cfg, "--out", d) if how == "again" else ("run", "--resume", d)
        r = hj(*argv, "--threads", 1, "--quiet")
        assert r.returncode == 0, r.stderr
        assert "starting from the settled fill already in" in r.stderr
        assert "filling first" not in r.stderr
        if how == "resume":
            assert "no run stored there yet" in r.stderr
        assert results(d / "results.sqlite") == results(ref / "results.sqlite")


def test_a_full_database_is_one_line_and_the_run_resumes_to_the_same_results(fill_dir, tmp_path,
                                                                            monkeypatch, capsys):
    """SQLite's "database or disk is full" in a commit (here from PRAGMA max_page_count,
    30 pages: the run's second checkpoint does not fit) is one line naming the file,
    status 2, where it was a traceback (sqlite3.OperationalError) and status 1; the
    database keeps its first commit, and the same run resumed with room finishes with
    the results of the run that never failed."""
    from hopperjam import cli
    from hopperjam.store import Store

    extra = f'fill_checkpoint = "{fill_dir / "fill.ckpt.npz"}"'
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny(n=4, max_time=200.0, ck=0.5, extra=extra))
    r = hj("run", cfg, "--out", tmp_path / "ref", "--threads", 1, "--quiet")
    assert r.returncode == 0, r.stderr
    ref = results(tmp_path / "ref" / "results.sqlite")

    init = Store._init_schema

    def small(self):
        init(self)
        self.db.execute("PRAGMA max_page_count = 30")

    monkeypatch.setattr(Store, "_init_schema", small)
    out = tmp_path / "full"
    db = out / "results.sqlite"
    assert cli.main(["run", str(cfg), "--out", str(out), "--threads", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()  # (the start lines, then the error)
    assert [ln for ln in err if "error" in ln or "Traceback" in ln] == err[-1:], err
    assert err[-1].startswith(
        f"hopperjam: error: {db}: database or disk is full: this write was not stored"), err
    assert query(db, "PRAGMA integrity_check") == [("ok",)]
    assert query(db, "SELECT COUNT(*) FROM checkpoints") == [(1,)]  # the first commit's
    kept = results(db)
    assert kept["exits"] == ref["exits"][:len(kept["exits"])]
    monkeypatch.undo()
    assert cli.main(["run", "--resume", str(out), "--quiet"]) == 0
    assert results(db) == ref
    assert query(db, "SELECT status FROM runs") == [("done",)]
