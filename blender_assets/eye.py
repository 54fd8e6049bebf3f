"""The eye, built in the eye frame (origin at the globe centre, +Z through the corneal apex):
sclera globe with procedural veins and colour variation, limbus, iris, pupil and a clear
cornea dome. Dimensions from ``colibri_core.schemas.EyeGeometry`` (mm)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import bpy

from blender_assets.materials import principled
from blender_assets.mesh import new_empty, new_object, revolve


@dataclass
class EyeAsset:
    root: bpy.types.Object
    sclera: bpy.types.Material
    iris: bpy.types.Material
    objects: list

    def set_appearance(self, p: dict) -> None:
        """Per-frame look from ``FrameParams.eye``."""
        nodes = self.sclera.node_tree.nodes
        g, red = float(p["sclera_gray"]), float(p["sclera_redness"])
        nodes["base_a"].outputs[0].default_value = (g, g * (1 - 0.5 * red), g * (1 - 0.8 * red), 1.0)
        nodes["base_b"].outputs[0].default_value = (g * 0.92, g * (0.85 - 0.6 * red), g * (0.8 - 0.7 * red), 1.0)
        nodes["veins_strength"].outputs[0].default_value = float(p["vein_strength"])
        nodes["veins_noise"].inputs["Scale"].default_value = float(p["vein_scale"])
        nodes["mapping"].inputs["Location"].default_value = tuple(float(x) for x in p["texture_offset"])
        ic = [float(c) for c in p["iris_color"]]
        self.iris.node_tree.nodes["iris_color"].outputs[0].default_value = (*ic, 1.0)


def _sclera_material() -> bpy.types.Material:
    m = principled("sclera", (0.85, 0.8, 0.75), 0.0, 0.35)
    nt = m.node_tree
    n, link = nt.nodes, nt.links.new
    bsdf = n["Principled BSDF"]
    tc = n.new("ShaderNodeTexCoord")
    mp = n.new("ShaderNodeMapping")
    mp.name = "mapping"
    link(tc.outputs["Object"], mp.inputs["Vector"])
    mott = n.new("ShaderNodeTexNoise")  # low-frequency colour variation
    mott.inputs["Scale"].default_value = 0.15
    mott.inputs["Detail"].default_value = 3.0
    link(mp.outputs["Vector"], mott.inputs["Vector"])
    a, b = n.new("ShaderNodeRGB"), n.new("ShaderNodeRGB")
    a.name, b.name = "base_a", "base_b"
    base = n.new("ShaderNodeMix")
    base.data_type = "RGBA"
    link(mott.outputs["Fac"], base.inputs["Factor"])
    link(a.outputs[0], base.inputs["A"])
    link(b.outputs[0], base.inputs["B"])
    veins = n.new("ShaderNodeTexNoise")  # vessel lines: a narrow band around the noise's mid level
    veins.name = "veins_noise"
    veins.inputs["Scale"].default_value = 3.0
    veins.inputs["Detail"].default_value = 8.0
    veins.inputs["Distortion"].default_value = 0.6
    link(mp.outputs["Vector"], veins.inputs["Vector"])
    band = n.new("ShaderNodeMapRange")
    band.inputs["From Min"].default_value = 0.0
    band.inputs["From Max"].default_value = 0.02
    band.inputs["To Min"].default_value = 1.0
    band.inputs["To Max"].default_value = 0.0
    sub = n.new("ShaderNodeMath")
    sub.operation = "ABSOLUTE"
    off = n.new("ShaderNodeMath")
    off.operation = "SUBTRACT"
    off.inputs[1].default_value = 0.5
    link(veins.outputs["Fac"], off.inputs[0])
    link(off.outputs[0], sub.inputs[0])
    link(sub.outputs[0], band.inputs["Value"])
    strength_val = n.new("ShaderNodeValue")
    strength_val.name = "veins_strength"
    vmul = n.new("ShaderNodeMath")
    vmul.operation = "MULTIPLY"
    link(band.outputs["Result"], vmul.inputs[0])
    link(strength_val.outputs[0], vmul.inputs[1])
    fac = n.new("ShaderNodeMix")
    fac.data_type = "RGBA"
    link(base.outputs["Result"], fac.inputs["A"])
    vessel = n.new("ShaderNodeRGB")
    vessel.outputs[0].default_value = (0.55, 0.06, 0.05, 1.0)
    link(vessel.outputs[0], fac.inputs["B"])
    link(vmul.outputs[0], fac.inputs["Factor"])
    link(fac.outputs["Result"], bsdf.inputs["Base Color"])
    return m


def _iris_material() -> bpy.types.Material:
    m = principled("iris", (0.3, 0.2, 0.1), 0.0, 0.6)
    nt = m.node_tree
    n, link = nt.nodes, nt.links.new
    tc = n.new("ShaderNodeTexCoord")
    mp = n.new("ShaderNodeMapping")
    mp.inputs["Scale"].default_value = (3.0, 3.0, 0.2)
    link(tc.outputs["Object"], mp.inputs["Vector"])
    noise = n.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 2.0
    noise.inputs["Detail"].default_value = 6.0
    link(mp.outputs["Vector"], noise.inputs["Vector"])
    col = n.new("ShaderNodeRGB")
    col.name = "iris_color"
    mul = n.new("ShaderNodeMix")
    mul.data_type = "RGBA"
    mul.blend_type = "MULTIPLY"
    mul.inputs["Factor"].default_value = 1.0
    link(col.outputs[0], mul.inputs["A"])
    link(noise.outputs["Color"], mul.inputs["B"])
    link(mul.outputs["Result"], n["Principled BSDF"].inputs["Base Color"])
    return m


def build_eye(eye, segments: int = 128, rings: int = 64, collection=None) -> EyeAsset:
    """``eye``: an ``EyeGeometry``."""
    R, rl, Rc = eye.globe_radius_mm, eye.limbus_radius_mm, eye.cornea_radius_of_curvature_mm
    z_l = math.sqrt(R * R - rl * rl)
    th_l = math.asin(rl / R)
    z_c = z_l - math.sqrt(max(Rc * Rc - rl * rl, 1e-6))
    globe = [(R * math.sin(p), -R * math.cos(p)) for p in
             (i * (math.pi - th_l) / rings for i in range(rings + 1))]
    a0 = math.atan2(z_l - z_c, rl)
    cornea = [(Rc * math.cos(a0 + (math.pi / 2 - a0) * i / 24), z_c + Rc * math.sin(a0 + (math.pi / 2 - a0) * i / 24))
              for i in range(25)]
    z_iris = z_l - 0.6
    sclera_m = _sclera_material()
    iris_m = _iris_material()
    limbus_m = principled("limbus", (0.35, 0.33, 0.36), 0.0, 0.5)
    pupil_m = principled("pupil", (0.005, 0.005, 0.005), 0.0, 0.3)
    cornea_m = principled("cornea", (1.0, 1.0, 1.0), 0.0, 0.02)
    b = cornea_m.node_tree.nodes["Principled BSDF"]
    b.inputs["Transmission Weight"].default_value = 1.0
    b.inputs["IOR"].default_value = 1.376
    cornea_m.diffuse_color = (0.9, 0.9, 0.95, 0.1)
    root = new_empty("eye", collection)
    obs = [
        new_object("sclera", revolve("sclera", [globe], segments), [sclera_m], root, collection),
        new_object("cornea", revolve("cornea", [cornea], segments), [cornea_m], root, collection),
        new_object("iris", revolve("iris", [[(rl, z_l), (eye.iris_radius_mm, z_iris)],
                                            [(eye.iris_radius_mm, z_iris), (eye.pupil_radius_mm, z_iris)],
                                            [(eye.pupil_radius_mm, z_iris - 0.01), (0.0, z_iris - 0.01)]],
                                   segments, material_slots=[0, 1, 2]),
                   [limbus_m, iris_m, pupil_m], root, collection),
    ]
    for ob in obs:
        ob.pass_index = 1
    obs[1].visible_shadow = False  # light reaches the iris through the clear cornea (no caustics needed)
    return EyeAsset(root, sclera_m, iris_m, obs)
