"""The sonar fan as the console draws it: palette, grid and frontier overlay."""

import numpy as np
import pytest

from console.ui.sonar import PALETTES, palette_lut, render_fan, ring_spacing_m
from core.perception.fan import FanRenderer
from core.types import SonarSpec

SPEC = SonarSpec(n_beams=256, n_bins=256, range_max_m=10.0)


def _fan(value: int = 0) -> np.ndarray:
    renderer = FanRenderer(SPEC, height_px=512)
    return renderer.render(np.full((SPEC.n_bins, SPEC.n_beams), value, np.uint8))


def test_grid_and_frontier_are_drawn_at_the_shown_size():
    fan = _fan(0)
    plain = render_fan(fan, SPEC, rings=False, frontier=False, palette="gray")
    assert plain.shape[0] == 420 and plain.shape[2] == 3 and plain.max() == 0  # black water stays black
    grid = render_fan(fan, SPEC, frontier=False, palette="gray")
    line = np.all(grid == (90, 200, 255), axis=2)
    assert line.sum() > 1000  # rings, bearing lines and labels
    # the apex (bottom centre) is where the bearing lines meet
    h, w = grid.shape[:2]
    assert line[h - 3 : h, w // 2 - 3 : w // 2 + 4].any()
    dots = render_fan(fan, SPEC, rings=False, frontier_px=np.array([[100.0, 200.0]]), palette="gray")
    assert np.all(dots[int(200 * 420 / 512), int(100 * 420 / 512)] == (60, 255, 60))


def test_palettes_gain_and_contrast():
    for name in PALETTES:
        lut = palette_lut(name, 1.0, 1.0)
        assert lut.shape == (256, 3) and lut.dtype == np.uint8
    assert palette_lut("gray", 2.0, 1.0)[128].min() == 255  # gain 2 saturates mid grey
    assert palette_lut("gray", 1.0, 2.0)[128].max() < palette_lut("gray", 1.0, 1.0)[128].max()
    with pytest.raises(ValueError, match="palette"):
        palette_lut("rainbow", 1.0, 1.0)
    with pytest.raises(ValueError, match="image"):
        render_fan(np.zeros((4, 4, 3), np.uint8), SPEC)
    assert 4 <= 10.0 / ring_spacing_m(10.0) <= 10
