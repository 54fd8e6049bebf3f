%YAML:1.0
# Nominal hand-eye result T_tool_cam (camera pose in the tool frame, mm), OpenCV FileStorage.
# The camera sits 35 mm behind and 15 mm beside the tip, looking at a point 8 mm ahead of it.
# Replace with the output of `colibri-dock calibrate hand-eye`.
---
T_tool_cam: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ 1., 0., 0., 0., 0., 0.94420018144577644, 0.32937215631829408,
       -15., 0., -0.32937215631829408, 0.94420018144577644, -35., 0., 0.,
       0., 1. ]
units: mm
method: nominal CAD mount (replace with colibri-dock calibrate hand-eye)
