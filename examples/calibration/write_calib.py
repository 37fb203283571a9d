"""Write a qwc calibration set from your own recorded episodes, with numpy and safetensors only (no qwc import): the
format of docs/calibration.md, for the bundled tiny Fast-WAM (`qwc calib schema --arch fastwam --config tiny`).

    python examples/calibration/write_calib.py --out my-calib --episodes 8
    qwc calib check my-calib --arch fastwam --config tiny
    qwc compile --calib my-calib --recipe rtn-w4a4 --out my-artifact

Replace ``my_episodes`` with a reader of your own recordings: each episode gives, at P observation points, the video
latents the model sees (its VAE's latents of the frames), the action chunk executed from there, the robot's
proprioception and the language instruction's embedding (the text encoder's output). This one makes seeded
stand-ins of the right shapes."""
from __future__ import annotations

import argparse
import hashlib
import json
import os

import numpy as np
from safetensors.numpy import save

# fastwam/tiny, as `qwc calib schema --arch fastwam --config tiny` lists it ("P": points per episode, your choice)
FIELDS = {
    "video":   {"dtype": "float32", "shape": ["P", 48, 3, 16, 16]},   # latent channels, frames, height, width
    "actions": {"dtype": "float32", "shape": ["P", 16, 2]},           # chunk of 16 actions, 2 action dims
    "context": {"dtype": "float32", "shape": ["P", 8, 64]},           # 8 text tokens of the instruction, width 64
    "proprio": {"dtype": "float32", "shape": ["P", 4]},               # proprioceptive state
}


def my_episodes(n: int, points: int, seed: int = 0):
    """Stand-ins for your recordings: (episode id, {field: float32 array}) for n episodes."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        yield i, {
            "video": rng.standard_normal((points, 48, 3, 16, 16), dtype=np.float32),
            "actions": np.clip(rng.standard_normal((points, 16, 2), dtype=np.float32), -3, 3),
            "context": rng.standard_normal((points, 8, 64), dtype=np.float32),
            "proprio": rng.standard_normal((points, 4), dtype=np.float32),
        }


def write_set(out: str, episodes, arch: str = "fastwam", config: str = "tiny", fields=FIELDS, per_file: int = 1):
    """One safetensors file per ``per_file`` episodes, tensors named "<id>/<field>", then calibration.json with
    every file's sha256. ``out`` must not exist yet."""
    os.makedirs(out)
    files, entries, shard, current = {}, [], {}, []

    def flush():
        name = f"episode-{current[0]:05d}.safetensors" if per_file == 1 else f"shard-{len(files):05d}.safetensors"
        data = save(shard)
        with open(os.path.join(out, name), "wb") as f:
            f.write(data)
        files[name] = hashlib.sha256(data).hexdigest()
        entries.extend({"id": i, "file": name} for i in current)
        shard.clear()
        current.clear()

    for i, arrays in episodes:
        for k, a in arrays.items():
            shard[f"{i}/{k}"] = np.ascontiguousarray(a)
        current.append(i)
        if len(current) == per_file:
            flush()
    if current:
        flush()
    header = {"format": "qwc-calibration", "version": 1, "arch": arch, "config": config, "fields": fields,
              "num_episodes": len(entries), "files": files, "episodes": entries}
    with open(os.path.join(out, "calibration.json"), "w") as f:
        json.dump(header, f, indent=1)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--points", type=int, default=2, help="observation points per episode (P)")
    ap.add_argument("--per-file", type=int, default=1, help="episodes per safetensors file")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    write_set(a.out, my_episodes(a.episodes, a.points, a.seed), per_file=a.per_file)
    print(f"wrote {a.out}: {a.episodes} episodes")


if __name__ == "__main__":
    main()
