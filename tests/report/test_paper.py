"""The paper against ours (harness/report/paper.py): ratios to PT, ranks and the paper's findings
marked reproduced / reversed / within noise from our paired runs; the paper file names registered
methods; a manifest entry naming a table the file lacks is one clear error."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

import methods
from harness.errors import UserError
from harness.report import paper, publish

SEEDS = range(5)
PT = np.array([1.0, 1.2, 0.9, 1.1, 0.8])
OURS = {"pt": PT, "df-l": PT * 0.1 * np.array([1.0, 1.1, 0.9, 1.05, 0.95]),     # far ahead of PT
        "npm": PT * 0.5 * np.array([1.0, 1.02, 0.98, 1.01, 0.99]),               # ahead of PT, behind DF-L
        "ppg": PT * 0.1 * np.array([1.2, 0.8, 1.3, 0.7, 1.0])}                   # noisy, level with DF-L
TABLE = {"source": "a test", "protocol": "theirs",
         "methods": {"pt": "PT", "ppg": "PPG", "npm": "NPM", "df-l": "DF-L", "nis": "NIS"},
         "tables": {"t": {"scene": "Door", "budget": "equal time",
                          "relmse": {"pt": 10.0, "npm": 2.0, "df-l": 1.0, "ppg": 4.0, "nis": 3.0}}}}


def _folder(tmp_path) -> str:
    cells = tmp_path / "exp" / "cells"
    cells.mkdir(parents=True)
    for method, values in OURS.items():
        for seed, v in zip(SEEDS, values):
            row = {"experiment": "exp", "scene": "door", "method": method, "method_name": method, "seed": seed,
                   "run": seed, "cell": f"{method}-{seed}", "relmse": float(v), "relmse_untrimmed": float(v),
                   "mse": float(v), "mape": 0.1, "status": "ok", "n_nan_pixels": 0, "n_inf_pixels": 0,
                   "seconds": 60.0, "spp": 64, "budget_kind": "seconds", "budget": 60.0, "device": "cpu: test",
                   "variant": "llvm_ad_rgb", "commit": "abc", "dirty": False}
            conv = [{"spp": 64, "seconds": 60.0, "relmse": float(v), "mse": float(v), "mape": 0.1, "status": "ok"}]
            (cells / f"{method}-{seed}.json").write_text(json.dumps({"row": row, "convergence": conv}))
    return str(tmp_path / "exp")


def test_the_comparison_gives_ratios_ranks_and_verdicts(tmp_path):
    folder = _folder(tmp_path)
    text = open(paper.write(folder, "t", TABLE)).read()
    row = {line.split("|")[1].strip().split(" ")[0]: [c.strip() for c in line.strip("|").split("|")]
           for line in text.splitlines() if line.startswith("| ") and "(" in line.split("|")[1]}
    assert row["df-l"][2] == "0.1" and row["df-l"][3] == "1"          # paper: DF-L/PT 0.1, first
    assert row["npm"][3] == "2" and row["ppg"][3] == "3" and row["pt"][3] == "4"
    assert row["df-l"][5].startswith("0.0997") and row["npm"][6] == "3"   # ours: 0.1x PT; NPM third
    assert "In the paper, not in this experiment: nis." in text
    assert "- df-l beats PT (paper 0.1x): ours 0.0997x" in text and text.count(": reproduced") == 4
    assert "- df-l beats npm (paper 0.5x): ours 0.19" in text or "- df-l beats npm (paper 0.5x): ours 0.2" in text
    assert "- npm beats ppg (paper 0.5x): ours 5" in text and ": reversed" in text   # ours: NPM behind PPG
    assert "within noise" not in text.split("- npm beats ppg")[1].split("\n")[0]


def test_a_finding_our_runs_cannot_tell_apart_is_within_noise(tmp_path):
    folder = _folder(tmp_path)
    table = json.loads(json.dumps(TABLE))
    table["tables"]["t"]["relmse"] = {"pt": 10.0, "df-l": 1.0, "ppg": 1.5}
    text = "\n".join(paper.comparison(folder, "t", table))
    assert "- df-l beats ppg (paper 0.667x): ours" in text
    assert text.split("- df-l beats ppg")[1].split("\n")[0].endswith("within noise")


def test_the_paper_file_names_registered_methods_and_every_counterpart_exists():
    data = paper.load()
    assert set(data["methods"]) <= set(methods.names())
    assert data["tables"]["veach-door-equal-time"]["relmse"]["df-l"] == pytest.approx(0.412905)
    assert set(publish.counterparts().values()) <= set(data["tables"])


def test_a_manifest_naming_a_missing_paper_table_is_one_clear_error(tmp_path):
    (tmp_path / "x.yaml").write_text(open(os.path.join(os.path.dirname(publish.MANIFEST), "door.yaml")).read())
    (tmp_path / "published.yaml").write_text("experiments:\n  - {config: x.yaml, paper: no-such-table}\n")
    with pytest.raises(UserError, match="paper table 'no-such-table' is not in"):
        publish.counterparts(str(tmp_path / "published.yaml"))
    (tmp_path / "published.yaml").write_text("experiments:\n  - {config: x.yaml, paper: t, extra: 1}\n")
    with pytest.raises(UserError, match="'experiments' must be a list of config paths"):
        publish.read_manifest(str(tmp_path / "published.yaml"))
