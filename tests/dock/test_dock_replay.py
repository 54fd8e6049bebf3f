"""`colibri-dock replay`: bad records cost one line each (never a traceback), the annotated video
plays back with one frame per cycle, recorded frames are matched to their cycles, the sheet."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from colibri_dock.cli import app
from colibri_dock.config import DockConfig
from colibri_dock.sim.trial import run_simulation


@pytest.fixture(scope="module")
def sim_log(module_tmp) -> Path:
    d = module_tmp("logs")
    res = run_simulation(DockConfig(), 1, 2, perception="noisy", log_dir=d)[0]
    assert res.success
    return d / "trial_0000.jsonl"


def _cycles(path: Path) -> int:
    return sum(json.loads(x)["type"] == "cycle" for x in path.read_text().splitlines() if x.strip())


def test_bad_records_are_left_out_with_their_line(sim_log, tmp_path):
    lines = sim_log.read_text().splitlines()
    bad = tmp_path / "bad.jsonl"
    broken = dict(json.loads(lines[5]), t="abc")
    short_q = dict(json.loads(lines[9]), q=[1.0, 2.0])
    bad_event = {"type": "event", "t": None, "kind": "pause"}
    out = lines[:5] + [json.dumps(broken)] + lines[5:9] + [json.dumps(short_q), json.dumps(bad_event)] + lines[9:]
    bad.write_text("\n".join(out) + "\n")
    r = CliRunner().invoke(app, ["replay", str(bad)])
    assert r.exit_code == 0, r.output
    assert "Traceback" not in r.output
    assert f"{bad}: line 6: cycle record: 't' is 'abc', not a number (left out)" in r.output
    assert "line 11: cycle record: 'q' is not a list of 5 numbers" in r.output
    assert "line 12: event record: 't' is None" in r.output
    assert f"cycles: {_cycles(sim_log)}" in r.output  # every good cycle kept
    only_bad = tmp_path / "only_bad.jsonl"
    only_bad.write_text(lines[0] + "\n" + json.dumps(broken) + "\n")
    r = CliRunner().invoke(app, ["replay", str(only_bad)])
    assert r.exit_code == 2 and "no usable cycle record (1 left out)" in r.output and "Traceback" not in r.output


def test_video_plays_back_with_one_frame_per_cycle_and_the_sheet(sim_log, tmp_path):
    import cv2

    out = tmp_path / "run.mp4"
    r = CliRunner().invoke(app, ["replay", str(sim_log), "--video", str(out), "--video-width", "320"])
    assert r.exit_code == 0, r.output
    n = _cycles(sim_log)
    assert f"({n} frames, 320x180" in r.output and "picture: drawn" in r.output
    cap = cv2.VideoCapture(str(out))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    assert len(frames) == n and frames[0].shape == (180, 320, 3)
    banner = frames[n // 2][2:14, 4:40]  # the ENABLED banner, green
    assert banner[..., 1].mean() > banner[..., 2].mean() + 40
    sheet = tmp_path / "run_summary.png"
    assert sheet.is_file() and cv2.imread(str(sheet)).shape[0] > 500


def test_recorded_frames_are_matched_to_their_cycles(tmp_path):
    import cv2

    from colibri_dock.cameras.base import Frame
    from colibri_dock.view import fan_out
    from colibri_dock.view.cli import sim_frames_folder
    from colibri_dock.view.recorder import FrameRecorder

    recorder = FrameRecorder(sim_frames_folder(tmp_path))
    shade = {}

    def camera(**cycle):  # a stand-in camera: cycle k's frame is grey level 40 + (k % 50) * 4
        k = len(shade)
        shade[cycle["t"]] = 40 + (k % 50) * 4
        frame = Frame(np.full((90, 160, 3), shade[cycle["t"]], np.uint8), cycle["now"], k)
        recorder(**dict(cycle, frame=frame))

    res = run_simulation(DockConfig(), 1, 2, perception="noisy", log_dir=tmp_path, observer=fan_out(camera))[0]
    recorder.close()
    assert recorder.written == res.cycles and recorder.dropped == 0
    index = (tmp_path / "trial_0000.frames" / "index.jsonl").read_text().splitlines()
    assert len(index) == res.cycles + 1 and json.loads(index[-1]) == {"dropped": 0}
    out = tmp_path / "rec.mp4"
    r = CliRunner().invoke(app, ["replay", str(tmp_path / "trial_0000.jsonl"), "--video", str(out),
                                 "--video-width", "320"])
    assert r.exit_code == 0 and "picture: recorded" in r.output, r.output
    cap = cv2.VideoCapture(str(out))
    cycles = [json.loads(x) for x in (tmp_path / "trial_0000.jsonl").read_text().splitlines()]
    cycles = [c for c in cycles if c["type"] == "cycle"]
    for k, c in enumerate(cycles):
        ok, f = cap.read()
        assert ok
        if k % 17 == 0:  # a corner away from the overlay shows that cycle's recorded frame
            assert abs(float(f[-8:, -8:].mean()) - shade[c["t"]]) < 6, k
