"""Numerical core of DF-N / DF-L: *Neural Path Guiding with Distribution Factorization*
(P. Figueiredo, Q. He, N. K. Kalantari, EGSR 2025, CGF 44(4), arXiv 2506.00839), following the team
spec ``shared/specs/df.md`` (section numbers below refer to it).

This module is PyTorch only (no Mitsuba, no Dr.Jit). It holds

* the directional domain, square <-> sphere, u = (1 - z)/2, v = phi/(2 pi), pdf_omega = p(u, v)/(4 pi);
* the 1-D densities of DF-N ("nearest") and DF-L ("linear", flat half bins, no seam wrap), their CDF and
  exact inversion with the stable quadratic root;
* the encodings: dense multi-resolution grid, spherical harmonics (bands 0..3), OneBlob, triangle wave,
  frequency;
* the two guide networks (:class:`DFNetwork`) and the neural radiance cache (:class:`RadianceCache`), both
  bias-free MLPs fed explicit constant-one padding;
* the losses, the masked (sparse) Adam and the zero-started, bias-corrected EMA;
* trainers bundling network, EMA and optimizers (:class:`DFTrainer`, :class:`NRCTrainer`), guide helpers
  for one bounce (:func:`guide_sample`, :func:`guide_pdf`, :func:`guide_vertex`) and a benchmark
  (:func:`time_ops`).

Tensors are float32; the 1-D density code is dtype-generic (the tests run it in float64). Threads are left
to the caller (``torch.set_num_threads``). Seeding is the caller's (``torch.manual_seed``).

Deviations from the spec (each a keyword argument; the default is the spec / paper behaviour):

* ``DenseGrid(wrap=True)`` / ``DFNetwork(grid_wrap=True)``: the top-corner overflow is wrapped modulo the
  level size as in tiny-cuda-nn; ``False`` clamps corner coordinates to ``res - 1`` (an option, off by default).
* ``DFTrainer`` / ``NRCTrainer`` / ``MaskedAdam`` learning rates, betas, eps, L2 and EMA decays are
  arguments with the paper's values as defaults.

Not implemented: the periodic φ seam (optional variant); fp16 + loss scale (fp32 throughout).

Implementation notes (no behavioural difference for the inputs the spec produces):

* Safeguards: ``DenseGrid(clamp_input=True)`` and :func:`one_blob` clamp their inputs to [0, 1], which
  positions inside the inflated AABB, (wi + 1)/2 and the aux values already satisfy (tiny-cuda-nn would
  form unsigned-wrapped indices outside). ``pdf_1d`` clamps t to [0, 1].
* ``MaskedAdam`` tests "gradient exactly zero" per grid *entry* (row of ``features`` values) and keeps per-row
  step counters (the released code's behaviour); tiny-cuda-nn tests each scalar, which differs only when a touched entry
  has some features with exactly zero gradient. Non-finite gradients skip the step and are counted
  (recommended safeguard).
* The first MLP layer is evaluated as a sum of one matrix product per input block plus the row sums of the
  padding columns (the ones' contribution), instead of concatenating the 64/80-wide input; this is the same
  function and the same parameters (``theta_input``/``phi_input`` still build the padded inputs).
* The θ and φ grids have the same geometry, so one lookup (rows and weights) serves both.
"""
from __future__ import annotations

import copy
import itertools
import math
import time
from typing import Iterable, Mapping, Sequence

import torch
import torch.nn as nn

INV_FOUR_PI = 1.0 / (4.0 * math.pi)
TWO_PI = 2.0 * math.pi
ONE_MINUS_EPS = 1.0 - 1e-5   # final clamp of a sampled coordinate
MODES = ("nearest", "linear")


def _check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return mode


# ==== directional domain ===============================================================================
def sphere_to_square(wo: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3) unit directions -> u = (1 - z)/2 in [0, 1], v = atan2(y, x)/(2 pi) wrapped into [0, 1)."""
    z = wo[:, 2].clamp(-1.0, 1.0)
    u = (1.0 - z) * 0.5
    v = torch.atan2(wo[:, 1], wo[:, 0]) * (1.0 / TWO_PI)
    v = torch.where(v < 0, v + 1.0, v)
    # v = -tiny + 1 rounds to 1.0 in float; fold it back to the seam
    v = torch.where(v >= 1.0, torch.zeros_like(v), v)
    return u, v


def square_to_sphere(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`sphere_to_square`: z = 1 - 2u, phi = 2 pi v. Equal-area: pdf_omega = p(u, v)/(4 pi)."""
    z = 1.0 - 2.0 * u
    r = 2.0 * torch.sqrt((u * (1.0 - u)).clamp(min=0.0))    # sqrt(1 - z^2) without cancellation
    phi = TWO_PI * v
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1)


# ==== 1-D densities ====================================================================================
def bin_densities(logits: torch.Tensor) -> torch.Tensor:
    """Bin values P = N * softmax(logits): densities on [0, 1] with sum(P)/N = 1."""
    return logits.shape[-1] * torch.softmax(logits, dim=-1)


def pdf_1d(P: torch.Tensor, t: torch.Tensor, mode: str) -> torch.Tensor:
    """Density at t in [0, 1] of the 1-D distribution with bin values P (B, N); differentiable in P.

    nearest: P[min(floor(tN), N-1)]. linear: values at bin centres (i + 1/2)/N, linear in between, flat
    half bins [0, c_0] and [c_{N-1}, 1] (so the integral is exactly sum(P)/N), no wrap at the ends."""
    _check_mode(mode)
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
    _check_mode(mode)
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
    _check_mode(mode)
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


# ==== encodings ===================================================================================
def _gather_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """table[index] for a 2-D float32 table; 16- and 8-byte rows are copied as one complex element each
    (about 1.5x faster than row-wise index_select on CPU). index: flat int32/int64."""
    f = table.shape[1]
    if table.dtype == torch.float32 and table.is_contiguous() and f in (2, 4):
        as_one = torch.complex64 if f == 2 else torch.complex128
        return table.view(as_one).view(-1).index_select(0, index).view(table.dtype).view(-1, f)
    return table.index_select(0, index)


def _scatter_add_rows(n_rows: int, index: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """zeros(n_rows, F).index_add_(0, index, src), through the fast 1-D kernel on a complex64 view
    (pairs of float32 add exactly like float32)."""
    f = src.shape[1]
    if src.dtype == torch.float32 and f % 2 == 0:
        half = f // 2
        out = torch.zeros(n_rows * half, dtype=torch.complex64, device=src.device)
        idx = (index.to(torch.int32)[:, None] * half
               + torch.arange(half, dtype=torch.int32, device=src.device)).view(-1)
        out.index_add_(0, idx, src.contiguous().view(torch.complex64).view(-1))
        return out.view(torch.float32).view(n_rows, f)
    return torch.zeros(n_rows, f, dtype=src.dtype, device=src.device).index_add_(0, index, src)


class _GridInterpolate(torch.autograd.Function):
    """out[b, l] = sum_c weight[b, l, c] * table[index[b, l, c]]; the gradient goes to the table only.
    Saves just the indices and weights (not the gathered corner features)."""

    @staticmethod
    def forward(ctx, table, index, weight):
        b, levels, corners = index.shape
        ctx.save_for_backward(index, weight)
        ctx.n_rows = table.shape[0]
        if table.device.type == "cpu":   # fused gather + weighted sum (fbgemm), no (B, L, 8, F) temporary
            out = nn.functional.embedding_bag(index.reshape(-1, corners), table,
                                              per_sample_weights=weight.reshape(-1, corners), mode="sum")
            return out.view(b, levels, table.shape[1])
        feats = _gather_rows(table, index.reshape(-1)).view(b, levels, corners, table.shape[1])
        return torch.einsum("blc,blcf->blf", weight, feats)

    @staticmethod
    def backward(ctx, grad_out):
        index, weight = ctx.saved_tensors
        src = weight[..., None] * grad_out[:, :, None, :]
        grad_table = _scatter_add_rows(ctx.n_rows, index.reshape(-1), src.reshape(-1, src.shape[-1]))
        return grad_table, None, None


class DenseGrid(nn.Module):
    """tiny-cuda-nn style dense multi-resolution grid with smoothstep interpolation.

    Level l: scale s_l = base * per_level_scale^l - 1, res_l = ceil(s_l) + 1 vertices per axis, size res_l^3
    rounded up to a multiple of 8. Lookup c = x s_l + 0.5, i = floor(c), t = c - i, weight t^2 (3 - 2t);
    entry (i_x + i_y res + i_z res^2) mod size. One flat table (total_entries, features); output (B, L*F),
    level-major."""

    def __init__(self, levels: int = 8, features: int = 4, base_resolution: int = 8,
                 per_level_scale: float = 1.405, init: float = 1e-4, wrap: bool = True,
                 clamp_input: bool = True):
        super().__init__()
        self.levels, self.features = levels, features
        self.wrap, self.clamp_input = wrap, clamp_input
        # s_l rounded to float32, the precision tiny-cuda-nn computes it in
        scales = [float(torch.tensor(base_resolution * per_level_scale ** l - 1.0, dtype=torch.float32))
                  for l in range(levels)]
        self.scales = scales
        self.resolutions = [int(math.ceil(s)) + 1 for s in scales]
        self.level_sizes = [(r ** 3 + 7) // 8 * 8 for r in self.resolutions]
        offsets = [0]
        for n in self.level_sizes:
            offsets.append(offsets[-1] + n)
        self.level_offsets = offsets[:-1]
        self.n_entries = offsets[-1]
        self.n_output_dims = levels * features
        self.table = nn.Parameter(torch.empty(self.n_entries, features).uniform_(-init, init))
        corner = torch.tensor(list(itertools.product((0, 1), repeat=3)), dtype=torch.int64)  # (8, 3) dx dy dz
        res = torch.tensor(self.resolutions, dtype=torch.int64)
        strides = torch.stack([torch.ones_like(res), res, res * res], dim=1)                  # (L, 3)
        corner_rows = strides @ corner.T + torch.tensor(self.level_offsets)[:, None]          # (L, 8)
        self.register_buffer("_scale", torch.tensor(scales, dtype=torch.float32), persistent=False)
        self.register_buffer("_res", res.to(torch.int32), persistent=False)
        self.register_buffer("_res2", (res * res).to(torch.int32), persistent=False)
        self.register_buffer("_corner_rows_t", corner_rows.T.contiguous().to(torch.int32), persistent=False)
        self.register_buffer("_level_offset", torch.tensor(self.level_offsets, dtype=torch.int32),
                             persistent=False)
        # Levels where (i_x + i_y res + i_z res^2) can reach the level size: for x in [0, 1] the largest
        # corner coordinate is floor(s_l + 0.5) + 1 (float32 as in the lookup); without the input clamp,
        # every level (negative cells included).
        self._wrap_levels = []
        for lvl, (s, r, size, off) in enumerate(zip(scales, self.resolutions, self.level_sizes,
                                                    self.level_offsets)):
            top = int(torch.floor(torch.tensor(s, dtype=torch.float32) + 0.5)) + 1
            if not clamp_input or top * (1 + r + r * r) >= size:
                self._wrap_levels.append((lvl, size, off))

    def lookup(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, 3) in [0, 1]^3 -> flat table rows (B, L, 8) int32 and corner weights (B, L, 8).
        Corner c = 4 dx + 2 dy + dz. Depends only on the grid geometry, so grids of one shape share it.

        The per-axis work runs in an (axis, level, B) layout (contiguous broadcasting is several times
        faster on CPU than broadcasting over a trailing dimension of 3 or 8); the corner weights are
        formed there and transposed once."""
        levels = self.levels
        with torch.no_grad():
            x = x.detach().to(torch.float32)
            if self.clamp_input:
                x = x.clamp(0.0, 1.0)
            b = x.shape[0]
            c = x.t().contiguous()[:, None, :] * self._scale[:, None] + 0.5     # (3, L, B)
            cell = torch.floor(c)
            t = c - cell
            w1 = t * t * (3.0 - 2.0 * t)                                         # smoothstep
            w = torch.stack([1.0 - w1, w1], dim=1)                              # (3 axes, 2 bits, L, B)
            wxy = w[0, :, None] * w[1, None]                                     # (2, 2, L, B)
            weight = (wxy[:, :, None] * w[2, None, None]).view(8, levels, b).permute(2, 1, 0).contiguous()
            cell = cell.to(torch.int32)
            res, res2 = self._res[:, None], self._res2[:, None]
            if self.wrap:
                base = cell[0] + cell[1] * res + cell[2] * res2                  # (L, B)
                index = base[None] + self._corner_rows_t[:, :, None]             # (8, L, B) table rows
                for lvl, size, offset in self._wrap_levels:
                    # only the levels whose corners can pass the level size; row = offset + (i mod size)
                    index[:, lvl].sub_(offset).remainder_(size).add_(offset)
                index = index.permute(2, 1, 0).contiguous()                      # (B, L, 8)
            else:  # labelled alternative: clamp each corner coordinate to res - 1
                bits = torch.arange(2, dtype=torch.int32, device=x.device)[:, None, None]
                ci = torch.minimum((cell[:, None] + bits).clamp_(min=0), res[None] - 1)   # (3, 2, L, B)
                i8 = ci[0][:, None, None] + ci[1][None, :, None] * res + ci[2][None, None, :] * res2
                index = i8.view(8, levels, b).permute(2, 1, 0) + self._level_offset[:, None]
                index = index.contiguous()
        return index, weight

    def interpolate(self, index: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        out = _GridInterpolate.apply(self.table, index, weight)
        return out.reshape(index.shape[0], self.n_output_dims)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.interpolate(*self.lookup(x))


_SH_C = {
    "c0": 0.5 / math.sqrt(math.pi),
    "c1": math.sqrt(3.0) / (2.0 * math.sqrt(math.pi)),
    "c2a": math.sqrt(15.0) / (2.0 * math.sqrt(math.pi)),
    "c2b": math.sqrt(5.0) / (4.0 * math.sqrt(math.pi)),
    "c2c": math.sqrt(15.0) / (4.0 * math.sqrt(math.pi)),
    "c3a": math.sqrt(70.0) / (8.0 * math.sqrt(math.pi)),
    "c3b": math.sqrt(105.0) / (2.0 * math.sqrt(math.pi)),
    "c3c": math.sqrt(42.0) / (8.0 * math.sqrt(math.pi)),
    "c3d": math.sqrt(7.0) / (4.0 * math.sqrt(math.pi)),
    "c3e": math.sqrt(105.0) / (4.0 * math.sqrt(math.pi)),
}


def spherical_harmonics_deg4(d: torch.Tensor) -> torch.Tensor:
    """Real orthonormal SH, bands 0..3 (16 features, tiny-cuda-nn "degree 4" order and signs) of the unit
    vector d (B, 3). The network's (wi + 1)/2 input is evaluated on 2*input - 1 = wi, so pass wi itself."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    xx, yy, zz = x * x, y * y, z * z
    c = _SH_C
    return torch.stack([
        torch.full_like(x, c["c0"]),
        -c["c1"] * y, c["c1"] * z, -c["c1"] * x,
        c["c2a"] * x * y, -c["c2a"] * y * z, c["c2b"] * (3.0 * zz - 1.0), -c["c2a"] * x * z,
        c["c2c"] * (xx - yy),
        c["c3a"] * y * (yy - 3.0 * xx),
        c["c3b"] * x * y * z, c["c3c"] * y * (1.0 - 5.0 * zz), c["c3d"] * z * (5.0 * zz - 3.0),
        c["c3c"] * x * (1.0 - 5.0 * zz), c["c3e"] * z * (xx - yy), c["c3a"] * x * (3.0 * yy - xx),
    ], dim=1)


def one_blob(x: torch.Tensor, bins: int = 4) -> torch.Tensor:
    """OneBlob: (B, D) values in [0, 1] -> (B, D*bins); bin j of a value t holds the mass over
    [j/n, (j+1)/n] of a quartic kernel of radius 1/n centred at t, with copies at t - 1 and t + 1
    (wrap-around). The bins of one value sum to 1. Layout: value-major.

    The copies are folded exactly: for t in [0, 1] the copy at t + 1 puts into bin n-1 what the kernel at t
    has over [-1/n, 0], and the copy at t - 1 puts into bin 0 what it has over [1, 1 + 1/n]. So one kernel
    CDF is evaluated at the n + 3 edges (j/n, j = -1..n+1) and the two outer masses are added back."""
    x = x.clamp(0.0, 1.0)
    edges = torch.arange(-1, bins + 2, dtype=x.dtype, device=x.device) * (1.0 / bins)    # (n + 3,)
    z = ((edges - x[..., None]) * bins).clamp_(-1.0, 1.0)                                # (B, D, n+3)
    zz = z * z
    cdf = z * (15.0 / 16.0 + zz * (-5.0 / 8.0 + zz * (3.0 / 16.0))) + 0.5                # quartic kernel CDF
    mass = cdf[..., 1:] - cdf[..., :-1]                                                  # bins -1..n
    out = mass[..., 1:-1].clone()
    out[..., 0] += mass[..., -1]
    out[..., -1] += mass[..., 0]
    return out.reshape(x.shape[0], -1)


def triangle_wave(u: torch.Tensor, frequencies: int = 12) -> torch.Tensor:
    """(B,) -> (B, frequencies): s_j = u 2^(j-1) + j/4, feature 4 |s_j - floor(s_j) - 1/2| - 1."""
    j = torch.arange(frequencies, dtype=u.dtype, device=u.device)
    s = u[:, None] * torch.exp2(j - 1.0) + 0.25 * j
    return 4.0 * torch.abs(s - torch.floor(s) - 0.5) - 1.0


def frequency_encoding(x: torch.Tensor, octaves: int = 12) -> torch.Tensor:
    """(B, D) -> (B, D*2*octaves): sin(2^j pi x_d), cos(2^j pi x_d), j = 0..octaves-1 (NRC).
    Layout per dimension d: (sin j=0, cos j=0, sin j=1, ...), like tiny-cuda-nn."""
    f = torch.exp2(torch.arange(octaves, dtype=x.dtype, device=x.device)) * math.pi
    a = x[..., None] * f                                                                  # (B, D, J)
    return torch.stack([torch.sin(a), torch.cos(a)], dim=-1).reshape(x.shape[0], -1)


def _ones(b: int, n: int, like: torch.Tensor) -> torch.Tensor:
    return torch.ones(b, n, dtype=like.dtype, device=like.device)


def _pad16(width: int) -> int:
    return (-width) % 16


# ==== networks ============================================================================================
def mlp(in_dims: int, width: int = 64, hidden_layers: int = 3, out_dims: int = 16) -> nn.Sequential:
    """tiny-cuda-nn style MLP: hidden_layers ReLU layers of ``width``, linear output, no biases,
    Xavier-uniform U(+-sqrt(6/(fan_in + fan_out))) per matrix."""
    dims = [in_dims] + [width] * hidden_layers + [out_dims]
    layers: list[nn.Module] = []
    for k in range(len(dims) - 1):
        lin = nn.Linear(dims[k], dims[k + 1], bias=False)
        nn.init.xavier_uniform_(lin.weight)
        layers.append(lin)
        if k < len(dims) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def _first_layer(layer: nn.Linear, parts: Sequence[torch.Tensor], n_ones: int) -> torch.Tensor:
    """layer(cat(parts + [ones(n_ones)])) without building the concatenated input: one addmm per part
    on its block of columns, and the constant-one padding columns enter as their weight row sums."""
    w = layer.weight
    col = sum(p.shape[1] for p in parts)
    out = w[:, col:col + n_ones].sum(dim=1)
    col = 0
    for x in parts:
        out = torch.addmm(out, x, w[:, col:col + x.shape[1]].t())
        col += x.shape[1]
    return out


def _matrices(module: nn.Module) -> list[nn.Parameter]:
    return [m.weight for m in module.modules() if isinstance(m, nn.Linear)]


class DFNetwork(nn.Module):
    """The θ-net (marginal over u, ``n_theta`` bins) and the φ-net (conditional over v given u, ``n_phi``
    bins), each a dense grid + MLP. Inputs: ``pos`` (B, 3) in [0, 1]^3, ``wi`` (B, 3) unit world-space
    vector towards the previous vertex, ``aux`` (B, 3) = (theta_n/pi, phi_n/(2 pi), 1 - exp(-r)).

    θ input: grid 32 | SH 16 | OneBlob(aux) 12 | ones 4 = 64.
    φ input: grid 32 | SH 16 | OneBlob(aux) 12 | triangle(u_cond) 12 | ones 8 = 80."""

    def __init__(self, n_theta: int = 16, n_phi: int = 32, grid_levels: int = 8, grid_features: int = 4,
                 grid_base_resolution: int = 8, grid_per_level_scale: float = 1.405, width: int = 64,
                 hidden_layers: int = 3, oneblob_bins: int = 4, triangle_frequencies: int = 12,
                 grid_init: float = 1e-4, grid_wrap: bool = True):
        super().__init__()
        self.n_theta, self.n_phi = n_theta, n_phi
        self.oneblob_bins, self.triangle_frequencies = oneblob_bins, triangle_frequencies
        grid = dict(levels=grid_levels, features=grid_features, base_resolution=grid_base_resolution,
                    per_level_scale=grid_per_level_scale, init=grid_init, wrap=grid_wrap)
        self.theta_grid = DenseGrid(**grid)
        self.phi_grid = DenseGrid(**grid)
        shared = self.theta_grid.n_output_dims + 16 + 3 * oneblob_bins
        self.n_phi_features = shared
        self.theta_pad = _pad16(shared)
        self.phi_pad = _pad16(shared + triangle_frequencies)
        self.theta_in = shared + self.theta_pad
        self.phi_in = shared + triangle_frequencies + self.phi_pad
        self.theta_mlp = mlp(self.theta_in, width, hidden_layers, n_theta)
        self.phi_mlp = mlp(self.phi_in, width, hidden_layers, n_phi)

    # -- parameter groups for the optimizers --
    def theta_parameters(self) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
        """(MLP matrices, grid tables) of the θ-net."""
        return _matrices(self.theta_mlp), [self.theta_grid.table]

    def phi_parameters(self) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
        return _matrices(self.phi_mlp), [self.phi_grid.table]

    # -- encodings --
    def _direction_aux(self, wi, aux):
        return spherical_harmonics_deg4(wi), one_blob(aux, self.oneblob_bins)

    def _grid_and_features(self, pos, wi, aux) -> tuple[torch.Tensor, torch.Tensor]:
        """(θ grid features (B, 32), φ features (B, 60) = φ grid | SH | OneBlob). The grid lookup geometry,
        SH and OneBlob are computed once for both nets."""
        pos, wi, aux = pos.contiguous(), wi.contiguous(), aux.contiguous()
        index, weight = self.theta_grid.lookup(pos)
        sh, ob = self._direction_aux(wi, aux)
        g_theta = self.theta_grid.interpolate(index, weight)
        return g_theta, torch.cat([self.phi_grid.interpolate(index, weight), sh, ob], dim=1)

    def encode(self, pos, wi, aux) -> tuple[torch.Tensor, torch.Tensor]:
        """(θ-net input (B, 64), φ features (B, 60)), materialised (the fast paths never build the former)."""
        g_theta, feat = self._grid_and_features(pos, wi, aux)
        n_grid = self.theta_grid.n_output_dims
        theta_in = torch.cat([g_theta, feat[:, n_grid:], _ones(feat.shape[0], self.theta_pad, feat)], dim=1)
        return theta_in, feat

    def theta_input(self, pos, wi, aux) -> torch.Tensor:
        return self.encode(pos, wi, aux)[0]

    def phi_input(self, features, u_cond) -> torch.Tensor:
        tri = triangle_wave(u_cond.to(features.dtype), self.triangle_frequencies)
        return torch.cat([features, tri, _ones(features.shape[0], self.phi_pad, features)], dim=1)

    # -- public evaluation API --
    def _theta_mlp_from_parts(self, g_theta, feat):
        n_grid = self.theta_grid.n_output_dims
        h = _first_layer(self.theta_mlp[0], [g_theta, feat[:, n_grid:]], self.theta_pad)
        return self.theta_mlp[1:](h)

    def theta_logits(self, pos, wi, aux) -> torch.Tensor:
        pos, wi, aux = pos.contiguous(), wi.contiguous(), aux.contiguous()
        sh, ob = self._direction_aux(wi, aux)
        h = _first_layer(self.theta_mlp[0], [self.theta_grid(pos), sh, ob], self.theta_pad)
        return self.theta_mlp[1:](h)

    def phi_features(self, pos, wi, aux) -> torch.Tensor:
        """The φ-net input without the u_cond part (grid | SH | OneBlob), reusable for several u_cond."""
        pos, wi, aux = pos.contiguous(), wi.contiguous(), aux.contiguous()
        sh, ob = self._direction_aux(wi, aux)
        return torch.cat([self.phi_grid(pos), sh, ob], dim=1)

    def phi_logits(self, features, u_cond) -> torch.Tensor:
        tri = triangle_wave(u_cond.to(features.dtype), self.triangle_frequencies)
        return self.phi_mlp[1:](_first_layer(self.phi_mlp[0], [features, tri], self.phi_pad))

    def theta_logits_and_phi_features(self, pos, wi, aux) -> tuple[torch.Tensor, torch.Tensor]:
        """theta_logits and phi_features of the same queries, sharing the lookup, SH and OneBlob."""
        g_theta, feat = self._grid_and_features(pos, wi, aux)
        return self._theta_mlp_from_parts(g_theta, feat), feat

    def u_condition(self, u: torch.Tensor, mode: str) -> torch.Tensor:
        """φ-net conditioning: continuous u (linear) or floor(n_theta u)/n_theta (nearest)."""
        if _check_mode(mode) == "linear":
            return u
        return torch.floor(u * self.n_theta).clamp_(max=self.n_theta - 1) * (1.0 / self.n_theta)


class RadianceCache(nn.Module):
    """Neural radiance cache: frequency(pos) 72 | OneBlob((wi+1)/2, aux) 24 | albedos 6 | ones 10 = 112
    -> MLP (width 64, 5 hidden layers, no biases) -> RGB (unconstrained)."""

    def __init__(self, octaves: int = 12, oneblob_bins: int = 4, width: int = 64, hidden_layers: int = 5):
        super().__init__()
        self.octaves, self.oneblob_bins = octaves, oneblob_bins
        raw = 3 * 2 * octaves + 6 * oneblob_bins + 6
        self.pad = _pad16(raw)
        self.n_input_dims = raw + self.pad
        self.net = mlp(self.n_input_dims, width, hidden_layers, 3)

    def encode(self, pos, wi, aux, albedo_d, albedo_s) -> torch.Tensor:
        pos, wi, aux = pos.contiguous(), wi.contiguous(), aux.contiguous()
        ob = one_blob(torch.cat([(wi + 1.0) * 0.5, aux], dim=1), self.oneblob_bins)
        return torch.cat([frequency_encoding(pos, self.octaves), ob, albedo_d, albedo_s,
                          _ones(pos.shape[0], self.pad, pos)], dim=1)

    def forward(self, pos, wi, aux, albedo_d, albedo_s) -> torch.Tensor:
        return self.net(self.encode(pos, wi, aux, albedo_d, albedo_s))


# ==== losses ==============================================================================================
def df_loss(P_theta_at_u: torch.Tensor, P_phi_at_v: torch.Tensor, F: torch.Tensor, p: torch.Tensor):
    """mean_b -(F_b / (p_b + 1e-5)) log(P_θ(u_b) P_φ(v_b | u_b) + 1e-5) (square-domain density)."""
    return torch.mean(-(F / (p + 1e-5)) * torch.log(P_theta_at_u * P_phi_at_v + 1e-5))


def luminance(rgb: torch.Tensor) -> torch.Tensor:
    return 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]


def nrc_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """mean over B*3 of (pred - target)^2 / (lum(pred)^2 + 0.01), the luminance detached."""
    lum = luminance(pred).detach()
    return torch.mean((pred - target) ** 2 / (lum * lum + 0.01)[:, None])


# ==== optimizer and EMA ===============================================================================
class MaskedAdam(torch.optim.Optimizer):
    """Adam with tiny-cuda-nn semantics.

    * L2 (group key ``l2``) is added to the gradient (not decoupled); give it to MLP matrices only.
    * Each parameter has its own step count; lr_t = lr sqrt(1 - β2^t) / (1 - β1^t);
      update w -= lr_t m / (sqrt(v) + eps).
    * Group key ``masked=True`` (grid tables, 2-D): rows whose gradient is exactly zero in a step are
      skipped: no moment update, no step increment (per-row step counters), no value change.
    * :meth:`step` returns False, changes nothing and increments ``skipped_nonfinite`` if any gradient is
      non-finite."""

    def __init__(self, params, lr: float = 3e-2, betas: tuple[float, float] = (0.9, 0.99), eps: float = 1e-15,
                 l2: float = 0.0, masked: bool = False):
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps, l2=l2, masked=masked))
        self.skipped_nonfinite = 0

    def _grads(self) -> list[torch.Tensor]:
        return [p.grad for g in self.param_groups for p in g["params"] if p.grad is not None]

    def grads_finite(self) -> bool:
        """All gradients finite. One float64 sum per tensor: NaN and Inf propagate, and a float64 sum of
        float32 values cannot overflow, so this is exact (and cheaper than isfinite on 4 M entries)."""
        grads = self._grads()
        if not grads:
            return True
        return bool(torch.isfinite(torch.stack([g.sum(dtype=torch.float64) for g in grads])).all())

    @torch.no_grad()
    def step(self, closure=None, check_finite: bool = True) -> bool:  # noqa: D401
        if check_finite and not self.grads_finite():
            self.skipped_nonfinite += 1
            return False
        for group in self.param_groups:
            lr, (b1, b2), eps, l2 = group["lr"], group["betas"], group["eps"], group["l2"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                g = p.grad
                if l2:
                    g = g.add(p, alpha=l2)
                state = self.state[p]
                if not state:
                    state["exp_avg"] = torch.zeros_like(p)
                    state["exp_avg_sq"] = torch.zeros_like(p)
                    state["step"] = (torch.zeros(p.shape[0], dtype=torch.int32, device=p.device)
                                     if group["masked"] else 0)
                m, v = state["exp_avg"], state["exp_avg_sq"]
                if group["masked"]:
                    state["calls"] = state.get("calls", 0) + 1
                    self._masked_update(p, g, m, v, state, lr, b1, b2, eps)
                else:
                    state["step"] += 1
                    t = state["step"]
                    m.lerp_(g, 1.0 - b1)
                    v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
                    lr_t = lr * math.sqrt(1.0 - b2 ** t) / (1.0 - b1 ** t)
                    p.addcdiv_(m, v.sqrt().add_(eps), value=-lr_t)
        return True

    @staticmethod
    def _lr_table(state, lr, b1, b2, dtype, device) -> torch.Tensor:
        """lr_t = lr sqrt(1 - b2^t) / (1 - b1^t) for t = 0..calls (entry 0 = 0), computed in float64.
        A row's step count never exceeds the number of calls, so a row's lr_t is one gather."""
        table = state.get("lr_table")
        key = (lr, b1, b2)
        if table is None or table.numel() <= state["calls"] or state.get("lr_key") != key:
            t = torch.arange(max(2 * state["calls"], 16) + 1, dtype=torch.float64)
            table = lr * torch.sqrt(1.0 - b2 ** t) / (1.0 - b1 ** t)
            table[0] = 0.0
            state["lr_table"], state["lr_key"] = table.to(dtype=dtype, device=device), key
        return state["lr_table"]

    def _masked_update(self, p, g, m, v, state, lr, b1, b2, eps):
        steps = state["step"]
        touched = g.reshape(g.shape[0], -1).ne(0).any(dim=1)
        n_touched = int(touched.sum())
        if n_touched == 0:
            return
        table = self._lr_table(state, lr, b1, b2, p.dtype, p.device)
        shape = (-1,) + (1,) * (p.dim() - 1)
        if n_touched * 4 < p.shape[0]:          # sparse: gather, update and scatter the touched rows only
            rows = touched.nonzero().squeeze(1)
            g_r = g.index_select(0, rows)
            t = steps.index_select(0, rows) + 1
            steps.index_copy_(0, rows, t)
            m_r = m.index_select(0, rows).lerp_(g_r, 1.0 - b1)
            v_r = v.index_select(0, rows).mul_(b2).addcmul_(g_r, g_r, value=1.0 - b2)
            m.index_copy_(0, rows, m_r)
            v.index_copy_(0, rows, v_r)
            lr_t = table.index_select(0, t.long()).view(shape)
            p.index_copy_(0, rows, p.index_select(0, rows).addcdiv_(m_r * lr_t, v_r.sqrt().add_(eps), value=-1.0))
            return
        # dense masked update: untouched rows get moment weight 0 and lr 0, so they stay bit-identical
        steps.add_(touched.to(steps.dtype))
        mask = touched.to(p.dtype).view(shape)
        m.lerp_(g, mask * (1.0 - b1))
        v.lerp_(g * g, mask * (1.0 - b2))
        lr_t = table.index_select(0, (steps * touched).long()).view(shape)          # 0 where untouched
        denom = v.sqrt().add_(eps)
        if eps <= 0:
            denom.clamp_(min=torch.finfo(p.dtype).tiny)    # untouched rows with v = 0: 0 / tiny = 0
        p.addcdiv_(m * lr_t, denom, value=-1.0)


class EMA:
    """Zero-started, bias-corrected exponential moving average of a module's parameters:
    e_t = (γ (1 - γ^(t-1)) e_{t-1} + (1 - γ) w_t) / (1 - γ^t), so e_1 = w_1. ``module`` is a full copy used
    for inference; before the first update all its parameters are zero (DF: uniform guide)."""

    def __init__(self, module: nn.Module, decay: float):
        self.decay = float(decay)
        self.steps = 0
        self.module = copy.deepcopy(module)
        self.module.requires_grad_(False)
        with torch.no_grad():
            for q in self.module.parameters():
                q.zero_()
        self._shadow = list(self.module.parameters())

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        src = list(module.parameters())
        if len(src) != len(self._shadow):
            raise ValueError("EMA.update: module does not match the shadow copy")
        self.steps += 1
        g, t = self.decay, self.steps
        a = g * (1.0 - g ** (t - 1)) / (1.0 - g ** t)
        b = (1.0 - g) / (1.0 - g ** t)
        torch._foreach_mul_(self._shadow, a)
        torch._foreach_add_(self._shadow, [s.detach() for s in src], alpha=b)


# ==== trainers ============================================================================================
class DFTrainer:
    """DFNetwork (raw, trained), its EMA (rendering) and one MaskedAdam per net. ``mode`` is
    "linear" (DF-L) or "nearest" (DF-N)."""

    def __init__(self, mode: str = "linear", lr: float = 3e-2, betas: tuple[float, float] = (0.9, 0.99),
                 eps: float = 1e-15, l2: float = 1e-6, ema_decay: float = 0.95, **network_kwargs):
        self.mode = _check_mode(mode)
        self.net = DFNetwork(**network_kwargs)
        self.ema = EMA(self.net, ema_decay)
        self.optimizers = []
        for mats, grids in (self.net.theta_parameters(), self.net.phi_parameters()):
            self.optimizers.append(MaskedAdam([{"params": mats, "l2": l2, "masked": False},
                                               {"params": grids, "l2": 0.0, "masked": True}],
                                              lr=lr, betas=betas, eps=eps))
        self.steps = 0
        self.skipped_nonfinite = 0

    @property
    def guide(self) -> DFNetwork:
        """The EMA network, the one every render query uses."""
        return self.ema.module

    def loss(self, batch: Mapping[str, torch.Tensor], net: DFNetwork | None = None) -> torch.Tensor:
        net = self.net if net is None else net
        theta_logits, phi_feat = net.theta_logits_and_phi_features(batch["pos"], batch["wi"], batch["aux"])
        u_cond = batch.get("u_cond")
        if u_cond is None:
            u_cond = net.u_condition(batch["u"], self.mode)
        phi = net.phi_logits(phi_feat, u_cond)
        return df_loss(pdf_1d(bin_densities(theta_logits), batch["u"], self.mode),
                       pdf_1d(bin_densities(phi), batch["v"], self.mode), batch["F"], batch["p"])

    def step(self, batch: Mapping[str, torch.Tensor]) -> dict:
        """One Adam step per net and one EMA update on a batch with pos, wi, aux, u, v, u_cond, F, p."""
        for p in self.net.parameters():
            p.grad = None
        loss = self.loss(batch)
        finite = bool(torch.isfinite(loss))
        if finite:
            loss.backward()
            finite = all(o.grads_finite() for o in self.optimizers)
        if not finite:
            self.skipped_nonfinite += 1
            for o in self.optimizers:
                o.skipped_nonfinite += 1
            return dict(loss=float(loss.detach()), skipped=True)
        for o in self.optimizers:
            o.step(check_finite=False)
        self.ema.update(self.net)
        self.steps += 1
        return dict(loss=float(loss.detach()), skipped=False)


_NRC_KEYS = ("pos", "wi", "aux", "albedo_d", "albedo_s")


class NRCTrainer:
    """RadianceCache (raw), its EMA (queries) and Adam (lr 8e-3, eps 1e-8, L2 1e-6 on all its matrices)."""

    def __init__(self, lr: float = 8e-3, betas: tuple[float, float] = (0.9, 0.99), eps: float = 1e-8,
                 l2: float = 1e-6, ema_decay: float = 0.99, **network_kwargs):
        self.net = RadianceCache(**network_kwargs)
        self.ema = EMA(self.net, ema_decay)
        self.optimizer = MaskedAdam([{"params": _matrices(self.net), "l2": l2}], lr=lr, betas=betas, eps=eps)
        self.steps = 0
        self.skipped_nonfinite = 0

    @staticmethod
    def _args(inputs) -> list[torch.Tensor]:
        if isinstance(inputs, Mapping):
            return [inputs[k] for k in _NRC_KEYS]
        return list(inputs)

    def step(self, inputs, target: torch.Tensor) -> dict:
        """inputs: dict with pos, wi, aux, albedo_d, albedo_s (or a sequence in that order); target (B, 3)."""
        for p in self.net.parameters():
            p.grad = None
        loss = nrc_loss(self.net(*self._args(inputs)), target)
        finite = bool(torch.isfinite(loss))
        if finite:
            loss.backward()
            finite = self.optimizer.grads_finite()
        if not finite:
            self.skipped_nonfinite += 1
            self.optimizer.skipped_nonfinite += 1
            return dict(loss=float(loss.detach()), skipped=True)
        self.optimizer.step(check_finite=False)
        self.ema.update(self.net)
        self.steps += 1
        return dict(loss=float(loss.detach()), skipped=False)

    def query(self, inputs) -> torch.Tensor:
        with torch.inference_mode():
            return self.ema.module(*self._args(inputs))


# ==== guide evaluation ===============================================================================
def guide_sample(net: DFNetwork, pos, wi, aux, xi_u, xi_v, mode: str):
    """Sample the factorised guide: returns (wo (B, 3), pdf_omega (B,), u, v)."""
    theta_logits, phi_feat = net.theta_logits_and_phi_features(pos, wi, aux)
    u, p_u = sample_1d(bin_densities(theta_logits), xi_u, mode)
    P_phi = bin_densities(net.phi_logits(phi_feat, net.u_condition(u, mode)))
    v, p_v = sample_1d(P_phi, xi_v, mode)
    return square_to_sphere(u, v), p_u * p_v * INV_FOUR_PI, u, v


def guide_pdf(net: DFNetwork, pos, wi, aux, wo, mode: str) -> torch.Tensor:
    """Solid-angle guide density at world-space directions wo (B, 3)."""
    u, v = sphere_to_square(wo)
    theta_logits, phi_feat = net.theta_logits_and_phi_features(pos, wi, aux)
    P_phi = bin_densities(net.phi_logits(phi_feat, net.u_condition(u, mode)))
    return pdf_1d(bin_densities(theta_logits), u, mode) * pdf_1d(P_phi, v, mode) * INV_FOUR_PI


def guide_vertex(net: DFNetwork, pos, wi, aux, xi_u, xi_v, guided, wo_bsdf, mode: str, wo_nee=None):
    """One bounce: one θ pass and one φ pass for all lanes: guided lanes sample (u, v) from the
    guide, the other lanes take the square coordinates of the (world-space) BSDF direction ``wo_bsdf``, and
    the φ-net is conditioned on that u. Returns (wo, q(wo)) and, with ``wo_nee``, q at the NEE direction
    (a second φ pass reusing the features)."""
    theta_logits, phi_feat = net.theta_logits_and_phi_features(pos, wi, aux)
    P_theta = bin_densities(theta_logits)
    u_b, v_b = sphere_to_square(wo_bsdf)
    u_g, _ = sample_1d(P_theta, xi_u, mode)
    u = torch.where(guided, u_g, u_b)
    P_phi = bin_densities(net.phi_logits(phi_feat, net.u_condition(u, mode)))
    v_g, _ = sample_1d(P_phi, xi_v, mode)
    v = torch.where(guided, v_g, v_b)
    wo = torch.where(guided[:, None], square_to_sphere(u, v), wo_bsdf)
    q = pdf_1d(P_theta, u, mode) * pdf_1d(P_phi, v, mode) * INV_FOUR_PI
    if wo_nee is None:
        return wo, q
    # the tracer passes a zero vector where no light was sampled: those lanes need no φ pass
    q_l = torch.zeros_like(q)
    idx = torch.nonzero((wo_nee * wo_nee).sum(dim=1) > 0.5).squeeze(1)
    if idx.numel():
        u_l, v_l = sphere_to_square(wo_nee[idx])
        P_phi_l = bin_densities(net.phi_logits(phi_feat[idx], net.u_condition(u_l, mode)))
        q_l[idx] = pdf_1d(P_theta[idx], u_l, mode) * pdf_1d(P_phi_l, v_l, mode) * INV_FOUR_PI
    return wo, q, q_l


# ==== input helpers ==================================================================================
def normalise_position(x: torch.Tensor, bbox_min: Sequence[float], bbox_max: Sequence[float]) -> torch.Tensor:
    """AABB inflated by 0.005 * |diagonal| per side, then x -> 0.5 + (x - centre)/extent, about [0, 1]^3."""
    lo = torch.as_tensor(bbox_min, dtype=x.dtype, device=x.device)
    hi = torch.as_tensor(bbox_max, dtype=x.dtype, device=x.device)
    pad = 0.005 * torch.linalg.vector_norm(hi - lo)
    extent = (hi - lo) + 2.0 * pad
    return 0.5 + (x - 0.5 * (lo + hi)) / extent


def aux_features(normal: torch.Tensor, roughness: torch.Tensor) -> torch.Tensor:
    """(θ_n/π, φ_n/(2π) in [0, 1), 1 - exp(-r)) from a world shading normal (safe acos) and roughness r."""
    theta = torch.acos(normal[:, 2].clamp(-1.0, 1.0)) * (1.0 / math.pi)
    phi = torch.atan2(normal[:, 1], normal[:, 0]) * (1.0 / TWO_PI)
    phi = torch.where(phi < 0, phi + 1.0, phi)
    phi = torch.where(phi >= 1.0, torch.zeros_like(phi), phi)
    return torch.stack([theta, phi, 1.0 - torch.exp(-roughness)], dim=1)


# ==== benchmark ===========================================================================================
def _random_inputs(b: int, generator: torch.Generator):
    wi = torch.randn(b, 3, generator=generator)
    wi = wi / wi.norm(dim=1, keepdim=True)
    return dict(pos=torch.rand(b, 3, generator=generator), wi=wi, aux=torch.rand(b, 3, generator=generator))


def _timed(fn, repeats: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats * 1e3


def time_ops(batch_sizes: Iterable[int] = (2 ** 14, 2 ** 15, 2 ** 16, 2 ** 17, 2 ** 18), repeats: int = 3,
             mode: str = "linear", seed: int = 0) -> list[dict]:
    """Milliseconds per call: DF inference (θ + φ logits with the EMA net, inference_mode), the full guide
    sample + pdf (:func:`guide_sample`), the training forward (loss with autograd) and backward (timed as
    forward+backward minus forward), a DF training step (forward, backward, both optimizers, EMA), and
    the same for the NRC. Random uniform positions (worst case for the grid caches)."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    df, nrc = DFTrainer(mode), NRCTrainer()
    rows = []
    for b in batch_sizes:
        x = _random_inputs(b, gen)
        u, v = torch.rand(b, generator=gen), torch.rand(b, generator=gen)
        batch = dict(x, u=u, v=v, u_cond=df.net.u_condition(u, mode), F=torch.rand(b, generator=gen),
                     p=torch.full((b,), INV_FOUR_PI))
        df.step(batch)                                  # non-zero EMA weights
        nrc_in = dict(x, albedo_d=torch.rand(b, 3, generator=gen), albedo_s=torch.rand(b, 3, generator=gen))
        target = torch.rand(b, 3, generator=gen)
        xi = torch.rand(b, generator=gen), torch.rand(b, generator=gen)

        def df_infer():
            with torch.inference_mode():
                logits, feat = df.guide.theta_logits_and_phi_features(x["pos"], x["wi"], x["aux"])
                df.guide.phi_logits(feat, batch["u_cond"])

        def df_guide():
            with torch.inference_mode():
                guide_sample(df.guide, x["pos"], x["wi"], x["aux"], xi[0], xi[1], mode)

        def df_forward():
            for prm in df.net.parameters():
                prm.grad = None
            return df.loss(batch)

        def nrc_forward():
            for prm in nrc.net.parameters():
                prm.grad = None
            return nrc_loss(nrc.net(*nrc._args(nrc_in)), target)

        row = dict(batch=b, df_infer_ms=_timed(df_infer, repeats), df_guide_ms=_timed(df_guide, repeats),
                   df_forward_ms=_timed(df_forward, repeats),
                   df_backward_ms=_timed(lambda: df_forward().backward(), repeats) - _timed(df_forward, repeats),
                   nrc_forward_ms=_timed(nrc_forward, repeats),
                   nrc_backward_ms=_timed(lambda: nrc_forward().backward(), repeats) - _timed(nrc_forward, repeats),
                   df_train_ms=_timed(lambda: df.step(batch), repeats),
                   nrc_infer_ms=_timed(lambda: nrc.query(nrc_in), repeats),
                   nrc_train_ms=_timed(lambda: nrc.step(nrc_in, target), repeats))
        row["df_infer_us_per_query"] = row["df_infer_ms"] * 1e3 / b
        row["df_guide_us_per_query"] = row["df_guide_ms"] * 1e3 / b
        rows.append(row)
    return rows
