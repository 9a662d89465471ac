"""Honest cells: independent runs (a method's randomness comes from its run's seed), exact time
budgets (realised time and training share on target), lost samples counted in the row."""
from __future__ import annotations

import json

import numpy as np
import pytest

from harness.experiment import cell, resources, seeds, sweep
from harness.experiment.budget import TimeBudget
from harness.experiment import config
from harness.errors import UserError

from helpers.configs import BASE  # noqa: E402


@pytest.fixture(scope="module")
def box(scenes):
    from harness.render import backend
    backend.init(None)
    from harness.experiment.reference import render_native
    scene = scenes("cornell-box", 16, 16)
    return scene, render_native(scene, 7, 64, progress=False)


# ---- 1. independent runs ----------------------------------------------------------------------------
def test_method_seed_is_a_hash_of_the_run_seed():
    drawn = [seeds.method_seed(s) for s in range(100)]
    assert len(set(drawn)) == 100 and all(0 <= s < 2 ** 31 for s in drawn)
    assert seeds.method_seed(7) == seeds.method_seed(7)
    assert seeds.method_seed(seeds.WARMUP_SEED) not in drawn


def test_two_seeds_give_different_df_weights_and_ppg_jitter(box):
    scene, _ = box
    from harness.render.tracer import TracerConfig
    cfg = TracerConfig()

    def df_weights(seed):
        _, tracer = cell.new_tracer(scene, cfg, "df-l", {}, seeds.method_seed(seed))
        return np.concatenate([p.detach().numpy().ravel() for p in tracer.guide.trainer.net.parameters()])

    a, b, a2 = df_weights(0), df_weights(1), df_weights(0)
    assert a.shape == b.shape and not np.allclose(a, b) and np.array_equal(a, a2)

    def ppg_jitter(seed):
        s, tracer = cell.new_tracer(scene, cfg, "ppg", {}, seeds.method_seed(seed))
        assert tracer.guide.config.seed == s
        return tracer.guide._rng.random(8)

    assert not np.allclose(ppg_jitter(0), ppg_jitter(1)) and np.array_equal(ppg_jitter(2), ppg_jitter(2))


def test_same_seed_reproduces_a_cell_and_the_seed_is_stored(tmp_path, box, make_experiment):
    scene, ref = box
    exp = make_experiment(BASE.replace("budget: {spp: 16}", "budget: {spp: 32}"))
    spec = config.MethodSpec("ppg", "ppg", {})
    row0, _, img0 = cell.run_cell(exp, scene, ref, spec, seed=5)
    row1, _, img1 = cell.run_cell(exp, scene, ref, spec, seed=5)
    row2, _, img2 = cell.run_cell(exp, scene, ref, spec, seed=6)
    # the film's atomic adds are not order-deterministic: equal to float tolerance, not bitwise
    assert np.allclose(img0, img1, rtol=1e-5, atol=1e-7)
    assert not np.allclose(img0, img2, rtol=1e-3, atol=1e-5)
    assert row0.method_seed == row1.method_seed == seeds.method_seed(5) != row2.method_seed
    assert row0.method_config == {}  # the user's overrides, the seed beside them


def test_cell_key_changes_with_the_seed(tmp_path, make_experiment):
    exp = make_experiment(BASE)
    spec = exp.methods[0]
    keys = {config.cell_key(exp, "k", spec, s, {}) for s in (0, 1, 2)}
    assert len(keys) == 3


def test_cell_key_changes_with_a_methods_default(monkeypatch, make_experiment):
    """The key holds the method's whole config, defaults resolved: a changed default is a new cell, not
    the stored one reused."""
    import methods
    from methods.ppg import PPG
    exp = make_experiment(BASE.replace("methods: [pt]", "methods: [pt, ppg]"))

    def keys():
        return [c[-1] for c in sweep.sweep_cells(exp, [("cornell-box", None, {"key": "k"}, None)])]
    before = keys()
    monkeypatch.setitem(methods.REGISTRY, "ppg", methods.Entry("methods.ppg:PPG", {"rho": PPG.Config.rho * 2}))
    after = keys()
    assert before[0] == after[0] and before[1] != after[1]   # PT's cell kept, PPG's a new one


@pytest.mark.parametrize("where", ["methods: [{method: ppg, config: {seed: 3}}]\n", "method_defaults: {seed: 3}\n"])
def test_a_config_may_not_fix_a_methods_seed(tmp_path, where, make_experiment):
    with pytest.raises(UserError, match="seed"):
        make_experiment(BASE + where)


# ---- 2. exact time budgets ---------------------------------------------------------------------------
def _simulate(plan, train_cost, render_cost, trains=True):
    """Run the planner against passes of known cost (seconds as a function of spp)."""
    elapsed, log = 0.0, []
    training = trains
    while True:
        spp = plan.next_pass(elapsed, True) if training else None
        if spp is None:
            training = False
            spp = plan.next_pass(elapsed, False)
            if spp is None:
                return elapsed, log
        dt = (train_cost if training else render_cost)(spp)
        plan.record(training, spp, dt)
        elapsed += dt
        log.append((training, spp, dt))


@pytest.mark.parametrize("train,render", [
    (lambda s: 0.7 * s, lambda s: 0.1 * s),           # a neural method: 11 s per 16-spp training pass
    (lambda s: 0.05 + 0.02 * s, lambda s: 0.01 + 0.004 * s),  # PT-like, with a fixed cost per pass
    (lambda s: 3.0 + 0.1 * s, lambda s: 1.0 + 0.05 * s),      # fixed cost dominating
])
def test_time_budget_plan_ends_on_the_budget(train, render):
    budget, fraction = 60.0, 0.3
    plan = TimeBudget(budget, fraction, trains=True, spp_per_pass=16)
    elapsed, log = _simulate(plan, train, render)
    one_spp = max(render(1), train(1))
    assert abs(elapsed - budget) <= max(0.02 * budget, 0.5 * render(1) + 1e-9), (elapsed, log)
    share = sum(dt for t, _, dt in log if t) / elapsed
    assert abs(share - fraction) <= max(0.05, 0.5 * one_spp / budget), (share, log)
    assert {s for _, s, _ in log} <= {1, 2, 4, 8, 16}
    # the old rule (start whenever elapsed < target) overshoots by up to a whole pass: 11 s here
    assert max(s for _, s, _ in log) == 16


def test_time_budget_never_extrapolates_past_twice_the_largest_pass():
    """A neural guide's training pass costs its fixed part until a pass holds enough records for
    optimizer steps, then grows steeply: the costs of one DF-L-NC cell at 10 s (the former ``make reproduce`` budget,
    30 % training) were 0.79 s at 1 spp, 0.81 s at 2 and 5.79 s at 16. A line through the first two
    predicted ~1.1 s for 16 spp, which took the training share to 75 %. The sizes now ramp 1, 2, 4, ...
    so each prediction is at most one doubling past what was measured."""
    def train(s):
        return 0.77 + 0.02 * s + 0.33 * max(s - 2, 0)   # 0.79 s at 1 spp, 0.81 at 2, 5.71 at 16

    budget, fraction = 10.0, 0.3
    plan = TimeBudget(budget, fraction, trains=True, spp_per_pass=16)
    elapsed, log = _simulate(plan, train, lambda s: 0.05 * s)
    trained = [(s, dt) for t, s, dt in log if t]
    sizes = [s for s, _ in trained]
    assert sizes[:2] == [1, 2] and all(b <= 2 * max(sizes[:i + 1]) for i, b in enumerate(sizes[1:])), trained
    share = sum(dt for _, dt in trained) / elapsed
    # a pass may still overrun the phase by what one doubling underestimates (here the 4-spp pass)
    assert share <= fraction + 0.1, (share, log)
    assert abs(elapsed - budget) <= 0.2, (elapsed, log)
    # what the cap prevents: after the 1- and 2-spp passes the line says 16 spp fits what is left
    probe = TimeBudget(budget, fraction, trains=True, spp_per_pass=16)
    probe.record(True, 1, train(1))
    probe.record(True, 2, train(2))
    left = fraction * budget - train(1) - train(2)
    assert probe.predict(True, 16) <= left < train(16)
    assert probe.next_pass(train(1) + train(2), True) == 4


def test_time_budget_without_training_and_with_odd_pass_size():
    plan = TimeBudget(10.0, 0.3, trains=False, spp_per_pass=12)
    assert plan.sizes == [1, 2, 4, 8, 12]
    elapsed, log = _simulate(plan, None, lambda s: 0.05 * s, trains=False)
    assert abs(elapsed - 10.0) <= 0.2 and not any(t for t, _, _ in log)


@pytest.mark.parametrize("query_s,train_s,budget", [(0.0, 0.0, 3.0), (2e-5, 0.02, 3.0)], ids=["fast", "slow"])
def test_cells_meet_their_time_budget_and_training_share(tmp_path, box, query_s, train_s, budget, make_experiment):
    scene, ref = box
    exp = make_experiment(BASE.replace("budget: {spp: 16}", f"budget: {{seconds: {budget}}}")
               .replace("spp_per_pass: 4", "spp_per_pass: 16"))
    spec = config.MethodSpec("slow", "helpers.guides:SlowGuide", {"seconds_per_query": query_s, "seconds_per_train_spp": train_s})
    # the criterion of the planner tests above, plus 50 ms for a scheduler hiccup on a shared 2-core VM.
    # A wall-clock run can still be stretched past that by the machine (seen once in a full suite run:
    # 3.46 s for 3 s, the cell passing alone), so a miss is retried once, on another seed; the
    # planner's own logic is tested deterministically above, this test checks it against a real clock.
    misses = []
    for seed in (2, 3):
        row, conv, image = cell.run_cell(exp, scene, ref, spec, seed=seed)
        log = row.pass_log
        one_spp = max([dt for t, s, dt in log if s == 1] or [0.0])
        if abs(row.seconds - budget) <= max(0.02 * budget, one_spp) + 0.05:
            break
        misses.append((row.seconds, log))
    assert len(misses) < 2, misses
    assert abs(row.training_share_time - 0.3) <= 0.05 + 0.05 / budget, (row.training_share_time, log)
    assert row.budget_error == pytest.approx(row.seconds / budget - 1)
    assert sum(s for _, s, _ in log) == row.spp and row.training_passes == sum(t for t, _, _ in log)
    assert log[0][:2] == [1, 1]  # the training phase starts with a 1-spp probe
    assert np.all(np.isfinite(image))
    # default snapshots: 10 log-spaced times; a checkpoint is taken at the end of the pass that
    # crosses it, so a pass that crosses several (the first one often does) gives one row for them
    # all: how many rows depends on pass times, every checkpoint within the run has its row
    times = [r["seconds"] for r in conv]
    assert len(exp.checkpoints_seconds) == 10 and len(conv) >= 4 and times == sorted(times)
    assert all(any(c <= t for t in times) for c in exp.checkpoints_seconds if c <= row.seconds)


def _kernels(fn):
    """(fn(), the kernels Dr.Jit launched while it ran: {normalised code: history entry}, and how
    many of them hit neither the in-memory nor the on-disk cache). The code is normalised by its
    name and by load alignments: Dr.Jit specialises a kernel on whether its inputs' buffers are
    aligned (a few variants of one kernel, cached on disk after their first sight), which depends on
    where NumPy or the allocator put them, not on the program."""
    import re
    import drjit as dr
    dr.kernel_history()                      # drop what was recorded before
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        out = fn()
    finally:
        history = dr.kernel_history()
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    launches = [h for h in history if h.get("type") == dr.KernelType.JIT]
    code = {re.sub(r"align \d+", "align _", re.sub(r"@drjit_[0-9a-f]+", "@drjit_", h["ir"].getvalue())): h
            for h in launches}
    return out, code, sum(1 for h in launches if not (h.get("cache_hit") or h.get("cache_disk")))


def _compiled_kernels(fn):
    out, _, compiled = _kernels(fn)
    return out, compiled


def test_a_second_seed_reuses_the_warm_up_and_no_cell_needs_a_new_kernel(tmp_path, box, monkeypatch, make_experiment):
    """The warm-up runs once per (scene, method, config) in a process and compiles every kernel the
    timed cells run: two cells of other seeds launch no kernel the warm-up did not. (Before record
    offsets and host copies took widths as parameters, every pass compiled kernels for its record
    count.) An spp budget, so the pass plan does not depend on the clock: under a time budget a
    kernel outside the warm-up was seen once in about fifteen runs, not identified."""
    scene, ref = box
    exp = make_experiment(BASE.replace("budget: {spp: 16}", "budget: {spp: 64}"))
    spec = config.MethodSpec("ppg", "ppg", {})
    ran = []
    real = cell.warm_up
    monkeypatch.setattr(cell, "warm_up", lambda *a, **k: (ran.append(1), real(*a, **k))[1])
    warmup = cell.Warmup()
    _, warm, _ = _kernels(lambda: warmup.ensure(scene, *_cell_warm_up_args(exp, spec)))
    for seed in (1, 2):
        (row, _, image), history, _ = _kernels(lambda: cell.run_cell(exp, scene, ref, spec, seed=seed, warmup=warmup))
        # size <= 2 is left out: Dr.Jit compiles a one-element array as a scalar, and a bounce whose
        # pass kept exactly one record gathers it in such a kernel (guide batches are padded to two
        # lanes; a record cannot be duplicated), which may happen in any pass
        new = [(h["size"], h["operation_count"]) for k, h in history.items() if k not in warm and h["size"] > 2]
        assert not new, (seed, new, row.pass_log)
        assert row.status == "ok" and np.all(np.isfinite(image))
    assert len(ran) == 1
    other = config.MethodSpec("ppg-nearest", "ppg", {"spatial_filter": "nearest"})   # another config warms up
    cell.run_cell(exp, scene, ref, other, seed=1, warmup=warmup)
    assert len(ran) == 2


def test_kernels_compiled_inside_a_cell_are_counted_as_dr_jit_records_them(tmp_path, box, monkeypatch, make_experiment):
    """``kernels_compiled`` in a cell's row is what Dr.Jit compiled during its passes (kernels new in
    its disk cache): 0 for a warmed-up PT cell, and for a cell whose every pass also evaluates a
    kernel never seen before (a fresh literal), one more per pass, as Dr.Jit's own kernel history
    counts them."""
    import drjit as dr
    import mitsuba as mi
    assert resources.kernel_cache_dir() is not None   # the test process has Dr.Jit's disk cache
    scene, ref = box
    exp = make_experiment(BASE)
    spec = config.MethodSpec("pt", "pt", {})
    warmup = cell.Warmup()
    warmup.ensure(scene, *_cell_warm_up_args(exp, spec))
    row, _, _ = cell.run_cell(exp, scene, ref, spec, seed=1, warmup=warmup)
    assert row.kernels_compiled == 0
    rng = np.random.default_rng()
    real = cell.new_tracer

    def new_tracer(*args):
        seed, tracer = real(*args)
        render_pass = tracer.render_pass

        def with_a_new_kernel(*a, **k):
            x = mi.Float(dr.arange(mi.UInt32, 1000)) * float(rng.random() + 1.0)  # a literal: a new kernel
            dr.eval(x)
            return render_pass(*a, **k)
        tracer.render_pass = with_a_new_kernel
        return seed, tracer
    monkeypatch.setattr(cell, "new_tracer", new_tracer)
    (row, _, _), _, compiled = _kernels(lambda: cell.run_cell(exp, scene, ref, spec, seed=2, warmup=warmup))
    assert row.passes == 4 and row.kernels_compiled == compiled == 4


def test_kernel_cache_counts_only_new_names(tmp_path, monkeypatch):
    monkeypatch.setenv("DRJIT_CACHE_DIR", str(tmp_path))
    (tmp_path / "a.llvm.v6.bin").write_bytes(b"")
    before = resources.kernel_cache_files()
    assert before == {"a.llvm.v6.bin"} and resources.kernels_compiled_since(before) == 0
    (tmp_path / "a.llvm.v6.bin").unlink()          # evicted by Dr.Jit's size limit: not a compile
    for name in ("b.llvm.v6.bin", "c.llvm.v6.bin"):
        (tmp_path / name).write_bytes(b"")
    assert resources.kernels_compiled_since(before) == 2 and resources.kernels_compiled_since(None) is None
    monkeypatch.setenv("DRJIT_CACHE_DIR", str(tmp_path / "missing"))
    assert resources.kernel_cache_files() is None and resources.kernels_compiled_since(before) is None


def test_host_copies_and_record_merges_compile_no_kernel_per_width(box):
    """Copies of nested Dr.Jit arrays to NumPy/torch and the concatenation of record chunks take the
    width as a kernel parameter: after one width, another width compiles nothing. (A nested array
    converted whole, or an offset written as a literal, compiled a kernel per record count: 21-34
    per second-seed cell of PPG, DF-L, NIS in the test above's setting.)"""
    import drjit as dr
    import mitsuba as mi
    import torch
    from harness.render.records import _concat
    from methods.base import host_columns, torch_columns

    def convert(n, seed):
        # inputs made in Dr.Jit from the lane index, every constant opaque (arrays copied from NumPy may
        # be unaligned, and Dr.Jit specialises a kernel on its inputs' alignment: a few variants)
        x = mi.Float(dr.arange(mi.UInt32, n)) * dr.opaque(mi.Float, 1e-3) + dr.opaque(mi.Float, seed)
        v = mi.Vector3f(x, x * x, dr.sqrt(x))         # unevaluated, as a record field may be
        a, t = host_columns(v), torch_columns(v)
        c = _concat([x, mi.Float(dr.arange(mi.UInt32, n + 1)) * dr.opaque(mi.Float, seed)])
        return a, t, np.asarray(c), v

    # widths never seen before (so Dr.Jit's disk cache cannot hide a kernel compiled per width)
    n = int(np.random.default_rng().integers(10_000, 1_000_000))
    convert(n, 0.5)
    (a, t, c, v), compiled = _compiled_kernels(lambda: convert(n + 17, 1.5))
    assert compiled == 0
    ref = np.stack([np.asarray(v.x), np.asarray(v.y), np.asarray(v.z)], axis=1)
    assert a.shape == (n + 17, 3) and np.array_equal(a, ref) and torch.equal(t, torch.as_tensor(ref))
    assert c.shape == (2 * (n + 17) + 1,)


def test_a_cell_does_not_depend_on_whether_its_warm_up_ran(tmp_path, box, make_experiment):
    """Skipping the warm-up changes no number of the cell: the same seed gives the same image."""
    scene, ref = box
    exp = make_experiment(BASE)
    spec = config.MethodSpec("ppg", "ppg", {})
    warmup = cell.Warmup()
    assert warmup.ensure(scene, *_cell_warm_up_args(exp, spec))
    _, _, first = cell.run_cell(exp, scene, ref, spec, seed=4, warmup=warmup)   # warm-up already done: skipped
    _, _, second = cell.run_cell(exp, scene, ref, spec, seed=4)     # no Warmup given: the cell warms up first
    assert np.allclose(first, second, rtol=1e-5, atol=1e-7)


def _cell_warm_up_args(exp, spec):
    from harness.render.tracer import TracerConfig
    return (TracerConfig.from_dict(exp.tracer), spec.method, config.method_overrides(spec, exp.method_defaults),
            exp.spp_per_pass, exp.budget_kind == "seconds")


# ---- 3. lost samples are counted -------------------------------------------------------------------------
def test_nan_injecting_guide_loses_a_known_share_of_samples(tmp_path, box, make_experiment):
    scene, ref = box
    exp = make_experiment(BASE)
    n = 8  # every 8th lane gets a NaN guide pdf at every guided vertex
    spec = config.MethodSpec("nan", "helpers.guides:LobeGuide", {"nan_every": n})
    row, _, image = cell.run_cell(exp, scene, ref, spec, seed=1)
    samples = 16 * 16 * 16
    # at least the first vertex of (nearly) every bad lane counts; at most one count per bounce
    assert 0.9 * samples / n <= row.n_nonfinite_samples <= 6 * samples / n
    assert np.all(np.isfinite(image)) and row.status == "ok"


def test_lost_samples_reach_the_table_and_the_ranking(tmp_path, make_experiment):
    """End to end: a guide that poisons every 8th lane's pdf loses samples; the sweep's table and
    ranking mark its column and give the count, PT's stays unmarked."""
    from harness.report.write import write_report
    exp = make_experiment(BASE.replace("methods: [pt]", "methods: [pt, {method: 'helpers.guides:LobeGuide', label: poisoned, "
                                      "config: {nan_every: 8}}]").replace("runs: 1", "runs: 2"))
    out = sweep.run_experiment(exp, str(tmp_path / "res"), quiet=True)
    import pandas as pd
    runs = pd.read_csv(f"{out}/runs.csv")
    lost = int(runs[runs.method == "poisoned"].n_nonfinite_samples.sum())
    assert lost > 0 and int(runs[runs.method == "pt"].n_nonfinite_samples.sum()) == 0
    paths = write_report(out)
    table = open(paths["table_md"]).read()
    row = next(line for line in table.splitlines() if line.startswith("| cornell-box"))
    pt_cell, nan_cell = row.split("|")[2:4]
    assert "‡" in nan_cell and "‡" not in pt_cell
    assert f"cornell-box/poisoned: {lost} non-finite samples zeroed by the tracer" in table
    assert f"{lost} non-finite samples" in open(paths["ranking"]).read()
    assert "‡" in open(paths["table_tex"]).read() or "ddagger" in open(paths["table_tex"]).read()


def test_records_a_method_rejects_reach_the_table(tmp_path, make_experiment):
    from harness.report.write import write_report
    exp = make_experiment(BASE.replace("methods: [pt]", "methods: [pt, {method: 'helpers.guides:RejectingGuide', label: picky}]")
               .replace("budget: {spp: 16}", "budget: {spp: 16}\ntraining_fraction: 0.5"))
    out = sweep.run_experiment(exp, str(tmp_path / "res"), quiet=True)
    import pandas as pd
    runs = pd.read_csv(f"{out}/runs.csv")
    dropped = json.loads(runs[runs.method == "picky"].records_dropped.iloc[0])
    assert dropped.get("rejected_by_method", 0) > 0
    table = open(write_report(out)["table_md"]).read()
    assert "rejected_by_method:" in table
