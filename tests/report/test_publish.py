"""``harness publish``: a published folder (an experiment's, a budget curve's) regenerates its tables
byte for byte without its EXRs, the index marks an experiment stale when a method's default changes, a
dry run writes nothing, and git keeps exactly what publish keeps."""
from __future__ import annotations

import glob
import hashlib
import os
import shutil
import subprocess
import sys

import pytest

from harness import cli
from harness.experiment import config
from harness.report import publish

from helpers.configs import tiny_config
from helpers.tree import tree

TINY = "# A tiny published-style experiment: PT and PPG on the Cornell box.\n" + tiny_config(
    name="tiny", methods="[pt, ppg]")
REGENERATED = ("table.md", "table.csv", "table.tex", "ranking.md", "runs.csv", "convergence.csv", "report.html")


def manifest(tmp) -> str:
    (tmp / "tiny.yaml").write_text(TINY)
    (tmp / "published.yaml").write_text("experiments:\n  - tiny.yaml\n")
    return str(tmp / "published.yaml")


def sums(folder) -> dict:
    out = {}
    for where, _, files in os.walk(folder):
        for name in files:
            path = os.path.join(where, name)
            with open(path, "rb") as fh:
                out[os.path.relpath(path, folder)] = hashlib.sha256(fh.read()).hexdigest()
    return out


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    """(manifest, results folder) of the tiny experiment published once."""
    tmp = tmp_path_factory.mktemp("publish")
    path = manifest(tmp)
    assert publish.publish(path, str(tmp / "results"), quiet=True) == 0
    return path, str(tmp / "results")


def test_a_published_folder_regenerates_its_tables_byte_for_byte(published, tmp_path):
    _, results = published
    copy = tmp_path / "results"
    shutil.copytree(results, copy)
    folder = copy / "tiny"
    for exr in glob.glob(str(folder / "**" / "*.exr"), recursive=True):   # what git does not keep
        os.unlink(exr)
    before = sums(copy)
    # its own process, as a reader runs it: this one has imported what drawing the page imports
    subprocess.run([sys.executable, "-m", "harness", "report", str(folder)], cwd=config.ROOT, check=True,
                   capture_output=True)
    after = sums(copy)
    for name in REGENERATED:
        assert after[f"tiny/{name}"] == before[f"tiny/{name}"], name
    assert after["index.html"] == before["index.html"]     # the published index, not the plain list
    assert after == before


def test_the_index_marks_an_experiment_stale_when_a_methods_default_changes(published, monkeypatch, tmp_path):
    path, results = published
    results = shutil.copytree(results, tmp_path / "results")
    rows = {r["experiment"]: r for r in publish.index_rows(path, results)}
    assert rows["tiny"]["state"] == "current" and rows["tiny"]["cells"] == "2/2"
    import methods
    from methods.ppg import PPG
    monkeypatch.setitem(methods.REGISTRY, "ppg", methods.Entry("methods.ppg:PPG", {"rho": PPG.Config.rho * 2}))
    row = publish.index_rows(path, results)[0]
    assert row["state"].startswith("stale (ppg's defaults changed (rho: 0.01 -> 0.02))"), row["state"]
    assert row["cells"] == "1/2"     # PT's cell is still current
    readme, index = publish.write_index(path, str(results))
    assert "| [tiny](tiny/report.html) | stale (ppg's defaults changed" in open(readme).read()
    assert "stale (ppg&#x27;s defaults changed" in open(index).read()


def test_the_machine_column_gives_the_publishers_flags_only_to_its_own_cells(published, tmp_path):
    """The flags in publish.json are the publishing machine's: beside cells that ran there they name
    it; where a cell ran on another device (one model name, other instructions) the column names the
    cells' devices alone, never the publisher's flags as theirs."""
    import json
    path, results = published
    results = shutil.copytree(results, tmp_path / "results")
    folder = results / "tiny"
    info = json_of(folder / "publish.json")
    row = publish.index_rows(path, results)[0]
    assert row["machine"] == f"{info['device']} ({', '.join(info['cpu_flags'])})"   # one device, the publisher
    cell = sorted(glob.glob(str(folder / "cells" / "*.json")))[0]
    with open(cell) as fh:
        data = json.load(fh)
    data["row"]["device"] = "cpu: Other CPU x2 (avx2)"
    with open(cell, "w") as fh:
        json.dump(data, fh)
    row = publish.index_rows(path, results)[0]
    assert row["machine"] == " + ".join(sorted([info["device"], "cpu: Other CPU x2 (avx2)"])), row["machine"]


def test_a_cells_device_names_its_instruction_set():
    from harness.experiment import provenance
    assert provenance.isa_level(["sse4_2", "avx", "avx2", "fma"]) == "avx2"
    assert provenance.isa_level(["avx2", "avx512f", "avx512_bf16"]) == "avx512+bf16"
    assert provenance.isa_level(["avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16"]) == "avx512+amx"
    assert provenance.isa_level(["avx2", "avx512f"]) == "avx512" and provenance.isa_level([]) == ""
    assert provenance.cpu_device().endswith(f"x{os.cpu_count()}" + (f" ({provenance.isa_level()})"
                                                                    if provenance.isa_level() else ""))


def test_the_index_says_config_changed(published, tmp_path):
    path, results = published
    (tmp_path / "tiny.yaml").write_text(TINY.replace("runs: 1", "runs: 2").replace("{spp: 16}", "{spp: 32}"))
    (tmp_path / "published.yaml").write_text("experiments:\n  - tiny.yaml\n")
    row = publish.index_rows(str(tmp_path / "published.yaml"), results)[0]
    assert row["state"] == "stale (config changed: budget 16 spp -> 32 spp)", row["state"]
    assert row["cells"] == "0/4"


def test_publish_dry_run_writes_nothing(tmp_path, capsys):
    from harness.experiment import reference
    path = manifest(tmp_path)
    results = tmp_path / "results"
    watched = {"tmp": str(tmp_path), "references": reference.DEFAULT_DIR}
    before = {k: tree(v) for k, v in watched.items()}
    assert cli.main(["publish", "--manifest", path, "--out", str(results), "--dry-run"]) == 0
    assert {k: tree(v) for k, v in watched.items()} == before
    out = capsys.readouterr().out
    assert "tiny: 2 cells, 0 done, 2 to run" in out and "tiny: not run" in out


@pytest.fixture(scope="module")
def published_curve(tmp_path_factory):
    """(manifest, results folder) of the tiny experiment published as a two-budget curve."""
    tmp = tmp_path_factory.mktemp("publish-curve")
    (tmp / "tiny.yaml").write_text(TINY)
    (tmp / "published.yaml").write_text("experiments:\n  - {curve: tiny.yaml, spp: [8, 4]}\n")
    assert publish.publish(str(tmp / "published.yaml"), str(tmp / "results"), quiet=True) == 0
    return str(tmp / "published.yaml"), str(tmp / "results")


def test_a_published_curve_is_its_budgets_and_regenerates_byte_for_byte(published_curve, tmp_path, monkeypatch):
    path, results = published_curve
    row = publish.index_rows(path, results)[0]
    assert (row["experiment"], row["state"], row["cells"]) == ("tiny-curve", "current", "4/4")
    assert row["link"] == "tiny-curve/curve.md"
    folder = os.path.join(results, "tiny-curve")
    md = open(os.path.join(folder, "curve.md")).read()
    assert "| 4 |" in md and "| 8 |" in md and "- ppg: " in md
    assert json_of(os.path.join(folder, "publish.json"))["cells"] == {"expected": 4, "done": 4}
    copy = tmp_path / "results"
    shutil.copytree(results, copy, ignore=shutil.ignore_patterns("*.exr", "report.html", "report"))
    before = sums(copy)
    subprocess.run([sys.executable, "-m", "harness", "report", str(copy / "tiny-curve")], cwd=config.ROOT,
                   check=True, capture_output=True)
    after = sums(copy)
    for name in ("curve.md", "curve.csv", "spp-4/table.md", "spp-8/table.md", "spp-8/ranking.md"):
        assert after[f"tiny-curve/{name}"] == before[f"tiny-curve/{name}"], name
    assert not (copy / "tiny-curve" / "spp-4" / "report.html").exists()   # no page drawn without EXRs
    # a changed default makes the curve stale, through every budget's cells
    import methods
    from methods.ppg import PPG
    monkeypatch.setitem(methods.REGISTRY, "ppg", methods.Entry("methods.ppg:PPG", {"rho": PPG.Config.rho * 2}))
    row = publish.index_rows(path, results)[0]
    assert row["state"].startswith("stale (ppg's defaults changed (rho: 0.01 -> 0.02))") and row["cells"] == "2/4"


def json_of(path):
    import json
    with open(path) as fh:
        return json.load(fh)


@pytest.mark.parametrize("entry", ["{curve: tiny.yaml, spp: [4, 4]}", "{curve: tiny.yaml, spp: [0, 4]}",
                                   "{curve: tiny.yaml, seconds: [1, 2]}", "{curve: tiny.yaml}"])
def test_a_bad_curve_entry_is_one_clear_error(entry, tmp_path):
    from harness.errors import UserError
    (tmp_path / "tiny.yaml").write_text(TINY)
    (tmp_path / "published.yaml").write_text(f"experiments:\n  - {entry}\n")
    with pytest.raises(UserError, match="at least two different budgets|'experiments' must be a list"):
        publish.read_manifest(str(tmp_path / "published.yaml"))


def test_git_keeps_exactly_what_publish_keeps_of_a_curve(published_curve):
    _, results = published_curve
    folder = os.path.join(results, "tiny-curve")
    names = sorted(os.path.relpath(os.path.join(w, f), folder) for w, _, fs in os.walk(folder) for f in fs)
    assert any(n.endswith(".exr") for n in names) and "spp-4/report.html" in names
    paths = [f"results/published/tiny-curve/{n}" for n in names]
    ignored = set(subprocess.run(["git", "check-ignore", "--no-index", *paths], cwd=config.ROOT,
                                 capture_output=True, text=True).stdout.split())
    kept = {p for p in paths if p not in ignored}
    assert kept == {f"results/published/tiny-curve/{n}" for n in publish.kept_files(folder, curve_folder=True)}
    assert "results/published/tiny-curve/plots/cornell-box_curve.png" in kept
    assert "results/published/tiny-curve/spp-4/cells" not in kept and any("spp-4/cells/" in p for p in kept)


def test_git_keeps_exactly_what_publish_keeps(published):
    """.gitignore and :data:`publish.KEPT` name the same files of a published folder."""
    _, results = published
    folder = os.path.join(results, "tiny")
    names = sorted(os.path.relpath(os.path.join(w, f), folder) for w, _, fs in os.walk(folder) for f in fs)
    assert any(n.endswith(".exr") for n in names) and any(n.startswith("probes") for n in names)
    paths = [f"results/published/tiny/{n}" for n in names]
    ignored = set(subprocess.run(["git", "check-ignore", "--no-index", *paths], cwd=config.ROOT,
                                 capture_output=True, text=True).stdout.split())
    kept = {p for p in paths if p not in ignored}
    assert kept == {f"results/published/tiny/{n}" for n in publish.kept_files(folder)}


COMMITTED = sorted(os.path.dirname(p) for p in glob.glob(os.path.join(config.ROOT, "results", "published", "*", "cells")))
CURVES = sorted(os.path.dirname(p) for p in glob.glob(os.path.join(config.ROOT, "results", "published", "*-curve", "curve.md")))


@pytest.mark.parametrize("folder", COMMITTED, ids=[os.path.basename(f) for f in COMMITTED])
def test_a_committed_published_folder_regenerates_its_tables_byte_for_byte(folder, tmp_path):
    """What the repository ships: ``harness report`` on a copy of each committed experiment (no EXRs,
    as a clone has it) rewrites its tables and ranking to the same bytes."""
    copy = tmp_path / os.path.basename(folder)
    shutil.copytree(folder, copy, ignore=shutil.ignore_patterns("*.exr"))
    before = sums(copy)
    subprocess.run([sys.executable, "-m", "harness", "report", str(copy)], cwd=config.ROOT, check=True,
                   capture_output=True)
    after = sums(copy)
    for name in ("table.md", "table.csv", "ranking.md"):
        assert after[name] == before[name], name


@pytest.mark.parametrize("folder", CURVES, ids=[os.path.basename(f) for f in CURVES])
def test_a_committed_published_curve_regenerates_byte_for_byte(folder, tmp_path):
    """A committed budget curve (no EXRs, no budget pages, as a clone has it): ``harness report`` on it
    rewrites the curve and every budget's tables to the same bytes."""
    copy = tmp_path / os.path.basename(folder)
    shutil.copytree(folder, copy, ignore=shutil.ignore_patterns("*.exr", "report.html", "report"))
    before = sums(copy)
    subprocess.run([sys.executable, "-m", "harness", "report", str(copy)], cwd=config.ROOT, check=True,
                   capture_output=True)
    after = sums(copy)
    names = [n for n in before if n in ("curve.md", "curve.csv") or n.endswith(("/table.md", "/ranking.md"))]
    assert len(names) > 2
    for name in names:
        assert after[name] == before[name], name


def test_the_readmes_headline_is_drawn_from_committed_results():
    """Every published folder or file the README names is in the repository, and the commit the README
    names after a link to a published experiment (before the next link) is the one all its cells,
    a curve's in every budget folder, ran on."""
    import json
    import re
    with open(os.path.join(config.ROOT, "README.md")) as fh:
        text = fh.read()
    paths = set(re.findall(r"\]\((results/published/[^)#]+)\)", text))
    assert paths, "the README links no published result"
    for path in paths:
        assert os.path.exists(os.path.join(config.ROOT, path)), path
    claims = re.findall(r"\]\(results/published/([\w-]+)/[^)]*\)[^\[]*?\bcommit ([0-9a-f]{7})", text)
    assert claims, "the README names no commit beside a published result"
    for name, commit in claims:
        commits = set()
        for cell in glob.glob(os.path.join(config.ROOT, "results", "published", name, "**", "cells", "*.json"),
                              recursive=True):
            with open(cell) as fh:
                commits.add(json.load(fh)["row"]["commit"][:7])
        assert commits == {commit}, (name, commits)
