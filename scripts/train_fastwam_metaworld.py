#!/usr/bin/env python
"""Train a tiny Fast-WAM (config ``metaworld``) on one Meta-World MT1 task on the CPU, and validate it closed loop.

    OMP_NUM_THREADS=1 python scripts/train_fastwam_metaworld.py --task reach-v3 --demos 64 --budget-minutes 22

(docs/benchmarks-sim.md has the exact command behind the reported numbers and what it measured.)

Data: DART-style trajectories of Meta-World's scripted policy (executed action = expert + N(0, std^2), clipped; stds
cycled over trajectories from ``--noise``), labelled with the clean expert action at every visited state
(:func:`qwc.benchmark_plugins.metaworld.fastwam_adapter.collect_dart_demos`), from *training* seeds ``seeds_for("train")`` = 1,000,000 + i,
disjoint from the validation seeds (70,000 + i), the calibration seeds (90,000 + i) and the test seeds of protocol
seeds 42, 43, 44 (420,000 + i, 430,000 + i, 440,000 + i). Frames are rendered once at collection and kept in memory
(uint8). An example is (frame t, frames t + 8 and t + 16, the next 16 expert labels), uniform over visited states.

Model and loss: ``FastWAMPlugin`` config ``metaworld``, ``plugin.loss`` (video + action flow matching, weights 1.0
each), AdamW, warmup + cosine, gradient clipping, EMA (the EMA weights are validated and saved). One CPU thread.

Validation: closed-loop success on ``--val-episodes`` validation seeds every so often; the best EMA checkpoint is
saved with ``plugin.save`` to ``--out`` with a metadata JSON (command, timing, losses, validation history) beside it.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from qwc.benchmark_plugins.metaworld import fastwam_adapter as M  # noqa: E402
from qwc.benchmark_plugins.training import TrainLoop, build_for_training  # noqa: E402


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--config", default=M.CONFIG)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--min-lr-frac", type=float, default=0.05)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--weight-decay", type=float, default=0.01)
    ap.add_argument("--clip", type=float, default=1.0)
    ap.add_argument("--ema", type=float, default=0.995, help="EMA decay (0 disables)")
    ap.add_argument("--demos", type=int, default=64, help="training trajectories")
    ap.add_argument("--noise", default="0.0,0.1,0.2,0.3", help="DART noise stds, cycled over trajectories")
    ap.add_argument("--demo-max-steps", type=int, default=200)
    ap.add_argument("--evals", type=int, default=3, help="closed-loop validations in all (the last at the end)")
    ap.add_argument("--val-episodes", type=int, default=16)
    ap.add_argument("--val-max-steps", type=int, default=150)
    ap.add_argument("--execute-steps", type=int, default=8)
    ap.add_argument("--out", default=os.path.join("runs", "metaworld", "fastwam_metaworld_reach.pt"))
    ap.add_argument("--meta", default=None, help="metadata JSON (default: --out with .json)")
    ap.add_argument("--budget-minutes", type=float, default=0.0,
                    help="set --steps from the speed of the first 30 steps to fill this many training minutes")
    return ap.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    from qwc.plugins import registry
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    plugin = registry().arch("fastwam")
    cfg = plugin.get_config(args.config)
    t_start = time.time()

    noise = [float(x) for x in args.noise.split(",")]
    seeds = M.seeds_for("train", args.demos)
    stds = [noise[i % len(noise)] for i in range(args.demos)]
    demos = []
    for i in range(0, args.demos, 16):
        demos += M.collect_dart_demos(args.task, seeds[i:i + 16], stds[i:i + 16], max_steps=args.demo_max_steps)
        print(f"demos {len(demos)}/{args.demos} ({time.time() - t_start:.0f}s)", flush=True)
    t_demos = time.time() - t_start
    traj = np.concatenate([np.full(d["T"], i) for i, d in enumerate(demos)])
    tt = np.concatenate([np.arange(d["T"]) for d in demos])
    demo_stats = {"trajectories": len(demos), "expert_success_with_noise": float(np.mean([d["success_t"] >= 0
                                                                                          for d in demos])),
                  "mean_length": float(np.mean([d["T"] for d in demos])), "examples": int(len(tt)),
                  "frames": int(sum(d["T"] + 1 for d in demos)), "seeds": [seeds[0], seeds[-1]],
                  "frame_bytes": int(sum(d["frames"].nbytes for d in demos))}
    print(f"demos ({t_demos:.0f}s): {demo_stats}", flush=True)
    rng = np.random.default_rng([args.seed, 0x5A])

    model, ema, opt, gen = build_for_training(plugin, args.config, torch.device("cpu"), seed=args.seed, lr=args.lr,
                                              weight_decay=args.weight_decay, ema=args.ema)
    val_seeds = M.seeds_for("val", args.val_episodes)
    loop = TrainLoop(args.steps, budget_minutes=args.budget_minutes, calibrate_steps=30, evals=max(args.evals, 1),
                     hist_every=25)
    evals = []

    def do_eval(step):
        minutes = loop.train_seconds() / 60
        te = time.time()
        with loop.timed("eval"):
            r = M.rollout_wam(M.make_policy_fn(plugin, ema, args.task, seed=42), args.task, val_seeds,
                              args.execute_steps, args.val_max_steps)
            score = float(r["success"].mean())
            sts = r["steps_to_success"][r["success"]]
            entry = {"step": step, "success": score, "steps_to_success": float(sts.mean()) if len(sts) else None,
                     "train_minutes": round(minutes, 2), "eval_s": round(time.time() - te, 1)}
            evals.append(entry)
            state = {k: v.detach().clone() for k, v in ema.state_dict().items()}
            if loop.offer(step, score, state, entry=entry):
                os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
                plugin.save(ema, args.out)
        loop.say(f"[eval step {step}] val success {score:.3f} ({entry['eval_s']}s)")
        model.train()

    while loop.running():
        idx = rng.integers(0, len(tt), args.batch)
        batch = M.training_batch(M.training_examples(demos, traj[idx], tt[idx], cfg.chunk, M.VIDEO_STRIDE,
                                                     cfg.latent_frames - 1), args.task, cfg)
        losses = plugin.loss(model, batch, generator=gen)
        if loop.step % 100 == 0:
            loop.say(f"step {loop.step}/{loop.steps} video {float(losses['video'].detach()):.3f} action "
                     f"{float(losses['action'].detach()):.3f} ({loop.train_seconds() / 60:.1f} min)")
        loop.optimize(opt, model, losses, lr=args.lr, warmup=args.warmup, min_lr_frac=args.min_lr_frac, clip=args.clip,
                      ema=ema if args.ema > 0 else None, ema_decay=args.ema)
        if loop.eval_due():
            do_eval(loop.step)
    step, t_train = loop.step, loop.train_seconds()
    args.steps = loop.steps                                   # as run (the metadata's args)
    do_eval(step)
    best = {**loop.best["entry"], "state": loop.best["state"]}

    final = plugin.build(args.config)
    final.load_state_dict(best["state"])
    plugin.save(final, args.out)
    meta = {
        "command": "python " + " ".join([os.path.relpath(__file__)] + (sys.argv[1:] if argv is None else list(argv))),
        "arch": "fastwam", "config": args.config, "task": args.task,
        "config_fields": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
        "args": vars(args), "threads": args.threads, "torch": torch.__version__,
        "python": platform.python_version(), "machine": platform.machine(),
        "steps": step, "best_step": best["step"], "parameters": sum(p.numel() for p in model.parameters()),
        "data": {"train_seed_base": M.TRAIN_BASE, "demos": demo_stats, "noise_stds": args.noise,
                 "labels": "clean expert action at every visited state (DART)"},
        "final_losses": loop.final_losses(),
        "loss_history": loop.history,
        "timing_s": {"demos": round(t_demos, 1), "train": round(t_train, 1),
                     "eval": round(loop.phases.get("eval", 0.0), 1),
                     "total": round(time.time() - t_start, 1)},
        "validation": {"seeds": [val_seeds[0], val_seeds[-1]], "episodes": len(val_seeds),
                       "max_steps": args.val_max_steps, "execute_steps": args.execute_steps, "history": evals,
                       "best": {k: v for k, v in best.items() if k != "state"}},
        "adapter": {"action_scale": M.ACTION_SCALE, "context_seed": M.CONTEXT_SEED,
                    "pos_center": M.POS_CENTER.tolist(), "pos_scale": M.POS_SCALE.tolist()},
    }
    meta_path = args.meta or os.path.splitext(args.out)[0] + ".json"
    with open(meta_path, "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
    print(f"saved {args.out} ({os.path.getsize(args.out) / 1e6:.2f} MB, step {best['step']}, val "
          f"{best['success']:.3f}); train {t_train / 60:.1f} min; metadata {meta_path}", flush=True)


if __name__ == "__main__":
    main()
