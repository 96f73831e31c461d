"""Record the avalanche sequence of a fixed-seed discharge run of a tiny two-orifice
hopper, made through the command line (``hopperjam run``, one numba thread), as the
reference that ``tests/test_run_record.py`` compares the API, the command line and an
interrupted and resumed run with, bit for bit.

Run from the repository root (a few seconds)::

    NUMBA_NUM_THREADS=1 python tests/data/make_discharge_record.py

It writes ``tests/data/discharge_record.json``: the config text, and the run's
avalanches (idx, size [grains], size per orifice, unjams per orifice, start / end time
[tau], steps), exits (avalanche, orifice, time [tau]) and jam / unjam events
(avalanche, orifice, kind, time [tau]), as the results database holds them (floats
written with ``repr``, which reads back exactly).
"""
from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
RECORD = HERE / "discharge_record.json"

#: the tiny hopper of tests/tiny.py with two orifices (D = 2.5 d, gap w = 3 d), three
#: avalanches; run.seed and fill.seed fixed
CONFIG = """\
[contact]
kn = 2e5
dt = 5e-5

[hopper]
width = 12.0
wall_height = 14.4
D = 2.5
n_orifices = 2
w = 3.0

[fill]
height = 9.6
seed = 1
ke_threshold = 1e-5
t_max = 40.0

[engine]
threads = 1

[run]
n_avalanches = 3
max_time = 200.0
seed = 3
checkpoint_every = 60.0
"""


def read_results(db) -> dict:
    """The result rows of run 1 of results database ``db``: avalanches (without the arch
    JSON), exits and events, as lists of lists (JSON columns decoded)."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        av = con.execute("SELECT idx, size, size_per_orifice, unjams_per_orifice, start_time, "
                         "end_time, steps FROM avalanches WHERE run_id = 1 ORDER BY idx"
                         ).fetchall()
        ex = con.execute("SELECT avalanche, orifice, time FROM exits WHERE run_id = 1 "
                         "ORDER BY rowid").fetchall()
        ev = con.execute("SELECT avalanche, orifice, kind, time FROM events WHERE run_id = 1 "
                         "ORDER BY rowid").fetchall()
    finally:
        con.close()
    avalanches = [[i, s, json.loads(p), json.loads(u), t0, t1, n] for i, s, p, u, t0, t1, n in av]
    return dict(avalanches=avalanches, exits=[list(e) for e in ex], events=[list(e) for e in ev])


def dumps(res) -> str:
    """The record as JSON text, one result row a line."""
    parts = [f'"config": {json.dumps(res["config"])}']
    for k in ("avalanches", "exits", "events"):
        rows = ",\n  ".join(json.dumps(r) for r in res[k])
        parts.append(f'"{k}": [\n  {rows}]')
    return "{\n" + ",\n".join(parts) + "\n}\n"


def main():
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "record.toml"
        cfg.write_text(CONFIG)
        out = Path(tmp) / "run"
        r = subprocess.run([sys.executable, "-m", "hopperjam.cli", "run", str(cfg), "--out",
                            str(out), "--quiet"], env=env, capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"hopperjam run failed ({r.returncode}):\n{r.stderr}")
        res = read_results(out / "results.sqlite")
    res = dict(config=CONFIG, **res)
    RECORD.write_text(dumps(res))
    sizes = [a[1] for a in res["avalanches"]]
    print(f"wrote {RECORD}: avalanche sizes {sizes}, {len(res['exits'])} exits, "
          f"{len(res['events'])} events")


if __name__ == "__main__":
    main()
