"""Write docs/validation.md, the page of checks, from the data files in docs/data/.

Every number on the page is read or recomputed from a data file (docs/data/*.json, and
profile_D5.csv through profile_D5.json), with the scripts beside them (plot_s0.py,
plot_avalanches.py, plot_fig2.py, fills.py) and the package's statistics; each data file
carries its provenance (command, seeds, wall time, machine, commit, date), which the
page's last table lists. The reasoning and the runs' histories are in
docs/notes/2026-12-24-validation-history.md. tests/test_docs_validation.py checks that
docs/validation.md is what this script writes.

    python docs/make_validation.py           # writes docs/validation.md
    python docs/make_validation.py --check   # exit 1 if docs/validation.md is not current
"""
import argparse
import importlib.util
import json
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"
OUT = HERE / "validation.md"
NOTES = "notes/2026-12-24-validation-history.md"
PROVENANCE = ("command", "seeds", "wall_time", "machine", "commit", "date")
NR = "not recorded"


# ------------------------------------------------------------------ reading
def _script(name):
    spec = importlib.util.spec_from_file_location(name, DATA / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def data(name):
    return json.loads((DATA / name).read_text())


def provenance(name, point=None):
    """A data file's provenance, a point's keys over the file's: {key: text}, every key
    of PROVENANCE ('not recorded' where the file gives none)."""
    d = data(name)
    p = {k: NR for k in PROVENANCE}
    p.update(d.get("provenance") or {})
    if point is not None:
        p.update(d["points"][point].get("provenance") or {})
    return p


def dates(text):
    """The dates a provenance's date names, 'YYYY-MM-DD, ...' (or its text)."""
    found = sorted(set(re.findall(r"\d{4}-\d{2}-\d{2}", text)))
    return ", ".join(found) if found else text


# ------------------------------------------------------------------ numbers
def pm(v, e):
    """'1.91 +- 0.17': decimals by the error (2 below 1, 1 below 10, else none)."""
    dec = 2 if e < 1 else 1 if e < 10 else 0
    return f"{v:.{dec}f} +- {e:.{dec}f}"


def size(v, e):
    """A mean size with its error [grains]: one decimal below 1000."""
    dec = 1 if v < 1000 else 0
    return f"{v:.{dec}f} +- {e:.{dec}f}"


def pval(p):
    """'5e-12' below 0.01, else '0.17'."""
    return f"{p:.0e}".replace("e-0", "e-") if p < 0.01 else f"{p:.2f}"


def sci(v):
    """An error as two significant digits: '4.5e-5', 0 as '0'."""
    return "0" if v == 0 else f"{v:.1e}".replace("e-0", "e-")


def rate(v):
    """A speed: '2.87e7'."""
    m, e = f"{v:.2e}".split("e")
    return f"{m}e{int(e)}"


def _series(points):
    """'D = 3-4 d, 20 d hoppers': the D range and hopper widths of single points."""
    Ds, ws = [p["D"] for p in points], sorted({p["width"] for p in points})
    return (f"D = {min(Ds):g}-{max(Ds):g} d, " + ", ".join(f"{w:g}" for w in ws)
            + f" d hopper{'s' * (len(Ds) > 1)}")


def tol(v):
    """A tolerance: '5e-4', '2.5e-3'."""
    m, e = f"{v:.1e}".split("e")
    return f"{m.rstrip('0').rstrip('.')}e{int(e)}"


def link(name):
    return f"[{name}](data/{name})"


def notes(anchor, text="how"):
    return f"[{text}]({NOTES}#{anchor})"


# ------------------------------------------------------------------ the checks
def engine_rows():
    """One row per row of validate_lammps.json (validate --against lammps --discharge)."""
    d = data("validate_lammps.json")
    date = dates(provenance("validate_lammps.json")["date"])
    out = []
    for r in d["rows"]:
        c = r["check"]
        if c.startswith("D=8"):
            cmd, anchor = "`hopperjam validate --against lammps --discharge`", "engine-lammps"
            measured = r["note"].split(" over ")[0] + f" (relative difference {r['rel_error']:.3f})"
            ref = f"equal within 3 sigma ({r['tol']:.2f} relative)"
        elif c.startswith("opened packing"):
            cmd, anchor = "`hopperjam validate --against lammps`", "engine-lammps"
            measured = f"{r['measured']:.4g} tau"
            ref = r["note"].split(";")[0]
        else:
            lammps = "LAMMPS" in c or "pair/local" in c or "stress/atom" in c
            cmd = "`hopperjam validate --against lammps`" if lammps else "`hopperjam validate`"
            anchor = "engine-lammps" if lammps else "engine-analytic"
            if r["unit"] == "d" and r["reference"] == 0.0:
                measured, ref = f"{sci(r['measured'])} d", f"below {tol(r['tol'])} d"
            else:
                measured = f"{sci(r['rel_error'])} relative"
                ref = f"below {tol(r['tol'])} relative"
        ok = "" if r["ok"] else " **(fails)**"
        out.append([f"{c} ({notes(anchor)})", cmd, measured + ok, ref,
                    link("validate_lammps.json"), date])
    b = data("bench_vs_lammps.json")
    sp = ", ".join(f"{r['ratio']:.2f}x on {r['threads']} thread{'s' * (r['threads'] > 1)} "
                   f"({rate(r['hopperjam'])} against {rate(r['lammps'])} grain-steps/s)"
                   for r in b["rows"])
    out.append([f"speed against LAMMPS on the benchmark case ({notes('engine-lammps')})",
                "`hopperjam bench --vs lammps --steps 20000`", sp,
                "LAMMPS on the same case and machine", link("bench_vs_lammps.json"),
                dates(provenance("bench_vs_lammps.json")["date"])])
    return out


def beverloo_rows():
    d = data("beverloo.json")
    f = d["fit"]
    date = dates(provenance("beverloo.json")["date"])
    ws = ", ".join(f"{r['W']:.2f}" for r in d["rows"])
    Ds = [r["D"] for r in d["rows"]]
    w = f"rate W(D) through one non-jamming orifice, D = {min(Ds):g}-{max(Ds):g} d ({notes('beverloo')})"
    cmd = "`hopperjam validate --beverloo`"
    dev = abs(f["b"] - 1.5) / f["db"]
    return [[w, cmd, f"W = {ws} grains/tau", "a steady rate per D", link("beverloo.json"), date],
            [f"2D Beverloo law W = C (D - k)^b ({notes('beverloo')})", cmd,
             f"b = {pm(f['b'], f['db'])} with b free ({dev:.1f} se from 3/2); with b = 3/2: "
             f"C = {pm(f['C'], f['dC'])}, k = {pm(f['k'], f['dk'])}",
             "b = 3/2 within 2 standard errors", link("beverloo.json"), date]]


def surface_rows():
    d = data("surface_D3_w20.json")
    date = dates(provenance("surface_D3_w20.json")["date"])
    out = []
    for key, rule in (("after", "level (the default)"), ("before", "random x (the old rule)")):
        r = d[key]
        spread = max(h - lo for h, lo in zip(r["highest"], r["lowest"]))
        drift = max(abs(m - r["mean"][0]) for m in r["mean"])
        ending = (f"{r['t'][-1]:.0f} tau recorded, {r['avalanches']} avalanches"
                  if r["status"] == "done"
                  else f"stopped after {r['t'][-1]:.0f} tau: over the walls' top")
        out.append([f"free surface, reinsertion {rule}: D = 3 d, w = 20 d, quick preset's "
                    f"hopper ({notes('surface')})", "`hopperjam run` (the file's configs)",
                    f"{ending}; mean within {drift:.1f} d of the opening's "
                    f"{r['mean'][0]:.1f} d; highest - lowest at most {spread:.1f} d; largest "
                    f"change at one x {max(r['max_dev_from_start']):.1f} d",
                    "the run's bounds: spread below 6 d, 1 d below the walls' top",
                    link("surface_D3_w20.json"), date])
    w = data("reinsert_wall_case.json")
    rl, b = w["right_minus_left"], w["bounds"]
    out.append([f"free surface beside a wall: one orifice of D = 5 d at the left wall of a 16 d "
                f"hopper ({notes('surface')})",
                "`pytest tests/test_protocol.py -k level_reinsertion`",
                f"right half above the left by {rl['level']:g} d (level rule), "
                f"{rl['random']:g} d (random x)",
                f"level below {b['level_below']:g} d, random above {b['random_above']:g} d "
                f"(the test's bounds)", link("reinsert_wall_case.json"),
                dates(provenance("reinsert_wall_case.json")["date"])])
    r = data("reinsert_D35_w5.json")["comparison"]
    o, n, df = r["old_seed11"], r["new_seed11"], r["difference"]
    out.append([f"the clogging runs and the reinsertion rule: D = 3.5 d, w = 5 d, seed 11 rerun "
                f"with the level rule ({notes('reinsertion')})",
                "`avalanche_sizes_for` (the file's provenance)",
                f"s_m = {n['s_m']} +- {n['se']} grains against {o['s_m']} +- {o['se']} "
                f"({df['in_se']:+.1f} se; Mann-Whitney p = {r['mann_whitney_p']:.2f})",
                "the old rule's run of the same fill and seed", link("reinsert_D35_w5.json"),
                dates(provenance("reinsert_D35_w5.json")["date"])])
    return out


def _avalanche_file(D):
    return {3.0: "avalanches_D3.json", 3.5: "avalanches_D35.json", 4.0: "avalanches_D4.json",
            4.5: "avalanches_D45.json"}[D]


def _point_key(name, n_orifices, width=None, w=None, control=False):
    for k, p in data(name)["points"].items():
        if (p["n_orifices"] == n_orifices and (width is None or p["width"] == width)
                and (w is None or p.get("w") == w)
                and (p.get("open_orifices") is not None) == control):
            return k
    raise KeyError((name, n_orifices, width, w, control))


#: every clogging run's fill height [d] (each avalanches_D*.json's description: "filled
#: to 15 d"; checked in _repeat)
HEIGHT = 15


def _repeat(name, key):
    """The command that repeats a point of an avalanches_D*.json file (validate
    --avalanches identifies a point by its D, w, orifices, hopper, fill height and seed;
    --n and --budget, as the runs had them, are in the file's provenance)."""
    d = data(name)
    assert f"filled to {HEIGHT} d" in d["description"], name
    p = d["points"][key]
    seeds = " ".join(re.findall(r"\d+", provenance(name, key)["seeds"]))
    if p["n_orifices"] == 1:
        args = f"--D {p['D']:g} --width {p['width']:g}"
    else:
        args = f"--D {p['D']:g} --D2 {p['D']:g} --w {p['w']:g} --width 20"
        if p.get("open_orifices") is not None:
            args += " --control"
    return f"`hopperjam validate --avalanches {args} --height {HEIGHT} --seed {seeds}`"


def single_rows():
    import numpy as np

    from hopperjam.validate import compare_sizes

    s0, fl = _script("plot_s0"), _script("fills")
    out = []
    ref20 = {p["D"]: p for p in s0.singles()}
    for p in s0.singles():
        name = _avalanche_file(p["D"])
        key = _point_key(name, 1, width=p["width"])
        t = p["tail"]
        out.append([f"s0 at D = {p['D']:g} d: one orifice, a {p['width']:g} d hopper "
                    f"({notes('clogging')})", _repeat(name, key),
                    f"<s> = {size(p['mean'], p['err'])} grains (n = {p['n']}); tail scale / "
                    f"<s> = {t['lam_over_mean']:.2f}, KS p = {t['ks_p']:.2f}",
                    "an exponential tail (scale / <s> = 1; the paper: \"exponential tail for "
                    "all cases\")", link(name), dates(provenance(name, key)["date"])])
    for p in s0.wider():
        name = _avalanche_file(p["D"])
        key = _point_key(name, 1, width=p["width"])
        ref = ref20.get(p["D"])
        if ref is not None:
            c = compare_sizes(np.asarray(p["sizes"]), np.asarray(ref["sizes"]), "two-sided")
            vs = (f"; {pm(c['ratio'], c['err'])} of the {ref['width']:g} d hopper's "
                  f"(p = {pval(c['p'])})")
            refcell = f"the {ref['width']:g} d hopper's s0 (two-sided rank test)"
        else:
            vs, refcell = "", "an exponential tail (scale / <s> = 1)"
            t = s0.exponential_tail(np.asarray(p["sizes"], np.int64))
            vs = f"; tail scale / <s> = {t['lam_over_mean']:.2f}, KS p = {t['ks_p']:.2f}"
        out.append([f"s0 at D = {p['D']:g} d: one centred orifice, a {p['width']:g} d hopper "
                    f"({notes('wider')})", _repeat(name, key),
                    f"<s> = {size(p['mean'], p['err'])} grains (n = {p['n']}){vs}", refcell,
                    link(name), dates(provenance(name, key)["date"])])
    f = s0.fit(s0.singles())
    fw = s0.fit(s0.widest())
    ff = fl.fit_with_fills()
    files = ", ".join(link(_avalanche_file(D)) for D in (3.0, 3.5, 4.0, 4.5))
    found = sorted({d for D in (3.0, 3.5, 4.0, 4.5) for k in data(_avalanche_file(D))["points"]
                    for d in re.findall(r"\d{4}-\d{2}-\d{2}",
                                        provenance(_avalanche_file(D), k)["date"])})
    when = f"{found[0]} to {found[-1]}" if found else NR
    widest = ", ".join(f"{p['D']:g} d: {p['width']:g} d" for p in s0.widest())
    for what, fit, cmd in ((f"s0 = A exp(C D^2), {_series(s0.singles())}", f, "plot_s0"),
                           ("the same with D = 4 d's error counted over its fills", ff,
                            "fills"),
                           (f"the same through the widest hopper at each D ({widest})", fw,
                            "plot_s0")):
        out.append([f"{what} ({notes('clogging')})", f"`python docs/data/{cmd}.py`",
                    f"C = {fit['C']:.3f} +- {fit['dC']:.3f}, A = {fit['A']:.2f} +- "
                    f"{fit['dA']:.2f}, chi2/dof = {fit['chi2']:.2f}/{fit['dof']}",
                    f"the paper: C = {data('paper.json')['claims']['C']:g}", files, when])
    sf = data("s0_forms.json")["selections"]["narrow"]
    fe, fc = (next(r for r in sf["forms"] if r["form"] == k) for k in ("exp", "critical"))
    dA = max(r["delta_aic"] for r in sf["forms"])
    out.append([f"the form of s0(D): A exp(C D^2) against A (D_c - D)^-gamma, maximum "
                f"likelihood on the sizes at D = {min(sf['D']):g}-{max(sf['D']):g} d "
                f"({sum(sf['n'])} avalanches)", "`python docs/data/s0_forms.py`",
                f"C = {fe['params']['C']:.3f} +- {fe['errors']['C']:.3f}; D_c = "
                f"{pm(fc['params']['D_c'], fc['errors']['D_c'])}, gamma = "
                f"{pm(fc['params']['gamma'], fc['errors']['gamma'])}; delta AIC = {dA:.2f}: "
                f"not told apart (at D = 5 d: s0 = {sf['s0_at_5']['exp']:.2g} against "
                f"{sf['s0_at_5']['critical']:.2g})",
                "the better law where delta AIC > 2 (Janda et al. 2008 against Zuriguel et "
                "al. 2005)", link("s0_forms.json"),
                dates(provenance("s0_forms.json")["date"])])
    s = fl.summary()
    out.append([f"the fills at D = 4 d agree: {len(s['fills'])} single-orifice fills "
                f"({notes('fills-d4')})", "`python docs/data/fills.py`",
                f"dispersion of the fill means T = {s['T']:.1f} ({len(s['fills']) - 1} dof): "
                f"p = {s['T_p']:.3f} (exponential sizes), {s['T_perm_p']:.3f} (sizes "
                f"shuffled); Kruskal-Wallis p = {s['kw_p']:.3f}",
                "one mean for every fill (p above 0.05)", link("avalanches_D4.json"),
                dates(", ".join(provenance("avalanches_D4.json", k)["date"]
                                for k in data("avalanches_D4.json")["points"]
                                if k.startswith("single")))])
    return out


def two_orifice_rows():
    f2, av = _script("plot_fig2"), _script("plot_avalanches")
    out = []
    for r in f2.rows():
        name = _avalanche_file(r["D"])
        key = _point_key(name, 2, width=r["width"], w=r["w"])
        j = r["split"]
        split = (f"; g/s0 = {pm(j['g_ratio'], j['g_ratio_err'])}, k = {j['k']:.2f}"
                 if j is not None else "")
        out.append([f"two orifices, D = {r['D']:g} d, w = {r['w']:g} d ({r['width']:g} d "
                    f"hopper): s_m/s0 ({notes('two-orifices')})", _repeat(name, key),
                    f"{pm(r['ratio'], r['ratio_err'])} (n = {r['n']}, one-sided p = "
                    f"{pval(r['p'])}){split}",
                    "1 without enhancement (the paper: above 1 at small w, near 1 beyond "
                    "w = 20 d)", link(name), dates(provenance(name, key)["date"])])
    for r in f2.rows():
        if "ratio_c" not in r:
            continue
        name = _avalanche_file(r["D"])
        key = _point_key(name, 2, width=r["width"], w=r["w"], control=True)
        (c,) = [q for q in av.ratios(DATA / name)["control"] if q["w"] == r["w"]]
        out.append([f"control, D = {r['D']:g} d, w = {r['w']:g} d: one orifice of the "
                    f"{r['width']:g} d hopper open ({notes('controls')})", _repeat(name, key),
                    f"s_c/s0 = {pm(c['ratio_s0'], c['ratio_s0_err'])} (n = {c['n']}); s_m/s_c "
                    f"= {pm(r['ratio_c'], r['ratio_c_err'])} (p = {pval(r['p_c'])})",
                    "s_c/s0 = 1: the hopper alone does not enlarge the avalanches",
                    link(name), dates(provenance(name, key)["date"])])
    rt = data("rates_two_orifices.json")
    for (_, got, verdict) in rt["verdicts"]:
        out.append(["two openings too wide to jam (D = 6 d): the discharge rate against the "
                    "gap, over twice one opening's", "`hopperjam study run "
                    "configs/studies/rate.toml --out DIR`", got.replace("W / 2 W1 at ", ""),
                    "the reference (Proc. R. Soc. A, two symmetric openings): highest at zero "
                    "separation, a minimum, then about 2", link("rates_two_orifices.json"),
                    dates(provenance("rates_two_orifices.json")["date"]) + f" ({verdict})"])
    q = data("quick_seeds.json")
    for r in q["runs"]:
        out.append([f"the main job (`--preset quick`), seed {r['seed']}: D = 3 d, the report's "
                    f"headline rows", "`hopperjam reproduce --preset quick --out runs/quick`",
                    f"s_m/s0 = {pm(*r['ratio_w2.5'])} at w = 2.5 d (p = {pval(r['p_above'])}), "
                    f"{pm(*r['ratio_w20'])} at w = 20 d (falls: p = {pval(r['p_falls'])}); "
                    f"tail scale {pm(*r['lam'])} (exponential: {r['lam_exp']:.2f}); u/v "
                    f"{pm(*r['uv_2'])} at 2 d to {r['uv_23'][0]:.0f} +- {r['uv_23'][1]:.0f} at "
                    f"23 d (p = {pval(r['p_uv'])}); {r['wall_s']} s",
                    "one-sided p < 0.01 for s_m/s0 > 1, for its fall and for the growth of u/v, "
                    "in every seed", link("quick_seeds.json"),
                    dates(provenance("quick_seeds.json")["date"])])
    return out


def flow_rows():
    from hopperjam.measure.profile import FlowProfile, profile_report

    prof = FlowProfile.from_csv(DATA / data("profile_D5.json")["data"])
    text, ok = profile_report([prof], ["d"])
    uv = dict(re.findall(r"u/v at x = +(\d+) d: ([\d.]+ \+- [\d.]+)", text))
    far = re.search(r"at x = (\d+) d: v/v\(0\) = ([\d.e-]+), u/u\(0\) = ([\d.e-]+), "
                    r"T/T\(0\) = ([\d.e-]+)", text)
    date = dates(provenance("profile_D5.json")["date"])
    cmd = "`hopperjam profile configs/profile.toml`, `hopperjam validate --profiles DIR`"
    paper = data("paper.json")["claims"]["u_over_v_45"]
    c = data("profile_collapse.json")
    return [
        [f"u/v above one orifice of D = {prof.meta['D']:g} d, at x = 10, 20 and 45 d "
         f"({notes('flow')})", cmd, f"{uv['10']}, {uv['20']}, {uv['45']}",
         f"the paper: about {paper:g} by x = 45 d", link("profile_D5.json") + " (" +
         link("profile_D5.csv") + ")", date],
        [f"v decays faster than u and T ({notes('flow')})", cmd,
         f"at x = {far[1]} d: v/v(0) = {far[2]}, u/u(0) = {far[3]}, T/T(0) = {far[4]}"
         + ("" if ok else " **(fails)**"),
         "the paper: \"the mean velocity decays much rapidly\"", link("profile_D5.json"), date],
        [f"collapse of u/u(0) and T/T(0) across D = "
         f"{', '.join(f'{x:g}' for x in c['D'])} d ({notes('flow')})",
         "`hopperjam validate --profiles DIR DIR DIR`",
         f"within a factor {c['within_factor']} out to x = {c['out_to_x']:g} d",
         "the paper: \"collapse quite nicely\"", link("profile_collapse.json"),
         dates(provenance("profile_collapse.json")["date"])],
    ]


def arch_rows():
    """One row per run of arches.json: its arches against the restricted random walk."""
    ar = _script("arches")
    d = data("arches.json")
    date = dates(provenance("arches.json")["date"])
    model = {r["D"]: r for r in d["model"]["rows"]}
    rows = []
    for run in d["runs"]:
        s = ar.summary(run)
        m = model[run["D"]]
        if s["n_arches"] < 2:
            got = (f"{s['n_arches']} arches: no jam by t = {run['discharge_time']:.0f} tau "
                   f"({run['exits']} grains left)")
        else:
            got = (f"{s['n_arches']} arches: n = {pm(*s['n'])}, span {pm(*s['span'])} d, "
                   f"aspect ratio {pm(*s['aspect'])}; 1/<s> = {1.0 / s['mean_size']:.2g}")
        rows.append([f"arches at the jams of one orifice of D = {run['D']:g} d "
                     f"([notes](notes/2026-12-24-arches.md))",
                     "`python docs/data/arches.py --make DIR ...`", got,
                     f"walk model (not a tolerance): J = {m['J']:.2g}, n = {m['n_mean']:.2f}, "
                     f"span {m['span_mean']:.2f} d; Garcimartin et al. 2010: aspect about 1",
                     link("arches.json"), date])
    return rows


# ------------------------------------------------------------------ the page
def table(header, rows):
    esc = lambda c: str(c).replace("|", "\\|")  # noqa: E731
    return "\n".join(["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
                     + ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows])


def headline():
    """The paper says / we get."""
    s0, f2 = _script("plot_s0"), _script("plot_fig2")
    paper = data("paper.json")["claims"]
    f, fw = s0.fit(s0.singles()), s0.fit(s0.widest())
    lo, hi = min(p["D"] for p in s0.widest()), max(p["D"] for p in s0.widest())
    rows = [[
        "s0 against D: s0 = A exp(C D^2)", f"C = {paper['C']:g}: \"{paper['s0']}\"",
        f"C = {f['C']:.3f} +- {f['dC']:.3f} ({_series(s0.singles())}); "
        f"{fw['C']:.3f} +- {fw['dC']:.3f} through the widest hopper at each D "
        f"(D = {lo:g}-{hi:g} d)", "avalanches_D*.json"]]
    byD = {}
    for r in f2.rows():
        byD.setdefault(r["D"], []).append(r)
    said = {min(byD): f"\"{paper['small_w']}\"; \"{paper['large_w']}\"",
            max(byD): f"\"{paper['enhancement']}\""}
    for D, rr in sorted(byD.items()):
        rows.append([f"s_m/s0 against w at D = {D:g} d", said.get(D, ""),
                     ", ".join(f"{pm(r['ratio'], r['ratio_err'])} (w = {r['w']:g} d)"
                               for r in rr), _avalanche_file(D)])
    fl = {r[0].split(" (")[0]: r for r in flow_rows()}
    uv = next(v for k, v in fl.items() if k.startswith("u/v"))
    rows.append(["u/v at x = 45 d", f"\"{paper['u_over_v']}\"",
                 f"{uv[2].split(', ')[-1]} (one orifice, D = 5 d)", "profile_D5.csv"])
    b = data("beverloo.json")["fit"]
    rows.append(["the discharge rate of a non-jamming orifice",
                 "not in the paper; the 2D Beverloo law, W = C (D - k)^(3/2)",
                 f"exponent {pm(b['b'], b['db'])} when free; C = {pm(b['C'], b['dC'])}, "
                 f"k = {pm(b['k'], b['dk'])} at 3/2", "beverloo.json"])
    by = {r["check"]: r for r in data("validate_lammps.json")["rows"]}
    pick = lambda prefix: next(r for c, r in by.items() if c.startswith(prefix))  # noqa: E731
    rows.append([
        "the engine against LAMMPS", f"\"{paper['model']}\"",
        f"forces {sci(pick('settled packing: per-particle')['rel_error'])}, contact forces "
        f"{sci(pick('settled packing: 8094')['rel_error'])}, stresses "
        f"{sci(pick('settled packing: per-grain')['rel_error'])} of the largest; exit rate "
        f"{pick('D=8')['note'].split(' over ')[0]}", "validate_lammps.json"])
    rows = [r[:3] + [link(r[3]) if "*" not in r[3] else r[3]] for r in rows]
    return table(["", "the paper says", "we get", "data"], rows)


def provenance_rows():
    out = []
    for f in sorted(DATA.glob("*.json")):
        d = data(f.name)
        p = provenance(f.name)
        out.append([link(f.name), "the file"] + [p[k] for k in PROVENANCE])
        for key, q in (d.get("points") or {}).items():
            if q.get("provenance"):
                pp = provenance(f.name, key)
                out.append(["", f"point `{key}`"]
                           + [pp[k] if pp[k] != p[k] else "" for k in PROVENANCE])
    return out


FIGURES = [
    ("surface_D3_w20.png", "the free surface against time, before and after the level "
                           "reinsertion", "python docs/data/plot_surface.py"),
    ("s0_D.png", "single-orifice avalanche sizes against D", "python docs/data/plot_s0.py"),
    ("fills_D4.png", "the D = 4 d fills' mean sizes", "python docs/data/fills.py"),
    ("avalanches_D3.png", "D = 3 d avalanche sizes",
     "python docs/data/plot_avalanches.py docs/data/avalanches_D3.json"),
    ("avalanches_D35.png", "D = 3.5 d avalanche sizes",
     "python docs/data/plot_avalanches.py docs/data/avalanches_D35.json"),
    ("timeline_D3_w5.png", "one two-orifice run: exits, jams and unjams against time",
     "hopperjam show STORE --run N --plot FILE"),
    ("fig2_validation.png", "Fig. 2 from the validation runs", "python docs/data/plot_fig2.py"),
    ("arches.png", "the arches of one-orifice runs against the restricted random walk",
     "python docs/data/arches.py"),
]


def render() -> str:
    checks = (engine_rows() + beverloo_rows() + surface_rows() + single_rows()
              + two_orifice_rows() + flow_rows() + arch_rows())
    figs = "\n\n".join(f"![{cap}](figures/{name})\n\n*{cap[0].upper() + cap[1:]}* (`{cmd}`)"
                       for name, cap, cmd in FIGURES)
    return f"""<!-- generated by `python docs/make_validation.py` from docs/data/*.json; edit the data or the script -->

# What is checked, and the numbers

Every model and measurement in hopperjam is checked against an analytic result, against
LAMMPS run on the same state, or against the paper's own numbers. Each row gives the
check, the command that repeats it, what was measured, what it is held to, the data file
that keeps the measurement with its provenance (the last table) and the date. How each
was measured, the controls and the reasoning: [the validation notes]({NOTES});
definitions: [conventions.md](conventions.md). Units: lengths in d, time in
tau = sqrt(d/g), sizes in grains, 2D stresses in mg/d; a +- b is a value and its
standard error; p: a rank test's p-value (one-sided for s_m above s0).

## The paper says / we get

{headline()}

## The checks

{table(["check", "command", "measured", "reference or tolerance", "data", "date"], checks)}

## The data files and their provenance

{table(["data", "of", "command", "seeds", "wall time", "machine", "commit", "date"],
       provenance_rows())}

## Figures

{figs}
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true",
                    help="exit 1 if docs/validation.md is stale")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        if not OUT.is_file() or OUT.read_text() != text:
            print("docs/validation.md is stale: run python docs/make_validation.py",
                  file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
