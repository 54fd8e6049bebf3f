"""Rate of the whole learned perception (tracking, axis, trocar fit, hub fit, tip detector) with an
export, on 1280x720 renders, per variant side by side (rounds alternate the variants); run it alone.

    python benchmarks/perception_rate_shipped.py [--models models] [--data data/test720] [--frames 30]
    python benchmarks/perception_rate_shipped.py --loop-frames FRAMES.npz [--images 8] \
        [--variant "roi 96: tracking_roi_px=96"] [--json OUT]

``--data``: a colibri-gen dataset (frames with a visible TEP and the instrument); ``--loop-frames``:
frames at a render trial's capture poses (``benchmarks/dock_loop_frames.py render``; the trials' own
look, lens and instrument), every ``len // images``-th with a found TEP. Each image is processed
cold once (the whole-frame pass), then ``--frames`` times while tracked (the rate quoted). A variant
is ``NAME: KEY=VALUE, ...`` over ``perception.learned`` of configs/dock/default.yaml
(e.g. ``fit.enabled=false``); the default config always runs first.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _images_from_dataset(data: Path, n: int):
    from colibri_core.camera import CameraModel
    from colibri_core.dataset import read_rgb

    meta = json.loads((data / "dataset.json").read_text())
    labs = [json.loads(line) for line in (data / "labels.jsonl").read_text().splitlines() if line.strip()]
    labs = [x for x in labs if x["tep_visible"] and x["params"].get("instrument_visible")][:n]
    return CameraModel.from_dict(meta["camera"]), [read_rgb(data / lab["files"]["image"]) for lab in labs], None


def _images_from_loop_frames(path: Path, n: int):
    from colibri_core.camera import read_camera_optics
    from colibri_core.config import config_from_dict, default_config_path
    from colibri_dock.config import DockConfig
    from colibri_dock.sim.trial import load_sim_setup

    data = np.load(path)
    rgb, meta = data["rgb"], json.loads(str(data["meta"]))
    cfg = config_from_dict(meta[0]["config"], DockConfig, source=f"{path}: the run's config")
    camera = load_sim_setup(cfg)[0]
    optics = read_camera_optics(cfg.files.camera or default_config_path("camera.yaml")) \
        if cfg.sim.render.depth_of_field else None   # the lens the frames were rendered with
    # frames where the instrument does not hide the TEP (> 40 px apart), evenly spread
    picks = [i for i, m in enumerate(meta) if _tip_tep_px(camera, m) > 40.0]
    picks = picks[:: max(len(picks) // max(n, 1), 1)][:n]
    return camera, [rgb[i] for i in picks], optics


def _tip_tep_px(camera, m: dict) -> float:
    T, T_tool = np.asarray(m["T_cam_trocar"]), np.asarray(m["T_cam_tool"])
    return float(np.linalg.norm(camera.project(T[:3, 3][None])[0] - camera.project(T_tool[:3, 3][None])[0]))


def _variant(text: str) -> tuple[str, dict]:
    """``NAME: KEY=VALUE, ...`` -> (NAME, nested update of ``perception.learned``); one line if malformed."""
    from colibri_core.config import parse_sets

    name, _, body = text.partition(":")
    if not name.strip() or not body.strip():
        raise SystemExit(f"error: --variant {text!r}: expected 'NAME: KEY=VALUE, ...'")
    try:
        return name.strip(), parse_sets([p.strip() for p in body.split(",") if p.strip()])
    except ValueError as exc:
        raise SystemExit(f"error: --variant {text!r}: {exc}") from None


def _rate(camera, images, optics, cfg, T_tool_cam, frames: int) -> dict:
    """Tracked frames per second per image, and the mean seconds per tracked frame of each part."""
    from colibri_core.schemas import load_trocar_config
    from colibri_dock.cameras.base import Frame
    from colibri_dock.perception.learned import LearnedPerception

    hz, parts, sources = [], {}, {}
    for rgb in images:
        p = LearnedPerception.from_config(camera, load_trocar_config().trocar, cfg, T_tool_cam=T_tool_cam,
                                         optics=optics)
        p.process(frame=Frame(rgb, 0.0, 0), now=0.0)   # the first (whole-frame) pass
        t0 = time.perf_counter()
        for i in range(1, frames + 1):
            est = p.process(frame=Frame(rgb, i / 30, i), now=i / 30)
            for k, v in p.timings.items():
                if k.endswith("_s"):
                    parts[k] = parts.get(k, 0.0) + v / (frames * len(images))
            src = (est.extra or {}).get("axis_source", "missed")
            sources[src] = sources.get(src, 0) + 1
        hz.append(frames / (time.perf_counter() - t0))
    return {"hz": hz, "mean_hz": float(np.mean(hz)), "parts_ms": {k: 1000 * v for k, v in parts.items()},
            "axis_sources": sources}


def main() -> None:
    from colibri_core.config import deep_update, default_config_path
    from colibri_core.transforms import load_transform_yaml
    from colibri_dock.config import LearnedPerceptionConfig, load_dock_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, default=None)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--data", type=Path, default=Path("data/test720"))
    src.add_argument("--loop-frames", type=Path, default=None)
    ap.add_argument("--frames", type=int, default=30, help="frames per image (after its first whole-frame pass)")
    ap.add_argument("--images", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--variant", action="append", default=[], help="'NAME: KEY=VALUE, ...' (perception.learned)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    camera, images, optics = (_images_from_loop_frames(a.loop_frames, a.images) if a.loop_frames
                      else _images_from_dataset(a.data, a.images))
    if not images:
        raise SystemExit("error: no frame with a visible TEP to time")
    T = load_transform_yaml(default_config_path("hand_eye.yaml"))
    base = load_dock_config().perception.learned.model_copy(update={"models_dir": a.models and str(a.models)})
    variants = {"default (configs/dock/default.yaml)": base}
    for text in a.variant:
        name, upd = _variant(text)
        variants[name] = LearnedPerceptionConfig.model_validate(deep_update(base.model_dump(), upd))
    rows = []
    print("| round | variant | Hz per image | mean Hz | ms per tracked frame by part |\n|---|---|---|---|---|")
    for rnd in range(a.rounds):
        for name, cfg in variants.items():
            r = _rate(camera, images, optics, cfg, T, a.frames)
            parts = ", ".join(f"{k[:-2]} {v:.1f}" for k, v in sorted(r["parts_ms"].items()))
            print(f"| {rnd} | {name} | {', '.join(f'{h:.1f}' for h in r['hz'])} | {r['mean_hz']:.1f} | {parts} |",
                  flush=True)
            rows.append({"round": rnd, "variant": name, **r})
    if a.json:
        a.json.write_text(json.dumps({"source": str(a.loop_frames or a.data), "images": len(images),
                                      "frames": a.frames, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
