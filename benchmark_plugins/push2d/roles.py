"""The paper protocol's data roles: training-demo seeds and the disjoint D_cal / D_prof / D_val / D_test seeds."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np

TRAIN_SEED_BASE = 0               # training demonstrations: seeds [0, 1_000_000)
TRAIN_SEED_SPAN = 1_000_000
EVAL_SEED_BASE = 10_000_000       # held-out roles: prof / val / test sub-ranges above this
_ROLE_SPAN = 10_000_000
_ROLE_INDEX = {"prof": 1, "val": 2, "test": 3}


def train_seeds(n: int, offset: int = 0) -> List[int]:
    """Initial-state seeds of the training demonstrations: ``TRAIN_SEED_BASE + offset + [0, n)``."""
    if offset + n > TRAIN_SEED_SPAN:
        raise ValueError("training seed range exhausted")
    return list(range(TRAIN_SEED_BASE + offset, TRAIN_SEED_BASE + offset + n))


@dataclass(frozen=True)
class DataRoles:
    protocol_seed: int
    cal: List[int]    # calibration: a subset of the training-demo seeds
    prof: List[int]   # profiling / sensitivity
    val: List[int]    # method selection / early stopping
    test: List[int]   # final closed-loop evaluation (same for every method given protocol_seed)

    def as_dict(self) -> Dict[str, List[int]]:
        return {"cal": self.cal, "prof": self.prof, "val": self.val, "test": self.test}


def _unique_draws(rng: np.random.Generator, n: int, base: int, span: int) -> List[int]:
    """n distinct integers from [base, base+span); prefix-stable in n."""
    out: List[int] = []
    seen = set()
    while len(out) < n:
        for x in rng.integers(0, span, size=max(16, n)):
            x = int(x)
            if x not in seen:
                seen.add(x)
                out.append(base + x)
                if len(out) == n:
                    break
    return out


def data_roles(protocol_seed: int, n_cal: int = 32, n_prof: int = 32, n_val: int = 64, n_test: int = 256,
               train_pool: Optional[Sequence[int]] = None) -> DataRoles:
    """Disjoint initial-state seed lists for D_cal, D_prof, D_val, D_test.

    * D_cal is drawn (without replacement) from ``train_pool`` -- the seeds of the training
      demonstrations actually collected (default ``train_seeds(1024)``): calibration uses
      training-distribution trajectories.
    * D_prof, D_val, D_test come from disjoint held-out sub-ranges ``EVAL_SEED_BASE + r*1e7 + [0,1e7)``
      that never overlap the training range, each from its own random stream keyed by
      (protocol_seed, role), so each role is a prefix-stable function of protocol_seed and its size
      only: the test set is the same for every method given the protocol seed.
    """
    if not isinstance(protocol_seed, (int, np.integer)) or isinstance(protocol_seed, bool) or protocol_seed < 0:
        raise ValueError(f"protocol_seed must be a non-negative integer, got {protocol_seed!r}")
    for name, n in (("n_cal", n_cal), ("n_prof", n_prof), ("n_val", n_val), ("n_test", n_test)):
        if not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"{name}={n!r} must be a non-negative integer")
    pool = np.asarray(train_seeds(1024) if train_pool is None else list(train_pool), np.int64)
    if len(np.unique(pool)) != len(pool):
        raise ValueError("train_pool repeats seeds: one trajectory would appear twice in D_cal")
    if n_cal > len(pool):
        raise ValueError(f"n_cal={n_cal} exceeds the training pool ({len(pool)})")
    if np.any((pool < TRAIN_SEED_BASE) | (pool >= TRAIN_SEED_BASE + TRAIN_SEED_SPAN)):
        raise ValueError("train_pool seeds must lie in the training range")
    rng_cal = np.random.default_rng([int(protocol_seed), 0, 0x9A1])
    cal = [int(x) for x in pool[rng_cal.permutation(len(pool))[:n_cal]]]
    roles = {}
    for name, n in (("prof", n_prof), ("val", n_val), ("test", n_test)):
        r = _ROLE_INDEX[name]
        rng = np.random.default_rng([int(protocol_seed), r, 0x9A1])
        roles[name] = _unique_draws(rng, n, EVAL_SEED_BASE + r * _ROLE_SPAN, _ROLE_SPAN)
    return DataRoles(int(protocol_seed), cal, roles["prof"], roles["val"], roles["test"])
