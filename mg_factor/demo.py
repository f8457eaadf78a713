"""``mg-factor demo``: the whole pipeline on a seeded synthetic tabletop scene with exact ground truth."""
from __future__ import annotations

import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Optional

import numpy as np

from mg_factor.config import PipelineConfig
from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
from mg_factor.errors import InputError
from mg_factor.frontends.matching import MatchingConfig, match_predictions, matching_accuracy
from mg_factor.frontends.simulator import SimulatorConfig, all_ordered_pairs, family_config, \
    simulate_correspondences, simulate_predictions
from mg_factor.pipeline import PipelineResult, run_pipeline
from mg_factor.progress import Progress


@dataclass(frozen=True)
class DemoConfig:
    """The synthetic demo."""

    seed: int = 0
    """Seed of the scene and of the simulated predictions."""
    n_views: int = 5
    """Number of views (paper: N = 5 on GraspNet)."""
    preset: str = "smooth"
    """Simulator preset: 'smooth' (smooth-error dominated, default) or 'pixel_noise'."""
    family: Optional[str] = None
    """Front-end error family (``simulator.FAMILIES`` or 'random'), parameters drawn from ``seed``;
    overrides ``preset`` when set. Default None (use the preset)."""
    matcher: str = "dense"
    """'dense' (default): MASt3R-SLAM-style dense matching of the simulated pointmaps and descriptors
    (``mg_factor.frontends.matching``); 'ground_truth': the simulator's reprojection-based correspondences."""
    scene: SyntheticSceneConfig = field(default_factory=SyntheticSceneConfig)
    """Synthetic scene generator settings (n_views is overridden by ``n_views``)."""
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    """Everything after the front end."""


def simulator_preset(name: str) -> SimulatorConfig:
    presets = {"smooth": SimulatorConfig.smooth, "pixel_noise": SimulatorConfig.pixel_noise}
    if name not in presets:
        raise ValueError(f"unknown simulator preset '{name}', choose from {sorted(presets)}")
    return presets[name]()


def demo_simulator(config: "DemoConfig") -> tuple[str, SimulatorConfig]:
    """(family name, simulator config) of a demo: the family drawn for its seed, else the preset."""
    if config.family is not None:
        return family_config(config.family, config.seed)
    return config.preset, simulator_preset(config.preset)


def simulator_overrides(sim: SimulatorConfig) -> dict:
    """The fields of ``sim`` that differ from the default model (what a family drew), JSON-ready."""
    base = SimulatorConfig()
    return {f.name: getattr(sim, f.name) for f in fields(sim) if getattr(sim, f.name) != getattr(base, f.name)}


def exact_truth_report(result: PipelineResult) -> None:
    """With exact depth in every view: ``report['matching']`` (accuracy of every retained match against the
    true correspondence). The scale truth (``scale.per_view_rel_error``) comes from the pipeline."""
    scene = result.scene
    if all(v.depth is not None and v.depth_is_exact for v in scene.views):
        result.report["matching"] = {**result.report.get("matching", {}), **matching_accuracy(result.matches, scene)}


def synthetic_frontend(scene, sim: SimulatorConfig, seed: int, matcher: str = "dense", tau_q: float = 3.0,
                       progress: Progress | None = None, timings: dict | None = None):
    """Simulated MASt3R predictions for all ordered pairs, and their correspondences.

    ``matcher``: 'dense' runs the dense matcher on the simulated pointmaps/descriptors; 'ground_truth' takes
    the simulator's reprojection-based correspondences (sub-pixel noise + outliers).
    """
    progress = progress or Progress(quiet=True)
    pairs = all_ordered_pairs(len(scene))
    with progress.stage("simulate_predictions", timings):
        preds = simulate_predictions(scene, pairs, sim, seed)
    if matcher == "dense":
        with progress.stage("matching", timings):
            matches = match_predictions(preds, MatchingConfig(tau_Q=tau_q))
    elif matcher == "ground_truth":
        matches = simulate_correspondences(scene, pairs, sim, seed)
    else:
        raise InputError(f"matcher is {matcher!r}, expected 'dense' or 'ground_truth'")
    return preds, matches


def run_demo(config: DemoConfig = DemoConfig(), progress: Progress | None = None) -> PipelineResult:
    """Generate a scene, simulate MASt3R-like predictions, run the pipeline."""
    progress = progress or Progress(quiet=True)
    t0 = time.perf_counter()
    timings = {}
    with progress.stage("synthetic_scene", timings):
        syn = make_tabletop_scene(config.seed, replace(config.scene, n_views=config.n_views))
    scene = syn.scene
    family, sim = demo_simulator(config)
    preds, matches = synthetic_frontend(scene, sim, config.seed, config.matcher, config.pipeline.aggregate.tau_q,
                                        progress, timings)
    result = run_pipeline(scene, preds, matches, config.pipeline, progress)
    # Matching accuracy against the exact correspondence of every retained match (after tau_Q).
    result.report["matching"] = {"matcher": config.matcher}
    exact_truth_report(result)
    result.report["timings_s"] = {**timings, **result.report["timings_s"]}
    result.report["demo"] = {"seed": config.seed, "n_views": config.n_views, "preset": config.preset,
                             "family": family, "family_requested": config.family,
                             "simulator": simulator_overrides(sim), "matcher": config.matcher}
    result.report["timings_s"]["total"] = time.perf_counter() - t0
    return result


def export_capture(config: DemoConfig, folder) -> dict:
    """Write the demo's synthetic scene and its simulated predictions as files a user's capture would be:
    ``folder/sequence/`` (RGB-D sequence layout with float depth in metres, labels and
    ``sequence.json`` declaring the depth exact) and ``folder/predictions.npz`` (docs/mast3r_format.md,
    float32 throughout, at the scene's resolution).

    ``mg-factor reconstruct folder/sequence --frontend mast3r --predictions folder/predictions.npz
    --long-side <scene width>`` then runs on exactly the demo's inputs and reports the same numbers.
    Returns the two paths and the reconstruct options to use.
    """
    from mg_factor.datasets.base import LoaderConfig
    from mg_factor.datasets.rgbd_sequence import RGBDSequenceConfig, load_rgbd_sequence, write_rgbd_sequence
    from mg_factor.frontends.mast3r import PredictionSet, ResizeSpec, write_predictions

    if config.matcher != "dense":
        raise InputError("export_capture: a prediction file is matched densely; use matcher 'dense'")
    folder = Path(folder)
    syn = make_tabletop_scene(config.seed, replace(config.scene, n_views=config.n_views))
    _, sim = demo_simulator(config)
    preds = simulate_predictions(syn.scene, all_ordered_pairs(len(syn.scene)), sim, config.seed)
    seq = write_rgbd_sequence(syn.scene, folder / "sequence", exact_depth=True)
    loaded = load_rgbd_sequence(seq, config=RGBDSequenceConfig(loader=LoaderConfig(long_side_px=None)))
    H, W = syn.scene.hw
    K = np.stack([v.K for v in loaded.views])
    pset = PredictionSet(tuple(preds), ResizeSpec((H, W), (H, W), (1.0, 1.0), (0.0, 0.0)), K, K,
                         tuple(v.name for v in loaded.views), source=f"mg-factor simulator ({syn.scene.source})")
    path = write_predictions(folder / "predictions.npz", pset, descriptor_dtype="float32")
    return {"sequence": str(seq), "predictions": str(path), "long_side": max(H, W)}


def write_demo_outputs(result: PipelineResult, out_dir: Path) -> None:
    """Write all result files with the figures into ``out_dir`` (staged, swapped in whole; report.json last).

    For callers that already hold a result; commands use ``mg_factor.apps.run_files.RunFiles`` so that a bad or
    busy ``--out`` fails before the run.
    """
    from mg_factor.io.outputs import OutputConfig, write_result_folder

    write_result_folder(result, out_dir, OutputConfig(plots=True))
