"""One cell: a (scene, method, seed) trained and rendered through one schedule, one timer.

**Schedule** (:func:`run_cell`, the same for every method): training passes (records collected, the
method's ``update`` called) until the training share of the budget is spent, then render passes with
the method frozen (the plan is :class:`harness.experiment.budget.Schedule`). Every pass, training ones
included, enters the final image with equal weight (the DF paper's convention), unless the guide
weights its own groups of passes (``Guide.combine_images``: the cell keeps one sum per ``image_group``
that ``update`` names, the render passes last; PPG's ``discard``/``inversevar``). Under a time budget
passes shrink by powers of two down to 1 spp to fill what is left, so every method ends on the budget
and on the training share instead of up to one pass past them; realised time, training share and
every pass's spp and seconds are recorded. Methods that learn nothing (PT) render every pass.

**Timing**: Dr.Jit is synchronised before every clock read. Kernel compilation is excluded the same
way for every method: before the timed run, a throw-away instance of the method runs the cell's
training and render passes (:class:`Warmup`), which compiles (or loads from Dr.Jit's disk cache) every
kernel the run will use; then a fresh instance is timed. Time is split into tracing, guide inference
(host guides; a guide fused into the Dr.Jit kernels is part of tracing), guide training and cache
training (``UpdateResult.cache_seconds``). Snapshot metrics are computed outside the timed regions.
Peak memory is the process's peak RSS (Linux ``VmHWM``), reset at the start of the cell and again when
training ends, so the row has the training phase's and the guiding-only phase's peaks (and the guide's
own bytes, ``Guide.memory``, at the end of each).
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time

import numpy as np

from harness.experiment import config as config_mod
from harness.experiment import probes as probe_maps
from harness.experiment.budget import Clock, Schedule, pass_sizes
from harness.experiment.row import CellRow
from harness.experiment.resources import (kernel_cache_files, kernels_compiled_since, peak_rss_mb, release_memory,
                                          reset_peak_rss)
from harness.experiment.seeds import (WARMUP_SEED, method_seed, pass_seed, seed_global_generators,
                                      seeded_overrides)


def run_cell(exp, scene, ref, spec, seed: int, progress=None,
             warmup: Warmup | None = None, probes: list | None = None) -> tuple[CellRow, list, np.ndarray]:
    """Train and render one (scene, method, seed) under the experiment's budget.

    ``warmup`` remembers what this process has already compiled (the sweep holds one for all its
    cells); without one the cell warms up on its own. ``probes``: pixels of the learned-distribution
    view, whose maps of the frozen guide are taken after the last pass (``row.probe_view``, their
    cost ``row.seconds_probes``). Returns (row of numbers for the runs table, convergence rows,
    final image)."""
    from harness.render.tracer import TracerConfig
    tracer_cfg = TracerConfig.from_dict(exp.tracer)
    overrides = config_mod.method_overrides(spec, exp.method_defaults)
    timed_budget = exp.budget_kind == "seconds"

    started = time.perf_counter()
    (warmup or Warmup()).ensure(scene, tracer_cfg, spec.method, overrides, exp.spp_per_pass, timed_budget)
    warmup_seconds = time.perf_counter() - started

    mseed, tracer = new_tracer(scene, tracer_cfg, spec.method, overrides, method_seed(seed))
    guide = tracer.guide
    trains = tracer.caps.trains
    reset_peak_rss()
    cell = _CellTally(pending_spp=list(exp.checkpoints_spp), pending_sec=list(exp.checkpoints_seconds),
                      started=started, warmup_seconds=warmup_seconds)
    kernels_before = kernel_cache_files()
    schedule = Schedule(exp, timed_budget, trains)
    still_training = trains
    while True:
        planned = schedule.next_pass(cell.passes, cell.clock.elapsed, still_training)
        if planned is None:
            break
        training, pass_spp = planned
        if still_training and not training:
            _freeze(guide, cell)
            still_training = False
        if pass_spp is None:  # a render pass under a time budget: sized after the freeze, which took time
            pass_spp = schedule.render_pass_spp(cell.clock.elapsed)
            if pass_spp is None:
                break
        res, learned, seconds = _run_pass(tracer, guide, cell, training, pass_spp, seed)
        schedule.record(training, res.spp, seconds)
        _account_pass(cell, res, learned, training, seconds)
        if progress is not None:
            progress(cell.passes, cell.spp, cell.clock.elapsed)
        _take_snapshots(exp, guide, cell, ref)
    if still_training:  # every pass trained (training fraction near 1): freeze all the same
        _freeze(guide, cell)
    cell.kernels_compiled = kernels_compiled_since(kernels_before)
    row, conv, final = _finish_cell(exp, ref, tracer, cell, overrides, mseed, timed_budget)
    # The guide stays frozen through the render passes, so its maps now are the ones it rendered
    # with; taken here, off the clock and after every number of the row, they change none of them.
    row.probe_view = probe_maps.cell_view(tracer, scene, list(probes or []), tracer_cfg.max_depth)
    row.seconds_probes = row.probe_view["seconds"] if row.probe_view else 0.0
    return row, conv, final


@dataclasses.dataclass
class _CellTally:
    """What a cell has done so far: its clock and time split, passes, samples and image sums."""
    pending_spp: list                       # convergence checkpoints not reached yet
    pending_sec: list
    started: float = dataclasses.field(default_factory=time.perf_counter)  # the cell's start, warm-up included
    warmup_seconds: float = 0.0             # the warm-up this cell ran (0: its configuration was warm)
    clock: Clock = dataclasses.field(default_factory=Clock)
    times: dict = dataclasses.field(default_factory=lambda: {"inference": 0.0, "training": 0.0, "cache": 0.0,
                                                             "training_phase": 0.0})
    total: np.ndarray | None = None         # sum over passes of image·spp
    spp: int = 0
    train_spp: int = 0
    passes: int = 0
    training_passes: int = 0
    n_bad: int = 0                          # non-finite samples the tracer dropped
    dropped: dict = dataclasses.field(default_factory=dict)  # records dropped, by reason
    groups: dict = dataclasses.field(default_factory=dict)   # image_group key -> ImageGroup (combine_images)
    pass_log: list = dataclasses.field(default_factory=list)  # [training?, spp, seconds] of every pass
    conv: list = dataclasses.field(default_factory=list)      # convergence rows
    memory: dict = dataclasses.field(default_factory=dict)    # per-phase peak RSS and guide MB
    kernels_compiled: int | None = None     # kernels compiled during the passes (None: not known)


def _freeze(guide, cell: _CellTally) -> None:
    """End the guide's training, once, timed as training."""
    with cell.clock:
        t_up = time.perf_counter()
        guide.end_training()
        dt = time.perf_counter() - t_up
    release_memory()   # outside the clock: housekeeping, not the method's training
    cell.times["training"] += dt
    cell.times["training_phase"] += dt
    _end_training_phase_memory(guide, cell)


def _end_training_phase_memory(guide, cell: _CellTally) -> None:
    """Peak RSS and guide bytes of the training phase, then a fresh peak for the guiding-only phase
    (the tables' memory columns: a method that needs much more memory to learn than to render shows it)."""
    cell.memory["peak_rss_training_mb"] = peak_rss_mb()
    cell.memory["guide_mb_training"] = _guide_mb(guide)
    reset_peak_rss()


def guide_bytes(guide) -> int:
    """The bytes a guide says it holds (``Guide.memory``, summed over its parts)."""
    return int(sum(v for v in guide.memory().values() if isinstance(v, (int, float))))


def _guide_mb(guide) -> float:
    return guide_bytes(guide) / 2**20


def _run_pass(tracer, guide, cell: _CellTally, training: bool, pass_spp: int, run_seed: int):
    """One pass on the clock: the render (records collected if ``training``) and, if training, the
    guide's update, with the guide inference, training and cache time split off.
    Returns (PassResult, UpdateResult or None, the pass's seconds)."""
    t = cell.times
    with cell.clock:
        start = cell.clock.elapsed
        res = tracer.render_pass(pass_spp, pass_seed(run_seed, cell.passes), collect=training,
                                 moments=tracer.caps.image_moments)
        t["inference"] += res.stats.get("guide_seconds", 0.0)
        learned = None
        if training:
            t_up = time.perf_counter()
            learned = learn_from_pass(guide, res)
            dt = time.perf_counter() - t_up
            t["cache"] += learned.cache_seconds
            t["training"] += dt - learned.cache_seconds
            for k, v in (res.records.counts if res.records else {}).items():
                cell.dropped[k] = cell.dropped.get(k, 0) + int(v)
            res.records = None    # learned from: they must not stay alive beside the next pass
    return res, learned, cell.clock.elapsed - start


def _account_pass(cell: _CellTally, res, learned, training: bool, seconds: float) -> None:
    """Add a finished pass to the cell: its log entry, counts, and its image to the sums."""
    cell.pass_log.append([int(training), int(res.spp), round(seconds, 6)])
    if training:
        cell.training_passes += 1
        cell.train_spp += res.spp
        cell.times["training_phase"] += seconds
        if learned.rejected:  # records the tracer kept but the method could not use: lost training data too
            cell.dropped["rejected_by_method"] = cell.dropped.get("rejected_by_method", 0) + int(learned.rejected)
    image = res.image.astype(np.float64) * res.spp
    cell.total = image if cell.total is None else cell.total + image
    _add_to_group(cell.groups, learned.image_group if training else "render", image, res.spp, res.moments)
    cell.spp += res.spp
    cell.passes += 1
    cell.n_bad += res.stats["n_nonfinite"]


def _convergence_row(spp: int, seconds: float, m: dict) -> dict:
    return {"spp": spp, "seconds": seconds, "relmse": m["relmse"], "mse": m["mse"], "mape": m["mape"],
            "status": m["status"]}


def _take_snapshots(exp, guide, cell: _CellTally, ref) -> None:
    """A convergence row (and image, if asked) at every checkpoint the cell has now passed, by spp
    or seconds; called outside the clock, so metrics never count as the method's time."""
    from harness import metrics
    spp, elapsed = cell.spp, cell.clock.elapsed
    due = [c for c in cell.pending_spp if spp >= c] + [c for c in cell.pending_sec if elapsed >= c]
    if not due:
        return
    snapshot = combined_image(guide, cell.groups, cell.total, spp)
    cell.conv.append(_convergence_row(spp, elapsed, metrics.image_metrics(snapshot, ref)))
    if exp.save_snapshots:
        cell.conv[-1]["image"] = snapshot.astype(np.float32)
    cell.pending_spp = [c for c in cell.pending_spp if spp < c]
    cell.pending_sec = [c for c in cell.pending_sec if elapsed < c]


def _finish_cell(exp, ref, tracer, cell: _CellTally, overrides: dict, mseed: int, timed_budget: bool):
    """The final image, its metrics (also the last convergence row) and the cell's row for the runs
    table, with the tracer settings actually in force. Returns (row, convergence rows, final image)."""
    from harness import metrics
    guide, t, elapsed, spp = tracer.guide, cell.times, cell.clock.elapsed, cell.spp
    final = combined_image(guide, cell.groups, cell.total, spp)
    m = metrics.image_metrics(final, ref)
    if not cell.conv or cell.conv[-1]["spp"] != spp:
        cell.conv.append(_convergence_row(spp, elapsed, m))
    from harness.flip import hdr_flip
    m["flip"] = hdr_flip(final, ref)[0]  # the final image only: FLIP costs about a second per image
    row = CellRow(
        metrics=m, spp=spp, passes=cell.passes, training_passes=cell.training_passes,
        training_share_realised=(cell.train_spp / spp) if spp else 0.0,
        training_share_time=(t["training_phase"] / elapsed) if elapsed else 0.0,
        budget_error=(elapsed / exp.budget - 1.0) if timed_budget else float("nan"),
        seconds=elapsed, seconds_tracing=elapsed - t["inference"] - t["training"] - t["cache"],
        seconds_inference=t["inference"], seconds_training=t["training"], seconds_cache=t["cache"],
        seconds_training_phase=t["training_phase"],
        # by phase: the training phase's (None without training) and the guiding-only phase's
        peak_rss_training_mb=cell.memory.get("peak_rss_training_mb"), peak_rss_render_mb=peak_rss_mb(),
        guide_mb_training=cell.memory.get("guide_mb_training"), guide_mb_render=_guide_mb(guide),
        n_nonfinite_samples=cell.n_bad, records_dropped=dict(cell.dropped), kernels_compiled=cell.kernels_compiled,
        pass_log=list(cell.pass_log),
        image_groups=[[str(g.key), g.spp, w] for g, w in zip(cell.groups.values(), image_weights(guide, cell.groups, spp))],
        method_seed=mseed, effective=tracer.effective(), method_config=dict(overrides),
        # the guide's own counters (steps, skipped steps, zeroed gradients, ...), so they reach the results
        guide_summary=guide.summary(),
        method_settings={k: v for k, v in dataclasses.asdict(guide.config).items() if k != "seed"},
        seconds_warmup=cell.warmup_seconds, seconds_wall=time.perf_counter() - cell.started)
    return row, cell.conv, final


def learn_from_pass(guide, res):
    """The training step of the lifecycle, the same everywhere (runs, warm-up, benchmarks): the guide
    sees the pass's image, then learns from its records. Returns the guide's UpdateResult."""
    from methods.base import UpdateResult
    guide.observe_pass(res.image, res.spp)
    learned = guide.update(res.records)
    if not isinstance(learned, UpdateResult):
        raise TypeError(f"{guide.name}.update returned {type(learned).__name__}, not methods.base.UpdateResult")
    if res.stats.get("chunks", 1) > 1:
        # A pass too large for one wavefront leaves gigabytes of freed buffers cached (the chunks',
        # the update's); without handing them back the cache grows pass after pass (door at
        # 640x360 in 4 chunks: 0.6 -> 3.5 GB resident between passes, the next pass's peak on top).
        release_memory()
    return learned


def freeze_guide(guide):
    """The end of the training phase, the same everywhere: the guide frees what only training needs
    (``end_training``), then the process hands freed memory back (Dr.Jit's allocation cache, glibc's
    free lists, where torch's freed tensors stay), so the guiding-only phase's peak memory is its own
    and not what training left cached. Returns ``end_training``'s result."""
    result = guide.end_training()
    release_memory()
    return result


class Warmup:
    """What this process has warmed up: the scene it was for, and (method, its overrides, tracer
    settings, pass sizes) there. Kernels are cached process-wide (and on disk) and torch sets itself up
    once, so a second cell of the same configuration, another seed, finds everything compiled; its
    warm-up would only repeat work (seconds of a neural cell on a 2-core CPU). Only the latest scene is
    kept, so no scene outlives its cells (cells run scene by scene). The object that runs a sweep owns
    one; there is no process-wide state."""

    def __init__(self):
        self.scene, self.keys = None, set()

    def ensure(self, scene, tracer_cfg, method, overrides, spp_pass: int, timed_budget: bool) -> bool:
        """:func:`warm_up` unless this object already ran it for the same scene and configuration
        (the seed is not part of it: kernels do not depend on it). True when it ran."""
        if self.scene is not scene:
            self.scene, self.keys = scene, set()
        key = (method, json.dumps(overrides, sort_keys=True, default=repr), repr(tracer_cfg), int(spp_pass),
               bool(timed_budget))
        if key in self.keys:
            return False
        warm_up(scene, tracer_cfg, method, overrides, spp_pass, timed_budget)
        self.keys.add(key)
        return True


def warm_up(scene, tracer_cfg, method, overrides, spp_pass: int, timed_budget: bool) -> None:
    """Compile every kernel of the run, identically for every method, on an instance that is thrown
    away: training passes, the freeze, render passes. A time budget plans passes of every size in
    :func:`pass_sizes` (1, 2, 4, ... spp), and kernels differ by pass size (below 4 spp the film
    block is not coalesced; a 2-spp training pass compiled two wavefront kernels a 1-spp one did not),
    so every one of those sizes is warmed up, largest first. (Measured against the order a cell runs
    them in, 1, 2, 4, ... up and back down: on an empty Dr.Jit cache, PPG on door, 6 s cells, that
    order left 2-3 kernels per three cells to be compiled during their passes, first passes of
    0.7-0.8 s against 0.04 s; largest first left none.)"""
    sizes = pass_sizes(spp_pass)[::-1] if timed_budget else [spp_pass]
    _, warm = new_tracer(scene, tracer_cfg, method, overrides, method_seed(WARMUP_SEED))
    if warm.caps.trains:
        for i, size in enumerate(sizes):
            learn_from_pass(warm.guide, warm.render_pass(size, WARMUP_SEED + 2 * i, collect=True,
                                                         moments=warm.caps.image_moments))
        freeze_guide(warm.guide)
    for i, size in enumerate(sizes):
        warm.render_pass(size, WARMUP_SEED + 2 * i + 1, moments=warm.caps.image_moments)


def new_tracer(scene, tracer_cfg, method: str, overrides: dict, seed: int):
    """(seed, tracer with a fresh instance of ``method``), every source of the method's randomness
    seeded from ``seed`` first: its config's ``seed`` field and the process-wide generators."""
    import methods
    from harness.render.tracer import Tracer
    had_torch = "torch" in sys.modules
    seed_global_generators(seed)
    guide = methods.create(method, seeded_overrides(method, overrides, seed))
    if not had_torch and "torch" in sys.modules:  # the method imported torch itself: seed it, build again
        seed_global_generators(seed)
        guide = methods.create(method, seeded_overrides(method, overrides, seed))
    return seed, Tracer(scene, tracer_cfg, guide)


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


def cell_line(scene: str, label: str, seed: int, row: dict) -> str:
    """The console line of a finished cell (``row``: its flat row, or the fields it shows)."""
    flag = "" if row["status"] == "ok" else f" [{row['status']}]"
    return (f"  {scene:<14s} {label:<10s} seed {seed}: relMSE {row['relmse']:.4g}{flag}, "
            f"{row['spp']} spp, {row['seconds']:.1f} s")
