"""Per-lane random streams for wavefronts whose lanes get gathered (compacted) between bounces.

``mi.Sampler`` state cannot be gathered, and re-seeding a sampler for the gathered lanes would replay
the stream it already handed out (its TEA seeding depends only on seed and lane), correlating a path's
later bounces with its first ones. So a compacting loop draws path samples from these PCG32 streams.
"""
from __future__ import annotations

from harness.render import backend

mi = backend.init()
import drjit as dr  # noqa: E402  (after the variant is set)


class LaneRNG:
    """Per-lane PCG32 streams with the sampler interface the bounce body uses (``next_1d``/``next_2d``).

    Stream of lane i is selected by its sample index, its start state by the pass's salt, so lanes
    stay independent after gathers and passes with different seeds differ."""

    def __init__(self, index, salt, rng=None):
        if rng is None:
            seed = mi.UInt64(dr.reinterpret_array(mi.UInt32, salt)) * 0x9E3779B97F4A7C15
            rng = mi.PCG32(dr.width(index), initstate=seed, initseq=mi.UInt64(index))
        self.rng = rng

    def next_1d(self):
        return self.rng.next_float32()

    def next_2d(self):
        return mi.Point2f(self.rng.next_float32(), self.rng.next_float32())

    def gather(self, idx):
        """The streams of lanes ``idx``, continuing where each lane stopped."""
        return LaneRNG(None, None, dr.gather(mi.PCG32, self.rng, idx))

    DRJIT_STRUCT = {"rng": mi.PCG32}
