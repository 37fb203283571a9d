"""The architecture-plugin contract: what the core needs to know about a WAM, and nothing about any particular one.

A plugin describes its model (configs, build, checkpoint loading), its execution modes (each one a method of the
model that torch.fx can trace), its streams and their denoising steps, the candidate Linears, the coordinate-admissible
groups (paper section 3.1), the co-training loss, the sampler and rollout-state snapshots.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import nn

from .errors import AdmissibilityError, PluginError


@dataclass(frozen=True)
class ModeSpec:
    """An execution mode: one method of the model that is traced and quantized as a unit."""
    name: str            # e.g. "video_prefill"
    method: str          # name of the model method that runs it (fx-traceable)
    stream: str          # the stream whose step schedule applies while it runs
    calls_per_policy_step: int = 1  # deployment exposure: network calls of this mode per policy call


@dataclass(frozen=True)
class StepCall:
    """One network call of a control step with fixed inputs (what ``qwc bench`` times): ``method`` of the model,
    run with ``args`` inside ``step_context(mode, stream, step)``."""
    mode: str
    stream: str
    step: int
    method: str
    args: tuple


@dataclass(frozen=True)
class LinearSpec:
    """A candidate Linear: a quantization target with the contexts it runs in."""
    fqn: str
    stream: str          # owning stream ("video", "action"; "shared" for a shared backbone)
    in_features: int
    out_features: int
    modes: tuple[str, ...]
    depth: int | None    # block index, None outside the block stack
    role: str            # e.g. "self_attn.q", "ffn.0": the Linear's position inside a block


@dataclass(frozen=True)
class GroupDecl:
    """A declared coordinate-admissible group of contexts (fqn, mode) whose quantizer inputs share one basis.

    ``coupling`` names why the members share coordinates:
      - "same_linear": the contexts are modes of one physical Linear (same input columns).
      - "shared_value_pathway": different Linears reading the same attention-output coordinates (Fast-WAM paired o).
      - "same_role_across_depth": one role (e.g. ffn.0) of one stream at every depth; needs exchangeable_depth.
      - "single": one Linear on its own.
    ``exchangeable_depth`` is the separate, explicit assumption that pools across depth; never implied.
    """
    id: str
    members: tuple[tuple[str, str], ...]   # (fqn, mode)
    coupling: str
    exchangeable_depth: bool = False

    @property
    def fqns(self) -> tuple[str, ...]:
        seen: dict[str, None] = {}
        for fqn, _ in self.members:
            seen.setdefault(fqn, None)
        return tuple(seen)


@dataclass(frozen=True)
class BlockDecl:
    """A block of the model for block-sequential compilation: a name and the candidate Linears it holds.

    Blocks are declared in execution order (a block's inputs are computed by the blocks before it). The compiler
    calibrates, transforms and rounds one compile unit at a time: a block, or the blocks a declared group spans
    (e.g. Fast-WAM's paired attn.o of the two experts' block i), merged (see ``compile_units``).

    ``module``: the fqn of the submodule that holds the block (what a GPU compile onloads as one, qwc.offload);
    None (the default): the longest common module prefix of ``fqns`` (e.g. ``blocks.3`` for ``blocks.3.attn1.to_q``
    and ``blocks.3.ffn.net.2``). ``qwc check`` verifies that it exists, holds every Linear of the block and overlaps
    no other block's module.
    """
    name: str
    fqns: tuple[str, ...]
    module: str | None = None


@dataclass(frozen=True)
class BlockProgram:
    """How one execution mode's method runs its blocks: what block-boundary caching of calibration inputs replays
    (qwc.blockcache). ``ArchPlugin.block_program`` returns one per mode, or None.

    ``enter(*args) -> carry``: the method's work before its first block, on the call's arguments as
    ``pack_call_args`` stores them (packed leaves as they are: the program reads its own packed forms); no candidate
    Linear runs in it. ``step(k, carry) -> carry``: block step k (0 .. len(blocks) - 1), a pure function of the
    carry (it writes into none of its tensors). ``blocks[k]``: the names of the declared blocks (``ArchPlugin.blocks``)
    whose candidate Linears step k runs. Together they give every candidate Linear, in order and bit for bit, the
    inputs the method gives it (``qwc check`` and every compile verify it on ``example_inputs``); the method's work
    after its last block (heads) is not part of it. The carry should hold only what later steps read, compactly (the
    compiler keeps one per recorded calibration call): its tensors are the leaves of tuples, lists and dicts; other
    objects (e.g. a packed argument) are kept as they are.
    """
    enter: Callable[..., Any]
    step: Callable[[int, Any], Any]
    blocks: tuple[tuple[str, ...], ...]


def validate_blocks(blocks: list[BlockDecl], linears: dict[str, "LinearSpec"]) -> None:
    """Every candidate Linear in exactly one block, block names unique, no block empty."""
    owner: dict[str, str] = {}
    names: set[str] = set()
    for b in blocks:
        if b.name in names:
            raise PluginError(f"block {b.name!r} is declared twice")
        names.add(b.name)
        if not b.fqns:
            raise PluginError(f"block {b.name!r} holds no candidate Linear")
        for fqn in b.fqns:
            if fqn not in linears:
                raise PluginError(f"block {b.name!r}: {fqn!r} is not a candidate Linear")
            if fqn in owner:
                raise PluginError(f"candidate Linear {fqn!r} is in two blocks: {owner[fqn]!r} and {b.name!r}")
            owner[fqn] = b.name
    missing = [f for f in linears if f not in owner]
    if missing:
        raise PluginError(f"{len(missing)} candidate Linears belong to no block, e.g. {missing[:3]}")


def compile_units(blocks: list[BlockDecl], groups: list["GroupDecl"]) -> list[BlockDecl]:
    """The units the compiler works on, in block order: each block, except that the blocks a group's members span
    are merged into one unit (named ``a+b``; it takes the position of its first block), because a group's decision
    (one outlier mask, one rotation) needs every member's statistics at once."""
    block_of = {f: i for i, b in enumerate(blocks) for f in b.fqns}
    parent = list(range(len(blocks)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    for g in groups:
        idx = sorted({block_of[f] for f in g.fqns})
        for j in idx[1:]:
            a, b = find(idx[0]), find(j)
            parent[max(a, b)] = min(a, b)
    units: dict[int, list[int]] = {}
    for i in range(len(blocks)):
        units.setdefault(find(i), []).append(i)
    return [BlockDecl("+".join(blocks[i].name for i in members), sum((blocks[i].fqns for i in members), ()))
            for _, members in sorted(units.items())]


@dataclass(frozen=True)
class CalibField:
    """One field of a calibration trajectory (ArchPlugin.calibration_schema).

    ``kind`` "tensor": a torch.Tensor of ``dtype`` whose ``shape`` lists ints, symbols ("P": any size >= 1, the same
    in every field of one trajectory) or multiples ("k*4": 4 times a symbol k >= 1); "int" / "str": a Python int /
    str, equal to ``value`` where that is given. ``required`` False: the field may be absent."""
    kind: str = "tensor"
    shape: tuple = ()
    dtype: torch.dtype = torch.float32
    value: Any = None
    required: bool = True

    def describe(self) -> str:
        if self.kind != "tensor":
            return self.kind + (f" == {self.value!r}" if self.value is not None else "")
        return f"{self.dtype} ({', '.join(map(str, self.shape))})"


COUPLINGS = ("same_linear", "shared_value_pathway", "same_role_across_depth", "single")


def validate_groups(groups: list[GroupDecl], linears: dict[str, LinearSpec],
                    value_pathways: dict[str, str]) -> None:
    """Strict admissibility check of group declarations (paper eq. shared-coordinate): raises the first violation of
    ``group_violations`` as an AdmissibilityError."""
    for _, message in group_violations(groups, linears, value_pathways):
        raise AdmissibilityError(message)


def group_violations(groups: list[GroupDecl], linears: dict[str, LinearSpec],
                     value_pathways: dict[str, str]):
    """Every admissibility violation of the group declarations, as (hook, message) pairs; hook is "groups", or
    "value_pathways" where the plugin declares no coordinate system for a member of a shared_value_pathway group.

    ``value_pathways`` maps an fqn to the name of the coordinate system its input lives in, as declared by the plugin
    (e.g. the attention-output space of block 3). Members must agree on input dim and, for cross-Linear groups, on the
    declared coordinate system; a context may belong to one group only.
    """
    owner: dict[tuple[str, str], str] = {}
    for g in groups:
        if g.coupling not in COUPLINGS:
            yield "groups", f"group {g.id!r}: unknown coupling {g.coupling!r} (known: {', '.join(COUPLINGS)})"
            continue
        if not g.members:
            yield "groups", f"group {g.id!r} has no members"
            continue
        unknown = False
        for fqn, mode in g.members:
            if fqn not in linears:
                yield "groups", f"group {g.id!r}: member {fqn!r} is not a candidate Linear"
                unknown = True
                continue
            if mode not in linears[fqn].modes:
                yield "groups", (f"group {g.id!r}: {fqn!r} does not run in mode {mode!r} "
                                 f"(it runs in {', '.join(linears[fqn].modes)})")
            if (fqn, mode) in owner:
                yield "groups", f"context ({fqn}, {mode}) is in two groups: {owner[(fqn, mode)]!r} and {g.id!r}"
            owner[(fqn, mode)] = g.id
        if unknown:
            continue
        dims = {linears[f].in_features for f in g.fqns}
        if len(dims) != 1:
            detail = ", ".join(f"{f} (in {linears[f].in_features})" for f in g.fqns)
            yield "groups", f"group {g.id!r} mixes input dims: {detail}"
        if g.coupling == "same_linear" and len(g.fqns) != 1:
            yield "groups", f"group {g.id!r} is declared same_linear but has members {list(g.fqns)}"
        if g.coupling == "single" and len(g.members) != 1:
            yield "groups", f"group {g.id!r} is declared single but has {len(g.members)} members"
        if g.coupling == "same_role_across_depth":
            roles = {(linears[f].stream, linears[f].role) for f in g.fqns}
            if len(roles) != 1 or not g.exchangeable_depth:
                yield "groups", (f"group {g.id!r} pools across depth over roles {sorted(roles)}; it needs one "
                                 f"role of one stream and the explicit exchangeable_depth option")
        if g.coupling == "shared_value_pathway":
            spaces = {f: value_pathways.get(f) for f in g.fqns}
            undeclared = [f for f, sp in spaces.items() if sp is None]
            by_depth: dict = {}
            for f, sp in spaces.items():  # with exchangeable_depth each depth's members must share one basis
                by_depth.setdefault(linears[f].depth if g.exchangeable_depth else None, set()).add(sp)
            if undeclared and not value_pathways:
                yield "value_pathways", (f"returns no input coordinate system, but {', '.join(undeclared)} "
                                         f"{'are members' if len(undeclared) > 1 else 'is a member'} of the "
                                         f"shared_value_pathway group {g.id!r}: implement value_pathways() (fqn -> "
                                         f"the coordinate system its input lives in)")
            elif undeclared or any(len(v) != 1 for v in by_depth.values()):
                detail = ", ".join(f"{f} -> {s}" for f, s in spaces.items())
                yield "groups", (f"group {g.id!r}: members do not read one declared coordinate system "
                                 f"({detail}); a non-coordinate-preserving op separates them"
                                 + (" (or value_pathways() misses them)" if undeclared else ""))
        depths = {linears[f].depth for f in g.fqns}
        if len(depths) > 1 and not g.exchangeable_depth:
            yield "groups", (f"group {g.id!r} pools across depths {sorted(map(str, depths))} without the "
                             f"explicit exchangeable_depth option: members {list(g.fqns)}")
    missing = [(f, m) for f, spec in linears.items() for m in spec.modes if (f, m) not in owner]
    if missing:
        yield "groups", f"{len(missing)} contexts belong to no group, e.g. {missing[:3]}"


class ArchPlugin:
    """Base class of architecture plugins. Subclasses set ``name`` and ``configs`` and implement the hooks."""

    name: str = ""
    configs: dict[str, Any] = {}
    default_config: str = "tiny"

    # --- model -------------------------------------------------------------------------------------------------
    def get_config(self, config: str):
        if config not in self.configs:
            raise PluginError(f"arch {self.name!r} has no config {config!r} (known: {', '.join(sorted(self.configs))})")
        return self.configs[config]

    model_class: type | None = None   # built with model_class(config object) by the default build

    def build(self, config: str, device: str | torch.device = "cpu", seed: int = 0) -> nn.Module:
        """A seeded model of ``config`` on ``device`` ("meta" for shape-only builds), in eval mode."""
        if self.model_class is None:
            raise NotImplementedError(f"arch {self.name!r} sets no model_class and does not override build")
        cfg = self.get_config(config)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            with torch.device(device):
                model = self.model_class(cfg)
        model.qwc_config = config
        return model.eval()

    def activation_bytes(self, model: nn.Module, trajectory: dict) -> int | None:
        """Bytes one policy call on ``trajectory`` holds at its peak (state kept across network calls, such as K/V,
        plus the largest block's transients); shapes only, ``model`` may be on the meta device. None: not declared
        (qwc.memory's estimate then counts no activations)."""
        return None

    def recording_bytes(self, model: nn.Module, trajectory: dict, dtype: torch.dtype) -> int | None:
        """Bytes the recorded calls of one policy call on ``trajectory`` keep (qwc.replay.record_calls: each call's
        inputs as ``pack_call_args`` stores them, a tensor unchanged between calls once), the calls recorded with
        forwards in ``dtype`` (bf16 under a GPU compile's autocast); shapes only. The calibration recording keeps
        them for every trajectory through the passes. None: not declared (the estimate counts none)."""
        return None

    def load(self, path: str, config: str | None = None) -> nn.Module:
        """Load a checkpoint in the released layout with strict key, shape and dtype checks."""
        raise NotImplementedError

    def save(self, model: nn.Module, path: str) -> None:
        """Write a checkpoint in the released layout (used by tests and the training scripts)."""
        raise NotImplementedError

    # --- structure ---------------------------------------------------------------------------------------------
    def modes(self, model: nn.Module) -> list[ModeSpec]:
        raise NotImplementedError

    def streams(self, model: nn.Module) -> dict[str, int]:
        """Stream name -> number of denoising steps of its sampler."""
        raise NotImplementedError

    def example_inputs(self, model: nn.Module, mode: str, batch: int = 1, seed: int = 0) -> tuple:
        """Inputs for one call of ``mode``'s method (used to trace and to check numerics)."""
        raise NotImplementedError

    def candidate_linears(self, model: nn.Module) -> list[LinearSpec]:
        raise NotImplementedError

    def groups(self, model: nn.Module, exchangeable_depth: bool = False) -> list[GroupDecl]:
        raise NotImplementedError

    def blocks(self, model: nn.Module) -> list[BlockDecl]:
        """The model's blocks in execution order, each with the candidate Linears it holds (block-sequential
        compilation; see BlockDecl). Default: one block per (stream, depth) of ``candidate_linears`` in their
        order, the Linears outside the block stack (depth None) one block per stream."""
        blocks: dict[tuple, list[str]] = {}
        for s in self.candidate_linears(model):
            blocks.setdefault((s.stream, s.depth), []).append(s.fqn)
        return [BlockDecl(f"{stream}.{'other' if depth is None else depth}", tuple(fqns))
                for (stream, depth), fqns in blocks.items()]

    def block_program(self, model: nn.Module, mode: str) -> "BlockProgram | None":
        """How ``mode``'s method runs its blocks (see BlockProgram): block-sequential calibration then runs, per
        recorded call and compile unit, only the unit's block steps on the cached inputs of its first block instead
        of the call from its start. Default None: the calls of ``mode`` are replayed from their start."""
        return None

    def pack_call_args(self, mode: str, args: tuple, store) -> tuple:
        """A compact form of one recorded network call's inputs (calibration and schedule recordings keep one per
        call); leaves with an ``unpack()`` method are expanded back before the call is replayed. Default: as is."""
        return args

    def schedule_defaults(self, model: nn.Module) -> dict[str, int]:
        """Stream -> protected step count K of the default step schedule (paper defaults)."""
        return {}

    def value_pathways(self, model: nn.Module) -> dict[str, str]:
        """fqn -> declared input coordinate system, for cross-Linear groups (see validate_groups)."""
        return {}

    # --- behaviour ---------------------------------------------------------------------------------------------
    def control_step_calls(self, model: nn.Module, batch: int = 1, seed: int = 0) -> list[StepCall]:
        """The network calls of one control step at deployment (one policy call), in order, with fixed inputs on the
        model's device (what ``qwc bench`` times). The sampler's host logic and its elementwise updates between calls
        are not part of them. Default: ``modes()`` in order, ``calls_per_policy_step`` calls of each at steps 0 .. n-1
        of its stream, all on one ``example_inputs(model, mode, batch, seed)``; override where the step indices or the
        batch differ (e.g. classifier-free guidance doubles the batch)."""
        out = []
        for m in self.modes(model):
            args = self.example_inputs(model, m.name, batch=batch, seed=seed)
            out += [StepCall(m.name, m.stream, i, m.method, args) for i in range(m.calls_per_policy_step)]
        return out

    def policy(self, model: nn.Module, obs: dict, seed: int = 42) -> torch.Tensor:
        """One policy call: the full sampler, every network call inside a step context. Returns an action chunk."""
        raise NotImplementedError

    def loss(self, model: nn.Module, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Co-training loss terms: {"video": l_v, "action": l_a, "total": lambda_v*l_v + lambda_a*l_a}."""
        raise NotImplementedError

    loss_weights: dict[str, float] = {"video": 1.0, "action": 1.0}

    def calibration_set(self, model: nn.Module, n: int, seed: int) -> list[dict]:
        """n calibration trajectories: observations that ``policy`` consumes (and ``loss`` batches, for saliency)."""
        raise NotImplementedError

    def trajectory_obs(self, traj: dict) -> dict:
        """The ``obs`` that ``policy`` takes for one calibration trajectory (the calibrator and the schedule pass run
        ``policy(model, trajectory_obs(traj))``)."""
        raise NotImplementedError
    def calibration_schema(self, model: nn.Module) -> dict[str, CalibField] | None:
        """Field name -> CalibField of one calibration trajectory of ``model`` (shapes with symbolic dims). Every
        compile checks its calibration data against it before any pass, whatever the recipe. None (the default):
        no declared schema; the compile then runs one policy call per distinct field signature instead."""
        return None

    def snapshot(self, state: Any) -> Any:
        """An immutable deep copy of rollout state (caches, RNG), so replayed branches never mutate it."""
        import copy
        return copy.deepcopy(state)

    def restore(self, snap: Any) -> Any:
        import copy
        return copy.deepcopy(snap)


def model_placement(model: nn.Module) -> tuple[torch.device, torch.dtype]:
    """(device, floating dtype) of a model's parameters (buffers where it has none): where its inputs must live."""
    device, dtype = None, None
    for t in list(model.parameters()) + list(model.buffers()):
        device = device or t.device
        if t.is_floating_point():
            return device, t.dtype
    return device or torch.device("cpu"), dtype or torch.float32


def mode_method(model: nn.Module, mode: ModeSpec) -> Callable:
    fn = getattr(model, mode.method, None)
    if fn is None:
        raise PluginError(f"model {type(model).__name__} has no method {mode.method!r} for mode {mode.name!r}")
    return fn
