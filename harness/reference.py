"""Reference images: Mitsuba's native ``path`` at high spp, at the experiment's resolution and depth.

Stored as EXR under ``results/references/`` with a metadata key (scene content hash, resolution,
Mitsuba max_depth, spp, variant). A reference whose key matches (and whose spp is at least the one
asked for) is reused and never re-rendered; a stale one is replaced atomically.

References use NEE and Russian roulette even when an experiment turns them off: neither changes the
expected value, only the noise. The maximum depth must match, and is part of the key.
"""
from __future__ import annotations

import os
import time

import numpy as np

from harness import backend, scenes
from harness.backend import UserError
from harness.images import read_exr, write_exr

DEFAULT_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results", "references")
PASS_SPP = 64


def reference_path(name: str, width: int, height: int, max_depth: int, folder: str = DEFAULT_DIR) -> str:
    return os.path.join(folder, f"{name}_{width}x{height}_d{max_depth}.exr")


def reference_key(desc: dict, width: int, height: int, max_depth: int) -> dict:
    return {"scene_key": desc["key"], "width": width, "height": height, "max_depth": max_depth,
            "variant": backend.variant(), "integrator": "path"}


def _matches(meta: dict, key: dict, spp: int) -> bool:
    return all(meta.get(k) == v for k, v in key.items()) and int(meta.get("spp", 0)) >= spp


def get_reference(scene_spec: str, width: int | None = None, height: int | None = None, max_depth: int = 7,
                  spp: int = 4096, folder: str = DEFAULT_DIR, progress: bool = True,
                  scene=None, desc=None) -> tuple[np.ndarray, dict, str]:
    """(image, metadata, status) where status is 'reused', 'rendered' or 'replaced'."""
    if spp <= 0:
        raise UserError(f"reference spp must be positive, got {spp}")
    if max_depth == 0 or max_depth < -1:
        raise UserError(f"max_depth must be -1 or >= 1, got {max_depth}")
    if scene is None:
        scene, desc = scenes.load(scene_spec, width, height)
    film = scene.sensors()[0].film()
    width, height = (int(v) for v in film.crop_size())
    key = reference_key(desc, width, height, max_depth)
    path = reference_path(desc["name"], width, height, max_depth, folder)
    status = "rendered"
    if os.path.exists(path):
        try:
            image, meta = read_exr(path)
            if _matches(meta, key, spp):
                return image, meta, "reused"
        except Exception:  # an unreadable file is as stale as a mismatched one
            pass
        status = "replaced"
    image = render_native(scene, max_depth, spp, progress=progress, label=f"reference {desc['name']}")
    if not np.all(np.isfinite(image)):
        raise UserError(f"reference of {desc['name']} has {int(np.sum(~np.isfinite(image)))} non-finite values")
    meta = dict(key, spp=spp, scene=desc["name"], date=time.strftime("%Y-%m-%dT%H:%M:%S"),
                mitsuba=backend.provenance()["mitsuba"])
    write_exr(path, image, meta)
    return image, meta, status


def render_native(scene, max_depth: int, spp: int, progress: bool = True, label: str = "native",
                  seed_offset: int = 1 << 20) -> np.ndarray:
    """Equal-weight average of native ``path`` passes (power-of-two spp per pass, no recompiles)."""
    from tqdm import tqdm

    from harness.tracer import native_render
    w, h = (int(v) for v in scene.sensors()[0].film().crop_size())
    backend.check_memory(w * h * min(PASS_SPP, spp), 128, w, h, label)
    passes = []
    remaining = spp
    while remaining > 0:
        n = min(PASS_SPP, remaining)
        passes.append(n)
        remaining -= n
    total = None
    bar = tqdm(total=spp, desc=label, unit="spp", disable=not progress, leave=False)
    for i, n in enumerate(passes):
        img = native_render(scene, max_depth, n, seed=seed_offset + i).astype(np.float64)
        total = img * n if total is None else total + img * n
        bar.update(n)
    bar.close()
    return (total / spp).astype(np.float32)
