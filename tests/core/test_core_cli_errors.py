"""The exit-code convention of the three commands (README "Exit codes"): a usage error exits 2,
a failure while running 1, an interruption 130, each with one ``error:`` line on stderr and no
traceback. Pinned for colibri-gen, colibri-train and colibri-dock with cheap failures (missing
inputs, a refused link, patched backends); nothing renders or trains."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from train_fixtures import make_tep_dataset  # noqa: E402
from typer.testing import CliRunner

from colibri_core import cli_errors
from colibri_core.cli_errors import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_USAGE, exc_line

runner = CliRunner()


def one_error_line(result, code: int, *words: str) -> str:
    """``result`` exited with ``code`` and printed exactly one ``error:`` line on stderr."""
    assert result.exit_code == code, (result.exit_code, result.output)
    assert "Traceback" not in result.output and not isinstance(result.exception, AssertionError)
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


# ----------------------------------------------------------------------------- the helper
def test_the_codes():
    assert (cli_errors.EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED) == (0, 1, 2, 130)


@pytest.mark.parametrize("helper, code", [(cli_errors.usage_error, 2), (cli_errors.runtime_failure, 1),
                                          (cli_errors.interrupted, 130)])
def test_each_helper_prints_one_line_on_stderr_and_exits_with_its_code(helper, code, capsys):
    with pytest.raises(typer.Exit) as info:
        helper("  --out x: cannot write it\n  Traceback (most recent call last):\n  more\n")
    assert info.value.exit_code == code
    out, err = capsys.readouterr()
    assert out == "" and err == "error: --out x: cannot write it\n"
    with pytest.raises(typer.Exit) as info:
        cli_errors.fail("", 7)
    assert info.value.exit_code == 7 and capsys.readouterr().err == "error: error\n"


def test_exc_line():
    assert exc_line(ValueError("first\nsecond")) == "first"
    assert exc_line(RuntimeError()) == "RuntimeError"
    assert exc_line(KeyError("tep_px")) == "missing key 'tep_px'"


def test_importing_the_helper_imports_no_typer():
    code = "import sys, colibri_core.cli_errors; assert 'typer' not in sys.modules, 'typer'"
    subprocess.run([sys.executable, "-c", code], check=True)


# ----------------------------------------------------------------------------- colibri-gen
def test_gen_usage_error_runtime_failure_interruption(tmp_path, monkeypatch):
    from colibri_gen import pipeline
    from colibri_gen.cli import app

    one_error_line(runner.invoke(app, ["verify", str(tmp_path / "missing")]), 2, "missing")
    one_error_line(runner.invoke(app, ["render", "--out", str(tmp_path / "o"), "--shard", "x"]), 2, "--shard")
    # verify that finds bad frames: it ran, the check failed (fixture frames carry no pose)
    r = runner.invoke(app, ["verify", str(make_tep_dataset(tmp_path / "ds", n=2, size=(64, 48)))])
    assert r.exit_code == 1 and "pose fields missing" in r.output and "Traceback" not in r.output

    def no_workers(*a, **k):
        raise pipeline.RenderError("worker could not start: no bpy")

    monkeypatch.setattr(pipeline, "run_render", no_workers)
    one_error_line(runner.invoke(app, ["render", "--out", str(tmp_path / "o")]), 1, "worker could not start")

    def interrupted(cfg, out, ids, **k):
        return pipeline.RunSummary(requested=len(ids), skipped=0, written=1, interrupted=True)

    monkeypatch.setattr(pipeline, "run_render", interrupted)
    r = runner.invoke(app, ["render", "--out", str(tmp_path / "o")])
    assert r.exit_code == 130 and "finished frames are intact, rerun with --resume" in r.stderr


# ----------------------------------------------------------------------------- colibri-train
def _export_folder(tmp_path: Path) -> Path:
    d = tmp_path / "models"
    d.mkdir()
    (d / "tep.onnx").write_bytes(b"not the exported bytes")
    (d / "models.json").write_text(json.dumps({"format": "colibridoc-models", "format_version": 2,
                                               "files": {"tep.onnx": {"sha256": "0" * 64}}}))
    return d


def test_train_usage_error_and_runtime_failure(tmp_path):
    from colibri_train.cli import app

    one_error_line(runner.invoke(app, ["verify-models", str(tmp_path / "missing")]), 2, "models folder not found")
    one_error_line(runner.invoke(app, ["eval", "--tep", "x", "pose", "--data", str(tmp_path)]), 2, "--tep/--pose")
    one_error_line(runner.invoke(app, ["export", "--tep", "x", "--out", str(tmp_path / "m"), "--crop", "7x7"]), 2,
                   "--crop '7x7'")
    # the check ran and failed: a file changed after the export
    one_error_line(runner.invoke(app, ["verify-models", str(_export_folder(tmp_path))]), 1, "sha256 mismatch")


def test_train_commands_map_interruptions_and_failures():
    """``colibri-train pose`` / ``eval pose`` / ``label-marker`` run their steps through ``_run``."""
    from colibri_train.pose.cli import _run

    def raises(exc):
        def fn():
            raise exc
        return fn

    for exc, code in ((KeyboardInterrupt(), 130), (ValueError("bad config"), 2), (FileNotFoundError("x"), 2),
                      (KeyError("axis"), 2), (RuntimeError("CUDA out of memory"), 1), (OSError(28, "disk full"), 1)):
        with pytest.raises(typer.Exit) as info:
            _run(raises(exc))
        assert info.value.exit_code == code, exc
    pytest.importorskip("torch")
    from colibri_train.engine import TrainError, TrainInterrupted

    for exc, code in ((TrainInterrupted("interrupted at step 3/9; last.pt saved, continue with --resume"), 130),
                      (TrainError("run: already holds a training run"), 2)):
        with pytest.raises(typer.Exit) as info:
            _run(raises(exc))
        assert info.value.exit_code == code, exc


# ----------------------------------------------------------------------------- colibri-dock
def test_dock_usage_errors(tmp_path):
    from colibri_dock.cli import app

    one_error_line(runner.invoke(app, ["replay", str(tmp_path / "missing.jsonl")]), 2, "not found")
    one_error_line(runner.invoke(app, ["robot", "move", "--port", "socket://127.0.0.1:1"]), 2, "at least one")
    one_error_line(runner.invoke(app, ["calibrate", "camera", "--images", str(tmp_path / "missing")]), 2,
                   "not found")
    one_error_line(runner.invoke(app, ["calibrate", "record", "--port", "socket://127.0.0.1:1", "--camera",
                                       "synthetic", "--out", str(tmp_path / "rec")]), 2, "--port sim")


def test_dock_link_failures_exit_1():
    from colibri_dock.cli import app

    one_error_line(runner.invoke(app, ["robot", "status", "--port", "socket://127.0.0.1:1", "--timeout-ms", "5",
                                       "--retries", "0"]), 1, "LINK")


def test_dock_sim_failure_and_interruption(tmp_path, monkeypatch):
    from colibri_dock.cli import app
    from colibri_dock.sim import trial

    def render_fails(*a, **k):
        raise RuntimeError("Blender could not render\nits log")

    monkeypatch.setattr(trial, "run_simulation", render_fails)
    one_error_line(runner.invoke(app, ["sim", "--trials", "1"]), 1, "Blender could not render")

    def ctrl_c(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(trial, "run_simulation", ctrl_c)
    out = tmp_path / "s.json"
    one_error_line(runner.invoke(app, ["sim", "--trials", "2", "--json", str(out)]), 130, "interrupted (Ctrl-C)",
                   "s.trials.jsonl")


def test_dock_calibrate_record_failure_and_interruption(tmp_path, monkeypatch):
    """A recording that stops at a pose (robot / camera failure) exits 1, Ctrl-C 130; a pose
    set or folder refused before anything moved is a usage error (2)."""
    from colibri_dock.calibration import record
    from colibri_dock.cli import app
    from colibri_dock.robot.base import RobotError

    def stops(*a, **k):
        try:
            raise RobotError("LINK", "no reply")
        except RobotError as exc:
            raise record.RecordError("recording stopped at pose 2 of 3 (RobotError: no reply); the 2 views "
                                     "recorded are kept") from exc

    def refused(*a, **k):
        raise record.RecordError("rec: folder is not empty and holds no calibration recording (use a new folder)")

    def ctrl_c(*a, **k):
        raise KeyboardInterrupt

    class NoCamera:
        def close(self):
            pass

    monkeypatch.setattr(record, "open_record_camera", lambda *a, **k: NoCamera())
    args = ["calibrate", "record", "--port", "sim", "--camera", "0", "--out", str(tmp_path / "rec"),
            "--poses-count", "3"]
    for fn, code, word in ((stops, 1, "recording stopped at pose 2"), (refused, 2, "folder is not empty"),
                           (ctrl_c, 130, "views recorded so far are kept")):
        monkeypatch.setattr(record, "record_calibration", fn)
        one_error_line(runner.invoke(app, args), code, word)
