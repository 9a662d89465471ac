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
