"""Linux /proc helpers for the tests that follow child processes (mpiexec's ranks, a
study's pool workers): who is below whom, and who is still alive."""

from pathlib import Path


def _stat_fields(pid) -> list[str]:
    """The fields of /proc/PID/stat after the command name (state, ppid, ...)."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def parents() -> dict[int, int]:
    """{pid: parent pid} of every process now in /proc (those that end while read are
    left out)."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                out[int(d.name)] = int(_stat_fields(d.name)[1])
            except (OSError, IndexError, ValueError):
                pass
    return out


def children(pid: int) -> list[int]:
    """The pids whose parent is ``pid``."""
    return [q for q, pp in parents().items() if pp == pid]


def descendants(pid: int) -> list[int]:
    """Every live pid below ``pid`` (children, their children, ...), nearest first."""
    table = parents()
    out, todo = [], [pid]
    while todo:
        p = todo.pop(0)
        for q, pp in table.items():
            if pp == p and q not in out:
                out.append(q)
                todo.append(q)
    return out


def environ(pid: int) -> list[bytes]:
    """The ``NAME=value`` entries of a process's environment ([] if it has ended)."""
    try:
        return Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return []


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        return _stat_fields(pid)[0] != "Z"
    except (OSError, IndexError):
        return False
