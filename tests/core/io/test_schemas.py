"""The recording format against Foxglove's published JSON schemas (vendored in
tests/data/foxglove_schemas, see its README): every message of every foxglove.* channel of a real
console recording validates, the schemas we register require what Foxglove's require, and every
schema a recording registers is itself valid JSON Schema."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from jsonschema import Draft202012Validator
from jsonschema.exceptions import best_match
from jsonschema.validators import validator_for

from core.io.scan import ScanReport, scan
from core.io.schemas import SCHEMAS, TOPICS

FOXGLOVE_SCHEMAS = Path(__file__).resolve().parents[2] / "data" / "foxglove_schemas"
FOXGLOVE_NAMES = sorted(name for name in SCHEMAS if name.startswith("foxglove."))


def _published_file(schema_name: str) -> Path:
    return FOXGLOVE_SCHEMAS / f"{schema_name.removeprefix('foxglove.')}.json"


def _validator(schema: dict[str, Any]) -> Draft202012Validator:
    """A validator for ``schema`` (its own ``$schema`` draft, else 2020-12), the schema itself
    checked against its meta-schema first."""
    cls = validator_for(schema, default=Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema)


def _first_error(validator: Any, instance: Any) -> str | None:
    error = best_match(validator.iter_errors(instance))
    if error is None:
        return None
    schema_path = "/".join(str(p) for p in error.absolute_schema_path)
    return f"at {error.json_path}: {error.message} (schema path {schema_path})"


def test_every_foxglove_message_of_a_real_recording_validates_against_foxglove_schemas(live_recording):
    published = {name: _validator(json.loads(_published_file(name).read_text())) for name in FOXGLOVE_NAMES}
    counts: Counter[str] = Counter()
    report = ScanReport(str(live_recording.path), 0)
    for raw in scan(live_recording.path, report=report):
        if not raw.schema_name.startswith("foxglove."):
            continue
        index = counts[raw.topic]
        counts[raw.topic] += 1
        assert raw.message_encoding == "json" and raw.schema_encoding == "jsonschema", raw.topic
        error = _first_error(published[raw.schema_name], json.loads(raw.data))
        if error is not None:
            pytest.fail(
                f"{raw.topic} message {index} ({raw.schema_name}) fails "
                f"{_published_file(raw.schema_name).relative_to(FOXGLOVE_SCHEMAS.parents[2])} {error}"
            )
    assert report.complete and report.error is None
    foxglove_topics = {topic for topic, schema in TOPICS.items() if schema.startswith("foxglove.")}
    assert set(counts) == foxglove_topics, "every foxglove channel is in the recording, each checked"
    assert counts["/viz/trajectory"] >= 1 and counts["/viz/prediction"] >= 10 and counts["/sonar/image"] >= 10


def test_every_message_validates_against_the_schema_its_channel_registers(live_recording):
    validators: dict[str, Any] = {}
    counts: Counter[str] = Counter()
    for raw in scan(live_recording.path, report=ScanReport(str(live_recording.path), 0)):
        if raw.schema_name not in validators:
            schema = json.loads(raw.schema_data)
            assert schema == SCHEMAS[raw.schema_name], f"{raw.topic}: the registered schema is not SCHEMAS'"
            validators[raw.schema_name] = _validator(schema)  # meta-schema checked here
        index = counts[raw.topic]
        counts[raw.topic] += 1
        error = _first_error(validators[raw.schema_name], json.loads(raw.data))
        if error is not None:
            pytest.fail(f"{raw.topic} message {index} fails its channel's schema {raw.schema_name} {error}")
    assert {name for name in validators if name.startswith("tiltscan.")} >= {
        "tiltscan.Odometry",
        "tiltscan.SonarFrame",
        "tiltscan.Config",
        "tiltscan.Mission",
    }


def test_every_foxglove_message_of_every_message_type_validates(tmp_path, all_messages):
    """Every message type through the recorder (a sonar frame, odometry, a plan, a prediction, a
    cloud): each foxglove.* message it writes, against Foxglove's schema."""
    from core.io.writer import Recorder
    from core.types import MpcPrediction, StepOutput

    rng = np.random.default_rng(2)
    _, messages, cloud, traj, hold = all_messages(rng)
    path = tmp_path / "every-type.mcap"
    with Recorder(path) as rec:
        for m in messages:
            rec.write(m)
        rec.write_step(StepOutput(t_s=1.2, cloud_delta=cloud, trajectory=traj))
        rec.write(MpcPrediction(1.3, rng.normal(size=(11, 12))))
        rec.write_step(StepOutput(t_s=1.4, trajectory=hold))
        rec.write_cloud(cloud, t_s=1.5, snapshot=True)
    published = {name: _validator(json.loads(_published_file(name).read_text())) for name in FOXGLOVE_NAMES}
    counts: Counter[str] = Counter()
    for raw in scan(path, report=ScanReport(str(path), 0)):
        if raw.schema_name.startswith("foxglove."):
            error = _first_error(published[raw.schema_name], json.loads(raw.data))
            assert error is None, f"{raw.topic} message {counts[raw.topic]} ({raw.schema_name}) {error}"
            counts[raw.topic] += 1
    assert counts["/viz/trajectory"] == 2 and counts["/viz/prediction"] == 2 and counts["/sonar/image"] == 2
    assert counts["/tf"] == 1 and counts["/map/cloud"] == 1 and counts["/map/cloud_delta"] == 1


@pytest.mark.parametrize("name", sorted(SCHEMAS))
def test_every_schema_we_register_is_valid_json_schema(name):
    Draft202012Validator.check_schema(SCHEMAS[name])


def _objects(published: Any, ours: Any, path: str) -> list[tuple[str, dict, dict]]:
    """Every object node of ``published`` with the node at the same place in ``ours``."""
    out = []
    if isinstance(published, dict) and published.get("type") == "object":
        assert isinstance(ours, dict) and ours.get("type") == "object", f"{path}: not an object in ours"
        out.append((path, published, ours))
        for key, sub in published.get("properties", {}).items():
            assert key in ours.get("properties", {}), f"{path}.{key}: missing from ours"
            out += _objects(sub, ours["properties"][key], f"{path}.{key}")
    elif isinstance(published, dict) and published.get("type") == "array":
        assert isinstance(ours, dict) and ours.get("type") == "array", f"{path}: not an array in ours"
        out += _objects(published["items"], ours["items"], f"{path}[]")
    return out


@pytest.mark.parametrize("name", FOXGLOVE_NAMES)
def test_our_foxglove_schemas_have_foxglove_fields_and_require_what_foxglove_requires(name):
    published = json.loads(_published_file(name).read_text())
    nodes = _objects(published, SCHEMAS[name], name)
    assert len(nodes) > 1
    for path, theirs, ours in nodes:
        assert set(ours["properties"]) == set(theirs["properties"]), path
        assert set(theirs.get("required", [])) <= set(ours.get("required", [])), f"{path}: required"
