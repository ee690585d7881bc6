"""The one typed configuration tree: data, model, loss, train.

Each group is a frozen dataclass with a docstring per field and validation in `__post_init__`;
the whole tree is validated once when built and saved into every checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

ICP_METRICS = ("point_to_plane", "point_to_point")
ICP_CORRESPONDENCES = ("projective", "nearest")


@dataclass(frozen=True)
class ModelConfig:
    num_frames: int = 3
    """Frames per training example (the ego-motion network sees all of them stacked)."""
    width: float = 1.0
    """Channel-width multiplier for both networks; 1.0 is the paper's widths."""

    def __post_init__(self) -> None:
        if self.num_frames < 2:
            raise ValueError(f"model.num_frames must be >= 2, got {self.num_frames}")
        if not self.width > 0:
            raise ValueError(f"model.width must be > 0, got {self.width}")


@dataclass(frozen=True)
class LossConfig:
    num_scales: int = 4
    """Scales of the loss pyramid, from the input resolution down by factors of 2."""
    reconstruction_weight: float = 0.85
    """alpha: masked L1 photometric reconstruction."""
    ssim_weight: float = 0.15
    """omega: (1 - SSIM) / 2 structural dissimilarity."""
    smoothness_weight: float = 0.05
    """gamma: edge-aware disparity smoothness (also scaled by 1 / 2^s per scale)."""
    icp_weight: float = 0.1
    """beta: the 3D point-cloud alignment loss (also scaled by 1 / 2^s per scale); 0 turns it off."""
    use_ssim: bool = True
    """Include the SSIM term (the paper's "no SSIM" ablation turns it off)."""
    use_principled_masks: bool = True
    """Weight photometric terms by the analytic validity masks (off: every pixel counts)."""
    icp_metric: str = "point_to_plane"
    """ICP error metric: "point_to_plane" (the paper's text) or "point_to_point" (the release)."""
    icp_correspondence: str = "projective"
    """ICP correspondences: "projective" data association or exact "nearest" neighbour."""
    icp_iterations: int = 10
    """ICP iterations (it may stop early once converged)."""

    def __post_init__(self) -> None:
        if not 1 <= self.num_scales <= 6:
            raise ValueError(f"loss.num_scales must be in [1, 6], got {self.num_scales}")
        for name in ("reconstruction_weight", "ssim_weight", "smoothness_weight", "icp_weight"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"loss.{name} must be >= 0, got {value}")
        if self.icp_metric not in ICP_METRICS:
            raise ValueError(f"loss.icp_metric must be one of {ICP_METRICS}, got {self.icp_metric!r}")
        if self.icp_correspondence not in ICP_CORRESPONDENCES:
            raise ValueError(
                f"loss.icp_correspondence must be one of {ICP_CORRESPONDENCES}, "
                f"got {self.icp_correspondence!r}"
            )
        if self.icp_iterations < 1:
            raise ValueError(f"loss.icp_iterations must be >= 1, got {self.icp_iterations}")

    @property
    def use_icp(self) -> bool:
        return self.icp_weight > 0
