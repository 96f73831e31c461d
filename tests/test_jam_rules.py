"""The protocol's rules on hand-made states (hopperjam.protocol.discharge, the rules in
its module docstring and docs/conventions.md): which chain of grains is the arch over
an opening, and when an orifice jams, unjams and an avalanche ends.

Units: d, tau."""
import numpy as np
import pytest

from hopperjam.engines.cpu import ContactParams, Engine
from hopperjam.protocol.discharge import (Discharge, DischargeSettings, DischargeState,
                                          find_arch)
from hopperjam.state import GRAIN, WALL, State

LEFT, RIGHT = -1.5, 1.5  # the opening, D = 3 d


def arch_state(right_bank=True):
    """Frozen bottom particles left (x = -3, -2) and right (x = 2, 3) of the opening; an
    arch of 5 grains (diameter 1 d) from x = -1.6 to 1.6, each touching the next (0.8 to
    0.83 d apart), its ends on the banks and its middle highest (z = 0.9 to 1.2 d); one
    grain resting on the arch's top (not part of the chain); one grain far above."""
    xa = np.linspace(-1.6, 1.6, 5)
    za = 0.9 + 0.3 * (1 - (xa / 1.6) ** 2)
    bank = [-3.0, -2.0] + ([2.0, 3.0] if right_bank else [])
    x = np.r_[bank, xa, 0.0, 0.0]
    z = np.r_[np.zeros(len(bank)), za, za[2] + 0.9, 5.0]
    kind = [WALL] * len(bank) + [GRAIN] * 7
    st = State.from_arrays(x, z, np.ones(x.size), kind, density=1.0, box=(-6, 6, -6, 12))
    return st, len(bank)


def engine_of(st):
    eng = Engine(st, ContactParams(), threads=1)
    eng.compute_forces(update=False)
    return eng


def test_find_arch_is_the_shortest_chain_of_touching_grains_bank_to_bank():
    st, nb = arch_state()
    eng = engine_of(st)
    arch, removed, span, height, method = find_arch(eng, (LEFT, RIGHT), 3)
    chain = st.pid[nb:nb + 5].tolist()
    assert method == "contacts"
    assert sorted(arch) == sorted(chain)  # the grain on top and the one above: not in it
    # the 3 lowest: both ends (z = 0.9) and one of their neighbours (z = 1.125)
    assert len(removed) == 3 and {chain[0], chain[4]} < set(removed) < set(chain)
    assert span == pytest.approx((1.6 + 0.5) - (-1.6 - 0.5))  # outer edges [d]
    assert height == pytest.approx(1.2 + 0.5)  # the top of its highest grain [d]


def test_find_arch_without_a_bank_falls_back_to_the_lowest_grains_over_the_opening():
    st, nb = arch_state(right_bank=False)
    arch, removed, span, height, method = find_arch(engine_of(st), (LEFT, RIGHT), 3)
    assert method == "lowest"
    # the grains with LEFT < x < RIGHT, lowest first: x = -0.8 and 0.8 (z = 1.125), 0 (1.2)
    assert sorted(arch) == sorted(st.pid[[nb + 1, nb + 3, nb + 2]].tolist())
    assert removed == arch


class _Engine:
    """A state without contacts (the protocol's host path: no discharge_scan)."""

    def __init__(self, state):
        self.state = state

    def pair_forces(self):
        e = np.zeros(0)
        return np.zeros(0, np.int64), np.zeros(0, np.int64), e, e, e


class _Sim:
    def __init__(self, engine):
        self.engine, self.time = engine, 0.0


def test_jam_unjam_and_avalanche_end_follow_the_rules():
    """Two orifices [2, 5] and [7, 10] d, t_quiet = 0.5 tau, v_rest = 0.02 d/tau: an
    orifice jams once it has had no exit for t_quiet and the grains over it (0 < z < D)
    are slower than v_rest, at the time of its last exit (or the avalanche's start); an
    exit through a jammed orifice unjams it at that exit; the avalanche ends when both
    are jammed, at the later jam, and its arch grains go back to the top."""
    # grain 0 over orifice 0, grain 1 over orifice 1, grain 2 high above, at x = 8.5
    st = State.from_arrays([3.5, 8.5, 8.5], [1.0, 1.0, 9.0], np.ones(3), [GRAIN] * 3,
                           density=1.0, box=(0, 12, -10, 30))
    ds = DischargeState.new([[2.0, 5.0], [7.0, 10.0]])
    ds.opened = True
    rows = []
    op = Discharge(ds, DischargeSettings(), 12.0, np.random.default_rng(0),
                   on_avalanche=rows.append)
    sim = _Sim(_Engine(st))

    def at(t):
        sim.time = st.time = t  # (a simulation's time is its state's)
        op.act(sim)
        return list(ds.rows_events)

    st.vz[0] = -1.0  # flowing over orifice 0; orifice 1 at rest
    assert at(0.3) == []  # neither has waited t_quiet
    assert at(0.6) == [(0, 1, "jam", 0.0)]  # at rest since the start: jammed at 0
    st.z[2] = -0.5  # a grain leaves through orifice 1 at t = 0.7: it is reopened
    assert at(0.7)[-1] == (0, 1, "unjam", 0.7)
    assert ds.av_exits == [0, 1] and ds.av_unjams == [0, 1] and ds.jammed == [False, False]
    st.vz[0] = 0.0
    assert at(1.0)[-1] == (0, 0, "jam", 0.0)  # orifice 1 exited 0.3 tau ago: not yet
    st.vz[1] = -0.05  # over orifice 1, moving faster than v_rest: no jam however long
    at(1.3)
    assert ds.jammed == [True, False] and not rows
    st.vz[1] = 0.0
    at(1.4)  # both jammed now: orifice 1 at its last exit, 0.7; the avalanche ends
    assert len(rows) == 1
    row = rows[0]
    assert (row["size"], row["size_per_orifice"], row["unjams_per_orifice"]) == (1, [0, 1], [0, 1])
    assert (row["start_time"], row["end_time"]) == (0.0, pytest.approx(0.7))
    assert [a["method"] for a in row["arch"]] == ["lowest", "lowest"]
    assert [a["removed"] for a in row["arch"]] == [[0], [1]]
    # the next avalanche starts at the restart with nothing counted, the arch grains put
    # back at rest at random x on top (no grain here has 2 contacts, so the surface is the
    # bottom: z = insert_gap + r = 1 d, or 1 d more per try that found no clear spot)
    assert ds.avalanche == 1 and ds.av_start_time == 1.4 and ds.jammed == [False, False]
    assert ds.av_exits == [0, 0] and ds.last_exit == [1.4, 1.4]
    assert np.all(st.vz[:2] == 0) and np.all(st.z[:2] >= 1.0)
    assert not np.any(np.isclose(st.x[:2], [3.5, 8.5]))
    assert [e[2] for e in ds.rows_events].count("jam") == 3
