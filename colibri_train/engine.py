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

Structure: :class:`Trainer` holds the state and runs a short loop; the lr schedule, time budget,
metrics log, validation, ``best.pt``, ``last.pt``, SIGTERM handling and the progress bar are
hooks (:mod:`colibri_train.hooks`); ``train(..., hooks=[...])`` adds more.
"""

from __future__ import annotations

import abc
import json
import math
import os
import random
import time
from collections.abc import Callable, Iterator, Sequence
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
from colibri_train.hooks import HookBase, StopTraining, default_hooks

__all__ = [
    "CheckpointError", "Task", "TrainError", "TrainInterrupted", "TrainOptions", "train",
    "save_checkpoint", "load_checkpoint", "load_model_weights", "EpochSampler", "read_metrics", "Trainer",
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

    def saved_config(self, saved: dict) -> dict:
        """A run folder's saved task config as :meth:`config` would write it today (a task whose
        config shape changed maps older runs here, so that ``--resume`` compares like with like)."""
        return saved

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

    @classmethod
    def from_config(cls, train: Any, **kwargs: Any) -> TrainOptions:
        """The options of a task config's ``train:`` section
        (:class:`colibri_train.task_config.TrainConfig`) plus ``out``, ``device``, ``resume`` ..."""
        return cls(**train.model_dump(), **kwargs)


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


def _check_run_folder(opts: TrainOptions, out: Path, is_main: bool) -> None:
    """One-line errors for a run folder that cannot be used (before any work)."""
    if out.exists() and not out.is_dir():
        raise TrainError(f"{out}: run path exists and is not a folder")
    if opts.resume and not run_is_started(out):
        raise TrainError(f"{out}: --resume, but the folder holds no training run (no config.yaml, last.pt or "
                         "best.pt); drop --resume to start a new run there")
    if is_main:
        from colibri_core.paths import check_output_dir

        check_output_dir(out, "--out")  # before any work: a read-only or impossible run folder is one line


def _run_checkpoints(task: Task, opts: TrainOptions, out: Path, task_cfg: dict) -> tuple[dict | None, dict | None]:
    """(the checkpoint to resume from, the one to fine-tune from), either None. On ``--resume``
    the run must be this task's with this config; without it the folder must hold no run."""
    resume_ckpt = None
    if opts.resume:
        cfg_path = out / "config.yaml"
        if cfg_path.is_file():
            try:
                saved = yaml.safe_load(cfg_path.read_text(encoding="utf-8")) or {}
            except yaml.YAMLError:
                saved = {}
            if saved.get("task") not in (None, task.name):
                raise TrainError(f"{out}: is a '{saved.get('task')}' run, not a '{task.name}' one")
            saved_cfg = saved.get("task_config")
            diff = _first_difference(task.saved_config(saved_cfg) if saved_cfg is not None else None, task_cfg)
            if saved_cfg is not None and diff:
                raise TrainError(f"{out}: --resume with a different task config (key '{diff}' differs); "
                                 "resume with the run's own config or start a new run")
        if (out / "last.pt").is_file():
            resume_ckpt = load_checkpoint(out / "last.pt", expected_task=task.name)
        elif out.is_dir() and (out / "best.pt").is_file():
            resume_ckpt = load_checkpoint(out / "best.pt", expected_task=task.name)
        # else: killed before its first checkpoint -> start from step 0 in the same folder
    elif out.is_dir() and run_is_started(out):
        raise TrainError(f"{out}: already holds a training run; pass --resume to continue it or "
                         "choose another --out (nothing was overwritten)")
    init_ckpt = load_checkpoint(opts.init, expected_task=task.name) if (opts.init is not None and
                                                                        resume_ckpt is None) else None
    return resume_ckpt, init_ckpt


class Trainer:
    """The state of one run (model, optimizer, data, step, epoch, rank / world, losses, best
    score) and its loop; validation, checkpoints, logging, progress, the time budget, signals and
    the lr schedule are hooks (:mod:`colibri_train.hooks`). Constructing it checks and prepares the
    run folder, seeds, builds the model and data, and restores a resumed run."""

    def __init__(self, task: Task, opts: TrainOptions, out: Path, device: str = "cpu", rank: int = 0,
                 world: int = 1) -> None:
        self.task, self.opts, self.out, self.device = task, opts, Path(out), device
        self.rank, self.world, self.ddp, self.is_main = rank, world, world > 1, rank == 0
        self.last_path, self.best_path = self.out / "last.pt", self.out / "best.pt"
        self.metrics_path, self.cfg_path = self.out / "metrics.jsonl", self.out / "config.yaml"
        _check_run_folder(opts, self.out, self.is_main)
        self.task_cfg = plain(task.config())
        resume_ckpt, init_ckpt = _run_checkpoints(task, opts, self.out, self.task_cfg)
        _seed_all(opts.seed + rank)
        self._build(init_ckpt, resume_ckpt)
        self.step, self.epoch, self.batch_in_epoch = 0, 0, 0
        self.best_score, self.last_val = math.inf, {}
        if resume_ckpt is not None:
            self._restore(resume_ckpt)
        if self.ddp:
            from torch.nn.parallel import DistributedDataParallel

            self.model = DistributedDataParallel(self.model, device_ids=[device] if device.startswith("cuda")
                                                 else None)
        self.net = self.model.module if self.ddp else self.model
        self._prepare_folder(resumed=resume_ckpt is not None)
        self.dev_type = "cuda" if device.startswith("cuda") else "cpu"
        self.amp_dtype = torch.float16 if device.startswith("cuda") else torch.bfloat16
        self.scaler = torch.amp.GradScaler("cuda") if (opts.amp and device.startswith("cuda")) else None
        self.window_losses: list[float] = []  # losses since the last log line
        self.all_losses: list[float] = []
        self.validated_at = self.step if (resume_ckpt is not None and self.step >= self.total) else -1
        self.t_start = 0.0  # time.perf_counter() when the loop starts
        self.batch: dict = {}
        self.loss: torch.Tensor | None = None
        self.loss_value, self.logs = math.nan, {}
        self.interrupt_requested = False
        self.hooks: list[HookBase] = []

    def _build(self, init_ckpt: dict | None, resume_ckpt: dict | None) -> None:
        """Datasets, model (fine-tuning / resumed weights), optimizer, the train loader, total steps."""
        task, opts = self.task, self.opts
        self.train_ds, self.val_ds = task.datasets()
        if len(self.train_ds) == 0:
            raise TrainError("the training set is empty")
        self.model = task.build_model().to(self.device)
        if init_ckpt is not None:
            load_model_weights(self.model, init_ckpt["model"], opts.init)
        if resume_ckpt is not None:
            load_model_weights(self.model, resume_ckpt["model"], self.last_path)
        self.optimizer = task.optimizer(self.model, opts.lr)
        self.sampler = EpochSampler(len(self.train_ds), seed=opts.seed, rank=self.rank, world=self.world,
                                    batch=opts.batch)
        kw: dict[str, Any] = {"batch_size": opts.batch, "sampler": self.sampler, "num_workers": opts.workers,
                              "drop_last": False, "pin_memory": self.device.startswith("cuda")}
        if task.collate_fn is not None:
            kw["collate_fn"] = task.collate_fn
        if opts.workers > 0:
            kw["persistent_workers"] = False
        # a private generator: creating a loader iterator (worker base seed) must not draw from the global
        # RNG, or a run resumed mid-epoch would diverge from an uninterrupted one
        self.loader_gen = torch.Generator()
        self.loader = torch.utils.data.DataLoader(self.train_ds, generator=self.loader_gen, **kw)
        self.steps_per_epoch = max(1, math.ceil(self.sampler.per_rank() / opts.batch))
        self.total = int(opts.steps) if opts.steps is not None else int(opts.epochs or 1) * self.steps_per_epoch
        if self.total <= 0:
            raise TrainError("--steps / --epochs must give at least one step")

    def _restore(self, ckpt: dict) -> None:
        """Optimizer state, step, epoch, position in the epoch, best score, metrics and RNG of a checkpoint."""
        if ckpt.get("optimizer") is not None:
            try:
                self.optimizer.load_state_dict(ckpt["optimizer"])
            except (ValueError, KeyError) as exc:
                raise TrainError(f"{self.last_path}: optimizer state does not fit this model ({exc})") from None
        self.step = int(ckpt["step"])
        self.epoch = int(ckpt.get("epoch", 0))
        extra = ckpt.get("extra") or {}
        self.batch_in_epoch = int(extra.get("batch_in_epoch", 0))
        self.best_score = float(extra.get("best_score", math.inf) if extra.get("best_score") is not None
                                else math.inf)
        self.last_val = dict(ckpt.get("metrics") or {})
        _set_rng_state(ckpt.get("rng"))
        if self.world != int(extra.get("world", self.world)):
            self.batch_in_epoch = 0  # a different world size re-shards; restart the interrupted epoch

    def _prepare_folder(self, resumed: bool) -> None:
        """config.yaml; metrics.jsonl cut back to the resumed step (or removed for a new run)."""
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            _write_yaml_atomic(self.cfg_path, {
                "task": self.task.name, "task_config": self.task_cfg,
                "train": {k: v for k, v in asdict(self.opts).items() if k != "stop_after"},
                "world_size": self.world})
            if resumed:
                _truncate_metrics(self.metrics_path, self.step)
            elif self.metrics_path.exists():
                self.metrics_path.unlink()
        self.barrier()

    # --- used by the hooks

    def barrier(self) -> None:
        """Wait for all DDP ranks (no-op in a single process)."""
        if self.ddp:
            import torch.distributed as dist

            dist.barrier()

    def save(self, path: Path, metrics: dict, with_optimizer: bool = True) -> None:
        """Write a checkpoint of the current state (rank 0 only)."""
        if not self.is_main:
            return
        best = self.best_score if math.isfinite(self.best_score) else None
        save_checkpoint(path, task_name=self.task.name, model=self.net,
                        optimizer=self.optimizer if with_optimizer else None, step=self.step, epoch=self.epoch,
                        config={"task": self.task.name, **self.task_cfg}, metrics=metrics, rng=_rng_state(),
                        extra={"batch_in_epoch": self.batch_in_epoch, "best_score": best, "world": self.world,
                               "total_steps": self.total})

    def call(self, event: str, *args: Any, reverse: bool = False) -> None:
        """Call ``event`` on every hook, in list order (or reversed)."""
        for hook in reversed(self.hooks) if reverse else self.hooks:
            getattr(hook, event)(self, *args)

    def register(self, hooks: Sequence[HookBase]) -> None:
        """Add hooks (they run after those already registered)."""
        self.hooks.extend(hooks)

    def request_interrupt(self) -> None:
        """End the run at the end of the current step as on Ctrl-C (``last.pt``, :class:`TrainInterrupted`)."""
        self.interrupt_requested = True

    # --- the loop

    def run(self) -> dict:
        """Train to ``total`` steps; the final metrics (see :func:`train`)."""
        self.call("before_train")
        self.t_start = time.perf_counter()
        self.model.train()
        try:
            self._loop()
        except StopTraining:
            return {"step": self.step, "epoch": self.epoch, "stopped": True}
        except KeyboardInterrupt:
            self.call("on_interrupt")
            raise TrainInterrupted(f"interrupted at step {self.step}/{self.total}; {self.last_path} saved, continue "
                                   "with --resume") from None
        finally:
            self.call("after_loop", reverse=True)
        self.call("after_train")
        return self.result()

    def _loop(self) -> None:
        while self.step < self.total:
            self._start_epoch()
            finished_epoch = True
            for batch in self.loader:
                self.call("before_step")
                self.run_step(batch)
                self.call("after_update")
                self.loss_value = float(self.loss.detach())
                self.window_losses.append(self.loss_value)
                self.all_losses.append(self.loss_value)
                self.call("after_step")
                if self.step % self.opts.log_every == 0:
                    self.window_losses = []
                if self.interrupt_requested:
                    raise KeyboardInterrupt
                if self.step >= self.total:
                    finished_epoch = self.batch_in_epoch >= self.steps_per_epoch
                    break
            if finished_epoch:
                self.epoch += 1
                self.batch_in_epoch = 0

    def _start_epoch(self) -> None:
        """Data order of the (possibly resumed) epoch: sampler epoch and start, loader and dataset seeds."""
        self.sampler.set_epoch(self.epoch)
        self.sampler.set_start(self.batch_in_epoch * self.opts.batch)
        self.loader_gen.manual_seed(self.opts.seed * 1_000_003 + self.epoch * 101 + self.rank)
        if hasattr(self.train_ds, "set_epoch"):
            self.train_ds.set_epoch(self.epoch)

    def run_step(self, batch: dict) -> None:
        """Forward, backward (AMP-scaled when on CUDA with ``amp``), clip, optimizer step; counts the step."""
        opts, optimizer = self.opts, self.optimizer
        batch = {k: (v.to(self.device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
        with torch.autocast(self.dev_type, dtype=self.amp_dtype, enabled=opts.amp):
            loss, logs = self.task.compute_loss(self.model, batch)
        if not torch.isfinite(loss):
            raise TrainError(f"step {self.step}: the loss is not finite ({loss.item()}); lower --lr")
        optimizer.zero_grad(set_to_none=True)
        if self.scaler is not None:
            self.scaler.scale(loss).backward()
            if opts.grad_clip:
                self.scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), opts.grad_clip)
            self.scaler.step(optimizer)
            self.scaler.update()
        else:
            loss.backward()
            if opts.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), opts.grad_clip)
            optimizer.step()
        self.step += 1
        self.batch_in_epoch += 1
        self.batch, self.loss, self.logs = batch, loss, logs

    def result(self) -> dict:
        """``step``, ``epoch``, ``train_loss`` (mean of the last log window), ``best_val_score``, last validation."""
        n = max(1, self.opts.log_every)
        return {"step": self.step, "epoch": self.epoch,
                "train_loss": float(np.mean(self.all_losses[-n:])) if self.all_losses else None,
                "best_val_score": self.best_score if math.isfinite(self.best_score) else None, **self.last_val}


# ----------------------------------------------------------------------------- train


def train(task: Task, opts: TrainOptions, hooks: Sequence[HookBase] = ()) -> dict:
    """Train ``task`` into the run folder ``opts.out``; returns the final metrics
    (``step``, ``epoch``, ``train_loss``, ``best_val_score`` and the last validation's).
    ``hooks`` run after the built-in ones (:func:`colibri_train.hooks.default_hooks`)."""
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
    try:
        trainer = Trainer(task, opts, out, device, rank, world)
        trainer.register([*default_hooks(trainer), *hooks])
        return trainer.run()
    finally:
        if ddp and dist.is_initialized():
            dist.destroy_process_group()
