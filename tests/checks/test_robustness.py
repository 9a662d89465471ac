"""The harness under bad input, interruption and failing disks (harness/checks/robust.py, the cases that
``python -m harness stress --robustness`` puts in its table)."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from harness.experiment import store
from harness.checks import robust


def test_bad_inputs_are_one_line_status_2_and_leave_results_unchanged(tmp_path):
    outcome, rows = robust.case_bad_inputs(str(tmp_path))
    assert len(rows) >= 20
    assert outcome.passed, outcome.detail
    assert all(r["status"] == 2 and r["message"].startswith("error: ") for r in rows)


def test_the_checks_behind_the_verdicts_can_fail(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.txt").write_text("1")
    before = robust.folder_checksum(str(tmp_path))
    (tmp_path / "a" / "x.txt").write_text("2")
    assert robust.folder_checksum(str(tmp_path)) != before
    (tmp_path / "a" / "x.txt").write_text("1")
    assert robust.folder_checksum(str(tmp_path)) == before
    (tmp_path / "a" / "empty").mkdir()
    assert robust.folder_checksum(str(tmp_path)) != before  # a new empty folder counts too
    crash = subprocess.CompletedProcess([], 1, "", "Traceback (most recent call last):\n  ...\nValueError: x\n")
    assert "exit status 1" in robust.one_error_line(crash)
    two = subprocess.CompletedProcess([], 2, "", "error: a\nerror: b\n")
    assert "2 stderr lines" in robust.one_error_line(two)
    assert robust.one_error_line(subprocess.CompletedProcess([], 2, "", "warning: w\nerror: a\n")) == ""


def test_sweep_killed_five_times_at_random_moments_then_resumed_equals_an_uninterrupted_run(tmp_path):
    outcome = robust.case_kill_resume(str(tmp_path), kills=5, seed=1)
    assert outcome.passed, outcome.detail
    assert "5 SIGKILLs" in outcome.detail


def test_corrupt_cells_and_partial_files_are_detected_and_recomputed(tmp_path):
    outcome = robust.case_corrupt_cells(str(tmp_path))
    assert outcome.passed, outcome.detail


def test_read_cell_rejects_what_is_not_its_cell(tmp_path):
    p = tmp_path / "abc.json"
    p.write_text('{"row": {"cell": "abc", "relmse": 0.1, "status": "ok"}, "convergence": []}')
    assert store.read_cell(str(p), "abc")[0] is not None
    assert "holds cell 'abc'" in store.read_cell(str(p), "xyz")[1]
    p.write_text('{"row": {"cell": "abc", "relmse": 0.1, "sta')
    assert "unreadable" in store.read_cell(str(p), "abc")[1]
    p.write_text('{"row": {"cell": "abc", "status": "ok"}, "convergence": []}')
    assert "no relmse" in store.read_cell(str(p), "abc")[1]


@pytest.mark.parametrize("kind", ["read-only", "disk-full"])
def test_a_failing_disk_stops_the_sweep_cleanly_and_it_resumes(tmp_path, kind):
    outcome = robust.case_failing_disk(kind, str(tmp_path))
    if outcome.passed is None:  # no tmpfs mount here (not root, or no CAP_SYS_ADMIN): say so
        pytest.skip(outcome.detail)
    assert outcome.passed, outcome.detail
    assert ("Read-only file system" if kind == "read-only" else "No space left on device") in outcome.detail


def test_a_second_sweep_on_the_same_folder_fails_at_once(tmp_path):
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(robust.GOOD)
    out = tmp_path / "out"
    out.mkdir()
    with store.SweepLock(str(out)):
        proc = subprocess.run(robust.harness_cmd("run", str(cfg), "--out", str(out), "--quiet"), cwd=str(tmp_path),
                              env=robust._env(), capture_output=True, text=True, timeout=600)
    assert robust.one_error_line(proc) == "", proc.stderr
    assert "another sweep is writing to" in proc.stderr
    assert not os.listdir(out / "cells")


def test_stress_table_has_a_harness_section(tmp_path):
    from harness.checks import stress
    rows = [{"case": "kill-resume", "passed": True, "detail": "5 SIGKILLs"}]
    inputs = [{"input": "missing config", "status": 2, "message": "error: config file x does not exist", "problem": ""}]
    stress.write_table(str(tmp_path), [{"method": "pt", "case": "no-emitter", "passed": True, "detail": "ok",
                                        "seconds": 1.0}], ["no-emitter"], ["pt"], rows, inputs)
    text = (tmp_path / "table.md").read_text()
    assert "| kill-resume | pass | 5 SIGKILLs |" in text and "- missing config: 2 `error: config file" in text
    assert sys.executable  # the cases run `python -m harness` with this interpreter
