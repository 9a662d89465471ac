"""vMF lobes and mixtures (methods/blocks/vmf.py): normalised at every κ, sampler against pdf (χ²),
the product identity and its near-antipodal shortcut, the uniform limit."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from harness.checks.contract import SIGNIFICANCE, mixture_chi2
from methods.blocks import vmf

KAPPAS = [1e-6, 1e-4, 1e-3, 0.1, 1.0, 10.0, 1e3, 1e5]


def _unit(n, gen, dtype=torch.float64):
    x = torch.randn(n, 3, generator=gen, dtype=dtype)
    return x / torch.linalg.vector_norm(x, dim=1, keepdim=True)


@pytest.mark.parametrize("kappa", KAPPAS)
def test_lobe_integrates_to_one_and_its_log_form_is_finite(kappa):
    # ∫ vMF dω = 2π ∫ pdf(t) dt over t = cos θ to μ; the mass sits within 1/κ of t = 1, so integrate in
    # s = 1 - t on a geometric grid (the piece below s = 1e-14 holds at most 2π·C(κ)·1e-14 < 1e-9)
    s = torch.cat([torch.zeros(1, dtype=torch.float64), torch.logspace(-14, math.log10(2.0), 400_001, dtype=torch.float64)])
    t = 1.0 - s
    wo = torch.stack([torch.sqrt((1 - t * t).clamp(min=0)), torch.zeros_like(t), t], dim=1)
    mu = torch.tensor([[[0.0, 0.0, 1.0]]], dtype=torch.float64).expand(len(t), 1, 3)
    log_pdf = vmf.lobe_log_pdf(wo, mu, torch.full((len(t), 1), kappa, dtype=torch.float64))[:, 0]
    assert torch.isfinite(log_pdf).all()
    integral = 2 * math.pi * torch.trapezoid(torch.exp(log_pdf), s)
    assert abs(float(integral) - 1) < 1e-3, integral
    # float32 too: the log form stays finite (no 0/0 at tiny κ, no overflow at large κ)
    log32 = vmf.lobe_log_pdf(wo.float(), mu.float(), torch.full((len(t), 1), kappa))
    assert torch.isfinite(log32).all()


def _mixture(k, kappa_range, gen):
    w = torch.rand(1, k, generator=gen, dtype=torch.float64) + 0.1
    mu = _unit(k, gen)[None]
    kappa = torch.exp(torch.empty(1, k, dtype=torch.float64).uniform_(*map(math.log, kappa_range), generator=gen))
    return w / w.sum(), mu, kappa


def _check_sampler(w, mu, kappa, n=1_000_000, seed=3, two_uniforms=False):
    gen = torch.Generator().manual_seed(seed)
    B = lambda a: a.expand(n, *a.shape[1:])  # noqa: E731
    xi = torch.rand(3, n, generator=gen, dtype=torch.float64)
    if two_uniforms:   # the guide's path: the lobe choice and cos θ share one uniform
        wo, pdf, _ = vmf.sample_mixture_2d(B(w), B(mu), B(kappa), xi[0], xi[1])
    else:
        wo, pdf, _ = vmf.sample_mixture(B(w), B(mu), B(kappa), xi[0], xi[1], xi[2])
    # the returned pdf is the mixture's, recomputed independently in NumPy
    cos = np.einsum("nd,kd->nk", wo.numpy(), mu[0].numpy())
    k = kappa[0].numpy()
    c = np.where(k < 1e-5, 1 / (4 * np.pi), k / (2 * np.pi * -np.expm1(-2 * np.maximum(k, 1e-5))))
    q = (w[0].numpy() * c * np.where(k < 1e-5, 1.0, np.exp(np.minimum(k * (cos - 1), 0)))).sum(axis=1)
    assert np.allclose(pdf.numpy(), q, rtol=1e-9)
    u = _unit(n, gen)
    q_u = torch.exp(vmf.mixture_log_pdf(u, B(w), B(mu), B(kappa)))
    stat, dof, p = mixture_chi2(wo.numpy(), pdf.numpy(), u.numpy(), q_u.numpy())
    assert p > SIGNIFICANCE, (stat, dof, p)
    assert np.allclose(np.linalg.norm(wo.numpy(), axis=1), 1, atol=1e-9)


@pytest.mark.parametrize("kappa", [1e-6, 0.5, 10.0, 200.0, 1e4])
def test_single_lobe_sampler_matches_its_pdf(kappa):
    gen = torch.Generator().manual_seed(int(kappa * 7) % 1000)
    _check_sampler(torch.ones(1, 1, dtype=torch.float64), _unit(1, gen)[None],
                   torch.full((1, 1), kappa, dtype=torch.float64))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_mixture_sampler_matches_its_pdf(seed):
    gen = torch.Generator().manual_seed(seed)
    _check_sampler(*_mixture(8, (0.05, 500.0), gen), seed=seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_two_uniform_mixture_sampler_matches_its_pdf(seed):
    """One uniform picks the lobe and, rescaled inside the lobe's interval, draws cos θ; in float32
    too, the precision the guide runs at (the float64 χ² would hide lost bits)."""
    gen = torch.Generator().manual_seed(10 + seed)
    w, mu, kappa = _mixture(8, (0.05, 500.0), gen)
    w = w * torch.tensor([[30.0, 1, 1, 1, 1, 1, 1, 0.01]], dtype=torch.float64)   # a dominant and a tiny lobe
    _check_sampler(w / w.sum(), mu, kappa, seed=seed, two_uniforms=True)
    n = 400_000
    xi = torch.rand(2, n, generator=gen)
    B = lambda a: a.float().expand(n, *a.shape[1:])  # noqa: E731
    wo, pdf, k = vmf.sample_mixture_2d(B(w / w.sum()), B(mu), B(kappa), xi[0], xi[1])
    assert torch.isfinite(wo).all() and (pdf > 0).all()
    share = torch.bincount(k, minlength=8).double() / n
    assert torch.allclose(share, (w / w.sum())[0], atol=4e-3)


def test_uniform_limit():
    gen = torch.Generator().manual_seed(5)
    n = 200_000
    xi = torch.rand(2, n, generator=gen, dtype=torch.float64)
    wo = vmf.sample_lobe(_unit(1, gen).expand(n, 3), torch.full((n,), 1e-6, dtype=torch.float64), xi[0], xi[1])
    assert abs(float(wo[:, 2].mean())) < 0.01 and abs(float((wo[:, 2] ** 2).mean()) - 1 / 3) < 0.01
    assert torch.allclose(vmf.log_normalisation(torch.tensor([1e-6, 1e-5 * 0.999], dtype=torch.float64)),
                          torch.full((2,), -math.log(4 * math.pi), dtype=torch.float64))


def test_product_identity_holds_pointwise():
    gen = torch.Generator().manual_seed(11)
    n = 2000
    mu_a, mu_b = _unit(n, gen), _unit(n, gen)
    ka = torch.exp(torch.empty(n, dtype=torch.float64).uniform_(math.log(1e-2), math.log(1e3), generator=gen))
    kb = torch.exp(torch.empty(n, dtype=torch.float64).uniform_(math.log(1e-2), math.log(1e3), generator=gen))
    mu, kappa, log_s = vmf.product(mu_a, ka, mu_b, kb)
    wo = _unit(n, gen)
    lhs = vmf.lobe_log_pdf(wo, mu_a[:, None], ka[:, None])[:, 0] + vmf.lobe_log_pdf(wo, mu_b[:, None], kb[:, None])[:, 0]
    rhs = log_s + vmf.lobe_log_pdf(wo, mu[:, None], kappa[:, None])[:, 0]
    ok = (lhs > math.log(1e-30)) & (kappa >= 1e-3)
    assert ok.sum() > n // 2
    assert torch.all(torch.abs(torch.expm1(rhs[ok] - lhs[ok])) < 1e-5)


def test_near_antipodal_product_takes_the_uniform_shortcut():
    gen = torch.Generator().manual_seed(12)
    n = 500
    mu_a = _unit(n, gen)
    ka = torch.exp(torch.empty(n, dtype=torch.float64).uniform_(math.log(0.05), math.log(50.0), generator=gen))
    jitter = 1e-4 / ka
    mu_b = -mu_a + jitter[:, None] * _unit(n, gen)
    mu_b = mu_b / torch.linalg.vector_norm(mu_b, dim=1, keepdim=True)
    mu, kappa, log_s = vmf.product(mu_a, ka, mu_b, ka)
    near = torch.linalg.vector_norm(ka[:, None] * (mu_a + mu_b), dim=1) < 1e-3
    assert near.sum() > n // 2
    assert torch.all(kappa[near] == 0) and torch.all(mu[near] == mu_a[near])
    wo = _unit(n, gen)
    lhs = (vmf.lobe_log_pdf(wo, mu_a[:, None], ka[:, None])[:, 0] + vmf.lobe_log_pdf(wo, mu_b[:, None], ka[:, None])[:, 0])
    rhs = log_s + vmf.lobe_log_pdf(wo, mu[:, None], kappa[:, None])[:, 0]
    assert torch.all(torch.abs(torch.expm1(rhs[near] - lhs[near])) < 3e-3)


def test_cosine_product_mixture_sampler_matches_its_pdf():
    """NPM's cosine-aware mixture: every lobe times vMF(n, 2.18853), reweighted by s, is a normalised
    mixture whose sampler matches its pdf."""
    gen = torch.Generator().manual_seed(21)
    w, mu, kappa = _mixture(8, (0.1, 100.0), gen)
    n_vec = torch.tensor([[0.2, -0.3, 0.93]], dtype=torch.float64)
    n_vec = n_vec / torch.linalg.vector_norm(n_vec)
    wi = torch.tensor([[0.0, 0.6, -0.8]], dtype=torch.float64)      # below the surface: n' = -n
    w_p, mu_p, kappa_p = vmf.cosine_product(w, mu, kappa, n_vec, wi)
    # the weights are the code's λ_k·s_k / Σ (its 1e-5 floor does not bind here)
    _, _, log_s = vmf.product(mu, kappa, -n_vec[:, None, :].expand_as(mu), torch.full_like(kappa, 2.18853))
    lam = w * torch.exp(log_s)
    assert lam.sum() > 1e-5
    assert torch.allclose(w_p, lam / lam.sum(dim=-1, keepdim=True), rtol=1e-10)
    # it approximates q·max(0, n'·ω): most of its mass on n''s side
    gen2 = torch.Generator().manual_seed(5)
    xi = torch.rand(3, 100_000, generator=gen2, dtype=torch.float64)
    B = lambda a: a.expand(100_000, *a.shape[1:])  # noqa: E731
    wo, _, _ = vmf.sample_mixture(B(w_p), B(mu_p), B(kappa_p), *xi)
    assert float(((wo @ -n_vec[0]) > 0).double().mean()) > 0.8
    _check_sampler(w_p, mu_p, kappa_p, seed=4)


def test_raw_outputs_map_to_npm_parameters_with_a_straight_through_clamp():
    w, mu, kappa = vmf.mixture_from_raw(torch.zeros(2, 32, dtype=torch.float64))
    assert w.shape == (2, 8) and torch.allclose(w, torch.full_like(w, 1 / 8))
    assert torch.allclose(kappa, torch.ones_like(kappa))
    assert torch.allclose(mu, torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64).expand_as(mu), atol=1e-12)
    raw = torch.zeros(1, 32, dtype=torch.float64)
    raw[0, 1] = 20.0                      # lobe 0's κ logit, above the clamp
    raw.requires_grad_(True)
    _, _, kappa = vmf.mixture_from_raw(raw)
    assert float(kappa[0, 0].detach()) == pytest.approx(math.exp(15.0))   # the value is clamped ...
    kappa[0, 0].backward()
    assert float(raw.grad[0, 1]) == pytest.approx(math.exp(15.0))  # ... the gradient is not zeroed


# ---- float32 at large κ: NPM's κ reaches exp(15) = 3.3e6 -----------------------------------------------
LARGE_KAPPAS = [1e2, 1e4, 1e6, math.exp(15.0)]


def _float32_lobes(n, gen):
    """n lobe axes built in float32 from two angles, as NPM's output layer builds them (|μ|² − 1 is a
    few 1e-8, not 0), and the same axes normalised in float64 for the reference."""
    raw = torch.randn(n, 4, generator=gen)
    _, mu32, _ = vmf.mixture_from_raw(raw)
    mu32 = mu32[:, 0]
    mu64 = mu32.double() / torch.linalg.vector_norm(mu32.double(), dim=1, keepdim=True)
    return mu32, mu64


def _local_grid(mu64, kappa, n_s=4000, n_phi=48):
    """Directions around each float64 axis on a (s = 1 − cos θ, φ) grid covering κs <= 40 (the rest of
    the lobe holds e^-40), as float64 (n_lobes, n_s, n_phi, 3), and the s values (dω = ds dφ)."""
    s = torch.linspace(0.0, 40.0 / kappa, n_s, dtype=torch.float64)
    phi = (torch.arange(n_phi, dtype=torch.float64) + 0.5) * (2 * math.pi / n_phi)
    cos, sin = 1.0 - s, torch.sqrt(s * (2.0 - s))
    s_ax, t_ax = vmf._frame(mu64)
    local = [sin[:, None] * torch.cos(phi)[None], sin[:, None] * torch.sin(phi)[None], cos[:, None].expand(-1, n_phi)]
    wo = (local[0][None, ..., None] * s_ax[:, None, None] + local[1][None, ..., None] * t_ax[:, None, None]
          + local[2][None, ..., None] * mu64[:, None, None])
    return wo, s


@pytest.mark.parametrize("kappa", LARGE_KAPPAS)
def test_float32_lobe_integrates_to_one_up_to_the_kappa_clamp(kappa):
    """∫ vMF dω = 1 for the float32 pdf (torch block and Dr.Jit twin) at κ up to exp(15), lobe axes
    built from angles in float32, integrated in float64 on a fine local grid at float32 directions.
    Written as κ(μ·ω − 1), the float32 exponent put an error of about κ·5e-8 on every log-pdf: these
    lobes integrated to 0.962-1.058 at κ = 1e6 and 0.865-1.152 at 3.3e6; with −κ|μ − ω|²/2 all are
    within 5e-5 of 1 (bound: 0.2 %)."""
    from harness.render.backend import init
    mi = init()
    from methods.blocks import jit_nn
    gen = torch.Generator().manual_seed(int(math.log(kappa) * 100))
    mu32, mu64 = _float32_lobes(16, gen)
    wo64, s = _local_grid(mu64, kappa)
    n_lobes, n_s, n_phi, _ = wo64.shape
    wo32 = wo64.float().reshape(-1, 3)
    mu_rep = mu32[:, None, None, :].expand(n_lobes, n_s, n_phi, 3).reshape(-1, 1, 3)
    k32 = torch.full((wo32.shape[0], 1), kappa, dtype=torch.float32)
    q_torch = torch.exp(vmf.lobe_log_pdf(wo32, mu_rep, k32)[:, 0].double())
    V = lambda x: mi.Vector3f(*(mi.Float(np.ascontiguousarray(x[:, i].numpy())) for i in range(3)))  # noqa: E731
    log_jit = jit_nn.vmf_mixture_log_pdf(V(wo32), [mi.Float(np.ones(len(wo32), np.float32))], [V(mu_rep[:, 0])],
                                         [mi.Float(k32[:, 0].numpy())])
    q_jit = torch.from_numpy(np.exp(np.array(log_jit, dtype=np.float64)))
    for q in (q_torch, q_jit):
        q = q.reshape(n_lobes, n_s, n_phi).mean(dim=2) * 2 * math.pi   # φ: midpoint rule, exact for the lobe
        integral = torch.trapezoid(q, s, dim=1)
        assert torch.all((integral - 1).abs() < 2e-3), integral


@pytest.mark.parametrize("kappa", LARGE_KAPPAS)
def test_float32_pdf_at_its_samples_matches_float64(kappa):
    """The float32 sampler's directions, their float32 pdf against the exact vMF in float64 at the same
    directions: the ratio's mean within 0.2 % of 1 and no sample's log-pdf off by more than 0.01
    (with the dot-form exponent: means 1.005 at κ = 1e6 and 1.045 at 3.3e6, log errors up to 0.24 and
    0.78; with the difference form the log errors stay below 2e-6 at every κ)."""
    gen = torch.Generator().manual_seed(int(math.log(kappa) * 10) + 5)
    n = 1 << 16
    mu32, mu64 = _float32_lobes(n, gen)
    xi = torch.rand(2, n, generator=gen)
    wo32 = vmf.sample_lobe(mu32, torch.full((n,), kappa), xi[0], xi[1])
    log_q32 = vmf.lobe_log_pdf(wo32, mu32[:, None], torch.full((n, 1), kappa))[:, 0].double()
    wo64 = wo32.double() / torch.linalg.vector_norm(wo32.double(), dim=1, keepdim=True)
    k64 = torch.full((n, 1), kappa, dtype=torch.float64)
    log_h64 = vmf.log_normalisation(k64[:, 0]) - 0.5 * kappa * ((mu64 - wo64) ** 2).sum(-1)
    ratio = torch.exp(log_h64 - log_q32)
    assert abs(float(ratio.mean()) - 1) < 2e-3, float(ratio.mean())
    assert float((log_h64 - log_q32).abs().max()) < 1e-2
