"""allocate_bits: layerwise mixed precision from co-training saliency (paper section 3.2, eqs. closed-loop-distortion,
bit-allocation, element-benefit).

``allocate_bits{budget=0.2,cost=count,granularity=layer,lo=nvfp4,hi=fp8_e4m3,bootstrap=100}``

For every candidate Linear at the low format (``w_format == lo``), with the saliency factors diag G_L, diag Sigma_L
(pass ``saliency``) and eps^(b) = Q_b(W) - W the round-to-nearest error of the layer's TRANSFORMED weight
(``LayerWeights.weight``, the main part only: the trailing ``outlier_channels`` columns are BF16 either way and
contribute nothing):

    s_L(i,j) = 1/2 G_ii Sigma_jj [(eps_ij^lo)^2 - (eps_ij^hi)^2]              element benefit
    C_L(j)   = sum_i s_L(i,j)                                                column score (GPTQ ordering)
    B_L      = sum_ij s_L(i,j) = D_L(lo) - D_L(hi),  D_L(b) = 1/2 sum_ij G_ii Sigma_jj (eps_ij^b)^2

and solves max sum z_L B_L s.t. sum z_L c_L <= budget units:

* ``cost=count`` (default, the paper's): c_L = 1, capacity floor(budget * |L|): exactly the top floor(budget*|L|)
  Linears by B_L (ties: plan order) run W8A8 (``w_format = a_format = hi``); the rest stay at ``lo``.
* ``cost=params``: c_L = in*out, capacity floor(budget * sum c_L); exact 0/1 knapsack by dynamic programming over
  cost units of gcd(c_L) (greedy by B_L / c_L, recorded as such, if the table would exceed 2e7 cells).

``granularity`` is the allocation unit (the paper's granularity ablation). ``layer`` (the method) is the selection
above. ``element`` and ``column`` rank every candidate's main-part weights (s_L(i,j)) or input columns (C_L(j)) across
all candidates and give the top floor(budget * units) the ``hi`` weight format (``cost=count`` only; ties in plan,
then index order); a Linear keeps one activation format, so only weights are upgraded there (W8 weights inside W4A4
Linears, where the layer level upgrades to W8A8), stored as a mask beside both encodings (qwc/lowering.py) and run by
the emulator only. Element and column scores also feed the stability analysis, and column scores order GPTQ
(``gptq{order=column}``), which refuses mixed Linears. ``upgrade=w`` makes the layer level upgrade weights only
too (the control with the element and column levels' activations).

Ranking stability: ``bootstrap`` trajectory-level resamples (whole trajectories with replacement, from the
per-trajectory statistics; seeded by the plan seed) recompute G and Sigma, the scores and the top-budget selection at
element, column and layer granularity (count budget floor(budget * units) at each; the layer level uses the pass's
cost). Reported: mean / std Jaccard of each resample's selected set against the full-data selection, and per layer the
bootstrap selection frequency. Element units are subsampled (seeded, uniform) beyond ``max_elements``; the subsample
size is reported.

Evidence: every candidate's ``evidence["allocation"]`` holds D_lo, D_hi, B_L, its rank (1 = largest benefit), the
choice and the stability summary; ``plan.descriptors["bit_allocation"]`` holds the summary too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import reduce

import torch

from qwc.errors import PipelineError
from qwc.formats import bf16, fp8, intq, nvfp4
from qwc.lowering import padded
from qwc.pipeline import MAX_REPEATS, CompileState, Pass, check_range
from qwc.plan import ACTIVATION_FORMATS

from . import saliency as saliency_mod

ERROR_FORMATS = ("nvfp4", "fp8_e4m3", "int4_g128", "int8", "bf16", "fp32")
GRANULARITIES = ("element", "column", "layer")
DP_MAX_CELLS = 20_000_000


# --- quantization error and scores ------------------------------------------------------------------------------
def rtn_dequant(w_main: torch.Tensor, fmt: str, name: str | None = None, clip: float = 1.0) -> torch.Tensor:
    """Round-to-nearest fake-quant of a main weight part [N, Km] exactly as qwc.lowering encodes it (fp32 out;
    ``clip``: the integer formats' clip ratio)."""
    w = w_main.float()
    if fmt == "int4_g128":
        km = w.shape[1]
        wp = torch.nn.functional.pad(w, (0, padded(km, 128) - km))
        return intq.quantize_dequantize(wp, 4, group_size=128, clip_ratio=clip, name=name)[:, :km]
    if fmt == "int8":
        return intq.quantize_dequantize(w, 8, axis=-1, clip_ratio=clip, name=name)
    if fmt == "nvfp4":
        km = w.shape[1]
        wp = torch.nn.functional.pad(w, (0, padded(km) - km))
        return nvfp4.quantize_dequantize(wp, name=name)[:, :km]
    if fmt == "fp8_e4m3":
        return fp8.quantize_dequantize(w, axis=-1, name=name)
    if fmt == "bf16":
        return bf16.quantize_dequantize(w, name=name)
    if fmt == "fp32":
        return w.clone()
    raise PipelineError(f"{name}: no quantization-error model for weight format {fmt!r} "
                        f"(known: {', '.join(ERROR_FORMATS)})")


def quant_error_sq(state: CompileState, fqn: str, fmt: str) -> torch.Tensor:
    """(eps^fmt)^2 over the main columns [N, K - k] (float64) of ``fqn``'s transformed weight."""
    lp, lw = state.plan.layers[fqn], state.weights[fqn]
    w = lw.weight.float()[:, :lp.in_features - lp.outlier_channels]
    e = rtn_dequant(w, fmt, fqn).double()      # in place from here: the same float64 ops as (q - w)^2, one array
    return e.sub_(w).pow_(2)


# The reductions below do not use BLAS matrix-vector products: their rounding depends on how the library splits the
# work over threads, so the plan's evidence (and a near-tie selection or column order) would change with the machine's
# thread count. A row-wise sum is one thread's fixed-order reduction per row, and math.fsum is exact.
def _row_sums(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous().sum(dim=1)


def layer_benefit(g: torch.Tensor, s: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """1/2 sum_ij G_ii Sigma_jj delta_ij (delta [N, Km]; s may be the full [K] Sigma: the main part is used)."""
    rows = _row_sums(delta * s[:delta.shape[1]])
    return torch.tensor(0.5 * math.fsum((g.to(rows.dtype) * rows).tolist()), dtype=rows.dtype)


def column_scores(g: torch.Tensor, s: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """C_L(j) = sum_i s_L(i, j), [Km]."""
    return 0.5 * _row_sums((g[:, None] * delta).T) * s[:delta.shape[1]]


def element_scores(g: torch.Tensor, s: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """s_L(i, j), [N, Km]."""
    return 0.5 * g[:, None] * delta * s[None, :delta.shape[1]]


def benefit_delta(state: CompileState, fqn: str, lo: str, hi: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(eps_lo^2, eps_hi^2, eps_lo^2 - eps_hi^2) of ``fqn``'s main part."""
    e_lo, e_hi = quant_error_sq(state, fqn, lo), quant_error_sq(state, fqn, hi)
    return e_lo, e_hi, e_lo - e_hi


# --- the selection ----------------------------------------------------------------------------------------------
def select(benefit: torch.Tensor, costs: list[int] | None, capacity: int) -> tuple[torch.Tensor, str]:
    """0/1 selection maximising sum z B s.t. sum z c <= capacity. costs None: unit costs (the top ``capacity`` by B,
    ties in index order). Returns (bool mask, solver name)."""
    n = benefit.numel()
    if costs is None:
        order = sorted(range(n), key=lambda i: (-float(benefit[i]), i))
        mask = torch.zeros(n, dtype=torch.bool)
        mask[order[:capacity]] = True
        return mask, "top-k"
    unit = reduce(math.gcd, costs)
    c = [x // unit for x in costs]
    cap = capacity // unit
    b = benefit.double().tolist()
    if n * (cap + 1) > DP_MAX_CELLS:
        mask, used = torch.zeros(n, dtype=torch.bool), 0
        for i in sorted(range(n), key=lambda i: (-b[i] / c[i], i)):
            if b[i] > 0 and used + c[i] <= cap:
                mask[i], used = True, used + c[i]
        return mask, "greedy-density"
    neg = float("-inf")
    dp = torch.full((cap + 1,), neg, dtype=torch.float64)
    dp[0] = 0.0
    keep = torch.zeros(n, cap + 1, dtype=torch.bool)
    for i in range(n):
        if c[i] > cap or b[i] <= 0:
            continue
        cand = torch.full_like(dp, neg)
        cand[c[i]:] = dp[:cap + 1 - c[i]] + b[i]
        better = cand > dp
        keep[i] = better
        dp = torch.where(better, cand, dp)
    w = int(torch.argmax(dp))
    mask = torch.zeros(n, dtype=torch.bool)
    for i in range(n - 1, -1, -1):
        if keep[i, w]:
            mask[i] = True
            w -= c[i]
    return mask, "knapsack-dp"


def jaccard(a: torch.Tensor, b: torch.Tensor) -> float:
    union = int((a | b).sum())
    return 1.0 if union == 0 else int((a & b).sum()) / union


class _Deltas:
    """fqn -> eps_lo^2 - eps_hi^2 of its main part (benefit_delta), computed on each access: the float64 [N, Km]
    deltas of every Linear at once would be 8 bytes per candidate weight (5.9 GiB on Fast-WAM mid)."""

    def __init__(self, state: CompileState, lo: str, hi: str):
        self.state, self.lo, self.hi = state, lo, hi

    def __getitem__(self, fqn: str) -> torch.Tensor:
        return benefit_delta(self.state, fqn, self.lo, self.hi)[2]

    def shape(self, fqn: str) -> tuple[int, int]:
        lp = self.state.plan.layers[fqn]
        return (lp.out_features, lp.in_features - lp.outlier_channels)

    def numel(self, fqn: str) -> int:
        n, k = self.shape(fqn)
        return n * k


def bootstrap_stability(sal, fqns: list[str], deltas: dict[str, torch.Tensor], budget: float,
                        costs: list[int] | None, capacity: int, resamples: int, seed: int,
                        max_elements: int = 1 << 22) -> dict:
    """Trajectory-level bootstrap of the top-budget selection at element, column and layer granularity.

    A resample is a vector c of trajectory multiplicities (n draws with replacement); G and Sigma are linear in c
    (G = c @ G_t / n, Sigma = c @ S_t / c @ tokens), so the per-trajectory pieces are contracted with Delta once and
    every resample costs a few matrix-vector products plus one top-k over the element scores. Per layer the layer
    level keeps [n, n] scalars and the token counts [n] scalars; only the column and element levels keep per-trajectory
    vectors (G_t rows, the Delta-contracted columns and S_t). The per-layer pieces are ``BootstrapPieces``: the pass
    adds each layer's while it has the layer's Delta at hand (one Delta computation per layer)."""
    n_elem = sum(deltas.numel(f) if isinstance(deltas, _Deltas) else deltas[f].numel() for f in fqns)
    pieces = BootstrapPieces(sal, n_elem, seed, max_elements)
    for f in fqns:
        pieces.add(f, deltas[f])
    return pieces.stability(fqns, budget, costs, capacity, resamples)


class BootstrapPieces:
    """The per-layer pieces of ``bootstrap_stability``, added one layer at a time in the order of ``fqns`` (the
    element subsample draws from one generator in that order), then ``stability``. ``n_elem``: the main-part weight
    count of all the layers that will be added."""

    def __init__(self, sal, n_elem: int, seed: int, max_elements: int = 1 << 22):
        self.sal = sal
        self.gen = torch.Generator().manual_seed(seed * 7919 + 17)
        self.n_elem = n_elem
        self.frac = min(1.0, max_elements / max(n_elem, 1))
        self.lay_m, self.lay_t, self.col_p, self.col_s, self.col_layer = [], [], [], [], []
        self.g_rows, self.e_rows, self.e_cols, self.e_delta = [], [], [], []
        self.row_off = self.col_off = 0

    def add(self, f: str, d: torch.Tensor) -> None:
        li = len(self.lay_m)
        g_t, s_t, tok = self.sal.traj_factors(f)
        s_t = s_t[:, :d.shape[1]]
        p = g_t @ d                                                   # [n, Km]
        self.lay_m.append(0.5 * p @ s_t.T)                            # [n, n]: 1/2 G_t^T Delta S_u
        self.lay_t.append(tok)
        self.col_p.append(p)
        self.col_s.append(s_t)
        self.col_layer.append(torch.full((d.shape[1],), li, dtype=torch.long))  # token counts: per layer, not column
        self.g_rows.append(g_t)
        if self.frac < 1.0:
            flat = torch.randperm(d.numel(), generator=self.gen)[:max(1, math.ceil(self.frac * d.numel()))].sort().values
        else:
            flat = torch.arange(d.numel())
        self.e_rows.append(flat // d.shape[1] + self.row_off)
        self.e_cols.append(flat % d.shape[1] + self.col_off)
        self.e_delta.append(d.reshape(-1)[flat])
        self.row_off += d.shape[0]
        self.col_off += d.shape[1]

    def stability(self, fqns: list[str], budget: float, costs: list[int] | None, capacity: int,
                  resamples: int) -> dict:
        if len(fqns) != len(self.lay_m):
            raise PipelineError(f"allocate_bits: bootstrap pieces of {len(self.lay_m)} Linears for {len(fqns)}")
        n, gen = self.sal.n_trajectories, self.gen
        lay_m, lay_t = torch.stack(self.lay_m), torch.stack(self.lay_t)   # [L, n, n], [L, n]
        col_p, col_s, g_rows = (torch.cat(x, dim=1) for x in (self.col_p, self.col_s, self.g_rows))
        col_layer = torch.cat(self.col_layer)
        e_rows, e_cols = torch.cat(self.e_rows), torch.cat(self.e_cols)
        e_delta = torch.cat(self.e_delta).float()                         # fp32: ranking only
        n_sampled, n_cols = e_delta.numel(), self.col_off
        k_elem, k_col = math.floor(budget * n_sampled), math.floor(budget * n_cols)

        def topk_mask(v, k):
            m = torch.zeros(v.numel(), dtype=torch.bool)
            if k > 0:
                m[torch.topk(v, k, sorted=False).indices] = True
            return m

        def selections(c):
            a = c / n
            tok_c = lay_t @ c                                             # [L]: integer sums, exact in float64
            lay = torch.einsum("t,ltu,u->l", a, lay_m, c) / tok_c
            sig = (c @ col_s) / tok_c[col_layer]
            col = 0.5 * (a @ col_p) * sig
            elem = (0.5 * (a @ g_rows)).float()[e_rows] * sig.float()[e_cols] * e_delta
            return {"layer": select(lay, costs, capacity)[0], "column": topk_mask(col, k_col),
                    "element": topk_mask(elem, k_elem)}

        full = selections(torch.ones(n, dtype=torch.float64))
        jac = {g: [] for g in GRANULARITIES}
        freq = torch.zeros(len(fqns), dtype=torch.float64)
        for _ in range(resamples):
            c = torch.bincount(torch.randint(n, (n,), generator=gen), minlength=n).double()
            sel = selections(c)
            for g in GRANULARITIES:
                jac[g].append(jaccard(sel[g], full[g]))
            freq += sel["layer"].double()
        t = {g: torch.tensor(v, dtype=torch.float64) for g, v in jac.items()}
        return {
            "resamples": resamples, "trajectories": n,
            "jaccard_mean": {g: float(v.mean()) if v.numel() else 1.0 for g, v in t.items()},
            "jaccard_std": {g: float(v.std(unbiased=False)) if v.numel() else 0.0 for g, v in t.items()},
            "units": {"element": n_sampled, "column": n_cols, "layer": len(fqns)},
            "selected_units": {"element": k_elem, "column": k_col, "layer": int(full["layer"].sum())},
            "element_subsample": n_sampled < self.n_elem,
            "selection_frequency": {f: float(freq[i] / max(resamples, 1)) for i, f in enumerate(fqns)},
        }


# --- the pass -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AllocateBits(Pass):
    name = "allocate_bits"
    requires = ("saliency",)
    provides = ("bits",)
    budget: float = 0.2
    cost: str = "count"
    granularity: str = "layer"
    lo: str = "nvfp4"
    hi: str = "fp8_e4m3"
    bootstrap: int = 100
    max_elements: int = 1 << 22
    upgrade: str = "auto"      # "wa": weights and activations; "w": weights only; auto: wa for layers, w otherwise

    def __post_init__(self):
        if not (isinstance(self.budget, (int, float)) and 0.0 < self.budget <= 1.0):
            raise PipelineError(f"allocate_bits: budget={self.budget!r} must be a fraction in (0, 1] of the "
                                f"candidate Linears (count) or of their parameters (cost=params)")
        if self.cost not in ("count", "params"):
            raise PipelineError(f"allocate_bits: cost={self.cost!r} (known: count, params)")
        if self.granularity not in GRANULARITIES:
            raise PipelineError(f"allocate_bits: granularity={self.granularity!r} (known: {', '.join(GRANULARITIES)})")
        if self.granularity != "layer" and self.cost != "count":
            raise PipelineError(f"allocate_bits: granularity={self.granularity} takes a count budget of "
                                f"{self.granularity}s (cost=count), not cost={self.cost}")
        for nm in ("lo", "hi"):
            fmt = getattr(self, nm)
            if fmt not in ERROR_FORMATS or fmt not in ACTIVATION_FORMATS:
                raise PipelineError(f"allocate_bits: {nm}={fmt!r} (known: {', '.join(ERROR_FORMATS)})")
        if self.lo == self.hi:
            raise PipelineError(f"allocate_bits: lo and hi are both {self.lo!r}")
        if self.upgrade not in ("auto", "wa", "w"):
            raise PipelineError(f"allocate_bits: upgrade={self.upgrade!r} (known: auto, wa, w)")
        if self.upgrade == "wa" and self.granularity != "layer":
            raise PipelineError(f"allocate_bits: upgrade=wa needs granularity=layer: a Linear has one activation "
                                f"format, so {self.granularity}s can only upgrade weights")
        if self.bootstrap < 0 or self.max_elements < 1:
            raise PipelineError("allocate_bits: bootstrap must be >= 0 and max_elements >= 1")
        check_range("allocate_bits", "bootstrap", self.bootstrap, 0, MAX_REPEATS)

    def run(self, state: CompileState) -> None:
        sal = saliency_mod.get(state)
        fqns = [f for f, lp in state.plan.layers.items() if lp.w_format == self.lo]
        if not fqns:
            have = sorted({lp.w_format for lp in state.plan.layers.values()})
            raise PipelineError(f"allocate_bits: no candidate Linear has w_format={self.lo} (the plan has {have}); "
                                f"run assign_formats{{w={self.lo}}} first")
        if self.granularity != "layer":
            shared = [f for f in fqns if state.weights[f].copies]
            if shared:
                raise PipelineError(f"allocate_bits: granularity={self.granularity} masks the weights of one "
                                    f"coordinate system; {shared[0]} has per-mode weight copies "
                                    f"({', '.join(state.plan.layers[shared[0]].mode_copies)})")
        costs = None if self.cost == "count" else [state.plan.layers[f].in_features * state.plan.layers[f].out_features
                                                   for f in fqns]
        total = len(fqns) if costs is None else sum(costs)
        capacity = math.floor(self.budget * total)
        if capacity < (1 if costs is None else min(costs)):
            raise PipelineError(f"allocate_bits: budget={self.budget} of {total} {self.cost} units upgrades no Linear "
                                f"(capacity {capacity})")
        # a layer's delta is recomputed where needed (deterministic), never all layers' [N, K] float64 at once
        deltas, factors, d_lo, d_hi, ben = _Deltas(state, self.lo, self.hi), {}, [], [], []
        pieces = BootstrapPieces(sal, sum(deltas.numel(f) for f in fqns), state.seed,
                                 self.max_elements) if self.bootstrap else None
        for f in state.bar(fqns, desc="benefits"):
            g, s = sal.factors(f)
            factors[f] = (g, s)
            e_lo, e_hi, delta = benefit_delta(state, f, self.lo, self.hi)
            d_lo.append(float(layer_benefit(g, s, e_lo)))
            d_hi.append(float(layer_benefit(g, s, e_hi)))
            ben.append(float(layer_benefit(g, s, delta)))
            del e_lo, e_hi
            if pieces is not None:       # the bootstrap's pieces of this layer, from the same Delta
                pieces.add(f, delta)
            del delta
        benefit = torch.tensor(ben, dtype=torch.float64)
        if self.granularity == "layer":
            mask, solver = select(benefit, costs, capacity)
        else:                          # no Linear is upgraded as a whole: the units are assigned below
            mask, solver = torch.zeros(len(fqns), dtype=torch.bool), f"top-k {self.granularity}s"
        order = sorted(range(len(fqns)), key=lambda i: (-ben[i], i))
        rank = {fqns[i]: r + 1 for r, i in enumerate(order)}
        stab = pieces.stability(fqns, self.budget, costs, capacity, self.bootstrap) if pieces is not None else None
        summary = {"lo": self.lo, "hi": self.hi, "source": sal.source, "cost": self.cost, "budget": self.budget,
                   "upgrade": "wa" if self.upgrades_activations else "w",
                   "capacity": capacity, "candidates": len(fqns), "selected": int(mask.sum()), "solver": solver,
                   "granularity": self.granularity}
        if stab is not None:
            summary["bootstrap"] = {k: v for k, v in stab.items() if k != "selection_frequency"}
        for i, f in enumerate(fqns):
            lp = state.plan.layers[f]
            ev = {"D_lo": d_lo[i], "D_hi": d_hi[i], "benefit": ben[i], "rank": rank[f], "selected": bool(mask[i]),
                  "cost": 1 if costs is None else costs[i], "cost_model": self.cost, "lo": self.lo, "hi": self.hi,
                  "source": sal.source, "budget": self.budget, "capacity": capacity}
            if stab is not None:
                ev["bootstrap_selection_frequency"] = stab["selection_frequency"][f]
                ev["bootstrap_jaccard_mean"] = stab["jaccard_mean"]
            lp.evidence["allocation"] = ev
            if mask[i]:
                lp.w_format = self.hi
                if self.upgrades_activations:
                    lp.a_format = self.hi
        if self.granularity != "layer":
            summary.update(self._assign_units(state, fqns, factors, deltas))
        state.plan.descriptors["bit_allocation"] = summary
        state.cache["allocation"] = {"fqns": fqns, "benefit": benefit, "mask": mask, "summary": summary,
                                     "stability": stab}

    @property
    def upgrades_activations(self) -> bool:
        """Selected Linears run hi activations too (upgrade=wa, or auto at layer granularity)."""
        return self.upgrade == "wa" or (self.upgrade == "auto" and self.granularity == "layer")

    def _assign_units(self, state, fqns, factors, deltas) -> dict:
        """Element / column granularity: the global top floor(budget * units) by score get the hi weight format."""
        score = element_scores if self.granularity == "element" else column_scores
        scores = [score(*factors[f], deltas[f]).reshape(-1) for f in fqns]
        flat = torch.cat(scores)
        k = math.floor(self.budget * flat.numel())
        if k < 1:
            raise PipelineError(f"allocate_bits: budget={self.budget} of {flat.numel()} {self.granularity}s "
                                f"upgrades none")
        chosen = torch.zeros(flat.numel(), dtype=torch.bool)
        chosen[torch.sort(flat, descending=True, stable=True).indices[:k]] = True
        off, layers_touched, weights_hi, weights_all = 0, 0, 0, 0
        for f, sc in zip(fqns, scores):
            lp, lw = state.plan.layers[f], state.weights[f]
            m = chosen[off:off + sc.numel()].reshape(deltas.shape(f) if self.granularity == "element" else (-1,))
            off += sc.numel()
            count = int(m.sum()) * (1 if self.granularity == "element" else lp.out_features)
            total = deltas.numel(f)
            weights_hi, weights_all = weights_hi + count, weights_all + total
            lp.evidence["allocation"].update(hi_units=int(m.sum()), hi_weights=count, hi_share=count / total)
            if count == total:           # every weight of the Linear: a plain hi-format weight, activations kept
                lp.w_format = self.hi
            elif count:
                lp.w_hi_format, lp.w_hi_unit, lp.w_hi_count = self.hi, self.granularity, count
                lw.hi_mask = m.clone()
            layers_touched += bool(count)
        return {"selected": k, "capacity": k, "units": flat.numel(), "linears_with_hi_weights": layers_touched,
                "hi_weight_share": weights_hi / max(weights_all, 1)}

    def verify(self, state: CompileState) -> None:
        alloc = state.cache.get("allocation")
        if alloc is None:
            raise PipelineError("allocate_bits: no allocation recorded")
        s = alloc["summary"]
        if self.cost == "count" and s["selected"] != s["capacity"]:
            raise PipelineError(f"allocate_bits: selected {s['selected']} Linears, budget says {s['capacity']}")
