"""The release files: the version written once (pyproject.toml), read by the package
installed or not; LICENSE; CITATION.cff (CFF 1.2.0, the software and the paper it
reproduces); CHANGELOG.md with the version's entry."""
import importlib.metadata
import re
from pathlib import Path

import pytest

import hopperjam

ROOT = Path(__file__).resolve().parents[1]


def _pyproject_version():
    text = (ROOT / "pyproject.toml").read_text()
    return re.search(r'^version\s*=\s*"([^"]+)"', text, re.M).group(1)


def test_the_version_is_pyprojects():
    assert hopperjam.__version__ == _pyproject_version()


def test_the_version_of_a_source_tree_not_installed(monkeypatch):
    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", missing)
    assert hopperjam._version() == _pyproject_version()


def test_version_flag(capsys):
    from hopperjam.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"hopperjam {_pyproject_version()}"


def test_license_and_changelog():
    lic = (ROOT / "LICENSE").read_text()
    assert lic.startswith("MIT License") and "the hopperjam developers" in lic
    assert f"## {_pyproject_version()}" in (ROOT / "CHANGELOG.md").read_text()


def test_citation_cff():
    yaml = pytest.importorskip("yaml")
    c = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert c["cff-version"] == "1.2.0" and c["type"] == "software"
    for key in ("message", "title", "authors"):
        assert c[key], key
    (paper,) = c["references"]
    assert paper["doi"] == "10.1103/PhysRevE.90.020201"
    assert [a["family-names"] for a in paper["authors"]] == ["Kunte", "Doshi", "Orpe"]
    if "version" in c:
        assert str(c["version"]) == _pyproject_version()
