"""One writer at a time: an exclusive lock on a run, fill or study folder (or a results
file), so that a second ``hopperjam run --resume DIR`` or ``study run`` started on the
same folder while the first still runs stops at once with one line, instead of both
continuing the same run and writing over each other's checkpoints.

The lock is the kernel's advisory ``flock`` on a small file beside the data
(``DIR/.hopperjam.lock``, or ``FILE.lock``). The kernel releases it when its holder ends
in any way, kill -9 included, so a stale lock never blocks a later run. The file holds
who took it (pid, host, start time, command) for the error message, and is removed when
the lock is released. Whoever takes a folder's lock also removes the temporary files that
a writer killed mid-write left there. Within one process a held lock may be taken again
(a ``reproduce`` that runs its study's steps one after another). Where ``fcntl`` is missing (not POSIX)
the lock does nothing. ``flock`` over NFS works only where the server supports it; on a
cluster, give each job its own folder.
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover -- not POSIX
    fcntl = None

LOCK_NAME = ".hopperjam.lock"

_held: dict[str, list] = {}  # lock file (resolved) -> [fd, depth], in this process


from .errors import FolderInUse  # noqa: E402  (defined with the other errors)


def _info(path: Path) -> dict:
    """The holder's note in the lock file: {pid, host, since, argv}, {} when unreadable."""
    try:
        h = json.loads(path.read_text())
        return h if isinstance(h, dict) and {"pid", "host", "since", "argv"} <= set(h) else {}
    except (OSError, ValueError):
        return {}


def _holder(path: Path) -> str:
    h = _info(path)
    if not h:
        return "another process"
    return f"pid {h['pid']} on {h['host']}, since {h['since']}: {' '.join(map(str, h['argv']))}"


def _flock(fd, tries=5, wait=0.05) -> bool:
    """An exclusive flock on ``fd`` without blocking, tried ``tries`` times ``wait`` s
    apart (so that a reader's momentary probe, :func:`holder`, never turns a run away)."""
    for k in range(tries):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if k + 1 < tries:
                time.sleep(wait)
    return False


def _acquire(path: Path, what: str) -> int:
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        if not _flock(fd):
            os.close(fd)
            raise FolderInUse(f"{what}: in use by another hopperjam ({_holder(path)}); wait for "
                              f"it to end, or stop it, and try again")
        # the file may have been removed (and its lock released) between our open and our
        # flock by a holder that just ended: then the lock we hold is on a file nobody else
        # can see, and we try again on the path's new file
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)


@contextlib.contextmanager
def path_lock(lock_file, what: str):
    """Hold the exclusive lock of ``lock_file`` while the block runs; ``what`` (e.g.
    "run --resume runs/x") starts the :class:`FolderInUse` message when another process
    holds it."""
    if fcntl is None:  # pragma: no cover
        yield
        return
    path = Path(lock_file)
    key = str(path.resolve())
    if key in _held:  # this process holds it already
        _held[key][1] += 1
        try:
            yield
        finally:
            _held[key][1] -= 1
        return
    fd = _acquire(path, what)
    try:
        info = dict(pid=os.getpid(), host=socket.gethostname(),
                    since=time.strftime("%Y-%m-%d %H:%M:%S"), argv=["hopperjam"] + sys.argv[1:])
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps(info).encode())
    except OSError:
        pass  # (the lock holds without the note)
    _held[key] = [fd, 1]
    try:
        yield
    finally:
        del _held[key]
        with contextlib.suppress(OSError):
            os.unlink(path)  # before the unlock: a waiting process then sees a new file
        os.close(fd)


def holder(folder) -> dict | None:
    """Who holds ``folder``'s lock now: {pid, host, since, argv} ({} when its note is
    unreadable), or None (nobody: no lock file, or one that a process that ended left).
    Read only: it creates nothing, and its momentary shared lock never turns a starting
    run away."""
    if fcntl is None:  # pragma: no cover
        return None
    path = Path(folder) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _info(path)
    finally:
        os.close(fd)  # (and with it the probe's lock)
    return None


def _is_temporary(name: str) -> bool:
    """Whether ``name`` is one of the temporary files hopperjam writes beside an output
    before renaming it over the output (``.NAME.tmp-PID.EXT``, ``NAME.tmp-PID.gsd``,
    ``.tmp-XXXXXXXX.npz``)."""
    return ".tmp-" in name or name.startswith(".tmp-")


@contextlib.contextmanager
def folder_lock(folder, what: str):
    """:func:`path_lock` on ``folder/.hopperjam.lock`` (the folder must exist). Taking it
    (not again within the process) removes the temporary files a process killed in the
    middle of a write (kill -9) left in the folder: whoever holds the lock is the
    folder's only writer, so none of them is being written."""
    lock = Path(folder) / LOCK_NAME
    first = fcntl is not None and str(lock.resolve()) not in _held
    with path_lock(lock, what):
        if first:
            for p in Path(folder).iterdir():
                if _is_temporary(p.name) and p.is_file():
                    with contextlib.suppress(OSError):
                        p.unlink()
        yield


def file_lock(file, what: str):
    """:func:`path_lock` on ``FILE.lock`` beside ``file`` (a results database)."""
    file = Path(file)
    return path_lock(file.with_name(file.name + ".lock"), what)
