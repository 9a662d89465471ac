"""``python -m harness stress``: the quick subset over PT, PPG and a deliberately fragile guide. The
table must mark the fragile guide as failing (a stress table that passes everything proves nothing)
and the sound methods as passing, with the counts behind each verdict."""
from __future__ import annotations

import numpy as np
import pandas as pd

from harness.checks import stress
from helpers.cli import assert_one_line_error, run


def test_quick_stress_table_fails_the_fragile_guide_and_passes_the_sound_ones(tmp_path):
    out = stress.run_stress(["pt", "ppg"], quick=True, out=str(tmp_path / "stress"),
                            factories={"fragile": "helpers.guides:FragileGuide"})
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
    assert verdict[("ppg", "door-poisoned")] == True and verdict[("fragile", "door-poisoned")] == False  # noqa: E712
    for case in ("no-emitter", "light-1e6"):   # each scene case states the bias it can see
        detail = df[(df.method == "pt") & (df.case == case)].detail.iloc[0]
        assert (case == "no-emitter") or "detects a" in detail, detail
    md = open(f"{out}/table.md").read()
    assert "| fragile |" in md and "FAIL" in md and "bad records" in md


def test_stress_with_an_unknown_method_is_one_line():
    assert_one_line_error(run("stress", "--methods", "nope", "--quick"), "unknown method(s) nope")


def test_z_score_finds_a_bias_of_a_few_standard_errors_and_not_noise():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0.5, 1.5, (32, 48, 3))
    noisy = ref + rng.normal(0, 0.2, ref.shape)
    assert abs(stress.z_score(noisy, ref)[0]) < 3
    biased = noisy + 0.05  # 0.05 against a standard error of 0.2 / sqrt(1536) = 0.005
    assert stress.z_score(biased, ref)[0] > 5


def test_every_stress_scene_renders_something_natively_and_the_sun_is_1e_4_sr():
    """A case whose native image is black would test nothing but the black-scene rule (the scaled
    scenes were black until the camera's clip planes followed the scale)."""
    from harness.render.backend import init
    from harness.experiment.reference import render_native
    mi = init()
    for case in stress.SCENE_CASES:
        if case == "no-emitter":
            continue
        scene = mi.load_dict(stress.scene_dict(mi, case)[0])
        assert float(np.mean(render_native(scene, 7, 16, progress=False))) > 0, case
    _, solid_angle = stress.sun_envmap(mi)
    assert abs(solid_angle / stress.SUN_SR - 1) < 0.15


def test_seam_pole_directions_sit_exactly_on_poles_and_seams():
    from harness.checks import contract
    d = contract.seam_pole_directions(300, np.random.default_rng(1))
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    on_pole = np.sum(np.abs(d) == 1.0, axis=1) == 1
    assert on_pole[:100].all() and np.all(np.any(d == 0.0, axis=1))


def test_max_lr_case_uses_each_configs_ceiling_and_is_na_without_one():
    assert stress.record_case("ppg", "max-lr-long", long_passes=2).passed is None
    res = stress.record_case("npm", "max-lr-long", long_passes=3)
    assert res.passed and "lr 0.1" in res.detail, res.detail


def test_every_scene_case_has_its_own_seed():
    """The room-under-scaling cases are one scene: with one seed their z-scores were one draw."""
    seeds = [stress.case_seed(c) for c in stress.SCENE_CASES]
    assert len(set(seeds)) == len(seeds)
    assert set(stress.ROOM_UNDER_SCALING) <= set(stress.SCENE_CASES)


def test_a_scene_case_detects_a_1_percent_bias_of_its_image_mean():
    """Sized so that a 1 % bias fires with 80 % power ((Z_MAX + 0.84) standard errors); the case's own
    PT image made 1 % too bright and 1 % too dark both fail its z-test, the image itself passes."""
    row, image, ref, _ = stress.case_images("pt", "light-1e6")
    assert stress.detectable_bias(image, ref) <= 0.01
    assert abs(stress.z_score(image, ref)[0]) <= stress.Z_MAX
    for biased in (1.01, 0.99):
        assert abs(stress.z_score(image * biased, ref)[0]) > stress.Z_MAX, biased
