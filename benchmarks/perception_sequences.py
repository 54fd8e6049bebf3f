"""The learned perception's axis after the runtime's temporal fusion, on docking-start sequences.

``render``: N docking-start configurations (the generator's sampler, no hard cases), each seen
along K frames of an alignment-like motion (the tool turns about its tip towards the trocar axis,
up to ``--turn`` of the way), rendered at 1280x720 with Blender into a folder (PNG + truth).
``eval``: each sequence through ``LearnedPerception`` in order (tracking and the 7-frame filters
on, as at the rig); each frame's axis is placed in the eye frame with the known camera pose (what
the planner does with the kinematics and the hand-eye) and the sequence's axes are fused by the
robust axis mean (the planner's axis window). Reports the per-sequence fused error and the share
of sequences under 5 deg, beside the per-frame errors.

    python benchmarks/perception_sequences.py render --out data/seq720 --count 50 --frames 8
    python benchmarks/perception_sequences.py eval --data data/seq720 [--models models] [--weak-axis] [--json f]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _turn_tool(T_eye_tool: np.ndarray, T_eye_trocar: np.ndarray, fraction: float) -> np.ndarray:
    """The tool turned about its tip by ``fraction`` of the rotation that makes it anti-parallel
    to the trocar axis."""
    from scipy.spatial.transform import Rotation

    from colibri_core.rotations import rotation_between

    z_tool, target = T_eye_tool[:3, 2], -T_eye_trocar[:3, 2]
    rv = Rotation.from_matrix(rotation_between(z_tool, target)).as_rotvec() * float(fraction)
    T = T_eye_tool.copy()
    T[:3, :3] = Rotation.from_rotvec(rv).as_matrix() @ T_eye_tool[:3, :3]
    return T


def render(out: Path, count: int, frames: int, seed: int, turn: float, samples: int) -> None:
    from colibri_core.dataset import write_png
    from colibri_core.transforms import invert_T
    from colibri_gen.config import load_gen_config
    from colibri_gen.renderer import SceneRenderer
    from colibri_gen.sampling import GenContext, sample_frame_params

    cfg = load_gen_config(None, {"width": 1280, "height": 720, "seed": seed, "render": {"samples": samples},
                                 "hard_cases": {"out_of_frame": 0.0, "occluded_by_instrument": 0.0}})
    ctx = GenContext.from_config(cfg)
    out.mkdir(parents=True, exist_ok=True)
    with SceneRenderer(cfg) as r:
        for j in range(count):
            if (out / f"seq{j:03d}.json").is_file():
                continue   # resumable
            p = sample_frame_params(cfg, seed, j, ctx)
            T_eye_tool, T_eye_cam = np.asarray(p.T_eye_tool), np.asarray(p.T_eye_cam)
            T_tool_cam = invert_T(T_eye_tool) @ T_eye_cam
            T_eye_trocar = np.asarray(p.T_eye_trocar)
            rec = []
            for k in range(frames):
                T_tool_k = _turn_tool(T_eye_tool, T_eye_trocar, turn * k / max(1, frames - 1))
                T_cam_eye = invert_T(T_tool_k @ T_tool_cam)
                res = r.render(T_cam_eye, T_eye_trocar, T_cam_eye @ T_tool_k if p.instrument_visible else None,
                               p.eye_visible, p)
                if not res.tep_visible:
                    break
                name = f"seq{j:03d}_{k:02d}.png"
                write_png(out / name, res.rgb)
                rec.append({"image": name, "T_cam_eye": T_cam_eye.tolist(), "tep_px": res.tep_px.tolist()})
            (out / f"seq{j:03d}.json").write_text(json.dumps({"T_eye_trocar": T_eye_trocar.tolist(),
                                                              "eye_visible": p.eye_visible, "frames": rec}))
            print(f"sequence {j}: {len(rec)} frames", flush=True)
    (out / "camera.json").write_text(json.dumps(ctx.camera.to_dict()))


def evaluate(data: Path, models: Path | None, use_fit: bool, weak_axis: bool = False, axis_fit_min: int = 0) -> dict:
    """``axis_fit_min`` > 0: a second fused axis per sequence, of the fitted axes alone where the
    sequence has that many (``planner.axis_fit_min``), else of all (``fused_fit_min_*``)."""
    from colibri_core.camera import CameraModel
    from colibri_core.dataset import read_rgb
    from colibri_core.rotations import robust_axis_mean
    from colibri_core.schemas import load_trocar_config
    from colibri_dock.cameras.base import Frame
    from colibri_dock.config import LearnedPerceptionConfig
    from colibri_dock.perception.learned import LearnedPerception

    camera = CameraModel.from_dict(json.loads((data / "camera.json").read_text()))
    cfg = LearnedPerceptionConfig(models_dir=str(models) if models else None, measure_tip=False,
                                  fit={"enabled": use_fit, "weak_axis": weak_axis})
    p = LearnedPerception.from_config(camera, load_trocar_config().trocar, cfg)
    fused, fused_fit, per_frame, fit_share, weak_share = [], [], [], [], []
    for f in sorted(data.glob("seq*.json")):
        if "_" in f.stem:
            continue
        seq = json.loads(f.read_text())
        axis_true = np.asarray(seq["T_eye_trocar"])[:3, 2]
        p.reset()
        axes, fitted = [], []
        for k, fr in enumerate(seq["frames"]):
            est = p.process(frame=Frame(read_rgb(data / fr["image"]), k / 30.0, k), now=k / 30.0)
            if not est.found:
                continue
            R_eye_cam = np.linalg.inv(np.asarray(fr["T_cam_eye"]))[:3, :3]
            a = R_eye_cam @ est.axis_cam
            axes.append(a)
            if est.extra.get("axis_source") == "fit":
                fitted.append(a)
            per_frame.append(float(np.degrees(np.arccos(np.clip(a @ axis_true, -1, 1)))))
            fit_share.append(est.extra.get("axis_source") == "fit")
            weak_share.append(est.extra.get("axis_source") == "fit_weak")
        if not axes:
            fused.append(90.0)
            fused_fit.append(90.0)
            continue
        m, _ = robust_axis_mean(np.array(axes))
        fused.append(float(np.degrees(np.arccos(np.clip(m @ axis_true, -1, 1)))))
        if axis_fit_min > 0 and len(fitted) >= axis_fit_min:
            m, _ = robust_axis_mean(np.array(fitted))
        fused_fit.append(float(np.degrees(np.arccos(np.clip(m @ axis_true, -1, 1)))))
    f, e, ff = np.array(fused), np.array(per_frame), np.array(fused_fit)
    return {"data": str(data), "models": str(models or "shipped"), "fit": use_fit, "weak_axis": weak_axis,
            "sequences": len(f),
            "fused_median_deg": float(np.median(f)), "fused_under5": float(np.mean(f < 5)),
            "fused_under3": float(np.mean(f < 3)), "fused_max_deg": float(f.max()),
            "frame_median_deg": float(np.median(e)), "frame_under5": float(np.mean(e < 5)),
            "fit_share": float(np.mean(fit_share)) if fit_share else None,
            "fit_weak_share": float(np.mean(weak_share)) if weak_share else None,
            **({"axis_fit_min": axis_fit_min, "fused_fit_min_median_deg": float(np.median(ff)),
                "fused_fit_min_under5": float(np.mean(ff < 5)), "fused_fit_min_under3": float(np.mean(ff < 3)),
                "fused_fit_min_max_deg": float(ff.max())} if axis_fit_min > 0 else {})}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--count", type=int, default=50)
    r.add_argument("--frames", type=int, default=8)
    r.add_argument("--seed", type=int, default=404)
    r.add_argument("--turn", type=float, default=0.6, help="share of the axis misalignment turned away")
    r.add_argument("--samples", type=int, default=2)
    e = sub.add_parser("eval")
    e.add_argument("--data", type=Path, required=True)
    e.add_argument("--models", type=Path, default=None)
    e.add_argument("--no-fit", action="store_true")
    e.add_argument("--weak-axis", action="store_true", help="a weak fit gives the axis (fit.weak_axis)")
    e.add_argument("--axis-fit-min", type=int, default=0,
                   help="also fuse the fitted axes alone where a sequence has this many (planner.axis_fit_min)")
    e.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    if a.cmd == "render":
        render(a.out, a.count, a.frames, a.seed, a.turn, a.samples)
        return
    res = evaluate(a.data, a.models, not a.no_fit, weak_axis=a.weak_axis, axis_fit_min=a.axis_fit_min)
    print(json.dumps(res, indent=1))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
