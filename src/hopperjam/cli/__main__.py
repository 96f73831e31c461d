"""``python -m hopperjam.cli``: the ``hopperjam`` command."""
import sys

from hopperjam.cli import main

sys.exit(main())
