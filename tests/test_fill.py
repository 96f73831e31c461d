import numba
import numpy as np
import pytest

from hopperjam.engines.cpu import ContactParams
from hopperjam.fill import (dilute_lattice, fill, initial_state, measure_fill_height,
                            n_grains_for_height)
from hopperjam.geometry import GeometryError, Hopper
from hopperjam.state import GRAIN, PLUG, WALL

# soft, fast contacts for tests (dt within the engine's bound for kn = 1e5)
FAST = ContactParams(kn=1.0e5, dt=2.5e-4)


@pytest.fixture
def one_thread():
    """A single numba thread: far faster on a small or shared machine, and the
    trajectory depends only on the engine's ``threads`` (the pair partition)."""
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(old)


def overlaps(st):
    """Largest overlap between any two particles (not both frozen), brute force."""
    dx = st.x[:, None] - st.x[None, :]
    dz = st.z[:, None] - st.z[None, :]
    ov = st.radius[:, None] + st.radius[None, :] - np.hypot(dx, dz)
    frozen = st.kind != GRAIN
    ov[frozen[:, None] & frozen[None, :]] = -np.inf
    np.fill_diagonal(ov, -np.inf)
    return float(ov.max())


def test_dilute_lattice_no_overlap_inside_walls():
    h = Hopper(width=20, wall_height=20, D=3)
    st, ext = initial_state(h, 311, seed=3)
    g = st.kind == GRAIN
    assert np.count_nonzero(g) == 311
    assert overlaps(st) < 0
    assert np.all(st.x[g] - st.radius[g] >= 0) and np.all(st.x[g] + st.radius[g] <= 20)
    assert np.all(st.z[g] - st.radius[g] > 0.425)
    assert np.all((st.diameter[g] >= 0.85) & (st.diameter[g] <= 1.15))
    # the lattice reaches above the wall top: the box and the temporary walls follow
    top = np.max(st.z[g] + st.radius[g])
    assert top > 20 and st.box[3] > top
    ext_idx = st.index_of(ext)
    assert np.all(st.kind[ext_idx] == WALL) and st.z[ext_idx].max() >= top
    # same seed, same packing
    st2, _ = initial_state(h, 311, seed=3)
    assert np.array_equal(st.x, st2.x) and np.array_equal(st.radius, st2.radius)


def test_fill_settles_small_hopper(one_thread):
    h = Hopper(width=20, wall_height=20, D=3, n_orifices=1)
    seen = []
    r = fill(h, 15, params=FAST, seed=1, ke_threshold=1e-5, t_max=40, check_every=1000,
             threads=1, hold=2, progress=lambda t, k: seen.append((t, k)))
    st = r.state
    assert r.settled and r.ke_per_grain < 1e-5
    assert st.kinetic_energy() / r.n_grains == pytest.approx(r.ke_per_grain)
    assert seen[-2][1] < 1e-5 and seen[-1][1] == r.ke_per_grain and seen[-1][0] == pytest.approx(r.time)
    assert r.n_grains == n_grains_for_height(h, 15) == st.n_grains
    assert 280 < r.n_grains < 340
    assert overlaps(st) < 1e-3
    assert abs(r.fill_height - 15) < 2.0
    assert r.fill_height == pytest.approx(measure_fill_height(st, 20, base=0.425))
    # the temporary wall extensions are gone: the hopper is that of build_walls
    assert st.box == h.box
    nh = st.meta["n_hopper_particles"]
    assert np.array_equal(np.sort(st.pid), np.arange(nh + r.n_grains))
    assert np.all(st.kind[st.pid < nh] != GRAIN) and np.all(st.kind[st.pid >= nh] == GRAIN)
    plugs = st.index_of(np.asarray(st.meta["plugs"][0]))
    assert np.all(st.kind[plugs] == PLUG)
    # the returned engine continues the run
    r.engine.run(200)
    assert st.kinetic_energy() / r.n_grains < 1e-3


def test_fill_height_must_fit():
    h = Hopper(width=20, wall_height=20, D=3)
    with pytest.raises(GeometryError, match=r"^fill\.height = 19"):
        fill(h, 19)
    with pytest.raises(GeometryError, match=r"^fill\.height = -1"):
        fill(h, -1)
    with pytest.raises(ValueError, match=r"^fill\.hold = 0"):
        fill(h, 5, hold=0)
    with pytest.raises(GeometryError, match=r"^hopper\.D"):
        fill(Hopper(width=20, wall_height=20, D=-2), 5)


def test_measure_fill_height_lattice():
    # a square lattice of full rows (17 per row): the half-bulk crossing is near its top
    h = Hopper(width=20, wall_height=30, D=3)
    rng = np.random.default_rng(0)
    x, z, d = dilute_lattice(h, 17 * 12, rng, dilute_spacing=1.0)
    from hopperjam.state import State
    st = State.from_arrays(x, z, d, np.zeros(x.size, np.int8), density=1.0)
    top = z.max() + 0.575
    assert abs(measure_fill_height(st, 20.0) - top) < 1.0


SMALL = dict(params=FAST, seed=1, ke_threshold=1e-5, t_max=40, check_every=1000, threads=1,
             hold=2)


def _by_pid(st):
    o = np.argsort(st.pid)
    return {k: getattr(st, k)[o] for k in ("x", "z", "vx", "vz", "omega", "radius", "kind")}


@pytest.fixture(scope="module")
def small_fill():
    """The fill of test_fill_settles_small_hopper, uninterrupted (one thread)."""
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    h = Hopper(width=20, wall_height=20, D=3, n_orifices=1)
    checks = []
    r = fill(h, 15, progress=lambda t, k: checks.append(t), **SMALL)
    numba.set_num_threads(old)
    return h, r, checks


@pytest.mark.parametrize("at", ["mid", "last"])
def test_an_interrupted_fill_continues_from_its_partial_file_bit_for_bit(
        small_fill, tmp_path, one_thread, at):
    """A SIGINT during the fill (at its 5th check, or at the check where it settles): the
    fill stops at that check, writes its partial file (no periodic one was due) and
    raises KeyboardInterrupt; called again with the same file it ends with the very
    state, time and KE of the uninterrupted fill, and its wall time adds both calls'."""
    import os
    import signal
    import time

    from hopperjam.checkpoint import blob_summary

    h, ref, checks = small_fill
    k = 5 if at == "mid" else len(checks)
    part = tmp_path / "fill.partial.npz"
    seen = []

    def interrupt_at_k(t, ke):
        seen.append(t)
        if len(seen) == k:
            os.kill(os.getpid(), signal.SIGINT)

    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            fill(h, 15, progress=interrupt_at_k, partial=part, partial_every_s=1e9, **SMALL)
    finally:
        signal.signal(signal.SIGINT, old)
    assert len(seen) == k
    summary = blob_summary(part.read_bytes())
    assert summary["step"] == k * SMALL["check_every"]
    assert summary["extra"]["partial_fill"]["done"] == (at == "last")
    before = summary["extra"]["partial_fill"]["wall_s"]  # the first call's, to the signal
    assert before > 0
    t0 = time.monotonic()
    r = fill(h, 15, partial=part, **SMALL)
    # the fill's wall time counts both calls: the first call's and all of this one's
    assert before < r.wall_s <= before + (time.monotonic() - t0)
    assert (r.settled, r.time, r.ke_per_grain, r.n_grains) == (
        ref.settled, ref.time, ref.ke_per_grain, ref.n_grains)
    a, b = _by_pid(r.state), _by_pid(ref.state)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert r.state.box == ref.state.box and r.state.step == ref.state.step


def test_an_external_stop_stops_the_fill_as_a_signal_does(small_fill, tmp_path, one_thread):
    """This thread's external stop (stopsignals.set_external_stop: another MPI rank's
    signal, World.stop_asked; a Dask task's stop event) True at the 3rd check: the fill
    stops there, writes its partial file and raises KeyboardInterrupt, with no signal of
    its own; continued, it is the uninterrupted fill."""
    from hopperjam.checkpoint import blob_summary
    from hopperjam.stopsignals import set_external_stop

    h, ref, _ = small_fill
    part = tmp_path / "fill.partial.npz"
    asked = []

    def third():
        asked.append(1)
        return len(asked) >= 3

    prev = set_external_stop(third)
    try:
        with pytest.raises(KeyboardInterrupt):
            fill(h, 15, partial=part, partial_every_s=1e9, **SMALL)
    finally:
        set_external_stop(prev)
    assert len(asked) == 3
    assert blob_summary(part.read_bytes())["step"] == 3 * SMALL["check_every"]
    r = fill(h, 15, partial=part, **SMALL)
    assert (r.settled, r.time, r.ke_per_grain) == (ref.settled, ref.time, ref.ke_per_grain)
    a, b = _by_pid(r.state), _by_pid(ref.state)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_a_partial_fill_of_other_settings_is_refused(small_fill, tmp_path, one_thread):
    h, _, _ = small_fill
    part = tmp_path / "fill.partial.npz"
    # written after every check (partial_every_s = 0), stopped early by t_max
    short = dict(SMALL, t_max=0.5)
    fill(h, 15, partial=part, partial_every_s=0.0, **short)
    assert part.is_file()
    with pytest.raises(ValueError, match=r"fill.seed = 1 there, 2 now\); delete it"):
        fill(h, 15, partial=part, **dict(short, seed=2))
    # check_partial (a command's check before it starts) says the same from the header
    from hopperjam.fill import check_partial

    full = dict(params=ContactParams(), seed=1, convention="disc", density=None,
                ke_threshold=1e-8, t_max=200.0, packing_fraction=0.82, dilute_spacing=1.25,
                check_every=2000, hold=1)
    full.update(short)
    check_partial(part, h, 15, **full)  # the fill's own settings: accepted
    with pytest.raises(ValueError, match=r"fill.seed = 1 there, 2 now\); delete it"):
        check_partial(part, h, 15, **dict(full, seed=2))
    with pytest.raises(ValueError, match=r"fill.height = 15.0 there, 14.0 now"):
        check_partial(part, h, 14, **full)
    part.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="not a readable partial fill"):
        fill(h, 15, partial=part, **short)
    with pytest.raises(ValueError, match="not a readable partial fill"):
        check_partial(part, h, 15, **full)


def test_a_pile_at_rest_before_it_has_fallen_is_not_settled(small_fill, one_thread):
    """The grains start at rest, so with checks every step (or a tiny dt) the first
    check's KE is below any threshold: the fill was "settled" after one step, at 0.000
    tau, 2.2 times its target height. The pile now counts as settled only after the
    highest grain's free-fall time to the target height, sqrt(2 (z_top - H)); an
    ordinary fill, whose KE is above the threshold all through the fall, is unchanged."""
    h, ref, _ = small_fill
    r = fill(h, 15, **dict(SMALL, check_every=1, hold=1, t_max=0.01))
    assert not r.settled and r.time == pytest.approx(0.01, abs=1e-4)
    t_fall = r.state.meta["fill"]["t_fall"]
    assert 1.0 < t_fall < 12.0 and ref.settled and ref.time > t_fall
