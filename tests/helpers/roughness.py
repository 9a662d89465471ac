"""A scene with one sphere per BSDF kind, for the roughness the tracer hands to guides with product inputs.

The spheres stand in a row on a diffuse floor under a constant environment; each comes with the roughness
the tracer must send on the microfacet alpha scale: diffuse 1, a rough conductor its alpha, principled its
roughness², an anisotropic conductor sqrt(alpha_u·alpha_v), smooth plastic (a delta coat over a diffuse
base) 1, a smooth conductor (delta only) 0. The floor is diffuse (1).
"""
from __future__ import annotations

import functools

import numpy as np

SPHERES = {
    "diffuse": ({"type": "diffuse"}, 1.0),
    "rough-conductor": ({"type": "roughconductor", "distribution": "ggx", "alpha": 0.2}, 0.2),
    "principled": ({"type": "principled", "roughness": 0.4}, 0.16),
    "smooth-plastic": ({"type": "plastic"}, 1.0),
    "anisotropic": ({"type": "roughconductor", "alpha_u": 0.1, "alpha_v": 0.4}, 0.2),
    "mirror": ({"type": "conductor"}, 0.0),
}
NAMES = tuple(SPHERES)
MIRROR = NAMES.index("mirror")  # delta only: never queried, never recorded
CENTRE_X = {name: 1.8 * (i - 2.5) for i, name in enumerate(NAMES)}
RADIUS = 0.8


@functools.lru_cache(maxsize=None)
def scene():
    import mitsuba as mi
    T = mi.ScalarTransform4f
    sensor = {"type": "perspective", "fov": 60, "fov_axis": "x",
              "to_world": T().look_at(origin=[0, 3, 10], target=[0, 0, 0], up=[0, 1, 0]),
              "film": {"type": "hdrfilm", "width": 48, "height": 16, "pixel_format": "rgb"}}
    shapes = {name: {"type": "sphere", "center": [CENTRE_X[name], 0, 0], "radius": RADIUS, "bsdf": bsdf}
              for name, (bsdf, _) in SPHERES.items()}
    floor = {"type": "rectangle", "bsdf": {"type": "diffuse"},
             "to_world": T().translate([0, -RADIUS, 0]) @ T().rotate([1, 0, 0], -90) @ T().scale(20)}
    return mi.load_dict({"type": "scene", "sensor": sensor, "env": {"type": "constant"}, "floor": floor, **shapes})


def expected(p):
    """(roughness the tracer must send, hits per surface: spheres in NAMES order, then the floor) at
    points (n, 3) of the scene."""
    centres = np.array([[CENTRE_X[name], 0.0, 0.0] for name in NAMES])
    value = np.array([v for _, v in SPHERES.values()] + [1.0])
    gap = np.abs(np.linalg.norm(p[:, None, :] - centres[None], axis=2) - RADIUS)
    gap = np.concatenate([gap, np.abs(p[:, 1:2] + RADIUS)], axis=1)
    surface = gap.argmin(axis=1)
    return value[surface], np.bincount(surface, minlength=len(value))


def sphere_tops(mi):
    """A surface interaction at the top of every sphere, in NAMES order (rays straight down)."""
    n = len(NAMES)
    o = mi.Point3f(np.array([[CENTRE_X[name] for name in NAMES], [5.0] * n, [0.0] * n], np.float32))
    return scene().ray_intersect(mi.Ray3f(o, mi.Vector3f(0, -1, 0)))
