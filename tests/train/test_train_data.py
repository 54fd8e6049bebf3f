"""Dataset reading, split, augmentation geometry, COCO import / export and frame extraction."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from train_fixtures import make_tep_dataset  # noqa: E402
from typer.testing import CliRunner

from colibri_core.dataset import Dataset, DatasetError
from colibri_train.augment import AugmentConfig, TepAugment
from colibri_train.cli import app
from colibri_train.coco import export_coco, import_coco
from colibri_train.data import TepHeatmapDataset, collect_frames, read_rgb, split_frames
from colibri_train.frames import extract_frames


def _dot_image(w, h, tep):
    img = np.zeros((h, w, 3), np.uint8)
    cv2.circle(img, (int(round(tep[0] * 16)), int(round(tep[1] * 16))), 5 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4)
    return img


def _centroid(img):
    g = img.astype(float).mean(axis=2)
    g = np.clip(g - 60, 0, None)
    vv, uu = np.mgrid[0:g.shape[0], 0:g.shape[1]]
    return np.array([(g * uu).sum() / g.sum(), (g * vv).sum() / g.sum()])


@pytest.mark.parametrize(("p_coarse", "tol_px"), [(0.0, 0.2), (1.0, 0.5)])
def test_augment_moves_tep_with_the_image(p_coarse, tol_px):
    rng = np.random.default_rng(0)
    cfg = AugmentConfig(p_exclude=0.0, p_coarse=p_coarse, brightness=0, contrast=0, saturation=0, hue_deg=0,
                        gamma=0, p_blur=0, p_noise=0, rotate_deg=20)
    aug = TepAugment(cfg, output_size=(96, 80))
    for _ in range(25):
        tep = rng.uniform([20, 20], [140, 100])
        out, new_tep, _ = aug(_dot_image(160, 120, tep), tep, rng)
        assert out.shape == (80, 96, 3)
        assert new_tep is not None
        assert np.linalg.norm(_centroid(out) - new_tep) < tol_px


def test_augment_exclude_crops_give_empty_targets():
    rng = np.random.default_rng(1)
    aug = TepAugment(AugmentConfig(p_exclude=1.0), output_size=(48, 48))
    n_none = 0
    for _ in range(20):
        tep = np.array([80.0, 60.0])
        out, new_tep, hm = aug(_dot_image(160, 120, tep), tep, rng, heatmap=np.ones((120, 160), np.float32))
        if new_tep is None:
            n_none += 1
            assert hm.max() == 0
    assert n_none >= 15


def test_dataset_items_and_photometric_augmentation(tmp_path):
    ds = make_tep_dataset(tmp_path / "ds", n=3, negatives=1, size=(64, 48))
    recs = collect_frames([ds])
    assert len(recs) == 4
    items = TepHeatmapDataset(recs, sigma=2.0, augment=TepAugment(AugmentConfig(), (32, 32)), seed=5)
    a, b = items[0], items[0]
    assert a["image"].shape == (3, 32, 32) and a["heatmap"].shape == (1, 32, 32)
    assert (a["image"] == b["image"]).all()          # deterministic per (seed, epoch, index)
    items.set_epoch(1)
    assert not (items[0]["image"] == a["image"]).all()
    plain = TepHeatmapDataset(recs, sigma=1.0)
    it = plain[0]
    v, u = np.unravel_index(int(it["heatmap"][0].argmax()), (48, 64))
    assert np.allclose([u, v], np.round(it["tep_px"].numpy()))
    neg = plain[3]
    assert not bool(neg["has_tep"]) and float(neg["heatmap"].max()) == 0 and np.isnan(neg["tep_px"]).all()
    stored = TepHeatmapDataset(recs, target="stored")[1]
    assert np.allclose(stored["heatmap"], plain[1]["heatmap"], atol=1e-6)


def test_split_is_by_frame_id_stable_and_seeded(tmp_path):
    small = make_tep_dataset(tmp_path / "a", n=40, size=(32, 32), seed=2, write_heatmaps=False)
    tr, va = split_frames(collect_frames([small]), 0.25, seed=0)
    assert 4 <= len(va) <= 18 and len(tr) + len(va) == 40
    # growing the dataset keeps every earlier frame on its side
    big = make_tep_dataset(tmp_path / "b", n=60, size=(32, 32), seed=2, write_heatmaps=False)
    tr2, va2 = split_frames(collect_frames([big]), 0.25, seed=0)
    assert {r.frame_id for r in va} == {r.frame_id for r in va2 if r.frame_id < 40}
    _, va3 = split_frames(collect_frames([small]), 0.25, seed=1)
    assert {r.frame_id for r in va3} != {r.frame_id for r in va}
    _, vb = split_frames(collect_frames([small]), 0.3, seed=0, block=10)
    assert all({r.frame_id // 10 for r in vb} for _ in [0])
    blocks = {r.frame_id // 10 for r in vb}
    assert {r.frame_id for r in vb} == {i for i in range(40) if i // 10 in blocks}


def test_errors_no_labels_and_wrong_size(tmp_path):
    empty = make_tep_dataset(tmp_path / "e", n=0, size=(32, 32))
    with pytest.raises(DatasetError, match="no frames with TEP labels"):
        collect_frames([empty])
    with pytest.raises(DatasetError, match="not found"):
        collect_frames([tmp_path / "missing"])
    ds = make_tep_dataset(tmp_path / "d", n=1, size=(32, 32))
    from colibri_core.dataset import write_png

    write_png(ds / "images" / "000000.png", np.zeros((30, 32, 3), np.uint8))
    with pytest.raises(DatasetError, match="image is 32x30, expected 32x32"):
        read_rgb(collect_frames([ds])[0])


def _coco(tmp_path, points, size=(64, 48), vis=2):
    img_dir = tmp_path / "imgs"
    img_dir.mkdir(parents=True, exist_ok=True)
    images, anns = [], []
    for i, p in enumerate(points):
        cv2.imwrite(str(img_dir / f"f{i}.jpg"), np.full((size[1], size[0], 3), 90, np.uint8))
        images.append({"id": 10 + i, "file_name": f"f{i}.jpg", "width": size[0], "height": size[1]})
        if p is not None:
            anns.append({"id": i + 1, "image_id": 10 + i, "category_id": 3, "keypoints": [p[0], p[1], vis],
                         "num_keypoints": 1})
    data = {"images": images, "annotations": anns,
            "categories": [{"id": 3, "name": "trocar", "keypoints": ["tep"]}]}
    path = img_dir.parent / "ann.json"
    path.write_text(json.dumps(data))
    return path, img_dir


def test_coco_import_half_pixel_and_visibility(tmp_path):
    path, imgs = _coco(tmp_path, [(10.5, 20.5), (0.5, 0.5), None])
    summary = import_coco(path, imgs, tmp_path / "out", unannotated="negative")
    assert summary == {"frames": 3, "labelled": 2, "negatives": 1, "skipped": 0, "size": [64, 48],
                       "camera_nominal": True}
    labs = Dataset(tmp_path / "out").labels
    assert labs[0].tep_px == [10.0, 20.0]                       # CVAT's (10.5, 20.5) is pixel (10, 20)'s centre
    assert labs[1].tep_px == [0.0, 0.0] and labs[2].tep_px is None and not labs[2].tep_visible
    assert labs[0].params["coco_image_id"] == 10
    hm = Dataset(tmp_path / "out").heatmap(labs[0])
    assert np.unravel_index(int(hm.argmax()), hm.shape) == (20, 10)
    # integer-index tools: offset 0
    import_coco(path, imgs, tmp_path / "out0", offset=0.0, heatmaps=False)
    assert Dataset(tmp_path / "out0").labels[0].tep_px == [10.5, 20.5]
    # v=0 is "not labelled": skipped (or a negative on request)
    p2, i2 = _coco(tmp_path / "v0", [(5.0, 5.0), (30.0, 30.0)], vis=0)
    with pytest.raises(DatasetError, match="no labelled 'trocar' keypoints"):
        import_coco(p2, i2, tmp_path / "o2")
    # an existing dataset is not overwritten
    with pytest.raises(DatasetError, match="already holds a dataset"):
        import_coco(path, imgs, tmp_path / "out", unannotated="negative")


def test_coco_round_trip(tmp_path):
    ds = make_tep_dataset(tmp_path / "ds", n=5, negatives=2, size=(80, 60), seed=4)
    export_coco(ds, tmp_path / "coco.json")
    summary = import_coco(tmp_path / "coco.json", ds, tmp_path / "back", v0="negative")
    assert summary["labelled"] == 5 and summary["negatives"] == 2
    a, b = Dataset(ds), Dataset(tmp_path / "back")
    for la, lb in zip(a.labels, b.labels, strict=True):
        assert la.tep_visible == lb.tep_visible
        if la.tep_px is not None:
            assert np.allclose(la.tep_px, lb.tep_px, atol=1e-9)
        assert (a.image(la) == b.image(lb)).all()


def test_coco_cli_error_lines(tmp_path):
    r = CliRunner().invoke(app, ["import-coco", str(tmp_path / "nope.json"), str(tmp_path), str(tmp_path / "o")])
    assert r.exit_code == 2 and "annotation file not found" in r.output
    path, imgs = _coco(tmp_path, [(10.0, 10.0)], size=(64, 48))
    cv2.imwrite(str(imgs / "f0.jpg"), np.zeros((40, 64, 3), np.uint8))          # not the size the JSON says
    r = CliRunner().invoke(app, ["import-coco", str(path), str(imgs), str(tmp_path / "o")])
    assert r.exit_code == 2 and "image is 64x40, the COCO file says 64x48" in r.output
    assert "Traceback" not in r.output


def test_extract_frames_every_n_and_resume(tmp_path):
    video = tmp_path / "rig.avi"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert wr.isOpened()
    for i in range(23):
        wr.write(np.full((48, 64, 3), i * 10, np.uint8))
    wr.release()
    s = extract_frames(video, tmp_path / "out", every=5)
    assert s["written"] == 5 and s["frames"] == 5 and s["size"] == [64, 48]   # frames 0, 5, 10, 15, 20
    files = sorted(p.name for p in (tmp_path / "out" / "images").iterdir())
    assert files == [f"rig_{i:06d}.png" for i in (0, 5, 10, 15, 20)]
    tpl = json.loads((tmp_path / "out" / "coco_template.json").read_text())
    assert len(tpl["images"]) == 5 and tpl["categories"][0]["keypoints"] == ["tep"]
    again = extract_frames(video, tmp_path / "out", every=5)
    assert again["written"] == 0 and again["kept"] == 5
    r = CliRunner().invoke(app, ["extract-frames", str(tmp_path / "none.mp4"), str(tmp_path / "o")])
    assert r.exit_code == 2 and "video file not found" in r.output


# --- bad labels and run folders are refused with one line, before training, losing nothing


def _append_label(root: Path, line: str) -> None:
    with (root / "labels.jsonl").open("a") as fh:
        fh.write(line + "\n")


def _tep(*args):
    return CliRunner().invoke(app, ["tep", *map(str, args), "--steps", "1", "--batch", "1", "--no-progress",
                                    "--encoder", "resnet18"])


@pytest.mark.parametrize("tep, field", [("[NaN, 10.0]", "'tep_px' is not finite"),
                                        ("[1000.0, 10.0]", "'tep_px' (1000, 10) is outside the 96x64 image")])
def test_a_bad_visible_tep_is_named_not_turned_into_a_negative(tmp_path, tep, field):
    root = make_tep_dataset(tmp_path / "ds", n=3)
    _append_label(root, '{"frame_id": 7, "files": {"image": "images/000000.png"}, "tep_visible": true, '
                        f'"tep_px": {tep}}}')
    with pytest.raises(DatasetError) as exc:
        collect_frames([root], require="tep")
    assert str(exc.value).startswith(f"{root / 'labels.jsonl'}: frame 7: {field}")
    r = _tep("--data", root, "--out", tmp_path / "run")
    assert r.exit_code == 2 and f"frame 7: {field}" in r.output and not (tmp_path / "run").exists()


def test_a_training_set_without_a_visible_tep_is_refused(tmp_path):
    root = make_tep_dataset(tmp_path / "neg", n=0, negatives=3)
    assert len(collect_frames([root], require="tep")) == 3  # an eval set of negatives is fine
    r = _tep("--data", root, "--out", tmp_path / "run")
    assert r.exit_code == 2 and "no frame with a visible TEP among 3 training frame(s)" in r.output
    assert not (tmp_path / "run").exists()


def test_resume_on_an_empty_folder_says_so_and_bad_out_folders_are_one_line(tmp_path):
    root = make_tep_dataset(tmp_path / "ds", n=4)
    for out in (tmp_path / "empty", tmp_path / "missing"):
        if out.name == "empty":
            out.mkdir()
        r = _tep("--data", root, "--out", out, "--resume")
        assert r.exit_code == 2 and "--resume, but the folder holds no training run" in r.output
        assert not (out / "config.yaml").exists()
    afile = tmp_path / "afile"
    afile.write_text("keep")
    r = _tep("--data", root, "--out", afile / "run")
    assert r.exit_code == 2 and f"{afile} is a file, not a folder" in r.output and afile.read_text() == "keep"
    r = _tep("--data", root, "--out", "/proc/colibri-run")
    assert r.exit_code == 2 and "cannot write in /proc" in r.output


@pytest.mark.parametrize("point, message", [((float("nan"), 5.0), "must be finite numbers"),
                                            (("12", 5.0), "must be finite numbers"),
                                            ((70.0, 5.0), "the labelled TEP (70, 5) is outside the 64x48 image")])
def test_coco_import_refuses_a_bad_keypoint_naming_it(tmp_path, point, message):
    path, imgs = _coco(tmp_path, [(10.5, 20.5), point])
    with pytest.raises(DatasetError) as exc:
        import_coco(path, imgs, tmp_path / "out")
    assert message in str(exc.value) and str(path) in str(exc.value) and not (tmp_path / "out").exists()
