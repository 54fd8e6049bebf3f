"""``colibri-train extract-frames``: frames of a rig video, for hand labelling.

Writes ``OUT/images/<video stem>_<frame index:06d>.png`` (every N-th frame, RGB PNG),
``OUT/frames.jsonl`` (one line per written frame: file, video, frame index, time in s) and
``OUT/coco_template.json`` (COCO images + a 'trocar' category with the single keypoint 'tep',
no annotations) that CVAT / Label Studio can import; their COCO keypoint export then goes
through ``colibri-train import-coco``. Re-running continues: frames already written are kept.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from colibri_core.dataset import DatasetError, atomic_write_json, write_png


def extract_frames(video: str | Path, out: str | Path, every: int = 10, start: int = 0,
                   max_frames: int | None = None) -> dict:
    """Extract frames ``start, start + every, ...``; returns ``{"written", "kept", "frames", "size"}``."""
    import cv2

    video, out = Path(video), Path(out)
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    if not video.is_file():
        raise DatasetError(f"{video}: video file not found")
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise DatasetError(f"{video}: not a video OpenCV can read")
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    img_dir = out / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    index_path = out / "frames.jsonl"
    known = {}
    if index_path.is_file():
        for line in index_path.read_text(encoding="utf-8").splitlines():
            try:
                row = json.loads(line)
                known[row["file"]] = row
            except (json.JSONDecodeError, KeyError, TypeError):
                continue
    written = kept = 0
    size = None
    idx = -1
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            idx += 1
            if idx < start or (idx - start) % every:
                continue
            if max_frames is not None and written + kept >= max_frames:
                break
            rel = f"images/{video.stem}_{idx:06d}.png"
            size = (bgr.shape[1], bgr.shape[0])
            if rel in known and (out / rel).is_file():
                kept += 1
                continue
            write_png(out / rel, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            row = {"file": rel, "video": str(video), "frame_index": idx,
                   "time_s": (idx / fps) if fps > 0 else None, "width": size[0], "height": size[1]}
            fd = os.open(str(index_path), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                os.write(fd, (json.dumps(row) + "\n").encode())
            finally:
                os.close(fd)
            known[rel] = row
            written += 1
    finally:
        cap.release()
    if idx < 0:
        raise DatasetError(f"{video}: no frame could be decoded")
    rows = sorted(known.values(), key=lambda r: (r["video"], r["frame_index"]))
    template = {"images": [{"id": i + 1, "file_name": r["file"], "width": r["width"], "height": r["height"]}
                           for i, r in enumerate(rows)],
                "annotations": [],
                "categories": [{"id": 1, "name": "trocar", "supercategory": "instrument", "keypoints": ["tep"],
                                "skeleton": []}]}
    atomic_write_json(out / "coco_template.json", template)
    return {"written": written, "kept": kept, "frames": len(rows), "size": list(size) if size else None,
            "video_frames_read": idx + 1}
