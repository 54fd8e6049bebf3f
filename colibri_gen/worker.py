"""The Blender worker: renders frames and writes their files (atomically); the parent process
appends the labels. One frame in flight per worker; messages over a ``multiprocessing`` pipe:

parent -> worker: ``frame_id`` (int) or ``None`` (stop)
worker -> parent: ``("ready", pid)``, ``("done", frame_id, label_dict, seconds)``,
``("error", frame_id, message)``, ``("fatal", message)``
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from colibri_core.dataset import frame_relpath, write_exr, write_png
from colibri_gen.config import GenConfig
from colibri_gen.labels import label_heatmap, make_label
from colibri_gen.sampling import GenContext, sample_frame_params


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

    def render(self, frame_id: int) -> dict:
        cfg = self.cfg
        params = sample_frame_params(cfg, cfg.seed, frame_id, self.ctx)
        res = self.renderer.render_frame(params)
        files = {"image": frame_relpath("image", frame_id)}
        label = make_label(params, self.camera, res.tep_visible, res.tep_in_image, files)
        write_png(self.root / files["image"], res.rgb)
        if cfg.outputs.heatmap:
            files["heatmap"] = frame_relpath("heatmap", frame_id)
            hm = label_heatmap(label, self.camera, cfg.outputs.heatmap_sigma_px, cfg.outputs.heatmap_radius_px)
            write_exr(self.root / files["heatmap"], hm)
        if cfg.outputs.depth:
            files["depth"] = frame_relpath("depth", frame_id)
            write_exr(self.root / files["depth"], res.depth_mm)
        if cfg.outputs.mask:
            files["mask"] = frame_relpath("mask", frame_id)
            write_png(self.root / files["mask"], res.mask)
        label.files = files
        return {"frame_id": label.frame_id, "files": label.files, "tep_px": label.tep_px,
                "tep_visible": label.tep_visible, "R_cam_trocar": label.R_cam_trocar,
                "t_cam_trocar_mm": label.t_cam_trocar_mm, "axis_cam": label.axis_cam, "seed": label.seed,
                "params": label.params}

    def close(self) -> None:
        self.renderer.close()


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
    try:
        conn.send(("ready", os.getpid()))
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            if msg is None:
                break
            t0 = time.perf_counter()
            try:
                label = fr.render(int(msg))
            except Exception as exc:  # noqa: BLE001  (reported, the frame is retried by the parent)
                conn.send(("error", int(msg), f"{type(exc).__name__}: {exc}"))
                continue
            conn.send(("done", int(msg), label, time.perf_counter() - t0))
    except (BrokenPipeError, EOFError, OSError):
        pass  # the parent is gone
    finally:
        fr.close()
