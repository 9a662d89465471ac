"""Input encodings for neural guides and caches (PyTorch), following tiny-cuda-nn's definitions:
the dense multi-resolution grid with smoothstep interpolation (:class:`DenseGrid`), real spherical
harmonics of bands 0..3, OneBlob, the triangle wave and the frequency encoding.
"""
from __future__ import annotations

import itertools
import math

import torch
import torch.nn as nn

from methods.blocks import training


def _gather_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """table[index] for a 2-D float32 table; 16- and 8-byte rows are copied as one complex element each
    (about 1.5x faster than row-wise index_select on CPU). index: flat int32/int64."""
    f = table.shape[1]
    if table.dtype == torch.float32 and table.is_contiguous() and f in (2, 4):
        as_one = torch.complex64 if f == 2 else torch.complex128
        return table.view(as_one).view(-1).index_select(0, index).view(table.dtype).view(-1, f)
    return table.index_select(0, index)


#: on the PyTorch path a row-sparse grid (``DenseGrid(row_sparse_grad=True)``) hands back rows while a
#: batch's corner count is at most this many times the table's rows, else a dense gradient (see
#: ``_GridInterpolate.backward``): past that, scattering rows costs more than a dense add. With the C
#: kernels (methods.blocks.native) rows won at every size measured, so they always hand back rows
#: (docs/measurements.md, "constants measured").
ROW_SPARSE_UP_TO = 1.25


class _GridInterpolate(torch.autograd.Function):
    """out_t[b, l] = sum_c weight[b, l, c] * table_t[index[b, l, c]] for each table t sharing one lookup;
    the gradient goes to the tables only. Saves just the indices and weights (not the gathered corner
    features)."""

    @staticmethod
    def forward(ctx, index, weight, row_sparse, *tables):
        b, levels, corners = index.shape
        ctx.save_for_backward(index, weight)
        ctx.n_rows = tables[0].shape[0]
        ctx.row_sparse_tables = tables if row_sparse else None
        outs = []
        for table in tables:
            if table.device.type == "cpu":   # fused gather + weighted sum (fbgemm), no (B, L, 8, F) temporary
                out = nn.functional.embedding_bag(index.reshape(-1, corners), table,
                                                  per_sample_weights=weight.reshape(-1, corners), mode="sum")
                outs.append(out.view(b, levels, table.shape[1]))
            else:
                feats = _gather_rows(table, index.reshape(-1)).view(b, levels, corners, table.shape[1])
                outs.append(torch.einsum("blc,blcf->blf", weight, feats))
        return tuple(outs) if len(outs) > 1 else outs[0]

    @staticmethod
    def backward(ctx, *grad_outs):
        index, weight = ctx.saved_tensors
        tables = ctx.row_sparse_tables
        # rows and values to the tables themselves (training.row_gradients_to_tables): always with the C
        # kernel, on the PyTorch path while the batch's corners are at most ROW_SPARSE_UP_TO x the
        # table's rows (past that most rows are touched and its dense gradient is as cheap)
        if tables is not None:
            native = training.native_row_gradients(tables, index, grad_outs)
            if native or index.numel() <= ROW_SPARSE_UP_TO * ctx.n_rows:
                training.row_gradients_to_tables(tables, index, weight, grad_outs, native_ok=native)
                return (None, None, None) + (None,) * len(grad_outs)
        grads = []
        for g in grad_outs:
            src = weight[..., None] * g[:, :, None, :]
            grads.append(training.scatter_add_rows(ctx.n_rows, index.reshape(-1), src.reshape(-1, src.shape[-1])))
        return (None, None, None, *grads)


def interpolate_tables(grids, index: torch.Tensor, weight: torch.Tensor) -> list:
    """Each grid's features (B, L*F) at one lookup (``index``, ``weight`` from any of them: they must
    share a geometry). One autograd node for all, so a row-sparse backward finds the touched rows once
    for every table."""
    tables = [g.table for g in grids]
    row_sparse = all(g.row_sparse_grad and g.table.requires_grad for g in grids)
    outs = _GridInterpolate.apply(index, weight, row_sparse, *tables)
    outs = outs if isinstance(outs, tuple) else (outs,)
    return [o.reshape(index.shape[0], g.n_output_dims) for o, g in zip(outs, grids)]


class DenseGrid(nn.Module):
    """tiny-cuda-nn style dense multi-resolution grid with smoothstep interpolation.

    Level l: scale s_l = base * per_level_scale^l - 1, res_l = ceil(s_l) + 1 vertices per axis, size res_l^3
    rounded up to a multiple of 8. Lookup c = x s_l + 0.5, i = floor(c), t = c - i, weight t^2 (3 - 2t);
    entry (i_x + i_y res + i_z res^2) mod size. One flat table (total_entries, features); output (B, L*F),
    level-major."""

    def __init__(self, levels: int = 8, features: int = 4, base_resolution: int = 8,
                 per_level_scale: float = 1.405, init: float = 1e-4, wrap: bool = True,
                 clamp_input: bool = True, row_sparse_grad: bool = False):
        super().__init__()
        # True: backward leaves table.grad None and gives the table its touched rows' gradients
        # (methods.blocks.training.row_gradient), which MaskedAdam updates without a dense pass
        self.row_sparse_grad = row_sparse_grad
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
        return interpolate_tables([self], index, weight)[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.interpolate(*self.lookup(x))


SH_C = {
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
    c = SH_C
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


def spherical_harmonics_deg2(d: torch.Tensor) -> torch.Tensor:
    """Real orthonormal SH, bands 0 and 1 (4 features, tiny-cuda-nn "degree 2"): the first four of
    :func:`spherical_harmonics_deg4`, 1/(2√π), −√3/(2√π)·y, √3/(2√π)·z, −√3/(2√π)·x."""
    c0, c1 = SH_C["c0"], SH_C["c1"]
    return torch.stack([torch.full_like(d[:, 0], c0), -c1 * d[:, 1], c1 * d[:, 2], -c1 * d[:, 0]], dim=1)


def aux_features(normal: torch.Tensor, roughness: torch.Tensor) -> torch.Tensor:
    """(θ_n/π, φ_n/(2π) in [0, 1), 1 - exp(-r)) from a world shading normal (safe acos) and roughness r."""
    theta = torch.acos(normal[:, 2].clamp(-1.0, 1.0)) * (1.0 / math.pi)
    phi = torch.atan2(normal[:, 1], normal[:, 0]) * (1.0 / (2.0 * math.pi))
    phi = torch.where(phi < 0, phi + 1.0, phi)
    phi = torch.where(phi >= 1.0, torch.zeros_like(phi), phi)
    return torch.stack([theta, phi, 1.0 - torch.exp(-roughness)], dim=1)


def vertex_aux(normal: torch.Tensor, roughness: torch.Tensor | None) -> torch.Tensor:
    """The aux inputs DF and NPM share, from the tracer's per-lane roughness (the microfacet alpha
    scale): r = sqrt(alpha), so sqrt(α) for microfacet lobes, ``principled``'s own roughness (the
    tracer sends its square), 1 for diffuse BSDFs without a glossy lobe, 0 for smooth ones. No
    roughness at all means the tracer skipped product inputs because every surface is diffuse, so
    every lane is r = 1."""
    if roughness is None:
        r = torch.ones_like(normal[:, 0])
    else:
        r = torch.sqrt(torch.clamp(roughness, min=0.0))
    return aux_features(normal, r)


def one_blob_gaussian(x: torch.Tensor, bins: int = 32) -> torch.Tensor:
    """NIS's one-blob: (B, D) values in [0, 1] -> (B, D*bins), bin j of a value s holding
    exp(-d²/2) with d = (s - c_j)·bins and centres c_j = (j + 1/2)/bins: a Gaussian of σ = 1/bins and
    peak 1, unnormalised, no wrap-around. Entries with d² > 50 (below e^-25) are exactly 0: their
    float32 values would be denormals, which make the next matmul several times slower on CPU.
    Layout: value-major."""
    centres = (torch.arange(bins, dtype=x.dtype, device=x.device) + 0.5) * (1.0 / bins)
    d = (x.clamp(0.0, 1.0)[..., None] - centres) * bins
    d2 = d * d
    far = d2 > 50.0
    e = torch.exp(-0.5 * torch.clamp(d2, max=50.0))
    return torch.where(far, torch.zeros_like(e), e).reshape(x.shape[0], -1)
