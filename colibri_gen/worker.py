"""The Blender worker: renders frames and writes their files (atomically); the parent process
appends the labels.

A frame's passes are post-processed (background, distortion, sensor effects, heatmap) and its
files encoded and written by a background thread (:class:`FileWriter`) while the next frame
renders (Blender releases the GIL while it renders); a frame is reported ``done`` only after
all its files exist. The parent keeps up to ``PREFETCH`` frames outstanding per worker so the
next frame id is waiting when a render ends. Messages over a ``multiprocessing`` pipe:

parent -> worker: ``frame_id`` (int) or ``None`` (stop: pending writes are finished first)
worker -> parent: ``("ready", pid)``, ``("done", frame_id, label_dict, seconds)``,
``("error", frame_id, message)``, ``("fatal", message)``
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

from colibri_core.dataset import frame_relpath, write_exr, write_png
from colibri_gen.config import GenConfig
from colibri_gen.labels import label_heatmap, make_label
from colibri_gen.sampling import GenContext, sample_frame_params

PREFETCH = 2  # frames outstanding per worker: one rendering, one being written
WRITER_NICENESS = 5  # the writer thread yields the CPU to Blender's render threads


class FrameJob:
    """A rendered frame: its label and the work still to do (post-processing and file writes)."""

    def __init__(self, frame_id: int, label: dict, write: Callable[[], None], t0: float) -> None:
        self.frame_id = frame_id
        self.label = label
        self.write = write  # post-process the passes and write every file (each atomically)
        self.t0 = t0


class FrameRenderer:
    """Renders frame ids of a config into a dataset folder (files only, returns the label)."""

    def __init__(self, cfg: GenConfig, root: str | Path) -> None:
        from colibri_gen.backgrounds import BackgroundPool
        from colibri_gen.renderer import SceneRenderer

        self.cfg = cfg
        self.root = Path(root)
        pool = BackgroundPool(cfg.background.folder)
        self.ctx = GenContext.from_config(cfg, n_photos=len(pool))
        self.renderer = SceneRenderer(cfg, backgrounds=pool)
        self.camera = self.ctx.camera

    def render_job(self, frame_id: int) -> FrameJob:
        """Sample and render frame ``frame_id`` (Blender's part only); ``job.write()`` post-processes
        the passes (background, distortion, sensor effects) and writes the files."""
        t0 = time.perf_counter()
        cfg = self.cfg
        params = sample_frame_params(cfg, cfg.seed, frame_id, self.ctx)
        raw = self.renderer.render_frame_passes(params)
        files = {"image": frame_relpath("image", frame_id)}
        label = make_label(params, self.camera, raw.tep_visible, raw.tep_in_image, files)
        outputs: list[tuple[str, Path]] = [("image", self.root / files["image"])]
        mask_on = cfg.outputs.mask and self.renderer.has_masks  # Workbench renders no trocar mask
        for kind, on in (("heatmap", cfg.outputs.heatmap), ("depth", cfg.outputs.depth), ("mask", mask_on)):
            if on:
                files[kind] = frame_relpath(kind, frame_id)
                outputs.append((kind, self.root / files[kind]))
        label.files = files
        lab = {"frame_id": label.frame_id, "files": label.files, "tep_px": label.tep_px,
               "tep_visible": label.tep_visible, "R_cam_trocar": label.R_cam_trocar,
               "t_cam_trocar_mm": label.t_cam_trocar_mm, "axis_cam": label.axis_cam, "seed": label.seed,
               "params": label.params}
        sigma, radius = cfg.outputs.heatmap_sigma_px, cfg.outputs.heatmap_radius_px

        def write() -> None:
            res = self.renderer.finish(raw)
            arrays = {"image": lambda: res.rgb, "depth": lambda: res.depth_mm, "mask": lambda: res.mask,
                      "heatmap": lambda: label_heatmap(label, self.camera, sigma, radius)}
            for kind, path in outputs:
                arr = arrays[kind]()
                if path.suffix == ".png":
                    write_png(path, arr)
                else:
                    write_exr(path, arr)

        return FrameJob(int(frame_id), lab, write, t0)

    def render(self, frame_id: int) -> dict:
        """Render frame ``frame_id`` and write its files; returns the label (synchronous)."""
        job = self.render_job(frame_id)
        job.write()
        return job.label

    def close(self) -> None:
        self.renderer.close()


class FileWriter:
    """One background thread writing :class:`FrameJob` files in submission order.

    ``on_done(job, error)`` is called from the thread after a job's files exist (``error`` None)
    or when writing failed. ``submit`` blocks while ``depth`` jobs wait, so memory stays bounded.
    """

    def __init__(self, on_done: Callable[[FrameJob, BaseException | None], None], depth: int = 1) -> None:
        self._q: queue.Queue[FrameJob | None] = queue.Queue(maxsize=depth)
        self._on_done = on_done
        self._thread = threading.Thread(target=self._loop, name="colibri-gen-writer", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        with contextlib.suppress(AttributeError, OSError):  # Linux: niceness is per thread
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WRITER_NICENESS)
        while True:
            job = self._q.get()
            if job is None:
                return
            err: BaseException | None = None
            try:
                job.write()
            except Exception as exc:  # noqa: BLE001  (reported through on_done)
                err = exc
            self._on_done(job, err)

    def submit(self, job: FrameJob) -> None:
        self._q.put(job)

    def close(self) -> None:
        """Finish every submitted job, then stop the thread."""
        self._q.put(None)
        self._thread.join()


def worker_main(conn, cfg_dict: dict, root: str) -> None:
    """Entry point of a spawned worker process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what an interrupt means
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # Blender's per-render chatter; errors still go to stderr
    from colibri_core.config import config_from_dict

    try:
        cfg = config_from_dict(cfg_dict, GenConfig, "<worker config>")
        fr = FrameRenderer(cfg, root)
    except Exception as exc:  # noqa: BLE001
        conn.send(("fatal", f"{type(exc).__name__}: {exc}"))
        return
    lock = threading.Lock()

    def send(msg) -> None:
        with lock:
            conn.send(msg)

    def on_done(job: FrameJob, err: BaseException | None) -> None:
        try:
            if err is None:
                send(("done", job.frame_id, job.label, time.perf_counter() - job.t0))
            else:
                send(("error", job.frame_id, f"writing files: {type(err).__name__}: {err}"))
        except (BrokenPipeError, EOFError, OSError):
            pass  # the parent is gone

    writer = FileWriter(on_done)
    try:
        send(("ready", os.getpid()))
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            if msg is None:
                break
            try:
                job = fr.render_job(int(msg))
            except Exception as exc:  # noqa: BLE001  (reported, the frame is retried by the parent)
                send(("error", int(msg), f"{type(exc).__name__}: {exc}"))
                continue
            writer.submit(job)
    except (BrokenPipeError, EOFError, OSError):
        pass  # the parent is gone
    finally:
        writer.close()
        fr.close()
