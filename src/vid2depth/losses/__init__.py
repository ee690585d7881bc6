"""Training losses: per-pixel maps before reduction (`photometric`, `smoothness`, and the 3D
alignment loss in `icp`), and the whole multi-scale objective (`total.compute_losses`)."""

from vid2depth.losses.photometric import pool_mask, reconstruction_map, ssim_map
from vid2depth.losses.smoothness import smoothness_map
from vid2depth.losses.total import compute_losses

__all__ = ["compute_losses", "pool_mask", "reconstruction_map", "smoothness_map", "ssim_map"]
