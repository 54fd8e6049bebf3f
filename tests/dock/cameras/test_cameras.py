"""Replay cameras: image folders and videos give RGB frames with running indices and video time."""

import cv2
import numpy as np
import pytest

from colibri_dock.cameras.base import CameraError
from colibri_dock.cameras.replay_camera import ReplayCamera


def _write_images(folder, n=3):
    folder.mkdir()
    for i in range(n):
        bgr = np.zeros((6, 8, 3), np.uint8)
        bgr[..., 2] = 10 * (i + 1)  # red channel in BGR order
        cv2.imwrite(str(folder / f"{i:03d}.png"), bgr)


def test_folder_replay_is_rgb_indexed_and_ends(tmp_path):
    _write_images(tmp_path / "f")
    cam = ReplayCamera(tmp_path / "f", fps=10.0)
    frames = list(cam)
    assert [f.index for f in frames] == [0, 1, 2]
    assert [f.timestamp for f in frames] == pytest.approx([0.0, 0.1, 0.2])
    assert [int(f.rgb[0, 0, 0]) for f in frames] == [10, 20, 30] and frames[0].rgb[0, 0, 2] == 0
    with pytest.raises(EOFError):
        cam.read()
    cam.close()


def test_unreadable_image_in_a_replay_folder_is_one_line(tmp_path):
    _write_images(tmp_path / "f", n=1)
    (tmp_path / "f" / "001.png").write_bytes(b"broken")
    cam = ReplayCamera(tmp_path / "f")
    cam.read()
    with pytest.raises(CameraError, match="001.png: replay image missing or not readable"):
        cam.read()


def test_video_replay(tmp_path):
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (32, 24))
    for i in range(4):
        writer.write(np.full((24, 32, 3), 40 * i, np.uint8))
    writer.release()
    with ReplayCamera(path) as cam:
        frames = list(cam)
    assert len(frames) == 4 and frames[-1].index == 3
    assert frames[1].timestamp == pytest.approx(1 / cam.fps)
    assert frames[0].rgb.shape == (24, 32, 3) and frames[0].rgb.dtype == np.uint8
