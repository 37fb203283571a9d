#!/usr/bin/env python
"""Train the bundled tiny Fast-WAM on push2d (both tasks) with its co-training loss.

    python scripts/train_fastwam_push2d.py                      # CPU, 3000 steps of batch 32 from scratch
    python scripts/train_fastwam_push2d.py --device cuda --budget-minutes 20 --batch 256 --evals 8 --final-episodes 256

(docs/push2d.md has the exact commands behind the bundled checkpoint, and what they measured.)

Data: DART-style expert trajectories (the executed action is the expert's plus Gaussian noise) of push_short and
push_long; by default every visited state is labelled with the chunk the expert would execute open loop from it
(``--labels expert-chunk``, :func:`qwc.benchmark_plugins.push2d.fastwam_adapter.collect_chunk_examples`), otherwise with the trajectory's own
next expert labels (``--labels trajectory``). Trajectories come from *training* initial-state seeds
``train_seeds(n, offset)`` with offset >= 1024, i.e. disjoint from every D_cal draw (``data_roles`` draws D_cal from
``train_seeds(1024)``) and from the held-out D_prof / D_val / D_test ranges. Frames are rendered from the stored states:
on the fly per batch on the CPU, once onto the device with ``--preload`` (the default for CUDA).

Model and loss: ``FastWAMPlugin`` (config ``tiny`` by default), ``plugin.loss`` = video flow-matching loss + action
flow-matching loss with the released training weights (1.0 each). AdamW, linear warmup + cosine decay, gradient
clipping, EMA of the weights (the EMA weights are what is evaluated and saved). Seeded and deterministic for a given
device and thread count.

Validation: closed-loop success on D_val seeds (``data_roles(VAL_PROTOCOL_SEED).val``, never a test seed) of both
tasks every ``--eval-every`` steps; the best EMA checkpoint (mean success over the tasks) is kept and saved with
``plugin.save`` (the released layout). A JSON next to it records the command, config, data, steps, losses, timing and
the measured validation success.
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

from qwc.benchmark_plugins.push2d import fastwam_adapter as W  # noqa: E402
from qwc.benchmark_plugins.training import (TrainLoop, add_matmul_precision_arg, build_for_training,  # noqa: E402
                                cuda_matmul_precision, resolve_device)
from qwc.benchmark_plugins.push2d.demos import collect_demos  # noqa: E402
from qwc.benchmark_plugins.push2d import data_roles, rollout, train_seeds  # noqa: E402

VAL_PROTOCOL_SEED = 7
TRAIN_OFFSET = W.TRAIN_SEED_OFFSET   # training demos start above every D_cal draw
DAGGER_OFFSET = 500_000              # DAgger rounds' training seeds: far above any demo count used


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1, ... (auto: cuda if available)")
    add_matmul_precision_arg(ap)
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--min-lr-frac", type=float, default=0.05)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--weight-decay", type=float, default=0.01)
    ap.add_argument("--clip", type=float, default=1.0)
    ap.add_argument("--ema", type=float, default=0.999, help="EMA decay (0 disables)")
    ap.add_argument("--demos-short", type=int, default=1500)
    ap.add_argument("--demos-long", type=int, default=1500)
    ap.add_argument("--noise", default="0.0,0.1,0.2,0.35", help="DART noise stds, cycled over trajectories")
    ap.add_argument("--labels", default="expert-chunk", choices=("expert-chunk", "trajectory"),
                    help="chunk labels: the expert's clean open-loop chunk from each visited state, or the noisy "
                         "trajectory's own next expert labels (ChunkDataset)")
    ap.add_argument("--long-frac", type=float, default=0.6, help="fraction of each batch from push_long")
    ap.add_argument("--dagger-rounds", type=int, default=0,
                    help="DAgger: this many times during training (evenly spaced), roll out the EMA model on fresh "
                         "training seeds, label every visited state with the expert's chunk and add the examples")
    ap.add_argument("--dagger-episodes", type=int, default=512, help="DAgger trajectories per task and round")
    ap.add_argument("--dagger-noise", default="0.0,0.1", help="noise stds on the driven actions, cycled")
    ap.add_argument("--dagger-before", type=int, default=0,
                    help="with --init: this many DAgger rounds driven by the init model before the first step (a "
                         "continuation does not inherit its parent's DAgger data, and without them its first steps "
                         "train on demonstrations only); they are in addition to --dagger-rounds")
    ap.add_argument("--dagger-offset", type=int, default=DAGGER_OFFSET,
                    help="first training seed of the DAgger rounds (a continuation can take seeds its parent's "
                         "rounds did not)")
    ap.add_argument("--eval-every", type=int, default=1000)
    ap.add_argument("--evals", type=int, default=0, help="instead of --eval-every: this many evaluations in all")
    ap.add_argument("--define-config", default=None, metavar="JSON",
                    help="register config 'push2d' = tiny with these FastWAMConfig fields replaced (in this process "
                         "only), e.g. '{\"num_layers\": 4}'; use with --config push2d")
    ap.add_argument("--val-episodes", type=int, default=64, help="validation episodes per task")
    ap.add_argument("--execute-steps", type=int, default=8)
    ap.add_argument("--init", default=None, help="start from this checkpoint (fine-tuning)")
    ap.add_argument("--out", default=os.path.join("benchmark_plugins", "push2d", "data", "fastwam_push2d.pt"))
    ap.add_argument("--meta", default=None, help="metadata JSON (default: --out with .json)")
    ap.add_argument("--time-limit", type=float, default=0.0, help="stop training after this many minutes (0: none)")
    ap.add_argument("--budget-minutes", type=float, default=0.0,
                    help="set --steps from the speed of the first 100 steps to fill this many training minutes")
    ap.add_argument("--final-episodes", type=int, default=0,
                    help="after training, qwc.evaluate the saved model on this many test episodes per protocol seed")
    ap.add_argument("--preload", default="auto", choices=("auto", "on", "off"),
                    help="render every demo state once onto the device (auto: on for CUDA)")
    ap.add_argument("--no-progress", action="store_true")
    return ap.parse_args(argv)


def make_data(args, cfg):
    """Per task: flat example arrays (collect_chunk_examples layout) from DART-noised trajectories of training seeds."""
    noise = [float(x) for x in args.noise.split(",")]
    vstride = cfg.chunk // (cfg.latent_frames - 1)
    out, stats, off = {}, {}, TRAIN_OFFSET
    for task, n in (("push_short", args.demos_short), ("push_long", args.demos_long)):
        seeds = train_seeds(n, off)
        off += n
        stds = np.array([noise[i % len(noise)] for i in range(n)])
        parts = []
        for i in range(0, n, 512):
            if args.labels == "expert-chunk":
                parts.append(W.collect_chunk_examples(task, seeds[i:i + 512], stds[i:i + 512], cfg.chunk, vstride,
                                                      progress=not args.no_progress))
            else:
                d = collect_demos(task, seeds[i:i + 512], stds[i:i + 512], frame_stride=10 ** 6,
                                  progress=not args.no_progress)
                keep = np.flatnonzero(d.success)
                traj = np.concatenate([np.full(int(d.lengths[j]), j) for j in keep])
                tt = np.concatenate([np.arange(int(d.lengths[j])) for j in keep])
                ix = W.chunk_example_index(d, traj, tt, cfg.chunk, vstride)
                parts.append({"state": d.states[ix["rows"][:, 0]], "future_states": d.states[ix["rows"][:, 1:]],
                              "goals": d.goals[traj], "proprio": ix["proprio"], "actions": ix["actions"],
                              "traj": traj, "t": tt, "task_id": np.full(len(traj), d.task_id, np.int64),
                              "seeds": d.seeds, "success": d.success, "lengths": d.lengths})
        ex = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        out[task] = ex
        stats[task] = {"trajectories": n, "successful": int(ex["success"].sum()),
                       "mean_length": float(ex["lengths"].mean()), "examples": int(len(ex["t"])),
                       "seeds": [int(seeds[0]), int(seeds[-1])]}
    return out, stats


class Sampler:
    """Uniform sampling of examples of each task; tasks mixed by long_frac.

    Without ``preload`` every batch is rendered on the fly from the stored states (little memory, for the CPU). With
    ``preload`` (a device) every example's frames are rendered once into a uint8 tensor on that device and batches are
    gathered there (several GB; for a GPU, where rendering on the fly would starve it)."""

    def __init__(self, data, long_frac, seed, preload=None):
        self.data, self.long_frac = {}, long_frac
        self.rng = np.random.default_rng([seed, 0x5A])
        self.dev = None if preload is None else torch.device(preload)
        self.gpu = {}
        if self.dev is not None:
            self.gen = torch.Generator(device=self.dev).manual_seed(seed * 31 + 7)
        for task, ex in data.items():
            self.add(task, ex)

    def add(self, task, ex):
        """Append examples (collect_chunk_examples layout) of ``task``; rendered onto the device when preloading."""
        keys = ("state", "future_states", "goals", "proprio", "actions", "task_id")
        new = {k: ex[k] for k in keys}
        old = self.data.get(task)
        self.data[task] = new if old is None else {k: np.concatenate([old[k], new[k]]) for k in keys}
        if self.dev is None:
            return
        n = len(new["proprio"])
        fr = torch.cat([torch.from_numpy(np.concatenate(
            [(r := W.render_examples(new, np.arange(i, min(i + 2048, n))))["frames"], r["future_frames"]], 1))
            .to(self.dev) for i in range(0, n, 2048)])
        g = {"frames": [fr], "proprio": torch.from_numpy(new["proprio"]).to(self.dev),
             "actions": torch.from_numpy(new["actions"]).to(self.dev), "task_id": int(new["task_id"][0])}
        if task in self.gpu:   # frames stay in parts: concatenating would need twice their memory for a moment
            old = self.gpu[task]
            g = {"frames": old["frames"] + g["frames"], "proprio": torch.cat([old["proprio"], g["proprio"]]),
                 "actions": torch.cat([old["actions"], g["actions"]]), "task_id": g["task_id"]}
        self.gpu[task] = g

    @staticmethod
    def _gather(parts, idx):
        """parts[...] concatenated, then [idx], without concatenating."""
        out = parts[0].new_empty((len(idx),) + parts[0].shape[1:])
        start = 0
        for p in parts:
            sel = (idx >= start) & (idx < start + len(p))
            out[sel] = p[idx[sel] - start]
            start += len(p)
        return out

    def sizes(self):
        return {k: int(len(v["proprio"])) for k, v in self.data.items()}

    def counts(self, n):
        n_long = int(round(n * self.long_frac))
        return (("push_short", n - n_long), ("push_long", n_long))

    def batch(self, n):
        out = []
        for task, m in self.counts(n):
            if m == 0:
                continue
            if self.dev is not None:
                g = self.gpu[task]
                idx = torch.randint(0, len(g["proprio"]), (m,), generator=self.gen, device=self.dev)
                f = self._gather(g["frames"], idx)
                out.append({"frames": f[:, :1], "future_frames": f[:, 1:], "proprio": g["proprio"][idx],
                            "actions": g["actions"][idx],
                            "task_id": torch.full((m,), g["task_id"], dtype=torch.long, device=self.dev)})
            else:
                out.append(W.render_examples(self.data[task], self.rng.integers(0, len(self.data[task]["proprio"]), m)))
        if self.dev is not None:
            return {k: torch.cat([o[k] for o in out]) for k in out[0]}
        return {k: np.concatenate([o[k] for o in out]) for k in out[0]}


def dagger_round(args, plugin, model, sampler, cfg, seed_offset):
    """Roll the model out on fresh training seeds of both tasks (noisy driven actions), label with expert chunks, add
    the examples to the sampler. Returns the round's record (the driver's success on these seeds included)."""
    noise = [float(x) for x in args.dagger_noise.split(",")]
    vstride = cfg.chunk // (cfg.latent_frames - 1)
    n = args.dagger_episodes
    rec, off = {}, seed_offset
    policy = W.make_policy_fn(plugin, model, seed=42)
    for task in ("push_short", "push_long"):
        seeds = train_seeds(n, off)
        off += n
        stds = np.array([noise[i % len(noise)] for i in range(n)])
        with torch.no_grad():
            ex = W.collect_chunk_examples(task, seeds, stds, cfg.chunk, vstride, progress=not args.no_progress,
                                          driver=policy, execute_steps=args.execute_steps)
        sampler.add(task, ex)
        rec[task] = {"seeds": [int(seeds[0]), int(seeds[-1])], "examples": int(len(ex["t"])),
                     "driver_success": float(ex["success"].mean())}
    return rec, off


def evaluate_val(plugin, model, episodes, execute_steps, progress):
    res = {}
    seeds = data_roles(VAL_PROTOCOL_SEED, n_val=episodes).val
    for task in ("push_short", "push_long"):
        r = rollout(W.make_policy_fn(plugin, model, seed=42), task, seeds, execute_steps=execute_steps,
                    progress=progress)
        res[task] = {"success": float(r["success"].mean()), "final_dist": float(np.mean(r["final_dist"])),
                     "episodes": len(seeds)}
    return res


def main(argv=None):
    args = parse_args(argv)
    if args.dagger_before and not args.init:
        raise SystemExit("--dagger-before needs --init: the rounds are driven by the init model")
    if args.dagger_offset < DAGGER_OFFSET:
        raise SystemExit(f"--dagger-offset {args.dagger_offset} < {DAGGER_OFFSET}: DAgger seeds must stay above the "
                         "demonstrations' training seeds")
    from qwc.plugins import registry
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    matmul_precision = cuda_matmul_precision(device, args.matmul_precision)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    plugin = registry().arch("fastwam")
    if args.define_config:
        import dataclasses
        type(plugin).configs["push2d"] = dataclasses.replace(type(plugin).configs["tiny"],
                                                             **json.loads(args.define_config))
    t_start = time.time()

    t0 = time.time()
    cfg = plugin.get_config(args.config)
    data, demo_stats = make_data(args, cfg)
    preload = args.preload == "on" or (args.preload == "auto" and device.type == "cuda")
    sampler = Sampler(data, args.long_frac, args.seed, device if preload else None)
    t_demos = time.time() - t0
    print(f"demos ({t_demos:.0f}s): {demo_stats}; examples {sampler.sizes()}", flush=True)

    model, ema, opt, gen = build_for_training(plugin, args.config, device, seed=args.seed, lr=args.lr,
                                              weight_decay=args.weight_decay, ema=args.ema, init=args.init)
    loop = TrainLoop(args.steps, budget_minutes=args.budget_minutes, calibrate_steps=100, evals=args.evals,
                     eval_every=args.eval_every, time_limit_minutes=args.time_limit, hist_every=50,
                     progress_desc=None if args.no_progress else "train fastwam push2d")
    evals = []

    def do_eval(step):
        minutes = loop.train_seconds() / 60
        with loop.timed("eval"):
            ema.eval()
            r = evaluate_val(plugin, ema, args.val_episodes, args.execute_steps, progress=False)
            score = float(np.mean([v["success"] for v in r.values()]))
            evals.append({"step": step, "score": score, **{k: v["success"] for k, v in r.items()},
                          "final_dist": {k: v["final_dist"] for k, v in r.items()},
                          "train_minutes": minutes})
            state = {k: v.detach().cpu().clone() for k, v in ema.state_dict().items()}
            if loop.offer(step, score, state, val=r):
                snap = plugin.build(args.config)       # keep the best so far on disk (an interrupted run still has it)
                snap.load_state_dict(state)
                os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
                plugin.save(snap, args.out)
        loop.say(f"[eval step {step}] val success short {r['push_short']['success']:.3f} "
                 f"long {r['push_long']['success']:.3f}")
        model.train()

    dagger, dagger_off = [], args.dagger_offset

    def do_dagger(step):
        nonlocal dagger_off
        td = time.time()
        with loop.timed("dagger"):
            ema.eval()
            rec, dagger_off = dagger_round(args, plugin, ema, sampler, cfg, dagger_off)
        rec = {"step": step, **rec, "examples_now": sampler.sizes(), "seconds": round(time.time() - td, 1)}
        dagger.append(rec)
        loop.say(f"[dagger step {step}] driver success short {rec['push_short']['driver_success']:.3f} "
                 f"long {rec['push_long']['driver_success']:.3f}; examples {rec['examples_now']} ({rec['seconds']}s)")
        model.train()

    if args.init:
        do_eval(0)           # the init is a candidate: a continuation never ends below its parent's validation
        for _ in range(args.dagger_before):
            do_dagger(0)
    while loop.running():
        if loop.round_due(len(dagger) - args.dagger_before, args.dagger_rounds):   # the rounds during training
            do_dagger(loop.step)
        batch = W.training_batch(sampler.batch(args.batch), cfg, device)
        losses = plugin.loss(model, batch, generator=gen)
        loop.optimize(opt, model, losses, lr=args.lr, warmup=args.warmup, min_lr_frac=args.min_lr_frac, clip=args.clip,
                      ema=ema if args.ema > 0 else None, ema_decay=args.ema)
        if loop.eval_due():
            do_eval(loop.step)
    steps_done, t_train = loop.step, loop.train_seconds()
    args.steps, args.eval_every = loop.steps, loop.eval_every      # as run (the metadata's args)
    do_eval(steps_done)
    loop.close()
    best = loop.best

    ema.load_state_dict(best["state"])
    final = plugin.build(args.config)  # CPU copy in the released layout
    final.load_state_dict(best["state"])
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    plugin.save(final, args.out)
    meta = {
        "command": "python " + " ".join([os.path.relpath(__file__)] + (sys.argv[1:] if argv is None else list(argv))),
        "arch": "fastwam", "config": args.config, "config_fields": {k: (list(v) if isinstance(v, tuple) else v)
                                                                     for k, v in cfg.__dict__.items()},
        "args": vars(args), "seed": args.seed, "device": str(device), "threads": args.threads,
        "matmul_precision": matmul_precision,
        "torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine(),
        "steps": steps_done, "best_step": best["step"], "parameters": sum(p.numel() for p in model.parameters()),
        "data": {"train_seed_offset": TRAIN_OFFSET, "demos": demo_stats, "examples": sampler.sizes(),
                 "noise_stds": args.noise, "labels": args.labels,
                 "dagger": {"rounds": dagger, "episodes_per_task": args.dagger_episodes, "noise_stds": args.dagger_noise,
                            "seed_offset": args.dagger_offset, "before_training": args.dagger_before}},
        "final_losses": loop.final_losses(),
        "loss_history": loop.history[::max(1, len(loop.history) // 60)],
        "timing_s": {"demos": round(t_demos, 1), "train": round(t_train, 1),
                     "eval": round(loop.phases.get("eval", 0.0), 1), "dagger": round(loop.phases.get("dagger", 0.0), 1),
                     "total": round(time.time() - t_start, 1)},
        "validation": {"protocol_seed": VAL_PROTOCOL_SEED, "role": "val", "episodes_per_task": args.val_episodes,
                       "execute_steps": args.execute_steps, "history": evals, "best": best["val"]},
        "adapter": {"action_scale": W.ACTION_SCALE, "context_seed": W.CONTEXT_SEED, "space_to_depth": W.SPACE_TO_DEPTH},
    }
    if args.final_episodes:
        from qwc.evaluate import evaluate, format_table
        te = time.time()
        cuda_matmul_precision(device, "highest")    # the test in full fp32, comparable with the CPU's
        fp = plugin.load(args.out).to(device)
        res = [evaluate(fp, plugin, t, args.final_episodes, execute_steps=args.execute_steps,
                        progress=not args.no_progress, keep_outcomes=False) for t in ("push_short", "push_long")]
        print(format_table(res), flush=True)
        meta["test"] = {r["task"]: {k: r[k] for k in ("success_mean", "success_std", "success_per_seed",
                                                      "episodes_per_seed", "protocol_seeds", "final_dist_mean",
                                                      "steps_to_success_mean", "execute_steps")} for r in res}
        meta["test"]["command"] = (f"evaluate(plugin.load({args.out!r}), task, episodes={args.final_episodes}, "
                                   f"protocol_seeds=(42, 43, 44), execute_steps={args.execute_steps}) on {device}")
        meta["timing_s"]["final_eval"] = round(time.time() - te, 1)
    meta_path = args.meta or os.path.splitext(args.out)[0] + ".json"
    with open(meta_path, "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
    print(f"saved {args.out} ({os.path.getsize(args.out) / 1e6:.2f} MB, step {best['step']}, val {best['val']}); "
          f"train {t_train / 60:.1f} min; metadata {meta_path}")


if __name__ == "__main__":
    main()
