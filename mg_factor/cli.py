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

from mg_factor.errors import MGFactorError


def _cmd_demo(args) -> int:
    from dataclasses import replace

    from mg_factor.demo import DemoConfig, run_demo, write_demo_outputs
    from mg_factor.progress import Progress

    cfg = DemoConfig(seed=args.seed, n_views=args.views, preset=args.preset)
    if args.scale_estimator:
        cfg = replace(cfg, pipeline=replace(cfg.pipeline, scale=replace(cfg.pipeline.scale, estimator=args.scale_estimator)))
    progress = Progress(quiet=args.quiet)
    result = run_demo(cfg, progress)
    write_demo_outputs(result, Path(args.out))
    progress.log(f"wrote {Path(args.out) / 'report.json'}")
    print(json.dumps(_summary(result.report), indent=2))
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


def _cmd_reconstruct(args) -> int:
    import time

    from mg_factor.datasets.base import LoaderConfig, open_capture
    from mg_factor.datasets.sampling import choose_view_ids
    from mg_factor.demo import write_demo_outputs
    from mg_factor.frontends.stereo import StereoConfig, run_stereo_frontend, stereo_report
    from mg_factor.pipeline import run_pipeline
    from mg_factor.progress import Progress

    t0 = time.perf_counter()
    progress = Progress(quiet=args.quiet)
    loader = open_capture(args.scene, args.format, args.camera, LoaderConfig(long_side_px=args.long_side))
    ids = None if args.view_ids is None else [int(x) for x in args.view_ids.split(",") if x.strip()]
    ids = choose_view_ids(loader, ids, args.views, args.seed)
    scene = loader.load(ids)
    progress.log(f"loaded {len(scene)} views of {scene.name} at {scene.hw[1]}x{scene.hw[0]}: "
                 f"{', '.join(v.name for v in scene.views)}")
    timings = {}
    with progress.stage("stereo_frontend", timings):
        fr = run_stereo_frontend(scene, StereoConfig(), progress)
    result = run_pipeline(scene, fr.predictions, fr.correspondences, progress=progress)
    result.report["timings_s"] = {**timings, **result.report["timings_s"], "total": time.perf_counter() - t0}
    result.report["capture"] = {"path": str(loader.root), "format": type(loader).__name__, "camera": args.camera,
                                "view_ids": [str(i) for i in ids], "depth_reference": "sensor depth (not exact)"}
    result.report["frontend"] = stereo_report(scene, fr)
    write_demo_outputs(result, Path(args.out))
    progress.log(f"wrote {Path(args.out) / 'report.json'}")
    print(json.dumps(_summary(result.report), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mg-factor", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the full pipeline on a synthetic tabletop scene with exact ground truth")
    d.add_argument("--out", default="mg_factor_demo", help="output folder (default: %(default)s)")
    d.add_argument("--seed", type=int, default=0, help="scene and simulator seed (default: %(default)s)")
    d.add_argument("--views", type=int, default=5, help="number of views (default: %(default)s)")
    d.add_argument("--preset", default="smooth", choices=["smooth", "pixel_noise"],
                   help="simulator error preset (default: %(default)s)")
    d.add_argument("--scale-estimator", choices=["median", "ratio_of_sums"], default=None,
                   help="per-view scale estimator (default: median)")
    d.add_argument("--quiet", action="store_true", help="no progress lines")
    d.set_defaults(func=_cmd_demo)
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
    g.add_argument("--min-points", type=int, default=gd.min_points,
                   help="min cloud points in the closing region (default: %(default)s)")
    g.add_argument("--max-contact-sigma-mm", type=float, default=gd.max_contact_sigma_m * 1000,
                   help="max median sigma of a finger's contact patch, mm (default: %(default)s)")
    g.add_argument("--contact-band-mm", type=float, default=gd.contact_band_m * 1000,
                   help="contact patch thickness along the closing direction, mm (default: %(default)s)")
    g.add_argument("--reject-unknown-sigma", action="store_true",
                   help="also remove grasps whose contacts have no known sigma")
    g.set_defaults(func=_cmd_filter_grasps)
    r = sub.add_parser("reconstruct", help="posed RGB views of a real capture (GraspNet-1Billion scene or RGB-D "
                       "sequence) -> metric depth maps, fused cloud, report.json (sensor depth used only for metrics)")
    r.add_argument("scene", help="GraspNet scene folder (scenes/scene_XXXX, or a root holding one scene) or an "
                   "RGB-D sequence folder (frame-NNNNNN.{color.png,depth.png,pose.txt}, intrinsics.K.txt)")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--format", default="auto", choices=["auto", "graspnet", "rgbd-sequence"],
                   help="capture layout (default: detect)")
    r.add_argument("--camera", default="realsense", choices=["realsense", "kinect", "both"],
                   help="GraspNet camera; 'both' loads RealSense and Kinect views of each id (default: %(default)s)")
    r.add_argument("--view-ids", default=None, help="comma-separated view/frame ids, e.g. 16,135 (default: sample)")
    r.add_argument("--views", type=int, default=5,
                   help="number of coverage-sampled views when --view-ids is not given (default: %(default)s)")
    r.add_argument("--seed", type=int, default=0, help="view-sampling seed (default: %(default)s)")
    r.add_argument("--frontend", default="stereo", choices=["stereo"],
                   help="two-view front end: 'stereo' = rectified SGBM, no learned weights (default)")
    r.add_argument("--long-side", type=int, default=512, help="working resolution, long side px (default: %(default)s)")
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    r.set_defaults(func=_cmd_reconstruct)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except MGFactorError as e:
        print(f"mg-factor {args.command}: error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"mg-factor {args.command}: error: file not found: {e.filename or e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
