"""PPG's learned BSDF-selection probability α: one logit per S-tree leaf, trained with Adam.

Kept apart from the trees because it is an optional per-leaf state of its own (``selection: learned``)
with its own optimiser; the guide copies it along S-tree splits (:meth:`SelectionAdam.take`) and
uploads :meth:`SelectionAdam.alpha` per leaf.
"""
from __future__ import annotations

import numpy as np


class SelectionAdam:
    """One logit θ per S-tree leaf (α = σ(θ), θ₀ = 0), trained with Adam on PPG's KL (or variance) loss.

    Mini-batches in "rounds": the records of a pass are grouped by leaf, and round r takes
    the r-th chunk of every leaf at once, so each leaf gets ceil(n_leaf/2) steps on pairs of records
    (one step once the accumulated weight exceeds 1). Deviation: at most ``max_steps`` rounds per pass;
    a leaf with more records than 2·max_steps takes proportionally larger chunks. State persists across
    iterations and is copied to both children of a split (:meth:`take`)."""
    LR, BETA1, BETA2, EPS, L2, THETA_MAX = 0.01, 0.9, 0.999, 1e-8, 0.01, 20.0
    # α in [2e-9, 1 - 2e-9]: α > 0 keeps BSDF sampling in the mixture, which must cover the D-trees' holes
    ALPHA_MIN = 2e-9

    def __init__(self, n_trees: int, loss: str = "kl", max_steps: int = 256):
        self.exponent = 1.0 if loss == "kl" else 2.0
        self.max_steps = max_steps
        self.theta, self.m, self.v = np.zeros(n_trees), np.zeros(n_trees), np.zeros(n_trees)
        self.t = np.zeros(n_trees, np.int64)
        self.grad, self.acc = np.zeros(n_trees), np.zeros(n_trees)   # mini-batch Σ g·w and Σ w

    FIELDS = ("theta", "m", "v", "t", "grad", "acc")

    def take(self, source: np.ndarray) -> None:
        for name in self.FIELDS:
            setattr(self, name, getattr(self, name)[source].copy())

    @classmethod
    def sigmoid(cls, theta):
        return np.clip(1.0 / (1.0 + np.exp(-theta)), cls.ALPHA_MIN, 1.0 - cls.ALPHA_MIN)

    def alpha(self) -> np.ndarray:
        return self.sigmoid(self.theta)

    def train(self, leaf, product, p_bsdf, p_guide, pdf, weight) -> int:
        """Records (their nearest leaf, product P > 0, p_b, p_g at wo, the pdf that drew wo, weight);
        returns the number of Adam steps taken."""
        n_trees = len(self.theta)
        counts = np.bincount(leaf, minlength=n_trees)
        order = np.argsort(leaf, kind="stable")
        rank = np.empty(len(leaf), np.int64)
        rank[order] = np.arange(len(leaf)) - (np.cumsum(counts) - counts)[leaf[order]]
        steps = np.minimum((counts + 1) // 2, self.max_steps)
        chunk = rank * steps[leaf] // np.maximum(counts[leaf], 1)
        by = np.lexsort((leaf, chunk))
        bounds = np.searchsorted(chunk[by], np.arange(int(chunk.max(initial=-1)) + 2))
        taken = 0
        for c in range(len(bounds) - 1):
            idx = by[bounds[c]:bounds[c + 1]]
            lf, th = leaf[idx], self.theta[leaf[idx]]
            a = self.sigmoid(th)
            q = a * p_bsdf[idx] + (1 - a) * p_guide[idx]
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                r = (product[idx] / q) ** self.exponent
                g = -r * (p_bsdf[idx] - p_guide[idx]) / pdf[idx] * a * (1 - a) + self.L2 * th
            w = np.where(np.isfinite(g), weight[idx], 0.0)
            self.grad += np.bincount(lf, weights=np.where(w > 0, g, 0.0) * w, minlength=n_trees)
            self.acc += np.bincount(lf, weights=w, minlength=n_trees)
            s = np.nonzero(self.acc > 1)[0]
            if len(s):
                self._adam(s)
                taken += len(s)
        return taken

    def _adam(self, s) -> None:
        g = self.grad[s] / self.acc[s]
        self.t[s] += 1
        self.m[s] = self.BETA1 * self.m[s] + (1 - self.BETA1) * g
        self.v[s] = self.BETA2 * self.v[s] + (1 - self.BETA2) * g * g
        lr = self.LR * np.sqrt(1 - self.BETA2 ** self.t[s]) / (1 - self.BETA1 ** self.t[s])
        self.theta[s] = np.clip(self.theta[s] - lr * self.m[s] / (np.sqrt(self.v[s]) + self.EPS),
                                -self.THETA_MAX, self.THETA_MAX)
        self.grad[s], self.acc[s] = 0.0, 0.0
