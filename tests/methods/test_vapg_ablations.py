"""vapg's ablation switches (PPGConfig estimate_*, sqrt_build, mis_compensation): the defaults are the
behaviour of the VAPG paper's code and each switch changes only what it names."""
from __future__ import annotations

import numpy as np
import pytest

from harness.render import loading
from harness.render.backend import init
from methods import ppg
import methods
from methods.base import ConfigError
from helpers.records import ppg_records as records

mi = init()


def _guide(**cfg):
    s, _ = loading.load("cornell-box", 4, 2)
    g = ppg.PPG(**{"distribution": "full", "spatial_filter": "nearest", "directional_filter": "nearest", **cfg})
    g.prepare(s)
    return g


def test_defaults_are_the_spec():
    c = methods.create("vapg").config
    assert (c.estimate_floor, c.estimate_filter, c.estimate_frames, c.estimate_image, c.sqrt_build,
            c.mis_compensation) == (1e-3, "box", "all", "", True, True)
    for key, value in (("estimate_filter", "gauss"), ("estimate_frames", "first"), ("estimate_floor", -1.0)):
        with pytest.raises(ConfigError, match=key):
            methods.create("vapg", {key: value})


@pytest.mark.parametrize("cfg, expect", [
    ({}, lambda img: ppg.pixel_estimate(img)),
    ({"estimate_floor": 0.1}, lambda img: ppg.pixel_estimate(img, 0.1)),
    ({"estimate_filter": "none"}, lambda img: img + 1e-3),
])
def test_pixel_estimate_options(cfg, expect):
    g = _guide(**cfg)
    img = np.random.default_rng(3).exponential(1.0, (2, 4, 3))
    g.observe_pass(img, 4)
    g.update(records(1, np.ones((1, 3))))                       # iteration 0 ends: I_px from its image
    assert np.allclose(g._estimate, expect(img).reshape(-1, 3))


def test_estimate_image_is_read_from_the_exr_file(tmp_path):
    """``estimate_image``: the oracle I_px is the EXR's RGB (read by Mitsuba, so no method imports the
    harness), plus the floor; the rendered passes' images are ignored."""
    from harness.files import write_exr
    oracle = np.random.default_rng(5).exponential(1.0, (2, 4, 3)).astype(np.float32)
    path = tmp_path / "oracle.exr"
    write_exr(str(path), oracle)
    g = _guide(estimate_image=str(path), estimate_floor=0.01)
    g.observe_pass(np.full((2, 4, 3), 7.0), 4)
    g.update(records(1, np.ones((1, 3))))
    assert np.allclose(g._estimate, oracle.astype(np.float64).reshape(-1, 3) + 0.01)


def test_estimate_frames_last_uses_the_last_iteration_only():
    rng = np.random.default_rng(4)
    a, b, c = (rng.exponential(1.0, (2, 4, 3)) for _ in range(3))
    for frames, expect in (("all", (a + b + c) / 3), ("last", (b + c) / 2)):
        g = _guide(estimate_frames=frames)
        g.observe_pass(a, 4)
        g.update(records(1, np.ones((1, 3))))                   # iteration 0: 1 pass
        for img in (b, c):                                      # iteration 1: 2 passes
            g.observe_pass(img, 4)
            g.update(records(1, np.ones((1, 3))))
        assert g.iteration == 2 and np.allclose(g._estimate, ppg.pixel_estimate(expect).reshape(-1, 3))


def test_sqrt_build_and_mis_compensation_switches():
    raw = _guide(sqrt_build=False)
    raw.update(records(1, np.full((1, 3), 2.0), pdf=np.array([4.0])))   # iteration 0 ends: build
    assert np.isclose(raw.sampling.total.sum(), (2.0 * 4.0 / 0.5) ** 2 / 4.0)  # untransformed energy
    sq = _guide()
    sq.update(records(1, np.full((1, 3), 2.0), pdf=np.array([4.0])))
    _, _, d = sq.sampling.locate(np.zeros(1, np.int64), ppg.dir_to_square_np(np.array([[0, 0, 1.0]])))
    assert d[0] > 1                                            # the record's leaf lies below the root
    assert np.isclose(sq.sampling.total.sum(), np.sqrt((2.0 * 4.0 / 0.5) ** 2 / 4.0 * 4.0 ** -d[0]))  # sqrt(s·4^-d)
    g = _guide(mis_compensation=False)
    g.built = True
    g._estimate = np.ones((8, 3))
    g._train(records(1, np.ones((1, 3)), pdf=np.array([2.0]), pdf_guide=np.array([1.0])))
    assert np.isclose(g.building.sums.sum(), 2.0 ** 2 / 2.0)   # m = 1 although p_g/p = 0.5
