"""The dataset layout of CONVENTIONS.md: ``dataset.json``, ``labels.jsonl``, ``images/``,
``heatmaps/``, ``depth/``, ``masks/``. The generator writes it, training reads it, COCO and
marker importers convert into it.

Files are written atomically (temp file + rename); a label line is appended only after all of
its frame's files exist, with a single ``write`` on an ``O_APPEND`` descriptor and an fsync, so
a killed writer leaves at worst one torn last line, which readers skip and :func:`repair_labels`
truncates.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from colibri_core.camera import CameraModel

FORMAT_NAME = "colibridoc-dataset"
FORMAT_VERSION = 1
SUBDIRS = {"image": "images", "heatmap": "heatmaps", "depth": "depth", "mask": "masks"}
EXTS = {"image": ".png", "heatmap": ".exr", "depth": ".exr", "mask": ".png"}


class DatasetError(ValueError):
    """A dataset folder is missing, malformed, or holds another dataset."""


@dataclass
class FrameLabel:
    """One line of ``labels.jsonl``. Pose fields are None for frames without pose labels
    (e.g. hand-labelled TEP-only real frames)."""

    frame_id: int
    files: dict[str, str]
    tep_px: list[float] | None
    tep_visible: bool
    R_cam_trocar: list[list[float]] | None = None
    t_cam_trocar_mm: list[float] | None = None
    axis_cam: list[float] | None = None
    seed: int | None = None
    params: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"), allow_nan=False)

    @classmethod
    def from_dict(cls, d: dict, source: str = "<label>") -> FrameLabel:
        """A parsed label line; one-line :class:`DatasetError` naming the field on a malformed one.

        Types are checked, never coerced (``"tep_visible": "false"`` is an error, not true); a
        non-finite number is kept, so :func:`label_problems` can name the frame and field."""
        if not isinstance(d, dict):
            raise DatasetError(f"{source}: not a JSON object")
        for key in ("frame_id", "files", "tep_visible"):
            if key not in d:
                raise DatasetError(f"{source}: '{key}' is required")
        fid = d["frame_id"]
        if isinstance(fid, bool) or not isinstance(fid, int | float) or not float(fid).is_integer() or fid < 0:
            raise DatasetError(f"{source}: 'frame_id' must be a whole number >= 0, got {fid!r}")
        where = f"{source} (frame {int(fid)})"
        files = d["files"]
        if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
            raise DatasetError(f"{where}: 'files' must map kinds to relative paths (strings)")
        if not isinstance(d["tep_visible"], bool):
            raise DatasetError(f"{where}: 'tep_visible' must be true or false, got {d['tep_visible']!r}")
        seed = d.get("seed")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise DatasetError(f"{where}: 'seed' must be an integer, got {seed!r}")
        params = {} if d.get("params") is None else d["params"]
        if not isinstance(params, dict):
            raise DatasetError(f"{where}: 'params' must be a JSON object")
        return cls(
            frame_id=int(fid), files=dict(files),
            tep_px=_numbers(d.get("tep_px"), (2,), "tep_px", where),
            tep_visible=d["tep_visible"],
            R_cam_trocar=_numbers(d.get("R_cam_trocar"), (3, 3), "R_cam_trocar", where),
            t_cam_trocar_mm=_numbers(d.get("t_cam_trocar_mm"), (3,), "t_cam_trocar_mm", where),
            axis_cam=_numbers(d.get("axis_cam"), (3,), "axis_cam", where),
            seed=seed, params=params,
        )

    @property
    def R(self) -> np.ndarray | None:
        return None if self.R_cam_trocar is None else np.asarray(self.R_cam_trocar, dtype=float)

    @property
    def axis(self) -> np.ndarray | None:
        return None if self.axis_cam is None else np.asarray(self.axis_cam, dtype=float)


def _numbers(value: Any, shape: tuple[int, ...], name: str, where: str) -> Any:
    """``value`` as nested lists of floats of ``shape`` (None stays None); NaN/inf are kept."""
    if value is None:
        return None
    what = {(2,): "[u, v]", (3,): "3 numbers", (3, 3): "3x3 numbers (row-major nested lists)"}[shape]

    def convert(v: Any, dims: tuple[int, ...]):
        if not dims:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise DatasetError(f"{where}: '{name}' must be {what}, got {value!r}"[:300])
            return float(v)
        if not isinstance(v, list) or len(v) != dims[0]:
            raise DatasetError(f"{where}: '{name}' must be {what}, got {value!r}"[:300])
        return [convert(x, dims[1:]) for x in v]

    return convert(value, shape)


def label_problems(label: FrameLabel, camera: CameraModel | None = None) -> list[str]:
    """What is wrong with one label's values, each naming the field: non-finite ``tep_px``,
    ``R_cam_trocar``, ``t_cam_trocar_mm`` or ``axis_cam``, and a visible TEP outside the image
    (``camera`` given). Empty for a sound label."""
    out = []
    for name in ("tep_px", "R_cam_trocar", "t_cam_trocar_mm", "axis_cam"):
        value = getattr(label, name)
        if value is not None and not np.all(np.isfinite(np.asarray(value, dtype=float))):
            out.append(f"'{name}' is not finite ({value})")
    if label.tep_visible and label.tep_px is not None and camera is not None:
        tep = np.asarray(label.tep_px, dtype=float)
        if np.all(np.isfinite(tep)) and not camera.in_image(tep)[0]:
            out.append(f"'tep_px' ({tep[0]:g}, {tep[1]:g}) is outside the {camera.width}x{camera.height} image "
                       "although 'tep_visible' is true")
    return out


def frame_stem(frame_id: int) -> str:
    return f"{frame_id:06d}"


def frame_relpath(kind: str, frame_id: int) -> str:
    return f"{SUBDIRS[kind]}/{frame_stem(frame_id)}{EXTS[kind]}"


# ----------------------------------------------------------------------------- atomic file I/O


def _tmp_for(path: Path) -> Path:
    return path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_for(path)
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(Path(path), (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode())


def write_png(path: Path, image: np.ndarray) -> None:
    """RGB (H, W, 3) uint8 or single channel (H, W) uint8 -> PNG, atomically."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"{path}: PNG images must be uint8, got {img.dtype}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(Path(path), buf.tobytes())


def read_rgb(path: str | Path, error: type[Exception] | None = None, what: str = "image") -> np.ndarray:
    """An image file (PNG, JPEG, ...) as RGB uint8 (H, W, 3); a missing or unreadable file raises
    ``error`` (default :class:`DatasetError`) with one line naming it. The one image reader."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise (error or DatasetError)(f"{path}: {what} missing or not readable")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_png(path: Path, rgb: bool = True) -> np.ndarray:
    """A dataset PNG: RGB (H, W, 3) or, with ``rgb=False``, single channel (H, W)."""
    if rgb:
        return read_rgb(path)
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DatasetError(f"{path}: missing or not a readable image")
    return img


def write_exr(path: Path, array: np.ndarray, channel: str = "Y") -> None:
    """float32 (H, W) -> single-channel OpenEXR (ZIP compressed), atomically."""
    import OpenEXR

    a = np.ascontiguousarray(np.asarray(array, dtype=np.float32))
    if a.ndim != 2:
        raise ValueError(f"{path}: EXR writer expects a 2-D array, got shape {a.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_for(path)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {channel: a}).write(str(tmp))
    os.replace(tmp, path)


def read_exr(path: Path) -> np.ndarray:
    """First channel of an OpenEXR file as float32 (H, W)."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: missing EXR file")
    try:
        with OpenEXR.File(str(path)) as f:
            channels = f.channels()
            if not channels:
                raise DatasetError(f"{path}: EXR file has no channels")
            ch = channels.get("Y") or next(iter(channels.values()))
            return np.asarray(ch.pixels, dtype=np.float32)
    except DatasetError:
        raise
    except Exception as exc:  # OpenEXR raises plain RuntimeError/Exception on corrupt files
        raise DatasetError(f"{path}: not a readable EXR file ({exc})") from None


def append_label(labels_path: Path, label: FrameLabel) -> None:
    """Append one label line atomically (single write with O_APPEND, then fsync)."""
    line = (label.to_json() + "\n").encode()
    fd = os.open(str(labels_path), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------- reading labels


def iter_label_lines(labels_path: Path) -> Iterator[tuple[int, dict | None, str]]:
    """(line number, parsed dict or None if the line is torn/garbage, raw text)."""
    if not labels_path.is_file():
        return
    with labels_path.open("r", encoding="utf-8", errors="replace") as fh:
        for i, raw in enumerate(fh, start=1):
            text = raw.rstrip("\n")
            if not text.strip():
                continue
            try:
                obj = json.loads(text)
                yield i, obj if isinstance(obj, dict) else None, text
            except json.JSONDecodeError:
                yield i, None, text


def repair_labels(labels_path: Path) -> int:
    """Truncate a torn last line (a writer killed mid-append). Returns bytes removed."""
    if not labels_path.is_file():
        return 0
    data = labels_path.read_bytes()
    if not data or data.endswith(b"\n"):
        return 0
    cut = data.rfind(b"\n") + 1
    with open(labels_path, "r+b") as fh:
        fh.truncate(cut)
    return len(data) - cut


def read_labels(root: Path, strict: bool = False) -> list[FrameLabel]:
    """All labels of a dataset, in file order, last entry winning for a repeated frame id.

    A torn or malformed line is skipped (``strict=True`` raises instead)."""
    path = Path(root) / "labels.jsonl"
    by_id: dict[int, FrameLabel] = {}
    for lineno, obj, _ in iter_label_lines(path):
        src = f"{path}:{lineno}"
        if obj is None:
            if strict:
                raise DatasetError(f"{src}: not a JSON object")
            continue
        try:
            lab = FrameLabel.from_dict(obj, src)
        except DatasetError:
            if strict:
                raise
            continue
        by_id[lab.frame_id] = lab
    return sorted(by_id.values(), key=lambda lab: lab.frame_id)


def load_meta(root: Path) -> dict:
    path = Path(root) / "dataset.json"
    if not path.is_file():
        raise DatasetError(f"{root}: not a ColibriDoc dataset (no dataset.json)")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise DatasetError(f"{path}: 'format' is not '{FORMAT_NAME}'")
    if int(meta.get("format_version", -1)) > FORMAT_VERSION:
        raise DatasetError(f"{path}: format_version {meta.get('format_version')} is newer than "
                           f"this reader ({FORMAT_VERSION})")
    if "camera" not in meta:
        raise DatasetError(f"{path}: 'camera' (intrinsics and size) is required")
    return meta


class Dataset:
    """A dataset folder opened for reading."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: dataset folder not found")
        self.meta = load_meta(self.root)
        try:
            self.camera = CameraModel.from_dict(self.meta["camera"])
        except ValueError as exc:
            raise DatasetError(f"{self.root / 'dataset.json'}: 'camera': {exc}") from None
        self.labels = read_labels(self.root)

    def __len__(self) -> int:
        return len(self.labels)

    def path(self, label: FrameLabel, kind: str) -> Path:
        if kind not in label.files:
            raise DatasetError(f"{self.root}: frame {label.frame_id} has no '{kind}' file")
        return self.root / label.files[kind]

    def image(self, label: FrameLabel) -> np.ndarray:
        return read_png(self.path(label, "image"))

    def heatmap(self, label: FrameLabel) -> np.ndarray:
        return read_exr(self.path(label, "heatmap"))

    def depth(self, label: FrameLabel) -> np.ndarray:
        return read_exr(self.path(label, "depth"))

    def mask(self, label: FrameLabel) -> np.ndarray:
        return read_png(self.path(label, "mask"), rgb=False)


def open_datasets(roots: Iterable[str | Path]) -> list[Dataset]:
    """Open several dataset folders (to be mixed); raises on the first bad one."""
    out = [Dataset(r) for r in roots]
    if not out:
        raise DatasetError("no dataset folder given")
    return out


# ----------------------------------------------------------------------------- writing


class DatasetWriter:
    """Creates or resumes a dataset folder and writes frames into it.

    ``identity`` is the part of the metadata that must match for a resume (e.g. the resolved
    config and the master seed); a folder holding a different dataset is refused, and nothing
    in it is touched.
    """

    def __init__(self, root: str | Path, meta: dict, identity_keys: tuple[str, ...] = (),
                 resume: bool = False) -> None:
        self.root = Path(root)
        self.labels_path = self.root / "labels.jsonl"
        meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **meta}
        meta.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        existing = self.root / "dataset.json"
        if self.root.exists() and not self.root.is_dir():
            raise DatasetError(f"{self.root}: output path exists and is not a folder")
        if existing.is_file():
            old = load_meta(self.root)
            for key in identity_keys:
                if json.dumps(old.get(key), sort_keys=True) != json.dumps(meta.get(key), sort_keys=True):
                    raise DatasetError(
                        f"{self.root}: holds another dataset ('{key}' differs); "
                        "choose an empty folder or the same config and seed")
            if not resume:
                raise DatasetError(f"{self.root}: already holds a dataset; pass --resume to "
                                   "continue it or choose an empty folder")
            meta["created"] = old.get("created", meta["created"])
        elif self.root.is_dir() and any(p for p in self.root.iterdir() if not p.name.startswith(".")):
            raise DatasetError(f"{self.root}: folder is not empty and holds no dataset; "
                               "refusing to write into it")
        self.root.mkdir(parents=True, exist_ok=True)
        repair_labels(self.labels_path)
        self.meta = meta
        atomic_write_json(existing, meta)

    def done_ids(self) -> set[int]:
        """Frame ids whose label line exists (and so whose files were complete)."""
        return {lab.frame_id for lab in read_labels(self.root)}

    def write_frame(self, label: FrameLabel, image: np.ndarray | None = None,
                    heatmap: np.ndarray | None = None, depth: np.ndarray | None = None,
                    mask: np.ndarray | None = None) -> FrameLabel:
        """Write whatever arrays are given, then append the label (files filled in)."""
        files = dict(label.files)
        for kind, arr in (("image", image), ("heatmap", heatmap), ("depth", depth), ("mask", mask)):
            if arr is None:
                continue
            rel = frame_relpath(kind, label.frame_id)
            if kind in ("image", "mask"):
                write_png(self.root / rel, arr)
            else:
                write_exr(self.root / rel, arr)
            files[kind] = rel
        label.files = files
        append_label(self.labels_path, label)
        return label

    def update_meta(self, **kwargs: Any) -> None:
        self.meta.update(kwargs)
        atomic_write_json(self.root / "dataset.json", self.meta)
