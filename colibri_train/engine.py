"""The one training engine shared by ``colibri-train tep`` and ``colibri-train pose``.

A :class:`Task` supplies the model, the datasets, the loss and the validation; :func:`train`
does everything else: the run folder, resume, fine-tuning init, the data order, the optimizer,
mixed precision, DDP, progress, metrics and checkpoints.

Run folder::

    RUN/config.yaml     {"task": name, "task_config": Task.config(), "train": TrainOptions}
    RUN/metrics.jsonl   one JSON object per log step ({"kind": "train", ...}) and validation
                        ({"kind": "val", ...}); on resume, lines past the checkpoint are dropped
    RUN/last.pt         the latest state (weights, optimizer, step, data position, RNG)
    RUN/best.pt         the state with the lowest ``val_score`` so far

Resume is exact as far as practical: the data order is a per-epoch permutation seeded by
``(seed, epoch)`` and resumed at the same batch, datasets with ``set_epoch(epoch)`` get the
epoch (so per-item augmentation can be seeded by ``(seed, epoch, index)``), and the torch /
numpy / python RNG states and the optimizer state are restored. On CPU a run interrupted and
resumed ends with the same weights as an uninterrupted one.

DDP: started by ``torchrun`` (``WORLD_SIZE > 1``), the engine initialises the process group
(NCCL on CUDA, Gloo on CPU), shards each epoch's permutation over ranks, wraps the model in
``DistributedDataParallel``; rank 0 alone validates and writes files.
"""

from __future__ import annotations

import abc
import contextlib
import json
import math
import os
import random
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from colibri_train.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_model_weights,
    plain,
    save_checkpoint,
)

__all__ = [
    "CheckpointError", "Task", "TrainError", "TrainInterrupted", "TrainOptions", "train",
    "save_checkpoint", "load_checkpoint", "load_model_weights", "EpochSampler", "read_metrics",
]


class TrainError(RuntimeError):
    """A training run cannot start or continue (one line, for the CLI)."""


class TrainInterrupted(TrainError):  # noqa: N818
    """Ctrl-C / SIGTERM: ``last.pt`` was saved at the current step; ``--resume`` continues."""


class Task(abc.ABC):
    """What a training task supplies to :func:`train`.

    Items of the datasets are ``dict[str, Tensor]`` (default collate stacks them). A dataset
    may define ``set_epoch(epoch)``; the engine calls it before each epoch.
    """

    name: str = "task"

    @abc.abstractmethod
    def build_model(self) -> torch.nn.Module:
        """A fresh model (weights as configured, e.g. a local encoder state dict)."""

    @abc.abstractmethod
    def datasets(self) -> tuple[torch.utils.data.Dataset, torch.utils.data.Dataset | None]:
        """(train, val or None)."""

    @abc.abstractmethod
    def compute_loss(self, model: torch.nn.Module, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """(scalar loss to back-propagate, extra scalars to log)."""

    @abc.abstractmethod
    def validate(self, model: torch.nn.Module, loader) -> dict[str, float]:
        """Metrics on the validation set; must contain ``val_score`` (lower is better).
        Called in eval mode under ``torch.no_grad()``."""

    @abc.abstractmethod
    def config(self) -> dict:
        """The resolved task config (plain JSON-able data), saved beside the checkpoints."""

    def optimizer(self, model: torch.nn.Module, lr: float) -> torch.optim.Optimizer:
        """Default: Adam."""
        return torch.optim.Adam(model.parameters(), lr=lr)

    collate_fn: Callable | None = None


@dataclass
class TrainOptions:
    """Options of one run (the task's own settings live in its config)."""

    out: Path
    steps: int | None = None            # total optimizer steps (wins over epochs)
    epochs: int | None = None           # total epochs if steps is None (default 1)
    batch: int = 8
    lr: float = 1e-3
    device: str = "cpu"
    resume: bool = False
    init: Path | None = None            # fine-tuning: load weights only from this checkpoint
    workers: int = 0
    seed: int = 0
    val_every: int = 500                # steps between validations (and at the end)
    ckpt_every: int = 100               # steps between last.pt saves (and at the end)
    log_every: int = 10                 # steps between metrics.jsonl train lines
    amp: bool = False
    lr_schedule: str = "constant"       # "constant" | "cosine" (over the total steps)
    warmup_steps: int = 0
    grad_clip: float | None = None
    progress: bool = True               # rich progress bar on rank 0
    time_budget_s: float | None = None  # end the run (validate, save) once this much time was spent
    stop_after: int | None = None       # testing aid: stop the process loop at this step
    #                                     without a final save (as if killed)
    extra: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------- data order


class EpochSampler(torch.utils.data.Sampler):
    """Per-epoch permutation seeded by ``(seed, epoch)``, sharded over DDP ranks, resumable at
    any position within the epoch (``set_start``). With ``batch`` > 1 an epoch whose last batch
    would hold a single sample gets one repeated sample more (BatchNorm cannot train on one)."""

    def __init__(self, n: int, seed: int = 0, rank: int = 0, world: int = 1, shuffle: bool = True,
                 batch: int = 1) -> None:
        self.n, self.seed, self.rank, self.world, self.shuffle = n, seed, rank, world, shuffle
        self.batch = max(1, int(batch))
        self.epoch = 0
        self.start = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def set_start(self, start: int) -> None:
        self.start = int(start)

    def per_rank(self) -> int:
        k = math.ceil(self.n / self.world)
        return k + 1 if self.batch > 1 and k % self.batch == 1 else k

    def indices(self) -> list[int]:
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(self.n).tolist()
        else:
            order = list(range(self.n))
        total = self.per_rank() * self.world
        order = (order * (total // max(self.n, 1) + 1))[:total]       # pad so ranks are equal
        return order[self.rank::self.world]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices()[self.start:])

    def __len__(self) -> int:
        return max(0, self.per_rank() - self.start)


# ----------------------------------------------------------------------------- helpers


def _rng_state() -> dict:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
        "numpy_pos": int(np_state[2]),
        "python": [list(x) if isinstance(x, tuple) else x for x in random.getstate()],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict | None) -> None:
    if not state:
        return
    try:
        torch.set_rng_state(state["torch"])
        np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), state["numpy_pos"], 0, 0.0))
        py = state["python"]
        random.setstate((py[0], tuple(py[1]), py[2]))
        if "cuda" in state and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda"])
    except Exception:  # RNG state is best effort (e.g. resumed on another device)
        pass


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def read_metrics(run: str | Path) -> list[dict]:
    """All parseable lines of ``RUN/metrics.jsonl``."""
    path = Path(run) / "metrics.jsonl"
    out = []
    if path.is_file():
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                obj = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(obj, dict):
                out.append(obj)
    return out


def _truncate_metrics(path: Path, step: int) -> None:
    """Keep only metric lines up to ``step`` (a resumed run re-logs what followed)."""
    if not path.is_file():
        return
    keep = [json.dumps(m, allow_nan=False) for m in read_metrics(path.parent) if int(m.get("step", 0)) <= step]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in keep), encoding="utf-8")
    os.replace(tmp, path)


def _append_metrics(path: Path, obj: dict) -> None:
    line = (json.dumps(plain(obj), allow_nan=False) + "\n").encode()
    fd = os.open(str(path), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)


def _first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
            if d:
                return d
        return None
    return None if json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True) else (prefix or "<root>")


def _write_yaml_atomic(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(yaml.safe_dump(plain(data), sort_keys=False), encoding="utf-8")
    os.replace(tmp, path)


def run_is_started(out: Path) -> bool:
    return any((out / n).exists() for n in ("config.yaml", "last.pt", "best.pt", "metrics.jsonl"))


class _Progress:
    """rich progress bar with loss and ETA (a no-op when disabled)."""

    def __init__(self, enabled: bool, total: int, start: int, name: str) -> None:
        self.bar = None
        if not enabled:
            return
        from colibri_core.progress import progress_bar

        self.bar = progress_bar("{task.description}", "loss {task.fields[loss]}", "{task.fields[info]}")
        self.bar.start()
        self.task = self.bar.add_task(name, total=total, completed=start, loss="-", info="")

    def update(self, step: int, loss: float | None = None, info: str | None = None) -> None:
        if self.bar is None:
            return
        fields = {}
        if loss is not None:
            fields["loss"] = f"{loss:.4g}"
        if info is not None:
            fields["info"] = info
        self.bar.update(self.task, completed=step, **fields)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


# ----------------------------------------------------------------------------- train


def train(task: Task, opts: TrainOptions) -> dict:
    """Train ``task`` into the run folder ``opts.out``; returns the final metrics
    (``step``, ``epoch``, ``train_loss``, ``best_val_score`` and the last validation's)."""
    import torch.distributed as dist

    out = Path(opts.out)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    ddp = world > 1
    device = opts.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise TrainError(f"--device {device}: CUDA is not available on this machine (use --device cpu)")
    if ddp:
        if device.startswith("cuda"):
            device = f"cuda:{local_rank}"
            torch.cuda.set_device(local_rank)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    is_main = rank == 0

    try:
        return _train(task, opts, out, device, rank, world, ddp, is_main)
    finally:
        if ddp and dist.is_initialized():
            dist.destroy_process_group()


def _train(task: Task, opts: TrainOptions, out: Path, device: str, rank: int, world: int, ddp: bool,
           is_main: bool) -> dict:
    import torch.distributed as dist

    if out.exists() and not out.is_dir():
        raise TrainError(f"{out}: run path exists and is not a folder")
    if opts.resume and not run_is_started(out):
        raise TrainError(f"{out}: --resume, but the folder holds no training run (no config.yaml, last.pt or "
                         "best.pt); drop --resume to start a new run there")
    if is_main:
        from colibri_core.paths import check_output_dir

        check_output_dir(out, "--out")  # before any work: a read-only or impossible run folder is one line
    last_path, best_path, metrics_path, cfg_path = (out / "last.pt", out / "best.pt", out / "metrics.jsonl",
                                                     out / "config.yaml")
    task_cfg = plain(task.config())
    resume_ckpt = None
    if opts.resume:
        if cfg_path.is_file():
            try:
                saved = yaml.safe_load(cfg_path.read_text(encoding="utf-8")) or {}
            except yaml.YAMLError:
                saved = {}
            if saved.get("task") not in (None, task.name):
                raise TrainError(f"{out}: is a '{saved.get('task')}' run, not a '{task.name}' one")
            diff = _first_difference(saved.get("task_config"), task_cfg)
            if saved.get("task_config") is not None and diff:
                raise TrainError(f"{out}: --resume with a different task config (key '{diff}' differs); "
                                 "resume with the run's own config or start a new run")
        if last_path.is_file():
            resume_ckpt = load_checkpoint(last_path, expected_task=task.name)
        elif out.is_dir() and (out / "best.pt").is_file():
            resume_ckpt = load_checkpoint(best_path, expected_task=task.name)
        # else: killed before its first checkpoint -> start from step 0 in the same folder
    elif out.is_dir() and run_is_started(out):
        raise TrainError(f"{out}: already holds a training run; pass --resume to continue it or "
                         "choose another --out (nothing was overwritten)")
    if opts.init is not None and resume_ckpt is None:
        init_ckpt = load_checkpoint(opts.init, expected_task=task.name)
    else:
        init_ckpt = None

    _seed_all(opts.seed + rank)
    train_ds, val_ds = task.datasets()
    if len(train_ds) == 0:
        raise TrainError("the training set is empty")
    model = task.build_model().to(device)
    if init_ckpt is not None:
        load_model_weights(model, init_ckpt["model"], opts.init)
    if resume_ckpt is not None:
        load_model_weights(model, resume_ckpt["model"], last_path)
    optimizer = task.optimizer(model, opts.lr)

    sampler = EpochSampler(len(train_ds), seed=opts.seed, rank=rank, world=world, batch=opts.batch)
    loader_kw: dict[str, Any] = {"batch_size": opts.batch, "sampler": sampler, "num_workers": opts.workers,
                                 "drop_last": False, "pin_memory": device.startswith("cuda")}
    if task.collate_fn is not None:
        loader_kw["collate_fn"] = task.collate_fn
    if opts.workers > 0:
        loader_kw["persistent_workers"] = False
    # a private generator: creating a loader iterator (worker base seed) must not draw from the global
    # RNG, or a run resumed mid-epoch would diverge from an uninterrupted one
    loader_gen = torch.Generator()
    loader_kw["generator"] = loader_gen
    loader = torch.utils.data.DataLoader(train_ds, **loader_kw)
    steps_per_epoch = max(1, math.ceil(sampler.per_rank() / opts.batch))
    total = int(opts.steps) if opts.steps is not None else int(opts.epochs or 1) * steps_per_epoch
    if total <= 0:
        raise TrainError("--steps / --epochs must give at least one step")

    def lr_factor(s: int) -> float:
        f = 1.0
        if opts.warmup_steps > 0 and s < opts.warmup_steps:
            f = (s + 1) / opts.warmup_steps
        if opts.lr_schedule == "cosine":
            f *= 0.5 * (1.0 + math.cos(math.pi * min(1.0, s / max(1, total))))
        elif opts.lr_schedule != "constant":
            raise TrainError(f"lr_schedule '{opts.lr_schedule}': expected 'constant' or 'cosine'")
        return f

    step, epoch, batch_in_epoch = 0, 0, 0
    best_score = math.inf
    last_val: dict[str, float] = {}
    if resume_ckpt is not None:
        if resume_ckpt.get("optimizer") is not None:
            try:
                optimizer.load_state_dict(resume_ckpt["optimizer"])
            except (ValueError, KeyError) as exc:
                raise TrainError(f"{last_path}: optimizer state does not fit this model ({exc})") from None
        step = int(resume_ckpt["step"])
        epoch = int(resume_ckpt.get("epoch", 0))
        extra = resume_ckpt.get("extra") or {}
        batch_in_epoch = int(extra.get("batch_in_epoch", 0))
        best_score = float(extra.get("best_score", math.inf) if extra.get("best_score") is not None else math.inf)
        last_val = dict(resume_ckpt.get("metrics") or {})
        _set_rng_state(resume_ckpt.get("rng"))
        if world != int(extra.get("world", world)):
            batch_in_epoch = 0  # a different world size re-shards; restart the interrupted epoch
    if ddp:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(model, device_ids=[device] if device.startswith("cuda") else None)
    net = model.module if ddp else model

    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        _write_yaml_atomic(cfg_path, {"task": task.name, "task_config": task_cfg,
                                      "train": {k: v for k, v in asdict(opts).items() if k != "stop_after"},
                                      "world_size": world})
        if resume_ckpt is not None:
            _truncate_metrics(metrics_path, step)
        elif metrics_path.exists():
            metrics_path.unlink()
    if ddp:
        dist.barrier()

    amp_dtype = torch.float16 if device.startswith("cuda") else torch.bfloat16
    scaler = torch.amp.GradScaler("cuda") if (opts.amp and device.startswith("cuda")) else None
    dev_type = "cuda" if device.startswith("cuda") else "cpu"
    ckpt_cfg = {"task": task.name, **task_cfg}

    def checkpoint(path: Path, metrics: dict, with_optimizer: bool = True) -> None:
        if not is_main:
            return
        save_checkpoint(path, task_name=task.name, model=net, optimizer=optimizer if with_optimizer else None,
                        step=step, epoch=epoch,
                        config=ckpt_cfg, metrics=metrics, rng=_rng_state(),
                        extra={"batch_in_epoch": batch_in_epoch, "best_score": best_score if math.isfinite(best_score)
                               else None, "world": world, "total_steps": total})

    def run_validation() -> dict[str, float]:
        nonlocal best_score, last_val
        if is_main:
            if val_ds is not None and len(val_ds) > 0:
                vl_kw: dict[str, Any] = {"batch_size": getattr(task, "val_batch", None) or opts.batch, "shuffle": False,
                                         "num_workers": opts.workers, "generator": torch.Generator()}
                if task.collate_fn is not None:
                    vl_kw["collate_fn"] = task.collate_fn
                vloader = torch.utils.data.DataLoader(val_ds, **vl_kw)
                net.eval()
                with torch.no_grad(), torch.autocast(dev_type, dtype=amp_dtype, enabled=opts.amp):
                    metrics = {k: float(v) for k, v in task.validate(net, vloader).items()}
                net.train()
                if "val_score" not in metrics:
                    raise TrainError(f"task '{task.name}': validate() must return 'val_score'")
            else:
                metrics = {"val_score": float(np.mean(window_losses)) if window_losses else math.inf}
            last_val = metrics
            _append_metrics(metrics_path, {"kind": "val", "step": step, "epoch": epoch, "time": time.time(),
                                           **metrics})
            if metrics["val_score"] < best_score:
                best_score = metrics["val_score"]
                checkpoint(best_path, metrics, with_optimizer=False)  # weights for use; last.pt resumes
        if ddp:
            dist.barrier()
        return last_val

    stop_signal = {"hit": False}

    def on_sigterm(signum, frame):  # noqa: ARG001
        stop_signal["hit"] = True

    old_handler = None
    try:
        old_handler = signal.signal(signal.SIGTERM, on_sigterm)
    except ValueError:  # not the main thread
        old_handler = None

    progress = _Progress(opts.progress and is_main, total, step, f"{task.name}")
    window_losses: list[float] = []
    all_losses: list[float] = []
    t_window = t_start = time.perf_counter()
    frames_window = 0
    model.train()
    validated_at = step if (resume_ckpt is not None and step >= total) else -1
    try:
        while step < total:
            sampler.set_epoch(epoch)
            sampler.set_start(batch_in_epoch * opts.batch)
            loader_gen.manual_seed(opts.seed * 1_000_003 + epoch * 101 + rank)
            if hasattr(train_ds, "set_epoch"):
                train_ds.set_epoch(epoch)
            finished_epoch = True
            for batch in loader:
                for g in optimizer.param_groups:
                    g["lr"] = opts.lr * lr_factor(step)
                batch = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
                with torch.autocast(dev_type, dtype=amp_dtype, enabled=opts.amp):
                    loss, logs = task.compute_loss(model, batch)
                if not torch.isfinite(loss):
                    raise TrainError(f"step {step}: the loss is not finite ({loss.item()}); lower --lr")
                optimizer.zero_grad(set_to_none=True)
                if scaler is not None:
                    scaler.scale(loss).backward()
                    if opts.grad_clip:
                        scaler.unscale_(optimizer)
                        torch.nn.utils.clip_grad_norm_(model.parameters(), opts.grad_clip)
                    scaler.step(optimizer)
                    scaler.update()
                else:
                    loss.backward()
                    if opts.grad_clip:
                        torch.nn.utils.clip_grad_norm_(model.parameters(), opts.grad_clip)
                    optimizer.step()
                step += 1
                batch_in_epoch += 1
                if opts.time_budget_s is not None and time.perf_counter() - t_start > opts.time_budget_s:
                    total = step  # budget spent: this step is the last (validated and saved below)
                lv = float(loss.detach())
                window_losses.append(lv)
                all_losses.append(lv)
                first = next(iter(batch.values()))
                frames_window += int(first.shape[0]) if torch.is_tensor(first) else opts.batch
                progress.update(step, loss=lv)
                if is_main and (step % opts.log_every == 0 or step == total):
                    dt = max(1e-9, time.perf_counter() - t_window)
                    _append_metrics(metrics_path, {
                        "kind": "train", "step": step, "epoch": epoch, "time": time.time(),
                        "loss": float(np.mean(window_losses)), "lr": optimizer.param_groups[0]["lr"],
                        "frames_per_s": frames_window * world / dt,
                        **{k: float(v) for k, v in logs.items()}})
                    t_window, frames_window = time.perf_counter(), 0
                if step % opts.val_every == 0 or step == total:
                    v = run_validation()
                    validated_at = step
                    progress.update(step, info=f"val {v.get('val_score', float('nan')):.4g}")
                if step % opts.log_every == 0:
                    window_losses = []
                if step % opts.ckpt_every == 0 or step == total:
                    checkpoint(last_path, last_val)
                if opts.stop_after is not None and step >= opts.stop_after and step < total:
                    progress.close()
                    return {"step": step, "epoch": epoch, "stopped": True}
                if stop_signal["hit"]:
                    raise KeyboardInterrupt
                if step >= total:
                    finished_epoch = batch_in_epoch >= steps_per_epoch
                    break
            if finished_epoch:
                epoch += 1
                batch_in_epoch = 0
    except KeyboardInterrupt:
        progress.close()
        checkpoint(last_path, last_val)
        raise TrainInterrupted(f"interrupted at step {step}/{total}; {last_path} saved, continue with --resume") \
            from None
    finally:
        progress.close()
        if old_handler is not None:
            with contextlib.suppress(ValueError):
                signal.signal(signal.SIGTERM, old_handler)
    if validated_at != step and step > 0:
        run_validation()
    if is_main and not last_path.is_file():
        checkpoint(last_path, last_val)
    result = {"step": step, "epoch": epoch,
              "train_loss": float(np.mean(all_losses[-max(1, opts.log_every):])) if all_losses else None,
              "best_val_score": best_score if math.isfinite(best_score) else None, **last_val}
    return result
