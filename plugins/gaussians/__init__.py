"""3D Gaussian Splatting optimisers and rasterizers. None is built in yet: see the Gaussians issue."""
