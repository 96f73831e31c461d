"""Checks of the output paths a user names (``--out FILE``, ``--plot``, ``--movie``,
``--store``), made before any work: every output is written under a temporary name
beside its final one and renamed over it, so a path that is a folder, a device such as
/dev/null, a pipe, or in a folder that takes no new file must be refused first (a rename
replaces a device node; a temporary file in a read-only folder fails only at the end).

Each check raises ValueError with one line that names the option and the path.
"""
from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path

#: the errors of a write that found no room (a full disk, a quota, a file too large)
_NO_ROOM = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


@contextlib.contextmanager
def naming(final):
    """Inside the context, an OSError of a write meant for ``final`` is raised again
    naming ``final``: one that names no file (a write's or a close's), one that names
    a temporary file (``.NAME.tmp-...``, the file being written before its rename), and
    a full disk's whatever it names (``shutil.copyfile`` names its source). The command
    line then says ``FINAL: No space left on device`` in one line."""
    try:
        yield
    except OSError as e:
        name = None if e.filename is None else os.path.basename(os.fspath(e.filename))
        if e.errno in _NO_ROOM or name is None or (name.startswith(".") and ".tmp" in name):
            raise OSError(e.errno, e.strerror or str(e), os.fspath(final)) from None
        raise


def _probe(option: str, path, folder: Path) -> None:
    """ValueError unless a new file can be made in ``folder`` (made and removed)."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".hopperjam-probe-", dir=folder)
    except OSError as e:
        raise ValueError(f"{option} {path}: cannot write in {folder} "
                         f"({e.strerror or e})") from None
    os.close(fd)
    os.unlink(probe)


def check_output_file(option: str, path, make_parents: bool = False) -> Path:
    """``path`` as a Path if a file may be written there under a temporary name and
    renamed: a name that is not empty, not an existing folder, device, pipe or socket,
    in an existing folder that takes a new file (``make_parents``: or in folders still
    to be made, below the nearest existing one); else ValueError."""
    if path is None or str(path).strip() == "":
        raise ValueError(f"{option} {str(path)!r}: an empty file name")
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{option} {path}: is a folder (give a file name in it)")
    if p.exists() and not p.is_file():
        raise ValueError(f"{option} {path}: not a regular file (a device, pipe or "
                         f"socket): give a file name")
    q = p.parent
    while make_parents and not q.exists():
        q = q.parent
    if not q.is_dir():
        raise ValueError(f"{option} {path}: {q}: is a file, not a folder" if q.exists()
                         else f"{option} {path}: no folder {q}")
    _probe(option, path, q)
    return p


def check_output_folder(option: str, path) -> Path:
    """``path`` as a Path if it is (or can be made as) a folder that takes new files:
    ValueError for an empty name, an existing file, a parent that is a file, or a
    folder that refuses a new file. The folder itself is not made here."""
    if path is None or str(path).strip() == "":
        raise ValueError(f"{option} {str(path)!r}: an empty folder name")
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"{option} {path}: exists and is not a directory")
    q = p
    while not q.exists():  # the nearest ancestor that exists must be a writable folder
        q = q.parent
    if not q.is_dir():
        raise ValueError(f"{option} {path}: {q}: is a file, not a folder")
    _probe(option, path, q)
    return p


def discard(path) -> None:
    """Remove the temporary file ``path`` if it is there. (``unlink(missing_ok=True)``
    raises on a read-only file system, where the file could not have been made: that
    error would hide the one that stopped the write.)"""
    if os.path.lexists(path):
        os.unlink(path)


def fsync_file(path) -> None:
    """Flush the file ``path`` (its data and size) to the disk (``fsync``)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_folder(path) -> None:
    """Flush the folder ``path``'s entries (a rename, a new or removed name) to the disk.
    Where a folder cannot be opened or synced (some file systems, another OS) nothing is
    done: the rename itself is still atomic."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as e:
        if e.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def durable_replace(tmp, final) -> None:
    """``os.replace(tmp, final)`` that survives a crash of the machine, not only of the
    process: ``tmp``'s contents are synced to the disk before the rename and the folder
    after it, so that a power loss leaves the old ``final`` or the whole new one (never a
    new name on unwritten data). Every write-then-rename of hopperjam goes through here."""
    fsync_file(tmp)
    os.replace(tmp, final)
    fsync_folder(os.path.dirname(os.path.abspath(os.fspath(final))))


def replace_atomic(tmp: Path, final: Path) -> None:
    """:func:`durable_replace` of ``tmp`` over ``final``, refused (ValueError, ``tmp``
    removed) where ``final`` exists and is not a regular file: a rename would put a file
    in place of a folder's name, a device node or a pipe."""
    final = Path(final)
    if final.exists() and not final.is_file():
        discard(tmp)
        raise ValueError(f"{final}: not a regular file: not replaced")
    durable_replace(tmp, final)


def save_atomic(final, write) -> Path:
    """``write(tmp)`` (a function that writes a file at the path it is given) into a
    temporary name beside ``final`` with its suffix, then renamed over ``final``
    (:func:`replace_atomic`); a failed write leaves ``final`` as it was and no temporary
    file, and its OSError names ``final`` (:func:`naming`). Returns ``final``."""
    final = Path(final)
    tmp = final.with_name(f".{final.stem}.tmp-{os.getpid()}{final.suffix}")
    try:
        with naming(final):
            write(tmp)
        replace_atomic(tmp, final)
    finally:
        discard(tmp)
    return final


def write_atomic(path, text: str) -> None:
    """``text`` into ``path`` through a temporary file beside it, renamed over it (never
    over a folder, a device or a pipe: ValueError, nothing left behind)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with naming(path):
            tmp.write_text(text)
        replace_atomic(tmp, path)
    finally:
        discard(tmp)
