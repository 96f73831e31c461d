"""Static checks that catch what only a long run would: pyflakes on the package and the
tests for undefined names (a name used in a function that does not define it), redefined
functions and other errors pyflakes reports, unused imports excepted."""
from pathlib import Path

import pytest

pyflakes_api = pytest.importorskip("pyflakes.api")
from pyflakes.reporter import Reporter  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class _Collect(Reporter):
    def __init__(self):
        self.messages = []

    def unexpectedError(self, filename, msg):
        self.messages.append(f"{filename}: {msg}")

    def syntaxError(self, filename, msg, lineno, offset, text):
        self.messages.append(f"{filename}:{lineno}: {msg}")

    def flake(self, message):
        if "imported but unused" not in str(message):
            self.messages.append(str(message))


def test_pyflakes_finds_nothing():
    rep = _Collect()
    for sub in ("src", "tests", "benchmarks"):
        for path in sorted((ROOT / sub).rglob("*.py")):
            pyflakes_api.checkPath(str(path), rep)
    assert rep.messages == []
