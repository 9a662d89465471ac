"""Sweeps: every (scene, method, seed) cell of an experiment run through one schedule, one timer.

**Schedule** (:func:`run_cell`, the same for every method): training passes (records collected, the
method's ``update`` called) until the training share of the budget is spent, then render passes with
the method frozen. Every pass, training ones included, enters the final image with equal weight (the
DF paper's convention), unless the guide weights its own groups of passes (``Guide.combine_images``:
the runner keeps one sum per ``image_group`` that ``update`` names, the render passes last; PPG's
``discard``/``inversevar``). With an spp budget the training share is ``round(fraction * passes)``
passes. With a time budget (:class:`TimeBudget`) a pass starts only when its cost, predicted from
the phase's measured passes, fits before ``fraction * seconds`` (training) or ``seconds``
(rendering), and passes shrink by powers of two down to 1 spp to fill what is left, so every method
ends on the budget and on the training share instead of up to one pass (for DF, 11 s) past them;
realised time, training share and every pass's spp and seconds are recorded. Methods that learn
nothing (PT) render every pass.

**Runs are independent**: every source of a method's randomness is seeded from the run's seed here
(:func:`method_seed`: the ``seed`` field of the method's config, NumPy's, torch's and Python's
global generators), never left at a default shared by all runs; the seed is stored with the cell.

**Timing**: Dr.Jit is synchronised before every clock read. Kernel compilation is excluded the same
way for every method: before the timed run, a throw-away instance of the method runs one training
pass (if it trains) and one render pass at the cell's settings (and at 1 spp under a time budget,
whose last passes may be that small), which compiles (or loads from Dr.Jit's
disk cache) every kernel the run will use; then a fresh instance is timed. Time is split into tracing,
guide inference (host guides; a guide fused into the Dr.Jit kernels is part of tracing), guide training
and cache training (``UpdateResult.cache_seconds``). Snapshot metrics are computed outside
the timed regions. Peak memory is the process's peak RSS (Linux ``VmHWM``), reset at the start of the cell and again when
training ends, so the row has the training phase's and the guiding-only phase's peaks (and the guide's
own bytes, ``Guide.memory``, at the end of each).

**Store**: ``results/<experiment>/cells/<key>.json``, one file per finished cell written atomically,
keyed by a hash of everything that affects its result; a rerun skips existing cells, so a sweep killed
at any moment resumes where it stopped. ``runs.csv`` and ``convergence.csv`` are rebuilt from the cells.
A cell file that does not parse or does not describe its own key (a disk error, a hand edit) is
reported with a warning and recomputed; the temporary files a killed process leaves behind (every
write goes to a ``.tmp-*`` file first and is renamed into place) are removed on resume. One sweep at a
time writes to a folder: a second one fails at once (an advisory lock, released even on SIGKILL).
A write that fails mid-sweep (disk full, read-only folder) stops the sweep with one error line
(:class:`WriteError`), keeping every finished cell and leaving no partial file.
"""
from __future__ import annotations

import dataclasses
import errno
import json
import os
import sys
import tempfile
import time

import numpy as np

from harness import backend, config as config_mod
from harness.backend import UserError
from harness.images import TMP_PREFIX, atomic_file  # every atomic write goes through a .tmp- file

WARMUP_SEED = 0xFFFF0000  # never a run's pass seed


# what a full disk, a read-only or revoked folder and a failing device raise on write
WRITE_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT, errno.EFBIG, errno.EIO}


class WriteError(OSError):
    """A results file could not be written (disk full, read-only folder): the CLI prints one line."""


# ---- small utilities --------------------------------------------------------------------------------
def write_atomic(path: str, text: str) -> None:
    with atomic_file(path) as tmp, open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())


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
    """Distinct, never repeating sampler seeds for the passes of a run: two passes with one seed would
    draw the same samples, so averaging them would halve the samples without halving the variance."""
    return (run_seed * 1_000_003 + pass_index) % 0xFFFF0000


def method_seed(run_seed: int) -> int:
    """The seed of a method's own randomness in run ``run_seed`` (network initialisation, record
    subsets, spatial jitter): a SplitMix64 hash, so neighbouring runs get unrelated generators and
    never the pass seeds' arithmetic progression. 31 bits: every generator API accepts it."""
    z = (int(run_seed) + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return int((z ^ (z >> 31)) & 0x7FFFFFFF)


def seeded_overrides(method: str, overrides: dict, seed: int) -> dict:
    """``overrides`` with the method's ``seed`` field (if its Config has one) set to ``seed``. The one
    place where a run's seed reaches a method: a method that takes a seed cannot be left at its
    default in every run."""
    import methods
    fields = {f.name for f in dataclasses.fields(methods.get(method).Config)}
    return {**overrides, "seed": seed} if "seed" in fields else dict(overrides)


def seed_global_generators(seed: int) -> None:
    """Seed the process-wide generators a method might use without declaring a seed (Python's
    ``random``, NumPy's legacy global, torch's default CPU/CUDA generators) from the run's seed."""
    import random
    random.seed(seed)
    np.random.seed(seed)
    if "torch" in sys.modules:  # never import torch for a PT/PPG run
        sys.modules["torch"].manual_seed(seed)


def pass_sizes(spp_per_pass: int) -> list[int]:
    """The pass sizes a time budget plans with: powers of two up to ``spp_per_pass``, and that size."""
    sizes = [s for s in (2 ** k for k in range(int(spp_per_pass).bit_length())) if s <= spp_per_pass]
    return sizes if sizes[-1] == spp_per_pass else sizes + [int(spp_per_pass)]


class TimeBudget:
    """Plans the passes of a time budget so that a cell ends on its budget, not up to a pass past it.

    Two phases, training (until ``training_fraction * seconds``) and rendering (until ``seconds``).
    A pass is started only if its predicted cost fits in what is left of the phase; it is shrunk by
    powers of two (down to 1 spp) to fill the remainder. The prediction for a pass of ``s`` spp is a
    least-squares fit ``a + b*s`` (a, b >= 0) over the phase's last passes, proportional to ``s``
    while they all had one size. The first pass of a phase, with nothing measured yet, is a 1-spp
    probe, and no pass is more than twice the largest one measured in its phase (the sizes ramp up
    1, 2, 4, ...): a guide's cost is not linear in spp (a neural guide's small passes are its fixed
    costs, its optimizer steps start once a pass has records enough for a batch), so a line through
    1- and 2-spp passes can underestimate a 16-spp pass several times over, and one such pass took a
    DF cell's training to 75 % of a 10 s budget set for 30 %. When not even a 1-spp pass fits, one
    is still run if more than half of it fits (the cell then ends at most half a 1-spp pass away from
    the target, on either side); otherwise the phase ends. Costs are wall seconds of whole passes,
    guide updates included, so the same rule holds for every method whatever its split between
    tracing and learning.
    """
    WINDOW = 4  # passes a prediction looks back at: a guide's cost drifts as it grows (PPG's trees)

    def __init__(self, seconds: float, training_fraction: float, trains: bool, spp_per_pass: int):
        self.seconds = float(seconds)
        self.training_seconds = float(training_fraction) * self.seconds if trains else 0.0
        self.sizes = pass_sizes(spp_per_pass)
        self.costs = {True: [], False: []}  # training? -> [(spp, seconds)]

    def predict(self, training: bool, spp: int) -> float | None:
        seen = self.costs[training][-self.WINDOW:]
        if not seen:
            return None
        s = np.array([c[0] for c in seen], dtype=float)
        t = np.array([c[1] for c in seen], dtype=float)
        if len(set(s)) < 2:
            return float(t.mean() / s.mean() * spp)
        b, a = np.polyfit(s, t, 1)
        if b < 0:  # noise: fall back to the mean rate
            return float(t.sum() / s.sum() * spp)
        if a < 0:
            b, a = float((s * t).sum() / (s * s).sum()), 0.0  # least squares through the origin
        return float(a + b * spp)

    def next_pass(self, elapsed: float, training: bool) -> int | None:
        """spp of the next pass of the phase (``training`` or rendering), or None: the phase is over."""
        end = self.training_seconds if training else self.seconds
        left = end - elapsed
        if left <= 0:
            return None
        if not self.costs[training]:
            return 1  # probe
        largest = max(c[0] for c in self.costs[training])
        for spp in reversed(self.sizes):
            if spp <= 2 * largest and self.predict(training, spp) <= left:
                return spp
        return 1 if self.predict(training, 1) < 2 * left else None

    def record(self, training: bool, spp: int, seconds: float) -> None:
        self.costs[training].append((int(spp), float(seconds)))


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
    from harness.tracer import TracerConfig
    tracer_cfg = TracerConfig.from_dict(exp.tracer)
    overrides = config_mod.method_overrides(spec, exp.method_defaults)
    timed_budget = exp.budget_kind == "seconds"

    warm_up_once(scene, tracer_cfg, spec.method, overrides, exp.spp_per_pass, timed_budget)

    mseed, tracer = _new_tracer(scene, tracer_cfg, spec.method, overrides, method_seed(seed))
    guide = tracer.guide
    trains = guide.needs_training
    _reset_peak_rss()
    cell = _CellTally(pending_spp=list(exp.checkpoints_spp), pending_sec=list(exp.checkpoints_seconds))
    kernels_before = kernel_cache_files()
    schedule = _Schedule(exp, timed_budget, trains)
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
    return _finish_cell(exp, ref, tracer, cell, overrides, mseed, timed_budget)


class _Schedule:
    """Which pass comes next, as the module docstring's schedule says: training passes, then render
    passes. With an spp budget a fixed count of ``spp_per_pass`` passes, the first
    ``round(fraction * passes)`` training; with a time budget, :class:`TimeBudget` sizes every pass."""

    def __init__(self, exp, timed: bool, trains: bool):
        self.exp, self.timed = exp, timed
        if timed:
            self.plan = TimeBudget(exp.budget, exp.training_fraction, trains, exp.spp_per_pass)
        else:
            self.n_passes = int(exp.budget) // exp.spp_per_pass
            self.n_train_passes = int(round(exp.training_fraction * self.n_passes)) if trains else 0

    def next_pass(self, n_pass: int, elapsed: float, still_training: bool):
        """(training?, spp) of the next pass, or None when an spp budget is spent. Under a time budget
        a render pass comes back as (False, None): its size is planned by :meth:`render_pass_spp`."""
        if self.timed:
            spp = self.plan.next_pass(elapsed, True) if still_training else None
            return spp is not None, spp
        if n_pass >= self.n_passes:
            return None
        return n_pass < self.n_train_passes, self.exp.spp_per_pass

    def render_pass_spp(self, elapsed: float) -> int | None:
        """spp of the next render pass under a time budget, or None: the budget is spent."""
        return self.plan.next_pass(elapsed, False)

    def record(self, training: bool, spp: int, seconds: float) -> None:
        """A finished pass's cost, from which a time budget predicts the next ones."""
        if self.timed:
            self.plan.record(training, spp, seconds)


@dataclasses.dataclass
class _CellTally:
    """What a cell has done so far: its clock and time split, passes, samples and image sums."""
    pending_spp: list                       # convergence checkpoints not reached yet
    pending_sec: list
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
    cell.memory["peak_rss_training_mb"] = _peak_rss_mb()
    cell.memory["guide_mb_training"] = _guide_mb(guide)
    _reset_peak_rss()


def kernel_cache_dir() -> str | None:
    """Dr.Jit's on-disk kernel cache (``DRJIT_CACHE_DIR``, else ``~/.drjit``), None if it has none."""
    path = os.environ.get("DRJIT_CACHE_DIR") or (os.path.join(os.environ["HOME"], ".drjit")
                                                  if os.environ.get("HOME") else None)
    return path if path and os.path.isdir(path) else None


def kernel_cache_files() -> set | None:
    """Names of the kernels in Dr.Jit's disk cache (None without one). Dr.Jit writes a kernel there
    when it compiles one, and only then (in-memory hits and loads from disk write nothing), so what
    is new between two calls is what was compiled in between. Listing takes ~4 ms (9,350 kernels
    here) and runs outside the clock: no Dr.Jit instrumentation inside the timed passes."""
    path = kernel_cache_dir()
    if path is None:
        return None
    try:
        return set(os.listdir(path))
    except OSError:
        return None


def kernels_compiled_since(before: set | None) -> int | None:
    """How many kernels were compiled since ``before`` (:func:`kernel_cache_files`); None if unknown.
    A kernel compiled during a cell's passes is time the method did not spend guiding (two of them
    made a PPG cell's 0.04 s first pass take 0.7-0.8 s on this 2-core CPU), which the warm-up exists
    to keep out; the runs table keeps the count so a table can say where it failed. The window is
    the cell's first pass to its last, so the snapshots between passes (outside the clock, NumPy)
    are in it too. (Another process sharing the cache at the same time would add its kernels: one
    sweep per cache directory.)"""
    after = kernel_cache_files()
    if before is None or after is None:
        return None
    return len(after - before)


def _max_or_none(*values):
    known = [v for v in values if v is not None]
    return max(known) if known else None


def _guide_mb(guide) -> float:
    return float(sum(v for v in guide.memory().values() if isinstance(v, (int, float)))) / 2**20


def _run_pass(tracer, guide, cell: _CellTally, training: bool, pass_spp: int, run_seed: int):
    """One pass on the clock: the render (records collected if ``training``) and, if training, the
    guide's update, with the guide inference, training and cache time split off.
    Returns (PassResult, UpdateResult or None, the pass's seconds)."""
    t = cell.times
    with cell.clock:
        start = cell.clock.elapsed
        res = tracer.render_pass(pass_spp, pass_seed(run_seed, cell.passes), collect=training,
                                 moments=guide.image_moments)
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
    m["flip"] = hdr_flip(final, ref)[0]  # the final image only: about 1 s at 192x108 on this CPU
    tracing = elapsed - t["inference"] - t["training"] - t["cache"]
    peak_train, peak_render = cell.memory.get("peak_rss_training_mb"), _peak_rss_mb()
    row = {**m, "spp": spp, "passes": cell.passes, "training_passes": cell.training_passes,
           "training_share_realised": (cell.train_spp / spp) if spp else 0.0,
           "training_share_time": (t["training_phase"] / elapsed) if elapsed else 0.0,
           "budget_error": (elapsed / exp.budget - 1.0) if timed_budget else float("nan"),
           "seconds": elapsed, "seconds_tracing": tracing, "seconds_inference": t["inference"],
           "seconds_training": t["training"], "seconds_cache": t["cache"],
           "seconds_training_phase": t["training_phase"], "peak_rss_mb": _max_or_none(peak_train, peak_render),
           # by phase: the training phase's (None without training) and the guiding-only phase's
           "peak_rss_training_mb": peak_train, "peak_rss_render_mb": peak_render,
           "guide_mb_training": cell.memory.get("guide_mb_training"), "guide_mb_render": _guide_mb(guide),
           "n_nonfinite_samples": cell.n_bad, "records_dropped": json.dumps(cell.dropped), "method_seed": mseed,
           "kernels_compiled": cell.kernels_compiled, "pass_log": json.dumps(cell.pass_log),
           "image_groups": json.dumps([[str(g.key), g.spp, w] for g, w in zip(cell.groups.values(),
                                                                          image_weights(guide, cell.groups, spp))]),
           "effective": json.dumps(tracer.effective(), sort_keys=True),
           "method_config": json.dumps(overrides, sort_keys=True),
           # the guide's own counters (steps, skipped steps, zeroed gradients, ...), so they reach the results
           "guide_summary": json.dumps(guide.summary(), sort_keys=True, default=_json_number)}
    return row, cell.conv, final


def _json_number(x):
    """Counters a guide reports as NumPy or torch scalars."""
    return x.item() if hasattr(x, "item") else str(x)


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


def release_memory() -> None:
    """Hand freed memory back to the system: Python's cycles, Dr.Jit's allocation cache, glibc's free
    lists. Harness housekeeping, so a cell runs it outside its budget clock (``gc.collect`` alone can
    take a tenth of a second in a large process)."""
    import gc

    import drjit as dr
    gc.collect()
    dr.flush_malloc_cache()
    _malloc_trim()


def _malloc_trim() -> None:
    import ctypes
    import ctypes.util
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        if libc is not None and hasattr(libc, "malloc_trim"):
            libc.malloc_trim(0)
    except OSError:       # not glibc: nothing to trim
        pass


#: what this process has warmed up: the scene it was for, and (method, its overrides, tracer settings,
#: pass sizes) there. Kernels are cached process-wide (and on disk) and torch sets itself up once,
#: so a second cell of the same configuration, another seed, finds everything compiled; its warm-up
#: would only repeat work (13-16 s of a neural cell on the 2-core CPU). Only the latest scene is
#: kept, so no scene outlives its cells (cells run scene by scene).
_WARMED = {"scene": None, "keys": set()}


def warm_up_once(scene, tracer_cfg, method, overrides, spp_pass: int, timed_budget: bool) -> bool:
    """:func:`_warm_up` unless this process already ran it for the same scene and configuration
    (the seed is not part of it: kernels do not depend on it). True when it ran."""
    if _WARMED["scene"] is not scene:
        _WARMED["scene"], _WARMED["keys"] = scene, set()
    key = (method, json.dumps(overrides, sort_keys=True, default=repr), repr(tracer_cfg), int(spp_pass),
           bool(timed_budget))
    if key in _WARMED["keys"]:
        return False
    _warm_up(scene, tracer_cfg, method, overrides, spp_pass, timed_budget)
    _WARMED["keys"].add(key)
    return True


def _warm_up(scene, tracer_cfg, method, overrides, spp_pass: int, timed_budget: bool) -> None:
    """Compile every kernel of the run, identically for every method, on an instance that is thrown
    away: training passes, the freeze, render passes. A time budget plans passes of every size in
    :func:`pass_sizes` (1, 2, 4, ... spp), and kernels differ by pass size (below 4 spp the film
    block is not coalesced; a 2-spp training pass compiled two wavefront kernels a 1-spp one did not),
    so every one of those sizes is warmed up, largest first. (Measured against the order a cell runs
    them in, 1, 2, 4, ... up and back down: on an empty Dr.Jit cache, PPG on door, 6 s cells, that
    order left 2-3 kernels per three cells to be compiled during their passes, first passes of
    0.7-0.8 s against 0.04 s; largest first left none.)"""
    sizes = pass_sizes(spp_pass)[::-1] if timed_budget else [spp_pass]
    _, warm = _new_tracer(scene, tracer_cfg, method, overrides, method_seed(WARMUP_SEED))
    if warm.guide.needs_training:
        for i, size in enumerate(sizes):
            learn_from_pass(warm.guide, warm.render_pass(size, WARMUP_SEED + 2 * i, collect=True,
                                                         moments=warm.guide.image_moments))
        freeze_guide(warm.guide)
    for i, size in enumerate(sizes):
        warm.render_pass(size, WARMUP_SEED + 2 * i + 1, moments=warm.guide.image_moments)


def _new_tracer(scene, tracer_cfg, method: str, overrides: dict, seed: int):
    """(seed, tracer with a fresh instance of ``method``), every source of the method's randomness
    seeded from ``seed`` first: its config's ``seed`` field and the process-wide generators."""
    import methods
    from harness.tracer import Tracer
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
            try:
                image, _ = read_exr(given)
            except Exception as exc:  # noqa: BLE001 - OpenEXR raises RuntimeError for any unreadable file
                raise UserError(f"reference {given} cannot be read as an EXR image: {str(exc).splitlines()[0]}") from None
            bad = int(np.count_nonzero(~np.isfinite(image)))
            if bad:
                raise UserError(f"reference {given} has {bad} non-finite values (NaN/Inf): relMSE against it is undefined")
            if image.shape[:2] != (h, w):
                raise UserError(f"reference {given} is {image.shape[1]}x{image.shape[0]}, scene '{desc['name']}' "
                                f"renders {w}x{h}")
        loaded.append((spec, scene, desc, given))
    return loaded


def read_cell(path: str, key: str | None = None) -> tuple[dict | None, str]:
    """(the cell, "") or (None, why it is unusable): a cell file must parse as JSON and hold a row for
    its own key with a relMSE and a convergence list."""
    try:
        with open(path) as fh:
            cell = json.load(fh)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"unreadable ({type(exc).__name__}: {str(exc)[:80]})"
    if not isinstance(cell, dict) or not isinstance(cell.get("row"), dict) or not isinstance(cell.get("convergence"), list):
        return None, "not a cell (no row or convergence)"
    row = cell["row"]
    if key is not None and row.get("cell") != key:
        return None, f"holds cell {row.get('cell')!r}, not {key}"
    if not isinstance(row.get("relmse"), (int, float)) or "status" not in row:
        return None, "its row has no relmse or status"
    return cell, ""


def remove_partial_files(out: str) -> int:
    """Delete the ``.tmp-*`` files an interrupted process left in the experiment folder; their count."""
    n = 0
    for folder, _, files in os.walk(out):
        for name in files:
            if name.startswith(TMP_PREFIX):
                os.unlink(os.path.join(folder, name))
                n += 1
    return n


class _SweepLock:
    """An exclusive advisory lock on ``<out>/.lock`` for the sweep's lifetime (the kernel drops it when
    the process dies, so a killed sweep never blocks its resume)."""

    def __init__(self, out: str):
        self.path = os.path.join(out, ".lock")
        self.fh = None

    def __enter__(self):
        import fcntl
        open(self.path, "a").close()  # held open read-only: a file open for writing would keep the
        self.fh = open(self.path)       # folder's file system from being remounted, and flock needs no write
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.fh.close()
            raise UserError(f"another sweep is writing to {os.path.dirname(self.path)}; wait for it or use --out") from None
        return self

    def __exit__(self, *exc):
        self.fh.close()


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
    with _SweepLock(out):
        return _sweep(exp, out, quiet, loaded)


def _sweep(exp, out: str, quiet: bool, loaded) -> str:
    from tqdm import tqdm

    from harness.tracer import TracerConfig
    partial = remove_partial_files(out)
    if partial:
        print(f"warning: removed {partial} partial file(s) left by an interrupted run in {out}", file=sys.stderr)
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
    todo = [c for c in cells if not _cell_done(out, c[-1])]
    if not quiet:
        print(f"{exp.name}: {len(cells)} cells, {len(cells) - len(todo)} done, {len(todo)} to run -> {out}", flush=True)
    if exp.executor.get("type") == "ray":
        from harness import cluster
        failed = cluster.run_cells(exp, out, todo, max_depth, quiet)
        collect_tables(out, [c[-1] for c in cells])
        if failed:
            raise CellsFailed(failed)
        return out
    refs = {}
    bar = tqdm(total=len(todo), desc=exp.name, unit="cell", disable=quiet, leave=False, file=sys.stderr)
    for spec, scene, desc, given, m, run, seed, key in todo:
        if desc["name"] not in refs:
            refs[desc["name"]] = reference_for(exp, spec, scene, desc, given, max_depth, quiet)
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
        store_cell(out, exp, desc, m, run, seed, key, row, conv, image, ref_meta, prov)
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


def reference_for(exp, spec, scene, desc, given, max_depth: int, quiet: bool = True):
    """(image, metadata) of a scene's reference: the given EXR, or the cached/rendered native one."""
    from harness import reference
    from harness.images import read_exr
    if given:
        return read_exr(given)[0], {"spp": None, "path": given}
    image, meta, _ = reference.get_reference(spec, max_depth=max_depth, spp=exp.reference_spp, scene=scene,
                                             desc=desc, progress=not quiet)
    return image, meta


def node_name() -> str:
    import socket
    return socket.gethostname()


def store_cell(out, exp, desc, m, run, seed, key, row, conv, image, ref_meta, prov, node: str | None = None) -> None:
    """Complete a cell's row with its provenance and write its image, snapshots and (last: the commit
    point of the cell) its JSON file, each atomically."""
    from harness.images import write_exr
    row.update(experiment=exp.name, scene=desc["name"], method=m.label, method_name=m.method, run=run,
               seed=seed, budget_kind=exp.budget_kind, budget=exp.budget, training_fraction=exp.training_fraction,
               ref_spp=ref_meta.get("spp"), ref_floor=ref_meta.get("floor_relmse", float("nan")),
               cell=key, commit=prov["git"]["commit"], dirty=prov["git"]["dirty"],
               variant=prov["variant"], device=prov["device"], mitsuba=prov["mitsuba"], drjit=prov["drjit"],
               python=prov["python"], node=node or node_name(), executor=exp.executor.get("type", "local"),
               date=time.strftime("%Y-%m-%dT%H:%M:%S"))
    write_exr(os.path.join(out, "images", f"{desc['name']}_{m.label}_seed{seed}.exr"), image,
              {"cell": key, "scene": desc["name"], "method": m.label, "seed": seed, "spp": row["spp"]})
    for c in conv:
        snapshot = c.pop("image", None)
        if snapshot is not None:
            write_exr(os.path.join(out, "images", "snapshots", f"{desc['name']}_{m.label}_seed{seed}_spp{c['spp']}.exr"),
                      snapshot, {"cell": key, "spp": c["spp"], "seconds": c["seconds"]})
    write_atomic(os.path.join(out, "cells", f"{key}.json"), json.dumps({"row": row, "convergence": conv}))


def cell_line(scene: str, label: str, seed: int, row: dict) -> str:
    flag = "" if row["status"] == "ok" else f" [{row['status']}]"
    return (f"  {scene:<14s} {label:<10s} seed {seed}: relMSE {row['relmse']:.4g}{flag}, "
            f"{row['spp']} spp, {row['seconds']:.1f} s")


def _cell_done(out: str, key: str) -> bool:
    path = os.path.join(out, "cells", f"{key}.json")
    if not os.path.exists(path):
        return False
    cell, why = read_cell(path, key)
    if cell is None:
        print(f"warning: cell file {path} is {why}; recomputing it", file=sys.stderr)
    return cell is not None


def collect_tables(out: str, keys: list[str] | None = None) -> tuple:
    """Rebuild runs.csv and convergence.csv from the cell files (only ``keys`` if given); a corrupt
    cell file is left out with a warning (a rerun of the sweep recomputes it)."""
    import pandas as pd
    folder = os.path.join(out, "cells")
    names = [f"{k}.json" for k in keys] if keys is not None else sorted(
        f for f in os.listdir(folder) if f.endswith(".json") and not f.startswith(TMP_PREFIX))
    rows, conv = [], []
    for name in names:
        path = os.path.join(folder, name)
        if not os.path.exists(path):
            continue
        cell, why = read_cell(path, name[:-len(".json")] if keys is not None else None)
        if cell is None:
            print(f"warning: cell file {path} is {why}; left out of the tables (rerun the sweep to recompute it)",
                  file=sys.stderr)
            continue
        rows.append(cell["row"])
        for c in cell["convergence"]:
            conv.append({"scene": cell["row"]["scene"], "method": cell["row"]["method"], "seed": cell["row"]["seed"],
                         "cell": cell["row"]["cell"], **c})
    runs, convergence = pd.DataFrame(rows), pd.DataFrame(conv)
    write_atomic(os.path.join(out, "runs.csv"), runs.to_csv(index=False))
    write_atomic(os.path.join(out, "convergence.csv"), convergence.to_csv(index=False))
    return runs, convergence
