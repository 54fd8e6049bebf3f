"""A/B of the intrinsics calibration against plain OpenCV on synthetic ChArUco sets with known truth.

Variants (same images per seed):
- ``opencv``: ``CharucoDetector.detectBoard`` corners as returned + ``cv2.calibrateCameraExtended``
  with default flags (what "plain OpenCV" gives a user).
- ``opencv-shift``: the same corners minus OpenCV 4.11's +0.5 px ChArUco bias (opencv#25539).
- ``tool``: ``calibrate_intrinsics`` (what ``colibri-dock calibrate camera`` runs: two passes,
  k3 fixed, the project's cornerSubPix re-refinement, p1/p2 kept only when significant).
- ``tool-tangential``: the same, p1 and p2 always estimated (the tool's earlier default).
- ``tool-shift``: the tool on OpenCV's corners minus the bias, no re-refinement (A/B of the
  refinement alone).

Corner-level errors (vs the exact projection) are reported too, for the single-pass detection
without intrinsics. Scenarios vary the board, noise, blur, distortion and number of views; the
first is the issue's set (7x5 / 10 mm / 7 mm / DICT_5X5_100, 20 views, 1280x720, sigma 2,
cx 652.3, cy 351.7, fx = fy = 1000 assumed). Undistorted sets are drawn by the independent
``render_board_warp``, distorted ones by ``BoardRenderer``.

    .venv/bin/python benchmarks/calib_ab.py --seeds 5 [--scenarios issue,rig] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from colibri_core.camera import CameraModel  # noqa: E402
from colibri_dock.calibration.board import BoardDetector, BoardSpec, opencv_charuco_bias_px  # noqa: E402
from colibri_dock.calibration.intrinsics import calibrate_intrinsics  # noqa: E402
from colibri_dock.calibration.synthetic import (  # noqa: E402
    BoardRenderer,
    RenderOptions,
    random_view_poses,
    render_board_warp,
)

RIG_DIST = (-0.085, 0.21, 0.0004, -0.0006, 0.0)


@dataclass
class Scenario:
    name: str
    board: str = "charuco:7x5:10:7:DICT_5X5_100"
    fx: float = 1000.0
    fy: float = 1000.0
    cx: float = 652.3
    cy: float = 351.7
    dist: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    views: int = 20
    noise: float = 2.0
    blur: float = 0.0
    board_width_px: float = 700.0
    tilt_max_rad: float = 0.75
    spread: float = 0.15
    notes: str = ""
    extra: dict = field(default_factory=dict)

    def camera(self) -> CameraModel:
        K = np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]])
        return CameraModel(K, 1280, 720, np.array(self.dist))


SCENARIOS = [
    Scenario("issue", notes="the issue's set"),
    Scenario("issue-blur", blur=1.2, notes="+ Gaussian blur 1.2 px"),
    Scenario("issue-8views", views=8, notes="8 views"),
    Scenario("issue-noise8", noise=8.0, notes="sigma 8 grey levels"),
    Scenario("issue-wide", board_width_px=1000, tilt_max_rad=1.0, spread=0.3,
             notes="board 1000 px wide, tilts to 57 deg, off-centre"),
    Scenario("small-squares", board="charuco:11x7:2.5:1.8:DICT_4X4_50", board_width_px=360,
             notes="11x7 board, ~33 px squares"),
    Scenario("rig", board="charuco:11x7:2.5:1.8:DICT_4X4_50", fx=1812.4, fy=1809.7, cx=646.2, cy=357.9,
             dist=RIG_DIST, blur=0.8, board_width_px=800, tilt_max_rad=0.6,
             notes="the rig camera (configs/camera.yaml) with its distortion, blur 0.8"),
    Scenario("strong-distortion", dist=(-0.3, 0.12, 0.001, -0.0008, 0.0), blur=0.8, board_width_px=900,
             spread=0.25, notes="k1 -0.3, k2 0.12, p1 0.001, p2 -0.0008, blur 0.8"),
]


def _render(sc: Scenario, seed: int) -> tuple[list[tuple[str, np.ndarray]], list[np.ndarray], CameraModel]:
    cam = sc.camera()
    spec = BoardSpec.parse(sc.board)
    rng = np.random.default_rng(seed)
    poses = random_view_poses(spec, cam, sc.views, rng, board_width_px=sc.board_width_px,
                              tilt_max_rad=sc.tilt_max_rad, spread=sc.spread)
    opts = RenderOptions(noise_sigma=sc.noise, blur_sigma_px=sc.blur)
    if cam.has_distortion:
        d_mid = cam.fx * spec.size_mm[0] / sc.board_width_px
        renderer = BoardRenderer(spec, cam, opts, distance_mm=d_mid)
        images = [(f"{i:03d}", renderer.render(T, rng)) for i, T in enumerate(poses)]
    else:
        images = [(f"{i:03d}", render_board_warp(spec, cam, T, opts, rng=rng)) for i, T in enumerate(poses)]
    return images, poses, cam


def _plain_opencv(images, spec: BoardSpec, size, shift: float):
    import cv2

    det = cv2.aruco.CharucoDetector(spec.make_board())
    obj, img = [], []
    for _, rgb in images:
        corners, ids, _, _ = det.detectBoard(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        if ids is None or len(ids) < 8:
            continue
        o, p = spec.make_board().matchImagePoints(corners, ids)
        obj.append(o)
        img.append((p - shift).astype(np.float32))
    rms, K, dist, _r, _t, std, _se, _pv = cv2.calibrateCameraExtended(obj, img, size, None, None)
    return {"K": K, "dist": np.ravel(dist)[:5], "rms": float(rms), "std": np.ravel(std)[:4], "views": len(obj)}


def _tool(images, spec: BoardSpec, corners: str, tangential: str = "auto"):
    res = calibrate_intrinsics(images, spec, corners=corners, tangential=tangential)
    return {"K": res.camera.K, "dist": res.camera.dist, "rms": float(res.rms_px), "std": np.ravel(res.std_K),
            "views": len(res.used)}


def _corner_errors(images, poses, cam: CameraModel, spec: BoardSpec) -> dict[str, dict]:
    out = {}
    for mode in ("opencv-shift", "subpix"):
        det = BoardDetector(spec, corners=mode)
        errs = []
        for (_, rgb), T in zip(images, poses, strict=True):
            d = det.detect(rgb)
            if len(d):
                errs.append(d.pixels - cam.project_T(T, det.object_points(d)))
        e = np.concatenate(errs)
        r = np.linalg.norm(e, axis=1)
        out[mode] = {"bias": e.mean(axis=0).tolist(), "rms": float(np.sqrt(np.mean(r ** 2))),
                     "p99": float(np.percentile(r, 99)), "n": int(len(r))}
    return out


def _errors(result: dict, cam: CameraModel) -> dict:
    K, Kt = result["K"], cam.K
    return {"dfx": float(K[0, 0] - Kt[0, 0]), "dfy": float(K[1, 1] - Kt[1, 1]), "dcx": float(K[0, 2] - Kt[0, 2]),
            "dcy": float(K[1, 2] - Kt[1, 2]), "std_cx": float(result["std"][2]), "std_cy": float(result["std"][3]),
            "std_fx": float(result["std"][0]), "p1": float(result["dist"][2]), "p2": float(result["dist"][3]),
            "dp1": float(result["dist"][2] - cam.dist[2]), "dp2": float(result["dist"][3] - cam.dist[3]),
            "rms": result["rms"], "views": result["views"]}


VARIANTS = ("opencv", "opencv-shift", "tool", "tool-tangential", "tool-shift")


def run_scenario(sc: Scenario, seeds: list[int]) -> dict:
    spec = BoardSpec.parse(sc.board)
    per_seed = []
    for seed in seeds:
        t0 = time.perf_counter()
        images, poses, cam = _render(sc, seed)
        t_render = time.perf_counter() - t0
        res = {"opencv": _plain_opencv(images, spec, cam.size, 0.0),
               "opencv-shift": _plain_opencv(images, spec, cam.size, opencv_charuco_bias_px()),
               "tool": _tool(images, spec, "subpix"), "tool-tangential": _tool(images, spec, "subpix", "estimate"),
               "tool-shift": _tool(images, spec, "opencv-shift")}
        row = {"seed": seed, "render_s": t_render, "corners": _corner_errors(images, poses, cam, spec),
               **{v: _errors(res[v], cam) for v in VARIANTS}}
        per_seed.append(row)
        print(f"  {sc.name} seed {seed}: " + "  ".join(
            f"{v} cx {row[v]['dcx']:+.2f} cy {row[v]['dcy']:+.2f} fx {row[v]['dfx']:+.2f}" for v in VARIANTS),
            flush=True)
    return {"scenario": sc.__dict__, "seeds": per_seed}


def _ms(values) -> str:
    a = np.asarray(values, float)
    return f"{a.mean():+.2f} ± {a.std(ddof=1) if len(a) > 1 else 0:.2f}"


def markdown(results: list[dict]) -> str:
    lines = ["| scenario | variant | fx err px | fy err px | cx err px | cy err px | mean \\|pp err\\| px "
             "| OpenCV's std cx / fx px | \\|p1\\|, \\|p2\\| x1e4 | RMS px |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        rows = r["seeds"]
        for v in VARIANTS:
            e = [row[v] for row in rows]
            pp = np.mean([np.hypot(x["dcx"], x["dcy"]) for x in e])
            lines.append(
                f"| {r['scenario']['name']} | {v} | {_ms([x['dfx'] for x in e])} | {_ms([x['dfy'] for x in e])} "
                f"| {_ms([x['dcx'] for x in e])} | {_ms([x['dcy'] for x in e])} | {pp:.2f} "
                f"| {np.mean([x['std_cx'] for x in e]):.2f} / {np.mean([x['std_fx'] for x in e]):.2f} "
                f"| {1e4 * np.mean([abs(x['dp1']) for x in e]):.1f}, {1e4 * np.mean([abs(x['dp2']) for x in e]):.1f} "
                f"| {np.mean([x['rms'] for x in e]):.3f} |")
    lines += ["", "| scenario | corners | bias u, v px | RMS px | p99 px |", "|---|---|---|---|---|"]
    for r in results:
        for mode in ("opencv-shift", "subpix"):
            c = [row["corners"][mode] for row in r["seeds"]]
            bias = np.mean([x["bias"] for x in c], axis=0)
            lines.append(f"| {r['scenario']['name']} | {mode} | {bias[0]:+.3f}, {bias[1]:+.3f} "
                         f"| {np.mean([x['rms'] for x in c]):.3f} | {np.mean([x['p99'] for x in c]):.3f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--scenarios", default=",".join(s.name for s in SCENARIOS))
    ap.add_argument("--json", type=Path, default=None, help="also write every per-seed figure here")
    args = ap.parse_args()
    wanted = args.scenarios.split(",")
    unknown = sorted(set(wanted) - {s.name for s in SCENARIOS})
    if unknown:
        ap.error(f"unknown scenario(s): {', '.join(unknown)}")
    t0 = time.perf_counter()
    results = [run_scenario(sc, list(range(args.seeds))) for sc in SCENARIOS if sc.name in wanted]
    print()
    print(markdown(results))
    print(f"\n{args.seeds} seed(s), {time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
