"""Write a folder of background photographs that the embedded default never uses.

The generator's embedded backgrounds are scikit-image's photographs plus procedural textures.
The "shifted look" evaluation set (BENCHMARKS.md, issue 13) needs backgrounds from a folder
instead: this script tonemaps Blender's bundled studio-light panoramas (real HDR photographs of
a city, courtyard, forest, interior, night, studio, sunrise, sunset) into several crops and
exposures each, and adds matplotlib's sample photograph. No download.

    python benchmarks/make_backgrounds.py /work/data/backgrounds_shifted
"""

from __future__ import annotations

import argparse
import glob
from pathlib import Path

import cv2
import numpy as np


def _panoramas() -> list[Path]:
    import importlib.util

    spec = importlib.util.find_spec("bpy")  # the datafiles ship with the bpy wheel
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("make_backgrounds: bpy is not installed (pip install '.[gen]')")
    root = Path(next(iter(spec.submodule_search_locations)))
    return sorted(Path(p) for p in glob.glob(str(root / "*" / "datafiles" / "studiolights" / "world" / "*.exr")))


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = f.channels()
        return np.stack([np.asarray(ch[c].pixels, np.float32) for c in "RGB"], axis=-1)


def _tonemap(lin: np.ndarray, exposure: float) -> np.ndarray:
    x = lin * exposure
    x = x / (1.0 + x)  # Reinhard
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0), 1 / 2.4) - 0.055)
    return np.clip(srgb * 255.0 + 0.5, 0, 255).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--crops", type=int, default=4, help="crops per panorama")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(a.seed)
    n = 0
    for pano in _panoramas():
        lin = _read_exr(pano)
        h, w = lin.shape[:2]
        for k in range(a.crops):
            cw = int(rng.uniform(0.3, 0.6) * w)
            ch = int(cw * 9 / 16)
            x0, y0 = int(rng.uniform(0, w - cw)), int(rng.uniform(0.1 * h, 0.9 * h - ch))
            exp = float(np.exp(rng.uniform(np.log(0.5), np.log(4.0)))) / max(1e-6, float(np.median(lin)))
            img = _tonemap(lin[y0:y0 + ch, x0:x0 + cw], 0.5 * exp)
            img = cv2.resize(img, (640, 360), interpolation=cv2.INTER_CUBIC)
            cv2.imwrite(str(a.out / f"{pano.stem}_{k}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, 92])
            n += 1
    import matplotlib

    sample = Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg"
    if sample.is_file():
        img = cv2.imread(str(sample))
        cv2.imwrite(str(a.out / "grace_hopper.jpg"), img)
        cv2.imwrite(str(a.out / "grace_hopper_flip.jpg"), cv2.flip(cv2.resize(img, None, fx=1.5, fy=1.5), 1))
        n += 2
    print(f"{a.out}: {n} background image(s)")


if __name__ == "__main__":
    main()
