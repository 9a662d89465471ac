"""Hand-made training records and scene stand-ins for the methods' unit tests."""
from __future__ import annotations

import math

import numpy as np

from harness.render.backend import init

mi = init()    # the variant first: Mitsuba's types exist only after it is set

from methods.base import Records  # noqa: E402

INV_4PI = 1.0 / (4.0 * math.pi)


def ppg_records(n, Li, pdf=None, beta=None, bsdf_cos=None, p=None, wo=None, pdf_guide=None, pdf_bsdf=None,
            sample_index=None, spp=4):
    """Hand-made training records with every field PPG and VAPG read ((N, 3) arrays for RGB)."""
    ones3 = np.ones((n, 3), np.float32)
    f = lambda a, d: np.asarray(d if a is None else a, np.float32)  # noqa: E731
    return Records(p=mi.Point3f(f(p, np.zeros((n, 3))).T), wo=mi.Vector3f(f(wo, np.tile([0, 0, 1.0], (n, 1))).T),
                   pdf=mi.Float(f(pdf, np.ones(n))), Li=mi.Color3f(f(Li, ones3).T), beta=mi.Color3f(f(beta, ones3).T),
                   bsdf_cos=mi.Color3f(f(bsdf_cos, ones3).T), pdf_guide=mi.Float(f(pdf_guide, np.zeros(n))),
                   pdf_bsdf=mi.Float(f(pdf_bsdf, np.ones(n))),
                   sample_index=mi.UInt32(np.zeros(n, np.uint32) if sample_index is None else sample_index),
                   size=n, spp=spp)


def unit_directions(n, gen, dtype=None):
    """Uniform unit vectors from a torch generator (torch imported here: PPG's tests never import it)."""
    import torch
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=dtype or torch.float32), dim=1)



def npm_records(n, gen, spp=1, pixels=None, **fields):
    """Hand-built records: a guided vertex at the unit cube's centre, uniform directions."""
    import torch
    wo = np.asarray(unit_directions(n, gen, torch.float64))
    base = dict(p=np.full((n, 3), 0.5), n=np.tile([0.0, 0.0, 1.0], (n, 1)), wi=np.tile([0.0, 0.0, 1.0], (n, 1)),
                wo=wo, pdf=np.full(n, INV_4PI), bsdf_cos=np.full((n, 3), 0.5), Li=np.ones((n, 3)), beta=np.ones((n, 3)),
                bounce=np.zeros(n, np.uint32), sample_index=np.arange(n, dtype=np.uint32) % (pixels or n),
                roughness=np.ones(n), pdf_guide=np.full(n, INV_4PI))
    base.update(fields)
    conv = {3: mi.Vector3f, 1: mi.Float}
    out = {}
    for k, v in base.items():
        if k in ("bounce", "sample_index"):
            out[k] = mi.UInt32(np.asarray(v, np.uint32))
        elif k in ("bsdf_cos", "Li", "beta"):
            out[k] = mi.Color3f(np.ascontiguousarray(np.asarray(v, np.float32).T))
        else:
            a = np.asarray(v, np.float32)
            out[k] = conv[3](np.ascontiguousarray(a.T)) if a.ndim == 2 else conv[1](a)
    return Records.from_fields(size=n, spp=spp, **out)


class Bounds:
    """A stand-in for a scene: only its bounding box."""
    def __init__(self, lo, hi):
        self.lo, self.hi = lo, hi

    def bbox(self):
        return mi.ScalarBoundingBox3f(self.lo, self.hi)
