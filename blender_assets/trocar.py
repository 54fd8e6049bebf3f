"""The 23G valved trocar, built in its own frame: origin at the TEP (centre of the entry
opening on top of the hub), +Z the trocar axis out of the eye. Dimensions from
``configs/trocar_23g.yaml`` (``colibri_core.schemas.TrocarGeometry``), millimetres.

The profiles are defined once in :mod:`blender_assets.trocar_profile` (also the BOP model).
Parts (top to bottom): hub with a chamfered rim and the dark lumen (valve membrane, recessed
``LUMEN_RECESS_MM``), collar resting on the sclera, cannula inside the eye.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy

from blender_assets.materials import AOV_ENTRY, AOV_TROCAR, principled
from blender_assets.mesh import new_empty, new_object, revolve
from blender_assets.trocar_profile import LUMEN_RECESS_MM, SEGMENTS, trocar_profiles

__all__ = ["LUMEN_RECESS_MM", "TrocarAsset", "build_trocar"]


@dataclass
class TrocarAsset:
    root: bpy.types.Object  # empty at the TEP; set its matrix_world to T_eye_trocar
    steel: bpy.types.Material
    hub: bpy.types.Material
    lumen: bpy.types.Material
    objects: list


def build_trocar(geometry, segments: int = SEGMENTS, collection=None) -> TrocarAsset:
    """``geometry``: a ``TrocarGeometry``."""
    prof = trocar_profiles(geometry)
    steel = principled("trocar_steel", (0.8, 0.8, 0.82), 1.0, 0.25, {AOV_TROCAR: 1.0})
    hub = principled("trocar_hub", (0.8, 0.8, 0.82), 0.8, 0.3, {AOV_TROCAR: 1.0})
    lumen = principled("trocar_lumen", (0.02, 0.02, 0.02), 0.0, 0.6, {AOV_TROCAR: 1.0, AOV_ENTRY: 1.0})
    root = new_empty("trocar", collection)
    obs = [
        new_object("trocar_hub", revolve("trocar_hub", prof["hub"], segments), [hub], root, collection),
        new_object("trocar_collar", revolve("trocar_collar", prof["collar"], segments), [steel], root, collection),
        new_object("trocar_lumen", revolve("trocar_lumen", prof["lumen"], segments), [lumen], root, collection),
    ]
    for ob in obs:
        ob.pass_index = 2
    return TrocarAsset(root, steel, hub, lumen, obs)
