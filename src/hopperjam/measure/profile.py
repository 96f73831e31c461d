"""Flow profiles above an orifice: v(x), u(x), T(x) (Kunte, Doshi & Orpe, Fig. 3c-e).

From the per-bin sums of a :class:`~hopperjam.measure.sampler.FlowSampler` (counts and
sums of c_x, c_z, their squares, sigma_x, sigma_z and their squares over grains in a
band above the orifice and over flowing samples), with <.> the average over all
grain-samples of a bin:

* mean velocity  v(x) = sqrt(<c_x>^2 + <c_z>^2)                       [d/tau]
* r.m.s. velocity u(x) = sqrt(var c_x + var c_z)                        [d/tau]
* r.m.s. normal stress T(x) = sqrt(var sigma_x + var sigma_z)           [mg/d]

(var q = <q^2> - <q>^2), x the distance from the orifice centre [d] (the two halves
folded; the paper shows the right half). Error bars: the standard error of the
per-block values over the sampler's blocks of equal flowing time,
std(ddof=1) / sqrt(n_blocks).

:class:`FlowProfile` is the compute object; :func:`run_profile` the
``hopperjam profile`` run (a single-orifice discharge with the sampler until a
flowing-time target); :func:`profile_report` the validation printout.

CSV format (read by the studies work; keep it): comment lines ``# key = value``
(at least D, band_center, band_height, bin_width, flowing_time, n_blocks), then the
header ``x,n,v,v_err,u,u_err,T,T_err`` with x the bin centre distance from the
orifice centre [d], n the number of grain-samples in the bin, v, u [d/tau], T [mg/d].
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from ..outpaths import durable_replace, save_atomic
from ..protocol.discharge import Discharge, DischargeState
from ..protocol.run import DischargeRun, engine_from_bytes
from ..protocol.schedule import Operation, Periodic
from .sampler import QUANTITIES, FlowSampler, ProfileAccumulator

CSV_COLUMNS = ("x", "n", "v", "v_err", "u", "u_err", "T", "T_err")
REQUIRED_META = ("D", "band_center", "band_height", "bin_width", "flowing_time", "n_blocks")
LABELS = {"v": ("v", "mean velocity v [d/tau]"), "u": ("u", "r.m.s. velocity u [d/tau]"),
          "T": ("T", "r.m.s. normal stress T [mg/d]")}
#: the distances at which the validation printout reports u/v [d] (the paper: ~100 at 45 d)
REPORT_X = (10.0, 20.0, 45.0)


def profile_values(sums):
    """(v, u, T) per bin from sums (9, n_bins) (rows as :data:`QUANTITIES`); NaN
    where a bin is empty."""
    s = np.asarray(sums, np.float64)
    n = s[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(n > 0, 1.0 / n, np.nan)
        mcx, mcz = s[1] * inv, s[2] * inv
        vcx, vcz = s[3] * inv - mcx * mcx, s[4] * inv - mcz * mcz
        msx, msz = s[5] * inv, s[6] * inv
        vsx, vsz = s[7] * inv - msx * msx, s[8] * inv - msz * msz
        v = np.sqrt(mcx * mcx + mcz * mcz)
        u = np.sqrt(np.maximum(vcx + vcz, 0.0))
        T = np.sqrt(np.maximum(vsx + vsz, 0.0))
    return v, u, T


class FlowProfile:
    """Profiles v, u, T along x from a sampler's accumulators (a compute object).

    Constructor: the band and bin settings expected [d] (``None``: take the
    sampler's); :meth:`compute` checks that they match the data. Properties after
    :meth:`compute`: ``x`` (bin centres, distance from the orifice centre [d]),
    ``n`` (grain-samples per bin), ``v, u`` [d/tau], ``T`` [mg/d] and their errors
    ``v_err, u_err, T_err``, ``flowing_time`` [tau], ``n_blocks``, ``meta`` (dict).
    """

    def __init__(self, band_center=None, band_height=None, bin_width=None, x_max=None):
        self.band_center = band_center
        self.band_height = band_height
        self.bin_width = bin_width
        self.x_max = x_max
        self._r = None

    # ------------------------------------------------------------- compute
    def compute(self, source, settings=None):
        """Compute from a :class:`FlowSampler`, or from a
        :class:`~hopperjam.measure.sampler.ProfileAccumulator` with its ``settings``
        dict (D, band_center, band_height, bin_width, x_max, ...). Returns self."""
        if isinstance(source, FlowSampler):
            acc, settings = source.acc, source.settings()
        elif isinstance(source, ProfileAccumulator):
            if settings is None:
                raise ValueError("FlowProfile.compute(accumulator): give its settings too")
            acc = source
        else:
            raise TypeError(f"FlowProfile.compute: expected a FlowSampler or a "
                            f"ProfileAccumulator, got {type(source).__name__}")
        for key in ("band_center", "band_height", "bin_width"):
            want = getattr(self, key)
            if want is not None and not math.isclose(want, settings[key], rel_tol=1e-12):
                raise ValueError(f"FlowProfile: {key} = {want:g} d, but the data were "
                                 f"sampled with {settings[key]:g} d")
        bw = float(settings["bin_width"])
        nb = acc.n_bins
        x = bw * np.arange(nb)
        keep = np.ones(nb, bool) if self.x_max is None else x <= self.x_max + 1e-9
        tot = acc.total()[:, keep]
        v, u, T = profile_values(tot)
        errs = []
        blocks = [b[:, keep] for b in acc.blocks]
        per_block = [profile_values(b) for b in blocks]
        for k in range(3):
            err = np.full(int(keep.sum()), np.nan)
            if len(blocks) >= 2:
                vals = np.array([pb[k] for pb in per_block])  # (blocks, bins)
                for j in range(vals.shape[1]):
                    col = vals[:, j][np.isfinite(vals[:, j])]
                    if col.size >= 2:
                        err[j] = col.std(ddof=1) / math.sqrt(col.size)
            errs.append(err)
        meta = dict(settings)
        meta.update(flowing_time=acc.flowing_time, n_blocks=len(acc.blocks),
                    n_samples=acc.n_samples)
        if self.x_max is not None:
            meta["x_max"] = min(float(self.x_max), float(settings.get("x_max", self.x_max)))
        self._r = dict(x=x[keep], n=tot[0].astype(np.int64), v=v, u=u, T=T, v_err=errs[0],
                       u_err=errs[1], T_err=errs[2], meta=meta)
        return self

    def _get(self, key):
        if self._r is None:
            raise RuntimeError("FlowProfile: not computed yet (call .compute() or "
                               "FlowProfile.from_csv())")
        return self._r[key]

    x = property(lambda self: self._get("x"))
    n = property(lambda self: self._get("n"))
    v = property(lambda self: self._get("v"))
    u = property(lambda self: self._get("u"))
    T = property(lambda self: self._get("T"))
    v_err = property(lambda self: self._get("v_err"))
    u_err = property(lambda self: self._get("u_err"))
    T_err = property(lambda self: self._get("T_err"))
    meta = property(lambda self: self._get("meta"))
    flowing_time = property(lambda self: float(self._get("meta")["flowing_time"]))
    n_blocks = property(lambda self: int(self._get("meta")["n_blocks"]))

    def at(self, quantity, x):
        """``quantity`` ('v', 'u', 'T') in the bin nearest to x [d]."""
        k = int(np.argmin(np.abs(self.x - x)))
        return float(getattr(self, quantity)[k])

    def normalised(self, quantity):
        """``quantity`` divided by its value at x = 0 (the first bin)."""
        q = getattr(self, quantity)
        return q / q[0]

    # ----------------------------------------------------------------- I/O
    def to_csv(self, path):
        """Write the table (see the module docstring for the format) atomically."""
        path = Path(path)
        meta = self.meta
        lines = [f"# {k} = {_fmt_meta(v)}" for k, v in meta.items()]
        lines.append(",".join(CSV_COLUMNS))
        for k in range(len(self.x)):
            row = [self.x[k], int(self.n[k]), self.v[k], self.v_err[k], self.u[k],
                   self.u_err[k], self.T[k], self.T_err[k]]
            lines.append(",".join(str(int(c)) if i == 1 else repr(float(c))
                                  for i, c in enumerate(row)))
        return save_atomic(path, lambda p: Path(p).write_text("\n".join(lines) + "\n"))

    @classmethod
    def from_csv(cls, path):
        """Read a table written by :meth:`to_csv` (a computed profile)."""
        path = Path(path)
        meta, rows, header = {}, [], None
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as e:
            raise ValueError(f"{path}: not a profile table (not UTF-8 text: {e.reason} at "
                             f"byte {e.start})") from None
        for i, ln in enumerate(text.splitlines(), 1):
            if ln.startswith("#"):
                k, _, v = ln[1:].partition("=")
                meta[k.strip()] = _parse_meta(v.strip())
            elif header is None and ln.strip():
                header = tuple(c.strip() for c in ln.split(","))
                if header != CSV_COLUMNS:
                    raise ValueError(f"{path}: header {','.join(header)!r} is not "
                                     f"{','.join(CSV_COLUMNS)!r}")
            elif ln.strip():
                cells = ln.split(",")
                try:
                    if len(cells) != len(CSV_COLUMNS):
                        raise ValueError(f"{len(cells)} values, not {len(CSV_COLUMNS)}")
                    rows.append([float(c) for c in cells])
                except ValueError as e:
                    raise ValueError(f"{path}: line {i}: {e}") from None
        missing = [k for k in REQUIRED_META if k not in meta]
        if header is None or missing:
            raise ValueError(f"{path}: not a hopperjam profile table"
                             + (f" (missing {', '.join(missing)})" if missing else ""))
        if not rows:
            raise ValueError(f"{path}: a profile table without rows")
        a = np.array(rows, np.float64).reshape(-1, len(CSV_COLUMNS))
        p = cls(meta["band_center"], meta["band_height"], meta["bin_width"], meta.get("x_max"))
        p._r = {c: a[:, i] for i, c in enumerate(CSV_COLUMNS)}
        p._r["n"] = p._r["n"].astype(np.int64)
        p._r["meta"] = meta
        return p

    # ----------------------------------------------------------------- plot
    def plot(self, ax=None, quantity="v", normalise=False, label=None, **kw):
        """Plot ``quantity`` ('v', 'u' or 'T') against x with its error bars; with
        ``normalise`` divided by its value at x = 0. Returns the matplotlib Axes."""
        import matplotlib.pyplot as plt

        if quantity not in LABELS:
            raise ValueError(f"quantity = {quantity!r}: must be one of {tuple(LABELS)}")
        if ax is None:
            _, ax = plt.subplots()
        q = getattr(self, quantity)
        e = getattr(self, quantity + "_err")
        if normalise:
            q, e = q / q[0], e / q[0]
        if label is None:
            label = f"D = {self.meta['D']:g} d"
        ax.errorbar(self.x, q, yerr=np.where(np.isfinite(e), e, 0.0), marker="o", ms=3,
                    capsize=2, label=label, **kw)
        sym, name = LABELS[quantity]
        ax.set_xlabel("x [d]")
        ax.set_ylabel(f"{sym}(x) / {sym}(0)" if normalise else name)
        ax.set_yscale("log")
        return ax


def _fmt_meta(v):
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _parse_meta(s):
    for conv in (int, float):
        try:
            return conv(s)
        except ValueError:
            pass
    return s


def profile_figure(profiles, labels=None):
    """Fig. 3c-e style: v, u, T against x (top row) and the same normalised by their
    x = 0 values (bottom row), one curve per profile. Returns the Figure."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5), constrained_layout=True)
    for k, p in enumerate(profiles):
        lab = None if labels is None else labels[k]
        for c, q in enumerate("vuT"):
            p.plot(axes[0, c], q, label=lab)
            p.plot(axes[1, c], q, normalise=True, label=lab)
    p0 = profiles[0]
    m = p0.meta
    fig.suptitle(f"band {m['band_height']:g} d high centred {m['band_center']:g} d above the "
                 f"bottom, bins {m['bin_width']:g} d; flowing time "
                 + ", ".join(f"{p.flowing_time:.1f}" for p in profiles) + " tau")
    axes[0, 0].legend()
    return fig


def save_figure(fig, stem):
    """Save ``fig`` as STEM.png and STEM.pdf (each written to a temporary name and
    renamed). Returns the two paths."""
    stem = Path(stem)
    out = []
    for ext in ("png", "pdf"):
        out.append(save_atomic(stem.with_suffix(f".{ext}"), lambda p: fig.savefig(p, dpi=130)))
    return out


# ---------------------------------------------------------------- validation
def profile_report(profiles, names=None):
    """The validation printout: u/v at x = 10, 20, 45 d (or the largest x there is),
    whether v decays faster than u and T (their values at the largest x, normalised
    by x = 0), and for several profiles how well the normalised curves collapse.
    Returns (text, ok) with ok = v decays faster than u and T in every profile. u/v
    comes with its standard error, or as a lower bound where v is not resolved from 0
    (:func:`hopperjam.analysis.core.velocity_ratio`)."""
    from ..stats import format_ratio, velocity_ratio

    lines = []
    ok = True
    for k, p in enumerate(profiles):
        name = names[k] if names else f"D = {p.meta['D']:g} d"
        xm = float(p.x[np.isfinite(p.v) & (p.n > 0)].max())
        lines.append(f"{name}: D = {p.meta['D']:g} d, flowing time {p.flowing_time:.2f} tau, "
                     f"{p.n_blocks} blocks, bins to x = {xm:g} d")
        shown = set()
        for x in REPORT_X:
            xx = min(x, xm)
            if xx in shown:
                continue
            shown.add(xx)
            v, ve = p.at("v", xx), p.at("v_err", xx)
            ratio = velocity_ratio(p.at("u", xx), p.at("u_err", xx), v, ve)
            note = "" if xx == x else (f"  (x = {', '.join(f'{r:g}' for r in REPORT_X if r > xm)}"
                                      f" d not reached: largest x = {xm:g} d)")
            lines.append(f"  u/v at x = {xx:>4g} d: "
                         f"{format_ratio(dict(ratio, v=v, v_err=ve)):>8}{note}")
        kx = int(np.argmin(np.abs(p.x - xm)))
        nv, nu, nT = (p.normalised(q)[kx] for q in "vuT")
        faster = bool(nv < nu and nv < nT)
        ok &= faster
        lines.append(f"  at x = {xm:g} d: v/v(0) = {nv:.3g}, u/u(0) = {nu:.3g}, "
                     f"T/T(0) = {nT:.3g}: v decays faster than u and T: "
                     f"{'yes' if faster else 'NO'}")
        lines.append("  paper: u/v about 100 by x = 45 d, for every D")
    if len(profiles) > 1:
        xm = min(float(p.x.max()) for p in profiles)
        xs = np.arange(0.0, xm + 1e-9, max(1.0, xm / 5.0))
        for q in "vuT":
            vals = np.array([[p.normalised(q)[int(np.argmin(np.abs(p.x - x)))] for x in xs]
                             for p in profiles])
            spread = np.nanmax(vals, axis=0) / np.nanmin(vals, axis=0)
            lines.append(f"collapse of {q}/{q}(0) across D: max/min at x = "
                         + ", ".join(f"{x:g}: {s:.2f}" for x, s in zip(xs, spread)))
    return "\n".join(lines), ok


# ----------------------------------------------------------------------- run
from ..runs import FILL_CHECKPOINT, PROFILE_RUN, RESULTS  # noqa: E402,F401  (the folder's names, once)


def _stderr_line(line):
    """A line of the fill (it continues an interrupted one, or was interrupted) on stderr."""
    print(line, file=sys.stderr)


def default_x_max(hopper, bin_width):
    """Largest bin centre [d] with both halves inside the hopper: the distance from the
    orifice centre to the nearer side wall less half a grain, floored to bins."""
    c = float(hopper.orifice_centers()[0])
    near = min(c, hopper.width - c) - 0.5
    return bin_width * math.floor(near / bin_width + 1e-9)


def _check_single(cfg):
    from ..config import ConfigError

    n = cfg.hopper.n_orifices
    centers = cfg.hopper.centers
    if n != 1 or (centers is not None and len(centers) != 1):
        raise ConfigError(f"config error: hopper.n_orifices = {n}: hopperjam profile needs a "
                          f"hopper with a single orifice", field="hopper.n_orifices")


def _config_json(cfg):
    return json.dumps(cfg.model_dump(mode="json", by_alias=True), sort_keys=True)


#: config sections that must not change when a profile run is resumed (profile.t_flow may)
_FIXED = ("grains", "contact", "hopper", "fill", "protocol")
_FIXED_PROFILE = ("dt_s", "band_center", "band_height", "bin_width", "x_max", "velocity",
                  "max_jump", "n_blocks")


def _start_engine(cfg, out, threads, progress, config_path):
    """The filled hopper: run.fill_checkpoint, else DIR/fill.ckpt.npz of an earlier
    start, else a fresh fill (saved to DIR/fill.ckpt.npz). A fill from a file is
    checked as a run checks it (:func:`hopperjam.runs.load_fill_source`)."""
    from ..checkpoint import save_checkpoint
    from ..errors import UserError
    from ..runs import drop_partial as _drop_partial
    from ..runs import fill_from_config, load_fill_source

    fill_ck = out / FILL_CHECKPOINT
    src = cfg.run.fill_checkpoint_path(config_path)
    if src is not None:
        if not Path(src).is_file():
            raise UserError(f"run.fill_checkpoint = {cfg.run.fill_checkpoint!r}: no such file "
                            f"({src})")
        return load_fill_source(src, cfg, threads)
    if fill_ck.is_file():
        return load_fill_source(fill_ck, cfg, threads, what="the fill")
    f = cfg.fill
    res = fill_from_config(cfg, cfg.geometry(), threads, quiet=not progress, out=out,
                           note=_stderr_line)
    if not res.settled:
        raise UserError(f"the fill did not settle within fill.t_max = {f.t_max:g} tau (raise "
                        f"fill.t_max or fill.ke_threshold)")
    save_atomic(fill_ck, lambda p: save_checkpoint(
        p, res.engine, rng=None, extra={"command": "profile fill",
                                        "config_json": _config_json(cfg)}))
    _drop_partial(out)
    return res.engine


class _Bar:
    """tqdm bar over flowing time [tau] (ETA from tqdm's rate), with the restarts."""

    def __init__(self, total, initial, disable):
        from tqdm import tqdm

        tty = sys.stderr.isatty()
        self.bar = tqdm(total=total, initial=initial, unit="tau", desc="profile",
                        disable=disable, dynamic_ncols=True, file=sys.stderr,
                        mininterval=0.5 if tty else 15.0,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.1f} tau "
                                   "flowing [{elapsed}<{remaining}{postfix}]")
        self.sampler = self.run = None
        self.last = -math.inf
        self.every = 0.5 if tty else 15.0

    def on_check(self, sim):
        now = time.monotonic()
        if now - self.last < self.every or self.sampler is None:
            return
        self.last = now
        self._show()

    def _show(self):
        t = min(self.sampler.flowing_time, self.bar.total)
        self.bar.set_postfix_str(f"restarts {self.run.ds.avalanche}, "
                                 f"exits {self.run.ds.total_exits}", refresh=False)
        self.bar.update(t - self.bar.n)

    def close(self):
        if self.sampler is not None:  # its last line says where the run stopped
            self._show()
        self.bar.close()


def run_profile(cfg, out, threads=None, progress=True, config_path=None) -> Path:
    """The ``hopperjam profile`` run: flow profiles above the single orifice of ``cfg``.

    Fills the hopper (or starts from ``run.fill_checkpoint``, or the
    ``DIR/fill.ckpt.npz`` of an earlier start), opens the orifice and runs the
    discharge protocol -- which restarts the flow by breaking the arch whenever the
    orifice jams -- with a :class:`FlowSampler` until ``profile.t_flow`` tau of
    flowing time are accumulated (or ``run.wall_budget`` seconds pass: then run it
    again to continue). Checkpoints (engine, protocol, sampler) go to
    ``DIR/results.sqlite`` every ``run.checkpoint_every`` s; a second call with the
    same DIR continues from the last one (``profile.t_flow`` may be raised).
    Writes ``DIR/profile.csv``, ``DIR/profile.png`` and ``DIR/profile.pdf``
    (and ``DIR/samples.npz`` with ``profile.keep_samples``). Returns the CSV path.

    Only a hopper with one orifice is accepted (``hopper.n_orifices = 1``): the
    profile of a lone orifice is what Fig. 3c-e shows.
    """
    import numba

    from ..errors import UserError
    from ..runs import code_version
    from ..runs import compare_configs as _compare_configs
    from ..config import parse_config
    from ..store import Store

    _check_single(cfg)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pc = cfg.profile
    hopper = cfg.geometry()
    if threads is None:
        threads = cfg.engine.threads or numba.config.NUMBA_NUM_THREADS
    numba.set_num_threads(int(threads))
    if cfg.schedule is not None:
        raise UserError("[schedule]: hopperjam profile keeps its orifice open; remove the "
                        "schedule section for a profile")
    settings = cfg.protocol.discharge_settings()
    rc = cfg.run
    store = Store(out / RESULTS)
    try:
        run_id = store.find_run(PROFILE_RUN)
        ck = store.checkpoint(run_id) if run_id is not None else None
        bar = None  # drawn once the run exists: not above the fill's bar, nor after its
        # interrupt line (a bar left open is drawn again when it is collected)
        kw = dict(n_avalanches=10 ** 12, wall_budget=rc.wall_budget,
                  checkpoint_every_s=rc.checkpoint_every,
                  on_check=lambda sim: bar.on_check(sim))
        if ck is not None:
            old = parse_config(json.loads(store.run_info(run_id)["config"]),
                               path=f"{out / RESULTS} (runs.config)")
            _compare_configs(old, cfg, _FIXED, f"{out}: the profile run there was made with "
                             f"different settings")
            for key in _FIXED_PROFILE:
                a, b = getattr(old.profile, key), getattr(pc, key)
                if a != b:
                    raise UserError(f"{out}: the profile run there was made with different "
                                    f"settings: profile.{key} = {a!r} there, {b!r} in this config")
            if old.run.seed != rc.seed:
                raise UserError(f"{out}: the profile run there was made with run.seed = "
                                f"{old.run.seed}, this config has {rc.seed}")
            run = _ProfileRun.resume(store, run_id, settings, hopper.width, threads=threads, **kw)
            sampler = FlowSampler.from_json(run.extra["profile"], run.ds)
        else:
            eng = _start_engine(cfg, out, threads, progress, config_path)
            if run_id is None:
                run_id = store.new_run(PROFILE_RUN, _config_json(cfg), rc.seed, code_version())
            run = _ProfileRun(eng, hopper.orifice_edges(), hopper.width, settings, store, run_id,
                              np.random.default_rng(rc.seed), **kw)
            dt = cfg.contact.dt
            x_max = pc.x_max if pc.x_max is not None else default_x_max(hopper, pc.bin_width)
            sampler = FlowSampler(run.ds, 0, int(round(pc.dt_s / dt)), dt,
                                  band_center=pc.band_center, band_height=pc.band_height,
                                  bin_width=pc.bin_width, x_max=x_max,
                                  block_time=pc.t_flow / pc.n_blocks, velocity=pc.velocity,
                                  max_jump=pc.max_jump, keep_samples=pc.keep_samples)
        run.attach(sampler, pc.t_flow)
        bar = _Bar(pc.t_flow, 0.0, disable=not progress)
        bar.sampler, bar.run = sampler, run
        bar.bar.update(min(sampler.flowing_time, pc.t_flow))
        if ck is None:
            run.commit()
        wall0 = time.monotonic()
        if not sampler.reached(pc.t_flow):
            # the run commits where it stops (its target, its budget, or a Ctrl-C /
            # SIGTERM held to its next check); after an error inside a step it does not,
            # and the last checkpoint, taken between steps, stays the one to resume from
            try:
                run.run()
            finally:
                bar.close()
        else:
            bar.close()
        done = sampler.reached(pc.t_flow)
        store.set_status(run_id, "done" if done else "stopped")
        run.wall = time.monotonic() - wall0
    finally:
        store.close()
    prof = FlowProfile(pc.band_center, pc.band_height, pc.bin_width).compute(sampler)
    prof.meta.update(t_flow_target=pc.t_flow, complete=int(done), restarts=run.ds.avalanche,
                     exits=run.ds.total_exits, dropped_jumps=sampler.dropped_jumps)
    csv = prof.to_csv(out / "profile.csv")
    fig = profile_figure([prof])
    save_figure(fig, out / "profile")
    import matplotlib.pyplot as plt

    plt.close(fig)
    if pc.keep_samples:
        tmp = out / f".samples.tmp-{os.getpid()}.npz"
        np.savez(tmp, times=np.array([t for t, _ in sampler.samples]),
                 sums=np.array([s for _, s in sampler.samples]).reshape(
                     -1, len(QUANTITIES), sampler.n_bins),
                 quantities=np.array(QUANTITIES), bin_width=sampler.bin_width)
        durable_replace(tmp, out / "samples.npz")
    if not done:
        print(f"hopperjam profile: stopped by run.wall_budget at {sampler.flowing_time:.2f} of "
              f"{pc.t_flow:g} tau flowing; run it again with the same --out to continue",
              file=sys.stderr)
    return csv


class _FlowStop(Operation):
    """Stop the simulation once the sampler holds ``target`` tau of flowing time."""

    def __init__(self, sampler, target):
        self.sampler, self.target = sampler, float(target)
        self.trigger = Periodic(sampler.period)

    def act(self, sim):
        if self.sampler.reached(self.target):
            sim.stop()


class _ProfileRun(DischargeRun):
    """A :class:`~hopperjam.protocol.run.DischargeRun` with a flow sampler, whose
    checkpoints carry the sampler's accumulators too (``extra["profile"]``)."""

    extra = {}
    sampler = None

    def attach(self, sampler, target):
        """Insert the sampler right after the protocol's Discharge operation (it reads
        that step's decisions) and the flowing-time stop before the checkpoint; the
        sampler accumulates at most ``target`` tau."""
        sampler.limit = float(target)
        ops = self.sim.operations
        k = next(i for i, op in enumerate(ops) if isinstance(op, Discharge))
        ops.insert(k + 1, sampler)
        ops.insert(len(ops) - 1, _FlowStop(sampler, target))
        self.sampler = sampler

    def checkpoint_extra(self):
        extra = {"discharge": self.ds.to_json()}
        if self.sampler is not None:
            extra["profile"] = self.sampler.to_json()
        return extra

    @classmethod
    def resume(cls, store, run_id, settings, width, threads=None, **kw):
        ck = store.checkpoint(run_id)
        engine, rng, extra = engine_from_bytes(ck[2], threads=threads)
        ds = DischargeState.from_json(extra["discharge"])
        run = cls(engine, ds.edges, width, settings, store, run_id, rng, ds=ds, **kw)
        run.extra = extra
        return run
