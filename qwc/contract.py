"""The arch-plugin contract, checked: run every hook of an ArchPlugin on small inputs and report every violation.

``check_contract(plugin, model)`` returns a ContractReport that lists each violation with the hook it concerns and
the offending value; it never stops at the first one. What it checks:

- ``modes``: ModeSpecs with unique names whose methods exist (and trace with torch.fx);
- ``streams``: stream name -> a positive step count, and equal to the steps one policy call actually runs;
- ``candidate_linears``: every fqn resolves to an ``nn.Linear`` with the declared in/out features, modes are declared
  modes; every candidate runs in exactly the modes it declares, recorded with forward hooks on a real call of each
  mode (``example_inputs``) and on one policy call;
- ``groups`` (with and without ``exchangeable_depth``) admissible, ``value_pathways`` declared for every member of a
  shared_value_pathway group;
- ``blocks``: BlockDecls that hold every candidate Linear exactly once (qwc.arch.validate_blocks), each in a
  module of its own (BlockDecl.module or the common prefix of its Linears, qwc.offload.block_module_violations);
- ``block_program``, where overridden: on each mode's example_inputs, its enter and steps give every candidate Linear
  the method's inputs bit for bit, step k runs only its declared blocks' Linears, nothing writes into a carry
  (qwc.contract_blocks);
- ``policy``: every mode call runs inside the step context of its own mode and stream, and returns finite values;
- ``trajectory_obs``, ``loss``, ``calibration_set``: what the contract says they return (loss terms keyed by the
  plugin's own stream names as declared in ``loss_weights``, plus "total" = their weighted sum);
- ``calibration_schema``, where declared: the plugin's own ``calibration_set`` matches it (the check every compile
  runs on its calibration data, qwc.schema.check_calibration_schema);
- ``control_step_calls``, where overridden (``thorough`` only: ``qwc bench`` runs them, a compile does not): StepCalls
  of declared modes whose calls run inside their step context and return finite values;
- ``snapshot`` / ``restore``: a round trip is bit-identical and a restored copy shares no tensor with the snapshot.

``qwc check`` and ``qwc.testing.check_arch_plugin`` run all of it; ``qwc compile`` runs it before any pass, on the
model and calibration set it compiles (``require_contract``). The report types live in qwc.contract_report, the
checks that run hooks in qwc.contract_calls; this module holds the structural checks and runs them all.
"""
from __future__ import annotations

from torch import nn

from .arch import BlockDecl, GroupDecl, LinearSpec, ModeSpec, group_violations, validate_blocks
from .contract_blocks import check_block_programs
from .contract_calls import (_check_loss, _check_mode_membership, _check_obs, _check_policy, _check_snapshot,
                             _check_step_calls, _Recorder, _run_modes, check_calibration_set)
from .contract_report import ContractError, ContractReport, Violation, _Check, _close, _overrides
from .errors import CalibrationError, PluginError
from .offload import block_module_violations

__all__ = ["ContractError", "ContractReport", "Violation", "check_calibration_set", "check_contract",
           "check_structure", "require_contract"]


# --- structure: what the hooks declare --------------------------------------------------------------------------

def _check_modes(plugin, model, report: ContractReport, trace: bool) -> list[ModeSpec]:
    c = _Check(report)
    modes: list[ModeSpec] = []
    with c.hook("modes"):
        modes = list(plugin.modes(model))
    good = []
    for m in modes:
        if not isinstance(m, ModeSpec):
            report.add("modes", f"returned {m!r}, not a qwc.arch.ModeSpec")
            continue
        if any(g.name == m.name for g in good):
            report.add("modes", f"mode name {m.name!r} appears twice")
            continue
        if not callable(getattr(type(model), m.method, None)):
            report.add("modes", f"mode {m.name!r}: {type(model).__name__} has no method {m.method!r}"
                       f"{_close(m.method, [n for n in dir(type(model)) if not n.startswith('_')])}")
            continue
        if not isinstance(m.calls_per_policy_step, int) or m.calls_per_policy_step < 1:
            report.add("modes", f"mode {m.name!r}: calls_per_policy_step must be a positive int, got "
                       f"{m.calls_per_policy_step!r}")
        good.append(m)
    if trace:
        from .graph import trace_mode
        for m in good:
            try:
                trace_mode(model, m)
            except PluginError as exc:
                report.add("modes", str(exc))
    report.checked.append("modes")
    return good


def _check_streams(plugin, model, report: ContractReport) -> dict[str, int]:
    c = _Check(report)
    streams: dict = {}
    with c.hook("streams"):
        streams = dict(plugin.streams(model))
    good = {}
    for s, n in streams.items():
        if not isinstance(s, str) or not s:
            report.add("streams", f"stream name {s!r} is not a non-empty string")
        elif not isinstance(n, int) or isinstance(n, bool) or n < 1:
            report.add("streams", f"stream {s!r}: step count must be a positive int, got {n!r}")
        else:
            good[s] = n
    if not streams and not c.failed:
        report.add("streams", "declares no stream")
    report.checked.append("streams")
    return good


def _check_linears(plugin, model, modes: list[ModeSpec], report: ContractReport) -> dict[str, LinearSpec]:
    c = _Check(report)
    specs: list = []
    with c.hook("candidate_linears"):
        specs = list(plugin.candidate_linears(model))
    mode_names = {m.name for m in modes}
    all_linears = [n for n, mod in model.named_modules() if isinstance(mod, nn.Linear)]
    good: dict[str, LinearSpec] = {}
    for s in specs:
        if not isinstance(s, LinearSpec):
            report.add("candidate_linears", f"returned {s!r}, not a qwc.arch.LinearSpec")
            continue
        if s.fqn in good:
            report.add("candidate_linears", f"{s.fqn!r} is listed twice")
            continue
        try:
            mod = model.get_submodule(s.fqn)
        except AttributeError:
            report.add("candidate_linears", f"{s.fqn!r} is not a submodule of {type(model).__name__}"
                       f"{_close(s.fqn, all_linears)}")
            continue
        if not isinstance(mod, nn.Linear):
            report.add("candidate_linears", f"{s.fqn!r} is a {type(mod).__name__}, not an nn.Linear")
            continue
        if (s.in_features, s.out_features) != (mod.in_features, mod.out_features):
            report.add("candidate_linears", f"{s.fqn!r}: declared in/out features {s.in_features}/{s.out_features}, "
                       f"the module has {mod.in_features}/{mod.out_features}")
        bad_modes = [m for m in s.modes if m not in mode_names]
        if bad_modes:
            report.add("candidate_linears", f"{s.fqn!r} declares modes {bad_modes} that modes() does not declare "
                       f"(modes: {', '.join(sorted(mode_names))})")
        if not s.modes:
            report.add("candidate_linears", f"{s.fqn!r} declares no mode")
        good[s.fqn] = s
    if not specs and not c.failed:
        report.add("candidate_linears", "declares no candidate Linear")
    report.checked.append("candidate_linears")
    return good


def _check_groups(plugin, model, linears: dict[str, LinearSpec], report: ContractReport, both: bool) -> None:
    c = _Check(report)
    paths: dict = {}
    with c.hook("value_pathways"):
        paths = dict(plugin.value_pathways(model))
    for fqn in paths:
        if fqn not in linears:
            report.add("value_pathways", f"names {fqn!r}, which is not a candidate Linear{_close(fqn, linears)}")
    for exch in ((False, True) if both else (False,)):
        gc = _Check(report)
        groups: list = []
        with gc.hook("groups", f"with exchangeable_depth={exch}"):
            groups = list(plugin.groups(model, exchangeable_depth=exch))
        if gc.failed:
            continue
        bad = [g for g in groups if not isinstance(g, GroupDecl)]
        for g in bad:
            report.add("groups", f"returned {g!r}, not a qwc.arch.GroupDecl")
        groups = [g for g in groups if isinstance(g, GroupDecl)]
        suffix = " (exchangeable_depth=True)" if exch else ""
        missing_hook = False
        if not _overrides(plugin, "value_pathways"):
            needing = [g.id for g in groups if g.coupling == "shared_value_pathway"]
            if needing:
                missing_hook = True
                report.add("value_pathways", f"is not implemented, but the shared_value_pathway groups "
                           f"{', '.join(repr(i) for i in needing[:4])}{' ...' if len(needing) > 4 else ''} need the "
                           f"coordinate system of each member's input (fqn -> its name){suffix}")
        for hook, msg in group_violations(groups, linears, paths):
            if not (missing_hook and hook == "value_pathways"):   # said once above, naming the missing hook
                report.add(hook, msg + suffix)
    report.checked.append("groups")


def _check_blocks(plugin, model, linears: dict[str, LinearSpec], report: ContractReport) -> None:
    if any(v.hook == "candidate_linears" for v in report.violations):   # blocks are checked against the candidates
        report.not_checked.append("blocks (needs a valid candidate_linears)")
        return
    c = _Check(report)
    blocks: list = []
    with c.hook("blocks"):
        blocks = list(plugin.blocks(model))
    if c.failed:
        return
    for b in blocks:
        if not isinstance(b, BlockDecl):
            report.add("blocks", f"returned {b!r}, not a qwc.arch.BlockDecl")
    try:
        validate_blocks([b for b in blocks if isinstance(b, BlockDecl)], linears)
    except PluginError as exc:
        report.add("blocks", str(exc))
    else:       # each block's module (BlockDecl.module or the common prefix): what a GPU compile onloads as one
        for msg in block_module_violations(model, blocks):
            report.add("blocks", msg)
    report.checked.append("blocks")


# --- behaviour: what the hooks do on a real call ---------------------------------------------------------------
def check_contract(plugin, model: nn.Module, calibration: list[dict] | None = None, *, report: ContractReport | None
                   = None, thorough: bool = True) -> ContractReport:
    """Check ``plugin`` on ``model`` (a real, non-meta build). ``calibration``: the trajectories to run policy and
    loss on (default: ``calibration_set(model, 2, 0)``, which is then checked too). ``thorough`` also checks the
    exchangeable-depth groups, that every mode traces with torch.fx and an overridden ``control_step_calls``."""
    report = report or ContractReport(getattr(plugin, "name", type(plugin).__name__),
                                      str(getattr(model, "qwc_config", "?")))
    modes = _check_modes(plugin, model, report, trace=thorough)
    streams = _check_streams(plugin, model, report)
    linears = _check_linears(plugin, model, modes, report)
    _check_groups(plugin, model, linears, report, both=thorough)
    _check_blocks(plugin, model, linears, report)
    if calibration is None:
        calibration = check_calibration_set(plugin, model, report)
    ran_policy = False
    with _Recorder(model, modes) as rec:
        _run_modes(plugin, model, modes, report)
        obs = _check_obs(plugin, calibration[0], report) if calibration else None
        if obs is not None:
            _check_policy(plugin, model, obs, modes, streams, rec, report)
            ran_policy = "policy" in report.checked
        else:
            report.not_checked.append("policy, step contexts and streams() against the sampler (needs "
                                      "trajectory_obs of a calibration trajectory)")
    _check_mode_membership(linears, rec, report, ran_policy)
    check_block_programs(plugin, model, modes, linears, report)
    if thorough:        # qwc bench's calls, not the compile's: `qwc check` alone runs them
        _check_step_calls(plugin, model, modes, report)
    if calibration:
        _check_loss(plugin, model, calibration[0], streams, report)
    else:
        report.not_checked.append("loss (needs a calibration trajectory)")
    if obs is not None:
        _check_snapshot(plugin, model, obs, report)
    return report


def check_structure(plugin, model: nn.Module, report: ContractReport | None = None) -> ContractReport:
    """The declarations alone (modes, streams, candidate Linears, groups, value pathways, blocks): runs on a meta
    build."""
    report = report or ContractReport(plugin.name, str(getattr(model, "qwc_config", "?")))
    modes = _check_modes(plugin, model, report, trace=False)
    _check_streams(plugin, model, report)
    linears = _check_linears(plugin, model, modes, report)
    _check_groups(plugin, model, linears, report, both=True)
    _check_blocks(plugin, model, linears, report)
    return report


DATA_HOOKS = ("trajectory_obs", "policy", "loss")   # hooks that read a calibration trajectory


def require_contract(plugin, model: nn.Module, calibration: list[dict], data_source: str | None = None,
                     defer_numeric: bool = False) -> ContractReport:
    """The pre-compile check (``qwc compile`` runs it before any pass): raises ContractError listing every
    violation. With ``data_source`` (a user's calibration file), a data hook that raises on its first trajectory
    (a missing key, a wrong shape) is a CalibrationError about the data instead. With ``defer_numeric``, a report
    whose only violations are non-finite outputs is returned instead of raised: a checkpoint's extreme weights cause
    those, and the compile's extreme-value check names the Linear and row; the caller raises the report after it."""
    report = check_contract(plugin, model, calibration, thorough=False)
    if report.ok or (defer_numeric and all(v.numeric for v in report.violations)):
        return report
    data = [v for v in report.violations if v.hook in DATA_HOOKS and v.raised]
    if data_source and len(data) == len(report.violations):
        v = data[0]
        tid = calibration[0].get("id") if calibration else None
        through = "policy" if v.hook in ("trajectory_obs", "policy") else v.hook
        raise CalibrationError(f"calibration trajectory {tid} cannot run through {report.arch}.{through} (missing "
                               f"keys or wrong shapes in {data_source}?): {v.hook} raised {v.raised}")
    raise ContractError(report)
