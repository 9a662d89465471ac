"""The CUDA path (``pytest -m gpu tests/gpu`` with ``GUIDING_VARIANT=cuda_ad_rgb``, as ``make gpu-check``
runs it): PT against native ``path`` for equal seeds, every registered method through the registry
contract, one small sweep. Never selected by default (the suite's ``-m 'not slow and not gpu'``) and
never required by CI; nothing here touches Mitsuba at import, so collecting it on a CPU machine is free."""
from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gpu


@pytest.fixture(scope="module")
def mi():
    from harness.render import backend
    mi = backend.init()              # GUIDING_VARIANT=cuda_ad_rgb: the variant of the whole process
    assert backend.variant().startswith("cuda"), f"the gpu tests need cuda_ad_rgb, got {backend.variant()}"
    return mi


@pytest.mark.parametrize("name", ["cornell-box", "cornell-glossy"])
@pytest.mark.parametrize("execution", ["megakernel", "wavefront"])
def test_pt_equals_native_path_with_same_seed_on_cuda(mi, name, execution):
    from harness.render import loading
    from harness.render.tracer import Tracer, TracerConfig, native_render
    from methods.pt import PathTracing
    s = loading.load(name, 64, 64)[0]
    ref = native_render(s, 7, 8, seed=5)
    ours = Tracer(s, TracerConfig(execution=execution, compaction="off"), PathTracing()).render_pass(8, 5)
    assert np.abs(ours.image - ref).max() <= 1e-4 * (1 + np.abs(ref).max())


def _methods(guided_only: bool = False):
    import methods
    return [n for n in methods.names() if not (guided_only and methods.get(n).bsdf_only)]


@pytest.mark.parametrize("name", _methods(guided_only=True))   # PT never samples a guide direction
@pytest.mark.parametrize("target", ["near-uniform", "grazing-lobe"])   # no known failure among them (CPU suite)
def test_every_method_meets_the_contract_on_cuda(mi, name, target):
    import methods
    from harness.checks.contract import Fit, fitted, sampler_problems
    from harness.render import loading
    fit = Fit(loading.load("cornell-box", 8, 8)[0], target)
    guide = fitted(methods.create(name), fit)
    assert sampler_problems(guide, fit) == []


@pytest.mark.parametrize("name", _methods())
def test_every_method_is_unbiased_on_the_furnace_on_cuda(mi, name):
    """The CPU suite's furnace check (tests/checks/test_contract.py), the same protocol on the GPU."""
    import methods
    from harness.experiment.cell import learn_from_pass
    from harness.render import loading
    from harness.render.tracer import Tracer, TracerConfig
    from helpers.stats import pass_stats
    scene = loading.load("furnace", 8, 8)[0]
    t = Tracer(scene, TracerConfig(nee=True, russian_roulette=False), methods.create(name))
    if t.caps.trains:
        for i in range(4):
            learn_from_pass(t.guide, t.render_pass(4, 500 + i, collect=True, moments=t.caps.image_moments))
        t.guide.end_training()
    mean, se, _, _ = pass_stats(np.stack([t.render_pass(16, 900 + i).image for i in range(8)]).astype(np.float64), 4)
    expected = loading.furnace_expected(7)
    assert np.all(np.abs(mean - expected) < 3 * se + 1e-5 * expected), (name, mean, expected, se)


def test_a_small_sweep_on_cuda(mi, tmp_path):
    from harness.experiment import config, sweep
    from helpers.configs import tiny_config
    path = tmp_path / "gpu.yaml"
    path.write_text(tiny_config(name="gpu", methods="[pt, ppg, df-l, npm, nis]", width=32, height=32))
    out = sweep.run_experiment(config.load(str(path)), str(tmp_path / "gpu"), quiet=True)
    import pandas as pd
    runs = pd.read_csv(f"{out}/runs.csv")
    assert len(runs) == 5 and (runs.status == "ok").all() and runs.variant.str.startswith("cuda").all()
    # (the report page is CPU code, tested in the fast suite; the GPU machine lacks colour-science)
