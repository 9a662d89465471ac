"""Passes traced in chunks of at most ``max_paths`` paths (the tracer's memory bound): the first chunk
is the unchunked pass's own pixels, records and moments keep the pass's lane numbering, and the
estimate stays unbiased, with a host guide too."""
from __future__ import annotations

import numpy as np
import pytest

from harness.checks import stress
from harness.render.backend import init
from harness.render.tracer import Tracer, TracerConfig, chunk_seed
from methods.pt import PathTracing
from methods.base import ConfigError

mi = init()


@pytest.fixture(scope="module")
def room():
    """24x16 (not the stress case's own size: the chunk counts below are of 384 pixels), box filter (a
    pixel's value is its own samples only), an area light."""
    d = stress.scene_dict(mi, "light-1e-6")[0]
    d["sensor"]["film"].update(width=24, height=16)
    return mi.load_dict(d)


def test_first_chunk_is_the_whole_pass_and_lanes_stay_global(room):
    whole = Tracer(room, TracerConfig(), PathTracing()).render_pass(4, 7, collect=True, moments=True)
    parts = Tracer(room, TracerConfig(max_paths=4 * 50), PathTracing()).render_pass(4, 7, collect=True, moments=True)
    assert whole.stats["chunks"] == 1 and parts.stats["chunks"] == 8  # 384 pixels, 50 per chunk
    a, b = whole.image.reshape(-1, 3), parts.image.reshape(-1, 3)
    assert np.array_equal(a[:50], b[:50]) and not np.array_equal(a[50:], b[50:])
    ra, rb = whole.records, parts.records
    ia, ib = np.array(ra.sample_index), np.array(rb.sample_index)
    first = ia < 200
    assert np.array_equal(ia[first], ib[ib < 200]) and np.allclose(np.array(ra.Li)[:, first], np.array(rb.Li)[:, ib < 200])
    assert ib.max() > 1500 and ib.max() < 384 * 4 and rb.spp == 4
    assert rb.counts["candidates"] >= rb.size and rb.counts["kept"] == rb.size
    # moments by the pass's pixel: with a box filter, Σx / spp is the pixel value
    assert np.allclose(parts.moments[0] / 4, parts.image, rtol=1e-4, atol=1e-9 * parts.image.max())
    assert parts.stats["samples"] == 384 * 4


def test_chunked_passes_are_unbiased(room):
    from harness.experiment.reference import render_native
    ref = render_native(room, 7, 1024, progress=False)
    tracer = Tracer(room, TracerConfig(max_paths=64), PathTracing())  # 16 pixels of 4 spp per chunk: 24 chunks
    image = np.mean([tracer.render_pass(4, 100 + i).image for i in range(8)], axis=0)
    z, _ = stress.z_score(image, ref)
    assert abs(z) < 3.5, z


def test_a_host_guide_runs_chunked_and_learns_from_merged_records(room):
    import methods
    guide = methods.create("npm")
    tracer = Tracer(room, TracerConfig(max_paths=4 * 96), guide)
    res = tracer.render_pass(4, 3, collect=True)
    assert res.stats["chunks"] == 4 and res.records.size > 0
    guide.update(res.records)
    guide.end_training()
    out = tracer.render_pass(4, 5)
    assert out.stats["chunks"] == 4 and np.all(np.isfinite(out.image)) and out.image.mean() > 0


def test_chunk_seeds_differ_and_the_first_is_the_pass_seed():
    seeds = {chunk_seed(s, k) for s in range(50) for k in range(1, 50)}
    assert len(seeds) == 49 * 50 and chunk_seed(12, 0) == 12
    with pytest.raises(ConfigError, match="max_paths must be >= 1"):
        TracerConfig(max_paths=0)


def test_a_chunked_training_pass_hands_cached_memory_back_and_the_runner_drops_its_records(room, monkeypatch):
    """Memory that does not stack up pass after pass: after learning from a chunked pass the process
    hands freed buffers back (an unchunked pass keeps its caches: its next pass reuses them), and the
    runner drops a pass's records once the guide has learned from them, before the next pass."""
    import weakref

    import methods
    from harness.experiment import cell
    calls = []
    monkeypatch.setattr(cell, "release_memory", lambda: calls.append(1))
    guide = methods.create("npm")
    chunked = Tracer(room, TracerConfig(max_paths=4 * 96), guide)
    cell.learn_from_pass(guide, chunked.render_pass(4, 3, collect=True))
    assert calls == [1]
    whole = Tracer(room, TracerConfig(), guide)
    cell.learn_from_pass(guide, whole.render_pass(4, 4, collect=True))
    assert calls == [1]
    tally = cell._CellTally(pending_spp=[], pending_sec=[])
    res, learned, _ = cell._run_pass(chunked, guide, tally, True, 4, 11)
    assert res.records is None and learned is not None and tally.dropped.get("kept", 0) > 0 and calls == [1, 1]
    seen = []
    update = guide.update
    monkeypatch.setattr(guide, "update", lambda records: (seen.append(weakref.ref(records)), update(records))[1])
    res, _, _ = cell._run_pass(chunked, guide, tally, True, 4, 12)
    assert len(seen) == 1 and seen[0]() is None       # nothing else holds the records


def test_merge_concatenates_in_chunk_order_and_releases_each_part_as_it_goes():
    from harness.render.records import merge_records
    from methods.base import Records
    a = Records.from_fields(size=3, spp=2, pdf=mi.Float([1, 2, 3]), sample_index=mi.UInt32([0, 1, 2]),
                            next_p=mi.Point3f([0, 1, 2], [3, 4, 5], [6, 7, 8]), counts={"kept": 3, "dropped": 1})
    b = Records.from_fields(size=2, spp=2, pdf=mi.Float([4, 5]), sample_index=mi.UInt32([0, 1]),
                            next_p=mi.Point3f([9, 10], [11, 12], [13, 14]), counts={"kept": 2})
    m = merge_records([a, None, b], first_lanes=[0, 6, 10])
    assert m.size == 5 and m.counts == {"kept": 5, "dropped": 1}
    assert np.array_equal(np.array(m.pdf), [1, 2, 3, 4, 5]) and np.array_equal(np.array(m.sample_index), [0, 1, 2, 10, 11])
    assert np.array_equal(np.array(m.get("next_p"))[0], [0, 1, 2, 9, 10])
    assert all(r.get(k) is None for r in (a, b) for k in ("pdf", "sample_index", "next_p"))
