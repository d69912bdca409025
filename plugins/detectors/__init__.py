"""Open-vocabulary 2-D detectors (Detector interface). None is built in yet: see the semantics issue."""
