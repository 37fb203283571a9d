"""The pieces of qwc's WAM training scripts that do not depend on the benchmark (scripts/train_*.py).

AdamW with weight decay on matrices only (not on norms, modulations or biases), linear warmup then cosine decay to a
floor, one optimiser step with gradient clipping, an EMA of the weights with the usual warm-started decay, and
``TrainLoop``: the step bookkeeping every script shares (a step budget in minutes, evaluation spacing, a training-time
limit that excludes evaluations and data collection, loss history, the progress bar, the best checkpoint so far).
"""
from __future__ import annotations

import contextlib
import copy
import math
import time

import torch

__all__ = ["make_optimizer", "warmup_cosine_lr", "optimizer_step", "ema_update", "TrainLoop", "cuda_matmul_precision",
           "resolve_device", "build_for_training", "MATMUL_PRECISIONS",
           "add_matmul_precision_arg"]


MATMUL_PRECISIONS = ("highest", "high", "medium")    # torch.set_float32_matmul_precision's values


def add_matmul_precision_arg(ap) -> None:
    """The training scripts' ``--matmul-precision`` (see :func:`cuda_matmul_precision`)."""
    ap.add_argument("--matmul-precision", default="high", choices=MATMUL_PRECISIONS,
                    help="CUDA fp32 matmuls: high allows TF32 for training and validation (the final test evaluation "
                         "runs at highest); CPU runs always use highest")


def cuda_matmul_precision(device: torch.device, precision: str) -> str:
    """Float32 matmul precision of a training run: ``high`` lets CUDA's fp32 matmuls use TF32 tensor cores
    (scripts/gpu_smoke_push2d.sh times a step both ways). CPU runs keep ``highest`` whatever is asked, so their seeded
    results stay bit-stable. Returns the precision in force (for the run's metadata)."""
    if precision not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul precision {precision!r}: one of {', '.join(MATMUL_PRECISIONS)}")
    if device.type != "cuda":
        return "highest"
    torch.set_float32_matmul_precision(precision)
    return precision


def resolve_device(name: str) -> torch.device:
    """``auto`` is CUDA where there is one, else the CPU; any other name is taken as it is."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def build_for_training(plugin, config: str, device: torch.device, *, seed: int, lr: float, weight_decay: float,
                       ema: float, init=None):
    """The model (fresh from ``seed``, or loaded from ``init``) in train mode on ``device``, its EMA copy (the model
    itself when ``ema`` is 0), the optimiser, and the seeded generator of the loss's noise."""
    model = plugin.load(init, config) if init else plugin.build(config, seed=seed)
    model = model.to(device).train()
    ema_model = copy.deepcopy(model).eval().requires_grad_(False) if ema > 0 else model
    gen = torch.Generator(device=device).manual_seed(seed * 7919 + 1)
    return model, ema_model, make_optimizer(model, lr, weight_decay), gen


def make_optimizer(model, lr: float, weight_decay: float) -> torch.optim.AdamW:
    decay, no_decay = [], []
    for n, p in model.named_parameters():
        (no_decay if p.ndim < 2 or "modulation" in n or "norm" in n else decay).append(p)
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=(0.9, 0.99))


def warmup_cosine_lr(step: int, lr: float, warmup: int, steps: int, min_frac: float) -> float:
    if step < warmup:
        return lr * (step + 1) / warmup
    q = (step - warmup) / max(steps - warmup, 1)
    return lr * (min_frac + (1 - min_frac) * 0.5 * (1 + math.cos(math.pi * min(q, 1.0))))


def optimizer_step(opt, model, loss: torch.Tensor, lr: float, clip: float) -> torch.Tensor:
    """Set the learning rate, backpropagate ``loss``, clip the gradient norm, step; returns the pre-clip norm."""
    for g in opt.param_groups:
        g["lr"] = lr
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gn = torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    opt.step()
    return gn


@torch.no_grad()
def ema_update(ema, model, decay: float, step: int) -> None:
    d = min(decay, (1 + step) / (10 + step))
    for pe, pm in zip(ema.parameters(), model.parameters()):
        pe.lerp_(pm, 1 - d)


class TrainLoop:
    """Step bookkeeping of a training run; the caller owns the model, the data and what an evaluation is.

    ``while loop.running(): ...; loop.step_done(losses, grad_norm, lr); if loop.eval_due(): ...``

    - ``budget_minutes``: after ``calibrate_steps`` steps the step count becomes the number that fills the budget at the
      measured speed (at least ``2 * calibrate_steps``); ``steps`` is final from then on (the cosine schedule reads it).
    - ``evals``: this many evaluations over the run (``eval_every`` derived once ``steps`` is final); an evaluation is
      due after every ``eval_every`` steps unless fewer than half an interval remain (the caller's final evaluation
      follows the last step) or the budget is still being calibrated.
    - ``timed(kind)`` brackets work that is not training (evaluations, DAgger rounds): it is excluded from the budget
      calibration, from ``time_limit_minutes`` and from ``timing()["train"]``.
    - ``offer(step, key, state)`` keeps the best state by ``key`` (a later equal key wins); returns whether it was kept.
    """

    def __init__(self, steps: int, *, budget_minutes: float = 0.0, calibrate_steps: int = 50, evals: int = 0,
                 eval_every: int = 1000, time_limit_minutes: float = 0.0, hist_every: int = 25,
                 progress_desc: str | None = None, timer=time.time):
        self.steps, self.budget, self.calibrate_steps = steps, budget_minutes, calibrate_steps
        self.evals, self.eval_every, self.limit = evals, eval_every, time_limit_minutes
        self.hist_every, self.timer = hist_every, timer
        self.step, self.history, self.running_avg, self.best = 0, [], None, None
        self.phases: dict[str, float] = {}
        self.stopped_by_time = False
        self.calibrated = not budget_minutes
        if self.calibrated:
            self._space_evals()
        self.bar = None
        if progress_desc:
            from tqdm import tqdm
            self.bar = tqdm(total=steps, desc=progress_desc, dynamic_ncols=True)
        self.t0 = timer()

    def say(self, msg: str) -> None:
        if self.bar is not None:
            self.bar.write(msg)
        else:
            print(msg, flush=True)

    def _space_evals(self):
        if self.evals:
            self.eval_every = max(1, self.steps // self.evals)

    def train_seconds(self) -> float:
        return self.timer() - self.t0 - sum(self.phases.values())

    @contextlib.contextmanager
    def timed(self, kind: str):
        t = self.timer()
        try:
            yield
        finally:
            self.phases[kind] = self.phases.get(kind, 0.0) + self.timer() - t

    def running(self) -> bool:
        if self.limit and self.train_seconds() > self.limit * 60:
            if not self.stopped_by_time:
                self.stopped_by_time = True
                self.say(f"time limit reached at step {self.step}")
            return False
        return self.step < self.steps

    def step_done(self, losses: dict, grad_norm: float, lr: float) -> None:
        rec = {k: float(v) for k, v in losses.items()}
        self.running_avg = rec if self.running_avg is None else {
            k: 0.98 * self.running_avg[k] + 0.02 * rec[k] for k in rec}
        if self.step % self.hist_every == 0 or self.step == self.steps - 1:
            self.history.append({"step": self.step, **rec, "grad_norm": float(grad_norm), "lr": lr})
        self.step += 1
        if not self.calibrated and self.step == self.calibrate_steps:
            per = self.train_seconds() / self.step
            self.steps = max(2 * self.calibrate_steps, int(self.budget * 60 / per))
            self.calibrated = True
            self._space_evals()
            if self.bar is not None:
                self.bar.total = self.steps
            self.say(f"{per * 1e3:.1f} ms/step -> --steps {self.steps}")
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix({k: f"{v:.3f}" for k, v in self.running_avg.items() if k != "total"})

    def optimize(self, opt, model, losses: dict, *, lr: float, warmup: int, min_lr_frac: float, clip: float,
                 ema=None, ema_decay: float = 0.0) -> None:
        """One step on ``losses["total"]``: the warmup-cosine learning rate of this step (over ``self.steps``), the
        clipped optimiser step, the EMA update (``ema`` None: no EMA), then ``step_done``."""
        rate = warmup_cosine_lr(self.step, lr, warmup, self.steps, min_lr_frac)
        gn = optimizer_step(opt, model, losses["total"], rate, clip)
        if ema is not None:
            ema_update(ema, model, ema_decay, self.step)
        self.step_done({k: v.detach() for k, v in losses.items()}, gn, rate)

    def round_due(self, done: int, rounds: int, from_frac: float = 0.0) -> bool:
        """Whether round ``done + 1`` of ``rounds`` (e.g. DAgger) is due: the rounds are evenly spaced over the steps
        from ``from_frac`` of the run to its end, never while the budget is being calibrated."""
        s0 = int(from_frac * self.steps)
        return (0 <= done < rounds and self.calibrated
                and self.step >= s0 + (done + 1) * (self.steps - s0) // (rounds + 1))

    def eval_due(self) -> bool:
        s = self.step
        return (self.calibrated and s > (self.calibrate_steps if self.budget else 0) and s % self.eval_every == 0
                and self.steps - s >= self.eval_every // 2)

    def offer(self, step: int, key, state, **info) -> bool:
        if self.best is not None and key < self.best["key"]:
            return False
        self.best = {"step": step, "key": key, "state": state, **info}
        return True

    def final_losses(self, keys=("video", "action", "total")) -> dict:
        tail = self.history[-10:]
        return {k: sum(h[k] for h in tail) / len(tail) for k in keys}

    def timing(self) -> dict:
        return {"train": self.train_seconds(), **self.phases}

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
