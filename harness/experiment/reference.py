"""Reference images: Mitsuba's native ``path`` at high spp, at the experiment's resolution and depth.

Stored as EXR under ``results/references/`` with a metadata key (scene content hash, resolution,
Mitsuba max_depth, spp, variant). A reference whose key matches (and whose spp is at least the one
asked for) is reused and never re-rendered; a stale one is replaced atomically.

References use NEE and Russian roulette even when an experiment turns them off: neither changes the
expected value, only the noise. The maximum depth must match, and is part of the key.

**Floor**: a reference is rendered as two independent halves A and B (spp/2 each, disjoint pass
seeds; an odd spp is rounded up to the next even one) and stored as their average. From the halves,
``metrics.reference_floor`` estimates the reference's own relMSE (trimmed mean of
((A−B)/2)²/(ref²+0.01)): the amount its noise adds to every method's relMSE. It is stored in the
metadata as ``floor_relmse`` beside ``spp``; a cached reference without it (rendered before the floor
existed) counts as stale and is re-rendered. The furnace has an analytic pixel value, but its
reference is rendered like any other scene's (the analytic value is used by the tests only), so its
floor is measured as well, not 0; the tests check the halves' estimate against the furnace's true
reference error.
"""
from __future__ import annotations

import os
import time

import numpy as np

from harness.experiment import provenance
from harness.render import backend, loading
from harness.errors import UserError
from harness.files import read_exr, read_exr_meta, write_exr

DEFAULT_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "results", "references")
PASS_SPP = 64
FLOOR_KEY = "floor_relmse"
HALF_SEED_OFFSETS = (1 << 20, 1 << 21)  # first pass seed of half A and of half B: disjoint up to 2^20 passes


def reference_path(name: str, width: int, height: int, max_depth: int, folder: str = DEFAULT_DIR) -> str:
    return os.path.join(folder, f"{name}_{width}x{height}_d{max_depth}.exr")


def reference_key(desc: dict, width: int, height: int, max_depth: int) -> dict:
    return {"scene_key": desc["key"], "width": width, "height": height, "max_depth": max_depth,
            "variant": backend.variant(), "integrator": "path"}


def _matches(meta: dict, key: dict, spp: int) -> bool:
    return (all(meta.get(k) == v for k, v in key.items()) and int(meta.get("spp", 0)) >= spp
            and meta.get(FLOOR_KEY) is not None)


def get_reference(scene_spec: str, width: int | None = None, height: int | None = None, max_depth: int = 7,
                  spp: int = 4096, folder: str = DEFAULT_DIR, progress: bool = True,
                  scene=None, desc=None) -> tuple[np.ndarray, dict, str]:
    """(image, metadata, status) where status is 'reused', 'rendered' or 'replaced'.

    The metadata carries ``spp`` (both halves together) and ``floor_relmse`` (see the module doc)."""
    if spp <= 0:
        raise UserError(f"reference spp must be positive, got {spp}")
    if max_depth == 0 or max_depth < -1:
        raise UserError(f"max_depth must be -1 or >= 1, got {max_depth}")
    if scene is None:
        scene, desc = loading.load(scene_spec, width, height)
    found, status = cached_reference(scene, desc, max_depth, spp, folder)
    if found is not None:
        return found[0], found[1], status
    image, meta = render_reference(scene, desc, max_depth, spp, progress=progress)
    store_reference(scene, desc, max_depth, image, meta, folder)
    return image, meta, status


def cached_reference(scene, desc, max_depth: int, spp: int, folder: str = DEFAULT_DIR):
    """((image, metadata) of a matching cached reference with at least ``spp``, or None; the status a
    render would have: 'rendered' where there is no file, 'replaced' where it is stale or unreadable)."""
    width, height = (int(v) for v in scene.sensors()[0].film().crop_size())
    path = reference_path(desc["name"], width, height, max_depth, folder)
    if not os.path.exists(path):
        return None, "rendered"
    try:
        image, meta = read_exr(path)
        if _matches(meta, reference_key(desc, width, height, max_depth), spp):
            return (image, meta), "reused"
    except Exception:  # noqa: BLE001 - an unreadable file is as stale as a mismatched one
        pass
    return None, "replaced"


def reference_status(desc, width: int, height: int, max_depth: int, spp: int, folder: str = DEFAULT_DIR) -> str:
    """What :func:`get_reference` would do for a scene, from the cached file's header alone (a dry run
    reads no pixels and loads no scene): 'reused', 'rendered' (no file) or 'replaced' (stale, unreadable)."""
    path = reference_path(desc["name"], width, height, max_depth, folder)
    if not os.path.exists(path):
        return "rendered"
    try:
        meta = read_exr_meta(path)
    except Exception:  # noqa: BLE001 - an unreadable file is as stale as a mismatched one
        return "replaced"
    return "reused" if _matches(meta, reference_key(desc, width, height, max_depth), spp) else "replaced"


def render_reference(scene, desc, max_depth: int, spp: int, progress: bool = False) -> tuple[np.ndarray, dict]:
    """(image, metadata) of a new reference, written nowhere (a cluster worker renders it for the driver)."""
    width, height = (int(v) for v in scene.sensors()[0].film().crop_size())
    started = time.perf_counter()
    image, floor, half = render_halves(scene, max_depth, spp, progress=progress, label=f"reference {desc['name']}")
    # its render time: the scene's native path rate, from which a dry run estimates the next reference
    meta = dict(reference_key(desc, width, height, max_depth), spp=2 * half, spp_halves=[half, half],
                half_seed_offsets=list(HALF_SEED_OFFSETS), floor_relmse=floor, scene=desc["name"],
                seconds=round(time.perf_counter() - started, 3),
                date=time.strftime("%Y-%m-%dT%H:%M:%S"), mitsuba=provenance.provenance()["mitsuba"])
    return image, meta


def store_reference(scene, desc, max_depth: int, image, meta: dict, folder: str = DEFAULT_DIR) -> str:
    """Write a reference into the cache (atomically); returns its path."""
    width, height = (int(v) for v in scene.sensors()[0].film().crop_size())
    path = reference_path(desc["name"], width, height, max_depth, folder)
    write_exr(path, image, meta)
    return path


def render_halves(scene, max_depth: int, spp: int, progress: bool = True,
                  label: str = "reference") -> tuple[np.ndarray, float, int]:
    """(average of two independent halves, their floor estimate, spp of one half).

    Each half is ``ceil(spp / 2)`` spp of native ``path`` (the usual power-of-two passes), half B with
    pass seeds disjoint from half A's. Raises UserError on a non-finite reference."""
    from harness import metrics
    half = (int(spp) + 1) // 2
    a, b = (render_native(scene, max_depth, half, progress=progress, label=f"{label} ({i + 1}/2)",
                          seed_offset=offset).astype(np.float64) for i, offset in enumerate(HALF_SEED_OFFSETS))
    image = 0.5 * (a + b)
    bad = int(np.sum(~np.isfinite(image)))
    if bad:
        raise UserError(f"{label} has {bad} non-finite values")
    return image.astype(np.float32), metrics.reference_floor(a, b), half


def render_native(scene, max_depth: int, spp: int, progress: bool = True, label: str = "native",
                  seed_offset: int = 1 << 20) -> np.ndarray:
    """Equal-weight average of native ``path`` passes (power-of-two spp per pass, no recompiles)."""
    from tqdm import tqdm

    from harness.render.tracer import native_render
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
def reference_for(exp, spec, scene, desc, given, max_depth: int, quiet: bool = True):
    """(image, metadata) of a scene's reference: the given EXR, or the cached/rendered native one."""
    if given:
        return read_exr(given)[0], {"spp": None, "path": given}
    image, meta, _ = get_reference(spec, max_depth=max_depth, spp=exp.reference_spp, scene=scene,
                                  desc=desc, progress=not quiet)
    return image, meta
