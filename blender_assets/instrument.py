"""The instrument: a 23G cannula ending in a fine 40G-like tip, built in the tool frame
(origin at the tip, +Z forward = the insertion direction, the shaft along -Z)."""

from __future__ import annotations

from dataclasses import dataclass

import bpy

from blender_assets.instrument_dims import (
    SHAFT_DIAMETER_MM,
    SHAFT_LENGTH_MM,
    TAPER_LENGTH_MM,
    TIP_DIAMETER_MM,
    TIP_LENGTH_MM,
)
from blender_assets.materials import principled
from blender_assets.mesh import arc, new_empty, new_object, revolve


@dataclass
class InstrumentAsset:
    root: bpy.types.Object  # empty at the tip; set its matrix_world to T_eye_tool
    steel: bpy.types.Material
    objects: list


def build_instrument(segments: int = 48, collection=None) -> InstrumentAsset:
    rs, rt = SHAFT_DIAMETER_MM / 2, TIP_DIAMETER_MM / 2
    z_taper = -TIP_LENGTH_MM
    z_shaft = z_taper - TAPER_LENGTH_MM
    steel = principled("instrument_steel", (0.75, 0.75, 0.77), 1.0, 0.25)
    root = new_empty("instrument", collection)
    tip_round = arc(0.0, -rt, rt, 0.0, 1.5707963, 6)  # hemispherical end: (rt, -rt) .. (0, 0)
    lines = [
        [(0.0, -SHAFT_LENGTH_MM), (rs, -SHAFT_LENGTH_MM)],
        [(rs, -SHAFT_LENGTH_MM), (rs, z_shaft)],
        [(rs, z_shaft), (rt, z_taper)],
        [(rt, z_taper), (rt, -rt)],
        tip_round,
    ]
    ob = new_object("instrument_shaft", revolve("instrument_shaft", lines, segments), [steel], root, collection)
    ob.pass_index = 3
    return InstrumentAsset(root, steel, [ob])
