# Replica in the NICE-SLAM layout: omnimap run dataset=replica dataset.root=/data/Replica/room0
# Intrinsics: NICE-SLAM configs/Replica/replica.yaml (1200x680, f = 600, c = (599.5, 339.5)).
name: replica
root: ???
fx: 600.0
fy: 600.0
cx: 599.5
cy: 339.5
depth_scale: 6553.5       # NICE-SLAM png_depth_scale
stride: 1
start: 0
max_frames: null
resize: null
depth_trunc: null
