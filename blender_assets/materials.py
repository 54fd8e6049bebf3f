"""Node materials of the generator (Principled BSDF) with AOV outputs for the label passes.

Two AOVs are written: ``trocar`` (1 on every trocar surface) and ``entry`` (1 on the entry
opening). AOVs are accumulated like colour, so they give anti-aliased coverage masks.
"""

from __future__ import annotations

import bpy

AOV_TROCAR = "trocar"
AOV_ENTRY = "entry"


def principled(name: str, rgb=(0.8, 0.8, 0.8), metallic: float = 0.0, roughness: float = 0.5,
               aovs: dict[str, float] | None = None) -> bpy.types.Material:
    m = bpy.data.materials.new(name)
    enable_nodes(m)
    nt = m.node_tree
    bsdf = nt.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
    bsdf.inputs["Metallic"].default_value = metallic
    bsdf.inputs["Roughness"].default_value = roughness
    for aov_name, value in (aovs or {}).items():
        add_aov(m, aov_name, value)
    m.diffuse_color = (*rgb, 1.0)
    return m


def enable_nodes(idblock) -> None:
    """``use_nodes = True`` (deprecated in Blender 5, where it is still needed for a node tree)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        idblock.use_nodes = True


def add_aov(material: bpy.types.Material, aov_name: str, value: float = 1.0) -> None:
    node = material.node_tree.nodes.new("ShaderNodeOutputAOV")
    node.aov_name = aov_name
    node.inputs["Value"].default_value = value


def bsdf(material: bpy.types.Material):
    return material.node_tree.nodes["Principled BSDF"]


def set_principled(material: bpy.types.Material, rgb=None, metallic=None, roughness=None) -> None:
    b = bsdf(material)
    if rgb is not None:
        b.inputs["Base Color"].default_value = (*[float(c) for c in rgb[:3]], 1.0)
        material.diffuse_color = (*[float(c) for c in rgb[:3]], 1.0)
    if metallic is not None:
        b.inputs["Metallic"].default_value = float(metallic)
    if roughness is not None:
        b.inputs["Roughness"].default_value = float(roughness)


def register_aovs(view_layer) -> None:
    existing = {a.name for a in view_layer.aovs}
    for name in (AOV_TROCAR, AOV_ENTRY):
        if name not in existing:
            aov = view_layer.aovs.add()
            aov.name = name
            aov.type = "VALUE"
