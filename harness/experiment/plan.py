"""Dry runs (``python -m harness run CONFIG --dry-run``): the cells a sweep would run, those already
stored, the references it would render, and an estimate of its wall time, rendering and writing nothing.

**The same answer as a sweep.** Cells and keys come from :func:`harness.experiment.sweep.sweep_cells`
and the done/to-run split from :func:`~harness.experiment.sweep.cells_to_run`, the functions a sweep
uses, so a dry run cannot list a cell the sweep would skip or the reverse. A built-in scene is only
described (its content key and film size come from its dict; no scene is loaded, no kernel compiled); a
scene file is loaded, since its film's size is Mitsuba's to say, and never rendered. Cached references
are judged from their headers by the rule :func:`~harness.experiment.reference.get_reference` applies.
Nothing is written: no results folder, no lock, no provenance, no reference; the output folder is
checked without the write probe a real run makes.

**The estimate**, per cell to run, with where it came from (cells run one after another, as the local
executor runs them):

* stored cells of the same scene and method (valid cell files in the experiment folder, of any key):
  under a time budget the budget itself; under an spp budget their seconds per sample, times the cell's
  samples (spp x pixels). On top, their measured overheads (``seconds_wall`` beyond the budget's time:
  snapshots, FLIP) and, for the first cell of a (scene, method) in the run, their warm-up;
* else, under a time budget, the budget alone (its overheads not known);
* else, under an spp budget, the scene's native ``path`` rate: from a cached reference's render time
  (one large enough that its fixed costs do not dominate, :data:`MIN_RATE_SAMPLES`), else from
  ``bench scenes`` (:data:`BENCH_SCENES`), else a rough guess (:data:`ROUGH_NATIVE_MSPS`). A guide costs
  more than native path per sample, so these are lower bounds, and said to be.

A reference to render costs its samples at the scene's native rate, by the same sources.
"""
from __future__ import annotations

import dataclasses
import glob
import json
import math
import os

from harness.experiment import config as config_mod
from harness.experiment import reference, sweep
from harness.experiment.store import read_cell
from harness.files import TMP_PREFIX, read_exr_meta

#: where ``python -m harness bench scenes`` keeps its rows: each built-in scene's native path time
BENCH_SCENES = os.path.join(config_mod.ROOT, "results", "bench", "scenes.json")
#: native path Msamples/s assumed where nothing is measured: about the middle of the built-in scenes'
#: rates in scenes/README.md's ``bench scenes`` table (a 2-core CPU); any other machine differs
ROUGH_NATIVE_MSPS = 1.0
#: fewer samples than this and a reference's render time is mostly fixed costs (kernel compilation, pass
#: launches): a tiny reference (the test suite's) says nothing of the rate of a large one
MIN_RATE_SAMPLES = 2 ** 22


@dataclasses.dataclass
class PlannedCell:
    scene: str
    method: str
    seed: int
    done: bool
    seconds: float = 0.0           # estimated wall time (to run)
    source: str = ""               # where the estimate came from
    rough: bool = False            # a guess, not a measurement of this scene and method


@dataclasses.dataclass
class PlannedReference:
    scene: str
    width: int
    height: int
    spp: int
    status: str                    # what get_reference would do: 'rendered' (not cached) or 'replaced' (stale)
    seconds: float
    source: str
    rough: bool


@dataclasses.dataclass
class Plan:
    """A dry run of one experiment: its cells, the references it would render, the estimate."""
    name: str
    out: str
    budget: str
    cells: list
    references: list               # PlannedReference of every reference to render
    partial_files: int             # .tmp-* files a real run would remove first
    executor: str

    @property
    def to_run(self) -> list:
        return [c for c in self.cells if not c.done]

    @property
    def seconds(self) -> float:
        """Estimated wall time of the cells to run and the references to render, one after another."""
        return sum(c.seconds for c in self.to_run) + sum(r.seconds for r in self.references)

    @property
    def rough(self) -> int:
        """How many of the estimates are rough (no measurement of that scene and method)."""
        return sum(c.rough for c in self.to_run) + sum(r.rough for r in self.references)


def plan_experiment(exp, out: str | None = None, earlier: dict | None = None) -> Plan:
    """The dry run of ``exp`` into ``out`` (default ``results/<name>``), as the module doc describes.
    ``earlier``: reference path -> (experiment, spp), the references the experiments before this one in
    the same command will have rendered (updated with this one's): its sweep finds those cached."""
    from harness.render import backend
    from harness.render.tracer import TracerConfig
    out = os.path.abspath(out or os.path.join(config_mod.ROOT, "results", exp.name))
    backend.init(exp.variant)
    sweep.check_output_folder(out, probe=False)
    described, sizes = _describe_scenes(exp)
    cells = sweep.sweep_cells(exp, described)
    todo = {c[-1] for c in sweep.cells_to_run(out, cells)}
    max_depth = TracerConfig.from_dict(exp.tracer).max_depth
    costs = _stored_costs(out)
    planned, warmed = [], set()
    for spec, _, desc, _, m, run, seed, key in cells:
        p = PlannedCell(desc["name"], m.label, seed, done=key not in todo)
        if not p.done:
            first = (desc["name"], m.label) not in warmed
            warmed.add((desc["name"], m.label))
            p.seconds, p.source, p.rough = _cell_estimate(exp, desc["name"], m.label, sizes[desc["name"]],
                                                          costs.get((desc["name"], m.label), []), max_depth, first)
        planned.append(p)
    references = []
    scenes_to_run = {c.scene for c in planned if not c.done}
    for spec, _, desc, given in described:
        if desc["name"] not in scenes_to_run or given:
            continue
        w, h = sizes[desc["name"]]
        status = reference.reference_status(desc, w, h, max_depth, exp.reference_spp)
        if status == "reused":
            continue
        spp = 2 * ((exp.reference_spp + 1) // 2)   # two halves, as render_halves renders them
        path = reference.reference_path(desc["name"], w, h, max_depth)
        if earlier is not None and spp <= earlier.get(path, (None, 0))[1]:   # cached by then
            continue
        rate, source, rough = _native_rate(desc["name"], max_depth)
        references.append(PlannedReference(desc["name"], w, h, spp, status, rate * w * h * spp, source, rough))
        if earlier is not None:
            earlier[path] = (exp.name, spp)
    budget = f"{exp.budget:g} {'spp' if exp.budget_kind == 'spp' else 's'}"
    return Plan(exp.name, out, budget, planned, references, _partial_files(out), exp.executor.get("type", "local"))


def expected_cells(exp) -> list[tuple]:
    """Every cell of ``exp`` with its key, as :func:`sweep.sweep_cells` lists them, the scenes described
    and not loaded: what a published experiment's stored cells are checked against."""
    return sweep.sweep_cells(exp, _describe_scenes(exp)[0])


def _describe_scenes(exp):
    """(spec, scene or None, desc, given) per scene, as :func:`sweep.prepare` gives them but without loading
    a built-in scene, and each scene's film size; the given references checked as a real run checks them."""
    from harness.render import loading
    described, sizes = [], {}
    for spec in exp.scenes:
        desc = loading.describe(spec, exp.width, exp.height, exp.scale)
        scene = None
        if desc["kind"] == "builtin":
            w, h = desc["width"], desc["height"]
        else:
            scene, desc = loading.load(spec, exp.width, exp.height, exp.scale)
            w, h = (int(v) for v in scene.sensors()[0].film().crop_size())
        given = sweep.given_reference(exp, spec, desc)
        if given:
            sweep.check_given_reference(given, desc["name"], w, h)
        sweep.check_probes(exp, desc["name"], w, h)
        described.append((spec, scene, desc, given))
        sizes[desc["name"]] = (w, h)
    return described, sizes


def _stored_costs(out: str) -> dict:
    """(scene, method label) -> the rows of the experiment folder's valid cell files, of any key."""
    costs: dict = {}
    for path in sorted(glob.glob(os.path.join(out, "cells", "*.json"))):
        if os.path.basename(path).startswith(TMP_PREFIX):
            continue
        cell, _ = read_cell(path)
        if cell is not None:
            row = cell["row"]
            costs.setdefault((row.get("scene"), row.get("method")), []).append(row)
    return costs


def _number(row: dict, key: str) -> float | None:
    value = row.get(key)
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def _cell_estimate(exp, scene: str, method: str, size, rows: list, max_depth: int, first: bool):
    """(seconds or None, where from, rough?) of one cell to run; ``first``: the run's first cell of its
    (scene, method), which pays the warm-up."""
    w, h = size
    samples = w * h * exp.budget if exp.budget_kind == "spp" else None
    timed = [r for r in rows if _number(r, "seconds") and _number(r, "spp")]
    if timed:
        if samples is None:
            seconds = float(exp.budget)
        else:  # a stored cell without its size (stored before the columns) is taken at this cell's size
            per_sample = [r["seconds"] / (r["spp"] * (r.get("width") or w) * (r.get("height") or h)) for r in timed]
            seconds = samples * sum(per_sample) / len(per_sample)
        overheads = [r["seconds_wall"] - r["seconds"] - (_number(r, "seconds_warmup") or 0.0)
                     for r in timed if _number(r, "seconds_wall")]
        warmups = [r["seconds_warmup"] for r in timed if (_number(r, "seconds_warmup") or 0.0) > 0.0]
        extra = []
        if overheads:
            seconds += max(0.0, sum(overheads) / len(overheads))
        else:
            extra.append("overheads not stored")
        if first and warmups:
            seconds += max(warmups)   # the largest: the first of its cells compiled, the others found kernels cached
        elif first:
            extra.append("warm-up not stored")
        what = "the budget" if samples is None else "their seconds per sample"
        return seconds, f"stored cells of the scene and method: {what}" + "".join(f", {e}" for e in extra), False
    if samples is None:
        return float(exp.budget), "the budget alone: no stored cell of the scene and method, overheads not known", True
    rate, source, _ = _native_rate(scene, max_depth)
    return rate * samples, f"native path rate ({source}); the method's own cost not known: a lower bound", True


def _native_rate(scene: str, max_depth: int) -> tuple[float, str, bool]:
    """(seconds per sample of native ``path`` on ``scene``, where from, rough?): cached references'
    render times (those at ``max_depth`` first), else ``bench scenes``' stored row, else
    :data:`ROUGH_NATIVE_MSPS`."""
    measured = []   # (same max_depth?, samples, seconds)
    for path in glob.glob(os.path.join(reference.DEFAULT_DIR, f"{glob.escape(scene)}_*x*_d*.exr")):
        try:
            meta = read_exr_meta(path)
        except Exception:  # noqa: BLE001 - an unreadable reference is simply no measurement
            continue
        if meta.get("scene") == scene and _number(meta, "seconds") and meta.get("spp"):
            samples = meta["spp"] * meta["width"] * meta["height"]
            if samples >= MIN_RATE_SAMPLES:
                measured.append((meta.get("max_depth") == max_depth, samples, meta["seconds"]))
    if measured:
        same_depth, samples, seconds = max(measured)   # at this depth first, then the largest
        depth = "" if same_depth else ", at another max_depth"
        return seconds / samples, f"the scene's largest cached reference's render time{depth}", False
    try:
        with open(BENCH_SCENES) as fh:
            r = {r["scene"]: r for r in json.load(fh)["rows"]}[scene]
        return r["native_seconds"] / (r["width"] * r["height"] * r["spp"]), "bench scenes' row of the scene", False
    except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError):
        pass
    return 1e-6 / ROUGH_NATIVE_MSPS, (f"a rough guess of {ROUGH_NATIVE_MSPS:g} Msamples/s, nothing measured for the scene: "
                                      f"python -m harness bench scenes measures it"), True


def _partial_files(out: str) -> int:
    n = 0
    for _, _, files in os.walk(out):
        n += sum(name.startswith(TMP_PREFIX) for name in files)
    return n


def duration(seconds: float) -> str:
    """``1 h 05 min``, ``4 min 12 s``, ``38 s``, ``0.4 s``."""
    if seconds < 10:
        return f"{seconds:.1f} s"
    s = int(round(seconds))
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s" if s >= 60 else f"{s} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def format_plan(plan: Plan) -> str:
    """The dry run's table: one line per cell (done, or to run with its estimate and a note number),
    the references to render, the notes (where each estimate came from, ``~``: rough), then the
    counts and the estimated wall time."""
    notes: list = []

    def note(source: str) -> str:
        if source not in notes:
            notes.append(source)
        return f"[{notes.index(source) + 1}]"

    lines = [f"{plan.name} -> {plan.out} (dry run: nothing rendered, nothing written)"]
    sw = max([5] + [len(c.scene) for c in plan.cells])
    mw = max([6] + [len(c.method) for c in plan.cells])
    bw = max(6, len(plan.budget))
    lines.append(f"  {'scene':<{sw}}  {'method':<{mw}}  seed  {'budget':<{bw}}  {'state':<6}  {'estimate':>9}")
    for c in plan.cells:
        est = "" if c.done else f"{'~' if c.rough else ''}{duration(c.seconds)} {note(c.source)}"
        lines.append(f"  {c.scene:<{sw}}  {c.method:<{mw}}  {c.seed:>4}  {plan.budget:<{bw}}  "
                     f"{'done' if c.done else 'to run':<6}  {est:>9}".rstrip())
    for r in plan.references:
        why = "stale or unreadable, replaced" if r.status == "replaced" else "not cached"
        lines.append(f"  reference {r.scene} {r.width}x{r.height}, {r.spp} spp, to render ({why}): "
                     f"{'~' if r.rough else ''}{duration(r.seconds)} {note('native path rate: ' + r.source)}")
    lines += [f"  {note(n)} {n}" for n in list(notes)]
    if plan.partial_files:
        lines.append(f"  {plan.partial_files} partial file(s) of an interrupted run would be removed first")
    n, todo = len(plan.cells), len(plan.to_run)
    said = [f"{plan.rough} rough, marked ~"] if plan.rough else []
    if plan.executor == "ray" and todo:
        said.append("one cell after another: Ray runs cells side by side")
    lines.append(f"{plan.name}: {n} cells, {n - todo} done, {todo} to run, {len(plan.references)} reference(s) to "
                 f"render; estimated {duration(plan.seconds)}" + (f" ({'; '.join(said)})" if said else ""))
    return "\n".join(lines)


def format_total(plans: list) -> str:
    """The line under several experiments' dry runs: their counts and estimates summed."""
    todo = sum(len(p.to_run) for p in plans)
    rough = sum(p.rough for p in plans)
    return (f"all {len(plans)} experiments: {sum(len(p.cells) for p in plans)} cells, {todo} to run, "
            f"{sum(len(p.references) for p in plans)} reference(s) to render; estimated "
            f"{duration(sum(p.seconds for p in plans))}" + (f" ({rough} rough)" if rough else ""))
