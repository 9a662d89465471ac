"""One experiment folder's report: its tables and plots (:mod:`harness.report.tables`), then its page
(:mod:`harness.report.page`), both from the cells in its store.

The page is drawn from the folder's EXR images; a published folder (:mod:`harness.report.publish`)
keeps its page and PNGs but not the EXRs, so where no EXR is stored and a page is, the page stays
as it was and only the tables are rewritten (from the cells, so they come out the same). A published
curve keeps no page in its budget folders: rewriting those draws none (``new_page=False``)."""
from __future__ import annotations

import glob
import os

from harness.errors import UserError
from harness.experiment.store import collect_tables
from harness.report import page, tables


def write_report(folder: str, new_page: bool = True) -> dict:
    """Write table.md/.csv/.tex, ranking.md, plots/*.png and report.html into ``folder``; returns their
    paths (``html``: None where ``new_page`` is False and neither an EXR nor a page is there). Runs stored before FLIP was measured get it first (:func:`page.backfill_flip`)."""
    runs, conv = collect_tables(folder)
    if runs.empty:
        raise UserError(f"no finished runs in {folder}")
    scenes, methods = tables.order(folder, runs)
    runs = page.backfill_flip(folder, runs)
    runs = runs.assign(_s=runs.scene.map(scenes.index), _m=runs.method.map(methods.index)).sort_values(
        ["_s", "_m", "seed"]).drop(columns=["_s", "_m"])
    paths, summary, floors = tables.write_tables(folder, runs, conv, scenes, methods)
    kept = os.path.join(folder, "report.html")
    has_images = bool(glob.glob(os.path.join(glob.escape(folder), "images", "*.exr")))
    if not has_images and os.path.isfile(kept):
        paths["html"] = kept
    elif not has_images and not new_page:
        paths["html"] = None
    else:
        paths["html"] = page.write_page(folder, runs, summary, scenes, methods, floors)
    return paths
