#!/bin/sh
# The device checks of the GPU engine, in one go, for a session that has a GPU
# (the image there has numba-cuda, numpy, scipy and pytest; hopperjam runs from src/).
# Before the call, here:  mkdir -p benchmarks/data && cp ../shared/bench/hopper_D8_settled.data benchmarks/data/
# (untracked, it travels with the working tree; or pass --data to gpu_replicas.py).
# Then run:  sh benchmarks/gpu_check.sh      (about 2-5 minutes; results under $OUT)
export PYTHONPATH=src PYTHONUNBUFFERED=1 NUMBA_NUM_THREADS=16
OUT=${OUT:-.}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python3 -c "import numba, numba_cuda; print('numba', numba.__version__, 'numba-cuda', numba_cuda.__version__)" || true
# 1. the simulator's test cases, on the GPU, against the CPU engine
#    (run once, with one CPU thread as the tests' own run; the tests then check that JSON)
NUMBA_ENABLE_CUDASIM=0 NUMBA_NUM_THREADS=1 python3 tests/cuda_sim_cases.py > "$OUT/cases_gpu.json" 2> "$OUT/cases_gpu.err"
echo "cases: exit $?"
HOPPERJAM_CUDA_REAL=1 HOPPERJAM_CUDA_CASES="$OUT/cases_gpu.json" python3 -m pytest -q -p no:cacheprovider tests/test_cuda_sim.py -k "not one_line_error" 2>&1 | tail -15
# 2. speed and memory
python3 benchmarks/gpu_replicas.py --json "$OUT/gpu_replicas.json" "$@"
