"""Experiment configs: one YAML file names scenes, methods, a budget and the tracer settings of a sweep.

Everything is validated before any rendering starts; a problem is one ``UserError`` line naming the
key (with the closest valid one), and nothing in the results folder is touched. Keys:

``name``           experiment name, results go to ``results/<name>/`` (default: the file's name)
``preset``         ``paper`` (the DF paper's comparison: 6 scattering events, no NEE, no RR, BSDF
                   fraction 0.3, 10 runs) or ``practical`` (NEE with MIS, RR, 3 runs); explicit keys win
``scenes``         built-in names or Mitsuba 3 XML paths (relative to the config file)
``methods``        registry names (``pt``), ``module:Class`` paths, or mappings
                   ``{method: NAME, label: LABEL, config: {overrides}}``
``budget``         exactly one of ``{spp: N}`` or ``{seconds: S}``
``training_fraction``  share of the budget spent training (default 0.33 of spp, 0.30 of time)
``runs``, ``base_seed``  seeds base_seed .. base_seed + runs - 1, one independent run each (``n_runs`` = runs);
                   a method's own randomness is seeded from its run's seed by the runner, so a
                   method config may not set ``seed``
``width``, ``height``, ``scale``  resolution (default: the scene's own, times ``scale``)
``spp_per_pass``   samples per pixel of one pass (a power of two avoids recompiles)
``tracer``         ``TracerConfig`` overrides (max_scattering_events, nee, russian_roulette, ...)
``method_defaults``  overrides given to every method whose Config has the key (e.g. the preset's
                   ``bsdf_fraction``); methods without it ignore it, recorded in the resolved config
``metrics``        ``reference_spp``, ``checkpoints_spp``, ``checkpoints_seconds`` (time budgets: 10
                   log-spaced times from budget/100 by default), ``references``
                   (optional ``{scene: path.exr}`` to use given references instead of rendering),
                   ``save_snapshots`` (also write the running image at each checkpoint as EXR),
                   ``probes`` (``[[x, y], ...]``: pixels added to the learned-distribution view's own),
                   ``probe_view`` (default true: that view, :mod:`harness.experiment.probes`),
                   ``probe_spp`` (its reference's paths per cell of the square)
``variant``        Mitsuba variant (default: automatic)
``executor``       ``local`` (default: cells one after another in this process) or ``ray`` (one Ray task
                   per cell, see :mod:`harness.experiment.ray_executor`); as a mapping ``{type: ray, address: ...,
                   cpus_per_cell: N}``. It never changes a cell's key or result, only where it runs
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import json
import os

from harness.errors import UserError

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the checkout

PRESETS = {
    "paper": {"runs": 10, "tracer": {"max_scattering_events": 6, "nee": False, "russian_roulette": False},
              "method_defaults": {"bsdf_fraction": 0.3}},
    "practical": {"runs": 3, "tracer": {"max_scattering_events": 6, "nee": True, "russian_roulette": True}},
}
TOP_KEYS = {"name", "preset", "scenes", "methods", "budget", "training_fraction", "runs", "n_runs", "base_seed", "width",
            "height", "scale", "spp_per_pass", "tracer", "method_defaults", "metrics", "variant", "executor"}
METRIC_KEYS = {"reference_spp", "checkpoints_spp", "checkpoints_seconds", "references", "save_snapshots", "probes",
               "probe_view", "probe_spp"}
DEFAULT_TRAINING = {"spp": 0.33, "seconds": 0.30}


@dataclasses.dataclass
class MethodSpec:
    label: str        # column name in tables
    method: str       # registry name or module:Class
    config: dict      # overrides after method_defaults


@dataclasses.dataclass
class Experiment:
    name: str
    scenes: list
    methods: list
    budget_kind: str            # "spp" or "seconds"
    budget: float
    training_fraction: float
    runs: int
    base_seed: int
    width: int | None
    height: int | None
    scale: float
    spp_per_pass: int
    tracer: dict
    method_defaults: dict
    reference_spp: int
    checkpoints_spp: list
    checkpoints_seconds: list
    references: dict
    save_snapshots: bool
    variant: str | None
    source: str = ""
    executor: dict = dataclasses.field(default_factory=lambda: {"type": "local"})  # never part of a cell's key
    # the learned-distribution view (harness.experiment.probes): never part of a cell's key, it
    # changes nothing the cell measures
    probes: list = dataclasses.field(default_factory=list)
    probe_view: bool = True
    probe_spp: int = 64

    def resolved(self) -> dict:
        """The config as run, written next to the results."""
        d = dataclasses.asdict(self)
        d["methods"] = [dataclasses.asdict(m) for m in self.methods]
        return d

    def seeds(self) -> list[int]:
        return [self.base_seed + i for i in range(self.runs)]


def _unknown(keys, allowed, where):
    for key in keys:
        if key not in allowed:
            close = difflib.get_close_matches(key, sorted(allowed), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; valid keys: {', '.join(sorted(allowed))}"
            raise UserError(f"unknown key '{key}' in {where}{hint}")


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_yaml(path: str) -> dict:
    import yaml
    if not os.path.isfile(path):
        raise UserError(f"config file {path} does not exist")
    with open(path) as fh:
        try:
            raw = yaml.safe_load(fh)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            raise UserError(f"YAML syntax error in {path}{where}: {problem}") from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise UserError(f"config {path} must be a mapping of keys to values")
    return raw


def _positive_int(value, key, where, allow_zero=False):
    if isinstance(value, bool) or not isinstance(value, int) or value < (0 if allow_zero else 1):
        raise UserError(f"'{key}' in {where} must be a {'non-negative' if allow_zero else 'positive'} integer, "
                        f"got {value!r}")
    return value


def load(path: str, overrides: dict | None = None) -> Experiment:
    """Read, merge with its preset, and validate an experiment config (no rendering, no writes)."""
    raw = read_yaml(path)
    if overrides:
        raw = _merge(raw, overrides)
    where = os.path.basename(path)
    _unknown(raw, TOP_KEYS, where)
    preset = raw.get("preset", "practical")
    if preset not in PRESETS:
        raise UserError(f"unknown preset '{preset}' in {where}; valid presets: {', '.join(PRESETS)}")
    if "n_runs" in raw:  # the DF code's name for it
        if "runs" in raw:
            raise UserError(f"give one of 'runs' or 'n_runs' in {where}, not both")
        raw = {("runs" if k == "n_runs" else k): v for k, v in raw.items()}
    cfg = _merge(PRESETS[preset], {k: v for k, v in raw.items() if k != "preset"})

    budget = cfg.get("budget")
    if not isinstance(budget, dict) or len(budget) != 1 or next(iter(budget)) not in ("spp", "seconds"):
        raise UserError(f"'budget' in {where} must give exactly one of spp or seconds, e.g. budget: {{spp: 64}}; "
                        f"got {budget!r}")
    kind, amount = next(iter(budget.items()))
    if isinstance(amount, bool) or not isinstance(amount, (int, float)) or amount <= 0:
        raise UserError(f"budget {kind} in {where} must be positive, got {amount!r}")
    frac = cfg.get("training_fraction", DEFAULT_TRAINING[kind])
    if isinstance(frac, bool) or not isinstance(frac, (int, float)) or not 0 <= frac < 1:
        raise UserError(f"'training_fraction' in {where} must be in [0, 1), got {frac!r}")
    runs = _positive_int(cfg.get("runs", 3), "runs", where)
    spp_per_pass = _positive_int(cfg.get("spp_per_pass", 8), "spp_per_pass", where)
    if kind == "spp":
        _positive_int(amount, "budget spp", where)
        if amount % spp_per_pass:
            raise UserError(f"budget spp ({amount}) in {where} must be a multiple of spp_per_pass ({spp_per_pass})")
    for key in ("width", "height"):
        if cfg.get(key) is not None:
            _positive_int(cfg[key], key, where)
    scale = cfg.get("scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or scale <= 0:
        raise UserError(f"'scale' in {where} must be positive, got {scale!r}")

    metrics = cfg.get("metrics", {}) or {}
    _unknown(metrics, METRIC_KEYS, f"{where} metrics")
    folder = os.path.dirname(os.path.abspath(path))
    scenes = cfg.get("scenes")
    if not scenes or not isinstance(scenes, list):
        raise UserError(f"'scenes' in {where} must be a non-empty list of scene names or XML paths")
    scenes = [_scene_path(s, folder) for s in scenes]
    methods = _methods(cfg.get("methods"), where)
    if "seed" in (cfg.get("method_defaults") or {}):
        raise UserError(f"'seed' in method_defaults in {where}: a method's seed is derived from each run's seed "
                        "(base_seed + run), set base_seed instead")
    refs = {k: os.path.join(folder, v) for k, v in (metrics.get("references") or {}).items()}
    exp = Experiment(
        name=str(cfg.get("name") or os.path.splitext(os.path.basename(path))[0]), scenes=scenes, methods=methods,
        budget_kind=kind, budget=amount, training_fraction=float(frac), runs=runs,
        base_seed=_positive_int(cfg.get("base_seed", 0), "base_seed", where, allow_zero=True),
        width=cfg.get("width"), height=cfg.get("height"), scale=float(scale), spp_per_pass=spp_per_pass,
        tracer=dict(cfg.get("tracer") or {}), method_defaults=dict(cfg.get("method_defaults") or {}),
        reference_spp=_positive_int(metrics.get("reference_spp", 4096), "metrics.reference_spp", where),
        checkpoints_spp=_checkpoints(metrics, "checkpoints_spp", amount if kind == "spp" else None, where),
        checkpoints_seconds=(_checkpoints(metrics, "checkpoints_seconds", amount if kind == "seconds" else None, where)
                             if metrics.get("checkpoints_seconds") is not None
                             else default_checkpoints_seconds(amount) if kind == "seconds" else []),
        references=refs, save_snapshots=bool(metrics.get("save_snapshots", False)), variant=cfg.get("variant"),
        source=os.path.abspath(path), executor=_executor(cfg.get("executor"), where),
        probes=probe_pixels(metrics.get("probes"), cfg.get("width"), cfg.get("height"), where),
        probe_view=_flag(metrics.get("probe_view", True), "metrics.probe_view", where),
        probe_spp=_positive_int(metrics.get("probe_spp", 64), "metrics.probe_spp", where))
    _validate_components(exp, where)
    return exp


def _flag(value, key: str, where: str) -> bool:
    if not isinstance(value, bool):
        raise UserError(f"'{key}' in {where} must be true or false, got {value!r}")
    return value


def probe_pixels(value, width, height, where: str) -> list:
    """``metrics.probes``: a list of [x, y] pixels, inside the image where its size is known (the
    sweep checks the others against the scene's own size)."""
    if value is None:
        return []
    if not isinstance(value, list) or not all(
            isinstance(p, list) and len(p) == 2 and all(isinstance(c, int) and not isinstance(c, bool) for c in p)
            for p in value):
        raise UserError(f"'metrics.probes' in {where} must be a list of [x, y] integer pixels, got {value!r}")
    for x, y in value:
        if x < 0 or y < 0 or (width is not None and x >= width) or (height is not None and y >= height):
            size = f"{width or '?'}x{height or '?'}"
            raise UserError(f"'metrics.probes' in {where}: pixel [{x}, {y}] is outside the {size} image")
    return [list(p) for p in value]


EXECUTORS = ("local", "ray")
EXECUTOR_KEYS = {"type", "address", "cpus_per_cell"}


def _executor(value, where: str) -> dict:
    """``executor``: a name or ``{type, address, cpus_per_cell}``, validated."""
    value = {"type": "local"} if value is None else ({"type": value} if isinstance(value, str) else value)
    if not isinstance(value, dict):
        raise UserError(f"'executor' in {where} must be local, ray or a mapping with 'type', got {value!r}")
    _unknown(value, EXECUTOR_KEYS, f"{where} executor")
    out = {"type": value.get("type", "local"), **{k: v for k, v in value.items() if k != "type"}}
    if out["type"] not in EXECUTORS:
        raise UserError(f"unknown executor '{out['type']}' in {where}; valid: {', '.join(EXECUTORS)}")
    if "cpus_per_cell" in out:
        _positive_int(out["cpus_per_cell"], "executor.cpus_per_cell", where)
    if "address" in out and not isinstance(out["address"], str):
        raise UserError(f"'executor.address' in {where} must be a string such as ray://host:10001 or auto")
    return out


def _checkpoints(metrics: dict, key: str, budget, where: str) -> list:
    """The sorted checkpoint list ``metrics[key]``: positive numbers (whole spp), none past the budget."""
    values = metrics.get(key) or []
    whole = key == "checkpoints_spp"
    if not isinstance(values, list) or not all(
            isinstance(v, int if whole else (int, float)) and not isinstance(v, bool) and v > 0 for v in values):
        raise UserError(f"'metrics.{key}' in {where} must be a list of positive {'integers' if whole else 'numbers'}, "
                        f"got {values!r}")
    if budget is not None and values and max(values) > budget:
        raise UserError(f"'metrics.{key}' in {where} has {max(values)}, past the budget of {budget}")
    return sorted(values)


def default_checkpoints_seconds(budget: float, n: int = 10) -> list[float]:
    """``n`` log-spaced snapshot times from budget/100 to the budget, enough to draw relMSE against
    seconds (3 significant digits, so the resolved config stays readable)."""
    import numpy as np
    return [float(f"{t:.3g}") for t in np.geomspace(budget / 100.0, budget, n)]


def _scene_path(spec, folder):
    from harness.render.loading import BUILTIN
    if not isinstance(spec, str):
        raise UserError(f"scene entries must be names or paths, got {spec!r}")
    if spec in BUILTIN:
        return spec
    path = spec if os.path.isabs(spec) else os.path.join(folder, spec)
    if not os.path.exists(path):
        raise UserError(f"unknown scene '{spec}': not a built-in ({', '.join(BUILTIN)}) and no such file")
    return path


def _expand_all(entries, where) -> list:
    """``methods: all``, ``methods: {all: true, except: [...]}`` or an ``all`` entry in the list: every
    registered method (registry order), so a sweep picks up a new method without an edit."""
    import methods
    registered = methods.names()
    if entries == "all":
        return registered
    if isinstance(entries, dict):
        _unknown(entries, {"all", "except"}, f"{where} methods")
        if entries.get("all") is not True:
            raise UserError(f"'methods' in {where} as a mapping must say 'all: true' (optionally with 'except:')")
        skip = entries.get("except") or []
        if not isinstance(skip, list):
            raise UserError(f"'except' of 'methods' in {where} must be a list of method names")
        unknown = [m for m in skip if m not in registered]
        if unknown:
            raise UserError(f"'except' of 'methods' in {where} names unregistered methods {unknown}; "
                            f"registered: {', '.join(registered)}")
        return [m for m in registered if m not in skip]
    if isinstance(entries, list) and "all" in entries:
        named = {e for e in entries if isinstance(e, str) and e != "all"}
        out = []
        for e in entries:
            out.extend([m for m in registered if m not in named] if e == "all" else [e])
        return out
    return entries


def _methods(entries, where) -> list[MethodSpec]:
    entries = _expand_all(entries, where)
    if not entries or not isinstance(entries, list):
        raise UserError(f"'methods' in {where} must be a non-empty list, 'all', or {{all: true, except: [...]}}")
    out = []
    for e in entries:
        if isinstance(e, str):
            out.append(MethodSpec(label=e, method=e, config={}))
        elif isinstance(e, dict):
            _unknown(e, {"method", "label", "config"}, f"{where} methods")
            if "method" not in e:
                raise UserError(f"a methods entry in {where} needs 'method': {e!r}")
            if "seed" in (e.get("config") or {}):
                raise UserError(f"'seed' in the config of method '{e['method']}' in {where}: a method's seed is "
                                "derived from each run's seed (base_seed + run), set base_seed instead")
            out.append(MethodSpec(label=str(e.get("label", e["method"])), method=e["method"],
                                  config=dict(e.get("config") or {})))
        else:
            raise UserError(f"a methods entry in {where} must be a name or a mapping, got {e!r}")
    labels = [m.label for m in out]
    if len(set(labels)) != len(labels):
        raise UserError(f"method labels in {where} must be unique, got {labels}")
    return out


def method_overrides(spec: MethodSpec, defaults: dict) -> dict:
    """method_defaults keys the method's Config knows, then the entry's own overrides."""
    import methods
    cls = methods.get(spec.method)
    known = {f.name for f in dataclasses.fields(cls.Config)}
    merged = {k: v for k, v in defaults.items() if k in known}
    merged.update(spec.config)
    return merged


def _validate_components(exp: Experiment, where: str) -> None:
    """Construct every method config and the tracer config, so a bad key fails before any rendering."""
    import methods
    from harness.render.tracer import TracerConfig
    from methods.base import ConfigError
    try:
        TracerConfig.from_dict(exp.tracer)
        for m in exp.methods:
            try:
                methods.create(m.method, method_overrides(m, exp.method_defaults))
            except ImportError as exc:   # a dependency of the method that this machine lacks
                raise UserError(f"{where}: method '{m.label}' cannot be created here: "
                                f"{type(exc).__name__}: {exc}") from None
    except (ConfigError, KeyError) as exc:
        raise UserError(f"{where}: {exc}") from None
    for scene, ref in exp.references.items():
        if not os.path.isfile(ref):
            raise UserError(f"reference for '{scene}' in {where} does not exist: {ref}")


def method_settings(spec: MethodSpec, overrides: dict) -> dict:
    """The method's whole config as a cell runs it: its Config's defaults, the registry entry's, then
    ``overrides``; without ``seed``, which each run sets. In the cell key, so a changed default makes
    new cells (and marks a published experiment stale) instead of reusing the old ones."""
    import methods
    from methods.base import make_config
    settings = dataclasses.asdict(make_config(methods.get(spec.method).Config,
                                              {**methods.defaults(spec.method), **overrides}))
    settings.pop("seed", None)
    return settings


def cell_key(exp: Experiment, scene_key: str, spec: MethodSpec, seed: int, method_config: dict) -> str:
    """Hash of everything that affects a cell's result (not the commit: code changes that alter results
    bump ``RESULT_SCHEMA``); ``method_config`` is the sweep's :func:`method_settings`."""
    payload = {"schema": RESULT_SCHEMA, "scene": scene_key, "method": spec.method, "config": method_config,
               "seed": seed, "budget": [exp.budget_kind, exp.budget], "training": exp.training_fraction,
               "res": [exp.width, exp.height, exp.scale], "spp_per_pass": exp.spp_per_pass, "tracer": exp.tracer,
               "ref_spp": exp.reference_spp, "checkpoints": [exp.checkpoints_spp, exp.checkpoints_seconds],
               "variant": exp.variant}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:20]


RESULT_SCHEMA = 4  # 2: PPG box directional filter by default, guide-chosen image combinations;
# 3: method seeds from the run seed, time budgets planned to end on the budget; 4: the method's whole
# config (its defaults resolved, method_settings) in the key, not only the overrides
