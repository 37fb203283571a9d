"""The released diffusers folder layout of the LingBot-VA transformer, with strict checks.

``<root>/transformer/config.json`` plus either ``diffusion_pytorch_model.safetensors`` or shards
``diffusion_pytorch_model-0000X-of-0000N.safetensors`` with ``diffusion_pytorch_model.safetensors.index.json``
(``{"metadata": {"total_size": ...}, "weight_map": {key: shard}}``); keys are the top-level names
(``blocks.{i}.attn1.to_q.weight``). ``load`` accepts the root or the transformer folder itself.

Loading never holds the model twice: the model is built on the meta device, every shard header is checked first
(missing / unexpected / mis-shaped / wrong-dtype keys through qwc.checkpoint, keys in two shards, keys not where the
index says, missing shards), then the memory-mapped shard tensors are assigned to the model one at a time, in their
stored dtype. A truncated or corrupt file is a CheckpointError naming it.
"""
from __future__ import annotations

import json
import os
import re


import torch

from qwc.checkpoint import check_state_dict
from qwc.errors import CheckpointError

SINGLE = "diffusion_pytorch_model.safetensors"
INDEX = "diffusion_pytorch_model.safetensors.index.json"
SHARD = "diffusion_pytorch_model-{:05d}-of-{:05d}.safetensors"
SHARD_RE = re.compile(r"diffusion_pytorch_model-(\d{5})-of-(\d{5})\.safetensors$")

# diffusers config.json field -> LingBotVAConfig field (architecture only; the deployment fields come from the config)
ARCH_FIELDS = {"num_attention_heads": "num_heads", "attention_head_dim": "head_dim", "num_layers": "num_layers",
               "ffn_dim": "ffn_dim", "text_dim": "text_dim", "freq_dim": "freq_dim", "in_channels": "in_channels",
               "out_channels": "out_channels", "action_dim": "action_dim", "patch_size": "patch", "eps": "eps"}
IGNORED_FIELDS = {"_class_name", "_diffusers_version", "_name_or_path", "rope_max_seq_len", "pos_embed_seq_len",
                  "attn_mode", "cross_attn_norm", "qwc_config"}

_ST_DTYPES = {"F32": torch.float32, "BF16": torch.bfloat16, "F16": torch.float16, "F64": torch.float64,
              "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
              "BOOL": torch.bool}


def transformer_dir(path: str) -> str:
    sub = os.path.join(path, "transformer")
    return sub if os.path.isdir(sub) else path


# --- save ----------------------------------------------------------------------------------------------------------

def save(model, folder: str, max_shard_bytes: int | None = None) -> str:
    """Write ``folder/transformer`` (single file, or shards of at most ``max_shard_bytes`` each + index)."""
    from safetensors.torch import save_file

    out = os.path.join(folder, "transformer")
    os.makedirs(out, exist_ok=True)
    conf = model.cfg.diffusers_config()
    if getattr(model, "qwc_config", None):
        conf["qwc_config"] = model.qwc_config
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(conf, f, indent=2, sort_keys=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    for name in os.listdir(out):  # a re-save must not leave stale shards behind
        if name == SINGLE or name == INDEX or SHARD_RE.match(name):
            os.remove(os.path.join(out, name))
    if max_shard_bytes is None:
        save_file(state, os.path.join(out, SINGLE), metadata={"format": "pt"})
        return out
    shards: list[dict[str, torch.Tensor]] = [{}]
    size = 0
    for k, v in state.items():
        nbytes = v.numel() * v.element_size()
        if shards[-1] and size + nbytes > max_shard_bytes:
            shards.append({})
            size = 0
        shards[-1][k] = v
        size += nbytes
    n = len(shards)
    weight_map = {}
    for i, part in enumerate(shards, 1):
        name = SHARD.format(i, n)
        save_file(part, os.path.join(out, name), metadata={"format": "pt"})
        weight_map.update({k: name for k in part})
    total = sum(v.numel() * v.element_size() for v in state.values())
    with open(os.path.join(out, INDEX), "w") as f:
        json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f, indent=2, sort_keys=True)
    return out


# --- config --------------------------------------------------------------------------------------------------------

def read_config(tdir: str) -> dict:
    p = os.path.join(tdir, "config.json")
    if not os.path.isfile(p):
        raise CheckpointError(f"LingBot-VA checkpoint {tdir}: no config.json")
    _confined(tdir, "config.json", "the config")
    try:
        with open(p) as f:
            conf = json.load(f)
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"LingBot-VA checkpoint {p}: cannot be parsed: {exc}") from None
    if not isinstance(conf, dict):
        raise CheckpointError(f"LingBot-VA checkpoint {p}: expected a JSON object")
    return conf


def _arch_mismatch(conf: dict, cfg) -> list[str]:
    out = []
    for jk, ck in ARCH_FIELDS.items():
        if jk not in conf:
            out.append(f"{jk} missing")
            continue
        want = getattr(cfg, ck)
        got = tuple(conf[jk]) if ck == "patch" and isinstance(conf[jk], list) else conf[jk]
        if got != want:
            out.append(f"{jk}={conf[jk]!r} (config wants {list(want) if ck == 'patch' else want!r})")
    return out


def resolve_config(conf: dict, configs: dict, config: str | None, where: str) -> str:
    unknown = sorted(set(conf) - set(ARCH_FIELDS) - IGNORED_FIELDS)
    if unknown:
        raise CheckpointError(f"{where}: config.json has unknown fields {unknown}")
    if conf.get("_class_name", "WanTransformer3DModel") != "WanTransformer3DModel":
        raise CheckpointError(f"{where}: config.json _class_name is {conf['_class_name']!r}, expected "
                              f"'WanTransformer3DModel'")
    if conf.get("cross_attn_norm", True) is not True:
        raise CheckpointError(f"{where}: config.json cross_attn_norm={conf['cross_attn_norm']!r}; LingBot-VA needs True")
    if config is None:
        named = conf.get("qwc_config")
        candidates = [named] if named in configs else list(configs)
        for name in candidates:
            if not _arch_mismatch(conf, configs[name]):
                return name
        raise CheckpointError(f"{where}: config.json matches none of the configs {sorted(configs)}: "
                              + "; ".join(f"{n}: {', '.join(_arch_mismatch(conf, configs[n]))}" for n in sorted(configs)))
    if config not in configs:
        raise CheckpointError(f"{where}: unknown config {config!r} (known: {', '.join(sorted(configs))})")
    bad = _arch_mismatch(conf, configs[config])
    if bad:
        raise CheckpointError(f"{where}: config.json does not match the requested config {config!r}: {', '.join(bad)}")
    return config


# --- load ----------------------------------------------------------------------------------------------------------

def _open(path: str):
    from safetensors import safe_open
    try:
        return safe_open(path, framework="pt", device="cpu")
    except Exception as exc:  # SafetensorError, OSError, ...: a truncated / corrupt header
        raise CheckpointError(f"LingBot-VA shard {path} cannot be read (truncated or corrupt?): "
                              f"{type(exc).__name__}: {exc}") from None


def _header(path: str) -> dict[str, torch.Tensor]:
    """key -> meta tensor of the stored shape and dtype, read from the header only."""
    f = _open(path)
    out = {}
    try:
        for k in f.keys():
            sl = f.get_slice(k)
            dt = _ST_DTYPES.get(sl.get_dtype())
            if dt is None:
                raise CheckpointError(f"LingBot-VA shard {path}: tensor {k} has unsupported dtype {sl.get_dtype()}")
            out[k] = torch.empty(tuple(sl.get_shape()), dtype=dt, device="meta")
    except CheckpointError:
        raise
    except Exception as exc:
        raise CheckpointError(f"LingBot-VA shard {path} cannot be read (truncated or corrupt?): "
                              f"{type(exc).__name__}: {exc}") from None
    return out  # safe_open already refused a file whose data section does not cover the header's offsets


def _confined(tdir: str, name: str, what: str) -> str:
    """``tdir/name`` for a file the checkpoint names, refused unless it stays in the folder: a bare file name (no
    directory part, no ``..``, not absolute) whose real path, symlinks resolved, is still inside ``tdir``. Everything
    read is then covered by the checkpoint digest the manifest records (qwc.compiler._checkpoint_sha)."""
    if not name or os.path.basename(name) != name or name in (".", "..") or os.path.isabs(name) or "\\" in name:
        raise CheckpointError(f"LingBot-VA checkpoint {tdir}: {what} {name!r} is not a file name inside the folder "
                              f"(a path that leaves the checkpoint is refused)")
    path = os.path.join(tdir, name)
    if os.path.islink(path) and os.path.dirname(os.path.realpath(path)) != os.path.realpath(tdir):
        raise CheckpointError(f"LingBot-VA checkpoint {tdir}: {what} {name!r} is a symlink to "
                              f"{os.path.realpath(path)}, outside the folder (refused: copy the file in)")
    return path


def _shard_files(tdir: str) -> tuple[list[str], dict[str, str] | None]:
    idx_path = os.path.join(tdir, INDEX)
    if os.path.isfile(idx_path):
        _confined(tdir, INDEX, "the shard index")
        try:
            with open(idx_path) as f:
                index = json.load(f)
        except (OSError, ValueError) as exc:
            raise CheckpointError(f"LingBot-VA index {idx_path} cannot be parsed: {exc}") from None
        wm = index.get("weight_map") if isinstance(index, dict) else None
        if not isinstance(wm, dict) or not all(isinstance(v, str) for v in wm.values()):
            raise CheckpointError(f"LingBot-VA index {idx_path}: no weight_map of key -> shard file")
        files = sorted(set(wm.values()))
        for k, shard in sorted(wm.items()):
            _confined(tdir, shard, f"the index entry {k!r} ->")
        missing = [s for s in files if not os.path.isfile(os.path.join(tdir, s))]
        if missing:
            raise CheckpointError(f"LingBot-VA checkpoint {tdir}: shard(s) listed in the index are missing: "
                                  f"{', '.join(missing)}")
        return files, wm
    if os.path.isfile(os.path.join(tdir, SINGLE)):
        _confined(tdir, SINGLE, "the weights file")
        return [SINGLE], None
    raise CheckpointError(f"LingBot-VA checkpoint {tdir}: neither {SINGLE} nor {INDEX}")


def load(path: str, config: str | None = None, *, plugin, dtype: torch.dtype | None = None, device="cpu"):
    """Load ``path`` (root or transformer folder) into a model of ``config`` (default: the one config.json matches; a
    checkpoint saved by qwc names it in config.json's ``qwc_config``) built on the meta device. On the CPU the
    memory-mapped shard tensors become the model's parameters (copy-on-write: nothing is initialised or copied);
    the stored dtype is kept (the release is bf16) unless ``dtype`` is given; another ``device`` gets a copy per
    tensor. Strict: every mismatch is a CheckpointError naming the key or file. ``plugin``: the LingBotVAPlugin
    whose configs and meta-device build it uses (the plugin passes itself: this module imports no plugin)."""
    tdir = transformer_dir(path)
    where = f"LingBot-VA checkpoint {tdir}"
    if not os.path.isdir(tdir):
        raise CheckpointError(f"{where}: not a directory")
    config = resolve_config(read_config(tdir), plugin.configs, config, where)
    files, wm = _shard_files(tdir)

    # 1. headers: where every key lives, checked against the index and the model before any data is read
    located: dict[str, str] = {}
    got: dict[str, torch.Tensor] = {}
    for name in files:
        for k, t in _header(os.path.join(tdir, name)).items():
            if k in located:
                raise CheckpointError(f"{where}: key {k} is stored in two shards: {located[k]} and {name}")
            if wm is not None and wm.get(k) != name:
                said = f"the index says {wm[k]}" if k in wm else "the index does not list it"
                raise CheckpointError(f"{where}: key {k} is in shard {name} but {said}")
            located[k] = name
            got[k] = t
    if wm is not None:
        absent = sorted(k for k in wm if k not in located)
        if absent:
            raise CheckpointError(f"{where}: keys listed in the index are not in their shards: "
                                  + ", ".join(f"{k} (index: {wm[k]})" for k in absent[:10]))

    model = plugin.build(config, device="meta")
    expected = model.state_dict()
    check_state_dict(expected, got, f"{where} (config {config!r})")

    # 2. data, shard by shard, one tensor at a time: memory-mapped (copy-on-write) tensors become the model's own
    state = {}
    for name in files:
        fpath = os.path.join(tdir, name)
        f = _open(fpath)
        for k in [k for k, s in located.items() if s == name]:
            try:
                t = f.get_tensor(k)
            except Exception as exc:
                raise CheckpointError(f"LingBot-VA shard {fpath} cannot be read at tensor {k} (truncated or "
                                      f"corrupt?): {type(exc).__name__}: {exc}") from None
            if not torch.isfinite(t).all():
                raise CheckpointError(f"{where}: tensor {k} (shard {name}) holds NaN or Inf")
            want = dtype if dtype is not None and t.is_floating_point() else t.dtype
            if want != t.dtype or torch.device(device).type != "cpu":
                t = t.to(device=device, dtype=want)      # a copy, one tensor at a time
            state[k] = t
    model.load_state_dict(state, strict=True, assign=True)
    model.init_buffers(device)
    model.qwc_config = config
    return model.eval()
