"""3D: Gaussians, their differentiable rasteriser, the reconstruction of the completed target, and the PLY and
.splat files."""
