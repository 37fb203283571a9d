"""Calibration statistics: run the D_cal trajectories through the model (every execution mode, every denoising
step) and collect, per context (Linear x mode; depth is part of the FQN) and per trajectory, the statistics the
passes need, on the quantizer-input coordinates the current plan defines ((x R) / s, before any permutation):

- energy z_i^(n)(c): mean over tokens of the squared transformed input           [N_traj, K]  per (fqn, mode)
- per-step energy (summed over trajectories) and token counts                     [steps, K]   per (fqn, mode)
- channel absmax over everything                                                   [K]          per (fqn, mode)
- the full input second moment E[x^T x] over all modes (for GPTQ; opt-in per layer) [K, K]       per fqn

Streaming: only running sums are kept, so memory is bounded by the statistics, not by the data. NaN or Inf in an
activation is a CalibrationError naming the context and the trajectory.

Block-sequential compilation (qwc.pipeline) collects the statistics of one compile unit at a time: every network
call of the D_cal sampler is recorded once (``record_calibration``: inputs, step context, trajectory, and how many
times each unit's Linears run in it), and ``Calibrator.run_recorded`` runs the recorded calls with hooks on the
unit's Linears only: a call of a mode with an arch block program only through the unit's block steps, from the
call's cached block boundary (qwc.blockcache), any other call replayed from its start and stopped right after the
unit's last Linear ran. Either way the Linear inputs are the ones the sampler produced, bit for bit, and they are
accumulated in the same order, so a unit's statistics equal the whole-model collection's.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import Callable

import torch
from tqdm.auto import tqdm

from . import runtime
from .device import accumulation_dtype, forward_precision, model_device, to_device
from .errors import CalibrationError
from .replay import RecordedCall, current_recorded_call, record_calls
from .finite import all_finite

Transform = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class CalibStats:
    trajectories: list[int]
    energy: dict[tuple[str, str], torch.Tensor] = field(default_factory=dict)        # [N, K]
    tokens: dict[tuple[str, str], torch.Tensor] = field(default_factory=dict)        # [N]
    step_energy: dict[tuple[str, str], dict[int, torch.Tensor]] = field(default_factory=dict)  # step -> [K] sum
    step_tokens: dict[tuple[str, str], dict[int, int]] = field(default_factory=dict)
    absmax: dict[tuple[str, str], torch.Tensor] = field(default_factory=dict)        # [K]
    hessian: dict[str, torch.Tensor] = field(default_factory=dict)                   # [K, K] mean of x^T x
    hessian_tokens: dict[str, int] = field(default_factory=dict)
    # per (fqn, mode), for the Linears with per-mode weight copies (each copy is fitted to its own mode's inputs)
    hessian_by_mode: dict[tuple[str, str], torch.Tensor] = field(default_factory=dict)
    hessian_tokens_by_mode: dict[tuple[str, str], int] = field(default_factory=dict)

    def contexts(self, fqn: str) -> list[tuple[str, str]]:
        return [c for c in self.energy if c[0] == fqn]

    def absmax_over_modes(self, fqn: str) -> torch.Tensor:
        return torch.stack([self.absmax[c] for c in self.contexts(fqn)]).amax(0)


class HessianTracker:
    """Counts the per-layer Hessian tensors of calibration statistics alive now and at most (a memory probe: with
    block-sequential compilation at most one compile unit's Hessians live at once)."""

    def __init__(self):
        self.alive = 0
        self.peak = 0

    def track(self, t: torch.Tensor) -> None:
        self.alive += 1
        self.peak = max(self.peak, self.alive)
        weakref.finalize(t, self._release)

    def _release(self) -> None:
        self.alive -= 1


def _accumulate(sums: dict, counts: dict, key, xtx: torch.Tensor, tokens: int, tracker=None) -> None:
    if key not in sums:
        sums[key] = torch.zeros_like(xtx)
        counts[key] = 0
        if tracker is not None:
            tracker.track(sums[key])
    sums[key] += xtx
    counts[key] += tokens


class _UnitDone(Exception):
    """Raised by a hook once the unit's last Linear of a replayed call ran: the rest of the call is not needed."""


@dataclass
class Recording:
    """The D_cal sampler's network calls, recorded once, and per call how many times each unit's Linears run."""
    trajectories: list[int]
    calls: list[RecordedCall]
    runs: list[dict[int, int]]        # call index -> {unit index: executions of that unit's Linears in the call}


def record_calibration(arch, model: torch.nn.Module, calibration: list[dict], unit_of: dict[str, int],
                       progress: bool = True, placement: str | None = None) -> Recording:
    """Run the sampler over every calibration trajectory once, recording each network call (qwc.replay, packed by
    the arch) and counting the executions of every unit's candidate Linears inside it. ``placement``: the device the
    recorded inputs are kept on ("cpu": a GPU compile's host; None: where the calls ran)."""
    runs: list[dict[int, int]] = []

    def count(fqn, unit):
        def hook(mod, inputs, output):
            i = current_recorded_call()
            if i is None:
                raise CalibrationError(f"candidate Linear {fqn} ran outside an execution-mode call of "
                                       f"{arch.name}: block-sequential calibration replays mode calls only")
            while len(runs) <= i:
                runs.append({})
            runs[i][unit] = runs[i].get(unit, 0) + 1
        return hook
    handles = [model.get_submodule(f).register_forward_hook(count(f, u)) for f, u in unit_of.items()]
    try:
        with record_calls(model, arch.modes(model), None, arch, placement=placement) as calls:
            _run_policy(arch, model, calibration, progress, "record")
    finally:
        for h in handles:
            h.remove()
    runs += [{} for _ in range(len(calls) - len(runs))]
    return Recording([int(t["id"]) for t in calibration], calls, runs)


def _run_policy(arch, model, calibration, progress, desc):
    dev = model_device(model)
    with torch.no_grad(), forward_precision(dev):
        for traj in tqdm(calibration, desc=desc, disable=not progress, leave=False):
            with runtime.trajectory_context(int(traj["id"])):
                try:
                    arch.policy(model, to_device(arch.trajectory_obs(traj), dev))
                except torch.OutOfMemoryError:
                    raise
                except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as exc:
                    raise CalibrationError(f"calibration trajectory {traj['id']} cannot run through "
                                           f"{arch.name}.policy (missing keys or wrong shapes?): "
                                           f"{type(exc).__name__}: {exc}") from exc


class Calibrator:
    def __init__(self, model: torch.nn.Module, fqns: list[str], transform: Callable[[str], Transform | None],
                 hessian_for: set[str] | None = None, progress: bool = True,
                 mode_hessian_for: set[str] | None = None, screen: Callable | None = None,
                 tracker: HessianTracker | None = None, hessian_dtype: torch.dtype | None = None):
        self.model, self.fqns, self.transform = model, fqns, transform
        self.hessian_dtype = hessian_dtype    # None: the device's accumulation dtype (float64 on the CPU)
        self.screen = screen      # screen(fqn, raw [T, K], transformed [T, K], mode, where): qwc.extremes
        self.hessian_for = hessian_for or set()
        self.mode_hessian_for = mode_hessian_for or set()
        self.progress = progress
        self.tracker = tracker

    def run(self, arch, calibration: list[dict]) -> CalibStats:
        """The statistics of ``fqns`` from one run of the sampler over the calibration set."""
        ids = [int(t["id"]) for t in calibration]
        stats, handles = self._hooks(ids)
        try:
            _run_policy(arch, self.model, calibration, self.progress, "calibrate")
        finally:
            for h in handles:
                h.remove()
        return self._finish(stats, ids)

    def run_recorded(self, rec: Recording, unit: int, cursor=None) -> CalibStats:
        """The statistics of ``fqns`` (the Linears of unit ``unit``) from the recorded calls that run them: with a
        ``cursor`` (qwc.blockcache.BlockCursor), a call of a mode with a block program runs only its block steps
        from its cached block boundary through the unit's last step; any other call is replayed from its start and
        stopped after its last execution of one of the unit's Linears."""
        ids = rec.trajectories
        stats, handles = self._hooks(ids)
        left = [0]
        stopping = [True]

        def stop(mod, inputs, output):
            left[0] -= 1
            if left[0] == 0 and stopping[0]:
                raise _UnitDone
        handles += [self.model.get_submodule(f).register_forward_hook(stop) for f in self.fqns]
        try:
            with torch.no_grad(), forward_precision(model_device(self.model)):
                for i, c in enumerate(tqdm(rec.calls, desc="calibrate", disable=not self.progress, leave=False)):
                    left[0] = rec.runs[i].get(unit, 0)
                    if left[0] == 0:
                        continue
                    with runtime.trajectory_context(c.trajectory), \
                            runtime.step_context(c.mode, c.stream, c.step):
                        stopping[0] = cursor is None or not cursor.programmed(i)
                        try:
                            if not stopping[0]:
                                cursor.run(i, unit)
                                if left[0] == 0:
                                    continue
                                raise CalibrationError(
                                    f"recorded call #{i} ({c.mode}, step {c.step}, trajectory {c.trajectory}) ran "
                                    f"the unit's Linears {rec.runs[i][unit] - left[0]} times in its block program's "
                                    f"steps, {rec.runs[i][unit]} times when recorded: the arch's block_program "
                                    f"does not run the blocks its mode runs")
                            getattr(self.model, c.method)(*c.snapshot())
                        except _UnitDone:
                            continue
                        except torch.OutOfMemoryError:
                            raise
                        except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as exc:
                            raise CalibrationError(f"replaying recorded call #{i} ({c.mode}, step {c.step}, "
                                                   f"trajectory {c.trajectory}) failed: {type(exc).__name__}: "
                                                   f"{exc}") from exc
                    raise CalibrationError(f"recorded call #{i} ({c.mode}, step {c.step}, trajectory "
                                           f"{c.trajectory}) ran the unit's Linears fewer times on replay than "
                                           f"when recorded: the call is not a function of its recorded inputs")
        finally:
            for h in handles:
                h.remove()
        return self._finish(stats, ids)

    def _hooks(self, ids: list[int]):
        stats = CalibStats(trajectories=ids)
        row = {tid: n for n, tid in enumerate(ids)}
        n_traj = len(ids)
        handles = []
        transforms = {f: self.transform(f) for f in self.fqns}
        dev = model_device(self.model)
        acc = accumulation_dtype(dev)     # float64 on the CPU (as always), fp32 on a GPU
        hdt = self.hessian_dtype or acc

        def hook_for(fqn):
            def hook(mod, inputs):
                # the forward may run under bf16 autocast (a GPU compile): the statistics never do, or the online
                # rotation's GEMM and x^T x would run, and the Hessian sums accumulate, in bf16
                if torch.is_autocast_enabled(inputs[0].device.type):
                    with torch.autocast(inputs[0].device.type, enabled=False):
                        return collect(mod, inputs)
                return collect(mod, inputs)

            def collect(mod, inputs):
                ctx = runtime.current()
                if ctx is None:
                    raise CalibrationError(f"Linear {fqn} ran outside a step context during calibration")
                tid = runtime.current_trajectory()
                x = inputs[0].detach().reshape(-1, inputs[0].shape[-1]).float()
                if not all_finite(x):
                    raise CalibrationError(f"NaN or Inf in the input of {fqn} (mode {ctx.mode}, step {ctx.step}) on "
                                           f"calibration trajectory {tid}")
                raw = x
                t = transforms[fqn]
                if t is not None:
                    x = t(x)
                if self.screen is not None:
                    self.screen(fqn, raw, x, ctx.mode, f"calibration trajectory {tid} (mode {ctx.mode}, step "
                                                      f"{ctx.step})")
                key = (fqn, ctx.mode)
                k = x.shape[1]
                if key not in stats.energy:
                    stats.energy[key] = torch.zeros(n_traj, k, dtype=acc, device=x.device)
                    stats.tokens[key] = torch.zeros(n_traj, dtype=torch.float64)
                    stats.absmax[key] = torch.zeros(k, device=x.device)
                    stats.step_energy[key], stats.step_tokens[key] = {}, {}
                xa = x.to(acc)
                sq = xa.pow(2).sum(0)
                stats.energy[key][row[tid]] += sq
                stats.tokens[key][row[tid]] += x.shape[0]
                se = stats.step_energy[key]
                se[ctx.step] = se.get(ctx.step, 0) + sq
                stats.step_tokens[key][ctx.step] = stats.step_tokens[key].get(ctx.step, 0) + x.shape[0]
                torch.maximum(stats.absmax[key], x.abs().amax(0), out=stats.absmax[key])
                if fqn in self.hessian_for or fqn in self.mode_hessian_for:
                    xh = xa if hdt == acc else x.to(hdt)
                    xtx = xh.T @ xh
                    if fqn in self.hessian_for:
                        _accumulate(stats.hessian, stats.hessian_tokens, fqn, xtx, x.shape[0], self.tracker)
                    if fqn in self.mode_hessian_for:
                        _accumulate(stats.hessian_by_mode, stats.hessian_tokens_by_mode, key, xtx, x.shape[0],
                                    self.tracker)
            return hook

        for fqn in self.fqns:
            handles.append(self.model.get_submodule(fqn).register_forward_pre_hook(hook_for(fqn)))
        return stats, handles

    def _finish(self, stats: CalibStats, ids: list[int]) -> CalibStats:
        missing = [f for f in self.fqns if not stats.contexts(f)]
        if missing:
            raise CalibrationError(f"{len(missing)} candidate Linears never ran during calibration, e.g. {missing[:3]}")
        for key in stats.energy:
            tok = stats.tokens[key]
            if (tok == 0).any():
                bad = [ids[i] for i in torch.nonzero(tok == 0).flatten().tolist()]
                raise CalibrationError(f"context {key} saw no tokens on trajectories {bad[:5]}")
            # the per-context statistics go to the CPU in float64 (what the passes read); Hessians stay on the device
            stats.energy[key] = stats.energy[key].double().cpu() / tok[:, None]
            stats.step_energy[key] = {s: e.double().cpu() for s, e in stats.step_energy[key].items()}
            stats.absmax[key] = stats.absmax[key].cpu()
        for fqn in stats.hessian:
            stats.hessian[fqn] /= stats.hessian_tokens[fqn]
        for key in stats.hessian_by_mode:
            stats.hessian_by_mode[key] /= stats.hessian_tokens_by_mode[key]
        return stats
