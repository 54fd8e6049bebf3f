# 5-DoF hybrid parallel-serial micromanipulator (piezo motors, optical encoders).
# Joints q = [x, y, z, a, b]: x, y translations of the parallel stages (mm), z the decoupled
# prismatic insertion stage along the tool axis (mm), a tilt about base X and b tilt about the
# tilted Y (rad). T_base_tool = Trans(x, y, 0) Rx(a) Ry(b) Trans(0, 0, z) Trans(tool_tip_offset).
model: colibri-sim-5dof
limits:                     # hardware travel; the safety layer adds soft limits inside these
  x_mm: [-15.0, 15.0]
  y_mm: [-15.0, 15.0]
  z_mm: [-10.0, 25.0]
  a_rad: [-0.5, 0.5]        # +-28.6 deg
  b_rad: [-0.5, 0.5]
max_velocity:
  translation: 4.0          # mm/s per axis
  tilt: 0.35                # rad/s per axis
max_acceleration:
  translation: 40.0         # mm/s^2
  tilt: 4.0                 # rad/s^2
encoder_resolution_nm: 50.0     # translation encoders
encoder_resolution_urad: 5.0    # tilt encoders
settling_time_s: 0.05           # after a move reaches its target
position_tolerance_mm: 0.002    # "in position" band
tilt_tolerance_rad: 2.0e-5
tool_tip_offset_mm: [0.0, 0.0, 0.0]   # instrument tip in the Z-stage frame
home_position: [0.0, 0.0, 0.0, 0.0, 0.0]
