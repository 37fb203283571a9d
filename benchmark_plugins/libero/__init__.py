"""LIBERO (optional extra qwc[libero]): env.py (the simulator adapter), plugin.py (the benchmark plugin)."""
