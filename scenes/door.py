"""Door: the Veach Ajar difficulty. Two rooms share a wall with a doorway whose door is opened by a
few degrees; the only light is in the far room, so the camera's room is lit through a ~0.2 m diagonal
gap after several bounces. ``door-diffuse`` is the same geometry with every BSDF diffuse (the DF
supplement's Table 6 control: product sampling cannot matter there)."""
from __future__ import annotations

from scenes.geometry import box, camera, diffuse, hinged_slab, rect_light, shell

WALL_Z = -1.5        # partition between the rooms (camera room z > WALL_Z)
DOOR_ANGLE = 10.0    # degrees the door is open, swinging into the lit room


def _materials(diffuse_only: bool) -> dict:
    albedo = {"walls": (0.75, 0.72, 0.68), "floor": (0.45, 0.35, 0.25), "door": (0.55, 0.38, 0.22),
              "sphere": (0.9, 0.6, 0.4), "box": (0.2, 0.35, 0.6), "far": (0.7, 0.7, 0.7)}
    if diffuse_only:
        return {k: diffuse(v) for k, v in albedo.items()}
    return {"walls": diffuse(albedo["walls"]), "far": diffuse(albedo["far"]),
            "floor": {"type": "roughplastic", "distribution": "ggx", "alpha": 0.15,
                      "diffuse_reflectance": {"type": "rgb", "value": list(albedo["floor"])}},
            "door": {"type": "roughplastic", "distribution": "ggx", "alpha": 0.35,
                     "diffuse_reflectance": {"type": "rgb", "value": list(albedo["door"])}},
            "sphere": {"type": "roughconductor", "material": "Cu", "distribution": "ggx", "alpha": 0.08},
            "box": {"type": "roughplastic", "distribution": "beckmann", "alpha": 0.05,
                    "diffuse_reflectance": {"type": "rgb", "value": list(albedo["box"])}}}


def _build(mi, width, height, diffuse_only) -> dict:
    m = _materials(diffuse_only)
    d = {"type": "scene", "sensor": camera(mi, (1.2, 1.45, 3.6), (-0.3, 1.0, WALL_Z), 62, width, height)}
    d.update({f"room-{k}": v for k, v in shell(mi, (-3, 0, -6), (3, 3, 4), m["walls"], skip=("floor",)).items()})
    d["floor"] = box(mi, (-3.1, -0.1, -6.1), (3.1, 0.0, 4.1), m["floor"])
    t = 0.12  # partition thickness, doorway x in [-0.45, 0.45], height 2.0
    d["wall-left"] = box(mi, (-3, 0, WALL_Z - t), (-0.45, 3, WALL_Z), m["walls"])
    d["wall-right"] = box(mi, (0.45, 0, WALL_Z - t), (3, 3, WALL_Z), m["walls"])
    d["wall-top"] = box(mi, (-0.45, 2.0, WALL_Z - t), (0.45, 3, WALL_Z), m["walls"])
    d["door"] = hinged_slab(mi, (-0.45, 0.0, WALL_Z - t), 0.9, 1.98, 0.05, DOOR_ANGLE, m["door"])
    d["far-panel"] = box(mi, (-2.5, 0, -5.95), (2.5, 2.2, -5.9), m["far"])
    d["light"] = rect_light(mi, (1.2, 2.98, -4.2), (1.2, 1.2), 1500.0)
    d["sphere"] = {"type": "sphere", "center": [-1.2, 0.5, 0.6], "radius": 0.5, "bsdf": m["sphere"]}
    d["crate"] = box(mi, (0.7, 0.0, -0.4), (1.6, 0.8, 0.5), m["box"])
    return d


def door(mi, width, height) -> dict:
    return _build(mi, width, height, diffuse_only=False)


def door_diffuse(mi, width, height) -> dict:
    return _build(mi, width, height, diffuse_only=True)
