"""Stored results are never silently wrong (issue 39): a fixed corpus of damaged and
foreign files and of settings without a physical bound, each made here by the test from a
tiny run, each asserting the one-line error (exit status 2 on the command line) and that
nothing in the folder changed; and a property test (hypothesis) of random configs, each
either accepted and run a few steps, or refused in one line.

The corpus, and what each case now says (the line after ``hopperjam: error:``):

results databases (``run --resume DIR``, ``show DIR``, :func:`hopperjam.runs.verify`)
  table dropped       DB: not a results database of this hopperjam: it has no table 'avalanches' ...
  column dropped      DB: ... table 'exits' has no column 'orifice' ...
  garbage inside      DB: damaged: SQLite's quick check finds ... (or: SQLite says ... malformed)
  duplicated exits    DB: 142 exit rows for avalanches summing to 87 ...: duplicated or lost rows ...
  checkpoint deleted  DB: no checkpoint of run 1, but 2 avalanches, 87 exits and ... stored ...
  row after the ckpt  DB: rows later than its checkpoint (t = ... tau): events.time = ...
  avalanche deleted   DB: 1 avalanche rows, its checkpoint has 2 avalanches ...
  newer schema        DB: written by a newer hopperjam (results schema version 7; ...)
  foreign SQLite      DB: not a results database of this hopperjam: it has no table 'runs' ...
  checkpoint blob     DB (run 1's checkpoint): not a readable hopperjam checkpoint (...)
checkpoints (``run CONFIG`` with ``run.fill_checkpoint``; :func:`load_checkpoint`)
  truncated / foreign bytes / a pickle / a .npy: not a hopperjam checkpoint (not an .npz archive ...)
  bit flipped         F: not a readable hopperjam checkpoint (truncated or damaged: Bad CRC-32 ...)
  edited, no checksum update: ... (its contents do not match its checksum: damaged or edited)
  version 1 (no checksum): ... (version 1, written before checkpoints carried a checksum ...)
  impossible state    F: not a readable hopperjam checkpoint (impossible state: 119 particles with radius <= 0)
  other geometry      run.fill_checkpoint F: the fill was made for other physics: hopper.D = 2.5 there, 3.0 ...
settings (``run CONFIG``): config error: FIELD = VALUE: must be ... (the bounds of docs/config.md)
studies (``study run``): N points (...), more than the limit of 10000; series[0].D = []: ...
  has no points; a changed spec into a study with results: refused, DIR unchanged.
"""
import hashlib
import io
import os
import random
import shutil
import sqlite3
import sys
from pathlib import Path

import numpy as np
import pytest

from hopperjam import cli

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny import tiny_hopper  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

#: the tiny two-orifice hopper of tests/data/make_discharge_record.py, two avalanches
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
n_avalanches = 2
max_time = 200.0
seed = 3
checkpoint_every = 60.0
"""


def snapshot(d) -> dict:
    """{relative path: sha256} of every file under ``d`` (what "nothing changed" means)."""
    d = Path(d)
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


def one_line(capsys, argv, *needles):
    """cli.main(argv) is 2 with one error line on stderr holding every needle."""
    rc = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("hopperjam: error: "), (rc, err)
    for n in needles:
        assert n in err[0], err[0]
    assert "allow_pickle" not in err[0] and "Traceback" not in err[0]
    return err[0]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A finished run folder of CONFIG (a fill and two avalanches, about 10 s)."""
    import hopperjam as hj

    d = tmp_path_factory.mktemp("integrity") / "run"
    run = hj.Run.create(d, hj.load_config(CONFIG))
    run.fill(threads=1, progress=False)
    res = run.discharge(progress=False)
    assert res.status == "done" and res.avalanches == 2
    return d


@pytest.fixture
def copy(run_dir, tmp_path):
    """A fresh copy of the run folder."""
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    return d


def sql(d, script):
    con = sqlite3.connect(d / "results.sqlite")
    con.executescript(script)
    con.commit()
    con.close()


def garbage_inside(d):
    sql(d, "VACUUM")
    p = d / "results.sqlite"
    b = bytearray(p.read_bytes())
    o = len(b) // 2
    b[o:o + 3000] = random.Random(1).randbytes(3000)
    p.write_bytes(bytes(b))


def blob_edited(d):
    """The checkpoint in the database with one coordinate changed, its zip rewritten (its
    CRCs good) but its checksum kept."""
    con = sqlite3.connect(d / "results.sqlite")
    blob = con.execute("SELECT blob FROM checkpoints").fetchone()[0]
    with np.load(io.BytesIO(blob)) as f:
        data = {k: f[k] for k in f.files}
    data["state.x"] = data["state.x"].copy()
    data["state.x"][-1] += 0.25
    buf = io.BytesIO()
    np.savez(buf, **data)
    con.execute("UPDATE checkpoints SET blob = ?", (buf.getvalue(),))
    con.commit()
    con.close()


def foreign_db(d):
    (d / "results.sqlite").unlink()
    con = sqlite3.connect(d / "results.sqlite")
    con.execute("CREATE TABLE notes (x TEXT)")
    con.execute("INSERT INTO notes VALUES ('mine')")
    con.commit()
    con.close()


DB_CASES = {
    "table dropped": (lambda d: sql(d, "DROP TABLE avalanches"), "it has no table 'avalanches'"),
    "column dropped": (lambda d: sql(d, "ALTER TABLE exits DROP COLUMN orifice"),
                       "table 'exits' has no column 'orifice'"),
    "garbage inside": (garbage_inside, "damaged"),
    "duplicated exits": (lambda d: sql(d, "INSERT INTO exits SELECT * FROM exits "
                                          "WHERE avalanche = 0"),
                         "exit rows for avalanches summing to 87"),
    "checkpoint deleted": (lambda d: sql(d, "DELETE FROM checkpoints"),
                           "no checkpoint of run 1, but 2 avalanches, 87 exits"),
    "row after the checkpoint": (lambda d: sql(d, "UPDATE events SET time = time + 1000 "
                                                  "WHERE rowid = 1"),
                                 "rows later than its checkpoint"),
    "avalanche deleted": (lambda d: sql(d, "DELETE FROM avalanches WHERE idx = 1"),
                          "1 avalanche rows, its checkpoint has 2 avalanches"),
    "newer schema": (lambda d: sql(d, "PRAGMA user_version = 7"),
                     "written by a newer hopperjam (results schema version 7"),
    "foreign sqlite": (foreign_db, "it has no table 'runs'"),
    "checkpoint edited": (blob_edited, "do not match its checksum"),
    "arch deleted": (lambda d: sql(d, "DELETE FROM arches WHERE rowid = 1"),
                     "a jam with no arch"),
    "arch table dropped": (lambda d: sql(d, "DROP TABLE arches"), "it has no table 'arches'"),
}


@pytest.mark.parametrize("case", list(DB_CASES))
def test_a_damaged_database_is_refused_in_one_line_and_left_as_it_was(copy, capsys, case):
    """run --resume refuses it (status 2, one line naming results.sqlite, nothing
    written); verify(DIR) reports the same check as failed."""
    import hopperjam as hj

    damage, needle = DB_CASES[case]
    damage(copy)
    before = snapshot(copy)
    line = one_line(capsys, ["run", "--resume", copy, "--quiet"], needle)
    assert str(copy / "results.sqlite") in line
    assert snapshot(copy) == before
    bad = [c for c in hj.runs.verify(copy) if not c.ok]
    assert bad and needle in bad[0].message, bad
    assert snapshot(copy) == before


@pytest.mark.parametrize("case", ["table dropped", "column dropped", "garbage inside",
                                  "newer schema", "foreign sqlite"])
def test_show_refuses_a_database_that_fails_its_schema(copy, capsys, case):
    damage, needle = DB_CASES[case]
    damage(copy)
    before = snapshot(copy)
    one_line(capsys, ["show", copy], needle)
    # (show FILE reads its runs table first: "not a results database (no such table: runs)")
    one_line(capsys, ["show", copy / "results.sqlite"],
             "not a results database" if case == "foreign sqlite" else needle)
    assert snapshot(copy) == before


def test_a_whole_run_folder_passes_verify(run_dir):
    import hopperjam as hj

    before = snapshot(run_dir)
    checks = hj.runs.verify(run_dir)
    assert [c.check for c in checks] == ["config", "fill", "results database", "run",
                                         "checkpoint", "avalanches", "exits", "times",
                                         "arches"]
    assert all(c.ok for c in checks), checks
    assert snapshot(run_dir) == before


def test_a_database_of_no_version_is_version_1(copy, capsys):
    """A database written by the code before the schema version (user_version 0, the
    same tables) is read, and a writer marks it version 1; one of 2026-12 without the
    surface table is read too."""
    from hopperjam.store import Store

    sql(copy, "PRAGMA user_version = 0")
    assert cli.main(["show", str(copy)]) == 0
    assert "2 avalanches" in capsys.readouterr().out
    assert cli.main(["run", "--resume", str(copy), "--quiet"]) == 0  # done: nothing to do
    capsys.readouterr()
    with Store(copy / "results.sqlite", read_only=True) as st:
        assert st.version == 1
    con = sqlite3.connect(copy / "results.sqlite")
    assert con.execute("PRAGMA user_version").fetchone() == (1,)
    con.close()
    sql(copy, "PRAGMA user_version = 0; DROP TABLE surface")
    with Store(copy / "results.sqlite", read_only=True) as st:
        assert st.surface(1) == [] and len(st.avalanches(1)) == 2
    sql(copy, "PRAGMA user_version = 1")  # version 1 has the table: refused without it
    one_line(capsys, ["show", copy], "it has no table 'surface'")


def test_a_database_of_version_1_has_no_arches_and_is_read_and_resumed_without(copy, capsys):
    """A database written before the arch table (schema version 1) is read: no arches,
    said so; verify passes; a resume keeps it version 1, without the table."""
    import hopperjam as hj
    from hopperjam.store import Store

    sql(copy, "DROP TABLE arches; PRAGMA user_version = 1")
    checks = {c.check: c for c in hj.runs.verify(copy)}
    assert all(c.ok for c in checks.values()), checks
    assert "none stored: schema version 1" in checks["arches"].message
    run = hj.Run.open(copy)
    assert run.arches() == [] and not run.has_arches
    a = hj.analysis.Arches().compute(run)
    assert a.table() == [] and "schema version 1" in a.notes[0]
    assert cli.main(["show", str(copy)]) == 0
    assert "2 avalanches" in capsys.readouterr().out
    res = run.discharge(n_avalanches=3, max_time=400.0, progress=False)  # one more
    assert res.avalanches == 3
    assert all(c.ok for c in hj.runs.verify(copy))
    with Store(copy / "results.sqlite") as st:
        assert st.version == 1 and not st.has_arches and st.arches(1) == []
        assert "arches" not in {r[0] for r in st.db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")}


def test_a_new_database_is_made_in_one_transaction(tmp_path):
    from hopperjam.store import SCHEMA_VERSION, TABLES, Store

    with Store(tmp_path / "r.sqlite") as st:
        assert st.version == SCHEMA_VERSION
        names = {r[0] for r in st.db.execute("SELECT name FROM sqlite_master "
                                             "WHERE type = 'table'")}
    assert names == set(TABLES)
    (tmp_path / "empty.sqlite").write_bytes(b"")  # an empty file is a new database
    Store(tmp_path / "empty.sqlite").close()


# ------------------------------------------------------------------ checkpoints
def _ck(run_dir):
    return (run_dir / "fill.ckpt.npz").read_bytes()


def _edited(blob, **change):
    with np.load(io.BytesIO(blob)) as f:
        data = {k: f[k] for k in f.files}
    for k, fn in change.items():
        data[k] = fn(data[k])
    buf = io.BytesIO()
    np.savez(buf, **data)
    return buf.getvalue()


def _resaved(run_dir, edit):
    """The fill checkpoint loaded, its engine changed by ``edit``, saved again (a valid
    checksum of an impossible or foreign state)."""
    from hopperjam.checkpoint import checkpoint_bytes, load_checkpoint

    eng, rng, extra = load_checkpoint(run_dir / "fill.ckpt.npz")
    extra = edit(eng, extra) or extra
    return checkpoint_bytes(eng, rng, extra)


def _legacy(blob):
    with np.load(io.BytesIO(blob)) as f:
        data = {k: f[k] for k in f.files if k not in ("checksum", "physics")}
    data["version"] = np.int64(1)
    buf = io.BytesIO()
    np.savez(buf, **data)
    return buf.getvalue()


def _flip(blob):
    b = bytearray(blob)
    b[len(b) // 2] ^= 0x10
    return bytes(b)


def _neg_radii(eng, extra):
    eng.state.radius[eng.state.kind == 0] *= -1.0


def _nan_velocity(eng, extra):
    eng.state.vx[np.flatnonzero(eng.state.kind == 0)[0]] = np.nan


def _outside(eng, extra):
    eng.state.z[np.flatnonzero(eng.state.kind == 0)[0]] = 1e6


def _zero_mass(eng, extra):
    eng.state.mass[0] = 0.0


def _no_config(eng, extra):
    extra.pop("config_text")


CK_CASES = {
    "truncated": (lambda rd: _ck(rd)[: len(_ck(rd)) // 2], "", "truncated or damaged"),
    "bit flipped": (lambda rd: _flip(_ck(rd)), "", "truncated or damaged: Bad CRC-32"),
    "foreign bytes": (lambda rd: random.Random(2).randbytes(5000), "", "not an .npz archive"),
    "a pickle": (lambda rd: b"\x80\x04\x95" + bytes(100), "", "not an .npz archive"),
    "not a checkpoint": (lambda rd: _npz(a=np.zeros(3)), "",
                         "an .npz archive without a checkpoint's format entry"),
    "edited": (lambda rd: _edited(_ck(rd), **{"state.x": lambda a: a + 1e-9}), "",
               "do not match its checksum"),
    "version 1": (lambda rd: _legacy(_ck(rd)), "",
                  "written before checkpoints carried a checksum"),
    "negative radii": (lambda rd: _resaved(rd, _neg_radii), "",
                       "impossible state: 119 particles with radius <= 0"),
    "nan velocity": (lambda rd: _resaved(rd, _nan_velocity), "",
                     "impossible state: 1 particles with a non-finite vx"),
    "grain outside": (lambda rd: _resaved(rd, _outside), "",
                      "impossible state: 1 grains outside the box"),
    "zero mass": (lambda rd: _resaved(rd, _zero_mass), "",
                  "impossible state: 1 particles with mass <= 0"),
    "other orifice width": (lambda rd: _resaved(rd, _no_config), "D = 3.0",
                            "the fill was made for other physics: hopper.D = 2.5 there, 3.0"),
    "other contact law": (lambda rd: _resaved(rd, _no_config), "kn = 3e5",
                          "the fill was made for other physics: contact.kn = 200000.0 there"),
}


def _npz(**arrays):
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@pytest.mark.parametrize("case", list(CK_CASES))
def test_a_bad_fill_checkpoint_is_refused_in_one_line(run_dir, tmp_path, capsys, case):
    """As run.fill_checkpoint: status 2, one line naming the file, no --out folder
    made, the file as it was; load_checkpoint itself raises a CheckpointError (a
    HopperjamError and a ValueError) naming it, without a traceback's BadZipFile or
    numpy's allow_pickle advice."""
    from hopperjam.checkpoint import load_checkpoint
    from hopperjam.errors import CheckpointError, HopperjamError

    make, change, needle = CK_CASES[case]
    ck = tmp_path / "fill.ckpt.npz"
    ck.write_bytes(make(run_dir))
    text = CONFIG
    if change:  # (the run's config: another orifice width, or another contact law)
        text = text.replace("D = 2.5" if change.startswith("D") else "kn = 2e5", change)
    cfg = tmp_path / "c.toml"
    cfg.write_text(text + f'fill_checkpoint = "{ck}"\n')
    before = snapshot(tmp_path)
    first = needle if case not in ("truncated", "foreign bytes", "a pickle") else \
        "not a hopperjam checkpoint"
    one_line(capsys, ["run", cfg, "--out", tmp_path / "out", "--quiet"], first, str(ck))
    assert not (tmp_path / "out").exists() and snapshot(tmp_path) == before
    if "physics" not in needle:
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(ck)
        assert isinstance(e.value, (HopperjamError, ValueError)) and str(ck) in str(e.value)
        assert needle in str(e.value) and "\n" not in str(e.value)
        assert "allow_pickle" not in str(e.value)


def test_a_damaged_fill_in_the_folder_is_refused_by_verify(copy):
    import hopperjam as hj

    (copy / "fill.ckpt.npz").write_bytes(_flip(_ck(copy)))
    checks = {c.check: c for c in hj.runs.verify(copy)}
    assert not checks["fill"].ok and "Bad CRC-32" in checks["fill"].message


def test_a_checkpoint_round_trip_keeps_its_checksum(run_dir):
    from hopperjam.checkpoint import checkpoint_bytes, checksum, load_checkpoint, read_checkpoint

    eng, rng, extra = load_checkpoint(run_dir / "fill.ckpt.npz")
    blob = checkpoint_bytes(eng, rng, extra)
    data = read_checkpoint(blob)
    assert str(data["checksum"][()]) == checksum(data)
    assert int(data["version"]) == 2
    assert "physics" in data


# -------------------------------------------------------------------- settings
BOUND_CASES = [
    ("D = 2.5", "D = 0.3", "hopper.D = 0.3: must be >= the largest grain diameter"),
    ("[engine]", "[protocol]\ninsert_gap = 1e6\n\n[engine]", "protocol.insert_gap = 1e6: must "
                                                             "be <= 3.85 d"),
    ("ke_threshold = 1e-5", "ke_threshold = 1e10", "fill.ke_threshold = 1e10: must be <= 10 mgd"),
    ("[engine]", "[output]\ngsd_every = 1e-6\n\n[engine]", "output.gsd_every = 1e-6: must be >= "
                                                           "contact.dt"),
    ("dt = 5e-5", "dt = 5e-5\nskin = 1e6", "contact.skin = 1e6: must be < the smallest grain"),
    ("[engine]", "[protocol]\nsurface_margin = 5.0\n\n[engine]",
     "protocol.surface_margin = 5: must be < hopper.wall_height - fill.height"),
    ("wall_height = 14.4", "wall_height = 1e9", "hopper.wall_height = 1e+09: the case takes about"),
    ("w = 3.0", "w = 3.0\nexit_depth = 1e9", "hopper.exit_depth = 1e+09: the case takes about"),
    ("[engine]", "[output]\ngsd_every = 5e-5\n\n[engine]",
     "output.gsd_every = 5e-05: the trajectory would take about"),
]


@pytest.mark.parametrize("old, new, needle", BOUND_CASES)
def test_a_setting_without_a_physical_bound_is_refused_up_front(tmp_path, capsys, monkeypatch,
                                                                old, new, needle):
    """One line naming the field (fill and run), before anything is written: no --out."""
    from hopperjam import fill as F

    monkeypatch.setattr(F, "available_memory", lambda: 8 * 2 ** 30)
    text = CONFIG.replace(old, new, 1)
    if "trajectory" in needle:
        text = text.replace("max_time = 200.0", "max_time = 1e7")
    assert text != CONFIG
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    commands = ["run"] if "trajectory" in needle else ["fill", "run"]
    for command in commands:
        one_line(capsys, [command, cfg, "--out", tmp_path / "out", "--quiet"], needle)
        assert not (tmp_path / "out").exists()


def test_the_configs_of_the_repository_keep_within_the_bounds():
    from hopperjam.config import load_config
    from hopperjam.studies import expand_points, load_study

    for f in sorted((ROOT / "configs").glob("*.toml")):
        load_config(f)
    for f in sorted((ROOT / "configs" / "studies").glob("*.toml")):
        spec, p = load_study(f)
        assert expand_points(spec, p)


# --------------------------------------------------------------------- studies
def _spec(tmp_path, series):
    base = tmp_path / "base.toml"
    base.write_text(tiny_hopper(ke_threshold=1e-4, threads=None))
    spec = tmp_path / "spec.toml"
    spec.write_text(f'base = "base.toml"\n\n[stop]\nn_avalanches = 1\n\n[[series]]\n'
                    f'name = "s"\n{series}\n')
    return spec


@pytest.mark.parametrize("series, needle", [
    ("D = {start = 1.5, stop = 10000.5, step = 1.0}\nw = {start = 1.0, stop = 10000.0, "
     "step = 1.0}\nn_orifices = [2]", "100000000 points (s: 100000000), more than the limit "
                                      "of 10000"),
    ("D = []\nn_orifices = [1]", "series[0].D = []: the series (s) has no points"),
    ("D = [2.5]\nn_orifices = [1]\nseeds = []", "series[0].seeds = []: the series (s) has no "
                                                "points"),
])
def test_a_study_of_too_many_or_no_points_is_one_line_at_once(tmp_path, capsys, series,
                                                              needle):
    import time

    spec = _spec(tmp_path, series)
    t0 = time.perf_counter()
    one_line(capsys, ["study", "run", spec, "--out", tmp_path / "s", "--no-estimate"], needle)
    assert time.perf_counter() - t0 < 10 and not (tmp_path / "s").exists()


def test_a_refused_study_run_changes_nothing_in_its_folder(tmp_path, capsys):
    """A spec changed after its study ran: refused (a point there was run with other
    settings), and DIR/study.toml, the points' configs and everything else as they were
    (study.toml was overwritten first, which analyze then read)."""
    from hopperjam.store import Store
    from hopperjam.studies import Study

    spec = _spec(tmp_path, "D = [2.5, 3.0]\nn_orifices = [1]")
    out = tmp_path / "s"
    study = Study.from_file(spec, out)
    study.prepare()
    with Store(study.pdir(study.points[1]) / "results.sqlite") as st:
        st.new_run("discharge", "", 0, "test")
    before = snapshot(out)
    spec.write_text(spec.read_text().replace("[stop]", "[overrides.fill]\nheight = 9.0\n\n[stop]"))
    one_line(capsys, ["study", "run", spec, "--out", out, "--no-estimate"],
             "the point was run with other settings")
    assert snapshot(out) == before


# ------------------------------------------------------------ random configs
#: the fields the random configs vary: (strategy of values within the bounds, of values
#: outside them), given the grains' p, the fill height and the wall height
def _fields(st, p, height, wall):
    dmax, dmin = 1.0 + p, 1.0 - p
    return {
        "hopper.D": (st.floats(dmax + 0.01, 4.0), st.floats(0.05, dmax - 0.01)),
        "contact.skin": (st.floats(0.02, 0.5), st.floats(dmin, 1e6)),
        "contact.dt": (st.just(5e-5), st.floats(1e-3, 0.1)),
        "hopper.exit_depth": (st.floats(5.5, 12.0), st.floats(1e8, 1e10)),
        "fill.ke_threshold": (st.floats(1e-9, 5.0), st.floats(20.0, 1e12)),
        "output.gsd_every": (st.one_of(st.none(), st.floats(5e-5, 1.0)),
                             st.floats(1e-9, 4.9e-5)),
        "protocol.insert_gap": (st.floats(0.0, 2.5), st.floats(4.0, 1e6)),
        "protocol.surface_margin": (st.floats(0.0, 1.0), st.floats(wall - height, 50.0)),
        "hopper.wall_height": (st.just(wall), st.floats(0.5, height + 1.9)),
    }


def _random_config_draw(draw):
    """(config dict, the fields drawn outside their bounds): a hopper 6-14 d wide filled
    2-8 d, walls 2.5-8 d above the fill; each field within its bounds, or (for up to
    two fields drawn at random) outside them."""
    from hypothesis import strategies as st

    p = draw(st.sampled_from([0.0, 0.15, 0.3]))
    height = draw(st.floats(2.0, 8.0))
    wall = height + draw(st.floats(2.5, 8.0))
    fields = _fields(st, p, height, wall)
    bad = draw(st.sets(st.sampled_from(sorted(fields)), max_size=2))
    v = {k: draw(fields[k][1] if k in bad else fields[k][0]) for k in fields}
    out = {} if v["output.gsd_every"] is None else {"gsd_every": v["output.gsd_every"]}
    cfg = {
        "grains": {"p": p},
        "contact": {"kn": 2e5, "dt": v["contact.dt"], "skin": v["contact.skin"]},
        "hopper": {"width": draw(st.floats(6.0, 14.0)), "wall_height": v["hopper.wall_height"],
                   "D": v["hopper.D"], "exit_depth": v["hopper.exit_depth"]},
        "fill": {"height": height, "seed": draw(st.integers(0, 5)),
                 "ke_threshold": v["fill.ke_threshold"]},
        "output": out,
        "protocol": {"insert_gap": v["protocol.insert_gap"],
                     "surface_margin": v["protocol.surface_margin"]},
    }
    return cfg, bad


def test_random_configs_are_run_or_refused_in_one_line(monkeypatch):
    """Each random config is refused with one line (a HopperjamError: the config's
    bounds, the geometry, the memory estimate against 1 GiB) where a field is outside
    its bounds, and otherwise accepted, its fill then run a few steps."""
    pytest.importorskip("hypothesis")
    from hypothesis import HealthCheck, given, settings

    from hopperjam import fill as F
    from hopperjam.config import load_config
    from hopperjam.errors import HopperjamError
    from hopperjam.runs import fill_settings

    monkeypatch.setattr(F, "available_memory", lambda: 2 ** 30)
    seen = {"refused": 0, "ran": 0}

    @settings(max_examples=40, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(_random_config())
    def check(drawn):
        cfg_dict, bad = drawn
        try:
            cfg = load_config(cfg_dict)
            hopper = cfg.geometry()
            F.check_memory(hopper, cfg.fill.height, cfg.fill.packing_fraction,
                           skin=cfg.contact.skin, dilute_spacing=cfg.fill.dilute_spacing)
        except HopperjamError as e:
            assert "\n" not in str(e) and str(e).strip(), repr(e)
            assert bad, f"refused, all fields within their bounds: {e} ({cfg_dict})"
            seen["refused"] += 1
            return
        assert not bad, f"accepted with {sorted(bad)} outside their bounds: {cfg_dict}"
        steps = 20
        res = F.fill(hopper, cfg.fill.height, **dict(fill_settings(cfg),
                                                    t_max=steps * cfg.contact.dt,
                                                    check_every=10), threads=1)
        assert res.engine.state.step >= steps and np.all(np.isfinite(res.state.x))
        seen["ran"] += 1

    check()
    assert seen["refused"] >= 5 and seen["ran"] >= 5, seen


def _random_config():
    from hypothesis import strategies as st

    return st.composite(_random_config_draw)()


@pytest.mark.parametrize("case", ["duplicated exits", "table dropped"])
def test_show_check_reports_each_check_and_fails_a_damaged_folder(copy, capsys, case):
    """show --check DIR prints one line per check of verify(DIR) ('ok' or 'FAIL'), exits
    0 for a good folder and 1 for a damaged one, and writes nothing; of a study folder,
    one line per point."""
    from hopperjam.cli import main

    assert main(["show", "--check", str(copy)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 9 and all(ln.startswith("ok ") for ln in out), out
    damage, needle = DB_CASES[case]
    damage(copy)
    before = snapshot(copy)
    assert main(["show", "--check", str(copy)]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and needle in out
    assert snapshot(copy) == before
    study = copy.parent / "study"
    (study / "points").mkdir(parents=True)
    (study / "study.json").write_text("{}")
    shutil.copytree(copy, study / "points" / "p1")
    assert main(["show", "--check", str(study)]) == 1
    first, *rest = capsys.readouterr().out.splitlines()
    assert first.startswith("FAIL p1: ") and any(needle in ln for ln in rest)
