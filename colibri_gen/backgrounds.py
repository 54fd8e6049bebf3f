"""Background images: a user folder (e.g. COCO images) or the embedded default (the
photographs bundled with scikit-image, no download, plus procedural textures).

Backgrounds are composited behind the transparent render in linear RGB, so the frame's
parameters (``FrameParams.background``) fully determine the pixels.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from colibri_core.dataset import read_rgb

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
# scikit-image's photographs that ship with the wheel (checked offline; 'retina' etc. are cached data)
SKIMAGE_PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "camera", "coins", "moon", "brick", "grass",
                  "gravel", "hubble_deep_field", "immunohistochemistry", "colorwheel", "clock", "cell", "page",
                  "text", "retina")


class BackgroundError(ValueError):
    """The background folder is missing, unreadable or holds no image."""


def list_images(folder: str | Path) -> list[Path]:
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise BackgroundError(f"{folder}: background folder not found")
    try:
        files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_EXTS and p.is_file())
    except OSError as exc:
        raise BackgroundError(f"{folder}: background folder is not readable ({exc.strerror})") from None
    if not files:
        raise BackgroundError(f"{folder}: background folder holds no image ({', '.join(sorted(IMAGE_EXTS))})")
    return files


def unreadable_images(files: list[Path]) -> list[Path]:
    """The files OpenCV cannot decode. A reduced-size decode reads all of a file's data (JPEG's
    scaled decode still decodes every block) at a fraction of the cost; threads, as OpenCV
    releases the GIL."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    def readable(p: Path) -> bool:
        try:
            return cv2.imread(str(p), cv2.IMREAD_REDUCED_GRAYSCALE_8) is not None
        except cv2.error:
            return False

    with _libjpeg_quiet(), ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1))) as ex:
        ok = list(ex.map(readable, files))
    return [p for p, good in zip(files, ok, strict=True) if not good]


@contextlib.contextmanager
def _libjpeg_quiet():
    """libjpeg prints its warnings ("Premature end of JPEG file") to the process's stderr, past
    Python; the check's verdict is its own one line, so fd 2 points at /dev/null meanwhile."""
    import os
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _available_skimage() -> list[str]:
    import warnings

    import skimage.data

    names = []
    for n in SKIMAGE_PHOTOS:
        fn = getattr(skimage.data, n, None)
        if fn is None:
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fn()
            names.append(n)
        except Exception:  # noqa: BLE001  (needs a download on this install)
            continue
    return names


class BackgroundPool:
    """Indexable source of background photographs (uint8 RGB)."""

    def __init__(self, folder: str | Path | None = None) -> None:
        self.folder = None if folder is None else Path(folder).expanduser()
        if self.folder is not None:
            self.files = list_images(self.folder)
            for p in self.files[:1]:  # fail early and clearly on an unreadable folder
                self._read_file(p)
            self.names = [str(p.relative_to(self.folder)) for p in self.files]
        else:
            self.files = []
            self.names = [f"skimage:{n}" for n in _available_skimage()]
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.names)

    def check_all(self) -> None:
        """Decode every image of the folder before a render starts; refuse the folder with one line
        listing the unreadable files (a frame drawing one would fail, and fail again on --resume).
        Refused, not skipped: the dataset then holds exactly the folder it names."""
        if self.folder is None:
            return
        bad = unreadable_images(self.files)
        if bad:
            names = [str(p.relative_to(self.folder)) for p in bad]
            shown = ", ".join(names[:10]) + (f" and {len(names) - 10} more" if len(names) > 10 else "")
            raise BackgroundError(f"{self.folder}: {len(bad)} of {len(self.files)} background images cannot be "
                                  f"read: {shown} (remove or replace them; nothing was rendered)")

    def describe(self) -> dict:
        return {"source": str(self.folder) if self.folder else "embedded", "count": len(self), "names": self.names}

    @staticmethod
    def _read_file(path: Path) -> np.ndarray:
        return read_rgb(path, BackgroundError, "background image")

    def photo(self, index: int) -> np.ndarray:
        if index in self._cache:
            return self._cache[index]
        if self.folder is not None:
            img = self._read_file(self.files[index])
        else:
            import warnings

            import skimage.data

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                img = getattr(skimage.data, self.names[index].split(":", 1)[1])()
        img = np.asarray(img)
        if img.dtype == bool:
            img = img.astype(np.uint8) * 255
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        img = np.ascontiguousarray(img[:, :, :3]).astype(np.uint8)
        if len(self._cache) < 64:
            self._cache[index] = img
        return img

    def render(self, params: dict, width: int, height: int) -> np.ndarray:
        """The background of one frame as float32 linear RGB (H, W, 3) in [0, 1]."""
        gain = np.float32(params.get("gain", 1.0))
        if params.get("kind") == "photo" and len(self) > 0:
            img = self.photo(int(params["index"]) % len(self))
            # uint8 sRGB -> linear through a 256-entry table (the same values srgb_to_linear gives)
            lut = np.clip(_SRGB8_TO_LINEAR * gain, 0.0, 1.0).astype(np.float32)
            return lut[_crop_resize(img, params, width, height)]
        srgb = procedural_texture(params, width, height)
        return np.clip(srgb_to_linear(srgb) * gain, 0.0, 1.0).astype(np.float32)


def _crop_resize(img: np.ndarray, p: dict, width: int, height: int) -> np.ndarray:
    import cv2

    img = np.rot90(img, int(p.get("rot90", 0)))
    if p.get("flip"):
        img = img[:, ::-1]
    h, w = img.shape[:2]
    aspect = width / height
    cw = min(w, h * aspect) * float(p.get("crop_scale", 1.0))
    ch = cw / aspect
    x0 = (w - cw) * float(p.get("crop_x", 0.5))
    y0 = (h - ch) * float(p.get("crop_y", 0.5))
    crop = np.ascontiguousarray(img[int(y0):int(y0 + ch) + 1, int(x0):int(x0 + cw) + 1])
    return cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA if cw > width else cv2.INTER_LINEAR)


def procedural_texture(p: dict, width: int, height: int) -> np.ndarray:
    """A seeded procedural texture (sRGB float32 in [0, 1]): fractal noise, stripes, blobs, gradient."""
    import cv2

    rng = np.random.default_rng(int(p.get("procedural_seed", 0)))
    kind = p.get("procedural_type", "noise")
    c0, c1 = rng.uniform(0.05, 0.95, size=(2, 3))
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    if kind == "stripes":
        ang, freq = rng.uniform(0, np.pi), rng.uniform(4, 30) / max(width, height)
        t = 0.5 + 0.5 * np.sin(2 * np.pi * freq * (xx * np.cos(ang) + yy * np.sin(ang)))
    elif kind == "gradient":
        ang = rng.uniform(0, 2 * np.pi)
        t = xx * np.cos(ang) + yy * np.sin(ang)
        t = (t - t.min()) / max(float(np.ptp(t)), 1e-6)
    else:
        t = np.zeros((height, width), np.float32)
        octaves = 5 if kind == "noise" else 2
        for o in range(octaves):
            cells = 2 ** (o + 2)
            small = rng.uniform(size=(cells, max(2, int(cells * width / height)))).astype(np.float32)
            t += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC) / 2**o
        t = (t - t.min()) / max(float(np.ptp(t)), 1e-6)
        if kind == "blobs":
            t = (t > 0.5).astype(np.float32)
            t = cv2.GaussianBlur(t, (0, 0), max(width, height) / 100)
    img = c0[None, None, :] * (1 - t[..., None]) + c1[None, None, :] * t[..., None]
    return np.clip(img, 0, 1).astype(np.float32)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


_SRGB8_TO_LINEAR = srgb_to_linear(np.arange(256, dtype=np.float32) / np.float32(255.0))
