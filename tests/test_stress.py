"""Per-grain contact stress (hopperjam.measure.stress): analytic two-grain contact and
LAMMPS compute stress/atom on the shared settled packing."""
import numpy as np
import pytest

from hopperjam import lammps_ref as L
from hopperjam.engines.cpu import ContactParams, Engine
from hopperjam.measure.stress import contact_virial, grain_stress
from hopperjam.state import GRAIN, WALL, State

SKIP_REASON = f"LAMMPS Python module not importable; install it with: {L.INSTALL_HINT}"


def test_two_grains_analytic():
    """Two grains at rest, overlapping by delta along a tilted line: the contact force is
    kn delta along the line, and sigma_ab = -(1/A) 1/2 r_a F_b for each of them."""
    delta, d = 1e-3, 1.0
    angle = 0.3
    e = np.array([np.cos(angle), np.sin(angle)])
    sep = d - delta
    xs = np.array([0.0, sep * e[0]])
    zs = np.array([0.0, sep * e[1]])
    st = State.from_arrays(xs + 5, zs + 5, [d, d], [GRAIN, GRAIN], density=1.0,
                           box=(0, 10 + 2, 0, 10 + 2))
    p = ContactParams(g=0.0)
    eng = Engine(st, p, threads=1)
    eng.compute_forces(update=False)
    sxx, szz, sxz = grain_stress(eng)
    # force on grain 1 by grain 0 (r_10 = sep e) is +kn delta e
    F = p.kn * delta
    area = np.pi * (d / 2) ** 2
    exp_xx = -0.5 * sep * F * e[0] * e[0] / area
    exp_zz = -0.5 * sep * F * e[1] * e[1] / area
    exp_xz = -0.5 * sep * F * e[0] * e[1] / area
    for k in range(2):
        assert sxx[k] == pytest.approx(exp_xx, rel=1e-12)
        assert szz[k] == pytest.approx(exp_zz, rel=1e-12)
        assert sxz[k] == pytest.approx(exp_xz, rel=1e-12)
    assert exp_xx < 0 and exp_zz < 0  # compression is negative (LAMMPS' sign)


def test_virial_halves_and_untouched_zero():
    st = State.from_arrays([0.0, 1.0, 5.0], [0.0, 0.0, 0.0], [1, 1, 1], [GRAIN, WALL, GRAIN],
                           density=1.0)
    wxx, wzz, wxz = contact_virial(st, np.array([0]), np.array([1]), np.array([2.0]),
                                   np.array([0.5]))
    # r_01 = (-1, 0): 1/2 r_x F_x = -1 to both, r_z = 0 so zz = 0, xz = 1/2 r_x F_z = -0.25
    np.testing.assert_array_equal(wxx, [-1.0, -1.0, 0.0])
    np.testing.assert_array_equal(wzz, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(wxz, [-0.25, -0.25, 0.0])


@pytest.mark.lammps
@pytest.mark.skipif(not L.lammps_available(), reason=SKIP_REASON)
def test_stress_matches_lammps_settled_packing():
    path = L.default_bench_data()
    if not path.exists():
        pytest.skip(f"shared benchmark data {path} not found")
    from hopperjam.io.lammps_data import read_data

    st = read_data(path)
    ref = L.lammps_forces(st)
    eng = Engine(st, threads=1)
    eng.compute_forces(update=False)
    sxx, szz, sxz = grain_stress(eng)
    idx = eng.state.index_of(ref["pid"])
    area = np.pi * ref["radius"] ** 2
    np.testing.assert_array_equal(eng.state.radius[idx], ref["radius"])
    # compute stress/atom NULL pair, and NULL virial
    for key in (("sxx", "szz", "sxz"), ("vir_xx", "vir_zz", "vir_xz")):
        lxx, lzz, lxz = (ref[k] / area for k in key)
        scale = max(np.abs(lxx).max(), np.abs(lzz).max())
        assert scale > 1.0  # a loaded packing: tens of mg/d at the bottom
        for ours, theirs in ((sxx, lxx), (szz, lzz), (sxz, lxz)):
            err = np.abs(ours[idx] - theirs).max() / scale
            assert err < 1e-13, (key, err)
    # the packing is compressed: the grains' mean sigma_zz is negative (about -rho g depth)
    g = eng.state.kind[idx] == GRAIN
    assert np.mean(szz[idx][g]) < 0


def test_moved_particle_pairs_left_out():
    """A grain moved after the force evaluation (as the protocol's reinsertion does) does
    not corrupt its former partner's stress with a wrong r_ij: the pair is left out."""
    st = State.from_arrays([5.0, 5.999], [5.0, 5.0], [1.0, 1.0], [GRAIN, GRAIN], density=1.0,
                           box=(0, 12, 0, 12))
    eng = Engine(st, ContactParams(g=0.0), threads=1)
    eng.compute_forces(update=False)
    assert grain_stress(eng)[0][0] < 0
    eng.state.z[1] += 4.0  # put elsewhere between steps
    sxx, szz, sxz = grain_stress(eng)
    np.testing.assert_array_equal(sxx, [0.0, 0.0])
