# Simulated camera of rigd (mocks/render.py): 1280x720, fx = fy = 910 px, small plumb_bob distortion.
# ROS camera_info layout, as camera_calibration and OpenCV tools write it.
image_width: 1280
image_height: 720
camera_name: rigd_sim
camera_matrix:
  rows: 3
  cols: 3
  data: [910.0, 0.0, 639.5, 0.0, 910.0, 359.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.05, 0.02, 0.0005, -0.0003, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [910.0, 0.0, 639.5, 0.0, 0.0, 910.0, 359.5, 0.0, 0.0, 0.0, 1.0, 0.0]
