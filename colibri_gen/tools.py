"""Dataset tools without Blender: contact-sheet preview, verification, BOP export, merge."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from colibri_core.dataset import (
    Dataset,
    DatasetError,
    FrameLabel,
    append_label,
    atomic_write_json,
    iter_label_lines,
    label_problems,
    load_meta,
    read_exr,
    read_labels,
    read_png,
    write_png,
)

# ----------------------------------------------------------------------------- preview


def draw_label(img: np.ndarray, label: FrameLabel, camera, axis_len_mm: float = 3.0) -> np.ndarray:
    """The TEP cross (green visible / red not) and the projected trocar axis (yellow), drawn by
    :mod:`colibri_core.overlay` (the same markers as the docking view and the eval plots)."""
    from colibri_core import overlay

    out = np.ascontiguousarray(img.copy())
    if label.R_cam_trocar is not None and label.t_cam_trocar_mm is not None:
        T = np.eye(4)
        T[:3, :3] = np.asarray(label.R_cam_trocar)
        T[:3, 3] = label.t_cam_trocar_mm
        overlay.draw_axis(out, overlay.axis_polyline(camera, T, axis_len_mm), thickness=1, arrow=False)
    if label.tep_px is not None:
        overlay.draw_tep(out, label.tep_px, overlay.TEP_SEEN if label.tep_visible else overlay.TEP_HIDDEN,
                         thickness=1)
    return out


def contact_sheet(root: str | Path, out: str | Path, count: int = 16, cols: int = 4, tile_width: int = 320) -> int:
    """Write a PNG grid of the first ``count`` frames with their labels drawn; returns frames shown."""
    import cv2

    ds = Dataset(root)
    labels = ds.labels[:count]
    if not labels:
        raise DatasetError(f"{root}: the dataset has no frame")
    for lab in labels:  # every frame checked before anything is drawn or written
        problems = label_problems(lab, ds.camera)
        if problems:
            raise DatasetError(f"{ds.root / 'labels.jsonl'}: frame {lab.frame_id}: {problems[0]}")
    tiles = []
    for lab in labels:
        img = draw_label(ds.image(lab), lab, ds.camera)
        h = int(round(img.shape[0] * tile_width / img.shape[1]))
        tile = cv2.resize(img, (tile_width, h), interpolation=cv2.INTER_AREA)
        txt = f"{lab.frame_id:06d} {'vis' if lab.tep_visible else 'NOT vis'}"
        cv2.putText(tile, txt, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    rows = []
    for i in range(0, len(tiles), cols):
        row = tiles[i:i + cols]
        row += [np.zeros_like(tiles[0])] * (cols - len(row))
        rows.append(np.hstack(row))
    write_png(Path(out), np.vstack(rows))
    return len(tiles)


# ----------------------------------------------------------------------------- verify


def expected_frame_ids(meta: dict) -> list[int] | None:
    run = meta.get("run") or {}
    ids = run.get("frame_ids")
    return None if ids is None else [int(i) for i in ids]


def _label_line_problems(root: Path, bad) -> dict[int, int]:
    """Report the ``labels.jsonl`` lines that are no label; returns how often each frame id appears
    (ids that are no whole number count as -1)."""
    seen: dict[int, int] = {}
    for lineno, obj, _ in iter_label_lines(root / "labels.jsonl"):
        if obj is None:
            bad("labels", f"labels.jsonl line {lineno}: not a JSON object")
            continue
        try:
            FrameLabel.from_dict(obj, f"line {lineno}")
        except DatasetError as exc:
            bad("labels", str(exc))
        if isinstance(obj, dict) and "frame_id" in obj:
            fid_raw = obj["frame_id"]
            whole = isinstance(fid_raw, int | float) and not isinstance(fid_raw, bool) and np.isfinite(fid_raw) \
                and float(fid_raw).is_integer()
            with_id = int(fid_raw) if whole else -1
            seen[with_id] = seen.get(with_id, 0) + 1
    return seen


def _file_problems(root: Path, lab: FrameLabel, cam, sigma: float, values_ok: bool, bad) -> None:
    """Each of a frame's files: readable, of the camera's size, and consistent with the label."""
    fid = lab.frame_id
    for kind, rel in lab.files.items():
        p = root / rel
        try:
            arr = read_png(p, rgb=(kind == "image")) if p.suffix == ".png" else read_exr(p)
        except DatasetError as exc:
            bad(fid, f"{kind}: {exc}")
            continue
        if arr.shape[:2] != (cam.height, cam.width):
            bad(fid, f"{kind}: size {arr.shape[1]}x{arr.shape[0]} != camera {cam.width}x{cam.height}")
            continue
        if kind == "heatmap" and values_ok:
            _check_heatmap(arr, lab, sigma, lambda m, f=fid: bad(f, m))
        if kind == "depth" and (not np.all(np.isfinite(arr)) or arr.min() < 0):
            bad(fid, "depth: values must be finite and >= 0")
        if kind == "mask" and lab.tep_visible and lab.tep_px is not None and values_ok:
            u, v = (int(np.clip(np.rint(x), 0, n - 1)) for x, n in zip(lab.tep_px, (cam.width, cam.height),
                                                                         strict=True))
            if arr[max(0, v - 1):v + 2, max(0, u - 1):u + 2].max() == 0:
                bad(fid, "mask: no trocar pixel at the visible TEP")


def _pose_problems(lab: FrameLabel, cam, tol_px: float, bad) -> None:
    """The pose fields: a rotation, its axis, in front of the camera, projecting onto ``tep_px``."""
    fid = lab.frame_id
    R = np.asarray(lab.R_cam_trocar, float)
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1) < 1e-6):
        bad(fid, "R_cam_trocar is not a rotation (orthonormal, det +1)")
    if not np.allclose(np.asarray(lab.axis_cam), R[:, 2], atol=1e-6):
        bad(fid, "axis_cam != R_cam_trocar[:, 2]")
    t = np.asarray(lab.t_cam_trocar_mm, float)
    if t[2] <= 0:
        bad(fid, "t_cam_trocar_mm is behind the camera")
        return
    uv = cam.project(t)[0]
    err = float(np.hypot(*(uv - np.asarray(lab.tep_px))))
    if not err <= tol_px:
        bad(fid, f"tep_px is {err:.4f} px from the projection of t_cam_trocar_mm")


def verify_dataset(root: str | Path, tol_px: float = 1e-3) -> dict[int | str, list[str]]:
    """Problems per frame id (or ``'labels'``/``'dataset'``); empty when the dataset is sound."""
    root = Path(root)
    problems: dict[int | str, list[str]] = {}

    def bad(key, msg):
        problems.setdefault(key, []).append(msg)

    meta = load_meta(root)
    ds = Dataset(root)
    cam = ds.camera
    outputs = (meta.get("config") or {}).get("outputs") or {}
    sigma = float(outputs.get("heatmap_sigma_px", 1.0))
    seen = _label_line_problems(root, bad)
    for fid, n in seen.items():
        if n > 1:
            bad(fid, f"label appears {n} times")
    expected = expected_frame_ids(meta)
    if expected is not None:
        for fid in sorted(set(expected) - set(seen)):
            bad(fid, "frame missing (no label)")
    for lab in ds.labels:
        value_problems = label_problems(lab, cam)  # non-finite / out-of-image values: reported, not checked further
        for msg in value_problems:
            bad(lab.frame_id, msg)
        _file_problems(root, lab, cam, sigma, not value_problems, bad)
        if "image" not in lab.files:
            bad(lab.frame_id, "no image file in the label")
        if lab.R_cam_trocar is None or lab.t_cam_trocar_mm is None or lab.axis_cam is None or lab.tep_px is None:
            bad(lab.frame_id, "pose fields missing")
        elif not value_problems:
            _pose_problems(lab, cam, tol_px, bad)
    return problems


def _check_heatmap(hm: np.ndarray, lab: FrameLabel, sigma: float, bad) -> None:
    if not lab.tep_visible or lab.tep_px is None:
        if hm.max() > 0:
            bad("heatmap: non-zero although the TEP is not visible")
        return
    v, u = np.unravel_index(int(np.argmax(hm)), hm.shape)
    tu, tv = lab.tep_px
    if abs(u - tu) > 0.5 + 1e-6 or abs(v - tv) > 0.5 + 1e-6:
        bad(f"heatmap: peak at ({u}, {v}), not at the TEP ({tu:.2f}, {tv:.2f})")
        return
    expected = np.exp(-((u - tu) ** 2 + (v - tv) ** 2) / (2 * sigma * sigma))
    if abs(float(hm[v, u]) - expected) > 1e-3:
        bad(f"heatmap: peak value {hm[v, u]:.4f} != {expected:.4f} for the sub-pixel TEP")


# ----------------------------------------------------------------------------- BOP export


def trocar_model_mesh(meta: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """The dataset's procedural trocar as a triangle mesh in its own frame (mm), rebuilt from the
    geometry recorded in ``dataset.json`` (the builder's own profiles); None for a user model."""
    from blender_assets.trocar_profile import trocar_mesh
    from colibri_core.schemas import TrocarEyeConfig

    model = meta.get("trocar_model") or {}
    cfg_models = ((meta.get("config") or {}).get("models") or {})
    if cfg_models.get("trocar") is not None or "geometry" not in model:
        return None
    geo = TrocarEyeConfig.model_validate(model["geometry"])
    return trocar_mesh(geo.trocar)


def rasterize_mesh(camera, T_cam_model: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Occlusion-free silhouette (uint8 0/255) of a mesh at ``T_cam_model`` through ``camera``
    (with its distortion, as the images); triangles with a vertex closer than 1 mm are skipped."""
    import cv2

    mask = np.zeros((camera.height, camera.width), np.uint8)
    p_cam = vertices @ T_cam_model[:3, :3].T + T_cam_model[:3, 3]
    front = p_cam[:, 2] > 1.0
    uv = np.full((len(vertices), 2), np.nan)
    if front.any():
        uv[front] = camera.project(p_cam[front])
    shift = 4
    pts = np.rint(uv * (1 << shift))
    W, H = camera.width, camera.height
    for tri in triangles:
        if not front[tri].all():
            continue
        q = pts[tri]
        if (q[:, 0].max() < 0 or q[:, 1].max() < 0 or q[:, 0].min() > (W << shift)
                or q[:, 1].min() > (H << shift)):
            continue
        cv2.fillConvexPoly(mask, q.astype(np.int32), 255, cv2.LINE_8, shift)
    return mask


def _bbox(mask: np.ndarray) -> tuple[list[int], int]:
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return [-1, -1, -1, -1], 0
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)], int(len(xs))


def export_bop(root: str | Path, out: str | Path, split: str = "train_pbr", depth_scale: float = 0.01) -> int:
    """BOP layout: ``models/obj_000001.ply`` + ``models/models_info.json`` (also at the top level)
    and ``<split>/000000/{scene_camera,scene_gt,scene_gt_info}.json`` with ``rgb/``, ``depth/``
    (uint16 PNG, ``depth_scale`` mm per unit), ``mask/`` (occlusion-free silhouette, rasterized
    from the model at the labelled pose) and ``mask_visib/`` (the rendered trocar mask).

    BOP has no lens distortion; the intrinsics are written as they are (the images keep theirs).
    For a user trocar model no PLY is written and ``px_count_all``/``bbox_obj`` fall back to the
    visible values.
    """
    import cv2

    from blender_assets.trocar_profile import model_info, write_ply

    ds = Dataset(root)
    meta = ds.meta
    out = Path(out)
    scene = out / split / "000000"
    if scene.exists() and any(scene.iterdir()):
        raise DatasetError(f"{scene}: BOP scene folder is not empty; choose another OUT")
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene / sub).mkdir(parents=True, exist_ok=True)
    symmetry = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    mesh = trocar_model_mesh(meta)
    if mesh is not None:
        write_ply(out / "models" / "obj_000001.ply", *mesh)
        info1 = {**model_info(mesh[0]), **symmetry}
    else:  # a user model: extent of the declared geometry's bounding cylinder
        geo = (meta.get("trocar_model") or {}).get("geometry", {}).get("trocar", {})
        r = float(geo.get("collar_diameter_mm", 2.6)) / 2
        h = (float(geo.get("hub_height_mm", 1.1)) + float(geo.get("collar_height_mm", 0.25))
             + float(geo.get("cannula_length_mm", 3.6)))
        info1 = {"diameter": float(np.hypot(2 * r, h)), "min_x": -r, "min_y": -r, "min_z": -h, "size_x": 2 * r,
                 "size_y": 2 * r, "size_z": h, **symmetry}
    atomic_write_json(out / "models" / "models_info.json", {"1": info1})
    atomic_write_json(out / "models_info.json", {"1": info1})
    K = ds.camera.K
    scene_camera, scene_gt, scene_gt_info = {}, {}, {}
    for lab in ds.labels:
        key = str(lab.frame_id)
        stem = f"{lab.frame_id:06d}"
        R = np.asarray(lab.R_cam_trocar, float)
        t = np.asarray(lab.t_cam_trocar_mm, float)
        scene_camera[key] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": depth_scale}
        scene_gt[key] = [{"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": 1}]
        shutil.copyfile(ds.path(lab, "image"), scene / "rgb" / f"{stem}.png")
        info = {"bbox_obj": [-1, -1, -1, -1], "bbox_visib": [-1, -1, -1, -1], "px_count_all": 0,
                "px_count_valid": 0, "px_count_visib": 0, "visib_fract": 0.0}
        m_all = None
        if mesh is not None:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            m_all = rasterize_mesh(ds.camera, T, *mesh)
            write_png(scene / "mask" / f"{stem}_000000.png", m_all)
            info["bbox_obj"], info["px_count_all"] = _bbox(m_all)
        if "mask" in lab.files:
            m_vis = ds.mask(lab)
            shutil.copyfile(ds.path(lab, "mask"), scene / "mask_visib" / f"{stem}_000000.png")
            info["bbox_visib"], info["px_count_visib"] = _bbox(m_vis)
            if m_all is None:  # no model to rasterize: 'all' is the visible extent
                info["bbox_obj"], info["px_count_all"] = info["bbox_visib"], info["px_count_visib"]
                m_all = m_vis
            if info["px_count_all"]:
                info["visib_fract"] = float(min(1.0, info["px_count_visib"] / info["px_count_all"]))
        if "depth" in lab.files:
            d = ds.depth(lab)
            d16 = np.clip(np.rint(d / depth_scale), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(scene / "depth" / f"{stem}.png"), d16)
            if m_all is not None:
                info["px_count_valid"] = int(((m_all > 0) & (d > 0)).sum())
        scene_gt_info[key] = [info]
    atomic_write_json(scene / "scene_camera.json", scene_camera)
    atomic_write_json(scene / "scene_gt.json", scene_gt)
    atomic_write_json(scene / "scene_gt_info.json", scene_gt_info)
    return len(ds.labels)


# ----------------------------------------------------------------------------- merge


def merge_datasets(out: str | Path, sources: list[str | Path]) -> int:
    """Merge shard folders of ONE dataset (same identity) into ``out`` (copies files, labels in id order)."""
    from colibri_gen.pipeline import IDENTITY_KEYS

    metas = [load_meta(Path(s)) for s in sources]
    for s, m in zip(sources[1:], metas[1:], strict=True):
        for k in IDENTITY_KEYS:
            if json.dumps(m.get(k), sort_keys=True) != json.dumps(metas[0].get(k), sort_keys=True):
                raise DatasetError(f"{s}: is not a shard of the same dataset as {sources[0]} ('{k}' differs)")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise DatasetError(f"{out}: merge target must be a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)
    labels: dict[int, tuple[Path, FrameLabel]] = {}
    for s in sources:
        for lab in read_labels(Path(s)):
            labels.setdefault(lab.frame_id, (Path(s), lab))
    for fid in sorted(labels):
        src, lab = labels[fid]
        for rel in lab.files.values():
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / rel, out / rel)
        append_label(out / "labels.jsonl", lab)
    meta = dict(metas[0])
    ids = sorted({i for m in metas for i in (expected_frame_ids(m) or [])})
    meta["run"] = {**(meta.get("run") or {}), "frame_ids": ids or sorted(labels),
                   "merged_from": [str(s) for s in sources]}
    atomic_write_json(out / "dataset.json", meta)
    return len(labels)
