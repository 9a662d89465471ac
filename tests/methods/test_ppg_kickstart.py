"""PPG's NEE kickstart mode: NEE switched per pass, light-sample records at weight 0.5."""
from __future__ import annotations

import numpy as np
import pytest

from harness.render import loading
from harness.render.backend import init
from harness.render.tracer import Tracer, TracerConfig
from methods.pt import PathTracing
from methods import ppg
from methods.base import ConfigError, Guide

mi = init()


def test_tracer_follows_a_guides_per_pass_nee_choice():
    class NoNEE(Guide):
        name = "test-no-nee"
        bsdf_only = True

        def pass_nee(self):
            return False
    s, _ = loading.load("cornell-box", 16, 16)
    off = Tracer(s, TracerConfig(nee=False), PathTracing()).render_pass(4, 3)
    switched = Tracer(s, TracerConfig(nee=True), NoNEE()).render_pass(4, 3)
    on = Tracer(s, TracerConfig(nee=True), PathTracing()).render_pass(4, 3)
    assert switched.stats["nee"] is False and on.stats["nee"] is True
    # equal up to the film's parallel summation order
    assert np.allclose(switched.image, off.image, rtol=1e-5, atol=1e-7)
    assert np.abs(on.image - off.image).max() > 1e-2


def test_kickstart_schedule_weights_and_light_records():
    s, _ = loading.load("cornell-box", 16, 16)
    guide = ppg.PPG(nee_mode="kickstart", kickstart_spp=16)
    t = Tracer(s, TracerConfig(nee=False, russian_roulette=False), guide)
    nee, weights = [], []
    for i in range(8):                      # iterations of 1, 2, 4 passes start at 0, 4, 12 spp, then 28
        res = t.render_pass(4, 10 + i, collect=True)
        nee.append(res.stats["nee"])
        before = guide.building.weight.sum()
        rec = res.records
        n_light = int((rec.numpy()["nee_pdf"] > 0).sum())
        guide.update(rec)
        weights.append((before, guide.building.weight.sum(), rec.size, n_light, guide.passes_in_iteration))
    assert nee == [True] * 7 + [False]
    # a pass inside an iteration (not its last): the building trees gained 0.5 per record and light sample
    before, after, n_rec, n_light, _ = weights[1]
    assert n_light > 0.3 * n_rec
    assert after - before == pytest.approx(0.5 * (n_rec + n_light), rel=0.02)
    # NEE off: weight 1 per record and no light records
    res = t.render_pass(4, 99, collect=True)
    assert res.stats["nee"] is False and (res.records.numpy()["nee_pdf"] == 0).all()
    guide.end_training()
    assert guide.pass_nee() is False         # the render phase starts past kickstart_spp
    with pytest.raises(ConfigError, match="kickstart"):
        ppg.PPG(nee_mode="kickstart", distribution="full")
    with pytest.raises(ConfigError, match="nee_mode"):
        ppg.PPG(nee_mode="sometimes")
