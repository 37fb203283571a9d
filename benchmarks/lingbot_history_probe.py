#!/usr/bin/env python
"""Does a push2d LingBot-VA read the scene, or copy its action history? (the "copycat" failure of imitation policies)

    python benchmarks/lingbot_history_probe.py [MODEL_DIR] [--trajectories 32] [--protocol-seed 42] [--closed-loop 16]

Teacher-forced along clean expert demos of D_val seeds (the open-loop chunk error of ``qwc eval``), split by chunk:
chunk 0 is sampled from the first observation alone (its action condition is the zero frame), every later chunk also
sees the executed actions committed to the persistent cache. Prints, per task, the relative MSE (over the expert
actions' variance) of chunk 0 and of the later chunks, beside the copy baseline: every action of a later chunk
predicted as the last action executed before it. A policy that reads the scene beats the copy baseline and is not far
worse on chunk 0; one that copies its history sits at the baseline on later chunks and fails chunk 0 (above 1.0 =
worse than standing still), and in closed loop it repeats its own mistakes. The same split is measured with two
other video streams: "true", the chunk's true keyframes in place of the imagined ones (``Rollout.infer_chunk(video=...)``;
the action stream then reads its own chunk's clean video, as in training), and "other episode", every frame the model
sees (first observation, keyframes, committed keyframes) taken from another demo of the batch while the committed
actions and the labels stay this demo's. A model that reads the scene gets worse with another episode's frames; one
whose errors do not move ignores the scene. With ``--closed-loop N`` it also runs the
released loop on the first N D_test push_short episodes and prints, at every chunk, the mean cosine between the
model's first executed action and the scripted expert's action from the same state, and the mean agent-puck distance.
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402


VIDEO_STREAMS = ("imagined", "true", "other episode")


def probe(plugin, model, task: str, protocol_seed: int, trajectories: int, noise_seed: int = 42,
          video_stream: str = "imagined") -> dict:
    from qwc.benchmark_plugins.push2d import lingbot_adapter as L
    from qwc.benchmark_plugins.push2d import fastwam_adapter as W
    from qwc.benchmark_plugins.push2d import data_roles
    geo = L.geometry(model)
    data = L.collect_sequences(task, data_roles(protocol_seed, n_val=trajectories).val, 0.0, geo)
    lengths = np.asarray(data["length"])
    n_chunks = max(geo.chunks_for(int(x)) for x in lengths)
    ep = [L._episode_tensors(data, i, geo, n_chunks) for i in range(len(lengths))]
    video, acts = torch.stack([v for v, _ in ep]), torch.stack([a for _, a in ep])
    if video_stream not in VIDEO_STREAMS:
        raise ValueError(f"video_stream must be one of {VIDEO_STREAMS}, got {video_stream!r}")
    seen = video.roll(1, 0) if video_stream == "other episode" else video     # the frames the model is shown
    ctx = W.contexts_for(np.full(len(lengths), data["task_id"]), model.cfg)
    roll = plugin.start_rollout(model, {"latent": seen[:, :, :1], "context": ctx}, seed=noise_seed)
    F, A = geo.frame_chunk, geo.actions
    sq = {"chunk0": [], "later": [], "copy": []}
    ref = []
    with torch.no_grad():
        for c in range(n_chunks):
            a, _ = roll.infer_chunk(model, video=None if video_stream == "imagined" else seen[:, :, c * F:(c + 1) * F])
            k = A - geo.executed(c)
            inside = torch.from_numpy(geo.call_time(c) + geo.executed(c) <= lengths)
            if inside.any():
                pred, want = a[inside, k:], acts[inside, c * A + k:(c + 1) * A]
                sq["chunk0" if c == 0 else "later"].append(((pred - want) ** 2).sum(-1).reshape(-1))
                if c > 0:
                    sq["copy"].append(((acts[inside, c * A - 1:c * A] - want) ** 2).sum(-1).reshape(-1))
                ref.append(want.reshape(-1, 2))
            roll.commit(model, seen[:, :, c * F:(c + 1) * F], acts[:, c * A:(c + 1) * A])
    ref = torch.cat(ref)
    var = float(((ref - ref.mean(0)) ** 2).sum(-1).mean())
    return {k: float(torch.cat(v).mean()) / var for k, v in sq.items()}


def closed_loop_agreement(plugin, model, protocol_seed: int, episodes: int) -> list:
    """Per chunk call of a push_short closed loop: (t, mean cosine(model's first action, expert action), mean
    agent-puck distance)."""
    from qwc.benchmark_plugins.push2d import lingbot_adapter as L
    from qwc.benchmark_plugins import push2d as P2
    policy = L.ClosedLoopPolicy(plugin, model)
    rows = []

    def logged(obs):
        a = policy(obs)
        st = obs["state"]
        e = P2.expert_action(st)
        cos = (a[:, 0] * e).sum(-1) / (np.linalg.norm(a[:, 0], axis=-1) * np.linalg.norm(e, axis=-1) + 1e-9)
        rows.append((int(obs["t"][0]), float(cos.mean()), float(np.linalg.norm(st.agent - st.pucks[:, 0], axis=1).mean())))
        return a

    P2.rollout(logged, "push_short", P2.data_roles(protocol_seed).test[:episodes], privileged=True, progress=False,
               **L.rollout_kwargs(model))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", nargs="?", default=None, help="a LingBot-VA folder (default: the bundled push2d one)")
    ap.add_argument("--trajectories", type=int, default=32)
    ap.add_argument("--protocol-seed", type=int, default=42)
    ap.add_argument("--closed-loop", type=int, default=0, metavar="N", help="also N closed-loop push_short episodes")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from qwc.plugins import registry
    plugin = registry().arch("lingbot_va")
    path = a.model or registry().benchmark("push2d").bundled_checkpoint("lingbot_va", "push2d")
    if not path:
        ap.error("no bundled push2d LingBot-VA; pass a model folder")
    model = plugin.load(path).eval()       # the config its config.json names (push2d or push2d_p2)
    print(f"{path}: {a.trajectories} clean D_val demos of protocol seed {a.protocol_seed}, relative MSE vs the expert")
    print(f"{'task':<12}{'video':<15}{'chunk 0':>10}{'later chunks':>15}{'copy baseline':>16}")
    for task in ("push_short", "push_long"):
        for vs in VIDEO_STREAMS:
            r = probe(plugin, model, task, a.protocol_seed, a.trajectories, video_stream=vs)
            print(f"{task:<12}{vs:<15}{r['chunk0']:>10.3f}{r['later']:>15.3f}{r['copy']:>16.3f}")
    if a.closed_loop:
        print(f"closed loop, push_short, {a.closed_loop} D_test episodes: per chunk call")
        print(f"{'step':>6}{'cos(first action, expert)':>28}{'agent-puck dist':>18}")
        for t, c, d in closed_loop_agreement(plugin, model, a.protocol_seed, a.closed_loop):
            print(f"{t:>6}{c:>28.2f}{d:>18.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
