"""Block-boundary caching of calibration inputs (block-sequential compilation, qwc.pipeline).

The D_cal sampler's network calls are recorded once (qwc.calib.record_calibration). For a call of a mode whose arch
declares a BlockProgram (qwc.arch), the compiler keeps the call's carry at its current block boundary: the input of
the first block step that belongs to a compile unit not done yet. Calibrating unit u then runs, per call, only the
block steps from that boundary through u's last step (with the calibration hooks on u's Linears), not the call from
its start; once u is done the boundary moves past u's steps (lazily, on the next unit's first calibration), running
those steps once with u as the sweep has left it: FP (``block_inputs="fp"``) or quantized (``"quantized"``, the
units swapped for their emulated modules). With FP block inputs a unit's first calibration also keeps the carry
after its last step (the FP model computes it anyway), so moving the boundary costs nothing.

The cost per calibration call is thus about one forward of each unit's blocks, instead of the replay of every call
up to the unit (about (U + 1) / 2 forwards over U units); the results are the same bit for bit (the program's steps
give every Linear the method's inputs, which the contract checks, and the statistics accumulate in the same order).

Calls of modes without a program are replayed from their start (qwc.calib). The carries live in a BlockInputStore:
in memory up to a byte budget, the rest spilled to files in a temporary directory that the store removes when the
sweep ends (or the compile fails).

A recording kept on the host (a GPU compile's: qwc.replay's placement, ``RecordedCall.device`` set) is brought to
the device one call at a time: the cursor's RecordingOnloader copies the recorded tensors a call's carry reads to the
call's device when the call runs (a copy a consecutive call reads again is reused, as the recording shares it) and
drops the copies of the calls before; a carry is stored with the recorded host tensors in place of their device
copies (kept by reference, as on the CPU). Packed leaves bring what their program reads themselves.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import torch
from torch.utils._pytree import tree_flatten, tree_unflatten

from .arch import BlockProgram
from .errors import PluginError

DEFAULT_BUDGET = 1 << 30      # bytes of carries kept in memory per store (1 GiB); the rest goes to disk


def _storage_key(t: torch.Tensor) -> tuple:
    return (t.device.type, t.untyped_storage().data_ptr())


def recorded_storages(calls) -> set[tuple]:
    """The storages of every tensor the recorded calls hold (their arguments, packed leaves' tensor fields): a carry
    tensor on one of them is the recording's, kept by reference and never counted or spilled."""
    out: set[tuple] = set()

    def walk(x, depth=0):
        if depth > 8:
            return
        if isinstance(x, torch.Tensor):
            out.add(_storage_key(x))
        elif isinstance(x, (tuple, list)):
            for y in x:
                walk(y, depth + 1)
        elif isinstance(x, dict):
            for y in x.values():
                walk(y, depth + 1)
        elif hasattr(x, "__dict__") or hasattr(x, "__dataclass_fields__"):
            for y in getattr(x, "__dict__", {}).values():
                walk(y, depth + 1)
    for c in calls:
        walk(c.args)
    return out


class RecordingOnloader:
    """Device copies of the recorded tensors (storages in ``recorded``) of the call being run, for a recording kept
    off the device its calls ran on. ``begin(call)`` drops the copies the call does not read; ``onload(tree, dev)``
    puts every recorded tensor leaf of ``tree`` on ``dev`` (one copy per recorded tensor while it is kept);
    ``offload(tree)`` puts the recorded tensors back in place of their copies. ``copies`` / ``copied_bytes``: the
    copies made; ``peak_bytes``: the most bytes of copies alive at once."""

    def __init__(self, recorded: set[tuple]):
        self.recorded = recorded
        self._dev: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}   # id(recorded) -> (recorded, device copy)
        self._host: dict[int, torch.Tensor] = {}                       # id(device copy) -> recorded
        self.bytes = self.peak_bytes = self.copies = self.copied_bytes = 0

    def begin(self, call) -> None:
        want = {id(t) for t in tree_flatten(call.args)[0] if isinstance(t, torch.Tensor)}
        for k in [k for k in self._dev if k not in want]:
            _, copy = self._dev.pop(k)
            del self._host[id(copy)]
            self.bytes -= copy.numel() * copy.element_size()

    def _copy(self, t: torch.Tensor, dev) -> torch.Tensor:
        hit = self._dev.get(id(t))
        if hit is not None and hit[0] is t:
            return hit[1]
        c = t.to(dev, non_blocking=t.is_pinned(), copy=True)
        self._dev[id(t)], self._host[id(c)] = (t, c), t
        n = c.numel() * c.element_size()
        self.bytes += n
        self.copies += 1
        self.copied_bytes += n
        self.peak_bytes = max(self.peak_bytes, self.bytes)
        return c

    def onload(self, tree, device):
        if device is None:
            return tree
        leaves, spec = tree_flatten(tree)
        return tree_unflatten([self._copy(x, device) if isinstance(x, torch.Tensor) and _storage_key(x) in self.recorded
                               else x for x in leaves], spec)

    def offload(self, tree):
        if not self._host:
            return tree
        leaves, spec = tree_flatten(tree)
        return tree_unflatten([self._host.get(id(x), x) if isinstance(x, torch.Tensor) else x for x in leaves], spec)

    def close(self) -> None:
        self._dev.clear()
        self._host.clear()
        self.bytes = 0


class BlockInputStore:
    """Carries by key, in memory while they fit ``budget`` bytes (their own tensors' storages, each counted once;
    tensors of ``external`` storages are kept by reference and not counted), else their own tensors written to a
    file under a temporary directory (created on the first spill, in ``spill_dir`` or the system's temp dir) and
    read back memory-mapped. ``close()`` removes the directory; the store is a context manager. ``bytes``: the
    distinct storages of the entries in memory now."""

    def __init__(self, budget: int = DEFAULT_BUDGET, spill_dir: str | Path | None = None,
                 external: set[tuple] | None = None):
        if not isinstance(budget, int) or isinstance(budget, bool) or budget < 0:
            raise ValueError(f"block input store budget must be a non-negative number of bytes, got {budget!r}")
        self.budget, self.spill_dir, self.external = budget, spill_dir, external or set()
        self.dir: Path | None = None
        self._mem: dict = {}          # key -> (spec, leaves, own storage keys)
        self._refs: dict = {}         # storage key -> [entries in memory holding it, its bytes]
        self._disk: dict = {}         # key -> (spec, leaves with None for the spilled tensors, path)
        self.bytes = 0                # in memory now
        self.peak_bytes = 0
        self.spilled = 0              # entries written to disk so far
        self.spilled_bytes = 0
        self._files = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __contains__(self, key) -> bool:
        return key in self._mem or key in self._disk

    def __len__(self) -> int:
        return len(self._mem) + len(self._disk)

    def _own(self, leaves) -> tuple[list[int], dict]:
        """Indices of the leaves that are this store's own tensors, and their distinct storages -> bytes."""
        idx, storages = [], {}
        for i, x in enumerate(leaves):
            if isinstance(x, torch.Tensor):
                k = _storage_key(x)
                if k in self.external:
                    continue
                idx.append(i)
                storages.setdefault(k, x.untyped_storage().nbytes())
        return idx, storages

    def put(self, key, carry) -> None:
        """Keep ``carry`` under ``key`` (replacing what was there). A storage that entries in memory share (e.g.
        one embedded text context of every call of a rollout) is counted once."""
        self.pop(key)
        leaves, spec = tree_flatten(carry)
        own, storages = self._own(leaves)
        new = sum(n for k, n in storages.items() if k not in self._refs)
        if self.bytes + new <= self.budget:
            for k, n in storages.items():
                self._refs.setdefault(k, [0, n])[0] += 1
            self._mem[key] = (spec, leaves, tuple(storages))
            self.bytes += new
            self.peak_bytes = max(self.peak_bytes, self.bytes)
            return
        if self.dir is None:
            self.dir = Path(tempfile.mkdtemp(prefix="qwc-block-inputs-", dir=self.spill_dir))
        path = self.dir / f"{self._files}.pt"
        self._files += 1
        tensors = []
        for i in own:       # a view of a larger storage is written alone (torch.save writes whole storages)
            t = leaves[i].detach()
            if t.untyped_storage().nbytes() != t.numel() * t.element_size() or not t.is_contiguous():
                t = t.clone(memory_format=torch.contiguous_format)
            tensors.append(t)
        torch.save(tensors, path)
        kept = [None if i in set(own) else x for i, x in enumerate(leaves)]
        self._disk[key] = (spec, kept, own, path)
        self.spilled += 1
        self.spilled_bytes += sum(t.numel() * t.element_size() for t in tensors)

    def get(self, key):
        if key in self._mem:
            spec, leaves, _ = self._mem[key]
            return tree_unflatten(list(leaves), spec)
        spec, kept, own, path = self._disk[key]
        tensors = torch.load(path, mmap=True, weights_only=True)
        leaves = list(kept)
        for i, t in zip(own, tensors):
            leaves[i] = t
        return tree_unflatten(leaves, spec)

    def pop(self, key) -> None:
        if key in self._mem:
            for k in self._mem.pop(key)[2]:
                ref = self._refs[k]
                ref[0] -= 1
                if ref[0] == 0:
                    self.bytes -= ref[1]
                    del self._refs[k]
        elif key in self._disk:
            self._disk.pop(key)[3].unlink(missing_ok=True)

    def close(self) -> None:
        self._mem.clear()
        self._refs.clear()
        self._disk.clear()
        self.bytes = 0
        if self.dir is not None:
            shutil.rmtree(self.dir, ignore_errors=True)
            self.dir = None


class BlockCursor:
    """One sweep's block boundaries over the recorded calls (see the module docstring). ``units``: the compile
    units in order; ``lookahead``: keep the carry after a unit's last step from its first calibration (valid only
    while the model runs the done units as they ran then: FP block inputs)."""

    def __init__(self, arch, model, recording, units, blocks, store: BlockInputStore, lookahead: bool):
        self.model, self.calls, self.store, self.lookahead = model, recording.calls, store, lookahead
        unit_of_fqn = {f: u for u, unit in enumerate(units) for f in unit.fqns}
        unit_of_block = {}
        for b in blocks:
            owners = {unit_of_fqn[f] for f in b.fqns if f in unit_of_fqn}
            if len(owners) == 1:
                unit_of_block[b.name] = owners.pop()
        self.n_units = len(units)
        self.programs: dict[str, tuple[BlockProgram, list[frozenset[int]]]] = {}
        for method in {c.method for c in self.calls}:
            mode = next(c.mode for c in self.calls if c.method == method)
            prog = arch.block_program(model, mode)
            if prog is None:
                continue
            if not isinstance(prog, BlockProgram):
                raise PluginError(f"{arch.name}.block_program({mode!r}) returned {prog!r}, not a qwc.arch.BlockProgram")
            unknown = sorted({b for bs in prog.blocks for b in bs if b not in unit_of_block})
            if unknown:
                raise PluginError(f"{arch.name}.block_program({mode!r}) names blocks {unknown[:3]} that blocks() "
                                  f"does not declare")
            self.programs[method] = (prog, [frozenset(unit_of_block[b] for b in bs) for bs in prog.blocks])
        self.onloader = RecordingOnloader(store.external)
        self.done: set[int] = set()
        self.boundary: dict[int, int] = {}      # call index -> the step its stored carry enters (absent: not entered)
        self.ahead: dict[int, int] = {}         # call index -> the step of its stored lookahead carry
        self.steps_run = 0                      # block steps executed (calibration and boundary moves)
        self.enters = 0

    def programmed(self, i: int) -> bool:
        return self.calls[i].method in self.programs

    def mark_done(self, unit: int) -> None:
        self.done.add(unit)

    def _span(self, steps: list[frozenset[int]], unit: int) -> tuple[int, int] | None:
        ks = [k for k, us in enumerate(steps) if unit in us]
        return (ks[0], ks[-1]) if ks else None

    def _target(self, steps: list[frozenset[int]]) -> int:
        """The first step that belongs to a unit not done (len(steps): none left)."""
        return next((k for k, us in enumerate(steps) if us - self.done), len(steps))

    def _run(self, prog: BlockProgram, carry, k0: int, k1: int):
        for k in range(k0, k1):
            carry = prog.step(k, carry)
            self.steps_run += 1
        return carry

    def run(self, i: int, unit: int) -> None:
        """Run call ``i``'s steps through ``unit``'s last one from the call's boundary (moved first past the done
        units' steps); the caller holds the call's step and trajectory contexts and the calibration hooks."""
        prog, steps = self.programs[self.calls[i].method]
        span = self._span(steps, unit)
        if span is None:
            return
        b, carry = self._advance(i, prog, steps)
        if b > span[0]:
            raise RuntimeError(f"block cursor: call {i} is past step {span[0]} of unit {unit}, which is not done")
        carry = self._run(prog, carry, b, span[1] + 1)
        if self.lookahead and i not in self.ahead and span[1] + 1 < len(steps):
            self.store.put(("ahead", i), self.onloader.offload(carry))
            self.ahead[i] = span[1] + 1

    def _advance(self, i: int, prog: BlockProgram, steps) -> tuple[int, object]:
        """Call ``i``'s carry at the first step of a unit not done: from its stored boundary, or its lookahead
        carry where that is further but not past the target, or ``enter`` on the recorded arguments."""
        target = self._target(steps)
        call = self.calls[i]
        self.onloader.begin(call)       # a recording kept on the host: this call's tensors on its device
        b = self.boundary.get(i)
        if b is None:
            carry, b = prog.enter(*self.onloader.onload(call.args, call.device)), 0
            self.enters += 1
        else:
            carry = self.onloader.onload(self.store.get(("carry", i)), call.device)
        a = self.ahead.get(i)
        if a is not None and b < a <= target:
            carry, b = self.onloader.onload(self.store.get(("ahead", i)), call.device), a
        if a is not None and a <= target:
            self.store.pop(("ahead", i))
            del self.ahead[i]
        carry = self._run(prog, carry, b, target)
        if target >= len(steps):
            self.store.pop(("carry", i))
            self.boundary[i] = target
        elif self.boundary.get(i) != target:
            self.store.put(("carry", i), self.onloader.offload(carry))
            self.boundary[i] = target
        return target, carry
