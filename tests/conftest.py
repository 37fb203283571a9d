"""Shared pytest configuration.

Hypothesis profiles: "ci" (default; fast, deterministic) and "long" (thorough). Select with
HYPOTHESIS_PROFILE=long or `pytest --hypothesis-profile=long`.
"""

import os

import torch

# Without CUDA the Triton kernels run in Triton's CPU interpreter, which must be chosen before anything imports triton
# (torchao and torch import it early, and triton's own library functions are created at import).
if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

# The tiny models' ops are far too small to gain from intra-op threads, and on a shared 2-core machine those threads
# oversubscribe the cores (10x slower seen here). Benchmarks set their own thread counts.
torch.set_num_threads(1)

from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("long", max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# --update-goldens and the golden_plan / golden_graph fixtures come from qwc's own pytest plugin, the one plugin authors
# use. Its pytest11 entry point is named "qwc.testing" like the module, so listing it here too loads it once (and still
# loads it in an environment whose qwc install predates the entry point).
pytest_plugins = ["qwc.testing"]
