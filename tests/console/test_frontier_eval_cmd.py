"""``tiltscan frontier-eval``: scores on a synthetic labelled set whose answer is known ray by ray."""

import json
import math

import cv2
import numpy as np
import pytest

from console.cli import main
from console.frontier_eval_cmd import run_frontier_eval_command
from core.perception.frontier_eval import load_labelled_set, resolve_geometry

H = W = 400
RANGE_M = 10.0  # 0.025 m a pixel; the 3 % tolerance is 0.3 m = 12 px
HFOV_DEG = 60.0  # scan angles 60 .. 120 deg by 1 deg: 61 rays, 3.5 px apart at 200 px


def _ray_pixel(angle_deg, r):
    """The pixel of ray ``angle_deg`` at step ``r`` (eq. 4 with the extractor's rounding)."""
    x = math.floor(W / 2.0 + r * math.cos(math.radians(angle_deg)) + 0.5)
    y = math.floor(H - 1.0 - r * math.sin(math.radians(angle_deg)) + 0.5)
    return x, y


# ray index -> (first labelled step or None, detection step or None)
CASES = {
    **dict.fromkeys(range(10), (200, 205)),  # match: 5 px = 0.125 m late
    **dict.fromkeys(range(10, 15), (200, 150)),  # too early
    **dict.fromkeys(range(15, 20), (200, 260)),  # too late
    **dict.fromkeys(range(20, 25), (200, None)),  # no point
    **dict.fromkeys(range(25, 30), (None, 300)),  # spurious
}


def _pair(class_id=1):
    image = np.full((H, W), 40, np.uint8)
    mask = np.zeros((H, W), np.uint8)
    for i, (truth, det) in CASES.items():
        angle = 60.0 + i
        if truth is not None:
            for r in range(truth, truth + 6):
                mask[_ray_pixel(angle, r)[::-1]] = class_id
        if det is not None:
            image[_ray_pixel(angle, det)[::-1]] = 255
    return image, mask


@pytest.fixture
def labelled(tmp_path):
    images, masks = tmp_path / "images", tmp_path / "images" / "masks"
    masks.mkdir(parents=True)
    for name, class_id in (("a", 1), ("b", 7)):
        image, mask = _pair(class_id)
        assert cv2.imwrite(str(images / f"{name}.png"), image)
        assert cv2.imwrite(str(masks / f"{name}.png"), mask)
    assert cv2.imwrite(str(images / "c.png"), np.zeros((H, W), np.uint8))  # no mask: listed, skipped
    (images / "fan.json").write_text(json.dumps({"range_max_m": RANGE_M, "range_min_m": 0.0, "hfov_deg": HFOV_DEG}))
    return images, masks


def test_counts_and_scores_are_the_constructed_ones(labelled, tmp_path):
    images, masks = labelled
    out = tmp_path / "overlays"
    result = run_frontier_eval_command(images, masks, mode="threshold", out=out)
    json.dumps(result)
    assert result["unmatched_images"] == ["c.png"]
    assert result["geometry"]["source"].endswith("fan.json") and result["tolerance_m"] == pytest.approx(0.3)
    for row in result["images"]:
        assert (row["rays"], row["truth"], row["detections"], row["tp"]) == (61, 25, 25, 10)
        assert (row["no_point"], row["too_early"], row["too_late"], row["spurious"]) == (5, 5, 5, 5)
        assert row["precision"] == row["recall"] == row["f1"] == pytest.approx(0.4)
        assert row["median_error_m"] == pytest.approx(5 * RANGE_M / H)
    overall = result["overall"]
    assert (overall["images"], overall["truth"], overall["tp"], overall["detections"]) == (2, 50, 20, 50)
    assert overall["f1"] == pytest.approx(0.4) and overall["median_error_m"] == pytest.approx(0.125)
    # each image's rays with truth are of one class (1 in a, 7 in b): split by class, and summed apart
    per_class = {"truth": 25, "tp": 10, "no_point": 5, "too_early": 5, "too_late": 5, "recall": 0.4}
    assert [row["by_class"] for row in result["images"]] == [{"1": per_class}, {"7": per_class}]
    assert overall["by_class"] == {"1": per_class, "7": per_class}

    overlay = cv2.imread(str(out / "a.png"), cv2.IMREAD_COLOR)
    assert overlay.shape == (H, W, 3)
    x, y = _ray_pixel(60.0, 205)
    assert overlay[y, x].tolist() == [255, 200, 0]  # a matched detection
    x, y = _ray_pixel(60.0 + 12, 150)
    assert overlay[y, x].tolist() == [0, 0, 255]  # a detection too early
    x, y = _ray_pixel(60.0 + 22, 200)
    assert overlay[y, x].tolist() == [0, 220, 0]  # a truth point (with a magenta cross around it)
    assert overlay[y, x + 3].tolist() == [255, 0, 255]


def test_tolerance_and_explicit_geometry(labelled):
    images, masks = labelled
    tight = run_frontier_eval_command(images, masks, mode="threshold", tolerance_pct=0.1)  # 0.01 m < 0.125 m
    assert tight["overall"]["tp"] == 0 and tight["overall"]["too_late"] == 2 * 15
    # a wider aperture scans more rays; range_m from the option overrides fan.json's
    wide = run_frontier_eval_command(images, masks, mode="threshold", hfov_deg=80.0, range_m=20.0)
    assert wide["overall"]["rays"] == 2 * 81 and wide["tolerance_m"] == pytest.approx(0.6)
    assert wide["images"][0]["median_error_m"] == pytest.approx(5 * 20.0 / H)


def test_cli_json_and_overrides(labelled, capsys):
    images, masks = labelled
    argv = ["frontier-eval", str(images), str(masks), "--mode", "threshold", "--set", "frontier.threshold=40", "--json"]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["config"]["threshold"] == 40
    # the 40-grey background now fires at the first step of every ray: all too early or spurious
    o = result["overall"]
    assert (o["detections"], o["tp"], o["too_early"], o["spurious"]) == (2 * 61, 0, 2 * 25, 2 * 36)
    assert main(["frontier-eval", str(images), str(masks), "--mode", "threshold"]) == 0
    assert "F1 0.400" in capsys.readouterr().out


def test_every_mode_runs_on_the_set(labelled):
    images, masks = labelled
    for mode in ("robust", "relative", "soca_cfar", "ca_cfar"):
        result = run_frontier_eval_command(images, masks, mode=mode)
        assert result["overall"]["rays"] == 2 * 61 and result["mode"] == mode


def test_errors_name_the_folder_or_the_file(labelled, tmp_path):
    images, masks = labelled
    with pytest.raises(ValueError, match="IMAGES_DIR"):
        run_frontier_eval_command(tmp_path / "nowhere", masks)
    with pytest.raises(ValueError, match="MASKS_DIR"):
        run_frontier_eval_command(images, tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no images"):
        run_frontier_eval_command(empty, masks)
    with pytest.raises(ValueError, match="none with a mask"):
        load_labelled_set(images, empty)
    cv2.imwrite(str(masks / "a.png"), np.zeros((H - 1, W), np.uint8))
    with pytest.raises(ValueError, match=r"a\.png: mask shape \(399, 400\) differs"):
        run_frontier_eval_command(images, masks)
    (images / "fan.json").unlink()
    with pytest.raises(ValueError, match="--range-m and --hfov-deg"):
        resolve_geometry(images)
    assert resolve_geometry(images, range_m=5.0, hfov_deg=90.0)["source"] == "options"
    (images / "fan.json").write_text('{"range_max_m": "ten"}')
    with pytest.raises(ValueError, match=r"fan\.json: range_max_m must be a finite number"):
        resolve_geometry(images)
    with pytest.raises(ValueError, match=r"frontier\.FIELD"):
        run_frontier_eval_command(images, masks, range_m=5.0, hfov_deg=60.0, overrides={"sonar.range_m": 5})
    with pytest.raises(ValueError, match="mode"):
        run_frontier_eval_command(images, masks, mode="best")


@pytest.fixture(scope="module")
def tank_set(tmp_path_factory):
    """12 labelled images of the simulator's tank scenario (hard cases on), with fan.json."""
    from sim.openloop import run_open_loop
    from sim.scenario import load_scenario

    out = tmp_path_factory.mktemp("tank")
    run_open_loop(load_scenario("tank", seed=3), seconds=8.0, out_dir=out, max_images=12, seed=3, labels=True)
    return out


@pytest.mark.slow
def test_robust_preset_beats_the_papers_threshold_on_simulated_hard_cases(tank_set):
    paper = run_frontier_eval_command(tank_set, tank_set / "masks", mode="threshold")["overall"]
    robust = run_frontier_eval_command(tank_set, tank_set / "masks", mode="robust")["overall"]
    assert paper["images"] == robust["images"] == 12
    assert robust["f1"] >= paper["f1"] + 0.08  # about 0.74 against 0.58 on 40-image sets
    assert robust["near_points"] <= 0.02 * robust["detections"]  # the near band is the ring's background
    assert paper["near_points"] >= 0.15 * paper["detections"]  # where I_th = 180 fires on it (24 % here)


@pytest.mark.slow
def test_a_resized_export_with_the_apex_below_the_image_scores_through_the_fitted_geometry(tank_set, tmp_path):
    """The same set exported as real software does (cropped above the apex, x and y resized
    differently): --geometry auto fits each fan, the masks are read through the same geometry, and
    the scores stay those of the original images."""
    import json

    fan = json.loads((tank_set / "fan.json").read_text())
    (tmp_path / "masks").mkdir()
    for image_path in sorted(tank_set.glob("*.png")):
        image = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
        mask = cv2.imread(str(tank_set / "masks" / image_path.name), cv2.IMREAD_UNCHANGED)
        h, w = image.shape
        size = (round(w * 0.8), round((h - 60) * 1.1))  # rows from the apex up cut away, then resized
        cv2.imwrite(str(tmp_path / image_path.name), cv2.resize(image[: h - 60], size, interpolation=cv2.INTER_AREA))
        cv2.imwrite(
            str(tmp_path / "masks" / image_path.name), cv2.resize(mask[: h - 60], size, interpolation=cv2.INTER_NEAREST)
        )
    original = run_frontier_eval_command(tank_set, tank_set / "masks", mode="robust")["overall"]
    with pytest.raises(ValueError, match="--range-m"):
        run_frontier_eval_command(tmp_path, tmp_path / "masks", mode="robust", geometry="auto")
    exported = run_frontier_eval_command(
        tmp_path, tmp_path / "masks", mode="robust", geometry="auto", range_m=fan["range_max_m"]
    )
    assert exported["overall"]["images"] == 12
    for row in exported["images"]:
        g = row["fan_geometry"]
        assert g["source"] == "auto" and abs(g["hfov_deg"] - fan["hfov_deg"]) < 0.5
        assert g["apex_y_px"] > size[1]  # below the image
    assert abs(exported["overall"]["f1"] - original["f1"]) < 0.06, (exported["overall"], original)
