"""The Ray executor on a local cluster (this machine's cores): the same cells and numbers as the local
executor, a failing cell reported while the rest finish, resume after the driver is killed, and one
error line where Ray is missing."""
from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from harness.experiment import config, store, sweep
from harness.checks import robust

# Ray is the optional extra .[ray]; `make setup` installs it, so CI runs these
needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed (.[ray])")

from helpers import ROOT
SWEEP = """name: ray-sweep
scenes: [cornell-box]
methods: [pt, ppg{extra}]
budget: {{spp: 16}}
spp_per_pass: 4
runs: 2
width: 16
height: 16
metrics: {{reference_spp: 256}}
"""
RAISING = ', {method: "helpers.guides:RaisingGuide", label: raising}'
RAY_CLI = os.path.join(os.path.dirname(sys.executable), "ray")


def _env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, os.path.join(ROOT, "tests")]))


def _run(cfg, out, *extra, timeout=900):
    return subprocess.run([sys.executable, "-m", "harness", "run", str(cfg), "--out", str(out), "--quiet",
                           "--no-report", *extra], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=timeout)


def _cells(out):
    return {key: store.read_cell(path, key)[0]["row"] for key, path in robust.cell_files(str(out)).items()}


@needs_ray
def test_ray_gives_the_local_cells_reports_a_failing_one_and_the_rest_finish(tmp_path):
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(SWEEP.format(extra=RAISING))
    local_cfg = tmp_path / "local.yaml"
    local_cfg.write_text(SWEEP.format(extra=""))
    sweep.run_experiment(config.load(str(local_cfg)), str(tmp_path / "local"), quiet=True)
    proc = _run(cfg, tmp_path / "ray", "--executor", "ray")
    assert proc.returncode == 1, proc.stderr[-2000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "2 cell(s) failed" in errors[0] and "this guide always fails" in errors[0]
    local, distributed = _cells(tmp_path / "local"), _cells(tmp_path / "ray")
    assert set(local) == set(distributed) and len(local) == 4  # the keys do not depend on the executor
    for key, row in local.items():
        assert np.isclose(distributed[key]["relmse"], row["relmse"], rtol=1e-3), (row["method"], row["seed"])
        assert distributed[key]["executor"] == "ray" and distributed[key]["node"]
        assert row["executor"] == "local"


@needs_ray
def test_driver_killed_mid_sweep_then_resumed(tmp_path):
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(SWEEP.format(extra="").replace("runs: 2", "runs: 4"))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "harness", "run", str(cfg), "--out", str(out), "--quiet", "--no-report",
           "--executor", "ray"]
    p = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    deadline = time.time() + 600
    while time.time() < deadline and p.poll() is None and len(robust.cell_files(str(out))) < 2:
        time.sleep(0.1)
    assert p.poll() is None, "the sweep finished before the kill"
    os.killpg(p.pid, signal.SIGKILL)  # the driver and the local cluster it started
    p.wait()
    done = {k: os.stat(v).st_mtime_ns for k, v in robust.cell_files(str(out)).items()}
    assert 2 <= len(done) < 8 and not robust.bad_cells(str(out))
    proc = _run(cfg, out, "--executor", "ray")
    assert proc.returncode == 0, proc.stderr[-2000:]
    after = robust.cell_files(str(out))
    assert len(after) == 8 and all(os.stat(after[k]).st_mtime_ns == t for k, t in done.items())
    import pandas as pd
    runs = pd.read_csv(out / "runs.csv")
    assert len(runs) == 8 and not runs.cell.duplicated().any()


def test_executor_ray_without_ray_is_one_line(tmp_path):
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(SWEEP.format(extra=""))
    code = ("import sys; sys.modules['ray'] = None; from harness.cli import main; "
            f"sys.exit(main(['run', {str(cfg)!r}, '--out', {str(tmp_path / 'out')!r}, '--executor', 'ray']))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True,
                          timeout=600)
    assert robust.one_error_line(proc) == "", proc.stderr
    assert "needs Ray" in proc.stderr and not (tmp_path / "out").exists()


def test_executor_in_the_config_is_validated_and_not_part_of_the_key(tmp_path):
    base = SWEEP.format(extra="")
    (tmp_path / "a.yaml").write_text(base + "executor: {type: ray, cpus_per_cell: 2}\n")
    (tmp_path / "b.yaml").write_text(base)
    (tmp_path / "c.yaml").write_text(base + "executor: slurm\n")
    a, b = config.load(str(tmp_path / "a.yaml")), config.load(str(tmp_path / "b.yaml"))
    assert a.executor == {"type": "ray", "cpus_per_cell": 2} and b.executor == {"type": "local"}
    m = a.methods[0]
    assert config.cell_key(a, "k", m, 0, {}) == config.cell_key(b, "k", m, 0, {})
    from harness.errors import UserError
    with pytest.raises(UserError, match="unknown executor 'slurm'"):
        config.load(str(tmp_path / "c.yaml"))


def test_tasks_get_no_results_path_and_the_code_travels_with_the_job():
    """No shared file system: a task's arguments name no folder (the driver stores every cell and every
    rendered reference), and the workers import the checkout as Ray's working directory, with the
    driver's import paths inside it made relative to it."""
    import inspect

    from harness.experiment import ray_executor
    for task in (ray_executor._cell_task, ray_executor._reference_task):
        params = set(inspect.signature(task).parameters)
        assert not params & {"out", "folder", "path", "results"}, (task.__name__, params)
    env = ray_executor.runtime_env(ROOT)
    assert env["working_dir"] == ROOT and {".git", ".venv", "results"} <= set(env["excludes"])
    entries = env["env_vars"]["PYTHONPATH"].split(os.pathsep)
    assert "tests" in entries and not any(os.path.isabs(e) for e in entries)
    inside = os.path.join(ROOT, "scenes", "x.xml")
    assert ray_executor.portable_path(inside) == os.path.join("scenes", "x.xml")
    assert ray_executor.portable_path("door") == "door" and ray_executor.portable_path("/elsewhere/s.xml") == "/elsewhere/s.xml"


@needs_ray
def test_a_worker_killed_mid_cell_is_retried_and_every_cell_is_stored_once(tmp_path):
    """SIGKILL of the worker process while it runs a cell: Ray starts the task again, the sweep finishes
    with every cell exactly once, equal to the local executor's, and the driver names the retried cell."""
    kill_dir = tmp_path / "kill"
    kill_dir.mkdir()
    extra = ', {method: "helpers.guides:KilledOnceGuide", label: killed}'
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(SWEEP.format(extra=extra).replace("methods: [pt, ppg", "methods: [pt"))
    out = tmp_path / "ray"
    env = dict(_env(), GUIDING_TEST_KILL_DIR=str(kill_dir))
    p = subprocess.Popen([sys.executable, "-m", "harness", "run", str(cfg), "--out", str(out), "--quiet",
                          "--no-report", "--executor", "ray"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 600
    while time.time() < deadline and not list(kill_dir.glob("pid-*")) and p.poll() is None:
        time.sleep(0.2)
    pids = [int(f.name.split("-")[1]) for f in kill_dir.glob("pid-*")]
    assert pids and p.poll() is None, "no cell waited to be killed"
    (kill_dir / "killed").write_text("")       # the retry must not wait again
    os.kill(pids[0], signal.SIGKILL)
    _, stderr = p.communicate(timeout=900)
    assert p.returncode == 0, stderr[-2000:]
    assert "started again" in stderr and "killed seed" in stderr, stderr[-2000:]
    cells = _cells(out)
    import pandas as pd
    runs = pd.read_csv(out / "runs.csv")
    assert len(cells) == 4 and len(runs) == 4 and not runs.cell.duplicated().any()
    local_cfg = tmp_path / "local.yaml"
    local_cfg.write_text(cfg.read_text())
    sweep.run_experiment(config.load(str(local_cfg)), str(tmp_path / "local"), quiet=True)
    local = _cells(tmp_path / "local")
    assert set(local) == set(cells)
    for key, row in local.items():
        assert np.isclose(cells[key]["relmse"], row["relmse"], rtol=1e-3), (row["method"], row["seed"])


@needs_ray
def test_a_node_removed_mid_sweep_leaves_every_cell_stored_once(tmp_path, monkeypatch):
    """A local multi-node cluster (Ray's test cluster: two raylets on this machine, each its own node):
    the second node is removed while its cells run; they are started again on the head node, and the
    sweep ends with every cell exactly once, equal to the local executor's."""
    from ray.cluster_utils import Cluster
    kill_dir = tmp_path / "kill"
    kill_dir.mkdir()
    monkeypatch.setenv("GUIDING_TEST_KILL_DIR", str(kill_dir))   # the raylets' workers inherit it
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        worker_node = cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        extra = ', {method: "helpers.guides:KilledOnceGuide", label: killed}'
        cfg = tmp_path / "sweep.yaml"
        cfg.write_text(SWEEP.format(extra=extra).replace("methods: [pt, ppg", "methods: [pt"))
        out = tmp_path / "ray"
        env = dict(_env(), GUIDING_TEST_KILL_DIR=str(kill_dir), RAY_ADDRESS=cluster.address)
        p = subprocess.Popen([sys.executable, "-m", "harness", "run", str(cfg), "--out", str(out), "--quiet",
                              "--no-report", "--executor", "ray"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
        deadline = time.time() + 600
        while time.time() < deadline and len(list(kill_dir.glob("pid-*"))) < 2 and p.poll() is None:
            time.sleep(0.2)     # both nodes are inside a killed-guide cell: one of them is the worker node's
        assert p.poll() is None and len(list(kill_dir.glob("pid-*"))) == 2, "the cells did not reach both nodes"
        (kill_dir / "killed").write_text("")
        cluster.remove_node(worker_node)      # its raylet and workers die with the cell they ran
        for f in kill_dir.glob("pid-*"):      # the head node's waiting cell: killed too, so both retry
            try:
                os.kill(int(f.name.split("-")[1]), signal.SIGKILL)
            except ProcessLookupError:
                pass
        _, stderr = p.communicate(timeout=900)
        assert p.returncode == 0, stderr[-2000:]
        assert "started again" in stderr, stderr[-2000:]
    finally:
        cluster.shutdown()
    cells = _cells(out)
    local_cfg = tmp_path / "local.yaml"
    local_cfg.write_text(cfg.read_text())
    sweep.run_experiment(config.load(str(local_cfg)), str(tmp_path / "local"), quiet=True)
    local = _cells(tmp_path / "local")
    assert set(local) == set(cells) and len(cells) == 4
    for key, row in local.items():
        assert np.isclose(cells[key]["relmse"], row["relmse"], rtol=1e-3), (row["method"], row["seed"])


def test_timed_cells_reserve_a_whole_node_and_spp_cells_pack(tmp_path):
    """Under a time budget a cell reserves the smallest node's CPUs (no two timed cells share a node);
    under an spp budget one CPU; an explicit ``cpus_per_cell`` wins."""
    from harness.experiment import ray_executor

    class FakeRay:
        @staticmethod
        def nodes():
            return [{"Alive": True, "Resources": {"CPU": 8.0}}, {"Alive": True, "Resources": {"CPU": 4.0}},
                    {"Alive": False, "Resources": {"CPU": 2.0}}]
    base = SWEEP.format(extra="")
    (tmp_path / "spp.yaml").write_text(base)
    (tmp_path / "time.yaml").write_text(base.replace("budget: {spp: 16}", "budget: {seconds: 2}"))
    (tmp_path / "fixed.yaml").write_text(base.replace("budget: {spp: 16}", "budget: {seconds: 2}")
                                         + "executor: {type: ray, cpus_per_cell: 2}\n")
    cpus = {name: ray_executor.cpus_per_cell(FakeRay, config.load(str(tmp_path / f"{name}.yaml")))
            for name in ("spp", "time", "fixed")}
    assert cpus == {"spp": 1, "time": 4, "fixed": 2}


@needs_ray
@pytest.mark.skipif(not sys.platform.startswith("linux") or os.geteuid() != 0 or not shutil.which("unshare"),
                    reason="needs Linux mount namespaces (root and unshare) to hide the results folder from the workers")
def test_a_sweep_runs_with_workers_that_cannot_write_the_results_folder(tmp_path):
    """No shared file system, made real: the cluster's raylets (and so every worker) run in their own
    mount namespace in which the results folder is mounted read-only, and the workers run the code
    from Ray's copy of the checkout elsewhere; the driver, outside, stores every cell."""
    out = tmp_path / "results"
    out.mkdir()
    import tempfile
    temp = tempfile.mkdtemp(prefix="rt", dir="/tmp")   # short: Ray's socket paths must fit 107 bytes
    port = 6400 + os.getpid() % 500
    start = (f"mount --bind {out} {out} && mount -o remount,bind,ro {out} && "
             f"{RAY_CLI} start --head --port {port} --num-cpus 2 "
             f"--temp-dir {temp} --include-dashboard false --disable-usage-stats")
    env = dict(_env(), RAY_ADDRESS="", GUIDING_TEST_RESULTS=str(out))   # the raylet's workers inherit it
    proc = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", start], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    try:
        extra = ', {method: "helpers.guides:WhereGuide", label: where}'
        cfg = tmp_path / "sweep.yaml"
        cfg.write_text(SWEEP.format(extra=extra).replace("methods: [pt, ppg", "methods: [pt"))
        run = subprocess.run([sys.executable, "-m", "harness", "run", str(cfg), "--out", str(out / "sweep"),
                              "--quiet", "--no-report", "--executor", "ray"], cwd=ROOT,
                             env=dict(_env(), RAY_ADDRESS=f"127.0.0.1:{port}"), capture_output=True, text=True,
                             timeout=900)
        assert run.returncode == 0, run.stderr[-2000:]
    finally:
        subprocess.run([RAY_CLI, "stop", "--force"], env=env, capture_output=True, timeout=120)
        shutil.rmtree(temp, ignore_errors=True)
    cells = _cells(out / "sweep")
    assert len(cells) == 4
    import json
    where = [json.loads(r["guide_summary"]) for r in cells.values() if r["method"] == "where"]
    assert len(where) == 2
    for w in where:
        assert not w["results_writable"], w            # the worker could not have written a cell
        assert not w["cwd"].startswith(ROOT), w         # it ran Ray's copy of the code, not the checkout


@needs_ray
def test_a_dependency_missing_on_the_workers_is_one_error_line_not_a_hang(tmp_path):
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(SWEEP.format(extra=', {method: "helpers.guides:MissingDependencyGuide", label: missing}')
                   .replace("methods: [pt, ppg", "methods: [pt"))
    t0 = time.time()
    proc = _run(cfg, tmp_path / "ray", "--executor", "ray", timeout=300)
    assert proc.returncode == 1 and time.time() - t0 < 300, proc.stderr[-2000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "2 cell(s) failed" in errors[0] and "a_package_no_node_has" in errors[0], errors
    assert "Traceback" not in proc.stderr
    assert len(_cells(tmp_path / "ray")) == 2          # PT's cells finished and were stored


def test_a_method_whose_dependency_is_missing_here_is_one_line_before_any_work(tmp_path):
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(SWEEP.format(extra=', {method: "helpers.guides:MissingDependencyGuide", label: missing, '
                                      'config: {missing: always}}'))
    proc = _run(cfg, tmp_path / "out")
    assert robust.one_error_line(proc) == "", proc.stderr[-2000:]
    assert "method 'missing' cannot be created here" in proc.stderr and "a_package_no_node_has" in proc.stderr
    assert not (tmp_path / "out").exists()
