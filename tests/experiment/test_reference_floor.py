"""The reference floor: references rendered as two independent halves, their own relMSE estimated
from the halves and stored with them; references without it are stale."""
from __future__ import annotations

import os

import numpy as np

from harness import metrics
from harness.experiment import reference
from harness.render import loading
from harness.files import read_exr, write_exr


def test_reference_stores_floor_and_one_without_it_is_stale(tmp_path):
    folder = str(tmp_path)
    _, meta, status = reference.get_reference("furnace", 8, 8, max_depth=3, spp=16, folder=folder, progress=False)
    assert status == "rendered" and meta["spp"] == 16 and meta["spp_halves"] == [8, 8] and meta["floor_relmse"] > 0
    path = reference.reference_path("furnace", 8, 8, 3, folder)
    assert read_exr(path)[1]["floor_relmse"] == meta["floor_relmse"]
    _, again, status = reference.get_reference("furnace", 8, 8, max_depth=3, spp=16, folder=folder, progress=False)
    assert status == "reused" and again["floor_relmse"] == meta["floor_relmse"]
    # a reference from before the floor existed (no floor_relmse key) is stale, and replaced atomically
    image, old = read_exr(path)
    write_exr(path, image, {k: v for k, v in old.items() if k != "floor_relmse"})
    _, meta, status = reference.get_reference("furnace", 8, 8, max_depth=3, spp=16, folder=folder, progress=False)
    assert status == "replaced" and meta["floor_relmse"] > 0 and "floor_relmse" in read_exr(path)[1]
    assert [f for f in os.listdir(folder) if f.startswith(".tmp")] == []
    # an odd spp is rounded up to two equal halves
    _, meta, _ = reference.get_reference("furnace", 8, 8, max_depth=1, spp=5, folder=folder, progress=False)
    assert meta["spp"] == 6 and meta["spp_halves"] == [3, 3]


def test_reference_is_the_average_of_two_independent_halves(tmp_path):
    scene, _ = loading.load("furnace", 8, 8)
    image, floor, half = reference.render_halves(scene, 3, 8, progress=False)
    a, b = (reference.render_native(scene, 3, 4, progress=False, seed_offset=o).astype(np.float64)
            for o in reference.HALF_SEED_OFFSETS)
    assert half == 4 and not np.array_equal(a, b)  # different seeds
    assert np.allclose(image, 0.5 * (a + b), rtol=1e-6, atol=0)
    assert floor == metrics.reference_floor(a, b)


def test_reference_floor_matches_the_furnace_true_reference_error(tmp_path):
    """The furnace's pixels have an analytic value, so the reference's true relMSE is known; the
    two-halves estimate stored with the reference must agree with it. Halves of 8 spp at 64x64 (4096
    gray pixels): the two estimates agree to about 7 % (1 sd) over seeds; the seeds here are fixed."""
    img, meta, _ = reference.get_reference("furnace", 64, 64, max_depth=3, spp=16, folder=str(tmp_path),
                                           progress=False)
    y = img.astype(np.float64)
    true_error = metrics.trimmed_mean((y - loading.furnace_expected(3)) ** 2 / (y ** 2 + metrics.EPS))
    assert 0.75 < meta["floor_relmse"] / true_error < 1.33, (meta["floor_relmse"], true_error)
