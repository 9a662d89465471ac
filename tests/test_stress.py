"""``python -m harness stress``: the quick subset over PT, PPG and a deliberately fragile guide. The
table must mark the fragile guide as failing (a stress table that passes everything proves nothing)
and the sound methods as passing, with the counts behind each verdict."""
from __future__ import annotations

import pandas as pd

from harness import stress
from test_cli import assert_one_line_error, run


def test_quick_stress_table_fails_the_fragile_guide_and_passes_the_sound_ones(tmp_path):
    out = stress.run_stress(["pt", "ppg"], quick=True, out=str(tmp_path / "stress"),
                            factories={"fragile": "guides:FragileGuide"})
    df = pd.read_csv(f"{out}/table.csv")
    assert set(df.case) == set(stress.QUICK)
    verdict = {(r.method, r.case): r.passed for r in df.itertuples()}
    # the fragile guide turns NaN on NaN records and counts nothing
    assert verdict[("fragile", "nan-1%")] == False  # noqa: E712
    detail = df[(df.method == "fragile") & (df.case == "nan-1%")].detail.iloc[0]
    assert "non-finite state" in detail and "unusable records counted" in detail
    # PT does not train: no record cases; its scene cases pass
    assert df[(df.method == "pt") & df.case.isin(stress.RECORD_CASES)].passed.isna().all()
    for method in ("pt", "ppg"):
        for case in ("no-emitter", "light-1e6"):
            assert verdict[(method, case)] == True, (method, case, df.detail.tolist())  # noqa: E712
    assert verdict[("ppg", "nan-1%")] == True and verdict[("ppg", "all-nan-pass")] == True  # noqa: E712
    md = open(f"{out}/table.md").read()
    assert "| fragile |" in md and "FAIL" in md and "bad records" in md


def test_stress_with_an_unknown_method_is_one_line():
    assert_one_line_error(run("stress", "--methods", "nope", "--quick"), "unknown method(s) nope")
