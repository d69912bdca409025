"""Gaussian rasterizers (Rasterizer interface): differentiable renderers of 3D Gaussians."""
