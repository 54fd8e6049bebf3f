"""User-supplied models (.blend / .obj / .glb / .gltf) with a declared key point and axis.

The model is re-expressed in the generator's frame: the declared point (TEP for a trocar,
tip for an instrument) becomes the origin and the declared axis becomes +Z (trocar: out of
the eye; instrument: forward). ``scale_to_mm`` converts the file's units to mm (a glTF file
is in metres by its specification: ``scale_to_mm: 1000``; the importer's own unit conversion
is undone so every format reads the same way).
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from blender_assets.mesh import new_empty


class ModelImportError(ValueError):
    """A user model cannot be imported."""


def model_to_frame(point_mm, axis, scale_to_mm: float = 1.0) -> np.ndarray:
    """4x4 ``T_frame_model``: model coordinates (file units) -> frame with the key point at the
    origin and the axis along +Z (mm)."""
    from colibri_core.rotations import rotation_from_axis

    R = rotation_from_axis(np.asarray(axis, float)).T
    S = np.eye(4)
    S[:3, :3] *= scale_to_mm
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ (np.asarray(point_mm, float) * scale_to_mm)
    return T @ S


def import_model(path: str | Path, name: str, point_mm, axis, scale_to_mm: float = 1.0,
                 collection=None) -> tuple[bpy.types.Object, list[bpy.types.Object]]:
    """Import a model file under a new empty ``name``; returns (root, mesh objects)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise ModelImportError(f"{path}: model file not found")
    before = set(bpy.data.objects)
    ext = path.suffix.lower()
    try:
        if ext == ".obj":
            bpy.ops.wm.obj_import(filepath=str(path), forward_axis="Y", up_axis="Z")
        elif ext in (".glb", ".gltf"):
            bpy.ops.import_scene.gltf(filepath=str(path))
        elif ext == ".blend":
            with bpy.data.libraries.load(str(path), link=False) as (src, dst):
                dst.objects = list(src.objects)
            for ob in dst.objects:
                if ob is not None:
                    bpy.context.scene.collection.objects.link(ob)
        else:
            raise ModelImportError(f"{path}: unsupported model format '{ext}' (use .blend, .obj, .glb or .gltf)")
    except RuntimeError as exc:
        raise ModelImportError(f"{path}: import failed ({str(exc).strip().splitlines()[-1]})") from None
    new = [ob for ob in bpy.data.objects if ob not in before]
    meshes = [ob for ob in new if ob.type == "MESH"]
    if not meshes:
        raise ModelImportError(f"{path}: the file holds no mesh object")
    root = new_empty(name, collection)
    T_np = model_to_frame(point_mm, axis, scale_to_mm)
    if ext in (".glb", ".gltf"):
        # Blender's glTF importer converts the file's metres to scene units (here mm, unit scale
        # 0.001); undo that so that every format means "file units times scale_to_mm"
        T_np = T_np @ np.diag([*[bpy.context.scene.unit_settings.scale_length] * 3, 1.0])
    T = Matrix(T_np.tolist())
    bpy.context.view_layer.update()
    for ob in new:
        if ob.parent is None or ob.parent not in new:
            mw = ob.matrix_world.copy()
            ob.parent = root
            ob.matrix_parent_inverse = Matrix.Identity(4)
            ob.matrix_basis = T @ mw
    return root, meshes
