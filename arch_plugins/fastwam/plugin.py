"""The Fast-WAM architecture plugin: configs, the released checkpoint layout, modes, groups, sampler and loss."""
from __future__ import annotations

import pickle

import torch

from qwc import batch_rows
from qwc import device as noise
from qwc.arch import ArchPlugin, BlockDecl, BlockProgram, CalibField, GroupDecl, LinearSpec, ModeSpec, model_placement
from qwc.checkpoint import assign_into, verify_zip_crcs
from qwc.errors import CheckpointError
from qwc.plugins import hookimpl
from qwc.runtime import step_context

from .model import FastWAM, FastWAMConfig

CONFIGS = {
    "full": FastWAMConfig(),
    # the full widths with 4 blocks per expert: the full model's code paths and per-Linear sizes at 0.89B params
    "mid": FastWAMConfig(num_layers=4),
    "tiny": FastWAMConfig(video_dim=128, action_hidden=64, num_heads=4, head_dim=32, num_layers=2, video_ffn=256,
                          action_ffn=128, text_dim=64, text_len=8, latent_channels=48, latent_frames=3, latent_h=16,
                          latent_w=16, action_size=2, proprio_dim=4, chunk=16),
    # the Meta-World benchmark's Fast-WAM shapes: tiny's, 4-d actions, proprio hand xyz + gripper + goal xyz
    "metaworld": FastWAMConfig(video_dim=128, action_hidden=64, num_heads=4, head_dim=32, num_layers=2, video_ffn=256,
                               action_ffn=128, text_dim=64, text_len=8, latent_channels=48, latent_frames=3,
                               latent_h=16, latent_w=16, action_size=4, proprio_dim=7, chunk=16),
}

BLOCK_ROLES = ("self_attn.q", "self_attn.k", "self_attn.v", "self_attn.o", "cross_attn.q", "cross_attn.k",
               "cross_attn.v", "cross_attn.o", "ffn.0", "ffn.2")
MODE_OF_STREAM = {"video": "video_prefill", "action": "action_denoise"}
CKPT_TOP_KEYS_OPTIONAL = {"step", "torch_dtype", "optimizer", "qwc_config"}


def flow_sigmas(steps: int, shift: float) -> torch.Tensor:
    """Shifted flow-matching schedule sigma_0 = 1 > ... > sigma_T = 0 (Euler)."""
    s = torch.linspace(1.0, 0.0, steps + 1, dtype=torch.float64)
    return (shift * s / (1 + (shift - 1) * s)).float()


def bell_weight(sigma: torch.Tensor) -> torch.Tensor:
    """Bell-shaped timestep weight of the training loss (peak at sigma = 0.5, mean ~1 over uniform sigma)."""
    w = torch.exp(-2.0 * (sigma - 0.5) ** 2)
    return w / 0.9216  # E_u[exp(-2 (u - 0.5)^2)] for u ~ U(0, 1)


class FastWAMPlugin(ArchPlugin):
    name = "fastwam"
    configs = CONFIGS
    loss_weights = {"video": 1.0, "action": 1.0}
    model_class = FastWAM

    # --- model ---------------------------------------------------------------------------------------------------

    def save(self, model, path):
        torch.save({"mot": model.mot.state_dict(), "proprio_encoder": model.proprio_encoder.state_dict(),
                    "step": 0, "torch_dtype": "float32", "qwc_config": getattr(model, "qwc_config", None)}, path)

    def load(self, path, config=None, dtype=None):
        """The ``.pt`` layout {"mot": ..., "proprio_encoder": ...}: CRCs verified (streaming), then memory-mapped
        (``torch.load(mmap=True, weights_only=True)``), checked strictly and assigned into a model built on the meta
        device: no weight is initialised or copied, the stored dtype is kept (the release is bf16) unless ``dtype``
        asks for another."""
        where = f"Fast-WAM checkpoint {path}"
        verify_zip_crcs(path, where)
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except pickle.UnpicklingError as exc:
            raise CheckpointError(f"{where}: refused by weights_only loading (it needs arbitrary code to unpickle): "
                                  f"{(str(exc).splitlines() or [''])[0]}") from None
        except Exception as exc:  # RuntimeError, EOFError, OSError, ... from a truncated or corrupt file
            raise CheckpointError(f"{where}: cannot be read (truncated or corrupt?): {type(exc).__name__}: "
                                  f"{exc}") from None
        if not isinstance(ckpt, dict):
            raise CheckpointError(f"{where}: expected a dict with 'mot' and 'proprio_encoder', got {type(ckpt).__name__}")
        missing = [k for k in ("mot", "proprio_encoder") if k not in ckpt]
        extra = sorted(set(ckpt) - {"mot", "proprio_encoder"} - CKPT_TOP_KEYS_OPTIONAL)
        if missing or extra:
            raise CheckpointError(f"{where}: top-level keys missing {missing}, unexpected {extra}")
        config = config or ckpt.get("qwc_config") or self.default_config
        model = self.build(config, device="meta")
        assign_into(model.mot, ckpt["mot"], f"{where} ['mot'] (config {config!r})", dtype)
        assign_into(model.proprio_encoder, ckpt["proprio_encoder"], f"{where} ['proprio_encoder'] (config {config!r})",
                    dtype)
        model.init_buffers("cpu")   # the non-persistent rope tables and mask, computed, not loaded
        model.qwc_config = config
        return model.eval()

    def activation_bytes(self, model, trajectory):
        """The video K/V of every layer (kept from prefill through the action loop) plus the larger of one video
        block's and one action block's transients (qwc.memory.block_transient_bytes), fp32, for the trajectory's
        batch of observation points."""
        from qwc.memory import block_transient_bytes
        cfg = model.cfg
        b, n0, ctx = int(trajectory["video"].shape[0]), cfg.tokens_per_frame, cfg.text_len + 1
        kv = 4 * cfg.num_layers * 2 * b * n0 * cfg.attn_dim
        context = 4 * b * ctx * (cfg.text_dim + cfg.video_dim + cfg.action_hidden)
        video = block_transient_bytes(b, n0, max(n0, ctx), cfg.video_dim, cfg.attn_dim, cfg.video_ffn, cfg.num_heads)
        action = block_transient_bytes(b, cfg.chunk, max(n0 + cfg.chunk, ctx), cfg.action_hidden, cfg.attn_dim,
                                       cfg.action_ffn, cfg.num_heads)
        return kv + context + max(video, action)

    def recording_bytes(self, model, trajectory, dtype):
        """The policy's recorded calls: the observation (prefill's inputs), the video K/V of every layer and the
        action context (fp32, read unchanged by every action call: one copy), each action call's noisy chunk and
        timestep."""
        from qwc.memory import tensor_bytes
        cfg = model.cfg
        obs = self.trajectory_obs(trajectory)
        b = int(obs["latent"].shape[0])
        kv = 4 * cfg.num_layers * 2 * b * cfg.tokens_per_frame * cfg.attn_dim
        actx = 4 * b * (cfg.text_len + 1) * cfg.action_hidden
        calls = cfg.action_steps * 4 * b * (cfg.chunk * cfg.action_size + 1)
        return tensor_bytes(v for v in obs.values() if isinstance(v, torch.Tensor)) + kv + actx + calls

    # --- structure -----------------------------------------------------------------------------------------------
    def modes(self, model):
        return [ModeSpec("video_prefill", "video_prefill", "video", 1),
                ModeSpec("action_denoise", "action_denoise", "action", model.cfg.action_steps)]

    def streams(self, model):
        return {"video": 1, "action": model.cfg.action_steps}

    def schedule_defaults(self, model):
        return {"action": 1}    # paper default: K = 1 of the 10 action steps

    def stream_module(self, model, stream):
        return model.mot.mixtures[stream]

    def candidate_linears(self, model):
        cfg, out = model.cfg, []
        for stream in ("video", "action"):
            for i in range(cfg.num_layers):
                for role in BLOCK_ROLES:
                    fqn = f"mot.mixtures.{stream}.blocks.{i}.{role}"
                    lin = model.get_submodule(fqn)
                    out.append(LinearSpec(fqn, stream, lin.in_features, lin.out_features, (MODE_OF_STREAM[stream],),
                                          i, role))
        return out

    def blocks(self, model):
        """Per stream, the DiT blocks of its mixture in execution order (video_prefill runs the video blocks, then
        every action_denoise call the action blocks). The paired self_attn.o group joins video block i and action
        block i into one compile unit (qwc.arch.compile_units)."""
        return [BlockDecl(f"{s}.blocks.{i}", tuple(f"mot.mixtures.{s}.blocks.{i}.{r}" for r in BLOCK_ROLES))
                for s in ("video", "action") for i in range(model.cfg.num_layers)]

    def block_program(self, model, mode):
        """video_prefill: step i is video block i, its carry (x, e, cos, sin, vctx); action_denoise: step i is action
        block i, its carry (x, e, cos, sin, the call's video K/V, action context): the methods' own parts
        (FastWAM.video_prefill_enter / video_block, action_denoise_enter / action_block)."""
        n = model.cfg.num_layers
        if mode == "video_prefill":
            def enter(latent, context, proprio):
                return model.video_prefill_enter(latent, context, proprio)[:5]

            def step(i, c):
                return (model.video_block(i, *c)[0], *c[1:])
            return BlockProgram(enter, step, tuple((f"video.blocks.{i}",) for i in range(n)))
        if mode == "action_denoise":
            def enter(x_t, t, video_kv, action_ctx):
                return (*model.action_denoise_enter(x_t, t), video_kv, action_ctx)

            def step(i, c):
                return (model.action_block(i, *c), *c[1:])
            return BlockProgram(enter, step, tuple((f"action.blocks.{i}",) for i in range(n)))
        return None

    def value_pathways(self, model):
        # both experts' self_attn.o read the joint attention output of block i in the same head-concatenated basis
        return {f"mot.mixtures.{s}.blocks.{i}.self_attn.o": f"attention_output.{i}"
                for s in ("video", "action") for i in range(model.cfg.num_layers)}

    def groups(self, model, exchangeable_depth=False):
        cfg, groups = model.cfg, []
        layers = range(cfg.num_layers)
        pair = lambda i: tuple((f"mot.mixtures.{s}.blocks.{i}.self_attn.o", MODE_OF_STREAM[s]) for s in ("video", "action"))
        if exchangeable_depth:
            groups.append(GroupDecl("self_attn.o", sum((pair(i) for i in layers), ()), "shared_value_pathway", True))
        else:
            groups += [GroupDecl(f"blocks.{i}.self_attn.o", pair(i), "shared_value_pathway") for i in layers]
        for s in ("video", "action"):
            for role in BLOCK_ROLES:
                if role == "self_attn.o":
                    continue
                members = tuple((f"mot.mixtures.{s}.blocks.{i}.{role}", MODE_OF_STREAM[s]) for i in layers)
                if exchangeable_depth:
                    groups.append(GroupDecl(f"{s}.{role}", members, "same_role_across_depth", True))
                else:
                    groups += [GroupDecl(m[0].removeprefix("mot.mixtures."), (m,), "single") for m in members]
        return groups

    def example_inputs(self, model, mode, batch=1, seed=0):
        """Seeded inputs of one ``mode`` call, on the model's device (drawn on the CPU, so equal on every device)."""
        cfg = model.cfg
        dev = model_placement(model)[0]
        g = torch.Generator().manual_seed(seed)
        latent = torch.randn(batch, cfg.latent_channels, 1, cfg.latent_h, cfg.latent_w, generator=g).to(dev)
        context = torch.randn(batch, cfg.text_len, cfg.text_dim, generator=g).to(dev)
        proprio = torch.randn(batch, cfg.proprio_dim, generator=g).to(dev)
        if mode == "video_prefill":
            return (latent, context, proprio)
        if mode == "action_denoise":
            with torch.no_grad(), step_context("video_prefill", "video", 0):
                kv, actx = model.video_prefill(latent, context, proprio)
            x = torch.randn(batch, cfg.chunk, cfg.action_size, generator=g).to(dev)
            return (x, torch.full((batch,), 500.0, device=dev), kv, actx)
        raise KeyError(mode)

    # --- behaviour -----------------------------------------------------------------------------------------------
    @torch.no_grad()
    def policy(self, model, obs, seed=42):
        """obs: latent [B, C, 1, H, W] (observed frame), context [B, L, text_dim], proprio [B, p] -> chunk [B, H, a]."""
        cfg = model.cfg
        with step_context("video_prefill", "video", 0):
            kv, actx = model.video_prefill(obs["latent"], obs["context"], obs["proprio"])
        b = obs["latent"].shape[0]
        g = torch.Generator().manual_seed(seed)  # the released loop seeds its noise with 42 on a CPU generator
        # rows of the full episode batch's draw where this batch is a shard of it (qwc.batch_rows)
        x = batch_rows.randn(b, cfg.chunk, cfg.action_size, generator=g).to(kv.device)
        sig = flow_sigmas(cfg.action_steps, cfg.shift)
        for i in range(cfg.action_steps):
            with step_context("action_denoise", "action", i):
                v = model.action_denoise(x, torch.full((b,), float(sig[i]) * 1000.0, device=x.device), kv, actx)
            x = x + v * float(sig[i + 1] - sig[i])
        return x

    def loss(self, model, batch, generator=None):
        """Co-training flow-matching loss. batch: video [B, C, F, H, W] (frame 0 observed), actions [B, H, a],
        context, proprio. Frame 0 stays clean (t = 0) and is not scored."""
        cfg = model.cfg
        g = generator
        video, actions = batch["video"], batch["actions"]
        b = video.shape[0]
        shift = lambda s: cfg.shift * s / (1 + (cfg.shift - 1) * s)
        dev = video.device          # noise on the batch's device, drawn on the generator's (qwc.device.rand)
        sv = shift(noise.rand((b,), g, dev))
        sa = shift(noise.rand((b,), g, dev))
        nv = noise.randn(video.shape, g, dev)
        na = noise.randn(actions.shape, g, dev)
        sv_f = torch.cat([torch.zeros(b, 1, device=dev), sv[:, None].expand(b, cfg.latent_frames - 1)], dim=1)   # [B, F]
        xv = (1 - sv_f[:, None, :, None, None]) * video + sv_f[:, None, :, None, None] * nv
        xa = (1 - sa[:, None, None]) * actions + sa[:, None, None] * na
        pv, pa = model.forward_train(xv, sv_f * 1000, xa, sa * 1000, batch["context"], batch["proprio"])
        lv = (((pv - (nv - video)) ** 2)[:, :, 1:].mean(dim=(1, 2, 3, 4)) * bell_weight(sv)).mean()
        la = (((pa - (na - actions)) ** 2).mean(dim=(1, 2)) * bell_weight(sa)).mean()
        lw = self.loss_weights
        return {"video": lv, "action": la, "total": lw["video"] * lv + lw["action"] * la}

    def calibration_set(self, model, n, seed):
        """The arch's own synthetic calibration set: n trajectories of seeded Gaussian latents, actions, context and
        proprio (2 observation points each). A benchmark's D_cal (qwc compile's default for the pairs a benchmark
        supports, e.g. push2d's expert demos for config tiny) comes from the benchmark plugin, not from here."""
        cfg = model.cfg
        out = []
        for i in range(n):
            g = torch.Generator().manual_seed(seed * 100003 + i)
            points = 2
            out.append({
                "id": i, "seed": seed * 100003 + i,
                "video": torch.randn(points, cfg.latent_channels, cfg.latent_frames, cfg.latent_h, cfg.latent_w,
                                     generator=g),
                "actions": torch.randn(points, cfg.chunk, cfg.action_size, generator=g).clamp(-3, 3),
                "context": torch.randn(points, cfg.text_len, cfg.text_dim, generator=g),
                "proprio": torch.randn(points, cfg.proprio_dim, generator=g),
            })
        return out

    def calibration_schema(self, model):
        """P observation points per trajectory (the leading dim of every tensor)."""
        cfg = model.cfg
        return {"id": CalibField("int"), "seed": CalibField("int", required=False),
                "video": CalibField(shape=("P", cfg.latent_channels, cfg.latent_frames, cfg.latent_h, cfg.latent_w)),
                "actions": CalibField(shape=("P", cfg.chunk, cfg.action_size)),
                "context": CalibField(shape=("P", cfg.text_len, cfg.text_dim)),
                "proprio": CalibField(shape=("P", cfg.proprio_dim))}

    def trajectory_obs(self, traj):
        """The policy inputs of a calibration trajectory (all its observation points as one batch)."""
        return {"latent": traj["video"][:, :, :1], "context": traj["context"], "proprio": traj["proprio"]}


@hookimpl
def qwc_archs():
    return [FastWAMPlugin()]
