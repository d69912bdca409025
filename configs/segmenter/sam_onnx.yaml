# Segment-Anything / MobileSAM ONNX pair prompted by the detector's boxes (the paper uses TAP).
name: sam_onnx
encoder_path: ???
decoder_path: ???
mask_threshold: 0.0       # SAM's mask_threshold on logits
min_predicted_iou: 0.5
providers: [CPUExecutionProvider]
