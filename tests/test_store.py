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
