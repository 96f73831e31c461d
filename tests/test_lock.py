"""One writer per folder (hopperjam.lock): a second run, fill, profile, study or
reproduce on a folder that another process is writing stops at once with one line naming
that process; a holder killed with -9 leaves nothing that blocks the next run."""
import os
import signal
import subprocess
import sys

import pytest

from hopperjam import cli
from hopperjam.lock import LOCK_NAME, FolderInUse, file_lock, folder_lock, holder
from tiny import tiny_hopper

HOLD = ("import sys, time; from hopperjam.lock import path_lock\n"
        "with path_lock(sys.argv[1], 'test'):\n"
        "    print('held', flush=True); time.sleep(120)\n")


def _hold(lock_file):
    """Another process that holds ``lock_file``'s lock (once it has said so)."""
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(lock_file)], stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "held"
    return p


@pytest.fixture
def held(tmp_path):
    """A folder whose lock another process holds: (folder, that process)."""
    d = tmp_path / "run"
    d.mkdir()
    p = _hold(d / LOCK_NAME)
    try:
        yield d, p
    finally:
        p.kill()
        p.wait()


def test_second_holder_is_refused_and_named(held):
    d, p = held
    with pytest.raises(FolderInUse) as e:
        with folder_lock(d, f"run --resume {d}"):
            pass
    msg = str(e.value)
    assert msg.startswith(f"run --resume {d}: in use by another hopperjam (pid {p.pid} on ")
    assert "since 20" in msg and msg.count("\n") == 0


def test_killed_holder_leaves_no_lock(held):
    d, p = held
    h = holder(d)
    assert h["pid"] == p.pid and h["argv"][0] == "hopperjam"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert (d / LOCK_NAME).exists()  # the file stays; the kernel dropped its lock
    assert holder(d) is None
    with folder_lock(d, "next"):
        assert (d / LOCK_NAME).exists()
    assert not (d / LOCK_NAME).exists()  # removed on release


def test_lock_is_reentrant_in_one_process(tmp_path):
    assert holder(tmp_path) is None and not (tmp_path / LOCK_NAME).exists()  # reads only
    with folder_lock(tmp_path, "outer"):
        with folder_lock(tmp_path, "inner"):  # (reproduce, then its study run)
            pass
        assert (tmp_path / LOCK_NAME).exists()
    assert not (tmp_path / LOCK_NAME).exists()
    with file_lock(tmp_path / "results.sqlite", "store"):
        assert (tmp_path / "results.sqlite.lock").exists()


@pytest.mark.parametrize("cmd", ["run", "resume", "fill", "profile", "study", "reproduce"])
def test_commands_on_a_folder_in_use_are_one_line(held, capsys, cmd):
    """Each writing command, on a folder another process holds: exit 2, one line naming
    the command and the holder, before any work, and the folder as it was."""
    d, p = held
    cfg = d.parent / "tiny.toml"
    cfg.write_text(tiny_hopper())
    spec = d.parent / "study.toml"
    spec.write_text('base = "tiny.toml"\n[stop]\nn_avalanches = 2\n[[series]]\nname = "s0"\n'
                    'D = [2.5]\nn_orifices = [1]\n')
    before = sorted(os.listdir(d))
    argv = {"run": ["run", cfg, "--out", d], "resume": ["run", "--resume", d],
            "fill": ["fill", cfg, "--out", d], "profile": ["profile", cfg, "--out", d],
            "study": ["study", "run", spec, "--out", d, "--no-estimate"],
            "reproduce": ["reproduce", "--spec", spec, "--out", d]}[cmd]
    what = {"resume": f"run --resume {d}", "run": f"run --out {d}",
            "study": f"study run --out {d}"}.get(cmd, f"{cmd} --out {d}")
    if cmd == "profile":  # (the profile command needs a [profile] section first)
        cfg.write_text(tiny_hopper() + "\n[profile]\nt_flow = 1.0\n")
    assert cli.main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"hopperjam: error: {what}: in use by another hopperjam "
                              f"(pid {p.pid} on "), err
    assert sorted(os.listdir(d)) == before


def test_validate_store_in_use_is_one_line(tmp_path, capsys):
    """validate --avalanches on a study folder (its --store) another process is
    writing: one line, and nothing is written there."""
    db = tmp_path / "av"
    db.mkdir()
    p = _hold(db / ".hopperjam.lock")
    try:
        assert cli.main(["validate", "--avalanches", "--D", "3", "--n", "2",
                         "--store", str(db)]) == 2
    finally:
        p.kill()
        p.wait()
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"hopperjam: error: validate --store {db}: in use by another "
                              f"hopperjam (pid {p.pid} on "), err
    assert os.listdir(db) == [".hopperjam.lock"]


def test_show_names_who_runs_a_folder(held, capsys):
    """hopperjam show of a run folder that a process holds: the last line names it."""
    from hopperjam.store import Store
    from tiny import tiny_hopper

    d, p = held
    with Store(d / "results.sqlite") as st:
        st.new_run("discharge", tiny_hopper(), 0, "test")
    assert cli.main(["show", str(d)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith(f"running now: pid {p.pid} on ") and " since 20" in last


def test_taking_a_folder_lock_removes_the_temporary_files_a_killed_writer_left(tmp_path):
    """kill -9 in the middle of an atomic write leaves its temporary file (the fill's
    checkpoint, a partial fill, a figure); whoever takes the folder's lock next removes
    them, and nothing else."""
    names = [".fill.ckpt.tmp-18430.npz", ".tmp-rtb31a37.npz", ".profile.tmp-27665.png",
             "trajectory.gsd.tmp-99.gsd", ".config.toml.tmp-7"]
    keep = ["fill.ckpt.npz", "results.sqlite", "notes.txt", "tmp-notes.txt"]
    for n in names + keep:
        (tmp_path / n).write_bytes(b"x")
    (tmp_path / "sub.tmp-1").mkdir()  # a folder: not ours to remove
    with folder_lock(tmp_path, "test"):
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            keep + [LOCK_NAME, "sub.tmp-1"])
        (tmp_path / ".x.tmp-5.npz").write_bytes(b"x")  # being written: taking it again
        with folder_lock(tmp_path, "test"):  # within the process removes nothing
            assert (tmp_path / ".x.tmp-5.npz").exists()
