"""Per-mode weight copies: per-context outlier masks on a Linear that runs in several modes (LingBot-VA's shared
backbone) compile to one copy per mode, round-trip through the artifact, and run the copy of the executing mode."""
import dataclasses

import pytest
import torch

import qwc
from qwc import runtime
from qwc.errors import CapabilityError, PlanError, QwcError
from qwc.lowering import decode_layer, lower_layer
from qwc.pipeline import LayerWeights
from qwc.plan import LayerPlan

from helpers import compile_tiny, rel_err
from qwc.benchmark import calibration_for


def _fp_and_obs(tmp_path):
    from helpers import tiny_checkpoint
    from qwc.plugins import registry
    p = registry().arch("lingbot_va")
    fp = p.load(str(tiny_checkpoint(tmp_path, arch="lingbot_va")), "tiny")
    obs = p.trajectory_obs(calibration_for(p, fp, 1, 7)[0])
    return p, fp, obs


def _synthetic(recipe):
    """The recipe with the synthetic schedule (the tiny config has no closed-loop benchmark to replay on)."""
    from qwc.plugins import registry
    pipe = registry().recipe(recipe).pipeline
    return pipe.replace("schedule{method=replay}", "schedule{method=synthetic}")


@pytest.mark.parametrize("recipe", ["ablate-base", "ablate-group-paired-o"])
def test_per_context_masks_compile_on_the_shared_backbone(tmp_path, recipe):
    p, fp, obs = _fp_and_obs(tmp_path)
    art = compile_tiny(tmp_path, recipe, arch="lingbot_va", calib_size=3, pipeline=_synthetic(recipe))
    shared = [lp for lp in art.plan.layers.values() if len(lp.modes) > 1]
    assert shared and all(lp.mode_copies == lp.modes for lp in shared)
    lp = shared[0]
    ev = lp.evidence["outliers"]
    assert set(ev["channels_by_mode"]) == set(lp.modes)
    assert ev["channels"] == ev["channels_by_mode"][ev["primary_copy"]]
    # the masks differ between modes somewhere (else the copies would be pointless)
    assert any(len({tuple(v) for v in q.evidence["outliers"]["channels_by_mode"].values()}) > 1 for q in shared)
    assert all(set(q.evidence["gptq"]["copies"]) == set(q.modes) for q in shared)    # each copy GPTQ-fitted
    assert all(q.weight_method == "gptq" for q in shared)
    # the weight memory counts every copy
    screened = compile_tiny(tmp_path, "quantwams-synthetic", arch="lingbot_va", calib_size=3)
    assert art.plan.descriptors["weight_bytes_quantized"] > 1.5 * screened.plan.descriptors["weight_bytes_quantized"]
    # the artifact loads, each Linear runs the copy of its mode, and the policy stays close to FP
    q = qwc.load(art.path)
    mod = q.get_submodule(lp.fqn)
    assert type(mod).__name__ == "ModeCopies" and sorted(mod.copies) == sorted(lp.modes)
    ref = p.policy(fp, obs)
    assert rel_err(p.policy(q, obs), ref) <= 0.1
    x = torch.randn(5, lp.in_features, generator=torch.Generator().manual_seed(0))
    outs = {}
    for m in lp.modes:
        with runtime.step_context(m, lp.stream, 0):
            outs[m] = mod(x)
            assert torch.equal(outs[m], mod.copies[m](x))
    assert any(not torch.equal(outs[a], outs[b]) for a in lp.modes for b in lp.modes if a < b)
    with pytest.raises(QwcError, match="outside a step context"):
        mod(x)
    with runtime.step_context("no_such_mode", lp.stream, 0):
        with pytest.raises(QwcError, match="not for the executing mode 'no_such_mode'"):
            mod(x)


def test_copies_round_trip_and_refuse_what_they_cannot_carry(tmp_path):
    art = compile_tiny(tmp_path, "ablate-base", arch="lingbot_va", calib_size=3)
    tensors = art.tensors()
    lp = next(lp for lp in art.plan.layers.values() if lp.mode_copies)
    for m in lp.mode_copies:
        assert f"{lp.fqn}.copies.{m}.perm" in tensors and f"{lp.fqn}.copies.{m}.weight_outlier" in tensors
    assert f"{lp.fqn}.perm" not in tensors and f"{lp.fqn}.weight_packed" not in tensors
    dec = decode_layer(lp, tensors)
    perms = [dec["copies"][m]["perm"] for m in lp.mode_copies]
    assert all(sorted(p.tolist()) == list(range(lp.in_features)) for p in perms)
    # a missing copy tensor is named
    broken = {k: v for k, v in tensors.items() if k != f"{lp.fqn}.copies.{lp.mode_copies[1]}.perm"}
    with pytest.raises(qwc.errors.ArtifactError, match=f"copy of mode '{lp.mode_copies[1]}'.*perm"):
        decode_layer(lp, broken)
    # the plan's schema: copies need their modes, outliers, and no low-rank branch
    for bad, msg in ((dict(mode_copies=["nope", lp.modes[0]]), "must be two or more distinct modes"),
                     (dict(mode_copies=lp.modes[:1]), "must be two or more distinct modes"),
                     (dict(outlier_channels=0, permuted=False), "the layer has none"),
                     (dict(low_rank=1), "cannot combine")):
        plan = dataclasses.replace(art.plan, layers={**art.plan.layers, lp.fqn: dataclasses.replace(lp, **bad)})
        with pytest.raises(PlanError, match=msg):
            plan.validate()
    from qwc.plan import QuantPlan
    again = QuantPlan.from_json(art.plan.to_json())
    assert again.layers[lp.fqn].mode_copies == lp.mode_copies
    from qwc.backends.triton import TritonBackend
    with pytest.raises(CapabilityError, match="per-mode weight copies"):
        TritonBackend().check(art.plan)


def test_lowering_copies_needs_every_copy():
    lp = LayerPlan(fqn="l", stream="s", in_features=32, out_features=8, modes=["a", "b"], w_format="nvfp4",
                   a_format="nvfp4", outlier_channels=1, permuted=True, mode_copies=["a", "b"])
    w = torch.randn(8, 32)
    perm = torch.arange(32)
    lw = LayerWeights(w, None, perm=perm, copies={"a": LayerWeights(w, None, perm=perm)})
    with pytest.raises(qwc.errors.ArtifactError, match="copies for modes"):
        lower_layer(lp, lw)
    lw.copies["b"] = LayerWeights(w[:, list(range(31, -1, -1))], None, perm=perm.flip(0))
    dec = decode_layer(lp, lower_layer(lp, lw))
    assert torch.equal(dec["copies"]["b"]["perm"], perm.flip(0))
    assert torch.equal(dec["copies"]["b"]["outlier"], w[:, :1].to(torch.bfloat16).float())
