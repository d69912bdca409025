"""The Gaussian-splatting side of the map, independent of which rasterizer or optimiser plugin runs:
projection, normals from depth, losses, keyframes, instance labels, the splat PLY format,
rendering metrics and the rendered-depth mesh protocol."""
