"""``run --dry-run``: the cells a sweep would run and those stored, the references to render and the
estimate, with nothing rendered and nothing written; a bad config fails as a real run does."""
from __future__ import annotations

import os

import numpy as np
import pytest

from harness.experiment import config, plan, reference, sweep

from helpers.cli import assert_one_line_error, run
from helpers.configs import tiny_config
from helpers.tree import tree

STORED = tiny_config(name="d", scenes="[furnace]")                     # PT, one seed: the real run
MORE = tiny_config(name="d", scenes="[furnace]", methods="[pt, ppg]", runs=2)  # two more seeds' worth


def write(tmp_path, text, name="c.yaml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """(folder, config path) of a real tiny sweep: PT on the furnace, seed 0, stored."""
    tmp = tmp_path_factory.mktemp("stored")
    path = write(tmp, STORED)
    folder = sweep.run_experiment(config.load(path), str(tmp / "out"), quiet=True)
    return folder, path


def test_dry_run_lists_every_cell_to_run_and_writes_nothing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    cfg = write(tmp_path, tiny_config(name="fresh", scenes="[furnace, cornell-box]", methods="[pt, ppg]", runs=2,
                                      width=12, height=12))   # a size no other test caches a reference of
    watched = {"out": str(out), "references": reference.DEFAULT_DIR}
    before = {k: tree(v) for k, v in watched.items()}
    proc = run("run", cfg, "--out", str(out), "--dry-run")
    assert proc.returncode == 0, proc.stderr
    assert {k: tree(v) for k, v in watched.items()} == before   # not a file, not an mtime changed
    rows = [line for line in proc.stdout.splitlines() if " to run " in line or line.rstrip().endswith(" done")]
    assert len(rows) == 8 and all(" to run " in line for line in rows), proc.stdout
    assert "fresh: 8 cells, 0 done, 8 to run" in proc.stdout
    assert "reference furnace 12x12, 64 spp, to render (not cached)" in proc.stdout
    assert all(line.endswith("[1]") for line in rows) and "  [1] native path rate" in proc.stdout  # and where from


def test_dry_run_marks_stored_cells_done_and_estimates_from_their_costs(stored, tmp_path):
    folder, _ = stored
    exp = config.load(write(tmp_path, MORE))
    before = tree(folder)
    p = plan.plan_experiment(exp, folder)
    assert tree(folder) == before
    state = {(c.method, c.seed): c for c in p.cells}
    assert state[("pt", 0)].done and not any(c.done for k, c in state.items() if k != ("pt", 0))
    assert p.references == []   # the real run cached the furnace's reference
    import json
    row = json.load(open(next(os.scandir(os.path.join(folder, "cells"))).path))["row"]
    pt1 = state[("pt", 1)]
    assert pt1.source.startswith("stored cells of the scene and method") and not pt1.rough
    # same spp and size, the first PT cell of the run: its time, its overheads and its warm-up, i.e. its wall time
    assert pt1.seconds == pytest.approx(row["seconds_wall"], rel=1e-9)
    assert all(state[("ppg", s)].rough and "native path rate" in state[("ppg", s)].source for s in (0, 1))
    # the sweep runs exactly the cells the dry run listed
    sweep.run_experiment(exp, folder, quiet=True)
    cells = {f for f in os.listdir(os.path.join(folder, "cells"))}
    assert len(cells) == 4 and not plan.plan_experiment(exp, folder).to_run


def test_dry_run_of_a_stored_config_has_nothing_to_run(stored):
    folder, path = stored
    before = tree(folder)
    proc = run("run", path, "--out", folder, "--dry-run")
    assert proc.returncode == 0, proc.stderr
    assert "d: 1 cells, 1 done, 0 to run, 0 reference(s) to render; estimated 0.0 s" in proc.stdout, proc.stdout
    assert tree(folder) == before


@pytest.mark.parametrize("edit,needle", [("runz: 3\n", "unknown key 'runz'"),
                                         ("metrics: {references: {furnace: ref.exr}}\n",
                                          "ref.exr is 8x8, scene 'furnace' renders 16x16")])
def test_bad_config_is_the_real_runs_one_line_error(tmp_path, edit, needle):
    from harness.files import write_exr
    write_exr(str(tmp_path / "ref.exr"), np.ones((8, 8, 3), np.float32))
    cfg = write(tmp_path, STORED + edit)
    out = tmp_path / "out"
    dry = run("run", cfg, "--out", str(out), "--dry-run")
    assert_one_line_error(dry, needle)
    assert dry.stderr == run("run", cfg, "--out", str(out)).stderr
    assert not out.exists()
