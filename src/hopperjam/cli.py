"""The ``hopperjam`` command line.

Subcommands:

* ``hopperjam fill CONFIG.toml --out DIR [--threads K]``: fill the configured hopper
  by sedimentation; writes ``DIR/fill.ckpt.npz``, ``DIR/fill.data``, ``DIR/fill.gsd``,
  ``DIR/config.toml`` and prints a summary.
* ``hopperjam bench --data PATH --steps N [--threads K] [--json] [--vs lammps]``:
  time the engine on a LAMMPS data file (plug particles deleted).
* ``hopperjam config-docs [--out FILE]``: the configuration reference (Markdown).

User errors (bad config, geometry, missing or bad files, a failed simulation) are
one line on stderr, ``hopperjam: error: ...``, and exit status 2.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

EXIT_USER_ERROR = 2
EXIT_NOT_SETTLED = 1


class UserError(Exception):
    """An error to report on one line (exit status 2)."""


def _err(msg) -> int:
    text = " ".join(str(msg).split())  # one line
    print(f"hopperjam: error: {text}", file=sys.stderr)
    return EXIT_USER_ERROR


def _set_threads(threads):
    """Apply ``--threads`` to numba's pool; returns the thread count in use."""
    import numba

    avail = numba.config.NUMBA_NUM_THREADS
    if threads is None:
        return numba.get_num_threads()
    if threads < 1:
        raise UserError(f"--threads {threads}: must be >= 1")
    if threads > avail:
        raise UserError(f"--threads {threads}: at most {avail} on this machine "
                        f"(NUMBA_NUM_THREADS)")
    numba.set_num_threads(threads)
    return threads


def _tmp_name(final: Path) -> Path:
    """A temporary name beside ``final`` with the same suffix (numpy appends .npz,
    gsd wants .gsd)."""
    return final.with_name(f".{final.stem}.tmp-{os.getpid()}{final.suffix}")


# ---------------------------------------------------------------------- fill
class _FillProgress:
    """tqdm bar over simulated time [tau], with t, KE per grain and an ETA."""

    def __init__(self, t_max, ke_threshold, disable=None):
        from tqdm import tqdm

        self.t_max = t_max
        self.thr = ke_threshold
        tty = sys.stderr.isatty()
        self.bar = tqdm(total=t_max, unit="tau", desc="fill", disable=disable, dynamic_ncols=True,
                        mininterval=0.5 if tty else 15.0, file=sys.stderr,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.0f} tau "
                                   "[{elapsed}{postfix}]")
        self.t0 = time.perf_counter()
        self.hist = []  # (wall s, log KE)

    def __call__(self, t, ke):
        now = time.perf_counter() - self.t0
        self.hist.append((now, math.log(ke) if ke > 0 else -math.inf))
        self.bar.set_postfix_str(f"t={t:.2f} tau, KE/grain={ke:.3g} mgd, ETA {self._eta(t, now)}",
                                 refresh=False)
        self.bar.update(max(0.0, min(t, self.t_max) - self.bar.n))

    def _eta(self, t, now):
        # upper bound: the wall time to reach t_max at the current pace
        bound = now / t * (self.t_max - t) if t > 0 else math.inf
        # estimate: extrapolate the recent decay of log KE to the threshold
        est = math.inf
        if len(self.hist) >= 4:
            (w0, l0), (w1, l1) = self.hist[-4], self.hist[-1]
            if w1 > w0 and l1 < l0 and math.isfinite(l1):
                est = (math.log(self.thr) - l1) / ((l1 - l0) / (w1 - w0))
        eta = min(bound, max(est, 0.0))
        if not math.isfinite(eta):
            return "?"
        m, s = divmod(int(round(eta)), 60)
        h, m = divmod(m, 60)
        return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"

    def close(self):
        self.bar.close()


def cmd_fill(args) -> int:
    # every module the outputs need, imported before the (long) fill runs
    from . import checkpoint, io  # noqa: F401
    from .config import load_config
    from .fill import fill
    from .io import gsd_writer, lammps_data  # noqa: F401

    cfg_path = Path(args.config)
    cfg = load_config(cfg_path)
    if cfg.engine.kind != "cpu":
        raise UserError(f"engine.kind = {cfg.engine.kind!r}: not available yet (only 'cpu')")
    hopper = cfg.hopper()
    threads = args.threads if args.threads is not None else cfg.engine.threads
    threads = _set_threads(threads)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise UserError(f"--out {out}: not writable")

    f = cfg.fill
    print(f"hopperjam fill: {cfg_path} -> {out}/ (threads {threads})", file=sys.stderr)
    bar = _FillProgress(f.t_max, f.ke_threshold, disable=bool(args.quiet))
    wall0 = time.perf_counter()
    try:
        res = fill(hopper, f.height, params=cfg.contact_params(), seed=f.seed,
                   convention=cfg.grains.mass_convention, density=cfg.density,
                   ke_threshold=f.ke_threshold, t_max=f.t_max,
                   packing_fraction=f.packing_fraction, dilute_spacing=f.dilute_spacing,
                   threads=threads, check_every=f.check_every, hold=f.hold, progress=bar)
    finally:
        bar.close()
    wall = time.perf_counter() - wall0
    _write_fill_outputs(out, cfg_path, res, cfg, wall)

    st = res.state
    summary = {
        "grains": int(res.n_grains),
        "particles": int(st.n),
        "fill_height_d": float(res.fill_height),
        "target_height_d": float(f.height),
        "ke_per_grain_mgd": float(res.ke_per_grain),
        "settled": bool(res.settled),
        "time_tau": float(res.time),
        "steps": int(st.step),
        "wall_s": wall,
    }
    status = "settled" if res.settled else f"NOT settled (KE/grain above {f.ke_threshold:g} mgd at t_max)"
    print(f"grains        {summary['grains']}  (+ {st.n - res.n_grains} wall/plug particles)")
    print(f"fill height   {res.fill_height:.2f} d  (target {f.height:g} d)")
    print(f"KE per grain  {res.ke_per_grain:.3g} mgd  ({status})")
    print(f"time          {res.time:.3f} tau  ({st.step} steps, {wall:.1f} s wall)")
    print(f"wrote         {out}/fill.ckpt.npz fill.data fill.gsd config.toml")
    if not res.settled:
        print(f"hopperjam: warning: the packing did not settle within fill.t_max = {f.t_max:g} tau; "
              f"raise fill.t_max or fill.ke_threshold", file=sys.stderr)
        return EXIT_NOT_SETTLED
    return 0


def _write_fill_outputs(out: Path, cfg_path: Path, res, cfg, wall):
    """Write every output under a temporary name first, then rename them all, so a
    failure leaves the files already in ``out`` as they were."""
    from .checkpoint import save_checkpoint
    from .io.gsd_writer import GSDWriter
    from .io.lammps_data import write_data

    finals = {k: out / k for k in ("fill.ckpt.npz", "fill.data", "fill.gsd", "config.toml")}
    tmps = {k: _tmp_name(p) for k, p in finals.items()}
    extra = {
        "command": "fill",
        "config_file": str(cfg_path),
        "config_text": cfg_path.read_text(),
        "settled": bool(res.settled),
        "fill_height": float(res.fill_height),
        "ke_per_grain": float(res.ke_per_grain),
        "time": float(res.time),
        "n_grains": int(res.n_grains),
        "wall_s": float(wall),
    }
    try:
        save_checkpoint(tmps["fill.ckpt.npz"], res.engine, rng=None, extra=extra)
        if not tmps["fill.ckpt.npz"].exists():
            raise UserError(f"checkpoint was not written to {tmps['fill.ckpt.npz']}")
        write_data(tmps["fill.data"], res.state, title=f"hopperjam fill of {cfg_path.name}")
        with GSDWriter(tmps["fill.gsd"], "w") as w:
            w.write(res.state)
        shutil.copyfile(cfg_path, tmps["config.toml"])
        for k in finals:
            os.replace(tmps[k], finals[k])
    finally:
        for p in tmps.values():
            if p.exists():
                p.unlink()


# --------------------------------------------------------------------- bench
def cmd_bench(args) -> int:
    if args.steps < 1:
        raise UserError(f"--steps {args.steps}: must be >= 1")
    if args.warmup < 0:
        raise UserError(f"--warmup {args.warmup}: must be >= 0")
    data = Path(args.data)
    if not data.is_file():
        raise UserError(f"--data {data}: no such file")
    if args.vs is not None:
        return _bench_vs(args, data)

    from .engine import ContactParams, Engine
    from .io.lammps_data import read_data
    from .state import PLUG

    threads = _set_threads(args.threads)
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
    rows = lammps_ref.compare_speed(data_path=data, nsteps=args.steps, threads=(k,),
                                    warmup=args.warmup)
    if args.json:
        print(json.dumps(rows[0] if len(rows) == 1 else rows))
    elif hasattr(lammps_ref, "format_table"):
        print(lammps_ref.format_table(rows))
    else:
        print(json.dumps(rows, indent=1))
    return 0


# --------------------------------------------------------------- config-docs
def cmd_config_docs(args) -> int:
    from .config import config_markdown

    text = config_markdown() + "\n"
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = Path(args.out)
    tmp = _tmp_name(out)
    tmp.write_text(text)
    os.replace(tmp, out)
    print(f"wrote {out}", file=sys.stderr)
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
    b.add_argument("--data", required=True, metavar="PATH")
    b.add_argument("--steps", type=int, required=True, metavar="N")
    b.add_argument("--threads", type=int, default=None, metavar="K", help="default: all cores")
    b.add_argument("--warmup", type=int, default=300, metavar="W",
                   help="untimed steps first (default 300)")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("--vs", choices=["lammps"], default=None,
                   help="also time LAMMPS on the same case (needs hopperjam[lammps])")
    b.set_defaults(func=cmd_bench)

    c = sub.add_parser("config-docs", help="print the configuration reference (Markdown)")
    c.add_argument("--out", default=None, metavar="FILE", help="write it to FILE (e.g. docs/config.md)")
    c.set_defaults(func=cmd_config_docs)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from .engine import SimulationError
    except ImportError:  # pragma: no cover
        SimulationError = RuntimeError
    try:
        return args.func(args)
    except (UserError, SimulationError, ValueError) as e:
        # ConfigError, GeometryError and DataFileError are ValueErrors
        return _err(e)
    except FileNotFoundError as e:
        return _err(f"{e.filename}: no such file")
    except OSError as e:
        name = f"{e.filename}: " if getattr(e, "filename", None) else ""
        return _err(f"{name}{e.strerror or e}")
    except KeyboardInterrupt:
        print("hopperjam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
