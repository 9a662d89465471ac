"""HDR-FLIP (Andersson et al., "Visualizing Errors in Rendered High Dynamic Range Images", EG 2021):
the perceptual error the DF authors' viewer reports beside relMSE, computed with NVIDIA's
``flip-evaluator`` package.

HDR-FLIP tone-maps both images (ACES) at a range of exposures that it derives from the *reference*
alone, takes LDR-FLIP at each and keeps the per-pixel maximum; so every method of a scene is measured
over the same exposures. 0 is identical, 1 the largest difference; the tables report the mean over
pixels (67 pixels per degree, the package default). Unlike relMSE it is not scale-free noise
statistics: it says how visible the error is, and saturates for very noisy images.

FLIP needs finite, non-negative input. The estimate's NaN/Inf pixels (counted and excluded by
:func:`harness.metrics.image_metrics`) and negative elements are set to 0 here, which FLIP sees as
error, as it should; a non-finite reference is an error.
"""
from __future__ import annotations

import numpy as np

from harness.metrics import MetricInputError


def _rgb(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float32)
    if a.ndim != 3 or a.shape[2] < 3:
        raise MetricInputError(f"{name} must be an (H, W, 3) image, got shape {a.shape}")
    return np.ascontiguousarray(a[..., :3])


def hdr_flip(y, r) -> tuple[float, np.ndarray]:
    """Mean HDR-FLIP of estimate ``y`` against reference ``r`` and the (H, W) per-pixel error map."""
    import flip_evaluator
    y, r = _rgb(y, "estimate"), _rgb(r, "reference")
    if y.shape != r.shape:
        raise MetricInputError(f"estimate {y.shape} and reference {r.shape} differ in shape")
    if not np.all(np.isfinite(r)):
        raise MetricInputError("reference has non-finite values")
    y = np.where(np.isfinite(y), np.maximum(y, 0.0), 0.0).astype(np.float32)
    r = np.maximum(r, 0.0)
    exposures = exposure_range(r)
    if exposures is None:  # a black reference: no exposure range, FLIP is undefined
        return float("nan"), np.zeros(y.shape[:2], np.float32)
    error_map, mean, _ = flip_evaluator.evaluate(r, y, "HDR", applyMagma=False, parameters=exposures)
    return float(mean), np.asarray(error_map, dtype=np.float32).reshape(y.shape[:2])


def exposure_range(r: np.ndarray) -> dict | None:
    """HDR-FLIP's exposures for reference ``r``, or None for a black reference.

    FLIP derives them from the reference's largest and median luminance (c_start from the max,
    c_stop from the median). Where the median is 0 (most of the image black: a small light in the
    dark) that is log(0), and the package ends the whole process rather than raising. So the median
    of the lit pixels stands in for it there; the package itself computes the exposures from a
    three-pixel grey image with the same max and median, so they are its own formulas.
    """
    import flip_evaluator
    lum = r @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    y_max = float(lum.max()) if lum.size else 0.0
    if not y_max > 0.0:
        return None
    y_med = float(np.median(lum))
    if not y_med > 0.0:
        y_med = float(np.median(lum[lum > 0.0]))
    grey = np.repeat(np.array([[[y_max], [y_med], [y_med]]], np.float32), 3, axis=2)
    _, _, params = flip_evaluator.evaluate(grey, grey, "HDR", applyMagma=False, computeMeanError=False)
    return {k: params[k] for k in ("startExposure", "stopExposure", "numExposures")}
