"""The ONNX side of an export: the graph torch writes, fp16 weight storage, and the weights back.

* :func:`export_graph`: ``torch.onnx.export`` (TorchScript exporter) with BatchNorm kept as its own
  node, so every parameter and buffer stays a named tensor of the graph (ONNX Runtime fuses
  Conv + BatchNorm itself when it loads the model; measured: same run time as a pre-fused graph).
* :func:`store_fp16`: stores the large float initializers as fp16, each followed by a
  ``Cast`` to float; the graph still computes in fp32. ONNX Runtime folds those casts at session
  start (its constant folding, already at the basic optimisation level), so the session holds
  fp32 weights and runs at fp32 speed; the file is half the size.
* :func:`attach_state_dict` / :func:`state_dict_from_onnx`: the model's ``state_dict`` key list is
  stored in the ONNX metadata, so ``--init`` can rebuild the weights from an export folder (the
  fp16 ones rounded to fp16) instead of shipping the checkpoints too.

Needs ``onnx`` (the ``[train]`` extra); :func:`export_graph` needs torch.
"""

from __future__ import annotations

import io
import json
import warnings

import numpy as np

STATE_DICT_KEY = "colibridoc.state_dict"
FP16_SUFFIX = "__fp16"
FP16_MIN_ELEMENTS = 4096   # smaller tensors (biases, BatchNorm statistics) stay fp32: < 1 % of the size
FP16_MAX = 65504.0


class OnnxWeightsError(ValueError):
    """An ONNX file whose weights cannot be read back (no state-dict table, a tensor missing)."""


def export_graph(module, dummy, input_name: str, output_name: str, dynamic_axes: dict, opset: int):
    """``module`` (in eval mode) as an ``onnx.ModelProto``, BatchNorm unfused (see module docstring)."""
    import onnx
    import torch

    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter (no onnxscript here)
        # PRESERVE on an eval-mode module only skips the Conv+BN fusion; the exporter warns anyway
        # (that folding could alter parameters: attach_state_dict checks every one by value)
        warnings.filterwarnings("ignore", message="It is recommended that constant folding", category=UserWarning)
        torch.onnx.export(module.eval(), (dummy,), buf, input_names=[input_name], output_names=[output_name],
                          dynamic_axes=dynamic_axes, opset_version=opset, dynamo=False,
                          training=torch.onnx.TrainingMode.PRESERVE)
    return onnx.load_from_string(buf.getvalue())


def attach_state_dict(model, prefix: str, state_dict: dict) -> None:
    """Record ``state_dict``'s keys (graph names are ``prefix + key``) in ``model``'s metadata and
    check that every tensor reads back from the graph unchanged (so ``--init`` from the export works)."""
    info = {"prefix": prefix, "keys": list(state_dict),
            "zeros": [k for k, v in state_dict.items() if not v.is_floating_point() and v.numel() == 1]}
    _set_meta(model, STATE_DICT_KEY, json.dumps(info))
    values = graph_constants(model)
    for k, v in state_dict.items():
        if k in info["zeros"]:
            continue
        got = values.get(prefix + k)
        if got is None or tuple(got.shape) != tuple(v.shape) or not np.array_equal(got, v.detach().cpu().numpy()):
            raise OnnxWeightsError(f"export: tensor '{k}' is not a named, unchanged constant of the ONNX graph "
                                   "(the export could not be used for --init)")


def _set_meta(model, key: str, value: str) -> None:
    for p in model.metadata_props:
        if p.key == key:
            p.value = value
            return
    model.metadata_props.add(key=key, value=value)


def graph_constants(model) -> dict[str, np.ndarray]:
    """Initializers, plus the outputs of ``Identity`` / ``Cast`` nodes applied to them (the
    exporter shares equal tensors through ``Identity``; :func:`store_fp16` adds the casts)."""
    from onnx import helper, numpy_helper

    values = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    for node in model.graph.node:
        if not node.input or node.input[0] not in values:
            continue
        if node.op_type == "Identity":
            values[node.output[0]] = values[node.input[0]]
        elif node.op_type == "Cast":
            to = next(a.i for a in node.attribute if a.name == "to")
            values[node.output[0]] = values[node.input[0]].astype(helper.tensor_dtype_to_np_dtype(to))
    return values


def store_fp16(model, min_elements: int = FP16_MIN_ELEMENTS) -> dict:
    """Convert float32 initializers with ``>= min_elements`` values (and within fp16 range) to fp16
    + ``Cast`` to float, in place; returns counts and the largest relative rounding error."""
    from onnx import TensorProto, helper, numpy_helper

    graph = model.graph
    inits, casts = [], []
    n_fp16 = n_kept = 0
    worst = 0.0
    for t in graph.initializer:
        a = numpy_helper.to_array(t) if t.data_type == TensorProto.FLOAT else None
        if a is None or a.size < min_elements or not np.all(np.isfinite(a)) or float(np.abs(a).max()) >= FP16_MAX:
            n_kept += int(a is not None)
            inits.append(t)
            continue
        h = a.astype(np.float16)
        scale = float(np.abs(a).max()) or 1.0
        worst = max(worst, float(np.abs(h.astype(np.float32) - a).max()) / scale)
        inits.append(numpy_helper.from_array(h, t.name + FP16_SUFFIX))
        casts.append(helper.make_node("Cast", [t.name + FP16_SUFFIX], [t.name], to=TensorProto.FLOAT,
                                      name=t.name + "__to_float"))
        n_fp16 += 1
    del graph.initializer[:]
    graph.initializer.extend(inits)
    nodes = list(graph.node)
    del graph.node[:]
    graph.node.extend(casts + nodes)   # the casts first: the node list stays topologically sorted
    return {"fp16_tensors": n_fp16, "fp32_tensors": n_kept, "min_elements": min_elements,
            "max_rounding_error_rel": worst}


def state_dict_from_onnx(data: bytes, source: str) -> tuple[dict[str, np.ndarray], str]:
    """``(state_dict as float32 / int64 arrays, prefix)`` from an exported ONNX file's bytes."""
    import onnx

    try:
        model = onnx.load_from_string(data)
    except Exception as exc:  # protobuf decode errors of several kinds
        raise OnnxWeightsError(f"{source}: not an ONNX model ({str(exc).splitlines()[0][:100]})") from None
    meta = {p.key: p.value for p in model.metadata_props}
    if STATE_DICT_KEY not in meta:
        raise OnnxWeightsError(f"{source}: exported without the weights table (before this version); "
                               "re-export it to use it for --init")
    try:
        info = json.loads(meta[STATE_DICT_KEY])
        prefix, keys, zeros = str(info["prefix"]), list(info["keys"]), set(info.get("zeros", []))
    except (ValueError, KeyError, TypeError):
        raise OnnxWeightsError(f"{source}: unreadable weights table in the ONNX metadata") from None
    values = graph_constants(model)
    out: dict[str, np.ndarray] = {}
    for k in keys:
        if k in zeros:
            out[k] = np.zeros((), np.int64)
            continue
        v = values.get(prefix + k)
        if v is None:
            raise OnnxWeightsError(f"{source}: tensor '{k}' is not in the ONNX graph")
        out[k] = np.array(v, dtype=np.float32)  # a writable copy (torch.from_numpy)
    return out, prefix
