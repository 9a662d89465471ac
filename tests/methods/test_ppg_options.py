"""PPG options beyond the basic guide: box filters (energy bookkeeping), the variance-aware targets
(vapg), the learned selection probability, image combinations and the BSDF fallbacks."""
from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest

from harness.render import loading
from harness.render.backend import init
from harness.experiment.reference import render_native
from harness.render.tracer import Tracer, TracerConfig
from methods import ppg
from methods.base import ImageGroup
from helpers.stats import assert_unbiased
from helpers.ppg import frozen_passes, trained_forest
from helpers.records import Bounds as _Bounds
from helpers.records import ppg_records as records

mi = init()
import drjit as dr  # noqa: E402


# ---- box filters -------------------------------------------------------------------------------------------
def _inside_area(uv, h):
    """Area of the square of side h centred on uv that lies inside [0, 1]^2 (analytic)."""
    ext = np.clip(np.minimum(uv + h[:, None] / 2, 1.0) - np.maximum(uv - h[:, None] / 2, 0.0), 0, None)
    return ext[:, 0] * ext[:, 1]


def test_directional_box_splat_conserves_energy_except_the_border_loss():
    f = trained_forest(seed=21).reset(0.01)          # a refined, empty building forest
    rng = np.random.default_rng(22)
    n = 20000
    uv = rng.random((n, 2))
    uv[:2000] = rng.random((2000, 2)) * 0.01         # many records at the u = 0 and v = 0 borders
    uv[2000:3000, 0] = 1 - 1e-3 * rng.random(1000)
    tree = rng.integers(0, f.n_trees, n)
    value = rng.exponential(1.0, n)
    _, _, depth = f.locate(tree, uv)
    h = 0.5 ** depth
    kept = value * _inside_area(uv, h) / h ** 2       # the border loss, measured analytically
    assert kept.sum() < 0.99 * value.sum()            # the test really loses energy at the borders
    counts = f.splat(tree, uv, value, np.ones(n), "box")
    assert np.isclose(f.sums.sum(), kept.sum(), rtol=1e-10)
    per_tree = np.bincount(f.tree_of, weights=f.sums.sum(axis=1), minlength=f.n_trees)
    assert np.allclose(per_tree, np.bincount(tree, weights=kept, minlength=f.n_trees), rtol=1e-10)
    assert np.allclose(f.weight, np.bincount(tree, minlength=f.n_trees))   # W grows by w, not by the kept share
    assert counts["splatted"] == n


def test_directional_box_splat_on_the_uniform_grid():
    """16x16 grid of depth-4 cells: a cell centre keeps its energy, a cell corner shares it by four."""
    f = ppg.DTreeForest.single_node(1).reset(0.01)
    f.splat(np.zeros(2, np.int64), np.array([[3.5 / 16, 9.5 / 16], [5 / 16, 7 / 16]]), np.array([1.0, 8.0]),
            np.ones(2), "box")
    node, slot, _ = f.locate(np.zeros(5, np.int64), np.array([[3.5, 9.5], [4.5, 6.5], [4.5, 7.5], [5.5, 6.5],
                                                             [5.5, 7.5]]) / 16)
    assert f.sums[node[0], slot[0]] == 1.0
    assert np.allclose(f.sums[node[1:], slot[1:]], 2.0) and np.isclose(f.sums.sum(), 9.0)


def test_spatial_box_filter_shares_sum_to_the_box_volume_inside_the_cube():
    st = ppg.STree.over_box([0, 0, 0], [2, 1, 1])
    st.refine(np.array([50000.0]), 4000)               # 16 leaves of different sizes along x, y, z
    st.refine(np.arange(len(st.leaf_tree)) * 700.0, 4000)
    rng = np.random.default_rng(5)
    x = rng.random((5000, 3)) * 2.0                     # the cube is [0, 2]^3: part of the boxes stick out
    x[:1000, 2] = rng.random(1000) * 0.05
    _, tree, size = st.lookup(x)
    rec, trees, share = st.box_overlaps(x, size)
    per_record = np.bincount(rec, weights=share, minlength=len(x))
    inside = np.prod(np.clip(np.minimum(x + size / 2, 2.0) - np.maximum(x - size / 2, 0.0), 0, None), axis=1)
    expected = inside / np.prod(size, axis=1)
    assert expected.min() < 0.9 and np.isclose(expected.max(), 1.0)   # both cases occur
    assert np.allclose(per_record, expected, rtol=1e-10)
    assert set(trees) <= set(st.leaf_tree[st.leaf_tree >= 0])
    # each record's own leaf receives a share, and interior records spread over neighbours too
    own = np.zeros(len(x), bool)
    own[rec[trees == tree[rec]]] = True
    assert own.all() and len(rec) > 1.5 * len(x)


def test_stochastic_spatial_filter_matches_the_box_filter_in_expectation():
    """Leaf weights from many jittered copies of interior records match the box filter's (z-test)."""
    st = ppg.STree.over_box([0, 0, 0], [1, 1, 1])
    st.refine(np.array([30000.0]), 4000)
    rng = np.random.default_rng(8)
    x = 0.25 + 0.5 * rng.random((200, 3))               # interior: the boxes stay inside the cube
    _, _, size = st.lookup(x)
    rec, trees, share = st.box_overlaps(x, size)
    n_trees = int(st.leaf_tree.max()) + 1
    box = np.bincount(trees, weights=share, minlength=n_trees)
    k = 400
    jittered = np.repeat(x, k, axis=0) + np.repeat(size, k, axis=0) * (rng.random((len(x) * k, 3)) - 0.5)
    _, t_jit, _ = st.lookup(np.clip(jittered, 0, 1))
    hits = np.bincount(t_jit, minlength=n_trees) / k
    se = np.sqrt(np.maximum(hits * (1 - hits / len(x)), 1e-12) / k)
    assert np.all(np.abs(hits - box) < 4 * se + 1e-9), (hits, box)


# ---- vapg ----------------------------------------------------------------------------------------------------
def test_sqrt_build_is_sqrt_of_energy_times_cell_area():
    f = trained_forest(seed=31, n_trees=2).reset(0.01)
    rng = np.random.default_rng(32)
    f.splat(rng.integers(0, 2, 3000), rng.random((3000, 2)) ** 2, rng.exponential(1.0, 3000), np.ones(3000), "nearest")
    raw = f.sums.copy()
    f.build(sqrt_leaves=True)
    leaf = f.child < 0
    d = np.repeat(f.depth[:, None], 4, axis=1)
    assert np.allclose(f.sums[leaf], np.sqrt(raw[leaf] * 4.0 ** -d[leaf]))
    nodes, slots = np.nonzero(~leaf)                  # inner slots re-aggregate the transformed leaves
    assert np.allclose(f.sums[nodes, slots], f.sums[f.child[nodes, slots]].sum(axis=1))


def test_pixel_estimate_half_width_and_constant_image():
    img = np.full((20, 30, 3), 0.7)
    assert ppg.pixel_filter_half_width(img) == 2                   # int(3/(1 + 1e-3)) = 2
    half = img.copy()
    half[:, :15] = 0
    assert ppg.pixel_filter_half_width(half) == 4                  # int(3/(sqrt(0.5) + 1e-3)) = 4
    assert np.allclose(ppg.pixel_estimate(img), 0.7 + 1e-3)        # clamp-to-edge keeps a constant image
    assert ppg.pixel_filter_half_width(np.zeros((3, 50, 3))) == 2  # capped at min(W, H) - 1
    rng = np.random.default_rng(1)
    noisy = rng.exponential(1.0, (16, 16, 3))
    est = ppg.pixel_estimate(noisy)
    assert est.std() < 0.3 * noisy.std() and abs(est.mean() - noisy.mean()) < 0.1


def test_vapg_full_target_uses_the_pixel_estimate_and_mis_compensation():
    s, _ = loading.load("cornell-box", 4, 2)
    guide = ppg.PPG(distribution="full", spatial_filter="nearest", directional_filter="nearest")
    assert guide.config.distribution == "full" and "sample_index" in guide.record_fields
    guide.prepare(s)
    # before the first build: no MIS compensation (m = 1 even where p_g > 0) and I_px = 0.5
    guide._train(records(1, np.full((1, 3), 2.0), pdf=np.array([4.0]), pdf_guide=np.array([1.0])))
    assert np.isclose(guide.building.sums.sum(), (2.0 * 4.0 / 0.5) ** 2 / 4.0)
    guide.building = guide.sampling.reset(guide.config.rho)
    image = np.zeros((2, 4, 3))
    image[:, :2] = 2.0
    guide.observe_pass(image, 4)
    guide.update(records(2, np.ones((2, 3)), pdf=np.ones(2)))        # iteration 0 ends: first build, I_px
    assert guide.built
    est = guide._estimate
    assert est.shape == (8, 3) and np.allclose(est, ppg.pixel_estimate(image).reshape(-1, 3))
    before = guide.building.sums.sum()
    Li, beta, pdf, pg = np.array([[1.0, 2, 3]]), np.array([[0.5, 0.5, 0.5]]), np.array([2.0]), np.array([1.0])
    guide.update(records(1, Li, pdf=pdf, beta=beta, pdf_guide=pg, sample_index=np.array([4 * 5 + 1]), spp=4))
    pixel = 5                                          # lane 21 at 4 spp
    expect = (np.mean(Li * beta * pdf / est[pixel]) * (pg / pdf)) ** 2 / pdf
    assert np.isclose(guide.building.sums.sum() - before, expect[0], rtol=1e-6)


# ---- learned selection probability --------------------------------------------------------------------------
def _selection_records(rng, n, bsdf_matches):
    """Directions drawn from the current mixture of a 'BSDF' lobe p_b and a uniform 'guide' p_g; the
    product P equals the lobe (bsdf_matches) or is uniform."""
    pb = rng.choice([0.05, 3.0], n)                    # a two-valued lobe density
    pg = np.full(n, 1 / (4 * np.pi))
    product = pb if bsdf_matches else pg
    return product, pb, pg, 0.5 * pb + 0.5 * pg


@pytest.mark.parametrize("bsdf_matches", [True, False])
def test_selection_probability_follows_the_better_strategy(bsdf_matches):
    opt = ppg.SelectionAdam(2)
    rng = np.random.default_rng(4)
    for _ in range(20):
        P, pb, pg, p = _selection_records(rng, 400, bsdf_matches)
        leaf = rng.integers(0, 2, 400)
        opt.train(leaf, P, pb, pg, p, np.ones(400))
    alpha = opt.alpha()
    assert np.all(alpha > 0.8) if bsdf_matches else np.all(alpha < 0.2), alpha
    assert np.all(np.abs(opt.theta) <= 20)


def test_selection_takes_one_step_per_two_records_and_copies_state_on_split():
    opt = ppg.SelectionAdam(3, max_steps=100)
    leaf = np.repeat([0, 1, 2], [7, 10, 1])
    ones = np.ones(len(leaf))
    assert opt.train(leaf, ones, ones, ones * 0.5, ones, ones) == 3 + 5 + 0
    assert list(opt.t) == [3, 5, 0] and opt.acc[0] == 1 and opt.acc[2] == 1   # odd ones wait for the next pass
    opt.train(np.array([2]), *(np.ones(1),) * 5)
    assert opt.t[2] == 1
    capped = ppg.SelectionAdam(1, max_steps=4)
    n = 1000
    assert capped.train(np.zeros(n, np.int64), *(np.ones(n),) * 5) == 4          # the documented cap
    opt.take(np.array([1, 1, 0]))
    assert list(opt.t) == [5, 5, 3] and opt.theta[0] == opt.theta[1]
    huge = ppg.SelectionAdam(1)
    for _ in range(50):                                # θ is clamped to [-20, 20] whatever the gradient
        huge.train(np.zeros(200, np.int64), np.full(200, 1e30), np.full(200, 1e3), np.full(200, 1e-3),
                   np.full(200, 1e-3), np.ones(200))
    assert np.abs(huge.theta[0]) <= 20 and 2e-9 <= huge.alpha()[0] <= 1 - 2e-9


def test_learned_alpha_is_an_evaluated_per_leaf_array():
    s, t, guide = trained("cornell-box", 24, True, selection="learned")
    assert guide.stats["selection_steps"] > 0
    a = guide._alpha
    assert dr.width(a) == guide.sampling.n_trees and np.all(np.array(a) >= 2e-9) and np.all(np.array(a) <= 1)
    assert not np.allclose(np.array(a), 0.5)          # it moved away from σ(0)


# ---- end to end: the options stay unbiased ---------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def trained(name, res, nee, passes=7, spp=4, **config):
    s, _ = loading.load(name, res, res)
    guide = ppg.PPG(**config)
    t = Tracer(s, TracerConfig(nee=nee, russian_roulette=False), guide)
    for i in range(passes):
        res_ = t.render_pass(spp, 500 + i, collect=True)
        guide.observe_pass(res_.image, spp)
        guide.update(res_.records)
    guide.end_training()
    return s, t, guide


@pytest.mark.parametrize("config", [
    {"distribution": "full"},
    {"distribution": "simple", "spatial_filter": "box"},
    {"selection": "learned"},
], ids=["vapg-full", "vapg-simple-box", "ppg-learned-alpha"])
def test_options_unbiased_on_cornell_box(config):
    s, t, guide = trained("cornell-box", 24, True, **config)
    assert guide.built
    ref = np.stack([render_native(s, 7, 256, progress=False, seed_offset=7000 + 16 * i) for i in range(12)])
    assert_unbiased(frozen_passes(t, 48, 32), ref.astype(np.float64), label=str(config))


# ---- fallbacks -------------------------------------------------------------------------------------------------
def test_no_finite_bounds_or_no_energy_falls_back_to_bsdf_sampling():
    guide = ppg.PPG()
    with pytest.warns(RuntimeWarning, match="not finite"):
        guide.prepare(_Bounds([0, 0, 0], [np.inf, 1, 1]))
    guide.update(records(4, np.ones((4, 3))))
    guide.end_training()
    assert guide.fallback and not guide.built and float(np.array(guide._alpha)[0]) == 1.0
    empty = ppg.PPG()
    empty.prepare(_Bounds([0, 0, 0], [1, 1, 1]))
    for _ in range(3):
        empty.update(records(0, np.zeros((0, 3))))
    with pytest.warns(RuntimeWarning, match="falls back to BSDF sampling"):
        empty.end_training()
    assert not empty.built and float(np.array(empty._alpha)[0]) == 1.0
    lit = ppg.PPG()
    lit.prepare(_Bounds([0, 0, 0], [1, 1, 1]))
    lit.update(records(4, np.ones((4, 3))))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lit.end_training()
    assert lit.built and float(np.array(lit._alpha)[0]) == 0.5
