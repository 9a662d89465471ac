"""NPM (methods/npm.py) beyond the registry contract: the loss and its gradient, the safeguards, the
targets' bookkeeping, the EMA at render time, the mixture with the BSDF, batch coverage, options.
The vMF numerics themselves are tests/methods/test_vmf.py."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from harness.render.backend import init

mi = init()
import drjit as dr  # noqa: E402

import methods  # noqa: E402
from helpers.records import npm_records as _records, unit_directions as _unit  # noqa: E402
from harness.render import loading  # noqa: E402
from harness.metrics import image_metrics  # noqa: E402
from harness.experiment.reference import render_native  # noqa: E402
from harness.experiment.cell import learn_from_pass  # noqa: E402
from harness.render.tracer import Tracer, TracerConfig  # noqa: E402
from methods.base import ConfigError, Query  # noqa: E402
from methods.blocks import vmf  # noqa: E402
from methods.npm import NPMTrainer, npm_loss  # noqa: E402
from helpers.stats import assert_unbiased  # noqa: E402

INV_4PI = 1 / (4 * math.pi)


# ---- options ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key,value", [("lobes", 0), ("activation", "relu"), ("preset", "fast"), ("lr", 0.0),
                                       ("lr", -1e-3), ("lr", 0.11), ("bsdf_fraction", 0.0), ("bsdf_fraction", 1.0),
                                       ("ema_decay", 1.0), ("grad_clamp", 0.0)])
def test_bad_options_fail_at_construction_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        methods.create("npm", {key: value})


def test_presets_set_alpha_and_an_explicit_value_wins():
    assert methods.create("npm").config.bsdf_fraction == 0.5
    assert methods.create("npm", {"preset": "df-protocol"}).config.bsdf_fraction == 0.3
    assert methods.create("npm", {"preset": "npm-code"}).config.bsdf_fraction == 0.5
    assert methods.create("npm", {"preset": "df-protocol", "bsdf_fraction": 0.4}).config.bsdf_fraction == 0.4
    assert methods.create("npm", {"lobes": 16}).trainer.net.mlp[-1].out_features == 64


# ---- network ------------------------------------------------------------------------------------------
def test_network_shape_has_no_biases_and_the_paper_grid():
    net = methods.create("npm").trainer.net
    assert net.n_input_dims == 48
    assert all(m.bias is None for m in net.modules() if isinstance(m, torch.nn.Linear))
    assert [m.in_features for m in net.mlp if isinstance(m, torch.nn.Linear)] == [48, 64, 64, 64]
    assert net.grid.resolutions == [8, 12, 16, 23, 32, 44, 62, 87] and net.grid.n_entries == 1_033_288
    assert float(net.grid.table.detach().abs().max()) <= 1e-4


# ---- loss and gradients -------------------------------------------------------------------------------
def test_loss_gradient_equals_finite_differences():
    gen = torch.Generator().manual_seed(3)
    b = 6
    raw = (torch.randn(b, 32, generator=gen, dtype=torch.float64) * 0.7).requires_grad_(True)
    wo = _unit(b, gen, torch.float64)
    F, p = torch.rand(b, generator=gen, dtype=torch.float64) + 0.1, torch.rand(b, generator=gen, dtype=torch.float64) + 0.05

    def loss(r):
        return npm_loss(torch.exp(vmf.mixture_log_pdf(wo, *vmf.mixture_from_raw(r))), F, p)

    assert torch.autograd.gradcheck(loss, (raw,), eps=1e-6, atol=1e-7)
    # d log vMF / dκ = 1/κ - coth κ + μ·ω at small κ too (no polynomial approximation); with the
    # exponent written κ(μ·ω - 1), log C takes the +1: d log C / dκ = 1/κ - coth κ + 1
    k = torch.tensor([1e-3, 0.1, 0.9, 5.0, 300.0], dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(vmf.log_normalisation(k).sum(), k)
    assert torch.allclose(g, 1 / k - 1 / torch.tanh(k) + 1, rtol=1e-6, atol=1e-9)


def test_a_few_hundred_steps_recover_a_single_lobe_within_two_degrees():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    mu_t, kappa_t = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8]), dim=0), 20.0

    def target(wo):
        return torch.exp(vmf.lobe_log_pdf(wo, mu_t.expand(len(wo), 1, 3), torch.full((len(wo), 1), kappa_t))[:, 0])

    def inputs(n):
        return 0.4 + 0.2 * torch.rand(n, 3, generator=gen), _unit(n, gen), torch.rand(n, 3, generator=gen)

    def kl(net, n=20_000):   # KL(target || q), estimated with samples of the target
        wo = vmf.sample_lobe(mu_t.expand(n, 3), torch.full((n,), kappa_t), torch.rand(n, generator=gen),
                             torch.rand(n, generator=gen))
        with torch.no_grad():
            q = vmf.mixture_log_pdf(wo, *trainer.mixture(net(*inputs(n))))
        return float((torch.log(target(wo)) - q).mean())

    trainer = NPMTrainer()
    before = kl(trainer.ema.module)
    for _ in range(200):
        wo = _unit(4096, gen)
        trainer.step(dict(zip(("pos", "wi", "aux"), inputs(4096)), wo=wo, F=target(wo),
                          p=torch.full((4096,), INV_4PI)))
    after = kl(trainer.ema.module)
    assert after < 0.02 * before, (before, after)
    with torch.no_grad():
        w, mu, kappa = trainer.mixture(trainer.ema.module(*inputs(2000)))
    resultant = 1 / torch.tanh(kappa) - 1 / kappa          # the lobes' mean resultant lengths
    mean = torch.nn.functional.normalize((w[..., None] * resultant[..., None] * mu).sum(dim=1).mean(dim=0), dim=0)
    assert math.degrees(math.acos(min(float(mean @ mu_t), 1.0))) < 2.0


# ---- safeguards ---------------------------------------------------------------------------------------
def test_gradient_safeguard_zeroes_non_finite_and_clamps_from_above_only():
    trainer = NPMTrainer()
    g = torch.tensor([math.nan, math.inf, -math.inf, 5.0, -5.0, 0.5, 150 / 128])
    out = trainer._safeguard(g)
    assert torch.equal(out, torch.tensor([0.0, 0.0, 0.0, 150 / 128, -5.0, 0.5, 150 / 128]))
    assert int(trainer.gradients_zeroed) == 3 and int(trainer.gradients_clamped) == 1


def test_the_safeguard_sits_on_the_raw_outputs_of_a_real_step():
    """A batch whose F/p is huge gives raw-output gradients above the clamp: the step goes through with
    the clamped gradient, the count says how many entries, and the weights stay finite."""
    gen = torch.Generator().manual_seed(4)
    trainer = NPMTrainer()
    n = 256
    wo = _unit(n, gen)
    F = torch.ones(n)
    F[:8] = 1e8
    out = trainer.step(dict(pos=torch.rand(n, 3, generator=gen), wi=_unit(n, gen), aux=torch.rand(n, 3, generator=gen),
                            wo=wo, F=F, p=torch.full((n,), INV_4PI)))
    assert not out["skipped"] and int(trainer.gradients_clamped) > 0
    assert all(torch.isfinite(p).all() for p in trainer.net.parameters())


def test_bad_records_are_dropped_and_counted_exactly():
    gen = torch.Generator().manual_seed(5)
    n = 1000
    pdf = np.full(n, INV_4PI)
    pdf[:7] = 0.0
    pdf[7:10] = np.nan
    Li = np.ones((n, 3))
    Li[10:15, 1] = np.nan
    Li[15:17] = np.inf
    p = np.full((n, 3), 0.5)
    p[17, 0] = np.nan
    g = methods.create("npm", {"batch": 256, "min_batch": 128})
    result = g.update(_records(n, gen, pdf=pdf, Li=Li, p=p))
    assert result.rejected == 18 and g.stats["dropped_records"] == 18 and g.stats["records"] == n - 18
    assert g.stats["steps"] > 0 and all(torch.isfinite(q).all() for q in g.trainer.net.parameters())


def test_a_pass_without_usable_records_skips_its_step_with_a_warning(capsys):
    gen = torch.Generator().manual_seed(6)
    g = methods.create("npm", {"batch": 256, "min_batch": 128})
    result = g.update(_records(300, gen, pdf=np.zeros(300)))
    assert result.rejected == 300 and g.stats["skipped_passes"] == 1 and g.stats["steps"] == 0
    assert "no usable records" in capsys.readouterr().err


# ---- targets ------------------------------------------------------------------------------------------
def test_targets_use_f_without_the_cosine_the_mis_factor_and_the_throughput_floor():
    g = methods.create("npm", {"bsdf_fraction": 0.3})
    t = lambda *rows: torch.tensor(rows, dtype=torch.float32)  # noqa: E731
    cos = 0.6
    wo = t([0.8, 0.0, cos], [0.8, 0.0, cos], [0.8, 0.0, cos], [1.0, 0.0, 0.0])
    b = dict(n=t(*[[0.0, 0.0, 1.0]] * 4), wo=wo, bsdf_cos=t([0.3, 0.6, 0.9], [0.3, 0.6, 0.9], [0.3, 0.6, 0.9], [1.0, 1.0, 1.0]),
             Li=t([2.0, 4.0, 6.0], [2.0, 4.0, 6.0], [2.0, 4.0, 6.0], [1.0, 1.0, 1.0]),
             beta=t([1.0, 1.0, 1.0], [1.0, 1e-6, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]),
             pdf=t(2.0, 2.0, 2.0, 1.0), pdf_guide=t(1.5, 1.5, 0.0, 1.0))
    F = g.targets(b).numpy()
    f = np.array([0.3, 0.6, 0.9]) / cos                        # f·cos / |cos|
    m = 0.7 * 1.5 / 2.0                                         # (1 - alpha) q_g / p
    assert np.isclose(F[0], np.mean(f * [2.0, 4.0, 6.0]) * m, rtol=1e-6)
    assert np.isclose(F[1], np.mean(f * [2.0, 0.0, 6.0]) * m, rtol=1e-6)     # β <= 1e-5: L = 0 there
    assert F[2] == 0.0                                          # the guide was not in the mixture: m = 0
    assert F[3] == 0.0                                          # |cos| < 1e-6: f = 0
    plain = methods.create("npm", {"mis_aware": False}).targets(b).numpy()
    assert np.isclose(plain[2], np.mean(f * [2.0, 4.0, 6.0]), rtol=1e-6)


def test_records_from_a_plastic_vertex_carry_no_guide_pdf():
    """NPM never guides a BSDF with a delta lobe: at a smooth plastic the tracer keeps BSDF sampling,
    so the records' guide pdf is 0 and their MIS-aware target is 0 (kept, counted)."""
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "path"},
        "sensor": {"type": "perspective", "fov": 40, "to_world": mi.ScalarTransform4f().look_at([0, 0, 3], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(3), "bsdf": {"type": "plastic"}},
        "light": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}})
    g = methods.create("npm")
    tracer = Tracer(scene, TracerConfig(), g)
    rec = tracer.render_pass(4, 1, collect=True).records.numpy()
    assert rec["bounce"].size > 100 and np.all(rec["pdf_guide"] == 0)
    g.update(tracer.render_pass(4, 2, collect=True).records)
    assert g.stats["zero_target_records"] == g.stats["records"] > 0


# ---- render time --------------------------------------------------------------------------------------
def _query(n, normal=(0.0, 0.0, 1.0), wi=(0.0, 0.0, 1.0), flags=None):
    full = lambda v: mi.Vector3f(*(dr.full(mi.Float, float(c), n) for c in v))  # noqa: E731
    return Query(p=full((0.5, 0.5, 0.5)), n=full(normal), wi=full(wi), flags=flags)


def test_the_first_guide_is_the_broad_lobe_times_the_cosine():
    """EMA weights start at 0: every lobe is κ = 1 around (-1, 0, 0), and the render-time guide is
    that lobe times the cosine lobe around the face-forwarded normal."""
    g = methods.create("npm")
    n = 512
    gen = torch.Generator().manual_seed(8)
    wo = np.asarray(_unit(n, gen))
    q = np.array(g.pdf(_query(n, normal=(0.0, 0.0, -1.0)), mi.Vector3f(np.ascontiguousarray(wo.T)), mi.Bool(True)))
    mu_p, kappa_p, _ = vmf.product(torch.tensor([[-1.0, 0.0, 0.0]], dtype=torch.float64), torch.ones(1, dtype=torch.float64),
                                   torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64),   # n' = -n: wi is on +z
                                   torch.full((1,), vmf.COSINE_KAPPA, dtype=torch.float64))
    expect = torch.exp(vmf.lobe_log_pdf(torch.tensor(wo, dtype=torch.float64), mu_p[None].expand(n, 1, 3),
                                        kappa_p[None].expand(n, 1)))[:, 0].numpy()
    assert np.allclose(q, expect, rtol=2e-5)


def test_rendering_uses_the_ema_weights():
    gen = torch.Generator().manual_seed(9)
    g = methods.create("npm", {"batch": 256, "min_batch": 128})
    g.update(_records(2000, gen, Li=np.asarray(torch.rand(2000, 3, generator=gen, dtype=torch.float64)) * 5))
    n = 256
    wo = np.asarray(_unit(n, gen))
    q = np.array(g.pdf(_query(n), mi.Vector3f(np.ascontiguousarray(wo.T)), mi.Bool(True)))
    ones = torch.ones(n, dtype=torch.bool)

    def pdf_of(net):
        g.inference = net
        with torch.no_grad():
            args = (torch.full((n, 3), 0.5), torch.tensor([[0.0, 0.0, 1.0]]).expand(n, 3),
                    vmf_aux(n), torch.tensor([[0.0, 0.0, 1.0]]).expand(n, 3), ones)
            return torch.exp(vmf.mixture_log_pdf(torch.tensor(wo), *g._render_mixture(*args))).numpy()

    ema, raw = g.trainer.ema.module, g.trainer.net
    assert np.allclose(q, pdf_of(ema), rtol=1e-5) and not np.allclose(q, pdf_of(raw), rtol=1e-3)
    g.inference = ema


def vmf_aux(n):
    from methods.blocks.encodings import vertex_aux
    return vertex_aux(torch.tensor([[0.0, 0.0, 1.0]]).expand(n, 3), None)


def _flags_of(bsdf, n):
    return dr.full(mi.UInt32, int(bsdf.flags()), n)


def test_a_bsdf_with_a_delta_lobe_is_never_guided():
    g = methods.create("npm")
    n = 64
    plastic, diffuse = mi.load_dict({"type": "plastic"}), mi.load_dict({"type": "diffuse"})
    u2 = mi.Point2f(dr.full(mi.Float, 0.3, n), dr.full(mi.Float, 0.6, n))
    z = mi.Vector3f(0, 0, 1)
    for bsdf, guided in ((plastic, False), (diffuse, True)):
        v = g.vertex(_query(n, flags=_flags_of(bsdf, n)), u2, z, z, mi.Bool(True))
        alpha, pdf = np.array(v.alpha), np.array(v.pdf_wo)
        assert np.all(alpha == (0.5 if guided else 1.0)) and np.all((pdf > 0) == guided)


@pytest.mark.parametrize("bsdf", [{"type": "diffuse"}, {"type": "roughconductor", "alpha": 0.2},
                                  {"type": "roughdielectric", "alpha": 0.3}], ids=lambda d: d["type"])
def test_mixture_with_a_non_uniform_guide_is_unbiased(bsdf):
    """E[f·cos / p] under the one-sample mixture (alpha 0.3, the guide's own samples and pdfs) equals
    the BSDF's albedo estimated by BSDF sampling alone."""
    torch.manual_seed(10)
    g = methods.create("npm", {"bsdf_fraction": 0.3})
    with torch.no_grad():
        for prm in g.inference.parameters():
            prm.normal_(0.0, 0.3)
    b = mi.load_dict(bsdf)
    n = 1_000_000
    rng = np.random.default_rng(11)
    wi = np.array([0.3, -0.2, 0.93])
    wi /= np.linalg.norm(wi)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(si.n)
    si.wi = mi.Vector3f(float(wi[0]), float(wi[1]), float(wi[2]))
    ctx = mi.BSDFContext()
    u = rng.random((5, n)).astype(np.float32)
    F = lambda a: mi.Float(a)  # noqa: E731
    query = _query(n, wi=tuple(wi), flags=_flags_of(b, n))
    # BSDF sampling alone: the reference
    bs, w_b = b.sample(ctx, si, F(u[0]), mi.Point2f(F(u[1]), F(u[2])))
    ref = np.array(w_b)[0]
    # the mixture: strategy first (u[3] against alpha), then that strategy's sample
    v = g.vertex(query, mi.Point2f(F(u[1]), F(u[2])), bs.wo, mi.Vector3f(0, 0, 1), mi.Bool(True))
    alpha = np.array(v.alpha)
    assert np.all(alpha == 0.3)
    pick_guide = mi.Bool(u[3] >= alpha)
    f_g, pdf_b_g = b.eval_pdf(ctx, si, v.wo, pick_guide)
    f = dr.select(pick_guide, f_g, w_b * bs.pdf)
    p_bsdf = dr.select(pick_guide, pdf_b_g, bs.pdf)
    p_guide = dr.select(pick_guide, v.pdf_wo, v.pdf_bsdf)
    est = np.array(f / (0.3 * p_bsdf + 0.7 * p_guide))[0]
    est = np.where(np.isfinite(est), est, 0.0)
    assert float(np.mean(np.array(pick_guide))) > 0.6            # the guide's branch is really taken
    assert float(np.std(np.array(v.pdf_wo))) > 0.01               # and the guide is not uniform
    diff = est.mean() - ref.mean()
    se = math.sqrt(est.var() / n + ref.var() / n)
    assert abs(diff) < 4 * se, (est.mean(), ref.mean(), se)


# ---- end to end ---------------------------------------------------------------------------------------
def _trained_tracer(scene, nee, passes=4, spp=4):
    g = methods.create("npm")
    tracer = Tracer(scene, TracerConfig(nee=nee, russian_roulette=False), g)
    for i in range(passes):
        learn_from_pass(g, tracer.render_pass(spp, 300 + i, collect=True))
    g.end_training()
    return tracer


def test_unbiased_without_nee_and_error_falls_with_spp_after_the_freeze():
    res = 16
    scene = loading.load("cornell-box", res, res)[0]
    tracer = _trained_tracer(scene, nee=False)
    ours = np.stack([tracer.render_pass(16, 900 + i).image for i in range(32)]).astype(np.float64)
    ref_passes = np.stack([render_native(scene, 7, 256, progress=False, seed_offset=8000 + 16 * i)
                           for i in range(16)]).astype(np.float64)
    assert_unbiased(ours, ref_passes, label="npm, no NEE")
    ref = ref_passes.mean(axis=0)
    err_16 = image_metrics(ours[0], ref)["relmse"]
    err_512 = image_metrics(ours.mean(axis=0), ref)["relmse"]
    assert err_512 < err_16 / 8, (err_16, err_512)


# ---- batches ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("subset,uniform", [("random", True), ("prefix", False)])
def test_the_trained_subset_covers_the_image_uniformly(subset, uniform):
    """Per 8x8 tile, the records that reach a step are in proportion to the tile's records (χ²);
    taking the buffer's prefix (records in image order) fails the same test."""
    from scipy import stats as st
    gen = torch.Generator().manual_seed(12)
    w = h = 64
    spp = 2
    n = w * h * spp
    pixel = np.arange(n) // spp
    tile = (pixel // w // 8) * (w // 8) + (pixel % w) // 8
    # the tile index rides in the record's position, so a step's batch says where its records came from
    p = np.stack([tile / 64.0, np.full(n, 0.5), np.full(n, 0.5)], axis=1)
    g = methods.create("npm", {"batch": 512, "min_batch": 128, "training_subset": subset})
    seen = []
    g.trainer.step = lambda batch: (seen.append(batch["pos"][:, 0].clone()), {"loss": 0.0, "skipped": False})[1]
    g.box = (torch.full((3,), 0.5), torch.ones(3))
    g.update(_records(n, gen, spp=spp, pixels=w * h, p=p, sample_index=np.arange(n, dtype=np.uint32)))
    got = np.rint(torch.cat(seen).numpy() * 64.0).astype(int)
    assert 0 < got.size < n
    counts = np.bincount(got, minlength=64)
    expected = np.bincount(tile, minlength=64) / n * got.size
    p_value = st.chisquare(counts, expected).pvalue
    assert (p_value > 1e-4) == uniform, p_value


def test_grid_rows_without_gradient_keep_value_moments_and_step_count():
    """NPM's optimizer is the masked Adam: a step on records in one corner of the scene leaves every
    other grid row bit-identical with zero moments and step count 0; the MLP matrices all move."""
    gen = torch.Generator().manual_seed(13)
    g = methods.create("npm", {"batch": 256, "min_batch": 128})
    table = g.trainer.net.grid.table
    before = table.detach().clone()
    mats = [m.weight.detach().clone() for m in g.trainer.net.mlp if isinstance(m, torch.nn.Linear)]
    p = np.full((512, 3), 0.1) + 0.01 * np.asarray(torch.rand(512, 3, generator=gen, dtype=torch.float64))
    g.update(_records(512, gen, p=p, Li=np.full((512, 3), 3.0)))
    assert g.stats["steps"] == 2
    moved = (table.detach() != before).any(dim=1)
    state = g.trainer.optimizers[0].state[table]
    assert 0 < int(moved.sum()) < table.shape[0] // 100
    assert torch.equal(state["step"][~moved], torch.zeros_like(state["step"][~moved]))
    assert float(state["exp_avg"][~moved].abs().max()) == 0.0 and float(state["exp_avg_sq"][~moved].abs().max()) == 0.0
    assert int(state["step"].max()) == 2
    assert all(not torch.equal(a, m.weight.detach()) for a, m in
               zip(mats, [m for m in g.trainer.net.mlp if isinstance(m, torch.nn.Linear)]))
    assert g.trainer.ema.steps == 2   # one EMA update per step (its formula: tests/methods/test_df_core.py)


def test_guide_counters_reach_the_cell_row(tmp_path):
    """A cell's row carries the guide's own counters (steps, dropped records, zeroed and clamped
    gradients), so a run that lost training data says so in the results."""
    from harness.experiment import cell, config
    path = tmp_path / "npm-row.yaml"
    path.write_text("name: npm-row\nscenes: [furnace]\nmethods: [npm]\nbudget: {spp: 16}\nspp_per_pass: 4\n"
                    "runs: 1\nwidth: 8\nheight: 8\nmetrics: {reference_spp: 16}\n")
    exp = config.load(str(path))
    scene, _ = loading.load("furnace", 8, 8)
    ref = np.full((8, 8, 3), loading.furnace_expected(6), np.float32)
    row, _, _ = cell.run_cell(exp, scene, ref, exp.methods[0], 0)
    summary = row.guide_summary
    for key in ("steps", "dropped_records", "gradients_zeroed", "gradients_clamped", "skipped_nonfinite_steps"):
        assert key in summary, key
    assert summary["passes"] == 1 and summary["bsdf_fraction"] == 0.5


def test_time_ops_rows():
    rows = methods.create("npm").time_ops([256], repeats=1)
    assert rows[0]["batch"] == 256 and all(rows[0][k] > 0 for k in ("infer_ms", "guide_ms", "train_step_ms"))
