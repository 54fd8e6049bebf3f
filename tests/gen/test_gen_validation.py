"""Bad input to ``colibri-gen`` gives one line naming the culprit, before any work, and loses
nothing: labels with non-finite / out-of-image values (verify, preview), a background folder
with unreadable files, impossible output folders. No Blender needed: each is refused before it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from train_fixtures import make_tep_dataset  # noqa: E402

from colibri_gen.backgrounds import BackgroundError, BackgroundPool

CLI = [sys.executable, "-m", "colibri_gen"]


def run_cli(*args):
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=120)


def _one_error_line(p) -> str:
    assert "Traceback" not in p.stderr + p.stdout
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    return lines[0]


def _dataset_with_bad_line(tmp_path: Path, line: str) -> Path:
    root = make_tep_dataset(tmp_path / "ds", n=3, size=(64, 48))
    with (root / "labels.jsonl").open("a") as fh:
        fh.write(line + "\n")
    return root


@pytest.mark.parametrize(
    "values, field",
    [
        ('"tep_px": [NaN, 20.0]', "'tep_px' is not finite"),
        ('"tep_px": [500.0, 20.0]', "'tep_px' (500, 20) is outside the 64x48 image"),
        ('"tep_px": [20.0, 20.0], "t_cam_trocar_mm": [0, Infinity, 40]', "'t_cam_trocar_mm' is not finite"),
    ],
)
def test_verify_and_preview_name_the_frame_and_the_field(tmp_path, values, field):
    line = '{"frame_id": 1, "files": {"image": "images/000001.png"}, "tep_visible": true, ' + values + "}"
    root = _dataset_with_bad_line(tmp_path, line)
    before = (root / "labels.jsonl").read_bytes()
    p = run_cli("verify", root)
    assert p.returncode == 1 and "Traceback" not in p.stdout + p.stderr
    assert any(ln.startswith("frame 1: ") and field in ln for ln in p.stdout.splitlines()), p.stdout
    sheet = tmp_path / "sheet.png"
    p = run_cli("preview", root, "--out", sheet)
    assert p.returncode == 2 and f"frame 1: {field}" in _one_error_line(p)
    assert not sheet.exists() and (root / "labels.jsonl").read_bytes() == before


def test_verify_survives_a_nan_frame_id(tmp_path):
    root = _dataset_with_bad_line(tmp_path, '{"frame_id": NaN, "files": {}, "tep_visible": false}')
    p = run_cli("verify", root)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert "'frame_id' must be a whole number" in p.stdout


def _backgrounds(tmp_path: Path) -> Path:
    folder = tmp_path / "bg"
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(folder / f"good{i}.jpg"), rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    (folder / "x_corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    (folder / "sub").mkdir()
    (folder / "sub" / "empty.png").write_bytes(b"")
    return folder


def test_every_background_is_checked_up_front_and_the_bad_ones_listed(tmp_path):
    folder = _backgrounds(tmp_path)
    pool = BackgroundPool(folder)  # the first file is fine: the constructor alone does not notice
    with pytest.raises(BackgroundError) as exc:
        pool.check_all()
    text = str(exc.value)
    assert "2 of 5 background images cannot be read: sub/empty.png, x_corrupt.jpg" in text and "\n" not in text
    (folder / "x_corrupt.jpg").unlink()
    (folder / "sub" / "empty.png").unlink()
    BackgroundPool(folder).check_all()


def test_render_refuses_a_bad_background_folder_before_writing(tmp_path):
    out = tmp_path / "out"
    for extra in ([], ["--resume"]):
        p = run_cli("render", "--out", out, "--count", 2, "--backgrounds", _backgrounds(tmp_path / str(len(extra))),
                    *extra)
        assert p.returncode == 2 and "cannot be read: sub/empty.png, x_corrupt.jpg" in _one_error_line(p)
        assert not out.exists()


def test_render_refuses_an_impossible_out_before_work(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("keep")
    for out, message in ((afile / "ds", f"{afile} is a file, not a folder"), (afile, "exists and is not a folder"),
                         (Path("/proc/colibri-ds"), "cannot write in /proc")):
        p = run_cli("render", "--out", out, "--count", 1)
        assert p.returncode == 2 and message in _one_error_line(p)
    assert afile.read_text() == "keep"


def test_verify_reads_the_good_dataset_unchanged(tmp_path):
    root = make_tep_dataset(tmp_path / "ds", n=2, size=(64, 48))
    lines = (root / "labels.jsonl").read_text().splitlines()
    p = run_cli("verify", root)
    # fixture frames have no pose: verify says so, by frame, and nothing else
    assert p.returncode == 1 and {ln.split(": ", 1)[1] for ln in p.stdout.splitlines()} == {"pose fields missing"}
    assert [json.loads(x)["frame_id"] for x in lines] == [0, 1]
