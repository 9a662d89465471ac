"""Equal-area maps between the unit sphere and the unit square [0, 1]^2.

Both maps are Lambert's cylindrical equal-area projection: ``v = phi / (2 pi)`` with
``phi = atan2(y, x)`` wrapped into [0, 2 pi), and ``u`` linear in ``z = cos theta``. A square area
dA maps to a solid angle of 4 pi dA everywhere, so a density on the square converts to a
solid-angle density by :data:`SQUARE_TO_SOLID_ANGLE` (1 / 4 pi) and back by 4 pi. They differ only
in the direction of ``u``:

* **z-up** (``u = (1 + z) / 2``, u grows towards +z): PPG's D-trees, as in the PPG code
  (:func:`dir_to_square_zup_np`, :func:`dir_to_square_zup`, and their inverses);
* **theta** (``u = (1 - z) / 2 = (1 - cos theta) / 2``, u grows with the polar angle): DF's θ-bins,
  ordered from the pole as in the DF code (:func:`dir_to_square_theta_torch` and its inverse).

The NumPy and Dr.Jit functions take ``mi``/``dr`` where needed and import nothing heavy; the torch
functions expect torch tensors.
"""
from __future__ import annotations

import math

import numpy as np

SQUARE_TO_SOLID_ANGLE = 1.0 / (4.0 * math.pi)   # pdf_omega = pdf_square * this
TWO_PI = 2.0 * math.pi


# ---- z-up (PPG) ----------------------------------------------------------------------------------------
def dir_to_square_zup_np(d: np.ndarray) -> np.ndarray:
    """(N, 3) unit directions -> (N, 2) points in [0, 1)^2; a non-finite direction maps to (0, 0)."""
    z = np.clip(d[:, 2], -1.0, 1.0)
    phi = np.arctan2(d[:, 1], d[:, 0])
    phi = np.where(phi < 0, phi + 2 * np.pi, phi)
    uv = np.stack([(z + 1) / 2, phi / (2 * np.pi)], axis=1)
    bad = ~np.all(np.isfinite(d), axis=1)
    uv[bad] = 0.0
    return np.clip(uv, 0.0, np.nextafter(1.0, 0.0))


def square_to_dir_zup_np(uv: np.ndarray) -> np.ndarray:
    z = 2 * uv[:, 0] - 1
    r = np.sqrt(np.maximum(0.0, 1 - z * z))
    phi = 2 * np.pi * uv[:, 1]
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def dir_to_square_zup(mi, dr, d):
    """Dr.Jit version of :func:`dir_to_square_zup_np` (mi.Vector3f -> mi.Point2f)."""
    z = dr.clip(d.z, -1.0, 1.0)
    phi = dr.atan2(d.y, d.x)
    phi = dr.select(phi < 0, phi + 2 * dr.pi, phi)
    ok = dr.isfinite(d.x) & dr.isfinite(d.y) & dr.isfinite(d.z)
    one_minus = float(np.nextafter(np.float32(1), np.float32(0)))
    u = dr.select(ok, dr.clip((z + 1) * 0.5, 0.0, one_minus), 0.0)
    v = dr.select(ok, dr.clip(phi * (0.5 / dr.pi), 0.0, one_minus), 0.0)
    return mi.Point2f(u, v)


def square_to_dir_zup(mi, dr, uv):
    z = 2 * uv.x - 1
    r = dr.safe_sqrt(1 - z * z)
    phi = 2 * dr.pi * uv.y
    return mi.Vector3f(r * dr.cos(phi), r * dr.sin(phi), z)


# ---- theta (DF) ----------------------------------------------------------------------------------------
def dir_to_square_theta_torch(wo):
    """(B, 3) unit directions -> u = (1 - z)/2 in [0, 1], v = atan2(y, x)/(2 pi) wrapped into [0, 1)."""
    import torch
    z = wo[:, 2].clamp(-1.0, 1.0)
    u = (1.0 - z) * 0.5
    v = torch.atan2(wo[:, 1], wo[:, 0]) * (1.0 / TWO_PI)
    v = torch.where(v < 0, v + 1.0, v)
    # v = -tiny + 1 rounds to 1.0 in float; fold it back to the seam
    v = torch.where(v >= 1.0, torch.zeros_like(v), v)
    return u, v


def square_to_dir_theta_torch(u, v):
    """Inverse of :func:`dir_to_square_theta_torch`: z = 1 - 2u, phi = 2 pi v."""
    import torch
    z = 1.0 - 2.0 * u
    r = 2.0 * torch.sqrt((u * (1.0 - u)).clamp(min=0.0))    # sqrt(1 - z^2) without cancellation
    phi = TWO_PI * v
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1)
