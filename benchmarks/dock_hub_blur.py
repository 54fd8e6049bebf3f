"""The hub size against the depth of field on rendered frames (issue 14): static 1280x720 Cycles
frames with the camera file's optics (f/4 focused at 40 mm) at TEP depths across the docking
range, the camera moved along its ray to the TEP from each trial's start pose and from an aligned
pose beside the axis. On each frame: the learned perception as the docking loop runs it (the
shipped models, three frames to lock the trocar fit; which source gave the size), and the hub fit
with the true TEP pixel and axis. The relative size error is tabulated against the blur disc at
the true depth and at the depth the size implies (what the runtime can compute).

    .venv/bin/python benchmarks/dock_hub_blur.py [--trials 6] [--depths 38,40,...] [--cache F.npz]
        [--json OUT.json]

`--cache` keeps the frames (reused when the file exists: the tables re-run without Blender).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _poses(spec, kin, depths: list[float]):
    """``(name, T_base_cam)``: the start pose and an aligned pose, each moved along its TEP ray
    to every TEP depth in ``depths``."""
    T_bt = spec.T_base_trocar(0.0)
    T_aligned = np.eye(4)
    T_aligned[:3, :3] = T_bt[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    T_aligned[:3, 3] = T_bt[:3, 3] + 3.0 * T_bt[:3, 2] + 1.5 * T_bt[:3, 0]
    out = []
    for name, T_base_tool in (("start", kin.forward(spec.q_start)), ("aligned", T_aligned)):
        T_base_cam = T_base_tool @ spec.T_tool_cam_true
        ray = T_bt[:3, 3] - T_base_cam[:3, 3]
        ray /= np.linalg.norm(ray)
        z_now = float((T_base_cam[:3, :3].T @ (T_bt[:3, 3] - T_base_cam[:3, 3]))[2])
        dz = float((T_base_cam[:3, :3].T @ ray)[2])
        for z in depths:
            T = T_base_cam.copy()
            T[:3, 3] += (z_now - z) / dz * ray
            out.append((f"{name} z{z:g}", T))
    return out


def _setup():
    from colibri_core.camera import read_camera_optics
    from colibri_core.config import default_config_path
    from colibri_core.kinematics import Kinematics
    from colibri_dock.config import DockConfig
    from colibri_dock.sim.trial import load_sim_setup

    cfg = DockConfig()
    camera, geometry, robot_cfg, T_tool_cam = load_sim_setup(cfg)
    return cfg, camera, geometry, Kinematics(robot_cfg), T_tool_cam, read_camera_optics(
        default_config_path("camera.yaml"))


def render(args) -> dict:
    """The frames (with the instrument) and their true ``T_cam_trocar``."""
    from colibri_core.transforms import invert_T
    from colibri_dock.cameras.render_camera import RenderCamera
    from colibri_dock.sim.world import sample_trial

    cfg, camera, geometry, kin, T_tool_cam, optics = _setup()
    cam = RenderCamera(camera)
    cam.set_optics(optics)
    depths = [float(x) for x in args.depths.split(",")]
    rows, rgbs = [], []
    try:
        for i in range(args.trials):
            spec = sample_trial(cfg.sim, kin, camera, geometry, T_tool_cam, seed=args.seed, index=i)
            T_bt = spec.T_base_trocar(0.0)
            for name, T_base_cam in _poses(spec, kin, depths):
                T_cam_trocar = invert_T(T_base_cam) @ T_bt
                frame = cam.render_frame(T_cam_trocar, spec, 0.0, T_cam_tool=invert_T(spec.T_tool_cam_true))
                rgbs.append(frame.rgb)
                rows.append({"trial": i, "pose": name, "T_cam_trocar": T_cam_trocar.tolist()})
                print(f"rendered trial {i} {name}", flush=True)
    finally:
        cam.close()
    return {"rows": rows, "rgb": np.stack(rgbs)}


def _est_json(e) -> dict:
    if e is None or not e.found:
        return {"found": False, "hub_major_px": None}
    return {"found": True, "tep_px": np.asarray(e.tep_px, float).tolist(), "axis_cam": np.asarray(e.axis_cam).tolist(),
            "hub_major_px": e.hub_major_px, "source": e.extra.get("axis_source"),
            "hub_refused": e.extra.get("hub_refused", "")}


def analyse(data: dict) -> dict:
    """Per frame: the learned perception (shipped models; three runs on the frame: the coarse pass,
    then tracking with the model fit) and the hub fit with the true TEP and axis."""
    from colibri_dock.cameras.base import Frame
    from colibri_dock.perception import make_perception
    from colibri_dock.perception.geometry import hub_major_px
    from colibri_dock.perception.hub_fit import fit_hub

    cfg, camera, geometry, _kin, T_tool_cam, optics = _setup()
    perception = make_perception("learned", camera, geometry.trocar, cfg.perception, T_tool_cam=T_tool_cam,
                                 optics=optics)
    D = geometry.trocar.hub_diameter_mm
    out = []
    for row, rgb in zip(data["rows"], data["rgb"], strict=True):
        T = np.asarray(row["T_cam_trocar"])
        tep, axis = T[:3, 3], T[:3, 2]
        truth = hub_major_px(camera, tep, axis, D)
        f = fit_hub(rgb, camera, camera.project(tep[None])[0], axis, D, trocar=geometry.trocar, optics=optics)
        perception.reset()
        ests = [_est_json(perception.process(frame=Frame(rgb=rgb, timestamp=k / 10.0, index=k), now=k / 10.0))
                for k in range(3)]
        last = ests[-1]
        rec = {"trial": row["trial"], "pose": row["pose"], "z": float(tep[2]),
               "blur_true": float(optics.blur_px(camera, tep[2])), "est": ests,
               "hub_fit_true": None if f.major_px is None else f.major_px / truth - 1.0, "hub_fit_reason": f.reason,
               "hub_fit_blur_px": f.blur_px,
               "runtime": None if not last.get("hub_major_px") else last["hub_major_px"] / truth - 1.0,
               "runtime_source": last.get("source"), "runtime_refused": last.get("hub_refused", "")}
        out.append(rec)
    return {"frames": out}


def _table(frames: list[dict]) -> str:
    lines = ["| TEP depth mm | blur px (true) | frames | hub fit, true TEP/axis: median / max rel. error, refused | "
             "runtime: median / max rel. error, none | runtime source fit / net |", "|---|---|---|---|---|---|"]
    for z in sorted({round(f["z"]) for f in frames}):
        g = [f for f in frames if round(f["z"]) == z]
        a = [f["hub_fit_true"] for f in g if f["hub_fit_true"] is not None]
        b = [f["runtime"] for f in g if f["runtime"] is not None]
        src = [f["runtime_source"] for f in g if f["runtime"] is not None]

        def mm(x):
            return f"{np.median(x):+.3f} / {max(x, key=abs):+.3f}" if x else "-"
        lines.append(f"| {z} | {np.mean([f['blur_true'] for f in g]):.1f} | {len(g)} | {mm(a)}, {len(g) - len(a)} | "
                     f"{mm(b)}, {len(g) - len(b)} | {src.count('fit')} / {src.count('net')} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--depths", default="38,40,42,44,46,48,50")
    ap.add_argument("--cache", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.cache is not None and args.cache.exists():
        z = np.load(args.cache, allow_pickle=False)
        data = {"rows": [{k: r[k] for k in ("trial", "pose", "T_cam_trocar")} for r in json.loads(str(z["rows"]))],
                "rgb": z["rgb"]}
    else:
        data = render(args)
        if args.cache is not None:
            np.savez_compressed(args.cache, rows=json.dumps(data["rows"]), rgb=data["rgb"])
    res = analyse(data)
    print(_table(res["frames"]))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
