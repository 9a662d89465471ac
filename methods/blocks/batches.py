"""Batch plans: how one training pass's records are cut into optimizer steps. Pure Python (no torch),
so a method can plan before it imports anything heavy.
"""
from __future__ import annotations


def batch_plan(n: int, batch: int, min_batch: int, max_steps: int) -> list[int]:
    """Batches of one frame's n records (DF's plan): full batches, the last one partial and rounded down to a
    multiple of 128, at most ``max_steps``, stopping at the first batch below ``min_batch``."""
    sizes = []
    batch = max(batch - batch % 128, 128)   # a scaled batch stays a multiple of 128, as DF's 393,216
    left = min(n, batch * max_steps)
    while left > 0 and len(sizes) < max_steps:
        b = min(batch, left)
        b -= b % 128
        if b < min_batch or b <= 0:
            break
        sizes.append(b)
        left -= b
    return sizes


def nrc_batch_plan(n: int, cap: int, min_batch: int, min_steps: int) -> list[int]:
    """Disjoint chunks for a radiance cache (the NRC's plan): n_b = max(n // cap + 1, min_steps), b = min(n // n_b, cap)
    rounded down to 128; nothing when b < min_batch."""
    n_b = max(n // cap + 1, min_steps)
    b = min(n // n_b, cap)
    b -= b % 128
    return [b] * n_b if b >= min_batch and b > 0 else []
