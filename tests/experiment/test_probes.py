"""The learned-distribution view (:mod:`harness.experiment.probes`, :mod:`harness.render.probes`):
every registered method's maps integrate to one, a single-lobe guide's map is its analytic pdf at the
right place on the square, the reference map of the furnace is the cosine its constant radiance
gives (and its irradiance the analytic one), a probe ray follows delta surfaces and says why it
finds no vertex, and the view changes neither a cell's image nor its clock."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from harness.render.backend import init

mi = init()

import methods  # noqa: E402
from harness.checks.contract import Fit, train_on_synthetic  # noqa: E402
from harness.errors import UserError  # noqa: E402
from harness.experiment import cell, probes  # noqa: E402
from harness.render.probes import find_vertex  # noqa: E402
from harness.render.tracer import Tracer, TracerConfig  # noqa: E402
from helpers.guides import LobeGuide  # noqa: E402
from scenes.furnace import expected as furnace_expected  # noqa: E402

MAX_DEPTH = TracerConfig().max_depth
# the back wall (shading normal = world z: the square's cells align with world-space guides' own
# z-up cells) and the rotated block's face (normal tilted off every axis: they do not)
BOX_PROBES = [(8, 8), (9, 12)]
# The maps are midpoint sums over 256 x 128 points (2 x 2 per cell). A sum over N points of the
# sphere is off by at most the pdf's variation within a point's 4π/N sr, summed over the points an
# edge or a peak of the pdf crosses; for these short fits (peaks below 100 /sr, so a point holds at
# most 4 % of the mass, and the edges of tree leaves and bins cross a few hundred of the 32 768
# points, their errors of either sign) that is well under 1 %. Measured: within 1e-4 for every method.
INTEGRAL_TOL = 0.01


@pytest.mark.parametrize("name", methods.names())
def test_every_methods_maps_integrate_to_one(name, scenes):
    scene = scenes("cornell-box", 16, 16)
    fit = Fit(scene, "two-lights", passes=1, n=10_000)
    fit.p0 = np.array(find_vertex(scene, BOX_PROBES[0], MAX_DEPTH).si.p, np.float64).ravel()  # records around it
    tracer = Tracer(scene, TracerConfig(), methods.create(name))
    train_on_synthetic(tracer.guide, fit)
    view = probes.guide_maps(tracer, scene, BOX_PROBES, MAX_DEPTH)
    for i, pixel in enumerate(BOX_PROBES):
        assert view["vertices"][i]["found"], pixel
        assert probes.integral(view["mixture"][i]) == pytest.approx(1.0, abs=INTEGRAL_TOL), (name, pixel)
        if tracer.caps.bsdf_only:
            assert np.isnan(view["guide"][i]).all()   # no guide to show: PT samples the BSDF
        else:
            assert probes.integral(view["guide"][i]) == pytest.approx(1.0, abs=INTEGRAL_TOL), (name, pixel)
        assert view["nonfinite"][i] == 0


def test_a_single_lobe_guides_map_is_its_pdf_where_its_axis_is(scenes):
    scene = scenes("cornell-box", 16, 16)
    guide = LobeGuide(direction=(0.3, -0.2, 0.9), exponent=20.0, uniform=0.1, alpha=0.3)
    tracer = Tracer(scene, TracerConfig(), guide)
    pixel = BOX_PROBES[1]
    view = probes.guide_maps(tracer, scene, [pixel], MAX_DEPTH)
    frame = find_vertex(scene, pixel, MAX_DEPTH).frame()
    # the analytic pdf at the map's points, cell means, and the diffuse BSDF's cos/π beside it
    wo = probes.cell_directions(frame, probes.grid_points())
    axis = np.array(guide._axis_tuple())
    c = guide.config
    lobe = c.uniform / (4 * math.pi) + (1 - c.uniform) * (c.exponent + 1) / (2 * math.pi) * np.maximum(wo @ axis, 0) ** c.exponent
    cos = np.maximum(wo @ frame[2], 0.0)
    assert view["alpha"][0] == pytest.approx(c.alpha)
    np.testing.assert_allclose(view["guide"][0], probes.cell_means(lobe), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(view["mixture"][0], probes.cell_means(c.alpha * cos / math.pi + (1 - c.alpha) * lobe),
                               rtol=1e-4, atol=1e-6)
    # and the peak sits in the cell of the axis, worked out by hand: row from cos θ (top = the normal),
    # column from the azimuth in the shading frame
    local = frame @ axis
    row = int((1 - local[2]) / 2 * probes.ROWS)
    col = int((math.atan2(local[1], local[0]) % (2 * math.pi)) / (2 * math.pi) * probes.COLS)
    peak = np.unravel_index(np.argmax(view["guide"][0]), view["guide"][0].shape)
    assert abs(peak[0] - row) <= 1 and min(abs(peak[1] - col), probes.COLS - abs(peak[1] - col)) <= 1, (peak, row, col)


def test_the_furnace_reference_is_the_cosine_of_its_constant_radiance(scenes):
    scene = scenes("furnace", 16, 16)
    vertex = find_vertex(scene, (8, 8), MAX_DEPTH)
    assert vertex.found and vertex.depth == 0
    ref = probes.reference_map(scene, vertex, MAX_DEPTH, spp=64)
    # every ray into the box sees Li = LE (1 - ρ^d)/(1 - ρ) with the d = max_depth - 1 segments left,
    # so Li·cos normalised is cos θ / π above the wall (a cell's mean: its rows' mid z, z being
    # linear in the row) and 0 below, where rays leave the box
    z_mid = 1.0 - 2.0 * (np.arange(probes.ROWS) + 0.5) / probes.ROWS
    analytic = np.broadcast_to(np.maximum(z_mid, 0.0)[:, None] / math.pi, ref["map"].shape)
    upper = z_mid > 0
    assert np.all(ref["map"][~upper] == 0)
    # Each cell's error is pooled over its row (the same cos θ, so the same distribution): a cell's
    # own estimate from its 64 samples is correlated with its mean and biased every z low (measured:
    # mean z · √N ≈ -3 on a correct map). Then z is a standard normal: over the 4096 cells above the
    # wall, mean z² within 0.1 of 1 (its sd ≈ 0.03) and the mean z within 5 of its standard error.
    pooled = np.sqrt(np.mean(ref["stderr"].astype(np.float64) ** 2, axis=1, keepdims=True))
    z = (ref["map"][upper] - analytic[upper]) / pooled[upper]
    assert abs(np.mean(z ** 2) - 1.0) < 0.1, np.mean(z ** 2)
    assert abs(np.mean(z)) * math.sqrt(z.size) < 5, np.mean(z)      # no bias across the hemisphere
    irradiance = math.pi * furnace_expected(MAX_DEPTH - 1)
    error = math.sqrt(np.sum(ref["stderr"].astype(np.float64) ** 2)) * probes.CELL_SR * ref["irradiance"]
    assert abs(ref["irradiance"] - irradiance) < 5 * error, (ref["irradiance"], irradiance, error)


def _mirror_scene():
    """A camera looking down at a mirror tilted 45°, which shows it a diffuse wall; the film's right
    half looks past the mirror into nothing."""
    T = mi.ScalarTransform4f
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 30, "to_world": T().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16}},
        "mirror": {"type": "rectangle", "to_world": T().translate([-0.5, 0, 0]).rotate([0, 1, 0], 45).scale(0.5),
                   "bsdf": {"type": "conductor"}},
        "wall": {"type": "rectangle", "to_world": T().translate([2.0, 0, -0.5]).rotate([0, 1, 0], -90).scale(3.0),
                 "bsdf": {"type": "diffuse"}},
        "light": {"type": "point", "position": [0, 0, 2]}})


def test_a_probe_goes_through_delta_surfaces_and_says_why_it_has_no_vertex():
    scene = _mirror_scene()
    through = find_vertex(scene, (4, 8), MAX_DEPTH)   # on the mirror: reflected onto the wall
    assert through.found and through.depth == 1
    assert np.array(through.si.p).ravel()[0] == pytest.approx(2.0, abs=1e-4)
    assert not find_vertex(scene, (4, 8), 2).found    # the wall would be the last vertex: not guided
    assert "max_depth 2" in find_vertex(scene, (4, 8), 2).why
    away = find_vertex(scene, (15, 0), MAX_DEPTH)
    assert not away.found and "escapes" in away.why
    tracer = Tracer(scene, TracerConfig(), LobeGuide())
    view = probes.guide_maps(tracer, scene, [(15, 0), (4, 8)], MAX_DEPTH)
    assert np.isnan(view["mixture"][0]).all() and not view["vertices"][0]["found"]
    assert probes.integral(view["mixture"][1]) == pytest.approx(1.0, abs=INTEGRAL_TOL)


def test_the_view_changes_neither_the_image_nor_the_clock(scenes, make_experiment, base_config, monkeypatch):
    exp = make_experiment(base_config.replace("methods: [pt]", "methods: [ppg]"))
    scene = scenes("cornell-box", 16, 16)
    ref = np.ones((16, 16, 3), np.float32)
    spec = exp.methods[0]
    warm = cell.Warmup()
    off, _, image_off = cell.run_cell(exp, scene, ref, spec, 0, warmup=warm)
    slow = probes.guide_maps

    def slow_maps(*args, **kwargs):   # a view that takes long: none of it may reach the cell's clock
        time.sleep(0.5)
        return slow(*args, **kwargs)
    monkeypatch.setattr(probes, "guide_maps", slow_maps)
    on, _, image_on = cell.run_cell(exp, scene, ref, spec, 0, warmup=warm, probes=[(8, 8)])
    assert off.probe_view is None and off.seconds_probes == 0.0
    assert on.seconds_probes >= 0.5 and on.probe_view["mixture"].shape == (1, probes.ROWS, probes.COLS)
    # the same cell rendered twice differs by the film's atomic float adds (tests/image_identity.py)
    assert np.max(np.abs(image_on - image_off)) / (np.mean(np.abs(image_off)) + 1e-3) < 1e-5
    assert on.seconds < off.seconds + 0.4 and [p[:2] for p in on.pass_log] == [p[:2] for p in off.pass_log]


def test_probe_pixels_are_validated(make_experiment, base_config):
    with pytest.raises(UserError, match=r"pixel \[16, 3\] is outside the 16x16 image"):
        make_experiment(base_config.replace("{reference_spp: 64}", "{reference_spp: 64, probes: [[16, 3]]}"))
    with pytest.raises(UserError, match="must be a list of"):
        make_experiment(base_config.replace("{reference_spp: 64}", "{reference_spp: 64, probes: [3, 4]}"))
    exp = make_experiment(base_config.replace("{reference_spp: 64}", "{reference_spp: 64, probes: [[3, 4]]}"))
    assert exp.probes == [[3, 4]] and exp.probe_view


def test_probes_are_where_the_unguided_render_is_noisiest_plus_the_named_ones():
    ref = np.full((32, 32, 3), 0.5, np.float32)
    noisy = ref.copy()
    noisy[20:26, 4:10] = 0.0      # where the short render differs most
    pixels = probes.choose_probes(ref, noisy, extra=[[1, 2]])
    x, y = pixels[0]
    assert 4 <= x < 10 + 4 and 20 - 4 <= y < 26 + 4   # the window's centre, near the difference
    assert pixels[-1] == (1, 2)
