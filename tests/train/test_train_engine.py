"""The shared training engine on a toy task: run folder, exact resume, kill + resume,
fine-tuning init, checkpoint errors, DDP (Gloo, CPU)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from train_fixtures import toy_task  # noqa: E402

from colibri_train.checkpoint import CheckpointError, load_checkpoint, load_model_weights, save_checkpoint
from colibri_train.engine import TrainError, TrainOptions, read_metrics, train

TESTS = Path(__file__).resolve().parents[1]   # tests/ (the helper modules)


def _opts(out, **kw):
    base = dict(steps=12, batch=3, lr=1e-2, val_every=5, ckpt_every=4, log_every=2, progress=False, seed=3)
    base.update(kw)
    return TrainOptions(out=Path(out), **base)


def _weights(path):
    return load_checkpoint(path, expected_task="toy")["model"]


def test_run_folder_contents_and_weights_only(tmp_path):
    res = train(toy_task(), _opts(tmp_path / "run"))
    run = tmp_path / "run"
    assert res["step"] == 12 and res["best_val_score"] is not None
    for name in ("config.yaml", "metrics.jsonl", "last.pt", "best.pt"):
        assert (run / name).is_file()
    ck = torch.load(run / "last.pt", weights_only=True)
    assert ck["task"] == "toy" and ck["step"] == 12 and ck["config"]["n_train"] == 10
    lines = read_metrics(run)
    train_steps = [m["step"] for m in lines if m["kind"] == "train"]
    assert train_steps == [2, 4, 6, 8, 10, 12]
    vals = [m for m in lines if m["kind"] == "val"]
    assert [m["step"] for m in vals] == [5, 10, 12]
    best = load_checkpoint(run / "best.pt")
    assert best["metrics"]["val_score"] == pytest.approx(min(m["val_score"] for m in vals))


def test_resume_is_exact(tmp_path):
    train(toy_task(), _opts(tmp_path / "a"))
    part = train(toy_task(), _opts(tmp_path / "b", stop_after=7))     # "killed" at 7, last.pt is from step 4
    assert part.get("stopped") and load_checkpoint(tmp_path / "b" / "last.pt")["step"] == 4
    res = train(toy_task(), _opts(tmp_path / "b", resume=True))
    assert res["step"] == 12
    wa, wb = _weights(tmp_path / "a" / "last.pt"), _weights(tmp_path / "b" / "last.pt")
    for k in wa:
        assert torch.allclose(wa[k], wb[k], atol=1e-6), k
    steps = [m["step"] for m in read_metrics(tmp_path / "b") if m["kind"] == "train"]
    assert steps == sorted(set(steps)) == [2, 4, 6, 8, 10, 12]            # lines past step 4 re-logged once


def test_existing_run_is_refused_and_kept(tmp_path):
    run = tmp_path / "run"
    train(toy_task(), _opts(run, steps=4))
    before = (run / "last.pt").read_bytes()
    with pytest.raises(TrainError, match="already holds a training run"):
        train(toy_task(), _opts(run, steps=4))
    assert (run / "last.pt").read_bytes() == before
    with pytest.raises(TrainError, match="different task config"):
        train(toy_task(width=5), _opts(run, steps=8, resume=True))
    with pytest.raises(TrainError, match="is a 'toy' run, not a 'other' one"):
        train(toy_task(name="other"), _opts(run, steps=8, resume=True))


def test_resume_extends_steps_and_init_finetunes(tmp_path):
    run = tmp_path / "run"
    train(toy_task(), _opts(run, steps=4))
    assert train(toy_task(), _opts(run, steps=9, resume=True))["step"] == 9
    # --init: weights only, a fresh step count; lr 0 keeps the initial weights
    ft = tmp_path / "ft"
    res = train(toy_task(), _opts(ft, steps=2, lr=0.0, init=run / "last.pt"))
    assert res["step"] == 2
    w0, w1 = _weights(run / "last.pt"), _weights(ft / "last.pt")
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    with pytest.raises(CheckpointError, match="another model"):
        train(toy_task(width=6), _opts(tmp_path / "ft2", steps=2, init=run / "last.pt"))


def test_checkpoint_error_lines(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="not a readable checkpoint") as ei:
        load_checkpoint(bad)
    assert "\n" not in str(ei.value)
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a ColibriDoc checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    model = torch.nn.Linear(2, 3)
    save_checkpoint(tmp_path / "p.pt", task_name="pose", model=model, step=1, epoch=0, config={"a": Path("/x")},
                    metrics={"m": float("nan")})
    with pytest.raises(CheckpointError, match="is a 'pose' checkpoint, expected a 'tep' one"):
        load_checkpoint(tmp_path / "p.pt", expected_task="tep")
    ck = load_checkpoint(tmp_path / "p.pt", expected_task="pose")
    assert ck["config"] == {"a": "/x"} and ck["metrics"] == {"m": None}
    with pytest.raises(CheckpointError, match="another shape"):
        load_model_weights(torch.nn.Linear(2, 4), ck["model"], "p.pt")


SCRIPT = """
import sys; sys.path.insert(0, {tests!r})
import torch; torch.set_num_threads(1)
from pathlib import Path
from train_fixtures import toy_task
from colibri_train.engine import TrainOptions, train
r = train(toy_task(delay_s={delay}), TrainOptions(out=Path({out!r}), steps=40, batch=3, lr=1e-2, val_every=10,
          ckpt_every=5, log_every=5, progress=False, resume={resume}))
print("FINAL", r["step"])
"""


def test_killed_subprocess_resumes(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT.format(tests=str(TESTS), out=str(out), delay=0.05,
                                                                 resume=False)], env=env)
    deadline = time.time() + 60
    try:
        while time.time() < deadline:
            if (out / "last.pt").is_file() and any(m["step"] >= 12 for m in read_metrics(out)):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    killed_at = load_checkpoint(out / "last.pt")["step"]
    assert 5 <= killed_at < 40
    done = subprocess.run([sys.executable, "-c", SCRIPT.format(tests=str(TESTS), out=str(out), delay=0.0,
                                                               resume=True)],
                          env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "FINAL 40" in done.stdout
    assert load_checkpoint(out / "last.pt")["step"] == 40


def test_sigterm_saves_last_checkpoint(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT.format(tests=str(TESTS), out=str(out), delay=0.05,
                                                                 resume=False)],
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not any(m["step"] >= 7 for m in read_metrics(out)):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode != 0 and "continue with --resume" in err
    step = load_checkpoint(out / "last.pt")["step"]
    assert 7 <= step < 40


DDP_SCRIPT = """
import sys; sys.path.insert(0, {tests!r})
import torch; torch.set_num_threads(1)
from pathlib import Path
from train_fixtures import toy_task
from colibri_train.engine import TrainOptions, train
r = train(toy_task(n_train=12), TrainOptions(out=Path({out!r}), epochs=2, batch=2, lr=1e-2, val_every=100,
          ckpt_every=100, log_every=1, progress=False))
sys.stdout.write(f"RANK-DONE {{r['step']}}\\n")  # one write per rank: two ranks' prints interleaved word by word
sys.stdout.flush()
"""


def test_ddp_two_cpu_processes(tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT.format(tests=str(TESTS), out=str(tmp_path / "run")))
    torchrun = Path(sys.executable).parent / "torchrun"
    done = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node=2", str(script)],
                          capture_output=True, text=True, timeout=150, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("RANK-DONE 6") == 2          # 12 items / 2 ranks / batch 2 = 3 steps per epoch
    cfg = (tmp_path / "run" / "config.yaml").read_text()
    assert "world_size: 2" in cfg
    lines = read_metrics(tmp_path / "run")
    assert [m["step"] for m in lines if m["kind"] == "train"] == [1, 2, 3, 4, 5, 6]   # rank 0 writes alone
    assert json.dumps(lines[0])  # plain JSON
