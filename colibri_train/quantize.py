"""``colibri-train quantize``: an int8 runtime file for an export's axis regressor (issue 13's rate).

The export's ``pose.onnx`` stays as it is: the reference weights (``--init`` reads them back). Beside
it, ``pose_int8.onnx`` is the same network with ONNX Runtime's static int8 quantization (QDQ,
per-channel int8 weights, uint8 activations, ranges calibrated on crops of labelled frames at
their TEP, the runtime's crop). The stem convolution (it sees the raw normalised pixels) and the
MLP head stay fp32: quantized as well they moved the axis by 1.1 deg median, up to 7.7 deg, on
render crops; kept they move it 0.1 / 0.4 deg (2-core machine, 2026-12-18). The file is measured
against the reference on held-out crops and refused beyond ``max_axis_diff_deg``; ``models.json``
gets a ``pose_int8`` section (the measurement, the calibration data, the reference's sha256) and
the card is rewritten. The runtime loads it where ``perception.learned.pose_precision`` allows
(``auto``: the int8 file where the export has one, checked against its recorded reference).

Needs ``onnx`` (the ``[train]`` extra) and ``onnxruntime.quantization``.
"""

from __future__ import annotations

import datetime as dt
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colibri_infer.axis_regressor import INT8_KEY

INT8_FILE = "pose_int8.onnx"
MIN_FRAMES = 4   # calibration and check crops at the least (use dozens: the default is 48)


@dataclass
class QuantizeOptions:
    """What ``colibri-train quantize`` does (one object for :func:`quantize_pose`)."""

    models: Path                                   # the export folder (e.g. models/)
    data: list[Path] = field(default_factory=list)  # labelled frames: calibration, then the check
    check_data: list[Path] = field(default_factory=list)   # held-out check frames (default: --data's other half)
    frames: int = 48                               # calibration crops (and check crops)
    max_axis_diff_deg: float = 1.0                 # refuse when the int8 axis moves further on a check crop
    max_total_mb: float | None = None              # refuse a folder that would grow past this


def fp32_graph(model_bytes: bytes):
    """The ONNX model with its fp16-stored initializers (``store_fp16``'s ``Cast`` nodes) as fp32
    initializers, so that the quantizer sees plain float weights."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load_from_string(model_bytes)
    inits = {t.name: t for t in m.graph.initializer}
    nodes, fp16_names = [], set()
    for n in m.graph.node:
        src = inits.get(n.input[0]) if n.op_type == "Cast" and n.input else None
        if src is not None and src.data_type == onnx.TensorProto.FLOAT16:
            m.graph.initializer.append(numpy_helper.from_array(numpy_helper.to_array(src).astype(np.float32),
                                                               n.output[0]))
            fp16_names.add(src.name)
        else:
            nodes.append(n)
    del m.graph.node[:]
    m.graph.node.extend(nodes)
    kept = [t for t in m.graph.initializer if t.name not in fp16_names]
    del m.graph.initializer[:]
    m.graph.initializer.extend(kept)
    return m


def fp32_nodes(model) -> list[str]:
    """The nodes kept in fp32: the first convolution and every ``Gemm`` (the MLP head)."""
    convs = [n.name for n in model.graph.node if n.op_type == "Conv"]
    return convs[:1] + [n.name for n in model.graph.node if n.op_type == "Gemm"]


def _crops(regressor, records: list) -> list[np.ndarray]:
    """The runtime's network input (1, 3, N, N) of each record, cropped at its labelled TEP."""
    from colibri_train.data import read_rgb

    return [regressor.prepare(read_rgb(rec), np.asarray(rec.label.tep_px, float), rec.dataset.camera)[0][:1]
            for rec in records]


def _split(opts: QuantizeOptions) -> tuple[list, list]:
    """(calibration records, check records), each at most ``opts.frames``; one line when too few."""
    from colibri_train.data import collect_frames
    from colibri_train.export import ExportError

    calib = collect_frames(opts.data, require="axis")
    if opts.check_data:
        check = collect_frames(opts.check_data, require="axis")
    else:   # every other frame of --data
        calib, check = calib[0::2], calib[1::2]
    if len(calib) < MIN_FRAMES or len(check) < MIN_FRAMES:
        where = ", ".join(map(str, opts.data + opts.check_data))
        raise ExportError(f"quantize: needs at least {MIN_FRAMES} calibration and {MIN_FRAMES} check frames with an "
                          f"axis label (got {len(calib)} and {len(check)} from {where})")
    step = max(1, len(calib) // opts.frames)
    return calib[::step][:opts.frames], check[::max(1, len(check) // opts.frames)][:opts.frames]


def _quantize(reference: bytes, crops: list[np.ndarray], input_name: str) -> tuple[bytes, list[str]]:
    """Static int8 QDQ quantization of ``reference`` calibrated on ``crops``: (the file's bytes,
    the nodes kept fp32)."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class _Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(crops)

        def get_next(self):
            x = next(self._it, None)
            return None if x is None else {input_name: np.ascontiguousarray(x, np.float32)}

    with tempfile.TemporaryDirectory(prefix="colibri-quantize-") as tmp:
        t = Path(tmp)
        onnx.save(fp32_graph(reference), t / "fp32.onnx")
        quant_pre_process(str(t / "fp32.onnx"), str(t / "pre.onnx"))   # shapes + the Conv/BN fusion
        keep = fp32_nodes(onnx.load(t / "pre.onnx"))
        quantize_static(str(t / "pre.onnx"), str(t / "int8.onnx"), _Reader(), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        nodes_to_exclude=keep)
        return (t / "int8.onnx").read_bytes(), keep


def _truth_error(spec, model: bytes, records: list) -> float:
    """Median axis error (deg) of ``model`` against the labels (crops at the labelled TEP)."""
    from colibri_core.rotations import angle_between_axes
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_train.data import read_rgb

    reg = AxisRegressor.from_onnx(model, spec, flip_check=True)
    err = []
    for rec in records:
        res = reg(read_rgb(rec), np.asarray(rec.label.tep_px, float), rec.dataset.camera)
        err.append(float(np.degrees(angle_between_axes(res.axis_cam, _label_axis(rec.label)))))
    return float(np.median(err))


def _label_axis(label) -> np.ndarray:
    if label.axis_cam is not None:
        return np.asarray(label.axis_cam, float)
    return np.asarray(label.R_cam_trocar, float)[:, 2]


def quantize_pose(opts: QuantizeOptions) -> dict:
    """Write ``pose_int8.onnx`` into ``opts.models`` (module docstring); returns its section.
    Nothing is written when the check refuses it; the file and ``models.json`` are each replaced
    atomically, then the card."""
    from colibri_core.dataset import atomic_write_bytes
    from colibri_infer.axis_regressor import AxisRegressor, PoseSpec
    from colibri_infer.model_files import read_models_json, read_verified, sha256_bytes
    from colibri_train import model_card
    from colibri_train.export import ExportError, PrecisionTolerance, git_state, write_models_json
    from colibri_train.pose.export import compare_pose_precision

    d = Path(opts.models)
    meta = read_models_json(d)                       # not an export folder: one line
    section = meta.get("pose")
    if not isinstance(section, dict) or not isinstance(section.get("file"), str):
        raise ExportError(f"{d}: the export has no pose model to quantize")
    reference = read_verified(d, section["file"], meta)
    spec = PoseSpec.from_json(section)
    calib, check = _split(opts)
    ref = AxisRegressor.from_onnx(reference, spec, flip_check=False)
    data, keep = _quantize(reference, _crops(ref, calib), section.get("input", {}).get("name", "crops"))
    measured = compare_pose_precision(spec, reference, data, check,
                                      PrecisionTolerance(axis_deg=opts.max_axis_diff_deg), what="int8")
    measured.update(reference_median_error_deg=_truth_error(spec, reference, check),
                    int8_median_error_deg=_truth_error(spec, data, check))
    sizes = {n: e["size_bytes"] for n, e in meta["files"].items() if n != INT8_FILE}
    total_mb = (sum(sizes.values()) + len(data)) / 1e6
    if opts.max_total_mb is not None and total_mb > opts.max_total_mb:
        raise ExportError(f"{d}: with {INT8_FILE} ({len(data) / 1e6:.1f} MB) the models would take "
                          f"{total_mb:.1f} MB > --max-total-mb {opts.max_total_mb:g}; nothing written")
    int8 = {"file": INT8_FILE, "task": "pose", "quantized_from": {"file": section["file"],
                                                                 "sha256": sha256_bytes(reference)},
            "weights": {"dtype": "int8", "scheme": "ONNX Runtime static QDQ, per-channel int8 weights, uint8 "
                        "activations", "fp32_nodes": keep, "int8_vs_reference": measured,
                        "calibration": {"frames": len(calib), "data": sorted({str(r.dataset.root) for r in calib})}},
            "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "git": git_state()}
    atomic_write_bytes(d / INT8_FILE, data)
    write_models_json(d, {INT8_KEY: int8}, merge=True, written_by="colibri-train quantize")
    model_card.write_model_card(d, read_models_json(d))
    return int8
