"""Rate of the whole learned perception (tracking, axis, trocar fit, hub fit, tip detector) with an
export, on real 1280x720 renders, per variant side by side; run it alone.

    python benchmarks/perception_rate_shipped.py [--models models] [--data data/test720] [--frames 30]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    from colibri_core.camera import CameraModel
    from colibri_core.config import default_config_path
    from colibri_core.dataset import read_rgb
    from colibri_core.schemas import load_trocar_config
    from colibri_core.transforms import load_transform_yaml
    from colibri_dock.cameras.base import Frame
    from colibri_dock.config import load_dock_config
    from colibri_dock.perception.learned import LearnedPerception

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, default=None)
    ap.add_argument("--data", type=Path, default=Path("data/test720"))
    ap.add_argument("--frames", type=int, default=30, help="frames per image (after its first whole-frame pass)")
    ap.add_argument("--images", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    meta = json.loads((a.data / "dataset.json").read_text())
    cam = CameraModel.from_dict(meta["camera"])
    labs = [json.loads(line) for line in (a.data / "labels.jsonl").read_text().splitlines() if line.strip()]
    labs = [x for x in labs if x["tep_visible"] and x["params"].get("instrument_visible")][: a.images]
    T = load_transform_yaml(default_config_path("hand_eye.yaml"))
    base = load_dock_config().perception.learned.model_copy(update={"models_dir": a.models and str(a.models)})
    off = base.fit.model_copy(update={"enabled": False})
    variants = {"fit on (default)": {}, "fit off": {"fit": off},
                "fit off, no hub fit, no tip detector": {"fit": off, "measure_hub": False, "measure_tip": False}}
    print("| round | variant | Hz per image |\n|---|---|---|")
    for rnd in range(a.rounds):
        for name, upd in variants.items():
            cfg = base.model_copy(update=upd)
            hz = []
            for lab in labs:
                rgb = read_rgb(a.data / lab["files"]["image"])
                p = LearnedPerception.from_config(cam, load_trocar_config().trocar, cfg, T_tool_cam=T)
                p.process(frame=Frame(rgb, 0.0, 0), now=0.0)   # the first (whole-frame) pass
                t0 = time.perf_counter()
                for i in range(1, a.frames + 1):
                    p.process(frame=Frame(rgb, i / 30, i), now=i / 30)
                hz.append(a.frames / (time.perf_counter() - t0))
            print(f"| {rnd} | {name} | {', '.join(f'{h:.1f}' for h in hz)} (mean {np.mean(hz):.1f}) |", flush=True)


if __name__ == "__main__":
    main()
