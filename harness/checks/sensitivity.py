"""``python -m harness stress --sensitivity``: how small an error each sampler check of the registry
contract (:mod:`harness.checks.contract`) can see, measured on real fitted guides made wrong on purpose.

A guide is fitted as the contract fits it; its sampler is left alone and the pdf it *reports* (from
``sample`` and from ``pdf`` alike, so pdf(sample) stays consistent) is multiplied by a factor:

* ``scale``: 1 + ε everywhere (a normalisation error: ∫pdf = 1 + ε);
* ``hemisphere``: 1 + ε on the upper hemisphere only (a shape error; ∫pdf = 1 + ε·P(z > 0));
* ``sample-only``: 1 + ε on the pdf ``sample`` returns, ``pdf`` untouched (a sampler and pdf that
  disagree: only the pdf(sample) check looks for this).

For each ε the checks run as the contract runs them (1M samples, 64 x 32 bins, its significance and
tolerances) on ``seeds`` independent draws; a check's power is the share of draws on which it fired.
The deterministic quadrature needs no draws: it fires or it does not. The table gives, per check and
perturbation, the smallest ε detected with at least 95 % power.
"""
from __future__ import annotations

import os

import numpy as np

from harness.files import write_atomic

EPSILONS = (0.001, 0.002, 0.003, 0.005, 0.01, 0.02, 0.05, 0.1, 0.3)
PERTURBATIONS = ("scale", "hemisphere", "sample-only")
CHECKS = ("chi2", "mis-integral", "quadrature", "pdf-of-sample")
POWER = 0.95


def factor(kind: str, wo: np.ndarray, eps: float) -> np.ndarray:
    if kind == "hemisphere":
        return np.where(wo[:, 2] > 0, 1.0 + eps, 1.0)
    return np.full(len(wo), 1.0 + eps)


def draw(guide, fit, seed: int, n: int) -> dict:
    """One draw of what the contract's checks look at: the guide's samples and their pdfs, the pdf
    recomputed at them, and the pdf at as many uniform directions."""
    import mitsuba as mi

    from harness.checks import contract
    rng = np.random.default_rng(seed)
    u2 = mi.Point2f(rng.random((2, n)).astype(np.float32))
    wo, given = guide.sample(contract.query(fit, n), u2, mi.Bool(True))
    again = np.array(guide.pdf(contract.query(fit, n), wo, mi.Bool(True)), np.float64)
    wo, given = np.array(wo, np.float64).T, np.array(given, np.float64)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    values = contract.pdf_at(guide, fit, d)
    return {"wo": wo, "given": given, "again": again, "d": d, "values": values}


def fired(one: dict, kind: str, eps: float) -> dict:
    """Which random checks fire on draw ``one`` with the perturbation applied (thresholds as the contract's)."""
    from harness.checks import contract
    wo, d = one["wo"], one["d"]
    given = one["given"] * factor(kind, wo, eps)
    again = one["again"] * (1.0 if kind == "sample-only" else factor(kind, wo, eps))
    values = one["values"] * (1.0 if kind == "sample-only" else factor(kind, d, eps))
    _, _, p = contract.mixture_chi2(wo, given, d, values)
    mismatch = np.mean(~(np.abs(again - given) <= 1e-4 * given))
    return {"chi2": not p > contract.SIGNIFICANCE, "mis-integral": not abs(contract.pdf_integral(given, values) - 1) < 0.01,
            "pdf-of-sample": not mismatch < 1e-3}


def quadrature_fires(guide, fit, wo, given, kind: str, eps: float) -> bool:
    from harness.checks import contract
    if kind == "sample-only":   # the quadrature integrates pdf(), which this perturbation leaves alone
        eps = 0.0
    integral, _ = contract.pdf_quadrature(lambda d: contract.pdf_at(guide, fit, d) * factor(kind, d, eps), wo,
                                          given * factor(kind, wo, eps))
    return not abs(integral - 1) < contract.QUADRATURE_TOLERANCE


def measure(method: str, target: str = "two-lights", seeds: int = 20, n: int = 1_000_000) -> list[dict]:
    """Rows (method, perturbation, ε, check, power) for one registered method fitted as the contract fits it."""
    import methods
    from harness.checks import contract
    from harness.render import loading
    fit = contract.Fit(loading.load("cornell-box", 8, 8)[0], target)   # the contract's box
    guide = contract.fitted(methods.create(method), fit)
    draws = [draw(guide, fit, 1000 + s, n) for s in range(seeds)]
    rows = []
    for kind in PERTURBATIONS:
        for eps in EPSILONS:
            hits = [fired(x, kind, eps) for x in draws]
            for check in ("chi2", "mis-integral", "pdf-of-sample"):
                rows.append({"method": method, "perturbation": kind, "eps": eps, "check": check,
                             "power": float(np.mean([h[check] for h in hits]))})
            rows.append({"method": method, "perturbation": kind, "eps": eps, "check": "quadrature",
                         "power": float(quadrature_fires(guide, fit, draws[0]["wo"], draws[0]["given"], kind, eps))})
        rows.append({"method": method, "perturbation": kind, "eps": 0.0, "check": "false alarms",
                     "power": float(np.mean([any(fired(x, kind, 0.0).values()) for x in draws]))})
    return rows


def smallest_detected(rows: list[dict]) -> dict:
    """(method, perturbation, check) -> the smallest ε of :data:`EPSILONS` detected with power >= 95 %,
    every larger ε detected too (None: not within the range)."""
    out = {}
    keys = {(r["method"], r["perturbation"], r["check"]) for r in rows if r["check"] in CHECKS}
    for key in keys:
        power = {r["eps"]: r["power"] for r in rows if (r["method"], r["perturbation"], r["check"]) == key}
        found = None
        for eps in sorted(power, reverse=True):
            if power[eps] < POWER:
                break
            found = eps
        out[key] = found
    return out


def run_sensitivity(method_names=("ppg", "npm", "df-l"), out: str | None = None, seeds: int = 20) -> str:
    import pandas as pd

    from harness.experiment import config
    out = os.path.abspath(out or os.path.join(config.ROOT, "results", "stress"))
    os.makedirs(out, exist_ok=True)
    rows = []
    for method in method_names:
        rows += measure(method, seeds=seeds)
        print(f"  sensitivity: {method} measured", flush=True)
    write_atomic(os.path.join(out, "sensitivity.csv"), pd.DataFrame(rows).to_csv(index=False))
    best = smallest_detected(rows)
    lines = ["# Sensitivity of the contract's sampler checks", "",
             f"Smallest relative pdf error detected with >= {POWER:.0%} power ({seeds} draws of 1M samples; ε in "
             f"{', '.join(f'{e:g}' for e in EPSILONS)}; '–': not detected up to {EPSILONS[-1]:g}).", "",
             "| method | perturbation | " + " | ".join(CHECKS) + " | false alarms at ε = 0 |", "|---|---|" + "---|" * (len(CHECKS) + 1)]
    for method in method_names:
        for kind in PERTURBATIONS:
            cells = [best.get((method, kind, c)) for c in CHECKS]
            alarms = next(r["power"] for r in rows if (r["method"], r["perturbation"], r["check"], r["eps"]) ==
                          (method, kind, "false alarms", 0.0))
            lines.append(f"| {method} | {kind} | " + " | ".join("–" if c is None else f"{c:.1%}" for c in cells)
                         + f" | {alarms:.0%} |")
    write_atomic(os.path.join(out, "sensitivity.md"), "\n".join(lines) + "\n")
    return out
