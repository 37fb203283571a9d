"""Meta-World MT1 (optional extra qwc[metaworld]): env.py (the simulator adapter, scripted experts), demos.py,
fastwam_adapter.py (Fast-WAM config metaworld), plugin.py (the benchmark plugin)."""
