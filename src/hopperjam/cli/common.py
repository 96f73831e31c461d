"""What the commands share: the exit statuses, one-line errors and the mapping of
exceptions to exit statuses (:func:`_dispatch`), the ``--out`` folders a command makes
(and removes again if it fails while they are empty), the refusals of a folder that
holds something else, the argument parser's class, and small helpers (h:mm:ss, the
busy-machine note)."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from ..errors import HopperjamError, Interrupted, UserError, one_line  # noqa: F401
from ..outpaths import check_output_file
# the run folder's names and helpers live in hopperjam.runs, the bars in
# hopperjam.progress; the names here are those the commands use
from ..progress import FillProgress as _FillProgress  # noqa: F401
from ..progress import RunProgress as _RunProgress  # noqa: F401
from ..runs import PARTIAL_FILL, RESULTS, check_partial_fill  # noqa: F401
from ..runs import busy_note as _busy_note
from ..runs import check_cuda as _check_cuda  # noqa: F401
from ..runs import check_fill_source as _check_fill_source  # noqa: F401
from ..runs import existing_run as _existing_run  # noqa: F401
from ..runs import partial_time as _partial_time  # noqa: F401
from ..runs import runs_in as _runs_in  # noqa: F401
from ..runs import set_threads as _set_threads  # noqa: F401
from ..runs import stored_runs as _stored_runs

EXIT_USER_ERROR = 2
EXIT_NOT_SETTLED = 1


def _err(msg) -> int:
    text = " ".join(str(msg).split())  # one line
    print(f"hopperjam: error: {text}", file=sys.stderr)
    return EXIT_USER_ERROR


def _say(line):
    """A run's line (:attr:`hopperjam.runs.Run.note`) on stderr."""
    print(line, file=sys.stderr)


def _hms(seconds) -> str:
    """Seconds as h:mm:ss."""
    s = int(round(max(0.0, seconds)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _not_a_study(out: Path, arg, what: str):
    from ..runs import not_a_study

    not_a_study(out, arg, what)


def _not_a_profile(out: Path, what: str):
    from ..runs import not_a_profile

    not_a_profile(out, what)


def _refuse_run_folder(out: Path, arg):
    """A study's --out must not be a run's or a profile's folder (DIR/results.sqlite
    holding a run): the study's points and fills would land beside it; nor hold a
    study.json that is not a study's index (the study would overwrite it)."""
    runs = _stored_runs(out)
    if runs:
        what = ("a profile folder", "hopperjam profile") if runs[-1][1] == "profile" else (
            "a run folder", "hopperjam run")
        raise UserError(f"--out {arg}: {what[0]} ({out / RESULTS} holds a run of "
                        f"{what[1]}), not a study folder: choose another --out")
    idx = out / "study.json"
    if idx.exists() or idx.is_symlink():  # rewritten by the study: it must be its own
        from ..studies import is_study_index

        try:
            ok = is_study_index(json.loads(idx.read_text()))
        except (OSError, ValueError):  # (UnicodeDecodeError is a ValueError)
            ok = False
        if not ok:
            raise UserError(f"--out {arg}: {idx} is not the index that study run writes, "
                            f"so this is not a study folder: choose another --out (or "
                            f"remove that file)")


#: the --out folders this command made (deepest last), removed again where the command
#: fails while they are still empty (:func:`_drop_empty_made`)
_MADE_DIRS: list = []


def _out_dir(path) -> Path:
    """The ``--out`` folder ``path``, made if missing (its parents too): UserError, one
    line, for an empty name, a file there, or a place that takes no new file."""
    from ..runs import make_folder

    return make_folder(path, _MADE_DIRS)


def _drop_empty_made():
    """Remove the folders :func:`_out_dir` made that are still empty, deepest first (a
    command that failed before writing anything leaves no empty --out behind)."""
    while _MADE_DIRS:
        try:
            _MADE_DIRS.pop().rmdir()
        except OSError:  # (not empty, or gone)
            pass



def check_figure_path(option: str, path) -> None:
    """A UserError, one line naming ``option`` and ``path``, unless matplotlib can write
    a figure there: a format it knows by the suffix, in a folder that exists."""
    from matplotlib.backend_bases import FigureCanvasBase

    kinds = FigureCanvasBase.get_supported_filetypes()
    suffix = Path(path).suffix.lstrip(".").lower()
    if suffix not in kinds:
        raise UserError(f"{option} {path}: unknown figure format "
                        f"{suffix or '(no suffix)'!r} (one of {', '.join(sorted(kinds))})")
    try:
        check_output_file(option, path)
    except ValueError as e:
        raise UserError(str(e)) from None



def _say_if_busy(threads, command, quiet=False):
    """Print :func:`_busy_note` for a simulation of ``threads`` > 1 threads (stderr)."""
    note = _busy_note(threads, command) if threads > 1 and not quiet else None
    if note:
        print(note, file=sys.stderr)



class _Parser(argparse.ArgumentParser):
    """argparse, with usage errors on one line too (exit status 2)."""

    def error(self, message):
        _err(f"{message} (see {self.prog} --help)")
        sys.exit(EXIT_USER_ERROR)



_INTERRUPTED_EARLY = "hopperjam: interrupted while starting: nothing was done"

#: what a second Ctrl-C, during the clean-up after the first, says
_INTERRUPTED_AGAIN = ("hopperjam: interrupted again while stopping; what was committed is "
                      "kept (the same command again continues from it)")


def _interrupted_again():
    """Say :data:`_INTERRUPTED_AGAIN`, with further Ctrl-Cs ignored while it is said."""
    import signal

    try:
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: nothing to change
        old = None
    try:
        print(_INTERRUPTED_AGAIN, file=sys.stderr)
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)


class _Unset(Exception):
    """Stands for an exception class not imported yet (an interrupt during the imports)."""


def _dispatch(args) -> int:
    FolderInUse = SimulationError = _Unset
    try:
        from ..lock import FolderInUse
        try:
            from ..engines.cpu import SimulationError
        except ImportError:  # pragma: no cover
            SimulationError = RuntimeError
    except KeyboardInterrupt:
        print(_INTERRUPTED_EARLY, file=sys.stderr)
        return 130
    try:
        rc = args.func(args)
        sys.stdout.flush()  # (inside the try: a closed pipe is caught below)
        return rc
    except (HopperjamError, SimulationError, ValueError, FolderInUse) as e:
        # every error hopperjam raises on purpose (hopperjam.errors); other ValueErrors
        return _err(e)
    except MemoryError as e:  # (an input too large for this machine that no check caught)
        return _err(one_line(e))
    except BrokenPipeError:  # (output piped into head, say): stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except OSError as e:  # (FileNotFoundError: "FILE: no such file")
        return _err(one_line(e))
    except Interrupted:
        return 130
    except KeyboardInterrupt:
        # (a command that keeps something says so itself, raising Interrupted)
        if _keeps_nothing(args):
            print(f"hopperjam {args.command}: interrupted (it keeps no results: nothing "
                  f"to continue)", file=sys.stderr)
        else:
            print("hopperjam: interrupted; what was finished is kept (the same command "
                  "again continues from it)", file=sys.stderr)
        return 130


def _keeps_nothing(args) -> bool:
    """Whether the command measures or prints without keeping results that a second
    call would continue from: bench, show, config-docs, and validate's checks and
    --beverloo (only --avalanches keeps a database)."""
    command = getattr(args, "command", None)
    return command in ("bench", "show", "config-docs") or (
        command == "validate" and not getattr(args, "avalanches", False))

