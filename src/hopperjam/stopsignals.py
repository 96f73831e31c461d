"""SIGINT and SIGTERM in hopperjam's processes: both stop a command as Ctrl-C does.

A batch system ends a job with SIGTERM (SLURM at its time limit or on ``scancel``, to
every process of the job step, then SIGKILL after its ``KillWait``; PBS likewise), as do
``kill`` and GNU ``timeout`` (to the command, then to its process group). A ``hopperjam``
command (:func:`install_sigterm`, from :func:`hopperjam.cli.main`) takes the first SIGTERM
as KeyboardInterrupt, so the clean-up of a Ctrl-C runs (a run says how to resume; a study
stops its workers and leaves no process behind) and the command ends with status 143 (128 + 15) instead of dying at once. Later
SIGTERMs are ignored, so they cannot cut that clean-up short. A second Ctrl-C can: it
is the user's "stop now", and ends the command with one more line and status 130 (what
was committed is kept). A disposition inherited as ignored (SIG_IGN) is kept, as Python
keeps an ignored SIGINT.

While a discharge run steps (:class:`DeferredStop`), either signal is held until the run
reaches its next check (every ``check_every`` = 100 steps), which then stops there and
commits a checkpoint with every result so far; only then does the signal go on to the
handler above. So an interrupted run loses nothing it finished, not even the work since
its last periodic checkpoint.

This module imports only the standard library: the handlers run inside any frame, and
must not import.
"""
from __future__ import annotations

import os
import signal
import threading
import time

#: a second SIGINT this long [s] or more after the first is delivered at once
#: (:class:`DeferredStop`): Ctrl-C pressed again
FORCE_AFTER_S = 1.0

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


_EXTERNAL = threading.local()


def set_external_stop(fn):
    """Make ``fn()`` -- True: stop -- a stop request for the discharge runs and fills of
    this thread, beside the signals, which reach only a process's main thread: how a
    study tells its tasks on a Dask cluster to stop (:mod:`hopperjam.studies`), and how
    MPI rank 0 hears of another rank's signal (``hopperjam run`` under mpirun). They
    stop at their next check, commit or keep what they have, and end as after a signal
    (the run's KeyboardInterrupt, status 130). ``fn`` is called at every check, so it
    must be cheap (rate-limit a remote lookup). None removes it; returns the previous
    one."""
    prev = getattr(_EXTERNAL, "fn", None)
    _EXTERNAL.fn = fn
    return prev


def external_stop() -> bool:
    """Whether this thread's :func:`set_external_stop` function asks to stop."""
    fn = getattr(_EXTERNAL, "fn", None)
    return bool(fn is not None and fn())


def terminated() -> bool:
    """Whether a SIGTERM arrived since :func:`install_sigterm`."""
    return _STATE["terminated"]


class DeferredStop:
    """A context in which the first SIGINT or SIGTERM only asks a run to stop, at a point
    of its own choosing, and is delivered when the context ends.

    A discharge run (:meth:`hopperjam.protocol.run.DischargeRun.run`) looks at
    :attr:`requested` at its checks (every ``check_every`` steps); when it is set, the
    run stops at that step, after the step's operations, and commits its results and a
    checkpoint, so nothing finished since the last periodic checkpoint is lost. At the
    end of the context the signal is then handed to the handler it was meant for (the
    one set before the context: Python's KeyboardInterrupt for SIGINT,
    :func:`install_sigterm`'s for SIGTERM, a study worker's own), called as if the signal
    had arrived there, so the caller's clean-up runs as before; under SIGTERM's default
    action the process ends then, with that signal. Signals after the first, while the
    run finishes its step (at most ``check_every`` steps and one commit), are ignored:
    a terminal, a study and a batch system may all signal the same process -- except a
    SIGINT that comes :data:`FORCE_AFTER_S` or more after the first (Ctrl-C pressed again,
    say while the first steps compile, which can take half a minute on a machine
    without numba's cache): then the first signal is delivered at once (:attr:`forced`),
    without the run's commit, and the run keeps its last periodic checkpoint.

    Only in the main thread (elsewhere signals go to the main thread anyway, and nothing
    is changed); a signal whose disposition is SIG_IGN (or was not set from Python) is
    left alone. When the context ends with an exception, the handlers are restored and
    the signal is not delivered: the run has stopped, and the exception says why.
    """

    def __init__(self):
        self.signum = None
        self.forced = False
        self._prev = {}
        self._t = 0.0

    @property
    def requested(self) -> bool:
        """Whether a SIGINT or SIGTERM arrived inside the context."""
        return self.signum is not None

    def _on_signal(self, signum, frame):
        if self.signum is None:
            self.signum, self._t = signum, time.monotonic()
            return
        if signum != signal.SIGINT or signum not in self._prev or self.forced:
            return
        if time.monotonic() - self._t < FORCE_AFTER_S:
            return  # the same interrupt, sent twice (terminal and study, say)
        if in_finalizer(frame):
            resend_later(signum)
            return
        self.forced = True
        # the first signal is the one delivered (it decides the exit status)
        self._deliver(self.signum, self._restore(), frame)

    def _restore(self):
        prev, self._prev = self._prev, {}
        for s, handler in prev.items():
            signal.signal(s, handler)
        return prev

    @staticmethod
    def _deliver(signum, prev, frame):
        handler = prev[signum]
        if callable(handler):
            handler(signum, frame)  # raises, as a rule (KeyboardInterrupt)
        else:  # SIG_DFL: the default action (for SIGINT and SIGTERM, the end)
            os.kill(os.getpid(), signum)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                prev = signal.getsignal(s)
                if prev is None or prev == signal.SIG_IGN:
                    continue
                self._prev[s] = prev
                signal.signal(s, self._on_signal)
        return self

    def __exit__(self, exc_type, exc, tb):
        prev = self._restore()
        if exc_type is None and self.signum in prev and not self.forced:
            self._deliver(self.signum, prev, None)
        return False
