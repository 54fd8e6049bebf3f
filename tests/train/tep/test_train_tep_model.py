"""The TEP detector end to end on tiny frames: overfit through the CLI, decode, evaluate,
export to ONNX (equal to torch, loadable without torch), the runtime detector and error lines."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from train_fixtures import make_tep_dataset  # noqa: E402
from typer.testing import CliRunner

from colibri_core.dataset import Dataset
from colibri_infer.decode import DecoderSettings
from colibri_infer.tep_detector import DetectorError, TepDetector, preprocess
from colibri_train.cli import app
from colibri_train.engine import read_metrics

SMALL = ["--encoder", "resnet18", "--set", "model.decoder_channels=[64,32,16,16,16]"]


def _cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def trained(module_tmp):
    """6 tiny frames (96x64, sub-pixel TEPs), overfit for 40 steps with the paper's loss and sigma."""
    root = module_tmp("tep")
    ds = make_tep_dataset(root / "ds", n=6, size=(96, 64), seed=1)
    run = root / "run"
    r = _cli("tep", "--data", ds, "--val", ds, "--out", run, "--steps", 40, "--batch", 6, "--lr", 3e-3,
             "--no-augment", "--val-every", 20, "--set", "train.lr_schedule=constant", *SMALL)
    assert r.exit_code == 0, r.output
    return ds, run


def test_overfit_loss_falls_and_tep_within_a_pixel(trained):
    ds, run = trained
    lines = read_metrics(run)
    losses = [m["loss"] for m in lines if m["kind"] == "train"]
    assert losses[-1] < 0.5 * losses[0]
    det = TepDetector.from_checkpoint(run / "best.pt")
    d = Dataset(ds)
    errs = []
    for lab in d.labels:
        res = det(d.image(lab))
        assert res.found and res.heatmap.shape == (64, 96) and 0.25 < res.confidence <= 1.0
        errs.append(np.linalg.norm(res.tep_px - np.array(lab.tep_px)))
    assert max(errs) < 2.0, errs
    paper = TepDetector.from_checkpoint(run / "best.pt", decoder="paper")
    p = paper(d.image(d.labels[0])).tep_px
    assert np.allclose(p * 2, np.round(p * 2))                # the paper's decoder is half-pixel quantised


def test_model_pads_any_size_and_crops_back(trained):
    from colibri_train.tep.model import TepNet

    net = TepNet("resnet18", decoder_channels=(16, 16, 16, 16, 16)).eval()
    with torch.no_grad():
        y = net(torch.rand(1, 3, 45, 70))
    assert y.shape == (1, 1, 45, 70)
    assert preprocess(np.zeros((45, 70, 3), np.uint8)).shape == (1, 3, 64, 96)


def test_eval_cli_json_and_plots(trained, tmp_path):
    ds, run = trained
    r = _cli("eval", "tep", "--ckpt", run / "best.pt", "--data", ds, "--json", tmp_path / "e.json",
             "--plots", tmp_path / "plots", "--decoders", "subpixel,centroid,paper", "--temporal")
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "e.json").read_text())
    assert res["decoders"]["subpixel+temporal7"]["n_labelled"] == 6     # (these frames are no sequence)
    for name in ("subpixel", "centroid", "paper"):
        m = res["decoders"][name]
        assert m["n_labelled"] == 6 and m["pck_5px"] == 1.0 and m["failure_rate"] == 0.0
    assert res["decoders"]["subpixel"]["mean_px"] < 2.0
    assert len(res["frames"]) == 6
    for f in ("tep_offsets_subpixel.png", "tep_error_hist_paper.png"):
        assert (tmp_path / "plots" / f).stat().st_size > 1000
    assert "PCK@2" in r.output


def test_onnx_export_matches_torch_and_runs_without_torch(trained, tmp_path):
    ds, run = trained
    out = tmp_path / "export"
    r = _cli("export", "--tep", run / "best.pt", "--out", out)
    assert r.exit_code == 0, r.output
    meta = json.loads((out / "models.json").read_text())
    sec = meta["tep"]
    assert sec["input_size_policy"]["multiple"] == 32 and sec["input_size_policy"]["expected_image_size"] == [96, 64]
    assert sec["normalization"]["inside_model"] and sec["decoder"]["decoder"] == "subpixel"
    d = Dataset(ds)
    img = d.image(d.labels[2])
    onnx_det = TepDetector.from_export(out, backend="onnx")
    torch_det = TepDetector.from_export(out, backend="torch")
    a, b = onnx_det(img), torch_det(img)
    assert np.abs(a.heatmap - b.heatmap).max() < 1e-4
    assert np.linalg.norm(a.tep_px - b.tep_px) < 1e-3
    # the runtime path needs neither torch nor the training code
    np.save(tmp_path / "img.npy", img)
    code = (f"import sys, numpy as np; from colibri_infer.tep_detector import TepDetector;"
            f"d = TepDetector.from_export({str(out)!r}); r = d(np.load({str(tmp_path / 'img.npy')!r}));"
            f"assert 'torch' not in sys.modules and 'colibri_train.engine' not in sys.modules;"
            f"print(r.found, r.tep_px[0], r.tep_px[1])")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    found, u, v = done.stdout.split()
    assert found == "True" and np.allclose([float(u), float(v)], a.tep_px, atol=1e-3)
    # keeps other sections of models.json, with their (verified) files
    import hashlib

    (out / "pose.onnx").write_bytes(b"stand-in pose model")
    meta["pose"] = {"file": "pose.onnx", "sha256": hashlib.sha256(b"stand-in pose model").hexdigest()}
    (out / "models.json").write_text(json.dumps(meta))
    assert _cli("export", "--tep", run / "best.pt", "--out", out).exit_code == 0
    assert json.loads((out / "models.json").read_text())["pose"]["sha256"] == meta["pose"]["sha256"]
    assert (out / "pose.onnx").read_bytes() == b"stand-in pose model"


def test_detector_rejects_wrong_image_size_and_type(trained):
    _, run = trained
    det = TepDetector.from_checkpoint(run / "last.pt")
    with pytest.raises(DetectorError, match="image is 80x64, the detector was trained for 96x64"):
        det(np.zeros((64, 80, 3), np.uint8))
    with pytest.raises(DetectorError, match="RGB uint8"):
        det(np.zeros((64, 96), np.float32))


def test_cli_error_lines(trained, tmp_path):
    ds, run = trained
    # an existing run without --resume is refused, nothing overwritten
    before = (run / "last.pt").stat().st_mtime_ns
    r = _cli("tep", "--data", ds, "--out", run, "--steps", 1, *SMALL)
    assert r.exit_code == 2 and "already holds a training run" in r.output
    assert (run / "last.pt").stat().st_mtime_ns == before
    # a dataset without labels
    empty = make_tep_dataset(tmp_path / "empty", n=0, size=(96, 64))
    r = _cli("tep", "--data", empty, "--out", tmp_path / "r2", "--steps", 1, *SMALL)
    assert r.exit_code == 2 and "no frames with TEP labels" in r.output
    # a checkpoint of another task / a corrupt one
    from colibri_train.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "pose.pt", task_name="pose", model=torch.nn.Linear(1, 1), step=0, epoch=0,
                    config={}, metrics={})
    r = _cli("eval", "tep", "--ckpt", tmp_path / "pose.pt", "--data", ds)
    assert r.exit_code == 2 and "is a 'pose' checkpoint, expected a 'tep' one" in r.output
    (tmp_path / "junk.pt").write_bytes(b"nope")
    r = _cli("export", "--tep", tmp_path / "junk.pt", "--out", tmp_path / "x")
    assert r.exit_code == 2 and "not a readable checkpoint" in r.output
    # --init from a checkpoint of another model (resnet34 default vs the resnet18 run)
    r = _cli("tep", "--data", ds, "--out", tmp_path / "r3", "--steps", 1, "--init", run / "last.pt",
             "--set", "model.decoder_channels=[16,16,16,16,16]", "--encoder", "resnet18")
    assert r.exit_code == 2 and "checkpoint is of another model" in r.output
    # images of the wrong size for their dataset
    bad = make_tep_dataset(tmp_path / "bad", n=2, size=(96, 64))
    from colibri_core.dataset import write_png

    write_png(bad / "images" / "000000.png", np.zeros((60, 90, 3), np.uint8))
    r = _cli("eval", "tep", "--ckpt", run / "last.pt", "--data", bad)
    assert r.exit_code == 2 and "image is 90x60, expected 96x64" in r.output
    for res in (r,):
        assert res.output.strip().count("\n") == 0 or "Traceback" not in res.output


class _FakeBackend:
    """A stand-in network: a Gaussian at the brightest pixel of the (padded) input, so the
    coarse-to-fine geometry can be checked exactly without training."""

    def __init__(self):
        self.calls = []

    def __call__(self, x):
        from colibri_core.heatmap import gaussian_heatmap

        _, _, h, w = x.shape
        self.calls.append((w, h))
        g = x[0].mean(axis=0)
        wts = np.clip(g - 0.5, 0, None)            # the bright disk, wherever it is (sub-pixel centroid)
        if wts.sum() == 0:
            return np.zeros((1, 1, h, w), np.float32)
        vv, uu = np.mgrid[0:h, 0:w]
        c = (np.sum(wts * uu) / wts.sum(), np.sum(wts * vv) / wts.sum())
        return gaussian_heatmap(w, h, c, sigma=1.0, radius=15)[None, None]


def test_coarse_to_fine_geometry_on_a_1280x720_frame():
    import cv2

    img = np.full((720, 1280, 3), 40, np.uint8)
    tep = np.array([903.3, 211.6])
    cv2.circle(img, (int(round(tep[0] * 16)), int(round(tep[1] * 16))), 3 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4)
    naive = TepDetector(_FakeBackend(), expected_size=(1280, 720))(img)
    be = _FakeBackend()
    c2f = TepDetector(be, expected_size=(1280, 720), coarse_to_fine=True, coarse_scale=0.25, crop_size=(256, 256))(img)
    assert be.calls == [(320, 192), (256, 256)]               # coarse pass (180 padded to 192), then one crop
    assert np.linalg.norm(c2f.coarse_tep_px - tep) < 4.0
    assert np.linalg.norm(c2f.tep_px - naive.tep_px) < 0.05
    assert np.linalg.norm(c2f.tep_px - tep) < 0.3
    assert c2f.heatmap.shape == (720, 1280) and c2f.heatmap.max() > 0.5
    # near the border the crop is clamped inside the frame
    img2 = np.full((720, 1280, 3), 40, np.uint8)
    cv2.circle(img2, (5 * 16, 700 * 16), 3 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4)
    r2 = TepDetector(_FakeBackend(), coarse_to_fine=True)(img2)
    assert r2.found and np.linalg.norm(r2.tep_px - (5, 700)) < 0.5
    # nothing in view: not found, no crop pass
    be3 = _FakeBackend()
    r3 = TepDetector(be3, coarse_to_fine=True)(img2 * 0)
    assert not r3.found and r3.tep_px is None and len(be3.calls) == 1


def test_eval_cli_coarse_to_fine_with_a_crop_size(trained, tmp_path):
    ds, run = trained
    r = _cli("eval", "tep", "--ckpt", run / "best.pt", "--data", ds, "--json", tmp_path / "c.json",
             "--decoders", "subpixel", "--coarse-to-fine", "--crop-size", "48x48")
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "c.json").read_text())
    assert res["coarse_to_fine"] and res["crop_size"] == [48, 48] and 0 < res["coarse_scale"] <= 1
    assert res["decoders"]["subpixel"]["n_labelled"] == 6
    bad = _cli("eval", "tep", "--ckpt", run / "best.pt", "--data", ds, "--coarse-to-fine", "--crop-size", "4x4")
    assert bad.exit_code == 2 and "--crop-size" in bad.output


def test_coarse_fallback_runs_the_whole_frame_when_the_coarse_pass_misses():
    import cv2

    img = np.full((720, 1280, 3), 40, np.uint8)
    cv2.circle(img, (400, 300), 2, (255, 255, 255), -1)     # vanishes when shrunk 4x
    be = _FakeBackend()
    plain = TepDetector(be, coarse_to_fine=True, coarse_scale=0.25)(img)
    assert not plain.found and len(be.calls) == 1
    be2 = _FakeBackend()
    fb = TepDetector(be2, coarse_to_fine=True, coarse_scale=0.25, coarse_fallback=True)(img)
    assert fb.found and np.linalg.norm(fb.tep_px - (400, 300)) < 0.5
    assert be2.calls == [(320, 192), (1280, 736)] and "fallback" in fb.timings_s
    # a frame the coarse pass handles never pays for the fallback
    cv2.circle(img, (900, 200), 48, (255, 255, 255), -1)
    be3 = _FakeBackend()
    TepDetector(be3, coarse_to_fine=True, coarse_scale=0.25, coarse_fallback=True)(img)
    assert len(be3.calls) == 2 and be3.calls[1] == (256, 256)


class _BlindInWindows(_FakeBackend):
    """Sees the disk in the shrunk and in the whole frame, nothing in a fine window (as when the
    coarse pass peaked on a distractor)."""

    def __call__(self, x):
        out = super().__call__(x)
        return out * 0 if x.shape[-2:] == (256, 256) else out


def test_coarse_fallback_also_runs_when_the_fine_window_finds_nothing():
    import cv2

    img = np.full((720, 1280, 3), 40, np.uint8)
    cv2.circle(img, (900, 200), 48, (255, 255, 255), -1)
    plain = TepDetector(_BlindInWindows(), coarse_to_fine=True, coarse_scale=0.25)(img)
    assert not plain.found
    be = _BlindInWindows()
    fb = TepDetector(be, coarse_to_fine=True, coarse_scale=0.25, coarse_fallback=True)(img)
    assert fb.found and np.linalg.norm(fb.tep_px - (900, 200)) < 0.5
    assert be.calls == [(320, 192), (256, 256), (1280, 736)] and {"fine", "fallback"} <= set(fb.timings_s)


class _FaintWhenShrunk(_FakeBackend):
    """Peaks at 0.38 on the shrunk frame and at 0.48 on a full-resolution window (trial 28 of the
    render runs: a defocused trocar the coarse pass sees too faintly for the fine pass's 0.45)."""

    def __call__(self, x):
        out = super().__call__(x)
        return out * (0.38 if x.shape[-2:] == (192, 320) else 0.48)


def test_a_lower_coarse_threshold_lets_the_fine_pass_decide():
    import cv2

    img = np.full((720, 1280, 3), 40, np.uint8)
    cv2.circle(img, (900, 200), 48, (255, 255, 255), -1)
    settings = DecoderSettings(min_peak=0.45)
    be = _FaintWhenShrunk()
    plain = TepDetector(be, settings, coarse_to_fine=True, coarse_scale=0.25)(img)
    assert not plain.found and be.calls == [(320, 192)]          # the coarse peak 0.38 < 0.45: no window
    be2 = _FaintWhenShrunk()
    low = TepDetector(be2, settings, coarse_to_fine=True, coarse_scale=0.25, coarse_min_peak=0.3)(img)
    assert low.found and np.linalg.norm(low.tep_px - (900, 200)) < 0.5
    assert low.confidence == pytest.approx(0.48, abs=0.01)
    assert be2.calls == [(320, 192), (256, 256)]
    # the fine pass keeps its own threshold: a window below it is still "not found"
    class _FaintEverywhere(_FakeBackend):
        def __call__(self, x):
            return super().__call__(x) * 0.38

    none = TepDetector(_FaintEverywhere(), settings, coarse_to_fine=True, coarse_min_peak=0.3)(img)
    assert not none.found


class _Distracted(_FakeBackend):
    """On the shrunk frame a strong distractor (0.9 at coarse (100, 50)) and the trocar fainter
    (0.4 at (225, 50)); full-resolution windows see the bright disk only (the distractor's is empty)."""

    def __call__(self, x):
        from colibri_core.heatmap import gaussian_heatmap

        _, _, h, w = x.shape
        if (w, h) != (320, 192):
            return super().__call__(x)
        self.calls.append((w, h))
        hm = 0.9 * gaussian_heatmap(w, h, (100, 50), sigma=1.0, radius=15)
        return (hm + 0.4 * gaussian_heatmap(w, h, (225, 50), sigma=1.0, radius=15))[None, None]


@pytest.mark.parametrize("peaks, min_peak, found", [(1, 0.3, False), (3, 0.3, True), (3, 0.5, False)])
def test_the_windows_at_the_next_coarse_peaks_find_the_trocar_beside_a_distractor(peaks, min_peak, found):
    import cv2

    img = np.full((720, 1280, 3), 40, np.uint8)
    cv2.circle(img, (900, 200), 30, (255, 255, 255), -1)
    be = _Distracted()
    r = TepDetector(be, DecoderSettings(min_peak=0.45), coarse_to_fine=True, coarse_scale=0.25, crop_size=(128, 128),
                    coarse_min_peak=min_peak, coarse_peaks=peaks)(img)
    assert r.found == found
    if found:   # the distractor's window first, then the trocar's (a peak above the threshold)
        assert np.linalg.norm(r.tep_px - (900, 200)) < 0.5 and be.calls == [(320, 192), (128, 128), (128, 128)]
        assert np.linalg.norm(r.coarse_tep_px - (900, 200)) < 4
    else:       # the top peak's window only: the next peak is not tried, or is under the threshold
        assert be.calls == [(320, 192), (128, 128)]
    with pytest.raises(DetectorError):
        TepDetector(be, coarse_peaks=0)


def test_export_records_the_coarse_fallback_for_the_runtime(trained, tmp_path):
    ds, run = trained
    out = tmp_path / "export_fb"
    r = _cli("export", "--tep", run / "best.pt", "--out", out, "--coarse-to-fine", "--coarse-fallback",
             "--min-peak", "0.45")
    assert r.exit_code == 0, r.output
    tep = json.loads((out / "models.json").read_text())["tep"]
    assert tep["coarse_to_fine"]["fallback"] is True and tep["decoder"]["min_peak"] == 0.45
    det = TepDetector.from_export(out)
    assert det.coarse_to_fine and det.coarse_fallback and det.decoder.min_peak == 0.45
