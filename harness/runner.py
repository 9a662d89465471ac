"""Sweeps: every (scene, method, seed) cell of an experiment run through one schedule, one timer.

**Schedule** (:func:`run_cell`, the same for every method): training passes (records collected, the
method's ``update`` called) until the training share of the budget is spent, then render passes with
the method frozen. Every pass, training ones included, enters the final image with equal weight (the
DF paper's convention), unless the guide weights its own groups of passes (``Guide.combine_images``:
the runner keeps one sum per ``image_group`` that ``update`` names, the render passes last; PPG's
``discard``/``inversevar``). With an spp budget the training share is ``round(fraction * passes)`` passes;
with a time budget training stops at the first pass boundary after ``fraction * seconds`` and
rendering stops at the first boundary after ``seconds`` (the reached spp is recorded). Methods that
learn nothing (PT) render every pass.

**Timing**: Dr.Jit is synchronised before every clock read. Kernel compilation is excluded the same
way for every method: before the timed run, a throw-away instance of the method runs one training
pass (if it trains) and one render pass at the cell's settings, which compiles (or loads from Dr.Jit's
disk cache) every kernel the run will use; then a fresh instance is timed. Time is split into tracing,
guide inference (host guides; a guide fused into the Dr.Jit kernels is part of tracing), guide training
and cache training (``cache_seconds`` reported by ``update``). Snapshot metrics are computed outside
the timed regions. Peak memory is the process's peak RSS during the cell (Linux ``VmHWM``, reset per cell).

**Store**: ``results/<experiment>/cells/<key>.json``, one file per finished cell written atomically,
keyed by a hash of everything that affects its result; a rerun skips existing cells, so a sweep killed
at any moment resumes where it stopped. ``runs.csv`` and ``convergence.csv`` are rebuilt from the cells.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time

import numpy as np

from harness import backend, config as config_mod
from harness.backend import UserError

WARMUP_SEED = 0xFFFF0000  # never a run's pass seed


# ---- small utilities --------------------------------------------------------------------------------
def write_atomic(path: str, text: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _reset_peak_rss() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def _peak_rss_mb() -> float | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def pass_seed(run_seed: int, pass_index: int) -> int:
    """Distinct, never repeating sampler seeds for the passes of a run (pitfalls F2)."""
    return (run_seed * 1_000_003 + pass_index) % 0xFFFF0000


class Clock:
    """Wall clock that only runs inside ``with clock:`` blocks, Dr.Jit synchronised at both ends."""

    def __init__(self):
        self.elapsed = 0.0

    def __enter__(self):
        import drjit as dr
        dr.sync_thread()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        import drjit as dr
        dr.sync_thread()
        self.elapsed += time.perf_counter() - self._t0
        return False


# ---- one cell ------------------------------------------------------------------------------------------
def run_cell(exp, scene, ref, spec, seed: int, progress=None) -> tuple[dict, list, np.ndarray]:
    """Train and render one (scene, method, seed) under the experiment's budget.

    Returns (row of numbers for the runs table, convergence rows, final image)."""
    import methods
    from harness import metrics
    from harness.tracer import Tracer, TracerConfig
    tracer_cfg = TracerConfig.from_dict(exp.tracer)
    overrides = config_mod.method_overrides(spec, exp.method_defaults)
    spp_pass = exp.spp_per_pass

    # ---- warm-up: compile every kernel of the run, identically for every method ---------------------
    warm = Tracer(scene, tracer_cfg, methods.create(spec.method, overrides))
    if warm.guide.needs_training:
        res = warm.render_pass(spp_pass, WARMUP_SEED, collect=True, moments=warm.guide.image_moments)
        warm.guide.observe_pass(res.image, res.spp)
        warm.guide.update(res.records)
        warm.guide.end_training()
    warm.render_pass(spp_pass, WARMUP_SEED + 1, moments=warm.guide.image_moments)
    del warm

    tracer = Tracer(scene, tracer_cfg, methods.create(spec.method, overrides))
    guide = tracer.guide
    trains = guide.needs_training
    _reset_peak_rss()
    clock = Clock()
    t = {"inference": 0.0, "training": 0.0, "cache": 0.0, "training_phase": 0.0}
    total, spp, n_pass, n_train, n_bad, dropped = None, 0, 0, 0, 0, {}
    conv, pending_spp, pending_sec = [], list(exp.checkpoints_spp), list(exp.checkpoints_seconds)
    groups = {}  # image_group key -> ImageGroup: the passes a guide may weight (combine_images)
    if exp.budget_kind == "spp":
        n_passes = int(exp.budget) // spp_pass
        n_train_passes = int(round(exp.training_fraction * n_passes)) if trains else 0
    still_training = trains
    while True:
        if exp.budget_kind == "spp":
            if n_pass >= n_passes:
                break
            training = n_pass < n_train_passes
        else:
            if clock.elapsed >= exp.budget:
                break
            training = trains and clock.elapsed < exp.training_fraction * exp.budget
        if still_training and not training:  # freeze once, timed as training
            with clock:
                t_up = time.perf_counter()
                guide.end_training()
                t["training"] += time.perf_counter() - t_up
            still_training = False
        with clock:
            start = clock.elapsed
            res = tracer.render_pass(spp_pass, pass_seed(seed, n_pass), collect=training, moments=guide.image_moments)
            t["inference"] += res.stats.get("guide_seconds", 0.0)
            stats = {}
            if training:
                t_up = time.perf_counter()
                guide.observe_pass(res.image, res.spp)
                stats = guide.update(res.records) or {}
                dt = time.perf_counter() - t_up
                t["cache"] += float(stats.get("cache_seconds", 0.0))
                t["training"] += dt - float(stats.get("cache_seconds", 0.0))
                for k, v in (res.records.counts if res.records else {}).items():
                    dropped[k] = dropped.get(k, 0) + int(v)
        if training:
            n_train += 1
            t["training_phase"] += clock.elapsed - start
        image = res.image.astype(np.float64) * spp_pass
        total = image if total is None else total + image
        _add_to_group(groups, stats.get("image_group", "training") if training else "render", image, spp_pass,
                      res.moments)
        spp += spp_pass
        n_pass += 1
        n_bad += res.stats["n_nonfinite"]
        if progress is not None:
            progress(n_pass, spp, clock.elapsed)
        # ---- convergence snapshots (outside the clock) -------------------------------------------------
        due = [c for c in pending_spp if spp >= c] + [c for c in pending_sec if clock.elapsed >= c]
        if due:
            snapshot = combined_image(guide, groups, total, spp)
            m = metrics.image_metrics(snapshot, ref)
            conv.append({"spp": spp, "seconds": clock.elapsed, "relmse": m["relmse"], "mse": m["mse"],
                         "mape": m["mape"], "status": m["status"]})
            if exp.save_snapshots:
                conv[-1]["image"] = snapshot.astype(np.float32)
            pending_spp = [c for c in pending_spp if spp < c]
            pending_sec = [c for c in pending_sec if clock.elapsed < c]
    if still_training:  # every pass trained (training fraction near 1): freeze all the same
        guide.end_training()
    final = combined_image(guide, groups, total, spp)
    m = metrics.image_metrics(final, ref)
    if not conv or conv[-1]["spp"] != spp:
        conv.append({"spp": spp, "seconds": clock.elapsed, "relmse": m["relmse"], "mse": m["mse"],
                     "mape": m["mape"], "status": m["status"]})
    tracing = clock.elapsed - t["inference"] - t["training"] - t["cache"]
    row = {**m, "spp": spp, "passes": n_pass, "training_passes": n_train,
           "training_share_realised": (n_train / n_pass) if n_pass else 0.0,
           "seconds": clock.elapsed, "seconds_tracing": tracing, "seconds_inference": t["inference"],
           "seconds_training": t["training"], "seconds_cache": t["cache"],
           "seconds_training_phase": t["training_phase"], "peak_rss_mb": _peak_rss_mb(),
           "n_nonfinite_samples": n_bad, "records_dropped": json.dumps(dropped),
           "image_groups": json.dumps([[str(g.key), g.spp, w] for g, w in zip(groups.values(),
                                                                          image_weights(guide, groups, spp))]),
           "effective": json.dumps(tracer.effective(), sort_keys=True), "method_config": json.dumps(overrides, sort_keys=True)}
    return row, conv, final


def _add_to_group(groups: dict, key, image, spp: int, moments) -> None:
    from methods.base import ImageGroup
    g = groups.setdefault(key, ImageGroup(key=key))
    g.sum = image if g.sum is None else g.sum + image
    if moments is not None:
        g.moments = moments.astype(np.float64) + (0.0 if g.moments is None else g.moments)
    g.spp += spp
    g.passes += 1


def image_weights(guide, groups: dict, spp: int) -> list:
    """Each group's weight in the image: the guide's ``combine_images`` choice, or spp/total (all
    passes at equal weight, the default)."""
    weights = guide.combine_images(list(groups.values()))
    return [g.spp / spp for g in groups.values()] if weights is None else [float(w) for w in weights]


def combined_image(guide, groups: dict, total, spp: int):
    """The image so far: sum_g w_g · (group mean); exactly total/spp for the equal-weight default."""
    weights = guide.combine_images(list(groups.values()))
    if weights is None:
        return total / spp
    return sum(w * g.sum / g.spp for g, w in zip(groups.values(), weights) if w)


# ---- the sweep ------------------------------------------------------------------------------------------
def prepare(exp, out: str):
    """Everything that can fail on bad input, before anything is written: output folder, scenes,
    references given by path. Returns the loaded scenes."""
    from harness import scenes
    from harness.images import read_exr
    parent = out
    while not os.path.exists(parent):
        parent = os.path.dirname(parent) or "."
    if not os.path.isdir(parent):
        raise UserError(f"output folder {out} is not writable: {parent} is not a folder")
    try:  # a real write test: permission bits say nothing for root or on read-only mounts
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UserError(f"output folder {out} is not writable: {exc.strerror}") from None
    loaded = []
    for spec in exp.scenes:
        scene, desc = scenes.load(spec, exp.width, exp.height, exp.scale)
        w, h = (int(v) for v in scene.sensors()[0].film().crop_size())
        given = exp.references.get(desc["name"]) or exp.references.get(spec)
        if given:
            image, _ = read_exr(given)
            if image.shape[:2] != (h, w):
                raise UserError(f"reference {given} is {image.shape[1]}x{image.shape[0]}, scene '{desc['name']}' "
                                f"renders {w}x{h}")
        loaded.append((spec, scene, desc, given))
    return loaded


def run_experiment(exp, out: str | None = None, quiet: bool = False) -> str:
    """Run (or resume) every cell of ``exp``; returns the experiment folder."""
    from tqdm import tqdm

    from harness import reference
    from harness.images import read_exr, write_exr
    from harness.tracer import TracerConfig
    backend.init(exp.variant)
    out = os.path.abspath(out or os.path.join(config_mod.ROOT, "results", exp.name))
    loaded = prepare(exp, out)
    os.makedirs(os.path.join(out, "cells"), exist_ok=True)
    import yaml
    write_atomic(os.path.join(out, "config.resolved.yaml"), yaml.safe_dump(exp.resolved(), sort_keys=False))
    max_depth = TracerConfig.from_dict(exp.tracer).max_depth
    prov = backend.provenance()
    cells = []
    for spec, scene, desc, given in loaded:
        for m in exp.methods:
            overrides = config_mod.method_overrides(m, exp.method_defaults)
            for run, seed in enumerate(exp.seeds()):
                key = config_mod.cell_key(exp, desc["key"], m, seed, overrides)
                cells.append((spec, scene, desc, given, m, run, seed, key))
    todo = [c for c in cells if not os.path.exists(os.path.join(out, "cells", f"{c[-1]}.json"))]
    if not quiet:
        print(f"{exp.name}: {len(cells)} cells, {len(cells) - len(todo)} done, {len(todo)} to run -> {out}", flush=True)
    refs = {}
    bar = tqdm(total=len(todo), desc=exp.name, unit="cell", disable=quiet, leave=False, file=sys.stderr)
    for spec, scene, desc, given, m, run, seed, key in todo:
        if desc["name"] not in refs:
            if given:
                refs[desc["name"]] = (read_exr(given)[0], {"spp": None, "path": given})
            else:
                image, meta, _ = reference.get_reference(spec, max_depth=max_depth, spp=exp.reference_spp,
                                                         scene=scene, desc=desc, progress=not quiet)
                refs[desc["name"]] = (image, meta)
        ref, ref_meta = refs[desc["name"]]
        bar.set_postfix_str(f"{desc['name']} {m.label} seed {seed}")
        inner = tqdm(total=exp.budget, desc="  " + ("spp" if exp.budget_kind == "spp" else "seconds"),
                     disable=quiet, leave=False, file=sys.stderr, position=1,
                     bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f}")

        def progress(n_pass, spp, elapsed, inner=inner):
            inner.n = min(spp if exp.budget_kind == "spp" else elapsed, exp.budget)
            inner.refresh()
        row, conv, image = run_cell(exp, scene, ref, m, seed, progress=progress)
        inner.close()
        row.update(experiment=exp.name, scene=desc["name"], method=m.label, method_name=m.method, run=run,
                   seed=seed, budget_kind=exp.budget_kind, budget=exp.budget, training_fraction=exp.training_fraction,
                   ref_spp=ref_meta.get("spp"), cell=key, commit=prov["git"]["commit"], dirty=prov["git"]["dirty"],
                   variant=prov["variant"], device=prov["device"], mitsuba=prov["mitsuba"], drjit=prov["drjit"],
                   python=prov["python"], date=time.strftime("%Y-%m-%dT%H:%M:%S"))
        write_exr(os.path.join(out, "images", f"{desc['name']}_{m.label}_seed{seed}.exr"), image,
                  {"cell": key, "scene": desc["name"], "method": m.label, "seed": seed, "spp": row["spp"]})
        for c in conv:
            snapshot = c.pop("image", None)
            if snapshot is not None:
                write_exr(os.path.join(out, "images", "snapshots", f"{desc['name']}_{m.label}_seed{seed}_spp{c['spp']}.exr"),
                          snapshot, {"cell": key, "spp": c["spp"], "seconds": c["seconds"]})
        # the cell file is written last: it is the commit point of the cell
        write_atomic(os.path.join(out, "cells", f"{key}.json"), json.dumps({"row": row, "convergence": conv}))
        bar.update(1)
        if not quiet:
            flag = "" if row["status"] == "ok" else f" [{row['status']}]"
            tqdm.write(f"  {desc['name']:<14s} {m.label:<10s} seed {seed}: relMSE {row['relmse']:.4g}{flag}, "
                       f"{row['spp']} spp, {row['seconds']:.1f} s", file=sys.stderr)
    bar.close()
    collect_tables(out, [c[-1] for c in cells])
    return out


def collect_tables(out: str, keys: list[str] | None = None) -> tuple:
    """Rebuild runs.csv and convergence.csv from the cell files (only ``keys`` if given)."""
    import pandas as pd
    folder = os.path.join(out, "cells")
    names = [f"{k}.json" for k in keys] if keys is not None else sorted(f for f in os.listdir(folder) if f.endswith(".json"))
    rows, conv = [], []
    for name in names:
        path = os.path.join(folder, name)
        if not os.path.exists(path):
            continue
        with open(path) as fh:
            cell = json.load(fh)
        rows.append(cell["row"])
        for c in cell["convergence"]:
            conv.append({"scene": cell["row"]["scene"], "method": cell["row"]["method"], "seed": cell["row"]["seed"],
                         "cell": cell["row"]["cell"], **c})
    runs, convergence = pd.DataFrame(rows), pd.DataFrame(conv)
    write_atomic(os.path.join(out, "runs.csv"), runs.to_csv(index=False))
    write_atomic(os.path.join(out, "convergence.csv"), convergence.to_csv(index=False))
    return runs, convergence
