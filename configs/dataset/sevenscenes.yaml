# Microsoft 7-Scenes / 3DMatch layout: omnimap run dataset=sevenscenes dataset.root=/data/7scenes/redkitchen/seq-01
name: sevenscenes
root: ???
depth_scale: 1000.0       # millimetres
stride: 1
start: 0
max_frames: null
resize: null
depth_trunc: null
