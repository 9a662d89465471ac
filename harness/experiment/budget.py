"""Budgets: which pass comes next, and its size, under an spp or a time budget; the cell's clock.

The same plan for every method: training passes until the training share of the budget is spent,
then render passes. With an spp budget the training share is ``round(fraction * passes)`` passes;
with a time budget (:class:`TimeBudget`) a pass starts only when its predicted cost fits.
"""
from __future__ import annotations

import time

import numpy as np


def pass_sizes(spp_per_pass: int) -> list[int]:
    """The pass sizes a time budget plans with: powers of two up to ``spp_per_pass``, and that size."""
    sizes = [s for s in (2 ** k for k in range(int(spp_per_pass).bit_length())) if s <= spp_per_pass]
    return sizes if sizes[-1] == spp_per_pass else sizes + [int(spp_per_pass)]


class TimeBudget:
    """Plans the passes of a time budget so that a cell ends on its budget, not up to a pass past it.

    Two phases, training (until ``training_fraction * seconds``) and rendering (until ``seconds``).
    A pass is started only if its predicted cost fits in what is left of the phase; it is shrunk by
    powers of two (down to 1 spp) to fill the remainder. The prediction for a pass of ``s`` spp is a
    least-squares fit ``a + b*s`` (a, b >= 0) over the phase's last passes, proportional to ``s``
    while they all had one size. The first pass of a phase, with nothing measured yet, is a 1-spp
    probe, and no pass is more than twice the largest one measured in its phase (the sizes ramp up
    1, 2, 4, ...): a guide's cost is not linear in spp (a neural guide's small passes are its fixed
    costs, its optimizer steps start once a pass has records enough for a batch), so a line through
    1- and 2-spp passes can underestimate a 16-spp pass several times over, and one such pass took a
    DF cell's training to 75 % of a 10 s budget set for 30 %. When not even a 1-spp pass fits, one
    is still run if more than half of it fits (the cell then ends at most half a 1-spp pass away from
    the target, on either side); otherwise the phase ends. Costs are wall seconds of whole passes,
    guide updates included, so the same rule holds for every method whatever its split between
    tracing and learning.
    """
    WINDOW = 4  # passes a prediction looks back at: a guide's cost drifts as it grows (PPG's trees)

    def __init__(self, seconds: float, training_fraction: float, trains: bool, spp_per_pass: int):
        self.seconds = float(seconds)
        self.training_seconds = float(training_fraction) * self.seconds if trains else 0.0
        self.sizes = pass_sizes(spp_per_pass)
        self.costs = {True: [], False: []}  # training? -> [(spp, seconds)]

    def predict(self, training: bool, spp: int) -> float | None:
        seen = self.costs[training][-self.WINDOW:]
        if not seen:
            return None
        s = np.array([c[0] for c in seen], dtype=float)
        t = np.array([c[1] for c in seen], dtype=float)
        if len(set(s)) < 2:
            return float(t.mean() / s.mean() * spp)
        b, a = np.polyfit(s, t, 1)
        if b < 0:  # noise: fall back to the mean rate
            return float(t.sum() / s.sum() * spp)
        if a < 0:
            b, a = float((s * t).sum() / (s * s).sum()), 0.0  # least squares through the origin
        return float(a + b * spp)

    def next_pass(self, elapsed: float, training: bool) -> int | None:
        """spp of the next pass of the phase (``training`` or rendering), or None: the phase is over."""
        end = self.training_seconds if training else self.seconds
        left = end - elapsed
        if left <= 0:
            return None
        if not self.costs[training]:
            return 1  # probe
        largest = max(c[0] for c in self.costs[training])
        for spp in reversed(self.sizes):
            if spp <= 2 * largest and self.predict(training, spp) <= left:
                return spp
        return 1 if self.predict(training, 1) < 2 * left else None

    def record(self, training: bool, spp: int, seconds: float) -> None:
        self.costs[training].append((int(spp), float(seconds)))


class Clock:
    """Wall clock that only runs inside ``with clock:`` blocks, Dr.Jit synchronised at both ends."""

    def __init__(self):
        self.elapsed = 0.0

    def __enter__(self):
        import drjit as dr
        dr.sync_thread()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        import drjit as dr
        dr.sync_thread()
        self.elapsed += time.perf_counter() - self._t0
        return False


class Schedule:
    """Which pass comes next, as :mod:`harness.experiment.cell` describes: training passes, then render
    passes. With an spp budget a fixed count of ``spp_per_pass`` passes, the first
    ``round(fraction * passes)`` training; with a time budget, :class:`TimeBudget` sizes every pass."""

    def __init__(self, exp, timed: bool, trains: bool):
        self.exp, self.timed = exp, timed
        if timed:
            self.plan = TimeBudget(exp.budget, exp.training_fraction, trains, exp.spp_per_pass)
        else:
            self.n_passes = int(exp.budget) // exp.spp_per_pass
            self.n_train_passes = int(round(exp.training_fraction * self.n_passes)) if trains else 0

    def next_pass(self, n_pass: int, elapsed: float, still_training: bool):
        """(training?, spp) of the next pass, or None when an spp budget is spent. Under a time budget
        a render pass comes back as (False, None): its size is planned by :meth:`render_pass_spp`."""
        if self.timed:
            spp = self.plan.next_pass(elapsed, True) if still_training else None
            return spp is not None, spp
        if n_pass >= self.n_passes:
            return None
        return n_pass < self.n_train_passes, self.exp.spp_per_pass

    def render_pass_spp(self, elapsed: float) -> int | None:
        """spp of the next render pass under a time budget, or None: the budget is spent."""
        return self.plan.next_pass(elapsed, False)

    def record(self, training: bool, spp: int, seconds: float) -> None:
        """A finished pass's cost, from which a time budget predicts the next ones."""
        if self.timed:
            self.plan.record(training, spp, seconds)
