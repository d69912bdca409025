# ScanNet exported layout (color/, depth/, pose/, intrinsic/):
#   omnimap run dataset=scannet dataset.root=/data/scannet/scene0000_00
name: scannet
root: ???
depth_scale: 1000.0       # ScanNet depth PNGs are millimetres
class_table: null         # TSV for label-filt ids; null = the single *.tsv in root
stride: 1
start: 0
max_frames: null
resize: null
depth_trunc: null
