import numpy as np
import pytest

from hopperjam.validate import beverloo_fit


def test_beverloo_fit_recovers_synthetic_law():
    D = np.arange(6.0, 13.0)
    W = 1.3 * (D - 1.2) ** 1.5
    dW = 0.01 * W
    rng = np.random.default_rng(0)
    f = beverloo_fit(D, W + rng.normal(size=D.size) * dW, dW)
    assert f["C"] == pytest.approx(1.3, abs=3 * f["dC"] + 1e-9)
    assert f["k"] == pytest.approx(1.2, abs=3 * f["dk"] + 1e-9)
    assert f["b"] == pytest.approx(1.5, abs=3 * f["db"] + 1e-9)


def test_validate_avalanches_table_and_json(monkeypatch, capsys):
    """``hopperjam validate --avalanches`` wiring: each point's sizes go into the table
    and the JSON (the simulations replaced by seeded exponential sizes; the physics is
    in tests/test_clogging.py), s_m/s0 comes with its error and p-value, and the exit
    status is 0 when the checks pass."""
    import json

    import hopperjam.validate as V
    from hopperjam import cli

    rng = np.random.default_rng(3)
    means = {(1, 3.0): 40.0, (1, 3.5): 80.0, (1, 4.0): 300.0, (2, 3.0): 2 * 100.0}
    calls = []

    def fake(D, n_orifices=1, w=0.0, width=24.0, height=20.0, n_avalanches=50, **kw):
        calls.append((D, n_orifices, w, width, height, n_avalanches))
        s = rng.exponential(means[(n_orifices, D)], n_avalanches).astype(np.int64) + 1
        return dict(sizes=s, per_orifice=np.c_[s], unjams=np.ones((s.size, n_orifices), int),
                    durations=np.ones(s.size), events=[], t_discharge=10.0, wall=1.0,
                    n_grains=100)

    monkeypatch.setattr(V, "avalanche_sizes_for", fake)
    rc = cli.main(["validate", "--avalanches", "--D", "3", "3.5", "4", "--D2", "3",
                   "--w", "5", "--n", "200", "--width", "20", "--height", "15", "--json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    res = json.loads(out[out.index("{"):])
    assert [p["n"] for p in res["single"]] == [200, 200, 200]
    assert res["fit"]["C"] > 0
    (two,) = res["double"]
    assert two["width"] == 23.0  # widened so that the gap fits: 2 D + w + 12
    assert calls[-1] == (3.0, 2, 5.0, 23.0, 15.0, 200)
    assert two["ratio"] == pytest.approx(two["sm"] / res["single"][0]["mean"])
    assert abs(two["ratio"] - 2.5) < 3 * two["ratio_err"] and two["p_not_above"] < 1e-6
    assert two["unjams"] == 400


def test_validate_avalanches_control(monkeypatch, capsys):
    """``--control``: each two-orifice hopper is run again with orifice 0 open only (same
    width, seed and height); its sizes are compared with s0 (two-sided) and with s_m."""
    import json

    import hopperjam.validate as V
    from hopperjam import cli

    rng = np.random.default_rng(5)
    calls = []

    def fake(D, n_orifices=1, w=0.0, width=24.0, height=20.0, n_avalanches=50,
             open_orifices=None, **kw):
        calls.append((n_orifices, w, width, open_orifices))
        mean = 40.0 if n_orifices == 1 or open_orifices == [0] else 160.0
        s = rng.exponential(mean, n_avalanches).astype(np.int64) + 1
        return dict(sizes=s, per_orifice=np.c_[s], unjams=np.ones((s.size, n_orifices), int),
                    durations=np.ones(s.size), events=[], t_discharge=10.0, wall=1.0,
                    n_grains=100)

    monkeypatch.setattr(V, "avalanche_sizes_for", fake)
    rc = cli.main(["validate", "--avalanches", "--D", "3", "--D2", "3", "--w", "5", "10",
                   "--n", "300", "--width", "20", "--height", "15", "--control", "--json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "control" in out
    res = json.loads(out[out.index("{"):])
    assert calls[-2:] == [(2, 5.0, 23.0, [0]), (2, 10.0, 28.0, [0])]
    for c, two in zip(res["control"], res["double"]):
        assert c["width"] == two["width"] and c["n"] == 300
        # same distribution as s0: ratio near 1 and no rank difference called
        assert abs(c["ratio_s0"] - 1.0) < 3 * c["ratio_s0_err"] and c["p_equal_s0"] > 1e-3
        # s_m / 2 = 80 against s_c = 40: clearly above
        assert abs(c["sm_over_sc"] - 2.0) < 3 * c["sm_over_sc_err"] and c["p_not_above"] < 1e-6
