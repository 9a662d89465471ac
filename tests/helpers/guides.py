"""Non-trivial guides for testing the tracer's mixture: a fixed world-space lobe plus a uniform floor.

pdf(w) = u/(4π) + (1-u)·(k+1)/(2π)·max(0, d·w)^k: normalised on the sphere, zero-free thanks to the
uniform part. ``LobeGuide`` is pure Dr.Jit (runs in the megakernel), ``TorchLobeGuide`` computes the
same in PyTorch on the host (wavefront path), so the two execution paths can be compared.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import numpy as np
import mitsuba as mi

from methods.base import Guide, GuideConfig, GuideVertex, UpdateResult


@dataclass(frozen=True)
class LobeConfig(GuideConfig):
    direction: tuple = (0.3, 0.9, -0.3)   # lobe axis, world space (normalised on use)
    exponent: float = 8.0
    uniform: float = 0.25                 # share of the uniform-sphere component
    alpha: float = 0.3                    # BSDF-selection probability
    nan_every: int = 0                    # >0: every n-th lane gets a NaN pdf (robustness tests)


class LobeGuide(Guide):
    Config = LobeConfig
    name = "test-lobe"

    def _axis_tuple(self):
        d = self.config.direction
        norm = math.sqrt(sum(c * c for c in d))
        return tuple(c / norm for c in d)

    def _axis(self):
        return mi.Vector3f(*self._axis_tuple())

    def bsdf_fraction(self, query, active):
        return mi.Float(self.config.alpha)

    def sample(self, query, u2, active):
        c, k = self.config, self.config.exponent
        pick_uniform = u2.x < c.uniform
        ux = dr.select(pick_uniform, u2.x / c.uniform, (u2.x - c.uniform) / (1.0 - c.uniform))
        ux = dr.clip(ux, 0.0, 1.0 - 1e-7)
        u = mi.Point2f(ux, u2.y)
        w_uniform = mi.warp.square_to_uniform_sphere(u)
        cos_t = dr.power(1.0 - ux, 1.0 / (k + 1.0))
        sin_t = dr.safe_sqrt(1.0 - cos_t * cos_t)
        phi = 2.0 * dr.pi * u.y
        local = mi.Vector3f(sin_t * dr.cos(phi), sin_t * dr.sin(phi), cos_t)
        w_lobe = mi.Frame3f(self._axis()).to_world(local)
        wo = dr.normalize(dr.select(pick_uniform, w_uniform, w_lobe))
        return wo, self.pdf(query, wo, active)

    def pdf(self, query, wo, active):
        c, k = self.config, self.config.exponent
        cos_t = dr.maximum(dr.dot(self._axis(), wo), 0.0)
        p = c.uniform / (4 * dr.pi) + (1.0 - c.uniform) * (k + 1.0) / (2 * dr.pi) * dr.power(cos_t, k)
        if c.nan_every:
            idx = dr.arange(mi.UInt32, dr.width(wo))
            p = dr.select(idx % c.nan_every == 0, dr.nan, p)
        return p


class TorchLobeGuide(LobeGuide):
    """The same guide computed in PyTorch on host batches (compacted lanes only)."""
    name = "test-lobe-torch"
    host = True

    def vertex(self, query, u2, wo_bsdf, wo_nee, active, pick=None):
        import torch
        c, k = self.config, self.config.exponent
        self.batch_sizes = getattr(self, "batch_sizes", []) + [dr.width(u2)]
        ux, uy = u2.x.torch(), u2.y.torch()
        axis = torch.tensor(self._axis_tuple(), dtype=torch.float32)

        def pdf(w):
            cos_t = torch.clamp(w @ axis, min=0.0)
            return c.uniform / (4 * math.pi) + (1 - c.uniform) * (k + 1) / (2 * math.pi) * cos_t ** k

        pick_uniform = ux < c.uniform
        u = torch.where(pick_uniform, ux / c.uniform, (ux - c.uniform) / (1 - c.uniform)).clamp(0, 1 - 1e-7)
        # uniform sphere, as mi.warp.square_to_uniform_sphere: z from the second coordinate
        z = 1 - 2 * uy
        r = torch.sqrt(torch.clamp(1 - z * z, min=0))
        phi_u = 2 * math.pi * u
        w_uniform = torch.stack([r * torch.cos(phi_u), r * torch.sin(phi_u), z], dim=1)
        phi = 2 * math.pi * uy
        # power-cosine lobe in Mitsuba's Frame3f(axis) basis
        frame = mi.Frame3f(self._axis())
        s = torch.tensor(np.array(frame.s, dtype=np.float32).ravel())
        t = torch.tensor(np.array(frame.t, dtype=np.float32).ravel())
        cos_t = torch.pow(1 - u, 1 / (k + 1))
        sin_t = torch.sqrt(torch.clamp(1 - cos_t * cos_t, min=0))
        w_lobe = ((sin_t * torch.cos(phi))[:, None] * s + (sin_t * torch.sin(phi))[:, None] * t
                  + cos_t[:, None] * axis)
        wo = torch.where(pick_uniform[:, None], w_uniform, w_lobe)
        wo = wo / torch.linalg.norm(wo, dim=1, keepdim=True)

        def vec(x):
            return torch.stack([x.x.torch(), x.y.torch(), x.z.torch()], dim=1)

        to_mi = lambda x: mi.Float(x.contiguous().clone())  # noqa: E731  (own buffer, no aliasing)
        return GuideVertex(alpha=dr.full(mi.Float, c.alpha, dr.width(u2)),
                           wo=mi.Vector3f(to_mi(wo[:, 0]), to_mi(wo[:, 1]), to_mi(wo[:, 2])),
                           pdf_wo=to_mi(pdf(wo)), pdf_bsdf=to_mi(pdf(vec(wo_bsdf))),
                           pdf_nee=to_mi(pdf(vec(wo_nee))))


class PickingTorchLobeGuide(TorchLobeGuide):
    """Declares a fixed alpha, so the tracer chooses the strategy first and passes ``pick``; the
    pdf the tracer must not use on a lane (pdf_wo where not picked, pdf_bsdf where picked) is
    poisoned with -1e30, so any use of it would show in the image."""
    name = "test-lobe-torch-picking"

    @property
    def fixed_bsdf_fraction(self):
        return self.config.alpha

    def vertex(self, query, u2, wo_bsdf, wo_nee, active, pick=None):
        assert pick is not None
        self.picked = getattr(self, "picked", 0) + int(dr.count(pick)[0])
        g = super().vertex(query, u2, wo_bsdf, wo_nee, active)
        g.pdf_wo = dr.select(pick, g.pdf_wo, -1e30)
        g.pdf_bsdf = dr.select(pick, -1e30, g.pdf_bsdf)
        return g


class LearnedLobeGuide(LobeGuide):
    """A toy *learning* guide for harness tests: after each training pass it points its lobe at the
    record-weighted mean incident direction (weights mean(Li)·mean(f·cos)/pdf, the PPG-style target)."""
    name = "test-learned-lobe"
    record_fields = frozenset({"wo", "Li", "bsdf_cos", "pdf"})

    def __init__(self, config=None, **overrides):
        super().__init__(config, **overrides)
        self.updates = 0
        self.axis = super()._axis_tuple()

    def _axis_tuple(self):
        return self.axis

    def _axis(self):
        # opaque: a learned value baked in as a literal would recompile the kernel after every update
        return mi.Vector3f(*(dr.opaque(mi.Float, c) for c in self.axis))

    def update(self, records):
        self.updates += 1
        r = records.numpy()
        if records.size == 0:
            return UpdateResult()
        w = r["Li"].mean(axis=1) * r["bsdf_cos"].mean(axis=1) / r["pdf"]
        d = (w[:, None] * r["wo"]).sum(axis=0)
        n = float(np.linalg.norm(d))
        if n > 0 and np.isfinite(n):
            self.axis = tuple(float(x) for x in d / n)
        return UpdateResult(stats={"records": int(records.size)})


class NoopTrainingGuide(Guide):
    """Samples exactly like PT but asks for records: training passes must leave the image unchanged."""
    name = "test-noop-training"
    bsdf_only = True
    record_fields = frozenset({"Li"})

    def __init__(self, config=None, **overrides):
        super().__init__(config, **overrides)
        self.updates = 0

    def update(self, records):
        self.updates += 1
        return UpdateResult()


@dataclass(frozen=True)
class SlowConfig(LobeConfig):
    seconds_per_query: float = 0.0    # host-side sleep per vertex query, in every pass
    seconds_per_train_spp: float = 0.0  # sleep in update per spp of the training pass


class SlowGuide(LobeGuide):
    """A host guide whose passes take a known, controlled time: ``seconds_per_query`` per vertex query
    (so a pass costs about that times its queries, which grow with its spp) and, when training,
    ``seconds_per_train_spp`` per spp of the pass in ``update``. For the time-budget tests."""
    Config = SlowConfig
    name = "test-slow"
    host = True
    record_fields = frozenset({"Li"})

    def vertex(self, query, u2, wo_bsdf, wo_nee, active, pick=None):
        import time
        g = super().vertex(query, u2, wo_bsdf, wo_nee, active)
        dr.eval(g.alpha, g.wo, g.pdf_wo, g.pdf_bsdf, g.pdf_nee)
        time.sleep(self.config.seconds_per_query * dr.width(u2))
        return g

    def update(self, records):
        import time
        time.sleep(self.config.seconds_per_train_spp * records.spp)
        return UpdateResult()


class RejectingGuide(LearnedLobeGuide):
    """Learns like LearnedLobeGuide but reports every 10th record as unusable (``UpdateResult.rejected``),
    as a method does with records it cannot train on."""
    name = "test-rejecting"

    def update(self, records):
        learned = super().update(records)
        learned.rejected = int(records.size) // 10
        return learned


class FragileGuide(LearnedLobeGuide):
    """A learning guide that trusts its records (for the stress table's own test): its lobe axis is
    the weighted mean direction with no finiteness check, so one NaN record makes the axis, the pdf
    and the state NaN, and it counts nothing as rejected."""
    name = "test-fragile"

    def __init__(self, config=None, **overrides):
        super().__init__(config, **overrides)
        self.axis_state = np.array(self.axis, np.float64)

    def update(self, records):
        self.updates += 1
        r = records.numpy()
        if records.size:
            w = r["Li"].mean(axis=1) * r["bsdf_cos"].mean(axis=1) / r["pdf"]
            d = (w[:, None] * r["wo"]).sum(axis=0)
            with np.errstate(invalid="ignore", divide="ignore"):
                self.axis_state = d / np.linalg.norm(d)
            self.axis = tuple(float(x) for x in self.axis_state)
        return UpdateResult()


class RaisingGuide(NoopTrainingGuide):
    """Raises in every update: a cell that fails wherever it runs (the Ray executor's failure test)."""

    def update(self, records):
        raise RuntimeError("this guide always fails")


class KilledOnceGuide(NoopTrainingGuide):
    """Trains like NoopTrainingGuide, except that while ``$GUIDING_TEST_KILL_DIR`` holds no file
    ``killed`` its first update writes ``pid-<its pid>`` there and waits to be killed (the Ray
    executor's dying-worker test); once the marker exists it never waits."""

    def update(self, records):
        import os
        import time
        folder = os.environ.get("GUIDING_TEST_KILL_DIR")
        if folder and not os.path.exists(os.path.join(folder, "killed")):
            open(os.path.join(folder, f"pid-{os.getpid()}"), "w").close()
            time.sleep(120)
        return super().update(records)


class WhereGuide(NoopTrainingGuide):
    """Reports where it ran in its summary (the row's ``guide_summary``): the process's working directory,
    and whether the folder ``$GUIDING_TEST_RESULTS`` (the test's results folder) was writable from there."""

    def summary(self) -> dict:
        import os
        import tempfile
        folder = os.environ.get("GUIDING_TEST_RESULTS", "")
        try:
            fd, path = tempfile.mkstemp(dir=folder)
            os.close(fd)
            os.unlink(path)
            writable = True
        except OSError:
            writable = False
        return {**super().summary(), "cwd": os.getcwd(), "results_writable": writable}


@dataclass(frozen=True)
class MissingConfig(GuideConfig):
    missing: str = "workers"      # where its dependency is missing: "workers" or "always"


class MissingDependencyGuide(NoopTrainingGuide):
    """A method whose dependency is missing where it is constructed: always with ``missing: always``;
    with ``missing: workers`` only on a Ray worker (whose working directory is Ray's copy of the
    checkout, without ``.git``), so the driver's config check passes and only the workers find out."""
    Config = MissingConfig

    def __init__(self, config=None, **overrides):
        import importlib
        import os
        super().__init__(config, **overrides)
        # .git: a folder in a clone, a file in a git worktree; absent from Ray's copy
        if self.config.missing == "always" or not os.path.exists(os.path.join(os.getcwd(), ".git")):
            importlib.import_module("a_package_no_node_has")
