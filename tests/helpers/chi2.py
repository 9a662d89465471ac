"""Reusable goodness-of-fit checks of a directional sampler against its pdf on the full sphere.

``check_sphere_sampler(sample_func, pdf_func)`` runs Mitsuba's ``mitsuba.chi2.ChiSquareTest`` over
``SphericalDomain`` (bins in (phi, -cos theta), equal area) and returns the test, whose ``pdf_sum``
is the pdf integrated over the sphere by the test's own quadrature. ``sample_func(u2) -> (wo, pdf)``
and ``pdf_func(wo) -> pdf`` take and return Dr.Jit arrays (mi.Point2f, mi.Vector3f, mi.Float), so a
guide's ``sample``/``pdf`` at a fixed query plug in directly; any method can reuse it.

Quadrature caveat: the test integrates the pdf with a trapezoid rule inside each bin, exact for a
density that is constant on every bin. Piecewise-constant guides (PPG's D-trees) should therefore be
tested with cells no smaller than a bin: ``res = 2^k`` aligns the bins with the dyadic cells of
depth <= k in cos theta and k + 1 in phi.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np


def check_sphere_sampler(sample_func, pdf_func, sample_count=1_000_000, res=64, ires=4, seed=0,
                         significance=0.01):
    """Run the χ² test; returns (accepted, test). Also checks pdf(sample) = the returned pdf (``test.
    pdf_mismatch``: share of samples off by more than 1e-4 relative) and records ``test.pdf_sum``."""
    from mitsuba.chi2 import ChiSquareTest, SphericalDomain
    returned = {}

    def sample(u2):
        wo, pdf = sample_func(mi.Point2f(u2))
        returned["wo"], returned["pdf"] = wo, pdf
        return wo

    test = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf_func,
                         sample_dim=2, sample_count=sample_count, res=res, ires=ires, seed=seed)
    accepted = test.run(significance_level=significance, quiet=True)
    again = np.array(pdf_func(returned["wo"]))
    given = np.array(returned["pdf"])
    test.pdf_mismatch = float(np.mean(np.abs(again - given) > 1e-4 * np.maximum(given, 1e-30)))
    test.min_sample_pdf = float(given.min())
    test.pdf_sum = float(test.pdf_sum[0]) if hasattr(test.pdf_sum, "__getitem__") else float(test.pdf_sum)
    return accepted, test


def assert_sphere_sampler(sample_func, pdf_func, label="", **kw):
    """χ² accepted, ∫pdf = 1 within 1 %, pdf(sample) equals the pdf returned with it, never 0."""
    accepted, test = check_sphere_sampler(sample_func, pdf_func, **kw)
    assert accepted, f"{label}: χ² rejected\n{test.messages}"
    assert abs(test.pdf_sum - 1) < 0.01, f"{label}: ∫pdf = {test.pdf_sum}"
    assert test.pdf_mismatch < 1e-4, f"{label}: pdf(sample) differs from the returned pdf for {test.pdf_mismatch:.2%}"
    assert test.min_sample_pdf > 0, f"{label}: a sample came with pdf 0"
    return test
