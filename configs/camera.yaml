%YAML:1.0
---
# The rig's robot-mounted camera (Teslong magnifier camera), OpenCV FileStorage format, as
# cv2.calibrateCamera tools write it. Replace with the output of `colibri-dock calibrate camera`.
# Pixel convention: the centre of the top-left pixel is (0, 0). Units: pixels.
# fx ~ 1810 px gives a ~39 x 22 degree field of view: about 32 x 18 mm at the 45 mm working
# distance where docking starts (30-80 mm is the camera's usable range).
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1812.4, 0., 646.2, 0., 1809.7, 357.9, 0., 0., 1. ]
# k1 k2 p1 p2 k3 (OpenCV's 5-coefficient model)
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.085, 0.21, 0.0004, -0.0006, 0. ]
# Optics (optional: all three or none), for depth of field in the simulation's renders
# (sim.render.depth_of_field) and the generator's (render.depth_of_field): the lens's f-number, its
# focus distance along the optical axis (mm) and the sensor's pixel pitch at image_width (um; with
# fx it gives the focal length, 5.1 mm here). Assumed for a magnifier camera focused at the docking
# distance (the tip is 38 mm from the camera): ~2.5 mm of depth of field for a 2 px blur at
# 1280x720, 13 px of blur at 50 mm. Measure them on the rig.
f_number: 4.0
focus_distance_mm: 40.0
pixel_pitch_um: 2.8
