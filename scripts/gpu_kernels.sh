#!/usr/bin/env bash
# Everything of qwc's Triton kernels that needs a GPU, in one call of at most 9 minutes on one H100, every table and
# log into one folder:
#
#   bash scripts/gpu_kernels.sh OUTDIR [BENCH_BUDGET_S]      # default budget 180 s for the block benchmark
#
#   OUTDIR/env.txt          GPU, driver, torch / Triton versions, qwc import check from an installed copy
#   OUTDIR/gpu-tests.log    pytest -v -rfE of the kernel / backend / device-consistency tests (compiled, not
#                           interpreted), one bounded run per file (120 / 90 / 60 s; TEST_TIMEOUT_S overrides)
#   OUTDIR/bench/bench.md   benchmarks/bench_blocks.py tables (also bench.json, bench.log)
#   OUTDIR/bench-run.log    the benchmark's console output
#   OUTDIR/ncu.txt          with NCU=1: Nsight Compute launch / occupancy / throughput / warp-stall reasons / memory
#                           traffic of the video block's kernels (activation quantizer, GEMMs)
#
# Knobs (environment): TESTS=0 skips the tests; BENCH_ARGS is appended to the benchmark's arguments (e.g.
# "--blocks fastwam_video_98 --methods bf16,w4a4 --max-cands 16" for a tuning sweep); NCU=1 adds the profile.
#
# qwc is installed (not editable, no dependencies) into a temporary folder and imported from there, from outside
# the checkout, as a user would; the tests and benchmarks then run from the checkout (qwc/__init__.py finds the
# sub-packages at the repository root). Exit status: non-zero if the install, a test or the benchmark failed.
set -u -o pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: scripts/gpu_kernels.sh OUTDIR [BENCH_BUDGET_S]}
budget=${2:-180}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
unset TRITON_INTERPRET
status=0
site=$(mktemp -d)
trap 'rm -rf "$site"' EXIT
{
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv,noheader
  python -m pip install -q --no-deps --no-build-isolation --target "$site" . || exit 1
  (cd "$site" && PYTHONPATH="$site" python -c '
import torch, triton, qwc, qwc.passes, qwc.arch_plugins, qwc.backends.triton.kernels as K
print("torch", torch.__version__, "triton", triton.__version__, "qwc", qwc.__version__, "from", qwc.__file__)
print("device", torch.cuda.get_device_name(), "sm", torch.cuda.get_device_capability(), "interpreter", K.INTERPRET)
') || exit 1
} 2>&1 | tee "$out/env.txt" || { echo "install / import FAILED"; exit 1; }

if [ "${TESTS:-1}" != 0 ]; then
  # one pytest per file, each bounded, verbose with the failures' reasons (-rfE): a time-out names its file and the
  # tests that did finish are listed
  for ft in tests/test_triton_kernels.py:120 tests/test_triton_backend.py:90 tests/test_device_consistency.py:60; do
    f=${ft%%:*}
    echo "== $f" | tee -a "$out/gpu-tests.log"
    timeout "${TEST_TIMEOUT_S:-${ft##*:}}" python -m pytest -v -rfE -p no:cacheprovider "$f" 2>&1 | tee -a "$out/gpu-tests.log" \
      || { status=1; echo "== $f: FAILED or timed out (exit ${PIPESTATUS[0]})" | tee -a "$out/gpu-tests.log"; }
  done
fi

# shellcheck disable=SC2086  # BENCH_ARGS is a list of arguments
timeout $((budget + 60)) python benchmarks/bench_blocks.py --out "$out/bench" --budget-s "$budget" ${BENCH_ARGS:-} \
  2>&1 | tee "$out/bench-run.log" || status=1

if [ "${NCU:-0}" = 1 ] && command -v ncu > /dev/null; then
  timeout 150 ncu -k 'regex:_qgemm_kernel|_act_quant_kernel|_act_row_kernel|_fp8_gemm_kernel' -c 8 \
    --section SpeedOfLight --section LaunchStats --section Occupancy --section WarpStateStats \
    --section MemoryWorkloadAnalysis python benchmarks/bench_blocks.py --out "$site/ncu-bench" \
    --blocks fastwam_video_98 --methods w4a4,w8a8 --layers 2 --reps 3 --tune 0 > "$out/ncu.txt" 2>&1 || true
fi
exit $status
