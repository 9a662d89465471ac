"""``python -m harness stress``: every registered method (or the named ones) against numerical stress
cases, one pass/fail table with the counts behind each verdict.

Record cases (a guide trained through its own ``update`` on synthetic records, the registry contract's
fit of :mod:`harness.checks.contract`, with a share of every pass poisoned): NaN, Inf, negative radiance,
zero pdf and subnormal pdf at 1 %, radiance 1e30 at 0.1 %, a pass of nothing but NaN records, and a
long training (``--long`` passes). Each must leave:

* no NaN/Inf in the guide's state (every tensor and float array it holds, networks included),
* a finite sampler: finite directions, pdf > 0 and finite, pdf(direction) finite, ∫pdf = 1 within 2 %
  (the contract's MIS estimate of the integral from the guide's samples and uniform ones),
* a finite image through the shared tracer,
* every unusable record (NaN, Inf, zero pdf) counted in ``UpdateResult.rejected``: the guide may keep
  negative, subnormal-pdf and huge records, but must not lose one silently.

``seam-pole`` gives a fifth of the records a direction exactly on a pole or an azimuth seam of every
axis convention, and also checks the pdf at such directions and samples drawn from the corners and
the middle of the unit square (u2 = 0, 1/2, 1 - 2^-24). ``max-lr-long`` is the long training at every
learning rate at the maximum its config accepts (``GuideConfig.MAX_LEARNING_RATES``; "–" for methods
without one).

Scene cases (one small training + render cell through :func:`harness.experiment.cell.run_cell`): no emitter,
delta-only surfaces, an environment light only, a single triangle, an area light at 1e-6 and 1e6
times its radiance, a sun of 1e-4 sr in an environment map, an area light of 1e-6 of the scene's
surface area, the scene scaled to 1e-3 and 1e4 units and moved 1e4 units from the origin, and a camera
that sees every surface at a grazing angle. Each must finish without an exception, with a finite
image, and (where the native reference is not black) unbiased: its image mean within
:data:`Z_MAX` standard errors of the native reference's, the error estimated from the per-pixel
differences (pixels are independent given the guide, and each pass is unbiased given the guide
before it, so the mean's variance is the pixel variance over the pixel count). Every case has its own
seed (:func:`case_seed`): the five cases of :data:`ROOM_UNDER_SCALING` render one room under a change
of units, and with one seed their z-scores were one draw repeated, not five checks. Each case is sized
(:data:`FILM`, :data:`CASE_SPP`) so that its z-test detects a 1 % bias of the image mean with 80 %
power, and its row says the bias it can see (:func:`detectable_bias`); the mirror room needs 16,384
spp for that, the sun 256, the others 64.

``door-poisoned`` trains on a real scene's records instead of synthetic ones: the door's own
training passes, 1 % of each pass's records given a NaN radiance and 1 % a zero pdf.

Writes ``<out>/table.md`` and ``<out>/table.csv`` (method x case: ``pass`` or ``FAIL``, with the
counts); ``--quick`` runs a subset (the fast test suite uses it). Methods that do not train (PT) have
no record cases ("–"). ``--robustness`` adds a section for the harness itself (:mod:`harness.checks.robust`:
bad inputs through the CLI, a sweep killed and resumed, corrupt cell files, a failing disk).
"""
from __future__ import annotations

import os
import time

import numpy as np

from harness.errors import UserError
from harness.render.backend import init
from harness.checks.robust import Outcome
from harness.files import write_atomic

RECORD_CASES = {  # name -> (kind, share of each pass, passes)
    "nan-1%": ("nan", 0.01, 3), "inf-1%": ("inf", 0.01, 3), "negative-1%": ("negative", 0.01, 3),
    "zero-pdf-1%": ("zero-pdf", 0.01, 3), "subnormal-pdf-1%": ("subnormal-pdf", 0.01, 3),
    "huge-0.1%": ("huge", 0.001, 3), "all-nan-pass": ("nan", 1.0, 3), "seam-pole": ("seam-pole", 0.2, 3),
    "long-training": (None, 0.0, 24), "max-lr-long": (None, 0.0, 24),
    "door-poisoned": ("nan", 0.01, 3),   # the door's own records, a share made NaN (Li) and zero (pdf)
}
UNUSABLE = {"nan", "inf", "zero-pdf"}  # no method can learn from these: each must be counted
SCENE_CASES = ("no-emitter", "delta-only", "environment-only", "single-triangle", "light-1e-6", "light-1e6",
               "sun-1e-4sr", "tiny-light", "scale-1e-3", "scale-1e4", "far-from-origin", "grazing-camera")
QUICK = ("nan-1%", "all-nan-pass", "zero-pdf-1%", "door-poisoned", "no-emitter", "light-1e6")
#: the cases that render one room under a change of units (its light's scale, the scene's size or
#: place): the same estimate were they drawn with one seed, so each case has its own (:func:`case_seed`)
ROOM_UNDER_SCALING = ("light-1e-6", "light-1e6", "scale-1e-3", "scale-1e4", "far-from-origin")


def case_seed(case: str) -> int:
    """The run seed of a scene case's cell (its native reference is offset by it too): distinct per case,
    so the five room-under-scaling cases are five independent draws, not one draw five times."""
    return 3 + 101 * SCENE_CASES.index(case)
Z_MAX = 3.0  # unbiasedness: |image mean - reference mean| within 3 standard errors
Z_POWER = 0.8416  # the normal quantile of 80 %: a bias of (Z_MAX + Z_POWER) standard errors fires 4 times in 5


# ---- guide state -------------------------------------------------------------------------------------
def nonfinite_state(obj, path: str = "guide", depth: int = 0, seen=None) -> list[str]:
    """Attribute paths of ``obj`` holding NaN/Inf: torch tensors and modules' parameters and buffers,
    NumPy float arrays, Dr.Jit float arrays, recursively through attributes, lists, tuples and dicts."""
    import torch
    seen = set() if seen is None else seen
    if id(obj) in seen or depth > 6:
        return []
    seen.add(id(obj))
    bad = []
    if isinstance(obj, torch.nn.Module):
        for name, t in list(obj.named_parameters()) + list(obj.named_buffers()):
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                bad.append(f"{path}.{name}")
        return bad
    if isinstance(obj, torch.Tensor):
        return [path] if obj.is_floating_point() and not bool(torch.isfinite(obj).all()) else []
    if isinstance(obj, np.ndarray):
        return [path] if obj.dtype.kind == "f" and not np.all(np.isfinite(obj)) else []
    if type(obj).__module__.startswith("drjit"):
        try:
            a = np.asarray(obj)
        except (TypeError, ValueError, RuntimeError):
            return []
        return [path] if a.dtype.kind == "f" and not np.all(np.isfinite(a)) else []
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, (list, tuple)):
        items = enumerate(obj)
    elif hasattr(obj, "__dict__") and not isinstance(obj, type) and type(obj).__module__.split(".")[0] in (
            "methods", "harness", "tests", "helpers", "__main__"):
        items = vars(obj).items()
    else:
        return []
    for key, value in items:
        if key in ("scene", "tracer", "analysis"):  # the scene is not the guide's state
            continue
        bad += nonfinite_state(value, f"{path}.{key}" if isinstance(key, str) else f"{path}[{key}]", depth + 1, seen)
    return bad


# ---- record cases ------------------------------------------------------------------------------------
def record_case(method: str, case: str, long_passes: int = 24, factory: str | None = None) -> Outcome:
    """One record case for registry method ``method`` (or the guide class ``factory``, "module:Class")."""
    import methods
    from harness.checks import contract
    from harness.render.tracer import Tracer, TracerConfig
    kind, share, passes = RECORD_CASES[case]
    if case == "door-poisoned":
        return door_record_case(method, share, passes, factory)
    if case in ("long-training", "max-lr-long"):
        passes = long_passes
    guide0 = methods.create(factory or method)
    if not guide0.needs_training:
        return Outcome(None, "does not train")
    rates = dict(guide0.config.MAX_LEARNING_RATES)
    if case == "max-lr-long":
        if not rates:
            return Outcome(None, "has no learning rate")
        guide0 = methods.create(factory or method, rates)
    fit = contract.Fit(_box(), "two-lights", passes=passes, n=20_000, bad=kind, bad_share=share, bad_every_pass=True)
    tracer = Tracer(fit.scene, TracerConfig(), guide0)
    guide = tracer.guide
    problems = []
    try:
        results = contract.train_on_synthetic(guide, fit)
    except Exception as exc:  # noqa: BLE001 - a crash is the finding
        return Outcome(False, f"update raised {type(exc).__name__}: {str(exc).splitlines()[0][:120]}")
    rejected = sum(r.rejected for r in results)
    injected = fit.injected
    counts = f"{injected} bad records, {rejected} rejected"
    if case == "seam-pole":
        counts = f"{injected} records on poles/seams, {rejected} rejected"
    elif case == "max-lr-long":
        counts = f"{passes} passes at " + ", ".join(f"{k} {v:g}" for k, v in rates.items())
    if kind in UNUSABLE and rejected < injected:
        problems.append(f"only {rejected} of {injected} unusable records counted")
    bad_state = nonfinite_state(guide)
    if bad_state:
        problems.append("non-finite state: " + ", ".join(bad_state[:3]))
    problems += sampler_health(guide, fit)
    if case == "seam-pole":
        problems += seam_pole_health(guide, fit)
    image = tracer.render_pass(4, 11).image
    if not np.all(np.isfinite(image)):
        problems.append(f"{int(np.sum(~np.isfinite(image)))} non-finite pixels")
    return Outcome(not problems, "; ".join([counts] + problems))


def door_record_case(method: str, share: float, passes: int, factory: str | None = None) -> Outcome:
    """Training on a real scene's records with poison in them: the door at 48 x 27, ``passes``
    training passes of 4 spp through the tracer, and in each pass's records a ``share`` with a NaN
    incident radiance and another with a zero pdf (unusable for any method: every one must be
    counted), then the same health checks as the synthetic cases (state, sampler at the scene's
    centre, image)."""
    import mitsuba as mi

    import methods
    from harness.checks import contract
    from harness.experiment.cell import learn_from_pass
    from harness.render import loading
    from harness.render.tracer import Tracer, TracerConfig
    guide0 = methods.create(factory or method)
    if not guide0.needs_training:
        return Outcome(None, "does not train")
    scene = loading.load("door", 48, 27)[0]
    tracer = Tracer(scene, TracerConfig(), guide0)
    guide = tracer.guide
    rng = np.random.default_rng(17)
    injected = rejected = records = 0
    try:
        for i in range(passes):
            res = tracer.render_pass(4, 300 + i, collect=True, moments=guide.image_moments)
            rec = res.records
            n = rec.size
            pick = rng.random(n)
            nan_rows, zero_rows = pick < share, (pick >= share) & (pick < 2 * share)
            Li = np.array(rec.Li, np.float32)            # (3, n)
            Li[:, nan_rows] = np.nan
            rec.Li = mi.Color3f(Li)
            pdf = np.array(rec.pdf, np.float32)
            pdf[zero_rows] = 0.0
            rec.pdf = mi.Float(pdf)
            injected += int(nan_rows.sum() + zero_rows.sum())
            records += n
            rejected += learn_from_pass(guide, res).rejected
        guide.end_training()
    except Exception as exc:  # noqa: BLE001 - a crash is the finding
        return Outcome(False, f"update raised {type(exc).__name__}: {str(exc).splitlines()[0][:120]}")
    problems = []
    if rejected < injected:
        problems.append(f"only {rejected} of {injected} unusable records counted")
    bad_state = nonfinite_state(guide)
    if bad_state:
        problems.append("non-finite state: " + ", ".join(bad_state[:3]))
    problems += sampler_health(guide, contract.Fit(scene, "two-lights"))
    image = tracer.render_pass(4, 11).image
    if not np.all(np.isfinite(image)):
        problems.append(f"{int(np.sum(~np.isfinite(image)))} non-finite pixels")
    detail = f"{records} door records, {injected} poisoned, {rejected} rejected"
    return Outcome(not problems, "; ".join([detail] + problems))


def sampler_health(guide, fit, n: int = 100_000) -> list[str]:
    """Finite directions and pdfs at the fit's query, and ∫pdf = 1 within 2 % by the contract's MIS
    estimate: a health check, not a precision one (that estimate misses scale errors of 5-30 % on
    peaked guides; the contract's quadrature sees 0.3 %, :mod:`harness.checks.sensitivity`)."""
    import mitsuba as mi

    from harness.checks import contract
    rng = np.random.default_rng(5)
    u2 = mi.Point2f(rng.random((2, n)).astype(np.float32))
    wo, pdf = guide.sample(contract.query(fit, n), u2, mi.Bool(True))
    wo_np, pdf_np = np.array(wo, np.float64), np.array(pdf, np.float64)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    at_uniform = np.array(guide.pdf(contract.query(fit, n), mi.Vector3f(np.ascontiguousarray(d.T, np.float32)),
                                    mi.Bool(True)), np.float64)
    problems = []
    if not (np.all(np.isfinite(wo_np)) and np.all(np.isfinite(pdf_np)) and np.all(pdf_np > 0)):
        problems.append("sampler returned non-finite directions or pdf <= 0")
    if not np.all(np.isfinite(at_uniform)) or np.any(at_uniform < 0):
        problems.append("pdf non-finite or negative")
    else:
        ok = np.isfinite(pdf_np) & (pdf_np > 0)
        integral = contract.pdf_integral(pdf_np[ok], at_uniform)
        if not abs(integral - 1.0) < 0.02:
            problems.append(f"∫pdf = {integral:.4f}")
    return problems


def seam_pole_health(guide, fit) -> list[str]:
    """Finite, non-negative pdfs at directions exactly on poles and seams; finite unit directions with
    a finite positive pdf from u2 at the corners, edges and middle of the unit square."""
    import mitsuba as mi

    from harness.checks import contract
    d = contract.seam_pole_directions(3000, np.random.default_rng(9))
    d = np.concatenate([np.concatenate([np.eye(3), -np.eye(3)]), d])
    at = np.array(guide.pdf(contract.query(fit, len(d)), mi.Vector3f(np.ascontiguousarray(d.T, np.float32)),
                            mi.Bool(True)), np.float64)
    problems = []
    if not (np.all(np.isfinite(at)) and np.all(at >= 0)):
        problems.append(f"pdf non-finite or negative at {int(np.sum(~(np.isfinite(at) & (at >= 0))))} pole/seam directions")
    edge = np.array([0.0, 0.5, 1.0 - 2.0 ** -24], np.float32)
    u = np.array(np.meshgrid(edge, edge)).reshape(2, -1)
    wo, pdf = guide.sample(contract.query(fit, u.shape[1]), mi.Point2f(u), mi.Bool(True))
    wo, pdf = np.array(wo, np.float64), np.array(pdf, np.float64)
    norm = np.linalg.norm(wo, axis=0)
    if not (np.all(np.isfinite(wo)) and np.all(np.abs(norm - 1) < 1e-4) and np.all(np.isfinite(pdf)) and np.all(pdf > 0)):
        problems.append("u2 on the square's corners/edges gave a non-finite or non-unit direction or pdf <= 0")
    return problems


def _box():
    from harness.render import loading
    return loading.load("cornell-box", 8, 8)[0]


# ---- scene cases -------------------------------------------------------------------------------------
FILM = (48, 32)   # every scene case's image: with CASE_SPP, sized to see a 1 % bias of its mean (detectable_bias)
#: the spp budget of a case's cell (half of it training; its native reference has 4x, at least 1024):
#: the sun's image is dominated by rare paths that find the 1e-4 sr disk, the mirror room's by the few
#: pixels that see the lamp through a chain of mirrors (no method guides there: every vertex is delta)
CASE_SPP = {"sun-1e-4sr": 256, "delta-only": 16384}
DEFAULT_SPP = 64


def _camera(mi, origin, target, w=FILM[0], h=FILM[1], fov=50, units=1.0):
    """``units``: the scene's scale, applied to the clip planes as a user of a scaled scene would."""
    return {"type": "perspective", "fov": fov, "near_clip": 1e-2 * units, "far_clip": 1e4 * units,
            "to_world": mi.ScalarTransform4f().look_at(origin=origin, target=target, up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": w, "height": h, "pixel_format": "rgb", "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 4}}


ROOM_AREA = 2 * 36.0 + np.pi  # floor and back wall (6 x 6 each) and the ball (radius 0.5)
LAMP_HALF = 0.4                # the lamp is a square of side 0.8


def _room(mi, light_scale=1.0, light=True, bsdf=None, lamp_half=LAMP_HALF, xform=None, units=1.0):
    """A floor, a back wall, a ball and a square lamp above them; ``xform`` moves and scales all of it
    (camera included; ``units`` its scale, for the clip planes), ``lamp_half`` resizes the lamp."""
    T = xform or mi.ScalarTransform4f()
    grey = bsdf or {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.6}}
    origin, target = T @ mi.ScalarPoint3f(0, 1, 3.5), T @ mi.ScalarPoint3f(0, 1, 0)
    d = {"type": "scene", "sensor": _camera(mi, list(origin), list(target), units=units),
         "floor": {"type": "rectangle", "bsdf": grey, "to_world": T @ mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale(3)},
         "back": {"type": "rectangle", "bsdf": grey, "to_world": T @ mi.ScalarTransform4f().translate([0, 1, -1.5]).scale(3)},
         "ball": {"type": "sphere", "bsdf": grey, "to_world": T @ mi.ScalarTransform4f().translate([0.3, 0.5, 0]).scale(0.5)}}
    if light:
        d["lamp"] = {"type": "rectangle",
                     "to_world": T @ mi.ScalarTransform4f().translate([0, 2.5, 0]).rotate([1, 0, 0], 90).scale(float(lamp_half)),
                     "emitter": {"type": "area", "radiance": {"type": "rgb", "value": float(8.0 * light_scale)}}}
    return d


SUN_SR = 1e-4


def sun_envmap(mi, height: int = 1024, sun_theta: float = 0.7, sky: float = 0.2, sun_irradiance: float = 5.0):
    """An equirectangular sky of constant radiance with a sun disk of about :data:`SUN_SR` sr at
    ``sun_theta`` from the zenith (+y); returns (the envmap dict, the disk's exact solid angle in
    texels). The sun's radiance is set so that its irradiance (normal incidence) is ``sun_irradiance``."""
    w = 2 * height
    theta = (np.arange(height) + 0.5) / height * np.pi
    phi = (np.arange(w) + 0.5) / w * 2 * np.pi
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    dirs = np.stack([st * np.cos(phi)[None], np.broadcast_to(ct, (height, w)), st * np.sin(phi)[None]], -1)
    centre = np.array([np.sin(sun_theta), np.cos(sun_theta), 0.0])
    radius = np.arccos(1 - SUN_SR / (2 * np.pi))  # the cap of SUN_SR sr
    disk = dirs @ centre > np.cos(radius)
    texel_sr = (2 * np.pi / w) * (np.cos(np.arange(height) * np.pi / height) - np.cos((np.arange(height) + 1) * np.pi / height))
    solid_angle = float((disk * texel_sr[:, None]).sum())
    image = np.full((height, w, 3), sky, np.float32)
    image[disk] = sun_irradiance / solid_angle
    return {"type": "envmap", "bitmap": mi.Bitmap(image)}, solid_angle


def _grazing(mi):
    """A floor and a side wall, both seen only at grazing angles: the camera sits 2 mm above the floor
    and 1 cm from the wall's plane, looking along both; the lamp hangs above."""
    grey = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.6}}
    d = {"type": "scene", "sensor": _camera(mi, [-0.99, 0.002, 3.0], [-0.97, -0.001, -3.0], fov=30),
         "floor": {"type": "rectangle", "bsdf": grey, "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale(4)},
         "wall": {"type": "rectangle", "bsdf": grey,
                  "to_world": mi.ScalarTransform4f().translate([-1, 1, 0]).rotate([0, 1, 0], 90).scale(4)},
         "lamp": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 2.5, 0]).rotate([1, 0, 0], 90).scale(0.4),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 8.0}}}}
    return d


def scene_dict(mi, case: str) -> tuple[dict, float]:
    """The case's Mitsuba scene dict and the factor its image is divided by before the mean check."""
    if case == "no-emitter":
        return _room(mi, light=False), 1.0
    if case == "delta-only":
        return _room(mi, bsdf={"type": "conductor"}), 1.0
    if case == "environment-only":
        d = _room(mi, light=False)
        d["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}
        return d, 1.0
    if case == "single-triangle":
        return {"type": "scene", "sensor": _camera(mi, [0, 0, 3], [0, 0, 0]),
                "tri": {"type": "obj", "filename": _triangle_obj(), "bsdf": {"type": "diffuse"}},
                "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}}, 1.0
    if case in ("light-1e-6", "light-1e6"):
        scale = 1e-6 if case == "light-1e-6" else 1e6
        return _room(mi, light_scale=scale), scale
    if case == "sun-1e-4sr":
        d = _room(mi, light=False)
        d["sky"] = sun_envmap(mi)[0]
        return d, 1.0
    if case == "tiny-light":  # 1e-6 of the surface area, as bright in total as the default lamp
        half = 0.5 * np.sqrt(1e-6 * ROOM_AREA)
        return _room(mi, light_scale=(LAMP_HALF / half) ** 2, lamp_half=half), 1.0
    if case in ("scale-1e-3", "scale-1e4"):
        k = 1e-3 if case == "scale-1e-3" else 1e4
        return _room(mi, xform=mi.ScalarTransform4f().scale(k), units=k), 1.0
    if case == "far-from-origin":
        return _room(mi, xform=mi.ScalarTransform4f().translate([1e4, 1e4, -1e4])), 1.0
    if case == "grazing-camera":
        return _grazing(mi), 1.0
    raise UserError(f"unknown stress scene case '{case}'")


def _triangle_obj() -> str:
    """One triangle as an OBJ file (Mitsuba has no triangle primitive), written once per process."""
    import tempfile
    path = os.path.join(tempfile.gettempdir(), f"guiding-stress-triangle-{os.getpid()}.obj")
    if not os.path.exists(path):
        with open(path, "w") as fh:
            fh.write("v -1 -1 0\nv 1 -1 0\nv 0 1 0\nvn 0 0 1\nvn 0 0 1\nvn 0 0 1\nf 1//1 2//2 3//3\n")
    return path


def case_images(method: str, case: str, overrides: dict | None = None, spec=None, seed: int | None = None):
    """One scene case's cell: (row, image, native reference, the light's scale), or an Outcome naming
    why there is none (the scene did not load, the cell raised). ``seed``: the cell's run seed
    (default :func:`case_seed`; the reference keeps the case's)."""
    mi = init()
    from harness.experiment import cell, config
    from harness.experiment.reference import render_native
    d, scale = scene_dict(mi, case)
    try:
        scene = mi.load_dict(d)
    except Exception as exc:  # noqa: BLE001
        return Outcome(False, f"scene did not load: {exc}")
    exp = _tiny_experiment(CASE_SPP.get(case, DEFAULT_SPP))
    spec = spec or config.MethodSpec(method, method, overrides or {})
    if case not in _REFERENCES:  # one native reference per case, shared by every method
        _REFERENCES[case] = render_native(scene, 7, max(1024, 4 * exp.budget), progress=False,
                                          seed_offset=(1 << 20) + 4096 * case_seed(case))
    seed = case_seed(case) if seed is None else seed
    ref = _REFERENCES[case]
    try:
        row, _, image = cell.run_cell(exp, scene, ref, spec, seed=seed)
    except Exception as exc:  # noqa: BLE001 - a crash is the finding
        return Outcome(False, f"raised {type(exc).__name__}: {str(exc).splitlines()[0][:120]}")
    return row, image, ref, scale


def scene_case(method: str, case: str, overrides: dict | None = None, spec=None) -> Outcome:
    got = case_images(method, case, overrides, spec)
    if isinstance(got, Outcome):
        return got
    row, image, ref, scale = got
    problems = []
    if not np.all(np.isfinite(image)):
        problems.append(f"{int(np.sum(~np.isfinite(image)))} non-finite pixels")
    mean_ref = float(np.mean(ref)) / scale
    z = None
    if mean_ref > 0:
        z, mean_img = z_score(image, ref)  # z does not depend on the light's scale
        mean_img /= scale
        if not abs(z) <= Z_MAX:
            problems.append(f"biased: image mean {mean_img:.4g} vs native {mean_ref:.4g}, z = {z:.2f}")
    elif float(np.mean(image)) != 0:
        problems.append(f"black scene rendered with mean {float(np.mean(image)):.3g}")
    lost = f"{row.n_nonfinite_samples} non-finite samples" + (
        f", z = {z:+.2f}, detects a {detectable_bias(image, ref):.1%} bias" if z is not None else "")
    return Outcome(not problems, "; ".join([lost] + problems))


def detectable_bias(image: np.ndarray, ref: np.ndarray) -> float:
    """The relative bias of the image mean this case's z-test detects with 80 % power:
    (:data:`Z_MAX` + :data:`Z_POWER`) standard errors of the mean difference over the reference's mean."""
    diff = (np.asarray(image, np.float64) - np.asarray(ref, np.float64)).mean(axis=-1).ravel()
    mean_ref = float(np.mean(ref))
    return float((Z_MAX + Z_POWER) * diff.std(ddof=1) / np.sqrt(diff.size) / mean_ref) if mean_ref > 0 else float("nan")


def z_score(image: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(z, image mean): the difference of the image's and the reference's means in standard errors,
    the error from the per-pixel differences (both images' noise included)."""
    diff = (np.asarray(image, np.float64) - np.asarray(ref, np.float64)).mean(axis=-1).ravel()
    err = diff.std(ddof=1) / np.sqrt(diff.size)
    mean = float(diff.mean())
    z = mean / err if err > 0 else (0.0 if mean == 0 else float("inf"))
    return float(z), float(np.mean(image))


_EXPERIMENTS: dict = {}   # spp budget -> the case cells' experiment
_REFERENCES: dict = {}


def _tiny_experiment(spp: int = DEFAULT_SPP):
    """The case cells' experiment at an spp budget: 16 passes at most (4 spp each below 64)."""
    if spp not in _EXPERIMENTS:
        import tempfile

        from harness.experiment import config
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "stress.yaml")
            with open(path, "w") as fh:
                fh.write(f"name: stress\nscenes: [cornell-box]\nmethods: [pt]\nbudget: {{spp: {spp}}}\n"
                         f"spp_per_pass: {max(4, spp // 16)}\n"
                         f"training_fraction: 0.5\nruns: 1\nwidth: {FILM[0]}\nheight: {FILM[1]}\n"
                         "metrics: {probe_view: false}\n")
            _EXPERIMENTS[spp] = config.load(path)
    return _EXPERIMENTS[spp]


# ---- the command -------------------------------------------------------------------------------------
def run_stress(method_names=None, quick: bool = False, out: str | None = None, long_passes: int = 24,
               factories: dict | None = None, robustness: bool = False) -> str:
    """Run every case for every method; write the table; returns the folder. ``factories`` maps extra
    labels to guide classes as "module:Class" (tests: a deliberately fragile guide). ``robustness``
    adds the harness's own cases (:mod:`harness.checks.robust`: bad inputs, SIGKILL and resume, corrupt cells,
    a read-only or full disk), one row each, independent of the methods."""
    init()
    import methods
    from harness.experiment import config
    names = list(method_names or methods.names())
    unknown = [n for n in names if n not in methods.names()]
    if unknown:
        raise UserError(f"unknown method(s) {', '.join(unknown)}; registered: {', '.join(methods.names())}")
    cases = [c for c in list(RECORD_CASES) + list(SCENE_CASES) if not quick or c in QUICK]
    out = os.path.abspath(out or os.path.join(config.ROOT, "results", "stress"))
    os.makedirs(out, exist_ok=True)
    rows = []
    entries = [(n, None) for n in names] + list((factories or {}).items())
    for label, factory in entries:
        for case in cases:
            t0 = time.perf_counter()
            try:
                if case in RECORD_CASES:
                    res = record_case(label, case, long_passes, factory=factory)
                else:
                    spec = config.MethodSpec(label, factory, {}) if factory is not None else None
                    res = scene_case(label, case, spec=spec)
            except Exception as exc:  # noqa: BLE001 - the table must show it, the sweep must go on
                res = Outcome(False, f"raised {type(exc).__name__}: {str(exc).splitlines()[0][:120]}")
            rows.append({"method": label, "case": case, "passed": res.passed, "detail": res.detail,
                         "seconds": time.perf_counter() - t0})
            print(f"  {label:<12s} {case:<18s} {_verdict(res.passed):<5s} {res.detail}", flush=True)
        # the table so far after every method: a long run stopped part-way keeps what it found
        write_table(out, rows, cases, [e[0] for e in entries if any(r["method"] == e[0] for r in rows)])
    robust_rows, bad_input_rows = (_robustness() if robustness else ([], []))
    write_table(out, rows, cases, [e[0] for e in entries], robust_rows, bad_input_rows)
    return out


def _robustness() -> tuple[list[dict], list[dict]]:
    from harness.checks import robust
    rows, inputs = [], []
    for case in robust.ROBUSTNESS_CASES:
        t0 = time.perf_counter()
        try:
            if case == "bad-inputs":
                res, inputs = robust.case_bad_inputs()
            else:
                res = robust.ROBUSTNESS_CASES[case]()
        except Exception as exc:  # noqa: BLE001 - the table must show it
            res = Outcome(False, f"raised {type(exc).__name__}: {str(exc).splitlines()[0][:120]}")
        rows.append({"case": case, "passed": res.passed, "detail": res.detail, "seconds": time.perf_counter() - t0})
        print(f"  {'harness':<12s} {case:<18s} {_verdict(res.passed):<5s} {res.detail}", flush=True)
    return rows, inputs


def _verdict(passed) -> str:
    return "–" if passed is None else ("pass" if passed else "FAIL")


def write_table(out, rows, cases, labels, robust_rows=(), bad_input_rows=()) -> None:
    import pandas as pd
    df = pd.DataFrame(rows)
    write_atomic(os.path.join(out, "table.csv"), df.to_csv(index=False))
    lines = ["# Stress table", "", "| method | " + " | ".join(cases) + " |", "|---|" + "---|" * len(cases)]
    for label in labels:
        cells = []
        for case in cases:
            r = df[(df.method == label) & (df.case == case)]
            cells.append(_verdict(r.passed.iloc[0]) if len(r) else "")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    failed = df[df.passed == False]  # noqa: E712 - None means not applicable
    lines += ["", f"{int((df.passed == True).sum())} passed, {len(failed)} failed, "  # noqa: E712
              f"{int(df.passed.isna().sum())} not applicable. Details (counts behind every verdict):", ""]
    lines += [f"- {r.method} / {r.case}: {_verdict(r.passed)}: {r.detail}" for r in df.itertuples()]
    if robust_rows:
        lines += ["", "## The harness itself (harness/checks/robust.py)", "", "| case | verdict | counts |", "|---|---|---|"]
        lines += [f"| {r['case']} | {_verdict(r['passed'])} | {r['detail']} |" for r in robust_rows]
        write_atomic(os.path.join(out, "robustness.csv"), pd.DataFrame(list(robust_rows)).to_csv(index=False))
    if bad_input_rows:
        lines += ["", "Bad inputs (exit status, the one stderr line):", ""]
        lines += [f"- {r['input']}: {r['status']} `{r['message']}`" + (f" **{r['problem']}**" if r["problem"] else "")
                  for r in bad_input_rows]
    write_atomic(os.path.join(out, "table.md"), "\n".join(lines) + "\n")
