"""The replica (GPU) engine against the CPU engine, kernels run in numba's CUDA simulator.

numba reads NUMBA_ENABLE_CUDASIM when numba.cuda is first imported, so the cases run
in one subprocess (tests/cuda_sim_cases.py) with the variable set; each test checks
its part of the JSON it prints. Tiny systems (2 to 45 particles, 20 to 80 steps).

Tolerance ("round-off"): the replica engine evaluates every pair with the same law on
the same numbers, so pair forces agree exactly; only the order of each particle's
force sum differs (sorted neighbours vs the CPU's pair order), a few ulp of the
largest term. Allowed: 1e-13 x the field's largest value, after 30 steps of a dense
packing (measured: 3e-16).
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent
REL = 1e-13


@pytest.fixture(scope="module")
def results():
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1", NUMBA_NUM_THREADS="1")
    p = subprocess.run([sys.executable, str(HERE / "cuda_sim_cases.py")], env=env,
                       capture_output=True, text=True, timeout=600)
    if p.returncode != 0:
        raise AssertionError(f"cuda_sim_cases.py failed:\n{p.stderr[-4000:]}")
    out = json.loads(p.stdout.strip().splitlines()[-1])
    if "skip" in out:
        pytest.skip(out["skip"])
    return out


def assert_round_off(diff, rel=REL):
    for field, (d, scale) in diff.items():
        assert d <= rel * max(scale, 1e-300), f"{field}: |GPU - CPU| = {d:.3g}, scale {scale:.3g}"


@pytest.mark.parametrize("case", ["head_on", "oblique"])
def test_two_grain_collision_equals_cpu(results, case):
    r = results[case]
    assert r["steps"] == [80, 80]
    assert r["diff"]["fx"][1] > 100.0  # the grains did collide (forces ~ kn overlap)
    assert_round_off(r["diff"])
    assert r["history"]["same_pairs"]
    assert r["history"]["max_diff"] <= REL * max(r["history"]["scale"], 1e-300)
    if case == "oblique":
        assert r["history"]["scale"] > 0.0  # a tangential history was built and compared


def test_packing_forces_equal_cpu(results):
    r = results["packing_forces"]
    assert r["touching_pairs"] >= 60  # dense: most neighbour pairs touch
    assert_round_off(r["diff"])
    assert r["pairs"]["same_pairs"] and r["pairs"]["n"] == r["touching_pairs"]
    assert r["pairs"]["max_diff"] <= REL * r["pairs"]["scale"]


def test_dense_trajectory_with_rebuilds_and_growth_equals_cpu(results):
    r = results["packing_trajectory"]
    assert r["cpu_builds"] >= 2  # the lists were rebuilt inside the trajectory
    assert r["grown"][0] > 3 and r["grown"][1] > 2  # both capacities grew from their start
    assert_round_off(r["diff"])
    h = r["history"]
    assert h["same_pairs"] and h["n_pairs"] >= 60
    assert h["max_diff"] <= REL * h["scale"]


def test_replicas_together_equal_alone(results):
    r = results["replicas"]
    for k in ("replica0", "replica1"):
        assert r[k]["steps"] == [20, 20]
        assert r[k]["max_abs_diff"] == 0.0  # deterministic: bit for bit
    assert r["view_run"]["steps"] == [20, 25]  # a view steps its replica only
    assert r["view_run"]["other_moved"] == 0.0


def test_exit_counter_matches_free_fall(results):
    r = results["exits"]
    assert r["expected"] == 2
    assert r["counted"] == r["expected"]


def test_remove_then_run_equals_cpu(results):
    r = results["remove"]
    assert r["n"][0] == r["n"][1] == 42
    assert_round_off(r["diff"])
    assert r["history"]["same_pairs"] and r["history"]["max_diff"] <= REL * r["history"]["scale"]
