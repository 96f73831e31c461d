"""docs/cli.md is what docs/make_cli_md.py writes (docs/cli.in.md with every command's
synopsis and arguments from the parser): a flag added, changed or removed in the parser
without regenerating the page fails here, and so does a command without its section."""
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("make_cli_md", ROOT / "docs" / "make_cli_md.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_cli_md_is_current():
    m = _script()
    assert (ROOT / "docs" / "cli.md").read_text() == m.render(), \
        "docs/cli.md is stale: run python docs/make_cli_md.py"


def test_every_command_and_flag_is_on_the_page():
    m = _script()
    text = (ROOT / "docs" / "cli.md").read_text()
    for name, p, _ in m.commands(m.parser()):
        if name != "hopperjam":
            assert f"\n## {name}\n" in text or f"\n### {name}\n" in text, name
        for a in p._actions:
            for flag in a.option_strings:
                if flag.startswith("--") and flag != "--help" and a.help != "==SUPPRESS==":
                    assert f"`{flag}" in text, (name, flag)
