"""The shared tracer: PT parity with native `path`, equal loops, unbiasedness, records, robustness."""
from __future__ import annotations

import functools

import numpy as np
import pytest

from harness.render import loading
from harness.render.tracer import Tracer, TracerConfig, native_render
from methods.pt import PathTracing
from helpers.guides import LobeGuide, PickingTorchLobeGuide, TorchLobeGuide
from helpers import roughness
from helpers.stats import assert_unbiased, pass_stats

RES = 32


@functools.lru_cache(maxsize=None)
def scene(name, res=RES):
    return loading.load(name, res, res)[0]


def passes(tracer, k, spp, seed0=100):
    return np.stack([tracer.render_pass(spp, seed0 + i).image for i in range(k)]).astype(np.float64)


@functools.lru_cache(maxsize=None)
def native_passes(name, max_depth=7, k=16, spp=256):
    s = scene(name)
    return np.stack([native_render(s, max_depth, spp, seed=10_000 + i) for i in range(k)]).astype(np.float64)


# ---- exact parity: same seeds, same random-number order -------------------------------------------
@pytest.mark.parametrize("name", ["cornell-box", "cornell-glossy"])
@pytest.mark.parametrize("execution", ["megakernel", "wavefront"])
def test_pt_equals_native_path_with_same_seed(name, execution):
    s = scene(name)
    ref = native_render(s, 7, 8, seed=5)
    ours = Tracer(s, TracerConfig(execution=execution, compaction="off"), PathTracing()).render_pass(8, 5)
    assert ours.stats["execution"] == execution
    diff = np.abs(ours.image - ref)
    assert diff.max() <= 1e-4 * (1 + np.abs(ref).max()), diff.max()
    # and the comparison is not vacuous: a different seed differs
    other = Tracer(s, TracerConfig(execution=execution, compaction="off"), PathTracing()).render_pass(8, 6)
    assert np.abs(other.image - ref).max() > 1e-2


def test_guided_megakernel_equals_wavefront_and_host_guide():
    s = scene("cornell-glossy")
    mega = Tracer(s, TracerConfig(execution="megakernel"), LobeGuide()).render_pass(8, 3)
    wave = Tracer(s, TracerConfig(execution="wavefront", compaction="off"), LobeGuide()).render_pass(8, 3)
    host_guide = TorchLobeGuide()
    host = Tracer(s, TracerConfig(compaction="off"), host_guide).render_pass(8, 3)
    assert host.stats["execution"] == "wavefront"
    assert np.abs(mega.image - wave.image).max() <= 1e-4 * (1 + np.abs(mega.image).max())
    # torch and Dr.Jit round differently; a path may rarely take another branch, so compare in bulk
    rel = np.abs(host.image - mega.image).sum() / np.abs(mega.image).sum()
    assert rel < 1e-3, rel
    pt = Tracer(s, TracerConfig(), PathTracing()).render_pass(8, 3)
    assert np.abs(pt.image - mega.image).sum() / np.abs(mega.image).sum() > 0.05  # guiding changed the samples
    # host guides see compacted batches: only live lanes with a smooth BSDF, never the full wavefront
    samples = RES * RES * 8
    assert len(host_guide.batch_sizes) >= 2
    assert all(0 < b < samples for b in host_guide.batch_sizes)


def test_fixed_alpha_guides_get_the_strategy_choice_first():
    s = scene("cornell-glossy")
    plain = Tracer(s, TracerConfig(compaction="off"), TorchLobeGuide()).render_pass(8, 3)
    guide = PickingTorchLobeGuide()
    picking = Tracer(s, TracerConfig(compaction="off"), guide).render_pass(8, 3)
    assert guide.picked > 1000 and np.all(np.isfinite(picking.image))
    assert np.abs(picking.image - plain.image).max() <= 1e-4 * (1 + np.abs(plain.image).max())


# ---- unbiasedness against native references ----------------------------------------------------------
@pytest.mark.parametrize("name", ["cornell-box", "cornell-glossy"])
@pytest.mark.parametrize("nee,rr,mis", [(False, False, "power"), (True, False, "power"), (False, True, "power"),
                                        (True, True, "balance")])
def test_pt_unbiased_against_native(name, nee, rr, mis):
    s = scene(name)
    cfg = TracerConfig(nee=nee, russian_roulette=rr, rr_depth=2, mis=mis)
    assert_unbiased(passes(Tracer(s, cfg, PathTracing()), 32, 32), native_passes(name), label=f"{name} nee={nee} rr={rr} {mis}")


@pytest.mark.parametrize("nee,mis", [(True, "power"), (False, "power"), (True, "balance")])
def test_guided_mixture_unbiased(nee, mis):
    s = scene("cornell-glossy")
    cfg = TracerConfig(nee=nee, russian_roulette=True, rr_depth=3, mis=mis)
    assert_unbiased(passes(Tracer(s, cfg, LobeGuide(alpha=0.3)), 32, 32), native_passes("cornell-glossy"),
                    label=f"guided nee={nee}")


@pytest.mark.parametrize("name", ["cornell-glossy", "cornell-box"])
def test_compacted_wavefront_unbiased(name):
    """Compaction switches to per-lane PCG32 streams: a different image, the same expectation."""
    s = scene(name)
    t = Tracer(s, TracerConfig(execution="wavefront", compaction="on", compact_below=0.8, rr_depth=2), PathTracing())
    first = t.render_pass(32, 1)
    assert first.stats["compactions"] > 0
    assert_unbiased(passes(t, 32, 32), native_passes(name), label=f"compacted {name}")


def test_host_guide_unbiased():
    s = scene("cornell-box")
    assert_unbiased(passes(Tracer(s, TracerConfig(), TorchLobeGuide(alpha=0.3)), 12, 32),
                    native_passes("cornell-box"), label="torch guide")


@pytest.mark.parametrize("events", [1, 3, 6])
@pytest.mark.parametrize("nee,rr,guided", [(True, True, False), (False, False, False), (True, True, True),
                                          (False, True, True)])
def test_furnace_matches_analytic_value(events, nee, rr, guided):
    """Depth mapping and zero bias: with k scattering events the furnace pixel is Le·Σ_{i<=k} ρ^i."""
    s = scene("furnace", 16)
    cfg = TracerConfig(max_scattering_events=events, nee=nee, russian_roulette=rr, rr_depth=1)
    guide = LobeGuide(alpha=0.5) if guided else PathTracing()
    img = passes(Tracer(s, cfg, guide), 8, 16)
    mean, se, _, _ = pass_stats(img, 4)
    expected = loading.furnace_expected(cfg.max_depth)
    # within 3 standard errors (plus float32 rounding: without NEE and RR the furnace has no variance)
    assert np.all(np.abs(mean - expected) < 3 * se + 1e-5 * expected), (mean, expected, se)
    # one fewer event is measurably darker: the depth key is not off by one
    assert expected - loading.furnace_expected(cfg.max_depth - 1) > 4 * se.max() + 1e-5 * expected


# ---- training records ----------------------------------------------------------------------------------
def test_records_hold_incident_radiance_in_furnace():
    """Li of a record at bounce k is the radiance arriving along wo: Le·Σ_{i=0}^{d-2-k} ρ^i (NEE off)."""
    s = scene("furnace", 16)
    d = 6
    cfg = TracerConfig(max_scattering_events=d - 1, nee=False, russian_roulette=False)
    res = Tracer(s, cfg, PathTracing()).render_pass(16, 1, collect=True)
    rec = res.records.numpy()
    assert res.stats["execution"] == "wavefront"
    bounce, Li = rec["bounce"], rec["Li"]
    assert sorted(set(bounce.tolist())) == list(range(d - 1))  # no record where no bounce follows
    for k in range(d - 1):
        expected = loading.furnace_expected(d - 1 - k)
        got = Li[bounce == k].mean(axis=0)
        assert np.allclose(got, expected, rtol=1e-4), (k, got, expected)  # every path sees the same walls
    # mixture pdf = cosine pdf for PT; f·cos = ρ·cos/π; nothing divided by the pdf
    cos = np.sum(rec["n"] * rec["wo"], axis=1)
    assert np.allclose(rec["pdf"], cos / np.pi, rtol=1e-3, atol=1e-5)
    assert np.allclose(rec["bsdf_cos"][:, 0], loading.FURNACE_ALBEDO * cos / np.pi, rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("target", ["full", "indirect", "weighted"])
def test_record_targets_with_nee_and_rr(target):
    """With NEE on: 'full' keeps L_i unweighted, 'indirect' drops the next vertex's emission, 'weighted'
    keeps it MIS-weighted; RR (from the first event) must not bias any of them."""
    s = scene("furnace", 16)
    d = 5
    cfg = TracerConfig(max_scattering_events=d - 1, nee=True, russian_roulette=True, rr_depth=1,
                       record_target=target)
    records = Tracer(s, cfg, LobeGuide(alpha=0.5)).render_pass(64, 2, collect=True).records
    assert records.counts["dropped_nonfinite"] == 0
    rec = records.numpy()
    bounce, Li = rec["bounce"], rec["Li"][:, 0]
    for k in range(d - 2):
        sel = Li[bounce == k]
        mean, se = sel.mean(), sel.std(ddof=1) / np.sqrt(len(sel))
        full = loading.furnace_expected(d - 1 - k)
        if target == "full":
            assert abs(mean - full) < 4 * se, (k, mean, full, se)
        elif target == "indirect":
            assert abs(mean - (full - loading.FURNACE_LE)) < 4 * se, (k, mean, full, se)
        else:
            assert full - loading.FURNACE_LE + 4 * se < mean < full - 4 * se, (k, mean, full)


# ---- robustness and bookkeeping ------------------------------------------------------------------------
def test_nonfinite_guide_pdfs_are_counted_and_never_reach_the_image():
    s = scene("cornell-box")
    res = Tracer(s, TracerConfig(nee=True), LobeGuide(nan_every=7)).render_pass(8, 1)
    assert np.all(np.isfinite(res.image))
    assert res.stats["n_nonfinite"] > 0


@pytest.mark.parametrize("nee", [False, True])
def test_lanes_with_nonfinite_guide_pdfs_fall_back_to_bsdf_sampling_unbiased(nee):
    """A guide answering NaN pdfs on a quarter of its lanes: those lanes sample the BSDF alone (alpha = 1),
    so the image stays an unbiased estimate. Keeping the guide's alpha of 0.3 on them with the pdfs
    zeroed weighted their samples f / (0.3 p_bsdf), about 3x too bright on a quarter of the lanes."""
    s = scene("cornell-glossy")
    cfg = TracerConfig(nee=nee, russian_roulette=True, rr_depth=3)
    t = Tracer(s, cfg, LobeGuide(alpha=0.3, nan_every=4))
    assert t.render_pass(4, 99).stats["n_nonfinite"] > 0
    r = assert_unbiased(passes(t, 32, 32), native_passes("cornell-glossy"), label=f"NaN guide lanes nee={nee}")
    assert np.all(np.abs(r["z_mean"]) < 3), r["z_mean"]


def test_same_seed_same_image_and_loop_stops_when_all_lanes_die():
    s = scene("cornell-box")
    t = Tracer(s, TracerConfig(max_scattering_events=-1, russian_roulette=True, execution="wavefront"), PathTracing())
    a, b, c = t.render_pass(4, 9), t.render_pass(4, 9), t.render_pass(4, 10)
    # equal up to float rounding: the film's parallel scatter-adds sum in a varying order
    assert np.allclose(a.image, b.image, rtol=1e-5, atol=1e-7)
    assert np.abs(a.image - c.image).max() > 1e-2
    lanes = a.stats["live_lanes"]
    assert lanes[-1] == 0 and len(lanes) < 200
    assert all(x >= y for x, y in zip(lanes, lanes[1:]))


def test_megakernel_refuses_records_and_config_errors():
    from methods.base import ConfigError
    s = scene("cornell-box")
    with pytest.raises(ConfigError, match="megakernel"):
        Tracer(s, TracerConfig(execution="megakernel"), PathTracing()).render_pass(4, 0, collect=True)
    with pytest.raises(ConfigError, match="unknown key 'max_bounces'"):
        TracerConfig.from_dict({"max_bounces": 6})
    with pytest.raises(ConfigError, match="spp"):
        Tracer(s, TracerConfig(), PathTracing()).render_pass(0, 0)
    assert TracerConfig(max_scattering_events=6).max_depth == 7


def test_textured_external_scene_matches_native(tmp_path):
    """A Mitsuba XML from a folder outside the repo (OBJ mesh, bitmap textures, relative paths)."""
    path = loading.write_textured_scene(str(tmp_path / "ext"), texture_res=32)
    s, desc = loading.load(path, 40, 24)
    assert desc["kind"] == "file" and tuple(s.sensors()[0].film().crop_size()) == (40, 24)
    ref = native_render(s, 7, 8, seed=2)
    ours = Tracer(s, TracerConfig(execution="megakernel"), PathTracing()).render_pass(8, 2)
    assert ref.mean() > 0.01
    assert np.abs(ours.image - ref).max() <= 1e-4 * (1 + np.abs(ref).max())


def test_records_carry_only_the_fields_a_guide_asks_for():
    class Few(LobeGuide):
        record_fields = frozenset({"p", "wo", "Li"})
    rec = Tracer(scene("cornell-box"), TracerConfig(), Few()).render_pass(4, 0, collect=True).records
    assert rec.size > 0 and rec.p is not None and rec.wo is not None and rec.Li is not None
    assert rec.n is None and rec.wi is None and rec.bsdf_cos is None and rec.pdf is None


@pytest.mark.parametrize("execution", ["megakernel", "wavefront"])
def test_directly_visible_environment_matches_native(tmp_path, execution):
    """Camera rays that miss everything must see the environment (valid_ray starts true with one)."""
    (tmp_path / "env.xml").write_text("""<scene version="3.0.0">
  <sensor type="perspective"><float name="fov" value="60"/>
    <transform name="to_world"><lookat origin="0,0,4" target="0,0,0" up="0,1,0"/></transform>
    <film type="hdrfilm"><integer name="width" value="24"/><integer name="height" value="24"/></film></sensor>
  <emitter type="constant"><rgb name="radiance" value="0.8, 0.6, 0.4"/></emitter>
  <shape type="sphere"><bsdf type="diffuse"/></shape>
</scene>""")
    s, _ = loading.load(str(tmp_path / "env.xml"))
    ref = native_render(s, 7, 8, seed=4)
    ours = Tracer(s, TracerConfig(execution=execution, compaction="off"), PathTracing()).render_pass(8, 4)
    assert abs(ref[0, 0, 0] - 0.8) < 1e-3  # a corner pixel sees only the environment
    assert np.abs(ours.image - ref).max() <= 1e-4


def test_optional_record_fields_chain_consistently():
    """Li_k = next_Le_k + Ls_nee_{k+1} + bsdf_cos_{k+1}·Li_{k+1}/pdf_{k+1} for consecutive records of
    one path (the identity radiance caches rely on), next_p is the next record's position, the
    mixture pdf is alpha·pdf_bsdf + (1-alpha)·pdf_guide and beta·Li is the pixel contribution."""
    from methods.base import RECORD_FIELDS

    class All(LobeGuide):
        record_fields = RECORD_FIELDS
    guide = All()
    rec = Tracer(scene("cornell-glossy"), TracerConfig(russian_roulette=False), guide).render_pass(
        4, 3, collect=True).records
    r = rec.numpy()
    assert rec.size > 1000 and set(r) == set(RECORD_FIELDS)
    alpha = guide.config.alpha
    assert np.allclose(r["pdf"], alpha * r["pdf_bsdf"] + (1 - alpha) * r["pdf_guide"], rtol=1e-4, atol=1e-6)
    assert (r["roughness"] > 0).any() and (r["albedo_diffuse"] > 0).any()
    key = {(int(s), int(b)): i for i, (s, b) in enumerate(zip(r["sample_index"], r["bounce"]))}
    pairs = [(i, key[(s, b + 1)]) for (s, b), i in key.items() if (s, b + 1) in key]
    assert len(pairs) > 500
    i, j = np.array(pairs).T
    assert r["next_query"][i].all()
    assert np.allclose(r["next_p"][i], r["p"][j], atol=1e-4)
    assert np.allclose(r["next_n"][i], r["n"][j], atol=1e-4)
    assert np.allclose(r["next_roughness"][i], r["roughness"][j])
    rhs = r["next_Le"][i] + r["Ls_nee"][j] + r["bsdf_cos"][j] * r["Li"][j] / r["pdf"][j][:, None]
    assert np.allclose(r["Li"][i], rhs, rtol=2e-3, atol=1e-5)
    assert (r["Ls_nee"] > 0).any() and (r["next_Le"] > 0).any()
    # records whose next vertex was not traced or missed have no query
    last = np.array([(s, b + 1) not in key for s, b in zip(r["sample_index"], r["bounce"])])
    assert (~r["next_query"][last]).any()


# ---- roughness handed to guides with product inputs ------------------------------------------------------
class RoughnessProbe(TorchLobeGuide):
    """Keeps every query's position and roughness, and asks for the roughness record fields."""
    product_inputs = "optional"
    record_fields = frozenset({"p", "wo", "pdf", "Li", "roughness", "next_query", "next_p", "next_roughness"})

    def vertex(self, query, u2, wo_bsdf, wo_nee, active, pick=None):
        self.seen = getattr(self, "seen", []) + [(np.array(query.p).T.copy(), np.array(query.roughness).copy())]
        return super().vertex(query, u2, wo_bsdf, wo_nee, active, pick)


def test_roughness_per_bsdf_kind_in_queries_and_records():
    """Query, record and next-vertex roughness follow the BSDF kind per lane (tests/helpers/roughness.py): a
    diffuse BSDF is the roughest (1), not 0 as its missing "alpha" attribute reads; a glossy lobe gives
    its alpha; a delta-only one 0."""
    import drjit as dr
    import mitsuba as mi
    from harness.render.tracer import bsdf_roughness
    guide = RoughnessProbe()
    t = Tracer(roughness.scene(), TracerConfig(russian_roulette=False), guide)
    assert t.effective()["product_inputs"] is True
    r = t.render_pass(4, 7, collect=True).records.numpy()
    expect, hits = roughness.expected(r["p"])
    assert (np.delete(hits, roughness.MIRROR) > 50).all() and hits[roughness.MIRROR] == 0, hits
    assert np.allclose(r["roughness"], expect, rtol=1e-5, atol=1e-7)
    nxt = r["next_query"]
    expect, hits = roughness.expected(r["next_p"][nxt])
    assert (np.delete(hits, roughness.MIRROR) > 20).all(), hits
    assert np.allclose(r["next_roughness"][nxt], expect, rtol=1e-5, atol=1e-7)
    expect, hits = roughness.expected(np.concatenate([p for p, _ in guide.seen]))
    assert (np.delete(hits, roughness.MIRROR) > 50).all() and hits[roughness.MIRROR] == 0, hits
    assert np.allclose(np.concatenate([q for _, q in guide.seen]), expect, rtol=1e-5, atol=1e-7)
    # the mirror, never queried, gets 0 from the helper itself, as does any inactive lane
    si = roughness.sphere_tops(mi)
    expect = np.array([value for _, value in roughness.SPHERES.values()])
    assert np.allclose(np.array(bsdf_roughness(si.bsdf(), si, si.is_valid())), expect, rtol=1e-5, atol=1e-7)
    assert np.all(np.array(bsdf_roughness(si.bsdf(), si, dr.zeros(mi.Bool, len(expect)))) == 0)
