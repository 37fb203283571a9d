"""schedule: a step-indexed precision schedule per stream, with fixed-intervention replay auditing (paper 3.3).

In K protected steps of the stream's T denoising steps the target Linears (those running A4 in this stream's modes)
run A8 (FP8 activations); the other steps run A4. Profiles share l_t(x_t; a) = ||f_a(x_t) - f_fp(x_t)||^2:

- synthetic: open-loop states, the FP sampler's own denoising states on the D_cal observations;
- observational: states from closed-loop rollouts under the incumbent schedule q, scored under q (self-masked);
- replay (default): every recorded state of FP rollouts on D_prof scored under the unprotected all-low-bit q0, the
  complete snapshot restored before each branch (qwc.replay), RNG seeds matched (same recorded inputs to both).

For method=replay the audit is pre-specified: T_replay = TopK S_replay replaces the incumbent (the synthetic TopK,
same levels and counts) only if it wins on D_val closed-loop success; a tie keeps the incumbent. Nothing touches
D_test. The shift diagnostic Delta_prof(t) = |S_replay on FP states - S_replay on all-low-bit rollout states|.
"""
from __future__ import annotations

from dataclasses import dataclass

from qwc.errors import PipelineError
from qwc.pipeline import CompileState, Pass
from qwc.replay import record_calls, replay

METHODS = ("synthetic", "observational", "replay")


def topk_steps(profile: list[float], k: int) -> list[int]:
    order = sorted(range(len(profile)), key=lambda t: (-profile[t], t))
    return sorted(order[:k])


@dataclass(frozen=True)
class Schedule(Pass):
    name = "schedule"
    requires = ("formats",)
    provides = ("schedule",)
    stream: str = "action"
    k: int = 1
    protected: str = "fp8_e4m3"
    method: str = "replay"
    task: str = ""            # closed-loop task for rollouts and the audit ("" = the arch's default)
    protocol_seed: int = 42
    rollouts: int = 32        # |D_prof|
    val_episodes: int = 64    # |D_val| used by the audit

    def __post_init__(self):
        if self.method not in METHODS:
            raise PipelineError(f"schedule: unknown method {self.method!r} (known: {', '.join(METHODS)})")
        if self.k < 1:
            raise PipelineError(f"schedule: k={self.k} must be at least 1")

    # -- helpers ------------------------------------------------------------------------------------------------
    def _env(self, state):
        env = getattr(state.arch, "closed_loop", None)
        if env is None:
            raise PipelineError(f"schedule{{method={self.method}}} needs closed-loop rollouts, but arch "
                                f"{state.arch.name!r} has no rollout environment (use method=synthetic)")
        return env

    def _rollout_calls(self, state, model, seeds, mode_specs):
        with record_calls(model, mode_specs, {self.stream}) as calls:
            self._env(state)(model, seeds, self.task or None)
        return calls

    def run(self, state: CompileState) -> None:
        plan = state.plan
        if self.stream not in plan.schedules:
            raise PipelineError(f"schedule: unknown stream {self.stream!r} (streams: {', '.join(plan.schedules)})")
        sched = plan.schedules[self.stream]
        if self.k > sched.steps:
            raise PipelineError(f"schedule: k={self.k} is above the {self.stream} stream's {sched.steps} steps")
        modes = [m for m in state.arch.modes(state.model) if m.stream == self.stream]
        mode_names = {m.name for m in modes}
        targets = [f for f, lp in plan.layers.items() if lp.a_format == "nvfp4" and set(lp.modes) & mode_names]
        if not targets:
            raise PipelineError(f"schedule: no NVFP4-activation Linear runs in the {self.stream} stream")
        q0 = state.emulated_model()
        fp = state.model
        # synthetic profile: open-loop FP sampler states on D_cal
        with record_calls(fp, modes, {self.stream}) as calls:
            for traj in state.bar(state.calibration, desc="profile (synthetic)"):
                state.arch.policy(fp, state.arch.trajectory_obs(traj))
        s_syn = replay(calls, q0, fp, self.stream, sched.steps)
        incumbent = topk_steps(s_syn, self.k)
        ev = {"targets": len(targets), "S_syn": s_syn, "incumbent": incumbent}
        chosen, how = incumbent, "synthetic"
        if self.method != "synthetic":
            roles = state.arch.benchmark_roles(self.protocol_seed, n_prof=self.rollouts, n_val=self.val_episodes)
            ev["protocol_seed"] = self.protocol_seed
            if self.method == "observational":
                q_inc = state.emulated_model(protect=(self.stream, incumbent, self.protected, targets))
                obs_calls = self._rollout_calls(state, q_inc, roles.prof, modes)
                s_obs = replay(obs_calls, q_inc, fp, self.stream, sched.steps)
                chosen, how = topk_steps(s_obs, self.k), "observational"
                ev["S_obs"] = s_obs
            else:
                fp_calls = self._rollout_calls(state, fp, roles.prof, modes)
                s_rep = replay(fp_calls, q0, fp, self.stream, sched.steps)
                q0_calls = self._rollout_calls(state, q0, roles.prof, modes)
                s_rep_q0 = replay(q0_calls, q0, fp, self.stream, sched.steps)
                t_replay = topk_steps(s_rep, self.k)
                ev.update({"S_replay": s_rep, "S_replay_lowbit_states": s_rep_q0,
                           "delta_prof": [abs(a - b) for a, b in zip(s_rep, s_rep_q0)], "T_replay": t_replay,
                           "recorded_states": len(fp_calls)})
                if t_replay == incumbent:
                    chosen, how = incumbent, "replay"
                    ev["audit"] = {"decision": "replay top-K equals the incumbent: nothing to validate"}
                else:
                    succ = {}
                    for name, steps in (("incumbent", incumbent), ("replay", t_replay)):
                        qm = state.emulated_model(protect=(self.stream, steps, self.protected, targets))
                        succ[name] = float(self._env(state)(qm, roles.val, self.task or None).mean())
                    accept = succ["replay"] > succ["incumbent"]
                    chosen, how = (t_replay, "replay") if accept else (incumbent, "synthetic (replay rejected)")
                    ev["audit"] = {"val_episodes": len(roles.val), "val_success": succ,
                                   "decision": "accepted" if accept else "rejected (a tie keeps the incumbent)"}
        for f in targets:
            plan.layers[f].a_format_protected = self.protected
        sched.protected_steps, sched.protected_format, sched.method = chosen, self.protected, how
        sched.evidence = ev

    def verify(self, state: CompileState) -> None:
        s = state.plan.schedules[self.stream]
        if len(s.protected_steps) != self.k:
            raise PipelineError(f"schedule: {len(s.protected_steps)} protected steps, the recipe fixes {self.k}")
