"""A dataset shrunk by an integer factor (area-averaged images, labels rescaled with the pixel-centre
convention, the camera rescaled): the 320x180 version of a 1280x720 set, so that the earlier
320x180 recipe (README, BENCHMARKS.md) can be retrained and compared on the same frames.

    python benchmarks/downscale_dataset.py data/train720 data/train180 --factor 4
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np


def downscale(src: Path, dst: Path, factor: int) -> int:
    from colibri_core.camera import CameraModel
    from colibri_core.dataset import atomic_write_json, read_rgb, write_png

    meta = json.loads((src / "dataset.json").read_text())
    cam = CameraModel.from_dict(meta["camera"])
    small = cam.scaled(cam.width // factor, cam.height // factor)
    s = np.array([small.width / cam.width, small.height / cam.height])
    (dst / "images").mkdir(parents=True, exist_ok=True)
    out_meta = dict(meta, camera=small.to_dict(), downscaled_from={"dataset": str(src), "factor": factor})
    out_meta["frame_count"] = sum(1 for line in (src / "labels.jsonl").read_text().splitlines() if line.strip())
    atomic_write_json(dst / "dataset.json", out_meta)
    done = set()
    if (dst / "labels.jsonl").is_file():
        done = {json.loads(line)["frame_id"] for line in (dst / "labels.jsonl").read_text().splitlines() if line}
    n = 0
    with open(dst / "labels.jsonl", "a", encoding="utf-8") as out:
        for line in (src / "labels.jsonl").read_text().splitlines():
            if not line.strip():
                continue
            lab = json.loads(line)
            if lab["frame_id"] in done:
                continue
            rgb = read_rgb(src / lab["files"]["image"])
            img = cv2.resize(rgb, (small.width, small.height), interpolation=cv2.INTER_AREA)
            rel = f"images/{Path(lab['files']['image']).name}"
            write_png(dst / rel, img)
            lab["files"] = {"image": rel}
            if lab.get("tep_px") is not None:
                lab["tep_px"] = ((np.asarray(lab["tep_px"], float) + 0.5) * s - 0.5).tolist()
            out.write(json.dumps(lab) + "\n")
            out.flush()
            n += 1
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    ap.add_argument("--factor", type=int, default=4)
    a = ap.parse_args()
    print(f"{a.dst}: {downscale(a.src, a.dst, a.factor)} frame(s) written")


if __name__ == "__main__":
    main()
