"""GSD trajectories: what is written reads back, and OVITO (when installed) opens it."""
import gsd.hoomd
import numpy as np
import pytest

from hopperjam.io.gsd_writer import TYPES, GSDWriter, read_frames, write_frame
from hopperjam.state import GRAIN, PLUG, WALL, State


def _state(n=40, seed=1):
    rng = np.random.default_rng(seed)
    kind = np.full(n, GRAIN, np.int8)
    kind[-6:-2] = WALL
    kind[-2:] = PLUG
    st = State.from_arrays(rng.uniform(0.0, 20.0, n), rng.uniform(-3.0, 12.0, n),
                           rng.uniform(0.85, 1.15, n), kind, density=1.27,
                           vx=rng.normal(size=n), vz=rng.normal(size=n), omega=rng.normal(size=n),
                           pid=rng.permutation(n) + 100, box=(-4.0, 24.0, -10.0, 15.0))
    st.step, st.time = 1234, 1234 * 2.5e-5
    return st


def test_write_read_roundtrip(tmp_path):
    st = _state()
    path = tmp_path / "t.gsd"
    with GSDWriter(path) as w:
        w.write(st)
        st2 = st.copy()
        st2.x += 0.5
        st2.step += 10
        w.write(st2)
    frames = read_frames(path)
    assert len(frames) == 2
    order = np.argsort(st.pid)
    f = frames[0]
    assert f["step"] == 1234 and f["time"] == pytest.approx(st.time)
    assert f["box"] == pytest.approx(st.box)
    np.testing.assert_array_equal(f["pid"], st.pid[order])
    np.testing.assert_allclose(f["x"], st.x[order], rtol=0, atol=1e-5)
    np.testing.assert_allclose(f["z"], st.z[order], rtol=0, atol=1e-5)
    np.testing.assert_allclose(f["diameter"], st.diameter[order], rtol=1e-6)
    np.testing.assert_allclose(f["vx"], st.vx[order], rtol=1e-6)
    np.testing.assert_allclose(f["omega"], st.omega[order], rtol=1e-6)
    np.testing.assert_array_equal(f["kind"], st.kind[order])
    assert f["types"] == ["grain", "wall", "plug"] == TYPES
    assert frames[1]["step"] == 1244
    np.testing.assert_allclose(frames[1]["x"], st.x[order] + 0.5, atol=1e-5)


def test_raw_gsd_layout(tmp_path):
    """The HOOMD conventions OVITO relies on: 2D box, positions centred on the origin."""
    st = _state()
    path = tmp_path / "t.gsd"
    write_frame(path, st)
    with gsd.hoomd.open(str(path), "r") as traj:
        assert len(traj) == 1
        fr = traj[0]
    assert fr.configuration.dimensions == 2
    np.testing.assert_allclose(fr.configuration.box, [28.0, 25.0, 0, 0, 0, 0])
    pos = fr.particles.position
    assert pos.dtype == np.float32 and pos.shape == (st.n, 3)
    assert np.all(pos[:, 2] == 0)
    assert np.all(np.abs(pos[:, 0]) <= 14.0) and np.all(np.abs(pos[:, 1]) <= 12.5)
    np.testing.assert_allclose(fr.log["hopperjam/origin"], [10.0, 2.5])
    order = np.argsort(st.pid)
    np.testing.assert_allclose(pos[:, 0], (st.x[order] - 10.0).astype(np.float32))
    np.testing.assert_allclose(pos[:, 1], (st.z[order] - 2.5).astype(np.float32))
    assert list(fr.particles.types) == ["grain", "wall", "plug"]
    assert not list(tmp_path.glob("*.tmp*"))


def test_closed_writer_refuses(tmp_path):
    w = GSDWriter(tmp_path / "t.gsd")
    w.close()
    with pytest.raises(ValueError):
        w.write(_state())


def test_ovito_opens_it(tmp_path):
    ovito_io = pytest.importorskip("ovito.io", reason="ovito (pip install ovito) not importable")
    st = _state()
    path = tmp_path / "t.gsd"
    write_frame(path, st)
    data = ovito_io.import_file(str(path)).compute(0)
    assert data.particles.count == st.n
    order = np.argsort(st.pid)
    pos = np.asarray(data.particles.positions)
    np.testing.assert_allclose(pos[:, 0], st.x[order] - 10.0, atol=1e-5)
    np.testing.assert_allclose(pos[:, 1], st.z[order] - 2.5, atol=1e-5)
    names = [t.name for t in data.particles.particle_types.types]
    assert names == ["grain", "wall", "plug"]
    np.testing.assert_array_equal(np.asarray(data.particles.particle_types), st.kind[order])
    np.testing.assert_allclose(np.asarray(data.particles["Radius"]), st.radius[order], rtol=1e-6)
