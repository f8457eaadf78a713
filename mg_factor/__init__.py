"""mg-factor: metric-scale, multi-view-consistent depth and uncertainty-annotated point clouds
from a few posed RGB views (the geometry backend of MG-Grasp)."""

__version__ = "0.1.0"
