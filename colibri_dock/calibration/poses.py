"""The robot-pose file of a calibration recording and the calibration pose-set generator.

``poses.jsonl``: one JSON object per line, one line per image, appended after its image file
is written (so a killed recording leaves at worst one torn last line, which is skipped)::

    {"image": "000000.png", "index": 0, "q": [x, y, z, a, b],
     "T_base_tool": [[r00, r01, r02, tx], [..], [..], [0, 0, 0, 1]]}

``q`` in mm and rad, ``T_base_tool`` the 4x4 tool pose in the robot base frame (mm), as
:meth:`Kinematics.forward` gives it for the measured joints. ``image`` is relative to the
folder of images. Extra keys (``timestamp``, ``q_target``) are allowed and ignored.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colibri_core.kinematics import Kinematics
from colibri_core.transforms import compose, is_rigid


class PoseFileError(ValueError):
    """A poses file is missing or malformed."""


@dataclass
class PoseRecord:
    image: str
    q: np.ndarray
    T_base_tool: np.ndarray
    index: int = -1
    extra: dict | None = None

    def to_json(self) -> str:
        obj = {"image": self.image, "index": int(self.index),
               "q": [float(v) for v in np.asarray(self.q, float).reshape(5)],
               "T_base_tool": np.asarray(self.T_base_tool, float).reshape(4, 4).tolist()}
        obj.update(self.extra or {})
        return json.dumps(obj)


def append_pose_record(path: str | Path, record: PoseRecord) -> None:
    """Append one line with a single ``write`` on an ``O_APPEND`` descriptor, then fsync."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = (record.to_json() + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)


def _finite_array(value, shape: tuple[int, ...]) -> np.ndarray | None:
    """``value`` as a finite float array of ``shape``, else None (strings, booleans, ragged lists)."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    flat = np.asarray(value, dtype=object).ravel() if a.shape == shape else []
    if a.shape != shape or any(isinstance(x, bool) for x in flat) or not np.all(np.isfinite(a)):
        return None
    return a


def read_pose_records(path: str | Path, kinematics: Kinematics | None = None) -> list[PoseRecord]:
    """Read ``poses.jsonl``. A torn last line (killed writer) is skipped; any other bad line is
    an error naming the file and line. ``T_base_tool`` is computed from ``q`` with
    ``kinematics`` when a line has only ``q``."""
    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"{path}: poses file not found")
    lines = path.read_text().splitlines()
    records: list[PoseRecord] = []
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            if lineno == len(lines):  # torn last line of an interrupted recording
                continue
            raise PoseFileError(f"{path}:{lineno}: not a JSON object") from None
        if not isinstance(obj, dict) or "image" not in obj:
            raise PoseFileError(f"{path}:{lineno}: each line needs an 'image' key")
        q = obj.get("q")
        if q is not None:
            q = _finite_array(q, (5,))
            if q is None:
                raise PoseFileError(f"{path}:{lineno}: 'q' must be 5 finite numbers [x, y, z, a, b] (mm, rad)")
        T = obj.get("T_base_tool")
        if T is None:
            if q is None:
                raise PoseFileError(f"{path}:{lineno}: needs 'T_base_tool' (4x4) or 'q'")
            T = (kinematics or Kinematics()).forward(q)
        T = _finite_array(T, (4, 4))
        if T is None or not is_rigid(T, atol=1e-5):
            raise PoseFileError(f"{path}:{lineno}: 'T_base_tool' must be a rigid 4x4 matrix (row-major, mm)")
        index = obj.get("index", len(records))
        if isinstance(index, bool) or not isinstance(index, int):
            raise PoseFileError(f"{path}:{lineno}: 'index' must be an integer, got {index!r}")
        extra = {k: v for k, v in obj.items() if k not in ("image", "q", "T_base_tool", "index")}
        records.append(PoseRecord(str(obj["image"]), q if q is not None else np.full(5, np.nan), T, index,
                                  extra or None))
    if not records:
        raise PoseFileError(f"{path}: no poses in the file")
    names = [r.image for r in records]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise PoseFileError(f"{path}: image {dup[0]!r} has more than one pose")
    return records


def aim_joints(kinematics: Kinematics, T_tool_cam: np.ndarray, target_base: np.ndarray,
               a: float, b: float, z: float) -> np.ndarray:
    """Joints with tilts ``a, b`` and insertion ``z`` whose camera optical axis passes through
    ``target_base`` (x, y solve the two remaining constraints exactly)."""
    q = np.array([0.0, 0.0, z, a, b])
    T_base_cam = compose(kinematics.forward(q), T_tool_cam)
    c, d = T_base_cam[:3, 3], T_base_cam[:3, 2]
    # [x, y, 0] + c + s d = target  ->  s from the z row, then x, y
    s = (target_base[2] - c[2]) / d[2]
    xy = target_base[:2] - c[:2] - s * d[:2]
    return np.array([xy[0], xy[1], z, a, b])


def pose_set(
    kinematics: Kinematics,
    T_tool_cam: np.ndarray,
    target_base: np.ndarray,
    n_poses: int = 20,
    tilt_max_rad: float = 0.35,
    z_range_mm: tuple[float, float] = (-4.0, 4.0),
    aim_spread_mm: float = 3.0,
    margin: float | np.ndarray = (0.5, 0.5, 0.5, 0.02, 0.02),
    seed: int = 0,
) -> list[np.ndarray]:
    """A calibration pose set (pure function): ``n_poses`` joint vectors whose tilts cover a
    disc of radius ``tilt_max_rad`` in (a, b) on a sunflower spiral (so both tilt axes and
    their combinations appear), with insertions spread over ``z_range_mm`` and the camera
    aimed at ``target_base`` (the board centre) plus an offset of up to ``aim_spread_mm`` so
    the board moves over the image. Every pose is inside the robot limits minus ``margin``
    (a tilt disc that does not fit is shrunk until it does)."""
    if n_poses < 3:
        raise ValueError("a calibration pose set needs at least 3 poses")
    kin = kinematics
    rng = np.random.default_rng(seed)
    lo = kin.q_min + np.asarray(margin, float)
    hi = kin.q_max - np.asarray(margin, float)
    golden = np.pi * (3.0 - np.sqrt(5.0))
    target = np.asarray(target_base, float).reshape(3)
    qs: list[np.ndarray] = []
    for i in range(n_poses):
        r = np.sqrt((i + 0.5) / n_poses)
        phi = i * golden
        z = z_range_mm[0] + (z_range_mm[1] - z_range_mm[0]) * ((i * 0.618034) % 1.0)
        offset = rng.uniform(-aim_spread_mm, aim_spread_mm, 3) * np.array([1.0, 1.0, 0.0])
        scale = 1.0
        for _ in range(40):
            a, b = scale * tilt_max_rad * r * np.cos(phi), scale * tilt_max_rad * r * np.sin(phi)
            q = aim_joints(kin, T_tool_cam, target + offset, a, b, float(np.clip(z, lo[2], hi[2])))
            if np.all(q >= lo) and np.all(q <= hi):
                break
            scale *= 0.9
        else:
            raise ValueError(f"no pose aimed at {np.round(target, 2).tolist()} mm fits the robot limits "
                             "(move the board or reduce the tilt)")
        qs.append(q)
    return qs
