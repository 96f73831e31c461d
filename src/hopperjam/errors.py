"""The exceptions hopperjam raises on purpose, in one place at the bottom of the layers.

Every layer may raise them; only the command line turns them into one-line messages and
exit codes (status 2). :class:`HopperjamError` is the base of all of them; each keeps
the built-in base it had before (a :class:`ConfigError` is still a ``ValueError``, a
:class:`SimulationError` a ``RuntimeError``), so code that caught those still does. The
modules that raised them first (``config``, ``geometry``, ``engine``, ``lock``...) still
export them under the same names.
"""
from __future__ import annotations


class HopperjamError(Exception):
    """Base of the errors hopperjam raises on purpose (a message meant for the user)."""


class UserError(HopperjamError):
    """A problem of the user's input or files, reported on one line (exit status 2 on the
    command line): a bad option, a folder that holds something else, an unreadable
    checkpoint, a run that cannot resume with these settings."""


class StoredFileError(UserError, ValueError):
    """A stored file that is not what it claims to be: a results database that fails
    SQLite's check, lacks a table or a column of the schema, or disagrees with its own
    checkpoint; a checkpoint that is truncated, foreign, fails its checksum or holds an
    impossible state. ``path``: the file; ``reason``: what is wrong (the message is
    ``"PATH: ..."``). Nothing was written to the file or beside it. (A ValueError too,
    as the errors of unreadable files were before.)"""

    def __init__(self, path, message, reason=None):
        super().__init__(f"{path}: {message}")
        self.path = str(path)
        self.reason = message if reason is None else reason


class CheckpointError(StoredFileError):
    """A checkpoint file (or a checkpoint held in a results database) that is refused:
    not an .npz archive, truncated or damaged, not a hopperjam checkpoint, without a
    checksum (written before checkpoints had one), its checksum wrong, or its state
    impossible (non-finite values, non-positive radii or masses, particles outside the
    box). ``reason``: the part of the message after the file's name, in brackets."""

    def __init__(self, path, headline, reason):
        super().__init__(path, f"{headline} ({reason})", reason)


class ConfigError(HopperjamError, ValueError):
    """A configuration problem; ``str()`` is one line naming the field path and value.

    ``field``: the dotted field path (e.g. ``"contact.mu"``) or None;
    ``path``: the config file, when loaded from one.
    """

    def __init__(self, message, field=None, path=None):
        super().__init__(message)
        self.field = field
        self.path = path


class GeometryError(HopperjamError, ValueError):
    """An invalid hopper or fill specification; the message names the field. From
    :meth:`hopperjam.geometry.Hopper.validate` also in parts: ``field`` (the Hopper
    attribute, e.g. ``"w"``) and ``why`` (the message after the value); None otherwise."""

    def __init__(self, msg, field=None, why=None):
        super().__init__(msg)
        self.field = field
        self.why = why


class DataFileError(HopperjamError, ValueError):
    """A LAMMPS data file that cannot be read."""


class SimulationError(HopperjamError, RuntimeError):
    """A run stopped on a numerical failure (NaN, a grain outside the box, an overlap)."""


class SurfaceError(HopperjamError, RuntimeError):
    """A discharge run stopped because its free surface left the stated bounds
    (``protocol.surface_margin`` below the side walls' top, ``protocol.surface_range_max``
    between its highest and lowest points). The results up to the stop are committed."""


class FolderInUse(HopperjamError, RuntimeError):
    """Another process holds the folder's lock: its message names the holder."""


class LammpsUnavailable(HopperjamError, RuntimeError):
    """The ``lammps`` Python package (or its MPI library) cannot be loaded."""


class AnalysisError(HopperjamError, ValueError):
    """Data missing or unusable for an analysis (one line)."""


class Interrupted(KeyboardInterrupt):
    """A Ctrl-C or SIGTERM whose command has already said what it keeps and how to
    continue (the command line then adds nothing; status 130, or 143 after SIGTERM).
    A KeyboardInterrupt, not a :class:`HopperjamError`: code that catches
    KeyboardInterrupt still stops on it."""


def one_line(e: BaseException) -> str:
    """The one line that reports ``e`` to the user (the command line prints it after
    ``hopperjam: error:``; a study names its point before it): the message with its
    white space collapsed; for a missing file "FILE: no such file", for another OS error
    "FILE: why"; for an exhausted memory a sentence saying so."""
    if isinstance(e, MemoryError):
        return (f"out of memory{f' ({e})' if str(e) else ''}: the case is too large for "
                f"this machine's memory")
    if isinstance(e, FileNotFoundError):
        return f"{e.filename}: no such file"
    if isinstance(e, OSError):
        name = f"{e.filename}: " if getattr(e, "filename", None) else ""
        return " ".join(f"{name}{e.strerror or e}".split())
    return " ".join(str(e).split())


#: what a study's task reports as its point's error (the command line catches the same)
REPORTED = (HopperjamError, ValueError, RuntimeError, OSError, MemoryError)
