"""Unit tests for the paired-ratio interval and the reference floor in harness/metrics.py."""

import math

import numpy as np
import pytest

from harness.metrics import EPS, MetricInputError, paired_log_ratio, reference_floor, trimmed_mean


def approx(x, rel=1e-12):
    return pytest.approx(x, rel=rel, abs=0)


# --- paired log-ratio interval ---------------------------------------------------------------------

def test_paired_log_ratio_hand_computed_five_seeds():
    # log-ratios 0.1 .. 0.5: mean 0.3, sample variance 0.1/4 = 0.025, se = sqrt(0.025/5) = sqrt(0.005);
    # t_{0.975, 4} = 2.776445; half-width = 2.776445 * 0.0707107 = 0.196324
    d = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    base = np.array([1.0, 2.0, 0.5, 4.0, 0.1])  # the baseline's scale cancels: only the pairs matter
    out = paired_log_ratio(base * np.exp(d), base)
    assert out["R"] == 5
    assert out["log_mean"] == approx(0.3)
    assert out["log_std"] == approx(math.sqrt(0.025))
    assert out["log_ci95"] == approx(2.776445105 * math.sqrt(0.005), rel=1e-8)
    assert out["log_ci95"] == approx(0.196324, rel=1e-5)
    assert out["ratio"] == approx(math.exp(0.3))
    assert out["ratio"] == approx(1.349859, rel=1e-6)
    assert out["lo"] == approx(math.exp(0.3 - 0.196324), rel=1e-5) and out["lo"] == approx(1.109242, rel=1e-5)
    assert out["hi"] == approx(math.exp(0.3 + 0.196324), rel=1e-5) and out["hi"] == approx(1.642672, rel=1e-5)
    assert out["within_noise"] is False  # the interval [1.109, 1.643] excludes 1


def test_paired_log_ratio_within_noise_and_pairing_matters():
    # per-seed ratios 1.1, 0.9, 1.05, 0.95, 1.0: mean log-ratio ~ 0, interval contains 1
    base = np.array([0.2, 0.4, 0.1, 0.3, 0.25])
    out = paired_log_ratio(base * np.array([1.1, 0.9, 1.05, 0.95, 1.0]), base)
    assert out["within_noise"] is True and out["lo"] < 1 < out["hi"]
    # a consistent 5 % gain is resolved when paired, although the seeds' own spread is large (x4)
    out = paired_log_ratio(0.95 * base * np.array([1.001, 0.999, 1.0, 1.002, 0.998]), base)
    assert out["within_noise"] is False and out["hi"] < 1
    # identical per-seed values: a degenerate interval at exactly 1, which contains 1
    out = paired_log_ratio(base, base)
    assert (out["ratio"], out["lo"], out["hi"], out["within_noise"]) == (1.0, 1.0, 1.0, True)


def test_paired_log_ratio_one_pair_has_no_interval():
    out = paired_log_ratio([0.2], [0.1])
    assert out["R"] == 1 and out["ratio"] == approx(2.0)
    assert all(math.isnan(out[k]) for k in ("lo", "hi", "log_std", "log_ci95"))
    assert out["within_noise"] is None


@pytest.mark.parametrize("values, baselines, pattern", [
    ([1.0, 0.0], [1.0, 1.0], "values must be finite and > 0"),
    ([1.0, 2.0], [np.nan, 1.0], "baselines must be finite and > 0"),
    ([1.0], [1.0, 2.0], "equally many"),
    ([], [], "equally many"),
])
def test_paired_log_ratio_rejects_bad_input(values, baselines, pattern):
    with pytest.raises(MetricInputError, match=pattern):
        paired_log_ratio(values, baselines)


# --- reference floor ----------------------------------------------------------------------------------

def test_reference_floor_hand_computed_pixel():
    # A = 2, B = 0: ref = 1, ((A - B)/2)^2 = 1, floor = 1 / (1 + 0.01)
    a = np.full((1, 1, 3), 2.0)
    b = np.zeros((1, 1, 3))
    assert reference_floor(a, b) == approx(1 / 1.01)
    assert reference_floor(b, a) == approx(1 / 1.01)  # symmetric
    assert reference_floor(a, a) == 0.0  # identical halves: no measured noise


def test_reference_floor_of_gaussian_halves_is_the_reference_variance():
    """Halves with independent Gaussian noise of std sigma each: ref = (A+B)/2 has variance
    sigma^2/2 = Var(A-B)/4, so the floor must be E[sigma^2/2 / (r^2 + eps)] within a few %
    (trimming the top 0.1 % of a chi-square(1) removes ~1.3 %)."""
    rng = np.random.default_rng(11)
    shape = (300, 300, 3)
    r = rng.uniform(0.5, 2.0, size=shape)
    sigma = 0.05
    a = r + rng.normal(0.0, sigma, size=shape)
    b = r + rng.normal(0.0, sigma, size=shape)
    expected = float(np.mean(sigma ** 2 / 2 / (r ** 2 + EPS)))
    floor = reference_floor(a, b)
    assert floor == pytest.approx(expected, rel=0.03)
    # and it estimates the reference's true relMSE against the noise-free r
    ref = 0.5 * (a + b)
    assert floor == pytest.approx(trimmed_mean((ref - r) ** 2 / (ref ** 2 + EPS)), rel=0.03)
    # float32 halves (as rendered) give the same value
    assert reference_floor(a.astype(np.float32), b.astype(np.float32)) == pytest.approx(floor, rel=1e-5)


def test_reference_floor_trims_like_relmse_and_rejects_bad_input():
    a = np.ones((10, 100, 3))  # M = 3000: the 3 largest elements are dropped
    b = np.ones((10, 100, 3))
    b[0, 0, 0] = 1e4  # one firefly in one half
    assert reference_floor(a, b) == 0.0
    with pytest.raises(MetricInputError, match="shape mismatch"):
        reference_floor(np.ones((2, 2, 3)), np.ones((2, 3, 3)))
    bad = np.ones((2, 2, 3))
    bad[0, 0, 1] = np.inf
    with pytest.raises(MetricInputError, match="1 non-finite"):
        reference_floor(np.ones((2, 2, 3)), bad)
