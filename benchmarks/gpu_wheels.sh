#!/bin/sh
# Run here, before the device call of benchmarks/gpu_check.sh: downloads the wheels of
# the packages hopperjam needs that the device image lacks (pydantic, gsd, tomli-w; the
# image has numpy, numba, numba-cuda, scipy, matplotlib, tqdm and pytest, and nothing
# can be fetched there) into benchmarks/data/wheels/, untracked, which travels with the
# working tree; gpu_check.sh installs them there. About 3.5 MB.
# The device's Python was 3.12 (seen 2026-11); for another:  PY=3.13 sh benchmarks/gpu_wheels.sh
set -e
PY=${PY:-3.12}
DIR=${WHEELS:-benchmarks/data/wheels}
rm -rf "$DIR"
mkdir -p "$DIR"
python3 -m pip download -q --only-binary=:all: --python-version "$PY" \
    --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux_2_28_x86_64 -d "$DIR" pydantic gsd tomli-w
rm -f "$DIR"/numpy-*.whl  # the image's own numpy stays
ls "$DIR"
