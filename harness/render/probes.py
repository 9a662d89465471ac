"""Probe vertices: where a pixel's camera ray first meets a surface the tracer guides, and what is
known there along any set of directions.

The learned-distribution view (:mod:`harness.experiment.probes`) compares, at a few pixels, what
each method's frozen guide would sample at the vertex a camera ray reaches with what it should
have learned. This module does the ray work for it, in the tracer's own terms:

* :func:`find_vertex`: the camera ray through a pixel's centre, followed through delta-only
  surfaces (mirrors, glass, null interfaces) the way the tracer follows them, to its first vertex
  with a smooth lobe that the tracer would guide (another scattering event allowed within its
  depth); or why there is none (the ray escapes, a delta lobe gives no direction, the depth runs out);
* :func:`sampling_pdfs`: at that vertex, for world directions ``wo``, the guide's alpha and pdf
  asked exactly as the tracer asks (:meth:`Tracer.vertex_query`, :meth:`Tracer.guide_pdf`) and the
  BSDF's pdf, the two parts of the mixture the tracer samples;
* :func:`incident_radiance`: Li(wo)·|cos| there, Li estimated by Mitsuba's native ``path``
  integrator from the vertex with the depth the tracer would have left (the reference).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harness.render import backend

mi = backend.init()
import drjit as dr  # noqa: E402  (after the variant is set)

# The 1D and 2D samples a delta-only BSDF is asked with when the probe follows it: a dielectric
# then takes its transmission lobe (reflection only where the Fresnel reflectance exceeds 1/2).
DELTA_SAMPLE = 0.5
LANES_PER_LAUNCH = 2 ** 20   # incident radiance is estimated in launches of at most this many paths


@dataclass
class ProbeVertex:
    """The first guided vertex of a pixel's camera ray (``si``, ``bsdf``: width-1 Dr.Jit values), or
    the reason there is none (``why``; ``si`` is then None)."""
    pixel: tuple
    si: object = None
    bsdf: object = None
    depth: int = 0          # scattering events before it (the delta vertices the ray went through)
    why: str = ""

    @property
    def found(self) -> bool:
        return self.si is not None

    def frame(self) -> np.ndarray:
        """(3, 3) rows s, t, n: the shading frame (n the shading normal), world space."""
        f = self.si.sh_frame
        return np.array([np.array(v, np.float64).ravel() for v in (f.s, f.t, f.n)])

    def describe(self) -> dict:
        """Where the vertex is (for the stored view): its position, shading normal, depth; or why not."""
        if not self.found:
            return {"pixel": list(self.pixel), "found": False, "why": self.why}
        return {"pixel": list(self.pixel), "found": True, "depth": self.depth,
                "p": np.array(self.si.p, np.float64).ravel().round(6).tolist(),
                "n": self.frame()[2].round(6).tolist()}


def camera_ray(scene, pixel) -> mi.Ray3f:
    """The primary ray through the centre of ``pixel`` = (x, y) of the film's crop, at the
    aperture's centre and the shutter's opening (what :func:`harness.render.tracer.camera_rays`
    draws, with every sample at the middle of its range)."""
    sensor = scene.sensors()[0]
    size = np.array(sensor.film().crop_size(), np.float64)
    uv = (np.array(pixel, np.float64) + 0.5) / size
    ray, _ = sensor.sample_ray(sensor.shutter_open(), 0.5, mi.Point2f(float(uv[0]), float(uv[1])),
                               mi.Point2f(0.5, 0.5))
    return mi.Ray3f(ray)


def find_vertex(scene, pixel, max_depth: int) -> ProbeVertex:
    """Follow ``pixel``'s camera ray to its first vertex the tracer guides: a hit whose BSDF has a
    smooth lobe with another scattering event allowed (Mitsuba ``max_depth``, -1 unbounded). Delta-only
    hits are passed through along their sampled delta direction (:data:`DELTA_SAMPLE`)."""
    ray = camera_ray(scene, pixel)
    limit = 2 ** 31 if max_depth < 0 else int(max_depth)
    depth = 0
    while True:
        si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
        if not bool(si.is_valid()[0]):
            return ProbeVertex(tuple(pixel), depth=depth, why="the camera ray escapes the scene" if depth == 0 else
                               f"the ray escapes the scene after {depth} delta vertices")
        if depth + 1 >= limit:
            return ProbeVertex(tuple(pixel), depth=depth, why=f"no guided vertex within max_depth {max_depth}")
        bsdf = si.bsdf(ray)
        if mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)[0]:
            return ProbeVertex(tuple(pixel), si=si, bsdf=bsdf, depth=depth)
        bs, weight = bsdf.sample(mi.BSDFContext(), si, mi.Float(DELTA_SAMPLE), mi.Point2f(DELTA_SAMPLE, DELTA_SAMPLE))
        if not bool((bs.pdf > 0)[0]) or not bool(dr.any(weight != 0)[0]):
            return ProbeVertex(tuple(pixel), depth=depth, why=f"a delta surface after {depth} delta vertices gives "
                                                              "no direction")
        ray = si.spawn_ray(si.to_world(bs.wo))
        depth += 1


def _lanes(vertex: ProbeVertex, n: int):
    """The vertex's interaction and BSDF repeated on ``n`` lanes."""
    index = dr.zeros(mi.UInt32, n)
    return dr.gather(mi.SurfaceInteraction3f, vertex.si, index), dr.gather(mi.BSDFPtr, vertex.bsdf, index)


def _vectors(wo: np.ndarray) -> mi.Vector3f:
    return mi.Vector3f(np.ascontiguousarray(wo.T, np.float32))


def sampling_pdfs(tracer, vertex: ProbeVertex, wo: np.ndarray) -> dict:
    """At ``vertex``, for world directions ``wo`` (N, 3): ``alpha`` (the guide's BSDF-sampling
    probability there, a float), ``guide`` (its solid-angle pdf; None for a guide that never
    samples), ``bsdf`` (the BSDF's pdf of its smooth lobes) and ``nonfinite`` (guide answers that
    were not finite, set to 0 as the tracer sets them). The guide is asked through the tracer, with
    the query the tracer builds at a vertex."""
    n = len(wo)
    si, bsdf = _lanes(vertex, n)
    w = _vectors(wo)
    active = dr.full(mi.Bool, True, n)
    p_bsdf = np.array(bsdf.pdf(mi.BSDFContext(), si, si.to_local(w), active), np.float64)
    if not tracer.guided:
        return {"alpha": 1.0, "guide": None, "bsdf": p_bsdf, "nonfinite": 0}
    alpha, p_guide = tracer.guide_pdf(tracer.vertex_query(si, bsdf, active), w, active)
    alpha, p_guide = np.array(alpha, np.float64), np.array(p_guide, np.float64)
    bad = ~(np.isfinite(alpha) & np.isfinite(p_guide))
    return {"alpha": float(np.clip(np.where(bad, 1.0, alpha), 0.0, 1.0).mean()), "guide": np.where(bad, 0.0, p_guide),
            "bsdf": p_bsdf, "nonfinite": int(bad.sum())}


def incident_radiance(scene, vertex: ProbeVertex, wo: np.ndarray, max_depth: int, seed: int = 0,
                      rr_depth: int = 5) -> np.ndarray:
    """(N,) Li(wo)·|cos θ| at ``vertex`` for world directions ``wo`` (N, 3), one path each: Li is the
    channel mean of what Mitsuba's ``path`` integrator returns along the ray leaving the vertex, with
    the depth the tracer would have left there (``max_depth`` minus the segments already used);
    θ is measured from the shading normal."""
    remaining = -1 if max_depth < 0 else int(max_depth) - (vertex.depth + 1)
    integrator = mi.load_dict({"type": "path", "max_depth": remaining, "rr_depth": rr_depth})
    n_shading = vertex.frame()[2]
    out = np.empty(len(wo))
    for k, first in enumerate(range(0, len(wo), LANES_PER_LAUNCH)):
        part = wo[first:first + LANES_PER_LAUNCH]
        si, _ = _lanes(vertex, len(part))
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed + k, len(part))
        L, _, _ = integrator.sample(scene, sampler, si.spawn_ray(_vectors(part)), None, dr.full(mi.Bool, True, len(part)))
        Li = np.array(L, np.float64).mean(axis=0)
        out[first:first + len(part)] = Li * np.abs(part @ n_shading)
    return out
