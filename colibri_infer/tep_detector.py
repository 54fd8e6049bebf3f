"""TEP detector for the docking runtime: RGB frame -> TEP pixel, confidence, heatmap.

Usable without the training code: with the ONNX backend (``from_export``) it imports neither
torch nor the training modules, only numpy, OpenCV, onnxruntime and :mod:`colibri_infer.decode`.

Pre-processing (identical for both backends, and what ``models.json`` describes): uint8 RGB ->
float32 in [0, 1], NCHW, padded at the bottom / right by edge replication to a multiple of 32;
the network normalises (ImageNet mean / std) and applies the sigmoid itself; the heatmap is
cropped back to the frame.

Coarse-to-fine: the frame shrunk by ``coarse_scale`` (area interpolation) gives a coarse TEP
(the network is trained with samples at that scale); a ``crop_size`` window of the full-resolution
frame around it gives the final TEP. The returned heatmap is then the full-resolution one inside
the window and zero elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colibri_core.camera import rescale_px
from colibri_infer.decode import DecoderSettings, decode
from colibri_infer.model_files import (
    MODELS_JSON,
    ModelFilesError,
    model_section,
    read_models_json,
    read_verified,
    verify_file,
)

STRIDE = 32
EXPORT_JSON = MODELS_JSON


class DetectorError(ValueError):
    """Bad input to the detector (wrong image size / type) or a bad model file (one line)."""


@dataclass
class TepResult:
    """``tep_px`` [u, v] (pixel centres at integers) or None when not found."""

    tep_px: np.ndarray | None
    confidence: float
    heatmap: np.ndarray | None
    found: bool
    coarse_tep_px: np.ndarray | None = None
    timings_s: dict[str, float] = field(default_factory=dict)


def preprocess(rgb: np.ndarray, stride: int = STRIDE) -> np.ndarray:
    """uint8 (H, W, 3) -> float32 (1, 3, H', W') in [0, 1], edge-padded to multiples of ``stride``."""
    x = np.asarray(rgb, dtype=np.float32) * (1.0 / 255.0)
    h, w = x.shape[:2]
    pb, pr = (-h) % stride, (-w) % stride
    if pb or pr:
        x = np.pad(x, ((0, pb), (0, pr), (0, 0)), mode="edge")
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def _session_options(ort, threads: int | None = None):
    """ONNX Runtime session options for the docking runtime: ``threads`` intra-op threads and
    **no thread-pool spinning**. The runtime runs two sessions back to back (detector, then pose
    net) on a few cores; with the default spinning, the idle session's threads busy-wait after
    each run and steal the cores from the other one (measured on 2 cores: detector ROI 52 ->
    ~110 ms, pose net 7.5 -> ~25 ms when alternated). Shared with :mod:`colibri_infer.axis_regressor`."""
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = int(threads)
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return opts


class _OnnxBackend:
    name = "onnx"

    def __init__(self, model: Path | bytes, providers: list[str] | None = None, threads: int | None = None,
                 source: str | Path | None = None) -> None:
        """``model``: the ONNX file, or its bytes (as read and verified by ``from_export``)."""
        import onnxruntime as ort

        if source is None:
            source = model if isinstance(model, Path) else "<ONNX bytes>"
        if isinstance(model, Path) and not model.is_file():
            raise DetectorError(f"{model}: ONNX model file not found")
        opts = _session_options(ort, threads)
        try:
            self.session = ort.InferenceSession(model if isinstance(model, bytes) else str(model), sess_options=opts,
                                                providers=providers or ["CPUExecutionProvider"])
        except Exception as exc:
            raise DetectorError(f"{source}: not a loadable ONNX model ({str(exc).splitlines()[0][:120]})") from None
        self.input_name = self.session.get_inputs()[0].name

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self.input_name: x})[0]


class _TorchBackend:
    name = "torch"

    def __init__(self, model, device: str = "cpu") -> None:
        import torch

        self.torch = torch
        self.device = device
        self.model = model.to(device).eval()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        torch = self.torch
        with torch.inference_mode():
            t = torch.from_numpy(x).to(self.device)
            return torch.sigmoid(self.model.forward_padded(t)).float().cpu().numpy()


class TepDetector:
    """``detector(rgb) -> TepResult``; build with :meth:`from_checkpoint` or :meth:`from_export`."""

    def __init__(self, backend, decoder: DecoderSettings | None = None, expected_size: tuple[int, int] | None = None,
                 coarse_to_fine: bool = False, coarse_scale: float = 0.25, crop_size: tuple[int, int] = (256, 256),
                 return_heatmap: bool = True, coarse_fallback: bool = False,
                 coarse_min_peak: float | None = None, coarse_peaks: int = 1) -> None:
        if not 0 < coarse_scale <= 1:
            raise DetectorError(f"coarse_scale must be in (0, 1], got {coarse_scale}")
        self.backend = backend
        self.decoder = decoder or DecoderSettings()
        self.expected_size = None if expected_size is None else (int(expected_size[0]), int(expected_size[1]))
        self.coarse_to_fine = bool(coarse_to_fine)
        self.coarse_scale = float(coarse_scale)
        self.crop_size = (int(crop_size[0]), int(crop_size[1]))
        self.return_heatmap = return_heatmap
        # coarse-to-fine: when the coarse pass finds nothing, run the whole-frame pass at full resolution
        # (a small trocar can vanish in the shrunk frame; costs a naive pass on frames without a trocar)
        self.coarse_fallback = bool(coarse_fallback)
        # coarse-to-fine: the coarse pass's own peak threshold (None: the decoder's). Below the fine
        # pass's, the shrunk frame only proposes the window and the full-resolution pass decides
        self.coarse_min_peak = None if coarse_min_peak is None else float(coarse_min_peak)
        # coarse-to-fine: when the window at the coarse peak finds nothing, the windows at the shrunk
        # frame's next local maxima above that threshold, strongest first, up to this many in all
        if int(coarse_peaks) < 1:
            raise DetectorError(f"coarse_peaks must be >= 1, got {coarse_peaks}")
        self.coarse_peaks = int(coarse_peaks)

    # -- construction
    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", decoder: str | None = "subpixel",
                        coarse_to_fine: bool = False, decoder_settings: DecoderSettings | None = None,
                        **kwargs) -> TepDetector:
        """From a training checkpoint (needs torch and the training code)."""
        from colibri_train.checkpoint import load_checkpoint, load_model_weights
        from colibri_train.tep.model import build_tep_model

        ckpt = load_checkpoint(path, expected_task="tep")
        cfg = ckpt["config"]
        try:
            model = build_tep_model(cfg)
        except ValueError as exc:
            raise DetectorError(f"{path}: {exc}") from None
        load_model_weights(model, ckpt["model"], path)
        settings = decoder_settings or DecoderSettings.from_dict(cfg.get("decoder"))
        if decoder is not None:
            settings = DecoderSettings.from_dict({**settings.to_dict(), "decoder": decoder})
        size = cfg.get("image_size")
        kwargs.setdefault("coarse_scale", _coarse_scale_from_cfg(cfg))
        return cls(_TorchBackend(model, device), settings, tuple(size) if size else None, coarse_to_fine, **kwargs)

    @classmethod
    def from_export(cls, export_dir: str | Path, backend: str = "onnx", decoder: str | None = None,
                    coarse_to_fine: bool | None = None, device: str = "cpu", providers: list[str] | None = None,
                    threads: int | None = None, **kwargs) -> TepDetector:
        """From ``colibri-train export`` output (``models.json`` + ``tep.onnx``); the file's sha256
        is checked against ``models.json`` and a mismatch refused (one line). ``backend="torch"``
        loads the source checkpoint named in the JSON instead (for comparison; its sha256 checked
        where recorded)."""
        export_dir = Path(export_dir)
        if backend not in ("onnx", "torch"):
            raise DetectorError(f"backend '{backend}': expected 'onnx' or 'torch'")
        try:
            meta = read_models_json(export_dir)
            sec = model_section(meta, "tep", export_dir / EXPORT_JSON)
            if backend == "onnx":
                model = read_verified(export_dir, sec["file"], meta)
            elif sec.get("source_checkpoint_sha256"):
                verify_file(sec.get("source_checkpoint", ""), sec["source_checkpoint_sha256"])
        except ModelFilesError as exc:
            raise DetectorError(str(exc)) from None
        if backend == "torch":
            if not sec.get("source_checkpoint"):
                raise DetectorError(f"{export_dir / EXPORT_JSON}: names no source checkpoint (use backend='onnx')")
            settings, _, use_c2f = _section_settings(sec, decoder, coarse_to_fine, kwargs)
            return cls.from_checkpoint(sec["source_checkpoint"], device=device, decoder=None,
                                       decoder_settings=settings, coarse_to_fine=use_c2f, **kwargs)
        be = _OnnxBackend(model, providers, threads, source=export_dir / sec["file"])
        return cls.from_section(sec, be, decoder=decoder, coarse_to_fine=coarse_to_fine, **kwargs)

    @classmethod
    def from_section(cls, section: dict, backend, decoder: str | None = None, coarse_to_fine: bool | None = None,
                     **kwargs) -> TepDetector:
        """A detector on ``backend`` (e.g. an ONNX session) with the settings of a ``models.json``
        ``tep`` section: decoder, expected frame size, coarse-to-fine parameters."""
        settings, size, use_c2f = _section_settings(section, decoder, coarse_to_fine, kwargs)
        return cls(backend, settings, size, use_c2f, **kwargs)

    # -- inference
    def _check(self, rgb: np.ndarray) -> np.ndarray:
        img = np.asarray(rgb)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise DetectorError(f"expected an RGB uint8 image (H, W, 3), got {img.dtype} {img.shape}")
        if self.expected_size is not None and (img.shape[1], img.shape[0]) != self.expected_size:
            raise DetectorError(f"image is {img.shape[1]}x{img.shape[0]}, the detector was trained for "
                                f"{self.expected_size[0]}x{self.expected_size[1]} frames (the camera size)")
        return img

    def heatmap(self, rgb: np.ndarray) -> np.ndarray:
        """Full-resolution probability map (H, W) of one frame (no size check)."""
        h, w = rgb.shape[:2]
        return self.backend(preprocess(rgb))[0, 0, :h, :w]

    def __call__(self, rgb: np.ndarray) -> TepResult:
        import time

        img = self._check(rgb)
        h, w = img.shape[:2]
        t0 = time.perf_counter()
        if not self.coarse_to_fine:
            hm = self.heatmap(img)
            tep, conf = decode(hm, self.decoder)
            return TepResult(tep, conf, hm if self.return_heatmap else None, tep is not None,
                             timings_s={"total": time.perf_counter() - t0})
        import cv2

        ws, hs = max(1, round(w * self.coarse_scale)), max(1, round(h * self.coarse_scale))
        small = cv2.resize(img, (ws, hs), interpolation=cv2.INTER_AREA)
        hm_c = self.heatmap(small)
        coarse = {**self.decoder.to_dict(), "decoder": "subpixel"}
        if self.coarse_min_peak is not None:
            coarse["min_peak"] = self.coarse_min_peak
        tep_c, conf_c = decode(hm_c, DecoderSettings.from_dict(coarse))
        t1 = time.perf_counter()
        if tep_c is None and self.coarse_fallback:
            return self._whole_frame(img, t0, {"coarse": t1 - t0})
        if tep_c is None:
            full = np.zeros((h, w), np.float32) if self.return_heatmap else None
            return TepResult(None, conf_c, full, False, None, {"coarse": t1 - t0, "total": t1 - t0})
        tep_c = rescale_px(tep_c, (w / ws, h / hs))
        tep, conf, full = self._window(img, tep_c, self.crop_size)
        for centre in self._next_peaks(hm_c, tep_c, coarse["min_peak"], (w / ws, h / hs)) if tep is None else ():
            tep, conf, full = self._window(img, centre, self.crop_size)
            if tep is not None:
                tep_c = centre
                break
        t2 = time.perf_counter()
        if tep is None and self.coarse_fallback:  # the coarse peak was not the TEP: the whole frame
            return self._whole_frame(img, t0, {"coarse": t1 - t0, "fine": t2 - t1})
        return TepResult(tep, conf, full, tep is not None, tep_c, {"coarse": t1 - t0, "fine": t2 - t1,
                                                                   "total": t2 - t0})

    def _next_peaks(self, hm_c: np.ndarray, first_px: np.ndarray, min_peak: float, scale: tuple[float, float]):
        """Frame pixels of the coarse heatmap's local maxima (over 11 coarse pixels) above
        ``min_peak``, strongest first, after the one at ``first_px`` (tried already): at most
        ``coarse_peaks - 1`` of them."""
        if self.coarse_peaks <= 1:
            return []
        centres = [rescale_px(np.array([x, y], float), scale) for x, y, _ in coarse_maxima(hm_c, min_peak)]
        near = 5.0 * max(scale)   # the first peak's own maximum (sub-pixel there)
        found = [c for c in centres if np.linalg.norm(c - first_px) > near]
        return found[: self.coarse_peaks - 1]

    def _whole_frame(self, img: np.ndarray, t0: float, timings: dict) -> TepResult:
        """The coarse-to-fine fallback: the network on the whole full-resolution frame (seconds on
        a CPU at 1280x720; only when the coarse pass or its window found nothing)."""
        import time

        t1 = time.perf_counter()
        hm = self.heatmap(img)
        tep, conf = decode(hm, self.decoder)
        t2 = time.perf_counter()
        return TepResult(tep, conf, hm if self.return_heatmap else None, tep is not None, None,
                         {**timings, "fallback": t2 - t1, "total": t2 - t0})

    def _window(self, img: np.ndarray, centre_px: np.ndarray, size: tuple[int, int]):
        """Detect in a full-resolution ``size`` window around ``centre_px`` (clamped into the
        frame): ``(tep_px in frame pixels | None, confidence, frame-sized heatmap | None)``."""
        h, w = img.shape[:2]
        cw, ch = min(int(size[0]), w), min(int(size[1]), h)
        x0 = int(np.clip(round(float(centre_px[0]) - cw / 2), 0, w - cw))
        y0 = int(np.clip(round(float(centre_px[1]) - ch / 2), 0, h - ch))
        hm_f = self.heatmap(img[y0:y0 + ch, x0:x0 + cw])
        tep, conf = decode(hm_f, self.decoder)
        if tep is not None:
            tep = tep + np.array([x0, y0], dtype=np.float64)
        full = None
        if self.return_heatmap:
            full = np.zeros((h, w), np.float32)
            full[y0:y0 + ch, x0:x0 + cw] = hm_f
        return tep, conf, full

    def detect_roi(self, rgb: np.ndarray, centre_px, size: tuple[int, int] | int = (256, 256)) -> TepResult:
        """Tracking: run the network only on a full-resolution ``size`` (W, H) window around
        ``centre_px`` (e.g. the last filtered TEP); the result is in full-frame pixels (the
        heatmap, if returned, is zero outside the window). Same size check as ``__call__``."""
        import time

        img = self._check(rgb)
        if np.isscalar(size):
            size = (int(size), int(size))
        t0 = time.perf_counter()
        tep, conf, full = self._window(img, np.asarray(centre_px, float).reshape(2), size)
        return TepResult(tep, conf, full, tep is not None, None, {"roi": time.perf_counter() - t0,
                                                                  "total": time.perf_counter() - t0})


def coarse_maxima(heatmap: np.ndarray, min_peak: float, size: int = 11) -> list[tuple[int, int, float]]:
    """The local maxima (x, y, value) of a heatmap over ``size`` pixels at or above ``min_peak``,
    strongest first (the coarse pass's candidate windows)."""
    import cv2

    hm = np.asarray(heatmap, np.float32)
    is_max = (hm >= cv2.dilate(hm, np.ones((size, size), np.uint8))) & (hm >= min_peak)
    ys, xs = np.nonzero(is_max)
    order = np.argsort(-hm[ys, xs], kind="stable")
    return [(int(xs[j]), int(ys[j]), float(hm[ys[j], xs[j]])) for j in order]


def _section_settings(sec: dict, decoder: str | None, coarse_to_fine: bool | None, kwargs: dict):
    """``(decoder settings, expected (W, H) | None, coarse-to-fine on?)`` of a ``tep`` section; fills
    the coarse-to-fine defaults into ``kwargs``. A malformed section is one :class:`DetectorError` line."""
    try:
        settings = DecoderSettings.from_dict(sec.get("decoder"))
        if decoder is not None:
            settings = DecoderSettings.from_dict({**settings.to_dict(), "decoder": decoder})
        size = (sec.get("input_size_policy") or {}).get("expected_image_size")
        c2f = sec.get("coarse_to_fine") or {}
        kwargs.setdefault("coarse_scale", float(c2f.get("coarse_scale", 0.25)))
        kwargs.setdefault("crop_size", tuple(int(x) for x in c2f.get("crop_size", (256, 256))))
        kwargs.setdefault("coarse_fallback", bool(c2f.get("fallback", False)))
        use_c2f = bool(c2f.get("enabled", False)) if coarse_to_fine is None else coarse_to_fine
        return settings, (int(size[0]), int(size[1])) if size else None, use_c2f
    except (TypeError, ValueError, AttributeError, IndexError) as exc:
        raise DetectorError(f"models.json 'tep' section: {str(exc).splitlines()[0][:120]}") from None


def _coarse_scale_from_cfg(cfg: dict) -> float:
    aug = cfg.get("augment") or {}
    return float(aug.get("coarse_scale", 0.25))
