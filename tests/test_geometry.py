import math

import numpy as np
import pytest

from hopperjam.geometry import (PAPER_HEIGHT_OVER_WIDTH, GeometryError, Hopper, build_walls,
                                paper_hopper)
from hopperjam.state import GRAIN, PLUG, WALL


def bottom_row(st):
    """Frozen WALL particles of the bottom row (z = 0, diameter 1-p), sorted by x."""
    p = st.meta["p"]
    sel = (st.kind == WALL) & (np.abs(st.z) < 1e-12) & (np.abs(st.diameter - (1 - p)) < 1e-12)
    o = np.argsort(st.x[sel])
    return st.x[sel][o], st.radius[sel][o]


def clear_widths(st):
    """Widths of the holes in the bottom row, from particle surfaces."""
    x, r = bottom_row(st)
    gaps = (x[1:] - r[1:]) - (x[:-1] + r[:-1])
    holes = gaps > 1e-9
    return gaps[holes], (x[:-1] + r[:-1])[holes], (x[1:] - r[1:])[holes]


@pytest.mark.parametrize("n,D,w", [(1, 3.0, 0.0), (2, 4.3, 7.7), (3, 2.5, 1.0), (2, 5.0, 0.85)])
def test_clear_width_pitch_symmetric(n, D, w):
    h = Hopper(width=40, wall_height=48, D=D, n_orifices=n, w=w)
    st = build_walls(h)
    widths, left, right = clear_widths(st)
    assert len(widths) == n
    np.testing.assert_allclose(widths, D, atol=1e-12)
    np.testing.assert_allclose(left, h.orifice_edges()[:, 0], atol=1e-12)
    np.testing.assert_allclose(right, h.orifice_edges()[:, 1], atol=1e-12)
    c = 0.5 * (left + right)
    np.testing.assert_allclose(np.diff(c), w + D, atol=1e-12)
    np.testing.assert_allclose(c.mean(), 20.0, atol=1e-12)  # symmetric about width/2
    np.testing.assert_allclose(c + c[::-1], 40.0, atol=1e-12)
    assert st.meta["orifices"] == h.orifice_edges().tolist()


def test_explicit_centers():
    h = Hopper(width=30, wall_height=36, D=3.0, centers=(8.0, 20.5))
    assert h.n_orifices == 2
    st = build_walls(h)
    widths, left, right = clear_widths(st)
    np.testing.assert_allclose(widths, 3.0, atol=1e-12)
    np.testing.assert_allclose(0.5 * (left + right), [8.0, 20.5], atol=1e-12)
    np.testing.assert_allclose(h.orifice_centers(), [8.0, 20.5])


def test_walls_and_bottom_layout():
    h = Hopper(width=20, wall_height=24, D=3.0, p=0.15)
    st = build_walls(h)
    assert st.n_grains == 0
    big = (st.kind == WALL) & (np.abs(st.diameter - 1.15) < 1e-12)
    xl = st.x[big & (st.x < 0)]
    xr = st.x[big & (st.x > 20)]
    np.testing.assert_allclose(xl, -0.575)
    np.testing.assert_allclose(xr, 20.575)
    for col in (st.z[big & (st.x < 0)], st.z[big & (st.x > 20)]):
        col = np.sort(col)
        assert col[0] == 0.0 and col[-1] <= 24.0 and col[-1] + 1.15 > 24.0
        np.testing.assert_allclose(np.diff(col), 1.15)  # touching
    # bottom row: surfaces at x = 0 and x = width, neighbours touch or overlap
    x, r = bottom_row(st)
    assert abs(x[0] - r[0]) < 1e-12 and abs(x[-1] + r[-1] - 20.0) < 1e-12
    gaps = (x[1:] - r[1:]) - (x[:-1] + r[:-1])
    assert np.all((gaps <= 1e-12) | (np.abs(gaps - 3.0) < 1e-12))
    assert np.all(st.inv_mass == 0) and np.all(st.inv_inertia == 0)
    xlo, xhi, zlo, zhi = st.box
    assert xlo < -1.15 and xhi > 21.15 and zlo == -h.exit_depth and zhi > 24.0


@pytest.mark.parametrize("D", [0.6, 1.3, 3.0, 4.25, 7.9])
def test_plugs_close_orifice(D):
    h = Hopper(width=30, wall_height=30, D=D, n_orifices=2, w=5.0)
    st = build_walls(h)
    plugs = st.meta["plugs"]
    assert sorted(plugs) == [0, 1]
    idx_all = []
    for i, (a, b) in enumerate(h.orifice_edges()):
        idx = st.index_of(np.asarray(plugs[i]))
        idx_all.extend(idx)
        assert np.all(st.kind[idx] == PLUG)
        np.testing.assert_allclose(st.diameter[idx], 0.85)
        # with the two bounding bottom particles: every neighbour pair overlaps
        x = np.sort(np.concatenate([st.x[idx], [a - 0.425, b + 0.425]]))
        gaps = np.diff(x) - 0.85
        assert np.all(gaps < 0) and np.all(gaps > -0.3)
        np.testing.assert_allclose(np.diff(x), np.diff(x)[0])  # evenly spread
        assert np.all(st.x[idx] > a - 0.425) and np.all(st.x[idx] < b + 0.425)
    assert len(idx_all) == np.count_nonzero(st.kind == PLUG)
    assert not np.any(st.kind == GRAIN)


def test_masses_convention():
    h = Hopper(width=20, wall_height=10, D=3.0)
    st = build_walls(h, convention="lammps-sphere", density=2.0)
    np.testing.assert_allclose(st.mass, 2.0 * math.pi * st.diameter ** 3 / 6)
    st = build_walls(h)
    assert st.meta["convention"] == "disc"


@pytest.mark.parametrize("kw,field", [
    (dict(D=-1), "hopper.D = -1"),
    (dict(D=0), "hopper.D = 0"),
    (dict(w=-1, n_orifices=2), "hopper.w = -1"),
    (dict(n_orifices=0), "hopper.n_orifices = 0"),
    (dict(width=0), "hopper.width = 0"),
    (dict(wall_height=-3), "hopper.wall_height = -3"),
    (dict(w=0.5, n_orifices=2), "hopper.w = 0.5"),      # gap cannot hold a bottom particle
    (dict(w=0.0, n_orifices=2), "hopper.w = 0"),
    (dict(width=4.5, D=3.0), "hopper.width = 4.5"),     # edge closer than 1 d to a wall
    (dict(n_orifices=5, w=10.0), "hopper.width = 40"),  # orifices run into the walls
    (dict(centers=(3.0, 5.0)), "hopper.centers"),       # overlapping orifices
    (dict(centers=(20.0, 10.0)), "hopper.centers"),     # not increasing
    (dict(centers=(1.5,)), "hopper.centers"),           # edge at 0 from the left wall
    (dict(centers=(38.0,)), "hopper.centers"),          # too close to the right wall
    (dict(centers=(10.0, 20.0), n_orifices=3), "hopper.centers"),
    (dict(p=1.0), "hopper.p = 1"),
    (dict(exit_depth=0), "hopper.exit_depth = 0"),
    (dict(top=30.0), "hopper.top = 30"),
])
def test_errors_name_field(kw, field):
    args = dict(width=40, wall_height=48, D=4.0)
    args.update(kw)
    with pytest.raises(GeometryError, match="^" + field.replace(".", r"\.").replace("(", r"\(")) as e:
        build_walls(Hopper(**args))
    assert "\n" not in str(e.value)
    assert isinstance(e.value, ValueError)


def test_orifices_too_wide_for_the_hopper_say_the_width_they_need():
    """Orifices laid out from D and w that run into a wall: the error names the width and
    says the width they need (the value the user changed may be D or w)."""
    with pytest.raises(GeometryError) as e:
        build_walls(Hopper(width=30, wall_height=36, D=4.0, n_orifices=2, w=40.0))
    assert str(e.value) == (
        "hopper.width = 30: orifice 0's left edge x = -9 d is closer than 1 d to the left "
        "wall (the orifices span 2 D + w = 48 d: the width must be at least 50 d, or D or w "
        "smaller)")
    with pytest.raises(GeometryError, match=r"span 3 D \+ 2 w = 40 d: the width must be at "
                                            r"least 42 d, or D or w smaller\)$"):
        build_walls(Hopper(width=40, wall_height=48, D=4.0, n_orifices=3, w=14.0))
    build_walls(Hopper(width=50, wall_height=60, D=4.0, n_orifices=2, w=40.0))  # 1 d each side


def test_gap_exactly_one_bottom_particle():
    h = Hopper(width=20, wall_height=10, D=3.0, n_orifices=2, w=0.85)
    widths, _, _ = clear_widths(build_walls(h))
    assert len(widths) == 2  # both holes, the one-particle gap between them kept
    np.testing.assert_allclose(widths, 3.0, atol=1e-12)


def test_paper_hopper():
    h = paper_hopper(D=4.0, w=10.0, w_max=25.0)
    assert h.width > 2 * 25.0
    assert h.wall_height == pytest.approx(PAPER_HEIGHT_OVER_WIDTH * h.width)
    assert h.n_orifices == 2 and h.p == 0.15
    h.validate()
