"""relMSE against the budget: ``python -m harness curve CONFIG --spp 64 128 ... 4096``.

One experiment's convergence plot (``plots/*_convergence.png``) shows snapshots of *one* run, whose
guides trained on the first share of *its* budget. Whether a guide overtakes PT "with more samples" is
a different question: every budget needs its own run, with training scaled to it. This command runs the
config once per budget (each run is an ordinary, resumable experiment folder ``<out>/spp-<N>``, or
``seconds-<S>``, with its own tables) and then writes, into ``<out>``:

* ``curve.csv``: per scene, method and budget the mean, sample std, min and max of relMSE over runs,
  the mean time per run and spp reached, the paired per-seed ratio to PT with its 95 % t-interval
  (methods share seeds, see ``metrics.paired_log_ratio``) and the lost-sample counts;
* ``curve.md``: relMSE (mean ± std) with budgets as rows and methods as columns, and per method the
  budget from which it beats PT (below PT's mean at that budget and at every larger one measured;
  "overtakes" where the paired interval also lies below 1 at each of them), or that it does not up to
  the largest budget;
* ``plots/<scene>_curve.png``: log-log relMSE against the budget, mean over runs with a min..max band,
  and the 1/N slope of an unbiased Monte Carlo estimator through PT's first point for orientation.

Every budget is validated (one config load each) before any rendering starts.
"""
from __future__ import annotations

import glob
import math
import os

import numpy as np

from harness.errors import UserError
from harness.files import write_atomic


def budget_folder(kind: str, amount: float) -> str:
    return f"{kind}-{amount:g}"


def budget_folders(root: str) -> list[str]:
    """The budget folders of a curve's ``root`` (``spp-<N>`` or ``seconds-<S>`` with cells), smallest
    budget first."""
    found = []
    for kind in ("spp", "seconds"):
        for path in glob.glob(os.path.join(glob.escape(root), f"{kind}-*", "cells")):
            try:
                found.append((kind, float(os.path.basename(os.path.dirname(path))[len(kind) + 1:]), os.path.dirname(path)))
            except ValueError:
                continue
    return [path for _, _, path in sorted(found)]


def load_all(config_path: str, kind: str, budgets, overrides: dict) -> list:
    """One validated experiment per budget (config errors before any work), smallest budget first."""
    from harness.experiment import config
    if not budgets:
        raise UserError("curve needs at least one budget (--spp N ... or --seconds S ...)")
    values = sorted(set(budgets))
    if len(values) < 2:
        raise UserError(f"a curve needs at least two different budgets, got {list(budgets)}")
    if "budget" in overrides:
        raise UserError("curve sets the budget itself (--spp / --seconds); do not pass --set budget=...")
    # each spp budget keeps the config's spp checkpoints that fit in it (time budgets have their own
    # defaults per budget; explicit checkpoints_seconds past a budget are an error)
    given = config.load(config_path, {**overrides, "budget": {kind: values[-1]}}).checkpoints_spp if kind == "spp" else []

    def at(b):
        if not given:
            return {**overrides, "budget": {kind: b}}
        metrics = {**overrides.get("metrics", {}), "checkpoints_spp": [c for c in given if c <= b]}
        return {**overrides, "budget": {kind: b}, "metrics": metrics}
    return [(b, config.load(config_path, at(b))) for b in values]


def run_curve(config_path: str, kind: str, budgets, overrides: dict, out: str | None = None,
              quiet: bool = False) -> str:
    """Run (or resume) the config at every budget, then write the curve files; returns the folder."""
    from harness.experiment import config, sweep
    from harness.report.write import write_report
    experiments = load_all(config_path, kind, budgets, overrides)
    root = os.path.abspath(out or os.path.join(config.ROOT, "results", experiments[0][1].name + "-curve"))
    if os.path.exists(root) and not os.path.isdir(root):
        raise UserError(f"curve output {root} exists and is not a folder")
    for amount, exp in experiments:
        folder = sweep.run_experiment(exp, os.path.join(root, budget_folder(kind, amount)), quiet=quiet)
        write_report(folder)
    paths = write_curve(root, [os.path.join(root, budget_folder(kind, b)) for b, _ in experiments])
    print(f"curve: {paths['md']} (.csv), plots: {', '.join(paths['plots'])}")
    return root


def summarize_budgets(folders) -> "pandas.DataFrame":
    """The rows of ``curve.csv`` from the budget folders' cells."""
    import pandas as pd
    from harness.experiment.store import collect_tables
    from harness.report import tables
    rows = []
    for folder in folders:
        runs, _ = collect_tables(folder)
        if runs.empty:
            continue
        _, order = tables.order(folder, runs)  # the config's method order, in every budget's rows
        runs = runs.assign(_m=runs.method.map(order.index)).sort_values("_m", kind="stable")
        for (scene, method), g in runs.groupby(["scene", "method"], sort=False):
            rel = g["relmse"].astype(float).to_numpy()
            finite = rel[np.isfinite(rel)]
            row = {"scene": scene, "method": method, "budget_kind": g["budget_kind"].iloc[0],
                   "budget": float(g["budget"].iloc[0]), "runs": int(len(g)),
                   "relmse": float(finite.mean()) if finite.size else math.nan,
                   "relmse_std": float(finite.std(ddof=1)) if finite.size > 1 else math.nan,
                   "relmse_min": float(finite.min()) if finite.size else math.nan,
                   "relmse_max": float(finite.max()) if finite.size else math.nan,
                   "seconds": float(g["seconds"].astype(float).mean()),
                   "spp": float(g["spp"].astype(float).mean()),
                   "n_nonfinite_samples": int(tables.column(g, "n_nonfinite_samples", 0).sum()),
                   "records_dropped": sum(tables.dropped_sum(g).values())}
            pair = tables.paired_ratios(runs, scene, method, "pt") if method != "pt" and "pt" in set(runs.method) else None
            row.update({"ratio_pt": pair["ratio"] if pair else math.nan, "ratio_pt_lo": pair["lo"] if pair else math.nan,
                        "ratio_pt_hi": pair["hi"] if pair else math.nan})
            rows.append(row)
    if not rows:
        raise UserError(f"no finished runs in {', '.join(folders)}")
    return pd.DataFrame(rows).sort_values(["scene", "budget"], kind="stable").reset_index(drop=True)


def crossover(df, scene: str, method: str, base: str = "pt") -> str:
    """Where ``method`` beats ``base`` in ``scene``: the smallest budget from which its mean relMSE is
    below the base's at every larger measured budget too ("overtakes" if, at all of them, the paired
    95 % interval of the ratio also lies below 1), else "not up to <largest budget>"."""
    a = df[(df.scene == scene) & (df.method == method)].set_index("budget")
    b = df[(df.scene == scene) & (df.method == base)].set_index("budget")
    budgets = sorted(set(a.index) & set(b.index))
    if not budgets:
        return "–"
    below = [bool(a.at[x, "relmse"] < b.at[x, "relmse"]) for x in budgets]
    sure = [bool(a.at[x, "ratio_pt_hi"] < 1.0) for x in budgets]
    for i in range(len(budgets)):
        if all(below[i:]):
            word = "overtakes" if all(sure[i:]) else "below in the mean (within noise somewhere)"
            return f"{word} from {budgets[i]:g}"
    return f"not up to {budgets[-1]:g}"


def write_curve(root: str, folders) -> dict:
    df = summarize_budgets(folders)
    os.makedirs(os.path.join(root, "plots"), exist_ok=True)
    paths = {"csv": os.path.join(root, "curve.csv"), "md": os.path.join(root, "curve.md")}
    write_atomic(paths["csv"], df.to_csv(index=False))
    kind = df["budget_kind"].iloc[0]
    lines = []
    for scene in dict.fromkeys(df.scene):
        d = df[df.scene == scene]
        methods = list(dict.fromkeys(d.method))
        lines += [f"# {scene}: relMSE against the {kind} budget (one run per budget and seed)", "",
                  f"| {kind} | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
        for budget in sorted(set(d.budget)):
            cells = []
            for m in methods:
                r = d[(d.method == m) & (d.budget == budget)]
                if r.empty:
                    cells.append("–")
                    continue
                r = r.iloc[0]
                lost = "‡" if r.n_nonfinite_samples or r.records_dropped else ""
                ratio = "" if m == "pt" or not np.isfinite(r.ratio_pt) else (
                    f" [{r.ratio_pt:.2f}x PT" + (f", {r.ratio_pt_lo:.2f}–{r.ratio_pt_hi:.2f}]"
                                                 if np.isfinite(r.ratio_pt_lo) else "]"))
                cells.append(f"{r.relmse:.4g}{lost} ± {r.relmse_std:.2g} (R={r.runs}, {r.seconds:.1f} s){ratio}")
            lines.append(f"| {budget:g} | " + " | ".join(cells) + " |")
        lines += ["", "Against PT (mean relMSE below PT's at this budget and every larger one; \"overtakes\": "
                  "the paired per-seed 95 % interval of the ratio lies below 1 at each of them too):", ""]
        lines += [f"- {m}: {crossover(df, scene, m)}" for m in methods if m != "pt"]
        lines += ["", "‡ lost samples (non-finite contributions or dropped records); counts in curve.csv.", ""]
    write_atomic(paths["md"], "\n".join(lines))
    paths["plots"] = _plot(df, root)
    return paths


def _plot(df, root) -> list:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from harness.report.tables import save_png
    paths = []
    kind = df["budget_kind"].iloc[0]
    for scene in dict.fromkeys(df.scene):
        d = df[df.scene == scene]
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for m in dict.fromkeys(d.method):
            r = d[d.method == m].sort_values("budget")
            line, = ax.plot(r.budget, r.relmse, marker="o", ms=4, label=m)
            ax.fill_between(r.budget, r.relmse_min, r.relmse_max, color=line.get_color(), alpha=0.2)
        pt = d[d.method == "pt"].sort_values("budget")
        if len(pt):
            x0, y0 = float(pt.budget.iloc[0]), float(pt.relmse.iloc[0])
            xs = np.array(sorted(set(d.budget)), dtype=float)
            ax.plot(xs, y0 * x0 / xs, ls=":", color="gray", label="1/N through PT")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("samples per pixel (budget)" if kind == "spp" else "seconds (budget)")
        ax.set_ylabel("relMSE")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        ax.set_title(f"{scene}: relMSE against the budget (mean, band = min..max)")
        paths.append(save_png(fig, os.path.join(root, "plots", f"{scene}_curve.png")))
    return paths
