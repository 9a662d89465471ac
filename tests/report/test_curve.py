"""``python -m harness curve``: one experiment per budget, the combined table, the crossover rule, and bad
input refused before any work."""
from __future__ import annotations

import os

import pandas as pd
import pytest

from harness.report import curve
from helpers.cli import assert_one_line_error, run



from helpers.configs import CONFIG  # noqa: E402


def test_curve_runs_every_budget_and_writes_the_combined_table(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG)
    out = tmp_path / "curve"
    curve.run_curve(str(cfg), "spp", [32, 4], {}, str(out), quiet=True)
    for b in (4, 32):  # each budget is an ordinary experiment folder with its own tables
        assert (out / f"spp-{b}" / "table.md").exists()
    df = pd.read_csv(out / "curve.csv")
    assert sorted(zip(df.method, df.budget)) == [("ppg", 4.0), ("ppg", 32.0), ("pt", 4.0), ("pt", 32.0)]
    assert (df.runs == 2).all() and (df.spp == df.budget).all()
    pt = df[df.method == "pt"].set_index("budget")
    # 8x the samples: PT's relMSE falls (about 8x; 3x leaves room for two 16x16 runs' noise)
    assert pt.at[32.0, "relmse"] < pt.at[4.0, "relmse"] / 3
    assert pt.ratio_pt.isna().all() and df[df.method == "ppg"].ratio_pt.notna().all()
    md = (out / "curve.md").read_text()
    assert "| 4 |" in md and "| 32 |" in md and "- ppg: " in md
    assert (out / "plots" / "cornell-box_curve.png").stat().st_size > 0
    # resumable: a second call renders nothing new and rewrites the same rows
    before = {p: os.path.getmtime(p) for p in (out / "spp-4" / "cells").iterdir()}
    curve.run_curve(str(cfg), "spp", [4, 32], {}, str(out), quiet=True)
    assert {p: os.path.getmtime(p) for p in (out / "spp-4" / "cells").iterdir()} == before


def _frame(rows):
    return pd.DataFrame([{"scene": "s", "method": m, "budget": b, "relmse": r, "ratio_pt_hi": hi}
                         for m, b, r, hi in rows])


def test_crossover_needs_every_larger_budget_below_pt():
    pt = [("pt", b, 1.0 / b, float("nan")) for b in (64, 128, 256)]
    # above PT at 64, below from 128 on, surely (interval below 1)
    df = _frame(pt + [("a", 64, 2 / 64, 3.0), ("a", 128, 0.5 / 128, 0.7), ("a", 256, 0.5 / 256, 0.8)])
    assert curve.crossover(df, "s", "a") == "overtakes from 128"
    # below in the mean from 128 on, but the interval at 256 contains 1
    df = _frame(pt + [("a", 64, 2 / 64, 3.0), ("a", 128, 0.5 / 128, 0.7), ("a", 256, 0.9 / 256, 1.2)])
    assert curve.crossover(df, "s", "a").startswith("below in the mean") and curve.crossover(df, "s", "a").endswith("128")
    # below at 128 only: no crossover (a later budget is above again)
    df = _frame(pt + [("a", 64, 2 / 64, 3.0), ("a", 128, 0.5 / 128, 0.7), ("a", 256, 2 / 256, 3.0)])
    assert curve.crossover(df, "s", "a") == "not up to 256"


@pytest.mark.parametrize("args, needle", [
    (["--spp", "16"], "at least two different budgets"),
    (["--spp", "16", "18"], "multiple of spp_per_pass"),
    (["--spp", "8", "16", "--set", "budget={spp: 8}"], "curve sets the budget itself"),
])
def test_bad_curve_input_is_one_line_and_writes_nothing(tmp_path, args, needle):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG)
    out = tmp_path / "curve"
    assert_one_line_error(run("curve", str(cfg), "--out", str(out), *args), needle)
    assert not out.exists()
