"""CI regression on relMSE: a small fixed-seed config and a thresholds file per (scene, method).

A CI run is deterministic for its fixed seeds on one machine, but not across machines: float results
differ in the last bits between CPUs (AVX2 or AVX-512 code paths in PyTorch and Dr.Jit, thread counts,
the project's C kernels or PyTorch's reference), and a training run amplifies that into another guide.
On an AMD EPYC (AVX2) a CI seed of cornell-glossy/df-l-nc trained to relMSE 0.129 where the Intel
AVX-512 machine the old thresholds came from gave a value under their 0.107. Two things follow:

* thresholds (``make thresholds``) come from ``--seeds`` seeds disjoint from the CI config's (base seed
  1000+), each run under every code path of :data:`CODE_PATHS`: the default, the C kernels off, one
  thread, and PyTorch's and MKL's generic (non-vector) kernels. Each changes the order of float
  operations as another CPU does, on any machine. threshold = max(mean + max(3·std, 0.25·mean),
  1.5·max) over all those values, a bound for single draws. The paths move the chaotic trainings
  (DF-L's and DF-N's relMSE by up to 1.9x for one seed) and the others by 3 % at most;
* a CPU may still differ in a way none of the paths reproduces (the DF-L-NC seed above), and at the
  CI's budget a neural method's relMSE is heavy-tailed, so :func:`check` gates the *median* over the
  CI run's seeds, not each seed.

A real regression (a biased estimator, a lost MIS weight) raises every seed, by far more than this
margin. ``check`` fails naming the cell, the seeds' values, the threshold and the excess, and fails on
any non-finite pixel.
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from harness.experiment import sweep
from harness import files
from harness.experiment import config
from harness.errors import UserError

MARGIN_STD = 3.0
MARGIN_REL = 0.25
MARGIN_MAX = 1.5
THRESHOLD_SEED_BASE = 1000

# Environments that change the order of float operations the way another machine does. Each is set
# before the process starts (PyTorch and MKL read them at load time), so every path but the default
# runs in a child process.
CODE_PATHS = {
    "default": {},
    "native-off": {"PATHGUIDE_NATIVE": "0"},               # PyTorch's row updates instead of the C kernels
    "one-thread": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},   # another split of the reductions
    "generic-isa": {"ATEN_CPU_CAPABILITY": "default",       # PyTorch's non-vector kernels
                    "MKL_ENABLE_INSTRUCTIONS": "SSE4_2", "ONEDNN_MAX_CPU_ISA": "SSE41"},
}


def thresholds_path(config_path: str) -> str:
    base, _ = os.path.splitext(config_path)
    return base + "-thresholds.yaml"


def threshold_experiment(config_path: str, seeds: int, only: list | None = None):
    """The config with its threshold seeds (disjoint from the CI run's) and, with ``only``, just those
    methods (labels); an unknown label is one clear error."""
    exp = config.load(config_path)
    if only:
        labels = {m.label for m in exp.methods}
        unknown = sorted(set(only) - labels)
        if unknown:
            raise UserError(f"--methods: {', '.join(unknown)} not in {config_path} (it has {', '.join(sorted(labels))})")
        exp.methods = [m for m in exp.methods if m.label in only]
    exp.base_seed, exp.runs = THRESHOLD_SEED_BASE + exp.base_seed, seeds
    exp.name = exp.name + "-thresholds"
    return exp


def run_threshold_seeds(config_path: str, seeds: int, out: str, only: list | None = None) -> str:
    """Run the threshold seeds of ``config_path`` into ``out`` (resumable); returns the folder."""
    return sweep.run_experiment(threshold_experiment(config_path, seeds, only), out, quiet=True)


def _run_code_path(name: str, config_path: str, seeds: int, out: str, only: list | None) -> str:
    if not CODE_PATHS[name]:
        return run_threshold_seeds(config_path, seeds, out, only)
    env = dict(os.environ, **CODE_PATHS[name])
    cmd = [sys.executable, "-m", "harness.checks.regress", config_path, str(seeds), out] + list(only or [])
    done = subprocess.run(cmd, env=env, cwd=config.ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise RuntimeError(f"threshold seeds under code path '{name}' failed: {last}")
    return out


def derive_thresholds(config_path: str, seeds: int = 6, out: str | None = None, only: list | None = None,
                      code_paths: tuple = tuple(CODE_PATHS), work: str | None = None) -> str:
    """Derive the thresholds file of ``config_path`` from ``seeds`` seeds under every code path.
    ``only``: re-derive just these methods (e.g. one that landed) and keep every other entry of the
    existing file as it is. The runs go to ``work``/<code path>/ (default results/<name>-thresholds/;
    resumable)."""
    import pandas as pd
    import yaml
    exp = threshold_experiment(config_path, seeds, only)   # checks ``only`` before anything runs
    unknown = sorted(set(code_paths) - set(CODE_PATHS))
    if unknown:
        raise UserError(f"unknown code path(s) {', '.join(unknown)}; known: {', '.join(CODE_PATHS)}")
    path = out or thresholds_path(config_path)
    kept = {}
    if only:
        kept = load_thresholds(path) if os.path.isfile(path) else {}
        kept = {scene: {m: v for m, v in cells.items() if m not in only} for scene, cells in kept.items()}
    base = work or os.path.join(config.ROOT, "results", exp.name)
    frames = []
    for name in code_paths:
        folder = _run_code_path(name, config_path, seeds, os.path.join(base, name), only)
        frames.append(pd.read_csv(os.path.join(folder, "runs.csv")).assign(code_path=name))
    runs = pd.concat(frames, ignore_index=True)
    table = kept
    for (scene, method), g in runs.groupby(["scene", "method"]):
        v = g["relmse"].to_numpy(dtype=float)
        mean, std = float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0
        # the code paths' own spread: per seed, the largest over the smallest relMSE among the paths
        per_seed = g.groupby("seed")["relmse"].agg(["max", "min"])
        table.setdefault(scene, {})[method] = {
            "threshold": float(max(mean + max(MARGIN_STD * std, MARGIN_REL * mean), MARGIN_MAX * v.max())),
            "mean": mean, "std": std, "max": float(v.max()),
            "seeds": int(g["seed"].nunique()), "code_paths": int(g["code_path"].nunique()),
            "code_path_spread": float((per_seed["max"] / per_seed["min"]).max())}
    header = (f"# relMSE thresholds for {os.path.basename(config_path)}: max(mean + max({MARGIN_STD}*std, "
              f"{MARGIN_REL}*mean), {MARGIN_MAX}*max) over {seeds} seeds (base seed {THRESHOLD_SEED_BASE}+) "
              f"x code paths {', '.join(code_paths)} (harness/checks/regress.py); code_path_spread: the largest "
              f"ratio of one seed's relMSE between code paths. Regenerate with `make thresholds`\n")
    files.write_atomic(path, header + yaml.safe_dump(table, sort_keys=True))
    return path


def check(runs, thresholds: dict) -> list[str]:
    """Failure messages (empty when every (scene, method) is within its threshold and every cell finite).

    The gate is the *median* relMSE over the CI run's seeds, not each seed: at the CI's tiny budget a
    neural method's relMSE is heavy-tailed (DF-L-NC on cornell-glossy over 40 seeds: median 0.05,
    but 0.134, 0.220 and 1.244 among them), and another CPU's last bits are another draw from it, so
    a per-seed gate fails somewhere sooner or later. The median of three exceeds the threshold only
    where two of the three draws do, while a real regression (a biased estimator, a lost MIS weight)
    raises every seed. Any non-finite pixel fails its cell on its own."""
    failures = []
    for r in runs.itertuples():
        if r.status != "ok":
            failures.append(f"{r.scene}/{r.method} seed {r.seed}: {r.n_nan_pixels} NaN and {r.n_inf_pixels} Inf pixels")
    for (scene, method), g in runs.groupby(["scene", "method"], sort=False):
        limit = thresholds.get(scene, {}).get(method)
        if limit is None:
            failures.append(f"{scene}/{method}: no threshold (run `make thresholds`)")
            continue
        t, values = limit["threshold"], g["relmse"].to_numpy(dtype=float)
        median = float(np.median(values)) if np.all(np.isfinite(values)) else float("nan")
        if not np.isfinite(median) or median > t:
            seeds = ", ".join(f"{s} ({v:.5g})" for s, v in zip(g["seed"], values))
            failures.append(f"{scene}/{method}: median relMSE {median:.5g} over seeds {seeds} > threshold {t:.5g} "
                            f"(over by {100 * (median / t - 1):.1f}%)")
    return failures


def load_thresholds(path: str) -> dict:
    import yaml
    if not os.path.isfile(path):
        raise UserError(f"thresholds file {path} does not exist (run `make thresholds`)")
    with open(path) as fh:
        return yaml.safe_load(fh) or {}


if __name__ == "__main__":   # a code path's child process: CONFIG SEEDS OUT [METHOD ...]
    run_threshold_seeds(sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4:] or None)
