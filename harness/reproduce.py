"""The PT reproduction run behind ``make reproduce``: render scenes with PT, score against references.

Config (YAML, unknown keys fail): ``name``, ``scenes``, ``methods`` (registry names), ``width``,
``height``, ``spp``, ``spp_per_pass``, ``runs`` (seeds base_seed .. base_seed+runs-1),
``base_seed``, ``reference_spp``, ``tracer`` (TracerConfig overrides), ``variant``. Writes
``results/<name>/runs.csv`` (one row per scene, method, run, with provenance), ``table.md`` (relMSE
mean ± std over runs, definition beneath) and the images as EXR (git-ignored).
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import os
import time

import numpy as np

from harness import backend
from harness.backend import UserError

DEFAULTS = {"name": None, "scenes": ["cornell-box"], "methods": ["pt"], "width": 128, "height": 128,
            "spp": 64, "spp_per_pass": 16, "runs": 3, "base_seed": 0, "reference_spp": 4096,
            "tracer": {}, "variant": None}
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_config(path: str) -> dict:
    import yaml
    if not os.path.isfile(path):
        raise UserError(f"config file {path} does not exist")
    with open(path) as fh:
        try:
            raw = yaml.safe_load(fh) or {}
        except yaml.YAMLError as exc:
            raise UserError(f"cannot parse config {path}: {str(exc).splitlines()[0]}") from None
    if not isinstance(raw, dict):
        raise UserError(f"config {path} must be a mapping")
    for key in raw:
        if key not in DEFAULTS:
            close = difflib.get_close_matches(key, DEFAULTS, n=2)
            raise UserError(f"unknown key '{key}' in {path}" + (f"; did you mean {', '.join(close)}?" if close else ""))
    cfg = dict(DEFAULTS, **raw)
    cfg["name"] = cfg["name"] or os.path.splitext(os.path.basename(path))[0]
    for key in ("width", "height", "spp", "spp_per_pass", "runs", "reference_spp"):
        if not isinstance(cfg[key], int) or cfg[key] <= 0:
            raise UserError(f"'{key}' in {path} must be a positive integer, got {cfg[key]!r}")
    if cfg["spp"] % cfg["spp_per_pass"]:
        raise UserError(f"spp ({cfg['spp']}) must be a multiple of spp_per_pass ({cfg['spp_per_pass']})")
    return cfg


def reproduce(config_path: str, out: str | None = None) -> int:
    cfg = load_config(config_path)
    backend.init(cfg["variant"])
    import methods
    from harness import metrics, reference, scenes
    from harness.images import write_exr
    from harness.tracer import Tracer, TracerConfig, tracer_config_dict
    tracer_cfg = TracerConfig.from_dict(cfg["tracer"])
    for name in cfg["methods"]:
        methods.get(name)
    loaded = [(spec, *scenes.load(spec, cfg["width"], cfg["height"])) for spec in cfg["scenes"]]
    out = out or os.path.join(ROOT, "results", cfg["name"])
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    prov = backend.provenance()
    rows = []
    for spec, scene, desc in loaded:
        ref, ref_meta, status = reference.get_reference(spec, max_depth=tracer_cfg.max_depth,
                                                        spp=cfg["reference_spp"], scene=scene, desc=desc)
        print(f"{desc['name']}: reference {status} ({ref_meta['spp']} spp)", flush=True)
        for method in cfg["methods"]:
            for run in range(cfg["runs"]):
                seed = cfg["base_seed"] + run
                tracer = Tracer(scene, tracer_cfg, methods.create(method))
                image, n_bad, t0 = None, 0, time.perf_counter()
                n_passes = cfg["spp"] // cfg["spp_per_pass"]
                for i in range(n_passes):
                    # distinct, non-repeating pass seeds per run (pitfalls F2)
                    res = tracer.render_pass(cfg["spp_per_pass"], seed * 100003 + i)
                    image = res.image.astype(np.float64) if image is None else image + res.image
                    n_bad += res.stats["n_nonfinite"]
                image /= n_passes
                seconds = time.perf_counter() - t0
                m = metrics.image_metrics(image, ref)
                img_path = os.path.join(out, "images", f"{desc['name']}_{method}_run{run}.exr")
                write_exr(img_path, image, {"scene": desc["name"], "method": method, "seed": seed})
                rows.append({"scene": desc["name"], "method": method, "run": run, "seed": seed,
                             "spp": cfg["spp"], "seconds": seconds, "n_nonfinite_samples": n_bad,
                             **m, "ref_spp": ref_meta["spp"], "tracer": json.dumps(tracer_config_dict(tracer_cfg)),
                             "commit": prov["git"]["commit"], "dirty": prov["git"]["dirty"],
                             "variant": prov["variant"], "device": prov["device"], "mitsuba": prov["mitsuba"],
                             "drjit": prov["drjit"], "date": time.strftime("%Y-%m-%dT%H:%M:%S")})
                print(f"  {method} run {run}: relMSE {m['relmse']:.4g} ({seconds:.1f} s)", flush=True)
    write_tables(out, rows, cfg)
    print(f"tables: {os.path.join(out, 'table.md')}, runs: {os.path.join(out, 'runs.csv')}")
    return 0


def write_tables(out: str, rows: list[dict], cfg: dict) -> None:
    import pandas as pd
    from harness import metrics
    df = pd.DataFrame(rows)
    tmp = os.path.join(out, ".runs.csv.tmp")
    df.to_csv(tmp, index=False)
    os.replace(tmp, os.path.join(out, "runs.csv"))
    lines = [f"# {cfg['name']}: {cfg['spp']} spp, {cfg['width']}x{cfg['height']}, {cfg['runs']} runs", "",
             "| scene | " + " | ".join(cfg["methods"]) + " |", "|---|" + "---|" * len(cfg["methods"])]
    for scene, group in df.groupby("scene", sort=False):
        cells = []
        for method in cfg["methods"]:
            values = group[group.method == method]
            agg = metrics.aggregate(values.relmse.to_numpy())
            flag = "" if (values.status == "ok").all() else " †"
            spread = "–" if np.isnan(agg["std"]) else f"{agg['std']:.3g}"
            cells.append(f"{agg['mean']:.4g} ± {spread}{flag} ({values.seconds.mean():.1f} s)")
        lines.append(f"| {scene} | " + " | ".join(cells) + " |")
    lines += ["", f"{metrics.DEFINITION}; ± is the sample standard deviation over runs; time per run in "
              "parentheses; † = a run had non-finite pixels.", ""]
    with open(os.path.join(out, ".table.md.tmp"), "w") as fh:
        fh.write("\n".join(lines))
    os.replace(os.path.join(out, ".table.md.tmp"), os.path.join(out, "table.md"))
