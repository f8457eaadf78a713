"""Command-line interface: ``mg-factor <command> ...`` (also ``python -m mg_factor``).

Each subcommand is a small function that parses its options into configs and calls library code.
Errors a user can act on (``MGFactorError``) are printed as one line with exit status 2.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from mg_factor.cli_checks import (LONG_SIDE_PX, OneLineParser, UsageError, float_in, int_in, long_side_type,
                                  seed_type, view_ids_type)
from mg_factor.errors import MGFactorError


def _cmd_demo(args) -> int:
    from dataclasses import replace

    from mg_factor.apps.run_files import RunFiles

    files = RunFiles.from_args(args)  # --out / --rerun checked before the heavy imports and any work
    _check_demo_work(args.views, args.force)  # before the heavy imports (open3d, gtsam: seconds)
    from mg_factor.demo import DemoConfig, run_demo
    from mg_factor.progress import Progress

    cfg = DemoConfig(seed=args.seed, n_views=args.views, preset=args.preset, family=args.family,
                     matcher=args.matcher, pipeline=_pipeline_config(args))
    if args.scale_estimator:
        cfg = replace(cfg, pipeline=replace(cfg.pipeline, scale=replace(cfg.pipeline.scale, estimator=args.scale_estimator)))
    progress = Progress(quiet=args.quiet)
    with files:  # locks --out and writes into a staging folder swapped in at the end
        result = run_demo(cfg, progress)
        files.write(result)
        if args.grasps:
            _grasps_into(files.staging, progress)
    progress.log(f"wrote {Path(args.out) / 'report.json'}")
    if args.export_capture:
        from mg_factor.demo import export_capture

        paths = export_capture(cfg, args.export_capture)
        progress.log(f"wrote the scene as {paths['sequence']} and its predictions as {paths['predictions']}; "
                     f"reconstruct --frontend mast3r --predictions ... --long-side {paths['long_side']} reports "
                     "the same numbers")
    print(json.dumps(_summary(result.report), indent=2))
    return 0


def _check_demo_work(n_views: int, force: bool) -> None:
    """Refuse (before any work) a demo whose all-pairs predictions would not fit the work limits."""
    from mg_factor.cli_checks import DEMO_HW, estimate_pairs_work, work_limit_check

    est = estimate_pairs_work(n_views, DEMO_HW, "demo")
    work_limit_check(est, f"--views {n_views}", force, "use fewer --views (5-8 take 1-3 min)")


def _pipeline_config(args):
    """PipelineConfig from the options shared by demo and reconstruct."""
    import math
    from dataclasses import replace

    from mg_factor.config import PipelineConfig

    cfg = PipelineConfig()
    if getattr(args, "free_space_mm", None):
        cfg = replace(cfg, fuse=replace(cfg.fuse, free_space_tol_m=args.free_space_mm / 1000.0))
    if getattr(args, "pose_sigma", None):
        rot_deg, trans_mm = args.pose_sigma
        cfg = replace(cfg, refine=replace(cfg.refine, pose_sigma=(math.radians(rot_deg), trans_mm / 1000.0)))
    return cfg


def _add_free_space(parser) -> None:
    parser.add_argument("--free-space-mm", type=float_in(0, 1000, lo_open=True), default=None, metavar="MM",
                        help="drop fused pixels that another view sees through by more than MM (e.g. 5: flying "
                             "pixels, bled edges; docs/fusion.md); default: off")


def _add_pose_sigma(parser) -> None:
    parser.add_argument("--pose-sigma", nargs=2, type=float_in(0, None, lo_open=True), metavar=("ROT_DEG", "TRANS_MM"), default=None,
                        help="refine the poses jointly with these prior sigmas (e.g. 0.5 5 for kinematics a few "
                             "mm off); default: poses fixed")


def _cmd_bench(args) -> int:
    import runpy

    script = Path(__file__).resolve().parents[1] / "bench" / "run.py"
    if not script.is_file():
        raise MGFactorError(f"benchmarks live in the source checkout (bench/run.py); not found at {script}")
    bench_main = runpy.run_path(str(script), run_name="mg_factor_bench")["main"]
    bench_main(["--out", args.out, "--reps", str(args.reps)] + (["--quick"] if args.quick else []))
    return 0


def _summary(report: dict) -> dict:
    out = {"metrics": report.get("metrics", {}), "timings_s": report.get("timings_s", {})}
    if "per_view_rel_error" in report.get("scale", {}):
        out["scale_rel_error"] = report["scale"]["per_view_rel_error"]
        out["baseline_rel_error"] = report["scale"]["baseline_rel_error"]
    return out


def _cmd_filter_grasps(args) -> int:
    import numpy as np

    from mg_factor.errors import InputError
    from mg_factor.grasps import GraspFilterConfig, filter_grasps, load_grasps, write_filter_outputs
    from mg_factor.io.outputs import read_cloud_npz, read_depth_npz, safe_name
    from mg_factor.io.safe_load import check_npz_headers

    # Object arrays, truncation, forged sizes, non-numeric arrays: refused unread.
    check_npz_headers(args.cloud, "cloud file", ("points", "colors", "sigma", "view", "pixel"))
    cloud = read_cloud_npz(args.cloud)
    grasps = load_grasps(args.grasps)
    T = None
    if args.grasp_frame != "world":
        p = Path(args.cloud).parent / "depth" / f"{safe_name(args.grasp_frame)}.npz"
        if not p.is_file():
            raise InputError(f"--grasp-frame '{args.grasp_frame}': no camera pose file '{p}'")
        T = read_depth_npz(p)["T_world_cam"]
    cfg = GraspFilterConfig(min_points=args.min_points, max_contact_sigma_m=args.max_contact_sigma_mm / 1000,
                            contact_band_m=args.contact_band_mm / 1000, reject_unknown_sigma=args.reject_unknown_sigma)
    res = filter_grasps(grasps, cloud, cfg, T)
    out, table = write_filter_outputs(args.out, res)
    print(json.dumps({**res.counts(), "kept_file": str(out), "reasons_file": str(table)}, indent=2))
    if not np.any(cloud.sigma > 0):
        print("mg-factor filter-grasps: warning: the cloud has no known sigma; only the point-count test ran",
              file=sys.stderr)
    return 0


def _grasps_into(folder, progress=None, detector: str = "antipodal", rank_by_support: bool = False,
                 surface: str = "dense") -> dict:
    """Grasps (antipodal, or ``detector``) on a written output folder -> grasps.npy / grasps.json there
    (``mg-factor grasps``)."""
    from mg_factor.grasping.files import grasps_for_folder, write_grasps

    gs, plane = grasps_for_folder(folder, detector=detector, rank_by_support=rank_by_support, surface=surface)
    info = write_grasps(folder, gs, plane)
    for m in gs.messages:
        print(f"mg-factor grasps: note: {m}", file=sys.stderr)
    if progress is not None:
        progress.log(f"{len(gs.grasps)} grasps -> grasps.npy")
    return info


def _cmd_grasps(args) -> int:
    from mg_factor.apps.run_files import check_output_file
    from mg_factor.grasping.files import summary_json, write_graspnet_dump

    rerun = check_output_file(args.rerun) if args.rerun else None  # before any work
    info = _grasps_into(Path(args.out_dir), detector=args.detector, rank_by_support=args.rank_by_support,
                        surface=args.surface)
    if rerun is not None:
        from mg_factor.io.recording import write_folder_recording

        info["rerun"] = str(write_folder_recording(args.out_dir, rerun))
    if args.dump_graspnet:
        paths = write_graspnet_dump(args.out_dir, args.dump_graspnet, args.scene_id, args.camera)
        info["graspnet_dump"] = [str(p) for p in paths]
    print(summary_json(info))
    if "graspnet_dump" in info:
        print(f"wrote {len(info['graspnet_dump'])} graspnetAPI dump files under {args.dump_graspnet}")
    return 0


def _cmd_reconstruct(args) -> int:
    from mg_factor.apps.run_files import RunFiles

    files = RunFiles.from_args(args)  # --out / --rerun checked before the heavy imports and any work
    _precheck_capture(args)  # view count, work limit, pose feasibility: before the front end (< 2 s)
    from mg_factor.apps.reconstruct import ReconstructConfig, run_reconstruct
    from mg_factor.frontends.stereo import StereoConfig
    from mg_factor.progress import Progress

    progress = Progress(quiet=args.quiet)
    ids = None if args.view_ids is None else tuple(int(x) for x in args.view_ids.split(",") if x.strip())
    scfg = StereoConfig(max_view_angle_deg=args.max_view_angle, matcher=args.matcher,
                        match_stride_px=args.match_stride, max_matches_per_pair=args.max_matches_per_pair,
                        wide_pair_matches=args.wide_pair_matches)
    from mg_factor.frontends.mvs import MVSConfig

    cfg = ReconstructConfig(format=args.format, camera=args.camera, view_ids=ids, n_views=args.views, seed=args.seed,
                            long_side_px=args.long_side, frontend=args.frontend, predictions=args.predictions,
                            stereo=scfg, mvs=MVSConfig(device=args.device, match_stride_px=args.match_stride,
                                                       max_matches_per_pair=args.max_matches_per_pair,
                                                       matches=args.mvs_matches),
                            pipeline=_pipeline_config(args), refine_poses=args.refine_poses)
    with files:  # locks --out and writes into a staging folder swapped in at the end
        result = run_reconstruct(args.scene, cfg, progress)
        files.write(result)
        if args.grasps:
            _grasps_into(files.staging, progress)
    progress.log(f"wrote {Path(args.out) / 'report.json'}")
    print(json.dumps(_summary(result.report), indent=2))
    return 0


DEFAULT_VIEWS = 5
"""Views sampled by reconstruct when --views is not given (all of them when the capture has fewer)."""


def _precheck_capture(args) -> None:
    """What the capture's poses and the options alone decide, checked before any heavy work: the view count
    against the capture, the estimated work (``--force`` to exceed the limits) and, per view, a partner that
    can give it a metric scale (mg_factor.feasibility)."""
    from mg_factor.cli_checks import estimate_pairs_work, work_limit_check
    from mg_factor.datasets.base import LoaderConfig, open_capture
    from mg_factor.datasets.sampling import choose_view_ids
    from mg_factor.errors import InputError
    from mg_factor.feasibility import check_pose_feasibility
    from mg_factor.scale import ScaleConfig
    from mg_factor.frontends.stereo import StereoConfig

    loader = open_capture(args.scene, args.format, args.camera,
                          LoaderConfig(long_side_px=args.long_side, load_depth=False, load_labels=False))
    have = loader.view_ids()
    n_have = len({v[1] if isinstance(v, tuple) else v for v in have})
    ids = None if args.view_ids is None else [int(x) for x in args.view_ids.split(",") if x.strip()]
    if args.views is None:  # not given: the default 5, or all views of a smaller capture
        args.views = min(DEFAULT_VIEWS, n_have)
    elif ids is None and args.views > n_have:
        raise InputError(f"{loader.root}: --views {args.views}, but the capture has {n_have} views with an image "
                         f"and a pose; pass --views {n_have} or fewer (or --view-ids)")
    n = (len(ids) if ids is not None else args.views) * (2 if args.camera == "both" else 1)
    if args.frontend == "stereo":
        long_side = args.long_side or 1280
        est = estimate_pairs_work(n, (int(long_side * 3 / 4), long_side), "stereo")
        work_limit_check(est, f"{n} views", getattr(args, "force", False),
                         "use fewer --views (5 take 2-4 min) or a smaller --long-side")
    scene = loader.load(choose_view_ids(loader, ids, args.views, args.seed))
    scfg = StereoConfig(max_view_angle_deg=args.max_view_angle)
    graspnet_single = type(loader).__name__ == "GraspNetLoader" and args.camera != "both"
    tips = ("--camera both (each view id's RealSense and Kinect images form a short-baseline pair)",) \
        if graspnet_single else ()
    # The scale gates are the defaults (the CLI only changes the estimator, not the gates); mg_factor.config
    # would import the whole estimator (seconds) just for them.
    check_pose_feasibility(scene, scfg, ScaleConfig(), args.frontend, tips)


def _check_view_count(loader, ids, n_views: int) -> None:
    """--views above what the capture has is an error, not silently all of them."""
    from mg_factor.errors import InputError

    n_have = len({v[1] if isinstance(v, tuple) else v for v in loader.view_ids()})
    if ids is None and n_views > n_have:
        raise InputError(f"{loader.root}: --views {n_views}, but the capture has {n_have} views with an image and "
                         f"a pose; pass --views {n_have} or fewer (or --view-ids)")


def _default_real_data() -> tuple:
    """The repository's sample captures (``../shared/data`` beside the checkout), those that are present."""
    root = Path(__file__).resolve().parents[2] / "shared" / "data"
    return tuple(str(root / name) for name in ("tabletop_box", "graspnet") if (root / name).is_dir())


def _cmd_evaluate(args) -> int:
    from mg_factor.apps.evaluate import EvaluateConfig, run_evaluation
    from mg_factor.progress import Progress

    d = EvaluateConfig()
    cfg = EvaluateConfig(
        seeds=tuple(args.seeds) if args.seeds else d.seeds, n_views=args.views,
        width=args.width, height=args.height, preset=args.preset, families=_families(args.families),
        sweep_views=() if args.no_sweep else tuple(range(args.sweep_min, args.sweep_max + 1)),
        real_data=_default_real_data() if args.real_data is None else tuple(args.real_data),
        colmap=not args.no_colmap, grasps=args.grasps)
    summary = run_evaluation(Path(args.out), cfg, Progress(quiet=args.quiet))
    keys = ("ablation", "ours", "colmap_sparse", "checks")
    print(json.dumps({k: summary.get(k) for k in keys}, indent=2, default=str))
    return 0


def _families(names) -> tuple:
    """--families: the listed simulator families, 'all' = every named family (random draws stay explicit)."""
    from mg_factor.frontends.simulator import FAMILIES

    if not names:
        return ()
    return tuple(dict.fromkeys(f for n in names for f in (FAMILIES if n == "all" else (n,))))


def _cmd_compare_colmap(args) -> int:
    from mg_factor.apps.compare import CompareConfig, compare_colmap, is_colmap_workspace, load_colmap_workspace
    from mg_factor.progress import Progress

    progress = Progress(quiet=args.quiet)
    if is_colmap_workspace(args.scene):
        scene = load_colmap_workspace(args.scene)
    else:
        from mg_factor.datasets.base import LoaderConfig, open_capture
        from mg_factor.datasets.sampling import choose_view_ids
        loader = open_capture(args.scene, "auto", args.camera, LoaderConfig(long_side_px=args.long_side))
        ids = None if args.view_ids is None else [int(x) for x in args.view_ids.split(",") if x.strip()]
        _check_view_count(loader, ids, args.views)
        scene = loader.load(choose_view_ids(loader, ids, args.views, 0))
    out = compare_colmap(scene, Path(args.out), CompareConfig(frontend=args.frontend, export_workspace=not args.no_export,
                                                        refine_poses=args.refine_poses),
                         progress)
    print(json.dumps({k: out.get(k) for k in ("ours", "colmap_sparse", "colmap_dense", "agreement")}, indent=2,
                     default=str))
    return 0


def _cmd_mast3r_infer(args) -> int:
    from mg_factor.datasets.base import LoaderConfig, open_capture
    from mg_factor.datasets.sampling import choose_view_ids
    from mg_factor.frontends.mast3r import MASt3RConfig, run_mast3r
    from mg_factor.progress import Progress

    progress = Progress(quiet=args.quiet)
    # Native resolution: MASt3R's own resize + crop is applied (and recorded) by run_mast3r.
    loader = open_capture(args.scene, args.format, args.camera, LoaderConfig(long_side_px=None, load_depth=False))
    ids = None if args.view_ids is None else [int(x) for x in args.view_ids.split(",") if x.strip()]
    _check_view_count(loader, ids, args.views)
    scene = loader.load(choose_view_ids(loader, ids, args.views, args.seed))
    cfg = MASt3RConfig(long_edge_px=args.long_edge, batch_size=args.batch_size)
    pset = run_mast3r(scene, args.checkpoint, None, args.batch_size, args.device, progress, out_path=args.out,
                      config=cfg)
    print(json.dumps({"file": str(args.out), "views": list(pset.view_names), "pairs": len(pset),
                      "orig_hw": list(pset.spec.orig_hw), "work_hw": list(pset.spec.work_hw)}, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from mg_factor.apps.run_files import add_output_options

    p = OneLineParser(prog="mg-factor", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    from mg_factor.frontends.simulator import FAMILIES

    d = sub.add_parser("demo", help="run the full pipeline on a synthetic tabletop scene with exact ground truth")
    d.add_argument("--out", default="mg_factor_demo", help="output folder (default: %(default)s)")
    d.add_argument("--seed", type=seed_type, default=0, help="scene and simulator seed (default: %(default)s)")
    d.add_argument("--views", type=int_in(2), default=5, help="number of views (default: %(default)s; runs "
                   "estimated above 30 min or 75%% of the memory are refused unless --force)")
    d.add_argument("--force", action="store_true", help="run even above the work limits (see --views)")
    d.add_argument("--preset", default="smooth", choices=["smooth", "pixel_noise"],
                   help="simulator error preset (default: %(default)s)")
    d.add_argument("--family", default=None, choices=[*FAMILIES, "random"],
                   help="front-end error family, parameters drawn per seed (docs/simulator.md); overrides --preset; "
                        "'random' draws the family too")
    d.add_argument("--export-capture", metavar="DIR", default=None,
                   help="also write the scene as an RGB-D sequence folder with exact float depth (DIR/sequence) and "
                        "its simulated predictions as a MASt3R prediction file (DIR/predictions.npz)")
    d.add_argument("--matcher", default="dense", choices=["dense", "ground_truth"],
                   help="correspondences: dense matching of the simulated predictions (default) or the "
                        "simulator's ground-truth reprojections plus noise")
    d.add_argument("--scale-estimator", choices=["median", "ratio_of_sums"], default=None,
                   help="per-view scale estimator (default: median)")
    d.add_argument("--quiet", action="store_true", help="no progress lines")
    _add_pose_sigma(d)
    _add_free_space(d)
    d.add_argument("--grasps", action="store_true", help="also write antipodal grasps (grasps.npy, grasps.json; "
                   "see `mg-factor grasps`)")
    add_output_options(d)
    d.set_defaults(func=_cmd_demo)

    b = sub.add_parser("bench", help="benchmarks (refinement, variances, matching, per-stage runtime) with ratios "
                                     "against baselines timed in the same run; writes DIR/bench.json")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--reps", type=int_in(1, 1000), default=5, help="repetitions per timing (default: %(default)s)")
    b.add_argument("--quick", action="store_true", help="smoke run")
    b.set_defaults(func=_cmd_bench)
    # Further subcommands register below (one function each).
    from mg_factor.grasps import GraspFilterConfig

    gd = GraspFilterConfig()
    g = sub.add_parser("filter-grasps", help="remove grasps (graspnetAPI GraspGroup .npy) with too few or too "
                       "uncertain cloud points between the fingers")
    g.add_argument("--cloud", required=True, help="fused.npz written by reconstruct/demo")
    g.add_argument("--grasps", required=True, help="N x 17 GraspGroup array (.npy)")
    g.add_argument("--out", required=True, help="kept rows (.npy); the reason table goes to OUT.reasons.csv")
    g.add_argument("--grasp-frame", default="world",
                   help="frame of the grasps: 'world' (the cloud's, default) or a view name whose camera frame "
                        "they are in (pose read from DIR/depth/<view>.npz next to the cloud)")
    g.add_argument("--min-points", type=int_in(0), default=gd.min_points,
                   help="min cloud points in the closing region (default: %(default)s)")
    g.add_argument("--max-contact-sigma-mm", type=float_in(0, 1000, lo_open=True), default=gd.max_contact_sigma_m * 1000,
                   help="max median sigma of a finger's contact patch, mm (default: %(default)s)")
    g.add_argument("--contact-band-mm", type=float_in(0, 100), default=gd.contact_band_m * 1000,
                   help="contact patch thickness along the closing direction, mm (default: %(default)s)")
    g.add_argument("--reject-unknown-sigma", action="store_true",
                   help="also remove grasps whose contacts have no known sigma")
    g.set_defaults(func=_cmd_filter_grasps)
    gg = sub.add_parser("grasps", help="weight-free antipodal grasps (GraspNet gripper, graspnetAPI GraspGroup "
                        "array) on a demo/reconstruct output folder -> OUT_DIR/grasps.npy, grasps.json")
    gg.add_argument("out_dir", help="output folder of demo / reconstruct (fused.npz, depth/)")
    gg.add_argument("--detector", default="antipodal", choices=["antipodal", "contact-graspnet"],
                    help="grasp detector: the weight-free antipodal generator (default) or the learned "
                         "Contact-GraspNet (optional extra 'cgn', see docs/grasps.md)")
    gg.add_argument("--rank-by-support", action="store_true",
                    help="multiply each score by its sigma-weighted support between the fingers and by the "
                         "contact angle measured on the cloud, and re-sort (raised AP on every simulator family: "
                         "docs/grasps.md); default off: score = quality only")
    gg.add_argument("--surface", default="dense", choices=["dense", "fused"],
                    help="what the antipodal generator works on: the fused cloud plus every object pixel of the "
                         "dense depth maps (default; faces one view alone sees hold the opposite contacts), or "
                         "the fused cloud alone (docs/grasps.md)")
    gg.add_argument("--dump-graspnet", default=None, metavar="ROOT",
                    help="also write graspnetAPI dump files ROOT/scene_XXXX/<camera>/<ann_id>.npy (camera frames)")
    gg.add_argument("--scene-id", type=int, default=0, help="GraspNet scene id of the dump (default: %(default)s)")
    gg.add_argument("--camera", default="realsense", choices=["realsense", "kinect"],
                    help="camera folder of the dump for views named by a bare annotation id (default: %(default)s)")
    gg.add_argument("--rerun", default=None, metavar="FILE.rrd",
                    help="also write a Rerun recording: cameras, refined depth, cloud by sigma, grasps kept vs "
                         "rejected by the sigma filter")
    gg.set_defaults(func=_cmd_grasps)
    r = sub.add_parser("reconstruct", help="posed RGB views of a real capture (GraspNet-1Billion scene or RGB-D "
                       "sequence) -> metric depth maps, fused cloud, report.json (sensor depth used only for metrics)")
    r.add_argument("scene", help="GraspNet scene folder (scenes/scene_XXXX, or a root holding one scene) or an "
                   "RGB-D sequence folder (frame-NNNNNN.{color.png,depth.png,pose.txt}, intrinsics.K.txt)")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--format", default="auto", choices=["auto", "graspnet", "rgbd-sequence"],
                   help="capture layout (default: detect)")
    r.add_argument("--camera", default="realsense", choices=["realsense", "kinect", "both"],
                   help="GraspNet camera; 'both' loads RealSense and Kinect views of each id (default: %(default)s)")
    r.add_argument("--view-ids", type=view_ids_type, default=None, help="comma-separated view/frame ids, e.g. 16,135 (default: sample)")
    r.add_argument("--views", type=int_in(2), default=None,
                   help="number of coverage-sampled views when --view-ids is not given (default: 5, or all of a "
                        "smaller capture; more than the capture has is an error)")
    r.add_argument("--seed", type=seed_type, default=0, help="view-sampling seed (default: %(default)s)")
    r.add_argument("--frontend", default="stereo", choices=["stereo", "mvs", "mast3r"],
                   help="front end: 'stereo' = rectified SGBM per pair, no learned weights (default); 'mvs' = "
                        "multi-view plane-sweep NCC stereo (torch), no learned weights; "
                        "'mast3r' = a prediction file given by --predictions, matched densely")
    r.add_argument("--device", default="cpu",
                   help="mvs: torch device, 'cpu' (default) or 'cuda'")
    r.add_argument("--predictions", default=None,
                   help="MASt3R prediction file or folder for --frontend mast3r (docs/mast3r_format.md)")
    r.add_argument("--max-view-angle", type=float_in(0, 180, lo_open=True), default=50.0,
                   help="stereo: drop pairs whose viewing directions differ by more, degrees (default: %(default)s)")
    r.add_argument("--mvs-matches", default="depth", choices=["depth", "flow"],
                   help="mvs correspondences: 'depth' = reprojections of its verified depth (default, fastest); "
                        "'flow' = DIS optical flow on the rectifiable pairs, independent of that depth, so the "
                        "refinement gets new evidence (more accurate on the sample captures, ~2 s per pair)")
    r.add_argument("--matcher", default="flow", choices=["flow", "disparity"],
                   help="stereo correspondences: 'flow' = DIS optical flow on the rectified pair, independent of "
                        "the SGBM depth (default); 'disparity' = read off the SGBM depth itself")
    r.add_argument("--match-stride", type=int_in(1, 64), default=2,
                   help="stereo: correspondence grid stride in each image, px (default: %(default)s)")
    r.add_argument("--max-matches-per-pair", type=int_in(0), default=20000,
                   help="stereo: correspondence budget per ordered pair, 0 = no cap (default: %(default)s)")
    r.add_argument("--wide-pair-matches", action="store_true",
                   help="stereo: guided SIFT matches for pairs too wide for rectified stereo (off by default)")
    r.add_argument("--long-side", type=long_side_type, default=512,
                   help="working resolution, long side px, 32-4096 (default: %(default)s)")
    r.add_argument("--refine-poses", action="store_true",
                   help="bundle-adjust the capture's poses on SIFT tracks before the front end (kept only when "
                        "the matches connect every view; report.json 'pose_refinement'); default: poses as given")
    r.add_argument("--force", action="store_true",
                   help="run even when the up-front estimate exceeds 30 min or 75%% of the memory")
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    _add_pose_sigma(r)
    _add_free_space(r)
    r.add_argument("--grasps", action="store_true", help="also write antipodal grasps (grasps.npy, grasps.json; "
                   "see `mg-factor grasps`)")
    add_output_options(r)
    r.set_defaults(func=_cmd_reconstruct)
    e = sub.add_parser("evaluate", help="ablation (scale recovery x refinement), view-count sweep, runtime "
                       "breakdown and COLMAP comparison on synthetic scenes (+ real captures) -> report folder")
    e.add_argument("--out", required=True, help="report folder (report.md, summary.json, CSV, PNG)")
    e.add_argument("--seeds", type=seed_type, nargs="+", default=None, help="synthetic scene seeds (default: 0 1 2)")
    e.add_argument("--views", type=int_in(2, 50), default=5, help="views per ablation scene (default: %(default)s)")
    e.add_argument("--width", type=int_in(*LONG_SIDE_PX), default=512, help="synthetic image width px (default: %(default)s)")
    e.add_argument("--height", type=int_in(*LONG_SIDE_PX), default=288, help="synthetic image height px (default: %(default)s)")
    e.add_argument("--preset", default="smooth", choices=["smooth", "pixel_noise"],
                   help="simulator error preset (default: %(default)s)")
    e.add_argument("--families", nargs="+", default=None, choices=[*FAMILIES, "random", "all"], metavar="FAMILY",
                   help="front-end error families, each with its own ablation and pixel-set tables "
                        f"({', '.join(FAMILIES)}, random, or all); the first gives the headline tables. "
                        "Default: --preset only")
    e.add_argument("--sweep-min", type=int_in(2, 50), default=2, help="fewest views in the sweep (default: %(default)s)")
    e.add_argument("--sweep-max", type=int_in(2, 50), default=9, help="most views in the sweep (default: %(default)s)")
    e.add_argument("--no-sweep", action="store_true", help="skip the view-count sweep")
    e.add_argument("--grasps", action="store_true", help="also report grasp AP per ablation cell and of the "
                   "ground-truth depth cloud (GraspNet-1Billion procedure on the exact meshes; docs/grasps.md)")
    e.add_argument("--real-data", nargs="*", default=None,
                   help="real capture folders (RGB-D sequence or GraspNet scene); default: the sample captures in "
                        "../shared/data beside the checkout when present; give the flag with no folder to skip")
    e.add_argument("--no-colmap", action="store_true", help="skip the COLMAP baselines")
    e.add_argument("--quiet", action="store_true", help="no progress lines")
    e.set_defaults(func=_cmd_evaluate)
    c = sub.add_parser("compare-colmap", help="ours vs COLMAP (sparse; dense with CUDA) on your scene: a COLMAP "
                       "workspace (images/ + sparse/) or a capture folder (GraspNet scene / RGB-D sequence)")
    c.add_argument("scene", help="COLMAP workspace or capture folder")
    c.add_argument("--out", required=True, help="output folder (compare.json, compare.md, colmap_workspace/)")
    c.add_argument("--view-ids", type=view_ids_type, default=None, help="capture folders: comma-separated view/frame ids")
    c.add_argument("--views", type=int_in(2), default=5, help="capture folders: coverage-sampled views (default: %(default)s)")
    c.add_argument("--long-side", type=long_side_type, default=512, help="capture folders: working long side px (default: %(default)s)")
    c.add_argument("--camera", choices=("realsense", "kinect", "both"), default="realsense",
                   help="capture folders, GraspNet: camera(s) to load (default: %(default)s)")
    c.add_argument("--frontend", choices=("stereo", "mvs"), default="stereo",
                   help="our front end: 'stereo' = rectified SGBM per pair (default), 'mvs' = multi-view plane sweep")
    c.add_argument("--no-export", action="store_true", help="do not write our depth as a COLMAP dense workspace")
    c.add_argument("--refine-poses", action="store_true",
                   help="bundle-adjust the poses first; both methods then use the refined poses (default: as given)")
    c.add_argument("--quiet", action="store_true", help="no progress lines")
    c.set_defaults(func=_cmd_compare_colmap)
    m = sub.add_parser("mast3r-infer", help="run MASt3R (optional, installed separately) on all ordered view pairs "
                       "of a capture and write the prediction file (docs/mast3r_format.md)")
    m.add_argument("scene", help="GraspNet scene folder or RGB-D sequence folder (as for 'reconstruct')")
    m.add_argument("--checkpoint", required=True, help="MASt3R checkpoint: local .pth or Hugging Face name, e.g. "
                   "naver/MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric")
    m.add_argument("--out", required=True, help="output .npz prediction file")
    m.add_argument("--format", default="auto", choices=["auto", "graspnet", "rgbd-sequence"],
                   help="capture layout (default: detect)")
    m.add_argument("--camera", default="realsense", choices=["realsense", "kinect", "both"],
                   help="GraspNet camera (default: %(default)s)")
    m.add_argument("--view-ids", type=view_ids_type, default=None, help="comma-separated view/frame ids (default: sample)")
    m.add_argument("--views", type=int_in(2), default=5, help="coverage-sampled views without --view-ids (default: %(default)s)")
    m.add_argument("--seed", type=seed_type, default=0, help="view-sampling seed (default: %(default)s)")
    m.add_argument("--batch-size", type=int_in(1, 256), default=4, help="ordered pairs per forward pass (default: %(default)s)")
    m.add_argument("--device", default="cuda", help="torch device (default: %(default)s)")
    m.add_argument("--long-edge", type=int_in(*LONG_SIDE_PX), default=512, help="working long edge px (default: %(default)s)")
    m.add_argument("--quiet", action="store_true", help="no progress lines")
    m.set_defaults(func=_cmd_mast3r_infer)
    from mg_factor.apps.batch import add_batch_parser

    add_batch_parser(sub)
    return p


def main(argv=None) -> int:
    """Run one command. Every error a user can cause -- bad arguments, bad or unreadable input files,
    unwritable outputs, work over the limits, out of memory -- is printed as ONE stderr line with exit status 2;
    an unexpected exception (a bug) is one line with exit status 1 (-v shows its traceback)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as e:
        print(f"{e.prog}: error: {e} (see '{e.prog} --help')", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    prefix = f"mg-factor {args.command}: error:"
    try:
        with _quiet_numerics(args.verbose):
            return int(args.func(args) or 0)
    except MGFactorError as e:
        print(f"{prefix} {_one_line(e)}", file=sys.stderr)
    except FileNotFoundError as e:
        print(f"{prefix} file not found: {e.filename or _one_line(e)}", file=sys.stderr)
    except (PermissionError, IsADirectoryError, NotADirectoryError, FileExistsError) as e:
        print(f"{prefix} {_os_error_text(e)}", file=sys.stderr)
    except OSError as e:  # disk full, read-only file system, too long names, I/O errors
        print(f"{prefix} {_os_error_text(e)}", file=sys.stderr)
    except MemoryError:
        print(f"{prefix} out of memory; lower --views or --long-side (work limits are estimated up front, "
              "see --help)", file=sys.stderr)
    except KeyboardInterrupt:
        print(f"mg-factor {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 -- a bug, not bad input: one line, exit 1, traceback with -v
        if args.verbose:
            raise
        print(f"mg-factor {args.command}: internal error: {type(e).__name__}: {_one_line(e)} (a bug; rerun with "
              "-v for the traceback)", file=sys.stderr)
        return 1
    return 2


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _os_error_text(e: OSError) -> str:
    what = {PermissionError: "permission denied", IsADirectoryError: "is a folder, expected a file",
            NotADirectoryError: "a path component is a file, expected a folder",
            FileExistsError: "already exists"}.get(type(e))
    name = e.filename if e.filename is not None else ""
    if e.filename2:
        name = f"{name} -> {e.filename2}"
    reason = what or (e.strerror or _one_line(e)).lower()
    return f"'{name}': {reason}" if name else reason


def _quiet_numerics(verbose: bool):
    """Numpy floating-point warnings are noise on a user's terminal (the checks report bad values);
    shown with -v."""
    import contextlib
    import warnings

    import numpy as np

    if verbose:
        return contextlib.nullcontext()
    stack = contextlib.ExitStack()
    stack.enter_context(np.errstate(all="ignore"))
    stack.enter_context(warnings.catch_warnings())
    warnings.simplefilter("ignore", RuntimeWarning)
    return stack


if __name__ == "__main__":
    raise SystemExit(main())
