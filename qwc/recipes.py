"""Built-in recipes: named pipelines of passes. Baselines are recipes too."""
from .pipeline import Recipe
from .plugins import hookimpl

QUANTWAMS = ("assign_formats{w=nvfp4,a=nvfp4},rotate,smooth{alpha=0.5},outliers{rho=0.02,grouping=screened},"
             "saliency{source=joint},allocate_bits{budget=0.2,granularity=layer},gptq,schedule{method=replay}")

RECIPES = [
    Recipe("quantwams-synthetic", QUANTWAMS.replace("schedule{method=replay}", "schedule{method=synthetic}"),
           "QuantWAMs with the step schedule chosen by the synthetic (open-loop) profile, for archs without a "
           "closed-loop environment to record rollouts in."),
    Recipe("quantwams", QUANTWAMS,
           "QuantWAMs: Hadamard rotation, smoothing, screened shared-basis outlier masks (2% BF16), joint co-training "
           "saliency with the top 20% of Linears at W8A8, GPTQ, and replay-audited step schedules (W4A4 NVFP4 "
           "elsewhere)."),
    Recipe("fp16", "assign_formats{w=fp32,a=fp32}",
           "No quantization: every Linear keeps its full-precision weight and input (the FP reference)."),
    Recipe("rtn-w4a4", "assign_formats{w=nvfp4,a=nvfp4}",
           "NVFP4 weights and activations by round to nearest; no rotation, smoothing, outliers or schedule."),
    Recipe("rotate-only", "assign_formats{w=fp32,a=fp32},rotate",
           "Hadamard rotation only, no quantization: reproduces the FP model to float32 rounding (a check)."),
    Recipe("sbc-w4a4", "assign_formats{w=nvfp4,a=nvfp4},rotate,smooth,outliers",
           "The activation axis of QuantWAMs: rotation, smoothing and screened shared-basis outlier masks; RTN weights."),
    Recipe("rtn-mixed", "assign_formats{w=nvfp4,a=nvfp4},saliency,allocate_bits",
           "NVFP4 W4A4 with the top 20% of the Linears by joint co-training saliency benefit at FP8 W8A8; RTN weights."),
    Recipe("gptq-mixed", "assign_formats{w=nvfp4,a=nvfp4},saliency,allocate_bits,gptq",
           "rtn-mixed with GPTQ weights (NVFP4 two-level block scales / FP8 per-channel) on the calibration Hessians."),
    Recipe("sched-synthetic", "assign_formats{w=nvfp4,a=nvfp4},schedule{method=synthetic}",
           "RTN W4A4 with the arch's default step schedules chosen by the synthetic (open-loop) profile."),
    Recipe("rtn-w8a8", "assign_formats{w=fp8_e4m3,a=fp8_e4m3}",
           "FP8 E4M3 weights (per output channel) and activations (per token) by round to nearest."),
]


# --- baselines (issue 9): each faithful to its own method and quantizer, on the same checkpoint and D_cal ids -----
# Atom keeps 128 of 4096 channels (1/32) as outliers; the matched controls use QuantWAMs' 2%. SVDQuant's rank 32 is
# given at FLUX's 3072 and scaled to each Linear (low_rank{ref_dim=3072}): r = max(1, round(32 min(N, K) / 3072)).
ATOM = ("assign_formats{w=int4_g128,a=int4_g128},reorder{fraction=0.03125},clip{a=0.9},"
        "gptq{order=natural,clip=0.85}")
SVDQUANT = "assign_formats{w=nvfp4,a=nvfp4},smooth{alpha=0.5},low_rank{rank=32,ref_dim=3072}"
# matched budget (the paper's Atom* / SVDQuant*): QuantWAMs' candidate Linears, top-20% W8 by count, 2% outliers and
# the arch's protected-step counts; the W8 choice and the protected steps come from calibration-only signals (the
# gradient-free activation saliency and the synthetic D_cal profile): the PTQ baselines get no co-training
# gradients and no rollouts
ATOM_MATCHED = ("assign_formats{w=int4_g128,a=int4_g128},reorder{fraction=0.02},saliency{source=activation},"
                "allocate_bits{budget=0.2,granularity=layer,lo=int4_g128,hi=int8},clip{a=0.9},"
                "gptq{order=natural,clip=0.85},schedule{method=synthetic,protected=int8}")
SVDQUANT_MATCHED = ("assign_formats{w=nvfp4,a=nvfp4},smooth{alpha=0.5},reorder{fraction=0.02,sort=false},"
                    "low_rank{rank=32,ref_dim=3072},saliency{source=activation},"
                    "allocate_bits{budget=0.2,granularity=layer},schedule{method=synthetic}")

BASELINES = [
    Recipe("gptq-w4a16", "assign_formats{w=int4_g128,a=bf16},gptq",
           "GPTQ: INT4 group-128 weights by GPTQ (act-order, group-contiguous), BF16 activations."),
    Recipe("smoothquant-w8a8", "assign_formats{w=int8,a=int8},smooth{alpha=0.5}",
           "SmoothQuant: smoothing alpha 0.5, INT8 per-channel weights (RTN) and INT8 per-token activations."),
    Recipe("atom-w4a4", ATOM,
           "Atom: INT4 group-128 weights and activations, channels reordered by square-sum with the top 1/32 "
           "(Atom's 128 of 4096) on the BF16 path, activation clip 0.9, GPTQ weights with clip 0.85."),
    Recipe("svdquant-w4a4", SVDQUANT,
           "SVDQuant: smoothing alpha 0.5, a BF16 low-rank branch (rank 32 at dim 3072, scaled per Linear) on the "
           "smoothed weight, the residual NVFP4 W4A4 by RTN (SVDQuant's NVFP4 path)."),
    Recipe("atom-matched", ATOM_MATCHED,
           "Atom* (matched budget): Atom's quantizer with QuantWAMs' budget -- 2% reordered outliers, the top 20% "
           "of Linears by activation saliency at INT8 W8A8, the default protected steps (synthetic profile) at A8."),
    Recipe("svdquant-matched", SVDQUANT_MATCHED,
           "SVDQuant* (matched budget): SVDQuant's quantizer with QuantWAMs' budget -- 2% BF16 outlier channels by "
           "square-sum, the top 20% of Linears by activation saliency at FP8 W8A8, the default protected steps "
           "(synthetic profile) at A8."),
]


def _variant(base: str, **swap: str) -> str:
    out = base
    for old, new in swap.items():
        assert old in out, old
        out = out.replace(old, new)
    return out


_G, _S, _R = "grouping=screened", "source=joint", "schedule{method=replay}"
# --- ablations (paper section 4.4): everything but the named component as in the full method (quantwams) ----------
ABLATIONS = [
    # the cumulative ladder: Base -> + shared basis -> + joint -> + replay (= quantwams)
    Recipe("ablate-base", _variant(QUANTWAMS, **{_G: "grouping=per_context", _S: "source=fusion",
                                                  _R: "schedule{method=synthetic}"}),
           "Ladder base: per-context outlier masks, post-hoc fusion saliency, synthetic Top-K schedule."),
    Recipe("ablate-shared", _variant(QUANTWAMS, **{_S: "source=fusion", _R: "schedule{method=synthetic}"}),
           "Ladder + shared basis: screened shared-basis masks, post-hoc fusion saliency, synthetic Top-K."),
    Recipe("ablate-joint", _variant(QUANTWAMS, **{_R: "schedule{method=synthetic}"}),
           "Ladder + joint: screened masks, joint saliency, synthetic Top-K (the pipeline of quantwams-synthetic)."),
    # mask grouping (full method otherwise)
    Recipe("ablate-group-per-context", _variant(QUANTWAMS, **{_G: "grouping=per_context"}),
           "QuantWAMs with per-context outlier masks (no pooling)."),
    Recipe("ablate-group-paired-o", _variant(QUANTWAMS, **{_G: "grouping=paired_o"}),
           "QuantWAMs with masks pooled only across the paired attn.o Linears of a block."),
    Recipe("ablate-group-global", _variant(QUANTWAMS, **{_G: "grouping=global"}),
           "QuantWAMs with every admissible group pooled, unscreened."),
    # saliency source
    Recipe("ablate-sal-video", _variant(QUANTWAMS, **{_S: "source=video"}), "QuantWAMs with video-only saliency."),
    Recipe("ablate-sal-action", _variant(QUANTWAMS, **{_S: "source=action"}), "QuantWAMs with action-only saliency."),
    Recipe("ablate-sal-fusion", _variant(QUANTWAMS, **{_S: "source=fusion"}),
           "QuantWAMs with post-hoc fusion saliency (no cross-objective term)."),
    Recipe("ablate-sal-activation", _variant(QUANTWAMS, **{_S: "source=activation"}),
           "QuantWAMs with the gradient-free activation saliency (G = I)."),
    # schedule selection (synthetic Top-K: ablate-joint)
    Recipe("ablate-sched-observational", _variant(QUANTWAMS, **{_R: "schedule{method=observational}"}),
           "QuantWAMs with the observational Top-K schedule (closed-loop rollouts under the incumbent)."),
]
# weight-allocation granularity (paper Table granularity-e2e): each unit at the same 20% count budget of its units,
# round-to-nearest weights (GPTQ quantizes one format per Linear) and the synthetic schedule, so that only the
# allocation unit differs (and, for the W8A8 layer row, the upgraded Linears' activations)
_GRAN = _variant(QUANTWAMS, **{",gptq,": ",", _R: "schedule{method=synthetic}"})
ABLATIONS += [
    Recipe(f"ablate-gran-{name}", _variant(_GRAN, **{"granularity=layer": opts}),
           f"Allocation granularity {name}: {what}; RTN weights, synthetic Top-K schedule.")
    for name, opts, what in (
        ("element", "granularity=element", "the top 20% of the candidates' weights by element benefit at FP8, "
                                           "activations unchanged (emulator only)"),
        ("column", "granularity=column", "the top 20% of the candidates' input columns by column score at FP8, "
                                         "activations unchanged (emulator only)"),
        ("layer-w", "granularity=layer,upgrade=w", "the top 20% of the Linears get FP8 weights and keep NVFP4 "
                                                   "activations (the element and column rows' activations)"),
        ("layer", "granularity=layer", "the top 20% of the Linears at W8A8, as in the method"))
]
RECIPES += BASELINES + ABLATIONS


@hookimpl
def qwc_recipes():
    return list(RECIPES)
