"""JSON-lines run logs, one object per line, written by ``colibri-dock run`` and (per trial,
on request) by ``colibri-dock sim``; read by ``colibri-dock replay``.

Records (``"type"``):

* ``header``: ``software_version``, ``started`` (ISO time), ``source`` (``run`` | ``sim``),
  ``config`` (the resolved DockConfig), ``config_sha256``, ``calibration`` (``camera_sha256``,
  ``hand_eye_sha256``, ``T_tool_cam``), plus source-specific fields (``trial`` for sim).
* ``cycle``: ``t`` (s, the run's clock), ``frame`` / ``frame_time``, ``estimate``
  (:meth:`Estimate.to_json`), ``stage``, ``paused``, ``command``, ``q`` (mm, rad),
  ``tip_base`` (mm), ``robot`` (enabled, moving, fault, ...), ``plan`` (planner telemetry),
  and in the simulation ``truth`` (true TEP in base, tip-to-TEP errors).
* ``event``: ``t``, ``kind`` (stage change, pause, resume, violation, abort, enable, ...), ``detail``.
* ``end``: ``t``, ``outcome``, ``reason``, summary numbers.

Each line is flushed as written, so an interrupted run leaves a valid log up to its last
complete line; readers skip a torn last line.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from pathlib import Path
from typing import Any

from colibri_core.jsonio import json_default


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("colibridoc")
    except Exception:  # noqa: BLE001 - not installed: source tree
        return "0+unknown"


def file_sha256(path: str | Path | None) -> str | None:
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        return None
    return hashlib.sha256(p.read_bytes()).hexdigest()


def data_sha256(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=json_default).encode()).hexdigest()


class JsonlLogger:
    """Append-only JSON-lines writer (line-buffered; ``fsync`` every ``sync_every`` lines)."""

    def __init__(self, path: str | Path, sync_every: int = 50, mode: str = "x") -> None:
        """``mode``: ``x`` (default) refuses to overwrite an existing log (nothing on disk is
        lost), ``w`` replaces it (a re-run simulated trial)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = None
        self._fh = self.path.open(mode, encoding="utf-8", buffering=1)
        self.sync_every = sync_every
        self._n = 0

    def write(self, record: dict) -> None:
        if self._fh is None:
            return
        self._fh.write(json.dumps(record, default=json_default, separators=(",", ":")) + "\n")
        self._n += 1
        if self.sync_every and self._n % self.sync_every == 0:
            self.flush(sync=True)

    def header(self, source: str, config: dict, **fields) -> None:
        self.write({"type": "header", "software_version": software_version(), "source": source,
                    "started": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                    "config": config, "config_sha256": data_sha256(config), **fields})

    def event(self, t: float, kind: str, detail: str = "", **fields) -> None:
        self.write({"type": "event", "t": float(t), "kind": kind, "detail": detail, **fields})

    def end(self, t: float, outcome: str, reason: str = "", **fields) -> None:
        self.write({"type": "end", "t": float(t), "outcome": outcome, "reason": reason, **fields})

    def flush(self, sync: bool = False) -> None:
        if self._fh is None:
            return
        self._fh.flush()
        if sync:
            import os

            os.fsync(self._fh.fileno())

    def close(self) -> None:
        if self._fh is not None:
            self.flush(sync=True)
            self._fh.close()
            self._fh = None

    def __enter__(self) -> JsonlLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LogFormatError(ValueError):
    pass


def read_log(path: str | Path, line_numbers: bool = False) -> list:
    """All records of a log; a torn (unterminated, unparsable) last line is skipped, any other
    bad line is a :class:`LogFormatError` naming the line. ``line_numbers``: ``(line, record)``
    pairs (1-based) instead, for readers that check the records' fields."""
    p = Path(path)
    if not p.is_file():
        raise LogFormatError(f"{p}: log file not found")
    lines = p.read_text(encoding="utf-8", errors="replace").split("\n")
    out = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # torn final line of an interrupted run
                break
            raise LogFormatError(f"{p}: line {i + 1} is not JSON") from None
        if not isinstance(rec, dict) or "type" not in rec:
            raise LogFormatError(f"{p}: line {i + 1} is not a log record (no 'type')")
        out.append((i + 1, rec) if line_numbers else rec)
    if not out:
        raise LogFormatError(f"{p}: empty log")
    return out
