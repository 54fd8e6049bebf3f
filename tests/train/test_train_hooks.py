"""The training loop's hooks (colibri_train.hooks): event order, early stop, time budget, best.pt,
last.pt, SIGTERM / Ctrl-C, the lr schedule."""

import math
import os
import signal
from pathlib import Path

import pytest
import torch
from train_fixtures import toy_task  # noqa: E402

from colibri_train.checkpoint import load_checkpoint
from colibri_train.engine import TrainError, TrainInterrupted, TrainOptions, read_metrics, train
from colibri_train.hooks import BestCheckpoint, HookBase, StopTraining, lr_factor

torch.set_num_threads(1)


def _opts(out, **kw):
    base = dict(steps=4, batch=3, lr=1e-2, val_every=2, ckpt_every=100, log_every=2, progress=False, seed=3)
    base.update(kw)
    return TrainOptions(out=Path(out), **base)


class Recorder(HookBase):
    """Records (event, step) and what the run folder held at each after_step."""

    def __init__(self):
        self.calls = []
        self.seen_lines = {}

    def _record(self, event, trainer):
        self.calls.append((event, trainer.step))

    def after_step(self, trainer):
        self._record("after_step", trainer)
        self.seen_lines[trainer.step] = [(m["kind"], m["step"]) for m in read_metrics(trainer.out)]

    def after_validation(self, trainer, metrics):
        self._record("after_validation", trainer)
        assert "val_score" in metrics


for _event in ("before_train", "before_step", "after_update", "on_interrupt", "after_loop", "after_train"):
    setattr(Recorder, _event, lambda self, trainer, _e=_event: self._record(_e, trainer))


def test_a_custom_hook_sees_every_event_in_order(tmp_path):
    rec = Recorder()
    res = train(toy_task(), _opts(tmp_path / "run"), hooks=[rec])
    assert res["step"] == 4
    step = [("before_step", 0), ("after_update", 1), ("after_step", 1),
            ("before_step", 1), ("after_update", 2), ("after_validation", 2), ("after_step", 2),
            ("before_step", 2), ("after_update", 3), ("after_step", 3),
            ("before_step", 3), ("after_update", 4), ("after_validation", 4), ("after_step", 4)]
    assert rec.calls == [("before_train", 0), *step, ("after_loop", 4), ("after_train", 4)]
    # the built-in hooks ran first within each event: train line, then val line, of the same step
    assert rec.seen_lines[2] == [("train", 2), ("val", 2)]
    assert rec.seen_lines[4] == [("train", 2), ("val", 2), ("train", 4), ("val", 4)]


def test_stop_training_from_a_hook_ends_without_final_save(tmp_path):
    class StopAt3(Recorder):
        def after_step(self, trainer):
            super().after_step(trainer)
            if trainer.step == 3:
                raise StopTraining

    rec = StopAt3()
    res = train(toy_task(), _opts(tmp_path / "run", steps=8, ckpt_every=2), hooks=[rec])
    assert res == {"step": 3, "epoch": 0, "stopped": True}
    assert rec.calls[-2:] == [("after_step", 3), ("after_loop", 3)]          # no after_train
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 2        # the periodic one, not step 3


class Clock(HookBase):
    """Lets 100 s pass per step (moves the loop's start time back)."""

    def before_step(self, trainer):
        trainer.t_start -= 100.0


def test_time_budget_makes_the_step_it_is_spent_the_last_one(tmp_path):
    run = tmp_path / "run"
    res = train(toy_task(), _opts(run, steps=10, val_every=100, time_budget_s=250.0), hooks=[Clock()])
    assert res["step"] == 3 and res["best_val_score"] is not None              # 300 s > 250 s after step 3
    ck = load_checkpoint(run / "last.pt")
    assert ck["step"] == 3 and ck["extra"]["total_steps"] == 3
    lines = read_metrics(run)
    assert [(m["kind"], m["step"]) for m in lines] == [("train", 2), ("train", 3), ("val", 3)]
    assert (run / "best.pt").is_file()
    # --resume without a budget goes on to the run's --steps
    assert train(toy_task(), _opts(run, steps=10, val_every=100, resume=True))["step"] == 10


def test_best_checkpoint_is_written_only_when_the_score_improves(tmp_path):
    scores = iter([5.0, 3.0, 4.0, 3.0, 1.0, 2.0])
    task = toy_task()
    task.validate = lambda model, loader: {"val_score": next(scores)}

    class BestStep(HookBase):
        def __init__(self):
            self.best_steps = []

        def after_validation(self, trainer, metrics):
            self.best_steps.append(load_checkpoint(trainer.best_path)["step"])

    rec = BestStep()
    res = train(task, _opts(tmp_path / "run", steps=6, val_every=1), hooks=[rec])
    assert rec.best_steps == [1, 2, 2, 2, 5, 5]                               # 3.0 again is no improvement
    best = load_checkpoint(tmp_path / "run" / "best.pt")
    assert best["metrics"]["val_score"] == 1.0 and best["optimizer"] is None
    assert res["best_val_score"] == 1.0 and res["val_score"] == 2.0


def test_best_checkpoint_hook_alone():
    class FakeTrainer:
        best_score = math.inf
        saved = []

        def save(self, path, metrics, with_optimizer=True):
            self.saved.append((path, metrics["val_score"], with_optimizer))

    tr = FakeTrainer()
    hook = BestCheckpoint(Path("best.pt"))
    for s in (2.0, 2.0, float("nan"), 3.0, 0.5):
        hook.after_validation(tr, {"val_score": s})
    assert tr.saved == [(Path("best.pt"), 2.0, False), (Path("best.pt"), 0.5, False)] and tr.best_score == 0.5


def test_sigterm_saves_last_pt_raises_and_restores_the_handler(tmp_path):
    hits = []

    def guard(signum, frame):  # would catch a SIGTERM the engine did not take over
        hits.append(signum)

    class Term(Recorder):
        def after_update(self, trainer):
            super().after_update(trainer)
            if trainer.step == 3:
                os.kill(os.getpid(), signal.SIGTERM)

    previous = signal.signal(signal.SIGTERM, guard)
    try:
        rec = Term()
        with pytest.raises(TrainInterrupted, match=r"interrupted at step 3/8; .*last.pt saved"):
            train(toy_task(), _opts(tmp_path / "run", steps=8), hooks=[rec])
        assert signal.getsignal(signal.SIGTERM) is guard and hits == []
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert rec.calls[-3:] == [("after_step", 3), ("on_interrupt", 3), ("after_loop", 3)]    # at the step's end
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 3


def test_ctrl_c_in_a_step_saves_last_pt_and_resume_finishes(tmp_path):
    class CtrlC(HookBase):
        def after_step(self, trainer):
            if trainer.step == 2:
                raise KeyboardInterrupt

    run = tmp_path / "run"
    with pytest.raises(TrainInterrupted):
        train(toy_task(), _opts(run, steps=5), hooks=[CtrlC()])
    assert load_checkpoint(run / "last.pt")["step"] == 2
    assert train(toy_task(), _opts(run, steps=5, resume=True))["step"] == 5


def test_resuming_a_finished_run_without_last_pt_writes_it(tmp_path):
    run = tmp_path / "run"
    train(toy_task(), _opts(run, val_every=4))                                # best.pt at step 4 only
    (run / "last.pt").unlink()
    res = train(toy_task(), _opts(run, val_every=4, resume=True))                          # resumes from best.pt: done
    assert res["step"] == 4 and load_checkpoint(run / "last.pt")["step"] == 4


def test_lr_schedule():
    assert [lr_factor("constant", 4, s, 100) for s in (0, 1, 3, 4, 50)] == [0.25, 0.5, 1.0, 1.0, 1.0]
    assert lr_factor("cosine", 0, 0, 10) == 1.0 and lr_factor("cosine", 0, 10, 10) == pytest.approx(0.0)
    assert lr_factor("cosine", 0, 5, 10) == pytest.approx(0.5)
    with pytest.raises(TrainError, match="lr_schedule 'step'"):
        lr_factor("step", 0, 0, 10)


def test_lr_schedule_hook_sets_the_logged_lr(tmp_path):
    train(toy_task(), _opts(tmp_path / "run", steps=4, log_every=1, lr_schedule="cosine", lr=0.1))
    lrs = [m["lr"] for m in read_metrics(tmp_path / "run") if m["kind"] == "train"]
    assert lrs == pytest.approx([0.1 * 0.5 * (1 + math.cos(math.pi * s / 4)) for s in range(4)])
