"""Sweeps: every (scene, method, seed) cell of an experiment, run (or resumed) and stored.

:func:`run_experiment` checks everything that can fail on bad input before anything is written
(:func:`prepare`), takes the folder's lock, runs the cells that are not stored yet, one after the other
here or as Ray tasks (:mod:`harness.experiment.ray_executor`), and rebuilds the tables from the store.
A write that fails mid-sweep (disk full, read-only folder) stops the sweep with one error line
(:class:`harness.files.WriteError`), keeping every finished cell and leaving no partial file.
"""
from __future__ import annotations

import os
import sys
import tempfile

import numpy as np

from harness.experiment import probes, provenance
from harness.errors import UserError
from harness.experiment import config as config_mod
from harness.experiment.cell import Warmup, cell_line, run_cell
from harness.experiment.reference import reference_for
from harness.experiment.store import SweepLock, cell_done, collect_tables, remove_partial_files, store_cell
from harness.files import WRITE_ERRNOS, WriteError, read_exr, write_atomic
from harness.render import backend


def prepare(exp, out: str):
    """Everything that can fail on bad input, before anything is written: output folder, scenes,
    references given by path. Returns the loaded scenes."""
    from harness.render import loading
    check_output_folder(out)
    loaded = []
    for spec in exp.scenes:
        scene, desc = loading.load(spec, exp.width, exp.height, exp.scale)
        w, h = (int(v) for v in scene.sensors()[0].film().crop_size())
        given = given_reference(exp, spec, desc)
        if given:
            check_given_reference(given, desc["name"], w, h)
        check_probes(exp, desc["name"], w, h)
        loaded.append((spec, scene, desc, given))
    return loaded


def check_probes(exp, name: str, width: int, height: int) -> None:
    """Every probe pixel the config names (``metrics.probes``) lies inside the scene's image."""
    for x, y in exp.probes:
        if x >= width or y >= height:
            raise UserError(f"'metrics.probes': pixel [{x}, {y}] is outside scene '{name}''s {width}x{height} image")


def check_output_folder(out: str, probe: bool = True) -> None:
    """The output folder can be made: its nearest existing parent is a folder, and (``probe``) a file
    can be written there. A dry run does not probe: it writes nothing, not even a probe."""
    parent = out
    while not os.path.exists(parent):
        parent = os.path.dirname(parent) or "."
    if not os.path.isdir(parent):
        raise UserError(f"output folder {out} is not writable: {parent} is not a folder")
    if not probe:
        return
    try:  # a real write test: permission bits say nothing for root or on read-only mounts
        fd, probe_path = tempfile.mkstemp(prefix=".probe-", dir=parent)
        os.close(fd)
        os.unlink(probe_path)
    except OSError as exc:
        raise UserError(f"output folder {out} is not writable: {exc.strerror}") from None


def given_reference(exp, spec: str, desc: dict) -> str | None:
    """The reference EXR the config gives for a scene (by name or by its spec), or None: render one."""
    return exp.references.get(desc["name"]) or exp.references.get(spec)


def check_given_reference(given: str, name: str, width: int, height: int) -> None:
    """A given reference must read as an EXR, be finite and have the scene's size."""
    try:
        image, _ = read_exr(given)
    except Exception as exc:  # noqa: BLE001 - OpenEXR raises RuntimeError for any unreadable file
        raise UserError(f"reference {given} cannot be read as an EXR image: {str(exc).splitlines()[0]}") from None
    bad = int(np.count_nonzero(~np.isfinite(image)))
    if bad:
        raise UserError(f"reference {given} has {bad} non-finite values (NaN/Inf): relMSE against it is undefined")
    if image.shape[:2] != (height, width):
        raise UserError(f"reference {given} is {image.shape[1]}x{image.shape[0]}, scene '{name}' "
                        f"renders {width}x{height}")


def sweep_cells(exp, loaded: list) -> list[tuple]:
    """Every cell of ``exp`` in the order a sweep runs them, as (spec, scene, desc, given, method, run,
    seed, key) from ``loaded``'s (spec, scene, desc, given) per scene."""
    cells = []
    for spec, scene, desc, given in loaded:
        for m in exp.methods:
            settings = config_mod.method_settings(m, config_mod.method_overrides(m, exp.method_defaults))
            for run, seed in enumerate(exp.seeds()):
                key = config_mod.cell_key(exp, desc["key"], m, seed, settings)
                cells.append((spec, scene, desc, given, m, run, seed, key))
    return cells


def cells_to_run(out: str, cells: list) -> list[tuple]:
    """The cells without a valid stored file for their key: what a sweep runs (and a dry run lists)."""
    return [c for c in cells if not cell_done(out, c[-1])]


def run_experiment(exp, out: str | None = None, quiet: bool = False) -> str:
    """Run (or resume) every cell of ``exp``; returns the experiment folder. A failed write raises
    :class:`WriteError` naming the file; the cells finished before it are kept."""
    out = os.path.abspath(out or os.path.join(config_mod.ROOT, "results", exp.name))
    try:
        return _run_experiment(exp, out, quiet)
    except WriteError:
        raise
    except OSError as exc:
        if exc.errno in WRITE_ERRNOS:
            raise WriteError(exc.errno, f"cannot write {exc.filename or out}: {exc.strerror}; the finished cells "
                             f"are kept, rerun to resume") from None
        raise


def _run_experiment(exp, out: str, quiet: bool) -> str:
    backend.init(exp.variant)
    loaded = prepare(exp, out)
    os.makedirs(os.path.join(out, "cells"), exist_ok=True)
    with SweepLock(out):
        return _sweep(exp, out, quiet, loaded)


def _sweep(exp, out: str, quiet: bool, loaded) -> str:
    from tqdm import tqdm

    from harness.render.tracer import TracerConfig
    partial = remove_partial_files(out)
    if partial:
        print(f"warning: removed {partial} partial file(s) left by an interrupted run in {out}", file=sys.stderr)
    import yaml
    write_atomic(os.path.join(out, "config.resolved.yaml"), yaml.safe_dump(exp.resolved(), sort_keys=False))
    max_depth = TracerConfig.from_dict(exp.tracer).max_depth
    prov = provenance.provenance()
    cells = sweep_cells(exp, loaded)
    todo = cells_to_run(out, cells)
    if not quiet:
        print(f"{exp.name}: {len(cells)} cells, {len(cells) - len(todo)} done, {len(todo)} to run -> {out}", flush=True)
    if exp.executor.get("type") == "ray":
        from harness.experiment import ray_executor
        failed = ray_executor.run_cells(exp, out, todo, max_depth, quiet)
        collect_tables(out, [c[-1] for c in cells])
        if failed:
            raise CellsFailed(failed)
        return out
    refs, pixels, warmup = {}, {}, Warmup()
    bar = tqdm(total=len(todo), desc=exp.name, unit="cell", disable=quiet, leave=False, file=sys.stderr)
    for spec, scene, desc, given, m, run, seed, key in todo:
        if desc["name"] not in refs:
            refs[desc["name"]] = reference_for(exp, spec, scene, desc, given, max_depth, quiet)
            pixels[desc["name"]] = probes.scene_probes(exp, scene, refs[desc["name"]][0], max_depth)
            if pixels[desc["name"]]:
                probes.scene_view(out, scene, desc, pixels[desc["name"]], max_depth, exp.probe_spp)
        ref, ref_meta = refs[desc["name"]]
        bar.set_postfix_str(f"{desc['name']} {m.label} seed {seed}")
        inner = tqdm(total=exp.budget, desc="  " + ("spp" if exp.budget_kind == "spp" else "seconds"),
                     disable=quiet, leave=False, file=sys.stderr, position=1,
                     bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f}")

        def progress(n_pass, spp, elapsed, inner=inner):
            inner.n = min(spp if exp.budget_kind == "spp" else elapsed, exp.budget)
            inner.refresh()
        row, conv, image = run_cell(exp, scene, ref, m, seed, progress=progress, warmup=warmup,
                                    probes=pixels[desc["name"]])
        inner.close()
        row = store_cell(out, exp, desc, m, run, seed, key, row, conv, image, ref_meta, prov)
        bar.update(1)
        if not quiet:
            tqdm.write(cell_line(desc["name"], m.label, seed, row), file=sys.stderr)
    bar.close()
    collect_tables(out, [c[-1] for c in cells])
    return out


class CellsFailed(RuntimeError):
    """Cells that raised (on Ray: after their retry); the others finished and are in the tables."""

    def __init__(self, failed: list[tuple[str, str]]):
        self.failed = failed
        super().__init__(f"{len(failed)} cell(s) failed: " + "; ".join(f"{name}: {err}" for name, err in failed[:3]))
