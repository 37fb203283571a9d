"""The rows of the paper-table benchmark (benchmarks/paper_tables.py): which recipe fills which table row."""

# rows: (key, label, recipe).  The key names the row in the tables; several rows may share a recipe.
MAIN_ROWS = [("fp", "Full precision", "fp16"),
             ("rtn", "RTN (naive)", "rtn-w4a4"),
             ("gptq", "GPTQ", "gptq-w4a16"),
             ("smoothquant", "SmoothQuant", "smoothquant-w8a8"),
             ("svdquant", "SVDQuant", "svdquant-w4a4"),
             ("svdquant*", "SVDQuant*", "svdquant-matched"),
             ("atom", "Atom", "atom-w4a4"),
             ("atom*", "Atom*", "atom-matched"),
             ("quantwams", "QuantWAMs", "quantwams")]
LADDER = [("Base", "ablate-base", "-", "-", "-"), ("+ Shared basis", "ablate-shared", "x", "-", "-"),
          ("+ Joint (synthetic)", "ablate-joint", "x", "x", "-"), ("+ Replay (full)", "quantwams", "x", "x", "x")]
GROUPING = [("Per-context, no pooling", "ablate-group-per-context"), ("Paired attn.o pooling", "ablate-group-paired-o"),
            ("Unscreened global", "ablate-group-global"), ("Screened (full)", "quantwams")]
GRANULARITY = [("Element", "ablate-gran-element"), ("Column", "ablate-gran-column"),
               ("Layer, weights only", "ablate-gran-layer-w"), ("Layer (W8A8)", "ablate-gran-layer")]
SALIENCY = [("Video-only", "ablate-sal-video"), ("Action-only", "ablate-sal-action"),
            ("Post-hoc fusion", "ablate-sal-fusion"), ("Activation (gradient-free)", "ablate-sal-activation"),
            ("Joint (full)", "quantwams")]
SCHEDULE = [("Synthetic Top-K", "ablate-joint"), ("Observational Top-K", "ablate-sched-observational"),
            ("Fixed-intervention replay (full)", "quantwams")]
TASKS = ("push_short", "push_long")
ARCHS = ("fastwam", "lingbot_va")
CONFIGS = {"fastwam": "tiny", "lingbot_va": "push2d"}     # the configs with a bundled push2d checkpoint


def main_recipes() -> list[str]:
    """The main table's recipes and the synthetic-schedule variant of QuantWAMs (LingBot-VA's default set)."""
    return [r for _, _, r in MAIN_ROWS] + ["quantwams-synthetic"]


def all_recipes() -> list[str]:
    out = [r for _, _, r in MAIN_ROWS]
    for rows in (LADDER, GROUPING, GRANULARITY, SALIENCY, SCHEDULE):
        out += [row[1] for row in rows]
    return list(dict.fromkeys(out))
