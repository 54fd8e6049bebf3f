"""ColibriDoc docking runtime. Imports neither bpy nor torch at module import time."""
