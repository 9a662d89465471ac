"""Sweeps on Ray (``executor: ray`` / ``python -m harness run --executor ray``): one Ray task per
(scene, method, seed) cell, the cluster doing the scheduling.

* **Cluster**: ``executor.address`` or ``--ray-address``, else ``RAY_ADDRESS``, else a local cluster
  started for the sweep (``ray.init()`` on this machine's cores). Workers import the driver's code
  (its ``sys.path`` travels as ``PYTHONPATH``) and need the results folder on a file system they share
  with the driver (a local cluster always does).
* **Tasks**: every scene's reference is its own task (rendered or read once, passed by object
  reference to the cells that need it); a cell task loads the scene, runs :func:`harness.experiment.cell.run_cell`
  (the same schedule, timer and budget rule as the local executor; an equal-time budget is measured
  inside the task) and writes the cell through :func:`harness.experiment.store.store_cell`, atomically, with
  the node it ran on. A task declares ``cpus_per_cell`` CPUs (default 1) and uses as many Dr.Jit and
  torch threads, plus one GPU with a CUDA variant. Killing the driver and rerunning skips every cell
  already written, as locally.
* **Failures**: a task that raises is retried once; if it fails again it is reported with its error
  and the sweep goes on (the command then exits with status 1, the tables holding the rest).
* **Timing**: cells that share a node share its memory bandwidth; equal-time numbers are fair when a
  node runs one cell at a time (``cpus_per_cell`` = the node's cores), which the progress line says.

Ray is optional (``pip install -e .[ray]``); without it ``--executor ray`` is one error line.
"""
from __future__ import annotations

import os
import sys
import time

from harness.experiment import provenance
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


def _reference_task(exp, spec, given, max_depth):
    from harness.experiment.reference import reference_for
    from harness.render import backend, loading
    backend.init(exp.variant)
    scene, desc = (None, None) if given else loading.load(spec, exp.width, exp.height, exp.scale)
    return reference_for(exp, spec, scene, desc, given, max_depth)


#: the worker process's warm-up record: a Ray worker runs cell after cell of one sweep, like the local
#: sweep loop, and must not recompile what its previous cell compiled (one per worker process)
_WORKER_WARMUP = None


def _cell_task(exp, spec, m, run, seed, key, out, reference, threads):
    import ray

    from harness.experiment import cell, store
    from harness.render import backend, loading
    global _WORKER_WARMUP
    _WORKER_WARMUP = _WORKER_WARMUP or cell.Warmup()
    backend.init(exp.variant)
    _threads(threads)
    scene, desc = loading.load(spec, exp.width, exp.height, exp.scale)
    ref, ref_meta = reference
    row, conv, image = cell.run_cell(exp, scene, ref, m, seed, warmup=_WORKER_WARMUP)
    node = f"{store.node_name()} ({ray.get_runtime_context().get_node_id()[:8]})"
    row = store.store_cell(out, exp, desc, m, run, seed, key, row, conv, image, ref_meta, provenance.provenance(),
                           node=node)
    return {"scene": desc["name"], "label": m.label, "seed": seed, "row": {k: row[k] for k in
            ("relmse", "status", "spp", "seconds")}, "node": node}


def _connect(ray, exp):
    address = exp.executor.get("address") or os.environ.get("RAY_ADDRESS")
    env = {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    kwargs = dict(runtime_env={"env_vars": env}, log_to_driver=False, include_dashboard=False,
                  logging_level="ERROR", configure_logging=True)
    if address:
        ray.init(address=address, **kwargs)
    else:  # a local cluster for this sweep: a small object store (cells pass only small results)
        ray.init(object_store_memory=256 * 2 ** 20, **kwargs)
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
        cpus = int(exp.executor.get("cpus_per_cell", 1))
        gpus = 1 if _cuda_variant() else 0
        reference_task = ray.remote(_reference_task)
        cell_task = ray.remote(_cell_task).options(num_cpus=cpus, num_gpus=gpus, max_retries=1, retry_exceptions=True)
        references = {}
        for spec, _, desc, given, *_ in todo:
            if desc["name"] not in references:
                references[desc["name"]] = reference_task.options(num_cpus=cpus, num_gpus=gpus).remote(
                    exp, spec, given, max_depth)
        names = {}
        for spec, _, desc, _, m, run, seed, key in todo:
            names[cell_task.remote(exp, spec, m, run, seed, key, out, references[desc["name"]], cpus)] = \
                f"{desc['name']} {m.label} seed {seed}"
        total_cpus = int(ray.cluster_resources().get("CPU", 1))
        if not quiet:
            print(f"{exp.name}: {len(todo)} cells on Ray ({where}, {total_cpus} CPUs, {cpus} per cell"
                  f"{'; cells share nodes: equal-time costs include that' if total_cpus > cpus else ''})",
                  file=sys.stderr, flush=True)
        failed = _wait_all(ray, names, cpus, total_cpus, quiet, tqdm, exp.name)
    finally:
        if started_here:
            ray.shutdown()
    return failed


def _wait_all(ray, names: dict, cpus: int, total_cpus: int, quiet: bool, tqdm, label: str):
    pending, failed = list(names), []
    bar = tqdm(total=len(pending), desc=f"{label} (ray)", unit="cell", disable=quiet, leave=False, file=sys.stderr)
    t0 = time.time()
    while pending:
        ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
        for ref in ready:
            try:
                res = ray.get(ref)
                if not quiet:
                    from harness.experiment.cell import cell_line
                    tqdm.write(cell_line(res["scene"], res["label"], res["seed"], res["row"]) + f" on {res['node']}",
                               file=sys.stderr)
            except Exception as exc:  # noqa: BLE001 - reported, the sweep goes on
                cause = getattr(exc, "cause", None) or exc
                message = f"{type(cause).__name__}: {str(cause).strip().splitlines()[-1][:160] if str(cause).strip() else ''}"
                failed.append((names[ref], message))
                print(f"warning: cell {names[ref]} failed twice: {message}", file=sys.stderr, flush=True)
            bar.update(1)
        running = min(len(pending), max(1, total_cpus // cpus))
        bar.set_postfix_str(f"running {running}, queued {len(pending) - running}, {time.time() - t0:.0f} s")
    bar.close()
    return failed


def _cuda_variant() -> bool:
    from harness.render import backend
    return backend.variant().startswith("cuda")
