"""The ToyWAM architecture plugin: everything qwc needs to compile ToyWAM, and nothing qwc-internal.

This module is the package's entry point (pyproject.toml: ``[project.entry-points.qwc] toywam =
"qwc_toywam.plugin"``). qwc imports it at start-up and calls its hookimpls: ``qwc_archs`` (the ArchPlugin below),
``qwc_passes`` and ``qwc_recipes`` (see passes.py). docs/plugins.md in the qwc repository walks through it.
"""
from __future__ import annotations

from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from qwc.arch import ArchPlugin, BlockDecl, CalibField, GroupDecl, LinearSpec, ModeSpec
from qwc.checkpoint import load_into
from qwc.errors import CheckpointError
from qwc.plugins import hookimpl
from qwc.runtime import step_context

from .model import ToyWAM, ToyWAMConfig
from .passes import RECIPES, RoleFormats

CONFIGS = {
    "tiny": ToyWAMConfig(),
    "full": ToyWAMConfig(dim=512, heads=8, layers=8, ffn_video=2048, ffn_action=1024, channels=16, height=8, width=8,
                         chunk=16, action_dim=7, proprio_dim=8, freq_dim=256, video_steps=10, action_steps=10),
}
VIDEO, ACTION = "video_denoise", "action_denoise"
MODES = (VIDEO, ACTION)
# (role, submodule inside a block, owning stream, modes it runs in). Roles use the built-ins' vocabulary.
BLOCK_LINEARS = (("self_attn.qkv", "attn.qkv", "shared", MODES),
                 ("self_attn.o", "attn.out", "shared", MODES),
                 ("ffn.0", "ffn_video.0", "video", (VIDEO,)),
                 ("ffn.2", "ffn_video.2", "video", (VIDEO,)),
                 ("ffn.0", "ffn_action.0", "action", (ACTION,)),
                 ("ffn.2", "ffn_action.2", "action", (ACTION,)))
CKPT_FORMAT = "qwc-toywam"
CKPT_FORMAT_VERSION = "1"


def flow_sigmas(steps: int, shift: float) -> torch.Tensor:
    """Shifted flow-matching schedule sigma_0 = 1 > ... > sigma_steps = 0 (Euler)."""
    s = torch.linspace(1.0, 0.0, steps + 1, dtype=torch.float64)
    return (shift * s / (1 + (shift - 1) * s)).float()


def _shift(s: torch.Tensor, k: float) -> torch.Tensor:
    return k * s / (1 + (k - 1) * s)


class ToyWAMPlugin(ArchPlugin):
    name = "toywam"
    configs = CONFIGS
    default_config = "tiny"
    loss_weights = {"video": 0.5, "action": 1.0}   # lambda_v, lambda_a of the co-training loss below

    # --- model ---------------------------------------------------------------------------------------------------
    def build(self, config="tiny", device="cpu", seed=0):
        """A seeded random initialisation (``device="meta"`` builds shapes only: `qwc archs toywam --config full`)."""
        cfg = self.get_config(config)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            with torch.device(device):
                model = ToyWAM(cfg)
        model.qwc_config = config
        return model.eval()

    def save(self, model, path):
        """One safetensors file: the full state dict, metadata {format, format_version, config}."""
        state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
        save_file(state, str(path), metadata={"format": CKPT_FORMAT, "format_version": CKPT_FORMAT_VERSION,
                                              "config": getattr(model, "qwc_config", self.default_config)})

    def load(self, path, config=None):
        """Strict: a missing, unreadable or foreign file, a missing / unexpected / mis-shaped / non-float / non-finite
        tensor is a CheckpointError that names it."""
        where = f"toywam checkpoint {path}"
        if not Path(path).is_file():
            raise CheckpointError(f"{where}: no such file")
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
                state = {k: f.get_tensor(k) for k in f.keys()}
        except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{where}: cannot be read (truncated or corrupt?): {exc}") from None
        if meta.get("format") != CKPT_FORMAT:
            raise CheckpointError(f"{where}: metadata format is {meta.get('format')!r}, expected {CKPT_FORMAT!r}")
        if meta.get("format_version") != CKPT_FORMAT_VERSION:
            raise CheckpointError(f"{where}: format_version {meta.get('format_version')!r}, this plugin reads "
                                  f"{CKPT_FORMAT_VERSION!r}")
        config = config or meta.get("config") or self.default_config
        model = self.build(config, device="meta")        # shapes only: the weights are never held twice
        model = model.to_empty(device="cpu")
        model.reset_buffers()
        model.qwc_config = config
        load_into(model, state, f"{where} (config {config!r})")
        return model.eval()

    # --- structure -----------------------------------------------------------------------------------------------
    def modes(self, model):
        cfg = model.cfg
        return [ModeSpec(VIDEO, "video_denoise", "video", cfg.video_steps + 1),
                ModeSpec(ACTION, "action_denoise", "action", cfg.action_steps)]

    def streams(self, model):
        """Step indices per stream: the video loop's Euler steps plus its t = 0 K/V call; the action Euler steps."""
        return {"video": model.cfg.video_steps + 1, "action": model.cfg.action_steps}

    def schedule_defaults(self, model):
        """Protected step count K per stream for the `schedule` pass: the first action step (at FP8 activations)."""
        return {"action": 1}

    def stream_module(self, model, stream):
        """No stream owns a submodule of a shared backbone: parameter counts per stream are the whole model's."""
        return None

    def candidate_linears(self, model):
        out = []
        for i in range(model.cfg.layers):
            for role, sub, stream, modes in BLOCK_LINEARS:
                fqn = f"blocks.{i}.{sub}"
                lin = model.get_submodule(fqn)
                out.append(LinearSpec(fqn, stream, lin.in_features, lin.out_features, modes, i, role))
        return out

    def blocks(self, model):
        """One block per depth: both experts' FFNs of block i share its attention and residual stream."""
        return [BlockDecl(f"blocks.{i}", tuple(f"blocks.{i}.{sub}" for _, sub, _, _ in BLOCK_LINEARS))
                for i in range(model.cfg.layers)]

    def value_pathways(self, model):
        # both experts' up-projections read the same modulated residual stream of block i (shared backbone)
        return {f"blocks.{i}.{e}.0": f"ffn_input.{i}" for i in range(model.cfg.layers)
                for e in ("ffn_video", "ffn_action")}

    def groups(self, model, exchangeable_depth=False):
        """Per block: attn.qkv and attn.out are one Linear in two modes (same_linear); the two FFN up-projections read
        one residual basis (shared_value_pathway); the down-projections read expert-private hidden spaces of different
        widths (single). ``exchangeable_depth`` pools each of these across blocks, explicitly."""
        layers = range(model.cfg.layers)
        ffn_in = lambda i: ((f"blocks.{i}.ffn_video.0", VIDEO), (f"blocks.{i}.ffn_action.0", ACTION))
        if exchangeable_depth:
            return [GroupDecl("self_attn.qkv", tuple((f"blocks.{i}.attn.qkv", m) for i in layers for m in MODES),
                              "same_role_across_depth", True),
                    GroupDecl("self_attn.o", tuple((f"blocks.{i}.attn.out", m) for i in layers for m in MODES),
                              "same_role_across_depth", True),
                    GroupDecl("ffn.0", sum((ffn_in(i) for i in layers), ()), "shared_value_pathway", True),
                    GroupDecl("video.ffn.2", tuple((f"blocks.{i}.ffn_video.2", VIDEO) for i in layers),
                              "same_role_across_depth", True),
                    GroupDecl("action.ffn.2", tuple((f"blocks.{i}.ffn_action.2", ACTION) for i in layers),
                              "same_role_across_depth", True)]
        groups = []
        for i in layers:
            for sub in ("attn.qkv", "attn.out"):
                groups.append(GroupDecl(f"blocks.{i}.{sub}", tuple((f"blocks.{i}.{sub}", m) for m in MODES),
                                        "same_linear"))
            groups.append(GroupDecl(f"blocks.{i}.ffn.0", ffn_in(i), "shared_value_pathway"))
            groups.append(GroupDecl(f"blocks.{i}.ffn_video.2", ((f"blocks.{i}.ffn_video.2", VIDEO),), "single"))
            groups.append(GroupDecl(f"blocks.{i}.ffn_action.2", ((f"blocks.{i}.ffn_action.2", ACTION),), "single"))
        return groups

    def example_inputs(self, model, mode, batch=1, seed=0):
        cfg = model.cfg
        g = torch.Generator().manual_seed(seed)
        frame = torch.randn(batch, cfg.channels, cfg.height, cfg.width, generator=g)
        future = torch.randn(batch, cfg.channels, cfg.height, cfg.width, generator=g)
        proprio = torch.randn(batch, cfg.proprio_dim, generator=g)
        if mode == VIDEO:
            return (future, torch.full((batch,), 500.0), frame, proprio)
        if mode == ACTION:
            with torch.no_grad(), step_context(VIDEO, "video", cfg.video_steps):
                _, kv = model.video_denoise(future, torch.zeros(batch), frame, proprio)
            x = torch.randn(batch, cfg.chunk, cfg.action_dim, generator=g)
            return (x, torch.full((batch,), 500.0), kv, proprio)
        raise KeyError(f"toywam has no mode {mode!r} (modes: {', '.join(MODES)})")

    # --- behaviour -----------------------------------------------------------------------------------------------
    @torch.no_grad()
    def imagine_and_act(self, model, obs, seed=42):
        """The sampler. obs: frame [B, C, H, W] (observed latent frame), proprio [B, p] -> (predicted future frame
        [B, C, H, W], action chunk [B, chunk, a]). Every network call runs inside its step context."""
        cfg = model.cfg
        frame, proprio = obs["frame"], obs["proprio"]
        b = frame.shape[0]
        g = torch.Generator().manual_seed(int(seed))      # CPU generator: the same noise on every device
        future = torch.randn(b, cfg.channels, cfg.height, cfg.width, generator=g).to(frame)
        actions = torch.randn(b, cfg.chunk, cfg.action_dim, generator=g).to(frame)
        sig = flow_sigmas(cfg.video_steps, cfg.video_shift)
        for i in range(cfg.video_steps):
            with step_context(VIDEO, "video", i):
                v, _ = model.video_denoise(future, frame.new_full((b,), float(sig[i]) * 1000.0), frame, proprio)
            future = future + v * float(sig[i + 1] - sig[i])
        with step_context(VIDEO, "video", cfg.video_steps):   # t = 0 on the prediction: the K/V the actions read
            _, kv = model.video_denoise(future, frame.new_zeros(b), frame, proprio)
        sig = flow_sigmas(cfg.action_steps, cfg.action_shift)
        for i in range(cfg.action_steps):
            with step_context(ACTION, "action", i):
                v = model.action_denoise(actions, frame.new_full((b,), float(sig[i]) * 1000.0), kv, proprio)
            actions = actions + v * float(sig[i + 1] - sig[i])
        return future, actions

    def policy(self, model, obs, seed=42):
        """One policy call -> the action chunk [B, chunk, a]. ToyWAM keeps no state across chunks, so the inherited
        snapshot() / restore() (deep copies) cover its rollout state."""
        return self.imagine_and_act(model, obs, seed)[1]

    def loss(self, model, batch, generator=None):
        """Co-training flow-matching loss. batch: frame, future [B, C, H, W], actions [B, chunk, a], proprio [B, p].
        Independent shifted sigmas per stream; velocity target noise - x0; the clean future conditions the actions."""
        cfg, g = model.cfg, generator
        frame, future, actions, proprio = batch["frame"], batch["future"], batch["actions"], batch["proprio"]
        b = frame.shape[0]
        sv = _shift(torch.rand(b, generator=g), cfg.video_shift).to(frame)
        sa = _shift(torch.rand(b, generator=g), cfg.action_shift).to(frame)
        nv = torch.randn(future.shape, generator=g).to(frame)
        na = torch.randn(actions.shape, generator=g).to(frame)
        xv = (1 - sv[:, None, None, None]) * future + sv[:, None, None, None] * nv
        xa = (1 - sa[:, None, None]) * actions + sa[:, None, None] * na
        pv, pa = model.forward_train(frame, xv, sv * 1000, future, xa, sa * 1000, proprio)
        lv = ((pv - (nv - future)) ** 2).mean()
        la = ((pa - (na - actions)) ** 2).mean()
        lw = self.loss_weights
        return {"video": lv, "action": la, "total": lw["video"] * lv + lw["action"] * la}

    def calibration_set(self, model, n, seed):
        """n seeded synthetic trajectories of a toy world: a smooth random latent field drifts by one latent pixel per
        frame in a random direction; the actions are that drift (plus noise), the proprio encodes the position."""
        cfg = model.cfg
        out = []
        for i in range(n):
            s = seed * 100003 + i
            g = torch.Generator().manual_seed(s)
            points = 2
            base = torch.randn(points, cfg.channels, cfg.height + 2, cfg.width + 2, generator=g)
            frame = torch.nn.functional.avg_pool2d(base, 3, stride=1)               # smooth [P, C, H, W]
            d = torch.randint(0, 4, (points,), generator=g)
            dy, dx = torch.tensor([0, 1, 0, -1])[d], torch.tensor([1, 0, -1, 0])[d]
            future = torch.stack([torch.roll(frame[p], (int(dy[p]), int(dx[p])), dims=(1, 2)) for p in range(points)])
            future = future + 0.05 * torch.randn(future.shape, generator=g)
            drift = torch.stack([dx, dy], dim=-1).float()                             # [P, 2]
            actions = torch.zeros(points, cfg.chunk, cfg.action_dim)
            k = min(2, cfg.action_dim)
            actions[..., :k] = drift[:, None, :k]
            actions = (actions + 0.1 * torch.randn(actions.shape, generator=g)).clamp(-1.5, 1.5)
            proprio = torch.randn(points, cfg.proprio_dim, generator=g)
            out.append({"id": i, "seed": s, "frame": frame, "future": future, "actions": actions, "proprio": proprio})
        return out

    def calibration_schema(self, model):
        """P observation points per trajectory (the leading dim of every tensor)."""
        cfg = model.cfg
        frame = CalibField(shape=("P", cfg.channels, cfg.height, cfg.width))
        return {"id": CalibField("int"), "seed": CalibField("int", required=False), "frame": frame, "future": frame,
                "actions": CalibField(shape=("P", cfg.chunk, cfg.action_dim)),
                "proprio": CalibField(shape=("P", cfg.proprio_dim))}

    def trajectory_obs(self, traj):
        """The policy inputs of a calibration trajectory (its observation points as one batch)."""
        return {"frame": traj["frame"], "proprio": traj["proprio"]}


@hookimpl
def qwc_archs():
    return [ToyWAMPlugin()]


@hookimpl
def qwc_passes():
    return [RoleFormats]


@hookimpl
def qwc_recipes():
    return list(RECIPES)
