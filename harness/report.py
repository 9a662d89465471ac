"""Reports of an experiment folder: a Table-7-style relMSE table (Markdown, CSV, LaTeX), a ranking
summary and convergence plots, all from ``runs.csv`` / ``convergence.csv``.

Table shape (DF supplement Table 7): rows are scenes, columns methods; each cell is the mean relMSE
over runs with its sample standard deviation and the mean time per run; the lowest, second and third
lowest mean of a row are marked ¹ ² ³ (LaTeX: \\first{}, \\second{}, \\third{}). Cells whose runs had
non-finite pixels carry † and the footnote gives the counts.
"""
from __future__ import annotations

import os

import numpy as np

from harness import metrics
from harness.runner import collect_tables, write_atomic

MARKS = {0: "¹", 1: "²", 2: "³"}
TEX_MARKS = {0: "\\first", 1: "\\second", 2: "\\third"}


def summarize(runs):
    """One row per (scene, method): aggregates of relMSE and time, flags, rank within the scene."""
    import pandas as pd
    out = []
    for (scene, method), g in runs.groupby(["scene", "method"], sort=False):
        agg = metrics.aggregate(g["relmse"].to_numpy(dtype=float))
        bad = g[g["status"] != "ok"]
        out.append({"scene": scene, "method": method, "R": agg["R"], "relmse_mean": agg["mean"],
                    "relmse_std": agg["std"], "relmse_ci95": agg["ci95"], "relmse_median": agg["median"],
                    "relmse_min": agg["min"], "relmse_max": agg["max"],
                    "relmse_untrimmed_mean": float(g["relmse_untrimmed"].mean()), "mape_mean": float(g["mape"].mean()),
                    "mse_mean": float(g["mse"].mean()), "seconds_mean": float(g["seconds"].mean()),
                    "spp_mean": float(g["spp"].mean()), "n_runs_flagged": int(len(bad)),
                    "n_nan_pixels": int(g["n_nan_pixels"].sum()), "n_inf_pixels": int(g["n_inf_pixels"].sum())})
    df = pd.DataFrame(out)
    df["rank"] = df.groupby("scene")["relmse_mean"].rank(method="min").astype(int) - 1
    return df


def _cell(r, tex=False):
    spread = "–" if np.isnan(r.relmse_std) else f"{r.relmse_std:.2g}"
    value = f"{r.relmse_mean:.4g}"
    flag = "†" if r.n_runs_flagged else ""
    if tex:
        value = f"{TEX_MARKS[r['rank']]}{{{value}}}" if r["rank"] in TEX_MARKS else value
        dagger = "$^\\dagger$" if flag else ""
        return f"{value} $\\pm$ {spread}{dagger} ({r.seconds_mean:.1f}\\,s)"
    return f"{value}{MARKS.get(r['rank'], '')} ± {spread}{flag} ({r.seconds_mean:.1f} s)"


def write_report(folder: str) -> dict:
    """Write table.md/.csv/.tex, ranking.md and plots/*.png into ``folder``; returns their paths."""
    runs, conv = collect_tables(folder)
    if runs.empty:
        from harness.backend import UserError
        raise UserError(f"no finished runs in {folder}")
    scenes, methods = _order(folder, runs)
    runs = runs.assign(_s=runs.scene.map(scenes.index), _m=runs.method.map(methods.index)).sort_values(
        ["_s", "_m", "seed"]).drop(columns=["_s", "_m"])
    summary = summarize(runs)
    budget = f"{runs['budget_kind'].iloc[0]} budget {runs['budget'].iloc[0]:g}"
    R = int(summary["R"].max())
    definition = metrics.DEFINITION.replace("mean of R runs", f"mean of {R} runs")
    lines = [f"# {runs['experiment'].iloc[0]}: relMSE ({budget})", "",
             "| scene | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    tex = ["% \\newcommand{\\first}[1]{\\textbf{#1}} \\newcommand{\\second}[1]{\\underline{#1}} "
           "\\newcommand{\\third}[1]{\\textit{#1}}",
           "\\begin{tabular}{l" + "r" * len(methods) + "}", "\\toprule",
           "Scene & " + " & ".join(methods) + " \\\\", "\\midrule"]
    for scene in scenes:
        cells, tcells = [], []
        for method in methods:
            sel = summary[(summary.scene == scene) & (summary.method == method)]
            cells.append(_cell(sel.iloc[0]) if len(sel) else "–")
            tcells.append(_cell(sel.iloc[0], tex=True) if len(sel) else "--")
        lines.append(f"| {scene} | " + " | ".join(cells) + " |")
        tex.append(f"{scene} & " + " & ".join(tcells) + " \\\\")
    flagged = summary[summary.n_runs_flagged > 0]
    lines += ["", f"{definition}. ± is the sample standard deviation over runs; time per run in parentheses; "
              "¹ ² ³ mark the lowest, second and third lowest mean of a row."]
    if len(flagged):
        lines.append("† runs with non-finite pixels: " + "; ".join(
            f"{r.scene}/{r.method}: {r.n_runs_flagged} runs, {r.n_nan_pixels} NaN and {r.n_inf_pixels} Inf pixels"
            for r in flagged.itertuples()))
    tex += ["\\bottomrule", "\\end{tabular}", f"% {definition}"]
    paths = {"table_md": os.path.join(folder, "table.md"), "table_csv": os.path.join(folder, "table.csv"),
             "table_tex": os.path.join(folder, "table.tex"), "ranking": os.path.join(folder, "ranking.md")}
    write_atomic(paths["table_md"], "\n".join(lines) + "\n")
    write_atomic(paths["table_csv"], summary.to_csv(index=False))
    write_atomic(paths["table_tex"], "\n".join(tex) + "\n")
    write_atomic(paths["ranking"], _ranking(summary, methods, definition))
    paths["plots"] = _plots(conv, folder, scenes, methods)
    return paths


def _order(folder, runs):
    """Scenes and methods in the order the experiment's config lists them (then any others)."""
    scenes, methods = [], []
    path = os.path.join(folder, "config.resolved.yaml")
    if os.path.exists(path):
        import yaml
        with open(path) as fh:
            cfg = yaml.safe_load(fh) or {}
        scenes = [s if s in set(runs.scene) else os.path.splitext(os.path.basename(s))[0] for s in cfg.get("scenes", [])]
        methods = [m["label"] for m in cfg.get("methods", [])]
    scenes = [s for s in dict.fromkeys(scenes + list(runs.scene)) if s in set(runs.scene)]
    methods = [m for m in dict.fromkeys(methods + list(runs.method)) if m in set(runs.method)]
    return scenes, methods


def _ranking(summary, methods, definition) -> str:
    base = "pt" if "pt" in methods else methods[0]
    lines = ["# Ranking", "", f"| method | mean rank | wins | geometric mean of relMSE ratio vs {base} |", "|---|---|---|---|"]
    for method in methods:
        mine = summary[summary.method == method]
        ratios = []
        for r in mine.itertuples():
            b = summary[(summary.scene == r.scene) & (summary.method == base)]
            if len(b) and b.relmse_mean.iloc[0] > 0 and r.relmse_mean > 0:
                ratios.append(r.relmse_mean / b.relmse_mean.iloc[0])
        gm = float(np.exp(np.mean(np.log(ratios)))) if ratios else float("nan")
        lines.append(f"| {method} | {mine['rank'].mean() + 1:.2f} | {int((mine['rank'] == 0).sum())} | {gm:.3g} |")
    lines += ["", f"Ratios are of per-scene means; across scenes the geometric mean. {definition}.", ""]
    return "\n".join(lines)


def _plots(conv, folder, scenes, methods) -> list:
    import matplotlib
    import matplotlib.ticker
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(os.path.join(folder, "plots"), exist_ok=True)
    paths = []
    for scene in scenes:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for method in methods:
            c = conv[(conv.scene == scene) & (conv.method == method)]
            if c.empty:
                continue
            for ax, x in zip(axes, ("spp", "seconds")):
                # align runs at their common checkpoints: the k-th snapshot of every seed
                c = c.assign(k=c.groupby("seed").cumcount())
                g = c.groupby("k")
                xs, mean = g[x].mean(), g["relmse"].mean()
                lo, hi = g["relmse"].min(), g["relmse"].max()
                line, = ax.plot(xs, mean, marker="o", ms=3, label=method)
                ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2)
        for ax, x in zip(axes, ("samples per pixel", "seconds")):
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(x)
            ax.set_ylabel("relMSE")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.grid(True, which="both", alpha=0.3)
        axes[0].legend()
        fig.suptitle(f"{scene}: relMSE (mean over runs, band = min..max)")
        fig.tight_layout()
        path = os.path.join(folder, "plots", f"{scene}_convergence.png")
        fig.savefig(path + ".tmp.png", dpi=100)
        plt.close(fig)
        os.replace(path + ".tmp.png", path)
        paths.append(path)
    return paths
