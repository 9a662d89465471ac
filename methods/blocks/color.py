"""Luminance of linear RGB. Two weightings are in use, and each method keeps the one its authors use:

* :data:`REC709`, the Y row of the linear Rec. 709 / sRGB to XYZ matrix (Mitsuba's ``luminance`` and
  that of Mitsuba 0.5, which the PPG and variance-aware PPG code run on): PPG's iteration variances;
* :data:`REC601_LUMA`, the Rec. 601 luma weights that tiny-cuda-nn's relative-L2-luminance loss uses,
  which the neural radiance cache of DF's code trains with: DF's NRC loss.

They differ by up to 0.09 per channel, so exchanging them would change those methods' results.
"""
from __future__ import annotations

REC709 = (0.212671, 0.715160, 0.072169)
REC601_LUMA = (0.299, 0.587, 0.114)


def luminance(rgb, weights=REC709):
    """Weighted sum over the last axis of ``rgb`` (NumPy array or torch tensor, (..., 3))."""
    r, g, b = weights
    return r * rgb[..., 0] + g * rgb[..., 1] + b * rgb[..., 2]
