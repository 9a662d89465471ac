"""Corridor (light around two corners) and sky-window (a generated sky with a small sun, through a window)."""
from __future__ import annotations

import hashlib
import math
import os

import numpy as np

from scenes.geometry import box, camera, diffuse, rect_light, shell

GENERATED = os.path.join(os.path.dirname(os.path.abspath(__file__)), ".generated")


def corridor(mi, width, height) -> dict:
    """An S-shaped corridor: the camera's leg, a middle leg, and the lit leg, joined at two corners.
    Light reaches the camera only after >= 3 bounces around both corners."""
    walls = diffuse((0.7, 0.7, 0.68))
    floor = {"type": "roughplastic", "distribution": "ggx", "alpha": 0.25,
             "diffuse_reflectance": {"type": "rgb", "value": [0.4, 0.3, 0.25]}}
    d = {"type": "scene", "sensor": camera(mi, (0.4, 1.3, 1.0), (6.0, 1.0, 1.3), 70, width, height)}
    d.update({f"room-{k}": v for k, v in shell(mi, (0, 0, 0), (6, 2.5, 6), walls, skip=("floor",)).items()})
    d["floor"] = box(mi, (-0.1, -0.1, -0.1), (6.1, 0.0, 6.1), floor)
    d["inner-1"] = box(mi, (0.0, 0, 2.0), (4.6, 2.5, 2.15), walls)   # opening at x in [4.6, 6]
    d["inner-2"] = box(mi, (1.4, 0, 4.0), (6.0, 2.5, 4.15), walls)   # opening at x in [0, 1.4]
    d["light"] = rect_light(mi, (4.0, 2.48, 5.05), (2.0, 1.5), 4000.0)
    d["pillar"] = {"type": "cylinder", "p0": [2.5, 0, 1.0], "p1": [2.5, 2.5, 1.0], "radius": 0.15,
                   "bsdf": {"type": "roughconductor", "material": "Al", "distribution": "ggx", "alpha": 0.2}}
    return d


# ---- sky-window ------------------------------------------------------------------------------------
SUN_ELEVATION = 30.0   # degrees above the horizon
SUN_AZIMUTH = 20.0     # degrees from +x towards +z
SUN_RADIUS = 1.5       # angular radius, degrees
SUN_RADIANCE = 3000.0
SKY_RES = (512, 256)


def sun_direction():
    e, a = math.radians(SUN_ELEVATION), math.radians(SUN_AZIMUTH)
    return np.array([math.cos(e) * math.cos(a), math.sin(e), math.cos(e) * math.sin(a)])


def sky_image(res=SKY_RES) -> np.ndarray:
    """Lat-long sky in Mitsuba's ``envmap`` convention (y up): blue gradient, dim ground, small sun."""
    w, h = res
    u = (np.arange(w) + 0.5) / w
    v = (np.arange(h) + 0.5) / h
    phi, theta = np.meshgrid(2 * np.pi * u, np.pi * v)
    # envmap.cpp maps (theta, phi) to (sin θ sin φ, cos θ, -sin θ cos φ)
    d = np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), -np.sin(theta) * np.cos(phi)], axis=-1)
    up = np.clip(d[..., 1], 0, 1)[..., None]
    sky = (1 - up) * np.array([0.9, 0.95, 1.0]) + up * np.array([0.25, 0.45, 1.0])
    ground = np.array([0.12, 0.1, 0.08])
    img = np.where(d[..., 1:2] > 0, sky * 0.8, ground)
    sun = d @ sun_direction() > math.cos(math.radians(SUN_RADIUS))
    img[sun] = SUN_RADIANCE * np.array([1.0, 0.93, 0.8])
    return img.astype(np.float32)


def sky_file(mi) -> str:
    """Write the sky EXR once per parameter set (content-named, git-ignored) and return its path."""
    params = repr((SUN_ELEVATION, SUN_AZIMUTH, SUN_RADIUS, SUN_RADIANCE, SKY_RES)).encode()
    path = os.path.join(GENERATED, f"sky-{hashlib.sha256(params).hexdigest()[:12]}.exr")
    if not os.path.exists(path):
        os.makedirs(GENERATED, exist_ok=True)
        tmp = path + f".tmp{os.getpid()}.exr"
        mi.Bitmap(sky_image()).write(tmp)
        os.replace(tmp, path)
    return path


def sky_window(mi, width, height) -> dict:
    """A closed room whose only opening is a window in the +x wall; sun and sky light enter through it."""
    walls = diffuse((0.75, 0.73, 0.7))
    floor = {"type": "roughplastic", "distribution": "ggx", "alpha": 0.2,
             "diffuse_reflectance": {"type": "rgb", "value": [0.5, 0.4, 0.3]}}
    d = {"type": "scene", "sensor": camera(mi, (-1.7, 1.5, -1.6), (1.0, 0.6, 0.7), 75, width, height)}
    d.update({f"room-{k}": v for k, v in shell(mi, (-2, 0, -2), (2, 2.6, 2), walls, skip=("floor", "right")).items()})
    d["floor"] = box(mi, (-2.1, -0.1, -2.1), (2.1, 0.0, 2.1), floor)
    # +x wall with a window hole y in [1.0, 2.0], z in [-0.6, 0.6]
    x0, x1 = 2.0, 2.1
    d["win-below"] = box(mi, (x0, 0, -2), (x1, 1.0, 2), walls)
    d["win-above"] = box(mi, (x0, 2.0, -2), (x1, 2.6, 2), walls)
    d["win-left"] = box(mi, (x0, 1.0, -2), (x1, 2.0, -0.6), walls)
    d["win-right"] = box(mi, (x0, 1.0, 0.6), (x1, 2.0, 2), walls)
    d["table"] = box(mi, (-0.6, 0.7, -0.5), (0.6, 0.75, 0.5),
                     {"type": "roughconductor", "material": "Ag", "distribution": "ggx", "alpha": 0.3})
    d["sky"] = {"type": "envmap", "filename": sky_file(mi)}
    return d
