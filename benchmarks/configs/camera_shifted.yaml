%YAML:1.0
---
# The "shifted look" evaluation camera (issue 13): other intrinsics than configs/camera.yaml
# (shorter focal length, off-centre principal point, stronger distortion), same 1280x720 sensor.
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1655.0, 0., 662.5, 0., 1651.2, 349.0, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.14, 0.32, -0.0011, 0.0009, 0. ]
