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


@hookimpl
def qwc_recipes():
    return list(RECIPES)
