"""schedule: a step-indexed precision schedule per stream, with fixed-intervention replay auditing (paper 3.3).

In K protected steps of the stream's T denoising steps the target Linears (those running A4 -- nvfp4 or int4_g128
activations -- in this stream's modes) run A8 (``protected``: FP8 activations by default, int8 for the INT baselines);
the other steps run A4. Profiles share l_t(x_t; a) = ||f_a(x_t) - f_fp(x_t)||^2:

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
from qwc.pipeline import MAX_REPEATS, CompileState, Pass, check_range
from qwc.replay import record_calls, replay

METHODS = ("synthetic", "observational", "replay")
A4_FORMATS = ("nvfp4", "int4_g128")


def topk_steps(profile: list[float], k: int) -> list[int]:
    order = sorted(range(len(profile)), key=lambda t: (-profile[t], t))
    return sorted(order[:k])


@dataclass(frozen=True)
class Schedule(Pass):
    name = "schedule"
    keeps_weights = True
    requires = ("formats",)
    provides = ("schedule",)
    stream: str = "default"   # a stream name, or "default": every stream the arch protects by default
    k: int = 0                # protected steps; 0 = the arch's default for that stream
    protected: str = "fp8_e4m3"
    method: str = "replay"
    task: str = ""            # closed-loop task for rollouts and the audit ("" = the benchmark's default)
    protocol_seed: int = 42
    rollouts: int = 32        # |D_prof|
    val_episodes: int = 64    # |D_val| used by the audit

    def emulated_models(self) -> int:
        # synthetic: q0; observational: q0 and q_inc; replay: q0 and an audit model, the next built while the last
        # is alive (all of one Emulation: the stored tensors and the decoded cache once)
        return {"synthetic": 1, "observational": 2}.get(self.method, 3)

    def __post_init__(self):
        if self.method not in METHODS:
            raise PipelineError(f"schedule: unknown method {self.method!r} (known: {', '.join(METHODS)})")
        if self.k < 0:
            raise PipelineError(f"schedule: k={self.k} must be positive (0 = the arch's default)")
        check_range("schedule", "rollouts", self.rollouts, 1, MAX_REPEATS)
        check_range("schedule", "val_episodes", self.val_episodes, 1, MAX_REPEATS)
        check_range("schedule", "protocol_seed", self.protocol_seed, 0)
        from qwc.plan import ACTIVATION_FORMATS
        if self.protected not in ACTIVATION_FORMATS:
            raise PipelineError(f"schedule: protected={self.protected!r} is not an activation format (known: "
                                f"{', '.join(ACTIVATION_FORMATS)})")

    # -- helpers ------------------------------------------------------------------------------------------------
    def _env(self, state):
        """The compile benchmark's closed loop (qwc.benchmark: rollouts and data roles of the benchmark plugin)."""
        bench = state.benchmark
        missing = [h for h in ("closed_loop", "data_roles") if not callable(getattr(bench, h, None))]
        if missing:
            config = getattr(state.model, "qwc_config", None)
            has = f"benchmark {bench.name!r} has no hooks {', '.join(missing)}" if bench is not None else \
                "no benchmark supports it (qwc plugins lists the benchmarks and their arch configs)"
            raise PipelineError(f"schedule{{method={self.method}}} needs closed-loop rollouts, but for arch "
                                f"{state.arch.name!r} config {config!r} {has}; use method=synthetic (recipe "
                                f"quantwams-synthetic) or --calib with a benchmark that supports it")
        return lambda model, seeds, task: bench.closed_loop(state.arch, model, seeds, task)

    def _rollout_calls(self, state, model, seeds, mode_specs, stream):
        """The rollout's calls of ``stream``, each with the model's own output kept (replay's ``outputs_of``)."""
        with record_calls(model, mode_specs, {stream}, state.arch, keep_outputs=True) as calls:
            self._env(state)(model, seeds, self.task or None)
        return calls

    def plan_streams(self, state) -> dict[str, int]:
        defaults = state.arch.schedule_defaults(state.model)
        if self.stream == "default":
            return dict(defaults) if self.k == 0 else {s: self.k for s in defaults}
        if self.k == 0 and self.stream not in defaults:
            raise PipelineError(f"schedule: arch {state.arch.name!r} has no default k for stream {self.stream!r}")
        return {self.stream: self.k or defaults[self.stream]}

    def run(self, state: CompileState) -> None:
        if self.method != "synthetic":
            self._env(state)      # fail before any profiling work
        for stream, k in self.plan_streams(state).items():
            self.run_stream(state, stream, k)

    def run_stream(self, state: CompileState, stream: str, k: int) -> None:
        plan = state.plan
        if stream not in plan.schedules:
            raise PipelineError(f"schedule: unknown stream {stream!r} (streams: {', '.join(plan.schedules)})")
        sched = plan.schedules[stream]
        if k > sched.steps:
            raise PipelineError(f"schedule: k={k} is above the {stream} stream's {sched.steps} steps")
        modes = [m for m in state.arch.modes(state.model) if m.stream == stream]
        mode_names = {m.name for m in modes}
        targets = [f for f, lp in plan.layers.items() if lp.a_format in A4_FORMATS and set(lp.modes) & mode_names]
        if not targets:
            raise PipelineError(f"schedule: no NVFP4-activation (or int4_g128-activation) Linear runs in the "
                                f"{stream} stream")
        # the planned Linears lowered once (qwc.emulation): q0 and every trial schedule share their stored tensors and
        # decoded layers; each model shares every other tensor with the FP model
        emu = state.emulation()
        q0 = emu.model()
        fp = state.model
        # synthetic profile: open-loop FP sampler states on D_cal (the calls recorded once for calibration)
        methods = {m.method for m in modes}
        calls = [c for c in state.recording().calls if c.stream == stream and c.method in methods]
        s_syn = replay(calls, q0, fp, stream, sched.steps)
        incumbent = topk_steps(s_syn, k)
        ev = {"targets": len(targets), "S_syn": s_syn, "incumbent": incumbent}
        chosen, how = incumbent, "synthetic"
        if self.method != "synthetic":
            roles = state.benchmark.data_roles(self.protocol_seed, n_prof=self.rollouts, n_val=self.val_episodes)
            ev["protocol_seed"] = self.protocol_seed
            if self.method == "observational":
                q_inc = emu.model(protect=(stream, incumbent, self.protected, targets))
                obs_calls = self._rollout_calls(state, q_inc, roles.prof, modes, stream)
                s_obs = replay(obs_calls, q_inc, fp, stream, sched.steps, outputs_of="q")
                chosen, how = topk_steps(s_obs, k), "observational"
                ev["S_obs"] = s_obs
            else:
                fp_calls = self._rollout_calls(state, fp, roles.prof, modes, stream)
                s_rep = replay(fp_calls, q0, fp, stream, sched.steps, outputs_of="fp")
                q0_calls = self._rollout_calls(state, q0, roles.prof, modes, stream)
                s_rep_q0 = replay(q0_calls, q0, fp, stream, sched.steps, outputs_of="q")
                t_replay = topk_steps(s_rep, k)
                ev.update({"S_replay": s_rep, "S_replay_lowbit_states": s_rep_q0,
                           "delta_prof": [abs(a - b) for a, b in zip(s_rep, s_rep_q0)], "T_replay": t_replay,
                           "recorded_states": len(fp_calls)})
                if t_replay == incumbent:
                    chosen, how = incumbent, "replay"
                    ev["audit"] = {"decision": "replay top-K equals the incumbent: nothing to validate"}
                else:
                    succ = {}
                    for name, steps in (("incumbent", incumbent), ("replay", t_replay)):
                        qm = emu.model(protect=(stream, steps, self.protected, targets))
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
        for stream, k in self.plan_streams(state).items():
            s = state.plan.schedules[stream]
            if len(s.protected_steps) != k:
                raise PipelineError(f"schedule: {stream} has {len(s.protected_steps)} protected steps, the recipe "
                                    f"fixes {k}")
