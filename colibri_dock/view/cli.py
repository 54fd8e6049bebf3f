"""What ``colibri-dock run | sim | replay`` do for ``--view``, ``--record-frames`` and ``--video``
(kept here so the commands stay short)."""

from __future__ import annotations

from pathlib import Path

import typer

from colibri_dock.view import LiveView, fan_out
from colibri_dock.view.recorder import FrameRecorder, frames_dir_for


class ViewError(ValueError):
    """A ``--view`` address that cannot be served (one line)."""


class LoopExtras:
    """The live view and / or the frame recorder of one command; ``observer`` for the loop."""

    def __init__(self, view: str | None = None, pace: float = 0.0, scene=None, label: str = "",
                 record_to=None) -> None:
        self.view: LiveView | None = None
        self.recorder: FrameRecorder | None = None
        if view is not None:
            try:
                self.view = LiveView(view, pace=pace, scene=scene, label=label)
            except OSError as exc:
                raise ViewError(f"--view {view}: cannot listen there: {exc.strerror or exc}") from None
            typer.echo(f"view: {self.view.url} (read-only)", err=True)
        if record_to is not None:
            self.recorder = FrameRecorder(record_to)

    @property
    def observer(self):
        return fan_out(self.view.publisher if self.view else None, self.recorder)

    def close(self) -> None:
        """Stop the server, finish the recording; say what went wrong in either (one line each)."""
        if self.view is not None:
            self.view.close()
            if self.view.publisher.error:
                typer.echo(f"warning: the live view stopped: {self.view.publisher.error}", err=True)
        if self.recorder is not None:
            self.recorder.close()
            r = self.recorder
            if r.error:
                typer.echo(f"warning: frame recording stopped: {r.error}", err=True)
            typer.echo(f"recorded {r.written} frames" + (f", dropped {r.dropped} (the writer fell behind)"
                                                          if r.dropped else ""), err=True)


def sim_frames_folder(log_dir: Path):
    """``trial -> folder`` for ``sim --log-dir D --record-frames``: ``D/trial_NNNN.frames``."""
    return lambda trial: frames_dir_for(Path(log_dir) / f"trial_{int(trial or 0):04d}.jsonl")


def replay_outputs(run: dict, video: Path | None, frames: Path | None, sheet: Path | None, width: int) -> list[str]:
    """Write the summary sheet and the annotated video; the lines to print."""
    from colibri_dock.replay import summary_sheet, tip_speed

    lines = []
    if video is not None and sheet is None:
        sheet = video.with_name(video.stem + "_summary.png")
    if sheet is not None:
        lines.append(f"wrote {summary_sheet(run, sheet)}")
    if video is not None:
        from colibri_dock.view.video import write_video

        info = write_video(run, video, frames_dir=frames, width=width, speeds=tip_speed(run))
        w, h = info["size"]
        lines.append(f"wrote {info['path']} ({info['frames']} frames, {w}x{h}, {info['fps']:.1f} fps, "
                     f"picture: {info['picture']})")
    return lines
