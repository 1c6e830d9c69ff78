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


def test_frontier_dots_look_like_one_antialiased_circle_per_point():
    """The dots are drawn at once (one filter, no call per point); they must look like the
    per-point ``cv2.circle`` they stand for: the same pixels touched and the same centres; an
    isolated dot within two grey levels of the circle (where a circle is clipped by the
    picture's edge, cv2.circle's own anti-aliasing changes: those are held to the pixels touched);
    where dots overlap, coverage adds up (capped) where circles would blend in turn: shades may differ there."""
    import cv2

    from console.ui.sonar import _DOT, _DOT_RADIUS_PX, _draw_dots

    rng = np.random.default_rng(3)
    base = rng.integers(0, 120, (420, 484, 3), dtype=np.uint8)
    points = np.vstack(
        [
            np.column_stack([rng.uniform(-2, 486, 400), rng.uniform(-2, 422, 400)]),
            [[10.0, 10.0], [11.0, 11.0], [0.0, 200.0], [483.0, 419.0], [484.6, 100.0], [-3.5, 5.0]],
        ]
    )
    fast = base.copy()
    _draw_dots(fast, points)
    slow = base.copy()
    centres = np.rint(points).astype(int)
    for x, y in centres:
        cv2.circle(slow, (int(x), int(y)), _DOT_RADIUS_PX, _DOT, -1, cv2.LINE_AA)
    touched_fast = np.any(fast != base, axis=2)
    touched_slow = np.any(slow != base, axis=2)
    assert touched_slow.sum() > 4000
    assert (touched_fast ^ touched_slow).sum() <= 0.01 * touched_slow.sum()
    ok = (centres[:, 0] >= 0) & (centres[:, 0] < 484) & (centres[:, 1] >= 0) & (centres[:, 1] < 420)
    assert np.all(fast[centres[ok, 1], centres[ok, 0]] == _DOT)
    diff = np.abs(fast.astype(int) - slow.astype(int)).max(axis=2)
    gap = np.abs(centres[:, None, :] - centres[None, :, :]).max(axis=2)
    np.fill_diagonal(gap, 1000)
    reach = 2 * _DOT_RADIUS_PX + 2
    inner = (centres[:, 0] >= reach) & (centres[:, 0] < 484 - reach) & (centres[:, 1] >= reach)
    inner &= centres[:, 1] < 420 - reach  # cv2.circle's own anti-aliasing changes where it is clipped
    for x, y in centres[(gap.min(axis=1) > reach) & inner]:  # isolated dots
        assert diff[y - reach : y + reach + 1, x - reach : x + reach + 1].max() <= 2  # OpenCV blends in fixed point
    assert np.percentile(diff[touched_slow], 95) <= 2
