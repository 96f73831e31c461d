import os
import warnings

import numba
import numpy as np
import pytest

from hopperjam.checkpoint import load_checkpoint, save_checkpoint
from hopperjam.engines.cpu import ContactParams, Engine
from hopperjam.fill import initial_state
from hopperjam.geometry import Hopper
from hopperjam.state import PER_PARTICLE

PRM = ContactParams(kn=1.0e5, dt=2.5e-4)


@pytest.fixture(scope="module")
def falling():
    """~80 grains dropped into a small hopper, with random initial velocities, run
    until many are in contact and the pile is still moving."""
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    h = Hopper(width=10, wall_height=12, D=2.0)
    st, _ = initial_state(h, 80, seed=5)
    rng = np.random.default_rng(1)
    g = st.mobile
    st.vx[g] = rng.normal(0, 0.5, g.sum())
    st.vz[g] = rng.normal(0, 0.5, g.sum())
    eng = Engine(st, PRM, threads=3)
    eng.run(18000)  # 4.5 tau: most grains have landed, the pile still moves
    yield eng
    numba.set_num_threads(old)


def snapshot(eng):
    st, c = eng.state, eng.contacts
    out = {k: getattr(st, k).copy() for k in PER_PARTICLE}
    m = c.npairs
    out.update(pi=c.pi[:m].copy(), pj=c.pj[:m].copy(), sx=c.sx[:m].copy(), sz=c.sz[:m].copy(),
               x0=c.x0.copy(), z0=c.z0.copy())
    out["scalars"] = (st.step, st.time, st.box, c.npairs, c.builds, eng.rebuilds)
    return out


def assert_identical(a, b, exact_time=True):
    assert a.keys() == b.keys()
    for k in a:
        if k == "scalars":
            if exact_time:
                assert a[k] == b[k]
            else:
                assert a[k][0] == b[k][0] and a[k][2:] == b[k][2:]
                assert a[k][1] == pytest.approx(b[k][1], rel=1e-14)
        else:
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k


def test_restart_bit_identical(falling, tmp_path):
    eng = falling
    assert eng.contacts.touching_count() > 10  # contacts with shear history
    path = tmp_path / "ck.npz"
    rng = np.random.default_rng(42)
    rng.random(7)
    save_checkpoint(path, eng, rng=rng, extra={"avalanches": [1, 2], "note": "x"})
    assert os.listdir(tmp_path) == ["ck.npz"]  # no temporary file left
    b0 = eng.rebuilds
    M = 3000
    eng.run(M)
    assert eng.rebuilds > b0  # the neighbour list was rebuilt in between
    ref = snapshot(eng)
    expect = rng.random(5)

    eng2, rng2, extra = load_checkpoint(path)
    assert eng2.threads == 3
    assert extra == {"avalanches": [1, 2], "note": "x"}
    assert np.array_equal(rng2.random(5), expect)
    assert eng2.params == PRM
    assert eng2.state.meta == eng.state.meta  # int plug keys survive the JSON
    assert isinstance(next(iter(eng2.state.meta["plugs"])), int)
    eng2.run(M)
    assert_identical(snapshot(eng2), ref)

    # the restart of the restart, in two pieces, is identical too -- except
    # state.time, which the engine accumulates as a float sum of k*dt per
    # run()/rebuild chunk, so a run split in two pieces differs by round-off
    eng3, rng3, _ = load_checkpoint(path)
    eng3.run(1000)
    save_checkpoint(path, eng3, rng=None)
    eng4, rng4, extra4 = load_checkpoint(path)
    assert rng4 is None and extra4 == {}
    eng4.run(M - 1000)
    assert_identical(snapshot(eng4), ref, exact_time=False)


def test_restart_after_state_changed(falling, tmp_path):
    # a checkpoint taken right after state_changed() must redo the setup force call
    eng = falling
    st = eng.state
    st.vx[st.mobile] *= 0.5
    eng.state_changed()
    save_checkpoint(tmp_path / "a.npz", eng)
    eng.run(500)
    ref = snapshot(eng)
    eng2, _, _ = load_checkpoint(tmp_path / "a.npz")
    eng2.run(500)
    assert_identical(snapshot(eng2), ref)


def test_thread_mismatch_warns(falling, tmp_path):
    save_checkpoint(tmp_path / "b.npz", falling)
    with pytest.warns(RuntimeWarning, match="threads"):
        eng, _, _ = load_checkpoint(tmp_path / "b.npz", threads=1)
    assert eng.threads == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_checkpoint(tmp_path / "b.npz", threads=3)


def test_not_a_checkpoint(tmp_path):
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not a hopperjam checkpoint"):
        load_checkpoint(tmp_path / "x.npz")
