#!/usr/bin/env bash
# The compile benchmark of issue 23 on one GPU, inside 9 minutes (benchmarks/bench_compile.py --deadline-s):
# Fast-WAM tiny, mid (full widths, 4 blocks) and full with rtn-w4a4 and quantwams-synthetic (quantwams on tiny),
# from synthetic bf16 checkpoints for mid and full (scripts/make_synthetic_checkpoint.py, written first, timed).
#
#   bash scripts/gpu_bench_compile.sh [DEADLINE_S]      # default 480 s for the benchmark, checkpoint writing included
#
# Writes bench_compile.json (and the log) into $OUT when set (the device tool's folder), else runs/bench_compile;
# prints the table. No run starts after the deadline (listed as "not run: deadline"), a running one is stopped at it;
# with pip and start-up the script ends inside 9 minutes.
set -u
cd "$(dirname "$0")/.."
deadline=${1:-480}
out=${OUT:-runs/bench_compile}; mkdir -p "$out"
ckpt=${CKPT_DIR:-/tmp/qwc_bench_ckpt}; mkdir -p "$ckpt"
python -m pip install -q --no-deps --no-build-isolation -e . > "$out/pip.log" 2>&1 || { tail -5 "$out/pip.log"; exit 1; }
dev=${DEVICE:-cuda}
set -o pipefail
python benchmarks/bench_compile.py --configs tiny,mid,full --recipes rtn-w4a4,quantwams-synthetic,quantwams \
  --calib-size 32 --device "$dev" --threads 8 --ckpt-dir "$ckpt" --deadline-s "$deadline" --timeout-s 300 \
  --out "$out" 2>&1 | tee "$out/bench_compile.log"
