"""ColibriDoc's shared core: camera model, transforms, rotations, configs, dataset schema.

The one place where projections, frame conversions and rotation representations live; the
generator, the trainer and the docking runtime all import from here. Imports neither bpy
nor torch.
"""

__version__ = "0.1.0"
