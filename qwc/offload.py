"""Sequential onloading of a GPU compile: the model stays on the host, each block's weights visit the device only
while the block runs (issue 23, item 2; the scheme of llm-compressor's sequential onloading).

What lives where (``BlockOffloader.install``):

* the *offloaded* tensors: the parameters and buffers of every leaf module (a module with tensors of its own and no
  child modules: Linear, LayerNorm, RMSNorm, an emulated quantized Linear) inside one of the arch's declared blocks
  (``ArchPlugin.blocks()``; a block's module is ``BlockDecl.module``, else the longest common module prefix of its
  Linears' fqns, ``block_module_path``). They stay on the host in their storage dtype (in pinned memory on CUDA, so
  the copies run asynchronously), and they are the *master copy*: outside a leaf's own forward the module holds the
  master, so a pass that reads or assigns a weight between forwards sees and changes the master.
* everything else on the compile device, once: embeddings, heads, norms outside the blocks, rope tables, and the
  tensors a block module owns directly (e.g. a DiT block's modulation table, read by the block's methods without any
  module call, so no hook could onload it).

How a forward runs unchanged: a forward pre-hook on every offloaded leaf makes sure the leaf's block is resident on
the device (the whole block is copied the first time one of its leaves runs) and puts the device copies of the
leaf's tensors into the module for the call; a forward hook (``always_call``: also when the forward raises) puts the
masters back. The hooks fire wherever a leaf is called: calibration, its block-by-block replays, the co-training
forward and the recomputation of checkpointed blocks in the backward (autograd keeps the device copy a saved tensor
needs alive until its backward ran: gradients never meet a host tensor), schedule recording and replay of the
emulated model (``attach`` hooks the emulated modules a pass swaps in, and structural copies of the model).

Bounded residency: at most ``resident`` blocks are on the device for use (least recently used evicted first; 2 by
default, so Fast-WAM's joint co-training block, which interleaves video block i and action block i, runs without
reloading) plus at most ``prefetch`` blocks in flight (1): when a block is loaded, the block predicted to come next
(the one loaded after it the last time, separately for forward and backward, so a backward's reverse order is
learned too; the first time, the next one in the declared order) is copied on a side CUDA stream, overlapping the
current block's compute. A device copy is made from the master as it is when copied; a master changed since (a new
tensor, or an in-place write: its version counter) is copied again before use.

A stand-in device for tests (``move``): the hooks, the residency bound, the prefetch prediction and the master
bookkeeping run unchanged with the "device" copy made by ``move(tensor)`` (e.g. a recording clone on the CPU).
"""
from __future__ import annotations

import contextlib
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import nn

from .arch import BlockDecl
from .errors import PluginError, QwcError

OFFLOAD_CHOICES = ("auto", "none", "blocks")
DEFAULT_RESIDENT = 2
DEFAULT_PREFETCH = 1


def resolve_offload(choice: str | None, device: torch.device) -> str:
    """``auto`` -> ``blocks`` on a CUDA compile, ``none`` on the CPU; ``blocks`` asks for a CUDA device (the CPU
    has nowhere to onload to)."""
    choice = "auto" if choice is None else str(choice).strip().lower()
    if choice not in OFFLOAD_CHOICES:
        raise QwcError(f"unknown offload {choice!r} (choose from {', '.join(OFFLOAD_CHOICES)})")
    dev = torch.device(device)
    if choice == "auto":
        return "blocks" if dev.type == "cuda" else "none"
    if choice == "blocks" and dev.type != "cuda":
        raise QwcError(f"offload 'blocks' onloads blocks from the host to a GPU; the compile device is {dev} "
                       f"(use --offload none or auto, or --device cuda)")
    return choice


# --- which module is a block, and which tensors move -------------------------------------------------------------

def block_module_path(block: BlockDecl) -> str:
    """The module of a declared block: ``block.module`` when the plugin names it, else the longest common prefix
    (whole dotted components) of the modules that hold its Linears."""
    module = getattr(block, "module", None)
    if module is not None:
        return module
    parents = [f.split(".")[:-1] for f in block.fqns]
    common = parents[0]
    for p in parents[1:]:
        n = 0
        while n < min(len(common), len(p)) and common[n] == p[n]:
            n += 1
        common = common[:n]
    return ".".join(common)


def block_module_violations(model: nn.Module, blocks: list[BlockDecl]):
    """Messages for blocks whose module cannot be offloaded: missing, the whole model, holding a Linear of the
    block outside it, nested in (or equal to) another block's module."""
    paths = []
    for b in blocks:
        path = block_module_path(b)
        if not path:
            yield (f"block {b.name!r}: its Linears share no module below the model (set BlockDecl.module to the "
                   f"submodule that holds them)")
            continue
        try:
            mod = model.get_submodule(path)
        except AttributeError:
            yield f"block {b.name!r}: module {path!r} does not exist in the model"
            continue
        if not isinstance(mod, nn.Module):
            yield f"block {b.name!r}: {path!r} is not a module"
            continue
        outside = [f for f in b.fqns if not f.startswith(path + ".") and f != path]
        if outside:
            yield f"block {b.name!r}: module {path!r} does not hold its Linear(s) {outside[:3]}"
        paths.append((b.name, path))
    for i, (na, pa) in enumerate(paths):
        for nb, pb in paths[i + 1:]:
            if pa == pb or pa.startswith(pb + ".") or pb.startswith(pa + "."):
                yield f"blocks {na!r} and {nb!r} have overlapping modules {pa!r} and {pb!r}"


def check_block_modules(model: nn.Module, blocks: list[BlockDecl]) -> list[str]:
    for msg in block_module_violations(model, blocks):
        raise PluginError(msg)
    return [block_module_path(b) for b in blocks]


def _own_tensors(mod: nn.Module):
    for d in (mod._parameters, mod._buffers):
        for name, t in d.items():
            if t is not None:
                yield d, name, t


def offloaded_leaves(block: nn.Module) -> list[nn.Module]:
    """The leaf modules of ``block`` (no child modules) that hold tensors: whose tensors are onloaded per call."""
    return [m for m in block.modules() if not m._modules and any(True for _ in _own_tensors(m))]


def partition_bytes(model: nn.Module, paths: list[str], dtype: torch.dtype | None = None) -> tuple[int, list[int]]:
    """(bytes that live on the device for good, [bytes of each block's offloaded tensors]) of ``model`` (meta
    models too: shapes only); parameters priced in ``dtype`` where given, buffers in their own."""
    size = None if dtype is None else torch.empty((), dtype=dtype).element_size()

    def nbytes(d, t):       # d: the module's _parameters or _buffers
        return t.numel() * (size if size is not None and isinstance(t, nn.Parameter) else t.element_size())
    seen: set[int] = set()
    per_block = []
    for path in paths:
        total = 0
        for leaf in offloaded_leaves(model.get_submodule(path)):
            for d, _, t in _own_tensors(leaf):
                if id(t) not in seen:
                    seen.add(id(t))
                    total += nbytes(d, t)
        per_block.append(total)
    resident = 0
    for mod in model.modules():
        for d, _, t in _own_tensors(mod):
            if id(t) not in seen:
                seen.add(id(t))
                resident += nbytes(d, t)
    return resident, per_block


# --- the offloader -----------------------------------------------------------------------------------------------

class _Hook:
    """A hook callable that knows its offloader (so ``attach`` and ``remove`` find and strip exactly its own)."""

    def __init__(self, owner, fn):
        self.owner, self.fn = owner, fn

    def __call__(self, *args):
        return self.fn(*args)


@dataclass
class _Entry:
    """One block on the device: master tensor id -> (master, master's version when copied, device copy)."""
    copies: dict[int, tuple[torch.Tensor, int, torch.Tensor]] = field(default_factory=dict)
    event: object = None        # the side stream's event after its copies (a prefetched block on CUDA)
    nbytes: int = 0


@dataclass
class OffloadStats:
    block_loads: int = 0          # blocks brought to the device (demanded or prefetched)
    prefetched: int = 0           # of those, copied ahead on the side stream
    prefetch_used: int = 0        # prefetched blocks that were then used
    sync_loads: int = 0           # blocks demanded that were not resident nor in flight
    tensor_copies: int = 0
    bytes_copied: int = 0
    peak_blocks: int = 0          # resident + in flight, at most
    peak_block_bytes: int = 0     # their device bytes, at most

    def as_json(self) -> dict:
        return dict(self.__dict__)


class BlockOffloader:
    """Sequential onloading of ``model``'s declared blocks to ``device`` (see the module docstring). ``move``: a
    stand-in for the host-to-device copy (tests); ``on_event(kind, block)``: called on "load" (resident for use),
    "evict", "prefetch" (copy in flight) and "drop" (a prefetched block never used), for tests."""

    def __init__(self, model: nn.Module, blocks: list[BlockDecl], device, resident: int = DEFAULT_RESIDENT,
                 prefetch: int = DEFAULT_PREFETCH, pin: bool | None = None,
                 move: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 on_event: Callable[[str, int], None] | None = None):
        if resident < 1 or prefetch < 0:
            raise QwcError(f"offload needs at least one resident block and a non-negative prefetch, got "
                           f"resident={resident}, prefetch={prefetch}")
        self.device = torch.device(device)
        if move is None and self.device.type != "cuda":
            raise QwcError(f"block offloading onloads to a CUDA device, not {self.device} (tests pass a stand-in move)")
        self.model, self.blocks = model, list(blocks)
        self.paths = check_block_modules(model, self.blocks)
        self.resident_max, self.prefetch_max = int(resident), int(prefetch)
        self.move, self.on_event = move, on_event
        self.cuda = move is None
        self.pin = self.cuda if pin is None else bool(pin and self.cuda)
        self.resident: OrderedDict[int, _Entry] = OrderedDict()     # LRU order: the last is the most recent
        self.inflight: OrderedDict[int, _Entry] = OrderedDict()
        self.successor: dict[tuple[bool, int], int] = {}
        self.last_loaded: dict[bool, int] = {}
        self.stats = OffloadStats()
        self.roots: list = []
        self.installed = False
        self._side = None
        self._masters: dict[int, list] = {}     # id(leaf) -> stack of (dict, name, master) swapped by its calls

    # -- placement --------------------------------------------------------------------------------------------
    def install(self) -> "BlockOffloader":
        """Put the non-block tensors on the device and the blocks' leaf tensors on the host (pinned on CUDA), then
        hook the model. Shared tensors keep their sharing; a tensor that a block leaf shares with a module outside
        the blocks is refused (it cannot be both on the host and on the device)."""
        if self.installed:
            raise QwcError("the block offloader is already installed")
        off_ids: dict[int, torch.Tensor] = {}
        for path in self.paths:
            for leaf in offloaded_leaves(self.model.get_submodule(path)):
                for _, _, t in _own_tensors(leaf):
                    off_ids[id(t)] = t
        done: dict[int, torch.Tensor] = {}
        off_leaves = {id(m) for p in self.paths for m in offloaded_leaves(self.model.get_submodule(p))}
        for name, mod in self.model.named_modules():
            offloaded = id(mod) in off_leaves
            for d, key, t in list(_own_tensors(mod)):
                if not offloaded and id(t) in off_ids:
                    raise PluginError(f"tensor {name}.{key} is shared between a block's leaf module and a module "
                                      f"outside the blocks: it cannot be offloaded")
                if id(t) not in done:
                    done[id(t)] = self._place(t, offloaded)
                d[key] = done[id(t)]
        if self.cuda:
            self._side = torch.cuda.Stream(self.device)
        self.installed = True
        self.attach(self.model)
        return self

    def _place(self, t: torch.Tensor, offloaded: bool) -> torch.Tensor:
        if offloaded:
            new = t.to("cpu") if t.device.type != "cpu" else t
            if self.pin and not new.is_pinned():
                new = new.pin_memory()
        else:
            new = t if self.move is not None else t.to(self.device)
        if new is t:
            return t
        return nn.Parameter(new, requires_grad=t.requires_grad) if isinstance(t, nn.Parameter) else new

    def attach(self, root: nn.Module) -> None:
        """Hook the offloaded leaves of ``root`` (the model, or an emulated / structural copy of it with the same
        block modules); modules swapped in since the last call are hooked, the others re-hooked (idempotent)."""
        if not self.installed:
            raise QwcError("install the block offloader before attaching models to it")
        self._strip(root)
        ref = weakref.ref(root)
        for i, path in enumerate(self.paths):
            for leaf in offloaded_leaves(root.get_submodule(path)):
                pre = _Hook(self, lambda mod, args, i=i: self._pre(i, mod, ref))
                post = _Hook(self, lambda mod, args, out: self._post(mod))
                leaf.register_forward_pre_hook(pre, prepend=True)
                leaf.register_forward_hook(post, always_call=True)
        if not any(r() is root for r in self.roots):
            self.roots.append(weakref.ref(root))

    def _strip(self, root: nn.Module) -> None:
        for mod in root.modules():
            for hooks in (mod._forward_pre_hooks, mod._forward_hooks):
                for k in [k for k, h in hooks.items() if isinstance(h, _Hook) and h.owner is self]:
                    del hooks[k]
                    mod._forward_hooks_always_called.pop(k, None)

    def remove(self) -> None:
        """Strip every hook and drop every device copy (the model keeps its host masters and device tensors)."""
        for r in self.roots:
            root = r()
            if root is not None:
                self._strip(root)
        self.roots.clear()
        self.resident.clear()
        self.inflight.clear()
        self._masters.clear()
        self.installed = False
        self.model = None       # the offloader no longer keeps the model alive

    def describe(self) -> dict:
        resident, per_block = partition_bytes(self.model, self.paths)
        return {"mode": "blocks", "blocks": len(self.paths), "resident_blocks": self.resident_max,
                "prefetch_blocks": self.prefetch_max, "pinned": self.pin, "device_resident_bytes": resident,
                "largest_block_bytes": max(per_block, default=0), "stats": self.stats.as_json()}

    # -- the hooks ----------------------------------------------------------------------------------------------
    def _pre(self, i: int, mod: nn.Module, root) -> None:
        entry = self._demand(i, root)
        swapped = []
        for d, name, t in list(_own_tensors(mod)):
            if not self._is_master(t):
                continue
            got = entry.copies.get(id(t))
            if got is None or got[0] is not t or got[1] != t._version:   # new since the copy, or written to
                got = self._copy(t, entry)
            d[name] = got[2]
            swapped.append((d, name, t))
        self._masters.setdefault(id(mod), []).append(swapped)

    def _post(self, mod: nn.Module) -> None:
        stack = self._masters.get(id(mod))
        if stack:
            for d, name, master in stack.pop():
                d[name] = master
            if not stack:
                del self._masters[id(mod)]

    def _is_master(self, t: torch.Tensor) -> bool:
        return self.move is not None or t.device.type == "cpu"

    # -- residency ----------------------------------------------------------------------------------------------
    def _demand(self, i: int, root) -> _Entry:
        if i in self.resident:
            self.resident.move_to_end(i)
            return self.resident[i]
        if i in self.inflight:
            entry = self.inflight.pop(i)
            if entry.event is not None:
                torch.cuda.current_stream(self.device).wait_event(entry.event)
                for _, _, c in entry.copies.values():
                    c.record_stream(torch.cuda.current_stream(self.device))
            self.stats.prefetch_used += 1
        else:
            entry = _Entry()
            self.stats.sync_loads += 1
            self.stats.block_loads += 1
            self._fill(i, entry, root)
        while len(self.resident) >= self.resident_max:
            self._evict(next(iter(self.resident)))
        self.resident[i] = entry
        self._event("load", i)
        self._note_peak()
        backward = _in_backward()
        prev = self.last_loaded.get(backward)
        if prev is not None and prev != i:
            self.successor[(backward, prev)] = i
        self.last_loaded[backward] = i
        self._prefetch(self.successor.get((backward, i), i + 1 if i + 1 < len(self.paths) else None), root)
        return entry

    def _prefetch(self, j: int | None, root) -> None:
        if j is None or self.prefetch_max == 0 or j in self.resident or j in self.inflight:
            return
        while len(self.inflight) >= self.prefetch_max:     # a prediction that did not come true: dropped
            self._event("drop", self.inflight.popitem(last=False)[0])
        entry = _Entry()
        if self.cuda:
            main = torch.cuda.current_stream(self.device)
            self._side.wait_stream(main)      # the masters' writes (and frees) before the copy
            with torch.cuda.stream(self._side):
                self._fill(j, entry, root)
                entry.event = torch.cuda.Event()
                entry.event.record(self._side)
        else:
            self._fill(j, entry, root)
        self.inflight[j] = entry
        self.stats.block_loads += 1
        self.stats.prefetched += 1
        self._event("prefetch", j)
        self._note_peak()

    def _fill(self, i: int, entry: _Entry, root) -> None:
        """Copy block ``i`` of ``root`` (a weak reference to an attached model; the model if it is gone)."""
        root = (root() if root is not None else None) or self.model
        for leaf in offloaded_leaves(root.get_submodule(self.paths[i])):
            for _, _, t in _own_tensors(leaf):
                if self._is_master(t) and id(t) not in entry.copies:
                    self._copy(t, entry)

    def _copy(self, t: torch.Tensor, entry: _Entry) -> tuple:
        with torch.inference_mode(False):    # a copy made under inference mode must still serve a later backward
            c = self.move(t) if self.move is not None else t.to(self.device, non_blocking=t.is_pinned())
        if isinstance(t, nn.Parameter):
            c = nn.Parameter(c, requires_grad=t.requires_grad)
        got = (t, t._version, c)
        old = entry.copies.get(id(t))
        if old is not None:
            entry.nbytes -= old[2].numel() * old[2].element_size()
        entry.copies[id(t)] = got
        n = c.numel() * c.element_size()
        entry.nbytes += n
        self.stats.tensor_copies += 1
        self.stats.bytes_copied += n
        return got

    def _evict(self, i: int) -> None:
        self.resident.pop(i)
        self._event("evict", i)

    def _event(self, kind: str, i: int) -> None:
        if self.on_event is not None:
            self.on_event(kind, i)

    def _note_peak(self) -> None:
        s = self.stats
        s.peak_blocks = max(s.peak_blocks, len(self.resident) + len(self.inflight))
        s.peak_block_bytes = max(s.peak_block_bytes, sum(e.nbytes for e in self.resident.values())
                                 + sum(e.nbytes for e in self.inflight.values()))


def _in_backward() -> bool:
    """Whether the autograd engine is running a backward now (a checkpointed block recomputed there)."""
    return torch._C._current_graph_task_id() != -1


@contextlib.contextmanager
def offloaded(model: nn.Module, blocks: list[BlockDecl], device, **kw):
    """``BlockOffloader(model, blocks, device, **kw)`` installed for the body, removed after it."""
    off = BlockOffloader(model, blocks, device, **kw).install()
    try:
        yield off
    finally:
        off.remove()
