"""Checks of the output paths a user names (``--out FILE``, ``--plot``, ``--movie``,
``--store``), made before any work: every output is written under a temporary name
beside its final one and renamed over it, so a path that is a folder, a device such as
/dev/null, a pipe, or in a folder that takes no new file must be refused first (a rename
replaces a device node; a temporary file in a read-only folder fails only at the end).

Each check raises ValueError with one line that names the option and the path.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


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


def replace_atomic(tmp: Path, final: Path) -> None:
    """``os.replace(tmp, final)``, refused (ValueError, ``tmp`` removed) where ``final``
    exists and is not a regular file: a rename would put a file in place of a folder's
    name, a device node or a pipe."""
    final = Path(final)
    if final.exists() and not final.is_file():
        Path(tmp).unlink(missing_ok=True)
        raise ValueError(f"{final}: not a regular file: not replaced")
    os.replace(tmp, final)


def write_atomic(path, text: str) -> None:
    """``text`` into ``path`` through a temporary file beside it, renamed over it (never
    over a folder, a device or a pipe: ValueError, nothing left behind)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text)
        replace_atomic(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
