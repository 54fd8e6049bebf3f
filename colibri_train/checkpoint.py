"""Checkpoints shared by every training task (TEP detector, axis regressor).

A checkpoint is a ``torch.save`` of plain containers and tensors only, so that
``torch.load(path, weights_only=True)`` reads it (no pickled classes)::

    {"format": "colibridoc-checkpoint", "format_version": 1, "task": "tep",
     "model": state_dict, "optimizer": state_dict | None, "step": int, "epoch": int,
     "config": {...resolved task config, JSON-able...}, "metrics": {...}, "rng": {...} | None,
     "extra": {...}}

Writes are atomic (temp file, fsync, rename): a run killed while saving keeps the previous file.

An export folder (``colibri-train export`` output, e.g. the shipped ``models/``) also loads as a
checkpoint for fine-tuning (``--init``): :func:`checkpoint_from_export` rebuilds the weights from
the ONNX file (after its sha256 check; fp16-stored weights come back rounded to fp16).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

CHECKPOINT_FORMAT = "colibridoc-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or belongs to another task / model."""


def plain(obj: Any) -> Any:
    """Config / metrics as JSON-able plain containers (Paths -> str, tuples -> lists, NaN -> None)."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, bool) or obj is None or isinstance(obj, int | str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "item") and callable(obj.item):  # numpy / torch scalars
        return plain(obj.item())
    return json.loads(json.dumps(obj, default=str))


def save_checkpoint(path: str | Path, *, task_name: str, model, optimizer=None, step: int, epoch: int,
                    config: dict, metrics: dict, rng: dict | None = None, extra: dict | None = None) -> None:
    """Atomically write a checkpoint (see module docstring). ``model`` may be a DDP wrapper."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = model.module if hasattr(model, "module") else model
    state = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "task": str(task_name),
        "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "step": int(step),
        "epoch": int(epoch),
        "config": plain(config),
        "metrics": plain(metrics),
        "rng": rng,
        "extra": plain(extra or {}),
    }
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        torch.save(state, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, expected_task: str | None = None, map_location: str = "cpu") -> dict:
    """Load a checkpoint with ``weights_only=True``; one-line :class:`CheckpointError` on a
    missing/corrupt file, a file that is not a ColibriDoc checkpoint, or one of another task.
    A folder is read as an export (:func:`checkpoint_from_export`)."""
    import torch

    path = Path(path)
    if path.is_dir():
        return checkpoint_from_export(path, expected_task)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        ckpt = torch.load(str(path), map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types on truncated / foreign files
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: not a readable checkpoint ({first})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a ColibriDoc checkpoint (no '{CHECKPOINT_FORMAT}' header)")
    if int(ckpt.get("format_version", -1)) > CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format_version {ckpt.get('format_version')} is newer "
                              f"than this reader ({CHECKPOINT_VERSION})")
    if expected_task is not None and ckpt.get("task") != expected_task:
        raise CheckpointError(f"{path}: is a '{ckpt.get('task')}' checkpoint, expected a '{expected_task}' one")
    for key in ("model", "step", "config"):
        if key not in ckpt:
            raise CheckpointError(f"{path}: checkpoint lacks '{key}'")
    return ckpt


def checkpoint_from_export(export_dir: str | Path, task: str | None) -> dict:
    """The ``task`` model of an export folder as a checkpoint dict (``model``, ``config``, ``step``;
    no optimizer): the weights are read back from the verified ONNX file."""
    import torch

    from colibri_infer.model_files import MODELS_JSON, ModelFilesError, model_section, read_models_json, read_verified
    from colibri_train.onnx_weights import OnnxWeightsError, state_dict_from_onnx

    d = Path(export_dir)
    if task is None:
        raise CheckpointError(f"{d}: an export folder holds several models; say which task (tep | pose)")
    try:
        meta = read_models_json(d)
        sec = model_section(meta, task, d / MODELS_JSON)
        arrays, _ = state_dict_from_onnx(read_verified(d, sec["file"], meta), str(d / sec["file"]))
    except (ModelFilesError, OnnxWeightsError) as exc:
        raise CheckpointError(str(exc)) from None
    config = (sec.get("training") or {}).get("config")
    if not isinstance(config, dict):
        raise CheckpointError(f"{d / MODELS_JSON}: the '{task}' section has no training config "
                              "(exported before format version 2); re-export it to use it for --init")
    return {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "task": task,
            "model": {k: torch.from_numpy(v) for k, v in arrays.items()}, "optimizer": None,
            "step": int(sec.get("step", 0)), "epoch": 0, "config": config, "metrics": {}, "rng": None,
            "extra": {"export_dir": str(d), "weights_dtype": (sec.get("weights") or {}).get("dtype", "fp32")}}


def load_model_weights(model, state_dict: dict, source: str | Path) -> None:
    """``model.load_state_dict(strict=True)`` with a one-line :class:`CheckpointError` naming the
    first missing / unexpected / mis-shaped tensor (a checkpoint of another model)."""
    net = model.module if hasattr(model, "module") else model
    own = net.state_dict()
    missing = [k for k in own if k not in state_dict]
    unexpected = [k for k in state_dict if k not in own]
    shaped = [k for k in own if k in state_dict and tuple(own[k].shape) != tuple(state_dict[k].shape)]
    if missing or unexpected or shaped:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing tensors (e.g. '{missing[0]}')")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected tensors (e.g. '{unexpected[0]}')")
        if shaped:
            k = shaped[0]
            parts.append(f"{len(shaped)} tensors of another shape (e.g. '{k}': checkpoint "
                         f"{tuple(state_dict[k].shape)}, model {tuple(own[k].shape)})")
        raise CheckpointError(f"{source}: checkpoint is of another model: " + "; ".join(parts))
    net.load_state_dict(state_dict, strict=True)


def load_pretrained_weights(module, path: str | Path, *, what: str, strip_prefixes: tuple[str, ...] = ("module.",),
                            error: type[Exception] = CheckpointError) -> None:
    """Load a local pretrained state dict file (e.g. torchvision ImageNet ResNet weights saved with
    ``torch.save(model.state_dict())``) into ``module``: ``state_dict`` / ``model`` wrappers are
    unwrapped, ``strip_prefixes`` removed from the keys, classifier keys (``fc.*``) ignored; every
    tensor of ``module`` must be present with its shape. Problems raise ``error`` with one line
    naming the file. The one loader behind ``--encoder-weights`` and ``--backbone-weights``."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {what} weights file not found")
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle / zip errors of all kinds
        raise error(f"{path}: not a readable state dict ({str(exc).splitlines()[0][:120]})") from None
    for wrapper in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
            state = state[wrapper]
    if not isinstance(state, dict):
        raise error(f"{path}: expected a state dict (name -> tensor)")

    def strip(key: str) -> str:
        for prefix in strip_prefixes:
            key = key.removeprefix(prefix)
        return key

    state = {strip(k): v for k, v in state.items() if not strip(k).startswith("fc.")}
    own = module.state_dict()
    bad = [k for k in own if k not in state or tuple(state[k].shape) != tuple(own[k].shape)]
    if bad:
        raise error(f"{path}: not {what} weights ({len(bad)} tensors missing or of another shape, "
                    f"e.g. '{bad[0]}')")
    module.load_state_dict({k: state[k] for k in own}, strict=True)
