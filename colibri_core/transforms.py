"""Rigid transforms as 4x4 homogeneous matrices named ``T_a_b`` (maps points in b to a).

This module is the only place where the Blender-camera -> OpenCV-camera frame change lives
(:func:`T_cv_from_blender_cam`), see CONVENTIONS.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# p_cv = diag(1, -1, -1) p_blender_cam  (Blender cameras look down -Z with +Y up)
_BLENDER_CAM_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a translation (mm)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=float).reshape(3, 3)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (exact, no general matrix inverse)."""
    T = np.asarray(T, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def compose(*Ts: np.ndarray) -> np.ndarray:
    """``compose(T_a_b, T_b_c, ...)`` = ``T_a_b @ T_b_c @ ...``."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=float)
    return out


def apply_T(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Transform points of shape (..., 3)."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(points, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def T_cv_from_blender_cam(T_blendercam_x: np.ndarray) -> np.ndarray:
    """The one Blender->OpenCV camera frame change: ``T_cv_x = diag(1,-1,-1,1) @ T_blendercam_x``.

    Pass ``T_blendercam_world`` (the inverse of a Blender camera's ``matrix_world``) to get
    ``T_cv_world``. The change is its own inverse, so the same function maps back.
    """
    return _BLENDER_CAM_TO_CV @ np.asarray(T_blendercam_x, dtype=float)


def look_at_R(forward: np.ndarray, up_hint: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation of an OpenCV camera (columns x right, y down, z forward) looking along ``forward``.

    ``up_hint`` is a world direction that should appear towards the top of the image.
    """
    z = np.asarray(forward, dtype=float)
    z = z / np.linalg.norm(z)
    up = np.asarray(up_hint, dtype=float)
    if abs(np.dot(up / np.linalg.norm(up), z)) > 0.999:
        up = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)  # right = forward x up  (y points down)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def is_rigid(T: np.ndarray, atol: float = 1e-6) -> bool:
    """True if ``T`` is a proper rigid transform (orthonormal, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or np.abs(T).max() > 1e12:
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(R.T @ R, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol
        and np.allclose(T[3], [0, 0, 0, 1], atol=atol)
    )


def save_transform_yaml(path: str | Path, T: np.ndarray, name: str = "T_tool_cam",
                        extra: dict[str, float | str] | None = None) -> None:
    """Write a 4x4 transform as an OpenCV ``FileStorage`` YAML matrix (mm)."""
    import cv2

    if not is_rigid(T, atol=1e-5):
        raise ValueError(f"{name} is not a rigid transform")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    fs.write(name, np.asarray(T, dtype=np.float64))
    fs.write("units", "mm")
    for key, value in (extra or {}).items():
        fs.write(key, value)
    fs.release()
    tmp.replace(path)


def load_transform_yaml(path: str | Path, name: str = "T_tool_cam") -> np.ndarray:
    """Read a 4x4 transform written by :func:`save_transform_yaml` (or by hand)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: transform file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):  # OpenCV's parser raises either on garbage
        raise ValueError(f"{path}: not an OpenCV FileStorage YAML file") from None
    if not fs.isOpened():
        raise ValueError(f"{path}: not an OpenCV FileStorage YAML file")
    from colibri_core.camera import read_filestorage_matrix

    node = fs.getNode(name)
    T = None if node.empty() else read_filestorage_matrix(node)
    fs.release()
    if T is None or T.shape != (4, 4):
        raise ValueError(f"{path}: key '{name}' missing or not a 4x4 matrix")
    T = T.astype(float)
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{path}: '{name}' holds a non-finite value (NaN or inf)")
    if not is_rigid(T, atol=1e-4):
        raise ValueError(f"{path}: '{name}' is not a rigid transform (R orthonormal with det +1, "
                         "last row 0 0 0 1)")
    return T
