"""The sweep harness: configs, the shared schedule, resumable results, reports, CI regression."""
from __future__ import annotations

import json
import glob
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from harness.experiment import cell, config, store, sweep
from harness.checks import regress
from harness.report.write import write_report
from harness.render import loading
import methods
from harness.errors import UserError


from helpers import ROOT
from helpers.configs import tiny_config  # noqa: E402

BASE = tiny_config(scenes="[furnace]", metrics="{reference_spp: 256}")


def write(tmp_path, text, name="c.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


# ---- configs and bad input ---------------------------------------------------------------------------
def test_every_shipped_config_loads():
    """Each experiment YAML in configs/ and configs/published/ (not the thresholds file, not the
    published manifest) parses, validates and names methods that construct; the manifest lists
    experiments that exist."""
    from harness.report import publish
    names = sorted(os.path.relpath(f, os.path.join(ROOT, "configs"))
                   for f in glob.glob(os.path.join(ROOT, "configs", "*.yaml")) + glob.glob(os.path.join(ROOT, "configs", "published", "*.yaml"))
                   if os.path.basename(f) not in ("ci-thresholds.yaml", "published.yaml"))
    assert "fig4-pair.yaml" in names and "door.yaml" in names and "published/door-paper.yaml" in names
    listed = publish.read_manifest()
    assert listed and all(os.path.exists(p.config) for p in listed), listed
    for name in names:
        exp = config.load(os.path.join(ROOT, "configs", name))
        assert exp.methods, name
        for m in exp.methods:
            guide = methods.create(m.method, config.method_overrides(m, exp.method_defaults))
            assert guide.config is not None, (name, m.label)

@pytest.mark.parametrize("edit,needle", [
    ("runz: 3\n", "unknown key 'runz' in c.yaml; did you mean 'runs'?"),
    ("methods: [ptt]\n", "unknown method 'ptt'"),
    ("scenes: [no-such-scene]\n", "unknown scene 'no-such-scene'"),
    ("budget: {spp: 16, seconds: 3}\n", "exactly one of spp or seconds"),
    ("budget: {}\n", "exactly one of spp or seconds"),
    ("training_fraction: 1.0\n", "training_fraction"),
    ("runs: 0\n", "'runs' in c.yaml must be a positive integer"),
    ("budget: {spp: 10}\n", "multiple of spp_per_pass"),
    ("tracer: {max_bounces: 4}\n", "unknown key 'max_bounces'"),
    ("methods: [{method: pt, config: {alpha: 2}}]\n", "unknown key 'alpha'"),
    ("preset: fancy\n", "unknown preset 'fancy'"),
    ("metrics: {checkpoints_spp: [8, 999]}\n", "has 999, past the budget of 16"),
    ("metrics: {checkpoints_spp: [4.5]}\n", "list of positive integers"),
])
def test_bad_configs_fail_before_any_work(tmp_path, edit, needle):
    path = write(tmp_path, BASE + edit)
    with pytest.raises(UserError, match=_re(needle)):
        config.load(path)


def _re(text):
    import re
    return re.escape(text)


def test_yaml_syntax_error_names_the_line(tmp_path):
    path = write(tmp_path, BASE + "tracer: {nee: true\nruns: 2\n")
    with pytest.raises(UserError, match=r"YAML syntax error in .*c\.yaml line \d+"):
        config.load(path)


def test_presets_and_defaults(tmp_path):
    paper = config.load(write(tmp_path, BASE.replace("runs: 1\n", "") + "preset: paper\n"))
    assert paper.runs == 10 and paper.tracer == {"max_scattering_events": 6, "nee": False, "russian_roulette": False}
    assert paper.method_defaults == {"bsdf_fraction": 0.3} and paper.training_fraction == 0.33
    timed = config.load(write(tmp_path, BASE.replace("budget: {spp: 16}", "budget: {seconds: 2}")))
    assert timed.training_fraction == 0.30 and timed.tracer["nee"] is True
    assert config.load(write(tmp_path, BASE.replace("runs: 1", "n_runs: 4"))).runs == 4


def test_bad_output_folder_and_reference_leave_results_untouched(tmp_path):
    exp = config.load(write(tmp_path, BASE))
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(UserError, match="not writable: .*a-file is not a folder"):
        sweep.run_experiment(exp, str(blocker / "out"), quiet=True)
    assert blocker.read_text() == "not a folder"
    from harness.files import write_exr
    write_exr(str(tmp_path / "ref.exr"), np.ones((8, 8, 3), np.float32))
    exp = config.load(write(tmp_path, BASE + "metrics: {references: {furnace: ref.exr}}\n"))
    out = tmp_path / "res"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(UserError, match="ref.exr is 8x8, scene 'furnace' renders 16x16"):
        sweep.run_experiment(exp, str(out), quiet=True)
    assert sorted(os.listdir(out)) == ["keep.txt"]


# ---- the schedule --------------------------------------------------------------------------------------
def _ref(scene):
    from harness.experiment.reference import render_native
    return render_native(scene, 7, 64, progress=False)


def test_spp_schedule_training_passes_and_equal_weight(tmp_path):
    exp = config.load(write(tmp_path, BASE.replace("budget: {spp: 16}", "budget: {spp: 24}").replace(
        "spp_per_pass: 4", "spp_per_pass: 2") + "tracer: {compaction: 'off'}\nmetrics: {reference_spp: 64, checkpoints_spp: [4, 12]}\n"))
    scene, _ = loading.load("cornell-box", 16, 16)
    ref = _ref(scene)
    spec = config.MethodSpec(label="noop", method="helpers.guides:NoopTrainingGuide", config={})
    row, conv, image = cell.run_cell(exp, scene, ref, spec, seed=3)
    assert row.passes == 12 and row.training_passes == 4 and row.spp == 24  # round(0.33 * 12)
    assert abs(row.training_share_realised - 4 / 12) < 1e-12
    assert [c["spp"] for c in conv] == [4, 12, 24]
    # training passes sample like PT, so the equal-weight image equals PT's over the same pass seeds
    pt = cell.run_cell(exp, scene, ref, config.MethodSpec("pt", "pt", {}), seed=3)[2]
    assert np.allclose(image, pt, rtol=1e-4, atol=1e-6)
    assert row.seconds >= row.seconds_tracing > 0 and row.seconds_training >= 0
    assert row.effective["mitsuba_max_depth"] == 7


def test_learning_guide_updates_only_during_training_and_time_budget(tmp_path):
    exp = config.load(write(tmp_path, BASE.replace("budget: {spp: 16}", "budget: {seconds: 1.5}") +
                            "metrics: {reference_spp: 64, checkpoints_seconds: [0.5]}\n"))
    scene, _ = loading.load("cornell-box", 16, 16)
    spec = config.MethodSpec(label="lobe", method="helpers.guides:LearnedLobeGuide", config={"alpha": 0.5})
    row, conv, image = cell.run_cell(exp, scene, _ref(scene), spec, seed=1)
    assert abs(row.seconds - 1.5) < 0.1 and row.spp == sum(s for _, s, _ in row.pass_log)
    assert 0 < row.training_passes < row.passes
    assert abs(row.training_share_time - 0.3) < 0.1  # exactness: tests/experiment/test_runs.py
    assert np.all(np.isfinite(image)) and conv[0]["seconds"] >= 0.5


# ---- store, resume, report --------------------------------------------------------------------------
SWEEP = """name: sweep
scenes: [furnace, cornell-box]
methods: [pt, {method: "tests.helpers.guides:LearnedLobeGuide", label: lobe, config: {alpha: 0.5}}]
budget: {spp: 16}
spp_per_pass: 4
runs: 2
width: 16
height: 16
metrics: {reference_spp: 256, checkpoints_spp: [4, 8, 16], save_snapshots: true}
"""


def test_sweep_killed_and_resumed_then_reported(tmp_path):
    cfg = write(tmp_path, SWEEP)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=ROOT)
    cmd = [sys.executable, "-m", "harness", "run", cfg, "--out", str(out), "--quiet", "--no-report"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    cells = out / "cells"
    deadline = time.time() + 300
    while time.time() < deadline and not (cells.exists() and len(list(cells.glob("*.json"))) >= 2):
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    done = {p.name: p.stat().st_mtime_ns for p in cells.glob("*.json")}
    assert 2 <= len(done) < 8, done
    for p in cells.glob("*.json"):  # a kill leaves only complete cells (temp files are never *.json)
        assert "row" in json.loads(p.read_text())
    proc = subprocess.run(cmd[:-2] + ["--no-report"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    after = {p.name: p.stat().st_mtime_ns for p in cells.glob("*.json")}
    assert len(after) == 8 and all(after[k] == v for k, v in done.items())  # finished cells not recomputed
    paths = write_report(str(out))
    table = open(paths["table_md"]).read()
    assert "| furnace |" in table and "¹" in table and "²" in table and "relMSE: per-channel" in table
    assert "\\first{" in open(paths["table_tex"]).read()
    assert len(paths["plots"]) == 2 and all(os.path.getsize(p) > 1000 for p in paths["plots"])
    import pandas as pd
    runs = pd.read_csv(out / "runs.csv")
    assert len(runs) == 8 and {"commit", "variant", "device", "seconds_tracing", "peak_rss_mb", "cell"} <= set(runs.columns)
    conv = pd.read_csv(out / "convergence.csv")
    assert sorted(conv.spp.unique()) == [4, 8, 16]
    assert len(list((out / "images" / "snapshots").glob("*.exr"))) == 8 * 3


# ---- CI regression ---------------------------------------------------------------------------------
def test_ci_config_within_relmse_thresholds(tmp_path):
    """configs/ci.yaml at its fixed seeds: every (scene, method)'s median relMSE over them must stay under
    configs/ci-thresholds.yaml (make thresholds)."""
    exp = config.load(os.path.join(ROOT, "configs", "ci.yaml"))
    folder = sweep.run_experiment(exp, str(tmp_path / "ci"), quiet=True)
    runs, _ = store.collect_tables(folder)
    failures = regress.check(runs, regress.load_thresholds(os.path.join(ROOT, "configs", "ci-thresholds.yaml")))
    assert not failures, "relMSE regression:\n" + "\n".join(failures)
    methods_in_ci = set(runs.method)
    import methods
    assert set(methods.names()) <= methods_in_ci, "every registered method must be in configs/ci.yaml"


def test_regression_check_names_cell_value_threshold_and_excess():
    """The gate is the median over seeds: one heavy-tailed seed passes, two of three fail; a non-finite
    image fails its cell whatever the median."""
    import pandas as pd
    row = lambda seed, v, status="ok", nan=0: {"scene": "door", "method": "pt", "seed": seed, "relmse": v,  # noqa: E731
                                               "status": status, "n_nan_pixels": nan, "n_inf_pixels": 0}
    th = {"door": {"pt": {"threshold": 0.5}}}
    assert regress.check(pd.DataFrame([row(0, 0.3), row(1, 9.0), row(2, 0.4)]), th) == []
    failures = regress.check(pd.DataFrame([row(0, 0.6), row(1, 0.3, "nonfinite", 2), row(2, 0.7)]), th)
    assert failures[0] == "door/pt seed 1: 2 NaN and 0 Inf pixels"
    assert failures[1] == ("door/pt: median relMSE 0.6 over seeds 0 (0.6), 1 (0.3), 2 (0.7) > threshold 0.5 "
                           "(over by 20.0%)") and len(failures) == 2


