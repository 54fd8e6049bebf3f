"""ColibriDoc synthetic data generator (Blender). bpy is imported only inside render code."""
