"""DF-N / DF-L numerical core (methods/df_core.py)."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy import stats

from methods import df_core as df
from methods.blocks import density1d, encodings, sphere, training

MODES = ("nearest", "linear")


def chi2_pvalue(observed, expected, min_expected=5.0):
    """Pearson χ² p-value; bins with expected < min_expected pooled into one."""
    observed, expected = np.asarray(observed, float), np.asarray(expected, float)
    keep = expected >= min_expected
    obs, exp = list(observed[keep]), list(expected[keep])
    if expected[~keep].sum() > 0:
        obs.append(observed[~keep].sum())
        exp.append(expected[~keep].sum())
    obs, exp = np.array(obs), np.array(exp)
    return stats.chisquare(obs, exp * obs.sum() / exp.sum())[1]


def logit_cases(n, gen):
    hot = lambda i: torch.zeros(n, dtype=torch.float64).index_fill_(0, torch.tensor([i]), 30.0)  # noqa: E731
    return {
        "normal1": torch.randn(n, generator=gen, dtype=torch.float64),
        "normal10": 10.0 * torch.randn(n, generator=gen, dtype=torch.float64),
        "equal": torch.zeros(n, dtype=torch.float64),
        "hot_first": hot(0), "hot_mid": hot(n // 2), "hot_last": hot(n - 1),
    }


def zero_gaps(n):
    """Bins with P = 0 (exactly) next to large bins, including at both ends."""
    z = torch.full((n,), -1e4)
    z[[1, 2, n // 2, n - 3]] = torch.tensor([4.0, 0.0, 6.0, 2.0])
    return z


# ---- mapping -----------------------------------------------------------------------------------------
def test_mapping_round_trips_and_poles():
    g = torch.Generator().manual_seed(0)
    d = torch.randn(100000, 3, generator=g)
    d = d / d.norm(dim=1, keepdim=True)
    u, v = sphere.dir_to_square_theta_torch(d)
    assert torch.all((u >= 0) & (u <= 1) & (v >= 0) & (v < 1))
    err = (sphere.square_to_dir_theta_torch(u, v) - d).abs().max(dim=1).values
    assert err[d[:, 2].abs() < 0.999].max() < 4e-6
    assert err.max() < 1e-4          # near the poles u = (1 - z)/2 itself is quantised in float32
    u0, v0 = torch.rand(100000, generator=g), torch.rand(100000, generator=g)
    u1, v1 = sphere.dir_to_square_theta_torch(sphere.square_to_dir_theta_torch(u0, v0))
    assert torch.allclose(u1, u0, atol=1e-6)
    dv = torch.remainder(v1 - v0 + 0.5, 1.0) - 0.5                      # periodic difference
    keep = (u0 > 1e-3) & (u0 < 1 - 1e-3)                                 # v is meaningless at the poles
    assert dv[keep].abs().max() < 1e-5
    assert torch.allclose(sphere.square_to_dir_theta_torch(torch.zeros(1), torch.tensor([0.3])),
                          torch.tensor([[0.0, 0.0, 1.0]]))               # u = 0 is +z
    assert torch.allclose(sphere.square_to_dir_theta_torch(torch.ones(1), torch.tensor([0.3])),
                          torch.tensor([[0.0, 0.0, -1.0]]), atol=1e-6)
    # v = atan2(y, x)/(2 pi) wrapped: the -y side maps to v > 1/2
    assert abs(sphere.dir_to_square_theta_torch(torch.tensor([[0.0, -1.0, 0.0]]))[1].item() - 0.75) < 1e-6


def test_equal_area_jacobian_is_four_pi():
    """|d wo/du x d wo/dv| = 4 pi everywhere, i.e. pdf_omega = p(u, v) / (4 pi)."""
    g = torch.Generator().manual_seed(1)
    u = torch.rand(4096, generator=g, dtype=torch.float64) * 0.98 + 0.01
    v = torch.rand(4096, generator=g, dtype=torch.float64)
    h = 1e-6
    du = (sphere.square_to_dir_theta_torch(u + h, v) - sphere.square_to_dir_theta_torch(u - h, v)) / (2 * h)
    dv = (sphere.square_to_dir_theta_torch(u, v + h) - sphere.square_to_dir_theta_torch(u, v - h)) / (2 * h)
    jac = torch.linalg.cross(du, dv).norm(dim=1)
    assert torch.allclose(jac, torch.full_like(jac, 4 * math.pi), rtol=1e-6)
    assert sphere.SQUARE_TO_SOLID_ANGLE == pytest.approx(1 / (4 * math.pi))
    # uniform square -> uniform sphere: moments
    d = sphere.square_to_dir_theta_torch(torch.rand(2 ** 18, generator=g), torch.rand(2 ** 18, generator=g))
    assert torch.allclose(d.mean(0), torch.zeros(3), atol=5e-3)
    assert torch.allclose((d * d).mean(0), torch.full((3,), 1 / 3), atol=5e-3)


# ---- 1-D densities -------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("n", [16, 32])
def test_pdf_integrates_to_one(mode, n):
    gen = torch.Generator().manual_seed(n)
    t = (torch.arange(100000, dtype=torch.float64) + 0.5) / 100000          # 1e5-point midpoint rule
    for name, z in logit_cases(n, gen).items():
        P = density1d.bin_densities(z[None])
        assert abs(P.sum().item() / n - 1) < 1e-12
        exact = density1d._segment_masses(P, mode).sum().item()
        assert abs(exact - 1) < 1e-6, (name, exact)
        P32 = density1d.bin_densities(z[None].float())
        assert abs(density1d._segment_masses(P32, mode).sum().item() - 1) < 1e-6, name
        quad = density1d.pdf_1d(P.expand(t.numel(), -1), t, mode).mean().item()
        assert abs(quad - 1) < 1e-6, (name, quad)
        assert abs(density1d.cdf_1d(P, torch.ones(1, dtype=torch.float64), mode).item() - 1) < 1e-12


def test_linear_has_flat_half_bins_and_nearest_is_piecewise_constant():
    n = 16
    P = density1d.bin_densities(torch.randn(1, n, generator=torch.Generator().manual_seed(2), dtype=torch.float64))
    lo = torch.linspace(0, 0.5 / n, 101, dtype=torch.float64)
    hi = torch.linspace(1 - 0.5 / n, 1, 101, dtype=torch.float64)
    assert torch.allclose(density1d.pdf_1d(P.expand(101, -1), lo, "linear"), P[0, 0].expand(101))
    assert torch.allclose(density1d.pdf_1d(P.expand(101, -1), hi, "linear"), P[0, -1].expand(101))
    # linear at bin centres = bin values, midway between centres = the mean of the neighbours
    c = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    assert torch.allclose(density1d.pdf_1d(P.expand(n, -1), c, "linear"), P[0])
    mid = torch.arange(1, n, dtype=torch.float64) / n
    assert torch.allclose(density1d.pdf_1d(P.expand(n - 1, -1), mid, "linear"), 0.5 * (P[0, :-1] + P[0, 1:]))
    # no wrap at the seam: the two ends are independent
    assert not torch.isclose(P[0, 0], P[0, -1])
    t = torch.rand(1000, dtype=torch.float64)
    ref = P[0, (t * n).long().clamp(max=n - 1)]
    assert torch.equal(density1d.pdf_1d(P.expand(1000, -1), t, "nearest"), ref)


# ---- sampling -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
def test_inversion_hits_the_cdf(mode):
    n = 32
    gen = torch.Generator().manual_seed(3)
    cases = {k: v.float() for k, v in logit_cases(n, gen).items()}
    cases["zero_gaps"] = zero_gaps(n)
    xi = torch.cat([torch.zeros(1), torch.tensor([1 - 2 ** -24, 1 - 2 ** -20, 0.5]),
                    torch.rand(100000 - 4, generator=gen)])
    for name, z in cases.items():
        P = density1d.bin_densities(z[None]).expand(xi.numel(), -1)
        t, pdf = density1d.sample_1d(P, xi, mode)
        assert torch.all((t >= 0) & (t <= 1 - 1e-5)), name
        assert torch.equal(pdf, density1d.pdf_1d(P, t, mode)), name
        P64 = P[:1].double()
        cdf = density1d.cdf_1d(P64.expand(xi.numel(), -1), t.double(), mode)
        cap = density1d.cdf_1d(P64, torch.tensor([1 - 1e-5], dtype=torch.float64), mode).item()
        want = torch.minimum(xi.double(), torch.tensor(cap, dtype=torch.float64))
        err = (cdf - want).abs().max().item()
        assert err < 1e-5, (name, err)
        assert torch.all(pdf[1:] > 0), name                    # never lands where the density is 0
        if name == "zero_gaps":
            assert (P[0] == 0).sum() > 20


@pytest.mark.parametrize("mode", MODES)
def test_sampling_chi2_against_segment_masses(mode):
    n, m = 16, 2 ** 20
    gen = torch.Generator().manual_seed(4)
    for z in (torch.randn(n, generator=gen), zero_gaps(n)):
        P = density1d.bin_densities(z[None])
        t, _ = density1d.sample_1d(P.expand(m, -1), torch.rand(m, generator=gen), mode)
        # segments, each split in 4 sub-intervals: tests the choice and the within-segment inversion
        mass = density1d._segment_masses(P.double(), mode)[0]
        starts = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(mass, 0)[:-1]])
        seg_edges = (torch.arange(n + 1, dtype=torch.float64) / n if mode == "nearest" else
                     torch.cat([torch.zeros(1), (torch.arange(n, dtype=torch.float64) + 0.5) / n,
                                torch.ones(1)]).double())
        edges = torch.cat([torch.lerp(seg_edges[:-1, None], seg_edges[1:, None],
                                      torch.linspace(0, 1, 5, dtype=torch.float64)[None, :-1]).reshape(-1),
                           torch.ones(1, dtype=torch.float64)])
        cdf = density1d.cdf_1d(P.double().expand(edges.numel(), -1), edges, mode)
        expected = (cdf[1:] - cdf[:-1]).numpy() * m
        observed = np.histogram(t.double().numpy(), bins=edges.numpy())[0]
        assert chi2_pvalue(observed, expected) > 1e-3
        assert observed[expected == 0].sum() == 0
        assert torch.allclose(starts[1:], torch.cumsum(mass, 0)[:-1])


def test_sampling_is_differentiable_in_P():
    z = torch.randn(8, 16, requires_grad=True)
    for mode in MODES:
        t, pdf = density1d.sample_1d(density1d.bin_densities(z), torch.rand(8), mode)
        (t.sum() + pdf.sum()).backward()
        assert z.grad is not None and torch.isfinite(z.grad).all()
        z.grad = None


# ---- joint density with a synthetic conditional -----------------------------------------------------
def synthetic_conditional(u_cond):
    """A fixed smooth function standing in for the φ-net: logits (B, 32) of u_cond."""
    j = torch.arange(32, dtype=u_cond.dtype)
    return 2.0 * torch.sin(2 * math.pi * (j / 32 + 0.7 * u_cond[:, None])) + 1.5 * torch.cos(
        6 * math.pi * u_cond[:, None] + j / 5)


def u_cond_of(u, mode):
    return u if mode == "linear" else torch.floor(16 * u).clamp(max=15) / 16


@pytest.mark.parametrize("mode", MODES)
def test_joint_density_normalised_and_sequential_sampler_chi2(mode):
    gen = torch.Generator().manual_seed(5)
    P_theta = density1d.bin_densities(1.5 * torch.randn(1, 16, generator=gen, dtype=torch.float64))
    # ∫∫ p du dv by a 1024 x 1024 midpoint rule
    k = 1024
    g = (torch.arange(k, dtype=torch.float64) + 0.5) / k
    uu, vv = torch.meshgrid(g, g, indexing="ij")
    uu, vv = uu.reshape(-1), vv.reshape(-1)
    P_phi = density1d.bin_densities(synthetic_conditional(u_cond_of(uu, mode)))
    joint = density1d.pdf_1d(P_theta.expand(uu.numel(), -1), uu, mode) * density1d.pdf_1d(P_phi, vv, mode)
    assert abs(joint.mean().item() - 1) < 1e-4
    # sequential sampling, binned in 32 x 64 cells; expected masses from the same quadrature
    m = 2 ** 20
    Pt = P_theta.float().expand(m, -1)
    u, pu = density1d.sample_1d(Pt, torch.rand(m, generator=gen), mode)
    Pp = density1d.bin_densities(synthetic_conditional(u_cond_of(u, mode)))
    v, pv = density1d.sample_1d(Pp, torch.rand(m, generator=gen), mode)
    cells = ((u * 32).long().clamp(max=31) * 64 + (v * 64).long().clamp(max=63)).numpy()
    observed = np.bincount(cells, minlength=32 * 64)
    expected = joint.reshape(32, k // 32, 64, k // 64).mean(dim=(1, 3)).reshape(-1).numpy() / (32 * 64) * m
    assert chi2_pvalue(observed, expected) > 1e-3
    # the pdf returned while sampling equals the pdf recomputed at (u, v)
    Pp2 = density1d.bin_densities(synthetic_conditional(u_cond_of(u, mode)))
    assert torch.equal(pu * pv, density1d.pdf_1d(Pt, u, mode) * density1d.pdf_1d(Pp2, v, mode))


def random_network(seed=0, scale=3.0):
    torch.manual_seed(seed)
    net = df.DFNetwork()
    with torch.no_grad():
        net.theta_grid.table.uniform_(-1, 1)
        net.phi_grid.table.uniform_(-1, 1)
        net.theta_mlp[-1].weight.mul_(scale)
        net.phi_mlp[-1].weight.mul_(scale)
    return net


def one_query(b, seed=7):
    g = torch.Generator().manual_seed(seed)
    wi = torch.randn(1, 3, generator=g)
    wi = wi / wi.norm()
    return (torch.rand(1, 3, generator=g).expand(b, -1), wi.expand(b, -1),
            torch.rand(1, 3, generator=g).expand(b, -1))


def cell_masses(net, mode, nu_cells=16, nv_cells=32, per_cell=512):
    """Exact-in-v, fine-in-u masses of the square cells of the guide at the constant query: the θ output
    and the φ features come from one network pass, the φ-net runs on a fine u grid (the triangle wave
    makes DF-L's conditional oscillate in u), and the v integral is the conditional's CDF."""
    pos, wi, aux = one_query(1)
    theta_logits, feat = net.theta_logits_and_phi_features(pos, wi, aux)
    nu = nu_cells * per_cell
    u = (torch.arange(nu, dtype=torch.float64) + 0.5) / nu
    P_theta = density1d.bin_densities(theta_logits.double()).expand(nu, -1)
    P_phi = density1d.bin_densities(net.phi_logits(feat.expand(nu, -1), net.u_condition(u.float(), mode)).double())
    edges = torch.arange(nv_cells + 1, dtype=torch.float64) / nv_cells
    cdf = density1d.cdf_1d(P_phi.repeat_interleave(nv_cells + 1, 0), edges.repeat(nu), mode).view(nu, -1)
    joint = density1d.pdf_1d(P_theta, u, mode)[:, None] * (cdf[:, 1:] - cdf[:, :-1])         # (nu, nv_cells)
    return joint.view(nu_cells, per_cell, nv_cells).mean(1) / nu_cells


@pytest.mark.parametrize("mode", MODES)
def test_network_guide_chi2_on_the_sphere(mode):
    """Directions sampled from a DFNetwork with random weights, binned on the sphere through the square
    cells, vs the guide's cell masses; the pdf attached to each sample equals the solid-angle pdf
    recomputed from the direction, P_θ(u) P_φ(v|u) / (4 pi)."""
    net = random_network()
    m = 2 ** 17
    gen = torch.Generator().manual_seed(8)
    with torch.inference_mode():
        pos, wi, aux = one_query(m)
        wo, q, u, v = df.guide_sample(net, pos, wi, aux, torch.rand(m, generator=gen),
                                      torch.rand(m, generator=gen), mode)
        assert torch.allclose(wo.norm(dim=1), torch.ones(m), atol=1e-5)
        uu, vv = sphere.dir_to_square_theta_torch(wo)
        cells = ((uu * 16).long().clamp(max=15) * 32 + (vv * 32).long().clamp(max=31)).numpy()
        observed = np.bincount(cells, minlength=512)
        expected = cell_masses(net, mode).reshape(-1).numpy()
        assert abs(expected.sum() - 1) < 1e-6
        assert expected.max() / expected.min() > 5                   # a clearly non-uniform guide
        assert chi2_pvalue(observed, expected * m) > 1e-3
        q2 = df.guide_pdf(net, pos, wi, aux, wo, mode)
        close = torch.isclose(q, q2, rtol=1e-4)
        assert close.float().mean() > 1 - 1e-4                       # DF-N: u on a bin edge may round across
        lt, feat = net.theta_logits_and_phi_features(pos[:1], wi[:1], aux[:1])
        P_phi = density1d.bin_densities(net.phi_logits(feat.expand(m, -1), net.u_condition(u, mode)))
        q3 = density1d.pdf_1d(density1d.bin_densities(lt).expand(m, -1), u, mode) * density1d.pdf_1d(P_phi, v, mode) / (4 * math.pi)
        assert torch.allclose(q, q3, rtol=1e-5)


@pytest.mark.parametrize("mode", MODES)
def test_guide_vertex_bsdf_lanes_use_the_bsdf_u(mode):
    net = random_network(1)
    b = 4096
    g = torch.Generator().manual_seed(9)
    pos, aux = torch.rand(b, 3, generator=g), torch.rand(b, 3, generator=g)
    wi = torch.randn(b, 3, generator=g)
    wi = wi / wi.norm(dim=1, keepdim=True)
    wo_b = torch.randn(b, 3, generator=g)
    wo_b = wo_b / wo_b.norm(dim=1, keepdim=True)
    wo_l = torch.randn(b, 3, generator=g)
    wo_l = wo_l / wo_l.norm(dim=1, keepdim=True)
    guided = torch.rand(b, generator=g) >= 0.3
    xi_u, xi_v = torch.rand(b, generator=g), torch.rand(b, generator=g)
    with torch.inference_mode():
        wo, q, q_l = df.guide_vertex(net, pos, wi, aux, xi_u, xi_v, guided, wo_b, mode, wo_nee=wo_l)
        assert torch.equal(wo[~guided], wo_b[~guided])
        ref = df.guide_pdf(net, pos, wi, aux, wo, mode)
        assert torch.allclose(q[~guided], ref[~guided], rtol=1e-5)
        w2, q2, _, _ = df.guide_sample(net, pos, wi, aux, xi_u, xi_v, mode)
        assert torch.allclose(wo[guided], w2[guided], atol=1e-6)
        assert torch.allclose(q[guided], q2[guided], rtol=1e-5)
        assert torch.allclose(q_l, df.guide_pdf(net, pos, wi, aux, wo_l, mode), rtol=1e-5)


# ---- encodings -----------------------------------------------------------------------------------
def test_dense_grid_geometry():
    g = encodings.DenseGrid()
    assert g.resolutions == [8, 12, 16, 23, 32, 44, 62, 87]
    assert g.n_entries == 1_033_288
    assert all(s % 8 == 0 and s >= r ** 3 for s, r in zip(g.level_sizes, g.resolutions))
    assert g.table.shape == (1_033_288, 4) and g.n_output_dims == 32
    assert g.table.abs().max() <= 1e-4 and g.table.abs().max() > 0


def naive_grid(grid, x, wrap=True):
    """Per-point, per-level, per-corner reference of the tiny-cuda-nn dense grid (with the modulo; or
    with corner coordinates clamped to res - 1, the labelled alternative)."""
    out = torch.zeros(x.shape[0], grid.levels, grid.features, dtype=torch.float64)
    for b in range(x.shape[0]):
        for lvl in range(grid.levels):
            s, res, size = grid.scales[lvl], grid.resolutions[lvl], grid.level_sizes[lvl]
            c = [float(x[b, a]) * s + 0.5 for a in range(3)]
            i = [math.floor(ca) for ca in c]
            t = [ca - ia for ca, ia in zip(c, i)]
            w = [tt * tt * (3 - 2 * tt) for tt in t]
            for d in itertools.product((0, 1), repeat=3):
                weight = math.prod(w[a] if d[a] else 1 - w[a] for a in range(3))
                if wrap:
                    idx = ((i[0] + d[0]) + (i[1] + d[1]) * res + (i[2] + d[2]) * res * res) % size
                else:
                    ci = [min(i[a] + d[a], res - 1) for a in range(3)]
                    idx = ci[0] + ci[1] * res + ci[2] * res * res
                out[b, lvl] += weight * grid.table[grid.level_offsets[lvl] + idx].double()
    return out.reshape(x.shape[0], -1)


def test_dense_grid_matches_naive_reference_including_wrap():
    torch.manual_seed(0)
    grid = encodings.DenseGrid()
    with torch.no_grad():
        grid.table.uniform_(-1, 1)
    x = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.3, 0.999], [0.5, 0.5, 0.5],
                      [(3 - 0.5) / 7, (5 - 0.5) / 7, 0.2]] + torch.rand(5, 3).tolist())
    out = grid(x).double()
    assert torch.allclose(out, naive_grid(grid, x), atol=1e-5)
    clamped = encodings.DenseGrid(wrap=False)
    with torch.no_grad():
        clamped.table.copy_(grid.table)
    assert torch.allclose(clamped(x).double(), naive_grid(clamped, x, wrap=False), atol=1e-5)
    assert not torch.allclose(clamped(x[1:2]), grid(x[1:2]))          # x = 1 differs on the wrapping levels
    # level 0 at x = 1: c = 7.5, the top corner (8, 8, 8) -> 8 + 8*8 + 8*64 = 584 wraps to 72
    idx, w = grid.lookup(torch.ones(1, 3))
    assert 72 in idx[0, 0].tolist() and idx[0, 0].max().item() == 511
    assert idx[0, 2].max().item() < grid.level_offsets[3]            # level 2 wraps inside its own block
    # a lookup exactly on a vertex of level 0 returns that entry (weight 1 on one corner)
    xv = torch.tensor([[2.5 / 7, 4.5 / 7, 0.5 / 7]])                   # c = (3, 5, 1)
    idx, w = grid.lookup(xv)
    assert torch.isclose(w[0, 0].max(), torch.tensor(1.0), atol=1e-5)
    assert idx[0, 0, torch.argmax(w[0, 0])].item() == 3 + 5 * 8 + 1 * 64


def test_dense_grid_gradient_goes_into_the_table():
    torch.manual_seed(1)
    grid = encodings.DenseGrid(levels=3)
    x = torch.rand(64, 3)
    gout = torch.randn(64, grid.n_output_dims)
    (grid(x) * gout).sum().backward()
    fast = grid.table.grad.clone()
    # reference: autograd through a plain gather and a weighted sum
    idx, w = grid.lookup(x)
    table = grid.table.detach().clone().requires_grad_(True)
    ref = (table[idx.long()] * w[..., None]).sum(2).reshape(64, -1)
    (ref * gout).sum().backward()
    assert torch.allclose(fast, table.grad, atol=1e-6)
    touched = (fast != 0).any(1)
    assert 0 < touched.sum() <= 64 * 3 * 8


def test_triangle_wave_values():
    u = torch.tensor([0.0, 0.5, 0.3])
    f = encodings.triangle_wave(u, 12)
    assert f.shape == (3, 12)
    # u = 0: s_j = j/4 -> 1, 0, -1, 0, 1, ...
    assert torch.allclose(f[0, :5], torch.tensor([1.0, 0.0, -1.0, 0.0, 1.0]))
    # u = 0.5: s_0 = 0.25 -> 0; s_1 = 0.75 -> 0; s_2 = 1.5 -> -1; s_3 = 2.75 -> 0; s_4 = 5 -> 1
    assert torch.allclose(f[1, :5], torch.tensor([0.0, 0.0, -1.0, 0.0, 1.0]), atol=1e-6)
    # u = 0.3: s_0 = 0.15 -> 4*0.35 - 1 = 0.4; s_1 = 0.55 -> -0.8; s_2 = 1.1 -> 0.6
    assert torch.allclose(f[2, :3], torch.tensor([0.4, -0.8, 0.6]), atol=1e-5)


def test_one_blob_values_and_sum():
    # t = 0.5: the kernel covers bins 1 and 2 exactly; t = 0.125: K(0.5) = 0.896484375 by hand,
    # 0.103515625 leaks into bin 1 and, wrapped, into bin 3
    x = torch.tensor([[0.5, 0.125, 0.0]])
    ob = encodings.one_blob(x, 4).reshape(3, 4)
    assert torch.allclose(ob[0], torch.tensor([0.0, 0.5, 0.5, 0.0]), atol=1e-7)
    assert torch.allclose(ob[1], torch.tensor([0.79296875, 0.103515625, 0.0, 0.103515625]), atol=1e-6)
    assert torch.allclose(ob[2], torch.tensor([0.5, 0.0, 0.0, 0.5]), atol=1e-7)    # t = 0 wraps half
    r = torch.cat([torch.rand(1000, 6), torch.tensor([[0.0, 1.0, 0.25, 0.75, 1e-7, 1 - 1e-7]])])
    ob = encodings.one_blob(r, 4)
    assert ob.shape == (1001, 24)
    assert torch.allclose(ob.reshape(-1, 6, 4).sum(-1), torch.ones(1001, 6), atol=1e-6)
    assert ob.min() >= 0
    # the folded evaluation equals the three explicit kernel copies
    edges = torch.arange(5) / 4

    def K(z):
        z = z.clamp(-1, 1)
        return 15 / 16 * z * (1 - 2 / 3 * z * z + z ** 4 / 5) + 0.5
    cdf = sum(K((edges - (r[..., None] + k)) * 4) for k in (-1.0, 0.0, 1.0))
    assert torch.allclose(ob, (cdf[..., 1:] - cdf[..., :-1]).reshape(1001, 24), atol=1e-6)


def test_spherical_harmonics_band0_signs_and_orthonormality():
    g = torch.Generator().manual_seed(10)
    d = torch.randn(2 ** 19, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    sh = encodings.spherical_harmonics_deg4(d)
    assert sh.shape == (2 ** 19, 16)
    assert torch.allclose(sh[:, 0], torch.full_like(sh[:, 0], 0.5 / math.sqrt(math.pi)))
    gram = 4 * math.pi * sh.T @ sh / d.shape[0]
    assert (gram - torch.eye(16, dtype=torch.float64)).abs().max() < 0.03
    c1 = math.sqrt(3) / (2 * math.sqrt(math.pi))
    e = encodings.spherical_harmonics_deg4(torch.eye(3, dtype=torch.float64))
    assert torch.allclose(e[:, 1:4], torch.tensor([[0, 0, -c1], [-c1, 0, 0], [0, c1, 0]], dtype=torch.float64))
    assert e[2, 6] == pytest.approx(math.sqrt(5) / (2 * math.sqrt(math.pi)))     # (3z^2 - 1) at +z
    assert e[2, 12] == pytest.approx(2 * math.sqrt(7) / (4 * math.sqrt(math.pi)))


def test_frequency_encoding_values():
    f = encodings.frequency_encoding(torch.tensor([[0.25, 0.0, 1.0]]), 12)
    assert f.shape == (1, 72)
    f = f.reshape(3, 12, 2)
    assert torch.allclose(f[0, 0], torch.tensor([math.sin(math.pi / 4), math.cos(math.pi / 4)]))
    assert torch.allclose(f[0, 1], torch.tensor([1.0, 0.0]), atol=1e-6)
    assert torch.allclose(f[1], torch.tensor([0.0, 1.0]).expand(12, 2))


def test_network_input_widths_and_padding():
    torch.manual_seed(18)
    net = df.DFNetwork()
    b = 5
    pos, wi, aux = one_query(b)
    ti = net.theta_input(pos, wi, aux)
    feat = net.phi_features(pos, wi, aux)
    pi = net.phi_input(feat, torch.rand(b))
    assert ti.shape == (b, 64) and feat.shape == (b, 60) and pi.shape == (b, 80)
    assert torch.all(ti[:, 60:] == 1) and torch.all(pi[:, 72:] == 1)
    assert not torch.all(ti[:, 59] == 1)
    assert [m.in_features for m in net.theta_mlp if isinstance(m, torch.nn.Linear)] == [64, 64, 64, 64]
    assert [m.out_features for m in net.phi_mlp if isinstance(m, torch.nn.Linear)] == [64, 64, 64, 32]
    assert all(m.bias is None for m in net.modules() if isinstance(m, torch.nn.Linear))
    th_in, ph_feat = net.encode(pos, wi, aux)
    assert torch.equal(th_in, ti) and torch.equal(ph_feat, feat)
    assert torch.allclose(net.theta_logits(pos, wi, aux), net.theta_mlp(ti), atol=1e-6)
    u_c = torch.rand(b)
    assert torch.allclose(net.phi_logits(feat, u_c), net.phi_mlp(net.phi_input(feat, u_c)), atol=1e-6)
    lt, f2 = net.theta_logits_and_phi_features(pos, wi, aux)
    assert torch.allclose(lt, net.theta_mlp(ti), atol=1e-6) and torch.equal(f2, feat)
    assert net.theta_logits(pos, wi, aux).shape == (b, 16)
    assert net.phi_logits(feat, torch.rand(b)).shape == (b, 32)
    u = torch.tensor([0.0, 0.03, 0.0625, 0.99, 1 - 1e-5])
    assert torch.equal(net.u_condition(u, "linear"), u)
    assert torch.allclose(net.u_condition(u, "nearest"), torch.tensor([0.0, 0.0, 0.0625, 0.9375, 0.9375]))
    nrc = df.RadianceCache()
    enc = nrc.encode(pos, wi, aux, torch.rand(b, 3), torch.rand(b, 3))
    assert enc.shape == (b, 112) and torch.all(enc[:, 102:] == 1)
    lin = [m for m in nrc.modules() if isinstance(m, torch.nn.Linear)]
    assert [m.in_features for m in lin] == [112, 64, 64, 64, 64, 64] and lin[-1].out_features == 3
    w = lin[0].weight
    assert w.abs().max() <= math.sqrt(6 / (112 + 64)) and w.abs().max() > 0.8 * math.sqrt(6 / (112 + 64))


# ---- loss --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
def test_loss_gradient_matches_finite_differences(mode):
    g = torch.Generator().manual_seed(11)
    b = 6
    zt = torch.randn(b, 16, generator=g, dtype=torch.float64, requires_grad=True)
    zp = torch.randn(b, 32, generator=g, dtype=torch.float64, requires_grad=True)
    u = torch.cat([torch.tensor([0.01, 0.999]), torch.rand(b - 2, generator=g)]).double()  # incl. half bins
    v = torch.rand(b, generator=g, dtype=torch.float64)
    F = torch.rand(b, generator=g, dtype=torch.float64)
    p = torch.rand(b, generator=g, dtype=torch.float64) + 0.1

    def loss(zt, zp):
        return df.df_loss(density1d.pdf_1d(density1d.bin_densities(zt), u, mode), density1d.pdf_1d(density1d.bin_densities(zp), v, mode), F, p)

    def losses(zt, zp):
        """The loss of K perturbed copies at once: zt (K, b, 16), zp (K, b, 32) -> (K,)."""
        k = zt.shape[0]
        qt = density1d.pdf_1d(density1d.bin_densities(zt.reshape(-1, 16)), u.repeat(k), mode).view(k, b)
        qp = density1d.pdf_1d(density1d.bin_densities(zp.reshape(-1, 32)), v.repeat(k), mode).view(k, b)
        return torch.mean(-(F / (p + 1e-5)) * torch.log(qt * qp + 1e-5), dim=1)
    loss(zt, zp).backward()
    h = 1e-6
    for z, other, first in ((zt, zp, True), (zp, zt, False)):
        n = z.numel()
        step = (torch.eye(n, dtype=torch.float64) * h).view(n, *z.shape)
        zs = torch.cat([z.detach() + step, z.detach() - step])
        os = other.detach().expand(2 * n, *other.shape)
        val = losses(zs, os) if first else losses(os, zs)
        fd = ((val[:n] - val[n:]) / (2 * h)).view(z.shape)
        assert torch.allclose(z.grad, fd, rtol=1e-5, atol=1e-8), (z.grad - fd).abs().max()
        assert z.grad.abs().max() > 1e-3
    assert torch.autograd.gradcheck(loss, (zt.detach().requires_grad_(), zp.detach().requires_grad_()),
                                    eps=1e-6, atol=1e-7, fast_mode=True)
    # the density passes gradient to one bin (nearest) or two neighbouring bins (linear, edge bin only in
    # the flat half bins)
    P = density1d.bin_densities(zt.detach()).requires_grad_(True)
    density1d.pdf_1d(P, u, mode).sum().backward()
    nz = (P.grad != 0).sum(1)
    assert nz[0] == 1 and nz[1] == 1
    assert torch.all(nz[2:] == (1 if mode == "nearest" else 2))
    expected = torch.mean(-(F / (p + 1e-5)) * torch.log(density1d.pdf_1d(density1d.bin_densities(zt), u, mode)
                                                          * density1d.pdf_1d(density1d.bin_densities(zp), v, mode) + 1e-5))
    assert torch.allclose(loss(zt, zp), expected)


def product_lobe(wo):
    """A fixed target over directions: a sharp lobe times a broad cosine lobe (clamped)."""
    mu1 = torch.tensor([0.3, -0.5, 0.81])
    mu1 = mu1 / mu1.norm()
    mu2 = torch.tensor([0.0, 0.6, 0.8])
    return torch.exp(12.0 * (wo @ mu1 - 1.0)) * (wo @ mu2).clamp(min=0.05)


@pytest.mark.parametrize("mode", MODES)
def test_training_on_a_fixed_target_lowers_the_kl(mode):
    """Constant network inputs, uniform samples, F = a fixed product lobe: the KL between the normalised
    target and the EMA guide over 32 x 64 square cells falls."""
    torch.manual_seed(12)
    g = torch.Generator().manual_seed(12)
    tr = df.DFTrainer(mode)
    nu, nv, sub = 32, 64, 4
    su = (torch.arange(nu * sub) + 0.5) / (nu * sub)
    sv = (torch.arange(nv * sub) + 0.5) / (nv * sub)
    su, sv = [a.reshape(-1) for a in torch.meshgrid(su, sv, indexing="ij")]
    f = product_lobe(sphere.square_to_dir_theta_torch(su, sv)).double().view(nu, sub, nv, sub).mean((1, 3))
    f = f / f.sum()

    def kl():
        with torch.inference_mode():
            q = cell_masses(tr.guide, mode, nu, nv, per_cell=16)
        return float((f * torch.log(f / q)).sum())
    b = 2048
    pos, wi, aux = one_query(b)
    kls = [kl()]
    for step in range(40):
        u, v = torch.rand(b, generator=g), torch.rand(b, generator=g)
        batch = dict(pos=pos, wi=wi, aux=aux, u=u, v=v, u_cond=tr.net.u_condition(u, mode),
                     F=product_lobe(sphere.square_to_dir_theta_torch(u, v)), p=torch.full((b,), sphere.SQUARE_TO_SOLID_ANGLE))
        r = tr.step(batch)
        assert not r["skipped"] and math.isfinite(r["loss"])
        if step % 5 == 4:
            kls.append(kl())
    assert kls[0] == pytest.approx(float((f * torch.log(f * nu * nv)).sum()), rel=1e-4)   # uniform start
    assert kls[-1] < 0.35 * kls[0], kls
    assert np.mean(kls[-3:]) < np.mean(kls[1:4]), kls             # decreasing on average
    assert tr.steps == 40 and tr.ema.steps == 40


def test_nrc_loss_uses_detached_prediction_luminance():
    g = torch.Generator().manual_seed(13)
    pred = torch.rand(7, 3, generator=g, dtype=torch.float64, requires_grad=True)
    target = torch.rand(7, 3, generator=g, dtype=torch.float64)
    loss = df.nrc_loss(pred, target)
    loss.backward()
    lum = 0.299 * pred[:, 0] + 0.587 * pred[:, 1] + 0.114 * pred[:, 2]
    den = (lum.detach() ** 2 + 0.01)[:, None]
    assert torch.allclose(loss, ((pred - target) ** 2 / den).mean())
    assert torch.allclose(pred.grad, 2 * (pred - target).detach() / den / 21)


def test_nrc_trainer_fits_a_fixed_target():
    torch.manual_seed(14)
    g = torch.Generator().manual_seed(14)
    tr = df.NRCTrainer()
    b = 2048
    x = dict(pos=torch.rand(b, 3, generator=g), aux=torch.rand(b, 3, generator=g),
             albedo_d=torch.rand(b, 3, generator=g), albedo_s=torch.rand(b, 3, generator=g))
    wi = torch.randn(b, 3, generator=g)
    x["wi"] = wi / wi.norm(dim=1, keepdim=True)
    target = (x["albedo_d"] * (1 + x["pos"][:, :1])).detach()
    assert torch.equal(tr.query(x), torch.zeros(b, 3))            # zero-started EMA
    losses = [tr.step(x, target)["loss"] for _ in range(40)]
    assert np.mean(losses[-5:]) < 0.2 * np.mean(losses[:5])
    assert tr.optimizer.param_groups[0]["l2"] == 1e-6 and tr.optimizer.param_groups[0]["eps"] == 1e-8


# ---- optimizer and EMA -------------------------------------------------------------------------------
def adam_reference(w, g, m, v, t, lr, b1, b2, eps, l2=0.0):
    g = g + l2 * w
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    lr_t = lr * math.sqrt(1 - b2 ** t) / (1 - b1 ** t)
    return w - lr_t * m / (np.sqrt(v) + eps), m, v


@pytest.mark.parametrize("rows", [40, 6])       # sparse (index) path and dense masked path
def test_masked_adam_skips_zero_gradient_rows(rows):
    torch.manual_seed(15)
    table = torch.nn.Parameter(torch.randn(rows, 4, dtype=torch.float64))
    mat = torch.nn.Parameter(torch.randn(3, 3, dtype=torch.float64))
    lr, b1, b2, eps, l2 = 3e-2, 0.9, 0.99, 1e-15, 1e-3
    opt = training.MaskedAdam([{"params": [mat], "l2": l2}, {"params": [table], "l2": 0.0, "masked": True}],
                        lr=lr, betas=(b1, b2), eps=eps)
    touched = [[0, 2, 3], [2, 5, 4]]
    ref_w, ref_m, ref_v = table.detach().numpy().copy(), np.zeros((rows, 4)), np.zeros((rows, 4))
    ref_t = np.zeros(rows, int)
    mw, mm, mv = mat.detach().numpy().copy(), np.zeros((3, 3)), np.zeros((3, 3))
    for step, rows_now in enumerate(touched, start=1):
        g = torch.zeros(rows, 4, dtype=torch.float64)
        g[rows_now] = torch.randn(len(rows_now), 4, dtype=torch.float64)
        g[rows_now[0], 1] = 0.0                                 # a zero feature in a touched row still updates
        table.grad = g
        gm = torch.randn(3, 3, dtype=torch.float64)
        mat.grad = gm
        assert opt.step() is True
        for r in rows_now:
            ref_t[r] += 1
            ref_w[r], ref_m[r], ref_v[r] = adam_reference(ref_w[r], g[r].numpy(), ref_m[r], ref_v[r], ref_t[r],
                                                          lr, b1, b2, eps)
        mw, mm, mv = adam_reference(mw, gm.numpy(), mm, mv, step, lr, b1, b2, eps, l2)
    st = opt.state[table]
    assert np.allclose(table.detach().numpy(), ref_w, rtol=1e-12, atol=1e-14)
    assert np.allclose(st["exp_avg"].numpy(), ref_m) and np.allclose(st["exp_avg_sq"].numpy(), ref_v)
    assert st["step"].tolist() == ref_t.tolist()
    untouched = [r for r in range(rows) if r not in {0, 2, 3, 4, 5}]
    assert torch.equal(table.detach()[untouched], torch.from_numpy(ref_w[untouched]))  # bit-identical
    assert torch.all(st["exp_avg"][untouched] == 0) and torch.all(st["step"][untouched] == 0)
    assert np.allclose(mat.detach().numpy(), mw, rtol=1e-12)
    assert opt.state[mat]["step"] == 2


def test_masked_adam_on_a_dense_grid_touches_only_looked_up_entries():
    torch.manual_seed(16)
    grid = encodings.DenseGrid()
    before = grid.table.detach().clone()
    opt = training.MaskedAdam([{"params": [grid.table], "masked": True}], lr=1e-2)
    x = torch.rand(32, 3)
    grid(x).pow(2).sum().backward()
    touched = (grid.table.grad != 0).any(1)
    opt.step()
    changed = (grid.table.detach() != before).any(1)
    assert torch.equal(changed, touched) and 0 < touched.sum() <= 32 * 64
    assert int(opt.state[grid.table]["step"].sum()) == int(touched.sum())


def _grid_pair(seed, levels=3):
    """Two equal grids, one with dense and one with row-sparse gradients."""
    torch.manual_seed(seed)
    dense = encodings.DenseGrid(levels=levels).double()
    rows = encodings.DenseGrid(levels=levels, row_sparse_grad=True).double()
    rows.table.data.copy_(dense.table.data)
    return dense, rows


def test_row_sparse_grid_gradient_equals_the_dense_one_and_accumulates():
    dense, rows = _grid_pair(21)
    xs = [torch.rand(50, 3, dtype=torch.float64) for _ in range(2)]
    gouts = [torch.randn(50, dense.n_output_dims, dtype=torch.float64) for _ in range(2)]
    gouts[0][:, :4] = 0.0                      # level 0 gets no gradient from the first batch
    for x, gout in zip(xs, gouts):             # two backward passes accumulate, as dense grads do
        (dense(x) * gout).sum().backward()
        (rows(x) * gout).sum().backward()
    assert rows.table.grad is None
    r, values = training.row_gradient(rows.table)
    expected = dense.table.grad.ne(0).any(1).nonzero().squeeze(1)
    assert torch.equal(r, expected)                                   # every touched row once, ascending
    assert torch.allclose(values, dense.table.grad[expected], rtol=1e-12, atol=1e-15)
    training.zero_grad(rows.parameters())
    assert training.row_gradient(rows.table) is None
    # a batch with more corners than ROW_SPARSE_UP_TO x the table's rows gets the dense gradient
    big = torch.rand(int(encodings.ROW_SPARSE_UP_TO * rows.n_entries / (8 * rows.levels)) + 8, 3, dtype=torch.float64)
    rows(big).sum().backward()
    assert training.row_gradient(rows.table) is None and rows.table.grad is not None


@pytest.mark.parametrize("points", [6, 400])    # few rows (sparse update) and many (dense masked update)
def test_masked_adam_on_row_sparse_gradients_matches_the_dense_path(points):
    dense, rows = _grid_pair(22, levels=2)
    opts = [training.MaskedAdam([{"params": [g.table], "masked": True}], lr=3e-2) for g in (dense, rows)]
    for step in range(3):
        x = torch.rand(points, 3, dtype=torch.float64)
        for g, opt in zip((dense, rows), opts):
            training.zero_grad(g.parameters())
            g(x).pow(2).sum().backward()
            assert opt.step() is True
    sd, sr = opts[0].state[dense.table], opts[1].state[rows.table]
    assert torch.equal(sd["step"], sr["step"]) and int(sr["step"].sum()) > 0
    for key in ("exp_avg", "exp_avg_sq"):
        assert torch.allclose(sd[key], sr[key], rtol=1e-10, atol=1e-18)
    assert torch.allclose(dense.table, rows.table, rtol=1e-10, atol=1e-12)
    untouched = sr["step"] == 0
    assert torch.equal(rows.table.detach()[untouched], dense.table.detach()[untouched])


def test_a_non_finite_row_gradient_skips_the_step():
    _, rows = _grid_pair(23)
    opt = training.MaskedAdam([{"params": [rows.table], "masked": True}])
    before = rows.table.detach().clone()
    gout = torch.ones(8, rows.n_output_dims, dtype=torch.float64)
    gout[3, 5] = float("nan")
    (rows(torch.rand(8, 3, dtype=torch.float64)) * gout).sum().backward()
    assert opt.step() is False and opt.skipped_nonfinite == 1
    assert torch.equal(rows.table.detach(), before)


def test_masked_adam_skips_non_finite_steps():
    p = torch.nn.Parameter(torch.ones(4, 2))
    q = torch.nn.Parameter(torch.ones(3))
    opt = training.MaskedAdam([{"params": [p], "masked": True}, {"params": [q], "l2": 1e-6}])
    p.grad = torch.ones(4, 2)
    q.grad = torch.tensor([1.0, float("nan"), 0.0])
    assert opt.step() is False
    assert opt.skipped_nonfinite == 1 and not opt.state
    assert torch.equal(p.detach(), torch.ones(4, 2)) and torch.equal(q.detach(), torch.ones(3))
    q.grad = torch.tensor([1.0, float("inf"), 0.0])
    assert opt.step() is False and opt.skipped_nonfinite == 2
    q.grad = torch.ones(3)
    assert opt.step() is True and opt.skipped_nonfinite == 2


def test_trainer_skips_non_finite_batches():
    torch.manual_seed(17)
    tr = df.DFTrainer("linear")
    b = 256
    pos, wi, aux = one_query(b)
    u, v = torch.rand(b), torch.rand(b)
    F = torch.rand(b)
    F[3] = float("nan")
    before = [p.detach().clone() for p in tr.net.parameters()]
    r = tr.step(dict(pos=pos, wi=wi, aux=aux, u=u, v=v, u_cond=u, F=F, p=torch.ones(b)))
    assert r["skipped"] is True and tr.skipped_nonfinite == 1 and tr.ema.steps == 0
    assert all(torch.equal(a, p) for a, p in zip(before, tr.net.parameters()))
    F[3] = 0.0                                                   # F = 0 samples are kept
    r = tr.step(dict(pos=pos, wi=wi, aux=aux, u=u, v=v, u_cond=u, F=F, p=torch.ones(b)))
    assert r["skipped"] is False and tr.steps == 1


def test_ema_bias_corrected_from_zero():
    lin = torch.nn.Linear(3, 2, bias=False)
    ema = training.EMA(lin, 0.95)
    assert torch.all(ema.module.weight == 0)
    w1 = lin.weight.detach().clone()
    ema.update(lin)
    assert torch.allclose(ema.module.weight, w1, rtol=0, atol=1e-7)          # e_1 = w_1
    with torch.no_grad():
        lin.weight.mul_(-2.0).add_(0.5)
    w2 = lin.weight.detach().clone()
    ema.update(lin)
    g = 0.95
    e2 = (g * (1 - g) * w1 + (1 - g) * w2) / (1 - g ** 2)
    assert torch.allclose(ema.module.weight, e2, atol=1e-7)
    assert torch.allclose(e2, (g * w1 + w2) / (1 + g))
    with torch.no_grad():
        lin.weight.add_(1.0)
    w3 = lin.weight.detach().clone()
    ema.update(lin)
    e3 = (g * (1 - g ** 2) * e2 + (1 - g) * w3) / (1 - g ** 3)
    assert torch.allclose(ema.module.weight, e3, atol=1e-7)
    assert not ema.module.weight.requires_grad


def test_fresh_df_guide_is_uniform():
    tr = df.DFTrainer("nearest")
    pos, wi, aux = one_query(16)
    with torch.inference_mode():
        lt, feat = tr.guide.theta_logits_and_phi_features(pos, wi, aux)
        assert torch.equal(density1d.bin_densities(lt), torch.ones(16, 16))
        assert torch.equal(density1d.bin_densities(tr.guide.phi_logits(feat, torch.rand(16))), torch.ones(16, 32))
        wo = sphere.square_to_dir_theta_torch(torch.rand(16), torch.rand(16))
        assert torch.allclose(df.guide_pdf(tr.guide, pos, wi, aux, wo, "nearest"),
                              torch.full((16,), sphere.SQUARE_TO_SOLID_ANGLE))
    assert tr.optimizers[0].param_groups[0]["l2"] == 1e-6 and tr.optimizers[0].param_groups[1]["l2"] == 0.0
    assert tr.optimizers[0].param_groups[1]["masked"] and not tr.optimizers[0].param_groups[0]["masked"]
    assert tr.optimizers[1].param_groups[1]["params"][0] is tr.net.phi_grid.table
    assert tr.optimizers[0].defaults["lr"] == 3e-2 and tr.optimizers[0].defaults["eps"] == 1e-15
    assert tr.ema.decay == 0.95


def test_time_ops_smoke():
    rows = df.time_ops(batch_sizes=(256,), repeats=1)
    assert len(rows) == 1 and rows[0]["batch"] == 256
    assert all(rows[0][k] > 0 for k in ("df_infer_ms", "df_train_ms", "nrc_infer_ms", "nrc_train_ms",
                                        "df_forward_ms", "nrc_forward_ms"))


def test_unknown_mode_is_rejected():
    with pytest.raises(ValueError, match="mode"):
        density1d.pdf_1d(torch.ones(1, 4), torch.zeros(1), "cubic")
    with pytest.raises(ValueError, match="mode"):
        df.DFTrainer("bilinear")
