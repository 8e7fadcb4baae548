# A berth camera for rigd's harbour-light rows (bench/localise.py's hard rows, 1.2-3 m):
# the simulated camera's 1280x720 sensor (3 um pixels) behind a lens 3x longer, 8.2 mm:
# fx = fy = 2730 px, a 26.4 x 15.0 deg view (0.56 x 0.32 m at 1.2 m, 1.4 x 0.8 m at 3 m).
# The sim lens (sim_camera.yaml, 910 px) is a close-range station's: its poses of the plate
# reach the placing tolerance to about 1.5 m. ROS camera_info layout.
image_width: 1280
image_height: 720
camera_name: rigd_berth
camera_matrix:
  rows: 3
  cols: 3
  data: [2730.0, 0.0, 639.5, 0.0, 2730.0, 359.5, 0.0, 0.0, 1.0]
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
  data: [2730.0, 0.0, 639.5, 0.0, 0.0, 2730.0, 359.5, 0.0, 0.0, 0.0, 1.0, 0.0]
