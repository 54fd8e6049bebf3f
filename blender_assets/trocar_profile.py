"""The trocar's shape as (r, z) profiles of surfaces of revolution, in pure Python/numpy (no bpy):
the single definition used by the Blender builder (:mod:`blender_assets.trocar`) and by the
BOP model export (``models/obj_000001.ply``). Frame: origin at the TEP (centre of the entry
opening on top of the hub), +Z the trocar axis out of the eye; millimetres.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from blender_assets.lathe import revolve_arrays

LUMEN_RECESS_MM = 0.01  # the valve sits just inside the opening; the TEP stays the opening's centre
SEGMENTS = 96

Profile = list[tuple[float, float]]


def trocar_profiles(g) -> dict[str, list[Profile]]:
    """``{"hub": ..., "collar": ..., "lumen": ...}``: polylines of ``(r, z)`` per part.

    ``g``: a ``TrocarGeometry`` (``configs/trocar_23g.yaml``). Walking a polyline, the face
    normal points to ``e_theta x direction`` (outer walls upwards: outwards)."""
    hub_r, hub_h = g.hub_diameter_mm / 2, g.hub_height_mm
    col_r, col_h = g.collar_diameter_mm / 2, g.collar_height_mm
    can_or, can_ir = g.cannula_outer_diameter_mm / 2, g.cannula_inner_diameter_mm / 2
    lum_r = g.lumen_diameter_mm / 2
    c = min(0.08, 0.25 * (hub_r - lum_r), 0.25 * hub_h)  # rim chamfer
    z_col_top, z_col_bot = -hub_h, -hub_h - col_h
    z_can_bot = z_col_bot - g.cannula_length_mm
    hub = [
        [(hub_r, z_col_top), (hub_r, -c)],            # hub wall
        [(hub_r, -c), (hub_r - c, 0.0)],              # outer chamfer
        [(hub_r - c, 0.0), (lum_r, 0.0)],             # top annulus around the opening
        [(lum_r, 0.0), (lum_r, -LUMEN_RECESS_MM)],    # lumen wall
    ]
    collar = [
        [(can_or, z_col_bot), (col_r, z_col_bot)],    # underside
        [(col_r, z_col_bot), (col_r, z_col_top)],     # collar edge
        [(col_r, z_col_top), (hub_r, z_col_top)],     # collar top
        [(can_ir, z_can_bot), (can_or, z_can_bot)],   # cannula tip ring
        [(can_or, z_can_bot), (can_or, z_col_bot)],   # cannula wall
    ]
    lumen = [[(lum_r, -LUMEN_RECESS_MM), (0.0, -LUMEN_RECESS_MM)]]  # the dark valve membrane
    return {"hub": hub, "collar": collar, "lumen": lumen}


def trocar_mesh(g, segments: int = SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """The whole trocar as one triangle mesh: vertices (N, 3) mm and triangles (M, 3) int."""
    all_v, all_f = [], []
    n = 0
    for lines in trocar_profiles(g).values():
        v, faces, _ = revolve_arrays(lines, segments)
        for f in faces:
            for t in range(1, len(f) - 1):  # fan triangulation (quads -> 2 triangles)
                all_f.append((f[0] + n, f[t] + n, f[t + 1] + n))
        all_v.append(v)
        n += len(v)
    return np.concatenate(all_v), np.asarray(all_f, dtype=np.int64)


def write_ply(path: str | Path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """ASCII PLY (x, y, z float; faces as ``vertex_indices`` lists), as the BOP toolkit reads it."""
    v = np.asarray(vertices, float)
    f = np.asarray(triangles, int)
    lines = ["ply", "format ascii 1.0", "comment colibri-gen trocar model, millimetres, origin at the TEP, +Z axis",
             f"element vertex {len(v)}", "property float x", "property float y", "property float z",
             f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    lines += [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    lines += [f"3 {a} {b} {c}" for a, b, c in f]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(path).with_name(f".{Path(path).name}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of an ASCII PLY written by :func:`write_ply`."""
    text = Path(path).read_text().splitlines()
    end = text.index("end_header")
    nv = next(int(ln.split()[-1]) for ln in text[:end] if ln.startswith("element vertex"))
    nf = next(int(ln.split()[-1]) for ln in text[:end] if ln.startswith("element face"))
    v = np.array([[float(x) for x in ln.split()] for ln in text[end + 1:end + 1 + nv]])
    f = np.array([[int(x) for x in ln.split()[1:]] for ln in text[end + 1 + nv:end + 1 + nv + nf]])
    return v, f


def model_info(vertices: np.ndarray) -> dict:
    """BOP ``models_info`` entry of a mesh: diameter (largest vertex distance), min / size per axis."""
    v = np.asarray(vertices, float)
    from scipy.spatial import ConvexHull

    hull = v[ConvexHull(v).vertices]
    d = np.sqrt(((hull[:, None, :] - hull[None, :, :]) ** 2).sum(-1)).max()
    lo, hi = v.min(0), v.max(0)
    return {"diameter": float(d), "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}
