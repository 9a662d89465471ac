"""PPG/VAPG guides trained on synthetic incident-radiance targets, checked with Mitsuba's χ² test on
the sphere (tests/helpers/chi2.py): the trained sampler matches its pdf, the pdf integrates to 1 and
pdf(sample) equals the pdf returned with the sample."""
from __future__ import annotations

import functools
import zlib

import numpy as np
import pytest

from helpers.chi2 import assert_sphere_sampler
from harness.checks.contract import _SHAPES
from harness.render.backend import init
from methods import ppg
from methods.base import Query
from helpers.records import ppg_records as records

mi = init()
import drjit as dr  # noqa: E402


# the contract's four synthetic targets (harness/checks/contract.py), unnormalised: PPG's D-tree normalises
# itself, and the χ² calibration below was measured on these scales
TARGETS = _SHAPES


class UnitCubeScene:
    """What PPG.prepare reads from a scene: its bounds."""

    def bbox(self):
        return mi.ScalarBoundingBox3f([0, 0, 0], [1, 1, 1])


@functools.lru_cache(maxsize=None)
def trained_guide(target, distribution, passes=3, n=100_000):
    """One S-tree leaf (huge threshold), D-trees at most 6 deep so cells align with the χ² bins."""
    guide = ppg.PPG(spatial_threshold=1e12, max_depth=6, distribution=distribution, spatial_filter="nearest")
    guide.prepare(UnitCubeScene())
    # zlib.crc32, not hash(): str hashes are salted per process, which made this test's training data
    # (and so its outcome) change from run to run
    rng = np.random.default_rng(zlib.crc32(target.encode()))
    for _ in range(passes):
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        Li = np.repeat(TARGETS[target](d)[:, None], 3, axis=1)
        guide.update(records(n, Li, pdf=np.full(n, 1 / (4 * np.pi)), p=rng.random((n, 3)), wo=d))
    guide.end_training()
    assert guide.built and guide.stats["builds"] == 2
    return guide


def _query(n):
    z = dr.zeros(mi.Vector3f, n)
    return Query(p=mi.Point3f(dr.full(mi.Float, 0.5, n), 0.5, 0.5), n=z, wi=z)


@pytest.mark.parametrize("distribution", ["radiance", "full"])
@pytest.mark.parametrize("target", list(TARGETS))
def test_trained_guide_passes_chi2_on_the_sphere(target, distribution):
    guide = trained_guide(target, distribution)

    def sample(u2):
        return guide.sample(_query(dr.width(u2)), u2, mi.Bool(True))

    def pdf(wo):
        return guide.pdf(_query(dr.width(wo)), wo, mi.Bool(True))

    # 4M samples, not 1M: these targets put ~99% of the mass in a few cells, so most of the 2048 bins
    # expect a handful of samples and at 1M the χ² statistic ran high for an exact sampler (p-values
    # over 20 trainings averaged 0.24 instead of 0.5; at 10M they looked uniform)
    assert_sphere_sampler(sample, pdf, label=f"{target}/{distribution}", res=64, ires=4, sample_count=4_000_000)
    # the guide learned the target: its pdf is highest where the radiance (or its sqrt) peaks
    d = np.array(ppg.square_to_dir_np(np.random.default_rng(0).random((20000, 2))))
    p = np.array(pdf(mi.Vector3f(d.T.astype(np.float32))))
    L = TARGETS[target](d)
    assert np.corrcoef(p, L if distribution == "radiance" else np.abs(L))[0, 1] > 0.5


def test_chi2_helper_rejects_a_sampler_whose_pdf_is_wrong():
    """The helper must be able to fail: a uniform sampler reported with a cosine-weighted pdf."""
    from helpers.chi2 import check_sphere_sampler

    def sample(u2):
        return mi.warp.square_to_uniform_sphere(u2), dr.full(mi.Float, 1 / (4 * np.pi), dr.width(u2))

    def wrong_pdf(wo):
        return dr.maximum(wo.z, 0.0) / np.pi

    accepted, test = check_sphere_sampler(sample, wrong_pdf, sample_count=200_000, res=32)
    assert not accepted and test.pdf_mismatch > 0.5
