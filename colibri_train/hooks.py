"""The hooks of the training loop in :mod:`colibri_train.engine` (detectron2 / Lightning style).

:class:`~colibri_train.engine.Trainer` holds the state (model, optimizer, step, epoch, run folder,
rank / world, losses, best score) and runs a short loop; everything else is one hook each. The
loop calls::

    before_train                                     once
    per step: before_step, [optimizer step], after_update, [loss read back], after_step
    after_validation(metrics)                        rank 0, from Validation
    on_interrupt                                     Ctrl-C / SIGTERM, before TrainInterrupted
    after_loop                                       always, in ``finally``, in reverse order
    after_train                                      the loop ran to its end

Events go to the hooks in list order (``after_loop`` in reverse). :func:`default_hooks` orders
them so that a step's train line is written before its validation line, ``best.pt`` after the
validation line and ``last.pt`` after both. A hook ends the run early by raising
:class:`StopTraining` (no final save) or asks for an interrupt with
``trainer.request_interrupt()`` (honoured at the end of the step: ``last.pt``, TrainInterrupted).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from colibri_train.checkpoint import plain

if TYPE_CHECKING:
    from colibri_train.engine import Trainer


class StopTraining(Exception):  # noqa: N818
    """Raised by a hook: end the run now, without the final validation and save."""


class HookBase:
    """A no-op hook; subclasses override the events they need (see the module docstring)."""

    def before_train(self, trainer: Trainer) -> None:
        """Once, before the first step (after the run folder is prepared)."""

    def before_step(self, trainer: Trainer) -> None:
        """Before the forward pass of each step (``trainer.step`` is the step about to run)."""

    def after_update(self, trainer: Trainer) -> None:
        """After the optimizer step (``trainer.step`` counted), before the loss is read back."""

    def after_step(self, trainer: Trainer) -> None:
        """After each step; ``trainer.loss_value`` / ``trainer.logs`` hold its loss."""

    def after_validation(self, trainer: Trainer, metrics: dict[str, float]) -> None:
        """After each validation, on rank 0 only."""

    def on_interrupt(self, trainer: Trainer) -> None:
        """Ctrl-C or SIGTERM reached the loop; :class:`TrainInterrupted` follows."""

    def after_loop(self, trainer: Trainer) -> None:
        """Always once the loop ends (finished, stopped, interrupted or failed)."""

    def after_train(self, trainer: Trainer) -> None:
        """The loop ran to its last step (not after a stop, an interrupt or an error)."""


def append_metrics(path: Path, obj: dict) -> None:
    """Append one JSON line to ``metrics.jsonl`` (one ``write`` call: a kill leaves whole lines)."""
    line = (json.dumps(plain(obj), allow_nan=False) + "\n").encode()
    fd = os.open(str(path), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)


def lr_factor(schedule: str, warmup_steps: int, step: int, total: int) -> float:
    """The learning-rate multiplier at ``step``: linear warmup, then constant or cosine to ``total``."""
    f = 1.0
    if warmup_steps > 0 and step < warmup_steps:
        f = (step + 1) / warmup_steps
    if schedule == "cosine":
        f *= 0.5 * (1.0 + math.cos(math.pi * min(1.0, step / max(1, total))))
    elif schedule != "constant":
        from colibri_train.engine import TrainError

        raise TrainError(f"lr_schedule '{schedule}': expected 'constant' or 'cosine'")
    return f


class LRSchedule(HookBase):
    """Sets every parameter group's learning rate before each step."""

    def before_step(self, trainer: Trainer) -> None:
        o = trainer.opts
        for g in trainer.optimizer.param_groups:
            g["lr"] = o.lr * lr_factor(o.lr_schedule, o.warmup_steps, trainer.step, trainer.total)


class TimeBudget(HookBase):
    """Once ``budget_s`` seconds passed since the loop started, the current step is the last one
    (it is then logged, validated and saved like any last step)."""

    def __init__(self, budget_s: float | None) -> None:
        self.budget_s = budget_s

    def after_update(self, trainer: Trainer) -> None:
        if self.budget_s is not None and time.perf_counter() - trainer.t_start > self.budget_s:
            trainer.total = trainer.step


class MetricsLogger(HookBase):
    """``metrics.jsonl`` on rank 0: a train line every ``log_every`` steps and at the last step
    (mean loss of the window, lr, frames/s, the task's extra scalars), a line per validation."""

    def __init__(self, path: Path, every: int) -> None:
        self.path, self.every = path, every
        self.t_window: float | None = None
        self.frames = 0

    def after_step(self, trainer: Trainer) -> None:
        first = next(iter(trainer.batch.values()))
        self.frames += int(first.shape[0]) if torch.is_tensor(first) else trainer.opts.batch
        if not trainer.is_main or not (trainer.step % self.every == 0 or trainer.step == trainer.total):
            return
        t_window = trainer.t_start if self.t_window is None else self.t_window
        dt = max(1e-9, time.perf_counter() - t_window)
        append_metrics(self.path, {
            "kind": "train", "step": trainer.step, "epoch": trainer.epoch, "time": time.time(),
            "loss": float(np.mean(trainer.window_losses)), "lr": trainer.optimizer.param_groups[0]["lr"],
            "frames_per_s": self.frames * trainer.world / dt, **{k: float(v) for k, v in trainer.logs.items()}})
        self.t_window, self.frames = time.perf_counter(), 0

    def after_validation(self, trainer: Trainer, metrics: dict[str, float]) -> None:
        append_metrics(self.path, {"kind": "val", "step": trainer.step, "epoch": trainer.epoch, "time": time.time(),
                                   **metrics})


class Validation(HookBase):
    """Validates every ``every`` steps and at the last step (rank 0; the other ranks wait).

    Without a validation set the score is the mean training loss of the current log window."""

    def __init__(self, every: int) -> None:
        self.every = every

    def after_step(self, trainer: Trainer) -> None:
        if trainer.step % self.every == 0 or trainer.step == trainer.total:
            self.validate(trainer)
            trainer.validated_at = trainer.step

    def after_train(self, trainer: Trainer) -> None:
        if trainer.validated_at != trainer.step and trainer.step > 0:
            self.validate(trainer)

    def validate(self, trainer: Trainer) -> dict[str, float]:
        """Run one validation; ``trainer.last_val`` (as of this rank) is returned."""
        if trainer.is_main:
            metrics = self.evaluate(trainer)
            trainer.last_val = metrics
            trainer.call("after_validation", metrics)
        trainer.barrier()
        return trainer.last_val

    @staticmethod
    def evaluate(trainer: Trainer) -> dict[str, float]:
        """The task's metrics on the validation set, in eval mode under ``no_grad`` (and autocast)."""
        task, o, val_ds = trainer.task, trainer.opts, trainer.val_ds
        if val_ds is None or len(val_ds) == 0:
            return {"val_score": float(np.mean(trainer.window_losses)) if trainer.window_losses else math.inf}
        kw: dict[str, Any] = {"batch_size": getattr(task, "val_batch", None) or o.batch, "shuffle": False,
                              "num_workers": o.workers, "generator": torch.Generator()}
        if task.collate_fn is not None:
            kw["collate_fn"] = task.collate_fn
        loader = torch.utils.data.DataLoader(val_ds, **kw)
        trainer.net.eval()
        with torch.no_grad(), torch.autocast(trainer.dev_type, dtype=trainer.amp_dtype, enabled=o.amp):
            metrics = {k: float(v) for k, v in task.validate(trainer.net, loader).items()}
        trainer.net.train()
        if "val_score" not in metrics:
            from colibri_train.engine import TrainError

            raise TrainError(f"task '{task.name}': validate() must return 'val_score'")
        return metrics


class BestCheckpoint(HookBase):
    """``best.pt`` (weights, no optimizer state) whenever ``val_score`` beats the best so far."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def after_validation(self, trainer: Trainer, metrics: dict[str, float]) -> None:
        if metrics["val_score"] < trainer.best_score:
            trainer.best_score = metrics["val_score"]
            trainer.save(self.path, metrics, with_optimizer=False)  # weights for use; last.pt resumes


class PeriodicCheckpoint(HookBase):
    """``last.pt`` every ``every`` steps and at the last step, on an interrupt, and at the end of
    a run that never wrote one (e.g. resumed when already finished)."""

    def __init__(self, path: Path, every: int) -> None:
        self.path, self.every = path, every

    def after_step(self, trainer: Trainer) -> None:
        if trainer.step % self.every == 0 or trainer.step == trainer.total:
            trainer.save(self.path, trainer.last_val)

    def on_interrupt(self, trainer: Trainer) -> None:
        trainer.save(self.path, trainer.last_val)

    def after_train(self, trainer: Trainer) -> None:
        if trainer.is_main and not self.path.is_file():
            trainer.save(self.path, trainer.last_val)


class StopAfter(HookBase):
    """Testing aid: end the loop at step ``n`` without a final save, as if the process was killed."""

    def __init__(self, n: int | None) -> None:
        self.n = n

    def after_step(self, trainer: Trainer) -> None:
        if self.n is not None and self.n <= trainer.step < trainer.total:
            raise StopTraining


class Signals(HookBase):
    """SIGTERM asks for an interrupt at the end of the current step (``last.pt`` is saved and
    :class:`TrainInterrupted` raised, as for Ctrl-C); the previous handler comes back after the loop."""

    def __init__(self) -> None:
        self.old_handler: Any = None

    def before_train(self, trainer: Trainer) -> None:
        def on_sigterm(signum, frame) -> None:  # noqa: ARG001
            trainer.request_interrupt()

        try:
            self.old_handler = signal.signal(signal.SIGTERM, on_sigterm)
        except ValueError:  # not the main thread
            self.old_handler = None

    def after_loop(self, trainer: Trainer) -> None:
        if self.old_handler is not None:
            with contextlib.suppress(ValueError):
                signal.signal(signal.SIGTERM, self.old_handler)


class Progress(HookBase):
    """A rich progress bar with the loss, the last validation score and the ETA (rank 0, if enabled)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.bar: Any = None

    def before_train(self, trainer: Trainer) -> None:
        if not self.enabled:
            return
        from colibri_core.progress import progress_bar

        self.bar = progress_bar("{task.description}", "loss {task.fields[loss]}", "{task.fields[info]}")
        self.bar.start()
        self.task = self.bar.add_task(trainer.task.name, total=trainer.total, completed=trainer.step, loss="-",
                                      info="")

    def after_step(self, trainer: Trainer) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=trainer.step, loss=f"{trainer.loss_value:.4g}")

    def after_validation(self, trainer: Trainer, metrics: dict[str, float]) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=trainer.step, info=f"val {metrics['val_score']:.4g}")

    def on_interrupt(self, trainer: Trainer) -> None:
        self.after_loop(trainer)  # before last.pt is saved

    def after_loop(self, trainer: Trainer) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


def default_hooks(trainer: Trainer) -> list[HookBase]:
    """The engine's hooks for ``trainer.opts``, in the order they must run."""
    o = trainer.opts
    return [Signals(), LRSchedule(), TimeBudget(o.time_budget_s), Progress(o.progress and trainer.is_main),
            MetricsLogger(trainer.metrics_path, o.log_every), Validation(o.val_every),
            BestCheckpoint(trainer.best_path), PeriodicCheckpoint(trainer.last_path, o.ckpt_every),
            StopAfter(o.stop_after)]
