"""Every tensor the training losses create follows the batch's device. Run on the ``meta`` device, which (like CUDA)
refuses to mix with CPU tensors, so CI catches a tensor created on the CPU by default without a GPU (the push2d
LingBot-VA's first GPU run died on exactly that: RoPE frequencies built on the CPU)."""
import torch

from qwc.plugins import registry


def _meta(batch):
    return {k: torch.zeros_like(v, device="meta") for k, v in batch.items()}


def test_rope_tables_follow_positions():
    from qwc.arch_plugins.fastwam.model import rope_tables
    cos, sin = rope_tables(torch.zeros(5, 3, device="meta"), 32)
    assert cos.device.type == sin.device.type == "meta" and tuple(cos.shape) == (5, 16)


def test_lingbot_push2d_loss_on_meta():
    p = registry().arch("lingbot_va")
    m = p.build("push2d", device="meta")
    cfg = m.cfg
    n, b = cfg.train_chunks, 2
    batch = {"video": torch.zeros(b, cfg.in_channels, n * cfg.frame_chunk, cfg.latent_h, cfg.latent_w),
             "actions": torch.zeros(b, n * cfg.action_tokens, len(cfg.used_action_channels)),
             "context": torch.zeros(b, cfg.text_len, cfg.text_dim),
             "first_chunk": torch.tensor([True, False]), "chunk_weight": torch.ones(b, n)}
    out = p.loss(m, _meta(batch))
    assert {v.device.type for v in out.values()} == {"meta"}


def test_fastwam_push2d_loss_on_meta():
    import numpy as np
    from qwc.bench import wam_adapter as W
    p = registry().arch("fastwam")
    m = p.build("tiny", device="meta")
    b, cfg = 2, m.cfg
    ex = {"frames": np.zeros((b, 1, 64, 64, 3), np.uint8),
          "future_frames": np.zeros((b, cfg.latent_frames - 1, 64, 64, 3), np.uint8),
          "proprio": np.zeros((b, 4), np.float32), "actions": np.zeros((b, cfg.chunk, 2), np.float32),
          "task_id": np.zeros(b, np.int64)}
    out = p.loss(m, _meta(W.training_batch(ex, cfg)))
    assert {v.device.type for v in out.values()} == {"meta"}
