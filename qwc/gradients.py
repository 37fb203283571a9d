"""Output-gradient statistics of the co-training objective (paper section 3.2, eqs. weight-factors / joint-vs-fusion).

One training forward per calibration trajectory (a trajectory dict is also a loss batch of ``arch.loss``), at the
plugin's training-time loss weights ``arch.loss_weights`` (lambda_v, lambda_a), then three backwards of its graph, of
l_v, l_a and the plugin's total l_co = lambda_v l_v + lambda_a l_a. A tensor hook on every candidate Linear's output
y_L folds g_i^2 into that Linear's running sum the moment the backward produces the gradient, and the gradient is
dropped: no output is captured and no gradient buffer outlives its hook. The statistics of both objectives are
kept apart, so that every saliency source can be formed from the same pass:

    joint   G_ii = E[(lambda_v g_v + lambda_a g_a)_i^2]        (accumulated directly from the total's gradient)
    video   E[g_v,i^2],  action  E[g_a,i^2],  cross  E[g_v,i g_a,i] = (joint - lambda_v^2 video - lambda_a^2 action)
                                                                       / (2 lambda_v lambda_a)
    fusion  = lambda_v^2 E[g_v^2] + lambda_a^2 E[g_a^2]          (so diag(joint - fusion) = 2 lambda_v lambda_a cross)

plus Sigma_jj = E[x_j^2], the input second-moment diagonal of the same training forward, in the quantizer coordinates
the plan defines so far (``state.input_transform(fqn, permute=True)``: rotated, smoothed, permuted, i.e. the columns
of ``LayerWeights.weight``).

Conventions (documented because they fix the scale of D_L and of the benefits B_L):

* g is the gradient of the trajectory's batch loss as ``arch.loss`` returns it (a mean over the trajectory's points),
  w.r.t. every token of y_L. Per trajectory we keep the SUM over tokens (and calls) of g_i^2; G is the mean of these
  sums over trajectories. Sigma is the token-weighted MEAN of x_j^2. Then 1/2 sum_ij G_ii Sigma_jj eps_ij^2 is the
  Kronecker-factored estimate of the expected increase of a trajectory's co-training loss (tokens independent).
* The loss noise comes from ``torch.Generator().manual_seed(seed * 1000003 + trajectory id)``: deterministic, and the
  same for a trajectory whatever else is in the set (so per-trajectory statistics are resample-invariant).
* The pretrained weights are never updated and never get ``requires_grad`` or a ``.grad``: each candidate output
  joins the autograd graph as y + z with one zero scalar leaf z, and the backwards are taken w.r.t. z only, so no
  weight gradient is ever formed. The model's train/eval mode is not touched.
* Memory: under ``checkpoint`` the training forward keeps only the block inputs (qwc.runtime.block /
  torch.utils.checkpoint) and recomputes each block in each backward; beside the graph, one trajectory's running sums
  on the model's device ([N] and [K] per Linear, float64 on the CPU, fp32 on a GPU) and the per-trajectory sums on the
  CPU ([N_traj, N] for each of the 4 gradient statistics, [N_traj, K] for Sigma; ``dtype`` float32 halves them).
* Device: the model's. The batch moves there, the forward runs in bf16 autocast on a GPU (qwc.device), the loss
  noise is drawn on the CPU generator either way (the same numbers on any device).

A NaN or Inf loss or output gradient is a CalibrationError naming the Linear, the objective and the trajectory.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from . import runtime
from .device import accumulation_dtype, forward_precision, model_device, to_device
from .errors import CalibrationError
from .finite import all_finite

SOURCES = ("joint", "fusion", "activation")   # and one source per loss term, named as the plugin names it
CHECKPOINT_MIN_PARAMS = 50_000_000
_STATS = ("gv2", "ga2", "gva", "joint")


@dataclass
class GradStats:
    """Per-trajectory sums of the output-gradient and input statistics of every candidate Linear.

    ``traj[stat][fqn]`` is [N_traj, N_out] (stat in gv2, ga2, gva, joint: per-trajectory sums over tokens of
    g_v^2, g_a^2, g_v g_a and (lv g_v + la g_a)^2); ``sumsq[fqn]`` [N_traj, K] and ``tokens[fqn]`` [N_traj] give
    Sigma. ``with_gradients`` is False for a forward-only collection (the activation-only source). ``terms``: the
    plugin's names of the two loss terms, in its ``loss_weights`` order (v = the first, a = the second; the paper's
    video and action objectives), which are also the names of their saliency sources.
    """
    fqns: list[str]
    trajectories: list[int]
    lambda_v: float
    lambda_a: float
    with_gradients: bool
    traj: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)
    sumsq: dict[str, torch.Tensor] = field(default_factory=dict)
    tokens: dict[str, torch.Tensor] = field(default_factory=dict)
    losses: list[dict[str, float]] = field(default_factory=list)
    out_features: dict[str, int] = field(default_factory=dict)
    terms: tuple[str, str] = ("video", "action")

    @property
    def n(self) -> int:
        return len(self.trajectories)

    def _mean_over(self, t: torch.Tensor, idx: torch.Tensor | None) -> torch.Tensor:
        t = t.double()
        return t.mean(0) if idx is None else t.index_select(0, idx).mean(0)

    def stat(self, name: str, fqn: str, idx: torch.Tensor | None = None) -> torch.Tensor:
        """E over trajectories (or over the resample ``idx``, repeats counted) of a per-trajectory sum [N_out]."""
        if not self.with_gradients:
            raise CalibrationError("these statistics were collected without gradients (activation-only source)")
        return self._mean_over(self.traj[name][fqn], idx)

    def fisher_traj(self, fqn: str, source: str = "joint") -> torch.Tensor:
        """Per-trajectory sums [N_traj, N_out] of a saliency source's diag G (float64); ``activation``: ones."""
        lv, la = self.lambda_v, self.lambda_a
        if source == "activation":
            return torch.ones(self.n, self.out_features[fqn], dtype=torch.float64)
        if source not in SOURCES and source not in self.terms:
            raise ValueError(f"unknown saliency source {source!r} (known: {', '.join(SOURCES + self.terms)})")
        if not self.with_gradients:
            raise CalibrationError("these statistics were collected without gradients (activation-only source)")
        t = {k: v[fqn].double() for k, v in self.traj.items()}
        if source == "joint":
            return t["joint"]
        if source == "fusion":
            return lv * lv * t["gv2"] + la * la * t["ga2"]
        if source == self.terms[0]:
            return lv * lv * t["gv2"]
        return la * la * t["ga2"]

    def fisher_diag(self, fqn: str, source: str = "joint", idx: torch.Tensor | None = None) -> torch.Tensor:
        """diag(G_L) [N_out] for a saliency source (float64): the mean of ``fisher_traj`` over the trajectories (or
        the resample ``idx``). ``activation`` is G = I."""
        return self._mean_over(self.fisher_traj(fqn, source), idx)

    def sigma_diag(self, fqn: str, idx: torch.Tensor | None = None) -> torch.Tensor:
        """diag(Sigma_L) [K]: token-weighted mean of x_j^2 over the trajectories (or the resample ``idx``)."""
        s, tok = self.sumsq[fqn].double(), self.tokens[fqn].double()
        if idx is not None:
            s, tok = s.index_select(0, idx), tok.index_select(0, idx)
        return s.sum(0) / tok.sum().clamp_min(1.0)


def collect(arch, model: torch.nn.Module, calibration: list[dict], fqns: list[str], transform=None,
            seed: int = 0, gradients: bool = True, progress: bool = True, dtype=torch.float64,
            checkpoint: bool | None = None) -> GradStats:
    """Run the co-training loss over ``calibration`` and collect GradStats for ``fqns`` (see the module docstring).

    ``transform(fqn)`` returns the input transform of a Linear (or None); ``gradients=False`` is a forward-only pass
    (Sigma only) under ``torch.no_grad``; ``checkpoint``: the training forward's blocks run under gradient
    checkpointing (qwc.runtime.checkpoint_blocks), recomputed in each backward instead of kept (same values, tested);
    None: on a GPU or from CHECKPOINT_MIN_PARAMS parameters (a tiny CPU model skips the recompute and the import of
    torch._dynamo that torch's checkpoint pulls in, seconds).
    """
    terms = loss_terms(arch)
    lam_v, lam_a = (float(arch.loss_weights[k]) for k in terms)
    ids = [int(t["id"]) for t in calibration]
    if not ids:
        raise CalibrationError("the calibration set is empty: no trajectory for the co-training gradients")
    stats = GradStats(fqns=list(fqns), trajectories=ids, lambda_v=lam_v, lambda_a=lam_a, with_gradients=gradients,
                      terms=terms)
    mods = {f: model.get_submodule(f) for f in fqns}
    transforms = {f: (transform(f) if transform is not None else None) for f in fqns}
    dev = model_device(model)
    acc = accumulation_dtype(dev)       # the running sums: float64 on the CPU, fp32 on a GPU
    if checkpoint is None:
        checkpoint = dev.type != "cpu" or sum(q.numel() for q in model.parameters()) >= CHECKPOINT_MIN_PARAMS
    n = len(ids)
    for f, m in mods.items():
        stats.out_features[f] = m.out_features
        stats.sumsq[f] = torch.zeros(n, m.in_features, dtype=dtype)
        stats.tokens[f] = torch.zeros(n, dtype=torch.float64)
        if gradients:
            for st in _STATS:
                stats.traj.setdefault(st, {})[f] = torch.zeros(n, m.out_features, dtype=dtype)
    # one trajectory's running sums on the model's device: x^2 per Linear input, g^2 per Linear output and objective
    cur_x = {f: torch.zeros(m.in_features, dtype=acc, device=dev) for f, m in mods.items()}
    cur_g = {f: torch.zeros(m.out_features, dtype=acc, device=dev) for f, m in mods.items()} if gradients else {}
    cur_tokens = dict.fromkeys(fqns, 0)
    row = {"i": 0, "tid": None, "phase": "forward"}
    # every candidate output joins the graph through this zero leaf (y + 0): the backward then reaches each output
    # and its tensor hook, and no weight gradient is ever formed
    zero = torch.zeros((), device=dev, requires_grad=True) if gradients else None

    def hook_for(fqn):
        def g_hook(g):      # dL/dy of the running objective, folded into the sums at once and dropped
            cur_g[fqn] += g.detach().reshape(-1, g.shape[-1]).to(acc).pow(2).sum(0)

        def hook(mod, inputs, output):
            if row["phase"] != "forward":           # a checkpointed block recomputed in the backward
                return output + zero if gradients else None
            x = inputs[0].detach().reshape(-1, inputs[0].shape[-1]).float()
            if not all_finite(x):
                raise CalibrationError(f"NaN or Inf in the training-forward input of {fqn} on calibration trajectory "
                                       f"{row['tid']}")
            t = transforms[fqn]
            if t is not None:
                x = t(x)
            cur_x[fqn] += x.to(acc).pow(2).sum(0)
            cur_tokens[fqn] += x.shape[0]
            if gradients:
                y = output + zero
                y.register_hook(g_hook)
                return y
            return None
        return hook

    handles = [m.register_forward_hook(hook_for(f)) for f, m in mods.items()]
    try:
        for i, traj in enumerate(tqdm(calibration, desc="co-training gradients" if gradients else "training forward",
                                      disable=not progress, leave=False)):
            row["i"], row["tid"], row["phase"] = i, ids[i], "forward"
            for f in fqns:
                cur_x[f].zero_()
                cur_tokens[f] = 0
            gen = torch.Generator().manual_seed(seed * 1000003 + ids[i])     # CPU: the same noise on any device
            with torch.set_grad_enabled(gradients), forward_precision(dev), \
                    runtime.checkpoint_blocks(gradients and checkpoint):
                losses = arch.loss(model, to_device(traj, dev), generator=gen)
            _check_losses(losses, lam_v, lam_a, ids[i], terms)
            stats.losses.append({k: float(losses[k].detach()) for k in (*terms, "total")})
            missing = [f for f in fqns if cur_tokens[f] == 0]
            if missing:
                raise CalibrationError(f"{len(missing)} candidate Linears never ran in the training forward of "
                                       f"calibration trajectory {ids[i]}, e.g. {missing[:3]}")
            for f in fqns:
                stats.sumsq[f][i] = cur_x[f].to("cpu", dtype)
                stats.tokens[f][i] = cur_tokens[f]
            if gradients:
                row["phase"] = "backward"
                _backward(stats, losses, zero, cur_g, i, ids[i], dtype)
            del losses
    finally:
        for h in handles:
            h.remove()
        row["phase"] = "forward"
    return stats


def loss_terms(arch) -> tuple[str, str]:
    """The plugin's names of its two co-training loss terms: the keys of ``loss_weights``, in order (the paper's
    video and action objectives, named by the plugin's own streams)."""
    lw = getattr(arch, "loss_weights", None)
    if not isinstance(lw, dict) or len(lw) != 2:
        raise CalibrationError(f"arch {arch.name!r}: loss_weights must map the two co-training loss terms (named by "
                               f"the arch's streams, e.g. video and action) to their training-time weights, got {lw!r}")
    return tuple(str(k) for k in lw)


def _check_losses(losses, lam_v, lam_a, tid, terms=("video", "action")):
    tv, ta = terms
    for k in (tv, ta, "total"):
        if k not in losses:
            raise CalibrationError(f"arch.loss returned no {k!r} term (got {sorted(losses)})")
        if not torch.isfinite(losses[k]).all():
            raise CalibrationError(f"the co-training loss term {k!r} is NaN or Inf on calibration trajectory {tid}")
    tot, lv, la = (float(losses[k].detach()) for k in ("total", tv, ta))
    if not math.isclose(tot, lam_v * lv + lam_a * la, rel_tol=1e-4, abs_tol=1e-6):
        raise CalibrationError(f"arch.loss 'total' ({tot:.6g}) is not loss_weights[{tv!r}]*{tv} + "
                               f"loss_weights[{ta!r}]*{ta} ({lam_v}*{lv:.6g} + {lam_a}*{la:.6g}) on trajectory "
                               f"{tid}: the loss_weights are not the training-time weights the loss uses")


def _backward(stats: GradStats, losses, zero, cur_g, i: int, tid: int, dtype) -> None:
    """Three backwards of one trajectory's graph (the two loss terms, then the total): the tensor hooks fold each
    candidate's output gradient into cur_g as it is produced; the cross term follows from the three sums."""
    lv, la = stats.lambda_v, stats.lambda_a
    t = stats.traj
    tv, ta = stats.terms
    for name, stat, last in ((tv, "gv2", False), (ta, "ga2", False), ("total", "joint", True)):
        for v in cur_g.values():
            v.zero_()
        (reached,) = torch.autograd.grad(losses[name], [zero], retain_graph=not last, allow_unused=True)
        if reached is None and last:
            raise CalibrationError("no candidate Linear output joined the autograd graph of the co-training loss")
        finite = torch.stack([torch.isfinite(cur_g[f]).all() for f in stats.fqns]).tolist()   # one device sync
        if not all(finite):
            f = stats.fqns[finite.index(False)]
            what = "joint (total)" if name == "total" else name
            raise CalibrationError(f"NaN or Inf in the {what} output gradient of Linear {f} on calibration "
                                   f"trajectory {tid}")
        for f in stats.fqns:
            t[stat][f][i] = cur_g[f].to("cpu", dtype)
    for f in stats.fqns:    # joint = lv^2 gv2 + la^2 ga2 + 2 lv la gva, per channel (lv la = 0: no cross term)
        if lv * la:
            cross = (t["joint"][f][i].double() - lv * lv * t["gv2"][f][i].double()
                     - la * la * t["ga2"][f][i].double()) / (2 * lv * la)
            t["gva"][f][i] = cross.to(dtype)


def gradient_stats(state, gradients: bool = True) -> GradStats:
    """GradStats of every candidate Linear of a CompileState, on its current input transforms (cached until a pass
    changes the transforms; a gradient collection also serves forward-only requests)."""
    ver = state.cache.get("transform_version", 0)
    for key in (("gradients", ver, True), ("gradients", ver, gradients)):
        if key in state.cache:
            return state.cache[key]
    st = collect(state.arch, state.model, state.calibration, list(state.linears),
                 transform=lambda f: state.input_transform(f, permute=True), seed=state.seed, gradients=gradients,
                 progress=state.progress)
    state.cache[("gradients", ver, gradients)] = st
    return st
