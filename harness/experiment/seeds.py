"""Seeds: every source of a run's randomness derives from the run's seed, so runs are independent.

A method's own randomness (network initialisation, record subsets, spatial jitter) is seeded through
:func:`method_seed` (the ``seed`` field of the method's config, NumPy's, torch's and Python's global
generators), never left at a default shared by all runs; the tracer's sampler gets :func:`pass_seed`
per pass. The seed is stored with the cell.
"""
from __future__ import annotations

import dataclasses
import sys

import numpy as np

WARMUP_SEED = 0xFFFF0000  # never a run's pass seed


def pass_seed(run_seed: int, pass_index: int) -> int:
    """Distinct, never repeating sampler seeds for the passes of a run: two passes with one seed would
    draw the same samples, so averaging them would halve the samples without halving the variance."""
    return (run_seed * 1_000_003 + pass_index) % 0xFFFF0000


def method_seed(run_seed: int) -> int:
    """The seed of a method's own randomness in run ``run_seed`` (network initialisation, record
    subsets, spatial jitter): a SplitMix64 hash, so neighbouring runs get unrelated generators and
    never the pass seeds' arithmetic progression. 31 bits: every generator API accepts it."""
    z = (int(run_seed) + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return int((z ^ (z >> 31)) & 0x7FFFFFFF)


def seeded_overrides(method: str, overrides: dict, seed: int) -> dict:
    """``overrides`` with the method's ``seed`` field (if its Config has one) set to ``seed``. The one
    place where a run's seed reaches a method: a method that takes a seed cannot be left at its
    default in every run."""
    import methods
    fields = {f.name for f in dataclasses.fields(methods.get(method).Config)}
    return {**overrides, "seed": seed} if "seed" in fields else dict(overrides)


def seed_global_generators(seed: int) -> None:
    """Seed the process-wide generators a method might use without declaring a seed (Python's
    ``random``, NumPy's legacy global, torch's default CPU/CUDA generators) from the run's seed."""
    import random
    random.seed(seed)
    np.random.seed(seed)
    if "torch" in sys.modules:  # never import torch for a PT/PPG run
        sys.modules["torch"].manual_seed(seed)
