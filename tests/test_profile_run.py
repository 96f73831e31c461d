"""run_profile / hopperjam profile on a tiny hopper (soft, fast contacts): the outputs,
the flowing-time target, resumption equal to an uninterrupted run, the CLI checks."""
import subprocess
import sys

import numba
import numpy as np
import pytest

from hopperjam.config import loads_config
from hopperjam.measure.profile import FlowProfile, run_profile

TINY = """\
[contact]
kn = 2e5
dt = 5e-5

[hopper]
width = 16.0
wall_height = 12.0
D = {D}
{extra_hopper}

[fill]
height = 8.0
seed = 1
ke_threshold = 1e-4
t_max = 40.0

[engine]
threads = 1

[run]
seed = 3
checkpoint_every = 60
{extra_run}

[profile]
t_flow = {t_flow}
n_blocks = 4
"""


def tiny(t_flow=1.0, D=3.0, extra_hopper="", extra_run=""):
    return TINY.format(t_flow=t_flow, D=D, extra_hopper=extra_hopper, extra_run=extra_run)


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    """A profile run to 1 tau of flow (it fills first)."""
    old = numba.get_num_threads()
    d = tmp_path_factory.mktemp("prof") / "a"
    csv = run_profile(loads_config(tiny(1.0)), d, threads=1, progress=False)
    yield d, csv
    numba.set_num_threads(old)


def test_outputs_and_target(first):
    d, csv = first
    assert csv == d / "profile.csv"
    for f in ("profile.csv", "profile.png", "profile.pdf", "fill.ckpt.npz", "results.sqlite"):
        assert (d / f).is_file() and (d / f).stat().st_size > 0
    p = FlowProfile.from_csv(csv)
    assert p.flowing_time == pytest.approx(1.0, abs=1e-9)  # exactly the target
    assert p.n_blocks == 4 and p.meta["D"] == 3.0 and p.meta["complete"] == 1
    # x_max unset: the orifice centre is 8 d from each wall -> bins to 7 d
    np.testing.assert_array_equal(p.x, np.arange(8.0))
    assert np.all(p.n > 0) and np.all(np.isfinite(p.v)) and np.all(np.isfinite(p.T))
    # the flow converges on the orifice: the mean velocity above it beats the edges'
    assert p.v[0] > 2 * p.v[-1]
    assert np.all(p.T > 0) and np.all(p.u > 0)


@pytest.fixture(scope="module")
def straight(first, tmp_path_factory):
    """The profile to 2 tau of flow at once, from the fill of ``first``."""
    fill = first[0] / "fill.ckpt.npz"
    csv = run_profile(loads_config(tiny(2.0, extra_run=f'fill_checkpoint = "{fill}"')),
                      tmp_path_factory.mktemp("prof") / "b", threads=1, progress=False)
    return FlowProfile.from_csv(csv)


def assert_same_profile(a, b):
    assert a.flowing_time == pytest.approx(2.0) and b.flowing_time == pytest.approx(2.0)
    assert a.meta["exits"] == b.meta["exits"] and a.meta["restarts"] == b.meta["restarts"]
    np.testing.assert_array_equal(a.n, b.n)
    for q in ("v", "u", "T"):  # same samples; sums grouped in other blocks: round-off
        np.testing.assert_allclose(getattr(a, q), getattr(b, q), rtol=1e-12)


def test_resume_equals_uninterrupted(first, straight, tmp_path):
    d, _ = first
    # continue the 1-tau run to 2 tau, in the same folder
    run_profile(loads_config(tiny(2.0)), d, threads=1, progress=False)
    assert_same_profile(FlowProfile.from_csv(d / "profile.csv"), straight)
    # a changed setting is refused
    with pytest.raises(Exception, match="profile.bin_width"):
        cfg = loads_config(tiny(3.0).replace("n_blocks = 4", "n_blocks = 4\nbin_width = 2.0"))
        run_profile(cfg, d, threads=1, progress=False)


def test_sigterm_mid_profile_keeps_every_sample_and_resumes_to_the_same_profile(
        first, straight, tmp_path, monkeypatch, capsys):
    """hopperjam profile stopped by SIGTERM (sent at the check where 1 of 2 tau of flow
    are sampled; no periodic checkpoint is due): status 143, one line on how to
    continue, the checkpoint at that very check; run again, the profile is the one of
    the uninterrupted run."""
    import os
    import signal

    from hopperjam import cli
    from hopperjam.checkpoint import blob_summary
    from hopperjam.measure import profile as P
    from hopperjam.store import Store

    fill = first[0] / "fill.ckpt.npz"
    cfg = tmp_path / "p.toml"
    cfg.write_text(tiny(2.0, extra_run=f'fill_checkpoint = "{fill}"').replace(
        "checkpoint_every = 60", "checkpoint_every = 1e6"))
    out = tmp_path / "p"
    sent = {}
    on_check = P._Bar.on_check

    def signal_once(self, sim):
        on_check(self, sim)
        if not sent and self.sampler is not None and self.sampler.flowing_time >= 1.0:
            sent["step"] = sim.step
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(P._Bar, "on_check", signal_once)
    old = signal.signal(signal.SIGTERM, signal.SIG_DFL)  # cli.main's handler goes over it
    try:
        assert cli.main(["profile", str(cfg), "--out", str(out), "--threads", "1",
                         "--quiet"]) == 143
    finally:
        signal.signal(signal.SIGTERM, old)
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"hopperjam profile: interrupted; {out / 'results.sqlite'} keeps the "
                       f"flow sampled so far: run the same command again to continue")
    store = Store(out / "results.sqlite")
    step, _, blob = store.checkpoint(store.find_run(P.PROFILE_RUN))
    store.close()
    assert step == sent["step"] and "profile" in blob_summary(blob)["extra"]
    monkeypatch.undo()
    assert cli.main(["profile", str(cfg), "--out", str(out), "--threads", "1", "--quiet"]) == 0
    assert_same_profile(FlowProfile.from_csv(out / "profile.csv"), straight)


def test_profile_interrupted_in_its_fill_draws_no_profile_bar(tmp_path, monkeypatch, capsys):
    """A Ctrl-C during the fill: the fill's line on how to continue is the last; the
    profile's bar was drawn above the fill's and again after that line (an open bar is
    drawn once more when it is collected); it is now made once the fill is done."""
    import gc

    from hopperjam import cli
    from hopperjam.measure import profile as P

    def interrupted_fill(*a, **k):
        print("hopperjam: interrupted during the fill", file=sys.stderr)
        raise cli.common.Interrupted

    monkeypatch.setattr(P, "_start_engine", interrupted_fill)
    cfg = tmp_path / "p.toml"
    cfg.write_text(tiny(1.0))
    assert cli.main(["profile", str(cfg), "--out", str(tmp_path / "p"), "--threads", "1"]) == 130
    gc.collect()
    err = capsys.readouterr().err
    assert err.rstrip().endswith("hopperjam: interrupted during the fill")
    assert "profile:" not in err.replace("hopperjam profile:", "")


def _hj(*args):
    import os

    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "hopperjam.cli", *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=120)


def test_validate_profiles_cli(first):
    d, _ = first
    r = _hj("validate", "--profiles", d)
    p = FlowProfile.from_csv(d / "profile.csv")
    # the exit status says whether v decays fastest in this profile (0: yes, 1: no);
    # here it does (v(x)/v(0) = 0.21 at the last bin, u 0.26)
    nv, nu, nT = (p.normalised(q)[-1] for q in "vuT")
    assert r.returncode == (0 if nv < nu and nv < nT else 1), r.stderr
    assert "u/v at x =    7 d" in r.stdout and "v decays faster than u and T" in r.stdout
    (line,) = [ln for ln in r.stdout.splitlines() if "u/v at x =    7 d" in ln]
    u, ue, v, ve = (p.at(q, 7) for q in ("u", "u_err", "v", "v_err"))
    if v > 2 * ve:  # v resolved from 0: the ratio and its standard error
        err = u / v * np.hypot(ue / u, ve / v)
        assert f"7 d: {u / v:.3g} +- {err:.2g}" in line
    else:  # else the lower bound u / (v + 2 se)
        assert f"7 d: > {u / (v + 2 * ve):.3g} (v = {v:.2g} +- {ve:.2g} d/tau" in line
    r = _hj("validate", "--profiles", d / "nothing")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_validate_profiles_bad_paths_are_one_line(tmp_path, capsys):
    """validate --profiles: a path that is not there, a folder without profile.csv and a
    CSV that is not a profile's: one line each naming it, exit 2."""
    from hopperjam import cli
    (tmp_path / "x.csv").write_text("a,b\n")
    for arg, msg in [(tmp_path / "nope", "no such file or folder"),
                     (tmp_path, "no profile.csv there (not a hopperjam profile output folder)")]:
        assert cli.main(["validate", "--profiles", str(arg)]) == 2
        assert capsys.readouterr().err == f"hopperjam: error: --profiles {arg}: {msg}\n"
    assert cli.main(["validate", "--profiles", str(tmp_path / "x.csv")]) == 2
    assert capsys.readouterr().err == (f"hopperjam: error: {tmp_path / 'x.csv'}: header "
                                       f"'a,b' is not 'x,n,v,v_err,u,u_err,T,T_err'\n")


def test_profile_needs_one_orifice(tmp_path):
    cfg = tmp_path / "two.toml"
    cfg.write_text(tiny(1.0, D=2.5, extra_hopper="n_orifices = 2\nw = 4.0"))
    r = _hj("profile", cfg, "--out", tmp_path / "out")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "hopper.n_orifices = 2" in lines[0]
    assert not (tmp_path / "out" / "results.sqlite").exists()
