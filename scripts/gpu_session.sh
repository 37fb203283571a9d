#!/usr/bin/env bash
# One device call that checks everything of qwc that needs a GPU, in priority order, inside one budget (default
# 520 s, so the call ends inside 9 minutes), every log into one folder:
#
#   bash scripts/gpu_session.sh OUTDIR [BUDGET_S]
#
#   1. install: qwc installed (no deps) into a temporary folder; import check from outside the checkout
#   2. gpu-tests: the kernel, backend, device-consistency and end-to-end GPU tests (from the checkout; qwc/__init__
#      finds the sub-packages at the repository root)
#   3. compile-cuda: `qwc compile --device cuda` of the tiny Fast-WAM (quantwams-synthetic), then `qwc bench` of it
#      with the triton backend beside BF16 and FP8 row-wise
#   4. blocks: benchmarks/bench_blocks.py (the four blocks, bf16 / fp8 / w4a4 / w8a8, short tuning)
#   5. compile-mid: benchmarks/bench_compile.py on the mid Fast-WAM (full widths, 4 blocks) from a synthetic bf16
#      checkpoint, rtn-w4a4 then quantwams-synthetic, until the budget ends
#   gemm / act (only when named in STEPS; they run first): benchmarks/bench_gemm.py and bench_act.py, the GEMM and
#      activation-quantizer candidates at the blocks' shapes
#   6. compile-full (only when named in STEPS, e.g. STEPS=install,compile-full: it needs the whole budget): the
#      full Fast-WAM synthetic checkpoint (scripts/make_synthetic_checkpoint.py), then bench_compile.py --configs
#      full --recipes quantwams-synthetic --calib-size 32 --device cuda (block offloading, qwc/offload.py) with a
#      deadline inside the budget; the result JSON has the peak GPU memory and the per-pass times, and a run the
#      deadline cuts reports how far it got ("partial": passes done, the unit reached, peaks so far)
#
# STEPS: a comma-separated list of the steps to run (default: install,gpu-tests,compile-cuda,blocks,compile-mid).
#
# A step with too little budget left is skipped and says so; steps.log is the summary; the exit status is non-zero
# if any step failed or was skipped. OUTDIR ends up holding steps.log and logs.tar.gz (everything else), so the
# device tool's 8-file limit is never hit.
set -u -o pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
out=$(mkdir -p "${1:?usage: scripts/gpu_session.sh OUTDIR [BUDGET_S]}" && cd "$1" && pwd)
budget=${2:-520}
export PYTHONUNBUFFERED=1
# a fatal signal (an abort from C++, a segfault) prints every Python thread's stack into the step's log
export PYTHONFAULTHANDLER=1
unset TRITON_INTERPRET
start=$(date +%s)
site=$(mktemp -d)
work=$(mktemp -d)
logs="$out/logs"
mkdir -p "$logs"
failed=0
trap 'rm -rf "$site" "$work"' EXIT

log() { echo "[$(date -u +%H:%M:%S) +$(( $(date +%s) - start ))s] $*" | tee -a "$out/steps.log"; }

# step NAME LIMIT_S CMD...: CMD bounded by LIMIT_S and by the budget left, output in logs/NAME.log
step() {
  local name=$1 limit=$2; shift 2
  local left=$(( budget - ( $(date +%s) - start ) ))
  (( limit > left )) && limit=$left
  if (( limit < 20 )); then log "SKIPPED $name: ${left}s of the ${budget}s budget left"; failed=1; return 0; fi
  log "start $name (limit ${limit}s)"
  local rc=0
  # timeout runs programs, not shell functions: the step's function runs in a child bash that inherits it (export -f)
  timeout --kill-after=10 "$limit" bash -c "$*" > "$logs/$name.log" 2>&1 || rc=$?
  if (( rc == 0 )); then log "ok $name"; else
    log "FAILED $name: exit $rc$( (( rc == 124 || rc == 137 )) && echo " (time limit ${limit}s)")"
    tail -n 25 "$logs/$name.log" | sed 's/^/    /' | tee -a "$out/steps.log"
    failed=1
  fi
}

install() {
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
  # the plain install (what worked on the lent machines); without isolation where its build backend is missing
  python -m pip install -q --no-deps --target "$site" "$REPO" ||
    python -m pip install -q --no-deps --no-build-isolation --target "$site" "$REPO" || return 1
  cd "$work" && PYTHONPATH="$site" python -c '
import torch, triton, qwc, qwc.passes, qwc.arch_plugins, qwc.backends.triton.kernels as K
print("torch", torch.__version__, "triton", triton.__version__, "qwc", qwc.__version__, "from", qwc.__file__)
print("device", torch.cuda.get_device_name(), "sm", torch.cuda.get_device_capability(), "interpreter", K.INTERPRET)'
}

gpu_tests() {
  # one line per test (-v) so a time limit still shows which tests ran and failed; the device and end-to-end
  # tests first (short), the kernel sweep last
  # the card's 16 cores compile Triton kernels in parallel (xdist workers share the one GPU); a per-test limit
  # (pytest-timeout) dumps a stuck test's stack and moves on, so a slow test can no longer hide the others' tracebacks
  python -m pytest -p no:cacheprovider -rfE -v --tb=short --durations=15 -n "${GPU_TEST_WORKERS:-6}" \
    --timeout "${GPU_TEST_TIMEOUT:-150}" ${GPU_TESTS_K:+-k "$GPU_TESTS_K"} tests/test_triton_kernels.py tests/test_triton_backend.py \
    tests/test_device_consistency.py tests/test_gpu_e2e.py tests/test_stepbench.py
}

compile_cuda() {
  cd "$work" || return 1
  PYTHONPATH="$site" python -m qwc.cli compile --device cuda --recipe quantwams-synthetic --out "$work/art" \
    --quiet || return 1
  PYTHONPATH="$site" python -m qwc.cli inspect "$work/art" | head -40
  PYTHONPATH="$site" python -m qwc.cli bench "$work/art" --device cuda --backend triton --reps 20 \
    --json "$logs/bench-step.json"
}

blocks() {
  python benchmarks/bench_blocks.py --out "$logs/blocks" --budget-s 100 --layers 30 --reps 20 --max-cands 4 \
    --methods bf16,fp8_mm_only,w4a4,w8a8
}

gemm() {
  # the GEMM candidates against cuBLAS BF16 and _scaled_mm FP8 at the blocks' shapes (benchmarks/bench_gemm.py)
  python benchmarks/bench_gemm.py --out "$logs/gemm" --budget-s "${GEMM_BUDGET_S:-150}"
}

act() {
  # the activation quantizer's designs at the blocks' shapes, bytes checked against the emulator (bench_act.py)
  python benchmarks/bench_act.py --out "$logs/act" --budget-s "${ACT_BUDGET_S:-90}"
}

compile_mid() {
  python benchmarks/bench_compile.py --configs mid --recipes "${MID_RECIPES:-rtn-w4a4,quantwams-synthetic}" --calib-size 8 \
    --device cuda --ckpt-dir "$work/ckpt" --deadline-s $(( budget - ( $(date +%s) - start ) - 25 )) \
    --timeout-s 200 --out "$logs/compile-mid"
}

compile_full() {
  # the checkpoint is written on the host (CPU, one process), then the compile runs to the deadline
  python benchmarks/bench_compile.py --configs full --recipes quantwams-synthetic --calib-size 32 \
    --device cuda --offload blocks --ckpt-dir "${QWC_CKPT_DIR:-$work/ckpt}" \
    --deadline-s $(( budget - ( $(date +%s) - start ) - 25 )) \
    --timeout-s $(( budget - ( $(date +%s) - start ) - 30 )) --out "$logs/compile-full"
  nvidia-smi --query-gpu=memory.used,memory.total --format=csv,noheader
}

STEPS=${STEPS:-install,gpu-tests,compile-cuda,blocks,compile-mid}
want() { [[ ",$STEPS," == *",$1,"* ]]; }
export REPO site work logs start budget
export -f install gpu_tests compile_cuda blocks gemm act compile_mid compile_full
step install 90 install
if ! grep -q "^device" "$logs/install.log"; then log "install / import failed: nothing else runs"; failed=1; else
  want gemm && step gemm $(( ${GEMM_BUDGET_S:-150} + 40 )) gemm
  want act && step act $(( ${ACT_BUDGET_S:-90} + 40 )) act
  want gpu-tests && step gpu-tests "${GPU_TESTS_LIMIT:-200}" gpu_tests
  want compile-cuda && step compile-cuda 100 compile_cuda
  want blocks && step blocks 130 blocks
  want compile-mid && step compile-mid 240 compile_mid
  want compile-full && step compile-full 560 compile_full
fi
log "done (failed=$failed)"
tar -czf "$out/logs.tar.gz" -C "$out" logs && rm -rf "$logs"
exit $failed
