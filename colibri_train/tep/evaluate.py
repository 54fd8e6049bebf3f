"""``colibri-train eval tep``: detector accuracy on a labelled dataset, per decoder."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from colibri_infer.decode import DecoderSettings, decode
from colibri_infer.temporal import TepTemporalFilter
from colibri_infer.tep_detector import TepDetector
from colibri_train.data import collect_frames, read_rgb, tep_target_px
from colibri_train.tep.metrics import tep_errors, tep_metrics

DECODER_VARIANTS = {
    "subpixel": {"decoder": "subpixel", "method": "dark"},
    "centroid": {"decoder": "subpixel", "method": "centroid"},
    "paper": {"decoder": "paper"},
}


def evaluate_tep(ckpt: str | Path, data: Sequence[str | Path], decoders: Sequence[str] = ("subpixel", "paper"),
                 device: str = "cpu", coarse_to_fine: bool | None = False, temporal: bool = False,
                 max_frames: int | None = None, progress: bool = False,
                 crop_size: tuple[int, int] | None = None, coarse_fallback: bool = False) -> dict:
    """Metrics per decoder (``{"decoders": {name: metrics}, "frames": [...]}``); with ``temporal``
    also the paper's 7-frame filter over the frames in id order (per dataset folder)."""
    for d in decoders:
        if d not in DECODER_VARIANTS:
            raise ValueError(f"decoder '{d}': expected one of {', '.join(DECODER_VARIANTS)}")
    kw: dict = {"crop_size": tuple(crop_size)} if crop_size else {}
    if coarse_fallback:
        kw["coarse_fallback"] = True
    if Path(ckpt).is_dir():   # an export folder (e.g. the shipped models): its ONNX model and settings
        det = TepDetector.from_export(ckpt, decoder=None, coarse_to_fine=coarse_to_fine, **kw)
    else:
        det = TepDetector.from_checkpoint(ckpt, device=device, decoder=None, coarse_to_fine=coarse_to_fine, **kw)
    records = collect_frames(data, require="tep")
    if max_frames:
        records = records[:max_frames]
    base = det.decoder.to_dict()
    settings = {d: DecoderSettings.from_dict({**base, **DECODER_VARIANTS[d]}) for d in decoders}
    preds: dict[str, list] = {d: [] for d in decoders}
    gts: list = []
    frames = []
    size = records[0].size
    iterator = records
    if progress:
        from rich.progress import track

        iterator = track(records, description="eval tep")
    for rec in iterator:
        if det.expected_size is not None and rec.size != det.expected_size:
            from colibri_core.dataset import DatasetError

            raise DatasetError(f"{rec.dataset.root}: images are {rec.size[0]}x{rec.size[1]}, the checkpoint was "
                               f"trained on {det.expected_size[0]}x{det.expected_size[1]} frames")
        img = read_rgb(rec)
        gt = tep_target_px(rec.label, img.shape[1], img.shape[0])
        res = det(img)
        gts.append(gt)
        row = {"dataset": str(rec.dataset.root), "frame_id": rec.frame_id,
               "gt_px": None if gt is None else [float(x) for x in gt], "confidence": float(res.confidence)}
        for d, s in settings.items():
            p, _ = decode(res.heatmap, s)
            preds[d].append(p)
            row[f"{d}_px"] = None if p is None else [float(x) for x in p]
        frames.append(row)
    out: dict = {"checkpoint": str(ckpt), "data": [str(d) for d in data], "image_size": list(size),
                 "coarse_to_fine": coarse_to_fine, "decoders": {}, "frames": frames}
    if coarse_to_fine:
        out["coarse_scale"] = float(det.coarse_scale)
        out["crop_size"] = [int(x) for x in getattr(det, "crop_size", (0, 0))]
        out["coarse_fallback"] = bool(coarse_fallback)
    for d in decoders:
        out["decoders"][d] = tep_metrics(preds[d], gts, size)
        if temporal:
            filtered = []
            for root in dict.fromkeys(r["dataset"] for r in frames):
                idx = [i for i, r in enumerate(frames) if r["dataset"] == root]
                filt = TepTemporalFilter()
                filtered.extend((i, filt.update(preds[d][i])) for i in idx)
            filtered.sort()
            out["decoders"][f"{d}+temporal7"] = tep_metrics([p for _, p in filtered], gts, size)
    return out


def offsets_and_errors(result: dict, decoder: str) -> tuple[np.ndarray, np.ndarray]:
    preds = [None if r.get(f"{decoder}_px") is None else np.array(r[f"{decoder}_px"]) for r in result["frames"]]
    gts = [None if r["gt_px"] is None else np.array(r["gt_px"]) for r in result["frames"]]
    offs, _, _ = tep_errors(preds, gts)
    return offs, np.linalg.norm(offs, axis=1)
