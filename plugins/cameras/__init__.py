"""Camera models (CameraModel interface): image formation applied after rasterization."""
