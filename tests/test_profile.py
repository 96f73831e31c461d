"""Flow sampling and profiles (hopperjam.measure.sampler / profile): the accumulator
maths against numpy on synthetic samples, the sampler's gating (flowing samples only,
grains moved by the protocol left out), checkpoints, the CSV format, plots."""
import json
import math

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from hopperjam.measure.profile import CSV_COLUMNS, FlowProfile, profile_report
from hopperjam.measure.sampler import (QUANTITIES, FlowSampler, ProfileAccumulator,
                                       bin_sums)
from hopperjam.protocol.discharge import DischargeState
from hopperjam.state import GRAIN, WALL, State


def synthetic(rng, n_samples=60, m=200, width=9.0):
    """Samples of m grains at random x in [-width, width] with velocities and stresses
    whose means and spreads depend on x."""
    out = []
    for _ in range(n_samples):
        dx = rng.uniform(-width, width, m)
        cx = np.sign(dx) * 0.3 * np.exp(-np.abs(dx) / 3) + rng.normal(0, 0.1, m)
        cz = -2.0 * np.exp(-np.abs(dx) / 2) + rng.normal(0, 0.2 + 0.02 * np.abs(dx), m)
        sx = -20 + rng.normal(0, 5, m)
        sz = -40 + rng.normal(0, 8 / (1 + np.abs(dx)), m)
        out.append((dx, cx, cz, sx, sz))
    return out


def direct(samples, bw, n_bins):
    """v, u, T per bin straight from pooled values with numpy mean / var."""
    pooled = [[[] for _ in range(5)] for _ in range(n_bins)]
    for dx, cx, cz, sx, sz in samples:
        k = np.floor(np.abs(dx) / bw + 0.5).astype(int)
        for b in range(n_bins):
            s = k == b
            for q, a in enumerate((np.where(dx < 0, -cx, cx), cz, sx, sz, dx)):
                pooled[b][q].append(a[s])
    v, u, T = [], [], []
    for b in range(n_bins):
        cx, cz, sx, sz = (np.concatenate(pooled[b][q]) for q in range(4))
        v.append(np.hypot(np.mean(cx), np.mean(cz)))
        u.append(np.sqrt(np.var(cx) + np.var(cz)))
        T.append(np.sqrt(np.var(sx) + np.var(sz)))
    return np.array(v), np.array(u), np.array(T)


SETTINGS = dict(D=4.0, band_center=4.0, band_height=3.0, bin_width=1.5, x_max=7.5)


def test_accumulator_matches_numpy():
    rng = np.random.default_rng(1)
    samples = synthetic(rng)
    bw, nb = 1.5, 6  # bins centred at 0, 1.5, ..., 7.5; grains beyond are ignored
    dt = 0.0025
    acc = ProfileAccumulator(nb, block_time=10 * dt)
    for s in samples:
        acc.add(bin_sums(*s, bw, nb), dt)
    assert len(acc.blocks) == 6 and acc.current_samples == 0
    assert acc.flowing_time == pytest.approx(60 * dt, rel=1e-12)
    p = FlowProfile(4.0, 3.0, 1.5).compute(acc, SETTINGS)
    v, u, T = direct(samples, bw, nb)
    np.testing.assert_allclose(p.x, bw * np.arange(nb))
    np.testing.assert_allclose(p.v, v, rtol=1e-10)
    np.testing.assert_allclose(p.u, u, rtol=1e-10)
    np.testing.assert_allclose(p.T, T, rtol=1e-10)
    # error bars: standard error of the 6 block values
    blocks = [samples[10 * k:10 * (k + 1)] for k in range(6)]
    per = np.array([direct(b, bw, nb) for b in blocks])  # (6, 3, nb)
    for q, err in enumerate((p.v_err, p.u_err, p.T_err)):
        np.testing.assert_allclose(err, per[:, q].std(axis=0, ddof=1) / np.sqrt(6), rtol=1e-9)
    assert p.flowing_time == pytest.approx(0.15) and p.n_blocks == 6
    # the folded mean of c_x is what v needs: c_x is odd in dx, so v > |<c_z>| near 0
    assert p.v[1] > np.abs(np.mean(np.concatenate([s[2][np.abs(s[0] - 1.5) < 0.75]
                                                   for s in samples])))


def test_bin_sums_counts_and_folding():
    dx = np.array([-0.2, 0.4, 0.6, -1.4, 2.49, 2.51, -9.0])
    cx = np.array([1.0, 1.0, 1.0, 2.0, 0.0, 0.0, 5.0])
    z = np.zeros(7)
    s = bin_sums(dx, cx, z, z, z, 1.0, 3)
    np.testing.assert_array_equal(s[0], [2, 2, 1])      # 0.6 -> bin 1, 2.51 -> bin 3 (dropped)
    np.testing.assert_array_equal(s[1], [0.0, 1.0 - 2.0, 0.0])  # -0.2 and -1.4 flipped


def test_compute_guards_and_settings():
    p = FlowProfile()
    with pytest.raises(RuntimeError, match="not computed"):
        _ = p.v
    acc = ProfileAccumulator(3, 1.0)
    with pytest.raises(ValueError, match="bin_width = 2 d"):
        FlowProfile(bin_width=2.0).compute(acc, dict(SETTINGS, bin_width=1.0))
    with pytest.raises(TypeError):
        FlowProfile().compute([1, 2, 3])


# ------------------------------------------------------------------ sampler
class FakeEngine:
    """Enough of an Engine for the sampler: a state, no contacts."""

    def __init__(self, state):
        self.state = state
        self._needs_setup = False

    def pair_forces(self):
        e = np.zeros(0)
        return np.zeros(0, np.int32), np.zeros(0, np.int32), e, e, e


class FakeSim:
    def __init__(self, engine):
        self.engine = engine


def make_sampler(**kw):
    # orifice [8, 12], centre 10; grains at x = 10, 11, 13 (bins 0, 1, 3) in the band,
    # one above it, one wall particle
    x = np.array([10.0, 11.0, 13.0, 10.0, 0.0])
    z = np.array([4.0, 4.5, 3.0, 9.0, 4.0])
    st = State.from_arrays(x, z, np.ones(5), [GRAIN, GRAIN, GRAIN, GRAIN, WALL], density=1.0,
                           box=(-5, 25, -5, 20))
    ds = DischargeState.new([[8.0, 12.0]])
    ds.opened = True
    dt = 2.5e-5
    smp = FlowSampler(ds, 0, 100, dt, band_center=4.0, band_height=3.0, bin_width=1.0,
                      x_max=4.0, block_time=1.0, **kw)
    return smp, ds, FakeEngine(st), dt


def advance(eng, dt, vx=(0.0,) * 4, vz=(-1.0,) * 4, period=100):
    """Move the grains by v * dt_s (the velocity is known exactly) and step the clock."""
    st = eng.state
    g = st.kind == GRAIN
    st.x[g] += np.asarray(vx) * period * dt
    st.z[g] += np.asarray(vz) * period * dt
    st.step += period
    st.time = st.step * dt


def test_sampler_velocity_and_gating():
    smp, ds, eng, dt = make_sampler()
    sim = FakeSim(eng)
    smp.act(sim)  # first sample: positions only
    assert smp.acc.n_samples == 0 and not smp.pending
    vz = (-1.0, -0.5, -0.25, -3.0)
    advance(eng, dt, vz=vz)
    smp.act(sim)
    # no exit since the start: held back
    assert smp.acc.n_samples == 0 and len(smp.pending) == 1
    ds.last_exit[0] = eng.state.time  # an exit now: the held sample was inside the flow
    advance(eng, dt, vz=vz)
    smp.act(sim)
    assert smp.acc.n_samples == 1 and len(smp.pending) == 1
    s = smp.acc.total()
    # bins 0, 1, 3 hold one grain each; c_z from the displacement over dt_s = 0.0025 tau
    np.testing.assert_array_equal(s[QUANTITIES.index("n")], [1, 1, 0, 1, 0])
    np.testing.assert_allclose(s[QUANTITIES.index("cz")], [-1.0, -0.5, 0.0, -0.25, 0.0],
                               rtol=1e-9)
    # a jam: the held sample (after the last exit) is dropped
    ds.jammed[0] = True
    advance(eng, dt, vz=vz)
    smp.act(sim)
    assert smp.acc.n_samples == 1 and not smp.pending
    # unjam (an exit), then a restart after an avalanche drops what is held
    ds.jammed[0] = False
    advance(eng, dt, vz=vz)
    smp.act(sim)
    assert len(smp.pending) == 1
    ds.av_start_step = eng.state.step + 100
    advance(eng, dt, vz=vz)
    smp.act(sim)
    assert smp.acc.n_samples == 1 and not smp.pending
    assert smp.flowing_time == pytest.approx(0.0025)


def test_sampler_leaves_out_reinserted_grains():
    smp, ds, eng, dt = make_sampler()
    sim = FakeSim(eng)
    ds.last_exit[0] = 1e9  # flowing throughout
    smp.act(sim)
    advance(eng, dt)
    st = eng.state
    st.z[0] = -6.0  # grain 0 fell out ...
    smp.act(sim)
    advance(eng, dt)
    st.z[0] = 4.2   # ... and was put back (here: into the band, to be sure it is caught)
    smp.act(sim)
    s = smp.acc.total()
    # sample 1: grains 1, 2 (grain 0 below the band); sample 2: grain 0 jumped
    assert s[0].sum() == 4
    assert s[0][0] == 0 and smp.dropped_jumps == 1
    np.testing.assert_allclose(s[QUANTITIES.index("cz")].sum() / s[0].sum(), -1.0, rtol=1e-9)


def test_sampler_instantaneous_velocity():
    smp, ds, eng, dt = make_sampler(velocity="instantaneous")
    sim = FakeSim(eng)
    ds.last_exit[0] = 1e9
    smp.act(sim)
    advance(eng, dt)
    eng.state.vz[:4] = [-7.0, -7.0, -7.0, -7.0]
    smp.act(sim)
    s = smp.acc.total()
    assert s[QUANTITIES.index("cz")].sum() == pytest.approx(-7.0 * 3)


def test_sampler_checkpoint_roundtrip():
    smp, ds, eng, dt = make_sampler()
    sim = FakeSim(eng)
    ds.last_exit[0] = 0.0
    rng = np.random.default_rng(3)
    for k in range(5):
        advance(eng, dt, vx=rng.normal(0, 1, 4), vz=rng.normal(-1, 1, 4))
        smp.act(sim)
        if k == 2:
            ds.last_exit[0] = eng.state.time
    assert smp.acc.n_samples > 0 and smp.pending
    blob = json.dumps(smp.to_json())
    twin = FlowSampler.from_json(json.loads(blob), ds)
    eng2 = FakeEngine(eng.state.copy())
    for k in range(4):
        v = rng.normal(0, 1, 4), rng.normal(-1, 1, 4)
        for e, s in ((eng, smp), (eng2, twin)):
            advance(e, dt, vx=v[0], vz=v[1])
            s.act(FakeSim(e))
        ds.last_exit[0] = eng.state.time
    np.testing.assert_array_equal(smp.acc.total(), twin.acc.total())
    assert smp.acc.n_samples == twin.acc.n_samples
    assert smp.settings() == twin.settings()


# ---------------------------------------------------------------- tables, plots
def computed_profile():
    rng = np.random.default_rng(5)
    acc = ProfileAccumulator(6, block_time=0.025)
    for s in synthetic(rng, n_samples=40):
        acc.add(bin_sums(*s, 1.5, 6), 0.0025)
    return FlowProfile().compute(acc, SETTINGS)


def test_csv_format_and_roundtrip(tmp_path):
    p = computed_profile()
    path = p.to_csv(tmp_path / "profile.csv")
    lines = path.read_text().splitlines()
    comments = [ln for ln in lines if ln.startswith("#")]
    keys = {ln[1:].split("=")[0].strip() for ln in comments}
    assert {"D", "band_center", "band_height", "bin_width", "flowing_time", "n_blocks"} <= keys
    assert all(ln.startswith("# ") and " = " in ln for ln in comments)
    header = lines[len(comments)]
    assert header == "x,n,v,v_err,u,u_err,T,T_err" == ",".join(CSV_COLUMNS)
    assert len(lines) == len(comments) + 1 + 6
    q = FlowProfile.from_csv(path)
    for c in CSV_COLUMNS:
        np.testing.assert_array_equal(getattr(q, c), getattr(p, c))
    assert q.meta["D"] == 4.0 and q.n_blocks == 4
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n1,2\n")
    with pytest.raises(ValueError, match="header"):
        FlowProfile.from_csv(bad)


def test_plot_returns_axes_and_normalises():
    import matplotlib.pyplot as plt

    p = computed_profile()
    ax = p.plot(quantity="u", normalise=True)
    assert isinstance(ax, matplotlib.axes.Axes)
    y = ax.lines[0].get_ydata()
    np.testing.assert_allclose(y, p.u / p.u[0])
    assert y[0] == 1.0
    with pytest.raises(ValueError, match="quantity"):
        p.plot(quantity="w")
    plt.close("all")


def test_report_ratios():
    p = computed_profile()
    text, ok = profile_report([p])
    u, ue, v, ve = (p.at(q, 7.5) for q in ("u", "u_err", "v", "v_err"))
    assert v > 2 * ve  # resolved from 0: the ratio with its standard error
    err = u / v * math.hypot(ue / u, ve / v)
    assert f"u/v at x =  7.5 d: {u / v:.3g} +- {err:.2g}" in text
    assert "x = 10, 20, 45 d not reached" in text
    nv, nu, nT = (p.normalised(q)[-1] for q in "vuT")
    assert nv < nu and nv < nT  # the synthetic profile: v decays fastest (0.025, 1.21, 0.63)
    assert ok is True


def test_flowing_time_target_is_reached_despite_round_off():
    # 8000 samples of 0.0025 tau in blocks of 2 tau sum to 20 - 3e-14 tau, not 20: the
    # target check must allow for that (a profile run once never stopped because of it)
    smp, ds, eng, dt = make_sampler()
    nb = smp.n_bins
    smp.acc = ProfileAccumulator(nb, block_time=2.0)
    for _ in range(8000):
        smp.acc.add(np.zeros((9, nb)), 0.0025)
    assert smp.acc.flowing_time != 20.0  # the round-off this test is about
    assert abs(smp.acc.flowing_time - 20.0) < 1e-9
    assert smp.reached(20.0)
    assert not smp.reached(20.0 + smp.dt_s)


@pytest.mark.parametrize("body, why", [
    ("x,y\n", "header 'x,y' is not 'x,n,v,v_err,u,u_err,T,T_err'"),
    ("x,n,v,v_err,u,u_err,T,T_err\n", "a profile table without rows"),
    ("x,n,v,v_err,u,u_err,T,T_err\n0,1,2\n", "line 8: 3 values, not 8"),
    ("x,n,v,v_err,u,u_err,T,T_err\n0,1,a,0,0,0,0,0\n",
     "line 8: could not convert string to float: 'a'"),
])
def test_profile_table_errors_name_the_file_and_line(tmp_path, body, why):
    """A damaged profile.csv (wrong header, no rows, a short or non-numeric row): a
    ValueError naming the file (and line), which the command line prints as one line."""
    head = "".join(f"# {k} = 1\n" for k in ("D", "band_center", "band_height", "bin_width",
                                             "flowing_time", "n_blocks"))
    p = tmp_path / "profile.csv"
    p.write_text(head + body)
    with pytest.raises(ValueError) as e:
        FlowProfile.from_csv(p)
    assert str(e.value) == f"{p}: {why}"


def test_sampler_stress_sums_are_the_grains_own_stresses_binned():
    """The stress channel with real contacts (a real Engine; the other sampler tests have
    none): each bin's sx, sz, sx2, sz2 are the sums of hopperjam.measure.stress's
    per-grain sigma_xx, sigma_zz (and squares) over the in-band grains whose |x - centre|
    falls in it, whatever the order of the pids (here not the particles' order)."""
    from hopperjam.engines.cpu import ContactParams, Engine
    from hopperjam.measure.stress import grain_stress

    # orifice [8, 12]: a pair pressed along x in bins 0 and 1, a pair pressed along z in
    # bin 3, a lone grain left of the centre (bin 3, mirrored), one above the band, a wall
    x = np.array([10.0, 10.95, 13.0, 13.0, 7.05, 10.0, 0.0])
    z = np.array([4.0, 4.0, 3.0, 3.95, 4.5, 9.0, 4.0])
    kind = [GRAIN] * 6 + [WALL]
    st = State.from_arrays(x, z, np.ones(7), kind, density=1.0, box=(-5, 25, -5, 20),
                           pid=[5, 3, 9, 1, 7, 0, 2])
    ds = DischargeState.new([[8.0, 12.0]])
    ds.opened = True
    smp = FlowSampler(ds, 0, 100, 2.5e-5, band_center=4.0, band_height=3.0, bin_width=1.0,
                      x_max=4.0, block_time=1.0)
    eng = Engine(st, ContactParams(), threads=1)
    eng.compute_forces(update=False)
    assert smp.measure(eng) is None  # positions only
    st.step += 100
    sums = smp.measure(eng)
    sxx, szz, _ = grain_stress(eng)
    want = np.zeros((4, smp.n_bins))
    for i in np.flatnonzero((st.kind == GRAIN) & (st.z < 5.5)):  # the in-band grains (in
        k = int(np.floor(abs(st.x[i] - 10.0) + 0.5))  # the engine's particle order)
        want[:, k] += [sxx[i], szz[i], sxx[i] ** 2, szz[i] ** 2]
    assert np.all(want[0, [0, 1]] < 0) and want[1, 3] < 0  # compressed: contacts there
    got = sums[[QUANTITIES.index(q) for q in ("sx", "sz", "sx2", "sz2")]]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(sums[QUANTITIES.index("n")], [1, 1, 0, 3, 0])
