"""What the report page shows of an image, below the report layer: the tone map, its automatic
exposure, and where images differ most (the crops). The sweep chooses the learned-distribution
view's probe pixels with the same function before any cell runs (:mod:`harness.experiment.probes`),
so it lives here and not in :mod:`harness.report.page`."""
from __future__ import annotations

import numpy as np

N_CROPS = 3


def _colour():
    """colour-science, imported without its side effect: its import switches NumPy to 1.13-style
    printing, which pandas' CSV writer follows, so runs.csv and table.csv came out at 12 digits after a
    page was drawn and at full precision otherwise (a published folder's tables differed from their
    regeneration)."""
    options = np.get_printoptions()
    import colour
    np.set_printoptions(**options)
    return colour


def tonemap(image: np.ndarray, scale: float) -> np.ndarray:
    """Linear RGB times ``scale`` -> 8-bit sRGB (colour-science's sRGB encoding), clipped to [0, 1]."""
    colour = _colour()
    x = np.clip(np.nan_to_num(image[..., :3] * scale, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    return np.round(colour.cctf_encoding(x, function="sRGB") * 255.0).astype(np.uint8)


def auto_scale(reference: np.ndarray) -> float:
    """The exposure at stop 0: the reference's 99.5th percentile of luminance maps to white."""
    lum = reference[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    p = float(np.percentile(lum[np.isfinite(lum)], 99.5)) if np.isfinite(lum).any() else 1.0
    return 1.0 / p if p > 0 else 1.0


def crop_size(height: int, width: int) -> int:
    """The side of the page's crops: a quarter of the image's short side, at least 8 pixels."""
    return max(8, min(height, width) // 4)


def choose_crops(images: list, size: int, n: int = N_CROPS) -> list:
    """Up to ``n`` non-overlapping ``size``-square windows (x, y) where the images (H, W, 3 in [0, 1])
    differ most: the largest sums of the per-pixel standard deviation across images."""
    if len(images) < 2:
        return []
    spread = np.std(np.stack(images), axis=0).mean(axis=-1)
    h, w = spread.shape
    size = min(size, h, w)
    integral = np.pad(spread, ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    sums = integral[size:, size:] - integral[:-size, size:] - integral[size:, :-size] + integral[:-size, :-size]
    out = []
    for _ in range(n):
        y, x = np.unravel_index(int(np.argmax(sums)), sums.shape)
        if not np.isfinite(sums[y, x]) or sums[y, x] <= 0:
            break
        out.append((int(x), int(y)))
        sums[max(0, y - size + 1):y + size, max(0, x - size + 1):x + size] = -np.inf  # no overlap
    return out
