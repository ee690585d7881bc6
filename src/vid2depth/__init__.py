"""vid2depth: unsupervised learning of depth and ego-motion from monocular video.

Implements Mahjourian, Wicke, Angelova, "Unsupervised Learning of Depth and Ego-Motion from
Monocular Video Using 3D Geometric Constraints" (CVPR 2018). See the README for conventions.
"""

__version__ = "0.1.0"
