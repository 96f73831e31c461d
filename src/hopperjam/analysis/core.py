"""Compute objects for the avalanche statistics, fits and flow correlations of
Kunte, Doshi & Orpe, "Spontaneous jamming and unjamming in a hopper with multiple exit
orifices" (the paper). See :mod:`hopperjam.analysis` for the list and docs/conventions.md
for the definitions.

Units: avalanche sizes s in grains; D, w, x in d; v, u in d/tau; T in mg/d (2D stress).
"""
from __future__ import annotations

from ..plotting import LEGEND_SIZE, NOTE_SIZE, PANEL_SIZE, plain_log_ticks  # noqa: E402

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


from ..errors import AnalysisError  # noqa: E402  (defined with the other errors)
from ..runs import CONFIG_FILE  # noqa: E402  (the folder's names, once)


class NotComputed(RuntimeError):
    """A result was read before ``compute()``."""


class _Computed:
    """Base class: ``_result(name)`` raises NotComputed until ``compute`` has run."""

    _done = False

    def _need(self):
        if not self._done:
            raise NotComputed(f"{type(self).__name__}: call .compute(...) first")

    def _finish(self):
        self._done = True
        return self

    @staticmethod
    def _axes(ax):
        if ax is None:
            import matplotlib.pyplot as plt

            _, ax = plt.subplots(figsize=(4.5, 3.5))
        return ax

    def table(self) -> list[dict]:
        self._need()
        return list(self._rows)

    def to_csv(self, path):
        """Write :meth:`table` as CSV (temporary name, then rename)."""
        from ..outpaths import save_atomic

        rows = self.table()

        def write(tmp):
            with open(tmp, "w", newline="") as fh:
                if rows:
                    w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                    w.writeheader()
                    w.writerows(rows)

        # (a failed write, a read-only folder say, leaves no temporary file and names PATH)
        return save_atomic(Path(path), write)


# ------------------------------------------------------------------ data
@dataclass
class PointData:
    """One study point: D, w [d], n_orifices, mu, seed and its avalanche sizes [grains];
    grains: the hopper's contents (None where the point's config is not at hand);
    unjams: (n, n_orifices) each avalanche's unjam events per orifice (None where not
    known: :class:`AvalancheStats` then gives no :func:`jam_split`)."""

    key: str
    D: float
    w: float
    n_orifices: int
    mu: float
    seed: int
    sizes: np.ndarray
    series: str = ""
    open_size: int = 0  #: exits of the avalanche unfinished at the last commit [grains]
    grains: int | None = None  #: grains in the hopper (its fill) [grains]
    unjams: np.ndarray | None = None  #: (n, n_orifices) unjam events per avalanche


def load_points(study_dir) -> list[PointData]:
    """Every point of a study folder (``points/*/point.json`` and ``results.sqlite``);
    points without results have an empty ``sizes``."""
    from ..studies import BadResults, read_point

    root = Path(study_dir) / "points"
    if not Path(study_dir).is_dir():
        raise AnalysisError(f"{study_dir}: no such folder")
    if not root.is_dir():
        raise AnalysisError(f"{study_dir}: not a study folder (no points/)")
    import sqlite3

    out = []
    for pj in sorted(root.glob("*/point.json")):
        try:
            m = json.loads(pj.read_text())
            meta = (m["key"], float(m["D"]), float(m["w"]), int(m["n_orifices"]),
                    float(m["mu"]), int(m["seed"]))
        except (ValueError, KeyError, TypeError) as e:
            why = f"no {e}" if isinstance(e, KeyError) else str(e)
            raise AnalysisError(f"{pj}: not a point.json that study run writes ({why})") from None
        try:
            st = read_point(pj.parent)
        except BadResults as e:
            raise AnalysisError(str(e)) from None
        except sqlite3.DatabaseError as e:
            raise AnalysisError(f"{pj.parent / 'results.sqlite'}: not a results database "
                                f"({e})") from None
        sizes = np.asarray(st["sizes"], dtype=float)
        unjams = np.asarray(st["unjams"], dtype=float)
        # one count per orifice and avalanche, or not this point's: kept out
        unjams = (unjams.reshape(sizes.size, meta[3]) if unjams.size == sizes.size * meta[3]
                  else None)
        out.append(PointData(*meta, sizes, m.get("series", ""), int(st.get("open_size", 0)),
                             _contents(pj.parent / CONFIG_FILE), unjams))
    return out


def _contents(cfg_path: Path):
    """The grains of the hopper of a point's config.toml, or None (no file, or one that
    does not parse: the analysis goes on without it)."""
    if not cfg_path.is_file():
        return None
    from ..config import loads_config

    try:
        return loads_config(cfg_path.read_text(), path=cfg_path).fill_grains()
    except (ValueError, OSError):
        return None


from ..stats import (budget_bias, censored_interval, censored_mean,  # noqa: F401
                     censored_mean_with_error,
                     fill_spread, format_mean, jam_split, mean_with_error, open_matters,
                     ratio_with_error)


# --------------------------------------------------------------- verdicts
#: the report's rule for "agrees": within AGREE_SE standard errors of the paper's value
#: and a relative standard error below AGREE_REL; "above" / "below" a reference: a
#: one-sided p below SIGNIFICANT_P (normal errors)
AGREE_SE = 2.0
AGREE_REL = 0.30
SIGNIFICANT_P = 0.01


def agreement(value, se, ref, *, tol=0.0) -> tuple[str, str]:
    """(verdict, detail) of a measurement ``value`` +- ``se`` against the paper's ``ref``
    (``tol``: the paper's own looseness, e.g. 0.5 for "about 100", as a fraction of ref).

    * "agrees": |value - ref| <= AGREE_SE se + tol |ref| and se / |value| < AGREE_REL;
    * "not measured precisely enough": se / |value| >= AGREE_REL (or se unknown), with
      the relative error, since then a 2-se band holds almost anything;
    * "disagrees": otherwise, with the distance in standard errors beyond the tolerance.
    """
    value, se, ref = float(value), float(se), float(ref)
    if not math.isfinite(value):
        return "not measured", "no value"
    rel = se / abs(value) if value and math.isfinite(se) else math.inf
    if not rel < AGREE_REL:
        return ("not measured precisely enough",
                f"relative error {100 * rel:.0f} %" if math.isfinite(rel) else "no error")
    dist = max(abs(value - ref) - tol * abs(ref), 0.0) / se if se > 0 else math.inf
    if dist <= AGREE_SE:
        return "agrees", f"{abs(value - ref) / se:.1f} se from the paper's, relative error " \
                         f"{100 * rel:.0f} %"
    return "disagrees", f"{dist:.1f} se from the paper's{' range' if tol else ''}"


def one_sided(value, se, ref, *, above=True) -> tuple[str, float]:
    """(verdict, p) of "``value`` is above ``ref``" (``above``; else below) from a
    measurement +- ``se`` (normal errors): p = P(Z > (value - ref)/se). "shown" when p <
    SIGNIFICANT_P, "the opposite shown" when the other one-sided p is, else "not measured
    precisely enough"."""
    from scipy.stats import norm

    value, se, ref = float(value), float(se), float(ref)
    if not (math.isfinite(value) and math.isfinite(se) and se > 0):
        return "not measured precisely enough", math.nan
    z = (value - ref) / se if above else (ref - value) / se
    p = float(norm.sf(z))
    if p < SIGNIFICANT_P:
        return "shown", p
    if float(norm.cdf(z)) < SIGNIFICANT_P:
        return "the opposite shown", p
    return "not measured precisely enough", p


# --------------------------------------------------------- AvalancheStats
class AvalancheStats(_Computed):
    """Per point (seeds pooled when ``pool_seeds``): number of avalanches n, mean size
    <s> and its standard error std(s)/sqrt(n), the mean size per orifice
    s_m = <s>/n_orifices (the paper's s_m = <s>/2 for two orifices) and its standard
    error, the relative standard error of <s>, and open_s: the exits of the avalanches
    left unfinished when the point's fills stopped, summed over the fills (not in <s>),
    mean_s_cens = (sum of the sizes + open_s) / n, the maximum-likelihood
    mean of exponentially distributed sizes with the unfinished avalanches taken as
    right-censored (:func:`censored_mean`; biased high by about 1/n, as <s> is biased
    low only for fills of few avalanches, :func:`budget_bias`), mean_s_fin and se_s_fin:
    <s> of the finished avalanches and its error, estimator: which of the two mean_s,
    se_s, s_m, se_s_m and rse are (``estimator`` = "finished", the default: <s>;
    "censored": mean_s_cens with :func:`censored_mean_with_error`'s error; the study
    report's headline, fits and figures use "censored"), open_matters: whether the two differ by more than <s>'s standard error
    (:func:`open_matters`: the point wants a longer budget), ci_lo and ci_hi: the 95 %
    confidence interval of the mean counting the unfinished exits
    (:func:`censored_interval`, for points of few avalanches), grains: the
    hopper's contents (None where unknown), and, where two seeds (fills) or more are
    pooled, se_fills and p_fills: <s>'s standard error counted over fills and the
    p-value of the fills agreeing (:func:`fill_spread`; nan otherwise); g, g_err, k and
    u_frac: :func:`jam_split` of the pooled avalanches (s_m = g k; g, the grains through
    an orifice per jam of it, is <s> for one orifice; nan where a fill's unjams are not
    known). Sizes in grains."""

    ESTIMATORS = ("finished", "censored")

    def __init__(self, pool_seeds: bool = True, min_avalanches: int = 1,
                 estimator: str = "finished"):
        if estimator not in self.ESTIMATORS:
            raise AnalysisError(f"AvalancheStats estimator = {estimator!r}: one of "
                                f"{', '.join(self.ESTIMATORS)}")
        self.pool_seeds = pool_seeds
        self.min_avalanches = int(min_avalanches)
        self.estimator = estimator

    def compute(self, points: list[PointData]):
        groups = {}
        for p in points:
            k = (p.D, p.w, p.n_orifices, p.mu) + (() if self.pool_seeds else (p.seed,))
            groups.setdefault(k, []).append(p)
        rows = []
        for k in sorted(groups):
            ps = groups[k]
            s = np.concatenate([p.sizes for p in ps]) if ps else np.zeros(0)
            if s.size < self.min_avalanches:
                continue
            n_or = ps[0].n_orifices
            mean_f, se_f = mean_with_error(s)
            spread = fill_spread([p.sizes for p in ps])
            opened = sum(p.open_size for p in ps)
            mean, se = ((mean_f, se_f) if self.estimator == "finished"
                        else censored_mean_with_error(s, opened))
            ci = censored_interval(s, opened)
            split = dict(g=math.nan, g_err=math.nan, k=math.nan, u_frac=math.nan)
            if all(p.unjams is not None for p in ps) and s.size:
                u = np.concatenate([p.unjams for p in ps])
                split = {q: v for q, v in jam_split(s, u, n_or).items() if q in split}
            rows.append(dict(D=k[0], w=k[1], n_orifices=n_or, mu=k[3],
                             seeds=len(ps), n=int(s.size), mean_s=mean, se_s=se,
                             s_m=mean / n_or, se_s_m=se / n_or,
                             rse=se / mean if mean > 0 else math.nan,
                             open_s=int(opened),
                             grains=min((p.grains for p in ps if p.grains), default=None),
                             mean_s_cens=censored_mean(s, opened),
                             mean_s_fin=mean_f, se_s_fin=se_f, estimator=self.estimator,
                             open_matters=open_matters(s.size, se_f, opened),
                             ci_lo=ci[0], ci_hi=ci[1],
                             se_fills=spread["se"], p_fills=spread["p"], **split))
        self._rows = rows
        self._sizes = {}
        for k, ps in groups.items():
            self._sizes.setdefault(k[:4], []).extend(p.sizes for p in ps)
        self._sizes = {k: np.concatenate(v) for k, v in self._sizes.items()}
        return self._finish()

    @property
    def rows(self):
        self._need()
        return self._rows

    def sizes(self, D, w, n_orifices, mu):
        """The pooled sizes of one point [grains]."""
        self._need()
        return self._sizes[(D, w, n_orifices, mu)]

    def plot(self, ax=None):
        """<s> against w for each (D, n_orifices), with standard errors."""
        ax = self._axes(ax)
        rows = self.rows
        for (D, n) in sorted({(r["D"], r["n_orifices"]) for r in rows}):
            rr = sorted((r for r in rows if r["D"] == D and r["n_orifices"] == n),
                        key=lambda r: r["w"])
            ax.errorbar([r["w"] for r in rr], [r["mean_s"] for r in rr],
                        yerr=[r["se_s"] for r in rr], marker="o", capsize=2,
                        label=f"D = {D:g} d, {n} orifice{'s' if n > 1 else ''}")
        ax.set_xlabel("w [d]")
        ax.set_ylabel(r"$\langle s\rangle$ [grains]")
        ax.set_yscale("log")
        ax.legend(fontsize=LEGEND_SIZE)
        return ax


# ------------------------------------------------------------------ fits
from ..stats import exp_fit  # noqa: E402,F401  (the one weighted exponential fit)


class S0Fit(_Computed):
    """The single-orifice mean avalanche size s0(D) (the paper's Fig. 3b) and the fit
    s0 = A exp(C D^2) (the paper: "exponential-squared dependence ... e^{0.26 D^2}",
    after To et al. / Janda et al. 2008), weighted by the standard errors of <s>
    (:func:`exp_fit` in D^2). ``mu``: only points with this friction (None: all).
    ``errors``: "avalanches" (std(s)/sqrt(n), the default) or "fills": at points whose
    fills disagree (p_fills < ``FILLS_ALPHA``, :func:`fill_spread`) the larger of that
    and the error over fills, since their avalanches are not independent."""

    PAPER_C = 0.26
    FILLS_ALPHA = 0.05

    def __init__(self, mu=None, errors: str = "avalanches"):
        if errors not in ("avalanches", "fills"):
            raise AnalysisError(f"S0Fit errors = {errors!r}: must be 'avalanches' or 'fills'")
        self.mu = mu
        self.errors = errors

    def _se(self, r) -> float:
        if self.errors == "fills" and r["p_fills"] < self.FILLS_ALPHA:
            return max(r["se_s"], r["se_fills"])
        return r["se_s"]

    def compute(self, stats: AvalancheStats):
        rows = [r for r in stats.rows if r["n_orifices"] == 1
                and (self.mu is None or abs(r["mu"] - self.mu) < 1e-12)]
        if not rows:
            raise AnalysisError("no single-orifice points (n_orifices = 1): no s0(D)")
        self._rows = [dict(D=r["D"], mu=r["mu"], n=r["n"], s0=r["mean_s"], se_s0=self._se(r))
                      for r in sorted(rows, key=lambda r: r["D"])]
        D = np.array([r["D"] for r in self._rows])
        s = np.array([r["s0"] for r in self._rows])
        ds = np.array([r["se_s0"] for r in self._rows])
        self._fit = None
        if np.unique(D).size >= 2:
            f = exp_fit(D ** 2, s, ds if np.all(np.isfinite(ds) & (ds > 0)) else None)
            self._fit = dict(A=f["a"], dA=f["da"], C=f["b"], dC=f["db"], cov=f["cov"], n=f["n"])
        return self._finish()

    @property
    def fit(self) -> dict | None:
        """dict(A [grains], dA, C [1/d^2], dC, cov of (ln A, C)), or None with one D."""
        self._need()
        return self._fit

    def s0(self, D) -> tuple[float, float]:
        """(s0, standard error) at D [grains]: the measured value at that D, else the fit
        (its error from the covariance of ln A and C)."""
        self._need()
        for r in self._rows:
            if abs(r["D"] - D) < 1e-9:
                return r["s0"], r["se_s0"]
        if self._fit is None:
            return math.nan, math.nan
        f = self._fit
        v = f["A"] * math.exp(f["C"] * D * D)
        J = np.array([1.0, D * D])
        var = float(J @ np.array(f["cov"]) @ J) if np.all(np.isfinite(f["cov"])) else math.nan
        return v, v * math.sqrt(var) if var == var else math.nan

    def plot(self, ax=None):
        """Fig. 3b: s0 against D (log scale) with standard errors and the fit."""
        ax = self._axes(ax)
        D = np.array([r["D"] for r in self._rows])
        ax.errorbar(D, [r["s0"] for r in self._rows], yerr=[r["se_s0"] for r in self._rows],
                    fmt="o", capsize=2, color="k", label="simulation")
        if self._fit is not None:
            f = self._fit
            xx = np.linspace(D.min() - 0.2, D.max() + 0.2, 100)
            ax.plot(xx, f["A"] * np.exp(f["C"] * xx ** 2), "r-",
                    label=rf"$A e^{{C D^2}}$, C = {f['C']:.2f} $\pm$ {f['dC']:.2f} d$^{{-2}}$")
            # the paper's slope C = 0.26 through the weighted mean of our points
            w = np.array([r["s0"] for r in self._rows])
            la = np.mean(np.log(w) - self.PAPER_C * D ** 2)
            ax.plot(xx, np.exp(la + self.PAPER_C * xx ** 2), "b--", lw=1,
                    label=r"paper: $e^{0.26 D^2}$ (shifted)")
        else:
            ax.text(0.03, 0.05, "one D only: no fit of s0(D)", transform=ax.transAxes,
                    fontsize=NOTE_SIZE, color="0.3")
            if D.size:  # (not 2.85 ... 3.15 in steps of 0.05 around a lone D)
                ax.set_xlim(D.min() - 0.5, D.max() + 0.5)
        ax.set_yscale("log")
        ax.set_xlabel("D [d]")
        ax.set_ylabel(r"$s_0$ [grains]")
        ax.legend(fontsize=LEGEND_SIZE)
        return ax


# ------------------------------------------------------ SizeDistribution
class SizeDistribution(_Computed):
    """The distribution of normalized avalanche sizes x = s/<s> (each point normalized by
    its own mean, then pooled) and the fit of its exponential tail (the paper: "exhibits
    an exponential tail for all cases", after Zuriguel et al. 2011): for x > x_min the
    excess x - x_min of an exponential tail P(X > x) ~ exp(-x / lam) is exponential with
    mean lam, so lam is estimated (maximum likelihood) by the mean excess, with standard
    error lam / sqrt(n_tail). For purely exponential sizes lam = 1 with many avalanches
    per point; ``lam_exp`` (each row) is what exponential sizes give with the row's
    avalanche counts (:meth:`_exponential_lam`), the value to compare lam with."""

    def __init__(self, x_min: float = 1.0, min_avalanches: int = 2):
        self.x_min = float(x_min)
        self.min_avalanches = int(min_avalanches)

    def compute(self, samples):
        """``samples``: a dict {label: sizes} or an :class:`AvalancheStats` (every point
        with at least ``min_avalanches``)."""
        if isinstance(samples, AvalancheStats):
            samples = {f"D={r['D']:g}, w={r['w']:g}, n={r['n_orifices']}":
                       samples.sizes(r["D"], r["w"], r["n_orifices"], r["mu"])
                       for r in samples.rows}
        self._x = {}
        for k, s in samples.items():
            s = np.asarray(s, float)
            if s.size >= self.min_avalanches and s.mean() > 0:
                self._x[k] = s / s.mean()
        if not self._x:
            raise AnalysisError("no point with enough avalanches for a size distribution")
        allx = np.concatenate(list(self._x.values()))
        self._pooled = np.sort(allx)
        self._rows = [dict(self._tail(k, x), lam_exp=self._exponential_lam([x.size]))
                      for k, x in self._x.items()]
        self._rows.append(dict(self._tail("pooled", allx), lam_exp=self._exponential_lam(
            [x.size for x in self._x.values()])))
        return self._finish()

    def _exponential_lam(self, counts, replicates=400) -> float:
        """The pooled lam that exponential sizes give with these points' avalanche counts
        (each point normalized by its own mean, as here): below 1 for few avalanches per
        point (0.5 for 2, 0.8 for 5, 0.92 for 10), since a mean of few sizes pulls the
        tail in. Monte Carlo, ``replicates`` sets of points, a fixed seed."""
        rng = np.random.default_rng(20261224)
        lams = []
        for _ in range(replicates):
            xs = []
            for n in counts:
                s = rng.exponential(1.0, n)
                xs.append(s / s.mean())
            t = np.concatenate(xs)
            t = t[t > self.x_min] - self.x_min
            if t.size:
                lams.append(t.mean())
        return float(np.mean(lams)) if lams else math.nan

    def _tail(self, label, x):
        t = x[x > self.x_min] - self.x_min
        lam = float(t.mean()) if t.size else math.nan
        return dict(label=label, n=int(x.size), n_tail=int(t.size), lam=lam,
                    d_lam=lam / math.sqrt(t.size) if t.size else math.nan,
                    frac_tail=t.size / x.size)

    @property
    def pooled(self) -> dict:
        """The pooled tail fit: dict(lam, d_lam, n, n_tail, frac_tail)."""
        self._need()
        return self._rows[-1]

    def plot(self, ax=None):
        """P(s/<s> > x) (log scale) for the pooled sizes, with the tail fit."""
        ax = self._axes(ax)
        x = self._pooled
        ccdf = 1.0 - np.arange(x.size) / x.size
        ax.step(x, ccdf, where="post", color="k", label=f"simulation ({x.size} avalanches)")
        r = self.pooled
        if r["n_tail"]:
            xx = np.linspace(self.x_min, x.max(), 50)
            ax.plot(xx, r["frac_tail"] * np.exp(-(xx - self.x_min) / r["lam"]), "r--",
                    label=rf"tail fit $\lambda$ = {r['lam']:.2f} $\pm$ {r['d_lam']:.2f}")
        ax.set_yscale("log")
        ax.set_xlabel(r"$x = s/\langle s\rangle$")
        ax.set_ylabel(r"$P(s/\langle s\rangle > x)$")
        ax.legend(fontsize=LEGEND_SIZE)
        return ax


# --------------------------------------------------------- GapDependence
class GapDependence(_Computed):
    """s_m(w) for each D (multi-orifice points) and s_m/s0 with s0(D) from
    :class:`S0Fit` (the paper's Fig. 2a, b). The error of the ratio combines the
    relative standard errors of s_m and s0 in quadrature. With the points'
    :func:`jam_split`, s_m/s0 = (g/s0) k: g_ratio = g/s0 (its error likewise) says how
    much less often an orifice clogs while its neighbour flows, k how often a clogged
    one is reopened (nan where the unjams are not known)."""

    def __init__(self, n_orifices: int | None = None):
        self.n_orifices = n_orifices

    def compute(self, stats: AvalancheStats, s0: S0Fit | None = None):
        rows = [r for r in stats.rows if r["n_orifices"] >= 2
                and (self.n_orifices is None or r["n_orifices"] == self.n_orifices)]
        if not rows:
            raise AnalysisError("no multi-orifice points: no s_m(w)")
        out = []
        for r in sorted(rows, key=lambda r: (r["D"], r["w"])):
            s0v, s0e = s0.s0(r["D"]) if s0 is not None else (math.nan, math.nan)
            ratio, se_ratio = ratio_with_error(r["s_m"], r["se_s_m"], s0v, s0e)
            g_ratio, se_g_ratio = ratio_with_error(r["g"], r["g_err"], s0v, s0e)
            out.append(dict(D=r["D"], w=r["w"], n_orifices=r["n_orifices"], mu=r["mu"],
                            n=r["n"], s_m=r["s_m"], se_s_m=r["se_s_m"], s0=s0v, se_s0=s0e,
                            ratio=ratio, se_ratio=se_ratio, g_ratio=g_ratio,
                            se_g_ratio=se_g_ratio, k=r["k"]))
        self._rows = out
        self._s0 = s0
        return self._finish()

    @property
    def rows(self):
        self._need()
        return self._rows

    def plot(self, ax=None, which: str = "s_m"):
        """``which`` = "s_m": Fig. 2a (s_m against w, dashed lines at s0(D));
        "ratio": Fig. 2b (s_m/s0 against w)."""
        ax = self._axes(ax)
        Ds = sorted({r["D"] for r in self._rows})
        for i, D in enumerate(Ds):
            rr = [r for r in self._rows if r["D"] == D]
            col = f"C{i}"
            w = [r["w"] for r in rr]
            if which == "s_m":
                ax.errorbar(w, [r["s_m"] for r in rr], yerr=[r["se_s_m"] for r in rr],
                            marker="o", color=col, capsize=2, label=f"D = {D:g} d")
                s0 = rr[0]["s0"]
                if s0 == s0:
                    ax.axhline(s0, color=col, ls="--", lw=1,
                               label=f"$s_0$ (one orifice, D = {D:g} d)")
            else:
                ax.errorbar(w, [r["ratio"] for r in rr], yerr=[r["se_ratio"] for r in rr],
                            marker="o", color=col, capsize=2, label=f"D = {D:g} d")
        if which == "s_m":
            ax.set_ylabel(r"$s_m = \langle s\rangle / n$ [grains]")
        else:
            ax.axhline(1.0, color="k", ls="--", lw=1)
            ax.set_ylabel(r"$s_m / s_0$")
        ax.set_yscale("log")
        ax.set_xlabel("w [d] (edge-to-edge gap)")
        ax.legend(fontsize=LEGEND_SIZE)
        return ax


# -------------------------------------------------------------- profiles
@dataclass
class ProfileData:
    """A flow-field profile (the CSV of :func:`hopperjam.measure.profile.run_profile`): ``meta`` from the ``# key = value`` lines
    (at least D, band_center, band_height, bin_width, flowing_time, n_blocks), and the
    columns x [d, distance from the orifice centre], n, v, v_err, u, u_err [d/tau],
    T, T_err [mg/d]."""

    meta: dict
    x: np.ndarray
    n: np.ndarray
    v: np.ndarray
    v_err: np.ndarray
    u: np.ndarray
    u_err: np.ndarray
    T: np.ndarray
    T_err: np.ndarray
    path: str = ""

    @property
    def D(self) -> float:
        return float(self.meta["D"])

    def at(self, quantity: str, x: float) -> float:
        """``quantity`` (v, u or T) at distance |x| from the orifice centre, linearly
        interpolated (NaN outside the measured range)."""
        xs = np.abs(self.x)
        order = np.argsort(xs)
        xs, ys = xs[order], getattr(self, quantity)[order]
        ok = np.isfinite(ys)
        xs, ys = xs[ok], ys[ok]
        if xs.size == 0 or x < xs[0] - 1e-9 or x > xs[-1] + 1e-9:
            return math.nan
        return float(np.interp(x, xs, ys))

    def at0(self, quantity: str) -> float:
        """The value at the orifice centre (the bin nearest x = 0)."""
        i = int(np.argmin(np.abs(self.x)))
        return float(getattr(self, quantity)[i])


REQUIRED_META = ("D", "band_center", "band_height", "bin_width", "flowing_time", "n_blocks")
COLUMNS = ("x", "n", "v", "v_err", "u", "u_err", "T", "T_err")


def read_profile(path) -> ProfileData:
    """Read a profile CSV; a missing key or column is an :class:`AnalysisError`."""
    path = Path(path)
    meta, lines = {}, []
    for line in path.read_text().splitlines():
        s = line.strip()
        if s.startswith("#"):
            if "=" in s:
                k, v = s[1:].split("=", 1)
                v = v.strip()
                try:
                    meta[k.strip()] = float(v)
                except ValueError:
                    meta[k.strip()] = v
        elif s:
            lines.append(s)
    miss = [k for k in REQUIRED_META if k not in meta]
    if miss:
        raise AnalysisError(f"{path}: profile without '# {miss[0]} = ...'")
    if not lines:
        raise AnalysisError(f"{path}: profile without data")
    rd = csv.DictReader(lines)
    cols = {c: [] for c in COLUMNS}
    missing = [c for c in COLUMNS if c not in (rd.fieldnames or [])]
    if missing:
        raise AnalysisError(f"{path}: profile has no column {missing[0]!r}")
    for row in rd:
        for c in COLUMNS:
            try:
                cols[c].append(float(row[c]))
            except (TypeError, ValueError):
                cols[c].append(math.nan)
    arr = {c: np.asarray(v, float) for c, v in cols.items()}
    return ProfileData(meta=meta, path=str(path), **arr)


from ..stats import format_ratio, velocity_ratio  # noqa: E402,F401


class FlowProfiles(_Computed):
    """The flow-field profiles v(x), u(x), T(x) for each D (the paper's Fig. 3c-e) and
    the ratio u/v against x (the paper: "reaches a value of about 100 by x = 45d").
    Table rows: D, u0, v0, T0 (at the orifice centre), x_ratio (``x_ratio`` or the
    profile's largest x), u_over_v there with u_over_v_err, v_x, v_x_err (v there),
    v_resolved and u_over_v_min (:func:`velocity_ratio`: the lower bound where v is
    not resolved from 0), x_max, flowing_time, path."""

    def __init__(self, x_ratio: float = 45.0):
        self.x_ratio = float(x_ratio)

    def compute(self, profiles):
        """``profiles``: ProfileData objects or paths to profile CSVs."""
        ps = [p if isinstance(p, ProfileData) else read_profile(p) for p in profiles]
        if not ps:
            raise AnalysisError("profiles not available")
        self._p = {p.D: p for p in sorted(ps, key=lambda p: p.D)}
        rows = []
        for D, p in self._p.items():
            xs = np.abs(p.x)
            xmax = float(xs[np.isfinite(p.u) & np.isfinite(p.v)].max()) if xs.size else math.nan
            xr = min(self.x_ratio, xmax)
            v, ve = p.at("v", xr), p.at("v_err", xr)
            r = velocity_ratio(p.at("u", xr), p.at("u_err", xr), v, ve)
            rows.append(dict(D=D, u0=p.at0("u"), v0=p.at0("v"), T0=p.at0("T"), x_ratio=xr,
                             u_over_v=r["ratio"], u_over_v_err=r["err"], v_x=v, v_x_err=ve,
                             v_resolved=r["resolved"], u_over_v_min=r["lower"], x_max=xmax,
                             flowing_time=p.meta.get("flowing_time"), path=p.path))
        self._rows = rows
        return self._finish()

    @property
    def profiles(self) -> dict:
        self._need()
        return self._p

    def ratio_at(self, D, x) -> dict:
        """:func:`velocity_ratio` (u/v with its error) of the profile of orifice D [d] at x
        [d] from the orifice centre (the nearest bin), plus ``x`` (that bin's)."""
        self._need()
        p = self._p[D]
        k = int(np.argmin(np.abs(p.x - float(x))))
        r = velocity_ratio(p.u[k], p.u_err[k], p.v[k], p.v_err[k])
        return dict(r, x=float(p.x[k]), v=float(p.v[k]), v_err=float(p.v_err[k]))

    def plot(self, ax=None, quantity: str = "v"):
        """One of Fig. 3c (v), 3d (u), 3e (T) against x >= 0, or ``u/v`` (only where v
        is resolved from 0, v > 2 v_err: :func:`velocity_ratio`)."""
        ax = self._axes(ax)
        for D, p in self._p.items():
            sel = p.x >= 0
            if quantity == "u/v":
                sel &= ~(p.v <= 2.0 * p.v_err)  # (a NaN error keeps the bin)
                ax.plot(p.x[sel], p.u[sel] / p.v[sel], marker=".", label=f"D = {D:g} d")
            else:
                ax.errorbar(p.x[sel], getattr(p, quantity)[sel],
                            yerr=getattr(p, f"{quantity}_err")[sel], marker=".", capsize=1,
                            label=f"D = {D:g} d")
        label = {"v": "v [d/τ]", "u": "u [d/τ]", "T": "T [mg/d]", "u/v": "u / v"}[quantity]
        ax.set_xlabel("x [d] (from the orifice centre)")
        ax.set_ylabel(label)
        if quantity in ("u/v",):
            ax.set_yscale("log")
        ax.legend(fontsize=LEGEND_SIZE)
        return ax


# ------------------------------------------------------- FlowCorrelation
class FlowCorrelation(_Computed):
    """s_m against the r.m.s. velocity u(w) and r.m.s. normal stress T(w) of the
    single-orifice profile of the same D, read at distance ``at`` from the flowing
    orifice's centre: "w" (x = w, the paper's "all quantities obtained at distance
    (w)"), "edge" (x = w + D/2, the near edge of the jammed orifice) or "center"
    (x = w + D, its centre), for gaps w > ``w_min`` (paper: 10 d). Fits (the paper's
    Fig. 4): s_m = a exp(b u) and s_m = a exp(b T) per D (dashed lines; the paper
    finds a ~ s0), and the collapse s_m/s0 = a exp(b u/u(0)), = a exp(b T/T(0)) over
    all D (solid lines)."""

    def __init__(self, at: str = "w", w_min: float = 10.0):
        if at not in ("w", "edge", "center"):
            raise AnalysisError(f"at = {at!r}: must be 'w', 'edge' or 'center'")
        self.at = at
        self.w_min = float(w_min)

    def x_of(self, D, w) -> float:
        return {"w": w, "edge": w + 0.5 * D, "center": w + D}[self.at]

    def compute(self, gap: GapDependence, profiles: FlowProfiles):
        pr = profiles.profiles
        rows = []
        for r in gap.rows:
            if r["w"] <= self.w_min or r["D"] not in pr:
                continue
            p = pr[r["D"]]
            x = self.x_of(r["D"], r["w"])
            u, T = p.at("u", x), p.at("T", x)
            rows.append(dict(D=r["D"], w=r["w"], x=x, s_m=r["s_m"], se_s_m=r["se_s_m"],
                             s0=r["s0"], ratio=r["ratio"], se_ratio=r["se_ratio"], u=u, T=T,
                             u_norm=u / p.at0("u"), T_norm=T / p.at0("T")))
        if not rows:
            raise AnalysisError(f"no multi-orifice point with w > {self.w_min:g} d and a "
                                f"profile of its D")
        self._rows = rows
        fits = {}
        for q in ("u", "T"):
            for D in sorted({r["D"] for r in rows}):
                rr = [r for r in rows if r["D"] == D and np.isfinite(r[q])]
                try:
                    fits[(q, D)] = exp_fit([r[q] for r in rr], [r["s_m"] for r in rr],
                                           _errs(rr, "se_s_m"))
                except AnalysisError:
                    pass
            rr = [r for r in rows if np.isfinite(r[f"{q}_norm"])]
            try:
                fits[(f"{q}_norm", None)] = exp_fit([r[f"{q}_norm"] for r in rr],
                                                    [r["ratio"] for r in rr],
                                                    _errs(rr, "se_ratio"))
            except AnalysisError:
                pass
        self._fits = fits
        return self._finish()

    @property
    def fits(self) -> dict:
        """{(quantity, D): exp_fit dict}; quantity u, T (per D) or u_norm, T_norm (D None)."""
        self._need()
        return self._fits

    def fit_rows(self) -> list[dict]:
        self._need()
        return [dict(quantity=q, D=D if D is not None else "all", a=f["a"], da=f["da"],
                     b=f["b"], db=f["db"], n=f["n"]) for (q, D), f in self._fits.items()]

    def plot(self, ax=None, which: str = "u"):
        """Fig. 4a (which = "u"), 4b ("T"): s_m against u(w), T(w), dashed exponential
        fits; 4c ("u_norm"), 4d ("T_norm"): s_m/s0 against u(w)/u(0), T(w)/T(0), solid fit."""
        ax = self._axes(ax)
        norm = which.endswith("_norm")
        ykey, ekey = ("ratio", "se_ratio") if norm else ("s_m", "se_s_m")
        for i, D in enumerate(sorted({r["D"] for r in self._rows})):
            rr = [r for r in self._rows if r["D"] == D]
            ax.errorbar([r[which] for r in rr], [r[ykey] for r in rr],
                        yerr=[r[ekey] for r in rr], fmt="o", color=f"C{i}", capsize=2,
                        label=f"D = {D:g} d")
            f = self._fits.get((which, D))
            if f is not None and not norm:
                # over the points' own range: a fit through points of nearly one x
                # (T(w) varies little) runs off by decades towards x = 0
                xs = np.array([r[which] for r in rr])
                pad = 0.05 * (xs.max() - xs.min())
                xx = np.linspace(xs.min() - pad, xs.max() + pad, 50)
                ax.plot(xx, f["a"] * np.exp(f["b"] * xx), "--", color=f"C{i}", lw=1)
        f = self._fits.get((which, None))
        if f is not None:
            xs = np.array([r[which] for r in self._rows])
            xx = np.linspace(0.0, np.nanmax(xs) * 1.05, 50)
            ax.plot(xx, f["a"] * np.exp(f["b"] * xx), "k-", lw=1,
                    label=rf"$a e^{{b x}}$, b = {f['b']:.2g} $\pm$ {f['db']:.1g}")
        ax.set_yscale("log")
        ax.set_xlabel({"u": "u(w) [d/τ]", "T": "T(w) [mg/d]", "u_norm": "u(w) / u(0)",
                       "T_norm": "T(w) / T(0)"}[which])
        ax.set_ylabel(r"$s_m / s_0$" if norm else r"$s_m$ [grains]")
        ax.legend(fontsize=LEGEND_SIZE)
        plain_log_ticks(ax)
        return ax


def _errs(rows, key):
    e = np.array([r[key] for r in rows], float)
    return e if e.size and np.all(np.isfinite(e) & (e > 0)) else None
