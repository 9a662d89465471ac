"""Small helpers for building scenes from Mitsuba primitives (boxes as walls, BSDF shorthands)."""
from __future__ import annotations

import math


def rgb(v):
    return {"type": "rgb", "value": list(v) if isinstance(v, (list, tuple)) else [v, v, v]}


def diffuse(albedo):
    return {"type": "diffuse", "reflectance": rgb(albedo)}


def box(mi, lo, hi, bsdf, emitter=None):
    """Axis-aligned box from corner lo to corner hi (two-sided walls, floors, slabs)."""
    T = mi.ScalarTransform4f
    center = [(a + b) / 2 for a, b in zip(lo, hi)]
    half = [max(abs(b - a) / 2, 1e-4) for a, b in zip(lo, hi)]
    shape = {"type": "cube", "to_world": T().translate(center) @ T().scale(half), "bsdf": bsdf}
    if emitter:
        shape["emitter"] = emitter
    return shape


def hinged_slab(mi, hinge, width, height, thickness, angle_deg, bsdf):
    """A door slab of ``width`` along +x from ``hinge`` (x, y0, z), swung by ``angle_deg`` about +y."""
    T = mi.ScalarTransform4f
    a = math.radians(angle_deg)
    cx = hinge[0] + width / 2 * math.cos(a)
    cz = hinge[2] - width / 2 * math.sin(a)
    to_world = (T().translate([cx, hinge[1] + height / 2, cz]) @ T().rotate([0, 1, 0], angle_deg)
                @ T().scale([width / 2, height / 2, thickness / 2]))
    return {"type": "cube", "to_world": to_world, "bsdf": bsdf}


def rect_light(mi, center, size, radiance, facing_down=True):
    """Horizontal rectangular area light (emits downwards by default)."""
    T = mi.ScalarTransform4f
    rot = T().rotate([1, 0, 0], 90 if facing_down else -90)
    return {"type": "rectangle", "to_world": T().translate(center) @ rot @ T().scale([size[0] / 2, size[1] / 2, 1]),
            "bsdf": diffuse(0.0), "emitter": {"type": "area", "radiance": rgb(radiance)}}


def camera(mi, origin, target, fov, width, height, up=(0, 1, 0)):
    return {"type": "perspective", "fov": fov, "fov_axis": "x",
            "to_world": mi.ScalarTransform4f().look_at(origin=list(origin), target=list(target), up=list(up)),
            "film": {"type": "hdrfilm", "width": width, "height": height, "pixel_format": "rgb",
                     "rfilter": {"type": "gaussian"}},
            "sampler": {"type": "independent", "sample_count": 16}}


def shell(mi, lo, hi, bsdf, t=0.1, skip=()):
    """Six walls of a room (inner faces at lo/hi), each a slab of thickness t; ``skip`` names walls to omit."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    walls = {"floor": ([x0 - t, y0 - t, z0 - t], [x1 + t, y0, z1 + t]),
             "ceiling": ([x0 - t, y1, z0 - t], [x1 + t, y1 + t, z1 + t]),
             "left": ([x0 - t, y0, z0], [x0, y1, z1]), "right": ([x1, y0, z0], [x1 + t, y1, z1]),
             "back": ([x0, y0, z0 - t], [x1, y1, z0]), "front": ([x0, y0, z1], [x1, y1, z1 + t])}
    return {name: box(mi, a, b, bsdf.get(name, bsdf["default"]) if isinstance(bsdf, dict) and "default" in bsdf else bsdf)
            for name, (a, b) in walls.items() if name not in skip}
