"""CI regression on relMSE: a small fixed-seed config and a thresholds file per (scene, method).

Thresholds are derived (``make thresholds``) from ``--seeds`` independent seeds that are *not* the CI
config's seeds: threshold = max(mean + max(3·std, 0.25·mean), 1.5·max) of their relMSE (the max term:
PPG's and VAPG's relMSE at the tiny CI budget is heavy-tailed, so a few seeds underestimate its spread).
A CI run is deterministic for its fixed seeds on one backend, so the margin only has to absorb float
differences between machines and legitimate small changes; a real regression (a biased estimator, a
lost MIS weight) moves relMSE by far more. ``check`` fails naming the cell, its relMSE, the threshold
and by how much it is over, and also fails on any non-finite pixel.
"""
from __future__ import annotations

import os

import numpy as np

from harness import config, runner
from harness.backend import UserError

MARGIN_STD = 3.0
MARGIN_REL = 0.25
MARGIN_MAX = 1.5


def thresholds_path(config_path: str) -> str:
    base, _ = os.path.splitext(config_path)
    return base + "-thresholds.yaml"


def derive_thresholds(config_path: str, seeds: int = 6, out: str | None = None, only: list | None = None) -> str:
    """Derive the thresholds file of ``config_path``. ``only``: re-derive just these methods (e.g. one
    that landed) and keep every other entry of the existing file as it is."""
    import yaml
    exp = config.load(config_path)
    path = out or thresholds_path(config_path)
    kept = {}
    if only:
        labels = {m.label for m in exp.methods}
        unknown = sorted(set(only) - labels)
        if unknown:
            raise UserError(f"--methods: {', '.join(unknown)} not in {config_path} (it has {', '.join(sorted(labels))})")
        exp.methods = [m for m in exp.methods if m.label in only]
        kept = load_thresholds(path) if os.path.isfile(path) else {}
        kept = {scene: {m: v for m, v in cells.items() if m not in only} for scene, cells in kept.items()}
    exp.base_seed, exp.runs = 1000 + exp.base_seed, seeds  # seeds disjoint from the CI run's
    exp.name = exp.name + "-thresholds"
    folder = runner.run_experiment(exp, quiet=True)
    import pandas as pd
    runs = pd.read_csv(os.path.join(folder, "runs.csv"))  # this run's cells only, not stale ones in the folder
    table = kept
    for (scene, method), g in runs.groupby(["scene", "method"]):
        v = g["relmse"].to_numpy(dtype=float)
        mean, std = float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0
        table.setdefault(scene, {})[method] = {
            "threshold": float(max(mean + max(MARGIN_STD * std, MARGIN_REL * mean), MARGIN_MAX * v.max())),
            "mean": mean, "std": std,
            "seeds": len(v)}
    header = (f"# relMSE thresholds for {os.path.basename(config_path)}: max(mean + max({MARGIN_STD}*std, "
              f"{MARGIN_REL}*mean), {MARGIN_MAX}*max) over {seeds} seeds (base seed 1000+), regenerate with `make thresholds`\n")
    runner.write_atomic(path, header + yaml.safe_dump(table, sort_keys=True))
    return path


def check(runs, thresholds: dict) -> list[str]:
    """Failure messages (empty when every cell is within its threshold and finite)."""
    failures = []
    for r in runs.itertuples():
        if r.status != "ok":
            failures.append(f"{r.scene}/{r.method} seed {r.seed}: {r.n_nan_pixels} NaN and {r.n_inf_pixels} Inf pixels")
        limit = thresholds.get(r.scene, {}).get(r.method)
        if limit is None:
            failures.append(f"{r.scene}/{r.method}: no threshold (run `make thresholds`)")
            continue
        t = limit["threshold"]
        if not np.isfinite(r.relmse) or r.relmse > t:
            failures.append(f"{r.scene}/{r.method} seed {r.seed}: relMSE {r.relmse:.5g} > threshold {t:.5g} "
                            f"(over by {100 * (r.relmse / t - 1):.1f}%)")
    return failures


def load_thresholds(path: str) -> dict:
    import yaml
    if not os.path.isfile(path):
        raise UserError(f"thresholds file {path} does not exist (run `make thresholds`)")
    with open(path) as fh:
        return yaml.safe_load(fh) or {}
