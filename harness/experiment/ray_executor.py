"""Sweeps on Ray (``executor: ray`` / ``python -m harness run --executor ray``): one Ray task per
(scene, method, seed) cell, the cluster doing the scheduling.

* **Cluster**: ``executor.address`` or ``--ray-address``, else ``RAY_ADDRESS``, else a local cluster
  started for the sweep (``ray.init()`` on this machine's cores).
* **No shared file system**: the code travels with the job (Ray's ``runtime_env`` working directory: the
  checkout without ``.git``, ``.venv`` and ``results``), so a node needs only the Python dependencies;
  the paths of the driver's ``sys.path`` inside the checkout travel as relative ``PYTHONPATH`` entries.
  A task never sees the results folder: a cell task returns its row, convergence, image and its node's
  provenance through the object store, and the driver stores the cell (atomically, as the local executor
  does) when it arrives. A scene's reference is the driver's cached one (sent to the cells once, by
  object reference), or rendered by a task that returns it for the driver to cache.
* **Failures**: a task that raises, or whose worker dies, is retried once; if it fails again it is
  reported with its error and the sweep goes on (the command then exits with status 1, the tables
  holding the rest). Killing the driver and rerunning skips every cell already stored, as locally.
* **Resources**: a task declares ``cpus_per_cell`` CPUs (default 1) and uses as many Dr.Jit and torch
  threads, plus one GPU with a CUDA variant. Cells that share a node share its memory bandwidth;
  equal-time numbers are fair when a node runs one cell at a time (``cpus_per_cell`` = the node's
  cores), which the progress line says.

Ray is optional (``pip install -e .[ray]``); without it ``--executor ray`` is one error line.
"""
from __future__ import annotations

import os
import sys
import time

from harness.errors import UserError


def import_ray():
    try:
        import ray
    except ImportError:
        raise UserError("executor 'ray' needs Ray: pip install -e '.[ray]' (or pip install ray)") from None
    return ray


def _threads(n: int) -> None:
    import drjit as dr
    dr.set_thread_count(n)
    try:
        import torch
        torch.set_num_threads(n)
    except ImportError:
        pass


def _reference_task(exp, spec, max_depth):
    """Render a scene's reference on a worker and return it (image, metadata); nothing is written."""
    from harness.experiment.reference import render_reference
    from harness.render import backend, loading
    backend.init(exp.variant)
    scene, desc = loading.load(spec, exp.width, exp.height, exp.scale)
    return render_reference(scene, desc, max_depth, exp.reference_spp)


#: the worker process's warm-up record: a Ray worker runs cell after cell of one sweep, like the local
#: sweep loop, and must not recompile what its previous cell compiled (one per worker process)
_WORKER_WARMUP = None


class _Attempts:
    """Counts the starts of every cell task (a Ray actor): a task whose worker died is started again by
    Ray without telling the driver, which reads these counts to say which cells were retried."""

    def __init__(self):
        self.starts = {}

    def start(self, key: str) -> int:
        self.starts[key] = self.starts.get(key, 0) + 1
        return self.starts[key]

    def retried(self) -> dict:
        return {k: n - 1 for k, n in self.starts.items() if n > 1}


def cpus_per_cell(ray, exp) -> int:
    """CPUs a cell task reserves: the config's ``cpus_per_cell``; by default 1 under an spp budget (cells
    pack, their numbers do not depend on time) and, under a time budget, the smallest node's CPU count,
    so that no two timed cells share a node's cores and memory bandwidth."""
    if "cpus_per_cell" in exp.executor:
        return int(exp.executor["cpus_per_cell"])
    if exp.budget_kind != "seconds":
        return 1
    sizes = [int(n["Resources"].get("CPU", 0)) for n in ray.nodes() if n.get("Alive") and n["Resources"].get("CPU")]
    return max(min(sizes), 1) if sizes else 1


def _attempts_actor(ray):
    """The start counter, on the head node (Ray's ``node:__internal_head__`` resource): the one node a
    sweep cannot lose without losing the cluster."""
    return ray.remote(_Attempts).options(num_cpus=0, resources={"node:__internal_head__": 0.001}).remote()


def _cell_task(exp, spec, m, seed, key, reference, threads, attempts):
    """Run one cell on a worker; returns what the driver stores (the worker writes nothing)."""
    import ray

    from harness.experiment import cell, provenance, store
    from harness.render import backend, loading
    try:
        ray.get(attempts.start.remote(key))
    except Exception:  # noqa: BLE001 - bookkeeping only: a lost counter must not fail the cell
        pass
    global _WORKER_WARMUP
    _WORKER_WARMUP = _WORKER_WARMUP or cell.Warmup()
    backend.init(exp.variant)
    _threads(threads)
    scene, _ = loading.load(spec, exp.width, exp.height, exp.scale)
    row, conv, image = cell.run_cell(exp, scene, reference[0], m, seed, warmup=_WORKER_WARMUP)
    return {"row": row, "convergence": conv, "image": image, "provenance": provenance.provenance(),
            "node": f"{store.node_name()} ({ray.get_runtime_context().get_node_id()[:8]})", "cwd": os.getcwd()}


def portable_path(spec: str) -> str:
    """A scene file inside the checkout as a path relative to it (the workers' working directory is a
    copy of the checkout elsewhere); a built-in name or a file outside the checkout as it is (such a
    file must exist at that path on every node)."""
    from harness.experiment.config import ROOT
    if os.path.isabs(spec) and os.path.abspath(spec).startswith(ROOT + os.sep):
        return os.path.relpath(spec, ROOT)
    return spec


def runtime_env(root: str) -> dict:
    """The job's code and import path for the workers: the checkout (minus what is not code) as the
    working directory, the driver's ``sys.path`` entries inside it as relative ``PYTHONPATH`` entries."""
    inside = []
    for entry in sys.path:
        full = os.path.abspath(entry or ".")
        if full == root or full.startswith(root + os.sep):
            rel = os.path.relpath(full, root)
            if rel not in inside:
                inside.append(rel)
    return {"working_dir": root, "excludes": [".git", ".venv", "results", "wheels", "**/__pycache__", "*.exr", "*.whl",
                                            ".ray*"],
            "env_vars": {"PYTHONPATH": os.pathsep.join(inside)}}


def _connect(ray, exp):
    from harness.experiment.config import ROOT
    address = exp.executor.get("address") or os.environ.get("RAY_ADDRESS")
    kwargs = dict(runtime_env=runtime_env(ROOT), log_to_driver=False, include_dashboard=False,
                  logging_level="ERROR", configure_logging=True)
    if address:
        ray.init(address=address, **kwargs)
    else:  # a local cluster for this sweep: a small object store (cells pass their images, MBs each)
        ray.init(object_store_memory=512 * 2 ** 20, **kwargs)
    return address or "local"


def run_cells(exp, out: str, todo: list, max_depth: int, quiet: bool) -> list[tuple[str, str]]:
    """Run the ``todo`` cells (tuples as :func:`harness.experiment.sweep.run_experiment` builds them) as Ray tasks;
    returns (cell, error) for the cells that failed twice."""
    from tqdm import tqdm
    ray = import_ray()
    if not todo:
        return []
    started_here = not ray.is_initialized()
    where = _connect(ray, exp) if started_here else "existing"
    try:
        cpus = cpus_per_cell(ray, exp)
        gpus = 1 if _cuda_variant() else 0
        reference_task = ray.remote(_reference_task)
        cell_task = ray.remote(_cell_task).options(num_cpus=cpus, num_gpus=gpus, max_retries=1, retry_exceptions=True)
        references = _references(ray, exp, todo, max_depth, reference_task.options(num_cpus=cpus, num_gpus=gpus))
        attempts = _attempts_actor(ray)
        jobs = {}
        for spec, _, desc, _, m, run, seed, key in todo:
            ref = cell_task.remote(exp, portable_path(spec), m, seed, key, references[desc["name"]][0], cpus, attempts)
            jobs[ref] = (f"{desc['name']} {m.label} seed {seed}", desc, m, run, seed, key)
        total_cpus = int(ray.cluster_resources().get("CPU", 1))
        if not quiet:
            print(f"{exp.name}: {len(todo)} cells on Ray ({where}, {total_cpus} CPUs, {cpus} per cell"
                  f"{'; cells share nodes: equal-time costs include that' if total_cpus > cpus else ''})",
                  file=sys.stderr, flush=True)
        failed = _wait_all(ray, jobs, references, exp, out, cpus, total_cpus, quiet, tqdm)
        try:
            retried = ray.get(attempts.retried.remote())
        except Exception:  # noqa: BLE001
            retried = {}
            print(f"warning: {exp.name}: the count of cell starts was lost; cannot tell which cells were retried",
                  file=sys.stderr)
        if retried:   # always said, quiet or not: a retried cell's time includes nothing of its lost attempt
            names = {job[-1]: job[0] for job in jobs.values()}
            print(f"{exp.name}: {len(retried)} cell(s) started again (their worker died, or they raised): "
                  + ", ".join(f"{names.get(k, k)} ({n}x)" for k, n in sorted(retried.items())), file=sys.stderr, flush=True)
    finally:
        if started_here:
            ray.shutdown()
    return failed


def _references(ray, exp, todo, max_depth: int, reference_task) -> dict:
    """Per scene: (object reference of (image, metadata) for the cells, a callable giving the metadata
    on the driver). The driver's cache or the given EXR where they have it; else a worker renders it
    and the driver caches what comes back, before any cell of the scene is stored."""
    from harness.experiment import reference
    from harness.files import read_exr
    out = {}
    for spec, scene, desc, given, *_ in todo:
        if desc["name"] in out:
            continue
        if given:
            found = (read_exr(given)[0], {"spp": None, "path": given})
        else:
            found, _ = reference.cached_reference(scene, desc, max_depth, exp.reference_spp)
        if found is not None:
            out[desc["name"]] = (ray.put(found), lambda found=found: found[1])
            continue
        pending = reference_task.remote(exp, portable_path(spec), max_depth)
        stored = {}

        def meta(pending=pending, scene=scene, desc=desc, stored=stored):
            if not stored:
                image, m = ray.get(pending)
                reference.store_reference(scene, desc, max_depth, image, m)
                stored["meta"] = m
            return stored["meta"]
        out[desc["name"]] = (pending, meta)
    return out


def _wait_all(ray, jobs: dict, references: dict, exp, out: str, cpus: int, total_cpus: int, quiet: bool, tqdm):
    """Collect the cells as they finish and store each one here, on the driver; returns the failures."""
    from harness.experiment import provenance
    from harness.experiment.cell import cell_line
    from harness.experiment.store import store_cell
    git = provenance.provenance()["git"]   # the code the workers run is this checkout's
    pending, failed = list(jobs), []
    bar = tqdm(total=len(pending), desc=f"{exp.name} (ray)", unit="cell", disable=quiet, leave=False, file=sys.stderr)
    t0 = time.time()
    while pending:
        ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
        for ref in ready:
            name, desc, m, run, seed, key = jobs[ref]
            try:
                res = ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - reported, the sweep goes on
                cause = getattr(exc, "cause", None) or exc
                message = f"{type(cause).__name__}: {str(cause).strip().splitlines()[-1][:160] if str(cause).strip() else ''}"
                failed.append((name, message))
                print(f"warning: cell {name} failed twice: {message}", file=sys.stderr, flush=True)
            else:
                ref_meta = references[desc["name"]][1]()
                row = store_cell(out, exp, desc, m, run, seed, key, res["row"], res["convergence"], res["image"],
                                 ref_meta, {**res["provenance"], "git": git}, node=res["node"])
                if not quiet:
                    tqdm.write(cell_line(desc["name"], m.label, seed, row) + f" on {res['node']}", file=sys.stderr)
            bar.update(1)
        running = min(len(pending), max(1, total_cpus // cpus))
        bar.set_postfix_str(f"running {running}, queued {len(pending) - running}, {time.time() - t0:.0f} s")
    bar.close()
    return failed


def _cuda_variant() -> bool:
    from harness.render import backend
    return backend.variant().startswith("cuda")
