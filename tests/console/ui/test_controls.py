"""The console's tuning controls: each comes from a config field, with its doc and bounds."""

from console.ui.controls import TUNABLES, config_value, control_spec
from core.config import Config


def test_every_control_comes_from_a_config_field():
    c = Config()
    for t in TUNABLES:
        spec = control_spec(c, t)
        base = t.path.split("[")[0]
        assert spec["hint"].startswith(base) and Config.describe(base)["doc"] in spec["hint"]
        assert spec["value"] == config_value(c, t.path)
        if spec["kind"] == "slider":
            meta = Config.describe(base)
            assert meta["lo"] is None or spec["lo"] >= meta["lo"]
            assert meta["hi"] is None or spec["hi"] <= meta["hi"]
    kinds = {control_spec(c, t)["kind"] for t in TUNABLES}
    assert kinds == {"slider", "dropdown", "checkbox", "number"}
