"""The scene's legend and the cloud's depth colour bar come from the scene's own colours."""

import re

import numpy as np
import pytest

from console.ui.legend import colour_bar_html, legend_html
from console.ui.scene import COLOURS, DEPTH_STOPS, LEGEND, depth_colors


def test_the_legend_names_every_colour_of_the_scene():
    page = legend_html(10.0)
    assert re.findall(r'data-legend="(\w+)"', page) == [key for key, _, _ in LEGEND]
    assert {key for key, _, _ in LEGEND} == set(COLOURS)  # nothing drawn is left out
    for key, label, _ in LEGEND:
        r, g, b = COLOURS[key]
        assert f"rgb({r}, {g}, {b})" in page and label.split(" (")[0] in page


def test_the_colour_bar_spans_the_surface_to_the_floor_with_the_clouds_colours():
    bar = colour_bar_html(8.0)
    assert 'data-depth-min-m="0"' in bar and 'data-depth-max-m="8"' in bar
    assert "0 m" in bar and "4 m" in bar and "8 m" in bar
    # its ends are the colours depth_colors gives a point at the surface and on the floor
    ends = depth_colors(np.array([0.0, -8.0]), floor_depth_m=8.0)
    assert np.array_equal(ends, DEPTH_STOPS[[0, -1]].astype(np.uint8))
    for c in ends:
        assert f"rgb({c[0]}, {c[1]}, {c[2]})" in bar
    with pytest.raises(ValueError, match="floor_depth_m"):
        colour_bar_html(0.0)
