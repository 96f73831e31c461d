"""Behaviour unchanged, bit for bit, for a study: the tiny fixed-seed study of
``tests/data/make_study_record.py`` (two two-orifice points, each run in two chunks on
a local pool of two workers) gives the points recorded from the code before the
command line, the engines and the studies' chunk targets moved
(``tests/data/study_record.json``): each point's avalanche sizes, per-orifice sizes
and unjams, start / end times, exits and events."""
import importlib.util
import json
from pathlib import Path

DATA = Path(__file__).parent / "data"
RECORD = json.loads((DATA / "study_record.json").read_text())


def _maker():
    spec = importlib.util.spec_from_file_location("make_study_record",
                                                  DATA / "make_study_record.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MAKER = _maker()


def test_the_record_is_the_study_of_its_maker():
    assert (RECORD["base"], RECORD["spec"]) == (MAKER.BASE, MAKER.SPEC)
    assert len(RECORD["points"]) == 2
    for p in RECORD["points"].values():
        assert p["n"] == len(p["avalanches"]) == 3 and p["reason"] == "budget"
        assert all(sum(a[2]) == a[1] for a in p["avalanches"])


def test_the_study_gives_the_recorded_points(tmp_path):
    got = MAKER.run_study(tmp_path)
    assert json.loads(json.dumps(got)) == RECORD["points"]


def test_a_point_config_holds_the_rules_most_not_a_chunk(tmp_path):
    """A point's config.toml: run.n_avalanches is the rule's most (max_avalanches = 3),
    not its first chunk's 2; the chunk's target is an argument of Run.discharge."""
    try:
        import tomllib
    except ImportError:  # (Python 3.10)
        import tomli as tomllib

    from hopperjam.studies import Study

    (tmp_path / "base.toml").write_text(MAKER.BASE)
    (tmp_path / "study.toml").write_text(MAKER.SPEC)
    study = Study.from_file(tmp_path / "study.toml", tmp_path / "out")
    assert [p.stop.first_target() for p in study.points] == [2, 2]
    study.prepare()
    for p in study.points:
        cfg = tomllib.loads((study.pdir(p) / "config.toml").read_text())
        assert cfg["run"]["n_avalanches"] == 3
