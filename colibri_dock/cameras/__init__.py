"""Cameras behind one interface: OpenCV capture, replay (video / image folder), rendered simulation.

Importing this package imports neither cv2 backends beyond OpenCV nor bpy; ``render_camera``
imports the generator's renderer (and so bpy) only when it is constructed.
"""

from colibri_dock.cameras.base import Camera, CameraError, Frame

__all__ = ["Camera", "CameraError", "Frame", "open_camera"]


def open_camera(spec: str, width: int = 1280, height: int = 720, fps: float | None = None) -> Camera:
    """Open a camera from a CLI spec: a device index (``0``), ``replay:PATH`` or a video/folder
    path (replayed), or any other string OpenCV can open (an URL, a GStreamer pipeline)."""
    from pathlib import Path

    if spec.startswith("replay:"):
        from colibri_dock.cameras.replay_camera import ReplayCamera

        return ReplayCamera(spec[len("replay:"):], fps=fps)
    p = Path(spec)
    if not spec.isdigit() and p.exists() and (p.is_dir() or p.suffix.lower() in
                                              {".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v"}):
        from colibri_dock.cameras.replay_camera import ReplayCamera

        return ReplayCamera(p, fps=fps)
    from colibri_dock.cameras.opencv_camera import OpenCVCamera

    return OpenCVCamera(int(spec) if spec.isdigit() else spec, width=width, height=height, fps=fps)
