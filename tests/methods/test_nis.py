"""NIS (methods/nis.py) beyond the registry contract: hand-valued couplings (PL, PQ) and their
inverses, the one-blob encoding, the square map, the flow's normalisation and sample/pdf agreement,
the loss estimators on a 1-D toy with exact answers, a toy fit, the guide in the tracer, and its
in-kernel (Dr.Jit) render path against the torch path."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from harness.render.backend import init

mi = init()
import drjit as dr  # noqa: E402

import methods  # noqa: E402
from harness.checks.contract import SIGNIFICANCE, mixture_chi2  # noqa: E402
from harness.render import loading  # noqa: E402
from harness.experiment.reference import render_native  # noqa: E402
from harness.render.tracer import Tracer, TracerConfig  # noqa: E402
from methods import nis  # noqa: E402
from methods.base import ConfigError, Query  # noqa: E402
from methods.blocks.encodings import one_blob_gaussian  # noqa: E402
from helpers.stats import assert_unbiased, pass_stats  # noqa: E402

F64 = torch.float64


def _x(*v, dtype=F64):
    return torch.tensor(v, dtype=dtype)


# ---- couplings: hand values ----------------------------------------------------------------------------
def test_pl_coupling_hand_values():
    Q = nis.pl_masses(_x(0.0, math.log(3.0))[None], 0.0)
    assert torch.allclose(Q, _x(0.25, 0.75)[None])
    y, lq = nis.pl_forward(_x(0.25, 0.75, 1.0), Q.expand(3, 2))
    assert torch.allclose(y, _x(0.125, 0.625, 1.0)) and math.isclose(math.exp(float(lq[1])), 1.5)
    x, _ = nis.pl_inverse(_x(0.625), Q)
    assert math.isclose(float(x), 0.75)


def test_pq_coupling_hand_values():
    k1 = nis.pq_knots(_x(0.0)[None], _x(0.0, math.log(3.0))[None], 0.0, False)
    assert torch.allclose(k1[1], _x(0.5, 1.5)[None])          # q(x) = 1/2 + x, C(x) = x/2 + x²/2
    y, lq = nis.pq_forward(_x(0.5), *k1)
    assert math.isclose(float(y), 0.375) and math.isclose(math.exp(float(lq)), 1.0)
    assert math.isclose(float(nis.pq_inverse(_x(0.375), *k1)[0]), 0.5)
    # K = 2: the width floor leaves the widths at 1/2, so the floor may stay on
    k2 = nis.pq_knots(_x(0.0, 0.0)[None], _x(0.0, 0.0, math.log(3.0))[None], 1e-3, False)
    assert torch.allclose(k2[1], _x(2 / 3, 2 / 3, 2.0)[None])
    expand = [t.expand(3, -1) for t in k2]
    y, lq = nis.pq_forward(_x(0.5, 0.75, 1.0), *expand)
    assert torch.allclose(y, _x(1 / 3, 7 / 12, 1.0)) and math.isclose(math.exp(float(lq[1])), 4 / 3)
    assert math.isclose(float(nis.pq_inverse(_x(7 / 12), *k2)[0]), 0.75)


@pytest.mark.parametrize("bins", [1, 2, 7, 32])
def test_pq_identity_has_no_nan(bins):
    """All raw parameters 0: q ≡ 1, C(x) = x and C⁻¹(y) = y; the textbook root would be 0/0 here."""
    n = 1001
    knots = nis.pq_knots(torch.zeros(n, bins), torch.zeros(n, bins + 1))
    x = torch.linspace(0, 1, n)
    y, lq = nis.pq_forward(x, *knots)
    back, lq_inv = nis.pq_inverse(x, *knots)
    assert torch.allclose(y, x, atol=1e-7) and torch.allclose(back, x, atol=1e-7)
    assert torch.allclose(lq, torch.zeros(n), atol=1e-6) and torch.allclose(lq_inv, torch.zeros(n), atol=1e-6)


def _random_pq(n, scale, gen, dtype=torch.float32, bins=32):
    return nis.pq_knots(torch.randn(n, bins, generator=gen, dtype=dtype) * scale,
                        torch.randn(n, bins + 1, generator=gen, dtype=dtype) * scale)


@pytest.mark.parametrize("scale", [1.0, 3.0, 6.0])
def test_pq_density_integrates_to_one_and_is_the_cdf_derivative(scale):
    gen = torch.Generator().manual_seed(int(scale))
    knots = _random_pq(1, scale, gen, F64)
    # the density is piecewise linear: with its knots among the 20,001 points the trapezoid rule is exact
    x = torch.sort(torch.cat([torch.linspace(0, 1, 20_001, dtype=F64), knots[2][0]])).values
    rows = [t.expand(x.numel(), -1) for t in knots]
    q = torch.exp(nis.pq_forward(x, *rows)[1])
    assert abs(float(torch.trapezoid(q, x)) - 1.0) < 1e-6
    # central differences of C equal q away from the knots
    X = knots[2][0]
    xs = torch.rand(2000, generator=gen, dtype=F64)
    xs = xs[(xs[:, None] - X[None]).abs().min(dim=1).values > 1e-5]
    rows = [t.expand(xs.numel(), -1) for t in knots]
    h = 1e-6
    diff = (nis.pq_forward(xs + h, *rows)[0] - nis.pq_forward(xs - h, *rows)[0]) / (2 * h)
    q = torch.exp(nis.pq_forward(xs, *rows)[1])
    assert torch.all(torch.abs(diff / q - 1) < 1e-5)


@pytest.mark.parametrize("scale", [1.0, 3.0, 6.0])
def test_pq_inverse_round_trips_in_float32(scale):
    gen = torch.Generator().manual_seed(10 + int(scale))
    n = 2 ** 17
    knots = _random_pq(n, scale, gen)
    y = torch.rand(n, generator=gen)
    x, lq_inv = nis.pq_inverse(y, *knots)
    y2, lq_fwd = nis.pq_forward(x, *knots)
    assert torch.isfinite(x).all() and torch.isfinite(lq_inv).all() and torch.isfinite(lq_fwd).all()
    assert float((y2 - y).abs().max()) <= 2e-4
    err = (lq_inv - lq_fwd).abs()
    assert float(err.max()) <= 1e-2 and float(torch.quantile(err, 0.999)) <= 1e-3


def test_pq_edges_are_finite_and_exact():
    gen = torch.Generator().manual_seed(3)
    knots = [t.expand(3, -1) for t in _random_pq(1, 3.0, gen)]
    y, lq = nis.pq_forward(torch.tensor([0.0, 1.0, 0.5]), *knots)
    assert float(y[0]) == 0.0 and float(y[1]) == 1.0 and torch.isfinite(lq).all()
    x, lq = nis.pq_inverse(torch.tensor([0.0, 1 - 2 ** -24, 1.0]), *knots)
    assert torch.isfinite(x).all() and torch.isfinite(lq).all() and float(x.min()) >= 0 and float(x.max()) <= 1


def test_pq_log_density_gradcheck():
    gen = torch.Generator().manual_seed(4)
    raw_w = torch.randn(5, 8, generator=gen, dtype=F64, requires_grad=True)
    raw_v = torch.randn(5, 9, generator=gen, dtype=F64, requires_grad=True)
    X = nis.pq_knots(raw_w.detach(), raw_v.detach())[2]
    x = torch.rand(5, generator=gen, dtype=F64)
    # move points off the knots so finite differences stay inside one bin
    near = (x[:, None] - X).abs().min(dim=1).values < 1e-3
    x = torch.where(near, x + 2e-3, x).clamp(0.01, 0.99).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda w, v, x: nis.pq_forward(x, *nis.pq_knots(w, v))[1], (raw_w, raw_v, x))


# ---- encoding and the square map ----------------------------------------------------------------------
def test_one_blob_values_and_no_denormals():
    k = 32
    j = 10
    e = one_blob_gaussian(torch.tensor([[(j + 0.5) / k], [0.0]]), k)
    assert e.shape == (2, 32)
    assert math.isclose(float(e[0, j]), 1.0)
    assert math.isclose(float(e[0, j + 1]), math.exp(-0.5), rel_tol=1e-6)
    assert math.isclose(float(e[0, j - 2]), math.exp(-2.0), rel_tol=1e-6)
    assert math.isclose(float(e[1, 0]), math.exp(-1 / 8), rel_tol=1e-6)
    assert math.isclose(float(e[1, 6]), math.exp(-21.125), rel_tol=1e-4)
    assert float(e[1, 7]) == 0.0                                   # d² = 56.25 > 50
    x = torch.rand(4096, 7, generator=torch.Generator().manual_seed(1))
    v = one_blob_gaussian(x, k)
    assert v.shape == (4096, 224) and not bool(((v > 0) & (v < math.exp(-25))).any())


def test_square_map_values_and_round_trip():
    u = torch.tensor([[0.25, 0.5], [0.0, 0.0], [0.5, 0.75]])
    d = nis.square_to_dir(u)
    assert torch.allclose(d, torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-0.8660254, 0.0, -0.5]]), atol=1e-6)
    assert torch.allclose(nis.dir_to_square(torch.tensor([[1.0, 0.0, 0.0]])), torch.tensor([[0.0, 0.5]]))
    gen = torch.Generator().manual_seed(2)
    u = torch.rand(10_000, 2, generator=gen) * torch.tensor([1.0, 0.998]) + torch.tensor([0.0, 1e-3])
    back = nis.dir_to_square(nis.square_to_dir(u))
    du0 = (back[:, 0] - u[:, 0] + 0.5) % 1.0 - 0.5
    assert float(du0.abs().max()) < 1e-5 and float((back[:, 1] - u[:, 1]).abs().max()) < 1e-5
    # matches Mitsuba's own map
    ref = mi.warp.square_to_uniform_sphere(mi.Point2f(u[:, 0].numpy(), u[:, 1].numpy()))
    assert np.allclose(np.array(ref).T, nis.square_to_dir(u).numpy(), atol=1e-6)


# ---- the flow -------------------------------------------------------------------------------------------
def _randomised(guide, scale=1.0, seed=5):
    """Random output layers (the hidden layers keep their default initialisation): raw spline parameters
    of order ``scale``: random parameters at scale s."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for net in guide.flow.nets:
            net.out.weight.copy_(torch.randn(net.out.weight.shape, generator=gen) * scale / 8)
            net.out.bias.copy_(torch.randn(net.out.bias.shape, generator=gen) * scale)
    return guide


def _pre(guide, n):
    ctx = guide._context(torch.full((n, 3), 0.3), torch.tensor([[0.0, 0.6, 0.8]]).expand(n, 3),
                         torch.tensor([[0.0, 0.0, 1.0]]).expand(n, 3))
    return guide.flow.context_pre(ctx)


@pytest.mark.parametrize("coupling", ["pq", "pl"])
def test_flow_density_is_normalised(coupling):
    # raw parameters at scale 0.5: densities up to ~14, resolved by the grid (at 3 the peaks reach ~1e3)
    g = _randomised(methods.create("nis", {"coupling": coupling}), 0.5)
    m = 1024
    grid = (torch.arange(m) + 0.5) / m
    u = torch.stack(torch.meshgrid(grid, grid, indexing="ij"), dim=-1).reshape(-1, 2)
    with torch.no_grad():
        q = torch.exp(g.flow.log_density(u, _pre(g, u.shape[0])))
    assert abs(float(q.double().mean()) - 1.0) < 1e-3


@pytest.mark.parametrize("coupling", ["pq", "pl"])
def test_sample_pdf_equals_density_at_the_sample_and_is_deterministic(coupling):
    g = _randomised(methods.create("nis", {"coupling": coupling}), 1.0)     # densities up to ~80
    n = 2 ** 16
    xi = torch.rand(n, 2, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        pre = _pre(g, n)
        wo, lq = g.sample_torch(pre, xi)
        back = g.log_pdf_torch(pre, wo)
        wo2, _ = g.sample_torch(pre, xi)
    rel = (torch.exp(lq - back) - 1).abs()
    assert float(torch.quantile(rel, 0.999)) <= 1e-3 and float(rel.max()) <= 1e-2
    assert torch.equal(wo, wo2)


def _query(n):
    full = lambda v: mi.Vector3f(*(dr.full(mi.Float, float(c), n) for c in v))  # noqa: E731
    return Query(p=full((0.3, 0.3, 0.3)), n=full((0.0, 0.0, 1.0)), wi=full((0.0, 0.6, 0.8)))


@pytest.mark.parametrize("init", ["identity", "random"])
def test_guide_sampler_matches_its_pdf(init):
    g = methods.create("nis")
    if init == "random":
        _randomised(g, 1.0)
    n = 1_000_000
    rng = np.random.default_rng(7)
    q = _query(n)
    wo, pdf = g.sample(q, mi.Point2f(rng.random((2, n)).astype(np.float32)), mi.Bool(True))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pdf_u = g.pdf(q, mi.Vector3f(np.ascontiguousarray(d.T.astype(np.float32))), mi.Bool(True))
    stat, dof, p = mixture_chi2(np.array(wo).T.astype(np.float64), np.array(pdf).astype(np.float64), d,
                                np.array(pdf_u).astype(np.float64))
    assert p > SIGNIFICANCE, (stat, dof, p)
    if init == "identity":   # the untrained guide is uniform and samples exactly the square map
        assert np.allclose(np.array(pdf), 1 / (4 * np.pi), rtol=1e-6)
        u2 = rng.random((2, 64)).astype(np.float32)
        wo64, _ = g.sample(_query(64), mi.Point2f(u2), mi.Bool(True))
        assert np.allclose(np.array(wo64), np.array(mi.warp.square_to_uniform_sphere(mi.Point2f(u2))), atol=1e-6)


# ---- estimators: f(x) = 2x on [0, 1], q_θ(x) = 1 + θ(2x - 1) (a one-bin PQ), p(x) = 1/2 + x ---------------
def _toy(n=1_000_000, seed=8):
    xi = torch.rand(n, generator=torch.Generator().manual_seed(seed), dtype=F64)
    x = (torch.sqrt(1 + 8 * xi) - 1) / 2
    return x, 2 * x, 0.5 + x


def _toy_log_q(x, theta):
    return torch.log(1 + theta * (2 * x - 1))


@pytest.mark.parametrize("theta,expect", [(0.0, -1 / 3), (0.5, 2 - 2 * math.log(3))])
def test_kl_gradient_with_the_generating_pdf(theta, expect):
    x, f, p = _toy()
    th = torch.tensor(theta, dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(nis.kl_loss(_toy_log_q(x, th), f, p), th)
    assert abs(float(g) - expect) < 2e-3, float(g)


@pytest.mark.parametrize("theta,expect", [(0.0, -2 / 3), (0.5, 32 / 3 - 10 * math.log(3))])
def test_chi2_gradient_with_the_generating_pdf(theta, expect):
    x, f, p = _toy()
    th = torch.tensor(theta, dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(nis.chi2_loss(_toy_log_q(x, th), f, p), th)
    assert abs(float(g) - expect) < 4e-3, float(g)
    assert abs(-0.469442 - expect) > 0.1    # the (f/p)² weight would give this at θ = 0: far outside


def test_mixture_gradients_for_the_flow_and_the_selection():
    x, f, p = _toy()
    th = torch.tensor(0.5, dtype=F64, requires_grad=True)
    alpha = torch.tensor(0.5, dtype=F64, requires_grad=True)
    log_mix = nis.mixture_log_pdf(_toy_log_q(x, th), torch.ones_like(x), alpha)
    g_th, g_a = torch.autograd.grad(nis.kl_loss(log_mix, f, p), (th, alpha))
    expect = 6 - 12 * math.log(5 / 3)
    assert abs(float(g_th) - expect) < 2e-3 and abs(float(g_a) + expect) < 2e-3


def test_zero_weight_records_never_reach_the_density_and_nan_records_are_dropped():
    """A record with f̂ = 0 where the density is -inf (a mocked flow) leaves loss and gradients finite;
    a record with a NaN field is dropped and counted."""
    g = methods.create("nis", {"batch": 2, "min_batch": 1})
    n = 4
    real = g.log_pdf_torch

    def mocked(pre, wo):
        out = real(pre, wo)
        return torch.where(wo[:, 2] > 0.99, torch.full_like(out, -math.inf), out)

    g.log_pdf_torch = mocked
    wo = torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8], [0.8, 0.0, 0.6]])
    ctx = g._context(torch.full((n, 3), 0.5), wo, wo)
    batch = dict(ctx=ctx, wo=wo, f_hat=torch.tensor([0.0, 1.0, 2.0, 0.5]), p=torch.full((n,), 0.1),
                 pdf_bsdf=torch.full((n,), 0.1))
    loss = g.loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and all(torch.isfinite(p.grad).all() for p in g.flow.parameters() if p.grad is not None)
    from helpers.records import npm_records as _records
    gen = torch.Generator().manual_seed(1)
    Li = np.ones((50, 3))
    Li[3] = np.nan
    result = g.update(_records(50, gen, Li=Li, pdf_bsdf=np.full(50, 0.1)))
    assert result.rejected == 1 and g.stats["dropped_records"] == 1


def test_a_toy_lobe_is_learned_in_a_hundred_steps():
    """Fixed context, target a vMF lobe (κ = 50) on the sphere, records uniform: after 100 steps of
    2^12 records the relative variance of f/q under the flow falls from κ - 1 = 49 to <= 1."""
    torch.manual_seed(0)
    g = methods.create("nis", {"mis_aware": False, "batch": 2 ** 12})
    gen = torch.Generator().manual_seed(9)
    mu = torch.nn.functional.normalize(torch.tensor([0.3, 0.2, 0.93]), dim=0)
    kappa = 50.0

    def f(wo):
        return kappa / (2 * math.pi * (1 - math.exp(-2 * kappa))) * torch.exp(kappa * (wo @ mu - 1))

    n = 2 ** 12
    ctx = g._context(torch.full((n, 3), 0.5), mu.expand(n, 3), mu.expand(n, 3))
    for _ in range(100):
        u = torch.rand(n, 2, generator=gen)
        wo = nis.square_to_dir(u)
        g.step(dict(ctx=ctx, wo=wo, f_hat=f(wo), p=torch.full((n,), 1 / (4 * math.pi)), pdf_bsdf=torch.zeros(n)))
    m = 2 ** 15
    ctx_m = g._context(torch.full((m, 3), 0.5), mu.expand(m, 3), mu.expand(m, 3))
    with torch.no_grad():
        wo, lq = g.sample_torch(g.flow.context_pre(ctx_m), torch.rand(m, 2, generator=gen))
    ratio = f(wo) / torch.exp(lq)
    assert abs(float(ratio.mean()) - 1) < 0.02 and float((ratio ** 2).mean() - 1) <= 1.0


# ---- in the tracer ------------------------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [0.5, 0.05])
def test_furnace_with_a_random_flow_is_unbiased(alpha):
    scene = loading.load("furnace", 8, 8)[0]
    g = _randomised(methods.create("nis", {"bsdf_fraction": alpha}), 1.0)
    tracer = Tracer(scene, TracerConfig(nee=False, russian_roulette=False), g)
    mean, se, _, _ = pass_stats(np.stack([tracer.render_pass(16, 900 + i).image for i in range(8)]).astype(np.float64), 4)
    expected = loading.furnace_expected(7)      # 6 scattering events: Mitsuba depth 7
    assert np.all(np.abs(mean - expected) < 4 * se + 1e-5 * expected), (mean, expected, se)


def _plastic_scene(res=16):
    return mi.load_dict({
        "type": "scene", "integrator": {"type": "path"},
        "sensor": {"type": "perspective", "fov": 40, "to_world": mi.ScalarTransform4f().look_at([0, 1, 3], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale(3),
                  "bsdf": {"type": "plastic"}},
        "ball": {"type": "sphere", "radius": 0.5, "bsdf": {"type": "plastic"}},
        "light": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}})


@pytest.mark.parametrize("alpha", [0.5, 0.05])
def test_delta_lobes_with_a_random_flow_stay_unbiased(alpha):
    """Smooth plastic (a delta coating over a diffuse base): the BSDF branch's delta samples need
    their 1/α, the guide's mixture pdf the right MIS; guided and native PT agree."""
    scene = _plastic_scene()
    g = _randomised(methods.create("nis", {"bsdf_fraction": alpha}), 1.0)
    tracer = Tracer(scene, TracerConfig(max_scattering_events=4, nee=True, russian_roulette=False), g)
    ours = np.stack([tracer.render_pass(16, 700 + i).image for i in range(16)]).astype(np.float64)
    ref = np.stack([render_native(scene, 5, 64, progress=False, seed_offset=5000 + 8 * i) for i in range(16)])
    assert_unbiased(ours, ref.astype(np.float64), label=f"nis alpha {alpha}")


def test_record_pdf_is_the_mixture_of_the_networks_that_sampled_it():
    scene = loading.load("cornell-box", 16, 16)[0]
    g = _randomised(methods.create("nis", {"bsdf_fraction": 0.3}), 1.0)
    tracer = Tracer(scene, TracerConfig(), g)
    rec = tracer.render_pass(4, 3, collect=True).records.numpy()
    assert rec["pdf"].size > 100 and np.all(rec["pdf"] > 0)
    with torch.no_grad():
        t = lambda k: torch.as_tensor(rec[k], dtype=torch.float32)  # noqa: E731
        q = torch.exp(g.log_pdf_torch(g.flow.context_pre(g._context(t("p"), t("wi"), t("n"))), t("wo"))).numpy()
    mix = 0.3 * rec["pdf_bsdf"] + 0.7 * q
    # the guide branch's pdf came from the inverse pass, which agrees with the forward pass to ~1e-4
    rel = np.abs(rec["pdf"] / mix - 1)
    assert np.quantile(rel, 0.999) < 1e-3 and rel.max() < 1e-2, (np.quantile(rel, 0.999), rel.max())


# ---- the in-kernel (Dr.Jit) render path against the torch path ------------------------------------------
def _unit(rng, n):
    a = rng.normal(size=(n, 3))
    return (a / np.linalg.norm(a, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("opts", [{}, {"coupling": "pl"}, {"conditioner": "unet", "selection": "learned"}],
                         ids=["pq-mlp-fixed", "pl-mlp-fixed", "pq-unet-learned"])
def test_in_kernel_vertex_matches_the_torch_path(opts):
    """JitNIS (one-blob context, stacked first layers, MLP or U-Net conditioners, PQ/PL couplings
    forward and inverse, the square map, learned α) against the torch path on random weights: with and
    without ``pick``, light samples on 70 % of the lanes. The zero pattern is exact (the same lanes
    get each answer); values agree to float round-off; the BSDF directions handed in are not touched."""
    g = methods.create("nis", opts)
    assert not g.host and g.compact_queries
    torch.manual_seed(1)
    with torch.no_grad():
        for module in g.modules():
            for prm in module.parameters():
                prm.normal_(0.0, 0.1)
    g.refresh_jit()
    h = methods.create("nis", {**opts, "inference": "torch"})
    assert h.host
    for a, b in zip(g.modules(), h.modules()):
        b.load_state_dict(a.state_dict())
    rng = np.random.default_rng(0)
    n = 3000
    V = lambda a: mi.Vector3f(np.ascontiguousarray(a.T))  # noqa: E731
    q = Query(p=V(rng.random((n, 3)).astype(np.float32)), n=V(_unit(rng, n)), wi=V(_unit(rng, n)))
    u2 = mi.Point2f(rng.random((2, n)).astype(np.float32))
    wo_b, wo_n = V(_unit(rng, n)), V(_unit(rng, n) * (rng.random((n, 1)) < 0.7))
    before = np.array(wo_b).copy()
    for pick in (None, mi.Bool(rng.random(n) < 0.5)):
        a, b = g.vertex(q, u2, wo_b, wo_n, True, pick), h.vertex(q, u2, wo_b, wo_n, True, pick)
        for name in ("alpha", "pdf_wo", "pdf_bsdf", "pdf_nee"):
            x, y = np.array(getattr(a, name)), np.array(getattr(b, name))
            assert np.array_equal(x == 0, y == 0), name
            assert np.allclose(x, y, rtol=2e-3 if "unet" in str(opts) else 2e-4, atol=0), (name, np.abs(x / y - 1).max())
        assert np.abs(np.array(a.wo) - np.array(b.wo)).max() < 1e-3
    assert np.array_equal(np.array(wo_b), before)
    # the single-question entry points agree with the vertex
    wo_s, pdf_s = g.sample(q, u2, True)
    assert np.allclose(np.array(g.pdf(q, wo_s, True)), np.array(pdf_s), rtol=1e-3)
    assert np.allclose(np.array(g.bsdf_fraction(q, True)), np.array(h.bsdf_fraction(q, True)), rtol=1e-5)


def test_in_kernel_and_host_paths_render_the_same_image():
    """Trained weights, same seed: the in-kernel pass equals the torch pass to float round-off, and the
    in-kernel copy follows every update (it is rebuilt, never stale)."""
    s, _ = loading.load("cornell-box", 24, 24)
    g = methods.create("nis", {"min_batch": 256})   # a 24x24 frame has fewer records than the default 1024
    t = Tracer(s, TracerConfig(russian_roulette=False), g)
    for i in range(3):
        before, steps = g.jit_net(), g.stats["steps"]
        g.update(t.render_pass(8, 40 + i, collect=True).records)
        assert (g.jit_net() is not before) == (g.stats["steps"] > steps)   # rebuilt exactly when trained
    assert g.stats["steps"] > 0
    h = methods.create("nis", {"inference": "torch"})
    t_host = Tracer(s, TracerConfig(russian_roulette=False), h)
    h.flow.load_state_dict(g.flow.state_dict())
    a = t.render_pass(16, 77).image.astype(np.float64)
    b = t_host.render_pass(16, 77).image.astype(np.float64)
    assert np.isfinite(a).all() and a.sum() > 0
    rel = np.abs(a - b).max(axis=2) / np.maximum(b.max(axis=2), 1e-6)
    assert np.percentile(rel, 99) < 1e-3, np.percentile(rel, [50, 99])
    assert abs(a.sum() / b.sum() - 1) < 1e-4


# ---- options --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key,value", [("coupling", "rqs"), ("conditioner", "transformer"), ("loss", "l2"),
                                       ("target", "albedo"), ("selection", "auto"), ("preset", "fast"),
                                       ("bsdf_fraction", 1.0), ("lr", 0.0), ("lr", 0.011), ("layers", 1), ("alpha_min", 0.5),
                                       ("inference", "gpu")])
def test_bad_options_fail_at_construction_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        methods.create("nis", {key: value})


def test_presets_and_the_paper_network_sizes():
    cpu, gpu, df = (methods.create("nis", {"preset": p}) for p in ("cpu", "gpu", "df-protocol"))
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(cpu.flow) == 115_972 and count(gpu.flow) == 853_060
    assert cpu.fixed_bsdf_fraction == 0.5 and gpu.fixed_bsdf_fraction is None and df.fixed_bsdf_fraction == 0.3
    assert gpu.selector is not None and cpu.config.batch == 2 ** 14 and gpu.config.batch == 2 ** 16
    # the learned selection starts at 0.5 and stays within its bounds
    ctx = torch.rand(8, 224)
    with torch.no_grad():
        for prm in gpu.selector.parameters():
            prm.fill_(5.0)
    with torch.no_grad():
        a = gpu._alpha(ctx)
    assert float(a.min()) >= 0.05 and float(a.max()) <= 0.95 and float(a.max()) > 0.9


def test_time_ops_rows_leave_the_guide_untrained():
    g = methods.create("nis")
    before = [p.detach().clone() for p in g.flow.parameters()]
    rows = g.time_ops([256], repeats=1)
    assert [r["batch"] for r in rows] == [256] and all(rows[0][k] > 0 for k in ("sample_ms", "density_ms", "forward_ms", "train_step_ms"))
    assert rows[0]["backward_ms"] >= 0 and rows[0]["sample_us_per_query"] == pytest.approx(1e3 * rows[0]["sample_ms"] / 256)
    assert all(torch.equal(a, b) for a, b in zip(before, g.flow.parameters())) and g.stats["steps"] == 0


def test_the_flow_moves_between_devices_and_dtypes():
    """``Module.to`` (what prepare does under a CUDA variant) goes through nn.Module._apply, which the
    flow must not shadow."""
    g = methods.create("nis")
    g.flow.to(torch.device("cpu"))
    flow = g.flow.double()
    assert all(p.dtype == F64 for p in flow.parameters())
