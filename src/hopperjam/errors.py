"""The exceptions hopperjam raises on purpose, in one place at the bottom of the layers.

Every layer may raise them; only the command line turns them into one-line messages and
exit codes. :class:`HopperjamError` is the base of all of them.
"""
from __future__ import annotations


class HopperjamError(Exception):
    """Base of the errors hopperjam raises on purpose (a message meant for the user)."""


class SurfaceError(HopperjamError, RuntimeError):
    """A discharge run stopped because its free surface left the stated bounds
    (``protocol.surface_margin`` below the side walls' top, ``protocol.surface_range_max``
    between its highest and lowest points). The results up to the stop are committed."""
