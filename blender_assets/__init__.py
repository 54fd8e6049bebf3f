"""Procedural Blender asset builders (run inside bpy)."""
