"""Image error metrics and aggregation over runs (pure NumPy, float64).

Definitions:

* **relMSE** (headline number): for every valid per-channel element,
  ``e = (y - r)**2 / (r**2 + eps)`` with ``eps = 0.01`` (radiance squared);
  the largest ``floor(0.001 * M)`` of the ``M`` valid elements are dropped and
  the rest are averaged.  The untrimmed mean is reported beside it.
  ``eps`` keeps the denominator >= 0.01, so a black reference element needs no
  special case.  Trimming 0.1 % of elements keeps a few fireflies from
  dominating a comparison while leaving ordinary noise untouched.
* **MSE**: mean of ``(y - r)**2`` over valid elements, absolute units.
* **MAPE**: mean of ``|y - r| / (|r| + 0.01)`` over valid elements, as a
  fraction (not a percentage).
* **Validity**: a non-finite reference is an error.  Estimate pixels with a NaN
  (or else an Inf) channel are counted and excluded, and the record's
  ``status`` says so, so a method never gains from producing NaN/Inf silently.
* **Aggregation**: every metric is computed per run, then summarised over runs
  (mean, sample std, standard error, t-based 95 % half-width, median, min,
  max).  Across scenes, use the geometric mean of ratios of means.
* **Paired ratios** (:func:`paired_log_ratio`): methods of one experiment share
  their seeds, so per-seed ratios relMSE_a(s) / relMSE_b(s) are paired; they
  are summarised on the log scale (geometric mean ratio, 95 % Student-t
  interval of the mean log-ratio).
* **Reference floor** (:func:`reference_floor`): a reference rendered as two
  independent halves A, B (ref = (A + B) / 2) estimates its own relMSE as the
  trimmed mean of ``((A - B) / 2)**2 / (ref**2 + eps)``; every method's relMSE
  contains it.

Images are used at native scale: no tone mapping or normalisation, because
``eps`` has units and relMSE is therefore scale dependent on purpose.

Several incompatible "relMSE" definitions exist in public code (eps added to
``r`` or ``r**2``, different eps values, r = 0 treated as 0, trimming by pixel
instead of element, float32 accumulation).  Numbers
from other codebases or papers are therefore not comparable with ours; to
compare, recompute their definition from our saved images.

HDR-FLIP lives in :mod:`harness.flip`; this module never imports Mitsuba or FLIP.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

EPS = 0.01  # added to r**2 in relMSE (radiance squared)
EPS_MAPE = 0.01  # added to |r| in MAPE (radiance)
TRIM_FRACTION = 0.001  # share of per-channel relMSE values discarded

DEFINITION = (
    "relMSE: per-channel (y−r)²/(r²+0.01), top 0.1 % of per-channel values "
    "discarded; RGB; mean of R runs"
)

STATUS_OK = "ok"
STATUS_NONFINITE = "nonfinite"
STATUS_NO_VALID = "no_valid_pixels"

# Two-sided 95 % Student t quantiles t_{0.975, dof}, used only when SciPy is
# not importable.  Beyond 30 degrees of freedom the normal value is used.
_T975 = {
    1: 12.706204736, 2: 4.302652730, 3: 3.182446305, 4: 2.776445105,
    5: 2.570581836, 6: 2.446911851, 7: 2.364624252, 8: 2.306004135,
    9: 2.262157163, 10: 2.228138852, 11: 2.200985160, 12: 2.178812830,
    13: 2.160368656, 14: 2.144786688, 15: 2.131449546, 16: 2.119905299,
    17: 2.109815578, 18: 2.100922040, 19: 2.093024054, 20: 2.085963447,
    21: 2.079613845, 22: 2.073873068, 23: 2.068657610, 24: 2.063898562,
    25: 2.059538553, 26: 2.055529439, 27: 2.051830516, 28: 2.048407142,
    29: 2.045229642, 30: 2.042272456,
}
_Z975 = 1.96


class MetricInputError(ValueError):
    """Input that must not be scored: bad shape/dtype, non-finite reference."""


# ---------------------------------------------------------------------------
# Input checks and validity pass
# ---------------------------------------------------------------------------

def _as_image(a, name: str) -> np.ndarray:
    """Return ``a`` as a float64 (H, W, 3) array or raise MetricInputError."""
    a = np.asarray(a)
    # bool/complex/object arrays have no meaning as radiance; reject them
    # instead of letting NumPy coerce them.
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise MetricInputError(f"{name} has unsupported dtype {a.dtype}; expected a real float array")
    if a.ndim != 3 or a.shape[2] != 3:
        raise MetricInputError(f"{name} has shape {a.shape}; expected (H, W, 3) RGB")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise MetricInputError(f"{name} has shape {a.shape}; the image is empty")
    # Convert before any arithmetic: float16/float32 sums lose the precision
    # that differences of nearly equal images need.
    return a.astype(np.float64, copy=False)


def _check_inputs(y, r) -> tuple[np.ndarray, np.ndarray]:
    y = _as_image(y, "estimate y")
    r = _as_image(r, "reference r")
    if y.shape != r.shape:
        raise MetricInputError(f"shape mismatch: estimate y {y.shape} vs reference r {r.shape}")
    n_bad_ref = int(r.size - np.count_nonzero(np.isfinite(r)))
    if n_bad_ref:
        # An invalid reference is never scored: every number against it would be meaningless.
        raise MetricInputError(
            f"reference r has {n_bad_ref} non-finite element(s) (NaN or Inf); refusing to score"
        )
    return y, r


def _classify_pixels(y: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Return (valid-pixel mask, n_nan_pixels, n_inf_pixels) for an (H, W, 3) estimate.

    A pixel with any NaN channel is a NaN pixel, even if another channel is
    Inf, so each pixel is counted once.
    """
    nan_px = np.isnan(y).any(axis=2)
    inf_px = np.isinf(y).any(axis=2) & ~nan_px
    valid = ~(nan_px | inf_px)
    return valid, int(np.count_nonzero(nan_px)), int(np.count_nonzero(inf_px))


# ---------------------------------------------------------------------------
# Trimming
# ---------------------------------------------------------------------------

def trim_count(m: int, trim_fraction: float = TRIM_FRACTION) -> int:
    """Number of largest values dropped from ``m`` values: floor(trim_fraction * m).

    Done in exact integer arithmetic: the float product can land just below
    an integer (``0.57 * 100 == 56.99999999999999``), and the count must not
    depend on rounding.  The fraction is read as the decimal the caller wrote
    (``Fraction(repr(...))``), so the default gives exactly ``m // 1000``.
    """
    m = int(m)
    if m < 0:
        raise MetricInputError(f"element count must be >= 0, got {m}")
    frac = _trim_fraction_exact(trim_fraction)
    return (m * frac.numerator) // frac.denominator


def _trim_fraction_exact(trim_fraction) -> Fraction:
    frac = Fraction(repr(float(trim_fraction)))
    if not (0 <= frac < 1):
        raise MetricInputError(f"trim_fraction must be in [0, 1), got {trim_fraction}")
    return frac


def trimmed_mean(values, trim_fraction: float = TRIM_FRACTION) -> float:
    """Mean of ``values`` after dropping the largest ``trim_count(M, trim_fraction)``.

    ``values`` is flattened and must be finite (callers remove invalid
    elements first).  Uses an O(M) ``np.partition``
    instead of a sort; ties do not matter because the sum of the smallest
    M - n values is the same whichever tied value is dropped.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    m = v.size
    if m == 0:
        raise MetricInputError("trimmed_mean of an empty array")
    if not np.all(np.isfinite(v)):
        raise MetricInputError("trimmed_mean needs finite values; remove invalid elements first")
    n_trim = trim_count(m, trim_fraction)
    keep = m - n_trim  # >= 1 because trim_fraction < 1
    if n_trim == 0:
        return float(np.sum(v) / m)
    # After partitioning at keep-1, the first keep entries are the smallest.
    kept = np.partition(v, keep - 1)[:keep]
    return float(np.sum(kept) / keep)


# ---------------------------------------------------------------------------
# Per-image metrics
# ---------------------------------------------------------------------------

def image_metrics(
    y,
    r,
    eps: float = EPS,
    eps_mape: float = EPS_MAPE,
    trim_fraction: float = TRIM_FRACTION,
) -> dict:
    """All per-run metrics of estimate ``y`` against reference ``r`` (both (H, W, 3)).

    Returns the per-run record (relMSE, untrimmed relMSE, MSE, MAPE, counts, status); FLIP is
    :func:`harness.flip.hdr_flip`.  Metrics are computed over valid pixels only;
    ``status`` is "ok", "nonfinite" (some pixels excluded) or
    "no_valid_pixels" (every metric NaN).  Raises MetricInputError for a bad
    shape/dtype, mismatched shapes or a non-finite reference.
    """
    if not (eps > 0 and eps_mape > 0):
        # eps = 0 would divide by zero on black reference elements.
        raise MetricInputError(f"eps and eps_mape must be > 0, got {eps}, {eps_mape}")
    _trim_fraction_exact(trim_fraction)  # validate early, even with no valid pixels
    y, r = _check_inputs(y, r)

    valid, n_nan, n_inf = _classify_pixels(y)
    n_valid = int(np.count_nonzero(valid))
    finite_y = np.isfinite(y)
    record = {
        "eps": float(eps),
        "eps_mape": float(eps_mape),
        "trim_fraction": float(trim_fraction),
        "n_pixels": int(y.shape[0] * y.shape[1]),
        "n_valid_pixels": n_valid,
        "n_nan_pixels": n_nan,
        "n_inf_pixels": n_inf,
        # -Inf is reported as an Inf pixel, not as a negative element.
        "n_negative_elements_y": int(np.count_nonzero(finite_y & (y < 0))),
        "n_negative_elements_r": int(np.count_nonzero(r < 0)),
    }

    if n_valid == 0:
        nan = float("nan")
        record.update(relmse=nan, relmse_untrimmed=nan, mse=nan, mape=nan,
                      n_trimmed=0, status=STATUS_NO_VALID)
        return _ordered(record)

    # Boolean indexing on the pixel mask keeps whole pixels: (N_V, 3) elements.
    yv = y[valid].ravel()
    rv = r[valid].ravel()
    m = yv.size
    diff = yv - rv
    sq = diff * diff

    rel = sq / (rv * rv + eps)
    record.update(
        relmse=trimmed_mean(rel, trim_fraction),
        relmse_untrimmed=float(np.sum(rel) / m),
        mse=float(np.sum(sq) / m),
        mape=float(np.sum(np.abs(diff) / (np.abs(rv) + eps_mape)) / m),
        n_trimmed=trim_count(m, trim_fraction),
        status=STATUS_OK if n_nan + n_inf == 0 else STATUS_NONFINITE,
    )
    return _ordered(record)


_RECORD_KEYS = (
    "relmse", "relmse_untrimmed", "mse", "mape",
    "eps", "eps_mape", "trim_fraction", "n_trimmed",
    "n_pixels", "n_valid_pixels", "n_nan_pixels", "n_inf_pixels",
    "n_negative_elements_y", "n_negative_elements_r", "status",
)


def _ordered(record: dict) -> dict:
    """Fix the key order so JSON rows read the same for every run."""
    return {k: record[k] for k in _RECORD_KEYS}


# ---------------------------------------------------------------------------
# Aggregation over runs and scenes
# ---------------------------------------------------------------------------

def t975(dof: int) -> float:
    """Two-sided 95 % Student t quantile with ``dof`` degrees of freedom."""
    if dof < 1:
        raise MetricInputError(f"degrees of freedom must be >= 1, got {dof}")
    try:
        from scipy.stats import t as student_t
    except ImportError:
        return _T975.get(dof, _Z975)
    return float(student_t.ppf(0.975, dof))


def aggregate(values) -> dict:
    """Summarise one metric's per-run values m_1..m_R.

    Returns R, mean, std (sample, ddof=1), se = std/sqrt(R), ci95 (t-based
    95 % half-width), median, min and max.  With R = 1 the spread values are
    NaN, never 0, so a single run cannot look noise-free.  NaN run values are
    not skipped: they propagate, and the caller's status flags explain them.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    n = int(v.size)
    if n == 0:
        raise MetricInputError("aggregate needs at least one run value")
    mean = float(np.sum(v) / n)
    if n >= 2:
        std = float(np.sqrt(np.sum((v - mean) ** 2) / (n - 1)))
        se = std / math.sqrt(n)
        ci95 = t975(n - 1) * se
    else:
        std = se = ci95 = float("nan")
    return {
        "R": n,
        "mean": mean,
        "std": std,
        "se": se,
        "ci95": ci95,
        "median": float(np.median(v)),
        "min": float(np.min(v)),
        "max": float(np.max(v)),
    }


def paired_log_ratio(values, baselines) -> dict:
    """Paired per-run ratios ``values[i] / baselines[i]`` (run i of both: the same seed), on the log scale.

    With d_i = ln(values[i]) - ln(baselines[i]) over R pairs: ``log_mean`` = mean(d),
    ``log_std`` = sample std (ddof=1), ``log_ci95`` = t_{0.975, R-1} · log_std / sqrt(R);
    ``ratio`` = exp(log_mean) (the geometric mean of the ratios) and the 95 % interval of the
    ratio is [``lo``, ``hi``] = exp(log_mean ∓ log_ci95). ``within_noise`` is True when that
    interval contains 1 (the t-interval of the mean log-ratio contains 0), i.e. the two are not
    distinguishable at 95 % with these runs. With R = 1 the spread, the interval and
    ``within_noise`` are NaN / None: one pair says nothing about the noise. Raises MetricInputError
    on empty or mismatched input and on non-positive or non-finite entries (drop those pairs
    first, and say so).
    """
    d = _log_ratios(values, baselines, "paired_log_ratio")
    n = int(d.size)
    mean = float(np.sum(d) / n)
    nan = float("nan")
    if n >= 2:
        std = float(np.sqrt(np.sum((d - mean) ** 2) / (n - 1)))
        half = t975(n - 1) * std / math.sqrt(n)
        lo, hi = math.exp(mean - half), math.exp(mean + half)
        within = bool(mean - half <= 0.0 <= mean + half)
    else:
        std = half = lo = hi = nan
        within = None
    return {"R": n, "ratio": math.exp(mean), "lo": lo, "hi": hi, "log_mean": mean, "log_std": std,
            "log_ci95": half, "within_noise": within}


def reference_floor(half_a, half_b, eps: float = EPS, trim_fraction: float = TRIM_FRACTION) -> float:
    """The reference's own relMSE, estimated from two independent half references A and B.

    The reference is ref = (A + B) / 2 (equal spp in each half, independent seeds). Since
    Var(ref) = Var(A - B) / 4 for independent halves, ``((A - B) / 2)**2`` is an unbiased
    per-element estimate of E[(ref - truth)**2]; divided by ``ref**2 + eps`` and trimmed like
    relMSE (per-channel elements, the largest ``trim_count(M)`` dropped), it estimates how much
    the reference's noise adds to every method's relMSE: for an estimate y independent of the
    reference, E[relMSE(y, ref)] ≈ relMSE(y, truth) + floor. A method whose relMSE is within a
    small factor of the floor is measured against the reference's noise, not the truth.

    Both halves must be finite (H, W, 3) arrays of one shape (MetricInputError otherwise).
    """
    if not eps > 0:
        raise MetricInputError(f"eps must be > 0, got {eps}")
    a = _as_image(half_a, "half reference A")
    b = _as_image(half_b, "half reference B")
    if a.shape != b.shape:
        raise MetricInputError(f"shape mismatch: half reference A {a.shape} vs B {b.shape}")
    n_bad = int(a.size + b.size - np.count_nonzero(np.isfinite(a)) - np.count_nonzero(np.isfinite(b)))
    if n_bad:
        raise MetricInputError(f"half references have {n_bad} non-finite element(s); refusing to score")
    ref = 0.5 * (a + b)
    half_diff = 0.5 * (a - b)
    return trimmed_mean(half_diff * half_diff / (ref * ref + eps), trim_fraction)


def geometric_mean_ratio(values, baselines) -> float:
    """Geometric mean over scenes of values[i] / baselines[i].

    Both arguments are per-scene means (e.g. mean relMSE of a method and of
    the baseline).  A geometric mean of ratios is used because relMSE scales
    differ by orders of magnitude between scenes; an arithmetic mean would be
    dominated by the hardest scene.  Raises MetricInputError on empty or
    mismatched input and on non-positive or non-finite entries.
    """
    return float(np.exp(np.mean(_log_ratios(values, baselines, "geometric_mean_ratio"))))


def _log_ratios(values, baselines, who: str) -> np.ndarray:
    """ln(values) - ln(baselines) elementwise, float64; both must be equally long, finite and > 0."""
    v = np.asarray(values, dtype=np.float64).ravel()
    b = np.asarray(baselines, dtype=np.float64).ravel()
    if v.size == 0 or v.size != b.size:
        raise MetricInputError(
            f"need equally many values and baselines (>= 1), got {v.size} and {b.size}"
        )
    for name, a in (("values", v), ("baselines", b)):
        if not np.all(np.isfinite(a) & (a > 0)):
            raise MetricInputError(f"{who}: all {name} must be finite and > 0")
    return np.log(v) - np.log(b)
