"""Dataset layout: atomic frames, torn-line recovery, resume identity, readers, heatmap."""

import json

import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.dataset import (
    Dataset,
    DatasetError,
    DatasetWriter,
    FrameLabel,
    read_exr,
    read_labels,
    write_exr,
)
from colibri_core.heatmap import gaussian_heatmap

CAM = CameraModel(np.array([[100.0, 0, 15.5], [0, 100.0, 11.5], [0, 0, 1]]), 32, 24)


def _meta(seed=1):
    return {"camera": CAM.to_dict(), "master_seed": seed, "config": {"a": 1}}


def _label(i):
    return FrameLabel(frame_id=i, files={}, tep_px=[10.25, 7.5], tep_visible=True,
                      R_cam_trocar=np.eye(3).tolist(), t_cam_trocar_mm=[0, 0, 40.0],
                      axis_cam=[0, 0, 1.0], seed=i, params={"eye": True})


def _write(w, i):
    img = np.full((24, 32, 3), i, np.uint8)
    hm = gaussian_heatmap(32, 24, [10.25, 7.5])
    return w.write_frame(_label(i), image=img, heatmap=hm, depth=np.full((24, 32), 40.0, np.float32),
                         mask=np.zeros((24, 32), np.uint8))


def test_write_read_round_trip(tmp_path):
    root = tmp_path / "ds"
    w = DatasetWriter(root, _meta(), identity_keys=("config", "master_seed"))
    for i in range(3):
        _write(w, i)
    ds = Dataset(root)
    assert len(ds) == 3 and ds.camera.size == (32, 24)
    lab = ds.labels[2]
    assert lab.files["image"] == "images/000002.png"
    assert ds.image(lab)[0, 0].tolist() == [2, 2, 2]
    np.testing.assert_array_equal(ds.heatmap(lab), gaussian_heatmap(32, 24, [10.25, 7.5]))
    assert ds.depth(lab).dtype == np.float32 and ds.mask(lab).shape == (24, 32)
    np.testing.assert_array_equal(lab.R, np.eye(3))
    assert not list(root.rglob("*.tmp*"))  # no temp files left behind


def test_torn_last_line_is_skipped_and_repaired_on_resume(tmp_path):
    root = tmp_path / "ds"
    w = DatasetWriter(root, _meta(), identity_keys=("config", "master_seed"))
    _write(w, 0)
    with open(root / "labels.jsonl", "a") as fh:
        fh.write('{"frame_id": 1, "files": {"ima')  # writer killed mid-line
    assert [lab.frame_id for lab in read_labels(root)] == [0]
    with pytest.raises(DatasetError):
        read_labels(root, strict=True)
    w2 = DatasetWriter(root, _meta(), identity_keys=("config", "master_seed"), resume=True)
    assert w2.done_ids() == {0}
    _write(w2, 1)
    lines = (root / "labels.jsonl").read_text().splitlines()
    assert [json.loads(x)["frame_id"] for x in lines] == [0, 1]


def test_refuses_other_dataset_and_non_empty_folder(tmp_path):
    root = tmp_path / "ds"
    w = DatasetWriter(root, _meta(seed=1), identity_keys=("config", "master_seed"))
    _write(w, 0)
    before = (root / "labels.jsonl").read_bytes()
    with pytest.raises(DatasetError, match="holds another dataset \\('master_seed' differs\\)"):
        DatasetWriter(root, _meta(seed=2), identity_keys=("config", "master_seed"), resume=True)
    with pytest.raises(DatasetError, match="pass --resume"):
        DatasetWriter(root, _meta(seed=1), identity_keys=("config", "master_seed"))
    assert (root / "labels.jsonl").read_bytes() == before
    other = tmp_path / "photos"
    other.mkdir()
    (other / "holiday.jpg").write_bytes(b"x")
    with pytest.raises(DatasetError, match="not empty"):
        DatasetWriter(other, _meta())
    assert (other / "holiday.jpg").read_bytes() == b"x"


def test_reader_errors(tmp_path):
    with pytest.raises(DatasetError, match="dataset folder not found"):
        Dataset(tmp_path / "missing")
    (tmp_path / "x").mkdir()
    with pytest.raises(DatasetError, match="no dataset.json"):
        Dataset(tmp_path / "x")
    (tmp_path / "x" / "dataset.json").write_text("{broken")
    with pytest.raises(DatasetError, match="not valid JSON"):
        Dataset(tmp_path / "x")
    with pytest.raises(DatasetError, match="src: 'files' is required"):
        FrameLabel.from_dict({"frame_id": 1}, "src")
    (tmp_path / "bad.exr").write_bytes(b"not exr")
    with pytest.raises(DatasetError, match="not a readable EXR"):
        read_exr(tmp_path / "bad.exr")


def test_exr_is_float32_exact(tmp_path):
    a = np.random.default_rng(0).random((9, 13)).astype(np.float32)
    write_exr(tmp_path / "a.exr", a)
    b = read_exr(tmp_path / "a.exr")
    assert b.dtype == np.float32
    np.testing.assert_array_equal(a, b)


def test_heatmap_centred_on_subpixel_tep_and_truncated():
    hm = gaussian_heatmap(64, 48, [20.0, 30.0], sigma=1.0, radius=15.0)
    assert hm.dtype == np.float32 and hm[30, 20] == 1.0 and np.unravel_index(hm.argmax(), hm.shape) == (30, 20)
    assert hm[30, 21] == pytest.approx(np.exp(-0.5), rel=1e-6)
    hm2 = gaussian_heatmap(64, 48, [20.3, 30.6], sigma=2.0, radius=15.0)
    vv, uu = np.mgrid[:48, :64]
    w = hm2 / hm2.sum()
    assert (uu * w).sum() == pytest.approx(20.3, abs=1e-3) and (vv * w).sum() == pytest.approx(30.6, abs=1e-3)
    big = gaussian_heatmap(64, 48, [32.0, 24.0], sigma=10.0, radius=5.0)
    assert big[24, 32 + 6] == 0.0 and big[24, 32 + 5] > 0
    assert not gaussian_heatmap(64, 48, None).any()
    assert not gaussian_heatmap(64, 48, [-100.0, 5.0]).any()
    with pytest.raises(ValueError):
        gaussian_heatmap(8, 8, [1, 1], sigma=0)


def test_read_rgb_is_rgb_and_errors_name_the_file(tmp_path):
    import cv2

    from colibri_core.dataset import read_rgb

    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 2] = 200  # red in OpenCV's BGR order
    cv2.imwrite(str(tmp_path / "red.png"), bgr)
    assert read_rgb(tmp_path / "red.png")[0, 0].tolist() == [200, 0, 0]
    (tmp_path / "bad.jpg").write_bytes(b"nope")

    class MyError(Exception):
        pass

    with pytest.raises(MyError, match="bad.jpg: photo missing or not readable"):
        read_rgb(tmp_path / "bad.jpg", MyError, "photo")
    with pytest.raises(DatasetError, match="missing or not readable"):
        read_rgb(tmp_path / "absent.png")


# --- label lines are typed, never coerced; bad values name the frame and the field


def _good_line(**kw):
    d = json.loads(_label(4).to_json())
    d.update(kw)
    return d


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"tep_visible": "false"}, "(frame 4): 'tep_visible' must be true or false"),
        ({"frame_id": 3.5}, "'frame_id' must be a whole number"),
        ({"frame_id": True}, "'frame_id' must be a whole number"),
        ({"tep_px": [1.0]}, "(frame 4): 'tep_px' must be [u, v]"),
        ({"tep_px": ["1", 2]}, "'tep_px' must be [u, v]"),
        ({"R_cam_trocar": [[1, 0, 0], [0, 1]]}, "'R_cam_trocar' must be 3x3"),
        ({"t_cam_trocar_mm": {"x": 1}}, "'t_cam_trocar_mm' must be 3 numbers"),
        ({"files": {"image": 3}}, "'files' must map kinds"),
        ({"params": []}, "'params' must be a JSON object"),
        ({"seed": "7"}, "'seed' must be an integer"),
    ],
)
def test_malformed_label_fields_are_named(kw, message):
    with pytest.raises(DatasetError) as exc:
        FrameLabel.from_dict(_good_line(**kw), "labels.jsonl:5")
    assert str(exc.value).startswith("labels.jsonl:5") and message in str(exc.value)


def test_label_problems_name_non_finite_and_out_of_image_fields():
    from colibri_core.dataset import label_problems

    assert label_problems(FrameLabel.from_dict(_good_line()), CAM) == []
    nan_tep = FrameLabel.from_dict(json.loads('{"frame_id": 4, "files": {}, "tep_visible": true, '
                                              '"tep_px": [NaN, 3.0]}'))
    assert [p.split(" ")[0] for p in label_problems(nan_tep, CAM)] == ["'tep_px'"]
    outside = FrameLabel.from_dict(_good_line(tep_px=[40.0, 3.0]))
    assert "outside the 32x24 image although 'tep_visible' is true" in label_problems(outside, CAM)[0]
    hidden = FrameLabel.from_dict(_good_line(tep_px=[40.0, 3.0], tep_visible=False))
    assert label_problems(hidden, CAM) == []  # a TEP out of view is a fine negative
    bad_pose = FrameLabel.from_dict(_good_line(t_cam_trocar_mm=[0, float("inf"), 40], axis_cam=[0, 0, float("nan")]))
    assert [p.split(" ")[0] for p in label_problems(bad_pose, CAM)] == ["'t_cam_trocar_mm'", "'axis_cam'"]


def test_a_malformed_camera_in_dataset_json_is_one_line(tmp_path):
    DatasetWriter(tmp_path / "d", _meta())
    meta = json.loads((tmp_path / "d" / "dataset.json").read_text())
    meta["camera"]["K"][0][0] = -5
    (tmp_path / "d" / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"dataset.json: 'camera': camera_matrix must have fx, fy > 0"):
        Dataset(tmp_path / "d")
