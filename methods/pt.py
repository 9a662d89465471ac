"""PT: unguided path tracing, the baseline every guiding method is compared against.

It is the guide whose BSDF-selection probability is 1 everywhere. ``bsdf_only`` tells the tracer to
skip the mixture entirely, so PT through the shared tracer draws the same random numbers in the same
order as Mitsuba's native ``path`` integrator and, with equal seeds, reproduces its image.
"""
from __future__ import annotations

from dataclasses import dataclass

from methods.base import Guide, GuideConfig


@dataclass(frozen=True)
class PTConfig(GuideConfig):
    """PT has no parameters."""


class PathTracing(Guide):
    Config = PTConfig
    name = "pt"
    bsdf_only = True

    def bsdf_fraction(self, query, active):
        import mitsuba as mi
        return mi.Float(1.0)

    def sample(self, query, u2, active):
        raise RuntimeError("PT never samples a guide direction (bsdf_only)")

    def pdf(self, query, wo, active):
        import mitsuba as mi
        return mi.Float(0.0)
