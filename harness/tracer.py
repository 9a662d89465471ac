"""The one path tracer every guiding method runs on (Mitsuba 3, ``llvm_ad_rgb`` / ``cuda_ad_rgb``).

Estimator: the one of Mitsuba's native ``path`` integrator (``src/integrators/path.cpp``): BSDF
sampling, optional next-event estimation with MIS (power or balance heuristic), optional Russian
roulette from ``rr_depth``; plus the guided one-sample mixture ``alpha*p_bsdf + (1-alpha)*p_guide``,
whose pdf is used in *both* MIS weights (at the NEE direction and as the pdf of the next emitter hit).
Strategy first, then sample: a delta lobe reached through the BSDF branch gets weight ``w/alpha`` and
no MIS (pitfalls B1, B2). Delta vertices are never guided and never recorded.

Depth: ``max_scattering_events`` counts scattering events (the DF paper's "max bounce 6" is 6). The
Mitsuba ``max_depth`` of the same setting is events + 1; :attr:`TracerConfig.max_depth` gives it.

One bounce body (:meth:`Tracer._bounce`), two ways to run it:

* **megakernel**: a symbolic ``dr.while_loop``; pure Dr.Jit guides (PT, PPG) are traced into the
  same kernel, so PT costs what native ``path`` costs;
* **wavefront**: a Python loop, one ``dr.eval`` per bounce, needed by host guides (PyTorch/NumPy),
  which run between the two halves of the bounce on a compacted batch of the lanes that need a query,
  and by training passes, which record per-vertex data.

Both draw the sampler's dimensions in the same order and, with equal seeds and guide state, give the
same image up to float noise (tested). With PT they also reproduce native ``path`` with equal seeds.
Wavefront render passes compact dead lanes by default (``compaction``), which switches path sampling
to per-lane PCG32 streams: same expectation, different noise (see ``_wavefront_compacted``).

Output goes through the sensor's film (``ImageBlock.put`` with the scene's reconstruction filter),
using the camera-ray and splatting helpers of Mitsuba's own Python integrators.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from harness import backend
from methods.base import (BASIC_RECORD_FIELDS, NEE_SAMPLE_FIELDS, NEXT_VERTEX_FIELDS, RECORD_FIELDS, ConfigError, GuideVertex, Query,
                          Records, make_config)

mi = backend.init()
import drjit as dr  # noqa: E402  (after the variant is set)

from mitsuba.python.ad.integrators.common import ADIntegrator  # noqa: E402

UNBOUNDED = 0xFFFFFFFF
# Path-state bytes per lane, rounded up from measured path states (wavefront 220-500 B, records extra), used
# to refuse passes that cannot fit in memory before any work starts.
BYTES_PER_PATH = {"megakernel": 128, "wavefront": 600, "wavefront+records": 2000}


@dataclass(frozen=True)
class TracerConfig:
    """Settings of the shared tracer (YAML key ``tracer``)."""
    max_scattering_events: int = 6      # scattering events per path; -1 = unbounded (Mitsuba max_depth = this + 1)
    nee: bool = True                    # next-event estimation (light sampling) with MIS
    mis: str = "power"                  # MIS heuristic between NEE and BSDF/guide sampling: power | balance
    russian_roulette: bool = True       # Russian roulette as in Mitsuba's path integrator
    rr_depth: int = 5                   # RR starts once this many scattering events were sampled (Mitsuba's rr_depth)
    execution: str = "auto"             # auto | megakernel | wavefront (auto: megakernel unless a host guide or records)
    record_target: str = "weighted"     # what a record's Li holds of the next vertex's emission: weighted | full | indirect
    compaction: str = "on"              # wavefront render passes: on | off (gather live lanes when few are left; measured to pay)
    compact_below: float = 0.5          # with compaction on: compact when live lanes < this share of the wavefront

    def __post_init__(self):
        if self.max_scattering_events < -1:
            raise ConfigError(f"max_scattering_events must be >= 0 or -1 (unbounded), got {self.max_scattering_events}")
        if self.mis not in ("power", "balance"):
            raise ConfigError(f"mis must be 'power' or 'balance', got '{self.mis}'")
        if self.rr_depth < 1:
            raise ConfigError(f"rr_depth must be >= 1, got {self.rr_depth}")
        if self.execution not in ("auto", "megakernel", "wavefront"):
            raise ConfigError(f"execution must be auto, megakernel or wavefront, got '{self.execution}'")
        if self.compaction not in ("off", "on"):
            raise ConfigError(f"compaction must be 'off' or 'on', got '{self.compaction}'")
        if not 0.0 < self.compact_below <= 1.0:
            raise ConfigError(f"compact_below must be in (0, 1], got {self.compact_below}")
        if self.record_target not in ("weighted", "full", "indirect"):
            raise ConfigError(f"record_target must be weighted, full or indirect, got '{self.record_target}'")

    @property
    def max_depth(self) -> int:
        """Mitsuba's ``max_depth`` for this setting (-1 = unbounded)."""
        return -1 if self.max_scattering_events < 0 else self.max_scattering_events + 1

    @staticmethod
    def from_dict(d: dict | None) -> "TracerConfig":
        return make_config(TracerConfig, d)


@dataclass
class PathState:
    """Per-lane state of the bounce loop (a dataclass, which Dr.Jit loops and gathers traverse)."""
    ray: mi.Ray3f = None
    beta: mi.Spectrum = None        # path throughput
    eta: mi.Float = None            # accumulated relative IOR (for Russian roulette, as in path.cpp)
    depth: mi.UInt32 = None         # scattering events so far
    L: mi.Spectrum = None           # radiance accumulated along the path
    valid_ray: mi.Bool = None
    prev_it: mi.Interaction3f = None
    prev_pdf: mi.Float = None       # pdf that produced the current ray (mixture pdf at guided vertices)
    prev_delta: mi.Bool = None
    active: mi.Bool = None
    n_bad: mi.UInt32 = None         # non-finite contributions or throughputs met (dropped, counted)


@dataclass
class PassResult:
    image: np.ndarray               # (H, W, 3) float32, developed film of this pass
    spp: int
    records: Records | None
    stats: dict
    moments: np.ndarray | None = None  # (2, H, W, 3) per-pixel sums of sample values and squares (if asked)


def _mis(a, b, power: bool):
    """MIS weight of strategy a against b; 0/0 and inf/inf give 0, as in Mitsuba."""
    if power:
        a, b = dr.square(a), dr.square(b)
    w = a / (a + b)
    return dr.select(dr.isfinite(w), w, 0.0)


def _interaction(si) -> mi.Interaction3f:
    """The part of a surface interaction the next emitter hit needs (``prev_si`` of path.cpp)."""
    it = dr.zeros(mi.Interaction3f)
    it.t, it.time, it.wavelengths, it.p, it.n = si.t, si.time, si.wavelengths, si.p, si.n
    return it


def bsdf_roughness(bsdf, si, active):
    """Per-lane roughness on the microfacet alpha scale, the ``roughness`` of queries and records.

    A lane whose BSDF has a glossy lobe gets its alpha: the "alpha" attribute of the rough plugins
    (roughconductor, roughplastic, roughdielectric, ...), the square of ``principled``'s "roughness"
    (Mitsuba's principled alpha is roughness², so a guide's sqrt gives back the roughness itself), or
    sqrt(alpha_u·alpha_v) for anisotropic microfacets. A lane with a diffuse lobe and no glossy one
    (diffuse, smooth plastic's base) gets 1, the roughest value; delta-only lanes, inactive lanes and
    glossy BSDFs that expose none of these attributes (blendbsdf, for one) get 0. Flags and attributes
    are read per lane, so a wavefront of mixed BSDFs needs no host-side loop."""
    flags = bsdf.flags()
    glossy = active & mi.has_flag(flags, mi.BSDFFlags.Glossy)
    diffuse = active & mi.has_flag(flags, mi.BSDFFlags.Diffuse)
    alpha = bsdf.eval_attribute_1("alpha", si, glossy)
    # An absent attribute reads as 0, so each fallback is looked up only where the previous found none.
    missing = glossy & (alpha == 0.0)
    alpha = dr.select(missing, dr.square(bsdf.eval_attribute_1("roughness", si, missing)), alpha)
    missing = glossy & (alpha == 0.0)
    anisotropic = dr.sqrt(bsdf.eval_attribute_1("alpha_u", si, missing) * bsdf.eval_attribute_1("alpha_v", si, missing))
    alpha = dr.select(missing, anisotropic, alpha)
    return dr.select(glossy, alpha, dr.select(diffuse, mi.Float(1.0), mi.Float(0.0)))


def _finite(x):
    return dr.all(dr.isfinite(x))


class Tracer:
    """Renders passes of a scene with one guide. ``render_pass`` is the only entry point the harness needs."""

    def __init__(self, scene, config: TracerConfig | None = None, guide=None):
        from methods.pt import PathTracing
        self.scene = scene
        self.config = config or TracerConfig()
        self.guide = guide or PathTracing()
        from harness.analysis import analyze
        self.analysis = analyze(scene)
        # Skip what the scene does not need: no guide where no lobe is smooth, no NEE without emitters,
        # no product inputs for methods that take them optionally when every surface is diffuse.
        self.guided = not self.guide.bsdf_only and self.analysis.has_smooth
        self.nee = self.config.nee and self.analysis.nee_possible
        mode = self.guide.product_inputs
        if mode not in ("none", "optional", "required"):
            raise ConfigError(f"{type(self.guide).__name__}.product_inputs must be none, optional or required")
        self.product = self.guided and (mode == "required" or (mode == "optional" and not self.analysis.diffuse_only))
        depth = self.config.max_depth
        self.max_depth = UNBOUNDED if depth < 0 else depth
        self.power = self.config.mis == "power"
        self.guide_seconds = 0.0  # host-guide time of the current pass (fused Dr.Jit guides: not separable)
        self.guide.prepare(scene, self.analysis)

    def effective(self) -> dict:
        """The settings actually in force after scene analysis (stored beside every result)."""
        return {**tracer_config_dict(self.config), "nee_effective": self.nee, "guided": self.guided,
                "product_inputs": self.product, "scene_features": self.analysis.summary()}

    # ------------------------------------------------------------------------------------------
    # Public API
    # ------------------------------------------------------------------------------------------
    def execution(self, collect: bool) -> str:
        """Which loop a pass runs in: records and host guides need the wavefront."""
        mode = self.config.execution
        if collect or self.guide.host:
            if mode == "megakernel":
                raise ConfigError("execution 'megakernel' cannot run host guides or collect training records")
            return "wavefront"
        return "megakernel" if mode == "auto" else mode

    def render_pass(self, spp: int, seed: int, collect: bool = False, moments: bool = False) -> PassResult:
        """One pass of ``spp`` samples per pixel with sampler seed ``seed``; records if ``collect``;
        per-pixel sample moments if ``moments`` (for inverse-variance image combination)."""
        if spp <= 0:
            raise ConfigError(f"spp must be positive, got {spp}")
        mode = self.execution(collect)
        sensor = self.scene.sensors()[0]
        film = sensor.film()
        w, h = (int(v) for v in film.crop_size())
        backend.check_memory(w * h * spp, BYTES_PER_PATH[mode + ("+records" if collect else "")], w, h, "render pass")
        self.guide_seconds = 0.0
        override = self.guide.pass_nee()  # a guide may switch NEE per pass (PPG's kickstart)
        self.nee = (self.config.nee if override is None else bool(override)) and self.analysis.nee_possible
        t0 = time.perf_counter()
        with dr.suspend_grad():
            sampler, spp = ADIntegrator.prepare(None, sensor=sensor, seed=seed, spp=spp, aovs=[])
            ray, weight, pos = ADIntegrator.sample_rays(None, self.scene, sensor, sampler)
            state = self._initial_state(mi.Ray3f(ray))
            records = None
            if mode == "megakernel":
                state = self._megakernel(state, sampler)
                stats = {}
            else:
                state, records, stats = self._wavefront(state, sampler, collect)
                if records is not None:
                    records.spp = spp
            L = dr.select(state.valid_ray, state.L, 0.0)
            block = film.create_block()
            block.set_coalesce(block.coalesce() and spp >= 4)
            ADIntegrator._splat_to_block(block, film, pos, value=L * weight, weight=1.0,
                                         alpha=dr.select(state.valid_ray, mi.Float(1), mi.Float(0)),
                                         aovs=[], wavelengths=ray.wavelengths)
            n_bad = dr.sum(state.n_bad)
            film.put_block(block)
            image = film.develop()
            sums = self._pixel_moments(L * weight, spp, w, h) if moments else None
            dr.eval(image, n_bad, sums)
            dr.sync_thread()  # kernel launches are asynchronous: wait, or "seconds" measures only the launch
        stats.update(execution=mode, nee=self.nee, seconds=time.perf_counter() - t0, n_nonfinite=int(n_bad[0]),
                     samples=int(dr.width(state.L)), guide_seconds=self.guide_seconds)
        return PassResult(image=np.array(image)[..., :3], spp=spp, records=records, stats=stats,
                          moments=None if sums is None else np.array(sums).reshape(h, w, 2, 3).transpose(2, 0, 1, 3))

    @staticmethod
    def _pixel_moments(x, spp, w, h):
        """Σx and Σx² per pixel and channel of the lanes' sample values; lanes are pixel-major
        (``ADIntegrator.sample_rays``), so a lane's pixel is lane // spp. Ignores the reconstruction
        filter: the variance of a pixel's own samples, as PPG's inverse-variance weights assume."""
        sums = dr.zeros(mi.Float, w * h * 6)
        pixel = (dr.arange(mi.UInt32, dr.width(x)) // spp) * 6
        for c in range(3):
            dr.scatter_reduce(dr.ReduceOp.Add, sums, x[c], pixel + c)
            dr.scatter_reduce(dr.ReduceOp.Add, sums, x[c] * x[c], pixel + 3 + c)
        return sums

    # ------------------------------------------------------------------------------------------
    # Loop drivers
    # ------------------------------------------------------------------------------------------
    def _initial_state(self, ray) -> PathState:
        n = dr.width(ray.o)
        return PathState(
            ray=ray, beta=mi.Spectrum(1.0), eta=mi.Float(1.0), depth=mi.UInt32(0), L=mi.Spectrum(0.0),
            # as path.cpp: with an environment emitter every camera ray counts (misses see it)
            valid_ray=mi.Bool(self.scene.environment() is not None), prev_it=dr.zeros(mi.Interaction3f), prev_pdf=mi.Float(1.0),
            prev_delta=mi.Bool(True), active=dr.full(mi.Bool, self.max_depth > 0, n), n_bad=mi.UInt32(0))

    def _megakernel(self, state, sampler):
        def body(state, sampler):
            state, _ = self._bounce(state, sampler, coherent=state.depth == 0)
            return state, sampler

        state, sampler = dr.while_loop(state=(state, sampler), cond=lambda state, sampler: state.active,
                                       body=body, labels=("state", "sampler"), label="guided_path",
                                       mode="symbolic")
        return state

    def _wavefront(self, state, sampler, collect):
        if self.config.compaction == "on" and not collect:
            return self._wavefront_compacted(state, sampler)
        bounces, lanes = [], []
        stats = {"bounces": 0}
        bounce = 0
        while True:
            state, out = self._bounce(state, sampler, coherent=bounce == 0, collect=collect)
            dr.schedule(state, out)
            sampler.schedule_state()
            dr.eval()
            lanes.append(dr.count(state.active)[0] if dr.width(state.active) else 0)
            if collect:
                bounces.append(self._compress_records(out))
            bounce += 1
            if lanes[-1] == 0:
                break
        stats.update(bounces=bounce, live_lanes=[int(x) for x in lanes])
        records = self._finish_records(bounces) if collect else None
        return state, records, stats

    def _wavefront_compacted(self, state, sampler):
        """Wavefront that gathers the live lanes into a narrower wavefront once few are left.

        ``mi.Sampler`` state cannot be gathered, so path sampling here draws from per-lane PCG32
        streams keyed by the sample index and salted by the pass seed (never the sampler's own TEA
        seeding, which would replay its stream: tracer.md pitfall 6). The estimate is therefore
        statistically equal to, not bit-equal with, the uncompacted one (tested). Training passes
        never compact: their records index per-bounce arrays by lane.
        """
        n = dr.width(state.active)
        salt = sampler.next_1d()  # one draw of the seeded sampler decorrelates passes
        dr.eval(salt)
        index = dr.arange(mi.UInt32, n)
        rng = LaneRNG(index, salt)
        L_out, valid_out, bad_out = dr.zeros(mi.Spectrum, n), dr.zeros(mi.Bool, n), dr.zeros(mi.UInt32, n)
        lanes, bounce, compactions = [], 0, 0
        while True:
            state, _ = self._bounce(state, rng, coherent=bounce == 0)
            dr.schedule(state, rng)
            dr.eval()
            live = int(dr.count(state.active)[0])
            lanes.append(live)
            bounce += 1
            width = dr.width(state.active)
            if live == 0 or live < self.config.compact_below * width:
                # finished lanes hand their radiance to the full-size outputs, the rest move down
                done = dr.compress(~state.active)
                target = dr.gather(mi.UInt32, index, done)
                dr.scatter(L_out, dr.gather(mi.Spectrum, state.L, done), target)
                dr.scatter(valid_out, dr.gather(mi.Bool, state.valid_ray, done), target)
                dr.scatter(bad_out, dr.gather(mi.UInt32, state.n_bad, done), target)
                if live == 0:
                    break
                keep = dr.compress(state.active)
                state = dr.gather(PathState, state, keep)
                rng = rng.gather(keep)
                index = dr.gather(mi.UInt32, index, keep)
                dr.eval(state, rng, index, L_out, valid_out, bad_out)
                compactions += 1
        final = dr.zeros(PathState, n)
        final.L, final.valid_ray, final.n_bad = L_out, valid_out, bad_out
        return final, None, {"bounces": bounce, "live_lanes": lanes, "compactions": compactions}

    # ------------------------------------------------------------------------------------------
    # The bounce body shared by both loops
    # ------------------------------------------------------------------------------------------
    def _bounce(self, s: PathState, sampler, coherent, collect: bool = False):
        """One path vertex for every lane: emission, NEE, BSDF/guide sampling, MIS, Russian roulette.

        Sampler dimensions per bounce, in path.cpp order: NEE 2D (if NEE), BSDF 1D + 2D, strategy
        selection 1D (guided methods only), RR 1D (if RR). Every state update is masked by
        ``s.active`` so the same code is correct in the wavefront, where dead lanes are not skipped.
        """
        scene, active = self.scene, s.active
        si = scene.ray_intersect(s.ray, ray_flags=mi.RayFlags.All, coherent=coherent, active=active)

        # ---- Emission at the hit (area emitter or environment), MIS-weighted against NEE ---------------
        ds = mi.DirectionSample3f(scene, si, s.prev_it)
        Le = s.beta * ds.emitter.eval(si, active & (s.prev_pdf > 0))
        if self.nee:
            em_pdf = scene.pdf_emitter_direction(s.prev_it, ds, active & ~s.prev_delta)
            emitted = Le * _mis(s.prev_pdf, em_pdf, self.power)
        else:
            emitted = Le

        active_next = active & (s.depth + 1 < self.max_depth) & si.is_valid()
        bsdf = si.bsdf(s.ray)
        smooth = mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
        ctx = mi.BSDFContext()

        # ---- Next-event estimation: sample a light (only where another bounce is allowed) -------------
        if self.nee:
            active_em = active_next & smooth
            ds_em, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), True, active_em)
            active_em &= ds_em.pdf != 0.0
            wo_em_local = si.to_local(ds_em.d)
        else:
            wo_em_local = dr.zeros(mi.Vector3f)

        # ---- BSDF sample, and f/pdf at the light direction, in one call ---------------------------------
        s1, s2 = sampler.next_1d(), sampler.next_2d()
        f_em, pdf_em_bsdf, bs, bsdf_weight = bsdf.eval_pdf_sample(ctx, si, wo_em_local, s1, s2,
                                                                  active & si.is_valid())
        sampled_delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
        wo = si.to_world(bs.wo)
        weight, eta = bsdf_weight, bs.eta
        pdf_wo, pdf_em = bs.pdf, pdf_em_bsdf
        guided = active_next & smooth

        # ---- Guided one-sample mixture (skipped entirely for PT) -----------------------------------------
        if self.guided:
            u_select = sampler.next_1d()
            query = Query(p=si.p, n=si.sh_frame.n, wi=si.to_world(si.wi),
                          roughness=bsdf_roughness(bsdf, si, guided) if self.product else None)
            wo_em = si.to_world(wo_em_local) if self.nee else dr.zeros(mi.Vector3f)
            # A guide whose alpha is a constant lets the strategy be chosen before the call, so a host
            # guide evaluates its conditional once per lane: at its own sample or at the BSDF's.
            fixed = self.guide.fixed_bsdf_fraction
            pick = None if fixed is None else guided & (u_select >= fixed)
            g = self._guide_vertex(query, s2, wo, wo_em, guided, (si, bs, bsdf_weight, f_em, pdf_em_bsdf, u_select),
                                   pick)
            # A non-finite guide output is counted; alpha falls back to 1 (BSDF sampling) and a bad
            # pdf to 0, so it can never reach the image (pitfalls H7).
            bad_guide = guided & ~(dr.isfinite(g.alpha) & dr.isfinite(g.pdf_wo) & dr.isfinite(g.pdf_bsdf)
                                   & dr.isfinite(g.pdf_nee) & _finite(g.wo))
            g.pdf_wo, g.pdf_bsdf, g.pdf_nee = (dr.select(dr.isfinite(x), x, 0.0) for x in (g.pdf_wo, g.pdf_bsdf, g.pdf_nee))
            alpha = dr.select(guided & dr.isfinite(g.alpha), dr.clip(g.alpha, 0.0, 1.0), 1.0)
            pick_guide = guided & (u_select >= alpha)
            f_g, pdf_g_bsdf = bsdf.eval_pdf(ctx, si, si.to_local(g.wo), pick_guide)
            delta_pick = ~pick_guide & sampled_delta
            p_bsdf_wo = dr.select(pick_guide, pdf_g_bsdf, bs.pdf)
            p_guide_wo = dr.select(pick_guide, g.pdf_wo, g.pdf_bsdf)
            pdf_mix = alpha * p_bsdf_wo + (1.0 - alpha) * p_guide_wo
            f_wo = dr.select(pick_guide, f_g, bsdf_weight * bs.pdf)
            weight = dr.select(delta_pick, bsdf_weight / alpha,
                               dr.select(pdf_mix > 0, f_wo / pdf_mix, 0.0))
            wo = dr.select(pick_guide, g.wo, wo)
            eta = dr.select(pick_guide, 1.0, bs.eta)  # RR's eta factor is only known for BSDF samples
            pdf_wo = dr.select(delta_pick, bs.pdf, pdf_mix)
            pdf_em = alpha * pdf_em_bsdf + (1.0 - alpha) * g.pdf_nee
            sampled_delta = delta_pick
            null = ~pick_guide & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
        else:
            bad_guide = mi.Bool(False)
            f_wo = bsdf_weight * bs.pdf
            null = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)

        # ---- NEE contribution with the (mixture) BSDF pdf in its MIS weight -------------------------------
        if self.nee:
            mis_em = dr.select(ds_em.delta, 1.0, _mis(ds_em.pdf, pdf_em, self.power))
            nee_L = dr.select(active_em, s.beta * f_em * em_weight * mis_em, 0.0)
        else:
            nee_L = mi.Spectrum(0.0)

        # ---- Accumulate; non-finite contributions are dropped and counted ----------------------------------
        emitted = dr.select(active, emitted, 0.0)
        bad_em, bad_nee = ~_finite(emitted), ~_finite(nee_L)
        emitted = dr.select(bad_em, 0.0, emitted)
        nee_L = dr.select(bad_nee, 0.0, nee_L)
        L = s.L + emitted + nee_L

        # ---- Continue the path ---------------------------------------------------------------------------
        beta_next = s.beta * weight
        depth = dr.select(active & si.is_valid(), s.depth + 1, s.depth)
        eta_next = s.eta * eta
        beta_max = dr.max(beta_next)
        bad_beta = active_next & ~dr.isfinite(beta_max)
        alive = active_next & (beta_max != 0.0) & ~bad_beta
        beta_rr = beta_next
        if self.config.russian_roulette:
            rr_prob = dr.minimum(beta_max * dr.square(eta_next), 0.95)
            rr_active = depth >= self.config.rr_depth
            rr_continue = sampler.next_1d() < rr_prob
            beta_rr = dr.select(rr_active, beta_next * dr.rcp(rr_prob), beta_next)
            alive &= ~rr_active | rr_continue

        n_bad = s.n_bad + dr.select(active & (bad_em | bad_nee | bad_beta | bad_guide), 1, 0)
        new = PathState(
            ray=si.spawn_ray(wo), beta=beta_rr, eta=eta_next, depth=depth, L=L,
            valid_ray=s.valid_ray | (active & si.is_valid() & ~null), prev_it=_interaction(si),
            prev_pdf=pdf_wo, prev_delta=sampled_delta, active=alive, n_bad=n_bad)

        out = None
        if collect:
            # Training record at this vertex: guided (smooth BSDF, another bounce allowed), the sample
            # was not a delta lobe and the path went on with a finite, non-zero throughput.
            raw = dr.select(active, Le, 0.0)
            out = dict(
                emitted=emitted, emitted_raw=dr.select(_finite(raw), raw, 0.0), nee=nee_L,
                record=guided & ~sampled_delta & (beta_max != 0.0) & ~bad_beta, p=si.p, n=si.sh_frame.n,
                wi=si.to_world(si.wi), wo=wo, pdf=pdf_wo, bsdf_cos=f_wo, beta_next=beta_next)
            # the light sample itself (PPG's kickstart splats it as a record of its own)
            nee_sample = None if not self.nee else (
                ds_em.d, dr.select(active_em & ~ds_em.delta, ds_em.pdf, 0.0), em_weight * ds_em.pdf * mis_em, f_em)
            self._vertex_properties(out, si, bsdf, s.beta, nee_L, smooth & active & si.is_valid(),
                                    (p_bsdf_wo, p_guide_wo) if self.guided else (bs.pdf, mi.Float(0.0)), nee_sample)
        return new, out

    def _vertex_properties(self, out, si, bsdf, beta, nee_L, query, pdfs, nee_sample=None):
        """The optional record fields the guide asked for (Records), added to the bounce's outputs."""
        wanted = self._record_fields()
        if wanted & NEE_SAMPLE_FIELDS:
            if nee_sample is None:  # no NEE in this pass
                zero = dr.zeros(mi.Float, dr.width(si.p))
                out["nee_wo"], out["nee_pdf"] = dr.zeros(mi.Vector3f, dr.width(si.p)), zero
                out["nee_Li"], out["nee_bsdf_cos"] = mi.Spectrum(zero), mi.Spectrum(zero)
            else:
                d, pdf, Li, fcos = nee_sample
                ok = (pdf > 0) & _finite(Li) & _finite(fcos) & dr.isfinite(pdf)
                out["nee_wo"], out["nee_pdf"] = d, dr.select(ok, pdf, 0.0)
                out["nee_Li"], out["nee_bsdf_cos"] = dr.select(ok, Li, 0.0), dr.select(ok, fcos, 0.0)
        if "pdf_bsdf" in wanted or "pdf_guide" in wanted:
            out["pdf_bsdf"], out["pdf_guide"] = pdfs
        if "Ls_nee" in wanted:
            out["Ls_nee"] = dr.select(beta > 0, nee_L / beta, 0.0)
        need_next = bool(wanted & NEXT_VERTEX_FIELDS)
        if need_next:
            out["query"] = query
        if need_next or "roughness" in wanted:
            out["roughness"] = bsdf_roughness(bsdf, si, query)
        if need_next or "albedo_diffuse" in wanted or "albedo_specular" in wanted:
            out["albedo_diffuse"] = mi.Spectrum(bsdf.eval_diffuse_reflectance(si, query))
            out["albedo_specular"] = mi.Spectrum(bsdf.eval_attribute("specular_reflectance", si, query))

    def _guide_vertex(self, query, u2, wo_bsdf, wo_em, guided, evaluated, pick=None) -> GuideVertex:
        """Ask the guide; host guides get an evaluated, compacted batch of the lanes that need it."""
        if not self.guide.host:
            return self.guide.vertex(query, u2, wo_bsdf, wo_em, guided, pick=pick)
        # Evaluate the first half of the bounce once, so the second kernel reads it instead of
        # recomputing the intersection (one intersection per vertex, not two).
        dr.eval(query, u2, wo_bsdf, wo_em, guided, pick, *evaluated)
        dr.sync_thread()
        t0 = time.perf_counter()
        try:
            return self._host_guide_call(query, u2, wo_bsdf, wo_em, guided, pick)
        finally:
            dr.sync_thread()
            self.guide_seconds += time.perf_counter() - t0

    def _host_guide_call(self, query, u2, wo_bsdf, wo_em, guided, pick=None) -> GuideVertex:
        """Compact the lanes that need a query, call the host guide, scatter its answers back."""
        n = dr.width(guided)
        idx = dr.compress(guided)
        m = dr.width(idx)
        out = GuideVertex(alpha=dr.full(mi.Float, 1.0, n), wo=dr.zeros(mi.Vector3f, n),
                          pdf_wo=dr.zeros(mi.Float, n), pdf_bsdf=dr.zeros(mi.Float, n),
                          pdf_nee=dr.zeros(mi.Float, n))
        if m == 0:
            return out
        take = lambda x: dr.gather(type(x), x, idx)  # noqa: E731
        q = Query(p=take(query.p), n=take(query.n), wi=take(query.wi),
                  roughness=None if query.roughness is None else take(query.roughness))
        g = self.guide.vertex(q, take(u2), take(wo_bsdf), take(wo_em), dr.full(mi.Bool, True, m),
                              pick=None if pick is None else take(pick))
        for name in ("alpha", "wo", "pdf_wo", "pdf_bsdf", "pdf_nee"):
            value = getattr(g, name)
            target = getattr(out, name)
            dr.scatter(target, type(target)(value), idx)
        # The guide's outputs may alias host buffers that it reuses: copy them into Dr.Jit now.
        dr.eval(out)
        return out

    # ------------------------------------------------------------------------------------------
    # Training records
    # ------------------------------------------------------------------------------------------
    def _record_fields(self) -> set:
        """Fields the guide asked for (a guide that declares none gets the basic ones)."""
        return set(self.guide.record_fields) or set(BASIC_RECORD_FIELDS)

    def _compress_records(self, out):
        """Keep this bounce's per-lane contributions (full width) and its records (compacted).

        Only the asked-for vertex fields are gathered; pdf and beta_next are always needed (Li, checks).
        With ``next_*`` fields the vertex properties stay at full width, for the previous bounce's
        records to gather by lane."""
        idx = dr.compress(out["record"])
        fields = {"lane": idx}
        wanted = self._record_fields()
        own = wanted & (RECORD_FIELDS - NEXT_VERTEX_FIELDS - {"Li", "bounce", "sample_index", "beta"})
        for name in sorted(own | {"pdf", "beta_next"}):
            x = out[name]
            fields[name] = dr.gather(type(x), x, idx)
        keep = ("emitted", "emitted_raw", "nee")
        if wanted & NEXT_VERTEX_FIELDS:
            keep += ("query", "p", "n", "roughness", "albedo_diffuse", "albedo_specular")
        contrib = {k: out[k] for k in keep}
        dr.eval(fields, contrib)
        return contrib, fields

    def _finish_records(self, bounces) -> Records:
        """Li at a record of bounce k = (contributions registered after it) / throughput after it.

        acc_k = E'_{k+1} + NEE_{k+1} + sum_{j >= k+2} (E_j + NEE_j), where E'_{k+1} is the emission at
        the next vertex as ``record_target`` says: MIS-weighted as rendered, unweighted, or none.
        NEE done at the record's own vertex belongs to its outgoing radiance and is never included.
        Suffix sums are built back to front, so nothing is subtracted (no cancellation).
        """
        target = self.config.record_target
        wanted = self._record_fields()
        n_bounces = len(bounces)
        zero = mi.Spectrum(0.0)
        suffix = [zero] * (n_bounces + 2)  # suffix[j] = sum_{i >= j} (E_i + NEE_i)
        for j in range(n_bounces - 1, -1, -1):
            contrib, _ = bounces[j]
            suffix[j] = suffix[j + 1] + contrib["emitted"] + contrib["nee"]
            dr.eval(suffix[j])
        parts = {name: [] for name in (wanted | {"Li"}) & RECORD_FIELDS}
        counts = {"candidates": 0, "dropped_nonfinite": 0, "dropped_zero_pdf": 0}
        for k in range(n_bounces):
            _, f = bounces[k]
            if dr.width(f["lane"]) == 0:
                continue
            if k + 1 < n_bounces:
                nxt, _ = bounces[k + 1]
                first = {"weighted": nxt["emitted"], "full": nxt["emitted_raw"], "indirect": zero}[target]
                acc = first + nxt["nee"] + suffix[k + 2]
            else:
                acc = zero
            acc = dr.gather(mi.Spectrum, acc, f["lane"]) if dr.width(acc) > 1 else mi.Spectrum(acc)
            beta = f["beta_next"]
            Li = dr.select(beta > 0, acc / beta, 0.0)
            extra = {"beta": beta}
            if wanted & NEXT_VERTEX_FIELDS:
                extra.update(self._next_vertex(bounces[k + 1][0] if k + 1 < n_bounces else None, f["lane"],
                                               target, beta))
            keep = _finite(Li) & dr.isfinite(f["pdf"]) & (f["pdf"] > 0)
            counts["candidates"] += dr.width(f["lane"])
            counts["dropped_nonfinite"] += int(dr.count(~_finite(Li) | ~dr.isfinite(f["pdf"]))[0])
            counts["dropped_zero_pdf"] += int(dr.count(dr.isfinite(f["pdf"]) & (f["pdf"] <= 0))[0])
            sel = dr.compress(keep)
            values = {"Li": Li, "bounce": dr.full(mi.UInt32, k, dr.width(f["lane"])), "sample_index": f["lane"],
                      **extra, **{name: f[name] for name in wanted & f.keys()}}
            for name in parts:
                x = values[name]
                parts[name].append(dr.gather(type(x), x, sel))
        rec = Records(counts=counts)
        size = 0
        for name, chunks in parts.items():
            if not chunks:
                continue
            merged = chunks[0] if len(chunks) == 1 else _concat(chunks)
            dr.eval(merged)
            setattr(rec, name, merged)
            size = dr.width(merged)
        rec.size = size
        counts["kept"] = size
        return rec


    @staticmethod
    def _next_vertex(nxt, lane, target, beta) -> dict:
        """``next_*`` record fields: the vertex each record's ray reached, gathered by lane."""
        m = dr.width(lane)
        if nxt is None:  # the path loop ended with this bounce: no next vertex was traced
            zero3 = dr.zeros(mi.Vector3f, m)
            return {"next_query": dr.zeros(mi.Bool, m), "next_p": zero3, "next_n": zero3,
                    "next_roughness": dr.zeros(mi.Float, m), "next_albedo_diffuse": dr.zeros(mi.Spectrum, m),
                    "next_albedo_specular": dr.zeros(mi.Spectrum, m), "next_Le": dr.zeros(mi.Spectrum, m)}
        take = lambda x: dr.gather(type(x), x, lane)  # noqa: E731
        first = {"weighted": nxt["emitted"], "full": nxt["emitted_raw"]}.get(target)
        Le = dr.zeros(mi.Spectrum, m) if first is None else take(first)
        return {"next_query": take(nxt["query"]), "next_p": mi.Vector3f(take(nxt["p"])), "next_n": take(nxt["n"]),
                "next_roughness": take(nxt["roughness"]), "next_albedo_diffuse": take(nxt["albedo_diffuse"]),
                "next_albedo_specular": take(nxt["albedo_specular"]),
                "next_Le": dr.select(beta > 0, Le / beta, 0.0)}


class LaneRNG:
    """Per-lane PCG32 streams with the sampler interface the bounce body uses (``next_1d``/``next_2d``).

    Stream of lane i is selected by its sample index, its start state by the pass's salt, so lanes
    stay independent after gathers and passes with different seeds differ."""

    def __init__(self, index, salt, rng=None):
        if rng is None:
            seed = mi.UInt64(dr.reinterpret_array(mi.UInt32, salt)) * 0x9E3779B97F4A7C15
            rng = mi.PCG32(dr.width(index), initstate=seed, initseq=mi.UInt64(index))
        self.rng = rng

    def next_1d(self):
        return self.rng.next_float32()

    def next_2d(self):
        return mi.Point2f(self.rng.next_float32(), self.rng.next_float32())

    def gather(self, idx):
        return LaneRNG(None, None, dr.gather(mi.PCG32, self.rng, idx))

    DRJIT_STRUCT = {"rng": mi.PCG32}


def _concat(chunks):
    """Concatenate Dr.Jit arrays of one type along the lane axis."""
    t = type(chunks[0])
    if dr.depth_v(t) > 1:
        return t(*[_concat([c[i] for c in chunks]) for i in range(len(chunks[0]))])
    out = dr.empty(t, sum(dr.width(c) for c in chunks))
    offset = 0
    for c in chunks:
        w = dr.width(c)
        dr.scatter(out, c, dr.arange(mi.UInt32, w) + offset)
        offset += w
    return out


def native_render(scene, max_depth: int, spp: int, seed: int = 0, rr_depth: int = 5) -> np.ndarray:
    """Mitsuba's own ``path`` integrator at the same depth (the reference estimator)."""
    integrator = mi.load_dict({"type": "path", "max_depth": max_depth, "rr_depth": rr_depth})
    image = mi.render(scene, integrator=integrator, spp=spp, seed=seed)
    return np.array(image)[..., :3]


def tracer_config_dict(config: TracerConfig) -> dict:
    """Effective tracer settings, as written beside every result (pitfalls G7)."""
    d = dataclasses.asdict(config)
    d["mitsuba_max_depth"] = config.max_depth
    return d
