"""The hopperjam command line, run as a subprocess (as a user runs it)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*args, cwd=None, timeout=240):
    env = dict(os.environ)
    env.setdefault("NUMBA_NUM_THREADS", "2")
    return subprocess.run([sys.executable, "-m", "hopperjam.cli", *map(str, args)], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=timeout)


def _assert_user_error(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("hopperjam: error: ")
    assert "Traceback" not in r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """A small LAMMPS data file: a hopper of frozen particles, its plug, a few grains."""
    from hopperjam.geometry import Hopper, build_walls
    from hopperjam.io.lammps_data import write_data
    from hopperjam.state import GRAIN, State, unit_mean_mass_density

    walls = build_walls(Hopper(width=10.0, wall_height=12.0, D=3.0), convention="lammps-sphere",
                        density=unit_mean_mass_density(0.15, "lammps-sphere"))
    gx, gz = np.meshgrid(np.arange(1.0, 9.5, 1.2), np.arange(1.2, 7.0, 1.2))
    n = gx.size
    d = np.random.default_rng(0).uniform(0.85, 1.15, n)
    st = State.from_arrays(np.r_[walls.x, gx.ravel()], np.r_[walls.z, gz.ravel()],
                           np.r_[walls.diameter, d], np.r_[walls.kind, np.full(n, GRAIN)],
                           density=unit_mean_mass_density(0.15, "lammps-sphere"),
                           convention="lammps-sphere", box=walls.box)
    path = tmp_path_factory.mktemp("data") / "tiny.data"
    write_data(path, st)
    return path, n


def test_bench_json(tiny_data):
    path, n = tiny_data
    r = run("bench", "--data", path, "--steps", 200, "--warmup", 50, "--threads", 1, "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert set(res) >= {"grain_steps_per_s", "grains", "steps", "threads", "seconds"}
    assert res["grains"] == n and res["steps"] == 200 and res["threads"] == 1
    assert res["grain_steps_per_s"] == pytest.approx(n * 200 / res["seconds"])


def test_bench_plain_text(tiny_data):
    path, _ = tiny_data
    r = run("bench", "--data", path, "--steps", 100, "--warmup", 10, "--threads", 1)
    assert r.returncode == 0, r.stderr
    assert "grain-steps/s" in r.stdout


def test_bench_missing_and_bad_data(tmp_path):
    _assert_user_error(run("bench", "--data", tmp_path / "none.data", "--steps", 10), "none.data")
    bad = tmp_path / "bad.data"
    bad.write_text("not a data file\n")
    _assert_user_error(run("bench", "--data", bad, "--steps", 10), "bad.data")


def test_usage_error_is_one_line():
    _assert_user_error(run("bench", "--data", "x.data"), "--steps")
    _assert_user_error(run("frobnicate"))


def test_bad_config_exits_2_one_line(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text((ROOT / "configs" / "quick.toml").read_text().replace("mu = 0.5", "mu = 1.5"))
    out = tmp_path / "out"
    out.mkdir()
    keep = out / "fill.data"
    keep.write_text("old\n")
    r = run("fill", cfg, "--out", out)
    _assert_user_error(r, "contact.mu = 1.5", "must be <= 1")
    assert keep.read_text() == "old\n"
    assert sorted(p.name for p in out.iterdir()) == ["fill.data"]


def test_bad_toml_and_missing_config(tmp_path):
    cfg = tmp_path / "syntax.toml"
    cfg.write_text("[contact]\nmu = = 1\n")
    _assert_user_error(run("fill", cfg, "--out", tmp_path / "o"), "line 2")
    _assert_user_error(run("fill", tmp_path / "nope.toml", "--out", tmp_path / "o"), "nope.toml")


TINY = """
[grains]
p = 0.15

[hopper]
width = 10.0
wall_height = 14.0
D = 3.0

[fill]
height = 5.0
seed = 3
ke_threshold = 10.0   # [mgd]: settled at the first check after the grains' free-fall
t_max = 20.0          # time (a few tau; a test, not physics)
check_every = 400
"""


def test_fill_writes_the_files(tmp_path):
    from hopperjam.io.gsd_writer import read_frames
    from hopperjam.io.lammps_data import read_data

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "run"
    r = run("fill", cfg, "--out", out, "--threads", 1)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in out.iterdir())
    assert names == ["config.toml", "fill.ckpt.npz", "fill.data", "fill.gsd"]
    assert (out / "config.toml").read_text() == TINY
    assert "grains" in r.stdout and "fill height" in r.stdout
    st = read_data(out / "fill.data", convention="disc")
    frames = read_frames(out / "fill.gsd")
    assert len(frames) == 1 and frames[0]["x"].size == st.n
    np.testing.assert_allclose(np.sort(frames[0]["x"]), np.sort(st.x), atol=1e-4)
    ngr = int(np.count_nonzero(st.kind == 0))
    assert f"grains        {ngr}" in r.stdout

    from hopperjam.checkpoint import load_checkpoint

    eng, _, extra = load_checkpoint(out / "fill.ckpt.npz", threads=1)
    assert eng.state.n == st.n


def test_config_docs_stdout():
    r = run("config-docs")
    assert r.returncode == 0
    assert r.stdout.startswith("# Configuration reference")


@pytest.mark.parametrize("load, cores, threads, busy", [
    (0.1, 2, 2, False), (0.9, 2, 2, True), (1.2, 2, 1, False), (1.6, 2, 1, True),
    (2.4, 2, 2, True), (3.0, 16, 4, False),
])
def test_bench_says_when_the_machine_is_busy(monkeypatch, load, cores, threads, busy):
    """The note of ``hopperjam bench`` on a busy machine: the load average of the last
    minute above 0.5 on the cores the benchmark would use (the others may carry it)."""
    from hopperjam import cli

    monkeypatch.setattr(cli.os, "getloadavg", lambda: (load, 0.0, 0.0))
    monkeypatch.setattr(cli.os, "cpu_count", lambda: cores)
    note = cli.common._busy_note(threads)
    assert (note is not None) == busy
    if busy:
        assert note.startswith(f"hopperjam bench: note: the load average is {load:.1f} on "
                               f"{cores} cores before the run")
    run_note = cli.common._busy_note(threads, "run")
    assert (run_note is not None) == busy
    if busy:
        assert run_note.startswith(f"hopperjam run: note: the load average is {load:.1f} on "
                                   f"{cores} cores; other processes hold cores that its "
                                   f"{threads} threads need")
        assert run_note.endswith("--threads 1 avoids it")


def test_run_with_threads_on_a_busy_machine_says_so(tmp_path, monkeypatch, capsys):
    """`hopperjam run --threads K` (K > 1) on a machine whose cores others keep busy: one
    note line before the work (here the run then stops on a fill checkpoint that is an
    empty .npz archive, so that nothing runs); with --threads 1, or --quiet, no note."""
    import numba

    from hopperjam import cli
    from tiny import tiny_hopper

    k = numba.config.NUMBA_NUM_THREADS
    if k < 2:
        pytest.skip("one core: --threads 2 is refused here")
    monkeypatch.setattr(cli.os, "getloadavg", lambda: (k + 1.0, 0.0, 0.0))
    monkeypatch.setattr(cli.os, "cpu_count", lambda: k)
    cfg = tmp_path / "c.toml"
    np.savez(tmp_path / "empty.npz")
    cfg.write_text(tiny_hopper(threads=None) + '[run]\nfill_checkpoint = "empty.npz"\n')
    for i, (extra, said) in enumerate([([], True), (["--quiet"], False), ([], False)]):
        threads = "2" if i < 2 else "1"
        rc = cli.main(["run", str(cfg), "--out", str(tmp_path / f"o{i}"), "--threads",
                       threads, *extra])
        err = capsys.readouterr().err.splitlines()
        assert rc == 2 and "empty.npz: not a readable hopperjam checkpoint" in err[-1], err
        assert len(err) == (2 if said else 1)
        if said:
            assert err[0].startswith(f"hopperjam run: note: the load average is {k + 1:.1f}")
    numba.set_num_threads(k)


def test_output_into_a_closed_pipe_stops_quietly(tmp_path):
    """`hopperjam ... | head`: once the reader has gone, the command stops with exit
    status 1 and nothing on stderr (it printed 'hopperjam: error: Broken pipe')."""
    script = tmp_path / "long_show.py"
    script.write_text("import sys\n"
                      "from hopperjam import cli\n"
                      "def long_table(args):\n"
                      "    for _ in range(20000):\n"
                      "        print('x' * 100)\n"
                      "    return 0\n"
                      "cli.show.cmd_show = long_table  # 2 MB of output, more than a pipe holds\n"
                      "sys.exit(cli.main(['show', '.']))\n")
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    assert p.stdout.read(10) == b"x" * 10
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 1 and err == ""


@pytest.mark.parametrize("env, rank0", [({"PMI_SIZE": "2", "PMI_RANK": "0"}, True),
                                        ({"PMI_SIZE": "2", "PMI_RANK": "1"}, False),
                                        ({"OMPI_COMM_WORLD_SIZE": "4",
                                          "OMPI_COMM_WORLD_RANK": "0"}, True)])
def test_commands_other_than_run_refuse_several_mpi_ranks(tmp_path, monkeypatch, capsys, env,
                                                          rank0):
    """Under mpirun with several ranks (the launcher's environment) a command other than
    run would run once per rank on the same folder: it stops before anything is made,
    status 2, one line from rank 0 only. A Slurm batch script given several tasks (its
    SLURM_NTASKS) is one process, and is not refused."""
    from hopperjam import cli

    for k, v in env.items():
        monkeypatch.setenv(k, v)
    out = tmp_path / "f"
    assert cli.main(["fill", str(ROOT / "configs" / "quick.toml"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    n = int(next(v for k, v in env.items() if k.endswith("SIZE")))
    assert err == ([f"hopperjam: error: mpirun with {n} ranks: only 'hopperjam run' (engine "
                    f"lammps) runs on several ranks; run 'hopperjam fill' without mpirun"]
                   if rank0 else [])
    assert not out.exists()
    for k in env:
        monkeypatch.delenv(k)
    monkeypatch.setenv("SLURM_NTASKS", "4")
    monkeypatch.setenv("SLURM_PROCID", "0")
    assert cli.main(["config-docs", "--out", str(tmp_path / "c.md")]) == 0
    assert (tmp_path / "c.md").is_file()


def _readme_commands() -> dict:
    """{'study run': {'--out', ...}, ...}: the flags of each command in the README's
    Commands block (a line that starts with a space continues the command above)."""
    import re

    flag = r"--[A-Za-z0-9][A-Za-z0-9-]*"
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = text.split("## Commands", 1)[1].split("```", 2)[1]
    cmds, cur = {}, None
    for line in filter(str.strip, block.splitlines()):
        if line.startswith(" "):
            cmds[cur] |= set(re.findall(flag, line))
            continue
        m = re.search(r"hopperjam((?: [a-z][a-z-]*)*)", line)
        cur = " ".join(m.group(1).split())
        cmds.setdefault(cur, set()).update(re.findall(flag, line[m.end():]))
    return cmds


def _parser_commands() -> dict:
    """The same from the argparse parser, for every command that takes options (the
    top level's own: --version) or that has no subcommands."""
    import argparse

    from hopperjam.cli import build_parser

    out = {}

    def walk(p, name):
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        flags = {o for a in p._actions for o in a.option_strings
                 if o.startswith("--") and o != "--help"}
        if flags or not subs:
            out[name] = flags
        for a in subs:
            for sub, sp in a.choices.items():
                walk(sp, f"{name} {sub}".strip())

    walk(build_parser(), "")
    return out


def test_readme_commands_block_lists_every_flag_of_the_parser():
    """The README's Commands block and the argparse definitions name the same commands
    and, per command, the same flags (a flag added to the parser without the README, or
    a documented one that is gone, fails here)."""
    doc, code = _readme_commands(), _parser_commands()
    assert sorted(doc) == sorted(code)
    diff = {k: (sorted(doc[k] - code[k]), sorted(code[k] - doc[k])) for k in code
            if doc[k] != code[k]}
    assert diff == {}, "command: (in the README only, in the parser only)"


def test_readme_layout_names_every_module():
    """Each module and package of src/hopperjam is in the Layout block of ARCHITECTURE.md
    (where the layout moved from the README)."""
    root = Path(__file__).resolve().parents[1]
    text = (root / "ARCHITECTURE.md").read_text()
    block = text.split("## Layout", 1)[1].split("```", 2)[1]
    named = {ln.split()[0].split("/")[0] for ln in block.splitlines()
             if ln.startswith("  ") and not ln.startswith("   ")}
    src = root / "src" / "hopperjam"
    mods = {p.name for p in src.glob("*.py") if p.name != "__init__.py"}
    mods |= {p.name for p in src.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert mods - named == set()
