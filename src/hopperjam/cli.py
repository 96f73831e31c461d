"""The ``hopperjam`` command line.

Subcommands:

* ``hopperjam fill CONFIG.toml --out DIR [--threads K]``: fill the configured hopper
  by sedimentation; writes ``DIR/fill.ckpt.npz``, ``DIR/fill.data``, ``DIR/fill.gsd``,
  ``DIR/config.toml`` and prints a summary.
* ``hopperjam bench --data PATH --steps N [--threads K] [--json] [--vs lammps]``:
  time the engine on a LAMMPS data file (plug particles deleted).
* ``hopperjam run CONFIG.toml --out DIR [--threads K] [--engine cpu|lammps|cuda] [--resume]``
  and ``hopperjam run --resume DIR``: a discharge run (fill, or start from
  ``run.fill_checkpoint``; open; avalanches until ``run.n_avalanches``), results and
  checkpoints in ``DIR/results.sqlite``; ``--resume`` continues from the last checkpoint.
  With the LAMMPS engine also under ``mpirun -np N`` (rank 0 writes; see
  :func:`cmd_run`).
* ``hopperjam show DIR | FILE [--run N]``: the avalanche table of a run folder, or the
  runs of a results database.
* ``hopperjam profile CONFIG.toml --out DIR``: flow profiles v, u, T above a single
  orifice (:func:`hopperjam.measure.profile.run_profile`); DIR/profile.csv, .png, .pdf.
* ``hopperjam render DIR [--times ...] [--movie OUT.mp4|OUT.gif]``: pictures of a run.
* ``hopperjam validate [--against lammps] | --beverloo | --avalanches | --profiles DIR ...``:
  checks against analytic results, LAMMPS and the paper (:mod:`hopperjam.validate_cli`).
* ``hopperjam study ...``, ``analyze``, ``figures``, ``reproduce``: studies
  (:mod:`hopperjam.study_cli`).
* ``hopperjam config-docs [--out FILE]``: the configuration reference (Markdown).

User errors (bad config, geometry, missing or bad files, a failed simulation) are
one line on stderr, ``hopperjam: error: ...``, and exit status 2.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
import time
from pathlib import Path

from .outpaths import check_output_file, save_atomic, write_atomic

EXIT_USER_ERROR = 2
EXIT_NOT_SETTLED = 1


# the user errors (one line, status 2) and the interrupt a command has already spoken
# of, defined with the other errors; still importable from here
from .errors import HopperjamError, Interrupted, UserError, one_line  # noqa: E402,F401


def _err(msg) -> int:
    text = " ".join(str(msg).split())  # one line
    print(f"hopperjam: error: {text}", file=sys.stderr)
    return EXIT_USER_ERROR


def _say(line):
    """A run's line (:attr:`hopperjam.runs.Run.note`) on stderr."""
    print(line, file=sys.stderr)


def _hms(seconds) -> str:
    """Seconds as h:mm:ss."""
    s = int(round(max(0.0, seconds)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


# the run folder's names and helpers live in hopperjam.runs, the bars in
# hopperjam.progress; the names here are those the commands use (and the tests:
# _FillProgress, _busy_note, _fill_settings)
from .progress import FillProgress as _FillProgress  # noqa: E402,F401
from .progress import RunProgress as _RunProgress  # noqa: E402
from .runs import PARTIAL_FILL, RESULTS, check_partial_fill  # noqa: E402
from .runs import busy_note as _busy_note  # noqa: E402
from .runs import check_cuda as _check_cuda  # noqa: E402,F401  (study_cli, validate_cli)
from .runs import check_fill_source as _check_fill_source  # noqa: E402
from .runs import existing_run as _existing_run  # noqa: E402
from .runs import fill_settings as _fill_settings  # noqa: E402,F401
from .runs import partial_time as _partial_time  # noqa: E402
from .runs import runs_in as _runs_in  # noqa: E402,F401  (validate_cli)
from .runs import set_threads as _set_threads  # noqa: E402
from .runs import stored_runs as _stored_runs  # noqa: E402


def fill_from_config(cfg, hopper, threads, quiet=False, out=None):
    """:func:`hopperjam.runs.fill_from_config` with its lines on stderr."""
    from .runs import fill_from_config as fill

    return fill(cfg, hopper, threads, quiet=quiet, out=out, note=_say)


def _load_engine(path, threads, *, quiet_threads):
    """:func:`hopperjam.runs.load_engine` with its warning lines on stderr."""
    from .runs import load_engine

    return load_engine(path, threads, quiet_threads=quiet_threads, note=_say)


# ---------------------------------------------------------------------- fill
def cmd_fill(args) -> int:
    # every module the outputs need, imported before the (long) fill runs
    from . import checkpoint, io  # noqa: F401
    from .config import load_config
    from .io import gsd_writer, lammps_data  # noqa: F401
    from .runs import Run

    cfg_path = Path(args.config)
    cfg = load_config(cfg_path)
    # engine.kind = "lammps" or "cuda": the fill runs on the numba engine (see cmd_run)
    hopper = cfg.hopper()
    threads = args.threads if args.threads is not None else cfg.engine.threads
    threads = _set_threads(threads)
    out = _out_dir(args.out)
    from .lock import folder_lock

    with folder_lock(out, f"fill --out {out}"):
        _not_a_study(out, args.out, "fill")
        if _existing_run(out) is not None:  # its fill and config.toml are the run's
            raise UserError(f"--out {args.out}: {out / RESULTS} holds a run started from "
                            f"the fill there, which a new fill would replace (with its "
                            f"config.toml): choose another --out")
        check_partial_fill(cfg, hopper, out)
        _say_if_busy(threads, "fill", args.quiet)
        print(f"hopperjam fill: {cfg_path} -> {out}/ (threads {threads})", file=sys.stderr)
        run = Run(out, cfg, config_path=cfg_path, note=_say)
        res = run.fill(threads=threads, progress=not args.quiet)
        _fill_summary(cfg, out, res)
    return 0 if res.settled else EXIT_NOT_SETTLED


def _fill_summary(cfg, out, res):
    """The summary of a fill saved in ``out`` (stdout; a warning on stderr when it did
    not settle)."""
    f = cfg.fill
    st = res.state
    status = "settled" if res.settled else f"NOT settled (KE/grain above {f.ke_threshold:g} mgd at t_max)"
    print(f"grains        {res.n_grains}  (+ {st.n - res.n_grains} wall/plug particles)")
    print(f"fill height   {res.fill_height:.2f} d  (target {f.height:g} d)")
    print(f"KE per grain  {res.ke_per_grain:.3g} mgd  ({status})")
    print(f"time          {res.time:.3f} tau  ({st.step} steps, {res.wall_s:.1f} s wall)")
    print(f"wrote         {out}/fill.ckpt.npz fill.data fill.gsd config.toml")
    if not res.settled:
        print(f"hopperjam: warning: the packing did not settle within fill.t_max = {f.t_max:g} tau; "
              f"raise fill.t_max or fill.ke_threshold", file=sys.stderr)


def _not_a_study(out: Path, arg, what: str):
    from .runs import not_a_study

    not_a_study(out, arg, what)


def _not_a_profile(out: Path, what: str):
    from .runs import not_a_profile

    not_a_profile(out, what)


def _refuse_run_folder(out: Path, arg):
    """A study's --out must not be a run's or a profile's folder (DIR/results.sqlite
    holding a run): the study's points and fills would land beside it; nor hold a
    study.json that is not a study's index (the study would overwrite it)."""
    runs = _stored_runs(out)
    if runs:
        what = ("a profile folder", "hopperjam profile") if runs[-1][1] == "profile" else (
            "a run folder", "hopperjam run")
        raise UserError(f"--out {arg}: {what[0]} ({out / RESULTS} holds a run of "
                        f"{what[1]}), not a study folder: choose another --out")
    idx = out / "study.json"
    if idx.exists() or idx.is_symlink():  # rewritten by the study: it must be its own
        from .studies import is_study_index

        try:
            ok = is_study_index(json.loads(idx.read_text()))
        except (OSError, ValueError):  # (UnicodeDecodeError is a ValueError)
            ok = False
        if not ok:
            raise UserError(f"--out {arg}: {idx} is not the index that study run writes, "
                            f"so this is not a study folder: choose another --out (or "
                            f"remove that file)")


#: the --out folders this command made (deepest last), removed again where the command
#: fails while they are still empty (:func:`_drop_empty_made`)
_MADE_DIRS: list = []


def _out_dir(path) -> Path:
    """The ``--out`` folder ``path``, made if missing (its parents too): UserError, one
    line, for an empty name, a file there, or a place that takes no new file."""
    from .runs import make_folder

    return make_folder(path, _MADE_DIRS)


def _drop_empty_made():
    """Remove the folders :func:`_out_dir` made that are still empty, deepest first (a
    command that failed before writing anything leaves no empty --out behind)."""
    while _MADE_DIRS:
        try:
            _MADE_DIRS.pop().rmdir()
        except OSError:  # (not empty, or gone)
            pass


# ----------------------------------------------------------------------- run
class _NoStore:
    """The results store of MPI ranks > 0: they run the protocol (and the collective
    checkpoint writes) like rank 0 but write nothing; ``blob``: the checkpoint to
    resume from."""

    def __init__(self, blob=None):
        self._blob = blob

    def commit(self, run_id, **kw):
        pass

    def checkpoint(self, run_id):
        return None if self._blob is None else (0, 0.0, self._blob)


def _run_world():
    """The MPI world of a ``hopperjam run`` (one rank unless started by mpirun)."""
    from .engines.mpi import World, launcher_size, world

    if launcher_size() <= 1:
        return World(None)
    try:
        return world()
    except RuntimeError as e:
        raise UserError(str(e)) from None


def _engine_kind(args, cfg, world) -> str:
    """The engine of a run: --engine, else engine.kind; checks it can run here."""
    from .runs import engine_kind

    return engine_kind(args.engine, cfg, world)


def _run_worker(world) -> int:
    """MPI ranks > 0 of ``hopperjam run``: the same protocol on the same (gathered)
    data as rank 0, from the plan rank 0 broadcasts; nothing is written.

    A SIGINT / SIGTERM here is held from the start: while rank 0 fills, it is passed on
    to rank 0, whose fill stops as at its own signal and which then releases this rank;
    in the run, it stops every rank at the next check (``World.agree_stop``). The status
    is then 128 + the signal (130 when the signal reached only other ranks), and rank 0
    alone says what was kept."""
    from .stopsignals import DeferredStop

    held = DeferredStop()
    try:
        with held:
            rc = _run_worker_held(world, held)
    except KeyboardInterrupt:
        rc = 130
    return 128 + held.signum if held.signum is not None else rc


def _run_worker_held(world, held) -> int:
    import warnings

    import numpy as np

    from .engines import convert_engine
    from .protocol.run import DischargeRun, engine_from_bytes

    world.wait_for_root(held=held)  # sleeps (does not spin) while rank 0 fills
    plan = world.bcast(None)
    if "stop" in plan:  # rank 0 ended before the run (an interrupt, an error: it says so)
        return plan["stop"]
    kw = dict(plan["kw"], sync=world.agree, sync_stop=world.agree_stop)
    if plan["fresh"]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            eng, _, _ = engine_from_bytes(plan["blob"])
        eng = convert_engine(eng, plan["kind"], plan["threads"])
        run = DischargeRun(eng, plan["edges"], plan["width"], plan["settings"], _NoStore(), 0,
                           np.random.default_rng(plan["seed"]), **kw)
    else:
        run = DischargeRun.resume(_NoStore(plan["blob"]), 0, plan["settings"], plan["width"],
                                  threads=plan["threads"], **kw)
        mt = plan["kw"]["max_time"]
        if run.ds.avalanche >= run.n_avalanches or (mt is not None and run.engine.state.time >= mt):
            return 0
    if plan["fresh"]:
        run.commit()
    try:
        run.run(stop_request=held)
    except KeyboardInterrupt:  # stopped with rank 0 at the same check; rank 0 says so
        return 130
    return 0


def _share_plan(world, **plan):
    """Rank 0 sends the run's plan to the other ranks (no-op on one rank)."""
    if world.size > 1:
        world.wait_for_root()
        world.bcast(plan)
        world.plan_shared = True


def cmd_run(args) -> int:
    """``hopperjam run``. Under mpirun (LAMMPS engine) rank 0 does everything the
    one-process run does; the other ranks wait (sleeping) for its plan -- the starting
    engine's bytes, the protocol settings -- and then run the same protocol with it
    (:func:`_run_worker`), writing nothing. An error or interrupt on rank 0 before it
    has shared the plan (in the fill, say) ends the other ranks quietly
    (:meth:`~hopperjam.engines.mpi.World.release`); one after aborts the whole job."""
    world = _run_world()
    if world.size == 1:
        with contextlib.ExitStack() as locks:
            return _cmd_run(args, world, locks)
    if not world.root:
        return _run_worker(world)
    from .stopsignals import set_external_stop

    # another rank's held signal (World.ask_root_to_stop) stops rank 0's fill and run at
    # their next check as a signal of its own would
    prev = set_external_stop(world.stop_asked)
    try:
        with contextlib.ExitStack() as locks:
            rc = _cmd_run(args, world, locks)
        world.release(rc)  # (a return before the plan was shared: the ranks still wait)
        return rc
    except BaseException as e:
        if not world.plan_shared:  # the others wait for the plan: they end with this status
            world.release(130 if isinstance(e, KeyboardInterrupt) else EXIT_USER_ERROR)
            raise  # (said and mapped to the status by main, as on one rank)
        # the other ranks wait in a collective call of the run: end them all
        if not isinstance(e, SystemExit):
            _err(e if isinstance(e, (UserError, ValueError, RuntimeError)) else repr(e))
        sys.stderr.flush()
        world.comm.Abort(EXIT_USER_ERROR)
        os._exit(EXIT_USER_ERROR)
    finally:
        set_external_stop(prev)



def _cmd_run(args, world, locks) -> int:
    """``locks``: the ExitStack that holds the run folder's lock until the command ends.
    The folder and the arguments are checked here; :meth:`hopperjam.runs.Run.discharge`
    does the rest (its lines on stderr, its bars unless --quiet)."""
    from .config import load_config
    from .lock import folder_lock
    from .runs import Run, RunInterrupted

    # the two forms: run CONFIG --out DIR [--resume]; run --resume DIR [CONFIG]
    if args.out is None:
        if not args.resume:
            raise UserError("run: --out DIR is required (or --resume DIR)")
        if args.config is None:
            raise UserError("run --resume: the run folder DIR is required")
        out_arg, cfg_arg = args.config, args.config2
    else:
        if args.config2 is not None:
            raise UserError(f"run: unexpected argument {args.config2!r}")
        out_arg, cfg_arg = args.out, args.config
        if cfg_arg is None and not args.resume:
            raise UserError("run: CONFIG.toml is required (or --resume DIR)")

    if args.resume and cfg_arg is None and Path(out_arg).is_dir():
        # stopped during its fill (killed, or Ctrl-C), a run has no run stored yet: its
        # config.toml (written before the fill) starts it, and the fill continues
        d = Path(out_arg)
        if _existing_run(d) is None and (d / "config.toml").is_file() and (
                (d / PARTIAL_FILL).is_file() or (d / "fill.ckpt.npz").is_file()):
            print(f"hopperjam run: --resume {out_arg}: no run stored there yet (stopped during "
                  f"its fill): starting it from {d / 'config.toml'}", file=sys.stderr)
            args.resume, cfg_arg = False, str(d / "config.toml")
    if args.resume:
        out = Path(out_arg)
        if not out.is_dir():
            raise UserError(f"--resume {out}: no such directory")
        locks.enter_context(folder_lock(out, f"run --resume {out}"))
        _not_a_profile(out, f"--resume {out_arg}")
        if _existing_run(out) is None:
            raise UserError(f"--resume {out}: no run in {out / RESULTS} to resume "
                            f"(start one with hopperjam run CONFIG.toml --out {out})")
        cfg_path = Path(cfg_arg) if cfg_arg is not None else out / "config.toml"
        cfg = load_config(cfg_path)
        run = Run(out, cfg, config_path=cfg_path, note=_say)
    else:
        cfg_path = Path(cfg_arg)
        cfg = load_config(cfg_path)  # before anything is created
        _check_fill_source(cfg, cfg_path)
        out = _out_dir(out_arg)
        locks.enter_context(folder_lock(out, f"run --out {out}"))
        run = Run.create(out, cfg, config_path=cfg_path, note=_say, label=out_arg,
                         write_config=False)

    def filled(res):  # the fill the run made first: its summary, as hopperjam fill's
        _fill_summary(cfg, out, res)

    def share(**plan):  # (rank 0 under mpirun: the other ranks wait for it)
        _share_plan(world, **plan)

    try:
        res = run.discharge(engine=args.engine, threads=args.threads,
                            progress=_RunProgress(disable=bool(args.quiet)),
                            quiet=bool(args.quiet), on_fill=filled, _world=world,
                            _share_plan=share)
    except RunInterrupted as e:
        print(e.message, file=sys.stderr)
        return 130
    except RuntimeError as e:  # (SimulationError, SurfaceError: the run is marked failed)
        raise UserError(str(e)) from None
    _run_summary(out, res)
    return 0


def _run_summary(out, res):
    """The summary of a :meth:`~hopperjam.runs.Run.discharge` call (stdout)."""
    import numpy as np

    from .stats import mean_with_error
    from .store import Store

    run, run_id = res.run, res.run_id
    with Store(out / RESULTS, read_only=True) as store:
        av = store.avalanches(run_id)
        exits = store.exits(run_id)
        surf = store.surface(run_id)
    sizes = np.array([a["size"] for a in av], float)
    n_or = len(run.ds.edges)
    per = np.bincount(np.array([e[1] for e in exits], np.int64), minlength=n_or) if exits \
        else np.zeros(n_or, np.int64)
    st = run.engine.state
    print(f"stopped       {res.reason}")
    if sizes.size:
        mean, err = mean_with_error(sizes)
        se = f"{err:.2f}" if err == err else "n/a"
        print(f"avalanches    {sizes.size}  mean s = {mean:.2f} +- {se} grains "
              f"(standard error; min {sizes.min():.0f}, max {sizes.max():.0f})")
    else:
        print("avalanches    0")
    print(f"exits         {len(exits)}  per orifice: "
          + ", ".join(f"#{o} {int(c)}" for o, c in enumerate(per)))
    print(f"time          {st.time - res.t0:.3f} tau of discharge (step {st.step})")
    if surf:
        lo = min(q["lowest"] for q in surf)
        hi = max(q["highest"] for q in surf)
        spread = max(q["highest"] - q["lowest"] for q in surf)
        print(f"surface       mean {surf[0]['mean']:.2f} d at the opening, {surf[-1]['mean']:.2f} d "
              f"now; lowest {lo:.2f} d, highest {hi:.2f} d, widest spread {spread:.2f} d "
              f"({len(surf)} records)")
    rate = st.n_grains * res.steps / res.wall_s if res.wall_s > 0 else 0.0
    print(f"wall          {res.wall_s:.1f} s, {res.steps} steps, {rate:.3g} grain-steps/s")
    print(f"results       {out / RESULTS} (run {run_id})")


# ---------------------------------------------------------------------- show
def check_figure_path(option: str, path) -> None:
    """A UserError, one line naming ``option`` and ``path``, unless matplotlib can write
    a figure there: a format it knows by the suffix, in a folder that exists."""
    from matplotlib.backend_bases import FigureCanvasBase

    kinds = FigureCanvasBase.get_supported_filetypes()
    suffix = Path(path).suffix.lstrip(".").lower()
    if suffix not in kinds:
        raise UserError(f"{option} {path}: unknown figure format "
                        f"{suffix or '(no suffix)'!r} (one of {', '.join(sorted(kinds))})")
    try:
        check_output_file(option, path)
    except ValueError as e:
        raise UserError(str(e)) from None


def cmd_show(args) -> int:
    out = Path(args.dir)
    if args.plot is not None:
        check_figure_path("show --plot", args.plot)
    if out.is_file():
        return _show_store(out, args.run, args.plot)
    run_id = _existing_run(out) if out.is_dir() else None
    if run_id is None and (out / "study.json").is_file():
        raise UserError(f"{out}: a study folder, not a run folder ('hopperjam study status "
                        f"{out}' shows its points; 'hopperjam show {out}/points/<key>' one "
                        f"point's avalanches)")
    if run_id is None:
        # show takes a run folder or a results database: name the one the path looks like
        gone = "no such file" if out.suffix in (".sqlite", ".db") else "no such folder"
        why = gone if not out.exists() else (
            f"no run in {out / RESULTS}" if (out / RESULTS).is_file() else f"no {RESULTS} there")
        part = out / PARTIAL_FILL
        if part.is_file():
            why += (f"; its fill was interrupted at t = {_partial_time(part):.2f} tau "
                    f"({part}): run the command that made it again to continue")
        raise UserError(f"{out}: {why}")
    if args.run is not None and args.run != run_id:
        raise UserError(f"show --run {args.run}: {out / RESULTS} holds run {run_id}")
    from .lock import holder
    from .store import Store

    store = Store(out / RESULTS, read_only=True)
    try:
        _print_run(store, run_id, args.plot)
        status = store.run_info(run_id)["status"]
    finally:
        store.close()
    h = holder(out)
    if h is not None:
        print("running now" + (f": pid {h['pid']} on {h['host']} since {h['since']}" if h else ""))
    elif status == "running":  # (its process ended without closing the run: killed)
        print(f"not running now: interrupted after its last checkpoint; "
              f"hopperjam run --resume {out} continues it")
    return 0


def _run_plot(store, run_id, path):
    """``show --plot``: reads the run's timeline and returns the function that draws its
    figure (:func:`hopperjam.analysis.timeline.timeline_figure`) to a temporary name,
    renames it to ``path`` and says so; a run with no exits yet is a UserError here,
    before anything is printed or written."""
    import matplotlib.pyplot as plt

    from .analysis.core import AnalysisError
    from .analysis.timeline import RunTimeline, timeline_figure

    try:
        tl = RunTimeline.from_store(store, run_id)
    except AnalysisError as e:
        raise UserError(f"show --plot {path}: run {run_id}: {e}") from None
    av = tl.sizes_per_orifice.sum(axis=1)
    info = store.run_info(run_id)
    title = (f"run {run_id} ({_run_label(info['name'])})\n{tl.n_orifices} orifice"
             f"{'s' if tl.n_orifices > 1 else ''}, {av.size} avalanches"
             + (f", <s> = {_mean_se(av.tolist())} grains" if av.size else ""))

    def write(p):
        plt.close(timeline_figure(tl, p, title))

    def draw():
        save_atomic(Path(path), write)
        print(f"wrote {path}")

    return draw


def _mean_se(sizes) -> str:
    """'<s> +- se' of a list of sizes (``analysis.core.mean_with_error``; <s> alone for
    one)."""
    from .analysis.core import format_mean, mean_with_error

    return format_mean(*mean_with_error(sizes), ".2f")


def _print_run(store, run_id, plot=None):
    """One run's avalanche table (times in tau, sizes in grains); with ``plot`` (a figure
    path), then its timeline there (:func:`_run_plot`, whose errors come first)."""
    draw = _run_plot(store, run_id, plot) if plot is not None else None
    info = store.run_info(run_id)
    av = store.avalanches(run_id)
    ck = store.checkpoint(run_id)
    print(f"run {run_id} ({_run_label(info['name'])}): status {info['status']}, seed {info['seed']}, "
          f"code {info['code_version']}"
          + (f", checkpoint at step {ck[0]}, t = {ck[1]:.3f} tau" if ck else ""))
    print(f"{'idx':>5} {'size':>6} {'per orifice':>14} {'unjams':>10} {'start':>10} "
          f"{'end':>10} {'duration':>9}")
    for a in av:
        print(f"{a['idx']:>5} {a['size']:>6} {str(a['size_per_orifice']):>14} "
              f"{str(a['unjams_per_orifice']):>10} {a['start_time']:>10.3f} "
              f"{a['end_time']:>10.3f} {a['duration']:>9.3f}")
    if av:
        print(f"{len(av)} avalanches, mean s = {_mean_se([a['size'] for a in av])} "
              f"(standard error)")
    if draw is not None:
        draw()


def _run_label(name) -> str:
    """A short label of a stored run: a ``validate --avalanches`` point's parameters
    (:func:`hopperjam.validate.point_name`), else the run's name."""
    from .validate import parse_point_name

    p = parse_point_name(name)
    if p is None:
        return name
    try:
        lab = f"D={p['D']:g} orifices {p['n_orifices']}"
        if p["n_orifices"] > 1:
            lab += f" w={p['w']:g}"
        if p.get("open_orifices") is not None:
            lab += f" open {p['open_orifices']}"
        return lab + f" width {p['width']:g} height {p['height']:g} seed {p['seed']}"
    except (ValueError, KeyError, TypeError):
        return name


def _show_store(path, run=None, plot=None) -> int:
    """``hopperjam show FILE``: the runs of a results database (e.g. the
    ``validate --avalanches`` store), one line each; ``--run N``: that run's table."""
    import sqlite3

    from .store import Store, connect_read

    try:
        con = connect_read(path)
        rows = con.execute("SELECT run_id, name, status FROM runs ORDER BY run_id").fetchall()
        con.close()
    except sqlite3.DatabaseError as e:
        raise UserError(f"{path}: not a results database ({e})") from None
    if run is not None:
        if run not in [r[0] for r in rows]:
            raise UserError(f"show --run {run}: no such run in {path} (runs "
                            f"{', '.join(str(r[0]) for r in rows) or 'none'})")
        with Store(path, read_only=True) as st:
            _print_run(st, run, plot)
        return 0
    if plot is not None and len(rows) == 1:
        return _show_store(path, rows[0][0], plot)
    if plot is not None:
        raise UserError(f"show --plot {plot}: {path} holds {len(rows)} runs: choose one "
                        f"with --run N")
    print(f"{path}: {len(rows)} run{'s' if len(rows) != 1 else ''} (sizes in grains; "
          f"hopperjam show {path} --run N for one run's avalanches)")
    print(f"{'run':>4} {'status':>8} {'n':>5} {'<s> +- se':>16}  point")
    with Store(path, read_only=True) as st:
        for rid, name, status in rows:
            sizes = [a["size"] for a in st.avalanches(rid)]
            ms = _mean_se(sizes) if sizes else "-"
            print(f"{rid:>4} {status:>8} {len(sizes):>5} {ms:>16}  {_run_label(name)}")
    return 0


# --------------------------------------------------------------------- bench
def _say_if_busy(threads, command, quiet=False):
    """Print :func:`_busy_note` for a simulation of ``threads`` > 1 threads (stderr)."""
    note = _busy_note(threads, command) if threads > 1 and not quiet else None
    if note:
        print(note, file=sys.stderr)


def cmd_bench(args) -> int:
    if not 1 <= args.steps <= 2 ** 62:
        raise UserError(f"--steps {args.steps}: must be >= 1 and <= 2^62")
    if not 0 <= args.warmup <= 2 ** 62:
        raise UserError(f"--warmup {args.warmup}: must be >= 0 and <= 2^62")
    if args.data is None:  # the shared benchmark case (or the copy shipped with us)
        from .lammps_ref import default_bench_data

        data = default_bench_data()
    else:
        data = Path(args.data)
    if not data.is_file():
        raise UserError(f"--data {data}: {'is a folder' if data.is_dir() else 'no such file'}")
    if args.vs is not None:
        return _bench_vs(args, data)

    from .engine import ContactParams, Engine
    from .io.lammps_data import read_data
    from .state import PLUG

    threads = _set_threads(args.threads)
    note = _busy_note(threads)  # the load before the run; said after the result
    st = read_data(data, convention="lammps-sphere")
    st.remove(st.kind == PLUG)
    if st.n_grains == 0:
        raise UserError(f"--data {data}: no grains (type 1) in the file")
    eng = Engine(st, ContactParams(), threads=threads)
    if args.warmup:
        eng.run(args.warmup)  # JIT compilation, list build: not timed
    t0 = time.perf_counter()
    eng.run(args.steps)
    seconds = time.perf_counter() - t0
    grains = st.n_grains
    res = {
        "grain_steps_per_s": grains * args.steps / seconds,
        "grains": grains,
        "steps": int(args.steps),
        "threads": int(threads),
        "seconds": seconds,
        "particles": int(st.n),
        "warmup": int(args.warmup),
        "data": str(data),
    }
    if args.json:
        print(json.dumps(res))
    else:
        print(f"{res['grain_steps_per_s']:.4g} grain-steps/s  ({grains} grains x {args.steps} steps "
              f"in {seconds:.3f} s, {threads} threads; {st.n} particles incl. walls; "
              f"{args.warmup} warm-up steps untimed)")
    if note:
        print(note, file=sys.stderr)
    return 0


def _bench_vs(args, data: Path) -> int:
    if args.vs != "lammps":
        raise UserError(f"--vs {args.vs}: only 'lammps' is supported")
    try:
        from . import lammps_ref
    except ImportError:
        raise UserError("--vs lammps: hopperjam.lammps_ref is not available in this version") from None
    if not hasattr(lammps_ref, "compare_speed"):
        raise UserError("--vs lammps: hopperjam.lammps_ref has no compare_speed()")
    if hasattr(lammps_ref, "lammps_available") and not lammps_ref.lammps_available():
        hint = getattr(lammps_ref, "INSTALL_HINT", "pip install 'hopperjam[lammps]'")
        raise UserError(f"--vs lammps: the lammps Python package is not usable ({hint})")
    import numba

    k = _set_threads(args.threads) if args.threads is not None else numba.get_num_threads()
    note = _busy_note(k)  # the load before the run; said after the result
    rows = lammps_ref.compare_speed(data_path=data, nsteps=args.steps, threads=(k,),
                                    warmup=args.warmup)
    if args.json:
        print(json.dumps(rows[0] if len(rows) == 1 else rows))
    elif hasattr(lammps_ref, "format_table"):
        print(lammps_ref.format_table(rows))
    else:
        print(json.dumps(rows, indent=1))
    if note:
        print(note, file=sys.stderr)
    return 0


# --------------------------------------------------------------- config-docs
def cmd_config_docs(args) -> int:
    from .config import config_markdown

    text = config_markdown() + "\n"
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = check_output_file("config-docs --out", args.out)
    write_atomic(out, text)
    print(f"wrote {out}", file=sys.stderr)
    return 0


# ------------------------------------------------------------------- profile
def cmd_profile(args) -> int:
    from .config import load_config
    from .measure.profile import _check_single

    cfg_path = Path(args.config)
    cfg = load_config(cfg_path)
    _check_single(cfg)
    if cfg.engine.kind != "cpu":
        raise UserError(f"engine.kind = {cfg.engine.kind!r}: hopperjam profile runs on the "
                        f"cpu engine only (set engine.kind = \"cpu\")")
    threads = args.threads if args.threads is not None else cfg.engine.threads
    threads = _set_threads(threads)
    _check_fill_source(cfg, cfg_path)
    out = _out_dir(args.out)
    from .lock import folder_lock

    with folder_lock(out, f"profile --out {out}"):
        from .measure.profile import PROFILE_RUN

        _not_a_study(out, args.out, "profile")
        if any(name != PROFILE_RUN for _, name in _stored_runs(out)):
            # the profile would overwrite its config.toml and add its run to the database
            raise UserError(f"--out {args.out}: {out / RESULTS} holds a discharge run "
                            f"(hopperjam run), not a profile's: choose another --out")
        return _profile_into(args, cfg, cfg_path, out, threads)


def _profile_into(args, cfg, cfg_path, out, threads) -> int:
    from .measure.profile import FlowProfile, profile_report, run_profile

    if cfg.run.fill_checkpoint is None and not (out / "fill.ckpt.npz").is_file():
        check_partial_fill(cfg, cfg.hopper(), out)  # (it fills first)
    _say_if_busy(threads, "profile", args.quiet)
    save_atomic(out / "config.toml", lambda p: shutil.copyfile(cfg_path, p))
    print(f"hopperjam profile: {cfg_path} -> {out}/ (threads {threads}, "
          f"t_flow {cfg.profile.t_flow:g} tau)", file=sys.stderr)
    wall0 = time.perf_counter()
    try:
        csv = run_profile(cfg, out, threads=threads, progress=not args.quiet,
                          config_path=cfg_path)
    except Interrupted:  # (during the fill: said so)
        raise
    except KeyboardInterrupt:  # the sampling run committed where it stopped
        print(f"hopperjam profile: interrupted; {out / 'results.sqlite'} keeps the flow "
              f"sampled so far: run the same command again to continue", file=sys.stderr)
        return 130
    prof = FlowProfile.from_csv(csv)
    m = prof.meta
    print(f"flowing time  {prof.flowing_time:.3f} tau of {cfg.profile.t_flow:g} "
          f"({m.get('restarts', 0)} restarts after jams, {m.get('exits', 0)} exits, "
          f"{time.perf_counter() - wall0:.0f} s wall)")
    print(f"wrote         {csv} {out / 'profile.png'} {out / 'profile.pdf'}")
    text, _ = profile_report([prof], [str(out)])
    print(text)
    return 0


# -------------------------------------------------------------------- render
#: render --movie's frame rate [frames/s] and frame stride [trajectory frames], when
#: --fps / --every are not given
_MOVIE_FPS, _MOVIE_EVERY = 10.0, 1


def cmd_render(args) -> int:
    from .render import check_options, render_movie, render_snapshots

    d = Path(args.dir)
    if not d.is_dir():
        raise UserError(f"render: {d}: no such directory")
    # all of them before the first picture is written
    # (None: not given; a value given without --movie, the default's included, is refused)
    if args.movie is None:
        for flag, v in (("--fps", args.fps), ("--every", args.every)):
            if v is not None:
                raise UserError(f"render {flag} {v:g}: only with --movie")
    fps = _MOVIE_FPS if args.fps is None else args.fps
    every = _MOVIE_EVERY if args.every is None else args.every
    check_options(args.times, args.vmax, args.movie, fps, every)
    out = _out_dir(args.out) if args.out else d
    if args.movie is None or args.times:
        paths = render_snapshots(d, args.times, out, vmax=args.vmax,
                                 note=lambda m: print(f"hopperjam: warning: {m}",
                                                      file=sys.stderr))
        for p in paths:
            print(f"wrote {p}")
    if args.movie is not None:
        path, note = render_movie(d, Path(args.movie), fps=fps, vmax=args.vmax,
                                  every=every, progress=not args.quiet)
        if note:
            print(f"hopperjam render: {note}", file=sys.stderr)
        print(f"wrote {path}")
    return 0


# ---------------------------------------------------------------------- main
class _Parser(argparse.ArgumentParser):
    """argparse, with usage errors on one line too (exit status 2)."""

    def error(self, message):
        _err(f"{message} (see {self.prog} --help)")
        sys.exit(EXIT_USER_ERROR)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = _Parser(
        prog="hopperjam",
        description="2D DEM of granular flow through multi-orifice hoppers. "
                    "Units: d (mean grain diameter), m (mean grain mass), tau = sqrt(d/g).")
    p.add_argument("--version", action="version", version=f"hopperjam {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    f = sub.add_parser("fill", help="fill a hopper by sedimentation",
                       description="Validate CONFIG, build the hopper and fill it by sedimentation "
                                   "until the KE per grain is below fill.ke_threshold. Writes "
                                   "DIR/fill.ckpt.npz, fill.data (LAMMPS), fill.gsd and config.toml.")
    f.add_argument("config", metavar="CONFIG.toml")
    f.add_argument("--out", required=True, metavar="DIR", help="output folder (created if needed)")
    f.add_argument("--threads", type=int, default=None, metavar="K",
                   help="threads (default: engine.threads from the config, else all cores)")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.set_defaults(func=cmd_fill)

    b = sub.add_parser("bench", help="time the engine on a LAMMPS data file",
                       description="Read a LAMMPS data file (types 1 grain, 2 wall, 3 plug; "
                                   "lammps-sphere masses), delete the plug, run WARMUP untimed steps "
                                   "(JIT compilation) then time STEPS steps with the default contact "
                                   "parameters. Prints grain-steps/s = grains x steps / wall seconds.")
    b.add_argument("--data", default=None, metavar="PATH",
                   help="default: the shared benchmark case, a settled hopper of 4736 grains "
                        "with a D = 8 d orifice (../shared/bench/hopper_D8_settled.data, or "
                        "the copy shipped with hopperjam)")
    b.add_argument("--steps", type=int, required=True, metavar="N")
    b.add_argument("--threads", type=int, default=None, metavar="K", help="default: all cores")
    b.add_argument("--warmup", type=int, default=300, metavar="W",
                   help="untimed steps first (default 300)")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("--vs", choices=["lammps"], default=None,
                   help="also time LAMMPS on the same case (needs hopperjam[lammps])")
    b.set_defaults(func=cmd_bench)

    r = sub.add_parser("run", help="discharge run: avalanches until n_avalanches are recorded",
                       description="Fill the hopper (or start from run.fill_checkpoint), open the "
                                   "orifices and run the discharge protocol (exits put back on "
                                   "top, per-orifice jam detection, arch breaking) until "
                                   "run.n_avalanches avalanches are recorded, run.max_time or "
                                   "run.wall_budget is reached. Results and checkpoints go to "
                                   "DIR/results.sqlite; a killed run continues with "
                                   "hopperjam run --resume DIR.",
                       usage="hopperjam run CONFIG.toml --out DIR [--threads K] [--engine E] "
                             "[--resume] [--quiet]\n       hopperjam run --resume DIR "
                             "[CONFIG.toml] [--threads K] [--engine E] [--quiet]")
    r.add_argument("config", nargs="?", default=None, metavar="CONFIG.toml",
                   help="the config (with --resume and no --out: the run folder DIR)")
    r.add_argument("config2", nargs="?", default=None, help=argparse.SUPPRESS)
    r.add_argument("--out", default=None, metavar="DIR", help="output folder (created if needed)")
    r.add_argument("--resume", action="store_true",
                   help="continue the run in DIR from its last checkpoint (config: CONFIG if "
                        "given, else DIR/config.toml)")
    r.add_argument("--threads", type=int, default=None, metavar="K",
                   help="threads (default: engine.threads, else all cores, with the lammps "
                        "engine 1 per rank; a resumed run keeps its own count unless given, "
                        "for a bit-identical continuation)")
    r.add_argument("--engine", choices=["cpu", "lammps", "cuda"], default=None,
                   help="engine of the discharge (default: engine.kind): cpu (numba), lammps "
                        "(LAMMPS in-process, pip install hopperjam[lammps]; also under "
                        "mpirun -np N) or cuda (the GPU replica engine, one replica). The fill "
                        "always runs on the cpu engine")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_run)

    sh = sub.add_parser("show", help="print the avalanche table of a run folder, or the runs "
                                     "of a results database")
    sh.add_argument("dir", metavar="DIR|FILE",
                    help="a run folder (its results.sqlite), or a results database such as "
                         "the validate --avalanches store: one line per run")
    sh.add_argument("--run", type=int, default=None, metavar="N",
                    help="the avalanche table of run N")
    sh.add_argument("--plot", default=None, metavar="FILE",
                    help="also draw the run's timeline (.png, .pdf, .svg, ...): each "
                         "orifice's cumulative exits [grains] against t [tau] since the "
                         "opening with its jams and unjams, and each avalanche's size over "
                         "its span (of a results database: with --run N)")
    sh.set_defaults(func=cmd_show)

    from .validate_cli import add_parser as _validate_parser

    _validate_parser(sub)  # validate (validate_cli.py)

    pr = sub.add_parser("profile", help="flow profiles v, u, T above a single orifice",
                        description="Fill (or start from run.fill_checkpoint), open the single "
                                    "orifice and run the discharge protocol, restarting the flow "
                                    "whenever it jams, sampling the grains in a band above the "
                                    "orifice every profile.dt_s until profile.t_flow tau of flow "
                                    "are accumulated. Writes DIR/profile.csv, profile.png, "
                                    "profile.pdf; checkpoints in DIR/results.sqlite (run the "
                                    "same command again to continue an interrupted run).")
    pr.add_argument("config", metavar="CONFIG.toml")
    pr.add_argument("--out", required=True, metavar="DIR", help="output folder (created if needed)")
    pr.add_argument("--threads", type=int, default=None, metavar="K",
                    help="threads (default: engine.threads, else all cores)")
    pr.add_argument("--quiet", action="store_true", help="no progress bar")
    pr.set_defaults(func=cmd_profile)

    rd = sub.add_parser("render", help="PNG snapshots and movies of a run folder",
                        description="Draw the grains of DIR/trajectory.gsd (written by hopperjam "
                                    "run with output.gsd_every; else DIR/fill.gsd) coloured by "
                                    "speed, frozen particles grey, each orifice marked flowing / "
                                    "jammed / closed. PNG snapshots at --times (default: the last "
                                    "frame; with --movie and no --times, none) and, with "
                                    "--movie, an MP4 (imageio-ffmpeg) or GIF.")
    rd.add_argument("dir", metavar="DIR")
    rd.add_argument("--times", type=float, nargs="+", default=None, metavar="T",
                    help="simulated times [tau] of the snapshots (the nearest frames; one "
                         "outside the trajectory draws its first or last frame, with a "
                         "warning)")
    rd.add_argument("--movie", default=None, metavar="OUT.mp4|OUT.gif",
                    help="also write a movie of every --every-th frame")
    rd.add_argument("--fps", type=float, default=None,
                    help=f"movie frames per second (default {_MOVIE_FPS:g})")
    rd.add_argument("--every", type=int, default=None, metavar="K",
                    help=f"movie: every K-th trajectory frame (default {_MOVIE_EVERY})")
    rd.add_argument("--vmax", type=float, default=None, metavar="V",
                    help="top of the speed colour scale [d/tau] (default: the 99th percentile "
                         "of the grain speeds drawn)")
    rd.add_argument("--out", default=None, metavar="ODIR",
                    help="folder for the PNGs (default: DIR)")
    rd.add_argument("--quiet", action="store_true",
                    help="no progress bar over the movie's frames")
    rd.set_defaults(func=cmd_render)

    c = sub.add_parser("config-docs", help="print the configuration reference (Markdown)")
    c.add_argument("--out", default=None, metavar="FILE", help="write it to FILE (e.g. docs/config.md)")
    c.set_defaults(func=cmd_config_docs)

    from .study_cli import add_parsers as _study_parsers

    _study_parsers(sub)  # study run / profiles, analyze, figures, reproduce (study_cli.py)
    return p


def main(argv=None) -> int:
    """The ``hopperjam`` command; returns its exit status (0; 2 for a user error, one
    line on stderr; 130 after SIGINT and 143 after SIGTERM, each of which stops the
    command as Ctrl-C does, :mod:`hopperjam.stopsignals`)."""
    from . import stopsignals

    # first: a SIGTERM from here on is a Ctrl-C, and one while the command starts up
    # (its imports: numba's take a second) is one line, not a traceback
    previous = stopsignals.install_sigterm()
    _figures_to_files()
    try:
        try:
            args = build_parser().parse_args(argv)
            from .engines.mpi import launcher_rank, launcher_size

            ranks = launcher_size(slurm=False)
        except KeyboardInterrupt:
            print(_INTERRUPTED_EARLY, file=sys.stderr)
            rc = 130
        else:
            if ranks > 1 and args.func is not cmd_run:
                # every rank would run the same command on the same folder: one line, rank 0
                if launcher_rank() == 0:
                    _err(UserError(f"mpirun with {ranks} ranks: only 'hopperjam run' (engine "
                                   f"lammps) runs on several ranks; run 'hopperjam "
                                   f"{args.command}' without mpirun"))
                return EXIT_USER_ERROR
            rc = _run_command(args)
    except KeyboardInterrupt:
        # a second Ctrl-C while the command stopped after the first (in its clean-up or
        # its message): one line and status 130, not a traceback and death by SIGINT
        _interrupted_again()
        rc = 130
    finally:
        stopsignals.restore_sigterm(previous)
    if rc == 130 and stopsignals.terminated():
        return stopsignals.EXIT_TERMINATED
    return rc


def _figures_to_files():
    """The command line draws its figures to files only: matplotlib's Agg backend, for
    this process and the study workers it starts (the library itself picks none). In a
    Python session that already uses pyplot (``main`` called from it), pyplot keeps its
    backend (switching would close its figures)."""
    os.environ["MPLBACKEND"] = "Agg"
    if "matplotlib" in sys.modules and "matplotlib.pyplot" not in sys.modules:
        import matplotlib

        matplotlib.use("Agg")


def _run_command(args) -> int:
    _MADE_DIRS.clear()  # (main called again in one process: this command's folders only)
    rc = _dispatch(args)
    if rc != 0:
        _drop_empty_made()
    return rc


#: what a Ctrl-C or SIGTERM during a command's start-up (before it did anything) says
_INTERRUPTED_EARLY = "hopperjam: interrupted while starting: nothing was done"

#: what a second Ctrl-C, during the clean-up after the first, says
_INTERRUPTED_AGAIN = ("hopperjam: interrupted again while stopping; what was committed is "
                      "kept (the same command again continues from it)")


def _interrupted_again():
    """Say :data:`_INTERRUPTED_AGAIN`, with further Ctrl-Cs ignored while it is said."""
    import signal

    try:
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: nothing to change
        old = None
    try:
        print(_INTERRUPTED_AGAIN, file=sys.stderr)
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)


class _Unset(Exception):
    """Stands for an exception class not imported yet (an interrupt during the imports)."""


def _dispatch(args) -> int:
    FolderInUse = SimulationError = _Unset
    try:
        from .lock import FolderInUse
        try:
            from .engine import SimulationError
        except ImportError:  # pragma: no cover
            SimulationError = RuntimeError
    except KeyboardInterrupt:
        print(_INTERRUPTED_EARLY, file=sys.stderr)
        return 130
    try:
        rc = args.func(args)
        sys.stdout.flush()  # (inside the try: a closed pipe is caught below)
        return rc
    except (HopperjamError, SimulationError, ValueError, FolderInUse) as e:
        # every error hopperjam raises on purpose (hopperjam.errors); other ValueErrors
        return _err(e)
    except MemoryError as e:  # (an input too large for this machine that no check caught)
        return _err(one_line(e))
    except BrokenPipeError:  # (output piped into head, say): stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except OSError as e:  # (FileNotFoundError: "FILE: no such file")
        return _err(one_line(e))
    except Interrupted:
        return 130
    except KeyboardInterrupt:
        # (a command that keeps something says so itself, raising Interrupted)
        if _keeps_nothing(args):
            print(f"hopperjam {args.command}: interrupted (it keeps no results: nothing "
                  f"to continue)", file=sys.stderr)
        else:
            print("hopperjam: interrupted; what was finished is kept (the same command "
                  "again continues from it)", file=sys.stderr)
        return 130


def _keeps_nothing(args) -> bool:
    """Whether the command measures or prints without keeping results that a second
    call would continue from: bench, show, config-docs, and validate's checks and
    --beverloo (only --avalanches keeps a database)."""
    command = getattr(args, "command", None)
    return command in ("bench", "show", "config-docs") or (
        command == "validate" and not getattr(args, "avalanches", False))


if __name__ == "__main__":
    # python -m hopperjam.cli: this file then runs as __main__, a second copy of the module;
    # the other modules raise hopperjam.cli.UserError, which only the package module's
    # main catches (this copy's UserError is another class)
    from hopperjam.cli import main as _main

    sys.exit(_main())
