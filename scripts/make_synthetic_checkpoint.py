#!/usr/bin/env python
"""Write a synthetic checkpoint of a Fast-WAM or LingBot-VA config in its released layout: random bf16 weights with
planted activation structure, so the full-size path (loaders, memory check, compile) runs without the released weights.

  Fast-WAM    a torch.save ``.pt``: {"mot": state dict, "proprio_encoder": state dict, "step": 0,
              "torch_dtype": "bfloat16", "qwc_config": CONFIG}, exactly the keys ``FastWAMPlugin.load`` checks
  LingBot-VA  a diffusers folder ``OUT/transformer/``: config.json (+ qwc_config), shards
              diffusion_pytorch_model-0000i-of-0000N.safetensors of at most --shard-gib each and their index JSON

Weights: Linear / conv weights N(0, 1 / fan_in), biases N(0, 0.02^2), norm weights 1, modulation tables
N(0, 1 / dim), every tensor drawn from its own generator seeded by (--seed, its position in the state dict), so the
output is a deterministic function of (arch, config, seed, heavy options).

Planted structure (what calibration should find, as in released DiTs): in every block, --heavy-channels residual
channels (drawn per block from the seed) are scaled by --heavy-scale in each basis that the block's input Linears read:
the self-attention input (modulation / scale_shift_table row 1: the shift-scale of q, k, v), the FFN input (row 4) and
the cross-attention query input (norm3 / norm2 weight). So q, k, v share heavy input channels, as do the Linears of one
group; ``planted_channels`` returns them.

Memory: one tensor at a time. Fast-WAM tensors are written into file-backed scratch storages under OUT's folder
(torch.from_file, shared) that torch.save then streams into the zip: the anonymous memory is one tensor's fp32 draw,
the scratch pages are page cache (counted in RSS while mapped, reclaimable); the full Fast-WAM (6.0B parameters)
needs about 12 GB of disk for the .pt plus 12 GB of scratch while writing. LingBot-VA holds one shard
(--shard-gib) at a time. Never the model in fp32. Measured figures: docs/performance.md. --workers N draws N tensors
at once in threads (each from its own generator: the same bytes for any N; 2 N tensors alive at most).

Usage: python scripts/make_synthetic_checkpoint.py --arch fastwam --config mid --out /tmp/fastwam_mid.pt
       python scripts/make_synthetic_checkpoint.py --arch lingbot_va --config mid --out /tmp/lingbot_mid
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile

import torch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
try:
    import qwc.arch_plugins  # noqa: F401  (installed: pip install -e .)
except ImportError:          # a bare checkout
    import qwc
    qwc.__path__.append(ROOT)

from qwc.errors import QwcError  # noqa: E402
from qwc.plugins import registry  # noqa: E402

DTYPE = torch.bfloat16


def block_prefixes(arch: str, cfg) -> list[tuple[str, int]]:
    """(state-dict prefix of a block, its residual width)."""
    if arch == "fastwam":
        return [(f"mot.mixtures.{s}.blocks.{i}.", d) for s, d in (("video", cfg.video_dim), ("action", cfg.action_hidden))
                for i in range(cfg.num_layers)]
    return [(f"blocks.{i}.", cfg.num_heads * cfg.head_dim) for i in range(cfg.num_layers)]


def planted_channels(arch: str, cfg, seed: int, k: int) -> dict[str, list[int]]:
    """Block prefix -> its heavy residual channels (sorted)."""
    out = {}
    for n, (prefix, dim) in enumerate(block_prefixes(arch, cfg)):
        g = torch.Generator().manual_seed(seed * 7919 + n)
        out[prefix] = sorted(torch.randperm(dim, generator=g)[:k].tolist())
    return out


# where the heavy channels go, per arch: (suffix inside the block, how): "row1"/"row4" add to a modulation row,
# "weight" sets a norm weight
PLANT = {"fastwam": (("modulation", 1), ("modulation", 4), ("norm3.weight", None)),
         "lingbot_va": (("scale_shift_table", 1), ("scale_shift_table", 4), ("norm2.weight", None))}


def make_tensor(key: str, shape: tuple, index: int, seed: int, heavy: dict[str, list[int]], arch: str,
                scale: float) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed * 1_000_003 + index)
    leaf = key.rsplit(".", 1)[-1]
    if "norm" in key and leaf == "weight" and len(shape) == 1:
        t = torch.ones(shape)
    elif leaf == "bias" or ("norm" in key and leaf == "bias"):
        t = torch.randn(shape, generator=g) * 0.02
    elif leaf in ("modulation", "scale_shift_table"):
        t = torch.randn(shape, generator=g) / math.sqrt(shape[-1])
    else:
        fan_in = math.prod(shape[1:]) if len(shape) > 1 else shape[0]
        t = torch.randn(shape, generator=g) / math.sqrt(fan_in)
    for prefix, chans in heavy.items():
        if not key.startswith(prefix):
            continue
        rest = key[len(prefix):]
        for suffix, row in PLANT[arch]:
            if rest == suffix:
                if row is None:
                    t[chans] = scale
                else:
                    t[0, row, chans] += scale - 1.0      # (1 + scale) multiplies the normalised input
    return t.to(DTYPE)


def drawn(jobs: list[tuple], seed: int, heavy, arch: str, scale: float, workers: int):
    """(key, tensor) of every (key, shape, index) job in order, ``workers`` tensors drawn at once in threads (torch's
    RNG releases the GIL; each tensor has its own generator, so the values do not depend on ``workers``); at most
    2 x workers tensors are alive."""
    if workers <= 1:
        for key, shape, index in jobs:
            yield key, make_tensor(key, shape, index, seed, heavy, arch, scale)
        return
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(workers) as pool:
        window: deque = deque()
        for key, shape, index in jobs:
            window.append((key, pool.submit(make_tensor, key, shape, index, seed, heavy, arch, scale)))
            if len(window) >= 2 * workers:
                k, f = window.popleft()
                yield k, f.result()
        while window:
            k, f = window.popleft()
            yield k, f.result()


def write_fastwam(plugin, config: str, out: str, seed: int, heavy, scale: float, workers: int = 1) -> None:
    meta = plugin.build(config, device="meta")
    parts = {"mot": meta.mot.state_dict(), "proprio_encoder": meta.proprio_encoder.state_dict()}
    parent = os.path.dirname(os.path.abspath(out))
    scratch = tempfile.mkdtemp(prefix=".synthetic-", dir=parent)
    tmp_out = os.path.join(parent, f".{os.path.basename(out)}.tmp")
    try:
        jobs = [(f"{part}.{key}", tuple(ref.shape)) for part, state in parts.items() for key, ref in state.items()]
        ckpt = {part: {} for part in parts}
        for index, (full, t) in enumerate(drawn([(k, sh, i) for i, (k, sh) in enumerate(jobs)], seed, heavy,
                                                 "fastwam", scale, workers)):
            part, key = full.split(".", 1)
            backing = torch.from_file(os.path.join(scratch, f"{index}.bin"), shared=True, size=t.numel(),
                                      dtype=DTYPE).view(t.shape)
            backing.copy_(t)
            del t
            ckpt[part][key] = backing
        ckpt.update({"step": 0, "torch_dtype": "bfloat16", "qwc_config": config})
        torch.save(ckpt, tmp_out)
        del ckpt
        os.replace(tmp_out, out)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
        if os.path.exists(tmp_out):
            os.remove(tmp_out)


def write_lingbot(plugin, config: str, out: str, seed: int, heavy, scale: float, shard_bytes: int,
                  workers: int = 1) -> None:
    from safetensors.torch import save_file
    from qwc.arch_plugins.lingbot_va import checkpoint as ck
    meta = plugin.build(config, device="meta")
    state = meta.state_dict()
    groups, size = [[]], 0
    for key, ref in state.items():
        n = ref.numel() * DTYPE.itemsize
        if groups[-1] and size + n > shard_bytes:
            groups.append([])
            size = 0
        groups[-1].append(key)
        size += n
    tdir = os.path.join(out, "transformer")
    os.makedirs(tdir)
    conf = meta.cfg.diffusers_config()
    conf["qwc_config"] = config
    with open(os.path.join(tdir, "config.json"), "w") as f:
        json.dump(conf, f, indent=2, sort_keys=True)
    order = {k: i for i, k in enumerate(state)}
    weight_map, total = {}, 0
    for n, keys in enumerate(groups, 1):
        name = ck.SHARD.format(n, len(groups))
        shard = dict(drawn([(k, tuple(state[k].shape), order[k]) for k in keys], seed, heavy, "lingbot_va", scale,
                           workers))
        total += sum(t.numel() * t.element_size() for t in shard.values())
        save_file(shard, os.path.join(tdir, name), metadata={"format": "pt"})
        weight_map.update({k: name for k in keys})
        del shard
    with open(os.path.join(tdir, ck.INDEX), "w") as f:
        json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f, indent=2, sort_keys=True)


def make(arch: str, config: str, out: str, seed: int = 0, heavy_channels: int = 4, heavy_scale: float = 10.0,
         shard_gib: float = 2.0, threads: int = 1, workers: int = 1) -> dict[str, list[int]]:
    """Write the checkpoint; returns the planted channels (block prefix -> channels). Refuses an existing ``out``."""
    if os.path.exists(out):
        raise QwcError(f"{out} exists; refusing to overwrite it")
    if heavy_channels < 0 or heavy_scale <= 0 or shard_gib <= 0:
        raise QwcError("--heavy-channels must be >= 0, --heavy-scale and --shard-gib > 0")
    plugin = registry().arch(arch)
    cfg = plugin.get_config(config)
    heavy = planted_channels(arch, cfg, seed, heavy_channels)
    if threads < 1 or workers < 1:
        raise QwcError(f"--threads and --workers must be >= 1, got {threads} and {workers}")
    torch.set_num_threads(threads)     # the values do not depend on it: each tensor has its own CPU generator
    if arch == "fastwam":
        write_fastwam(plugin, config, out, seed, heavy, heavy_scale, workers)
    elif arch == "lingbot_va":
        tmp = out.rstrip("/") + ".tmp"
        if os.path.exists(tmp):
            raise QwcError(f"{tmp} exists (a failed earlier run?); remove it first")
        try:
            write_lingbot(plugin, config, tmp, seed, heavy, heavy_scale, int(shard_gib * 1024 ** 3), workers)
            os.replace(tmp, out)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    else:
        raise QwcError(f"no synthetic layout for arch {arch!r} (fastwam, lingbot_va)")
    return heavy


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arch", required=True, choices=["fastwam", "lingbot_va"])
    ap.add_argument("--config", required=True)
    ap.add_argument("--out", required=True, help="Fast-WAM: the .pt file; LingBot-VA: the folder (must not exist)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--heavy-channels", type=int, default=4, help="planted heavy residual channels per block")
    ap.add_argument("--heavy-scale", type=float, default=10.0, help="their gain over the other channels")
    ap.add_argument("--shard-gib", type=float, default=2.0, help="LingBot-VA: the largest shard")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for drawing the weights")
    ap.add_argument("--workers", type=int, default=1,
                    help="tensors drawn at once, in threads (the bytes written do not depend on it)")
    a = ap.parse_args(argv)
    try:
        heavy = make(a.arch, a.config, a.out, a.seed, a.heavy_channels, a.heavy_scale, a.shard_gib, a.threads,
                     a.workers)
    except QwcError as exc:
        print(f"make_synthetic_checkpoint: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {a.out}: {a.arch}/{a.config}, seed {a.seed}, {a.heavy_channels} heavy channels x{a.heavy_scale} "
          f"in {len(heavy)} blocks")
    return 0


if __name__ == "__main__":
    sys.exit(main())
