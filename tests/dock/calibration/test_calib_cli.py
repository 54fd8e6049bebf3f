"""``colibri-dock calibrate``: synth -> camera -> hand-eye end to end, record against the
simulated robot, and the error paths (one clear line, exit code 2, nothing lost)."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from colibri_core.camera import CameraModel
from colibri_core.transforms import load_transform_yaml
from colibri_dock.calibration.hand_eye import transform_error
from colibri_dock.calibration.synthetic import load_truth
from colibri_dock.cli import app

BOARD = "charuco:11x7:2.5:1.8:DICT_4X4_50"
runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, ["calibrate", *map(str, args)])


def assert_one_line_error(result, *words: str) -> str:
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.output
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def synth_set(module_tmp):
    folder = module_tmp("cli") / "set"
    r = invoke("synth", "--out", folder, "--board", BOARD, "--width", 640, "--height", 360, "--poses-count", 25,
               "--perturb-mm", 0.8, "--perturb-deg", 1.0, "--seed", 4)
    assert r.exit_code == 0, r.output
    return folder


def test_synth_camera_hand_eye_end_to_end(synth_set, tmp_path):
    truth = load_truth(synth_set)
    cam_out, he_out = tmp_path / "camera.yaml", tmp_path / "hand_eye.yaml"
    r = invoke("camera", "--images", synth_set, "--board", BOARD, "--out", cam_out)
    assert r.exit_code == 0, r.output
    assert "RMS reprojection error" in r.output and "000024.png" in r.output
    cam = CameraModel.from_yaml(cam_out)  # loads back through the shared model
    report = json.loads((tmp_path / "camera.yaml.report.json").read_text())
    assert len(report["images"]) == 25 and report["not_found"] == []
    # within 3 of its own standard deviations (robot poses tilt little: cx is known to ~0.45 px)
    std = report["std_fx_fy_cx_cy_px"]
    assert abs(cam.fx / truth["camera"].fx - 1) < 0.005
    assert abs(cam.cx - truth["camera"].cx) < 3 * std[2] and abs(cam.cy - truth["camera"].cy) < 3 * std[3]
    assert report["tangential"] and report["tangential_z"] > 3  # the truth lens has p1, p2: found

    r = invoke("hand-eye", "--images", synth_set, "--poses", synth_set / "poses.jsonl", "--camera", cam_out,
               "--board", BOARD, "--method", "all", "--out", he_out)
    assert r.exit_code == 0, r.output
    for m in ("tsai", "park", "horaud", "andreff", "daniilidis", "held-out residuals"):
        assert m in r.output
    T = load_transform_yaml(he_out, "T_tool_cam")  # as colibri-dock run / sim load it
    d_mm, d_deg = transform_error(T, truth["T_tool_cam"])
    assert d_mm < 0.1 and d_deg < 0.1, (d_mm, d_deg)
    report = json.loads((tmp_path / "hand_eye.yaml.report.json").read_text())
    assert report["holdout"]["n"] == 5 and len(report["methods"]) == 5


def test_record_cli_with_sim_robot_and_synthetic_camera(tmp_path):
    out = tmp_path / "rec"
    r = invoke("record", "--port", "sim", "--camera", "synthetic", "--out", out, "--poses-count", 5,
               "--width", 320, "--height", 180)
    assert r.exit_code == 0, r.output
    assert "recorded 5 views" in r.output
    assert len((out / "poses.jsonl").read_text().splitlines()) == 5
    assert (out / "truth" / "hand_eye.yaml").is_file()
    r = invoke("record", "--port", "sim", "--camera", "synthetic", "--out", out, "--poses-count", 5,
               "--width", 320, "--height", 180)
    assert r.exit_code == 0 and "resumed: 5 views" in r.output


def test_bad_board_spec(synth_set, tmp_path):
    r = invoke("camera", "--images", synth_set, "--board", "charuco:9x6:2.5", "--out", tmp_path / "c.yaml")
    assert_one_line_error(r, "board spec", "charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT")
    assert not (tmp_path / "c.yaml").exists()


def test_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    assert_one_line_error(invoke("camera", "--images", tmp_path / "empty", "--board", BOARD), "no images")
    assert_one_line_error(invoke("camera", "--images", tmp_path / "missing", "--board", BOARD), "not found")


def test_wrong_board_gives_too_few_images(synth_set, tmp_path):
    r = invoke("camera", "--images", synth_set, "--board", "charuco:5x4:2.5:1.8:DICT_6X6_50", "--out", tmp_path / "c")
    assert_one_line_error(r, "only 0 of 25 images show the board")


def test_mismatched_poses_and_images(synth_set, tmp_path):
    folder = tmp_path / "set"
    shutil.copytree(synth_set, folder)
    truth_cam = folder / "truth" / "camera.yaml"
    (folder / "000003.png").unlink()
    r = invoke("hand-eye", "--images", folder, "--camera", truth_cam, "--board", BOARD, "--out", tmp_path / "h.yaml")
    assert_one_line_error(r, "24 images", "25 poses", "no image for pose(s) 000003.png")
    lines = (folder / "poses.jsonl").read_text().splitlines()
    (folder / "poses.jsonl").write_text("\n".join(ln for ln in lines if "000003.png" not in ln and "000007" not in ln)
                                        + "\n")
    r = invoke("hand-eye", "--images", folder, "--camera", truth_cam, "--board", BOARD, "--out", tmp_path / "h.yaml")
    assert_one_line_error(r, "24 images", "23 poses", "no pose for image(s) 000007.png")
    assert not (tmp_path / "h.yaml").exists()


def test_hand_eye_error_paths(synth_set, tmp_path):
    cam = synth_set / "truth" / "camera.yaml"
    assert_one_line_error(invoke("hand-eye", "--images", synth_set, "--camera", cam, "--method", "magic"),
                          "--method 'magic'")
    assert_one_line_error(invoke("hand-eye", "--images", synth_set, "--camera", tmp_path / "nope.yaml"),
                          "camera file not found")
    bad = tmp_path / "poses.jsonl"
    bad.write_text('{"image": "000000.png", "q": [1, 2]}\n{"image": "000001.png"}\n')
    assert_one_line_error(invoke("hand-eye", "--images", synth_set, "--poses", bad, "--camera", cam),
                          "poses.jsonl:1", "'q' must be")
    small = CameraModel.from_yaml(cam).scaled(320, 180)
    small.to_yaml(tmp_path / "small.yaml")
    assert_one_line_error(invoke("hand-eye", "--images", synth_set, "--camera", tmp_path / "small.yaml"),
                          "640x360 but the camera file is 320x180")


def test_degenerate_pose_set_cli(tmp_path):
    folder = tmp_path / "one_axis"
    r = invoke("synth", "--out", folder, "--width", 320, "--height", 180, "--poses-count", 6, "--one-axis")
    assert r.exit_code == 0, r.output
    r = invoke("hand-eye", "--images", folder, "--camera", folder / "truth" / "camera.yaml", "--out",
               tmp_path / "h.yaml")
    assert_one_line_error(r, "degenerate pose set", "about one axis")
    assert not (tmp_path / "h.yaml").exists()


def test_synth_refuses_a_foreign_folder(tmp_path):
    (tmp_path / "mine.txt").write_text("keep")
    assert_one_line_error(invoke("synth", "--out", tmp_path, "--width", 320, "--height", 180), "not empty")
    assert (tmp_path / "mine.txt").read_text() == "keep"

