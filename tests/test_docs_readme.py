"""The README and the hand-written documentation: the two set-up commands first; the
first run's commands are the parser's and its config loads; the library example is
examples/quickstart.py as it is; every relative link resolves; no internal references
(issue numbers, the development machine's shared folder) in user documents."""
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
#: generated from the package's own text (docstrings, help strings): not checked here
GENERATED = {"cli.md", "config.md", "study.md"}
USER_DOCS = [ROOT / "README.md", ROOT / "ARCHITECTURE.md", ROOT / "CHANGELOG.md",
             ROOT / "benchmarks" / "README.md"] + sorted(
    p for p in (ROOT / "docs").glob("*.md") if p.name not in GENERATED) + sorted(
    (ROOT / "docs" / "notes").glob("*.md"))


def _blocks(text, lang=""):
    return re.findall(rf"^```{lang}\n(.*?)^```$", text, re.M | re.S)


def test_setup_commands_come_first():
    first = _blocks(README)[0].splitlines()
    assert first == [
        "python3 -m venv .venv && . .venv/bin/activate && pip install -e '.[test]' && "
        "hopperjam reproduce --preset quick --out runs/quick",
        ". .venv/bin/activate && pytest"]


def test_readme_is_short():
    assert len(README.splitlines()) <= 160


def test_first_run_commands_parse_and_their_config_loads():
    from hopperjam.cli import build_parser
    from hopperjam.config import load_config

    section = README.split("## A first run", 1)[1]
    lines = [ln.split("#")[0] for ln in _blocks(section)[0].splitlines()]
    cmds = [shlex.split(ln)[1:] for ln in lines if ln.startswith("hopperjam ")]
    assert [c[0] for c in cmds] == ["fill", "run", "show", "render"]
    for c in cmds:
        build_parser().parse_args(c)
    assert cmds[0][1] == "configs/tiny.toml"
    cfg = load_config(ROOT / cmds[0][1])
    assert cfg.geometry().n_orifices == 2 and cfg.run.n_avalanches == 5
    assert "119 grains" in section  # what `hopperjam fill configs/tiny.toml` reports


def test_library_example_is_the_quickstart():
    (shown,) = _blocks(README, "python")
    code = (ROOT / "examples" / "quickstart.py").read_text()
    body = code.split('"""', 2)[2].lstrip("\n")  # after the docstring
    assert shown == body


@pytest.mark.parametrize("doc", USER_DOCS + [ROOT / "docs" / "cli.md"],
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(doc):
    text = doc.read_text()
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if re.match(r"[a-z]+:", target):
            continue
        assert (doc.parent / target).exists(), f"{doc.name}: {target}"


@pytest.mark.parametrize("doc", USER_DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_internal_references(doc):
    text = doc.read_text()
    assert not re.search(r"(?<![\w&])#\d+\b", text), "an issue number"
    assert not re.search(r"\bissue", text, re.I), "an issue"
    assert "../shared" not in text and "shared/bench" not in text, "a development-machine path"
