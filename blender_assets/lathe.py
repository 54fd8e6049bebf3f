"""Surfaces of revolution about +Z from ``(r, z)`` polylines, in pure Python/numpy (no bpy).

The one lathe used by the Blender builders (:func:`blender_assets.mesh.revolve`) and by the BOP
model export (:func:`blender_assets.trocar_profile.trocar_mesh`). Millimetres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Profile = Sequence[tuple[float, float]]


def revolve_arrays(polylines: Sequence[Profile], segments: int = 96
                   ) -> tuple[np.ndarray, list[tuple[int, ...]], list[int]]:
    """Vertices (N, 3), faces (quads / triangles, vertex indices) and, per face, the index of the
    polyline it came from. Each polyline has its own vertices (sharp corners between polylines);
    walking a polyline, the face normal points to ``e_theta x direction``."""
    verts: list[tuple[float, float, float]] = []
    faces: list[tuple[int, ...]] = []
    face_line: list[int] = []
    cos = [math.cos(2 * math.pi * j / segments) for j in range(segments)]
    sin = [math.sin(2 * math.pi * j / segments) for j in range(segments)]
    for li, line in enumerate(polylines):
        rings: list[list[int]] = []
        for r, z in line:
            if r <= 1e-9:
                verts.append((0.0, 0.0, z))
                rings.append([len(verts) - 1] * segments)
            else:
                base = len(verts)
                verts.extend((r * cos[j], r * sin[j], z) for j in range(segments))
                rings.append(list(range(base, base + segments)))
        for a, b in zip(rings[:-1], rings[1:], strict=True):
            for j in range(segments):
                k = (j + 1) % segments
                uniq = list(dict.fromkeys([a[j], a[k], b[k], b[j]]))
                if len(uniq) >= 3:
                    faces.append(tuple(uniq))
                    face_line.append(li)
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3), faces, face_line
