"""``--record-frames``: the camera frames of a run as JPEGs beside its log, for the replay video.

Layout: a log ``runs/dock_X.jsonl`` gets ``runs/dock_X.frames/``: ``NNNNNN.jpg`` (the running
number of the recorded frame) and ``index.jsonl``, one line per recorded frame
``{"t": <the cycle's t>, "file": "NNNNNN.jpg", "frame": <camera index>}`` (the replay matches
the log's cycles by ``t``) and a last ``{"dropped": N}`` line. The loop hands frames over
through a bounded queue; a writer thread encodes and writes them. When the writer falls behind,
frames are dropped (and counted), never queued without bound and never waited for.
"""

from __future__ import annotations

import json
import queue
import threading
from pathlib import Path

INDEX = "index.jsonl"


def frames_dir_for(log_path: str | Path) -> Path:
    """The frames folder of a log: ``X.jsonl`` -> ``X.frames``."""
    p = Path(log_path)
    return p.with_name(p.stem + ".frames")


class FrameRecorder:
    """A loop observer (:mod:`colibri_dock.view`) that records each cycle's camera frame.
    ``folder``: a frames folder, or a function ``trial -> folder`` (one per simulated trial)."""

    def __init__(self, folder, quality: int = 90, max_queue: int = 64) -> None:
        self._folder = folder
        self.quality = int(quality)
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self.dropped = 0
        self.written = 0
        self.error: str | None = None
        self._current: Path | None = None
        self._index = None
        self._n = 0
        self._thread = threading.Thread(target=self._writer, name="frame-recorder", daemon=True)
        self._thread.start()

    def __call__(self, *, t: float, frame=None, trial: int | None = None, **_) -> None:
        rgb = getattr(frame, "rgb", None)
        if rgb is None:
            return
        folder = self._folder(trial) if callable(self._folder) else self._folder
        try:
            self._queue.put_nowait((Path(folder), float(t), int(getattr(frame, "index", -1)), rgb))
        except queue.Full:
            self.dropped += 1

    def _open(self, folder: Path) -> None:
        self._close_index()
        folder.mkdir(parents=True, exist_ok=True)
        self._current = folder
        self._index = (folder / INDEX).open("w", encoding="utf-8", buffering=1)
        self._n = 0
        self._dropped_at_open = self.dropped

    def _close_index(self) -> None:
        if self._index is not None:
            self._index.write(json.dumps({"dropped": self.dropped - self._dropped_at_open}) + "\n")
            self._index.close()
            self._index = None

    def _writer(self) -> None:
        import cv2

        while True:
            item = self._queue.get()
            if item is None:
                break
            folder, t, index, rgb = item
            if self.error is not None:
                continue
            try:
                if folder != self._current:
                    self._open(folder)
                name = f"{self._n:06d}.jpg"
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                       [cv2.IMWRITE_JPEG_QUALITY, self.quality])
                (folder / name).write_bytes(buf.tobytes())
                self._index.write(json.dumps({"t": t, "file": name, "frame": index}) + "\n")
                self._n += 1
                self.written += 1
            except Exception as exc:  # noqa: BLE001 - recording must not stop the loop; reported at close
                self.error = f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        """Write what is queued, then the index's last line."""
        self._queue.put(None)
        self._thread.join()
        self._close_index()
