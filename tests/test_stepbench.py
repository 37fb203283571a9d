"""`qwc bench` on the CPU (emulator, tiny configs, few reps), the control-step hook, the CUDA refusals, and the Triton
backend's load holding only what the artifact stores."""
import json

import pytest
import torch
from torch import nn

from qwc import runtime
from qwc.cli import main
from qwc.plugins import registry
from qwc.stepbench import ControlStep


@pytest.fixture(scope="module")
def tiny_artifact(tmp_path_factory):
    import qwc
    out = tmp_path_factory.mktemp("bench") / "tiny"
    return qwc.compile(arch="fastwam", config="tiny", recipe="rtn-w4a4", out=out, progress=False, calib_size=2)


def test_bench_cli_on_cpu(tiny_artifact, tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", str(tiny_artifact.path), "--device", "cpu", "--backend", "emulator", "--warmup", "1",
                 "--reps", "2", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    r = json.loads(out.read_text())
    assert r["device"] == "cpu" and r["backend"] == "emulator" and r["dtype"] == "fp32"
    assert r["control_step"] == {"calls": 11, "by_mode": {"video_prefill": 1, "action_denoise": 10}}
    for name in ("qwc", "bf16"):
        m = r["methods"][name]
        assert m["available"] and m["best"] == "eager" and m["step_s"] > 0
        assert m["cuda_graphs"] == "n/a on the CPU" and "peak_bytes" not in m      # no GPU memory figures on CPU
        modes = m["paths"]["eager"]["by_mode"]
        assert modes["action_denoise"]["calls"] == 10
        assert sum(e["total_s"] for e in modes.values()) <= m["paths"]["eager"]["step_s_max"] * 1.01
    assert r["methods"]["bf16"]["speedup_vs_bf16"] == 1.0
    assert r["methods"]["fp8_rowwise"] == {"available": False, "reason": "n/a (needs CUDA sm_89+)"}
    assert "CPU figures" in table and "fp8_rowwise  n/a (needs CUDA sm_89+)" in table


def test_control_step_calls_follow_the_samplers():
    fw = registry().arch("fastwam")
    m = fw.build("tiny")
    calls = fw.control_step_calls(m)
    assert [(c.mode, c.stream, c.step) for c in calls] == \
        [("video_prefill", "video", 0)] + [("action_denoise", "action", i) for i in range(10)]
    lb = registry().arch("lingbot_va")
    m = lb.build("tiny")
    cfg = m.cfg
    calls = lb.control_step_calls(m, batch=1)
    assert [(c.mode, c.stream, c.step) for c in calls] == \
        [("video_denoise", "video", i) for i in range(cfg.video_steps + 1)] + \
        [("action_denoise", "action", i) for i in range(cfg.action_steps + 1)] + [("commit", "video", cfg.video_steps)]
    assert cfg.use_cfg and calls[0].args[0].shape[0] == 2          # classifier-free guidance: batch 2B
    # every call runs inside its own step context (a quantized model's schedule switches formats on it)
    seen = []
    real = m.action_denoise
    m.action_denoise = lambda *a: seen.append(runtime.current()) or real(*a)
    step = ControlStep(m, calls, torch.device("cpu"), autocast=False)
    for i in range(len(calls)):
        step.run(i)
    assert [(c.mode, c.stream, c.step) for c in seen] == [("action_denoise", "action", i)
                                                           for i in range(cfg.action_steps + 1)]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal without CUDA")
def test_cuda_refused_without_cuda(tiny_artifact, capsys):
    assert main(["bench", str(tiny_artifact.path), "--device", "cuda"]) == 2
    assert "sees no CUDA device" in capsys.readouterr().err
    assert main(["eval", str(tiny_artifact.path), "--device", "cuda", "--backend", "triton", "--episodes", "1",
                 "--task", "push_short", "--quiet"]) == 2
    assert "sees no CUDA device" in capsys.readouterr().err


def test_triton_load_allocates_no_fp_weight(tiny_artifact, monkeypatch):
    """The Triton backend builds the model with meta parameters: no Linear initialises a real weight, and what the
    loaded model holds is the artifact's stored tensors (packed codes, scales, outliers, bias, the rest)."""
    from qwc.backends.triton import TritonBackend, TritonLinear
    inits = []
    real = nn.Linear.reset_parameters
    monkeypatch.setattr(nn.Linear, "reset_parameters", lambda self: inits.append(self.weight.device.type) or real(self))
    from qwc.backends.triton import kernels
    dev = "cpu" if kernels.INTERPRET else "cuda"        # the interpreter runs on the CPU, the kernels on CUDA only
    model = TritonBackend().load(tiny_artifact, device=dev)
    assert inits and set(inits) == {"meta"}
    tensors = list(model.parameters()) + list(model.buffers())
    assert all(t.device.type == dev for t in tensors)
    planned = tiny_artifact.plan.layers
    assert sum(isinstance(model.get_submodule(f), TritonLinear) for f in planned) == len(planned)
    for f, lp in planned.items():
        assert lp.w_format == "nvfp4" and model.get_submodule(f).weight_dense is None
    stored = sum(t.numel() * t.element_size() for t in tiny_artifact.tensors().values())
    held = sum(t.numel() * t.element_size() for t in model.state_dict().values())   # less rope tables, masks
    # above the stored bytes only by the fp32 per-channel copy of each NVFP4 global scale
    extra = sum(4 * (lp.out_features - 1) for lp in planned.values())
    assert held <= stored + extra, (held, stored, extra)
