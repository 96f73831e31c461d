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
