"""Property checks over every kind of user input, shared by tests/test_fuzz_inputs.py (few examples)
and benchmarks/fuzz_inputs.py (many): config files of every schema, label lines, ``models.json``,
run-log records and protocol frames sent to the simulated robot.

Each ``check_*`` takes one generated input, feeds it to the reader a user's command would use and
asserts: no exception but the reader's own one-line error (no traceback), the files read are
unchanged, nothing already there is lost (good records still read back, byte for byte), and what
is accepted is consistent (a config round-trips, a verified model file has the recorded hash, the
robot moves only once enabled and homed, inside its limits). ``COUNTS`` tallies the inputs by
target and outcome.
"""

from __future__ import annotations

import copy
import json
import math
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import yaml
from hypothesis import strategies as st

COUNTS: Counter = Counter()  # (target, "accepted" | "refused") -> inputs tried

# ----------------------------------------------------------------------------- values

NASTY_TEXT = ["", "0", "1e400", "nan", "inf", "-inf", "true", "no", "-1", "..", "/etc/passwd", "configs/robot.yaml",
              "\u00e9\u6f22", "a" * 300, "0x10", "1_000", " 5 ", "*", "\n"]
scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-2**70, 2**70), st.integers(-3, 300),
    st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e3, 1e3),
    st.text(max_size=12), st.sampled_from(NASTY_TEXT),
)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=8)


def _paths(node, prefix=()):
    """Every (path, value) inside nested dicts / lists."""
    yield prefix, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


def mutate(draw, base):
    """``base`` (JSON-like) with 1-3 random edits: a value replaced by a nasty one, a key deleted,
    an unknown key added, a list shortened or lengthened. ``draw``: hypothesis' draw function."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p, _ in _paths(doc)]
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["set", "set", "set", "delete", "add", "resize"]))
        if not path:
            if op in ("set", "delete"):
                doc = draw(values)
            continue
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        if op == "set":
            parent[key] = draw(values)
        elif op == "delete" and isinstance(parent, dict):
            del parent[key]
        elif op == "add" and isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=8))] = draw(values)
        elif op == "resize" and isinstance(parent[key], list):
            parent[key] = parent[key][:-1] if parent[key] and draw(st.booleans()) else parent[key] + [draw(values)]
    return doc


@st.composite
def mutated(draw, base):
    """Strategy: :func:`mutate` of ``base``."""
    return mutate(draw, base)


def _one_line(exc: BaseException, starts: str | None = None) -> str:
    text = str(exc)
    assert text and "\n" not in text, f"error is not one line: {text!r}"
    if starts is not None:
        assert text.startswith(starts), f"error does not name {starts}: {text!r}"
    return text


def _count(target: str, accepted: bool) -> None:
    COUNTS[(target, "accepted" if accepted else "refused")] += 1


# ----------------------------------------------------------------------------- configs


def config_schemas() -> dict[str, tuple[type, Path]]:
    """Every config schema with its bundled default file."""
    from colibri_core.config import config_dir
    from colibri_core.schemas import RobotConfig, TrocarEyeConfig
    from colibri_dock.config import DockConfig
    from colibri_gen.config import GenConfig
    from colibri_train.pose.task import PoseConfig
    from colibri_train.tep.task import TepConfig

    d = config_dir()
    return {"robot": (RobotConfig, d / "robot.yaml"), "trocar": (TrocarEyeConfig, d / "trocar_23g.yaml"),
            "gen": (GenConfig, d / "gen" / "default.yaml"), "dock": (DockConfig, d / "dock" / "default.yaml"),
            "train-tep": (TepConfig, d / "train" / "tep.yaml"), "train-pose": (PoseConfig, d / "train" / "pose.yaml")}


def check_config(name: str, model: type, doc) -> None:
    """A config file holding ``doc`` loads into ``model`` or is refused with one line naming the file."""
    from colibri_core.config import ConfigError, config_from_dict, dump_config, load_config

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{name}.yaml"
        path.write_text(yaml.dump(doc, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper), allow_unicode=True),
                        encoding="utf-8")
        before = path.read_bytes()
        try:
            cfg = load_config(path, model)
        except ConfigError as exc:
            _one_line(exc, str(path))
            _count(f"config:{name}", False)
            return
        finally:
            assert path.read_bytes() == before, "the config file was changed"
    dumped = dump_config(cfg)
    assert dump_config(config_from_dict(dumped, model)) == dumped, "an accepted config does not round-trip"
    assert not any(isinstance(v, float) and not math.isfinite(v) for _, v in _paths(dumped)), "NaN/inf accepted"
    _count(f"config:{name}", True)


# ----------------------------------------------------------------------------- label lines

_CAMERA = {"K": [[100.0, 0.0, 15.5], [0.0, 100.0, 11.5], [0.0, 0.0, 1.0]], "dist": [0.0] * 5, "width": 32,
           "height": 24}
GOOD_LABEL = {"frame_id": 0, "files": {"image": "images/000000.png"}, "tep_px": [10.25, 7.5], "tep_visible": True,
              "R_cam_trocar": np.eye(3).tolist(), "t_cam_trocar_mm": [0.0, 0.0, 40.0], "axis_cam": [0.0, 0.0, 1.0],
              "seed": 0, "params": {"eye": True}}


def _label_dataset(root: Path) -> list[str]:
    """A 2-frame dataset (images included); returns its good label lines."""
    import cv2

    (root / "images").mkdir(parents=True)
    lines = []
    for fid in (0, 1):
        lab = {**GOOD_LABEL, "frame_id": fid, "files": {"image": f"images/{fid:06d}.png"}}
        cv2.imwrite(str(root / lab["files"]["image"]), np.full((24, 32, 3), 90, np.uint8))
        lines.append(json.dumps(lab))
    (root / "dataset.json").write_text(json.dumps({"format": "colibridoc-dataset", "format_version": 1,
                                                   "camera": _CAMERA}))
    return lines


def check_label_line(line: str) -> None:
    """A dataset whose labels.jsonl holds two good lines and ``line``: every reader (the parser,
    read_labels, label_problems, training's collect_frames, colibri-gen verify) answers without a
    traceback and the good frames still read back unchanged."""
    from colibri_core.dataset import DatasetError, FrameLabel, label_problems, read_labels
    from colibri_gen.tools import verify_dataset
    from colibri_train.data import collect_frames

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        good = _label_dataset(root)
        text = ("\n".join([good[0], line.replace("\n", " "), good[1]]) + "\n").encode("utf-8", "surrogatepass")
        (root / "labels.jsonl").write_bytes(text)
        accepted = False
        try:
            obj = json.loads(line)
        except ValueError:
            obj = None
        if obj is not None:
            try:
                lab = FrameLabel.from_dict(obj, "labels.jsonl:2")
                label_problems(lab, None)
                accepted = True
            except DatasetError as exc:
                _one_line(exc, "labels.jsonl:2")
        labels = {lab.frame_id: lab for lab in read_labels(root)}
        for g in good:  # the good frames are all there, unchanged (unless the fuzzed line re-labels one)
            want = FrameLabel.from_dict(json.loads(g))
            if not (accepted and obj.get("frame_id") == want.frame_id):
                assert labels[want.frame_id] == want, "a good label was lost or changed"
        try:
            collect_frames([root], require="tep")
        except DatasetError as exc:
            _one_line(exc)
        problems = verify_dataset(root)
        assert all(isinstance(p, str) for v in problems.values() for p in v)
        assert (root / "labels.jsonl").read_bytes() == text, "labels.jsonl was changed"
    _count("label line", accepted)


label_lines = st.one_of(
    mutated(GOOD_LABEL).map(lambda d: json.dumps(d, allow_nan=True)),
    st.text(max_size=60),
    st.builds(json.dumps, values),
)


# ----------------------------------------------------------------------------- models.json

_MODEL_BYTES = b"not really an onnx file, but hashed like one"


def models_json_template() -> dict:
    import hashlib

    sha = hashlib.sha256(_MODEL_BYTES).hexdigest()
    return {"format": "colibridoc-models", "format_version": 2,
            "files": {"tep.onnx": {"sha256": sha, "size_bytes": len(_MODEL_BYTES)}},
            "tep": {"file": "tep.onnx", "task": "tep", "sha256": sha, "size_bytes": len(_MODEL_BYTES)}}


def check_models_json(doc) -> None:
    """A models folder with ``models.json`` = ``doc``: verified or refused with one line; an
    accepted file really has the hash models.json records; nothing in the folder changes."""
    from colibri_infer.model_files import ModelFilesError, model_section, sha256_file, verify_models_dir

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        (d / "tep.onnx").write_bytes(_MODEL_BYTES)
        (d / "models.json").write_text(json.dumps(doc, allow_nan=True), encoding="utf-8")
        before = {p.name: p.read_bytes() for p in d.iterdir()}
        try:
            hashes = verify_models_dir(d)
            model_section(json.loads((d / "models.json").read_text()), "tep", d / "models.json")
            accepted = True
        except ModelFilesError as exc:
            _one_line(exc)
            accepted = False
        if accepted:
            for name, sha in hashes.items():
                assert sha256_file(d / name) == sha, f"{name} accepted with a wrong hash"
        assert {p.name: p.read_bytes() for p in d.iterdir()} == before, "the models folder was changed"
    _count("models.json", accepted)


# ----------------------------------------------------------------------------- run-log records

GOOD_CYCLE = {"type": "cycle", "t": 0.0, "stage": "acquire", "q": [0.0] * 5, "tip_base": [0.0, 0.0, 0.0],
              "plan": {"tep_base": [1.0, 2.0, 3.0], "axis_err_rad": 0.1}, "estimate": {"found": True}}


def check_log(extra: list) -> None:
    """A run log (header, three good cycles, ``extra`` records and lines): ``replay``'s reader
    gives a run with every good cycle, or one line; its summary never raises."""
    from colibri_dock.logging_jsonl import LogFormatError
    from colibri_dock.replay import load_run, stage_durations, summary_text

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.jsonl"
        good = [{**GOOD_CYCLE, "t": 100.0 + i} for i in range(3)]
        lines = [json.dumps({"type": "header", "source": "run"}), json.dumps(good[0])]
        lines += [x if isinstance(x, str) else json.dumps(x, allow_nan=True) for x in extra]
        lines += [json.dumps(g) for g in good[1:]]
        text = "\n".join(ln.replace("\n", " ") for ln in lines) + "\n"
        path.write_bytes(text.encode("utf-8", "surrogatepass"))
        try:
            run = load_run(path)
            summary_text(run)
            stage_durations(run)
            accepted = True
        except LogFormatError as exc:
            _one_line(exc, str(path))
            accepted = False
        if accepted:
            ts = set(np.asarray(run["t"], float).tolist())
            assert {g["t"] for g in good} <= ts, "a good cycle record was lost"
        assert path.read_bytes() == text.encode("utf-8", "surrogatepass"), "the log was changed"
    _count("log record", accepted)


log_records = st.lists(st.one_of(
    mutated(GOOD_CYCLE),
    mutated({"type": "event", "t": 1.0, "kind": "stop", "detail": "x"}),
    mutated({"type": "end", "t": 2.0, "outcome": "docked", "cycles": 3}),
    st.dictionaries(st.sampled_from(["type", "t", "q", "stage", "plan", "truth"]), values, max_size=5),
    st.text(max_size=30),
), min_size=1, max_size=4)


# ----------------------------------------------------------------------------- protocol frames


def _request(verb: str, args: list, seq: int) -> bytes:
    from colibri_dock.robot import protocol as proto

    body = " ".join([str(seq), verb, *args]).encode("ascii", "replace")
    return b">" + body + b"*" + proto.crc_hex(body).encode() + b"\n"


int_tokens = st.one_of(st.integers(-3_000_000_000, 3_000_000_000).map(str), st.integers(-50_000, 50_000).map(str),
                       st.sampled_from(["01", "-0", "+5", "1.5", "x", "9" * 12, "", "nan"]))
wire_lines = st.one_of(
    st.builds(lambda v, a, s: _request(v, a, s),
              st.sampled_from(["ID?", "PING", "HOME", "ENA", "POS?", "STAT?", "LIM?", "MOVA", "VEL", "STOP",
                               "ESTOP", "CLR", "WDG", "WDG?", "MOVE", "ena", "X" * 30]),
              st.lists(int_tokens, max_size=7), st.integers(0, 65535)),
    st.binary(max_size=80),
    st.builds(lambda b: b + b"\n", st.binary(max_size=40)),
)


def _plausible(verb: str):
    """Well-formed requests a host might send (enable, home, moves and velocities near the range)."""
    axis = st.integers(-30_000_000, 30_000_000).map(str)  # nm / urad
    n_args = {"ENA": 1, "MOVA": 6, "VEL": 6, "WDG": 1}.get(verb, 0)
    extra = st.lists(st.one_of(axis, st.integers(0, 200).map(str)), min_size=n_args, max_size=n_args)
    return st.builds(lambda a, s: _request(verb, a, s), extra if verb not in ("ENA",) else st.just(["1"]),
                     st.integers(0, 65535))


wire_sessions = st.lists(st.one_of(wire_lines, *(_plausible(v) for v in ("ENA", "HOME", "MOVA", "VEL", "STOP", "CLR",
                                                                          "WDG", "POS?"))), min_size=1, max_size=16)


def check_device(lines: list[bytes], dts: list[float]) -> None:
    """Frames sent to the simulated robot's controller: it never raises, every reply is a valid
    reply frame, nothing moves before an accepted ``ENA 1``, and no axis ever exceeds its travel
    limits or its maximum speed."""
    from colibri_dock.clock import SimClock
    from colibri_dock.robot import protocol as proto
    from colibri_dock.robot.device_model import DeviceModel

    clock = SimClock()
    dev = DeviceModel(clock=clock)
    q0 = dev.actual_q().copy()
    lo, hi = dev.kin.q_min, dev.kin.q_max
    vmax = np.array([dev.config.max_velocity.translation] * 3 + [dev.config.max_velocity.tilt] * 2)
    enabled_ok = False

    def safe(after: str) -> None:
        q = dev.actual_q()
        assert np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6), f"outside the limits: {q} after {after}"
        assert np.all(np.abs(dev.v) <= vmax * (1 + 1e-6) + 1e-9), f"too fast: {dev.v} after {after}"
        if not enabled_ok:
            assert np.allclose(q, q0, atol=1e-12), f"moved before an accepted ENA 1: {q} after {after}"

    for line, dt in zip(lines, dts, strict=False):
        clock.advance(dt)
        reply = dev.handle_line(line, clock.now())
        if reply is not None:
            r = proto.parse_reply(reply)
            assert r is not None, f"invalid reply {reply!r} to {line!r}"
            cmd = proto.parse_request(line)
            if r.ok and isinstance(cmd, proto.Command) and cmd.verb == "ENA" and cmd.args == (1,):
                enabled_ok = True
        safe(repr(line))
    for _ in range(4):  # and while whatever was started runs out (or the watchdog stops it)
        clock.advance(0.5)
        dev.advance(clock.now())
        safe("the end")
    _count("protocol frame", enabled_ok)


# ----------------------------------------------------------------------------- calibration files

def _yaml_number(v) -> str:
    if isinstance(v, float) and math.isnan(v):
        return ".nan"
    if isinstance(v, float) and math.isinf(v):
        return ".inf" if v > 0 else "-.inf"
    return json.dumps(v) if not isinstance(v, str) else v


def _opencv_matrix(name: str, rows: int, cols: int, data: list) -> str:
    body = ", ".join(_yaml_number(v) for v in data)
    return f"{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {body} ]\n"


camera_numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-5e3, 5e3),
                           st.integers(-10, 5000), st.sampled_from(["x", "", "1e999", "[]"]))
camera_files = st.tuples(
    st.lists(camera_numbers, min_size=9, max_size=9),
    st.lists(camera_numbers, min_size=0, max_size=6), st.one_of(st.integers(-5, 5000), camera_numbers),
    st.one_of(st.integers(-5, 5000), camera_numbers), st.sampled_from([3, 2, 4]), st.booleans())


def check_camera_file(spec) -> None:
    """An OpenCV FileStorage camera file with these numbers: a camera the projection can honour
    (finite, fx, fy > 0, no skew, principal point in the image) or one line naming the file."""
    from colibri_core.camera import CalibrationFileError, CameraModel

    K, dist, width, height, rows, keep_good = spec
    if keep_good:  # half of the inputs: the rig camera with one value replaced
        good = [1812.4, 0.0, 646.2, 0.0, 1809.7, 357.9, 0.0, 0.0, 1.0]
        good[len(dist) % 9] = K[0]
        K, dist, width, height, rows = good, [-0.085, 0.21, 0.0004, -0.0006, 0.0], 1280, 720, 3
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "camera.yaml"
        text = (f"%YAML:1.0\n---\nimage_width: {_yaml_number(width)}\nimage_height: {_yaml_number(height)}\n"
                + _opencv_matrix("camera_matrix", rows, 3, K[: rows * 3])
                + _opencv_matrix("distortion_coefficients", 1, max(len(dist), 1), dist or [0]))
        path.write_text(text)
        try:
            cam = CameraModel.from_yaml(path)
            accepted = True
        except CalibrationFileError as exc:
            _one_line(exc, str(path))
            accepted = False
        assert path.read_text() == text
    if accepted:
        assert np.all(np.isfinite(cam.K)) and np.all(np.isfinite(cam.dist)) and cam.fx > 0 and cam.fy > 0
        assert cam.K[0, 1] == 0 and cam.in_image(np.array([cam.cx, cam.cy]))[0]
    _count("camera file", accepted)


def check_transform_file(entries: list) -> None:
    """A hand-eye file: a finite rigid T_tool_cam or one line naming the file."""
    from colibri_core.transforms import is_rigid, load_transform_yaml

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hand_eye.yaml"
        text = "%YAML:1.0\n---\n" + _opencv_matrix("T_tool_cam", 4, 4, entries)
        path.write_text(text)
        try:
            T = load_transform_yaml(path)
            accepted = True
        except ValueError as exc:
            _one_line(exc, str(path))
            accepted = False
        assert path.read_text() == text
    if accepted:
        assert np.all(np.isfinite(T)) and is_rigid(T, atol=1e-4)
    _count("hand-eye file", accepted)


_T_GOOD = [1.0, 0, 0, 0.5, 0, 1.0, 0, -2.0, 0, 0, 1.0, 30.0, 0, 0, 0, 1.0]
transform_files = st.one_of(
    st.tuples(st.integers(0, 15), camera_numbers).map(lambda iv: [iv[1] if i == iv[0] else v
                                                                   for i, v in enumerate(_T_GOOD)]),
    st.lists(camera_numbers, min_size=16, max_size=16),
)
