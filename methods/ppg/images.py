"""Image-space parts of PPG: vapg's smoothed pixel estimate and the combinations of iteration images.

:func:`pixel_estimate` is the I_px that divides vapg's ``full`` target (VAR's three rounds of a
clamp-to-edge box sum, :func:`box_sum`, of half-width :func:`pixel_filter_half_width`).
:func:`combination_weights` weights the runner's image groups for PPG's ``combination`` option, with
:func:`iteration_variance` as the per-group variance estimate.
"""
from __future__ import annotations

import math

import numpy as np

from methods.blocks.color import REC709, luminance


def box_sum(a: np.ndarray, half_width: int, axis: int) -> np.ndarray:
    """Sum over the window [i - W, i + W] along ``axis`` with clamp-to-edge borders (cumulative sums)."""
    pad = [(0, 0)] * a.ndim
    pad[axis] = (half_width + 1, half_width)
    c = np.cumsum(np.pad(a, pad, mode="edge"), axis=axis)
    n = a.shape[axis]
    hi = np.take(c, np.arange(2 * half_width + 1, 2 * half_width + 1 + n), axis=axis)
    lo = np.take(c, np.arange(n), axis=axis)
    return hi - lo


def pixel_filter_half_width(image: np.ndarray) -> int:
    """W of :func:`pixel_estimate`: wider where many pixels are black (their estimate needs neighbours)."""
    f_black = float(np.mean(np.all(image == 0, axis=2)))
    b = 1.0 / (math.sqrt(1.0 - f_black) + 1e-3)
    return max(1, min(int(3 * b), min(image.shape[:2]) - 1))


def pixel_estimate(image: np.ndarray, floor: float = 1e-3) -> np.ndarray:
    """VAR's smoothed pixel estimate I_px of an (H, W, 3) mean image: three rounds of a separable box
    sum of half-width W = max(1, min(int(3b), min(H, W) - 1)), b = 1/(sqrt(1 - f_black) + 1e-3)
    (f_black: share of pixels with all channels exactly 0), normalised by (2W+1)^-6, plus 1e-3."""
    image = np.asarray(image, np.float64)
    w = pixel_filter_half_width(image)
    out = image
    for _ in range(3):
        out = box_sum(box_sum(out, w, 0), w, 1)   # columns, then rows
    return out * float(2 * w + 1) ** -6 + floor


def iteration_variance(group) -> float:
    """PPG's per-sample variance σ̂²_k of one iteration's image: the sum over pixels of
    min(lum(Σx² - (Σx)²/N), 10^4), divided by n_pixels·(N - 1); NaN when N < 2."""
    if group.moments is None or group.spp < 2:
        return float("nan")
    s1, s2 = np.asarray(group.moments[0], np.float64), np.asarray(group.moments[1], np.float64)
    per_pixel = np.minimum(luminance(s2 - s1 * s1 / group.spp, REC709), 1e4)
    return float(per_pixel.sum() / (per_pixel.size * (group.spp - 1)))


def combination_weights(groups, mode: str):
    """Weights of the runner's image groups (one per iteration, the frozen render passes last) for
    PPG's combinations; None means the harness's equal-weight accumulation (``all``).

    ``discard``: the last group alone. ``inversevar``: the last <= 4 groups weighted by N_k/σ̂²_k (the
    minimum-variance weights of iteration means); ``inversevar_code``: by 1/σ̂²_k as the PPG code does.
    Groups with N < 2 or a non-finite variance get weight 0; if none is left, the last groups are
    weighted by their spp."""
    if mode == "all" or not groups:
        return None
    weights = np.zeros(len(groups))
    if mode == "discard":
        weights[-1] = 1.0
        return weights.tolist()
    last = np.arange(len(groups))[-4:]
    n = np.array([groups[i].spp for i in last], np.float64)
    var = np.array([iteration_variance(groups[i]) for i in last])
    ok = np.isfinite(var) & (var >= 0)
    score = np.where(ok, (n if mode == "inversevar" else 1.0) / np.maximum(np.where(ok, var, 1.0), 1e-300), 0.0)
    if not ok.any():
        score = n
    weights[last] = score / score.sum()
    return weights.tolist()
