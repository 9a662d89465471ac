"""Contract tests generated from the registry: every registered method and variant, no method-specific
code. A new entry in ``methods.REGISTRY`` is tested here without a line added.

* sampler vs pdf (χ²), ∫pdf = 1, pdf(sample) = returned pdf, pdf > 0 where the target's mass is, after a
  short fit on each of four synthetic incident-radiance targets (``harness/checks/contract.py``);
* bad training records (NaN, Inf, negative, zero pdf, 1e30): the unusable ones are counted
  (``UpdateResult.rejected``), guide and image stay finite;
* unbiased through the shared tracer after a real training run: the furnace against its analytic
  value and the Cornell box against a native reference (z-tests of ``tests/helpers/stats.py``);
* tests of the tests: a guide whose pdf is wrong and one that emits NaN fail the sampler checks.
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from harness.render import loading
from harness.render.backend import init

mi = init()
import drjit as dr  # noqa: E402

import methods  # noqa: E402
from harness.checks.contract import TARGETS, Fit, fitted, query, sampler_problems, train_on_synthetic  # noqa: E402
from helpers.guides import LobeGuide  # noqa: E402
from harness.experiment.reference import render_native  # noqa: E402
from harness.experiment.cell import learn_from_pass  # noqa: E402
from harness.render.tracer import Tracer, TracerConfig  # noqa: E402
from helpers.stats import assert_unbiased, pass_stats  # noqa: E402

GUIDED = [name for name in methods.names() if not methods.get(name).bsdf_only]


@functools.lru_cache(maxsize=None)
def _box(res=8):
    return loading.load("cornell-box", res, res)[0]


# What the contract found and this change may not alter (results must stay identical): strict, so the
# entry must go once the method is fixed.
_DF_SATURATES = ("DF without cache: in this 60-step fit (Adam, lr 3e-2) bins that fall below about 1e-5 are not "
                 "pulled back: the loss's log(P + 1e-5) has gradient P / (P + 1e-5) with respect to log P, which "
                 "vanishes there, and without the cache's smooth targets few records reach them; "
                 "missed: {}")
_DF_L_PHI = ("DF-L: in this 60-step fit its φ-logits saturate, so its bins fall below float32's smallest normal "
             "value (0 in Dr.Jit's kernels, subnormal in torch) over 0.16 % of the small light's mass (0.1 % allowed); "
             "the BSDF share of the mixture covers it when rendering")
KNOWN_FAILURES = {
    ("df-l", "small-bright-light"): _DF_L_PHI,
    ("df-l-nc", "two-lights"): _DF_SATURATES.format("the second light, 38.6 % of the target's mass"),
    ("df-l-nc", "small-bright-light"): _DF_SATURATES.format("1.8 % of the target's mass"),
}


def _cases():
    for name in GUIDED:
        for target in TARGETS:
            reason = KNOWN_FAILURES.get((name, target))
            marks = [pytest.mark.xfail(strict=True, reason=reason)] if reason else []
            yield pytest.param(name, target, marks=marks, id=f"{name}-{target}")


@pytest.mark.parametrize("name,target", list(_cases()))
def test_sampler_matches_pdf_after_a_short_fit(name, target):
    fit = Fit(_box(), target)
    guide = fitted(methods.create(name), fit)
    assert sampler_problems(guide, fit) == []


@pytest.mark.parametrize("bad", ["nan", "inf", "negative", "zero-pdf", "huge"])
@pytest.mark.parametrize("name", GUIDED)
def test_bad_records_are_counted_and_leave_guide_and_image_finite(name, bad):
    fit = Fit(_box(), "two-lights", passes=2, n=20_000, bad=bad)
    tracer = Tracer(fit.scene, TracerConfig(), methods.create(name))   # prepares the guide
    guide = tracer.guide
    results = train_on_synthetic(guide, fit)
    if bad in ("nan", "inf", "zero-pdf"):   # unusable for any method; negative and 1e30 may be kept
        assert sum(r.rejected for r in results) > 0, f"{name}: {bad} records were not counted as rejected"
    image = tracer.render_pass(4, 11).image
    assert np.all(np.isfinite(image)), f"{name} after {bad} records: non-finite pixels"
    n = 50_000
    u2 = mi.Point2f(np.random.default_rng(2).random((2, n)).astype(np.float32))
    wo, pdf = guide.sample(query(fit, n), u2, mi.Bool(True))
    back = guide.pdf(query(fit, n), wo, mi.Bool(True))
    for label, x in (("sampled direction", np.array(wo)), ("sample pdf", np.array(pdf)), ("pdf", np.array(back))):
        assert np.all(np.isfinite(x)), f"{name} after {bad} records: non-finite {label}"
    assert np.all(np.array(pdf) > 0)


# ---- tests of the tests ----------------------------------------------------------------------------------
class WrongPdfGuide(LobeGuide):
    """Samples the lobe but reports a pdf 30 % too high on one hemisphere."""

    def pdf(self, query, wo, active):
        return super().pdf(query, wo, active) * dr.select(wo.z > 0, 1.3, 1.0)


class NaNGuide(LobeGuide):
    def pdf(self, query, wo, active):
        p = super().pdf(query, wo, active)
        return dr.select(dr.arange(mi.UInt32, dr.width(wo)) % 97 == 0, dr.nan, p)


@pytest.mark.parametrize("cls,expect", [(WrongPdfGuide, "χ² rejected"), (NaNGuide, "non-finite|not finite")])
def test_broken_guides_fail_the_sampler_checks(cls, expect):
    import re
    fit = Fit(_box(), "two-lights")
    problems = sampler_problems(fitted(cls(), fit), fit, sample_count=200_000)
    assert problems and any(re.search(expect, p) for p in problems), problems
    assert sampler_problems(fitted(LobeGuide(), fit), fit, sample_count=200_000) == []   # the intact guide passes


# ---- unbiased through the tracer ---------------------------------------------------------------------------
def _trained(name, scene, passes=4, spp=4, nee=True):
    tracer = Tracer(scene, TracerConfig(nee=nee, russian_roulette=False), methods.create(name))
    if tracer.guide.needs_training:
        for i in range(passes):
            learn_from_pass(tracer.guide, tracer.render_pass(spp, 500 + i, collect=True,
                                                             moments=tracer.guide.image_moments))
        tracer.guide.end_training()
    return tracer


@pytest.mark.parametrize("name", methods.names())
def test_unbiased_on_the_furnace(name):
    scene = loading.load("furnace", 8, 8)[0]
    t = _trained(name, scene, passes=3)
    mean, se, _, _ = pass_stats(np.stack([t.render_pass(16, 900 + i).image for i in range(8)]).astype(np.float64), 4)
    expected = loading.furnace_expected(7)
    assert np.all(np.abs(mean - expected) < 3 * se + 1e-5 * expected), (name, mean, expected, se)


@functools.lru_cache(maxsize=None)
def _box_reference(res):
    s = _box(res)
    return np.stack([render_native(s, 7, 256, progress=False, seed_offset=7000 + 16 * i) for i in range(16)])


@pytest.mark.parametrize("name", methods.names())
def test_unbiased_on_the_cornell_box(name):
    res = 24
    t = _trained(name, _box(res))
    ours = np.stack([t.render_pass(16, 900 + i).image for i in range(48)]).astype(np.float64)
    assert_unbiased(ours, _box_reference(res).astype(np.float64), label=name)
