"""Cornell boxes: Mitsuba's own (diffuse) and a glossy/delta variant authored here."""
from __future__ import annotations


def cornell_box(mi, width, height) -> dict:
    """Mitsuba's Cornell box (``mi.cornell_box()``) without its integrator, at our resolution."""
    d = mi.cornell_box()
    d.pop("integrator")
    sensor = dict(d["sensor"])
    sensor["film"] = dict(sensor["film"], width=width, height=height)
    sensor["sampler"] = {"type": "independent", "sample_count": 16}
    d["sensor"] = sensor
    return d


def cornell_glossy(mi, width, height) -> dict:
    """Gold GGX 0.15 box, blue rough plastic 0.3 box, aluminium Beckmann 0.05 back wall; smooth glass,
    mirror and smooth plastic (delta + diffuse) spheres."""
    d = cornell_box(mi, width, height)
    d["large-box"]["bsdf"] = {"type": "roughconductor", "material": "Au", "distribution": "ggx", "alpha": 0.15}
    d["small-box"]["bsdf"] = {"type": "roughplastic", "distribution": "ggx", "alpha": 0.3,
                              "diffuse_reflectance": {"type": "rgb", "value": [0.2, 0.3, 0.7]}}
    d["back"]["bsdf"] = {"type": "roughconductor", "material": "Al", "distribution": "beckmann", "alpha": 0.05}
    d["glass-sphere"] = {"type": "sphere", "center": [0.45, 0.15, 0.35], "radius": 0.2,
                         "bsdf": {"type": "dielectric", "int_ior": 1.5}}
    d["mirror-sphere"] = {"type": "sphere", "center": [-0.55, 0.5, 0.3], "radius": 0.15,
                          "bsdf": {"type": "conductor", "material": "none"}}
    d["plastic-sphere"] = {"type": "sphere", "center": [-0.1, -0.8, 0.55], "radius": 0.18,
                           "bsdf": {"type": "plastic", "diffuse_reflectance": {"type": "rgb", "value": [0.8, 0.2, 0.1]}}}
    return d
