"""Dimensions of the procedural instrument (mm), bpy-free so the numpy sampler can reason about
occlusion with the same numbers the Blender builder (:mod:`blender_assets.instrument`) uses."""

SHAFT_DIAMETER_MM = 0.64   # 23G
TIP_DIAMETER_MM = 0.10     # 40G-like
TIP_LENGTH_MM = 1.5
TAPER_LENGTH_MM = 0.6
SHAFT_LENGTH_MM = 70.0     # long enough to leave the frame towards the camera
