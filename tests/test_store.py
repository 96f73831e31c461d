"""The results database's readers (hopperjam.store.connect_read, Store(read_only=True)):
they read beside a writer, cannot write, create nothing, and leave no -wal / -shm files
behind (a read-only SQLite URI leaves both once the writer has closed)."""
import os
import sqlite3

import pytest

from hopperjam import store as store_mod
from hopperjam.store import Store, connect_read


def leftovers(path):
    return sorted(p.name for p in path.parent.iterdir() if p.name != path.name)


def written(path, n=2):
    with Store(path) as st:
        rid = st.new_run("point", "", 7, "test")
        st.commit(rid, events=[(0, k, "jam", 1.0 + k) for k in range(n)])
    return rid


def test_a_reader_reads_cannot_write_and_leaves_no_wal_files(tmp_path):
    path = tmp_path / "r.sqlite"
    rid = written(path)
    assert leftovers(path) == []
    with Store(path, read_only=True) as st:
        assert st.run_info(rid)["seed"] == 7
        assert [e[1:3] for e in st.events(rid)] == [(0, "jam"), (1, "jam")]
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            st.new_run("other", "", 1, "test")
    assert leftovers(path) == []
    with Store(path, read_only=True) as st:  # the refused write changed nothing
        assert st.find_run("other") is None


def test_a_reader_beside_the_writer(tmp_path):
    path = tmp_path / "r.sqlite"
    rid = written(path)
    w = Store(path)
    w.commit(rid, events=[(1, 0, "unjam", 5.0)])
    con = connect_read(path)  # sees what the writer has committed, while it is open
    assert con.execute("SELECT COUNT(*) FROM events").fetchone()[0] == 3
    con.close()
    w.commit(rid, events=[(1, 1, "unjam", 6.0)])  # the writer goes on after the reader
    assert len(w.events(rid)) == 4
    w.close()
    assert leftovers(path) == []


def test_a_missing_file_is_an_error_and_is_not_created(tmp_path):
    path = tmp_path / "none.sqlite"
    with pytest.raises(sqlite3.OperationalError):
        connect_read(path)
    assert not path.exists() and list(tmp_path.iterdir()) == []


def test_an_odd_name_and_a_read_only_folder(tmp_path, monkeypatch):
    path = tmp_path / "a b#1?x%20.sqlite"  # URI characters stay part of the name
    rid = written(path, n=3)
    con = connect_read(path)
    assert con.execute("SELECT COUNT(*) FROM events").fetchone()[0] == 3
    con.close()
    assert leftovers(path) == []
    # where the folder is not writable the reader falls back to SQLite's read-only mode
    monkeypatch.setattr(store_mod.os, "access", lambda p, mode: mode != os.W_OK)
    with Store(path, read_only=True) as st:
        assert st.run_info(rid)["seed"] == 7
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            st.set_status(rid, "done")


def test_a_reader_on_a_full_disk(tmp_path):
    """Where the disk has no room for SQLite's shared-memory file (a reader in WAL mode
    needs 32 KiB), a database with no pending write-ahead log is read as immutable
    (exact: every commit is in the main file); one whose log holds commits is an
    ENOSPC OSError naming the file (it was "not a results database (disk I/O error)")."""
    import errno
    import sqlite3

    from hopperjam.store import Store, _read_without_shm

    db = tmp_path / "r.sqlite"
    s = Store(db)
    rid = s.new_run("x", "", 0, "v")
    s.commit(rid, exits=[(0, 0, 1.0)] * 5)
    s.close()  # the last connection: the log is checkpointed and removed
    con = _read_without_shm(db.absolute(), 5.0, full=True)
    assert con.execute("SELECT COUNT(*) FROM exits").fetchone() == (5,)
    with pytest.raises(sqlite3.OperationalError):  # it reads only
        con.execute("DELETE FROM exits")
    con.close()
    w = Store(db)  # a writer that stays open: its commit is in the log
    w.commit(rid, exits=[(0, 0, 2.0)])
    assert (tmp_path / "r.sqlite-wal").stat().st_size > 0
    with pytest.raises(OSError) as e:
        _read_without_shm(db.absolute(), 5.0, full=True)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(db.absolute())
    w.close()


def test_a_full_database_write_is_an_enospc_naming_the_file(tmp_path):
    import errno

    from hopperjam.store import Store

    s = Store(tmp_path / "r.sqlite")
    rid = s.new_run("x", "", 0, "v")
    s.commit(rid, exits=[(0, 0, 1.0)] * 3)
    s.db.execute("PRAGMA max_page_count = %d" % s.db.execute("PRAGMA page_count").fetchone()[0])
    with pytest.raises(OSError) as e:
        s.commit(rid, exits=[(0, 0, 2.0)] * 5000)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(tmp_path / "r.sqlite")
    assert "database or disk is full: this write was not stored" in str(e.value)
    assert len(s.exits(rid)) == 3  # rolled back, the rows before kept
    s.close()


def test_a_database_in_a_read_only_folder_is_read(tmp_path, monkeypatch, capsys):
    """Where the folder (a read-only mount, another user's) takes no -shm file, SQLite's
    mode=ro open of a WAL database fails ('unable to open database file'); the reader
    then reads it as immutable (no pending log), so show, analyze and study status work
    there (they said 'not a results database', and study status 'not started')."""
    from hopperjam import cli

    db = tmp_path / "r.sqlite"
    s = Store(db)
    rid = s.new_run("validate-avalanches D=3", "", 0, "v")
    s.commit(rid, avalanches=[dict(idx=0, size=7, size_per_orifice=[7], unjams_per_orifice=[0],
                                   start_time=0.0, end_time=1.0, duration=1.0, steps=10)])
    s.close()
    real = sqlite3.connect

    class NoShm:  # what mode=ro gives in a folder it cannot write
        def execute(self, *a):
            raise sqlite3.OperationalError("unable to open database file")

        def close(self):
            pass

    monkeypatch.setattr(os, "access", lambda p, mode: False)
    monkeypatch.setattr(sqlite3, "connect",
                        lambda name, **k: real(name, **k) if "immutable=1" in name else NoShm())
    assert cli.main(["show", str(db)]) == 0
    out = capsys.readouterr().out
    assert "1 run" in out and "7.0" in out.splitlines()[-1]


def test_a_write_to_a_read_only_database_is_one_oserror(tmp_path):
    """SQLite's 'attempt to write a readonly database' (a read-only file in a writable
    folder, another user's): an EACCES OSError naming the file, nothing changed (it was
    a traceback from run --resume, profile and validate --store)."""
    import errno

    s = Store(tmp_path / "r.sqlite")
    rid = s.new_run("x", "", 0, "v")
    s.db.execute("PRAGMA query_only = ON")
    with pytest.raises(OSError) as e:
        s.set_status(rid, "done")
    assert e.value.errno == errno.EACCES and e.value.filename == str(tmp_path / "r.sqlite")
    assert "cannot be written" in str(e.value)
    assert s.run_info(rid)["status"] == "running"
    s.close()
