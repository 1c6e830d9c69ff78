"""The scene's inflated-cells layer, on a real viser server (no browser): it shows the
planner's inflated cells at the vehicle's depth, grows with ``planner.inflation_m``, and hides."""

import numpy as np

from console.browser import free_port
from console.session.snapshot import InflatedLayer
from console.ui.scene import COLOURS, SceneView
from core.config import PlannerConfig
from core.planning.occupancy import Occupancy


def _layer(inflation_m):
    occ = Occupancy(PlannerConfig(inflation_m=inflation_m))
    a = np.linspace(0.0, 2.0 * np.pi, 60, endpoint=False)
    z = np.arange(-6.0, -2.0, 0.1)
    pillar = np.column_stack([np.tile(0.5 * np.cos(a), len(z)), np.tile(0.5 * np.sin(a), len(z)), np.repeat(z, 60)])
    occ.add(pillar)
    return InflatedLayer(occ.inflated_layer(-4.0).astype(np.float32), occ.resolution_m, inflation_m, -4.0)


def _node(scene):
    nodes = list(scene._groups["inflated"].values())
    return nodes[-1] if nodes else None


def test_the_inflated_layer_changes_with_the_inflation_and_can_be_hidden():
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        scene = SceneView(server)
        narrow, wide = _layer(1.0), _layer(1.5)
        assert scene.show_inflation(narrow)
        node = _node(scene)
        assert node is not None and node.visible and np.array_equal(node.points, narrow.points_m)
        assert tuple(np.asarray(node.colors).reshape(-1, 3)[0]) == COLOURS["inflated"]
        assert not scene.show_inflation(narrow)  # the same cells: nothing sent again
        assert scene.show_inflation(wide)
        shown = {tuple(p) for p in np.round(_node(scene).points, 3)}
        assert {tuple(p) for p in np.round(narrow.points_m, 3)} < shown  # wider: more cells at that depth
        assert len(_node(scene).points) == len(wide.points_m)
        scene.set_inflation_visible(False)
        assert _node(scene) is None and scene.inflated_cells is None
        assert not scene.show_inflation(narrow)  # hidden: nothing is sent ...
        scene.set_inflation_visible(True)  # ... and shown again, it is brought up to date at once
        assert np.array_equal(_node(scene).points, narrow.points_m)
    finally:
        server.stop()
