"""Property-based tests over every kind of input a user hands the tools: no input gives a
traceback, none changes or loses existing data (tests/fuzz_properties.py has the checks).

Few examples here (the suite stays fast); ``benchmarks/fuzz_inputs.py`` runs many more and
reports the counts.
"""

from __future__ import annotations

import fuzz_properties as fuzz  # noqa: E402
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

FEW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)
SCHEMAS = fuzz.config_schemas()


@pytest.mark.parametrize("name", sorted(SCHEMAS))
def test_config_files_of_every_schema(name):
    model, path = SCHEMAS[name]
    base = yaml.safe_load(path.read_text()) or {}

    @FEW
    @given(fuzz.mutated(base))
    def run(doc):
        fuzz.check_config(name, model, doc)

    run()


@FEW
@given(fuzz.label_lines)
def test_label_lines(line):
    fuzz.check_label_line(line)


@FEW
@given(st.one_of(fuzz.mutated(fuzz.models_json_template()), fuzz.values))
def test_models_json(doc):
    fuzz.check_models_json(doc)


@FEW
@given(fuzz.log_records)
def test_run_log_records(extra):
    fuzz.check_log(extra)


@FEW
@given(fuzz.wire_sessions, st.lists(st.floats(0, 0.3), min_size=16, max_size=16))
def test_protocol_frames_to_the_simulated_robot(lines, dts):
    fuzz.check_device(lines, dts)


@FEW
@given(fuzz.camera_files)
def test_camera_files(spec):
    fuzz.check_camera_file(spec)


@FEW
@given(fuzz.transform_files)
def test_hand_eye_files(entries):
    fuzz.check_transform_file(entries)


def test_the_checks_catch_what_they_claim():
    """The properties are not vacuous: a known-good input is accepted, a known-bad one refused."""
    fuzz.COUNTS.clear()
    model, path = SCHEMAS["robot"]
    fuzz.check_config("robot", model, yaml.safe_load(path.read_text()))
    fuzz.check_config("robot", model, {"max_velocity": {"translation": True, "tilt": 1}})
    fuzz.check_label_line('{"frame_id": 5, "files": {}, "tep_visible": "yes"}')
    fuzz.check_models_json(fuzz.models_json_template())
    fuzz.check_models_json({**fuzz.models_json_template(), "files": {"tep.onnx": {"sha256": "0" * 64}}})
    assert fuzz.COUNTS == {("config:robot", "accepted"): 1, ("config:robot", "refused"): 1,
                        ("label line", "refused"): 1, ("models.json", "accepted"): 1, ("models.json", "refused"): 1}
    moving = [fuzz._request("ENA", ["1"], 1), fuzz._request("HOME", [], 2)]
    fuzz.check_device(moving, [0.01, 0.01])
    assert fuzz.COUNTS[("protocol frame", "accepted")] == 1
