"""Record the points of a tiny fixed-seed study (two two-orifice points of the tiny
hopper, fills of seeds 0 and 1, an adaptive stopping rule that runs each point in two
chunks: 2 avalanches, then a third), made through :class:`hopperjam.studies.Study` on
a local pool of two workers, as the reference that ``tests/test_study_record.py``
compares a rerun with, bit for bit.

Run from the repository root (about a minute)::

    NUMBA_NUM_THREADS=1 python tests/data/make_study_record.py

It writes ``tests/data/study_record.json``: the spec and base config texts, and per
point (by key) the study's result (n, reason) and its run's avalanches (idx, size
[grains], size per orifice, unjams per orifice, start / end time [tau], steps), exits
(avalanche, orifice, time [tau]) and jam / unjam events (avalanche, orifice, kind, time
[tau]) as its results database holds them (floats written with ``repr``).
"""
from __future__ import annotations

import importlib.util
import json
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
RECORD = HERE / "study_record.json"

#: the tiny hopper of tests/tiny.py, settled to 1e-4 mgd per grain (as tests/test_studies.py)
BASE = """\
[contact]
kn = 2e5
dt = 5e-5

[hopper]
width = 12.0
wall_height = 14.4
D = 2.5

[fill]
height = 9.6
seed = 1
ke_threshold = 0.0001
t_max = 40.0
"""

#: two points (seeds 0 and 1) of two orifices D = 2.5 d at gap w = 3 d; the rule's
#: target is never met, so each point runs a chunk of 2 avalanches, then one of 3
SPEC = """\
base = "base.toml"
checkpoint_every = 5.0
[stop]
target_rse = 0.001
min_avalanches = 2
chunk = 1
max_avalanches = 3
max_time = 120.0
[[series]]
name = "two"
D = [2.5]
n_orifices = [2]
w = [3.0]
seeds = [0, 1]
"""


def _reader():
    spec = importlib.util.spec_from_file_location("make_discharge_record",
                                                  HERE / "make_discharge_record.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.read_results


def run_study(tmp) -> dict:
    """Run the study in folder ``tmp`` (two workers); {key: {'n', 'reason',
    'avalanches', 'exits', 'events'}}."""
    from hopperjam.studies import Study

    tmp = Path(tmp)
    (tmp / "base.toml").write_text(BASE)
    (tmp / "study.toml").write_text(SPEC)
    res = Study.from_file(tmp / "study.toml", tmp / "out").run(workers=2, progress=False,
                                                               log=lambda *a: None)
    read = _reader()
    out = {}
    for key in sorted(res):
        r = res[key]
        if "error" in r:
            raise RuntimeError(f"point {key} failed: {r['error']}")
        out[key] = dict(n=r["n"], reason=r["reason"],
                        **read(tmp / "out" / "points" / key / "results.sqlite"))
    return out


def dumps(rec) -> str:
    """The record as JSON text, one result row a line."""
    parts = [f'"base": {json.dumps(rec["base"])}', f'"spec": {json.dumps(rec["spec"])}']
    pts = []
    for key, p in rec["points"].items():
        sub = [f'"n": {p["n"]}', f'"reason": {json.dumps(p["reason"])}']
        for k in ("avalanches", "exits", "events"):
            rows = ",\n    ".join(json.dumps(r) for r in p[k])
            sub.append(f'"{k}": [\n    {rows}]')
        pts.append(f'  {json.dumps(key)}: {{\n   ' + ",\n   ".join(sub) + "}")
    parts.append('"points": {\n' + ",\n".join(pts) + "}")
    return "{\n" + ",\n".join(parts) + "\n}\n"


def main():
    with tempfile.TemporaryDirectory() as tmp:
        points = run_study(tmp)
    rec = dict(base=BASE, spec=SPEC, points=points)
    RECORD.write_text(dumps(rec))
    assert json.loads(RECORD.read_text()) == json.loads(json.dumps(rec))
    for key, p in points.items():
        print(f"{key}: {p['reason']}, sizes {[a[1] for a in p['avalanches']]}, "
              f"{len(p['exits'])} exits, {len(p['events'])} events")
    print(f"wrote {RECORD}", file=sys.stderr)


if __name__ == "__main__":
    main()
