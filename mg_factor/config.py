"""Pipeline configuration: one frozen dataclass per stage, gathered here.

Each stage's config lives at the top of its own module (with a docstring per field); this module only
composes them, so there is one obvious place to look for any default.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from mg_factor.aggregate import AggregateConfig
from mg_factor.fuse import FuseConfig
from mg_factor.refine import RefineConfig
from mg_factor.scale import ScaleConfig
from mg_factor.uncertainty import UncertaintyConfig


@dataclass(frozen=True)
class PipelineConfig:
    """Everything after the front end (predictions + correspondences in, depth/cloud/report out)."""

    aggregate: AggregateConfig = field(default_factory=AggregateConfig)
    """Depth aggregation and tau_Q correspondence filtering (``mg_factor.aggregate``)."""
    scale: ScaleConfig = field(default_factory=ScaleConfig)
    """Triangulation-based scale recovery (``mg_factor.scale``)."""
    scale_source: str = "triangulation"
    """'triangulation' (paper, default) or 'pose_alignment' (the ablation baseline "without A")."""
    refine: RefineConfig = field(default_factory=RefineConfig)
    """Two-stage GTSAM refinement (``mg_factor.refine``)."""
    run_refinement: bool = True
    """False skips refinement (ablation "without B"): the scaled depth is fused directly."""
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
    """Marginal uncertainty from the refinement graph (``mg_factor.uncertainty``)."""
    fuse: FuseConfig = field(default_factory=FuseConfig)
    """Grasp-aware fusion and radius outlier filter (``mg_factor.fuse``)."""
    fuse_unrefined: bool = True
    """Also fuse the scaled, unrefined depth (for ``metrics.fused_unrefined``; costs one more fusion)."""
