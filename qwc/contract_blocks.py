"""The contract check of ``ArchPlugin.block_program`` (qwc.arch.BlockProgram), where a plugin overrides it: for each
mode with a program, on the mode's ``example_inputs``, the program's ``enter`` and steps must give every candidate
Linear, in order and bit for bit, the inputs the mode's method gives it; ``enter`` runs no candidate Linear, step k
only the Linears of its declared blocks, and neither writes into its inputs (block-boundary caching reuses a carry
for every calibration of a unit, qwc.blockcache)."""
from __future__ import annotations

import torch
from torch.utils._pytree import tree_flatten

from . import runtime
from .arch import BlockProgram, LinearSpec, ModeSpec
from .contract_report import ContractReport, _Check, _overrides
from .replay import SnapshotStore


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal shape, dtype and values, a NaN matching a NaN: weights that overflow make both runs NaN at the same
    places, and that is the numeric check's to report (deferred in a compile), not a program that differs."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if not a.is_floating_point():
        return torch.equal(a, b)
    return bool(((a == b) | (a.isnan() & b.isnan())).all())


def _tensor_versions(x) -> list[tuple[torch.Tensor, int]]:
    from .contract_calls import _tensors_deep
    return [(t, t._version) for t in _tensors_deep(x)]


def check_block_programs(plugin, model, modes: list[ModeSpec], linears: dict[str, LinearSpec],
                         report: ContractReport) -> None:
    if not _overrides(plugin, "block_program"):
        return
    if any(v.hook in ("candidate_linears", "blocks") for v in report.violations):
        report.not_checked.append("block_program (needs valid candidate_linears and blocks)")
        return
    c = _Check(report)
    with c.hook("blocks"):
        declared = {b.name: set(b.fqns) for b in plugin.blocks(model)}
    if c.failed:
        return
    for m in modes:
        c = _Check(report)
        prog = None
        with c.hook("block_program", f"for mode {m.name!r}"):
            prog = plugin.block_program(model, m.name)
        if c.failed or prog is None:
            continue
        if not isinstance(prog, BlockProgram):
            report.add("block_program", f"mode {m.name!r}: returned {prog!r:.80}, not a qwc.arch.BlockProgram")
            continue
        unknown = sorted({b for bs in prog.blocks for b in bs if b not in declared})
        if unknown:
            report.add("block_program", f"mode {m.name!r}: steps name blocks {unknown[:3]} that blocks() does not "
                       f"declare (blocks: {', '.join(list(declared)[:4])} ...)")
            continue
        with c.hook("example_inputs", f"for mode {m.name!r}"):
            args = plugin.example_inputs(model, m.name, batch=1, seed=0)
        if c.failed:
            continue
        _check_one(plugin, model, m, prog, args, declared, linears, report)
    report.checked.append("block_program")


def _check_one(plugin, model, m: ModeSpec, prog: BlockProgram, args, declared, linears, report) -> None:
    seen: list[tuple[str, torch.Tensor]] = []     # the method's (fqn, input), in execution order
    where: list = ["method"]
    problems: list[str] = []
    pos: dict[str, int] = {}                      # fqn -> inputs of it the program gave so far
    by_fqn: dict[str, list[torch.Tensor]] = {}

    def hook_for(fqn):
        def hook(mod, inputs):
            x = inputs[0].detach()
            if where[0] == "method":
                seen.append((fqn, x.clone()))
                return
            k = where[0]
            if k == "enter":
                problems.append(f"{fqn} ran in enter, which runs no candidate Linear")
            elif fqn not in set().union(*(declared[b] for b in prog.blocks[k])):
                problems.append(f"{fqn} ran in step {k}, which declares blocks {list(prog.blocks[k])}")
            n = pos.get(fqn, 0)
            pos[fqn] = n + 1
            ref = by_fqn.get(fqn, [])
            if n >= len(ref):
                problems.append(f"{fqn} ran {n + 1} times in the program, {len(ref)} times in the method")
            elif not _same(ref[n], x):
                problems.append(f"{fqn}: input #{n} in the program differs from the method's")
        return hook
    handles = [model.get_submodule(f).register_forward_pre_hook(hook_for(f)) for f in linears]
    c = _Check(report)
    try:
        with torch.no_grad(), runtime.step_context(m.name, m.stream, 0):
            with c.hook("modes", f"when mode {m.name!r} ran on example_inputs"):
                getattr(model, m.method)(*args)
            if c.failed:
                return
            for fqn, x in seen:
                by_fqn.setdefault(fqn, []).append(x)
            with c.hook("pack_call_args", f"for mode {m.name!r}"):
                packed = plugin.pack_call_args(m.name, args, SnapshotStore())
            if c.failed:
                return
            before = _tensor_versions(packed)
            where[0] = "enter"
            with c.hook("block_program", f"mode {m.name!r}: enter on example_inputs"):
                carry = prog.enter(*packed)
                for k in range(len(prog.blocks)):
                    versions = tree_flatten(carry)[0]
                    versions = [(t, t._version) for t in versions if isinstance(t, torch.Tensor)]
                    where[0] = k
                    carry = prog.step(k, carry)
                    if any(t._version != v for t, v in versions):
                        problems.append(f"step {k} writes into a tensor of its carry (a cached carry is reused)")
                if any(t._version != v for t, v in before):
                    problems.append("the program writes into the call's arguments")
            if c.failed:
                return
    finally:
        for h in handles:
            h.remove()
    short = [f for f, xs in by_fqn.items() if pos.get(f, 0) < len(xs)]
    if short:
        problems.append(f"{len(short)} candidate Linears run fewer times in the program than in the method, e.g. "
                        f"{short[0]} ({pos.get(short[0], 0)} vs {len(by_fqn[short[0]])})")
    for p in dict.fromkeys(problems):       # each problem once, in order
        report.add("block_program", f"mode {m.name!r}: {p}")
