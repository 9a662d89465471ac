"""The store: ``results/<experiment>/cells/<key>.json``, one file per finished cell, written atomically.

Keyed by a hash of everything that affects its result; a rerun skips existing cells, so a sweep killed
at any moment resumes where it stopped. ``runs.csv`` and ``convergence.csv`` are rebuilt from the cells.
A cell file that does not parse or does not describe its own key (a disk error, a hand edit) is
reported with a warning and recomputed; the temporary files a killed process leaves behind (every
write goes to a ``.tmp-*`` file first and is renamed into place) are removed on resume. One sweep at a
time writes to a folder: a second one fails at once (an advisory lock, released even on SIGKILL).
"""
from __future__ import annotations

import json
import os
import sys

from harness.errors import UserError
from harness.experiment.probes import store_cell_view
from harness.experiment.row import CellId, CellRow
from harness.files import TMP_PREFIX, write_atomic, write_exr


def read_cell(path: str, key: str | None = None) -> tuple[dict | None, str]:
    """(the cell, "") or (None, why it is unusable): a cell file must parse as JSON and hold a row for
    its own key with a relMSE and a convergence list."""
    try:
        with open(path) as fh:
            cell = json.load(fh)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"unreadable ({type(exc).__name__}: {str(exc)[:80]})"
    if not isinstance(cell, dict) or not isinstance(cell.get("row"), dict) or not isinstance(cell.get("convergence"), list):
        return None, "not a cell (no row or convergence)"
    row = cell["row"]
    if key is not None and row.get("cell") != key:
        return None, f"holds cell {row.get('cell')!r}, not {key}"
    if not isinstance(row.get("relmse"), (int, float)) or "status" not in row:
        return None, "its row has no relmse or status"
    return cell, ""


def remove_partial_files(out: str) -> int:
    """Delete the ``.tmp-*`` files an interrupted process left in the experiment folder; their count."""
    n = 0
    for folder, _, files in os.walk(out):
        for name in files:
            if name.startswith(TMP_PREFIX):
                os.unlink(os.path.join(folder, name))
                n += 1
    return n


class SweepLock:
    """An exclusive advisory lock on ``<out>/.lock`` for the sweep's lifetime (the kernel drops it when
    the process dies, so a killed sweep never blocks its resume)."""

    def __init__(self, out: str):
        self.path = os.path.join(out, ".lock")
        self.fh = None

    def __enter__(self):
        import fcntl
        open(self.path, "a").close()  # held open read-only: a file open for writing would keep the
        self.fh = open(self.path)       # folder's file system from being remounted, and flock needs no write
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.fh.close()
            raise UserError(f"another sweep is writing to {os.path.dirname(self.path)}; wait for it or use --out") from None
        return self

    def __exit__(self, *exc):
        self.fh.close()


def node_name() -> str:
    import socket
    return socket.gethostname()


def store_cell(out, exp, desc, m, run, seed, key, result: CellRow, conv, image, ref_meta, prov,
               node: str | None = None) -> dict:
    """Write a finished cell: its image, snapshots, learned-distribution maps (if taken) and (last:
    the commit point of the cell) its JSON file, each atomically; the row is the cell's result with where and on what it ran
    (:class:`CellId`). Returns that flat row."""
    ident = CellId(cell=key, experiment=exp.name, scene=desc["name"], method=m.label, method_name=m.method, run=run,
                   seed=seed, budget_kind=exp.budget_kind, budget=exp.budget, training_fraction=exp.training_fraction,
                   width=int(image.shape[1]), height=int(image.shape[0]),
                   ref_spp=ref_meta.get("spp"), ref_floor=ref_meta.get("floor_relmse", float("nan")),
                   commit=prov["git"]["commit"], dirty=prov["git"]["dirty"], variant=prov["variant"],
                   device=prov["device"], mitsuba=prov["mitsuba"], drjit=prov["drjit"], python=prov["python"],
                   node=node or node_name(), executor=exp.executor.get("type", "local"))
    row = {**result.flat(), **ident.flat()}
    write_exr(os.path.join(out, "images", f"{desc['name']}_{m.label}_seed{seed}.exr"), image,
              {"cell": key, "scene": desc["name"], "method": m.label, "seed": seed, "spp": row["spp"]})
    for c in conv:
        snapshot = c.pop("image", None)
        if snapshot is not None:
            write_exr(os.path.join(out, "images", "snapshots", f"{desc['name']}_{m.label}_seed{seed}_spp{c['spp']}.exr"),
                      snapshot, {"cell": key, "spp": c["spp"], "seconds": c["seconds"]})
    store_cell_view(out, desc["name"], m.label, seed, result.probe_view)
    write_atomic(os.path.join(out, "cells", f"{key}.json"), json.dumps({"row": row, "convergence": conv}))
    return row


def cell_done(out: str, key: str) -> bool:
    path = os.path.join(out, "cells", f"{key}.json")
    if not os.path.exists(path):
        return False
    cell, why = read_cell(path, key)
    if cell is None:
        print(f"warning: cell file {path} is {why}; recomputing it", file=sys.stderr)
    return cell is not None


def collect_tables(out: str, keys: list[str] | None = None) -> tuple:
    """Rebuild runs.csv and convergence.csv from the cell files (only ``keys`` if given); a corrupt
    cell file is left out with a warning (a rerun of the sweep recomputes it)."""
    import pandas as pd
    folder = os.path.join(out, "cells")
    names = [f"{k}.json" for k in keys] if keys is not None else sorted(
        f for f in os.listdir(folder) if f.endswith(".json") and not f.startswith(TMP_PREFIX))
    rows, conv = [], []
    for name in names:
        path = os.path.join(folder, name)
        if not os.path.exists(path):
            continue
        cell, why = read_cell(path, name[:-len(".json")] if keys is not None else None)
        if cell is None:
            print(f"warning: cell file {path} is {why}; left out of the tables (rerun the sweep to recompute it)",
                  file=sys.stderr)
            continue
        rows.append(cell["row"])
        for c in cell["convergence"]:
            conv.append({"scene": cell["row"]["scene"], "method": cell["row"]["method"], "seed": cell["row"]["seed"],
                         "cell": cell["row"]["cell"], **c})
    runs, convergence = pd.DataFrame(rows), pd.DataFrame(conv)
    write_atomic(os.path.join(out, "runs.csv"), runs.to_csv(index=False))
    write_atomic(os.path.join(out, "convergence.csv"), convergence.to_csv(index=False))
    return runs, convergence
