"""Flow sampling above one orifice, accumulated on the fly (Kunte, Doshi & Orpe, Fig. 3c-e).

Every ``dt_s`` tau (the paper: 0.0025 tau, i.e. every 100 steps of 2.5e-5 tau) a
:class:`FlowSampler` takes one sample of the grains whose centres lie in a band
``band_height`` high centred ``band_center`` above the bottom (z = 0 is the centre
line of the bottom row, the protocol's exit line), at horizontal distances up to
``x_max`` from the orifice centre x_c:

* velocity c = (r(t) - r(t - dt_s)) / dt_s, from the displacement between two
  successive samples (the paper's definition), or the instantaneous velocity
  (``velocity="instantaneous"``) [d/tau];
* normal stresses sigma_x, sigma_z from the contact virial
  (:mod:`hopperjam.measure.stress`; LAMMPS' ``compute stress/atom`` / area) [mg/d].

Bins: ``bin_width`` wide, centred at distances X_k = k * bin_width (k = 0, 1, ...)
from x_c, the two halves folded onto each other: bin k holds the grains with
|x - x_c| in [X_k - w/2, X_k + w/2) (bin 0: |x - x_c| < w/2). Folding mirrors the
left half onto the right, so the horizontal velocity of a grain left of the centre
enters with its sign flipped (c_x -> -c_x); sigma_x and sigma_z are unchanged by the
mirror.

Per bin the sampler accumulates counts and sums of c_x, c_z, c_x^2, c_z^2,
sigma_x, sigma_z, sigma_x^2, sigma_z^2 over grains and samples (no sample is stored
unless ``keep_samples``), in blocks of ``block_time`` tau of flowing time (for
error bars, :class:`hopperjam.measure.profile.FlowProfile`).

What counts (``act``):

* only grains (not frozen particles) present at both samples, whose displacement
  between them is below ``max_jump`` [d]: grains put back at the top by the protocol
  (exits, arch breaking) jump by many d in one interval and are left out of it;
* only samples taken while the orifice flows. The protocol confirms a jam late
  (``t_quiet`` after the last exit) and dates it at the last exit; so a sample is
  held back until an exit through the orifice at or after its time shows the flow
  was still on (then it is accumulated), or the orifice is found jammed (then the
  held samples, all later than the jam time, are dropped). A restart after an
  avalanche (all orifices jammed, arches broken) drops them too, and the sample at
  the restart step (its interval lies inside the jam);
* the flowing time is the number of accumulated samples times ``dt_s``; with
  ``limit`` set, samples beyond that flowing time are not accumulated but stay held
  (held samples are confirmed in batches, so a run would otherwise overshoot its
  target; a continued run with a higher limit takes them up where an uninterrupted
  one would have).
"""
from __future__ import annotations

import math

import numpy as np

from ..protocol.schedule import Operation, Periodic
from ..state import GRAIN
from .stress import grain_stress

#: the accumulated quantities, rows of a (9, n_bins) sums array
QUANTITIES = ("n", "cx", "cz", "cx2", "cz2", "sx", "sz", "sx2", "sz2")
VELOCITIES = ("displacement", "instantaneous")


def bin_sums(dx, cx, cz, sx, sz, bin_width, n_bins):
    """Per-bin sums of one sample, shape (9, n_bins) in the order of :data:`QUANTITIES`.

    ``dx`` (M,): signed horizontal distances from the orifice centre [d]; ``cx, cz``
    (M,) velocities [d/tau] (``cx`` as measured: it is mirrored here for dx < 0);
    ``sx, sz`` (M,) normal stresses [mg/d]. Grains beyond the last bin are ignored.
    """
    dx = np.asarray(dx, np.float64)
    k = np.floor(np.abs(dx) / bin_width + 0.5).astype(np.int64)
    ok = k < n_bins
    k = k[ok]
    cxf = np.where(dx < 0.0, -np.asarray(cx, np.float64), cx)[ok]
    cz = np.asarray(cz, np.float64)[ok]
    sx = np.asarray(sx, np.float64)[ok]
    sz = np.asarray(sz, np.float64)[ok]
    out = np.empty((len(QUANTITIES), n_bins))
    for r, w in enumerate((None, cxf, cz, cxf * cxf, cz * cz, sx, sz, sx * sx, sz * sz)):
        out[r] = np.bincount(k, weights=w, minlength=n_bins)[:n_bins]
    return out


class ProfileAccumulator:
    """Sums (9, n_bins) of :data:`QUANTITIES` over flowing samples, in blocks.

    ``add(sums, dt)`` adds one sample worth ``dt`` tau of flowing time; a block is
    closed once it holds ``block_time`` tau (to within half a sample). ``blocks``:
    the closed blocks (list of (9, n_bins) arrays); ``current``: the open one;
    ``total()``: sums over everything accumulated; ``flowing_time`` [tau].
    """

    def __init__(self, n_bins, block_time):
        if block_time <= 0:
            raise ValueError(f"block_time = {block_time}: must be > 0")
        self.n_bins = int(n_bins)
        self.block_time = float(block_time)
        self.blocks = []
        self.block_times = []
        self.current = np.zeros((len(QUANTITIES), self.n_bins))
        self.current_time = 0.0
        self.current_samples = 0
        self.n_samples = 0

    def add(self, sums, dt):
        self.current += sums
        self.current_time += dt
        self.current_samples += 1
        self.n_samples += 1
        if self.current_time >= self.block_time - 0.5 * dt:
            self.blocks.append(self.current)
            self.block_times.append(self.current_time)
            self.current = np.zeros_like(self.current)
            self.current_time = 0.0
            self.current_samples = 0

    @property
    def flowing_time(self):
        return float(sum(self.block_times) + self.current_time)

    def total(self):
        t = self.current.copy()
        for b in self.blocks:
            t += b
        return t

    def to_json(self):
        return {"n_bins": self.n_bins, "block_time": self.block_time,
                "blocks": [b.tolist() for b in self.blocks], "block_times": list(self.block_times),
                "current": self.current.tolist(), "current_time": self.current_time,
                "current_samples": self.current_samples, "n_samples": self.n_samples}

    @classmethod
    def from_json(cls, d):
        a = cls(d["n_bins"], d["block_time"])
        a.blocks = [np.array(b, np.float64).reshape(len(QUANTITIES), a.n_bins) for b in d["blocks"]]
        a.block_times = [float(t) for t in d["block_times"]]
        a.current = np.array(d["current"], np.float64).reshape(len(QUANTITIES), a.n_bins)
        a.current_time = float(d["current_time"])
        a.current_samples = int(d["current_samples"])
        a.n_samples = int(d["n_samples"])
        return a


class FlowSampler(Operation):
    """Sample the flow above orifice ``orifice`` of a discharge run every ``period``
    steps (``dt_s`` = period x dt tau), accumulating only while it flows.

    ``ds``: the run's :class:`~hopperjam.protocol.discharge.DischargeState` (its
    ``edges``, ``jammed``, ``last_exit``, ``jam_time``, ``av_start_step``); add this
    operation after the protocol's ``Discharge`` operation so that it sees the
    protocol's decisions of the same step. Lengths in d, times in tau. See the
    module docstring for what is sampled and when.
    """

    def __init__(self, ds, orifice, period, dt, *, band_center=4.0, band_height=3.0,
                 bin_width=1.0, x_max=40.0, block_time=5.0, velocity="displacement",
                 max_jump=0.5, keep_samples=False):
        if velocity not in VELOCITIES:
            raise ValueError(f"velocity = {velocity!r}: must be one of {VELOCITIES}")
        self.ds = ds
        self.orifice = int(orifice)
        self.period = int(period)
        self.trigger = Periodic(self.period)
        self.dt = float(dt)
        self.dt_s = self.period * self.dt
        left, right = ds.edges[self.orifice]
        self.center = 0.5 * (left + right)
        self.D = float(right - left)
        self.band_center = float(band_center)
        self.band_height = float(band_height)
        self.bin_width = float(bin_width)
        self.x_max = float(x_max)
        self.n_bins = int(math.floor(self.x_max / self.bin_width + 1e-9)) + 1
        self.velocity = velocity
        self.max_jump = float(max_jump)
        self.keep_samples = bool(keep_samples)
        self.acc = ProfileAccumulator(self.n_bins, block_time)
        self.pending = []  # (time, sums) held back until the flow is confirmed
        self.samples = []  # (time, sums) of every accumulated sample, if keep_samples
        self.prev_step = None
        self.prev_pid = np.zeros(0, np.int64)
        self.prev_x = np.zeros(0)
        self.prev_z = np.zeros(0)
        self.av_start_step = None
        self.dropped_jumps = 0
        #: stop accumulating at this much flowing time [tau] (None: no limit)
        self.limit = None

    # ------------------------------------------------------------ settings
    def settings(self):
        """The sampler's parameters (also written into profile tables)."""
        return {"D": self.D, "center": self.center, "band_center": self.band_center,
                "band_height": self.band_height, "bin_width": self.bin_width,
                "x_max": self.x_max, "dt_s": self.dt_s, "velocity": self.velocity,
                "max_jump": self.max_jump, "block_time": self.acc.block_time}

    @property
    def flowing_time(self):
        """Flowing time accumulated so far [tau]."""
        return self.acc.flowing_time

    def reached(self, target):
        """Whether ``target`` tau of flowing time are accumulated, to within half a
        sample (the flowing time is a float sum of dt_s: 8000 samples of 0.0025 tau
        add up to 20 - 3e-14, so an exact comparison would never be true)."""
        return self.acc.flowing_time >= float(target) - 0.5 * self.dt_s

    # ------------------------------------------------------------- sample
    def measure(self, engine):
        """The per-bin sums of the current state (one sample), or None when there is
        no previous sample to take displacements from. Records the positions for
        the next sample."""
        st = engine.state
        g = st.kind == GRAIN
        pid = st.pid[g]
        x, z = st.x[g], st.z[g]
        order = np.argsort(pid)
        pid, x, z = pid[order], x[order], z[order]
        gi = np.flatnonzero(g)[order]
        result = None
        if self.prev_step is not None and st.step - self.prev_step == self.period:
            pos = np.searchsorted(self.prev_pid, pid)
            pos = np.minimum(pos, max(self.prev_pid.shape[0] - 1, 0))
            had = (self.prev_pid.shape[0] > 0) & (self.prev_pid[pos] == pid)
            ddx = np.where(had, x - self.prev_x[pos], np.inf)
            ddz = np.where(had, z - self.prev_z[pos], np.inf)
            jump = ddx * ddx + ddz * ddz >= self.max_jump ** 2
            dx = x - self.center
            zlo = self.band_center - 0.5 * self.band_height
            inband = (z >= zlo) & (z < zlo + self.band_height) & \
                     (np.abs(dx) < (self.n_bins - 0.5) * self.bin_width)
            self.dropped_jumps += int(np.count_nonzero(inband & jump & had))
            sel = inband & ~jump
            if self.velocity == "displacement":
                cx, cz = ddx[sel] / self.dt_s, ddz[sel] / self.dt_s
            else:
                cx, cz = st.vx[gi[sel]], st.vz[gi[sel]]
            sxx, szz, _ = grain_stress(engine)
            result = bin_sums(dx[sel], cx, cz, sxx[gi[sel]], szz[gi[sel]], self.bin_width,
                              self.n_bins)
        self.prev_step = int(st.step)
        self.prev_pid, self.prev_x, self.prev_z = pid, x.copy(), z.copy()
        return result

    def act(self, sim):
        ds = self.ds
        eng = sim.engine
        t = float(eng.state.time)
        if not ds.opened:
            self.measure(eng)  # positions only: the next sample's displacements
            return
        restarted = self.av_start_step is not None and ds.av_start_step != self.av_start_step
        self.av_start_step = ds.av_start_step
        sums = self.measure(eng)
        o = self.orifice
        if restarted or ds.jammed[o]:
            # the flow stopped at the jam time, before every held sample
            self.pending = []
            return
        if sums is not None:
            self.pending.append((t, sums))
        self._confirm(ds.last_exit[o])

    def _confirm(self, last_exit):
        """Accumulate the held samples taken at or before the orifice's last exit."""
        keep = []
        for t, s in self.pending:
            if t <= last_exit + 1e-12:
                if self.limit is not None and self.reached(self.limit):
                    keep.append((t, s))  # the target is reached: held for a longer run
                    continue
                self.acc.add(s, self.dt_s)
                if self.keep_samples:
                    self.samples.append((t, s))
            else:
                keep.append((t, s))
        self.pending = keep

    # --------------------------------------------------------- checkpoint
    def to_json(self):
        """Everything needed to continue exactly (accumulators, held samples, the
        previous sample's positions); JSON-serialisable."""
        return {
            "settings": self.settings(), "orifice": self.orifice, "period": self.period,
            "dt": self.dt, "acc": self.acc.to_json(),
            "pending": [[t, s.tolist()] for t, s in self.pending],
            "samples": [[t, s.tolist()] for t, s in self.samples],
            "keep_samples": self.keep_samples,
            "prev_step": self.prev_step, "prev_pid": self.prev_pid.tolist(),
            "prev_x": self.prev_x.tolist(), "prev_z": self.prev_z.tolist(),
            "av_start_step": self.av_start_step, "dropped_jumps": self.dropped_jumps,
        }

    @classmethod
    def from_json(cls, d, ds):
        s = d["settings"]
        smp = cls(ds, d["orifice"], d["period"], d["dt"], band_center=s["band_center"],
                  band_height=s["band_height"], bin_width=s["bin_width"], x_max=s["x_max"],
                  block_time=s["block_time"], velocity=s["velocity"], max_jump=s["max_jump"],
                  keep_samples=d["keep_samples"])
        smp.acc = ProfileAccumulator.from_json(d["acc"])
        nq = len(QUANTITIES)
        smp.pending = [(float(t), np.array(a, np.float64).reshape(nq, smp.n_bins))
                       for t, a in d["pending"]]
        smp.samples = [(float(t), np.array(a, np.float64).reshape(nq, smp.n_bins))
                       for t, a in d["samples"]]
        smp.prev_step = d["prev_step"]
        smp.prev_pid = np.array(d["prev_pid"], np.int64)
        smp.prev_x = np.array(d["prev_x"], np.float64)
        smp.prev_z = np.array(d["prev_z"], np.float64)
        smp.av_start_step = d["av_start_step"]
        smp.dropped_jumps = int(d["dropped_jumps"])
        return smp
