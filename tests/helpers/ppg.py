"""PPG set-ups several test modules share: a guide trained on a built-in scene, frozen passes, forests
shaped by synthetic targets."""
from __future__ import annotations

import numpy as np

from harness.render import loading
from harness.render.tracer import Tracer, TracerConfig
from methods import ppg


def trained(name, res, nee, passes=7, spp=4, alpha=0.5):
    s, _ = loading.load(name, res, res)
    guide = ppg.PPG(bsdf_fraction=alpha)
    t = Tracer(s, TracerConfig(nee=nee, russian_roulette=False), guide)
    for i in range(passes):
        guide.update(t.render_pass(spp, 500 + i, collect=True).records)
    guide.end_training()
    return s, t, guide


def frozen_passes(t, k, spp, seed0=900):
    return np.stack([t.render_pass(spp, seed0 + i).image for i in range(k)]).astype(np.float64)


def trained_forest(seed=0, n_trees=3, hot=((0.8, 0.3), (0.1, 0.9)), n=20000, rho=0.01, rounds=3):
    """Forests shaped by a few reset/splat/build rounds on synthetic targets (bright spots + zeros)."""
    rng = np.random.default_rng(seed)
    f = ppg.DTreeForest.single_node(n_trees).reset(rho)
    for _ in range(rounds):
        tree = rng.integers(0, n_trees, n)
        centre = np.array(hot)[rng.integers(0, len(hot), n)]
        uv = np.clip(centre + rng.normal(0, 0.03, (n, 2)), 0, 0.999999)
        spread = rng.random(n) < 0.2                      # a diffuse floor in part of the domain
        uv[spread] = rng.random((spread.sum(), 2)) * [1.0, 0.5]
        f.splat_nearest(tree, uv, rng.exponential(1.0, n), np.ones(n))
        f.build()
        f = f.reset(rho) if _ < rounds - 1 else f
    return f
