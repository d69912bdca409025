# Microsoft 7-Scenes / 3DMatch layout: omnimap run dataset=sevenscenes dataset.root=/data/7scenes/redkitchen/seq-01
name: sevenscenes
root: ???
depth_scale: 1000.0       # millimetres
stride: 1
start: 0
max_frames: null
resize: null
depth_trunc: null
# The colour and depth cameras are not registered; the depth is re-projected into the colour camera
# (plugins/datasets/sevenscenes.py cites both values). null: use the frames as delivered.
color_intrinsics: [525.0, 525.0, 320.0, 240.0]
depth_to_color:
  - [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03, -2.5558943178152542e-02]
  - [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03, 1.0109636268061706e-04]
  - [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01, 2.0318321729487039e-03]
  - [0.0, 0.0, 0.0, 1.0]
