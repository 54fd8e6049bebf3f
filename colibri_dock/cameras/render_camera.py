"""A simulated camera: renders the generator's Blender scene (issue 3) from the robot's current
pose. bpy is imported only here, when a :class:`RenderCamera` is constructed."""

from __future__ import annotations

import numpy as np

from colibri_core.camera import CameraModel
from colibri_dock.cameras.base import Camera, Frame


class RenderCamera(Camera):
    """``render_frame(T_cam_trocar, spec, t, T_cam_tool=None, timestamp=, index=) -> Frame``.

    ``camera``: the calibrated camera model (rendered at ``width x height``, default its own
    size; intrinsics are rescaled with the pixel-centre convention). ``engine``: cycles | eevee |
    workbench (default Cycles, 2 samples: EEVEE needs a GPU context and took 85 s per 320x180 frame
    on a CPU-only machine), ``samples``: render samples. ``params``: the appearance (a
    ``FrameParams`` dict's look keys, :meth:`set_look`; None: the neutral look on black);
    ``gen_cfg`` the generator config, ``backgrounds`` a loaded pool (default: its folder's).
    ``read()`` renders the pose last set with :meth:`set_pose` (for use as a plain :class:`Camera`)."""

    def __init__(self, camera: CameraModel, width: int | None = None, height: int | None = None,
                 engine: str | None = "cycles", samples: int | None = 2, gen_cfg=None, params=None,
                 backgrounds=None) -> None:
        from colibri_gen.renderer import SceneRenderer

        self.model = camera
        self.width = int(width or camera.width)
        self.height = int(height or camera.height)
        self.renderer = SceneRenderer(gen_cfg=gen_cfg, camera=camera, width=self.width, height=self.height,
                                      engine=engine, samples=samples, backgrounds=backgrounds)
        self.params = params
        self._pose = None
        self._index = 0
        self.last = None

    def render_frame(self, T_cam_trocar: np.ndarray, spec, t: float, T_cam_tool: np.ndarray | None = None,
                     timestamp: float = 0.0, index: int | None = None) -> Frame:
        """Render the trial's eye + trocar seen with ``T_cam_trocar`` (and the instrument at
        ``T_cam_tool``)."""
        i = self._index if index is None else index
        T_cam_eye = T_cam_trocar @ np.linalg.inv(spec.T_eye_trocar)
        res = self.renderer.render(T_cam_eye, spec.T_eye_trocar, T_cam_tool=T_cam_tool, eye_visible=True,
                                   params=self.frame_params(i))
        self.last = res
        self._index = i + 1
        return Frame(rgb=res.rgb, timestamp=float(timestamp), index=i)

    def set_look(self, params: dict | None) -> None:
        """The appearance of the frames from now on: a trial's draw
        (:func:`colibri_gen.sampling.sample_look`), None: the neutral look."""
        self.params = params

    def frame_params(self, index: int):
        """The appearance of frame ``index``: the look, its sensor noise drawn anew per frame."""
        p = self.params
        post = p.get("post") if isinstance(p, dict) else None
        if not post or not post.get("noise_std"):
            return p
        return {**p, "post": {**post, "noise_seed": int(post.get("noise_seed", 0)) + int(index)}}

    def set_optics(self, optics) -> None:
        """Depth of field from a :class:`~colibri_core.camera.CameraOptics` (None: all sharp)."""
        self.renderer.set_optics(optics)

    def set_motion(self, motion: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Motion blur for the next frames: the camera's poses at the exposure's start and end in
        the camera frame of the pose rendered (``sim.render_loop.exposure_motion``; None: still)."""
        self.renderer.set_motion(motion)

    def set_pose(self, T_cam_trocar: np.ndarray, spec, T_cam_tool: np.ndarray | None = None) -> None:
        self._pose = (T_cam_trocar, spec, T_cam_tool)

    def read(self) -> Frame:
        if self._pose is None:
            raise RuntimeError("RenderCamera.read(): no pose set (set_pose)")
        import time

        T, spec, T_tool = self._pose
        return self.render_frame(T, spec, 0.0, T_tool, timestamp=time.monotonic())

    def close(self) -> None:
        close = getattr(self.renderer, "close", None)
        if close is not None:
            close()
