"""Render-time evaluation of neural guides inside the tracer's Dr.Jit kernels: the Dr.Jit twins of
the PyTorch blocks a guide *evaluates* (the dense grid, SH bands 0..3, OneBlob and NIS's Gaussian
one-blob, the triangle wave, ReLU MLPs with or without biases, the binned 1-D densities and the
equal-area square), built from weights exported from the torch modules.

Why: a host (PyTorch) guide makes the tracer split every bounce into kernels, evaluate the wavefront,
compact the lanes that need a query, cross to torch and scatter the answers back; on a CPU that
overhead costs more than the networks' arithmetic. Evaluated here, a guide is traced into the
tracer's own kernels (so render passes run in the megakernel) and the MLPs run as Dr.Jit cooperative
vectors (``drjit.nn``), which on the LLVM backend are vectorised across lanes.

The torch modules stay the reference and the training path: every function here computes the same
formula as its torch twin (named in its docstring) in float32, so pdfs and samples agree to float
round-off (tested). Values are Python lists of ``mi.Float`` (one per feature or bin), so per-bin
loops unroll into the kernel; nothing here loops over lanes. Sums are written ``a = a + b``, never
``a += b``: Dr.Jit's in-place operators rebind the array object itself, which would also change the
list entry it was taken from.
"""
from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi
ONE_MINUS_EPS = 1.0 - 1e-5     # the torch sampler's final clamp of a sampled coordinate


def _mi():
    import drjit as dr
    import mitsuba as mi
    return dr, mi


# ---- position input ---------------------------------------------------------------------------------
class BoxMap:
    """x -> 0.5 + (x - centre)/extent per axis, the torch guides' ``_position`` with their scene box."""

    def __init__(self, box):
        centre, extent = (x.detach().cpu().numpy().astype(float) for x in box)
        self.centre, self.extent = [float(c) for c in centre], [float(e) for e in extent]

    def __call__(self, p) -> list:
        return [0.5 + (p[k] - self.centre[k]) / self.extent[k] for k in range(3)]


# ---- MLPs ------------------------------------------------------------------------------------------
class JitMLP:
    """A bias-free ReLU MLP (:func:`methods.blocks.mlp.mlp`) as packed Dr.Jit matrices. The input
    includes the constant-one padding columns (they play the biases' role)."""

    def __init__(self, sequential):
        import torch.nn as tnn
        weights = [m.weight for m in sequential.modules() if isinstance(m, tnn.Linear)]
        self.in_dims, self.out_dims = weights[0].shape[1], weights[-1].shape[0]
        self.layers = JitLinears([(w, None) for w in weights])
        self.nbytes = self.layers.nbytes

    def __call__(self, inputs: list) -> list:
        if len(inputs) != self.in_dims:
            raise ValueError(f"MLP expects {self.in_dims} inputs, got {len(inputs)}")
        h = coop(inputs)
        last = len(self.layers.views) - 1
        for k in range(last + 1):
            h = self.layers.apply(k, h)
            if k < last:
                h = relu(h)
        return list(h)


class JitLinears:
    """Linear layers (weight, bias or None) packed into one Dr.Jit buffer; ``apply(k, h)`` is layer k
    on the cooperative vector h (``torch.nn.functional.linear``)."""

    def __init__(self, layers):
        dr, mi = _mi()
        import drjit.nn as nn
        arrays, self.shapes, self.nbytes = [], [], 0
        for w, b in layers:
            w = np.ascontiguousarray(w.detach().float().cpu().numpy() if hasattr(w, "detach") else w, np.float32)
            arrays.append(mi.TensorXf(w))
            if b is not None:
                b = np.ascontiguousarray(b.detach().float().cpu().numpy() if hasattr(b, "detach") else b, np.float32)
                arrays.append(mi.TensorXf(b))
            self.shapes.append((w.shape, b is not None))
            self.nbytes += 4 * (w.size + (0 if b is None else b.size))
        packed = nn.pack(*arrays, layout="inference")
        views = list(packed) if isinstance(packed, tuple) else [packed]
        self.views = []
        for _, has_bias in self.shapes:
            self.views.append((views.pop(0), views.pop(0) if has_bias else None))

    def apply(self, k: int, h):
        import drjit.nn as nn
        A, b = self.views[k]
        return nn.matvec(A, h, b) if b is not None else nn.matvec(A, h)



def coop(values: list):
    """A list of per-lane floats as a cooperative vector."""
    import drjit.nn as nn
    return nn.CoopVec(*values)


def relu(h):
    dr, _ = _mi()
    return dr.maximum(h, 0.0)


def one_blob_gaussian(values: list, bins: int = 32) -> list:
    """NIS's one-blob (``encodings.one_blob_gaussian``): per value s in [0, 1], bins j holding
    exp(-d²/2), d = (s - (j + 1/2)/bins)·bins, exactly 0 where d² > 50; value-major."""
    dr, _ = _mi()
    out = []
    for x in values:
        x = dr.clip(x, 0.0, 1.0)
        for j in range(bins):
            d = (x - (j + 0.5) * (1.0 / bins)) * bins
            d2 = d * d
            out.append(dr.select(d2 > 50.0, 0.0, dr.exp(-0.5 * dr.minimum(d2, 50.0))))
    return out


def ones(like, n: int) -> list:
    dr, mi = _mi()
    one = dr.full(mi.Float, 1.0, dr.width(like))
    return [one] * n


# ---- dense grid -------------------------------------------------------------------------------------
class JitDenseGrid:
    """Geometry of a :class:`methods.blocks.encodings.DenseGrid` (levels, scales, sizes, wrap) and the
    lookup; tables are passed to :meth:`interpolate`, so grids of one shape share one lookup."""

    def __init__(self, grid):
        self.levels, self.features = grid.levels, grid.features
        self.scales = list(grid.scales)
        self.resolutions = list(grid.resolutions)
        self.level_sizes = list(grid.level_sizes)
        self.level_offsets = list(grid.level_offsets)
        self.wrap, self.clamp_input = grid.wrap, grid.clamp_input
        self.wrap_levels = {lvl for lvl, _, _ in grid._wrap_levels}

    @staticmethod
    def table(*grids):
        """The grids' (entries, features) tables as one flat ``mi.Float``; several grids of one geometry
        are interleaved row by row (row r holds every grid's features of entry r), so one packet load
        per corner serves all of them (:meth:`interpolate_many`)."""
        _, mi = _mi()
        rows = [np.ascontiguousarray(g.table.detach().float().cpu().numpy()) for g in grids]
        return mi.Float(np.ascontiguousarray(np.concatenate(rows, axis=1)).reshape(-1))

    def lookup(self, pos: list) -> list:
        """Per level, the 8 corners' (table row, smoothstep weight), corner c = 4 dx + 2 dy + dz
        (``DenseGrid.lookup``)."""
        dr, mi = _mi()
        if self.clamp_input:
            pos = [dr.clip(x, 0.0, 1.0) for x in pos]
        out = []
        for lvl in range(self.levels):
            scale, res = self.scales[lvl], self.resolutions[lvl]
            size, offset = self.level_sizes[lvl], self.level_offsets[lvl]
            cells, weights = [], []
            for x in pos:
                c = x * scale + 0.5
                cell = dr.floor(c)
                t = c - cell
                w1 = t * t * (3.0 - 2.0 * t)
                cells.append(mi.Int32(cell))
                weights.append((1.0 - w1, w1))
            corners = []
            for dx in (0, 1):
                for dy in (0, 1):
                    for dz in (0, 1):
                        w = weights[0][dx] * weights[1][dy] * weights[2][dz]
                        if self.wrap:
                            i = (cells[0] + dx) + (cells[1] + dy) * res + (cells[2] + dz) * (res * res)
                            if lvl in self.wrap_levels:
                                i = i % size
                                i = dr.select(i < 0, i + size, i)
                        else:
                            ci = [dr.minimum(dr.maximum(cells[a] + b, 0), res - 1)
                                  for a, b in ((0, dx), (1, dy), (2, dz))]
                            i = ci[0] + ci[1] * res + ci[2] * (res * res)
                        corners.append((mi.UInt32(i + offset), w))
            out.append(corners)
        return out

    def interpolate(self, table, lookup: list) -> list:
        """level-major features sum_c w_c table[row_c] (``DenseGrid.interpolate``)."""
        return self.interpolate_many(table, lookup, 1)[0]

    def interpolate_many(self, table, lookup: list, count: int) -> list:
        """The features of ``count`` grids interleaved in ``table`` (:meth:`table`), one list each. A
        corner's row of count x features floats is one packet gather when that is 2, 4, 8 or 16 floats
        (one 8-float gather per corner for DF's two grids instead of two 4-float ones, measured faster:
        docs/measurements.md); the weighted sums run in the same order as for a single grid."""
        dr, mi = _mi()
        f = self.features
        width = f * count
        outs = [[] for _ in range(count)]
        for corners in lookup:
            acc = [None] * width
            for row, w in corners:
                if width in (2, 4, 8, 16):
                    g = dr.gather(mi.ArrayXf, table, row, shape=(width, dr.width(row)))
                    vals = [g[k] for k in range(width)]
                elif width == 3:
                    g = dr.gather(mi.Vector3f, table, row)
                    vals = [g.x, g.y, g.z]
                else:
                    vals = [dr.gather(mi.Float, table, row * width + k) for k in range(width)]
                acc = [w * v if a is None else dr.fma(w, v, a) for a, v in zip(acc, vals)]
            for t in range(count):
                outs[t].extend(acc[t * f:(t + 1) * f])
        return outs


# ---- encodings --------------------------------------------------------------------------------------
def spherical_harmonics_deg4(d) -> list:
    """16 real SH of bands 0..3 of the unit vector d (``encodings.spherical_harmonics_deg4``)."""
    from methods.blocks.encodings import SH_C as c
    dr, mi = _mi()
    x, y, z = d[0], d[1], d[2]
    xx, yy, zz = x * x, y * y, z * z
    return [dr.full(mi.Float, c["c0"], dr.width(x)),
            -c["c1"] * y, c["c1"] * z, -c["c1"] * x,
            c["c2a"] * x * y, -c["c2a"] * y * z, c["c2b"] * (3.0 * zz - 1.0), -c["c2a"] * x * z,
            c["c2c"] * (xx - yy),
            c["c3a"] * y * (yy - 3.0 * xx),
            c["c3b"] * x * y * z, c["c3c"] * y * (1.0 - 5.0 * zz), c["c3d"] * z * (5.0 * zz - 3.0),
            c["c3c"] * x * (1.0 - 5.0 * zz), c["c3e"] * z * (xx - yy), c["c3a"] * x * (3.0 * yy - xx)]


def one_blob(values: list, bins: int = 4) -> list:
    """OneBlob with the quartic kernel and wrap-around (``encodings.one_blob``), value-major."""
    dr, _ = _mi()
    out = []
    for x in values:
        x = dr.clip(x, 0.0, 1.0)
        cdf = []
        for j in range(-1, bins + 2):
            z = dr.clip((j / bins - x) * bins, -1.0, 1.0)
            zz = z * z
            cdf.append(z * (15.0 / 16.0 + zz * (-5.0 / 8.0 + zz * (3.0 / 16.0))) + 0.5)
        mass = [b - a for a, b in zip(cdf[:-1], cdf[1:])]      # bins -1..n
        inner = mass[1:-1]
        inner[0] = inner[0] + mass[-1]
        inner[-1] = inner[-1] + mass[0]
        out.extend(inner)
    return out


def triangle_wave(u, frequencies: int = 12) -> list:
    """4 |s_j - floor(s_j) - 1/2| - 1 with s_j = u 2^(j-1) + j/4 (``encodings.triangle_wave``)."""
    dr, _ = _mi()
    out = []
    for j in range(frequencies):
        s = u * (2.0 ** (j - 1)) + 0.25 * j
        out.append(4.0 * dr.abs(s - dr.floor(s) - 0.5) - 1.0)
    return out


def vertex_aux(n, roughness) -> list:
    """(θ_n/π, φ_n/(2π), 1 - exp(-sqrt(roughness))) (``encodings.vertex_aux``); roughness None: r = 1."""
    dr, mi = _mi()
    theta = dr.acos(dr.clip(n[2], -1.0, 1.0)) * (1.0 / math.pi)
    phi = dr.atan2(n[1], n[0]) * (1.0 / TWO_PI)
    phi = dr.select(phi < 0, phi + 1.0, phi)
    phi = dr.select(phi >= 1.0, 0.0, phi)
    if roughness is None:
        r_term = dr.full(mi.Float, 1.0 - math.exp(-1.0), dr.width(theta))
    else:
        r_term = 1.0 - dr.exp(-dr.sqrt(dr.maximum(roughness, 0.0)))
    return [theta, phi, r_term]


# ---- DF's equal-area square (theta orientation) --------------------------------------------------------
def dir_to_square_theta(d):
    """u = (1 - z)/2, v = atan2(y, x)/(2π) in [0, 1) (``sphere.dir_to_square_theta_torch``)."""
    dr, _ = _mi()
    u = (1.0 - dr.clip(d[2], -1.0, 1.0)) * 0.5
    v = dr.atan2(d[1], d[0]) * (1.0 / TWO_PI)
    v = dr.select(v < 0, v + 1.0, v)
    v = dr.select(v >= 1.0, 0.0, v)
    return u, v


def square_to_dir_theta(u, v):
    dr, mi = _mi()
    z = 1.0 - 2.0 * u
    r = 2.0 * dr.sqrt(dr.maximum(u * (1.0 - u), 0.0))
    s, c = dr.sincos(TWO_PI * v)
    return mi.Vector3f(r * c, r * s, z)


# ---- binned 1-D densities -------------------------------------------------------------------------------
def bin_densities(logits: list) -> list:
    """P_i = N softmax(logits)_i (``density1d.bin_densities``). Dr.Jit's LLVM kernels flush
    subnormal floats to zero, so a value below 2^-126 (a bin, or a product of two bins in a pdf) is
    0 here where torch keeps a subnormal: no sampler can reach such a bin on either path."""
    n = len(logits)
    return [p * n for p in softmax(logits)]


def softmax(values: list) -> list:
    """exp(x_i - max) / Σ_j exp(x_j - max) over a list of per-lane values."""
    dr, _ = _mi()
    m = values[0]
    for x in values[1:]:
        m = dr.maximum(m, x)
    e = [dr.exp(x - m) for x in values]
    total = e[0]
    for x in e[1:]:
        total = total + x
    inv = 1.0 / total
    return [x * inv for x in e]


def _pick(values: list, index):
    """values[index] per lane (a select chain: the lists are short)."""
    dr, _ = _mi()
    out = values[0]
    for k in range(1, len(values)):
        out = dr.select(index == k, values[k], out)
    return out


def pdf_1d(P: list, t, mode: str):
    """Density at t of the binned density P (``density1d.pdf_1d``: nearest or linear between bin
    centres with flat half bins at both ends)."""
    dr, mi = _mi()
    n = len(P)
    t = dr.clip(t, 0.0, 1.0)
    if mode == "nearest":
        return _pick(P, dr.minimum(mi.Int32(t * n), n - 1))
    s = t * n - 0.5
    i = dr.floor(s)
    w = s - i
    lo = dr.clip(mi.Int32(i), 0, n - 1)
    hi = dr.clip(mi.Int32(i) + 1, 0, n - 1)
    p_lo, p_hi = _pick(P, lo), _pick(P, hi)
    return p_lo + (p_hi - p_lo) * w


def _segments(P: list, mode: str):
    """(start a, width h, end values p_a, p_b, mass) per sampling segment, as Python lists: the N
    bins (nearest) or N + 1 segments between bin centres with half segments at the ends (linear)."""
    n = len(P)
    if mode == "nearest":
        return [(k / n, 1.0 / n, P[k], P[k], P[k] * (1.0 / n)) for k in range(n)]
    segs = []
    for j in range(n + 1):
        pa, pb = P[max(j - 1, 0)], P[min(j, n - 1)]
        a = 0.0 if j == 0 else (j - 0.5) / n
        h = 0.5 / n if j in (0, n) else 1.0 / n
        segs.append((a, h, pa, pb, (pa + pb) * (0.5 * h)))
    return segs


def sample_1d(P: list, xi, mode: str):
    """Inverse-CDF sample of the binned density P at xi (``density1d.sample_1d``: the segment by the
    cumulative masses, then the stable root of p_a x + (p_b - p_a)/(2h) x² = r). Returns (t, pdf(t))."""
    dr, mi = _mi()
    segs = _segments(P, mode)
    cum, acc = [], None
    for *_, m in segs:
        acc = m if acc is None else acc + m
        cum.append(acc)
    total = cum[-1]
    below_total = dr.reinterpret_array(mi.Float, dr.reinterpret_array(mi.UInt32, total) - 1)  # nextafter(total, 0)
    x = dr.minimum(xi * total, below_total)
    j = mi.Int32(0)
    for c in cum:
        j = j + mi.Int32(c <= x)
    j = dr.minimum(j, len(segs) - 1)
    cum_before = dr.zeros(mi.Float, dr.width(x))
    a = dr.full(mi.Float, segs[0][0], dr.width(x))
    h = dr.full(mi.Float, segs[0][1], dr.width(x))
    pa, pb, m = segs[0][2], segs[0][3], segs[0][4]
    for k in range(1, len(segs)):
        sel = j == k
        cum_before = dr.select(sel, cum[k - 1], cum_before)
        a = dr.select(sel, segs[k][0], a)
        h = dr.select(sel, segs[k][1], h)
        pa = dr.select(sel, segs[k][2], pa)
        pb = dr.select(sel, segs[k][3], pb)
        m = dr.select(sel, segs[k][4], m)
    r = dr.maximum(x - cum_before, 0.0)
    den = pa + dr.sqrt(dr.maximum(pa * pa + 2.0 * (pb - pa) * r / h, 0.0))
    frac = dr.clip(dr.select(m > 0, r / dr.maximum(m, 1e-30), 0.5), 0.0, 1.0)
    ok = den > 1e-12
    x_local = dr.select(ok, 2.0 * r / dr.select(ok, den, 1.0), frac * h)
    x_local = dr.minimum(dr.maximum(x_local, 0.0), h)
    t = dr.clip(a + x_local, 0.0, ONE_MINUS_EPS)
    return t, pdf_1d(P, t, mode)


def spherical_harmonics_deg2(d) -> list:
    """The first four of :func:`spherical_harmonics_deg4` (``encodings.spherical_harmonics_deg2``)."""
    return spherical_harmonics_deg4(d)[:4]


# ---- von Mises-Fisher mixtures (``methods/blocks/vmf.py``) -------------------------------------------------
# Lobes are lists: weights [w_k], directions [mi.Vector3f], concentrations [κ_k].
UNIFORM_KAPPA = 1e-5
PRODUCT_UNIFORM_KAPPA = 1e-3
LOG_2PI = math.log(2.0 * math.pi)
LOG_4PI = math.log(4.0 * math.pi)


def expm1(x):
    """exp(x) - 1 without cancellation near 0 (Kahan: (u - 1)·x / log u with u = exp x)."""
    dr, _ = _mi()
    u = dr.exp(x)
    return dr.select(u == 1.0, x, dr.select(u - 1.0 == -1.0, -1.0, (u - 1.0) * x / dr.log(u)))


def log1p(x):
    """log(1 + x) without cancellation near 0 (log u · x / (u - 1) with u = 1 + x)."""
    dr, _ = _mi()
    u = 1.0 + x
    return dr.select(u == 1.0, x, dr.log(u) * x / (u - 1.0))


def vmf_log_normalisation(kappa, uniform_below: float = UNIFORM_KAPPA):
    """log C(κ) = log κ − log 2π − log(−expm1(−2κ)); −log 4π below ``uniform_below``."""
    dr, _ = _mi()
    k = dr.maximum(kappa, uniform_below)
    value = dr.log(k) - LOG_2PI - dr.log(-expm1(-2.0 * k))
    return dr.select(kappa < uniform_below, -LOG_4PI, value)


def vmf_mixture_log_pdf(wo, weights: list, mu: list, kappa: list):
    """log q(ω) = logsumexp_k(log w_k + log vMF_k(ω)) (``vmf.mixture_log_pdf``)."""
    dr, _ = _mi()
    terms = []
    for w, m, k in zip(weights, mu, kappa):
        d = m - wo   # −κ|μ − ω|²/2, not κ(μ·ω − 1): float32-safe at large κ (``vmf.lobe_exponent``)
        exponent = -0.5 * k * dr.squared_norm(d)
        lobe = vmf_log_normalisation(k) + dr.select(k < UNIFORM_KAPPA, 0.0, exponent)
        terms.append(dr.log(dr.maximum(w, 1e-38)) + lobe)
    top = terms[0]
    for t in terms[1:]:
        top = dr.maximum(top, t)
    total = dr.exp(terms[0] - top)
    for t in terms[1:]:
        total = total + dr.exp(t - top)
    return top + dr.log(total)


def _frame(axis):
    """An orthonormal basis (s, t) perpendicular to the unit vector ``axis`` (Duff et al. 2017)."""
    dr, mi = _mi()
    x, y, z = axis.x, axis.y, axis.z
    sign = dr.select(z >= 0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    return mi.Vector3f(1.0 + sign * x * x * a, sign * b, -sign * x), mi.Vector3f(b, sign + y * y * a, -y)


def vmf_sample_lobe(mu, kappa, xi1, xi2):
    """A direction from vMF(μ, κ): cos θ = 1 + log1p(ξ₁ expm1(−2κ))/κ, uniform below κ = 1e-5
    (``vmf.sample_lobe``)."""
    dr, mi = _mi()
    k = dr.maximum(kappa, UNIFORM_KAPPA)
    uniform = kappa < UNIFORM_KAPPA
    cos = dr.clip(1.0 + log1p(xi1 * expm1(-2.0 * k)) / k, -1.0, 1.0)
    cos = dr.select(uniform, 1.0 - 2.0 * xi1, cos)
    sin = dr.sqrt(dr.maximum(1.0 - cos * cos, 0.0))
    s_phi, c_phi = dr.sincos(TWO_PI * xi2)
    axis = dr.select(uniform, mi.Vector3f(0.0, 0.0, 1.0), mu)
    s, t = _frame(axis)
    return (sin * c_phi) * s + (sin * s_phi) * t + cos * axis


def vmf_sample_mixture_2d(weights: list, mu: list, kappa: list, xi1, xi2):
    """ξ₁ picks the lobe and is rescaled within its interval to drive cos θ, ξ₂ the azimuth
    (``vmf.sample_mixture_2d``). Returns (wo, the mixture's pdf at wo)."""
    dr, mi = _mi()
    cdf, acc = [], None
    for w in weights:
        acc = w if acc is None else acc + w
        cdf.append(acc)
    x = xi1 * cdf[-1]
    k = mi.Int32(0)
    for c in cdf:
        k = k + mi.Int32(c <= x)
    k = dr.minimum(k, len(weights) - 1)
    lo, w_k, mu_k, kappa_k = dr.zeros(mi.Float, dr.width(x)), weights[0], mu[0], kappa[0]
    for j in range(1, len(weights)):
        sel = k == j
        lo = dr.select(sel, cdf[j - 1], lo)
        w_k = dr.select(sel, weights[j], w_k)
        mu_k = dr.select(sel, mu[j], mu_k)
        kappa_k = dr.select(sel, kappa[j], kappa_k)
    xi_lobe = dr.select(w_k > 0, (x - lo) / dr.maximum(w_k, 1e-38), 0.5)
    xi_lobe = dr.clip(xi_lobe, 0.0, 1.0 - 2.0 ** -24)
    wo = vmf_sample_lobe(mu_k, kappa_k, xi_lobe, xi2)
    return wo, dr.exp(vmf_mixture_log_pdf(wo, weights, mu, kappa))


def vmf_cosine_product(weights: list, mu: list, kappa: list, normal, wi, kappa_c: float):
    """Every lobe times vMF(n', κ_c), n' the normal face-forwarded to wi, in closed form, weights
    renormalised in log space (``vmf.cosine_product``)."""
    dr, mi = _mi()
    n = dr.select(dr.dot(normal, wi) >= 0, normal, -normal)
    log_c = lambda k: vmf_log_normalisation(k, PRODUCT_UNIFORM_KAPPA)  # noqa: E731
    log_c_b = vmf_log_normalisation(mi.Float(kappa_c), PRODUCT_UNIFORM_KAPPA)
    out_mu, out_kappa, log_w = [], [], []
    for w, m_a, k_a in zip(weights, mu, kappa):
        m = k_a * m_a + kappa_c * n
        k = dr.norm(m)
        near_antipodal = k < PRODUCT_UNIFORM_KAPPA
        m_p = dr.select(near_antipodal, m_a, m / dr.maximum(k, 1e-30))
        k = dr.select(near_antipodal, 0.0, k)
        exponent = -0.5 * (k_a * dr.squared_norm(m_p - m_a) + kappa_c * dr.squared_norm(m_p - n))
        out_mu.append(m_p)
        out_kappa.append(k)
        log_w.append(dr.log(dr.maximum(w, 1e-38)) + log_c(k_a) + log_c_b - log_c(k) + exponent)
    return softmax(log_w), out_mu, out_kappa


def vmf_mixture_from_raw(raw: list):
    """NPM's output parameterisation for inference (``vmf.mixture_from_raw``'s values): per lobe
    λ = exp(clamp(r0, −10, 15)), κ = exp(clamp(r1, −10, 15)), θ = π σ(r2), φ = 2π σ(r3)."""
    dr, mi = _mi()
    lam, mu, kappa = [], [], []
    for j in range(len(raw) // 4):
        r0, r1, r2, r3 = raw[4 * j:4 * j + 4]
        lam.append(dr.exp(dr.clip(r0, -10.0, 15.0)))
        kappa.append(dr.exp(dr.clip(r1, -10.0, 15.0)))
        theta = math.pi / (1.0 + dr.exp(-r2))
        phi = TWO_PI / (1.0 + dr.exp(-r3))
        s_t, c_t = dr.sincos(theta)
        s_p, c_p = dr.sincos(phi)
        mu.append(mi.Vector3f(s_t * c_p, s_t * s_p, c_t))
    total = lam[0]
    for x in lam[1:]:
        total = total + x
    return [x / total for x in lam], mu, kappa
