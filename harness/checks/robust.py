"""Robustness cases of ``python -m harness stress --robustness``: what the harness does with bad input,
with a sweep killed at random moments, with corrupt cell files and with a disk that fills up or turns
read-only in the middle of a sweep. Each case runs ``python -m harness`` in subprocesses inside a
scratch folder and returns a verdict with the counts behind it:

* ``bad-inputs``: :data:`BAD_INPUTS` (more than 20 broken commands: missing and unparsable files,
  unknown keys, methods and options, budgets and fractions out of range, wrong-size, unreadable and
  NaN references, unwritable outputs, bad ``--set`` values). Each must exit with status 2 and one
  ``error:`` line on stderr, no traceback, and leave the results folder byte-for-byte as it was (a
  checksum over every path and byte under it, before and after).
* ``kill-resume``: a small sweep (PT and PPG, several seeds) killed with SIGKILL at random moments
  ``kills`` times in a row, each kill after at least one more cell finished, then resumed. Every
  cell file must parse at every stop, the resumed folder must hold exactly the cells of an
  uninterrupted run (none lost, none twice, every image readable), no temporary file may remain, and
  every cell's relMSE must equal the uninterrupted run's (to float tolerance: the film's atomic adds
  are not order-deterministic).
* ``corrupt-cell``: a finished cell file truncated, one replaced by another cell's content and one
  emptied are reported with a warning each and recomputed; the others are kept.
* ``read-only`` / ``disk-full``: the results folder on a small tmpfs turned read-only, or filled,
  after the first cells: the sweep stops with status 1 and one error line, no partial file, every
  finished cell intact, and a resume after the disk recovers completes the sweep. These need
  ``mount`` (root); where it is not allowed they are "not applicable" with the reason.
"""
from __future__ import annotations

import hashlib
import json
import os
import random
import dataclasses
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from harness.experiment import config
from harness.files import TMP_PREFIX

@dataclasses.dataclass
class Outcome:
    """One stress or robustness case's result: passed (None: not applicable) and what was seen."""
    passed: bool | None
    detail: str


SWEEP = """name: robust
scenes: [cornell-box]
methods: [pt, ppg]
budget: {{spp: 32}}
spp_per_pass: 4
runs: {runs}
width: 24
height: 24
metrics: {{reference_spp: 256, checkpoints_spp: [8, 32]}}
"""
GOOD = SWEEP.format(runs=2)


# ---- helpers -----------------------------------------------------------------------------------------
def harness_cmd(*args) -> list[str]:
    return [sys.executable, "-m", "harness", *args]


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=config.ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))


def run_harness(*args, cwd, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run(harness_cmd(*args), cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)


def folder_checksum(folder: str) -> str:
    """SHA-256 over every relative path, file mode and file content under ``folder`` (sorted)."""
    h = hashlib.sha256()
    if not os.path.exists(folder):
        return "absent"
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        for name in sorted(files) + [d + "/" for d in dirs]:
            full = os.path.join(root, name.rstrip("/"))
            h.update(os.path.relpath(full, folder).encode() + b"\0")
            if not name.endswith("/"):
                with open(full, "rb") as fh:
                    h.update(hashlib.sha256(fh.read()).digest())
    return h.hexdigest()


def one_error_line(proc, status: int = 2) -> str:
    """'' when ``proc`` failed as a user error must, else what is wrong."""
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    if proc.returncode != status:
        return f"exit status {proc.returncode}, not {status}" + (f" ({lines[-1][:100]})" if lines else "")
    if "Traceback" in proc.stderr:
        return "traceback on stderr"
    errors = [line for line in lines if not line.startswith("warning: ")]
    if len(errors) != 1 or not errors[0].startswith("error: "):
        return f"{len(errors)} stderr lines instead of one 'error:' line: {errors[:2]}"
    return ""


def cell_files(out: str) -> dict[str, str]:
    folder = os.path.join(out, "cells")
    return {f[:-5]: os.path.join(folder, f) for f in sorted(os.listdir(folder))
            if f.endswith(".json") and not f.startswith(TMP_PREFIX)} if os.path.isdir(folder) else {}


def partial_files(out: str) -> list[str]:
    return [os.path.join(r, f) for r, _, fs in os.walk(out) for f in fs if f.startswith(TMP_PREFIX)]


def bad_cells(out: str) -> list[str]:
    from harness.experiment.store import read_cell
    return [k for k, p in cell_files(out).items() if read_cell(p, k)[0] is None]


def relmse_by_cell(out: str) -> dict[str, float]:
    from harness.experiment.store import read_cell
    return {k: read_cell(p, k)[0]["row"]["relmse"] for k, p in cell_files(out).items()}


# ---- bad inputs --------------------------------------------------------------------------------------
def _write(folder, name, text) -> str:
    path = os.path.join(folder, name)
    with open(path, "w") as fh:
        fh.write(text)
    return name


def _exr(folder, name, image) -> str:
    from harness.files import write_exr
    write_exr(os.path.join(folder, name), image)
    return name


def _with(edit: str, base: str = GOOD) -> str:
    """The good config with one line replaced or added (``key: value``)."""
    key = edit.split(":", 1)[0]
    lines = [line for line in base.splitlines() if not line.startswith(key + ":")]
    return "\n".join(lines + [edit]) + "\n"


# (what is wrong, the config's text): each goes through `python -m harness run`
BAD_CONFIGS = [
    ("YAML syntax error", GOOD.replace("budget: {spp: 32}", "budget: {spp: 32")),
    ("config is not a mapping", "- pt\n- ppg\n"),
    ("unknown top-level key", GOOD + "runz: 3\n"),
    ("unknown method", _with("methods: [pt, ppgg]")),
    ("unknown scene", _with("scenes: [nowhere-room]")),
    ("negative spp budget", _with("budget: {spp: -32}")),
    ("two budgets at once", _with("budget: {spp: 32, seconds: 2}")),
    ("zero seconds budget", _with("budget: {seconds: 0}")),
    ("training fraction above 1", _with("training_fraction: 1.5")),
    ("negative training fraction", _with("training_fraction: -0.2")),
    ("zero runs", _with("runs: 0")),
    ("budget not a multiple of the pass size", _with("spp_per_pass: 3")),
    ("negative resolution scale", _with("scale: -2")),
    ("resolution too large", _with("width: 100000").replace("height: 24", "height: 100000")),
    ("unknown method option", _with("methods: [pt, {method: ppg, config: {spatial_treshold: 8}}]")),
    ("method option out of range", _with("methods: [pt, {method: ppg, config: {bsdf_fraction: 1.5}}]")),
    ("missing reference file", GOOD + "metrics: {references: {cornell-box: nope.exr}}\n"),
    ("wrong-size reference", _with("metrics: {references: {cornell-box: small.exr}}")),
    ("reference with a NaN", _with("metrics: {references: {cornell-box: nan.exr}}")),
    ("reference that is not an EXR", _with("metrics: {references: {cornell-box: text.exr}}")),
    ("checkpoint past the budget", _with("metrics: {reference_spp: 256, checkpoints_spp: [8, 999]}")),
    ("zero reference spp", _with("metrics: {reference_spp: 0}")),
]


def bad_inputs(work: str) -> list[tuple[str, list[str]]]:
    """(name, argv) of every bad command; writes the files they need into ``work``."""
    ref = os.path.join("results", "exp")
    nan = np.ones((24, 24, 3), np.float32)
    nan[3, 4, 1] = np.nan
    _exr(work, "small.exr", np.ones((8, 8, 3), np.float32))
    _exr(work, "nan.exr", nan)
    _write(work, "text.exr", "not an image\n")
    _write(work, "a-file", "a file where a folder is expected\n")
    good = _write(work, "good.yaml", GOOD)
    out = ["--out", ref]
    run = ["run", "--quiet"]
    cases = [("missing config", run + ["missing.yaml"] + out)]
    cases += [(name, run + [_write(work, f"bad-{k}.yaml", text)] + out) for k, (name, text) in enumerate(BAD_CONFIGS)]
    cases += [("output folder under a file", run + [good, "--out", "a-file/out"]),
              ("--out with two configs", run + [good, good] + out),
              ("--set without '='", run + [good, "--set", "runs"] + out),
              ("--set with unparsable YAML", run + [good, "--set", "budget={spp: "] + out),
              ("--set of an unknown key", run + [good, "--set", "budgett.spp=4"] + out),
              ("unknown variant", ["--variant", "cuda_nope_rgb"] + run + [good] + out),
              ("report of a folder that is no experiment", ["report", "results"]),
              ("curve with a zero budget", ["curve", good, "--spp", "0", "--out", ref]),
              ("stress of an unknown method", ["stress", "--methods", "nope", "--out", ref]),
              ("reference with negative spp", ["reference", "cornell-box", "--spp", "-4", "--out", ref]),
              ("thresholds of a missing config", ["thresholds", "missing.yaml", "--out", os.path.join(ref, "t.yaml")])]
    return cases


def _seed_results(folder: str) -> None:
    """A results folder with content to protect: a fake finished experiment and a table."""
    os.makedirs(os.path.join(folder, "exp", "cells"), exist_ok=True)
    with open(os.path.join(folder, "exp", "cells", "0123abcd.json"), "w") as fh:
        json.dump({"row": {"cell": "0123abcd", "relmse": 0.5, "status": "ok"}, "convergence": []}, fh)
    with open(os.path.join(folder, "exp", "table.md"), "w") as fh:
        fh.write("| scene | pt |\n|---|---|\n| box | 0.5 |\n")


def case_bad_inputs(work: str | None = None) -> tuple[Outcome, list[dict]]:
    """Every :func:`bad_inputs` command; the outcome and one row per command (name, status, verdict)."""
    with _scratch(work) as work:
        results = os.path.join(work, "results")
        _seed_results(results)
        cases = bad_inputs(work)
        before = folder_checksum(results)
        rows, failed = [], []
        for name, argv in cases:
            proc = run_harness(*argv, cwd=work)
            problem = one_error_line(proc)
            after = folder_checksum(results)
            if after != before:
                problem = (problem + "; " if problem else "") + "results folder changed"
                before = after
            rows.append({"input": name, "status": proc.returncode, "problem": problem,
                         "message": (proc.stderr.strip().splitlines() or [""])[-1][:160]})
            if problem:
                failed.append(f"{name}: {problem}")
        detail = f"{len(cases) - len(failed)} of {len(cases)} bad inputs: one error line, status 2, results unchanged"
        return Outcome(not failed, "; ".join([detail] + failed)), rows


# ---- interruption ------------------------------------------------------------------------------------
def _scratch(work):
    import contextlib
    if work is not None:
        os.makedirs(work, exist_ok=True)
        return contextlib.nullcontext(work)
    return tempfile.TemporaryDirectory(prefix="guiding-robust-")


def _sweep_cmd(cfg: str, out: str, report: bool = False) -> list[str]:
    return harness_cmd("run", cfg, "--out", out, "--quiet", *([] if report else ["--no-report"]))


def case_kill_resume(work: str | None = None, kills: int = 5, seed: int = 0, runs: int = 8) -> Outcome:
    rng = random.Random(seed)
    with _scratch(work) as work:
        cfg = _write(work, "sweep.yaml", SWEEP.format(runs=runs))
        whole, broken = os.path.join(work, "whole"), os.path.join(work, "killed")
        proc = subprocess.run(_sweep_cmd(cfg, whole), cwd=work, env=_env(), capture_output=True, text=True, timeout=900)
        if proc.returncode != 0:
            return Outcome(False, f"the uninterrupted sweep failed: {proc.stderr.strip()[-200:]}")
        expected = relmse_by_cell(whole)
        interval = _cell_interval(whole)
        problems, stops, leftovers = [], [], 0
        for k in range(kills):
            done = len(cell_files(broken))
            p = subprocess.Popen(_sweep_cmd(cfg, broken), cwd=work, env=_env(), stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True)
            deadline = time.time() + 600
            while time.time() < deadline and p.poll() is None and len(cell_files(broken)) <= done:
                time.sleep(0.02)
            # A random moment inside the next cell (its compute, its writes, or the gap after it),
            # drawn against the uninterrupted run's time per cell so that a fast machine does not
            # finish the sweep between kills; at the latest when the next cell has landed.
            moment = time.time() + rng.uniform(0.0, interval)
            while time.time() < moment and p.poll() is None and len(cell_files(broken)) <= done + 1:
                time.sleep(0.005)
            if p.poll() is not None:
                problems.append(f"kill {k + 1}: the sweep finished before it ({len(expected)} cells are too few)")
                break
            p.send_signal(signal.SIGKILL)
            p.wait()
            p.stderr.close()
            corrupt = bad_cells(broken)
            leftovers += len(partial_files(broken))  # the kill landed inside a write
            stops.append(f"{len(cell_files(broken))}/{len(expected)}")
            if corrupt:
                problems.append(f"kill {k + 1} left {len(corrupt)} unreadable cell(s)")
        proc = subprocess.run(_sweep_cmd(cfg, broken), cwd=work, env=_env(), capture_output=True, text=True, timeout=900)
        if proc.returncode != 0:
            return Outcome(False, f"resume failed: {proc.stderr.strip()[-200:]}")
        got = relmse_by_cell(broken)
        lost, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
        if lost or extra:
            problems.append(f"{len(lost)} cells lost, {len(extra)} unexpected")
        differ = [k for k in set(got) & set(expected) if not np.isclose(got[k], expected[k], rtol=1e-3, atol=0)]
        if differ:
            problems.append(f"{len(differ)} cells differ from the uninterrupted run, e.g. "
                            f"{got[differ[0]]:.6g} vs {expected[differ[0]]:.6g}")
        if partial_files(broken):
            problems.append(f"{len(partial_files(broken))} partial files remain after the resume")
        problems += _table_mismatch(whole, broken)
        images = _unreadable_images(broken)
        if images:
            problems.append(f"{images} unreadable images")
        detail = (f"{len(stops)} SIGKILLs (cells done at each: {', '.join(stops)}), {leftovers} partial files "
                  f"left by them (removed on resume), {len(got)}/{len(expected)} cells equal to the uninterrupted run's")
        return Outcome(not problems, "; ".join([detail] + problems))


def _cell_interval(out: str) -> float:
    """Seconds between consecutive cell files of a finished sweep (their median gap)."""
    stamps = sorted(os.path.getmtime(f) for f in cell_files(out).values())
    gaps = np.diff(stamps)
    return float(np.median(gaps)) if gaps.size else 0.5


def _table_mismatch(a: str, b: str) -> list[str]:
    """The two folders' runs.csv must hold the same cells with the same relMSE (one row per cell)."""
    import pandas as pd
    ra, rb = pd.read_csv(os.path.join(a, "runs.csv")), pd.read_csv(os.path.join(b, "runs.csv"))
    if rb.cell.duplicated().any():
        return [f"runs.csv holds {int(rb.cell.duplicated().sum())} duplicated cells"]
    merged = ra.merge(rb, on="cell", suffixes=("_a", "_b"))
    if len(merged) != len(ra) or len(rb) != len(ra):
        return [f"runs.csv has {len(rb)} rows, the uninterrupted run's {len(ra)}"]
    if not np.allclose(merged.relmse_a, merged.relmse_b, rtol=1e-3):
        return ["runs.csv relMSE differs from the uninterrupted run's"]
    return []


def _unreadable_images(out: str) -> int:
    from harness.files import read_exr
    n = 0
    for root, _, files in os.walk(os.path.join(out, "images")):
        for f in files:
            try:
                read_exr(os.path.join(root, f))
            except Exception:  # noqa: BLE001
                n += 1
    return n


# ---- corrupt cells -----------------------------------------------------------------------------------
def case_corrupt_cells(work: str | None = None) -> Outcome:
    with _scratch(work) as work:
        cfg = _write(work, "sweep.yaml", SWEEP.format(runs=3))
        out = os.path.join(work, "out")
        proc = subprocess.run(_sweep_cmd(cfg, out), cwd=work, env=_env(), capture_output=True, text=True, timeout=900)
        if proc.returncode != 0:
            return Outcome(False, f"the sweep failed: {proc.stderr.strip()[-200:]}")
        expected = relmse_by_cell(out)
        paths = list(cell_files(out).values())
        text = open(paths[0]).read()
        with open(paths[0], "w") as fh:           # truncated mid-write (a disk error, a copy cut short)
            fh.write(text[: len(text) // 2])
        with open(paths[1], "w") as fh:           # another cell's content under this cell's name
            fh.write(open(paths[2]).read())
        open(paths[3], "w").close()               # empty
        for folder in ("cells", "images"):         # what a process killed inside a write leaves behind
            with open(os.path.join(out, folder, TMP_PREFIX + "cut"), "w") as fh:
                fh.write("half a file")
        untouched = {p: os.stat(p).st_mtime_ns for p in paths[2:3] + paths[4:]}
        proc = subprocess.run(_sweep_cmd(cfg, out), cwd=work, env=_env(), capture_output=True, text=True, timeout=900)
        warned = [line for line in proc.stderr.splitlines() if line.startswith("warning: cell file")]
        problems = []
        if proc.returncode != 0:
            problems.append(f"the rerun failed: {proc.stderr.strip()[-200:]}")
        if len(warned) != 3:
            problems.append(f"{len(warned)} warnings for 3 corrupt cells")
        if bad_cells(out):
            problems.append(f"{len(bad_cells(out))} cells still corrupt")
        got = relmse_by_cell(out)
        if set(got) != set(expected) or not all(np.isclose(got[k], expected[k], rtol=1e-3) for k in got):
            problems.append("the recomputed cells differ from the first run's")
        if any(os.stat(p).st_mtime_ns != t for p, t in untouched.items()):
            problems.append("an intact cell was recomputed")
        if partial_files(out) or "removed 2 partial file(s)" not in proc.stderr:
            problems.append("the 2 partial files were not removed with a warning")
        detail = (f"3 corrupt of {len(paths)} cells: {len(warned)} warnings, recomputed, {len(untouched)} kept; "
                  f"2 partial files removed")
        return Outcome(not problems, "; ".join([detail] + problems))


# ---- failing disks -----------------------------------------------------------------------------------
def _mount_tmpfs(path: str, size: str) -> str:
    """'' when a tmpfs of ``size`` is mounted at ``path``, else why not."""
    os.makedirs(path, exist_ok=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", path], capture_output=True, text=True)
    return "" if proc.returncode == 0 else f"cannot mount a tmpfs ({proc.stderr.strip()[:80] or 'mount failed'})"


def _umount(path: str) -> None:
    subprocess.run(["umount", "-l", path], capture_output=True)


def case_failing_disk(kind: str, work: str | None = None) -> Outcome:
    """``kind`` "read-only" or "disk-full": the results folder fails after the first cells finished."""
    if kind not in ("read-only", "disk-full"):
        raise ValueError(kind)
    with _scratch(work) as work:
        mnt = os.path.join(work, "disk")
        why = _mount_tmpfs(mnt, "8m")
        if why:
            return Outcome(None, why)
        try:
            return _failing_disk(kind, work, mnt)
        finally:
            _umount(mnt)


def _failing_disk(kind: str, work: str, mnt: str) -> Outcome:
    cfg = _write(work, "sweep.yaml", SWEEP.format(runs=4))
    out = os.path.join(mnt, "out")
    p = subprocess.Popen(_sweep_cmd(cfg, out), cwd=work, env=_env(), stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 600
    while time.time() < deadline and p.poll() is None and len(cell_files(out)) < 2:
        time.sleep(0.02)
    if p.poll() is not None:
        return Outcome(False, f"the sweep ended before the disk failed (status {p.returncode})")
    filler = os.path.join(mnt, "filler")
    if kind == "read-only":
        for _ in range(500):  # remount fails while a file is open for writing: retry until between writes
            if subprocess.run(["mount", "-o", "remount,ro", mnt], capture_output=True).returncode == 0:
                break
            time.sleep(0.01)
        else:
            p.kill()
            return Outcome(None, "cannot remount the tmpfs read-only")
    else:
        with open(filler, "wb") as fh:  # fill what is left: every later write gets ENOSPC
            try:
                while True:
                    fh.write(b"\0" * (1 << 16))
                    fh.flush()
            except OSError:
                pass
    done = len(cell_files(out))
    try:
        _, err = p.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        p.kill()
        return Outcome(False, "the sweep did not stop after the disk failed")
    proc = subprocess.CompletedProcess(p.args, p.returncode, "", err)
    problems = []
    shown = one_error_line(proc, status=1)
    if shown:
        problems.append(f"the failure was not one error line with status 1: {shown}")
    message = next((line for line in err.splitlines() if line.startswith("error: ")), "")
    if kind == "read-only":
        subprocess.run(["mount", "-o", "remount,rw", mnt], capture_output=True)
    else:
        os.unlink(filler)
    if partial_files(out):
        problems.append(f"{len(partial_files(out))} partial files left")
    if bad_cells(out):
        problems.append(f"{len(bad_cells(out))} corrupt cells")
    kept = len(cell_files(out))
    if kept < done:
        problems.append(f"{done - kept} finished cells lost")
    resumed = subprocess.run(_sweep_cmd(cfg, out), cwd=work, env=_env(), capture_output=True, text=True, timeout=900)
    if resumed.returncode != 0 or len(cell_files(out)) != 8:
        problems.append(f"the resume did not complete the sweep (status {resumed.returncode}, "
                        f"{len(cell_files(out))}/8 cells)")
    detail = (f"failed after {done} cells: '{message.replace(work, '<scratch>')[:200]}'; {kept} kept, "
              f"resumed to {len(cell_files(out))}")
    return Outcome(not problems, "; ".join([detail] + problems))


ROBUSTNESS_CASES = {
    "bad-inputs": lambda: case_bad_inputs()[0],
    "kill-resume": case_kill_resume,
    "corrupt-cell": case_corrupt_cells,
    "read-only": lambda: case_failing_disk("read-only"),
    "disk-full": lambda: case_failing_disk("disk-full"),
}
