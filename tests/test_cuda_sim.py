"""The replica (GPU) engine against the CPU engine, kernels run in numba's CUDA simulator.

numba reads NUMBA_ENABLE_CUDASIM when numba.cuda is first imported, so the cases run
in subprocesses (tests/cuda_sim_cases.py) with the variable set, two at once (its
GROUPS: the simulator's threads take turns on one core, so two halves take half the
time on two); each test checks its part of the JSON they print. Tiny systems (2 to 45
particles, 8 to 80 steps).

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


#: HOPPERJAM_CUDA_REAL=1 runs the same cases on a real GPU instead of the simulator (a
#: GPU session: benchmarks/gpu_check.sh); the bit-for-bit checks between GPU runs still
#: hold there, the GPU-vs-CPU ones are to round-off (NVVM contracts to FMAs)
REAL = os.environ.get("HOPPERJAM_CUDA_REAL", "") == "1"
#: HOPPERJAM_CUDA_CASES=FILE: check the JSON that a run of cuda_sim_cases.py (with
#: NUMBA_NUM_THREADS=1) already wrote to FILE instead of running the cases again (the GPU
#: session runs them once, for its record and these tests)
CASES_FILE = os.environ.get("HOPPERJAM_CUDA_CASES", "")


@pytest.fixture(scope="module")
def results():
    if CASES_FILE:
        text = Path(CASES_FILE).read_text()
    else:
        return _run_cases()
    out = json.loads(text.strip().splitlines()[-1])
    if "skip" in out:
        pytest.skip(out["skip"])
    return out


def _run_cases():
    """Every case of cuda_sim_cases.py, its two GROUPS in concurrent subprocesses, merged
    (not imported here: it sets NUMBA_ENABLE_CUDASIM in the process that imports it)."""
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="0" if REAL else "1", NUMBA_NUM_THREADS="1")
    procs = [subprocess.Popen([sys.executable, str(HERE / "cuda_sim_cases.py"), "--group",
                               str(k)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for k in range(2)]
    out = {}
    try:
        for p in procs:
            stdout, stderr = p.communicate(timeout=600)
            if p.returncode != 0:
                raise AssertionError(f"cuda_sim_cases.py failed:\n{stderr[-4000:]}")
            part = json.loads(stdout.strip().splitlines()[-1])
            if "skip" in part:
                pytest.skip(part["skip"])
            out.update(part)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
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


def test_discharge_protocol_on_a_view_equals_cpu(results):
    """DischargeRun (open, exits, reinsertion at the top) on ReplicaView as on Engine."""
    r = results["protocol"]
    assert r["steps"] == [40, 40]
    assert len(r["exits"]["cpu"]) == 2  # both falling grains left (steps 10 and 20)
    assert r["exits"]["gpu"] == r["exits"]["cpu"]
    assert r["reinserted_pids"] == [r["falling_pids"][1]]  # the lower one was put back on top
    assert r["touching_gpu"] == r["touching_cpu"]
    assert_round_off(r["diff"])


def test_discharge_protocol_jams_and_ends_avalanches_on_a_view_as_on_cpu(results):
    """With a short t_quiet the orifice jams at a check, the avalanche ends and its arch
    is broken: the same jam event and avalanche row on the GPU view as on the CPU."""
    r = results["protocol_jams"]
    cpu, gpu = r["results"]["cpu"], r["results"]["gpu"]
    assert [e[2] for e in cpu["events"]] == ["jam"]
    assert [a["size"] for a in cpu["avalanches"]] == [2]
    assert gpu == cpu
    assert r["exits"]["gpu"] == r["exits"]["cpu"]
    assert_round_off(r["diff"])


def test_protocol_scan_on_the_device_equals_the_host(results):
    """ReplicaEngine.discharge_scan (the protocol's per-check question answered on the
    device) equals scan_state on the downloaded state: one, two and three rest regions,
    2, 4 and 6 grains below the floor (the room for them grows from 2), after an edit of
    a replica's host state, and after 5 steps."""
    r = results["scan"]
    assert [c["pids"] for c in r["start"]] == [[43, 44], [41, 42, 43, 44],
                                                [39, 40, 41, 42, 43, 44]]
    assert r["edited"][1]["pids"] == [9, 41, 42, 43, 44]  # the edited grain is seen
    assert r["cap"] >= 6
    for tag in ("start", "edited", "run"):
        for c in r[tag]:
            assert c["same_pids"] and c["x_diff"] == 0.0
            assert c["n_gone"][0] == c["n_gone"][1]
            assert c["n_regions"][0] == c["n_regions"][1]
            assert c["v2_diff"] <= REL * c["v2_scale"]
    assert [c["n_gone"][0] for c in r["start"]] == [1, 2, 0]
    assert all(c["v2_scale"] > 0 for c in r["start"])
    # the contacts per particle the reinsertion's surface uses, counted on the device
    assert all(c["same"] and c["touching"] > 20 for c in r["contact_counts"])


def test_protocol_checks_download_no_state(results):
    """With nothing to put back and no avalanche ending, the protocol's checks on two
    replicas download neither replica's state: one device scan per check answers both
    (4 checks in 39 steps, plus one when the second replica first asks its question)."""
    r = results["scan_traffic"]
    assert r["steps"] == [40, 40] and r["exits"] == [0, 0]
    assert r["fetch"] == 0 and r["fetch_all"] == 0
    assert r["stale"] == [True, True]
    assert r["scan"] == 5


def _gpu_present():
    code = "from numba import cuda; print(int(cuda.is_available()))"
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_ENABLE_CUDASIM"}
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=120)
    return p.returncode == 0 and p.stdout.strip() == "1"


CFG = """
[hopper]
width = 12.0
wall_height = 14.4
D = 2.5

[fill]
height = 9.6
{engine}
"""


def _hj(tmp_path, engine, *extra):
    cfg = tmp_path / "c.toml"
    cfg.write_text(CFG.format(engine=engine))
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_ENABLE_CUDASIM"}
    env["NUMBA_NUM_THREADS"] = "1"
    return subprocess.run([sys.executable, "-m", "hopperjam.cli", "run", str(cfg), "--out",
                           str(tmp_path / "o"), *extra], env=env, capture_output=True, text=True,
                          timeout=240)


def test_run_with_replicas_above_one_is_a_one_line_error(tmp_path):
    p = _hj(tmp_path, "[engine]\nkind = 'cuda'\nreplicas = 4")
    assert p.returncode == 2
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hopperjam: error: engine.replicas = 4")


def test_engine_cuda_without_gpu_is_a_one_line_error(tmp_path):
    if _gpu_present():
        pytest.skip("a CUDA GPU is present")
    p = _hj(tmp_path, "", "--engine", "cuda")
    assert p.returncode == 2
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hopperjam: error: engine.kind = 'cuda':"), err
    assert not (tmp_path / "o" / "fill.ckpt.npz").exists()  # refused before the fill


def test_run_replicas_equals_each_replica_alone(results):
    """Two replicas (different reinsertion seeds) run together by run_replicas give the
    rows and states of each run alone, bit for bit."""
    r = results["protocol_replicas"]
    for k in ("replica0", "replica1"):
        assert r[k]["steps"] == [40, 40]
        assert r[k]["n_exits"] == 2 and r[k]["same_exits"]
        assert r[k]["max_abs_diff"] == 0.0
    assert r["replicas_differ"]  # the seeds put the reinserted grain at different places


def test_protocol_on_replicas_at_different_steps(results):
    """Replica 1 starts at step 1003, replica 0 at 0 (fills settle at different steps;
    1003 puts its checks between replica 0's): run together, each still equals its run
    alone, bit for bit. (Replica 1 stops at its first check after its 40 steps, 1050.)"""
    r = results["protocol_replicas_offset"]
    assert r["replica0"]["steps"] == [40, 40]
    assert r["replica1"]["steps"] == [1050, 1050]
    for k in ("replica0", "replica1"):
        assert r[k]["n_exits"] == 2 and r[k]["same_exits"]
        assert r[k]["max_abs_diff"] == 0.0


def test_a_signal_stops_every_replica_at_its_next_check_with_its_rows_committed(results):
    """SIGINT during run_replicas (sent by replica 0's check at its step 20 of 40):
    replica 0 stops at that check, replica 1 (checks between replica 0's) at its next
    one; each has committed its rows and a checkpoint at its own step, and then
    KeyboardInterrupt is raised, with Python's SIGINT handler back in place."""
    r = results["replicas_signal"]
    assert r["raised"] and r["interrupted"] == [True, True]
    assert r["steps"] == r["checkpoint_steps"] == [20, 1030]
    assert r["stored_exits"] == r["exits_so_far"] == [2, 2] and r["pending_rows"] == [0, 0]
    assert r["sigint_handler_back"]


def test_study_points_as_replicas_run_end_to_end(results):
    """validate --avalanches --engine cuda (its points a study, run by study_cuda):
    the study's CPU fills, both points stepped together for 8 steps, results in the
    points' run folders (CPU format), read back through the library."""
    r = results["study_batch"]
    assert r["t0"][0] != r["t0"][1]  # the fills settled at different times
    for t in r["t_discharge"]:
        assert abs(t - r["steps"] * r["dt"]) < 1e-12
    assert all(n > 0 for n in r["n_grains"])
    assert r["n_avalanches"] == [0, 0]  # 8 steps: no avalanche can end yet
    # kept in the run folders, unfinished, when the call ends; read back as they are
    assert r["stored"] == ["stopped", "stopped"] and r["reasons"] == ["budget", "budget"]
    assert r["back_t_discharge"] == r["t_discharge"]
    assert r["back_n_grains"] == r["n_grains"]
    # interrupted after 4 steps and run again: each point continued from its checkpoint
    # (its one run) and ends where 8 straight steps do
    assert r["runs"] == [1, 1]
    assert r["split_t_discharge"] == r["t_discharge"]
    assert r["split_max_abs_diff"] == [0.0, 0.0]


def test_replace_and_checkpoint_round_trip(results):
    r = results["replace_and_checkpoint"]
    assert r["replace_steps"] == [20, 10]
    assert r["replace"] == [0.0, 0.0]  # refilled replica = fresh engine; the other untouched
    assert r["checkpoint_steps"] == [20, 20]
    assert r["checkpoint"] == 0.0  # resumed from the CPU-format checkpoint: bit for bit


STUDY_BASE = """\
[hopper]
width = 8.0
wall_height = 15.6
D = 3.0

[fill]
height = 3.0
ke_threshold = 1e-3
t_max = 40.0

[protocol]
check_every = 10
"""

STUDY_SPEC = """\
base = "base.toml"
[stop]
n_avalanches = 1
max_time = {max_time}
[[series]]
name = "s0"
D = [3.0, 3.5]
n_orifices = [1]
seeds = [0]
"""


def _final_states(out):
    """{point key: (step, x, z, vx) of its last checkpoint} of a study folder."""
    import io
    import sqlite3

    import numpy as np
    res = {}
    for db in sorted(Path(out).glob("points/*/results.sqlite")):
        with sqlite3.connect(db) as c:
            step, blob = c.execute("SELECT step, blob FROM checkpoints").fetchone()
        with np.load(io.BytesIO(blob)) as f:
            res[db.parent.name] = (step, f["state.x"], f["state.z"], f["state.vx"])
    return res


def _fill_steps(out) -> dict:
    """{point key: the step of its fill's checkpoint} of a study folder."""
    from hopperjam.checkpoint import blob_summary

    res = {}
    for pj in sorted(Path(out).glob("points/*/point.json")):
        fk = json.loads(pj.read_text())["fill_key"]
        ck = Path(out) / "fills" / fk / "fill.ckpt.npz"
        res[pj.parent.name] = blob_summary(ck.read_bytes())["step"]
    return res


def _same_to_round_off(a, b):
    import numpy as np
    assert sorted(a) == sorted(b) and len(a) == 2
    for k in a:
        assert a[k][0] == b[k][0], k  # the same steps
        for u, v in zip(a[k][1:], b[k][1:]):
            assert np.max(np.abs(u - v)) <= REL * max(np.max(np.abs(u)), 1.0), k


def test_study_run_engine_cuda_equals_cpu_and_either_engine_continues(tmp_path):
    """hopperjam study run --engine cuda (two points D = 3 and 3.5, fills settled at
    different steps, as replicas of one GPU engine; 20 steps each, to run.max_time): the
    points' stores hold what the CPU study's hold, to round-off. Run again, nothing is
    done. With a larger max_time, the CPU study's points continue on the GPU and the GPU
    study's on the CPU: the same again. And hopperjam run --resume DIR --engine cuda
    continues a point (its checkpoint is in the CPU format)."""
    import shutil

    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="0" if REAL else "1", NUMBA_NUM_THREADS="1")
    (tmp_path / "base.toml").write_text(STUDY_BASE)
    spec1, spec2 = tmp_path / "s1.toml", tmp_path / "s2.toml"
    spec1.write_text(STUDY_SPEC.format(max_time=0.00055))  # 22 steps: stops at its 3rd check
    spec2.write_text(STUDY_SPEC.format(max_time=0.00105))  # 20 more
    cpu, gpu = tmp_path / "cpu", tmp_path / "gpu"

    def study(spec, out, *engine):
        p = subprocess.run([sys.executable, "-m", "hopperjam.cli", "study", "run", str(spec),
                            "--out", str(out), "--workers", "1", "--no-estimate", "--quiet",
                            *engine], env=env, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
        return p.stderr

    study(spec1, cpu)
    (gpu / "fills").mkdir(parents=True)
    for f in (cpu / "fills").iterdir():  # the same fills (deterministic): made once
        shutil.copytree(f, gpu / "fills" / f.name)
    err = study(spec1, gpu, "--engine", "cuda")
    assert "2 point(s) as replicas of one GPU engine" in err
    first = _final_states(gpu)
    # each point 30 steps past its own fill (22 for max_time, to the next check of 10)
    fills = _fill_steps(gpu)
    assert len(set(fills.values())) == 2  # the fills settled at different steps
    assert {k: v[0] for k, v in first.items()} == {k: s + 30 for k, s in fills.items()}
    _same_to_round_off(first, _final_states(cpu))
    err = study(spec1, gpu, "--engine", "cuda")  # finished: read back, nothing run
    assert "replicas" not in err and "2/2 points finished" in err
    assert {k: v[0] for k, v in _final_states(gpu).items()} == {k: v[0] for k, v in first.items()}
    study(spec2, cpu, "--engine", "cuda")
    study(spec2, gpu)
    second = _final_states(cpu)
    assert [v[0] - first[k][0] for k, v in second.items()] == [20, 20]
    _same_to_round_off(second, _final_states(gpu))
    pdir = cpu / "points" / "D3_n1_w0_mu0.5_s0"
    cfg = (pdir / "config.toml").read_text().replace("max_time = 0.00105", "max_time = 0.00155")
    (pdir / "config.toml").write_text(cfg)
    p = subprocess.run([sys.executable, "-m", "hopperjam.cli", "run", "--resume", str(pdir),
                        "--engine", "cuda", "--quiet"], env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert _final_states(cpu)["D3_n1_w0_mu0.5_s0"][0] == fills["D3_n1_w0_mu0.5_s0"] + 70


@pytest.mark.parametrize("extra, start", [
    ([], "hopperjam: error: engine.kind = 'cuda':"),
    (["--scheduler", "local"], "hopperjam: error: --scheduler local: with --engine cuda"),
])
def test_study_run_engine_cuda_bad_use_is_a_one_line_error(tmp_path, extra, start):
    """No GPU (and no simulator), or a scheduler with --engine cuda: one line, exit 2,
    before anything is written."""
    if not extra and _gpu_present():
        pytest.skip("a CUDA GPU is present")
    (tmp_path / "base.toml").write_text(STUDY_BASE)
    spec = tmp_path / "s.toml"
    spec.write_text(STUDY_SPEC.format(max_time=0.00055))
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_ENABLE_CUDASIM"}
    p = subprocess.run([sys.executable, "-m", "hopperjam.cli", "study", "run", str(spec),
                        "--out", str(tmp_path / "o"), "--engine", "cuda", *extra], env=env,
                       capture_output=True, text=True, timeout=120)
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and err[0].startswith(start), p.stderr
    assert not (tmp_path / "o").exists()


def test_gpu_benchmark_script_runs_end_to_end(tmp_path):
    """benchmarks/gpu_replicas.py (what a GPU session runs, once) in the simulator at a
    tiny setting: the raw and the protocol cases both run and land in its JSON."""
    from hopperjam.lammps_ref import default_bench_data
    data = default_bench_data()
    if not data.exists():
        pytest.skip(f"shared benchmark data {data} not found")
    out = tmp_path / "g.json"
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="0" if REAL else "1", NUMBA_NUM_THREADS="1")
    p = subprocess.run([sys.executable, str(HERE.parent / "benchmarks" / "gpu_replicas.py"),
                        "--sizes", "1x10", "--work", "30", "--warmup", "1", "--min-steps", "3",
                        "--max-steps", "3", "--cpu-steps", "20", "--protocol", "1x10",
                        "--protocol-steps", "4", "--protocol-check-every", "2", "4",
                        "--data", str(data), "--json", str(out)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    assert [(c["R"], c["N"], c["steps"]) for c in res["cases"]] == [(1, 10, 3)]
    assert [(c["R"], c["check_every"], c["steps"]) for c in res["protocol_cases"]] == \
        [(1, 2, 4), (1, 4, 4)]
    assert all(c["grain_steps_per_s"] > 0 for c in res["cases"] + res["protocol_cases"])
    # the device scan answers every check (2 and 1 checks in 4 steps), one per check
    assert [c["scans"] for c in res["protocol_cases"]] == [2, 1]
