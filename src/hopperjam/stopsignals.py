"""SIGINT and SIGTERM in hopperjam's processes: both stop a command as Ctrl-C does.

A batch system ends a job with SIGTERM (SLURM at its time limit or on ``scancel``, to
every process of the job step, then SIGKILL after its ``KillWait``; PBS likewise), as do
``kill`` and GNU ``timeout`` (to the command, then to its process group). A ``hopperjam``
command (:func:`install_sigterm`, from :func:`hopperjam.cli.main`) takes the first SIGTERM
as KeyboardInterrupt, so the clean-up of a Ctrl-C runs (a run keeps the results of its
last checkpoint and says how to resume; a study stops its workers and leaves no process
behind) and the command ends with status 143 (128 + 15) instead of dying at once. Later
SIGTERMs are ignored, so they cannot cut that clean-up short. A disposition inherited as
ignored (SIG_IGN) is kept, as Python keeps an ignored SIGINT.

This module imports only the standard library: the handlers run inside any frame, and
must not import.
"""
from __future__ import annotations

import os
import signal
import threading

EXIT_TERMINATED = 128 + signal.SIGTERM  # 143, a shell's status of a command ended by SIGTERM

_STATE = {"terminated": False}


def in_finalizer(frame) -> bool:
    """Whether ``frame`` (where a signal handler was entered) runs inside a finalizer
    (a ``__del__``) or llvmlite's bindings, where an exception raised by the handler is
    not delivered but printed ("Exception ignored in ...", with a traceback) and lost."""
    while frame is not None:
        if frame.f_code.co_name == "__del__" or "llvmlite" in frame.f_code.co_filename:
            return True
        frame = frame.f_back
    return False


def resend_later(signum, delay=0.05):
    """Send ``signum`` to this process again after ``delay`` [s] (a signal that landed in
    a finalizer, :func:`in_finalizer`)."""
    threading.Timer(delay, os.kill, (os.getpid(), signum)).start()


def _on_sigterm(signum, frame):
    if in_finalizer(frame):
        resend_later(signum)
        return
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _STATE["terminated"] = True
    raise KeyboardInterrupt


def install_sigterm():
    """Make this process's first SIGTERM raise KeyboardInterrupt (the module's text).

    Only in the main thread, and only over SIGTERM's default action (an inherited
    SIG_IGN, or a handler of the caller's own, is left). Returns the previous handler
    for :func:`restore_sigterm`, or None when nothing was installed."""
    if threading.current_thread() is not threading.main_thread():
        return None
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        return None
    _STATE["terminated"] = False
    signal.signal(signal.SIGTERM, _on_sigterm)
    return signal.SIG_DFL


def restore_sigterm(previous):
    """Undo :func:`install_sigterm` (``previous``: what it returned)."""
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)


def terminated() -> bool:
    """Whether a SIGTERM arrived since :func:`install_sigterm`."""
    return _STATE["terminated"]
