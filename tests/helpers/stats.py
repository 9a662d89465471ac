"""Statistical criteria shared by the unbiasedness tests.

An estimate is K independent passes (distinct seeds). For every channel of the image mean, and for
every channel of every B×B pixel block, we take the mean over passes and its standard error from the
spread between passes (so correlation inside a pass is accounted for), and compare with a reference
(an analytic value with SE 0, or a high-spp native render with its own SE):

    z = (mean_ours - mean_ref) / sqrt(se_ours² + se_ref²)

Pass criteria: |z| < Z_MEAN for the three image-mean channels, and at most BLOCK_FRACTION of the block
channels with |z| > 3 (a Gaussian would give 0.27 %; path-tracing noise is heavy-tailed, so we allow
a few per cent, as measured for native itself). Fixed seeds make every run identical.
"""
from __future__ import annotations

import numpy as np

Z_MEAN = 3.5
BLOCK_FRACTION = 0.05


def pass_stats(passes: np.ndarray, block: int):
    """passes: (K, H, W, 3) -> (image mean (3,), its SE (3,), block means (..., 3), their SEs)."""
    k = passes.shape[0]
    means = passes.reshape(k, -1, 3).mean(axis=1)
    h, w = passes.shape[1] // block * block, passes.shape[2] // block * block
    blocks = passes[:, :h, :w].reshape(k, h // block, block, w // block, block, 3).mean(axis=(2, 4))
    se = lambda x: x.std(axis=0, ddof=1) / np.sqrt(k)  # noqa: E731
    return means.mean(axis=0), se(means), blocks.mean(axis=0), se(blocks)


def compare(ours: np.ndarray, ref: np.ndarray, block: int = 8) -> dict:
    """z statistics of ours (K passes) against ref (passes of a reference)."""
    m_o, s_o, b_o, bs_o = pass_stats(ours, block)
    m_r, s_r, b_r, bs_r = pass_stats(ref, block)
    z = (m_o - m_r) / np.sqrt(s_o ** 2 + s_r ** 2)
    zb = (b_o - b_r) / np.sqrt(bs_o ** 2 + bs_r ** 2 + 1e-30)
    return {"z_mean": z, "block_outlier_fraction": float(np.mean(np.abs(zb) > 3)),
            "mean_ours": m_o, "mean_ref": m_r}


def assert_unbiased(ours, ref, block: int = 8, label: str = ""):
    r = compare(ours, ref, block)
    assert np.all(np.abs(r["z_mean"]) < Z_MEAN), f"{label}: image-mean z {r['z_mean']} ({r['mean_ours']} vs {r['mean_ref']})"
    assert r["block_outlier_fraction"] <= BLOCK_FRACTION, f"{label}: {r['block_outlier_fraction']:.3f} of blocks |z|>3"
    return r
