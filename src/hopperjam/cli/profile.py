"""``hopperjam profile CONFIG.toml --out DIR``: flow profiles v, u, T above a single
orifice (:func:`hopperjam.measure.profile.run_profile`)."""
from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

from ..outpaths import save_atomic
from ..runs import CONFIG_FILE, FILL_CHECKPOINT
from .common import (RESULTS, Interrupted, UserError, _check_fill_source, _not_a_study,
                     _out_dir, _say_if_busy, _set_threads, _stored_runs,
                     check_partial_fill)


def cmd_profile(args) -> int:
    from ..config import load_config
    from ..measure.profile import _check_single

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
    from ..lock import folder_lock

    with folder_lock(out, f"profile --out {out}"):
        from ..measure.profile import PROFILE_RUN

        _not_a_study(out, args.out, "profile")
        if any(name != PROFILE_RUN for _, name in _stored_runs(out)):
            # the profile would overwrite its config.toml and add its run to the database
            raise UserError(f"--out {args.out}: {out / RESULTS} holds a discharge run "
                            f"(hopperjam run), not a profile's: choose another --out")
        return _profile_into(args, cfg, cfg_path, out, threads)


def _profile_into(args, cfg, cfg_path, out, threads) -> int:
    from ..measure.profile import FlowProfile, profile_report, run_profile

    if cfg.run.fill_checkpoint is None and not (out / FILL_CHECKPOINT).is_file():
        check_partial_fill(cfg, cfg.geometry(), out)  # (it fills first)
    _say_if_busy(threads, "profile", args.quiet)
    save_atomic(out / CONFIG_FILE, lambda p: shutil.copyfile(cfg_path, p))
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


def add_parser(sub):
    """Add the profile subcommand to the main parser."""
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
