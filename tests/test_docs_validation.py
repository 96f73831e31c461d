"""docs/validation.md is what docs/make_validation.py writes from docs/data/*.json, and
every data file there carries its provenance (command, seeds, wall time, machine,
commit, date; 'not recorded' where it was not)."""
import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "data"
KEYS = ("command", "seeds", "wall_time", "machine", "commit", "date")


def _script():
    spec = importlib.util.spec_from_file_location("make_validation",
                                                  ROOT / "docs" / "make_validation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def page():
    return _script().render()


def test_validation_md_is_current(page):
    assert (ROOT / "docs" / "validation.md").read_text() == page, \
        "docs/validation.md is stale: run python docs/make_validation.py"


def test_the_page_opens_with_the_paper_and_is_tables(page):
    heads = re.findall(r"^## (.+)$", page, re.M)
    assert heads[:2] == ["The paper says / we get", "The checks"]
    body = page.split("## The checks", 1)[1].split("## Figures", 1)[0]
    prose = [ln for ln in body.splitlines() if ln.strip() and not ln.startswith(("|", "## "))]
    assert prose == [], "the checks and provenance sections are tables only"


def test_every_check_names_its_data_file(page):
    rows = page.split("## The checks", 1)[1].split("## The data files", 1)[0]
    rows = [r for r in rows.splitlines()
            if r.startswith("| ") and not r.startswith(("| check", "| ---"))]
    assert len(rows) > 40
    for r in rows:
        files = re.findall(r"\(data/([^)]+)\)", r)
        assert files and all((DATA / f).is_file() for f in files), r


@pytest.mark.parametrize("name", sorted(p.name for p in DATA.glob("*.json")))
def test_every_data_file_carries_its_provenance(name):
    d = json.loads((DATA / name).read_text())
    p = d["provenance"]
    assert set(KEYS) <= set(p), (name, set(KEYS) - set(p))
    assert all(isinstance(p[k], str) and p[k] for k in KEYS), name
    for key, q in (d.get("points") or {}).items():
        assert set(q.get("provenance", {})) <= set(KEYS) | {"notes"}, (name, key)
