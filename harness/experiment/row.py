"""A cell's result, typed: what it measured, what it did, what it ran.

:class:`CellRow` is what :func:`harness.experiment.cell.run_cell` returns; :class:`CellId` is where
and on what it ran (the store adds it). Their :meth:`flat` dicts, merged, are one row of ``runs.csv``
and the ``row`` of the cell's JSON file: one value per column, the nested ones (dropped records, the
pass log, image groups, tracer settings, method config, guide counters) as JSON strings, so a CSV
reader sees the same columns as the JSON.
"""
from __future__ import annotations

import dataclasses
import json
import time
from typing import Any


def _json_number(x):
    """Counters a guide reports as NumPy or torch scalars."""
    return x.item() if hasattr(x, "item") else str(x)


@dataclasses.dataclass
class CellRow:
    """One (scene, method, seed) trained and rendered under its budget."""
    # what it measured: harness.metrics.image_metrics of the final image (relmse, mse, mape, status,
    # validity counts, ...) with its HDR-FLIP
    metrics: dict
    # what it did
    spp: int
    passes: int
    training_passes: int
    training_share_realised: float           # share of the spp rendered while training
    training_share_time: float               # share of the seconds spent in the training phase
    budget_error: float                      # seconds / time budget - 1 (NaN under an spp budget)
    seconds: float
    seconds_tracing: float
    seconds_inference: float                 # host-guide queries (a fused Dr.Jit guide is tracing)
    seconds_training: float
    seconds_cache: float                     # the radiance cache's training and queries
    seconds_training_phase: float
    peak_rss_training_mb: float | None       # None without training (or without /proc)
    peak_rss_render_mb: float | None
    guide_mb_training: float | None
    guide_mb_render: float
    n_nonfinite_samples: int                 # samples the tracer zeroed
    records_dropped: dict                    # training records lost, by reason
    kernels_compiled: int | None             # during the timed passes (None: not known)
    pass_log: list                           # [training?, spp, seconds] of every pass
    image_groups: list                       # [key, spp, weight] of the image's groups of passes
    # what it ran
    method_seed: int
    effective: dict                          # the tracer settings in force (after scene analysis)
    method_config: dict                      # the method's overrides
    guide_summary: dict                      # the guide's own counters
    # what it cost beyond its budget (a dry run's estimate of the cells still to run comes from these)
    seconds_warmup: float                    # the warm-up it ran (none where the process had warmed up its configuration)
    seconds_wall: float                      # start to final metrics: warm-up, passes, snapshots, FLIP
    # the learned-distribution view (harness.experiment.probes), taken after the timed passes
    seconds_probes: float = 0.0              # what it cost
    probe_view: Any = None                   # its maps (arrays, stored beside the cell, not in the row)
    # the method's whole config, defaults resolved, without the seed (config.method_settings): what a
    # stale published cell is compared with to say which defaults changed
    method_settings: dict = dataclasses.field(default_factory=dict)

    @property
    def relmse(self) -> float:
        return self.metrics["relmse"]

    @property
    def status(self) -> str:
        return self.metrics["status"]

    @property
    def peak_rss_mb(self) -> float | None:
        known = [v for v in (self.peak_rss_training_mb, self.peak_rss_render_mb) if v is not None]
        return max(known) if known else None

    def flat(self) -> dict:
        out = dict(self.metrics)
        for f in dataclasses.fields(self):
            if f.name in ("metrics", "probe_view"):
                continue
            value = getattr(self, f.name)
            if isinstance(value, (dict, list)):
                value = json.dumps(value, sort_keys=f.name not in ("records_dropped", "pass_log", "image_groups"),
                                   default=_json_number)
            out[f.name] = value
        out["peak_rss_mb"] = self.peak_rss_mb
        return out


@dataclasses.dataclass
class CellId:
    """Where a cell belongs and what it ran on: its key, experiment, scene, method, seed and budget,
    the reference it was measured against, and the provenance every stored number carries."""
    cell: str
    experiment: str
    scene: str
    method: str                              # the label in the tables
    method_name: str                         # the registered method
    run: int
    seed: int
    budget_kind: str
    budget: float
    training_fraction: float
    width: int | None                        # the image's (None in a cell stored before they were)
    height: int | None
    ref_spp: int | None
    ref_floor: float
    commit: str | None
    dirty: bool | None
    variant: str
    device: str
    mitsuba: str
    drjit: str
    python: str
    node: str
    executor: str
    date: str = dataclasses.field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%S"))

    def flat(self) -> dict:
        return dataclasses.asdict(self)
