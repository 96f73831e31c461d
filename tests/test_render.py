"""Trajectory output of hopperjam run (DIR/trajectory.gsd with orifice states) and
hopperjam render (PNG snapshots, GIF / MP4 movies)."""
import os
import subprocess
import sys

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from hopperjam.io.gsd_writer import GSDWriter, read_frames
from hopperjam.io.trajectory import CLOSED, FLOWING, JAMMED, truncate_after
from hopperjam.render import FROZEN_COLOR, RunFrames, draw_frame, render_movie
from hopperjam.state import GRAIN, PLUG, WALL, State
from hopperjam.store import Store
from tiny import tiny_hopper

TINY = tiny_hopper(ke_threshold=1e-4) + """\
[output]
gsd_every = 0.5

[run]
n_avalanches = 50
max_time = 3.0
seed = 3
"""


def hj(*args):
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "hopperjam.cli", *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=240)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("render")
    (d / "tiny.toml").write_text(TINY)
    r = hj("run", d / "tiny.toml", "--out", d / "run", "--threads", 1, "--quiet")
    assert r.returncode == 0, r.stderr
    return d / "run"


def test_run_writes_trajectory_with_orifice_states(run_dir):
    frames = read_frames(run_dir / "trajectory.gsd")
    period = int(round(0.5 / 5e-5))
    # the opening state, then one frame every 0.5 tau to max_time = 3 tau
    assert len(frames) == 1 + 6
    first = frames[0]
    assert np.any(first["kind"] == PLUG)  # written just before the plug is removed
    assert first["log"]["hopperjam/orifice_state"].tolist() == [CLOSED]
    for f in frames[1:]:
        assert f["step"] % period == 0
        assert not np.any(f["kind"] == PLUG)
        assert f["log"]["hopperjam/orifice_state"][0] in (FLOWING, JAMMED)
        np.testing.assert_allclose(f["log"]["hopperjam/orifice_edges"], [[4.75, 7.25]])
    assert np.diff([f["step"] for f in frames[1:]]).tolist() == [period] * 5


def test_ovito_opens_the_run_trajectory(run_dir):
    """OVITO (the viewer the README points to) reads every frame of a run's trajectory:
    the particle count (the plug grains in the first frame only), the positions and the
    per-frame log of the orifice states."""
    ovito_io = pytest.importorskip("ovito.io", reason="ovito (pip install ovito) not importable")
    path = run_dir / "trajectory.gsd"
    frames = read_frames(path)
    pipe = ovito_io.import_file(str(path))
    assert pipe.source.num_frames == len(frames)
    for k in (0, len(frames) - 1):
        data = pipe.compute(k)
        f = frames[k]
        assert data.particles.count == f["kind"].size
        assert data.attributes["Timestep"] == f["step"]
        # one orifice: OVITO gives the number, several: a tuple (an int8 array was a
        # string cut at its first 0, closed: '' for this first frame)
        states = np.atleast_1d(data.attributes["hopperjam/orifice_state"])
        assert states.tolist() == f["log"]["hopperjam/orifice_state"].tolist()
        order = np.argsort(f["pid"])
        pos = np.asarray(data.particles.positions)
        origin = data.attributes["hopperjam/origin"]
        np.testing.assert_allclose(pos[:, 0] + origin[0], f["x"][order], atol=1e-5)
        np.testing.assert_allclose(pos[:, 1] + origin[1], f["z"][order], atol=1e-5)


def test_truncate_after(tmp_path):
    st = State.from_arrays([1.0, 2.0], [1.0, 1.0], [1, 1], [GRAIN, GRAIN], density=1.0)
    p = tmp_path / "t.gsd"
    with GSDWriter(p, "w") as w:
        for step in (0, 10, 20, 30):
            st.step = step
            w.write(st, {"hopperjam/orifice_state": np.array([FLOWING], np.uint8)})
    assert truncate_after(p, 20) == 3
    fr = read_frames(p)
    assert [f["step"] for f in fr] == [0, 10, 20]
    assert fr[-1]["log"]["hopperjam/orifice_state"].tolist() == [FLOWING]


def test_draw_frame_colours_and_marks():
    import matplotlib.pyplot as plt

    frame = dict(x=np.array([1.0, 2.0, 0.0, 3.0]), z=np.array([1.0, 2.0, 0.0, 0.0]),
                 vx=np.array([0.3, 0.0, 0.0, 0.0]), vz=np.array([-0.4, -1.0, 0.0, 0.0]),
                 diameter=np.array([1.0, 0.9, 0.85, 0.85]),
                 kind=np.array([GRAIN, GRAIN, WALL, WALL]), time=5.0, step=1,
                 edges=np.array([[0.5, 1.5], [2.0, 2.5]]),
                 states=np.array([FLOWING, JAMMED], np.int8))
    ax = draw_frame(frame, vmax=2.0, t0=1.0)
    frozen, grains = ax.collections[0], ax.collections[1]
    np.testing.assert_allclose(grains.get_array(), [0.5, 1.0])  # speeds [d/tau]
    assert grains.norm.vmax == 2.0
    np.testing.assert_allclose(frozen.get_facecolor()[0][:3],
                               matplotlib.colors.to_rgb(FROZEN_COLOR))
    texts = [t.get_text() for t in ax.texts]
    assert "#0 flowing" in texts and "#1 jammed" in texts
    assert "t = 4.00 tau after the opening" in ax.get_title()
    plt.close("all")


def test_render_snapshots_and_movies(run_dir, tmp_path):
    r = hj("render", run_dir, "--times", 0, 1.5, "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    pngs = sorted(tmp_path.glob("snapshot_t*.png"))
    # the frames nearest to 0 and 1.5 tau after the first frame (the opening)
    t = np.array([f["time"] for f in read_frames(run_dir / "trajectory.gsd")])
    t1 = t[np.argmin(np.abs(t - t[0] - 1.5))] - t[0]
    assert abs(t1 - 1.5) <= 0.25
    assert [p.name for p in pngs] == ["snapshot_t0.00.png", f"snapshot_t{t1:.2f}.png"]
    import imageio.v3 as iio

    img = iio.imread(pngs[1])
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 300
    n = len(RunFrames(run_dir))
    gif, note = render_movie(run_dir, tmp_path / "new" / "m.gif", fps=4)  # folder made
    assert note is None and gif.is_file()
    assert iio.improps(gif, index=None).shape[0] == n
    mp4, note = render_movie(run_dir, tmp_path / "m.mp4", fps=4, every=2)
    assert mp4.suffix in (".mp4", ".gif")
    assert (note is None) == (mp4.suffix == ".mp4") and mp4.stat().st_size > 0
    if mp4.suffix == ".mp4":  # every other frame
        import imageio_ffmpeg

        assert imageio_ffmpeg.count_frames_and_secs(str(mp4))[0] == len(range(0, n, 2))
    with pytest.raises(ValueError, match="mp4 or .gif"):
        render_movie(run_dir, tmp_path / "m.avi")


@pytest.mark.parametrize("free", [0, 10 ** 9])
def test_a_movie_that_ffmpeg_could_not_finish_is_one_line_and_no_file(run_dir, tmp_path,
                                                                    monkeypatch, capsys, free):
    """imageio-ffmpeg does not look at ffmpeg's exit status, so on a full disk an MP4
    that ffmpeg could not finish was renamed into place and reported written (seen on a
    24 KiB tmpfs: 'wrote m.mp4', status 0, a truncated file). The movie is now read
    back by ffmpeg; here it reads back short, and the command says so in one line
    (ENOSPC when the disk has under 1 MiB free) and leaves no file."""
    import shutil

    from hopperjam import cli

    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    count = imageio_ffmpeg.count_frames_and_secs

    def short(path):  # the probe reads back whole, the movie one frame short
        n, secs = count(path)
        return (n if ".probe-" in str(path) else n - 1), secs

    monkeypatch.setattr(imageio_ffmpeg, "count_frames_and_secs", short)
    usage = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage",
                        lambda p: usage(p)._replace(free=free))
    out = tmp_path / "m.mp4"
    assert cli.main(["render", str(run_dir), "--movie", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    why = ("No space left on device (ffmpeg could not finish" if free == 0 else
           "ffmpeg could not write the movie (its output is not a complete MP4")
    assert len(err) == 1 and err[0].startswith(f"hopperjam: error: {out}: {why}"), err
    assert list(tmp_path.iterdir()) == []


def test_a_gif_that_cannot_be_written_is_one_line_naming_it(run_dir, tmp_path, monkeypatch,
                                                           capsys):
    """A GIF write that fails (ENOSPC from the file's write): one line naming the movie;
    imageio's writer raised it again from its finalizer ('Exception ignored ...', a
    traceback) and the line named no file."""
    import errno
    import pathlib

    from hopperjam import cli

    def full(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pathlib.Path, "write_bytes", full)
    out = tmp_path / "m.gif"
    assert cli.main(["render", str(run_dir), "--movie", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"hopperjam: error: {out}: No space left on device"]
    assert list(tmp_path.iterdir()) == []


def test_snapshot_times_outside_the_trajectory_draw_its_ends_and_say_so(run_dir, tmp_path):
    """--times before the first frame or after the last: the first or last frame is drawn
    (the file names its time) and the note says so; a time inside says nothing."""
    from hopperjam.render import render_snapshots

    t = np.array([f["time"] for f in read_frames(run_dir / "trajectory.gsd")])
    span = t.max() - t[0]
    notes = []
    paths = render_snapshots(run_dir, [-1.0, 0.5 * span, 1e9], tmp_path, note=notes.append)
    assert [p.name for p in paths][::2] == ["snapshot_t0.00.png", f"snapshot_t{span:.2f}.png"]
    assert notes == [
        f"--times -1: before the first frame (the frames run from t = 0 to {span:.2f} tau): "
        f"drew the first",
        f"--times 1e+09: after the last frame (the frames run from t = 0 to {span:.2f} tau): "
        f"drew the last"]


def test_mp4_frames_go_to_ffmpeg_as_they_are_drawn(run_dir, tmp_path, monkeypatch):
    """An MP4 is streamed: each frame is handed to the writer before the next is drawn
    (after one probe frame that checks ffmpeg), so a long movie needs the memory of one
    frame; the file has every --every-th frame. hopperjam render --movie shows a bar
    over the frames (none with --quiet)."""
    import imageio.v2 as iio2

    from hopperjam import render

    events = []
    rgb = render._rgb
    monkeypatch.setattr(render, "_rgb", lambda fig, size=None: events.append("draw") or
                        rgb(fig, size))
    get_writer = iio2.get_writer

    def logging_writer(*a, **kw):
        w = get_writer(*a, **kw)
        append = w.append_data
        w.append_data = lambda im, *b, **k: events.append("append") or append(im, *b, **k)
        return w

    monkeypatch.setattr(iio2, "get_writer", logging_writer)
    n = len(RunFrames(run_dir))
    mp4, note = render_movie(run_dir, tmp_path / "s.mp4", fps=4, every=2)
    assert note is None and mp4.suffix == ".mp4", note
    k = len(range(0, n, 2))
    assert events == ["append"] + ["draw", "append"] * k
    monkeypatch.undo()
    with iio2.get_reader(mp4) as r:
        assert r.count_frames() == k
    assert not list(tmp_path.glob(".*"))  # no probe or temporary file left
    r = hj("render", run_dir, "--movie", tmp_path / "c.mp4", "--every", "3")
    assert r.returncode == 0, r.stderr
    assert "render: 100%" in r.stderr and f" {len(range(0, n, 3))}/{len(range(0, n, 3))} " \
        in r.stderr
    r = hj("render", run_dir, "--movie", tmp_path / "q.mp4", "--every", "3", "--quiet")
    assert r.returncode == 0 and "render:" not in r.stderr, r.stderr


def test_states_from_events_table(tmp_path):
    """Without orifice states in the frames, render takes them from results.sqlite: an
    orifice is jammed from its jam to its unjam, or to the arch breaking that starts the
    next avalanche (after which both flow again), and the run's last jam lasts."""
    st = State.from_arrays([1.0], [1.0], [1.0], [GRAIN], density=1.0)
    with GSDWriter(tmp_path / "fill.gsd", "w") as w:
        w.write(st)
    fr = RunFrames(tmp_path)
    assert fr.states_from_events(1.0, 2, True) is None  # no results database
    fr.close()
    with Store(tmp_path / "results.sqlite") as db:
        rid = db.new_run("r", "", 1, "test")
        fr = RunFrames(tmp_path)
        assert fr.states_from_events(1.0, 2, True).tolist() == [FLOWING, FLOWING]  # no exits
        fr.close()
        # avalanche 0 opens at t = 0.5: orifice 1 jams at 2 and is reopened at 5, then
        # orifice 0 jams at 6 and orifice 1 at 6.5; the arch breaking at 7 starts
        # avalanche 1 (first exit 7.2), in which orifice 0 jams at 9 for good
        exits = [(0, 0, t) for t in (1.0, 3.0, 6.0)] + [(0, 1, t) for t in (1.5, 2.0, 5.2, 6.5)]
        exits += [(1, 0, 7.5), (1, 0, 9.0), (1, 1, 7.2), (1, 1, 9.5)]
        av = dict(idx=0, size=7, size_per_orifice=[3, 4], unjams_per_orifice=[0, 1],
                  start_time=0.5, end_time=6.5, duration=6.0, steps=1, arch=[])
        db.commit(rid, avalanches=[av], exits=exits,
                  events=[(0, 1, "jam", 2.0), (0, 1, "unjam", 5.0), (0, 0, "jam", 6.0),
                          (0, 1, "jam", 6.5), (1, 0, "jam", 9.0)])
    fr = RunFrames(tmp_path)
    want = {1.0: [FLOWING, FLOWING], 3.0: [FLOWING, JAMMED], 5.5: [FLOWING, FLOWING],
            6.2: [JAMMED, FLOWING], 6.8: [JAMMED, JAMMED], 7.1: [JAMMED, JAMMED],
            8.0: [FLOWING, FLOWING], 9.2: [JAMMED, FLOWING], 20.0: [JAMMED, FLOWING]}
    for t, states in want.items():
        assert fr.states_from_events(t, 2, True).tolist() == states, t
    assert fr.states_from_events(7.0, 2, False).tolist() == [CLOSED, CLOSED]
    fr.close()


@pytest.mark.parametrize("argv, msg", [
    (["--times", "1", "nan"], "--times nan: must be a finite time [tau]"),
    (["--vmax", "-1"], "--vmax -1: must be a finite speed > 0 [d/tau]"),
    (["--vmax", "nan"], "--vmax nan: must be a finite speed > 0 [d/tau]"),
    (["--movie", "MOVIE.gif", "--fps", "nan"], "--fps nan: must be > 0"),
    (["--movie", "MOVIE.gif", "--every", "0"], "--every 0: must be >= 1"),
    (["--movie", "MOVIE.avi"], "--movie MOVIE.avi: the name must end in .mp4 or .gif"),
    (["--times", "1", "--movie", "AFILE/m.gif"],
     "--movie AFILE/m.gif: AFILE: is a file, not a folder"),
])
def test_render_bad_option_is_one_line_before_any_picture(run_dir, tmp_path, capsys, argv,
                                                           msg):
    """A bad option, the movie's too, is one line naming it and its value, exit 2, and
    no snapshot is written first (the --out folder is not even made)."""
    from hopperjam import cli

    sub = {"MOVIE": str(tmp_path / "m"), "AFILE": str(tmp_path / "afile")}
    (tmp_path / "afile").write_text("")

    def fill_in(a):
        for k, v in sub.items():
            a = a.replace(k, v)
        return a

    out = tmp_path / "pics"
    rc = cli.main(["render", str(run_dir), "--out", str(out)] + [fill_in(a) for a in argv])
    o, err = capsys.readouterr()
    assert rc == 2 and o == ""
    assert err == f"hopperjam: error: {fill_in(msg)}\n"
    assert not out.exists()


def test_show_plot_draws_the_run_timeline(run_dir, tmp_path, capsys):
    """`hopperjam show DIR --plot FILE` draws the run's timeline (analysis.timeline) from
    its results.sqlite: every exit on its orifice's curve and in an avalanche's bar or
    the unfinished one; a bad FILE, a run without exits and a database of several runs
    without --run are one line each, exit 2, nothing written."""
    from hopperjam import cli
    from hopperjam.analysis.timeline import RunTimeline
    from hopperjam.store import Store

    out = tmp_path / "timeline.png"
    assert cli.main(["show", str(run_dir), "--plot", str(out)]) == 0
    assert capsys.readouterr().out.endswith(f"wrote {out}\n") and out.stat().st_size > 0
    with Store(run_dir / "results.sqlite") as st:
        tl = RunTimeline.from_store(st, 1)
        n_exits = len(st.exits(1))
        np.testing.assert_array_equal(st.exits_array(1, chunk=7), np.array(st.exits(1), float))
        sizes = [a["size"] for a in st.avalanches(1)]
    assert tl.n_orifices == 1 and tl.exit_times(0).size == n_exits > 0
    assert tl.sizes_per_orifice[:, 0].tolist() == sizes
    assert sum(sizes) + int(tl.open_exits.sum()) == n_exits
    # bad input: one line, nothing printed or written
    db = tmp_path / "two.sqlite"
    with Store(db) as st:
        st.new_run("a", "", 0, "v")
        st.new_run("b", "", 0, "v")
    for args, why in ((["show", str(run_dir), "--plot", str(tmp_path / "t.xyz")],
                       f"show --plot {tmp_path / 't.xyz'}: unknown figure format 'xyz'"),
                      (["show", str(db), "--plot", str(tmp_path / "t.png")],
                       f"show --plot {tmp_path / 't.png'}: {db} holds 2 runs: choose one "
                       f"with --run N"),
                      (["show", str(db), "--run", "2", "--plot", str(tmp_path / "t.png")],
                       f"show --plot {tmp_path / 't.png'}: run 2: the run has no exits yet")):
        assert cli.main(args) == 2
        cap = capsys.readouterr()
        assert cap.out == "" and cap.err.startswith(f"hopperjam: error: {why}")
        assert cap.err.count("\n") == 1
    left = {p.name for p in tmp_path.iterdir()} - {"two.sqlite-wal", "two.sqlite-shm"}
    assert left == {"timeline.png", "two.sqlite"}


def test_times_nearest_the_same_frame_draw_it_once(run_dir, tmp_path):
    """render --times with many values: one PNG per distinct frame, drawn once (50
    values took 12 s for 10 PNGs; 1e6 would have taken days)."""
    from hopperjam.render import render_snapshots

    n = len(RunFrames(run_dir))
    paths = render_snapshots(run_dir, [0.0] * 40 + [1e9] * 40, tmp_path)
    assert len(paths) == 2 == len(set(paths)) and n > 2
