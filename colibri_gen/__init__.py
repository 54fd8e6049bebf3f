"""ColibriDoc synthetic data generator (Blender). bpy is imported only inside render code
(:mod:`colibri_gen.renderer`, the worker processes)."""

__version__ = "0.1.0"
