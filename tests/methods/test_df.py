"""The DF guide (methods/df.py) on the shared tracer: batching, NRC target rewrite, the tracer contract,
bad input, memory release, and end-to-end unbiasedness. The numerical core is tested in test_df_core."""
from __future__ import annotations

import functools
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

torch = pytest.importorskip("torch")

from harness.render import loading  # noqa: E402
from harness.render.backend import init  # noqa: E402
from harness.experiment.reference import render_native  # noqa: E402
from harness.render.tracer import Tracer, TracerConfig  # noqa: E402
import methods  # noqa: E402
from methods import df  # noqa: E402
from methods.base import ConfigError, Records  # noqa: E402
from helpers import ROOT  # noqa: E402
from helpers.stats import assert_unbiased, pass_stats  # noqa: E402

mi = init()

# A smaller position grid keeps the tests fast; nothing tested here depends on the grid's size.
SMALL = {"grid_levels": 4}


# ---- batching ------------------------------------------------------------------------
def test_batch_plans_match_the_spec():
    B, MIN = 393216, 65536
    assert df.batch_plan(50_000, B, MIN, 5) == []
    assert df.batch_plan(1_000_000, B, MIN, 5) == [B, B, 213504]
    assert df.batch_plan(2_500_000, B, MIN, 5) == [B] * 5
    assert df.nrc_batch_plan(1_000_000, 2 ** 20, MIN, 4) == [249984] * 4
    assert df.nrc_batch_plan(2_500_000, 2 ** 20, MIN, 4) == [624896] * 4
    assert df.nrc_batch_plan(200_000, 2 ** 20, MIN, 4) == []            # 50,000 < 65,536: skipped
    # scaled to 128x128 pixels, as the guide does for small images
    s = 128 * 128 / 921600
    assert df.batch_plan(65536, int(B * s), int(MIN * s), 5) == [6912, 6912, 6912, 6912, 6912]


# ---- NRC target rewrite on hand-built records --------------------------------------------
def test_rewrite_targets_replace_normalise_and_safeguards():
    t = lambda *rows: torch.tensor(rows, dtype=torch.float32)  # noqa: E731
    f = t([0.5, 0.5, 0.5], [0.2, 0.4, 0.6], [1.0, 1.0, 1.0], [0.3, 0.3, 0.3])
    Li = t([9.0, 9.0, 9.0], [2.0, 2.0, 2.0], [4.0, 4.0, 4.0], [1.0, 1.0, 1.0])
    Le = t([1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.5, 0.5, 0.5])
    query = torch.tensor([True, False, True, True])
    S_own = t([2.0, 2.0, 2.0], [1.0, 1e-6, 0.5], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0])
    S_next = t([1.0, 2.0, 3.0], [5.0, 5.0, 5.0], [-1.0, 2.0, 0.0], [0.0, 0.0, 0.0])
    F = df.rewrite_targets(f, Li, Le, query, S_own, S_next, clamp_negative=True)
    # plain path: (Le + S_next) / S_own
    assert F[0].item() == pytest.approx(np.mean(0.5 * np.array([2.0, 2.0, 3.0]) / 2.0))
    # miss: MC value kept; the channel with S_own <= 1e-5 is not divided
    assert F[1].item() == pytest.approx(np.mean([0.2 * 2.0 / 1.0, 0.4 * 2.0, 0.6 * 2.0 / 0.5]))
    # negative cache output clamped at 0 in the replace step
    assert F[2].item() == pytest.approx(np.mean([0.0, 2.0, 0.0]))
    assert F[3].item() == pytest.approx(0.3 * 0.5)
    raw = df.rewrite_targets(f, Li, Le, query, S_own, S_next, clamp_negative=False)
    assert raw[2].item() == pytest.approx(np.mean([-1.0, 2.0, 0.0]))  # the released code's behaviour


# ---- configuration and registry ---------------------------------------------------------------------------
def test_variants_and_bad_options_fail_naming_the_key():
    assert methods.create("df-n").config.interpolation == "nearest"
    assert methods.create("df-l").config.interpolation == "linear" and methods.create("df-l").nrc is not None
    assert methods.create("df-l-nc").nrc is None
    for key, value in (("n_theta", 1), ("n_phi", 0), ("interpolation", "cubic"), ("position_encoding", "hash"),
                       ("lr", 0.0), ("lr", 0.31), ("nrc_lr", -1.0), ("nrc_lr", 0.09), ("bsdf_fraction", 1.0), ("training_subset", "first"),
                       ("inference", "cuda"), ("inputs", "grid"), ("blob_bins", 0)):
        with pytest.raises(ConfigError, match=key):
            df.DistributionFactorization(**{key: value})
    with pytest.raises(ConfigError, match="inference 'jit' needs inputs 'df'"):
        df.DistributionFactorization(inputs="one-blob", inference="jit")
    blob = df.DistributionFactorization(inputs="one-blob")      # auto: the torch path, which has the encoding
    assert blob.host and blob.inference_path == "torch"
    net = blob.trainer.net
    assert net.theta_in == 7 * 32 + 16 and net.phi_in == 7 * 32 + 12 + 4 and net.theta_grid is None
    assert len(blob.trainer.optimizers[0].param_groups) == 1    # no grid table, so no masked group


def test_missing_torch_is_one_clear_line():
    code = ("import sys; sys.modules['torch'] = None\n"
            "import methods\n"
            "try:\n    methods.create('df-l')\nexcept Exception as e:\n    print(type(e).__name__, '|', e)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          cwd=ROOT)   # the checkout: tests/methods would shadow the package
    out = proc.stdout.strip()
    assert out.startswith("ConfigError |") and "pip install torch==2.13.0" in out and "\n" not in out, out


# ---- a guide trained on the Cornell box ----------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def trained(name="cornell-box", res=24, nee=True, passes=6, spp=4, **overrides):
    s, _ = loading.load(name, res, res)
    guide = df.DistributionFactorization(**{**SMALL, **overrides})
    t = Tracer(s, TracerConfig(nee=nee, russian_roulette=False), guide)
    for i in range(passes):
        guide.update(t.render_pass(spp, 500 + i, collect=True).records)
    return s, t, guide


def queries(n=4, seed=0):
    """A few vertex inputs inside the Cornell box (positions, normals, wi)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.8, 0.8, (n, 3)).astype(np.float32)
    nrm = rng.normal(size=(n, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    wi = rng.normal(size=(n, 3)).astype(np.float32)
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    return p, nrm, wi


def square_grid(nu=256, nv=512):
    u = (np.arange(nu) + 0.5) / nu
    v = (np.arange(nv) + 0.5) / nv
    uu, vv = np.meshgrid(u, v, indexing="ij")
    z = 1 - 2 * uu
    r = np.sqrt(np.maximum(0, 1 - z * z))
    d = np.stack([r * np.cos(2 * np.pi * vv), r * np.sin(2 * np.pi * vv), z], axis=-1).reshape(-1, 3)
    return d.astype(np.float32), nu, nv


def cell_probabilities(g, p, n, wi, bins_u=16, bins_v=32, per_bin=1024):
    """Probability of each (u, v) cell under the guide: the v-integral exactly (the conditional's
    CDF), the u-integral by quadrature fine enough for the triangle wave's 1/1024 period in u."""
    from methods.blocks import density1d as core
    mode, k = g.config.interpolation, bins_u * per_bin
    U = (torch.arange(k, dtype=torch.float32) + 0.5) / k
    T = lambda a: torch.as_tensor(np.repeat(np.asarray(a, np.float32)[None], k, 0))  # noqa: E731
    with torch.inference_mode():
        pos, wi_t, aux = g._position(T(p)), T(wi), g._aux(T(n), None)
        net = g.inference
        p_u = core.pdf_1d(core.bin_densities(net.theta_logits(pos, wi_t, aux)), U, mode)
        P_phi = core.bin_densities(net.phi_logits(net.phi_features(pos, wi_t, aux), net.u_condition(U, mode)))
        cdf = torch.stack([core.cdf_1d(P_phi, torch.full((k,), e), mode) for e in np.linspace(0, 1, bins_v + 1)], 1)
        mass = p_u[:, None] * (cdf[:, 1:] - cdf[:, :-1])
    return mass.reshape(bins_u, per_bin, bins_v).mean(dim=1).double().numpy() / bins_u


def test_fresh_guide_is_uniform():
    g = df.DistributionFactorization(**SMALL)
    s, _ = loading.load("cornell-box", 8, 8)
    g.prepare(s)
    p, n, wi = queries(3)
    d, _, _ = square_grid(8, 16)
    pdf = g.pdf_np(np.repeat(p, len(d), 0), np.repeat(n, len(d), 0), np.repeat(wi, len(d), 0), np.tile(d, (3, 1)))
    assert np.allclose(pdf, 1 / (4 * math.pi), rtol=1e-6)


@pytest.mark.parametrize("interpolation,inputs", [("linear", "df"), ("nearest", "df"), ("linear", "one-blob")])
def test_trained_guide_pdf_integrates_to_one_and_matches_its_sampler(interpolation, inputs):
    """inputs 'one-blob' is the Fig. 4 pair's DF (NIS's one-blob context instead of grid | SH | OneBlob)."""
    s, t, g = trained(interpolation=interpolation, inputs=inputs)
    assert (g.trainer.net.theta_grid is None) == (inputs == "one-blob")
    assert g.stats["steps"] > 0
    d, nu, nv = square_grid()
    for i, (p, n, wi) in enumerate(zip(*queries(3, seed=1))):
        rep = lambda x: np.repeat(x[None], len(d), 0)  # noqa: E731
        pdf = g.pdf_np(rep(p), rep(n), rep(wi), d)
        # midpoint quadrature on the equal-area square: integral = mean(pdf) * 4 pi
        assert abs(pdf.mean() * 4 * math.pi - 1) < 0.01, (i, pdf.mean() * 4 * math.pi)
        assert pdf.max() > 1.2 / (4 * math.pi)   # trained: no longer uniform (20 % above it somewhere)
        # sampler vs pdf: chi-square over a 16 x 32 grid of the square
        m = 200_000
        xi = np.random.default_rng(10 + i).random((m, 2)).astype(np.float32)
        wo, pdf_s = g.sample_np(np.repeat(p[None], m, 0), np.repeat(n[None], m, 0), np.repeat(wi[None], m, 0), xi)
        again = g.pdf_np(np.repeat(p[None], m, 0), np.repeat(n[None], m, 0), np.repeat(wi[None], m, 0), wo)
        # equal, except where the float32 round trip through wo moves a sample across a bin edge of
        # DF-N's piecewise-constant pdf
        same = np.isclose(pdf_s, again, rtol=2e-3, atol=1e-7)
        assert same.mean() > 0.999, same.mean()
        u = np.clip((1 - wo[:, 2]) / 2, 0, 1 - 1e-7)
        v = np.mod(np.arctan2(wo[:, 1], wo[:, 0]) / (2 * np.pi), 1.0)
        obs = np.histogram2d(u, v, bins=[16, 32], range=[[0, 1], [0, 1]])[0].ravel()
        cell = cell_probabilities(g, p, n, wi).ravel()
        assert abs(cell.sum() - 1) < 1e-3
        exp = cell * m
        keep = exp > 5
        o, e = obs[keep], exp[keep] * obs[keep].sum() / exp[keep].sum()
        assert stats.chisquare(o, e * o.sum() / e.sum())[1] > 1e-3


def test_df_n_passes_the_shared_mitsuba_chi2_contract():
    """DF-N through tests/helpers/chi2.py (mitsuba.chi2.ChiSquareTest, spherical domain), as PPG: its pdf is
    constant on 16 x 32 cells that the 32 x 32 bins align with; 16 x 16 quadrature points per bin keep
    the weight of the bin edges, where the pdf jumps, small. (DF-L's conditional follows the triangle
    wave's 1/1024 period in u, finer than the test's in-bin quadrature; it is tested above with exact
    cell masses.)"""
    from helpers.chi2 import assert_sphere_sampler
    s, t, g = trained(interpolation="nearest")
    for p, n, wi in zip(*queries(2, seed=6)):
        rep = lambda x, m: np.repeat(x[None], m, 0)  # noqa: E731

        def sample(u2, p=p, n=n, wi=wi):
            xi = np.array(u2).T
            wo, pdf = g.sample_np(rep(p, len(xi)), rep(n, len(xi)), rep(wi, len(xi)), xi)
            return mi.Vector3f(wo.T.copy()), mi.Float(pdf)

        def pdf(wo, p=p, n=n, wi=wi):
            d = np.array(wo).T
            return mi.Float(g.pdf_np(rep(p, len(d)), rep(n, len(d)), rep(wi, len(d)), d))
        test = assert_sphere_sampler(sample, pdf, label="df-n", res=32, ires=16, sample_count=500_000)
        assert test.pdf_sum == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("inference", ["jit", "torch"])
def test_vertex_batch_through_drjit_matches_host_evaluation(inference):
    """Both render-time paths against the torch helpers: in-kernel Dr.Jit (the default) and host
    torch. The Dr.Jit path agrees to float round-off (its own exp/atan2, another summation order), which
    DF-L's φ-net amplifies: its triangle-wave input has frequencies up to 2^10 in u, so a sampled u
    that differs by 1e-7 moves the φ features by ~4e-4; hence the looser tolerances."""
    s, t, g = trained(inference=inference)
    assert g.host == (inference == "torch")
    atol, rtol = (1e-3, 3e-3) if inference == "jit" else (1e-5, 1e-4)
    p, n, wi = queries(512, seed=3)
    rng = np.random.default_rng(4)
    u2 = rng.random((512, 2)).astype(np.float32)
    wo_b = rng.normal(size=(512, 3)).astype(np.float32)
    wo_b /= np.linalg.norm(wo_b, axis=1, keepdims=True)
    pick = rng.random(512) < 0.6
    V = lambda a: mi.Vector3f(a.T.copy())  # noqa: E731
    from methods.base import Query
    q = Query(p=mi.Point3f(p.T.copy()), n=V(n), wi=V(wi))
    # the tracer passes the zero vector where no light sample can contribute: pdf_nee 0 there
    lit = rng.random(512) < 0.3
    wo_l = np.where(lit[:, None], wo_b, 0.0).astype(np.float32)
    gv = g.vertex(q, mi.Point2f(u2.T.copy()), V(wo_b), V(wo_l), mi.Bool(True), pick=mi.Bool(pick))
    wo = np.array(gv.wo).T
    _, pdf_s = g.sample_np(p, n, wi, u2)
    assert np.allclose(wo[pick], g.sample_np(p, n, wi, u2)[0][pick], atol=atol)
    assert np.allclose(np.array(gv.pdf_wo)[pick], pdf_s[pick], rtol=rtol)
    at_bsdf = g.pdf_np(p, n, wi, wo_b)
    assert np.allclose(np.array(gv.pdf_bsdf)[~pick], at_bsdf[~pick], rtol=rtol)
    pdf_nee = np.array(gv.pdf_nee)                                       # second φ pass at the light
    assert np.allclose(pdf_nee[lit], at_bsdf[lit], rtol=rtol) and np.all(pdf_nee[~lit] == 0)
    if inference == "jit":   # the compacted NEE pass (the default) equals the select form the megakernel uses
        assert g.jit_net().compacted
        g.jit.compacted = False
        whole = g.vertex(q, mi.Point2f(u2.T.copy()), V(wo_b), V(wo_l), mi.Bool(True), pick=mi.Bool(pick))
        g.jit.compacted = True
        assert np.allclose(np.array(whole.pdf_nee), pdf_nee, rtol=1e-6, atol=0)
    full = g.vertex(q, mi.Point2f(u2.T.copy()), V(wo_b), V(wo_b), mi.Bool(True))
    assert np.allclose(np.array(full.pdf_bsdf), at_bsdf, rtol=rtol) and np.allclose(np.array(full.pdf_wo), pdf_s, rtol=rtol)


def test_cache_queries_in_batches_equal_one_call_and_record_bytes_need_no_copy():
    """The NRC is evaluated on a pass's records INFER_ROWS at a time (memory bounded by that size, not
    by the record count) and gives what one whole-batch call gives. Records.nbytes counts what the
    host copies would take without making them."""
    s, t, g = trained(passes=2)
    records = t.render_pass(4, 900, collect=True).records
    assert records.nbytes() == sum(a.nbytes for a in records.numpy().values()) > 0
    b, _ = g.select(records)
    own = g._cache_inputs(b["p"], b["n"], b["wi"], b["roughness"], b["albedo_diffuse"], b["albedo_specular"])
    assert b["p"].shape[0] > 10 * 97
    whole = g.infer_in_batches(g.nrc.ema.module, own)
    g.INFER_ROWS = 97                                 # many batches, the last one partial
    batched = g.infer_in_batches(g.nrc.ema.module, own)
    assert batched.shape == whole.shape and torch.isfinite(whole).all()
    assert torch.allclose(batched, whole, rtol=1e-5, atol=1e-7)
    g._train_cache(b, 4)
    assert torch.isfinite(g._cache_targets(b)).all()   # the rewrite through the batched path


def test_targets_on_the_drawn_subset_equal_the_whole_pass_rewrite():
    """DF's targets are computed only for the records its steps use, and the cache is asked at a next
    vertex only where that is a smooth surface: F on the subset equals the rewrite of every record with
    every cache value (what the update did before), taken at the subset's rows."""
    s, t, g = trained(passes=2)
    b, _ = g.select(t.render_pass(4, 901, collect=True).records)
    n = b["p"].shape[0]
    b["next_query"] = b["next_query"] & (torch.arange(n) % 3 != 0)      # some misses among the records
    g._train_cache(b, 4)
    sizes, rows = g._df_subset(n, 4)
    assert 0 < rows.numel() == sum(sizes) <= n
    cache = g.nrc.ema.module
    with torch.inference_mode():
        S_own = cache(*g._cache_inputs(b["p"], b["n"], b["wi"], b["roughness"], b["albedo_diffuse"],
                                       b["albedo_specular"]))
        S_next = cache(*g._cache_inputs(b["next_p"], b["next_n"], -b["wo"], b["next_roughness"],
                                        b["next_albedo_diffuse"], b["next_albedo_specular"]))
    whole = df.rewrite_targets(b["bsdf_cos"], b["Li"], b["next_Le"], b["next_query"], S_own, S_next)
    sub = {k: (None if v is None else v[rows]) for k, v in b.items()}
    F = g._cache_targets(sub)
    assert F.shape == (rows.numel(),) and bool((~sub["next_query"]).any())
    assert torch.allclose(F, whole[rows], rtol=1e-5, atol=1e-7)


def test_an_update_flushes_dr_jits_cache_only_for_large_records(monkeypatch):
    """A training update hands Dr.Jit's freed blocks back only when the records it released reach
    FLUSH_ABOVE_BYTES (a small pass would re-fault every page of the next one)."""
    import drjit as dr
    from methods.blocks.torch_guide import RecordTensors
    s, t, g = trained(passes=1)
    flushes = []
    monkeypatch.setattr(dr, "flush_malloc_cache", lambda: flushes.append(1))
    records = t.render_pass(4, 910, collect=True).records
    g.update(records)
    assert flushes == []                                   # a 24x24 pass: far below 1 GiB
    records = t.render_pass(4, 911, collect=True).records
    monkeypatch.setattr(RecordTensors, "FLUSH_ABOVE_BYTES", records.nbytes())
    g.update(records)
    assert flushes == [1]


def test_ema_weights_are_the_ones_used_for_guiding():
    s, t, g = trained()
    p, n, wi = queries(64, seed=5)
    d = np.tile(np.array([[0.0, 1.0, 0.0]], np.float32), (64, 1))
    before = g.pdf_np(p, n, wi, d)
    with torch.no_grad():                       # perturb the raw (training) weights only
        for prm in g.trainer.net.parameters():
            prm.add_(torch.randn_like(prm))
    assert np.array_equal(g.pdf_np(p, n, wi, d), before)
    assert g.inference is g.trainer.ema.module


def test_exported_weights_reproduce_the_guide():
    s, t, g = trained()
    w = g.export_weights()
    assert w["config"]["n_theta"] == 16 and w["net.theta_grid.table"].ndim == 2
    assert not any(k.endswith("bias") for k in w)                       # bias-free MLPs, as DF
    fresh = df.DistributionFactorization(**SMALL)
    fresh.load_weights(w)
    p, n, wi = queries(256, seed=8)
    wo = -wi
    assert np.array_equal(fresh.pdf_np(p, n, wi, wo), g.pdf_np(p, n, wi, wo))
    assert not np.allclose(df.DistributionFactorization(**SMALL).pdf_np(p, n, wi, wo), g.pdf_np(p, n, wi, wo))


def test_bad_records_are_dropped_counted_and_never_reach_the_networks():
    s, _ = loading.load("cornell-box", 16, 16)
    g = df.DistributionFactorization(**SMALL, min_batch=1, nrc_min_batch=1, reference_pixels=256)
    g.prepare(s)
    n = 4096
    rng = np.random.default_rng(0)
    unit = rng.normal(size=(3, n)).astype(np.float32)
    unit /= np.linalg.norm(unit, axis=0)
    Li = rng.exponential(1.0, (3, n)).astype(np.float32)
    Li[0, :10] = np.nan
    Li[1, 10:20] = np.inf
    Li[2, 20:30] = 1e30                        # enormous but finite: kept
    pdf = rng.uniform(0.1, 1.0, n).astype(np.float32)
    pdf[30:40] = 0.0
    pdf[40:50] = np.nan
    rec = Records.from_fields(p=mi.Point3f(rng.uniform(-0.9, 0.9, (3, n)).astype(np.float32)), n=mi.Vector3f(unit),
                  wi=mi.Vector3f(unit), wo=mi.Vector3f(-unit), pdf=mi.Float(pdf), Li=mi.Color3f(Li),
                  bsdf_cos=mi.Color3f(np.full((3, n), 0.2, np.float32)), bounce=mi.UInt32(np.zeros(n, np.uint32)),
                  sample_index=mi.UInt32(np.arange(n, dtype=np.uint32)), roughness=mi.Float(np.zeros(n, np.float32)),
                  albedo_diffuse=mi.Color3f(np.full((3, n), 0.5, np.float32)), albedo_specular=mi.Color3f(np.zeros((3, n), np.float32)),
                  Ls_nee=mi.Color3f(np.zeros((3, n), np.float32)), next_query=mi.Bool(rng.random(n) < 0.5),
                  next_p=mi.Point3f(rng.uniform(-0.9, 0.9, (3, n)).astype(np.float32)), next_n=mi.Vector3f(unit),
                  next_roughness=mi.Float(np.zeros(n, np.float32)), next_albedo_diffuse=mi.Color3f(np.full((3, n), 0.5, np.float32)),
                  next_albedo_specular=mi.Color3f(np.zeros((3, n), np.float32)), next_Le=mi.Color3f(np.zeros((3, n), np.float32)),
                  size=n, spp=1)
    g.update(rec)
    assert g.stats["dropped_records"] == 40 and g.stats["steps"] > 0 and g.stats["nrc_steps"] > 0
    # the update released the record arrays it copied (the harness reads only counts afterwards)
    assert rec.get("p") is None and rec.get("next_p") is None and rec.size == n
    for module in (g.trainer.net, g.inference):
        assert all(torch.isfinite(prm).all() for prm in module.parameters())
    p, nn, wi = queries(16)
    assert np.all(np.isfinite(g.pdf_np(p, nn, wi, wi)))


def test_pass_without_usable_records_is_skipped_with_a_warning(capsys):
    g = df.DistributionFactorization(**SMALL)
    s, _ = loading.load("cornell-box", 8, 8)
    g.prepare(s)
    g.update(Records(size=0, spp=1))
    assert g.stats["skipped_passes"] == 1 and "no usable records" in capsys.readouterr().err


def test_end_training_frees_training_state_and_cache():
    s, t, g = trained(passes=2)
    g2 = df.DistributionFactorization(**SMALL)
    g2.prepare(s)
    t2 = Tracer(s, TracerConfig(russian_roulette=False), g2)
    g2.update(t2.render_pass(4, 1, collect=True).records)
    before = g2.memory()
    out = g2.end_training()
    after = g2.memory()
    assert before["method_training"] > 0 and before["cache"] > 0
    assert after["method_training"] == 0 and after["cache"] == 0 and g2.nrc is None
    assert after["method_inference"] == before["method_inference"]
    assert out["passes"] == 1
    img = t2.render_pass(4, 2).image                      # still renders from the EMA networks
    assert np.all(np.isfinite(img)) and img.mean() > 0


# ---- roughness input -------------------------------------------------------------------------------------------
def feature(r):
    """DF's roughness feature for roughness r (sqrt of the microfacet alpha; 1 diffuse, 0 smooth)."""
    return 1.0 - np.exp(-np.asarray(r, np.float64))


def test_roughness_feature_is_one_minus_exp_of_sqrt_alpha():
    g = df.DistributionFactorization(**SMALL)
    n = torch.nn.functional.normalize(torch.randn(4, 3), dim=1)
    sent = torch.tensor([1.0, 0.2, 0.0, 0.16])        # diffuse, GGX alpha 0.2, smooth, principled roughness 0.4
    got = g._aux(n, sent)[:, 2].numpy()
    assert np.allclose(got, feature([1.0, math.sqrt(0.2), 0.0, 0.4]), rtol=1e-5, atol=1e-7)
    assert got[2] == 0                                  # 0 stays 0: not remapped to diffuse
    # no roughness at all (product inputs skipped on an all-diffuse scene): every lane is diffuse
    assert np.allclose(g._aux(n, None)[:, 2].numpy(), feature(1.0), rtol=1e-6)


class FeatureProbe(df.DistributionFactorization):
    """DF that keeps each query's position and the roughness feature it computed for it (host path:
    the tracer hands it only the lanes that need a query, so delta-only lanes never appear)."""

    def vertex(self, query, u2, wo_bsdf, wo_nee, active, pick=None):
        rough = None if query.roughness is None else query.roughness.torch()
        self.seen = getattr(self, "seen", []) + [
            (np.array(query.p).T.copy(), None if rough is None else rough.numpy().copy(),
             self._aux(self._vec(query.n), rough)[:, 2].numpy().copy())]
        return super().vertex(query, u2, wo_bsdf, wo_nee, active, pick)


def test_roughness_feature_per_bsdf_kind_through_the_tracer():
    """Diffuse surfaces get 1 - exp(-1), the GGX 0.2 conductor 1 - exp(-sqrt 0.2), principled 0.4
    1 - exp(-0.4), in queries and in the training records (tests/helpers/roughness.py's scene)."""
    from helpers import roughness
    g = FeatureProbe(**SMALL, inference="torch")
    t = Tracer(roughness.scene(), TracerConfig(russian_roulette=False), g)
    assert t.effective()["product_inputs"] is True
    rec = t.render_pass(2, 3, collect=True).records
    p = np.concatenate([x[0] for x in g.seen])
    got = np.concatenate([x[2] for x in g.seen])
    alpha, hits = roughness.expected(p)
    assert (np.delete(hits, roughness.MIRROR) > 20).all() and hits[roughness.MIRROR] == 0, hits
    assert np.allclose(got, feature(np.sqrt(alpha)), rtol=1e-5, atol=1e-7)
    assert np.isclose(got, feature(math.sqrt(0.2)), rtol=1e-5).any() and np.isclose(got, feature(1.0)).any()
    r = rec.numpy()
    own = g._aux(torch.as_tensor(r["n"]), torch.as_tensor(r["roughness"]))[:, 2].numpy()
    assert np.allclose(own, feature(np.sqrt(roughness.expected(r["p"])[0])), rtol=1e-5, atol=1e-7)


def test_without_roughness_inputs_every_lane_is_diffuse():
    """On an all-diffuse scene the tracer sends no query roughness; DF's feature is the diffuse one
    there and in its records, which still carry roughness (1 everywhere)."""
    s, _ = loading.load("cornell-box", 12, 12)
    g = FeatureProbe(**SMALL, inference="torch")
    t = Tracer(s, TracerConfig(russian_roulette=False), g)
    assert t.effective()["product_inputs"] is False
    r = t.render_pass(2, 3, collect=True).records.numpy()
    assert g.seen and all(x[1] is None for x in g.seen)
    assert np.allclose(np.concatenate([x[2] for x in g.seen]), feature(1.0), rtol=1e-6)
    assert r["roughness"].size > 100 and np.all(r["roughness"] == 1.0)
    own = g._aux(torch.as_tensor(r["n"]), torch.as_tensor(r["roughness"]))[:, 2].numpy()
    assert np.allclose(own, feature(1.0), rtol=1e-6)


# ---- end to end ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("nee,interpolation", [(True, "linear"), (False, "nearest")])
def test_df_unbiased_on_cornell_box(nee, interpolation):
    s, t, g = trained(nee=nee, interpolation=interpolation)
    ref = np.stack([render_native(s, 7, 256, progress=False, seed_offset=7000 + 16 * i) for i in range(16)])
    ours = np.stack([t.render_pass(16, 900 + i).image for i in range(32)]).astype(np.float64)
    assert_unbiased(ours, ref.astype(np.float64), label=f"df {interpolation} nee={nee}")


def test_df_unbiased_on_furnace():
    s, t, g = trained("furnace", 16, True, passes=3)
    mean, se, _, _ = pass_stats(np.stack([t.render_pass(16, 900 + i).image for i in range(8)]).astype(np.float64), 4)
    expected = loading.furnace_expected(7)
    assert np.all(np.abs(mean - expected) < 3 * se + 1e-5 * expected), (mean, expected, se)
