#!/bin/sh
# The device checks of the GPU engine, in one go, for a session that has a GPU
# (the image there has numba-cuda, numpy, scipy and pytest; hopperjam runs from src/).
# Before the call, here:  sh benchmarks/gpu_wheels.sh   (pydantic, gsd, tomli-w for the device's Python)
# (untracked, they travel with the working tree). The benchmark case ships with the package
# (src/hopperjam/data/hopper_D8_settled.data.xz, unpacked on first use); a copy in
# benchmarks/data/ or --data to gpu_replicas.py is used first.
# Then run:  sh benchmarks/gpu_check.sh      (about 2-5 minutes; results under $OUT)
export PYTHONPATH=src PYTHONUNBUFFERED=1 NUMBA_NUM_THREADS=16
OUT=${OUT:-.}
WHEELS=${WHEELS:-benchmarks/data/wheels}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python3 -c "import numba, numba_cuda; print('numba', numba.__version__, 'numba-cuda', numba_cuda.__version__)" || true
# the packages the image lacks (the config and study layers need them), from the wheels
# that gpu_wheels.sh downloaded, into a folder of their own
if ! python3 -c "import pydantic, gsd, tomli_w" 2>/dev/null; then
    if ls "$WHEELS"/*.whl >/dev/null 2>&1 && python3 -m pip install -q --no-index --no-deps \
            --target /tmp/hopperjam-extra "$WHEELS"/*.whl; then
        export PYTHONPATH=/tmp/hopperjam-extra:src
        python3 -c "import pydantic, gsd, tomli_w; print('installed from $WHEELS: pydantic', pydantic.VERSION)"
    else
        echo "note: pydantic, gsd or tomli-w missing and not installed from $WHEELS (run sh benchmarks/gpu_wheels.sh here first): the study test below fails"
    fi
fi
# 1. the simulator's test cases, on the GPU, against the CPU engine
#    (run once, with one CPU thread as the tests' own run; the tests then check that JSON)
NUMBA_ENABLE_CUDASIM=0 NUMBA_NUM_THREADS=1 python3 tests/cuda_sim_cases.py > "$OUT/cases_gpu.json" 2> "$OUT/cases_gpu.err"
echo "cases: exit $?"
HOPPERJAM_CUDA_REAL=1 HOPPERJAM_CUDA_CASES="$OUT/cases_gpu.json" python3 -m pytest -q -p no:cacheprovider tests/test_cuda_sim.py -k "not one_line_error" 2>&1 | tail -15
# 2. speed and memory
python3 benchmarks/gpu_replicas.py --json "$OUT/gpu_replicas.json" "$@"
