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


def test_no_docstring_after_a_statement():
    """A function or class whose text opens with a statement and then a string: the
    string was meant as the docstring (an import put above it turns it into a no-op)."""
    import ast

    bad = []
    for sub in ("src", "tests", "benchmarks"):
        for path in sorted((ROOT / sub).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            for node in ast.walk(tree):
                if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    continue
                body = node.body
                if ast.get_docstring(node) is not None or len(body) < 2:
                    continue
                late = [s for s in body[1:3] if isinstance(s, ast.Expr)
                        and isinstance(s.value, ast.Constant) and isinstance(s.value.value, str)]
                if late:
                    bad.append(f"{path.relative_to(ROOT)}:{late[0].lineno}: {node.name}")
    assert bad == []
