"""``hopperjam run``: start or resume a discharge run (:meth:`hopperjam.runs.Run.discharge`),
on one process or, with the LAMMPS engine, on the ranks of ``mpirun``."""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from .common import (EXIT_USER_ERROR, PARTIAL_FILL, RESULTS, UserError, _RunProgress,
                     _check_fill_source, _err, _existing_run, _not_a_profile, _out_dir,
                     _say)
from .fill import _fill_summary
from ..runs import CONFIG_FILE, FILL_CHECKPOINT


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
    from ..engines.mpi import World, launcher_size, world

    if launcher_size() <= 1:
        return World(None)
    try:
        return world()
    except RuntimeError as e:
        raise UserError(str(e)) from None


def _engine_kind(args, cfg, world) -> str:
    """The engine of a run: --engine, else engine.kind; checks it can run here."""
    from ..runs import engine_kind

    return engine_kind(args.engine, cfg, world)


def _run_worker(world) -> int:
    """MPI ranks > 0 of ``hopperjam run``: the same protocol on the same (gathered)
    data as rank 0, from the plan rank 0 broadcasts; nothing is written.

    A SIGINT / SIGTERM here is held from the start: while rank 0 fills, it is passed on
    to rank 0, whose fill stops as at its own signal and which then releases this rank;
    in the run, it stops every rank at the next check (``World.agree_stop``). The status
    is then 128 + the signal (130 when the signal reached only other ranks), and rank 0
    alone says what was kept."""
    from ..stopsignals import DeferredStop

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

    from ..engines import convert_engine
    from ..protocol.run import DischargeRun, engine_from_bytes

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
    from ..stopsignals import set_external_stop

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
    from ..config import load_config
    from ..lock import folder_lock
    from ..runs import Run, RunInterrupted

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
        if _existing_run(d) is None and (d / CONFIG_FILE).is_file() and (
                (d / PARTIAL_FILL).is_file() or (d / FILL_CHECKPOINT).is_file()):
            print(f"hopperjam run: --resume {out_arg}: no run stored there yet (stopped during "
                  f"its fill): starting it from {d / 'config.toml'}", file=sys.stderr)
            args.resume, cfg_arg = False, str(d / CONFIG_FILE)
    if args.resume:
        out = Path(out_arg)
        if not out.is_dir():
            raise UserError(f"--resume {out}: no such directory")
        locks.enter_context(folder_lock(out, f"run --resume {out}"))
        _not_a_profile(out, f"--resume {out_arg}")
        if _existing_run(out) is None:
            raise UserError(f"--resume {out}: no run in {out / RESULTS} to resume "
                            f"(start one with hopperjam run CONFIG.toml --out {out})")
        cfg_path = Path(cfg_arg) if cfg_arg is not None else out / CONFIG_FILE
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
        print(f"{e.what}: continue with hopperjam run --resume {e.out}", file=sys.stderr)
        return 130
    except RuntimeError as e:  # (SimulationError, SurfaceError: the run is marked failed)
        raise UserError(str(e)) from None
    _run_summary(out, res)
    return 0


def _run_summary(out, res):
    """The summary of a :meth:`~hopperjam.runs.Run.discharge` call (stdout)."""
    import numpy as np

    from ..stats import mean_with_error
    from ..store import Store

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
    print(f"stopped       {res.reason}" + (f" (continue with hopperjam run --resume {out})"
                                            if res.status == "stopped" else ""))
    if sizes.size:
        mean, err = mean_with_error(sizes)
        se = f"{err:.2f}" if err == err else "n/a"
        print(f"avalanches    {sizes.size}  mean s = {mean:.2f} +- {se} grains "
              f"(standard error; min {sizes.min():.0f}, max {sizes.max():.0f})")
    else:
        print("avalanches    0")
    print(f"exits         {len(exits)}  per orifice: "
          + ", ".join(f"#{o} {int(c)}" for o, c in enumerate(per)))
    g = run.ds.gates
    if g is not None:  # (an orifice schedule, [schedule])
        with Store(out / RESULTS, read_only=True) as store:
            ev = store.events(run_id)
        closes = [sum(1 for e in ev if e[1] == o and e[2] == "close") for o in range(n_or)]
        line = (f"schedule      {run.settings.schedule.kind}: closes per orifice: "
                + ", ".join(f"#{o} {c}" for o, c in enumerate(closes))
                + f"; {sum(g['moved'])} grains put back from the plugs' places")
        if any(g["reopens"]):
            line += f"; {sum(g['reopens'])} jammed orifices reopened"
        print(line)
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
    from ..stats import never_jams_note

    e = run.ds.edges
    note = never_jams_note(e[0][1] - e[0][0], n_or, st.time - run.ds.av_start_time) if e \
        else None
    if note:
        print(f"note          {note}")
    print(f"results       {out / RESULTS} (run {run_id})")


def add_parser(sub):
    """Add the run subcommand to the main parser."""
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
