"""Published results (``python -m harness publish``): the headline experiments, kept in git under
``results/published/<name>/``, with an index that says which of them still match the code.

**What is published.** ``configs/published.yaml`` lists the configs, one experiment each (the folder is
the config's ``name``), or one budget curve each (``{curve: CONFIG, spp: [...]}``: the config run once
per budget as ``harness curve`` runs it, into ``<name>-curve/spp-<N>/``, with ``curve.md``, ``curve.csv``
and the curve plot over them; :data:`CURVE_KEPT` is what git keeps of it). Publishing one runs its sweep into its folder (resumable: the store skips the
cells it has), moves the cell files no longer expected aside (``superseded/``) once every expected
cell is stored, so the tables hold only current cells, writes the report, and records in
``publish.json`` the commit, machine (CPU model and instruction-set flags), variant and date of the
publishing. What git keeps of a folder is :data:`KEPT`: the cells, tables, ranking, page and its PNGs,
the resolved config, ``runs.csv``/``convergence.csv`` and ``publish.json``; ``.gitignore`` says the same
(tested), so the EXRs, probe maps and lock stay out. The page is drawn from the EXRs when the report
is written; ``harness report`` on a folder without them rewrites the tables (byte for byte the same,
from the cells) and keeps the page.

**Current or stale.** A folder's state is recomputed from the current config and the current method
defaults with the sweep's own cell listing (:func:`harness.experiment.plan.expected_cells`, whose keys
hold each method's whole config): a stored cell whose key is not expected any more is stale, and the
index says why, from what the cell stored (its method's settings, its budget): a method's defaults,
the config's method entry, budget or other settings. ``incomplete``: cells expected and not stored;
``not run``: none stored.

**The index**: ``results/published/README.md`` (Markdown, what each experiment is, from its config's
leading comment) and ``index.html``, one row per experiment: state, cells done/expected, commit, date,
machine, variant. A report of one experiment leaves that index alone (:data:`page.PUBLISHED_INDEX_MARK`).
"""
from __future__ import annotations

import fnmatch
import glob
import hashlib
import html
import json
import os
import sys
import time
from dataclasses import dataclass

from harness.errors import UserError
from harness.experiment import config as config_mod
from harness.experiment import plan, provenance, sweep
from harness.experiment.store import read_cell
from harness.files import TMP_PREFIX, write_atomic
from harness.report import curve, page
from harness.report import paper as paper_mod
from harness.report.write import write_report

MANIFEST = os.path.join(config_mod.ROOT, "configs", "published.yaml")
RESULTS = os.path.join(config_mod.ROOT, "results", "published")
#: what git keeps of a published folder (relative paths, fnmatch patterns); the rest (EXRs, probe maps,
#: superseded cells, the lock) stays out: .gitignore has the same list
KEPT = ("cells/*.json", "table.md", "table.csv", "table.tex", "ranking.md", "report.html", "report/*/*.png",
        "plots/*.png", "config.resolved.yaml", "runs.csv", "convergence.csv", "publish.json", "flip_cache.json",
        "paper.md")
#: what git keeps of a published budget curve: its table, CSV, plot and publishing record, and of each
#: budget's folder the cells and tables (no page: the curve is the view; ``harness report`` on the curve
#: folder rewrites all of them)
CURVE_KEPT = ("curve.md", "curve.csv", "plots/*.png", "publish.json") + tuple(
    f"spp-*/{p}" for p in ("cells/*.json", "table.md", "table.csv", "table.tex", "ranking.md",
                           "config.resolved.yaml", "runs.csv", "convergence.csv"))


@dataclass(frozen=True)
class Published:
    """One entry of the manifest: the config it runs, the folder's name under ``results/published``,
    its parts (sub-folder, Experiment): one part ``("", exp)`` for an experiment, one per budget
    (``spp-<N>``) for a budget curve, the paper table it stands beside (or None), and whether it is a
    curve (``curve.md``/``curve.csv``/``plots/<scene>_curve.png`` over the budgets' folders)."""
    config: str
    name: str
    parts: tuple
    paper: str | None = None
    curve: bool = False

    def folders(self, out: str) -> list[str]:
        return [os.path.join(out, sub) if sub else out for sub, _ in self.parts]


def read_manifest(path: str = MANIFEST) -> list[Published]:
    """The published experiments in the manifest's order, every config validated (one error line for a
    bad one), the names unique and the paper tables named existing."""
    folder = os.path.dirname(os.path.abspath(path))
    tables_ = None
    out = []
    for entry, paper, budgets in _entries(path):
        cfg = os.path.join(folder, entry)
        if budgets is None:
            exp = config_mod.load(cfg)
            item = Published(cfg, exp.name, (("", exp),), paper)
        else:
            runs = curve.load_all(cfg, "spp", budgets, {})
            item = Published(cfg, runs[0][1].name + "-curve",
                             tuple((curve.budget_folder("spp", b), exp) for b, exp in runs), curve=True)
        if paper is not None:
            tables_ = tables_ if tables_ is not None else paper_mod.load()["tables"]
            if paper not in tables_:
                raise UserError(f"{path}: '{entry}': paper table '{paper}' is not in {paper_mod.PAPER} "
                                f"(it has: {', '.join(tables_)})")
        out.append(item)
    names = [p.name for p in out]
    if len(set(names)) != len(names):
        raise UserError(f"{path}: experiment names must be unique, got {names}")
    return out


def _entries(path: str) -> list[tuple]:
    """(config path, paper table or None, spp budgets of a curve or None) per manifest entry: an entry
    is a config path, ``{config: PATH, paper: TABLE}`` (a table of ``configs/paper/df-egsr2025.yaml``)
    or ``{curve: PATH, spp: [N, ...]}`` (the config run once per spp budget, as ``harness curve`` does;
    only spp budgets: an equal-time curve needs hours of an idle machine per budget)."""
    raw = config_mod.read_yaml(path)
    entries = raw.get("experiments")
    out = []
    for e in entries if isinstance(entries, list) else [None]:
        if isinstance(e, str):
            out.append((e, None, None))
        elif isinstance(e, dict) and isinstance(e.get("config"), str) and set(e) <= {"config", "paper"}:
            out.append((e["config"], e.get("paper"), None))
        elif (isinstance(e, dict) and isinstance(e.get("curve"), str) and set(e) == {"curve", "spp"}
              and isinstance(e["spp"], list) and e["spp"]
              and all(isinstance(b, int) and not isinstance(b, bool) and b > 0 for b in e["spp"])):
            out.append((e["curve"], None, e["spp"]))
        else:
            raise UserError(f"{path}: 'experiments' must be a list of config paths, "
                            "{config: PATH, paper: TABLE} or {curve: PATH, spp: [N, ...]} entries "
                            f"(positive integer budgets), got {e!r}")
    return out


def counterparts(manifest: str = MANIFEST) -> dict:
    """experiment name -> the paper table it stands beside (only entries that name one)."""
    return {p.name: p.paper for p in read_manifest(manifest) if p.paper is not None}


def kept_files(folder: str, curve_folder: bool = False) -> list[str]:
    """The files of ``folder`` that git keeps (:data:`KEPT`, :data:`CURVE_KEPT` for a curve's folder),
    relative, sorted."""
    kept = CURVE_KEPT if curve_folder else KEPT
    out = []
    for where, _, files in os.walk(folder):
        for name in files:
            rel = os.path.relpath(os.path.join(where, name), folder)
            if not name.startswith(TMP_PREFIX) and any(fnmatch.fnmatch(rel, p) for p in kept):
                out.append(rel)
    return sorted(out)


def stored_rows(out: str) -> dict:
    """key -> row of every valid cell file in ``out/cells``."""
    rows = {}
    for path in sorted(glob.glob(os.path.join(glob.escape(out), "cells", "*.json"))):
        if os.path.basename(path).startswith(TMP_PREFIX):
            continue
        cell, _ = read_cell(path)
        if cell is not None:
            rows[cell["row"]["cell"]] = cell["row"]
    return rows


def _json(value) -> dict:
    """A row's nested column (a JSON string in the cell file); {} where absent or unreadable."""
    if isinstance(value, dict):
        return value
    try:
        return json.loads(value) if isinstance(value, str) else {}
    except ValueError:
        return {}


def why_stale(exp, row: dict, expected: dict) -> str:
    """Why a stored cell's key is no longer among ``expected`` ((scene, label, seed) -> (spec, settings)),
    from what the cell stored."""
    where = f"{row.get('method')} on {row.get('scene')}, seed {row.get('seed')}"
    match = expected.get((row.get("scene"), row.get("method"), row.get("seed")))
    if match is None:
        return f"config changed: {where} is no longer in it"
    spec, settings = match
    stored = _json(row.get("method_settings"))
    if stored != settings and (stored or settings):
        changed = sorted(k for k in set(stored) | set(settings) if stored.get(k) != settings.get(k))
        given = set(_json(row.get("method_config"))) | set(config_mod.method_overrides(spec, exp.method_defaults))
        said = ", ".join(f"{k}: {stored.get(k)!r} -> {settings.get(k)!r}" for k in changed)
        if given.isdisjoint(changed):
            return f"{spec.method}'s defaults changed ({said})"
        return f"config changed: {row.get('method')}'s method config ({said})"
    if row.get("budget_kind") != exp.budget_kind or row.get("budget") != exp.budget:
        return f"config changed: budget {row.get('budget')} {row.get('budget_kind')} -> {exp.budget:g} {exp.budget_kind}"
    if row.get("training_fraction") != exp.training_fraction:
        return f"config changed: training_fraction {row.get('training_fraction')} -> {exp.training_fraction}"
    if row.get("ref_spp") not in (None, exp.reference_spp):
        return f"config changed: reference_spp {row.get('ref_spp')} -> {exp.reference_spp}"
    return "config changed (resolution, tracer, checkpoints or spp per pass) or RESULT_SCHEMA bumped"


def experiment_state(exp, out: str) -> dict:
    """The published folder ``out`` of ``exp`` against the current config and method defaults: the
    expected cells, those stored (the sweep's own test, :func:`sweep.cells_to_run`), the stale ones
    with why, the state, and the stored cells' commits, dates, devices and variants."""
    cells = plan.expected_cells(exp)
    expected = {}
    for _, _, desc, _, m, _, seed, _ in cells:
        expected[(desc["name"], m.label, seed)] = (m, config_mod.method_settings(
            m, config_mod.method_overrides(m, exp.method_defaults)))
    keys = {c[-1] for c in cells}
    todo = sweep.cells_to_run(out, cells) if os.path.isdir(os.path.join(out, "cells")) else cells
    rows = stored_rows(out)
    stale = {k: why_stale(exp, r, expected) for k, r in rows.items() if k not in keys}
    current = [r for k, r in rows.items() if k in keys]

    def values(col):
        return sorted({str(r[col]) for r in current if r.get(col) is not None})
    return _with_state({"name": exp.name, "expected": len(cells), "done": len(cells) - len(todo),
                        "stale": stale, "stored": bool(rows), "commits": values("commit"),
                        "dirty": any(r.get("dirty") is True for r in current),
                        "dates": sorted({str(r["date"])[:10] for r in current if r.get("date")}),
                        "devices": values("device"), "variants": values("variant")})


def _with_state(s: dict) -> dict:
    """``s`` with its state word: not run (nothing stored), stale (why), incomplete, current."""
    if not s["stored"]:
        state = "not run"
    elif s["stale"]:
        state = "stale (" + "; ".join(sorted(set(s["stale"].values()))) + ")"
    elif s["done"] < s["expected"]:
        state = "incomplete"
    else:
        state = "current"
    return {**s, "state": state}


def published_state(item: Published, out: str) -> dict:
    """:func:`experiment_state` of an entry's folder ``out``; a curve's summed over its budgets' folders
    (a stale budget folder makes the curve stale, with its reason)."""
    states = [experiment_state(exp, folder) for (_, exp), folder in zip(item.parts, item.folders(out))]
    if len(states) == 1:
        return states[0]

    def union(col):
        return sorted(set().union(*(s[col] for s in states)))
    return _with_state({"name": item.name, "expected": sum(s["expected"] for s in states),
                        "done": sum(s["done"] for s in states),
                        "stale": {k: v for s in states for k, v in s["stale"].items()},
                        "stored": any(s["stored"] for s in states), "commits": union("commits"),
                        "dirty": any(s["dirty"] for s in states), "dates": union("dates"),
                        "devices": union("devices"), "variants": union("variants")})


def supersede(out: str, stale: dict) -> int:
    """Move the stale cell files into ``out/superseded/`` (out of the tables and out of git); their count."""
    if not stale:
        return 0
    os.makedirs(os.path.join(out, "superseded"), exist_ok=True)
    for key in stale:
        os.replace(os.path.join(out, "cells", f"{key}.json"), os.path.join(out, "superseded", f"{key}.json"))
    return len(stale)


def _relative(path: str) -> str:
    """``path`` from the checkout's root where it lies inside it (as a reader of the repository finds it)."""
    rel = os.path.relpath(os.path.abspath(path), config_mod.ROOT)
    return path if rel.startswith("..") else rel


def record_publishing(out: str, cfg_path: str, state: dict) -> None:
    """``publish.json``: where and when the report was written, and the machine's CPU flags (the rows
    name its model)."""
    prov = provenance.provenance()
    with open(cfg_path, "rb") as fh:
        digest = hashlib.sha256(fh.read()).hexdigest()
    info = {"name": state["name"], "config": _relative(cfg_path), "config_sha256": digest,
            "commit": prov["git"]["commit"], "dirty": prov["git"]["dirty"], "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "device": prov["device"], "cpu_flags": provenance.cpu_flags(), "variant": prov["variant"],
            "mitsuba": prov["mitsuba"], "drjit": prov["drjit"], "python": prov["python"],
            "cells": {"expected": state["expected"], "done": state["done"]}}
    write_atomic(os.path.join(out, "publish.json"), json.dumps(info, indent=1) + "\n")


def publish(manifest: str = MANIFEST, results: str = RESULTS, only=None, dry_run: bool = False,
            quiet: bool = False) -> int:
    """Publish the manifest's experiments (``only``: those names) into ``results``, then write the
    index; a dry run prints each one's cells (as ``run --dry-run`` does) and state, writing nothing.
    Returns the exit status (1 where cells failed; the others are published)."""
    entries = read_manifest(manifest)
    if only:
        unknown = sorted(set(only) - {p.name for p in entries})
        if unknown:
            raise UserError(f"--only: not a published experiment: {', '.join(unknown)}; published: "
                            f"{', '.join(p.name for p in entries)}")
        entries = [p for p in entries if p.name in only]
    if dry_run:
        earlier: dict = {}   # a reference an earlier experiment renders is counted once
        plans = []
        for item in entries:
            out = os.path.join(results, item.name)
            for (_, exp), folder in zip(item.parts, item.folders(out)):
                plans.append(plan.plan_experiment(exp, folder, earlier))
                print(plan.format_plan(plans[-1]))
            print(f"{item.name}: {published_state(item, out)['state']}")
        if len(plans) > 1:
            print(plan.format_total(plans))
        return 0
    status = 0
    for item in entries:
        out = os.path.join(results, item.name)
        for (_, exp), folder in zip(item.parts, item.folders(out)):
            try:
                sweep.run_experiment(exp, folder, quiet=quiet)
            except sweep.CellsFailed as exc:   # the others are stored: their tables, and status 1
                print(f"error: {item.name}: {exc}", file=sys.stderr)
                status = 1
            state = experiment_state(exp, folder)
            if state["done"] == state["expected"]:
                supersede(folder, state["stale"])
            write_report(folder)
        if item.curve:
            curve.write_curve(out, item.folders(out))
        if item.paper is not None:
            paper_mod.write(out, item.paper)
        state = published_state(item, out)
        record_publishing(out, item.config, state)
        size = sum(os.path.getsize(os.path.join(out, f)) for f in kept_files(out, item.curve))
        print(f"{item.name}: {state['state']}, {state['done']}/{state['expected']} cells, "
              f"{size / 2 ** 20:.1f} MiB kept in git -> {out}")
    write_index(manifest, results)
    return status


def _describe(cfg_path: str) -> str:
    """The config's leading comment, first sentence or line: what the experiment is."""
    lines = []
    with open(cfg_path) as fh:
        for line in fh:
            if not line.startswith("#"):
                break
            text = line[1:].strip()
            if not text or text.startswith("python -m") or text.startswith("make "):
                break
            lines.append(text)
    return " ".join(lines).rstrip(":")


def _machine(state: dict, out: str) -> str:
    """The index's machine column: the stored cells' devices; ``publish.json``'s CPU flags beside them
    only where every cell ran on the one device that published (the flags are the publisher's, and two
    VMs of one model name can differ in them)."""
    devices = " + ".join(state["devices"]) or "?"
    try:
        with open(os.path.join(out, "publish.json")) as fh:
            info = json.load(fh)
    except (OSError, ValueError):
        info = {}
    flags = info.get("cpu_flags") or []
    if not flags or state["devices"] != [info.get("device")]:
        return devices
    return devices + f" ({', '.join(flags)})"


def index_rows(manifest: str = MANIFEST, results: str = RESULTS) -> list[dict]:
    """One row per published experiment (the index's columns); ``link``: its page (``report.html``, a
    curve's ``curve.md``) where written."""
    rows = []
    for item in read_manifest(manifest):
        out = os.path.join(results, item.name)
        s = published_state(item, out)
        commit = " + ".join(c[:7] for c in s["commits"]) + (" (dirty)" if s["dirty"] else "")
        dates = s["dates"][0] + (f" .. {s['dates'][-1]}" if len(s["dates"]) > 1 else "") if s["dates"] else ""
        page_name = "curve.md" if item.curve else "report.html"
        rows.append({"experiment": item.name, "what": _describe(item.config),
                     "config": os.path.relpath(item.config, os.path.dirname(os.path.abspath(manifest))),
                     "state": s["state"], "cells": f"{s['done']}/{s['expected']}", "commit": commit or "-",
                     "date": dates or "-", "machine": _machine(s, out) if s["devices"] else "-",
                     "variant": " + ".join(s["variants"]) or "-",
                     "link": f"{item.name}/{page_name}" if os.path.isfile(os.path.join(out, page_name)) else None,
                     "paper": item.paper or "-",
                     "paper_page": os.path.isfile(os.path.join(out, paper_mod.FILE))})
    return rows


README_HEAD = """# Published results

The headline experiments, each in its folder here with its cells (`cells/*.json`), tables (`table.md`,
`table.csv`, `table.tex`), `ranking.md`, `report.html` with its PNGs, the config it ran
(`config.resolved.yaml`) and `publish.json` (commit, machine, CPU flags, variant, date of the publishing).
No EXRs: the page was drawn from them when it was written; `python -m harness report FOLDER` rewrites the
tables from the cells, byte for byte, and keeps the page.

Regenerate (resumable: stored cells are skipped; hours on 2 cores): `make publish` or
`python -m harness publish [--only NAME ...] [--dry-run]`; the list is `configs/published.yaml`.

A *curve* (`<name>-curve/`) is one config run once per spp budget, each budget its own folder
(`spp-<N>/`: cells and tables) and `curve.md` with `plots/<scene>_curve.png` over them (relMSE against
the budget, and from which budget each method beats PT); `python -m harness report FOLDER` rewrites it.

*paper*: the DF paper's table the experiment stands beside (`paper.md` in its folder: the paper's
relMSE, ratio to PT and rank next to ours, and which of its findings hold here;
`configs/paper/df-egsr2025.yaml` holds the paper's numbers and where they come from).

State: *current*: every cell the config expects is stored, with keys recomputed from the current config
and the current method defaults; *stale (why)*: a stored cell's key is no longer expected (a method's
defaults or the config changed since it ran; publishing again reruns it); *incomplete*: cells missing;
*not run*: none stored.

"""
COLUMNS = ("experiment", "state", "cells", "commit", "date", "machine", "variant", "paper", "what")


def _cell(text) -> str:
    return str(text).replace("|", "\\|")


def write_index(manifest: str = MANIFEST, results: str = RESULTS) -> tuple[str, str]:
    """``README.md`` and ``index.html`` of ``results`` from :func:`index_rows`; their paths."""
    rows = index_rows(manifest, results)
    md = [README_HEAD, "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        name = f"[{r['experiment']}]({r['link']})" if r["link"] else r["experiment"]
        shown = {"experiment": name, "paper": f"[{r['paper']}]({r['experiment']}/{paper_mod.FILE})"
                 if r["paper_page"] else r["paper"]}
        md.append("| " + " | ".join(_cell(shown.get(c, r[c])) for c in COLUMNS) + " |")
    os.makedirs(results, exist_ok=True)
    readme = os.path.join(results, "README.md")
    write_atomic(readme, "\n".join(md) + "\n")
    esc = html.escape
    head = "".join(f"<th>{c}</th>" for c in COLUMNS)
    body = []
    for r in rows:
        name = f"<a href='{esc(r['link'])}'>{esc(r['experiment'])}</a>" if r["link"] else esc(r["experiment"])
        body.append("<tr>" + "".join(f"<td>{name if c == 'experiment' else esc(str(r[c]))}</td>" for c in COLUMNS)
                    + "</tr>")
    index = os.path.join(results, "index.html")
    write_atomic(index, "<!doctype html><html><head><meta charset='utf-8'>" + page.PUBLISHED_INDEX_MARK
                 + "<title>published results</title></head><body><h1>Published results</h1>"
                 "<p>State is recomputed from the current configs and method defaults; see README.md.</p>"
                 f"<table border='1' cellpadding='4'><tr>{head}</tr>" + "".join(body) + "</table></body></html>\n")
    return readme, index
