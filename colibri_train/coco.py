"""Hand-labelled real frames: COCO keypoint JSON (as CVAT and Label Studio export it) <-> the
dataset layout of CONVENTIONS.md.

Pixel convention. COCO coordinates are continuous with (0, 0) at the top-left **corner** of
the image (CVAT, Label Studio and pycocotools draw a point at (0.5, 0.5) in the centre of the
top-left pixel); ours put the centre of the top-left pixel at (0, 0). So by default
``tep_px = (x, y) - 0.5`` on import and ``(x, y) = tep_px + 0.5`` on export (``offset=0.5``).
Tools that store integer pixel indices (the original COCO keypoint annotations, Detectron2
adds 0.5 to them) need ``offset=0``.

Visibility: ``v = 0`` is "not labelled" (the frame is skipped, or imported as a negative
frame without a trocar with ``v0="negative"``, for tools that write v=0 for an absent point);
``v = 1`` (labelled, occluded) and ``v = 2`` (labelled, visible) give a labelled TEP.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.dataset import Dataset, DatasetError, DatasetWriter, FrameLabel, read_png
from colibri_core.heatmap import gaussian_heatmap

COCO_OFFSET = 0.5


def _load_json(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"{path}: annotation file not found")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        raise DatasetError(f"{path}: not a COCO file (no 'images' list)")
    if not isinstance(data.get("annotations", []), list) or not isinstance(data.get("categories", []), list):
        raise DatasetError(f"{path}: 'annotations' and 'categories' must be lists")
    return data


def _pick_category(data: dict, path: Path, category: str | None, keypoint: str | None) -> tuple[int, int, str]:
    cats = [c for c in data.get("categories", []) if isinstance(c, dict) and c.get("keypoints")]
    if category is not None:
        cats = [c for c in cats if c.get("name") == category]
        if not cats:
            raise DatasetError(f"{path}: no keypoint category named '{category}'")
    if not cats:
        raise DatasetError(f"{path}: no category with keypoints (export the labels as COCO keypoints)")
    if len(cats) > 1:
        names = ", ".join(str(c.get("name")) for c in cats)
        raise DatasetError(f"{path}: several keypoint categories ({names}); choose one with --category")
    cat = cats[0]
    names = [str(k) for k in cat["keypoints"]]
    if keypoint is None:
        if len(names) == 1:
            idx = 0
        elif "tep" in [n.lower() for n in names]:
            idx = [n.lower() for n in names].index("tep")
        else:
            raise DatasetError(f"{path}: category '{cat.get('name')}' has keypoints {names}; choose one with "
                               "--keypoint")
    else:
        if keypoint not in names:
            raise DatasetError(f"{path}: category '{cat.get('name')}' has no keypoint '{keypoint}' ({names})")
        idx = names.index(keypoint)
    return int(cat["id"]), idx, str(cat.get("name"))


def _find_image(images_dir: Path, file_name: str) -> Path:
    for cand in (images_dir / file_name, images_dir / Path(file_name).name):
        if cand.is_file():
            return cand
    raise DatasetError(f"{images_dir / file_name}: image file not found (from the COCO 'file_name')")


def _image_teps(im: dict, anns: list[dict], kp_idx: int, offset: float, ann_path: Path) -> tuple[list, bool]:
    """One image's labelled TEPs ``[(tep_px, visibility)]`` and whether an annotation said absent."""
    labelled, absent = [], False
    for a in anns:
        kps = a.get("keypoints") or []
        if len(kps) < 3 * (kp_idx + 1):
            raise DatasetError(f"{ann_path}: annotation {a.get('id')} has {len(kps) // 3} keypoints, "
                               f"expected at least {kp_idx + 1}")
        triple = kps[3 * kp_idx:3 * kp_idx + 3]
        if not all(isinstance(k, int | float) and not isinstance(k, bool) and np.isfinite(k) for k in triple):
            raise DatasetError(f"{ann_path}: annotation {a.get('id')} (image {im['id']}): keypoint "
                               f"[x, y, v] must be finite numbers, got {triple!r}")
        x, y, v = (float(k) for k in triple)
        if int(v) in (1, 2):
            labelled.append((np.array([x - offset, y - offset]), int(v)))
        else:
            absent = True
    if len(labelled) > 1:
        raise DatasetError(f"{ann_path}: image {im['id']} ('{im.get('file_name')}') has {len(labelled)} "
                           "labelled TEPs; label only the docking target (one per image)")
    return labelled, absent


def _frame_plan(data: dict, ann_path: Path, cat_id: int, kp_idx: int, cat_name: str, offset: float, v0: str,
                unannotated: str) -> tuple[list[tuple[dict, np.ndarray | None, int | None]], int]:
    """``([(image, tep_px or None, visibility)] in image-id order, images skipped)``."""
    by_image: dict[int, list[dict]] = {}
    for a in data.get("annotations", []):
        if isinstance(a, dict) and a.get("category_id") == cat_id:
            by_image.setdefault(a.get("image_id"), []).append(a)
    images = sorted((im for im in data["images"] if isinstance(im, dict) and "id" in im), key=lambda im: im["id"])
    if not images:
        raise DatasetError(f"{ann_path}: no images listed")
    plan: list[tuple[dict, np.ndarray | None, int | None]] = []
    skipped = 0
    for im in images:
        labelled, absent = _image_teps(im, by_image.get(im["id"], []), kp_idx, offset, ann_path)
        if labelled:
            plan.append((im, labelled[0][0], labelled[0][1]))
        elif (absent and v0 == "negative") or (not absent and unannotated == "negative"):
            plan.append((im, None, 0))
        else:
            skipped += 1
    if not any(p[1] is not None for p in plan):
        raise DatasetError(f"{ann_path}: no labelled '{cat_name}' keypoints (all v=0 or no annotations)")
    return plan, skipped


def _plan_size(plan: list, ann_path: Path, offset: float) -> tuple[int, int]:
    """The images' one size; every labelled TEP inside it."""
    sizes = {(int(im.get("width", 0)), int(im.get("height", 0))) for im, _, _ in plan}
    if len(sizes) != 1 or (0, 0) in sizes:
        listed = ", ".join(f"{w}x{h}" for w, h in sorted(sizes))
        raise DatasetError(f"{ann_path}: images must all have one size with width/height given, found {listed}")
    W, H = next(iter(sizes))
    for im, tep, _ in plan:
        if tep is not None and not (-0.5 <= tep[0] <= W - 0.5 and -0.5 <= tep[1] <= H - 0.5):
            raise DatasetError(f"{ann_path}: image {im['id']} ('{im.get('file_name')}'): the labelled TEP "
                               f"({tep[0] + offset:g}, {tep[1] + offset:g}) is outside the {W}x{H} image")
    return W, H


def _import_camera(camera: str | Path | None, W: int, H: int) -> tuple[CameraModel, bool]:
    """``(camera model, nominal)``: the calibration file's (of the images' size), else f = 1.4 W."""
    if camera is not None:
        cam = CameraModel.from_yaml(camera)
        if (cam.width, cam.height) != (W, H):
            raise DatasetError(f"{camera}: camera is {cam.width}x{cam.height}, the images are {W}x{H}")
        return cam, False
    f = 1.4 * W
    return CameraModel(np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]), W, H), True


def import_coco(annotations: str | Path, images_dir: str | Path, out: str | Path, *, offset: float = COCO_OFFSET,
                category: str | None = None, keypoint: str | None = None, v0: str = "skip",
                unannotated: str = "skip", camera: str | Path | None = None, heatmaps: bool = True,
                sigma: float = 1.0, radius: float = 15.0, resume: bool = False) -> dict:
    """Convert COCO keypoints to a dataset folder; returns a summary (frames, labelled, negatives,
    skipped). Frame ids follow the COCO image ids' order. One-line :class:`DatasetError` on bad input."""
    if v0 not in ("skip", "negative") or unannotated not in ("skip", "negative"):
        raise ValueError("v0 / unannotated must be 'skip' or 'negative'")
    ann_path, images_dir, out = Path(annotations), Path(images_dir), Path(out)
    data = _load_json(ann_path)
    if not images_dir.is_dir():
        raise DatasetError(f"{images_dir}: images folder not found")
    cat_id, kp_idx, cat_name = _pick_category(data, ann_path, category, keypoint)
    plan, skipped = _frame_plan(data, ann_path, cat_id, kp_idx, cat_name, offset, v0, unannotated)
    W, H = _plan_size(plan, ann_path, offset)
    cam, nominal = _import_camera(camera, W, H)
    digest = hashlib.sha256(ann_path.read_bytes()).hexdigest()
    meta = {"generator": "colibri-train import-coco", "seed": None, "camera": cam.to_dict(),
            "camera_nominal": nominal,
            "source": {"coco": str(ann_path.resolve()), "sha256": digest, "images_dir": str(images_dir.resolve()),
                       "category": cat_name, "keypoint_index": kp_idx, "offset_px": offset, "v0": v0,
                       "unannotated": unannotated},
            "heatmap": {"sigma": sigma, "radius": radius} if heatmaps else None}
    writer = DatasetWriter(out, meta, identity_keys=("source",), resume=resume)
    done = writer.done_ids()
    for fid, (im, tep, vis) in enumerate(plan):
        if fid in done:
            continue
        src = _find_image(images_dir, str(im.get("file_name", "")))
        rgb = read_png(src)
        if (rgb.shape[1], rgb.shape[0]) != (W, H):
            raise DatasetError(f"{src}: image is {rgb.shape[1]}x{rgb.shape[0]}, the COCO file says {W}x{H}")
        label = FrameLabel(frame_id=fid, files={}, tep_px=None if tep is None else [float(tep[0]), float(tep[1])],
                           tep_visible=tep is not None,
                           params={"source": "coco", "coco_image_id": im["id"], "file_name": im.get("file_name"),
                                   "coco_visibility": vis, "labelled": True})
        hm = gaussian_heatmap(W, H, tep, sigma=sigma, radius=radius) if heatmaps else None
        writer.write_frame(label, image=rgb, heatmap=hm)
    writer.update_meta(frame_count=len(plan))
    n_lab = sum(tep is not None for _, tep, _ in plan)
    return {"frames": len(plan), "labelled": n_lab, "negatives": len(plan) - n_lab, "skipped": skipped,
            "size": [W, H], "camera_nominal": nominal}


def export_coco(dataset: str | Path, out_json: str | Path, *, offset: float = COCO_OFFSET,
                box_half_px: float = 16.0) -> dict:
    """Write a dataset's TEP labels as COCO keypoints (category 'trocar', keypoint 'tep'); frames
    without a visible TEP get v=0. ``file_name`` is relative to the dataset folder."""
    ds = Dataset(dataset)
    images, anns = [], []
    W, H = ds.camera.width, ds.camera.height
    for lab in ds.labels:
        if "image" not in lab.files:
            continue
        images.append({"id": lab.frame_id + 1, "file_name": lab.files["image"], "width": W, "height": H})
        if lab.tep_visible and lab.tep_px is not None:
            x, y = lab.tep_px[0] + offset, lab.tep_px[1] + offset
            kps, n = [x, y, 2], 1
            bbox = [x - box_half_px, y - box_half_px, 2 * box_half_px, 2 * box_half_px]
        else:
            kps, n, bbox = [0, 0, 0], 0, [0, 0, 0, 0]
        anns.append({"id": len(anns) + 1, "image_id": lab.frame_id + 1, "category_id": 1, "keypoints": kps,
                     "num_keypoints": n, "bbox": bbox, "area": bbox[2] * bbox[3], "iscrowd": 0})
    coco = {"info": {"description": f"ColibriDoc TEP labels of {ds.root}", "offset_px": offset},
            "images": images, "annotations": anns,
            "categories": [{"id": 1, "name": "trocar", "supercategory": "instrument", "keypoints": ["tep"],
                            "skeleton": []}]}
    from colibri_core.dataset import atomic_write_json

    atomic_write_json(Path(out_json), coco)
    return {"images": len(images), "annotations": len(anns)}
