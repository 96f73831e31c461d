"""``python -m hopperjam``: the ``hopperjam`` command (:func:`hopperjam.cli.main`)."""
import sys

from hopperjam.cli import main

if __name__ == "__main__":
    sys.exit(main())
