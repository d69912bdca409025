# TUM RGB-D: omnimap run dataset=tum dataset.root=/data/rgbd_dataset_freiburg1_desk dataset.preset=fr1
name: tum
root: ???
preset: null              # fr1 | fr2 | fr3 (published TUM calibrations), or set fx/fy/cx/cy
fx: null
fy: null
cx: null
cy: null
depth_scale: 5000.0       # TUM depth PNGs: 5000 units per metre
max_time_difference: 0.02 # s, TUM associate.py default
stride: 1
start: 0
max_frames: null
resize: null
depth_trunc: null
