"""Segmenter-captioners (SegmenterCaptioner interface). None is built in yet: see the semantics issue."""
