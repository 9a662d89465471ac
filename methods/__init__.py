"""Registry of guiding methods: name -> "module:Class" plus default overrides.

Imports are lazy, so a PT or PPG run never imports PyTorch. Adding a method is one module in this
package and one line in ``REGISTRY``; the contract tests iterate over it.
"""
from __future__ import annotations

import difflib
import importlib

REGISTRY: dict[str, tuple[str, dict]] = {
    "pt": ("methods.pt:PathTracing", {}),
    "ppg": ("methods.ppg:PPG", {}),
    "vapg": ("methods.ppg:VAPG", {}),
    "df-n": ("methods.df:DFN", {}),
    "df-l": ("methods.df:DistributionFactorization", {}),
    "df-l-nc": ("methods.df:DFLNoCache", {}),
}


class UnknownMethodError(KeyError):
    def __str__(self):
        return self.args[0]


def names() -> list[str]:
    return list(REGISTRY)


def get(name: str):
    """The Guide class registered as ``name`` (imported on first use), or a ``module:Class`` path, so
    a method can be tried from a config before it is registered."""
    if name not in REGISTRY and ":" in name:
        module, cls = name.split(":", 1)
        try:
            return getattr(importlib.import_module(module), cls)
        except (ImportError, AttributeError) as exc:
            raise UnknownMethodError(f"cannot import method '{name}': {exc}") from None
    if name not in REGISTRY:
        close = difflib.get_close_matches(name, REGISTRY, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise UnknownMethodError(f"unknown method '{name}'; registered: {', '.join(REGISTRY)}{hint}")
    target, _ = REGISTRY[name]
    module, cls = target.split(":")
    return getattr(importlib.import_module(module), cls)


def create(name: str, overrides: dict | None = None):
    """Instantiate method ``name`` with the registry defaults, then ``overrides`` (unknown keys fail)."""
    cls = get(name)
    params = dict(REGISTRY[name][1]) if name in REGISTRY else {}
    params.update(overrides or {})
    return cls(**params)
