"""Scene analysis: which BSDF lobes, emitters and bounds a loaded scene has, and what work it can skip.

The tracer uses the report to skip work a scene does not need:

* no guide query, no strategy-selection sample and no training record where no shape has a smooth
  (non-delta) lobe: a delta-only scene is rendered as plain PT;
* no NEE work when no emitter can be sampled;
* no product inputs (BSDF roughness in the guide query) for a method that declares them optional
  when every surface is diffuse; the choice is recorded in the results (``Tracer.effective``).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from harness.render.backend import init

LOBES = ("delta", "glossy", "diffuse", "null")


@dataclass
class SceneReport:
    shapes: list = field(default_factory=list)      # per shape: id, kind, bsdf, lobes, emitter
    emitters: list = field(default_factory=list)    # per emitter: kind (area, point, environment, directional, other)
    bounds_min: tuple = ()
    bounds_max: tuple = ()
    bounds_finite: bool = False
    lobes: tuple = ()                               # lobe kinds present anywhere
    warnings: list = field(default_factory=list)

    @property
    def has_smooth(self) -> bool:
        return "glossy" in self.lobes or "diffuse" in self.lobes

    @property
    def delta_only(self) -> bool:
        return not self.has_smooth

    @property
    def diffuse_only(self) -> bool:
        return set(self.lobes) - {"null"} == {"diffuse"}

    @property
    def nee_possible(self) -> bool:
        return len(self.emitters) > 0

    def summary(self) -> dict:
        """The compact form stored beside results."""
        kinds = sorted({e["kind"] for e in self.emitters})
        return {"lobes": list(self.lobes), "emitter_kinds": kinds, "n_emitters": len(self.emitters),
                "delta_only": self.delta_only, "diffuse_only": self.diffuse_only,
                "nee_possible": self.nee_possible, "bounds_finite": self.bounds_finite}

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(self.summary())
        return d

    def to_text(self, name: str = "") -> str:
        s = self.summary()
        lines = [f"scene {name}".rstrip(),
                 f"  lobes: {', '.join(self.lobes) or 'none'}; delta-only: {s['delta_only']}; "
                 f"diffuse-only: {s['diffuse_only']}",
                 f"  emitters: {len(self.emitters)} ({', '.join(s['emitter_kinds']) or 'none'}); "
                 f"NEE possible: {s['nee_possible']}",
                 f"  bounds: {_fmt(self.bounds_min)} .. {_fmt(self.bounds_max)}"
                 + ("" if self.bounds_finite else " (not finite)"),
                 "  shapes:"]
        for sh in self.shapes:
            em = " [emitter]" if sh["emitter"] else ""
            lines.append(f"    {sh['id']:<18s} {sh['kind']:<10s} bsdf {sh['bsdf']:<16s} {', '.join(sh['lobes'])}{em}")
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _fmt(v):
    return "(" + ", ".join(f"{x:.3g}" for x in v) + ")"


def bsdf_lobes(mi, flags) -> list[str]:
    found = []
    for name, flag in (("delta", mi.BSDFFlags.Delta), ("glossy", mi.BSDFFlags.Glossy),
                       ("diffuse", mi.BSDFFlags.Diffuse), ("null", mi.BSDFFlags.Null)):
        if mi.has_flag(flags, flag):
            found.append(name)
    return found


def emitter_kind(mi, emitter) -> str:
    f = emitter.flags()
    if mi.has_flag(f, mi.EmitterFlags.Infinite):
        return "environment"
    if mi.has_flag(f, mi.EmitterFlags.Surface):
        return "area"
    if mi.has_flag(f, mi.EmitterFlags.DeltaPosition):
        return "point"
    if mi.has_flag(f, mi.EmitterFlags.DeltaDirection):
        return "directional"
    return "other"


def analyze(scene) -> SceneReport:
    """Inspect a loaded Mitsuba scene (host-side, no rendering)."""
    mi = init()
    report = SceneReport()
    present = set()
    for i, shape in enumerate(scene.shapes()):
        bsdf = shape.bsdf()
        lobes = bsdf_lobes(mi, bsdf.flags())
        present.update(lobes)
        report.shapes.append({"id": shape.id() or f"shape{i}", "kind": type(shape).__name__.lower(),
                              "bsdf": str(bsdf).split("[")[0].strip(), "lobes": lobes,
                              "emitter": bool(shape.is_emitter())})
    report.lobes = tuple(k for k in LOBES if k in present)
    report.emitters = [{"kind": emitter_kind(mi, e), "id": e.id()} for e in scene.emitters()]
    bbox = scene.bbox()
    report.bounds_min = tuple(float(x) for x in bbox.min)
    report.bounds_max = tuple(float(x) for x in bbox.max)
    report.bounds_finite = bool(bbox.valid()) and all(math.isfinite(x) for x in report.bounds_min + report.bounds_max)
    if not report.emitters:
        report.warnings.append("scene has no emitter: the image will be black")
    if not report.shapes:
        report.warnings.append("scene has no shapes")
    return report
