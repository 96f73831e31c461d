"""``hopperjam config-docs``: the configuration reference (Markdown)."""
from __future__ import annotations

import sys

from ..outpaths import check_output_file, write_atomic


def cmd_config_docs(args) -> int:
    from ..config import config_markdown

    text = config_markdown() + "\n"
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = check_output_file("config-docs --out", args.out)
    write_atomic(out, text)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def add_parser(sub):
    """Add the config-docs subcommand to the main parser."""
    c = sub.add_parser("config-docs", help="print the configuration reference (Markdown)")
    c.add_argument("--out", default=None, metavar="FILE", help="write it to FILE (e.g. docs/config.md)")
    c.set_defaults(func=cmd_config_docs)
