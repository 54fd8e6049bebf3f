"""Inference API of the axis regressor for the docking runtime.

``AxisRegressor.from_export(dir, backend="onnx")`` needs numpy, OpenCV and onnxruntime only
(torch is imported by the torch backend and :meth:`AxisRegressor.from_checkpoint` alone).

Per call: crop around the given TEP (the detector's at run time), resample to the network
input, run the network on the crop **and its horizontal mirror** (one batch of two), rotate the
first output back from the allocentric frame when the model was trained so. The mirrored pass
only scores the estimate (its axis, un-mirrored by ``x -> -x`` in the network's output frame, is
not averaged in: a model that has not seen mirrored crops would be pulled off by it).

Confidence: ``exp(-d / 10 deg)`` where ``d`` is the angle between the two axes (the crop's and the
mirrored crop's). A well-seen trocar gives the same axis both ways (confidence near 1); a crop
without a trocar, a wrong TEP or an ambiguous view gives disagreeing axes (0.37 at 10 deg of
disagreement, 0.22 at 15 deg). On the synthetic validation set the disagreement grows with the
error (see docs/training_pose.md); it is a relative score, not a calibrated probability. With
``flip_check=False`` one pass is run and ``confidence`` is 1.0 (not measured).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.rotations import angle_between_axes, matrix_from_rot6d, rotation_from_axis
from colibri_infer.crops import crop_to_input, extract_crop, view_rotation
from colibri_infer.model_files import (
    MODELS_JSON,
    ModelFilesError,
    check_file_name,
    read_models_json,
    read_verified,
    sha256_bytes,
    verify_file,
)

CONFIDENCE_SCALE_RAD = np.deg2rad(10.0)
POSE_JSON = "pose.json"
INT8_KEY = "pose_int8"            # models.json's section of the int8 runtime file (colibri-train quantize)
PRECISIONS = ("auto", "int8", "fp")


class PoseModelError(ValueError):
    """An export folder / checkpoint that cannot be loaded as an axis regressor."""


@dataclass
class AxisResult:
    """``axis_cam``: unit trocar +Z in the camera frame. ``R_cam_trocar``: the canonical (roll-free,
    :func:`colibri_core.rotations.rotation_from_axis`) rotation with that axis; the roll is not
    observable. ``confidence`` in (0, 1], see the module docstring. ``flip_disagreement_rad``:
    the angle behind the confidence (None without the flip check)."""

    axis_cam: np.ndarray
    R_cam_trocar: np.ndarray
    confidence: float
    flip_disagreement_rad: float | None = None
    crop_size_px: float = 0.0
    extras: dict = field(default_factory=dict)


@dataclass(frozen=True)
class PoseSpec:
    """What preprocessing and post-processing need (the export JSON's content)."""

    input_size: int
    crop_size_px: float
    reference_width: int | None
    allocentric: bool

    def crop_size_for(self, image_width: int) -> float:
        return self.crop_size_px * (image_width / self.reference_width if self.reference_width else 1.0)

    @classmethod
    def from_config(cls, cfg: dict) -> PoseSpec:
        """From a pose checkpoint's task config (``target.rotation``; before 2026-12-17 ``target``)."""
        crop = cfg.get("crop") or {}
        target = cfg.get("target") or "plain"
        rotation = target.get("rotation", "plain") if isinstance(target, dict) else target
        return cls(int(crop.get("input_size", 128)), float(crop.get("size_px", 256.0)), crop.get("reference_width"),
                   rotation == "allocentric")

    @classmethod
    def from_json(cls, section: dict) -> PoseSpec:
        crop = section["crop"]
        return cls(int(crop["input_size"]), float(crop["size_px"]), crop.get("reference_width"),
                   bool(section["allocentric"]))


class AxisRegressor:
    """``regressor(rgb, tep_px, camera) -> AxisResult``. Build with :meth:`from_checkpoint` or
    :meth:`from_export`; ``infer`` maps a float32 (B, 3, N, N) batch in [0, 1] to (B, 6)."""

    def __init__(self, infer: Callable[[np.ndarray], np.ndarray], spec: PoseSpec, flip_check: bool = True,
                 backend: str = "") -> None:
        self.infer = infer
        self.spec = spec
        self.flip_check = bool(flip_check)
        self.backend = backend
        self.model_file = ""   # the export's file it runs (from_export), e.g. pose_int8.onnx

    # -- construction
    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", flip_check: bool = True) -> AxisRegressor:
        """From a ``colibri-train pose`` checkpoint (``best.pt`` / ``last.pt``); uses torch."""
        import torch

        from colibri_train.checkpoint import load_checkpoint, load_model_weights
        from colibri_train.pose.model import AxisNet

        ckpt = load_checkpoint(path, expected_task="pose")
        cfg = ckpt["config"]
        m = cfg.get("model") or {}
        model = AxisNet(hidden=int(m.get("hidden", 256)), dropout=float(m.get("dropout", 0.0)))
        load_model_weights(model, ckpt["model"], path)
        model.eval().to(device)

        def infer(x: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                return model(torch.from_numpy(x).to(device)).float().cpu().numpy()

        reg = cls(infer, PoseSpec.from_config(cfg), flip_check, backend=f"torch:{device}")
        reg.model = model
        return reg

    @classmethod
    def from_export(cls, export_dir: str | Path, backend: str = "onnx", flip_check: bool = True,
                    threads: int | None = None, precision: str = "auto") -> AxisRegressor:
        """From an export folder: ``models.json``'s ``pose`` section (the combined export) or
        ``pose.json`` (:func:`colibri_train.pose.export.export_pose`), with ``pose.onnx``, whose
        sha256 is checked against the JSON (a mismatch is refused, one line). ``backend``: ``onnx``
        (onnxruntime, no torch) or ``torch`` (the checkpoint the export came from, re-loaded with
        torch; its sha256 checked where recorded). ``precision`` (onnx): ``auto`` runs the int8
        file ``colibri-train quantize`` added (``pose_int8``) where it was made from this
        ``pose.onnx``, else the reference; ``int8`` requires it; ``fp`` the reference."""
        d = Path(export_dir)
        if backend not in ("onnx", "torch"):
            raise PoseModelError(f"backend '{backend}': expected 'onnx' or 'torch'")
        if precision not in PRECISIONS:
            raise PoseModelError(f"precision '{precision}': expected one of {', '.join(PRECISIONS)}")
        meta, section, source = _read_pose_meta(d)
        spec = _spec(section, source)
        if backend == "torch":
            ckpt = section.get("checkpoint")
            if not ckpt or not Path(ckpt).is_file():
                raise PoseModelError(f"{d}: the torch backend needs the checkpoint the export names "
                                     f"({ckpt!r}), which is not there; use backend='onnx'")
            if section.get("source_checkpoint_sha256"):
                try:
                    verify_file(ckpt, section["source_checkpoint_sha256"])
                except ModelFilesError as exc:
                    raise PoseModelError(str(exc)) from None
            reg = cls.from_checkpoint(ckpt, flip_check=flip_check)
            reg.spec = spec
            return reg
        try:
            name = check_file_name(section.get("file", "pose.onnx"), f"{source}: 'file'")
            model = read_verified(d, name, meta, source)
            int8 = _int8_section(meta, name, sha256_bytes(model), precision, source)
            if int8 is not None:
                name = check_file_name(int8["file"], f"{source}: 'pose_int8' 'file'")
                model = read_verified(d, name, meta, source)
        except ModelFilesError as exc:
            raise PoseModelError(str(exc)) from None
        reg = cls.from_onnx(model, spec, flip_check, threads, source=d / name)
        reg.model_file = name
        return reg

    @classmethod
    def from_onnx(cls, model: bytes | Path, spec: PoseSpec, flip_check: bool = True, threads: int | None = None,
                  source: str | Path | None = None) -> AxisRegressor:
        """An ONNX Runtime regressor on ``model`` (a file or its bytes) with ``spec``."""
        import onnxruntime as ort

        from colibri_infer.tep_detector import _session_options

        opts = _session_options(ort, threads)  # no spinning: shares the cores with the detector
        source = source or (model if isinstance(model, Path) else "<ONNX bytes>")
        try:
            sess = ort.InferenceSession(model if isinstance(model, bytes) else str(model), opts,
                                        providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise PoseModelError(f"{source}: not a loadable ONNX model ({str(exc).splitlines()[0][:120]})") from None
        in_name = sess.get_inputs()[0].name
        out_name = sess.get_outputs()[0].name

        def infer(x: np.ndarray) -> np.ndarray:
            return sess.run([out_name], {in_name: np.ascontiguousarray(x, dtype=np.float32)})[0]

        return cls(infer, spec, flip_check, backend="onnx")

    # -- inference
    def prepare(self, rgb: np.ndarray, tep_px: np.ndarray, camera: CameraModel) -> tuple[np.ndarray, float]:
        """The network input (1 or 2, 3, N, N) for a frame and a TEP, and the crop size used."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"expected an RGB frame (H, W, 3), got shape {rgb.shape}")
        if (rgb.shape[1], rgb.shape[0]) != (camera.width, camera.height):
            raise ValueError(f"frame is {rgb.shape[1]}x{rgb.shape[0]} but the camera is {camera.width}x{camera.height}")
        size = self.spec.crop_size_for(camera.width)
        crop = extract_crop(rgb, np.asarray(tep_px, float).reshape(2), size, self.spec.input_size)
        x = crop_to_input(crop)[None]
        if self.flip_check:
            x = np.concatenate([x, x[..., ::-1]], axis=0)
        return np.ascontiguousarray(x), size

    def postprocess(self, raw: np.ndarray, tep_px: np.ndarray, camera: CameraModel, crop_size: float) -> AxisResult:
        raw = np.asarray(raw, dtype=np.float64).reshape(-1, 6)
        a = matrix_from_rot6d(raw[0])[:, 2]
        disagreement = None
        if self.flip_check and len(raw) > 1:
            b = matrix_from_rot6d(raw[1])[:, 2] * np.array([-1.0, 1.0, 1.0])
            disagreement = float(angle_between_axes(a, b))
        if self.spec.allocentric:
            a = view_rotation(camera, np.asarray(tep_px, float).reshape(2)) @ a
        a = a / np.linalg.norm(a)
        conf = 1.0 if disagreement is None else float(np.exp(-disagreement / CONFIDENCE_SCALE_RAD))
        return AxisResult(axis_cam=a, R_cam_trocar=rotation_from_axis(a), confidence=conf,
                          flip_disagreement_rad=disagreement, crop_size_px=crop_size)

    def __call__(self, rgb: np.ndarray, tep_px: np.ndarray, camera: CameraModel) -> AxisResult:
        x, size = self.prepare(rgb, tep_px, camera)
        return self.postprocess(self.infer(x), tep_px, camera, size)


def read_pose_section(export_dir: str | Path) -> dict:
    """The ``pose`` section of ``models.json`` or, failing that, ``pose.json``."""
    return _read_pose_meta(Path(export_dir))[1]


def _read_pose_meta(d: Path) -> tuple[dict, dict, Path]:
    """``(the JSON holding the hashes, the pose section, its file)``: ``models.json``'s ``pose``
    section, or ``pose.json`` (a lone :func:`colibri_train.pose.export.export_pose`)."""
    if not d.is_dir():
        raise PoseModelError(f"{d}: export folder not found")
    for path, key in ((d / MODELS_JSON, "pose"), (d / POSE_JSON, None)):
        if not path.is_file():
            continue
        try:
            obj = read_models_json(d) if key else _read_json(path)
        except ModelFilesError as exc:
            raise PoseModelError(str(exc)) from None
        section = obj.get(key) if key else obj
        if isinstance(section, dict) and "crop" in section and "allocentric" in section:
            return obj, section, path
    raise PoseModelError(f"{d}: no pose model described ({MODELS_JSON} without a 'pose' section and no {POSE_JSON})")


def _read_json(path: Path) -> dict:
    import json

    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise PoseModelError(f"{path}: not valid JSON ({str(exc).splitlines()[0][:120]})") from None
    if not isinstance(obj, dict):
        raise PoseModelError(f"{path}: expected a JSON object")
    return obj


def _int8_section(meta: dict, reference: str, reference_sha256: str, precision: str, source: Path) -> dict | None:
    """The ``pose_int8`` section to load instead of ``reference`` (None: the reference): made from
    the reference's bytes (its recorded sha256), wanted by ``precision``; ``int8`` without one is
    refused (one line)."""
    sec = meta.get(INT8_KEY) if precision != "fp" else None
    ok = (isinstance(sec, dict) and isinstance(sec.get("file"), str)
          and (sec.get("quantized_from") or {}).get("sha256") == reference_sha256)
    if precision == "int8" and not ok:
        why = "none" if not isinstance(sec, dict) else f"its '{INT8_KEY}' was made from another {reference}"
        raise PoseModelError(f"{source}: precision 'int8' needs an int8 axis regressor ({why}; "
                             "make one with colibri-train quantize)")
    return sec if ok else None


def _spec(section: dict, source: Path) -> PoseSpec:
    try:
        return PoseSpec.from_json(section)
    except (KeyError, TypeError, ValueError) as exc:
        raise PoseModelError(f"{source}: bad 'pose' section ({type(exc).__name__}: {exc})") from None
