"""Shared building blocks (methods/blocks): the two square maps are equal-area inverses with the
stated Jacobian, the luminance weights are the standards they are named for."""
from __future__ import annotations

import numpy as np
import pytest

from methods.blocks import color, sphere


def _directions(n=20_000, seed=0):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_zup_map_round_trips_and_is_equal_area():
    d = _directions()
    uv = sphere.dir_to_square_zup_np(d)
    assert np.allclose(sphere.square_to_dir_zup_np(uv), d, atol=1e-6)
    assert np.allclose(uv[:, 0], (d[:, 2] + 1) / 2)            # u grows towards +z
    # equal area: uniform directions give uniform (u, v); a 4x4 histogram is flat
    h, _, _ = np.histogram2d(uv[:, 0], uv[:, 1], bins=4, range=[[0, 1], [0, 1]])
    assert np.all(np.abs(h / h.mean() - 1) < 0.08)
    assert sphere.SQUARE_TO_SOLID_ANGLE == pytest.approx(1 / (4 * np.pi))


def test_theta_map_round_trips_and_runs_the_other_way():
    import torch
    d = torch.as_tensor(_directions(), dtype=torch.float64)
    u, v = sphere.dir_to_square_theta_torch(d)
    assert torch.allclose(sphere.square_to_dir_theta_torch(u, v), d, atol=1e-9)
    assert torch.allclose(u, (1 - d[:, 2]) / 2)                # u grows with theta
    uv_zup = sphere.dir_to_square_zup_np(d.numpy())
    assert np.allclose(uv_zup[:, 0], 1 - u.numpy(), atol=1e-12) and np.allclose(uv_zup[:, 1], v.numpy(), atol=1e-12)


def test_rec709_is_the_y_row_of_colour_science_bt709():
    import colour
    y = colour.RGB_COLOURSPACES["ITU-R BT.709"].matrix_RGB_to_XYZ[1]
    # Mitsuba's constants are rounded from older primaries: equal to colour-science's to 4e-5
    assert np.allclose(color.REC709, y, atol=4e-5) and sum(color.REC709) == pytest.approx(1.0, abs=1e-6)
    assert sum(color.REC601_LUMA) == pytest.approx(1.0)
    rgb = np.array([[1.0, 0.0, 0.0], [0.2, 0.5, 0.9]])
    assert np.allclose(color.luminance(rgb), rgb @ np.array(color.REC709))
    assert np.allclose(color.luminance(rgb, color.REC601_LUMA), rgb @ np.array(color.REC601_LUMA))


def test_record_tensors_convert_on_access_and_take_kept_rows_one_field_at_a_time():
    """RecordTensors: a field becomes a tensor when first read (a membership test reads nothing),
    absent fields are None, and take() returns the kept rows of every recorded field, each equal to
    the eager conversion, releasing the full-size tensors as it goes."""
    import torch

    from harness.render.backend import init
    from methods.base import Records
    from methods.blocks.torch_guide import RecordTensors
    mi = init()
    rng = np.random.default_rng(0)
    n = 500
    p = rng.random((3, n)).astype(np.float32)
    pdf = rng.random(n).astype(np.float32)
    bounce = rng.integers(0, 5, n).astype(np.uint32)
    rec = Records.from_fields(size=n, spp=1, p=mi.Point3f(p), pdf=mi.Float(pdf), bounce=mi.UInt32(bounce))
    r = RecordTensors(rec, ["p", "pdf", "bounce", "Li"], "cpu")
    assert "p" in r and "wo" not in r and not r._done and len(r) == 4
    assert r["Li"] is None
    keep = r["pdf"] > 0.5
    assert set(r._done) == {"Li", "pdf"}
    out = r.take(keep, lambda x: x.float().contiguous() if x.dtype.is_floating_point else x, skip={"bounce"})
    assert set(out) == {"p", "pdf"} and not r._done            # every converted tensor handed over or dropped
    mask = pdf > 0.5
    assert torch.equal(out["p"], torch.from_numpy(p.T[mask])) and torch.equal(out["pdf"], torch.from_numpy(pdf[mask]))
    assert rec.p is not None and rec.pdf is not None                # not released unless asked
    only = r.take(keep, names=("bounce",), release=True)
    assert list(only) == ["bounce"] and np.array_equal(only["bounce"].numpy().astype(np.uint32), bounce[mask])
    assert rec.bounce is None and rec.p is not None                   # released: the taken field only
