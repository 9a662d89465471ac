"""Unit tests for harness/metrics.py: metrics.md section 10, M1-M15 (FLIP tests M16/M17 live elsewhere)."""

import math
import sys

import numpy as np
import pytest

from harness import metrics
from harness.metrics import (
    DEFINITION,
    EPS,
    EPS_MAPE,
    TRIM_FRACTION,
    MetricInputError,
    aggregate,
    geometric_mean_ratio,
    image_metrics,
    trim_count,
    trimmed_mean,
)

REL = 1e-12
METRIC_KEYS = ("relmse", "relmse_untrimmed", "mse", "mape")
RECORD_KEYS = {
    "relmse", "relmse_untrimmed", "mse", "mape", "eps", "eps_mape", "trim_fraction",
    "n_trimmed", "n_pixels", "n_valid_pixels", "n_nan_pixels", "n_inf_pixels",
    "n_negative_elements_y", "n_negative_elements_r", "status",
}


def approx(x, rel=REL):
    return pytest.approx(x, rel=rel, abs=0)


def pixel(*rgb):
    return np.array(rgb, dtype=np.float64).reshape(1, 1, 3)


def random_pair(shape=(40, 40, 3), seed=0):
    rng = np.random.default_rng(seed)
    r = rng.gamma(0.5, 1.0, size=shape)  # heavy-ish tail, includes dark values
    y = r + rng.normal(0.0, 0.3, size=shape) * (r + 0.05)
    return y, r


# --- constants and record --------------------------------------------------

def test_constants_and_definition():
    assert (EPS, EPS_MAPE, TRIM_FRACTION) == (0.01, 0.01, 0.001)
    assert DEFINITION == (
        "relMSE: per-channel (y−r)²/(r²+0.01), top 0.1 % of per-channel values discarded; "
        "RGB; mean of R runs"
    )


def test_record_keys_and_plain_python_types():
    y, r = random_pair()
    rec = image_metrics(y.astype(np.float32), r.astype(np.float32))
    assert set(rec) == RECORD_KEYS
    for k in METRIC_KEYS + ("eps", "eps_mape", "trim_fraction"):
        assert type(rec[k]) is float, k
    for k in ("n_trimmed", "n_pixels", "n_valid_pixels", "n_nan_pixels", "n_inf_pixels",
              "n_negative_elements_y", "n_negative_elements_r"):
        assert type(rec[k]) is int, k
    assert rec["status"] == "ok"
    assert rec["n_pixels"] == rec["n_valid_pixels"] == 1600
    assert rec["n_trimmed"] == 4800 // 1000
    assert (rec["eps"], rec["eps_mape"], rec["trim_fraction"]) == (0.01, 0.01, 0.001)


def test_negative_elements_counted():
    r = np.ones((2, 2, 3))
    r[0, 0, 0] = -0.5
    y = np.ones((2, 2, 3))
    y[1, 1, :] = -0.1
    y[0, 1, 2] = -np.inf  # an Inf pixel, not a negative element
    rec = image_metrics(y, r)
    assert rec["n_negative_elements_y"] == 3
    assert rec["n_negative_elements_r"] == 1
    assert rec["n_inf_pixels"] == 1
    assert rec["status"] == "nonfinite"


# --- M1 - M4: hand-computable single images --------------------------------

def test_m1_identical_images_are_exactly_zero():
    rng = np.random.default_rng(1)
    r = rng.uniform(0.0, 5.0, size=(16, 16, 3))
    rec = image_metrics(r.copy(), r)
    for k in METRIC_KEYS:
        assert rec[k] == 0.0, k
    assert rec["status"] == "ok"


def test_m2_one_pixel():
    rec = image_metrics(pixel(2, 1, 1), pixel(1, 1, 1))
    assert rec["relmse"] == approx(1 / 3.03)
    assert rec["relmse"] == approx(0.330033003300330)
    assert rec["relmse_untrimmed"] == approx(1 / 3.03)
    assert rec["mse"] == approx(1 / 3)
    assert rec["mape"] == approx(0.330033003300330)
    assert rec["n_trimmed"] == 0


def test_m3_black_reference_is_not_special_cased():
    rec = image_metrics(pixel(0.1, 0.1, 0.1), pixel(0, 0, 0))
    assert rec["relmse"] == approx(1.0)  # SimpleImageIO / DF rel_mse would give 0
    assert rec["relmse_untrimmed"] == approx(1.0)
    assert rec["mape"] == approx(10.0)
    assert rec["mse"] == approx(0.01)


def test_m4_bright_pixel():
    rec = image_metrics(pixel(11, 11, 11), pixel(10, 10, 10))
    assert rec["relmse"] == approx(1 / 100.01)
    assert rec["relmse"] == approx(0.00999900009999, rel=1e-11)  # 1/100.01 written out to 12 digits
    assert rec["mape"] == approx(1 / 10.01)
    assert rec["mape"] == approx(0.0999000999000999)
    assert rec["mse"] == approx(1.0)


# --- M5 - M7: trimming ------------------------------------------------------

def test_m5_trimming_unit_is_per_channel_element():
    r = np.ones((1, 334, 3))
    y = np.ones((1, 334, 3))
    y[0, 10, 1] = 11.0
    y[0, 200, 2] = 2.0
    rec = image_metrics(y, r)
    assert rec["n_trimmed"] == 1
    assert rec["relmse_untrimmed"] == approx(100 / 1002)
    assert rec["relmse_untrimmed"] == approx(0.0998003992015968)
    assert rec["relmse"] == approx((1 / 1.01) / 1001)
    assert rec["relmse"] == approx(9.89109900000989e-4)
    assert rec["mse"] == approx(101 / 1002)
    assert rec["mse"] == approx(0.100798403193613)
    assert rec["mape"] == approx((11 / 1.01) / 1002)
    assert rec["mape"] == approx(0.0108693504080947)


@pytest.mark.parametrize("m, expected", [
    (0, 0), (999, 0), (1000, 1), (1999, 1), (2000, 2), (1280 * 720 * 3, 2764),
])
def test_m6_trim_count(m, expected):
    assert trim_count(m) == expected
    assert trim_count(m, TRIM_FRACTION) == m // 1000


def test_m6_trim_count_through_image_metrics():
    r = np.ones((1, 333, 3))  # M = 999
    assert image_metrics(r + 1, r)["n_trimmed"] == 0
    r = np.ones((2, 500, 3))  # M = 3000
    assert image_metrics(r + 1, r)["n_trimmed"] == 3


def test_trim_count_is_integer_safe_for_other_fractions():
    # 0.57 * 100 == 56.99999999999999 in floating point; the floor must still be 57.
    assert math.floor(0.57 * 100) == 56
    assert trim_count(100, 0.57) == 57
    assert trim_count(10**18 + 999, 0.001) == 10**15  # exact far beyond float precision
    assert trim_count(1000, 0.0) == 0
    with pytest.raises(MetricInputError, match="trim_fraction"):
        trim_count(1000, 1.0)
    with pytest.raises(MetricInputError, match="trim_fraction"):
        trim_count(1000, -0.1)


def test_m7_ties():
    r = np.ones((40, 40, 3))
    rec = image_metrics(2 * r, r)
    assert rec["n_trimmed"] == 4
    assert rec["relmse"] == approx(1 / 1.01)
    assert rec["relmse_untrimmed"] == approx(1 / 1.01)


def test_trimming_removes_dominating_outlier():
    r = np.ones((10, 100, 3))  # M = 3000, n_trim = 3
    y = r * 1.1
    clean = image_metrics(y, r)["relmse"]
    y_fly = y.copy()
    y_fly[3, 7, 0] = 1e4  # one firefly element
    rec = image_metrics(y_fly, r)
    assert rec["relmse_untrimmed"] > 1000 * clean  # the firefly dominates the plain mean
    # Trimmed: 3 largest dropped (the firefly and two 0.01/1.01 ties) from 3000 equal-ish values.
    assert rec["relmse"] == approx(clean)
    assert rec["relmse"] == approx((1.1 - 1.0) ** 2 / 1.01)


def test_trimmed_mean_matches_sort_reference():
    rng = np.random.default_rng(7)
    v = rng.pareto(1.5, size=12345)
    n = 12345 // 1000
    expected = np.sort(v)[: v.size - n].sum() / (v.size - n)
    assert trimmed_mean(v, 0.001) == approx(expected)
    assert trimmed_mean(v, 0.0) == approx(v.mean())
    assert trimmed_mean([5.0], 0.001) == 5.0
    with pytest.raises(MetricInputError, match="empty"):
        trimmed_mean([], 0.001)
    with pytest.raises(MetricInputError, match="finite"):
        trimmed_mean([1.0, np.nan], 0.001)


# --- M8 - M11: validity and bad input ---------------------------------------

def test_m8_nonfinite_pixels_excluded_and_flagged():
    r = np.ones((2, 2, 3))
    y = r.copy()
    y[0, 1, 1] = np.nan
    y[1, 0, 0] = np.inf
    rec = image_metrics(y, r)
    assert rec["n_nan_pixels"] == 1
    assert rec["n_inf_pixels"] == 1
    assert rec["n_valid_pixels"] == 2
    assert rec["n_pixels"] == 4
    assert rec["status"] == "nonfinite"
    for k in METRIC_KEYS:
        assert rec[k] == 0.0, k


def test_m8_excluded_pixels_do_not_enter_denominator():
    r = np.ones((2, 2, 3))
    y = r.copy()
    y[0, 0, :] = 2.0  # valid, error 1/1.01 per channel
    y[1, 1, 2] = np.nan
    rec = image_metrics(y, r)
    assert rec["n_valid_pixels"] == 3
    assert rec["relmse"] == approx(3 * (1 / 1.01) / 9)  # M = 9, not 12
    assert rec["mse"] == approx(3 / 9)


def test_m8_nan_and_inf_in_one_pixel_counts_once_as_nan():
    r = np.ones((2, 2, 3))
    y = r.copy()
    y[0, 0, 0] = np.nan
    y[0, 0, 2] = -np.inf
    rec = image_metrics(y, r)
    assert (rec["n_nan_pixels"], rec["n_inf_pixels"], rec["n_valid_pixels"]) == (1, 0, 3)
    assert rec["status"] == "nonfinite"


def test_m9_no_valid_pixels():
    r = np.ones((3, 4, 3))
    y = np.full_like(r, np.nan)
    rec = image_metrics(y, r)
    assert rec["status"] == "no_valid_pixels"
    assert rec["n_nan_pixels"] == 12
    assert rec["n_valid_pixels"] == 0
    assert rec["n_trimmed"] == 0
    for k in METRIC_KEYS:
        assert math.isnan(rec[k]), k


@pytest.mark.parametrize("n_bad", [1, 3])
def test_m10_invalid_reference_raises_with_count(n_bad):
    r = np.ones((4, 4, 3))
    r.reshape(-1)[: n_bad - 1] = np.nan
    r[3, 3, 2] = np.inf if n_bad > 1 else np.nan  # Inf counts as non-finite too
    with pytest.raises(MetricInputError, match=rf"\b{n_bad} non-finite"):
        image_metrics(np.ones_like(r), r)


@pytest.mark.parametrize("y_shape, r_shape, pattern", [
    ((4, 4, 3), (4, 5, 3), "shape mismatch"),
    ((4, 4, 2), (4, 4, 2), r"\(4, 4, 2\).*expected \(H, W, 3\)"),
    ((4, 4, 4), (4, 4, 4), r"\(4, 4, 4\).*expected \(H, W, 3\)"),
    ((4, 4), (4, 4), r"expected \(H, W, 3\)"),
    ((4, 4, 3), (4, 4, 4), "reference r has shape"),
    ((0, 4, 3), (0, 4, 3), "empty"),
])
def test_m11_bad_shapes_raise(y_shape, r_shape, pattern):
    with pytest.raises(MetricInputError, match=pattern):
        image_metrics(np.ones(y_shape), np.ones(r_shape))


def test_bad_dtype_and_eps_raise():
    r = np.ones((2, 2, 3))
    with pytest.raises(MetricInputError, match="dtype"):
        image_metrics(r.astype(bool), r)
    with pytest.raises(MetricInputError, match="eps"):
        image_metrics(r, r, eps=0.0)
    assert issubclass(MetricInputError, ValueError)


# --- M12 - M14: invariances and precision -----------------------------------

def test_m12_scale_with_eps():
    y, r = random_pair(seed=3)
    a = image_metrics(10 * y, 10 * r, eps=1.0)
    b = image_metrics(y, r, eps=0.01)
    assert a["n_trimmed"] == b["n_trimmed"] == 4
    assert a["relmse"] == approx(b["relmse"])
    assert a["relmse_untrimmed"] == approx(b["relmse_untrimmed"])
    # Without rescaling eps the value changes: relMSE is not scale invariant.
    assert image_metrics(10 * y, 10 * r)["relmse"] != approx(b["relmse"], rel=1e-3)


def test_m13_pixel_permutation_invariance():
    y, r = random_pair(seed=4)
    y[5, 5, 1] = np.nan
    perm = np.random.default_rng(5).permutation(40 * 40)
    yp = y.reshape(-1, 3)[perm].reshape(y.shape)
    rp = r.reshape(-1, 3)[perm].reshape(r.shape)
    a, b = image_metrics(y, r), image_metrics(yp, rp)
    for k in METRIC_KEYS:
        assert a[k] == approx(b[k]), k
    for k in RECORD_KEYS - set(METRIC_KEYS):
        assert a[k] == b[k], k


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_m14_low_precision_inputs_match_float64(dtype):
    y, r = random_pair(seed=6)
    y_lo, r_lo = y.astype(dtype), np.abs(r).astype(dtype)
    a = image_metrics(y_lo, r_lo)
    b = image_metrics(y_lo.astype(np.float64), r_lo.astype(np.float64))
    assert a == b


def test_m14_float64_accumulation_on_large_image():
    r = np.ones((2048, 2048, 3))
    y = np.full_like(r, 1 + 1e-3)
    # No wall-clock bound here: the first 100 MB touched by a fresh process costs seconds of page
    # faults on a small VM (0.7 s warm, 5 s cold on the CI machine), so a timed assertion only
    # measures the machine.  The partition-based trimmed mean keeps it O(M).
    rec = image_metrics(y, r)
    assert rec["n_trimmed"] == 2048 * 2048 * 3 // 1000
    assert rec["relmse"] == approx(1e-6 / 1.01, rel=1e-9)
    assert rec["relmse"] == approx(9.9009901e-7, rel=1e-7)  # 1e-6/1.01 written out to 8 digits
    assert rec["relmse_untrimmed"] == approx(1e-6 / 1.01, rel=1e-9)
    assert rec["mse"] == approx(1e-6, rel=1e-9)
    assert rec["mape"] == approx(1e-3 / 1.01, rel=1e-9)


# --- M15: aggregation over runs ---------------------------------------------

def test_m15_aggregate_four_runs():
    agg = aggregate([1, 2, 3, 4])
    assert set(agg) == {"R", "mean", "std", "se", "ci95", "median", "min", "max"}
    assert agg["R"] == 4
    assert agg["mean"] == approx(2.5)
    assert agg["median"] == approx(2.5)
    assert (agg["min"], agg["max"]) == (1.0, 4.0)
    assert agg["std"] == approx(math.sqrt(5 / 3))
    assert agg["std"] == approx(1.29099444873581)
    assert agg["se"] == approx(0.645497224367903)
    assert agg["ci95"] == approx(2.05426, rel=1e-5)
    assert agg["ci95"] == approx(3.182446305 * 0.645497224367903, rel=1e-9)


def test_m15_single_run_spread_is_nan():
    agg = aggregate([0.25])
    assert agg["R"] == 1
    assert agg["mean"] == agg["median"] == agg["min"] == agg["max"] == 0.25
    for k in ("std", "se", "ci95"):
        assert math.isnan(agg[k]), k


def test_aggregate_empty_raises():
    with pytest.raises(MetricInputError, match="at least one"):
        aggregate([])


def test_aggregate_nan_run_is_not_skipped():
    agg = aggregate([1.0, float("nan"), 3.0])
    assert math.isnan(agg["mean"])


@pytest.mark.parametrize("r_runs, t", [(3, 4.303), (5, 2.776), (10, 2.262)])
def test_t_quantiles_match_spec(r_runs, t):
    assert metrics.t975(r_runs - 1) == approx(t, rel=2e-4)


def test_t_table_fallback_without_scipy(monkeypatch):
    monkeypatch.setitem(sys.modules, "scipy.stats", None)  # makes the import fail
    assert metrics.t975(3) == 3.182446305
    assert metrics.t975(30) == 2.042272456
    assert metrics.t975(31) == 1.96
    agg = aggregate([1, 2, 3, 4])
    assert agg["ci95"] == approx(2.05426, rel=1e-5)


def test_t_table_agrees_with_scipy():
    stats = pytest.importorskip("scipy.stats")
    for dof, t in metrics._T975.items():
        assert t == approx(stats.t.ppf(0.975, dof), rel=1e-8), dof


# --- across scenes ------------------------------------------------------------

def test_geometric_mean_ratio():
    assert geometric_mean_ratio([2.0, 8.0], [1.0, 2.0]) == approx(math.sqrt(8.0))
    assert geometric_mean_ratio([0.5], [0.5]) == approx(1.0)
    # Not the arithmetic mean of ratios (3.0) nor the ratio of sums (10/3).
    assert geometric_mean_ratio([2.0, 8.0], [1.0, 2.0]) != approx(3.0, rel=1e-3)


@pytest.mark.parametrize("values, baselines, pattern", [
    ([1.0, 0.0], [1.0, 1.0], "values must be finite and > 0"),
    ([1.0, 2.0], [-1.0, 1.0], "baselines must be finite and > 0"),
    ([1.0, np.nan], [1.0, 1.0], "values must be finite"),
    ([1.0], [1.0, 2.0], "equally many"),
    ([], [], "equally many"),
])
def test_geometric_mean_ratio_rejects_bad_input(values, baselines, pattern):
    with pytest.raises(MetricInputError, match=pattern):
        geometric_mean_ratio(values, baselines)
