"""vapg's pixel estimate must be read at the record's own pixel: lane // spp in row-major order.

A transposed or shifted index would weight each record by another pixel's I_px; this test checks,
on a non-square image, that the first vertex of every training path lies where the camera ray
through the centre of its pixel (sample_index // spp, row-major) hits the scene."""
from __future__ import annotations

import numpy as np

from harness.render import loading
from harness.render.backend import init
from harness.render.tracer import Tracer, TracerConfig
from methods import ppg

mi = init()
import drjit as dr  # noqa: E402


class _VAPGWithBounce(ppg.PPG):
    def __init__(self, **kw):
        super().__init__(**{"distribution": "full", **kw})
        self.record_fields = self.record_fields | {"bounce"}


def _centre_hits(scene, w, h):
    sensor = scene.sensors()[0]
    ys, xs = np.mgrid[0:h, 0:w]
    u = ((xs.ravel() + 0.5) / w).astype(np.float32)
    v = ((ys.ravel() + 0.5) / h).astype(np.float32)
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(u, v), mi.Point2f(0.5, 0.5))
    si = scene.ray_intersect(ray)
    return np.array(si.p).T, np.array(si.is_valid())


def test_record_pixel_is_lane_div_spp_row_major():
    w, h, spp = 12, 7, 4
    s, _ = loading.load("cornell-box", w, h)
    guide = _VAPGWithBounce()
    assert "sample_index" in guide.record_fields
    t = Tracer(s, TracerConfig(nee=False, russian_roulette=False), guide)
    res = t.render_pass(spp, 11, collect=True)
    assert res.records.spp == spp
    r = res.records.numpy()
    first = r["bounce"] == 0
    p, lane = r["p"][first].astype(np.float64), r["sample_index"][first].astype(np.int64)
    assert lane.max() < w * h * spp
    hits, ok = _centre_hits(s, w, h)
    d = np.linalg.norm(p[:, None, :] - np.where(ok[:, None], hits, np.inf)[None], axis=2)  # (records, pixels)
    nearest = np.argmin(d, axis=1)
    own = lane // spp                                   # the index vapg uses for I_px
    share = np.mean(nearest == own)
    assert share > 0.6, share
    # the transposed reading (column-major) and a one-pixel shift must both be clearly worse
    transposed = (own % w) * h + own // w
    assert np.mean(nearest == transposed) < 0.5 * share
    assert np.mean(nearest == (own + 1) % (w * h)) < 0.5 * share


def test_full_target_reads_the_estimate_at_lane_div_spp():
    """The full target divides by I_px at lane // records.spp, not at lane or lane // (spp·something)."""
    from helpers.records import ppg_records as records
    s, _ = loading.load("cornell-box", 4, 2)
    guide = ppg.PPG(distribution="full", spatial_filter="nearest", directional_filter="nearest", mis_compensation=False)
    guide.prepare(s)
    guide._estimate = np.arange(1, 9, dtype=np.float64)[:, None].repeat(3, axis=1)   # I_px = pixel + 1
    for lane in (0, 5, 13, 31):
        before = guide.building.sums.sum()
        guide._train(records(1, np.ones((1, 3)), pdf=np.ones(1), sample_index=np.array([lane]), spp=4))
        assert np.isclose(guide.building.sums.sum() - before, (1.0 / (lane // 4 + 1)) ** 2, rtol=1e-6)
