"""Image combinations (PPG's discard / inverse variance) through the runner's per-group sums, and the
tracer's per-pixel sample moments they rely on."""
from __future__ import annotations


import numpy as np
import pytest

from helpers.guides import NoopTrainingGuide
from harness.experiment import cell, config, seeds
from harness.render import loading
from harness.render.backend import init
from harness.render.tracer import Tracer, TracerConfig
from methods.pt import PathTracing
from methods import ppg
from methods.base import ImageGroup, UpdateResult

mi = init()


def _group(key, spp, mean, var, shape=(8, 8, 3), rng=None):
    """A synthetic iteration: per-pixel sums of spp samples with the given mean and per-sample variance."""
    rng = rng or np.random.default_rng(0)
    x = mean + np.sqrt(var) * rng.standard_normal((spp,) + shape)
    return ImageGroup(key=key, spp=spp, passes=1, sum=x.sum(axis=0), moments=np.stack([x.sum(axis=0), (x * x).sum(axis=0)]))


def test_combination_weights():
    rng = np.random.default_rng(1)
    groups = [_group(k, n, 1.0, v, rng=rng) for k, (n, v) in enumerate([(2, 1.0), (4, 4.0), (8, 1.0), (16, 2.0), (32, 0.5)])]
    assert ppg.combination_weights(groups, "all") is None
    assert ppg.combination_weights(groups, "discard") == [0, 0, 0, 0, 1]
    sigma2 = np.array([ppg.iteration_variance(g) for g in groups])
    assert np.allclose(sigma2, [1.0, 4.0, 1.0, 2.0, 0.5], rtol=0.35)        # per-sample variance, as PPG's code estimates it
    w = np.array(ppg.combination_weights(groups, "inversevar"))
    n = np.array([g.spp for g in groups])
    assert w[0] == 0 and np.isclose(w.sum(), 1)                                  # only the last 4 iterations
    assert np.allclose(w[1:], (n / sigma2)[1:] / (n / sigma2)[1:].sum())
    w_code = np.array(ppg.combination_weights(groups, "inversevar_code"))
    assert np.allclose(w_code[1:], (1 / sigma2)[1:] / (1 / sigma2)[1:].sum()) and np.isclose(w_code.sum(), 1)
    # N_k/σ²_k weights of iteration means are the minimum-variance ones: check on the known variances
    var_of_mean = np.array([4.0, 1.0, 2.0, 0.5]) / n[1:]
    combined = lambda u: float((u ** 2 * var_of_mean).sum())  # noqa: E731
    best = (1 / var_of_mean) / (1 / var_of_mean).sum()
    assert combined(best) < combined(w_code[1:]) and combined(best) < combined(np.full(4, 0.25))
    assert ppg.combination_weights([_group(0, 1, 1.0, 1.0)], "inversevar") == [1.0]   # N < 2: spp fallback


def test_tracer_pixel_moments_match_the_box_filtered_image():
    from scenes.cornell import cornell_box
    d = cornell_box(mi, 12, 8)
    d["sensor"]["film"]["rfilter"] = {"type": "box"}
    t = Tracer(mi.load_dict(d), TracerConfig(), PathTracing())
    res = t.render_pass(4, 3, moments=True)
    s1, s2 = res.moments
    assert res.moments.shape == (2, 8, 12, 3)
    assert np.allclose(s1 / 4, res.image, rtol=1e-4, atol=1e-6)           # lane // spp is the pixel
    assert np.all(s2 >= s1 * s1 / 4 * (1 - 1e-5)) and np.any(s2 > 1.01 * s1 * s1 / 4)
    one = t.render_pass(1, 3, moments=True).moments
    assert np.allclose(one[1], one[0] ** 2, rtol=1e-5, atol=1e-8)
    assert t.render_pass(4, 3).moments is None


class GroupedNoopGuide(NoopTrainingGuide):
    """Samples like PT; files its training passes in groups of 2 and combines them as PPG would."""
    name = "test-grouped-noop"
    mode = "discard"

    def update(self, records):
        super().update(records)
        return UpdateResult(image_group=(self.updates - 1) // 2)

    def combine_images(self, groups):
        self.seen = [(g.key, g.spp, g.passes) for g in groups]
        return ppg.combination_weights(groups, self.mode)


class GroupedInverseVarGuide(GroupedNoopGuide):
    mode = "inversevar"
    image_moments = True


from helpers.configs import tiny_config  # noqa: E402

BASE = tiny_config(scenes="[furnace]", budget="{spp: 24}", spp_per_pass=2, tracer="{compaction: 'off'}",
                   metrics="{reference_spp: 64, checkpoints_spp: [4, 20], save_snapshots: true}")


@pytest.mark.parametrize("guide", ["GroupedNoopGuide", "GroupedInverseVarGuide"])
def test_runner_weights_groups_as_the_guide_says(tmp_path, guide):
    path = tmp_path / "c.yaml"
    path.write_text(BASE)
    exp = config.load(str(path))
    scene, _ = loading.load("cornell-box", 16, 16)
    from harness.experiment.reference import render_native
    ref = render_native(scene, 7, 64, progress=False)
    spec = config.MethodSpec(label="g", method=f"test_ppg_combination:{guide}", config={})
    row, conv, image = cell.run_cell(exp, scene, ref, spec, seed=3)
    assert row.passes == 12 and row.training_passes == 4
    # the passes sample like PT, so each group's mean is a mean of PT passes with the same seeds
    pt = Tracer(scene, TracerConfig(compaction="off"), PathTracing())
    passes = np.stack([pt.render_pass(2, seeds.pass_seed(3, i)).image for i in range(12)]).astype(np.float64)
    groups = row.image_groups
    assert [(k, n) for k, n, _ in groups] == [("0", 4), ("1", 4), ("render", 16)]
    w = np.array([g[2] for g in groups])
    expected = w[0] * passes[:2].mean(0) + w[1] * passes[2:4].mean(0) + w[2] * passes[4:].mean(0)
    assert np.allclose(image, expected, rtol=1e-4, atol=1e-6) and np.isclose(w.sum(), 1)
    if guide == "GroupedNoopGuide":
        assert list(w) == [0, 0, 1]                                     # discard: the last group alone
        assert np.allclose(image, passes[4:].mean(0), rtol=1e-4, atol=1e-6)
        # checkpoints: inside training the last group is iteration 0; later the render passes so far
        assert [c["spp"] for c in conv[:2]] == [4, 20]
        assert np.allclose(conv[0]["image"], passes[:2].mean(0), rtol=1e-4, atol=1e-6)
        assert np.allclose(conv[1]["image"], passes[4:10].mean(0), rtol=1e-4, atol=1e-6)
    else:                                                               # N_k/σ̂²_k: the big group dominates
        assert w[2] > w[0] and w[2] > w[1] and np.all(w > 0)
    assert not np.allclose(image, passes.mean(0), rtol=1e-3)            # it really is not the plain average


def test_ppg_files_each_training_pass_under_its_iteration():
    from helpers.records import ppg_records as records
    from helpers.records import Bounds as _Bounds
    guide = ppg.PPG(combination="inversevar")
    assert guide.image_moments and not ppg.PPG().image_moments
    guide.prepare(_Bounds([0, 0, 0], [1, 1, 1]))
    keys = [guide.update(records(4, np.ones((4, 3)))).image_group for _ in range(7)]
    assert keys == [0, 1, 1, 2, 2, 2, 2]


@pytest.mark.parametrize("method,cfg", [("ppg", {"combination": "inversevar"}), ("vapg", {"combination": "discard"})])
def test_ppg_and_vapg_combinations_through_the_runner(tmp_path, method, cfg):
    path = tmp_path / "c.yaml"
    path.write_text(BASE.replace("budget: {spp: 24}", "budget: {spp: 48}"))
    exp = config.load(str(path))
    scene, _ = loading.load("cornell-box", 16, 16)
    from harness.experiment.reference import render_native
    ref = render_native(scene, 7, 64, progress=False)
    row, conv, image = cell.run_cell(exp, scene, ref, config.MethodSpec(method, method, cfg), seed=2)
    groups = row.image_groups
    # 24 passes, 8 training: iterations 0 (1 pass), 1 (2), 2 (4), 3 (1, unfinished), then the render passes
    assert [(k, n) for k, n, _ in groups] == [("0", 2), ("1", 4), ("2", 8), ("3", 2), ("render", 32)]
    w = np.array([g[2] for g in groups])
    assert np.isclose(w.sum(), 1) and np.all(np.isfinite(image)) and row.status == "ok"
    if cfg["combination"] == "discard":
        assert list(w) == [0, 0, 0, 0, 1]
    else:
        assert w[0] == 0 and np.all(w[1:] > 0) and w[-1] == w.max()   # the last 4, the big final group first
    assert row.relmse < 1.0
