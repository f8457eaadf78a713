"""Pipeline configuration: one frozen dataclass per stage, gathered here.

Each stage's config lives at the top of its own module (with a docstring per field); this module only
composes them, so there is one obvious place to look for any default.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from mg_factor.aggregate import AggregateConfig
from mg_factor.scale import ScaleConfig


@dataclass(frozen=True)
class PipelineConfig:
    """Everything after the front end (predictions + correspondences in, depth/cloud/report out)."""

    aggregate: AggregateConfig = field(default_factory=AggregateConfig)
    """Depth aggregation and tau_Q correspondence filtering (``mg_factor.aggregate``)."""
    scale: ScaleConfig = field(default_factory=ScaleConfig)
    """Triangulation-based scale recovery (``mg_factor.scale``)."""
    scale_source: str = "triangulation"
    """'triangulation' (paper, default) or 'pose_alignment' (the ablation baseline "without A")."""
