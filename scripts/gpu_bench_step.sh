#!/usr/bin/env bash
# The end-to-end `qwc bench` run on a GPU, in one call of bounded time; everything it prints lands in one folder.
#
#   PYTHONPATH=/path/to/installed/qwc bash scripts/gpu_bench_step.sh [--device cuda|cpu] [OUT]
#
# With qwc installed (e.g. `pip install --no-deps --no-build-isolation --target DIR .` and PYTHONPATH=DIR), from the
# repository root: compiles the tiny default artifact (`qwc compile`), runs `qwc bench` on it with the triton and the
# emulator backend, then the GPU tests of tests/test_gpu_e2e.py (full-width Triton artifacts vs the GPU emulator,
# `qwc eval --device cuda --backend triton` vs the emulator, `qwc bench` on CUDA). Every command runs in a scratch
# directory, so the repository's own qwc/ (which lacks passes/, arch_plugins/, backends/) never shadows the installed
# package. OUT (default $OUT, else ./gpu-bench-out) receives env.txt, steps.log, one log per step, bench-*.json/.txt
# and pytest's junit XML. Each step has a time limit, and the steps together stay inside BUDGET_S (default 540 s): a
# step with no time left is skipped and says so. RECIPE=NAME compiles with that recipe instead of the default. The exit status is non-zero if any step failed or was skipped.
# `--device cpu` is the dry run on a machine without a GPU (emulator bench, the Triton bench in Triton's interpreter,
# the GPU tests skip).
set -euo pipefail
export PYTHONUNBUFFERED=1

DEVICE=cuda
while [[ $# -gt 0 ]]; do
  case "$1" in
    --device) DEVICE="$2"; shift 2 ;;
    --device=*) DEVICE="${1#--device=}"; shift ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) OUT="$1"; shift ;;
  esac
done
[[ "$DEVICE" == cuda || "$DEVICE" == cpu ]] || { echo "--device must be cuda or cpu, got $DEVICE" >&2; exit 2; }
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="$(mkdir -p "${OUT:-$PWD/gpu-bench-out}" && cd "${OUT:-$PWD/gpu-bench-out}" && pwd)"
PY="${PYTHON:-python}"
BUDGET_S="${BUDGET_S:-540}"
START=$(date +%s)
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
cd "$WORK"
FAILED=()

log() { echo "[$(date -u +%H:%M:%S) +$(( $(date +%s) - START ))s] $*" | tee -a "$OUT/steps.log"; }

# step NAME LIMIT_S CMD...: run CMD with its output in OUT/NAME.log, bounded by LIMIT_S and by what is left of the
# budget; record the outcome
step() {
  local name="$1" limit="$2"; shift 2
  local left=$(( BUDGET_S - ( $(date +%s) - START ) ))
  (( limit > left )) && limit=$left
  if (( limit < 10 )); then
    log "SKIPPED $name: no time left in the ${BUDGET_S}s budget"; FAILED+=("$name (skipped)"); return 0
  fi
  log "start $name (limit ${limit}s): $*"
  local rc=0
  timeout --kill-after=10 "$limit" "$@" > "$OUT/$name.log" 2>&1 || rc=$?
  if (( rc == 0 )); then log "ok $name"; else
    log "FAILED $name: exit $rc$( (( rc == 124 || rc == 137 )) && echo " (time limit ${limit}s)")"
    tail -n 20 "$OUT/$name.log" | sed 's/^/    /' | tee -a "$OUT/steps.log"
    FAILED+=("$name")
  fi
}

{
  echo "date: $(date -u +%FT%TZ)"; echo "repo: $REPO ($(git -C "$REPO" rev-parse HEAD 2>/dev/null || echo 'not a git checkout'))"
  echo "device: $DEVICE"; echo "PYTHONPATH: ${PYTHONPATH:-}"
  "$PY" -c "import sys, torch; print('python', sys.version.split()[0]); print('torch', torch.__version__, 'cuda', torch.version.cuda, 'available', torch.cuda.is_available()); [print('gpu', i, torch.cuda.get_device_name(i), torch.cuda.get_device_capability(i)) for i in range(torch.cuda.device_count())]" || true
  "$PY" -c "import importlib.metadata as m; print('triton', m.version('triton'))" || true
  command -v nvidia-smi > /dev/null && nvidia-smi || true
} > "$OUT/env.txt" 2>&1

# the installed qwc, not the repository's qwc/: its plugins must be importable
if ! "$PY" -c "import qwc, qwc.backends.triton, qwc.arch_plugins.fastwam, sys; print('qwc from', qwc.__file__)" >> "$OUT/env.txt" 2>&1; then
  log "FAILED: qwc (with qwc.backends, qwc.arch_plugins) is not importable outside the repository; install it and set PYTHONPATH (see the header)"
  tail -n 5 "$OUT/env.txt" >&2
  exit 2
fi
log "$(grep '^qwc from' "$OUT/env.txt")"
if [[ "$DEVICE" == cuda ]] && ! "$PY" -c "import torch, sys; sys.exit(not torch.cuda.is_available())"; then
  log "FAILED: --device cuda but torch sees no CUDA device"; exit 2
fi

QWC=("$PY" -m qwc.cli)
ART="$WORK/tiny-default"
step compile 300 "${QWC[@]}" compile --quiet --out "$ART" ${RECIPE:+--recipe "$RECIPE"}
if [[ -f "$ART/manifest.json" ]]; then
  if [[ "$DEVICE" == cuda ]]; then
    step bench-triton 180 "${QWC[@]}" bench "$ART" --device cuda --backend triton --warmup 3 --reps 20 \
      --json "$OUT/bench-triton.json"
    # the emulator (the reference, not a fast path) syncs with the host in its checks: eager only
    step bench-emulator 150 "${QWC[@]}" bench "$ART" --device cuda --backend emulator --methods qwc,bf16 \
      --no-graphs --warmup 2 --reps 10 --json "$OUT/bench-emulator.json"
  else   # the dry run: the emulator on the CPU, the Triton kernels in Triton's interpreter (slow: one step)
    step bench-emulator 150 "${QWC[@]}" bench "$ART" --device cpu --backend emulator --warmup 1 --reps 3 \
      --json "$OUT/bench-emulator.json"
    step bench-triton 420 env TRITON_INTERPRET=1 "${QWC[@]}" bench "$ART" --device cpu --backend triton \
      --methods qwc --warmup 0 --reps 1 --json "$OUT/bench-triton.json"
  fi
  for b in triton emulator; do [[ -f "$OUT/bench-$b.log" ]] && cp "$OUT/bench-$b.log" "$OUT/bench-$b.txt"; done
fi
TINY="$([[ -f "$ART/manifest.json" ]] && echo "$ART" || true)"   # empty: the tests compile their own
PYTEST=(env QWC_TINY_ARTIFACT="$TINY" "$PY" -m pytest -q -rA -s -p no:cacheprovider "$REPO/tests/test_gpu_e2e.py")
step gpu-tests-tiny 200 "${PYTEST[@]}" -k "not wide" --junitxml "$OUT/gpu-tests-tiny.xml"
step gpu-tests-wide 300 "${PYTEST[@]}" -k wide --junitxml "$OUT/gpu-tests-wide.xml"

log "done in $(( $(date +%s) - START ))s; outputs in $OUT"
if (( ${#FAILED[@]} )); then log "failed or skipped: ${FAILED[*]}"; exit 1; fi
