"""Learned perception rate on CPU at 1280x720 (issue 7 goal: >= 10 Hz on 2 cores).

Exports *untrained* models (weights do not change the cost): the TEP U-Net (resnet34, the
trained configuration) and the pose net at the given crop input sizes, then times
(a) the detector alone: naive whole frame, coarse-to-fine, tracking ROI; ONNX Runtime vs torch,
(b) the pose net per crop size, with and without the flip check,
(c) the whole ``LearnedPerception.process`` (coarse-to-fine every frame / tracking; ``--hub``: with the
hub fit, best with ``--frame`` a render of the trocar and a trained ``--models`` export).

    .venv/bin/python benchmarks/dock_perception_rate.py [--threads 2] [--seconds 5] [--models DIR]

``--models DIR`` times a real export instead. Prints markdown tables; run it alone.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def export_untrained(out: Path, pose_sizes: list[int]) -> dict[int, Path]:
    """One export folder per pose input size (the TEP model is shared by copying the section)."""
    import torch

    from colibri_train.checkpoint import save_checkpoint
    from colibri_train.export import export_tep, write_models_json
    from colibri_train.pose.export import export_pose
    from colibri_train.pose.model import AxisNet
    from colibri_train.tep.model import build_tep_model

    torch.manual_seed(0)
    tep_cfg = {"model": {"encoder": "resnet34"}, "image_size": [1280, 720]}
    save_checkpoint(out / "tep.pt", task_name="tep", model=build_tep_model(tep_cfg), step=0, epoch=0,
                    config=tep_cfg, metrics={})
    dirs = {}
    tep_section = None
    for n in pose_sizes:
        d = out / f"export_{n}"
        cfg = {"model": {"hidden": 256}, "crop": {"size_px": 256, "input_size": n, "reference_width": None}}
        save_checkpoint(out / f"pose_{n}.pt", task_name="pose", model=AxisNet(hidden=256), step=0, epoch=0,
                        config=cfg, metrics={})
        if tep_section is None:
            tep_section = export_tep(out / "tep.pt", d, coarse_to_fine=True, check=False)
        else:
            d.mkdir(parents=True, exist_ok=True)
            (d / "tep.onnx").write_bytes((out / f"export_{pose_sizes[0]}" / "tep.onnx").read_bytes())
        write_models_json(d, {"tep": tep_section, "pose": export_pose(out / f"pose_{n}.pt", d, check=False)})
        dirs[n] = d
    return dirs


def rate(fn, seconds: float, min_runs: int = 3, mean: bool = False) -> tuple[float, float]:
    """(calls per second, median ms) of ``fn()`` over about ``seconds`` (``mean``: from the mean
    time, for loops whose frames differ in cost)."""
    fn()  # warm-up
    times = []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(times) < min_runs:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    med = float(np.mean(times) if mean else np.median(times))
    return 1.0 / med, 1000.0 * med


def test_frame() -> tuple[np.ndarray, np.ndarray]:
    """A 1280x720 frame with a textured background and a bright disc (where the ROI is centred)."""
    rng = np.random.default_rng(0)
    rgb = (rng.integers(0, 60, (720, 1280, 3)) + np.linspace(40, 120, 1280)[None, :, None]).astype(np.uint8)
    import cv2

    cv2.circle(rgb, (700, 380), 30, (230, 230, 230), -1)
    return rgb, np.array([700.0, 380.0])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--pose-sizes", default="128,64")
    ap.add_argument("--roi", type=int, default=256)
    ap.add_argument("--models", default=None, help="a real export folder (models.json) instead of untrained ones")
    ap.add_argument("--no-torch", action="store_true", help="skip the torch backend")
    ap.add_argument("--full-every", type=int, default=30, help="tracking: a whole-frame pass every N frames")
    ap.add_argument("--hub", action="store_true", help="also the whole perception with the hub fit (measure_hub)")
    ap.add_argument("--tip", default="", help="also with the instrument-tip detector on every N-th frame, e.g. 1,2 "
                    "(best with --frame a render showing the instrument; nominal hand-eye)")
    ap.add_argument("--frame", default=None, help="an image (e.g. a 1280x720 render of the trocar) instead of the "
                    "synthetic test frame; with --centre U,V its TEP pixel")
    ap.add_argument("--centre", default=None, help="TEP pixel of --frame, U,V (1280x720 pixels)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from colibri_core.camera import CameraModel
    from colibri_core.config import default_config_path
    from colibri_core.schemas import load_trocar_config
    from colibri_dock.cameras.base import Frame
    from colibri_dock.config import LearnedPerceptionConfig
    from colibri_dock.perception.learned import LearnedPerception
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_infer.tep_detector import TepDetector

    camera = CameraModel.from_yaml(default_config_path("camera.yaml"))
    trocar = load_trocar_config().trocar
    rgb, centre = test_frame()
    if args.frame:
        import cv2

        from colibri_core.dataset import read_rgb

        rgb = cv2.resize(read_rgb(args.frame), (1280, 720), interpolation=cv2.INTER_LINEAR)
        centre = np.array([float(x) for x in args.centre.split(",")]) if args.centre else np.array([640.0, 360.0])
    with tempfile.TemporaryDirectory() as tmp:
        if args.models:
            dirs = {0: Path(args.models)}
        else:
            dirs = export_untrained(Path(tmp), [int(x) for x in args.pose_sizes.split(",")])
        first = next(iter(dirs.values()))
        print(f"## Perception rate, 1280x720, {args.threads} threads (CPU)\n")
        print("| stage | backend | Hz | ms |\n|---|---|---|---|")
        backends = ["onnx"] + ([] if args.no_torch or args.models else ["torch"])
        for be in backends:
            kw = {"threads": args.threads} if be == "onnx" else {}
            naive = TepDetector.from_export(first, backend=be, coarse_to_fine=False, **kw)
            c2f = TepDetector.from_export(first, backend=be, coarse_to_fine=True, **kw)
            for name, fn in (("detector naive (whole frame)", lambda d=naive: d(rgb)),
                             ("detector coarse-to-fine", lambda d=c2f: d(rgb)),
                             (f"detector tracking ROI {args.roi}", lambda d=c2f: d.detect_roi(rgb, centre, args.roi))):
                hz, ms = rate(fn, args.seconds)
                print(f"| {name} | {be} | {hz:.1f} | {ms:.1f} |", flush=True)
        for d in dirs.values():
            for flip in (False, True):
                reg = AxisRegressor.from_export(d, backend="onnx", flip_check=flip)
                hz, ms = rate(lambda r=reg: r(rgb, centre, camera), args.seconds)
                label = f"pose net {reg.spec.input_size} px" + (" + flip check" if flip else "")
                print(f"| {label} | onnx | {hz:.1f} | {ms:.1f} |", flush=True)
        print("\n## Whole learned perception (ONNX)\n")
        print("| mode | pose input | hub fit | tip detector | Hz (mean) | mean ms | whole-frame passes / frames |\n"
              "|---|---|---|---|---|---|---|")
        # (tracking, hub fit on every N-th frame, tip detector on every N-th frame; 0: off)
        variants = [(t, 0, 0) for t in (False, True)] + ([(True, 1, 0), (True, 2, 0)] if args.hub else [])
        variants += [(True, 2 if args.hub else 0, int(n)) for n in args.tip.split(",") if n]
        from colibri_core.transforms import load_transform_yaml
        from colibri_dock.perception.tip import TipDetector

        T_tool_cam = load_transform_yaml(default_config_path("hand_eye.yaml"))
        for d in dirs.values():
            for tracking, hub, tip in variants:
                det = TepDetector.from_export(d, backend="onnx", coarse_to_fine=True, threads=args.threads,
                                              return_heatmap=False)  # as LearnedPerception.from_config
                reg = AxisRegressor.from_export(d, backend="onnx", flip_check=False)
                cfg = LearnedPerceptionConfig(min_confidence=0.0, measure_hub=hub > 0, hub_every=max(1, hub),
                                              tracking=tracking, tracking_roi_px=args.roi,
                                              tracking_full_every=args.full_every, tip_every=max(1, tip),
                                              fit={"enabled": False})
                p = LearnedPerception(camera, trocar, det, reg, cfg,
                                      tip_detector=TipDetector(camera, T_tool_cam) if tip else None)
                i = [0]

                def step(p=p, i=i):
                    i[0] += 1
                    p.process(frame=Frame(rgb, i[0] / 30, i[0]))

                hz, ms = rate(step, args.seconds, min_runs=10, mean=True)
                mode = (f"tracking (ROI, whole frame every {args.full_every})" if tracking
                        else "coarse-to-fine every frame")
                print(f"| {mode} | {reg.spec.input_size} | {f'every {hub}' if hub else 'no'} | "
                      f"{f'every {tip} (found {p.tip_sightings})' if tip else 'no'} | {hz:.1f} | {ms:.1f} | "
                      f"{p.passes['full']} / {i[0]} |", flush=True)


if __name__ == "__main__":
    main()
