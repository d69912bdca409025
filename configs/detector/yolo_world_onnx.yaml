# YOLO-World exported to ONNX by Ultralytics (the paper's detector):
#   omnimap run detector=yolo_world_onnx detector.model_path=/models/yolov8s-worldv2.onnx \
#       'detector.classes=[chair,table,sofa]' segmenter=sam_onnx ...
name: yolo_world_onnx
model_path: ???
classes: []               # the vocabulary fixed at export, in export order
input_size: null          # null: from the model's input shape
score_threshold: 0.25     # Ultralytics' default conf for predict
nms_iou: 0.5
max_detections: 100
providers: [CPUExecutionProvider]
