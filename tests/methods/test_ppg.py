"""PPG's spatial tree, forest copies, record handling, and the guide end to end (unbiased, helps)."""
from __future__ import annotations

import functools

import numpy as np
import pytest

from harness.render import loading
from harness.render.backend import init
from harness.experiment.reference import render_native
from harness.render.tracer import Tracer, TracerConfig
from methods.pt import PathTracing
from methods import ppg
from methods.base import ConfigError
from helpers.ppg import frozen_passes, trained
from helpers.records import ppg_records as records
from helpers.stats import assert_unbiased, pass_stats

mi = init()
import drjit as dr  # noqa: E402


def test_stree_threshold_sequences():
    assert [ppg.stree_threshold(12000, k, 4) for k in range(4)] == [12000, 16970, 24000, 33941]
    assert [ppg.stree_threshold(4000, k, 1) for k in range(4)] == [2000, 2828, 4000, 5656]


def test_stree_cube_refinement_axes_and_device_lookup():
    st = ppg.STree.over_box([-1, 0, 2], [3, 1, 2.5])
    assert np.allclose(st.lo, [-1, 0, 2]) and st.extent == 4.0          # keeps min, edge = max extent
    source, scale = st.refine(np.array([10000.0]), 4000)
    leaves = np.nonzero(st.child[:, 0] < 0)[0]
    assert len(leaves) == 4 and np.allclose(scale[st.leaf_tree[leaves]], 0.25)  # 10000/4 <= 4000
    assert list(st.axis[:3]) == [0, 1, 1] and np.all(source[st.leaf_tree[leaves]] == 0)
    assert np.all(st.axis[leaves] == 2)                                     # splits cycle x, y, z
    rng = np.random.default_rng(0)
    x = st.lo + rng.random((5000, 3)) * st.extent
    _, host_tree, size = st.lookup(x)
    dev = st.to_device(mi)
    tree, dsize = ppg.device_stree_lookup(mi, dr, dev, mi.Point3f(x.T.astype(np.float32)), True, with_size=True)
    assert np.mean(np.array(tree) == host_tree) > 0.999                      # float32 vs float64 at split planes
    assert np.allclose(np.array(dsize).T, size)


def deep_stree(depth=20, point=(0.3, 0.7, 0.55)):
    """An S-tree over the unit cube refined ``depth`` times around ``point`` (one leaf split per
    refinement), deeper than the lookup's start grid, plus its leaves' host boxes."""
    st = ppg.STree.over_box([0, 0, 0], [1, 1, 1])
    for _ in range(depth):
        _, tree, _ = st.lookup(np.array([point]))
        weights = np.zeros(int(st.leaf_tree.max()) + 1)
        weights[tree[0]] = 10.0
        source, scale = st.refine(weights, 6.0)     # the heavy leaf splits once: 10/2 <= 6
        leaves = np.nonzero(st.child[:, 0] < 0)[0]
        st.leaf_tree[leaves] = np.arange(len(leaves), dtype=np.int32)
    return st


def test_device_stree_lookup_from_start_grid_equals_host_descent_on_a_deep_tree():
    """The lookup starts at its cell of a 2^4 grid (12 splits) and descends the rest; on a tree of
    depth 20 it must reach the host's leaf and box size everywhere: near the deep point, uniformly,
    and on the cell faces and the cube's faces (q = 0, 1/16, ..., 1), where rounding would show.
    Points on a 2^-24 lattice keep the float32 device and the float64 host arithmetic exact."""
    st = deep_stree()
    rng = np.random.default_rng(3)
    lattice = lambda a: np.round(a * 2 ** 24) / 2 ** 24          # noqa: E731
    near = lattice(np.clip(np.array([0.3, 0.7, 0.55]) + rng.normal(0, 1e-4, (20000, 3)), 0, 1))
    uniform = lattice(rng.random((20000, 3)))
    faces = rng.integers(0, 17, (20000, 3)) / 16.0
    mixed = np.where(rng.random((20000, 3)) < 0.5, faces, uniform)
    x = np.concatenate([near, uniform, faces, mixed, [[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]])
    node, host_tree, size = st.lookup(x)
    assert st.child[node, 0].max() < 0 and np.log2(np.prod(size, axis=1)).min() == -20   # depth-20 leaves reached
    dev = st.to_device(mi)
    tree, dsize = ppg.device_stree_lookup(mi, dr, dev, mi.Point3f(x.T.astype(np.float32)), True, with_size=True)
    assert np.array_equal(np.array(tree), host_tree)
    assert np.array_equal(np.array(dsize).T, size.astype(np.float32))
    assert np.array_equal(np.array(ppg.device_stree_lookup(mi, dr, dev, mi.Point3f(x.T.astype(np.float32)), True)),
                          host_tree)


def test_fixed_alpha_picks_first_and_renders_the_same_image():
    """With a fixed α the tracer picks the strategy before asking, and PPG descends each lane's tree
    once (the sample or the pdf at the BSDF's sample). The image must equal the one of the
    two-descent path (the same guide, answering every lane in full)."""
    s, t, guide = trained("cornell-box", 24, True)
    assert guide.fixed_bsdf_fraction is not None

    class Full(ppg.PPG):
        fixed_bsdf_fraction = None
    full = Full(bsdf_fraction=0.5)
    t_full = Tracer(s, TracerConfig(nee=True, russian_roulette=False), full)
    full.__dict__.update(guide.__dict__)
    a, b = t.render_pass(8, 4321).image, t_full.render_pass(8, 4321).image
    assert np.asarray(a).mean() > 0
    assert np.allclose(a, b, rtol=1e-5, atol=1e-7)


def test_take_trees_copies_topology_and_energy():
    rng = np.random.default_rng(1)
    f = ppg.DTreeForest.single_node(3).reset(0.01)
    f.splat_nearest(rng.integers(0, 3, 5000), rng.random((5000, 2)) ** 3, rng.random(5000), np.ones(5000))
    f.build()
    g = ppg.take_trees(f, np.array([2, 0, 2]))
    uv = rng.random((2000, 2))
    for new, old in ((0, 2), (1, 0), (2, 2)):
        assert np.allclose(g.pdf_np(np.full(2000, new), uv), f.pdf_np(np.full(2000, old), uv))
    assert list(g.nodes_per_tree()) == [f.nodes_per_tree()[2], f.nodes_per_tree()[0], f.nodes_per_tree()[2]]
    assert np.allclose(g.weight, f.weight[[2, 0, 2]])


def test_bad_options_fail_naming_the_key():
    for key, value in (("rho", 0.0), ("bsdf_fraction", 1.0), ("bsdf_fraction", 0.0), ("spatial_threshold", -1.0),
                       ("spatial_filter", "gauss"), ("max_depth", 40), ("distribution", "product"),
                       ("directional_filter", "tent"), ("combination", "last"), ("selection", "kl"),
                       ("selection_loss", "l1"), ("selection_max_steps", 0)):
        with pytest.raises(ConfigError, match=key):
            ppg.PPG(**{key: value})


def test_bad_records_are_rejected_counted_and_never_reach_the_tree():
    s, _ = loading.load("cornell-box", 8, 8)
    guide = ppg.PPG()
    guide.prepare(s)
    n = 10
    Li = np.ones((n, 3))
    Li[0, 0], Li[1, 1], Li[2, 2], Li[3, 0] = np.nan, np.inf, -1.0, 1e30
    pdf = np.ones(n)
    pdf[4] = 0.0
    fcos = np.ones((n, 3))
    fcos[5, 1], fcos[6, 2] = np.nan, -0.5
    guide.update(records(n, Li, pdf, bsdf_cos=fcos))
    assert guide.stats["rejected"] == 6                   # NaN, Inf, negative Li; zero pdf; NaN, negative f·cos
    # the pass finished iteration 0: its trees are now the sampling trees
    assert guide.sampling.weight.sum() == 4               # the enormous one is finite and kept
    assert np.all(np.isfinite(guide.sampling.sums)) and guide.sampling.total.sum() > 0
    assert guide.stats["splatted"] == 4


@pytest.mark.parametrize("distribution", ["radiance", "simple", "full"])
def test_record_values_on_the_device_equal_the_float64_formulas(distribution):
    """The per-record validity, value = target/p and selection product PPG computes in Dr.Jit
    against the formulas in NumPy float64: invalid records (non-finite or negative L·β or f·cos,
    p <= 0) exactly, the values to float64 round-off, with a pixel estimate and MIS compensation."""
    rng = np.random.default_rng(3)
    n, spp = 4000, 4
    Li, beta, fcos = (rng.exponential(size=(n, 3)) for _ in range(3))
    beta[rng.random(n) < 0.1] *= 1e-6                       # below the β·p firefly test
    Li[rng.random(n) < 0.02, 0] = np.nan
    fcos[rng.random(n) < 0.02, 1] = -0.5
    pdf = rng.exponential(size=n)
    pdf[rng.random(n) < 0.02] = 0.0
    pdf_guide = np.where(rng.random(n) < 0.2, 0.0, rng.exponential(size=n))
    index = rng.integers(0, 64 * spp, n)
    guide = ppg.PPG(distribution=distribution)
    guide.built = True
    guide._estimate = rng.exponential(size=(64, 3)) + 0.01
    r = records(n, Li, pdf, beta=beta, bsdf_cos=fcos, pdf_guide=pdf_guide, sample_index=index.astype(np.uint32), spp=spp)
    got = guide._record_values(r, with_product=True)
    # the formulas, on what the device sees (float32 inputs)
    Li, beta, fcos, pdf, pdf_guide = (np.asarray(a, np.float32).astype(np.float64) for a in (Li, beta, fcos, pdf, pdf_guide))
    acc = Li * beta
    valid = (np.all(np.isfinite(acc) & (acc >= 0), axis=1) & np.all(np.isfinite(fcos) & (fcos >= 0), axis=1)
             & np.isfinite(pdf) & (pdf > 0))
    p = np.where(valid, pdf, 1.0)
    radiance = np.where((beta * p[:, None] > ppg.FIREFLY_BETA_PDF) & valid[:, None], Li, 0.0)
    relative = np.mean(np.where(valid[:, None], acc, 0) * p[:, None] / guide._estimate[index // spp], axis=1)
    m = np.where(pdf_guide > 0, pdf_guide / p, 1.0)
    target = {"radiance": radiance.mean(axis=1),
              "simple": (np.mean(np.where(valid[:, None], fcos, 0) * radiance, axis=1) * m) ** 2,
              "full": (relative * m) ** 2}[distribution]
    assert np.array_equal(np.array(got["valid"]), valid) and 0 < valid.sum() < n
    assert np.allclose(np.array(got["value"]), np.where(valid, target / p, 0.0), rtol=1e-12, atol=0)
    product = np.mean(radiance * np.where(valid[:, None], fcos, 0), axis=1) if distribution == "radiance" else relative
    assert np.allclose(np.array(got["product"]), product, rtol=1e-12, atol=0)


def test_enormous_radiance_is_kept_and_the_beta_p_test_drops_fireflies():
    """L_c = acc_c/β_c only where β_c·p > 1e-4; enormous finite values are splatted as they are."""
    s, _ = loading.load("cornell-box", 8, 8)
    for distribution in ("radiance", "full"):
        guide = ppg.PPG(distribution=distribution, directional_filter="nearest", spatial_filter="nearest")
        guide.prepare(s)
        beta = np.array([[1.0, 1, 1], [1e-5, 1e-5, 1e-5], [1e-5, 1.0, 1.0], [1.0, 1, 1]])
        Li = np.array([[2.0, 2, 2], [1e6, 1e6, 1e6], [1e6, 3.0, 3.0], [1e30, 1e30, 1e30]])
        guide.update(records(4, Li, pdf=np.full(4, 2.0), beta=beta))
        # radiance: record 1 loses all channels (β·p = 2e-5); full uses acc·p, which never divides by β
        assert guide.stats["splatted"] == (3 if distribution == "radiance" else 4) and guide.stats["rejected"] == 0
        total = guide.sampling.total.sum()
        if distribution == "radiance":   # values L̂/p: 2/2, 0, (0 + 3 + 3)/3/2, 1e30/2
            assert np.isclose(total, 1 + 1 + 0.5e30, rtol=1e-6)
        else:                            # (mean(acc·p/0.5))² / p with no estimate yet; acc = Li·β
            acc = Li * beta
            expect = ((acc * 2.0 / 0.5).mean(axis=1) ** 2 / 2.0).sum()
            # the vapg build turns leaf sums into sqrt(s·4^-d): compare the squared, area-weighted sums
            leaf = guide.sampling.child < 0
            area = 0.25 ** guide.sampling.depth[:, None].repeat(4, axis=1)[leaf]
            assert np.isclose((guide.sampling.sums[leaf] ** 2 / area).sum(), expect, rtol=1e-5)
        assert np.all(np.isfinite(guide.sampling.sums))


@functools.lru_cache(maxsize=None)
@pytest.mark.parametrize("nee", [True, False])
def test_ppg_unbiased_on_cornell_box(nee):
    s, t, guide = trained("cornell-box", 32, nee)
    assert guide.built and guide.stats["builds"] >= 3
    ref = np.stack([render_native(s, 7, 256, progress=False, seed_offset=7000 + 16 * i) for i in range(16)])
    assert_unbiased(frozen_passes(t, 64, 32), ref.astype(np.float64), label=f"ppg nee={nee}")  # heavy tails: 64 passes


def test_ppg_unbiased_on_furnace():
    s, t, guide = trained("furnace", 16, True, passes=3)
    mean, se, _, _ = pass_stats(frozen_passes(t, 8, 16), 4)
    expected = loading.furnace_expected(7)
    assert np.all(np.abs(mean - expected) < 3 * se + 1e-5 * expected), (mean, expected, se)


def test_ppg_beats_pt_where_guiding_is_easy():
    """Cornell box without NEE: the light is found only by sampling, so learning its direction pays."""
    from harness import metrics
    s, t, guide = trained("cornell-box", 96, False, passes=15)
    ref = render_native(s, 7, 4096, progress=False)
    pt = Tracer(s, TracerConfig(nee=False, russian_roulette=False), PathTracing())
    ours = frozen_passes(t, 16, 4).mean(axis=0)
    base = np.stack([pt.render_pass(4, 900 + i).image for i in range(16)]).mean(axis=0)
    r_ppg, r_pt = metrics.image_metrics(ours, ref)["relmse"], metrics.image_metrics(base, ref)["relmse"]
    assert r_ppg < 0.6 * r_pt, (r_ppg, r_pt)
