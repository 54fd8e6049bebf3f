"""Rotations: the paper's 6D representation, angles, Markley averaging, robust axis means.

The 6D functions work on numpy arrays and on torch tensors alike (batched over leading
dimensions), so training and runtime share one implementation. Nothing here imports torch.
"""

from __future__ import annotations

import numpy as np

# ----------------------------------------------------------------------------- backend helpers


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def _cross(a, b):
    """Cross product over the last axis; numpy or torch."""
    i1, i2 = [1, 2, 0], [2, 0, 1]
    return a[..., i1] * b[..., i2] - a[..., i2] * b[..., i1]


def _normalize(v, eps: float = 1e-12):
    n = (v * v).sum(-1)[..., None] ** 0.5
    if _is_torch(v):
        return v / n.clamp_min(eps)
    return v / np.maximum(n, eps)


def _stack_columns(cols):
    if _is_torch(cols[0]):
        import torch

        return torch.stack(cols, dim=-1)
    return np.stack(cols, axis=-1)


# ----------------------------------------------------------------------------- bases


def perpendicular_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(e1, e2)`` perpendicular to the unit ``axis`` and to each other
    (``e1 = axis x helper``, ``e2 = axis x e1``; the helper is +X unless ``axis`` is near it, then
    +Y). ``axis`` must be unit length (not normalized here, so callers get bit-identical results)."""
    a = np.asarray(axis, dtype=float)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


# ----------------------------------------------------------------------------- 6D representation


def rot6d_from_matrix(R):
    """``[R_Z | R_Y]``: the third then the second column of R, shape (..., 6)."""
    if _is_torch(R):
        import torch

        return torch.cat([R[..., :, 2], R[..., :, 1]], dim=-1)
    R = np.asarray(R, dtype=float)
    return np.concatenate([R[..., :, 2], R[..., :, 1]], axis=-1)


def matrix_from_rot6d(r6):
    """Gram-Schmidt of ``[a1 | a2]`` (paper's permuted order): z = N(a1); x = N(a2 x z); y = z x x.

    Returns (..., 3, 3) proper rotations with columns x, y, z.
    """
    if not _is_torch(r6):
        r6 = np.asarray(r6, dtype=float)
    a1, a2 = r6[..., 0:3], r6[..., 3:6]
    z = _normalize(a1)
    x = _normalize(_cross(a2, z))
    y = _cross(z, x)
    return _stack_columns([x, y, z])


def axis_from_rot6d(r6):
    """The trocar axis (R_Z) of a 6D vector: the normalised first three values."""
    return _normalize(r6[..., 0:3] if _is_torch(r6) else np.asarray(r6, float)[..., 0:3])


# ----------------------------------------------------------------------------- angles


def angle_between_axes(a, b) -> np.ndarray:
    """Angle (rad) between direction vectors, shape (...,). Not normalised inputs are fine."""
    a = _normalize(np.asarray(a, dtype=float))
    b = _normalize(np.asarray(b, dtype=float))
    # atan2 form is accurate for tiny and near-pi angles alike
    c = np.linalg.norm(np.cross(a, b), axis=-1)
    d = np.sum(a * b, axis=-1)
    return np.arctan2(c, d)


def rotation_angle(R_a, R_b) -> np.ndarray:
    """Geodesic angle (rad) between rotation matrices (accurate for tiny angles too)."""
    from scipy.spatial.transform import Rotation

    R = np.swapaxes(np.asarray(R_a, float), -1, -2) @ np.asarray(R_b, float)
    shape = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).magnitude().reshape(shape)


def rotation_from_axis(axis, roll: float = 0.0) -> np.ndarray:
    """The canonical rotation whose Z column is ``axis`` (minimal rotation from +Z, then roll).

    Used to compare or average rotations of a rotationally symmetric object: the roll about
    the axis is unobservable, so it is fixed to a canonical value.
    """
    from scipy.spatial.transform import Rotation

    z = np.asarray(axis, dtype=float)
    z = z / np.linalg.norm(z)
    ez = np.array([0.0, 0.0, 1.0])
    v = np.cross(ez, z)
    s, c = np.linalg.norm(v), float(np.dot(ez, z))
    if s < 1e-12:
        R0 = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        R0 = Rotation.from_rotvec(v / s * np.arctan2(s, c)).as_matrix()
    return R0 @ Rotation.from_rotvec([0.0, 0.0, roll]).as_matrix()


def rotation_between(a, b) -> np.ndarray:
    """The minimal rotation matrix taking direction ``a`` onto direction ``b`` (3-vectors, any
    length; antiparallel inputs get a half turn about an axis perpendicular to ``a``)."""
    from scipy.spatial.transform import Rotation

    a = _normalize(np.asarray(a, dtype=float))
    b = _normalize(np.asarray(b, dtype=float))
    k = np.cross(a, b)
    s, c = float(np.linalg.norm(k)), float(np.dot(a, b))
    if s < 1e-15:
        if c > 0:
            return np.eye(3)
        k = perpendicular_basis(a)[0]
        return Rotation.from_rotvec(k * np.pi).as_matrix()
    return Rotation.from_rotvec(k / s * np.arctan2(s, c)).as_matrix()


# ----------------------------------------------------------------------------- averaging


def markley_mean(rotations: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Average rotation by Markley et al. (2007): the principal eigenvector of sum w q q^T.

    ``rotations``: (N, 3, 3). Returns a 3x3 rotation. Sign-invariant in q by construction.
    """
    from scipy.spatial.transform import Rotation

    Rs = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    if len(Rs) == 0:
        raise ValueError("markley_mean needs at least one rotation")
    q = Rotation.from_matrix(Rs).as_quat()  # (N, 4) scalar-last
    w = np.ones(len(q)) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    if w.shape[0] != q.shape[0] or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("weights must be non-negative, one per rotation, not all zero")
    M = (q * w[:, None]).T @ q
    eigvals, eigvecs = np.linalg.eigh(M)
    return Rotation.from_quat(eigvecs[:, np.argmax(eigvals)]).as_matrix()


def markley_mean_axis(axes: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Markley average of a symmetric object's axes; returns the mean axis (unit 3-vector).

    Each axis becomes a canonical, roll-free rotation first, so an arbitrary, unsupervised
    roll cannot bias the mean. The canonical rotations are built in a frame whose +Z is the
    (weighted) direction mean of the axes: built from a fixed +Z instead, they become
    near-singular for axes close to -Z (a trocar facing the camera), where a few degrees of
    noise turn into large inconsistent rolls that drag the average.
    """
    A = np.asarray(axes, dtype=float).reshape(-1, 3)
    if len(A) == 0:
        raise ValueError("markley_mean_axis needs at least one axis")
    A = _normalize(A)
    w = np.ones(len(A)) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    ref = (A * w[:, None]).sum(axis=0)
    if np.linalg.norm(ref) < 1e-9:  # axes cancel out: any reference will do
        ref = A[0]
    R_ref = rotation_from_axis(ref)
    local = A @ R_ref  # R_ref^T a, row by row: every axis now close to +Z
    Rs = np.stack([rotation_from_axis(a) for a in local])
    return R_ref @ markley_mean(Rs, w)[:, 2]


def robust_axis_mean(
    axes: np.ndarray,
    max_angle: float = np.deg2rad(10.0),
    mad_factor: float = 3.0,
    iterations: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean direction of unit axes with outlier rejection.

    Starts from the axis that minimises the summed angle to all others (a medoid, robust to
    up to half outliers), then iterates: keep the axes within
    ``min(max_angle, median + mad_factor * 1.4826 * MAD)`` of the current mean, re-average.
    Returns ``(mean_axis, inlier_mask)``.
    """
    A = _normalize(np.asarray(axes, dtype=float).reshape(-1, 3))
    if len(A) == 0:
        raise ValueError("robust_axis_mean needs at least one axis")
    if not np.all(np.isfinite(A)):
        raise ValueError("robust_axis_mean: axes contain NaN or inf")
    pairwise = np.arccos(np.clip(A @ A.T, -1.0, 1.0))
    mean = A[np.argmin(pairwise.sum(axis=1))]
    inliers = np.ones(len(A), dtype=bool)
    for _ in range(iterations):
        ang = angle_between_axes(A, mean[None, :])
        med = np.median(ang)
        mad = np.median(np.abs(ang - med))
        thresh = min(max_angle, med + mad_factor * 1.4826 * mad + 1e-9)
        new_inliers = ang <= max(thresh, 1e-9)
        if not new_inliers.any():
            new_inliers = ang <= ang.min()
        s = A[new_inliers].sum(axis=0)
        mean = s / np.linalg.norm(s)
        if np.array_equal(new_inliers, inliers):
            inliers = new_inliers
            break
        inliers = new_inliers
    return mean, inliers
