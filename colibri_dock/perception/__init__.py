"""Perception: from a camera frame (or the simulator's truth) to a trocar estimate.

``base.Estimate`` is what the planner consumes; ``oracle`` (simulator truth), ``noisy``
(oracle + error model) and ``learned`` (the exported networks, the trocar model fit, the hub fit).
"""

from colibri_dock.perception.base import Estimate, FrameTruth, Perception

__all__ = ["Estimate", "FrameTruth", "Perception", "fits_trocar", "make_perception"]


def fits_trocar(kind: str, config) -> bool:
    """Whether a perception of ``kind`` with ``config`` (``DockConfig.perception``) labels some of
    its axes as the trocar-model fit's (``axis_source`` "fit"): the learned one with the fit on,
    the noisy one with ``fit_axis_prob`` > 0 (the gate's ``min_fit_axes`` applies to those only)."""
    if kind in ("learned", "render"):
        return bool(config.learned.fit.enabled)
    if kind == "noisy":
        return config.noisy.fit_axis_prob > 0
    return False


def make_perception(kind: str, camera, trocar, config, models_dir=None, seed: int = 0,
                    T_tool_cam=None, optics=None) -> Perception:
    """Build a perception of ``kind`` ``oracle`` | ``noisy`` | ``learned`` (``render`` in the
    simulation is ``learned`` fed by a render camera). ``T_tool_cam`` (the calibrated hand-eye)
    lets the learned perception look for the instrument tip where the calibration predicts it;
    ``optics`` (the camera file's lens, ``colibri_core.camera.read_camera_optics``) lets its hub fit
    allow for the depth of field."""
    if kind == "oracle":
        from colibri_dock.perception.oracle import OraclePerception

        return OraclePerception(camera, trocar)
    if kind == "noisy":
        from colibri_dock.perception.noisy import NoisyPerception

        return NoisyPerception(camera, trocar, config.noisy, seed=seed)
    if kind in ("learned", "render"):
        from colibri_dock.perception.learned import LearnedPerception

        return LearnedPerception.from_config(camera, trocar, config.learned, models_dir=models_dir,
                                             T_tool_cam=T_tool_cam, optics=optics)
    raise ValueError(f"unknown perception {kind!r} (oracle, noisy, learned)")
