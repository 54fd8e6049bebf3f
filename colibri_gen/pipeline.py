"""The dataset run: the parent process owns ``labels.jsonl``; Blender runs in worker processes
that are replaced every ``workers.restart_every`` frames; a crashed worker's frame is retried,
then listed as failed; no other frame is lost. Labels are appended in frame order (a small
reorder buffer), so two runs with the same seed and config write identical ``labels.jsonl``.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path

from colibri_core.dataset import DatasetWriter, FrameLabel
from colibri_gen import __version__
from colibri_gen.config import GenConfig, identity_config
from colibri_gen.sampling import GenContext
from colibri_gen.scratch import remove_scratch, remove_stale_scratch
from colibri_gen.worker import PREFETCH

IDENTITY_KEYS = ("generator", "config", "seed", "camera", "backgrounds")


class RenderError(RuntimeError):
    """A run could not start (bad config, backgrounds, output folder)."""


@dataclass
class RunSummary:
    requested: int
    skipped: int
    written: int = 0
    failed: dict[int, str] = field(default_factory=dict)
    crashes: list[str] = field(default_factory=list)
    interrupted: bool = False
    seconds: float = 0.0


def parse_shard(spec: str | None) -> tuple[int, int] | None:
    if spec is None:
        return None
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise RenderError(f"--shard: expected I/N (e.g. 0/4), got {spec!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise RenderError(f"--shard: expected 0 <= I < N, got {spec!r}")
    return i, n


def parse_frames(spec: str | None, count: int) -> list[int] | None:
    """``"3,5-7"`` -> [3, 5, 6, 7] (ids must be < count)."""
    if spec is None:
        return None
    ids: set[int] = set()
    try:
        for part in spec.split(","):
            part = part.strip()
            if "-" in part:
                a, b = (int(x) for x in part.split("-"))
                ids.update(range(a, b + 1))
            elif part:
                ids.add(int(part))
    except ValueError:
        raise RenderError(f"--frames: expected ids like '3,5-7', got {spec!r}") from None
    bad = [i for i in ids if not 0 <= i < count]
    if bad:
        raise RenderError(f"--frames: id {min(bad)} is outside 0..{count - 1} (--count {count})")
    return sorted(ids)


def select_frames(count: int, shard: tuple[int, int] | None, frames: list[int] | None) -> list[int]:
    ids = frames if frames is not None else list(range(count))
    if shard is not None:
        ids = [i for i in ids if i % shard[1] == shard[0]]
    return ids


def dataset_meta(cfg: GenConfig, ctx: GenContext, backgrounds: dict) -> dict:
    geo = ctx.geometry
    return {
        "generator": "colibri-gen",
        "generator_version": __version__,
        "config": identity_config(cfg),
        "seed": cfg.seed,
        "camera": ctx.camera.to_dict(),
        "T_tool_cam": ctx.T_tool_cam.tolist(),
        "trocar_model": {
            "name": geo.trocar.name if cfg.models.trocar is None else cfg.models.trocar.path,
            "geometry": geo.model_dump(mode="json"),
            "frame": "origin at the TEP (centre of the entry opening), +Z out of the eye; symmetric about Z",
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
        },
        "backgrounds": backgrounds,
        "frame_count": cfg.count,
        "units": {"length": "mm", "angle": "rad", "depth": "mm along the optical axis, 0 = no surface"},
    }


class _Slot:
    def __init__(self, ctx, cfg_dict: dict, root: str, index: int) -> None:
        from colibri_gen.worker import worker_main

        parent, child = ctx.Pipe()
        self.conn = parent
        self.proc = ctx.Process(target=worker_main, args=(child, cfg_dict, root), daemon=True,
                                name=f"colibri-gen-worker-{index}")
        self.proc.start()
        child.close()
        self.frames: list[int] = []  # sent, not yet done (rendering or being written)
        self.sent = 0
        self.ready = False
        self.pid = self.proc.pid

    def stop(self, timeout: float = 10.0) -> None:
        try:
            if self.proc.is_alive():
                self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2)
        self.conn.close()

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(2)
        self.conn.close()


def run_render(cfg: GenConfig, out: str | Path, frame_ids: list[int], resume: bool = False,
               progress: bool = True, on_event=None) -> RunSummary:
    """Render ``frame_ids`` of ``cfg`` into ``out``. Raises :class:`RenderError` /
    ``DatasetError`` / ``ConfigError`` / ``BackgroundError`` before anything is written."""
    from colibri_core.paths import check_output_dir
    from colibri_gen.backgrounds import BackgroundPool

    check_output_dir(out, "--out")
    pool = BackgroundPool(cfg.background.folder)
    pool.check_all()
    gctx = GenContext.from_config(cfg, n_photos=len(pool))
    meta = dataset_meta(cfg, gctx, pool.describe())
    old_ids: list[int] = []
    if resume and (Path(out) / "dataset.json").is_file():
        from colibri_core.dataset import load_meta

        old_ids = list((load_meta(Path(out)).get("run") or {}).get("frame_ids") or [])
    meta["run"] = {"frame_ids": sorted(set(old_ids) | set(frame_ids)), "workers": cfg.workers.count,
                   "restart_every": cfg.workers.restart_every}
    writer = DatasetWriter(out, meta, identity_keys=IDENTITY_KEYS, resume=resume)
    done = writer.done_ids()
    todo = [i for i in frame_ids if i not in done]
    summary = RunSummary(requested=len(frame_ids), skipped=len(frame_ids) - len(todo))
    remove_stale_scratch(cfg)
    t0 = time.perf_counter()
    if todo:
        if cfg.workers.count == 0:
            _run_inline(cfg, writer, todo, summary, progress)
        else:
            _run_workers(cfg, writer, todo, summary, progress, on_event)
    summary.seconds = time.perf_counter() - t0
    return summary


def _progress(total: int, enabled: bool):
    from colibri_core.progress import progress_bar

    return progress_bar("rendering", enabled=enabled)


def _run_inline(cfg, writer: DatasetWriter, todo, summary: RunSummary, progress: bool) -> None:
    from colibri_gen.worker import FileWriter, FrameRenderer

    fr = FrameRenderer(cfg, writer.root)
    errors: list[BaseException] = []
    with _progress(len(todo), progress) as bar:
        task = bar.add_task("render", total=len(todo))

        def on_done(job, err) -> None:  # the writer thread, in submission (= frame) order
            if err is not None:
                errors.append(err)
                summary.failed[job.frame_id] = f"writing files: {type(err).__name__}: {err}"
                return
            writer.write_frame(FrameLabel.from_dict(job.label))
            summary.written += 1
            bar.advance(task)

        files = FileWriter(on_done)
        try:
            for fid in todo:
                files.submit(fr.render_job(fid))
        except KeyboardInterrupt:
            summary.interrupted = True
        finally:
            files.close()  # every rendered frame's files and label are finished
            fr.close()


def _run_workers(cfg: GenConfig, writer: DatasetWriter, todo: list[int], summary: RunSummary,
                 progress: bool, on_event) -> None:
    _WorkerPool(cfg, writer, todo, summary, on_event).run(progress)


class _WorkerPool:
    """Render workers (spawned processes, restarted every ``workers.restart_every`` frames) fed
    ``PREFETCH`` frames ahead; finished frames are written in frame order; a frame lost with a
    crashed worker or an error is retried up to ``workers.max_retries`` times, then recorded failed."""

    def __init__(self, cfg: GenConfig, writer: DatasetWriter, todo: list[int], summary: RunSummary,
                 on_event) -> None:
        self.cfg, self.writer, self.summary, self.on_event = cfg, writer, summary, on_event
        self.ctx = mp.get_context("spawn")
        self.cfg_dict = cfg.model_dump(mode="json")
        self.root = str(writer.root)
        self.n_workers = min(cfg.workers.count, len(todo))
        self.pending: deque[int] = deque(todo)
        self.order = list(todo)
        self.finished: dict[int, dict | None] = {}  # frame -> label dict (None = failed)
        self.next_out = 0
        self.retries: dict[int, int] = {}
        self.slots: list[_Slot | None] = []
        self.spawned = 0

    def emit(self, kind: str, **kw) -> None:
        if self.on_event is not None:
            self.on_event(kind, **kw)

    def spawn(self) -> _Slot:
        s = _Slot(self.ctx, self.cfg_dict, self.root, self.spawned)
        self.spawned += 1
        self.emit("spawn", pid=s.pid)
        return s

    def flush(self) -> None:
        while self.next_out < len(self.order) and self.order[self.next_out] in self.finished:
            lab = self.finished.pop(self.order[self.next_out])
            if lab is not None:
                self.writer.write_frame(FrameLabel.from_dict(lab))
                self.summary.written += 1
            self.next_out += 1

    def lost(self, slot: _Slot, why: str, frames: list[int] | None = None) -> None:
        """Frames of ``slot`` that will not be finished: retried, or failed after max_retries."""
        lost_ids = list(slot.frames) if frames is None else frames
        slot.frames = [f for f in slot.frames if f not in lost_ids]
        for fid in reversed(lost_ids):
            self.retries[fid] = self.retries.get(fid, 0) + 1
            if self.retries[fid] > self.cfg.workers.max_retries:
                self.summary.failed[fid] = why
                self.finished[fid] = None
            else:
                self.pending.appendleft(fid)

    def busy(self) -> bool:
        return any(s is not None and s.frames for s in self.slots)

    def handle(self, s: _Slot, msg, bar, task) -> None:
        if msg[0] == "ready":
            s.ready = True
        elif msg[0] == "done":
            _, fid, lab, _secs = msg
            if fid in s.frames:
                s.frames.remove(fid)
                self.finished[fid] = lab
                bar.advance(task)
                self.flush()
        elif msg[0] == "error":
            self.summary.crashes.append(f"frame {msg[1]}: {msg[2]}")
            self.emit("error", frame=msg[1], message=msg[2])
            self.lost(s, msg[2], [msg[1]] if msg[1] in s.frames else [])
            self.flush()
        elif msg[0] == "fatal":
            raise RenderError(f"worker could not start: {msg[1]}")

    def feed(self) -> None:
        """Every slot gets frames up to ``PREFETCH`` ahead; a dead or retired idle worker is replaced."""
        w = self.cfg.workers
        for i, s in enumerate(self.slots):
            if not self.pending:
                break
            if s is None or not s.proc.is_alive() or (s.sent >= w.restart_every and not s.frames):
                if s is not None and s.frames:
                    continue  # a dying worker: its sentinel is handled below
                if s is not None:
                    s.stop()
                self.slots[i] = s = self.spawn()
            while self.pending and len(s.frames) < PREFETCH and s.sent < w.restart_every:
                fid = self.pending.popleft()
                s.frames.append(fid)
                s.sent += 1
                with contextlib.suppress(BrokenPipeError, OSError):  # a death is noticed below
                    s.conn.send(fid)

    def collect(self, bar, task) -> None:
        """Wait (<= 5 s) for messages and deaths; a dead worker's unfinished frames are lost."""
        live = [s for s in self.slots if s is not None]
        conns = {s.conn: s for s in live}
        sentinels = {s.proc.sentinel: s for s in live}
        for obj in wait(list(conns) + list(sentinels), timeout=5.0):
            s = conns.get(obj) or sentinels.get(obj)
            if s not in self.slots:
                continue  # replaced earlier in this round
            if obj in conns:
                try:
                    msg = s.conn.recv()
                except (EOFError, OSError):
                    continue  # the sentinel reports the death
                self.handle(s, msg, bar, task)
            elif not s.proc.is_alive():
                self.reap(s, bar, task)

    def reap(self, s: _Slot, bar, task) -> None:
        with contextlib.suppress(EOFError, OSError):  # what it finished before dying counts
            while s.conn.poll():
                self.handle(s, s.conn.recv(), bar, task)
        code = s.proc.exitcode
        if s.frames:
            why = (f"worker pid {s.pid} died (exit code {code}) with frame(s) "
                   f"{', '.join(map(str, s.frames))} unfinished")
            self.summary.crashes.append(why)
            self.emit("crash", pid=s.pid, frame=s.frames[0], exitcode=code)
            self.lost(s, why)
        self.flush()
        s.conn.close()
        remove_scratch(s.pid, self.cfg)
        self.slots[self.slots.index(s)] = None

    def run(self, progress: bool) -> None:
        try:
            self.slots = [self.spawn() for _ in range(self.n_workers)]
            with _progress(len(self.order), progress) as bar:
                task = bar.add_task("render", total=len(self.order))
                while self.pending or self.busy():
                    self.feed()
                    if not self.busy():
                        break
                    self.collect(bar, task)
                self.flush()
        except KeyboardInterrupt:
            self.summary.interrupted = True
            for s in self.slots:
                if s is not None:
                    s.kill()
                    remove_scratch(s.pid, self.cfg)
            self.slots = []
            self.flush()
        finally:
            for s in self.slots:
                if s is not None:
                    s.stop()
