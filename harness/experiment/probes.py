"""The learned-distribution view: at a few probe pixels per scene, every method's frozen guide over
the sphere beside the incident radiance it should have learned.

**Probes** (:func:`choose_probes`): the report's crop rule (:func:`harness.display.choose_crops`)
applied before any cell runs, to the images a sweep has by then: the reference and a short native
``path`` render (:data:`PICK_SPP` spp, fixed seed). The windows where they differ most are where
unguided path tracing is noisiest, where guiding has most to learn; a probe is the centre pixel
of each window, plus the pixels ``metrics.probes`` names. The same images give the same probes, so a
resumed sweep probes where it began.

**The vertex** of a probe is the first vertex of its camera ray that the tracer guides
(:func:`harness.render.probes.find_vertex`: delta surfaces passed through as the tracer does); a
probe whose ray escapes or finds none within the depth is kept, with why, and shows no maps.

**The maps** are on one equal-area square for every method and the reference: the z-up map of
:mod:`methods.blocks.sphere` in the vertex's shading frame (z = the shading normal), :data:`ROWS` x
:data:`COLS` cells of 4π/(ROWS·COLS) sr each, drawn with the normal at the top row and the surface's
horizon across the middle; columns are the azimuth. Each cell holds a solid-angle density averaged
over the cell, so a map integrates to ``sum · 4π / (ROWS · COLS)``:

* ``guide``: the frozen guide's pdf, asked through the tracer with the tracer's query, at
  :data:`SUBDIV` x :data:`SUBDIV` stratified points per cell (their mean: a midpoint rule);
* ``mixture``: alpha·p_bsdf + (1 - alpha)·p_guide, what the tracer actually samples there (p_bsdf
  of the BSDF's smooth lobes: a delta lobe's share is missing from the square);
* ``reference``: Li(wo)·|cos θ| normalised to integrate to one, Li from Mitsuba's native ``path``
  along :data:`REFERENCE_SPP` directions drawn uniformly in each cell (so a light smaller than a
  cell still lands in one), estimated once per scene and probe and cached beside the references.

Computed after the cell's last pass, outside its clock (:func:`harness.experiment.cell.run_cell`),
and stored with the cell as ``probes/<scene>/<label>_seed<seed>.npz``; the reference and the probes
as ``probes/<scene>/reference.npz`` and ``view.json``.
"""
from __future__ import annotations

import json
import math
import os
import time

import numpy as np

from harness.display import auto_scale, choose_crops, crop_size, tonemap
from harness.files import atomic_file, write_atomic
from methods.blocks.sphere import square_to_dir_zup_np

ROWS, COLS = 64, 128        # cells of the square: z = cos θ in rows (top: the normal), azimuth in columns
SUBDIV = 2                  # pdf points per cell and axis (SUBDIV² per cell)
REFERENCE_SPP = 64          # reference paths per cell (524 288 per probe at 64 x 128)
PICK_SPP = 4                # spp of the native render the probes are chosen against
PICK_SEED = 1 << 22         # its seed, apart from the references' pass seeds
CELL_SR = 4.0 * math.pi / (ROWS * COLS)
REFERENCE_VERSION = 1       # part of a cached reference map's key: bump when its estimate changes


def cell_uv(points: np.ndarray) -> np.ndarray:
    """Points in cell units (row, column, each in [0, ROWS) x [0, COLS)) -> the z-up square's (u, v),
    row 0 at the top (u = 1, the normal)."""
    return np.stack([1.0 - points[..., 0] / ROWS, points[..., 1] / COLS], axis=-1)


def cell_directions(frame: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World directions (N, 3) of points in cell units (N, 2), through the shading ``frame`` (rows
    s, t, n)."""
    return square_to_dir_zup_np(cell_uv(points)) @ frame


def grid_points(subdiv: int = SUBDIV) -> np.ndarray:
    """(ROWS·COLS·subdiv², 2) stratified points, cell-major (reshape to (ROWS, COLS, subdiv²))."""
    offsets = (np.arange(subdiv) + 0.5) / subdiv
    sub = np.stack(np.meshgrid(offsets, offsets, indexing="ij"), axis=-1).reshape(-1, 2)
    cells = np.stack(np.meshgrid(np.arange(ROWS), np.arange(COLS), indexing="ij"), axis=-1).reshape(-1, 1, 2)
    return (cells + sub[None]).reshape(-1, 2).astype(np.float64)


def jittered_points(spp: int, rng) -> np.ndarray:
    """(ROWS·COLS·spp, 2) points uniform within each cell, cell-major."""
    cells = np.stack(np.meshgrid(np.arange(ROWS), np.arange(COLS), indexing="ij"), axis=-1).reshape(-1, 1, 2)
    return (cells + rng.random((ROWS * COLS, spp, 2))).reshape(-1, 2)


def integral(square: np.ndarray) -> float:
    """∫ over the sphere of a map of solid-angle densities (each cell 4π/(ROWS·COLS) sr)."""
    return float(np.sum(square, dtype=np.float64) * CELL_SR)


def cell_means(values: np.ndarray) -> np.ndarray:
    """Per-point values, cell-major -> (ROWS, COLS) cell means."""
    return values.reshape(ROWS, COLS, -1).mean(axis=-1)


# ---- probes ---------------------------------------------------------------------------------------
def choose_probes(reference: np.ndarray, unguided: np.ndarray, extra=()) -> list:
    """Probe pixels (x, y): the centres of the crop windows where ``unguided`` (a short native render)
    differs most from ``reference``, both tone-mapped at the reference's exposure as the page does,
    then the ``extra`` pixels (the config's), without repeats."""
    h, w = reference.shape[:2]
    scale = auto_scale(reference)
    size = min(crop_size(h, w), h, w)
    shown = [tonemap(img, scale).astype(np.float32) / 255.0 for img in (reference, unguided)]
    out = [(x + size // 2, y + size // 2) for x, y in choose_crops(shown, size)]
    for p in extra:
        if tuple(p) not in out:
            out.append((int(p[0]), int(p[1])))
    return out


def scene_probes(exp, scene, reference: np.ndarray, max_depth: int) -> list:
    """The scene's probe pixels for this sweep ([] with the view turned off)."""
    if not exp.probe_view:
        return []
    from harness.render.tracer import native_render
    unguided = native_render(scene, max_depth, PICK_SPP, seed=PICK_SEED)
    return choose_probes(reference, unguided, exp.probes)


# ---- the maps -------------------------------------------------------------------------------------
def guide_maps(tracer, scene, pixels: list, max_depth: int) -> dict:
    """Every probe's maps for the tracer's (frozen) guide: ``guide`` and ``mixture`` (P, ROWS, COLS)
    float32, NaN where a probe has no vertex (``guide`` NaN throughout for a guide that never
    samples), ``alpha`` and ``nonfinite`` per probe, ``vertices`` (where each probe's vertex is)."""
    from harness.render.probes import find_vertex, sampling_pdfs
    guide = np.full((len(pixels), ROWS, COLS), np.nan, np.float32)
    mixture = guide.copy()
    alpha, nonfinite, vertices = [], [], []
    points = grid_points()
    for i, pixel in enumerate(pixels):
        vertex = find_vertex(scene, pixel, max_depth)
        vertices.append(vertex.describe())
        if not vertex.found:
            alpha.append(float("nan"))
            nonfinite.append(0)
            continue
        pdfs = sampling_pdfs(tracer, vertex, cell_directions(vertex.frame(), points))
        a, p_bsdf = pdfs["alpha"], pdfs["bsdf"]
        p_guide = np.zeros_like(p_bsdf) if pdfs["guide"] is None else pdfs["guide"]
        if pdfs["guide"] is not None:
            guide[i] = cell_means(p_guide)
        mixture[i] = cell_means(a * p_bsdf + (1.0 - a) * p_guide)
        alpha.append(a)
        nonfinite.append(pdfs["nonfinite"])
    return {"guide": guide, "mixture": mixture, "alpha": np.array(alpha, np.float32),
            "nonfinite": np.array(nonfinite, np.int64), "vertices": vertices}


def cell_view(tracer, scene, pixels: list, max_depth: int) -> dict | None:
    """:func:`guide_maps` of a finished cell with their cost (``seconds``); None without probes."""
    if not pixels:
        return None
    t0 = time.perf_counter()
    view = guide_maps(tracer, scene, pixels, max_depth)
    view["seconds"] = time.perf_counter() - t0
    return view


def reference_map(scene, vertex, max_depth: int, spp: int = REFERENCE_SPP, seed: int = 0) -> dict:
    """Li·|cos| at ``vertex`` normalised over the square (``map``, (ROWS, COLS); zeros where no light
    arrives), its standard error per cell in the same units (``stderr``, from the cell's samples)
    and the unnormalised integral ∫Li·|cos| dω (``irradiance``)."""
    from harness.render.probes import incident_radiance
    rng = np.random.default_rng(seed)
    values = incident_radiance(scene, vertex, cell_directions(vertex.frame(), jittered_points(spp, rng)), max_depth,
                               seed=seed).reshape(ROWS, COLS, spp)
    mean = values.mean(axis=-1)
    stderr = values.std(axis=-1, ddof=1) / math.sqrt(spp) if spp > 1 else np.full_like(mean, np.nan)
    total = integral(mean)
    norm = 1.0 / total if total > 0 else 0.0
    return {"map": (mean * norm).astype(np.float32), "stderr": (stderr * norm).astype(np.float32), "irradiance": total}


def _reference_cache_path(desc: dict, size: tuple, max_depth: int, pixel, spp: int) -> str:
    from harness.experiment.reference import DEFAULT_DIR
    w, h = size
    return os.path.join(DEFAULT_DIR, "probes", f"{desc['name']}_{w}x{h}_d{max_depth}_x{pixel[0]}y{pixel[1]}_spp{spp}.npz")


def _cache_key(desc: dict, size: tuple, max_depth: int, pixel, spp: int) -> str:
    from harness.render import backend
    return json.dumps({"scene_key": desc["key"], "size": list(size), "max_depth": max_depth, "pixel": list(pixel),
                       "spp": spp, "grid": [ROWS, COLS], "variant": backend.variant(), "version": REFERENCE_VERSION},
                      sort_keys=True)


def cached_reference_map(scene, desc: dict, vertex, max_depth: int, spp: int) -> dict:
    """:func:`reference_map`, from the cache under ``results/references/probes`` when its key (scene
    content, size, depth, pixel, spp, grid, variant) matches, else estimated and cached."""
    size = tuple(int(v) for v in scene.sensors()[0].film().crop_size())
    path = _reference_cache_path(desc, size, max_depth, vertex.pixel, spp)
    key = _cache_key(desc, size, max_depth, vertex.pixel, spp)
    if os.path.exists(path):
        try:
            with np.load(path) as f:
                if str(f["key"]) == key:
                    return {"map": f["map"], "stderr": f["stderr"], "irradiance": float(f["irradiance"])}
        except (OSError, ValueError, KeyError):  # unreadable: estimated again below
            pass
    ref = reference_map(scene, vertex, max_depth, spp)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    save_npz(path, key=np.array(key), **ref)
    return ref


def scene_view(out: str, scene, desc: dict, pixels: list, max_depth: int, spp: int) -> dict:
    """The scene's half of the view, written to ``out/probes/<scene>/``: where every probe's vertex is
    (``view.json``) and the reference maps (``reference.npz``), with the seconds they took."""
    from harness.render.probes import find_vertex
    t0 = time.perf_counter()
    refs = np.full((len(pixels), ROWS, COLS), np.nan, np.float32)
    errs, vertices, irradiance = refs.copy(), [], []
    for i, pixel in enumerate(pixels):
        vertex = find_vertex(scene, pixel, max_depth)
        vertices.append(vertex.describe())
        if vertex.found:
            ref = cached_reference_map(scene, desc, vertex, max_depth, spp)
            refs[i], errs[i] = ref["map"], ref["stderr"]
            irradiance.append(ref["irradiance"])
        else:
            irradiance.append(float("nan"))
    folder = view_folder(out, desc["name"])
    save_npz(os.path.join(folder, "reference.npz"), map=refs, stderr=errs, irradiance=np.array(irradiance))
    info = {"pixels": [list(p) for p in pixels], "vertices": vertices, "grid": [ROWS, COLS], "subdiv": SUBDIV,
            "reference_spp": spp, "max_depth": max_depth, "seconds": time.perf_counter() - t0}
    write_atomic(os.path.join(folder, "view.json"), json.dumps(info))
    return info


# ---- storage --------------------------------------------------------------------------------------
def view_folder(out: str, scene: str) -> str:
    return os.path.join(out, "probes", scene)


def cell_view_path(out: str, scene: str, label: str, seed: int) -> str:
    return os.path.join(view_folder(out, scene), f"{label}_seed{seed}.npz")


def save_npz(path: str, **arrays) -> None:
    """Write arrays as one compressed ``.npz``, atomically."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with atomic_file(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def store_cell_view(out: str, scene: str, label: str, seed: int, view: dict | None) -> None:
    if view is None:
        return
    save_npz(cell_view_path(out, scene, label, seed), guide=view["guide"], mixture=view["mixture"],
             alpha=view["alpha"], nonfinite=view["nonfinite"], seconds=np.array(view["seconds"]))
