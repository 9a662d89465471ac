"""The Dr.Jit twins of the torch blocks (methods/blocks/jit_nn.py) against the torch originals, and
DF's in-kernel render path against its host torch path: the same encodings, MLP outputs, 1-D
densities and samples (float round-off), and the same image for the same seed."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from harness.render import loading  # noqa: E402
from harness.render.backend import init  # noqa: E402
from harness.render.tracer import Tracer, TracerConfig  # noqa: E402
import methods  # noqa: E402
from methods.blocks import density1d, encodings, jit_nn, mlp  # noqa: E402

mi = init()
import drjit as dr  # noqa: E402


def F(a):
    return mi.Float(np.ascontiguousarray(a, np.float32))


def cols(values) -> np.ndarray:
    """A list of mi.Float (one per feature) -> (B, C) NumPy."""
    return np.stack([np.array(v) for v in values], axis=1)


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(11)


@pytest.mark.parametrize("wrap", [True, False])
def test_dense_grid_matches_torch(rng, wrap):
    grid = encodings.DenseGrid(levels=5, features=4, base_resolution=4, per_level_scale=1.6, wrap=wrap)
    with torch.no_grad():
        grid.table.normal_()
    x = rng.random((4000, 3)).astype(np.float32)
    x[:10] = [0.0, 1.0, 0.5]            # faces and corners of the box, where the corner rows wrap
    x[10:20] = 1.0
    ours = jit_nn.JitDenseGrid(grid)
    got = cols(ours.interpolate(jit_nn.JitDenseGrid.table(grid), ours.lookup([F(x[:, k]) for k in range(3)])))
    with torch.no_grad():
        want = grid(torch.as_tensor(x)).numpy()
    assert np.allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("features", [4, 3, 2])
def test_interleaved_grids_give_each_grid_its_own_features(rng, features):
    """Tables of one geometry interleaved row by row (one packet gather per corner where the row is
    2, 4, 8 or 16 floats) give every grid what interpolating it alone gives, bit for bit."""
    grids = [encodings.DenseGrid(levels=3, features=features, base_resolution=4) for _ in range(2)]
    with torch.no_grad():
        for g in grids:
            g.table.normal_()
    x = rng.random((3000, 3)).astype(np.float32)
    ours = jit_nn.JitDenseGrid(grids[0])
    rows = ours.lookup([F(x[:, k]) for k in range(3)])
    both = ours.interpolate_many(jit_nn.JitDenseGrid.table(*grids), rows, 2)
    for g, got in zip(grids, both):
        alone = cols(ours.interpolate(jit_nn.JitDenseGrid.table(g), rows))
        assert np.array_equal(cols(got), alone)
        with torch.no_grad():
            assert np.allclose(alone, g(torch.as_tensor(x)).numpy(), rtol=1e-5, atol=1e-5)


def test_encodings_match_torch(rng):
    d = rng.normal(size=(3000, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    t = rng.random((3000, 3)).astype(np.float32)
    t[:3] = [0.0, 1.0, 0.999999]
    u = rng.random(3000).astype(np.float32)
    rough = rng.random(3000).astype(np.float32)
    D = [F(d[:, k]) for k in range(3)]
    T = torch.as_tensor
    assert np.allclose(cols(jit_nn.spherical_harmonics_deg4(D)), encodings.spherical_harmonics_deg4(T(d)).numpy(), atol=1e-6)
    assert np.allclose(cols(jit_nn.one_blob([F(t[:, k]) for k in range(3)], 4)), encodings.one_blob(T(t), 4).numpy(),
                       atol=1e-6)
    assert np.allclose(cols(jit_nn.triangle_wave(F(u), 12)), encodings.triangle_wave(T(u), 12).numpy(), atol=2e-4)
    assert np.allclose(cols(jit_nn.vertex_aux(D, F(rough))), encodings.vertex_aux(T(d), T(rough)).numpy(), atol=1e-6)
    assert np.allclose(cols(jit_nn.vertex_aux(D, None)), encodings.vertex_aux(T(d), None).numpy(), atol=1e-6)


def test_mlp_matches_torch(rng):
    net = mlp.mlp(48, 64, 3, 16)
    x = rng.random((2000, 48)).astype(np.float32)
    got = cols(jit_nn.JitMLP(net)([F(x[:, k]) for k in range(48)]))
    with torch.no_grad():
        want = net(torch.as_tensor(x)).numpy()
    assert np.allclose(got, want, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="expects 48 inputs"):
        jit_nn.JitMLP(net)([F(x[:, 0])])


@pytest.mark.parametrize("mode", ["nearest", "linear"])
def test_binned_density_pdf_and_sampler_match_torch(rng, mode):
    logits = (rng.normal(size=(5000, 16)) * 3).astype(np.float32)
    logits[:50, 3:] = -60.0            # near-empty bins: zero-mass segments through rounding
    xi = rng.random(5000).astype(np.float32)
    xi[:5] = [0.0, 1e-7, 0.5, 0.9999999, np.nextafter(np.float32(1), np.float32(0))]
    P_t = density1d.bin_densities(torch.as_tensor(logits))
    P_j = jit_nn.bin_densities([F(logits[:, k]) for k in range(16)])
    assert np.allclose(cols(P_j), P_t.numpy(), rtol=1e-5, atol=1e-30)
    t_t, pdf_t = density1d.sample_1d(P_t, torch.as_tensor(xi), mode)
    t_j, pdf_j = jit_nn.sample_1d(P_j, F(xi), mode)
    err = np.abs(np.array(t_j) - t_t.numpy())
    # the root of CDF(t) = xi moves by the CDF's round-off (a few float32 ulps of 1) over the density at
    # t, so a bin of tiny mass moves it more (a fixed 5e-5 bound failed for 10 of 30 seeds, all such
    # bins: P ~ 1e-3 next to a bin of 12.8)
    bound = 4 * 2.0 ** -24 / np.maximum(pdf_t.numpy(), 1e-30) + 2e-6
    assert np.all(err <= bound) and np.mean(err > 2e-6) < 5e-3
    # the returned pdf is the density at the returned t (torch's formula at the same t)
    # linear interpolation p0 + (p1 - p0) w rounds at the scale of the row's largest bin, not of the result
    ulps = 8 * 2.0 ** -24 * P_t.max(dim=1).values.numpy()
    at_t = density1d.pdf_1d(P_t, torch.as_tensor(np.array(t_j)), mode).numpy()
    assert np.allclose(np.array(pdf_j), at_t, rtol=1e-5, atol=ulps)
    assert np.mean(~np.isclose(np.array(pdf_j), pdf_t.numpy(), rtol=1e-4, atol=ulps)) < 2e-3
    at = rng.random(5000).astype(np.float32)
    at[:4] = [0.0, 1.0, 1 / 32, 0.5]
    assert np.allclose(np.array(jit_nn.pdf_1d(P_j, F(at), mode)),
                       density1d.pdf_1d(P_t, torch.as_tensor(at), mode).numpy(), rtol=1e-5, atol=ulps)


def test_square_maps_match_torch(rng):
    from methods.blocks import sphere
    d = rng.normal(size=(2000, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    d[0] = [0, 0, 1]
    d[1] = [1, -1e-8, 0]               # just below the seam: v folds to 0, not 1
    u_j, v_j = jit_nn.dir_to_square_theta([F(d[:, k]) for k in range(3)])
    u_t, v_t = sphere.dir_to_square_theta_torch(torch.as_tensor(d))
    assert np.allclose(np.array(u_j), u_t.numpy(), atol=1e-6)
    assert np.allclose(np.array(v_j), v_t.numpy(), atol=1e-6) and np.array(v_j).max() < 1.0
    back = np.array(jit_nn.square_to_dir_theta(u_j, v_j)).T
    assert np.allclose(back, sphere.square_to_dir_theta_torch(u_t, v_t).numpy(), atol=1e-5)


@pytest.mark.parametrize("name", ["df-l", "df-n"])
def test_df_in_kernel_and_host_paths_render_the_same_image(name):
    """Same trained weights, same seed: the Dr.Jit path (compacted queries) and the torch path give
    the same pass to float round-off. DF-N agrees to ~1e-5 per pixel; DF-L's φ-net amplifies round-off
    in u (its triangle-wave input goes up to 2^10 u), so its sample weights differ by ~1e-3 and a few
    pixels by more, while the image total agrees to 1e-3."""
    s, _ = loading.load("cornell-box", 24, 24)
    jit = methods.create(name, {"grid_levels": 4})
    assert not jit.host and jit.compact_queries
    t = Tracer(s, TracerConfig(russian_roulette=False), jit)
    for i in range(3):
        jit.update(t.render_pass(4, 40 + i, collect=True).records)
    host = methods.create(name, {"grid_levels": 4, "inference": "torch"})
    assert host.host
    t_host = Tracer(s, TracerConfig(russian_roulette=False), host)
    host.load_weights(jit.export_weights())
    a = t.render_pass(16, 77).image.astype(np.float64)
    b = t_host.render_pass(16, 77).image.astype(np.float64)
    assert np.isfinite(a).all() and a.sum() > 0
    rel = np.abs(a - b).max(axis=2) / np.maximum(b.max(axis=2), 1e-6)
    if name == "df-n":
        assert np.percentile(rel, 99) < 1e-4, np.percentile(rel, 99)
    else:
        assert np.median(rel) < 1e-3 and np.percentile(rel, 90) < 2e-2, np.percentile(rel, [50, 90])
    assert abs(a.sum() / b.sum() - 1) < 1e-3


def test_jit_guide_follows_the_weights_it_was_trained_to():
    """The in-kernel copy is rebuilt after every update and after load_weights, never stale."""
    s, _ = loading.load("cornell-box", 16, 16)
    g = methods.create("df-l", {"grid_levels": 4})
    t = Tracer(s, TracerConfig(), g)
    before = g.jit_net()
    g.update(t.render_pass(4, 3, collect=True).records)
    after = g.jit_net()
    assert after is not before
    fresh = methods.create("df-l", {"grid_levels": 4})
    fresh.prepare(s)
    fresh.load_weights(g.export_weights())
    p = np.array([[0.1, 0.2, 0.3]], np.float32)
    nrm = np.array([[0.0, 0.0, 1.0]], np.float32)
    d = np.random.default_rng(2).normal(size=(256, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    from methods.base import Query
    rep = lambda a: mi.Vector3f(np.ascontiguousarray(np.repeat(a, 256, axis=0).T))  # noqa: E731
    q = Query(p=rep(p), n=rep(nrm), wi=rep(nrm))
    V = mi.Vector3f(np.ascontiguousarray(d.T))
    assert np.allclose(np.array(fresh.pdf(q, V, True)), np.array(g.pdf(q, V, True)), rtol=1e-6)
    assert np.allclose(np.array(g.pdf(q, V, True)), g.pdf_np(np.repeat(p, 256, 0), np.repeat(nrm, 256, 0),
                                                          np.repeat(nrm, 256, 0), d), rtol=2e-3)


def test_npm_in_kernel_vertex_matches_the_torch_path():
    """NPM's Dr.Jit path (grid, SH, OneBlob, MLP, output activations, cosine product, 2-D mixture
    sampler, mixture pdfs, delta and transmission lanes) against its torch path on random weights."""
    g = methods.create("npm")
    assert not g.host and g.compact_queries
    torch.manual_seed(1)
    with torch.no_grad():
        for prm in g.inference.parameters():
            prm.normal_(0.0, 0.2)
    g.jit = None
    h = methods.create("npm", {"inference": "torch"})
    h.inference.load_state_dict(g.inference.state_dict())
    h.box = g.box
    rng = np.random.default_rng(0)
    n_lanes = 20000

    def unit():
        a = rng.normal(size=(n_lanes, 3))
        return (a / np.linalg.norm(a, axis=1, keepdims=True)).astype(np.float32)

    V = lambda a: mi.Vector3f(np.ascontiguousarray(a.T))  # noqa: E731
    kinds = [mi.BSDFFlags.DiffuseReflection, mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.GlossyTransmission,
             mi.BSDFFlags.DeltaReflection | mi.BSDFFlags.DiffuseReflection]
    flags = rng.choice([int(k) for k in kinds], n_lanes).astype(np.uint32)
    from methods.base import Query
    q = Query(p=V(rng.random((n_lanes, 3)).astype(np.float32)), n=V(unit()), wi=V(unit()),
              roughness=mi.Float(rng.random(n_lanes).astype(np.float32)), flags=mi.UInt32(flags))
    u2 = mi.Point2f(rng.random((2, n_lanes)).astype(np.float32))
    wo_b, wo_n = V(unit()), V(unit())
    a, b = g.vertex(q, u2, wo_b, wo_n, True), h.vertex(q, u2, wo_b, wo_n, True)
    assert np.array_equal(np.array(a.alpha), np.array(b.alpha))
    assert (np.array(a.alpha) == 1).any() and (np.array(a.alpha) < 1).any()
    for name in ("pdf_wo", "pdf_bsdf", "pdf_nee"):
        x, y = np.array(getattr(a, name)), np.array(getattr(b, name))
        assert np.array_equal(x == 0, y == 0), name
        close = np.isclose(x, y, rtol=1e-3, atol=0)
        assert close.mean() > 0.998, (name, close.mean())
    err = np.abs(np.array(a.wo) - np.array(b.wo)).max(axis=0)
    assert np.mean(err > 1e-4) < 5e-3 and np.median(err) < 1e-5


def test_npm_in_kernel_and_host_paths_render_the_same_image():
    s, _ = loading.load("cornell-box", 24, 24)
    jit = methods.create("npm", {"grid_levels": 4})
    t = Tracer(s, TracerConfig(russian_roulette=False), jit)
    for i in range(3):
        jit.update(t.render_pass(4, 40 + i, collect=True).records)
    host = methods.create("npm", {"grid_levels": 4, "inference": "torch"})
    t_host = Tracer(s, TracerConfig(russian_roulette=False), host)
    host.inference.load_state_dict(jit.inference.state_dict())
    a = t.render_pass(16, 77).image.astype(np.float64)
    b = t_host.render_pass(16, 77).image.astype(np.float64)
    rel = np.abs(a - b).max(axis=2) / np.maximum(b.max(axis=2), 1e-6)
    assert np.isfinite(a).all() and np.percentile(rel, 99) < 1e-3, np.percentile(rel, [50, 99])
    assert abs(a.sum() / b.sum() - 1) < 1e-3
