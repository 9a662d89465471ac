"""HDR-FLIP (harness.flip): the package's own numbers where its automatic exposures are defined, and no
process exit where they are not (flip-evaluator ends the process on a reference with a black median)."""
from __future__ import annotations

import numpy as np
import pytest

from harness.flip import exposure_range, hdr_flip


def _hdr(seed, shape=(24, 32, 3)):
    rng = np.random.default_rng(seed)
    return (rng.lognormal(0.0, 1.5, shape)).astype(np.float32)


def test_same_as_the_package_where_its_exposures_are_defined():
    import flip_evaluator
    r, y = _hdr(0), _hdr(1)
    ours, error_map = hdr_flip(y, r)
    theirs = flip_evaluator.evaluate(r, y, "HDR", applyMagma=False)[1]
    assert ours == pytest.approx(theirs, rel=1e-5) and 0 < ours < 1
    assert error_map.shape == r.shape[:2] and float(error_map.mean()) == pytest.approx(ours, rel=1e-4)
    assert hdr_flip(r, r)[0] == 0.0


def test_black_and_mostly_black_references_do_not_end_the_process():
    black = np.zeros((16, 16, 3), np.float32)
    assert exposure_range(black) is None
    mean, error_map = hdr_flip(_hdr(2, (16, 16, 3)), black)
    assert np.isnan(mean) and not error_map.any()
    lamp = black.copy()
    lamp[3, 4] = 50.0  # median luminance 0: the lit pixels' median stands in for it
    params = exposure_range(lamp)
    assert params["startExposure"] <= params["stopExposure"]
    mean, _ = hdr_flip(lamp + 0.01, lamp)
    assert 0 < mean < 1


def test_non_finite_and_negative_estimates_count_as_error_not_poison():
    r = _hdr(3)
    y = r.copy()
    y[0, 0] = np.nan
    y[1, 1] = -5.0
    mean, error_map = hdr_flip(y, r)
    assert np.isfinite(mean) and np.all(np.isfinite(error_map)) and error_map[0, 0] > 0
    with pytest.raises(ValueError, match="non-finite"):
        hdr_flip(r, np.full_like(r, np.inf))
