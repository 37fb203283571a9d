"""Built-in recipes: named pipelines of passes. Baselines are recipes too."""
from .pipeline import Recipe
from .plugins import hookimpl

RECIPES = [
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
