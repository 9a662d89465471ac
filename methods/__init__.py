"""Registry of guiding methods: name -> class, default overrides and a one-line description.

Imports are lazy, so a PT or PPG run never imports PyTorch. Adding a method to the benchmark is one
module in this package and one entry in ``REGISTRY``; the contract tests, ``methods: all`` in the
configs and ``make thresholds`` pick it up from here. A *variant* is an entry naming an existing class
with different defaults (VAPG is PPG with the variance-aware target), never a subclass.
"""
from __future__ import annotations

import difflib
import importlib
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Entry:
    target: str                              # "module:Class"
    defaults: dict = field(default_factory=dict)  # config overrides that make this entry what it is
    about: str = ""


REGISTRY: dict[str, Entry] = {
    "pt": Entry("methods.pt:PathTracing", {}, "unguided path tracing, the baseline"),
    "ppg": Entry("methods.ppg:PPG", {}, "practical path guiding: SD-trees of incident radiance (Müller et al. 2017)"),
    "vapg": Entry("methods.ppg:PPG", {"distribution": "full"},
                  "variance-aware path guiding: SD-trees of the pixel-relative second moment (Rath et al. 2020)"),
    "df-l": Entry("methods.df:DistributionFactorization", {},
                  "distribution factorization, linear bins, with radiance cache (Figueiredo et al. 2025)"),
    "df-n": Entry("methods.df:DistributionFactorization", {"interpolation": "nearest"},
                  "distribution factorization, nearest bins, with radiance cache"),
    "df-l-nc": Entry("methods.df:DistributionFactorization", {"radiance_cache": False},
                     "distribution factorization, linear bins, no radiance cache"),
    "npm": Entry("methods.npm:NeuralParametricMixtures", {},
                 "neural parametric mixtures: 8 network-predicted vMF lobes (Dong et al. 2023)"),
    "nis": Entry("methods.nis:NeuralImportanceSampling", {},
                 "neural importance sampling: piecewise-quadratic coupling flows on the sphere (Müller et al. 2019)"),
}


class UnknownMethodError(KeyError):
    def __str__(self):
        return self.args[0]


def names() -> list[str]:
    return list(REGISTRY)


def _import(target: str, name: str):
    module, cls = target.split(":", 1)
    try:
        return getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError) as exc:
        raise UnknownMethodError(f"cannot import method '{name}': {exc}") from None


def get(name: str):
    """The Guide class registered as ``name`` (imported on first use), or a ``module:Class`` path, so
    a method can be tried from a config before it is registered."""
    if name not in REGISTRY and ":" in name:
        return _import(name, name)
    if name not in REGISTRY:
        close = difflib.get_close_matches(name, REGISTRY, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise UnknownMethodError(f"unknown method '{name}'; registered: {', '.join(REGISTRY)}{hint}")
    return _import(REGISTRY[name].target, name)


def defaults(name: str) -> dict:
    """The config overrides that define registry entry ``name`` ({} for a ``module:Class`` path)."""
    return dict(REGISTRY[name].defaults) if name in REGISTRY else {}


def create(name: str, overrides: dict | None = None):
    """Instantiate method ``name`` with the registry defaults, then ``overrides`` (unknown keys fail).
    The instance's ``name`` is the registry name, so a variant reports as itself."""
    cls = get(name)
    guide = cls(**{**defaults(name), **(overrides or {})})
    guide.name = name
    return guide
