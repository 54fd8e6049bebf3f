"""The ``colibri-gen`` pipeline end to end (tiny Cycles frames): determinism, shards, single
frames, worker crash and kill/resume, verify, preview, BOP export, one-line errors."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.blender

TINY = ["--width", "160", "--height", "90", "--samples", "1", "--quiet"]
CLI = [sys.executable, "-m", "colibri_gen"]


def run_cli(*args, check=True, timeout=240):
    p = subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"exit {p.returncode}: {p.stderr[-2000:]}")
    return p


def label_lines(root: Path) -> list[str]:
    return [ln for ln in (root / "labels.jsonl").read_text().splitlines() if ln.strip()]


def by_id(root: Path) -> dict[int, str]:
    return {json.loads(ln)["frame_id"]: ln for ln in label_lines(root)}


def digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def ref(module_tmp) -> Path:
    out = module_tmp("gen") / "ref"
    run_cli("render", "--out", out, "--count", 6, "--workers", 1, *TINY)
    return out


def test_reference_run_is_complete_and_verifies(ref):
    lines = label_lines(ref)
    assert [json.loads(ln)["frame_id"] for ln in lines] == list(range(6))
    meta = json.loads((ref / "dataset.json").read_text())
    assert meta["seed"] == 0 and meta["camera"]["width"] == 160 and meta["run"]["frame_ids"] == list(range(6))
    for kind in ("images", "heatmaps", "depth", "masks"):
        assert len(list((ref / kind).iterdir())) == 6
    p = run_cli("verify", ref)
    assert "OK (6 frames)" in p.stdout


def test_same_seed_same_labels_any_worker_count(ref, tmp_path):
    out = tmp_path / "again"
    run_cli("render", "--out", out, "--count", 6, "--workers", 2, *TINY)
    assert (out / "labels.jsonl").read_bytes() == (ref / "labels.jsonl").read_bytes()
    other = tmp_path / "seed1"
    run_cli("render", "--out", other, "--count", 2, "--seed", 1, "--workers", 1, *TINY)
    assert by_id(other)[0] != by_id(ref)[0]


def test_shards_merge_to_the_full_run_and_single_frame_equals_frame_i(ref, tmp_path):
    for i in range(2):
        run_cli("render", "--out", tmp_path / f"s{i}", "--count", 6, "--shard", f"{i}/2", "--workers", 1, *TINY)
    assert sorted(by_id(tmp_path / "s0")) == [0, 2, 4] and sorted(by_id(tmp_path / "s1")) == [1, 3, 5]
    run_cli("merge", tmp_path / "merged", tmp_path / "s0", tmp_path / "s1")
    assert label_lines(tmp_path / "merged") == label_lines(ref)
    run_cli("verify", tmp_path / "merged")
    run_cli("render", "--out", tmp_path / "one", "--count", 6, "--frames", 4, "--workers", 0, *TINY)
    assert label_lines(tmp_path / "one") == [by_id(ref)[4]]


def test_verify_catches_a_corrupted_label_and_a_missing_file(ref, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(ref, bad)
    lines = label_lines(bad)
    d = json.loads(lines[1])
    d["tep_px"][0] += 2.0
    lines[1] = json.dumps(d)
    (bad / "labels.jsonl").write_text("\n".join(lines) + "\n")
    (bad / "images" / "000003.png").unlink()
    p = run_cli("verify", bad, check=False)
    assert p.returncode == 1
    assert "frame 1: tep_px is 2.0000 px" in p.stdout
    assert "frame 3: image:" in p.stdout
    assert "frame 0" not in p.stdout and "2 bad frame(s)" in p.stderr


def test_preview_and_bop_export(ref, tmp_path):
    import cv2

    run_cli("preview", ref, "--out", tmp_path / "sheet.png", "--count", 4, "--cols", 2, "--tile-width", 160)
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet.shape == (180, 320, 3)
    run_cli("export-bop", ref, tmp_path / "bop")
    bop = tmp_path / "bop"
    scene = bop / "train_pbr" / "000000"
    for rel in ("models/obj_000001.ply", "models/models_info.json", "models_info.json",
                "train_pbr/000000/scene_gt.json", "train_pbr/000000/scene_camera.json",
                "train_pbr/000000/scene_gt_info.json"):
        assert (bop / rel).is_file(), rel
    # models_info as the BOP toolkit reads it: str(obj_id) -> diameter, min/size x/y/z (mm), symmetries
    info = json.loads((bop / "models" / "models_info.json").read_text())["1"]
    assert set(info) >= {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"}
    assert info["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    from blender_assets.trocar_profile import read_ply

    verts, tris = read_ply(bop / "models" / "obj_000001.ply")
    assert len(tris) > 500 and tris.max() < len(verts)
    geo = json.loads((ref / "dataset.json").read_text())["trocar_model"]["geometry"]["trocar"]
    assert info["size_x"] == pytest.approx(geo["collar_diameter_mm"], abs=1e-4)  # mm, from the mesh
    assert info["min_z"] == pytest.approx(verts[:, 2].min()) and verts[:, 2].max() == pytest.approx(0.0, abs=1e-9)
    d = np.sqrt(((verts[:, None] - verts[None]) ** 2).sum(-1)).max()
    assert info["diameter"] == pytest.approx(d, abs=1e-6)
    gt = json.loads((scene / "scene_gt.json").read_text())
    cam = json.loads((scene / "scene_camera.json").read_text())
    gti = json.loads((scene / "scene_gt_info.json").read_text())
    assert len(cam) == 6 and len(cam["0"]["cam_K"]) == 9 and len(list((scene / "rgb").iterdir())) == 6
    from colibri_core.camera import CameraModel

    camera = CameraModel.from_dict(json.loads((ref / "dataset.json").read_text())["camera"])
    for ln in label_lines(ref):
        lab = json.loads(ln)
        key = str(lab["frame_id"])
        g = gt[key][0]
        assert g["obj_id"] == 1 and g["cam_t_m2c"] == lab["t_cam_trocar_mm"]  # mm
        R = np.asarray(g["cam_R_m2c"]).reshape(3, 3)  # row-major
        assert np.allclose(R, lab["R_cam_trocar"]) and np.allclose(R[:, 2], lab["axis_cam"])
        # x_cam = R x_model + t: the model's origin projects to the labelled TEP
        assert np.allclose(camera.project(R @ np.zeros(3) + np.asarray(g["cam_t_m2c"]))[0], lab["tep_px"], atol=1e-6)
        assert np.allclose(np.asarray(cam[key]["cam_K"]).reshape(3, 3), camera.K)
        inf = gti[key][0]
        assert set(inf) == {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib",
                            "visib_fract"}
        if lab["tep_visible"]:
            # occlusion-free silhouette (rasterized PLY at the label pose) contains the rendered mask
            m_all = cv2.imread(str(scene / "mask" / f"{int(key):06d}_000000.png"), cv2.IMREAD_GRAYSCALE) > 0
            m_vis = cv2.imread(str(scene / "mask_visib" / f"{int(key):06d}_000000.png"), cv2.IMREAD_GRAYSCALE) > 0
            assert m_vis.sum() > 0 and (m_vis & m_all).sum() >= 0.9 * m_vis.sum()
            assert inf["px_count_all"] >= 0.9 * inf["px_count_visib"] and 0 < inf["visib_fract"] <= 1.0
            assert 0 < inf["px_count_valid"] <= inf["px_count_all"]


def test_workbench_engine_renders_a_verifiable_dataset(tmp_path):
    out = tmp_path / "wb"
    run_cli("render", "--out", out, "--count", 2, "--workers", 1, "--engine", "workbench", *TINY)
    lab = json.loads(label_lines(out)[0])
    assert set(lab["files"]) == {"image", "heatmap", "depth"}  # Workbench has no AOVs: no trocar mask
    run_cli("verify", out)


def _workers_of(pid: int):
    import psutil

    try:
        kids = psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []
    return [k for k in kids if "spawn_main" in " ".join(k.cmdline())]


def _wait_labels(out: Path, n: int, proc, timeout=120.0) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if (out / "labels.jsonl").is_file() and len(label_lines(out)) >= n:
            return
        if proc.poll() is not None:
            raise AssertionError("the run ended before the kill")
        time.sleep(0.05)
    raise AssertionError("timed out waiting for labels")


def _same_as_ref(out: Path, ref: Path, n: int) -> None:
    """Every frame 0..n-1 exactly once, and those the reference run has with identical labels."""
    assert sorted(json.loads(ln)["frame_id"] for ln in label_lines(out)) == list(range(n))
    got = by_id(out)
    assert all(got[i] == ln for i, ln in by_id(ref).items())


# the interrupted runs render N_LONG frames so that work is left when the signal arrives, however
# fast the machine (labels are written by a background thread and can lag the renders)
N_LONG = 24


def test_killed_worker_loses_no_frame(ref, tmp_path):
    out = tmp_path / "crash"
    # no planned restarts: a worker killed between its last frame and its planned stop loses nothing and
    # is not reported, so with --restart-every 4 the kill could miss the crash this test is about
    proc = subprocess.Popen([*CLI, "render", "--out", str(out), "--count", str(N_LONG), "--workers", "1",
                             "--restart-every", "100", *TINY], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    _wait_labels(out, 1, proc)
    workers = _workers_of(proc.pid)
    assert workers, "no worker process found"
    os.kill(workers[0].pid, signal.SIGKILL)  # mid-run (it renders frame >= 1)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err
    assert "died" in err
    _same_as_ref(out, ref, N_LONG)  # every frame exactly once, same labels
    run_cli("verify", out)


def test_killed_run_resumes_to_every_frame_exactly_once(ref, tmp_path):
    out = tmp_path / "resume"
    proc = subprocess.Popen([*CLI, "render", "--out", str(out), "--count", str(N_LONG), "--workers", "1", *TINY],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_labels(out, 2, proc)
    workers = _workers_of(proc.pid)
    proc.kill()
    proc.wait()
    for w in workers:  # orphaned workers exit on their own when the pipe closes; do not wait for it
        w.wait(30)
    n_before = len(label_lines(out))
    assert 2 <= n_before < N_LONG
    p = run_cli("render", "--out", out, "--count", N_LONG, "--workers", 1, "--resume", *TINY)
    assert f"{N_LONG - n_before} frame(s) written, {n_before} already present" in p.stdout
    _same_as_ref(out, ref, N_LONG)
    run_cli("verify", out)


def test_errors_are_one_line_and_destroy_nothing(ref, tmp_path):
    before = digest(ref)
    # another dataset in the folder (different seed), with and without --resume
    for extra in ([], ["--resume"]):
        p = run_cli("render", "--out", ref, "--count", 6, "--seed", 5, *TINY, *extra, check=False)
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and "holds another dataset" in p.stderr
    p = run_cli("render", "--out", ref, "--count", 6, *TINY, check=False)
    assert p.returncode == 2 and "--resume" in p.stderr
    assert digest(ref) == before
    # bad config
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("lights:\n  count: [3, 1]\n")
    p = run_cli("render", "--out", tmp_path / "x", "--config", cfg, *TINY, check=False)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "bad.yaml" in p.stderr and "count" in p.stderr
    assert not (tmp_path / "x").exists()
    # unreadable / empty background folder
    p = run_cli("render", "--out", tmp_path / "y", "--backgrounds", tmp_path / "nope", *TINY, check=False)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "background folder not found" in p.stderr
    assert not (tmp_path / "y").exists()
    # a non-empty folder that is no dataset
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("keep me")
    p = run_cli("render", "--out", junk, *TINY, check=False)
    assert p.returncode == 2 and "not empty" in p.stderr and (junk / "notes.txt").read_text() == "keep me"


def test_ctrl_c_keeps_finished_frames_and_resumes(ref, tmp_path):
    out = tmp_path / "sigint"
    n = N_LONG
    # as from a terminal: a suite run in a background job (`cmd &` in a script) inherits SIGINT
    # ignored, and Python then installs no KeyboardInterrupt handler in the child
    proc = subprocess.Popen([*CLI, "render", "--out", str(out), "--count", str(n), "--workers", "1", *TINY],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    _wait_labels(out, 1, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "--resume" in err
    done = by_id(out)
    assert 1 <= len(done) < n
    ref_lines = by_id(ref)
    assert all(done[i] == ref_lines[i] for i in done if i in ref_lines)  # what was finished is intact
    run_cli("render", "--out", out, "--count", n, "--workers", 1, "--resume", *TINY)
    _same_as_ref(out, ref, n)
