"""docs/validation.md's avalanche numbers against the sizes they come from (and its
discharge rates against docs/data/beverloo.json, the output of validate --beverloo --json).

The tables of "Clogging and unjamming" quote means, errors, counts and ratios of the
runs kept in docs/data/avalanches_D*.json; these tests recompute them with the scripts
beside the data (plot_s0.py, plot_avalanches.py) and the package's statistics, so a
table edited by hand, or data added without the table, fails here. Each quoted
number must match to the digits it is quoted with.
"""
import functools
import importlib.util
import itertools
import json
import re
from pathlib import Path

import numpy as np
import pytest

from hopperjam.validate import mean_with_error

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "data"
#: the validation runs' numbers and reasoning (moved from docs/validation.md, whose
#: tables docs/make_validation.py now writes from the data: tests/test_docs_validation.py)
DOC = (ROOT / "docs" / "notes" / "2026-12-24-validation-history.md").read_text()


def _script(name):
    spec = importlib.util.spec_from_file_location(name, DATA / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def table(header_start):
    """The rows (lists of cells, ** removed) of the markdown table whose header line
    starts with ``header_start``."""
    lines = DOC.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith(header_start))
    rows = []
    for ln in lines[i + 2:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip().replace("**", "") for c in ln.strip().strip("|").split("|")])
    return rows


def pm(cell):
    """'40.8 +- 2.8' -> (40.8, 2.8, decimals of each)."""
    a, b = (t.strip() for t in cell.split("+-"))
    dec = lambda t: len(t.split(".")[1]) if "." in t else 0  # noqa: E731
    return float(a), float(b), dec(a), dec(b)


def assert_quoted(cell, value, err, what):
    v, e, dv, de = pm(cell)
    assert round(value, dv) == pytest.approx(v), f"{what}: quoted {cell}, data {value:.4g}"
    assert round(err, de) == pytest.approx(e), f"{what}: quoted {cell}, data +- {err:.4g}"


def test_data_files_are_consistent():
    """Every run's sizes are positive integers; per-orifice sizes, where kept, add up
    to them; unjam counts, where kept, have one column per orifice; the unfinished
    avalanche's exits, where kept, are a count."""
    files = sorted(DATA.glob("avalanches_D*.json"))
    assert files
    for f in files:
        for key, p in json.loads(f.read_text())["points"].items():
            for r in p["runs"]:
                s = np.asarray(r["sizes"])
                assert s.size and s.dtype.kind == "i" and (s > 0).all(), (f.name, key)
                if r.get("per_orifice") is not None:
                    po = np.asarray(r["per_orifice"])
                    assert po.shape == (s.size, p["n_orifices"]), (f.name, key)
                    assert (po.sum(axis=1) == s).all(), (f.name, key)
                if r.get("unjams") is not None:
                    assert np.asarray(r["unjams"]).shape == (s.size, p["n_orifices"])
                if "open" in r:  # the unfinished last avalanche's exits so far
                    assert isinstance(r["open"], int) and r["open"] >= 0, (f.name, key)


def test_single_orifice_table_and_fit_match_the_data():
    s0 = _script("plot_s0")
    points = s0.singles()
    single = {p["D"]: p for p in points}
    rows = table("| D [d] | n | <s> +- se [grains] | tail scale")
    assert sorted(float(r[0]) for r in rows) == sorted(single)
    for D, n, mean, tail, ks in rows:
        p = single[float(D)]
        assert int(n) == p["n"], f"D = {D}: n"
        assert_quoted(mean, p["mean"], p["err"], f"D = {D}: <s>")
        t = p["tail"]
        assert float(tail) == pytest.approx(round(t["lam_over_mean"], 2)), f"D = {D}: tail"
        assert float(ks) == pytest.approx(round(t["ks_p"], 2)), f"D = {D}: KS p"
    f = s0.fit(points)
    m = re.search(r"C = ([\d.]+) \+- ([\d.]+)\*\* \(the\s+paper: 0\.26\), A = ([\d.]+) \+- "
                  r"([\d.]+), chi2/dof = ([\d.]+)/(\d+)", DOC)
    assert m, "the fit's sentence"
    assert_quoted(f"{m[1]} +- {m[2]}", f["C"], f["dC"], "C")
    assert_quoted(f"{m[3]} +- {m[4]}", f["A"], f["dA"], "A")
    assert float(m[5]) == pytest.approx(round(f["chi2"], 2)) and int(m[6]) == f["dof"]


def test_local_slopes_of_the_single_series_match_the_data():
    """The local slopes ln(s2/s1)/(D2^2 - D1^2) of the 20 d series that validation.md
    quotes beside the fit."""
    s0 = _script("plot_s0")
    (a, b, c, e), (a2, b2, c2, e2) = s0.local_slopes(s0.singles())
    assert (a, b, a2, b2) == (3.0, 3.5, 3.5, 4.0)
    m = re.search(r"the local slope ln\(s2/s1\)/\(D2\^2 - D1\^2\) being ([\d.]+ \+- [\d.]+) "
                  r"from D = 3 to 3\.5 d and ([\d.]+ \+- [\d.]+) from 3\.5 to 4 d",
                  " ".join(DOC.split()))
    assert m, "the sentence on the local slopes"
    assert_quoted(m[1], c, e, "slope 3-3.5 d")
    assert_quoted(m[2], c2, e2, "slope 3.5-4 d")


def _assert_unjams(points, w, n, events, with_unjam, what):
    """A table's "unjam events" and "avalanches with an unjam" cells against the
    two-orifice point at gap ``w`` of a data file's ``points``, over the runs that kept
    their unjams ("k of m" where some runs did not)."""
    (key,) = [k for k, q in points.items() if q["n_orifices"] == 2 and q["w"] == w
              and q.get("open_orifices") is None]
    un = [np.asarray(run["unjams"]) for run in points[key]["runs"]
          if run.get("unjams") is not None]
    assert int(events) == sum(int(u.sum()) for u in un), f"{what}: unjam events"
    k = sum(int((u.sum(axis=1) > 0).sum()) for u in un)
    m = sum(len(u) for u in un)
    assert with_unjam in {f"{k} of {m}"} | ({str(k)} if m == n else set()), \
        f"{what}: avalanches with an unjam"


def test_two_orifice_tables_match_the_data():
    av = _script("plot_avalanches")
    d3 = av.ratios(DATA / "avalanches_D3.json")
    by_w = {r["w"]: r for r in d3["double"]}
    rows = table("| w [d] | seeds | n | s_m +- se | s_m / s0 |")
    assert sorted(float(r[0]) for r in rows) == sorted(by_w)
    pts3 = json.loads((DATA / "avalanches_D3.json").read_text())["points"]
    for r in rows:
        p = by_w[float(r[0])]
        assert int(r[2]) == p["n"], f"D = 3, w = {r[0]}: n"
        assert_quoted(r[4], p["ratio"], p["ratio_err"], f"D = 3, w = {r[0]}: s_m/s0")
        _assert_unjams(pts3, float(r[0]), p["n"], r[6], r[7], f"D = 3, w = {r[0]}")
    by_d = {3.0: d3, 3.5: av.ratios(DATA / "avalanches_D35.json"),
            4.0: av.ratios(DATA / "avalanches_D4.json")}
    by_dw = {(D, r["w"]): r for D, res in by_d.items() for r in res["double"]}
    pts = {D: json.loads((DATA / f"avalanches_D{n}.json").read_text())["points"]
           for D, n in ((3.0, "3"), (3.5, "35"), (4.0, "4"))}
    rows = table("| D [d] | w [d] | n | s_m +- se | s0 +- se | s_m / s0 |")
    have = {(float(r[0]), float(r[1])) for r in rows}
    assert have <= set(by_dw) and {k for k in by_dw if k[0] > 3.0} <= have, \
        "a row for every point above D = 3 d (D = 3 d: the table before)"
    for r in rows:
        D, w = float(r[0]), float(r[1])
        p = by_dw[(D, w)]
        assert int(r[2]) == p["n"], f"D = {r[0]}, w = {r[1]}: n"
        assert_quoted(r[3], *mean_with_error(np.asarray(p["sizes"]) / 2.0),
                      f"D = {r[0]}, w = {r[1]}: s_m")
        assert_quoted(r[5], p["ratio"], p["ratio_err"], f"D = {r[0]}, w = {r[1]}: s_m/s0")
        s0 = by_d[D]["single"][0]
        assert_quoted(r[4], s0["mean"], s0["err"], f"D = {r[0]}: s0")
        _assert_unjams(pts[D], w, p["n"], r[7], r[8], f"D = {r[0]}, w = {r[1]}")


def test_fig2_rows_match_the_tables():
    """plot_fig2.py (the paper's Fig. 2 from every data file) gives each two-orifice
    point's s_m/s0 as plot_avalanches.py does, and the s_m/s_c that the control tables
    quote."""
    f2, av = _script("plot_fig2"), _script("plot_avalanches")
    rows = f2.rows()
    by = {(r["D"], r["w"]): r for r in rows}
    for f in sorted(DATA.glob("avalanches_D*.json")):
        if "single" not in json.loads(f.read_text())["points"]:
            continue  # D = 4.5 d: one centred orifice in a 40 d hopper only
        res = av.ratios(f)
        for p in res["double"]:
            r = by.pop((res["single"][0]["D"], p["w"]))
            assert (r["n"], r["ratio"], r["ratio_err"]) == (p["n"], p["ratio"], p["ratio_err"])
            assert r["s_m"] == pytest.approx(np.mean(p["sizes"]) / 2.0)
    assert not by, "a two-orifice point without its file's single-orifice point"
    for r in rows:  # s_m = g k where every run kept its unjams
        if r["split"] is not None and r["split"]["n_split"] == r["n"]:
            assert r["split"]["g"] * r["split"]["k"] == pytest.approx(r["s_m"])
    by = {(r["D"], r["w"]): r for r in rows}
    quoted = [(3.0, r[0], r[6]) for r in table("| control, w [d] | hopper width [d] |")]
    quoted += [(float(r[0]), r[1], r[7])
               for r in table("| D [d] | w [d] | hopper [d] | n | s_c")
               if not r[1].startswith("one centred")]
    assert len(quoted) == sum("ratio_c" in r for r in rows) == 8
    for D, w, cell in quoted:
        r = by[(D, float(w))]
        assert_quoted(cell, r["ratio_c"], r["ratio_c_err"], f"D = {D:g}, w = {w}: s_m/s_c")


def test_control_tables_match_the_data():
    av = _script("plot_avalanches")
    files = {"3.5": "avalanches_D35.json", "4": "avalanches_D4.json"}  # by the D column
    for name, header in [("avalanches_D3.json", "| control, w [d] | hopper width [d] |"),
                         (None, "| D [d] | w [d] | hopper [d] | n | s_c")]:
        rows = table(header)
        assert rows
        for r in rows:
            res = av.ratios(DATA / (name or files[r[0]]))
            ctrl = {q["w"]: q for q in res["control"]}
            wide = {q["width"]: q for q in res["wide"]}
            cells = r[1:] if header.startswith("| D") else r
            w, width, n, _, ratio = cells[:5]
            p = wide[float(width)] if w.startswith("one centred") else ctrl[float(w)]
            assert int(n) == p["n"], f"{name}, {w}: n"
            assert_quoted(ratio, p["ratio_s0"], p["ratio_s0_err"], f"{name}, {w}: s/s0")


def test_wider_hopper_sentence_matches_the_data():
    """The D = 4 d points of wider hoppers: each one's n, <s> and ratio to the 20 d
    hopper's, and the fit with it in place of the 20 d point, as validation.md quotes
    them (every such sentence, and one for every wider hopper in the data)."""
    s0, av = _script("plot_s0"), _script("plot_avalanches")
    text = " ".join(DOC.split())
    wide = {r["width"]: r for r in av.ratios(DATA / "avalanches_D4.json")["wide"]}
    said = set()
    for m in re.finditer(r"one centred orifice of D = 4 d in a hopper (\d+) d wide [^.]*?: "
                         r"n = (\d+), <s> = ([\d.]+ \+- [\d.]+) grains, ([\d.]+ \+- [\d.]+) "
                         r"of the 20 d hopper's \(two-sided p = ([\d.e-]+)\)", text):
        p = wide[float(m[1])]
        said.add(float(m[1]))
        assert int(m[2]) == p["n"]
        assert_quoted(m[3], p["mean"], p["err"], f"D = 4, {m[1]} d: <s>")
        assert_quoted(m[4], p["ratio_s0"], p["ratio_s0_err"], f"D = 4, {m[1]} d: s/s0")
        assert float(m[5]) == pytest.approx(float(f"{p['p']:.1g}"))
    assert said == set(wide), "a sentence for each wider D = 4 d hopper"
    fitted = set()
    for m in re.finditer(r"With the (\d+) d point in place of the 20 d one, the fit gives "
                         r"C = ([\d.]+ \+- [\d.]+), A = ([\d.]+ \+- [\d.]+), "
                         r"chi2/dof = ([\d.]+)/(\d+)", text):
        (w4,) = [q for q in s0.wider() if q["D"] == 4.0 and q["width"] == float(m[1])]
        p = wide[float(m[1])]
        assert (w4["n"], w4["mean"], w4["err"]) == (p["n"], p["mean"], p["err"])
        f = s0.fit_in_place(s0.singles(), w4)
        fitted.add(float(m[1]))
        assert_quoted(m[2], f["C"], f["dC"], f"C ({m[1]} d at D = 4)")
        assert_quoted(m[3], f["A"], f["dA"], f"A ({m[1]} d at D = 4)")
        assert float(m[4]) == pytest.approx(round(f["chi2"], 2)) and int(m[5]) == f["dof"]
    assert fitted == set(wide), "the fit with each wider D = 4 d hopper's point"


def test_widest_hopper_series_matches_the_data():
    """validation.md on the widest hopper at each D (plot_s0.widest()): the point of a D
    measured in a wide hopper only (4.5 d) with its n, <s> and censored <s>c, the local
    slopes between neighbouring D, and the fit through them, as the data give them."""
    import hopperjam.validate as V

    s0 = _script("plot_s0")
    text = " ".join(DOC.split())
    far = s0.widest()
    single_D = {p["D"] for p in s0.singles()}
    only = [p for p in far if p["D"] not in single_D]
    assert only, "a D measured in a wide hopper only"
    for p in only:
        m = re.search(rf"At D = {p['D']:g} d, one centred orifice in a hopper "
                      rf"{p['width']:g} d wide [^:]*: n = (\d+), <s> = ([\d.]+ \+- [\d.]+) "
                      rf"grains", text)
        assert m, f"the sentence on D = {p['D']:g} d"
        assert int(m[1]) == p["n"]
        assert_quoted(m[2], p["mean"], p["err"], f"D = {p['D']:g} d: <s>")
        m = re.search(rf"D = {p['D']:g} d [^.]*?(\d+) exits in all: <s>c = (\d+) grains", text)
        assert m and int(m[1]) == p["open"], f"D = {p['D']:g} d: the unfinished exits"
        assert int(m[2]) == round(p["mean_c"]), f"D = {p['D']:g} d: <s>c"
        # against the point of a hopper as wide at the D before it
        (prev,) = [q for q in s0.singles() + s0.wider()
                   if q["D"] == far[far.index(p) - 1]["D"] and q["width"] == p["width"]]
        c = V.compare_sizes(np.asarray(p["sizes"]), np.asarray(prev["sizes"]), "two-sided")
        m = re.search(rf"That is ([\d.]+ \+- [\d.]+) times the same hopper's <s> at D = "
                      rf"{prev['D']:g} d \(two-sided p = ([\d.e-]+)\)", text)
        assert m, f"D = {p['D']:g} d against {prev['D']:g} d"
        assert_quoted(m[1], c["ratio"], c["err"], f"D = {p['D']:g} d / {prev['D']:g} d")
        assert float(m[2]) == pytest.approx(float(f"{c['p']:.1g}"))
    slopes = {(a, b): (c, e) for a, b, c, e in s0.local_slopes(far)}
    said = set()
    sentence = re.search(r"The widest hoppers' local slope (.*?): ", text)
    assert sentence, "the sentence on the widest hoppers' local slopes"
    for m in re.finditer(r"from ([\d.]+) to ([\d.]+) d is ([\d.]+ \+- [\d.]+)", sentence[1]):
        key = (float(m[1]), float(m[2]))
        said.add(key)
        assert_quoted(m[3], *slopes[key], f"slope {m[1]}-{m[2]} d")
    assert said == set(slopes), "every local slope of the widest hoppers"
    m = re.search(r"Through the widest hopper's point at each D \([^)]*\): C = ([\d.]+ \+- [\d.]+), "
                  r"A = ([\d.]+ \+- [\d.]+), chi2/dof = ([\d.]+)/(\d+)", text)
    assert m, "the widest hoppers' fit"
    f = s0.fit(far)
    assert_quoted(m[1], f["C"], f["dC"], "C (widest)")
    assert_quoted(m[2], f["A"], f["dA"], "A (widest)")
    assert float(m[3]) == pytest.approx(round(f["chi2"], 2)) and int(m[4]) == f["dof"]


def test_study_estimate_prior_is_the_measured_law():
    """The s0 prior of the study estimate (studies._S0_PRIOR = (A, C), s0 = A exp(C D^2))
    is validation.md's fit through the widest hopper's point at each D (3 to 4.5 d, the
    paper preset's range), rounded: data added to docs/data without the prior fails
    here."""
    from hopperjam.studies import _S0_PRIOR

    s0 = _script("plot_s0")
    f = s0.fit(s0.widest())
    assert _S0_PRIOR == (round(f["A"], 2), round(f["C"], 3))


def test_fills_paragraph_matches_the_data():
    """validation.md's table of the D = 4 d fills and its sentences on them (the tests
    across fills, the fit with the error over fills) are what docs/data/fills.py
    computes from the data."""
    fl = _script("fills")
    s = fl.summary()
    rows = table("| hopper width [d] | seed | n | <s> +- se [grains] |")
    assert len(rows) == len(s["fills"]), "a row for every fill"
    for cells, r in zip(rows, s["fills"]):
        assert (float(cells[0]), int(cells[1]), int(cells[2])) == (r["width"], r["seed"], r["n"])
        assert_quoted(cells[3], r["mean"], r["se"], f"fill {r['width']:g} d, seed {r['seed']}")
        assert cells[4] == f"{r['rho']:+.2f} ({r['rho_p']:.2f})"
    assert fl.sentences(s) in " ".join(DOC.split())


def test_jam_split_table_matches_the_data():
    """validation.md's "Where the enhancement comes from": g, g/s0 and k of every
    two-orifice point (plot_fig2.rows(), analysis.core.jam_split), and s_m/s0."""
    f2 = _script("plot_fig2")
    by = {(r["D"], r["w"]): r for r in f2.rows() if r["split"] is not None}
    rows = table("| D [d] | w [d] | avalanches | g +- se [grains] | g / s0 | k |")
    assert {(float(r[0]), float(r[1])) for r in rows} == set(by), "a row for every point"
    for r in rows:
        p = by[(float(r[0]), float(r[1]))]
        j, what = p["split"], f"D = {r[0]}, w = {r[1]}"
        assert int(r[2]) == j["n_split"], f"{what}: avalanches"
        assert_quoted(r[3], j["g"], j["g_err"], f"{what}: g")
        assert_quoted(r[4], j["g_ratio"], j["g_ratio_err"], f"{what}: g/s0")
        assert float(r[5]) == pytest.approx(round(j["k"], 2)), f"{what}: k"
        assert_quoted(r[6], p["ratio"], p["ratio_err"], f"{what}: s_m/s0")


@functools.cache
def _fig2_rows():
    """plot_fig2.rows(), computed once for the tests (which only read them)."""
    return _script("plot_fig2").rows()


def _D4_row(w):
    """plot_fig2.rows()'s row of the D = 4 d two-orifice point at gap ``w`` [d]."""
    (r,) = [q for q in _fig2_rows() if q["D"] == 4.0 and q["w"] == w]
    return r


def _D4_two_orifice_point(key, start, end):
    """plot_fig2.rows()'s row of the D = 4 d two-orifice point ``key`` of the data,
    the data file's points, and validation.md's text from ``start`` to ``end``."""
    pts = json.loads((DATA / "avalanches_D4.json").read_text())["points"]
    r = _D4_row(pts[key]["w"])
    text = " ".join(DOC.split())
    i = text.index(start)
    return r, pts, text[i:text.index(end, i)]


def p1(x):
    """A small p-value as validation.md quotes it: 9e-6."""
    return f"{x:.0e}".replace("e-0", "e-")


def _listed(items):
    """'a', 'a and b', 'a, b and c'."""
    items = [str(x) for x in items]
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + f" and {items[-1]}"


def _sizes_by_fill(runs):
    """'of a, b and c grains (seed 11) and d and e (seed 23)' of the runs' sizes (a run
    of one avalanche: its size alone; three runs: '..., ... (seed 23) and ... (seed 37)')."""
    listed = [_listed(q["sizes"]) + (" grains" if k == 0 else "") + f" (seed {q['seed']})"
              for k, q in enumerate(runs)]
    return "of " + _listed(listed)


def _open_by_fill(runs):
    """'(a and b exits so far)' of the runs' unfinished exits."""
    return f"({_listed(q['open'] for q in runs)} exits so far)"


def _control_sentence(pts, key, centred=None, ref="single40"):
    """'n = .., s_c = .. +- .. grains, .. +- .. of s0 (two-sided p = ..)' of the control
    point ``key``, and with ``centred`` (how the text names the hopper of the centred
    orifice point ``ref``) ' and .. +- .. of CENTRED centred orifice (p = ..)'. Returns
    (the sentence, the control's sizes)."""
    from hopperjam.analysis.core import mean_with_error
    from hopperjam.validate import compare_sizes, pooled_sizes
    sc = pooled_sizes(pts[key])
    mc, ec = mean_with_error(sc)
    c0 = compare_sizes(sc, pooled_sizes(pts["single"]), "two-sided")
    out = (f"n = {sc.size}, s_c = {mc:.1f} +- {ec:.1f} grains, {c0['ratio']:.2f} +- "
           f"{c0['err']:.2f} of s0 (two-sided p = {c0['p']:.2f})")
    if centred is not None:
        c40 = compare_sizes(sc, pooled_sizes(pts[ref]), "two-sided")
        out += (f" and {c40['ratio']:.2f} +- {c40['err']:.2f} of {centred} centred orifice "
                f"(p = {c40['p']:.2f})")
    return out, sc


def _two_fill_point(key, ref, width, start, end):
    """The D = 4 d two-fill point ``key`` and its paragraph (``_D4_two_orifice_point``),
    after the checks both such paragraphs share: the point and the centred-orifice point
    ``ref`` are ``width`` d wide, each fill's sizes, the unjams in how many avalanches,
    and each run's unfinished exits. Returns (row, points, paragraph, runs, unjams)."""
    r, pts, par = _D4_two_orifice_point(key, start, end)
    runs = pts[key]["runs"]
    assert pts[key]["width"] == pts[ref]["width"] == width
    assert _sizes_by_fill(runs) in par
    un = np.concatenate([np.asarray(q["unjams"]) for q in runs])
    assert f"{int(un.sum())} unjams in {int((un.sum(axis=1) > 0).sum())} of the {r['n']}" in par
    assert _open_by_fill(runs) in par
    return r, pts, par, runs, un


def test_two_orifices_D4_sentence_matches_the_data():
    """The D = 4 d two-orifice paragraph: the sizes, the unfinished exits, <s>c/2 and
    its ratio to s0, the exits T and the 95 % interval of s_m and over s0."""
    r, pts, par = _D4_two_orifice_point("w5", "**Two orifices of D = 4 d**",
                                        "**D = 4 d, w = 20 d**")
    runs = pts["w5"]["runs"]
    assert _sizes_by_fill(runs) in par
    n = [len(q["sizes"]) for q in runs]
    assert f"{['four', 'five', 'six', 'seven', 'eight'][sum(n) - 4]} finished in the" in par
    big = max(range(n[0]), key=lambda i: runs[0]["sizes"][i])
    assert f"with {sum(runs[0]['unjams'][big])} unjams)" in par
    assert f"the {runs[0]['sizes'][big]}-grain one" in par
    assert f"{sum(sum(map(sum, q['unjams'])) for q in runs)} in all" in par
    assert _open_by_fill(runs) in par
    assert f"<s>c/2 = {r['s_m_c']:.0f} grains, {r['s_m_c'] / r['s0']:.1f} times s0" in par
    t = sum(sum(q["sizes"]) for q in runs) + r["open"]
    assert f"the T = {t} exits that hold the {r['n']} ends" in par
    lo, hi = r["s_m_ci"]
    assert f"is {lo:.0f} to {hi:.0f} grains, {lo / r['s0']:.1f} to {hi / r['s0']:.0f} times s0" \
        in par
    assert f"up to {max(max(q['sizes']) for q in runs) // 389} times the hopper's" in par


def test_two_orifices_D4_w20_sentence_matches_the_data():
    """The D = 4 d, w = 20 d paragraph: each fill's sizes, the unjams, s_m and its ratio
    to s0 (the 20 d hopper) and to the centred orifice of the same 40 d hopper (point
    single40), with the one-sided rank test's p, and the jam split's g/s0 and k."""
    from hopperjam.validate import enhancement, pooled_sizes
    r, pts, par, runs, un = _two_fill_point(
        "w20", "single40", 40.0, "**D = 4 d, w = 20 d**",
        "**D = 4 d, w = 10 d, and the control of w = 20 d**")
    assert f"s_m = {r['s_m']:.0f} +- {r['s_m_err']:.0f} grains" in par
    assert f"{r['ratio']:.2f} +- {r['ratio_err']:.2f} times s0 (one-sided p = {p1(r['p'])})" in par
    e = enhancement(pooled_sizes(pts["w20"]), pooled_sizes(pts["single40"]))
    assert f"{e['ratio']:.2f} +- {e['err']:.2f} times the centred orifice's" in par
    assert f"grains; p = {p1(e['p'])};" in par
    j = r["split"]
    assert f"g/s0 = {j['g_ratio']:.2f} +- {j['g_ratio_err']:.2f}" in par
    assert f"k = {j['k']:.2f}" in par


def test_D4_w10_and_control_sentence_matches_the_data():
    """The D = 4 d, w = 10 d paragraph and the w = 20 d control's: each fill's sizes, the
    unjams and unfinished exits, s_m and its ratios to s0 and to the 30 d hopper's
    centred orifice (point single30), by fill too, the censored interval, and the
    control's s_c, its ratios to s0 and to the 40 d hopper's centred orifice, and s_m/s_c
    (plot_fig2's)."""
    from hopperjam.analysis.core import mean_with_error as mwe
    from hopperjam.validate import enhancement, pooled_sizes
    r, pts, par, runs, un = _two_fill_point(
        "w10", "single30", 30.0, "**D = 4 d, w = 10 d, and the control",
        "**The control of D = 4 d, w = 5 d**")
    sizes = np.concatenate([q["sizes"] for q in runs])
    big = int(np.argmax(sizes))
    assert (f"of the {r['n']} (the largest, {sizes[big]} grains, had "
            f"{int(un[big].sum())})") in par
    assert f"s_m = {r['s_m']:.0f} +- {r['s_m_err']:.0f} grains, {r['ratio']:.2f} +- " \
           f"{r['ratio_err']:.2f} times s0 (one-sided p = {p1(r['p'])})" in par
    e = enhancement(pooled_sizes(pts["w10"]), pooled_sizes(pts["single30"]))
    m30, e30 = mwe(pooled_sizes(pts["single30"]))
    assert (f"{e['ratio']:.2f} +- {e['err']:.2f} times the centred orifice's of a hopper of "
            f"the same 30 d width (point single30, {m30:.1f} +- {e30:.1f} grains; "
            f"p = {p1(e['p'])})") in par
    for q in runs:  # by fill
        eq = enhancement(np.asarray(q["sizes"], float), pooled_sizes(pts["single"]))
        assert (f"seed {q['seed']}, n = {len(q['sizes'])}: {eq['ratio']:.2f} +- "
                f"{eq['err']:.2f}") in par
    lo, hi = r["s_m_ci"]
    assert f"<s>c/2 = {r['s_m_c']:.0f} grains" in par
    assert (f"{lo:.0f} to {hi:.0f} grains, {lo / r['s0']:.1f} to {hi / r['s0']:.1f} times "
            f"s0") in par
    assert f"Two fills and {r['n']} avalanches fix it to about " \
           f"{round(100 * r['s_m_err'] / r['s_m'])} %" in par
    j = r["split"]
    assert f"g/s0 = {j['g_ratio']:.2f} +- {j['g_ratio_err']:.2f}, k = {j['k']:.2f}" in par
    c = pts["control_w20"]
    assert (c["open_orifices"], c["width"], c["w"]) == ([0], 40.0, 20.0)
    assert c["runs"][0]["seed"] == pts["w20"]["runs"][0]["seed"] == 11  # the same fill
    assert _control_sentence(pts, "control_w20", "the same hopper's")[0] in par
    r20 = _D4_row(20.0)
    assert (f"s_m/s_c = {r20['ratio_c']:.2f} +- {r20['ratio_c_err']:.2f} (one-sided "
            f"p = {p1(r20['p_c'])};") in par


def test_D4_w5_control_sentence_matches_the_data():
    """The control of D = 4 d, w = 5 d: the same 25 d hopper and seed 11 fill as the w = 5 d
    point's first run with one orifice open; its n, s_c and ratio to s0, the unfinished
    exits, and s_m/s_c pooled and for the control's own fill alone."""
    from hopperjam.validate import compare_sizes
    r, pts, par = _D4_two_orifice_point("w5", "**The control of D = 4 d, w = 5 d**",
                                        "**D = 4 d, w = 30 d, and its control**")
    c = pts["control_w5"]
    assert (c["open_orifices"], c["width"], c["w"]) == ([0], pts["w5"]["width"], 5.0)
    assert c["runs"][0]["seed"] == pts["w5"]["runs"][0]["seed"] == 11  # the same fill
    said, sc = _control_sentence(pts, "control_w5")
    assert said in par
    assert f"({c['runs'][0]['open']} exits so far)" in par
    assert (f"s_m/s_c = {r['ratio_c']:.2f} +- {r['ratio_c_err']:.2f} (one-sided "
            f"p = {p1(r['p_c'])};") in par
    s11 = np.asarray(pts["w5"]["runs"][0]["sizes"], float)
    a = compare_sizes(s11 / 2.0, sc, "greater")
    assert (f"fill and {['no', 'one', 'two', 'three'][s11.size]} avalanches, "
            f"{a['ratio']:.1f} +- {a['err']:.1f}, p = {p1(a['p'])})") in par


def test_D4_w30_and_control_sentence_matches_the_data():
    """The D = 4 d, w = 30 d paragraph: each fill's sizes, the unjams, the unfinished
    exits, s_m and its ratios to s0 (pooled and by fill) and to the same (50 d)
    hopper's centred orifice with the one-sided rank tests' p, the censored <s>c/2 and
    95 % interval of s_m, the jam split's g/s0 and k (plot_fig2's); its control (the same
    hopper and the three runs' fills, one orifice open): its sizes and unfinished exits
    by fill, the fills' rank test, n, s_c and its ratios to s0 and to the same hopper's
    centred orifice (point single50, whose own ratio to s0 the text gives too), its censored mean and 95 % interval, s_m/s_c pooled and fill by
    fill, the 50 d control against the 40 d one; and the 30 d sizes against 20 d's."""
    from hopperjam.analysis.core import censored_interval, censored_mean, fill_spread
    from hopperjam.validate import compare_sizes, enhancement, pooled_sizes
    r, pts, par = _D4_two_orifice_point("w30", "**D = 4 d, w = 30 d, and its control**",
                                        "**Where the enhancement comes from**")
    p = pts["w30"]
    runs = p["runs"]
    assert (p["width"], p["w"], p["n_orifices"]) == (50.0, 30.0, 2)
    assert [q["seed"] for q in runs] == [11, 23, 37]
    assert _sizes_by_fill(runs) in par
    un = np.concatenate([np.asarray(q["unjams"]) for q in runs])
    assert f"{int(un.sum())} unjams in {int((un.sum(axis=1) > 0).sum())} of the {r['n']}" in par
    assert _open_by_fill(runs) in par
    assert f"s_m = {r['s_m']:.0f} +- {r['s_m_err']:.0f} grains" in par
    assert f"{r['ratio']:.2f} +- {r['ratio_err']:.2f} times s0 (one-sided p = {p1(r['p'])};" in par
    s0 = pooled_sizes(pts["single"])
    for q in runs:
        if len(q["sizes"]) > 1:  # (a fill of one avalanche has no error of its own)
            e = enhancement(np.asarray(q["sizes"], float), s0)
            assert (f"seed {q['seed']}, n = {len(q['sizes'])}: {e['ratio']:.2f} +- "
                    f"{e['err']:.2f}") in par
    assert pts["single50"]["width"] == p["width"] and pts["single50"]["n_orifices"] == 1
    e = enhancement(pooled_sizes(p), pooled_sizes(pts["single50"]))
    assert (f"{e['ratio']:.2f} +- {e['err']:.2f} times the centred orifice's of the same "
            f"50 d hopper (point single50; p = {p1(e['p'])})") in par
    lo, hi = r["s_m_ci"]
    assert f"<s>c/2 = {r['s_m_c']:.0f} grains" in par
    assert (f"{lo:.0f} to {hi:.0f} grains, {lo / r['s0']:.1f} to {hi / r['s0']:.1f} times "
            f"s0") in par
    assert f"fix s_m to about {round(100 * r['s_m_err'] / r['s_m'])} %" in par
    j = r["split"]
    assert f"g/s0 = {j['g_ratio']:.2f} +- {j['g_ratio_err']:.2f}, k = {j['k']:.2f}" in par
    c = pts["control_w30"]
    assert (c["open_orifices"], c["width"], c["w"]) == ([0], 50.0, 30.0)
    # the same fills as the two-orifice runs, one control run per fill
    assert [q["seed"] for q in c["runs"]] == [q["seed"] for q in runs] == [11, 23, 37]
    said, sc = _control_sentence(pts, "control_w30", "the same hopper's", ref="single50")
    assert said in par
    s50 = pooled_sizes(pts["single50"])
    c50 = compare_sizes(s50, s0, "two-sided")
    x = compare_sizes(sc, s50, "two-sided")
    assert (f"gives {c50['ratio']:.2f} +- {c50['err']:.2f} of s0 ({s50.size} avalanches, "
            f"p = {c50['p']:.1g}), and the control's orifice, 17 d off the centre line, "
            f"{x['ratio']:.2f} +- {x['err']:.2f} times that (p = {x['p']:.2f};") in par
    assert "15 avalanches finished, " + _sizes_by_fill(c["runs"]) in par
    assert _open_by_fill(c["runs"]) in par
    kw = fill_spread([q["sizes"] for q in c["runs"]])
    assert f"the three fills agree (Kruskal-Wallis p = {kw['p']:.2f})" in par
    oc = sum(q["open"] for q in c["runs"])
    lo, hi = censored_interval(sc, oc)
    assert (f"<s>c = {censored_mean(sc, oc):.0f} grains and the 95 % interval of the "
            f"control's mean is {lo:.0f} to {hi:.0f} grains, {lo / r['s0']:.1f} to "
            f"{hi / r['s0']:.1f} times s0") in par
    assert (f"s_m/s_c = {r['ratio_c']:.2f} +- {r['ratio_c_err']:.2f} (one-sided "
            f"p = {r['p_c']:.2f};") in par
    for q, qc in zip(runs, c["runs"]):  # each fill against its own control
        s = np.asarray(q["sizes"], float)
        a = compare_sizes(s / 2.0, np.asarray(qc["sizes"], float), "greater")
        if s.size > 1:
            assert (f"seed {q['seed']}, {a['ratio']:.2f} +- {a['err']:.2f}, "
                    f"p = {a['p']:.2f}") in par
        else:
            assert f"seed {q['seed']}'s one avalanche, {a['ratio']:.1f} times" in par
    a = compare_sizes(sc, pooled_sizes(pts["control_w20"]), "two-sided")
    assert (f"(the two controls against each other: {a['ratio']:.2f} +- {a['err']:.2f}, "
            f"two-sided p = {a['p']:.2f})") in par
    c0 = compare_sizes(sc, s0, "two-sided")
    assert f"gives avalanches {c0['ratio']:.1f} times s0 (three fills, p = {c0['p']:.2f})" in par
    r5, r20 = _D4_row(5.0), _D4_row(20.0)
    assert (f"{r5['ratio_c']:.1f} +- {r5['ratio_c_err']:.1f} at w = 5 d, "
            f"{r20['ratio_c']:.2f} +- {r20['ratio_c_err']:.2f} at 20 d and "
            f"{r['ratio_c']:.2f} +- {r['ratio_c_err']:.2f} at 30 d") in par
    w = compare_sizes(pooled_sizes(p), pooled_sizes(pts["w20"]), "two-sided")
    assert (f"the sizes of 30 d against 20 d: {w['ratio']:.2f} +- {w['err']:.2f}, two-sided "
            f"p = {w['p']:.2f}") in par


def test_beverloo_paragraph_matches_the_data():
    """docs' W(D), the fit and the free exponent are those of docs/data/beverloo.json
    (validate --beverloo --json's output), to the digits quoted; the stored fit is what
    beverloo_fit gives on the stored rates; and the exponent passes the command's own
    test (3/2 within 2 standard errors)."""
    from hopperjam.validate import beverloo_fit

    d = json.loads((DATA / "beverloo.json").read_text())
    D, W, dW = (np.array([r[k] for r in d["rows"]]) for k in ("D", "W", "dW"))
    assert D.tolist() == [6, 7, 8, 9, 10, 11, 12] and d["ok"] is True
    assert (d["t_flow"], d["t_skip"], d["threads"]) == (20.0, 3.0, 1)
    f = beverloo_fit(D, W, dW)
    for k, v in d["fit"].items():
        assert f[k] == pytest.approx(v, rel=1e-6), k
    para = DOC[DOC.index("## Discharge through non-jamming"):DOC.index("## Clogging and")]
    para = " ".join(para.split())
    quoted = re.search(r"W = ([\d., ]+) grains/tau\. The 2D Beverloo", para).group(1)
    assert quoted.split(", ") == [f"{w:.2f}" for w in W]
    m = re.search(r"C = ([\d.]+ \+- [\d.]+), k = ([\d.]+ \+- [\d.]+); with the exponent "
                  r"free, b = ([\d.]+ \+- [\d.]+), within ([\d.]+) standard errors", para)
    assert_quoted(m.group(1), f["C"], f["dC"], "C")
    assert_quoted(m.group(2), f["k"], f["dk"], "k")
    assert_quoted(m.group(3), f["b"], f["db"], "b")
    assert float(m.group(4)) == round(abs(f["b"] - 1.5) / f["db"], 1) <= 2
    # the earlier run the paragraph compares with: the largest relative difference
    old = re.search(r"gave W = ([\d., ]+) grains/tau", para).group(1)
    rel = np.abs(np.array([float(x) for x in old.split(", ")]) - W) / W
    m = re.search(r"agree to within ([\d.]+) % \(D = (\d+) d\)", para)
    assert float(m.group(1)) == round(100 * rel.max(), 1) and int(m.group(2)) == D[rel.argmax()]


def _sci(v):
    """A figure as validation.md quotes an error: two significant digits, 0 as 0."""
    return "0" if v == 0 else f"{v:.1e}".replace("e-0", "e-")


def test_validate_tables_match_the_data():
    """The two tables of errors (analytic checks; LAMMPS) are the rows of
    docs/data/validate_lammps.json (validate --against lammps --discharge --json), each
    figure to the digits quoted, and every row there passed."""
    rows = json.loads((DATA / "validate_lammps.json").read_text())["rows"]
    assert all(r["ok"] for r in rows) and len(rows) == 18
    by = {r["check"]: r for r in rows}

    def err(prefix):
        (r,) = [r for c, r in by.items() if c.startswith(prefix)]
        return r

    cells = {}
    lines = DOC.splitlines()
    for head in ("| check | error | tolerance |", "| check | result |"):
        i = lines.index(head)
        for ln in itertools.takewhile(lambda t: t.startswith("|"), lines[i + 2:]):
            c = [t.strip() for t in re.split(r"(?<!\\)\|", ln.strip().strip("|"))]
            cells[c[0]] = c[1]
    want = {
        "restitution e, head-on, dt = 1e-6 tau (grain-grain / grain-wall)":
            " / ".join(_sci(err(f"restitution e, head-on grain-{k}")["rel_error"])
                       for k in ("grain", "wall")),
        "contact time, head-on, dt = 1e-6 tau":
            _sci(max(err(f"contact time, head-on grain-{k}")["rel_error"]
                     for k in ("grain", "wall"))),
        "restitution e, grain-grain, the paper's dt = 2.5e-5 tau (the error linear in dt)":
            _sci(err("restitution e, grain-grain, paper dt")["rel_error"]),
        "rolling below the threshold, a = g sin(theta)/(1 + k) (disc / sphere)":
            " / ".join(_sci(err(f"rolling on incline below threshold ({k})")["rel_error"])
                       for k in ("disc", "lammps-sphere")),
        "sliding above it: a = g (sin - mu cos) / spin-up mu m g cos r / I":
            " / ".join(_sci(err(f"sliding above threshold: {k}")["rel_error"])
                       for k in ("a =", "spin-up")),
        "energy drift without dissipation, 40000 steps":
            _sci(err("energy drift")["rel_error"]),
        "per-particle forces (max diff / max \\|F\\|)":
            _sci(err("settled packing: per-particle forces")["rel_error"]),
        "per-contact forces vs `compute pair/local` (8094 contacts)":
            _sci(err("settled packing: 8094 per-contact")["rel_error"]),
        "per-grain stresses vs `compute stress/atom` / (pi r^2)":
            _sci(err("settled packing: per-grain stresses")["rel_error"]),
        "two-grain head-on trajectory (max position difference)":
            _sci(err("two-grain normal (head-on)")["measured"]) + " d",
        "two-grain oblique, and oblique with sliding":
            ", ".join(_sci(err(f"two-grain oblique{k} collision")["measured"]) + " d"
                      for k in ("", ", sliding")),
        "time until a discharge from the same state differs by 1e-6 d (chaos)":
            f"{err('opened packing: time until')['measured']:.4g} tau",
    }
    for check, value in want.items():
        assert cells[check] == value, (check, cells[check], value)
    note = err("D=8 steady discharge rate")["note"]
    m = re.match(r"ours ([\d.]+ \+- [\d.]+), LAMMPS ([\d.]+ \+- [\d.]+) grains/tau", note)
    (cell,) = [v for c, v in cells.items() if c.startswith("steady discharge through the D = 8")]
    assert cell == f"ours {m.group(1)}, LAMMPS {m.group(2)} grains/tau"


def _quoted_ok(text, value):
    """``value`` rounds to the figure ``text`` ('0.0154', '1.28e-4', '138'), to its last
    quoted digit."""
    mant, _, exp = text.partition("e")
    dec = len(mant.split(".")[1]) if "." in mant else 0
    unit = 10.0 ** (-dec + (int(exp) if exp else 0))
    return abs(float(text) - value) <= 0.5 * unit * (1 + 1e-9)


def test_flow_profile_table_matches_the_data():
    """flow.md's D = 5 d table is docs/data/profile_D5.csv (hopperjam profile
    configs/profile.toml's output), every figure to its last quoted digit, u/v = u / v;
    the run is the config's own (40 tau, 8 blocks, complete); and validation.md's u/v
    sentence is what validate --profiles reports on it."""
    from hopperjam.measure.profile import FlowProfile, profile_report

    prof = FlowProfile.from_csv(DATA / "profile_D5.csv")
    m = prof.meta
    assert (m["flowing_time"], m["n_blocks"], m["complete"]) == (pytest.approx(40.0), 8, 1)
    cfg = (ROOT / "configs" / "profile.toml").read_text()
    assert re.search(r"^t_flow = 40\.0 ", cfg, re.M) and re.search(r"^n_blocks = 8 ", cfg, re.M)
    flow = (ROOT / "docs" / "flow.md").read_text()
    lines = flow.splitlines()
    i = lines.index("| x [d] | v [d/tau] | u [d/tau] | T [mg/d] | u/v |")
    rows = list(itertools.takewhile(lambda t: t.startswith("|"), lines[i + 2:]))
    assert len(rows) == 6
    for ln in rows:
        c = [t.strip() for t in ln.strip().strip("|").split("|")]
        k = int(np.flatnonzero(prof.x == float(c[0]))[0])
        for cell, val, err in ((c[1], prof.v, prof.v_err), (c[2], prof.u, prof.u_err),
                               (c[3], prof.T, prof.T_err)):
            a, b = (t.strip() for t in cell.split("+-"))
            if "e" in a:  # '1.28e-4 +- 0.34e-4': the error in the value's exponent
                assert b.endswith(a[a.index("e"):]), cell
            assert _quoted_ok(a, val[k]) and _quoted_ok(b, err[k]), (c[0], cell, val[k], err[k])
        assert _quoted_ok(c[4], prof.u[k] / prof.v[k]), (c[0], c[4], prof.u[k] / prof.v[k])
    text, ok = profile_report([prof], ["d"])
    assert ok
    uv = dict(re.findall(r"u/v at x = +(\d+) d: ([\d.]+ \+- [\d.]+)", text))
    sentence = " ".join(DOC[DOC.index("## Flow fields"):].split())
    assert (f"u/v = {uv['10']} at x = 10 d, {uv['20']} at 20 d" in sentence
            and f"and {uv['45']} at 45 d" in sentence), uv
    r = re.search(r"at x = 46 d: v/v\(0\) = ([\d.e-]+), u/u\(0\) = ([\d.e-]+), "
                  r"T/T\(0\) = ([\d.e-]+)", text)
    q = re.search(r"at 46 d, v/v\(0\) = ([\d.e-]+), u/u\(0\) = ([\d.e-]+), "
                  r"T/T\(0\) = ([\d.]+)", sentence)
    for quoted, got in zip(q.groups(), r.groups()):
        assert _quoted_ok(quoted, float(got)), (quoted, got)
