"""Furnace: the camera inside a closed cube whose walls all emit ``LE`` and reflect diffusely with
albedo ``ALBEDO``. Every path sees the same walls, so each pixel's expected value is known exactly:
``LE * (1 - ALBEDO**d) / (1 - ALBEDO)`` at Mitsuba ``max_depth = d`` (emission seen at depths 1..d)."""
from __future__ import annotations

LE = 0.5
ALBEDO = 0.6


def expected(max_depth: int, le: float = LE, rho: float = ALBEDO) -> float:
    return le * (1.0 - rho ** max_depth) / (1.0 - rho)


def furnace(mi, width, height) -> dict:
    wall = {"type": "diffuse", "reflectance": {"type": "rgb", "value": ALBEDO}}
    return {"type": "scene",
            "sensor": {"type": "perspective", "fov": 70,
                       "to_world": mi.ScalarTransform4f().look_at(origin=[0.1, 0.2, 0.3], target=[0, 0, -1], up=[0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": width, "height": height, "pixel_format": "rgb",
                                "rfilter": {"type": "gaussian"}},
                       "sampler": {"type": "independent", "sample_count": 16}},
            "box": {"type": "cube", "flip_normals": True, "bsdf": wall,
                    "emitter": {"type": "area", "radiance": {"type": "rgb", "value": LE}}}}
