"""1-D densities on [0, 1] given by N bin values: piecewise constant ("nearest") or piecewise linear
between bin centres ("linear", flat half bins at both ends, no wrap), with their exact CDF and
inverse-CDF sampling (the stable quadratic root). DF's θ and φ factors are such densities; any
method with a binned 1-D factor can use them. Dtype-generic (the tests run them in float64).
"""
from __future__ import annotations

import torch

ONE_MINUS_EPS = 1.0 - 1e-5   # final clamp of a sampled coordinate
MODES = ("nearest", "linear")


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return mode


def bin_densities(logits: torch.Tensor) -> torch.Tensor:
    """Bin values P = N * softmax(logits): densities on [0, 1] with sum(P)/N = 1."""
    return logits.shape[-1] * torch.softmax(logits, dim=-1)


def pdf_1d(P: torch.Tensor, t: torch.Tensor, mode: str) -> torch.Tensor:
    """Density at t in [0, 1] of the 1-D distribution with bin values P (B, N); differentiable in P.

    nearest: P[min(floor(tN), N-1)]. linear: values at bin centres (i + 1/2)/N, linear in between, flat
    half bins [0, c_0] and [c_{N-1}, 1] (so the integral is exactly sum(P)/N), no wrap at the ends."""
    check_mode(mode)
    n = P.shape[1]
    t = t.clamp(0.0, 1.0)
    if mode == "nearest":
        i = (t * n).long().clamp_(max=n - 1)
        return torch.gather(P, 1, i[:, None])[:, 0]
    s = t * n - 0.5
    i = torch.floor(s)
    w = s - i
    i = i.long()
    lohi = torch.stack([i.clamp(0, n - 1), (i + 1).clamp(0, n - 1)], dim=1)
    p = torch.gather(P, 1, lohi)
    return p[:, 0] + (p[:, 1] - p[:, 0]) * w


def _segment_masses(P: torch.Tensor, mode: str) -> torch.Tensor:
    """Masses of the sampling segments: N bins (nearest) or N + 1 segments (linear, table)."""
    n = P.shape[1]
    if mode == "nearest":
        return P * (1.0 / n)
    ends = torch.cat([P[:, :1], P, P[:, -1:]], dim=1)           # (B, N + 2): P_0, P_0..P_{N-1}, P_{N-1}
    width = torch.full((n + 1,), 1.0 / n, dtype=P.dtype, device=P.device)
    width[0] = width[-1] = 0.5 / n
    return (ends[:, :-1] + ends[:, 1:]) * (0.5 * width)


def _segment_geometry(P: torch.Tensor, j: torch.Tensor, mode: str):
    """Start a, width h and end values p_a, p_b of segment j (B,) for each lane."""
    n = P.shape[1]
    dt = P.dtype
    if mode == "nearest":
        pa = torch.gather(P, 1, j[:, None])[:, 0]
        a = j.to(dt) * (1.0 / n)
        h = torch.full_like(a, 1.0 / n)
        return a, h, pa, pa
    lohi = torch.stack([(j - 1).clamp(0, n - 1), j.clamp(0, n - 1)], dim=1)
    p = torch.gather(P, 1, lohi)
    edge = (j == 0) | (j == n)
    dev = P.device
    a = torch.where(j == 0, torch.zeros((), dtype=dt, device=dev), (j.to(dt) - 0.5) * (1.0 / n))
    h = torch.where(edge, torch.full((), 0.5 / n, dtype=dt, device=dev), torch.full((), 1.0 / n, dtype=dt, device=dev))
    return a, h, p[:, 0], p[:, 1]


def _segment_index(t: torch.Tensor, n: int, mode: str) -> torch.Tensor:
    if mode == "nearest":
        return (t * n).long().clamp_(0, n - 1)
    return torch.floor(t * n + 0.5).long().clamp_(0, n)


def cdf_1d(P: torch.Tensor, t: torch.Tensor, mode: str) -> torch.Tensor:
    """CDF of :func:`pdf_1d` at t (exact integral of the piecewise constant / linear density)."""
    check_mode(mode)
    t = t.clamp(0.0, 1.0)
    mass = _segment_masses(P, mode)
    before = torch.cumsum(mass, dim=1) - mass                   # exclusive cumulative mass
    j = _segment_index(t, P.shape[1], mode)
    a, h, pa, pb = _segment_geometry(P, j, mode)
    x = (t - a).clamp(min=0.0)
    return torch.gather(before, 1, j[:, None])[:, 0] + pa * x + (pb - pa) / (2.0 * h) * x * x


def sample_1d(P: torch.Tensor, xi: torch.Tensor, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Invert the CDF of :func:`pdf_1d` at xi in [0, 1) (B,). Returns (t, pdf_1d(P, t)).

    Segments: the N bins (nearest) or N + 1 segments (linear). xi is scaled by the computed total mass, the
    segment is chosen by ``searchsorted`` (``right=True`` never selects a zero-mass segment), then
    p_a x + (p_b - p_a)/(2h) x^2 = r is solved with the stable root x = 2r / (p_a + sqrt(p_a^2 + 2(p_b - p_a) r/h)).
    A zero denominator (zero-mass segment, only through rounding) falls back to x = xi' h. t in [0, 1 - 1e-5]."""
    check_mode(mode)
    mass = _segment_masses(P, mode)
    cum = torch.cumsum(mass, dim=1)
    with torch.no_grad():
        total = cum[:, -1:]
        x = xi[:, None].to(P.dtype) * total
        x = torch.minimum(x, torch.nextafter(total, torch.zeros_like(total)))  # stay below the total
        j = torch.searchsorted(cum.detach(), x, right=True).clamp_(max=cum.shape[1] - 1)[:, 0]
    cum_before = torch.gather(cum, 1, (j - 1).clamp(min=0)[:, None])[:, 0]
    cum_before = torch.where(j > 0, cum_before, torch.zeros_like(cum_before))
    r = (x[:, 0] - cum_before).clamp(min=0.0)
    a, h, pa, pb = _segment_geometry(P, j, mode)
    den = pa + torch.sqrt((pa * pa + 2.0 * (pb - pa) * r / h).clamp(min=0.0))
    m = torch.gather(mass, 1, j[:, None])[:, 0]
    frac = torch.where(m > 0, r / m.clamp(min=1e-30), torch.full_like(r, 0.5)).clamp(0.0, 1.0)
    ok = den > 1e-12
    x_local = torch.where(ok, 2.0 * r / torch.where(ok, den, torch.ones_like(den)), frac * h)
    x_local = torch.minimum(x_local.clamp(min=0.0), h)
    t = (a + x_local).clamp(0.0, ONE_MINUS_EPS)
    return t, pdf_1d(P, t, mode)
