"""Catalogue, checkpoints: every bad checkpoint is refused by `qwc compile` with exit 2 and a one-line error naming the
file / key, and no output directory (or temporary sibling) is left behind.

Fast-WAM checkpoints are torch.save zip archives (loaded with weights_only=True, record CRC-32s verified); LingBot-VA
checkpoints are diffusers folders (one safetensors file, or shards with an index)."""
from __future__ import annotations

import json
import pathlib
import struct

import pytest
import torch
from safetensors.torch import load_file, save_file

from helpers import tiny_checkpoint
from reliability_util import FAST, assert_fails, assert_no_partial

from qwc.arch_plugins.lingbot_va import checkpoint as LB
from qwc.plugins import registry

KEY = "mixtures.video.blocks.0.ffn.0.weight"


@pytest.fixture(scope="module")
def fw(tmp_path_factory):
    """(path of a good tiny Fast-WAM checkpoint, its loaded dict)."""
    tmp = tmp_path_factory.mktemp("fw")
    path = tiny_checkpoint(tmp)
    return path, torch.load(path, weights_only=True)


def _compile_fails(capsys, tmp_path, ckpt, *needles, arch="fastwam"):
    out = tmp_path / "out"
    assert_fails(capsys, ["compile", "--arch", arch, "--config", "tiny", "--checkpoint", ckpt, "--out", out,
                          "--calib-size", "2", *FAST], str(ckpt), *needles)
    assert_no_partial(out)


# ------------------------------------------------------------------------------------------------ Fast-WAM (.pt)

def test_fastwam_truncated(fw, tmp_path, capsys):
    raw = fw[0].read_bytes()
    bad = tmp_path / "trunc.pt"
    bad.write_bytes(raw[: len(raw) // 2])
    _compile_fails(capsys, tmp_path, bad, "corrupt")


def test_fastwam_flipped_byte_in_tensor_data(fw, tmp_path, capsys):
    """torch.load never checks the zip records' CRC-32s; the loader does, so a flipped weight byte is an error
    instead of silently different weights."""
    raw = bytearray(fw[0].read_bytes())
    raw[len(raw) // 2] ^= 0x10
    bad = tmp_path / "flip.pt"
    bad.write_bytes(bytes(raw))
    _compile_fails(capsys, tmp_path, bad, "does not match its CRC-32")


def _doctored(fw, tmp_path, edit) -> pathlib.Path:
    ck = {k: (dict(v) if isinstance(v, dict) else v) for k, v in fw[1].items()}
    edit(ck["mot"])
    path = tmp_path / "doctored.pt"
    torch.save(ck, path)
    return path


@pytest.mark.parametrize("case, edit, needle", [
    ("missing", lambda sd: sd.pop(KEY), f"missing keys (1): {KEY}"),
    ("unexpected", lambda sd: sd.__setitem__("mixtures.video.blocks.0.ffn.9.weight", torch.zeros(2)),
     "unexpected keys (1): mixtures.video.blocks.0.ffn.9.weight"),
    ("mis-shaped", lambda sd: sd.__setitem__(KEY, sd[KEY][:, :-1].clone()), f"{KEY}: shape (256, 127), expected"),
    ("wrong-dtype", lambda sd: sd.__setitem__(KEY, sd[KEY].to(torch.int64)), f"{KEY}: dtype torch.int64"),
    ("nan", lambda sd: sd[KEY].view(-1).__setitem__(7, float("nan")), f"tensor {KEY} holds NaN or Inf"),
])
def test_fastwam_bad_keys(fw, tmp_path, capsys, case, edit, needle):
    _compile_fails(capsys, tmp_path, _doctored(fw, tmp_path, edit), needle)


class _RunsCode:
    """Unpickling this object runs code (here: it creates a sentinel file)."""

    def __init__(self, sentinel):
        self.sentinel = str(sentinel)

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.sentinel),))


def test_fastwam_pickle_needing_code_is_refused_and_never_runs(fw, tmp_path, capsys):
    sentinel = tmp_path / "pwned"
    ck = dict(fw[1], mot=dict(fw[1]["mot"]))
    ck["mot"]["extra"] = _RunsCode(sentinel)
    bad = tmp_path / "evil.pt"
    torch.save(ck, bad)
    _compile_fails(capsys, tmp_path, bad, "refused by weights_only loading (it needs arbitrary code")
    assert not sentinel.exists()
    torch.load(bad, weights_only=False)  # the payload is real: a full unpickle runs it
    assert sentinel.exists()


def test_fastwam_not_a_dict_and_missing_file(fw, tmp_path, capsys):
    lst = tmp_path / "list.pt"
    torch.save([1, 2], lst)
    _compile_fails(capsys, tmp_path, lst, "expected a dict with 'mot' and 'proprio_encoder', got list")
    _compile_fails(capsys, tmp_path, tmp_path / "nope.pt", "No such file")


# ------------------------------------------------------------------------------------ LingBot-VA (safetensors)

@pytest.fixture(scope="module")
def lb(tmp_path_factory):
    """(single-file folder, sharded folder) of a seeded tiny LingBot-VA."""
    tmp = tmp_path_factory.mktemp("lb")
    p = registry().arch("lingbot_va")
    m = p.build("tiny", seed=0)
    single, sharded = tmp / "single", tmp / "sharded"
    LB.save(m, str(single))
    LB.save(m, str(sharded), max_shard_bytes=400_000)
    assert len(list((sharded / "transformer").glob("*-of-*.safetensors"))) >= 2
    return single, sharded


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_lingbot_truncated_safetensors(lb, tmp_path, capsys):
    d = _copy(lb[0], tmp_path / "ck")
    f = d / "transformer" / LB.SINGLE
    raw = f.read_bytes()
    f.write_bytes(raw[: len(raw) * 2 // 3])
    _compile_fails(capsys, tmp_path, d, f"{LB.SINGLE} cannot be read (truncated or corrupt?)", arch="lingbot_va")


def test_lingbot_corrupt_header(lb, tmp_path, capsys):
    d = _copy(lb[0], tmp_path / "ck")
    f = d / "transformer" / LB.SINGLE
    raw = bytearray(f.read_bytes())
    n = struct.unpack("<Q", raw[:8])[0]
    raw[8 + n // 2: 8 + n // 2 + 6] = b"\x00{]}\xff\""
    f.write_bytes(bytes(raw))
    _compile_fails(capsys, tmp_path, d, f"{LB.SINGLE} cannot be read (truncated or corrupt?)", arch="lingbot_va")


def _shards(d):
    t = d / "transformer"
    index = json.loads((t / LB.INDEX).read_text())
    return t, index, sorted(set(index["weight_map"].values()))


def test_lingbot_index_missing_shard(lb, tmp_path, capsys):
    d = _copy(lb[1], tmp_path / "ck")
    t, _, shards = _shards(d)
    (t / shards[-1]).unlink()
    _compile_fails(capsys, tmp_path, d, f"shard(s) listed in the index are missing: {shards[-1]}", arch="lingbot_va")


def test_lingbot_key_in_two_shards(lb, tmp_path, capsys):
    d = _copy(lb[1], tmp_path / "ck")
    t, index, shards = _shards(d)
    first = load_file(str(t / shards[0]))
    key = sorted(first)[0]
    second = load_file(str(t / shards[1]))
    second[key] = first[key]
    save_file(second, str(t / shards[1]))
    _compile_fails(capsys, tmp_path, d, f"key {key} is stored in two shards: {shards[0]} and {shards[1]}",
                   arch="lingbot_va")


@pytest.mark.parametrize("case", ["missing", "unexpected", "mis-shaped", "wrong-dtype"])
def test_lingbot_bad_keys(lb, tmp_path, capsys, case):
    d = _copy(lb[0], tmp_path / "ck")
    f = d / "transformer" / LB.SINGLE
    sd = load_file(str(f))
    key = "blocks.0.attn1.to_q.weight"
    if case == "missing":
        sd.pop(key)
        needle = f"missing keys (1): {key}"
    elif case == "unexpected":
        sd["blocks.0.attn1.to_z.weight"] = torch.zeros(3)
        needle = "unexpected keys (1): blocks.0.attn1.to_z.weight"
    elif case == "mis-shaped":
        sd[key] = sd[key][:-1].clone()
        needle = f"{key}: shape"
    else:
        sd[key] = sd[key].to(torch.int32)
        needle = f"{key}: dtype torch.int32"
    save_file(sd, str(f))
    _compile_fails(capsys, tmp_path, d, needle, arch="lingbot_va")
