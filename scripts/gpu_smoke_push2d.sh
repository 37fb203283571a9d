#!/usr/bin/env bash
# A few GPU minutes that check what a long chain (scripts/gpu_chain_push2d.sh) relies on, and measure the training
# step: the Fast-WAM continuation (init validated at step 0, one DAgger round driven by the init before the first
# step) at --matmul-precision highest and high (TF32), then the LingBot-VA push2d_p2 with one DAgger round.
#
#   bash scripts/gpu_smoke_push2d.sh [STEPS]     # default 300 Fast-WAM steps per precision
#
# Prints ms/step of each precision (training seconds / steps, from the run's JSON) and each run's last lines.
set -u
cd "$(dirname "$0")/.."
steps=${1:-300}
out=runs/gpu_smoke; mkdir -p $out
dev=${DEVICE:-cuda}
for prec in highest high; do
  python scripts/train_fastwam_push2d.py --device "$dev" --threads 8 --config tiny --init benchmark_plugins/push2d/data/fastwam_push2d.pt \
    --steps "$steps" --batch 512 --lr 3e-4 --warmup 50 --long-frac 0.8 --demos-short 200 --demos-long 200 --evals 1 \
    --val-episodes 16 --dagger-before 1 --dagger-episodes 64 --dagger-offset 540000 --matmul-precision $prec \
    --no-progress --out $out/fw_$prec.pt > $out/fw_$prec.log 2>&1 || { tail -20 $out/fw_$prec.log; exit 1; }
  python - "$out/fw_$prec.json" <<'EOF'
import json, sys
m = json.load(open(sys.argv[1]))
t = m["timing_s"]
print(f"fastwam {m['matmul_precision']}: {m['steps']} steps of batch {m['args']['batch']}, "
      f"{1e3 * t['train'] / m['steps']:.1f} ms/step on {m['device']}; dagger {t['dagger']} s; "
      f"val {[(e['step'], e['push_short'], e['push_long']) for e in m['validation']['history']]}")
EOF
done
python scripts/train_lingbot_push2d.py --device "$dev" --threads 8 --config push2d_p2 --steps 60 --batch 64 \
  --warmup 10 --demos-short 64 --demos-long 64 --evals 1 --val-episodes 8 --dagger-rounds 1 --dagger-episodes 16 \
  --no-progress --out $out/lb > $out/lb.log 2>&1 || { tail -20 $out/lb.log; exit 1; }
python - "$out/lb.json" <<'EOF'
import json, sys
m = json.load(open(sys.argv[1]))
print(f"lingbot_va {m['config']}: {m['steps']} steps, {1e3 * m['timing_s']['train'] / m['steps']:.1f} ms/step on "
      f"{m['device']}; dagger rounds {[r['seconds'] for r in m['data']['dagger']['rounds']]} s")
EOF
