"""von Mises–Fisher lobes and mixtures on the sphere (PyTorch, dtype-generic), in forms that hold at
every concentration κ: the parametric distribution of NPM (Dong, Wang, Li, SIGGRAPH 2023), usable by
any method that predicts lobes.

* lobe: vMF(ω; μ, κ) = C(κ)·exp(κ(μ·ω − 1)), C(κ) = κ / (2π(1 − e^{−2κ})), evaluated in log form
  log C = log κ − log 2π − log(−expm1(−2κ)) (accurate down to tiny κ, where it tends to −log 4π); the
  exponent as −κ|μ − ω|²/2, which float32 keeps accurate at large κ (``lobe_exponent``); below
  κ = 1e-5 the lobe is the uniform 1/(4π);
* mixture: log q(ω) = logsumexp_k(log w_k + log vMF_k(ω));
* sampling: a lobe by its weight (one uniform against the cumulative weights, index clamped against
  round-off), then cos θ = 1 + log1p(ξ₁(e^{−2κ} − 1))/κ (clamped to [−1, 1]) and φ = 2πξ₂ around μ, a
  uniform sphere sample below κ = 1e-5; the returned pdf is the *mixture's* pdf at the sample;
* product of two lobes in closed form (NPM's cosine-aware sampling multiplies every lobe by a vMF
  stand-in for the clamped cosine): m = κ_a μ_a + κ_b μ_b, κ' = |m|, μ' = m/κ', and
  vMF_a·vMF_b = s·vMF(μ', κ') with log s = log C(κ_a) + log C(κ_b) − log C(κ') + κ_a(μ'·μ_a − 1) +
  κ_b(μ'·μ_b − 1). Near-antipodal pairs (κ' < 1e-3) take κ' = 0 and μ' = μ_a, with C = 1/(4π) below
  κ = 1e-3: then the identity is approximate, its exponent off by at most 2κ'.

Shapes: lobes along the last-but-one axis, (B, K, 3) directions and (B, K) κ and weights.
"""
from __future__ import annotations

import math

import torch

UNIFORM_KAPPA = 1e-5          # below: the lobe is uniform
PRODUCT_UNIFORM_KAPPA = 1e-3  # the product's threshold for C(κ) = 1/(4π) and for κ' = 0
LOG_4PI = math.log(4.0 * math.pi)
LOG_2PI = math.log(2.0 * math.pi)


def log_normalisation(kappa: torch.Tensor, uniform_below: float = UNIFORM_KAPPA) -> torch.Tensor:
    """log C(κ), C(κ) = κ / (2π(1 − e^{−2κ})); −log 4π below ``uniform_below``."""
    k = kappa.clamp(min=uniform_below)
    value = torch.log(k) - LOG_2PI - torch.log(-torch.expm1(-2.0 * k))
    return torch.where(kappa < uniform_below, torch.full_like(value, -LOG_4PI), value)


def lobe_exponent(wo: torch.Tensor, mu: torch.Tensor, kappa: torch.Tensor) -> torch.Tensor:
    """κ(μ·ω − 1), written −κ|μ − ω|²/2 (the same for unit vectors). In float32, μ built from two
    angles has |μ|² − 1 of about 1e-7, and the dot form carries that as an absolute error into μ·ω − 1,
    so κ multiplies it: at κ = 1e6 float32 log-pdfs were off by up to 0.24 and lobes integrated to
    0.96-1.06 (``tests/methods/test_vmf.py``). The difference form carries the vectors' length errors only
    relatively (and squared), so it holds up to NPM's clamp κ = exp(15)."""
    d = mu - wo[:, None, :]
    return -0.5 * kappa * (d * d).sum(dim=-1)


def lobe_log_pdf(wo: torch.Tensor, mu: torch.Tensor, kappa: torch.Tensor) -> torch.Tensor:
    """log vMF(ω; μ, κ) for ω (B, 3) and lobes μ (B, K, 3), κ (B, K) -> (B, K)."""
    exponent = lobe_exponent(wo, mu, kappa)
    return log_normalisation(kappa) + torch.where(kappa < UNIFORM_KAPPA, torch.zeros_like(exponent), exponent)


def mixture_log_pdf(wo, weights, mu, kappa) -> torch.Tensor:
    """log q(ω) of the mixture with weights (B, K) (summing to 1) -> (B,)."""
    return torch.logsumexp(torch.log(weights.clamp(min=1e-38)) + lobe_log_pdf(wo, mu, kappa), dim=-1)


def _frame(mu: torch.Tensor):
    """An orthonormal basis (s, t) perpendicular to unit vectors mu (B, 3) (Duff et al. 2017)."""
    x, y, z = mu[:, 0], mu[:, 1], mu[:, 2]
    sign = torch.where(z >= 0, torch.ones_like(z), -torch.ones_like(z))
    a = -1.0 / (sign + z)
    b = x * y * a
    s = torch.stack([1.0 + sign * x * x * a, sign * b, -sign * x], dim=1)
    t = torch.stack([b, sign + y * y * a, -y], dim=1)
    return s, t


def sample_lobe(mu: torch.Tensor, kappa: torch.Tensor, xi1: torch.Tensor, xi2: torch.Tensor) -> torch.Tensor:
    """Directions (B, 3) from lobes μ (B, 3), κ (B,) with uniforms ξ₁, ξ₂ (B,)."""
    k = kappa.clamp(min=UNIFORM_KAPPA)
    cos = (1.0 + torch.log1p(xi1 * torch.expm1(-2.0 * k)) / k).clamp(-1.0, 1.0)
    uniform = kappa < UNIFORM_KAPPA
    cos = torch.where(uniform, 1.0 - 2.0 * xi1, cos)
    sin = torch.sqrt((1.0 - cos * cos).clamp(min=0.0))
    phi = 2.0 * math.pi * xi2
    # uniform lanes sample around +z (any axis would do), whatever their μ
    axis = torch.where(uniform[:, None], torch.tensor([0.0, 0.0, 1.0], dtype=mu.dtype, device=mu.device), mu)
    s, t = _frame(axis)
    return (sin * torch.cos(phi))[:, None] * s + (sin * torch.sin(phi))[:, None] * t + cos[:, None] * axis


def sample_mixture(weights, mu, kappa, xi_lobe, xi1, xi2):
    """Sample the mixture: returns (wo (B, 3), the mixture's pdf at wo (B,), the chosen lobe (B,))."""
    cdf = torch.cumsum(weights, dim=-1)
    x = xi_lobe[:, None] * cdf[:, -1:]
    k = torch.searchsorted(cdf.contiguous(), x.contiguous(), right=True)[:, 0].clamp_(max=weights.shape[1] - 1)
    mu_k = torch.gather(mu, 1, k[:, None, None].expand(-1, 1, 3))[:, 0]
    kappa_k = torch.gather(kappa, 1, k[:, None])[:, 0]
    wo = sample_lobe(mu_k, kappa_k, xi1, xi2)
    return wo, torch.exp(mixture_log_pdf(wo, weights, mu, kappa)), k


def product(mu_a, kappa_a, mu_b, kappa_b):
    """Closed-form product of lobes: (μ', κ', log s) with vMF_a·vMF_b = s·vMF(μ', κ') (module docstring).
    Broadcasts over leading axes; directions on the last axis."""
    m = kappa_a[..., None] * mu_a + kappa_b[..., None] * mu_b
    kappa = torch.linalg.vector_norm(m, dim=-1)
    near_antipodal = kappa < PRODUCT_UNIFORM_KAPPA
    mu = torch.where(near_antipodal[..., None], mu_a, m / kappa.clamp(min=1e-30)[..., None])
    kappa = torch.where(near_antipodal, torch.zeros_like(kappa), kappa)
    log_c = lambda k: log_normalisation(k, PRODUCT_UNIFORM_KAPPA)  # noqa: E731
    # κ(μ'·μ − 1) in the float32-safe form of ``lobe_exponent``
    exponent = -0.5 * (kappa_a * ((mu - mu_a) ** 2).sum(-1) + kappa_b * ((mu - mu_b) ** 2).sum(-1))
    return mu, kappa, log_c(kappa_a) + log_c(kappa_b) - log_c(kappa) + exponent


def _clamped_exp(r: torch.Tensor, lo: float = -10.0, hi: float = 15.0) -> torch.Tensor:
    """exp(clamp(r, lo, hi)) whose gradient is exp(clamp(r)) for *every* r (a straight-through clamp,
    as NPM's code differentiates it): a plain clamp would zero the gradient outside [lo, hi] and
    leave a saturated output stuck there."""
    return torch.exp(r + (torch.clamp(r, lo, hi) - r).detach())


def mixture_from_raw(raw: torch.Tensor, straight_through: bool = True):
    """NPM's output parameterisation: (B, 4K) raw network outputs, 4 per lobe (r0, r1, r2, r3) ->
    (weights (B, K), μ (B, K, 3), κ (B, K)): λ = exp(clamp(r0)), w = λ/Σλ; κ = exp(clamp(r1)) in
    [4.5e-5, 3.3e6]; θ = π·σ(r2), φ = 2π·σ(r3), μ in world axes. All-zero outputs (the EMA's start)
    give equal weights, κ = 1 and μ = (−1, 0, 0). ``straight_through=False`` is the plain clamp (its
    gradient is 0 outside [−10, 15]), the port the straight-through form corrects, for ablations."""
    r = raw.reshape(raw.shape[0], -1, 4)
    act = _clamped_exp if straight_through else (lambda x: torch.exp(torch.clamp(x, -10.0, 15.0)))
    lam = act(r[..., 0])
    kappa = act(r[..., 1])
    theta = math.pi * torch.sigmoid(r[..., 2])
    phi = 2.0 * math.pi * torch.sigmoid(r[..., 3])
    sin_t = torch.sin(theta)
    mu = torch.stack([sin_t * torch.cos(phi), sin_t * torch.sin(phi), torch.cos(theta)], dim=-1)
    return lam / lam.sum(dim=-1, keepdim=True), mu, kappa


def sample_mixture_2d(weights, mu, kappa, xi1, xi2):
    """Sample the mixture with two uniforms: ξ₁ picks the lobe against the cumulative weights and is
    then rescaled to [0, 1) within the chosen lobe's interval, (ξ₁·W − cdf_{k−1})/w_k, which is again
    uniform and independent of the choice, and drives the lobe's cos θ (ξ₂ its azimuth). Exact in
    distribution; the rescaled value keeps log2(1/w_k) fewer bits, harmless at fp32 for any mixture
    with a handful of lobes. Returns (wo, the mixture's pdf at wo, the chosen lobe)."""
    cdf = torch.cumsum(weights, dim=-1)
    x = xi1 * cdf[:, -1]
    k = torch.searchsorted(cdf.contiguous(), x[:, None].contiguous(), right=True)[:, 0].clamp_(max=weights.shape[1] - 1)
    lo = torch.where(k > 0, torch.gather(cdf, 1, (k - 1).clamp(min=0)[:, None])[:, 0], torch.zeros_like(x))
    w_k = torch.gather(weights, 1, k[:, None])[:, 0]
    xi_lobe = torch.where(w_k > 0, (x - lo) / w_k.clamp(min=1e-38), torch.full_like(x, 0.5))
    xi_lobe = xi_lobe.clamp(0.0, 1.0 - 2.0 ** -24)
    mu_k = torch.gather(mu, 1, k[:, None, None].expand(-1, 1, 3))[:, 0]
    kappa_k = torch.gather(kappa, 1, k[:, None])[:, 0]
    wo = sample_lobe(mu_k, kappa_k, xi_lobe, xi2)
    return wo, torch.exp(mixture_log_pdf(wo, weights, mu, kappa)), k


COSINE_KAPPA = 2.18853   # the vMF that NPM fits to the clamped cosine lobe max(0, n·ω)


def cosine_product(weights, mu, kappa, normal, wi, kappa_c: float = COSINE_KAPPA):
    """NPM's cosine-aware mixture: every lobe times vMF(n', κ_c), a stand-in for the clamped cosine
    around the normal face-forwarded to wi (n' = n if n·wi ≥ 0 else −n), in closed form
    (:func:`product`). Returns (weights', μ', κ') of the normalised product mixture, which
    approximates q·max(0, cos) and is a valid density in its own right: the new weights are
    w_k·s_k / Σ_j w_j·s_j, normalised in log space (the code floors the sum at 1e-5 instead, which
    would leave a sub-normalised mixture where every s_k is tiny)."""
    sign = torch.where((normal * wi).sum(dim=-1, keepdim=True) >= 0, 1.0, -1.0)
    n = (normal * sign)[:, None, :].expand_as(mu)
    mu_p, kappa_p, log_s = product(mu, kappa, n, torch.full_like(kappa, kappa_c))
    log_w = torch.log(weights.clamp(min=1e-38)) + log_s
    return torch.softmax(log_w, dim=-1), mu_p, kappa_p
