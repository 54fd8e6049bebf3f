"""The 23G valved trocar, built in its own frame: origin at the TEP (centre of the entry
opening on top of the hub), +Z the trocar axis out of the eye. Dimensions from
``configs/trocar_23g.yaml`` (``colibri_core.schemas.TrocarGeometry``), millimetres.

Parts (top to bottom): hub with a chamfered rim and the dark lumen (valve membrane, recessed
``LUMEN_RECESS_MM``), collar resting on the sclera, cannula inside the eye.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy

from blender_assets.materials import AOV_ENTRY, AOV_TROCAR, principled
from blender_assets.mesh import new_empty, new_object, revolve

LUMEN_RECESS_MM = 0.01  # the valve sits just inside the opening; the TEP stays the opening's centre


@dataclass
class TrocarAsset:
    root: bpy.types.Object  # empty at the TEP; set its matrix_world to T_eye_trocar
    steel: bpy.types.Material
    hub: bpy.types.Material
    lumen: bpy.types.Material
    objects: list


def build_trocar(geometry, segments: int = 96, collection=None) -> TrocarAsset:
    """``geometry``: a ``TrocarGeometry``."""
    g = geometry
    hub_r, hub_h = g.hub_diameter_mm / 2, g.hub_height_mm
    col_r, col_h = g.collar_diameter_mm / 2, g.collar_height_mm
    can_or, can_ir = g.cannula_outer_diameter_mm / 2, g.cannula_inner_diameter_mm / 2
    lum_r = g.lumen_diameter_mm / 2
    c = min(0.08, 0.25 * (hub_r - lum_r), 0.25 * hub_h)  # rim chamfer
    z_col_top, z_col_bot = -hub_h, -hub_h - col_h
    z_can_bot = z_col_bot - g.cannula_length_mm

    steel = principled("trocar_steel", (0.8, 0.8, 0.82), 1.0, 0.25, {AOV_TROCAR: 1.0})
    hub = principled("trocar_hub", (0.8, 0.8, 0.82), 0.8, 0.3, {AOV_TROCAR: 1.0})
    lumen = principled("trocar_lumen", (0.02, 0.02, 0.02), 0.0, 0.6, {AOV_TROCAR: 1.0, AOV_ENTRY: 1.0})
    root = new_empty("trocar", collection)

    hub_lines = [
        [(hub_r, z_col_top), (hub_r, -c)],            # hub wall
        [(hub_r, -c), (hub_r - c, 0.0)],             # outer chamfer
        [(hub_r - c, 0.0), (lum_r, 0.0)],             # top annulus around the opening
        [(lum_r, 0.0), (lum_r, -LUMEN_RECESS_MM)],    # lumen wall
    ]
    collar_lines = [
        [(can_or, z_col_bot), (col_r, z_col_bot)],    # underside
        [(col_r, z_col_bot), (col_r, z_col_top)],     # collar edge
        [(col_r, z_col_top), (hub_r, z_col_top)],     # collar top
        [(can_ir, z_can_bot), (can_or, z_can_bot)],   # cannula tip ring
        [(can_or, z_can_bot), (can_or, z_col_bot)],   # cannula wall
    ]
    valve_lines = [[(lum_r, -LUMEN_RECESS_MM), (0.0, -LUMEN_RECESS_MM)]]
    obs = [
        new_object("trocar_hub", revolve("trocar_hub", hub_lines, segments), [hub], root, collection),
        new_object("trocar_collar", revolve("trocar_collar", collar_lines, segments), [steel], root, collection),
        new_object("trocar_lumen", revolve("trocar_lumen", valve_lines, segments), [lumen], root, collection),
    ]
    for ob in obs:
        ob.pass_index = 2
    return TrocarAsset(root, steel, hub, lumen, obs)
