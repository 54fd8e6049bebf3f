"""Mesh helpers for the procedural builders: surfaces of revolution from (r, z) profiles.

Run inside bpy. Units: millimetres (one Blender unit = 1 mm; the scene's unit scale is 0.001).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import bpy

from blender_assets.lathe import revolve_arrays

Profile = Sequence[tuple[float, float]]


def revolve(name: str, polylines: Sequence[Profile], segments: int = 64,
            material_slots: Sequence[int] | None = None) -> bpy.types.Mesh:
    """A mesh of revolution about +Z from ``(r, z)`` polylines.

    Each polyline is smooth-shaded on its own and shares no vertex with the others, so the
    corners between polylines stay sharp. Walking a polyline, the face normal points to
    ``e_theta x direction`` (e.g. up an outer wall: outwards). ``material_slots[i]`` is the
    material index of polyline ``i``.
    """
    verts, faces, face_line = revolve_arrays(polylines, segments)
    face_mat = [material_slots[i] if material_slots else 0 for i in face_line]
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(verts.tolist(), [], faces)
    mesh.polygons.foreach_set("use_smooth", [True] * len(faces))
    mesh.polygons.foreach_set("material_index", face_mat)
    mesh.update()
    return mesh


def new_object(name: str, mesh: bpy.types.Mesh, materials: Sequence[bpy.types.Material],
               parent: bpy.types.Object | None = None, collection=None) -> bpy.types.Object:
    for m in materials:
        mesh.materials.append(m)
    ob = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(ob)
    if parent is not None:
        ob.parent = parent
    return ob


def new_empty(name: str, collection=None) -> bpy.types.Object:
    ob = bpy.data.objects.new(name, None)
    (collection or bpy.context.scene.collection).objects.link(ob)
    return ob


def arc(center_r: float, center_z: float, radius: float, a0: float, a1: float, n: int) -> list[tuple[float, float]]:
    """Points of a circular arc in the (r, z) plane, angles from +r towards +z."""
    return [(center_r + radius * math.cos(a0 + (a1 - a0) * i / n), center_z + radius * math.sin(a0 + (a1 - a0) * i / n))
            for i in range(n + 1)]
