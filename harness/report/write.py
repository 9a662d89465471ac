"""One experiment folder's report: its tables and plots (:mod:`harness.report.tables`), then its page
(:mod:`harness.report.page`), both from the cells in its store."""
from __future__ import annotations

from harness.errors import UserError
from harness.experiment.store import collect_tables
from harness.report import page, tables


def write_report(folder: str) -> dict:
    """Write table.md/.csv/.tex, ranking.md, plots/*.png and report.html into ``folder``; returns their
    paths. Runs stored before FLIP was measured get it first (:func:`page.backfill_flip`)."""
    runs, conv = collect_tables(folder)
    if runs.empty:
        raise UserError(f"no finished runs in {folder}")
    scenes, methods = tables.order(folder, runs)
    runs = page.backfill_flip(folder, runs)
    runs = runs.assign(_s=runs.scene.map(scenes.index), _m=runs.method.map(methods.index)).sort_values(
        ["_s", "_m", "seed"]).drop(columns=["_s", "_m"])
    paths, summary, floors = tables.write_tables(folder, runs, conv, scenes, methods)
    paths["html"] = page.write_page(folder, runs, summary, scenes, methods, floors)
    return paths
